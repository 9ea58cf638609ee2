"""A virtual desktop haptic device: a translational 3-DoF point mass with a force-limited motor.

The device moves in the master frame. Two forces act on its handle: the hand's force `F_h`
(what the operator applies) and the displayed force `F_disp` (what the feedback path asks the
motors for). The motors never apply more than `force_limit_N` (the displayed force is clipped by
its norm, direction kept); a non-finite request is refused and applies zero. The workspace is a
box with hard, inelastic end stops (the position is clamped and the outward velocity zeroed), so
the walls only ever take energy out.

The moving mass is the device's apparent mass plus the hand's mass that moves with it: the
operator model (`teleop.operator`) is a spring and damper about its intent, its mass lumped here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimator.observation import FloatArray
from robots.config import field

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class MasterDeviceConfig:
    """Mechanics of the virtual master device (defaults: a desktop pen-type device)."""

    mass_kg: float = field(0.15, gt=0.0)  # [kg] device apparent mass plus the hand moving with it
    damping_N_s_per_m: float = field(0.5, min=0.0)  # [N s/m] viscous damping of the mechanism
    force_limit_N: float = field(3.3, gt=0.0)  # [N] peak motor force (norm), like a desktop device
    workspace_min_m: Vec3 = field((-0.08, -0.06, -0.035))  # [m] lower box corner, master frame
    workspace_max_m: Vec3 = field((0.08, 0.06, 0.035))  # [m] upper box corner, master frame
    initial_position_m: Vec3 = field((0.0, 0.0, 0.0))  # [m] handle position at reset

    def validate(self) -> None:
        """Refuse an empty workspace or a start outside it."""
        lo, hi, x0 = (
            np.asarray(v)
            for v in (self.workspace_min_m, self.workspace_max_m, self.initial_position_m)
        )
        if np.any(lo >= hi):
            raise ValueError("workspace_min_m must be below workspace_max_m on every axis")
        if np.any(x0 < lo) or np.any(x0 > hi):
            raise ValueError("initial_position_m must lie inside the workspace")


def clip_norm(vector: FloatArray, limit: float) -> FloatArray:
    """Scale `vector` down so its Euclidean norm is at most `limit` (direction kept)."""
    norm = float(np.linalg.norm(vector))
    if norm > limit:
        return vector * (limit / norm)
    return vector


class MasterDevice:
    """Point-mass master device integrated with semi-implicit Euler (damping implicit).

    Args:
        config: Device mechanics.
    """

    def __init__(self, config: MasterDeviceConfig | None = None) -> None:
        self.config = config or MasterDeviceConfig()
        self.config.validate()
        self._lo = np.asarray(self.config.workspace_min_m, dtype=float)
        self._hi = np.asarray(self.config.workspace_max_m, dtype=float)
        self.reset()

    def reset(self, position_m: FloatArray | None = None) -> None:
        """Put the handle at rest at `position_m` (default: the configured start), button open."""
        x0 = self.config.initial_position_m if position_m is None else position_m
        self._x = np.clip(np.asarray(x0, dtype=float), self._lo, self._hi)
        self._v = np.zeros(3)
        self._v_port = np.zeros(3)
        self._f_applied = np.zeros(3)
        self.grasp_closed = False
        self.force_limited_steps = 0  # ticks where the request exceeded the force limit
        self.rejected_force_steps = 0  # ticks where the request was non-finite (applied zero)

    @property
    def position_m(self) -> FloatArray:
        """Handle position in the master frame [m], (3,)."""
        return self._x.copy()

    @property
    def velocity_m_per_s(self) -> FloatArray:
        """Handle velocity at the end of the last step [m/s], (3,)."""
        return self._v.copy()

    @property
    def port_velocity_m_per_s(self) -> FloatArray:
        """Mean velocity over the last step [m/s], (3,).

        With it the port power sums exactly to the kinetic energy change of the mass
        (F·(v_n + v_{n+1})/2 · dt = ΔKE), so use it in energy bookkeeping (passivity).
        """
        return self._v_port.copy()

    @property
    def applied_force_N(self) -> FloatArray:
        """Motor force actually applied in the last step (after limiting) [N], (3,)."""
        return self._f_applied.copy()

    def set_grasp(self, closed: bool) -> None:
        """Set the grasp button (True: closed)."""
        self.grasp_closed = bool(closed)

    def step(self, f_hand_N: FloatArray, f_display_N: FloatArray, dt: float) -> FloatArray:
        """Advance the device by `dt` [s].

        Args:
            f_hand_N: Force the hand applies to the handle [N], master frame, (3,).
            f_display_N: Force requested from the motors [N], master frame, (3,); clipped by
                norm to `force_limit_N`, zero if not finite.
            dt: Time step [s].

        Returns:
            The motor force actually applied [N], (3,).
        """
        f_disp = self.limit_motor_force(f_display_N)
        f_hand = np.asarray(f_hand_N, dtype=float)
        m, b = self.config.mass_kg, self.config.damping_N_s_per_m
        v_old = self._v
        # Implicit in the damping, so any damping is stable at any dt.
        v_new = (v_old + dt / m * (f_hand + f_disp)) / (1.0 + b * dt / m)
        x_new = self._x + v_new * dt
        below, above = x_new < self._lo, x_new > self._hi
        if np.any(below | above):
            x_new = np.clip(x_new, self._lo, self._hi)
            v_new = np.where((below & (v_new < 0)) | (above & (v_new > 0)), 0.0, v_new)
        self._v_port = 0.5 * (v_old + v_new)
        self._x, self._v = x_new, v_new
        self._f_applied = f_disp
        return f_disp.copy()

    def limit_motor_force(self, f_display_N: FloatArray) -> FloatArray:
        """What the motors can apply of a request [N], (3,): clipped by norm to
        `force_limit_N` (counted in `force_limited_steps`), zero if not finite (counted in
        `rejected_force_steps`)."""
        f = np.asarray(f_display_N, dtype=float)
        if not np.all(np.isfinite(f)):
            self.rejected_force_steps += 1
            return np.zeros(3)
        if float(np.linalg.norm(f)) > self.config.force_limit_N:
            self.force_limited_steps += 1
            return clip_norm(f, self.config.force_limit_N)
        return f

    @property
    def at_workspace_limit(self) -> bool:
        """Whether the handle touches a workspace wall."""
        return bool(np.any(self._x <= self._lo) or np.any(self._x >= self._hi))
