"""Tests of transport/wire.py: binary frames, JSON forms, dispatch, and robustness."""

from __future__ import annotations

import ast
import json
import math
import pathlib
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from magsphere.online.record import to_record
from magsphere.online.types import (
    AccelSample,
    Calibration,
    CalibrationError,
    EstimatorState,
    FitModel,
    FitQuality,
    GyroSample,
    HeadingOutput,
    MagSample,
    SeedModel,
)
from magsphere.transport import wire
from magsphere.transport.wire import (
    ENCODING_JSON,
    FRAME_SIZES,
    MAX_PAYLOAD,
    SCHEMA_ACCEL,
    SCHEMA_GYRO,
    SCHEMA_HEADING,
    SCHEMA_MAG,
    WIRE_VERSION,
    WireError,
    accel_from_json,
    accel_to_json,
    binary_encoding,
    calibration_from_json,
    calibration_to_json,
    decode_accel,
    decode_accel_payload,
    decode_any,
    decode_gyro,
    decode_gyro_payload,
    decode_heading,
    decode_heading_payload,
    decode_mag,
    decode_mag_payload,
    decode_payload,
    encode_accel,
    encode_gyro,
    encode_heading,
    encode_mag,
    encode_payload,
    gyro_from_json,
    gyro_to_json,
    heading_from_json,
    heading_to_json,
    mag_from_json,
    mag_to_json,
    status_from_json,
    status_to_json,
)

import magsphere

MAG = MagSample(12.34, 17, (231.5, -18.25, 402.0), sensor_id=3)
ACCEL = AccelSample(12.3, 16, (0.12, -0.05, -9.81))
GYRO = GyroSample(12.31, 5, (0.001, -0.02, 0.3), sensor_id=65535)
HEADING = HeadingOutput(
    t_s=12.34, seq=17, heading_deg=123.4, true_heading_deg=125.9, uncertainty_deg=0.8,
    state="accepted", field=(19.8, -2.1, 44.7), units="uT", level_assumed=False,
)
HEADING_EMPTY = HeadingOutput(
    t_s=0.5, seq=0, heading_deg=None, true_heading_deg=None, uncertainty_deg=None,
    state="collecting", field=None, units="raw", level_assumed=True,
)

VEC_KINDS = [
    # sample, encode, decode, to_json, from_json, attribute, kind name
    (MAG, encode_mag, decode_mag, mag_to_json, mag_from_json, "field", "mag"),
    (ACCEL, encode_accel, decode_accel, accel_to_json, accel_from_json, "accel", "accel"),
    (GYRO, encode_gyro, decode_gyro, gyro_to_json, gyro_from_json, "gyro", "gyro"),
]
BINARY_DECODERS = [decode_mag, decode_accel, decode_gyro, decode_heading, decode_any]
JSON_DECODERS = [mag_from_json, accel_from_json, gyro_from_json, heading_from_json]
VALID_FRAMES = [
    encode_mag(MAG), encode_accel(ACCEL), encode_gyro(GYRO),
    encode_heading(HEADING), encode_heading(HEADING_EMPTY),
]
VALID_JSON = [
    mag_to_json(MAG), accel_to_json(ACCEL), gyro_to_json(GYRO),
    heading_to_json(HEADING), heading_to_json(HEADING_EMPTY),
]


def f32(x: float) -> float:
    return float(np.float32(x))


def make_calibration(**kw) -> Calibration:
    args = dict(
        offset=[2.4576, 2.5653, 2.6989],
        matrix=[[35500.0, 10.0, -3.0], [10.0, 35610.0, 4.0], [-3.0, 4.0, 35790.0]],
        field_strength=50.0, units="uT", convention="symmetric",
        seed_model=SeedModel(0.2816e-4, 0.2808e-4, 0.2794e-4, 1.7547, -0.8295, -0.1576),
        quality=FitQuality(samples=1200, coverage=0.82, fit_error=0.004, condition=37.5,
                           positive_definite=True),
        model=FitModel.ELLIPSOID, heading_uncertainty_deg=0.6,
        created="2026-05-09T07:35:25Z",
    )
    args.update(kw)
    return Calibration(**args)


def assert_valid(obj) -> None:
    """What every successful decode must return: a dataclass of finite values."""
    assert isinstance(obj, (MagSample, AccelSample, GyroSample, HeadingOutput, Calibration))
    if isinstance(obj, Calibration):
        assert np.all(np.isfinite(obj.offset)) and np.all(np.isfinite(obj.matrix))
        return
    assert isinstance(obj.t_s, float) and math.isfinite(obj.t_s)
    assert isinstance(obj.seq, int) and 0 <= obj.seq <= 0xFFFFFFFF
    if isinstance(obj, HeadingOutput):
        for v in (obj.heading_deg, obj.true_heading_deg, obj.uncertainty_deg):
            assert v is None or (isinstance(v, float) and math.isfinite(v))
        assert obj.field is None or (len(obj.field) == 3 and all(map(math.isfinite, obj.field)))
        assert obj.state in ("collecting", "converging", "accepted", "rejected")
        assert isinstance(obj.units, str) and obj.units
        assert isinstance(obj.level_assumed, bool)
    else:
        vec = obj.field if isinstance(obj, MagSample) else (
            obj.accel if isinstance(obj, AccelSample) else obj.gyro)
        assert len(vec) == 3 and all(isinstance(v, float) and math.isfinite(v) for v in vec)
        assert 0 <= obj.sensor_id <= 0xFFFF


def raises_wire(fn, *args, match: str | None = None) -> WireError:
    with pytest.raises(WireError, match=match) as info:
        fn(*args)
    return info.value


# ---------------------------------------------------------------------------
# module hygiene


def _root(module: str) -> str:
    """The top-level package, or the subpackage for magsphere's (magsphere.online)."""
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "magsphere" else parts[0]


def test_wire_imports_only_stdlib_numpy_orjson_and_online():
    src = pathlib.Path(wire.__file__).read_text()
    roots = set()
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.Import):
            roots |= {_root(a.name) for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            roots.add(_root(node.module))
    allowed = {"__future__", "enum", "json", "math", "numbers", "operator", "struct", "typing",
               "numpy", "orjson", "magsphere.online"}
    assert roots <= allowed, roots - allowed  # in particular no pickle, zenoh or can
    calls = {n.func.id for n in ast.walk(ast.parse(src))
             if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)}
    assert not calls & {"eval", "exec", "compile", "__import__"}


def test_wire_error_is_value_error():
    assert issubclass(WireError, ValueError)


