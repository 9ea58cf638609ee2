"""Clocks that pace the haptic loop, time its sections, and a delay line for lockstep latency.

One clock object owns pacing. The loop calls `start()` once, does one tick of work (timing
parts of it with ``with clock.section("physics"):``) and calls `tick()` at the end of each tick:

- `LockstepClock` never sleeps: simulated time advances by dt per tick, as fast as the work runs.
- `RealtimeClock` sleeps until absolute deadlines ``t0 + k dt``, so oversleeping one tick shortens
  the next wait instead of shifting every later tick (no drift). A tick whose work ends after
  its deadline is a deadline miss; the loop then catches up without sleeping. If it falls more
  than `max_lag_s` behind, the schedule restarts from now (counted as a resync).

Both take injectable `time_fn` / `sleep_fn`, so tests run on fake time and never sleep.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import numpy as np

from robots.config import field
from teleop.metrics import TimingStats

T = TypeVar("T")


@dataclass(frozen=True)
class ClockConfig:
    """Which clock paces the loop."""

    kind: str = field("lockstep", choices=("lockstep", "realtime"))
    # [ms] lockstep: each estimate is applied this long after its frame's capture instant,
    # rounded up to ticks (None: one camera frame, the time an estimator that keeps pace with
    # the camera has; 0: at the capture tick itself, the loop waiting for it). realtime: added
    # to the measured delay (None: nothing added). See `lockstep_latency_s`.
    latency_ms: float | None = field(None, min=0.0)
    estimate_timeout_s: float = field(5.0, gt=0.0)  # [s] lockstep: longest wait for an estimate
    max_lag_s: float = field(0.1, gt=0.0)  # [s] realtime: lag beyond which the schedule restarts
    spin_s: float = field(0.0, min=0.0)  # [s] realtime: busy-wait this last part of each wait


def lockstep_latency_s(config: ClockConfig, frame_period_s: float) -> tuple[float, str]:
    """The lockstep latency model: (how long after its capture an estimate is applied [s],
    its kind: "stated" for the scenario's `latency_ms`, "camera_frame" for the default of
    one camera frame period)."""
    if config.latency_ms is None:
        return frame_period_s, "camera_frame"
    return config.latency_ms * 1e-3, "stated"


@dataclass(frozen=True)
class ClockStats:
    """What a clock measured over a run."""

    ticks: int
    sim_time_s: float  # [s] simulated time covered
    wall_time_s: float  # [s] wall time from start() to the last tick()
    realtime_factor: float  # sim_time_s / wall_time_s (nan if no wall time passed)
    tick: TimingStats  # work time per tick (start of tick to tick())
    slack: TimingStats  # deadline minus end of work (negative: late); realtime only
    deadline_misses: int
    resyncs: int
    sections: dict[str, TimingStats]
    slack_p1_ms: float = float("nan")  # 1st percentile of the slack (realtime) [ms]
    max_lag_ms: float = 0.0  # latest a tick's work ended past its deadline (realtime) [ms]

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict."""
        rtf = self.realtime_factor
        return {
            "ticks": self.ticks,
            "sim_time_s": self.sim_time_s,
            "wall_time_s": self.wall_time_s,
            "realtime_factor": None if rtf != rtf else rtf,
            "tick": self.tick.to_dict(),
            "slack": self.slack.to_dict(),
            "deadline_misses": self.deadline_misses,
            "resyncs": self.resyncs,
            "slack_p1_ms": None if self.slack_p1_ms != self.slack_p1_ms else self.slack_p1_ms,
            "max_lag_ms": self.max_lag_ms,
            "sections": {k: v.to_dict() for k, v in self.sections.items()},
        }


