"""`armax`: the paper's time-series baseline (§4.4, §5.3), an ARMAX model on tool data only.

Per wrench component j (six MISO models) with the normalized tool vector u (8 inputs) and the
normalized wrench y (the paper's +/-5 scale)::

    A_j(q) y_j(t) = sum_m B_jm(q) u_m(t - nk) + d_j + C_j(q) e_j(t)
    A(q) = 1 + a_1 q^-1 + ... + a_na q^-na,  B(q) = b_0 + ... + b_{nb-1} q^-(nb-1),
    C(q) = 1 + c_1 q^-1 + ... + c_nc q^-nc.

Fitting (the paper used MATLAB's prediction-error search; we use the Hannan-Rissanen
least-squares method, which needs no iterative search and is fast on long records):

1. a long ARX model (order `long_ar`) is fitted by least squares, and its one-step residuals
   estimate the innovations e(t);
2. y(t) is regressed on its own lags, the input lags, the estimated innovation lags and a
   constant (least squares with a small ridge, `RIDGE` of the mean diagonal of the normal
   equations, so inputs that are collinear, e.g. a fixed orientation, do no harm).

Lags never cross episodes. Running: the measured force is not available online, so the model
is *simulated*: lagged outputs are its own past estimates and future innovations are zero (what
MATLAB's ``compare`` does), from a zero state at `reset()`. C then only shapes the fit. A fitted
A(q) with roots on or outside the unit circle would let the simulation diverge; such roots are
pulled to radius `max_root_radius` and the file records it.

The model is one JSON file (format ``haptic-rcnn-teleop/armax``): orders, coefficients and the
signal scales; never a pickle. Fit it with ``estimator train --case armax``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from estimator.base import NO_FRAMES, Estimator, InputNeeds
from estimator.checkpoint import missing_file
from estimator.estimators.rcnn import SignalScaling
from estimator.exceptions import ModelFileError
from estimator.json_file import read_json_object
from estimator.model_info import ARMAX_FORMAT, armax_file
from estimator.observation import TOOL_DIM, FloatArray, Observation
from estimator.registry import register
from robots.config import check_fields, field

ARMAX_FORMAT_VERSION = 1
WRENCH_DIM = 6


@dataclass(frozen=True)
class ArmaxOrders:
    """Polynomial orders of the ARMAX model.

    Attributes:
        na: Order of A (output lags).
        nb: Number of B coefficients per input (input lags nk .. nk + nb - 1).
        nc: Order of C (innovation lags).
        nk: Input delay [samples] (0: the force at t depends on the tool at t).
        long_ar: Order of the long ARX model that estimates the innovations.
        max_root_radius: Largest root magnitude of A kept for a stable simulation.
    """

    na: int = field(2, min=0)
    nb: int = field(2, min=1)
    nc: int = field(2, min=0)
    nk: int = field(0, min=0)
    long_ar: int = field(20, min=1)
    max_root_radius: float = field(0.995, gt=0.0, lt=1.0)

    def __post_init__(self) -> None:
        check_fields(self, "armax")  # types and the bounds declared on the fields
        if self.long_ar < max(self.na, self.nc, 1):
            raise ValueError(
                f"armax: na and nc must be at most {self.long_ar}, the order of the long ARX "
                f"model that estimates the innovations; got na={self.na}, nc={self.nc}"
            )

    @property
    def max_lag(self) -> int:
        """Samples of history a regression row needs."""
        return max(self.na, self.nk + self.nb - 1, self.nc)

    @classmethod
    def parse(cls, text: str) -> ArmaxOrders:
        """From "na,nb,nc[,nk]" (e.g. "2,2,2,0")."""
        try:
            values = [int(v) for v in text.split(",")]
        except ValueError:
            raise ValueError(
                f"armax orders: expected integers 'na,nb,nc[,nk]', got {text!r}"
            ) from None
        if len(values) not in (3, 4):
            raise ValueError(f"armax orders: expected 'na,nb,nc[,nk]', got {text!r}")
        return cls(*values)


def _lags(x: FloatArray, lags: Sequence[int]) -> FloatArray:
    """Columns x(t - l) for l in lags, rows t = 0..N-1 (zeros before the start), (N, L * D)."""
    n = x.shape[0]
    x2 = x.reshape(n, -1)
    cols = []
    for lag in lags:
        shifted = np.zeros_like(x2)
        if lag < n:
            shifted[lag:] = x2[: n - lag]
        cols.append(shifted)
    return np.concatenate(cols, axis=1) if cols else np.zeros((n, 0))


#: Ridge penalty of the least-squares fits, relative to the mean squared regressor [-]. The
#: shaft-axis inputs are nearly constant, i.e. collinear with the offset column: plain least
#: squares gives them cancelling gains of thousands, harmless on the fit, explosive in
#: simulation. A small penalty (the offset column excluded) removes that direction.
RIDGE = 1e-4


def _ridge(x: FloatArray, y: FloatArray) -> FloatArray:
    """argmin |x b - y|^2 + RIDGE * mean(x^2) |b[:-1]|^2 (last column: the unpenalized offset)."""
    gram = x.T @ x
    pen = RIDGE * float(np.trace(gram)) / gram.shape[0]
    reg = np.eye(gram.shape[0]) * pen
    reg[-1, -1] = 0.0
    return np.linalg.solve(gram + reg, x.T @ y)


def _stabilize(a: FloatArray, radius: float) -> tuple[FloatArray, bool]:
    """A's coefficients with roots beyond `radius` pulled onto it."""
    if a.size == 0:
        return a, False
    roots = np.roots(np.concatenate([[1.0], a]))
    big = np.abs(roots) > radius
    if not big.any():
        return a, False
    roots[big] *= radius / np.abs(roots[big])
    return np.real(np.poly(roots))[1:], True


