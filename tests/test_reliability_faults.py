"""Sample faults through the service pipeline (Service.process with Frames).

One simulated drive (a figure-8 that calibrates, then level driving) is run clean
and with one fault injected into its level part. For every fault:

* nothing raises and nothing is counted as an internal error;
* the samples the fault spoiled are counted under their own name (status
  ``dropped`` and the vehicle's ``faults``) and get no heading; every good
  sample gets exactly one;
* the calibration in force at the end is within 0.5 deg of heading of the clean
  run's;
* the headings published during the fault are as good as the clean run's.

Faults: a stuck sensor, saturation at the sensor's range, timestamps stepping
back (and a sensor clock reset), duplicated frames, a gap of minutes, sample rate
changes, samples of another sensor, all-zero and huge values.
Thresholds are ``[checks]`` of the service config (magsphere/service_config.py).
"""

from __future__ import annotations

import dataclasses
import math
from functools import cache

import numpy as np
import pytest
from magsphere.online.heading import magnetic_heading_deg
from magsphere.online.types import AccelSample, Calibration, HeadingOutput, MagSample

from magsphere import simulate
from magsphere.service import Frame, Service
from magsphere.service_config import ChecksSection, ServiceConfig, ServiceSection

F = 50.0
N = 3000
SEG = slice(1500, 2000)  # 10 s of the level part (the figure-8 is samples 0..999)


class ListSink:
    def __init__(self) -> None:
        self.outs: list[HeadingOutput] = []
        self.cals: list[Calibration] = []

    def heading(self, vehicle: str, out: HeadingOutput) -> None:
        self.outs.append(out)

    def calibration(self, vehicle: str, cal: Calibration) -> None:
        self.cals.append(cal)

    def status(self, vehicle: str, status: dict) -> None:
        pass


@cache
def _drive() -> simulate.Drive:
    return simulate.make_drive("figure8+level", N, 8)


def _pairs() -> list[tuple[AccelSample, MagSample]]:
    d = _drive()
    out = []
    for i in range(N):
        m, a, _ = simulate.samples_at(d, i)
        out.append((a, m))
    return out


def _run(pairs, checks: ChecksSection | None = None) -> tuple[Service, ListSink]:
    sink = ListSink()
    cfg = ServiceConfig(service=ServiceSection(vehicle="o", state_dir="", field_strength=F,
                                               reorder_window_s=0.01),
                        checks=checks or ChecksSection())
    svc = Service(cfg, sinks=[sink])
    for a, m in pairs:
        if a is not None:
            svc.process(Frame("accel", "o", a))
        if m is not None:
            svc.process(Frame("mag", "o", m))
    svc.release_due(math.inf)
    return svc, sink


@cache
def _clean() -> tuple[Service, ListSink]:
    return _run(_pairs())


def _heading_delta_deg(a: Calibration, b: Calibration) -> float:
    """Largest heading difference (deg) between two calibrations on the clean drive."""
    rec = _drive().rec
    ha = magnetic_heading_deg(a.apply_body(rec.raw_clean), rec.accel_clean)
    hb = magnetic_heading_deg(b.apply_body(rec.raw_clean), rec.accel_clean)
    return float(np.max(np.abs((ha - hb + 180.0) % 360.0 - 180.0)))


def _err_deg(outs: list[HeadingOutput], seqs=None) -> np.ndarray:
    """|published heading - true heading| (deg) of the outputs (of the seqs given)."""
    yaw = _drive().rec.yaw_deg
    e = [abs((o.heading_deg - yaw[o.seq] + 180.0) % 360.0 - 180.0) for o in outs
         if o.heading_deg is not None and (seqs is None or o.seq in seqs)]
    return np.array(e)


