"""The tick does only the tick: frames rendered from snapshots on the camera thread, lockstep
estimates applied at a stated latency without blocking the ticks in between, and the timing
figures a realtime run reports."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from estimator.base import Estimator
from estimator.observation import Observation
from robots.simulation import SlaveSimulation
from teleop.camera_pipeline import CameraPipeline, FrameJob
from teleop.estimator_link import InProcessLink, Supervisor
from teleop.report import build_report
from teleop.runner import TeleopLoop
from teleop.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
PUSH = ROOT / "scenarios" / "push.toml"


class _Slow(Estimator):
    """Answers the frame's true Fx after a random compute time: the lockstep loop's numbers
    must not depend on how long the estimator took."""

    name = "slow-test"

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.calls = 0

    def reset(self) -> None:
        self.calls = 0

    def update(self, observation: Observation) -> np.ndarray:
        time.sleep(float(self.rng.uniform(0.0, 0.03)))  # 0-30 ms: up to 1.5 frames
        self.calls += 1
        w = np.zeros(6)
        w[2] = float(observation.true_wrench[2]) + 0.01 * self.calls
        return w


#: Names of the threads frames were rendered on, by `_run`.
RENDERED_ON: set[str] = set()


def _run(overrides: list[str], seed: int) -> tuple[object, dict]:
    scn = load_scenario(PUSH, ["duration_s=2.0", *overrides])
    loop = TeleopLoop(scn, InProcessLink(_Slow(seed)), seed=0, progress=False)
    assert loop.sim.cameras is None  # the loop's simulation has no renderer of its own
    make = loop.sim.make_renderer

    def watched() -> object:  # the camera thread's renderer, noting where it renders
        renderer = make()
        render = renderer.render

        def render_noted(*a: object, **kw: object) -> list[np.ndarray]:
            RENDERED_ON.add(threading.current_thread().name)
            return render(*a, **kw)  # type: ignore[arg-type]

        renderer.render = render_noted  # type: ignore[method-assign]
        return renderer

    loop.sim.make_renderer = watched  # type: ignore[method-assign]
    try:
        log = loop.run()
    finally:
        loop.close()
    report = build_report(scn, log, estimator_info={"name": "slow"}, clock="lockstep", seed=0)
    return log, report


def test_lockstep_is_tick_for_tick_whatever_the_estimator_takes() -> None:
    """Two lockstep runs whose estimator takes different random times per frame (0-30 ms)
    display the same force on every tick; each estimate applies one camera frame (20 ticks)
    after its frame's capture, the default latency model, named in the report."""
    log_a, rep_a = _run([], seed=1)
    log_b, rep_b = _run([], seed=2)
    assert np.array_equal(log_a.f_display_N, log_b.f_display_N)  # type: ignore[attr-defined]
    assert np.array_equal(log_a.wrench_held, log_b.wrench_held, equal_nan=True)  # type: ignore[attr-defined]
    delay = log_a.obs_delay_sim_s  # type: ignore[attr-defined]
    assert np.allclose(delay[np.isfinite(delay)], 0.020)
    model = rep_a["timing"]["latency_model"]
    assert model == {
        "kind": "camera_frame",
        "latency_ms": pytest.approx(20.0),
        "ticks": 20,
        "applied_after_ms": pytest.approx(20.0),
    }
    # the last frame's estimate falls due after the run: collected and scored all the same
    assert rep_a["estimation"]["answered_fraction"] == 1.0
    assert np.isnan(delay[-1]) and np.isfinite(log_a.obs_wrench_est[-1]).all()  # type: ignore[attr-defined]
    assert rep_a["timing"]["realtime_held"] is None  # lockstep has no deadlines
    # the tick never rendered: it took a snapshot per frame, the camera thread rendered it
    assert RENDERED_ON == {"camera"}
    cam = rep_a["timing"]["camera"]
    assert cam["frames"] == 100 and cam["published"] == 100 and cam["dropped"] == 0
    sections = rep_a["timing"]["sections"]
    assert "render" not in sections and sections["camera"]["count"] == 100


def test_a_stated_latency_and_zero_latency_are_honoured() -> None:
    """clock.latency_ms = 45 applies each estimate 45 ms after its frame (rounded up to whole
    ticks); 0 applies it at the capture tick itself (the loop waits for it there)."""
    log, rep = _run(["clock.latency_ms=44.5"], seed=3)
    delay = log.obs_delay_sim_s  # type: ignore[attr-defined]
    assert np.allclose(delay[np.isfinite(delay)], 0.045)
    assert rep["timing"]["latency_model"]["kind"] == "stated"
    assert rep["timing"]["latency_model"]["ticks"] == 45
    log0, _ = _run(["clock.latency_ms=0"], seed=4)
    d0 = log0.obs_delay_sim_s  # type: ignore[attr-defined]
    assert np.isfinite(d0).all() and np.allclose(d0, 0.0)


def test_a_frame_rendered_later_from_its_snapshot_is_the_frame_of_its_instant() -> None:
    """The camera thread renders from a snapshot taken at the capture instant: the physics
    stepping on meanwhile (the tool pressing the tissue) does not change the frame."""
    scn = load_scenario(PUSH)
    with SlaveSimulation(scn.scene(), render=True) as sim:
        for _ in range(50):
            sim.step(np.zeros(sim.n_arm) + 0.5)
        now = sim.render()[0]
        snap = sim.snapshot()
        for _ in range(200):
            sim.step(np.zeros(sim.n_arm) - 2.0)
        assert not np.array_equal(sim.render()[0], now)  # the scene did move
        later = threading.Thread  # rendered on another thread, by its own renderer
        out: list[np.ndarray] = []

        def render_elsewhere() -> None:
            renderer = sim.make_renderer()
            try:
                out.append(renderer.render(snap)[0])
            finally:
                renderer.close()

        t = later(target=render_elsewhere)
        t.start()
        t.join()
        assert np.array_equal(out[0], now)


