"""What report.json's degenerate and fault keys mean: correlations with a constant reference
are null, and `faults.feedback_stale_s` counts every tick the display had no fresh estimate.

Most tests build the report from a synthetic `RunLog` (no simulation); the last ones run the
push scenario for a fraction of a second with an injected latency."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from estimator.signal_metrics import pcc, pooled_pcc
from teleop.cli import summary_text
from teleop.metrics import stale_time_s, transparency_metrics
from teleop.report import build_report
from teleop.runner import RunLog
from teleop.scenario import Scenario, load_scenario
from teleop.session import simulate

ROOT = Path(__file__).resolve().parents[2]
PUSH = ROOT / "scenarios" / "push.toml"
DT = 0.001
FRAME_S = 0.02  # the push scenario's 50 Hz camera
SMALL_CAMERA = ["cameras.0.width=96", "cameras.0.height=72"]


def synthetic_log(
    n: int,
    estimate_age_s: np.ndarray | None = None,
    f_ideal_N: np.ndarray | None = None,
    f_display_N: np.ndarray | None = None,
    supervisor: dict[str, Any] | None = None,
) -> RunLog:
    """A RunLog of `n` ticks at rest: zero forces and motion unless given."""
    z3 = np.zeros((n, 3))
    m = n // 20
    t_obs = np.arange(m) * FRAME_S
    true_obs = np.zeros((m, 6))
    true_obs[:, 2] = np.sin(2 * np.pi * t_obs)  # Fz varies, every other component is 0
    return RunLog(
        dt_s=DT,
        t_s=np.arange(n) * DT,
        x_master_m=z3.copy(),
        v_master_m_s=z3.copy(),
        f_hand_N=z3.copy(),
        f_display_N=z3.copy() if f_display_N is None else f_display_N,
        f_ideal_N=z3.copy() if f_ideal_N is None else f_ideal_N,
        f_env_N=z3.copy(),
        x_target_m=z3.copy(),
        x_ref_m=z3.copy(),
        x_tool_m=z3.copy(),
        v_tool_m_s=z3.copy(),
        wrench_true=np.zeros((n, 6)),
        wrench_held=np.zeros((n, 6)),
        energy_J=np.zeros(n),
        pc_active=np.zeros(n, bool),
        pc_damping=np.zeros(n),
        phase=["hold"] * n,
        tick_wall_s=np.full(n, 1e-4),
        obs_t_s=t_obs,
        obs_wrench_true=true_obs,
        obs_wrench_est=true_obs + 0.1 * np.cos(2 * np.pi * t_obs)[:, None],
        obs_latency_wall_s=np.full(m, 1e-3),
        obs_delay_sim_s=np.zeros(m),
        supervisor=supervisor or {},
        estimate_age_s=np.full(n, np.nan) if estimate_age_s is None else estimate_age_s,
    )


def ages_with_hang(n: int, hang_from_s: float, hang_to_s: float) -> np.ndarray:
    """Per tick, the age of the held estimate as `ForceFeedback.step` sees it: 50 Hz
    estimates without delay, each applied after the step of its own tick, none in
    [hang_from_s, hang_to_s)."""
    age = np.full(n, np.nan)
    last = math.nan
    for k in range(n):
        t = k * DT
        age[k] = t - last  # the step runs before this tick's estimate is submitted
        if k % 20 == 0 and not hang_from_s <= t < hang_to_s:
            last = t
    return age


def report_of(log: RunLog, scn: Scenario | None = None) -> dict[str, Any]:
    scn = scn or load_scenario(PUSH)
    info = {"name": "synthetic", "process": "in-process"}
    return build_report(scn, log, estimator_info=info, clock="lockstep", seed=0)


# --- correlations with a constant side ------------------------------------------------------


def test_force_pcc_is_undefined_for_a_constant_ideal_force():
    """A constant (zero) ideal force makes force_pcc nan, as force_nrmse, even if F_d moves."""
    t = np.arange(2000) * DT
    wobble = np.c_[0.1 * np.sin(2 * np.pi * 3 * t), np.zeros_like(t), np.zeros_like(t)]
    for display in (np.zeros_like(wobble), wobble):
        m = transparency_metrics(display, np.zeros_like(wobble), DT)
        assert math.isnan(m.force_pcc) and math.isnan(m.force_nrmse)
        assert m.to_dict()["force_pcc"] is None


def test_force_pcc_is_zero_for_a_constant_display_of_a_varying_force():
    """No feedback (F_d constant) while F_ideal varies scores 0.0: the zero estimator's 0."""
    t = np.arange(2000) * DT
    ideal = np.c_[np.zeros_like(t), np.zeros_like(t), 2.0 + np.sin(2 * np.pi * t)]
    assert transparency_metrics(np.zeros_like(ideal), ideal, DT).force_pcc == 0.0
    assert pooled_pcc(ideal, np.ones_like(ideal)) == 0.0


