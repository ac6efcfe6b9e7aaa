"""The service end to end (CONVENTIONS.md "Service contract (Zenoh)").

Zenoh tests run ``python -m magsphere run`` as a child process and talk to it from
this process (and, in the first one, from a ``magsphere simulate`` child) over
loopback only: explicit tcp/127.0.0.1 endpoints, multicast scouting off (ZenohLink).
Ports 17500-17549 are this file's range, one per test. CAN tests run the Service
and the CanFrontend in a thread of this process on python-can's ``virtual`` bus
(a unique channel per test). Every wait is bounded; every child is stopped (by
its own PID) in a ``finally``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import re
import signal
import struct
import subprocess
import sys
import threading
import time
import tomllib
import typing
import uuid
from datetime import datetime
from pathlib import Path

import can
import numpy as np
import pytest
from magsphere.online import OnlineCalibrator
from magsphere.online.config import ConfigError, EstimatorConfig
from magsphere.online.types import AccelSample, Calibration, HeadingOutput, MagSample
from magsphere.transport import wire
from magsphere.transport.can_io import CanCodec, CanSettings, samples_from_log
from magsphere.transport.zenoh_io import ZenohLink, ZenohSettings
from testkit import child_env

import magsphere
from magsphere import cli, simulate
from magsphere.can_frontend import CanFrontend
from magsphere.geomag import field_at
from magsphere.persistence import load_calibration, save_calibration
from magsphere.service import Frame, Service
from magsphere.service_config import (
    CanSection,
    LocationSection,
    ServiceConfig,
    ServiceSection,
    ZenohSection,
    apply_flags,
    load_service_config,
)

ROOT = Path(__file__).resolve().parents[1]
HOST = "127.0.0.1"
F = 50.0
CONTRACT_KEYS = {"t", "seq", "heading_deg", "true_heading_deg", "uncertainty_deg", "state",
                 "field", "units"}
#: Besides the contract's keys the heading says when no accelerometer sample was
#: available ("Without an accelerometer ... the output says so", CONVENTIONS.md).
EXTRA_HEADING_KEYS = {"level_assumed", "disturbed"}
RECORD_KEYS = {"format", "offset", "matrix", "field_strength", "units", "convention",
               "seed_model", "quality", "state", "created"}
STATES = {"collecting", "converging", "accepted", "rejected"}


def ep(port: int) -> str:
    return f"tcp/{HOST}:{port}"


# --------------------------------------------------------------------------- helpers



class ServiceProc:
    """A ``magsphere run`` child; stderr (the log) goes to a file."""

    def __init__(self, proc: subprocess.Popen, log_path: Path) -> None:
        self.proc = proc
        self.log_path = log_path
        self.stop_s: float | None = None

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_log(self, text: str, timeout_s: float = 20.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in self.log():
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.02)
        raise AssertionError(f"service: no {text!r} (exit {self.proc.poll()}):\n{self.log()}")

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGTERM (SIGKILL after timeout_s); the exit code. Sets stop_s."""
        if self.proc.poll() is None:
            t0 = time.monotonic()
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
            self.stop_s = time.monotonic() - t0
        return self.proc.returncode


@contextlib.contextmanager
def service(tmp: Path, port: int, *args: str, ready: bool = True):
    """``python -m magsphere run --listen tcp/127.0.0.1:PORT ARGS...``, stopped at exit."""
    log_path = tmp / f"service-{port}-{uuid.uuid4().hex[:6]}.log"
    cmd = [sys.executable, "-m", "magsphere", "run", "--listen", ep(port), *args]
    with open(log_path, "wb") as logf:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=child_env(), stdout=subprocess.DEVNULL,
                                stderr=logf)
    svc = ServiceProc(proc, log_path)
    try:
        if ready:
            svc.wait_log("magsphere running")
        yield svc
    finally:
        svc.stop()


@contextlib.contextmanager
def peer(port: int):
    """A ZenohLink peer of this process connected to the service (loopback only)."""
    link = ZenohLink(ZenohSettings(mode="peer", listen=(), connect=(ep(port),)))
    link.open()
    try:
        assert link.wait_for_peers(1, 10.0), f"no Zenoh session with {ep(port)}"
        yield link
    finally:
        link.close()


