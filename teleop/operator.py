"""A scripted operator: a hand that follows an intended trajectory through its own impedance.

The hand is a spring and damper (its mass moves with the device and is lumped into
`MasterDeviceConfig.mass_kg`) between the intended position `x_d` and the master handle:

    F_h = K_h (x_d - x_m) + B_h (v_d - v_m)        (force the hand applies to the master)

so a displayed force that pushes the handle back stretches the hand spring and the master ends
elsewhere: feedback changes what the operator does physically. `Press` to a force also changes
the intent itself: it advances until the felt force reaches the target.

The intent is scripted as a `Task`, a list of primitives in master coordinates (scaling to the
slave happens in `teleop.motion_scaling`). Each primitive starts where the previous intent
ended; the first starts where the handle is at the first `step`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from estimator.observation import FloatArray
from robots.config import ConfigError, field, from_dict, to_dict

Vec3 = tuple[float, float, float]
DOWN: Vec3 = (0.0, 0.0, -1.0)
UP: Vec3 = (0.0, 0.0, 1.0)


@dataclass(frozen=True)
class OperatorConfig:
    """The hand's impedance and strength."""

    hand_stiffness_N_per_m: float = field(300.0, min=0.0)  # [N/m] K_h, spring to the intent
    hand_damping_N_s_per_m: float = field(5.0, min=0.0)  # [N s/m] B_h, damper to the intent
    max_hand_force_N: float = field(15.0, gt=0.0)  # [N] strongest push the hand makes (norm)


def _unit(direction: Vec3, name: str) -> FloatArray:
    d = np.asarray(direction, dtype=float)
    n = float(np.linalg.norm(d))
    if n < 1e-9:
        raise ValueError(f"{name} must be a non-zero vector")
    return d / n


