"""The simulated slave: MuJoCo physics of arm, instrument and tissue behind a small API."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from robots.cameras import CameraRig
from robots.scene_builder import (
    INSTRUMENT_BODY,
    SENSOR_SITE,
    TIP_SITE,
    SceneModel,
    build_scene,
    tissue_to_world,
)
from robots.scene_config import FLEX_RADIUS_M, SceneConfig
from robots.slave_model import SlaveModel
from robots.tissue import TissueContactState, TissueLayer
from robots.tool_data import tool_vector
from robots.wrench_sensor import WorldWrench, external_wrench_on_bodies, to_sensor_frame

JAW_CLOSED_RAD = 0.05  # jaws count as closed below this opening [rad]
#: Physics time the scene runs at `reset` with the arm and jaws held, before the clock starts
#: at 0. The bonded layer has no sag to settle (it starts flat and unloaded), so none by
#: default; kept for scenes that start in contact.
TISSUE_SETTLE_S = 0.0


@dataclass(frozen=True)
class SlaveState:
    """What the slave's encoders, F/T sensor and the simulator's ground truth say now."""

    time_s: float
    q: np.ndarray  # (n,) [rad]
    dq: np.ndarray  # (n,) [rad/s]
    tau: np.ndarray  # (n,) applied motor torques [N m]
    tip_pos_m: np.ndarray  # (3,) world
    tip_vel_m_s: np.ndarray  # (3,) world
    rotation_world_sensor: np.ndarray  # (3, 3)
    wrench_sensor: np.ndarray  # (6,) true interaction wrench in the sensor frame [N, N m]
    wrench_measured: np.ndarray  # (6,) the same with sensor noise
    force_world_N: np.ndarray  # (3,) force of the environment on the instrument, world
    x_tool: np.ndarray  # (8,)
    jaw_opening: float  # 1 open, 0 closed
    grasping: bool


@dataclass(frozen=True)
class RenderSnapshot:
    """What a camera frame needs of the simulation at its capture instant: a copy, so the
    frame can be rendered later, on another thread, while the physics goes on.

    Attributes:
        time_s: Simulated capture time [s].
        qpos: The physics model's joint positions then (a copy).
        tissue: The tissue's contact state then (replaced, never changed, by later steps).
    """

    time_s: float
    qpos: np.ndarray
    tissue: TissueContactState


class SceneRenderer:
    """Renders a scene's cameras from `RenderSnapshot`s: the render model posed as the
    snapshot says, the tissue surface deflected by its contact state.

    It owns its GL contexts and render data, so build it on the thread that renders (an
    OpenGL context is current on one thread) and close it there.

    Args:
        scene: The built scene (its render model and tissue mesh).
        config: The scene configuration (the cameras, the tissue pose).
        tissue: The simulation's tissue layer (its constant material and cell sizes).
    """

    def __init__(self, scene: SceneModel, config: SceneConfig, tissue: TissueLayer) -> None:
        self.scene = scene
        self.config = config
        self._tissue = tissue
        self.data = mujoco.MjData(scene.render_model)
        self.cameras = CameraRig(scene.render_model, config.cameras)

    def pose(self, snap: RenderSnapshot) -> mujoco.MjData:
        """The render data posed as `snap` says (kinematics, cameras, deflected surface)."""
        rm, rd = self.scene.render_model, self.data
        rd.qpos[:] = snap.qpos
        rd.time = snap.time_s
        mujoco.mj_kinematics(rm, rd)
        mujoco.mj_camlight(rm, rd)
        surface_vertices(self.scene, self.config, self._tissue, snap.tissue, rd.flexvert_xpos)
        return rd

    def render(self, snap: RenderSnapshot, camera: str | None = None) -> list[np.ndarray]:
        """uint8 RGB frames (H, W, 3) of every camera (or one) at `snap`."""
        return self.cameras.render(self.pose(snap), camera)

    def close(self) -> None:
        """Release the GL contexts (on the thread that made them)."""
        self.cameras.close()


def surface_vertices(
    scene: SceneModel,
    config: SceneConfig,
    tissue: TissueLayer,
    state: TissueContactState,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """World positions (m, 3) of the tissue surface mesh's vertices under contact `state` [m]."""
    xy = scene.mesh_xy
    rest = np.column_stack([xy, np.zeros(len(xy))])
    pos = tissue_to_world(config.tissue, rest + tissue.surface_displacement(xy, state))
    pos[:, 2] -= FLEX_RADIUS_M
    if out is None:
        return pos
    out[:] = pos
    return out


