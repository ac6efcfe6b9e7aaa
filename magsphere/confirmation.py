"""Operator confirmation of a calibration that moved far from the persisted one.

Issue 16, item 9: with the default (unauthenticated, loopback) configuration a
second local peer publishing a plausible tumble with a shifted offset moved the
accepted, *persisted* calibration and took the heading from 0.59 to 30 deg RMS,
with nothing flagged. A calibration whose heading change against the persisted
one (``online.calibration_move``, worst level heading) exceeds
``[persistence] confirm_move_above_deg`` is therefore held: not persisted, and
(unless ``unconfirmed_in_force``) not put in force, until an operator confirms it
(the Zenoh query ``vehicle/ID/mag/confirm?action=accept``); ``action=reject``
or a restart keeps the persisted one. The status shows the move in force and the
pending one.

A cold start (nothing persisted) has no reference: its first calibration is put
in force and persisted as before. Moves below the threshold (refinements, slow
drift) are persisted without asking; the threshold grows with the two
calibrations' own heading uncertainty (``confirm_sigmas``), and a young persisted
calibration (under ``confirm_after_samples``) is replaced by one resting on twice
its samples (:func:`better_informed`).

One function, :func:`decide`, makes every transition; :class:`MoveGuard` holds the
calibrations and applies its decisions.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass

from magsphere.online.calibration_move import CalibrationMove, calibration_move
from magsphere.online.types import Calibration

log = logging.getLogger(__name__)


class MoveState(enum.StrEnum):
    """NONE: nothing waits for an operator. PENDING: a calibration that moved more
    than the threshold from the persisted one waits for a confirmation."""

    NONE = "none"
    PENDING = "pending"


class MoveReason(enum.StrEnum):
    """Why the guard is in its state (the latest transition)."""

    NOT_YET = "no_calibration_yet"
    NO_REFERENCE = "no_reference"           # nothing persisted: the first one is trusted
    CONFIRMATION_OFF = "confirmation_off"   # confirm_move_above_deg = 0
    WITHIN_THRESHOLD = "within_threshold"
    BETTER_INFORMED = "better_informed"     # replaces a young persisted calibration
    OVER_THRESHOLD = "over_threshold"
    CONFIRMED = "confirmed_by_operator"
    REJECTED = "rejected_by_operator"


class MoveEvent(enum.StrEnum):
    NEW_CALIBRATION = "new_calibration"  # the estimator put a new calibration in force
    ACCEPT = "accept"                    # an operator's confirmation
    REJECT = "reject"                    # an operator's refusal


class ConfirmOutcome(enum.StrEnum):
    """The answer to a confirm query (``result`` of its JSON reply)."""

    ACCEPTED = "accepted"                # the pending calibration is in force, persisted
    REJECTED = "rejected"                # the persisted calibration is back in force
    NOTHING_PENDING = "nothing_pending"
    STALE_ID = "stale_id"                # ``id`` names another pending move than the one now
    BAD_REQUEST = "bad_request"          # no or unknown ``action``, bad ``id``
    NOT_SERVED = "not_served"            # this service does not serve the vehicle
    BUSY = "busy"                        # the processing loop did not answer in time


@dataclass(frozen=True, slots=True)
class MoveDecision:
    """What to do with an event: the new state and reason, whether the candidate
    goes in force, whether it may be persisted, whether it is held as pending."""

    state: MoveState
    reason: MoveReason
    in_force: bool
    persist: bool
    hold: bool


def decide(event: MoveEvent, state: MoveState, *, has_reference: bool,
           move_deg: float | None, threshold_deg: float, pending_in_force: bool,
           better_informed: bool = False) -> MoveDecision:
    """The transition of the guard for ``event``.

    NEW_CALIBRATION: ``move_deg`` is the candidate's heading change against the
    persisted calibration; ``better_informed``: the persisted one is young and the
    candidate rests on clearly more samples (:func:`better_informed`).
    ACCEPT / REJECT apply to the pending calibration (the caller checks there is one).
    """
    none, pending = MoveState.NONE, MoveState.PENDING
    if event is MoveEvent.ACCEPT:
        return MoveDecision(none, MoveReason.CONFIRMED, True, True, False)
    if event is MoveEvent.REJECT:
        return MoveDecision(none, MoveReason.REJECTED, False, False, False)
    if threshold_deg <= 0:
        return MoveDecision(none, MoveReason.CONFIRMATION_OFF, True, True, False)
    if not has_reference:
        return MoveDecision(none, MoveReason.NO_REFERENCE, True, True, False)
    assert move_deg is not None
    if move_deg <= threshold_deg:
        return MoveDecision(none, MoveReason.WITHIN_THRESHOLD, True, True, False)
    if better_informed:
        return MoveDecision(none, MoveReason.BETTER_INFORMED, True, True, False)
    return MoveDecision(pending, MoveReason.OVER_THRESHOLD, pending_in_force, False, True)


#: A young persisted calibration is replaced without asking by one resting on at
#: least this many times its samples.
YOUNG_SAMPLE_GAIN = 2.0


def better_informed(persisted: Calibration, new: Calibration, young_samples: int) -> bool:
    """``persisted`` is young (``quality.samples`` below ``young_samples``) and
    ``new`` rests on at least YOUNG_SAMPLE_GAIN times its samples.

    The first acceptance of a cold start (a few hundred samples of a level drive)
    is often followed by a better fit that moves the heading by more than the
    threshold (seen in simulated drives: a first plane fit 12 deg off while
    claiming 0.5 deg). Holding that would keep the weak one in force until an
    operator acts, so it is persisted as it comes. A persisted calibration that
    rests on ``young_samples`` or more is never replaced this way, however many
    samples a stream brings: a poisoner's move against it is held.
    """
    n = persisted.quality.samples
    return n < young_samples and new.quality.samples >= YOUNG_SAMPLE_GAIN * n


class MoveGuard:
    """The persisted calibration, the one in force and the pending one of a vehicle.

    ``threshold_deg``: ``confirm_move_above_deg`` (0: off); ``inclination_deg``:
    the reference inclination of the heading change; ``pending_in_force``:
    ``unconfirmed_in_force``; ``young_samples``: ``confirm_after_samples``;
    ``sigmas``: ``confirm_sigmas``.
    """

    def __init__(self, persisted: Calibration | None, threshold_deg: float,
                 inclination_deg: float, pending_in_force: bool, vehicle: str = "",
                 young_samples: int = 3000, sigmas: float = 4.0) -> None:
        self.threshold_deg = threshold_deg
        self.young_samples = young_samples
        self.sigmas = sigmas
        self.inclination_deg = inclination_deg
        self.pending_in_force = pending_in_force
        self.vehicle = vehicle
        #: The last calibration written to (or loaded from) the state file.
        self.persisted = persisted
        #: The calibration headings are computed with and that is published.
        self.in_force = persisted
        #: The calibration allowed to be persisted next (None: nothing new to write).
        self.to_persist: Calibration | None = None
        self.pending: Calibration | None = None
        self.pending_move: CalibrationMove | None = None
        #: The threshold the pending move exceeded (deg; see threshold_for).
        self.pending_threshold_deg: float | None = None
        #: Counts the moves held so far; a confirm query may name it (``id``).
        self.pending_id = 0
        self.state = MoveState.NONE
        self.reason = MoveReason.NOT_YET if persisted is None else MoveReason.WITHIN_THRESHOLD
        # (persisted, in force, their move): the status asks every period, a move
        # costs 0.3 ms (360 headings) and changes only with one of the two
        self._status_move: tuple[Calibration | None, Calibration | None,
                                 CalibrationMove | None] = (None, None, None)
        self.held = 0        # calibrations held for a confirmation
        self.confirmed = 0   # confirmations
        self.rejected = 0    # refusals

    def move(self, cal: Calibration | None) -> CalibrationMove | None:
        """The move of ``cal`` from the persisted calibration (None without both)."""
        if cal is None or self.persisted is None:
            return None
        return calibration_move(self.persisted, cal, self.inclination_deg)

    def threshold_for(self, cal: Calibration) -> float:
        """The heading change (deg) above which ``cal`` is held: the configured one
        plus ``sigmas`` times the combined heading uncertainty of the persisted
        calibration and ``cal`` (a move their own uncertainty explains is a
        refinement: a weak first fit is followed by a better one). 0: off."""
        if self.threshold_deg <= 0 or self.persisted is None:
            return self.threshold_deg
        s_old = self.persisted.heading_uncertainty_deg or 0.0
        s_new = cal.heading_uncertainty_deg or 0.0
        return self.threshold_deg + self.sigmas * math.hypot(s_old, s_new)

    def propose(self, cal: Calibration) -> None:
        """The estimator put ``cal`` in force."""
        mv = self.move(cal) if self.threshold_deg > 0 else None
        ref = self.persisted
        limit = self.threshold_for(cal)
        d = decide(MoveEvent.NEW_CALIBRATION, self.state, has_reference=ref is not None,
                   move_deg=None if mv is None else mv.heading_change_deg,
                   threshold_deg=limit, pending_in_force=self.pending_in_force,
                   better_informed=ref is not None and better_informed(
                       ref, cal, self.young_samples))
        if d.hold:
            if self.state is not MoveState.PENDING:
                self.held += 1
                self.pending_id += 1
                log.warning("%s: calibration moved %.1f deg of heading (offset %.2f %s, %.1f %% "
                            "of F) from the persisted one: held for an operator's confirmation "
                            "(id %d)", self.vehicle, mv.heading_change_deg, mv.offset_change,
                            mv.units, mv.offset_change_pct, self.pending_id)
            self.pending, self.pending_move, self.pending_threshold_deg = cal, mv, limit
        else:
            self.pending, self.pending_move, self.pending_threshold_deg = None, None, None
        if d.in_force:
            self.in_force = cal
        if d.persist:
            self.to_persist = cal
        self.state, self.reason = d.state, d.reason

    def resolve(self, accept: bool, want_id: int | None) -> ConfirmOutcome:
        """An operator's answer to the pending move."""
        if self.pending is None:
            return ConfirmOutcome.NOTHING_PENDING
        if want_id is not None and want_id != self.pending_id:
            return ConfirmOutcome.STALE_ID
        d = decide(MoveEvent.ACCEPT if accept else MoveEvent.REJECT, self.state,
                   has_reference=True, move_deg=None, threshold_deg=self.threshold_deg,
                   pending_in_force=self.pending_in_force)
        cal, mv = self.pending, self.pending_move
        self.pending, self.pending_move, self.pending_threshold_deg = None, None, None
        self.state, self.reason = d.state, d.reason
        if d.in_force:
            self.in_force = cal
        else:  # refused: the persisted one is back in force
            self.in_force = self.persisted
        if d.persist:
            self.to_persist = cal
        if accept:
            self.confirmed += 1
        else:
            self.rejected += 1
        log.warning("%s: operator %s the calibration move %d (%.1f deg of heading)",
                    self.vehicle, "confirmed" if accept else "rejected", self.pending_id,
                    mv.heading_change_deg if mv is not None else float("nan"))
        return ConfirmOutcome.ACCEPTED if accept else ConfirmOutcome.REJECTED

    def persisted_now(self, cal: Calibration) -> None:
        """``cal`` was written to the state file."""
        self.persisted = cal
        if self.to_persist is cal:
            self.to_persist = None

    def status(self) -> dict:
        """The status's ``calibration_move`` and ``confirmation`` (JSON-ready)."""
        old, cur, mv = self._status_move
        if old is not self.persisted or cur is not self.in_force:
            mv = self.move(self.in_force)
            self._status_move = (self.persisted, self.in_force, mv)
        return {
            "calibration_move": None if mv is None else mv.as_dict(),
            "confirmation": {
                "state": self.state.value, "reason": self.reason.value,
                "threshold_deg": self.threshold_deg, "pending_id": self.pending_id,
                "pending_move": None if self.pending_move is None else self.pending_move.as_dict(),
                "pending_threshold_deg": self.pending_threshold_deg,
                "pending_in_force": self.pending_in_force,
                "held": self.held, "confirmed": self.confirmed, "rejected": self.rejected,
            },
        }
