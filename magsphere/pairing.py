"""Alignment of a vehicle's interleaved streams: each magnetometer sample with the
latest accelerometer (or gyro) sample not newer than it.

Streams arrive in any order (different transports, different latencies), so a
short history sorted by time is kept per stream (:class:`History`), never just
"the last one received"; samples older than ``max_age_s`` before the newest are
dropped. :class:`StreamAligner` (one per vehicle, owned by its pipeline) adds the
reorder window: a raw sample waits for the accelerometer sample of its time, and
IMU samples running ahead of the raw stream are kept until it gets there.
"""

from __future__ import annotations

import bisect
import collections
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

T = TypeVar("T")


class History(Generic[T]):
    """Time-sorted bounded history of samples that carry ``t_s`` (seconds)."""

    def __init__(self, max_age_s: float = 2.0, max_len: int = 1024,
                 key: Callable[[T], float] = lambda s: s.t_s) -> None:  # type: ignore[attr-defined]
        if not max_age_s > 0 or max_len < 1:
            raise ValueError("History needs max_age_s > 0 and max_len >= 1")
        self.max_age_s = max_age_s
        self.max_len = max_len
        self._key = key
        self._t: list[float] = []
        self._items: list[T] = []
        self.dropped_old = 0

    def __len__(self) -> int:
        return len(self._items)

    def add(self, item: T) -> None:
        """Insert in time order (out-of-order arrivals go to their place)."""
        t = self._key(item)
        if self._t and t < self._t[-1] - self.max_age_s:
            self.dropped_old += 1  # older than anything we would still pair with
            return
        i = bisect.bisect_right(self._t, t)
        self._t.insert(i, t)
        self._items.insert(i, item)
        self._trim()

    def _trim(self) -> None:
        newest = self._t[-1]
        cut = bisect.bisect_left(self._t, newest - self.max_age_s)
        cut = max(cut, len(self._t) - self.max_len)
        if cut > 0:
            del self._t[:cut]
            del self._items[:cut]

    def newest_t(self) -> float | None:
        """Time of the newest sample kept (None when empty)."""
        return self._t[-1] if self._t else None

    def clear(self) -> None:
        """Forget every sample (a clock reset of the stream: a new time base)."""
        self._t.clear()
        self._items.clear()

    def latest_not_newer(self, t_s: float, max_gap_s: float | None = None) -> T | None:
        """The newest sample with t <= t_s (None if none, or older than max_gap_s)."""
        i = bisect.bisect_right(self._t, t_s)
        if i == 0:
            return None
        if max_gap_s is not None and t_s - self._t[i - 1] > max_gap_s:
            return None
        return self._items[i - 1]


# --------------------------------------------------------------------------- alignment
#
# Zenoh delivers each subscription on its own thread, so a raw sample and the
# accelerometer sample of the same instant (published just before it) reach the
# service in either order, and in a burst one stream can run many samples ahead.
# A raw sample is therefore held (at most reorder_window_s) while the
# accelerometer sample not newer than it is still expected: the accelerometer
# stream is live and its next sample (last t + its period) would not be newer.
# "Live" compares arrival times (monotonic s, stamped by the transport callback),
# which a stall of the processing thread (a fit, a disk write) does not distort.
# The other way round, an accelerometer (or gyro) stream running seconds of sample
# time ahead would push the samples the raw ones need out of the pairing history:
# they are kept aside and handed over as the raw stream reaches their time.

#: The IMU streams a raw sample is aligned with.
IMU_KINDS = ("accel", "gyro")


