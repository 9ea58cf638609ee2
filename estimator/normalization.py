"""Signal normalization of the paper (§3), fitted on training data and invertible.

- Tool vector X_tool = [P (3) m, Lambda (3) unit, theta rad, s]: the tool-tip position P has
  its training mean removed and is scaled per axis so the training data spans +/-1. Lambda is
  a unit vector (already within +/-1) and s is 0/1 (the paper leaves it as is): both pass
  through. The paper keeps the orientation fixed and drops theta; we map it to +/-1 as
  theta / pi (theta in [-pi, pi]).
- Wrench [Fx Fy Fz (N), Tx Ty Tz (N m)]: offset-compensated and scaled per component to +/-5.
  `offset="midrange"` (default) subtracts the centre of the training range, so each component
  spans exactly [-5, 5] on the training data, as in the paper's plots; `offset="none"` keeps
  0 N at 0 and scales by the largest magnitude. The paper's sensor offset (bias) is not given.

The fitted numbers are stored (`to_dict` / `from_dict`, JSON) next to a model's weights, so the
estimator's normalized outputs come back in N and N m with `denormalize_wrench`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from estimator.observation import TOOL_DIM, WRENCH_COMPONENTS, FloatArray
from robots.config import check_fields, field

WrenchOffset = Literal["midrange", "none"]

SCHEMA = "haptic-rcnn-teleop/normalizer"
SCHEMA_VERSION = 1
TOOL_RANGE = 1.0  # normalized tool position spans +/- this on the training data
WRENCH_RANGE = 5.0  # normalized wrench spans +/- this on the training data
_MIN_SPAN = 1e-9  # a component that never varies keeps unit scale instead of dividing by 0


def _stack(data: npt.ArrayLike | Sequence[npt.ArrayLike], width: int, name: str) -> FloatArray:
    if isinstance(data, list | tuple):
        parts = [np.asarray(d, np.float64).reshape(-1, width) for d in data]
        arr = np.concatenate(parts) if parts else np.empty((0, width))
    else:
        arr = np.asarray(data, np.float64).reshape(-1, width)
    if arr.shape[0] == 0:
        raise ValueError(f"cannot fit the normalizer on empty {name} data")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} training data contain NaN or inf")
    return arr


@dataclass(frozen=True)
class Normalizer:
    """Affine maps between physical and normalized signals, fitted on training data.

    normalized position = TOOL_RANGE * (P - tool_mean_m) / tool_half_range_m;
    normalized wrench = WRENCH_RANGE * (w - wrench_offset) / wrench_half_range.

    Attributes:
        tool_mean_m: Training mean of the tool-tip position [m], (3,).
        tool_half_range_m: Largest |P - mean| per axis on the training data [m], (3,).
        wrench_offset: Offset removed from the wrench [N, N m], (6,).
        wrench_half_range: Largest |w - offset| per component [N, N m], (6,).
    """

    tool_mean_m: tuple[float, ...] = field(length=3)  # (3,)
    tool_half_range_m: tuple[float, ...] = field(length=3, gt=0.0)  # (3,)
    wrench_offset: tuple[float, ...] = field(length=6)  # (6,)
    wrench_half_range: tuple[float, ...] = field(length=6, gt=0.0)  # (6,)

    def __post_init__(self) -> None:
        check_fields(self, "Normalizer")  # finite numbers, lengths, positive ranges

    @classmethod
    def fit(
        cls,
        x_tool: npt.ArrayLike | Sequence[npt.ArrayLike],
        wrench: npt.ArrayLike | Sequence[npt.ArrayLike],
        offset: WrenchOffset = "midrange",
    ) -> Normalizer:
        """Fit on training data only (never on test episodes).

        Args:
            x_tool: (N, 8) tool vectors, or a list of per-episode (N_i, 8) arrays.
            wrench: (N, 6) wrenches [N, N m], or a list of per-episode (N_i, 6) arrays.
            offset: "midrange" or "none" (see the module docstring).
        """
        tool = _stack(x_tool, TOOL_DIM, "x_tool")
        w = _stack(wrench, len(WRENCH_COMPONENTS), "wrench")
        p = tool[:, :3]
        mean = p.mean(axis=0)
        tool_half = np.maximum(np.abs(p - mean).max(axis=0), _MIN_SPAN)
        if offset == "midrange":
            w_off = 0.5 * (w.max(axis=0) + w.min(axis=0))
        elif offset == "none":
            w_off = np.zeros(w.shape[1])
        else:
            raise ValueError(f"offset must be 'midrange' or 'none', got {offset!r}")
        w_half = np.maximum(np.abs(w - w_off).max(axis=0), _MIN_SPAN)
        return cls(
            tool_mean_m=tuple(float(x) for x in mean),
            tool_half_range_m=tuple(float(x) for x in tool_half),
            wrench_offset=tuple(float(x) for x in w_off),
            wrench_half_range=tuple(float(x) for x in w_half),
        )

    # -- tool -------------------------------------------------------------------------------

    def normalize_tool(self, x_tool: npt.ArrayLike) -> FloatArray:
        """Normalized tool vector(s), (..., 8) -> (..., 8)."""
        x = np.array(x_tool, np.float64)  # a copy
        if x.shape[-1] != TOOL_DIM:
            raise ValueError(f"x_tool must end in {TOOL_DIM} values, got shape {x.shape}")
        x[..., :3] = TOOL_RANGE * (x[..., :3] - self.tool_mean_m) / self.tool_half_range_m
        x[..., 6] = x[..., 6] / math.pi
        return x

    @property
    def tool_position_per_m(self) -> tuple[float, float, float]:
        """How far the normalized tool position moves per metre, per axis."""
        x, y, z = (TOOL_RANGE / h for h in self.tool_half_range_m)
        return x, y, z

    def denormalize_tool(self, x_norm: npt.ArrayLike) -> FloatArray:
        """Inverse of `normalize_tool`."""
        x = np.array(x_norm, np.float64)
        if x.shape[-1] != TOOL_DIM:
            raise ValueError(f"x_tool must end in {TOOL_DIM} values, got shape {x.shape}")
        x[..., :3] = x[..., :3] / TOOL_RANGE * self.tool_half_range_m + self.tool_mean_m
        x[..., 6] = x[..., 6] * math.pi
        return x

    # -- wrench -----------------------------------------------------------------------------

    def normalize_wrench(self, wrench: npt.ArrayLike) -> FloatArray:
        """Normalized wrench(es), [N, N m] (..., 6) -> dimensionless (..., 6), +/-5 on training."""
        w = np.asarray(wrench, np.float64)
        if w.shape[-1] != 6:
            raise ValueError(f"wrench must end in 6 values, got shape {w.shape}")
        return WRENCH_RANGE * (w - self.wrench_offset) / self.wrench_half_range

    def denormalize_wrench(self, wrench_norm: npt.ArrayLike) -> FloatArray:
        """Physical wrench(es) [N, N m] (..., 6) from normalized ones."""
        w = np.asarray(wrench_norm, np.float64)
        if w.shape[-1] != 6:
            raise ValueError(f"wrench must end in 6 values, got shape {w.shape}")
        return w / WRENCH_RANGE * np.asarray(self.wrench_half_range) + self.wrench_offset

    @property
    def wrench_scale(self) -> FloatArray:
        """Normalized units per physical unit, per component, (6,): RMSE_N = RMSE_norm / scale."""
        return WRENCH_RANGE / np.asarray(self.wrench_half_range)

    # -- storage ----------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict, tagged with the schema and the ranges it maps to."""
        return {
            "schema": SCHEMA,
            "version": SCHEMA_VERSION,
            "tool_range": TOOL_RANGE,
            "wrench_range": WRENCH_RANGE,
            "wrench_components": list(WRENCH_COMPONENTS),
            "tool_mean_m": list(self.tool_mean_m),
            "tool_half_range_m": list(self.tool_half_range_m),
            "wrench_offset": list(self.wrench_offset),
            "wrench_half_range": list(self.wrench_half_range),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Normalizer:
        """Rebuild from `to_dict` output; ValueError if it is not one, or of another version."""
        if data.get("schema") != SCHEMA:
            raise ValueError(
                f"not a normalizer: schema {data.get('schema')!r}, expected {SCHEMA!r}"
            )
        if data.get("version") != SCHEMA_VERSION:
            raise ValueError(
                f"normalizer version {data.get('version')!r} is not supported "
                f"(this code reads {SCHEMA_VERSION})"
            )
        if data.get("tool_range") != TOOL_RANGE or data.get("wrench_range") != WRENCH_RANGE:
            raise ValueError(
                f"normalizer maps to tool +/-{data.get('tool_range')}, wrench "
                f"+/-{data.get('wrench_range')}; this code uses +/-{TOOL_RANGE}, +/-{WRENCH_RANGE}"
            )
        try:
            return cls(
                tool_mean_m=tuple(float(x) for x in data["tool_mean_m"]),
                tool_half_range_m=tuple(float(x) for x in data["tool_half_range_m"]),
                wrench_offset=tuple(float(x) for x in data["wrench_offset"]),
                wrench_half_range=tuple(float(x) for x in data["wrench_half_range"]),
            )
        except (KeyError, TypeError) as e:
            raise ValueError(f"normalizer dict is missing or has a malformed field: {e}") from None
