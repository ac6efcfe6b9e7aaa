"""From a fitted ellipsoid to a calibration: offset, compensation matrix, seed parameters.

For the ellipsoid (x - g)^T A (x - g) = 1 and field strength F:
- symmetric convention: matrix = F A^(1/2) (symmetric square root), so
  |matrix (x - g)| = F on the ellipsoid and no rotation is introduced;
- seed convention: matrix = K^-1 with K K^T = A^-1 / F^2 factored as the paper's
  K = diag(kx, ky, kz) N(alpha, beta, gamma) (its eq. (9)).
When F is not given, F is the geometric mean of the semi-axes and units are "raw".
"""

from __future__ import annotations

import numpy as np

from .seed_model import k_inverse, seed_from_kkt
from .types import Calibration, Ellipsoid, FitModel, FitQuality

CONVENTIONS = ("symmetric", "seed")


def symmetric_sqrt(shape: np.ndarray) -> np.ndarray:
    """Symmetric square root of a symmetric positive definite matrix."""
    w, v = np.linalg.eigh(shape)
    return (v * np.sqrt(w)) @ v.T


def calibration_from_ellipsoid(
    ellipsoid: Ellipsoid,
    quality: FitQuality,
    *,
    field_strength: float | None = None,
    units: str = "uT",
    convention: str = "symmetric",
    model: FitModel = FitModel.ELLIPSOID,
    heading_uncertainty_deg: float | None = None,
) -> Calibration:
    """Build a :class:`Calibration` (raises CalibrationError for a bad ellipsoid)."""
    if field_strength is None:
        f, units = ellipsoid.mean_radius, "raw"
    else:
        f = float(field_strength)
    kkt = np.linalg.inv(ellipsoid.shape) / (f * f)
    seed = seed_from_kkt(kkt)
    if convention == "seed":
        matrix = k_inverse(seed)
    else:
        matrix = f * symmetric_sqrt(ellipsoid.shape)
    return Calibration(
        offset=ellipsoid.center,
        matrix=matrix,
        field_strength=f,
        units=units,
        convention=convention,
        seed_model=seed,
        quality=quality,
        model=model,
        heading_uncertainty_deg=heading_uncertainty_deg,
    )