def _check(svc: Service, sink: ListSink, reason: str | None, refused: int,
           good_seqs: set[int], undetectable: set[int] = frozenset()) -> None:
    st = svc.status("o")
    assert "internal_error" not in st["dropped"], st["dropped"]
    assert "invalid_mag" not in st["dropped"], st["dropped"]
    if reason is not None:
        assert st["vehicle"]["faults"][reason] == refused, st["vehicle"]["faults"]
        assert st["dropped"].get(reason, 0) == refused, st["dropped"]
    # one heading per good sample, none for a refused one
    seqs = [o.seq for o in sink.outs]
    assert len(seqs) == len(set(seqs)) == len(good_seqs)
    assert set(seqs) == good_seqs
    # the calibration in force: within 0.5 deg of heading of the clean run's
    cal = svc.vehicles["o"].estimator.calibration
    ref = _clean()[0].vehicles["o"].estimator.calibration
    assert cal is not None and ref is not None
    assert _heading_delta_deg(cal, ref) <= 0.5
    # headings keep flowing with a calibration in force after the fault
    after = [o for o in sink.outs if o.seq >= SEG.stop]
    assert after and all(o.heading_deg is not None and o.state == "accepted" for o in after)
    # the headings published in the fault's stretch are as good as the clean run's
    seg = (set(range(SEG.start, SEG.stop)) & good_seqs) - undetectable
    clean_seg = _err_deg(_clean()[1].outs, seg)
    got = _err_deg(sink.outs, seg)
    assert got.size == len(seg)
    if seg:
        assert np.sqrt(np.mean(got**2)) <= np.sqrt(np.mean(clean_seg**2)) + 0.5


def _replace_mag(pairs, i: int, **kw) -> None:
    a, m = pairs[i]
    pairs[i] = (a, dataclasses.replace(m, **kw))


def test_clean_run_is_accepted_and_accurate() -> None:
    svc, sink = _clean()
    assert len(sink.outs) == N
    assert not svc.status("o")["dropped"]
    assert all(v == 0 for k, v in svc.vehicles["o"].faults.items() if k != "mag_rate_changes")
    later = [o for o in sink.outs if o.seq >= 1200]
    assert all(o.state == "accepted" for o in later)
    assert np.sqrt(np.mean(_err_deg(later) ** 2)) < 2.0


def _faulty(name: str, sensor_id: int = 7, scale: float = 1e6):
    """(pairs, checks to use) for one fault: the injections of the tests below and
    of the table at the end (``scale``: of the "huge" samples)."""
    pairs = _pairs()
    checks = ChecksSection()
    if name == "stuck 6 s":
        frozen = pairs[SEG.start][1].field
        for i in range(SEG.start, SEG.start + 300):
            _replace_mag(pairs, i, field=frozen)
    elif name == "saturated 10 s":
        rng_ = float(1.5 * np.abs(_drive().rec.raw).max())
        for i in range(SEG.start, SEG.stop):
            f = np.clip(np.asarray(pairs[i][1].field) + (3.0 * rng_, 0.0, 0.0), -rng_, rng_)
            _replace_mag(pairs, i, field=tuple(f))
        checks = ChecksSection(mag_range=rng_)
    elif name == "clock back 0.8 s":
        for i in range(SEG.start, SEG.start + 100):
            a, m = pairs[i]
            pairs[i] = (a, dataclasses.replace(m, t_s=m.t_s - 0.8))
    elif name == "duplicates":
        out = []
        for i, p in enumerate(pairs):
            out.append(p)
            if SEG.start <= i < SEG.stop and (i - SEG.start) % 5 == 0:
                out.append((None, p[1]))
        pairs = out
    elif name == "gap 5 min":
        for i in range(SEG.start, N):
            a, m = pairs[i]
            pairs[i] = (dataclasses.replace(a, t_s=a.t_s + 300.0),
                        dataclasses.replace(m, t_s=m.t_s + 300.0))
    elif name == "other sensor":
        for i in range(SEG.start, SEG.stop, 3):
            f = np.asarray(pairs[i][1].field) * 0.6 + (20.0, -15.0, 5.0)
            _replace_mag(pairs, i, field=tuple(f), sensor_id=sensor_id)
    elif name == "all zero":
        for i in range(SEG.start, SEG.stop, 4):
            _replace_mag(pairs, i, field=(0.0, 0.0, 0.0))
    elif name == "huge x1e6":
        for i in range(SEG.start, SEG.stop, 7):
            _replace_mag(pairs, i, field=tuple(np.asarray(pairs[i][1].field) * scale))
    elif name == "spikes 30 F":
        rng = np.random.default_rng(1)
        for i in range(SEG.start, SEG.stop, 7):
            v = rng.normal(size=3)
            _replace_mag(pairs, i, field=tuple(np.asarray(pairs[i][1].field) + 30.0 * F * v))
    elif name == "burst 40 % 4 s":
        from magsphere import sim

        d = _drive()
        rec = sim.add_burst(d.rec, float(d.rec.t_s[SEG.start]), 4.0, rel=0.4,
                            rng=np.random.default_rng(4))
        for i in np.nonzero(rec.disturbed)[0]:
            _replace_mag(pairs, int(i), field=tuple(rec.raw[i]))
    return pairs, checks


