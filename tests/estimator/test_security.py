"""Who may talk to an estimator service: per-run credentials, access rules, mutual TLS, and
the size of what it accepts. Each attack a third party tried on loopback (issue 30) is
tried here against real `estimator serve` children and must fail."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from estimator.base import InputNeeds
from estimator.exceptions import ServiceUnavailableError
from estimator.observation import Observation, WrenchEstimate
from estimator.transport.certificates import make_certificates
from estimator.transport.client import EstimatorClient
from estimator.transport.limits import backlog_bytes, max_observation_bytes
from estimator.transport.protocol import (
    MAX_JOINTS,
    READY_MARKER,
    ControlCommand,
    Keys,
    StatusKind,
    decode_status,
    encode_control,
    encode_observation,
    encode_status,
    encode_wrench,
)
from estimator.transport.security import (
    Credentials,
    Security,
    SecurityError,
    TlsFiles,
    access_rules,
    apply_client,
    read_credentials,
    write_credentials,
)
from estimator.transport.session import endpoint_problem, free_loopback_port, session_config
from tests.peers import peer_session

WAIT_S = 5.0


def obs(seq: int, frames: int = 0, side: int = 16, joints: int = 7) -> Observation:
    return Observation(
        seq=seq,
        sim_time_s=seq * 0.02,
        wall_time_s=time.time(),
        frames=[np.full((side, side, 3), 7, np.uint8) for _ in range(frames)],
        x_tool=np.array([0.1, 0.0, 0.2, 0.0, 0.0, 1.0, 0.0, 1.0]),
        q=np.zeros(joints),
        dq=np.zeros(joints),
        tau=np.zeros(joints),
        true_wrench=np.array([1.0, 2.0, 3.0, 0.0, 0.0, 0.0]),
    )


@pytest.fixture
def client() -> Iterator[EstimatorClient]:
    """A spawned `oracle` service: it answers each observation with its true wrench."""
    c = EstimatorClient.spawn("oracle", start_timeout_s=20.0)
    yield c
    c.close()


def stranger(endpoints: list[str], creds: Credentials | None = None) -> zenoh.Session:
    """A session of another local process: no credentials, or `creds`."""
    conf = session_config(connect=endpoints)
    if creds is not None:
        apply_client(conf, Security(credentials=creds))
    return zenoh.open(conf)


def refused(client: EstimatorClient, n: int) -> bool:
    """True once the client has heard `n` rejections (a PING first: the notices of what was
    sent before it have arrived when its PONG has)."""
    return client.ping(0.5) is not None and client.stats.service_rejections >= n


def wait_until(cond: object, timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():  # type: ignore[operator]
            return True
        time.sleep(0.01)
    return False


# --------------------------------------------------------------------------- credentials files


def test_credentials_file_round_trip_and_refusals(tmp_path: Path) -> None:
    creds = Credentials.generate()
    path = write_credentials(tmp_path / "c", creds)
    assert os.stat(path).st_mode & 0o777 == 0o600
    assert read_credentials(path) == creds
    assert creds.password not in repr(creds)
    with pytest.raises(SecurityError, match="never overwritten"):
        write_credentials(path, creds)
    os.chmod(path, 0o644)
    with pytest.raises(SecurityError, match=r"readable or writable by others \(mode 0644\)"):
        read_credentials(path)
    for text, why in [
        ("", "found 0 lines"),
        ("a:b\nc:d\n", "found 2 lines"),
        ("nopassword\n", "no ':'"),
        ("bad user:pw\n", "user 'bad user'"),
    ]:
        p = tmp_path / f"bad{len(why)}"
        p.write_text(text)
        os.chmod(p, 0o600)
        with pytest.raises(SecurityError, match=why):
            read_credentials(p)
    with pytest.raises(SecurityError, match="no such credentials file"):
        read_credentials(tmp_path / "missing")


def test_access_rules_allow_the_client_only_its_part() -> None:
    keys = Keys("p", "run1")
    rules = access_rules(keys, Security(credentials=Credentials("u", "pw")))
    assert rules["default_permission"] == "deny"
    by_id = {r["id"]: r for r in rules["rules"]}
    assert by_id["client-publishes"]["key_exprs"] == ["p/run1/obs", "p/run1/control"]
    assert by_id["client-publishes"]["flows"] == ["ingress"]
    assert by_id["client-token"]["key_exprs"] == ["p/run1/client/*"]
    # no ingress rule lets anything be published on the service's keys
    for r in rules["rules"]:
        if "ingress" in r["flows"] and "put" in r["messages"]:
            assert not {"p/run1/wrench", "p/run1/status", "p/run1/**"} & set(r["key_exprs"])
    assert rules["subjects"] == [{"id": "client", "usernames": ["u"]}]


def test_endpoint_rules() -> None:
    assert endpoint_problem("tcp/127.0.0.1:7447", tls=False) is None
    with pytest.raises(ValueError, match="ABSOLUTE_PATH"):
        endpoint_problem("unixsock-stream/tmp/x.sock", tls=False)  # a relative path
    assert endpoint_problem("unixsock-stream//tmp/x.sock", tls=False) is None
    assert "beyond loopback" in (endpoint_problem("tcp/0.0.0.0:7447", tls=False) or "")
    assert "beyond loopback" in (endpoint_problem("tcp/10.1.2.3:7447", tls=False) or "")
    assert "needs a certificate set" in (endpoint_problem("tls/10.1.2.3:7447", tls=False) or "")
    assert endpoint_problem("tls/10.1.2.3:7447", tls=True) is None
    assert "must be tls" in (endpoint_problem("tcp/127.0.0.1:7447", tls=True) or "")
    assert "not offered" in (endpoint_problem("udp/127.0.0.1:7447", tls=False) or "")


# --------------------------------------------------------------------------- loopback attacks


def test_a_spawned_service_refuses_sessions_without_its_credentials(
    client: EstimatorClient,
) -> None:
    """The third party's way in, a session to the port `ss` shows, is closed: with no
    credentials or wrong ones, zenoh refuses the session, so nothing can be subscribed,
    published, queried or announced."""
    for creds in (None, Credentials(client.security.credentials.user, "wrong")):  # type: ignore[union-attr]
        with pytest.raises(zenoh.ZError):
            stranger(client.endpoints, creds)
    # and the run goes on
    client.publish(obs(0))
    est = client.wait_for(0, WAIT_S)
    assert est is not None and est.wrench[2] == 3.0


def test_a_peer_with_the_credentials_cannot_spoof_the_service(client: EstimatorClient) -> None:
    """Even a session holding the run's credentials cannot make the client hear a wrench, a
    status 'shutdown' or an `alive` token that the service did not send: the access rules
    drop them at the service. What the client hears is only the service's own answers."""
    heard: list[str] = []
    keys = client.keys
    assert client._session is not None
    client._session.declare_subscriber(keys.wrench, lambda s: heard.append("wrench"))
    client._session.declare_subscriber(keys.status, lambda s: heard.append("status"))
    tokens: list[str] = []
    client._session.liveliness().declare_subscriber(
        keys.alive, lambda s: tokens.append(str(s.kind)), history=False
    )
    with peer_session(client) as peer:
        peer.put(keys.wrench, encode_wrench(WrenchEstimate(0, np.full(6, 9.0), 0.0, 0.0), 0.0))
        peer.put(keys.status, encode_status(StatusKind.SHUTDOWN, 0, 0, time.time(), "fake"))
        token = peer.liveliness().declare_token(keys.alive)
        # a control PING from the same peer is allowed and answered: the routes are up
        peer.put(keys.control, encode_control(ControlCommand.PING, 77, time.time()))
        assert wait_until(lambda: "status" in heard)  # the PONG
        client.publish(obs(1))
        assert client.wait_for(1, WAIT_S) is not None
        token.undeclare()
    assert heard.count("wrench") == 1  # the answer to obs 1, not the forged one
    assert heard.count("status") == 1  # the PONG, not the forged shutdown
    assert tokens == []  # the forged token never reached the client
    assert client.alive and client.stats.rejected == 0


