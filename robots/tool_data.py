"""The paper's 8-D tool vector X_tool = [P, Lambda, theta, s]."""

from __future__ import annotations

import numpy as np


def shaft_roll_rad(rotation_world_sensor: np.ndarray) -> float:
    """Roll of the instrument about its shaft [rad], in (-pi, pi].

    Measured from a reference direction perpendicular to the shaft: world x projected onto
    the plane normal to the shaft (world y when the shaft is nearly along x), positive by the
    right-hand rule about the shaft axis.
    """
    axis = rotation_world_sensor[:, 2]
    x = rotation_world_sensor[:, 0]
    ref = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    ref = ref - axis * float(ref @ axis)
    ref /= np.linalg.norm(ref)
    # (ref x x) . axis as a triple product; np.cross is slow on 3-vectors in the tick loop.
    triple = float(np.linalg.det(np.stack([ref, x, axis])))
    return float(np.arctan2(triple, ref @ x))


def tool_vector(
    tip_position_m: np.ndarray, rotation_world_sensor: np.ndarray, grasper_opening: float
) -> np.ndarray:
    """X_tool (8,) = [P (m, world), Lambda (unit shaft axis, world), theta (rad), s].

    Args:
        tip_position_m: Tool-tip position in world [m], (3,).
        rotation_world_sensor: Orientation of the sensor frame (z along the shaft), (3, 3).
        grasper_opening: 1 fully open, 0 closed (clipped to [0, 1]).
    """
    axis = rotation_world_sensor[:, 2]
    return np.concatenate(
        [
            np.asarray(tip_position_m, dtype=float),
            axis / np.linalg.norm(axis),
            [shaft_roll_rad(rotation_world_sensor)],
            [float(np.clip(grasper_opening, 0.0, 1.0))],
        ]
    )
