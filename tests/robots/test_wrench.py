"""The F/T reading: compressive on pressing, silent in free motion, balanced by the tissue."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from robots.contact_mechanics import bonded_punch_force_N
from robots.scene_config import ArmConfig, SceneConfig, SensorConfig
from robots.simulation import SlaveSimulation

from .conftest import Driver

FREE_MOTION_TOL_N = 1e-6  # exactly nothing touches the instrument in free motion


def test_pressing_gives_compressive_fz_growing_with_depth(driver: Driver) -> None:
    """Fz (along the shaft, towards the tip) is negative and grows in size with indentation."""
    fz = []
    for depth in (0.002, 0.004, 0.006, 0.008, 0.010):
        fz.append(driver.press_to_depth(depth).wrench_sensor[2])
    assert all(f < 0 for f in fz)
    assert all(b < a for a, b in zip(fz, fz[1:], strict=False)), fz


def test_default_tissue_force_is_the_bonded_punchs_and_inside_the_sensor_range(
    driver: Driver,
) -> None:
    """8 mm into the default tissue: Fz within 10 % of the bonded flat punch of the jaws' face
    (robots.contact_mechanics), inside the paper's -10 N sensor range; small torques."""
    st = driver.press_to_depth(0.008)
    tc = driver.sim.config.tissue
    half = driver.sim.scene.face_cell_half
    a = float(np.sqrt(np.sum(4 * half[:, 0] * half[:, 1]) / np.pi))
    depth = tc.pos_m[2] - st.tip_pos_m[2]
    ref = bonded_punch_force_N(tc.youngs_modulus_Pa, tc.poisson_ratio, tc.thickness_m, a, depth)
    assert -st.wrench_sensor[2] == pytest.approx(ref, rel=0.1)
    assert -10.0 < st.wrench_sensor[2] < 0.0
    assert np.all(np.abs(st.wrench_sensor[3:]) < 0.5)


def test_free_motion_reads_nothing(driver: Driver) -> None:
    """Moving fast above the tissue, the reading stays below threshold (no inertial leak)."""
    worst = 0.0
    for k in range(4):
        st = driver.go(driver.at(0.03 + 0.01 * (k % 2), driver.centre + 0.02 * (k % 2)), 0.15)
        worst = max(worst, float(np.abs(st.wrench_sensor).max()))
    assert worst < FREE_MOTION_TOL_N


def test_reading_is_the_tissue_wrench_the_arm_feels() -> None:
    """Newton's third law through MuJoCo: the generalized force that the tissue's applied
    wrench puts on the arm's joints equals J_sensor^T of the reading (force and torque about
    the sensor, in world)."""
    sim = SlaveSimulation(SceneConfig(arm=ArmConfig(joint_friction_Nm=0.0)), render=False)
    driver = Driver(sim)
    driver.go(driver.at(0.002, driver.centre + [0.002, -0.001]), 0.3)
    st = driver.go(driver.at(-0.006, driver.centre + [0.004, 0.001]), 0.6)
    m, d = sim.model, sim.data
    mujoco.mj_forward(m, d)
    st = sim.state()
    inst = m.body("instrument").id
    qfrc = np.zeros(m.nv)
    mujoco.mj_applyFT(
        m,
        d,
        d.xfrc_applied[inst, :3].copy(),
        d.xfrc_applied[inst, 3:].copy(),
        d.xipos[inst].copy(),
        inst,
        qfrc,
    )
    jp = np.zeros((3, m.nv))
    jr = np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jp, jr, m.site("ft_sensor").id)
    dofs = sim.scene.arm_dof_ids
    rot = st.rotation_world_sensor
    wf, wt = rot @ st.wrench_sensor[:3], rot @ st.wrench_sensor[3:]
    tau_expected = jp[:, dofs].T @ wf + jr[:, dofs].T @ wt
    assert np.abs(tau_expected).max() > 0.1  # pressing: a real load
    np.testing.assert_allclose(qfrc[dofs], tau_expected, atol=1e-4 * np.abs(tau_expected).max())


def test_sensor_noise_is_added_only_to_the_measured_reading() -> None:
    """With noise configured, measured = true + noise of the configured spread."""
    sim = SlaveSimulation(
        SceneConfig(sensor=SensorConfig(force_noise_std_N=0.05)), render=False, seed=3
    )
    samples = np.array([sim.state().wrench_measured for _ in range(400)])
    sim.close()
    assert 0.04 < samples[:, :3].std() < 0.06
    assert np.all(samples[:, 3:] == 0.0)
