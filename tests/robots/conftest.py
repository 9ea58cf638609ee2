"""Shared helpers for slave tests: drive the tool tip with the impedance controller."""

from __future__ import annotations

import pytest

from robots.probe import DOWN, ToolProbe
from robots.scene_config import SceneConfig
from robots.simulation import SlaveSimulation

__all__ = ["DOWN", "Driver"]

Driver = ToolProbe  # the tests' name for it


@pytest.fixture
def slave() -> SlaveSimulation:
    sim = SlaveSimulation(SceneConfig(), render=False)
    yield sim
    sim.close()


@pytest.fixture
def driver(slave: SlaveSimulation) -> Driver:
    return Driver(slave)
