"""How `teleop run` and `teleop study` end when stopped: SIGTERM like Ctrl-C (exit 143, the
estimator child closed, no partial outputs), and plots written whole or not at all."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from teleop import session, study
from teleop.cli import main
from teleop.report import write_plots
from teleop.runner import RunLog
from teleop.scenario import load_scenario
from tests.teleop.test_record import wait_until

ROOT = Path(__file__).resolve().parents[2]
PUSH = ROOT / "scenarios" / "push.toml"
PNG_START, PNG_END = b"\x89PNG\r\n\x1a\n", b"IEND\xaeB`\x82"  # signature, IEND chunk + CRC


class UnhandledSigterm(Exception):
    """SIGTERM reached the handler the test installed: the command installed none."""


@pytest.fixture
def sigterm_guard() -> Iterator[None]:
    """Without a handler of the command's own, SIGTERM raises UnhandledSigterm in this process
    instead of killing pytest."""

    def unhandled(signum: int, frame: object) -> None:
        raise UnhandledSigterm

    previous = signal.signal(signal.SIGTERM, unhandled)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def live_children(pid: int, cmd_part: bytes) -> list[int]:
    """Live (not zombie) processes whose parent is `pid` and whose command line holds
    `cmd_part`, from /proc."""
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            cmdline = (d / "cmdline").read_bytes()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z" and cmd_part in cmdline:
            found.append(int(d.name))
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_sigterm_stops_a_run_like_ctrl_c_and_exits_143(tmp_path: Path) -> None:
    """`kill` of `teleop run` mid-loop: exit 143, "stopped by SIGTERM" on stderr, its
    estimator service child gone by the time it has exited, and nothing written to --out."""
    out, err_file = tmp_path / "out", tmp_path / "stderr.txt"
    argv = [sys.executable, "-m", "teleop.cli", "run", str(PUSH), "--estimator", "oracle"]
    argv += ["--set", "duration_s=60", "--out", str(out)]  # the progress bar says it runs
    with err_file.open("wb") as err:
        proc = subprocess.Popen(
            argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True
        )
    try:
        wait_until(
            lambda: (
                "push [oracle]" in err_file.read_text(errors="replace") or proc.poll() is not None
            ),
            120,
            "the loop's progress bar",
        )
        assert proc.poll() is None, err_file.read_text(errors="replace")
        children = live_children(proc.pid, b"serve")
        assert len(children) == 1, children  # the estimator service it spawned
        os.kill(proc.pid, signal.SIGTERM)  # to teleop alone, as `kill PID` does
        rc = proc.wait(30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
    err = err_file.read_text(errors="replace")
    assert rc == 128 + signal.SIGTERM, err
    assert "stopped by SIGTERM" in err and "Traceback" not in err
    assert not alive(children[0])  # closed by the run, not left to its parent-pid poll
    assert not out.exists() or not any(out.iterdir())


def test_sigterm_just_as_the_service_child_is_spawned_still_closes_it(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    sigterm_guard: None,
) -> None:
    """SIGTERM landing right after the `estimator serve` child is spawned, before the client
    has recorded it: exit 143 and the child gone when `teleop run` returns (it used to live
    on until its parent-pid watch saw the exit)."""
    from estimator.transport import child_process

    real_output = child_process.ChildOutput
    spawned: list[Any] = []

    def output_then_killed(proc: Any) -> Any:
        spawned.append(proc)
        out = real_output(proc)
        signal.raise_signal(signal.SIGTERM)
        return out

    monkeypatch.setattr(child_process, "ChildOutput", output_then_killed)
    argv = ["run", str(PUSH), "--estimator", "oracle", "--set", "duration_s=0.05"]
    assert main([*argv, "--out", str(tmp_path / "out"), "--quiet"]) == 128 + signal.SIGTERM
    assert "stopped by SIGTERM" in capsys.readouterr().err
    assert len(spawned) == 1 and spawned[0].poll() is not None  # stopped and reaped


def test_sigterm_while_a_run_writes_removes_what_it_wrote(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    sigterm_guard: None,
) -> None:
    """SIGTERM while the plots are written: exit 143 and none of the run's outputs left
    (neither this run's nor an earlier one's; report.json, written last, never came), other
    files kept; a second SIGTERM during that clean-up does not cut it short."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "report.json").write_text("earlier")
    (out / "notes.txt").write_text("mine")
    real_clear = session.clear_outputs
    cleared: list[list[Path]] = []

    def killed_while_plotting(out_dir: Path, *args: object, **kwargs: object) -> None:
        assert not (out_dir / "report.json").exists()  # the earlier one is gone, ours not yet
        (out_dir / "forces.png").write_bytes(b"half")  # a plot written so far
        signal.raise_signal(signal.SIGTERM)

    def clear_again_killed(out_dir: Path) -> list[Path]:
        if cleared:  # the clean-up after the stop
            signal.raise_signal(signal.SIGTERM)
        cleared.append(real_clear(out_dir))
        return cleared[-1]

    monkeypatch.setattr(session, "write_plots", killed_while_plotting)
    monkeypatch.setattr(session, "clear_outputs", clear_again_killed)
    argv = ["run", str(PUSH), "--estimator", "oracle", "--in-process"]
    code = main([*argv, "--set", "duration_s=0.05", "--out", str(out), "--quiet"])
    assert code == 128 + signal.SIGTERM
    assert "stopped by SIGTERM" in capsys.readouterr().err
    assert len(cleared) == 2 and {p.name for p in cleared[1]} == {"scenario.toml", "forces.png"}
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    assert signal.getsignal(signal.SIGTERM) is not signal.SIG_IGN  # the caller's is back


