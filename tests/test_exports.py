"""``magsphere export``: each target's own correction formula gives back our field.

The formulas below are written here from the autopilots' sources, not taken from
magsphere.exports:

- ArduPilot ``libraries/AP_Compass/AP_Compass_Backend.cpp``, ``correct_field``:
  ``mag += offsets; if (have_scale_factor) mag *= scale_factor; mag = mat * mag``
  with ``mat = Matrix3f(dia.x, odi.x, odi.y, odi.x, dia.y, odi.z, odi.y, odi.z, dia.z)``
  and ``have_scale_factor``: 1/1.5 <= scale <= 1.5. Field in milligauss.
- PX4 ``src/lib/sensor_calibration/Magnetometer.hpp``, ``Correct``:
  ``_rotation * (_scale * ((data + _power * _power_compensation) - _offset))``, with
  ``_scale`` = diag(SCALE) and ODIAG (X -> (0,1), Y -> (0,2), Z -> (1,2)) mirrored
  (``set_offdiagonal``). Field in gauss.
- ROS 2 (our YAML): ``corrected = matrix @ (raw - offset)``, tesla, REP 103 FLU.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from magsphere.online import OnlineCalibrator
from magsphere.online.record import to_record
from magsphere.online.types import Calibration, FitQuality, SeedModel

from magsphere import exports, sim
from magsphere.cli import main

RNG_SEED = 20261218
N_SAMPLES = 500
REL_TOL = 1e-6


# ----------------------------------------------------------------- the targets' formulas
def parse_parm(text: str) -> dict[str, float]:
    out = {}
    for line in text.splitlines():
        if line.strip() and not line.startswith("#"):
            name, value = line.split(",")
            out[name] = float(value)
    return out


def ardupilot_correct(p: dict[str, float], mag_mgauss: np.ndarray, n: str = "") -> np.ndarray:
    ofs = np.array([p[f"COMPASS_OFS{n}_{a}"] for a in "XYZ"])
    dia = [p[f"COMPASS_DIA{n}_{a}"] for a in "XYZ"]
    odi = [p[f"COMPASS_ODI{n}_{a}"] for a in "XYZ"]
    scale = p[f"COMPASS_SCALE{n}"]
    mag = mag_mgauss + ofs
    if 1.0 / 1.5 <= scale <= 1.5:
        mag = mag * scale
    mat = np.array([[dia[0], odi[0], odi[1]], [odi[0], dia[1], odi[2]], [odi[1], odi[2], dia[2]]])
    return mag @ mat.T


def parse_qgc(text: str) -> dict[str, float]:
    out = {}
    for line in text.splitlines():
        if line.strip() and not line.startswith("#"):
            sys_id, comp_id, name, value, ptype = line.split("\t")
            assert (sys_id, comp_id, ptype) == ("1", "1", "9")
            out[name] = float(value)
    return out


def px4_correct(p: dict[str, float], data_gauss: np.ndarray, n: int = 0) -> np.ndarray:
    q = f"CAL_MAG{n}_"
    offset = np.array([p[q + "XOFF"], p[q + "YOFF"], p[q + "ZOFF"]])
    scale = np.diag([p[q + "XSCALE"], p[q + "YSCALE"], p[q + "ZSCALE"]])
    od = (p[q + "XODIAG"], p[q + "YODIAG"], p[q + "ZODIAG"])
    scale[0, 1] = scale[1, 0] = od[0]
    scale[0, 2] = scale[2, 0] = od[1]
    scale[1, 2] = scale[2, 1] = od[2]
    rotation, power, power_comp = np.eye(3), 0.0, np.zeros(3)
    return ((data_gauss + power * power_comp) - offset) @ scale.T @ rotation.T


def ros_correct(text: str, raw_flu_t: np.ndarray) -> np.ndarray:
    c = yaml.safe_load(text)["/**"]["ros__parameters"]["calibration"]
    assert c["units"] == "T" and c["frame"] == "FLU"
    mat = np.array(c["matrix"]).reshape(3, 3)
    return (raw_flu_t - np.array(c["offset"])) @ mat.T


# ----------------------------------------------------------------- fixtures
def _random_calibration(rng, units="uT", gain=1.0) -> Calibration:
    """A symmetric positive definite soft iron and a hard iron of a few field strengths."""
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    mat = gain * (q @ np.diag(rng.uniform(0.8, 1.25, 3)) @ q.T)
    return Calibration(
        offset=rng.uniform(-120.0, 120.0, 3), matrix=mat, field_strength=50.0, units=units,
        convention="symmetric", seed_model=SeedModel(1.0, 1.0, 1.0, 0.0, 0.0, 0.0),
        quality=FitQuality(1000, 0.9, 0.01, 10.0, True), created="2026-12-18T14:00:00+00:00",
    )


@pytest.fixture(scope="module")
def fitted() -> Calibration:
    """A real fit (tumble with an accelerometer: it has an alignment)."""
    rng = np.random.default_rng(RNG_SEED)
    rec = sim.tumble(3000, rng, distortion=sim.Distortion.random(rng, 50.0))
    est = OnlineCalibrator(field_strength=50.0)
    est.update_many(rec.raw, rec.accel)
    est.finish()
    assert est.calibration is not None
    return est.calibration


def _write(tmp_path, cal: Calibration, name="cal.json", **extra) -> str:
    rec = to_record(cal)
    rec.update(extra)
    path = tmp_path / name
    path.write_text(json.dumps(rec), encoding="utf-8")
    return str(path)


def _export(capsys, path, *args) -> tuple[int, str, str]:
    code = main(["export", path, *args])
    out, err = capsys.readouterr()
    return code, out, err


def _samples(cal: Calibration, rng) -> np.ndarray:
    return cal.offset + rng.normal(scale=60.0, size=(N_SAMPLES, 3))


def _rel_err(got: np.ndarray, want: np.ndarray) -> float:
    return float(np.max(np.linalg.norm(got - want, axis=1) / np.linalg.norm(want, axis=1)))


# ----------------------------------------------------------------- round trips
@pytest.mark.parametrize("which", ["fitted", "random0", "random1", "random2"])
def test_ardupilot_round_trip(tmp_path, capsys, fitted, which):
    rng = np.random.default_rng(hash(which) % 2**32)
    cal = fitted if which == "fitted" else _random_calibration(rng)
    path = _write(tmp_path, cal, raw_units="uT")
    out_path = tmp_path / "compass.parm"
    code, _, err = _export(capsys, path, "--format", "ardupilot", "--output", str(out_path))
    assert code == 0, err
    params = parse_parm(out_path.read_text())
    assert set(params) == {f"COMPASS_{k}_{a}" for k in ("OFS", "DIA", "ODI") for a in "XYZ"} | {
        "COMPASS_SCALE"}
    raw = _samples(cal, rng)
    got = ardupilot_correct(params, raw * 10.0)  # uT -> mG, as the driver delivers it
    want = cal.apply(raw) * 10.0
    assert _rel_err(got, want) < REL_TOL


def test_ardupilot_second_instance_and_alignment_note(tmp_path, capsys, fitted):
    path = _write(tmp_path, fitted, raw_units="uT")
    code, out, err = _export(capsys, path, "--format", "ardupilot", "--instance", "1")
    assert code == 0, err
    params = parse_parm(out)
    assert "COMPASS_OFS2_X" in params and "COMPASS_SCALE2" in params
    assert not any(k.startswith("COMPASS_OFS_") for k in params)
    rng = np.random.default_rng(1)
    raw = _samples(fitted, rng)
    assert _rel_err(ardupilot_correct(params, raw * 10.0, "2"), fitted.apply(raw) * 10.0) < REL_TOL
    # the alignment cannot go into a symmetric matrix: said in the file and on stderr
    assert fitted.alignment is not None
    assert "alignment" in err and "# NOTE:" in out and "alignment" in out


@pytest.mark.parametrize("which", ["fitted", "random0", "random1"])
def test_px4_round_trip(tmp_path, capsys, fitted, which):
    rng = np.random.default_rng(hash(which) % 2**32)
    cal = fitted if which == "fitted" else _random_calibration(rng)
    path = _write(tmp_path, cal, raw_units="uT")
    code, out, err = _export(capsys, path, "--format", "px4", "--instance", "2")
    assert code == 0, err
    params = parse_qgc(out)
    assert len(params) == 9 and all(k.startswith("CAL_MAG2_") for k in params)
    raw = _samples(cal, rng)
    got = px4_correct(params, raw * 0.01, n=2)  # uT -> gauss
    assert _rel_err(got, cal.apply(raw) * 0.01) < REL_TOL


def test_ros_round_trip_in_tesla_flu(tmp_path, capsys, fitted):
    rng = np.random.default_rng(3)
    path = _write(tmp_path, fitted, raw_units="uT")
    code, out, err = _export(capsys, path, "--format", "ros")
    assert code == 0, err
    flu = np.diag([1.0, -1.0, -1.0])
    raw = _samples(fitted, rng)
    got = ros_correct(out, raw @ flu.T * 1e-6)
    assert _rel_err(got, fitted.apply(raw) @ flu.T * 1e-6) < REL_TOL
    c = yaml.safe_load(out)["/**"]["ros__parameters"]["calibration"]
    assert np.allclose(np.array(c["alignment"]).reshape(3, 3), flu @ fitted.alignment @ flu)
    assert c["field_strength"] == pytest.approx(50e-6)


def test_raw_units_record_with_stated_conversion(tmp_path, capsys):
    """units 'raw': F is in raw units; --raw-units G makes it gauss (PX4) / mG (ArduPilot)."""
    rng = np.random.default_rng(4)
    cal = _random_calibration(rng, units="raw", gain=1.0)
    cal = Calibration(offset=cal.offset * 0.004, matrix=cal.matrix, field_strength=0.5,
                      units="raw", convention="symmetric", seed_model=cal.seed_model,
                      quality=cal.quality)
    path = _write(tmp_path, cal)
    code, _, err = _export(capsys, path, "--format", "px4")
    assert code == 2 and "--raw-units" in err and "raw units" not in err.split(":")[0]
    code, out, err = _export(capsys, path, "--format", "px4", "--raw-units", "G")
    assert code == 0, err
    raw = cal.offset + rng.normal(scale=0.3, size=(N_SAMPLES, 3))
    assert _rel_err(px4_correct(parse_qgc(out), raw), cal.apply(raw)) < REL_TOL
    code, out, err = _export(capsys, path, "--format", "ardupilot", "--raw-units", "G")
    assert code == 0, err
    got = ardupilot_correct(parse_parm(out), raw * 1e3)
    assert _rel_err(got, cal.apply(raw) * 1e3) < REL_TOL


def test_ros_numbers_are_doubles_even_when_whole():
    """A ROS 2 double array refuses an integer element: 1.0 and 0.0 keep their point."""
    from magsphere.export_text import ros_yaml

    text = ros_yaml(exports.RosCalibration((0.0, 1.0, -2.0), (1.0, 0.0, 0.0) * 3, None, 5e-05),
                    ["header"])
    c = yaml.safe_load(text)["/**"]["ros__parameters"]["calibration"]
    for key in ("offset", "matrix"):
        assert all(type(v) is float for v in c[key]), (key, c[key])
    line = next(ln for ln in text.splitlines() if "field_strength:" in ln)
    assert type(c["field_strength"]) is float and line.endswith("0.00005")


def test_json_is_the_record(tmp_path, capsys, fitted):
    path = _write(tmp_path, fitted, raw_units="uT")
    code, out, _ = _export(capsys, path, "--format", "json")
    assert code == 0
    assert json.loads(out) == json.loads(open(path, encoding="utf-8").read())


# ----------------------------------------------------------------- refusals
def test_seed_convention_matrix_is_refused(tmp_path, capsys):
    rng = np.random.default_rng(5)
    rec = sim.tumble(2000, rng, distortion=sim.Distortion.random(rng, 50.0))
    est = OnlineCalibrator(field_strength=50.0, convention="seed")  # the paper's K^-1
    est.update_many(rec.raw, rec.accel)
    est.finish()
    cal = est.calibration
    path = _write(tmp_path, cal, raw_units="uT")
    for fmt in ("ardupilot", "px4"):
        out_path = tmp_path / f"x.{fmt}"
        code, out, err = _export(capsys, path, "--format", fmt, "--output", str(out_path))
        assert code == 2 and out == ""
        assert "not symmetric" in err and "--convention symmetric" in err
        assert not out_path.exists()
    with pytest.raises(exports.ExportError) as exc:
        exports.ardupilot(cal, raw_units="uT")
    assert exc.value.reason is exports.ExportRefusal.NOT_SYMMETRIC


def test_unknown_raw_units_are_refused(tmp_path, capsys, fitted):
    path = _write(tmp_path, fitted)  # no raw_units: the raw unit is not known
    for fmt in ("ardupilot", "px4", "ros"):
        code, out, err = _export(capsys, path, "--format", fmt)
        assert code == 2 and out == "" and "--raw-units" in err and "milligauss" in err
    with pytest.raises(exports.ExportError) as exc:
        exports.px4(fitted)
    assert exc.value.reason is exports.ExportRefusal.RAW_UNITS_UNKNOWN
    code, _, err = _export(capsys, path, "--format", "px4", "--raw-units", "furlongs")
    assert code == 2 and "furlongs" in err


def test_ardupilot_scale_outside_its_range_is_refused(tmp_path, capsys, fitted):
    """Raw in mG but corrected in uT: the field grows 10x, beyond COMPASS_SCALE's 1.5."""
    path = _write(tmp_path, fitted, raw_units="mG")
    code, out, err = _export(capsys, path, "--format", "ardupilot")
    assert code == 2 and out == ""
    assert "COMPASS_SCALE = 9.7" in err and "have_scale_factor" in err
    with pytest.raises(exports.ExportError) as exc:
        exports.ardupilot(fitted, raw_units="mG")
    assert exc.value.reason is exports.ExportRefusal.SCALE_OUT_OF_RANGE
    # the same record is fine for PX4, which has no such limit
    assert _export(capsys, path, "--format", "px4")[0] == 0