# the application (magsphere/) and the transports (magsphere.transport), wherever installed
_SOURCES = sorted({*pathlib.Path(magsphere.__file__).parent.glob("*.py"),
                   *pathlib.Path(wire.__file__).parent.glob("*.py")})
#: Error types whose raise must say why (a reason code), where they are raised.
_CODED_ERRORS = {"WireError", "DbcError"}


def test_every_wire_and_dbc_error_is_raised_with_its_reason_code():
    """A reason is set where the fault is found: every ``raise WireError(...)`` and
    ``raise DbcError(...)`` in the application and the transports passes reason=."""
    missing, seen = [], 0
    for path in _SOURCES:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Raise) and isinstance(node.exc, ast.Call):
                name = getattr(node.exc.func, "id", getattr(node.exc.func, "attr", None))
                if name in _CODED_ERRORS:
                    seen += 1
                    if not any(k.arg == "reason" for k in node.exc.keywords):
                        missing.append(f"{path.name}:{node.lineno}")
    assert seen > 60  # the scan found the raises (wire.py alone has more)
    assert not missing, missing


def test_no_decision_reads_an_error_message():
    """Counting and branching use reason codes, never the text of an exception (in
    the service's modules, magsphere/*.py, and the transports)."""
    import re

    pattern = re.compile(r"in str\(|str\((exc|err|e)\)\.(startswith|split|find)|"
                         r"\.split\(\":\"\)\[0\]")
    hits = [f"{p.name}:{i}" for p in _SOURCES
            for i, line in enumerate(p.read_text().splitlines(), 1) if pattern.search(line)]
    assert not hits, hits


@pytest.mark.parametrize(("payload", "encoding", "reason"), [
    (b"MS\x01\x01" + bytes(5), None, wire.WireReason.WRONG_SIZE),
    (b"MS\x07\x01" + bytes(26), None, wire.WireReason.BAD_VERSION),
    (b"MS\x01\x02" + bytes(26), None, wire.WireReason.WRONG_KIND),
    (b"XX\x01\x01" + bytes(26), "zenoh/bytes", wire.WireReason.BAD_FORMAT),
    (b"\x00 neither", None, wire.WireReason.BAD_FORMAT),
    (b"{" + b" " * MAX_PAYLOAD + b"}", ENCODING_JSON, wire.WireReason.TOO_LARGE),
    (b"{nope", ENCODING_JSON, wire.WireReason.BAD_JSON),
    (b'{"t": 1, "t": 2}', ENCODING_JSON, wire.WireReason.BAD_JSON),
    (b'{"t": 1, "seq": 1}', ENCODING_JSON, wire.WireReason.MISSING_KEY),
    (b'{"t": 1, "seq": 1, "field": [1, 2, NaN]}', ENCODING_JSON, wire.WireReason.NOT_FINITE),
    (b'{"t": 1e999, "seq": 1, "field": [1, 2, 3]}', ENCODING_JSON, wire.WireReason.NOT_FINITE),
    (b'{"t": 1, "seq": "1", "field": [1, 2, 3]}', ENCODING_JSON, wire.WireReason.BAD_VALUE),
])
def test_a_decoding_error_carries_the_reason_found(payload, encoding, reason):
    with pytest.raises(WireError) as info:
        decode_payload("mag", payload, encoding)
    assert info.value.reason is reason, str(info.value)


def test_a_reason_is_not_read_from_the_text():
    """A duplicated key named like another fault is still bad JSON (the text search
    the service did before counted it as too_large)."""
    with pytest.raises(WireError, match="too large") as info:
        decode_payload("mag", b'{"too large": 1, "too large": 2}', ENCODING_JSON)
    assert info.value.reason is wire.WireReason.BAD_JSON


# ---------------------------------------------------------------------------
# binary: sizes, layout, round trips


def test_frame_sizes():
    assert WIRE_VERSION == 1
    assert FRAME_SIZES == {1: 30, 2: 30, 3: 30, 4: 43}
    assert len(encode_mag(MAG)) == 30
    assert len(encode_accel(ACCEL)) == 30
    assert len(encode_gyro(GYRO)) == 30
    assert len(encode_heading(HEADING)) == 43
    assert len(encode_heading(HEADING_EMPTY)) == 43


def test_header_bytes():
    assert encode_mag(MAG)[:4] == b"MS\x01\x01"
    assert encode_accel(ACCEL)[:4] == b"MS\x01\x02"
    assert encode_gyro(GYRO)[:4] == b"MS\x01\x03"
    assert encode_heading(HEADING)[:4] == b"MS\x02\x04"  # heading frames: version 2


def test_vector_layout_matches_docs():
    magic, ver, kind, t, seq, sid, x, y, z = struct.unpack("<2sBBdIHfff", encode_mag(MAG))
    assert (magic, ver, kind, t, seq, sid) == (b"MS", 1, 1, 12.34, 17, 3)
    assert (x, y, z) == (231.5, -18.25, 402.0)


def test_heading_layout_matches_docs():
    fields = struct.unpack("<2sBBdIBBffffffB", encode_heading(HEADING))
    magic, ver, kind, t, seq, flags, state, h, th, u, cx, cy, cz, units = fields
    assert (magic, ver, kind, t, seq) == (b"MS", 2, 4, 12.34, 17)
    assert flags == 0b10111  # heading, true heading, field, uncertainty valid; not level
    assert state == 2 and units == 1
    assert (h, th, u) == (f32(123.4), f32(125.9), f32(0.8))
    assert (cx, cy, cz) == (f32(19.8), f32(-2.1), f32(44.7))
    fields = struct.unpack("<2sBBdIBBffffffB", encode_heading(HEADING_EMPTY))
    assert fields[5] == 0b01000 and fields[6] == 0 and fields[-1] == 0
    assert all(math.isnan(v) for v in fields[7:13])  # absent values are written as NaN


@pytest.mark.parametrize("sample, enc, dec, _tj, _fj, attr, _name", VEC_KINDS)
def test_binary_round_trip_vectors(sample, enc, dec, _tj, _fj, attr, _name):
    out = dec(enc(sample))
    assert type(out) is type(sample)
    assert out.t_s == sample.t_s and out.seq == sample.seq
    assert out.sensor_id == sample.sensor_id
    assert getattr(out, attr) == tuple(f32(v) for v in getattr(sample, attr))
    assert decode_any(enc(sample)) == out


@pytest.mark.parametrize("out", [HEADING, HEADING_EMPTY])
def test_binary_round_trip_heading(out):
    got = decode_heading(encode_heading(out))
    assert got.t_s == out.t_s and got.seq == out.seq and got.state == out.state
    assert got.units == out.units and got.level_assumed == out.level_assumed
    for name in ("heading_deg", "true_heading_deg", "uncertainty_deg"):
        v = getattr(out, name)
        assert getattr(got, name) == (None if v is None else f32(v))
    assert got.field == (None if out.field is None else tuple(f32(v) for v in out.field))
    assert decode_any(encode_heading(out)) == got


