"""``magsphere run``: one process wiring a source, the estimators and the sinks.

Transport threads (Zenoh callbacks, the CAN receive thread) only put frames on a
bounded queue; the main thread takes them in order, decodes, runs the vehicle's
pipeline and publishes. When the queue is full the oldest frame is dropped and
counted (newest kept). A bad frame is counted by reason (``bad_mag_frame:wrong_size``,
``bad_accel_frame:missing_key``, ...) and dropped; nothing a frame contains can stop
the service. Streams may reach the queue out of order (Zenoh runs each subscription
on its own thread): a raw sample waits, at most ``service.reorder_window_s``, for the
accelerometer sample of its time, and accelerometer/gyro samples running ahead of
the raw stream are kept until it gets there (see "stream order" below).
SIGTERM/SIGINT stop it cleanly: the last calibration is persisted and the
sessions are closed.
"""

from __future__ import annotations

import collections
import logging
import math
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol

import numpy as np

from magsphere.estimator_thread import EstimatorThread
from magsphere.online.types import (
    AccelSample,
    Calibration,
    GyroSample,
    HeadingOutput,
    InvalidSample,
    MagSample,
)
from magsphere.service_config import ServiceConfig
from magsphere.transport import wire
from magsphere.vehicle import VehiclePipeline, VehicleSettings

log = logging.getLogger(__name__)

KINDS = ("mag", "accel", "gyro")

#: An accelerometer stream with no frame for this long (s, arrival times) is taken
#: as stopped: raw samples are no longer held for it.
ACCEL_STREAM_TIMEOUT_S = 0.5
#: Longest wait (s) of a raw sample for an accelerometer stream not seen yet (a
#: vehicle's first ACCEL_STREAM_TIMEOUT_S); shorter than reorder_window_s, so a
#: vehicle without accelerometer pays little when it joins.
FIRST_ACCEL_WAIT_S = 0.05
#: Most raw samples held per vehicle (the oldest are used beyond it).
MAX_HELD = 1000
#: Most accelerometer (and gyro) samples kept ahead of a vehicle's raw stream.
MAX_AHEAD = 2000

#: Raw frames whose in-service latency (arrival at the transport callback to the
#: heading handed to the sinks) the status keeps for its p50/p99 (the most recent).
LATENCY_WINDOW = 8192

#: Status keys of Service.latency_ms.
_LATENCY_KEYS = ("latency_samples", "latency_p50_ms", "latency_p99_ms", "latency_max_ms")

#: Time (s) one call of Service.periodic may spend on status messages and writes
#: before it lets the queued frames through (at least one vehicle per call).
PERIODIC_BUDGET_S = 0.001

# Why a payload could not be decoded: (substring of the WireError text, reason).
# The dropped counter is ``bad_<kind>_frame:<reason>``; the first match wins.
_WIRE_REASONS: tuple[tuple[str, str], ...] = (
    ("too large", "too_large"),
    ("too short", "wrong_size"),
    ("wrong size", "wrong_size"),
    ("unsupported wire version", "bad_version"),
    ("bad magic", "bad_format"),
    ("cannot tell the form", "bad_format"),
    ("wrong kind", "wrong_kind"),
    ("unknown frame kind", "wrong_kind"),
    ("not finite", "not_finite"),
    ("non-finite", "not_finite"),
    ("is out of range", "not_finite"),
    ("missing key", "missing_key"),
    ("invalid JSON", "bad_json"),
    ("not valid UTF-8", "bad_json"),
    ("expected a JSON object", "bad_json"),
    ("duplicate key", "bad_json"),
    ("must be", "bad_value"),
)


def wire_reason(exc: Exception) -> str:
    """Short reason of a decoding failure (e.g. "wrong_size", "bad_json")."""
    text = str(exc)
    for needle, reason in _WIRE_REASONS:
        if needle in text:
            return reason
    return "invalid"


