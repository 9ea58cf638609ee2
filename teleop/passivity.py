"""Time-domain passivity observer and controller (Hannaford & Ryu 2002; Ryu, Kwon & Hannaford).

Sign conventions (power into the teleoperator is positive):

- ``F_h``: force the hand applies to the master handle [N], ``v_m``: master velocity [m/s],
  both in the master frame. ``F_h · v_m > 0`` when the hand does work on the teleoperator.
- ``F_e``: force the tissue applies on the instrument [N], ``v_s``: tool-tip velocity [m/s],
  both in one (any) slave-side frame. ``F_e · v_s > 0`` when the tissue does work on the
  teleoperator (it pushes the tool the way it moves, e.g. releasing stored energy); pressing
  into tissue gives ``F_e · v_s < 0``.

The observer integrates, per DESIGN.md,

    E(n) = ΔT Σ_{k<=n} [F_h(k)·v_m(k) + (k_f/k_p) F_e(k)·v_s(k)],    E(0) = 0,

the environment port scaled by k_f/k_p so both ports are in master units (an ideal lossless
teleoperator, F_d = k_f F_e and v_s = k_p v_m, gives zero). With a mass integrated by
semi-implicit Euler, pass the mean velocity over the step (`MasterDevice.port_velocity_m_per_s`)
so the sum equals the kinetic-energy change exactly rather than drifting by ΔT² terms.

The controller keeps a ledger of the energy into the network it protects and, whenever that
would go negative, adds a damping ``alpha`` at the master port (force ``-alpha v_m`` added to
the displayed force), ``alpha = -E / (ΔT |v_m|²)`` bounded by ``alpha_max``. It is told the
port force *without* its own damping and credits the energy its damping dissipates (the
impedance-causality form of Hannaford & Ryu); `PassivityController.record` then books what
really flowed over the tick.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimator.observation import FloatArray
from robots.config import field


@dataclass(frozen=True)
class PassivityConfig:
    """The passivity controller at the master port."""

    enabled: bool = field(True)  # add damping when the observed energy would go negative
    # What the controller's energy ledger observes:
    #  "display" (default): the one-port behind the device, power -F_fb . v_m (needs nothing
    #     but the displayed force and the master velocity);
    #  "two_port": DESIGN.md's two-port, F_h . v_m at the master plus (k_f/k_p) F_hat . dx_s at
    #     the slave, each estimate booked when it arrives against the tool's motion over the
    #     frame it answers (Ryu-Hannaford style delayed energy; implementable, no sensor);
    #  "two_port_true": the same with the privileged true tissue force every tick: a testbed
    #     upper bound that a sensorless system cannot build.
    observer: str = field("display", choices=("display", "two_port", "two_port_true"))
    # [N s/m] alpha_max; keep alpha_max · dt / master mass < 1 so one tick of damping cannot
    # reverse the motion (1 ms and 0.15 kg: below 150 N s/m).
    max_damping_N_s_per_m: float = field(100.0, gt=0.0)
    min_velocity_m_per_s: float = field(1e-4, gt=0.0)  # [m/s] below this no damping is added


def port_power_W(force_N: FloatArray, velocity_m_per_s: FloatArray) -> float:
    """Power F·v [W] through one port."""
    return float(np.dot(np.asarray(force_N, dtype=float), np.asarray(velocity_m_per_s, float)))


def energy_trace_J(
    f_hand_N: FloatArray,
    v_master_m_per_s: FloatArray,
    f_env_N: FloatArray,
    v_tool_m_per_s: FloatArray,
    force_scale: float,
    position_scale: float,
    dt_s: float,
) -> FloatArray:
    """E(n) for whole recordings, each (N, 3): the observer's values at every tick, (N,)."""
    p = np.einsum("ij,ij->i", np.asarray(f_hand_N, float), np.asarray(v_master_m_per_s, float))
    p_env = np.einsum("ij,ij->i", np.asarray(f_env_N, float), np.asarray(v_tool_m_per_s, float))
    return np.cumsum(p + (force_scale / position_scale) * p_env) * dt_s


