"""Bilateral time-domain passivity: the slave-side controller's energy bookkeeping against
hand-computed sequences, its action on the commanded motion, the sensorless force observer,
and whole loops (a 1-DoF teleoperator with an active slave; the real loop)."""

from __future__ import annotations

import collections
import math

import numpy as np
import pytest

from teleop.passivity import (
    EstimateForceObserver,
    PassivityConfig,
    PassivityController,
    SlavePassivityController,
)

DT = 1e-3
#: k_f = 1, k_p = 0.5: the slave port counts twice in master units
K_F, K_P = 1.0, 0.5
W = K_F / K_P
Z = np.zeros(3)


def _pair(
    initial_slave_J: float = 0.0, delay_ticks: int = 0, **cfg: float
) -> tuple[PassivityController, SlavePassivityController]:
    config = PassivityConfig(mode="bilateral", slave_initial_energy_J=initial_slave_J, **cfg)
    master = PassivityController(config, K_F, K_P, DT)
    return master, SlavePassivityController(config, master, K_F, K_P, DT, delay_ticks)


def test_slave_tank_draws_on_the_master_and_sends_its_surplus_back_late() -> None:
    """By hand, w = k_f/k_p = 2, ΔT = 1 ms, a 2-tick channel: pressing 2 N at 0.1 m/s books
    -0.4 mJ, taken from the master's 1 mJ; releasing gives 0.4 mJ back, which the master is
    credited with two ticks later and not before."""
    master, slave = _pair(delay_ticks=2)
    master.book(1e-3)
    f_up = np.array([0.0, 0.0, 2.0])  # the tissue pushes the tool up
    press, release = np.array([0.0, 0.0, -0.1]), np.array([0.0, 0.0, 0.1])
    assert slave.record(f_up, press) == pytest.approx(0.0)  # tick 1
    assert master.energy_J == pytest.approx(1e-3 - W * 0.2 * DT)  # 0.6 mJ
    assert master.withdrawn_J == pytest.approx(0.4e-3) and slave.drawn_J == pytest.approx(0.4e-3)
    slave.record(f_up, release)  # tick 2: +0.4 mJ into the tank, sent at once
    assert slave.tank_J == 0.0 and slave.in_transit_J == pytest.approx(0.4e-3)
    assert master.energy_J == pytest.approx(0.6e-3)  # not yet
    slave.record(Z, Z)  # tick 3
    assert master.energy_J == pytest.approx(0.6e-3)
    slave.record(Z, Z)  # tick 4 = 2 + 2: arrived
    assert master.energy_J == pytest.approx(1.0e-3) and slave.in_transit_J == 0.0
    assert slave.sent_J == pytest.approx(0.4e-3)


def test_what_neither_side_can_pay_stays_a_debt_of_the_slave() -> None:
    """0.5 mJ of initial storage and 0.2 mJ at the master cover 0.7 of a 1 mJ press; the
    remaining -0.3 mJ stays in the tank (the slave yields until it is repaid), and the
    initial storage is never sent to the master."""
    master, slave = _pair(initial_slave_J=0.5e-3)
    master.book(0.2e-3)
    slave.record(np.array([0.0, 0.0, 5.0]), np.array([0.0, 0.0, -0.1]))  # -1 mJ
    assert slave.tank_J == pytest.approx(-0.3e-3) and slave.min_tank_J == pytest.approx(-0.3e-3)
    assert master.energy_J == pytest.approx(0.0)
    slave.record(np.array([0.0, 0.0, 5.0]), np.array([0.0, 0.0, 0.1]))  # +1 mJ back
    assert slave.tank_J == pytest.approx(0.5e-3)  # the debt repaid, the storage refilled
    assert slave.sent_J == pytest.approx(0.2e-3)  # only the surplus goes to the master
    assert master.energy_J == pytest.approx(0.2e-3)