@dataclass(frozen=True)
class ArmaxModel:
    """Fitted ARMAX coefficients of the six wrench components (normalized signals).

    Attributes:
        orders: The orders.
        a: (6, na) coefficients of A.
        b: (6, 8, nb) coefficients of B per input.
        c: (6, nc) coefficients of C.
        d: (6,) constants.
        scaling: Physical <-> normalized signals.
        stabilized: Per component, whether A's roots were pulled inside the unit circle.
    """

    orders: ArmaxOrders
    a: FloatArray
    b: FloatArray
    c: FloatArray
    d: FloatArray
    scaling: SignalScaling
    stabilized: tuple[bool, ...] = (False,) * WRENCH_DIM

    @classmethod
    def fit(
        cls,
        inputs: Sequence[npt.ArrayLike],
        outputs: Sequence[npt.ArrayLike],
        scaling: SignalScaling,
        orders: ArmaxOrders | None = None,
    ) -> ArmaxModel:
        """Hannan-Rissanen least squares (lightly ridge-regularized) on normalized episodes.

        Args:
            inputs: Per episode, the normalized tool vectors (N_i, 8).
            outputs: Per episode, the normalized wrenches (N_i, 6).
            scaling: Stored with the model to map observations and estimates.
            orders: Polynomial orders.

        Raises:
            ValueError: Mismatched episodes or too few samples for the orders.
        """
        o = orders or ArmaxOrders()
        us = [np.asarray(u, np.float64) for u in inputs]
        ys = [np.asarray(y, np.float64) for y in outputs]
        if len(us) != len(ys) or not us:
            raise ValueError("armax: needs as many input as output episodes, at least one")
        for u, y in zip(us, ys, strict=True):
            if u.shape[0] != y.shape[0] or u.shape[1:] != (TOOL_DIM,) or y.shape[1:] != (6,):
                raise ValueError(f"armax: episode shapes u {u.shape}, y {y.shape} do not fit")
        a = np.zeros((WRENCH_DIM, o.na))
        b = np.zeros((WRENCH_DIM, TOOL_DIM, o.nb))
        c = np.zeros((WRENCH_DIM, o.nc))
        d = np.zeros(WRENCH_DIM)
        stabilized = []
        in_lags = list(range(o.nk, o.nk + o.nb))
        for j in range(WRENCH_DIM):
            # Step 1: long ARX -> innovation estimates, episode by episode.
            rows, targets, keep = [], [], []
            for u, y in zip(us, ys, strict=True):
                yj = y[:, j]
                x = np.hstack(
                    [_lags(yj, range(1, o.long_ar + 1)), _lags(u, in_lags), np.ones((len(yj), 1))]
                )
                rows.append(x)
                targets.append(yj)
                keep.append(np.arange(len(yj)) >= max(o.long_ar, o.max_lag))
            x_all, y_all, k_all = np.vstack(rows), np.concatenate(targets), np.concatenate(keep)
            if k_all.sum() <= x_all.shape[1]:
                raise ValueError(f"armax: {int(k_all.sum())} usable samples are too few")
            theta = _ridge(x_all[k_all], y_all[k_all])
            # Step 2: regress on output, input and innovation lags.
            rows, targets, keep = [], [], []
            start = 0
            for u, y in zip(us, ys, strict=True):
                n = len(y)
                yj = y[:, j]
                e = yj - x_all[start : start + n] @ theta
                e[: o.long_ar] = 0.0  # no estimate before the long model has its history
                start += n
                x = np.hstack(
                    [
                        -_lags(yj, range(1, o.na + 1)),
                        _lags(u, in_lags),
                        _lags(e, range(1, o.nc + 1)),
                        np.ones((n, 1)),
                    ]
                )
                rows.append(x)
                targets.append(yj)
                keep.append(np.arange(n) >= o.long_ar + o.nc)
            x2, y2, k2 = np.vstack(rows), np.concatenate(targets), np.concatenate(keep)
            beta = _ridge(x2[k2], y2[k2])
            aj = beta[: o.na]
            bj = beta[o.na : o.na + o.nb * TOOL_DIM].reshape(o.nb, TOOL_DIM).T  # (8, nb)
            cj = beta[o.na + o.nb * TOOL_DIM : -1]
            aj, moved = _stabilize(aj, o.max_root_radius)
            a[j], b[j], c[j], d[j] = aj, bj, cj, beta[-1]
            stabilized.append(moved)
        return cls(o, a, b, c, d, scaling, tuple(stabilized))

    def simulate(self, u: npt.ArrayLike) -> FloatArray:
        """Normalized wrench (N, 6) from normalized tool vectors (N, 8), zero initial state:
        what `ArmaxSimulator` gives step by step, as one linear filter per component."""
        from scipy.signal import lfilter

        u = np.asarray(u, np.float64)
        n, o = len(u), self.orders
        if n == 0:
            return np.zeros((0, WRENCH_DIM))
        lagged = np.zeros((n, o.nb, TOOL_DIM))  # u(t - nk - i), zero before the start
        for i in range(o.nb):
            shift = o.nk + i
            if shift < n:
                lagged[shift:, i] = u[: n - shift]
        x = self.d[None, :] + np.einsum("jmi,tim->tj", self.b, lagged)  # (N, 6)
        out = np.empty((n, WRENCH_DIM))
        for j in range(WRENCH_DIM):
            out[:, j] = lfilter([1.0], np.concatenate([[1.0], self.a[j]]), x[:, j])
        return out

    # -- storage ----------------------------------------------------------------------------

    def to_dict(self, meta: dict[str, Any] | None = None) -> dict[str, Any]:
        """The JSON document of this model."""
        o = self.orders
        return {
            "format": ARMAX_FORMAT,
            "format_version": ARMAX_FORMAT_VERSION,
            "model_type": "armax",
            "orders": {
                "na": o.na,
                "nb": o.nb,
                "nc": o.nc,
                "nk": o.nk,
                "long_ar": o.long_ar,
                "max_root_radius": o.max_root_radius,
            },
            "inputs": "normalized X_tool [P, Lambda, theta, s] (8)",
            "outputs": "normalized wrench [Fx Fy Fz Tx Ty Tz] (+/-5 scale)",
            "coefficients": {
                "a": self.a.tolist(),
                "b": self.b.tolist(),
                "c": self.c.tolist(),
                "d": self.d.tolist(),
            },
            "stabilized": list(self.stabilized),
            "normalization": self.scaling.to_mapping(),
            "meta": dict(meta or {}),
        }

    def save(self, path: str | os.PathLike[str], meta: dict[str, Any] | None = None) -> Path:
        """Write ``<stem>.json``; returns the path written."""
        p = armax_file(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(meta), indent=2) + "\n")
        os.replace(tmp, p)
        return p

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "armax model") -> ArmaxModel:
        """Rebuild from `to_dict` output.

        Raises:
            ModelFileError: Another format or version, or malformed coefficients.
        """
        if data.get("format") != ARMAX_FORMAT:
            raise ModelFileError(f"{source}: format {data.get('format')!r}, not {ARMAX_FORMAT!r}")
        if data.get("model_type", "armax") != "armax":
            raise ModelFileError(
                f"{source}: model_type {data.get('model_type')!r} in an ARMAX file, not 'armax'"
            )
        if data.get("format_version") != ARMAX_FORMAT_VERSION:
            raise ModelFileError(
                f"{source}: format_version {data.get('format_version')!r}; this software reads "
                f"{ARMAX_FORMAT_VERSION}"
            )
        try:
            o = ArmaxOrders(**data["orders"])
            co = data["coefficients"]
            a = np.asarray(co["a"], np.float64).reshape(WRENCH_DIM, o.na)
            b = np.asarray(co["b"], np.float64).reshape(WRENCH_DIM, TOOL_DIM, o.nb)
            c = np.asarray(co["c"], np.float64).reshape(WRENCH_DIM, o.nc)
            d = np.asarray(co["d"], np.float64).reshape(WRENCH_DIM)
            scaling = SignalScaling.from_stored(data.get("normalization"))
            stabilized = _stabilized(data.get("stabilized", [False] * WRENCH_DIM))
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFileError(f"{source}: malformed ARMAX model ({exc})") from exc
        if not all(np.all(np.isfinite(v)) for v in (a, b, c, d)):
            raise ModelFileError(f"{source}: coefficients contain NaN or inf")
        return cls(o, a, b, c, d, scaling, stabilized)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ArmaxModel:
        """Read ``<stem>.json``.

        Raises:
            ModelFileError: Missing, unreadable or not an ARMAX model; the message names it.
        """
        p = armax_file(path)
        if not p.is_file():
            raise missing_file(path, p)
        return cls.from_dict(read_json_object(p, ModelFileError), str(p))


