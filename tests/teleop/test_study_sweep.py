"""`teleop study` sweeps (`--set KEY=V1,V2,...`), parallel runs (`--jobs`) and the delay
figure."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from robots.config import ConfigError
from teleop import study
from teleop.cli import EXIT_USAGE, main
from teleop.session import RunRequest

ROOT = Path(__file__).resolve().parents[2]
PUSH = ROOT / "scenarios" / "push.toml"


@pytest.fixture
def no_simulation(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any simulation fails the test: what it checks must be refused before one starts."""

    def simulate(*args: object, **kwargs: object) -> None:
        pytest.fail("a simulation started")

    monkeypatch.setattr("teleop.session.simulate", simulate)


def _request(out: Path, overrides: list[str], **kw: Any) -> study.StudyRequest:
    return study.StudyRequest([str(PUSH)], ["oracle", "zero"], 1, out, {}, overrides, **kw)


# --- parsing ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "raw,parts",
    [
        ("0,50,100", ["0", "50", "100"]),
        (" 0 , 50 ", ["0", "50"]),
        ("[0.5,0,0.1]", ["[0.5,0,0.1]"]),
        ("[0.5,0,0.1],[0.5,0,0.2]", ["[0.5,0,0.1]", "[0.5,0,0.2]"]),
        ("{a = 1, b = [2, 3]},{a = 4}", ["{a = 1, b = [2, 3]}", "{a = 4}"]),
        ('"a,b"', ['"a,b"']),
        ("'a,b',c", ["'a,b'", "c"]),
        ('"a\\",b",c', ['"a\\",b"', "c"]),
        ("rcnn", ["rcnn"]),
    ],
)
def test_split_keeps_commas_inside_brackets_and_strings(raw: str, parts: list[str]) -> None:
    assert study.split_top_level(raw) == parts


def test_no_sweep_is_one_point_with_the_overrides_as_given() -> None:
    overrides = ["duration_s=0.5", "scaling.offset_m=[0.5,0,0.1]", 'arm.name="a,b"']
    assert study.sweep_axes(overrides) == {}
    (point,) = study.sweep_points(overrides)
    assert point.overrides == tuple(overrides) and point.tag == "" and point.values == {}


def test_two_sweeps_make_their_cross_product_in_order() -> None:
    overrides = [
        "clock.latency_ms=0,50",
        "duration_s=0.5",
        "feedback.passivity.enabled = true,false",
    ]
    points = study.sweep_points(overrides)
    assert [p.values for p in points] == [
        {"clock.latency_ms": 0, "feedback.passivity.enabled": True},
        {"clock.latency_ms": 0, "feedback.passivity.enabled": False},
        {"clock.latency_ms": 50, "feedback.passivity.enabled": True},
        {"clock.latency_ms": 50, "feedback.passivity.enabled": False},
    ]
    # each swept --set replaced by its value where it stood: later --sets still win
    assert points[1].overrides == (
        "clock.latency_ms=0",
        "duration_s=0.5",
        "feedback.passivity.enabled=false",
    )
    assert points[2].tag == "clock.latency_ms=50,feedback.passivity.enabled=true"


def test_tags_are_folder_names() -> None:
    points = study.sweep_points(['arm.name="a b/c",x', "scaling.offset_m=[0.5,0,0.1],[0,0,0]"])
    tags = [p.tag for p in points]
    assert tags[0] == "arm.name=a_b_c,scaling.offset_m=_0.5,0,0.1_"
    assert all("/" not in t and " " not in t for t in tags)
    assert points[0].values["scaling.offset_m"] == [0.5, 0, 0.1]
    long = study.sweep_points([f"arm.name={'x' * 200},y"])[0].tag
    assert len(long) <= study._TAG_MAX


@pytest.mark.parametrize(
    "overrides,message",
    [
        (["clock.latency_ms=0,,50"], "empty value"),
        (["clock.latency_ms=0,50,"], "empty value"),
        (["clock.latency_ms=0,50,0"], "names 0 twice"),
        (["clock.latency_ms=0,50", "clock.latency_ms=10"], "set again"),
        (['arm.name="a b",a_b'], "one folder"),
        (["clock.latency_ms=0,5x"], "not a TOML value"),
    ],
)
def test_bad_sweeps_name_their_key(overrides: list[str], message: str) -> None:
    with pytest.raises(ConfigError, match=message) as info:
        study.sweep_points(overrides)
    assert info.value.key.split(", ")[0] in ("clock.latency_ms", "arm.name")


