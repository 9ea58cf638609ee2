"""Pinocchio (the controller's model) and MuJoCo (the simulated arm) agree."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from robots.scene_builder import TIP_SITE
from robots.scene_config import ArmConfig, SceneConfig
from robots.simulation import SlaveSimulation

POSE_TOL_M = 1e-9  # tool-tip position [m]
ROT_TOL = 1e-9  # rotation matrix entries [-]
JAC_TOL = 1e-9  # Jacobian entries [m/rad, -]
MASS_TOL = 1e-9  # mass-matrix entries [kg m^2]
GRAVITY_TOL_NM = 1e-9  # gravity torques [N m]


@pytest.fixture(params=["panda", "ur5"])
def sim(request: pytest.FixtureRequest) -> SlaveSimulation:
    # The nominal arm: no friction, no mass mismatch (the defaults make the true arm differ).
    exact = ArmConfig(
        name=request.param, joint_friction_Nm=0.0, joint_damping_Nms=0.0, mass_mismatch=0.0
    )
    s = SlaveSimulation(SceneConfig(arm=exact), render=False)
    yield s
    s.close()


def _random_configs(sim: SlaveSimulation, n: int = 5) -> list[np.ndarray]:
    rng = np.random.default_rng(1)
    lo, hi = sim.slave_model.q_lower, sim.slave_model.q_upper
    lo = np.maximum(lo, -3.0)
    hi = np.minimum(hi, 3.0)
    return [rng.uniform(lo, hi) for _ in range(n)]


def _set(sim: SlaveSimulation, q: np.ndarray) -> None:
    sim.reset(q)  # jaws closed, zero velocity
    mujoco.mj_forward(sim.model, sim.data)


def test_tool_tip_pose_agrees(sim: SlaveSimulation) -> None:
    """The tool-tip frame has the same pose in both models for random configurations."""
    for q in _random_configs(sim):
        _set(sim, q)
        pose = sim.slave_model.tip_pose(q)
        site = sim.model.site(TIP_SITE).id
        assert np.abs(pose.position_m - sim.data.site_xpos[site]).max() < POSE_TOL_M
        assert np.abs(pose.rotation - sim.data.site_xmat[site].reshape(3, 3)).max() < ROT_TOL


def test_tip_jacobian_agrees(sim: SlaveSimulation) -> None:
    """The world-aligned tool-tip Jacobian of Pinocchio equals MuJoCo's site Jacobian."""
    for q in _random_configs(sim):
        _set(sim, q)
        jp = np.zeros((3, sim.model.nv))
        jr = np.zeros((3, sim.model.nv))
        mujoco.mj_jacSite(sim.model, sim.data, jp, jr, sim.model.site(TIP_SITE).id)
        dofs = sim.scene.arm_dof_ids
        j_mj = np.vstack([jp[:, dofs], jr[:, dofs]])
        assert np.abs(sim.slave_model.tip_jacobian(q) - j_mj).max() < JAC_TOL


def test_tip_jacobian_matches_finite_differences(sim: SlaveSimulation) -> None:
    """The linear part of the Jacobian is the derivative of the tip position."""
    q = _random_configs(sim, 1)[0]
    J = sim.slave_model.tip_jacobian(q)
    h = 1e-6
    for i in range(sim.slave_model.nv):
        dq = np.zeros_like(q)
        dq[i] = h
        p1 = sim.slave_model.tip_pose(q + dq).position_m
        p0 = sim.slave_model.tip_pose(q - dq).position_m
        assert np.allclose((p1 - p0) / (2 * h), J[:3, i], atol=1e-6)


def test_mass_matrix_agrees(sim: SlaveSimulation) -> None:
    """The arm block of MuJoCo's inertia matrix (jaws closed) equals Pinocchio's CRBA."""
    for q in _random_configs(sim):
        _set(sim, q)
        M = np.zeros((sim.model.nv, sim.model.nv))
        mujoco.mj_fullM(sim.model, sim.data, M)
        dofs = sim.scene.arm_dof_ids
        assert np.abs(M[np.ix_(dofs, dofs)] - sim.slave_model.mass_matrix(q)).max() < MASS_TOL


def test_gravity_torques_agree(sim: SlaveSimulation) -> None:
    """MuJoCo's bias force at rest equals Pinocchio's generalized gravity."""
    for q in _random_configs(sim):
        _set(sim, q)
        g_mj = sim.data.qfrc_bias[sim.scene.arm_dof_ids]
        assert np.abs(g_mj - sim.slave_model.gravity(q)).max() < GRAVITY_TOL_NM


def test_render_model_is_posed_by_the_physics_qpos(sim: SlaveSimulation) -> None:
    """The render model (physics + tissue mesh) has the same joints: a physics qpos puts every
    body where the physics model has it, so frames show the simulated state."""
    rm = sim.scene.render_model
    assert rm.nq == sim.model.nq and rm.nbody == sim.model.nbody
    for q in _random_configs(sim):
        _set(sim, q)
        rd = sim.render_data() if sim.cameras is not None else None
        if rd is None:
            rd = mujoco.MjData(rm)
            rd.qpos[:] = sim.data.qpos
            mujoco.mj_kinematics(rm, rd)
        np.testing.assert_allclose(rd.xpos, sim.data.xpos, atol=1e-12)