@pytest.mark.parametrize("state", ["collecting", "converging", "accepted", "rejected"])
def test_heading_states_and_enum(state):
    out = HeadingOutput(1.0, 1, None, None, None, EstimatorState(state), None, "raw")
    assert decode_heading(encode_heading(out)).state == state
    assert heading_from_json(heading_to_json(out)).state == state


@pytest.mark.parametrize("units, back", [
    ("raw", "raw"), ("uT", "uT"), ("nT", "nT"), ("G", "G"), ("mG", "mG"),
    ("\u00b5T", "uT"), ("\u03bcT", "uT"), ("Oe", "other"),
])
def test_heading_units_codes(units, back):
    out = HeadingOutput(1.0, 1, 10.0, None, None, "accepted", (1.0, 2.0, 3.0), units)
    assert decode_heading(encode_heading(out)).units == back
    assert heading_from_json(heading_to_json(out)).units == units  # JSON keeps the string


# ---------------------------------------------------------------------------
# binary: malformed frames


@pytest.mark.parametrize("dec", BINARY_DECODERS)
def test_binary_short_and_empty(dec):
    raises_wire(dec, b"", match="too short")
    raises_wire(dec, b"MS\x01", match="too short")


@pytest.mark.parametrize("frame", VALID_FRAMES)
def test_binary_truncated_and_extended(frame):
    dec = decode_heading if frame[3] == 4 else {1: decode_mag, 2: decode_accel,
                                                3: decode_gyro}[frame[3]]
    for bad in (frame[:-1], frame[:5], frame + b"\x00", frame + frame):
        for d in (dec, decode_any):
            err = raises_wire(d, bad, match="wrong size")
            assert str(len(frame)) in str(err) and str(len(bad)) in str(err)


@pytest.mark.parametrize("dec", BINARY_DECODERS)
def test_binary_wrong_magic(dec):
    bad = b"XY" + encode_mag(MAG)[2:]
    raises_wire(dec, bad, match="bad magic")


@pytest.mark.parametrize("dec", BINARY_DECODERS)
def test_binary_wrong_version_names_supported(dec):
    for version in (0, 2, 255):
        bad = b"MS" + bytes([version]) + encode_mag(MAG)[3:]
        err = raises_wire(dec, bad, match=f"unsupported wire version {version}")
        assert "supported versions: 1" in str(err)


@pytest.mark.parametrize("dec", BINARY_DECODERS)
def test_binary_unknown_kind(dec):
    for kind in (0, 5, 255):
        raises_wire(dec, b"MS\x01" + bytes([kind]) + bytes(26), match="unknown frame kind")


def test_binary_wrong_kind():
    err = raises_wire(decode_mag, encode_accel(ACCEL), match="wrong kind")
    assert "expected 1 (mag)" in str(err) and "got 2 (accel)" in str(err)
    raises_wire(decode_accel, encode_gyro(GYRO), match="wrong kind")
    raises_wire(decode_gyro, encode_heading(HEADING), match="wrong kind")
    raises_wire(decode_heading, encode_mag(MAG), match="wrong kind")


def _poke(frame: bytes, offset: int, fmt: str, value) -> bytes:
    b = bytearray(frame)
    struct.pack_into(fmt, b, offset, value)
    return bytes(b)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("sample, enc, dec, _tj, _fj, attr, _name", VEC_KINDS)
def test_binary_vector_non_finite(sample, enc, dec, _tj, _fj, attr, _name, bad):
    frame = enc(sample)
    raises_wire(dec, _poke(frame, 4, "<d", bad), match="t_s is not finite")
    raises_wire(decode_any, _poke(frame, 4, "<d", bad), match="t_s is not finite")
    for i, axis in enumerate("xyz"):
        raises_wire(dec, _poke(frame, 18 + 4 * i, "<f", bad), match=rf"{attr}\.{axis} is not")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_binary_heading_non_finite_when_valid(bad):
    frame = encode_heading(HEADING)
    raises_wire(decode_heading, _poke(frame, 4, "<d", bad), match="t_s is not finite")
    names = ["heading_deg", "true_heading_deg", "uncertainty_deg", "field.x", "field.y",
             "field.z"]
    for i, name in enumerate(names):
        raises_wire(decode_heading, _poke(frame, 18 + 4 * i, "<f", bad),
                    match=f"{name} is not finite")


def test_binary_heading_values_ignored_when_flag_clear():
    # the empty output carries NaN everywhere; flags clear -> None, no error
    frame = encode_heading(HEADING_EMPTY)
    got = decode_heading(_poke(frame, 18, "<f", math.inf))
    assert got.heading_deg is None and got.field is None


def test_binary_heading_reserved_flags_state_units():
    frame = encode_heading(HEADING)
    raises_wire(decode_heading, _poke(frame, 16, "<B", 0x40 | frame[16]), match="reserved flag")
    # bit 5 (disturbed) is reserved in a version 1 heading frame
    v1 = b"MS\x01" + frame[3:]
    assert decode_heading(v1).disturbed is False
    raises_wire(decode_heading, _poke(v1, 16, "<B", 0x20 | frame[16]), match="reserved flag")
    raises_wire(decode_heading, _poke(frame, 17, "<B", 4), match="unknown state code 4")
    raises_wire(decode_heading, _poke(frame, 42, "<B", 7), match="unknown units code 7")


@pytest.mark.parametrize("dec", BINARY_DECODERS)
def test_binary_garbage_and_non_bytes(dec):
    raises_wire(dec, b"\x00\xffgarbage\x13\x37" * 3)
    raises_wire(dec, "MS\x01\x01", match="must be bytes")
    raises_wire(dec, None, match="must be bytes")
    raises_wire(dec, 12345, match="must be bytes")


@pytest.mark.parametrize("dec", BINARY_DECODERS)
def test_binary_oversize_refused_before_parsing(dec):
    big = encode_mag(MAG) + bytes(MAX_PAYLOAD)
    raises_wire(dec, big, match="too large")
    raises_wire(dec, memoryview(big), match="too large")


def test_binary_accepts_bytearray_and_memoryview():
    frame = encode_mag(MAG)
    assert decode_mag(bytearray(frame)) == decode_mag(frame)
    assert decode_mag(memoryview(frame)) == decode_mag(frame)


