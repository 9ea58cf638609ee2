"""The camera beside the haptic tick: frames rendered, packed and published on their own thread.

The loop's tick takes a `robots.simulation.RenderSnapshot` at a frame's capture instant (a
copy of the joint positions and a reference to the tissue's contact state, microseconds) and
hands it to `CameraPipeline.submit` with the tool data of that instant. The pipeline's
thread renders the frame from the snapshot (its own `SceneRenderer`, its own GL context),
builds the `Observation` timestamped with the capture instant, gives it to the recorder and
the video, and publishes it through the supervisor (encoding and the zenoh put). MuJoCo
releases the GIL while it renders, so the tick runs on meanwhile.

Frames are processed in order. `wait(seq)` blocks until frame `seq` is out (lockstep: before
its estimate is collected); in realtime a frame that finds `max_queue` frames still waiting is
dropped (counted) instead of delaying every later one.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from estimator.observation import Observation
from robots.simulation import RenderSnapshot, SceneRenderer

#: Longest wait [s] for the camera thread when a run is abandoned (`CameraPipeline.close`).
ABANDON_WAIT_S = 2.0


@dataclass(frozen=True)
class FrameJob:
    """One camera frame to make: the snapshot and what the observation carries beside it."""

    seq: int
    t_s: float  # [s] simulated capture instant (the tick's time)
    snapshot: RenderSnapshot
    wall_time_s: float  # [s] time.time() at the capture instant
    x_tool: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray
    true_wrench: np.ndarray
    task: str


@dataclass
class PipelineStats:
    """What the camera thread did over a run."""

    frames: int = 0  # rendered and handed on
    published: int = 0  # of them, sent to the estimator
    dropped: int = 0  # realtime: refused because the queue was full
    render_s: list[float] = field(default_factory=list)  # render time per frame [s]
    publish_s: list[float] = field(default_factory=list)  # encode + send time per frame [s]


class CameraPipeline:
    """Renders and publishes camera frames on a thread of its own.

    Args:
        make_renderer: Builds the renderer; called on the pipeline's thread (GL contexts
            belong to the thread that made them).
        camera: The camera whose frame the observation carries (None: every camera).
        publish: Sends an observation to the estimator; returns whether it was sent.
        on_observation: Called with every observation first (the recorder), in order.
        keep_frames: Keep the first frame of every observation, with its capture time, for
            the video (`frames`).
        max_queue: Realtime: frames that may wait; one more is dropped (0: never drop,
            the lockstep setting).
        track_done: Remember which frames are out, for `wait` (lockstep). Off (realtime,
            which never waits), nothing is kept per frame.

    Raises:
        robots.cameras.RenderingError: No headless renderer could be made (raised here, on
            the caller's thread, before any frame is submitted).
    """

    def __init__(
        self,
        make_renderer: Callable[[], SceneRenderer],
        camera: str | None,
        publish: Callable[[Observation], bool],
        on_observation: Callable[[Observation], None] | None = None,
        keep_frames: bool = False,
        max_queue: int = 0,
        track_done: bool = True,
    ) -> None:
        self._make_renderer = make_renderer
        self.camera = camera
        self._publish = publish
        self._on_observation = on_observation
        self.keep_frames = keep_frames
        self.max_queue = max_queue
        self.track_done = track_done
        self.stats = PipelineStats()
        self.frames: list[np.ndarray] = []
        self.frame_times_s: list[float] = []
        self._jobs: collections.deque[FrameJob] = collections.deque()
        self._done: dict[int, bool] = {}  # seq -> published (until `wait` takes it)
        self._cv = threading.Condition()
        self._stop = False
        self._busy = False
        self._error: BaseException | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._main, name="camera", daemon=True)
        self._thread.start()
        self._ready.wait()
        if self._error is not None:
            self._thread.join()
            raise self._error

    # --- the loop's side -------------------------------------------------------------------
    def submit(self, job: FrameJob) -> bool:
        """Queue a frame; False (counted) if realtime dropped it because the queue is full."""
        with self._cv:
            self._raise_error()
            if self.max_queue > 0 and len(self._jobs) >= self.max_queue:
                self.stats.dropped += 1
                if self.track_done:
                    self._done[job.seq] = False
                return False
            self._jobs.append(job)
            self._cv.notify_all()
        return True

    def wait(self, seq: int, timeout_s: float | None = None) -> bool:
        """Block until frame `seq` is out; whether it was published (False: dropped, not
        sent, or not out within `timeout_s`). Needs `track_done`."""
        if not self.track_done:
            raise RuntimeError("this pipeline keeps no record of its frames (track_done off)")
        deadline = None if timeout_s is None else time.perf_counter() + timeout_s
        with self._cv:
            while seq not in self._done:
                self._raise_error()
                left = None if deadline is None else deadline - time.perf_counter()
                if left is not None and left <= 0.0:
                    return False
                self._cv.wait(left)
            return self._done.pop(seq)

    def drain(self) -> None:
        """Block until every submitted frame is out."""
        with self._cv:
            while (self._jobs or self._busy) and self._error is None:
                self._cv.wait()
            self._raise_error()

    def close(self, discard: bool = False) -> None:
        """Finish the frames queued, stop the thread and release the renderer. With `discard`
        (the run is being abandoned: an error or a stop signal) the queue is dropped and the
        thread waited for at most `ABANDON_WAIT_S`: a frame stuck in the recorder's hook must
        not keep a stopping process alive (the thread is a daemon)."""
        with self._cv:
            if discard:
                self._jobs.clear()
            self._stop = True
            self._cv.notify_all()
        self._thread.join(ABANDON_WAIT_S if discard else None)

    def _raise_error(self) -> None:
        """Re-raise, on the caller's thread, what stopped the camera thread: the exception
        itself, so a stop (SystemExit, KeyboardInterrupt) from the recorder's hook unwinds
        the loop as it would have on the loop's thread."""
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    # --- the camera thread -----------------------------------------------------------------
    def _main(self) -> None:
        try:
            renderer = self._make_renderer()
        except BaseException as e:  # re-raised by the constructor
            self._error = e
            self._ready.set()
            return
        self._ready.set()
        try:
            while True:
                with self._cv:
                    while not self._jobs and not self._stop:
                        self._cv.wait()
                    if not self._jobs:
                        return
                    job = self._jobs.popleft()
                    self._busy = True
                try:
                    sent = self._make(renderer, job)
                except BaseException as e:
                    with self._cv:
                        self._error = e
                        self._busy = False
                        self._cv.notify_all()
                    return
                with self._cv:
                    if self.track_done:
                        self._done[job.seq] = sent
                    self._busy = False
                    self._cv.notify_all()
        finally:
            renderer.close()

    def _make(self, renderer: SceneRenderer, job: FrameJob) -> bool:
        t0 = time.perf_counter()
        frames = renderer.render(job.snapshot, self.camera)
        t1 = time.perf_counter()
        obs = Observation(
            seq=job.seq,
            sim_time_s=job.t_s,
            wall_time_s=job.wall_time_s,
            frames=frames,
            x_tool=job.x_tool,
            q=job.q,
            dq=job.dq,
            tau=job.tau,
            true_wrench=job.true_wrench,
            task=job.task,
        )
        if self.keep_frames:
            self.frames.append(frames[0])
            self.frame_times_s.append(job.t_s)
        if self._on_observation is not None:
            self._on_observation(obs)
        sent = self._publish(obs)
        t2 = time.perf_counter()
        self.stats.render_s.append(t1 - t0)
        self.stats.publish_s.append(t2 - t1)
        self.stats.frames += 1
        self.stats.published += int(sent)
        return sent
