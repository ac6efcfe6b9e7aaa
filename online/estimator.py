"""The online calibrator: recursive least squares on the quadric, gated acceptance.

This module is the story of one sample and of one evaluation; each step is told
by a collaborator in its own module:

- :mod:`online.gate` tells outliers (against the calibration in force);
- :mod:`online.intake` holds each sample in its disturbance window and keeps the
  recent used samples;
- :mod:`online.information` keeps the information of the used samples (Z,
  accelerometer moments, coverage, prior, drift snapshot) consistent;
- :mod:`online.candidates` fits and measures the models the coverage allows;
- :mod:`online.decision` decides the state (one pure transition function);
- :mod:`online.drift_tracker` checks for offset drift and switches the memory.

One sample (raw units, sensor frame), :meth:`OnlineCalibrator.update`:

1. A non-finite sample is counted and skipped. Finite samples are buffered and
   handled in blocks of ``block_size`` (any read flushes the buffer).
2. It is gated: out of range, or off the calibration in force by more than the
   outlier gate (magnitude, or dip with a quasi-static accelerometer), it is an
   *outlier*.
3. It waits until ``disturbance_half_window`` later samples have arrived. If more
   than ``disturbance_outlier_fraction`` of the window around it are outliers, the
   field is disturbed (a passing truck) and the sample is held out as well.
4. Otherwise it is *used*: its quadric design row is folded into the information
   matrix Z (augmented normal equations, :mod:`online.quadric`) with exponential
   forgetting and a prior (:mod:`online.information`). This is recursive least
   squares in information form: the estimate after any sample is the solution of
   Z, exact whatever the order of folding, so the per-sample path (:meth:`update`,
   folding blocks) and the vectorised path (:meth:`update_many`) agree to rounding.

One evaluation, every ``evaluate_every`` samples (:meth:`_evaluate`): a
persistent change restarts the fit; the drift tracker checks the offset; the
models the coverage allows are fitted, richest first; the decision sets state,
reason and message; an accepted candidate goes into force (at the first one,
early spikes are purged from the information); a cold start whose fit is bad
is re-seeded by a robust fit.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from . import decision as decisions
from . import drift, quadric
from .candidates import (
    CandidateFitter,
    coefficient_covariance,
    least_squares_ellipsoid,
    robust_refit,
)
from .config import EstimatorConfig
from .decision import Decision, FitFigures, recent_error
from .drift_tracker import DriftTracker
from .gate import Gate
from .information import InformationState, fibonacci_directions
from .intake import Intake, RecentRing
from .spread_record import with_spread
from .status import EstimatorCounters, EstimatorStatus
from .types import Calibration, Ellipsoid, EstimatorState, FitModel, Reason
from .uncertainty import CalibrationSpread, spread_from_fit

_CHUNK = 1 << 16  # vectorised path: samples per block (stays in cache)


class OnlineCalibrator:
    """Recursive quadric fit with positive-definite, coverage and quality gates.

    Parameters
    ----------
    config : thresholds (see :class:`EstimatorConfig`).
    field_strength : expected |field| F in ``units`` (e.g. uT); None: raw units.
    units : unit of F, recorded in the calibration.
    convention : "symmetric" (default) or "seed" (the paper's K^-1).
    initial : a calibration to start from (warm start); it is in force at once.
    inclination_deg : the field's inclination (deg, positive down) when known (given,
        or the World Magnetic Model's at the vehicle's location, passed in by the
        application): a level drive's vertical offset, which the data do not
        determine, is then pinned by the dip (:mod:`online.observability`); without
        it such a fit is refused with reason NOT_OBSERVABLE.
    """

    def __init__(
        self,
        config: EstimatorConfig | None = None,
        *,
        field_strength: float | None = None,
        units: str = "uT",
        convention: str = "symmetric",
        initial: Calibration | None = None,
        inclination_deg: float | None = None,
    ) -> None:
        self.config = cfg = config or EstimatorConfig()
        if convention not in ("symmetric", "seed"):
            raise ValueError(f"convention must be 'symmetric' or 'seed', got {convention!r}")
        if field_strength is not None and not (
            math.isfinite(field_strength) and field_strength > 0
        ):
            raise ValueError(f"field_strength must be a positive number, got {field_strength!r}")
        if inclination_deg is not None and not (
            math.isfinite(inclination_deg) and -90.0 < inclination_deg < 90.0
        ):
            raise ValueError(f"inclination_deg must be a number in (-90, 90), got "
                             f"{inclination_deg!r}")
        self.field_strength = field_strength
        self.inclination_deg = inclination_deg
        self.units = units if field_strength is not None else "raw"
        self.convention = convention
        # collaborators
        self._info = InformationState(cfg)
        self._gate = Gate(cfg)
        self._intake = Intake(cfg)
        self._recent = RecentRing(cfg.recent_samples)
        self._fitter = CandidateFitter(cfg, field_strength, self.units, convention,
                                       inclination_deg)
        self._drift = DriftTracker(cfg)
        # per-sample path: samples waiting to be handled as a block
        self._buf: list[tuple[float, float, float, float, float, float]] = []
        self._block_size = cfg.block_size
        # cadence
        self._next_eval = cfg.evaluate_every
        self._n_fit = 0  # samples in the fit since the last restart
        self._n_fit_at_fit = 0  # ... at the latest candidate fit
        self._last_decision: Decision | None = None
        # counters kept here (the collaborators keep their own)
        self.n_arrived = 0
        self.n_used = 0
        self.n_non_finite = 0
        self.n_out_of_range = 0
        self.n_bad_accel = 0
        self.n_dynamic_accel = 0
        self.n_purged = 0
        self.n_evaluations = 0
        self.n_acceptances = 0
        self.n_changes = 0
        self.n_reseeds = 0
        # state
        self.state = EstimatorState.COLLECTING
        self.reason = Reason.TOO_FEW_SAMPLES
        self.message = "no samples yet"
        self.model: FitModel | None = None
        self.calibration: Calibration | None = None
        self.candidate: Calibration | None = None
        self.last_coverage = 0.0
        if initial is not None:
            self._info.start_at(initial.ellipsoid)
            self.calibration = initial
            self.model = initial.model
            self.state, self.reason, self.message = decisions.outcome(
                decisions.warm_start(), initial)

    # ------------------------------------------------------------------ input
    def update(
        self,
        field: tuple[float, float, float] | np.ndarray,
        accel: tuple[float, float, float] | np.ndarray | None = None,
    ) -> bool:
        """Take one raw sample (3 values, raw units). Returns False if not finite.

        ``accel`` is the specific force (m/s^2, FRD) at the sample, or None. A
        non-finite field is counted and skipped; a non-finite or zero accel is
        counted and the sample is used without it. Samples are folded into the
        information in blocks; any read of the estimate sees all samples.
        """
        x, y, z = field
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            self.n_non_finite += 1
            return False
        if accel is None:
            self._buf.append((x, y, z, math.nan, math.nan, math.nan))
        else:
            ax, ay, az = accel
            self._buf.append((x, y, z, ax, ay, az))
        self.n_arrived += 1
        if self.n_arrived >= self._next_eval:
            self._flush()
            self._evaluate()
        elif len(self._buf) >= self._block_size:
            self._flush()
        return True

    def update_many(self, raw: np.ndarray, accel: np.ndarray | None = None) -> int:
        """Take many raw samples (N, 3) in order; same result as N calls to update.

        ``accel`` (N, 3) m/s^2 FRD or None. Returns the number of finite samples
        taken (the others are counted as non-finite and skipped).
        """
        raw = np.asarray(raw, dtype=float).reshape(-1, 3)
        if accel is None:
            acc = np.broadcast_to(math.nan, raw.shape)
        else:
            acc = np.asarray(accel, dtype=float).reshape(-1, 3)
            if acc.shape != raw.shape:
                raise ValueError(f"accel shape {acc.shape} does not match raw shape {raw.shape}")
        n_bad = 0
        if not np.isfinite(raw).all():
            ok = np.all(np.isfinite(raw), axis=1)
            n_bad = raw.shape[0] - int(np.count_nonzero(ok))
        if n_bad:
            self.n_non_finite += n_bad
            raw, acc = raw[ok], acc[ok]
        self._flush()
        i = 0
        while i < raw.shape[0]:
            take = min(raw.shape[0] - i, self._next_eval - self.n_arrived, _CHUNK)
            self.n_arrived += take
            self._ingest(raw[i : i + take], acc[i : i + take])
            i += take
            if self.n_arrived >= self._next_eval:
                self._evaluate()
        return int(raw.shape[0])

    def finish(self) -> Decision:
        """End of stream: use the samples still waiting for their window, evaluate."""
        self._flush()
        self._use_ready(final=True)
        return self._evaluate(force=True)

    # ------------------------------------------------------------ one sample
    def _flush(self) -> None:
        """Handle the buffered samples of the per-sample path as one block."""
        if self._buf:
            block = np.array(self._buf)
            self._buf.clear()
            self._ingest(block[:, :3], block[:, 3:])

    def _ingest(self, raw: np.ndarray, acc: np.ndarray) -> None:
        """Gate arrived samples (N, 3) and use those whose window is complete."""
        if raw.shape[0] == 0:
            return
        gate, info = self._gate, self._info
        absurd = gate.beyond_limits(raw)
        if info.x0 is None:
            ok = np.nonzero(~absurd)[0]
            if ok.size:
                info.start(raw[ok[0]])  # the first in-range sample sets the normalisation
        if info.x0 is not None:
            absurd = gate.far_from(raw, info.x0, info.scale, absurd)
        n_absurd = int(np.count_nonzero(absurd))
        with np.errstate(over="ignore", invalid="ignore"):
            flags = (gate.outliers(raw, acc, self.calibration) if info.x0 is not None
                     else absurd.copy())
        if n_absurd:
            # out of range (saturation, a bit flip): gated like an outlier, and part of
            # the disturbance window, but never near the information matrix
            self.n_out_of_range += n_absurd
            flags = flags | absurd
        self._intake.add(raw, acc, flags)
        self._use_ready(final=False)

    def _use_ready(self, *, final: bool) -> None:
        """Fold the samples whose disturbance window is complete and that it let through."""
        ready = self._intake.take_ready(final=final)
        if ready is None:
            return
        raw, acc, pos = ready
        if raw.shape[0] == 0:
            return
        gravity, n_bad, n_dynamic = self._gate.gravity_rows(acc)
        self.n_bad_accel += n_bad
        self.n_dynamic_accel += n_dynamic
        self._info.fold(raw, acc, gravity, pos)
        self.n_used += raw.shape[0]
        self._n_fit += raw.shape[0]
        self._recent.remember(raw, acc, pos)

    # ------------------------------------------------------------ one evaluation
    def _evaluate(self, *, force: bool = False) -> Decision:
        """One evaluation: schedule the next; restart on a persistent change; check
        for drift; when the fit grew (or at the end, ``force``), judge a new
        candidate and put the decision into effect."""
        cfg = self.config
        n_eff = self._n_fit if self._info.lam >= 1.0 else min(
            self._n_fit, 1.0 / (1.0 - self._info.lam))
        self._schedule_next(n_eff)
        self.n_evaluations += 1
        bad = self._intake.bad_fraction > cfg.change_outlier_fraction
        if self.calibration is not None and bad:
            return self._restart_fit()
        if self._gate.cold_ref is not None and bad:
            self._gate.drop_cold_ref()
            self._intake.forget_bad_fraction()
        grew = self._n_fit - self._n_fit_at_fit >= cfg.evaluate_growth * n_eff
        # drift checks go with the candidate fits (evaluate_growth), and at least
        # every drift_check_every samples: cheap on long static runs
        drift_note = self._drift.check(
            cfg.recent_samples if grew else cfg.drift_check_every, self.calibration,
            self._gate.gating, self._info, self._recent.samples(), self._gate.cells,
            self._intake.n_decided, self.last_coverage)
        if drift_note:
            self._next_eval = self.n_arrived + cfg.evaluate_every
            self._last_decision = None  # the memory changed: fit again now
        if (self.calibration is not None and self._last_decision is not None and not force
                and not grew):
            return self._last_decision
        decision = self._apply(self._judge(final=force))
        if drift_note:
            self.message = f"{self.message}; {drift_note}"
        self._last_decision = decision
        return decision

    def _judge(self, *, final: bool) -> Decision:
        """Fit the best candidate, compare it with the calibration in force on the
        recent samples, decide; a cold start whose fit is bad is re-seeded."""
        self._n_fit_at_fit = self._n_fit
        cand, candidate = self._best_candidate()
        if candidate is not None and self.calibration is not None:
            recent = self._recent.samples()
            cand = replace(
                cand,
                recent_error=recent_error(candidate, recent),
                current_recent_error=recent_error(self.calibration, recent),
                final=final,
            )
        decision = decisions.decide(self.config, cand, self.calibration, candidate)
        if (
            decision.reason is Reason.FIT_ERROR_TOO_HIGH
            and self.calibration is None
            and self._gate.cold_ref is None
            and self._reseed()
        ):
            decision = replace(
                decision, message=decision.message + "; re-seeded from the recent samples "
                "with a robust fit, outliers are now gated"
            )
        return decision

    def _schedule_next(self, n_eff: float) -> None:
        """When the next evaluation comes (``n_eff``: effective samples in the fit)."""
        cfg = self.config
        every = cfg.evaluate_every
        if self.calibration is not None or self.reason is Reason.NOT_OBSERVABLE:
            # (not observable: more samples of the same attitudes do not help, so the
            # fit waits for growth too; on a level log this cut the evaluations 3.5x)
            # fit again once the effective sample count grew by evaluate_growth,
            # within [evaluate_every, evaluate_every_accepted] samples from now
            every = int(min(max(cfg.evaluate_growth * n_eff, cfg.evaluate_every),
                            cfg.evaluate_every_accepted))
        self._next_eval = self.n_arrived + every

    def _best_candidate(self) -> tuple[FitFigures, Calibration | None]:
        """The candidate of the models the coverage allows (see CandidateFitter.best)."""
        info = self._info
        if self._n_fit < self.config.min_samples or info.x0 is None:
            return FitFigures(self._n_fit, None, self.last_coverage), None
        pos = self._intake.n_decided
        info.renormalise(pos)
        coverage = info.coverage.coverage(self.config.min_cell_samples)
        self.last_coverage = coverage
        return self._fitter.best(info, self._n_fit, coverage, pos)

    def _apply(self, d: Decision) -> Decision:
        """Put the decision into effect: a replacement goes into force (carrying its
        spread: the decision returned names that calibration)."""
        cfg, info = self.config, self._info
        self.candidate = d.candidate
        if d.replace_current and d.candidate is not None:
            first = self.calibration is None or not self._gate.gating
            # the calibration carries its fit's spread (the information now is the
            # one it was fitted on), so the per-sample sigma and its record have it
            self.candidate = self._with_spread(d.candidate)
            d = replace(d, candidate=self.candidate)
            self.calibration = d.candidate
            self.model = d.model
            self.n_acceptances += 1
            self._gate.enforce(d.candidate, info.covered_cells(d.candidate.offset))
            if first:
                self._purge_recent_outliers()
            if (
                info.lam < 1.0 and cfg.prior_weight_samples > 0
                and self.last_coverage >= cfg.min_coverage_ellipsoid
                and self.last_coverage >= info.prior_coverage
            ):
                # re-anchor the prior only on a calibration the data alone support;
                # anchoring on fits that lean on the prior would let it random-walk
                info.anchor_prior(d.candidate.ellipsoid, self.last_coverage,
                                  self._intake.n_decided)
        self.state, self.reason, self.message = decisions.outcome(d, self.calibration)
        return d

    def _with_spread(self, cal: Calibration) -> Calibration:
        """``cal`` with the spread of the fit behind it (``online.spread_record``)."""
        pos = self._intake.n_decided
        cov = coefficient_covariance(self._info, pos, cal.model)
        z = self._info.total(pos)
        if cov is None or not np.all(np.isfinite(z)):
            return cal
        try:
            theta, _, _ = quadric.solve(z, cal.model)
            spread = spread_from_fit(theta, cov, cal.model, cal.field_strength)
        except (np.linalg.LinAlgError, ValueError):
            spread = CalibrationSpread.none()  # no linear spread: the fallback applies
        return with_spread(cal, spread)

    def _purge_recent_outliers(self) -> int:
        """At the first acceptance, take the recent samples the new calibration gates
        out (spikes that came before anything could be gated) back out of the
        information: exact in information form. Returns how many were removed.

        After a purge the next evaluation comes early, so a fit without the spikes
        can replace the one that had them (see :meth:`Gate.purge_flags`)."""
        ring = self._recent
        pos = ring.pos[: ring.n]
        flags = self._gate.purge_flags(ring.samples(), self.calibration) & (pos >= 0)
        if not np.any(flags):
            return 0
        self._next_eval = min(self._next_eval, self.n_arrived + self.config.evaluate_every)
        self._info.remove(ring.samples()[flags], ring.acc[: ring.n][flags], pos[flags])
        k = ring.drop(flags)
        self.n_used -= k
        self._n_fit -= k
        self._intake.count_purged(k)
        self.n_purged += k
        return k

    def _reseed(self) -> bool:
        """Cold start with a bad fit: robust refit of the recent samples, restart Z from it.

        The inliers of :func:`online.candidates.robust_refit` become the new
        information and later samples are gated against the robust fit. Returns
        False when no robust fit was found.
        """
        pts = self._recent.samples().copy()
        if pts.shape[0] < self.config.min_samples // 2:
            return False
        fit = robust_refit(pts, self._info.x0, self._info.scale, self.config)
        if fit is None:
            return False
        e, keep = fit
        inl = pts[keep]
        self._info.reseed(inl, e.center)
        self._n_fit = inl.shape[0]
        self._recent.clear()
        self._recent.remember(inl)
        self._gate.cold_start(e)
        self.n_reseeds += 1
        return True

    def _restart_fit(self) -> Decision:
        """Persistent residuals under the calibration in force: fit again from scratch.

        The calibration in force stays (and keeps being used for output) until a
        new candidate beats it on the new data; gating is off until then.
        """
        frac = self._intake.bad_fraction
        self.n_changes += 1
        self._drift.reset(self._intake.n_decided)
        self._info.restart(self.config.forgetting_factor)
        self._recent.clear()
        self._intake.forget_bad_fraction()
        self._gate.suspend()
        self._n_fit = 0
        self._n_fit_at_fit = 0
        # evaluate at the cold-start cadence again: the calibration in force is known
        # to be off, so its replacement must not wait for the accepted-state cadence
        self._next_eval = self.n_arrived + self.config.evaluate_every
        d = decisions.field_changed(frac)
        self._apply(d)
        return d

    # -------------------------------------------------------------- reading
    @property
    def counters(self) -> EstimatorCounters:
        """Every counter (a snapshot)."""
        return EstimatorCounters(
            arrived=self.n_arrived, used=self.n_used,
            pending=self.n_arrived - self._intake.n_decided,
            outliers=self._intake.n_outliers, disturbed=self._intake.n_disturbed,
            non_finite=self.n_non_finite, out_of_range=self.n_out_of_range,
            bad_accel=self.n_bad_accel, dynamic_accel=self.n_dynamic_accel,
            purged=self.n_purged, evaluations=self.n_evaluations,
            acceptances=self.n_acceptances, changes=self.n_changes, reseeds=self.n_reseeds,
            drift_switches=self._drift.n_switches,
        )

    @property
    def status(self) -> EstimatorStatus:
        """A snapshot of counters and state."""
        c = self.counters
        return EstimatorStatus(
            state=self.state, reason=self.reason, message=self.message,
            samples_received=c.received, samples_used=c.used, outliers=c.outliers,
            disturbed=c.disturbed, non_finite=c.non_finite, out_of_range=c.out_of_range,
            pending=c.pending, evaluations=c.evaluations, acceptances=c.acceptances,
            changes=c.changes, coverage=self.last_coverage, model=self.model,
            drift_mode=self.drift_mode, counters=c,
        )

    @property
    def n_outliers(self) -> int:
        return self._intake.n_outliers

    @property
    def n_disturbed(self) -> int:
        return self._intake.n_disturbed

    @property
    def n_drift_switches(self) -> int:
        return self._drift.n_switches

    @property
    def drift_mode(self) -> drift.DriftMode:
        """The memory mode: the configured one (static) or drift tracking."""
        return self._drift.mode

    @property
    def last_drift_shift(self) -> drift.OffsetShift | None:
        """The offset shift measured at the latest full drift check (None: none)."""
        return self._drift.last_shift

    def information(self) -> np.ndarray:
        """Augmented information matrix (10, 10) in the current normalisation."""
        self._flush()
        return self._info.total(self._intake.n_decided)

    def estimate(self, model: FitModel = FitModel.ELLIPSOID) -> Ellipsoid | None:
        """Least-squares ellipsoid of all samples used so far (None if not one)."""
        self._flush()
        return least_squares_ellipsoid(self._info, self._intake.n_decided, model,
                                       self.config.noise_bias_rounds)

    def covariance(self, model: FitModel = FitModel.ELLIPSOID) -> np.ndarray | None:
        """Covariance (k, k) of the model's coefficients in normalised units."""
        self._flush()
        return coefficient_covariance(self._info, self._intake.n_decided, model)

    def coverage_weights(self) -> np.ndarray:
        """Per-cell sample weights of the coarse coverage grid (for display)."""
        self._flush()
        return self._info.coarse_weights()

    def recent_fit_error(self, cal: Calibration) -> float:
        """Relative RMS of |corrected|/F - 1 of ``cal`` on the recent inlier samples."""
        self._flush()
        return recent_error(cal, self._recent.samples())


__all__ = ["Decision", "EstimatorCounters", "EstimatorStatus", "OnlineCalibrator",
           "fibonacci_directions"]
