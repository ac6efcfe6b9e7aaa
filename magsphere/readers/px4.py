"""PX4 logs (``.ulg``) through pyulog (docs/readers.md).

The field (gauss) is read from, in this order of preference (``--topic`` forces one):

``sensor_mag`` (multi-instance ``--instance``)
    the driver's output before PX4's calibration: used as it is. PX4 logs it
    slowly by default; with fewer than ``MIN_RAW_SAMPLES`` samples the next is used.
``vehicle_magnetometer`` (instance) / ``sensor_combined.magnetometer_ga`` (old logs)
    after PX4's calibration, ``m = R S (raw - offset)`` (``Magnetometer::Correct``;
    old logs' driver scaling is the diagonal case), with ``offset`` =
    ``CAL_MAGn_[XYZ]OFF``, ``S`` the symmetric matrix of ``CAL_MAGn_[XYZ]SCALE`` and
    ``_[XYZ]ODIAG``, ``R`` the rotation. It is undone, ``raw = S^-1 R^T m + offset``,
    where ``n`` is the calibration slot whose ``CAL_MAGn_ID`` is the sensor's
    device id. Only an identity rotation is undone (internal sensor with
    ``SENS_BOARD_ROT`` 0, or ``CAL_MAGn_ROT`` 0); otherwise a note says so. Power
    compensation (``CAL_MAGn_[XYZ]COMP``) is not undone (a note when non-zero).

The accelerometer and gyro are ``sensor_combined`` (body FRD, m/s^2 and rad/s;
without it ``sensor_accel`` / ``sensor_gyro`` instance 0), held and paired with
each field sample; a field sample with no IMU sample in the ``IMU_HOLD_S`` before
it is counted (``no_imu``) and skipped, as a CSV row without its accelerometer
values is. The ``CAL_MAGn_*`` parameters of the
sensor are reported (``log_calibration``).

pyulog reads the chosen topics of the whole file into memory (not a stream);
only those topics are loaded, a small part of a flight log.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import TYPE_CHECKING

import numpy as np
from pyulog import ULog

from magsphere.csvlog import LogChunk, LogFormatError, LogStats
from magsphere.readers._build import CHUNK_ROWS, IMU_HOLD_S

if TYPE_CHECKING:
    from magsphere.readers import ReadOptions

#: Fewer raw ``sensor_mag`` samples than this: the calibrated topic is used instead.
MIN_RAW_SAMPLES = 100
_TOPICS = ("sensor_mag", "vehicle_magnetometer", "sensor_combined")
_INVALID_REL = 0x7FFFFFFF  # PX4's RELATIVE_TIMESTAMP_INVALID


def _dataset(ulog: ULog, name: str, instance: int):
    for d in ulog.data_list:
        if d.name == name and d.multi_id == instance:
            return d
    return None


def _mag_of(d) -> tuple[np.ndarray, np.ndarray] | None:
    """(t_s, field) of a topic, or None when it has no field."""
    data = d.data
    if d.name == "sensor_mag":
        cols = ("x", "y", "z")
        t = data.get("timestamp_sample", data["timestamp"])
    else:
        cols = ("magnetometer_ga[0]", "magnetometer_ga[1]", "magnetometer_ga[2]")
        if cols[0] not in data:
            return None
        t = data.get("timestamp_sample", data["timestamp"])
        if d.name == "sensor_combined":
            rel = data["magnetometer_timestamp_relative"].astype(np.int64)
            ok = rel != _INVALID_REL
            t = data["timestamp"].astype(np.int64) + np.where(ok, rel, 0)
            field = np.column_stack([data[c] for c in cols]).astype(float)
            return t[ok] * 1e-6, field[ok]
    field = np.column_stack([data[c] for c in cols]).astype(float)
    return np.asarray(t, dtype=np.int64) * 1e-6, field


def _slot(params: dict, device_id: int | None) -> int:
    if device_id is not None:
        for n in range(4):
            if params.get(f"CAL_MAG{n}_ID") == device_id:
                return n
    prime = params.get("CAL_MAG_PRIME")
    for n in range(4):
        if prime and params.get(f"CAL_MAG{n}_ID") == prime:
            return n
    return 0


def _undo(field: np.ndarray, params: dict, n: int, st: LogStats) -> np.ndarray:
    p = f"CAL_MAG{n}_"
    off = np.array([params.get(p + f"{a}OFF", 0.0) for a in "XYZ"])
    sc = [params.get(p + f"{a}SCALE", 1.0) for a in "XYZ"]
    od = [params.get(p + f"{a}ODIAG", 0.0) for a in "XYZ"]
    s = np.array([[sc[0], od[0], od[1]], [od[0], sc[1], od[2]], [od[1], od[2], sc[2]]])
    rot = params.get(p + "ROT", -1)
    board = params.get("SENS_BOARD_ROT", 0)
    if not ((rot == -1 and board == 0) or rot == 0):
        st.notes.append(f"PX4 rotation {p}ROT={rot}, SENS_BOARD_ROT={board} not undone: the "
                        "field stays in the body frame (give --mount if needed)")
    if any(params.get(p + f"{a}COMP", 0.0) for a in "XYZ"):
        st.notes.append(f"PX4 power compensation {p}[XYZ]COMP not undone")
    return field @ np.linalg.inv(s).T + off


def _imu(ulog: ULog) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(t_s, accel, gyro) of ``sensor_combined``, else of ``sensor_accel`` and
    ``sensor_gyro`` instance 0 (the gyro held at each accelerometer time)."""
    comb = _dataset(ulog, "sensor_combined", 0)
    if comb is not None and "accelerometer_m_s2[0]" in comb.data:
        c = comb.data
        ta = c["timestamp"].astype(np.int64)
        if "accelerometer_timestamp_relative" in c:
            rel = c["accelerometer_timestamp_relative"].astype(np.int64)
            ta = ta + np.where(rel != _INVALID_REL, rel, 0)
        acc = np.column_stack([c[f"accelerometer_m_s2[{i}]"] for i in range(3)]).astype(float)
        gyr = np.column_stack([c[f"gyro_rad[{i}]"] for i in range(3)]).astype(float)
        return ta * 1e-6, acc, gyr
    sa, sg = _dataset(ulog, "sensor_accel", 0), _dataset(ulog, "sensor_gyro", 0)
    if sa is None:
        return None
    ta = np.asarray(sa.data.get("timestamp_sample", sa.data["timestamp"]), dtype=np.int64) * 1e-6
    acc = np.column_stack([sa.data[a] for a in "xyz"]).astype(float)
    gyr = np.full_like(acc, np.nan)
    if sg is not None:
        tg = np.asarray(sg.data.get("timestamp_sample", sg.data["timestamp"]),
                        dtype=np.int64) * 1e-6
        g = np.column_stack([sg.data[a] for a in "xyz"]).astype(float)
        k = np.searchsorted(tg, ta, side="right") - 1
        ok = (k >= 0) & (ta - tg[np.maximum(k, 0)] <= IMU_HOLD_S)
        gyr = np.where(ok[:, None], g[np.maximum(k, 0)], np.nan)
    return ta, acc, gyr


