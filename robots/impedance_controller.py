"""Cartesian impedance control of the tool tip on the Pinocchio model.

tau = C(q, dq) dq + g(q) + J^T (K e + D (v_ref - v)) + N^T (K_n (q_n - q) - D_n dq)
with e the 6-D pose error [position; rotation vector] of the tool tip, J its world-aligned
Jacobian and N the dynamically consistent nullspace projector for the posture task.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from robots.config import field
from robots.slave_model import SlaveModel


@dataclass
class ImpedanceGains:
    """Gains of the Cartesian impedance controller."""

    stiffness_N_per_m: float = field(2000.0, gt=0.0, max=1e5)  # translational K [N/m]
    damping_N_s_per_m: float = field(120.0, min=0.0, max=1e4)  # translational D [N s/m]
    rot_stiffness_Nm_per_rad: float = field(60.0, gt=0.0, max=1e4)  # rotational K [N m/rad]
    rot_damping_Nms_per_rad: float = field(8.0, min=0.0, max=1e3)  # rotational D [N m s/rad]
    nullspace_stiffness_Nm_per_rad: float = field(8.0, min=0.0, max=1e3)  # posture K_n
    nullspace_damping_Nms_per_rad: float = field(1.5, min=0.0, max=1e2)  # posture D_n


@dataclass(frozen=True)
class PoseReference:
    """Desired tool-tip pose and twist in the world."""

    position_m: np.ndarray  # (3,)
    rotation: np.ndarray  # (3, 3) desired orientation of the sensor/tip frame
    velocity_m_s: np.ndarray  # (3,)
    angular_velocity_rad_s: np.ndarray  # (3,)

    @staticmethod
    def still(position_m: np.ndarray, rotation: np.ndarray) -> PoseReference:
        return PoseReference(
            np.asarray(position_m, float), np.asarray(rotation, float), np.zeros(3), np.zeros(3)
        )


class CartesianImpedanceController:
    """Makes the tool tip behave like a spring-damper around a 6-D reference.

    Args:
        model: Pinocchio model of arm + instrument.
        gains: Impedance gains.
        q_posture: Joint posture of the nullspace task [rad]; default the model's home.
    """

    def __init__(
        self,
        model: SlaveModel,
        gains: ImpedanceGains | None = None,
        q_posture: np.ndarray | None = None,
    ) -> None:
        self.model = model
        self.gains = gains or ImpedanceGains()
        self.q_posture = model.q_home.copy() if q_posture is None else np.asarray(q_posture)
        g = self.gains
        self.K = np.diag([g.stiffness_N_per_m] * 3 + [g.rot_stiffness_Nm_per_rad] * 3)
        self.D = np.diag([g.damping_N_s_per_m] * 3 + [g.rot_damping_Nms_per_rad] * 3)

    def pose_error(self, q: np.ndarray, ref: PoseReference) -> np.ndarray:
        """(6,) [p_ref - p; log(R_ref R^T)] in the world frame."""
        pose = self.model.tip_pose(q)
        e_rot = pin.log3(ref.rotation @ pose.rotation.T)
        return np.concatenate([ref.position_m - pose.position_m, e_rot])

    def torque(self, q: np.ndarray, dq: np.ndarray, ref: PoseReference) -> np.ndarray:
        """Joint torques (nv,) [N m] for state (q, dq) and reference `ref`."""
        m = self.model
        pose, J, nle, M = m.control_terms(q, dq)  # one Pinocchio pass: pose, J (6, nv), C dq + g, M
        e_rot = pin.log3(ref.rotation @ pose.rotation.T)
        e = np.concatenate([ref.position_m - pose.position_m, e_rot])
        twist = J @ dq
        v_ref = np.concatenate([ref.velocity_m_s, ref.angular_velocity_rad_s])
        wrench = self.K @ e + self.D @ (v_ref - twist)
        tau = nle + J.T @ wrench
        if m.nv > 6:
            Minv_JT = np.linalg.solve(M, J.T)  # (nv, 6)
            lam = np.linalg.inv(J @ Minv_JT + 1e-6 * np.eye(6))  # task-space inertia
            J_bar = Minv_JT @ lam  # dynamically consistent pseudo-inverse (nv, 6)
            N_T = np.eye(m.nv) - J.T @ J_bar.T
            g = self.gains
            tau0 = (
                g.nullspace_stiffness_Nm_per_rad * (self.q_posture - q)
                - g.nullspace_damping_Nms_per_rad * dq
            )
            tau += N_T @ tau0
        return tau
