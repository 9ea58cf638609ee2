"""Metrics of a run, as DESIGN.md "Metric definitions" and docs/metrics.md define them.

All inputs are time series sampled every `dt_s`, one row per tick: (N,) or (N, C). Results are
small frozen dataclasses whose `to_dict` is JSON-ready (nan becomes None).

PCC, pooled PCC, RMSE and NRMSE, with their rule for constant signals, are
`estimator.signal_metrics`' (the one implementation, shared with `estimator evaluate`): a PCC
whose reference (true or ideal signal) is constant is nan, one whose estimate or displayed side
alone is constant is 0.0. A lag, NRMSE or impedance ratio that is undefined (constant signals,
zero reference, no motion) is nan.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from estimator.observation import FloatArray
from estimator.signal_metrics import (
    constant_columns,
    json_safe,
    nrmse,
    pcc,
    pooled_pcc,
    rmse,
    vector_rmse,
)

#: Tolerance of the passivity test: a run is passive if E(n) >= -PASSIVITY_EPSILON_J for all n.
#: 1 mJ is about 2 % of the energy a 3 N press over 2 cm puts in, and well above the rounding
#: of the energy sum over a minute at 1 kHz.
PASSIVITY_EPSILON_J = 1e-3
#: Relative part of the tolerance: a share of the energy that flowed through both ports
#: (sum of |power| dt). Time discretization, the 50 Hz estimate hold and the estimate delay
#: move energy around in proportion to what flows, so a long, forceful run gets a
#: proportionally larger tolerance; epsilon = max(PASSIVITY_EPSILON_J, share * throughput).
PASSIVITY_RELATIVE_EPSILON = 0.05

#: Displayed-force power above this frequency counts as oscillation [Hz].
OSCILLATION_CUTOFF_HZ = 10.0


class _Result:
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples become lists, nan and inf become None)."""
        assert dataclasses.is_dataclass(self)
        return {f.name: json_safe(getattr(self, f.name)) for f in dataclasses.fields(self)}


def _2d(x: FloatArray) -> FloatArray:
    a = np.asarray(x, dtype=float)
    return a.reshape(-1, 1) if a.ndim == 1 else a


