"""The tissue's validation experiments, each a short simulation against its reference: what
tests/robots/test_contact_mechanics.py asserts, bench/sim.py prints and docs/physics.md quotes.

Every function builds its own physics-only simulation (no cameras) of the default scene with
the tissue fields given, drives the instrument with its impedance controller (robots.probe)
and returns measured numbers beside the reference's.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from robots import contact_mechanics as cm
from robots.probe import ToolProbe
from robots.scene_config import InstrumentConfig, SceneConfig, TissueConfig
from robots.simulation import SlaveSimulation

FloatArray = npt.NDArray[np.float64]
PROBE_DEPTHS_M = (0.001, 0.002, 0.004, 0.008)


def face_radius_m(sim: SlaveSimulation) -> float:
    """Radius of the circle with the area of the closed jaws' face (5.0 x 4.8 mm) [m]."""
    half = sim.scene.face_cell_half
    return float(np.sqrt(np.sum(4.0 * half[:, 0] * half[:, 1]) / np.pi))


def _sim(tissue: TissueConfig, instrument: InstrumentConfig | None = None) -> SlaveSimulation:
    cfg = SceneConfig(tissue=tissue, instrument=instrument or InstrumentConfig())
    return SlaveSimulation(cfg, render=False)


@dataclass(frozen=True)
class PunchRow:
    """One depth of a press: measured tip depth [m], force [N] and the bonded punch's [N]."""

    depth_m: float
    force_N: float
    reference_N: float

    @property
    def ratio(self) -> float:
        return self.force_N / self.reference_N


def press_ramp(tissue: TissueConfig, speed_m_s: float = 0.002) -> list[PunchRow]:
    """Press the instrument straight down at `speed_m_s` from 2 mm above the surface; the force
    at the tip depths of PROBE_DEPTHS_M (those <= 0.4 h) against Sneddon x Hayes for the jaws'
    face (equal-area circle)."""
    sim = _sim(tissue)
    probe = ToolProbe(sim)
    probe.go(probe.at(0.002), 0.4)
    h = tissue.thickness_m
    tr = probe.ramp(probe.at(0.002), probe.at(-min(0.0095, 0.4 * h + 0.0015)), speed_m_s)
    a = face_radius_m(sim)
    sim.close()
    rows = []
    for d in PROBE_DEPTHS_M:
        if d <= 0.4 * h:
            k = int(np.argmin(np.abs(tr.depth_m - d)))
            depth = float(tr.depth_m[k])
            ref = cm.bonded_punch_force_N(
                tissue.youngs_modulus_Pa, tissue.poisson_ratio, h, a, depth
            )
            rows.append(PunchRow(depth, float(tr.force_N[k, 2]), ref))
    return rows


def stiffness_at_N_per_m(
    tissue: TissueConfig, offset_xy_m: tuple[float, float] = (0.0, 0.0), depth_m: float = 0.004
) -> float:
    """F / d [N/m] with the tip servoed to `depth_m` at `offset_xy_m` from the tissue centre."""
    sim = _sim(tissue)
    probe = ToolProbe(sim)
    target = probe.centre + np.asarray(offset_xy_m, dtype=float)
    probe.go(probe.at(0.003, target), 0.4)
    cmd, st = depth_m, sim.state()
    for _ in range(4):
        st = probe.go(probe.at(-cmd, target), 0.3)
        cmd += depth_m - (probe.surface_z - st.tip_pos_m[2])
    sim.close()
    return float(st.force_world_N[2] / (probe.surface_z - st.tip_pos_m[2]))


#: Landing points (tissue yaw [rad], offset from the centre [m]): centre, off-centre, yawed.
LANDINGS = ((0.0, (0.0, 0.0)), (0.0, (0.0033, -0.0071)), (0.3, (0.012, 0.005)))


