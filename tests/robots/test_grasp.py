"""Grasping soft tissue holds it in tension without slipping, and opening releases it."""

from __future__ import annotations

import numpy as np

from .conftest import Driver


def test_grasp_lift_release(driver: Driver) -> None:
    """Close on tissue, lift 10 mm: tension of a few N, vertices follow; open: released."""
    sim = driver.sim
    driver.go(driver.at(0.01), 0.3)
    sim.set_jaw(True)
    driver.go(driver.at(-0.003), 0.5)
    sim.set_jaw(False)
    st = driver.go(driver.at(-0.003), 0.4)
    assert st.grasping and len(sim.grasp.grasped_bodies) >= 2
    verts = list(sim.grasp.grasped_bodies)
    tip0 = st.tip_pos_m.copy()
    v0 = sim.data.xpos[verts].copy()
    st = driver.go(driver.at(0.010), 1.0)
    lift = st.tip_pos_m[2] - tip0[2]
    assert lift > 0.008
    # Tension: the tissue pulls the instrument back towards the tip (+z in the sensor frame).
    assert st.wrench_sensor[2] > 1.5, st.wrench_sensor
    assert st.wrench_sensor[2] < 10.0
    moved = sim.data.xpos[verts][:, 2] - v0[:, 2]
    assert np.all(np.abs(moved - lift) < 1e-3), (moved, lift)  # no slip
    sim.set_jaw(True)
    st = driver.go(driver.at(0.010), 0.4)
    assert not st.grasping
    assert np.abs(st.wrench_sensor).max() < 0.05
    assert st.jaw_opening > 0.9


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
