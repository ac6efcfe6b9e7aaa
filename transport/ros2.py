"""ROS 2 on rmw_zenoh's wire protocol, without a ROS installation (docs/ros2.md).

What a ROS 2 node running ``rmw_zenoh_cpp`` puts on Zenoh, as read from
ros2/rmw_zenoh (``docs/design.md``; ``liveliness_utils.cpp``, ``attachment_helpers.cpp``,
``rmw_publisher_data.cpp``, ``qos.cpp``):

- data key expression ``<domain_id>/<topic without its leading slash>/<DDS type
  name>/<type hash>``, e.g. ``0/imu/mag/sensor_msgs::msg::dds_::MagneticField_/RIHS01_e80f...``;
- liveliness tokens ``@ros2_lv/<domain_id>/<zid>/<node id>/<entity id>/<NN|MP|MS>/
  <enclave>/<namespace>/<node name>[/<topic>/<DDS type>/<type hash>/<QoS>]`` with
  every ``/`` inside a name replaced by ``%`` (so the empty namespace "/" is ``%``);
- the attachment of every message: Zenoh's serialization of (int64 sequence number
  from 1, int64 source timestamp in ns of the system clock, 16-byte GID), the GID
  being the XXH3-128 hash of the publisher's liveliness token (low 64 bits first,
  both halves little-endian);
- the QoS in the token: ``rel:dur:hist,depth:deadline s,ns:lifespan s,ns:liveliness
  kind,s,ns``, a field left empty where it equals rmw_zenoh's default (reliable,
  volatile, keep last 42, infinite durations, automatic liveliness);
- CDR (little endian) payloads, here through rosbags' serde, never by hand.

Type hashes are REP 2016 ``RIHS01_`` hashes; those of the three types used are the
same in Jazzy, Kilted and Lyrical/Rolling (checked against rosbags' type stores and
zenoh-ros2-sdk's own hash of the upstream .msg files in tests/test_ros2.py).
Humble has no type hashes (its rmw_zenoh writes ``TypeHashNotSupported``) and is
not supported.

Frames (REP 103): ROS body frames are FLU (x forward, y left, z up) and world frames
ENU; ours are FRD and NED (CONVENTIONS.md). A body vector is rotated by
``FRD_FROM_FLU = diag(1, -1, -1)`` (a half turn about x, its own inverse), a
covariance by ``R C R^T``; a heading (clockwise from north) becomes the ENU yaw
(counter-clockwise from east) ``pi/2 - heading``.
"""

from __future__ import annotations

import enum
import functools
import math
import re
from dataclasses import dataclass

import numpy as np
import zenoh
import zenoh.ext

#: Distributions whose rmw_zenoh this module speaks (same type hashes in all three).
SUPPORTED_DISTROS = ("jazzy", "kilted", "lyrical")

MAGNETIC_FIELD = "sensor_msgs/msg/MagneticField"
IMU = "sensor_msgs/msg/Imu"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"

#: REP 2016 type hashes (RIHS01) of the types used, Jazzy onwards.
TYPE_HASHES: dict[str, str] = {
    MAGNETIC_FIELD: "RIHS01_e80f32f56a20486c9923008fc1a1db07bbb273cbbf6a5b3bfa00835ee00e4dff",
    IMU: "RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b",
    DIAGNOSTIC_ARRAY: "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e",
}

ADMIN_SPACE = "@ros2_lv"
#: rmw_zenoh's RMW_GID_STORAGE_SIZE (Jazzy onwards; Humble's was 24).
GID_SIZE = 16
#: Zenoh encoding rmw_zenoh leaves on its samples (it sets none; CDR is implied).
ENCODING = "zenoh/bytes"

#: A variance (rad^2) standing for "not estimated" in a covariance that cannot use
#: REP 145's -1 marker (which would declare the whole quaternion absent): the
#: heading message's roll and pitch. A filter fusing them gives them no weight.
VARIANCE_NOT_ESTIMATED_RAD2 = 1e6

