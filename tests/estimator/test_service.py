"""The estimator service and its client across real processes: answers, faults, isolation.

Every test spawns real `estimator serve` children on loopback and bounds each wait with a
timeout; none sleeps to let time pass (the only waits are for another process to do something).
"""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest
import zenoh

from estimator.observation import Observation
from estimator.transport.client import EstimatorClient, ServiceUnavailableError
from estimator.transport.protocol import (
    HEADER_SIZE,
    READY_MARKER,
    UNKNOWN_SEQ,
    StatusKind,
    StatusMessage,
    decode_status,
    encode_observation,
    peek_seq,
)
from estimator.transport.session import free_loopback_port, session_config
from tests.peers import peer_session
from tests.plugin_env import listening_sockets

X_TOOL_OFFSET = HEADER_SIZE + 32  # docs/protocol.md


def make_obs(seq: int, true_wrench: np.ndarray | None = None) -> Observation:
    return Observation(
        seq=seq,
        sim_time_s=seq * 0.02,
        wall_time_s=time.time(),
        frames=[np.full((16, 16, 3), seq % 256, dtype=np.uint8)],
        x_tool=np.array([0.1, 0.0, 0.2, 0.0, 0.0, 1.0, 0.0, 1.0]),
        q=np.zeros(7),
        dq=np.zeros(7),
        tau=np.zeros(7),
        true_wrench=np.zeros(6) if true_wrench is None else true_wrench,
    )


@pytest.fixture
def clients() -> Iterator[list[EstimatorClient]]:
    """Clients a test spawns; all are closed (children stopped) even when the test fails."""
    made: list[EstimatorClient] = []
    yield made
    for c in made:
        c.close()
        assert c.process is None


def spawn(made: list[EstimatorClient], name: str, **kwargs: object) -> EstimatorClient:
    client = EstimatorClient.spawn(name, start_timeout_s=20.0, **kwargs)  # type: ignore[arg-type]
    made.append(client)
    return client


def lockstep(client: EstimatorClient, seqs: range, **obs_kwargs: np.ndarray) -> list[np.ndarray]:
    out = []
    for seq in seqs:
        client.publish(make_obs(seq, **obs_kwargs))
        est = client.wait_for(seq, timeout_s=5.0)
        assert est is not None, client.stats.summary()
        assert est.seq == seq
        out.append(est.wrench)
    return out


def poll_until(client: EstimatorClient, n: int, timeout_s: float = 5.0) -> list[int]:
    seqs: list[int] = []
    deadline = time.monotonic() + timeout_s
    while len(seqs) < n and time.monotonic() < deadline:
        seqs += [e.seq for e in client.poll()]
        client.ping(timeout_s=0.1)  # blocks briefly instead of spinning
    return seqs


def test_one_wrench_per_observation_with_its_seq(clients: list[EstimatorClient]) -> None:
    """Lockstep and a realtime burst both get exactly one estimate per observation, same seq."""
    client = spawn(clients, "zero")
    for wrench in lockstep(client, range(10)):
        np.testing.assert_array_equal(wrench, np.zeros(6))
    for seq in range(10, 30):  # realtime: publish without waiting
        client.publish(make_obs(seq))
    got = sorted(poll_until(client, 20))
    assert got == list(range(10, 30)), client.stats.summary()
    assert client.ping(timeout_s=2.0) is not None  # everything sent before the pong is in
    assert client.poll() == []
    s = client.stats
    assert (s.published, s.received, s.rejected, s.late, s.timeouts) == (30, 30, 0, 0, 0)
    assert len(s.latencies_s) == 30 and min(s.latencies_s) > 0
    assert len(s.compute_times_s) == 30


def test_oracle_echoes_the_true_wrench(clients: list[EstimatorClient]) -> None:
    """`oracle` through the service returns each observation's true wrench unchanged."""
    client = spawn(clients, "oracle")
    truth = np.array([1.5, -2.0, 3.25, 0.01, -0.02, 0.03])
    for seq, wrench in zip(range(5), lockstep(client, range(5), true_wrench=truth), strict=True):
        np.testing.assert_array_equal(wrench, truth, err_msg=f"seq {seq}")


