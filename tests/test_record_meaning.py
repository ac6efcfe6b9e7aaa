"""Records are checked for meaning, not only syntax (issue 16, items 1 and 2).

Every reader of a record (warm start, ``--calibration``, a Zenoh reply) goes
through ``parse_record_json``/``from_record``: whatever the text, they return a
Calibration or raise RecordError with a reason code, never anything else.
"""

from __future__ import annotations

import copy
import json
import logging
import time

import numpy as np
import pytest
from magsphere.online import OnlineCalibrator
from magsphere.online.record import (
    MAX_RECORD_CHARS,
    RecordError,
    RecordReason,
    from_record,
    parse_record_json,
    record_from_json,
    to_record,
)
from magsphere.transport import wire

from magsphere import cli, sim, simulate
from magsphere.persistence import load_calibration, record_json
from magsphere.service import Frame, Service
from magsphere.service_config import ServiceConfig, ServiceSection

F = 50.0


def _cal(convention: str = "symmetric"):
    rng = np.random.default_rng(0)
    rec = sim.tumble(2000, rng, distortion=sim.Distortion.random(rng, F))
    est = OnlineCalibrator(field_strength=F, convention=convention)
    est.update_many(rec.raw, rec.accel)
    est.finish()
    return est.calibration


@pytest.fixture(scope="module")
def good() -> dict:
    return json.loads(record_json(to_record(_cal())))


@pytest.fixture(scope="module")
def good_seed() -> dict:
    return json.loads(record_json(to_record(_cal("seed"))))


def _text_with(good: dict, path: str, literal: str) -> str:
    """The record's JSON text with the value at ``path`` replaced by ``literal``."""
    marker = "__MARK__"
    rec = copy.deepcopy(good)
    node = rec
    keys = path.split(".")
    for k in keys[:-1]:
        node = node[int(k)] if isinstance(node, list) else node[k]
    last = keys[-1]
    if isinstance(node, list):
        node[int(last)] = marker
    else:
        node[last] = marker
    return json.dumps(rec).replace(f'"{marker}"', literal)


HOSTILE = [
    ("field_strength", "9" * 400, RecordReason.NUMBER_TOO_LONG),
    ("offset.0", "9" * 400, RecordReason.NUMBER_TOO_LONG),
    ("seed_model.kx", "9" * 400, RecordReason.NUMBER_TOO_LONG),
    ("offset.1", "9" * 5000, RecordReason.NUMBER_TOO_LONG),
    ("units", "[" * 100_000 + "]" * 100_000, RecordReason.TOO_DEEP),
    ("field_strength", "1e999", RecordReason.NOT_FINITE),
    ("field_strength", "NaN", RecordReason.NOT_JSON),
    ("units", '"\\ud800"', RecordReason.BAD_STRING),
    ("quality.samples", "1" + "0" * 30, RecordReason.OUT_OF_RANGE),
]


@pytest.mark.parametrize("path, literal, reason", HOSTILE,
                         ids=[f"{p}={lit[:12]}" for p, lit, _ in HOSTILE])
def test_hostile_text_is_refused_with_its_reason(good, tmp_path, path, literal, reason):
    text = _text_with(good, path, literal)
    with pytest.raises(RecordError) as ei:
        record_from_json(text)
    assert ei.value.reason is reason
    # the file reader (warm start and --calibration) refuses it with the same reason
    f = tmp_path / "v.calibration.json"
    f.write_text(text)
    with pytest.raises(RecordError) as ei:
        load_calibration(str(f))
    assert ei.value.reason is reason and str(f) in str(ei.value)
    # and a Zenoh reply decoder refuses it as a WireError, never anything else
    with pytest.raises(wire.WireError):
        wire.calibration_from_json(text.encode())


def test_oversized_and_non_json_text(tmp_path):
    with pytest.raises(RecordError) as ei:
        parse_record_json(" " * (MAX_RECORD_CHARS + 1))
    assert ei.value.reason is RecordReason.TOO_LARGE
    f = tmp_path / "big.json"
    f.write_text("[" + "1," * MAX_RECORD_CHARS + "1]")
    with pytest.raises(RecordError) as ei:
        load_calibration(str(f))
    assert ei.value.reason is RecordReason.TOO_LARGE
    f.write_bytes(b"\xff\xfe{}")
    with pytest.raises(RecordError) as ei:
        load_calibration(str(f))
    assert ei.value.reason is RecordReason.UNREADABLE
    with pytest.raises(RecordError) as ei:
        parse_record_json('{"a": 1, "a": 2}')
    assert ei.value.reason is RecordReason.NOT_JSON


def _reflect(r):
    r["matrix"] = (np.array(r["matrix"]) @ np.diag([1.0, 1.0, -1.0])).tolist()


def _asymmetric(r):
    r["matrix"][0][1] += 0.1 * abs(r["matrix"][0][0])


def _not_pd(r):
    m = np.array(r["matrix"])
    w, v = np.linalg.eigh(m)
    w[0] = -w[0]  # symmetric, one negative eigenvalue (a reflection along an axis)
    r["matrix"] = ((v * w) @ v.T).tolist()