def test_report_json_is_written_last_and_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """report.json marks a complete run: it is written after the plots, and a write that
    fails midway (a full disk, a kill) leaves no report.json nor its temporary file."""
    order: list[str] = []
    real_plots, real_report = session.write_plots, session.write_report
    monkeypatch.setattr(
        session, "write_plots", lambda *a, **k: (order.append("plots"), real_plots(*a, **k))
    )
    monkeypatch.setattr(
        session, "write_report", lambda *a, **k: (order.append("report"), real_report(*a, **k))
    )
    out = tmp_path / "out"
    argv = ["run", str(PUSH), "--estimator", "oracle", "--in-process", "--quiet"]
    assert main([*argv, "--set", "duration_s=0.05", "--out", str(out)]) == 0
    assert order == ["plots", "report"]
    names = ["energy.png", "forces.png", "positions.png", "report.json", "scenario.toml"]
    assert sorted(p.name for p in out.iterdir()) == names

    real_write_text = Path.write_text

    def half_written(self: Path, data: str, *args: Any, **kwargs: Any) -> int:
        real_write_text(self, data[: len(data) // 2])
        raise OSError("No space left on device")

    monkeypatch.setattr(Path, "write_text", half_written)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(OSError, match="No space left"):
        real_report(empty, {"a": 1})
    assert list(empty.iterdir()) == []


def _fake_report(*args: object, **kwargs: object) -> dict[str, Any]:
    """A report with every value the study aggregates."""
    report: dict[str, Any] = {}
    for sec, key, _, _ in study.COLUMNS:
        report.setdefault(sec, {})[key] = 0.5
    return report


@pytest.mark.parametrize("stage", ["run", "plot"])
def test_sigterm_during_a_study_exits_143_without_a_summary(
    stage: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    sigterm_guard: None,
) -> None:
    """`kill` of `teleop study` during a run, or while it writes its summary: exit 143,
    "stopped by SIGTERM", and no study.json, study.md or plot left."""

    def killed(*args: object, **kwargs: object) -> None:
        signal.raise_signal(signal.SIGTERM)

    monkeypatch.setattr(study, "run_scenario", killed if stage == "run" else _fake_report)
    if stage == "plot":
        monkeypatch.setattr(study, "plot_study", killed)
    out = tmp_path / "study"
    code = main(["study", str(PUSH), "--estimators", "oracle", "--out", str(out), "--quiet"])
    assert code == 128 + signal.SIGTERM
    assert "stopped by SIGTERM" in capsys.readouterr().err
    assert not any((out / name).exists() for name in study.STUDY_OUTPUTS)


# --- plots: whole or not at all ---------------------------------------------------------------


def _fake_log(n: int = 200, dt: float = 1e-3) -> RunLog:
    """A run log of `n` ticks with smooth made-up signals."""
    t = np.arange(n) * dt
    wave = np.sin(2 * np.pi * 2.0 * t)[:, None] * np.ones(3)  # (n, 3)
    m = n // 20
    return RunLog(
        dt_s=dt,
        t_s=t,
        x_master_m=0.01 * wave,
        v_master_m_s=0.1 * wave,
        f_hand_N=wave,
        f_display_N=wave,
        f_ideal_N=wave,
        f_env_N=wave,
        x_target_m=0.01 * wave,
        x_ref_m=0.01 * wave,
        x_tool_m=0.01 * wave,
        v_tool_m_s=0.1 * wave,
        wrench_true=np.hstack([wave, 0.1 * wave]),
        wrench_held=np.hstack([wave, 0.1 * wave]),
        energy_J=1e-3 * t,
        pc_active=np.zeros(n, bool),
        pc_damping=np.zeros(n),
        phase=["approach"] * (n // 2) + ["press"] * (n - n // 2),
        tick_wall_s=np.full(n, 1e-4),
        obs_t_s=np.arange(m) * 20 * dt,
        obs_wrench_true=np.zeros((m, 6)),
        obs_wrench_est=np.zeros((m, 6)),
        obs_latency_wall_s=np.full(m, 1e-3),
        obs_delay_sim_s=np.zeros(m),
    )


def _fake_study() -> dict[str, Any]:
    cell = {key: {"mean": 0.5, "std": 0.1, "n": 2} for _, key, _, _ in study.COLUMNS}
    return {"estimators": ["oracle", "zero"], "results": {"push": {"oracle": cell, "zero": cell}}}


def _write_run_plots(out: Path) -> None:
    write_plots(out, _fake_log(), load_scenario(PUSH), "oracle")


def _write_study_plots(out: Path) -> None:
    study.plot_study(_fake_study(), out)


WRITERS = {
    "run": (_write_run_plots, ["energy.png", "forces.png", "positions.png"]),
    "study": (_write_study_plots, ["study_energy.png", "study_nrmse.png"]),
}


@pytest.mark.parametrize("which", WRITERS)
def test_plots_are_whole_pngs_and_leave_no_temporary_file(which: str, tmp_path: Path) -> None:
    """The plot writers leave exactly their PNGs, each a complete PNG file."""
    write, names = WRITERS[which]
    write(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == names
    for name in names:
        data = (tmp_path / name).read_bytes()
        assert data.startswith(PNG_START) and data.endswith(PNG_END), name


@pytest.mark.parametrize("which", WRITERS)
def test_a_plot_that_fails_midway_leaves_no_file_of_its_name(
    which: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """savefig failing after part of the image is out (a full disk, a kill) leaves no file
    under the plot's name, nor a temporary one."""
    from matplotlib.figure import Figure

    def half_written(self: Figure, fname: Any, *args: object, **kwargs: object) -> None:
        Path(fname).write_bytes(PNG_START)
        raise OSError("No space left on device")

    monkeypatch.setattr(Figure, "savefig", half_written)
    write, _ = WRITERS[which]
    with pytest.raises(OSError, match="No space left"):
        write(tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_study_json_is_written_after_its_plots(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """study.json marks a complete summary: when the plots are drawn it is not there yet
    (a SIGKILL then leaves no study.json), and at the end every summary file is."""
    seen: list[bool] = []
    real_plot = study.plot_study

    def plot(doc: dict[str, Any], out: Path) -> None:
        seen.append((out / "study.json").exists())
        real_plot(doc, out)

    monkeypatch.setattr(study, "run_scenario", _fake_report)
    monkeypatch.setattr(study, "plot_study", plot)
    out = tmp_path / "study"
    assert main(["study", str(PUSH), "--estimators", "oracle", "--out", str(out), "--quiet"]) == 0
    assert seen == [False]
    assert all((out / name).is_file() for name in study.STUDY_OUTPUTS)
    assert not list(out.glob("*.tmp"))
