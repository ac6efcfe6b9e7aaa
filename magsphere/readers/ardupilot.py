"""ArduPilot DataFlash logs (``.bin``) through pymavlink's DFReader (docs/readers.md).

What ArduPilot logs in ``MAG`` (MagX, MagY, MagZ, milligauss) is the field after
its own correction (``AP_Compass_Backend::correct_field``), already rotated into
the body frame (FRD, ``COMPASS_ORIENT`` and ``AHRS_ORIENTATION`` applied):

    logged = D (s (raw + ofs)) + mot

with ``ofs`` the offsets in force (logged in the same message: OfsX..Z), ``s`` the
``COMPASS_SCALE`` factor (0: none), ``D`` the symmetric matrix of ``COMPASS_DIA_*``
(all 0: identity) and ``COMPASS_ODI_*`` (parameters, ``PARM`` messages), ``mot``
the motor compensation in force (logged: MOX..MOZ). The reader undoes it:

    raw = D^-1 (logged - mot) / s - ofs

which is the field before ArduPilot's calibration, the one ours is fitted to. The
accelerometer and gyro are those of ``IMU`` instance 0 (m/s^2, rad/s, FRD), held
and paired with each MAG sample. Instance N of the compass (``--instance``) is MAG
with ``I = N`` (older logs: MAG, MAG2, MAG3), its parameters those with the
instance suffix (COMPASS_OFS2_X, COMPASS_DIA2_X, COMPASS_SCALE2 ...). The log's
own COMPASS_* parameters of that instance are reported (``log_calibration``).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import TYPE_CHECKING

import numpy as np
from pymavlink import DFReader

from magsphere.csvlog import LogChunk, LogFormatError, LogStats
from magsphere.readers._build import ChunkBuilder, Hold

if TYPE_CHECKING:
    from magsphere.readers import ReadOptions


def _suffix(instance: int) -> str:
    return "" if instance == 0 else str(instance + 1)


def param_names(instance: int) -> dict[str, str]:
    """Role -> ArduPilot parameter name of one compass instance."""
    n = _suffix(instance)
    names = {f"ofs_{a}": f"COMPASS_OFS{n}_{a.upper()}" for a in "xyz"}
    names |= {f"dia_{a}": f"COMPASS_DIA{n}_{a.upper()}" for a in "xyz"}
    names |= {f"odi_{a}": f"COMPASS_ODI{n}_{a.upper()}" for a in "xyz"}
    names |= {f"mot_{a}": f"COMPASS_MOT{n}_{a.upper()}" for a in "xyz"}
    names |= {"scale": f"COMPASS_SCALE{n}", "orient": f"COMPASS_ORIENT{n}"}
    return names


def correction_matrix(params: dict[str, float], instance: int) -> tuple[np.ndarray, float]:
    """(D, s) of ArduPilot's correction for an instance, from its parameters."""
    names = param_names(instance)
    dia = [params.get(names[f"dia_{a}"], 0.0) for a in "xyz"]
    odi = [params.get(names[f"odi_{a}"], 0.0) for a in "xyz"]
    if not any(dia):
        dia = [1.0, 1.0, 1.0]  # ArduPilot: unset diagonals are the identity
    d = np.array([[dia[0], odi[0], odi[1]], [odi[0], dia[1], odi[2]], [odi[1], odi[2], dia[2]]])
    s = params.get(names["scale"], 0.0)
    return d, (s if s > 0 else 1.0)


def read(path: str, stats: LogStats, opts: ReadOptions) -> Iterator[LogChunk]:
    if not os.path.isfile(path):
        raise LogFormatError(f"{path}: log file not found")
    try:
        log = DFReader.DFReader_binary(path, zero_time_base=False)
    except Exception as exc:  # DFReader raises several kinds for a file that is not a log
        raise LogFormatError(f"{path}: not an ArduPilot DataFlash log: {exc}") from None
    inst = opts.instance
    mag_types = {"MAG"} | ({f"MAG{inst + 1}"} if inst else set())
    stats.mag_units = "mG"
    stats.accel_units = "m/s2"
    stats.size = int(getattr(log, "data_len", 0))
    params: dict[str, float] = {}
    d_inv, scale, key = np.eye(3), 1.0, None
    acc, gyr = Hold(), Hold()
    out = ChunkBuilder(stats, accel=True, gyro=True)
    seen_imu = False
    names = param_names(inst)
    while True:
        try:
            m = log.recv_match(type=["PARM", "IMU", *sorted(mag_types)])
        except Exception as exc:  # a corrupt record part way: what was read is used
            stats.notes.append(f"reading stopped early: {exc}")
            break
        if m is None:
            break
        stats.position = int(getattr(log, "offset", 0))
        kind = m.get_type()
        if kind == "PARM":
            params[m.Name] = float(m.Value)
            continue
        if kind == "IMU":
            if getattr(m, "I", 0) != 0:
                continue
            t = m.TimeUS * 1e-6
            acc.set(t, (m.AccX, m.AccY, m.AccZ))
            gyr.set(t, (m.GyrX, m.GyrY, m.GyrZ))
            seen_imu = True
            continue
        if kind == "MAG" and getattr(m, "I", 0) != inst:
            continue
        now = tuple(params.get(names[k], 0.0) for k in ("scale", "dia_x", "dia_y", "dia_z",
                                                          "odi_x", "odi_y", "odi_z"))
        if now != key:  # the correction parameters changed: recompute its inverse
            key = now
            d, scale = correction_matrix(params, inst)
            d_inv = np.linalg.inv(d)
        t = m.TimeUS * 1e-6
        logged = np.array([m.MagX, m.MagY, m.MagZ], dtype=float)
        mot = np.array([getattr(m, "MOX", 0.0), getattr(m, "MOY", 0.0), getattr(m, "MOZ", 0.0)])
        ofs = np.array([m.OfsX, m.OfsY, m.OfsZ], dtype=float)
        raw = d_inv @ (logged - mot) / scale - ofs
        chunk = out.add(t, raw, acc.at(t), gyr.at(t))
        if chunk is not None:
            stats.has_accel = stats.has_gyro = seen_imu
            yield _imu(chunk, seen_imu)
    stats.has_accel = stats.has_gyro = seen_imu
    stats.log_calibration = {
        "source": "ardupilot", "instance": inst,
        "parameters": {v: params[v] for v in sorted(names.values()) if v in params},
    }
    chunk = out.take()
    if chunk is not None:
        yield _imu(chunk, seen_imu)
    if stats.rows_used == 0:
        raise LogFormatError(f"{path}: no MAG messages of compass instance {inst}")


def _imu(c: LogChunk, seen: bool) -> LogChunk:
    return c if seen else LogChunk(c.t_s, c.raw, None, None)
