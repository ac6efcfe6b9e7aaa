"""Progress of a long ``fit`` / ``replay`` on stderr, and its closing summary.

A bar on a terminal (redrawn in place at most every ``REDRAW_S``), nothing when
stderr is not a terminal (piped, redirected, CI) unless asked for with
``--progress always``, where each update is a plain line (for logs and the
benchmark). The fraction is the reader's position over the file's size (bytes,
or records for formats whose reader knows only those).
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

from magsphere.csvlog import LogStats

__all__ = ["LINE_PERIOD_S", "REDRAW_S", "Progress"]

#: Seconds between two redraws of the bar on a terminal.
REDRAW_S = 0.2
#: Seconds between two progress lines when not on a terminal (``--progress always``).
LINE_PERIOD_S = 2.0
_WIDTH = 30


class Progress:
    """``update()`` after each chunk, ``close()`` at the end (then ``timing()``)."""

    def __init__(self, label: str, stats: LogStats, mode: str = "auto",
                 stream: TextIO | None = None, clock=time.monotonic) -> None:
        self.label = label
        self.stats = stats
        self.stream = stream if stream is not None else sys.stderr
        self._clock = clock
        tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.enabled = mode == "always" or (mode == "auto" and tty)
        self._tty = tty
        self._period = REDRAW_S if tty else LINE_PERIOD_S
        self.t0 = clock()
        self._next = self.t0 + self._period
        self._drawn = False
        self._closed = False
        self.updates = 0

    def fraction(self) -> float | None:
        st = self.stats
        if st.size > 0:
            return min(1.0, st.position / st.size)
        return None

    def update(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = self._clock()
        if not force and now < self._next:
            return
        self._next = now + self._period
        self.updates += 1
        st = self.stats
        dt = max(now - self.t0, 1e-9)
        frac = self.fraction()
        rate = st.rows_used / dt
        if frac is not None and frac > 0:
            eta = f", {dt * (1 - frac) / frac:.0f} s left"
        else:
            eta = ""
        if frac is not None:
            done = int(round(frac * _WIDTH))
            bar = f"[{'#' * done}{'.' * (_WIDTH - done)}] {frac * 100:5.1f}% "
        else:
            bar = ""
        text = (f"{self.label}: {bar}{st.rows_used} samples, {rate / 1000:.0f} k/s{eta}")
        if self._tty:
            self.stream.write("\r" + text + "\x1b[K")
            self._drawn = True
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        """Clear the bar (a terminal), so the summary line starts clean; when not on a
        terminal (``--progress always``) the last line says where the reading ended."""
        if self.enabled and not self._tty and not self._closed:
            self._closed = True
            self.update(force=True)
        if self._drawn:
            self.stream.write("\r\x1b[K")
            self.stream.flush()
            self._drawn = False

    def elapsed(self) -> float:
        return self._clock() - self.t0

    def timing(self) -> str:
        """``T s (R k samples/s)``: the closing figures of the run, for its summary line."""
        dt = self.elapsed()
        rate = self.stats.rows_used / max(dt, 1e-9)
        return f"{dt:.1f} s ({rate / 1000:.0f} k samples/s)"
