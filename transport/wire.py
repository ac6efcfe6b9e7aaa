"""Payload formats of the service: binary frames and JSON (CONVENTIONS.md "Service contract").

Every payload the service reads or writes goes through this module. It has two
forms for each sample kind:

- a compact little-endian **binary frame**, versioned: a 4-byte header (magic
  ``b"MS"``, version, kind) followed by a fixed-size body. Zenoh carries it with
  the encoding ``zenoh/bytes;<schema>`` (see :func:`binary_encoding`);
- the **JSON** objects fixed by CONVENTIONS.md (encoding ``application/json``).

Decoders are the trust boundary: whatever the bytes, they either return a valid
:mod:`online.types` value or raise :class:`WireError` (a ValueError) whose message
says what is wrong. Sizes are bounded before anything is parsed, nothing is
evaluated or unpickled, NaN and infinity are refused wherever a value is used.
Encoders validate too, so a value that could not be decoded is never sent.

The byte layouts, JSON forms and rules are documented in ``docs/wire.md``.
"""

from __future__ import annotations

import enum
import json
import math
import numbers
import operator
import struct
from typing import Any

import orjson
from magsphere.online.record import FORMAT as CALIBRATION_FORMAT
from magsphere.online.record import from_record, to_record
from magsphere.online.types import (
    AccelSample,
    Calibration,
    GyroSample,
    HeadingOutput,
    InvalidSample,
    MagSample,
)

__all__ = [
    "CALIBRATION_FORMAT", "ENCODING_BINARY", "ENCODING_JSON", "FLAG_FIELD_VALID",
    "FLAG_DISTURBED", "FLAG_HEADING_VALID", "FLAG_LEVEL_ASSUMED", "FLAG_TRUE_HEADING_VALID",
    "FLAG_UNCERTAINTY_VALID", "FRAME_SIZES", "HEADING_VERSION", "STATE_CODES", "UNITS_CODES",
    "UNITS_OTHER",
    "KIND_ACCEL",
    "KIND_GYRO", "KIND_HEADING", "KIND_MAG", "MAGIC", "MAX_PAYLOAD", "SCHEMA_ACCEL",
    "SCHEMA_GYRO", "SCHEMA_HEADING", "SCHEMA_MAG", "SUPPORTED_VERSIONS", "WIRE_VERSION",
    "WireError", "WireReason", "accel_from_json", "accel_to_json", "binary_encoding",
    "calibration_from_json",
    "calibration_to_json", "decode_accel", "decode_accel_payload", "decode_any", "decode_gyro",
    "decode_gyro_payload", "decode_heading", "decode_heading_payload", "decode_mag",
    "decode_mag_payload", "decode_payload", "encode_accel", "encode_gyro", "encode_heading",
    "encode_mag", "encode_payload", "gyro_from_json", "gyro_to_json", "heading_from_json",
    "heading_to_json", "mag_from_json", "mag_to_json", "status_from_json", "status_to_json",
]


class WireReason(enum.Enum):
    """Why a payload cannot be decoded (or a value encoded): the code a
    :class:`WireError` carries, set where the fault is found. The service counts a
    dropped frame as ``bad_<kind>_frame:<reason.value>``."""

    TOO_LARGE = "too_large"        # over MAX_PAYLOAD, refused before parsing
    WRONG_SIZE = "wrong_size"      # a binary frame shorter or longer than its kind's size
    BAD_VERSION = "bad_version"    # a wire version this build does not read
    BAD_FORMAT = "bad_format"      # neither a binary frame (bad magic) nor JSON
    WRONG_KIND = "wrong_kind"      # a frame of another kind (an accel frame on the raw key)
    NOT_FINITE = "not_finite"      # NaN, infinity or a number out of range
    MISSING_KEY = "missing_key"    # a JSON key of the contract is absent
    BAD_JSON = "bad_json"          # not UTF-8, not JSON, duplicate key, not an object
    BAD_VALUE = "bad_value"        # a value of the wrong type, length or range
    CANNOT_ENCODE = "cannot_encode"  # encoder side: a value that has no wire form
    INVALID = "invalid"            # anything else (an unknown payload kind asked for)


class WireError(ValueError):
    """A payload that cannot be decoded (or a value that cannot be encoded).

    ``reason`` (a :class:`WireReason`) says why, for counting; the message says
    what was wrong, for people. Decisions use the reason, never the message.
    """

    def __init__(self, message: str, *, reason: WireReason = WireReason.INVALID) -> None:
        super().__init__(message)
        self.reason = reason


# ---------------------------------------------------------------------------
# constants

WIRE_VERSION = 1
#: The version of the heading frames written (2: the FLAG_DISTURBED bit; the raw,
#: accel and gyro frames stay at WIRE_VERSION). Version 1 heading frames are read.
HEADING_VERSION = 2
SUPPORTED_VERSIONS: tuple[int, ...] = (1, 2)
#: Versions read per frame kind (the others refused with BAD_VERSION).
_KIND_VERSIONS = {1: (1,), 2: (1,), 3: (1,), 4: (1, 2)}
MAGIC = b"MS"
MAX_PAYLOAD = 64 * 1024  # bytes; larger payloads are refused before parsing

KIND_MAG = 1
KIND_ACCEL = 2
KIND_GYRO = 3
KIND_HEADING = 4
_KIND_NAMES = {KIND_MAG: "mag", KIND_ACCEL: "accel", KIND_GYRO: "gyro", KIND_HEADING: "heading"}
_KIND_BY_NAME = {v: k for k, v in _KIND_NAMES.items()}

ENCODING_JSON = "application/json"
ENCODING_BINARY = "zenoh/bytes"
SCHEMA_MAG = "magsphere.mag/1"
SCHEMA_ACCEL = "magsphere.accel/1"
SCHEMA_GYRO = "magsphere.gyro/1"
SCHEMA_HEADING = "magsphere.heading/2"
_SCHEMAS = {
    KIND_MAG: SCHEMA_MAG, KIND_ACCEL: SCHEMA_ACCEL, KIND_GYRO: SCHEMA_GYRO,
    KIND_HEADING: SCHEMA_HEADING,
}
_JSON_PREFIXES = ("application/json", "text/json")
_BINARY_PREFIXES = ("zenoh/bytes", "application/octet-stream")

# heading frame flags
FLAG_HEADING_VALID = 0x01
FLAG_TRUE_HEADING_VALID = 0x02
FLAG_FIELD_VALID = 0x04
FLAG_LEVEL_ASSUMED = 0x08
FLAG_UNCERTAINTY_VALID = 0x10
#: Heading frame version 2: the sample is flagged disturbed (``HeadingOutput.disturbed``).
FLAG_DISTURBED = 0x20
_FLAGS_RESERVED = 0xE0  # version 1 heading frames
_FLAGS_RESERVED_V2 = 0xC0