def test_px4_non_positive_scale_is_refused(capsys):
    flip = np.diag([-1.0, -1.0, 1.0])  # symmetric, det +1, but PX4 keeps only positive scales
    cal = _random_calibration(np.random.default_rng(6))
    cal = Calibration(offset=cal.offset, matrix=flip, field_strength=50.0, units="uT",
                      convention="symmetric", seed_model=cal.seed_model, quality=cal.quality)
    with pytest.raises(exports.ExportError) as exc:
        exports.px4(cal, raw_units="uT")
    assert exc.value.reason is exports.ExportRefusal.SCALE_NOT_POSITIVE


@pytest.mark.parametrize("fmt, instance", [("ardupilot", "3"), ("px4", "4"), ("px4", "-1"),
                                           ("ros", "1")])
def test_instances_without_parameters_are_refused(tmp_path, capsys, fitted, fmt, instance):
    path = _write(tmp_path, fitted, raw_units="uT")
    code, out, err = _export(capsys, path, "--format", fmt, "--instance", instance)
    assert code == 2 and out == "" and "instance" in err


def test_unusable_record_is_refused(tmp_path, capsys):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"format": "magsphere.calibration/1", "state": "rejected"}))
    code, out, err = _export(capsys, str(path), "--format", "px4")
    assert code == 2 and out == "" and "rejected" in err


