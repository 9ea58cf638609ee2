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
    report["faults"] = {
        "estimator_outages": 0,
        "estimator_restarts": 0,
        "rejected_messages": 0,
        "lost_in_transit": 2,
    }
    assert "lost in transit 2" in summary_text(report)  # a loss alone gets the line too
    report["faults"]["lost_in_transit"] = 0
    assert "faults:" not in summary_text(report)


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
    from estimator.checkpoint import MODEL_FORMAT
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
    from estimator.evaluation import describe_model, scene_mismatch
    from robots.scene_config import TissueConfig

    info = describe_model(ROOT / "models" / "rcnn_compact_IIIA.json")
    assert info.tissue_textures == (TissueConfig().texture,) == ("grid",)
    assert scene_mismatch(info, ["grid"]) is None
    assert scene_mismatch(info, ["blotch"]) is not None