#: Body vector FLU -> FRD and back (a half turn about x: its own inverse).
FRD_FROM_FLU = np.diag([1.0, -1.0, -1.0])

_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class DropReason(enum.StrEnum):
    """Why a ROS 2 message was not used (status counter ``ros2:<reason>``)."""

    BAD_CDR = "bad_cdr"
    WRONG_TYPE_HASH = "wrong_type_hash"
    WRONG_TYPE = "wrong_type"
    NO_ATTACHMENT = "no_attachment"
    BAD_ATTACHMENT = "bad_attachment"


class Ros2Error(ValueError):
    """A ROS 2 name, QoS or message that cannot be used; ``reason`` says which kind
    (None for configuration errors)."""

    def __init__(self, message: str, reason: DropReason | None = None) -> None:
        super().__init__(message)
        self.reason = reason


# ----------------------------------------------------------------------- names
def dds_type_name(ros_type: str) -> str:
    """``sensor_msgs/msg/Imu`` -> ``sensor_msgs::msg::dds_::Imu_`` (what rmw_zenoh keys use)."""
    parts = ros_type.split("/")
    if len(parts) != 3 or not all(_NAME_RE.match(p) for p in parts):
        raise Ros2Error(f"not a ROS 2 type name (package/msg/Name): {ros_type!r}")
    pkg, sub, name = parts
    return f"{pkg}::{sub}::dds_::{name}_"


def normalize_namespace(namespace: str) -> str:
    """ROS namespace, absolute: "" -> "/", "robot1" -> "/robot1"."""
    ns = "/" + namespace.strip("/") if namespace.strip("/") else "/"
    if ns != "/":
        _check_tokens(ns, "namespace")
    return ns


def resolve_topic(namespace: str, topic: str) -> str:
    """Fully qualified topic name: an absolute topic is kept, a relative one is put
    under the namespace ("imu/mag" in "/robot1" -> "/robot1/imu/mag")."""
    if not topic or topic.endswith("/") or "~" in topic or "{" in topic:
        raise Ros2Error(f"not a usable ROS 2 topic name: {topic!r} (no '~', substitutions "
                        "or trailing '/')")
    if topic.startswith("/"):
        fq = topic
    else:
        ns = normalize_namespace(namespace)
        fq = (ns.rstrip("/") + "/" + topic) if ns != "/" else "/" + topic
    _check_tokens(fq, "topic")
    return fq


def _check_tokens(name: str, what: str) -> None:
    tokens = name.strip("/").split("/")
    if not all(_NAME_RE.match(t) for t in tokens):
        raise Ros2Error(f"ROS 2 {what} {name!r}: each part must be letters, digits and '_', "
                        "not starting with a digit, separated by single '/'")


def check_node_name(name: str) -> str:
    if not _NAME_RE.match(name):
        raise Ros2Error(f"ROS 2 node name {name!r}: letters, digits and '_', not starting "
                        "with a digit")
    return name


def mangle(name: str) -> str:
    """A name as one key chunk: every '/' -> '%' (rmw_zenoh's mangle_name)."""
    return name.replace("/", "%")


def topic_key(domain_id: int, fq_topic: str, ros_type: str, type_hash: str | None = None) -> str:
    """The data key expression of a topic; ``type_hash`` None: the type's own hash;
    "*": any hash (a subscription that checks hashes itself)."""
    h = TYPE_HASHES[ros_type] if type_hash is None else type_hash
    return f"{int(domain_id)}/{fq_topic.strip('/')}/{dds_type_name(ros_type)}/{h}"


def hash_of_key(key: str) -> str:
    """The type hash chunk (the last) of a data key expression."""
    return key.rsplit("/", 1)[-1]


# ------------------------------------------------------------------------ QoS
class Reliability(enum.IntEnum):
    RELIABLE = 1
    BEST_EFFORT = 2


class Durability(enum.IntEnum):
    TRANSIENT_LOCAL = 1
    VOLATILE = 2


