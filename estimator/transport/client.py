"""`EstimatorClient`: the teleop side of the estimator service (it must not import teleop).

The client either spawns `estimator serve` as a child process on a free loopback port (its
children, a warm standby too: `spawned_service`) or connects to a service that already runs
(on this host or, through a zenoh router, another: `discovery`).
It publishes observations, and hands back only estimates it has checked: decodable, of our
protocol version, finite, answering an observation it published and has not yet given up on.
Everything else is counted in `stats` and dropped (`estimate_ledger`).

zenoh calls back on its own threads; those callbacks only queue what arrived. All state is
touched by the caller's thread inside `poll`, `wait_for`, `reset`, `ping`, so the client needs
no locks beyond the queue, and must be used from one thread.
"""

from __future__ import annotations

import atexit
import dataclasses
import json
import os
import queue
import secrets
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import zenoh

from estimator.exceptions import ServiceUnavailableError
from estimator.observation import Observation, WrenchEstimate
from estimator.transport.child_process import ServiceChild
from estimator.transport.client_stats import ClientStats
from estimator.transport.discovery import discover_run_id, open_session
from estimator.transport.estimate_ledger import EstimateLedger
from estimator.transport.protocol import (
    DEFAULT_PREFIX,
    ControlCommand,
    Keys,
    StatusKind,
    encode_control,
    encode_observation,
)
from estimator.transport.security import (
    Credentials,
    Security,
    TlsFiles,
    private_dir,
    read_credentials,
    write_credentials,
)
from estimator.transport.session import PRIORITY
from estimator.transport.spawned_service import SpawnedService

# ClientStats and ServiceUnavailableError are part of the client's API (teleop imports them here)
__all__ = ["ClientStats", "EstimatorClient", "ServiceUnavailableError"]

#: Default wait for a spawned service to print its ready line (a model may load first) [s].
START_TIMEOUT_S = 30.0
#: Default wait for the token of a service we connect to [s].
CONNECT_TIMEOUT_S = 10.0
#: Default lockstep wait for one estimate [s].
WAIT_TIMEOUT_S = 1.0
#: Default wait for the service to acknowledge a reset [s].
RESET_TIMEOUT_S = 2.0
#: close(): wait after SHUTDOWN before SIGTERM (then `child_process.stop_process`) [s].
SHUTDOWN_WAIT_S = 2.0
#: Longest single block inside wait_for, so a child that died silently is noticed [s].
_WAKE_S = 0.05
#: How long a client waits for another client's claim on a service to go before it refuses
#: the service [s] (a client that has just closed may still be withdrawing it).
_CLAIM_S = 1.0

_LIVE_CLIENTS: set[EstimatorClient] = set()


