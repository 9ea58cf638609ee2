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

import collections
from dataclasses import dataclass

import numpy as np

from estimator.observation import FloatArray
from robots.config import field

#: The passivity modes (`PassivityConfig.mode`, the `feedback.passivity` shorthand).
PASSIVITY_MODES = ("off", "master", "bilateral")


@dataclass(frozen=True)
class PassivityConfig:
    """The passivity controllers: at the master port, and with ``mode = "bilateral"`` also at
    the slave port (`SlavePassivityController`)."""

    # "off": no controller; "master": variable damping at the master port (the default);
    # "bilateral": that plus the slave-side controller on the commanded motion, the two
    # sides trading energy over the channel (the scenario shorthand `feedback.passivity =
    # "bilateral"` sets this)
    mode: str = field("master", choices=PASSIVITY_MODES)
    # the boolean of old (`feedback.passivity = true|false`): false turns both controllers off
    enabled: bool = field(True)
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
    # Bilateral only. What the slave side observes as the force at its port:
    #  "estimate" (default, sensorless): the latest applied estimate, extrapolated over the
    #     tool's motion since its frame with a contact stiffness fitted online to the
    #     estimates (the delay would otherwise hide the energy of a deepening press);
    #  "true_force": the privileged true tissue force every tick, what a sensor at the instrument
    #     would give: a testbed bound a sensorless system cannot build.
    slave_observer: str = field("estimate", choices=("estimate", "true_force"))
    # [m/s] the largest correction of the commanded tool velocity per tick's action
    max_slave_correction_m_per_s: float = field(0.2, gt=0.0)
    # [m/s] how fast the position drift the slave controller caused is taken back when energy
    # allows (Artigas et al. 2011); 0 leaves the drift in place
    drift_compensation_m_per_s: float = field(0.01, min=0.0)
    # [J] energy the slave tank starts with: the network may run this far below zero before
    # the slave side yields (a tank's initial storage; within the 1 mJ passivity tolerance),
    # so the small deficit of a display one estimate late does not make it act on every press
    slave_initial_energy_J: float = field(0.5e-3, min=0.0)
    # [N/m] bound of the online contact stiffness of the "estimate" observer
    max_contact_stiffness_N_per_m: float = field(5000.0, gt=0.0)

    @property
    def active_mode(self) -> str:
        """The mode in effect: "off" when `enabled` is false, else `mode`."""
        return self.mode if self.enabled else "off"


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
        self.withdrawn_J = 0.0  # energy handed to the slave side (`withdraw`) [J]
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
        if c.active_mode != "off" and predicted < 0.0 and v2 > c.min_velocity_m_per_s**2:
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

    def withdraw(self, energy_J: float) -> float:
        """Hand up to `energy_J` of the ledger's positive reserve to another port (the slave
        side of a bilateral network draws what its own tank lacks); returns what was given."""
        given = min(max(float(energy_J), 0.0), max(self._ledger_J, 0.0))
        self._ledger_J -= given
        self.withdrawn_J += given
        return given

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


@dataclass(frozen=True)
class SlaveAction:
    """The slave-side controller's reference for the impedance controller this tick."""

    position_m: FloatArray  # [m] commanded position plus the drift, slave frame, (3,)
    velocity_m_per_s: FloatArray  # [m/s] commanded velocity plus correction and compensation
    correction_m_per_s: FloatArray  # [m/s] the controller's yield along the force, (3,)
    drift_m: FloatArray  # [m] reference minus commanded position after this tick, (3,)
    active: bool  # the controller corrected the motion this tick