class PassivityObserver:
    """Energy E(n) flowing into the teleoperator two-port, exactly as DESIGN.md defines it.

    Args:
        force_scale: k_f [N/N].
        position_scale: k_p [m/m].
        dt_s: ΔT [s].
    """

    def __init__(self, force_scale: float, position_scale: float, dt_s: float) -> None:
        if force_scale <= 0.0 or position_scale <= 0.0 or dt_s <= 0.0:
            raise ValueError("force_scale, position_scale and dt_s must be positive")
        self.env_weight = force_scale / position_scale  # k_f / k_p
        self.dt_s = dt_s
        self.reset()

    def reset(self) -> None:
        """E = 0."""
        self.energy_J = 0.0
        self.min_energy_J = 0.0
        self.ticks = 0

    def update(
        self,
        f_hand_N: FloatArray,
        v_master_m_per_s: FloatArray,
        f_env_N: FloatArray | None = None,
        v_tool_m_per_s: FloatArray | None = None,
    ) -> float:
        """Add one tick's port energies and return E(n) [J].

        Args:
            f_hand_N: F_h, hand on master [N], (3,).
            v_master_m_per_s: v_m [m/s], (3,).
            f_env_N: F_e, tissue on instrument [N], (3,) (None: no environment port).
            v_tool_m_per_s: v_s, tool tip [m/s], (3,), same frame as `f_env_N`.
        """
        p = port_power_W(f_hand_N, v_master_m_per_s)
        if f_env_N is not None and v_tool_m_per_s is not None:
            p += self.env_weight * port_power_W(f_env_N, v_tool_m_per_s)
        self.energy_J += p * self.dt_s
        self.min_energy_J = min(self.min_energy_J, self.energy_J)
        self.ticks += 1
        return self.energy_J


@dataclass(frozen=True)
class PassivityAction:
    """What the controller did this tick."""

    force_N: FloatArray  # [N] damping force -alpha v_m to add to the displayed force, (3,)
    damping_N_s_per_m: float  # [N s/m] alpha (0 when inactive)
    energy_J: float  # [J] the controller's ledger with this tick's predicted energy and damping
    predicted_energy_J: float  # [J] the ledger with this tick's predicted energy, no damping
    active: bool  # alpha > 0 this tick


