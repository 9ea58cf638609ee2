"""Tests of the run metrics against hand-computed values and known signals."""

import json
import math

import numpy as np
import pytest

from estimator.signal_metrics import pcc, rmse
from teleop.metrics import (
    PASSIVITY_EPSILON_J,
    TimingStats,
    estimation_metrics,
    impedance_ratio,
    lag_s,
    oscillation_index,
    passivity_summary,
    percentile_ms,
    safety_metrics,
    transparency_metrics,
)

DT = 0.001
T = np.arange(4000) * DT


def test_rmse_and_pcc_match_hand_values():
    """RMSE and PCC per column equal values worked out by hand."""
    a = np.array([[1.0, 2.0], [2.0, 4.0], [3.0, 6.0]])
    b = np.array([[1.0, 6.0], [2.0, 4.0], [5.0, 2.0]])
    np.testing.assert_allclose(rmse(a, b), [math.sqrt(4 / 3), math.sqrt(32 / 3)])
    # column 0: x = 1,2,3 vs 1,2,5 -> r = 4 / sqrt(2 * 8.6667) = 0.9608; column 1: r = -1
    np.testing.assert_allclose(pcc(a, b), [4.0 / math.sqrt(2.0 * 26.0 / 3.0), -1.0])


def test_pcc_of_a_constant_side_is_zero_or_undefined():
    """A constant estimate of a varying truth (e.g. zero feedback) has PCC 0.0; a constant
    truth makes it undefined (nan, null in reports), whatever the estimate does."""
    x = np.c_[np.sin(T), np.ones_like(T)]
    out = pcc(x, np.zeros_like(x))
    assert out[0] == 0.0 and math.isnan(out[1])
    m = estimation_metrics(np.c_[x, x, x], np.zeros((len(T), 6)))
    assert m.pcc[0::2] == (0.0,) * 3 and all(math.isnan(v) for v in m.pcc[1::2])
    assert m.rmse[0] == pytest.approx(
        math.sqrt(0.5 * (1 - np.sin(2 * T[-1]) / (2 * T[-1]))), rel=1e-3
    )


def test_zero_feedback_has_nrmse_one():
    """Displaying nothing gives NRMSE exactly 1, PCC 0 and an undefined (None) lag."""
    ideal = np.c_[np.sin(2 * np.pi * T), np.zeros_like(T), 2 + np.cos(3 * T)]
    m = transparency_metrics(np.zeros_like(ideal), ideal, DT)
    assert m.force_nrmse == pytest.approx(1.0, abs=1e-12)
    assert m.force_pcc == 0.0
    assert math.isnan(m.lag_ms)
    d = m.to_dict()
    assert d["lag_ms"] is None and d["position_rmse_m"] is None
    json.dumps(d)


def test_perfect_feedback_is_transparent():
    """Displaying the ideal force gives RMSE 0, NRMSE 0, PCC 1, lag 0; positions compared."""
    ideal = np.c_[np.sin(2 * np.pi * T), 0.3 * np.cos(5 * T), np.zeros_like(T)]
    x = np.c_[T, T, T] * 0.01
    m = transparency_metrics(ideal, ideal, DT, x, x + np.array([0.0, 0.003, 0.004]))
    assert (m.force_rmse_N, m.force_nrmse) == (0.0, 0.0)
    assert m.force_pcc == pytest.approx(1.0)
    assert m.lag_ms == pytest.approx(0.0, abs=1e-9)
    assert m.position_rmse_m == pytest.approx(0.005)


@pytest.mark.parametrize("shift_ticks", [0, 7, 35, -12])
def test_lag_recovers_a_known_shift(shift_ticks):
    """A displayed force that is the ideal one shifted by k ticks has lag k ms."""
    rng = np.random.default_rng(5)
    noise = rng.normal(size=(len(T), 3))
    ideal = np.stack([np.convolve(c, np.ones(25) / 25, "same") for c in noise.T], axis=1)
    shifted = np.roll(ideal, shift_ticks, axis=0)
    assert lag_s(ideal, shifted, DT) * 1e3 == pytest.approx(shift_ticks, abs=0.2)
    assert transparency_metrics(shifted, ideal, DT).lag_ms == pytest.approx(shift_ticks, abs=0.2)