class EstimatorClient:
    """Talks to one estimator service; build it with `spawn` or `connect`.

    Not thread-safe: call it from the loop's thread only.
    """

    def __init__(
        self,
        keys: Keys,
        endpoints: Sequence[str],
        *,
        spawn_command: list[str] | None = None,
        spawn_env: Mapping[str, str] | None = None,
        start_timeout_s: float = START_TIMEOUT_S,
        standby: bool = False,
        security: Security | None = None,
        private: Path | None = None,
    ) -> None:
        """Use `spawn` or `connect`; this only records the arguments."""
        self.keys = keys
        self.endpoints = list(endpoints)
        #: What this client presents to the service (credentials, certificate).
        self.security = security or Security()
        self._private = private  # the folder of a spawned service's credentials
        #: What the service's estimator reads (its `info`); None until known or if not said.
        self.input_needs: dict[str, Any] | None = None
        self._n_frames: int | None = None  # frames sent per observation; None: all
        self.stats = ClientStats()
        #: The children of a client that spawns its service; None for one it connects to.
        self._spawned = (
            SpawnedService(spawn_command, spawn_env, standby=standby)
            if spawn_command is not None
            else None
        )
        self._start_timeout_s = start_timeout_s
        self._session: zenoh.Session | None = None
        self._obs_pub: zenoh.Publisher | None = None
        self._control_pub: zenoh.Publisher | None = None
        self._declared: list[Any] = []
        self._inbox: queue.SimpleQueue[tuple[str, Any, float]] = queue.SimpleQueue()
        self._token_alive = False
        self._alive = False  # what the caller has been told; outages count its falls
        self._closing = False
        self._starting = False  # in _start: a child that exits is a start failure
        self._ledger = EstimateLedger(self.stats)  # observations out, answers in
        self._token_counter = 0
        self._client_id = secrets.token_hex(6)  # names this client's claim on a service

    # ------------------------------------------------------------------ construction

    @classmethod
    def spawn(
        cls,
        estimator_name: str,
        model_path: str | os.PathLike[str] | None = None,
        options: Mapping[str, Any] | None = None,
        *,
        prefix: str = DEFAULT_PREFIX,
        run_id: str | None = None,
        start_timeout_s: float = START_TIMEOUT_S,
        env: Mapping[str, str] | None = None,
        standby: bool = False,
        access_control: bool = True,
    ) -> EstimatorClient:
        """Start `estimator serve` as a child on a free 127.0.0.1 port and connect to it.

        The child accepts only this client: it gets fresh credentials in a file of mode 0600
        in a folder only this user may enter (removed on `close`), and its access rules let
        no other session publish on the run's keys (`security`).

        With `standby`, a second child (its own port and run id) is started beside it and
        kept idle; `restart` takes it over instead of starting a service from scratch (the
        interpreter, torch and the model are already loaded), then starts the next standby.

        Args:
            estimator_name: Registered name (built-in or entry point).
            model_path: Passed as `--model`.
            options: Estimator options, each sent as `--option KEY=<json>`.
            prefix: First key segment.
            run_id: Key namespace; random by default, so runs on one host never meet.
            start_timeout_s: How long the child may take to come up [s].
            env: Environment of the child (default: ours).
            standby: Keep a warm standby child for `restart` (above).
            access_control: False only to test a client against a peer that may publish
                estimates on the run's keys (the credentials stay required).

        Raises:
            ServiceUnavailableError: The child exited or did not come up in time; the message
                holds the tail of its output.
        """
        keys = Keys(prefix, run_id or secrets.token_hex(6))
        private = private_dir()
        creds = Credentials.generate()
        creds_file = write_credentials(private / "credentials", creds)
        cmd = [sys.executable, "-m", "estimator.cli", "serve", "--estimator", estimator_name]
        cmd += ["--prefix", keys.prefix, "--parent-pid", str(os.getpid())]
        cmd += ["--credentials", str(creds_file)]
        if not access_control:
            cmd += ["--no-access-control"]
        if model_path is not None:
            cmd += ["--model", str(Path(model_path))]
        for key, value in (options or {}).items():
            cmd += ["--option", f"{key}={json.dumps(value)}"]
        client = cls(
            keys,
            [],
            spawn_command=cmd,
            spawn_env=env,
            start_timeout_s=start_timeout_s,
            standby=standby,
            security=Security(credentials=creds),
            private=private,
        )
        _LIVE_CLIENTS.add(client)
        try:
            client._start()
            client._launch_standby()
        except BaseException:
            client.close()
            raise
        return client

    @classmethod
    def connect(
        cls,
        endpoint: str | Sequence[str],
        *,
        prefix: str = DEFAULT_PREFIX,
        run_id: str | None = None,
        timeout_s: float = CONNECT_TIMEOUT_S,
        credentials: str | os.PathLike[str] | None = None,
        tls: str | os.PathLike[str] | None = None,
    ) -> EstimatorClient:
        """Connect to a running service (directly or through a zenoh router).

        Without `run_id`, the one service announcing itself under `prefix` is used; none or
        several within `timeout_s` is an error that names what was found.

        Args:
            credentials: The service's credentials file (`estimator serve` names it).
            tls: A client certificate set (ca.pem, client.pem, client.key) for tls/ endpoints.

        Raises:
            ServiceUnavailableError: No (single) service answered within `timeout_s` [s].
            SecurityError: An unusable credentials file or certificate set.
        """
        endpoints = [endpoint] if isinstance(endpoint, str) else list(endpoint)
        security = Security(
            credentials=read_credentials(Path(credentials)) if credentials else None,
            tls=TlsFiles.from_dir(tls, "client") if tls else None,
        )
        if run_id is None:
            run_id = discover_run_id(endpoints, prefix, timeout_s, security)
        client = cls(Keys(prefix, run_id), endpoints, start_timeout_s=timeout_s, security=security)
        _LIVE_CLIENTS.add(client)
        try:
            client._start()
        except BaseException:
            client.close()
            raise
        return client

    def _start(self, standby: ServiceChild | None = None) -> None:
        """Start (or, given `standby`, take over) the child and open the session."""
        deadline = time.monotonic() + self._start_timeout_s
        self._starting = True
        try:
            if standby is not None:
                assert self._spawned is not None
                self.keys, self.endpoints = standby.keys, [standby.endpoint]
                self._spawned.adopt(standby, deadline)
            elif self._spawned is not None:
                endpoint = self._spawned.start(self.keys, deadline, self._start_timeout_s)
                self.endpoints = [endpoint]
            self._open_session()
            while not self._token_alive:
                if time.monotonic() > deadline:
                    where = ", ".join(self.endpoints)
                    raise ServiceUnavailableError(
                        f"no estimator service announced {self.keys.alive} at {where} within "
                        f"{self._start_timeout_s:g} s" + self._output_note()
                    )
                self._drain(_WAKE_S)
        finally:
            self._starting = False
        self._alive = True
        self._learn_needs()

    def _learn_needs(self) -> None:
        """Ask the service what its estimator reads; send only the frames it names."""
        doc = self.hosted()
        needs = doc.get("input_needs") if doc else None
        self.input_needs = needs if isinstance(needs, dict) else None
        n = self.input_needs.get("n_frames") if self.input_needs else None
        self._n_frames = n if isinstance(n, int) and not isinstance(n, bool) and n >= 0 else None

    def _launch_standby(self) -> None:
        if self._spawned is not None:
            self._spawned.launch_standby(self.keys.prefix)

    def _open_session(self) -> None:
        session = open_session(self.endpoints, self.security)
        self._session = session
        inbox = self._inbox

        def on_wrench(sample: zenoh.Sample) -> None:
            inbox.put(("wrench", sample.payload.to_bytes(), time.perf_counter()))

        def on_status(sample: zenoh.Sample) -> None:
            inbox.put(("status", sample.payload.to_bytes(), time.perf_counter()))

        def on_alive(sample: zenoh.Sample) -> None:
            self._token_alive = sample.kind == zenoh.SampleKind.PUT
            inbox.put(("alive", self._token_alive, time.perf_counter()))

        self._declared = [
            session.declare_subscriber(self.keys.wrench, on_wrench),
            session.declare_subscriber(self.keys.status, on_status),
            session.liveliness().declare_subscriber(self.keys.alive, on_alive, history=True),
        ]
        if self._spawned is None:  # a service of its own needs no claim
            self._claim(session)
        self._obs_pub = session.declare_publisher(self.keys.obs, express=True, priority=PRIORITY)
        self._control_pub = session.declare_publisher(
            self.keys.control,
            express=True,
            priority=PRIORITY,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )

    def _claim(self, session: zenoh.Session) -> None:
        """Refuse a service another client is using, else hold this client's token on it.

        A service hosts one estimator whose state (recurrent state, running means, resets)
        belongs to one run: two runs on one service would get each other's estimates.
        """
        deadline = time.monotonic() + _CLAIM_S
        while True:  # a client that closed a moment ago may still be withdrawing its token
            replies = session.liveliness().get(f"{self.keys.clients}/*", timeout=_CLAIM_S)
            holders = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}
            others = sorted(holders - {self._client_id})  # its own, left from before a restart
            if not others or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        if others:
            raise ServiceUnavailableError(
                f"the estimator service {self.keys.base} at {', '.join(self.endpoints)} "
                f"already serves another client ({others[0]}): a service serves one run at a "
                "time (its estimator's state is the run's); start a service of your own"
            )
        token = session.liveliness().declare_token(f"{self.keys.clients}/{self._client_id}")
        self._declared.append(token)

    def hosted(self, timeout_s: float = 1.0) -> dict[str, Any] | None:
        """What the service hosts (`estimator`, `describe`, `pid`), or None if it does not
        say within `timeout_s` [s] (a service of an older version)."""
        if self._session is None:
            return None
        for reply in self._session.get(self.keys.info, timeout=timeout_s):
            if reply.ok is None:
                continue
            try:
                doc = json.loads(reply.ok.payload.to_bytes())
            except (UnicodeDecodeError, json.JSONDecodeError):
                return None
            return doc if isinstance(doc, dict) else None
        return None

    # ------------------------------------------------------------------ the loop's API

    @property
    def run_id(self) -> str:
        return self.keys.run_id

    @property
    def process(self) -> subprocess.Popen[str] | None:
        """The spawned service's process while it runs; None when connected to one."""
        return self._spawned.process if self._spawned is not None else None

    @property
    def pid(self) -> int | None:
        """Process id of the spawned service, None when connected to one."""
        return self.process.pid if self.process is not None else None

    @property
    def alive(self) -> bool:
        """True while the service's token is present (and the spawned child still runs)."""
        self._drain(0.0)
        return self._alive

    def publish(self, obs: Observation, *, jpeg_quality: int | None = None) -> None:
        """Send one observation (frames raw, or JPEG at `jpeg_quality`); never blocks on a reply."""
        if self._obs_pub is None:
            raise ServiceUnavailableError("the client is closed")
        if self._n_frames is not None and len(obs.frames) > self._n_frames:
            obs = dataclasses.replace(obs, frames=obs.frames[: self._n_frames])
        payload = encode_observation(obs, jpeg_quality=jpeg_quality)
        self._ledger.published(obs.seq, time.perf_counter())
        self._obs_pub.put(payload)
        self.stats.published += 1

    def poll(self) -> list[WrenchEstimate]:
        """Accepted estimates that arrived since the last call, oldest first; never blocks."""
        self._drain(0.0)
        out = list(self._ledger.ready.values())
        self._ledger.ready.clear()
        return out

    def wait_for(self, seq: int, timeout_s: float = WAIT_TIMEOUT_S) -> WrenchEstimate | None:
        """Block until the estimate of observation `seq` arrives (lockstep).

        Returns None, without waiting out the timeout, when the service is gone or reported
        that it refused or failed on `seq`; returns None after `timeout_s` [s] otherwise
        (counted in `stats.timeouts`). Either way the client gives up on `seq`: an answer that
        comes later is counted as late and dropped. Other accepted estimates stay for `poll`.

        Raises:
            ValueError: `seq` was never published, or its estimate was already handed out.
        """
        deadline = time.perf_counter() + timeout_s
        self._drain(0.0)
        ledger = self._ledger
        if seq not in ledger.pending and seq not in ledger.ready and seq not in ledger.failed:
            raise ValueError(f"observation {seq} is not awaiting an estimate")
        while True:
            if seq in ledger.ready:
                return ledger.ready.pop(seq)
            if seq in ledger.failed:
                del ledger.failed[seq]
                self.stats.lost += 1
                return None
            if not self._alive:
                ledger.expire(seq)
                self.stats.lost += 1
                return None
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                ledger.expire(seq)
                self.stats.timeouts += 1
                return None
            self._drain(min(remaining, _WAKE_S))

    def reset(self, timeout_s: float = RESET_TIMEOUT_S) -> None:
        """Reset the estimator (recurrent state too) and forget every outstanding observation.

        Returns once the service confirms; answers to observations sent before the reset
        arrive before that confirmation (one publisher priority keeps them in order) and are
        counted as late, so a new episode may start its seq at 0 again.

        Raises:
            ServiceUnavailableError: No confirmation within `timeout_s` [s].
        """
        for seq in list(self._ledger.pending):
            self._ledger.expire(seq)
        if self._command(ControlCommand.RESET, StatusKind.RESET_DONE, timeout_s) is None:
            raise ServiceUnavailableError(
                f"the estimator service did not confirm the reset within {timeout_s:g} s"
                + self._output_note()
            )
        self._ledger.clear()

    def ping(self, timeout_s: float = WAIT_TIMEOUT_S) -> float | None:
        """Round trip of a PING through the service's worker [s]; None if no answer in time."""
        return self._command(ControlCommand.PING, StatusKind.PONG, timeout_s)

    def restart(self, timeout_s: float | None = None) -> None:
        """Kill and respawn the child (or reconnect), then reset; counts in `stats.restarts`.

        With a standby (`spawn`), the killed child's place goes to the standby (counted in
        `stats.standby_takeovers`; `run_id` and `endpoints` become its own) and a new standby
        starts. A standby that has exited is passed over (a child starts from scratch); one
        that exits or does not come up in time while this waits for it fails this restart
        (the next one starts from scratch).

        Raises:
            ServiceUnavailableError: The new service did not come up or confirm its reset.
        """
        self._teardown(graceful=False)
        self._closing = False
        self._ledger.clear()
        self._inbox = queue.SimpleQueue()
        if self._spawned is not None:
            self.endpoints = []
        _LIVE_CLIENTS.add(self)
        standby = self._spawned.take_standby() if self._spawned is not None else None
        self._start(standby)
        self.stats.restarts += 1
        self.stats.standby_takeovers += standby is not None
        self.reset(timeout_s if timeout_s is not None else RESET_TIMEOUT_S)
        self._launch_standby()

    def close(self) -> None:
        """Stop the child (SHUTDOWN, then SIGTERM, then SIGKILL) and close the session.

        Idempotent; also run at interpreter exit for every client not closed. A standby
        child is killed (it holds no work).
        """
        if self._spawned is not None:
            self._spawned.stop_standby()
        self._teardown(graceful=True)
        _LIVE_CLIENTS.discard(self)
        if self._private is not None:
            shutil.rmtree(self._private, ignore_errors=True)
            self._private = None

    def __enter__(self) -> EstimatorClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ internals

    def _teardown(self, graceful: bool) -> None:
        self._closing = True
        self._alive = False
        proc = self.process
        if graceful and proc is not None and proc.poll() is None and self._control_pub:
            try:
                self._control_pub.put(encode_control(ControlCommand.SHUTDOWN, 0, time.time()))
            except zenoh.ZError:
                pass
        session, self._session = self._session, None
        self._obs_pub = self._control_pub = None
        if self._spawned is not None:
            self._spawned.stop(SHUTDOWN_WAIT_S if graceful else 0.0)
        if session is not None:
            for entity in self._declared:
                try:
                    entity.undeclare()
                except zenoh.ZError:
                    pass
            self._declared = []
            session.close()
        self._token_alive = False

    def _command(
        self, command: ControlCommand, answer: StatusKind, timeout_s: float
    ) -> float | None:
        if self._control_pub is None:
            raise ServiceUnavailableError("the client is closed")
        self._token_counter += 1
        token = self._token_counter
        t0 = time.perf_counter()
        self._control_pub.put(encode_control(command, token, time.time()))
        deadline = t0 + timeout_s
        while (answer, token) not in self._ledger.answers:
            remaining = deadline - time.perf_counter()
            if remaining <= 0 or not self._alive:
                return None
            self._drain(min(remaining, _WAKE_S))
        return self._ledger.answers.pop((answer, token)) - t0

    def _drain(self, block_s: float) -> None:
        """Handle everything queued; wait up to `block_s` [s] for the first item."""
        try:
            item = self._inbox.get(timeout=block_s) if block_s > 0 else self._inbox.get_nowait()
        except queue.Empty:
            item = None
        while item is not None:
            self._handle(*item)
            try:
                item = self._inbox.get_nowait()
            except queue.Empty:
                item = None
        self._check_child_running()

    def _handle(self, kind: str, payload: Any, t_perf: float) -> None:
        if kind == "wrench":
            self._ledger.on_wrench(payload, t_perf)
        elif kind == "status":
            self._ledger.on_status(payload, t_perf)
        elif kind == "alive":
            if payload:
                self._alive = True
            else:
                self._fall("its liveliness token went away")

    def _check_child_running(self) -> None:
        if self.process is not None and self.process.poll() is not None:
            self._token_alive = False
            if self._starting:
                raise ServiceUnavailableError(
                    f"estimator service exited with code {self.process.returncode}"
                    + self._output_note()
                )
            self._fall(f"the child exited with code {self.process.returncode}")

    def _fall(self, why: str) -> None:
        if self._alive and not self._closing:
            self.stats.outages += 1
            self.stats.last_rejection = f"outage: {why}"
        self._alive = False

    def _output_note(self) -> str:
        return self._spawned.output_note() if self._spawned is not None else ""


def _close_all() -> None:
    for client in list(_LIVE_CLIENTS):
        client.close()


# zenoh-python runs each subscriber callback on a Python thread of its own, and those threads are
# not daemons: the interpreter joins them at exit *before* it runs `atexit` handlers, so with a
# session still open it would wait forever and the child would never be stopped. The hook that
# runs before that join (the one concurrent.futures uses) closes our clients first.
_register_early = getattr(threading, "_register_atexit", None)
if _register_early is not None:
    _register_early(_close_all)
atexit.register(_close_all)
