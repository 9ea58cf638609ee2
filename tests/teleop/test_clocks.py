"""Tests of the loop clocks and the delay line, on fake time (nothing sleeps for real)."""

import pytest

from teleop.clocks import (
    ClockConfig,
    DelayLine,
    LockstepClock,
    RealtimeClock,
    make_clock,
)

DT = 0.001


class FakeTime:
    """A wall clock that moves only when work is done or sleep is called (which oversleeps)."""

    def __init__(self, oversleep_s=0.0):
        self.t = 1000.0
        self.oversleep_s = oversleep_s
        self.sleeps = 0

    def time(self):
        return self.t

    def sleep(self, s):
        assert s >= 0.0
        self.sleeps += 1
        self.t += s + self.oversleep_s

    def work(self, s):
        self.t += s


def realtime(fake, **kw):
    return RealtimeClock(DT, time_fn=fake.time, sleep_fn=fake.sleep, **kw)


def test_realtime_does_not_drift_when_sleep_oversleeps():
    """Each sleep oversleeps 0.2 ms, yet 1000 ticks end 1 s (plus one oversleep) after start."""
    fake = FakeTime(oversleep_s=0.0002)
    clock = realtime(fake)
    clock.start()
    start = fake.t
    for _ in range(1000):
        fake.work(0.0003)
        clock.tick()
    assert fake.t - start == pytest.approx(1.0 + 0.0002, abs=1e-9)
    stats = clock.stats()
    assert stats.deadline_misses == 0
    assert stats.realtime_factor == pytest.approx(1.0, rel=1e-3)
    assert stats.slack.p50_ms == pytest.approx(0.5, abs=1e-6)  # 1 ms - 0.3 work - 0.2 late start


def test_realtime_counts_deadline_misses_and_catches_up():
    """Overrunning ticks are counted as misses and the schedule stays on absolute deadlines."""
    fake = FakeTime()
    clock = realtime(fake)
    clock.start()
    start = fake.t
    for k in range(1000):
        fake.work(0.0015 if k % 10 == 0 else 0.0003)
        clock.tick()
    stats = clock.stats()
    assert stats.deadline_misses == 100
    assert stats.resyncs == 0
    assert fake.t - start == pytest.approx(1.0, abs=1e-9)
    assert stats.slack.p50_ms == pytest.approx(0.7, abs=1e-6)
    assert stats.slack.count == 1000


def test_realtime_resyncs_after_a_long_stall():
    """A stall longer than max_lag_s restarts the schedule instead of racing to catch up."""
    fake = FakeTime()
    clock = realtime(fake, max_lag_s=0.05)
    clock.start()
    for k in range(100):
        fake.work(0.2 if k == 10 else 0.0003)
        clock.tick()
    stats = clock.stats()
    assert stats.resyncs == 1
    assert stats.deadline_misses == 1  # the stall only; the schedule restarted after it
    assert clock.deadline() == pytest.approx(fake.t + DT, abs=1e-9)  # back on schedule


def test_sections_are_timed():
    """clock.section records the time spent inside it per tick, reported in ms."""
    fake = FakeTime()
    clock = realtime(fake)
    clock.start()
    for _ in range(50):
        with clock.section("physics"):
            fake.work(0.0002)
        with clock.section("feedback"):
            fake.work(0.00005)
        clock.tick()
    stats = clock.stats()
    assert stats.sections["physics"].p50_ms == pytest.approx(0.2)
    assert stats.sections["feedback"].count == 50
    assert stats.tick.p99_ms == pytest.approx(0.25)
    assert stats.to_dict()["sections"]["physics"]["p50_ms"] == pytest.approx(0.2)


def test_section_entered_twice_in_a_tick_is_summed():
    """Two entries of one section in a tick give one sample, their sum; absent ticks give none."""
    fake = FakeTime()
    clock = realtime(fake)
    clock.start()
    for k in range(10):
        with clock.section("estimator"):
            fake.work(0.0001)
        if k % 5 == 0:
            with clock.section("estimator"):
                fake.work(0.0003)
            with clock.section("render"):
                fake.work(0.002)
        clock.tick()
    stats = clock.stats()
    assert stats.sections["estimator"].count == 10
    assert stats.sections["estimator"].max_ms == pytest.approx(0.4)
    assert stats.sections["render"].count == 2


def test_lockstep_never_sleeps_and_counts_simulated_time():
    """Lockstep advances simulated time by dt per tick, whatever the work took, and never waits."""
    fake = FakeTime()
    clock = LockstepClock(DT, time_fn=fake.time)
    clock.start()
    for _ in range(500):
        fake.work(0.004)  # four times slower than real time
        clock.tick()
    assert clock.sim_time_s == pytest.approx(0.5)
    stats = clock.stats()
    assert stats.realtime_factor == pytest.approx(0.25)
    assert stats.deadline_misses == 0 and fake.sleeps == 0


def test_make_clock_uses_the_configured_kind():
    """make_clock builds the clock the config names, with its pacing options."""
    fake = FakeTime()
    assert isinstance(make_clock(ClockConfig(), DT, time_fn=fake.time), LockstepClock)
    rt = make_clock(
        ClockConfig(kind="realtime", max_lag_s=0.2), DT, time_fn=fake.time, sleep_fn=fake.sleep
    )
    assert isinstance(rt, RealtimeClock) and rt.max_lag_s == 0.2


def test_delay_line_releases_items_latency_later_in_order():
    """Each item comes out exactly latency_s of simulated time after it went in, oldest first."""
    line = DelayLine(latency_s=0.030)
    released = {}
    for n in range(200):
        t = n * DT
        if n % 20 == 0:
            line.push(n, t)
        for item in line.pop_due(t):
            released[item] = n
    assert released == {k: k + 30 for k in range(0, 180, 20)}
    assert len(line) == 1


def test_zero_latency_delay_line_releases_at_once():
    """With no latency an item is due in the tick it was pushed."""
    line = DelayLine()
    line.push("a", 0.007)
    assert line.pop_due(0.007) == ["a"]
    with pytest.raises(ValueError):
        DelayLine(-0.001)


def test_slack_percentile_and_the_longest_lag_on_fake_time():
    """98 ticks of 0.4 ms work and two of 2.5 ms: the 1st percentile of the slack is the late
    ticks' (negative), the longest lag is how far the worst tick ended past its deadline, and
    the samples are kept past the preallocated room (start(expected_ticks) smaller)."""
    fake = FakeTime()
    clock = realtime(fake)
    clock.start(expected_ticks=10)  # grows past 10 (and past its 1024 minimum) without loss
    for k in range(2000):
        fake.work(0.0025 if k in (500, 1500) else 0.0004)
        clock.tick()
    stats = clock.stats()
    assert stats.ticks == 2000 and stats.tick.count == 2000 and stats.slack.count == 2000
    # each long tick ends 1.5 ms past its deadline, and the two after it (0.9, 0.3 ms late)
    # catch up without sleeping
    assert stats.deadline_misses == 6
    assert stats.max_lag_ms == pytest.approx(1.5, abs=1e-6)
    assert stats.slack.p50_ms == pytest.approx(0.6, abs=1e-6)
    assert stats.slack_p1_ms == pytest.approx(0.6, abs=1e-6)  # 2 of 2000 is below 1 %
    lockstep = LockstepClock(DT, time_fn=fake.time)
    lockstep.start()
    lockstep.tick()
    assert lockstep.stats().max_lag_ms == 0.0 and lockstep.stats().slack.count == 0