def _stabilized(value: object) -> tuple[bool, ...]:
    if not (isinstance(value, list) and len(value) == WRENCH_DIM):
        raise ValueError(f"stabilized: needs a list of {WRENCH_DIM} true/false, got {value!r}")
    if not all(isinstance(v, bool) for v in value):
        raise ValueError(f"stabilized: needs true or false per component, got {value!r}")
    return tuple(value)


class ArmaxSimulator:
    """Runs an `ArmaxModel` one sample at a time (simulation: its own past outputs)."""

    def __init__(self, model: ArmaxModel) -> None:
        self.model = model
        o = model.orders
        self._y = np.zeros((max(o.na, 1), WRENCH_DIM))  # newest first: y(t-1), y(t-2), ...
        self._u = np.zeros((o.nk + o.nb, TOOL_DIM))  # newest first: u(t), u(t-1), ...

    def reset(self) -> None:
        """Zero state (normalized signals at 0)."""
        self._y[:] = 0.0
        self._u[:] = 0.0

    def step(self, u_t: npt.ArrayLike) -> FloatArray:
        """Normalized wrench (6,) at t from the normalized tool vector (8,) at t."""
        m, o = self.model, self.model.orders
        self._u = np.roll(self._u, 1, axis=0)
        self._u[0] = np.asarray(u_t, np.float64)
        u_lags = self._u[o.nk : o.nk + o.nb]  # (nb, 8): u(t - nk - i)
        y = m.d + np.einsum("jmi,im->j", m.b, u_lags)
        if o.na:
            y -= np.einsum("ji,ij->j", m.a, self._y[: o.na])
        if o.na:
            self._y = np.roll(self._y, 1, axis=0)
            self._y[0] = y
        return y


