"""Pairing of interleaved streams by time."""

from __future__ import annotations

import numpy as np
from magsphere.online.types import AccelSample

from magsphere.pairing import History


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
    for i in range(300):
        h.add(_acc(i * 0.01, i))
    # newest t = 2.99 s: everything older than 1.99 s is gone, the rest is kept
    assert h.latest_not_newer(1.0) is None
    assert h.latest_not_newer(1.98) is None
    assert h.latest_not_newer(2.005).seq == 200
    assert h.latest_not_newer(2.99).seq == 299
    assert 100 <= len(h) <= 101  # the sample at exactly 1.0 s of age is a rounding matter
    h.add(_acc(0.0, 999))  # far too old: counted, not kept
    assert h.dropped_old == 1
    assert h.latest_not_newer(10.0, max_gap_s=0.5) is None
    assert len(h) <= 101
