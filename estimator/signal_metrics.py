"""The one implementation of the signal metrics: PCC, pooled PCC, RMSE, NRMSE (docs/metrics.md)
and the paper's MRE (eq. 11), with the JSON form of their results (NaN as null).

report.json (`teleop.metrics`) and metrics.json (`estimator.evaluation`) both score with these,
so the two agree on the same data. All take the target (reference, truth) ``y`` first and the
estimate ``y_hat`` second, of shape (M, N): M time samples of N components (N = 6 for a
wrench), and reduce over the samples.

- Constant signals (`constant_columns`: peak to peak within 1e-12 of the signal's scale): a
  PCC whose *target* is constant is undefined, NaN, whatever the estimate does (there is
  nothing to follow); one whose *estimate* is constant while the target varies is 0.0 (the
  target moved and nothing followed it: the `zero` estimator scores 0 rather than dropping out
  of tables). A PCC of fewer than 2 samples is NaN.
- PCC, per component: Pearson's r between target and estimate, in [-1, 1].
- Pooled PCC, one number: Pearson's r of vector signals pooled over their components, each
  centred on its mean (components weigh by their variance), same constant-signal rule.
- RMSE, per component: sqrt(mean_i (y_i - y_hat_i)^2), in the units of the inputs (N and N m
  for physical wrenches, dimensionless on the paper's +/-5 scale).
- NRMSE, one number: the RMS of the vector error |y - y_hat| over the RMS of |y| (an estimate
  of zero gives 1; NaN when the target is zero throughout).
- MRE, one number (eq. 11, with the paper's tolerance delta = 1e-3):
  MRE = 1/M sum_i sum_j |y_i^j - y_hat_i^j| / delta. Despite its name it is not relative to
  the target: it is the absolute error summed over the N components, in units of delta, so
  MRE * delta / N is the mean absolute error. The paper computed it per batch and averaged
  over batches; over equal batches that is the mean over all samples computed here.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from estimator.observation import FloatArray

#: The paper's MRE tolerance delta (tables 2 and 3).
PAPER_MRE_DELTA = 1e-3


def _pair(y: npt.ArrayLike, y_hat: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    a = np.asarray(y, np.float64)
    b = np.asarray(y_hat, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"target {a.shape} and estimate {b.shape} differ in shape")
    if a.ndim == 1:
        a, b = a[:, None], b[:, None]
    if a.ndim != 2:
        raise ValueError(f"expected (samples, components), got shape {a.shape}")
    return a, b


#: A signal is constant when its spread is within this share of its scale (max(|x|, 1)).
CONSTANT_TOLERANCE = 1e-12


def constant_columns(x: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """Per column of (M, N) `x` (or (M,)): constant up to rounding (peak to peak within
    `CONSTANT_TOLERANCE` of the scale), (N,)."""
    a = np.asarray(x, np.float64)
    a = a[:, None] if a.ndim == 1 else a
    if a.shape[0] == 0:
        return np.ones(a.shape[1], bool)
    scale = np.maximum(np.max(np.abs(a), axis=0), 1.0)
    return np.ptp(a, axis=0) <= CONSTANT_TOLERANCE * scale


def constant_from_moments(
    n: npt.ArrayLike, mean: npt.ArrayLike, m2: npt.ArrayLike
) -> npt.NDArray[np.bool_]:
    """`constant_columns` for a signal known only by its sample count, mean and sum of squared
    deviations (episode moments): its RMS deviation within `CONSTANT_TOLERANCE` of its scale
    (max(|mean|, 1)); also True where n = 0."""
    n_, mean_, m2_ = (np.asarray(v, np.float64) for v in (n, mean, m2))
    tol = n_ * (CONSTANT_TOLERANCE * np.maximum(np.abs(mean_), 1.0)) ** 2
    return ~(m2_ > tol) | ~(n_ > 0)


def correlation(
    s_yy: npt.ArrayLike,
    s_hh: npt.ArrayLike,
    s_yh: npt.ArrayLike,
    target_constant: npt.ArrayLike,
    estimate_constant: npt.ArrayLike,
) -> FloatArray:
    """Pearson's r from centred sums of squares and products, with the constant-signal rule:
    NaN where the target is constant, else 0.0 where the estimate is; clipped to [-1, 1].

    Args:
        s_yy, s_hh: Sums of squared deviations of target and estimate from their means.
        s_yh: Sum of the products of their deviations.
        target_constant, estimate_constant: Where each is constant (broadcast together).
    """
    syy, shh, syh = (np.asarray(v, np.float64) for v in (s_yy, s_hh, s_yh))
    y_const, h_const = np.asarray(target_constant, bool), np.asarray(estimate_constant, bool)
    shape = np.broadcast_shapes(syy.shape, shh.shape, syh.shape, y_const.shape, h_const.shape)
    syy, shh, syh, y_const, h_const = (
        np.broadcast_to(v, shape) for v in (syy, shh, syh, y_const, h_const)
    )
    out = np.zeros(shape)
    ok = ~(y_const | h_const)
    out[ok] = syh[ok] / np.sqrt(syy[ok] * shh[ok])
    np.clip(out, -1.0, 1.0, out=out)
    out[y_const] = np.nan
    return out


def pcc(y: npt.ArrayLike, y_hat: npt.ArrayLike) -> FloatArray:
    """Pearson correlation per component, (N,): NaN where the target is constant or M < 2,
    else 0.0 where the estimate is constant."""
    a, b = _pair(y, y_hat)
    if a.shape[0] < 2:
        return np.full(a.shape[1], np.nan)
    da, db = a - a.mean(axis=0), b - b.mean(axis=0)
    return correlation(
        np.sum(da * da, axis=0),
        np.sum(db * db, axis=0),
        np.sum(db * da, axis=0),
        constant_columns(a),
        constant_columns(b),
    )


def pooled_pcc(y: npt.ArrayLike, y_hat: npt.ArrayLike) -> float:
    """Pearson correlation of vector signals (M, N), pooled over the components (each centred
    on its mean, so the dominant axis dominates): NaN if the target is constant in every
    component, else 0.0 if the estimate is."""
    a, b = _pair(y, y_hat)
    if a.shape[0] < 2:
        return math.nan
    da, db = a - a.mean(axis=0), b - b.mean(axis=0)
    r = correlation(
        float(np.sum(da * da)),
        float(np.sum(db * db)),
        float(np.sum(db * da)),
        bool(np.all(constant_columns(a))),
        bool(np.all(constant_columns(b))),
    )
    return float(r)


def rmse(y: npt.ArrayLike, y_hat: npt.ArrayLike) -> FloatArray:
    """Root mean squared error per component, (N,), in the inputs' units; NaN if M = 0."""
    a, b = _pair(y, y_hat)
    if a.shape[0] == 0:
        return np.full(a.shape[1], np.nan)
    return np.sqrt(np.mean((b - a) ** 2, axis=0))


