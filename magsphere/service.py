"""``magsphere run``: one process wiring a source, the estimators and the sinks.

Transport threads (Zenoh callbacks, the CAN receive thread) only put frames on a
bounded queue; the main thread takes them in order, decodes them, routes each to
its vehicle's pipeline and hands what the pipeline answers to the sinks. When the
queue is full the oldest frame is dropped and counted (newest kept). A bad frame
is counted by the reason code of its decoding error (``bad_mag_frame:wrong_size``,
``bad_accel_frame:missing_key``, ...) and dropped; nothing a frame contains can stop
the service. Streams may reach the queue out of order (Zenoh runs each subscription
on its own thread); each vehicle's pipeline aligns them (magsphere/pairing.py,
``StreamAligner``): a raw sample waits, at most ``service.reorder_window_s``, for
the accelerometer sample of its time. The service only tells the pipelines the
time (``release_due``). SIGTERM/SIGINT stop it cleanly: the last calibration is
persisted and the sessions are closed.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import logging
import math
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from typing import Any, NamedTuple, Protocol

import numpy as np

from magsphere.confirmation import ConfirmOutcome
from magsphere.estimator_thread import EstimatorThread
from magsphere.frame_queue import FrameQueue, payload_bytes
from magsphere.online.types import (
    AccelSample,
    Calibration,
    GyroSample,
    HeadingOutput,
    InvalidSample,
    MagSample,
)
from magsphere.pairing import AlignmentConfig
from magsphere.service_config import ServiceConfig
from magsphere.transport import wire
from magsphere.vehicle import MagAnswer, VehiclePipeline, VehicleSettings

log = logging.getLogger(__name__)

KINDS = ("mag", "accel", "gyro")

#: Raw frames whose in-service latency (arrival at the transport callback to the
#: heading handed to the sinks) the status keeps for its p50/p99 (the most recent).
LATENCY_WINDOW = 8192

#: Status keys of Service.latency_ms.
_LATENCY_KEYS = ("latency_samples", "latency_p50_ms", "latency_p99_ms", "latency_max_ms")
#: Status keys of Service.alignment (sums over the vehicles).
_ALIGNMENT_KEYS = ("mag_held", "mag_hold_timeouts", "mag_hold_overflow", "mag_waiting")

#: Frame payloads that are samples already (decoded by the CAN codec).
_SAMPLE_TYPES = (MagSample, AccelSample, GyroSample)

#: Time (s) one call of Service.periodic may spend on status messages and writes
#: before it lets the queued frames through (at least one vehicle per call).
PERIODIC_BUDGET_S = 0.001

#: Longest wait (s) of a confirm query (a transport thread) for the processing
#: thread to apply it; the loop takes requests at least every 50 ms.
CONFIRM_WAIT_S = 5.0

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
    """Vehicles, the frame queue and the processing loop (transport-neutral).

    ``clock``: the monotonic clock (s) of every time the service and its pipelines
    use (waits, status periods, persistence retries, latency); the transports
    stamp frames with :attr:`clock_ns`, the same clock in ns.
    """

    def __init__(self, cfg: ServiceConfig, sinks: list[Sink] | None = None,
                 declination_deg: float | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 inclination_deg: float | None = None) -> None:
        self.cfg = cfg
        self.sinks: list[Sink] = list(sinks or [])
        self.declination_deg = declination_deg
        #: The field's inclination (deg) at the configured location (World Magnetic
        #: Model, see inclination_for): every estimator's dip prior; None without one.
        self.inclination_deg = inclination_deg
        self.clock = clock
        #: The same clock in integer ns (Frame.received_ns).
        self.clock_ns: Callable[[], int] = (
            time.monotonic_ns if clock is time.monotonic else lambda: int(clock() * 1e9))
        #: Why no true heading is published (None when one is): see declination_and_reason.
        self.true_heading_reason: str | None = None
        self.vehicles: dict[str, VehiclePipeline] = {}
        # bounded in frames and in payload bytes (magsphere/frame_queue.py)
        self.queue: FrameQueue[Frame] = FrameQueue(cfg.service.queue_size,
                                                   cfg.service.queue_max_bytes)
        #: Largest payload (bytes) queued; a larger one is dropped in submit, on the
        #: transport thread, as bad_KIND_frame:too_large (the decoders' own limit).
        self.max_frame_bytes = min(wire.MAX_PAYLOAD, cfg.service.queue_max_bytes)
        self.counters: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()
        self._lock = threading.Lock()
        svc = cfg.service
        self._alignment = AlignmentConfig(
            reorder_window_s=svc.reorder_window_s,
            # CAN always carries the accelerometer frames; Zenoh when subscribed
            expect_accel=cfg.zenoh.accel if svc.transport == "zenoh" else True)
        self._last_status = clock()
        self._persistence = cfg.persistence
        if svc.transport == "can" and not cfg.ros2.enabled and (
                cfg.persistence.confirm_move_above_deg > 0):
            # CAN has no query an operator could confirm a held move with (and no
            # unauthenticated peer: a node on the bus is wired in): moves are persisted
            log.info("CAN transport: calibration moves are persisted without an operator's "
                     "confirmation (persistence.confirm_move_above_deg needs Zenoh)")
            self._persistence = dataclasses.replace(cfg.persistence, confirm_move_above_deg=0.0)
        self._status_round: collections.deque[str] = collections.deque()
        # vehicles that held raw samples (release_due asks them), and the earliest
        # time (monotonic s) one of their waits runs out: never later than that
        self._holding: dict[str, VehiclePipeline] = {}
        self._release_at = math.inf
        self._t_start = clock()
        # rate_hz: frames received over the last status interval (periodic() marks
        # the start of each: monotonic s, received then); None before the first ends
        self._rate_mark = (self._t_start, 0)
        self._rate_hz: float | None = None
        self.stop_event = threading.Event()
        #: Called from the processing loop at least every 50 ms (run.py: the systemd
        #: watchdog, magsphere.sdnotify): a stuck loop stops calling it.
        self.heartbeat: Callable[[], None] | None = None
        self.estimator_thread: EstimatorThread | None = None  # see start_estimator_thread
        # in-service latency (ns) of the last LATENCY_WINDOW headings, a ring
        self._latency_ns = np.zeros(LATENCY_WINDOW, dtype=np.int64)
        self._latency_n = 0
        self._round_totals: dict[str, Any] | None = None  # of the current status round
        #: Called on the processing thread at every periodic() (a sharded fleet's
        #: handovers, magsphere/shard.py); exceptions are logged, never raised.
        self.housekeeping: list[Callable[[], None]] = []
        #: When set, a pipeline is created only for the vehicles it admits (a sharded
        #: fleet: not for a vehicle just handed over whose frames were still queued).
        self.admit: Callable[[str], bool] | None = None
        # fleet slots: the arrival (monotonic s) of each served vehicle's last frame
        # (vehicle_idle_s, vehicle_evict_idle_s), and the new-vehicle token bucket of
        # submit (new_vehicles_per_s): tokens, last refill, ids admitted not yet created
        self._fleet = svc.vehicle == "*"
        self._last_frame: dict[str, float] = {}
        self._new_rate = svc.new_vehicles_per_s
        self._new_tokens = svc.new_vehicles_per_s
        self._new_t = clock()
        self._admitted: set[str] = set()
        #: Called with a vehicle's id when its slot expired or was evicted (its
        #: pipeline is gone): the frontends drop its publishers and answers.
        self.vehicle_dropped: list[Callable[[str], None]] = []
        # operators' answers to held calibration moves, applied by the processing
        # thread (it owns the pipelines): (vehicle, action, id, future of the reply)
        self._confirms: queue.SimpleQueue[tuple[str, str, int | None,
                                                concurrent.futures.Future]] = queue.SimpleQueue()

    # -------------------------------------------------------------- intake
    def submit(self, frame: Frame) -> None:
        """Thread-safe: queue a frame; when full (in frames or bytes), drop the
        oldest (counted as queue_full). A payload over max_frame_bytes is counted
        (bad_KIND_frame:too_large) and dropped here: it never takes queue memory."""
        payload = frame.payload
        size = len(payload) if type(payload) is bytes else payload_bytes(payload)
        if size > self.max_frame_bytes:
            self.drop(f"bad_{frame.kind}_frame:{wire.WireReason.TOO_LARGE.value}")
            return
        vid = frame.vehicle
        if self._fleet and vid not in self.vehicles and vid not in self._admitted and (
                not self._admit_new(vid)):
            self.drop("new_vehicle_rate")
            return
        with self._lock:  # also serialises the queue's producers
            self.counters["received"] += 1
            n = self.queue.put(frame, size)
            if n:
                self.dropped["queue_full"] += n

    def _admit_new(self, vid: str) -> bool:
        """The new-vehicle token bucket (new_vehicles_per_s, one second's worth)."""
        with self._lock:
            now = self.clock()
            rate = self._new_rate
            self._new_tokens = min(rate, self._new_tokens + (now - self._new_t) * rate)
            self._new_t = now
            if self._new_tokens < 1.0:
                return False
            self._new_tokens -= 1.0
            self._admitted.add(vid)
            return True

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
        if self.admit is not None and not self.admit(vehicle_id):
            return None
        if len(self.vehicles) >= self.cfg.service.max_vehicles and not self._evict_idlest():
            return None
        self._admitted.discard(vehicle_id)
        svc = self.cfg.service
        settings = VehicleSettings(
            vehicle=vehicle_id, state_dir=svc.state_dir or None,
            field_strength=svc.field_strength or None, units=svc.units,
            convention=svc.convention, estimator=self.cfg.estimator,
            use_gyro=svc.gyro_fusion,
            declination_deg=self.declination_deg, pair_max_gap_s=svc.pair_max_gap_s,
            inclination_deg=self.inclination_deg,
            checks=self.cfg.checks, alignment=self._alignment, mount=svc.mount,
            imu_mount=svc.imu_mount, persistence=self._persistence,
            output=self.cfg.output.stage, per_sample=self.cfg.output.per_sample,
            fallback_calibration_sigma_deg=self.cfg.output.fallback_calibration_sigma_deg,
        )
        p = VehiclePipeline(settings, now=self.clock)
        if self.estimator_thread is not None:
            p.estimator = self.estimator_thread.wrap(p.estimator)
        self.vehicles[vehicle_id] = p
        log.info("vehicle %s: pipeline created (%s)", vehicle_id,
                 "warm start" if p.estimator.calibration is not None else "cold start")
        self._announce(vehicle_id, p)
        return p

    def forget(self, vehicle_id: str) -> bool:
        """Stop serving a vehicle (processing thread only): the raw samples it holds
        are answered, its calibration persisted and its pipeline dropped; a later
        frame creates it anew, from the state folder. False if it had none."""
        p = self.vehicles.pop(vehicle_id, None)
        self._last_frame.pop(vehicle_id, None)
        if self._holding.pop(vehicle_id, None) is not None and p is not None:
            self._answer_all(vehicle_id, p, p.release_due(math.inf))
        if p is None:
            return False
        if not p.persist_final():
            self.counters["calibrations_lost"] += 1
        log.info("vehicle %s: pipeline dropped", vehicle_id)
        return True

    def _drop_slot(self, vehicle_id: str, counter: str) -> None:
        """Free an idle vehicle's slot (expired or evicted): forget it, tell the frontends."""
        self.forget(vehicle_id)
        self.counters[counter] += 1
        for fn in self.vehicle_dropped:
            _safe(fn, vehicle_id)

    def _evict_idlest(self) -> bool:
        """max_vehicles are served: free the slot of the vehicle idle longest if it has
        had no frame for vehicle_evict_idle_s; True when a slot was freed."""
        if not self._last_frame:
            return False
        vid, t = min(self._last_frame.items(), key=lambda kv: kv[1])
        if self.clock() - t < self.cfg.service.vehicle_evict_idle_s:
            return False
        self._drop_slot(vid, "vehicles_evicted")
        return True

    def expire_idle(self, now: float) -> int:
        """Drop the vehicles with no frame for vehicle_idle_s (0: never); how many."""
        idle_s = self.cfg.service.vehicle_idle_s
        if not idle_s or not self._fleet:
            return 0
        gone = [v for v, t in self._last_frame.items() if now - t >= idle_s]
        for vid in gone:
            self._drop_slot(vid, "vehicles_expired")
        if gone:
            log.info("%d idle vehicle(s) dropped (no frame for %.0f s)", len(gone), idle_s)
        return len(gone)

    def process(self, f: Frame) -> HeadingOutput | None:
        """Handle one frame; bad frames are counted and dropped, never raised.

        Returns the heading output of a raw sample used now; None for other frames
        and for a raw sample held for its accelerometer sample (its output goes to
        the sinks when it is used, see reorder_window_s).
        """
        payload = f.payload
        try:  # CAN frames come decoded already
            sample = payload if isinstance(payload, _SAMPLE_TYPES) else wire.decode_payload(
                f.kind, payload, f.encoding)
        except wire.WireError as exc:
            self._dropped(f"bad_{f.kind}_frame:{exc.reason.value}")
            log.debug("bad %s frame from %s: %s", f.kind, f.vehicle, exc)
            return None
        try:
            p = self.vehicles.get(f.vehicle) or self.vehicle(f.vehicle)
            if p is None:
                self._dropped("vehicle_not_served" if self.admit is not None and not
                              self.admit(f.vehicle) else "too_many_vehicles")
                return None
            arrived = f.received_ns * 1e-9 if f.received_ns else self.clock()
            self._last_frame[f.vehicle] = arrived
            out = self._route(p, f.vehicle, sample, arrived)
            if out is not None and f.received_ns:
                self._latency_ns[self._latency_n % LATENCY_WINDOW] = (
                    self.clock_ns() - f.received_ns)
                self._latency_n += 1
            return out
        except InvalidSample as exc:
            self._dropped(f"invalid_{f.kind}")
            log.debug("invalid %s sample: %s", f.kind, exc)
        except Exception:  # a bug must not stop a vehicle's service: count and go on
            self._dropped("internal_error")
            log.exception("internal error on a %s frame of %s", f.kind, f.vehicle)
        return None

    def _route(self, p: VehiclePipeline, vehicle: str, s: Any,
               arrived: float) -> HeadingOutput | None:
        """One decoded sample to its vehicle's pipeline; what it answers to the sinks."""
        if isinstance(s, MagSample):
            got = p.take_mag(s, arrived)
            if type(got) is HeadingOutput:  # answered as it arrived (the common case)
                self._publish(vehicle, p, got)
                return got
            if type(got) is list:  # its ahead guard decided (magsphere/ahead_guard.py)
                self._hold_for(vehicle, p)
                self._answer_all(vehicle, p, got)
                return None
            if got is None or got.waited:  # it was held: release_due asks it from now on
                self._hold_for(vehicle, p)
            if got is not None:  # refused now, or the oldest held one (too many wait)
                self._answer_all(vehicle, p, (got,))
            return None
        if isinstance(s, AccelSample):
            answers = p.take_accel(s, arrived)
            if answers:  # held raw samples it let through
                self._answer_all(vehicle, p, answers)
        elif isinstance(s, GyroSample):
            p.take_gyro(s)
        if p.ahead_deadline < self._release_at:  # its ahead guard holds it
            self._hold_for(vehicle, p)
        self.counters["used"] += 1
        return None

    def _hold_for(self, vehicle: str, p: VehiclePipeline) -> None:
        """The vehicle holds samples: release_due asks it from now on."""
        self._holding.setdefault(vehicle, p)
        self._release_at = min(self._release_at, p.next_deadline)

    def _answer_all(self, vehicle: str, p: VehiclePipeline,
                    answers: Iterable[MagAnswer]) -> None:
        """Hand each raw sample's output to the sinks, or count why it has none."""
        for ans in answers:
            try:
                if ans.output is None:
                    self._dropped(ans.dropped or "mag_refused")
                else:
                    self._publish(vehicle, p, ans.output)
            except Exception:  # as in process(): count and go on
                self._dropped("internal_error")
                log.exception("internal error on a held mag sample of %s", vehicle)

    def _publish(self, vehicle: str, p: VehiclePipeline, out: HeadingOutput) -> None:
        """A raw sample's output to the sinks (and the calibration, when it changed)."""
        self.counters["used"] += 1
        for sink in self.sinks:
            _safe(sink.heading, vehicle, out)
        cal = p.calibration_changed()
        if cal is not None:
            p.persist_if_due()
            for sink in self.sinks:
                _safe(sink.calibration, vehicle, cal)

    def release_due(self, now: float | None = None) -> None:
        """Use the held raw samples whose wait is over (all of them with now=inf)."""
        now = self.clock() if now is None else now
        if now < self._release_at:
            return
        nxt = math.inf
        for vehicle, p in self._holding.items():
            self._answer_all(vehicle, p, p.release_due(now))
            nxt = min(nxt, p.next_deadline)
        self._release_at = nxt

    def _announce(self, vehicle: str, p: VehiclePipeline) -> None:
        cal = p.calibration_changed()
        if cal is not None:
            for sink in self.sinks:
                _safe(sink.calibration, vehicle, cal)

    # -------------------------------------------------------------- status
    def status(self, vehicle: str | None = None,
               totals: dict[str, Any] | None = None) -> dict:
        """Process-level counters, plus the vehicle's when given.

        ``totals``: the ``latency_ms()`` and ``alignment()`` figures to report, when
        the caller has them already (a status round reports the same ones for every
        vehicle; the latency is a percentile over LATENCY_WINDOW values, 0.2 ms, the
        alignment a sum over the vehicles).
        """
        up = self.clock() - self._t_start
        with self._lock:
            received = self.counters["received"]
            dropped = dict(self.dropped)
        if totals is None:
            totals = {**self.latency_ms(), **self.alignment()}
        d: dict[str, Any] = {
            "uptime_s": up,
            "vehicles": len(self.vehicles),
            "received": received,
            "used": self.counters["used"],
            # vehicles whose calibration could not be persisted when they were dropped
            # (vehicle_idle_s) or at shutdown: each one logged as lost
            "calibrations_lost": self.counters["calibrations_lost"],
            # fleet slots freed: no frame for vehicle_idle_s, or taken by a new vehicle
            # when max_vehicles were served (vehicle_evict_idle_s)
            "vehicles_expired": self.counters["vehicles_expired"],
            "vehicles_evicted": self.counters["vehicles_evicted"],
            "dropped": dropped,
            "dropped_total": sum(dropped.values()),
            "queue_depth": self.queue.qsize(),
            "queue_bytes": self.queue.nbytes,
            # raw samples that waited for their accelerometer sample (reorder_window_s),
            # those whose wait ran out, those used early (too many held), and those
            # waiting now
            **{k: totals[k] for k in _ALIGNMENT_KEYS},
            # frames/s received over the last status interval (a current rate: 0 one
            # interval after the streams stop), since start before the first ends
            "rate_hz": self._rate_hz if self._rate_hz is not None else (
                received / up if up > 0 else 0.0),
            "true_heading_reason": self.true_heading_reason,
            # raw samples answered but not used for estimation (the estimator thread's
            # backlog was full), and those waiting for it now
            "estimator_behind": self.estimator_thread.behind if self.estimator_thread else 0,
            "estimator_pending": self.estimator_thread.pending if self.estimator_thread else 0,
            **{k: totals[k] for k in _LATENCY_KEYS},
        }
        if vehicle is not None and vehicle in self.vehicles:
            d["vehicle"] = self.vehicles[vehicle].status()
        return d

    def alignment(self) -> dict[str, int]:
        """The alignment counters summed over the vehicles (status keys
        mag_held, mag_hold_timeouts, mag_hold_overflow, mag_waiting)."""
        held = timeouts = overflow = waiting = 0
        for p in list(self._holding.values()):  # only these ever held a sample
            c = p.aligner.counters
            held += c.mag_held
            timeouts += c.mag_hold_timeouts
            overflow += c.mag_hold_overflow
            waiting += p.aligner.waiting
        return dict(zip(_ALIGNMENT_KEYS, (held, timeouts, overflow, waiting), strict=True))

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
        self._apply_confirms()
        for fn in self.housekeeping:
            _safe(fn)
        now = self.clock()
        if now - self._last_status >= self.cfg.service.status_period_s:
            self._last_status = now
            self._mark_rate(now)
            self.expire_idle(now)
            self._admitted.clear()  # ids admitted whose frames never made a pipeline
            pending = set(self._status_round)  # left over from the last round (rare)
            self._status_round.extend(v for v in self.vehicles if v not in pending)
            total = self.status()
            self._round_totals = {k: total[k] for k in _LATENCY_KEYS + _ALIGNMENT_KEYS}
            log.info("status: %d vehicles, received %d, used %d, dropped %d %s, %.0f frames/s",
                     total["vehicles"], total["received"], total["used"],
                     total["dropped_total"], total["dropped"] or "", total["rate_hz"])
        if not self._status_round:
            return
        deadline = self.clock() + PERIODIC_BUDGET_S
        while self._status_round:
            vid = self._status_round.popleft()
            p = self.vehicles.get(vid)
            if p is not None:
                p.persist_if_due()
                st = self.status(vid, self._round_totals)
                for sink in self.sinks:
                    _safe(sink.status, vid, st)
            if self.clock() >= deadline:
                break

    def _mark_rate(self, now: float) -> None:
        """End a status interval: rate_hz becomes the frames received per second in it."""
        with self._lock:
            received = self.counters["received"]
        t0, n0 = self._rate_mark
        if now > t0:
            self._rate_hz = (received - n0) / (now - t0)
        self._rate_mark = (now, received)
    # ------------------------------------------------- operator confirmation
    def confirm(self, vehicle: str, action: str, want_id: int | None = None,
                timeout_s: float = CONFIRM_WAIT_S) -> dict:
        """Thread-safe: an operator's answer to the vehicle's held calibration move
        ("accept" or "reject"; ``want_id``: the ``pending_id`` it answers). Applied
        by the processing thread; returns its reply (``result``: a ConfirmOutcome)."""
        fut: concurrent.futures.Future = concurrent.futures.Future()
        self._confirms.put((vehicle, action, want_id, fut))
        try:
            return fut.result(timeout_s)
        except concurrent.futures.TimeoutError:
            fut.cancel()
            return {"vehicle": vehicle, "result": ConfirmOutcome.BUSY.value}

    def _apply_confirms(self) -> None:
        while True:
            try:
                vehicle, action, want_id, fut = self._confirms.get_nowait()
            except queue.Empty:
                return
            if not fut.set_running_or_notify_cancel():
                continue  # the asker gave up waiting
            try:
                p = self.vehicles.get(vehicle)
                if p is None:
                    reply = {"result": ConfirmOutcome.NOT_SERVED.value}
                else:
                    reply = p.confirm(action, want_id)
                    self._announce(vehicle, p)  # the calibration in force, if it changed
                fut.set_result({"vehicle": vehicle, **reply})
            except Exception as exc:  # as in process(): a bug is logged, the loop goes on
                log.exception("internal error on a confirmation for %s", vehicle)
                fut.set_exception(exc)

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
        clock = self.clock
        deadline = None if duration_s is None else clock() + duration_s
        while not self.stop_event.is_set():
            if deadline is not None and clock() >= deadline:
                break
            timeout = 0.002 if self._status_round else 0.05
            if self._release_at < math.inf:
                timeout = min(timeout, max(0.0, self._release_at - clock()))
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
        for p in self.vehicles.values():
            p.hand_over_imu()
        for p in self.vehicles.values():  # a calibration waiting for a retry: tried now
            if not p.persist_final():
                self.counters["calibrations_lost"] += 1


def _safe(fn, *args) -> None:
    try:
        fn(*args)
    except Exception:  # a sink failure is logged; the service goes on
        log.exception("sink %s failed", getattr(fn, "__qualname__", fn))


def declination_for(cfg: ServiceConfig) -> float | None:
    """Declination (deg, east positive) from the World Magnetic Model, or None."""
    return declination_and_reason(cfg)[0]


def inclination_for(cfg: ServiceConfig) -> float | None:
    """Inclination (deg, positive down) from the World Magnetic Model at the configured
    location, or None (no location, or the date outside the model's life span).

    It is the estimators' dip prior: a vehicle that only drives level gets an
    observable vertical offset from it (online.observability).
    """
    loc = cfg.location
    if not loc.configured:
        return None
    from magsphere.geomag import GeomagError, GeomagReason, field_at

    try:
        g = field_at(loc.latitude_deg, loc.longitude_deg, loc.altitude_m, loc.when())
    except GeomagError as exc:
        if exc.reason is not GeomagReason.OUTSIDE_LIFE_SPAN:
            raise
        return None
    if not math.isfinite(g.inclination_deg) or not -90.0 < g.inclination_deg < 90.0:
        return None
    log.info("inclination %.2f deg at %.4f, %.4f (%s): the dip prior of the estimators",
             g.inclination_deg, loc.latitude_deg, loc.longitude_deg, g.model)
    return g.inclination_deg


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
