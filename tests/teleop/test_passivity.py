"""Tests of the passivity observer and controller."""

from collections.abc import Callable

import numpy as np
import pytest

from teleop.feedback import FeedbackConfig, ForceFeedback
from teleop.master_device import MasterDevice, MasterDeviceConfig
from teleop.metrics import PASSIVITY_EPSILON_J
from teleop.operator import ScriptedOperator, Task
from teleop.passivity import (
    PassivityConfig,
    PassivityController,
    PassivityObserver,
    energy_trace_J,
)

DT = 0.001
EPS = PASSIVITY_EPSILON_J
PRESS_AND_PULL = [
    {"type": "press", "depth_m": 0.02, "duration_s": 0.5},
    {"type": "hold", "duration_s": 0.5},
    {"type": "pull", "distance_m": 0.02, "duration_s": 0.5},
    {"type": "hold", "duration_s": 1.0},
]


def velocities(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    return np.c_[np.sin(7 * t), np.cos(3 * t), rng.normal(scale=0.05, size=n)] * 0.1


def test_damper_is_passive():
    """A damper at the operator port (F_h = b v_m) stores E = b Σ|v|² ΔT >= 0."""
    v = velocities()
    obs = PassivityObserver(force_scale=1.0, position_scale=1.0, dt_s=DT)
    energies = [obs.update(3.0 * vk, vk) for vk in v]
    assert min(energies) >= 0.0
    assert energies[-1] == pytest.approx(3.0 * np.sum(v * v) * DT)


def test_negative_damper_is_active():
    """Negative damping (the device pushes the hand along) makes E negative."""
    v = velocities()
    obs = PassivityObserver(1.0, 1.0, DT)
    for vk in v:
        obs.update(-3.0 * vk, vk)
    assert obs.min_energy_J < -EPS and obs.energy_J < -EPS


def test_ideal_scaled_teleoperator_is_lossless():
    """F_h = -k_f F_e with v_s = k_p v_m gives E = 0: the k_f/k_p weight puts ports in one unit."""
    k_f, k_p = 0.4, 0.25
    v_m = velocities()
    f_e = np.c_[np.cos(np.arange(len(v_m)) * 0.01), np.zeros(len(v_m)), np.ones(len(v_m))]
    e = energy_trace_J(-k_f * f_e, v_m, f_e, k_p * v_m, k_f, k_p, DT)
    np.testing.assert_allclose(e, 0.0, atol=1e-15)
    obs = PassivityObserver(k_f, k_p, DT)
    for k in range(len(v_m)):
        obs.update(np.ones(3), v_m[k], f_e[k], k_p * v_m[k])
    expected = energy_trace_J(np.ones_like(v_m), v_m, f_e, k_p * v_m, k_f, k_p, DT)[-1]
    assert obs.energy_J == pytest.approx(expected)


def delayed_wall(pc_enabled, delay_ticks=20, stiffness=500.0):
    """Hand presses into a virtual wall rendered from a delayed position (classically active)."""
    dev = MasterDevice(MasterDeviceConfig(initial_position_m=(0.0, 0.0, 0.01), force_limit_N=100.0))
    op = ScriptedOperator(Task.from_list(PRESS_AND_PULL))
    pc = PassivityController(PassivityConfig(enabled=pc_enabled), 1.0, 1.0, DT)
    obs = PassivityObserver(1.0, 1.0, DT)
    z_hist = [0.01] * (delay_ticks + 1)
    f_disp, ledger = np.zeros(3), []
    for n in range(3000):
        z_hist.append(dev.position_m[2])
        f_fb = np.array([0.0, 0.0, stiffness * max(0.0, -z_hist[-1 - delay_ticks])])
        f_h = op.step(dev.position_m, dev.velocity_m_per_s, f_disp, n * DT, DT)
        action = pc.step(-f_fb, dev.velocity_m_per_s)
        f_disp = f_fb + action.force_N
        dev.step(f_h, f_disp, DT)
        obs.update(f_h, dev.port_velocity_m_per_s)
        ledger.append(pc.record(-dev.applied_force_N, dev.port_velocity_m_per_s))
    return obs, pc, np.array(ledger)


def test_delayed_stiff_spring_is_active_without_controller():
    """A stiff wall rendered 20 ms late returns more energy than it took: E < -eps."""
    obs, pc, _ = delayed_wall(pc_enabled=False)
    assert obs.min_energy_J < -10 * EPS
    assert pc.active_ticks == 0


def test_controller_keeps_energy_above_minus_eps():
    """With the controller on, the same delayed wall stays passive at the hand: E >= -eps."""
    obs, pc, ledger = delayed_wall(pc_enabled=True)
    assert obs.min_energy_J >= -EPS
    assert ledger.min() >= -EPS
    assert 0.0 < pc.active_fraction < 1.0
    assert pc.dissipated_J > 0.0


def test_controller_is_idle_on_a_passive_port():
    """On a damper the controller never adds damping."""
    pc = PassivityController(None, 1.0, 1.0, DT)
    for vk in velocities():
        action = pc.step(2.0 * vk, vk)
        assert not action.active and np.all(action.force_N == 0.0)
    assert pc.active_fraction == 0.0


def test_controller_damping_is_bounded():
    """alpha never exceeds alpha_max, and the force is -alpha v (dissipative)."""
    cfg = PassivityConfig(max_damping_N_s_per_m=5.0)
    pc = PassivityController(cfg, 1.0, 1.0, DT)
    for vk in velocities():
        action = pc.step(-50.0 * vk, vk)
        assert action.damping_N_s_per_m <= 5.0
        np.testing.assert_allclose(action.force_N, -action.damping_N_s_per_m * vk)
    assert pc.active_fraction > 0.5


def drive(
    dev: MasterDevice,
    op: ScriptedOperator,
    fb: ForceFeedback,
    ticks: int,
    estimates: Callable[[int, float], list[tuple[float, float]]],
) -> PassivityObserver:
    """The scripted hand on the master, displaying what `fb` makes of the Fz estimates
    `estimates(n, t)` gives as (stamp, Fz) at tick n; returns the hand port's observer."""
    obs = PassivityObserver(1.0, 1.0, DT)
    f_disp = np.zeros(3)
    for n in range(ticks):
        t = n * DT
        for stamp, fz in estimates(n, t):
            fb.submit(np.array([0.0, 0.0, fz, 0.0, 0.0, 0.0]), stamp, t)
        f_h = op.step(dev.position_m, dev.velocity_m_per_s, f_disp, t, DT)
        f_disp = fb.step(t, np.eye(3), dev.velocity_m_per_s).force_N
        dev.step(f_h, f_disp, DT)
        fb.record_applied(dev.applied_force_N, dev.port_velocity_m_per_s)
        obs.update(f_h, dev.port_velocity_m_per_s)
    return obs


def test_feedback_path_controller_damps_a_delayed_contact():
    """A delayed stiff contact displayed through ForceFeedback is kept passive at the hand."""

    def run(pc_enabled):
        dev = MasterDevice(MasterDeviceConfig(initial_position_m=(0.0, 0.0, 0.01)))
        op = ScriptedOperator(Task.from_list(PRESS_AND_PULL))
        cfg = FeedbackConfig(
            saturation_N=3.0,
            rate_limit_N_per_s=400.0,
            passivity=PassivityConfig(enabled=pc_enabled),
        )
        fb = ForceFeedback(cfg, force_scale=1.0, position_scale=1.0)
        pending: list[tuple[float, float, float]] = []

        def estimates(n: int, t: float) -> list[tuple[float, float]]:
            if n % 20 == 0:  # a camera frame; its estimate arrives 40 ms later
                pending.append((t + 0.04, t, 200.0 * max(0.0, -dev.position_m[2])))
            due = []
            while pending and pending[0][0] <= t + 1e-9:
                due.append(pending.pop(0)[1:])
            return due

        return drive(dev, op, fb, 3000, estimates), fb

    off, _ = run(False)
    on, fb = run(True)
    assert off.min_energy_J < -EPS
    assert on.min_energy_J >= -EPS
    assert fb.passivity.min_energy_J >= -EPS
    assert fb.stats.passivity_active_ticks > 0


def test_record_replaces_the_prediction_with_what_flowed():
    """After record, the ledger is the energy of the applied force over the mean velocity."""
    pc = PassivityController(None, 1.0, 1.0, DT)
    pc.step(np.array([1.0, 0.0, 0.0]), np.array([0.1, 0.0, 0.0]))
    assert pc.energy_J == pytest.approx(1e-4)
    assert pc.record(np.array([2.0, 0.0, 0.0]), np.array([0.05, 0.0, 0.0])) == pytest.approx(1e-4)
    action = pc.step(np.array([-2.0, 0.0, 0.0]), np.array([0.1, 0.0, 0.0]))
    assert action.predicted_energy_J == pytest.approx(-1e-4)
    assert action.damping_N_s_per_m == pytest.approx(10.0)
    assert pc.energy_J == pytest.approx(0.0, abs=1e-15)  # the damping's dissipation credited
    # What flowed: the port force plus the damping's reaction alpha v, over the same velocity.
    applied = np.array([-2.0, 0.0, 0.0]) - action.force_N
    assert pc.record(applied, np.array([0.1, 0.0, 0.0])) == pytest.approx(0.0, abs=1e-15)


def _press_through_an_outage(forfeit: bool, monkeypatch: pytest.MonkeyPatch) -> float:
    """A 300 N/m virtual wall displayed through ForceFeedback (PC on, display ledger); the
    operator presses 20 mm into it and holds, the estimates stop for 0.3 s mid-press
    (the display fades out and the hand sinks in), then come back. Returns the hand-port
    energy's minimum [J]."""
    if not forfeit:
        monkeypatch.setattr(PassivityController, "forfeit_reserve", lambda self: None)
    dev = MasterDevice(MasterDeviceConfig(initial_position_m=(0.0, 0.0, 0.005)))
    op = ScriptedOperator(
        Task.from_list(
            [
                {"type": "press", "depth_m": 0.02, "duration_s": 0.5},
                {"type": "hold", "duration_s": 1.5},
            ]
        )
    )
    cfg = FeedbackConfig(saturation_N=3.0, rate_limit_N_per_s=400.0)
    fb = ForceFeedback(cfg, force_scale=1.0, position_scale=1.0)

    def estimates(n: int, t: float) -> list[tuple[float, float]]:
        if n % 20 == 0 and not 0.8 <= t < 1.1:  # camera frames, none during the outage
            return [(t, 300.0 * max(0.0, -dev.position_m[2]))]
        return []

    return drive(dev, op, fb, 2000, estimates).min_energy_J


def test_a_faded_out_display_forfeits_its_stored_energy(monkeypatch: pytest.MonkeyPatch) -> None:
    """Feedback lost mid-press and back: the wall's force returns on a hand that sank in
    without feeling it. The energy the display ledger kept from the press vanished with the
    fade (no motion gave it back), so the controller must not spend it on the fade-in: with
    the reserve forfeited the hand port stays above -epsilon; keeping it, it does not."""
    kept = _press_through_an_outage(False, monkeypatch)
    monkeypatch.undo()
    forfeited = _press_through_an_outage(True, monkeypatch)
    assert kept < -EPS
    assert forfeited >= -EPS