def test_binary_encoders_refuse_unencodable():
    raises_wire(encode_mag, MagSample(1.0, 2**32, (1.0, 2.0, 3.0)), match="seq")
    raises_wire(encode_mag, MagSample(1.0, 1, (1.0, 2.0, 3.0), sensor_id=70000),
                match="sensor_id")
    raises_wire(encode_mag, MagSample(1.0, 1, (1e39, 2.0, 3.0)), match="float32 range")
    raises_wire(encode_mag, ACCEL, match="expected MagSample")
    raises_wire(encode_heading, MAG, match="expected HeadingOutput")
    base = dict(t_s=1.0, seq=1, heading_deg=1.0, true_heading_deg=None, uncertainty_deg=None,
                state="accepted", field=(1.0, 2.0, 3.0), units="uT")
    for key, value, match in [
        ("t_s", math.nan, "t_s is not finite"), ("heading_deg", math.inf, "heading_deg"),
        ("field", (1.0, math.nan, 3.0), r"field\[1\]"), ("field", (1.0, 2.0), "3 numbers"),
        ("state", "bogus", "state must be one of"), ("units", "", "units"),
        ("seq", -1, "seq"), ("seq", True, "seq"), ("uncertainty_deg", "1", "number"),
    ]:
        out = HeadingOutput(**{**base, key: value})
        raises_wire(encode_heading, out, match=match)
        raises_wire(heading_to_json, out, match=match)


# ---------------------------------------------------------------------------
# JSON: forms and round trips


def test_json_forms_exactly_as_contract():
    s = MagSample(12.34, 17, (1.0, 2.0, 3.0))
    assert json.loads(mag_to_json(s)) == {"t": 12.34, "seq": 17, "field": [1.0, 2.0, 3.0]}
    a = AccelSample(12.34, 17, (0.0, 0.0, -9.81))
    assert json.loads(accel_to_json(a)) == {"t": 12.34, "seq": 17, "accel": [0.0, 0.0, -9.81]}
    g = GyroSample(12.34, 17, (0.1, 0.2, 0.3))
    assert json.loads(gyro_to_json(g)) == {"t": 12.34, "seq": 17, "gyro": [0.1, 0.2, 0.3]}
    assert json.loads(mag_to_json(MAG))["sensor_id"] == 3  # extra only when not 0
    assert json.loads(heading_to_json(HEADING)) == {
        "t": 12.34, "seq": 17, "heading_deg": 123.4, "true_heading_deg": 125.9,
        "uncertainty_deg": 0.8, "state": "accepted", "field": [19.8, -2.1, 44.7],
        "units": "uT", "level_assumed": False, "disturbed": False,
    }
    empty = json.loads(heading_to_json(HEADING_EMPTY))
    assert empty["heading_deg"] is None and empty["true_heading_deg"] is None
    assert empty["uncertainty_deg"] is None and empty["field"] is None


def test_json_contract_examples_decode():
    m = mag_from_json('{"t": 12.34, "seq": 17, "field": [231, -18, 402]}')
    assert m == MagSample(12.34, 17, (231.0, -18.0, 402.0))
    assert isinstance(m.field[0], float)
    assert accel_from_json(b'{"t": 1, "seq": 0, "accel": [0, 0, -9.81]}').t_s == 1.0
    assert gyro_from_json(' \n{"t": 12.34, "seq": 17, "gyro": [0.1, 0, 0]}\n').gyro[0] == 0.1
    h = heading_from_json(
        '{"t": 12.34, "seq": 17, "heading_deg": 123.4, "true_heading_deg": null,'
        ' "uncertainty_deg": 0.8, "state": "accepted", "field": [1, 2, 3], "units": "uT"}'
    )
    assert h.heading_deg == 123.4 and h.true_heading_deg is None and h.field == (1.0, 2.0, 3.0)
    assert h.level_assumed is True  # default when the extra key is absent


def test_json_extras_ignored():
    m = mag_from_json('{"t": 1.0, "seq": 1, "field": [1, 2, 3], "vendor": {"x": [1]}, "z": null}')
    assert m == MagSample(1.0, 1, (1.0, 2.0, 3.0))


@pytest.mark.parametrize("sample, _e, _d, to_json, from_json, _attr, _name", VEC_KINDS)
def test_json_round_trip_vectors(sample, _e, _d, to_json, from_json, _attr, _name):
    assert from_json(to_json(sample)) == sample
    assert from_json(to_json(sample).decode()) == sample


@pytest.mark.parametrize("out", [HEADING, HEADING_EMPTY])
def test_json_round_trip_heading(out):
    assert heading_from_json(heading_to_json(out)) == out


def test_json_encoders_never_write_nan_tokens():
    # an out-of-float32 value is fine in JSON, and output is always strict JSON
    s = MagSample(1.0, 1, (1e300, -1e-300, 0.0))
    assert mag_from_json(mag_to_json(s)) == s
    for payload in VALID_JSON:
        assert b"NaN" not in payload and b"Infinity" not in payload


# ---------------------------------------------------------------------------
# JSON: malformed payloads

MAG_OK = {"t": 1.0, "seq": 1, "field": [1.0, 2.0, 3.0]}
HEADING_OK = json.loads(heading_to_json(HEADING))


def _with(base: dict, **kw) -> str:
    obj = dict(base)
    for k, v in kw.items():
        if v is ...:
            obj.pop(k)
        else:
            obj[k] = v
    return json.dumps(obj)


