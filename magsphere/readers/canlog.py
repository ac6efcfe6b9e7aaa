"""CAN logs (candump ``.log``, ``.asc``, ``.blf``) through the DBC (docs/readers.md).

Frames are read with python-can's log readers and decoded by
:class:`magsphere.transport.can_io.CanCodec` (configs/magsphere.dbc), as the
service decodes a live bus: MagRaw is the magnetometer (in the unit of the DBC's
``mx`` signal: "raw" in the shipped DBC, so ``--units`` says what it is),
AccelRaw (m/s^2) and GyroRaw (rad/s) are held and paired with each MagRaw frame.
Frames of other ids and undecodable frames are counted by reason.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

from magsphere.csvlog import LogChunk, LogFormatError, LogStats
from magsphere.online.types import AccelSample, GyroSample, MagSample
from magsphere.readers._build import ChunkBuilder, Hold
from magsphere.readers.units import MAG_UNITS
from magsphere.transport.can_io import CanCodec, DbcError, samples_from_log

if TYPE_CHECKING:
    from magsphere.readers import ReadOptions


def read(path: str, stats: LogStats, opts: ReadOptions) -> Iterator[LogChunk]:
    if opts.instance != 0:
        raise LogFormatError("--instance: the DBC's MagRaw frame has one sensor (instance 0)")
    try:
        codec = CanCodec()
    except DbcError as exc:
        raise LogFormatError(str(exc)) from None
    unit = codec.db.get_message_by_name("MagRaw").get_signal_by_name("mx").unit or "raw"
    stats.mag_units = unit if unit in MAG_UNITS else "raw"
    stats.accel_units = "m/s2"
    acc, gyr = Hold(), Hold()
    out = ChunkBuilder(stats, accel=True, gyro=True)
    seen_acc = seen_gyr = False
    reasons = stats.skipped_by_reason
    try:
        records = samples_from_log(path, codec)
        for t, sample, why in records:
            stats.position += 1
            if sample is None:
                key = "can_" + (why or "frame").split(":")[0].replace(" ", "_")
                reasons[key] = reasons.get(key, 0) + 1
                continue
            if isinstance(sample, AccelSample):
                acc.set(t, sample.accel)
                seen_acc = True
            elif isinstance(sample, GyroSample):
                gyr.set(t, sample.gyro)
                seen_gyr = True
            elif isinstance(sample, MagSample):
                chunk = out.add(t, sample.field, acc.at(t), gyr.at(t))
                if chunk is not None:
                    stats.has_accel, stats.has_gyro = seen_acc, seen_gyr
                    yield _strip(chunk, seen_acc, seen_gyr)
    except FileNotFoundError:
        raise LogFormatError(f"{path}: log file not found") from None
    except ValueError as exc:
        raise LogFormatError(str(exc)) from None
    stats.has_accel, stats.has_gyro = seen_acc, seen_gyr
    chunk = out.take()
    if chunk is not None:
        yield _strip(chunk, seen_acc, seen_gyr)
    if stats.rows_used == 0:
        raise LogFormatError(f"{path}: no MagRaw frames in the CAN log")


def _strip(c: LogChunk, accel: bool, gyro: bool) -> LogChunk:
    return LogChunk(c.t_s, c.raw, c.accel if accel else None, c.gyro if gyro else None)