def test_stuck_sensor_is_refused_after_stuck_s() -> None:
    pairs, _ = _faulty("stuck 6 s")  # 6 s of the same value while turning
    svc, sink = _run(pairs)
    refused = set(range(SEG.start + 25, SEG.start + 300))
    # the first stuck_s (0.5 s = 25 samples) of the run cannot be told from a sensor
    # at rest: published, and wrong by as much as the vehicle turned meanwhile
    first = set(range(SEG.start + 1, SEG.start + 25))
    _check(svc, sink, "mag_stuck", len(refused), set(range(N)) - refused, first)
    # without the check the frozen value is published as the heading, wrong by tens
    # of degrees while the vehicle turns, with the calibration's confidence
    svc0, sink0 = _run(pairs, ChecksSection(stuck_s=0.0))
    assert len(sink0.outs) == N
    bad = _err_deg(sink0.outs, refused)
    assert bad.max() > 20.0
    assert all(o.uncertainty_deg is not None for o in sink0.outs if o.seq in refused)


def test_saturation_at_the_sensor_range_is_refused() -> None:
    # a magnet near the sensor drives x to full scale (1.5x the largest normal value)
    pairs, checks = _faulty("saturated 10 s")
    assert checks.mag_range > 0
    svc, sink = _run(pairs, checks)
    refused = set(range(SEG.start, SEG.stop))
    _check(svc, sink, "mag_saturated", len(refused), set(range(N)) - refused)


def test_timestamps_going_backwards_and_a_clock_reset() -> None:
    d = _drive()
    # at 1500 the sensor's clock steps back 0.8 s: samples older than the newest one
    # seen are refused until the clock has caught up
    pairs, _ = _faulty("clock back 0.8 s")
    # at 2200 the sensor restarts (clock back to 0) and so does the IMU's
    t_reset = float(d.rec.t_s[2200])
    for i in range(2200, N):
        a, m = pairs[i]
        pairs[i] = (dataclasses.replace(a, t_s=a.t_s - t_reset),
                    dataclasses.replace(m, t_s=m.t_s - t_reset))
    newest, refused = -math.inf, set()
    for i, (_, m) in enumerate(pairs):
        if newest - 2.0 <= m.t_s < newest:
            refused.add(i)
        else:
            newest = m.t_s
    assert 30 <= len(refused) <= 41
    svc, sink = _run(pairs)
    _check(svc, sink, "mag_time_backwards", len(refused), set(range(N)) - refused)
    faults = svc.vehicles["o"].faults
    assert faults["mag_clock_resets"] == 1 and faults["accel_clock_resets"] == 1
    # after the reset the headings are still tilt-compensated (the IMU's new time
    # base was taken, not its old samples)
    assert not any(o.level_assumed for o in sink.outs if o.seq > 2200)
    ts = [o.t_s for o in sink.outs if o.seq < 2200]
    assert ts == sorted(ts)  # the published headings never step back in time


def test_duplicated_frames_get_one_heading() -> None:
    dup = list(range(SEG.start, SEG.stop, 5))  # the same seq and t (and field) once more
    out, _ = _faulty("duplicates")
    assert len(out) == N + len(dup)
    svc, sink = _run(out)
    _check(svc, sink, "mag_duplicate", len(dup), set(range(N)))


def test_gap_of_minutes_is_counted_and_headings_go_on() -> None:
    pairs, _ = _faulty("gap 5 min")  # 5 minutes without any frame
    svc, sink = _run(pairs)
    _check(svc, sink, None, 0, set(range(N)))
    assert svc.vehicles["o"].faults["mag_gaps"] == 1
    assert not any(o.level_assumed for o in sink.outs if o.seq >= SEG.start)