@pytest.mark.parametrize("text, match", [
    ("", "invalid JSON"),
    ("{", "invalid JSON"),
    ('{"t": 1, "seq": 1, "field": [1, 2, 3]', "invalid JSON"),
    ("{'t': 1}", "invalid JSON"),
    ("[1, 2, 3]", "expected a JSON object, got array"),
    ('"field"', "expected a JSON object, got string"),
    ("null", "expected a JSON object, got null"),
    ("42", "expected a JSON object, got number"),
    ('{"t": NaN, "seq": 1, "field": [1, 2, 3]}', "non-finite number NaN"),
    ('{"t": 1, "seq": 1, "field": [Infinity, 2, 3]}', "non-finite number Infinity"),
    ('{"t": 1, "seq": 1, "field": [1, -Infinity, 3]}', "non-finite number -Infinity"),
    ('{"t": 1e999, "seq": 1, "field": [1, 2, 3]}', "out of range"),
    ('{"t": 1, "seq": 1, "field": [1, 2, -1e400]}', "out of range"),
    ("{\"t\": 1%s, \"seq\": 1, \"field\": [1, 2, 3]}" % ("0" * 400), "t is out of range"),
    ('{"t": 1, "seq": 1, "t": 2, "field": [1, 2, 3]}', "duplicate key 't'"),
    (_with(MAG_OK, t=...), "missing key 't'"),
    (_with(MAG_OK, seq=...), "missing key 'seq'"),
    (_with(MAG_OK, field=...), "missing key 'field'"),
    (_with(MAG_OK, t="12.34"), "t must be a number, got string"),
    (_with(MAG_OK, t=True), "t must be a number, got boolean true"),
    (_with(MAG_OK, t=None), "t must be a number, got null"),
    (_with(MAG_OK, seq=False), "seq must be a non-negative integer, got boolean"),
    (_with(MAG_OK, seq=-1), "seq must be in 0..4294967295"),
    (_with(MAG_OK, seq=2**32), "seq must be in 0..4294967295"),
    (_with(MAG_OK, seq=1.5), "seq must be a non-negative integer, got number"),
    (_with(MAG_OK, seq=17.0), "seq must be a non-negative integer"),
    (_with(MAG_OK, seq="17"), "seq must be a non-negative integer, got string"),
    (_with(MAG_OK, field=[1, 2]), "field must be an array of 3 numbers, got 2 elements"),
    (_with(MAG_OK, field=[1, 2, 3, 4]), "got 4 elements"),
    (_with(MAG_OK, field=[]), "got 0 elements"),
    (_with(MAG_OK, field=None), "field must be an array of 3 numbers, got null"),
    (_with(MAG_OK, field={"x": 1}), "got object"),
    (_with(MAG_OK, field="1,2,3"), "got string"),
    (_with(MAG_OK, field=[1, True, 3]), r"field\[1\] must be a number, got boolean true"),
    (_with(MAG_OK, field=[1, 2, "3"]), r"field\[2\] must be a number, got string"),
    (_with(MAG_OK, field=[1, [2], 3]), r"field\[1\] must be a number, got array"),
    (_with(MAG_OK, sensor_id=-1), "sensor_id"),
    (_with(MAG_OK, sensor_id=True), "sensor_id"),
])
def test_json_mag_malformed(text, match):
    err = raises_wire(mag_from_json, text, match=match)
    assert str(err).startswith("mag JSON: ")
    raises_wire(mag_from_json, text.encode(), match=match)


def test_json_accel_gyro_use_their_key():
    raises_wire(accel_from_json, json.dumps(MAG_OK), match="missing key 'accel'")
    raises_wire(gyro_from_json, json.dumps(MAG_OK), match="missing key 'gyro'")
    raises_wire(accel_from_json, '{"t":1,"seq":1,"accel":[1,NaN,3]}', match="NaN")
    raises_wire(gyro_from_json, '{"t":1,"seq":1,"gyro":[1,2]}', match="gyro must be an array")


@pytest.mark.parametrize("key", [
    "t", "seq", "heading_deg", "true_heading_deg", "uncertainty_deg", "state", "field", "units",
])
def test_json_heading_missing_key(key):
    raises_wire(heading_from_json, _with(HEADING_OK, **{key: ...}), match=f"missing key '{key}'")


@pytest.mark.parametrize("kw, match", [
    ({"heading_deg": "123"}, "heading_deg must be a number, got string"),
    ({"heading_deg": True}, "heading_deg must be a number, got boolean"),
    ({"true_heading_deg": [1]}, "true_heading_deg must be a number"),
    ({"uncertainty_deg": False}, "uncertainty_deg must be a number"),
    ({"state": "happy"}, "state must be one of"),
    ({"state": None}, "state must be one of"),
    ({"state": 2}, "state must be one of"),
    ({"field": [1, 2]}, "field must be an array of 3 numbers"),
    ({"field": [1, 2, None]}, r"field\[2\] must be a number, got null"),
    ({"units": ""}, "units must be a non-empty string"),
    ({"units": None}, "units must be a non-empty string"),
    ({"level_assumed": 1}, "level_assumed must be true or false"),
    ({"seq": -5}, "seq"),
])
def test_json_heading_malformed(kw, match):
    raises_wire(heading_from_json, _with(HEADING_OK, **kw), match=match)


def test_json_heading_literal_nan_token():
    text = heading_to_json(HEADING).decode().replace("123.4", "NaN")
    raises_wire(heading_from_json, text, match="non-finite number NaN")


@pytest.mark.parametrize("dec", JSON_DECODERS)
def test_json_bad_bytes_and_types(dec):
    raises_wire(dec, b"\xff\xfe{}", match="not valid UTF-8")
    raises_wire(dec, b'{"t": "\xc3"}', match="not valid UTF-8")
    raises_wire(dec, b"\xef\xbb\xbf" + mag_to_json(MAG), match="invalid JSON")  # BOM
    raises_wire(dec, None, match="must be bytes")
    raises_wire(dec, 3.5, match="must be bytes")
    raises_wire(dec, encode_mag(MAG), match="not valid UTF-8|invalid JSON")


@pytest.mark.parametrize("dec", JSON_DECODERS + [calibration_from_json, status_from_json])
def test_json_oversize_and_deep_nesting(dec):
    big = b'{"t": 1, "pad": "' + b" " * MAX_PAYLOAD + b'"}'
    raises_wire(dec, big, match="too large")
    raises_wire(dec, big.decode(), match="too large")
    raises_wire(dec, "[" * 50000, match="invalid JSON")
    raises_wire(dec, '{"a": %s}' % ("1" * 5000), match="invalid JSON")  # > 4300 digits


# ---------------------------------------------------------------------------
# choosing the form: encoding string, sniffing, encode_payload


@pytest.mark.parametrize("encoding", [
    "application/json", "application/json;charset=utf-8", "text/json", "Application/JSON",
])
def test_payload_json_by_encoding(encoding):
    assert decode_mag_payload(mag_to_json(MAG), encoding) == MAG
    # declared JSON but binary bytes: refused, not sniffed
    raises_wire(decode_mag_payload, encode_mag(MAG), encoding, match="mag JSON")


@pytest.mark.parametrize("encoding", [
    "zenoh/bytes", "zenoh/bytes;magsphere.mag/1", "application/octet-stream",
])
def test_payload_binary_by_encoding(encoding):
    assert decode_mag_payload(encode_mag(MAG), encoding) == decode_mag(encode_mag(MAG))
    raises_wire(decode_mag_payload, mag_to_json(MAG), encoding, match="bad magic")