def test_lag_of_a_delayed_sine_with_subsample_precision():
    """A 2 Hz sine delayed by 12.5 ms has lag 12.5 ms to within a fraction of a tick."""
    ideal = np.sin(2 * np.pi * 2.0 * T)
    shown = np.sin(2 * np.pi * 2.0 * (T - 0.0125))
    assert lag_s(ideal, shown, DT) * 1e3 == pytest.approx(12.5, abs=0.3)


def test_lag_is_undefined_when_the_correlation_peaks_at_the_search_bound():
    """A display that is the ideal force 600 ms late (beyond the ±500 ms searched) has no lag
    within the search: nan, not 500 ms. The same shift inside the bound is measured."""
    ideal = np.where((T > 0.5) & (T < 1.0), 1.0, 0.0)
    late = np.roll(ideal, 600)
    assert math.isnan(lag_s(ideal, late, DT, max_lag_s=0.5))
    assert lag_s(ideal, late, DT, max_lag_s=0.8) * 1e3 == pytest.approx(600, abs=1)


def test_oscillation_index_of_fast_and_slow_sines():
    """A 20 Hz sine has oscillation index ~1 and a 1 Hz sine ~0 (mean and offset ignored)."""
    assert oscillation_index(2.0 + np.sin(2 * np.pi * 20.0 * T), DT) > 0.99
    assert oscillation_index(2.0 + np.sin(2 * np.pi * 1.0 * T), DT) < 0.01
    mix = np.c_[np.sin(2 * np.pi * 1.0 * T), np.sin(2 * np.pi * 30.0 * T), np.zeros_like(T)]
    assert oscillation_index(mix, DT) == pytest.approx(0.5, abs=0.01)
    assert oscillation_index(np.ones((100, 3)), DT) == 0.0


def test_impedance_ratio_of_a_known_spring():
    """Hand on a 150 N/m spring vs 400 N/m tissue with k_f=0.5, k_p=0.4 gives 150/(0.2*400)."""
    f, k_f, k_p = 3.0, 0.5, 0.4
    x_m = 0.004 * np.sin(2 * np.pi * f * T)
    v_m = 0.004 * 2 * np.pi * f * np.cos(2 * np.pi * f * T)
    axis = np.array([0.0, 0.6, -0.8])
    f_hand = np.outer(150.0 * x_m, axis)
    f_env = np.outer(-400.0 * k_p * x_m, axis)  # tissue pushes back on the instrument
    ratio = impedance_ratio(
        f_hand, np.outer(v_m, axis), f_env, np.outer(k_p * v_m, axis), DT, f, k_f, k_p
    )
    assert ratio == pytest.approx(150.0 / (k_f * k_p * 400.0), rel=0.01)


def test_ideal_scaled_teleoperator_has_impedance_ratio_one():
    """F_h = -k_f F_e with x_s = k_p x_m (a perfect teleoperator) gives ratio 1."""
    f, k_f, k_p = 2.0, 0.3, 0.5
    x_m = 0.005 * np.sin(2 * np.pi * f * T)
    v_m = 0.005 * 2 * np.pi * f * np.cos(2 * np.pi * f * T)
    f_env = -(300.0 * k_p * x_m + 2.0 * k_p * v_m)  # spring-damper tissue
    ratio = impedance_ratio(-k_f * f_env, v_m, f_env, k_p * v_m, DT, f, k_f, k_p)
    assert ratio == pytest.approx(1.0, rel=1e-6)


