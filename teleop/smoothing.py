"""Jerk-limited smoothing of the slave target with ruckig, one cycle per haptic tick.

A new target arrives every tick; the free (community) ruckig needs it set on the input each
cycle and then recomputes a time-optimal profile from the current reference state, so the
reference is continuous in position, velocity and acceleration and stays within the limits
(per axis, not by norm) whatever the target does. Targets are treated as rest points (target
velocity and acceleration zero) unless a target velocity is given.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ruckig import InputParameter, OutputParameter, Result, Ruckig, RuckigError

from estimator.observation import FloatArray
from robots.config import field


class SmoothingError(RuntimeError):
    """Ruckig refused the input or failed to compute a trajectory."""


@dataclass(frozen=True)
class SmoothingConfig:
    """Kinematic limits of the smoothed slave reference (per axis)."""

    dofs: int = field(3, choices=(3, 6))  # 3: position; 6: position + 3 rotation coordinates
    max_velocity_m_per_s: float = field(0.25, gt=0.0)  # [m/s]
    max_acceleration_m_per_s2: float = field(2.5, gt=0.0)  # [m/s^2]
    max_jerk_m_per_s3: float = field(100.0, gt=0.0)  # [m/s^3]
    max_angular_velocity_rad_per_s: float = field(1.5, gt=0.0)  # [rad/s] (dofs = 6)
    max_angular_acceleration_rad_per_s2: float = field(15.0, gt=0.0)  # [rad/s^2] (dofs = 6)
    max_angular_jerk_rad_per_s3: float = field(500.0, gt=0.0)  # [rad/s^3] (dofs = 6)

    def limits(self) -> tuple[list[float], list[float], list[float]]:
        """Per-DoF (velocity, acceleration, jerk) limits."""
        lin = [self.max_velocity_m_per_s, self.max_acceleration_m_per_s2, self.max_jerk_m_per_s3]
        ang = [
            self.max_angular_velocity_rad_per_s,
            self.max_angular_acceleration_rad_per_s2,
            self.max_angular_jerk_rad_per_s3,
        ]
        n_ang = self.dofs - 3
        v, a, j = ([lin[i]] * 3 + [ang[i]] * n_ang for i in range(3))
        return v, a, j


@dataclass(frozen=True)
class SmoothedReference:
    """The reference for one tick, each (dofs,)."""

    position: FloatArray  # [m] (and [rad] for dofs 4..6)
    velocity: FloatArray  # [m/s]
    acceleration: FloatArray  # [m/s^2]
    finished: bool  # the reference has reached the current target


class RuckigSmoother:
    """Online jerk-limited trajectory from the current reference to each new target.

    Args:
        config: Limits.
        dt_s: Cycle time [s] (the haptic tick).
        initial_position: Reference at rest here, (dofs,) (default zeros).
    """

    def __init__(
        self,
        config: SmoothingConfig | None = None,
        dt_s: float = 0.001,
        initial_position: FloatArray | None = None,
    ) -> None:
        self.config = config or SmoothingConfig()
        self.dofs = self.config.dofs
        self.dt_s = dt_s
        self._otg = Ruckig(self.dofs, dt_s)
        self._inp = InputParameter(self.dofs)
        self._out = OutputParameter(self.dofs)
        v, a, j = self.config.limits()
        self._inp.max_velocity, self._inp.max_acceleration, self._inp.max_jerk = v, a, j
        self.reset(np.zeros(self.dofs) if initial_position is None else initial_position)

    def reset(self, position: FloatArray, velocity: FloatArray | None = None) -> None:
        """Restart from `position` (and `velocity`, default zero), zero acceleration."""
        p = self._vector(position, "position")
        v = np.zeros(self.dofs) if velocity is None else self._vector(velocity, "velocity")
        self._inp.current_position = p.tolist()
        self._inp.current_velocity = v.tolist()
        self._inp.current_acceleration = [0.0] * self.dofs
        self._inp.target_position = p.tolist()
        self._inp.target_velocity = [0.0] * self.dofs
        self._otg.reset()
        self._ref = SmoothedReference(p, v, np.zeros(self.dofs), True)

    @property
    def reference(self) -> SmoothedReference:
        """The last reference returned (or the reset state)."""
        return self._ref

    def _vector(self, x: FloatArray, name: str) -> FloatArray:
        a = np.asarray(x, dtype=float).reshape(-1)
        if a.shape != (self.dofs,):
            raise SmoothingError(f"{name} must have {self.dofs} values, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise SmoothingError(f"{name} must be finite, got {a.tolist()}")
        return a

    def update(
        self, target_position: FloatArray, target_velocity: FloatArray | None = None
    ) -> SmoothedReference:
        """Advance one cycle towards `target_position` (given every tick).

        Raises:
            SmoothingError: For a malformed or non-finite target, or when ruckig fails; the
                message names the target, the current state and ruckig's reason.
        """
        self._inp.target_position = self._vector(target_position, "target_position").tolist()
        if target_velocity is not None:
            self._inp.target_velocity = self._vector(target_velocity, "target_velocity").tolist()
        try:
            result = self._otg.update(self._inp, self._out)
        except RuckigError as e:
            raise SmoothingError(f"ruckig refused the input: {str(e).strip()}") from None
        if result not in (Result.Working, Result.Finished):
            raise SmoothingError(
                f"ruckig failed ({result}) from position {list(self._inp.current_position)}, "
                f"velocity {list(self._inp.current_velocity)}, acceleration "
                f"{list(self._inp.current_acceleration)} to target "
                f"{list(self._inp.target_position)}"
            )
        self._out.pass_to_input(self._inp)
        self._ref = SmoothedReference(
            np.array(self._out.new_position),
            np.array(self._out.new_velocity),
            np.array(self._out.new_acceleration),
            result == Result.Finished,
        )
        return self._ref