def test_a_second_client_cannot_take_over_a_run(client: EstimatorClient) -> None:
    """A second process cannot reset the estimator or feed it observations mid-run: it
    cannot open a session, so the run's estimates stay its own."""
    with pytest.raises(ServiceUnavailableError, match="credentials"):
        EstimatorClient.connect(client.endpoints, run_id=client.run_id, timeout_s=2.0)
    client.publish(obs(0))
    assert client.wait_for(0, WAIT_S) is not None


def test_credentials_of_a_spawned_service_are_private_and_removed(tmp_path: Path) -> None:
    c = EstimatorClient.spawn("zero", start_timeout_s=20.0)
    try:
        folder = c._private
        assert folder is not None and folder.is_dir()
        assert os.stat(folder).st_mode & 0o777 == 0o700
        (f,) = list(folder.iterdir())
        assert os.stat(f).st_mode & 0o777 == 0o600
        assert c.security.credentials is not None
        assert c.security.credentials.password not in " ".join(c._spawned.command)  # type: ignore[union-attr]
    finally:
        c.close()
    assert not folder.exists()


def serve(args: list[str], env: dict[str, str] | None = None) -> tuple[subprocess.Popen[str], dict]:
    """Start `estimator serve ARGS`; returns it and its ready line's JSON."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "estimator.cli", "serve", *args],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    assert proc.stdout is not None
    lines = []
    for line in proc.stdout:
        if line.startswith(READY_MARKER):
            return proc, json.loads(line[len(READY_MARKER) :])
        lines.append(line)
    proc.wait(10)
    raise AssertionError("".join(lines))


def stop(proc: subprocess.Popen[str]) -> None:
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)


def test_serve_alone_makes_credentials_names_them_and_removes_them() -> None:
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    proc, ready = serve(["--estimator", "oracle", "--listen", endpoint])
    try:
        path = Path(ready["credentials"])
        assert path.is_file() and os.stat(path).st_mode & 0o777 == 0o600
        with EstimatorClient.connect(endpoint, credentials=path, timeout_s=10) as c:
            c.publish(obs(0))
            assert c.wait_for(0, WAIT_S) is not None
    finally:
        stop(proc)
    assert not path.exists() and not path.parent.exists()


@pytest.mark.parametrize(
    "args, why",
    [
        (["--listen", "tcp/0.0.0.0:0"], "beyond loopback"),
        (["--listen", "tcp/10.9.8.7:7447"], "beyond loopback"),
        (["--listen", "tls/127.0.0.1:0"], "needs a certificate set"),
        (["--connect", "tcp/10.9.8.7:7447"], "beyond loopback"),
        (["--tls", "/nonexistent", "--listen", "tls/127.0.0.1:0"], "no ca.pem"),
    ],
)
def test_serve_refuses_to_listen_beyond_loopback_without_tls(args: list[str], why: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "estimator.cli", "serve", "--estimator", "zero", *args],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2, proc.stderr
    assert why in proc.stderr


# --------------------------------------------------------------------------- mutual TLS


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Two certificate sets for 127.0.0.1: the run's, and a foreign CA's."""
    ours = tmp_path_factory.mktemp("certs") / "ours"
    other = tmp_path_factory.mktemp("certs") / "other"
    make_certificates(ours, ["127.0.0.1"])
    make_certificates(other, ["127.0.0.1"])
    return ours, other