STATE_CODES = {"collecting": 0, "converging": 1, "accepted": 2, "rejected": 3}
_STATE_NAMES = {v: k for k, v in STATE_CODES.items()}
UNITS_CODES = {"raw": 0, "uT": 1, "nT": 2, "G": 3, "mG": 4}
UNITS_OTHER = 255
_UNITS_ALIASES = {"\u00b5T": 1, "\u03bcT": 1}  # micro sign and Greek mu: written as "uT"
_UNITS_NAMES = {**{v: k for k, v in UNITS_CODES.items()}, UNITS_OTHER: "other"}

_UINT32_MAX = 0xFFFFFFFF
_UINT16_MAX = 0xFFFF

_HEADER = struct.Struct("<2sBB")  # magic, version, kind
_VEC_BODY = struct.Struct("<dIHfff")  # t_s, seq, sensor_id, x, y, z
_HEADING_BODY = struct.Struct("<dIBBffffffB")  # t_s, seq, flags, state, h, th, u, cx, cy, cz, units
_F32 = struct.Struct("<f")

FRAME_SIZES = {
    KIND_MAG: _HEADER.size + _VEC_BODY.size,
    KIND_ACCEL: _HEADER.size + _VEC_BODY.size,
    KIND_GYRO: _HEADER.size + _VEC_BODY.size,
    KIND_HEADING: _HEADER.size + _HEADING_BODY.size,
}

# sample kinds with a 3-vector: class, attribute (= JSON key), unit word for messages
_VEC_KINDS: dict[int, tuple[type, str]] = {
    KIND_MAG: (MagSample, "field"),
    KIND_ACCEL: (AccelSample, "accel"),
    KIND_GYRO: (GyroSample, "gyro"),
}
_AXES = "xyz"


# ---------------------------------------------------------------------------
# small helpers


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _json_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return f"boolean {'true' if value else 'false'}"
    if isinstance(value, (int, float)):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        return "array"
    if isinstance(value, dict):
        return "object"
    return type(value).__name__


def _payload_bytes(data: Any, ctx: str) -> bytes:
    """Bytes of a binary payload, size-checked before anything is copied or parsed."""
    if isinstance(data, memoryview):
        if data.nbytes > MAX_PAYLOAD:
            raise WireError(
                f"{ctx}: payload too large: {data.nbytes} bytes > {MAX_PAYLOAD}",
                reason=WireReason.TOO_LARGE,
            )
        return data.tobytes()
    if isinstance(data, (bytes, bytearray)):
        if len(data) > MAX_PAYLOAD:
            raise WireError(
                f"{ctx}: payload too large: {len(data)} bytes > {MAX_PAYLOAD}",
                reason=WireReason.TOO_LARGE,
            )
        return bytes(data)
    raise WireError(
        f"{ctx}: payload must be bytes, got {type(data).__name__}",
        reason=WireReason.BAD_VALUE,
    )


def _kind_code(kind: Any) -> int:
    if isinstance(kind, str) and kind in _KIND_BY_NAME:
        return _KIND_BY_NAME[kind]
    if isinstance(kind, int) and not isinstance(kind, bool) and kind in _KIND_NAMES:
        return kind
    raise WireError(
        f"unknown payload kind {_short(kind)} (known: {', '.join(_KIND_BY_NAME)})",
        reason=WireReason.INVALID,
    )


def binary_encoding(kind: int | str) -> str:
    """Zenoh encoding string of a binary frame, e.g. ``zenoh/bytes;magsphere.mag/1``."""
    return f"{ENCODING_BINARY};{_SCHEMAS[_kind_code(kind)]}"


# --- encoder-side value checks (values come from our own dataclasses) ---


def _enc_float(value: Any, ctx: str, name: str) -> float:
    if isinstance(value, (bool, str, bytes)) or value is None:
        raise WireError(
            f"{ctx}: {name} must be a number, got {_short(value)}",
            reason=WireReason.BAD_VALUE,
        )
    try:
        f = float(value)
    except (TypeError, ValueError, OverflowError):
        raise WireError(
            f"{ctx}: {name} must be a number, got {_short(value)}",
            reason=WireReason.BAD_VALUE,
        ) from None
    if not math.isfinite(f):
        raise WireError(
            f"{ctx}: {name} is not finite: out of range ({f!r})",
            reason=WireReason.NOT_FINITE,
        )
    return f


def _enc_f32(value: Any, ctx: str, name: str) -> float:
    f = _enc_float(value, ctx, name)
    try:
        _F32.pack(f)
    except (OverflowError, struct.error):
        raise WireError(
            f"{ctx}: {name} = {f!r} is out of float32 range",
            reason=WireReason.CANNOT_ENCODE,
        ) from None
    return f


def _enc_uint(value: Any, ctx: str, name: str, limit: int) -> int:
    if isinstance(value, bool):
        raise WireError(
            f"{ctx}: {name} must be an integer, got {value!r}",
            reason=WireReason.BAD_VALUE,
        )
    try:
        n = operator.index(value)
    except TypeError:
        raise WireError(
            f"{ctx}: {name} must be an integer, got {_short(value)}",
            reason=WireReason.BAD_VALUE,
        ) from None
    if not 0 <= n <= limit:
        raise WireError(
            f"{ctx}: {name} must be in 0..{limit}, got {n}",
            reason=WireReason.BAD_VALUE,
        )
    return n


def _enc_state(value: Any, ctx: str) -> str:
    if isinstance(value, enum.Enum):
        value = value.value
    if not isinstance(value, str) or value not in STATE_CODES:
        raise WireError(
            f"{ctx}: state must be one of {', '.join(STATE_CODES)}, got {_short(value)}",
            reason=WireReason.BAD_VALUE,
        )
    return str.__str__(value)


def _enc_units(value: Any, ctx: str) -> str:
    if isinstance(value, enum.Enum):
        value = value.value
    if not isinstance(value, str) or not value:
        raise WireError(
            f"{ctx}: units must be a non-empty string, got {_short(value)}",
            reason=WireReason.BAD_VALUE,
        )
    return _text(str.__str__(value))


def _text(value: str) -> str:
    """``value`` as Unicode text: a lone surrogate (from a non-UTF-8 command line or
    file) is written as its visible escape ``\\udXXX`` rather than failing the
    output it labels."""
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        return value.encode("utf-8", "backslashreplace").decode("ascii", "backslashreplace")
    return value


