"""`SlaveSimulation.reset`: the episode starts with the tissue at rest, the arm where asked."""

from __future__ import annotations

import numpy as np
import pytest

from robots.probe import ToolProbe
from robots.scene_config import SceneConfig
from robots.simulation import SlaveSimulation


@pytest.fixture(scope="module")
def sim() -> SlaveSimulation:
    s = SlaveSimulation(SceneConfig(), render=False)
    yield s
    s.close()


def test_reset_starts_the_tissue_flat_and_unloaded(sim: SlaveSimulation) -> None:
    """After pressing and grasping, reset leaves no force, no grasp and a flat surface."""
    probe = ToolProbe(sim)
    probe.go(probe.at(0.01), 0.2)
    sim.set_jaw(True)
    probe.go(probe.at(-0.004), 0.5)
    sim.set_jaw(False)
    probe.go(probe.at(-0.004), 0.3)
    assert sim.tissue.grasped and sim.state().force_world_N[2] != 0.0
    sim.reset()
    st = sim.state()
    assert not st.grasping and not sim.tissue.grasped
    assert np.all(st.wrench_sensor == 0.0)
    assert not sim.tissue.state.in_contact
    assert np.all(sim.tissue.surface_displacement(sim.scene.mesh_xy) == 0.0)


def test_reset_keeps_the_arm_and_starts_the_clock_at_zero(sim: SlaveSimulation) -> None:
    """Settling holds the arm and jaws: q is the one asked for, at rest, at time 0."""
    q = sim.slave_model.q_home + 0.05
    sim.reset(q)
    assert sim.time_s == 0.0
    np.testing.assert_allclose(sim.q(), q, atol=1e-12)
    np.testing.assert_allclose(sim.dq(), 0.0, atol=1e-12)
    assert sim.jaw_opening() == pytest.approx(0.0, abs=1e-9)


def test_reset_rejects_a_negative_settling_time(sim: SlaveSimulation) -> None:
    with pytest.raises(ValueError, match="settle_s"):
        sim.reset(settle_s=-0.1)
