"""Every published heading carries the sample's own sigma and disturbance flag (issue 12).

The output stage (``online.output_stage``) is wired into the service path
(``VehiclePipeline``) and ``replay``; these tests check what reaches the outputs:
the wire forms (JSON, binary, CAN) of ``disturbed`` and the field covariance, the
replay CSV, the calibration spread that a record carries across a warm start, and
the coverage of replay's per-sample sigma against the simulator's truth. No
network (CAN through the codec only); the service over Zenoh is in
``test_service_output.py``.
"""

from __future__ import annotations

import copy
import csv
import json
import math

import numpy as np
import pytest
from magsphere.online import OnlineCalibrator
from magsphere.online.config import EstimatorConfig
from magsphere.online.output_stage import HeadingOutputStage
from magsphere.online.record import RecordError, RecordReason, from_record, to_record
from magsphere.online.spread_record import SPREAD_KEY, spread_for
from magsphere.online.types import AccelSample, HeadingOutput, MagSample
from magsphere.transport import wire
from magsphere.transport.can_io import CanCodec

from magsphere import sim
from magsphere.cli import main
from magsphere.persistence import load_calibration
from magsphere.vehicle import VehiclePipeline, VehicleSettings

F = 50.0


def _out(disturbed: bool, cov=None) -> HeadingOutput:
    return HeadingOutput(3.5, 41, 210.25, None, 1.75, "accepted", (20.0, -5.0, 40.0), "uT",
                         False, disturbed, cov)


def _wrap(d):
    return (np.asarray(d, dtype=float) + 180.0) % 360.0 - 180.0


# --------------------------------------------------------------------------- wire


@pytest.mark.parametrize("disturbed", [False, True])
def test_disturbed_round_trips_json_and_binary(disturbed: bool) -> None:
    out = _out(disturbed)
    assert json.loads(wire.heading_to_json(out))["disturbed"] is disturbed
    assert wire.heading_from_json(wire.heading_to_json(out)).disturbed is disturbed
    frame = wire.encode_heading(out)
    assert frame[2] == wire.HEADING_VERSION == 2
    assert bool(frame[16] & wire.FLAG_DISTURBED) is disturbed
    back = wire.decode_heading(frame)
    assert back.disturbed is disturbed and back.uncertainty_deg == pytest.approx(1.75)
    assert wire.decode_payload("heading", frame, wire.binary_encoding("heading")) == back


def test_heading_json_without_disturbed_reads_as_not_disturbed() -> None:
    obj = json.loads(wire.heading_to_json(_out(True)))
    del obj["disturbed"]  # a sender that predates the flag
    assert wire.heading_from_json(json.dumps(obj)).disturbed is False
    obj["disturbed"] = 1  # not a JSON bool
    with pytest.raises(wire.WireError, match="disturbed must be true or false"):
        wire.heading_from_json(json.dumps(obj))


def test_compensated_json_carries_the_covariance() -> None:
    cov = (0.04, 0.001, 0.0, 0.001, 0.05, 0.0, 0.0, 0.0, 0.09)
    got = json.loads(wire.compensated_to_json(_out(False, cov)))
    assert got["covariance"] == pytest.approx(list(cov))
    assert "covariance" not in json.loads(wire.compensated_to_json(_out(False)))
    with pytest.raises(wire.WireError, match="field_covariance"):
        wire.compensated_to_json(_out(False, (1.0,) * 8))


@pytest.mark.parametrize("disturbed", [False, True])
def test_disturbed_round_trips_can(disturbed: bool) -> None:
    codec = CanCodec()
    msg = codec.encode_heading(_out(disturbed))
    values = codec.db.decode_message(msg.arbitration_id, msg.data)
    assert values["disturbed"] == int(disturbed)
    assert values["uncertainty"] == pytest.approx(1.75)
    assert values["heading_valid"] == 1 and values["level_assumed"] == 0