def _enc_vec(value: Any, ctx: str, name: str, f32: bool) -> tuple[float, float, float]:
    try:
        items = list(value)
    except TypeError:
        raise WireError(
            f"{ctx}: {name} must be 3 numbers, got {_short(value)}",
            reason=WireReason.BAD_VALUE,
        ) from None
    if len(items) != 3:
        raise WireError(
            f"{ctx}: {name} must be 3 numbers, got {len(items)}",
            reason=WireReason.BAD_VALUE,
        )
    check = _enc_f32 if f32 else _enc_float
    x, y, z = (check(v, ctx, f"{name}[{i}]") for i, v in enumerate(items))
    return (x, y, z)


def _enc_opt(value: Any, ctx: str, name: str, f32: bool) -> float | None:
    if value is None:
        return None
    return (_enc_f32 if f32 else _enc_float)(value, ctx, name)


def _check_type(obj: Any, cls: type, ctx: str) -> None:
    if not isinstance(obj, cls):
        raise WireError(
            f"{ctx}: expected {cls.__name__}, got {type(obj).__name__}",
            reason=WireReason.CANNOT_ENCODE,
        )


# ---------------------------------------------------------------------------
# binary frames


def _frame(data: Any, kind: int | None) -> tuple[bytes, int]:
    """Check size, magic, version, kind and exact length; return (bytes, kind)."""
    ctx = f"{_KIND_NAMES[kind]} frame" if kind is not None else "frame"
    b = _payload_bytes(data, ctx)
    if len(b) < _HEADER.size:
        raise WireError(
            f"{ctx}: too short: {len(b)} bytes, the header alone is {_HEADER.size}",
            reason=WireReason.WRONG_SIZE,
        )
    magic, version, got = _HEADER.unpack_from(b)
    if magic != MAGIC:
        raise WireError(
            f"{ctx}: bad magic {magic!r}, expected {MAGIC!r}",
            reason=WireReason.BAD_FORMAT,
        )
    if version not in SUPPORTED_VERSIONS:
        supported = ", ".join(str(v) for v in SUPPORTED_VERSIONS)
        raise WireError(
            f"{ctx}: unsupported wire version {version} (supported versions: {supported})",
            reason=WireReason.BAD_VERSION,
        )
    if got not in _KIND_NAMES:
        known = ", ".join(f"{k} {n}" for k, n in _KIND_NAMES.items())
        raise WireError(
            f"{ctx}: unknown frame kind {got} (known: {known})",
            reason=WireReason.WRONG_KIND,
        )
    if version not in _KIND_VERSIONS[got]:
        supported = ", ".join(str(v) for v in _KIND_VERSIONS[got])
        raise WireError(
            f"{ctx}: unsupported wire version {version} for a {_KIND_NAMES[got]} frame "
            f"(supported versions: {supported})",
            reason=WireReason.BAD_VERSION,
        )
    if kind is not None and got != kind:
        raise WireError(
            f"{ctx}: wrong kind: expected {kind} ({_KIND_NAMES[kind]}), "
            f"got {got} ({_KIND_NAMES[got]})",
            reason=WireReason.WRONG_KIND,
        )
    size = FRAME_SIZES[got]
    if len(b) != size:
        raise WireError(
            f"{_KIND_NAMES[got]} frame: wrong size: must be exactly {size} bytes, got {len(b)}",
            reason=WireReason.WRONG_SIZE,
        )
    return b, got


def _dec_finite(value: float, ctx: str, name: str) -> float:
    if not math.isfinite(value):
        raise WireError(f"{ctx}: {name} is not finite ({value!r})", reason=WireReason.NOT_FINITE)
    return value


def _encode_vec(kind: int, sample: Any) -> bytes:
    cls, attr = _VEC_KINDS[kind]
    ctx = f"encode_{_KIND_NAMES[kind]}"
    _check_type(sample, cls, ctx)
    t = _enc_float(sample.t_s, ctx, "t_s")
    seq = _enc_uint(sample.seq, ctx, "seq", _UINT32_MAX)
    sid = _enc_uint(sample.sensor_id, ctx, "sensor_id", _UINT16_MAX)
    x, y, z = _enc_vec(getattr(sample, attr), ctx, attr, f32=True)
    return _HEADER.pack(MAGIC, WIRE_VERSION, kind) + _VEC_BODY.pack(t, seq, sid, x, y, z)


_VEC_FRAME = struct.Struct("<2sBBdIHfff")  # header + vector body, in one unpack
_VEC_HEADS = {  # kind -> (magic, version, kind) of a current-version frame
    k: (MAGIC, WIRE_VERSION, k) for k in (KIND_MAG, KIND_ACCEL, KIND_GYRO)
}


def _decode_vec_fast(kind: int, data: Any) -> Any:
    """The common case of a binary vector frame (bytes, exact size, current version,
    finite values) in one unpack, or None: the strict path then decodes it or words
    the error."""
    if type(data) is not bytes or len(data) != _VEC_FRAME.size:
        return None
    magic, version, got, t, seq, sid, x, y, z = _VEC_FRAME.unpack(data)
    if (magic, version, got) != _VEC_HEADS[kind] or not (
        math.isfinite(t) and math.isfinite(x) and math.isfinite(y) and math.isfinite(z)
    ):
        return None
    cls = _VEC_KINDS[kind][0]
    try:
        return cls(t, seq, (x, y, z), sid)
    except InvalidSample:
        return None


def _decode_vec(kind: int, b: bytes) -> Any:
    cls, attr = _VEC_KINDS[kind]
    ctx = f"{_KIND_NAMES[kind]} frame"
    t, seq, sid, x, y, z = _VEC_BODY.unpack_from(b, _HEADER.size)
    _dec_finite(t, ctx, "t_s")
    for axis, v in zip(_AXES, (x, y, z), strict=True):
        _dec_finite(v, ctx, f"{attr}.{axis}")
    try:
        return cls(t, seq, (x, y, z), sid)
    except InvalidSample as exc:  # not reachable after the checks above; kept as a guard
        raise WireError(f"{ctx}: {exc}", reason=WireReason.BAD_VALUE) from None


def encode_mag(sample: MagSample) -> bytes:
    """Binary frame (30 bytes) of a raw magnetometer sample."""
    return _encode_vec(KIND_MAG, sample)


def encode_accel(sample: AccelSample) -> bytes:
    """Binary frame (30 bytes) of an accelerometer sample (m/s^2)."""
    return _encode_vec(KIND_ACCEL, sample)


