"""An outside master over zenoh: a haptic device's driver, a ROS 2 node or any program holds the
handle instead of the scripted operator (`teleop run --master zenoh`, realtime only).

The loop opens a zenoh peer that listens on `MasterLinkConfig.endpoint` (loopback by default)
and talks on two keys under `MasterLinkConfig.prefix` (default ``teleop/master``):

- ``<prefix>/state``, driver -> loop: the handle's pose, `STATE_FORMAT` (little-endian):
  magic ``b"HMST"``, version (u16), flags (u16: bit 0 the grasp button closed), seq (u32),
  wall time of the sample (f64, s), position (3 f64, m, master frame), velocity (3 f64, m/s).
- ``<prefix>/force``, loop -> driver, every tick: `FORCE_FORMAT`: magic ``b"HMFC"``, version
  (u16), flags (u16: bit 0 the watchdog is fading the force, bit 1 no state has come yet), tick
  (u32), simulated time (f64, s), force to display (3 f64, N, master frame, already limited to
  the device's force limit), and the handle position the loop holds (3 f64, m): before the
  first state it is where the loop put the handle, so a driver can start from there.

A state that is malformed, of another version or not finite is refused (counted). When no
state has come for `watchdog_s`, the displayed force fades linearly to zero over `fade_s`
(and back in at the same rate once states come again), and the handle holds its last pose.
Documented in docs/protocol.md ("The outside master").
"""

from __future__ import annotations

import struct
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from estimator.observation import FloatArray
from robots.config import field
from teleop.master_device import MasterDevice, MasterDeviceConfig

#: Wire version of both messages.
MASTER_VERSION = 1
STATE_MAGIC = b"HMST"
FORCE_MAGIC = b"HMFC"
#: driver -> loop: magic, version, flags, seq, wall time, position (3), velocity (3).
STATE_FORMAT = struct.Struct("<4sHHId3d3d")
#: loop -> driver: magic, version, flags, tick, sim time, force (3), handle position (3).
FORCE_FORMAT = struct.Struct("<4sHHId3d3d")
FLAG_GRASP = 1  # state: the grasp button is closed
FLAG_FADING = 1  # force: the watchdog is fading the force out
FLAG_NO_STATE = 2  # force: no state has come yet


@dataclass(frozen=True)
class MasterLinkConfig:
    """Where the master handle comes from (`teleop run --master`)."""

    # "scripted": the scenario's operator holds the virtual device; "zenoh": an outside
    # program sends the handle's pose over zenoh (realtime clock only)
    kind: str = field("scripted", choices=("scripted", "zenoh"))
    endpoint: str = "tcp/127.0.0.1:7450"  # where the loop listens for the driver
    prefix: str = "teleop/master"  # key prefix: <prefix>/state in, <prefix>/force out
    watchdog_s: float = field(0.05, gt=0.0)  # [s] silence after which the force fades out
    fade_s: float = field(0.1, gt=0.0)  # [s] from full force to none (and back)


def encode_state(
    seq: int, position_m: FloatArray, velocity_m_s: FloatArray, grasp: bool, wall_s: float
) -> bytes:
    """A state message (the driver's side)."""
    return STATE_FORMAT.pack(
        STATE_MAGIC,
        MASTER_VERSION,
        FLAG_GRASP if grasp else 0,
        seq & 0xFFFFFFFF,
        wall_s,
        *(float(v) for v in position_m),
        *(float(v) for v in velocity_m_s),
    )


@dataclass(frozen=True)
class MasterState:
    """A decoded state message."""

    seq: int
    wall_s: float
    position_m: FloatArray
    velocity_m_s: FloatArray
    grasp: bool