def test_sudden_sample_rate_changes() -> None:
    pairs = _pairs()
    t = [m.t_s for _, m in pairs]
    new_t = list(t[: SEG.start])
    for i in range(SEG.start, N):  # 200 Hz from 1500, 10 Hz from 2200
        dt = 1 / 200 if i < 2200 else 1 / 10
        new_t.append(new_t[-1] + dt)
    pairs = [(dataclasses.replace(a, t_s=new_t[i]), dataclasses.replace(m, t_s=new_t[i]))
             for i, (a, m) in enumerate(pairs)]
    svc, sink = _run(pairs)
    _check(svc, sink, None, 0, set(range(N)))
    v = svc.status("o")["vehicle"]
    assert v["faults"]["mag_rate_changes"] == 2
    assert v["mag_rate_hz"] == pytest.approx(10.0, rel=0.01)
    assert _clean()[0].status("o")["vehicle"]["mag_rate_hz"] == pytest.approx(50.0, rel=0.01)


def test_samples_of_another_sensor_are_refused() -> None:
    # a second magnetometer (id 7) on the same key: another offset and scale
    other = list(range(SEG.start, SEG.stop, 3))
    pairs, _ = _faulty("other sensor", sensor_id=7)
    svc, sink = _run(pairs)
    _check(svc, sink, "mag_wrong_sensor", len(other), set(range(N)) - set(other))
    # a configured id: only that sensor's samples are taken
    svc7, sink7 = _run(pairs, ChecksSection(sensor_id=7))
    assert {o.seq for o in sink7.outs} == set(other)
    assert svc7.vehicles["o"].faults["mag_wrong_sensor"] == N - len(other)


def test_all_zero_samples_are_refused() -> None:
    zero = list(range(SEG.start, SEG.stop, 4))
    pairs, _ = _faulty("all zero")
    for i in range(SEG.start, SEG.stop, 9):  # and a dead accelerometer now and then
        a, m = pairs[i]
        pairs[i] = (dataclasses.replace(a, accel=(0.0, 0.0, 0.0)), m)
    svc, sink = _run(pairs)
    _check(svc, sink, "mag_zero", len(zero), set(range(N)) - set(zero))
    assert svc.vehicles["o"].faults["accel_zero"] == len(range(SEG.start, SEG.stop, 9))
    # a zero accelerometer sample is not used for tilt: the previous one is
    assert not any(o.level_assumed for o in sink.outs if o.seq >= SEG.start)


@pytest.mark.parametrize("scale", [30.0, 1e6, 1e300])
def test_huge_values_are_refused(scale) -> None:
    huge = list(range(SEG.start, SEG.stop, 7))
    pairs, _ = _faulty("huge x1e6", scale=scale)
    svc, sink = _run(pairs)
    _check(svc, sink, "mag_implausible", len(huge), set(range(N)) - set(huge))


def test_huge_values_without_the_checks_publish_wrong_headings() -> None:
    """What the magnitude checks prevent: a spike's heading published with the
    calibration's confidence (the estimator alone keeps its fit, not the output).
    Either check alone keeps every spike from being published as a heading."""
    huge = list(range(SEG.start, SEG.stop, 7))
    pairs, _ = _faulty("spikes 30 F")  # 30x spikes in random directions
    svc0, sink0 = _run(pairs, ChecksSection(max_norm_ratio=1e100, field_tolerance=0.0))
    assert len(sink0.outs) == N
    assert _err_deg(sink0.outs, set(huge)).max() > 20.0
    assert all(o.uncertainty_deg is not None for o in sink0.outs if o.seq in huge)
    # the raw magnitude check alone: refused, no heading
    svc, sink = _run(pairs, ChecksSection(field_tolerance=0.0))
    _check(svc, sink, "mag_implausible", len(huge), set(range(N)) - set(huge))
    # the corrected-field check alone: answered with a null heading
    svc1, sink1 = _run(pairs, ChecksSection(max_norm_ratio=1e100))
    assert svc1.vehicles["o"].faults["heading_withheld_field"] == len(huge)
    nulls = {o.seq for o in sink1.outs if o.heading_deg is None and o.seq >= SEG.start}
    assert nulls == set(huge)
    cal1 = svc1.vehicles["o"].estimator.calibration
    assert _heading_delta_deg(cal1, _clean()[0].vehicles["o"].estimator.calibration) <= 0.5


