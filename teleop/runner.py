"""The haptic loop: operator -> master -> scaling -> ruckig -> slave -> estimator -> feedback.

One `TeleopLoop.run()` executes a scenario tick by tick (1 kHz of simulated time) and returns
a `RunLog` of everything the report needs. The estimator sits behind a `Supervisor`
(teleop.estimator_link) so a dead or hung service never stops the loop.
"""

from __future__ import annotations

import collections
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm import tqdm

from estimator.observation import Observation, WrenchEstimate
from robots.config import ConfigError
from robots.impedance_controller import CartesianImpedanceController, PoseReference
from robots.simulation import SlaveSimulation, SlaveState
from teleop.camera_pipeline import CameraPipeline, FrameJob
from teleop.clocks import Clock, DelayLine, lockstep_latency_s, make_clock
from teleop.estimator_link import REPLAY_BUDGET_BYTES, EstimatorLink, Supervisor
from teleop.feedback import ForceFeedback
from teleop.master_device import MasterDevice, clip_norm
from teleop.metrics import percentile_ms
from teleop.motion_scaling import MotionScaling
from teleop.operator import ScriptedOperator
from teleop.outside_master import OUTSIDE_MASTER_KEYS, OutsideMaster
from teleop.passivity import EstimateForceObserver, PassivityObserver, SlavePassivityController
from teleop.scenario import Scenario
from teleop.smoothing import RuckigSmoother

DOWN = np.diag([1.0, -1.0, -1.0])  # instrument pointing down, sensor x along world x
#: Realtime: frames that may wait for the camera thread; one more is dropped (counted).
REALTIME_FRAME_QUEUE = 2


@dataclass
class RunLog:
    """Per-tick and per-observation records of one run (arrays filled by `TeleopLoop`)."""

    dt_s: float
    t_s: np.ndarray  # (N,)
    x_master_m: np.ndarray  # (N, 3) master handle, master frame
    v_master_m_s: np.ndarray  # (N, 3) mean velocity over the tick (port velocity)
    f_hand_N: np.ndarray  # (N, 3) hand on master
    f_display_N: np.ndarray  # (N, 3) what the device applied from the feedback path
    f_ideal_N: np.ndarray  # (N, 3) k_f R_ms F_e (true), master frame
    f_env_N: np.ndarray  # (N, 3) tissue on instrument, world (= slave) frame
    x_target_m: np.ndarray  # (N, 3) scaled master, slave frame
    x_ref_m: np.ndarray  # (N, 3) impedance reference: ruckig's output (plus the slave drift)
    x_tool_m: np.ndarray  # (N, 3) tool tip
    v_tool_m_s: np.ndarray  # (N, 3)
    wrench_true: np.ndarray  # (N, 6) sensor frame
    wrench_held: np.ndarray  # (N, 6) latest applied estimate (nan before the first and in outages)
    energy_J: np.ndarray  # (N,) two-port passivity observer E(n)
    pc_active: np.ndarray  # (N,) bool
    pc_damping: np.ndarray  # (N,)
    phase: list[str]  # (N,) operator phase per tick
    tick_wall_s: np.ndarray  # (N,) work time per tick
    # per observation (camera rate)
    obs_t_s: np.ndarray  # (M,)
    obs_wrench_true: np.ndarray  # (M, 6)
    obs_wrench_est: np.ndarray  # (M, 6) nan where no estimate came back
    obs_latency_wall_s: np.ndarray  # (M,) published -> applied, wall [s] (nan: none)
    obs_delay_sim_s: np.ndarray  # (M,) observation -> applied, simulated [s] (nan: none)
    clock_stats: dict[str, Any] = field(default_factory=dict)
    feedback_stats: dict[str, Any] = field(default_factory=dict)
    supervisor: dict[str, Any] = field(default_factory=dict)
    link_stats: dict[str, Any] = field(default_factory=dict)
    video_frames: list[np.ndarray] = field(default_factory=list)
    video_t_s: list[float] = field(default_factory=list)
    # (N, 3, 3) sensor orientation in the world per tick, to draw sensor-frame estimates in world
    R_world_sensor: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    # (N,) age of the estimate the feedback path held when it made the tick's display [s]
    # (nan before the first; faults.feedback_stale_s)
    estimate_age_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    # (N,) bool: the slave target lay outside `slave_limits` and was clamped onto them
    slave_limited: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    # (N, 3) bilateral passivity: the impedance reference minus ruckig's commanded position
    # (the slave-side controller's position drift) [m]; zeros in the other modes
    slave_drift_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    # (N,) bool: the slave-side passivity controller corrected the motion on that tick
    slave_pc_active: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    # the slave-side controller's energy figures at the end of the run (bilateral only)
    slave_passivity: dict[str, Any] = field(default_factory=dict)
    master_limited_steps: int = 0
    # times the grasped tissue slipped out of the jaws (the pull beat the grip, robots.tissue)
    grasp_slips: int = 0
    wall_s: float = 0.0
    # the camera thread: frames made, published, dropped (realtime), render and publish times
    camera_stats: dict[str, Any] = field(default_factory=dict)
    # where the handle came from: {"kind": "scripted"} or the outside master's figures
    master_link: dict[str, Any] = field(default_factory=dict)
    # how lockstep timed the estimates (`TeleopLoop.latency_model`)
    latency_model: dict[str, Any] = field(default_factory=dict)
    # the estimator service at the end of the run (another one after a restart)
    estimator_pid: int | None = None
    estimator_endpoint: str | None = None