def test_per_component_pcc_follows_the_same_rule():
    """pcc per column: nan where the reference is constant, 0.0 where only the estimate is."""
    t = np.arange(500) * DT
    s = np.sin(2 * np.pi * 4 * t)
    reference = np.c_[s, np.ones_like(t), s, np.zeros_like(t)]
    actual = np.c_[np.zeros_like(t), s, s, s]
    out = pcc(reference, actual)
    assert out[0] == 0.0  # constant estimate of a varying truth
    assert math.isnan(out[1]) and math.isnan(out[3])  # constant truth, whatever the estimate
    assert out[2] == pytest.approx(1.0)


def test_report_writes_null_pccs_for_constant_references_and_prints_na():
    """In a run without contact force_pcc and the constant true components' estimation.pcc
    are null in report.json; the varying Fz keeps its number; the summary prints n/a."""
    rep = report_of(synthetic_log(2000, estimate_age_s=np.zeros(2000)))
    assert rep["transparency"]["force_pcc"] is None
    assert rep["transparency"]["force_nrmse"] is None
    est = rep["estimation"]["pcc"]
    assert [v is None for v in est] == [True, True, False, True, True, True]
    assert est[2] == pytest.approx(1.0, abs=0.05)  # estimate = Fz + a slow offset
    assert "PCC n/a" in summary_text(rep)


# --- faults.feedback_stale_s ----------------------------------------------------------------


def test_stale_time_counts_ages_above_the_limit_and_ticks_without_an_estimate():
    """nan ages (nothing held yet) and ages above max_age count; an age at the limit does not."""
    age = np.array([np.nan, np.nan, 0.05, 0.1, 0.1 + 1e-6, 0.3, 0.0])
    assert stale_time_s(age, 0.1, DT) == pytest.approx(4 * DT)
    assert stale_time_s(np.zeros(0), 0.1, DT) == 0.0


def test_a_hang_shorter_than_the_timeout_is_stale_but_not_lost():
    """A 1 s silence that the supervisor never called an outage: feedback_lost_s stays 0 and
    feedback_stale_s is the time from max_age_s after the last estimate to the next one,
    plus the first tick (nothing held yet)."""
    n = 2000
    rep = report_of(synthetic_log(n, estimate_age_s=ages_with_hang(n, 0.5, 1.5)))
    max_age = load_scenario(PUSH).feedback.max_age_s
    assert max_age == pytest.approx(0.1)
    # last estimate at 0.48 s; steps see it older than 0.1 s from 0.581 s through 1.500 s
    assert rep["faults"]["feedback_lost_s"] == 0.0
    assert rep["faults"]["feedback_stale_s"] == pytest.approx(0.920 + DT, abs=1e-9)
    assert "no estimate younger than feedback.max_age_s for 0.921 s of 2.000 s" in summary_text(rep)


def test_a_run_with_fresh_estimates_gets_no_stale_warning():
    """Estimates every frame: stale only the first tick, and the summary says nothing."""
    rep = report_of(synthetic_log(2000, estimate_age_s=ages_with_hang(2000, 9.0, 9.0)))
    assert rep["faults"]["feedback_stale_s"] == pytest.approx(DT)
    assert "feedback.max_age_s" not in summary_text(rep)


