"""The force feedback path: wrench estimate -> force displayed on the master.

Stages, once per haptic tick:

1. validation (at `submit`): a malformed, non-finite, stale (older than `max_age_s`), out of
   order or future estimate is counted and dropped; it never reaches the master;
2. hold: zero-order hold of the last valid force between estimates (optionally a linear ramp
   to each new estimate over `hold_ramp_s`);
3. frame: F = R_master_sensor · F_sensor (the force part; the 3-DoF master shows no torque);
4. scale: · k_f;
5. low-pass filter: none, first order, or 2nd-order Butterworth (bilinear, prewarped);
6. saturation: |F| <= saturation_N (by norm, direction kept);
7. fade: a gain in [0, 1]. When no valid estimate came for `fade_after_s`, it falls to zero
   along a raised cosine within `fade_time_s` (slope at most π / (2 fade_time_s)); it rises
   the same way when estimates return (and at the start);
8. rate limit: |ΔF| <= rate_limit_N_per_s · dt (by norm, direction kept);
9. passivity controller (`teleop.passivity`) on the one-port behind the device: the network
   made of this path, the channel, the slave and the tissue, seen through power
   ``-F_fb · v_m`` (F_fb the force from stage 8). Its damping ``-alpha v_m`` is added last.
   When the fade has brought the display to zero, the ledger forfeits any positive reserve:
   the energy the hand put into the displayed force vanished with it, so it cannot license
   the fade-in to push the hand back out of a press it sank into while feeling nothing.

Saturation comes before the rate limit so the limiter cannot wind up on a huge estimate (it
would hold the display saturated long after the force vanished); both bounds then hold on the
output of stage 8, because a rate-limited step towards a point inside the saturation ball stays
inside it. The config requires rate_limit_N_per_s >= saturation_N · π / (2 fade_time_s), so
the limiter follows the fade exactly and the fade ends within `fade_time_s`.

Why the one-port: a two-port ledger fed with the *estimated* tissue force pairs a delayed
estimate with the current tool velocity, and the delay's energy cancels out of it; the
one-port sees the delayed force against the master's own motion, which is where a delayed
stiff contact generates energy. The DESIGN.md two-port (with the true tissue force) is the
stability metric, computed by `teleop.passivity.PassivityObserver`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from estimator.observation import FloatArray
from robots.config import field
from teleop.master_device import clip_norm
from teleop.passivity import PassivityAction, PassivityConfig, PassivityController

#: Float slack on `max_age_s` [s], the delay line's: an estimate exactly max_age_s old is not
#: stale (the report's `faults.feedback_stale_s` judges the held estimate's age the same way).
MAX_AGE_SLACK_S = 1e-9


@dataclass(frozen=True)
class FeedbackConfig:
    """Filtering, limits, validation and passivity of the displayed force."""

    filter: str = field("butterworth2", choices=("none", "first_order", "butterworth2"))
    cutoff_hz: float = field(30.0, gt=0.0)  # [Hz] low-pass cutoff (below the tick's Nyquist)
    hold_ramp_s: float = field(0.0, min=0.0)  # [s] 0: zero-order hold; >0: ramp to new estimates
    rate_limit_N_per_s: float = field(100.0, gt=0.0)  # [N/s] largest change of the force (norm)
    saturation_N: float = field(3.0, gt=0.0)  # [N] largest displayed force before passivity
    max_age_s: float = field(0.1, gt=0.0)  # [s] older estimates (by their stamp) are refused
    fade_after_s: float = field(0.1, gt=0.0)  # [s] silence that starts the fade to zero
    fade_time_s: float = field(0.05, gt=0.0)  # [s] length of the fade
    passivity: PassivityConfig = field(default_factory=PassivityConfig)

    def validate(self) -> None:
        """Refuse a rate limit too low for the fade to finish within fade_time_s."""
        needed = self.saturation_N * math.pi / (2.0 * self.fade_time_s)
        if self.rate_limit_N_per_s < needed:
            raise ValueError(
                f"rate_limit_N_per_s must be >= saturation_N * pi / (2 fade_time_s) = "
                f"{needed:.4g} N/s so the fade to zero ends within fade_time_s"
            )


class _NoFilter:
    def __call__(self, x: FloatArray) -> FloatArray:
        return x

    def reset(self) -> None:
        pass


class _FirstOrder:
    def __init__(self, cutoff_hz: float, dt_s: float) -> None:
        self.a = 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt_s)
        self.y: FloatArray = np.zeros(3)

    def __call__(self, x: FloatArray) -> FloatArray:
        self.y = self.y + self.a * (x - self.y)
        return self.y

    def reset(self) -> None:
        self.y = np.zeros(3)


class _Butterworth2:
    """2nd-order Butterworth low-pass by the bilinear transform, direct form II transposed."""

    def __init__(self, cutoff_hz: float, dt_s: float) -> None:
        k = math.tan(math.pi * cutoff_hz * dt_s)
        norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
        self.b0 = k * k * norm
        self.b1 = 2.0 * self.b0
        self.b2 = self.b0
        self.a1 = 2.0 * (k * k - 1.0) * norm
        self.a2 = (1.0 - math.sqrt(2.0) * k + k * k) * norm
        self.z1: FloatArray = np.zeros(3)
        self.z2: FloatArray = np.zeros(3)

    def __call__(self, x: FloatArray) -> FloatArray:
        y = self.b0 * x + self.z1
        self.z1 = self.b1 * x - self.a1 * y + self.z2
        self.z2 = self.b2 * x - self.a2 * y
        return y

    def reset(self) -> None:
        self.z1 = np.zeros(3)
        self.z2 = np.zeros(3)


@dataclass(frozen=True)
class FeedbackOutput:
    """The displayed force and every stage's value this tick (master frame unless noted)."""

    force_N: FloatArray  # [N] what to display on the master, (3,)
    held_sensor_N: FloatArray  # [N] held estimate, force part, sensor frame, (3,)
    scaled_N: FloatArray  # [N] after frame change and k_f, (3,)
    filtered_N: FloatArray  # [N] after the low-pass, (3,)
    saturated_N: FloatArray  # [N] after saturation, (3,)
    fade_gain: float  # [1] 1: estimates flowing, 0: faded out
    rate_limited_N: FloatArray  # [N] after fade and rate limit: the force before passivity, (3,)
    silent: bool  # no valid estimate for fade_after_s (or none yet)
    estimate_age_s: float  # [s] now minus the held estimate's stamp (nan: none yet)
    passivity: PassivityAction  # the controller's damping and ledger


