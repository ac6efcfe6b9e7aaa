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

from .coverage import COARSE_BANDS, COARSE_SECTORS, N_COARSE, cell_index

#: Fewest recent samples for the regression (4 coefficients).
MIN_SAMPLES = 50
#: Azimuth sectors of the horizontal (level-turn) drift regression's coverage.
AZIMUTH_SECTORS = 12
#: Median of |x| for x ~ N(0, sigma^2) is 0.6745 sigma: sigma = 1.4826 median|x|.
MEDIAN_ABS_TO_SIGMA = 1.4826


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
    #: fraction of the 80 coarse cells the samples' directions fall in (horizontal:
    #: of the 12 azimuth sectors)
    coverage: float
    misfit: float  # RMS of what the regression leaves beyond the sample noise (F = 1)

    @property
    def magnitude(self) -> float:
        return float(np.linalg.norm(self.shift))


def offset_shift(raw: np.ndarray, offset: np.ndarray, w_unit: np.ndarray,
                 cells: np.ndarray | None = None, *,
                 horizontal: bool = False) -> OffsetShift | None:
    """Regress the magnitude residuals of ``raw`` (N, 3) under the calibration
    ``corrected = w_unit @ (raw - offset)`` (|corrected| = 1 expected) on the corrected
    direction and a constant. ``cells``: the samples' coarse direction cells, when
    the caller has them. ``horizontal``: samples from level turns (a horizontal-plane
    calibration): the z direction is nearly constant there, as collinear with the
    constant as can be, so only the x and y shift are regressed (z reported 0) and
    ``coverage`` is the fraction of the 12 azimuth sectors the directions fall in.
    None with too few samples or a singular regression."""
    n = raw.shape[0]
    if n < MIN_SAMPLES:
        return None
    c = (raw - offset) @ w_unit.T
    m = np.sqrt(np.einsum("ij,ij->i", c, c))
    if not np.all(m > 0):
        return None
    k = 2 if horizontal else 3
    x = np.empty((n, k + 1))
    np.divide(c[:, :k], m[:, None], out=x[:, :k])
    x[:, k] = 1.0
    r = m - 1.0
    try:
        xtx_inv = np.linalg.inv(x.T @ x)
    except np.linalg.LinAlgError:
        return None
    beta = xtx_inv @ (x.T @ r)
    cov_unit = xtx_inv[:k, :k]
    res = r - x @ beta
    s2 = float(res @ res) / max(raw.shape[0] - 4, 1)
    # sample noise from successive samples (a smooth misfit hardly changes between
    # them); what the regression leaves beyond it is model misfit
    noise = MEDIAN_ABS_TO_SIGMA * float(np.median(np.abs(np.diff(res)))) / math.sqrt(2.0)
    misfit = math.sqrt(max(s2 - noise * noise, 0.0))
    shift = beta[:k]
    try:
        chi2 = float(shift @ np.linalg.solve(s2 * cov_unit, shift)) if s2 > 0 else math.inf
    except np.linalg.LinAlgError:
        return None
    if horizontal:
        sectors = np.floor((np.arctan2(c[:, 1], c[:, 0]) + math.pi) / (2 * math.pi)
                           * AZIMUTH_SECTORS).astype(int) % AZIMUTH_SECTORS
        covered = np.count_nonzero(np.bincount(sectors, minlength=AZIMUTH_SECTORS))
        return OffsetShift(np.array([shift[0], shift[1], 0.0]), math.sqrt(max(chi2, 0.0)), n,
                           covered / AZIMUTH_SECTORS, misfit)
    if cells is None:
        cells = cell_index(c, COARSE_BANDS, COARSE_SECTORS)
    covered = int(np.count_nonzero(np.bincount(cells, minlength=N_COARSE)))
    return OffsetShift(shift, math.sqrt(max(chi2, 0.0)), n, covered / N_COARSE, misfit)