class Samples:
    """A growing series of floats in a preallocated array (doubled when full): appending
    allocates nothing, where a list boxes every sample (a 10-minute run at 1 kHz has 600 000
    ticks, each with several timed sections)."""

    def __init__(self, capacity: int = 1024) -> None:
        self._a = np.full(max(1, capacity), 0.0)  # written now: no page faults later
        self._n = 0

    def append(self, value: float) -> None:
        if self._n == len(self._a):
            grown = np.full(2 * len(self._a), 0.0)
            grown[: self._n] = self._a
            self._a = grown
        self._a[self._n] = value
        self._n += 1

    def __len__(self) -> int:
        return self._n

    def values(self) -> np.ndarray:
        """The samples so far (a view)."""
        return self._a[: self._n]


class Clock(ABC):
    """Paces ticks of `dt_s` and times the sections of each tick.

    Args:
        dt_s: Tick length [s].
        time_fn: Monotonic wall clock [s] (default `time.perf_counter`).
    """

    def __init__(
        self, dt_s: float = 0.001, time_fn: Callable[[], float] = time.perf_counter
    ) -> None:
        if dt_s <= 0.0:
            raise ValueError("dt_s must be positive")
        self.dt_s = dt_s
        self._time = time_fn
        self.tick_index = 0
        self._capacity = 1024
        self._sections: dict[str, Samples] = {}
        self._this_tick: dict[str, float] = {}  # section times of the tick in progress [s]
        self._tick_work = Samples()
        self._started_at = time_fn()
        self._tick_started_at = self._started_at
        self._last_tick_at = self._started_at

    @property
    def sim_time_s(self) -> float:
        """Simulated time of the current tick [s] (tick_index · dt)."""
        return self.tick_index * self.dt_s

    def start(self, expected_ticks: int = 0) -> None:
        """Begin tick 0 now, clearing all measurements (room made for `expected_ticks`)."""
        self.tick_index = 0
        self._capacity = max(1024, expected_ticks)
        self._sections = {}
        self._this_tick = {}
        self._tick_work = Samples(self._capacity)
        self._started_at = self._tick_started_at = self._last_tick_at = self._time()
        self._on_start()

    def _on_start(self) -> None:  # noqa: B027 (optional hook)
        pass

    @contextmanager
    def section(self, name: str) -> Iterator[None]:
        """Time the enclosed block under `name` (summed if entered twice in one tick).

        A section's statistics have one sample per tick that entered it.
        """
        t0 = self._time()
        try:
            yield
        finally:
            self._this_tick[name] = self._this_tick.get(name, 0.0) + (self._time() - t0)

    def tick(self) -> None:
        """End the current tick: record its work time, wait as the clock requires."""
        now = self._time()
        self._tick_work.append(now - self._tick_started_at)
        for name, spent in self._this_tick.items():
            samples = self._sections.get(name)
            if samples is None:
                samples = self._sections[name] = Samples(self._capacity)
            samples.append(spent)
        self._this_tick.clear()
        self._wait(now)
        self.tick_index += 1
        self._last_tick_at = self._tick_started_at = self._time()

    @abstractmethod
    def _wait(self, now: float) -> None:
        """Wait (or not) after the work of tick `tick_index` ended at wall time `now`."""

    def _slack(self) -> np.ndarray:
        return np.zeros(0)

    def _counters(self) -> tuple[int, int]:
        return 0, 0

    def stats(self) -> ClockStats:
        """Measurements since `start()`."""
        wall = self._last_tick_at - self._started_at
        sim = self.sim_time_s
        misses, resyncs = self._counters()
        slack = self._slack()
        return ClockStats(
            ticks=self.tick_index,
            sim_time_s=sim,
            wall_time_s=wall,
            realtime_factor=sim / wall if wall > 0.0 else float("nan"),
            tick=TimingStats.of(self._tick_work.values()),
            slack=TimingStats.of(self._slack()),
            deadline_misses=misses,
            resyncs=resyncs,
            sections={k: TimingStats.of(v.values()) for k, v in self._sections.items()},
            slack_p1_ms=float(np.percentile(slack, 1.0) * 1e3) if slack.size else float("nan"),
            max_lag_ms=float(max(0.0, -slack.min()) * 1e3) if slack.size else 0.0,
        )


