"""The tool-tissue wrench as the F/T sensor at the instrument base reads it.

MuJoCo's force/torque site sensors do not see flex contacts (DESIGN.md), so the reading is
built from what acts on the instrument from outside: every contact between an instrument geom
and anything else (mj_contactForce) plus the grasp constraints that hold tissue vertices to the
instrument. Summing external forces is what the paper's offset compensation leaves of a real
sensor's reading once the instrument's weight and inertia are removed.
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
    eq_ids: np.ndarray,
    point_m: np.ndarray,
) -> WorldWrench:
    """Sum of contact and connect-constraint forces that act on `body_ids` from other bodies.

    Args:
        model, data: The simulation (after mj_step or mj_forward).
        body_ids: Bodies of the instrument (rigid body and jaws).
        eq_ids: Connect constraints whose body1 is one of `body_ids` (grasp slots).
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
    if len(eq_ids):
        active = data.eq_active[eq_ids]
        if np.any(active):
            eq_set = {int(e) for e, a in zip(eq_ids, active, strict=True) if a}
            is_eq = data.efc_type[: data.nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY
            rows = np.flatnonzero(is_eq)
            for eq in eq_set:
                r = rows[data.efc_id[rows] == eq]
                if len(r) != 3:
                    continue
                f = data.efc_force[r].copy()  # acts on body1 (the instrument) at its anchor
                b1 = int(model.eq_obj1id[eq])
                anchor = data.xpos[b1] + data.xmat[b1].reshape(3, 3) @ model.eq_data[eq, 0:3]
                force += f
                torque += _cross(anchor - point_m, f)
    return WorldWrench(force, torque)


def to_sensor_frame(w: WorldWrench, rotation_world_sensor: np.ndarray) -> np.ndarray:
    """[F; T] (6,) expressed in the sensor frame."""
    r_t = rotation_world_sensor.T
    return np.concatenate([r_t @ w.force_N, r_t @ w.torque_Nm])