def encode_gyro(sample: GyroSample) -> bytes:
    """Binary frame (30 bytes) of a gyroscope sample (rad/s)."""
    return _encode_vec(KIND_GYRO, sample)


def _decode_vec_frame(kind: int, data: Any) -> Any:
    fast = _decode_vec_fast(kind, data)
    return fast if fast is not None else _decode_vec(kind, _frame(data, kind)[0])


def decode_mag(data: bytes) -> MagSample:
    """MagSample from a binary frame; WireError if it is not a valid mag frame."""
    return _decode_vec_frame(KIND_MAG, data)


def decode_accel(data: bytes) -> AccelSample:
    """AccelSample from a binary frame; WireError if it is not a valid accel frame."""
    return _decode_vec_frame(KIND_ACCEL, data)


def decode_gyro(data: bytes) -> GyroSample:
    """GyroSample from a binary frame; WireError if it is not a valid gyro frame."""
    return _decode_vec_frame(KIND_GYRO, data)


def _units_code(units: str) -> int:
    if units in UNITS_CODES:
        return UNITS_CODES[units]
    return _UNITS_ALIASES.get(units, UNITS_OTHER)


_HEADING_FRAME = struct.Struct("<2sBBdIBBffffffB")  # header + heading body, one pack


def _encode_heading_fast(out: HeadingOutput) -> bytes | None:
    """The common case of :func:`encode_heading` in one pack, or None (strict path)."""
    units = UNITS_CODES.get(out.units) if _heading_fast_ok(out) else None
    if units is None:
        return None
    h, th, u, f = out.heading_deg, out.true_heading_deg, out.uncertainty_deg, out.field
    flags = ((0 if h is None else FLAG_HEADING_VALID)
             | (0 if th is None else FLAG_TRUE_HEADING_VALID)
             | (0 if u is None else FLAG_UNCERTAINTY_VALID)
             | (0 if f is None else FLAG_FIELD_VALID)
             | (FLAG_LEVEL_ASSUMED if out.level_assumed else 0)
             | (FLAG_DISTURBED if out.disturbed else 0))
    nan = math.nan
    cx, cy, cz = (nan, nan, nan) if f is None else f
    try:
        return _HEADING_FRAME.pack(MAGIC, HEADING_VERSION, KIND_HEADING, out.t_s, out.seq, flags,
                                   STATE_CODES[out.state], nan if h is None else h,
                                   nan if th is None else th, nan if u is None else u,
                                   cx, cy, cz, units)
    except (OverflowError, struct.error):  # beyond float32: the strict path says which
        return None


def encode_heading(out: HeadingOutput) -> bytes:
    """Binary frame (43 bytes, version HEADING_VERSION) of a heading output. Absent
    values are written as NaN with their valid flag clear; units other than
    raw/uT/nT/G/mG become code 255; ``disturbed`` is FLAG_DISTURBED. The field
    covariance has no binary form (JSON ``mag/compensated`` carries it)."""
    fast = _encode_heading_fast(out)
    return fast if fast is not None else _encode_heading_strict(out)


def _encode_heading_strict(out: HeadingOutput) -> bytes:
    ctx = "encode_heading"
    _check_type(out, HeadingOutput, ctx)
    t = _enc_float(out.t_s, ctx, "t_s")
    seq = _enc_uint(out.seq, ctx, "seq", _UINT32_MAX)
    state = _enc_state(out.state, ctx)
    units = _enc_units(out.units, ctx)
    heading = _enc_opt(out.heading_deg, ctx, "heading_deg", f32=True)
    true_heading = _enc_opt(out.true_heading_deg, ctx, "true_heading_deg", f32=True)
    unc = _enc_opt(out.uncertainty_deg, ctx, "uncertainty_deg", f32=True)
    fld = None if out.field is None else _enc_vec(out.field, ctx, "field", f32=True)
    flags = 0
    if heading is not None:
        flags |= FLAG_HEADING_VALID
    if true_heading is not None:
        flags |= FLAG_TRUE_HEADING_VALID
    if fld is not None:
        flags |= FLAG_FIELD_VALID
    if bool(out.level_assumed):
        flags |= FLAG_LEVEL_ASSUMED
    if unc is not None:
        flags |= FLAG_UNCERTAINTY_VALID
    if bool(out.disturbed):
        flags |= FLAG_DISTURBED
    nan = math.nan
    cx, cy, cz = fld if fld is not None else (nan, nan, nan)
    body = _HEADING_BODY.pack(
        t, seq, flags, STATE_CODES[state],
        nan if heading is None else heading,
        nan if true_heading is None else true_heading,
        nan if unc is None else unc,
        cx, cy, cz, _units_code(units),
    )
    return _HEADER.pack(MAGIC, HEADING_VERSION, KIND_HEADING) + body


def _decode_heading_body(b: bytes) -> HeadingOutput:
    ctx = "heading frame"
    t, seq, flags, state, h, th, unc, cx, cy, cz, units = _HEADING_BODY.unpack_from(
        b, _HEADER.size
    )
    # a version 1 frame has no disturbed bit: its bit 5 is reserved
    if flags & (_FLAGS_RESERVED if b[2] == 1 else _FLAGS_RESERVED_V2):
        raise WireError(
            f"{ctx}: reserved flag bits set (flags = 0x{flags:02x})",
            reason=WireReason.BAD_VALUE,
        )
    if state not in _STATE_NAMES:
        raise WireError(
            f"{ctx}: unknown state code {state} (known: 0..3)",
            reason=WireReason.BAD_VALUE,
        )
    if units not in _UNITS_NAMES:
        raise WireError(
            f"{ctx}: unknown units code {units} (known: 0..4, 255)",
            reason=WireReason.BAD_VALUE,
        )
    _dec_finite(t, ctx, "t_s")
    heading = _dec_finite(h, ctx, "heading_deg") if flags & FLAG_HEADING_VALID else None
    true_heading = (
        _dec_finite(th, ctx, "true_heading_deg") if flags & FLAG_TRUE_HEADING_VALID else None
    )
    uncertainty = (
        _dec_finite(unc, ctx, "uncertainty_deg") if flags & FLAG_UNCERTAINTY_VALID else None
    )
    fld = None
    if flags & FLAG_FIELD_VALID:
        for axis, v in zip(_AXES, (cx, cy, cz), strict=True):
            _dec_finite(v, ctx, f"field.{axis}")
        fld = (cx, cy, cz)
    return HeadingOutput(
        t_s=t, seq=seq, heading_deg=heading, true_heading_deg=true_heading,
        uncertainty_deg=uncertainty, state=_STATE_NAMES[state], field=fld,
        units=_UNITS_NAMES[units], level_assumed=bool(flags & FLAG_LEVEL_ASSUMED),
        disturbed=bool(flags & FLAG_DISTURBED),
    )