class History(enum.IntEnum):
    KEEP_LAST = 1
    KEEP_ALL = 2


#: rmw_zenoh's defaults (qos.cpp): the fields equal to them are left empty in tokens.
RMW_ZENOH_DEFAULT_DEPTH = 42


@dataclass(frozen=True)
class QosProfile:
    """The QoS of one endpoint. Deadline, lifespan and liveliness are rmw_zenoh's
    defaults (infinite, automatic): rmw_zenoh does not implement the first two."""

    reliability: Reliability = Reliability.RELIABLE
    durability: Durability = Durability.VOLATILE
    history: History = History.KEEP_LAST
    depth: int = RMW_ZENOH_DEFAULT_DEPTH

    def __post_init__(self) -> None:
        if self.history is History.KEEP_LAST and not 1 <= self.depth <= 100_000:
            raise Ros2Error(f"QoS depth must be in [1, 100000] with keep_last, got {self.depth}")

    def encode(self) -> str:
        """The token form (qos_to_keyexpr of liveliness_utils.cpp)."""
        rel = "" if self.reliability is Reliability.RELIABLE else str(int(self.reliability))
        dur = "" if self.durability is Durability.VOLATILE else str(int(self.durability))
        hist = "" if self.history is History.KEEP_LAST else str(int(self.history))
        depth = "" if self.depth == RMW_ZENOH_DEFAULT_DEPTH else str(self.depth)
        return f"{rel}:{dur}:{hist},{depth}:,:,:,,"

    @staticmethod
    def decode(text: str) -> QosProfile:
        """The inverse of encode (keyexpr_to_qos); Ros2Error when malformed."""
        parts = text.split(":")
        if len(parts) != 6 or parts[2].count(",") != 1:
            raise Ros2Error(f"not an rmw_zenoh QoS string: {text!r}")
        hist, depth = parts[2].split(",")
        try:
            return QosProfile(
                Reliability(int(parts[0])) if parts[0] else Reliability.RELIABLE,
                Durability(int(parts[1])) if parts[1] else Durability.VOLATILE,
                History(int(hist)) if hist else History.KEEP_LAST,
                int(depth) if depth else RMW_ZENOH_DEFAULT_DEPTH,
            )
        except ValueError as exc:
            raise Ros2Error(f"not an rmw_zenoh QoS string: {text!r}: {exc}") from None

    def zenoh_options(self) -> dict:
        """Publisher options as rmw_zenoh maps them (rmw_publisher_data.cpp): reliable ->
        Zenoh reliable, congestion DROP (BLOCK with keep_all); best effort -> best effort."""
        if self.reliability is Reliability.BEST_EFFORT:
            return {"reliability": zenoh.Reliability.BEST_EFFORT,
                    "congestion_control": zenoh.CongestionControl.DROP}
        cc = (zenoh.CongestionControl.BLOCK if self.history is History.KEEP_ALL
              else zenoh.CongestionControl.DROP)
        return {"reliability": zenoh.Reliability.RELIABLE, "congestion_control": cc}


def qos_from_names(reliability: str, depth: int) -> QosProfile:
    """QoS from config words: reliability "reliable" | "best_effort", keep-last depth."""
    try:
        rel = Reliability[reliability.upper()]
    except KeyError:
        raise Ros2Error(f"QoS reliability must be reliable or best_effort, got "
                        f"{reliability!r}") from None
    return QosProfile(rel, Durability.VOLATILE, History.KEEP_LAST, depth)


# ------------------------------------------------------------------ liveliness
class EntityKind(enum.StrEnum):
    NODE = "NN"
    PUBLISHER = "MP"
    SUBSCRIPTION = "MS"


@dataclass(frozen=True)
class NodeInfo:
    """A node: its domain, the Zenoh id of its session, id within the session, names."""

    domain_id: int
    zid: str
    node_id: int
    namespace: str  # absolute ("/" when empty)
    name: str
    enclave: str = "/"

    def token(self) -> str:
        return (f"{ADMIN_SPACE}/{self.domain_id}/{self.zid}/{self.node_id}/{self.node_id}/"
                f"{EntityKind.NODE}/{mangle(self.enclave)}/{mangle(self.namespace)}/"
                f"{mangle(self.name)}")