@pytest.mark.parametrize("encoding", [None, "", "text/plain", "zenoh/string", "zenoh/json5"])
def test_payload_sniffed(encoding):
    assert decode_mag_payload(encode_mag(MAG), encoding) == decode_mag(encode_mag(MAG))
    assert decode_mag_payload(mag_to_json(MAG), encoding) == MAG
    assert decode_mag_payload(b"  \r\n\t" + mag_to_json(MAG), encoding) == MAG
    err = raises_wire(decode_mag_payload, b"hello", encoding, match="cannot tell the form")
    assert "5-byte" in str(err)
    raises_wire(decode_mag_payload, b"", encoding, match="cannot tell the form")
    raises_wire(decode_mag_payload, b"[1, 2, 3]", encoding, match="cannot tell the form")


def test_payload_each_kind_and_generic():
    assert decode_accel_payload(accel_to_json(ACCEL), None) == ACCEL
    assert decode_gyro_payload(encode_gyro(GYRO), None) == decode_gyro(encode_gyro(GYRO))
    assert decode_heading_payload(heading_to_json(HEADING), ENCODING_JSON) == HEADING
    assert decode_payload("mag", mag_to_json(MAG), None) == MAG
    assert decode_payload(2, accel_to_json(ACCEL), None) == ACCEL
    assert decode_payload("heading", encode_heading(HEADING_EMPTY), None) == HEADING_EMPTY
    assert decode_payload("mag", mag_to_json(MAG).decode(), None) == MAG  # str -> JSON
    raises_wire(decode_payload, "compass", b"{}", None, match="unknown payload kind")
    raises_wire(decode_payload, 9, b"{}", None, match="unknown payload kind")
    raises_wire(decode_payload, "mag", encode_accel(ACCEL), None, match="wrong kind")
    raises_wire(decode_payload, "mag", None, None, match="must be bytes")
    raises_wire(decode_payload, "mag", b"{" + b" " * MAX_PAYLOAD, None, match="too large")


def test_encode_payload_and_schemas():
    assert binary_encoding("mag") == "zenoh/bytes;" + SCHEMA_MAG == "zenoh/bytes;magsphere.mag/1"
    assert binary_encoding(2).endswith(SCHEMA_ACCEL)
    assert binary_encoding("gyro").endswith(SCHEMA_GYRO)
    assert binary_encoding("heading").endswith(SCHEMA_HEADING)
    for obj in (MAG, ACCEL, GYRO, HEADING, HEADING_EMPTY):
        kind = {MagSample: "mag", AccelSample: "accel", GyroSample: "gyro",
                HeadingOutput: "heading"}[type(obj)]
        data, enc = encode_payload(obj, "json")
        assert enc == ENCODING_JSON and decode_payload(kind, data, enc) == obj
        data, enc = encode_payload(obj, "binary")
        assert enc == binary_encoding(kind)
        assert decode_payload(kind, data, enc) == decode_any(data)
    raises_wire(encode_payload, MAG, "xml", match="'json' or 'binary'")
    raises_wire(encode_payload, {"t": 1}, "json", match="cannot encode dict")


# ---------------------------------------------------------------------------
# calibration record and status


def test_calibration_round_trip():
    cal = make_calibration(extra={"vehicle": "v1"})
    data = calibration_to_json(cal)
    rec = json.loads(data)
    assert rec["format"] == "magsphere.calibration/1" and rec["state"] == "accepted"
    assert rec["vehicle"] == "v1"
    back = calibration_from_json(data)
    np.testing.assert_array_equal(back.offset, cal.offset)
    np.testing.assert_array_equal(back.matrix, cal.matrix)
    assert back.field_strength == cal.field_strength and back.units == cal.units
    assert back.seed_model == cal.seed_model and back.quality == cal.quality
    assert back.created == cal.created and back.extra == {"vehicle": "v1"}
    assert calibration_from_json(data.decode()).convention == "symmetric"
    pretty = calibration_to_json(cal, indent=2)
    assert b"\n" in pretty and json.loads(pretty) == rec


def test_calibration_non_finite_becomes_null():
    cal = make_calibration(
        quality=FitQuality(samples=10, coverage=math.nan, fit_error=0.01, condition=math.inf,
                           positive_definite=True),
        extra={"note": [1.0, math.nan, -math.inf], "np": np.float32(2.5),
               "arr": np.array([1.0, np.nan]), "flag": np.bool_(True), "n": np.int64(4)},
    )
    data = calibration_to_json(cal)
    assert b"NaN" not in data and b"Infinity" not in data
    rec = json.loads(data)
    assert rec["quality"]["coverage"] is None and rec["quality"]["condition"] is None
    assert rec["note"] == [1.0, None, None] and rec["np"] == 2.5
    assert rec["arr"] == [1.0, None] and rec["flag"] is True and rec["n"] == 4


def test_calibration_from_json_errors():
    good = to_record(make_calibration())
    cases = [
        ("{not json", "invalid JSON"),
        ("[]", "expected a JSON object"),
        (json.dumps({**good, "format": "other/1"}), "format"),
        (json.dumps({k: v for k, v in good.items() if k != "offset"}), "offset"),
        (json.dumps({**good, "matrix": [[1, 0], [0, 1]]}), "matrix"),
        (json.dumps({**good, "field_strength": True}), "field_strength"),
        (json.dumps({**good, "state": "rejected"}), "state"),
        (json.dumps({**good, "convention": "other"}), "convention"),
        (json.dumps({**good, "model": [1]}), "model"),
        (json.dumps(good).replace("50.0", "NaN", 1), "NaN"),
    ]
    for text, match in cases:
        err = raises_wire(calibration_from_json, text, match=match)
        assert str(err).startswith("calibration JSON: ")
    err = raises_wire(calibration_from_json, json.dumps({**good, "offset": [1, 2]}))
    assert isinstance(err.__cause__, CalibrationError)
    raises_wire(calibration_to_json, good, match="expected Calibration")


def test_status_json():
    status = {
        "state": EstimatorState.ACCEPTED, "received": np.int64(100), "used": 90,
        "dropped": {"non_finite": 3, "outlier": 7}, "rate_hz": math.nan,
        "offset": np.array([1.0, 2.0, 3.0]), "ok": np.bool_(False), "fallback": FitModel.PLANE,
        "ratio": np.float64(0.5), "ids": (1, 2), 5: "five",
    }
    data = status_to_json(status)
    assert b"NaN" not in data
    back = status_from_json(data)
    assert back == {
        "state": "accepted", "received": 100, "used": 90,
        "dropped": {"non_finite": 3, "outlier": 7}, "rate_hz": None,
        "offset": [1.0, 2.0, 3.0], "ok": False, "fallback": "plane", "ratio": 0.5,
        "ids": [1, 2], "5": "five",
    }
    raises_wire(status_to_json, [1, 2], match="expected dict")
    raises_wire(status_to_json, {"x": object()}, match=r"status\.x is a object")
    raises_wire(status_to_json, {(1, 2): 3}, match="not a string")
    raises_wire(status_from_json, '{"rate": NaN}', match="NaN")


