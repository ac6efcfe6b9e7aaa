"""The service's Rerun output: one view per vehicle, saved to a file."""

from __future__ import annotations

import dataclasses

import numpy as np
from magsphere.online.types import AccelSample, MagSample

from magsphere import sim
from magsphere.service import Frame, Service
from magsphere.service_config import ServiceConfig, ServiceSection, VizSection
from magsphere.viz_sink import RerunSink, per_vehicle_path


def test_fleet_service_saves_one_view_per_vehicle(tmp_path):
    import rerun as rr

    path = tmp_path / "fleet.rrd"
    cfg = dataclasses.replace(
        ServiceConfig(), service=ServiceSection(vehicle="*", state_dir=str(tmp_path / "st"),
                                                field_strength=50.0),
        viz=VizSection(save=str(path)))
    service = Service(cfg)
    sink = RerunSink(service, cfg.viz.settings())
    service.sinks.append(sink)
    for k, vid in enumerate(("car1", "car2")):
        rng = np.random.default_rng(k)
        rec = sim.tumble(1500, rng, distortion=sim.Distortion.random(rng, 50.0))
        for i in range(len(rec)):
            t = float(rec.t_s[i])
            service.process(Frame("accel", vid, AccelSample(t, i, rec.accel[i])))
            service.process(Frame("mag", vid, MagSample(t, i, rec.raw[i])))
    sink.close()
    assert all(service.vehicles[v].estimator.calibration is not None for v in ("car1", "car2"))
    for vid in ("car1", "car2"):
        f = per_vehicle_path(str(path), vid)
        entities = {str(c.entity_path) for c in rr.chunk.RrdReader(f).stream().to_chunks()}
        assert f"/vehicle/{vid}/mag/fit" in entities, sorted(entities)[:20]
        assert f"/vehicle/{vid}/mag/raw" in entities