def test_the_master_is_repaid_what_was_borrowed_and_never_more() -> None:
    """A slave observer that sees energy come in where none went out (a phantom estimate
    pushing along the motion) fills only the slave's tank: the master's ledger stays what
    the master port gave it, so it cannot license the display to push."""
    master, slave = _pair()
    master.book(1e-3)
    slave.record(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.1]))  # +0.2 mJ, nothing owed
    assert master.energy_J == pytest.approx(1e-3) and slave.tank_J == pytest.approx(0.2e-3)
    assert slave.sent_J == 0.0
    slave.record(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -0.5]))  # -1 mJ: 0.2 + 0.8
    assert slave.drawn_J == pytest.approx(0.8e-3) and master.energy_J == pytest.approx(0.2e-3)
    slave.record(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]))  # +2 mJ back
    assert slave.sent_J == pytest.approx(0.8e-3)  # the loan, not the 2 mJ
    assert master.energy_J == pytest.approx(1e-3) and slave.tank_J == pytest.approx(1.2e-3)


def test_master_withdraw_gives_only_its_positive_reserve() -> None:
    master, _ = _pair()
    assert master.withdraw(1.0) == 0.0  # empty ledger
    master.book(2e-3)
    assert master.withdraw(0.5e-3) == pytest.approx(0.5e-3)
    assert master.withdraw(5e-3) == pytest.approx(1.5e-3)
    assert master.energy_J == pytest.approx(0.0) and master.withdrawn_J == pytest.approx(2e-3)
    assert master.withdraw(-1.0) == 0.0


def test_command_yields_along_the_force_only_on_a_deficit_and_no_more_than_stops_the_press():
    master, slave = _pair()
    f = np.array([0.0, 0.0, 2.0])
    x_c, v_c = np.array([0.5, 0.0, 0.1]), np.array([0.0, 0.0, -0.01])
    v_tool = np.array([0.0, 0.0, -0.01])
    # energy for this tick's press (2 * 2 N * 0.01 m/s * 1 ms = 0.04 mJ): no action
    master.book(1e-3)
    a = slave.command(x_c, v_c, f, v_tool)
    assert not a.active and np.array_equal(a.position_m, x_c)
    assert np.array_equal(a.velocity_m_per_s, v_c)
    # no energy: the press would book -0.04 mJ; beta = 0.04 mJ / (2 * 2 N * 1 ms) = 0.01 m/s
    master.withdraw(1.0)
    a = slave.command(x_c, v_c, f, v_tool)
    assert a.active and a.correction_m_per_s == pytest.approx([0.0, 0.0, 0.01])
    assert a.velocity_m_per_s == pytest.approx([0.0, 0.0, 0.0])
    assert a.drift_m == pytest.approx([0.0, 0.0, 0.01 * DT])
    assert a.position_m == pytest.approx(x_c + a.drift_m)
    # a debt of 1 mJ asks for 0.25 m/s; the stop rule allows what cancels the command's and
    # the tool's press, 0.01 + 0.01 m/s
    slave.record(f, np.array([0.0, 0.0, -0.25]))  # -0.5 mJ of debt
    a = slave.command(x_c, v_c, f, v_tool)
    assert a.correction_m_per_s == pytest.approx([0.0, 0.0, 0.02])


def test_drift_is_taken_back_when_energy_allows_and_only_then() -> None:
    master, slave = _pair(drift_compensation_m_per_s=0.01)
    f = np.array([0.0, 0.0, 2.0])
    slave.drift_m = np.array([0.0, 0.0, 1e-3])  # the slave stands 1 mm above the command
    x_c = np.zeros(3)
    # taking it back presses into the force: costs 2 * 2 N * 0.01 m/s * 1 ms = 0.04 mJ
    a = slave.command(x_c, Z, f, Z)
    assert np.array_equal(a.drift_m, [0.0, 0.0, 1e-3])  # nothing to pay with
    master.book(1e-3)
    a = slave.command(x_c, Z, f, Z)
    assert a.drift_m == pytest.approx([0.0, 0.0, 1e-3 - 0.01 * DT])
    assert a.velocity_m_per_s == pytest.approx([0.0, 0.0, -0.01])
    # without a force the way back is free
    master.withdraw(1.0)
    a = slave.command(x_c, Z, Z, Z)
    assert a.drift_m == pytest.approx([0.0, 0.0, 1e-3 - 0.02 * DT])


