"""The online calibrator: recursive least squares on the quadric, gated acceptance.

Data flow for every finite raw sample (raw units, sensor frame):

1. It is gated against the calibration in force (if any): a sample whose
   corrected magnitude is off by more than ``outlier_gate`` is an *outlier*.
2. It waits until ``disturbance_half_window`` later samples have arrived. If more
   than ``disturbance_outlier_fraction`` of the window around it are outliers, the
   field is disturbed (a passing truck) and the sample is held out as well.
3. Otherwise it is *used*: its quadric design row is folded into the information
   matrix Z (augmented normal equations, see :mod:`online.quadric`) with
   exponential forgetting. This is recursive least squares in information form:
   the estimate after any sample is the solution of Z, exact whatever the order
   of folding, so the per-sample path (:meth:`OnlineCalibrator.update`, folding
   blocks of ``block_size``) and the vectorised path (:meth:`update_many`) give
   the same estimate to rounding.
   With forgetting (< 1), Z relaxes towards a prior (stabilised forgetting):
   Z_n = lambda Z_{n-1} + psi psi^T + (1 - lambda) Z_prior, where Z_prior is the
   information of ``prior_weight_samples`` ideal samples on the calibration in
   force. Directions the data do not excite keep the prior instead of winding up.

Every ``evaluate_every`` samples a candidate is fitted and judged. The state
machine (one function decides it: :func:`_decide`):

- COLLECTING: fewer than ``min_samples`` used, or coverage too low for any model;
- CONVERGING: a model is supported but its information is not yet well conditioned
  (or the heading uncertainty is too large);
- REJECTED: the candidate is not an ellipsoid (not positive definite, radius not
  positive) or fits badly (fit error), and no calibration is in force;
- ACCEPTED: a calibration is in force. A later candidate replaces it only when it
  is better on the recent inlier samples (never worse); otherwise the reason is
  recorded and the current one stays.

The model follows the coverage: the full ellipsoid when the sphere is covered,
the horizontal-plane model when the vehicle only turns level, offset only
(sphere) when coverage is low, never an ellipsoid fitted to a strip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from . import accel_moments, drift, plane, quadric
from .config import EstimatorConfig
from .coverage import COARSE_BANDS, COARSE_SECTORS, N_COARSE, CoverageMap, cell_index
from .extraction import calibration_from_ellipsoid, symmetric_sqrt
from .types import (
    Calibration,
    CalibrationError,
    Ellipsoid,
    EstimatorState,
    FitModel,
    FitQuality,
    Reason,
)

_PRIOR_DIRECTIONS = 80
_CHUNK = 1 << 16  # vectorised path: samples per block (stays in cache)
#: Accelerometer samples outside this range of |f| (m/s^2) carry no usable tilt.
_MIN_ACCEL, _MAX_ACCEL = 1e-3, 1e3
STANDARD_GRAVITY = 9.80665  # m/s^2


def _quasi_static(acc: np.ndarray, tolerance: float) -> np.ndarray:
    """True where the specific force (m/s^2) is within ``tolerance`` of |g|."""
    with np.errstate(invalid="ignore", over="ignore"):
        n = np.linalg.norm(acc, axis=1)
        return np.isfinite(n) & (np.abs(n - STANDARD_GRAVITY) <= tolerance)


@dataclass(frozen=True, slots=True)
class Decision:
    """Outcome of one evaluation: the state it leads to, why, and the candidate."""

    state: EstimatorState
    reason: Reason
    message: str
    model: FitModel | None = None
    candidate: Calibration | None = None
    replace_current: bool = False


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


@dataclass(frozen=True, slots=True)
class _Candidate:
    """What an evaluation measured before deciding."""

    samples_used: int
    model: FitModel | None
    coverage: float
    ellipsoid: Ellipsoid | None = None
    not_ellipsoid: str = ""
    condition: float = math.inf
    fit_error: float = math.inf
    heading_uncertainty_deg: float = math.inf
    recent_error: float = math.inf
    current_recent_error: float = math.inf
    tilt_aided: bool = False
    no_excitation: str = ""
    final: bool = False  # the end-of-stream evaluation


def fibonacci_directions(n: int) -> np.ndarray:
    """n nearly uniform unit vectors (N, 3)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