def test_reset_clears_estimator_state(clients: list[EstimatorClient], plugin_env: dict) -> None:
    """After reset() the estimator starts over, and seq may restart at 0."""
    client = spawn(clients, "counter-estimator", env=plugin_env)
    assert [w[0] for w in lockstep(client, range(3))] == [1.0, 2.0, 3.0]
    client.reset()
    assert [w[0] for w in lockstep(client, range(2))] == [1.0, 2.0]


def count_then_kill(client: EstimatorClient) -> int:
    """Three counted estimates, then SIGKILL of the service: the next wait returns None at
    once. Returns the killed pid."""
    assert [w[0] for w in lockstep(client, range(3))] == [1.0, 2.0, 3.0]
    pid = client.pid
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    client.publish(make_obs(3))
    assert client.wait_for(3, timeout_s=10.0) is None
    return pid


def test_killed_service_is_an_outage_and_restart_resets(
    clients: list[EstimatorClient], plugin_env: dict
) -> None:
    """SIGKILL of the service: wait_for returns early as lost; restart() gives a fresh estimator."""
    client = spawn(clients, "counter-estimator", env=plugin_env)
    old_pid = count_then_kill(client)
    assert not client.alive
    s = client.stats
    assert (s.outages, s.lost, s.timeouts) == (1, 1, 0)  # detected as an outage, not a timeout

    client.restart()
    assert client.alive and client.pid != old_pid
    assert [w[0] for w in lockstep(client, range(2))] == [1.0, 2.0]
    assert (client.stats.restarts, client.stats.outages) == (1, 1)


def test_a_restart_takes_over_the_warm_standby_and_starts_the_next(
    clients: list[EstimatorClient], plugin_env: dict
) -> None:
    """With `standby`, a second service runs beside the first (its own run id and port,
    idle); after a SIGKILL, restart() makes it the service (its pid, already running before
    the kill), resets it, and starts another standby; a standby that died meanwhile is
    passed over (the restart starts a service from scratch); close() stops both."""
    client = spawn(clients, "counter-estimator", env=plugin_env, standby=True)
    first = client._spawned.standby
    assert first is not None and first.process.poll() is None
    assert first.keys.run_id != client.run_id and [first.endpoint] != client.endpoints
    old_pid = count_then_kill(client)
    client.restart()
    assert client.pid == first.process.pid and client.run_id == first.keys.run_id
    assert [w[0] for w in lockstep(client, range(2))] == [1.0, 2.0]
    assert (client.stats.restarts, client.stats.standby_takeovers) == (1, 1)
    second = client._spawned.standby
    assert second is not None and second.process.pid not in (old_pid, first.process.pid)

    second.process.kill()  # the standby dies, then the service
    second.process.wait(timeout=10.0)
    os.kill(first.process.pid, signal.SIGKILL)
    client.restart()  # the dead standby is passed over: from scratch
    assert client.pid not in (old_pid, first.process.pid, second.process.pid)
    assert [w[0] for w in lockstep(client, range(2))] == [1.0, 2.0]
    assert (client.stats.restarts, client.stats.standby_takeovers) == (2, 1)
    third = client._spawned.standby
    assert third is not None and third.process.poll() is None
    service = client.process
    client.close()
    assert third.process.returncode is not None and service is not None
    assert service.returncode is not None


def test_hung_estimator_times_out_and_close_still_stops_it(
    clients: list[EstimatorClient], plugin_env: dict
) -> None:
    """A hung update: wait_for times out (counted), the token stays, close() ends the child."""
    client = spawn(clients, "hang-estimator", options={"hang_after": 2}, env=plugin_env)
    lockstep(client, range(2))
    client.publish(make_obs(2))
    assert client.wait_for(2, timeout_s=0.3) is None
    assert client.stats.timeouts == 1 and client.stats.lost == 0
    assert client.alive  # the process and its token are fine; only the estimator hangs
    assert client.ping(timeout_s=0.2) is None  # the worker is stuck behind the hung update
    proc = client.process
    assert proc is not None
    client.close()
    assert proc.returncode is not None