def vector_rmse(y: npt.ArrayLike, y_hat: npt.ArrayLike) -> float:
    """RMS over the samples of the norm of the vector error |y_hat - y|, (M, N) each; NaN if
    M = 0."""
    a, b = _pair(y, y_hat)
    if a.shape[0] == 0:
        return math.nan
    return float(np.sqrt(np.mean(np.sum((b - a) ** 2, axis=1))))


def nrmse(y: npt.ArrayLike, y_hat: npt.ArrayLike) -> float:
    """`vector_rmse` over the RMS of |y|: an estimate of zero gives 1; NaN if y is zero
    throughout (or M = 0)."""
    a, _ = _pair(y, y_hat)
    ref = float(np.sqrt(np.mean(np.sum(a * a, axis=1)))) if a.shape[0] else 0.0
    return vector_rmse(y, y_hat) / ref if ref > 0.0 else math.nan


def mre(y: npt.ArrayLike, y_hat: npt.ArrayLike, delta: float = PAPER_MRE_DELTA) -> float:
    """The paper's MRE (eq. 11): mean over samples of sum_j |error_j| / delta; NaN if M = 0."""
    if not delta > 0.0:
        raise ValueError(f"delta must be > 0, got {delta}")
    a, b = _pair(y, y_hat)
    if a.shape[0] == 0:
        return math.nan
    return float(np.abs(a - b).sum(axis=1).mean() / delta)


class SignalMetrics(NamedTuple):
    """PCC, RMSE and MRE of one set of estimates.

    Attributes:
        pcc: Pearson correlation per component, (N,).
        rmse: RMSE per component, (N,), in the inputs' units.
        mre: The paper's MRE with `delta`.
        n_samples: M.
    """

    pcc: FloatArray
    rmse: FloatArray
    mre: float
    n_samples: int

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict; NaN becomes None (null)."""
        return {
            "pcc": json_floats(self.pcc),
            "rmse": json_floats(self.rmse),
            "mre": json_float(self.mre),
            "n_samples": self.n_samples,
        }


def signal_metrics(
    y: npt.ArrayLike, y_hat: npt.ArrayLike, delta: float = PAPER_MRE_DELTA
) -> SignalMetrics:
    """All three metrics of `y_hat` against `y`, both (M, N)."""
    a, b = _pair(y, y_hat)
    return SignalMetrics(pcc(a, b), rmse(a, b), mre(a, b, delta), int(a.shape[0]))


def json_float(x: float) -> float | None:
    """`x` as a float, or None if it is NaN or infinite (JSON has no NaN)."""
    x = float(x)
    return x if math.isfinite(x) else None


def json_floats(values: npt.ArrayLike) -> list[float | None]:
    """A 1-D array as a list of floats, NaN and inf as None."""
    return [json_float(v) for v in np.asarray(values, np.float64).ravel()]


def json_safe(obj: Any) -> Any:
    """`obj` (nested dicts, lists, tuples, numpy arrays and scalars) as plain JSON-able Python,
    every NaN or infinite float as None, so that ``json.dumps(..., allow_nan=False)`` writes
    standard JSON."""
    if isinstance(obj, dict):
        return {k if isinstance(k, str) else str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        return json_float(float(obj))
    return obj


def summary(
    y: npt.ArrayLike, y_hat: npt.ArrayLike, delta: float = PAPER_MRE_DELTA
) -> dict[str, Any]:
    """JSON-able metrics of normalized signals: per-component PCC and RMSE, their means, MRE.

    Keys: ``pcc``, ``rmse_normalized`` (lists of N), ``pcc_mean``, ``rmse_normalized_mean``
    (means over the components that are defined), ``mre``, ``n_samples``.
    """
    m = signal_metrics(y, y_hat, delta)
    return {
        "pcc": json_floats(m.pcc),
        "rmse_normalized": json_floats(m.rmse),
        "pcc_mean": json_float(float(np.nanmean(m.pcc))) if np.isfinite(m.pcc).any() else None,
        "rmse_normalized_mean": (
            json_float(float(np.nanmean(m.rmse))) if np.isfinite(m.rmse).any() else None
        ),
        "mre": json_float(m.mre),
        "n_samples": m.n_samples,
    }
