"""Faults across the estimator boundary, with real `estimator serve` processes in the loop.

Each test runs the push scenario for 0.6-0.8 s of simulated time through `TeleopLoop` (with a
test hook around the link, `HookedLink`: runner.py is unchanged) or through `teleop run`
(`teleop.cli.main`), against a spawned or separately started service on loopback. The
misbehaving estimators come from the test plugin package (tests/estimator/plugin_fixture,
registered through tests/plugin_env.py).
Every wait is bounded; no test sleeps to let time pass.

The fault tests switch the passivity controller off: its damping (-alpha v_m) is added to the
displayed force after the fade and is not part of what the fade bounds, so with it on, the
display during an outage is the damping of the master's motion, not the faded estimate.
"""

from __future__ import annotations

import json
import math
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from estimator.base import Estimator
from estimator.observation import Observation, WrenchEstimate
from estimator.transport.client import ClientStats, EstimatorClient, ServiceUnavailableError
from estimator.transport.protocol import (
    HEADER_SIZE,
    READY_MARKER,
    encode_observation,
    encode_wrench,
)
from estimator.transport.session import free_loopback_port
from teleop.cli import main as teleop_main
from teleop.estimator_link import InProcessLink, Supervisor
from teleop.report import build_report, write_report
from teleop.runner import RunLog, TeleopLoop
from teleop.scenario import Scenario, load_scenario
from teleop.session import open_link
from tests.peers import peer_session, spawn_without_access_control
from tests.plugin_env import listening_sockets

ROOT = Path(__file__).resolve().parents[2]
PUSH = ROOT / "scenarios" / "push.toml"
NO_PC = "feedback.passivity.enabled=false"
X_TOOL_OFFSET = HEADER_SIZE + 32  # docs/protocol.md: first float of the observation body