# ---------------------------------------------------------------------------
# property tests

ALL_DECODERS = BINARY_DECODERS + JSON_DECODERS + [
    calibration_from_json,
    lambda d: decode_payload("mag", d, None),
    lambda d: decode_payload("heading", d, None),
    lambda d: decode_payload("accel", d, "application/json"),
    lambda d: decode_payload("gyro", d, "zenoh/bytes;magsphere.gyro/1"),
]


def _decoded_or_wire_error(dec, data) -> None:
    try:
        out = dec(data)
    except WireError as exc:
        assert str(exc)  # a message, always
        return
    assert_valid(out)


@st.composite
def mutated_frames(draw) -> bytes:
    frame = bytearray(draw(st.sampled_from(VALID_FRAMES)))
    ops = draw(st.lists(st.sampled_from(["flip", "set", "truncate", "extend", "float"]),
                        min_size=1, max_size=4))
    for op in ops:
        if op == "flip" and frame:
            frame[draw(st.integers(0, len(frame) - 1))] ^= draw(st.integers(1, 255))
        elif op == "set" and frame:
            frame[draw(st.integers(0, len(frame) - 1))] = draw(st.integers(0, 255))
        elif op == "truncate":
            del frame[draw(st.integers(0, len(frame))):]
        elif op == "extend":
            frame += draw(st.binary(min_size=1, max_size=16))
        elif op == "float" and len(frame) >= 8:
            value = draw(st.sampled_from([math.nan, math.inf, -math.inf, 3.4e38, -0.0]))
            struct.pack_into("<f", frame, draw(st.integers(4, len(frame) - 4)), value)
    return bytes(frame)


_FUZZ = settings(max_examples=250, deadline=None,
                 suppress_health_check=[HealthCheck.too_slow])


@_FUZZ
@given(data=st.one_of(st.binary(max_size=200), mutated_frames()))
def test_property_any_bytes_decode_or_wire_error(data):
    for dec in ALL_DECODERS:
        _decoded_or_wire_error(dec, data)


json_scalars = (st.none() | st.booleans() | st.integers(-(2**40), 2**40)
                | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=8)
                | st.sampled_from(["accepted", "collecting", "uT", "raw", "rejected"]))
json_values = st.recursive(
    json_scalars,
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=5), c, max_size=4),
    max_leaves=10,
)
near_vector = st.one_of(
    json_values, st.lists(st.floats(), min_size=2, max_size=4),
    st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=3, max_size=3),
)
_KEYS = ["t", "seq", "field", "accel", "gyro", "heading_deg", "true_heading_deg",
         "uncertainty_deg", "state", "units", "level_assumed", "sensor_id"]
near_valid_objects = st.fixed_dictionaries(
    {}, optional={k: (near_vector if k in ("field", "accel", "gyro") else json_values)
                  for k in _KEYS},
)
_GOOD_RECORD = to_record(make_calibration())


@st.composite
def near_valid_records(draw) -> dict:
    rec = json.loads(json.dumps(_GOOD_RECORD))
    for key in draw(st.lists(st.sampled_from(sorted(rec)), max_size=3)):
        if draw(st.booleans()):
            rec.pop(key, None)
        else:
            rec[key] = draw(json_values)
    return rec


json_texts = st.one_of(
    st.text(max_size=100),
    st.builds(json.dumps, json_values),
    st.builds(json.dumps, near_valid_objects),
    st.builds(json.dumps, near_valid_records()),
    st.sampled_from([p.decode() for p in VALID_JSON]).flatmap(
        lambda s: st.integers(0, len(s)).map(lambda i: s[:i])),  # truncations
)


@_FUZZ
@given(text=json_texts, as_bytes=st.booleans())
def test_property_json_ish_text_decode_or_wire_error(text, as_bytes):
    data = text.encode("utf-8", "surrogatepass") if as_bytes else text
    for dec in JSON_DECODERS + [calibration_from_json]:
        _decoded_or_wire_error(dec, data)
    if as_bytes:
        for dec in ALL_DECODERS:
            _decoded_or_wire_error(dec, data)
    try:
        status_from_json(data)
    except WireError:
        pass


finite = st.floats(allow_nan=False, allow_infinity=False)
finite32 = st.floats(allow_nan=False, allow_infinity=False, width=32)
seqs = st.integers(0, 2**32 - 1)
sensor_ids = st.integers(0, 2**16 - 1)


@settings(max_examples=200, deadline=None)
@given(cls=st.sampled_from([MagSample, AccelSample, GyroSample]), t=finite, seq=seqs,
       sid=sensor_ids, vec32=st.tuples(finite32, finite32, finite32),
       vec64=st.tuples(finite, finite, finite))
def test_property_vector_round_trip(cls, t, seq, sid, vec32, vec64):
    kind = {MagSample: "mag", AccelSample: "accel", GyroSample: "gyro"}[cls]
    s32 = cls(t, seq, vec32, sid)
    data, enc = encode_payload(s32, "binary")
    assert len(data) == 30
    assert decode_payload(kind, data, enc) == s32  # float32 values survive exactly
    assert decode_any(data) == s32
    s64 = cls(t, seq, vec64, sid)
    data, enc = encode_payload(s64, "json")
    assert decode_payload(kind, data, enc) == s64  # JSON keeps float64 exactly
    assert decode_payload(kind, data, None) == s64


@settings(max_examples=200, deadline=None)
@given(t=finite, seq=seqs, h=st.none() | finite32, th=st.none() | finite32,
       u=st.none() | finite32, state=st.sampled_from(sorted(wire.STATE_CODES)),
       fld=st.none() | st.tuples(finite32, finite32, finite32),
       units=st.sampled_from(["raw", "uT", "nT", "G", "mG"]), level=st.booleans())
def test_property_heading_round_trip(t, seq, h, th, u, state, fld, units, level):
    out = HeadingOutput(t, seq, h, th, u, state, fld, units, level)
    data = encode_heading(out)
    assert len(data) == 43
    assert decode_heading(data) == out
    assert decode_any(data) == out
    assert heading_from_json(heading_to_json(out)) == out


# --------------------------------------------------------------------------
# fast paths (the service's hot path) against the strict decoders/encoders

_json_values = st.one_of(
    st.none(), st.booleans(), st.integers(-2**40, 2**40),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=4),
    st.lists(st.one_of(st.integers(-5, 5), st.floats(allow_nan=False), st.booleans(),
                       st.text(max_size=2)), max_size=4),
)
_mag_like = st.dictionaries(
    st.sampled_from(["t", "seq", "field", "accel", "sensor_id", "extra", "t\"", "f"]),
    _json_values, max_size=6,
)


