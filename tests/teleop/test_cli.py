"""The `teleop` command line: help, usage errors (exit code 2, no traceback, nothing written)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from teleop.cli import EXIT_USAGE, main, summary_text

ROOT = Path(__file__).resolve().parents[2]
PUSH = ROOT / "scenarios" / "push.toml"


def test_console_script_prints_help():
    """The installed `teleop` entry point runs and lists the run command."""
    exe = Path(sys.executable).parent / "teleop"
    done = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0
    assert "run" in done.stdout and "Example: teleop run" in done.stdout


def test_run_help_names_every_option(capsys):
    """`teleop run --help` documents the options the README uses."""
    with pytest.raises(SystemExit) as info:
        main(["run", "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    for option in (
        "--estimator",
        "--model",
        "--clock",
        "--seed",
        "--set",
        "--out",
        "--video",
        "--in-process",
        "--estimator-endpoint",
        "--quiet",
    ):
        assert option in out


@pytest.mark.parametrize(
    "argv",
    [[], ["run"], ["run", str(PUSH)], ["run", str(PUSH), "--out", "x", "--clock", "sundial"]],
    ids=["no-command", "no-scenario", "no-out", "bad-clock"],
)
def test_bad_arguments_exit_2(argv, capsys):
    """argparse errors are usage errors: exit code 2 with a usage line."""
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == EXIT_USAGE
    assert "usage:" in capsys.readouterr().err


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--estimator", "nope"], "unknown estimator 'nope'; available:"),
        (["--estimator", "nope", "--in-process"], "unknown estimator 'nope'; available:"),
        (["--model", "/no/such/model.safetensors"], "model file not found"),
        (["--set", "clock.kind=sundial"], "clock.kind"),
    ],
    ids=["estimator", "estimator-in-process", "model", "set"],
)
def test_usage_errors_exit_2_and_write_nothing(tmp_path, capsys, extra, message):
    """An unknown estimator, a missing model, a bad value: exit 2, one line, no output folder."""
    out = tmp_path / "out"
    assert main(["run", str(PUSH), "--quiet", "--out", str(out), *extra]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert err.startswith("teleop run: error:") and message in err
    assert "Traceback" not in err
    assert not out.exists()


def test_missing_scenario_file_exits_2(tmp_path, capsys):
    """A scenario path that does not exist is named in the error."""
    missing = tmp_path / "nope.toml"
    assert main(["run", str(missing), "--out", str(tmp_path / "out")]) == EXIT_USAGE
    assert str(missing) in capsys.readouterr().err


def test_summary_prints_undefined_values_as_na():
    """The run summary copes with null metrics (e.g. `zero`: no lag, no NRMSE reference)."""
    report = {
        "scenario": "free_space",
        "estimator": {"name": "zero", "process": "in-process"},
        "clock": "lockstep",
        "seed": 0,
        "duration_s": 2.0,
        "transparency": {
            "force_rmse_N": 0.0,
            "force_nrmse": None,
            "force_pcc": 0.0,
            "lag_ms": None,
            "position_rmse_m": None,
        },
        "stability": {
            "passive": True,
            "min_energy_J": 0.0,
            "oscillation_index": 0.0,
            "pc_active_fraction": None,
        },
        "safety": {"max_display_force_N": 0.0},
        "ground_truth": {"peak_force_N": 0.0},
        "timing": {
            "tick_p50_ms": 1.0,
            "tick_p99_ms": 2.0,
            "realtime_factor": None,
            "estimate_latency_p50_ms": None,
        },
        "faults": {"estimator_outages": 1, "estimator_restarts": 1, "rejected_messages": 0},
    }
    text = summary_text(report)
    assert "NRMSE n/a" in text and "lag n/a" in text and "position RMSE n/a" in text
    assert "real-time factor n/a" in text
    assert "outages 1" in text  # faults get their own line when there were any
    assert "by the standby" not in text  # named only when a standby took over
    report["faults"]["standby_takeovers"] = 1
    assert "(0 cold, 1 by the standby, 0 observations replayed)" in summary_text(report)
    report["faults"] = {
        "estimator_outages": 0,
        "estimator_restarts": 0,
        "rejected_messages": 0,
        "lost_in_transit": 2,
    }
    assert "lost in transit 2" in summary_text(report)  # a loss alone gets the line too
    report["faults"]["lost_in_transit"] = 0
    assert "faults:" not in summary_text(report)
    assert "PC (master) active 0.0 %" in summary_text(report)  # a report without the mode key
    report["stability"].update(passivity_mode="bilateral", slave_pc_active_fraction=0.125)
    report["transparency"]["position_drift_m"] = 0.0031
    text = summary_text(report)
    assert "PC (bilateral) active" in text
    assert "slave side active 12.5 %, drift up to 3.10 mm" in text


def test_learned_estimator_without_model_uses_the_shipped_one(tmp_path: Path) -> None:
    """`teleop run ... --estimator rcnn` with no --model picks models/rcnn_compact_IIIA.json
    when it is there; a named model, an estimator without one, or a missing file pick none."""
    from teleop.scenario import load_scenario
    from teleop.session import default_model

    models = tmp_path / "models"
    models.mkdir()
    (models / "rcnn_compact_IIIA.json").write_text("{}")
    rcnn = load_scenario(PUSH, ['estimator.name="rcnn"'])
    assert default_model(rcnn, models) == models / "rcnn_compact_IIIA.json"
    named = load_scenario(PUSH, ['estimator.name="rcnn"', f'estimator.model="{PUSH}"'])
    assert default_model(named, models) is None
    assert default_model(load_scenario(PUSH, ['estimator.name="oracle"']), models) is None
    tool = load_scenario(PUSH, ['estimator.name="tool-lstm"'])
    assert default_model(tool, models) is None  # no tool_lstm_IA.json there


def test_a_video_model_shown_another_tissue_look_is_noted(tmp_path: Path) -> None:
    """`teleop run` notes (stderr and report) when the scenario draws another tissue look
    than the video model's training frames showed; not for tool-only models, models that do
    not say, or files that are not model JSON (loading reports those)."""
    from estimator.model_info import MODEL_FORMAT
    from teleop.session import scene_mismatch

    def model(name: str, case: str, textures: object) -> Path:
        data = {} if textures is None else {"tissue_textures": textures}
        doc = {
            "format": MODEL_FORMAT,
            "model_type": "rcnn",
            "config": {"case": case},
            "meta": {"data": data},
        }
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(doc))
        return path

    video = model("video", "III", ["grid"])
    note = scene_mismatch(str(video), "blotch")
    assert note is not None and "'grid'" in note and "'blotch'" in note
    assert scene_mismatch(str(tmp_path / "video"), "blotch") == note  # the stem, as --model
    assert scene_mismatch(str(video), "grid") is None
    assert scene_mismatch(str(model("tool", "I", ["grid"])), "blotch") is None
    assert scene_mismatch(str(model("old", "III", None)), "blotch") is None
    (tmp_path / "bad.json").write_text("{not json")
    assert scene_mismatch(str(tmp_path / "bad.json"), "blotch") is None


def test_the_shipped_rcnn_says_what_it_learned_from() -> None:
    """The shipped RCNN records the tissue look of its training frames, and the default
    scene draws that look."""
    from estimator.model_info import describe_model, scene_mismatch
    from robots.scene_config import TissueConfig

    info = describe_model(ROOT / "models" / "rcnn_compact_IIIA.json")
    assert info.tissue_textures == (TissueConfig().texture,) == ("grid",)
    assert scene_mismatch(info, ["grid"]) is None
    assert scene_mismatch(info, ["blotch"]) is not None


# --- bad input is refused before anything runs ----------------------------------------------


@pytest.fixture
def no_simulation(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any simulation fails the test: what it checks must be refused before one starts."""

    def simulate(*args: object, **kwargs: object) -> None:
        pytest.fail("a simulation started")

    monkeypatch.setattr("teleop.session.simulate", simulate)