def test_can_dbc_without_the_disturbed_signal_still_works(tmp_path) -> None:
    """A DBC written before the signal (a user's copy): frames are still sent."""
    from magsphere.transport.can_io import DEFAULT_DBC_PATH

    text = open(DEFAULT_DBC_PATH).read()
    old = "\n".join(ln for ln in text.splitlines() if " disturbed " not in ln) + "\n"
    path = tmp_path / "old.dbc"
    path.write_text(old)
    codec = CanCodec(path)
    values = codec.db.decode_message(0x110, codec.encode_heading(_out(True)).data)
    assert "disturbed" not in values and values["heading_valid"] == 1


# --------------------------------------------------------------------------- spread


def _fit(rec) -> OnlineCalibrator:
    est = OnlineCalibrator(field_strength=F)
    est.update_many(rec.raw, rec.accel)
    est.finish()
    assert est.calibration is not None
    return est


@pytest.fixture(scope="module")
def tumble():
    rng = np.random.default_rng(1201)
    dist = sim.Distortion.random(rng, F)
    return sim.tumble(2500, rng, distortion=dist, noise_rel=0.005), dist, rng


def test_a_calibration_carries_its_spread_through_the_record(tumble) -> None:
    rec, _, _ = tumble
    cal = _fit(rec).calibration
    assert SPREAD_KEY in cal.extra
    spread, fallback = spread_for(cal, 1.0)
    assert not fallback and spread.d.shape == (9, 3, 4) and np.any(spread.d != 0)
    back = from_record(json.loads(json.dumps(to_record(cal))))
    again, fallback = spread_for(back, 1.0)
    assert not fallback
    np.testing.assert_allclose(again.d, spread.d, rtol=0, atol=0)


@pytest.mark.parametrize("value, reason", [
    ({"steps": []}, RecordReason.BAD_SHAPE),
    ({"steps": [[0.0] * 11]}, RecordReason.BAD_SHAPE),
    ({"steps": [[0.0] * 12] * 10}, RecordReason.BAD_SHAPE),
    ({"steps": [[0.0] * 11 + ["x"]]}, RecordReason.NOT_NUMBER),
    ({"steps": [[0.0] * 11 + [1e300]]}, RecordReason.OUT_OF_RANGE),
    ([1, 2], RecordReason.NOT_OBJECT),
])
def test_a_bad_spread_in_a_record_is_refused(tumble, value, reason) -> None:
    rec = json.loads(json.dumps(to_record(_fit(tumble[0]).calibration)))
    bad = copy.deepcopy(rec)
    bad[SPREAD_KEY] = value
    with pytest.raises(RecordError) as info:
        from_record(bad)
    assert info.value.reason is reason


def _settings(state_dir, **kw) -> VehicleSettings:
    base = dict(vehicle="v1", state_dir=str(state_dir), field_strength=F, units="uT",
                convention="symmetric", estimator=EstimatorConfig(), use_gyro=False,
                declination_deg=None, pair_max_gap_s=0.2)
    base.update(kw)
    return VehicleSettings(**base)


def _drive(p: VehiclePipeline, rec, t0: float):
    outs = []
    for i in range(len(rec)):
        t = t0 + float(rec.t_s[i])
        p.on_accel(AccelSample(t, i, rec.accel[i]))
        outs.append(p.on_mag(MagSample(t, i, rec.raw[i])))
    return outs


def test_warm_start_keeps_the_spread_and_its_sigma(tumble, tmp_path) -> None:
    rec, dist, _ = tumble
    p = VehiclePipeline(_settings(tmp_path))
    _drive(p, rec, 0.0)
    p.persist_if_due()
    stored = load_calibration(p.state_path)
    assert stored is not None and SPREAD_KEY in stored.extra
    probe = sim.tumble(400, np.random.default_rng(77), distortion=dist, noise_rel=0.005)
    warm = VehiclePipeline(_settings(tmp_path))
    assert warm.estimator.calibration is not None
    outs = _drive(warm, probe, 1000.0)
    assert warm.spread_fallbacks == 0
    # the same calibration with its spread dropped (an older record): the fallback
    old = dict(stored.extra)
    del old[SPREAD_KEY]
    bare = VehiclePipeline(_settings(None))
    bare.estimator.calibration = type(stored)(**{**_fields(stored), "extra": old})
    bare_outs = _drive_fixed(bare, probe, 1000.0)
    assert bare.spread_fallbacks == 1
    cal_part = [warm.stage._spread.d.shape[0], bare.stage._spread.d.shape[0]]
    assert cal_part == [9, 3]
    s_warm = np.array([o.uncertainty_deg for o in outs if o.uncertainty_deg is not None])
    s_bare = np.array([o.uncertainty_deg for o in bare_outs if o.uncertainty_deg is not None])
    assert len(s_warm) > 300 and len(s_bare) > 300
    # the warm start's sigma is the fit's (finite, not the 1-degree fallback), and the
    # fallback is stated and larger, never a calibration taken as exact
    assert np.median(s_bare) > np.median(s_warm) > 0.0


