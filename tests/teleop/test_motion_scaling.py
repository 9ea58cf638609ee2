"""Tests of the master -> slave motion mapping and the force mapping back."""

import numpy as np
import pytest

from robots.config import ConfigError, from_dict
from teleop.motion_scaling import MotionScaling, MotionScalingConfig

RZ90 = ((0.0, -1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0))


def test_maps_with_scale_rotation_and_offset():
    """x_s = k_p R x_m + offset, and forces come back as k_f R^T F."""
    cfg = MotionScalingConfig(
        position_scale=0.5, force_scale=0.25, rotation_slave_master=RZ90, offset_m=(0.4, 0.0, 0.3)
    )
    m = MotionScaling(cfg)
    np.testing.assert_allclose(m.slave_target(np.array([0.02, 0.0, 0.01])), [0.4, 0.01, 0.305])
    np.testing.assert_allclose(
        m.force_to_master(np.array([0.0, 4.0, 0.0])), [1.0, 0.0, 0.0], atol=1e-15
    )
    np.testing.assert_allclose(
        m.slave_velocity(np.array([0.0, 0.1, 0.0])), [-0.05, 0.0, 0.0], atol=1e-15
    )


def test_align_removes_the_initial_jump():
    """After align, the current master position maps exactly onto the current slave position."""
    m = MotionScaling(MotionScalingConfig(position_scale=0.3, rotation_slave_master=RZ90))
    m.align(np.array([0.01, -0.02, 0.03]), np.array([0.5, 0.1, 0.2]))
    np.testing.assert_allclose(m.slave_target(np.array([0.01, -0.02, 0.03])), [0.5, 0.1, 0.2])


def test_clutch_freezes_and_reengages_without_jump():
    """Clutch pressed: target frozen while the master moves; let go: no jump, motion resumes."""
    m = MotionScaling(MotionScalingConfig(position_scale=0.5))
    path = np.linspace([0.0, 0.0, 0.0], [0.06, 0.0, 0.0], 61)
    targets = []
    for i, x in enumerate(path):
        targets.append(m.slave_target(x, clutch=20 <= i < 40))
    targets = np.array(targets)
    np.testing.assert_allclose(targets[20:40], np.tile(targets[20], (20, 1)), atol=1e-15)
    steps = np.linalg.norm(np.diff(targets, axis=0), axis=1)
    assert np.max(steps) <= 0.5 * 0.001 + 1e-12  # never more than k_p * master step
    assert targets[-1][0] == pytest.approx(0.5 * (0.06 - 0.02), abs=1e-12)  # 20 steps indexed


def test_config_refuses_non_rotation():
    """A rotation that is not orthonormal with det +1 is refused with the key's table named."""
    with pytest.raises(ConfigError, match="rotation_slave_master"):
        from_dict(
            MotionScalingConfig,
            {"rotation_slave_master": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]},
            "s.toml",
            "scaling",
        )
    with pytest.raises(ConfigError, match="position_scale"):
        from_dict(MotionScalingConfig, {"position_scale": 0}, "s.toml", "scaling")
