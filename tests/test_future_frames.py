"""One future-stamped frame must not block genuine data (issue 16, item 4).

A frame stamped t + d (d < checks.clock_reset_s: a sensor glitch, or any peer on
the key) used to become the newest sample, and the genuine samples of the next d
seconds were refused as ``mag_time_backwards`` (one such frame: 94 lost; one in
95: 2940 of 3000). Now it is held by its stream's ahead guard
(magsphere/ahead_guard.py) and dropped as ``mag_time_future`` when the stream goes
on below it. Frames go through ``Service.submit``/``process`` as the transports
deliver them, with a fake clock (arrival = the sample time).
"""

from __future__ import annotations

import math

import numpy as np
from magsphere.online.types import AccelSample, GyroSample, MagSample

from magsphere import sim
from magsphere.service import Frame, Service
from magsphere.service_config import ServiceConfig, ServiceSection, ZenohSection
from magsphere.vehicle import VehiclePipeline, VehicleSettings

F = 50.0
RATE = 100.0


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class Seqs:
    def __init__(self) -> None:
        self.seqs: list[int] = []

    def heading(self, vehicle, out) -> None:
        self.seqs.append(out.seq)

    def calibration(self, vehicle, cal) -> None:
        pass

    def status(self, vehicle, status) -> None:
        pass


def _raw(n: int) -> list[MagSample]:
    rng = np.random.default_rng(11)
    rec = sim.tumble(n, rng, distortion=sim.Distortion.random(rng, F), rate_hz=RATE)
    return [MagSample(i / RATE, i, tuple(rec.raw[i])) for i in range(n)]


def _run(frames: list[MagSample]) -> tuple[Service, Seqs]:
    clock = Clock()
    sink = Seqs()
    cfg = ServiceConfig(service=ServiceSection(vehicle="car1", state_dir="", field_strength=F,
                                               reorder_window_s=0.0, estimator_thread=False),
                        zenoh=ZenohSection(accel=False))
    svc = Service(cfg, sinks=[sink], clock=clock)
    for m in frames:
        clock.t = max(clock.t, min(m.t_s, clock.t + 0.01))  # arrivals at the stream's pace
        svc.submit(Frame("mag", "car1", m))
        svc.process(svc.queue.get_nowait())
        svc.release_due()
    svc.shutdown()
    return svc, sink


def _with_future(genuine: list[MagSample], every: int, d_s: float) -> list[MagSample]:
    """A frame stamped d_s ahead (seq 100000+) after every ``every``-th genuine one."""
    out = []
    for i, m in enumerate(genuine):
        out.append(m)
        if i % every == every - 1:
            out.append(MagSample(m.t_s + d_s, 100_000 + i, m.field))
    return out


def test_one_future_stamped_frame_loses_no_genuine_sample() -> None:
    genuine = _raw(3000)
    frames = list(genuine)
    frames.insert(1001, MagSample(genuine[1000].t_s + 0.95, 99_999, genuine[1000].field))
    svc, sink = _run(frames)
    faults = svc.vehicles["car1"].status()["faults"]
    assert sink.seqs == list(range(3000))  # old code: 94 refused as mag_time_backwards
    assert faults["mag_time_backwards"] == 0 and faults["mag_time_future"] == 1
    assert svc.status()["dropped"] == {"mag_time_future": 1}


def test_one_in_95_future_stamped_frames_lose_no_genuine_sample() -> None:
    genuine = _raw(3000)
    frames = _with_future(genuine, 95, 0.95)
    svc, sink = _run(frames)
    n_future = len(frames) - len(genuine)
    assert n_future == 31
    assert sink.seqs == list(range(3000))  # old code: 2940 of 3000 lost
    assert svc.status()["dropped"] == {"mag_time_future": n_future}


def test_a_real_gap_and_a_slower_rate_lose_nothing_and_are_not_called_future() -> None:
    genuine = _raw(3000)
    # a 1.5 s gap after sample 999, then the rate drops to a tenth from sample 2000
    frames = [MagSample(m.t_s + (1.5 if i >= 1000 else 0.0) + (
        9 * (i - 2000) / RATE if i >= 2000 else 0.0), m.seq, m.field)
        for i, m in enumerate(genuine)]
    svc, sink = _run(frames)
    assert sink.seqs == list(range(3000))
    assert svc.status()["dropped"] == {}


def test_a_jump_followed_by_silence_is_used_after_future_hold_s() -> None:
    genuine = _raw(500)
    frames = genuine + [MagSample(genuine[-1].t_s + 1.0, 500, genuine[0].field)]
    clock = Clock()
    sink = Seqs()
    cfg = ServiceConfig(service=ServiceSection(vehicle="car1", state_dir="", field_strength=F,
                                               reorder_window_s=0.0, estimator_thread=False),
                        zenoh=ZenohSection(accel=False))
    svc = Service(cfg, sinks=[sink], clock=clock)
    for m in frames:
        clock.t = m.t_s
        svc.submit(Frame("mag", "car1", m))
        svc.process(svc.queue.get_nowait())
    assert sink.seqs == list(range(500))  # the last one is held
    clock.t += cfg.checks.future_hold_s
    svc.release_due()
    assert sink.seqs == list(range(501))


def _pipeline() -> VehiclePipeline:
    cfg = ServiceConfig(service=ServiceSection(vehicle="car1", state_dir="", field_strength=F))
    settings = VehicleSettings(
        vehicle="car1", state_dir=None, field_strength=F, units="uT", convention="symmetric",
        estimator=cfg.estimator, use_gyro=False, declination_deg=None, pair_max_gap_s=0.2,
        checks=cfg.checks)
    return VehiclePipeline(settings, now=lambda: 0.0)


def test_a_future_stamped_accelerometer_frame_does_not_unpair_the_raw_stream() -> None:
    """The raw samples keep their accelerometer sample (old code: the future frame
    stood first among the samples kept ahead, the genuine ones behind it waited
    until the raw stream reached its time: 75 headings computed level, and the
    raw samples stopped waiting for their accelerometer sample)."""
    rng = np.random.default_rng(12)
    rec = sim.tumble(1000, rng, distortion=sim.Distortion.random(rng, F), rate_hz=RATE)
    p = _pipeline()
    outs = []
    for i in range(len(rec)):
        t = i / RATE
        a = AccelSample(t, i, tuple(rec.accel[i]))
        m = MagSample(t, i, tuple(rec.raw[i]))
        outs.extend(ans.output for ans in p.take_accel(a, t))
        if i == 500:  # one accelerometer frame stamped 0.95 s ahead
            outs.extend(ans.output for ans in p.take_accel(
                AccelSample(t + 0.95, 99_999, tuple(rec.accel[i])), t))
        got = p.take_mag(m, t)
        if got is not None:
            outs.append(got if not isinstance(got, tuple) else got.output)
    outs.extend(ans.output for ans in p.release_due(math.inf))
    assert len(outs) == 1000 and all(o is not None for o in outs)
    assert sum(o.level_assumed for o in outs) == 0
    assert p.faults["accel_time_future"] == 1


def test_a_future_stamped_gyro_frame_is_dropped_and_counted() -> None:
    p = _pipeline()
    for i in range(300):
        t = i / RATE
        p.take_gyro(GyroSample(t, i, (0.0, 0.0, 0.1)))
        if i == 100:
            p.take_gyro(GyroSample(t + 0.95, 99_999, (0.0, 0.0, 9.0)))
    p.hand_over_imu()
    assert p.faults["gyro_time_future"] == 1
    assert p.counters["gyro_in"] == 300  # every genuine one, the future one not