def test_runs_of_a_sweep_point_lie_under_its_tag_and_without_one_as_before(
    tmp_path: Path,
) -> None:
    req = _request(tmp_path, ["clock.latency_ms=0,50"], in_process=True)
    point = study.sweep_points(req.overrides)[1]
    rr = study.run_request(req, str(PUSH), "oracle", 2, point)
    assert rr.out == tmp_path / "runs" / "push" / "oracle" / "clock.latency_ms=50" / "seed2"
    assert rr.overrides == ["clock.latency_ms=50"] and rr.in_process
    plain = study.run_request(_request(tmp_path, ["duration_s=1"]), str(PUSH), "oracle", 0)
    assert plain.out == tmp_path / "runs" / "push" / "oracle" / "seed0"
    assert plain.overrides == ["duration_s=1"] and not plain.in_process


def test_run_argv_is_the_teleop_run_of_the_request(tmp_path: Path) -> None:
    rr = RunRequest(
        PUSH, tmp_path, "armax", "m.json", seed=3, overrides=["a=1", "b=-2"], in_process=True
    )
    assert study.run_argv(rr)[1:] == [
        "-m",
        "teleop.cli",
        "run",
        str(PUSH),
        f"--out={tmp_path}",
        "--estimator=armax",
        "--model=m.json",
        "--seed=3",
        "--set=a=1",
        "--set=b=-2",
        "--in-process",
        "--quiet",
    ]


# --- checks before the first run ------------------------------------------------------------


@pytest.mark.parametrize(
    "sweep,message",
    [
        ("clock.latency_ms=0,-5", "clock.latency_ms"),
        ("clock.latency_ms=0,5x", "clock.latency_ms"),
        ("feedback.passivity.enabled=true,maybe", "feedback.passivity.enabled"),
        ("feedback.passivity.mode=off,sideways", "feedback.passivity.mode"),
    ],
)
def test_a_bad_value_in_a_sweep_stops_the_study_before_its_first_run(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    no_simulation: None,
    sweep: str,
    message: str,
) -> None:
    out = tmp_path / "study"
    argv = ["study", str(PUSH), "--estimators", "oracle", "--quiet", "--out", str(out)]
    assert main([*argv, "--set", "duration_s=0.2", "--set", sweep]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert err.startswith("teleop study: error:") and message in err and "Traceback" not in err
    assert not out.exists()


def test_jobs_below_one_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "study"
    argv = ["study", str(PUSH), "--jobs", "0", "--quiet", "--out", str(out)]
    assert main(argv) == EXIT_USAGE
    assert "--jobs must be at least 1" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="--jobs"):
        study.check_study(_request(out, [], jobs=0))


# --- rows, table and figures (fake runs) ----------------------------------------------------


def _fake_report(rr: RunRequest) -> dict[str, Any]:
    """A report whose values follow the run's latency, passivity and estimator."""
    values = dict(o.split("=", 1) for o in rr.overrides)
    latency = float(values.get("clock.latency_ms", 0))
    damped = values.get("feedback.passivity.enabled", "true") == "true"
    k = 1.0 if rr.estimator == "oracle" else 2.0
    report: dict[str, Any] = {}
    for sec, key, _, _ in study.COLUMNS:
        report.setdefault(sec, {})[key] = 0.5
    report["transparency"]["force_nrmse"] = 0.1 * k + latency / 400
    report["stability"]["min_energy_J"] = -latency * k * (1e-5 if damped else 1e-3)
    report["stability"]["passive"] = damped or latency == 0
    return report


SWEEP = ["duration_s=0.2", "clock.latency_ms=0,100,400", "feedback.passivity.enabled=true,false"]