def test_estimate_observer_fits_the_contact_stiffness_and_extrapolates() -> None:
    """Estimates of a 800 N/m spring, one per 0.5 mm of press: the stiffness converges to
    800 N/m and the force 0.3 mm deeper than the last frame is predicted from it; off the
    contact the prediction stops at zero rather than pull."""
    k, z0 = 800.0, 0.1
    obs = EstimateForceObserver(max_stiffness_N_per_m=5000.0)
    assert np.array_equal(obs.force(np.zeros(3)), Z)  # no estimate yet
    for i in range(30):
        z = z0 - 0.5e-3 * i
        obs.update(np.array([0.0, 0.0, k * (z0 - z)]), np.array([0.0, 0.0, z]))
    assert obs.stiffness_N_per_m == pytest.approx(k, rel=1e-4)  # averaged: 0.7^29 left
    z_last = z0 - 0.5e-3 * 29
    deeper = obs.force(np.array([0.0, 0.0, z_last - 3e-4]))[2]
    assert deeper == pytest.approx(k * (z0 - z_last + 3e-4))
    assert np.array_equal(obs.force(np.array([0.0, 0.0, z0 + 0.05])), Z)
    obs.reset()
    assert obs.stiffness_N_per_m == 0.0


def _one_dof_loop(
    mode: str, delay_s: float, active_slave_N_s_per_m: float, initial_J: float = 0.0
) -> dict[str, float]:
    """A 1-DoF teleoperator with the library's controllers: a hand (spring-damper to an intent
    that presses 20 mm and back), a 0.15 kg master, a delayed force display k_f F_e, a 1 kg
    slave tracking k_p x_m through a spring-damper, a wall of 1000 N/m at the slave's 5 mm,
    and an *active* slave: its drive adds +c v_s (negative damping), so the slave does work on
    the wall that the hand never supplies. Returns the two-port energy's minimum and the
    slave's deepest penetration."""
    config = PassivityConfig(
        mode=mode, slave_observer="true_force", slave_initial_energy_J=initial_J
    )
    k_f, k_p = 1.0, 0.5
    w = k_f / k_p
    master_pc = PassivityController(config, k_f, k_p, DT)
    ticks = int(round(delay_s / DT))
    slave_pc = SlavePassivityController(config, master_pc, k_f, k_p, DT, ticks)
    line: collections.deque[float] = collections.deque([0.0] * ticks)
    x_m = v_m = x_s = v_s = 0.0
    x_c_prev = 0.0
    energy = e_min = 0.0
    depth = 0.0
    for n in range(4000):
        t = n * DT
        intent = 0.02 * math.sin(math.pi * t / 4.0) ** 2  # 0 -> 20 mm -> 0 over 4 s
        f_h = 200.0 * (intent - x_m) - 5.0 * v_m
        f_e_now = -1000.0 * (x_s - 0.005) - 5.0 * v_s if x_s > 0.005 else 0.0
        line.append(f_e_now)
        f_disp = k_f * line.popleft()  # the display, delayed
        damp = 0.0
        if mode != "off":
            act = master_pc.step(np.array([-f_disp, 0, 0]), np.array([v_m, 0, 0]))
            damp = act.force_N[0]
        f_m = f_disp + damp
        v_m_new = v_m + DT * (f_h + f_m) / 0.15
        v_port = 0.5 * (v_m + v_m_new)
        if mode != "off":
            master_pc.record(np.array([-f_m, 0, 0]), np.array([v_port, 0, 0]))
        x_m += DT * v_m_new
        v_m = v_m_new
        x_c = k_p * x_m
        v_c = (x_c - x_c_prev) / DT
        x_c_prev = x_c
        x_ref, v_ref = x_c, v_c
        if mode == "bilateral":
            a = slave_pc.command(
                np.array([x_c, 0, 0]),
                np.array([v_c, 0, 0]),
                np.array([f_e_now, 0, 0]),
                np.array([v_s, 0, 0]),
            )
            x_ref, v_ref = a.position_m[0], a.velocity_m_per_s[0]
        f_ctrl = 2000.0 * (x_ref - x_s) + 60.0 * (v_ref - v_s) + active_slave_N_s_per_m * v_s
        v_s_new = v_s + DT * (f_ctrl + f_e_now) / 1.0
        x_s += DT * v_s_new
        v_s_mean = 0.5 * (v_s + v_s_new)
        v_s = v_s_new
        if mode == "bilateral":
            slave_pc.record(np.array([f_e_now, 0, 0]), np.array([v_s_mean, 0, 0]))
        energy += DT * (f_h * v_port + w * f_e_now * v_s_mean)
        e_min = min(e_min, energy)
        depth = max(depth, x_s - 0.005)
    return {"min_energy_J": e_min, "depth_m": depth}