@dataclass(frozen=True)
class FeedbackStats:
    """Counters since the last reset."""

    accepted: int  # estimates that passed validation
    rejected_nonfinite: int  # NaN or Inf in the wrench
    rejected_stale: int  # older than max_age_s, or older than the one already held
    rejected_malformed: int  # wrong shape, bad or future stamp
    outages: int  # times the feed fell silent (fade started) after having delivered
    bad_rotations: int  # ticks with a non-finite R_master_sensor (last good one used)
    passivity_active_ticks: int  # ticks with passivity damping on
    ticks: int

    @property
    def rejected(self) -> int:
        """All refused estimates."""
        return self.rejected_nonfinite + self.rejected_stale + self.rejected_malformed

    def to_dict(self) -> dict[str, int]:
        """Plain dict of the counters, with the total `rejected`."""
        return {**dataclasses.asdict(self), "rejected": self.rejected}


class ForceFeedback:
    """Turns wrench estimates into the force displayed on the master.

    Args:
        config: Stages' settings.
        force_scale: k_f [N/N] (from `MotionScalingConfig.force_scale`).
        position_scale: k_p [m/m] (for the passivity ledger's units).
        dt_s: Haptic tick [s].
    """

    def __init__(
        self,
        config: FeedbackConfig | None,
        force_scale: float,
        position_scale: float,
        dt_s: float = 0.001,
    ) -> None:
        self.config = c = config or FeedbackConfig()
        c.validate()
        if c.filter != "none" and c.cutoff_hz >= 0.5 / dt_s:
            raise ValueError(
                f"cutoff_hz {c.cutoff_hz} must be below the Nyquist frequency "
                f"{0.5 / dt_s} Hz of the {dt_s} s tick"
            )
        self.k_f = force_scale
        self.dt_s = dt_s
        self._filter: _NoFilter | _FirstOrder | _Butterworth2
        if c.filter == "first_order":
            self._filter = _FirstOrder(c.cutoff_hz, dt_s)
        elif c.filter == "butterworth2":
            self._filter = _Butterworth2(c.cutoff_hz, dt_s)
        else:
            self._filter = _NoFilter()
        self._pc = PassivityController(c.passivity, force_scale, position_scale, dt_s)
        self.reset()

    def reset(self) -> None:
        """Forget estimates, filter state and counters; the output starts at zero."""
        self._filter.reset()
        self._pc.reset()
        self._from = np.zeros(3)  # held force before the last estimate (for the ramp)
        self._held = np.zeros(3)  # last valid force, sensor frame
        self._held_stamp_s = -math.inf
        self._accepted_at_s = -math.inf
        self._rate_limited = np.zeros(3)
        self._out = np.zeros(3)  # displayed force of the last tick, damping included
        self._fade_phase = 0.0  # in [0, 1]; gain = smoothstep of it
        self._silent = True
        self._R = np.eye(3)
        self._n = dict.fromkeys(
            (
                "accepted",
                "rejected_nonfinite",
                "rejected_stale",
                "rejected_malformed",
                "outages",
                "bad_rotations",
                "ticks",
            ),
            0,
        )

    @property
    def stats(self) -> FeedbackStats:
        """Counters since the last reset."""
        return FeedbackStats(passivity_active_ticks=self._pc.active_ticks, **self._n)

    @property
    def passivity(self) -> PassivityController:
        """The passivity controller (its ledger and activity)."""
        return self._pc

    def _held_now(self, t_s: float) -> FloatArray:
        ramp = self.config.hold_ramp_s
        if ramp <= 0.0:
            return self._held
        u = min(max((t_s - self._accepted_at_s) / ramp, 0.0), 1.0)
        return self._from + u * (self._held - self._from)

    def submit(self, wrench_sensor: FloatArray, stamp_s: float, t_s: float) -> bool:
        """Offer one estimate; returns whether it was accepted.

        Args:
            wrench_sensor: [Fx Fy Fz (N), Tx Ty Tz (N m)], sensor frame, (6,).
            stamp_s: Simulated time of the observation it answers [s].
            t_s: Simulated time now [s].
        """
        try:
            w = np.asarray(wrench_sensor, dtype=float)
            stamp_s = float(stamp_s)
        except (TypeError, ValueError):
            w = np.zeros(0)
            stamp_s = math.nan
        if w.shape != (6,) or not math.isfinite(stamp_s) or stamp_s > t_s + 1e-9:
            self._n["rejected_malformed"] += 1
            return False
        if not np.all(np.isfinite(w)):
            self._n["rejected_nonfinite"] += 1
            return False
        too_old = t_s - stamp_s > self.config.max_age_s + MAX_AGE_SLACK_S
        if too_old or stamp_s < self._held_stamp_s:
            self._n["rejected_stale"] += 1
            return False
        self._from = self._held_now(t_s).copy()
        self._held = w[:3].copy()
        self._held_stamp_s = stamp_s
        self._accepted_at_s = t_s
        self._n["accepted"] += 1
        return True

    def step(
        self,
        t_s: float,
        R_master_sensor: FloatArray,
        v_master_m_per_s: FloatArray,
        f_hand_N: FloatArray | None = None,
    ) -> FeedbackOutput:
        """One haptic tick.

        Args:
            t_s: Simulated time now [s].
            R_master_sensor: Rotation from the sensor frame to the master frame this tick,
                (3, 3) (R_master_slave · R_slave_sensor).
            v_master_m_per_s: Master velocity now [m/s], (3,) (`MasterDevice.velocity_m_per_s`),
                for the passivity controller's prediction of this tick's energy.
            f_hand_N: Hand force on the master this tick [N], (3,): the master port of the
                two-port observers (`passivity.observer` "two_port", "two_port_true").
        """
        c = self.config
        self._n["ticks"] += 1
        R = np.asarray(R_master_sensor, dtype=float)
        if R.shape == (3, 3) and np.all(np.isfinite(R)):
            self._R = R
        else:
            self._n["bad_rotations"] += 1

        silent = t_s - self._accepted_at_s > c.fade_after_s
        if silent and not self._silent and self._n["accepted"] > 0:
            self._n["outages"] += 1
        self._silent = silent
        step = self.dt_s / c.fade_time_s
        self._fade_phase = (
            max(self._fade_phase - step, 0.0) if silent else min(self._fade_phase + step, 1.0)
        )
        gain = 0.5 * (1.0 - math.cos(math.pi * self._fade_phase))
        if gain == 0.0 and not self.two_port:
            # Faded out: the display holds no force, so the energy its ledger kept from
            # earlier presses is gone; it must not license the fade-in to push the hand.
            self._pc.forfeit_reserve()

        held = self._held_now(t_s)
        scaled = self.k_f * (self._R @ held)
        filtered = self._filter(scaled)
        saturated = clip_norm(filtered, c.saturation_N)
        faded = gain * saturated
        max_delta = c.rate_limit_N_per_s * self.dt_s
        self._rate_limited = self._rate_limited + clip_norm(faded - self._rate_limited, max_delta)
        f_fb = self._rate_limited.copy()
        if self.two_port and f_hand_N is not None:
            action = self._pc.step(np.asarray(f_hand_N, dtype=float), v_master_m_per_s)
        else:
            # Power into the network behind the device is -F_fb · v_m (F_fb acts on the master).
            action = self._pc.step(-f_fb, v_master_m_per_s)
        # The damping fades with the feedback (silence must bring the display to zero) and the
        # total obeys the rate limit, so switching the damping off cannot jump the display.
        target = f_fb + gain * action.force_N
        self._out = self._out + clip_norm(target - self._out, max_delta)
        return FeedbackOutput(
            force_N=self._out.copy(),
            held_sensor_N=held.copy(),
            scaled_N=scaled,
            filtered_N=filtered.copy(),
            saturated_N=saturated,
            fade_gain=gain,
            rate_limited_N=f_fb,
            silent=silent,
            estimate_age_s=t_s - self._held_stamp_s if self._n["accepted"] else math.nan,
            passivity=action,
        )

    @property
    def two_port(self) -> bool:
        """The passivity ledger watches the teleoperator two-port, not the display one-port."""
        return self.config.passivity.observer != "display"

    def book_slave_port(
        self,
        wrench_estimate: FloatArray,
        R_slave_sensor: FloatArray,
        tool_displacement_m: FloatArray,
    ) -> None:
        """Observer "two_port": book (k_f/k_p) F_hat . dx_s for an estimate that just arrived.

        Args:
            wrench_estimate: The estimate [N, N m], sensor frame, (6,) (forces used).
            R_slave_sensor: Sensor orientation in the slave frame at its observation, (3, 3).
            tool_displacement_m: Tool-tip motion over the frame the estimate answers [m], (3,).
        """
        if self.config.passivity.observer != "two_port":
            return
        w = np.asarray(wrench_estimate, dtype=float)
        if w.shape != (6,) or not np.all(np.isfinite(w)):
            return
        f = np.asarray(R_slave_sensor, dtype=float) @ w[:3]
        self._pc.book(self._pc.env_weight * float(f @ np.asarray(tool_displacement_m, float)))

    def record_applied(
        self,
        applied_force_N: FloatArray,
        port_velocity_m_per_s: FloatArray,
        f_hand_N: FloatArray | None = None,
        f_env_N: FloatArray | None = None,
        v_tool_m_per_s: FloatArray | None = None,
    ) -> None:
        """Tell the passivity ledger what really acted over the tick that `step` prepared.

        Call after the device step with `MasterDevice.applied_force_N` (damping and the device's
        force limit included) and `MasterDevice.port_velocity_m_per_s`; without it the ledger
        books `step`'s prediction (force about to be displayed times the velocity at the
        tick's start), which misses what the device's mass and force limit do within the tick.
        """
        if self.two_port and f_hand_N is not None:
            true_env = self.config.passivity.observer == "two_port_true"
            self._pc.record(
                np.asarray(f_hand_N, dtype=float),
                port_velocity_m_per_s,
                f_env_N if true_env else None,
                v_tool_m_per_s if true_env else None,
            )
            return
        self._pc.record(-np.asarray(applied_force_N, dtype=float), port_velocity_m_per_s)