def test_certificates_are_made_private_and_never_overwritten(certs: tuple[Path, Path]) -> None:
    ours, _ = certs
    assert os.stat(ours / "service.key").st_mode & 0o777 == 0o600
    assert TlsFiles.from_dir(ours, "client").cert == ours / "client.pem"
    with pytest.raises(SecurityError, match="exist already"):
        make_certificates(ours, ["127.0.0.1"])
    with pytest.raises(SecurityError, match="at least one host"):
        make_certificates(ours / "x", [])


def test_tls_service_refuses_clients_without_its_certificate(certs: tuple[Path, Path]) -> None:
    """Over tls/: a client with no certificate, or one of another CA, cannot open a session;
    one with the set's client certificate gets estimates."""
    ours, other = certs
    endpoint = f"tls/127.0.0.1:{free_loopback_port()}"
    proc, ready = serve(["--estimator", "oracle", "--tls", str(ours), "--listen", endpoint])
    try:
        assert ready["tls"] is True and ready["credentials"] is None
        no_cert = session_config(connect=[endpoint])
        no_cert.insert_json5(
            "transport/link/tls", json.dumps({"root_ca_certificate": str(ours / "ca.pem")})
        )
        with pytest.raises(zenoh.ZError):
            zenoh.open(no_cert)
        with pytest.raises(ServiceUnavailableError):
            EstimatorClient.connect(endpoint, tls=other, timeout_s=2.0)
        with EstimatorClient.connect(endpoint, tls=ours, timeout_s=10) as c:
            c.publish(obs(0))
            est = c.wait_for(0, WAIT_S)
            assert est is not None and est.wrench[2] == 3.0
    finally:
        stop(proc)


def test_push_over_tls_gives_the_lockstep_results_of_a_spawned_service(
    certs: tuple[Path, Path], tmp_path: Path
) -> None:
    """The push scenario (shortened) through a service on tls/ loopback, and through a
    spawned one: the same report, transparency and stability to the last digit."""
    from teleop.session import RunRequest, run_scenario

    ours, _ = certs
    endpoint = f"tls/127.0.0.1:{free_loopback_port()}"
    proc, _ = serve(["--estimator", "oracle", "--tls", str(ours), "--listen", endpoint])
    common = dict(scenario="scenarios/push.toml", estimator="oracle", progress=False)
    sets = ["duration_s=1.5"]
    try:
        remote = run_scenario(
            RunRequest(out=tmp_path / "tls", endpoint=endpoint, tls=str(ours), overrides=sets,
                       **common)  # type: ignore[arg-type]
        )  # fmt: skip
    finally:
        stop(proc)
    local = run_scenario(RunRequest(out=tmp_path / "spawned", overrides=sets, **common))  # type: ignore[arg-type]
    assert remote["estimator"]["endpoint"] == endpoint
    assert remote["estimator"]["security"] == {
        "credentials": None,
        "tls": True,
        "client_cn": "teleop-client",
    }
    assert local["estimator"]["security"]["credentials"] == "teleop-client"
    for section in ("transparency", "stability", "ground_truth"):
        assert remote[section] == local[section], section
    assert remote["estimation"]["rmse"] == local["estimation"]["rmse"]