def decode_heading(data: bytes) -> HeadingOutput:
    """HeadingOutput from a binary frame; WireError if it is not a valid heading frame."""
    return _decode_heading_body(_frame(data, KIND_HEADING)[0])


def decode_any(data: bytes) -> MagSample | AccelSample | GyroSample | HeadingOutput:
    """Decode a binary frame of any kind, dispatching on its header."""
    b, kind = _frame(data, None)
    if kind == KIND_HEADING:
        return _decode_heading_body(b)
    return _decode_vec(kind, b)


# ---------------------------------------------------------------------------
# JSON


def _reject_constant(name: str) -> Any:
    raise WireError(f"non-finite number {name} is not allowed", reason=WireReason.NOT_FINITE)


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise WireError(f"duplicate key {_short(key)}", reason=WireReason.BAD_JSON)
        out[key] = value
    return out


def _parse_json(data: Any, ctx: str) -> Any:
    """Parse JSON text strictly: size bound, UTF-8, no NaN/Infinity, no duplicate keys."""
    if isinstance(data, str):
        if len(data) > MAX_PAYLOAD:
            raise WireError(
                f"{ctx}: payload too large: {len(data)} characters > {MAX_PAYLOAD}",
                reason=WireReason.TOO_LARGE,
            )
        text = data
    else:
        raw = _payload_bytes(data, ctx)
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise WireError(f"{ctx}: not valid UTF-8: {exc}", reason=WireReason.BAD_JSON) from None
    try:
        # floats parse in C; an out-of-range literal (1e999) becomes inf and is then
        # refused by the finiteness check of every number read
        return json.loads(
            text, parse_constant=_reject_constant, object_pairs_hook=_no_duplicates,
        )
    except WireError as exc:
        raise WireError(f"{ctx}: {exc}", reason=exc.reason) from None
    except json.JSONDecodeError as exc:
        raise WireError(f"{ctx}: invalid JSON: {exc}", reason=WireReason.BAD_JSON) from None
    except (ValueError, RecursionError) as exc:  # e.g. an integer of more than 4300 digits
        raise WireError(f"{ctx}: invalid JSON: {exc}", reason=WireReason.BAD_JSON) from None


def _json_object(data: Any, ctx: str) -> dict[str, Any]:
    obj = _parse_json(data, ctx)
    if not isinstance(obj, dict):
        raise WireError(
            f"{ctx}: expected a JSON object, got {_json_type(obj)}",
            reason=WireReason.BAD_JSON,
        )
    return obj


def _key(obj: dict[str, Any], key: str, ctx: str) -> Any:
    if key not in obj:
        raise WireError(f"{ctx}: missing key {key!r}", reason=WireReason.MISSING_KEY)
    return obj[key]