def landing_variation(tissue: TissueConfig | None = None) -> float:
    """(max - min) / mean of F/d at 4 mm over LANDINGS."""
    base = tissue or TissueConfig()
    k = [stiffness_at_N_per_m(replace(base, yaw_rad=yaw), xy) for yaw, xy in LANDINGS]
    return float(np.ptp(k) / np.mean(k))


def slide_ratio(tissue: TissueConfig, speed_m_s: float = 0.005) -> FloatArray:
    """|F_t| / F_n at every step of a 10 mm slide pressed about 4 mm deep."""
    sim = _sim(tissue)
    probe = ToolProbe(sim)
    target = probe.at(-0.0045)  # the tip settles about 4 mm deep
    probe.go(probe.at(0.002), 0.3)
    probe.go(target, 0.6)
    tr = probe.ramp(target, target + [0.010, 0.0, 0.0], speed_m_s)
    sim.close()
    return np.asarray(np.hypot(tr.force_N[:, 0], tr.force_N[:, 1]) / tr.force_N[:, 2])


@dataclass(frozen=True)
class Hysteresis:
    """A load-unload cycle: lost share of the loading work, and the Kelvin-Voigt estimate."""

    speed_m_s: float
    depth_m: float
    loss: float
    kelvin_voigt: float  # 4 tau v / (D + 2 tau v) for a linear spring at constant speed


def hysteresis(tissue: TissueConfig, speed_m_s: float) -> Hysteresis:
    """Press 10 mm of target travel into the tissue and back at `speed_m_s`."""
    sim = _sim(tissue)
    probe = ToolProbe(sim)
    probe.go(probe.at(0.001), 0.4)
    down = probe.ramp(probe.at(0.001), probe.at(-0.009), speed_m_s)
    up = probe.ramp(probe.at(-0.009), probe.at(0.001), speed_m_s)
    sim.close()
    w_in = float(np.trapezoid(down.force_N[:, 2], down.depth_m))
    w_out = -float(np.trapezoid(up.force_N[:, 2], up.depth_m))
    tau, d = tissue.retardation_time_s, float(down.depth_m.max())
    return Hysteresis(
        speed_m_s, d, (w_in - w_out) / w_in, 4 * tau * speed_m_s / (d + 2 * tau * speed_m_s)
    )


@dataclass(frozen=True)
class GraspLift:
    """Grasp, lift, release: the lift [m], the sensor's Fz [N] (positive: the tissue pulls
    the tool towards its tip), the bonded punch's tension [N], slips, force after release [N]."""

    lift_m: float
    tension_N: float
    reference_N: float
    held: bool
    slips: int
    after_release_N: float


def grasp_lift(
    tissue: TissueConfig, lift_m: float = 0.010, grip_force_N: float | None = None
) -> GraspLift:
    """Open over the tissue, enter 3 mm, close, lift the target to `lift_m` above the surface,
    then open the jaws."""
    inst = (
        InstrumentConfig() if grip_force_N is None else InstrumentConfig(grip_force_N=grip_force_N)
    )
    sim = _sim(tissue, inst)
    probe = ToolProbe(sim)
    probe.go(probe.at(0.01), 0.3)
    sim.set_jaw(True)
    probe.go(probe.at(-0.003), 0.6)
    sim.set_jaw(False)
    probe.go(probe.at(-0.003), 0.4)
    st = probe.go(probe.at(lift_m), 1.5)
    height = float(st.tip_pos_m[2] - probe.surface_z)
    held, slips = sim.tissue.grasped, sim.tissue.grasp_slips
    ref = cm.bonded_punch_force_N(
        tissue.youngs_modulus_Pa,
        tissue.poisson_ratio,
        tissue.thickness_m,
        face_radius_m(sim),
        height,
    )
    sim.set_jaw(True)
    after = probe.go(probe.at(lift_m), 0.4)
    sim.close()
    return GraspLift(
        height,
        float(st.wrench_sensor[2]),
        ref,
        held,
        slips,
        float(np.abs(after.wrench_sensor).max()),
    )
