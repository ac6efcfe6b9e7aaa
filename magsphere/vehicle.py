"""One vehicle's pipeline: samples in, estimator, heading out, calibration persisted.

Transport-independent: it takes the typed samples of :mod:`online.types` and
returns :class:`online.types.HeadingOutput`. The service owns one per vehicle
(fleet mode: created on the first frame) and routes each decoded frame to it.

Two ways in. ``take_mag`` / ``take_accel`` / ``take_gyro`` take samples as they
arrived (in the sensor's frame, with their arrival time): the pipeline maps them
into the body frame FRD (``mount``, ``imu_mount``) and aligns the streams
(:class:`magsphere.pairing.StreamAligner`: a raw sample waits for the
accelerometer sample of its time), then answers each raw sample with a
:class:`MagAnswer`. ``on_mag`` / ``on_accel`` / ``on_gyro`` take body-frame
samples already in time order and use them at once (replays, tests, soak).

Sample checks (``[checks]`` of the service config, docs/reliability.md): a raw
sample from another sensor, stepping back in time, duplicated, all zero,
saturated, stuck or of implausible magnitude is counted by reason in ``faults``
and skipped: it is not folded into the estimator and no heading answers it
(``on_mag`` returns None, ``last_fault`` names the reason). Gaps, sensor clock
resets and changes of the sample rate are counted, and the samples are used.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from magsphere import vehicle_id
from magsphere.ahead_guard import AheadGuard
from magsphere.confirmation import ConfirmOutcome, MoveGuard
from magsphere.estimator_thread import DeferredEstimator
from magsphere.online.config import EstimatorConfig
from magsphere.online.estimator import OnlineCalibrator
from magsphere.online.heading import magnetic_heading_deg_scalar, true_heading_deg_scalar
from magsphere.online.output_stage import (
    DisturbanceReason,
    HeadingOutputStage,
    OutputStageConfig,
)
from magsphere.online.spread_record import spread_for
from magsphere.online.types import (
    AccelSample,
    Calibration,
    CalibrationError,
    GyroSample,
    HeadingOutput,
    InvalidSample,
    MagSample,
)
from magsphere.pairing import AlignmentConfig, History, StreamAligner
from magsphere.persistence import PersistError, load_calibration, save_calibration
from magsphere.service_config import ChecksSection, PersistenceSection
from magsphere.sources import SourceWatch

log = logging.getLogger(__name__)

#: Seconds between two attempts to persist after a failure (disk full, read-only).
PERSIST_RETRY_S = 10.0

#: Raw samples whose |field| gives the first reference of the magnitude check (their
#: median), and the weight of each later plausible sample in the running reference.
NORM_SEED_SAMPLES = 25
NORM_REF_WEIGHT = 0.01
#: Implausible samples in a row after which the magnitude reference is learned
#: anew (the field really changed, e.g. a new magnetised part near the sensor).
NORM_RESEED_AFTER = 250
#: Raw samples per block of the sample-rate watch; a rate change is counted when
#: two blocks in a row agree on a mean interval more than RATE_CHANGE_FACTOR away
#: from the settled one.
RATE_BLOCK = 50
RATE_CHANGE_FACTOR = 1.5
#: Two blocks agree on a new rate when their mean intervals are within this factor.
RATE_AGREE_FACTOR = 1.2

#: Every reason a sample can be refused or flagged (keys of ``faults``).
FAULTS = ("mag_wrong_sensor", "mag_duplicate", "mag_time_backwards", "mag_zero",
          "mag_saturated", "mag_stuck", "mag_implausible", "mag_clock_resets", "mag_gaps",
          "mag_rate_changes", "mag_norm_reference_resets", "accel_wrong_sensor",
          "accel_zero", "accel_clock_resets", "gyro_wrong_sensor", "gyro_clock_resets",
          "heading_withheld_field", "mag_time_future", "accel_time_future",
          "gyro_time_future", "mag_two_sources")

#: Oldest gyro sample (s before a raw sample) the output stage's attitude filter takes.
GYRO_MAX_GAP_S = 1.0

_IDENTITY = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


@dataclass(frozen=True)
class VehicleCounters:
    """Every counter of one vehicle (a snapshot; ``VehiclePipeline.snapshot``).

    The status message carries them all: the fields named in :data:`FAULTS` under
    ``faults``, the others under ``counters``.
    """

    # streams
    mag_in: int = 0           # raw samples that reached the sample checks
    accel_in: int = 0         # accelerometer samples that reached the checks
    gyro_in: int = 0          # gyro samples that reached the checks
    headings_out: int = 0     # raw samples answered with a heading output
    level_assumed: int = 0    # headings computed without an accelerometer sample
    disturbed: int = 0        # headings flagged disturbed by the output stage
    # persistence
    persisted: int = 0        # calibration records written
    persist_failures: int = 0  # writes that failed (retried after PERSIST_RETRY_S)
    persist_lost: int = 0     # calibrations never persisted: the last attempt (shutdown,
    #                           the vehicle dropped) failed too; each one logged
    mag_out_of_order: int = 0  # raw samples older than the one before
    # alignment (magsphere.pairing.AlignmentCounters)
    mag_held: int = 0
    mag_hold_timeouts: int = 0
    mag_hold_overflow: int = 0
    imu_ahead_overflow: int = 0
    # sample checks: refused or flagged, by reason (FAULTS)
    mag_wrong_sensor: int = 0
    mag_duplicate: int = 0
    mag_time_backwards: int = 0
    mag_zero: int = 0
    mag_saturated: int = 0
    mag_stuck: int = 0
    mag_implausible: int = 0
    mag_clock_resets: int = 0
    mag_gaps: int = 0
    mag_rate_changes: int = 0
    mag_norm_reference_resets: int = 0
    accel_wrong_sensor: int = 0
    accel_zero: int = 0
    accel_clock_resets: int = 0
    gyro_wrong_sensor: int = 0
    gyro_clock_resets: int = 0
    heading_withheld_field: int = 0
    # a lone sample stamped ahead of its stream, dropped (magsphere/ahead_guard.py)
    mag_time_future: int = 0
    accel_time_future: int = 0
    gyro_time_future: int = 0
    mag_two_sources: int = 0
    # raw samples not folded into the estimator while two sources were flagged
    mag_not_estimated_two_sources: int = 0

    def faults(self) -> dict[str, int]:
        """The sample-check counters (the status's ``faults``)."""
        return {k: getattr(self, k) for k in FAULTS}

    def streams(self) -> dict[str, int]:
        """Every other counter (the status's ``counters``)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if f.name not in _FAULT_SET}


_FAULT_SET = frozenset(FAULTS)


class MagAnswer(NamedTuple):
    """What became of one raw sample taken by the pipeline."""

    sample: MagSample  # in the body frame
    #: The heading output answering it; None when it was not answered.
    output: HeadingOutput | None
    #: Why not (a drop counter: a FAULTS key, "invalid_mag", "internal_error").
    dropped: str | None
    #: It waited for its accelerometer sample (False: answered as it arrived).
    waited: bool


#: MagAnswer from a tuple of its four fields: a NamedTuple's own constructor is
#: Python code and costs 2.5 times as much (0.6 against 0.23 us here), once per
#: held raw sample.
_new_answer = tuple.__new__


@dataclass(frozen=True)
class VehicleSettings:
    """What a vehicle pipeline needs to know (from the service configuration)."""

    vehicle: str
    state_dir: str | None
    field_strength: float | None
    units: str
    convention: str
    estimator: EstimatorConfig
    #: Feed the gyro stream to the output stage's attitude filter (service.gyro_fusion).
    use_gyro: bool
    declination_deg: float | None
    pair_max_gap_s: float
    checks: ChecksSection = ChecksSection()
    #: Stream alignment thresholds (the reorder window, ...).
    alignment: AlignmentConfig = AlignmentConfig()
    #: Sensor-to-body (FRD) rotation of raw magnetometer values (``service.mount``).
    mount: tuple[tuple[float, ...], ...] = _IDENTITY
    #: The same for accelerometer and gyro values (``service.imu_mount``).
    imu_mount: tuple[tuple[float, ...], ...] = _IDENTITY
    #: The output stage: attitude, per-sample uncertainty, disturbance flag
    #: (``[output.stage]``, ``online.output_stage.OutputStageConfig``).
    output: OutputStageConfig = OutputStageConfig()
    #: Publish the output stage's per-sample sigma and disturbance flag (``output.per_sample``).
    #: False: the calibration's constant sigma, no flag, no gyro filter (cheaper; not honest
    #: off level).
    per_sample: bool = True
    #: 1-sigma heading error (deg) taken for a calibration whose record carries no
    #: spread (``output.fallback_calibration_sigma_deg``; ``online.spread_record``).
    fallback_calibration_sigma_deg: float = 1.0
    #: Operator confirmation of large calibration moves (``[persistence]``).
    persistence: PersistenceSection = PersistenceSection()
    #: The field's inclination (deg) at the configured location (World Magnetic Model):
    #: the estimator's dip prior (a level drive's vertical offset); None without one.
    inclination_deg: float | None = None


class VehiclePipeline:
    """Estimator, stream alignment, sample checks, heading (optionally gyro-fused)
    and persistence of one vehicle. ``now``: the monotonic clock (s)."""

    def __init__(self, settings: VehicleSettings,
                 now: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        self._now = now
        self.aligner = StreamAligner(settings.alignment)
        self.accel: History[AccelSample] = self.aligner.accel
        self.gyro: History[GyroSample] = self.aligner.gyro
        self._mount = _rotation(settings.mount)
        self._imu_mount = _rotation(settings.imu_mount)
        # where the aligner hands IMU samples over, per kind (pairing.IMU_KINDS)
        self._imu_checks = (self.on_accel, self.on_gyro)
        #: The output stage (None with per_sample off): its own attitude filter is
        #: the one gyro filter of the heading path.
        self.stage = HeadingOutputStage(settings.output) if settings.per_sample else None
        self._use_gyro = settings.use_gyro and settings.per_sample
        self._stage_cal: Calibration | None = None
        #: Calibrations put into force without a spread of their own (the fallback).
        self.spread_fallbacks = 0
        #: Flagged headings by the check that fired (DisturbanceReason codes).
        self.disturbed_by: dict[str, int] = {
            r.value: 0 for r in DisturbanceReason if r is not DisturbanceReason.NONE}
        self.counters: dict[str, int] = {
            "mag_in": 0, "accel_in": 0, "gyro_in": 0, "headings_out": 0, "level_assumed": 0,
            "persisted": 0, "persist_failures": 0, "persist_lost": 0, "mag_out_of_order": 0,
            "mag_not_estimated_two_sources": 0, "disturbed": 0,
        }
        self.faults: dict[str, int] = dict.fromkeys(FAULTS, 0)
        #: Why the last refused raw sample was refused (a key of faults).
        self.last_fault: str | None = None
        #: Why the last raw sample taken without an output has none (a drop counter:
        #: a FAULTS key, "invalid_mag" or "internal_error").
        self.last_drop: str = "mag_refused"
        ck = self.checks = settings.checks
        self._mag_sid = ck.sensor_id
        self._imu_sid = {"accel": ck.imu_sensor_id, "gyro": ck.imu_sensor_id}
        self._last_seq = -1
        self._run_field: tuple[float, float, float] | None = None  # stuck watch
        self._run_t0 = 0.0
        self._norm2_ref: float | None = None  # running |field|^2 of plausible samples
        self._norm_seed: list[float] = []
        self._implausible_run = 0
        self._ratio2 = ck.max_norm_ratio ** 2
        self._two_sources_freeze = ck.two_sources_freeze and ck.two_sources_events > 0
        self._field_lo2 = (1.0 - min(ck.field_tolerance, 1.0)) ** 2
        self._field_hi2 = (1.0 + ck.field_tolerance) ** 2
        self._rate_n = 0  # sample-rate watch: intervals in the block, their sum
        self._rate_sum = 0.0
        self._dt_ref: float | None = None  # settled mean interval (s)
        self._dt_pending: float | None = None
        self.persist_error: str | None = None
        self._persist_due_at = 0.0
        self._dirty = False
        self.warm_start_error: str | None = None
        initial = self._load()
        self.estimator = self._new_estimator(initial)
        pers = settings.persistence
        #: The persisted calibration, the one in force and a move held for an
        #: operator (magsphere/confirmation.py).
        self.guard = MoveGuard(initial, pers.confirm_move_above_deg,
                               settings.estimator.reference_inclination_deg,
                               pers.unconfirmed_in_force, settings.vehicle,
                               pers.confirm_after_samples, pers.confirm_sigmas)
        self.sources = SourceWatch(ck.two_sources_events, ck.two_sources_window)
        self._coef_of: Calibration | None = None  # the calibration self._coef is of
        self._coef: tuple[tuple[float, ...], tuple[float, ...]] = ((), ())
        self._published: Calibration | None = initial  # a warm start is not a change
        self._announced: Calibration | None = None
        self._last_mag_t = -math.inf
        # a lone sample stamped ahead of its stream is held until the next one
        # (magsphere/ahead_guard.py), per stream as it arrives (take_*)
        self._ahead = {k: AheadGuard(ck.future_jump_periods, ck.future_hold_s,
                                     ck.clock_reset_s) for k in ("mag", "accel", "gyro")}
        self._mag_ahead = self._ahead["mag"]
        #: When (monotonic s) a sample held by an ahead guard is used at the latest
        #: (inf: none held); release_due must be called by then.
        self.ahead_deadline = math.inf

    # -------------------------------------------------------------- state file
    @property
    def state_path(self) -> str | None:
        d = self.settings.state_dir
        if d is None:
            return None
        return os.path.join(d, vehicle_id.state_file_name(self.settings.vehicle))

    def _load(self) -> Calibration | None:
        path = self.state_path
        if path is None:
            return None
        try:
            cal = load_calibration(path)
        except CalibrationError as exc:
            self.warm_start_error = str(exc)
            log.error("%s: stored calibration refused, starting cold: %s",
                      self.settings.vehicle, exc)
            return None
        if cal is not None:
            log.info("%s: warm start from %s", self.settings.vehicle, path)
        return cal

    def _new_estimator(self, initial: Calibration | None) -> OnlineCalibrator:
        s = self.settings
        return OnlineCalibrator(s.estimator, field_strength=s.field_strength, units=s.units,
                                convention=s.convention, initial=initial,
                                inclination_deg=s.inclination_deg)

    def persist_if_due(self) -> None:
        """Write the calibration in force when it changed (retrying after failures);
        a move held for an operator's confirmation is not written."""
        path = self.state_path
        cal = self.guard.to_persist
        if path is None or cal is None or not self._dirty or self._now() < self._persist_due_at:
            return
        try:
            os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
            save_calibration(path, cal)
        except (PersistError, OSError) as exc:
            self.counters["persist_failures"] += 1
            self.persist_error = str(exc)
            self._persist_due_at = self._now() + PERSIST_RETRY_S
            log.error("%s: %s (retrying in %.0f s)", self.settings.vehicle, exc, PERSIST_RETRY_S)
            return
        self._dirty = False
        self.persist_error = None
        self.counters["persisted"] += 1
        self.guard.persisted_now(cal)

    def confirm(self, action: str, want_id: int | None) -> dict:
        """An operator's answer to a held calibration move (``action`` "accept" or
        "reject"; ``want_id`` the pending id it answers, None: the one pending now).

        Accepted: the held calibration goes in force and is persisted now. Rejected:
        the persisted one is back in force and the estimator starts again from it
        (as after a restart), so the refused information is not kept.
        """
        if action not in ("accept", "reject"):
            return {"result": ConfirmOutcome.BAD_REQUEST.value,
                    "message": "action must be accept or reject"}
        g = self.guard
        pending_id = g.pending_id
        outcome = g.resolve(action == "accept", want_id)
        if outcome is ConfirmOutcome.ACCEPTED:
            self._dirty = True
            self._persist_due_at = 0.0
            self.persist_if_due()
        elif outcome is ConfirmOutcome.REJECTED:
            self._restart_estimator(g.persisted)
        return {"result": outcome.value, "pending_id": pending_id,
                "persisted": outcome is ConfirmOutcome.ACCEPTED and g.to_persist is None,
                "persist_error": self.persist_error}

    def _restart_estimator(self, initial: Calibration | None) -> None:
        old = self.estimator
        new: Any = self._new_estimator(initial)
        if isinstance(old, DeferredEstimator):  # the service's estimator thread
            new = old.thread.wrap(new)
        self.estimator = new
        self._published = new.calibration

    def persist_final(self) -> bool:
        """The last attempt to write an unsaved calibration (at shutdown, or when the
        vehicle is dropped), whatever the retry wait: True when nothing unsaved is
        left. A failure is logged as the calibration lost and counted
        (``persist_lost``); it is never dropped silently."""
        self._persist_due_at = 0.0
        self.persist_if_due()
        if not self._dirty or self.state_path is None or self.guard.to_persist is None:
            return True
        self.counters["persist_lost"] += 1
        log.error("%s: the calibration in force was never persisted and is lost (last "
                  "attempt: %s); the next start begins from the previous record in %s",
                  self.settings.vehicle, self.persist_error, self.settings.state_dir)
        return False

    # ------------------------------------------------------ frames as they arrive
    def take_mag(self, s: MagSample, arrived_s: float) -> HeadingOutput | MagAnswer | None:
        """A raw sample as it arrived (sensor frame; arrival on the monotonic clock).

        Used now: its HeadingOutput, or a MagAnswer saying why it has none (a sample
        check refused it). Held for its accelerometer sample: None, or the MagAnswer
        of the oldest held sample when too many wait. (The common case returns the
        output itself: no answer record is built per sample.)
        """
        m = self._mount
        if m is not None:
            s = MagSample(s.t_s, s.seq, tuple(m @ np.asarray(s.field)), s.sensor_id)
        if not self._mag_ahead.plain(s.t_s):
            return self._take_mag_ahead(s, arrived_s)
        return self._take_mag_now(s, arrived_s)

    def _take_mag_now(self, s: MagSample, arrived_s: float) -> HeadingOutput | MagAnswer | None:
        al = self.aligner
        if not al.must_wait(s.t_s, arrived_s):
            # used now (an exception goes to the caller, which counts it for the frame)
            al.imu_until(s.t_s, self._imu_checks)
            out = self.on_mag(s)
            return out if out is not None else _new_answer(
                MagAnswer, (s, None, self.last_fault or "mag_refused", False))
        if al.hold(s, self._now()):
            return self._answer(al.pop_held(), True)
        return None

    def _take_mag_ahead(self, s: MagSample, arrived_s: float) -> list[MagAnswer]:
        """take_mag of a sample its ahead guard did not pass: the answers of what
        was decided (the held one dropped as stamped in the future, or used)."""
        use, dropped = self._mag_ahead.take(s, s.t_s, self._now())
        out = [] if dropped is None else [self._future("mag", dropped)]
        for x in use:
            out.extend(self._as_answers(x, self._take_mag_now(x, arrived_s)))
        self._ahead_due()
        return out

    def _future(self, kind: str, s: Any) -> MagAnswer | None:
        """Count a sample dropped as stamped in the future; a raw one is answered."""
        reason = f"{kind}_time_future"
        self.faults[reason] += 1
        log.debug("%s: a %s sample stamped %.3f s ahead of its stream was dropped",
                  self.settings.vehicle, kind, s.t_s - self._ahead[kind].last_t)
        return _new_answer(MagAnswer, (s, None, reason, False)) if kind == "mag" else None

    @staticmethod
    def _as_answers(s: MagSample, got: HeadingOutput | MagAnswer | None) -> list[MagAnswer]:
        if got is None:  # held for its accelerometer sample
            return []
        if type(got) is HeadingOutput:
            return [_new_answer(MagAnswer, (s, got, None, False))]
        return [got]

    def _ahead_due(self) -> None:
        g = self._ahead
        self.ahead_deadline = min(g["mag"].deadline, g["accel"].deadline, g["gyro"].deadline)

    @property
    def next_deadline(self) -> float:
        """When (monotonic s) release_due next has something to use (inf: nothing)."""
        return min(self.aligner.next_deadline, self.ahead_deadline)

    def take_accel(self, s: AccelSample, arrived_s: float) -> Iterable[MagAnswer]:
        """An accelerometer sample as it arrived; the answers of the held raw samples
        it lets through (those not newer than it), oldest first, each computed as
        it is taken from the iterable."""
        m = self._imu_mount
        if m is not None:
            s = AccelSample(s.t_s, s.seq, tuple(m @ np.asarray(s.accel)), s.sensor_id)
        g = self._ahead["accel"]
        if not g.plain(s.t_s):
            use, dropped = g.take(s, s.t_s, self._now())
            if dropped is not None:
                self._future("accel", dropped)
            out: list[MagAnswer] = []
            for x in use:  # each one's answers taken before the next is noted
                out.extend(self._take_accel_now(x, arrived_s))
            self._ahead_due()
            return out
        return self._take_accel_now(s, arrived_s)

    def _take_accel_now(self, s: AccelSample, arrived_s: float) -> Iterable[MagAnswer]:
        al = self.aligner
        early = al.keep_ahead("accel", s)
        if early is not None:
            self.on_accel(early)
        n = al.accel_arrived(s.t_s, arrived_s)
        return self._answer_held(n) if n else ()

    def take_gyro(self, s: GyroSample) -> None:
        """A gyro sample as it arrived (kept until the raw stream reaches its time)."""
        m = self._imu_mount
        if m is not None:
            s = GyroSample(s.t_s, s.seq, tuple(m @ np.asarray(s.gyro)), s.sensor_id)
        g = self._ahead["gyro"]
        if not g.plain(s.t_s):
            use, dropped = g.take(s, s.t_s, self._now())
            if dropped is not None:
                self._future("gyro", dropped)
            for x in use:
                self._take_gyro_now(x)
            self._ahead_due()
            return
        self._take_gyro_now(s)

    def _take_gyro_now(self, s: GyroSample) -> None:
        early = self.aligner.keep_ahead("gyro", s)
        if early is not None:
            self.on_gyro(early)

    def release_due(self, now_s: float) -> Iterable[MagAnswer]:
        """Answers of the held raw samples whose wait ran out by now_s (all of
        them with now_s = inf), oldest first; first the samples an ahead guard held
        whose wait for the next sample of their stream ran out (used now)."""
        if self.ahead_deadline <= now_s:
            return self._release_ahead(now_s)
        n = self.aligner.due_by(now_s)
        return self._answer_held(n) if n else ()

    def _release_ahead(self, now_s: float) -> list[MagAnswer]:
        g = self._ahead
        out: list[MagAnswer] = []
        x = g["gyro"].due(now_s)
        if x is not None:
            self._take_gyro_now(x)
        x = g["accel"].due(now_s)
        if x is not None:
            out.extend(self._take_accel_now(x, now_s))
        x = g["mag"].due(now_s)
        if x is not None:
            out.extend(self._as_answers(x, self._take_mag_now(x, now_s)))
        self._ahead_due()
        n = self.aligner.due_by(now_s)
        if n:
            out.extend(self._answer_held(n))
        return out

    def _answer_held(self, n: int) -> Iterable[MagAnswer]:
        if n == 1:  # the usual case: one held sample, no generator needed
            return (self._answer(self.aligner.pop_held(), True),)
        return self._answer_each_held(n)

    def _answer_each_held(self, n: int) -> Iterator[MagAnswer]:
        al = self.aligner
        for _ in range(n):  # one at a time: each is published before the next is used
            yield self._answer(al.pop_held(), True)

    def hand_over_imu(self) -> None:
        """Use every IMU sample still kept ahead of the raw stream (at shutdown)."""
        self.aligner.imu_until(math.inf, self._imu_checks)

    def _answer(self, s: MagSample, waited: bool) -> MagAnswer:
        out = self._use(s)
        return _new_answer(MagAnswer, (s, out, None if out is not None else self.last_drop,
                                       waited))

    def _use(self, s: MagSample) -> HeadingOutput | None:
        """Use one held raw sample after the IMU samples not newer than it; None when
        it has no output (why: last_drop)."""
        try:
            self.aligner.imu_until(s.t_s, self._imu_checks)
            out = self.on_mag(s)
        except InvalidSample as exc:
            log.debug("%s: invalid mag sample: %s", self.settings.vehicle, exc)
            self.last_drop = "invalid_mag"
            return None
        except Exception:  # a bug must not stop the vehicle's service: count and go on
            log.exception("%s: internal error on a mag sample", self.settings.vehicle)
            self.last_drop = "internal_error"
            return None
        if out is None:  # refused by a sample check ([checks])
            self.last_drop = self.last_fault or "mag_refused"
        return out

    # ------------------------------------------------- samples in time order
    def on_accel(self, s: AccelSample) -> None:
        self.counters["accel_in"] += 1
        if self._imu_ok("accel", s.sensor_id, s.t_s, self.accel):
            ax, ay, az = s.accel
            if ax == 0.0 and ay == 0.0 and az == 0.0:  # a dead sensor (or free fall)
                self.faults["accel_zero"] += 1
                return
            self.accel.add(s)

    def on_gyro(self, s: GyroSample) -> None:
        self.counters["gyro_in"] += 1
        if self._imu_ok("gyro", s.sensor_id, s.t_s, self.gyro):
            self.gyro.add(s)

    def _imu_ok(self, kind: str, sid: int, t_s: float, hist: History) -> bool:
        """Sensor id check and clock-reset watch of an accelerometer or gyro sample."""
        want = self._imu_sid[kind]
        if sid != want:
            if want >= 0:
                self.faults[f"{kind}_wrong_sensor"] += 1
                return False
            self._imu_sid[kind] = sid
        newest = hist.newest_t()
        if newest is not None and t_s < newest - self.checks.clock_reset_s:
            self.faults[f"{kind}_clock_resets"] += 1  # the sensor restarted its clock
            hist.clear()
        return True

    def _refuse(self, reason: str) -> None:
        self.faults[reason] += 1
        self.last_fault = reason

    def on_mag(self, s: MagSample) -> HeadingOutput | None:
        """Use one raw sample; returns the heading output answering it, or None when
        a sample check refused it (counted in faults, reason in last_fault)."""
        self.counters["mag_in"] += 1
        t, f = s.t_s, s.field
        if self.sources.take(t, s.seq):
            self.faults["mag_two_sources"] += 1
        fault = (self._check_sensor(s.sensor_id) or self._check_time(t, s.seq)
                 or self._check_value(t, f) or self._check_norm(f))
        if fault is not None:
            return self._refuse(fault)
        acc = self.accel.latest_not_newer(t, self.settings.pair_max_gap_s)  # the aligner's
        est = self.estimator
        if self._two_sources_freeze and self.sources.flagged:
            # an interleaved second publisher: nothing it sends may move the calibration
            self.counters["mag_not_estimated_two_sources"] += 1
        else:
            est.update(f, None if acc is None else acc.accel)
        cal = est.calibration
        if cal is not self._published and cal is not None:
            self._published = cal
            self.guard.propose(cal)  # in force and persisted, or held for an operator
            self._dirty = self.guard.to_persist is not None
        cal = self.guard.in_force
        out = self._heading(s, cal, acc)
        self.counters["headings_out"] += 1
        return out

    # The sample checks of on_mag, in order; each returns the FAULTS key refusing the
    # sample, or None (and keeps its own watch up to date).
    def _check_sensor(self, sid: int) -> str | None:
        """Another sensor's sample (the first one seen is taken when none is set)."""
        if sid != self._mag_sid:
            if self._mag_sid >= 0:
                return "mag_wrong_sensor"
            self._mag_sid = sid
        return None

    def _check_time(self, t: float, seq: int) -> str | None:
        """Duplicates and steps back in time; counts clock resets, gaps and (through
        the sample-rate watch) rate changes, which are used."""
        ck = self.checks
        last = self._last_mag_t
        if t <= last:
            if t < last:
                self.counters["mag_out_of_order"] += 1
            if t == last and seq == self._last_seq:
                return "mag_duplicate"
            if last - t <= ck.clock_reset_s:
                if t < last:
                    return "mag_time_backwards"
            else:  # a big step back: the sensor restarted its clock; a new time base
                self.faults["mag_clock_resets"] += 1
                self._run_field = None
                self._rate_n, self._rate_sum = 0, 0.0
        else:
            dt = t - last
            if dt > ck.gap_s:
                if last > -math.inf:
                    self.faults["mag_gaps"] += 1
                self._run_field = None  # a value repeated across a gap is not "stuck"
                self._rate_n, self._rate_sum = 0, 0.0
            else:
                self._rate_n += 1
                self._rate_sum += dt
                if self._rate_n >= RATE_BLOCK:
                    self._rate_block()
        self._last_mag_t = t
        self._last_seq = seq
        return None

    def _check_value(self, t: float, f: tuple[float, float, float]) -> str | None:
        """All zero, saturated, or the same value for checks.stuck_s."""
        ck = self.checks
        fx, fy, fz = f
        if fx == 0.0 and fy == 0.0 and fz == 0.0:
            return "mag_zero"
        r = ck.mag_range
        if r and (abs(fx) >= r or abs(fy) >= r or abs(fz) >= r):
            return "mag_saturated"
        if f == self._run_field:
            if ck.stuck_s and t - self._run_t0 >= ck.stuck_s:
                return "mag_stuck"
        else:
            self._run_field = f
            self._run_t0 = t
        return None

    def _check_norm(self, f: tuple[float, float, float]) -> str | None:
        """|field| over max_norm_ratio times the running reference of plausible
        samples (learned anew after NORM_RESEED_AFTER implausible ones in a row)."""
        fx, fy, fz = f
        n2 = fx * fx + fy * fy + fz * fz
        ref = self._norm2_ref
        if ref is None:
            self._norm_seed.append(n2)
            if len(self._norm_seed) >= NORM_SEED_SAMPLES:
                self._norm2_ref = sorted(self._norm_seed)[len(self._norm_seed) // 2]
                self._norm_seed = []
        elif n2 > self._ratio2 * ref:
            self._implausible_run += 1
            if self._implausible_run >= NORM_RESEED_AFTER:
                self.faults["mag_norm_reference_resets"] += 1
                self._norm2_ref, self._implausible_run = None, 0
            return "mag_implausible"
        else:
            self._norm2_ref = ref + NORM_REF_WEIGHT * (n2 - ref)
            self._implausible_run = 0
        return None

    def _rate_block(self) -> None:
        """End of a block of the sample-rate watch (see RATE_BLOCK)."""
        m = self._rate_sum / self._rate_n
        self._rate_n, self._rate_sum = 0, 0.0
        ref = self._dt_ref
        if ref is None:
            self._dt_ref = m
            return
        if ref / RATE_CHANGE_FACTOR <= m <= ref * RATE_CHANGE_FACTOR:
            self._dt_pending = None
            return
        p = self._dt_pending
        if p is not None and p / RATE_AGREE_FACTOR <= m <= p * RATE_AGREE_FACTOR:  # a new rate
            self.faults["mag_rate_changes"] += 1
            self._dt_ref, self._dt_pending = m, None
            log.info("%s: raw sample rate changed to %.1f Hz", self.settings.vehicle, 1.0 / m)
        else:
            self._dt_pending = m

    @property
    def mag_rate_hz(self) -> float | None:
        """The settled raw sample rate (Hz of sample time), None before one block."""
        return None if not self._dt_ref else 1.0 / self._dt_ref

    def calibration_changed(self) -> Calibration | None:
        """The calibration in force if it changed since the last call, else None
        (a move held for an operator's confirmation is not in force)."""
        cal = self.guard.in_force
        if cal is not None and cal is not self._announced:
            self._announced = cal
            return cal
        return None

    # ----------------------------------------------------------------- output
    def _heading(self, s: MagSample, cal: Calibration | None,
                 acc: AccelSample | None) -> HeadingOutput:
        state = self.estimator.state.value
        units = cal.units if cal is not None else ("raw" if self.settings.field_strength is None
                                                    else self.settings.units)
        if cal is None:
            return HeadingOutput(s.t_s, s.seq, None, None, None, state, None, units,
                                 acc is None)
        if cal is not self._coef_of:  # a new calibration: its numbers as Python floats
            self._coef = _correction(cal)
            self._coef_of = cal
        (ox, oy, oz), (m00, m01, m02, m10, m11, m12, m20, m21, m22) = self._coef
        fx, fy, fz = s.field
        fx, fy, fz = fx - ox, fy - oy, fz - oz
        cx = m00 * fx + m01 * fy + m02 * fz
        cy = m10 * fx + m11 * fy + m12 * fz
        cz = m20 * fx + m21 * fy + m22 * fz
        if self.stage is not None:
            return self._stage_heading(s, cal, acc, state, units, (cx, cy, cz))
        if self.checks.field_tolerance and self._field_off(cal, cx, cy, cz):
            # |corrected| off the expected F: a disturbance bends the field, the heading
            # would be wrong with the calibration's confidence. Withheld.
            self.faults["heading_withheld_field"] += 1
            return HeadingOutput(s.t_s, s.seq, None, None, None, state, (cx, cy, cz),
                                 units, acc is None)
        if acc is None:
            self.counters["level_assumed"] += 1
            heading = magnetic_heading_deg_scalar(cx, cy, cz)
        else:
            ax, ay, az = acc.accel
            heading = magnetic_heading_deg_scalar(cx, cy, cz, ax, ay, az)
        true = None
        if self.settings.declination_deg is not None:
            true = true_heading_deg_scalar(heading, self.settings.declination_deg)
        return HeadingOutput(s.t_s, s.seq, heading, true, cal.heading_uncertainty_deg, state,
                             (cx, cy, cz), units, acc is None)

    def _field_off(self, cal: Calibration, cx: float, cy: float, cz: float) -> bool:
        """|corrected| outside [1 - tol, 1 + tol] F (``checks.field_tolerance``)."""
        f2 = cal.field_strength * cal.field_strength
        n2 = cx * cx + cy * cy + cz * cz
        return n2 < self._field_lo2 * f2 or n2 > self._field_hi2 * f2

    def _stage_heading(self, s: MagSample, cal: Calibration, acc: AccelSample | None,
                       state: str, units: str, c: tuple[float, float, float]) -> HeadingOutput:
        """The output stage's heading, per-sample sigma, disturbance flag and covariance."""
        stage = self.stage
        assert stage is not None
        if cal is not self._stage_cal:
            spread, fallback = spread_for(cal, self.settings.fallback_calibration_sigma_deg)
            if fallback:
                self.spread_fallbacks += 1
                log.info("%s: the calibration carries no spread (an older or foreign record): "
                         "its sigma is the stated fallback of %.2f deg", self.settings.vehicle,
                         self.settings.fallback_calibration_sigma_deg)
            stage.set_calibration(cal, spread)
            self._stage_cal = cal
        g = None
        if self._use_gyro:
            gs = self.gyro.latest_not_newer(s.t_s, GYRO_MAX_GAP_S)
            g = None if gs is None else gs.gyro
        est = stage.update(s.t_s, np.array(c), None if acc is None else acc.accel, g)
        level = est.level_assumed
        if level:
            self.counters["level_assumed"] += 1
        heading, unc, disturbed = est.heading_deg, est.uncertainty_deg, est.disturbed
        if disturbed:
            self.counters["disturbed"] += 1
            self.disturbed_by[est.reason.value] += 1
            if (g is None and self.checks.field_tolerance
                    and self._field_off(cal, c[0], c[1], c[2])):
                # far off F with no gyro to coast on: the heading says nothing; withheld,
                # flagged (with a gyro the filter coasts through it)
                self.faults["heading_withheld_field"] += 1
                heading = unc = None
        true = None
        if heading is not None and self.settings.declination_deg is not None:
            true = true_heading_deg_scalar(heading, self.settings.declination_deg)
        cov = est.field_covariance
        return HeadingOutput(s.t_s, s.seq, heading, true, unc, state, c, units, level,
                             disturbed, None if cov is None else tuple(cov.reshape(-1).tolist()))

    def snapshot(self) -> VehicleCounters:
        """Every counter of the vehicle now."""
        return VehicleCounters(**self.counters, **self.faults,
                               **dataclasses.asdict(self.aligner.counters))

    def status(self) -> dict:
        """Counters and state for the status message (JSON-ready)."""
        st = self.estimator.status
        cal = self.guard.in_force
        snap = self.snapshot()
        d = {
            "vehicle": self.settings.vehicle,
            "state": st.state.value,
            "reason": st.reason.value,
            "message": st.message,
            "model": None if cal is None else cal.model.value,
            "heading_uncertainty_deg": None if cal is None else cal.heading_uncertainty_deg,
            # every number the estimator reports, nested records (its counters) too
            "estimator": _numbers(dataclasses.asdict(st)),
            "counters": snap.streams(),
            "faults": snap.faults(),
            "mag_waiting": self.aligner.waiting,
            "mag_rate_hz": self.mag_rate_hz,
            "persist_error": self.persist_error,
            "warm_start_error": self.warm_start_error,
            # two publishers interleaved on the raw key (checks.two_sources_*)
            "two_sources": self.sources.flagged,
            # how far the calibration in force moved from the persisted one, and a
            # move held for an operator's confirmation ([persistence])
            **self.guard.status(),
        }
        if self.stage is not None:
            st = self.stage
            d["output_stage"] = {"disturbed": st.n_disturbed, "by_reason": dict(self.disturbed_by),
                                 "coast_resets": st.n_coast_resets,
                                 "spread_fallbacks": self.spread_fallbacks,
                                 "gyro": self._use_gyro}
        return d


def _numbers(d: dict) -> dict:
    """The numbers of a dataclasses.asdict() dict, nested dicts kept (enums,
    strings and None left out: they are reported by name elsewhere)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out[k] = _numbers(v)
        elif isinstance(v, (int, float)):
            out[k] = v
    return out


def _rotation(m: tuple[tuple[float, ...], ...]) -> np.ndarray | None:
    """A mount as an array; None for the identity (nothing to rotate)."""
    a = np.array(m, dtype=float)
    return None if np.allclose(a, np.eye(3)) else a


def _correction(cal: Calibration) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(offset, body matrix row-major) of a calibration as Python floats: the
    per-sample correction in pure Python costs a tenth of the numpy one on a
    3-vector."""
    m = cal.body_matrix
    return (tuple(float(v) for v in cal.offset), tuple(float(v) for v in m.reshape(-1)))
