"""The slave-side limits (`[slave_limits]`): a floor under the tissue surface and an optional
box bound the tool-tip target before ruckig, whatever the master asks; the default changes
nothing in the shipped scenarios."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from robots.config import ConfigError
from teleop.cli import summary_text
from teleop.motion_scaling import SlaveLimits, SlaveLimitsConfig
from teleop.report import build_report, held_limits, slave_depth_limit_m, write_plots
from teleop.scenario import load_scenario
from teleop.session import simulate

ROOT = Path(__file__).resolve().parents[2]
PUSH = ROOT / "scenarios" / "push.toml"
SMALL_CAMERA = ["cameras.0.width=96", "cameras.0.height=72"]
# The push scenario's first press scaled 3x instead of 0.5x: the 26 mm master press asks the
# tool 78 mm down from 5 mm above the surface, far through the 20 mm tissue onto its base.
DEEP = ["scaling.position_scale=3.0", "scaling.offset_m=[0.5, 0.0, 0.105]"]
RUN_S = "duration_s=2.3"  # grasp 0.3 s, approach 0.8 s, most of the first 1.4 s press


# --- the clamp ------------------------------------------------------------------------------


def test_a_target_inside_is_passed_unchanged():
    lim = SlaveLimits([-1.0, -1.0, 0.08], [1.0, 1.0, 1.0])
    x = np.array([0.5, 0.1, 0.09])
    out = lim.clamp(x)
    assert not out.limited and np.array_equal(out.position_m, x)


def test_a_target_below_the_floor_moves_straight_up_onto_it():
    lim = SlaveLimits([-np.inf, -np.inf, 0.08], [np.inf, np.inf, np.inf])
    out = lim.clamp(np.array([0.5, 0.1, 0.02]))
    assert out.limited
    assert out.position_m == pytest.approx([0.5, 0.1, 0.08])  # x, y as asked


def test_a_box_clamps_each_axis_to_its_nearest_face():
    lim = SlaveLimits([0.4, -0.05, 0.08], [0.6, 0.05, 0.2])
    out = lim.clamp(np.array([0.7, -0.2, 0.1]))
    assert out.limited and out.position_m == pytest.approx([0.6, -0.05, 0.1])


def test_the_floor_is_the_tissue_base_unless_a_depth_is_given():
    """Default depth: the tissue's thickness (the top of its rigid base); max_depth_m
    overrides it; a box's lower z above the floor wins; disabled: no bounds at all."""
    surface, thickness = 0.1, 0.02
    default = SlaveLimits.from_config(SlaveLimitsConfig(), surface, thickness)
    assert default.lower_m[2] == pytest.approx(0.08)
    assert np.all(np.isinf(default.lower_m[:2])) and np.all(np.isinf(default.upper_m))
    shallow = SlaveLimits.from_config(SlaveLimitsConfig(max_depth_m=0.005), surface, thickness)
    assert shallow.lower_m[2] == pytest.approx(0.095)
    box = SlaveLimitsConfig(workspace_min_m=(0.3, -0.1, 0.09), workspace_max_m=(0.7, 0.1, 0.3))
    boxed = SlaveLimits.from_config(box, surface, thickness)
    assert boxed.lower_m == pytest.approx([0.3, -0.1, 0.09])
    assert boxed.upper_m == pytest.approx([0.7, 0.1, 0.3])
    off = SlaveLimits.from_config(SlaveLimitsConfig(enabled=False), surface, thickness)
    assert not off.clamp(np.array([0.0, 0.0, -5.0])).limited


# --- scenario files -------------------------------------------------------------------------


def test_a_box_whose_top_is_under_the_floor_is_refused_naming_the_key():
    with pytest.raises(ConfigError, match="slave_limits.workspace_max_m"):
        load_scenario(PUSH, ["slave_limits.workspace_max_m=[1.0, 1.0, 0.05]"])


def test_an_empty_box_is_refused():
    bad = [
        "slave_limits.workspace_min_m=[0.6, -0.1, 0.0]",
        "slave_limits.workspace_max_m=[0.4, 0.1, 0.3]",
    ]
    with pytest.raises(ConfigError, match="workspace_min_m must be below workspace_max_m"):
        load_scenario(PUSH, bad)


@pytest.mark.parametrize("override", ["slave_limits.max_depth_m=0", "slave_limits.depth=0.01"])
def test_a_bad_depth_or_unknown_key_is_refused(override: str):
    with pytest.raises(ConfigError, match="slave_limits"):
        load_scenario(PUSH, [override])


# --- real runs ------------------------------------------------------------------------------


def _run(overrides: list[str]):
    scn = load_scenario(PUSH, ['estimator.name="oracle"', RUN_S, *SMALL_CAMERA, *overrides])
    log, info = simulate(scn, in_process=True)
    report = build_report(scn, log, estimator_info=info, clock=scn.clock.kind, seed=scn.seed)
    return scn, log, report


