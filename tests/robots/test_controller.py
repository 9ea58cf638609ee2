"""The Cartesian impedance controller makes the tool tip follow a 6-D reference."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from robots.impedance_controller import CartesianImpedanceController, PoseReference
from robots.scene_config import ArmConfig, InstrumentConfig, SceneConfig
from robots.simulation import SlaveSimulation
from robots.slave_model import SlaveModel

from .conftest import DOWN

SETTLE_TOL_M = 0.5e-3  # position error after settling [m]
SETTLE_TOL_RAD = 5e-3  # orientation error after settling [rad]


@pytest.mark.parametrize("robot", ["panda", "ur5"])
def test_step_response_settles_in_free_space(robot: str) -> None:
    """A 3 cm / 0.2 rad step of the reference settles within tolerance in 1.5 s, no contact."""
    sim = SlaveSimulation(SceneConfig(arm=ArmConfig(name=robot)), render=False)
    ctl = CartesianImpedanceController(sim.slave_model)
    p0 = sim.tip_position_m()
    target = p0 + np.array([0.02, -0.02, 0.01])
    rot = pin.exp3(np.array([0.0, 0.0, 0.2])) @ DOWN
    ref = PoseReference.still(target, rot)
    peak = 0.0
    for _ in range(1500):
        sim.step(ctl.torque(sim.q(), sim.dq(), ref))
        peak = max(peak, float(np.linalg.norm(sim.tip_position_m() - p0)))
        assert sim.state().wrench_sensor.any() == False  # noqa: E712  free space, no contact
    e = ctl.pose_error(sim.q(), ref)
    sim.close()
    assert np.linalg.norm(e[:3]) < SETTLE_TOL_M
    assert np.linalg.norm(e[3:]) < SETTLE_TOL_RAD
    assert peak < 1.3 * np.linalg.norm(target - p0)  # overshoot below 30 %


def test_zero_error_at_reference_gives_gravity_torque() -> None:
    """At the reference and at rest, the command is the gravity torque (plus posture)."""
    sim = SlaveSimulation(SceneConfig(), render=False)
    ctl = CartesianImpedanceController(sim.slave_model)
    q = sim.slave_model.q_home
    pose = sim.slave_model.tip_pose(q)
    tau = ctl.torque(q, np.zeros_like(q), PoseReference.still(pose.position_m, pose.rotation))
    assert np.allclose(tau, sim.slave_model.gravity(q), atol=1e-9)
    sim.close()


@pytest.mark.parametrize("arm", ["panda", "ur5"])
def test_one_pinocchio_pass_gives_the_four_terms_of_four_passes(arm: str) -> None:
    """`control_terms` (computeAllTerms, once per tick) equals the tip pose, Jacobian,
    nonlinear effects and mass matrix computed one by one."""
    m = SlaveModel(ArmConfig(name=arm), InstrumentConfig())
    rng = np.random.default_rng(3)
    q = m.q_home + rng.normal(0.0, 0.2, m.nq)
    dq = rng.normal(0.0, 0.5, m.nv)
    pose, jac, nle, mass = m.control_terms(q, dq)
    ref = m.tip_pose(q)
    assert np.allclose(pose.position_m, ref.position_m, atol=1e-12)
    assert np.allclose(pose.rotation, ref.rotation, atol=1e-12)
    assert np.allclose(jac, m.tip_jacobian(q), atol=1e-12)
    assert np.allclose(nle, m.nonlinear_effects(q, dq), atol=1e-12)
    assert np.allclose(mass, m.mass_matrix(q), atol=1e-12) and np.allclose(mass, mass.T)
