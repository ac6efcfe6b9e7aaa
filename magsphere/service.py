"""``magsphere run``: one process wiring a source, the estimators and the sinks.

Transport threads (Zenoh callbacks, the CAN receive thread) only put frames on a
bounded queue; the main thread takes them in order, decodes, runs the vehicle's
pipeline and publishes. When the queue is full the oldest frame is dropped and
counted (newest kept). A bad frame is counted by reason and dropped; nothing a
frame contains can stop the service. SIGTERM/SIGINT stop it cleanly: the last
calibration is persisted and the sessions are closed.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from magsphere.service_config import ServiceConfig
from magsphere.vehicle import VehiclePipeline, VehicleSettings
from online.types import (
    AccelSample,
    Calibration,
    GyroSample,
    HeadingOutput,
    InvalidSample,
    MagSample,
)
from transport import wire

log = logging.getLogger(__name__)

KINDS = ("mag", "accel", "gyro")


@dataclass(frozen=True, slots=True)
class Frame:
    """One item on the queue: a payload (Zenoh) or an already decoded sample (CAN)."""

    kind: str
    vehicle: str
    payload: Any
    encoding: str | None = None
    received_ns: int = 0


class Sink(Protocol):
    """Where outputs go (Zenoh publishers, CAN frames, tests)."""

    def heading(self, vehicle: str, out: HeadingOutput) -> None: ...
    def calibration(self, vehicle: str, cal: Calibration) -> None: ...
    def status(self, vehicle: str, status: dict) -> None: ...


class Service:
    """Vehicles, the frame queue and the processing loop (transport-neutral)."""

    def __init__(self, cfg: ServiceConfig, sinks: list[Sink] | None = None,
                 declination_deg: float | None = None) -> None:
        self.cfg = cfg
        self.sinks: list[Sink] = list(sinks or [])
        self.declination_deg = declination_deg
        self.vehicles: dict[str, VehiclePipeline] = {}
        self.queue: queue.Queue[Frame] = queue.Queue(maxsize=cfg.service.queue_size)
        self.counters: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._mount = np.array(cfg.service.mount, dtype=float)
        self._imu_mount = np.array(cfg.service.imu_mount, dtype=float)
        self._mount_identity = bool(np.allclose(self._mount, np.eye(3)))
        self._imu_identity = bool(np.allclose(self._imu_mount, np.eye(3)))
        self._last_status = time.monotonic()
        self._t_start = time.monotonic()
        self.stop_event = threading.Event()

    # -------------------------------------------------------------- intake
    def submit(self, frame: Frame) -> None:
        """Thread-safe: queue a frame; when full, drop the oldest (counted)."""
        with self._lock:
            self.counters["received"] += 1
            while True:
                try:
                    self.queue.put_nowait(frame)
                    return
                except queue.Full:
                    try:
                        self.queue.get_nowait()
                        self.dropped["queue_full"] += 1
                    except queue.Empty:
                        pass

    def drop(self, reason: str, detail: str = "") -> None:
        """Count a frame dropped before it reached the queue (transport-level)."""
        with self._lock:
            self.counters["received"] += 1
            self.dropped[reason] += 1
        if detail:
            log.debug("dropped frame (%s): %s", reason, detail)

    # ----------------------------------------------------------- processing
    def vehicle(self, vehicle_id: str) -> VehiclePipeline | None:
        """The pipeline of a vehicle, created on its first frame (None over the limit)."""
        p = self.vehicles.get(vehicle_id)
        if p is not None:
            return p
        if len(self.vehicles) >= self.cfg.service.max_vehicles:
            return None
        svc = self.cfg.service
        settings = VehicleSettings(
            vehicle=vehicle_id, state_dir=svc.state_dir or None,
            field_strength=svc.field_strength or None, units=svc.units,
            convention=svc.convention, estimator=self.cfg.estimator,
            gyro=self.cfg.gyro if svc.gyro_fusion else None,
            declination_deg=self.declination_deg, pair_max_gap_s=svc.pair_max_gap_s,
        )
        p = VehiclePipeline(settings)
        self.vehicles[vehicle_id] = p
        log.info("vehicle %s: pipeline created (%s)", vehicle_id,
                 "warm start" if p.estimator.calibration is not None else "cold start")
        self._announce(vehicle_id, p)
        return p

    def _decode(self, f: Frame) -> Any:
        if isinstance(f.payload, (MagSample, AccelSample, GyroSample)):
            return f.payload
        return wire.decode_payload(f.kind, f.payload, f.encoding)

    def process(self, f: Frame) -> HeadingOutput | None:
        """Handle one frame; bad frames are counted and dropped, never raised."""
        try:
            sample = self._decode(f)
        except wire.WireError as exc:
            self.dropped[f"bad_{f.kind}_frame"] += 1
            log.debug("bad %s frame from %s: %s", f.kind, f.vehicle, exc)
            return None
        p = self.vehicle(f.vehicle)
        if p is None:
            self.dropped["too_many_vehicles"] += 1
            return None
        try:
            return self._dispatch(p, f.vehicle, sample)
        except InvalidSample as exc:
            self.dropped[f"invalid_{f.kind}"] += 1
            log.debug("invalid %s sample: %s", f.kind, exc)
        except Exception:  # a bug must not stop a vehicle's service: count and go on
            self.dropped["internal_error"] += 1
            log.exception("internal error on a %s frame of %s", f.kind, f.vehicle)
        return None

    def _dispatch(self, p: VehiclePipeline, vehicle: str, s: Any) -> HeadingOutput | None:
        if isinstance(s, MagSample):
            if not self._mount_identity:
                s = MagSample(s.t_s, s.seq, tuple(self._mount @ np.asarray(s.field)), s.sensor_id)
            out = p.on_mag(s)
            self.counters["used"] += 1
            for sink in self.sinks:
                _safe(sink.heading, vehicle, out)
            cal = p.calibration_changed()
            if cal is not None:
                p.persist_if_due()
                for sink in self.sinks:
                    _safe(sink.calibration, vehicle, cal)
            return out
        if isinstance(s, AccelSample):
            if not self._imu_identity:
                s = AccelSample(s.t_s, s.seq, tuple(self._imu_mount @ np.asarray(s.accel)),
                                s.sensor_id)
            p.on_accel(s)
        elif isinstance(s, GyroSample):
            if not self._imu_identity:
                s = GyroSample(s.t_s, s.seq, tuple(self._imu_mount @ np.asarray(s.gyro)),
                               s.sensor_id)
            p.on_gyro(s)
        self.counters["used"] += 1
        return None

    def _announce(self, vehicle: str, p: VehiclePipeline) -> None:
        cal = p.calibration_changed()
        if cal is not None:
            for sink in self.sinks:
                _safe(sink.calibration, vehicle, cal)

    # -------------------------------------------------------------- status
    def status(self, vehicle: str | None = None) -> dict:
        """Process-level counters, plus the vehicle's when given."""
        up = time.monotonic() - self._t_start
        d: dict[str, Any] = {
            "uptime_s": up,
            "vehicles": len(self.vehicles),
            "received": self.counters["received"],
            "used": self.counters["used"],
            "dropped": dict(self.dropped),
            "dropped_total": sum(self.dropped.values()),
            "queue_depth": self.queue.qsize(),
            "rate_hz": self.counters["received"] / up if up > 0 else 0.0,
        }
        if vehicle is not None and vehicle in self.vehicles:
            d["vehicle"] = self.vehicles[vehicle].status()
        return d

    def periodic(self) -> None:
        """Status messages and deferred persistence, at most every status_period_s."""
        now = time.monotonic()
        if now - self._last_status < self.cfg.service.status_period_s:
            return
        self._last_status = now
        for vid, p in self.vehicles.items():
            p.persist_if_due()
            st = self.status(vid)
            for sink in self.sinks:
                _safe(sink.status, vid, st)
        total = self.status()
        log.info("status: %d vehicles, received %d, used %d, dropped %d %s, %.0f frames/s",
                 total["vehicles"], total["received"], total["used"], total["dropped_total"],
                 total["dropped"] or "", total["rate_hz"])

    def run(self, duration_s: float | None = None) -> None:
        """Process frames until stop_event is set (or duration_s passed)."""
        deadline = None if duration_s is None else time.monotonic() + duration_s
        while not self.stop_event.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            try:
                f = self.queue.get(timeout=0.05)
            except queue.Empty:
                self.periodic()
                continue
            self.process(f)
            # drain what is there without blocking, then housekeeping
            for _ in range(1000):
                try:
                    f = self.queue.get_nowait()
                except queue.Empty:
                    break
                self.process(f)
            self.periodic()
        self.shutdown()

    def shutdown(self) -> None:
        """Persist every vehicle's calibration in force."""
        for p in self.vehicles.values():
            p.persist_if_due()


def _safe(fn, *args) -> None:
    try:
        fn(*args)
    except Exception:  # a sink failure is logged; the service goes on
        log.exception("sink %s failed", getattr(fn, "__qualname__", fn))


def declination_for(cfg: ServiceConfig) -> float | None:
    """Declination (deg, east positive) from the World Magnetic Model, or None."""
    loc = cfg.location
    if not loc.configured:
        return None
    from magsphere.geomag import field_at

    g = field_at(loc.latitude_deg, loc.longitude_deg, loc.altitude_m, loc.when())
    if not math.isfinite(g.declination_deg):
        return None
    log.info("declination %.2f deg at %.4f, %.4f (%s)", g.declination_deg, loc.latitude_deg,
             loc.longitude_deg, g.model)
    return g.declination_deg
