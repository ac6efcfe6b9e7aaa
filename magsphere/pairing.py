"""Pairing of interleaved streams: each magnetometer sample with the latest
accelerometer (or gyro) sample not newer than it.

Streams arrive in any order (different transports, different latencies), so a
short history sorted by time is kept per stream, never just "the last one
received". Samples older than ``max_age_s`` before the newest are dropped.
"""

from __future__ import annotations

import bisect
from collections.abc import Callable
from typing import Generic, TypeVar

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
