"""ROS 2 bags (``.mcap``, ``.db3``) through rosbags (docs/readers.md).

``sensor_msgs/msg/MagneticField`` is the magnetometer (tesla: converted to uT by
the shared stage), ``sensor_msgs/msg/Imu`` gives the accelerometer
(``linear_acceleration``, m/s^2 specific force) and gyro (``angular_velocity``,
rad/s), held and paired with each field message. ROS frames follow REP 103 (body
FLU: x forward, y left, z up); ours is FRD, so y and z change sign (then
``--mount`` applies on top, for a sensor frame that is not the body's).
Time is the message header stamp (the bag's receive time when the stamp is 0).

``--topic MAG`` chooses the MagneticField topic (needed when there are several),
``--topic MAG,IMU`` the Imu topic too; otherwise the Imu topic is the only one, or
the one in the magnetometer's namespace.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from magsphere.csvlog import LogChunk, LogFormatError, LogStats
from magsphere.readers._build import ChunkBuilder, Hold

if TYPE_CHECKING:
    from magsphere.readers import ReadOptions

MAG_TYPE = "sensor_msgs/msg/MagneticField"
IMU_TYPE = "sensor_msgs/msg/Imu"


def _flu_to_frd(v) -> tuple[float, float, float]:
    return (float(v.x), -float(v.y), -float(v.z))


def _stamp(msg, bag_ns: int) -> float:
    st = msg.header.stamp
    ns = int(st.sec) * 1_000_000_000 + int(st.nanosec)
    return (ns if ns else bag_ns) * 1e-9


def _bag_path(path: str) -> Path:
    """A bag directory (with metadata.yaml) when the file sits in one, else the file."""
    p = Path(path)
    if p.is_file() and (p.parent / "metadata.yaml").is_file():
        return p.parent
    return p


def read(path: str, stats: LogStats, opts: ReadOptions) -> Iterator[LogChunk]:
    if not os.path.exists(path):
        raise LogFormatError(f"{path}: log file not found")
    want_mag, _, want_imu = (opts.topic or "").partition(",")
    try:
        reader = AnyReader([_bag_path(path)],
                           default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:  # rosbags raises its own errors for unreadable bags
        raise LogFormatError(f"{path}: cannot read the bag: {exc}") from None
    try:
        mags = [c for c in reader.connections if c.msgtype == MAG_TYPE]
        imus = [c for c in reader.connections if c.msgtype == IMU_TYPE]
        topics = sorted({c.topic for c in mags})
        if want_mag:
            mags = [c for c in mags if c.topic == want_mag]
            if not mags:
                raise LogFormatError(f"{path}: no {MAG_TYPE} topic {want_mag!r}; the bag has "
                                     f"{', '.join(topics) or 'none'}")
        elif len(topics) > 1:
            raise LogFormatError(f"{path}: several {MAG_TYPE} topics ({', '.join(topics)}): "
                                 "choose one with --topic")
        elif not topics:
            raise LogFormatError(f"{path}: no {MAG_TYPE} topic in the bag")
        mag_topic = mags[0].topic
        imu_topics = sorted({c.topic for c in imus})
        if want_imu:
            imus = [c for c in imus if c.topic == want_imu]
            if not imus:
                raise LogFormatError(f"{path}: no {IMU_TYPE} topic {want_imu!r}")
        elif len(imu_topics) > 1:
            ns = mag_topic.rsplit("/", 1)[0]
            near = [t for t in imu_topics if t.rsplit("/", 1)[0] == ns]
            if len(near) == 1:
                imus = [c for c in imus if c.topic == near[0]]
            else:
                stats.notes.append(f"several {IMU_TYPE} topics ({', '.join(imu_topics)}): none "
                                   "used; give --topic MAG,IMU")
                imus = []
        stats.mag_units = "T"
        stats.accel_units = "m/s2"
        stats.size = sum(c.msgcount for c in mags + imus)
        stats.has_accel = stats.has_gyro = bool(imus)
        acc, gyr = Hold(), Hold()
        out = ChunkBuilder(stats, accel=bool(imus), gyro=bool(imus))
        mag_ids = {id(c) for c in mags}
        messages = reader.messages(connections=mags + imus)
        reasons = stats.skipped_by_reason
        while True:
            try:
                conn, bag_ns, raw = next(messages)
            except StopIteration:
                break
            except Exception as exc:  # rosbags raises its own types for a corrupt bag
                raise LogFormatError(f"{path}: unreadable bag after message "
                                     f"{stats.position}: {exc}") from None
            stats.position += 1
            try:
                msg = reader.deserialize(raw, conn.msgtype)
                t = _stamp(msg, bag_ns)
            except Exception:  # a corrupt message: counted and skipped, never used
                reasons["bad_message"] = reasons.get("bad_message", 0) + 1
                continue
            if id(conn) in mag_ids:
                chunk = out.add(t, _flu_to_frd(msg.magnetic_field), acc.at(t), gyr.at(t))
                if chunk is not None:
                    yield chunk
            else:
                acc.set(t, _flu_to_frd(msg.linear_acceleration))
                gyr.set(t, _flu_to_frd(msg.angular_velocity))
        chunk = out.take()
        if chunk is not None:
            yield chunk
    finally:
        reader.close()
    if stats.rows_used == 0:
        raise LogFormatError(f"{path}: no usable {MAG_TYPE} messages on {mag_topic}")
