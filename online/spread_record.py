"""The calibration spread carried by a calibration and its record (``extra["spread"]``).

The per-sample heading uncertainty (``online.output_stage``) needs the fit's
coefficient covariance, as the :class:`online.uncertainty.CalibrationSpread` of the
calibration. It is known only while the fit's information is at hand, so the
estimator attaches it to a calibration when it comes into force
(:func:`with_spread`), and the record keeps it: a warm start or a ``--calibration``
then publishes the same honest sigma instead of a calibration taken as exact.

Record form (validated by ``online.record.from_record``)::

    "spread": {"steps": [[12 numbers], ...]}   # K <= MAX_SPREAD_STEPS one-sigma steps,
                                               # each a 3x4 affine map row-major on
                                               # [c, 1], c in the unit of F

A record without it (older files, foreign records) gets the stated conservative
fallback of :func:`spread_for`, never a spread of zero. Pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from .record import MAX_SPREAD_STEPS  # one per coefficient of the largest model (9)
from .types import Calibration
from .uncertainty import CalibrationSpread

__all__ = ["MAX_SPREAD_STEPS", "SPREAD_KEY", "fallback_spread", "spread_for",
           "spread_from_extra", "spread_to_extra", "with_spread"]

#: Key of the spread in ``Calibration.extra`` and in the record.
SPREAD_KEY = "spread"


def spread_to_extra(spread: CalibrationSpread) -> dict:
    """The JSON-ready record value of a spread."""
    return {"steps": [[float(v) for v in step.reshape(-1)] for step in spread.d]}


def spread_from_extra(value: object) -> CalibrationSpread | None:
    """The spread of a record value (already validated by ``online.record``), or None."""
    if not isinstance(value, dict) or not isinstance(value.get("steps"), list):
        return None
    steps = value["steps"]
    if not steps:
        return None
    return CalibrationSpread(np.array(steps, dtype=float).reshape(-1, 3, 4))


def with_spread(cal: Calibration, spread: CalibrationSpread) -> Calibration:
    """``cal`` carrying ``spread`` in its extra (unchanged when the spread is empty)."""
    if spread.d.shape[0] == 0:
        return cal
    return replace(cal, extra={**cal.extra, SPREAD_KEY: spread_to_extra(spread)})


def fallback_spread(cal: Calibration, sigma_deg: float) -> CalibrationSpread:
    """A conservative spread for a calibration whose fit covariance is unknown.

    An isotropic constant field error of ``F sin(sigma)`` per axis (three steps):
    across the horizontal field ``F cos(dip)`` it turns the heading by
    ``tan(sigma) / cos(dip)`` (at least ``sigma``), at every attitude. ``sigma`` is
    the larger of ``sigma_deg`` and the record's own ``heading_uncertainty_deg``
    (a level-vehicle figure, smaller than the truth off level).
    """
    s = sigma_deg
    if cal.heading_uncertainty_deg is not None and math.isfinite(cal.heading_uncertainty_deg):
        s = max(s, cal.heading_uncertainty_deg)
    e = cal.field_strength * math.sin(math.radians(min(s, 89.0)))
    d = np.zeros((3, 3, 4))
    for k in range(3):
        d[k, k, 3] = e
    return CalibrationSpread(d)


def spread_for(cal: Calibration, fallback_sigma_deg: float) -> tuple[CalibrationSpread, bool]:
    """(spread of ``cal``, True when it is the fallback of :func:`fallback_spread`)."""
    spread = spread_from_extra(cal.extra.get(SPREAD_KEY))
    if spread is not None:
        return spread, False
    return fallback_spread(cal, fallback_sigma_deg), True