def test_malformed_payloads_are_refused_and_counted_by_service(
    clients: list[EstimatorClient],
) -> None:
    """Garbage, a foreign version and NaN tool data on the obs key each get a REJECTED notice."""
    client = spawn(clients, "zero")
    good = encode_observation(make_obs(0))
    wrong_version = bytearray(good)
    struct.pack_into("<H", wrong_version, 4, 3)
    nan_tool = bytearray(good)
    struct.pack_into("<d", nan_tool, X_TOOL_OFFSET, float("nan"))
    reserved_seq = bytearray(good)  # 2**64 - 1 marks rejections of unreadable messages
    struct.pack_into("<Q", reserved_seq, HEADER_SIZE, UNKNOWN_SEQ)
    bad = [b"not a message", bytes(wrong_version), bytes(nan_tool), bytes(reserved_seq)]

    notices: list[StatusMessage] = []
    with peer_session(client) as intruder:  # holds the run's credentials: it gets this far
        intruder.declare_subscriber(
            client.keys.status, lambda s: notices.append(decode_status(s.payload.to_bytes()))
        )
        pub = intruder.declare_publisher(client.keys.obs)
        # The intruder's routes are in place once it hears the service's token.
        alive = threading.Event()
        intruder.liveliness().declare_subscriber(
            client.keys.alive, lambda s: alive.set(), history=True
        )
        assert alive.wait(5.0)
        for payload in bad:
            pub.put(payload)
        deadline = time.monotonic() + 5.0

        # Both listeners get the notices, each on its own zenoh callback thread.
        def refusals() -> list[StatusMessage]:
            return [n for n in list(notices) if n.kind == StatusKind.REJECTED]

        while (client.stats.service_rejections < 4 or len(refusals()) < 4) and (
            time.monotonic() < deadline
        ):
            client.ping(timeout_s=0.1)  # blocks until the notices are in
    rejected = refusals()
    assert client.stats.service_rejections == 4
    assert [n.rejected_total for n in rejected] == [1, 2, 3, 4]
    assert "bad magic" in rejected[0].text
    assert "protocol version 3, expected 1" in rejected[1].text
    assert "x_tool" in rejected[2].text and rejected[2].token == 0
    assert f"seq {UNKNOWN_SEQ} out of range" in rejected[3].text  # once, it killed the worker
    assert client.stats.received == 0  # nothing was answered
    lockstep(client, range(1))  # and the service still works


class _LosingPublisher:
    """Stands in for zenoh's `drop` congestion control: the put of observation `lose` is lost."""

    def __init__(self, publisher: zenoh.Publisher, lose: int) -> None:
        self.publisher, self.lose = publisher, lose

    def put(self, payload: bytes) -> None:
        if peek_seq(payload) != self.lose:
            self.publisher.put(payload)


def test_an_observation_lost_in_transit_is_counted_as_skipped(
    clients: list[EstimatorClient],
) -> None:
    """A lost observation is given up once a later one is answered: `skipped`, not silence."""
    client = spawn(clients, "zero")
    client._obs_pub = _LosingPublisher(client._obs_pub, lose=3)  # type: ignore[arg-type,assignment]
    for seq in range(8):  # realtime: publish without waiting
        client.publish(make_obs(seq))
    got = sorted(poll_until(client, 7))
    assert got == [0, 1, 2, 4, 5, 6, 7], client.stats.summary()
    s = client.stats
    assert (s.published, s.received, s.skipped, s.rejected, s.late) == (8, 7, 1, 0, 0)
    assert client.wait_for(3, timeout_s=5.0) is None
    assert s.lost == 1 and s.timeouts == 0  # known lost: answered at once, not timed out
    for wrench in lockstep(client, range(8, 11)):  # nothing else is given up afterwards
        np.testing.assert_array_equal(wrench, np.zeros(6))
    assert (s.received, s.skipped) == (10, 1)


