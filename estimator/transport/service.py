"""`EstimatorService`: one registered estimator hosted in a zenoh session.

The service subscribes to `<prefix>/<run_id>/obs` and `.../control`, answers every valid
observation with exactly one wrench on `.../wrench` (same seq), and posts notices (rejections,
estimator errors, pong, reset done) on `.../status`. A liveliness token `.../alive` is held for
as long as the session is open. zenoh delivers both subscriptions on its own threads; they only
queue the payload, and one worker thread decodes and runs the estimator, so observations and
control commands are handled strictly in the order they arrived and a slow `update` never
blocks zenoh.
"""

from __future__ import annotations

import json
import os
import queue
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import zenoh

from estimator.base import Estimator
from estimator.exceptions import ProtocolError
from estimator.observation import WrenchEstimate
from estimator.transport.limits import backlog_bytes, max_observation_bytes
from estimator.transport.protocol import (
    MAX_JOINTS,
    PROTOCOL_VERSION,
    UNKNOWN_SEQ,
    ControlCommand,
    Keys,
    StatusKind,
    decode_control,
    decode_observation,
    encode_status,
    encode_wrench,
    peek_seq,
)
from estimator.transport.security import Security, apply_service
from estimator.transport.session import PRIORITY, session_config

#: Most queued, not yet handled messages; beyond it observations are refused as overload.
MAX_BACKLOG = 256
#: Control messages are 36 bytes; anything much larger is refused before it is copied.
MAX_CONTROL_BYTES = 256
#: How often the service looks at the stop flag and the parent process [s].
_POLL_S = 0.2


@dataclass
class ServiceStats:
    """Counters of one service since it started."""

    received: int = 0  # observations decoded and handed to the estimator
    published: int = 0  # wrench messages sent
    rejected: int = 0  # malformed / foreign-version / too large / overload messages refused
    oversized: int = 0  # of those, observations larger than the estimator can use
    estimator_errors: int = 0  # update() raised
    nonfinite_outputs: int = 0  # update() returned NaN/Inf (sent anyway; the client refuses it)
    resets: int = 0


