"""Shared helpers for slave tests: drive the tool tip with the impedance controller."""

from __future__ import annotations

import numpy as np
import pytest

from robots.impedance_controller import CartesianImpedanceController, PoseReference
from robots.scene_config import SceneConfig
from robots.simulation import SlaveSimulation, SlaveState

DOWN = np.diag([1.0, -1.0, -1.0])  # instrument pointing down, sensor x along world x


class Driver:
    """Moves the tool tip of a simulation to targets and reads the state."""

    def __init__(self, sim: SlaveSimulation) -> None:
        self.sim = sim
        self.ctl = CartesianImpedanceController(sim.slave_model)
        self.surface_z = sim.config.tissue.pos_m[2]
        self.centre = np.array(sim.config.tissue.pos_m[:2])

    def go(self, target: np.ndarray, duration_s: float) -> SlaveState:
        for _ in range(int(round(duration_s / self.sim.config.timestep_s))):
            tau = self.ctl.torque(self.sim.q(), self.sim.dq(), PoseReference.still(target, DOWN))
            self.sim.step(tau)
        return self.sim.state()

    def at(self, height_m: float, xy: np.ndarray | None = None) -> np.ndarray:
        xy = self.centre if xy is None else xy
        return np.array([xy[0], xy[1], self.surface_z + height_m])

    def press_to_depth(self, depth_m: float, settle_s: float = 0.35) -> SlaveState:
        """Servo the commanded depth so the tip ends `depth_m` below the rest surface."""
        cmd = depth_m
        st = self.sim.state()
        for _ in range(4):
            st = self.go(self.at(-cmd), settle_s)
            cmd += depth_m - (self.surface_z - st.tip_pos_m[2])
        return st


@pytest.fixture
def slave() -> SlaveSimulation:
    sim = SlaveSimulation(SceneConfig(), render=False)
    yield sim
    sim.close()


@pytest.fixture
def driver(slave: SlaveSimulation) -> Driver:
    return Driver(slave)