def _fields(cal) -> dict:
    import dataclasses

    return {f.name: getattr(cal, f.name) for f in dataclasses.fields(cal)}


def _drive_fixed(p: VehiclePipeline, rec, t0: float):
    """Headings with the calibration set on the estimator kept (no fitting)."""
    cal = p.estimator.calibration
    outs = []
    for i in range(len(rec)):
        t = t0 + float(rec.t_s[i])
        acc = AccelSample(t, i, rec.accel[i])
        outs.append(p._heading(MagSample(t, i, rec.raw[i]), cal, acc))
    return outs


# --------------------------------------------------------------------------- replay


def _write_log(path, rec, gyro=None):
    cols = [rec.t_s[:, None], rec.raw, rec.accel] + ([gyro] if gyro is not None else [])
    names = "t,mx,my,mz,ax,ay,az" + (",gx,gy,gz" if gyro is not None else "")
    np.savetxt(path, np.hstack(cols), delimiter=",", header=names, comments="", fmt="%.17g")
    return path


def _replay(tmp_path, rec, gyro=None, name="in"):
    src = _write_log(tmp_path / f"{name}.csv", rec, gyro)
    out = tmp_path / f"{name}-out.csv"
    assert main(["replay", str(src), "--output", str(out), "--field-strength", str(F)]) == 0
    with open(out, newline="") as fh:
        return list(csv.DictReader(fh))


def _column(rows, key):
    return np.array([float(r[key]) if r[key] != "" else math.nan for r in rows])


def test_replay_sigma_covers_the_true_error_on_a_tumble(tmp_path) -> None:
    """95 % of the truth's errors within 1.96 sigma after convergence, as the
    sigma says (the per-calibration constant of before covered 12-16 %)."""
    rng = np.random.default_rng(4)
    rec = sim.tumble(3000, rng, distortion=sim.Distortion.random(rng, F), noise_rel=0.005)
    rows = _replay(tmp_path, rec)
    h, s, t = _column(rows, "heading_deg"), _column(rows, "uncertainty_deg"), _column(rows, "t")
    first = int(np.argmax(np.isfinite(h)))
    conv = (t >= t[first] + 20.0) & np.isfinite(h)
    assert conv.sum() > 1000
    err = _wrap(h - rec.yaw_deg)[conv]
    coverage = float(np.mean(np.abs(err) <= 1.96 * s[conv]))
    assert 0.9 <= coverage <= 0.99, coverage
    # per sample: it follows the attitude (not one number per calibration)
    assert len(np.unique(np.round(s[conv], 6))) > 100


def test_replay_csv_flags_a_burst_and_keeps_its_columns(tmp_path) -> None:
    rng = np.random.default_rng(5)
    rec = sim.figure8(3000, rng, distortion=sim.Distortion.random(rng, F), noise_rel=0.005)
    rec = sim.add_burst(rec, 40.0, 5.0, 0.3, rng)
    rows = _replay(tmp_path, rec)
    assert list(rows[0]) == ["t", "state", "heading_deg", "cx", "cy", "cz", "offset_x",
                             "offset_y", "offset_z", "uncertainty_deg", "model", "disturbed"]
    flag = np.array([r["disturbed"] == "1" for r in rows])
    assert {r["disturbed"] for r in rows} <= {"0", "1", ""}
    h, s = _column(rows, "heading_deg"), _column(rows, "uncertainty_deg")
    burst = rec.disturbed
    assert flag[burst].mean() > 0.9
    assert flag[~burst & np.isfinite(h)].mean() < 0.05
    # inflated where flagged: the sigma says the heading is not to be trusted there
    assert np.median(s[burst]) > 5.0 * np.median(s[~burst & np.isfinite(s)])