# --------------------------------------------------------------------------- bounded messages


def test_max_observation_bytes_is_what_the_needs_allow() -> None:
    """The bound is the size of the largest observation the estimator can use: an encoded
    observation at the bound fits it exactly."""
    needs = InputNeeds(cameras=(0,), max_frame_px=32 * 32, joints=7)
    at_bound = obs(0, frames=1, side=32, joints=7)
    at_bound.task = "t" * 4096
    assert len(encode_observation(at_bound)) == max_observation_bytes(needs)
    none = InputNeeds(cameras=(), max_frame_px=0, tool=True, joints=None)
    big_arm = obs(0, joints=MAX_JOINTS)
    big_arm.task = "t" * 4096
    assert len(encode_observation(big_arm)) == max_observation_bytes(none)
    assert backlog_bytes(max_observation_bytes(none)) == 2**20
    assert backlog_bytes(10 * 2**20) == 80 * 2**20


@pytest.mark.parametrize("congestion", ["drop", "block"])
def test_oversized_observations_are_refused_with_a_notice_and_counted(
    client: EstimatorClient, congestion: str
) -> None:
    """`oracle` reads no frames: an observation carrying a 1 MB frame exceeds what it can
    use and is refused with a notice naming the bound, counted by both sides, whichever
    congestion control the sender chose; a normal one right after is answered."""
    info = client.hosted()
    assert info is not None
    limit = info["max_observation_bytes"]
    assert info["input_needs"]["n_frames"] == 0 and limit < 10_000
    cc = zenoh.CongestionControl.DROP if congestion == "drop" else zenoh.CongestionControl.BLOCK
    big = encode_observation(obs(5, frames=1, side=600))
    assert len(big) > limit
    notices: list[str] = []
    with peer_session(client) as peer:
        peer.declare_subscriber(
            client.keys.status, lambda s: notices.append(decode_status(s.payload.to_bytes()).text)
        )
        pub = peer.declare_publisher(client.keys.obs, congestion_control=cc)
        for _ in range(3):
            pub.put(big)
        assert wait_until(
            lambda: client.ping(0.2) is not None and client.stats.service_rejections >= 3
        )
    assert client.stats.service_rejections == 3
    assert f"observation of {len(big)} bytes refused: this service accepts at most {limit}" in (
        client.stats.last_rejection or ""
    ) or any(f"at most {limit}" in n for n in notices)
    client.publish(obs(6))
    assert client.wait_for(6, WAIT_S) is not None


def test_the_client_sends_only_the_frames_the_estimator_reads(client: EstimatorClient) -> None:
    """A loop with a camera sends frames; `oracle` reads none, so none go on the wire and
    the observation fits the service's bound."""
    assert client.input_needs is not None and client.input_needs["n_frames"] == 0
    client.publish(obs(0, frames=2, side=224))
    assert client.wait_for(0, WAIT_S) is not None
    assert client.stats.service_rejections == 0


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def test_a_flood_of_huge_observations_does_not_grow_the_service(client: EstimatorClient) -> None:
    """Two floods of 40 observations of 7.7 MB (600 MB in all) sent as fast as zenoh takes
    them: each is refused before it is copied. The service's resident memory grows once, by
    the buffers zenoh reassembles messages in (measured: 21 MB, under four messages), and not
    again: what it holds does not grow with what it is sent."""
    assert client.pid is not None
    big = encode_observation(obs(0, frames=1, side=1600))
    rss = [rss_kb(client.pid)]
    with peer_session(client) as peer:
        block = zenoh.CongestionControl.BLOCK
        pub = peer.declare_publisher(client.keys.obs, congestion_control=block)
        for flood in (1, 2):
            for _ in range(40):
                pub.put(big)
            assert wait_until(lambda: refused(client, 40 * flood), 60)  # noqa: B023
            rss.append(rss_kb(client.pid))
    first, second = (rss[1] - rss[0]) * 1024, (rss[2] - rss[1]) * 1024
    assert first < 4 * len(big), rss
    assert second < len(big) / 4, rss
