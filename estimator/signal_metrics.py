"""Signal-quality metrics of the paper: PCC and RMSE (§4.2, §5) and MRE (eq. 11).

All take targets ``y`` and estimates ``y_hat`` of shape (M, N): M time samples of N components
(N = 6 for a wrench) and reduce over the samples.

- PCC, per component: Pearson's r between target and estimate. Undefined (NaN) where either
  signal is constant.
- RMSE, per component: sqrt(mean_i (y_i - y_hat_i)^2), in the units of the inputs (N and N m
  for physical wrenches, dimensionless on the paper's +/-5 scale).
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

FloatArray = npt.NDArray[np.float64]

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


def pcc(y: npt.ArrayLike, y_hat: npt.ArrayLike) -> FloatArray:
    """Pearson correlation per component, (N,); NaN where a signal is constant or M < 2."""
    a, b = _pair(y, y_hat)
    out = np.full(a.shape[1], np.nan)
    if a.shape[0] < 2:
        return out
    da, db = a - a.mean(axis=0), b - b.mean(axis=0)
    den = np.sqrt((da * da).sum(axis=0) * (db * db).sum(axis=0))
    ok = den > 0.0
    out[ok] = (da * db).sum(axis=0)[ok] / den[ok]
    return np.clip(out, -1.0, 1.0)


def rmse(y: npt.ArrayLike, y_hat: npt.ArrayLike) -> FloatArray:
    """Root mean squared error per component, (N,), in the inputs' units; NaN if M = 0."""
    a, b = _pair(y, y_hat)
    if a.shape[0] == 0:
        return np.full(a.shape[1], np.nan)
    return np.sqrt(np.mean((a - b) ** 2, axis=0))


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
    """`obj` (nested dicts, lists, tuples, floats) with every NaN or infinite float as None,
    so that ``json.dumps(..., allow_nan=False)`` writes standard JSON."""
    if isinstance(obj, float | np.floating):
        return json_float(float(obj))
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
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
