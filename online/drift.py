"""Offset drift: is the recent data's offset moving away from the calibration in force?

A temperature change moves the offset slowly (a fraction of the field per hour).
Without forgetting the fit averages over all the samples, so the calibration in
force lags the drift by half the run. The test here is cheap and runs at the
evaluations only, on the recent inlier samples the estimator keeps anyway:

    r_i = |W (x_i - g)| / F - 1  ~  d_i . delta + s,   d_i = unit corrected direction,

i.e. the magnitude residuals of the calibration in force regressed on the
corrected direction (an offset shift ``delta``, in units of F) and a constant (a
gain change, harmless for heading). ``sigmas`` is the shift's Mahalanobis length
under its least-squares covariance (residual variance from the regression), so a
narrow arc of attitudes, which cannot tell an offset shift, gives a small figure.

:func:`next_mode` is the drift part of the state machine: ``static`` (the
configured forgetting) or ``tracking`` (forgetting with the drift memory), with
the reason of every switch.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

#: Fewest recent samples for the regression (4 coefficients).
MIN_SAMPLES = 50


class DriftMode(enum.StrEnum):
    """Memory of the fit: the configured one, or the drift-tracking memory."""

    STATIC = "static"
    TRACKING = "tracking"


@dataclass(frozen=True, slots=True)
class OffsetShift:
    """Offset shift of recent samples against a calibration (corrected units, F = 1)."""

    shift: np.ndarray  # (3,)
    sigmas: float  # Mahalanobis length of ``shift`` (standard errors)
    samples: int

    @property
    def magnitude(self) -> float:
        return float(np.linalg.norm(self.shift))


def offset_shift(raw: np.ndarray, offset: np.ndarray, w_unit: np.ndarray) -> OffsetShift | None:
    """Regress the magnitude residuals of ``raw`` (N, 3) under the calibration
    ``corrected = w_unit @ (raw - offset)`` (|corrected| = 1 expected) on the corrected
    direction and a constant. None with too few samples or a singular regression."""
    if raw.shape[0] < MIN_SAMPLES:
        return None
    c = (raw - offset) @ w_unit.T
    m = np.linalg.norm(c, axis=1)
    if not np.all(m > 0):
        return None
    x = np.column_stack([c / m[:, None], np.ones(raw.shape[0])])
    r = m - 1.0
    xtx = x.T @ x
    try:
        beta = np.linalg.solve(xtx, x.T @ r)
        cov_unit = np.linalg.inv(xtx)[:3, :3]
    except np.linalg.LinAlgError:
        return None
    res = r - x @ beta
    s2 = float(res @ res) / max(raw.shape[0] - 4, 1)
    shift = beta[:3]
    try:
        chi2 = float(shift @ np.linalg.solve(s2 * cov_unit, shift)) if s2 > 0 else math.inf
    except np.linalg.LinAlgError:
        return None
    return OffsetShift(shift, math.sqrt(max(chi2, 0.0)), int(raw.shape[0]))


def is_drift(shift: OffsetShift | None, min_offset: float, min_sigmas: float) -> bool:
    """A shift both physically relevant (> min_offset of F) and significant."""
    return shift is not None and shift.magnitude > min_offset and shift.sigmas > min_sigmas


@dataclass(frozen=True, slots=True)
class DriftStep:
    """Outcome of one drift check: the mode, the counters, and why (empty: no switch)."""

    mode: DriftMode
    hits: int  # consecutive checks that saw drift (static mode)
    quiet_since: int  # sample position since which no drift was seen (tracking mode)
    reason: str = ""


def next_mode(mode: DriftMode, hits: int, quiet_since: int, drift: bool, pos: int, *,
              confirmations: int, quiet_samples: float, shift: OffsetShift | None) -> DriftStep:
    """The drift state machine.

    static -> tracking after ``confirmations`` checks in a row that saw drift;
    tracking -> static when no check saw drift for ``quiet_samples`` samples.
    """
    size = "-" if shift is None else f"{100 * shift.magnitude:.2f} % of F"
    sig = "-" if shift is None else f"{shift.sigmas:.1f}"
    if mode is DriftMode.STATIC:
        hits = hits + 1 if drift else 0
        if hits >= confirmations:
            return DriftStep(DriftMode.TRACKING, 0, pos,
                             f"offset drift: recent samples moved {size} ({sig} sigma) from the "
                             f"calibration in force at {hits} checks in a row; tracking it")
        return DriftStep(mode, hits, pos)
    if drift:
        return DriftStep(mode, 0, pos)
    if pos - quiet_since >= quiet_samples:
        return DriftStep(DriftMode.STATIC, 0, pos,
                         f"offset drift stopped: none seen for {pos - quiet_since} samples; "
                         "back to the configured memory")
    return DriftStep(mode, 0, quiet_since)


__all__ = ["DriftMode", "DriftStep", "OffsetShift", "is_drift", "next_mode", "offset_shift"]