def refused(argv: list[str], capsys: pytest.CaptureFixture[str], *messages: str) -> str:
    """Run `teleop ARGV`, which must exit 2 with one error line naming every message."""
    assert main(argv) == EXIT_USAGE
    err = capsys.readouterr().err
    assert err.startswith(f"teleop {argv[0]}: error:") and "Traceback" not in err
    for m in messages:
        assert m in err
    return err


@pytest.mark.parametrize("command", ["run", "study"])
@pytest.mark.parametrize("under", [False, True], ids=["file", "under-file"])
def test_out_that_is_or_lies_under_a_file_is_refused(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    no_simulation: None,
    command: str,
    under: bool,
) -> None:
    """--out naming a file, or a folder inside one, exits 2 naming the file; it is left as is."""
    afile = tmp_path / "afile"
    afile.write_text("keep")
    out = afile / "sub" if under else afile
    reason = "is a file" if under else "exists and is not a folder"
    refused([command, str(PUSH), "--quiet", "--out", str(out)], capsys, str(afile), reason)
    assert afile.read_text() == "keep"


@pytest.mark.parametrize(
    "extra,messages",
    [
        (["--seed", "-1"], ["seed", "must be >= 0, got -1"]),
        (["--set", "seed=-1"], ["seed", "must be >= 0, got -1"]),
        (["--estimator-endpoint", "foo"], ["endpoint 'foo' is not of the form PROTO/HOST:PORT"]),
        (
            ["--estimator", "oracle", "--model", str(ROOT / "models" / "rcnn_compact_IIIA.json")],
            ["estimator.model", "'oracle' takes no model file"],
        ),
        (["--estimator", "zero", "--set", f'estimator.model="{PUSH}"'], ["'zero' takes no model"]),
        (["--set", "scaling.force_scale=[1,"], ["scaling.force_scale", "is not a TOML value"]),
    ],
    ids=["seed", "set-seed", "endpoint", "model-for-oracle", "model-for-zero", "set-not-toml"],
)
def test_bad_run_input_exits_2_before_running(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    no_simulation: None,
    extra: list[str],
    messages: list[str],
) -> None:
    """A negative seed, a malformed endpoint, a model for a model-less estimator and a --set
    value that is not TOML exit 2 naming what is wrong, before a run starts or a file is made."""
    out = tmp_path / "out"
    refused(["run", str(PUSH), "--quiet", "--out", str(out), *extra], capsys, *messages)
    assert not out.exists()


