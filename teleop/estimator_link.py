"""The loop's side of the estimator boundary: a zenoh client (the product) or an in-process
estimator (tests only), both supervised so that a dead or hung service is restarted while the
haptic loop keeps running."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

from estimator.base import Estimator
from estimator.client import ClientStats, EstimatorClient, ServiceUnavailableError
from estimator.observation import Observation, WrenchEstimate


class EstimatorLink(Protocol):
    """What the loop needs of an estimator connection (EstimatorClient satisfies it)."""

    stats: ClientStats

    @property
    def alive(self) -> bool: ...

    @property
    def pid(self) -> int | None: ...

    def publish(self, obs: Observation) -> None: ...

    def wait_for(self, seq: int, timeout_s: float = 1.0) -> WrenchEstimate | None: ...

    def poll(self) -> list[WrenchEstimate]: ...

    def reset(self) -> None: ...

    def restart(self) -> None: ...

    def close(self) -> None: ...


class InProcessLink:
    """Runs an estimator in this process, synchronously (for unit tests, never the product)."""

    def __init__(self, estimator: Estimator) -> None:
        self.estimator = estimator
        self.stats = ClientStats()
        self._ready: dict[int, WrenchEstimate] = {}

    alive = True
    pid = None

    def publish(self, obs: Observation) -> None:
        t0 = time.time()
        w = self.estimator.update(obs)
        t1 = time.time()
        self.stats.published += 1
        self.stats.compute_times_s.append(t1 - t0)
        self._ready[obs.seq] = WrenchEstimate(obs.seq, w, t0, t1)

    def wait_for(self, seq: int, timeout_s: float = 1.0) -> WrenchEstimate | None:
        est = self._ready.pop(seq, None)
        if est is not None:
            self.stats.received += 1
            self.stats.latencies_s.append(est.computed_wall_s - est.received_wall_s)
        return est

    def poll(self) -> list[WrenchEstimate]:
        out = list(self._ready.values())
        self._ready.clear()
        self.stats.received += len(out)
        return out

    def reset(self) -> None:
        self.estimator.reset()
        self._ready.clear()

    def restart(self) -> None:
        self.reset()
        self.stats.restarts += 1

    def close(self) -> None:
        pass


@dataclass
class SupervisorStats:
    """Faults the loop saw."""

    outages: int = 0  # times the estimator was found dead or hung
    restarts: int = 0  # successful restarts
    failed_restarts: int = 0
    timeouts: int = 0  # lockstep waits that ran out
    outage_times_s: list[float] = field(default_factory=list)  # simulated time of each outage
    resume_times_s: list[float] = field(default_factory=list)  # simulated time feedback resumed
    last_error: str = ""


class Supervisor:
    """Publishes observations and collects estimates; restarts the service on faults.

    Lockstep: after publishing observation k, `collect_lockstep` waits for estimate k (up to
    `timeout_s` wall seconds). Silence from a dead service, or a timeout from a hung one, is an
    outage: the loop goes on without estimates (the feedback fades), a restart runs in a
    background thread, and at `restart_after_s` of simulated time after the outage the loop
    joins it (so the simulated timeline is the same whatever the restart costs in wall time),
    resets the estimator and resumes.

    Realtime: `collect_realtime` polls every tick; an outage is a dead service or no answer
    for `timeout_s` while observations are outstanding.
    """

    def __init__(self, link: EstimatorLink, timeout_s: float, restart_after_s: float = 0.2,
                 restart: bool = True) -> None:
        self.link = link
        self.timeout_s = timeout_s
        self.restart_after_s = restart_after_s
        self.restart_enabled = restart
        self.stats = SupervisorStats()
        self._down_since: float | None = None
        self._thread: threading.Thread | None = None
        self._restart_error: BaseException | None = None
        self._outstanding: dict[int, float] = {}  # seq -> wall time published (realtime)

    @property
    def up(self) -> bool:
        return self._down_since is None

    def publish(self, obs: Observation, t_s: float) -> bool:
        """Send an observation unless the service is down; True if it was sent."""
        self._maybe_resume(t_s)
        if not self.up:
            return False
        try:
            self.link.publish(obs)
        except ServiceUnavailableError as e:
            self._outage(t_s, str(e))
            return False
        self._outstanding[obs.seq] = time.perf_counter()
        return True

    def collect_lockstep(self, seq: int, t_s: float) -> WrenchEstimate | None:
        if not self.up:
            return None
        est = self.link.wait_for(seq, self.timeout_s)
        self._outstanding.pop(seq, None)
        if est is None:
            if self.link.alive:
                self.stats.timeouts += 1
                self._outage(t_s, f"no estimate for observation {seq} within {self.timeout_s} s")
            else:
                self._outage(t_s, "estimator service is gone")
        return est

    def collect_realtime(self, t_s: float) -> list[WrenchEstimate]:
        self._maybe_resume(t_s)
        if not self.up:
            return []
        out = self.link.poll()
        for e in out:
            self._outstanding.pop(e.seq, None)
        now = time.perf_counter()
        stale = [s for s, t0 in self._outstanding.items() if now - t0 > self.timeout_s]
        if not self.link.alive:
            self._outage(t_s, "estimator service is gone")
        elif stale:
            self.stats.timeouts += 1
            self._outage(t_s, f"no estimate within {self.timeout_s} s")
        return out

    def _outage(self, t_s: float, why: str) -> None:
        if not self.up:
            return
        self.stats.outages += 1
        self.stats.outage_times_s.append(t_s)
        self.stats.last_error = why
        self._down_since = t_s
        self._outstanding.clear()
        if self.restart_enabled:
            self._restart_error = None
            self._thread = threading.Thread(target=self._restart, daemon=True)
            self._thread.start()

    def _restart(self) -> None:
        try:
            self.link.restart()  # kills, respawns (or reconnects) and resets the estimator
        except BaseException as e:  # reported on the loop's thread
            self._restart_error = e

    def _maybe_resume(self, t_s: float) -> None:
        if self._down_since is None or self._thread is None:
            return
        if t_s - self._down_since < self.restart_after_s:
            return
        self._thread.join()
        self._thread = None
        if self._restart_error is not None:
            self.stats.failed_restarts += 1
            self.stats.last_error = f"restart failed: {self._restart_error}"
            if self.stats.failed_restarts < 3:  # try again after another interval
                self._down_since = t_s
                self._restart_error = None
                self._thread = threading.Thread(target=self._restart, daemon=True)
                self._thread.start()
            return
        self.stats.restarts += 1
        self.stats.resume_times_s.append(t_s)
        self._down_since = None

    def close(self) -> None:
        if self._thread is not None:
            self._thread.join(timeout=30.0)
        self.link.close()

    def describe(self) -> dict[str, Any]:
        s = self.stats
        return {"outages": s.outages, "restarts": s.restarts,
                "failed_restarts": s.failed_restarts, "timeouts": s.timeouts,
                "outage_times_s": s.outage_times_s, "resume_times_s": s.resume_times_s,
                "last_error": s.last_error}
