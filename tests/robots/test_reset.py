"""`SlaveSimulation.reset`: the episode starts with the tissue at rest, the arm where asked."""

from __future__ import annotations

import numpy as np
import pytest

from robots.scene_config import SceneConfig
from robots.simulation import SlaveSimulation

HOLD_S = 0.2  # the shell's sag takes about 0.15 s when it is not settled first


@pytest.fixture(scope="module")
def sim() -> SlaveSimulation:
    s = SlaveSimulation(SceneConfig(), render=False)
    yield s
    s.close()


def _tissue_drift_m(sim: SlaveSimulation) -> float:
    """Largest vertical motion of a tissue vertex while the arm holds still for HOLD_S."""
    z0 = sim.data.flexvert_xpos[:, 2].copy()
    for _ in range(round(HOLD_S / sim.model.opt.timestep)):
        sim.step(sim.slave_model.gravity(sim.q()))
    return float(np.abs(sim.data.flexvert_xpos[:, 2] - z0).max())


def test_tissue_is_at_rest_after_reset(sim: SlaveSimulation) -> None:
    """After the default reset the shell no longer sags: < 1 um in 0.2 s (unsettled: 51 um).

    An unsettled start moved a tissue edge by a sub-pixel step in the first frames, which the
    window tracker took for the tool (a phantom tension of 2.5 N from the RCNN).
    """
    sim.reset(settle_s=0.0)
    unsettled = _tissue_drift_m(sim)
    sim.reset()
    settled = _tissue_drift_m(sim)
    assert unsettled > 20e-6, unsettled  # the effect the settling removes is there
    assert settled < 1e-6, settled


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
