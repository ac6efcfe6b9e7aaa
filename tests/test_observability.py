"""Observability before acceptance (issue 12, item 3): a level ring's vertical offset.

From a horizontal ring the vertical offset and the field radius trade off: the
data do not determine them. Without the inclination such a fit is refused with a
reason that names the fix; with it the dip pins the offset and the record says
where the (restricted) model is valid.
"""

from __future__ import annotations

import datetime
import json
import math
from pathlib import Path

import numpy as np
import pytest
from magsphere.online import FitModel, OnlineCalibrator, observability, quadric
from magsphere.online.record import from_record, to_record
from magsphere.online.types import EstimatorState, Reason

from magsphere import sim
from magsphere.cli import main

F = 50.0
INC = 60.0  # the simulator's default inclination
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _ring(seed: int, *, accel: bool, scale_spread: float = 0.2, max_angle_deg: float = 5.0,
          tilt: float = 5.0, inclination_deg: float | None = None,
          field_strength: float | None = F) -> tuple[OnlineCalibrator, sim.Recording,
                                                     sim.Distortion]:
    rng = np.random.default_rng(seed)
    dist = sim.Distortion.random(rng, F, scale_spread=scale_spread, max_angle_deg=max_angle_deg)
    rec = sim.level_drive(3000, rng, turns=5, max_tilt_deg=tilt, distortion=dist,
                          noise_rel=0.005)
    est = OnlineCalibrator(field_strength=field_strength, inclination_deg=inclination_deg)
    est.update_many(rec.raw, rec.accel if accel else None)
    est.finish()
    return est, rec, dist


@pytest.mark.parametrize("accel", [False, True])
def test_level_ring_without_inclination_is_refused_with_the_fix(accel: bool) -> None:
    """Magnetometer-only (and with an accelerometer), tilt <= 5 deg, no field strength:
    refused as not observable, and the message says what to do (on the old code it
    was accepted as a plane fit with the vertical offset 6-40 % of F off)."""
    for seed in range(3):
        est, _, _ = _ring(seed, accel=accel, field_strength=None)
        assert est.calibration is None, (seed, est.message)
        assert est.state is EstimatorState.CONVERGING
        assert est.reason is Reason.NOT_OBSERVABLE, est.message
        assert "vertical axis not excited" in est.message
        assert "tilt the sensor" in est.message and "inclination" in est.message


def test_level_ring_with_field_strength_and_inclination_is_accepted() -> None:
    """With F and the inclination given, the dip pins the vertical offset: within 2 % of
    F (the accelerometer gives the dip against its down; a sensor whose z scale is
    within about 1 % of its horizontal scales, as the plane model assumes)."""
    for seed in range(4):
        est, rec, dist = _ring(seed, accel=True, scale_spread=0.01, max_angle_deg=2.0,
                               inclination_deg=INC)
        cal = est.calibration
        assert cal is not None and cal.model is FitModel.PLANE, (seed, est.message)
        err_z = abs(cal.offset[2] - dist.offset[2]) / F
        assert err_z <= 0.02, (seed, err_z)
        assert cal.extra["observability"]["vertical_offset"] == "inclination prior"
        # the record says where the restricted model is valid: the tilt seen
        seen = max(np.max(np.abs(rec.roll_deg)), np.max(np.abs(rec.pitch_deg)))
        tilt = cal.extra["validity"]["max_tilt_deg"]
        assert seen <= tilt <= 1.5 * math.hypot(seen, seen), (seed, seen, tilt)


def test_dip_against_the_accelerometer_down_removes_the_tilt_bias() -> None:
    """A perfect sensor (no distortion, 0.5 % noise), inclination 64 deg: with the dip
    measured against the accelerometer's down the vertical offset is within 0.2 % of F
    on every seed; taken for a level vehicle the drive's tilts bias it by up to 4 %."""
    errs = []
    for seed in range(5, 13):
        rng = np.random.default_rng(seed)
        rec = sim.level_drive(3000, rng, turns=5, max_tilt_deg=5.0, noise_rel=0.005,
                              inclination_deg=64.25)
        est = OnlineCalibrator(field_strength=F, inclination_deg=64.25)
        est.update_many(rec.raw, rec.accel)
        est.finish()
        assert est.candidate is not None, est.message
        errs.append(abs(est.candidate.offset[2]) / F)  # the true offset is 0
    assert max(errs) <= 0.002, errs