@pytest.mark.parametrize(
    "extra,messages",
    [
        (["--estimators", "oracle,foo"], ["unknown estimator 'foo'"]),
        (
            ["--estimators", "oracle,rcnn", "--model-for", "rcnn=/no/such/model.json"],
            ["model file not found: /no/such/model.json"],
        ),
        (["--estimators", "oracle", "--set", "scaling.foo=1"], ["scaling.foo", "unknown key"]),
        # record_push has four cameras, push one: the first scenario's cells would run
        (["--estimators", "oracle", "--set", "cameras.1.width=64"], ["cameras.1", "no such"]),
        (["--estimators", "oracle,zero", "--model-for", f"zero={PUSH}"], ["'zero' takes no"]),
    ],
    ids=["estimator", "model", "set", "set-second-scenario", "model-for-model-less"],
)
def test_study_checks_every_cell_before_the_first_run(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    no_simulation: None,
    extra: list[str],
    messages: list[str],
) -> None:
    """A bad estimator, model or override in any cell stops the study before its first run
    (the good oracle cell included) and leaves no output folder."""
    out = tmp_path / "study"
    scenarios = [str(ROOT / "scenarios" / "record_push.toml"), str(PUSH)]
    refused(["study", *scenarios, "--quiet", "--out", str(out), *extra], capsys, *messages)
    assert not out.exists()