SEMANTIC = [
    (_reflect, RecordReason.BAD_MATRIX, "symmetric"),
    (_asymmetric, RecordReason.BAD_MATRIX, "symmetric"),
    (_not_pd, RecordReason.BAD_MATRIX, "positive definite"),
    (lambda r: r["quality"].update(coverage=0), RecordReason.OUT_OF_RANGE, "coverage"),
    (lambda r: r["quality"].update(coverage=1.5), RecordReason.OUT_OF_RANGE, "coverage"),
    (lambda r: r["quality"].update(fit_error=99), RecordReason.OUT_OF_RANGE, "fit_error"),
    (lambda r: r["quality"].update(fit_error=-0.1), RecordReason.OUT_OF_RANGE, "fit_error"),
    (lambda r: r["quality"].update(samples=0), RecordReason.OUT_OF_RANGE, "samples"),
    (lambda r: r["quality"].update(condition=0.5), RecordReason.OUT_OF_RANGE, "condition"),
    (lambda r: r.update(heading_uncertainty_deg=-5), RecordReason.OUT_OF_RANGE, "uncertainty"),
    (lambda r: r.update(field_strength=0), RecordReason.OUT_OF_RANGE, "field_strength"),
    (lambda r: r.update(offset=[1e300, 0, 0]), RecordReason.OUT_OF_RANGE, "offset"),
    (lambda r: r.update(offset=[1, True, 0]), RecordReason.NOT_NUMBER, "offset"),
    (lambda r: r.update(units="\ud800"), RecordReason.BAD_STRING, "units"),
    (lambda r: r.update(note={"x": ["\udfff"]}), RecordReason.BAD_STRING, "note"),
    (lambda r: r.update(convention="mirror"), RecordReason.BAD_VALUE, "convention"),
    (lambda r: r.update(validity={"max_tilt_deg": -3}), RecordReason.OUT_OF_RANGE, "tilt"),
]


@pytest.mark.parametrize("edit, reason, words", SEMANTIC, ids=[w for _, _, w in SEMANTIC])
def test_meaningless_records_are_refused(good, edit, reason, words):
    from_record(copy.deepcopy(good))  # the untouched record is usable
    rec = copy.deepcopy(good)
    edit(rec)
    with pytest.raises(RecordError, match=words) as ei:
        from_record(rec)
    assert ei.value.reason is reason


def test_seed_convention_is_checked_against_its_own_model(good_seed):
    from_record(copy.deepcopy(good_seed))
    rec = copy.deepcopy(good_seed)
    rec["matrix"][1][0] *= 1.5  # no longer K^-1 of seed_model
    with pytest.raises(RecordError, match="K\\^-1") as ei:
        from_record(rec)
    assert ei.value.reason is RecordReason.BAD_MATRIX
    rec = copy.deepcopy(good_seed)
    rec["seed_model"]["kx"] = -rec["seed_model"]["kx"]
    with pytest.raises(RecordError) as ei:
        from_record(rec)
    assert ei.value.reason is RecordReason.OUT_OF_RANGE


def test_replay_with_a_corrupt_calibration_exits_2_not_a_traceback(good, tmp_path, capsys):
    cal = tmp_path / "cal.json"
    cal.write_text(_text_with(good, "field_strength", "9" * 400))
    log = tmp_path / "log.csv"
    rng = np.random.default_rng(2)
    rec = sim.tumble(50, rng)
    log.write_text("t,mx,my,mz\n" + "".join(
        f"{t},{m[0]},{m[1]},{m[2]}\n" for t, m in zip(rec.t_s, rec.raw, strict=True)))
    code = cli.main(["replay", str(log), "-o", str(tmp_path / "o.csv"),
                     "--calibration", str(cal)])
    assert code == 2
    assert "more than 40" in capsys.readouterr().err  # the reason, no traceback
    assert not (tmp_path / "o.csv").exists()


def test_fleet_serves_a_vehicle_with_a_corrupt_record_cold_logging_one_line(
        good, tmp_path, caplog):
    state = tmp_path / "state"
    state.mkdir()
    (state / "v9.calibration.json").write_text(_text_with(good, "offset.0", "9" * 400))
    cfg = ServiceConfig(service=ServiceSection(vehicle="*", state_dir=str(state),
                                               field_strength=F, reorder_window_s=0.0))

    class Sink:
        def __init__(self) -> None:
            self.outs = []

        def heading(self, vehicle, out) -> None:
            self.outs.append((vehicle, out))

        def calibration(self, vehicle, cal) -> None:
            pass

        def status(self, vehicle, status) -> None:
            pass

    sink = Sink()
    svc = Service(cfg, sinks=[sink])
    drive = simulate.make_drive("tumble", 1500, 10)
    with caplog.at_level(logging.INFO):
        for i in range(1500):
            m, _, _ = simulate.samples_at(drive, i)
            svc.process(Frame("mag", "v9", m, None, time.monotonic_ns()))
    assert len([o for v, o in sink.outs if v == "v9"]) == 1500
    assert svc.dropped.get("internal_error", 0) == 0
    assert svc.vehicles["v9"].estimator.calibration is not None  # cold start, then fitted
    errors = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(errors) == 1 and "v9" in errors[0].getMessage()
    assert errors[0].exc_info is None
    assert svc.vehicles["v9"].warm_start_error  # the reason is in the status
