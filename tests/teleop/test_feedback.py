"""Tests of the force feedback path: validation, hold, frame, filter, limits, fade."""

import math

import numpy as np
import pytest

from robots.config import from_dict
from teleop.feedback import FeedbackConfig, ForceFeedback
from teleop.passivity import PassivityConfig

DT = 0.001
NO_PC = PassivityConfig(enabled=False)
RZ90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def wrench(fx=0.0, fy=0.0, fz=0.0):
    return np.array([fx, fy, fz, 0.1, 0.2, 0.3])


def run(fb, seconds, estimates, R=None):
    """Tick `fb`; `estimates(n, t)` returns a list of (wrench, stamp) to submit at tick n."""
    R = np.eye(3) if R is None else R
    v = np.zeros(3)
    out = []
    for n in range(int(round(seconds / DT))):
        t = n * DT
        for w, stamp in estimates(n, t):
            fb.submit(w, stamp, t)
        out.append(fb.step(t, R, v))
    return out


def every_20(w):
    return lambda n, t: [(w, t)] if n % 20 == 0 else []


def forces(outs):
    return np.array([o.force_N for o in outs])


def test_steady_state_is_rotated_and_scaled_estimate():
    """A constant estimate settles at k_f R_master_sensor F_sensor (torque dropped)."""
    fb = ForceFeedback(FeedbackConfig(passivity=NO_PC), force_scale=0.5, position_scale=1.0)
    outs = run(fb, 0.5, every_20(wrench(2.0, 0.0, 1.0)), R=RZ90)
    np.testing.assert_allclose(outs[-1].force_N, [0.0, 1.0, 0.5], atol=1e-6)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_estimates_never_reach_master(bad):
    """NaN/Inf estimates are counted and dropped: the display is as if they never came."""
    good = wrench(fz=2.0)
    poisoned = good.copy()
    poisoned[2] = bad

    def with_bad(n, t):
        return [(good, t)] if n % 40 == 0 else [(poisoned, t)] if n % 20 == 0 else []

    def clean(n, t):
        return [(good, t)] if n % 40 == 0 else []

    a, b = ForceFeedback(None, 1.0, 1.0), ForceFeedback(None, 1.0, 1.0)
    fa, fb_ = forces(run(a, 0.5, with_bad)), forces(run(b, 0.5, clean))
    assert np.all(np.isfinite(fa))
    np.testing.assert_array_equal(fa, fb_)
    assert a.stats.rejected_nonfinite == 12 and a.stats.accepted == 13


def test_stale_out_of_order_and_malformed_estimates_never_reach_master():
    """Too old, out of order, future-stamped or wrongly shaped estimates are counted, dropped."""
    cfg = FeedbackConfig(max_age_s=0.05, passivity=NO_PC)

    def feed(n, t):
        items = [(wrench(fz=1.0), t)] if n % 20 == 0 else []
        if n == 105:
            items.append((wrench(fz=9.0), t - 0.06))  # stale
        if n == 125:
            items.append((wrench(fz=9.0), t - 0.01))  # older than the one held (t=120 ms)
        if n == 145:
            items.append((wrench(fz=9.0), t + 0.5))  # from the future
            items.append((np.ones(3), t))  # malformed
            items.append(([1.0, [2.0]], t))  # not even an array
        return items

    fb = ForceFeedback(cfg, 1.0, 1.0)
    f = forces(run(fb, 0.3, feed))
    ref = forces(run(ForceFeedback(cfg, 1.0, 1.0), 0.3, every_20(wrench(fz=1.0))))
    np.testing.assert_array_equal(f, ref)
    s = fb.stats
    assert (s.rejected_stale, s.rejected_malformed, s.rejected) == (2, 3, 5)
    assert s.to_dict()["rejected"] == 5


def test_an_estimate_exactly_max_age_old_is_not_stale():
    """An estimate applied exactly max_age_s after its stamp, as sums of ticks give it (a few
    1e-17 s over), is displayed; one a tick older is refused."""
    cfg = FeedbackConfig(max_age_s=0.25, passivity=NO_PC)
    dt, stale = 0.001, 0
    for n in range(250, 2000):  # t and stamp as the loop's tick arithmetic builds them
        t_s = n * dt
        fb = ForceFeedback(cfg, 1.0, 1.0)
        assert fb.submit(wrench(fz=1.0), (n - 250) * dt, t_s), n
        stale += not ForceFeedback(cfg, 1.0, 1.0).submit(wrench(fz=1.0), (n - 251) * dt, t_s)
    assert stale == 2000 - 250