def test_fit_with_input_units_exports_without_stating_them(tmp_path, capsys):
    """fit --units records raw_units (the readers' key): export needs no --raw-units."""
    rng = np.random.default_rng(8)
    rec = sim.tumble(2000, rng, distortion=sim.Distortion.random(rng, 50.0))
    log = tmp_path / "log.csv"
    np.savetxt(log, np.column_stack([rec.t_s, rec.raw * 10.0]), delimiter=",",
               header="t,mx,my,mz", comments="", fmt="%.17g")  # logged in mG
    cal_path = tmp_path / "cal.json"
    assert main(["fit", str(log), "--units", "mG", "--field-strength", "50",
                 "-o", str(cal_path)]) == 0
    capsys.readouterr()
    assert json.loads(cal_path.read_text())["raw_units"] == "uT"
    code, out, err = _export(capsys, str(cal_path), "--format", "ardupilot")
    assert code == 0, err
    from magsphere.persistence import load_calibration

    cal = load_calibration(str(cal_path))
    raw_ut = cal.offset + np.random.default_rng(9).normal(scale=60.0, size=(N_SAMPLES, 3))
    got = ardupilot_correct(parse_parm(out), raw_ut * 10.0)
    assert _rel_err(got, cal.apply(raw_ut) * 10.0) < REL_TOL