def test_an_active_slave_is_made_passive_by_bilateral_and_not_by_the_master_port_alone():
    """Negative damping in the slave's drive (+40 N s/m) and a 50 ms display delay: the
    two-port generates energy, which the master-port controller cannot see; the bilateral
    network keeps it within 1 mJ (the wall is still pressed, less deeply)."""
    off = _one_dof_loop("off", 0.05, 40.0)
    master = _one_dof_loop("master", 0.05, 40.0)
    bilateral = _one_dof_loop("bilateral", 0.05, 40.0)
    assert off["min_energy_J"] < -5e-3
    assert master["min_energy_J"] < -5e-3
    assert bilateral["min_energy_J"] > -1e-3
    assert 0.0 < bilateral["depth_m"] < master["depth_m"]


def test_bilateral_changes_nothing_where_the_loop_is_already_passive_without_delay() -> None:
    """No delay and a passive slave: with the shipped initial storage of the slave tank
    (0.5 mJ, which the 8 µJ the discretization costs stays far inside) the bilateral run is
    the master-port run, tick for tick; with none, the slave side acts on those 8 µJ."""
    initial = PassivityConfig().slave_initial_energy_J
    master = _one_dof_loop("master", 0.0, 0.0, initial)
    assert -1e-4 < master["min_energy_J"] < 0.0
    assert _one_dof_loop("bilateral", 0.0, 0.0, initial) == master
    assert _one_dof_loop("bilateral", 0.0, 0.0, 0.0) != master


# --- the real loop (in-process, shortened scenarios, small frames the estimators here ignore)

ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]
SMALL = ["cameras.0.width=96", "cameras.0.height=72"]


def _simulate(name: str, seconds: float, *overrides: str):
    from teleop.scenario import load_scenario
    from teleop.session import simulate

    scn = load_scenario(
        ROOT / "scenarios" / f"{name}.toml",
        ['estimator.name="oracle"', f"duration_s={seconds}", *SMALL, *overrides],
    )
    log, _ = simulate(scn, in_process=True)
    return log


def test_in_free_space_bilateral_is_the_master_port_loop_tick_for_tick() -> None:
    """No tissue force, so the slave side has nothing to observe: same display, same tool
    path, no drift."""
    master = _simulate("free_space", 1.6, "feedback.passivity=master")
    bilateral = _simulate("free_space", 1.6, "feedback.passivity=bilateral")
    assert np.array_equal(master.f_display_N, bilateral.f_display_N)
    assert np.array_equal(master.x_tool_m, bilateral.x_tool_m)
    assert not bilateral.slave_pc_active.any() and not bilateral.slave_drift_m.any()
    assert bilateral.slave_passivity["drawn_from_master_J"] == 0.0


@pytest.mark.parametrize("observer", ["estimate", "true_force"])
def test_palpation_active_with_the_master_port_alone_is_passive_bilateral(observer: str) -> None:
    """Palpating (press, then 1-4 Hz in and out): the slave does work on the tissue the
    master-port controller cannot see (several mJ below zero); the bilateral network keeps the
    two-port within 1 mJ, the slave yielding (drift) to do so."""
    master = _simulate("palpate", 4.5, "feedback.passivity=master")
    bilateral = _simulate(
        "palpate",
        4.5,
        "feedback.passivity=bilateral",
        f'feedback.passivity.slave_observer="{observer}"',
    )
    assert master.energy_J.min() < -3e-3
    assert bilateral.energy_J.min() > -1e-3
    assert bilateral.slave_pc_active.any()
    assert 0.0 < np.linalg.norm(bilateral.slave_drift_m, axis=1).max() < 0.02