@dataclass(frozen=True)
class AlignmentConfig:
    """Thresholds of a vehicle's stream alignment (see the comment above)."""

    #: Longest wait (s, monotonic) of a raw sample for the accelerometer sample of
    #: its time; 0 = never wait (``service.reorder_window_s``).
    reorder_window_s: float = 0.25
    #: An accelerometer stream is subscribed: during a vehicle's first
    #: accel_stream_timeout_s its first sample may still come.
    expect_accel: bool = True
    #: An accelerometer stream with no frame for this long (s, arrival times) is
    #: taken as stopped: raw samples are no longer held for it.
    accel_stream_timeout_s: float = 0.5
    #: Longest wait (s) of a raw sample for an accelerometer stream not seen yet (a
    #: vehicle's first accel_stream_timeout_s); shorter than reorder_window_s, so a
    #: vehicle without accelerometer pays little when it joins.
    first_accel_wait_s: float = 0.05
    #: Weight (0..1) of each new accelerometer interval (s of sample time) in the
    #: running mean period of the stream (an exponential moving average).
    period_weight: float = 0.1
    #: The next accelerometer sample is expected at the last one's t plus this
    #: fraction (0..1) of the period: a raw sample at or after that time waits.
    #: Below 1, so jitter of the sample times does not make it miss its sample.
    next_sample_fraction: float = 0.9
    #: Most raw samples held (the oldest are used beyond it: mag_hold_overflow).
    max_held: int = 1000
    #: Most accelerometer (and gyro) samples kept ahead of the raw stream (the
    #: oldest are handed over beyond it: imu_ahead_overflow).
    max_ahead: int = 2000
    #: Pairing history kept per IMU stream (s of sample time before its newest).
    history_s: float = 5.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.reorder_window_s and self.accel_stream_timeout_s > 0
                and self.first_accel_wait_s >= 0 and 0.0 < self.period_weight <= 1.0
                and 0.0 < self.next_sample_fraction <= 1.0 and self.max_held >= 1
                and self.max_ahead >= 1 and self.history_s > 0):
            raise ValueError(f"AlignmentConfig: impossible thresholds: {self!r}")


@dataclass(slots=True)
class AccelStream:
    """What the alignment knows of a vehicle's accelerometer stream."""

    #: Arrival (monotonic s) of its newest frame.
    last_arrival_s: float
    #: Sample time (s) of its newest sample.
    newest_t_s: float
    #: Running mean interval (s of sample time); None after one sample.
    period_s: float | None = None


@dataclass(slots=True)
class AlignmentCounters:
    """Counters of the alignment (mutable; the pipeline snapshots them)."""

    #: Raw samples that waited for their accelerometer sample.
    mag_held: int = 0
    #: Held raw samples used because their wait ran out (or at shutdown).
    mag_hold_timeouts: int = 0
    #: Held raw samples used early because max_held were waiting.
    mag_hold_overflow: int = 0
    #: IMU samples handed over early because max_ahead were kept aside.
    imu_ahead_overflow: int = 0