class Frame(NamedTuple):
    """One item on the queue: a payload (Zenoh) or an already decoded sample (CAN).

    A named tuple: built on a transport thread for every frame, so it must be cheap
    (half the cost of a frozen dataclass).
    """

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
        #: Why no true heading is published (None when one is): see declination_and_reason.
        self.true_heading_reason: str | None = None
        self.vehicles: dict[str, VehiclePipeline] = {}
        # SimpleQueue (C, no Condition objects: a put/get pair costs 0.1 us, not 1.3 us);
        # the bound is kept by submit().
        self.queue: queue.SimpleQueue[Frame] = queue.SimpleQueue()
        self._queue_size = cfg.service.queue_size
        self.counters: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._mount = np.array(cfg.service.mount, dtype=float)
        self._imu_mount = np.array(cfg.service.imu_mount, dtype=float)
        self._mount_identity = bool(np.allclose(self._mount, np.eye(3)))
        self._imu_identity = bool(np.allclose(self._imu_mount, np.eye(3)))
        self._last_status = time.monotonic()
        self._status_round: collections.deque[str] = collections.deque()
        self._window = cfg.service.reorder_window_s
        # vehicle -> [arrival (monotonic s) of the last accel frame, newest accel t_s,
        #             accel period (s of sample time) or None]
        self._accel_streams: dict[str, list] = {}
        # vehicle -> raw samples waiting for their accelerometer sample: (deadline, sample)
        self._held: dict[str, collections.deque[tuple[float, MagSample]]] = {}
        self._release_at = math.inf
        # (vehicle, "accel" | "gyro") -> samples ahead of the raw stream, arrival order
        self._ahead: dict[tuple[str, str], collections.deque] = {}
        self._first_mag: dict[str, float] = {}  # vehicle -> arrival of its first raw frame
        self._expect_accel = cfg.zenoh.accel if cfg.service.transport == "zenoh" else True
        self._t_start = time.monotonic()
        self.stop_event = threading.Event()
        #: Called from the processing loop at least every 50 ms (run.py: the systemd
        #: watchdog, magsphere.sdnotify): a stuck loop stops calling it.
        self.heartbeat: Callable[[], None] | None = None
        self.estimator_thread: EstimatorThread | None = None  # see start_estimator_thread
        # in-service latency (ns) of the last LATENCY_WINDOW headings, a ring
        self._latency_ns = np.zeros(LATENCY_WINDOW, dtype=np.int64)
        self._latency_n = 0
        self._round_latency: dict[str, Any] | None = None  # of the current status round
        #: Called on the processing thread at every periodic() (a sharded fleet's
        #: handovers, magsphere/shard.py); exceptions are logged, never raised.
        self.housekeeping: list[Callable[[], None]] = []
        #: When set, a pipeline is created only for the vehicles it admits (a sharded
        #: fleet: not for a vehicle just handed over whose frames were still queued).
        self.admit: Callable[[str], bool] | None = None

    # -------------------------------------------------------------- intake
    def submit(self, frame: Frame) -> None:
        """Thread-safe: queue a frame; when full, drop the oldest (counted)."""
        q = self.queue
        with self._lock:
            self.counters["received"] += 1
            while q.qsize() >= self._queue_size:
                try:
                    q.get_nowait()
                except queue.Empty:  # the main thread took it meanwhile
                    break
                self.dropped["queue_full"] += 1
            q.put_nowait(frame)

    def drop(self, reason: str, detail: str = "") -> None:
        """Count a frame dropped before it reached the queue (transport-level)."""
        with self._lock:
            self.counters["received"] += 1
            self.dropped[reason] += 1
        if detail:
            log.debug("dropped frame (%s): %s", reason, detail)

    def _dropped(self, reason: str) -> None:
        # transport threads update the same Counter (queue_full, bad_key, ...)
        with self._lock:
            self.dropped[reason] += 1

    # ----------------------------------------------------------- processing
    def vehicle(self, vehicle_id: str) -> VehiclePipeline | None:
        """The pipeline of a vehicle, created on its first frame (None over the limit)."""
        p = self.vehicles.get(vehicle_id)
        if p is not None:
            return p
        if len(self.vehicles) >= self.cfg.service.max_vehicles or (
                self.admit is not None and not self.admit(vehicle_id)):
            return None
        svc = self.cfg.service
        settings = VehicleSettings(
            vehicle=vehicle_id, state_dir=svc.state_dir or None,
            field_strength=svc.field_strength or None, units=svc.units,
            convention=svc.convention, estimator=self.cfg.estimator,
            gyro=self.cfg.gyro if svc.gyro_fusion else None,
            declination_deg=self.declination_deg, pair_max_gap_s=svc.pair_max_gap_s,
            checks=self.cfg.checks,
        )
        p = VehiclePipeline(settings)
        if self.estimator_thread is not None:
            p.estimator = self.estimator_thread.wrap(p.estimator)
        self.vehicles[vehicle_id] = p
        log.info("vehicle %s: pipeline created (%s)", vehicle_id,
                 "warm start" if p.estimator.calibration is not None else "cold start")
        self._announce(vehicle_id, p)
        return p

    def forget(self, vehicle_id: str) -> bool:
        """Stop serving a vehicle (processing thread only): its held raw samples are
        used, its calibration persisted, and its pipeline and stream state dropped; a
        later frame creates it anew (from the state folder). False if it had none."""
        held = self._held.get(vehicle_id)
        if held:
            self._release(vehicle_id, len(held), None)
        p = self.vehicles.pop(vehicle_id, None)
        for d in (self._held, self._accel_streams, self._first_mag):
            d.pop(vehicle_id, None)
        for kind in ("accel", "gyro"):
            self._ahead.pop((vehicle_id, kind), None)
        if p is None:
            return False
        p.persist_if_due()
        log.info("vehicle %s: pipeline dropped", vehicle_id)
        return True

    def _decode(self, f: Frame) -> Any:
        if isinstance(f.payload, (MagSample, AccelSample, GyroSample)):
            return f.payload
        return wire.decode_payload(f.kind, f.payload, f.encoding)

    def process(self, f: Frame) -> HeadingOutput | None:
        """Handle one frame; bad frames are counted and dropped, never raised.

        Returns the heading output of a raw sample used now; None for other frames
        and for a raw sample held for its accelerometer sample (its output goes to
        the sinks when it is used, see reorder_window_s).
        """
        try:
            sample = self._decode(f)
        except wire.WireError as exc:
            self._dropped(f"bad_{f.kind}_frame:{wire_reason(exc)}")
            log.debug("bad %s frame from %s: %s", f.kind, f.vehicle, exc)
            return None
        try:
            p = self.vehicle(f.vehicle)
            if p is None:
                self._dropped("vehicle_not_served" if self.admit is not None and not
                              self.admit(f.vehicle) else "too_many_vehicles")
                return None
            arrived = f.received_ns * 1e-9 if f.received_ns else time.monotonic()
            out = self._dispatch(p, f.vehicle, sample, arrived)
            if out is not None and f.received_ns:
                self._latency_ns[self._latency_n % LATENCY_WINDOW] = (
                    time.monotonic_ns() - f.received_ns)
                self._latency_n += 1
            return out
        except InvalidSample as exc:
            self._dropped(f"invalid_{f.kind}")
            log.debug("invalid %s sample: %s", f.kind, exc)
        except Exception:  # a bug must not stop a vehicle's service: count and go on
            self._dropped("internal_error")
            log.exception("internal error on a %s frame of %s", f.kind, f.vehicle)
        return None

    def _dispatch(self, p: VehiclePipeline, vehicle: str, s: Any,
                  arrived: float) -> HeadingOutput | None:
        if isinstance(s, MagSample):
            if not self._mount_identity:
                s = MagSample(s.t_s, s.seq, tuple(self._mount @ np.asarray(s.field)), s.sensor_id)
            if self._window > 0 and self._must_wait(vehicle, s, arrived):
                self._hold(vehicle, s)
                return None
            return self._use_mag(p, vehicle, s)
        if isinstance(s, AccelSample):
            if not self._imu_identity:
                s = AccelSample(s.t_s, s.seq, tuple(self._imu_mount @ np.asarray(s.accel)),
                                s.sensor_id)
            self._ahead_in(p, vehicle, "accel", s)
            self.counters["used"] += 1
            self._accel_arrived(vehicle, s, arrived)
            return None
        if isinstance(s, GyroSample):
            if not self._imu_identity:
                s = GyroSample(s.t_s, s.seq, tuple(self._imu_mount @ np.asarray(s.gyro)),
                               s.sensor_id)
            self._ahead_in(p, vehicle, "gyro", s)
        self.counters["used"] += 1
        return None

    def _use_mag(self, p: VehiclePipeline, vehicle: str, s: MagSample) -> HeadingOutput | None:
        self._catch_up(p, vehicle, s.t_s)
        out = p.on_mag(s)
        if out is None:  # refused by the vehicle's sample checks ([checks])
            self._dropped(p.last_fault or "mag_refused")
            return None
        self.counters["used"] += 1
        for sink in self.sinks:
            _safe(sink.heading, vehicle, out)
        cal = p.calibration_changed()
        if cal is not None:
            p.persist_if_due()
            for sink in self.sinks:
                _safe(sink.calibration, vehicle, cal)
        return out

    # --------------------------------------------------------- stream order
    # Zenoh delivers each subscription on its own thread, so a raw sample and the
    # accelerometer sample of the same instant (published just before it) reach the
    # queue in either order, and in a burst one stream can run many samples ahead.
    # A raw sample is therefore held (at most service.reorder_window_s) while the
    # accelerometer sample not newer than it is still expected: the accelerometer
    # stream is live and its next sample (last t + its period) would not be newer.
    # "Live" compares arrival times (Frame.received_ns, monotonic), which a stall of
    # this thread (a fit, a disk write) does not distort.
    # The other way round, an accelerometer (or gyro) stream running seconds of
    # sample time ahead would push the samples the raw ones need out of the
    # pipeline's history: they are kept here and handed over as the raw stream
    # reaches their time.
    def _ahead_in(self, p: VehiclePipeline, vehicle: str, kind: str, s: Any) -> None:
        buf = self._ahead.get((vehicle, kind))
        if buf is None:
            buf = self._ahead[(vehicle, kind)] = collections.deque()
        buf.append(s)
        if len(buf) > MAX_AHEAD:  # no raw stream to catch up with: bounded
            self._feed(p, kind, buf.popleft())

    def _catch_up(self, p: VehiclePipeline, vehicle: str, t_s: float) -> None:
        """Hand the accelerometer and gyro samples not newer than t_s to the pipeline."""
        for kind in ("accel", "gyro"):
            buf = self._ahead.get((vehicle, kind))
            while buf and buf[0].t_s <= t_s:
                self._feed(p, kind, buf.popleft())

    @staticmethod
    def _feed(p: VehiclePipeline, kind: str, s: Any) -> None:
        if kind == "accel":
            p.on_accel(s)
        else:
            p.on_gyro(s)

    def _must_wait(self, vehicle: str, s: MagSample, arrived: float) -> bool:
        if self._held.get(vehicle):
            return True  # keep the order behind samples already held
        a = self._accel_streams.get(vehicle)
        if a is None:
            # None yet: during the vehicle's first ACCEL_STREAM_TIMEOUT_S, one may come
            # (its first sample can be overtaken too); after that, there is none
            if not self._expect_accel:
                return False
            first = self._first_mag.setdefault(vehicle, arrived)
            return arrived - first <= ACCEL_STREAM_TIMEOUT_S
        wall, t_last, period = a
        if arrived - wall > ACCEL_STREAM_TIMEOUT_S:
            return False  # the stream stopped
        if period is None:  # one accelerometer sample so far
            return t_last < s.t_s
        return t_last + 0.9 * period <= s.t_s

    def _hold(self, vehicle: str, s: MagSample) -> None:
        held = self._held.setdefault(vehicle, collections.deque())
        wait = self._window if vehicle in self._accel_streams else min(
            self._window, FIRST_ACCEL_WAIT_S)  # a stream not seen yet: wait less
        deadline = time.monotonic() + wait
        held.append((deadline, s))
        self._release_at = min(self._release_at, deadline)
        self.counters["mag_held"] += 1
        if len(held) > MAX_HELD:
            self._release(vehicle, len(held) - MAX_HELD, "mag_hold_overflow")

    def _accel_arrived(self, vehicle: str, s: AccelSample, arrived: float) -> None:
        a = self._accel_streams.get(vehicle)
        if a is None:
            self._accel_streams[vehicle] = [arrived, s.t_s, None]
        else:
            dt = s.t_s - a[1]
            if dt > 0:  # (an older sample arriving late changes neither t nor period)
                a[2] = dt if a[2] is None else 0.9 * a[2] + 0.1 * dt
                a[1] = s.t_s
            a[0] = max(a[0], arrived)
        held = self._held.get(vehicle)
        if held:
            n = 0
            for _, m in held:
                if m.t_s > s.t_s:
                    break
                n += 1
            if n:
                self._release(vehicle, n, None)

    def _release(self, vehicle: str, n: int, counter: str | None) -> None:
        """Use the first n held raw samples of a vehicle, in order."""
        held = self._held[vehicle]
        p = self.vehicles.get(vehicle)
        for _ in range(min(n, len(held))):
            _, m = held.popleft()
            if counter is not None:
                self.counters[counter] += 1
            if p is None:
                continue
            try:
                self._use_mag(p, vehicle, m)
            except InvalidSample as exc:
                self._dropped("invalid_mag")
                log.debug("invalid mag sample: %s", exc)
            except Exception:  # as in process(): count and go on
                self._dropped("internal_error")
                log.exception("internal error on a held mag sample of %s", vehicle)

    def release_due(self, now: float | None = None) -> None:
        """Use the held raw samples whose wait is over (all of them with now=inf)."""
        now = time.monotonic() if now is None else now
        if now < self._release_at:
            return
        nxt = math.inf
        for vehicle, held in self._held.items():
            n = 0
            for deadline, _ in held:
                if deadline > now:
                    nxt = min(nxt, deadline)
                    break
                n += 1
            if n:
                self._release(vehicle, n, "mag_hold_timeouts")
        self._release_at = nxt

    def _announce(self, vehicle: str, p: VehiclePipeline) -> None:
        cal = p.calibration_changed()
        if cal is not None:
            for sink in self.sinks:
                _safe(sink.calibration, vehicle, cal)

    # -------------------------------------------------------------- status
    def status(self, vehicle: str | None = None,
               latency: dict[str, Any] | None = None) -> dict:
        """Process-level counters, plus the vehicle's when given.

        ``latency``: the ``latency_ms()`` figures to report, when the caller has them
        already (a status round reports the same ones for every vehicle; each
        computation is a percentile over LATENCY_WINDOW values, 0.2 ms).
        """
        up = time.monotonic() - self._t_start
        with self._lock:
            received = self.counters["received"]
            dropped = dict(self.dropped)
        d: dict[str, Any] = {
            "uptime_s": up,
            "vehicles": len(self.vehicles),
            "received": received,
            "used": self.counters["used"],
            "dropped": dropped,
            "dropped_total": sum(dropped.values()),
            "queue_depth": self.queue.qsize(),
            # raw samples that waited for their accelerometer sample (reorder_window_s),
            # those whose wait ran out, and those waiting now
            "mag_held": self.counters["mag_held"],
            "mag_hold_timeouts": self.counters["mag_hold_timeouts"],
            "mag_waiting": sum(len(h) for h in list(self._held.values())),
            "rate_hz": received / up if up > 0 else 0.0,
            "true_heading_reason": self.true_heading_reason,
            # raw samples answered but not used for estimation (the estimator thread's
            # backlog was full), and those waiting for it now
            "estimator_behind": self.estimator_thread.behind if self.estimator_thread else 0,
            "estimator_pending": self.estimator_thread.pending if self.estimator_thread else 0,
            **(self.latency_ms() if latency is None else latency),
        }
        if vehicle is not None and vehicle in self.vehicles:
            d["vehicle"] = self.vehicles[vehicle].status()
        return d

    def latency_ms(self) -> dict[str, float | None]:
        """p50/p99/max (ms) of the in-service latency of the last LATENCY_WINDOW raw
        frames answered at once (transport callback to the heading handed to the sinks;
        frames held for their accelerometer sample are not counted), and how many."""
        n = min(self._latency_n, LATENCY_WINDOW)
        if n == 0:
            return dict(zip(_LATENCY_KEYS, (0, None, None, None), strict=True))
        lat = self._latency_ns[:n] / 1e6
        p50, p99 = np.percentile(lat, [50, 99])
        return dict(zip(_LATENCY_KEYS, (n, float(p50), float(p99), float(lat.max())),
                        strict=True))

    def periodic(self) -> None:
        """Status messages and deferred persistence, once per vehicle every status_period_s.

        A round starts every status_period_s (and logs a summary); its vehicles are
        then served a few at a time, within about PERIODIC_BUDGET_S per call, so a
        fleet's status messages and calibration writes do not stall the frames
        queued behind them (300 vehicles take tens of ms in one go).
        """
        if self.heartbeat is not None:
            self.heartbeat()
        for fn in self.housekeeping:
            _safe(fn)
        now = time.monotonic()
        if now - self._last_status >= self.cfg.service.status_period_s:
            self._last_status = now
            pending = set(self._status_round)  # left over from the last round (rare)
            self._status_round.extend(v for v in self.vehicles if v not in pending)
            total = self.status()
            self._round_latency = {k: total[k] for k in _LATENCY_KEYS}
            log.info("status: %d vehicles, received %d, used %d, dropped %d %s, %.0f frames/s",
                     total["vehicles"], total["received"], total["used"],
                     total["dropped_total"], total["dropped"] or "", total["rate_hz"])
        if not self._status_round:
            return
        deadline = time.perf_counter() + PERIODIC_BUDGET_S
        while self._status_round:
            vid = self._status_round.popleft()
            p = self.vehicles.get(vid)
            if p is not None:
                p.persist_if_due()
                st = self.status(vid, self._round_latency)
                for sink in self.sinks:
                    _safe(sink.status, vid, st)
            if time.perf_counter() >= deadline:
                break

    def start_estimator_thread(self) -> EstimatorThread:
        """Run the estimators' updates on their own thread from now on (see
        magsphere/estimator_thread.py); the headings no longer wait for a fit."""
        if self.estimator_thread is None:
            t = EstimatorThread(self.cfg.service.estimator_backlog)
            t.start()
            for p in self.vehicles.values():
                p.estimator = t.wrap(p.estimator)
            self.estimator_thread = t
        return self.estimator_thread

    def run(self, duration_s: float | None = None) -> None:
        """Process frames until stop_event is set (or duration_s passed).

        Starts the estimator thread when ``service.estimator_thread`` is on and no
        Rerun view reads the estimators (``[viz]``: they then run inline).
        """
        if self.cfg.service.estimator_thread and not self.cfg.viz.enabled:
            self.start_estimator_thread()
        deadline = None if duration_s is None else time.monotonic() + duration_s
        while not self.stop_event.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            timeout = 0.002 if self._status_round else 0.05
            if self._release_at < math.inf:
                timeout = min(timeout, max(0.0, self._release_at - time.monotonic()))
            if self.estimator_thread is not None and self.queue.empty():
                self.estimator_thread.flush()  # out of frames: the estimators catch up
            try:
                f = self.queue.get(timeout=timeout)
            except queue.Empty:
                self.release_due()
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
            self.release_due()
            self.periodic()
        self.shutdown()

    def shutdown(self) -> None:
        """Use the raw samples still held, then persist every vehicle's calibration."""
        self.release_due(math.inf)
        if self.estimator_thread is not None:
            self.estimator_thread.stop()  # the samples it still holds are estimated first
        for (vehicle, kind), buf in self._ahead.items():
            p = self.vehicles.get(vehicle)
            while buf and p is not None:
                self._feed(p, kind, buf.popleft())
        for p in self.vehicles.values():
            p.persist_if_due()