def test_a_master_asking_through_the_tissue_is_held_above_its_base(tmp_path: Path):
    """position_scale 3 asks the tool 78 mm down (the hand, pushed back, gets it 61 mm);
    with the default limits the target stops at the tissue base (20 mm deep), the tip stays
    above it and the report says how long the target was held; with the limits off the same
    command crushes the tissue onto its base."""
    scn, log, rep = _run(DEEP)
    floor = scn.tissue.pos_m[2] - scn.tissue.thickness_m
    assert rep["safety"]["slave_depth_limit_m"] == pytest.approx(scn.tissue.thickness_m)
    assert log.x_target_m[:, 2].min() < floor - 0.015  # what the master asked
    assert log.x_ref_m[:, 2].min() >= floor - 1e-6  # what the slave was given
    assert log.x_tool_m[:, 2].min() >= floor - 0.002  # the tip, within the controller's lag
    assert rep["safety"]["slave_limited_s"] == pytest.approx(
        np.count_nonzero(log.x_target_m[:, 2] < floor) * log.dt_s
    )
    assert rep["safety"]["slave_limited_s"] > 0.3
    assert f"held at its limits {rep['safety']['slave_limited_s']:.3f} s" in summary_text(rep)
    write_plots(tmp_path, log, scn, "oracle")  # the positions plot draws the floor it hit
    assert (tmp_path / "positions.png").stat().st_size > 0

    _, log_off, rep_off = _run([*DEEP, "slave_limits.enabled=false"])
    assert rep_off["safety"]["slave_limited_s"] == 0.0
    assert rep_off["safety"]["slave_depth_limit_m"] is None
    assert log_off.x_ref_m[:, 2].min() < floor - 0.015
    assert log_off.x_tool_m[:, 2].min() < floor  # onto the rigid base
    # measured: 8.4 N on the tissue with the floor, 87 N crushing it onto the base without
    f_on = np.linalg.norm(log.f_env_N, axis=1).max()
    f_off = np.linalg.norm(log_off.f_env_N, axis=1).max()
    assert f_off > 5 * f_on


def test_the_default_limits_change_nothing_in_the_push_scenario():
    """The shipped push press (8 mm asked into 20 mm) never reaches the floor: the run is
    the same tick for tick with the limits off."""
    _, log, rep = _run([])
    _, log_off, _ = _run(["slave_limits.enabled=false"])
    assert rep["safety"]["slave_limited_s"] == 0.0
    assert "held at its limits" not in summary_text(rep)
    assert np.array_equal(log.x_tool_m, log_off.x_tool_m)
    assert np.array_equal(log.f_display_N, log_off.f_display_N)


def test_a_box_that_leaves_out_the_start_is_refused_before_the_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    """The tool starts 20 mm above the tissue: a box topping out at 103 mm would make the
    first target jump 17 mm at full speed, so the run is refused (exit 2) naming the table."""
    from teleop.cli import main

    argv = ["run", str(PUSH), "--estimator", "oracle", "--in-process", "--quiet", "--out"]
    box = "slave_limits.workspace_max_m=[1.0, 1.0, 0.103]"
    assert main([*argv, str(tmp_path / "out"), "--set", box, "--set", SMALL_CAMERA[0]]) == 2
    err = capsys.readouterr().err
    assert "slave_limits" in err and "starts at" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_the_depth_limit_key_is_the_higher_of_floor_and_box():
    scn = load_scenario(PUSH, ["slave_limits.workspace_min_m=[0.4, -0.05, 0.097]"])
    assert slave_depth_limit_m(scn) == pytest.approx(0.003)
    assert slave_depth_limit_m(load_scenario(PUSH)) == pytest.approx(scn.tissue.thickness_m)
    assert slave_depth_limit_m(load_scenario(PUSH, ["slave_limits.enabled=false"])) is None


def test_the_plot_draws_the_bounds_that_held_on_their_axes():
    """A box on x holding the target at 520 mm: x's upper face is drawn, not the floor."""
    scn = load_scenario(PUSH, ["slave_limits.workspace_max_m=[0.52, 1.0, 1.0]"])
    x = np.array([[0.50, 0.0, 0.12], [0.53, 0.0, 0.11], [0.51, 0.0, 0.10]])
    log = SimpleNamespace(x_target_m=x, slave_limited=np.array([False, True, False]))
    assert held_limits(log, scn) == [(0, pytest.approx(0.52))]  # type: ignore[arg-type]
    below = SimpleNamespace(x_target_m=x - [0, 0, 0.05], slave_limited=np.ones(3, bool))
    assert held_limits(below, scn) == [  # type: ignore[arg-type]
        (0, pytest.approx(0.52)),
        (2, pytest.approx(0.08)),
    ]