def decode_state(payload: bytes) -> MasterState:
    """Decode a state message.

    Raises:
        ValueError: Wrong size, magic or version, or a non-finite number, naming which.
    """
    if len(payload) != STATE_FORMAT.size:
        raise ValueError(f"state: {len(payload)} bytes, expected {STATE_FORMAT.size}")
    magic, version, flags, seq, wall, *vals = STATE_FORMAT.unpack(payload)
    if magic != STATE_MAGIC:
        raise ValueError(f"state: magic {magic!r}, expected {STATE_MAGIC!r}")
    if version != MASTER_VERSION:
        raise ValueError(f"state: version {version}, this loop reads {MASTER_VERSION}")
    arr = np.asarray(vals, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ValueError("state: position or velocity not finite")
    return MasterState(seq, wall, arr[:3], arr[3:], bool(flags & FLAG_GRASP))


def encode_force(
    tick: int, sim_s: float, force_N: FloatArray, position_m: FloatArray, flags: int
) -> bytes:
    """A force message (the loop's side)."""
    return FORCE_FORMAT.pack(
        FORCE_MAGIC,
        MASTER_VERSION,
        flags,
        tick & 0xFFFFFFFF,
        sim_s,
        *(float(v) for v in force_N),
        *(float(v) for v in position_m),
    )


def decode_force(payload: bytes) -> tuple[int, int, float, FloatArray, FloatArray]:
    """(flags, tick, sim time, force (3,), handle position (3,)) of a force message.

    Raises:
        ValueError: Wrong size, magic or version.
    """
    if len(payload) != FORCE_FORMAT.size:
        raise ValueError(f"force: {len(payload)} bytes, expected {FORCE_FORMAT.size}")
    magic, version, flags, tick, sim_s, *vals = FORCE_FORMAT.unpack(payload)
    if magic != FORCE_MAGIC or version != MASTER_VERSION:
        raise ValueError(f"force: magic {magic!r} version {version}")
    arr = np.asarray(vals, dtype=float)
    return flags, tick, sim_s, arr[:3], arr[3:]


class ZenohMasterLink:
    """The loop's zenoh side: the latest state (received on zenoh's thread) and a publisher.

    Args:
        config: Endpoint and key prefix.
        session: An open zenoh session to use (tests); default: a peer listening on
            `config.endpoint`.
    """

    def __init__(self, config: MasterLinkConfig, session: Any = None) -> None:
        import zenoh

        from estimator.transport.session import PRIORITY, session_config

        self.config = config
        self._own = session is None
        self.session = session or zenoh.open(session_config(listen=[config.endpoint]))
        self._lock = threading.Lock()
        self._latest: MasterState | None = None
        self._received_at = 0.0  # perf_counter of the latest state
        self.received = 0
        self.refused = 0
        self.last_error = ""
        self._sub = self.session.declare_subscriber(f"{config.prefix}/state", self._on_state)
        self._pub = self.session.declare_publisher(
            f"{config.prefix}/force", express=True, priority=PRIORITY
        )

    def _on_state(self, sample: Any) -> None:
        try:
            state = decode_state(sample.payload.to_bytes())
        except ValueError as e:
            with self._lock:
                self.refused += 1
                self.last_error = str(e)
            return
        with self._lock:
            self._latest = state
            self._received_at = time.perf_counter()
            self.received += 1

    def latest(self) -> tuple[MasterState | None, float]:
        """(the latest state or None, its age [s] of wall time)."""
        with self._lock:
            state, at = self._latest, self._received_at
        return state, (time.perf_counter() - at) if state is not None else float("inf")

    def send_force(self, payload: bytes) -> None:
        self._pub.put(payload)

    def close(self) -> None:
        self._sub.undeclare()
        self._pub.undeclare()
        if self._own:
            self.session.close()


#: report.json's master_link keys of an outside master (null for the scripted one).
OUTSIDE_MASTER_KEYS = (
    "endpoint",
    "prefix",
    "states_received",
    "states_refused",
    "last_error",
    "watchdog_silent_s",
    "connected",
)


class OutsideMaster(MasterDevice):
    """A master device whose handle an outside program moves: `MasterDevice`'s interface and
    force limits, but the pose is the latest state received and the motors' force is sent
    back instead of integrated.

    Args:
        config: The device's limits (force limit, workspace: a pose outside it is clamped).
        link: The zenoh link (or any object with `latest`, `send_force`, `close`).
        watchdog_s: Silence after which the force fades out [s].
        fade_s: From full force to none [s].
    """

    def __init__(
        self,
        config: MasterDeviceConfig,
        link: ZenohMasterLink,
        watchdog_s: float = 0.05,
        fade_s: float = 0.1,
    ) -> None:
        self.link = link
        self.watchdog_s = watchdog_s
        self.fade_s = fade_s
        super().__init__(config)

    def reset(self, position_m: FloatArray | None = None) -> None:
        super().reset(position_m)
        self.gain = 1.0  # the watchdog's fade, 1: full force
        self.fading_ticks = 0
        self.tick = 0
        self.sim_s = 0.0
        self._dt = 0.0
        self.connected = False

    def set_grasp(self, closed: bool) -> None:
        """Ignored: the grasp button is the outside device's."""

    def step(self, f_hand_N: FloatArray, f_display_N: FloatArray, dt: float) -> FloatArray:
        """Take the latest pose, send the force to display (faded by the watchdog); the
        hand's force is the outside device's business (not known here)."""
        state, age = self.link.latest()
        silent = state is None or age > self.watchdog_s
        if state is not None:
            self.connected = True
            x = np.clip(state.position_m, self._lo, self._hi)
            self._v_port = (x - self._x) / dt  # over this tick: sums to the displacement
            self._x, self._v = x, state.velocity_m_s.copy()
            self.grasp_closed = state.grasp
        step = dt / self.fade_s
        self.gain = max(0.0, self.gain - step) if silent else min(1.0, self.gain + step)
        if silent:
            self.fading_ticks += 1
        f = self.limit_motor_force(f_display_N) * self.gain
        flags = (FLAG_FADING if silent else 0) | (0 if self.connected else FLAG_NO_STATE)
        self.link.send_force(encode_force(self.tick, self.sim_s, f, self._x, flags))
        self.tick += 1
        self.sim_s += dt
        self._dt = dt
        self._f_applied = f
        return f.copy()

    def describe(self) -> dict[str, Any]:
        """For report.json: what came over the link."""
        return {
            "kind": "zenoh",
            "endpoint": self.link.config.endpoint,
            "prefix": self.link.config.prefix,
            "states_received": self.link.received,
            "states_refused": self.link.refused,
            "last_error": self.link.last_error,
            "watchdog_silent_s": self.fading_ticks * self._dt,
            "connected": self.connected,
        }