def _same_shape(a: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
    a, b = _2d(a), _2d(b)
    if a.shape != b.shape:
        raise ValueError(f"shapes differ: {a.shape} vs {b.shape}")
    if a.shape[0] == 0:
        raise ValueError("no samples")
    return a, b


# --- basic statistics -----------------------------------------------------------------------


def lag_s(reference: FloatArray, delayed: FloatArray, dt_s: float, max_lag_s: float = 0.5) -> float:
    """Lag of `delayed` behind `reference` [s] from the peak of their cross-correlation.

    Signals (N,) or (N, C) are centred per component and the correlations summed over
    components; the peak within ±`max_lag_s` is refined by a parabola through its neighbours.
    Positive: `delayed` comes later. nan if either signal is constant, or if the correlation
    peaks at the edge of the search (no lag within ±`max_lag_s` explains the signals: the edge
    value would be the bound, not a measurement).
    """
    r, d = _same_shape(reference, delayed)
    if np.all(constant_columns(r)) or np.all(constant_columns(d)):
        return math.nan
    r = r - r.mean(axis=0)
    d = d - d.mean(axis=0)
    n = r.shape[0]
    nfft = 1 << int(math.ceil(math.log2(2 * n)))
    spec = np.sum(np.fft.rfft(d, nfft, axis=0) * np.conj(np.fft.rfft(r, nfft, axis=0)), axis=1)
    c = np.fft.irfft(spec, nfft)  # c[k] = sum_i d[i + k] r[i], negative k wrapped to the end
    max_k = min(int(round(max_lag_s / dt_s)), n - 1)
    lags = np.arange(-max_k, max_k + 1)
    vals = c[lags % nfft]
    i = int(np.argmax(vals))
    if len(vals) > 1 and i in (0, len(vals) - 1):
        return math.nan
    shift = 0.0
    if 0 < i < len(vals) - 1:
        y0, y1, y2 = vals[i - 1], vals[i], vals[i + 1]
        den = y0 - 2.0 * y1 + y2
        if den < 0.0:
            shift = 0.5 * (y0 - y2) / den
    return float((lags[i] + shift) * dt_s)


# --- estimation -----------------------------------------------------------------------------


@dataclass(frozen=True)
class EstimationMetrics(_Result):
    """Estimated vs true wrench, per component [Fx Fy Fz (N), Tx Ty Tz (N m)]."""

    rmse: tuple[float, ...]  # [N, N m] (6,)
    pcc: tuple[float, ...]  # [1] (6,), nan where the true component is constant


def estimation_metrics(true_wrench: FloatArray, estimated_wrench: FloatArray) -> EstimationMetrics:
    """Per-component RMSE and PCC of estimates against ground truth, each (N, 6)."""
    return EstimationMetrics(
        tuple(rmse(true_wrench, estimated_wrench).tolist()),
        tuple(pcc(true_wrench, estimated_wrench).tolist()),
    )


# --- transparency ---------------------------------------------------------------------------


@dataclass(frozen=True)
class TransparencyMetrics(_Result):
    """Displayed force against the ideal k_f · R_master_slave · F_e, and position tracking."""

    force_rmse_N: float  # [N] RMS of |F_d - F_ideal|
    force_nrmse: float  # [1] force_rmse_N / RMS |F_ideal| (zero feedback: 1; nan if F_ideal = 0)
    force_pcc: float  # [1] pooled Pearson correlation (nan if F_ideal is constant)
    lag_ms: float  # [ms] lag of F_d behind F_ideal (nan if either is constant)
    position_rmse_m: float  # [m] RMS of |x_target - x_tool| (nan if not given)


def transparency_metrics(
    f_display_N: FloatArray,
    f_ideal_N: FloatArray,
    dt_s: float,
    x_target_m: FloatArray | None = None,
    x_tool_m: FloatArray | None = None,
    max_lag_s: float = 0.5,
) -> TransparencyMetrics:
    """Transparency of a run.

    Args:
        f_display_N: F_d, force displayed on the master [N], master frame, (N, 3).
        f_ideal_N: k_f · R_master_slave · F_e [N], master frame, (N, 3).
        dt_s: Sample period [s].
        x_target_m: Scaled master k_p R x_m + offset [m], slave frame, (N, 3).
        x_tool_m: Slave tool-tip position [m], slave frame, (N, 3).
        max_lag_s: Largest lag searched [s].
    """
    d, i = _same_shape(f_display_N, f_ideal_N)
    pos = math.nan
    if x_target_m is not None and x_tool_m is not None:
        a, b = _same_shape(x_target_m, x_tool_m)
        pos = float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))
    return TransparencyMetrics(
        force_rmse_N=vector_rmse(i, d),
        force_nrmse=nrmse(i, d),
        force_pcc=pooled_pcc(i, d),
        lag_ms=lag_s(i, d, dt_s, max_lag_s) * 1e3,
        position_rmse_m=pos,
    )


def _principal_axis(v: FloatArray) -> FloatArray:
    v = v - v.mean(axis=0)
    _, _, vt = np.linalg.svd(v, full_matrices=False)
    return vt[0]


def impedance_at(
    force_N: FloatArray, velocity_m_per_s: FloatArray, dt_s: float, freq_hz: float
) -> complex:
    """Impedance F/v at `freq_hz` [N s/m] by Hann-windowed lock-in.

    Vector signals (N, 3) are projected on the principal axis of the velocity first.
    """
    f, v = _same_shape(force_N, velocity_m_per_s)
    if f.shape[1] > 1:
        u = _principal_axis(v)
        f, v = f @ u, v @ u
    else:
        f, v = f[:, 0], v[:, 0]
    n = f.shape[0]
    t = np.arange(n) * dt_s
    w = np.hanning(n) * np.exp(-2j * np.pi * freq_hz * t)
    fv = np.sum(w * (f - f.mean()))
    vv = np.sum(w * (v - v.mean()))
    return complex(fv / vv) if abs(vv) > 0.0 else complex(math.nan, math.nan)