def _notify_stderr(message: str) -> None:
    """Fault messages of the supervisor, on stderr above the progress bar."""
    tqdm.write(f"teleop: {message}", file=sys.stderr)


def estimator_options(scn: Scenario) -> dict[str, Any]:
    """Options for the estimator: the scenario's, plus the slave description `momentum` needs."""
    opts = dict(scn.estimator.options)
    if scn.estimator.name == "momentum":
        opts.setdefault("robot", scn.arm.name)
        opts.setdefault("base_pos_m", list(scn.arm.base_pos_m))
    return opts


class TeleopLoop:
    """Runs one scenario with a given estimator link.

    Args:
        scenario: Validated scenario.
        link: Estimator connection (zenoh client, or in-process for tests).
        seed: Seeds sensor noise and the model mismatch.
        record_video: Keep the estimator camera's frames for an mp4.
        progress: Show a progress bar on stderr.
        clock: Override the scenario's clock (tests inject fake time).
        on_observation: Called with every observation before it is published (the
            recorder writes them to an episode file).
        all_cameras: Put every camera's frame into the observations (scenario order), not
            only the estimator camera's; for recording several views.
        replay_budget_bytes: Memory the supervisor may keep observations in for a replay
            after a restart (0: none; for a link that cannot die, such as the recorder's).
        master: An outside master (`teleop.outside_master`) holding the handle instead of
            the scenario's scripted operator and virtual device.
    """

    def __init__(
        self,
        scenario: Scenario,
        link: EstimatorLink,
        seed: int = 0,
        record_video: bool = False,
        progress: bool = True,
        clock: Clock | None = None,
        on_observation: Callable[[Observation], None] | None = None,
        all_cameras: bool = False,
        replay_budget_bytes: int = REPLAY_BUDGET_BYTES,
        master: OutsideMaster | None = None,
    ) -> None:
        self.scn = scenario
        self.seed = seed
        self.record_video = record_video
        self.progress = progress
        self.dt = scenario.timestep_s
        # physics only: the camera thread renders from snapshots (teleop.camera_pipeline)
        self.sim = SlaveSimulation(scenario.scene(), seed=seed, render=False)
        self.controller = CartesianImpedanceController(self.sim.slave_model, scenario.controller)
        # an outside program's handle (`--master zenoh`), or the virtual device the
        # scripted operator holds
        self.outside = master is not None
        self.master: MasterDevice = master or MasterDevice(scenario.master)
        self.operator = ScriptedOperator(scenario.parsed_task(), scenario.operator)
        self.scaling = MotionScaling(scenario.scaling)
        self.slave_limits = scenario.slave_target_limits()
        self._check_start_inside(self.sim.tip_position_m())
        self.smoother = RuckigSmoother(
            scenario.smoothing, self.dt, initial_position=self.sim.tip_position_m()
        )
        # Start the master where it maps onto the slave's tool tip (clipped into its
        # workspace), so the run begins without a jump; ruckig absorbs any remainder.
        x_m0 = (
            self.scaling.R_master_slave
            @ (self.sim.tip_position_m() - np.asarray(scenario.scaling.offset_m))
            / self.scaling.k_p
        )
        x_m0 = np.clip(x_m0, scenario.master.workspace_min_m, scenario.master.workspace_max_m)
        self.master.reset(x_m0)
        self.feedback = ForceFeedback(
            scenario.feedback, self.scaling.k_f, self.scaling.k_p, self.dt
        )
        self.observer = PassivityObserver(self.scaling.k_f, self.scaling.k_p, self.dt)
        self.clock = clock or make_clock(scenario.clock, self.dt)
        self.supervisor = Supervisor(
            link,
            timeout_s=scenario.clock.estimate_timeout_s,
            replay_budget_bytes=replay_budget_bytes,
            notify=_notify_stderr,
        )
        cam = scenario.cameras[scenario.estimator.camera]
        self.camera = cam.name
        self.obs_every = max(1, int(round(1.0 / (cam.fps * self.dt))))
        # realtime: estimates apply on arrival, plus the stated latency if any
        self.delay: DelayLine[tuple[WrenchEstimate, float, float]] = DelayLine(
            (scenario.clock.latency_ms or 0.0) * 1e-3
        )
        # lockstep: estimate j applies `latency_ticks` after frame j's capture tick
        latency_s, kind = lockstep_latency_s(scenario.clock, self.obs_every * self.dt)
        self.latency_ticks = math.ceil(latency_s / self.dt - 1e-9)
        self.latency_model: dict[str, Any] = (
            {"kind": "measured", "added_ms": (scenario.clock.latency_ms or 0.0)}
            if scenario.clock.kind == "realtime"
            else {
                "kind": kind,
                "latency_ms": latency_s * 1e3,
                "ticks": self.latency_ticks,
                "applied_after_ms": self.latency_ticks * self.dt * 1e3,
            }
        )
        self.on_observation = on_observation
        self.all_cameras = all_cameras
        # bilateral passivity: the slave-side controller, trading energy with the master
        # port's ledger; the slave's news reaches the master with the estimates' delay
        pc = scenario.feedback.passivity
        self.slave_pc: SlavePassivityController | None = None
        self.slave_observer = EstimateForceObserver(pc.max_contact_stiffness_N_per_m)
        if pc.active_mode == "bilateral":
            delay_ticks = (
                self.latency_ticks
                if scenario.clock.kind != "realtime"
                else math.ceil(
                    ((scenario.clock.latency_ms or 0.0) * 1e-3 + self.obs_every * self.dt) / self.dt
                    - 1e-9
                )
            )
            self.slave_pc = SlavePassivityController(
                pc,
                self.feedback.passivity,
                self.scaling.k_f,
                self.scaling.k_p,
                self.dt,
                delay_ticks,
            )

    def close(self) -> None:
        self.sim.close()
        self.supervisor.close()

    def _camera(self, realtime: bool) -> CameraPipeline:
        """The camera thread of one run (rendering, the recorder's hook, publishing)."""
        return CameraPipeline(
            self.sim.make_renderer,
            None if self.all_cameras else self.camera,
            publish=lambda obs: self.supervisor.publish(obs, obs.sim_time_s),
            on_observation=self.on_observation,
            keep_frames=self.record_video,
            # realtime drops a frame rather than fall behind; lockstep keeps every one
            max_queue=REALTIME_FRAME_QUEUE if realtime else 0,
            track_done=not realtime,  # only lockstep waits for a frame
        )

    def _check_start_inside(self, tip_m: np.ndarray) -> None:
        """Refuse slave limits that exclude where the tool tip starts: the first target would
        jump onto them at full speed (the smoothed reference and the tip overshooting)."""
        lim = self.slave_limits
        if lim.clamp(tip_m).limited:
            mm = ", ".join(f"{1e3 * v:.1f}" for v in tip_m)
            lo = ", ".join(f"{1e3 * v:.1f}" for v in lim.lower_m)
            hi = ", ".join(f"{1e3 * v:.1f}" for v in lim.upper_m)
            raise ConfigError(
                self.scn.source,
                "slave_limits",
                f"the tool tip starts at [{mm}] mm, outside the limits [{lo}] to [{hi}] mm: "
                "the first target would jump onto them; widen the box to include the start",
            )

    def run(self) -> RunLog:
        scn, sim, dt = self.scn, self.sim, self.dt
        n = int(round(scn.run_duration_s() / dt))
        m_obs = (n + self.obs_every - 1) // self.obs_every
        # np.full writes every page now: np.zeros' lazily mapped pages would fault in one by one
        # inside the ticks (and read as memory growth in a soak)
        z3 = lambda: np.full((n, 3), 0.0)  # noqa: E731
        log = RunLog(
            dt_s=dt,
            t_s=np.arange(n) * dt,
            x_master_m=z3(),
            v_master_m_s=z3(),
            f_hand_N=z3(),
            f_display_N=z3(),
            f_ideal_N=z3(),
            f_env_N=z3(),
            x_target_m=z3(),
            x_ref_m=z3(),
            x_tool_m=z3(),
            v_tool_m_s=z3(),
            wrench_true=np.full((n, 6), 0.0),
            wrench_held=np.full((n, 6), np.nan),
            R_world_sensor=np.full((n, 3, 3), 0.0),
            estimate_age_s=np.full(n, np.nan),
            energy_J=np.full(n, 0.0),
            pc_active=np.full(n, False),
            slave_limited=np.full(n, False),
            slave_drift_m=z3(),
            slave_pc_active=np.full(n, False),
            pc_damping=np.full(n, 0.0),
            phase=[""] * n,
            tick_wall_s=np.full(n, 0.0),
            obs_t_s=np.zeros(m_obs),
            obs_wrench_true=np.zeros((m_obs, 6)),
            obs_wrench_est=np.full((m_obs, 6), np.nan),
            obs_latency_wall_s=np.full(m_obs, np.nan),
            obs_delay_sim_s=np.full(m_obs, np.nan),
        )
        realtime = scn.clock.kind == "realtime"
        obs_seq_time: dict[int, tuple[float, float]] = {}  # seq -> (sim t, wall captured)
        # lockstep: frames whose estimates are still to apply, (seq, due tick, capture t)
        pending: collections.deque[tuple[int, int, float]] = collections.deque()
        due: list[tuple[WrenchEstimate, float, float]] = []
        # seq -> (R_world_sensor, tool motion over the frame, tool position) for the energy
        # ledgers of the two-port observer and the slave-side controller
        obs_pose: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        sim.set_jaw(open_=False)
        st = sim.state()
        self.supervisor.reset()
        camera = self._camera(realtime)
        clock = self.clock
        bar = tqdm(
            total=n,
            desc=f"{scn.name} [{scn.estimator.name}]",
            unit="tick",
            disable=not self.progress,
            file=sys.stderr,
            mininterval=0.5,
            leave=False,
        )
        wall0 = time.perf_counter()
        clock.start(expected_ticks=n)
        abandoned = True
        try:
            self._ticks(n, log, camera, pending, due, obs_seq_time, obs_pose, st, bar)
            camera.drain()  # every frame out (the recorder has them all)
            # lockstep: the last frames' estimates fall due after the run's end; collect
            # them, so every answer is counted and scored, though none reaches the master
            for j, _, t_obs in pending:
                if camera.wait(j):
                    late = self.supervisor.collect_lockstep(j, t_obs)
                    if late is not None and 0 <= late.seq < len(log.obs_t_s):
                        log.obs_wrench_est[late.seq] = late.wrench  # scored, never applied
            abandoned = False
        finally:
            camera.close(discard=abandoned)  # an error or a stop: render no more frames
            bar.close()
        log.video_frames, log.video_t_s = camera.frames, camera.frame_times_s
        log.camera_stats = {
            "frames": camera.stats.frames,
            "published": camera.stats.published,
            "dropped": camera.stats.dropped,
            "render_p50_ms": percentile_ms(camera.stats.render_s, 50),
            "render_p99_ms": percentile_ms(camera.stats.render_s, 99),
            "publish_p50_ms": percentile_ms(camera.stats.publish_s, 50),
        }
        log.latency_model = dict(self.latency_model)
        log.wall_s = time.perf_counter() - wall0
        log.clock_stats = clock.stats().to_dict()
        log.feedback_stats = self.feedback.stats.to_dict()
        log.supervisor = self.supervisor.describe()
        link = self.supervisor.link
        log.link_stats = link.stats.summary()
        log.estimator_pid = link.pid
        endpoints = getattr(link, "endpoints", None)
        log.estimator_endpoint = endpoints[0] if endpoints else None
        log.master_limited_steps = int(getattr(self.master, "force_limited_steps", 0))
        log.master_link = (
            self.master.describe()
            if isinstance(self.master, OutsideMaster)
            else {**dict.fromkeys(OUTSIDE_MASTER_KEYS), "kind": "scripted"}
        )
        log.grasp_slips = int(sim.tissue.grasp_slips)
        spc = self.slave_pc
        if spc is not None:
            log.slave_passivity = {
                "observer": self.scn.feedback.passivity.slave_observer,
                "delay_ticks": spc.delay_ticks,
                "active_fraction": spc.active_fraction,
                "drawn_from_master_J": spc.drawn_J,
                "sent_to_master_J": spc.sent_J,
                "in_transit_J": spc.in_transit_J,
                "min_tank_J": spc.min_tank_J,
                "max_drift_m": spc.max_drift_m,
            }
        return log

    def _ticks(
        self,
        n: int,
        log: RunLog,
        camera: CameraPipeline,
        pending: collections.deque[tuple[int, int, float]],
        due: list[tuple[WrenchEstimate, float, float]],
        obs_seq_time: dict[int, tuple[float, float]],
        obs_pose: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]],
        st: SlaveState,
        bar: tqdm[Any],
    ) -> None:
        """The n ticks of a run; each does only the tick (the camera thread renders)."""
        scn, sim, dt, clock = self.scn, self.sim, self.dt, self.clock
        R_ms = self.scaling.R_master_slave
        realtime = scn.clock.kind == "realtime"
        m_obs = len(log.obs_t_s)
        held = np.full(6, np.nan)
        jaw_open = False
        last_obs_tip = st.tip_pos_m.copy()
        no_hand = np.zeros(3)
        spc, slave_obs = self.slave_pc, self.slave_observer
        true_slave_force = scn.feedback.passivity.slave_observer == "true_force"
        if spc is not None:
            spc.reset()
            slave_obs.reset()
        drift = np.zeros(3)
        for k in range(n):
            t = k * dt
            tick0 = time.perf_counter()
            with clock.section("master"):
                R_master_sensor = R_ms @ st.rotation_world_sensor
                if self.outside:  # the outside hand's force is not known here
                    f_hand = no_hand
                else:
                    f_hand = self.operator.step(
                        self.master.position_m,
                        self.master.velocity_m_per_s,
                        self.master.applied_force_N,
                        t,
                        dt,
                    )
                fb = self.feedback.step(t, R_master_sensor, self.master.velocity_m_per_s, f_hand)
                if not self.outside:
                    self.master.set_grasp(self.operator.grasp_closed)
                self.master.step(f_hand, fb.force_N, dt)
                self.feedback.record_applied(
                    self.master.applied_force_N,
                    self.master.port_velocity_m_per_s,
                    f_hand,
                    st.force_world_N,
                    st.tip_vel_m_s,
                )
                if self.master.grasp_closed == jaw_open:  # button state changed
                    jaw_open = not self.master.grasp_closed
                    sim.set_jaw(open_=jaw_open)
            with clock.section("ruckig"):
                x_target = self.scaling.slave_target(self.master.position_m)
                # bounded on the slave side before smoothing, so the reference stays inside
                x_cmd = self.slave_limits.clamp(x_target)
                ref = self.smoother.update(x_cmd.position_m)
                x_ref, v_ref = ref.position[:3], ref.velocity[:3]
                slave_active = False
                if spc is not None:  # the slave side of bilateral passivity
                    f_port = st.force_world_N if true_slave_force else slave_obs.force(st.tip_pos_m)
                    act = spc.command(x_ref, v_ref, f_port, st.tip_vel_m_s)
                    x_ref, v_ref, drift = act.position_m, act.velocity_m_per_s, act.drift_m
                    slave_active = act.active
            with clock.section("control"):
                tau = self.controller.torque(
                    st.q, st.dq, PoseReference(x_ref, DOWN, v_ref, np.zeros(3))
                )
            with clock.section("physics"):
                sim.step(tau)
                st = sim.state()
            f_env = st.force_world_N
            if spc is not None:
                spc.record(
                    f_env if true_slave_force else slave_obs.force(st.tip_pos_m),
                    st.tip_vel_m_s,
                )
            energy = self.observer.update(
                f_hand, self.master.port_velocity_m_per_s, f_env, st.tip_vel_m_s
            )
            if k % self.obs_every == 0:
                j = k // self.obs_every
                with clock.section("camera"):  # a snapshot; the camera thread renders it
                    camera.submit(
                        FrameJob(
                            j,
                            t,
                            sim.snapshot(),
                            time.time(),
                            st.x_tool,
                            st.q,
                            st.dq,
                            st.tau,
                            st.wrench_measured,
                            scn.name,
                        )
                    )
                obs_seq_time[j] = (t, time.perf_counter())
                log.obs_t_s[j] = t
                obs_pose[j] = (
                    st.rotation_world_sensor,
                    st.tip_pos_m - last_obs_tip,
                    st.tip_pos_m.copy(),
                )
                last_obs_tip = st.tip_pos_m.copy()
                log.obs_wrench_true[j] = st.wrench_sensor
                if not realtime:
                    pending.append((j, k + self.latency_ticks, t))
            with clock.section("estimator"):
                if realtime:
                    for est in self.supervisor.collect_realtime(t):
                        if est.seq in obs_seq_time:
                            self.delay.push((est, obs_seq_time[est.seq][0], time.perf_counter()), t)
                    arrived = self.delay.pop_due(t)
                else:  # the estimates due now; the loop waits only for one not there yet
                    due.clear()
                    while pending and pending[0][1] <= k:
                        j, _, t_obs = pending.popleft()
                        if camera.wait(j):
                            # outages are booked at the frame's time, as the frame that failed
                            answer = self.supervisor.collect_lockstep(j, t_obs)
                            if answer is not None:
                                due.append((answer, t_obs, time.perf_counter()))
                    arrived = due
                for est, t_obs, _ in arrived:
                    if 0 <= est.seq < m_obs:
                        log.obs_wrench_est[est.seq] = est.wrench
                        sent_wall = obs_seq_time.get(est.seq, (t_obs, np.nan))[1]
                        log.obs_latency_wall_s[est.seq] = time.perf_counter() - sent_wall
                        log.obs_delay_sim_s[est.seq] = t - t_obs
                    if self.feedback.submit(est.wrench, t_obs, t):
                        held = np.asarray(est.wrench, dtype=float)
                        info = obs_pose.get(est.seq)
                        if info is not None:
                            self.feedback.book_slave_port(est.wrench, info[0], info[1])
                            if spc is not None:
                                slave_obs.update(info[0] @ held[:3], info[2])
            log.x_master_m[k] = self.master.position_m
            log.v_master_m_s[k] = self.master.port_velocity_m_per_s
            log.f_hand_N[k] = f_hand
            log.f_display_N[k] = clip_norm(fb.force_N, scn.master.force_limit_N)
            log.f_ideal_N[k] = self.scaling.k_f * (R_ms @ f_env)
            log.f_env_N[k] = f_env
            log.x_target_m[k] = x_target
            log.slave_limited[k] = x_cmd.limited
            log.x_ref_m[k] = x_ref
            log.slave_drift_m[k] = drift
            log.slave_pc_active[k] = slave_active
            log.x_tool_m[k] = st.tip_pos_m
            log.v_tool_m_s[k] = st.tip_vel_m_s
            log.wrench_true[k] = st.wrench_sensor
            if not self.supervisor.up:
                held = np.full(6, np.nan)  # no estimate is applied during an outage
                if spc is not None:
                    slave_obs.reset()  # nor seen by the slave side
            log.wrench_held[k] = held
            log.R_world_sensor[k] = st.rotation_world_sensor
            log.estimate_age_s[k] = fb.estimate_age_s
            log.energy_J[k] = energy
            log.pc_active[k] = fb.passivity.active
            log.pc_damping[k] = fb.passivity.damping_N_s_per_m
            log.phase[k] = "outside" if self.outside else self.operator.phase
            log.tick_wall_s[k] = time.perf_counter() - tick0
            clock.tick()
            if k % 100 == 99:
                bar.update(100)