class PassivityController:
    """Variable damping at the master port that keeps the energy ledger non-negative.

    Each tick `step` predicts this tick's port energy from the force about to be applied and
    the current velocity, and picks alpha so that ledger + prediction + alpha |v|² ΔT >= 0
    (Hannaford & Ryu's impedance-causality form: the damping's dissipation is credited). If
    the caller then calls `record` with the force really applied (damping and any device
    clipping included) and the mean velocity over the tick, that exact energy replaces the
    prediction, so the ledger is the true port energy and not a forecast.

    Args:
        config: alpha_max and switches.
        force_scale: k_f [N/N], scales the environment port.
        position_scale: k_p [m/m].
        dt_s: ΔT [s].
    """

    def __init__(
        self, config: PassivityConfig | None, force_scale: float, position_scale: float, dt_s: float
    ) -> None:
        if force_scale <= 0.0 or position_scale <= 0.0 or dt_s <= 0.0:
            raise ValueError("force_scale, position_scale and dt_s must be positive")
        self.config = config or PassivityConfig()
        self.env_weight = force_scale / position_scale  # k_f / k_p
        self.dt_s = dt_s
        self.reset()

    def reset(self) -> None:
        """Empty ledger, no activity."""
        self._ledger_J = 0.0
        self._pending_J = 0.0  # energy booked by the last step, until `record` replaces it
        self.min_energy_J = 0.0
        self.dissipated_J = 0.0  # energy the damping was set to take out so far [J]
        self.active_ticks = 0
        self.ticks = 0

    @property
    def energy_J(self) -> float:
        """The ledger: energy into the protected network so far, damping included [J]."""
        return self._ledger_J

    @property
    def active_fraction(self) -> float:
        """Share of ticks with damping on."""
        return self.active_ticks / self.ticks if self.ticks else 0.0

    def _power_W(
        self, f_port: FloatArray, v: FloatArray, f_env: FloatArray | None, v_tool: FloatArray | None
    ) -> float:
        p = port_power_W(f_port, v)
        if f_env is not None and v_tool is not None:
            p += self.env_weight * port_power_W(f_env, v_tool)
        return p

    def step(
        self,
        f_port_N: FloatArray,
        v_master_m_per_s: FloatArray,
        f_env_N: FloatArray | None = None,
        v_tool_m_per_s: FloatArray | None = None,
    ) -> PassivityAction:
        """Choose alpha for the coming tick.

        Args:
            f_port_N: Force pushing into the protected network at the master port this tick,
                without this controller's damping [N], (3,): F_h for the DESIGN.md two-port, or
                minus the feedback force for the one-port behind the device (`teleop.feedback`).
            v_master_m_per_s: v_m now [m/s], (3,).
            f_env_N: F_e [N], (3,), or None for a one-port.
            v_tool_m_per_s: v_s [m/s], (3,), or None.
        """
        v = np.asarray(v_master_m_per_s, dtype=float)
        predicted = self._ledger_J + self._power_W(f_port_N, v, f_env_N, v_tool_m_per_s) * self.dt_s
        self.ticks += 1
        v2 = float(np.dot(v, v))
        c = self.config
        alpha = 0.0
        if c.enabled and predicted < 0.0 and v2 > c.min_velocity_m_per_s**2:
            alpha = min(-predicted / (self.dt_s * v2), c.max_damping_N_s_per_m)
        dissipated = alpha * v2 * self.dt_s
        if alpha > 0.0:
            self.active_ticks += 1
            self.dissipated_J += dissipated
        self._pending_J = predicted + dissipated - self._ledger_J
        self._ledger_J = predicted + dissipated
        self.min_energy_J = min(self.min_energy_J, self._ledger_J)
        return PassivityAction(-alpha * v, alpha, self._ledger_J, predicted, alpha > 0.0)

    def forfeit_reserve(self) -> None:
        """Drop the energy the ledger holds in reserve (keep it if negative): for a one-port
        whose stored energy vanished without flowing back through the port (a display that
        faded to zero under a still hand), so none of it may be paid out again."""
        self._ledger_J = min(self._ledger_J, 0.0)

    def book(self, energy_J: float) -> float:
        """Add energy that became known late (a delayed port's); returns the ledger."""
        self._ledger_J += float(energy_J)
        self.min_energy_J = min(self.min_energy_J, self._ledger_J)
        return self._ledger_J

    def record(
        self,
        f_port_applied_N: FloatArray,
        v_port_m_per_s: FloatArray,
        f_env_N: FloatArray | None = None,
        v_tool_m_per_s: FloatArray | None = None,
    ) -> float:
        """Replace the last step's prediction by the energy that really flowed; returns the ledger.

        Args:
            f_port_applied_N: Force that really pushed into the network at the master port over
                the tick, this controller's damping included [N], (3,).
            v_port_m_per_s: Mean master velocity over the tick [m/s], (3,)
                (`MasterDevice.port_velocity_m_per_s`).
            f_env_N: F_e over the tick [N], (3,), or None.
            v_tool_m_per_s: v_s over the tick [m/s], (3,), or None.
        """
        actual = self._power_W(f_port_applied_N, v_port_m_per_s, f_env_N, v_tool_m_per_s)
        self._ledger_J += actual * self.dt_s - self._pending_J
        self._pending_J = 0.0
        self.min_energy_J = min(self.min_energy_J, self._ledger_J)
        return self._ledger_J