@dataclass(frozen=True)
class Endpoint:
    """A publisher or subscription of a node on one topic."""

    node: NodeInfo
    entity_id: int
    kind: EntityKind
    topic: str  # fully qualified
    ros_type: str
    qos: QosProfile

    def token(self) -> str:
        n = self.node
        return (f"{ADMIN_SPACE}/{n.domain_id}/{n.zid}/{n.node_id}/{self.entity_id}/"
                f"{self.kind}/{mangle(n.enclave)}/{mangle(n.namespace)}/{mangle(n.name)}/"
                f"{mangle(self.topic)}/{dds_type_name(self.ros_type)}/"
                f"{TYPE_HASHES[self.ros_type]}/{self.qos.encode()}")

    def key(self) -> str:
        return topic_key(self.node.domain_id, self.topic, self.ros_type)

    def gid(self) -> bytes:
        return gid_of(self.token())


def gid_of(token: str) -> bytes:
    """The 16-byte GID rmw_zenoh derives from a liveliness token (XXH3-128, low half
    first, each half little-endian: the memcpy of liveliness_utils.cpp on x86/arm)."""
    import xxhash  # the [ros2] extra; names and QoS above need none of it

    return xxhash.xxh3_128_intdigest(token.encode()).to_bytes(16, "little")


# ------------------------------------------------------------------ attachment
@dataclass(frozen=True)
class Attachment:
    """What every rmw_zenoh message carries besides its CDR payload."""

    sequence_number: int
    source_timestamp_ns: int
    gid: bytes

    def encode(self) -> bytes:
        if len(self.gid) != GID_SIZE:
            raise Ros2Error(f"GID must be {GID_SIZE} bytes, got {len(self.gid)}")
        return zenoh.ext.z_serialize((zenoh.ext.Int64(self.sequence_number),
                                      zenoh.ext.Int64(self.source_timestamp_ns),
                                      bytes(self.gid))).to_bytes()

    @staticmethod
    def decode(data: bytes | None) -> Attachment:
        """Ros2Error (reason NO_ATTACHMENT or BAD_ATTACHMENT) when it is not one."""
        if data is None or len(data) == 0:
            raise Ros2Error("message without the rmw_zenoh attachment", DropReason.NO_ATTACHMENT)
        try:
            seq, ts, gid = zenoh.ext.z_deserialize(
                tuple[zenoh.ext.Int64, zenoh.ext.Int64, bytes], zenoh.ZBytes(data))
        except Exception as exc:  # zenoh.ext.ZDeserializeError and friends
            raise Ros2Error(f"attachment is not (int64, int64, gid): {exc}",
                            DropReason.BAD_ATTACHMENT) from None
        if len(gid) != GID_SIZE:
            raise Ros2Error(f"attachment GID has {len(gid)} bytes, not {GID_SIZE}",
                            DropReason.BAD_ATTACHMENT)
        return Attachment(int(seq), int(ts), bytes(gid))


