"""Which ledger segments of the information are disturbed (a pure test).

:class:`online.information.InformationState` keeps, for each of its latest
segments of arrivals, the part of the quadric information Z and of the
accelerometer moments that segment holds. Under a calibration in force, the
mean-square residual of a segment follows from its part alone:

- the quadric's algebraic residual ``v^T Z_seg v / w_seg`` (``v`` the calibration's
  coefficients), against the same of all the samples;
- with an alignment, the residual of the vertical field component,
  ``(R c) . d - sin(dip)``, linear in the moment rows (``b^T M_seg b / n_seg``).

A disturbance that passed the gates sample by sample (before any calibration
existed, or in directions the calibration had not been fitted on) leaves a
systematic residual: its segment stands out by many times the noise of the
others. A real sensor's model misfit (about 1 % on the hand-rotated recordings of
../shared/data) varies across attitudes by far less than the factor used.
"""

from __future__ import annotations

import math

import numpy as np

from . import accel_moments, quadric
from .information import InformationState
from .types import Calibration

#: Fewest samples (weight) a segment needs to be judged.
MIN_SEGMENT_WEIGHT = 50.0


def _quadric_vector(info: InformationState, cal: Calibration) -> np.ndarray:
    theta = quadric.ellipsoid_to_theta(cal.ellipsoid, info.x0, info.scale)
    return np.append(theta, 1.0)


def _dip_vector(info: InformationState, cal: Calibration) -> np.ndarray | None:
    al = cal.extra.get("alignment") if cal.alignment is not None else None
    if al is None or al.get("dip_deg") is None:
        return None
    w = cal.matrix / cal.field_strength * info.scale  # unit field, normalised u
    k = cal.matrix / cal.field_strength @ (cal.offset - info.x0)
    ell = accel_moments.product_rows(cal.alignment @ w, cal.alignment @ k)
    b = ell[0, 0] + ell[1, 1] + ell[2, 2]
    b = b.copy()
    b[accel_moments.I_ONE] -= math.sin(math.radians(float(al["dip_deg"])))
    return b


def disturbed(info: InformationState, cal: Calibration, factor: float) -> list[int]:
    """Ledger segments whose mean-square residual under ``cal`` exceeds ``factor``
    times that of all the samples (quadric or vertical component)."""
    v = _quadric_vector(info, cal)
    b = _dip_vector(info, cal)
    w_all = info.weight
    if not w_all > 0:
        return []
    ms_all = max(float(v @ info.z @ v), 0.0) / w_all
    n_acc = info.accel_weight
    dip_all = (max(float(b @ info.moments @ b), 0.0) / n_acc
               if b is not None and n_acc > 0 else None)
    keys = list(info.ledger)
    zs = np.stack([info.ledger[k][0] for k in keys])
    w = zs[:, quadric.I_ONE, quadric.I_ONE]
    ms = np.einsum("i,kij,j->k", v, zs, v) / np.maximum(w, 1e-300)
    bad = (w >= MIN_SEGMENT_WEIGHT) & (ms > factor * ms_all)
    if dip_all is not None:
        mm = np.stack([info.ledger[k][1] for k in keys])
        n = mm[:, accel_moments.I_ONE, accel_moments.I_ONE]
        md = np.einsum("i,kij,j->k", b, mm, b) / np.maximum(n, 1e-300)
        bad |= (n >= MIN_SEGMENT_WEIGHT) & (md > factor * dip_all)
    out = [k for k, x in zip(keys, bad, strict=True) if x]
    return out


__all__ = ["MIN_SEGMENT_WEIGHT", "disturbed"]