class Collector:
    """A subscriber callback keeping (key, payload, encoding) of every sample."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes, str | None]] = []
        self._cond = threading.Condition()

    def __call__(self, key: str, payload: bytes, encoding: str | None, attachment) -> None:
        with self._cond:
            self.items.append((key, payload, encoding))
            self._cond.notify_all()

    def wait(self, n: int, timeout_s: float = 20.0) -> list[tuple[str, bytes, str | None]]:
        """At least n items (or what came within timeout_s)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while len(self.items) < n:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
            return list(self.items)

    def wait_for(self, pred, timeout_s: float = 10.0):
        """The newest item for which pred(item) is true, waiting for it (None on timeout)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for item in reversed(self.items):
                    if pred(item):
                        return item
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)


def sync(link: ZenohLink, vehicle: str) -> list:
    """A get round trip to the service: our declarations, sent before it, are known there."""
    return link.get_replies(f"vehicle/{vehicle}/mag/calibration", 5.0)


def publishers(link: ZenohLink, vehicle: str, encoding: str = "json"):
    """(raw, accel) publishers (CongestionControl.BLOCK: nothing dropped silently)."""
    mag_enc = wire.encode_payload(MagSample(0.0, 0, (0.0, 0.0, 0.0)), encoding)[1]
    acc_enc = wire.encode_payload(AccelSample(0.0, 0, (0.0, 0.0, 0.0)), encoding)[1]
    raw = link.publisher(f"vehicle/{vehicle}/mag/raw", mag_enc, reliable_block=True)
    acc = link.publisher(f"vehicle/{vehicle}/imu/accel", acc_enc, reliable_block=True)
    assert raw.wait_matching(10.0), "the service did not subscribe to the raw key"
    assert acc.wait_matching(10.0), "the service did not subscribe to the accel key"
    return raw, acc


def offline_calibration(drive: simulate.Drive) -> Calibration:
    est = OnlineCalibrator(field_strength=F)
    for m, a in zip(drive.rec.raw, drive.rec.accel, strict=True):
        est.update(m, a)
    assert est.calibration is not None
    return est.calibration


def wrap180(deg):
    return (np.asarray(deg, dtype=float) + 180.0) % 360.0 - 180.0


def error_summary(err: np.ndarray) -> tuple[float, float, float]:
    """(RMS, circular mean offset, RMS after removing the offset), degrees."""
    off = float(np.degrees(np.angle(np.mean(np.exp(1j * np.radians(err))))))
    rest = wrap180(err - off)
    return float(np.sqrt(np.mean(err**2))), off, float(np.sqrt(np.mean(rest**2)))


def write_toml(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


# --------------------------------------------------------------------------- one drive over Zenoh

DRIVE_PORT = 17501
DRIVE_SAMPLES = 3000
DRIVE_SEED = 1


@dataclasses.dataclass
class DriveRun:
    drive: simulate.Drive
    state_dir: Path
    headings: list[tuple[str, bytes, str | None]]
    compensated: list[tuple[str, bytes, str | None]]
    status: list[dict]
    calibration_msgs: list[tuple[str, bytes, str | None]]
    replies_before: list
    replies_after: list
    alive_running: list[str]
    alive_stopped: list[str]
    simulate_rc: int
    simulate_out: str
    service_rc: int
    service_stop_s: float
    service_log: str


@pytest.fixture(scope="module")
def drive_run(tmp_path_factory) -> DriveRun:
    """Service child + ``magsphere simulate`` child (3000 samples, figure 8 then level
    drive, as fast as possible); this process subscribes to everything."""
    tmp = tmp_path_factory.mktemp("drive")
    state = tmp / "state"
    cfg = write_toml(tmp / "service.toml", "[service]\nstatus_period_s = 0.5\n")
    drive = simulate.make_drive("figure8+level", DRIVE_SAMPLES, DRIVE_SEED)
    heads, comp, stat, cals = Collector(), Collector(), Collector(), Collector()
    with service(tmp, DRIVE_PORT, "--vehicle", "car1", "--state-dir", str(state),
                 "--field-strength", "50", "--config", str(cfg)) as svc:
        with peer(DRIVE_PORT) as link:
            link.subscribe("vehicle/car1/heading", heads)
            link.subscribe("vehicle/car1/mag/compensated", comp)
            link.subscribe("vehicle/car1/mag/status", stat)
            link.subscribe("vehicle/car1/mag/calibration", cals)
            replies_before = sync(link, "car1")
            alive_running = link.liveliness_alive("vehicle/car1/alive/**", 2.0)
            sim = subprocess.run(
                [sys.executable, "-m", "magsphere", "simulate", "--vehicle", "car1",
                 "--connect", ep(DRIVE_PORT), "--samples", str(DRIVE_SAMPLES), "--speed", "0",
                 "--scenario", "figure8+level", "--seed", str(DRIVE_SEED)],
                cwd=ROOT, env=child_env(), capture_output=True, text=True, timeout=60)
            heads.wait(DRIVE_SAMPLES, 20.0)
            # a status message counting every frame of the drive
            stat.wait_for(lambda it: json.loads(it[1]).get("used", 0) >= 2 * DRIVE_SAMPLES,
                          5.0)
            replies_after = sync(link, "car1")
            rc = svc.stop()
            deadline = time.monotonic() + 5.0
            alive_stopped = link.liveliness_alive("vehicle/car1/alive/**", 1.0)
            while alive_stopped and time.monotonic() < deadline:
                time.sleep(0.1)
                alive_stopped = link.liveliness_alive("vehicle/car1/alive/**", 1.0)
    return DriveRun(
        drive=drive, state_dir=state, headings=heads.wait(0, 0), compensated=comp.wait(0, 0),
        status=[json.loads(p) for _, p, _ in stat.wait(0, 0)], calibration_msgs=cals.wait(0, 0),
        replies_before=replies_before, replies_after=replies_after,
        alive_running=alive_running, alive_stopped=alive_stopped, simulate_rc=sim.returncode,
        simulate_out=sim.stdout + sim.stderr, service_rc=rc, service_stop_s=svc.stop_s or 0.0,
        service_log=svc.log(),
    )


def _headings(run: DriveRun) -> list[dict]:
    return [json.loads(p) for _, p, _ in run.headings]


def test_drive_simulator_published_everything(drive_run: DriveRun) -> None:
    assert drive_run.simulate_rc == 0, drive_run.simulate_out
    assert f"published {DRIVE_SAMPLES} samples" in drive_run.simulate_out


def test_heading_payload_follows_the_contract(drive_run: DriveRun) -> None:
    assert drive_run.headings, drive_run.service_log[-3000:]
    for key, payload, encoding in drive_run.headings:
        assert key == "vehicle/car1/heading"
        assert encoding == "application/json"
        h = json.loads(payload)
        assert set(h) == CONTRACT_KEYS | EXTRA_HEADING_KEYS, sorted(h)
        assert type(h["t"]) is float and math.isfinite(h["t"])
        assert type(h["seq"]) is int and h["seq"] >= 0
        assert h["state"] in STATES
        assert h["units"] == "uT"
        assert h["true_heading_deg"] is None  # no [location]: never guessed
        assert type(h["level_assumed"]) is bool
        if h["heading_deg"] is None:
            assert h["field"] is None and h["uncertainty_deg"] is None
        else:
            assert type(h["heading_deg"]) is float and 0.0 <= h["heading_deg"] < 360.0
            assert type(h["uncertainty_deg"]) is float and h["uncertainty_deg"] > 0
            assert isinstance(h["field"], list) and len(h["field"]) == 3
            assert all(type(v) is float for v in h["field"])
            # the compensated field is in uT: |field| close to the 50 uT asked for
            assert abs(math.hypot(*h["field"]) - F) < 5.0


def test_one_heading_per_raw_sample_with_its_t_and_seq(drive_run: DriveRun) -> None:
    heads = _headings(drive_run)
    rec = drive_run.drive.rec
    assert [h["seq"] for h in heads] == list(range(DRIVE_SAMPLES))  # each once, in order
    assert [h["t"] for h in heads] == [float(t) for t in rec.t_s]
    # the accelerometer frame of each sample was published before it: tilt compensated
    level = [h["seq"] for h in heads if h["level_assumed"]]
    assert level == [], (len(level), level[:20], [heads[i]["state"] for i in level[:5]])
    comp = [json.loads(p) for _, p, _ in drive_run.compensated]
    assert [c["seq"] for c in comp] == list(range(DRIVE_SAMPLES))
    for c, h in zip(comp, heads, strict=True):
        assert c["field"] == h["field"] and c["t"] == h["t"] and c["state"] == h["state"]


def test_state_goes_to_accepted(drive_run: DriveRun) -> None:
    heads = _headings(drive_run)
    states = [h["state"] for h in heads]
    assert states[0] == "collecting"
    first = states.index("accepted")
    assert first < 2000, f"accepted only at sample {first}"
    assert all(s == "accepted" for s in states[first:])
    assert all(h["heading_deg"] is None for h in heads[:first])
    assert all(h["heading_deg"] is not None for h in heads[first:])


def test_heading_error_after_convergence_within_1_deg_rms(drive_run: DriveRun) -> None:
    heads = _headings(drive_run)
    truth = drive_run.drive.rec.yaw_deg
    last = heads[-1000:]
    assert all(h["heading_deg"] is not None for h in last)
    err = wrap180([h["heading_deg"] - truth[h["seq"]] for h in last])
    rms, offset, rest = error_summary(err)
    assert rms < 1.0, (f"heading error over the last 1000 samples: RMS {rms:.2f} deg, "
                       f"mean offset {offset:.2f} deg, RMS after removing it {rest:.2f} deg")


def test_calibration_get_returns_the_record(drive_run: DriveRun) -> None:
    # before the first calibration: an error reply, not silence
    before = drive_run.replies_before
    assert len(before) == 1 and not before[0].ok
    assert b"no calibration" in before[0].payload
    after = drive_run.replies_after
    assert len(after) == 1 and after[0].ok, after
    assert after[0].key == "vehicle/car1/mag/calibration"
    assert after[0].encoding == "application/json"
    rec = json.loads(after[0].payload)
    assert RECORD_KEYS <= set(rec), sorted(RECORD_KEYS - set(rec))
    assert rec["format"] == "magsphere.calibration/1"
    # the service stamps its records (they used to say "created": null)
    created = datetime.fromisoformat(rec["created"])
    assert created.utcoffset() is not None and created.utcoffset().total_seconds() == 0
    assert rec["software_version"] == magsphere.__version__
    assert rec["state"] == "accepted"
    assert rec["units"] == "uT" and rec["field_strength"] == F
    assert rec["convention"] == "symmetric"
    assert len(rec["offset"]) == 3 and np.array(rec["matrix"]).shape == (3, 3)
    assert set(rec["seed_model"]) == {"kx", "ky", "kz", "alpha_deg", "beta_deg", "gamma_deg"}
    assert {"samples", "coverage", "fit_error", "condition", "positive_definite"} <= set(
        rec["quality"])
    assert rec["quality"]["positive_definite"] is True
    wire.calibration_from_json(after[0].payload)  # a usable record
    # the offset found is the simulated hard iron
    true_offset = drive_run.drive.rec.distortion.offset
    assert np.allclose(rec["offset"], true_offset, atol=1.0), (rec["offset"], true_offset)
    # published on change too: the last message is the record the get returns
    assert drive_run.calibration_msgs
    key, payload, enc = drive_run.calibration_msgs[-1]
    assert key == "vehicle/car1/mag/calibration" and enc == "application/json"
    assert json.loads(payload) == rec


def test_liveliness_token_while_running_only(drive_run: DriveRun) -> None:
    assert drive_run.alive_running == ["vehicle/car1/alive/magsphere"]
    assert drive_run.alive_stopped == []


def test_status_messages_carry_counters(drive_run: DriveRun) -> None:
    st = drive_run.status
    assert len(st) >= 2
    for s in st:
        for k in ("received", "used", "dropped", "dropped_total", "queue_depth", "rate_hz",
                  "vehicles", "uptime_s"):
            assert k in s, k
        assert isinstance(s["dropped"], dict)
        assert s["vehicle"]["vehicle"] == "car1" and s["vehicle"]["state"] in STATES
        assert "mag_in" in s["vehicle"]["counters"]
    used = [s["used"] for s in st]
    assert used == sorted(used)  # counters only grow
    last = st[-1]
    assert last["received"] == last["used"] == 2 * DRIVE_SAMPLES  # raw + accel
    assert last["dropped"] == {} and last["dropped_total"] == 0
    assert last["vehicle"]["counters"]["mag_in"] == DRIVE_SAMPLES
    assert last["vehicle"]["counters"]["accel_in"] == DRIVE_SAMPLES
    assert last["vehicle"]["state"] == "accepted"


def test_sigterm_exits_0_and_persists(drive_run: DriveRun) -> None:
    assert drive_run.service_rc == 0, drive_run.service_log[-3000:]
    assert drive_run.service_stop_s < 5.0
    cal = load_calibration(str(drive_run.state_dir / "car1.calibration.json"))
    assert cal is not None
    assert np.allclose(cal.offset, drive_run.drive.rec.distortion.offset, atol=1.0)


def test_restart_first_heading_is_already_accepted(drive_run: DriveRun, tmp_path) -> None:
    """Same --state-dir: the persisted calibration is in force from the first frame."""
    port = 17502
    drive = simulate.make_drive("level", 50, DRIVE_SEED)  # same seed: same distortion
    heads = Collector()
    with service(tmp_path, port, "--vehicle", "car1", "--state-dir", str(drive_run.state_dir),
                 "--field-strength", "50"):
        with peer(port) as link:
            link.subscribe("vehicle/car1/heading", heads)
            replies = sync(link, "car1")
            # warm start at start-up: the stored calibration answers gets at once
            assert len(replies) == 1 and replies[0].ok, replies
            stored = load_calibration(str(drive_run.state_dir / "car1.calibration.json"))
            assert wire.calibration_from_json(replies[0].payload).offset.tolist() == (
                stored.offset.tolist())
            raw_pub, acc_pub = publishers(link, "car1")
            for i in range(len(drive.rec)):
                m, a, _ = simulate.samples_at(drive, i)
                acc_pub.put(wire.accel_to_json(a))
                raw_pub.put(wire.mag_to_json(m))
            got = heads.wait(len(drive.rec), 10.0)
    assert len(got) == len(drive.rec)
    first = json.loads(got[0][1])
    assert first["seq"] == 0
    assert first["state"] == "accepted"
    assert first["heading_deg"] is not None
    err = wrap180([json.loads(p)["heading_deg"] - drive.rec.yaw_deg[i]
                   for i, (_, p, _) in enumerate(got)])
    assert np.sqrt(np.mean(err**2)) < 2.0


# --------------------------------------------------------------------------- stream order


class ListSink:
    def __init__(self) -> None:
        self.outs: list[HeadingOutput] = []

    def heading(self, vehicle: str, out: HeadingOutput) -> None:
        self.outs.append(out)

    def calibration(self, vehicle: str, cal: Calibration) -> None:
        pass

    def status(self, vehicle: str, status: dict) -> None:
        pass


def _order_service(window: float = 0.01, clock=time.monotonic) -> tuple[Service, ListSink]:
    sink = ListSink()
    cfg = ServiceConfig(service=ServiceSection(vehicle="o", state_dir="", field_strength=F,
                                               reorder_window_s=window))
    return Service(cfg, sinks=[sink], clock=clock), sink


class FakeClock:
    """A monotonic clock (s) that moves only when told to."""

    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def _frames(drive: simulate.Drive, accel_offset_s: float = 0.0):
    for i in range(len(drive.rec)):
        m, a, _ = simulate.samples_at(drive, i)
        a = AccelSample(a.t_s + accel_offset_s, a.seq, a.accel)
        yield Frame("accel", "o", a), Frame("mag", "o", m)


def test_raw_sample_waits_for_the_accelerometer_sample_of_its_time() -> None:
    """Zenoh delivers each key on its own thread: a raw sample may come before the
    accelerometer sample of its instant, or a whole stream may run ahead. The
    headings must be those of the in-order stream."""
    drive = simulate.make_drive("figure8+level", 2500, 8)
    ref_svc, ref = _order_service()
    for fa, fm in _frames(drive):
        ref_svc.process(fa)
        assert ref_svc.process(fm) is ref.outs[-1]  # in order: nothing waits
    assert ref_svc.status()["mag_held"] == 0
    assert ref.outs[-1].state == "accepted" and not any(o.level_assumed for o in ref.outs[1:])

    swapped_svc, swapped = _order_service()
    for fa, fm in _frames(drive):  # every raw sample before its accelerometer sample
        swapped_svc.process(fm)
        swapped_svc.process(fa)
    assert swapped.outs == ref.outs
    assert swapped_svc.status()["mag_held"] == len(drive.rec)

    pairs = list(_frames(drive))

    def one_stream_ahead(leader: int, lead: int) -> tuple[Service, ListSink]:
        """Frame ``leader`` (0 accel, 1 mag) of each pair ``lead`` pairs early."""
        svc, sink = _order_service()
        for i in range(len(pairs) + lead):
            if i < len(pairs):
                svc.process(pairs[i][leader])
            if i >= lead:
                svc.process(pairs[i - lead][1 - leader])
        return svc, sink

    # the raw stream 40 samples (0.8 s) ahead, as in a burst
    ahead_svc, ahead = one_stream_ahead(1, 40)
    assert ahead.outs == ref.outs
    st = ahead_svc.status()
    assert st["mag_hold_timeouts"] == 0 and st["mag_waiting"] == 0

    # the other way round: the accelerometer stream 300 samples (6 s) ahead, more
    # than the pipeline's own history keeps
    _, behind = one_stream_ahead(0, 300)
    assert behind.outs == ref.outs


def test_raw_samples_do_not_wait_for_a_stream_with_other_timestamps() -> None:
    """Accelerometer samples 5 ms before or after the raw ones: once its period is
    known, no raw sample waits for the stream."""
    drive = simulate.make_drive("level", 300, 8)
    # 5 ms before: the first raw sample waits (the period is not known yet) and the
    # next accelerometer sample lets it through; 5 ms after: none ever waits
    for offset, held in ((-0.005, 1), (0.005, 0)):
        svc, sink = _order_service()
        for fa, fm in _frames(drive, offset):
            svc.process(fa)
            svc.process(fm)
        st = svc.status()
        assert (st["mag_held"], st["mag_hold_timeouts"], st["mag_waiting"]) == (held, 0, 0), offset
        assert [o.seq for o in sink.outs] == list(range(len(drive.rec)))
        assert not any(o.level_assumed for o in sink.outs[1:])


def test_status_reports_the_in_service_latency(monkeypatch) -> None:
    """Frames stamped at arrival (as the transports do): the status carries p50/p99/max
    of arrival -> heading handed to the sinks, over the last LATENCY_WINDOW headings."""
    import magsphere.service as service_mod

    drive = simulate.make_drive("level", 200, 8)
    clock = FakeClock()  # stands still while a frame is processed: latency = its age

    def feed(svc, age_ms) -> None:
        for i in range(len(drive.rec)):
            m, a, _ = simulate.samples_at(drive, i)
            now_ns = svc.clock_ns()
            svc.process(Frame("accel", "o", a, None, now_ns))
            svc.process(Frame("mag", "o", m, None, now_ns - age_ms(i) * 1_000_000))
            clock.t += 0.02

    svc, sink = _order_service(window=0.0, clock=clock)
    st0 = svc.status()
    assert st0["latency_p99_ms"] is None and st0["latency_samples"] == 0  # nothing answered yet
    feed(svc, lambda i: 3 + i % 5)  # arrived 3 to 7 ms ago
    st = svc.status()
    assert len(sink.outs) == 200
    assert st["latency_samples"] == 200
    ages = [3 + i % 5 for i in range(200)]
    assert st["latency_p50_ms"] == pytest.approx(float(np.percentile(ages, 50)), abs=1e-3)
    assert st["latency_p99_ms"] == pytest.approx(float(np.percentile(ages, 99)), abs=1e-3)
    assert st["latency_max_ms"] == pytest.approx(7.0, abs=1e-3)
    # only the last LATENCY_WINDOW headings count: the 150 old ones (500 ms) drop out
    monkeypatch.setattr(service_mod, "LATENCY_WINDOW", 50)
    svc, sink = _order_service(window=0.0, clock=clock)
    feed(svc, lambda i: 500 if i < 150 else 3)
    st = svc.status()
    assert st["latency_samples"] == 50
    assert st["latency_max_ms"] == pytest.approx(3.0, abs=1e-3)


@pytest.mark.parametrize("value", [0.0, 0.5, float("nan")])
def test_impossible_gil_switch_interval_is_refused(value) -> None:
    with pytest.raises(ConfigError, match="service.gil_switch_interval_s"):
        ServiceSection(gil_switch_interval_s=value)


def test_held_raw_samples_are_used_when_the_wait_runs_out() -> None:
    drive = simulate.make_drive("level", 50, 8)
    clock = FakeClock()
    svc, sink = _order_service(window=0.01, clock=clock)
    pairs = list(_frames(drive))
    for fa, fm in pairs[:10]:
        svc.process(fa)
        svc.process(fm)
    for k, (_, fm) in enumerate(pairs[10:15]):  # the accelerometer stream stops
        clock.t = 1000.0 + 0.001 * k  # each waits reorder_window_s from its arrival
        svc.process(fm)
    assert len(sink.outs) == 10 and svc.status()["mag_waiting"] == 5
    svc.release_due(1000.0 + 0.0099)  # no wait is over yet
    assert len(sink.outs) == 10
    svc.release_due(1000.0 + 0.0121)  # those of the first three are
    assert [o.seq for o in sink.outs] == list(range(13))
    clock.t = 1000.0 + 0.015
    svc.release_due()  # the service's clock says when
    assert [o.seq for o in sink.outs] == list(range(15))
    st = svc.status("o")
    assert (st["mag_held"], st["mag_hold_timeouts"], st["mag_waiting"]) == (5, 5, 0)
    assert st["vehicle"]["counters"]["mag_hold_timeouts"] == 5
    # without waiting (reorder_window_s = 0) the sample is used at once
    svc0, sink0 = _order_service(window=0.0)
    svc0.process(pairs[0][1])
    assert len(sink0.outs) == 1
    # and without an accelerometer subscription (zenoh.accel = false) too
    cfg = ServiceConfig(service=ServiceSection(vehicle="o", state_dir=""),
                        zenoh=ZenohSection(accel=False))
    sink1 = ListSink()
    Service(cfg, sinks=[sink1]).process(pairs[0][1])
    assert len(sink1.outs) == 1


# --------------------------------------------------------------------------- binary encoding


def test_binary_encoding_out_and_binary_or_json_in(tmp_path) -> None:
    port = 17503
    seed = 2
    state = tmp_path / "state"
    state.mkdir()
    cal = offline_calibration(simulate.make_drive("figure8+level", 3000, seed))
    save_calibration(str(state / "car2.calibration.json"), cal)
    loc = LocationSection(latitude_deg=48.137, longitude_deg=11.575, altitude_m=520.0,
                          date="2026-06-01")
    decl = field_at(loc.latitude_deg, loc.longitude_deg, loc.altitude_m, loc.when())
    cfg = write_toml(tmp_path / "service.toml",
                     "[location]\nlatitude_deg = 48.137\nlongitude_deg = 11.575\n"
                     "altitude_m = 520.0\ndate = \"2026-06-01\"\n")
    drive = simulate.make_drive("level", 400, seed)
    n = len(drive.rec)
    heads, comp = Collector(), Collector()
    with service(tmp_path, port, "--vehicle", "car2", "--state-dir", str(state),
                 "--field-strength", "50", "--encoding", "binary", "--config", str(cfg)):
        with peer(port) as link:
            link.subscribe("vehicle/car2/heading", heads)
            link.subscribe("vehicle/car2/mag/compensated", comp)
            sync(link, "car2")
            raw_bin, acc_bin = publishers(link, "car2", "binary")
            raw_json, acc_json = publishers(link, "car2", "json")
            for i in range(n):  # even samples binary, odd ones JSON
                m, a, _ = simulate.samples_at(drive, i)
                if i % 2 == 0:
                    acc_bin.put(wire.encode_accel(a))
                    raw_bin.put(wire.encode_mag(m))
                else:
                    acc_json.put(wire.accel_to_json(a))
                    raw_json.put(wire.mag_to_json(m))
            got = heads.wait(n, 10.0)
            got_comp = comp.wait(n, 5.0)
    assert len(got) == n
    outs = []
    for _, payload, encoding in got:
        assert encoding == "zenoh/bytes;magsphere.heading/2"
        assert payload[:2] == wire.MAGIC and len(payload) == wire.FRAME_SIZES[wire.KIND_HEADING]
        outs.append(wire.decode_heading(payload))
    assert [o.seq for o in outs] == list(range(n))
    assert [o.t_s for o in outs] == [float(t) for t in drive.rec.t_s]
    assert all(o.state == "accepted" and o.units == "uT" for o in outs)
    assert all(o.heading_deg is not None and o.field is not None for o in outs)
    assert not any(o.level_assumed for o in outs)
    # true heading = magnetic heading + declination (location configured)
    for o in outs:
        expect = (o.heading_deg + decl.declination_deg) % 360.0
        assert abs(wrap180(o.true_heading_deg - expect)) < 0.01
    err = wrap180([o.heading_deg - drive.rec.yaw_deg[o.seq] for o in outs])
    assert np.sqrt(np.mean(err**2)) < 2.0
    assert [wire.decode_heading(p).seq for _, p, _ in got_comp] == list(range(n))


# --------------------------------------------------------------------------- malformed frames


def _bad_frames() -> list[tuple[str, str, bytes, str]]:
    """(stream, encoding, payload, expected dropped-counter key)."""
    good = wire.encode_mag(MagSample(1.0, 1, (10.0, 20.0, 30.0)))
    nan_body = good[:4] + struct.pack("<dIHfff", 1.0, 1, 0, math.nan, 1.0, 2.0)
    binary = wire.binary_encoding("mag")
    js = wire.ENCODING_JSON
    return [
        ("mag", binary, good[:9], "bad_mag_frame:wrong_size"),                 # short
        ("mag", binary, good + b"\x00\x00", "bad_mag_frame:wrong_size"),       # long
        ("mag", binary, good[:2] + bytes([7]) + good[3:], "bad_mag_frame:bad_version"),
        ("mag", binary, nan_body, "bad_mag_frame:not_finite"),                 # NaN inside
        ("mag", binary, b"XX" + good[2:], "bad_mag_frame:bad_format"),         # bad magic
        ("mag", binary, good[:3] + bytes([2]) + good[4:], "bad_mag_frame:wrong_kind"),
        ("mag", "zenoh/bytes", b"\x00\x01 not a frame", "bad_mag_frame:bad_format"),
        ("mag", js, b"{this is not json", "bad_mag_frame:bad_json"),           # garbage
        ("mag", js, b"\xff\xfe\x00", "bad_mag_frame:bad_json"),                # not UTF-8
        ("mag", js, b'{"t": 1.0, "seq": 3}', "bad_mag_frame:missing_key"),
        ("mag", js, b'{"seq": 3, "field": [1, 2, 3]}', "bad_mag_frame:missing_key"),
        ("mag", js, b'{"t": 1.0, "seq": 3, "field": [NaN, 2, 3]}', "bad_mag_frame:not_finite"),
        ("mag", js, b'{"t": 1.0, "seq": 3, "field": [1, 2]}', "bad_mag_frame:bad_value"),
        ("mag", js, b'{"t": 1.0, "seq": -3, "field": [1, 2, 3]}', "bad_mag_frame:bad_value"),
        ("mag", js, b"[1.0, 2.0, 3.0]", "bad_mag_frame:bad_json"),
        ("mag", js, b"{" + b" " * 70_000 + b"}", "bad_mag_frame:too_large"),
        ("accel", js, b'{"t": 1.0, "seq": 3}', "bad_accel_frame:missing_key"),
        ("accel", binary, good, "bad_accel_frame:wrong_kind"),                 # a mag frame
    ]


def test_wire_reasons_of_every_malformed_frame() -> None:
    """Unit check of the counter names (the same frames as the end-to-end test)."""
    svc = Service(ServiceConfig(service=ServiceSection(vehicle="u", state_dir="")))
    expected: dict[str, int] = {}
    for kind, enc, payload, key in _bad_frames():
        with pytest.raises(wire.WireError) as exc:
            wire.decode_payload(kind, payload, None if enc == "zenoh/bytes" else enc)
        assert f"bad_{kind}_frame:{exc.value.reason.value}" == key, str(exc.value)
        assert svc.process(Frame(kind, "u", payload, None if enc == "zenoh/bytes" else enc)) is None
        expected[key] = expected.get(key, 0) + 1
    assert dict(svc.dropped) == expected
    assert svc.vehicles == {}  # nothing reached a pipeline


def test_malformed_frames_are_counted_while_good_ones_flow(tmp_path) -> None:
    port = 17504
    cfg = write_toml(tmp_path / "service.toml", "[service]\nstatus_period_s = 0.3\n")
    drive = simulate.make_drive("level", 300, 5)
    n = len(drive.rec)
    bad = _bad_frames() * 3
    expected: dict[str, int] = {}
    for _, _, _, key in bad:
        expected[key] = expected.get(key, 0) + 1
    heads, stat = Collector(), Collector()
    with service(tmp_path, port, "--vehicle", "car3", "--state-dir", str(tmp_path / "state"),
                 "--field-strength", "50", "--config", str(cfg)) as svc:
        with peer(port) as link:
            link.subscribe("vehicle/car3/heading", heads)
            link.subscribe("vehicle/car3/mag/status", stat)
            sync(link, "car3")
            raw_pub, acc_pub = publishers(link, "car3")
            pubs = {}
            for kind, enc, _, _ in bad:
                if (kind, enc) not in pubs:
                    key = "vehicle/car3/mag/raw" if kind == "mag" else "vehicle/car3/imu/accel"
                    pubs[(kind, enc)] = link.publisher(key, enc, reliable_block=True)
            for i in range(n):  # a bad frame after most good ones
                m, a, _ = simulate.samples_at(drive, i)
                acc_pub.put(wire.accel_to_json(a))
                raw_pub.put(wire.mag_to_json(m))
                if i < len(bad):
                    kind, enc, payload, _ = bad[i]
                    pubs[(kind, enc)].put(payload)
            got = heads.wait(n, 15.0)
            last = stat.wait_for(
                lambda it: sum(json.loads(it[1])["dropped"].values()) >= len(bad), 10.0)
            alive = svc.proc.poll() is None
    assert alive, svc.log()[-3000:]
    assert [json.loads(p)["seq"] for _, p, _ in got] == list(range(n))
    assert last is not None, "no status message counting the malformed frames"
    st = json.loads(last[1])
    assert st["dropped"] == expected
    assert st["dropped_total"] == len(bad)
    assert st["received"] == 2 * n + len(bad)
    assert st["used"] == 2 * n
    assert svc.proc.returncode == 0


# --------------------------------------------------------------------------- fleet


def test_fleet_one_estimator_per_vehicle(tmp_path) -> None:
    port = 17505
    vehicles = {"fleet-a": 11, "fleet-b": 12, "fleet-c": 13}
    samples = 3000
    drives = {v: simulate.make_drive("figure8+level", samples, s) for v, s in vehicles.items()}
    # The 18 000 frames go out in one burst, faster than the estimators take them:
    # with the estimator thread the headings would be answered ahead of the fit (by
    # design), and the last ones could carry an older state. This test is about the
    # fleet, so the estimators run inline (test_estimator_thread.py covers the thread).
    cfg = write_toml(tmp_path / "service.toml",
                     "[service]\nqueue_size = 100000\nestimator_thread = false\n"
                     "status_period_s = 0.5\n")
    heads, cals, status = Collector(), Collector(), Collector()
    with service(tmp_path, port, "--vehicle", "*", "--state-dir", str(tmp_path / "state"),
                 "--field-strength", "50", "--config", str(cfg)):
        with peer(port) as link:
            link.subscribe("vehicle/*/heading", heads)
            link.subscribe("vehicle/*/mag/calibration", cals)
            link.subscribe("vehicle/*/mag/status", status)
            for v in vehicles:
                sync(link, v)
            pubs = {v: publishers(link, v) for v in vehicles}
            payloads = {v: [(wire.accel_to_json(a), wire.mag_to_json(m)) for m, a, _ in
                            (simulate.samples_at(d, i) for i in range(samples))]
                        for v, d in drives.items()}
            for i in range(samples):
                for v in vehicles:
                    pubs[v][1].put(payloads[v][i][0])
                    pubs[v][0].put(payloads[v][i][1])
            got = heads.wait(samples * len(vehicles), 30.0)
            replies = {v: link.get_replies(f"vehicle/{v}/mag/calibration", 5.0)
                       for v in vehicles}
            unknown = link.get_replies("vehicle/fleet-x/mag/calibration", 5.0)
            alive = link.liveliness_alive("vehicle/*/alive/**", 2.0)
            # each vehicle's raw and accel keys declared to Zenoh (cached routes), in the status
            n_keys = 2 * len(vehicles)
            item = status.wait_for(lambda it: json.loads(it[1])["zenoh"]["counters"][
                "keys_declared"] == n_keys, 10.0)
            assert item is not None, [json.loads(p)["zenoh"] for _, p, _ in status.wait(0, 0)[-1:]]
            declared = json.loads(item[1])["zenoh"]["counters"]
            assert declared["samples_keys_over_cap"] == 0
            assert declared["callback_errors"] == 0
    by_vehicle: dict[str, list[dict]] = {v: [] for v in vehicles}
    for key, payload, _ in got:
        by_vehicle[key.split("/")[1]].append(json.loads(payload))
    offsets = {}
    for v, d in drives.items():
        hs = by_vehicle[v]
        assert [h["seq"] for h in hs] == list(range(samples)), v
        assert [h["t"] for h in hs] == [float(t) for t in d.rec.t_s], v
        assert hs[-1]["state"] == "accepted", v
        err = wrap180([h["heading_deg"] - d.rec.yaw_deg[h["seq"]] for h in hs[-500:]])
        assert np.sqrt(np.mean(err**2)) < 2.0, v
        assert len(replies[v]) == 1 and replies[v][0].ok, (v, replies[v])
        assert replies[v][0].key == f"vehicle/{v}/mag/calibration"
        rec = json.loads(replies[v][0].payload)
        assert rec["format"] == "magsphere.calibration/1" and RECORD_KEYS <= set(rec)
        assert np.allclose(rec["offset"], d.rec.distortion.offset, atol=1.0), v
        offsets[v] = np.array(rec["offset"])
        assert any(k == f"vehicle/{v}/mag/calibration" for k, _, _ in cals.wait(0, 0)), v
        assert load_calibration(str(tmp_path / "state" / f"{v}.calibration.json")) is not None
    names = list(offsets)
    for i in range(len(names)):  # each vehicle has its own calibration
        for j in range(i + 1, len(names)):
            assert np.linalg.norm(offsets[names[i]] - offsets[names[j]]) > 2.0
    assert len(unknown) == 1 and not unknown[0].ok
    assert alive == sorted(f"vehicle/{v}/alive/magsphere" for v in vehicles)


# --------------------------------------------------------------------------- CAN (virtual bus)


def _can_config(tmp: Path, channel: str) -> ServiceConfig:
    return ServiceConfig(
        service=ServiceSection(vehicle="bus1", transport="can", state_dir=str(tmp / "state"),
                               field_strength=F, status_period_s=0.2),
        can=CanSection(interface="virtual", channel=channel, heading_rate_hz=0.0),
    )


def test_can_virtual_bus_end_to_end(tmp_path) -> None:
    channel = f"magsphere-test-{uuid.uuid4().hex}"
    cfg = _can_config(tmp_path, channel)
    codec = CanCodec.from_settings(CanSettings(interface="virtual", channel=channel))
    heading_id = codec.message("heading").frame_id
    samples = 3000
    drive = simulate.make_drive("figure8+level", samples, 6)
    service_ = Service(cfg)
    front = CanFrontend(service_, cfg)
    service_.sinks.append(front)
    thread = threading.Thread(target=service_.run, kwargs={"duration_s": 60.0}, daemon=True)
    tx = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    rx = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    headings: list[dict] = []
    try:
        front.start()
        thread.start()
        bad = 0
        for i in range(samples):
            m, a, _ = simulate.samples_at(drive, i)
            tx.send(codec.encode_sample(a))
            tx.send(codec.encode_sample(m))
            if i % 500 == 100:  # wrong DLC (a MagRaw frame of 5 bytes) and an unknown id
                short = codec.encode_sample(m)
                tx.send(can.Message(arbitration_id=short.arbitration_id, data=short.data[:5],
                                    is_extended_id=False))
                tx.send(can.Message(arbitration_id=0x555, data=bytes(8), is_extended_id=False))
                bad += 1
        deadline = time.monotonic() + 30.0
        while len(headings) < samples and time.monotonic() < deadline:
            msg = rx.recv(timeout=0.5)
            if msg is not None and msg.arbitration_id == heading_id:
                headings.append(codec.db.decode_message(msg.arbitration_id, msg.data))
        status = service_.status("bus1")
    finally:
        service_.stop_event.set()
        thread.join(10.0)
        front.close()
        tx.shutdown()
        rx.shutdown()
    assert not thread.is_alive()
    assert len(headings) == samples
    assert [int(h["counter"]) for h in headings] == [i % 256 for i in range(samples)]
    states = [str(h["state"]) for h in headings]
    assert states[-1] == "accepted"
    first = states.index("accepted")
    assert all(h["heading_valid"] == 1 for h in headings[first:])
    err = wrap180([float(h["heading"]) - drive.rec.yaw_deg[i]
                   for i, h in enumerate(headings) if i >= samples - 500])
    assert np.sqrt(np.mean(err**2)) < 2.0
    assert dict(service_.dropped) == {"bad_can_frame:wrong_dlc": bad,
                                      "bad_can_frame:unknown_id": bad}
    assert status["used"] == 2 * samples
    assert status["vehicle"]["counters"]["mag_in"] == samples
    assert load_calibration(str(tmp_path / "state" / "bus1.calibration.json")) is not None


def _replay(path: Path, codec: CanCodec) -> tuple[list[HeadingOutput], list[str]]:
    outs: list[HeadingOutput] = []

    class Sink:
        def heading(self, vehicle: str, out: HeadingOutput) -> None:
            outs.append(out)

        def calibration(self, vehicle: str, cal: Calibration) -> None:
            pass

        def status(self, vehicle: str, status: dict) -> None:
            pass

    cfg = ServiceConfig(service=ServiceSection(vehicle="replay", transport="can", state_dir="",
                                               field_strength=F))
    svc = Service(cfg, sinks=[Sink()])
    bad: list[str] = []
    for _, sample, reason in samples_from_log(path, codec):
        if sample is None:
            bad.append(reason)
            continue
        kind = "mag" if isinstance(sample, MagSample) else (
            "accel" if isinstance(sample, AccelSample) else "gyro")
        returned = svc.process(Frame(kind, "replay", sample))
        if kind == "mag":
            assert returned is outs[-1]
    return outs, bad


def test_can_log_replay_candump_and_blf_give_identical_headings(tmp_path) -> None:
    codec = CanCodec.from_settings(CanSettings(interface="virtual", channel="replay"))
    logs = {}
    for suffix in (".log", ".blf"):
        path = tmp_path / f"drive{suffix}"
        rc = cli.main(["simulate", "--can-log", str(path), "--samples", "2400", "--seed", "7",
                       "--scenario", "figure8+level"])
        assert rc == 0 and path.stat().st_size > 0
        logs[suffix] = _replay(path, codec)
    (outs_log, bad_log), (outs_blf, bad_blf) = logs[".log"], logs[".blf"]
    assert bad_log == [] and bad_blf == []
    assert len(outs_log) == 2400
    assert outs_log == outs_blf  # every field of every heading, exactly
    assert outs_log[-1].state == "accepted" and outs_log[-1].heading_deg is not None


# --------------------------------------------------------------------------- configuration


@pytest.mark.parametrize("text, names", [
    ("[service]\nvehicel = \"x\"\n", ("vehicel", "did you mean 'vehicle'")),
    ("[servce]\nvehicle = \"x\"\n", ("[servce]", "[service]")),
    ("[zenoh.keys]\nheadng = \"vehicle/{vehicle}/h\"\n", ("zenoh.keys", "headng")),
])
def test_unknown_config_key_exits_2_naming_it(tmp_path, text, names) -> None:
    cfg = write_toml(tmp_path / "bad.toml", text)
    r = subprocess.run([sys.executable, "-m", "magsphere", "run", "--config", str(cfg),
                        "--listen", ep(17506)], cwd=ROOT, env=child_env(), capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    for name in names:
        assert name in r.stderr, r.stderr


def test_flags_override_the_file(tmp_path) -> None:
    port = 17507
    cfg = write_toml(tmp_path / "service.toml",
                     "[service]\nvehicle = \"fromfile\"\nencoding = \"binary\"\n"
                     f"state_dir = \"{tmp_path / 'file-state'}\"\nfield_strength = 10.0\n"
                     "[zenoh]\nlisten = [\"tcp/127.0.0.1:17549\"]\n")
    merged = apply_flags(load_service_config(str(cfg)), vehicle="car9", encoding="json",
                         listen=[ep(port)], state_dir=str(tmp_path / "flag-state"),
                         field_strength=50.0)
    assert merged.service.vehicle == "car9" and merged.service.encoding == "json"
    assert merged.zenoh.listen == (ep(port),)
    assert merged.service.field_strength == 50.0
    assert merged.service.state_dir == str(tmp_path / "flag-state")
    assert apply_flags(load_service_config(str(cfg))).service.vehicle == "fromfile"
    # and the service itself: keys of the flag's vehicle, JSON out, flag's endpoint
    heads = Collector()
    with service(tmp_path, port, "--config", str(cfg), "--vehicle", "car9", "--encoding",
                 "json", "--state-dir", str(tmp_path / "flag-state")):
        with peer(port) as link:
            assert link.liveliness_alive("vehicle/*/alive/**", 2.0) == [
                "vehicle/car9/alive/magsphere"]
            link.subscribe("vehicle/car9/heading", heads)
            sync(link, "car9")
            raw_pub, _ = publishers(link, "car9")
            raw_pub.put(wire.mag_to_json(MagSample(1.0, 42, (10.0, 20.0, 30.0))))
            got = heads.wait(1, 10.0)
    assert len(got) == 1
    assert got[0][2] == "application/json" and json.loads(got[0][1])["seq"] == 42
    assert json.loads(got[0][1])["units"] == "uT"  # field_strength given (file and flag)


def _dataclass_fields(cls) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


def test_example_config_documents_every_option(tmp_path) -> None:
    path = ROOT / "configs" / "service.toml"
    shipped = load_service_config(str(path))  # loads as it stands ...
    # ... with its site-specific values (location, field strength) commented out
    assert not shipped.location.configured and shipped.service.field_strength == 0.0
    # the documentation check reads those examples too: "# key = value" lines
    site = re.sub(r"(?m)^# ((?:latitude_deg|longitude_deg|altitude_m|date|field_strength) = )",
                  r"\1", path.read_text())
    path = tmp_path / "service-site.toml"
    path.write_text(site)
    doc = tomllib.loads(site)
    cfg = load_service_config(str(path))
    assert isinstance(cfg, ServiceConfig)
    # every table of ServiceConfig, every key of its dataclass (nested: [zenoh.keys])
    hints = typing.get_type_hints(ServiceConfig)

    def check(table: dict, cls, where: str) -> None:
        sub = {f.name for f in dataclasses.fields(cls)
               if dataclasses.is_dataclass(typing.get_type_hints(cls)[f.name])}
        want = _dataclass_fields(cls) - sub
        got = set(table) - sub
        assert got == want, (where, sorted(want - got), sorted(got - want))
        for name in sub:
            check(table[name], typing.get_type_hints(cls)[name], f"{where}.{name}")

    assert set(doc) == {f.name for f in dataclasses.fields(ServiceConfig)}
    for f in dataclasses.fields(ServiceConfig):
        if f.name != "estimator":
            check(doc[f.name], hints[f.name], f.name)
    # [estimator] refers to configs/estimator.toml, which documents every key
    assert "configs/estimator.toml" in site
    est = tomllib.loads((ROOT / "configs" / "estimator.toml").read_text())["estimator"]
    assert set(est) == _dataclass_fields(EstimatorConfig)
    # every value is the dataclass default, except the documented examples
    defaults = ServiceConfig()
    for section in [f.name for f in dataclasses.fields(ServiceConfig)
                    if f.name not in ("location", "estimator")]:
        got, ref = getattr(cfg, section), getattr(defaults, section)
        diff = {f.name for f in dataclasses.fields(ref) if getattr(got, f.name) != getattr(
            ref, f.name)}
        assert diff <= {"field_strength"}, (section, diff)
    assert cfg.location.configured
    # valid for `magsphere run --config configs/service.toml` (loopback; test port)
    r = subprocess.run([sys.executable, "-m", "magsphere", "run", "--config", str(path),
                        "--listen", ep(17508), "--state-dir", str(tmp_path / "state"),
                        "--duration", "0.5"], cwd=ROOT, env=child_env(), capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "declination" in r.stderr and "magsphere running" in r.stderr


def test_systemd_unit() -> None:
    text = (ROOT / "configs" / "magsphere.service").read_text()
    sections: dict[str, dict[str, str]] = {}
    current = None
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            current = line.strip("[]")
            sections[current] = {}
            continue
        key, _, value = line.partition("=")
        sections[current][key] = value
    assert set(sections) == {"Unit", "Service", "Install"}
    svc = sections["Service"]
    assert svc["Type"] == "notify" and int(svc["WatchdogSec"]) > 0  # magsphere/sdnotify.py
    for key, want in (("SystemCallFilter", "@system-service"), ("RestrictNamespaces", "yes"),
                      ("ProtectClock", "yes"), ("ProtectHostname", "yes")):
        assert svc[key] == want, key
    assert svc["MemoryMax"].endswith(("M", "G"))
    assert "magsphere run --config /etc/magsphere/service.toml" in svc["ExecStart"]
    assert svc["Restart"] == "on-failure"
    assert svc["StateDirectory"] == "magsphere"
    assert svc["KillSignal"] == "SIGTERM"
    assert svc["User"] and svc["User"] not in ("root", "0")
    assert sections["Install"]["WantedBy"] == "multi-user.target"


def test_a_status_round_computes_the_latency_figures_once() -> None:
    """Every vehicle's status message of a round carries the same process latency
    figures, computed once per round (a percentile over LATENCY_WINDOW values)."""
    cfg = ServiceConfig(service=ServiceSection(vehicle="*", state_dir="", field_strength=F,
                                               reorder_window_s=0.0, status_period_s=0.5))
    class StatusSink(ListSink):
        def __init__(self) -> None:
            super().__init__()
            self.statuses: list[tuple[str, dict]] = []

        def status(self, vehicle: str, status: dict) -> None:
            self.statuses.append((vehicle, status))

    sink = StatusSink()
    svc = Service(cfg, sinks=[sink])
    drive = simulate.make_drive("level", 50, 8)
    for i in range(len(drive.rec)):
        m, _, _ = simulate.samples_at(drive, i)
        for v in ("a", "b", "c"):
            svc.process(Frame("mag", v, m, None, time.monotonic_ns()))
    calls = []
    real = svc.latency_ms
    svc.latency_ms = lambda: calls.append(1) or real()
    time.sleep(0.51)
    for _ in range(10):  # the round may span calls (PERIODIC_BUDGET_S); one round
        svc.periodic()
    assert len(calls) == 1
    got = [s for v, s in sink.statuses if v in ("a", "b", "c")]
    assert len(got) == 3 and all(s["latency_samples"] == 150 for s in got)
    assert len({s["latency_p99_ms"] for s in got}) == 1