def test_replay_uses_the_gyro_columns(tmp_path) -> None:
    """With gx,gy,gz each row is the stage's gyro-aided output for that sample (the
    same stage fed by hand), not the accelerometer-only one."""
    rng = np.random.default_rng(1)
    rec = sim.figure8(1500, rng, distortion=sim.Distortion.random(rng, F), noise_rel=0.005)
    gyro = sim.gyro_signal(rec, np.random.default_rng(101)).rate
    plain = _replay(tmp_path, rec, name="plain")
    aided = _replay(tmp_path, rec, gyro, name="aided")
    est = OnlineCalibrator(field_strength=F)
    stage = HeadingOutputStage()
    want_h, want_s = [], []
    for i in range(len(rec)):
        est.update(rec.raw[i], rec.accel[i])
        cal = est.calibration
        if cal is None:
            want_h.append(math.nan)
            want_s.append(math.nan)
            continue
        if cal is not stage.calibration:
            stage.set_calibration(cal, spread_for(cal, 1.0)[0])
        o = stage.update(float(rec.t_s[i]), cal.apply_body(rec.raw[i]), rec.accel[i], gyro[i])
        want_h.append(o.heading_deg)
        want_s.append(o.uncertainty_deg)
    h = _column(aided, "heading_deg")
    assert np.isfinite(h).sum() > 500
    assert np.array_equal(np.isfinite(h), np.isfinite(want_h))
    ok = np.isfinite(h)
    np.testing.assert_allclose(_wrap(h[ok] - np.array(want_h)[ok]), 0.0, atol=1e-3)
    np.testing.assert_allclose(_column(aided, "uncertainty_deg"), want_s, rtol=1e-4,
                               atol=1e-6)
    assert np.nanmax(np.abs(_wrap(h - _column(plain, "heading_deg")))) > 0.1


def test_ros2_calibrated_field_covariance_is_the_samples_own() -> None:
    """imu/mag_calibrated: the output's FRD covariance (uT^2) as FLU in T^2."""
    import types

    from magsphere.ros2_frontend import Ros2Frontend

    cov = (4.0, 0.5, 0.25, 0.5, 9.0, -0.75, 0.25, -0.75, 16.0)  # uT^2, FRD
    fake = types.SimpleNamespace(scale=1e6, _sigma=0.3)  # uT per T; the fallback sigma
    got = np.array(Ros2Frontend._field_covariance(fake, _out(False, cov))).reshape(3, 3)
    r = np.diag([1.0, -1.0, -1.0])  # FRD <-> FLU
    np.testing.assert_allclose(got, r @ np.array(cov).reshape(3, 3) @ r.T * 1e-12, rtol=1e-12)
    iso = Ros2Frontend._field_covariance(fake, _out(False))  # none: the calibration's
    assert iso == pytest.approx((0.09e-12, 0, 0, 0, 0.09e-12, 0, 0, 0, 0.09e-12))


def test_the_former_gyro_table_still_loads_with_its_keys_moved(caplog) -> None:
    from magsphere.online.config import ConfigError

    from magsphere.service_config import config_from_document

    cfg = config_from_document({"gyro": {"bias_walk_rad_s": 3e-4, "gate_sigmas": 5.0,
                                         "max_rejections": 10}})
    assert cfg.output.stage.attitude.gyro_bias_walk_rad_s_rt_s == 3e-4
    assert cfg.output.stage.innovation_gate_sigmas == 5.0
    assert "max_rejections is no longer used" in caplog.text
    # the new name wins over the old one
    cfg = config_from_document({"gyro": {"gate_sigmas": 5.0},
                                "output": {"stage": {"innovation_gate_sigmas": 6.0}}})
    assert cfg.output.stage.innovation_gate_sigmas == 6.0
    with pytest.raises(ConfigError, match="gate_sigma"):
        config_from_document({"gyro": {"gate_sigma": 5.0}})