def test_study_refuses_two_scenarios_of_one_name_and_an_estimator_twice(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], no_simulation: None
) -> None:
    """Two scenario files with the same stem (which keys the runs and rows) or an estimator
    named twice exit 2 naming them; nothing is written."""
    other = tmp_path / "elsewhere" / PUSH.name
    other.parent.mkdir()
    other.write_text(PUSH.read_text())
    out = tmp_path / "study"
    argv = ["study", str(PUSH), str(other), "--estimators", "oracle", "--quiet", "--out"]
    refused([*argv, str(out)], capsys, str(PUSH), str(other), "share the name 'push'")
    argv = ["study", str(PUSH), "--estimators", "oracle,zero,oracle", "--quiet", "--out"]
    refused([*argv, str(out)], capsys, "names one twice")
    assert not out.exists()


def test_a_folder_where_a_run_writes_a_file_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], no_simulation: None
) -> None:
    """A folder named report.json (or any run output) in --out exits 2 naming it, before the
    run, and the folder is left as is."""
    out = tmp_path / "out"
    (out / "report.json").mkdir(parents=True)
    refused(["run", str(PUSH), "--quiet", "--out", str(out)], capsys, "report.json", "in the way")
    assert sorted(p.name for p in out.iterdir()) == ["report.json"]


@pytest.mark.parametrize("command", ["run", "study", "record"])
def test_an_empty_out_is_refused(
    capsys: pytest.CaptureFixture[str], no_simulation: None, command: str
) -> None:
    """--out "" (which would write into the current folder) exits 2 naming --out."""
    with pytest.raises(SystemExit) as info:
        main([command, str(PUSH), "--quiet", "--out", ""])
    assert info.value.code == EXIT_USAGE
    assert "argument --out: must name a path" in capsys.readouterr().err


def test_the_shipped_model_is_found_from_another_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Run from a folder without models/, a learned estimator still gets the shipped model
    (through importlib.resources: the checkout's models/ here, the installed copy in a
    wheel), and a shipped scenario is found by its scenarios/NAME.toml path."""
    from teleop.scenario import find_scenario, load_scenario
    from teleop.session import default_model

    monkeypatch.chdir(tmp_path)
    rcnn = load_scenario(PUSH, ['estimator.name="rcnn"'])
    assert default_model(rcnn) == (ROOT / "models" / "rcnn_compact_IIIA.json").resolve()
    assert find_scenario("scenarios/push.toml").resolve() == PUSH.resolve()
    assert load_scenario("scenarios/push.toml").name == "push"
    with pytest.raises(FileNotFoundError, match="scenario file not found"):
        find_scenario("scenarios/no_such.toml")


def test_record_refuses_a_scenario_without_record_ranges(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`teleop record` on push.toml (no [record] table) exits 2 naming the table, writes
    nothing."""
    out = tmp_path / "rec"
    argv = ["record", str(PUSH), "--episodes", "1", "--quiet", "--out", str(out)]
    refused(argv, capsys, str(PUSH), "no [record] table")
    assert not out.exists()