def level_turns(raw: np.ndarray, offset: np.ndarray, w_unit: np.ndarray,
                max_spread: float) -> bool:
    """The samples' corrected directions keep their body-z component within
    ``max_spread`` (standard deviation, unit field): level turns, whose horizontal
    offset shift :func:`offset_shift` can tell with ``horizontal=True``."""
    if raw.shape[0] < MIN_SAMPLES:
        return False
    c = (raw - offset) @ w_unit.T
    m = np.linalg.norm(c, axis=1)
    if not np.all(m > 0):
        return False
    return float(np.std(c[:, 2] / m)) <= max_spread


def is_drift(shift: OffsetShift | None, min_offset: float, min_sigmas: float,
             min_coverage: float, misfit_factor: float) -> bool:
    """A shift physically relevant (> min_offset of F), significant (> min_sigmas),
    larger than ``misfit_factor`` times the model misfit, and seen on samples
    spread over at least ``min_coverage`` of the directions. A real sensor's model
    misfit (about 1 % residual on the hand-rotated recordings of ../shared/data)
    poses as an offset shift of 1-3 % on any subset of attitudes, which the noise
    level alone (the sigma test) does not see."""
    return (shift is not None and shift.magnitude > max(min_offset, misfit_factor * shift.misfit)
            and shift.sigmas > min_sigmas and shift.coverage >= min_coverage)


def agrees(shift: OffsetShift | None, previous: np.ndarray | None, min_cosine: float) -> bool:
    """The shift points the way of the previous drift seen (a drift keeps its way)."""
    if shift is None or previous is None:
        return True
    den = shift.magnitude * float(np.linalg.norm(previous))
    return den > 0 and float(shift.shift @ previous) / den >= min_cosine


@dataclass(frozen=True, slots=True)
class DriftStep:
    """Outcome of one drift check: the mode, the counters, and why (empty: no switch)."""

    mode: DriftMode
    hits: int  # consecutive checks that saw drift the same way (static mode)
    quiet_since: int  # sample position since which no drift was seen (tracking mode)
    last_hit: np.ndarray | None = None  # shift of the latest check counted as a hit
    last_hit_pos: int = -1  # its sample position
    reason: str = ""


def next_mode(prev: DriftStep, drift: bool, pos: int, *, confirmations: int, spacing: int,
              min_cosine: float, quiet_samples: float, shift: OffsetShift | None) -> DriftStep:
    """The drift state machine (``drift``: this check saw drift, :func:`is_drift`).

    static -> tracking after ``confirmations`` hits: checks at least ``spacing``
    samples apart (disjoint sets of recent samples) that saw drift the same way
    (:func:`agrees`, cosine >= ``min_cosine``), with no check in between that saw
    none; tracking -> static when no check saw drift for ``quiet_samples`` samples.
    """
    size = "-" if shift is None else f"{100 * shift.magnitude:.2f} % of F"
    sig = "-" if shift is None else f"{shift.sigmas:.1f}"
    hit = None if shift is None or not drift else shift.shift
    if prev.mode is DriftMode.STATIC:
        if not drift:
            return DriftStep(prev.mode, 0, pos)
        if prev.hits and pos - prev.last_hit_pos < spacing:
            return prev  # not yet independent of the latest hit
        hits = prev.hits + 1 if agrees(shift, prev.last_hit, min_cosine) else 1
        if hits >= confirmations:
            return DriftStep(DriftMode.TRACKING, 0, pos, None, -1,
                             f"offset drift: recent samples moved {size} ({sig} sigma) from the "
                             f"calibration in force, the same way at {hits} checks in a row; "
                             "tracking it")
        return DriftStep(prev.mode, hits, pos, hit, pos)
    if drift:
        return DriftStep(prev.mode, 0, pos, hit)
    if pos - prev.quiet_since >= quiet_samples:
        return DriftStep(DriftMode.STATIC, 0, pos, None, -1,
                         f"offset drift stopped: none seen for {pos - prev.quiet_since} samples; "
                         "back to the configured memory")
    return DriftStep(prev.mode, 0, prev.quiet_since, prev.last_hit)


__all__ = ["DriftMode", "DriftStep", "OffsetShift", "agrees", "is_drift", "level_turns",
           "next_mode", "offset_shift"]