def _min_jerk(u: float) -> float:
    """Minimum-jerk profile s(u), u in [0, 1]: zero velocity and acceleration at both ends."""
    u = min(max(u, 0.0), 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


# --- primitives -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Approach:
    """Move the intent to `target_m` along a minimum-jerk path."""

    type: ClassVar[str] = "approach"
    target_m: Vec3 = field()  # [m] intended handle position at the end, master frame
    duration_s: float = field(1.0, gt=0.0)  # [s]

    def begin(self, x0: FloatArray) -> _Motion:
        return _Line(x0, np.asarray(self.target_m, dtype=float), self.duration_s)


@dataclass(frozen=True)
class Press:
    """Press along `direction`, either to a depth (minimum-jerk) or until a felt force.

    To a force: the intent advances at `speed_m_per_s` while the felt force against the press
    direction is below `force_N` (and the depth below `max_depth_m`), and stays otherwise.
    """

    type: ClassVar[str] = "press"
    depth_m: float | None = field(None, gt=0.0)  # [m] press depth (give this or force_N)
    force_N: float | None = field(None, gt=0.0)  # [N] felt force to reach (or depth_m)
    duration_s: float = field(2.0, gt=0.0)  # [s] the primitive's length
    direction: Vec3 = field(DOWN)  # unit-less press direction, master frame
    speed_m_per_s: float = field(0.01, gt=0.0)  # [m/s] intent speed when pressing to a force
    max_depth_m: float = field(0.04, gt=0.0)  # [m] deepest intent when pressing to a force

    def validate(self) -> None:
        if (self.depth_m is None) == (self.force_N is None):
            raise ValueError("press needs exactly one of depth_m or force_N")
        _unit(self.direction, "direction")

    def begin(self, x0: FloatArray) -> _Motion:
        d = _unit(self.direction, "direction")
        if self.depth_m is not None:
            return _Line(x0, x0 + self.depth_m * d, self.duration_s)
        assert self.force_N is not None
        return _PressToForce(x0, d, self.force_N, self.speed_m_per_s, self.max_depth_m)


@dataclass(frozen=True)
class Hold:
    """Keep the intent where it is."""

    type: ClassVar[str] = "hold"
    duration_s: float = field(1.0, gt=0.0)  # [s]

    def begin(self, x0: FloatArray) -> _Motion:
        return _Line(x0, x0, self.duration_s)


@dataclass(frozen=True)
class Grasp:
    """Close the grasp button, then hold still while the jaws close."""

    type: ClassVar[str] = "grasp"
    grasp: ClassVar[bool | None] = True
    duration_s: float = field(0.3, min=0.0)  # [s] time the hand waits after pressing

    def begin(self, x0: FloatArray) -> _Motion:
        return _Line(x0, x0, self.duration_s)


@dataclass(frozen=True)
class Pull:
    """Move the intent `distance_m` along `direction` (minimum-jerk), e.g. pulling tissue."""

    type: ClassVar[str] = "pull"
    distance_m: float = field(gt=0.0)  # [m]
    duration_s: float = field(2.0, gt=0.0)  # [s]
    direction: Vec3 = field(UP)  # unit-less pull direction, master frame

    def validate(self) -> None:
        _unit(self.direction, "direction")

    def begin(self, x0: FloatArray) -> _Motion:
        return _Line(x0, x0 + self.distance_m * _unit(self.direction, "direction"), self.duration_s)


@dataclass(frozen=True)
class Release:
    """Open the grasp button, then hold still while the jaws open."""

    type: ClassVar[str] = "release"
    grasp: ClassVar[bool | None] = False
    duration_s: float = field(0.3, min=0.0)  # [s]

    def begin(self, x0: FloatArray) -> _Motion:
        return _Line(x0, x0, self.duration_s)


@dataclass(frozen=True)
class Palpate:
    """Oscillate about the current intent along `direction` with a sum of sines.

    Each of the N frequencies gets amplitude `amplitude_m / N` (the sum never exceeds
    `amplitude_m`); a raised-cosine envelope of `ramp_s` at both ends keeps the intended velocity
    continuous. The length is `duration_s`, or `cycles` periods of the lowest frequency.
    """

    type: ClassVar[str] = "palpate"
    amplitude_m: float = field(gt=0.0)  # [m] peak displacement of the sum of sines
    frequencies_hz: tuple[float, ...] = field((1.0,), gt=0.0)  # [Hz]
    cycles: float | None = field(None, gt=0.0)  # periods of the lowest frequency (or duration_s)
    duration_s: float | None = field(None, gt=0.0)  # [s] (or cycles)
    direction: Vec3 = field(DOWN)  # unit-less palpation direction (positive: into tissue)
    ramp_s: float = field(0.2, min=0.0)  # [s] fade-in and fade-out of the oscillation

    def validate(self) -> None:
        if not self.frequencies_hz:
            raise ValueError("palpate needs at least one frequency")
        if (self.cycles is None) == (self.duration_s is None):
            raise ValueError("palpate needs exactly one of cycles or duration_s")
        _unit(self.direction, "direction")

    @property
    def length_s(self) -> float:
        """Length of the primitive [s]."""
        if self.duration_s is not None:
            return self.duration_s
        assert self.cycles is not None
        return self.cycles / min(self.frequencies_hz)

    def begin(self, x0: FloatArray) -> _Motion:
        return _Palpation(x0, _unit(self.direction, "direction"), self)


Primitive = Approach | Press | Hold | Grasp | Pull | Release | Palpate

#: Primitive type name -> class: how task tables name their primitives.
PRIMITIVES: dict[str, type[Any]] = {
    cls.type: cls for cls in (Approach, Press, Hold, Grasp, Pull, Release, Palpate)
}


def primitive_length_s(p: Primitive) -> float:
    """Scheduled length of a primitive [s]."""
    if isinstance(p, Palpate):
        return p.length_s
    return p.duration_s


# --- motions: the intent of one running primitive ---------------------------------------------


class _Motion:
    def position(self, tau_s: float, felt_N: FloatArray, dt: float) -> FloatArray:
        """Intended position at `tau_s` after the primitive began, (3,)."""
        raise NotImplementedError


class _Line(_Motion):
    def __init__(self, x0: FloatArray, x1: FloatArray, duration_s: float) -> None:
        self.x0, self.x1, self.T = x0.copy(), x1.copy(), duration_s

    def position(self, tau_s: float, felt_N: FloatArray, dt: float) -> FloatArray:
        if self.T <= 0.0:
            return self.x1.copy()
        return self.x0 + _min_jerk(tau_s / self.T) * (self.x1 - self.x0)


class _PressToForce(_Motion):
    def __init__(
        self, x0: FloatArray, d: FloatArray, force_N: float, speed: float, max_depth_m: float
    ) -> None:
        self.x0, self.d, self.force_N = x0.copy(), d, force_N
        self.speed, self.max_depth_m = speed, max_depth_m
        self.depth_m = 0.0

    def position(self, tau_s: float, felt_N: FloatArray, dt: float) -> FloatArray:
        felt_against = -float(np.dot(felt_N, self.d))  # the device pushes back against d
        if felt_against < self.force_N:
            self.depth_m = min(self.depth_m + self.speed * dt, self.max_depth_m)
        return self.x0 + self.depth_m * self.d


class _Palpation(_Motion):
    def __init__(self, x0: FloatArray, d: FloatArray, p: Palpate) -> None:
        self.x0, self.d = x0.copy(), d
        self.freqs = np.asarray(p.frequencies_hz, dtype=float)
        self.amp = p.amplitude_m / len(self.freqs)
        self.T = p.length_s
        self.ramp = min(p.ramp_s, 0.5 * self.T)

    def position(self, tau_s: float, felt_N: FloatArray, dt: float) -> FloatArray:
        tau = min(max(tau_s, 0.0), self.T)
        env = 1.0
        if self.ramp > 0.0:
            edge = min(tau, self.T - tau) / self.ramp
            if edge < 1.0:
                env = 0.5 * (1.0 - math.cos(math.pi * edge))
        s = float(np.sum(np.sin(2.0 * np.pi * self.freqs * tau)))
        return self.x0 + env * self.amp * s * self.d


# --- task -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Task:
    """An ordered list of primitives."""

    primitives: tuple[Primitive, ...]

    @classmethod
    def from_list(
        cls, items: list[dict[str, Any]], source: str = "<task>", prefix: str = "task"
    ) -> Task:
        """Parse tables like ``{type = "press", depth_m = 0.01, duration_s = 2}``.

        Raises:
            ConfigError: Naming `source`, the key (``task.2.depth_m``) and the reason, for an
                unknown or missing type, an unknown key, a missing or out-of-range value.
        """
        if not isinstance(items, list | tuple):
            raise ConfigError(source, prefix, "must be a list of primitive tables")
        prims: list[Primitive] = []
        for i, item in enumerate(items):
            key = f"{prefix}.{i}"
            if not isinstance(item, dict):
                raise ConfigError(source, key, f"must be a table, got {type(item).__name__}")
            kind = item.get("type")
            if kind not in PRIMITIVES:
                raise ConfigError(
                    source,
                    f"{key}.type",
                    f"unknown primitive type {kind!r} (known: {', '.join(sorted(PRIMITIVES))})",
                )
            pcls = PRIMITIVES[kind]
            for f in dataclasses.fields(pcls):
                required = (
                    f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
                )
                if required and f.name not in item:
                    raise ConfigError(source, f"{key}.{f.name}", f"{kind} needs this key")
            params = {k: v for k, v in item.items() if k != "type"}
            prims.append(from_dict(pcls, params, source, prefix=key))
        return cls(tuple(prims))

    def to_list(self) -> list[dict[str, Any]]:
        """The tables `from_list` reads back."""
        return [{"type": p.type, **to_dict(p)} for p in self.primitives]

    @property
    def duration_s(self) -> float:
        """Scheduled length of the whole task [s]."""
        return float(sum(primitive_length_s(p) for p in self.primitives))


class ScriptedOperator:
    """A hand executing a `Task` on the master device.

    Args:
        task: What to do.
        config: The hand's impedance.
    """

    def __init__(self, task: Task, config: OperatorConfig | None = None) -> None:
        self.task = task
        self.config = config or OperatorConfig()
        self.reset()

    def reset(self) -> None:
        """Start the task again at the next `step`."""
        self._index = -1  # -1: not started; len(primitives): done
        self._motion: _Motion | None = None
        self._segment_start_s = 0.0
        self._x_d: FloatArray | None = None
        self._v_d = np.zeros(3)
        self.grasp_closed = False

    @property
    def phase(self) -> str:
        """Name of the running primitive ("idle" before the start, "done" after the end)."""
        if self._index < 0:
            return "idle"
        if self._index >= len(self.task.primitives):
            return "done"
        return self.task.primitives[self._index].type

    @property
    def phase_index(self) -> int:
        """Index of the running primitive in the task (-1 before the start)."""
        return self._index

    @property
    def intent_position_m(self) -> FloatArray:
        """Intended handle position [m], master frame, (3,) (zeros before the start)."""
        return np.zeros(3) if self._x_d is None else self._x_d.copy()

    @property
    def intent_velocity_m_per_s(self) -> FloatArray:
        """Intended handle velocity [m/s], (3,)."""
        return self._v_d.copy()

    def _enter(self, index: int, start_s: float, x0: FloatArray) -> None:
        self._index = index
        self._segment_start_s = start_s
        if index < len(self.task.primitives):
            p = self.task.primitives[index]
            grasp = getattr(p, "grasp", None)
            if grasp is not None:
                self.grasp_closed = grasp
            self._motion = p.begin(x0)
        else:
            self._motion = _Line(x0, x0, 0.0)

    def step(
        self,
        master_pos: FloatArray,
        master_vel: FloatArray,
        felt_force: FloatArray,
        t: float,
        dt: float,
    ) -> FloatArray:
        """One tick of the hand.

        Args:
            master_pos: Handle position x_m [m], master frame, (3,).
            master_vel: Handle velocity v_m [m/s], (3,).
            felt_force: Force the device applies to the hand [N], master frame, (3,) (the
                displayed force; pushing back against a press is felt as resistance).
            t: Simulated time [s] (non-decreasing).
            dt: Time step [s].

        Returns:
            F_h, the force the hand applies to the handle [N], master frame, (3,).
        """
        x_m = np.asarray(master_pos, dtype=float)
        felt = np.asarray(felt_force, dtype=float)
        if self._x_d is None:
            self._x_d = x_m.copy()
            self._enter(0, t, x_m)
        prims = self.task.primitives
        while self._index < len(prims):
            end_s = self._segment_start_s + primitive_length_s(prims[self._index])
            if t < end_s:
                break
            assert self._motion is not None
            x_end = self._motion.position(end_s - self._segment_start_s, felt, 0.0)
            self._enter(self._index + 1, end_s, x_end)
        assert self._motion is not None
        x_d = self._motion.position(t - self._segment_start_s, felt, dt)
        self._v_d = (x_d - self._x_d) / dt if dt > 0.0 else np.zeros(3)
        self._x_d = x_d
        c = self.config
        f = c.hand_stiffness_N_per_m * (x_d - x_m) + c.hand_damping_N_s_per_m * (
            self._v_d - np.asarray(master_vel, dtype=float)
        )
        norm = float(np.linalg.norm(f))
        if norm > c.max_hand_force_N:
            f *= c.max_hand_force_N / norm
        return f
