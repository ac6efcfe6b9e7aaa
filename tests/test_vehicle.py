"""A vehicle's pipeline: pairing, heading, persistence, warm start, gyro fusion."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import time

import numpy as np
import pytest
from magsphere.online.config import EstimatorConfig
from magsphere.online.heading import magnetic_heading_deg
from magsphere.online.types import AccelSample, GyroSample, MagSample
from scipy.spatial.transform import Rotation

from magsphere import sim
from magsphere.persistence import load_calibration, save_calibration
from magsphere.service_config import ChecksSection
from magsphere.vehicle import (
    FAULTS,
    PERSIST_RETRY_S,
    VehicleCounters,
    VehiclePipeline,
    VehicleSettings,
)

F = 50.0
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _settings(tmp_path, **kw) -> VehicleSettings:
    base = dict(vehicle="v1", state_dir=str(tmp_path), field_strength=F, units="uT",
                convention="symmetric", estimator=EstimatorConfig(), use_gyro=False,
                declination_deg=None, pair_max_gap_s=0.2)
    base.update(kw)
    return VehicleSettings(**base)


def _feed(p: VehiclePipeline, rec, *, accel=True, start=0, stop=None):
    outs = []
    for i in range(start, stop or len(rec)):
        if accel:
            p.on_accel(AccelSample(float(rec.t_s[i]), i, rec.accel[i]))
        outs.append(p.on_mag(MagSample(float(rec.t_s[i]), i, rec.raw[i])))
    return outs


def _wrap(a):
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def test_headings_converge_and_calibration_is_persisted(tmp_path):
    rng = np.random.default_rng(1)
    rec = sim.tumble(2000, rng, distortion=sim.Distortion.random(rng, F), noise_rel=0.005)
    p = VehiclePipeline(_settings(tmp_path))
    outs = _feed(p, rec)
    assert outs[0].heading_deg is None and outs[0].state == "collecting"
    assert outs[-1].state == "accepted" and outs[-1].heading_deg is not None
    assert not outs[-1].level_assumed and outs[-1].units == "uT"
    p.persist_if_due()
    stored = load_calibration(p.state_path)
    assert stored is not None
    assert np.allclose(stored.matrix, p.estimator.calibration.matrix)
    # the published heading is the tilt-compensated heading of the corrected sample
    # (of another sensor's samples here: |corrected| is off F, so the field check,
    # which would withhold these headings, is off)
    more = sim.tumble(300, rng, distortion=sim.Distortion.random(rng, F))
    p.checks = ChecksSection(field_tolerance=0.0)
    for i in range(len(more)):
        p.on_accel(AccelSample(100.0 + i, i, more.accel[i]))
        out = p.on_mag(MagSample(100.0 + i, i, more.raw[i]))
        cal = p.estimator.calibration  # the one in force for this sample
        want = float(magnetic_heading_deg(cal.apply_body(more.raw[i]), more.accel[i]))
        assert abs(_wrap(out.heading_deg - want)) < 1e-6
        assert np.allclose(out.field, cal.apply_body(more.raw[i]))
    # and the calibration itself is good (up to the unobservable constant rotation)
    assert sim.heading_error_deg(cal.offset, cal.matrix, rec).rms_deg < 0.5


def test_warm_start_publishes_from_the_first_frame(tmp_path):
    rng = np.random.default_rng(2)
    rec = sim.tumble(2000, rng, distortion=sim.Distortion.random(rng, F))
    p = VehiclePipeline(_settings(tmp_path))
    _feed(p, rec)
    p.persist_if_due()
    again = VehiclePipeline(_settings(tmp_path))
    first = again.on_mag(MagSample(0.0, 0, rec.raw[0]))
    assert first.state == "accepted" and first.heading_deg is not None


def test_corrupt_record_is_refused_and_service_starts_cold(tmp_path):
    path = tmp_path / "v1.calibration.json"
    path.write_text('{"format": "magsphere.calibration/1", "state": "accepted", "offset": [1, 2]}')
    p = VehiclePipeline(_settings(tmp_path))
    assert p.estimator.calibration is None
    assert "offset" in p.warm_start_error
    assert p.status()["warm_start_error"]


def test_level_assumed_without_accelerometer_and_true_heading(tmp_path):
    rng = np.random.default_rng(3)
    rec = sim.tumble(2000, rng, distortion=sim.Distortion.random(rng, F))
    p = VehiclePipeline(_settings(tmp_path, declination_deg=10.0))
    outs = _feed(p, rec, accel=False)
    last = outs[-1]
    assert last.level_assumed and p.counters["level_assumed"] > 0
    assert _wrap(last.true_heading_deg - last.heading_deg - 10.0) == pytest.approx(0.0, abs=1e-9)


def test_accel_is_the_latest_not_newer_than_the_mag_sample(tmp_path):
    rng = np.random.default_rng(4)
    rec = sim.tumble(600, rng, distortion=sim.Distortion.random(rng, F))
    p = VehiclePipeline(_settings(tmp_path, state_dir=None))
    _feed(p, rec)  # to get a calibration
    p2 = VehiclePipeline(_settings(tmp_path, state_dir=None))
    p2.estimator = p.estimator
    # a newer accel arrives before an older one; the mag sample at t=1.0 must use t=0.99
    p2.on_accel(AccelSample(1.01, 2, (9.81, 0.0, 0.0)))   # newer than the mag: never used
    p2.on_accel(AccelSample(0.99, 1, (0.0, 0.0, -9.81)))  # level
    out = p2.on_mag(MagSample(1.0, 0, rec.raw[0]))
    c = np.array(out.field)
    level = (np.degrees(np.arctan2(-c[1], c[0]))) % 360.0
    assert out.heading_deg == pytest.approx(level, abs=1e-9)


def test_unwritable_state_dir_keeps_publishing_and_retries(tmp_path):
    """The state folder cannot be created (a file is in the way): publish on, retry later."""
    rng = np.random.default_rng(5)
    rec = sim.tumble(2000, rng, distortion=sim.Distortion.random(rng, F))
    blocker = tmp_path / "blocker"
    blocker.write_text("not a folder")
    clock = [0.0]
    p = VehiclePipeline(_settings(tmp_path, state_dir=str(blocker / "state")),
                        now=lambda: clock[0])
    outs = _feed(p, rec)
    p.persist_if_due()
    assert p.counters["persist_failures"] == 1 and p.persist_error
    assert outs[-1].heading_deg is not None
    p.persist_if_due()  # not retried before PERSIST_RETRY_S
    assert p.counters["persist_failures"] == 1
    blocker.unlink()
    clock[0] += PERSIST_RETRY_S + 1.0
    p.persist_if_due()
    assert p.counters["persisted"] == 1 and p.persist_error is None
    assert load_calibration(p.state_path) is not None


def test_kill_9_during_persistence_leaves_old_or_new(tmp_path):
    """A forked writer persists two records in turn; kill -9 it at 200 random moments."""
    rng = np.random.default_rng(6)
    cals = []
    for seed in range(2):
        r = np.random.default_rng(seed)
        rec = sim.tumble(800, r, distortion=sim.Distortion.random(r, F))
        p = VehiclePipeline(_settings(tmp_path, state_dir=None))
        _feed(p, rec, accel=False)
        cals.append(p.estimator.calibration)
    path = tmp_path / "cal.json"
    valid = []
    for cal in cals:
        save_calibration(str(path), cal)
        valid.append(json.dumps(json.loads(path.read_text()), sort_keys=True))
    for _ in range(200):
        pid = os.fork()
        if pid == 0:  # the writer: alternate the two records until killed
            try:
                i = 0
                while True:
                    save_calibration(str(path), cals[i % 2])
                    i += 1
            finally:
                os._exit(1)
        time.sleep(float(rng.uniform(0.0, 0.02)))
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        got = json.dumps(json.loads(path.read_text()), sort_keys=True)
        assert got in valid
        assert load_calibration(str(path)) is not None
    leftovers = [n for n in os.listdir(tmp_path) if n.endswith(".tmp")]
    assert len(leftovers) <= 200  # at most one temp file per killed writer, never the record


def test_gyro_fusion_coasts_through_a_magnetic_transient(tmp_path):
    rng = np.random.default_rng(7)
    dist = sim.Distortion.random(rng, F)
    rec = sim.tumble(1500, rng, distortion=dist, noise_rel=0.005)
    p = VehiclePipeline(_settings(tmp_path, state_dir=None, use_gyro=True))
    _feed(p, rec)  # calibrate
    drive = sim.level_drive(1500, rng, turns=2, distortion=dist, noise_rel=0.01)
    drive = sim.add_burst(drive, start_s=10.0, duration_s=3.0, rel=0.5)
    rot = Rotation.from_euler("ZYX", np.column_stack([drive.yaw_deg, drive.pitch_deg,
                                                      drive.roll_deg]), degrees=True)
    rates = (rot[:-1].inv() * rot[1:]).as_rotvec() * drive.rate_hz
    rates = np.vstack([rates, rates[-1]])
    t0 = float(rec.t_s[-1]) + 1.0
    outs = []
    for i in range(len(drive)):
        t = t0 + float(drive.t_s[i])
        p.on_gyro(GyroSample(t, i, rates[i]))
        p.on_accel(AccelSample(t, i, drive.accel[i]))
        outs.append(p.on_mag(MagSample(t, i, drive.raw[i])))
    burst = drive.disturbed
    err = _wrap([o.heading_deg for o in outs] - drive.yaw_deg)
    err = _wrap(err - np.median(err[~burst][-500:]))
    flagged = np.array([o.disturbed for o in outs])
    assert p.stage.n_disturbed > 0 and flagged[burst].mean() > 0.5
    assert np.max(np.abs(err[burst])) < 10.0
    st = p.status()["output_stage"]
    assert st["disturbed"] == p.stage.n_disturbed == sum(st["by_reason"].values())


def test_every_counter_of_the_vehicle_is_in_its_status(tmp_path):
    """VehicleCounters is the one record of a vehicle's counters: the status carries
    each of its fields (faults under "faults", the others under "counters") with
    the value the pipeline counted, and nothing else."""
    rng = np.random.default_rng(8)
    rec = sim.tumble(400, rng, distortion=sim.Distortion.random(rng, F))
    p = VehiclePipeline(_settings(tmp_path, state_dir=None))
    for i in range(len(rec)):
        t = float(rec.t_s[i])
        for _ in p.take_accel(AccelSample(t, i, rec.accel[i]), arrived_s=t):
            pass
        p.take_mag(MagSample(t, i, rec.raw[i]), arrived_s=t)
    p.on_mag(MagSample(float(rec.t_s[-1]), len(rec) - 1, rec.raw[-1]))  # a duplicate
    p.on_accel(AccelSample(1e3, 0, (0.0, 0.0, 0.0)))  # a dead accelerometer
    # a raw sample newer than the accelerometer stream waits for it (one interval
    # on: a sample far ahead of its stream is held by its ahead guard instead)
    p.take_mag(MagSample(float(rec.t_s[-1]) + 0.02, 9999, rec.raw[0]),
               arrived_s=float(rec.t_s[-1]))
    snap = p.snapshot()
    st = p.status()
    fields = {f.name for f in dataclasses.fields(VehicleCounters)}
    assert set(st["counters"]) | set(st["faults"]) == fields
    assert not set(st["counters"]) & set(st["faults"])
    assert set(st["faults"]) == set(FAULTS)
    assert {**st["counters"], **st["faults"]} == dataclasses.asdict(snap)
    assert snap.mag_in == len(rec) + 1 and snap.headings_out == len(rec)
    assert snap.accel_in == len(rec) + 1 and snap.mag_duplicate == 1 and snap.accel_zero == 1
    assert snap.mag_held == 1 and st["mag_waiting"] == 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        snap.mag_in = 0  # a snapshot, not the live counters


def test_the_estimator_status_goes_into_the_vehicle_status_whole(tmp_path):
    """Every number of the estimator's status, its counters record included."""
    p = VehiclePipeline(_settings(tmp_path, state_dir=None))
    p.estimator.update_many(np.full((5, 3), 30.0))
    p.estimator.update((math.nan, 0.0, 0.0))
    real = p.estimator.status
    got = p.status()["estimator"]
    assert got["counters"] == dataclasses.asdict(real.counters)
    assert got["counters"]["arrived"] == 5 and got["counters"]["non_finite"] == 1
    assert got["samples_received"] == real.samples_received == 6
    assert "state" not in got and "message" not in got  # enums and text are reported by name
