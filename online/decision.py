"""The decision: what an evaluation's figures mean for the state (pure functions).

:func:`decide` is the one transition function of the estimator's state machine:
the figures of a candidate fit (:class:`FitFigures`, measured by
:mod:`online.candidates`), the calibration in force and the candidate
calibration go in; the state, the reason (an enum code, set where the failure
was found) and a message come out. :func:`outcome` is what the estimator
reports after it: a calibration in force keeps the state ACCEPTED whatever the
candidate did.

- COLLECTING: fewer than ``min_samples`` used, or coverage too low for any model;
- CONVERGING: a model is supported but its information is not yet well conditioned
  (or the heading uncertainty is too large), or the data leave an offset/radius
  combination undetermined (NOT_OBSERVABLE: a level ring's vertical offset, see
  :mod:`online.observability`; the message names the fix);
- REJECTED: the candidate is not an ellipsoid (not finite, not positive definite,
  radius not positive) or fits badly (fit error), and no calibration is in force;
- ACCEPTED: a calibration is in force. A later candidate replaces it only when it
  is better on the recent inlier samples (never worse); otherwise the reason is
  recorded and the current one stays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .config import EstimatorConfig
from .types import Calibration, Ellipsoid, EstimatorState, FitModel, Reason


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
class FitFigures:
    """What an evaluation measured of one candidate fit before deciding."""

    samples_used: int
    model: FitModel | None
    coverage: float
    ellipsoid: Ellipsoid | None = None
    #: why the fitted quadric is not an ellipsoid (None: it is one, or no fit)
    not_ellipsoid: Reason | None = None
    not_ellipsoid_detail: str = ""
    condition: float = math.inf
    fit_error: float = math.inf
    heading_uncertainty_deg: float = math.inf
    recent_error: float = math.inf
    current_recent_error: float = math.inf
    tilt_aided: bool = False
    no_excitation: str = ""  # what the data do not excite (empty: nothing missing)
    #: the offset/radius combination the data do not determine and the fix (empty: none)
    not_observable: str = ""
    #: the weakest offset/radius combination (online.observability), None: not analysed
    observability: object | None = None
    dip_prior: bool = False  # the vertical offset was pinned by the known inclination
    #: restricted models: the largest tilt (deg) of the attitudes seen (record validity)
    validity_tilt_deg: float | None = None
    final: bool = False  # the end-of-stream evaluation


def recent_error(cal: Calibration, raw: np.ndarray) -> float:
    """Relative RMS of |corrected|/F - 1 of ``cal`` on samples ``raw`` (N, 3)."""
    if raw.shape[0] == 0:
        return math.inf
    mag = np.linalg.norm(cal.apply(raw), axis=1) / cal.field_strength
    return float(np.sqrt(np.mean((mag - 1.0) ** 2)))


def decide(
    cfg: EstimatorConfig,
    cand: FitFigures,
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
    if cand.not_ellipsoid is not None:
        return Decision(EstimatorState.REJECTED, cand.not_ellipsoid,
                        f"{model.value} fit {cand.not_ellipsoid_detail}", model)
    if cand.not_observable:
        return Decision(
            EstimatorState.CONVERGING, Reason.NOT_OBSERVABLE,
            f"{model.value} fit: {cand.not_observable}", model,
        )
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
    cand: FitFigures,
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


def field_changed(bad_fraction: float) -> Decision:
    """The decision when the recent samples persistently disagree with the calibration
    in force (``bad_fraction`` of them): recalibrate, the current one stays meanwhile."""
    return Decision(
        EstimatorState.ACCEPTED, Reason.FIELD_CHANGED,
        f"{100 * bad_fraction:.0f} % of recent samples disagree with the calibration in force: "
        "the field model changed, recalibrating (the current calibration stays until a "
        "better one is accepted)",
    )


def warm_start() -> Decision:
    """The decision of a warm start: a stored calibration is in force from the start."""
    return Decision(EstimatorState.ACCEPTED, Reason.WARM_START,
                    "warm start from a stored calibration")


def outcome(d: Decision, in_force: Calibration | None) -> tuple[EstimatorState, Reason, str]:
    """State, reason and message reported after ``d`` with ``in_force`` the calibration
    in force then: any calibration in force means ACCEPTED, and a candidate that
    did not replace it is reported as such."""
    message = d.message
    if in_force is None:
        return d.state, d.reason, message
    if not d.replace_current and d.reason not in (
        Reason.KEPT_CURRENT, Reason.FIELD_CHANGED, Reason.WARM_START
    ):
        message = f"kept current {in_force.model.value} calibration; candidate: {message}"
    return EstimatorState.ACCEPTED, d.reason, message


__all__ = ["Decision", "FitFigures", "decide", "field_changed", "outcome", "recent_error",
           "warm_start"]
