"""Fleet slots and the calibrations they hold (issue 16, item 11): at SIGTERM a
calibration waiting for a persistence retry is written (one last attempt) or its
loss is logged and counted; idle vehicles' slots expire (their calibration
persisted) so junk vehicle ids cannot lock the real vehicle out. No network:
frames go through ``Service.submit`` as the transport callbacks send them, the
clock is a fake one, and the stop is what the SIGTERM handler does (``stop_event``
set, then ``run`` returns through ``shutdown``)."""

from __future__ import annotations

import logging

import numpy as np
from magsphere.online.types import MagSample

from magsphere import sim
from magsphere.persistence import load_calibration
from magsphere.service import Frame, Service
from magsphere.service_config import ServiceConfig, ServiceSection, ZenohSection

F = 50.0


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _service(clock: Clock, state_dir: str, **service) -> Service:
    kw = dict(vehicle="car1", state_dir=state_dir, field_strength=F, reorder_window_s=0.0,
              estimator_thread=False)
    kw.update(service)
    cfg = ServiceConfig(service=ServiceSection(**kw), zenoh=ZenohSection(accel=False))
    return Service(cfg, clock=clock)


def _tumble(n: int, seed: int = 3) -> list[MagSample]:
    rng = np.random.default_rng(seed)
    rec = sim.tumble(n, rng, distortion=sim.Distortion.random(rng, F))
    return [MagSample(float(rec.t_s[i]), i, tuple(rec.raw[i])) for i in range(n)]


def _calibrate_unsaved(tmp_path, clock: Clock) -> tuple[Service, object]:
    """A service whose calibration failed to persist (the state folder cannot be
    created: a file is in its way) and waits for its retry."""
    blocker = tmp_path / "blocker"
    blocker.write_text("not a folder")
    svc = _service(clock, str(blocker / "state"))
    for m in _tumble(1500):
        svc.submit(Frame("mag", "car1", m))
        svc.process(svc.queue.get_nowait())
        clock.t += 0.02
    p = svc.vehicles["car1"]
    assert p.estimator.calibration is not None
    svc.periodic()  # the status round: a persistence attempt, which fails
    assert p.counters["persist_failures"] >= 1 and p.persist_error
    return svc, blocker


def _stop(svc: Service) -> None:
    svc.stop_event.set()  # what the SIGTERM handler does
    svc.run()


def test_sigterm_persists_a_calibration_waiting_for_its_retry(tmp_path) -> None:
    clock = Clock()
    svc, blocker = _calibrate_unsaved(tmp_path, clock)
    blocker.unlink()  # the folder becomes writable, before the retry is due
    _stop(svc)
    p = svc.vehicles["car1"]
    cal = load_calibration(str(p.state_path))
    assert cal is not None and np.allclose(cal.offset, p.estimator.calibration.offset)
    assert p.counters["persist_lost"] == 0 and svc.status()["calibrations_lost"] == 0


def test_sigterm_with_the_folder_still_unwritable_logs_and_counts_the_loss(
        tmp_path, caplog) -> None:
    clock = Clock()
    svc, _ = _calibrate_unsaved(tmp_path, clock)
    failures = svc.vehicles["car1"].counters["persist_failures"]
    with caplog.at_level(logging.ERROR, logger="magsphere.vehicle"):
        _stop(svc)
    p = svc.vehicles["car1"]
    assert p.counters["persist_failures"] == failures + 1  # it was tried once more
    assert p.counters["persist_lost"] == 1
    assert svc.status()["calibrations_lost"] == 1
    assert svc.status("car1")["vehicle"]["counters"]["persist_lost"] == 1
    lost = [r for r in caplog.records if "lost" in r.getMessage()]
    assert len(lost) == 1 and "car1" in lost[0].getMessage()