def test_disturbance_burst_headings_are_withheld_not_published_wrong() -> None:
    """A 40 % field disturbance for 4 s (a truck alongside): the samples whose
    |corrected| leaves F by more than checks.field_tolerance get a null heading."""
    from magsphere import sim

    d = _drive()
    rec = sim.add_burst(d.rec, float(d.rec.t_s[SEG.start]), 4.0, rel=0.4,
                        rng=np.random.default_rng(4))
    pairs = _pairs()
    for i in np.nonzero(rec.disturbed)[0]:
        _replace_mag(pairs, int(i), field=tuple(rec.raw[i]))
    burst = set(np.nonzero(rec.disturbed)[0].tolist())
    assert len(burst) == 200
    svc0, sink0 = _run(pairs, ChecksSection(field_tolerance=0.0))
    wrong0 = _err_deg(sink0.outs, burst)
    svc, sink = _run(pairs)
    withheld = {o.seq for o in sink.outs if o.heading_deg is None and o.seq >= SEG.start}
    assert withheld <= burst and withheld  # only disturbed samples lose their heading
    assert svc.vehicles["o"].faults["heading_withheld_field"] == len(withheld)
    wrong = _err_deg(sink.outs, burst)
    # fewer wrong headings published than without the check
    assert np.count_nonzero(wrong > 5.0) < np.count_nonzero(wrong0 > 5.0)
    assert len(sink.outs) == N  # every sample answered (null or not)
    cal = svc.vehicles["o"].estimator.calibration
    assert _heading_delta_deg(cal, _clean()[0].vehicles["o"].estimator.calibration) <= 0.5


@pytest.mark.parametrize("value", [1.0, 0.5, 1e101, float("inf"), float("nan")])
def test_impossible_max_norm_ratio_is_refused(value) -> None:
    from magsphere.online.config import ConfigError

    with pytest.raises(ConfigError, match="checks.max_norm_ratio"):
        ChecksSection(max_norm_ratio=value)


def test_a_lasting_change_of_magnitude_is_learned_anew() -> None:
    """A field that stays 10x stronger (a new magnetised part) is refused only for
    NORM_RESEED_AFTER samples; then the magnitude reference is learned anew."""
    from magsphere.vehicle import NORM_RESEED_AFTER

    pairs = _pairs()
    for i in range(SEG.start, N):
        _replace_mag(pairs, i, field=tuple(np.asarray(pairs[i][1].field) * 10.0))
    svc, sink = _run(pairs)
    faults = svc.vehicles["o"].faults
    assert faults["mag_norm_reference_resets"] == 1
    assert faults["mag_implausible"] == NORM_RESEED_AFTER
    assert len(sink.outs) == N - NORM_RESEED_AFTER


# --------------------------------------------------------------------------- table
# ``python tests/test_reliability_faults.py`` prints, for the faults above, what the
# checks refuse and what happens with every check off (docs/reliability.md).


def _table() -> None:
    import sys

    from benchmarks.soak import CHECKS_OFF

    ref = _clean()[0].vehicles["o"].estimator.calibration
    seg = set(range(SEG.start, SEG.stop))
    sys.stdout.write("| fault | refused / withheld (checks on) | cal. delta on / off (deg) "
                     "| headings > 5 deg off in the stretch, on / off |\n|---|---|---|---|\n")
    for name in ("stuck 6 s", "saturated 10 s", "clock back 0.8 s", "duplicates", "gap 5 min",
                 "other sensor", "all zero", "huge x1e6", "spikes 30 F", "burst 40 % 4 s"):
        row = []
        for on in (True, False):
            if not on and name in ("duplicates", "all zero"):
                row.append(("-", "n/a (always on)", "n/a"))
                continue
            # without the sensor id check the other sensor's samples look like ours
            pairs, checks = _faulty(name, 7 if on else 0)
            try:
                svc, sink = _run(pairs, checks if on else CHECKS_OFF)
            except Exception as exc:  # noqa: BLE001 - reported in the table
                row.append((f"raised {exc!r}", "-", "-"))
                continue
            v = svc.vehicles["o"]
            faults = {k: n for k, n in v.faults.items() if n and k != "mag_rate_changes"}
            cal = v.estimator.calibration
            delta = _heading_delta_deg(cal, ref) if cal is not None else float("nan")
            wrong = int(np.count_nonzero(_err_deg(sink.outs, seg) > 5.0))
            row.append((faults, f"{delta:.3f}", wrong))
        sys.stdout.write(f"| {name} | {row[0][0]} | {row[0][1]} / {row[1][1]} "
                         f"| {row[0][2]} / {row[1][2]} |\n")


if __name__ == "__main__":
    _table()
