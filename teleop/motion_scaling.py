"""Master -> slave motion mapping with scale, rotation, offset and clutch; slave -> master forces.

    x_slave_target = k_p · R_slave_master · x_master + offset        (slave frame [m])
    F_master       = k_f · R_master_slave · F_slave                   (master frame [N])

While the clutch is pressed the slave target is frozen and the master moves freely (indexing);
when it is let go the offset is recomputed so the target continues from where it froze, without
a jump.

`SlaveLimits` then bounds the target on the slave side (a virtual fixture: a floor below the
tissue surface and an optional box), whatever the master asks, before ruckig smooths it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from estimator.observation import FloatArray
from robots.config import field

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]
IDENTITY: Mat3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


@dataclass(frozen=True)
class MotionScalingConfig:
    """How master motion maps to the slave and slave forces back to the master."""

    position_scale: float = field(0.5, gt=0.0)  # [m/m] k_p: slave motion per master motion
    force_scale: float = field(0.5, gt=0.0)  # [N/N] k_f: displayed force per tissue force
    rotation_slave_master: Mat3 = field(IDENTITY)  # [1] R_slave_master, rows; orthonormal, det +1
    offset_m: Vec3 = field((0.0, 0.0, 0.0))  # [m] slave target with the master at its origin

    def validate(self) -> None:
        """Refuse a rotation that is not proper orthonormal."""
        r = np.asarray(self.rotation_slave_master, dtype=float)
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0.0:
            raise ValueError("rotation_slave_master must be a rotation matrix (R R^T = I, det +1)")


class MotionScaling:
    """Maps master positions to slave targets and slave forces to the master.

    Args:
        config: Scales, rotation and initial offset.
    """

    def __init__(self, config: MotionScalingConfig | None = None) -> None:
        self.config = config or MotionScalingConfig()
        self.config.validate()
        self.k_p = self.config.position_scale
        self.k_f = self.config.force_scale
        self.R_slave_master = np.asarray(self.config.rotation_slave_master, dtype=float)  # (3, 3)
        self._offset = np.asarray(self.config.offset_m, dtype=float)
        self._frozen: FloatArray | None = None

    @property
    def R_master_slave(self) -> FloatArray:
        """Rotation from slave to master frame, (3, 3)."""
        return self.R_slave_master.T.copy()

    @property
    def offset_m(self) -> FloatArray:
        """Current offset [m], slave frame, (3,)."""
        return self._offset.copy()

    @property
    def clutched(self) -> bool:
        """Whether the clutch is pressed (slave target frozen)."""
        return self._frozen is not None

    def align(self, x_master_m: FloatArray, x_slave_m: FloatArray) -> None:
        """Choose the offset so that `x_master_m` maps onto `x_slave_m` (no jump at start)."""
        self._offset = np.asarray(x_slave_m, dtype=float) - self._scaled(x_master_m)
        self._frozen = None

    def _scaled(self, x_master_m: FloatArray) -> FloatArray:
        return self.k_p * (self.R_slave_master @ np.asarray(x_master_m, dtype=float))

    def slave_target(self, x_master_m: FloatArray, clutch: bool = False) -> FloatArray:
        """Slave position target [m], slave frame, (3,).

        Args:
            x_master_m: Master handle position [m], master frame, (3,).
            clutch: Clutch pressed this tick: the target stays where it was when pressed; on
                letting go the offset is recomputed so the target does not jump.
        """
        if clutch:
            if self._frozen is None:
                self._frozen = self._scaled(x_master_m) + self._offset
            return self._frozen.copy()
        if self._frozen is not None:
            self._offset = self._frozen - self._scaled(x_master_m)
            self._frozen = None
        return self._scaled(x_master_m) + self._offset

    def slave_velocity(self, v_master_m_per_s: FloatArray) -> FloatArray:
        """Slave velocity the mapping commands for a master velocity [m/s], slave frame, (3,)."""
        return self.k_p * (self.R_slave_master @ np.asarray(v_master_m_per_s, dtype=float))

    def force_to_master(self, f_slave_N: FloatArray) -> FloatArray:
        """k_f · R_master_slave · F [N], master frame, (3,): the ideal displayed force."""
        return self.k_f * (self.R_slave_master.T @ np.asarray(f_slave_N, dtype=float))


@dataclass(frozen=True)
class SlaveLimitsConfig:
    """Slave-side bounds on the tool-tip target (scenario table `[slave_limits]`).

    The target is clamped into them before the smoothing, so the smoothed reference follows
    a target inside (the runner refuses limits that leave out the tool's start); the master
    is not moved (the operator feels the bound only through the force feedback), and
    `MotionScaling`'s clutch works on the unclamped target, so an excess the master had when
    clutching stays. The floor is a horizontal plane over the whole workspace (the tissue's
    yaw turns it about the vertical only).
    """

    enabled: bool = True  # false: the target goes on as the master asks
    # [m] deepest tool-tip target below the tissue surface at rest (tissue.pos_m z); unset:
    # the tissue's thickness, the top of its rigid base, so the tool never goes through it
    max_depth_m: float | None = field(None, gt=0.0)
    workspace_min_m: Vec3 | None = None  # [m] lower box corner, slave (world) frame; unset: none
    workspace_max_m: Vec3 | None = None  # [m] upper box corner, slave (world) frame; unset: none

    def validate(self) -> None:
        """Refuse an empty box."""
        if self.workspace_min_m is not None and self.workspace_max_m is not None:
            if np.any(np.asarray(self.workspace_min_m) >= np.asarray(self.workspace_max_m)):
                raise ValueError("workspace_min_m must be below workspace_max_m on every axis")

    def depth_limit_m(self, thickness_m: float) -> float | None:
        """The depth bound in effect [m] for a tissue this thick (None when disabled)."""
        if not self.enabled:
            return None
        return thickness_m if self.max_depth_m is None else self.max_depth_m


class LimitedTarget(NamedTuple):
    """A slave target after the slave-side limits."""

    position_m: FloatArray  # [m] slave frame, (3,)
    limited: bool  # the target asked for lay outside the limits and was moved onto them


class SlaveLimits:
    """Clamps slave targets per axis into [lower_m, upper_m] (slave frame).

    Args:
        lower_m: Lower bound per axis [m], (3,); -inf for none.
        upper_m: Upper bound per axis [m], (3,); +inf for none.
    """

    def __init__(self, lower_m: FloatArray, upper_m: FloatArray) -> None:
        self.lower_m = np.asarray(lower_m, dtype=float).reshape(3)
        self.upper_m = np.asarray(upper_m, dtype=float).reshape(3)
        if np.any(self.lower_m > self.upper_m):
            raise ValueError(f"empty limits: lower {self.lower_m} above upper {self.upper_m}")

    @classmethod
    def from_config(
        cls,
        config: SlaveLimitsConfig,
        surface_z_m: float,  # [m] tissue surface at rest, world z
        thickness_m: float,  # [m] tissue thickness above its rigid base
    ) -> SlaveLimits:
        """The floor `surface_z_m - depth` and the box of `config` (none when disabled)."""
        lower = np.full(3, -np.inf)
        upper = np.full(3, np.inf)
        depth = config.depth_limit_m(thickness_m)
        if depth is None:  # disabled
            return cls(lower, upper)
        lower[2] = surface_z_m - depth
        if config.workspace_min_m is not None:
            lower = np.maximum(lower, config.workspace_min_m)
        if config.workspace_max_m is not None:
            upper = np.asarray(config.workspace_max_m, dtype=float)
        return cls(lower, upper)

    def clamp(self, x_target_m: FloatArray) -> LimitedTarget:
        """`x_target_m` [m], slave frame, (3,), moved onto the nearest point within the limits."""
        x = np.asarray(x_target_m, dtype=float)
        if np.all(x >= self.lower_m) and np.all(x <= self.upper_m):
            return LimitedTarget(x, False)
        return LimitedTarget(np.clip(x, self.lower_m, self.upper_m), True)