class _FakeRenderer:
    """Renders black frames; each render waits for `gate` (open by default)."""

    def __init__(self, fail_at: int = -1) -> None:
        self.fail_at, self.n, self.closed = fail_at, 0, False
        self.gate = threading.Event()
        self.gate.set()

    def render(self, snap: object, camera: str | None = None) -> list[np.ndarray]:
        if self.n == self.fail_at:
            raise RuntimeError("GL went away")
        self.n += 1
        self.gate.wait()
        return [np.zeros((2, 2, 3), np.uint8)]

    def close(self) -> None:
        self.closed = True


def _job(seq: int) -> FrameJob:
    z = np.zeros(7)
    return FrameJob(seq, 0.02 * seq, None, 0.0, np.zeros(8), z, z, z, np.zeros(6), "t")  # type: ignore[arg-type]


def test_pipeline_keeps_order_drops_when_behind_and_reports_failures() -> None:
    """Frames go out in order; with a queue limit (realtime) a frame that finds the queue
    full is dropped and counted; a renderer that cannot be made fails the constructor, one
    that fails mid-run fails the next wait, on the loop's thread."""
    seen: list[int] = []
    fake = _FakeRenderer()
    pipe = CameraPipeline(lambda: fake, None, publish=lambda o: seen.append(o.seq) or True)  # type: ignore[arg-type, return-value, func-returns-value]
    for j in range(5):
        pipe.submit(_job(j))
    assert pipe.wait(4) is True
    pipe.drain()
    pipe.close()
    assert seen == [0, 1, 2, 3, 4] and fake.closed

    slow = _FakeRenderer()
    slow.gate.clear()  # the camera thread is stuck rendering while four frames come
    pipe = CameraPipeline(lambda: slow, None, publish=lambda o: True, max_queue=1)  # type: ignore[arg-type, return-value]
    accepted = [pipe.submit(_job(j)) for j in range(4)]
    slow.gate.set()
    pipe.drain()
    pipe.close()
    assert accepted[0] and not all(accepted) and pipe.stats.dropped == accepted.count(False)
    assert pipe.stats.frames == accepted.count(True)

    def cannot() -> _FakeRenderer:
        raise RuntimeError("no EGL display")

    with pytest.raises(RuntimeError, match="no EGL display"):
        CameraPipeline(cannot, None, publish=lambda o: True)  # type: ignore[arg-type, return-value]

    broken = _FakeRenderer(fail_at=1)
    pipe = CameraPipeline(lambda: broken, None, publish=lambda o: True)  # type: ignore[arg-type, return-value]
    pipe.submit(_job(0))
    pipe.submit(_job(1))
    assert pipe.wait(0) is True
    with pytest.raises(RuntimeError, match="^GL went away$"):  # the thread's own exception
        pipe.wait(1)
    pipe.close()
    assert broken.closed


def test_realtime_collect_never_waits_for_the_camera_thread() -> None:
    """While the camera thread holds the supervisor (publishing), the realtime tick's collect
    returns at once with nothing; the next one collects."""

    class _Echo(Estimator):
        name = "echo-test"

        def reset(self) -> None:
            pass

        def update(self, observation: Observation) -> np.ndarray:
            return np.ones(6)

    sup = Supervisor(InProcessLink(_Echo()), timeout_s=1.0)
    assert sup.collect_realtime(0.0) == []
    sup._lock.acquire()  # the camera thread, mid-publish
    got: list[list[object]] = []
    t = threading.Thread(target=lambda: got.append(sup.collect_realtime(0.0)))
    t0 = time.perf_counter()
    t.start()
    t.join(1.0)
    assert not t.is_alive() and got == [[]] and time.perf_counter() - t0 < 0.5
    sup._lock.release()


def test_a_realtime_run_says_whether_it_held_real_time(tmp_path: Path) -> None:
    """A realtime run reports its miss fraction, slack, lag and resyncs, and whether real
    time was held by the rule (<= 1 % misses, no resync)."""
    scn = load_scenario(PUSH, ["duration_s=0.6", 'clock.kind="realtime"'])
    loop = TeleopLoop(scn, InProcessLink(_Slow(0)), seed=0, progress=False)
    try:
        log = loop.run()
    finally:
        loop.close()
    report = build_report(scn, log, estimator_info={"name": "slow"}, clock="realtime", seed=0)
    tm = report["timing"]
    assert tm["ticks"] == 600
    assert tm["deadline_miss_fraction"] == pytest.approx(tm["deadline_misses"] / 600)
    assert tm["realtime_held"] == (tm["deadline_miss_fraction"] <= 0.01 and tm["resyncs"] == 0)
    assert tm["slack_p1_ms"] <= tm["slack_p50_ms"] <= 1.0
    assert tm["max_lag_ms"] >= 0.0 and (tm["max_lag_ms"] > 0) == (tm["deadline_misses"] > 0)
    assert tm["latency_model"]["kind"] == "measured"