def test_magnetometer_only_ring_with_inclination_is_accepted() -> None:
    """No accelerometer: the level dip pins the offset; the tilts of the drive (which the
    magnetometer cannot see) bias it by a few % of F, so the bound here is 5 %."""
    for seed in range(4):
        est, _, dist = _ring(seed, accel=False, scale_spread=0.01, max_angle_deg=2.0,
                             inclination_deg=INC)
        cal = est.calibration
        assert cal is not None, (seed, est.message)
        assert abs(cal.offset[2] - dist.offset[2]) / F <= 0.05, seed
        assert cal.extra["validity"]["max_tilt_deg"] > 0


def test_strong_distortions_level_drive_with_inclination_keeps_the_heading() -> None:
    """Level drive with an accelerometer through strong distortions, inclination given:
    accepted, the calibration's heading error small over the drive."""
    for seed in range(3):
        est, rec, _ = _ring(seed, accel=True, inclination_deg=INC)
        cal = est.calibration
        assert cal is not None and cal.model is FitModel.PLANE, (seed, est.message)
        err = sim.heading_error_deg(cal.offset, cal.matrix, rec)
        assert err.rms_deg <= 0.5 and err.max_deg <= 1.0, (seed, err.rms_deg, err.max_deg)


def test_tilted_drive_stays_observable_without_priors() -> None:
    """Full yaw with +-20 deg of roll and pitch: the vertical is excited, no prior is
    needed and nothing is refused (guards against a threshold that refuses too much)."""
    rng = np.random.default_rng(9)
    n = 2000
    dist = sim.Distortion.random(rng, F, scale_spread=0.05, max_angle_deg=2)
    rec = sim.from_attitude(rng.uniform(-20, 20, n), rng.uniform(-20, 20, n),
                            rng.uniform(0, 360, n), rng, distortion=dist, noise_rel=0.005)
    est = OnlineCalibrator(field_strength=F)
    est.update_many(rec.raw)
    est.finish()
    cal = est.calibration
    assert cal is not None, est.message
    assert cal.extra["observability"]["vertical_offset"] == "observed"
    assert abs(cal.offset[2] - dist.offset[2]) / F < 0.02


def test_weakest_combination_of_a_ring_is_vertical_offset_and_radius() -> None:
    """The eigen-analysis names the classic combination, and a tumble excites it."""
    rng = np.random.default_rng(1)
    ring = sim.level_drive(3000, rng, turns=5, max_tilt_deg=2.0, noise_rel=0.005)
    tumble = sim.tumble(3000, rng, noise_rel=0.005)
    found = {}
    for name, rec in (("ring", ring), ("tumble", tumble)):
        u = rec.raw / F
        z = quadric.information(u)
        theta, zff, _ = quadric.solve(z, FitModel.SPHERE)
        found[name] = observability.analyse(theta, zff, float(z[8, 8]), FitModel.SPHERE)
    ring_obs = found["ring"]
    assert ring_obs.vertical and "offset z" in ring_obs.names
    assert "field radius" in ring_obs.names
    assert ring_obs.excitation < 0.03 < found["tumble"].excitation


def test_validity_is_in_the_record_and_survives_a_round_trip() -> None:
    est, _, _ = _ring(0, accel=True, inclination_deg=INC)
    rec = to_record(est.calibration, created="2026-12-18T00:00:00+00:00")
    assert rec["validity"]["max_tilt_deg"] > 0
    back = from_record(json.loads(json.dumps(rec)))
    assert back.extra["validity"] == rec["validity"]


