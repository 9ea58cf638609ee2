"""What a new user runs into (issue 29): each mistake is refused up front with a message that
names what they typed, and the outputs say what ran."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from robots.config import ConfigError
from teleop.cli import EXIT_USAGE, main
from teleop.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
PUSH = ROOT / "scenarios" / "push.toml"


def refused(argv: list[str], capsys: pytest.CaptureFixture[str], out: Path) -> str:
    """Run `teleop` with `argv`: it must exit 2, write nothing, print no traceback."""
    assert main([*argv, "--quiet", "--out", str(out)]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert not out.exists()
    return err


def test_an_empty_scenario_file_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """An empty file is refused naming it (it used to run 0.5 s with the defaults), and so is
    a scenario without any [[task]]."""
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    with pytest.raises(ConfigError, match="sets nothing") as info:
        load_scenario(empty)
    assert info.value.source == str(empty)
    taskless = tmp_path / "taskless.toml"
    taskless.write_text('name = "nothing"\n')
    with pytest.raises(ConfigError, match="no task") as info:
        load_scenario(taskless)
    assert info.value.key == "task"
    err = refused(["run", str(empty)], capsys, tmp_path / "out")
    assert str(empty) in err and "sets nothing" in err


@pytest.mark.parametrize("value", ['"abc"\nseed = 3', "1\n2", "ur5\npanda"])
def test_a_set_value_holding_a_newline_is_refused(value: str):
    """A --set value with a line break is refused naming the key (TOML read the next line
    as another key, and the value was cut at the break without a word)."""
    with pytest.raises(ConfigError, match="line break") as info:
        load_scenario(PUSH, [f"description={value}"])
    assert info.value.key == "description" and info.value.source.startswith("--set")


def test_set_and_seed_values_are_blamed_on_the_flag_with_the_key_as_typed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    """An error in a --set or --seed value names that flag first (not the scenario file
    alone), and a list element's key reads as the user typed it: cameras.0.width."""
    with pytest.raises(ConfigError) as info:
        load_scenario(PUSH, ["cameras.0.width=0"])
    assert info.value.source.startswith("--set") and info.value.key == "cameras.0.width"
    err = refused(["run", str(PUSH), "--set", "cameras.0.width=0"], capsys, tmp_path / "a")
    assert "--set (over " in err and "cameras.0.width: must be >= 1" in err
    assert "cameras[0]" not in err
    err = refused(["run", str(PUSH), "--seed", "-1"], capsys, tmp_path / "b")
    assert "--seed (over " in err and "seed: must be >= 0" in err
    # a value wrong in the file itself is still the file's
    bad = tmp_path / "bad.toml"
    bad.write_text("seed = -2\n" + PUSH.read_text())
    with pytest.raises(ConfigError) as info:
        load_scenario(bad, ["cameras.0.width=64"])
    assert info.value.source == str(bad) and info.value.key == "seed"


def test_passivity_shorthand_with_a_word_says_what_it_takes():
    """`feedback.passivity=yes` says it takes a mode, true, false or a table (it said "must be
    a table", though true and false work)."""
    with pytest.raises(ConfigError, match='"off", "master", "bilateral", true, false or a table'):
        load_scenario(PUSH, ["feedback.passivity=yes"])
    with pytest.raises(ConfigError) as info:
        load_scenario(PUSH, ["feedback.passivity=yes"])
    assert info.value.key == "feedback.passivity" and "'yes'" in info.value.reason
    off = load_scenario(PUSH, ["feedback.passivity=false"]).feedback.passivity
    assert off.enabled is False and off.active_mode == "off"
    for mode in ("off", "master", "bilateral"):
        pc = load_scenario(PUSH, [f"feedback.passivity={mode}"]).feedback.passivity
        assert pc.active_mode == mode
    # the boolean stays an alias of today's meaning, and the last shorthand wins: true is the
    # master-port controller, false none
    pc = load_scenario(PUSH, ["feedback.passivity=bilateral", "feedback.passivity=true"])
    assert pc.feedback.passivity.active_mode == "master"
    pc = load_scenario(PUSH, ["feedback.passivity=bilateral", "feedback.passivity=false"])
    assert pc.feedback.passivity.active_mode == "off"


def test_a_model_folder_is_refused_listing_its_model_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    """`--model models` (a folder) says it is a folder and lists the model files in it (it
    said models/model.json: file not found)."""
    models = ROOT / "models"
    err = refused(
        ["run", str(PUSH), "--estimator", "rcnn", "--model", str(models)], capsys, tmp_path / "out"
    )
    assert "is a folder" in err and "rcnn_compact_IIIA.json" in err
    assert "model.json: file not found" not in err


def test_a_camera_too_large_for_the_zenoh_link_is_refused_before_the_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    """The 4096 x 4096 camera the limits allow cannot go over zenoh (an outage with no
    estimate at all, in lockstep): refused before anything runs, naming the camera; in process
    it is no problem for the link."""
    from estimator.transport.protocol import MAX_OBSERVATION_FRAME_BYTES, frame_bytes_problem

    argv = ["run", str(PUSH), "--estimator", "oracle"]
    argv += ["--set", "cameras.0.width=4096", "--set", "cameras.0.height=4096"]
    err = refused(argv, capsys, tmp_path / "out")
    assert "cameras.0" in err and "4096x4096" in err and "--in-process" in err
    assert frame_bytes_problem([(1920, 1440)]) is None  # the largest that goes
    assert 3 * 1920 * 1440 <= MAX_OBSERVATION_FRAME_BYTES < 3 * 2048 * 1536


def test_report_says_which_arm_ran():
    """report.json names the slave arm (`--set arm.name=ur5` ran without a trace of it)."""
    from tests.teleop.test_report_semantics import report_of, synthetic_log

    for arm in ("panda", "ur5"):
        report = report_of(synthetic_log(200), load_scenario(PUSH, [f"arm.name={arm}"]))
        assert report["arm"] == arm


def test_record_help_lists_its_exit_codes(capsys: pytest.CaptureFixture[str]):
    """`teleop record --help` lists its exit codes, as `run` and `study` do."""
    with pytest.raises(SystemExit):
        main(["record", "--help"])
    out = capsys.readouterr().out
    assert "Exit codes:" in out
    for code in ("0 ", "1 ", "2 ", "130", "143"):
        assert f"\n  {code}" in out, code


def test_energy_plot_title_and_legend_name_the_same_ledger(monkeypatch: pytest.MonkeyPatch):
    """energy.png's title states the passive verdict of the ledger its curve and legend show
    (the metric's two-port), and names the controller's own ledger apart."""
    import teleop.report as report
    from tests.teleop.test_report_semantics import synthetic_log

    figures = {}
    monkeypatch.setattr(report, "save_figure", lambda fig, path: figures.setdefault(path, fig))
    scn = load_scenario(PUSH, ['feedback.passivity.observer="display"'])
    log = synthetic_log(400)
    log.energy_J = np.linspace(0.0, 1e-3, 400)
    report.plot_energy(log, scn, Path("energy.png"), 1e-3)
    ax = figures[Path("energy.png")].axes[0]
    title = ax.get_title()
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert report.METRIC_LEDGER in title and any(report.METRIC_LEDGER in t for t in legend)
    assert "its own ledger, the display port" in title
