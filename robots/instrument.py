"""The surgical instrument: geometry and inertia, shared by the Pinocchio and MuJoCo models.

Frames (all with z along the shaft, pointing from the flange to the tip):
  ft_sensor  at the flange, where the paper's ATI sensor sits between robot and instrument;
  jaw_base   at the end of the shaft, where the jaws are hinged (about the sensor x axis);
  tool_tip   at the tips of the closed jaws.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robots.scene_config import InstrumentConfig

HOUSING_LENGTH_M = 0.03  # sensor + adapter housing in front of the flange [m]
HOUSING_RADIUS_M = 0.02  # [m]
HOUSING_MASS_SHARE = 0.6  # share of the instrument mass in the housing [-]
JAW_HALF_WIDTH_M = 0.0025  # half width of one jaw (along x) [m]
JAW_HALF_THICK_M = 0.0012  # half thickness of one jaw (along y) [m]


@dataclass(frozen=True)
class RigidInertia:
    """Mass, centre of mass and rotational inertia about the centre of mass, in a body frame."""

    mass_kg: float
    com_m: np.ndarray  # (3,)
    inertia_kgm2: np.ndarray  # (3, 3) about the com


def _cylinder_inertia(mass: float, radius: float, length: float) -> np.ndarray:
    ixx = mass * (3.0 * radius**2 + length**2) / 12.0
    izz = 0.5 * mass * radius**2
    return np.diag([ixx, ixx, izz])


def _box_inertia(mass: float, half: np.ndarray) -> np.ndarray:
    a, b, c = 2.0 * half
    return mass / 12.0 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])


def combine(parts: list[RigidInertia]) -> RigidInertia:
    """Parallel-axis sum of rigid parts given in the same frame."""
    m = sum(p.mass_kg for p in parts)
    com = np.sum([p.mass_kg * p.com_m for p in parts], axis=0) / m
    inertia = np.zeros((3, 3))
    for p in parts:
        r = p.com_m - com
        inertia += p.inertia_kgm2 + p.mass_kg * (float(r @ r) * np.eye(3) - np.outer(r, r))
    return RigidInertia(m, com, inertia)


@dataclass(frozen=True)
class InstrumentGeometry:
    """Derived geometry of the instrument, in the ft_sensor frame."""

    config: InstrumentConfig

    @property
    def shaft_start_m(self) -> float:
        return HOUSING_LENGTH_M

    @property
    def jaw_base_m(self) -> float:
        """Distance from the sensor to the jaw hinge along the shaft [m]."""
        return self.config.shaft_length_m

    @property
    def tip_m(self) -> float:
        """Distance from the sensor to the closed jaw tips along the shaft [m]."""
        return self.config.shaft_length_m + self.config.jaw_length_m

    @property
    def jaw_half_size_m(self) -> np.ndarray:
        return np.array([JAW_HALF_WIDTH_M, JAW_HALF_THICK_M, 0.5 * self.config.jaw_length_m])

    def body_inertia(self) -> RigidInertia:
        """Housing + shaft (the rigid instrument body without its jaws), sensor frame."""
        c = self.config
        m_house = HOUSING_MASS_SHARE * c.mass_kg
        m_shaft = c.mass_kg - m_house
        house = RigidInertia(
            m_house,
            np.array([0.0, 0.0, 0.5 * HOUSING_LENGTH_M]),
            _cylinder_inertia(m_house, HOUSING_RADIUS_M, HOUSING_LENGTH_M),
        )
        length = c.shaft_length_m - HOUSING_LENGTH_M
        shaft = RigidInertia(
            m_shaft,
            np.array([0.0, 0.0, HOUSING_LENGTH_M + 0.5 * length]),
            _cylinder_inertia(m_shaft, c.shaft_radius_m, length),
        )
        return combine([house, shaft])

    def jaw_inertia_local(self) -> RigidInertia:
        """One jaw in its own hinge frame (hinge at origin, jaw along +z)."""
        c = self.config
        return RigidInertia(
            c.jaw_mass_kg,
            np.array([0.0, 0.0, 0.5 * c.jaw_length_m]),
            _box_inertia(c.jaw_mass_kg, self.jaw_half_size_m),
        )

    def jaw_offsets_m(self) -> tuple[np.ndarray, np.ndarray]:
        """Hinge positions of the two jaws in the sensor frame (either side of the axis)."""
        z = self.jaw_base_m
        return (np.array([0.0, JAW_HALF_THICK_M, z]), np.array([0.0, -JAW_HALF_THICK_M, z]))

    def total_inertia_closed(self) -> RigidInertia:
        """Instrument with both jaws closed, in the sensor frame (what Pinocchio carries)."""
        jaw = self.jaw_inertia_local()
        parts = [self.body_inertia()]
        for off in self.jaw_offsets_m():
            parts.append(RigidInertia(jaw.mass_kg, jaw.com_m + off, jaw.inertia_kgm2))
        return combine(parts)