def test_fades_to_zero_on_silence_within_fade_time_at_bounded_rate():
    """After fade_after_s of silence the force reaches 0 within fade_time_s, rate bounded."""
    cfg = FeedbackConfig(
        fade_after_s=0.1,
        fade_time_s=0.05,
        saturation_N=3.0,
        rate_limit_N_per_s=200.0,
        passivity=NO_PC,
    )
    fb = ForceFeedback(cfg, 1.0, 1.0)
    last_estimate_s = 0.5
    outs = run(
        fb,
        1.0,
        lambda n, t: [(wrench(fz=2.5), t)] if n % 20 == 0 and t <= last_estimate_s + 1e-9 else [],
    )
    f = forces(outs)
    t = np.arange(len(f)) * DT
    norm = np.linalg.norm(f, axis=1)
    before_fade = (t > 0.3) & (t <= last_estimate_s + cfg.fade_after_s)
    assert np.all(norm[before_fade] == pytest.approx(2.5, abs=1e-3))  # held until the fade
    done = t >= last_estimate_s + cfg.fade_after_s + cfg.fade_time_s
    assert np.all(norm[done] == 0.0)
    rate = np.linalg.norm(np.diff(f, axis=0), axis=1) / DT
    fading = t[1:] > last_estimate_s + cfg.fade_after_s
    assert np.max(rate) <= cfg.rate_limit_N_per_s * (1 + 1e-9)
    assert np.max(rate[fading]) <= 2.5 * math.pi / (2 * cfg.fade_time_s) * (1 + 1e-9)
    assert np.max(rate[fading]) > 2.5 / cfg.fade_time_s  # it did fade, along the raised cosine
    assert outs[-1].silent and outs[-1].fade_gain == 0.0
    assert fb.stats.outages == 1


def test_saturation_and_rate_limit_hold():
    """A huge, jumping estimate never exceeds saturation_N nor the rate limit on the display."""
    cfg = FeedbackConfig(filter="none", rate_limit_N_per_s=80.0, saturation_N=2.0, passivity=NO_PC)
    fb = ForceFeedback(cfg, 1.0, 1.0)
    rng = np.random.default_rng(3)
    outs = run(
        fb,
        1.0,
        lambda n, t: [(np.r_[rng.normal(scale=50.0, size=3), 0, 0, 0], t)] if n % 20 == 0 else [],
    )
    f = forces(outs)
    assert np.max(np.linalg.norm(f, axis=1)) <= 2.0 + 1e-12
    assert np.max(np.linalg.norm(f, axis=1)) > 1.9
    assert np.max(np.linalg.norm(np.diff(f, axis=0), axis=1)) / DT <= 80.0 * (1 + 1e-9)


def test_large_estimate_does_not_wind_up_the_rate_limiter():
    """After a huge estimate drops to zero the display leaves saturation at once (no windup)."""
    cfg = FeedbackConfig(filter="none", passivity=NO_PC)
    fb = ForceFeedback(cfg, 1.0, 1.0)
    outs = run(fb, 0.6, lambda n, t: [(wrench(fz=500.0 if t < 0.4 else 0.0), t)])
    f = forces(outs)[:, 2]
    assert f[399] == pytest.approx(cfg.saturation_N)
    assert f[460] < 0.5 * cfg.saturation_N  # down at the rate limit, not 500 N worth of it


def test_butterworth_is_minus_3_db_at_cutoff():
    """The 2nd-order Butterworth passes DC and attenuates a sine at the cutoff by 1/sqrt(2)."""
    cfg = FeedbackConfig(
        cutoff_hz=20.0, rate_limit_N_per_s=1e6, saturation_N=100.0, passivity=NO_PC
    )
    fb = ForceFeedback(cfg, 1.0, 1.0)
    outs = run(fb, 1.0, lambda n, t: [(wrench(fz=math.sin(2 * math.pi * 20.0 * t)), t)])
    z = forces(outs)[500:, 2]
    assert np.max(np.abs(z)) == pytest.approx(1 / math.sqrt(2), rel=0.02)


def test_hold_ramp_moves_linearly_to_new_estimate():
    """With hold_ramp_s the held force moves linearly to each new estimate over that time."""
    cfg = FeedbackConfig(hold_ramp_s=0.02, passivity=NO_PC)
    fb = ForceFeedback(cfg, 1.0, 1.0)
    outs = run(
        fb, 0.1, lambda n, t: [(wrench(fz=1.0 if n < 60 else 2.0), t)] if n % 20 == 0 else []
    )
    held = np.array([o.held_sensor_N[2] for o in outs])
    np.testing.assert_allclose(held[60:81], np.linspace(1.0, 2.0, 21), atol=1e-12)


def test_config_loads_nested_passivity_table():
    """The feedback table reads its passivity sub-table and refuses a bad filter name."""
    cfg = from_dict(
        FeedbackConfig, {"filter": "first_order", "passivity": {"max_damping_N_s_per_m": 10.0}}
    )
    assert cfg.passivity.max_damping_N_s_per_m == 10.0
    with pytest.raises(ValueError, match="filter"):
        from_dict(FeedbackConfig, {"filter": "kalman"}, "s.toml", "feedback")
    with pytest.raises(ValueError, match="rate_limit_N_per_s"):
        from_dict(FeedbackConfig, {"rate_limit_N_per_s": 10.0}, "s.toml", "feedback")
    with pytest.raises(ValueError, match="Nyquist"):
        ForceFeedback(FeedbackConfig(cutoff_hz=600.0), 1.0, 1.0, dt_s=0.001)