def impedance_ratio(
    f_hand_N: FloatArray,
    v_master_m_per_s: FloatArray,
    f_env_N: FloatArray,
    v_tool_m_per_s: FloatArray,
    dt_s: float,
    freq_hz: float,
    force_scale: float,
    position_scale: float,
) -> float:
    """|Z_t(f)| / (k_f k_p |Z_e(f)|): impedance felt against the tissue's, 1 ideal.

    Z_t = F_h / v_m at the master (hand on handle), Z_e = -F_e / v_s at the tissue (the force
    the instrument applies to the tissue, so a spring has positive stiffness). With
    x_s = k_p x_m and F_d = k_f F_e a perfect teleoperator gives Z_t = k_f k_p Z_e, hence this
    normalisation (see docs/metrics.md on DESIGN.md's k_f/k_p).
    """
    z_t = impedance_at(f_hand_N, v_master_m_per_s, dt_s, freq_hz)
    z_e = impedance_at(-np.asarray(f_env_N, dtype=float), v_tool_m_per_s, dt_s, freq_hz)
    den = force_scale * position_scale * abs(z_e)
    return abs(z_t) / den if den > 0.0 else math.nan


# --- stability and safety -------------------------------------------------------------------


@dataclass(frozen=True)
class PassivitySummary(_Result):
    """The passivity observer's verdict."""

    passive: bool  # E(n) >= -epsilon_J for all n
    min_energy_J: float  # [J] min_n E(n) (0 for an empty run: E(0) = 0)
    final_energy_J: float  # [J] E at the end
    epsilon_J: float  # [J] tolerance used


def passivity_summary(
    energy_J: FloatArray,
    epsilon_J: float = PASSIVITY_EPSILON_J,
    throughput_J: float = 0.0,
    relative: float = PASSIVITY_RELATIVE_EPSILON,
) -> PassivitySummary:
    """Summarise an energy trace E(n), (N,) (E(0) = 0 is implied).

    The tolerance is max(epsilon_J, relative * throughput_J), throughput_J the energy that
    flowed through the ports in either direction [J] (`port_throughput_J`).
    """
    epsilon_J = max(epsilon_J, relative * max(throughput_J, 0.0))
    e = np.asarray(energy_J, dtype=float).reshape(-1)
    e_min = min(float(np.min(e, initial=0.0)), 0.0)
    final = float(e[-1]) if e.size else 0.0
    return PassivitySummary(bool(e_min >= -epsilon_J), e_min, final, epsilon_J)


def port_throughput_J(
    f_hand_N: FloatArray,
    v_master_m_per_s: FloatArray,
    f_env_N: FloatArray,
    v_tool_m_per_s: FloatArray,
    force_scale: float,
    position_scale: float,
    dt_s: float,
) -> float:
    """dT sum(|F_h . v_m| + (k_f/k_p) |F_e . v_s|): energy through both ports either way [J]."""
    p_h = np.abs(np.einsum("ij,ij->i", _2d(f_hand_N), _2d(v_master_m_per_s)))
    p_e = np.abs(np.einsum("ij,ij->i", _2d(f_env_N), _2d(v_tool_m_per_s)))
    return float(np.sum(p_h + (force_scale / position_scale) * p_e) * dt_s)


def oscillation_index(
    force_N: FloatArray, dt_s: float, cutoff_hz: float = OSCILLATION_CUTOFF_HZ
) -> float:
    """Share of the displayed force's power above `cutoff_hz`, in [0, 1].

    Each component is centred on its mean and Hann-windowed; powers are summed over
    components. 0.0 for a constant force.
    """
    f = _2d(force_N)
    f = (f - f.mean(axis=0)) * np.hanning(f.shape[0])[:, None]
    p = np.sum(np.abs(np.fft.rfft(f, axis=0)) ** 2, axis=1)
    freqs = np.fft.rfftfreq(f.shape[0], dt_s)
    total = float(np.sum(p))
    return float(np.sum(p[freqs > cutoff_hz]) / total) if total > 0.0 else 0.0


