"""A lone sample stamped ahead of its stream: held until the stream says whether
it was genuine (issue 16, item 4).

The ordering checks of a vehicle (magsphere/vehicle.py) refuse a sample older than
the newest one used (``mag_time_backwards``). So one frame stamped t + d (a sensor
glitch, or any peer on the key) used to become the newest, and every genuine
sample of the next d seconds was refused: one such frame lost 94 samples, one in
95 lost 2940 of 3000.

The rule, per stream (raw, accelerometer, gyro), in sample time:

- a sample more than ``future_jump_periods`` mean intervals of the stream ahead
  of the stream's newest sample is *held*, not used;
- the stream's next sample decides: older than the held one (the stream goes on
  below it), the held one was stamped in the future: it is dropped and counted
  (``mag_time_future``, ``accel_time_future``, ``gyro_time_future``); not older,
  the jump was real (a gap, a slower rate): the held one is used, then the next;
- no next sample within ``future_hold_s`` (arrival time): the held one is used
  (a stream that paused right after a real jump).

A genuine sample is never lost to it: at worst the first sample after a real gap
waits for the next one. A big step back (more than ``clock_reset_s``) is a new
time base of the sensor and passes (the ordering checks count the clock reset).
"""

from __future__ import annotations

import math
from typing import Any

#: Weight (0..1) of each new interval (s of sample time) in a stream's running mean
#: interval (an exponential moving average).
PERIOD_WEIGHT = 0.1


class AheadGuard:
    """One stream's guard (see the module doc). ``plain(t)`` is the fast path:
    True when the sample passes as it is; otherwise ``take`` says what to do."""

    __slots__ = ("jump_periods", "hold_s", "clock_reset_s", "last_t", "period_s",
                 "held", "held_t", "deadline")

    def __init__(self, jump_periods: float, hold_s: float, clock_reset_s: float) -> None:
        #: 0 = no guard (every sample passes).
        self.jump_periods = jump_periods
        self.hold_s = hold_s
        self.clock_reset_s = clock_reset_s
        self.last_t = -math.inf   # newest sample time of the stream passed on
        self.period_s: float | None = None  # running mean interval (s)
        self.held: Any = None
        self.held_t = 0.0
        #: When (monotonic s) the held sample's wait runs out (inf: none held).
        self.deadline = math.inf

    def plain(self, t: float) -> bool:
        """True when a sample at t passes as it is (nothing held, not ahead of the
        stream); the stream's state then includes it."""
        if self.held is not None:
            return False
        last = self.last_t
        if t > last:
            if last == -math.inf:
                self.last_t = t
                return True
            dt = t - last
            p = self.period_s
            if p is None:
                self.period_s = dt
            elif self.jump_periods and dt > self.jump_periods * p:
                return False
            else:
                self.period_s = p + PERIOD_WEIGHT * (dt - p)
            self.last_t = t
        elif t < last - self.clock_reset_s:  # the sensor restarted its clock
            self.last_t = t
        return True

    def take(self, sample: Any, t: float, now_s: float) -> tuple[list[Any], Any]:
        """After ``plain(t)`` said False: (the samples to use now, oldest first; the
        sample dropped as stamped in the future, or None)."""
        use: list[Any] = []
        dropped = None
        if self.held is not None:
            if t < self.held_t:
                dropped = self.held  # the stream goes on below it
            else:
                use.append(self._confirm())
            self.held, self.deadline = None, math.inf
            if self.plain(t):
                use.append(sample)
                return use, dropped
        self.held, self.held_t, self.deadline = sample, t, now_s + self.hold_s
        return use, dropped

    def due(self, now_s: float) -> Any:
        """The held sample when its wait ran out by now_s (it is used), else None."""
        if self.held is None or now_s < self.deadline:
            return None
        s = self._confirm()
        self.held, self.deadline = None, math.inf
        return s

    def _confirm(self) -> Any:
        """The held sample was genuine: the stream's newest. Its interval moves the
        mean interval at most to jump_periods times it (a real gap must not blind
        the guard; a slower rate is learned in a few samples)."""
        p = self.period_s
        if p is not None:
            dt = min(self.held_t - self.last_t, self.jump_periods * p)
            self.period_s = p + PERIOD_WEIGHT * (dt - p)
        self.last_t = self.held_t
        return self.held
