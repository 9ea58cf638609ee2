"""The tool-tissue wrench as the F/T sensor at the instrument base reads it.

The reading is built from what acts on the instrument from outside: every MuJoCo contact
between an instrument geom and anything else (mj_contactForce; the rigid base under the tissue)
plus the tissue's wrench (robots.tissue), which the simulation applies itself. Summing external
forces is what the paper's offset compensation leaves of a real sensor's reading once the
instrument's weight and inertia are removed.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np


@dataclass(frozen=True)
class WorldWrench:
    """Force on the instrument [N] and torque about a reference point [N m], world frame."""

    force_N: np.ndarray  # (3,)
    torque_Nm: np.ndarray  # (3,)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross costs ~20 us per call on 3-vectors; this is called per contact per tick.
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def external_wrench_on_bodies(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    body_ids: np.ndarray,
    point_m: np.ndarray,
) -> WorldWrench:
    """Sum of the contact forces that act on `body_ids` from other bodies.

    Args:
        model, data: The simulation (after mj_step or mj_forward).
        body_ids: Bodies of the instrument (rigid body and jaws).
        point_m: Reference point for torques (sensor origin), world [m], (3,).
    """
    bodies = set(int(b) for b in body_ids)
    force = np.zeros(3)
    torque = np.zeros(3)
    c6 = np.zeros(6)
    for i in range(data.ncon):
        con = data.contact[i]
        g0, g1 = int(con.geom[0]), int(con.geom[1])
        on0 = g0 >= 0 and int(model.geom_bodyid[g0]) in bodies
        on1 = g1 >= 0 and int(model.geom_bodyid[g1]) in bodies
        if on0 == on1:  # not touching the instrument, or instrument against itself
            continue
        mujoco.mj_contactForce(model, data, i, c6)
        # c6 is in the contact frame; the force acts on geom[1]'s side, -c6 on geom[0]'s.
        f_world = con.frame.reshape(3, 3).T @ c6[:3]
        f_on_tool = -f_world if on0 else f_world
        force += f_on_tool
        torque += _cross(con.pos - point_m, f_on_tool)
    return WorldWrench(force, torque)


def to_sensor_frame(w: WorldWrench, rotation_world_sensor: np.ndarray) -> np.ndarray:
    """[F; T] (6,) expressed in the sensor frame."""
    r_t = rotation_world_sensor.T
    return np.concatenate([r_t @ w.force_N, r_t @ w.torque_Nm])
