"""Estimator configuration: every threshold is a named, documented value.

Units are in the names or the comments. Values are validated on construction;
an impossible value raises ``ConfigError`` naming the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message names the key."""


@dataclass(frozen=True, slots=True)
class EstimatorConfig:
    """Settings of :class:`online.estimator.OnlineCalibrator`.

    Sample counts are in samples (at 50 Hz, 50 samples = 1 s).
    """

    #: Exponential forgetting factor per sample, in (0, 1]; 1.0 = no forgetting.
    #: 0.9999 remembers about 10 000 samples (200 s at 50 Hz).
    forgetting_factor: float = 1.0
    #: Weight of the prior (the calibration in force) in sample equivalents. With
    #: forgetting, directions the data do not excite relax to this prior instead of
    #: winding up. 0 disables the prior.
    prior_weight_samples: float = 2000.0
    #: ... but never more than this fraction of the memory 1 / (1 - forgetting):
    #: a heavier prior would hold on to an old offset that drifts slowly.
    prior_memory_fraction: float = 0.1
    #: Noise-bias removal at every full-ellipsoid fit (hyper-accurate least
    #: squares, :func:`online.quadric.debiased`): the algebraic fit is biased by
    #: the noise at O(sigma^2), which on a partial sphere moves the centre along
    #: the covered cap (hemisphere, 10 seeds: 1.21 x the Cramér-Rao bound without,
    #: 1.04 x with). The noise variance is estimated from the fit's own residual
    #: this many times (rounds, each on the corrected fit; a second round changed
    #: no benchmark row); 0 disables it.
    noise_bias_rounds: int = 1
    #: Drift tracking (a temperature-driven offset drift; :mod:`online.drift`).
    #: At every evaluation under a full-ellipsoid calibration in force, the recent
    #: samples (those in directions the calibration was fitted on) have their
    #: magnitude residuals regressed on the corrected direction: an offset shift
    #: of the recent data against the calibration in force. It is drift when the
    #: shift is larger than ``drift_min_offset`` (fraction of F) and
    #: ``drift_misfit_factor`` times the model misfit, beyond ``drift_sigmas``
    #: standard errors, on samples covering at least ``drift_min_coverage`` of the
    #: 80 coarse direction cells, at ``drift_confirmations`` checks in a row (at
    #: least ``recent_samples`` apart) pointing the same way (cosine >=
    #: ``drift_min_agreement``). Checks run with the candidate fits (every
    #: ``evaluate_growth`` of the sample count) and at least every
    #: ``drift_check_every`` samples. The fit then
    #: forgets with a memory of ``drift_memory_samples`` samples (what is known so
    #: far is rescaled to one memory, the prior re-anchored at each acceptance)
    #: until no drift was seen for ``drift_quiet_memories`` memories, when the
    #: configured forgetting returns. drift_memory_samples = 0 disables tracking;
    #: it is not used when the configured forgetting already remembers less.
    #: 1000 samples: 20 s at 50 Hz, 100 s at 10 Hz (0.2 F/h at 10 Hz: 0.33 deg).
    drift_memory_samples: float = 1000.0
    drift_min_offset: float = 0.001
    drift_sigmas: float = 6.0
    drift_min_coverage: float = 0.3
    #: Model misfit: the regression's residual beyond the sample-to-sample noise;
    #: a real sensor's misfit poses as an offset shift on any subset of attitudes.
    drift_misfit_factor: float = 3.0
    drift_min_agreement: float = 0.8
    drift_confirmations: int = 3
    #: 30 000 samples: 10 min at 50 Hz. A check costs about as much as folding
    #: 500-1000 samples, so checking at every change check (3000 samples) slowed
    #: update_many by a third.
    drift_check_every: int = 30000
    drift_quiet_memories: float = 5.0
    #: Evaluate a candidate fit every this many samples while none is in force ...
    evaluate_every: int = 100
    #: Once a calibration is in force, the next evaluation comes when the
    #: effective sample count grew by ``evaluate_growth`` (a sample moves the fit
    #: by ~1/n, so fitting more often only costs time), but no later than
    #: ``evaluate_every_accepted`` samples (change detection runs at each), where
    #: a new candidate is fitted only if the count grew by ``evaluate_growth``.
    evaluate_every_accepted: int = 3000
    evaluate_growth: float = 0.05
    #: Samples folded into the information matrix per block (a read always flushes).
    block_size: int = 256
    #: Fewest samples for any fit.
    min_samples: int = 200
    #: Sphere coverage (fraction of the 80 equal-area cells holding data) needed
    #: for the full ellipsoid model.
    min_coverage_ellipsoid: float = 0.3
    #: Coverage below which not even the offset-only (sphere) model is tried.
    min_coverage_sphere: float = 0.15
    #: Samples a coverage cell needs before it counts as covered.
    min_cell_samples: float = 2.0
    #: Level-turn detection for the horizontal-plane model: the fraction of the 12
    #: azimuth sectors (about body z) that must hold data ...
    min_azimuth_coverage: float = 0.9
    #: ... while the raw samples lie near a plane: their smallest standard
    #: deviation is at most this fraction of the largest ...
    max_plane_flatness: float = 0.3
    #: ... along a direction within this angle (deg) of body z.
    max_plane_normal_tilt_deg: float = 30.0
    #: Plane model only: the body-z component of the field must vary by at least
    #: this fraction of the field strength (standard deviation), i.e. the vehicle
    #: must roll or pitch a little, or the z offset is not observable.
    min_plane_z_spread: float = 0.01
    #: Plane and sphere models: what they leave unexplained beyond the full model's
    #: residual (relative magnitude error) is counted as this many radians of heading
    #: error per unit in the heading uncertainty. Simulations (benchmarks/convergence)
    #: show the real error of an offset-only fit is several times its residual.
    restricted_model_error_factor: float = 3.0
    #: Largest accepted condition number of the (Jacobi-scaled) information of the
    #: fitted model's parameters.
    max_condition: float = 1.0e7
    #: Largest accepted relative RMS fit error of |corrected| / F - 1.
    max_fit_error: float = 0.05
    #: Largest accepted 1-sigma heading uncertainty (deg) of a new calibration.
    max_heading_uncertainty_deg: float = 2.0
    #: A sample with a component beyond this (raw units) is out of range: gated,
    #: counted, never used (saturation of the number format, a bit flip).
    max_abs_raw: float = 1.0e9
    #: ... and so is a sample farther than this many field radii from the current
    #: centre estimate (no sensor reads a thousand times the Earth's field).
    max_sample_radius: float = 1000.0
    #: A sample whose corrected magnitude differs from F by more than
    #: ``outlier_sigmas`` times the fit error of the (full ellipsoid) calibration in
    #: force is an outlier (counted, not used); the gate is kept within
    #: [outlier_gate_min, outlier_gate] (fractions of F). Under a sphere or plane
    #: calibration, whose residual is systematic, the gate is ``outlier_gate``.
    outlier_sigmas: float = 5.0
    outlier_gate_min: float = 0.02
    outlier_gate: float = 0.3
    #: In directions the calibration in force was not fitted on (uncovered cells)
    #: it is an extrapolation: the magnitude and dip gates there are this many
    #: times wider, so new directions come in and the coverage can grow.
    uncovered_gate_factor: float = 3.0
    #: Before any calibration is in force, after a fit was rejected for its fit
    #: error the fit is re-seeded robustly from the recent samples and later samples
    #: are gated against it with this looser gate (fraction of F).
    cold_outlier_gate: float = 0.25
    #: Disturbance detection: half width (samples) of the window centred on a
    #: sample; the sample is only used once this many later samples have arrived.
    disturbance_half_window: int = 25
    #: A sample is held out as disturbed when more than this fraction of the
    #: window around it are outliers.
    disturbance_outlier_fraction: float = 0.2
    #: Persistent change: time constant (samples) of the running fraction of
    #: samples that are outliers or disturbed under the calibration in force ...
    change_window: int = 1000
    #: ... and the fraction above which the field model is taken to have changed
    #: (a new payload): the fit restarts from scratch while the calibration in
    #: force stays until a better one is accepted.
    change_outlier_fraction: float = 0.5
    #: Recent inlier samples kept to compare a candidate with the calibration in
    #: force ("never worse").
    recent_samples: int = 500
    #: A candidate replaces the calibration in force only when its fit error on
    #: the recent samples is lower by at least this fraction, or when it is no
    #: worse there and its heading uncertainty is lower by at least
    #: ``min_uncertainty_improvement`` (a fraction).
    min_improvement: float = 0.02
    min_uncertainty_improvement: float = 0.04
    #: Alignment of the magnetometer to the accelerometer (needs accelerometer
    #: samples): 1-sigma prior (deg) of each rotation component; 0 disables it.
    alignment_prior_deg: float = 10.0
    #: A larger estimated misalignment (deg) is refused (a wrong mount setting).
    max_misalignment_deg: float = 15.0
    #: An accelerometer sample is taken as the gravity direction only when
    #: | |f| - g | is within this (m/s^2); others (braking, cornering) are not used
    #: for the alignment, the plane model or the dip gate.
    static_accel_tolerance: float = 0.5
    #: Under a full-ellipsoid calibration with an alignment, a sample (with a
    #: quasi-static accelerometer, in a direction the calibration was fitted on)
    #: whose field dip differs from the fitted dip by more than this (deg) is an
    #: outlier: it catches disturbances that keep the magnitude.
    dip_gate_deg: float = 6.0
    #: Inclination (deg) of the reference field used for the heading uncertainty.
    reference_inclination_deg: float = 60.0
    #: Headings (evenly spaced, level vehicle) the heading uncertainty is averaged over.
    uncertainty_headings: int = 12
    #: Accelerometer readings with a component or a magnitude |f| at or beyond
    #: ``max_accel_magnitude`` (m/s^2), or |f| at or below ``min_accel_magnitude``
    #: (m/s^2), carry no usable tilt: counted, the sample is used without them.
    min_accel_magnitude: float = 1.0e-3
    max_accel_magnitude: float = 1.0e3
    #: Robust re-seed of a cold start whose fit is bad: trimmed least squares for
    #: this many rounds, each dropping the samples whose relative |field| residual is
    #: beyond ``reseed_residual_factor`` times the median residual of the kept ones
    #: (never below ``reseed_residual_floor``, a fraction of the field).
    reseed_rounds: int = 4
    reseed_residual_factor: float = 3.0
    reseed_residual_floor: float = 0.01
    #: The normalisation (centre x0 and scale of the coordinates the information is
    #: kept in) moves to the current sphere fit when its centre moved by at least
    #: ``renormalise_centre_shift`` scales, or its radius left the ratio range
    #: (``renormalise_min_radius_ratio``, ``renormalise_max_radius_ratio``) to the
    #: scale: it keeps the normal equations well scaled (the map is exact).
    renormalise_centre_shift: float = 0.25
    renormalise_min_radius_ratio: float = 0.67
    renormalise_max_radius_ratio: float = 1.5

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{f.name}: expected a number, got {value!r}")
            if not math.isfinite(value):
                raise ConfigError(f"{f.name}: must be finite, got {value!r}")
        _check(0.0 < self.forgetting_factor <= 1.0, "forgetting_factor", "in (0, 1]", self)
        _check(self.prior_weight_samples >= 0, "prior_weight_samples", ">= 0", self)
        _check(self.prior_memory_fraction >= 0, "prior_memory_fraction", ">= 0", self)
        for name in (
            "evaluate_every", "evaluate_every_accepted", "block_size", "min_samples",
            "recent_samples", "change_window", "drift_confirmations", "drift_check_every",
            "uncertainty_headings", "reseed_rounds",
        ):
            v = getattr(self, name)
            _check(isinstance(v, int) and v >= 1, name, "an integer >= 1", self)
        for name in ("disturbance_half_window", "noise_bias_rounds"):
            v = getattr(self, name)
            _check(isinstance(v, int) and v >= 0, name, "an integer >= 0", self)
        for name in (
            "min_coverage_ellipsoid", "min_coverage_sphere", "min_azimuth_coverage",
            "disturbance_outlier_fraction", "change_outlier_fraction", "drift_min_coverage",
        ):
            _check(0.0 <= getattr(self, name) <= 1.0, name, "in [0, 1]", self)
        _check(
            self.min_coverage_sphere <= self.min_coverage_ellipsoid,
            "min_coverage_sphere", "<= min_coverage_ellipsoid", self,
        )
        for name in (
            "min_cell_samples", "max_condition", "min_plane_z_spread",
            "restricted_model_error_factor", "max_misalignment_deg", "max_abs_raw",
            "max_sample_radius", "static_accel_tolerance", "dip_gate_deg",
            "uncovered_gate_factor", "max_fit_error",
            "outlier_gate", "outlier_sigmas", "outlier_gate_min", "cold_outlier_gate",
            "max_heading_uncertainty_deg", "max_plane_flatness", "max_plane_normal_tilt_deg",
            "min_accel_magnitude", "reseed_residual_factor", "reseed_residual_floor",
            "renormalise_centre_shift", "renormalise_min_radius_ratio",
        ):
            _check(getattr(self, name) > 0, name, "> 0", self)
        _check(
            0 <= self.reference_inclination_deg < 90,
            "reference_inclination_deg", "in [0, 90)", self,
        )
        _check(0 <= self.min_improvement < 1, "min_improvement", "in [0, 1)", self)
        _check(0 <= self.min_uncertainty_improvement < 1, "min_uncertainty_improvement",
               "in [0, 1)", self)
        _check(self.evaluate_growth >= 0, "evaluate_growth", ">= 0", self)
        _check(self.drift_memory_samples == 0 or self.drift_memory_samples >= 2,
               "drift_memory_samples", "0 (off) or >= 2", self)
        for name in ("drift_min_offset", "drift_sigmas", "drift_quiet_memories",
                     "drift_misfit_factor"):
            _check(getattr(self, name) >= 0, name, ">= 0", self)
        _check(-1.0 <= self.drift_min_agreement <= 1.0, "drift_min_agreement", "in [-1, 1]", self)
        _check(self.alignment_prior_deg >= 0, "alignment_prior_deg", ">= 0", self)
        _check(
            self.outlier_gate_min <= self.outlier_gate, "outlier_gate_min", "<= outlier_gate", self
        )
        _check(self.max_accel_magnitude > self.min_accel_magnitude, "max_accel_magnitude",
               "> min_accel_magnitude", self)
        _check(self.renormalise_min_radius_ratio < 1.0, "renormalise_min_radius_ratio", "< 1",
               self)
        _check(self.renormalise_max_radius_ratio > 1.0, "renormalise_max_radius_ratio", "> 1",
               self)


def _check(ok: bool, name: str, what: str, cfg: EstimatorConfig) -> None:
    if not ok:
        raise ConfigError(f"{name}: must be {what}, got {getattr(cfg, name)!r}")