def test_record_refuses_a_negative_seed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`teleop record --seed -1` exits 2 naming --seed, writes nothing."""
    out = tmp_path / "rec"
    scenario = ROOT / "scenarios" / "record_push.toml"
    argv = ["record", str(scenario), "--episodes", "1", "--seed", "-1", "--out", str(out)]
    refused(argv, capsys, "--seed must be >= 0, got -1")
    assert not out.exists()


# --- help -----------------------------------------------------------------------------------


def test_run_help_says_what_the_defaults_are(capsys: pytest.CaptureFixture[str]) -> None:
    """`teleop run --help` names the shipped scenarios' defaults and the shipped models, and
    those defaults are what scenarios/*.toml use."""
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "[estimator] name, oracle when it names none" in out
    assert "[clock] kind, lockstep when it names none" in out
    assert "seed, 0 when it names none" in out
    assert "shipped file in models/" in out
    from teleop.scenario import load_scenario

    for path in sorted((ROOT / "scenarios").glob("*.toml")):
        scn = load_scenario(path)
        assert scn.clock.kind == "lockstep" and scn.seed == 0, path.name
        assert scn.estimator.name == ("zero" if path.stem.startswith("record_") else "oracle")


def test_study_help_says_which_seeds(capsys: pytest.CaptureFixture[str]) -> None:
    """`teleop study --help` says --seeds N runs seeds 0..N-1."""
    with pytest.raises(SystemExit):
        main(["study", "--help"])
    assert "seeds 0..N-1" in capsys.readouterr().out


def test_summary_warns_of_lost_estimators_partial_estimates_and_missed_deadlines() -> None:
    """The figures a run's summary must not let pass silently: feedback lost for good (with
    since when), a cold restart, estimates for few observations, a realtime run slower than
    real time; a clean run gets no warning."""
    from teleop.cli import warnings

    clean = {"faults": {}, "estimation": {"answered_fraction": 1.0}, "clock": "lockstep"}
    assert warnings(clean) == []
    lost = {
        "faults": {"gave_up_at_s": 3.22, "outage_times_s": [2.62], "last_error": "no model"},
        "estimation": {"answered_fraction": 0.37},
        "clock": "realtime",
        "timing": {"deadline_misses": 5300, "ticks": 5300, "realtime_factor": 0.56},
    }
    text = "\n".join(warnings(lost))
    assert "lost for good" in text and "from t = 2.62 s" in text and "no model" in text
    assert "37 %" in text and "5300 deadline misses of 5300 ticks" in text and "0.56" in text
    cold = {"faults": {"cold_restarts": 1}, "estimation": {"answered_fraction": 0.97}}
    assert "reset estimator" in "\n".join(warnings(cold))
    stale = {"feedback": {"accepted": 0, "rejected_stale": 135}}  # latency above max_age_s
    assert "135 estimates arrived older than feedback.max_age_s" in "\n".join(warnings(stale))
    assert warnings({"feedback": {"accepted": 266, "rejected_stale": 3}}) == []


def test_a_run_whose_estimator_was_lost_for_good_exits_3(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """`teleop run` writes its report either way, and exits 3 (not 0) when the supervisor gave
    up on the estimator, so a script sees that the feedback was lost."""
    import teleop.cli as cli
    import teleop.session as session

    for gave_up, code in ((None, 0), (3.2, 3)):
        report = {"faults": {"gave_up_at_s": gave_up}}
        monkeypatch.setattr(session, "run_scenario", lambda req, r=report: r)
        monkeypatch.setattr(cli, "summary_text", lambda r: "summary")
        assert cli.main(["run", str(PUSH), "--out", str(tmp_path / "o")]) == code


def test_a_run_whose_report_cannot_be_built_leaves_the_folder_as_it_was(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The report is built before any file is touched: when that fails, an earlier run's
    outputs in --out are still there and nothing new is written."""
    from teleop import session

    out = tmp_path / "out"
    out.mkdir()
    (out / "report.json").write_text("earlier")
    monkeypatch.setattr(session, "simulate", lambda *a, **k: (object(), {}))

    def no_report(*args: object, **kwargs: object) -> None:
        raise ValueError("no samples")

    monkeypatch.setattr(session, "build_report", no_report)
    with pytest.raises(ValueError, match="no samples"):
        session.run_scenario(session.RunRequest(scenario=PUSH, out=out, progress=False))
    assert sorted(p.name for p in out.iterdir()) == ["report.json"]
    assert (out / "report.json").read_text() == "earlier"


def test_a_study_that_stops_leaves_no_earlier_summary(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A study removes an earlier study's study.json, study.md and plots when it starts, so
    one stopped halfway leaves no summary of runs it has since overwritten."""
    from teleop import study

    out = tmp_path / "study"
    out.mkdir()
    for name in study.STUDY_OUTPUTS:
        (out / name).write_text("earlier")

    def stopped(*args: object, **kw: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(study, "run_scenario", stopped)
    request = study.StudyRequest([str(PUSH)], ["oracle"], 1, out, {}, [], progress=False)
    with pytest.raises(KeyboardInterrupt):
        study.run_study(request)
    assert not any((out / name).exists() for name in study.STUDY_OUTPUTS)
