"""Log readers: every supported log format streamed as :class:`~magsphere.csvlog.LogChunk`.

``open_log(path, options)`` picks the reader by ``options.format`` or the file's
extension, imports it only then (so a missing optional library gives one line
naming the extra to install), and passes its chunks through one conversion
stage shared by all formats: magnetometer to micro-tesla when its unit is known,
accelerometer to m/s^2 (unit detected from |a| when not given), the sensor-to-body
``mount``, and repeated records dropped. What each format maps from where is in
docs/readers.md.

=========  ===========================  =======================  =========
format     extensions                   library (extra)          module
=========  ===========================  =======================  =========
csv        .csv (any other: CSV)        -                        csvfile
ardupilot  .bin                         pymavlink (logs)         ardupilot
px4        .ulg                         pyulog (logs)            px4
ros2       .mcap, .db3                  rosbags (logs)           rosbag
can        .log, .asc, .blf             python-can, cantools     canlog
                                        (can)
=========  ===========================  =======================  =========
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import numpy as np

from magsphere.csvlog import LogChunk, LogFormatError, LogStats
from magsphere.readers.units import (
    ACCEL_G_BAND,
    ACCEL_MS2_BAND,
    ACCEL_UNITS,
    detect_accel_units,
    mag_factor_ut,
)

__all__ = ["FORMATS", "MissingExtraError", "ReadOptions", "format_of", "open_log"]

#: format -> (extensions, reader module, extra that brings its libraries or None)
FORMATS: dict[str, tuple[tuple[str, ...], str, str | None]] = {
    "csv": ((".csv",), "csvfile", None),
    "ardupilot": ((".bin",), "ardupilot", "logs"),
    "px4": ((".ulg",), "px4", "logs"),
    "ros2": ((".mcap", ".db3"), "rosbag", "logs"),
    "can": ((".log", ".asc", ".blf"), "canlog", "can"),
}
_BY_EXT = {ext: name for name, (exts, _, _) in FORMATS.items() for ext in exts}


class MissingExtraError(LogFormatError):
    """A reader's optional library is not installed (the message names the extra)."""


@dataclass(frozen=True)
class ReadOptions:
    """How to read a log (the ``fit`` / ``replay`` options of CONVENTIONS.md, "Readers").

    format: a FORMATS key or an extension without the dot (None: by extension).
    instance: compass / sensor instance (ArduPilot ``I``, PX4 multi-instance).
    topic: ROS 2 magnetometer topic (bags), or PX4 topic name to read the field from.
    columns: CSV role -> header name. units: input unit of the magnetometer (None:
    what the log says, "raw" when it says nothing). scale: uT per count (``counts``).
    accel_units: "g" or "m/s2" (None: detected). mount: 3x3 sensor-to-body rotation.
    """

    format: str | None = None
    instance: int = 0
    topic: str | None = None
    columns: Mapping[str, str] | None = None
    units: str | None = None
    scale: float | None = None
    accel_units: str | None = None
    mount: np.ndarray | None = None


def format_of(path: str, fmt: str | None = None) -> str:
    """The FORMATS key for a path and an optional ``--format``."""
    if fmt is not None:
        key = fmt.lower().lstrip(".")
        if key in FORMATS:
            return key
        if f".{key}" in _BY_EXT:
            return _BY_EXT[f".{key}"]
        names = sorted(set(FORMATS) | {e.lstrip(".") for e in _BY_EXT})
        raise LogFormatError(f"--format: unknown format {fmt!r}; use one of {', '.join(names)}")
    name = path.lower()
    if name.endswith(".gz"):
        name = name[:-3]
    return _BY_EXT.get(os.path.splitext(name)[1], "csv")


def _reader(fmt: str):
    _, module, extra = FORMATS[fmt]
    try:
        return importlib.import_module(f"magsphere.readers.{module}")
    except ImportError as exc:
        if extra is None:
            raise
        raise MissingExtraError(
            f"reading {fmt} logs needs the '{extra}' extra ({exc.name or exc} is not "
            f"installed): pip install 'magsphere[{extra}]'"
        ) from None


