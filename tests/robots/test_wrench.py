"""The F/T reading: compressive on pressing, silent in free motion, balanced by the tissue."""

from __future__ import annotations

import mujoco
import numpy as np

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


def test_default_tissue_force_range(driver: Driver) -> None:
    """10 mm of indentation gives a few newtons, inside the paper's -10 N sensor range."""
    w = driver.press_to_depth(0.010).wrench_sensor
    assert -10.0 < w[2] < -2.0, w
    assert np.all(np.abs(w[3:]) < 5.0)


def test_free_motion_reads_nothing(driver: Driver) -> None:
    """Moving fast above the tissue, the reading stays below threshold (no inertial leak)."""
    worst = 0.0
    for k in range(4):
        st = driver.go(driver.at(0.03 + 0.01 * (k % 2), driver.centre + 0.02 * (k % 2)), 0.15)
        worst = max(worst, float(np.abs(st.wrench_sensor).max()))
    assert worst < FREE_MOTION_TOL_N


def test_reading_balances_tissue_and_joint_constraint_forces() -> None:
    """Newton's third law: the force on the tissue is minus the reading, and MuJoCo's own
    constraint torques on the arm equal J^T of the reading."""
    # Without joint friction: its constraint rows would add to qfrc_constraint on the arm.
    sim = SlaveSimulation(SceneConfig(arm=ArmConfig(joint_friction_Nm=0.0)), render=False)
    driver = Driver(sim)
    st = driver.press_to_depth(0.008)
    m, d = sim.model, sim.data
    # Force on the tissue: constraint forces on the unpinned vertices' slide joints
    # (world-aligned), which only the instrument touches at this depth.
    f_tissue = np.zeros(3)
    for b in sim.scene.tissue_vertex_body_ids:
        for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
            f_tissue += m.jnt_axis[j] * d.qfrc_constraint[m.jnt_dofadr[j]]
    assert np.allclose(f_tissue, -st.force_world_N, rtol=0.05, atol=0.05), (f_tissue, st)
    # Arm side: qfrc_constraint on the arm dofs equals J_sensor^T [F; T] in world.
    jp = np.zeros((3, m.nv))
    jr = np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jp, jr, m.site("ft_sensor").id)
    dofs = sim.scene.arm_dof_ids
    rot = st.rotation_world_sensor
    wf, wt = rot @ st.wrench_sensor[:3], rot @ st.wrench_sensor[3:]
    tau_expected = jp[:, dofs].T @ wf + jr[:, dofs].T @ wt
    assert np.allclose(
        d.qfrc_constraint[dofs], tau_expected, atol=1e-6 + 1e-6 * np.abs(tau_expected).max()
    )


def test_sensor_noise_is_added_only_to_the_measured_reading() -> None:
    """With noise configured, measured = true + noise of the configured spread."""
    sim = SlaveSimulation(
        SceneConfig(sensor=SensorConfig(force_noise_std_N=0.05)), render=False, seed=3
    )
    samples = np.array([sim.state().wrench_measured for _ in range(400)])
    sim.close()
    assert 0.04 < samples[:, :3].std() < 0.06
    assert np.all(samples[:, 3:] == 0.0)
