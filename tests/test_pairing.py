"""Pairing of interleaved streams by time."""

from __future__ import annotations

import math

import numpy as np
import pytest
from magsphere.online.types import AccelSample, GyroSample, MagSample

from magsphere.pairing import AlignmentConfig, History, StreamAligner


def _acc(t: float, seq: int) -> AccelSample:
    return AccelSample(t, seq, (0.0, 0.0, -9.81))


def test_latest_not_newer_with_out_of_order_arrivals():
    rng = np.random.default_rng(0)
    times = np.arange(100) * 0.01
    order = rng.permutation(100)
    h: History[AccelSample] = History(max_age_s=5.0)
    for i in order:
        h.add(_acc(float(times[i]), int(i)))
    for t_mag in (0.0, 0.005, 0.333, 0.99, 5.0):
        got = h.latest_not_newer(t_mag)
        want = int(np.searchsorted(times, t_mag, side="right")) - 1
        assert got is not None and got.seq == want


def test_never_pairs_with_a_newer_sample():
    h: History[AccelSample] = History()
    h.add(_acc(1.0, 1))
    assert h.latest_not_newer(0.999) is None
    assert h.latest_not_newer(1.0).seq == 1


def test_old_samples_are_dropped_and_gap_limit():
    h: History[AccelSample] = History(max_age_s=1.0)
    times = [i * 0.01 for i in range(300)]
    for i, t in enumerate(times):
        h.add(_acc(t, i))
    # exactly the samples within max_age_s of the newest (2.99 s) are kept: each is
    # found at its own time, and nothing older is
    kept = [i for i, t in enumerate(times) if t >= times[-1] - 1.0]
    assert kept[0] in (199, 200) and kept[-1] == 299
    assert len(h) == len(kept)
    for i, t in enumerate(times):
        got = h.latest_not_newer(t)
        assert (got.seq if got is not None else None) == (i if i in kept else None), i
    h.add(_acc(0.0, 999))  # far too old: counted, not kept
    assert h.dropped_old == 1 and len(h) == len(kept)
    assert h.latest_not_newer(times[0]) is None
    # the gap limit: 10 s is 7 s after the newest sample
    assert h.latest_not_newer(10.0, max_gap_s=0.5) is None
    assert h.latest_not_newer(10.0, max_gap_s=7.5).seq == 299
    assert h.latest_not_newer(3.2, max_gap_s=0.25).seq == 299
    assert h.latest_not_newer(3.3, max_gap_s=0.25) is None


def test_max_len_keeps_the_newest():
    h: History[AccelSample] = History(max_age_s=100.0, max_len=10)
    for i in range(50):
        h.add(_acc(i * 0.01, i))
    assert len(h) == 10
    assert h.latest_not_newer(0.395) is None  # seq 39 and older are gone
    assert h.latest_not_newer(0.40).seq == 40


# --------------------------------------------------------------------------- aligner


def _mag(t: float, seq: int = 0) -> MagSample:
    return MagSample(t, seq, (10.0, 20.0, 30.0))


def test_a_raw_sample_waits_only_while_its_accel_sample_is_expected():
    cfg = AlignmentConfig(reorder_window_s=0.25)
    al = StreamAligner(cfg)
    # no stream yet: waits during the vehicle's first accel_stream_timeout_s only
    assert al.must_wait(1.00, arrived_s=100.0)
    assert al.must_wait(1.02, arrived_s=100.0 + cfg.accel_stream_timeout_s)
    assert not al.must_wait(1.04, arrived_s=100.01 + cfg.accel_stream_timeout_s)
    # without an accelerometer subscription it never waits
    assert not StreamAligner(AlignmentConfig(expect_accel=False)).must_wait(1.0, 100.0)
    # nor with the window off
    assert not StreamAligner(AlignmentConfig(reorder_window_s=0.0)).must_wait(1.0, 100.0)
    # one accelerometer sample: a raw sample newer than it waits, one at its time not
    al = StreamAligner(cfg)
    assert al.accel_arrived(1.00, arrived_s=100.0) == 0
    assert al.stream.period_s is None
    assert not al.must_wait(1.00, 100.0)
    assert al.must_wait(1.01, 100.0)
    # period known (20 ms): waits from last t + next_sample_fraction * period on
    al.accel_arrived(1.02, arrived_s=100.02)
    assert al.stream.period_s == pytest.approx(0.02)
    assert not al.must_wait(1.02 + 0.017, 100.03)
    assert al.must_wait(1.02 + 0.018, 100.03)
    # the stream stopped (no frame for accel_stream_timeout_s): no wait
    assert not al.must_wait(1.5, 100.02 + cfg.accel_stream_timeout_s + 0.001)
    # a threshold of the config is what decides: expecting the next sample later
    late = StreamAligner(AlignmentConfig(next_sample_fraction=1.0))
    late.accel_arrived(1.00, 100.0)
    late.accel_arrived(1.02, 100.02)
    assert not late.must_wait(1.02 + 0.018, 100.03)