# ----------------------------------------------------------------------- CDR
@functools.cache
def _store():
    """rosbags' Jazzy type store (imported on first use: the [ros2] extra, 0.25 s)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _type(name: str):
    return _store().types[name]


Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class MagneticFieldMsg:
    """sensor_msgs/MagneticField: stamp (s), frame, field (T, frame of frame_id), 3x3
    covariance row-major (T^2; all zero = unknown)."""

    stamp_s: float
    frame_id: str
    field_t: Vec3
    covariance: tuple[float, ...]


@dataclass(frozen=True)
class ImuMsg:
    """sensor_msgs/Imu: orientation (x, y, z, w), angular velocity (rad/s), linear
    acceleration (m/s^2, specific force), each with its row-major covariance
    (element 0 = -1: that quantity is absent, REP 145)."""

    stamp_s: float
    frame_id: str
    orientation: tuple[float, float, float, float]
    orientation_covariance: tuple[float, ...]
    angular_velocity: Vec3
    angular_velocity_covariance: tuple[float, ...]
    linear_acceleration: Vec3
    linear_acceleration_covariance: tuple[float, ...]


@dataclass(frozen=True)
class DiagnosticStatus:
    """One diagnostic_msgs/DiagnosticStatus (level 0 OK, 1 WARN, 2 ERROR, 3 STALE)."""

    level: int
    name: str
    message: str
    hardware_id: str
    values: tuple[tuple[str, str], ...] = ()


LEVEL_OK, LEVEL_WARN, LEVEL_ERROR, LEVEL_STALE = 0, 1, 2, 3
_ABSENT = np.array([-1.0] + [0.0] * 8)


def _header(stamp_s: float, frame_id: str):
    sec = math.floor(stamp_s)
    nsec = min(int(round((stamp_s - sec) * 1e9)), 999_999_999)
    return _type("std_msgs/msg/Header")(
        stamp=_type("builtin_interfaces/msg/Time")(sec=int(sec), nanosec=nsec),
        frame_id=frame_id)


def _stamp(header) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def _cov(c, what: str) -> np.ndarray:
    a = np.asarray(c, dtype=float).reshape(-1)
    if a.size != 9:
        raise Ros2Error(f"{what} covariance must have 9 elements, got {a.size}")
    return a


def encode_magnetic_field(m: MagneticFieldMsg) -> bytes:
    vec3 = _type("geometry_msgs/msg/Vector3")
    msg = _type(MAGNETIC_FIELD)(
        header=_header(m.stamp_s, m.frame_id),
        magnetic_field=vec3(x=m.field_t[0], y=m.field_t[1], z=m.field_t[2]),
        magnetic_field_covariance=_cov(m.covariance, "magnetic field"))
    return bytes(_store().serialize_cdr(msg, MAGNETIC_FIELD))


def encode_imu(m: ImuMsg) -> bytes:
    q, w, a = m.orientation, m.angular_velocity, m.linear_acceleration
    vec3 = _type("geometry_msgs/msg/Vector3")
    msg = _type(IMU)(
        header=_header(m.stamp_s, m.frame_id),
        orientation=_type("geometry_msgs/msg/Quaternion")(x=q[0], y=q[1], z=q[2], w=q[3]),
        orientation_covariance=_cov(m.orientation_covariance, "orientation"),
        angular_velocity=vec3(x=w[0], y=w[1], z=w[2]),
        angular_velocity_covariance=_cov(m.angular_velocity_covariance, "angular velocity"),
        linear_acceleration=vec3(x=a[0], y=a[1], z=a[2]),
        linear_acceleration_covariance=_cov(m.linear_acceleration_covariance,
                                            "linear acceleration"))
    return bytes(_store().serialize_cdr(msg, IMU))


def encode_diagnostic_array(stamp_s: float, statuses: list[DiagnosticStatus]) -> bytes:
    status, kv = _type("diagnostic_msgs/msg/DiagnosticStatus"), _type(
        "diagnostic_msgs/msg/KeyValue")
    msg = _type(DIAGNOSTIC_ARRAY)(header=_header(stamp_s, ""), status=[
        status(level=s.level, name=s.name, message=s.message, hardware_id=s.hardware_id,
               values=[kv(key=k, value=v) for k, v in s.values])
        for s in statuses])
    return bytes(_store().serialize_cdr(msg, DIAGNOSTIC_ARRAY))


def _deserialize(payload: bytes, ros_type: str):
    from rosbags.serde import SerdeError

    store = _store()
    try:
        return store.deserialize_cdr(payload, ros_type)
    except (SerdeError, ValueError, IndexError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise Ros2Error(f"not a CDR {ros_type}: {exc}", DropReason.BAD_CDR) from None


def _vec(v) -> Vec3:
    return (float(v.x), float(v.y), float(v.z))


def decode_magnetic_field(payload: bytes) -> MagneticFieldMsg:
    msg = _deserialize(payload, MAGNETIC_FIELD)
    return MagneticFieldMsg(_stamp(msg.header), msg.header.frame_id, _vec(msg.magnetic_field),
                            tuple(float(x) for x in msg.magnetic_field_covariance))


def decode_imu(payload: bytes) -> ImuMsg:
    msg = _deserialize(payload, IMU)
    q = msg.orientation
    return ImuMsg(_stamp(msg.header), msg.header.frame_id,
                  (float(q.x), float(q.y), float(q.z), float(q.w)),
                  tuple(float(x) for x in msg.orientation_covariance),
                  _vec(msg.angular_velocity),
                  tuple(float(x) for x in msg.angular_velocity_covariance),
                  _vec(msg.linear_acceleration),
                  tuple(float(x) for x in msg.linear_acceleration_covariance))


def decode_diagnostic_array(payload: bytes) -> tuple[float, list[DiagnosticStatus]]:
    msg = _deserialize(payload, DIAGNOSTIC_ARRAY)
    out = []
    for s in msg.status:
        out.append(DiagnosticStatus(int(s.level), s.name, s.message, s.hardware_id,
                                    tuple((kv.key, kv.value) for kv in s.values)))
    return _stamp(msg.header), out


# --------------------------------------------------------------------- frames
def frd_from_flu(v) -> Vec3:
    """A body vector (field, specific force, rate) from ROS FLU to our FRD."""
    return (float(v[0]), -float(v[1]), -float(v[2]))


def flu_from_frd(v) -> Vec3:
    """A body vector from FRD to FLU (the same half turn about x)."""
    return (float(v[0]), -float(v[1]), -float(v[2]))


def covariance_flu_from_frd(cov) -> np.ndarray:
    """A 3x3 covariance of an FRD vector, as that of the FLU vector: R C R^T."""
    c = np.asarray(cov, dtype=float).reshape(3, 3)
    return FRD_FROM_FLU @ c @ FRD_FROM_FLU.T


def yaw_enu_from_heading(heading_deg: float) -> float:
    """ENU yaw (rad, counter-clockwise from east, in (-pi, pi]) of a heading
    (deg, clockwise from north): pi/2 - heading."""
    yaw = math.radians(90.0 - heading_deg)
    return math.atan2(math.sin(yaw), math.cos(yaw))


def heading_from_yaw_enu(yaw_rad: float) -> float:
    """The inverse: heading in [0, 360) deg."""
    return (90.0 - math.degrees(yaw_rad)) % 360.0


def quaternion_from_yaw(yaw_rad: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of the rotation by yaw about the ENU z (up) axis."""
    return (0.0, 0.0, math.sin(yaw_rad / 2.0), math.cos(yaw_rad / 2.0))


def yaw_from_quaternion(q) -> float:
    """The yaw (rad) of a quaternion (x, y, z, w): ZYX Euler yaw."""
    x, y, z, w = (float(c) for c in q)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def heading_orientation_covariance(uncertainty_deg: float | None) -> tuple[float, ...]:
    """Row-major covariance (rad^2) of the heading message's orientation: roll and
    pitch not estimated, yaw variance from the heading's 1-sigma. An unknown sigma is
    published as not estimated too: a variance of 0 would tell a fusion stack the
    heading is exact."""
    yaw_var = (VARIANCE_NOT_ESTIMATED_RAD2 if uncertainty_deg is None
               else math.radians(uncertainty_deg) ** 2)
    c = np.zeros((3, 3))
    c[0, 0] = c[1, 1] = VARIANCE_NOT_ESTIMATED_RAD2
    c[2, 2] = yaw_var
    return tuple(c.reshape(-1))


#: Row-major covariance marking an Imu quantity as absent (REP 145: element 0 = -1).
ABSENT_COVARIANCE: tuple[float, ...] = tuple(_ABSENT)