class OnlineCalibrator:
    """Recursive quadric fit with positive-definite, coverage and quality gates.

    Parameters
    ----------
    config : thresholds (see :class:`EstimatorConfig`).
    field_strength : expected |field| F in ``units`` (e.g. uT); None: raw units.
    units : unit of F, recorded in the calibration.
    convention : "symmetric" (default) or "seed" (the paper's K^-1).
    initial : a calibration to start from (warm start); it is in force at once.
    """

    def __init__(
        self,
        config: EstimatorConfig | None = None,
        *,
        field_strength: float | None = None,
        units: str = "uT",
        convention: str = "symmetric",
        initial: Calibration | None = None,
    ) -> None:
        self.config = config or EstimatorConfig()
        if convention not in ("symmetric", "seed"):
            raise ValueError(f"convention must be 'symmetric' or 'seed', got {convention!r}")
        if field_strength is not None and not (
            math.isfinite(field_strength) and field_strength > 0
        ):
            raise ValueError(f"field_strength must be a positive number, got {field_strength!r}")
        self.field_strength = field_strength
        self.units = units if field_strength is not None else "raw"
        self.convention = convention
        cfg = self.config
        self._lam = cfg.forgetting_factor
        # normalisation u = (x - x0) / scale, set by the first sample
        self._x0: np.ndarray | None = None
        self._scale = 1.0
        self._z = np.zeros((quadric.N_AUG, quadric.N_AUG))
        self._z_prior: np.ndarray | None = None
        self._moments = np.zeros((accel_moments.N_MOM, accel_moments.N_MOM))  # accel x mag
        self._prior_set_at = 0
        self._prior_coverage = 0.0  # data coverage of the fit the prior was anchored on
        self._ref_pos = 0  # arrival position the decayed sums refer to
        # samples waiting for their disturbance window
        self._buf: list[tuple[float, float, float, float, float, float]] = []
        self._pend_raw = np.zeros((0, 3))
        self._pend_acc = np.zeros((0, 3))
        self._pend_flag = np.zeros(0, dtype=bool)
        self._hist_flag = np.zeros(0, dtype=bool)
        self._recent = np.zeros((cfg.recent_samples, 3))
        self._recent_acc = np.full((cfg.recent_samples, 3), math.nan)
        self._recent_pos = np.zeros(cfg.recent_samples, dtype=np.int64)
        self._recent_n = 0
        self._recent_i = 0
        self._coverage: CoverageMap | None = None
        # counters
        self.n_arrived = 0
        self.n_decided = 0
        self.n_used = 0
        self._n_fit = 0  # samples in the fit since the last restart
        self._gating = True
        self._gate_ref: tuple[np.ndarray, np.ndarray] | None = None  # cold-start gate
        # coarse cells the calibration in force was fitted on (None: all of them);
        # only samples in these cells are gated: elsewhere a sample is news, not an
        # outlier, since the calibration is an extrapolation there
        self._gate_cells: np.ndarray | None = None
        self._gate_dip: float | None = None  # deg, from the alignment of the calibration
        self.n_outliers = 0
        self.n_disturbed = 0
        self.n_non_finite = 0
        self.n_bad_accel = 0
        self.n_out_of_range = 0
        self.n_dynamic_accel = 0
        self.n_purged = 0  # used samples taken back out at the first acceptance
        self.n_evaluations = 0
        self.n_acceptances = 0
        self._next_eval = cfg.evaluate_every
        self._bad_ema = 0.0  # running fraction of outlier/disturbed samples
        self.n_changes = 0
        self.n_reseeds = 0
        self._last_decision: Decision | None = None
        self._n_fit_at_fit = 0
        # drift tracking (online.drift): the memory mode and its counters
        self._drift = drift.DriftStep(drift.DriftMode.STATIC, 0, 0)
        self.last_drift_shift: drift.OffsetShift | None = None
        self.n_drift_switches = 0
        self._drift_checked_at = -(1 << 62)  # sample position of the latest check
        # Z at the latest check (its position): Z - lambda^k snapshot is the exact
        # information of the samples since, for the cheap pre-test of the drift check
        self._drift_snap: tuple[np.ndarray, int] | None = None
        # state
        self.state = EstimatorState.COLLECTING
        self.reason = Reason.TOO_FEW_SAMPLES
        self.message = "no samples yet"
        self.model: FitModel | None = None
        self.calibration: Calibration | None = None
        self.candidate: Calibration | None = None
        self.last_coverage = 0.0
        if initial is not None:
            self._warm_start(initial)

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
        elif len(self._buf) >= self.config.block_size:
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
        self._decide_pending(final=True)
        return self._evaluate(force=True)

    # -------------------------------------------------------------- reading
    @property
    def status(self) -> EstimatorStatus:
        """A snapshot of counters and state."""
        return EstimatorStatus(
            state=self.state,
            reason=self.reason,
            message=self.message,
            samples_received=self.n_arrived + self.n_non_finite,
            samples_used=self.n_used,
            outliers=self.n_outliers,
            disturbed=self.n_disturbed,
            non_finite=self.n_non_finite,
            out_of_range=self.n_out_of_range,
            pending=self.n_arrived - self.n_decided,
            evaluations=self.n_evaluations,
            acceptances=self.n_acceptances,
            changes=self.n_changes,
            coverage=self.last_coverage,
            model=self.model,
        )

    def information(self) -> np.ndarray:
        """Augmented information matrix (10, 10) in the current normalisation."""
        self._flush()
        return self._total_information()

    def estimate(self, model: FitModel = FitModel.ELLIPSOID) -> Ellipsoid | None:
        """Least-squares ellipsoid of all samples used so far (None if not one)."""
        self._flush()
        if self._x0 is None:
            return None
        try:
            theta, _, _ = quadric.solve(self._fit_information(self._total_information(), model),
                                        model)
        except np.linalg.LinAlgError:
            return None
        e, _ = quadric.ellipsoid_from_theta(theta, self._x0, self._scale)
        return e

    def covariance(self, model: FitModel = FitModel.ELLIPSOID) -> np.ndarray | None:
        """Covariance (k, k) of the model's coefficients in normalised units."""
        self._flush()
        if self._x0 is None:
            return None
        try:
            theta, zff, _ = quadric.solve(self._total_information(), model)
        except np.linalg.LinAlgError:
            return None
        sigma2 = self._residual_variance(theta, zff.shape[0])
        return sigma2 * np.linalg.inv(zff)

    def coverage_weights(self) -> np.ndarray:
        """Per-cell sample weights of the 80-cell coverage grid (for display)."""
        self._flush()
        if self._coverage is None:
            return np.zeros(80)
        return self._coverage.coarse_weights()

    # ------------------------------------------------------------ internals
    def _warm_start(self, cal: Calibration) -> None:
        e = cal.ellipsoid
        self._x0 = e.center.copy()
        self._scale = e.mean_radius
        self._coverage = CoverageMap(self._x0)
        prior = self._prior_information(e)
        self._z = prior.copy()
        if self._lam < 1.0:
            self._z_prior, self._prior_set_at = prior, 0
        self.calibration = cal
        self.model = cal.model
        self.state = EstimatorState.ACCEPTED
        self.reason = Reason.WARM_START
        self.message = "warm start from a stored calibration"

    def _anchor_prior(self, e: Ellipsoid) -> None:
        """Anchor the prior on ``e`` now, at the coverage seen so far."""
        self._z_prior = self._prior_information(e)
        self._prior_coverage = self.last_coverage
        self._prior_set_at = self.n_decided

    def _prior_information(self, e: Ellipsoid) -> np.ndarray:
        w_sqrt = symmetric_sqrt(e.shape)
        pts = e.center + np.linalg.solve(w_sqrt, fibonacci_directions(_PRIOR_DIRECTIONS).T).T
        p = quadric.design((pts - self._x0) / self._scale)
        total = self.config.prior_weight_samples
        if self._lam < 1.0:  # a fraction of the memory, so slow change is still followed
            total = min(total, self.config.prior_memory_fraction / (1.0 - self._lam))
        weight = total / _PRIOR_DIRECTIONS
        return weight * (p.T @ p)

    def _fit_information(self, z: np.ndarray, model: FitModel,
                         theta: np.ndarray | None = None) -> np.ndarray:
        """The information the coefficients are solved from: ``z`` (the total) with
        the noise bias removed (``noise_bias_rounds``), for the full ellipsoid only.

        The restricted models keep ``z``: their residual is systematic, and on a
        level drive the (ill-conditioned) correction moved the tilt-aided plane fit
        by degrees on 2 of 10 seeds."""
        if model is not FitModel.ELLIPSOID:
            return z
        zc, _ = quadric.debiased(z, self._z, self.config.noise_bias_rounds, theta)
        return zc

    def _total_information(self) -> np.ndarray:
        self._decay_to(self.n_decided)
        if self._z_prior is None:
            return self._z
        beta = 1.0 - self._lam ** (self.n_decided - self._prior_set_at)
        return self._z + beta * self._z_prior

    def _decay_to(self, pos: int) -> None:
        if pos > self._ref_pos and self._lam < 1.0:
            self._z *= self._lam ** (pos - self._ref_pos)
            self._moments *= self._lam ** (pos - self._ref_pos)
            if self._coverage is not None:
                self._coverage.decay(self._lam ** (pos - self._ref_pos))
        self._ref_pos = max(self._ref_pos, pos)

    def _flush(self) -> None:
        if self._buf:
            block = np.array(self._buf)
            self._buf.clear()
            self._ingest(block[:, :3], block[:, 3:])

    def _ingest(self, raw: np.ndarray, acc: np.ndarray) -> None:
        """Gate arrived samples (N, 3) and use those whose window is complete."""
        if raw.shape[0] == 0:
            return
        cfg = self.config
        # one full reduction first: the per-row test only when something is off
        if float(np.abs(raw).max()) > cfg.max_abs_raw:
            absurd = np.max(np.abs(raw), axis=1) > cfg.max_abs_raw
        else:
            absurd = np.zeros(raw.shape[0], dtype=bool)
        if self._x0 is None:
            ok = np.nonzero(~absurd)[0]
            if ok.size:
                first = raw[ok[0]]
                self._x0 = first.copy()
                self._scale = float(np.linalg.norm(first)) or 1.0
                self._coverage = CoverageMap(self._x0)
        if self._x0 is not None:
            dev = np.abs(raw - self._x0)
            limit = cfg.max_sample_radius * self._scale
            if float(dev.max()) > limit:
                absurd |= np.max(dev, axis=1) > limit
        n_absurd = int(np.count_nonzero(absurd))
        with np.errstate(over="ignore", invalid="ignore"):
            flags = self._outlier_flags(raw, acc) if self._x0 is not None else absurd.copy()
        if n_absurd:
            # out of range (saturation, a bit flip): gated like an outlier, and part of
            # the disturbance window, but never near the information matrix
            self.n_out_of_range += n_absurd
            flags = flags | absurd
        if self._pend_raw.shape[0] == 0:
            self._pend_raw, self._pend_acc, self._pend_flag = raw, acc, flags
        else:
            self._pend_raw = np.concatenate([self._pend_raw, raw])
            self._pend_acc = np.concatenate([self._pend_acc, acc])
            self._pend_flag = np.concatenate([self._pend_flag, flags])
        self._decide_pending(final=False)

    def _outlier_flags(self, raw: np.ndarray, acc: np.ndarray) -> np.ndarray:
        flags = self._magnitude_flags(raw)
        cal = self.calibration
        if (cal is not None and self._gating and self._gate_dip is not None
                and cal.model is FitModel.ELLIPSOID):
            dip = self._dip_flags(raw, acc, cal, self.config.dip_gate_deg)
            if self._gate_cells is not None and np.any(dip):
                # where the calibration was not fitted it is an extrapolation: a
                # sample there is news unless it is far off (the looser gate)
                cells = cell_index(raw - cal.offset, COARSE_BANDS, COARSE_SECTORS)
                loose = self._dip_flags(
                    raw, acc, cal, self.config.dip_gate_deg * self.config.uncovered_gate_factor)
                dip = np.where(self._gate_cells[cells], dip, loose)
            flags |= dip
        return flags

    def _dip_flags(self, raw: np.ndarray, acc: np.ndarray, cal: Calibration,
                   gate_deg: float) -> np.ndarray:
        """True where the field's dip below the horizontal (from a quasi-static
        accelerometer) is off by more than dip_gate_deg: a disturbance that keeps
        the magnitude (a horizontal field added at the right heading) still turns
        the field out of its dip."""
        static = _quasi_static(acc, self.config.static_accel_tolerance)
        if not np.any(static):
            return np.zeros(raw.shape[0], dtype=bool)
        c = (raw[static] - cal.offset) @ cal.body_matrix.T
        d = -acc[static] / np.linalg.norm(acc[static], axis=1)[:, None]
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.einsum("ij,ij->i", c, d) / np.linalg.norm(c, axis=1)
        dip = np.degrees(np.arcsin(np.clip(s, -1.0, 1.0)))
        out = np.zeros(raw.shape[0], dtype=bool)
        out[static] = ~(np.abs(dip - self._gate_dip) <= gate_deg)
        return out

    def _magnitude_flags(self, raw: np.ndarray) -> np.ndarray:
        cfg = self.config
        cal = self.calibration
        if cal is not None and self._gating:
            gate = cfg.outlier_gate
            if cal.model is FitModel.ELLIPSOID:
                # a full model's residual is the noise: gate at a multiple of it (a
                # restricted model's residual is systematic, so it gets the wide gate)
                gate = self._noise_gate(cal.quality.fit_error)
            w_unit = cal.matrix / cal.field_strength
            flags = _off_shell(raw, cal.offset, w_unit, gate)
            if self._gate_cells is not None and np.any(flags):
                # outside the directions the calibration was fitted on: looser gate
                cells = cell_index(raw - cal.offset, COARSE_BANDS, COARSE_SECTORS)
                loose = _off_shell(raw, cal.offset, w_unit, gate * cfg.uncovered_gate_factor)
                flags = np.where(self._gate_cells[cells], flags, loose)
            return flags
        if cal is None and self._gate_ref is not None:
            return _off_shell(raw, *self._gate_ref, cfg.cold_outlier_gate)
        return np.zeros(raw.shape[0], dtype=bool)

    def _decide_pending(self, *, final: bool) -> None:
        half = self.config.disturbance_half_window
        n_pend = self._pend_flag.shape[0]
        n_ready = n_pend if final else max(n_pend - half, 0)
        if n_ready == 0:
            return
        outlier = self._pend_flag[:n_ready]
        keep_a = 1.0 - 1.0 / self.config.change_window
        if not (np.any(self._pend_flag) or np.any(self._hist_flag)):
            # fast path: no outlier anywhere in the windows, every sample is used
            self._bad_ema *= keep_a**n_ready
            pos = self.n_decided + np.arange(n_ready)
            self._commit(self._pend_raw[:n_ready], self._pend_acc[:n_ready], pos)
        else:
            h = self._hist_flag.shape[0]
            flags = np.concatenate([self._hist_flag, self._pend_flag]).astype(np.int64)
            csum = np.concatenate([[0], np.cumsum(flags)])
            j = np.arange(n_ready) + h
            lo = np.maximum(j - half, 0)
            hi = np.minimum(j + half + 1, flags.shape[0])
            frac = (csum[hi] - csum[lo]) / (hi - lo)
            disturbed = (~outlier) & (frac > self.config.disturbance_outlier_fraction)
            use = ~(outlier | disturbed)
            self.n_outliers += int(np.count_nonzero(outlier))
            self.n_disturbed += int(np.count_nonzero(disturbed))
            wts = keep_a ** np.arange(n_ready - 1, -1, -1, dtype=float)
            self._bad_ema = keep_a**n_ready * self._bad_ema + (1.0 - keep_a) * float(
                wts @ (~use).astype(float)
            )
            pos = self.n_decided + np.nonzero(use)[0]
            self._commit(self._pend_raw[:n_ready][use], self._pend_acc[:n_ready][use], pos)
        self.n_decided += n_ready
        keep = max(half, 0)
        self._hist_flag = np.concatenate([self._hist_flag, outlier])[-keep:] if keep else (
            np.zeros(0, dtype=bool)
        )
        self._pend_raw = self._pend_raw[n_ready:]
        self._pend_acc = self._pend_acc[n_ready:]
        self._pend_flag = self._pend_flag[n_ready:]

    def _commit(self, raw: np.ndarray, acc: np.ndarray, pos: np.ndarray) -> None:
        """Fold used samples (N, 3) at arrival positions ``pos`` into Z."""
        if raw.shape[0] == 0:
            return
        last = int(pos[-1])
        self._decay_to(last)
        u = (raw - self._x0) / self._scale
        w = self._lam ** (last - pos).astype(float) if self._lam < 1.0 else None
        self._z += quadric.information(u, w)
        self._coverage.add(raw, w)
        missing = np.isnan(acc[:, 0])
        if np.all(missing):
            good = None
        else:
            good = np.all(np.isfinite(acc), axis=1) & np.all(np.abs(acc) < _MAX_ACCEL, axis=1)
            norm = np.linalg.norm(np.where(good[:, None], acc, 1.0), axis=1)
            good &= (norm > _MIN_ACCEL) & (norm < _MAX_ACCEL)
            self.n_bad_accel += int(np.count_nonzero(~good & ~missing))
            # only a quasi-static specific force is the gravity direction
            static = np.abs(norm - STANDARD_GRAVITY) <= self.config.static_accel_tolerance
            self.n_dynamic_accel += int(np.count_nonzero(good & ~static))
            good &= static
        if good is not None and np.any(good):
            r = accel_moments.rows(u[good], acc[good])
            if w is None:
                self._moments += r.T @ r
            else:
                self._moments += r.T @ (r * w[good][:, None])
        self.n_used += raw.shape[0]
        self._n_fit += raw.shape[0]
        self._remember(raw, acc, pos)

    def _reseed(self) -> bool:
        """Cold start with a bad fit: robust refit of the recent samples, restart Z from it.

        Trimmed least squares (ellipsoid, else sphere; samples beyond 3 x the
        median residual dropped, four rounds) on the recent used samples; the
        inliers become the new information and later samples are gated against
        the robust fit.
        Returns False when no robust fit was found.
        """
        pts = self._recent_samples().copy()
        if pts.shape[0] < self.config.min_samples // 2:
            return False
        keep = np.ones(pts.shape[0], dtype=bool)
        e = None
        for _ in range(4):
            u = (pts[keep] - self._x0) / self._scale
            p = quadric.design(u)
            e = None
            for model in (FitModel.ELLIPSOID, FitModel.SPHERE):
                try:
                    theta, _, _ = quadric.solve(p.T @ p, model)
                except np.linalg.LinAlgError:
                    continue
                e, _ = quadric.ellipsoid_from_theta(theta, self._x0, self._scale)
                if e is not None:
                    break
            if e is None:
                return False
            w = symmetric_sqrt(e.shape)
            res = np.abs(np.linalg.norm((pts - e.center) @ w.T, axis=1) - 1.0)
            keep = res <= max(3.0 * float(np.median(res[keep])), 0.01)
        n_keep = np.count_nonzero(keep)
        if e is None or n_keep < max(self.config.min_samples // 2, pts.shape[0] // 2):
            return False
        if float(np.sqrt(np.mean(res[keep] ** 2))) > self.config.max_fit_error:
            return False  # not a shell even without the outliers (a stationary sensor)
        inl = pts[keep]
        u = (inl - self._x0) / self._scale
        p = quadric.design(u)
        self._z = p.T @ p
        self._drift_snap = None
        self._moments = np.zeros_like(self._moments)
        self._coverage = CoverageMap(e.center)
        self._coverage.add(inl)
        self._n_fit = inl.shape[0]
        self._recent_n = self._recent_i = 0
        self._remember(inl)
        self._gate_ref = (e.center.copy(), symmetric_sqrt(e.shape))
        self.n_reseeds += 1
        return True

    def _remember(self, raw: np.ndarray, acc: np.ndarray | None = None,
                  pos: np.ndarray | None = None) -> None:
        cap = self._recent.shape[0]
        raw = raw[-cap:]
        n = raw.shape[0]
        idx = (self._recent_i + np.arange(n)) % cap
        self._recent[idx] = raw
        self._recent_acc[idx] = math.nan if acc is None else acc[-cap:]
        self._recent_pos[idx] = -1 if pos is None else pos[-cap:]
        self._recent_i = (self._recent_i + n) % cap
        self._recent_n = min(self._recent_n + n, cap)

    def _purge_recent_outliers(self) -> int:
        """At the first acceptance, take the recent samples the new calibration gates
        out (spikes that came before anything could be gated) back out of the
        information: exact in information form. Returns how many were removed.

        These samples were part of the fit, so the calibration is no extrapolation
        for them and the fit error is inflated by the spikes themselves: the gate
        is ``outlier_sigmas`` times a robust residual scale (median absolute
        residual), without the looser gate of uncovered cells. After a purge the
        next evaluation comes early, so a fit without the spikes can replace the
        one that had them."""
        n = self._recent_n
        pos = self._recent_pos[:n]
        flags = self._purge_flags(self._recent[:n]) & (pos >= 0)
        if not np.any(flags):
            return 0
        self._next_eval = min(self._next_eval, self.n_arrived + self.config.evaluate_every)
        raw, acc, p = self._recent[:n][flags], self._recent_acc[:n][flags], pos[flags]
        u = (raw - self._x0) / self._scale
        w = self._lam ** (self._ref_pos - p).astype(float)
        self._z -= quadric.information(u, w)
        self._coverage.add(raw, -w)
        good = np.all(np.isfinite(acc), axis=1)
        if np.any(good):
            r = accel_moments.rows(u[good], acc[good])
            self._moments -= r.T @ (r * w[good][:, None])
        keep = ~flags
        k = int(np.count_nonzero(flags))
        self._recent[: n - k] = self._recent[:n][keep]
        self._recent_acc[: n - k] = self._recent_acc[:n][keep]
        self._recent_pos[: n - k] = pos[keep]
        self._recent_n = n - k
        self._recent_i = self._recent_n % self._recent.shape[0]
        self.n_used -= k
        self._n_fit -= k
        self.n_outliers += k
        self.n_purged += k
        self._drift_snap = None
        return k

    def _purge_flags(self, raw: np.ndarray) -> np.ndarray:
        """Outliers among samples the calibration in force was fitted on (see the purge)."""
        cfg = self.config
        cal = self.calibration
        if cal is None or raw.shape[0] == 0:
            return np.zeros(raw.shape[0], dtype=bool)
        c = (raw - cal.offset) @ (cal.matrix / cal.field_strength).T
        res = np.abs(np.linalg.norm(c, axis=1) - 1.0)
        gate = cfg.outlier_gate
        if cal.model is FitModel.ELLIPSOID:
            gate = self._noise_gate(drift.MEDIAN_ABS_TO_SIGMA * float(np.median(res)))
        return res > gate

    def _noise_gate(self, sigma: float) -> float:
        """Outlier gate (relative |field| residual) of a full ellipsoid model whose
        residual noise is ``sigma``: outlier_sigmas of it, within [outlier_gate_min,
        outlier_gate]."""
        cfg = self.config
        return min(max(cfg.outlier_sigmas * sigma, cfg.outlier_gate_min), cfg.outlier_gate)

    def _recent_samples(self) -> np.ndarray:
        return self._recent[: self._recent_n]

    def _residual_variance(self, theta: np.ndarray, k: int) -> float:
        v = np.append(theta, 1.0)
        cost = float(v @ self._z @ v)
        n_eff = float(self._z[8, 8])
        return max(cost, 0.0) / max(n_eff - k, 1.0)

    # ------------------------------------------------------------ evaluation
    def _evaluate(self, *, force: bool = False) -> Decision:
        cfg = self.config
        every = cfg.evaluate_every
        n_eff = self._n_fit if self._lam >= 1.0 else min(self._n_fit, 1.0 / (1.0 - self._lam))
        if self.calibration is not None:
            # fit again once the effective sample count grew by evaluate_growth,
            # within [evaluate_every, evaluate_every_accepted] samples from now
            every = int(min(max(cfg.evaluate_growth * n_eff, cfg.evaluate_every),
                            cfg.evaluate_every_accepted))
        self._next_eval = self.n_arrived + every
        self.n_evaluations += 1
        if self.calibration is not None and self._bad_ema > cfg.change_outlier_fraction:
            return self._restart_fit()
        if self._gate_ref is not None and self._bad_ema > cfg.change_outlier_fraction:
            self._gate_ref = None  # the cold-start gate disagrees with the data: drop it
            self._bad_ema = 0.0
        grew = self._n_fit - self._n_fit_at_fit >= cfg.evaluate_growth * n_eff
        # drift checks go with the candidate fits (evaluate_growth), and at least
        # every drift_check_every samples: cheap on long static runs
        drift_note = self._check_drift(cfg.recent_samples if grew else cfg.drift_check_every)
        if drift_note:
            self._next_eval = self.n_arrived + cfg.evaluate_every
            self._last_decision = None  # the memory changed: fit again now
        if (self.calibration is not None and self._last_decision is not None and not force
                and not grew):
            return self._last_decision
        self._n_fit_at_fit = self._n_fit
        cand, candidate = self._best_candidate()
        if candidate is not None and self.calibration is not None:
            recent = self._recent_samples()
            cand = replace(
                cand,
                recent_error=_recent_error(candidate, recent),
                current_recent_error=_recent_error(self.calibration, recent),
                final=force,
            )
        decision = _decide(self.config, cand, self.calibration, candidate)
        if (
            decision.reason is Reason.FIT_ERROR_TOO_HIGH
            and self.calibration is None
            and self._gate_ref is None
            and self._reseed()
        ):
            decision = replace(
                decision, message=decision.message + "; re-seeded from the recent samples "
                "with a robust fit, outliers are now gated"
            )
        self._apply(decision)
        if drift_note:
            self.message = f"{self.message}; {drift_note}"
        self._last_decision = decision
        return decision

    # ------------------------------------------------------------ drift
    def _drift_memory(self) -> float | None:
        """The drift-tracking memory (samples), None when tracking does not apply."""
        m = self.config.drift_memory_samples
        configured = self.config.forgetting_factor
        if m <= 0 or (configured < 1.0 and 1.0 / (1.0 - configured) <= m):
            return None
        return m

    def _check_drift(self, gap: int) -> str:
        """One step of the drift state machine (online.drift), if the latest check is
        ``gap`` samples old; the reason of a switch (empty: none)."""
        cfg = self.config
        memory = self._drift_memory()
        cal = self.calibration
        if (memory is None or cal is None or not self._gating
                or cal.model is not FitModel.ELLIPSOID):
            self._drift = replace(self._drift, hits=0, last_hit=None)
            return ""
        if self.n_decided - self._drift_checked_at < max(gap, cfg.recent_samples):
            return ""  # never the same recent samples twice
        self._drift_checked_at = self.n_decided
        self._flush()
        self._decay_to(self.n_decided)
        quiet = self._drift.mode is drift.DriftMode.STATIC and self._drift.hits == 0
        moved = self._moved_since_snapshot(cal) if quiet else None  # used only when quiet
        self._drift_snap = (self._z.copy(), self.n_decided)
        if quiet and moved is not None and moved <= cfg.drift_min_offset:
            # pre-test: the samples since the latest check, fitted with the shape of
            # the calibration in force, put the centre within drift_min_offset of it:
            # no drift to see (the full check below costs 5x more)
            self.last_drift_shift = None
            return ""
        recent = self._recent_samples()
        cells = cell_index(recent - cal.offset, COARSE_BANDS, COARSE_SECTORS)
        if self._gate_cells is not None:
            # only where the calibration was fitted: elsewhere it is an extrapolation
            # and the recent samples disagree with it without any drift
            fitted = self._gate_cells[cells]
            recent, cells = recent[fitted], cells[fitted]
        covered = np.count_nonzero(np.bincount(cells, minlength=N_COARSE)) / N_COARSE
        if covered < cfg.drift_min_coverage:
            shift = None  # too few directions to tell drift (level driving): no regression
        else:
            shift = drift.offset_shift(recent, cal.offset, cal.matrix / cal.field_strength, cells)
        self.last_drift_shift = shift
        seen = drift.is_drift(shift, cfg.drift_min_offset, cfg.drift_sigmas,
                              cfg.drift_min_coverage, cfg.drift_misfit_factor)
        step = drift.next_mode(
            self._drift, seen, self.n_decided, confirmations=cfg.drift_confirmations,
            spacing=cfg.recent_samples,
            min_cosine=cfg.drift_min_agreement,
            quiet_samples=cfg.drift_quiet_memories * memory, shift=shift,
        )
        switch = step.mode is not self._drift.mode
        self._drift = step
        if switch:
            self._set_memory(step.mode, memory)
        return step.reason

    def _moved_since_snapshot(self, cal: Calibration) -> float | None:
        """|centre shift| / mean radius of the samples since the latest drift check,
        fitted with the shape of ``cal``; None when it cannot be told."""
        if self._drift_snap is None:
            return None
        snap, pos = self._drift_snap
        z_win = self._z - self._lam ** (self.n_decided - pos) * snap
        theta = quadric.ellipsoid_to_theta(cal.ellipsoid, self._x0, self._scale)
        fixed = theta.copy()
        fixed[5:] = 0.0  # offset-only fit with the calibration's shape
        try:
            t_win, _, _ = quadric.solve(z_win, FitModel.SPHERE, fixed=fixed)
        except np.linalg.LinAlgError:
            return None
        e_win, _ = quadric.ellipsoid_from_theta(t_win, self._x0, self._scale)
        if e_win is None:
            return None
        w = cal.matrix / cal.field_strength  # unit field: the shift in units of F
        return float(np.linalg.norm(w @ (e_win.center - cal.ellipsoid.center)))

    @property
    def drift_mode(self) -> drift.DriftMode:
        """The memory mode: the configured one (static) or drift tracking."""
        return self._drift.mode

    def _set_memory(self, mode: drift.DriftMode, memory: float) -> None:
        """Switch the forgetting between the configured one and the drift memory."""
        self._decay_to(self.n_decided)
        self._drift_snap = None
        self.n_drift_switches += 1
        if mode is drift.DriftMode.TRACKING:
            # what is known so far counts as one memory: the old offset fades now
            keep = min(1.0, memory / max(float(self._z[8, 8]), 1.0))
            self._z *= keep
            self._moments *= keep
            self._coverage.decay(keep)
            self._lam = 1.0 - 1.0 / memory
            cal = self.calibration
            if cal is not None and self.config.prior_weight_samples > 0:
                self._anchor_prior(cal.ellipsoid)
        else:
            if self._z_prior is not None:
                # the prior's accumulated part stays, as constant pseudo-samples
                self._z = self._z + (1.0 - self._lam ** (self.n_decided - self._prior_set_at)) * (
                    self._z_prior)
            self._lam = self.config.forgetting_factor
            self._z_prior = None if self._lam >= 1.0 else self._prior_information(
                self.calibration.ellipsoid)
            self._prior_set_at = self.n_decided

    def _covered_cells(self, center: np.ndarray) -> np.ndarray | None:
        """Coarse cells holding data about ``center`` (None when all are covered)."""
        if self._coverage is None:
            return None
        cov = CoverageMap(center)
        means, w = self._coverage.means()
        cov.add(means, w)
        cells = cov.coarse_weights() >= self.config.min_cell_samples
        return None if np.all(cells) else cells

    def _restart_fit(self) -> Decision:
        """Persistent residuals under the calibration in force: fit again from scratch.

        The calibration in force stays (and keeps being used for output) until a
        new candidate beats it on the new data; gating is off until then.
        """
        frac = self._bad_ema
        self.n_changes += 1
        if self.drift_mode is drift.DriftMode.TRACKING:
            self._lam = self.config.forgetting_factor
        self._drift = drift.DriftStep(drift.DriftMode.STATIC, 0, self.n_decided)
        self._drift_snap = None
        self._z = np.zeros_like(self._z)
        self._moments = np.zeros_like(self._moments)
        self._z_prior = None
        self._prior_coverage = 0.0
        self._coverage = CoverageMap(self._x0)
        self._recent_n = self._recent_i = 0
        self._bad_ema = 0.0
        self._gating = False
        self._n_fit = 0
        self._n_fit_at_fit = 0
        # evaluate at the cold-start cadence again: the calibration in force is known
        # to be off, so its replacement must not wait for the accepted-state cadence
        self._next_eval = self.n_arrived + self.config.evaluate_every
        d = Decision(
            EstimatorState.ACCEPTED, Reason.FIELD_CHANGED,
            f"{100 * frac:.0f} % of recent samples disagree with the calibration in force: "
            "the field model changed, recalibrating (the current calibration stays until a "
            "better one is accepted)",
        )
        self._apply(d)
        return d

    def _best_candidate(self) -> tuple[_Candidate, Calibration | None]:
        """Fit the models the coverage allows, richest first; the first that passes wins.

        When none passes, the richest model's figures are returned, so its
        reason is the one reported.
        """
        cfg = self.config
        if self._n_fit < cfg.min_samples or self._x0 is None:
            return _Candidate(self._n_fit, None, self.last_coverage), None
        self._renormalise()
        coverage = self._coverage.coverage(cfg.min_cell_samples)
        self.last_coverage = coverage
        first: tuple[_Candidate, Calibration | None] | None = None
        full_fit_error: float | None = None
        for model in self._allowed_models(coverage):
            cand = self._measure(model, coverage, full_fit_error)
            if model is FitModel.ELLIPSOID and cand.ellipsoid is not None:
                full_fit_error = cand.fit_error
            cal = self._make_candidate(cand)
            if _decide(cfg, cand, None, cal).replace_current:
                return cand, cal
            if first is None:
                first = (cand, cal)
        return first if first is not None else (_Candidate(self._n_fit, None, coverage), None)

    def _measure(
        self, model: FitModel, coverage: float, full_fit_error: float | None
    ) -> _Candidate:
        """Fit one model to the information and measure its gate figures."""
        cfg = self.config
        z = self._total_information()
        if model is FitModel.PLANE:
            n, su, s2 = quadric.moments(self._z)
            z_spread = math.sqrt(max(s2[2, 2] / n - (su[2] / n) ** 2, 0.0))
            if z_spread < cfg.min_plane_z_spread:
                return _Candidate(
                    self._n_fit, model, coverage, condition=math.inf,
                    no_excitation=f"vertical excitation {100 * z_spread:.2f} % of the field < "
                    f"{100 * cfg.min_plane_z_spread:.2f} % (the vehicle never tilts, so the z "
                    "offset is not observable)",
                )
        try:
            # zff, the information: condition and uncertainty
            theta, zff, _ = quadric.solve(z, model)
        except np.linalg.LinAlgError:
            return _Candidate(self._n_fit, model, coverage, condition=math.inf)
        zc = self._fit_information(z, model, theta)
        if zc is not z:
            try:
                theta, _, _ = quadric.solve(zc, model)  # the coefficients: noise bias removed
            except np.linalg.LinAlgError:
                zc = z
        e, why = quadric.ellipsoid_from_theta(theta, self._x0, self._scale)
        if e is None:
            return _Candidate(self._n_fit, model, coverage, not_ellipsoid=why)
        tilt_aided = False
        if model is FitModel.PLANE and self._moments[accel_moments.I_ONE, accel_moments.I_ONE] >= (
            cfg.min_samples
        ):
            aided = plane.tilt_aided_theta(zc, self._moments, theta)
            e_aided = None
            if aided is not None:
                e_aided, _ = quadric.ellipsoid_from_theta(aided, self._x0, self._scale)
            if e_aided is not None:
                theta, e, tilt_aided = aided, e_aided, True
        d = 1.0 / np.sqrt(np.diag(zff))
        eig = np.linalg.eigvalsh(zff * d[:, None] * d[None, :])
        condition = float(eig[-1] / eig[0]) if eig[0] > 0 else math.inf
        sigma2 = self._residual_variance(theta, zff.shape[0])
        a, b, c = quadric.theta_to_quadric(theta)
        cu = -np.linalg.solve(a, b)
        rho2 = float(cu @ a @ cu - c)
        fit_error = math.sqrt(sigma2) / (2.0 * rho2)
        unc = self._heading_uncertainty(theta, zff, sigma2, model)
        if model is not FitModel.ELLIPSOID:
            # what the restricted model cannot explain (beyond the full model's
            # residual, i.e. the noise) turns into heading error of about the same
            # size in radians
            floor = 0.0 if full_fit_error is None else full_fit_error
            model_error = math.sqrt(max(fit_error * fit_error - floor * floor, 0.0))
            unc = math.hypot(unc, cfg.restricted_model_error_factor * math.degrees(model_error))
        return _Candidate(
            self._n_fit, model, coverage, ellipsoid=e, condition=condition,
            fit_error=fit_error, heading_uncertainty_deg=unc, tilt_aided=tilt_aided,
        )

    def _allowed_models(self, coverage: float) -> list[FitModel]:
        """Models the coverage supports, richest first."""
        cfg = self.config
        models = []
        if coverage >= cfg.min_coverage_ellipsoid or self._z_prior is not None:
            models.append(FitModel.ELLIPSOID)
        if (
            self._coverage.azimuth_coverage(cfg.min_cell_samples) >= cfg.min_azimuth_coverage
            and self._level_turns()
        ):
            models.append(FitModel.PLANE)
        if coverage >= cfg.min_coverage_sphere:
            models.append(FitModel.SPHERE)
        return models

    def _level_turns(self) -> bool:
        """The samples lie near a plane normal to body z (the vehicle turns level).

        From the second moments of the used samples, so it does not depend on a
        centre estimate: the smallest standard deviation of the raw samples is at
        most ``max_plane_flatness`` of the largest, along a direction within
        ``max_plane_normal_tilt_deg`` of body z.
        """
        n, su, s2 = quadric.moments(self._z)
        if n <= 0:
            return False
        mean = su / n
        w, v = np.linalg.eigh(s2 / n - np.outer(mean, mean))
        if not w[-1] > 0:
            return False
        flat = math.sqrt(max(w[0], 0.0) / w[-1])
        tilt = math.degrees(math.acos(min(1.0, abs(float(v[2, 0])))))
        return flat <= self.config.max_plane_flatness and (
            tilt <= self.config.max_plane_normal_tilt_deg)

    def _renormalise(self) -> None:
        """Move the normalisation to the current centre and radius when they drifted."""
        z = self._total_information()
        e = None
        try:
            theta, _, _ = quadric.solve(z, FitModel.SPHERE)
            e, _ = quadric.ellipsoid_from_theta(theta, self._x0, self._scale)
        except np.linalg.LinAlgError:
            pass
        if e is None:
            return
        x0_new, s_new = e.center, e.mean_radius
        if (
            np.linalg.norm(x0_new - self._x0) < 0.25 * self._scale
            and 0.67 < s_new / self._scale < 1.5
        ):
            return
        lmat = quadric.renormalisation(self._x0, self._scale, x0_new, s_new)
        self._z = quadric.transform_information(self._z, lmat)
        pm = np.linalg.inv(accel_moments.renormalisation(self._x0, self._scale, x0_new, s_new))
        self._moments = pm @ self._moments @ pm.T
        if self._z_prior is not None:
            self._z_prior = quadric.transform_information(self._z_prior, lmat)
        if self._drift_snap is not None:
            self._drift_snap = (quadric.transform_information(self._drift_snap[0], lmat),
                                self._drift_snap[1])
        self._x0, self._scale = x0_new.copy(), float(s_new)
        self._coverage.recenter(self._x0)

    def _heading_uncertainty(
        self, theta: np.ndarray, zff: np.ndarray, sigma2: float, model: FitModel
    ) -> float:
        """1-sigma heading error (deg) left by the fit's coefficient uncertainty.

        Linear propagation along the principal axes of the coefficient covariance
        (one-sigma steps), evaluated for a level vehicle at 12 headings in a field
        of the configured reference inclination.
        """
        cov = sigma2 * np.linalg.inv(zff)
        w, v = np.linalg.eigh(0.5 * (cov + cov.T))
        steps = quadric.subspace(model) @ (v * np.sqrt(np.clip(w, 0.0, None)))
        maps = _unit_maps(np.vstack([theta, theta + steps.T]))
        if maps is None:
            return math.inf
        centres, ws = maps
        inc = math.radians(self.config.reference_inclination_deg)
        psi = np.linspace(0.0, 2 * math.pi, 12, endpoint=False)
        c = np.column_stack(
            [math.cos(inc) * np.cos(psi), -math.cos(inc) * np.sin(psi), np.full(12, math.sin(inc))]
        )
        pts = centres[0] + np.linalg.solve(ws[0], c.T).T
        cp = np.einsum("kij,knj->kni", ws[1:], pts[None, :, :] - centres[1:, None, :])
        d = np.arctan2(-cp[..., 1], cp[..., 0]) - psi
        d = (d + math.pi) % (2 * math.pi) - math.pi
        return float(math.degrees(math.sqrt(np.mean(np.sum(d * d, axis=0)))))

    def _make_candidate(self, cand: _Candidate) -> Calibration | None:
        if cand.ellipsoid is None:
            return None
        quality = FitQuality(
            samples=int(cand.samples_used),
            coverage=float(cand.coverage),
            fit_error=float(cand.fit_error),
            condition=float(cand.condition),
            positive_definite=True,
        )
        try:
            cal = calibration_from_ellipsoid(
                cand.ellipsoid, quality, field_strength=self.field_strength,
                units=self.units, convention=self.convention, model=cand.model,
                heading_uncertainty_deg=cand.heading_uncertainty_deg,
            )
        except CalibrationError:
            return None
        extra: dict = {}
        if cand.model is FitModel.PLANE:
            extra["plane_z_row"] = "accelerometer" if cand.tilt_aided else "nominal"
        cal = self._with_alignment(cal, extra)
        return replace(cal, extra={**cal.extra, **extra})

    def _with_alignment(self, cal: Calibration, extra: dict) -> Calibration:
        """Estimate the magnetometer-to-accelerometer rotation (when there is accel data)."""
        cfg = self.config
        n_acc = float(self._moments[accel_moments.I_ONE, accel_moments.I_ONE])
        if cfg.alignment_prior_deg <= 0 or n_acc < cfg.min_samples:
            return cal
        w = cal.matrix / cal.field_strength * self._scale  # unit field, normalised u
        k = cal.matrix / cal.field_strength @ (cal.offset - self._x0)
        al = accel_moments.alignment(self._moments, w, k, prior_sigma_deg=cfg.alignment_prior_deg)
        if al is None:
            return cal
        angle = float(np.linalg.norm(al.rotvec_deg))
        info = {"rotation_deg": list(al.rotvec_deg), "sigma_deg": list(al.sigma_deg),
                "samples": int(al.samples), "dip_deg": al.dip_deg,
                "source": "accelerometer (constant vertical field)"}
        if angle > cfg.max_misalignment_deg:
            info["refused"] = (f"misalignment {angle:.1f} deg > {cfg.max_misalignment_deg:.1f} "
                               "deg: check the mount setting")
            extra["alignment"] = info
            return cal
        extra["alignment"] = info
        # tilt error of the alignment turns into heading error ~ tan(inclination)
        tilt_sigma = math.hypot(al.sigma_deg[0], al.sigma_deg[1]) / math.sqrt(2.0)
        tan_inc = math.tan(math.radians(cfg.reference_inclination_deg))
        unc = cal.heading_uncertainty_deg
        if unc is not None:
            unc = math.hypot(unc, tilt_sigma * tan_inc)
        return replace(cal, alignment=al.matrix, heading_uncertainty_deg=unc)

    def _apply(self, d: Decision) -> None:
        self.candidate = d.candidate
        if d.replace_current and d.candidate is not None:
            first = self.calibration is None or not self._gating
            self.calibration = d.candidate
            self.model = d.model
            self.n_acceptances += 1
            self._gating = True
            self._gate_cells = self._covered_cells(d.candidate.offset)
            al = d.candidate.extra.get("alignment") if d.candidate.alignment is not None else None
            self._gate_dip = None if al is None else float(al["dip_deg"])
            if first:
                self._purge_recent_outliers()
            if (
                self._lam < 1.0 and self.config.prior_weight_samples > 0
                and self.last_coverage >= self.config.min_coverage_ellipsoid
                and self.last_coverage >= self._prior_coverage
            ):
                # re-anchor the prior only on a calibration the data alone support;
                # anchoring on fits that lean on the prior would let it random-walk
                self._anchor_prior(d.candidate.ellipsoid)
        message = d.message
        if self.calibration is not None:
            self.state = EstimatorState.ACCEPTED
            if not d.replace_current and d.reason not in (
                Reason.KEPT_CURRENT, Reason.FIELD_CHANGED, Reason.WARM_START
            ):
                message = f"kept current {self.calibration.model.value} calibration; " + (
                    f"candidate: {message}"
                )
        else:
            self.state = d.state
        self.reason, self.message = d.reason, message

    def recent_fit_error(self, cal: Calibration) -> float:
        """Relative RMS of |corrected|/F - 1 of ``cal`` on the recent inlier samples."""
        self._flush()
        return _recent_error(cal, self._recent_samples())


def _unit_maps(thetas: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Centres (K, 3) and W (K, 3, 3), normalised units, |W (u - c)| = 1 on each quadric.

    None when any of the K quadrics is not an ellipsoid.
    """
    d = thetas
    k = d.shape[0]
    a = np.empty((k, 3, 3))
    a[:, 0, 0], a[:, 1, 1] = 1.0 + d[:, 0], 1.0 + d[:, 1]
    a[:, 2, 2] = 1.0 - d[:, 0] - d[:, 1]
    a[:, 0, 1] = a[:, 1, 0] = d[:, 2]
    a[:, 0, 2] = a[:, 2, 0] = d[:, 3]
    a[:, 1, 2] = a[:, 2, 1] = d[:, 4]
    w, v = np.linalg.eigh(a)
    if not np.all(w > 0):
        return None
    cu = -np.linalg.solve(a, d[:, 5:8, None])[..., 0]
    rho2 = np.einsum("ki,kij,kj->k", cu, a, cu) - d[:, 8]
    if not np.all(rho2 > 0):
        return None
    ws = np.einsum("kij,kj,klj->kil", v, np.sqrt(w / rho2[:, None]), v)
    return cu, ws


def _off_shell(raw: np.ndarray, offset: np.ndarray, w_unit: np.ndarray, gate: float) -> np.ndarray:
    """True where | |w_unit (raw - offset)| - 1 | > gate (compared squared, no sqrt)."""
    c = (raw - offset) @ w_unit.T
    m2 = np.einsum("ij,ij->i", c, c)
    return (m2 > (1.0 + gate) ** 2) | (m2 < (1.0 - gate) ** 2)


def _recent_error(cal: Calibration, raw: np.ndarray) -> float:
    if raw.shape[0] == 0:
        return math.inf
    mag = np.linalg.norm(cal.apply(raw), axis=1) / cal.field_strength
    return float(np.sqrt(np.mean((mag - 1.0) ** 2)))


def _decide(
    cfg: EstimatorConfig,
    cand: _Candidate,
    current: Calibration | None,
    calibration: Calibration | None,
) -> Decision:
    """The one transition function: candidate figures -> state, reason, message."""
    if cand.samples_used < cfg.min_samples:
        return Decision(
            EstimatorState.COLLECTING, Reason.TOO_FEW_SAMPLES,
            f"samples {cand.samples_used} < {cfg.min_samples}",
        )
    if cand.model is None:
        return Decision(
            EstimatorState.COLLECTING, Reason.LOW_COVERAGE,
            f"coverage {100 * cand.coverage:.0f} % < {100 * cfg.min_coverage_sphere:.0f} %"
            " (no model is supported yet: turn the sensor through more directions)",
        )
    model = cand.model
    if cand.not_ellipsoid:
        reason = (
            Reason.RADIUS_NOT_POSITIVE if cand.not_ellipsoid.startswith("radius")
            else Reason.NOT_POSITIVE_DEFINITE
        )
        return Decision(EstimatorState.REJECTED, reason, f"{model.value} fit {cand.not_ellipsoid}",
                        model)
    if cand.no_excitation:
        return Decision(
            EstimatorState.CONVERGING, Reason.ILL_CONDITIONED,
            f"{model.value} fit: {cand.no_excitation}", model,
        )
    if cand.ellipsoid is None or calibration is None:
        return Decision(
            EstimatorState.CONVERGING, Reason.ILL_CONDITIONED,
            f"{model.value} fit: information is singular (the data do not excite it)", model,
        )
    if not cand.condition <= cfg.max_condition:
        return Decision(
            EstimatorState.CONVERGING, Reason.ILL_CONDITIONED,
            f"{model.value} fit: condition {cand.condition:.3g} > {cfg.max_condition:.3g}",
            model, calibration,
        )
    if not cand.fit_error <= cfg.max_fit_error:
        return Decision(
            EstimatorState.REJECTED, Reason.FIT_ERROR_TOO_HIGH,
            f"{model.value} fit error {100 * cand.fit_error:.2f} % > "
            f"{100 * cfg.max_fit_error:.2f} %",
            model, calibration,
        )
    if not cand.heading_uncertainty_deg <= cfg.max_heading_uncertainty_deg:
        return Decision(
            EstimatorState.CONVERGING, Reason.ILL_CONDITIONED,
            f"{model.value} fit: heading uncertainty {cand.heading_uncertainty_deg:.2f} deg > "
            f"{cfg.max_heading_uncertainty_deg:.2f} deg",
            model, calibration,
        )
    return _never_worse(cfg, model, current, calibration, cand)


def _never_worse(
    cfg: EstimatorConfig,
    model: FitModel,
    current: Calibration | None,
    candidate: Calibration,
    cand: _Candidate,
) -> Decision:
    """Replace the calibration in force only by one that is better on recent data."""
    if current is None:
        return Decision(
            EstimatorState.ACCEPTED, Reason.ACCEPTED,
            f"accepted {model.value} fit: coverage {100 * cand.coverage:.0f} %, fit error "
            f"{100 * cand.fit_error:.2f} %, heading uncertainty "
            f"{cand.heading_uncertainty_deg:.2f} deg",
            model, candidate, replace_current=True,
        )
    e_new, e_cur = cand.recent_error, cand.current_recent_error
    unc_cur = current.heading_uncertainty_deg
    unc_cur = math.inf if unc_cur is None else unc_cur
    unc_new = candidate.heading_uncertainty_deg
    unc_new = math.inf if unc_new is None else unc_new
    fits_better = e_new < e_cur * (1.0 - cfg.min_improvement)
    no_worse = e_new <= e_cur * (1.0 + cfg.min_improvement)
    # hysteresis against a trickle of replacements; at the end of a log (final)
    # the fit of all the data wins whenever it is no worse
    margin = 0.0 if cand.final else cfg.min_uncertainty_improvement
    more_certain = unc_new < unc_cur * (1.0 - margin) or (cand.final and unc_new <= unc_cur)
    if fits_better or (no_worse and more_certain):
        return Decision(
            EstimatorState.ACCEPTED, Reason.ACCEPTED,
            f"replaced: recent fit error {100 * e_new:.2f} % vs {100 * e_cur:.2f} %, heading "
            f"uncertainty {unc_new:.2f} vs {unc_cur:.2f} deg",
            model, candidate, replace_current=True,
        )
    return Decision(
        EstimatorState.ACCEPTED, Reason.KEPT_CURRENT,
        f"kept current: candidate recent fit error {100 * e_new:.2f} % vs {100 * e_cur:.2f} %, "
        f"heading uncertainty {unc_new:.2f} vs {unc_cur:.2f} deg",
        model, candidate,
    )


__all__ = ["Decision", "EstimatorStatus", "OnlineCalibrator", "fibonacci_directions"]
