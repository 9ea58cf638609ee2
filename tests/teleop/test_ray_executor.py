"""`--executor ray`: a study and a recording on a Ray cluster (one node on 127.0.0.1, started and
stopped here) give what they give locally; a failed task is tried once more, then named; the
options are refused in a sentence where they do not fit; `import teleop` never imports ray."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from estimator.data.episode_file import list_episodes, read_episode
from teleop import executors
from teleop.cli import EXIT_USAGE, main
from teleop.executors import ExecutorError, RayExecutor, TaskFailedError
from teleop.ray_cluster import LocalRayHead
from teleop.recording import RecordRequest, record_dataset
from tests.teleop.test_record import arrays, tiny

ROOT = Path(__file__).resolve().parents[2]
PUSH = ROOT / "scenarios" / "push.toml"

#: Report entries measured on the wall clock or naming a process: they differ between any two
#: runs of one seed, on one host too.
WALL = {"timing", "link"}
PROCESS = {"run_id", "pid", "first_pid", "endpoint"}


@pytest.fixture(scope="module")
def ray_head() -> Iterator[LocalRayHead]:
    """A Ray head on 127.0.0.1 with 2 CPUs for the module; none of its processes outlive it."""
    head = LocalRayHead(num_cpus=2)
    head.start()
    try:
        with pytest.MonkeyPatch.context() as mp:
            for key, value in head.client_env.items():
                mp.setenv(key, value)
            # ray reads its token settings when first imported: not before they are set
            import ray.cloudpickle

            # The fake tasks below, sent by value, need no import of this module in the workers.
            ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
            yield head
    finally:
        head.stop()
        assert head.pids() == [], "processes of the Ray cluster outlived `stop`"


def _comparable(report: dict[str, Any]) -> dict[str, Any]:
    out = {k: v for k, v in report.items() if k not in WALL}
    out["estimator"] = {k: v for k, v in report["estimator"].items() if k not in PROCESS}
    return out


def test_study_on_ray_gives_the_local_study(
    tmp_path: Path, ray_head: LocalRayHead, capsys: pytest.CaptureFixture[str]
) -> None:
    """Two seeds, each run's estimator in its own zenoh service: study.json rows, reports and
    plots are those of the local study, but for wall-clock figures; a progress bar counts
    the tasks."""
    argv = ["study", str(PUSH), "--estimators", "zero", "--seeds", "2"]
    argv += ["--set", "duration_s=0.4"]
    local, remote = tmp_path / "local", tmp_path / "ray"
    assert main([*argv, "--quiet", "--out", str(local)]) == 0
    capsys.readouterr()
    ray_args = ["--executor", "ray", "--ray-address", ray_head.address]
    assert main([*argv, *ray_args, "--out", str(remote)]) == 0
    captured = capsys.readouterr()
    assert "study: 100%" in captured.err and "2/2" in captured.err
    assert "[2/2] push / zero / seed" in captured.out and "(ran on " in captured.out
    docs = [json.loads((d / "study.json").read_text()) for d in (local, remote)]
    wall = ("runs", "estimate_latency_p50_ms")
    rows = [[{k: v for k, v in r.items() if k not in wall} for r in d["rows"]] for d in docs]
    assert rows[0] == rows[1]
    assert rows[0][0]["position_rmse_m"]["n"] == 2  # both seeds' figures, not None
    assert [r["runs"] for r in docs[1]["rows"]] == [
        [str(remote / "runs" / "push" / "zero" / f"seed{k}") for k in (0, 1)]
    ]
    for k in (0, 1):
        a, b = (d / "runs" / "push" / "zero" / f"seed{k}" for d in (local, remote))
        assert sorted(p.name for p in a.iterdir()) == sorted(p.name for p in b.iterdir())
        reports = [json.loads((d / "report.json").read_text()) for d in (a, b)]
        assert reports[1]["estimator"]["process"] == reports[0]["estimator"]["process"]
        assert _comparable(reports[0]) == _comparable(reports[1])
        for name in ("scenario.toml", "forces.png", "positions.png", "energy.png"):
            assert (a / name).read_bytes() == (b / name).read_bytes(), name
    for name in ("study.md", "study_nrmse.png", "study_energy.png"):
        assert (remote / name).is_file()


def test_record_on_ray_gives_the_local_episodes(tmp_path: Path, ray_head: LocalRayHead) -> None:
    """Two episodes as Ray tasks, their files written here: every array and the metadata are
    those recorded locally; only `wall_time_s` (the wall clock at each sample) differs."""
    scns = tiny(tmp_path)
    local = record_dataset(RecordRequest(scns, tmp_path / "local", episodes=2, progress=False))
    remote = record_dataset(
        RecordRequest(
            scns,
            tmp_path / "ray",
            episodes=2,
            progress=False,
            executor="ray",
            ray_address=ray_head.address,
        )
    )
    assert [r.episode_id for r in local.recorded] == [r.episode_id for r in remote.recorded]
    assert [r.n_samples for r in local.recorded] == [r.n_samples for r in remote.recorded]
    files = [list_episodes(tmp_path / d) for d in ("local", "ray")]
    assert [f.name for f in files[0]] == [f.name for f in files[1]] and len(files[0]) == 2
    for f1, f2 in zip(*files, strict=True):
        a1, a2 = arrays(f1), arrays(f2)
        for k in a1:
            np.testing.assert_array_equal(a1[k], a2[k], err_msg=f"{f1.name} {k}")
        e1, e2 = read_episode(f1), read_episode(f2)
        assert e1.meta == e2.meta
        assert not np.array_equal(e1.wall_time_s, e2.wall_time_s)  # the one that may differ
    assert not list((tmp_path / "ray").glob("*.tmp"))


# --- retries and refusals (fake tasks, the same cluster) ------------------------------------


def _flaky(item: tuple[str, str, int]) -> str:
    """Fails the first `failures` attempts at `name`, counted in files under `folder`: by an
    exception, or for a name starting with "crash" by its process dying on the spot."""
    folder, name, failures = item
    tries = Path(folder) / name
    tries.mkdir(exist_ok=True)
    attempt = len(list(tries.iterdir())) + 1
    (tries / str(attempt)).touch()
    if attempt <= failures:
        if name.startswith("crash"):
            os._exit(3)
        raise RuntimeError(f"boom {name} {attempt}")
    return f"{name} done at attempt {attempt}"


def test_a_task_failing_once_is_retried_and_one_failing_twice_is_named(
    tmp_path: Path, ray_head: LocalRayHead, capsys: pytest.CaptureFixture[str]
) -> None:
    """Each failed attempt, an exception or a worker that died, is noted and tried again
    once; the task that failed both times is named in TaskFailedError, raised after the
    others' results came."""
    tasks = (("ok", 0), ("once", 1), ("crash", 1), ("always", 9))
    items = [(str(tmp_path), name, n) for name, n in tasks]
    got: dict[int, str] = {}
    with RayExecutor(ray_head.address) as ex:
        with pytest.raises(TaskFailedError) as err:
            for i, result in ex.run(_flaky, items, [n for _, n, _ in items]):
                got[i] = result
        retried = sorted(ex.retries, key=lambda f: f.index)
    assert [(f.label, f.attempt) for f in retried] == [("once", 1), ("crash", 1), ("always", 1)]
    assert retried[1].error.startswith("WorkerCrashedError: The worker died unexpectedly")
    assert got == {
        0: "ok done at attempt 1",
        1: "once done at attempt 2",
        2: "crash done at attempt 2",
    }
    (failure,) = err.value.failures
    assert (failure.index, failure.label, failure.attempt) == (3, "always", 2)
    assert failure.error.startswith("RuntimeError: boom always 2 (node 127.0.0.1)")
    assert "always: RuntimeError: boom always 2" in str(err.value)
    assert "in _flaky" in str(err.value)  # the task's traceback
    assert len(list((tmp_path / "always").iterdir())) == 2  # tried twice, not more
    notes = capsys.readouterr().err
    assert "teleop: once failed (RuntimeError: boom once 1 (node 127.0.0.1)); trying it " in notes
    assert "(attempt 2 of 2)" in notes


