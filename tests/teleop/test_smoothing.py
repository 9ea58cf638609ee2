"""Tests of the ruckig smoother of the slave target."""

import numpy as np
import pytest

from teleop.smoothing import RuckigSmoother, SmoothingConfig, SmoothingError

DT = 0.001
CFG = SmoothingConfig(
    max_velocity_m_per_s=0.2, max_acceleration_m_per_s2=2.0, max_jerk_m_per_s3=80.0
)


def _run(smoother, targets):
    refs = [smoother.update(t) for t in targets]
    return (
        np.array([r.position for r in refs]),
        np.array([r.velocity for r in refs]),
        np.array([r.acceleration for r in refs]),
        refs,
    )


def test_reference_respects_limits_for_a_jumping_target():
    """Finite differences of the outputs never exceed the velocity, acceleration, jerk limits."""
    rng = np.random.default_rng(1)
    s = RuckigSmoother(CFG, DT)
    # Jumps every 0.15 s plus per-tick noise: a new target every cycle.
    base = np.repeat(rng.uniform(-0.05, 0.05, size=(8, 3)), 150, axis=0)
    targets = base + rng.normal(scale=1e-3, size=base.shape)
    x, v, a, _ = _run(s, targets)
    x = np.vstack([np.zeros(3), x])
    v = np.vstack([np.zeros(3), v])
    a = np.vstack([np.zeros(3), a])
    tol = 1.0 + 1e-3
    assert np.max(np.abs(np.diff(x, axis=0) / DT)) <= CFG.max_velocity_m_per_s * tol
    assert np.max(np.abs(np.diff(v, axis=0) / DT)) <= CFG.max_acceleration_m_per_s2 * tol
    assert np.max(np.abs(np.diff(a, axis=0) / DT)) <= CFG.max_jerk_m_per_s3 * tol
    assert np.max(np.abs(v)) <= CFG.max_velocity_m_per_s * tol
    assert np.max(np.abs(a)) <= CFG.max_acceleration_m_per_s2 * tol
    assert np.max(np.abs(v)) > 0.5 * CFG.max_velocity_m_per_s  # the limits were exercised


def test_converges_to_a_fixed_target():
    """Given one target every cycle, the reference reaches it at rest and reports finished."""
    s = RuckigSmoother(CFG, DT, initial_position=np.array([0.1, 0.0, 0.2]))
    target = np.array([0.13, -0.02, 0.18])
    x, v, a, refs = _run(s, [target] * 1000)
    np.testing.assert_allclose(x[-1], target, atol=1e-9)
    np.testing.assert_allclose(v[-1], 0.0, atol=1e-9)
    np.testing.assert_allclose(a[-1], 0.0, atol=1e-9)
    assert refs[-1].finished and not refs[0].finished


def test_six_dof_uses_angular_limits():
    """With 6 DoFs the rotation coordinates obey the angular velocity limit."""
    cfg = SmoothingConfig(dofs=6, max_angular_velocity_rad_per_s=0.5)
    s = RuckigSmoother(cfg, DT)
    _, v, _, _ = _run(s, [np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0])] * 500)
    assert np.max(np.abs(v[:, 3])) == pytest.approx(0.5, rel=1e-6)


@pytest.mark.parametrize("target", [[np.nan, 0.0, 0.0], [0.0, 0.0], [np.inf, 0.0, 0.0]])
def test_bad_targets_raise_clear_errors(target):
    """A non-finite or wrongly sized target raises SmoothingError naming the target."""
    s = RuckigSmoother(CFG, DT)
    with pytest.raises(SmoothingError, match="target_position"):
        s.update(np.array(target))
    s.update(np.zeros(3))  # still usable afterwards