def test_nan_wrench_from_service_is_refused_by_client(
    clients: list[EstimatorClient], plugin_env: dict
) -> None:
    """A NaN estimate never reaches the caller: wait_for gives None at once, counted as rejected."""
    client = spawn(clients, "nan-estimator", env=plugin_env)
    client.publish(make_obs(0))
    assert client.wait_for(0, timeout_s=5.0) is None
    s = client.stats
    assert (s.rejected, s.received, s.lost, s.timeouts) == (1, 0, 1, 0)
    assert "non-finite" in s.last_rejection
    client.publish(make_obs(1))
    time_limit = time.monotonic() + 5.0
    while client.stats.rejected < 2 and time.monotonic() < time_limit:
        client.ping(timeout_s=0.1)
    assert client.poll() == []  # realtime path refuses it too


class Router(NamedTuple):
    session: zenoh.Session
    endpoint: str


@pytest.fixture
def router() -> Iterator[Router]:
    """A zenoh router on a free loopback port (in this process), standing in for `zenohd`."""
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    session = zenoh.open(session_config(listen=[endpoint], mode="router"))
    yield Router(session, endpoint)
    session.close()


def serve_via(endpoint: str, estimator: str, run_id: str) -> subprocess.Popen[str]:
    """`estimator serve --connect ENDPOINT`, as on a GPU host; returns once it is ready."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "estimator.cli", "serve", "--estimator", estimator]
        + ["--connect", endpoint, "--run-id", run_id],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line.startswith(READY_MARKER), line
    return proc


def test_two_runs_on_one_router_do_not_hear_each_other(
    router: Router, clients: list[EstimatorClient]
) -> None:
    """Two services and two clients on one zenoh router: each run answers only its own run id."""
    services = [serve_via(router.endpoint, "zero", "a"), serve_via(router.endpoint, "oracle", "b")]
    try:
        deadline = time.monotonic() + 5.0
        while len(list(router.session.liveliness().get("haptic_rcnn_teleop/*/alive"))) < 2:
            assert time.monotonic() < deadline, "the router never saw both tokens"
        with pytest.raises(ServiceUnavailableError, match="several estimator services"):
            EstimatorClient.connect(router.endpoint, timeout_s=5.0)  # no run id: ambiguous, refused
        ca = EstimatorClient.connect(router.endpoint, run_id="a", timeout_s=5.0)
        clients.append(ca)
        cb = EstimatorClient.connect(router.endpoint, run_id="b", timeout_s=5.0)
        clients.append(cb)
        truth = np.arange(1.0, 7.0)
        for seq in range(5):  # same seqs on both runs at once
            ca.publish(make_obs(seq, true_wrench=truth))
            cb.publish(make_obs(seq, true_wrench=truth))
            ea, eb = ca.wait_for(seq, 5.0), cb.wait_for(seq, 5.0)
            assert ea is not None and eb is not None
            np.testing.assert_array_equal(ea.wrench, np.zeros(6))  # zero answered run a
            np.testing.assert_array_equal(eb.wrench, truth)  # oracle answered run b
        assert ca.ping(2.0) is not None and cb.ping(2.0) is not None
        for c in (ca, cb):
            s = c.stats
            assert (s.received, s.rejected, s.late, len(c.poll())) == (5, 0, 0, 0)
    finally:
        for proc in services:
            proc.terminate()
            proc.wait(timeout=10)


def test_a_service_serves_one_client_and_says_what_it_hosts(
    router: Router, clients: list[EstimatorClient]
) -> None:
    """A second client of a service in use is refused, naming the service; once the first
    has closed, it connects. `hosted()` names the estimator the service runs."""
    service = serve_via(router.endpoint, "oracle", "c")
    try:
        first = EstimatorClient.connect(router.endpoint, run_id="c", timeout_s=5.0)
        clients.append(first)
        hosted = first.hosted()
        assert hosted is not None and hosted["estimator"] == "oracle"
        assert hosted["pid"] == service.pid
        with pytest.raises(ServiceUnavailableError, match="already serves another client"):
            EstimatorClient.connect(router.endpoint, run_id="c", timeout_s=5.0)
        first.close()
        deadline = time.monotonic() + 5.0
        while True:  # the first client's token takes a moment to go
            try:
                second = EstimatorClient.connect(router.endpoint, run_id="c", timeout_s=5.0)
                break
            except ServiceUnavailableError:
                assert time.monotonic() < deadline, "the closed client's claim never went"
                time.sleep(0.05)
        clients.append(second)
        truth = np.arange(1.0, 7.0)
        second.publish(make_obs(0, true_wrench=truth))
        answer = second.wait_for(0, 5.0)
        assert answer is not None and np.array_equal(answer.wrench, truth)
    finally:
        service.terminate()
        service.wait(timeout=10)


def test_a_service_whose_starter_is_gone_before_it_is_ready_exits() -> None:
    """The ready line written into a pipe nobody reads any more (the parent was killed while
    the service started) ends the service: its session is closed and it exits by itself
    (it used to hang for ever in zenoh's threads)."""
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    argv = [sys.executable, "-m", "estimator.cli", "serve", "--estimator", "zero"]
    proc = subprocess.Popen([*argv, "--listen", endpoint], stdout=subprocess.PIPE)
    assert proc.stdout is not None
    proc.stdout.close()  # the reader is gone before the ready line
    try:
        assert proc.wait(timeout=60) == 141
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_spawned_runs_get_distinct_run_ids(clients: list[EstimatorClient]) -> None:
    """Two runs spawned at once on one host get their own run id and port."""
    a, b = spawn(clients, "zero"), spawn(clients, "zero")
    assert a.run_id != b.run_id and a.endpoints != b.endpoints
    lockstep(a, range(2))
    lockstep(b, range(2))


@pytest.mark.skipif(not Path("/proc/self/net/tcp").exists(), reason="needs Linux /proc")
def test_spawned_service_listens_on_loopback_only(clients: list[EstimatorClient]) -> None:
    """The child listens on one TCP socket, 127.0.0.1, and opens no UDP (no multicast scouting);
    the client side listens on nothing at all."""
    ours_before = listening_sockets(os.getpid())
    client = spawn(clients, "zero")
    assert client.pid is not None
    sockets = listening_sockets(client.pid)
    port = int(client.endpoints[0].rsplit(":", 1)[1])
    assert sockets == [("tcp", f"0100007F:{port:04X}")], sockets  # 127.0.0.1, little-endian hex
    assert listening_sockets(os.getpid()) == ours_before


def test_unknown_estimator_fails_fast_with_the_childs_message() -> None:
    """Spawning an unknown name raises at once with the available names, leaving no child."""
    with pytest.raises(ServiceUnavailableError, match="unknown estimator 'nope'.*oracle.*zero"):
        EstimatorClient.spawn("nope", start_timeout_s=20.0)


def test_child_exits_when_its_parent_is_killed(tmp_path: Path) -> None:
    """A service whose spawning process dies by SIGKILL (no atexit) stops by itself."""
    script = tmp_path / "parent.py"
    script.write_text(
        "import sys, time\n"
        "from estimator.transport.client import EstimatorClient\n"
        "c = EstimatorClient.spawn('zero')\n"
        "print(c.pid, flush=True)\n"
        "time.sleep(60)\n"
    )
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout is not None
        child_pid = int(parent.stdout.readline())
    finally:
        parent.kill()
        parent.wait(timeout=10)
    deadline = time.monotonic() + 10.0
    while _pid_running(child_pid) and time.monotonic() < deadline:
        time.sleep(0.05)  # waiting on another process, bounded
    assert not _pid_running(child_pid)


def test_exit_without_close_stops_the_child(tmp_path: Path) -> None:
    """A program that forgets close() still exits promptly, and its service is already gone."""
    script = tmp_path / "forgetful.py"
    script.write_text(
        "from estimator.transport.client import EstimatorClient\n"
        "c = EstimatorClient.spawn('zero')\n"
        "print(c.pid, flush=True)\n"
    )
    # Hangs (until the timeout) if zenoh's callback threads block exit before the cleanup runs.
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=20)
    assert out.returncode == 0, out.stderr
    assert not _pid_running(int(out.stdout))


def _pid_running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")
