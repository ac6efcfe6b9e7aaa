"""Helpers shared by the binary-log readers: chunk building and IMU pairing."""

from __future__ import annotations

import math

import numpy as np

from magsphere.csvlog import LogChunk, LogStats

#: Rows per yielded chunk (the same order as the CSV reader's).
CHUNK_ROWS = 16384
#: An accelerometer (or gyro) sample older than this (s) before a magnetometer
#: sample is not paired with it (the service's default ``pair_max_gap_s``).
IMU_HOLD_S = 0.2

_NAN3 = (math.nan, math.nan, math.nan)


class Hold:
    """The latest vector of a stream and its time (sample and hold)."""

    __slots__ = ("t", "v")

    def __init__(self) -> None:
        self.t = -math.inf
        self.v: tuple[float, float, float] = _NAN3

    def set(self, t: float, v) -> None:
        self.t = t
        self.v = (float(v[0]), float(v[1]), float(v[2]))

    def at(self, t: float) -> tuple[float, float, float]:
        """The held vector if not older than IMU_HOLD_S before t (and not newer), else NaN."""
        if self.t <= t and t - self.t <= IMU_HOLD_S:
            return self.v
        return _NAN3


class ChunkBuilder:
    """Accumulates (t, mag, accel, gyro) rows and hands out LogChunks."""

    def __init__(self, stats: LogStats, accel: bool, gyro: bool) -> None:
        self.stats = stats
        self.accel = accel
        self.gyro = gyro
        self.rows: list[tuple[float, ...]] = []

    def add(self, t: float, m, a=_NAN3, g=_NAN3) -> LogChunk | None:
        self.rows.append((t, float(m[0]), float(m[1]), float(m[2]), *a, *g))
        self.stats.rows_total += 1
        if len(self.rows) >= CHUNK_ROWS:
            return self.take()
        return None

    def take(self) -> LogChunk | None:
        if not self.rows:
            return None
        d = np.array(self.rows, dtype=float)
        self.rows = []
        ok = np.all(np.isfinite(d[:, :4]), axis=1)
        bad = int(d.shape[0] - np.count_nonzero(ok))
        if bad:
            st = self.stats.skipped_by_reason
            st["non_finite"] = st.get("non_finite", 0) + bad
            d = d[ok]
        self.stats.rows_used += d.shape[0]
        return LogChunk(
            np.ascontiguousarray(d[:, 0]), np.ascontiguousarray(d[:, 1:4]),
            np.ascontiguousarray(d[:, 4:7]) if self.accel else None,
            np.ascontiguousarray(d[:, 7:10]) if self.gyro else None,
        )