def test_passivity_summary_applies_epsilon():
    """A trace dipping less than eps below zero is passive; deeper is not; E(0)=0 implied."""
    e = np.array([0.0, 0.01, -0.5 * PASSIVITY_EPSILON_J, 0.02])
    s = passivity_summary(e)
    assert s.passive and s.min_energy_J == pytest.approx(-0.5 * PASSIVITY_EPSILON_J)
    assert not passivity_summary(e - 2 * PASSIVITY_EPSILON_J).passive
    assert passivity_summary(np.array([0.1, 0.2])).min_energy_J == 0.0


def test_safety_metrics_peak_force_and_rate():
    """Peak force and peak tick-to-tick rate of a hand-made signal."""
    f = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.001], [0.0, 0.003, 0.005], [0.0, 0.0, 0.0]])
    s = safety_metrics(f, DT)
    assert s.max_display_force_N == pytest.approx(math.hypot(0.003, 0.005))
    assert s.max_display_force_rate_N_per_s == pytest.approx(math.hypot(0.003, 0.005) / DT)


def test_timing_percentiles():
    """Percentiles of durations in seconds come back in ms; no samples give nan/None."""
    samples = np.arange(1, 101) * 1e-4  # 0.1 .. 10 ms
    stats = TimingStats.of(samples)
    assert stats.p50_ms == pytest.approx(5.05) and stats.max_ms == pytest.approx(10.0)
    assert percentile_ms(samples, 99) == pytest.approx(9.901)
    assert TimingStats.of([]).to_dict()["p99_ms"] is None


def test_feedback_lost_counts_each_outage_to_its_resumption_or_the_end():
    """Outages at 1.0 s (back at 1.2 s) and 3.0 s (never back, run ends at 5.0 s): 2.2 s
    without feedback; a resumption of an earlier outage is not matched to a later one."""
    from teleop.report import feedback_lost_s, outage_spans

    sup = {"outage_times_s": [1.0, 3.0], "resume_times_s": [1.2]}
    assert outage_spans(sup, 5.0) == [(1.0, 1.2), (3.0, 5.0)]
    assert feedback_lost_s(sup, 5.0) == pytest.approx(2.2)
    assert feedback_lost_s({}, 5.0) == 0.0


def test_report_json_and_metrics_json_score_the_same_arrays_alike():
    """report.json's estimation scores (teleop) and metrics.json's (estimator evaluate) come
    from one implementation: the same true and estimated wrench give the same RMSE and PCC,
    with the same rule for a constant estimate (0.0) and a constant truth (null)."""
    from estimator.evaluation.evaluate import EpisodePrediction, group_metrics
    from estimator.signal_metrics import json_safe

    rng = np.random.default_rng(3)
    t = np.arange(1500) * DT
    truth = np.c_[
        np.sin(2 * np.pi * t),
        2.0 + np.cos(3 * t),
        0.5 * t,
        np.full_like(t, 0.2),  # a constant truth: PCC undefined
        np.sin(5 * t) ** 2,
        -np.sin(t),
    ]
    estimate = truth + 0.1 * rng.standard_normal(truth.shape)
    estimate[:, 2] = 0.0  # a constant estimate of a varying truth: PCC 0
    report = json_safe(estimation_metrics(truth, estimate).to_dict())
    pred = EpisodePrediction("e0", "push", t, truth, estimate, truth / 5.0, estimate / 5.0)
    metrics = json.loads(json.dumps(group_metrics([pred]), allow_nan=False))
    assert report["rmse"] == metrics["rmse"]
    assert report["pcc"] == metrics["pcc"]
    assert report["pcc"][2] == 0.0 and report["pcc"][3] is None
    # the per-episode PCC from stored moments (metrics.json) follows the same rule
    per_episode = metrics["pcc_episode_mean"]
    assert per_episode[2] == 0.0 and per_episode[3] is None
    for a, b in zip(report["pcc"], per_episode, strict=True):
        assert (a is None and b is None) or a == pytest.approx(b, rel=1e-12, abs=1e-12)