def open_log(path: str, options: ReadOptions | None = None) -> tuple[LogStats, Iterator[LogChunk]]:
    """(stats, chunks) of a log of any supported format, converted to our units and frame.

    Nothing is read until the first ``next()``; errors are LogFormatError (one line,
    saying what to do), MissingExtraError when the format's library is missing.
    """
    opts = options or ReadOptions()
    fmt = format_of(path, opts.format)
    if opts.columns and fmt != "csv":
        raise LogFormatError("--columns is for CSV logs only")
    if opts.instance and fmt in ("csv", "ros2"):
        raise LogFormatError(f"--instance is for ArduPilot, PX4 and CAN logs ({fmt} logs hold "
                             "one sensor; a bag's sensors are chosen with --topic)")
    if opts.topic is not None and fmt not in ("ros2", "px4"):
        raise LogFormatError("--topic is for ROS 2 bags (.mcap, .db3) and PX4 logs only")
    if opts.accel_units is not None and opts.accel_units not in ACCEL_UNITS:
        raise LogFormatError(f"--accel-units: {opts.accel_units!r}: use g or m/s2")
    if opts.units is not None or opts.scale is not None:
        mag_factor_ut(opts.units or "", opts.scale)  # refuse a bad unit before reading
    stats = LogStats(path, format=fmt)
    module = _reader(fmt)
    return stats, _convert(module.read(path, stats, opts), stats, opts)


def _convert(chunks: Iterator[LogChunk], st: LogStats, opts: ReadOptions) -> Iterator[LogChunk]:
    """Units, mount, repeated records and times stepping back (counted, kept in
    order), the same for every format."""
    first = True
    mag_f = 1.0
    acc_f: float | None = 1.0
    mount = None if opts.mount is None else np.asarray(opts.mount, dtype=float)
    if mount is not None and np.array_equal(mount, np.eye(3)):
        mount = None
    last: tuple[float, float, float, float] | None = None
    for c in chunks:
        if first:
            first = False
            unit = opts.units or st.mag_units
            if unit != "raw":
                name, mag_f = mag_factor_ut(unit, opts.scale)
                st.mag_units = name
            if c.accel is not None:
                acc_f = _accel_factor(c.accel, st, opts)
                if acc_f is None:
                    st.has_accel = False
        raw, acc, gyr, t = c.raw, c.accel, c.gyro, c.t_s
        if st.format != "csv":  # the CSV reader does these itself, with line numbers
            keep = _not_repeated(t, raw, last)
            if t.shape[0]:
                prev = last[0] if last is not None else -np.inf
                st.non_monotonic_t += int(np.count_nonzero(np.diff(t, prepend=prev) < 0))
            if raw.shape[0]:
                last = (float(t[-1]), *map(float, raw[-1]))
            n_dup = int(keep.size - np.count_nonzero(keep))
            if n_dup:
                st.skipped_by_reason["duplicate"] = st.skipped_by_reason.get("duplicate", 0) + n_dup
                st.rows_used -= n_dup
                t, raw = t[keep], raw[keep]
                acc = acc[keep] if acc is not None else None
                gyr = gyr[keep] if gyr is not None else None
        if mag_f != 1.0:
            raw = raw * mag_f
        if acc is not None and acc_f is None:
            acc = None
        elif acc is not None and acc_f != 1.0:
            acc = acc * acc_f
        if mount is not None:
            raw = raw @ mount.T
            acc = acc @ mount.T if acc is not None else None
            gyr = gyr @ mount.T if gyr is not None else None
        if t.shape[0]:
            yield LogChunk(t, raw, acc, gyr)


def _not_repeated(t: np.ndarray, raw: np.ndarray,
                  last: tuple[float, float, float, float] | None) -> np.ndarray:
    """True for each row that is not the same time and field as the row before it."""
    keep = np.ones(t.shape[0], dtype=bool)
    if t.shape[0] == 0:
        return keep
    same = (t[1:] == t[:-1]) & np.all(raw[1:] == raw[:-1], axis=1)
    keep[1:] = ~same
    if last is not None and t[0] == last[0] and tuple(raw[0]) == last[1:]:
        keep[0] = False
    return keep


def _accel_factor(accel: np.ndarray, st: LogStats, opts: ReadOptions) -> float | None:
    """m/s^2 per log unit of the accelerometer, or None when it is unusable (noted)."""
    if opts.accel_units is not None:
        st.accel_units = opts.accel_units
        return ACCEL_UNITS[opts.accel_units]
    if st.accel_units:  # the format says (ArduPilot, PX4, ROS: m/s^2)
        return ACCEL_UNITS[st.accel_units]
    unit, med = detect_accel_units(accel)
    if unit is None:
        st.notes.append(
            f"accelerometer not used: the median |a| of the first {accel.shape[0]} samples is "
            f"{med:.4g}, neither about 1 (g, {ACCEL_G_BAND[0]}..{ACCEL_G_BAND[1]}) nor about "
            f"9.8 (m/s^2, {ACCEL_MS2_BAND[0]}..{ACCEL_MS2_BAND[1]}); give --accel-units g|m/s2 "
            "if it is one of them; headings assume a level sensor")
        return None
    st.accel_units = unit
    if unit == "g":
        st.notes.append(f"accelerometer in g (median |a| {med:.3f}): converted to m/s^2; "
                        "override with --accel-units")
    return ACCEL_UNITS[unit]
