"""Two publishers on one vehicle's raw key, seen in the stream itself.

Without authentication any local peer may publish on ``vehicle/ID/mag/raw``
(issue 16, item 9). Zenoh 1.10 delivers no identity of the publishing session
with a sample (``Sample.source_info`` is None unless the publisher sets it, and
then it is whatever the publisher claims), so the check reads the frames: one
sensor numbers its samples upwards (``seq``) and stamps them forwards in time; a
second publisher interleaved with it breaks that order on almost every other
sample. A raw sample whose seq is below the previous one, or equal to it with
another time (once the stream has been seen counting), or whose time is before
the previous one's, is an *interleaving event*; an exact repeat (same t and seq)
is a duplicate, not an event. One sensor gives at most one event per seq wrap
(CAN's rolling counter: every 256 samples) or restart; two interleaved
publishers give one every few samples. ``events`` events among the last
``window`` raw samples flag two sources (``checks.two_sources_*``).

It cannot tell which publisher is the sensor, and a publisher that copies the
sensor's stream exactly (same seq, a time between two of its samples) still
makes events; one that replaces the sensor altogether (the sensor silent) makes
none: that case is left to the operator confirmation of large calibration moves
(magsphere/confirmation.py) and, above all, to authentication
(configs/zenoh-auth.json5).
"""

from __future__ import annotations

import collections


class SourceWatch:
    """Interleaving events of one raw stream over a window of samples."""

    def __init__(self, events: int, window: int) -> None:
        self.events = events
        self.window = window
        self._ring: collections.deque[bool] = collections.deque(maxlen=window)
        self._in_window = 0
        self._last: tuple[float, int] | None = None
        self._counting = False  # the stream's seq has gone up at least once

    @property
    def flagged(self) -> bool:
        """Two sources: at least ``events`` events among the last ``window`` samples."""
        return self.events > 0 and self._in_window >= self.events

    def take(self, t: float, seq: int) -> bool:
        """One raw sample (arrival order); True when it is an interleaving event."""
        if self.events <= 0:
            return False
        last = self._last
        self._last = (t, seq)
        event = False
        if last is not None:
            lt, ls = last
            if seq > ls:
                self._counting = True
            event = (seq < ls or t < lt
                     or (seq == ls and t != lt and self._counting))
        ring = self._ring
        if len(ring) == ring.maxlen and ring[0]:
            self._in_window -= 1
        ring.append(event)
        if event:
            self._in_window += 1
        return event
