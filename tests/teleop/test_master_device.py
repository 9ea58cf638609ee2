"""Tests of the virtual master device."""

import numpy as np
import pytest

from robots.config import ConfigError, from_dict
from teleop.master_device import MasterDevice, MasterDeviceConfig

DT = 0.001


def test_never_applies_more_than_force_limit():
    """Whatever is requested, the applied motor force norm never exceeds the force limit."""
    rng = np.random.default_rng(0)
    dev = MasterDevice(MasterDeviceConfig(force_limit_N=3.3))
    for _ in range(500):
        request = rng.normal(scale=10.0, size=3)
        applied = dev.step(np.zeros(3), request, DT)
        assert np.linalg.norm(applied) <= 3.3 + 1e-12
        if np.linalg.norm(request) > 3.3:
            np.testing.assert_allclose(
                applied / np.linalg.norm(applied), request / np.linalg.norm(request)
            )
    assert dev.force_limited_steps > 0


def test_non_finite_request_applies_zero():
    """A NaN or Inf force request is refused: zero force, counted, state stays finite."""
    dev = MasterDevice()
    applied = dev.step(np.zeros(3), np.array([np.nan, 1.0, np.inf]), DT)
    assert np.all(applied == 0.0)
    assert dev.rejected_force_steps == 1
    assert np.all(np.isfinite(dev.position_m))


def test_point_mass_matches_analytic_motion():
    """A constant force on an undamped mass gives x = F t^2 / (2 m) (to O(dt))."""
    cfg = MasterDeviceConfig(mass_kg=0.2, damping_N_s_per_m=0.0)
    dev = MasterDevice(cfg)
    f = np.array([0.1, 0.0, 0.0])
    for _ in range(100):
        dev.step(f, np.zeros(3), DT)
    t = 0.1
    assert dev.position_m[0] == pytest.approx(0.1 * t**2 / (2 * 0.2), rel=0.02)
    assert dev.velocity_m_per_s[0] == pytest.approx(0.1 * t / 0.2, rel=1e-9)


def test_damping_reaches_terminal_velocity():
    """With damping b a constant force F drives the handle to v = F / b."""
    dev = MasterDevice(
        MasterDeviceConfig(damping_N_s_per_m=2.0, workspace_max_m=(10.0, 10.0, 10.0))
    )
    for _ in range(2000):
        dev.step(np.array([0.2, 0.0, 0.0]), np.zeros(3), DT)
    assert dev.velocity_m_per_s[0] == pytest.approx(0.1, rel=1e-3)


def test_workspace_walls_hold():
    """Pushed hard outwards, the handle stays in the workspace box and stops at the wall."""
    cfg = MasterDeviceConfig()
    dev = MasterDevice(cfg)
    for _ in range(1000):
        dev.step(np.array([5.0, -5.0, 5.0]), np.zeros(3), DT)
        x = dev.position_m
        assert np.all(x >= np.array(cfg.workspace_min_m) - 1e-15)
        assert np.all(x <= np.array(cfg.workspace_max_m) + 1e-15)
    assert dev.at_workspace_limit
    np.testing.assert_allclose(dev.velocity_m_per_s, 0.0)


def test_port_velocity_makes_energy_exact():
    """Sum of F·v_port·dt equals the kinetic energy of an undamped mass exactly."""
    dev = MasterDevice(MasterDeviceConfig(damping_N_s_per_m=0.0))
    work = 0.0
    for n in range(300):
        f = np.array([np.sin(0.05 * n), 0.03, -0.02])
        dev.step(f, np.zeros(3), DT)
        work += float(f @ dev.port_velocity_m_per_s) * DT
    ke = 0.5 * dev.config.mass_kg * float(dev.velocity_m_per_s @ dev.velocity_m_per_s)
    assert work == pytest.approx(ke, rel=1e-9)


def test_config_refuses_bad_values():
    """Bad config values are refused with the key named."""
    with pytest.raises(ConfigError, match="mass_kg"):
        from_dict(MasterDeviceConfig, {"mass_kg": 0.0}, "s.toml", "master")
    with pytest.raises(ConfigError, match="workspace"):
        from_dict(MasterDeviceConfig, {"workspace_min_m": [0.1, 0.0, 0.0]}, "s.toml", "master")