class LockstepClock(Clock):
    """Simulated time only: every tick is dt later, however long the work took. Never sleeps."""

    def _wait(self, now: float) -> None:
        pass


class RealtimeClock(Clock):
    """Paces ticks to the wall clock with absolute deadlines.

    Args:
        dt_s: Tick length [s].
        time_fn: Monotonic wall clock [s].
        sleep_fn: Sleeps for a duration [s] (may oversleep).
        max_lag_s: Lag beyond which the schedule restarts from now instead of catching up [s].
        spin_s: The last part of each wait is busy-waited for precision [s] (0: sleep only).
    """

    def __init__(
        self,
        dt_s: float = 0.001,
        time_fn: Callable[[], float] = time.perf_counter,
        sleep_fn: Callable[[float], Any] = time.sleep,
        max_lag_s: float = 0.1,
        spin_s: float = 0.0,
    ) -> None:
        super().__init__(dt_s, time_fn)
        self._sleep = sleep_fn
        self.max_lag_s = max_lag_s
        self.spin_s = spin_s
        self._on_start()

    def _on_start(self) -> None:
        self._t0 = self._started_at  # deadline of tick k is _t0 + (k + 1 - _k0) dt
        self._k0 = 0
        self.deadline_misses = 0
        self.resyncs = 0
        self._slacks = Samples(self._capacity)

    def deadline(self, tick_index: int | None = None) -> float:
        """Wall time by which tick `tick_index` (default: the current one) should end [s]."""
        k = self.tick_index if tick_index is None else tick_index
        return self._t0 + (k + 1 - self._k0) * self.dt_s

    def _wait(self, now: float) -> None:
        deadline = self.deadline()
        slack = deadline - now
        self._slacks.append(slack)
        if slack < 0.0:
            self.deadline_misses += 1
            if -slack > self.max_lag_s:
                self.resyncs += 1
                self._t0, self._k0 = now, self.tick_index + 1
            return
        if slack > self.spin_s:
            self._sleep(slack - self.spin_s)
        if self.spin_s > 0.0:
            while self._time() < deadline:
                pass

    def _slack(self) -> np.ndarray:
        return self._slacks.values()

    def _counters(self) -> tuple[int, int]:
        return self.deadline_misses, self.resyncs


#: Clock kind name -> class (`ClockConfig.kind`).
CLOCKS: dict[str, type[Clock]] = {"lockstep": LockstepClock, "realtime": RealtimeClock}


def make_clock(config: ClockConfig, dt_s: float = 0.001, **kwargs: Any) -> Clock:
    """The clock `config.kind` names; `kwargs` (time_fn, sleep_fn) go to its constructor."""
    if config.kind == "realtime":
        return RealtimeClock(dt_s, max_lag_s=config.max_lag_s, spin_s=config.spin_s, **kwargs)
    return CLOCKS[config.kind](dt_s, **kwargs)


class DelayLine(Generic[T]):
    """Releases items `latency_s` of simulated time after they were pushed, in order.

    Args:
        latency_s: Delay [s] (0: released at the same tick).
    """

    _EPS_S = 1e-9  # float slack so an item due exactly now is released now

    def __init__(self, latency_s: float = 0.0) -> None:
        if latency_s < 0.0:
            raise ValueError("latency_s must be >= 0")
        self.latency_s = latency_s
        self._queue: list[tuple[float, T]] = []

    def __len__(self) -> int:
        return len(self._queue)

    def push(self, item: T, t_s: float) -> None:
        """Queue `item`, offered at simulated time `t_s` [s]."""
        self._queue.append((t_s + self.latency_s, item))

    def pop_due(self, t_s: float) -> list[T]:
        """Items due at or before `t_s` [s], oldest first."""
        n = 0
        while n < len(self._queue) and self._queue[n][0] <= t_s + self._EPS_S:
            n += 1
        due, self._queue = self._queue[:n], self._queue[n:]
        return [item for _, item in due]

    def clear(self) -> None:
        """Drop everything queued."""
        self._queue.clear()
