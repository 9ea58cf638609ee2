"""`momentum`: generalized momentum observer on the arm's joint torques (De Luca et al.).

r(t) = K_o [p(t) - p(0) - int_0^t (tau + C^T(q, dq) dq - g(q) + r) ds],  p = M(q) dq,
so that dr/dt = K_o (tau_ext - r): r is tau_ext low-passed at K_o. The wrench at the F/T
frame follows from tau_ext = J_s(q)^T W by damped least squares. It uses the nominal
Pinocchio model, so the true arm's joint friction and mass errors show up as estimation
error: good, not perfect, like a real control-based estimator.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from estimator.base import Estimator, InputNeeds
from estimator.observation import FloatArray, Observation
from estimator.registry import register


@register("momentum")
class MomentumObserver(Estimator):
    """Estimates the interaction wrench from q, dq and the applied joint torques.

    Args:
        robot: example-robot-data robot of the slave ("panda" or "ur5").
        gain_per_s: Observer gain K_o [1/s]; the bandwidth of the estimate.
        damping: Regularisation of the Jacobian inversion [-].
        base_pos_m: Arm base position in world [m].
        instrument: Instrument configuration table (defaults: the standard instrument).
    """

    takes_model = False  # its "model" is the Pinocchio model of the arm, built from options

    def __init__(
        self,
        robot: str = "panda",
        gain_per_s: float = 25.0,
        damping: float = 1e-3,
        base_pos_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
        instrument: dict[str, Any] | None = None,
        **_: Any,
    ) -> None:
        from robots.config import from_dict
        from robots.scene_config import ArmConfig, InstrumentConfig
        from robots.slave_model import SlaveModel

        inst = from_dict(InstrumentConfig, instrument or {}, "momentum options", "instrument")
        self.model = SlaveModel(ArmConfig(name=robot, base_pos_m=base_pos_m), inst)
        self.gain_per_s = float(gain_per_s)
        self.damping = float(damping)
        self.reset()

    def input_needs(self) -> InputNeeds:
        # q, dq and tau of its arm model (nq = nv: no free-flyer or quaternion joints)
        return InputNeeds(cameras=(), max_frame_px=0, tool=False, joints=self.model.nv)

    def reset(self) -> None:
        self._r = np.zeros(self.model.nv)
        self._integral = np.zeros(self.model.nv)
        self._p0: FloatArray | None = None
        self._t_prev: float | None = None
        self._f_prev: FloatArray | None = None  # tau - beta at the previous sample

    def update(self, observation: Observation) -> FloatArray:
        m = self.model
        q, dq, tau = (
            np.asarray(v, dtype=float) for v in (observation.q, observation.dq, observation.tau)
        )
        p = m.mass_matrix(q) @ dq
        beta = m.gravity(q) - m.coriolis(q, dq).T @ dq  # g - C^T dq
        t = observation.sim_time_s
        f_now = tau - beta
        if self._p0 is None or self._t_prev is None or self._f_prev is None:
            self._p0 = p
        else:
            dt = max(t - self._t_prev, 0.0)
            # Samples come at camera rate (20 ms): the trapezoid rule on tau - beta halves the
            # integration error of a rectangle; r is the residual at the previous sample.
            self._integral += dt * (0.5 * (f_now + self._f_prev) + self._r)
            self._r = self.gain_per_s * (p - self._p0 - self._integral)
        self._f_prev = f_now
        self._t_prev = t
        J = m.frame_jacobian(q, m.sensor_frame_id)  # (6, nv) world-aligned at the sensor
        A = J @ J.T + self.damping * np.eye(6)
        w_world = np.linalg.solve(A, J @ self._r)  # least-squares J^T w = r
        rot = m.sensor_pose(q).rotation
        return np.concatenate([rot.T @ w_world[:3], rot.T @ w_world[3:]])