def test_rows_carry_the_swept_values_and_the_table_shows_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(study, "run_scenario", _fake_report)
    out = tmp_path / "study"
    doc = study.run_study(_request(out, SWEEP, progress=False))
    assert doc["sweep"] == {
        "clock.latency_ms": [0, 100, 400],
        "feedback.passivity.enabled": [True, False],
    }
    on_disk = json.loads((out / "study.json").read_text())
    rows = on_disk["rows"]
    assert len(rows) == 2 * 3 * 2
    row = rows[3]  # oracle, latency 100, passivity off
    assert row["scenario"] == "push" and row["estimator"] == "oracle"
    assert row["sweep"] == {"clock.latency_ms": 100, "feedback.passivity.enabled": False}
    assert row["tag"] == "clock.latency_ms=100,feedback.passivity.enabled=false"
    assert row["min_energy_J"]["mean"] == pytest.approx(-0.1)
    assert row["runs"] == [str(out / "runs" / "push" / "oracle" / row["tag"] / "seed0")]
    assert on_disk["results"]["push"]["oracle"][row["tag"]]["min_energy_J"] == row["min_energy_J"]
    md = (out / "study.md").read_text()
    assert "| scenario | estimator | clock.latency_ms | feedback.passivity.enabled | force" in md
    assert "| push | oracle | 100 | false | 0.350 |" in md
    for name in (*study.STUDY_OUTPUTS, "study_delay_push.png"):
        assert (out / name).is_file(), name