def test_the_accel_period_is_a_running_mean_with_the_configured_weight():
    al = StreamAligner(AlignmentConfig(period_weight=0.25))
    for t in (0.0, 0.02, 0.04):
        al.accel_arrived(t, arrived_s=t)
    assert al.stream.period_s == pytest.approx(0.02)
    al.accel_arrived(0.12, arrived_s=0.12)  # an 80 ms gap moves the mean by a quarter
    assert al.stream.period_s == pytest.approx(0.75 * 0.02 + 0.25 * 0.08)
    al.accel_arrived(0.10, arrived_s=0.13)  # an older sample arriving late: no change
    assert al.stream.newest_t_s == 0.12
    assert al.stream.period_s == pytest.approx(0.035)
    assert al.stream.last_arrival_s == 0.13


def test_held_samples_leave_in_order_when_their_accel_sample_comes_or_time_runs_out():
    cfg = AlignmentConfig(reorder_window_s=0.25, first_accel_wait_s=0.05, max_held=3)
    al = StreamAligner(cfg)
    assert not al.hold(_mag(1.00, 0), now_s=10.0)  # no stream seen yet: the short wait
    assert al.next_deadline == pytest.approx(10.05)
    al.accel_arrived(0.99, arrived_s=10.0)
    assert not al.hold(_mag(1.02, 1), now_s=10.01)  # stream seen: the whole window
    assert not al.hold(_mag(1.04, 2), now_s=10.02)
    assert al.waiting == 3 and al.counters.mag_held == 3
    # an accelerometer sample at 1.02 lets the two not newer than it through
    assert al.accel_arrived(1.02, arrived_s=10.03) == 2
    assert [al.pop_held().seq for _ in range(2)] == [0, 1]
    assert al.next_deadline == pytest.approx(10.27)
    assert al.due_by(10.2699) == 0
    assert al.due_by(10.27) == 1 and al.counters.mag_hold_timeouts == 1
    assert al.pop_held().seq == 2 and al.next_deadline == math.inf
    # more than max_held: the oldest has to go (counted)
    for i in range(3):
        assert not al.hold(_mag(2.0 + i, i), now_s=11.0)
    assert al.hold(_mag(5.0, 3), now_s=11.0)
    assert al.counters.mag_hold_overflow == 1 and al.pop_held().seq == 0


def test_imu_samples_ahead_of_the_raw_stream_are_kept_until_it_gets_there():
    al = StreamAligner(AlignmentConfig(max_ahead=3))
    for i in range(3):
        assert al.keep_ahead("accel", _acc(i * 0.1, i)) is None
    assert al.keep_ahead("accel", _acc(0.3, 3)).seq == 0  # over max_ahead: handed over
    assert al.counters.imu_ahead_overflow == 1
    al.keep_ahead("gyro", GyroSample(0.15, 7, (0.0, 0.0, 0.1)))
    got: list[tuple[str, int]] = []
    use = (lambda s: got.append(("accel", s.seq)), lambda s: got.append(("gyro", s.seq)))
    al.imu_until(0.2, use)
    assert got == [("accel", 1), ("accel", 2), ("gyro", 7)]
    al.imu_until(0.2, use)
    assert len(got) == 3  # taken out
    al.imu_until(math.inf, use)  # everything left (shutdown)
    assert got[3:] == [("accel", 3)]


def test_impossible_alignment_thresholds_are_refused():
    for bad in (dict(reorder_window_s=-1.0), dict(period_weight=0.0),
                dict(next_sample_fraction=1.5), dict(max_held=0), dict(history_s=0.0)):
        with pytest.raises(ValueError, match="AlignmentConfig"):
            AlignmentConfig(**bad)
