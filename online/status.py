"""What an estimator reports about itself: its state and every counter (snapshots)."""

from __future__ import annotations

from dataclasses import dataclass

from .drift import DriftMode
from .types import EstimatorState, FitModel, Reason


@dataclass(frozen=True, slots=True)
class EstimatorCounters:
    """Every counter of an estimator, in samples unless named otherwise."""

    #: finite samples taken (update / update_many), out-of-range ones included
    arrived: int
    #: samples in the information now (used, minus those purged)
    used: int
    #: samples still waiting for their disturbance window
    pending: int
    #: gated samples (the out-of-range and the purged ones included)
    outliers: int
    #: held out because the window around them held too many outliers
    disturbed: int
    #: non-finite field samples, skipped
    non_finite: int
    #: beyond ``max_abs_raw`` or ``max_sample_radius``: gated, never used
    out_of_range: int
    #: accelerometer readings that are not finite or out of range (sample used without)
    bad_accel: int
    #: accelerometer readings not quasi-static (not taken as the gravity direction)
    dynamic_accel: int
    #: used samples taken back out at a first acceptance (early spikes)
    purged: int
    #: evaluations (candidate fits, change and drift checks)
    evaluations: int
    #: calibrations put in force (first acceptances and replacements)
    acceptances: int
    #: field changes detected (the fit restarted)
    changes: int
    #: robust re-seeds of a cold start whose fit was bad
    reseeds: int
    #: switches of the drift memory mode (to tracking and back)
    drift_switches: int
    #: returns to the calibration in force before a tracked drift (the bias went away)
    drift_returns: int = 0
    #: ledger segments taken back out of the information as disturbed (online.ledger)
    segments_dropped: int = 0

    @property
    def received(self) -> int:
        """Every sample offered, the non-finite ones included."""
        return self.arrived + self.non_finite


@dataclass(frozen=True, slots=True)
class EstimatorStatus:
    """Counters and state of an estimator (a snapshot)."""

    state: EstimatorState
    reason: Reason
    message: str
    samples_received: int
    samples_used: int
    outliers: int  # gated samples, the out-of-range ones included
    disturbed: int
    non_finite: int
    out_of_range: int
    pending: int
    evaluations: int
    acceptances: int
    changes: int
    coverage: float
    model: FitModel | None
    #: the memory mode of the fit (static: the configured forgetting)
    drift_mode: DriftMode
    #: every counter (the fields above repeat the most used ones)
    counters: EstimatorCounters
    #: offset shift of the recent samples from the calibration in force at the latest
    #: full drift check (fraction of F; None: none measured) ...
    drift_shift_rel: float | None = None
    #: ... and its significance (standard errors)
    drift_shift_sigmas: float | None = None


__all__ = ["EstimatorCounters", "EstimatorStatus"]
