"""Vehicle ids: one state file per id, and the id rule (issue 16, item 3)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from magsphere.online.config import ConfigError, EstimatorConfig

from magsphere import sim, vehicle_id
from magsphere.persistence import save_calibration
from magsphere.service import Service
from magsphere.service_config import ServiceConfig, ServiceSection
from magsphere.vehicle import VehiclePipeline, VehicleSettings
from magsphere.zenoh_frontend import ZenohFrontend

F = 50.0
TRICKY = ["a b", "a_b", "a:b", "a\\b", "a%20b", "a%2520b", "a/b", "a.b", "a-b", "A_b",
          "é", "e\u0301", "\udc80", "\x00", "..", ".", "a b ", "日本"]


def _settings(tmp_path, vehicle: str) -> VehicleSettings:
    return VehicleSettings(vehicle=vehicle, state_dir=str(tmp_path), field_strength=F,
                           units="uT", convention="symmetric", estimator=EstimatorConfig(),
                           use_gyro=False, declination_deg=None, pair_max_gap_s=0.2)


def test_state_file_names_are_injective_and_plain_file_names():
    names = [vehicle_id.state_file_name(v) for v in TRICKY]
    assert len(set(names)) == len(TRICKY)
    for n in names:
        assert "/" not in n and "\\" not in n and "\x00" not in n and n.isascii()
        assert n.endswith(".calibration.json") and len(n.encode()) < 255


@pytest.mark.parametrize("vid", ["car1", "fleet-a", "a_b", "x.y", "Bus-7_rear.2"])
def test_ids_that_were_safe_keep_their_file(vid):
    old = "".join(c if c.isalnum() or c in "-_." else "_" for c in vid)  # before issue 16
    assert vehicle_id.state_file_name(vid) == f"{old}.calibration.json"


def _calibration(seed: int):
    rng = np.random.default_rng(seed)
    rec = sim.tumble(1500, rng, distortion=sim.Distortion.random(rng, F))
    from magsphere.online import OnlineCalibrator
    est = OnlineCalibrator(field_strength=F)
    est.update_many(rec.raw, rec.accel)
    est.finish()
    return est.calibration


def test_vehicles_whose_ids_used_to_collide_keep_their_own_calibration(tmp_path):
    ids = ["a b", "a_b", "a:b", "a\\b"]
    cals = {v: _calibration(i) for i, v in enumerate(ids)}
    for v in ids:
        p = VehiclePipeline(_settings(tmp_path, v))
        save_calibration(p.state_path, cals[v])
    assert len(list(tmp_path.iterdir())) == len(ids)
    for v in ids:  # after a restart each vehicle warm-starts with its own record
        got = VehiclePipeline(_settings(tmp_path, v)).estimator.calibration
        assert got is not None and np.allclose(got.offset, cals[v].offset)


def test_an_existing_state_file_still_loads(tmp_path):
    cal = _calibration(9)
    save_calibration(str(tmp_path / "car-1.calibration.json"), cal)
    p = VehiclePipeline(_settings(tmp_path, "car-1"))
    assert p.estimator.calibration is not None


BAD_IDS = ["a b", "", "x" * 65, "é", ".hidden", "-x", "a\nb", "a/b", "a*b", "a%b", "\udc80"]


@pytest.mark.parametrize("vid", BAD_IDS, ids=[ascii(v)[:20] for v in BAD_IDS])
def test_the_rule_refuses_bad_ids_in_the_config(vid):
    assert vehicle_id.problem(vid) is not None and not vehicle_id.is_valid(vid)
    with pytest.raises(ConfigError, match="service.vehicle"):
        ServiceSection(vehicle=vid)


@pytest.mark.parametrize("vid", ["car1", "x" * 64, "fleet:7", "a@b+c~d", "V-01.rear_2"])
def test_the_rule_admits_ordinary_ids(vid):
    assert vehicle_id.problem(vid) is None and vehicle_id.is_valid(vid)
    ServiceSection(vehicle=vid)


def test_a_fleet_frame_with_a_bad_id_is_dropped_before_the_service(tmp_path, caplog):
    cfg = ServiceConfig(service=ServiceSection(vehicle="*", state_dir=str(tmp_path),
                                               field_strength=F, reorder_window_s=0.0))
    svc = Service(cfg, sinks=[])
    fe = ZenohFrontend(svc, cfg)  # the session is not opened: the callback alone
    cb = fe._on_frame("mag", cfg.zenoh.keys.raw)
    payload = json.dumps({"t": 0.0, "seq": 0, "field": [1.0, 2.0, 3.0]}).encode()
    for vid in ["a b", "a\x1b[31mb", "x" * 100, ".hidden", "car1"]:
        for _ in range(3):
            cb(f"vehicle/{vid}/mag/raw", payload, "application/json", None)
    assert svc.dropped["bad_vehicle_id"] == 12
    assert svc.queue.qsize() == 3  # only car1's frames were queued
    assert not any("\x1b" in r.getMessage() for r in caplog.records)
    svc.process(svc.queue.get_nowait())
    assert set(svc.vehicles) == {"car1"}
