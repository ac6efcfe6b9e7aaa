"""The seed paper's error model (Li Yong et al. 2012) with its two misprints corrected.

    raw = K h + g + noise,   K = diag(kx, ky, kz) N(alpha, beta, gamma)

    N = [[cos a,          0,              sin a],
         [sin b cos g,    cos b cos g,    sin g],
         [0,              0,              1    ]]

The paper prints ``sin b cos a`` in row 2 of N; only ``sin b cos g`` makes its own
eq. (9) exact (every row of N is then a unit vector). Its eq. (10) has two more
misprints; :func:`k_inverse` gives the corrected closed form, with
K^-1[1][1] = sec b sec g / ky and K^-1[1][2] = (tan a tan b - sec b tan g) / kz.

Eq. (9): with M = K K^T (known from the fitted ellipsoid, M = A^-1 / F^2 for the
ellipsoid (x-g)^T A (x-g) = 1 and field strength F):
    kx = sqrt(M11), ky = sqrt(M22), kz = sqrt(M33)
    sin a = M13 / (kx kz),  sin g = M23 / (ky kz)
    sin b = (M12 / (kx ky) - sin a sin g) / (cos a cos g)
"""

from __future__ import annotations

import math

import numpy as np

from .types import CalibrationError, SeedModel


def n_matrix(alpha_deg: float, beta_deg: float, gamma_deg: float) -> np.ndarray:
    """The non-orthogonality matrix N(alpha, beta, gamma) of the paper (unitless)."""
    a, b, g = (math.radians(v) for v in (alpha_deg, beta_deg, gamma_deg))
    return np.array(
        [
            [math.cos(a), 0.0, math.sin(a)],
            [math.sin(b) * math.cos(g), math.cos(b) * math.cos(g), math.sin(g)],
            [0.0, 0.0, 1.0],
        ]
    )


def k_matrix(model: SeedModel) -> np.ndarray:
    """K = diag(kx, ky, kz) N: maps the true field (field units) to raw units."""
    n = n_matrix(model.alpha_deg, model.beta_deg, model.gamma_deg)
    return np.diag([model.kx, model.ky, model.kz]) @ n


def k_inverse(model: SeedModel) -> np.ndarray:
    """Closed-form K^-1 (the paper's eq. (10), corrected): raw units -> field units."""
    a, b, g = (math.radians(v) for v in (model.alpha_deg, model.beta_deg, model.gamma_deg))
    kx, ky, kz = model.kx, model.ky, model.kz
    sec_a, sec_b, sec_g = 1.0 / math.cos(a), 1.0 / math.cos(b), 1.0 / math.cos(g)
    ta, tb, tg = math.tan(a), math.tan(b), math.tan(g)
    return np.array(
        [
            [sec_a / kx, 0.0, -ta / kz],
            [-sec_a * tb / kx, sec_b * sec_g / ky, (ta * tb - sec_b * tg) / kz],
            [0.0, 0.0, 1.0 / kz],
        ]
    )


def seed_from_kkt(m: np.ndarray) -> SeedModel:
    """The paper's eq. (9): kx..kz and alpha, beta, gamma from M = K K^T.

    Raises CalibrationError when M is not a valid (positive definite) K K^T.
    """
    m = np.asarray(m, dtype=float)
    d = np.diag(m)
    if not np.all(np.isfinite(m)) or np.any(d <= 0):
        raise CalibrationError("K K^T must be finite with a positive diagonal")
    kx, ky, kz = np.sqrt(d)
    sin_a = m[0, 2] / (kx * kz)
    sin_g = m[1, 2] / (ky * kz)
    if abs(sin_a) >= 1 or abs(sin_g) >= 1:
        raise CalibrationError("K K^T is not positive definite (|sin alpha| or |sin gamma| >= 1)")
    cos_a, cos_g = math.sqrt(1 - sin_a**2), math.sqrt(1 - sin_g**2)
    sin_b = (m[0, 1] / (kx * ky) - sin_a * sin_g) / (cos_a * cos_g)
    if abs(sin_b) >= 1:
        raise CalibrationError("K K^T is not positive definite (|sin beta| >= 1)")
    return SeedModel(
        kx=float(kx),
        ky=float(ky),
        kz=float(kz),
        alpha_deg=math.degrees(math.asin(sin_a)),
        beta_deg=math.degrees(math.asin(sin_b)),
        gamma_deg=math.degrees(math.asin(sin_g)),
    )


#: The paper's experiment values (kx..kz in V/nT, angles in degrees, offset in V).
PAPER_MODEL = SeedModel(
    kx=0.2816e-4, ky=0.2808e-4, kz=0.2794e-4,
    alpha_deg=1.7547, beta_deg=-0.8295, gamma_deg=-0.1576,
)
PAPER_OFFSET_V = (2.4576, 2.5653, 2.6989)