class StreamAligner:
    """One vehicle's stream alignment: the raw samples held for their
    accelerometer sample, the IMU samples kept until the raw stream reaches
    them, and the pairing histories ("latest not newer than t").

    Decides and keeps; never uses a sample itself. The pipeline asks
    :meth:`must_wait` for each raw sample, :meth:`hold` s it or uses it, and
    pops (:meth:`pop_held`) as many as :meth:`accel_arrived` / :meth:`due_by`
    say are ready; before using a raw sample at t it takes :meth:`imu_until` (t)
    into the histories ``accel`` and ``gyro`` (through its sample checks), and
    pairs it with ``accel.latest_not_newer(t, max_gap)``.
    """

    __slots__ = ("cfg", "accel", "gyro", "counters", "stream", "_first_mag_arrival_s",
                 "_held", "_ahead", "_window_s", "_timeout_s", "_fraction", "_max_ahead")

    def __init__(self, cfg: AlignmentConfig) -> None:
        self.cfg = cfg
        # the thresholds read for every sample, as plain attributes (hot path)
        self._window_s = cfg.reorder_window_s
        self._timeout_s = cfg.accel_stream_timeout_s
        self._fraction = cfg.next_sample_fraction
        self._max_ahead = cfg.max_ahead
        self.accel = History[Any](max_age_s=cfg.history_s)
        self.gyro = History[Any](max_age_s=cfg.history_s)
        self.counters = AlignmentCounters()
        self.stream: AccelStream | None = None
        self._first_mag_arrival_s: float | None = None
        # raw samples waiting for their accelerometer sample: (deadline, sample);
        # deadlines never decrease (the wait only grows once the stream is seen)
        self._held: collections.deque[tuple[float, Any]] = collections.deque()
        self._ahead: dict[str, collections.deque[Any]] = {k: collections.deque()
                                                           for k in IMU_KINDS}

    # ------------------------------------------------------------------ raw
    @property
    def waiting(self) -> int:
        """Raw samples held now."""
        return len(self._held)

    @property
    def next_deadline(self) -> float:
        """When (monotonic s) the oldest held raw sample's wait runs out (inf: none)."""
        return self._held[0][0] if self._held else math.inf

    def must_wait(self, t_s: float, arrived_s: float) -> bool:
        """Whether a raw sample at t_s (arrived at arrived_s) waits for its
        accelerometer sample."""
        if self._window_s <= 0:
            return False
        if self._held:
            return True  # keep the order behind samples already held
        a = self.stream
        if a is None:
            # None yet: during the vehicle's first accel_stream_timeout_s one may come
            # (its first sample can be overtaken too); after that, there is none
            if not self.cfg.expect_accel:
                return False
            if self._first_mag_arrival_s is None:
                self._first_mag_arrival_s = arrived_s
            return arrived_s - self._first_mag_arrival_s <= self._timeout_s
        if arrived_s - a.last_arrival_s > self._timeout_s:
            return False  # the stream stopped
        period = a.period_s
        if period is None:  # one accelerometer sample so far
            return a.newest_t_s < t_s
        return a.newest_t_s + self._fraction * period <= t_s

    def hold(self, sample: Any, now_s: float) -> bool:
        """Hold a raw sample (it waits at most until now_s + the window); True when
        max_held are now exceeded: pop the oldest (:meth:`pop_held`) and use it."""
        cfg = self.cfg
        wait = cfg.reorder_window_s if self.stream is not None else min(
            cfg.reorder_window_s, cfg.first_accel_wait_s)  # a stream not seen yet: wait less
        self._held.append((now_s + wait, sample))
        self.counters.mag_held += 1
        if len(self._held) > cfg.max_held:
            self.counters.mag_hold_overflow += 1
            return True
        return False

    def pop_held(self) -> Any:
        """The oldest held raw sample, taken out."""
        return self._held.popleft()[1]

    def due_by(self, now_s: float) -> int:
        """How many held raw samples (oldest first) waited until now_s; counted as
        timeouts (pop them)."""
        n = 0
        for deadline, _ in self._held:
            if deadline > now_s:
                break
            n += 1
        self.counters.mag_hold_timeouts += n
        return n

    # ------------------------------------------------------------------ imu
    def accel_arrived(self, t_s: float, arrived_s: float) -> int:
        """Note an accelerometer sample at t_s; how many held raw samples (oldest
        first) it lets through: those not newer than it (pop them)."""
        a = self.stream
        if a is None:
            self.stream = AccelStream(arrived_s, t_s)
        else:
            dt = t_s - a.newest_t_s
            if dt > 0:  # (an older sample arriving late changes neither t nor period)
                w = self.cfg.period_weight
                a.period_s = dt if a.period_s is None else (1.0 - w) * a.period_s + w * dt
                a.newest_t_s = t_s
            a.last_arrival_s = max(a.last_arrival_s, arrived_s)
        n = 0
        for _, m in self._held:
            if m.t_s > t_s:
                break
            n += 1
        return n

    def keep_ahead(self, kind: str, sample: Any) -> Any:
        """Keep an IMU sample until the raw stream reaches its time; returns the
        oldest one kept when max_ahead are exceeded (hand it over now), else None."""
        buf = self._ahead[kind]
        buf.append(sample)
        if len(buf) > self._max_ahead:  # no raw stream to catch up with: bounded
            self.counters.imu_ahead_overflow += 1
            return buf.popleft()
        return None

    def imu_until(self, t_s: float, use: tuple[Callable[[Any], None], ...]) -> None:
        """Take out the IMU samples kept aside not newer than t_s, in order
        (accelerometer first), calling ``use[i](sample)`` for each, i the index of
        its kind in IMU_KINDS (callbacks, not a generator: this runs before every
        raw sample)."""
        for kind, fn in zip(IMU_KINDS, use, strict=True):
            buf = self._ahead[kind]
            while buf and buf[0].t_s <= t_s:
                fn(buf.popleft())