class SlavePassivityController:
    """Slave side of the bilateral time-domain passivity network (Ryu, Kwon & Hannaford 2004;
    Artigas et al. 2010, 2011).

    Power at the slave port, in master units like the master ledger, positive into the
    teleoperator: ``P_s = (k_f/k_p) F_s · v_s``, with ``F_s`` the environment's force on the
    tool as the configured observer sees it and ``v_s`` the tool velocity. The slave keeps its
    own tank ``E_s``:

    - `record` (after the physics step) books ``P_s ΔT``. A tank that went negative (the slave
      did work on the tissue) takes what it lacks from the master's ledger
      (`PassivityController.withdraw`): the command path master -> slave has no delay in this
      loop, so that energy is there at once. Energy the tissue gives back beyond the initial
      storage repays the master, up to what the slave has drawn from it, credited there
      `delay_ticks` later (the delay of the estimates that carry the slave's news; energy in
      transit belongs to neither side); the rest stays in the slave's tank. So the master's
      ledger never exceeds what the master port alone gives it: a slave observer that sees
      energy where there was none cannot make the master side less strict than "master".
    - `command` (before the impedance controller) predicts ``E_s + E_m + P_s ΔT`` with the
      tool's velocity now. If that would go negative it adds a correction ``β n`` to the
      commanded velocity along the observed force's direction ``n`` (the tool yields, the
      admittance form of the controller), ``β = deficit / ((k_f/k_p) |F_s| ΔT)`` bounded by
      `max_slave_correction_m_per_s`, and integrates it into the drift ``d``; the impedance
      controller then tracks ``x_c + d``. Without a deficit the drift is taken back at up to
      `drift_compensation_m_per_s`, only as far as the energy available pays for that motion
      (Artigas et al. 2011).

    Args:
        config: The passivity settings (`slave_observer`, bounds).
        master: The master port's controller, whose ledger the slave draws from and credits.
        force_scale: k_f [N/N].
        position_scale: k_p [m/m].
        dt_s: ΔT [s].
        delay_ticks: Ticks the slave -> master channel delays energy (the estimates' latency).
    """

    def __init__(
        self,
        config: PassivityConfig | None,
        master: PassivityController,
        force_scale: float,
        position_scale: float,
        dt_s: float,
        delay_ticks: int = 0,
    ) -> None:
        if force_scale <= 0.0 or position_scale <= 0.0 or dt_s <= 0.0 or delay_ticks < 0:
            raise ValueError("force_scale, position_scale, dt_s must be positive, delay >= 0")
        self.config = config or PassivityConfig(mode="bilateral")
        self.master = master
        self.env_weight = force_scale / position_scale
        self.dt_s = dt_s
        self.delay_ticks = int(delay_ticks)
        self.reset()

    def reset(self) -> None:
        """The tank at its initial energy, no drift, nothing in transit."""
        self.tank_J = self.config.slave_initial_energy_J
        self.drift_m = np.zeros(3)
        self._transit: collections.deque[tuple[int, float]] = collections.deque()  # (due, J)
        self._tick = 0
        self.active_ticks = 0
        self.ticks = 0
        self.drawn_J = 0.0  # taken from the master's ledger
        self.sent_J = 0.0  # sent to the master (arrived or in transit)
        self.min_tank_J = 0.0  # lowest debt of the tank (what neither side could cover)
        self.max_drift_m = 0.0

    @property
    def in_transit_J(self) -> float:
        """Energy sent to the master that has not arrived yet [J]."""
        return float(sum(e for _, e in self._transit))

    @property
    def active_fraction(self) -> float:
        """Share of ticks on which the controller corrected the motion."""
        return self.active_ticks / self.ticks if self.ticks else 0.0

    def command(
        self,
        position_m: FloatArray,
        velocity_m_per_s: FloatArray,
        force_N: FloatArray,
        tool_velocity_m_per_s: FloatArray,
    ) -> SlaveAction:
        """The reference for this tick from the commanded motion (ruckig's).

        Args:
            position_m: Commanded position x_c [m], slave frame, (3,).
            velocity_m_per_s: Commanded velocity v_c [m/s], (3,).
            force_N: Observed environment force on the tool F_s [N], slave frame, (3,).
            tool_velocity_m_per_s: Tool velocity v_s now [m/s], (3,).
        """
        c, dt, w = self.config, self.dt_s, self.env_weight
        f = np.asarray(force_N, dtype=float)
        v_s = np.asarray(tool_velocity_m_per_s, dtype=float)
        self.ticks += 1
        available = self.tank_J + max(self.master.energy_J, 0.0)
        predicted = available + w * float(f @ v_s) * dt
        f_norm = float(np.linalg.norm(f))
        correction = np.zeros(3)
        compensation = np.zeros(3)
        active = False
        if predicted < 0.0 and f_norm > 1e-9:
            n = f / f_norm
            # enough to stop the press the command and the tool are making, no more: the
            # energy formula alone asks for huge yields where the force is still small
            stop = max(-float(np.dot(velocity_m_per_s, n)), 0.0) + max(-float(v_s @ n), 0.0)
            beta = min(-predicted / (w * f_norm * dt), stop, c.max_slave_correction_m_per_s)
            correction = beta * n
            active = True
            self.active_ticks += 1
        else:
            d_norm = float(np.linalg.norm(self.drift_m))
            if d_norm > 0.0 and c.drift_compensation_m_per_s > 0.0:
                u = -self.drift_m / d_norm * min(c.drift_compensation_m_per_s, d_norm / dt)
                cost = -w * float(f @ u) * dt  # energy the taking back would put out
                if cost <= 0.0 or predicted - cost >= 0.0:
                    compensation = u
        self.drift_m = self.drift_m + (correction + compensation) * dt
        self.max_drift_m = max(self.max_drift_m, float(np.linalg.norm(self.drift_m)))
        return SlaveAction(
            position_m=np.asarray(position_m, dtype=float) + self.drift_m,
            velocity_m_per_s=np.asarray(velocity_m_per_s, dtype=float) + correction + compensation,
            correction_m_per_s=correction,
            drift_m=self.drift_m.copy(),
            active=active,
        )

    def record(self, force_N: FloatArray, tool_velocity_m_per_s: FloatArray) -> float:
        """Book the tick's slave-port energy; settle with the master; returns the tank [J].

        Args:
            force_N: Observed environment force on the tool over the tick [N], (3,).
            tool_velocity_m_per_s: Tool velocity over the tick [m/s], (3,).
        """
        self._tick += 1
        while self._transit and self._transit[0][0] <= self._tick:
            self.master.book(self._transit.popleft()[1])
        p = self.env_weight * port_power_W(force_N, tool_velocity_m_per_s)
        self.tank_J += p * self.dt_s
        if self.tank_J < 0.0:
            drawn = self.master.withdraw(-self.tank_J)
            self.drawn_J += drawn
            # what neither tank covered stays a debt: the slave yields until it is repaid
            self.tank_J += drawn
            self.min_tank_J = min(self.min_tank_J, self.tank_J)
        elif self.tank_J > self.config.slave_initial_energy_J:
            surplus = self.tank_J - self.config.slave_initial_energy_J
            # Only what was borrowed goes back: the master's ledger never holds more than the
            # master port alone would give it, so a slave observer that sees energy come in
            # where there was none (a phantom estimate) cannot license the display to push.
            # What is not owed stays in the tank for the slave's next press.
            surplus = min(surplus, self.drawn_J - self.sent_J)
            if surplus <= 0.0:
                return self.tank_J
            self.sent_J += surplus
            if self.delay_ticks == 0:
                self.master.book(surplus)
            else:
                self._transit.append((self._tick + self.delay_ticks, surplus))
            self.tank_J -= surplus
        return self.tank_J


