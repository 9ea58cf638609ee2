"""The loop's side of the estimator boundary: a zenoh client (the product) or an in-process
estimator (tests only), both supervised so that a dead or hung service is restarted while the
haptic loop keeps running.

Faults and what the `Supervisor` does about them (docs/protocol.md, "Faults"):

- dead service (child exited, liveliness token gone): an *outage*, detected at the next
  wait or poll; the service is restarted in the background;
- hung service (no answer of any kind within `timeout_s` wall seconds): an outage too;
- refused answers (malformed, another protocol version, wrong shape, NaN/Inf) and estimator
  errors: *not* an outage, the service is alive and answering. Each is counted (by the client,
  and here in `refused`) and dropped, so the feedback sees silence and fades; after
  `reset_after_refused` of them in a row the estimator is reset (its recurrent state may be
  what went non-finite), and a failing reset is an outage.

During an outage no observation is sent and the feedback path, which only ever sees accepted
estimates, fades the displayed force to zero on silence (`teleop.feedback`). The restart
(kill, respawn or reconnect, then reset: recurrent state included) runs on a thread. Lockstep
joins it `restart_after_s` of simulated time after the outage, so the simulated timeline is
the same whatever the restart costs in wall time; realtime never blocks on it and resumes at
the first tick after `restart_after_s` at which the restart has finished.

A reset estimator has forgotten the episode: a video estimator's running mean would take the
pressed tissue for the resting one and read the release as a pull. So the supervisor keeps
every observation since the estimator was last reset (up to `replay_budget_bytes`) and, after
the restart, *replays* them, those of the outage included, discarding the answers: the new
estimator is in the state the old one would have reached. If the replay fails (the fault was
in the input and comes back, or the history outgrew its budget) the estimator is restarted
again and resumes *cold*, from a reset state, and the stats say so (`cold_restarts`).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import zenoh

from estimator.base import Estimator
from estimator.observation import Observation, WrenchEstimate
from estimator.transport.client import ClientStats, ServiceUnavailableError

#: Consecutive refused answers after which the estimator is reset (0: never).
RESET_AFTER_REFUSED = 25
_EPS_S = 1e-9  # float slack on simulated times (0.6 - 0.4 < 0.2)
#: Failed restarts after which the supervisor gives up (the feedback stays faded out).
MAX_FAILED_RESTARTS = 3
#: Memory the observations kept for a replay may take [bytes]: 1 GiB is 90 s of one
#: 320x240 camera at 50 fps; past it the history is dropped and a restart resumes cold.
REPLAY_BUDGET_BYTES = 1 << 30


def observation_bytes(obs: Observation) -> int:
    """Memory an observation holds [bytes] (frames and state vectors)."""
    arrays = [*obs.frames, obs.x_tool, obs.q, obs.dq, obs.tau, obs.true_wrench]
    return sum(int(getattr(a, "nbytes", 0)) for a in arrays)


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
    timeouts: int = 0  # waits that ran out (lockstep) / silences longer than timeout_s (realtime)
    refused: int = 0  # answers that came but were refused (malformed, non-finite, errors)
    resets: int = 0  # resets after `reset_after_refused` refused answers in a row
    outage_times_s: list[float] = field(default_factory=list)  # simulated time of each outage
    outage_reasons: list[str] = field(default_factory=list)  # why, for each outage
    resume_times_s: list[float] = field(default_factory=list)  # simulated time feedback resumed
    restart_wall_s: list[float] = field(default_factory=list)  # wall time each restart took
    replayed: int = 0  # observations replayed into restarted estimators
    cold_restarts: int = 0  # restarts that resumed from a reset state (replay failed / none)
    gave_up_at_s: float | None = None  # simulated time of the last failed restart, if no more
    last_error: str = ""


def _answers(stats: ClientStats) -> int:
    """Messages the service sent that answer an observation, whatever became of them."""
    return (
        stats.received
        + stats.rejected
        + stats.late
        + stats.service_rejections
        + stats.estimator_errors
    )


def _refusals(stats: ClientStats) -> int:
    return stats.rejected + stats.service_rejections + stats.estimator_errors


class Supervisor:
    """Publishes observations and collects estimates; restarts the service on faults.

    Lockstep: after publishing observation k, `collect_lockstep` waits for estimate k (up to
    `timeout_s` wall seconds). Realtime: `collect_realtime` polls every tick; silence for
    `timeout_s` while observations wait is a hang. The mode is taken from the collect method
    the loop calls. See the module docstring for the fault policy.

    Args:
        link: The estimator connection.
        timeout_s: Longest wait for an estimate (lockstep) / longest silence (realtime) [s].
        restart_after_s: Simulated time from an outage to the resumption [s].
        restart: Restart on outages (False: stay down, the feedback fades out).
        reset_after_refused: Refused answers in a row that trigger a reset (0: never).
        replay_budget_bytes: Most memory the observations kept for a replay may take (0: no
            replay, restarts resume cold).
        notify: Called with a one-line message at every outage, restart and give-up (the
            loop prints them on stderr).
        time_fn: The wall clock the silence and the ages of waiting observations are
            measured on [s] (tests inject one; a lockstep wait itself is the link's).
    """

    def __init__(
        self,
        link: EstimatorLink,
        timeout_s: float,
        restart_after_s: float = 0.2,
        restart: bool = True,
        reset_after_refused: int = RESET_AFTER_REFUSED,
        replay_budget_bytes: int = REPLAY_BUDGET_BYTES,
        notify: Callable[[str], None] | None = None,
        time_fn: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.link = link
        self._time = time_fn
        self.timeout_s = timeout_s
        self.restart_after_s = restart_after_s
        self.restart_enabled = restart
        self.reset_after_refused = reset_after_refused
        self.stats = SupervisorStats()
        # publish (camera thread) and collect (loop thread) take turns on the link and state
        self._lock = threading.RLock()
        self._realtime = False
        self._down_since: float | None = None
        self._thread: threading.Thread | None = None
        self._restart_error: BaseException | None = None
        self._restart_started = 0.0
        self._outstanding: dict[int, float] = {}  # seq -> wall time published (realtime)
        self._refused_in_row = 0
        self._takeovers_at_outage = 0  # link.stats.standby_takeovers when the outage began
        self._seen_answers = _answers(link.stats)  # at the last check (realtime)
        self._seen_refusals = _refusals(link.stats)
        self._last_answer_at = self._time()
        self.replay_budget_bytes = replay_budget_bytes
        self._notify = notify
        # observations since the estimator's last reset, for a replay (None: over budget)
        self._history: list[Observation] | None = []
        self._history_bytes = 0
        self._replayed_upto = 0  # how much of the history the restarted estimator has seen
        self._cold = False  # the last restart resumed from a reset state
        self._go_cold = False  # the next restart skips the replay (the last one failed)

    @property
    def up(self) -> bool:
        return self._down_since is None

    def reset(self) -> None:
        """Reset the estimator at the start of an episode (forgets the replay history)."""
        with self._lock:
            self.link.reset()
            self._forget_history()

    def _forget_history(self) -> None:
        self._history = [] if self.replay_budget_bytes > 0 else None
        self._history_bytes = 0

    def _keep(self, obs: Observation) -> None:
        if self._history is None or not self.restart_enabled:
            return
        self._history_bytes += observation_bytes(obs)
        if self._history_bytes > self.replay_budget_bytes:
            self._history = None  # a later restart resumes cold
            mib = self.replay_budget_bytes >> 20
            self._say(
                f"the observations kept for a replay passed {mib} MiB at t = "
                f"{obs.sim_time_s:.2f} s: a restart from now on resumes cold"
            )
            return
        self._history.append(obs)

    def _say(self, message: str) -> None:
        if self._notify is not None:
            self._notify(message)

    def publish(self, obs: Observation, t_s: float) -> bool:
        """Send an observation unless the service is down; True if it was sent. Every
        observation, sent or not, is kept for a replay after a restart. Thread-safe (the
        camera thread publishes while the loop collects)."""
        with self._lock:
            return self._publish(obs, t_s)

    def _publish(self, obs: Observation, t_s: float) -> bool:
        self._maybe_resume(t_s)
        self._keep(obs)
        if not self.up:
            return False
        try:
            self.link.publish(obs)
        except (ServiceUnavailableError, zenoh.ZError) as e:
            self._outage(t_s, f"publish failed: {e}")
            return False
        now = self._time()
        if not self._outstanding:
            self._last_answer_at = now  # the silence clock starts with the first waiting obs
        self._outstanding[obs.seq] = now
        return True

    def collect_lockstep(self, seq: int, t_s: float) -> WrenchEstimate | None:
        """Wait for the estimate of `seq`; None (counted, classified) if none is usable.
        Observation `seq` must have been published (or refused) first."""
        with self._lock:
            return self._collect_lockstep(seq, t_s)

    def _collect_lockstep(self, seq: int, t_s: float) -> WrenchEstimate | None:
        self._realtime = False
        if not self.up:
            return None
        timeouts = self.link.stats.timeouts
        t0 = self._time()
        est = self.link.wait_for(seq, self.timeout_s)
        waited = self._time() - t0
        self._outstanding.pop(seq, None)
        if est is not None:
            self._refused_in_row = 0
            return est
        if not self.link.alive:
            self._outage(t_s, "estimator service is gone")
        elif self.link.stats.timeouts > timeouts or waited >= self.timeout_s:
            self.stats.timeouts += 1
            self._outage(t_s, f"no estimate for observation {seq} within {self.timeout_s:g} s")
        else:  # answered at once, but unusably (the client counted why)
            self._refused(t_s, 1)
        return None

    def collect_realtime(self, t_s: float) -> list[WrenchEstimate]:
        """Estimates that arrived (never blocks); detects death, silence and refusals. While
        the camera thread is publishing, nothing is collected this tick (the next one does)."""
        if not self._lock.acquire(blocking=False):
            return []
        try:
            return self._collect_realtime(t_s)
        finally:
            self._lock.release()

    def _collect_realtime(self, t_s: float) -> list[WrenchEstimate]:
        self._realtime = True
        self._maybe_resume(t_s)
        if not self.up:
            return []
        out = self.link.poll()
        now = self._time()
        for e in out:
            self._outstanding.pop(e.seq, None)
        st = self.link.stats
        answers, refusals = _answers(st), _refusals(st)
        if answers != self._seen_answers:
            self._seen_answers = answers
            self._last_answer_at = now
            # The service answers in order: what waited longer than timeout_s before this
            # answer was refused or lost, not pending in a hung estimator.
            for s in [s for s, t0 in self._outstanding.items() if now - t0 > self.timeout_s]:
                del self._outstanding[s]
        new_refusals, self._seen_refusals = refusals - self._seen_refusals, refusals
        if out:
            self._refused_in_row = 0
        if not self.link.alive:
            self._outage(t_s, "estimator service is gone")
        elif self._outstanding and now - self._last_answer_at > self.timeout_s:
            self.stats.timeouts += 1
            self._outage(t_s, f"no answer within {self.timeout_s:g} s")
        elif new_refusals > 0:
            self._refused(t_s, new_refusals)
        return out

    def _refused(self, t_s: float, n: int) -> None:
        self.stats.refused += n
        self._refused_in_row += n
        if self.reset_after_refused <= 0 or self._refused_in_row < self.reset_after_refused:
            return
        self._refused_in_row = 0
        try:
            self.link.reset()
        except (ServiceUnavailableError, zenoh.ZError) as e:
            self._outage(t_s, f"reset after {self.reset_after_refused} refused answers failed: {e}")
            return
        self.stats.resets += 1
        self._outstanding.clear()
        self._forget_history()  # the estimator starts over here

    def _outage(self, t_s: float, why: str) -> None:
        if not self.up:
            return
        self.stats.outages += 1
        self.stats.outage_times_s.append(t_s)
        self.stats.outage_reasons.append(why)
        self.stats.last_error = why
        self._down_since = t_s
        self._takeovers_at_outage = self.link.stats.standby_takeovers
        self._outstanding.clear()
        self._refused_in_row = 0
        self._say(
            f"estimator outage at t = {t_s:.2f} s ({why}); the feedback fades out"
            + ("; restarting" if self.restart_enabled else "")
        )
        if self.restart_enabled:
            self._start_restart()

    def _start_restart(self) -> None:
        self._restart_error = None
        self._restart_started = self._time()
        self._thread = threading.Thread(target=self._restart, name="estimator-restart", daemon=True)
        self._thread.start()

    def _restart(self) -> None:
        try:
            self.link.restart()  # kills, respawns (or reconnects) and resets the estimator
            self._replayed_upto = 0
            self._cold = self._go_cold or self._history is None
            if not self._cold and not self._replay():
                self._cold = True
                self.link.restart()  # the replay failed: start over from a reset state
        except BaseException as e:  # reported on the loop's thread
            self._restart_error = e

    def _replay(self) -> bool:
        """Feed the restarted estimator the history, answers discarded; False if one went
        unanswered or the history was dropped. Runs on the restart thread while the loop
        keeps appending; `_maybe_resume` replays the rest on the loop's thread."""
        while True:
            history = self._history
            if history is None:
                return False
            if self._replayed_upto >= len(history):
                return True
            obs = history[self._replayed_upto]
            self.link.publish(obs)
            if self.link.wait_for(obs.seq, self.timeout_s) is None:
                self.stats.last_error = f"replay after a restart: observation {obs.seq} unanswered"
                return False
            self._replayed_upto += 1
            self.stats.replayed += 1

    def _maybe_resume(self, t_s: float) -> None:
        if self._down_since is None or self._thread is None:
            return
        if t_s - self._down_since < self.restart_after_s - _EPS_S:
            return
        if self._realtime and self._thread.is_alive():
            return  # realtime never blocks on a restart: try again next tick
        if not self._finish_restart():
            if self.stats.failed_restarts < MAX_FAILED_RESTARTS:  # again after an interval
                self._say(f"{self.stats.last_error}; trying again")
                self._down_since = t_s
                self._start_restart()
            else:
                self.stats.gave_up_at_s = t_s
                self._history = None  # nothing will be replayed any more
                self._say(
                    f"gave up on the estimator after {self.stats.failed_restarts} failed "
                    f"restarts ({self.stats.last_error}): no force feedback from t = "
                    f"{self.stats.outage_times_s[-1]:.2f} s on"
                )
            return
        if not self._cold and not self._catch_up():
            # what came during the restart did not replay: restart again, cold this time
            self._go_cold = True
            self._down_since = t_s
            self._start_restart()
            return
        self._go_cold = False
        if self._cold:
            self.stats.cold_restarts += 1
            self._forget_history()  # the estimator starts over here
        self.stats.resume_times_s.append(t_s)
        self._say(
            f"estimator restarted; feedback resumes at t = {t_s:.2f} s "
            + (
                "from a reset estimator (no replay: it has forgotten the episode so far)"
                if self._cold
                else f"after replaying {self._replayed_upto} observations"
            )
            + (
                " (the standby service took over)"
                if self.link.stats.standby_takeovers > self._takeovers_at_outage
                else ""
            )
        )
        self._down_since = None
        st = self.link.stats
        self._seen_answers, self._seen_refusals = _answers(st), _refusals(st)
        self._last_answer_at = self._time()

    def _catch_up(self) -> bool:
        """Replay on the loop's thread what the history gained after the restart thread's
        replay ended; False if that failed."""
        try:
            return self._replay()
        except (ServiceUnavailableError, zenoh.ZError) as e:
            self.stats.last_error = f"replay after a restart failed: {e}"
            return False

    def _finish_restart(self, timeout_s: float | None = None) -> bool:
        """Join the restart thread and book its result; True if it succeeded."""
        assert self._thread is not None
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            return False
        self._thread = None
        self.stats.restart_wall_s.append(self._time() - self._restart_started)
        if self._restart_error is not None:
            self.stats.failed_restarts += 1
            self.stats.last_error = f"restart failed: {self._restart_error}"
            return False
        self.stats.restarts += 1
        return True

    def settle(self, timeout_s: float = 30.0) -> None:
        """Wait for a restart still running at the end of a run and book it (no resumption)."""
        with self._lock:
            if self._thread is not None:
                self._finish_restart(timeout_s)

    def close(self) -> None:
        self.settle()
        self.link.close()

    def describe(self) -> dict[str, Any]:
        """The counters for report.json (waits for a restart in flight first)."""
        self.settle()
        s = self.stats
        return {
            "outages": s.outages,
            "restarts": s.restarts,
            "failed_restarts": s.failed_restarts,
            "timeouts": s.timeouts,
            "refused": s.refused,
            "resets": s.resets,
            "outage_times_s": s.outage_times_s,
            "outage_reasons": s.outage_reasons,
            "resume_times_s": s.resume_times_s,
            "restart_wall_s": s.restart_wall_s,
            "replayed_observations": s.replayed,
            "cold_restarts": s.cold_restarts,
            "standby_takeovers": self.link.stats.standby_takeovers,
            "gave_up_at_s": s.gave_up_at_s,
            "last_error": s.last_error,
        }