def test_without_a_sweep_rows_and_results_are_as_before(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(study, "run_scenario", _fake_report)
    out = tmp_path / "study"
    doc = study.run_study(_request(out, ["duration_s=0.2"], progress=False))
    assert doc["sweep"] == {} and set(doc["results"]["push"]) == {"oracle", "zero"}
    assert doc["results"]["push"]["oracle"]["force_nrmse"]["mean"] == pytest.approx(0.1)
    assert [(r["estimator"], r["sweep"], r["tag"]) for r in doc["rows"]] == [
        ("oracle", {}, ""),
        ("zero", {}, ""),
    ]
    assert not list(out.glob("study_delay_*.png"))  # no latency swept: no delay figure


def test_delay_figure_has_a_row_per_metric_and_a_column_per_mode(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(study, "run_scenario", _fake_report)
    doc = study.run_study(_request(tmp_path / "study", SWEEP, progress=False))
    figures: dict[str, Any] = {}
    monkeypatch.setattr(study, "save_figure", lambda fig, path: figures.setdefault(path.name, fig))
    study.plot_delay(doc, tmp_path)
    fig = figures["study_delay_push.png"]
    assert len(fig.axes) == 4  # 2 rows x 2 values of the passivity switch
    titles = [ax.get_title() for ax in fig.axes]
    assert titles == [
        "min energy E(n), enabled = true",
        "min energy E(n), enabled = false",
        "force NRMSE, enabled = true",
        "force NRMSE, enabled = false",
    ]
    (legend,) = fig.legends
    labels = [t.get_text() for t in legend.get_texts()]
    assert labels == ["oracle", "zero", "−1 mJ (ε's floor)", "NRMSE 1: no feedback"]
    line = fig.axes[1].get_lines()[0]  # oracle, passivity off: −0.1 J at 100 ms
    assert list(line.get_xdata()) == [0, 100, 400]
    assert line.get_ydata()[1] == pytest.approx(-100.0)  # [mJ]
    assert fig.axes[0].get_yscale() == "symlog"  # −400 mJ beside −0.004 mJ
    import matplotlib.pyplot as plt

    plt.close("all")


def test_the_passivity_mode_makes_the_columns_and_another_key_the_line_styles(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """feedback.passivity.mode gives the columns wherever it stands among the sweeps; a
    further swept key draws a line style per value, in the estimator's colour."""
    monkeypatch.setattr(study, "run_scenario", _fake_report)
    overrides = [
        "feedback.passivity.enabled=true,false",
        "clock.latency_ms=0,100",
        "feedback.passivity.mode=off,master,bilateral",
    ]
    doc = study.run_study(_request(tmp_path / "study", overrides, progress=False))
    figures: dict[str, Any] = {}
    monkeypatch.setattr(study, "save_figure", lambda fig, path: figures.setdefault(path.name, fig))
    study.plot_delay(doc, tmp_path)
    fig = figures["study_delay_push.png"]
    assert [ax.get_title() for ax in fig.axes[:3]] == [
        f"min energy E(n), mode = {m}" for m in ("off", "master", "bilateral")
    ]
    lines = fig.axes[0].get_lines()[:4]
    assert [ln.get_label() for ln in lines] == [
        "oracle (enabled=true)",
        "oracle (enabled=false)",
        "zero (enabled=true)",
        "zero (enabled=false)",
    ]
    assert lines[0].get_color() == lines[1].get_color() != lines[2].get_color()
    assert lines[0].get_linestyle() != lines[1].get_linestyle()
    import matplotlib.pyplot as plt

    plt.close("all")


def test_a_latency_sweep_alone_draws_one_column(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(study, "run_scenario", _fake_report)
    out = tmp_path / "study"
    study.run_study(_request(out, ["clock.latency_ms=0,50"], progress=False))
    assert (out / "study_delay_push.png").is_file()
    figures: dict[str, Any] = {}
    monkeypatch.setattr(study, "save_figure", lambda fig, path: figures.setdefault(path.name, fig))
    study.plot_delay(json.loads((out / "study.json").read_text()), tmp_path)
    axes = figures["study_delay_push.png"].axes
    assert [ax.get_title() for ax in axes] == ["min energy E(n)", "force NRMSE"]
    import matplotlib.pyplot as plt

    plt.close("all")


def test_a_new_study_removes_an_earlier_ones_delay_figures(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "study"
    out.mkdir()
    (out / "study_delay_old.png").write_text("stale")

    def stopped(rr: RunRequest) -> dict[str, Any]:
        raise KeyboardInterrupt

    monkeypatch.setattr(study, "run_scenario", stopped)
    with pytest.raises(KeyboardInterrupt):
        study.run_study(_request(out, ["clock.latency_ms=0,50"], progress=False))
    assert not (out / "study_delay_old.png").exists()


def test_the_progress_bar_counts_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(study, "run_scenario", _fake_report)
    study.run_study(_request(tmp_path / "study", ["clock.latency_ms=0,50"]))
    captured = capsys.readouterr()
    assert "study: 100%" in captured.err and "4/4" in captured.err
    assert "[4/4] push / zero / clock.latency_ms=50 / seed 0" in captured.out


# --- parallel runs --------------------------------------------------------------------------


def test_a_failed_run_process_stops_the_others_and_names_the_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """With --jobs, a `teleop run` process that fails ends the study (exit 1, its output's
    tail in the message) and the runs still going are stopped, not waited for."""

    def argv(rr: RunRequest) -> list[str]:
        if rr.estimator == "zero":
            code = "import sys, time; time.sleep(0.3); print('boom'); sys.exit(5)"
        else:
            code = "import time; time.sleep(60)"
        return [sys.executable, "-c", code]

    monkeypatch.setattr(study, "run_argv", argv)
    out = tmp_path / "study"
    t0 = time.monotonic()
    argv_ = ["study", str(PUSH), "--estimators", "oracle,zero", "--jobs", "2", "--quiet"]
    assert main([*argv_, "--set", "duration_s=0.2", "--out", str(out)]) == 1
    assert time.monotonic() - t0 < 30
    err = capsys.readouterr().err
    assert "teleop study: error: the run into" in err and "zero" in err
    assert "exit code 5" in err and "boom" in err
    assert not (out / "study.json").exists()


def test_jobs_2_gives_the_numbers_of_jobs_1(tmp_path: Path) -> None:
    """Two runs at once, each its own `teleop run` process, give the study.json rows of the
    same study run one after the other in this process (lockstep runs, same seeds), all
    but the estimate latency, which is measured on the wall clock."""
    docs = []
    for jobs in (1, 2):
        out = tmp_path / f"jobs{jobs}"
        argv = ["study", str(PUSH), "--estimators", "oracle", "--in-process", "--quiet"]
        argv += ["--set", "duration_s=1.8", "--set", "clock.latency_ms=0,50"]
        assert main([*argv, "--jobs", str(jobs), "--out", str(out)]) == 0
        docs.append(json.loads((out / "study.json").read_text()))
        assert (out / "study_delay_push.png").is_file()
        assert (out / "runs" / "push" / "oracle" / "clock.latency_ms=50" / "seed0").is_dir()
    wall = ("runs", "estimate_latency_p50_ms")
    rows = [[{k: v for k, v in r.items() if k not in wall} for r in d["rows"]] for d in docs]
    assert rows[0] == rows[1]
    assert any(r["force_nrmse"]["mean"] is not None for r in rows[0])  # in contact