class EstimateForceObserver:
    """The slave side's sensorless view of the force at its port (`slave_observer =
    "estimate"`): the latest applied estimate, extrapolated over the tool's motion since the
    frame it answers with a contact stiffness fitted online to the estimates.

    ``F_s(x) = F̂ - K̂ (x - x_obs)``, with ``K̂ >= 0`` the slope of successive estimates against
    their frames' tool positions (least squares per pair, exponentially averaged, bounded);
    the prediction is dropped where it would reverse the estimate's direction (the tool left
    the contact). Without the extrapolation a press deepening over one estimate delay would
    do work the slave side sees only a delay later.

    Args:
        max_stiffness_N_per_m: Bound of K̂ [N/m].
        min_step_m: Tool motion between two estimates' frames below which K̂ is not updated.
        smoothing: Weight of a new pair's slope in the average, in (0, 1].
    """

    def __init__(
        self, max_stiffness_N_per_m: float, min_step_m: float = 2e-4, smoothing: float = 0.3
    ) -> None:
        self.max_stiffness = float(max_stiffness_N_per_m)
        self.min_step_m = float(min_step_m)
        self.smoothing = float(smoothing)
        self.reset()

    def reset(self) -> None:
        """No estimate yet: zero force."""
        self.force_obs_N = np.zeros(3)
        self.x_obs_m: FloatArray | None = None
        self.stiffness_N_per_m = 0.0

    def update(self, force_N: FloatArray, tool_position_m: FloatArray) -> None:
        """An estimate was applied: its force [N] (slave frame, (3,)) and the tool position of
        the frame it answers [m], (3,)."""
        f = np.asarray(force_N, dtype=float).reshape(3)
        x = np.asarray(tool_position_m, dtype=float).reshape(3)
        if self.x_obs_m is not None:
            dx = x - self.x_obs_m
            n2 = float(dx @ dx)
            if n2 > self.min_step_m**2:
                k = min(max(-float((f - self.force_obs_N) @ dx) / n2, 0.0), self.max_stiffness)
                self.stiffness_N_per_m += self.smoothing * (k - self.stiffness_N_per_m)
        self.force_obs_N = f
        self.x_obs_m = x

    def force(self, tool_position_m: FloatArray) -> FloatArray:
        """The predicted force on the tool at `tool_position_m` [N], (3,)."""
        if self.x_obs_m is None:
            return np.zeros(3)
        f = self.force_obs_N - self.stiffness_N_per_m * (
            np.asarray(tool_position_m, dtype=float) - self.x_obs_m
        )
        return f if float(f @ self.force_obs_N) > 0.0 else np.zeros(3)
