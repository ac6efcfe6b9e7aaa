"""Estimator configuration: every threshold is a named, documented value.

Each field of :class:`EstimatorConfig` carries, in its metadata, its section
(:data:`SECTIONS`: which part of the estimator reads it), its documentation
(units in the name or the text) and its valid range; values are validated
against that range on construction, and an impossible value raises
``ConfigError`` naming the field. ``configs/estimator.toml`` is
:func:`toml_template` (a test checks it), so the file documents every key with
the same text.
"""

from __future__ import annotations

import math
import textwrap
from dataclasses import dataclass, field, fields
from typing import Any


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message names the key."""


#: section -> (title, what it covers); the order of the TOML file.
SECTIONS: dict[str, tuple[str, str]] = {
    "information": (
        "information and forgetting (online.information)",
        "The information of the used samples: its memory, the prior it relaxes to, the "
        "noise-bias removal and the coordinates it is kept in.",
    ),
    "cadence": (
        "when to evaluate (online.estimator)",
        "Sample counts are in samples (at 50 Hz, 50 samples = 1 s).",
    ),
    "models": (
        "data needed for a model (online.candidates)",
        "The model follows the coverage: the full ellipsoid when the sphere is covered, "
        "the horizontal-plane model when the vehicle only turns level, offset only "
        "(sphere) when coverage is low.",
    ),
    "acceptance": (
        "acceptance gates (online.decision, online.candidates)",
        "A candidate is accepted only when it passes every gate below.",
    ),
    "never_worse": (
        "replacing the calibration in force (online.decision)",
        "A calibration in force is replaced only by one that is no worse on the recent "
        "inlier samples.",
    ),
    "gates": (
        "outliers (online.gate)",
        "Which samples disagree with the calibration in force (or, before any, with the "
        "robust re-seed of a cold start whose fit was bad).",
    ),
    "disturbance": (
        "disturbances and persistent change (online.intake)",
        "A gated sample waits for the window around it; the running fraction of held-out "
        "samples tells a persistent change of the field model (a new payload).",
    ),
    "accelerometer": (
        "accelerometer and alignment (online.gate, online.candidates)",
        "With accelerometer samples, the rotation from the magnetometer's axes to the body "
        "(accelerometer) axes is estimated from the constancy of the vertical field "
        "component and applied to the published heading and field.",
    ),
    "drift": (
        "offset drift tracking (online.drift_tracker)",
        "At every evaluation under a full-ellipsoid calibration in force, the recent samples "
        "(those in directions the calibration was fitted on) have their magnitude residuals "
        "regressed on the corrected direction: an offset shift of the recent data against "
        "the calibration in force. It is drift when the shift passes every test below at "
        "drift_confirmations checks in a row (at least recent_samples apart) pointing the "
        "same way. The fit then forgets with a memory of drift_memory_samples samples (what "
        "is known so far is rescaled to one memory, the prior re-anchored at each "
        "acceptance) until no drift was seen for drift_quiet_memories memories, when the "
        "configured forgetting returns.",
    ),
}


@dataclass(frozen=True, slots=True)
class _Range:
    """A valid range: lo/hi bounds (None: none), open or closed, integer or not."""

    text: str
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    integer: bool = False
    zero_or_at_least: float | None = None  # "0 (off) or >= this"

    def ok(self, v: Any) -> bool:
        if self.integer and not isinstance(v, int):
            return False
        if self.zero_or_at_least is not None:
            return v == 0 or v >= self.zero_or_at_least
        if self.lo is not None and not (v > self.lo if self.lo_open else v >= self.lo):
            return False
        return self.hi is None or (v < self.hi if self.hi_open else v <= self.hi)


_POS = _Range("> 0", lo=0.0, lo_open=True)
_NONNEG = _Range(">= 0", lo=0.0)
_UNIT = _Range("in [0, 1]", lo=0.0, hi=1.0)
_UNIT_OPEN = _Range("in [0, 1)", lo=0.0, hi=1.0, hi_open=True)
_INT1 = _Range("an integer >= 1", lo=1, integer=True)
_INT0 = _Range("an integer >= 0", lo=0, integer=True)


def _setting(default: float, section: str, valid: _Range, doc: str) -> Any:
    return field(default=default, metadata={"section": section, "valid": valid, "doc": doc})


@dataclass(frozen=True, slots=True)
class EstimatorConfig:
    """Settings of :class:`online.estimator.OnlineCalibrator` (see each field's doc).

    Sample counts are in samples (at 50 Hz, 50 samples = 1 s).
    """

    # --- information ---------------------------------------------------------
    forgetting_factor: float = _setting(1.0, "information", _Range(
        "in (0, 1]", lo=0.0, hi=1.0, lo_open=True),
        "Exponential forgetting factor per sample; 1.0 = no forgetting. 0.9999 remembers "
        "about 10 000 samples (200 s at 50 Hz).")
    prior_weight_samples: float = _setting(2000.0, "information", _NONNEG,
        "Weight of the prior (the calibration in force) in sample equivalents. With "
        "forgetting, directions the data do not excite relax to this prior instead of "
        "winding up. 0 disables the prior.")
    prior_memory_fraction: float = _setting(0.1, "information", _NONNEG,
        "... but never more than this fraction of the memory 1 / (1 - forgetting): a "
        "heavier prior would hold on to an old offset that drifts slowly.")
    noise_bias_rounds: int = _setting(1, "information", _INT0,
        "Noise-bias removal at every full-ellipsoid fit (hyper-accurate least squares, "
        "online.quadric.debiased): the algebraic fit is biased by the noise at O(sigma^2), "
        "which on a partial sphere moves the centre along the covered cap (hemisphere, 10 "
        "seeds: 1.21 x the Cramer-Rao bound without, 1.04 x with). The noise variance is "
        "estimated from the fit's own residual this many times (rounds, each on the "
        "corrected fit; a second round changed no benchmark row); 0 disables it.")
    block_size: int = _setting(256, "information", _INT1,
        "Samples folded into the information matrix per block (a read always flushes).")
    renormalise_centre_shift: float = _setting(0.25, "information", _POS,
        "The normalisation (centre x0 and scale of the coordinates the information is kept "
        "in) moves to the current sphere fit when its centre moved by at least this many "
        "scales, or its radius left the range below: it keeps the normal equations well "
        "scaled (the map is exact).")
    renormalise_min_radius_ratio: float = _setting(0.67, "information", _Range(
        "in (0, 1)", lo=0.0, hi=1.0, lo_open=True, hi_open=True),
        "... or when the fitted radius / scale is at or below this ...")
    renormalise_max_radius_ratio: float = _setting(1.5, "information", _Range(
        "> 1", lo=1.0, lo_open=True),
        "... or at or above this.")

    # --- cadence --------------------------------------------------------------
    evaluate_every: int = _setting(100, "cadence", _INT1,
        "Evaluate a candidate fit every this many samples while no calibration is in force.")
    evaluate_every_accepted: int = _setting(3000, "cadence", _INT1,
        "Once a calibration is in force, the next evaluation comes when the effective sample "
        "count grew by evaluate_growth (a sample moves the fit by ~1/n, so fitting more "
        "often only costs time), but no later than this many samples (change detection "
        "runs at each; 60 s at 50 Hz), where a new candidate is fitted only if the count "
        "grew by evaluate_growth.")
    evaluate_growth: float = _setting(0.05, "cadence", _NONNEG,
        "Growth (fraction of the effective sample count) that calls for a new candidate "
        "fit; 0 = fit at every evaluation.")

    # --- models ---------------------------------------------------------------
    min_samples: int = _setting(200, "models", _INT1, "Fewest samples for any fit.")
    min_coverage_ellipsoid: float = _setting(0.3, "models", _UNIT,
        "Sphere coverage (fraction of the 80 equal-area cells holding data) needed before "
        "the full ellipsoid model is tried (it must then also pass the conditioning and "
        "heading-uncertainty gates, else a simpler model is tried).")
    min_coverage_sphere: float = _setting(0.15, "models", _UNIT,
        "Coverage below which not even the offset-only (sphere) model is tried; at most "
        "min_coverage_ellipsoid.")
    min_cell_samples: float = _setting(2.0, "models", _POS,
        "Samples (weight) a coverage cell needs before it counts as covered.")
    min_azimuth_coverage: float = _setting(0.9, "models", _UNIT,
        "Level-turn detection for the horizontal-plane model: the fraction of the 12 azimuth "
        "sectors (about body z) that must hold data ...")
    max_plane_flatness: float = _setting(0.3, "models", _POS,
        "... while the raw samples lie near a plane: their smallest standard deviation is at "
        "most this fraction of the largest ...")
    max_plane_normal_tilt_deg: float = _setting(30.0, "models", _POS,
        "... along a direction within this angle (deg) of body z.")
    min_plane_z_spread: float = _setting(0.01, "models", _POS,
        "Plane model only: the body-z component of the field must vary by at least this "
        "fraction of the field strength (standard deviation), i.e. the vehicle must roll or "
        "pitch a little, or the z offset is not observable.")
    min_offset_excitation: float = _setting(0.03, "models", _UNIT,
        "Observability (online.observability): the weakest combination of offset and field "
        "radius must change |corrected| / F by at least this RMS fraction per unit move "
        "(relative to F), else the data do not determine it and the fit is refused with "
        "reason 'not observable' (or, for a level vehicle with the inclination given, "
        "pinned by the dip). Measured: level drives (tilt <= 5 deg) 0.004-0.016, +-20 deg "
        "of tilt 0.076, a figure-8 0.18.")
    restricted_model_error_factor: float = _setting(3.0, "models", _POS,
        "Plane and sphere models: what they leave unexplained beyond the full model's "
        "residual (relative magnitude error) is counted as this many radians of heading "
        "error per unit in the heading uncertainty. Simulations (benchmarks/convergence) "
        "show the real error of an offset-only fit is several times its residual.")

    # --- acceptance -----------------------------------------------------------
    max_condition: float = _setting(1.0e7, "acceptance", _POS,
        "Largest accepted condition number of the (Jacobi-scaled) information of the "
        "fitted model's parameters.")
    max_fit_error: float = _setting(0.05, "acceptance", _POS,
        "Largest accepted relative RMS fit error of |corrected| / F - 1 (0.05 = 5 %).")
    max_heading_uncertainty_deg: float = _setting(2.0, "acceptance", _POS,
        "Largest accepted 1-sigma heading uncertainty (deg) of a new calibration.")
    reference_inclination_deg: float = _setting(60.0, "acceptance", _Range(
        "in [0, 90)", lo=0.0, hi=90.0, hi_open=True),
        "Inclination (deg) of the reference field used for the heading uncertainty.")
    uncertainty_headings: int = _setting(12, "acceptance", _INT1,
        "Headings (evenly spaced, level vehicle) the heading uncertainty is averaged over.")

    # --- never worse ----------------------------------------------------------
    recent_samples: int = _setting(500, "never_worse", _INT1,
        "Recent inlier samples kept to compare a candidate with the calibration in force "
        "(they also serve the drift check, the purge and the re-seed).")
    min_improvement: float = _setting(0.02, "never_worse", _UNIT_OPEN,
        "A candidate replaces the calibration in force only when its fit error on the "
        "recent samples is lower by at least this fraction ...")
    min_uncertainty_improvement: float = _setting(0.04, "never_worse", _UNIT_OPEN,
        "... or when it is no worse there and its heading uncertainty is lower by at least "
        "this fraction (hysteresis against a trickle of replacements; at the end of a log "
        "the fit of all the data wins whenever it is no worse).")

    # --- gates ----------------------------------------------------------------
    max_abs_raw: float = _setting(1.0e9, "gates", _POS,
        "A sample with a component beyond this (raw units) is out of range: gated, counted, "
        "never used (saturation of the number format, a bit flip).")
    max_sample_radius: float = _setting(1000.0, "gates", _POS,
        "... and so is a sample farther than this many field radii from the current centre "
        "estimate (no sensor reads a thousand times the Earth's field).")
    outlier_sigmas: float = _setting(5.0, "gates", _POS,
        "A sample whose corrected magnitude differs from F by more than this many times the "
        "fit error of the (full ellipsoid) calibration in force is an outlier (counted, not "
        "used); the gate is kept within [outlier_gate_min, outlier_gate].")
    outlier_gate_min: float = _setting(0.02, "gates", _POS,
        "Tightest outlier gate (fraction of F); at most outlier_gate.")
    outlier_gate: float = _setting(0.3, "gates", _POS,
        "Loosest outlier gate (fraction of F); the gate under a sphere or plane "
        "calibration, whose residual is systematic.")
    uncovered_gate_factor: float = _setting(3.0, "gates", _POS,
        "In directions the calibration in force was not fitted on (uncovered cells) it is an "
        "extrapolation: the magnitude and dip gates there are this many times wider, so new "
        "directions come in and the coverage can grow.")
    dip_gate_deg: float = _setting(6.0, "gates", _POS,
        "Under a full-ellipsoid calibration with an alignment, a sample (with a "
        "quasi-static accelerometer, in a direction the calibration was fitted on) whose "
        "field dip differs from the fitted dip by more than this (deg) is an outlier: it "
        "catches disturbances that keep the magnitude.")
    cold_outlier_gate: float = _setting(0.25, "gates", _POS,
        "Before any calibration is in force, after a fit was rejected for its fit error the "
        "fit is re-seeded robustly from the recent samples and later samples are gated "
        "against it with this looser gate (fraction of F).")
    reseed_rounds: int = _setting(4, "gates", _INT1,
        "The robust re-seed is trimmed least squares for this many rounds ...")
    reseed_residual_factor: float = _setting(3.0, "gates", _POS,
        "... each dropping the samples whose relative |field| residual is beyond this many "
        "times the median residual of the samples kept ...")
    reseed_residual_floor: float = _setting(0.01, "gates", _POS,
        "... but never those within this relative residual (fraction of F).")

    # --- disturbance ----------------------------------------------------------
    disturbance_half_window: int = _setting(25, "disturbance", _INT0,
        "Half width (samples) of the window centred on a sample; the sample is only used "
        "once this many later samples have arrived.")
    disturbance_outlier_fraction: float = _setting(0.2, "disturbance", _UNIT,
        "A sample is held out as disturbed when more than this fraction of the window around "
        "it are outliers.")
    change_window: int = _setting(1000, "disturbance", _INT1,
        "Time constant (samples) of the running fraction of samples that are outliers or "
        "disturbed under the calibration in force ...")
    change_outlier_fraction: float = _setting(0.5, "disturbance", _UNIT,
        "... and the fraction above which the field model is taken to have changed (a new "
        "payload): the fit restarts from scratch while the calibration in force stays until "
        "a better one is accepted.")

    # --- accelerometer --------------------------------------------------------
    alignment_prior_deg: float = _setting(10.0, "accelerometer", _NONNEG,
        "1-sigma prior (deg) of each rotation component of the alignment; 0 disables it.")
    max_misalignment_deg: float = _setting(15.0, "accelerometer", _POS,
        "A larger estimated misalignment (deg) is refused (a wrong mount setting).")
    static_accel_tolerance: float = _setting(0.5, "accelerometer", _POS,
        "An accelerometer sample is taken as the gravity direction only when | |f| - g | is "
        "within this (m/s^2); others (braking, cornering) are not used for the alignment, "
        "the plane model or the dip gate.")
    min_accel_magnitude: float = _setting(1.0e-3, "accelerometer", _POS,
        "An accelerometer reading with |f| at or below this (m/s^2) carries no usable tilt: "
        "counted, the sample is used without it ...")
    max_accel_magnitude: float = _setting(1.0e3, "accelerometer", _POS,
        "... and so does one with a component or |f| at or beyond this (m/s^2); above "
        "min_accel_magnitude.")

    # --- drift ----------------------------------------------------------------
    drift_memory_samples: float = _setting(1000.0, "drift", _Range(
        "0 (off) or >= 2", zero_or_at_least=2.0),
        "Memory (samples) of the fit while drift is tracked; 0 disables tracking, and it is "
        "not used when the configured forgetting already remembers less. 1000 samples: 20 s "
        "at 50 Hz, 100 s at 10 Hz (0.2 F/h at 10 Hz: 0.33 deg).")
    drift_min_offset: float = _setting(0.001, "drift", _NONNEG,
        "Smallest offset shift that counts as drift (fraction of F) ...")
    drift_sigmas: float = _setting(6.0, "drift", _NONNEG,
        "... beyond this many standard errors ...")
    drift_min_coverage: float = _setting(0.3, "drift", _UNIT,
        "... on samples covering at least this fraction of the 80 coarse direction cells (on "
        "a narrow arc model misfit poses as an offset shift) ...")
    drift_misfit_factor: float = _setting(3.0, "drift", _NONNEG,
        "... and larger than this many times the model misfit: the regression's residual "
        "beyond the sample-to-sample noise (a real sensor's misfit poses as an offset shift "
        "on any subset of attitudes) ...")
    drift_min_agreement: float = _setting(0.8, "drift", _Range(
        "in [-1, 1]", lo=-1.0, hi=1.0),
        "... pointing the same way at consecutive checks (cosine) ...")
    drift_confirmations: int = _setting(3, "drift", _INT1,
        "... at this many checks in a row.")
    drift_check_every: int = _setting(30000, "drift", _INT1,
        "Drift checks run with the candidate fits (every evaluate_growth of the sample "
        "count), and at least every this many samples (10 min at 50 Hz). A check costs about "
        "as much as folding 500-1000 samples, so checking at every change check (3000 "
        "samples) slowed update_many by a third.")
    drift_quiet_memories: float = _setting(5.0, "drift", _NONNEG,
        "Back to the configured memory after this many drift memories without drift.")

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{f.name}: expected a number, got {value!r}")
            if not math.isfinite(value):
                raise ConfigError(f"{f.name}: must be finite, got {value!r}")
        for f in fields(self):
            valid: _Range = f.metadata["valid"]
            _check(valid.ok(getattr(self, f.name)), f.name, valid.text, self)
        _check(
            self.min_coverage_sphere <= self.min_coverage_ellipsoid,
            "min_coverage_sphere", "<= min_coverage_ellipsoid", self,
        )
        _check(
            self.outlier_gate_min <= self.outlier_gate, "outlier_gate_min", "<= outlier_gate", self
        )
        _check(self.max_accel_magnitude > self.min_accel_magnitude, "max_accel_magnitude",
               "> min_accel_magnitude", self)


def _check(ok: bool, name: str, what: str, cfg: EstimatorConfig) -> None:
    if not ok:
        raise ConfigError(f"{name}: must be {what}, got {getattr(cfg, name)!r}")


def section_fields(section: str) -> tuple[str, ...]:
    """Names of the fields of ``section`` (a key of :data:`SECTIONS`), in order."""
    if section not in SECTIONS:
        raise KeyError(f"unknown section {section!r}; sections: {', '.join(SECTIONS)}")
    return tuple(f.name for f in fields(EstimatorConfig) if f.metadata["section"] == section)


_TOML_HEAD = """\
# magsphere estimator settings: every field of online.config.EstimatorConfig.
#
# Use with `magsphere fit FILE --config configs/estimator.toml` (also `replay`).
# Only the [estimator] table is read by the estimator; other tables are ignored.
# Every value below is the default, so this file changes nothing as it stands:
# edit the ones you need, delete the rest. Unknown keys and values of the wrong
# type or out of range are refused (exit 2) with a message naming the key.
# Sample counts are in samples (at 50 Hz, 50 samples = 1 s). Integer fields need
# an integer (100, not 100.0); float fields take either.
#
# Generated from the field docs of online/config.py (a test checks it):
#   python -c "from magsphere.online.config import toml_template as t; print(t(), end='')" \\
#     > configs/estimator.toml

[estimator]
"""


def _comment(text: str, width: int = 88) -> list[str]:
    return textwrap.wrap(text, width=width, initial_indent="# ", subsequent_indent="# ",
                         break_on_hyphens=False)


def toml_template() -> str:
    """The documented ``[estimator]`` table of every field at its default (the text of
    ``configs/estimator.toml``): sections in order, each field's doc, range and default."""
    lines = [_TOML_HEAD.rstrip("\n")]
    for section, (title, about) in SECTIONS.items():
        lines.append("")
        lines.append(f"# --- {section}: {title} " + "-" * max(3, 79 - len(section) - len(title)))
        lines += _comment(about)
        for f in fields(EstimatorConfig):
            if f.metadata["section"] != section:
                continue
            lines.append("#")
            lines += _comment(f"{f.metadata['doc']} Valid: {f.metadata['valid'].text}; "
                              f"default {f.default!r}.")
            lines.append(f"{f.name} = {f.default!r}")
    return "\n".join(lines) + "\n"


__all__ = ["SECTIONS", "ConfigError", "EstimatorConfig", "section_fields", "toml_template"]