def test_an_outage_counts_in_both_keys():
    """With the same silence reported as an outage (0.6 s to 1.5 s), feedback_lost_s is its
    span and feedback_stale_s is unchanged: the display's view does not depend on the label."""
    n = 2000
    sup = {"outages": 1, "outage_times_s": [0.6], "resume_times_s": [1.5]}
    rep = report_of(synthetic_log(n, estimate_age_s=ages_with_hang(n, 0.5, 1.5), supervisor=sup))
    assert rep["faults"]["feedback_lost_s"] == pytest.approx(0.9)
    assert rep["faults"]["feedback_stale_s"] == pytest.approx(0.920 + DT, abs=1e-9)


def test_a_log_without_ages_reports_null_not_zero():
    """A log that has no per-tick ages (length mismatch) gives null, never a made-up 0."""
    log = synthetic_log(100)
    log.estimate_age_s = np.zeros(0)
    assert report_of(log)["faults"]["feedback_stale_s"] is None


# --- a real run with injected latency -------------------------------------------------------


@pytest.fixture(scope="module")
def latency_run():
    """latency_run(ms) -> report of 0.6 s of push, oracle in-process, that latency injected."""
    cache: dict[float, dict[str, Any]] = {}

    def _run(latency_ms: float) -> dict[str, Any]:
        if latency_ms not in cache:
            scn = load_scenario(
                PUSH,
                [
                    'estimator.name="oracle"',
                    "duration_s=0.6",
                    f"clock.latency_ms={latency_ms}",
                    *SMALL_CAMERA,
                ],
            )
            log, info = simulate(scn, in_process=True)
            cache[latency_ms] = build_report(
                scn, log, estimator_info=info, clock=scn.clock.kind, seed=scn.seed
            )
        return cache[latency_ms]

    return _run


def test_latency_above_max_age_is_stale_for_the_whole_run(latency_run):
    """150 ms of latency against max_age_s = 0.1 s: every estimate is refused as stale, no
    outage is declared, and feedback_stale_s is the whole run."""
    rep = latency_run(150.0)
    assert rep["feedback"]["accepted"] == 0 and rep["feedback"]["rejected_stale"] > 0
    assert rep["faults"]["feedback_lost_s"] == 0.0
    assert rep["faults"]["feedback_stale_s"] == pytest.approx(rep["duration_s"])


def test_latency_just_below_max_age_is_stale_for_half_of_every_frame(latency_run):
    """90 ms of latency: each estimate is accepted 90 ms old (after tick 90 + 20 j's step)
    and held for a 20 ms frame, so the steps see ages 91..110 ms and the last 10 ticks of
    every frame are stale, after the first 91 ticks that held nothing."""
    rep = latency_run(90.0)
    assert rep["feedback"]["rejected_stale"] == 0
    k = np.arange(round(rep["duration_s"] / DT))
    stale = (k <= 90) | ((k - 91) % 20 >= 10)
    assert rep["faults"]["feedback_stale_s"] == pytest.approx(stale.sum() * DT, abs=1e-9)


def test_study_plots_mark_undefined_cells_na_not_zero(monkeypatch: pytest.MonkeyPatch):
    """A study cell whose mean is null (free space: no NRMSE) is labelled n/a in the bar
    chart instead of looking like a perfect 0."""
    from teleop import study

    cell = {key: {"mean": 0.5, "std": 0.0, "n": 1} for _, key, _, _ in study.COLUMNS}
    undefined = {**cell, "force_nrmse": {"mean": None, "std": None, "n": 0}}
    doc = {"estimators": ["oracle"], "results": {"free_space": {"oracle": undefined},
                                                  "push": {"oracle": cell}}}  # fmt: skip
    figures: dict[str, Any] = {}
    monkeypatch.setattr(study, "save_figure", lambda fig, path: figures.setdefault(path.name, fig))
    study.plot_study(doc, Path("unused"))
    texts = [t.get_text() for t in figures["study_nrmse.png"].axes[0].texts]
    assert texts == ["n/a"]
    assert [t.get_text() for t in figures["study_energy.png"].axes[0].texts] == []
    import matplotlib.pyplot as plt

    for fig in figures.values():
        plt.close(fig)
