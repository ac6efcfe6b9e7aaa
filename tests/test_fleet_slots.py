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


# ------------------------------------------------------------------ fleet slots
class Headings:
    def __init__(self) -> None:
        self.by_vehicle: dict[str, int] = {}
        self.dropped: list[str] = []

    def heading(self, vehicle, out) -> None:
        self.by_vehicle[vehicle] = self.by_vehicle.get(vehicle, 0) + 1

    def calibration(self, vehicle, cal) -> None:
        pass

    def status(self, vehicle, status) -> None:
        pass


def _fleet(tmp_path, clock: Clock, **service) -> tuple[Service, Headings]:
    sink = Headings()
    svc = _service(clock, str(tmp_path / "state"), vehicle="*", **service)
    svc.sinks.append(sink)
    svc.vehicle_dropped.append(sink.dropped.append)
    return svc, sink


def _junk(svc: Service, n: int, clock: Clock, prefix: str = "junk") -> None:
    m = MagSample(0.0, 0, (20.0, 5.0, -40.0), 0)
    for i in range(n):
        svc.submit(Frame("mag", f"{prefix}{i}", m))
        clock.t += 0.001
    while not svc.queue.empty():
        svc.process(svc.queue.get_nowait())


def _drive(svc: Service, clock: Clock, mags: list[MagSample], vid: str = "car1") -> None:
    for m in mags:
        svc.submit(Frame("mag", vid, m))
        svc.process(svc.queue.get_nowait())
        clock.t += 0.01


def test_junk_vehicle_ids_do_not_lock_the_real_vehicle_out(tmp_path) -> None:
    clock = Clock()
    svc, sink = _fleet(tmp_path, clock, max_vehicles=100)
    _junk(svc, 100, clock)  # every slot taken by an id that sends one frame
    assert len(svc.vehicles) == 100
    clock.t += 2.0  # longer than vehicle_evict_idle_s (1 s)
    _drive(svc, clock, _tumble(1000))
    assert sink.by_vehicle["car1"] == 1000  # old code: 0 (too_many_vehicles)
    st = svc.status()
    assert st["vehicles_evicted"] == 1 and st["dropped"].get("too_many_vehicles", 0) == 0
    assert sink.dropped == ["junk0"] and len(svc.vehicles) == 100
    # a vehicle sending frames is never evicted: more junk gets the idle slots only
    _junk(svc, 50, clock, prefix="more")
    assert "car1" in svc.vehicles and svc.status()["vehicles_evicted"] == 51


def test_idle_vehicles_expire_and_their_calibration_stays_persisted(tmp_path) -> None:
    clock = Clock()
    svc, sink = _fleet(tmp_path, clock, vehicle_idle_s=60.0)
    _junk(svc, 20, clock)
    _drive(svc, clock, _tumble(1500))
    cal = svc.vehicles["car1"].estimator.calibration
    assert cal is not None
    clock.t += 30.0
    _drive(svc, clock, _tumble(10, seed=4)[:1])  # car1 sends on; the junk ids do not
    clock.t += 40.0
    svc.periodic()
    assert sorted(svc.vehicles) == ["car1"] and svc.status()["vehicles_expired"] == 20
    assert len(sink.dropped) == 20
    clock.t += 61.0
    svc.periodic()
    assert svc.vehicles == {} and svc.status()["vehicles_expired"] == 21
    stored = load_calibration(str(tmp_path / "state" / "car1.calibration.json"))
    assert stored is not None and np.allclose(stored.offset, cal.offset)
    _drive(svc, clock, _tumble(10, seed=4)[:1])  # car1 is back: a warm start
    assert svc.vehicles["car1"].estimator.calibration is not None


def test_a_burst_of_new_ids_does_not_push_the_real_vehicle_out_of_the_queue(tmp_path) -> None:
    clock = Clock()
    svc, sink = _fleet(tmp_path, clock)  # the default queue_size (10 000)
    mags = _tumble(1000, seed=5)
    _drive(svc, clock, mags[:1])  # car1 is served already
    junk = MagSample(0.0, 0, (20.0, 5.0, -40.0), 0)
    for i, m in enumerate(mags[1:]):  # 19 980 frames of new ids among car1's 999, in 1 s
        for k in range(20):
            svc.submit(Frame("mag", f"junk{i}-{k}", junk))
        svc.submit(Frame("mag", "car1", m))
        clock.t += 0.001
    st = svc.status()
    assert st["dropped"].get("queue_full", 0) == 0  # old code: 10 979 dropped, car1's too
    # new_vehicles_per_s (500) admitted: one second's worth and what the bucket refilled
    admitted = 19_980 - st["dropped"]["new_vehicle_rate"]
    assert 500 <= admitted <= 1002 and st["queue_depth"] == admitted + 999
    while not svc.queue.empty():
        svc.process(svc.queue.get_nowait())
    assert sink.by_vehicle["car1"] == 1000