def test_a_node_with_other_inputs_or_other_code_is_refused(
    tmp_path: Path, ray_head: LocalRayHead, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Before any task: an input file whose contents differ on a node, and a node that runs
    other project code, stop the executor with a message naming the node and the cause."""
    scenario = tmp_path / "s.toml"
    scenario.write_text("name = 'a'\n")
    ex = RayExecutor(ray_head.address, [scenario])
    scenario.write_text("name = 'b'\n")  # what the node reads is no longer what was named
    with pytest.raises(
        ExecutorError, match=r"node 127\.0\.0\.1 .*lacks these input files.*s\.toml"
    ):
        ex.connect()
    monkeypatch.setattr(executors, "project_fingerprint", lambda: "0123456789abcdef")
    with pytest.raises(ExecutorError, match="runs other project code than this host"):
        RayExecutor(ray_head.address).connect()


# --- without a cluster -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "args,message",
    [
        (["--ray-address", "127.0.0.1:1"], "--ray-address names the Ray cluster of --executor ray"),
        (["--executor", "ray", "--jobs", "2"], "--jobs 2 starts processes on this host"),
        (["--executor", "ray", "--ray-address", " "], "--ray-address is empty"),
        (["--executor", "ray", "--ray-address", "127.0.0.1:1"], "cannot reach the Ray cluster"),
    ],
)
def test_study_executor_options_that_do_not_fit_are_refused(
    tmp_path: Path, args: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """Exit code 2 with a sentence, before any run and before the output folder is made."""
    out = tmp_path / "study"
    assert main(["study", str(PUSH), "--quiet", "--out", str(out), *args]) == EXIT_USAGE
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_record_workers_with_ray_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`teleop record`: --workers 2 with ray, and --ray-address alone, exit 2 with a sentence
    before anything is recorded."""
    out = tmp_path / "rec"
    argv = ["record", *map(str, tiny(tmp_path)), "--episodes", "1", "--out", str(out)]
    assert main([*argv, "--executor", "ray", "--workers", "2"]) == EXIT_USAGE
    assert "--workers 2 starts processes on this host" in capsys.readouterr().err
    assert main([*argv, "--ray-address", "127.0.0.1:1"]) == EXIT_USAGE
    assert "give --executor ray too" in capsys.readouterr().err
    assert not out.exists()


def test_without_ray_installed_the_executor_says_how_to_install_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """No ray: ExecutorError naming the extra to install, not an ImportError."""
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(ExecutorError, match=r"pip install '\.\[ray\]'"):
        RayExecutor().connect()


def test_import_teleop_never_imports_ray() -> None:
    """The package, its CLI (every verb's options) and the study and recording modules load
    without ray: it is an optional extra, imported when a Ray executor connects."""
    probe = (
        "import sys\nimport teleop, teleop.study, teleop.recording, teleop.executors\n"
        "from teleop.cli import build_parser\nbuild_parser()\nprint('ray' in sys.modules)"
    )
    done = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False"
