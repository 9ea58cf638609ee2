"""The report's numbers mean what they claim: oracle beats zero, free space shows no phantom
force, a delayed stiff loop is active without the passivity controller and passive with it.

Each test runs a shortened scenario (`duration_s`, small camera images: the estimators used
here never look at the frames) in-process and builds its report without writing files. The
figures of the full-length runs are in the docstrings (seed 0, lockstep), measured with
`teleop run scenarios/<name>.toml --estimator X`.
"""

from pathlib import Path

import pytest

from teleop.report import build_report
from teleop.scenario import load_scenario
from teleop.session import simulate

ROOT = Path(__file__).resolve().parents[2]
SMALL_CAMERA = ["cameras.0.width=96", "cameras.0.height=72"]
# Simulated seconds kept of each scenario: enough to reach the part that matters.
SECONDS = {
    "push": 2.6,  # contact from ~1.75 s, the first press peaks ~2.5 s
    "pull": 4.4,  # grasp at 2.2 s, lift 2.7-4.2 s, hold (before, the grasp's spike dominates)
    "free_space": 1.6,  # grasp and brisk approaches in the air
    "delay": 2.4,  # contact ~1.75 s, press until 2.1 s; unpassive by ~-40 mJ at 2.25 s w/o PC
}


@pytest.fixture(scope="module")
def run():
    """run(scenario, estimator, *overrides) -> the report dict (no files), each run done once."""
    cache: dict[tuple, dict] = {}

    def _run(name: str, estimator: str, *overrides: str) -> dict:
        key = (name, estimator, overrides)
        if key not in cache:
            scn = load_scenario(
                ROOT / "scenarios" / f"{name}.toml",
                [
                    f'estimator.name="{estimator}"',
                    f"duration_s={SECONDS[name]}",
                    *SMALL_CAMERA,
                    *overrides,
                ],
            )
            log, info = simulate(scn, in_process=True)
            cache[key] = build_report(
                scn, log, estimator_info=info, clock=scn.clock.kind, seed=scn.seed
            )
        return cache[key]

    return _run


@pytest.mark.parametrize("name", ["push", "pull"])
def test_oracle_is_far_more_transparent_than_zero(run, name):
    """Force NRMSE: oracle far below zero, which scores exactly 1 (no feedback at all).

    Full runs: push oracle 0.045 / zero 1.000; pull oracle 0.138 / zero 1.000.
    """
    oracle = run(name, "oracle")["transparency"]
    zero = run(name, "zero")["transparency"]
    assert zero["force_nrmse"] == pytest.approx(1.0)
    assert oracle["force_nrmse"] < 0.25, oracle
    assert oracle["force_pcc"] > 0.95, oracle


def test_oracle_feedback_lowers_the_peak_tissue_force_on_push(run):
    """Feeling the tissue, the operator presses it less hard: peak |F_e| oracle < zero.

    Full run: oracle 1.88 N, zero 2.37 N.
    """
    with_feedback = run("push", "oracle")["ground_truth"]["peak_force_N"]
    without = run("push", "zero")["ground_truth"]["peak_force_N"]
    assert with_feedback < 0.9 * without, (with_feedback, without)


def test_free_space_oracle_shows_no_phantom_force(run):
    """No contact, no displayed force: the oracle's display stays at zero in free space.

    Full run: max |F_d| 0.000 N, peak tissue force 0.000 N.
    """
    r = run("free_space", "oracle")
    assert r["ground_truth"]["peak_force_N"] < 1e-6  # the motions never touch the tissue
    assert r["safety"]["max_display_force_N"] < 0.02


def test_free_space_momentum_phantom_force_is_bounded(run):
    """Momentum in free space: a phantom force remains, bounded by its known causes.

    The true arm has joint friction and link-mass errors the nominal model lacks, and the
    observer integrates at the 50 Hz camera rate: over the full run max |F_d| was 0.66 N
    (k_f = 0.5; 0.31 N with an ideal arm). This pins that bound so a regression shows; the
    oracle test above is the "no phantom force" check of the loop itself.
    """
    r = run("free_space", "momentum")
    assert r["ground_truth"]["peak_force_N"] < 1e-6
    assert 0.0 < r["safety"]["max_display_force_N"] < 1.0, r["safety"]


def test_momentum_estimates_push_well_but_not_perfectly(run):
    """Momentum on push: Fz follows the truth, but friction and mass mismatch leave an error.

    Full run (7 s): RMSE [0.33, 0.12, 0.38 N, 0.025, 0.13, 0.025 N m],
    PCC [0.40, 0.74, 0.94, 0.90, 0.13, -0.35]; transparency NRMSE 0.53.
    """
    est = run("push", "momentum")["estimation"]
    oracle = run("push", "oracle")["estimation"]
    rmse_fz, pcc_fz = est["rmse"][2], est["pcc"][2]
    assert pcc_fz > 0.85, est
    assert rmse_fz < 0.5, est  # N, against a ~1.9 N press
    assert rmse_fz > 10 * max(oracle["rmse"][2], 1e-3)  # not the oracle: the model is off
    tr = run("push", "momentum")["transparency"]
    assert run("push", "oracle")["transparency"]["force_nrmse"] < tr["force_nrmse"] < 1.0


def test_delay_is_active_without_and_passive_with_the_passivity_controller(run):
    """delay.toml (100 ms, E = 20 kPa, k_f = 1): E(n) dives without the PC, stays >= -eps with it.

    Full runs, seeds 0-3, min E [mJ] (eps): without the PC -255 to -290 (25-29); with it
    (display observer) -0.66 to -0.89 (1.0). At 80 ms -0.46 to -0.65; at 150 ms -1.00 to
    -1.41, not passive: E is already -1.05 mJ when the first contact estimate reaches the
    master, so no master-side controller acting on the estimates can hold it.
    """
    off = run("delay", "oracle", "feedback.passivity=false")["stability"]
    on = run("delay", "oracle", "feedback.passivity=true")["stability"]
    assert not off["passivity_controller"] and on["passivity_controller"]
    assert off["passive"] is False
    assert off["min_energy_J"] < -5 * off["epsilon_J"], off
    assert on["passive"] is True, on
    assert on["min_energy_J"] >= -on["epsilon_J"], on
    assert on["pc_active_fraction"] > 0.0
