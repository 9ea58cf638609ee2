"""Drive the slave's tool tip with its impedance controller: the probe that the physics tests,
the tissue benchmark and docs/physics.md's measurements share."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from robots.impedance_controller import CartesianImpedanceController, PoseReference
from robots.simulation import SlaveSimulation, SlaveState

FloatArray = npt.NDArray[np.float64]
DOWN = np.diag([1.0, -1.0, -1.0])  # instrument pointing down, sensor x along world x


@dataclass(frozen=True)
class Trace:
    """What a probe motion recorded, one row per physics step."""

    time_s: FloatArray  # (k,)
    tip_m: FloatArray  # (k, 3) world
    depth_m: FloatArray  # (k,) tip below the rest surface (negative above it)
    force_N: FloatArray  # (k, 3) world, environment on the instrument
    wrench_sensor: FloatArray  # (k, 6) sensor frame


class ToolProbe:
    """Moves the tool tip of a simulation to targets, pointing down, and reads the state.

    Args:
        sim: The simulation to drive.
    """

    def __init__(self, sim: SlaveSimulation) -> None:
        self.sim = sim
        self.ctl = CartesianImpedanceController(sim.slave_model)
        self.surface_z = float(sim.config.tissue.pos_m[2])
        self.centre = np.array(sim.config.tissue.pos_m[:2], dtype=float)

    def go(self, target: npt.ArrayLike, duration_s: float) -> SlaveState:
        """Hold the tip target for `duration_s` of physics; the state at the end."""
        ref = PoseReference.still(np.asarray(target, dtype=float), DOWN)
        for _ in range(int(round(duration_s / self.sim.config.timestep_s))):
            self.sim.step(self.ctl.torque(self.sim.q(), self.sim.dq(), ref))
        return self.sim.state()

    def at(self, height_m: float, xy: npt.ArrayLike | None = None) -> FloatArray:
        """The point `height_m` above the rest surface over `xy` (the tissue centre) [m]."""
        p = self.centre if xy is None else np.asarray(xy, dtype=float)
        return np.array([p[0], p[1], self.surface_z + height_m])

    def press_to_depth(self, depth_m: float, settle_s: float = 0.35) -> SlaveState:
        """Servo the commanded depth so the tip ends `depth_m` below the rest surface."""
        cmd = depth_m
        st = self.sim.state()
        for _ in range(4):
            st = self.go(self.at(-cmd), settle_s)
            cmd += depth_m - (self.surface_z - st.tip_pos_m[2])
        return st

    def ramp(self, start: npt.ArrayLike, end: npt.ArrayLike, speed_m_s: float) -> Trace:
        """Move the target along a straight line at `speed_m_s`, recording every step."""
        a, b = np.asarray(start, dtype=float), np.asarray(end, dtype=float)
        dt = self.sim.config.timestep_s
        n = max(1, int(round(float(np.linalg.norm(b - a)) / speed_m_s / dt)))
        rows_t, rows_tip, rows_f, rows_w = [], [], [], []
        for k in range(1, n + 1):
            ref = PoseReference.still(a + (b - a) * (k / n), DOWN)
            self.sim.step(self.ctl.torque(self.sim.q(), self.sim.dq(), ref))
            st = self.sim.state()
            rows_t.append(st.time_s)
            rows_tip.append(st.tip_pos_m)
            rows_f.append(st.force_world_N)
            rows_w.append(st.wrench_sensor)
        tip = np.array(rows_tip)
        return Trace(
            np.array(rows_t), tip, self.surface_z - tip[:, 2], np.array(rows_f), np.array(rows_w)
        )