class SlaveSimulation:
    """MuJoCo simulation of the slave; torques in, state, wrench and frames out.

    Args:
        config: Scene configuration.
        seed: Seeds sensor noise and the model-mismatch pattern.
        render: Create the camera renderers (False for physics-only runs).
    """

    def __init__(self, config: SceneConfig, seed: int = 0, render: bool = True) -> None:
        self.config = config
        self.scene: SceneModel = build_scene(config, seed=seed)
        self.model = self.scene.model
        self.data = mujoco.MjData(self.model)
        self.slave_model = SlaveModel(config.arm, config.instrument)
        self.rng = np.random.default_rng(seed)
        self.tissue = TissueLayer(
            config.tissue,
            config.instrument,
            self.model,
            self.scene.jaw_body_ids,
            self.scene.jaw_qpos_ids,
            self.scene.face_cells_local,
            self.scene.face_cell_half,
            self.model.body(INSTRUMENT_BODY).id,
        )
        self._inst_id = self.model.body(INSTRUMENT_BODY).id
        self._sensor_site = self.model.site(SENSOR_SITE).id
        self._tip_site = self.model.site(TIP_SITE).id
        self._jaw_target = 0.0
        self._tau = np.zeros(len(self.scene.arm_dof_ids))
        self._renderer = SceneRenderer(self.scene, config, self.tissue) if render else None
        self.reset()

    @property
    def cameras(self) -> CameraRig | None:
        """The cameras of this simulation's own renderer (None with render=False)."""
        return None if self._renderer is None else self._renderer.cameras

    @property
    def n_arm(self) -> int:
        return len(self.scene.arm_dof_ids)

    @property
    def time_s(self) -> float:
        return float(self.data.time)

    def reset(self, q: np.ndarray | None = None, settle_s: float = TISSUE_SETTLE_S) -> None:
        """Back to the home configuration (or q), jaws closed, tissue at rest, time 0.

        Args:
            q: Arm configuration (n_arm,) [rad]; the home configuration if None.
            settle_s: Physics time the scene runs first with the arm and jaws held where
                they are (`TISSUE_SETTLE_S`, 0: none).
        """
        if not settle_s >= 0.0:
            raise ValueError(f"settle_s must be >= 0, got {settle_s!r}")
        mujoco.mj_resetData(self.model, self.data)
        self.tissue.reset()
        q0 = self.slave_model.q_home if q is None else np.asarray(q, dtype=float)
        self.data.qpos[self.scene.arm_qpos_ids] = q0
        self._tau = np.zeros(self.n_arm)
        self.set_jaw(open_=False)
        mujoco.mj_forward(self.model, self.data)
        held = np.concatenate([self.scene.arm_qpos_ids, self.scene.jaw_qpos_ids])
        held_dof = np.concatenate([self.scene.arm_dof_ids, self.scene.jaw_dof_ids])
        pose = self.data.qpos[held].copy()
        for _ in range(round(settle_s / self.model.opt.timestep)):
            self._physics_step()
            self.data.qpos[held] = pose
            self.data.qvel[held_dof] = 0.0
        self.data.qacc_warmstart[:] = 0.0
        self.data.time = 0.0
        mujoco.mj_forward(self.model, self.data)
        self.tissue.wrench(self.data)

    def set_jaw(self, open_: bool) -> None:
        """Command the grasper open or closed; closing on tissue grasps it."""
        target = self.config.instrument.jaw_open_rad if open_ else 0.0
        was_open = self._jaw_target > 0.0
        self._jaw_target = target
        self.data.ctrl[self.scene.jaw_actuator_ids] = target
        if open_ and self.tissue.grasped:
            self.tissue.release()
        elif not open_ and was_open:
            self._pending_grasp = True

    _pending_grasp = False

    def step(self, tau: np.ndarray, n: int = 1) -> None:
        """Apply arm torques tau (n_arm,) [N m] for n physics steps."""
        tau = np.asarray(tau, dtype=float)
        lim = self.slave_model.effort_limit_Nm
        self._tau = np.clip(tau, -lim, lim)
        self.data.ctrl[self.scene.arm_actuator_ids] = self._tau
        for _ in range(n):
            self._physics_step()
            if (
                self._pending_grasp
                and self.jaw_opening() * self.config.instrument.jaw_open_rad < JAW_CLOSED_RAD
            ):
                self._pending_grasp = False
                self.tissue.try_grasp(self.data)

    def _physics_step(self) -> None:
        """One MuJoCo step with the tissue's wrench computed at the step's positions."""
        mujoco.mj_step1(self.model, self.data)
        self.tissue.apply(self.data)
        mujoco.mj_step2(self.model, self.data)

    # --- readings ---------------------------------------------------------------------------
    def q(self) -> np.ndarray:
        return self.data.qpos[self.scene.arm_qpos_ids].copy()

    def dq(self) -> np.ndarray:
        return self.data.qvel[self.scene.arm_dof_ids].copy()

    def jaw_opening(self) -> float:
        """Mean jaw angle over the open angle: 1 open, 0 closed."""
        ang = float(np.mean(self.data.qpos[self.scene.jaw_qpos_ids]))
        return float(np.clip(ang / self.config.instrument.jaw_open_rad, 0.0, 1.0))

    def tip_position_m(self) -> np.ndarray:
        return self.data.site_xpos[self._tip_site].copy()

    def sensor_rotation(self) -> np.ndarray:
        return self.data.site_xmat[self._sensor_site].reshape(3, 3).copy()

    def jaw_centre_m(self) -> np.ndarray:
        """Midpoint of the closed jaws, where grasped tissue is held [m]."""
        geo = self.slave_model.geometry
        mid = 0.5 * (geo.jaw_base_m + geo.tip_m)
        s = self._sensor_site
        return self.data.site_xpos[s] + self.sensor_rotation()[:, 2] * mid

    def interaction_wrench(self) -> tuple[np.ndarray, np.ndarray]:
        """(wrench in sensor frame (6,), force on the instrument in world (3,))."""
        origin = self.data.site_xpos[self._sensor_site]
        rigid = external_wrench_on_bodies(
            self.model, self.data, self.scene.instrument_body_ids, origin
        )
        t = self.tissue.state
        w = WorldWrench(
            rigid.force_N + t.force_N,
            rigid.torque_Nm + np.cross(t.point_m - origin, t.force_N),
        )
        return to_sensor_frame(w, self.sensor_rotation()), w.force_N

    def state(self) -> SlaveState:
        """Everything a tick needs, read once."""
        wrench, f_world = self.interaction_wrench()
        sc = self.config.sensor
        noise = np.concatenate(
            [
                self.rng.normal(0.0, sc.force_noise_std_N, 3)
                if sc.force_noise_std_N
                else np.zeros(3),
                self.rng.normal(0.0, sc.torque_noise_std_Nm, 3)
                if sc.torque_noise_std_Nm
                else np.zeros(3),
            ]
        )
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(
            self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, self._tip_site, vel, 0
        )
        rot = self.sensor_rotation()
        tip = self.tip_position_m()
        opening = self.jaw_opening()
        return SlaveState(
            time_s=self.time_s,
            q=self.q(),
            dq=self.dq(),
            tau=self._tau.copy(),
            tip_pos_m=tip,
            tip_vel_m_s=vel[3:].copy(),
            rotation_world_sensor=rot,
            wrench_sensor=wrench,
            wrench_measured=wrench + noise,
            force_world_N=f_world,
            x_tool=tool_vector(tip, rot, opening),
            jaw_opening=opening,
            grasping=self.tissue.grasped,
        )

    def snapshot(self) -> RenderSnapshot:
        """What a frame of now needs, copied (cheap: the joint positions and a reference to
        the tissue's contact state), for a `SceneRenderer` to render later."""
        return RenderSnapshot(self.time_s, self.data.qpos.copy(), self.tissue.state)

    def make_renderer(self) -> SceneRenderer:
        """A renderer of this scene for another thread (build and close it there)."""
        return SceneRenderer(self.scene, self.config, self.tissue)

    def render(self, camera: str | None = None) -> list[np.ndarray]:
        """uint8 RGB frames (H, W, 3) of every camera (or one), now."""
        if self._renderer is None:
            raise RuntimeError("this simulation was created with render=False")
        return self._renderer.render(self.snapshot(), camera)

    def render_data(self) -> mujoco.MjData:
        """The render model posed as the physics is now, the tissue surface deflected."""
        if self._renderer is None:
            raise RuntimeError("this simulation was created with render=False")
        return self._renderer.pose(self.snapshot())

    def surface_vertices_m(self, out: np.ndarray | None = None) -> np.ndarray:
        """World positions (m, 3) of the tissue surface mesh's vertices, deflected now [m]."""
        return surface_vertices(self.scene, self.config, self.tissue, self.tissue.state, out)

    def close(self) -> None:
        """Release the renderers."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> SlaveSimulation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