def read(path: str, stats: LogStats, opts: ReadOptions) -> Iterator[LogChunk]:
    if not os.path.isfile(path):
        raise LogFormatError(f"{path}: log file not found")
    topics = (opts.topic,) if opts.topic else _TOPICS
    try:
        ulog = ULog(path, message_name_filter_list=list(
            set(topics) | {"sensor_combined", "sensor_accel", "sensor_gyro"}))
    except Exception as exc:  # pyulog raises several kinds for a file that is not a ULog
        raise LogFormatError(f"{path}: not a PX4 ULog file: {exc}") from None
    params = dict(ulog.initial_parameters)
    inst = opts.instance
    chosen = None
    for name in topics:
        d = _dataset(ulog, name, inst if name != "sensor_combined" else 0)
        got = _mag_of(d) if d is not None else None
        if got is None or got[0].size == 0:
            continue
        if name == "sensor_mag" and got[0].size < MIN_RAW_SAMPLES and not opts.topic:
            stats.notes.append(f"sensor_mag instance {inst} has only {got[0].size} samples: "
                               "using the calibrated topic with PX4's calibration undone")
            continue
        chosen = (name, d, got)
        break
    if chosen is None:
        raise LogFormatError(f"{path}: no magnetometer data of instance {inst} in "
                             f"{', '.join(topics)}")
    name, d, (t, field) = chosen
    dev = d.data.get("device_id")
    device_id = int(dev[0]) if dev is not None and len(dev) else None
    n = _slot(params, device_id)
    if name != "sensor_mag":
        field = _undo(field, params, n, stats)
    stats.notes.append(f"PX4 field from {name} (instance {inst}), calibration slot CAL_MAG{n}")
    stats.mag_units = "G"
    stats.accel_units = "m/s2"
    stats.log_calibration = {
        "source": "px4", "instance": inst, "topic": name,
        "parameters": {k: params[k] for k in sorted(params) if k.startswith(f"CAL_MAG{n}_")},
    }
    accel = gyro = None
    imu = _imu(ulog)
    if imu is not None:
        ta, acc, gyr = imu
        order = np.argsort(ta, kind="stable")
        ta, acc, gyr = ta[order], acc[order], gyr[order]
        idx = np.searchsorted(ta, t, side="right") - 1
        ok = (idx >= 0) & (t - ta[np.maximum(idx, 0)] <= IMU_HOLD_S)
        accel = np.where(ok[:, None], acc[np.maximum(idx, 0)], np.nan)
        gyro = np.where(ok[:, None], gyr[np.maximum(idx, 0)], np.nan)
    stats.has_accel = stats.has_gyro = accel is not None
    stats.size = int(t.size)
    good = np.all(np.isfinite(field), axis=1) & np.isfinite(t)
    bad = int(t.size - np.count_nonzero(good))
    stats.rows_total = int(t.size)
    if bad:
        stats.skipped_by_reason["non_finite"] = bad
    if accel is not None:  # as a CSV row without its accelerometer: counted and skipped
        lone = good & ~np.all(np.isfinite(accel), axis=1)
        if lone.any():
            stats.skipped_by_reason["no_imu"] = int(np.count_nonzero(lone))
            good &= ~lone
    for i in range(0, t.size, CHUNK_ROWS):
        sl = slice(i, i + CHUNK_ROWS)
        g = good[sl]
        stats.position = min(i + CHUNK_ROWS, t.size)
        stats.rows_used += int(np.count_nonzero(g))
        yield LogChunk(np.ascontiguousarray(t[sl][g]), np.ascontiguousarray(field[sl][g]),
                       None if accel is None else np.ascontiguousarray(accel[sl][g]),
                       None if gyro is None else np.ascontiguousarray(gyro[sl][g]))
