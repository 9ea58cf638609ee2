"""X_tool = [P, Lambda, theta, s] against poses computed by hand."""

from __future__ import annotations

import numpy as np

from robots.scene_config import SceneConfig
from robots.simulation import SlaveSimulation
from robots.tool_data import shaft_roll_rad, tool_vector


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_tool_vector_of_a_hand_made_pose() -> None:
    """Shaft pointing down, rolled 30 deg: P as given, Lambda = -z, theta = -30 deg."""
    down = np.diag([1.0, -1.0, -1.0])
    # Rolling +30 deg about the shaft (sensor z = world -z) turns sensor x -30 deg about world z.
    rot = _rot_z(np.deg2rad(-30.0)) @ down
    x = tool_vector(np.array([0.5, 0.1, 0.2]), rot, 1.0)
    assert x.shape == (8,)
    assert np.allclose(x[:3], [0.5, 0.1, 0.2])
    assert np.allclose(x[3:6], [0.0, 0.0, -1.0])
    assert np.isclose(x[6], np.deg2rad(30.0))
    assert x[7] == 1.0


def test_roll_is_zero_for_the_reference_and_wraps() -> None:
    """theta is 0 when sensor x lies along the projected world x, and stays in (-pi, pi]."""
    down = np.diag([1.0, -1.0, -1.0])
    assert abs(shaft_roll_rad(down)) < 1e-12
    for a in np.linspace(-3.0, 3.0, 13):
        r = down @ _rot_z(a)  # roll about the sensor's own z by a
        assert np.isclose(shaft_roll_rad(r), a)


def test_simulation_tool_vector_matches_pinocchio() -> None:
    """The simulator's X_tool at home equals Pinocchio's FK; grasper closed gives s = 0."""
    sim = SlaveSimulation(SceneConfig(), render=False)
    st = sim.state()
    tip = sim.slave_model.tip_pose(sim.q())
    sim.close()
    assert np.allclose(st.x_tool[:3], tip.position_m, atol=1e-9)
    assert np.allclose(st.x_tool[3:6], tip.rotation[:, 2], atol=1e-9)
    assert np.isclose(np.linalg.norm(st.x_tool[3:6]), 1.0)
    assert st.x_tool[7] == 0.0