def _json_number(value: Any, ctx: str, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise WireError(
            f"{ctx}: {name} must be a number, got {_json_type(value)}",
            reason=WireReason.BAD_VALUE,
        )
    try:
        f = float(value)
    except OverflowError:
        raise WireError(f"{ctx}: {name} is out of range", reason=WireReason.NOT_FINITE) from None
    if not math.isfinite(f):
        raise WireError(
            f"{ctx}: {name} is not finite: out of range ({f!r})",
            reason=WireReason.NOT_FINITE,
        )
    return f


def _json_opt_number(value: Any, ctx: str, name: str) -> float | None:
    return None if value is None else _json_number(value, ctx, name)


def _json_uint(value: Any, ctx: str, name: str, limit: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise WireError(
            f"{ctx}: {name} must be a non-negative integer, got {_json_type(value)} "
            f"{_short(value)}",
            reason=WireReason.BAD_VALUE,
        )
    if not 0 <= value <= limit:
        raise WireError(
            f"{ctx}: {name} must be in 0..{limit}, got {_short(value)}",
            reason=WireReason.BAD_VALUE,
        )
    return value


def _json_vec(value: Any, ctx: str, name: str) -> tuple[float, float, float]:
    if not isinstance(value, list):
        raise WireError(
            f"{ctx}: {name} must be an array of 3 numbers, got {_json_type(value)}",
            reason=WireReason.BAD_VALUE,
        )
    if len(value) != 3:
        raise WireError(
            f"{ctx}: {name} must be an array of 3 numbers, got {len(value)} elements",
            reason=WireReason.BAD_VALUE,
        )
    x, y, z = (_json_number(v, ctx, f"{name}[{i}]") for i, v in enumerate(value))
    return (x, y, z)


def _dumps(obj: Any, indent: int | None = None) -> bytes:
    try:
        text = json.dumps(
            obj, allow_nan=False, indent=indent,
            separators=None if indent is not None else (",", ":"),
        )
    except (TypeError, ValueError, RecursionError) as exc:
        raise WireError(f"cannot write JSON: {exc}", reason=WireReason.CANNOT_ENCODE) from None
    return text.encode("utf-8")


def _vec_to_json(kind: int, sample: Any) -> bytes:
    cls, attr = _VEC_KINDS[kind]
    ctx = f"{_KIND_NAMES[kind]}_to_json"
    _check_type(sample, cls, ctx)
    obj: dict[str, Any] = {
        "t": _enc_float(sample.t_s, ctx, "t_s"),
        "seq": _enc_uint(sample.seq, ctx, "seq", _UINT32_MAX),
        attr: list(_enc_vec(getattr(sample, attr), ctx, attr, f32=False)),
    }
    sid = _enc_uint(sample.sensor_id, ctx, "sensor_id", _UINT16_MAX)
    if sid:
        obj["sensor_id"] = sid
    return _dumps(obj)


def _vec_from_json_fast(kind: int, data: Any) -> Any:
    """The common case of :func:`_vec_from_json` at a fifth of its cost, or None.

    ``orjson.loads`` (C, strict JSON) and exact type checks. None sends
    the payload to the strict path, which decodes it or words the error: anything
    not plainly valid (a duplicate key, a string value, an escaped quote: the number
    of '"' is then not twice the number of keys; NaN/Infinity or 1e999: not finite;
    bool, negative or huge integers; not UTF-8; too large).
    """
    try:
        if type(data) is not bytes or len(data) > MAX_PAYLOAD:
            return None
        obj = orjson.loads(data)  # strict RFC 8259: no NaN/Infinity, valid UTF-8 only
        if type(obj) is not dict or data.count(b'"') != 2 * len(obj):
            return None
        cls, attr = _VEC_KINDS[kind]
        t, seq, vec, sid = obj.get("t"), obj.get("seq"), obj.get(attr), obj.get("sensor_id", 0)
        if (type(seq) is not int or not 0 <= seq <= _UINT32_MAX or type(sid) is not int
                or not 0 <= sid <= _UINT16_MAX or type(vec) is not list or len(vec) != 3):
            return None
        x, y, z = vec
        if not (type(t) in _JSON_NUMBER_TYPES and type(x) in _JSON_NUMBER_TYPES
                and type(y) in _JSON_NUMBER_TYPES and type(z) in _JSON_NUMBER_TYPES):
            return None
        t, x, y, z = float(t), float(x), float(y), float(z)
        if not (math.isfinite(t) and math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            return None
        return cls(t, seq, (x, y, z), sid)
    except (ValueError, OverflowError, RecursionError, InvalidSample):  # JSONDecodeError too
        return None


_JSON_NUMBER_TYPES = (float, int)  # exact types: bool (a subclass of int) is not a number


def _vec_from_json(kind: int, data: Any) -> Any:
    fast = _vec_from_json_fast(kind, data)
    return fast if fast is not None else _vec_from_json_strict(kind, data)


def _vec_from_json_strict(kind: int, data: Any) -> Any:
    cls, attr = _VEC_KINDS[kind]
    ctx = f"{_KIND_NAMES[kind]} JSON"
    obj = _json_object(data, ctx)
    t = _json_number(_key(obj, "t", ctx), ctx, "t")
    seq = _json_uint(_key(obj, "seq", ctx), ctx, "seq", _UINT32_MAX)
    vec = _json_vec(_key(obj, attr, ctx), ctx, attr)
    sid = _json_uint(obj.get("sensor_id", 0), ctx, "sensor_id", _UINT16_MAX)
    try:
        return cls(t, seq, vec, sid)
    except InvalidSample as exc:  # not reachable after the checks above; kept as a guard
        raise WireError(f"{ctx}: {exc}", reason=WireReason.BAD_VALUE) from None


def mag_to_json(sample: MagSample) -> bytes:
    """``{"t": .., "seq": .., "field": [x, y, z]}`` (+ "sensor_id" when not 0), UTF-8."""
    return _vec_to_json(KIND_MAG, sample)


def accel_to_json(sample: AccelSample) -> bytes:
    """``{"t": .., "seq": .., "accel": [ax, ay, az]}`` (+ "sensor_id" when not 0), UTF-8."""
    return _vec_to_json(KIND_ACCEL, sample)


def gyro_to_json(sample: GyroSample) -> bytes:
    """``{"t": .., "seq": .., "gyro": [gx, gy, gz]}`` (+ "sensor_id" when not 0), UTF-8."""
    return _vec_to_json(KIND_GYRO, sample)


def mag_from_json(data: bytes | str) -> MagSample:
    """MagSample from the raw JSON form; WireError if it is not valid."""
    return _vec_from_json(KIND_MAG, data)


def accel_from_json(data: bytes | str) -> AccelSample:
    """AccelSample from the accel JSON form; WireError if it is not valid."""
    return _vec_from_json(KIND_ACCEL, data)


def gyro_from_json(data: bytes | str) -> GyroSample:
    """GyroSample from the gyro JSON form; WireError if it is not valid."""
    return _vec_from_json(KIND_GYRO, data)


def _finite_or_none(v: Any) -> bool:
    return v is None or (type(v) is float and math.isfinite(v))


def _fast_common(out: HeadingOutput) -> bool:
    """True when every value of ``out`` can go to orjson as is: exact types, finite
    floats (orjson would write NaN as null), a known state; else the strict path."""
    if type(out) is not HeadingOutput or type(out.seq) is not int or not (
        0 <= out.seq <= _UINT32_MAX
    ) or out.state not in STATE_CODES or type(out.units) is not str or not out.units:
        return False
    t = out.t_s
    if type(t) is not float or not math.isfinite(t):
        return False
    f = out.field
    if f is None:
        return True
    if type(f) is not tuple or len(f) != 3:
        return False
    x, y, z = f
    return (type(x) is float and type(y) is float and type(z) is float
            and math.isfinite(x) and math.isfinite(y) and math.isfinite(z))


def _heading_fast_ok(out: HeadingOutput) -> bool:
    """``_fast_common`` and the heading's own values: finite floats or None, a bool."""
    return (_fast_common(out) and _finite_or_none(out.heading_deg)
            and _finite_or_none(out.true_heading_deg) and _finite_or_none(out.uncertainty_deg)
            and type(out.level_assumed) is bool and type(out.disturbed) is bool)


def _heading_json_fast(out: HeadingOutput) -> bytes | None:
    """The common case of :func:`heading_to_json` through orjson, or None (strict path)."""
    if not _heading_fast_ok(out):
        return None
    try:
        return orjson.dumps({
            "t": out.t_s, "seq": out.seq, "heading_deg": out.heading_deg,
            "true_heading_deg": out.true_heading_deg, "uncertainty_deg": out.uncertainty_deg,
            "state": out.state, "field": out.field, "units": out.units,
            "level_assumed": out.level_assumed, "disturbed": out.disturbed,
        })
    except orjson.JSONEncodeError:  # units not UTF-8-encodable: the strict path escapes it
        return None


def _covariance_fast_ok(c: Any) -> bool:
    if c is None:
        return True
    if type(c) is not tuple or len(c) != 9:
        return False
    for v in c:
        if type(v) is not float or not math.isfinite(v):
            return False
    return True


def _enc_covariance(value: Any, ctx: str) -> list[float] | None:
    """A 3x3 covariance as 9 finite numbers row-major, or None."""
    if value is None:
        return None
    try:
        items = list(value)
    except TypeError:
        raise WireError(f"{ctx}: field_covariance must be 9 numbers, got {_short(value)}",
                        reason=WireReason.BAD_VALUE) from None
    if len(items) != 9:
        raise WireError(f"{ctx}: field_covariance must be 9 numbers, got {len(items)}",
                        reason=WireReason.BAD_VALUE)
    return [_enc_float(v, ctx, f"field_covariance[{i}]") for i, v in enumerate(items)]


def compensated_to_json(out: HeadingOutput) -> bytes:
    """Compensated-field JSON form: ``{"t", "seq", "field": [cx, cy, cz] | null,
    "units", "state"}`` (the field in ``units``, body frame FRD), plus
    ``"covariance": [9 numbers row-major]`` in ``units`` squared when estimated."""
    if _fast_common(out) and _covariance_fast_ok(out.field_covariance):
        obj = {"t": out.t_s, "seq": out.seq, "field": out.field, "units": out.units,
               "state": out.state}
        if out.field_covariance is not None:
            obj["covariance"] = out.field_covariance
        try:
            return orjson.dumps(obj)
        except orjson.JSONEncodeError:  # see _heading_json_fast
            pass
    ctx = "compensated_to_json"
    _check_type(out, HeadingOutput, ctx)
    obj = {
        "t": _enc_float(out.t_s, ctx, "t_s"),
        "seq": _enc_uint(out.seq, ctx, "seq", _UINT32_MAX),
        "field": None if out.field is None else list(_enc_vec(out.field, ctx, "field",
                                                              f32=False)),
        "units": _enc_units(out.units, ctx),
        "state": _enc_state(out.state, ctx),
    }
    cov = _enc_covariance(out.field_covariance, ctx)
    if cov is not None:
        obj["covariance"] = cov
    return _dumps(obj)


def heading_to_json(out: HeadingOutput) -> bytes:
    """The heading JSON form of CONVENTIONS.md, plus the keys "level_assumed" and
    "disturbed" (bool)."""
    fast = _heading_json_fast(out)
    return fast if fast is not None else _heading_to_json_strict(out)


def _heading_to_json_strict(out: HeadingOutput) -> bytes:
    ctx = "heading_to_json"
    _check_type(out, HeadingOutput, ctx)
    fld = None if out.field is None else list(_enc_vec(out.field, ctx, "field", f32=False))
    obj = {
        "t": _enc_float(out.t_s, ctx, "t_s"),
        "seq": _enc_uint(out.seq, ctx, "seq", _UINT32_MAX),
        "heading_deg": _enc_opt(out.heading_deg, ctx, "heading_deg", f32=False),
        "true_heading_deg": _enc_opt(out.true_heading_deg, ctx, "true_heading_deg", f32=False),
        "uncertainty_deg": _enc_opt(out.uncertainty_deg, ctx, "uncertainty_deg", f32=False),
        "state": _enc_state(out.state, ctx),
        "field": fld,
        "units": _enc_units(out.units, ctx),
        "level_assumed": bool(out.level_assumed),
        "disturbed": bool(out.disturbed),
    }
    return _dumps(obj)


def heading_from_json(data: bytes | str) -> HeadingOutput:
    """HeadingOutput from the heading JSON form; WireError if it is not valid.

    All keys of the contract must be present (values may be null where allowed);
    "level_assumed" is optional (default true), "disturbed" optional (default
    false: a sender that predates it flagged nothing), other keys are ignored.
    """
    ctx = "heading JSON"
    obj = _json_object(data, ctx)
    t = _json_number(_key(obj, "t", ctx), ctx, "t")
    seq = _json_uint(_key(obj, "seq", ctx), ctx, "seq", _UINT32_MAX)
    heading = _json_opt_number(_key(obj, "heading_deg", ctx), ctx, "heading_deg")
    true_heading = _json_opt_number(_key(obj, "true_heading_deg", ctx), ctx, "true_heading_deg")
    unc = _json_opt_number(_key(obj, "uncertainty_deg", ctx), ctx, "uncertainty_deg")
    state = _key(obj, "state", ctx)
    if not isinstance(state, str) or state not in STATE_CODES:
        raise WireError(
            f"{ctx}: state must be one of {', '.join(STATE_CODES)}, got "
            f"{_json_type(state)} {_short(state)}",
            reason=WireReason.BAD_VALUE,
        )
    fld_raw = _key(obj, "field", ctx)
    fld = None if fld_raw is None else _json_vec(fld_raw, ctx, "field")
    units = _key(obj, "units", ctx)
    if not isinstance(units, str) or not units:
        raise WireError(
            f"{ctx}: units must be a non-empty string, got {_json_type(units)}",
            reason=WireReason.BAD_VALUE,
        )
    if _text(units) is not units:
        raise WireError(f"{ctx}: units is not Unicode text (a lone surrogate)",
                        reason=WireReason.BAD_VALUE)
    level = obj.get("level_assumed", True)
    if not isinstance(level, bool):
        raise WireError(
            f"{ctx}: level_assumed must be true or false, got {_json_type(level)}",
            reason=WireReason.BAD_VALUE,
        )
    disturbed = obj.get("disturbed", False)
    if not isinstance(disturbed, bool):
        raise WireError(
            f"{ctx}: disturbed must be true or false, got {_json_type(disturbed)}",
            reason=WireReason.BAD_VALUE,
        )
    return HeadingOutput(
        t_s=t, seq=seq, heading_deg=heading, true_heading_deg=true_heading,
        uncertainty_deg=unc, state=state, field=fld, units=units, level_assumed=level,
        disturbed=disturbed,
    )


# ---------------------------------------------------------------------------
# either form, chosen by the Zenoh encoding string or by sniffing

_BINARY_DECODERS = {
    KIND_MAG: decode_mag, KIND_ACCEL: decode_accel, KIND_GYRO: decode_gyro,
    KIND_HEADING: decode_heading,
}
_JSON_DECODERS = {
    KIND_MAG: mag_from_json, KIND_ACCEL: accel_from_json, KIND_GYRO: gyro_from_json,
    KIND_HEADING: heading_from_json,
}
_BINARY_ENCODERS = {
    MagSample: (KIND_MAG, encode_mag), AccelSample: (KIND_ACCEL, encode_accel),
    GyroSample: (KIND_GYRO, encode_gyro), HeadingOutput: (KIND_HEADING, encode_heading),
}
_JSON_ENCODERS = {
    MagSample: mag_to_json, AccelSample: accel_to_json, GyroSample: gyro_to_json,
    HeadingOutput: heading_to_json,
}


_PAYLOAD_CTX = {k: f"{name} payload" for k, name in _KIND_NAMES.items()}

#: Encodings seen on the wire -> "json" | "binary" (the hot path of decode_payload).
_FORMS: dict[str, str] = {
    ENCODING_JSON: "json", "text/json": "json", ENCODING_BINARY: "binary",
    "application/octet-stream": "binary",
    **{binary_encoding(k): "binary" for k in (KIND_MAG, KIND_ACCEL, KIND_GYRO)},
}


def _form(data: bytes, encoding: Any, ctx: str) -> str:
    form = _FORMS.get(encoding) if type(encoding) is str else None
    if form is not None:  # the encodings seen on the wire, without string work
        return form
    if encoding is not None:
        enc = (encoding if isinstance(encoding, str) else str(encoding)).strip().lower()
        if enc.startswith(_JSON_PREFIXES):
            return "json"
        if enc.startswith(_BINARY_PREFIXES):
            return "binary"
    if data[: len(MAGIC)] == MAGIC:
        return "binary"
    if data.lstrip(b" \t\r\n")[:1] == b"{":
        return "json"
    raise WireError(
        f"{ctx}: cannot tell the form of a {len(data)}-byte payload (encoding "
        f"{_short(encoding)}): it is neither a binary frame (magic {MAGIC!r}) nor a JSON object",
        reason=WireReason.BAD_FORMAT,
    )


def decode_payload(
    kind: int | str, data: bytes, encoding: str | None = None
) -> MagSample | AccelSample | GyroSample | HeadingOutput:
    """Decode a payload of the given kind ("mag", "accel", "gyro", "heading" or its code).

    JSON when ``encoding`` starts with application/json or text/json, binary when it
    starts with zenoh/bytes or application/octet-stream; otherwise (None, or another
    encoding) sniffed: magic b"MS" is binary, a first non-blank "{" is JSON.
    """
    k = _kind_code(kind)
    ctx = _PAYLOAD_CTX[k]
    if isinstance(data, str):
        return _JSON_DECODERS[k](data)
    b = _payload_bytes(data, ctx)
    if _form(b, encoding, ctx) == "json":
        return _JSON_DECODERS[k](b)
    return _BINARY_DECODERS[k](b)


def decode_mag_payload(data: bytes, encoding: str | None = None) -> MagSample:
    """MagSample from a JSON or binary payload (see :func:`decode_payload`)."""
    return decode_payload(KIND_MAG, data, encoding)


def decode_accel_payload(data: bytes, encoding: str | None = None) -> AccelSample:
    """AccelSample from a JSON or binary payload (see :func:`decode_payload`)."""
    return decode_payload(KIND_ACCEL, data, encoding)


def decode_gyro_payload(data: bytes, encoding: str | None = None) -> GyroSample:
    """GyroSample from a JSON or binary payload (see :func:`decode_payload`)."""
    return decode_payload(KIND_GYRO, data, encoding)


def decode_heading_payload(data: bytes, encoding: str | None = None) -> HeadingOutput:
    """HeadingOutput from a JSON or binary payload (see :func:`decode_payload`)."""
    return decode_payload(KIND_HEADING, data, encoding)


def encode_payload(obj: Any, encoding: str = "json") -> tuple[bytes, str]:
    """(payload, Zenoh encoding string) of a sample or heading output.

    ``encoding`` is "json" (-> ``application/json``) or "binary" (-> e.g.
    ``zenoh/bytes;magsphere.mag/1``), as the service's ``--encoding`` flag.
    """
    cls = type(obj)
    if cls not in _JSON_ENCODERS:
        raise WireError(
            f"encode_payload: cannot encode {cls.__name__}",
            reason=WireReason.CANNOT_ENCODE,
        )
    if encoding == "json":
        return _JSON_ENCODERS[cls](obj), ENCODING_JSON
    if encoding == "binary":
        kind, enc = _BINARY_ENCODERS[cls]
        return enc(obj), binary_encoding(kind)
    raise WireError(
        f"encode_payload: encoding must be 'json' or 'binary', got {_short(encoding)}",
        reason=WireReason.BAD_VALUE,
    )


# ---------------------------------------------------------------------------
# calibration record and status


def _json_ready(value: Any, path: str, depth: int = 0) -> Any:
    """Plain JSON values: non-finite floats -> None, enums -> value, numpy -> Python."""
    if depth > 64:
        raise WireError(
            f"cannot write JSON: {path} is nested too deeply",
            reason=WireReason.CANNOT_ENCODE,
        )
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, str):
        return str.__str__(value)
    if isinstance(value, enum.Enum):
        return _json_ready(value.value, path, depth + 1)
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for k, v in value.items():
            if isinstance(k, enum.Enum):
                k = k.value
            if isinstance(k, bool) or not isinstance(k, (str, int)):
                raise WireError(
                    f"cannot write JSON: key {_short(k)} of {path} is not a string",
                    reason=WireReason.CANNOT_ENCODE,
                )
            out[str(k) if not isinstance(k, str) else str.__str__(k)] = _json_ready(
                v, f"{path}.{k}", depth + 1
            )
        return out
    if isinstance(value, (list, tuple)):
        return [_json_ready(v, f"{path}[{i}]", depth + 1) for i, v in enumerate(value)]
    tolist = getattr(value, "tolist", None)  # numpy arrays and scalars (incl. numpy bool)
    if callable(tolist):
        return _json_ready(tolist(), path, depth + 1)
    raise WireError(
        f"cannot write JSON: {path} is a {type(value).__name__}",
        reason=WireReason.CANNOT_ENCODE,
    )


def calibration_to_json(cal: Calibration, indent: int | None = None, *,
                        created: str | None = None,
                        software_version: str | None = None) -> bytes:
    """The calibration record (``magsphere.calibration/1``) as UTF-8 JSON.

    Non-finite numbers become null (never NaN/Infinity tokens). ``created`` and
    ``software_version`` are passed to :func:`to_record` (the caller has the clock).
    """
    _check_type(cal, Calibration, "calibration_to_json")
    rec = to_record(cal, created=created, software_version=software_version)
    return _dumps(_json_ready(rec, "calibration"), indent=indent)


def calibration_from_json(data: bytes | str) -> Calibration:
    """Calibration from a record in JSON; WireError (wrapping CalibrationError) if unusable."""
    ctx = "calibration JSON"
    rec = _json_object(data, ctx)
    try:
        return from_record(rec)
    except (ValueError, TypeError, ArithmeticError, KeyError, AttributeError) as exc:
        # CalibrationError and InvalidSample are ValueErrors; the others guard against
        # from_record tripping over a value of an unexpected type.
        raise WireError(f"{ctx}: {exc}", reason=WireReason.BAD_VALUE) from exc


def status_to_json(status: dict) -> bytes:
    """A status dict (state, counters, rates) as UTF-8 JSON; non-finite numbers -> null."""
    if not isinstance(status, dict):
        raise WireError(
            f"status_to_json: expected dict, got {type(status).__name__}",
            reason=WireReason.CANNOT_ENCODE,
        )
    return _dumps(_json_ready(status, "status"))


def status_from_json(data: bytes | str) -> dict[str, Any]:
    """A status object parsed strictly (size bound, no NaN tokens); no schema is imposed."""
    return _json_object(data, "status JSON")