def peak_norm(x: FloatArray) -> float:
    """max_n |x(n)| of a vector signal (N, C) (0 for no samples)."""
    a = _2d(x)
    return float(np.max(np.linalg.norm(a, axis=1), initial=0.0))


@dataclass(frozen=True)
class SafetyMetrics(_Result):
    """Peaks of the displayed force."""

    max_display_force_N: float  # [N] max |F_d|
    max_display_force_rate_N_per_s: float  # [N/s] max |F_d(n) - F_d(n-1)| / dt


def safety_metrics(f_display_N: FloatArray, dt_s: float) -> SafetyMetrics:
    """Peak displayed force and its fastest change (by norm, tick to tick)."""
    f = _2d(f_display_N)
    rate = np.linalg.norm(np.diff(f, axis=0), axis=1) / dt_s if f.shape[0] > 1 else np.zeros(0)
    return SafetyMetrics(peak_norm(f), float(np.max(rate, initial=0.0)))


# --- timing ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class TimingStats(_Result):
    """Distribution of a duration [ms] (nan for no samples)."""

    count: int
    mean_ms: float
    p50_ms: float
    p99_ms: float
    max_ms: float

    @classmethod
    def of(cls, samples_s: list[float] | FloatArray) -> TimingStats:
        """Stats of durations given in seconds."""
        a = np.asarray(samples_s, dtype=float).reshape(-1) * 1e3
        if a.size == 0:
            return cls(0, math.nan, math.nan, math.nan, math.nan)
        p50, p99 = np.percentile(a, [50.0, 99.0])
        return cls(int(a.size), float(a.mean()), float(p50), float(p99), float(a.max()))


def percentile_ms(samples_s: list[float] | FloatArray, q: float) -> float:
    """The q-th percentile of durations given in seconds, in ms (nan for no samples)."""
    a = np.asarray(samples_s, dtype=float).reshape(-1)
    return float(np.percentile(a, q) * 1e3) if a.size else math.nan


# --- faults ---------------------------------------------------------------------------------


def stale_time_s(age_s: FloatArray, max_age_s: float, dt_s: float) -> float:
    """Time [s] a per-tick age (N,) spent above `max_age_s` or undefined (nan: nothing yet).

    Each sample stands for `dt_s` [s].
    """
    a = np.asarray(age_s, dtype=float).reshape(-1)
    return float(np.count_nonzero(~(a <= max_age_s)) * dt_s)


def opposing_force_rms_N(
    f_display_N: FloatArray, v_master_m_per_s: FloatArray, min_speed_m_per_s: float = 1e-4
) -> float:
    """RMS of the displayed force's component against the master's motion [N], over the
    ticks given (0 on ticks slower than `min_speed_m_per_s`): how hard the display holds the
    hand back. On a retract from tissue the ideal display pushes the hand out (a component
    along the motion), so what opposes it is drag (`transparency.retract_drag_N`)."""
    f = np.asarray(f_display_N, dtype=float).reshape(-1, 3)
    v = np.asarray(v_master_m_per_s, dtype=float).reshape(-1, 3)
    if len(f) == 0:
        return math.nan
    speed = np.linalg.norm(v, axis=1)
    moving = speed > min_speed_m_per_s
    against = np.zeros(len(f))
    against[moving] = np.maximum(-np.einsum("ij,ij->i", f[moving], v[moving]) / speed[moving], 0.0)
    return float(np.sqrt(np.mean(against**2)))


def last_phase_ticks(phases: Sequence[str], name: str) -> np.ndarray:
    """Indices of the last contiguous run of ticks in phase `name` (empty if none)."""
    idx = np.flatnonzero(np.asarray(phases) == name)
    if len(idx) == 0:
        return idx
    breaks = np.flatnonzero(np.diff(idx) > 1)
    return idx[breaks[-1] + 1 :] if len(breaks) else idx
