"""ArduPilot DataFlash logs (``.bin``) through pymavlink's DFReader (docs/readers.md).

What ArduPilot logs in ``MAG`` (MagX, MagY, MagZ, milligauss) is the field after
its own correction (``AP_Compass_Backend::correct_field``), already rotated into
the body frame (FRD, ``COMPASS_ORIENT`` and ``AHRS_ORIENTATION`` applied):

    logged = D (s (raw + ofs)) + mot

with ``ofs`` the offsets in force (logged in the same message: OfsX..Z), ``s`` the
``COMPASS_SCALE`` factor (0: none), ``D`` the symmetric matrix of ``COMPASS_DIA_*``
(all 0: identity) and ``COMPASS_ODI_*`` (parameters, ``PARM`` messages), ``mot``
the motor compensation in force (logged: MOX..MOZ; MOfsX..MOfsZ in logs before
ArduPilot 3.6). The reader undoes it:

    raw = D^-1 (logged - mot) / s - ofs

which is the field before ArduPilot's calibration, the one ours is fitted to. The
accelerometer and gyro are those of ``IMU`` instance 0 (m/s^2, rad/s, FRD), held
and paired with each MAG sample. Instance N of the compass (``--instance``) is MAG
with ``I = N`` (older logs: MAG, MAG2, MAG3), its parameters those with the
instance suffix (COMPASS_OFS2_X, COMPASS_DIA2_X, COMPASS_SCALE2 ...). The log's
own COMPASS_* parameters of that instance are reported (``log_calibration``).

The file is read in blocks (flat memory): pymavlink's ``DFFormat`` decodes the
FMT-defined record layouts; its ``DFReader_binary`` is not used to read, since it
indexes every record's offset in Python lists when it opens a file.
"""

from __future__ import annotations

import math
import os
import struct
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


#: Bytes read from the file at a time (the reader holds about this much).
READ_BLOCK = 1 << 20
_HEAD = b"\xa3\x95"
_FMT_TYPE = 0x80


def _value(v):
    if isinstance(v, bytes):
        return v.split(b"\0", 1)[0].decode("ascii", "replace")
    return v


def records(fh, wanted: set[str], stats: LogStats) -> Iterator[tuple[str, dict]]:
    """(name, {column: value}) of the records named in ``wanted``, in file order.

    A streaming reader of the DataFlash format: FMT records define the others
    (pymavlink's ``DFFormat`` turns a format string into its struct and
    multipliers). pymavlink's ``DFReader_binary`` indexes every record's offset
    when it opens a file (a Python list entry per record: hundreds of MB for a big
    log), so it is not used for the reading itself. Bytes that are not a record
    header (corruption, trailing space) are skipped until the next header.
    """
    formats = {_FMT_TYPE: DFReader.DFFormat(_FMT_TYPE, "FMT", 89, "BBnNZ",
                                            "Type,Length,Name,Format,Columns")}
    data = b""
    pos = 0
    base = 0  # file offset of data[0]
    eof = False
    junk = 0
    while True:
        if len(data) - pos < 512 and not eof:
            more = fh.read(READ_BLOCK)
            eof = not more
            base += pos
            data = data[pos:] + more
            pos = 0
        if len(data) - pos < 3:
            break
        if data[pos] != 0xA3 or data[pos + 1] != 0x95:
            nxt = data.find(_HEAD, pos + 1)
            step = (nxt if nxt >= 0 else max(len(data) - 1, pos + 1)) - pos
            junk += step
            pos += step
            continue
        fmt = formats.get(data[pos + 2])
        if fmt is None:  # a type with no FMT: not a record header after all
            junk += 1
            pos += 1
            continue
        end = pos + fmt.len
        if end > len(data):
            if eof:
                break  # the last record was cut short
            continue
        body = data[pos + 3:end]
        pos = end
        stats.position = base + pos
        if fmt.type == _FMT_TYPE:
            t, length, name, form, cols = (_value(v) for v in struct.unpack(fmt.msg_struct, body))
            try:
                f = DFReader.DFFormat(t, name, length, form, cols)
                # a record must be as long as its layout says: a corrupt FMT with a
                # length of 0 would never advance the reader
                ok = length == 3 + struct.calcsize(f.msg_struct)
            except Exception:  # an unknown format character: that type is not readable
                ok = False
            if ok:
                formats[t] = f
            else:
                formats.pop(t, None)
                stats.notes.append(f"FMT record for type {t} refused (corrupt layout)")
            continue
        if fmt.name not in wanted:
            continue
        values = struct.unpack(fmt.msg_struct, body)
        rec = {}
        for col, v, mul in zip(fmt.columns, values, fmt.msg_mults, strict=False):
            v = _value(v)
            rec[col] = v * mul if mul is not None and not isinstance(v, str) else v
        yield fmt.name, rec
    if junk:
        stats.notes.append(f"{junk} bytes of the log were not records (skipped)")