def _safe(fn, *args) -> None:
    try:
        fn(*args)
    except Exception:  # a sink failure is logged; the service goes on
        log.exception("sink %s failed", getattr(fn, "__qualname__", fn))


def declination_for(cfg: ServiceConfig) -> float | None:
    """Declination (deg, east positive) from the World Magnetic Model, or None."""
    return declination_and_reason(cfg)[0]


def declination_and_reason(cfg: ServiceConfig) -> tuple[float | None, str | None]:
    """(declination deg east positive, None), or (None, why there is no true heading).

    The model's end of life never stops the service: the magnetic heading goes on,
    ``true_heading_deg`` is null and the status says ``outside_life_span``. Bad
    coordinates are refused by the config before this is called.
    """
    loc = cfg.location
    if not loc.configured:
        return None, "no_location"
    from magsphere.geomag import GeomagError, GeomagReason, field_at

    try:
        g = field_at(loc.latitude_deg, loc.longitude_deg, loc.altitude_m, loc.when())
    except GeomagError as exc:
        if exc.reason is not GeomagReason.OUTSIDE_LIFE_SPAN:
            raise
        log.warning("no true heading: %s (the magnetic heading goes on)", exc)
        return None, exc.reason.value
    if not math.isfinite(g.declination_deg):
        return None, "no_declination"
    log.info("declination %.2f deg at %.4f, %.4f (%s)", g.declination_deg, loc.latitude_deg,
             loc.longitude_deg, g.model)
    return g.declination_deg, None