@register("armax")
class ArmaxEstimator(Estimator):
    """The paper's ARMAX baseline on tool data (simulation mode); option model=PATH (.json).

    Raises:
        ModelFileError: No model given, or the file is missing or not an ARMAX model.
    """

    takes_model = True

    def __init__(self, model: str | os.PathLike[str] | None = None, **_: Any) -> None:
        if model is None or str(model) == "":
            raise ModelFileError(
                "armax: needs model=PATH (fit one with `estimator train --case armax`)"
            )
        self.model_path = str(model)
        self.model = ArmaxModel.load(model)
        self.scaling = self.model.scaling
        self._sim = ArmaxSimulator(self.model)
        self.last_normalized: FloatArray = np.zeros(WRENCH_DIM)

    def reset(self) -> None:
        self._sim.reset()

    def update(self, observation: Observation) -> FloatArray:
        x = np.asarray(observation.x_tool, np.float64)
        if x.shape != (TOOL_DIM,):
            raise ValueError(f"x_tool must be ({TOOL_DIM},), got {x.shape}")
        self.last_normalized = self._sim.step(self.scaling.normalize_tool(x))
        return self.scaling.denormalize_wrench(self.last_normalized)

    def input_needs(self) -> InputNeeds:
        return NO_FRAMES  # the tool vector only

    def describe(self) -> dict[str, Any]:
        o = self.model.orders
        return {
            "name": self.name,
            "model": self.model_path,
            "orders": {"na": o.na, "nb": o.nb, "nc": o.nc, "nk": o.nk},
        }