def test_fit_location_gives_the_wmm_priors(tmp_path: Path, capsys) -> None:
    """`fit --location`: the World Magnetic Model's inclination and F are the priors, so
    a level ring is accepted; without it the same log exits 3, not observable."""
    pytest.importorskip("wmm")
    from magsphere.geomag import field_at

    g = field_at(48.14, 11.58, 520.0, datetime.date(2026, 6, 1))
    rng = np.random.default_rng(4)
    dist = sim.Distortion.random(rng, g.intensity_ut, scale_spread=0.01, max_angle_deg=2)
    rec = sim.level_drive(3000, rng, turns=5, max_tilt_deg=5.0, distortion=dist,
                          noise_rel=0.005, field_strength=g.intensity_ut,
                          inclination_deg=g.inclination_deg)
    log = tmp_path / "ring.csv"
    rows = np.column_stack([rec.t_s, rec.raw, rec.accel])
    np.savetxt(log, rows, delimiter=",", header="t,mx,my,mz,ax,ay,az", comments="")
    assert main(["fit", str(log), "--progress", "never"]) == 3
    refused = json.loads(capsys.readouterr().out)
    assert refused["reason_code"] == Reason.NOT_OBSERVABLE.value
    assert main(["fit", str(log), "--location", "48.14,11.58,520", "--date", "2026-06-01",
                 "--progress", "never"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["field_strength"] == pytest.approx(g.intensity_ut)
    assert out["observability"]["inclination_deg"] == pytest.approx(g.inclination_deg)
    assert abs(out["offset"][2] - dist.offset[2]) / g.intensity_ut <= 0.02
    assert out["validity"]["max_tilt_deg"] > 0


@pytest.mark.skipif(not (DATA / "broad_laidig2021").is_dir(), reason="../shared/data absent")
def test_real_level_log_is_not_accepted_unrestricted() -> None:
    """BROAD trial 11 (slow translations, the sensor held nearly level), with its
    accelerometer: on the old code a plane fit at 32 % coverage was accepted with no
    validity; now the vertical offset is refused as not observable, or a restricted
    model states its validity."""
    path = DATA / "broad_laidig2021" / "11_undisturbed_slow_translation_B.csv"
    d = np.genfromtxt(path, delimiter=",", names=True)
    raw = np.column_stack([d["mx"], d["my"], d["mz"]])
    acc = np.column_stack([d["ax"], d["ay"], d["az"]])
    est = OnlineCalibrator()
    est.update_many(raw, acc)
    est.finish()
    cal = est.calibration
    if cal is None:
        assert est.reason is Reason.NOT_OBSERVABLE, est.message
    else:
        assert cal.model is not FitModel.ELLIPSOID
        assert cal.extra["validity"]["max_tilt_deg"] > 0


@pytest.mark.skipif(not (DATA / "ximu_fusion_example").is_dir(), reason="../shared/data absent")
def test_real_sphere_fit_states_its_validity() -> None:
    """The x-io log, magnetometer only, mostly level: a sphere at 19 % coverage; it was
    published with no validity (the old code), now its record states the tilt seen."""
    path = DATA / "ximu_fusion_example" / "mag.csv"
    d = np.genfromtxt(path, delimiter=",", names=True)
    est = OnlineCalibrator()
    est.update_many(np.column_stack([d["mx"], d["my"], d["mz"]]))
    est.finish()
    cal = est.calibration
    if cal is None:
        assert est.reason is Reason.NOT_OBSERVABLE, est.message
    else:
        assert cal.model is not FitModel.ELLIPSOID
        assert 0 < cal.extra["validity"]["max_tilt_deg"] <= 90


def test_service_location_gives_every_vehicle_the_dip_prior(tmp_path: Path) -> None:
    """The service's [location]: the World Magnetic Model's inclination reaches each
    vehicle's estimator (a level drive then calibrates); none without a location."""
    pytest.importorskip("wmm")
    from magsphere.online.config import EstimatorConfig

    from magsphere.geomag import field_at
    from magsphere.service import inclination_for
    from magsphere.service_config import LocationSection, ServiceConfig
    from magsphere.vehicle import VehiclePipeline, VehicleSettings

    loc = LocationSection(latitude_deg=48.14, longitude_deg=11.58, altitude_m=520.0,
                          date="2026-06-01")
    inc = inclination_for(ServiceConfig(location=loc))
    g = field_at(48.14, 11.58, 520.0, datetime.date(2026, 6, 1))
    assert inc == pytest.approx(g.inclination_deg)
    assert inclination_for(ServiceConfig()) is None
    settings = VehicleSettings(vehicle="v1", state_dir=None, field_strength=F, units="uT",
                               convention="symmetric", estimator=EstimatorConfig(), use_gyro=False,
                               declination_deg=None, pair_max_gap_s=0.2, inclination_deg=inc)
    assert VehiclePipeline(settings).estimator.inclination_deg == pytest.approx(inc)