#: The MAG columns of the motor compensation in force: today's name, and the name
#: in logs of ArduPilot before 3.6 (Copter 3.4/3.5: "MOfsX,MOfsY,MOfsZ").
_MOTOR_COLUMNS = (("MOX", "MOfsX"), ("MOY", "MOfsY"), ("MOZ", "MOfsZ"))


def read(path: str, stats: LogStats, opts: ReadOptions) -> Iterator[LogChunk]:
    if not os.path.isfile(path):
        raise LogFormatError(f"{path}: log file not found")
    inst = opts.instance
    mag_types = {"MAG"} | ({f"MAG{inst + 1}"} if inst else set())
    stats.mag_units = "mG"
    stats.accel_units = "m/s2"
    stats.size = os.path.getsize(path)
    params: dict[str, float] = {}
    d_inv, scale, key = np.eye(3), 1.0, None
    acc, gyr = Hold(), Hold()
    out = ChunkBuilder(stats, accel=True, gyro=True)
    seen_imu = False
    names = param_names(inst)
    with open(path, "rb") as fh:
        if fh.read(2) != _HEAD:
            raise LogFormatError(f"{path}: not an ArduPilot DataFlash log (no record header "
                                 "at the start)")
        fh.seek(0)
        for kind, m in records(fh, {"PARM", "IMU", *mag_types}, stats):
            if kind == "PARM":
                params[m["Name"]] = float(m["Value"])
                continue
            if kind == "IMU":
                if m.get("I", 0) != 0:
                    continue
                t = m["TimeUS"] * 1e-6
                acc.set(t, (m["AccX"], m["AccY"], m["AccZ"]))
                gyr.set(t, (m["GyrX"], m["GyrY"], m["GyrZ"]))
                seen_imu = True
                continue
            if kind == "MAG" and m.get("I", 0) != inst:
                continue
            now = tuple(params.get(names[k], 0.0) for k in ("scale", "dia_x", "dia_y", "dia_z",
                                                              "odi_x", "odi_y", "odi_z"))
            if now != key:  # the correction parameters changed: recompute its inverse
                key = now
                d, scale = correction_matrix(params, inst)
                try:
                    d_inv = np.linalg.inv(d)
                except np.linalg.LinAlgError:
                    raise LogFormatError(
                        f"{path}: the logged COMPASS_DIA/ODI parameters of compass {inst} "
                        "make a singular matrix: the raw field cannot be recovered") from None
                if not (math.isfinite(scale) and scale > 0):
                    raise LogFormatError(f"{path}: the logged COMPASS_SCALE of compass {inst} "
                                         f"is {scale!r}: the raw field cannot be recovered")
            t = m["TimeUS"] * 1e-6
            logged = np.array([m["MagX"], m["MagY"], m["MagZ"]], dtype=float)
            mot = np.array([m.get(x, m.get(old, 0.0)) for x, old in _MOTOR_COLUMNS], dtype=float)
            ofs = np.array([m["OfsX"], m["OfsY"], m["OfsZ"]], dtype=float)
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