@pytest.fixture
def plugins(plugin_env: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> None:
    """This process and the children it spawns see the test plugin estimators, so the loop
    starts them exactly as `teleop run` would (`teleop.session.open_link`)."""
    from estimator import registry

    registry.available()  # built-ins into the real registry; the plugins go into a copy
    monkeypatch.setenv("PYTHONPATH", plugin_env["PYTHONPATH"])
    for path in reversed(plugin_env["PYTHONPATH"].split(os.pathsep)[:2]):
        monkeypatch.syspath_prepend(path)
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    # Load them now, before loops start in threads.
    assert "counter-estimator" in registry.available()
    registry.factory("counter-estimator")


class HookedLink:
    """The loop's link with test actions at given simulated times.

    Each action runs once, on the loop's thread, just before the first observation at or
    after its time is published (so a SIGKILL lands between two camera frames, at a known
    simulated time). Everything else is the spawned `EstimatorClient`.
    """

    def __init__(self, client: Any, actions: list[tuple[float, Callable[[Any], None]]]) -> None:
        self.client = client
        self._actions = sorted(actions, key=lambda a: a[0])
        self.fired_at_s: list[float] = []
        self.fired_pids: list[int | None] = []  # the service's pid when each action ran

    def __getattr__(self, name: str) -> Any:
        return getattr(self.client, name)

    def publish(self, obs: Observation) -> None:
        while self._actions and obs.sim_time_s >= self._actions[0][0] - 1e-9:
            _, action = self._actions.pop(0)
            self.fired_pids.append(self.client.pid)
            action(self.client)
            self.fired_at_s.append(obs.sim_time_s)
        self.client.publish(obs)


def sigkill(client: EstimatorClient) -> None:
    """SIGKILL the service and reap it (so the client sees it dead at its next look)."""
    assert client.process is not None
    os.kill(client.process.pid, signal.SIGKILL)
    client.process.wait(timeout=10)


def run_loop(
    out: Path,
    overrides: list[str],
    actions: list[tuple[float, Callable[[Any], None]]] | None = None,
) -> tuple[Scenario, RunLog, dict[str, Any], HookedLink]:
    """Spawn the scenario's estimator, run the loop, write and read back report.json."""
    scn = load_scenario(PUSH, overrides)
    client, info = open_link(scn)
    link = HookedLink(client, actions or [])
    try:
        loop = TeleopLoop(scn, link, seed=scn.seed, progress=False)
    except BaseException:
        client.close()
        raise
    try:
        log = loop.run()
    finally:
        loop.close()
    out.mkdir(parents=True, exist_ok=True)
    write_report(
        out, build_report(scn, log, estimator_info=info, clock=scn.clock.kind, seed=scn.seed)
    )
    return scn, log, json.loads((out / "report.json").read_text()), link


def check_fade_and_resume(
    scn: Scenario, log: RunLog, t_fault: float, t_resume: float
) -> dict[str, float]:
    """The display holds, fades to zero within fade_time_s at a bounded rate, stays at zero
    and comes back after the resumption; returns the measured timeline [s]."""
    fb, dt = scn.feedback, log.dt_s
    f = np.linalg.norm(log.f_display_N, axis=1)
    assert np.all(np.isfinite(log.f_display_N))
    answered = np.all(np.isfinite(log.obs_wrench_est), axis=1)
    # the last estimate applied before the fault: its frame's time plus the lockstep latency
    # (timing.latency_model: one camera frame by default)
    latency_s = log.latency_model.get("applied_after_ms", 0.0) * 1e-3
    t_last = float(log.obs_t_s[answered & (log.obs_t_s < t_fault)].max()) + latency_s
    k_fault, k_resume = round(t_fault / dt), round(t_resume / dt)
    k_zero = k_fault + int(np.argmax(f[k_fault:] <= 1e-12))
    assert f[k_zero] <= 1e-12 and k_zero < k_resume, "the display never reached zero"
    # start of the fade: the first tick the display fell below what it held at the fault
    k_start = k_fault + int(np.argmax(f[k_fault:] < f[k_fault] * (1 - 1e-6)))
    timeline = {
        "last_estimate": t_last,
        "fault": t_fault,
        "fade_start": k_start * dt,
        "zero": k_zero * dt,
        "resume": t_resume,
    }
    # held until fade_after_s of silence, then to zero within fade_time_s
    assert f[k_fault] > 0.5
    assert k_start * dt >= t_last + fb.fade_after_s - 1e-9, timeline
    assert (k_zero - k_start) * dt <= fb.fade_time_s + 1e-9, timeline
    assert k_zero * dt <= t_last + fb.fade_after_s + fb.fade_time_s + dt + 1e-9, timeline
    # bounded rate: the rate limit, and the raised cosine's slope pi / (2 fade_time_s)
    step = np.linalg.norm(np.diff(log.f_display_N[k_fault : k_zero + 1], axis=0), axis=1)
    assert step.max() <= fb.rate_limit_N_per_s * dt * (1 + 1e-9)
    assert step.max() <= f[k_fault] * math.pi / 2 * dt / fb.fade_time_s * 1.01 + 1e-6
    # nothing is displayed until the service is back, then feedback returns
    assert np.all(f[k_zero : k_resume + 1] <= 1e-12)
    k_back = round((t_resume + latency_s + fb.fade_time_s) / dt) + 1
    assert f[k_back] > 0.5, (timeline, log.supervisor, log.link_stats)
    assert np.all(answered[log.obs_t_s >= t_resume][:5]), (log.supervisor, log.link_stats)
    return timeline


# --------------------------------------------------------------------------- 1, 2: kill, hang


@pytest.mark.parametrize("standby", [False, True])
def test_killed_service_fades_restarts_and_replays(
    tmp_path: Path, plugins: None, standby: bool
) -> None:
    """SIGKILL of the estimator process at t = 0.3 s: the force fades to zero within
    fade_time_s, the loop runs on, the service is respawned (with `estimator.standby`: the
    warm standby takes over), reset and fed the episode so far (the counter goes on from
    where a fault-free run would be: Fx = seq + 1 throughout, the observations of the outage
    included), feedback comes back, and report.json counts the outage, the restart, the
    takeover and the replay."""
    t_kill = 0.3
    scn, log, report, link = run_loop(
        tmp_path,
        [
            'estimator.name="counter-estimator"',
            "duration_s=0.8",
            NO_PC,
            f"estimator.standby={str(standby).lower()}",
        ],
        [(t_kill, sigkill)],
    )
    assert link.fired_at_s == [t_kill]
    assert len(log.t_s) == 800  # the loop ran every tick
    faults = report["faults"]
    assert faults["estimator_outages"] >= 1 and faults["estimator_restarts"] >= 1
    assert faults["outage_times_s"][0] == pytest.approx(t_kill)
    t_resume = faults["resume_times_s"][0]
    assert t_resume == pytest.approx(t_kill + 0.2)  # Supervisor.restart_after_s
    timeline = check_fade_and_resume(scn, log, t_kill, t_resume)
    print("kill timeline [s]:", timeline)
    fx = log.obs_wrench_est[:, 0]
    before = fx[log.obs_t_s < t_kill]
    resumed = np.flatnonzero(log.obs_t_s >= t_resume)
    np.testing.assert_array_equal(before, np.arange(1, len(before) + 1))
    np.testing.assert_array_equal(fx[resumed], resumed + 1)  # replayed: as if never killed
    assert faults["replayed_observations"] == resumed[0]  # seq 0 .. the one before resuming
    assert faults["cold_restarts"] == 0 and faults["gave_up_at_s"] is None
    assert faults["standby_takeovers"] == int(standby)
    assert link.fired_pids and report["estimator"]["first_pid"] == link.fired_pids[0]
    assert report["estimator"]["pid"] not in (None, link.fired_pids[0])  # the new process
    assert report["link"]["restarts"] >= 1


def test_hung_estimator_times_out_fades_and_restarts(tmp_path: Path, plugins: None) -> None:
    """hang-estimator answers 15 frames with Fx = 4 N, then blocks: the lockstep wait runs
    out (estimate_timeout_s = 1 s of wall time: short, yet long enough for a healthy answer on
    a loaded host), and the same fade, restart and resumption follow."""
    scn, log, report, _ = run_loop(
        tmp_path,
        [
            'estimator.name="hang-estimator"',
            "estimator.options={hang_after = 15, fx = 4.0}",
            "clock.estimate_timeout_s=1.0",
            "duration_s=0.8",
            NO_PC,
        ],
    )
    faults = report["faults"]
    t_hang = 15 * 0.02  # observation 15 is the first unanswered one
    assert faults["outage_times_s"][0] == pytest.approx(t_hang)
    assert faults["estimate_timeouts"] >= 1 and faults["estimator_restarts"] >= 1
    assert "within 1 s" in faults["outage_reasons"][0]
    assert "replay" in faults["last_error"]
    timeline = check_fade_and_resume(scn, log, t_hang, faults["resume_times_s"][0])
    print("hang timeline [s]:", timeline)
    est = log.obs_wrench_est[np.all(np.isfinite(log.obs_wrench_est), axis=1)]
    np.testing.assert_array_equal(est, np.tile([4.0, 0, 0, 0, 0, 0], (len(est), 1)))
    # the replay fed the new estimator the same 15 frames and it hung again: so it was
    # restarted once more and resumed cold, from a reset state
    assert faults["cold_restarts"] == 1 and faults["replayed_observations"] == 15


# --------------------------------------------------------------------------- 3: refused messages


def _obs(seq: int) -> Observation:
    return Observation(
        seq=seq,
        sim_time_s=0.0,
        wall_time_s=time.time(),
        frames=[np.zeros((16, 16, 3), np.uint8)],
        x_tool=np.array([0.5, 0, 0.1, 0, 0, -1.0, 0, 1.0]),
        q=np.zeros(7),
        dq=np.zeros(7),
        tau=np.zeros(7),
        true_wrench=np.zeros(6),
    )


def forged_observations(seq: int) -> list[bytes]:
    """Observations the service must refuse: version, truncation, frame shape, NaN, Inf."""
    good = encode_observation(_obs(seq))
    version = bytearray(good)
    struct.pack_into("<H", version, 4, 2)
    shape = bytearray(good)  # frame header (12 bytes) just before the 16x16x3 pixels
    struct.pack_into("<H", shape, len(good) - 16 * 16 * 3 - 12 + 2, 17)  # height 17
    nan = bytearray(good)
    struct.pack_into("<d", nan, X_TOOL_OFFSET, math.nan)
    inf = bytearray(good)
    struct.pack_into("<d", inf, X_TOOL_OFFSET + 8 * 8, math.inf)  # true_wrench[0]
    return [bytes(version), good[:-5], bytes(shape), bytes(nan), bytes(inf), b"garbage"]


def forged_wrenches(seq: int) -> list[bytes]:
    """Wrench messages the client must refuse: version, shape (7 values), Inf, wrong type."""
    good = encode_wrench(WrenchEstimate(seq, np.ones(6), time.time(), time.time()), 1e-4)
    version = bytearray(good)
    struct.pack_into("<H", version, 4, 9)
    seven = bytearray(good + struct.pack("<d", 1.0))
    struct.pack_into("<I", seven, 8, len(seven) - HEADER_SIZE)
    inf = bytearray(good)
    struct.pack_into("<d", inf, HEADER_SIZE + 8, math.inf)
    return [bytes(version), bytes(seven), bytes(inf), encode_observation(_obs(seq))]


def test_malformed_and_nonfinite_messages_never_reach_the_master(
    tmp_path: Path, plugins: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    """nan-estimator answers every frame with NaN, and at t = 0.3 s a third party on the run's
    keys sends malformed observations and wrenches (wrong version, wrong shapes, NaN, Inf,
    truncated, garbage). Each is refused and counted on the side that received it, nothing
    reaches the feedback, the master never shows a force, and refusals are not outages."""
    # The injector holds the run's credentials and the service applies no access rules, so
    # its forged wrenches reach the client: what the client itself refuses is under test
    # (with the rules on, they never get there: tests/estimator/test_security.py).
    spawn_without_access_control(monkeypatch)
    injector: list[zenoh.Session] = []
    n_obs, n_wrench = len(forged_observations(0)), len(forged_wrenches(0))

    def inject(client: EstimatorClient) -> None:
        session = peer_session(client)
        injector.append(session)
        for payload in forged_observations(10**6):
            session.put(client.keys.obs, payload)
        for payload in forged_wrenches(10**6):
            session.put(client.keys.wrench, payload)

    try:
        scn, log, report, link = run_loop(
            tmp_path, ['estimator.name="nan-estimator"', "duration_s=0.6"], [(0.3, inject)]
        )
    finally:
        for s in injector:
            s.close()
    assert link.fired_at_s == [0.3]
    stats = report["link"]
    published = stats["published"]
    assert published == 30 and stats["received"] == 0, (stats, log.supervisor)
    assert stats["rejected"] == published + n_wrench  # every NaN answer and forged wrench
    assert stats["service_rejections"] == n_obs  # the service refused and reported each
    faults = report["faults"]
    assert faults["rejected_messages"] == published + n_wrench + n_obs
    assert faults["estimator_outages"] == 0 and faults["estimator_restarts"] == 0, faults
    assert report["feedback"]["accepted"] == 0 and report["estimation"]["answered_fraction"] == 0
    assert np.all(log.f_display_N == 0.0)
    assert log.supervisor["refused"] == published
    assert log.supervisor["resets"] == published // 25  # Supervisor.reset_after_refused


# --------------------------------------------------------------------------- 4: two runs at once


def test_two_runs_at_once_do_not_hear_each_other(tmp_path: Path, plugins: None) -> None:
    """Two loops at the same time on one host, each with its own spawned service
    (counter-estimator and zero): each run's estimates are only its own estimator's values
    (1, 2, ..., 30 and zeros), no message of the other run reached either client, and each
    report.json says so."""
    results: dict[str, Any] = {}
    spans: dict[str, tuple[float, float]] = {}

    def run(name: str) -> None:
        t0 = time.monotonic()
        try:
            results[name] = run_loop(
                tmp_path / name, [f'estimator.name="{name}"', "duration_s=0.6"]
            )
        except BaseException as e:  # reported on the test's thread
            results[name] = e
        spans[name] = (t0, time.monotonic())

    threads = [threading.Thread(target=run, args=(n,)) for n in ("counter-estimator", "zero")]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    for name, res in results.items():
        assert not isinstance(res, BaseException), f"{name}: {res!r}"
    (_, log_a, a, _), (_, log_b, b, _) = results["counter-estimator"], results["zero"]
    assert max(t0 for t0, _ in spans.values()) < min(t1 for _, t1 in spans.values())
    assert a["estimator"]["run_id"] != b["estimator"]["run_id"]
    assert a["estimator"]["endpoint"] != b["estimator"]["endpoint"]
    assert a["estimator"]["pid"] != b["estimator"]["pid"]
    est_a, est_b = log_a.obs_wrench_est, log_b.obs_wrench_est
    np.testing.assert_array_equal(est_a[:, 0], np.arange(1, 31))
    np.testing.assert_array_equal(est_a[:, 1:], 0.0)
    np.testing.assert_array_equal(est_b, 0.0)
    for r in (a, b):
        link = r["link"]
        assert link["received"] == link["published"] == 30, (r["faults"], link)
        assert link["rejected"] == link["late"] == link["service_rejections"] == 0, link
        assert r["faults"]["lost_in_transit"] == link["skipped"] == 0, r["faults"]
    assert b["safety"]["max_display_force_N"] == 0.0
    assert a["safety"]["max_display_force_N"] >= 2.9  # the counter saturates the display


# --------------------------------------------------------------------------- 5, 6: sockets, report


def _children(name_part: str) -> list[int]:
    me = str(os.getpid())
    found = []
    for status in Path("/proc").glob("[0-9]*/status"):
        try:
            lines = dict(
                line.split(":\t", 1) for line in status.read_text().splitlines() if ":\t" in line
            )
            cmdline = (status.parent / "cmdline").read_bytes()
        except OSError:
            continue
        if lines.get("PPid", "").strip() == me and name_part.encode() in cmdline:
            found.append(int(status.parent.name))
    return found


@pytest.mark.skipif(not Path("/proc/self/net/tcp").exists(), reason="needs Linux /proc")
def test_teleop_run_listens_on_loopback_only_and_reports_measurements(tmp_path: Path) -> None:
    """While `teleop run` runs, its estimator child listens on one TCP socket on 127.0.0.1
    and nothing else (no UDP: no scouting); report.json names the process, pid and endpoint
    and fills latency and compute time from what was measured."""
    seen: dict[int, set[tuple[str, str]]] = {}
    done = threading.Event()

    def watch() -> None:
        while not done.is_set():
            for pid in _children("estimator.cli"):
                try:
                    seen.setdefault(pid, set()).update(listening_sockets(pid))
                except OSError:
                    pass  # it exited between the listing and the look
            done.wait(0.05)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        code = teleop_main(
            [
                "run",
                str(PUSH),
                "--estimator",
                "oracle",
                "--set",
                "duration_s=0.6",
                "--out",
                str(tmp_path),
                "--quiet",
            ]
        )
    finally:
        done.set()
        watcher.join(5)
    assert code == 0
    report = json.loads((tmp_path / "report.json").read_text())
    est = report["estimator"]
    assert est["process"] == "zenoh" and isinstance(est["pid"], int)
    port = int(est["endpoint"].rsplit(":", 1)[1])
    assert est["endpoint"] == f"tcp/127.0.0.1:{port}"
    assert seen.get(est["pid"]), f"never saw the child {est['pid']} running: {seen}"
    assert seen[est["pid"]] == {("tcp", f"0100007F:{port:04X}")}  # 127.0.0.1, hex LE
    t = report["timing"]
    p50, p99, compute = (
        t["estimate_latency_p50_ms"],
        t["estimate_latency_p99_ms"],
        t["estimator_compute_p50_ms"],
    )
    assert p50 is not None and p99 is not None and compute is not None
    assert 0.0 < compute <= p50 <= p99  # compute is part of the round trip
    # (how fast loopback is: bench/transport.py and bench/loop.py, not a test)
    assert report["link"]["compute_p50_ms"] == compute
    assert report["faults"]["estimator_outages"] == 0, report["faults"]


# --------------------------------------------------------------------------- 7: realtime


def test_realtime_run_through_zenoh_applies_estimates_as_they_arrive(tmp_path: Path) -> None:
    """`teleop run --clock realtime`: the loop never waits for the estimator; estimates are
    applied at the tick they are found, latency and deadline misses are reported."""
    code = teleop_main(
        [
            "run",
            str(PUSH),
            "--estimator",
            "oracle",
            "--clock",
            "realtime",
            "--set",
            "duration_s=0.6",
            "--out",
            str(tmp_path),
            "--quiet",
        ]
    )
    assert code == 0
    r = json.loads((tmp_path / "report.json").read_text())
    assert r["clock"] == "realtime" and r["estimator"]["process"] == "zenoh"
    t = r["timing"]
    assert t["estimate_latency_p50_ms"] is not None and t["estimate_latency_p50_ms"] > 0
    assert t["estimate_latency_p99_ms"] >= t["estimate_latency_p50_ms"]
    assert t["latency_model"] == {"kind": "measured", "added_ms": 0.0}
    # applied when it came: whole ticks after its frame (a median of two: a half), never before
    delay = t["estimate_delay_sim_p50_ms"]
    assert delay >= 0 and abs(2 * delay - round(2 * delay)) < 1e-6
    assert 0 <= t["deadline_misses"] <= t["ticks"] == 600
    assert t["deadline_miss_fraction"] == pytest.approx(t["deadline_misses"] / 600)
    assert r["estimation"]["answered_fraction"] > 0.9
    assert r["faults"]["estimator_outages"] == 0, r["faults"]


# ------------------------------------------------------------------------- 8: --estimator-endpoint


@pytest.fixture
def served_counter(
    plugin_env: dict[str, str], tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[str, subprocess.Popen[str], Path]]:
    """`estimator serve --listen tcp/127.0.0.1:PORT --credentials FILE` hosting
    counter-estimator, started apart; yields the endpoint, the process and FILE."""
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    creds = tmp_path_factory.mktemp("served") / "credentials"  # the service makes it
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "estimator.cli",
            "serve",
            "--estimator",
            "counter-estimator",
            "--listen",
            endpoint,
            "--credentials",
            str(creds),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=plugin_env,
    )
    ready = threading.Event()
    lines: list[str] = []

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if line.startswith(READY_MARKER):
                ready.set()

    threading.Thread(target=read, daemon=True).start()
    try:
        assert ready.wait(30), "".join(lines)
        yield endpoint, proc, creds
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def test_estimator_endpoint_uses_a_running_service(
    tmp_path: Path, served_counter: tuple[str, subprocess.Popen[str], Path]
) -> None:
    """`teleop run --estimator-endpoint` connects to the service instead of spawning one,
    resets it first (the counter had 7 updates before), leaves it running, and says where it
    ran: the endpoint given, no pid (not ours)."""
    endpoint, proc, creds = served_counter
    with EstimatorClient.connect(endpoint, timeout_s=10, credentials=creds) as before:
        for seq in range(7):  # count to 7 without a reset
            before.publish(_obs(seq))
            assert before.wait_for(seq, 5.0) is not None
    code = teleop_main(
        [
            "run",
            str(PUSH),
            "--estimator",
            "counter-estimator",
            "--estimator-endpoint",
            endpoint,
            "--estimator-credentials",
            str(creds),
            "--set",
            "duration_s=0.6",
            "--out",
            str(tmp_path),
            "--quiet",
        ]
    )
    assert code == 0
    r = json.loads((tmp_path / "report.json").read_text())
    assert r["estimator"]["endpoint"] == endpoint and r["estimator"]["pid"] is None
    assert r["estimator"]["process"] == "zenoh"
    assert r["link"]["received"] == r["link"]["published"] == 30
    # Fx estimates were 1..30 (reset), not 8..37: their RMSE against a small true Fx says so
    rms_reset = math.sqrt(np.mean(np.arange(1, 31) ** 2))
    rms_no_reset = math.sqrt(np.mean(np.arange(8, 38) ** 2))
    fx_true = r["ground_truth"]["peak_wrench_sensor"][0]
    assert fx_true < (rms_no_reset - rms_reset) / 2
    assert abs(r["estimation"]["rmse"][0] - rms_reset) <= fx_true + 1e-9
    assert r["estimator"]["hosted"]["estimator"] == "counter-estimator"
    assert "requested" not in r["estimator"]
    assert proc.poll() is None  # the run closed its session, not the service


def test_the_report_names_what_a_running_service_hosts(
    tmp_path: Path,
    served_counter: tuple[str, subprocess.Popen[str], Path],
    capsys: pytest.CaptureFixture[str],
) -> None:
    """A scenario naming another estimator than the service at --estimator-endpoint hosts
    runs on what the service hosts, and the report and a note on stderr say so."""
    endpoint, _, creds = served_counter
    argv = ["run", str(PUSH), "--estimator", "oracle", "--estimator-endpoint", endpoint]
    argv += ["--estimator-credentials", str(creds)]
    argv += ["--set", "duration_s=0.2", "--out", str(tmp_path), "--quiet"]
    assert teleop_main(argv) == 0
    r = json.loads((tmp_path / "report.json").read_text())
    assert r["estimator"]["name"] == "counter-estimator"
    assert r["estimator"]["requested"] == "oracle"
    assert "hosts 'counter-estimator', not 'oracle'" in capsys.readouterr().err


# --------------------------------------------------------------------------- Supervisor policy


class FakeLink:
    """A link whose answers the test scripts (no process): for the supervisor's policy."""

    def __init__(self) -> None:
        self.stats = ClientStats()
        self.alive = True
        self.pid = None
        self.answer: str = "nan"  # "nan": refused at once; "ok": an estimate
        self.resets = 0
        self.restart_gate = threading.Event()
        self._unanswered: list[int] = []

    def publish(self, obs: Observation) -> None:
        self.stats.published += 1
        self._unanswered.append(obs.seq)

    def wait_for(self, seq: int, timeout_s: float = 1.0) -> WrenchEstimate | None:
        if self.answer == "ok":
            self.stats.received += 1
            return WrenchEstimate(seq, np.zeros(6), 0.0, 0.0)
        self.stats.rejected += 1
        self.stats.lost += 1
        return None

    def poll(self) -> list[WrenchEstimate]:
        seqs, self._unanswered = self._unanswered, []
        if self.answer == "ok":
            self.stats.received += len(seqs)  # as the client counts them
            return [WrenchEstimate(s, np.zeros(6), 0.0, 0.0) for s in seqs]
        if self.answer == "nan":
            self.stats.rejected += len(seqs)
        return []

    def reset(self) -> None:
        self.resets += 1

    def restart(self) -> None:
        assert self.restart_gate.wait(10)

    def close(self) -> None:
        pass


def test_refused_answers_are_not_outages_and_trigger_a_reset() -> None:
    """A service that answers, but unusably, is alive: refusals are counted, the estimator is
    reset after `reset_after_refused` in a row, and nothing is restarted."""
    link = FakeLink()
    sup = Supervisor(link, timeout_s=1.0, reset_after_refused=5)
    for seq in range(12):
        assert sup.publish(_obs(seq), seq * 0.02)
        assert sup.collect_lockstep(seq, seq * 0.02) is None
    assert sup.up and sup.stats.outages == 0 and sup.stats.refused == 12
    assert link.resets == sup.stats.resets == 2
    link.answer = "silent"  # realtime: refusals, then silence
    sup = Supervisor(link, timeout_s=0.0, reset_after_refused=0)
    assert sup.publish(_obs(0), 0.0) and sup.collect_realtime(0.0) == []
    assert sup.stats.outages == 1 and sup.stats.timeouts == 1
    link.restart_gate.set()
    sup.close()


def test_realtime_never_blocks_on_a_restart() -> None:
    """Realtime: a restart still running after restart_after_s keeps the link down, tick
    after tick, without blocking; the first tick after it finished resumes."""
    link = FakeLink()
    link.answer = "ok"
    sup = Supervisor(link, timeout_s=1.0, restart_after_s=0.2)
    assert sup.publish(_obs(0), 0.0)
    assert len(sup.collect_realtime(0.0)) == 1
    link.alive = False
    assert sup.collect_realtime(0.001) == [] and not sup.up
    link.alive = True
    ticks: list[int] = []

    def run_ticks() -> None:  # 0.4 s of ticks while the restart hangs behind a closed gate
        for k in range(2, 400):
            assert sup.collect_realtime(k * 0.001) == []
            ticks.append(k)

    ticker = threading.Thread(target=run_ticks, daemon=True)
    ticker.start()
    ticker.join(30)  # only so a blocking collect fails the test instead of hanging it
    # every tick returned while the gate was still closed: none waited for the restart
    assert not ticker.is_alive() and len(ticks) == 398
    assert not link.restart_gate.is_set() and not sup.up
    link.restart_gate.set()
    assert sup._thread is not None
    sup._thread.join(5)
    assert sup.publish(_obs(1), 0.4) and sup.up
    assert sup.stats.resume_times_s == [0.4] and sup.stats.restarts == 1


def test_realtime_forgets_observations_lost_in_transit() -> None:
    """Realtime: observations whose answers never come while later ones are answered (lost in
    transit) are not a hang, and are dropped from the waiting list once older than
    timeout_s, so a long lossy run neither restarts nor accumulates them."""
    link = FakeLink()
    link.answer = "ok"
    now = [0.0]  # the supervisor's wall clock, moved by hand: no test sleeps
    sup = Supervisor(link, timeout_s=0.3, time_fn=lambda: now[0])
    lost = []
    for seq in range(40):  # ticks 50 ms apart: an answer every tick but every third
        assert sup.publish(_obs(seq), seq * 0.05)
        if seq % 3 == 0:
            link._unanswered.remove(seq)
            lost.append(seq)
        answered = [e.seq for e in sup.collect_realtime(seq * 0.05)]
        assert answered == ([] if seq % 3 == 0 else [seq])
        now[0] += 0.05
    assert sup.up and sup.stats.outages == 0 and sup.stats.timeouts == 0
    assert len(lost) == 14
    # still waiting: only the lost ones younger than timeout_s (the last 6 ticks)
    assert set(sup._outstanding) <= {33, 36, 39} and 39 in sup._outstanding


# --------------------------------------------------------------------------- replay after restart


class _Counter(Estimator):
    """Fx = observations seen since the last reset; remembers their seqs."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.count, self.seen = 0, list[int]()

    def update(self, observation: Observation) -> np.ndarray:
        self.count += 1
        self.seen.append(observation.seq)
        return np.r_[float(self.count), np.zeros(5)]


class CountingLink(InProcessLink):
    """A stateful estimator in memory whose death the test decides; `restart` resets it, as a
    respawned service starts reset. The first restarted estimator can be made to leave one
    seq unanswered (a fault in the input that comes back on the replay)."""

    def __init__(self, fail_replay_of: int | None = None) -> None:
        self.counter = _Counter()
        super().__init__(self.counter)
        self.alive = True
        self.fail_replay_of = fail_replay_of
        self.restarts = 0

    @property
    def seen(self) -> list[int]:
        return self.counter.seen

    def publish(self, obs: Observation) -> None:
        if not self.alive or (self.restarts == 1 and obs.seq == self.fail_replay_of):
            self.stats.published += 1
            return  # never answered
        super().publish(obs)

    def wait_for(self, seq: int, timeout_s: float = 1.0) -> WrenchEstimate | None:
        est = super().wait_for(seq, timeout_s)
        if est is None:
            self.stats.timeouts += 1
        return est

    def restart(self) -> None:
        self.restarts += 1
        self.alive = True
        self.reset()


def _lockstep(sup: Supervisor, seqs: range, link: CountingLink, die_at: int = -1) -> list[float]:
    """Publish and collect `seqs` 20 ms apart (lockstep); the link dies before `die_at`."""
    fx = []
    for seq in seqs:
        if seq == die_at:
            link.alive = False
        t = seq * 0.02
        est = sup.collect_lockstep(seq, t) if sup.publish(_obs(seq), t) else None
        fx.append(math.nan if est is None else float(est.wrench[0]))
    return fx


def test_a_restarted_estimator_is_replayed_the_episode_including_the_outage() -> None:
    """Death at observation 10, restart_after_s 0.2 s: observations 10-19 go unsent, the new
    estimator is fed 0-19 before 20 is sent, so it answers 20 onwards as if it never died."""
    link, said = CountingLink(), list[str]()
    sup = Supervisor(link, timeout_s=1.0, restart_after_s=0.2, notify=said.append)
    sup.reset()
    fx = _lockstep(sup, range(30), link, die_at=10)
    assert fx[:10] == [float(s + 1) for s in range(10)]
    assert all(math.isnan(v) for v in fx[10:20])
    assert fx[20:] == [float(s + 1) for s in range(20, 30)]
    assert link.seen == list(range(30)) and link.restarts == 1
    assert sup.stats.replayed == 20 and sup.stats.cold_restarts == 0
    assert sup.stats.resume_times_s == [pytest.approx(0.4)]
    assert any("outage at t = 0.20 s" in m for m in said)
    assert any("after replaying 20 observations" in m for m in said)


def test_a_replay_that_fails_again_restarts_cold() -> None:
    """If the restarted estimator does not answer a replayed observation (a fault in the
    input comes back), it is restarted again and resumes from a reset state, said so."""
    link, said = CountingLink(fail_replay_of=5), list[str]()
    sup = Supervisor(link, timeout_s=0.05, restart_after_s=0.2, notify=said.append)
    sup.reset()
    fx = _lockstep(sup, range(30), link, die_at=10)
    assert link.restarts == 2 and sup.stats.cold_restarts == 1
    assert fx[20:] == [float(k + 1) for k in range(10)]  # counts from 1 again: cold
    assert "observation 5 unanswered" in sup.stats.last_error
    assert any("from a reset estimator" in m for m in said)


def test_replay_history_over_budget_means_a_cold_restart_and_a_reset_forgets_it() -> None:
    """The kept observations stop at the memory budget (a restart then resumes cold), and
    a reset at an episode start empties them, so replays never cross episodes."""
    per_obs = 16 * 16 * 3 + 8 * (8 + 7 + 7 + 7 + 6)
    link, said = CountingLink(), list[str]()
    sup = Supervisor(link, 1.0, 0.2, replay_budget_bytes=5 * per_obs, notify=said.append)
    sup.reset()
    fx = _lockstep(sup, range(30), link, die_at=10)
    assert sup.stats.cold_restarts == 1 and sup.stats.replayed == 0
    assert fx[20:] == [float(k + 1) for k in range(10)]
    assert any("passed 0 MiB" in m for m in said)
    link2 = CountingLink()
    sup2 = Supervisor(link2, 1.0, 0.2)
    sup2.reset()
    _lockstep(sup2, range(5), link2)
    sup2.reset()  # the next episode
    link2.counter.seen = []
    fx2 = _lockstep(sup2, range(30), link2, die_at=10)
    assert sup2.stats.replayed == 20 and fx2[20:] == [float(s + 1) for s in range(20, 30)]


def test_giving_up_on_the_estimator_is_said_and_reported() -> None:
    """Three failed restarts: the supervisor stops trying, says since when the master feels
    nothing, and `gave_up_at_s` marks it (teleop run then exits 3)."""
    link, said = FakeLink(), list[str]()
    link.answer = "ok"

    def refuse() -> None:
        raise ServiceUnavailableError("no model file")

    link.restart = refuse  # type: ignore[method-assign]
    sup = Supervisor(link, timeout_s=1.0, restart_after_s=0.2, notify=said.append)
    assert sup.publish(_obs(0), 0.0) and sup.collect_lockstep(0, 0.0) is not None
    link.alive, link.answer = False, "nan"  # dies: no answer, token gone
    assert sup.publish(_obs(1), 0.02) and sup.collect_lockstep(1, 0.02) is None
    assert not sup.up and sup.stats.outages == 1
    for k in range(2, 60):
        assert not sup.publish(_obs(k), k * 0.02)
    assert sup.stats.failed_restarts == 3 and sup.stats.gave_up_at_s is not None
    assert any("gave up on the estimator" in m and "from t = 0.02 s" in m for m in said)


def test_realtime_replays_what_came_during_the_restart_before_resuming() -> None:
    """Realtime: the restart thread replays the history it finds; the observations the loop
    kept meanwhile are replayed on resumption, so the estimator has seen every one, in order."""
    link = CountingLink()
    sup = Supervisor(link, timeout_s=1.0, restart_after_s=0.2)
    sup.reset()
    answered: dict[int, float] = {}
    for seq in range(40):
        if seq == 10:
            link.alive = False
        t = seq * 0.02
        sup.publish(_obs(seq), t)
        for est in sup.collect_realtime(t):
            answered[est.seq] = float(est.wrench[0])
        if seq == 12:
            assert sup._thread is not None
            sup._thread.join(5)  # the restart is done; observations 13.. arrive after it
    assert link.seen == list(range(40)) and sup.stats.cold_restarts == 0
    assert all(answered[s] == s + 1 for s in answered if s >= 20) and max(answered) == 39
