"""The soft tissue: an elastic layer bonded to a rigid base, in contact with the grasper's face.

Each physics step, `TissueLayer.wrench` reads where the jaws' tip cells are, solves their
normal contact with the layer by boundary elements (robots.layer_contact), adds Kelvin-Voigt
damping, Coulomb friction and the grasp, and returns the force and torque the tissue puts on the
instrument. The simulation applies that wrench to the instrument body inside MuJoCo's step, so
the arm, its controller and the F/T sensor see it like any other external load. docs/physics.md
gives the model, its references and its validation.

- **Normal:** the cells' penetrations below the undeformed surface, delta (n,), give forces
  f = solve(C, delta) >= 0 (active set), plus the damping tau * C_A^-1 d(delta)/dt of the loaded
  cells: a Kelvin-Voigt solid with retardation time tau (`retardation_time_s`).
- **Friction:** one elastic-plastic bristle at the pressure centroid: tangential stiffness of a
  bonded circular contact of the loaded area on a half-space, k_t = 8 G a / (2 - nu) (Mindlin
  1949; Johnson 1985, eq. 7.37), damped with the same tau, and capped at mu * F_n: past that the
  anchor slides (Coulomb).
- **Grasp:** closing the jaws with their face at least `GRASP_MIN_DEPTH_M` in the tissue bonds
  the surface under the face to it: f = C^-1 delta of either sign (lifting pulls), and the
  anchor no longer slides. The grip holds while the tension and shear it carries stay below
  2 mu F_grip (friction on both jaws' faces, each squeezed with the grip force); past that the
  tissue slips out of the jaws (counted in `grasp_slips`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
import numpy.typing as npt

from robots.layer_contact import IndenterContact, LayerMaterial, deflection_field
from robots.scene_config import InstrumentConfig, TissueConfig

FloatArray = npt.NDArray[np.float64]

#: Depth of the closed face in the tissue [m] below which closing the jaws grasps nothing: the
#: jaws close on air or skim the surface.
GRASP_MIN_DEPTH_M = 0.0005
#: A cell counts in contact with more than this penetration [m] (numerical zero).
_CONTACT_EPS_M = 1e-9
#: The jaws' compliance matrix is rebuilt when a jaw has turned this far since [rad].
_REBUILD_JAW_RAD = 0.01


def mindlin_tangential_stiffness_N_per_m(
    youngs_modulus_Pa: float, poisson_ratio: float, radius_m: float
) -> float:
    """k_t = 8 G a / (2 - nu) of a bonded circular contact on a half-space [N/m] (Mindlin)."""
    shear = youngs_modulus_Pa / (2.0 * (1.0 + poisson_ratio))
    return 8.0 * shear * radius_m / (2.0 - poisson_ratio)


@dataclass
class TissueContactState:
    """What the tissue did this step (world frame unless named otherwise)."""

    force_N: FloatArray = field(default_factory=lambda: np.zeros(3))  # on the instrument
    point_m: FloatArray = field(default_factory=lambda: np.zeros(3))  # where it acts
    normal_N: float = 0.0  # compressive normal force (negative: the grasp pulls) [N]
    tangential_N: FloatArray = field(default_factory=lambda: np.zeros(2))  # tissue frame [N]
    cell_forces_N: FloatArray = field(default_factory=lambda: np.zeros(0))  # (n,) [N]
    cell_xy_m: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))  # tissue frame
    stick_m: FloatArray = field(default_factory=lambda: np.zeros(2))  # bristle stretch [m]
    sliding: bool = False
    in_contact: bool = False


class TissueLayer:
    """The tissue's mechanics against the grasper's face cells.

    Args:
        tissue: Tissue configuration (material, pose, extent).
        instrument: Instrument configuration (grip force).
        model: Compiled physics model.
        jaw_body_ids: MuJoCo ids of the two jaw bodies.
        jaw_qpos_ids: Their hinge angles' qpos addresses.
        cells_local: Per jaw, (n_k, 3) face-cell centres in the jaw's frame [m].
        cell_half: (n, 2) cell half sizes in the face plane [m], both jaws stacked.
        instrument_body_id: The body the wrench is applied to.
    """

    def __init__(
        self,
        tissue: TissueConfig,
        instrument: InstrumentConfig,
        model: mujoco.MjModel,
        jaw_body_ids: npt.NDArray[np.int_],
        jaw_qpos_ids: npt.NDArray[np.int_],
        cells_local: list[FloatArray],
        cell_half: FloatArray,
        instrument_body_id: int,
    ) -> None:
        self.config = tissue
        self.material = LayerMaterial(
            tissue.youngs_modulus_Pa, tissue.poisson_ratio, tissue.thickness_m
        )
        self.mu = float(tissue.friction)
        self.tau_s = float(tissue.retardation_time_s)
        self.grip_limit_N = 2.0 * self.mu * float(instrument.grip_force_N)
        self.model = model
        self._jaw_ids = np.asarray(jaw_body_ids, dtype=int)
        self._jaw_qpos = np.asarray(jaw_qpos_ids, dtype=int)
        self._cells_local = [np.asarray(c, dtype=float) for c in cells_local]
        self._cell_half = np.asarray(cell_half, dtype=float)
        self._cell_area = 4.0 * self._cell_half[:, 0] * self._cell_half[:, 1]
        self._inst = int(instrument_body_id)
        self._origin = np.asarray(tissue.pos_m, dtype=float)
        c, s = np.cos(tissue.yaw_rad), np.sin(tissue.yaw_rad)
        self._rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # world <- tissue
        self._half_extent = 0.5 * np.asarray(tissue.size_m, dtype=float)
        self._contact: IndenterContact | None = None
        self._built_jaw = np.full(2, np.inf)
        self._dt = float(model.opt.timestep)
        self.reset()

    # --- state ------------------------------------------------------------------------------
    def reset(self) -> None:
        """Unloaded, no grasp, no stick."""
        self._anchor: FloatArray | None = None  # tissue-frame xy of the bristle's root
        self._prev_local: FloatArray | None = None  # last step's cell positions, tissue frame
        self.grasped = False
        self.grasp_slips = 0
        self.state = TissueContactState()

    @property
    def n_cells(self) -> int:
        return sum(len(c) for c in self._cells_local)

    def cells_world(self, data: mujoco.MjData) -> FloatArray:
        """Face-cell centres (n, 3) [m] in world."""
        return np.concatenate(
            [
                data.xpos[body] + local @ data.xmat[body].reshape(3, 3).T
                for body, local in zip(self._jaw_ids, self._cells_local, strict=True)
            ]
        )

    def _compliance(self, data: mujoco.MjData) -> IndenterContact:
        """The face cells' contact model at the jaws' current opening (cached)."""
        jaw = data.qpos[self._jaw_qpos]
        if self._contact is None or np.max(np.abs(jaw - self._built_jaw)) > _REBUILD_JAW_RAD:
            r_inst = data.xmat[self._inst].reshape(3, 3)
            xy = []
            for body, local in zip(self._jaw_ids, self._cells_local, strict=True):
                p = data.xpos[body] + local @ data.xmat[body].reshape(3, 3).T
                xy.append(((p - data.xpos[self._inst]) @ r_inst)[:, :2])
            self._contact = IndenterContact(np.concatenate(xy), self._cell_half, self.material)
            self._built_jaw = jaw.copy()
        return self._contact

    # --- grasp ------------------------------------------------------------------------------
    def try_grasp(self, data: mujoco.MjData) -> bool:
        """Bond the surface under the closed face to it if the face is in the tissue."""
        local = (self.cells_world(data) - self._origin) @ self._rot
        inside = np.all(np.abs(local[:, :2]) <= self._half_extent, axis=1)
        if not inside.any() or float(np.mean(-local[inside, 2])) < GRASP_MIN_DEPTH_M:
            return False
        self.grasped = True
        self._anchor = None  # set from the centroid on the next step
        return True

    def release(self) -> None:
        """Let go of the grasped tissue."""
        self.grasped = False
        self._anchor = None

    # --- the step ---------------------------------------------------------------------------
    def wrench(self, data: mujoco.MjData) -> TissueContactState:
        """Tissue force on the instrument now (after MuJoCo's position stage of the step).

        Rates (the damping's d(delta)/dt and the contact's sliding speed) are backward
        differences over the last step.
        """
        local = (self.cells_world(data) - self._origin) @ self._rot  # tissue frame (n, 3)
        delta = -local[:, 2]
        prev, self._prev_local = self._prev_local, local
        if not self.grasped and float(delta.max()) <= _CONTACT_EPS_M:
            self._anchor = None
            if self.state.in_contact or self.state.cell_forces_N.size:
                self.state = TissueContactState()
            return self.state
        if prev is None or prev.shape != local.shape:
            prev = local
        vel = (local - prev) / self._dt
        rate = -vel[:, 2]
        contact = self._compliance(data)
        if self.grasped:
            f = contact.solve_bonded(delta + self.tau_s * rate)
        else:
            outside = (np.abs(local[:, 0]) > self._half_extent[0]) | (
                np.abs(local[:, 1]) > self._half_extent[1]
            )
            if outside.any():
                delta = np.where(outside, -np.inf, delta)
            f_el, f_rate = contact.solve_with_rate(delta, rate)
            f = np.where(f_el > 0.0, np.maximum(f_el + self.tau_s * f_rate, 0.0), 0.0)
        normal = float(f.sum())
        loaded = f != 0.0
        n_loaded = int(np.count_nonzero(loaded))
        if n_loaded == 0:
            self._anchor = None
            self.state = TissueContactState()
            return self.state
        weights = np.abs(f)
        centre = (weights @ local[:, :2]) / float(weights.sum())  # tissue frame (2,)
        v_centre = (weights @ vel[:, :2]) / float(weights.sum())
        a_eff = float(np.sqrt(self._cell_area[loaded].sum() / np.pi))
        k_t = mindlin_tangential_stiffness_N_per_m(
            self.material.youngs_modulus_Pa, self.material.poisson_ratio, a_eff
        )
        if self._anchor is None:
            self._anchor = centre.copy()
        f_t = -k_t * (centre - self._anchor + self.tau_s * v_centre)
        sliding = False
        mag = float(np.hypot(f_t[0], f_t[1]))
        if not self.grasped:
            limit = self.mu * max(normal, 0.0)
            if mag > limit:
                sliding = True
                f_t *= limit / mag
                # The root slides so that the stretch carries the Coulomb force.
                self._anchor = centre + f_t / k_t
        elif float(np.hypot(max(-normal, 0.0), mag)) > self.grip_limit_N:
            # The grip cannot hold this pull: the tissue slips out of the jaws.
            self.grasp_slips += 1
            self.release()
            return self.wrench(data)
        r = self._rot
        force_world = np.array(
            [
                r[0, 0] * f_t[0] + r[0, 1] * f_t[1],
                r[1, 0] * f_t[0] + r[1, 1] * f_t[1],
                normal,
            ]
        )
        point = self._origin + np.array(
            [
                r[0, 0] * centre[0] + r[0, 1] * centre[1],
                r[1, 0] * centre[0] + r[1, 1] * centre[1],
                0,
            ]
        )
        self.state = TissueContactState(
            force_N=force_world,
            point_m=point,
            normal_N=normal,
            tangential_N=f_t,
            cell_forces_N=f,
            cell_xy_m=local[:, :2],
            stick_m=centre - self._anchor,
            sliding=sliding,
            in_contact=True,
        )
        return self.state

    def apply(self, data: mujoco.MjData) -> None:
        """Compute the wrench now and put it on the instrument body for the rest of the step."""
        st = self.wrench(data)
        if not st.in_contact:
            data.xfrc_applied[self._inst] = 0.0
            return
        r, f = st.point_m - data.xipos[self._inst], st.force_N
        data.xfrc_applied[self._inst, :3] = f
        data.xfrc_applied[self._inst, 3:] = (
            r[1] * f[2] - r[2] * f[1],
            r[2] * f[0] - r[0] * f[2],
            r[0] * f[1] - r[1] * f[0],
        )

    # --- what the camera sees ---------------------------------------------------------------
    def surface_displacement(
        self, vertex_xy: FloatArray, state: TissueContactState | None = None
    ) -> FloatArray:
        """Displacement (m, 3) [m] of surface points at tissue-frame (m, 2) rest positions.

        Normal: the layer's deflection under the cell forces (near the load the full boundary
        element sum, far from it one point load). Tangential: the bristle's stretch, carried by
        the surface around the contact in proportion to its deflection (for the picture only).

        Args:
            vertex_xy: The points' rest positions in the tissue frame (m, 2) [m].
            state: The contact state to deflect by (default: now's, `state`); a frame
                rendered later passes the one of its capture instant.
        """
        st = self.state if state is None else state
        out = np.zeros((len(vertex_xy), 3))
        if not st.in_contact or st.cell_forces_N.size == 0:
            return out
        f = st.cell_forces_N
        loaded = f != 0.0
        cells, half, fl = st.cell_xy_m[loaded], self._cell_half[loaded], f[loaded]
        w = deflection_field(vertex_xy, cells, half, fl, self.material)
        centre = (np.abs(fl) @ cells) / float(np.abs(fl).sum())
        out[:, 2] = -w
        peak = float(deflection_field(centre[None, :], cells, half, fl, self.material)[0])
        if abs(peak) > 1e-12 and np.any(st.stick_m):
            share = np.clip(w / peak, 0.0, 1.0)
            out[:, :2] = share[:, None] * st.stick_m[None, :]
        return out
