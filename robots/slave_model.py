"""Pinocchio model of the slave: arm from example-robot-data plus the instrument."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from robots.arm_description import arm_spec, clean_urdf
from robots.instrument import InstrumentGeometry
from robots.scene_config import ArmConfig, InstrumentConfig

SENSOR_FRAME = "ft_sensor"
TIP_FRAME = "tool_tip"


@dataclass(frozen=True)
class FramePose:
    """A frame's pose in the world."""

    position_m: np.ndarray  # (3,)
    rotation: np.ndarray  # (3, 3), columns are the frame axes in world coordinates


class SlaveModel:
    """Kinematics and dynamics of arm + instrument (the controller's and observer's model).

    Args:
        arm: Which robot and where its base is.
        instrument: Instrument geometry and inertia.
    """

    def __init__(self, arm: ArmConfig, instrument: InstrumentConfig) -> None:
        self.spec = arm_spec(arm.name)
        self.geometry = InstrumentGeometry(instrument)
        model = pin.buildModelFromXML(clean_urdf(arm.name))
        base = pin.SE3(np.eye(3), np.asarray(arm.base_pos_m, dtype=float))
        # The base offset enters as the placement of the first joint.
        model.jointPlacements[1] = base * model.jointPlacements[1]
        flange_id = model.getFrameId(self.spec.flange_link)
        flange = model.frames[flange_id]
        joint_id = flange.parentJoint
        inertia = self.geometry.total_inertia_closed()
        pin_inertia = pin.Inertia(inertia.mass_kg, inertia.com_m, inertia.inertia_kgm2)
        model.appendBodyToJoint(joint_id, pin_inertia, flange.placement)
        self.sensor_frame_id = model.addFrame(
            pin.Frame(SENSOR_FRAME, joint_id, flange_id, flange.placement, pin.FrameType.OP_FRAME)
        )
        tip = flange.placement * pin.SE3(np.eye(3), np.array([0.0, 0.0, self.geometry.tip_m]))
        self.tip_frame_id = model.addFrame(
            pin.Frame(TIP_FRAME, joint_id, flange_id, tip, pin.FrameType.OP_FRAME)
        )
        self.model = model
        self.data = model.createData()
        self.nq = model.nq
        self.nv = model.nv
        q_home = arm.q_home_rad if arm.q_home_rad is not None else self.spec.q_home_rad
        if len(q_home) != self.nq:
            raise ValueError(f"q_home_rad needs {self.nq} values for {arm.name}, got {len(q_home)}")
        self.q_home = np.asarray(q_home, dtype=float)
        self.effort_limit_Nm = np.asarray(self.spec.effort_limit_Nm, dtype=float)
        self.q_lower = model.lowerPositionLimit.copy()
        self.q_upper = model.upperPositionLimit.copy()

    # --- kinematics -------------------------------------------------------------------------
    def forward(self, q: np.ndarray) -> None:
        """Update joint and frame placements for configuration q (nq,)."""
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)

    def frame_pose(self, q: np.ndarray, frame_id: int) -> FramePose:
        """World pose of a frame at q."""
        self.forward(q)
        o = self.data.oMf[frame_id]
        return FramePose(o.translation.copy(), o.rotation.copy())

    def tip_pose(self, q: np.ndarray) -> FramePose:
        return self.frame_pose(q, self.tip_frame_id)

    def sensor_pose(self, q: np.ndarray) -> FramePose:
        return self.frame_pose(q, self.sensor_frame_id)

    def frame_jacobian(self, q: np.ndarray, frame_id: int) -> np.ndarray:
        """(6, nv) Jacobian [linear; angular] of a frame, world-aligned at the frame origin."""
        return pin.computeFrameJacobian(
            self.model, self.data, q, frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        ).copy()

    def tip_jacobian(self, q: np.ndarray) -> np.ndarray:
        return self.frame_jacobian(q, self.tip_frame_id)

    def control_terms(
        self, q: np.ndarray, dq: np.ndarray
    ) -> tuple[FramePose, np.ndarray, np.ndarray, np.ndarray]:
        """(tip pose, tip Jacobian (6, nv), C(q, dq) dq + g(q) (nv,), M(q) (nv, nv)) from one
        pass of Pinocchio's `computeAllTerms`: what the impedance controller needs each tick,
        the same numbers `tip_pose`, `tip_jacobian`, `nonlinear_effects` and `mass_matrix`
        give with four passes."""
        m, d = self.model, self.data
        pin.computeAllTerms(m, d, q, dq)
        pin.updateFramePlacements(m, d)
        o = d.oMf[self.tip_frame_id]
        pose = FramePose(o.translation.copy(), o.rotation.copy())
        jac = pin.getFrameJacobian(m, d, self.tip_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        mass = np.triu(d.M) + np.triu(d.M, 1).T
        return pose, jac.copy(), d.nle.copy(), mass

    # --- dynamics ---------------------------------------------------------------------------
    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """(nv, nv) joint-space inertia matrix."""
        m = pin.crba(self.model, self.data, q)
        return np.triu(m) + np.triu(m, 1).T

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """(nv,) gravity torques [N m]."""
        return pin.computeGeneralizedGravity(self.model, self.data, q).copy()

    def coriolis(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """(nv, nv) Coriolis matrix C(q, dq) with dM/dt = C + C^T."""
        return pin.computeCoriolisMatrix(self.model, self.data, q, dq).copy()

    def nonlinear_effects(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """(nv,) C(q, dq) dq + g(q) [N m]."""
        return pin.nonLinearEffects(self.model, self.data, q, dq).copy()