class EstimatorService:
    """Hosts `estimator` on the keys of one run.

    Args:
        estimator: The estimator to run.
        keys: Key expressions of the run.
        listen: Endpoints to listen on (e.g. ``["tcp/127.0.0.1:7450"]``); none if empty.
        connect: Endpoints to dial (another peer or a zenoh router).
        parent_pid: If set, `serve` returns once this process is no longer our parent, so a
            child never outlives the teleop process that spawned it.
        security: Credentials and certificates every peer must present, and the access
            rules of the run's keys (`security.access_rules`); None: anyone who reaches the
            endpoint (tests only).
        access_control: Apply the access rules (off only to test a client against a peer
            that publishes estimates).
    """

    def __init__(
        self,
        estimator: Estimator,
        keys: Keys,
        *,
        listen: Sequence[str] = (),
        connect: Sequence[str] = (),
        parent_pid: int | None = None,
        security: Security | None = None,
        access_control: bool = True,
    ) -> None:
        if not listen and not connect:
            raise ValueError("give at least one endpoint to listen on or to connect to")
        self.estimator = estimator
        self.keys = keys
        self.listen = list(listen)
        self.connect = list(connect)
        self.parent_pid = parent_pid
        self.security = security
        self.access_control = access_control
        self.stats = ServiceStats()
        self.needs = estimator.input_needs()
        #: Largest observation accepted [bytes]; larger ones are refused before any copy.
        self.max_observation_bytes = max_observation_bytes(self.needs)
        #: Most bytes of observations queued; beyond it observations are refused as overload.
        self.max_backlog_bytes = backlog_bytes(self.max_observation_bytes)
        self._queue: queue.SimpleQueue[tuple[str, bytes, float]] = queue.SimpleQueue()
        self._backlog = 0
        self._backlog_bytes = 0
        self._lock = threading.Lock()  # guards _backlog and stats.rejected (two zenoh threads)
        self._stop = threading.Event()
        self._session: zenoh.Session | None = None
        self._wrench_pub: zenoh.Publisher | None = None
        self._status_pub: zenoh.Publisher | None = None
        self._subscribers: list[zenoh.Subscriber] = []
        self._token: zenoh.LivelinessToken | None = None
        self._info: zenoh.Queryable | None = None

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> None:
        """Open the session, declare publishers, subscribers and, last, the liveliness token."""
        self.estimator.reset()
        conf = session_config(listen=self.listen, connect=self.connect)
        if self.security is not None:
            # Through a router the peers are the router's: its own access rules apply there.
            acl = self.access_control and not self.connect
            apply_service(conf, self.security, self.keys, acl=acl)
        session = zenoh.open(conf)
        self._session = session
        self._wrench_pub = session.declare_publisher(
            self.keys.wrench, express=True, priority=PRIORITY
        )
        self._status_pub = session.declare_publisher(
            self.keys.status,
            express=True,
            priority=PRIORITY,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        self._subscribers = [
            session.declare_subscriber(self.keys.obs, self._on_obs),
            session.declare_subscriber(self.keys.control, self._on_control),
        ]
        self._info = session.declare_queryable(self.keys.info, self._on_info)
        # Declared last: once a client sees the token, everything above is in place.
        self._token = session.liveliness().declare_token(self.keys.alive)

    def close(self) -> None:
        """Post a SHUTDOWN notice, withdraw the token and close the session (idempotent)."""
        self._stop.set()
        session, self._session = self._session, None
        if session is None:
            return
        try:
            self._status(StatusKind.SHUTDOWN, 0, "service closing")
            if self._token is not None:
                self._token.undeclare()
        finally:
            self._token = None
            self._status_pub = None
            session.close()

    def stop(self) -> None:
        """Ask `serve` to return (thread- and signal-safe)."""
        self._stop.set()
        self._queue.put(("stop", b"", 0.0))  # wakes the worker; SimpleQueue.put is reentrant

    def serve(self) -> None:
        """Handle messages until `stop()`, a SHUTDOWN command, or the parent process is gone.

        The estimator runs on a daemon worker thread; this thread only waits, so a hung
        `update` cannot keep the process from closing its session and exiting.
        """
        if self._session is None:
            self.open()
        worker = threading.Thread(target=self._work, name="estimator-worker", daemon=True)
        worker.start()
        try:
            while not self._stop.wait(_POLL_S):
                if self.parent_pid is not None and not _is_parent(self.parent_pid):
                    print(f"parent process {self.parent_pid} is gone; stopping", file=sys.stderr)
                    break
        finally:
            self._stop.set()
            self.stop()
            worker.join(timeout=0.5)  # a hung estimator is abandoned (daemon thread)
            self.close()

    def __enter__(self) -> EstimatorService:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ zenoh threads

    def _on_obs(self, sample: zenoh.Sample) -> None:
        received_wall_s = time.time()
        size = len(sample.payload)
        if size > self.max_observation_bytes:  # refused before it is copied (so no seq read)
            with self._lock:
                self.stats.oversized += 1
            self._reject(
                UNKNOWN_SEQ,
                f"observation of {size} bytes refused: this service accepts at most "
                f"{self.max_observation_bytes} ({self.estimator.name} reads "
                f"{self._needs_text()}; see input_needs on the info key)",
            )
            return
        payload = sample.payload.to_bytes()
        with self._lock:
            overloaded = (
                self._backlog >= MAX_BACKLOG or self._backlog_bytes + size > self.max_backlog_bytes
            )
            if not overloaded:
                self._backlog += 1
                self._backlog_bytes += size
        if overloaded:
            self._reject(
                peek_seq(payload),
                f"overload: {self._backlog} messages, {self._backlog_bytes} bytes queued "
                f"(at most {MAX_BACKLOG}, {self.max_backlog_bytes} bytes)",
            )
            return
        self._queue.put(("obs", payload, received_wall_s))

    def _needs_text(self) -> str:
        n = self.needs
        frames = (
            f"{n.n_frames} frame(s) of at most {n.max_frame_px} px" if n.n_frames else "no frames"
        )
        joints = f"nq = nv = {n.joints}" if n.joints is not None else f"at most {MAX_JOINTS} joints"
        return f"{frames}, {joints}"

    def info(self) -> dict[str, object]:
        """What the `info` key answers (docs/protocol.md)."""
        try:
            described = self.estimator.describe()
        except Exception as e:  # a description is not worth a crash
            described = {"error": f"{type(e).__name__}: {e}"}
        return {
            "estimator": self.estimator.name,
            "describe": described,
            "pid": os.getpid(),
            "protocol_version": PROTOCOL_VERSION,
            "input_needs": self.needs.to_json(),
            "max_observation_bytes": self.max_observation_bytes,
            "max_backlog_bytes": self.max_backlog_bytes,
        }

    def _on_info(self, query: zenoh.Query) -> None:
        doc = json.dumps(self.info(), default=str)
        query.reply(self.keys.info, doc, encoding=zenoh.Encoding.APPLICATION_JSON)

    def _on_control(self, sample: zenoh.Sample) -> None:
        if len(sample.payload) > MAX_CONTROL_BYTES:  # a control message is 36 bytes
            self._reject(UNKNOWN_SEQ, f"control of {len(sample.payload)} bytes refused")
            return
        payload = sample.payload.to_bytes()
        try:
            if decode_control(payload).command == ControlCommand.SHUTDOWN:
                self.stop()  # at once, not behind queued work: shutdown must work when hung
                return
        except ProtocolError:
            pass  # refused, with its reason, by the worker in arrival order
        with self._lock:
            self._backlog += 1
        self._queue.put(("control", payload, time.time()))

    # ------------------------------------------------------------------ worker thread

    def _work(self) -> None:
        while not self._stop.is_set():
            channel, payload, received_wall_s = self._queue.get()
            if channel == "stop":
                break
            with self._lock:
                self._backlog -= 1
                if channel == "obs":
                    self._backlog_bytes -= len(payload)
            try:
                if channel == "obs":
                    self._handle_obs(payload, received_wall_s)
                else:
                    self._handle_control(payload)
            except Exception as e:  # whatever one message does, the next ones are served
                token = peek_seq(payload) if channel == "obs" else UNKNOWN_SEQ
                self._estimator_error(token, f"handling {channel} raised {type(e).__name__}: {e}")

    def _handle_obs(self, payload: bytes, received_wall_s: float) -> None:
        try:
            obs = decode_observation(payload)
        except ProtocolError as e:
            self._reject(peek_seq(payload), f"observation refused: {e}")
            return
        self.stats.received += 1
        t0 = time.perf_counter()
        try:
            wrench = np.asarray(self.estimator.update(obs), dtype=np.float64)
        except Exception as e:  # an estimator bug must not take the service down
            self._estimator_error(obs.seq, f"update raised {type(e).__name__}: {e}")
            return
        compute_time_s = time.perf_counter() - t0
        if wrench.shape != (6,):
            self._estimator_error(obs.seq, f"update returned shape {wrench.shape}, expected (6,)")
            return
        if not np.all(np.isfinite(wrench)):
            self.stats.nonfinite_outputs += 1
        estimate = WrenchEstimate(obs.seq, wrench, received_wall_s, time.time())
        if self._wrench_pub is not None:
            self._wrench_pub.put(encode_wrench(estimate, compute_time_s))
            self.stats.published += 1

    def _handle_control(self, payload: bytes) -> None:
        try:
            msg = decode_control(payload)
        except ProtocolError as e:
            self._reject(UNKNOWN_SEQ, f"control refused: {e}")
            return
        if msg.command == ControlCommand.RESET:
            try:
                self.estimator.reset()
            except Exception as e:
                self._estimator_error(msg.token, f"reset raised {type(e).__name__}: {e}")
                return
            self.stats.resets += 1
            self._status(StatusKind.RESET_DONE, msg.token, "estimator reset")
        elif msg.command == ControlCommand.PING:
            self._status(StatusKind.PONG, msg.token, "pong")

    def _estimator_error(self, token: int, text: str) -> None:
        self.stats.estimator_errors += 1
        print(f"estimator error: {text}", file=sys.stderr, flush=True)
        self._status(StatusKind.ESTIMATOR_ERROR, token, text)

    def _reject(self, token: int, reason: str) -> None:
        with self._lock:
            self.stats.rejected += 1
        print(f"rejected: {reason}", file=sys.stderr, flush=True)
        self._status(StatusKind.REJECTED, token, reason)

    def _status(self, kind: StatusKind, token: int, text: str) -> None:
        pub = self._status_pub
        if pub is not None:
            pub.put(encode_status(kind, token, self.stats.rejected, time.time(), text))


def _is_parent(pid: int) -> bool:
    """True while `pid` is still our parent (an orphan is re-parented to init or a reaper)."""
    if hasattr(os, "getppid") and os.name == "posix":
        return os.getppid() == pid
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        pass
    return True
