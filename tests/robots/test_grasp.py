"""Grasping: the jaws hold only tissue they close on, hold it without slipping under a drag,
and let go when opened (the lift's tension is in test_contact_mechanics.py)."""

from __future__ import annotations

import numpy as np

from robots.tissue import mindlin_tangential_stiffness_N_per_m

from .conftest import Driver


def test_closing_in_free_space_grasps_nothing(driver: Driver) -> None:
    """Jaws closing 3 cm above the tissue hold nothing."""
    sim = driver.sim
    driver.go(driver.at(0.03), 0.2)
    sim.set_jaw(True)
    driver.go(driver.at(0.03), 0.3)
    sim.set_jaw(False)
    st = driver.go(driver.at(0.03), 0.3)
    assert not st.grasping
    assert st.jaw_opening < 0.1


def test_grasped_patch_follows_a_drag_without_slipping(driver: Driver) -> None:
    """Grasped 3 mm deep and dragged 4 mm sideways: the grip holds (no slip counted), the
    tissue pulls back along the drag with about the face's Mindlin stiffness times the drag,
    and opening the jaws lets go."""
    sim = driver.sim
    driver.go(driver.at(0.01), 0.3)
    sim.set_jaw(True)
    driver.go(driver.at(-0.003), 0.6)
    sim.set_jaw(False)
    st0 = driver.go(driver.at(-0.003), 0.4)
    assert st0.grasping
    st = driver.go(driver.at(-0.003, driver.centre + [0.004, 0.0]), 1.0)
    drag = st.tip_pos_m[0] - st0.tip_pos_m[0]
    assert drag > 0.003 and sim.tissue.grasp_slips == 0 and st.grasping
    tc = sim.config.tissue
    half = sim.scene.face_cell_half
    a = float(np.sqrt(np.sum(4 * half[:, 0] * half[:, 1]) / np.pi))
    k_t = mindlin_tangential_stiffness_N_per_m(tc.youngs_modulus_Pa, tc.poisson_ratio, a)
    ratio = -st.force_world_N[0] / (k_t * drag)
    assert 0.85 < ratio < 1.15, ratio
    sim.set_jaw(True)
    st = driver.go(driver.at(0.01), 0.4)
    assert not st.grasping and np.abs(st.wrench_sensor).max() < 0.05
