"""report.json says when the grasped tissue slipped out of the jaws (safety.grasp_slips)."""

from __future__ import annotations

from pathlib import Path

from teleop.report import build_report
from teleop.scenario import load_scenario
from teleop.session import simulate

ROOT = Path(__file__).resolve().parents[2]
PULL = ROOT / "scenarios" / "pull.toml"
SMALL_CAMERA = ["cameras.0.width=96", "cameras.0.height=72"]


def _pull_report(*overrides: str) -> dict:
    # 3.6 s: open, descend, close (grasp at about 1.9 s), and most of the lift
    scn = load_scenario(
        PULL, ['estimator.name="oracle"', "duration_s=3.6", *SMALL_CAMERA, *overrides]
    )
    log, info = simulate(scn, in_process=True)
    return build_report(scn, log, estimator_info=info, clock=scn.clock.kind, seed=scn.seed)


def test_a_weak_grip_slips_during_the_lift_and_the_report_counts_it() -> None:
    """The pull scenario with a 0.2 N grip (it holds 0.24 N): the lift's tension beats it, the
    tissue slips out once, and report.json's safety.grasp_slips says 1; the default grip
    (6 N) holds the same lift with no slip."""
    weak = _pull_report("instrument.grip_force_N=0.2")
    assert weak["safety"]["grasp_slips"] == 1
    firm = _pull_report()
    assert firm["safety"]["grasp_slips"] == 0
    assert firm["ground_truth"]["peak_force_N"] > 0.5