def _strict(fn, *args):
    try:
        return ("ok", fn(*args))
    except WireError as exc:
        return ("error", str(exc))


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(obj=_mag_like, dup=st.booleans(), spaced=st.booleans())
def test_fast_json_decoder_agrees_with_the_strict_one(obj, dup, spaced):
    """The fast path returns exactly what the strict decoder returns, or hands over
    (None) -- in particular for every payload the strict decoder refuses."""
    text = json.dumps(obj, separators=(", ", ": ") if spaced else (",", ":"))
    if dup and obj:  # a duplicated key: json.loads would silently keep the last one
        k = next(iter(obj))
        text = text[:-1] + "," + json.dumps(k) + ":1}"
    data = text.encode()
    strict = _strict(wire._vec_from_json_strict, wire.KIND_MAG, data)
    fast = wire._vec_from_json_fast(wire.KIND_MAG, data)
    if strict[0] == "error":
        assert fast is None, (text, strict)
    elif fast is not None:
        assert fast == strict[1]
    via_service = _strict(wire.decode_payload, "mag", data, ENCODING_JSON)
    assert via_service == strict


def test_fast_json_decoder_takes_the_common_frame():
    m = MagSample(1.5, 7, (12.25, -3.5, 40.0), 3)
    assert wire._vec_from_json_fast(wire.KIND_MAG, wire.mag_to_json(m)) == m
    # and refuses what it must not take silently
    dup = b'{"t":1.5,"seq":7,"seq":8,"field":[1,2,3]}'
    assert wire._vec_from_json_fast(wire.KIND_MAG, dup) is None
    with pytest.raises(WireError, match="duplicate key"):
        wire.decode_payload("mag", dup, ENCODING_JSON)
    for bad in (b'{"t":NaN,"seq":1,"field":[1,2,3]}', b'{"t":1e999,"seq":1,"field":[1,2,3]}',
                b'{"t":1,"seq":true,"field":[1,2,3]}', b'{"t":1,"seq":1,"field":[1,2,3,4]}'):
        assert wire._vec_from_json_fast(wire.KIND_MAG, bad) is None
        with pytest.raises(WireError):
            wire.decode_payload("mag", bad, ENCODING_JSON)


@settings(max_examples=300, deadline=None)
@given(t=st.floats(allow_nan=True, allow_infinity=True), seq=st.integers(0, 2**32 - 1),
       xyz=st.tuples(*[st.floats(allow_nan=True, allow_infinity=True, width=32)] * 3),
       sid=st.integers(0, 2**16 - 1), version=st.sampled_from([WIRE_VERSION, 2]))
def test_fast_binary_decoder_agrees_with_the_strict_one(t, seq, xyz, sid, version):
    b = bytearray(struct.pack("<2sBBdIHfff", b"MS", WIRE_VERSION, 1, t, seq, sid, *xyz))
    b[2] = version
    data = bytes(b)
    strict = _strict(wire.decode_mag, data)
    assert _strict(wire.decode_payload, "mag", data, wire.binary_encoding("mag")) == strict
    assert _strict(wire.decode_payload, "mag", data, None) == strict
    fast = wire._decode_vec_fast(wire.KIND_MAG, data)
    assert fast is None if strict[0] == "error" else fast in (None, strict[1])


_out_values = st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True),
                        st.floats(-400, 400), st.integers(-3, 3))


@settings(max_examples=400, deadline=None)
@given(t=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(0, 9)),
       seq=st.integers(-1, 2**32), h=_out_values, th=_out_values, u=_out_values,
       field=st.one_of(st.none(), st.tuples(*[_out_values] * 3),
                       st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3))),
       state=st.sampled_from(["accepted", "collecting", "bogus"]),
       units=st.sampled_from(["uT", "raw", "nT", "furlong", ""]), level=st.booleans())
def test_fast_heading_encoders_agree_with_the_strict_ones(t, seq, h, th, u, field, state,
                                                          units, level):
    out = HeadingOutput(t, seq, h, th, u, state, field, units, level)
    strict = _strict(wire._encode_heading_strict, out)
    fast = wire._encode_heading_fast(out)
    if strict[0] == "error":
        assert fast is None
    elif fast is not None:
        assert fast == strict[1]
    assert _strict(wire.encode_heading, out) == strict
    strict_json = _strict(wire._heading_to_json_strict, out)
    fast_json = wire._heading_json_fast(out)
    if strict_json[0] == "error":
        assert fast_json is None
    elif fast_json is not None:  # same document (the spacing may differ)
        assert json.loads(fast_json) == json.loads(strict_json[1])
    # the compensated form: the heading's t, seq, field, units and state, or an error
    # when one of those cannot be written
    part = HeadingOutput(t, seq, None, None, None, state, field, units, level)
    strict_part = _strict(wire._heading_to_json_strict, part)
    comp = _strict(wire.compensated_to_json, out)
    assert comp[0] == strict_part[0]
    if comp[0] == "ok":
        full = json.loads(strict_part[1])
        assert json.loads(comp[1]) == {k: full[k] for k in ("t", "seq", "field", "units",
                                                             "state")}


def test_fast_paths_take_the_common_case():
    """The fast paths accept a plain frame and output (and agree with the strict ones):
    a fast path that always handed over would pass the agreement tests above."""
    m = MagSample(1.5, 7, (12.25, -3.5, 40.0), 3)
    assert wire._decode_vec_fast(wire.KIND_MAG, wire.encode_mag(m)) == m
    out = HeadingOutput(1.25, 9, 123.5, 125.0, 0.25, "accepted", (20.0, -5.5, 40.0), "uT",
                        False)
    fast = wire._encode_heading_fast(out)
    assert fast is not None and fast == wire._encode_heading_strict(out)
    fast_json = wire._heading_json_fast(out)
    assert fast_json is not None
    assert json.loads(fast_json) == json.loads(wire._heading_to_json_strict(out))


def test_heading_encoders_treat_an_int_level_flag_like_the_strict_path():
    """level_assumed given as 1/0: the fast paths hand over, the frame is the strict one."""
    for level in (1, 0):
        out = HeadingOutput(1.0, 1, 10.0, None, 0.1, "accepted", (1.0, 2.0, 3.0), "uT", level)
        assert wire.encode_heading(out) == wire._encode_heading_strict(out)
        assert json.loads(wire.heading_to_json(out)) == json.loads(
            wire._heading_to_json_strict(out))
