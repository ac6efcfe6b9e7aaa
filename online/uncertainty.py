"""Per-sample covariance of the compensated field and its heading, from what the fit knows.

The derivation is in ``docs/uncertainty.md``. In short, for a body-frame field
``m = A c`` (``A`` the magnetometer-to-body alignment, ``c = M (raw - g)`` the
corrected field in the unit of F):

- **calibration** (systematic, the same error for every sample at the same
  attitude): the fit's coefficient covariance, taken along its principal axes as
  K one-sigma steps ``theta_k``; each step is another calibration, and at a given
  ``c`` it moves the field by ``dc_k = (W_k W_0^-1 - I) c + F W_k (c_0 - c_k)``
  (``W``, ``c`` the unit map and centre of each quadric). Stacked as ``D`` (K, 3,
  4) acting on ``[c, 1]``: ``Sigma_cal(c) = sum_k dc_k dc_k^T``, evaluated at the
  sample's own field, so at its own attitude;
- **alignment** (systematic): a small rotation error ``dphi`` of ``A`` with
  1-sigma per axis from the record's ``alignment.sigma_deg`` moves ``m`` by
  ``dphi x m``: ``Sigma_al = [m]x diag(sigma^2) [m]x^T``; without an estimated
  alignment a stated prior (``unaligned_sigma_deg``) stands in;
- **measurement noise** (white): per axis ``sigma_n = fit_error * F`` (the fit's
  relative RMS residual is the noise along the field, and white noise is
  isotropic): ``Sigma_n = sigma_n^2 I``.

A heading is a function of ``m`` and the tilt; its gradient (:func:`heading_gradient`)
carries each covariance into degrees. Pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import quadric
from .types import Calibration, FitModel

__all__ = [
    "CalibrationSpread",
    "alignment_covariance",
    "heading_gradient",
    "restricted_covariance",
    "spread_from_calibrator",
    "spread_from_fit",
]


@dataclass(frozen=True, slots=True, eq=False)
class CalibrationSpread:
    """One-sigma calibration alternatives as affine maps on the corrected field.

    ``d`` (K, 3, 4): the k-th alternative calibration moves a corrected field ``c``
    (unit of F, magnetometer axes) by ``d[k] @ [c, 1]``. ``Sigma_cal(c) = sum_k
    dc_k dc_k^T``. ``none()`` is the empty spread (a calibration taken as exact).
    """

    d: np.ndarray

    def __post_init__(self) -> None:
        d = np.array(self.d, dtype=float).reshape(-1, 3, 4)
        if not np.all(np.isfinite(d)):
            raise ValueError("calibration spread contains NaN or infinity")
        d.setflags(write=False)
        object.__setattr__(self, "d", d)

    @classmethod
    def none(cls) -> CalibrationSpread:
        return cls(np.zeros((0, 3, 4)))

    def covariance(self, c: np.ndarray) -> np.ndarray:
        """Sigma_cal (3, 3) at the corrected field c (3,), in the unit of F squared."""
        if self.d.shape[0] == 0:
            return np.zeros((3, 3))
        flat = self.d.reshape(-1, 4)
        dc = (flat[:, 0:3] @ c + flat[:, 3]).reshape(-1, 3)
        return dc.T @ dc


def _unit_map(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(centre (3,), W (3, 3) symmetric) with |W (u - centre)| = 1 on the quadric theta."""
    a, b, c = quadric.theta_to_quadric(theta)
    w, v = np.linalg.eigh(a)
    if not np.all(w > 0):
        return None
    cu = -np.linalg.solve(a, b)
    rho2 = float(cu @ a @ cu - c)
    if not rho2 > 0:
        return None
    return cu, (v * np.sqrt(w / rho2)) @ v.T


def spread_from_fit(theta: np.ndarray, covariance: np.ndarray, model: FitModel,
                    field_strength: float) -> CalibrationSpread:
    """The spread of a fit from its coefficients and their covariance.

    Parameters
    ----------
    theta : (9,) quadric coefficients in the fit's normalised units.
    covariance : (k, k) covariance of the model's k coefficients (``quadric.subspace``),
        e.g. ``OnlineCalibrator.covariance(model)``.
    model : the fit model (sets the subspace).
    field_strength : F, the unit the corrected field is in.

    The maps are in normalised units on both sides, so the normalisation (an
    isotropic scale and a shift) drops out: only the relative change of the unit
    map matters. Exact for the "symmetric" convention, whose matrix is the
    symmetric unit map scaled by F; for "seed" the spread is the same up to the
    rotation between the two conventions, which is ignored (a second-order effect).
    Raises ValueError when a one-sigma step is not an ellipsoid (then the fit is
    too uncertain to publish a linear spread: do not accept it).
    """
    cov = 0.5 * (covariance + covariance.T)
    w, v = np.linalg.eigh(cov)
    steps = quadric.subspace(model) @ (v * np.sqrt(np.clip(w, 0.0, None)))
    base = _unit_map(np.asarray(theta, dtype=float))
    if base is None:
        raise ValueError("the fit's quadric is not an ellipsoid")
    c0, w0 = base
    w0_inv = np.linalg.inv(w0)
    out = []
    for k in range(steps.shape[1]):
        alt = _unit_map(theta + steps[:, k])
        if alt is None:
            raise ValueError("a one-sigma step of the fit is not an ellipsoid: the fit "
                             "is too uncertain for a linear spread")
        ck, wk = alt
        dk = np.zeros((3, 4))
        dk[:, 0:3] = wk @ w0_inv - np.eye(3)
        dk[:, 3] = field_strength * (wk @ (c0 - ck))
        out.append(dk)
    return CalibrationSpread(np.array(out).reshape(-1, 3, 4))


def alignment_covariance(cal: Calibration, m_body: np.ndarray,
                         unaligned_sigma_deg: float) -> np.ndarray:
    """Sigma_al (3, 3) of the body field from the alignment's rotation uncertainty."""
    info = cal.extra.get("alignment") if cal.alignment is not None else None
    if info is not None and "sigma_deg" in info:
        sig = np.radians(np.asarray(info["sigma_deg"], dtype=float).reshape(3))
    else:
        sig = np.full(3, math.radians(unaligned_sigma_deg))
    k = np.array([[0.0, -m_body[2], m_body[1]], [m_body[2], 0.0, -m_body[0]],
                  [-m_body[1], m_body[0], 0.0]])
    return (k * sig**2) @ k.T


def restricted_covariance(cal: Calibration, c: np.ndarray, dip_deg: float,
                          sigma_rel: float) -> np.ndarray:
    """Sigma_model (3, 3) of a restricted fit (PLANE, SPHERE) at the corrected field c.

    A restricted model keeps the z row and column of the soft iron at their
    nominal values: the unfitted entries (1-sigma ``sigma_rel`` each, relative)
    move ``c`` by ``dc_x = e_xz c_z``, ``dc_y = e_yz c_z``, ``dc_z = e_zx c_x +
    e_zy c_y + e_zz c_z``. Around the attitudes the fit saw (level: ``c_z`` near
    ``F sin(dip)``) the fitted offset absorbs the constant part, so the x and y
    terms grow with the distance ``c_z - F sin(dip)`` from them. Zero for an
    ELLIPSOID (its full covariance is in the spread).
    """
    if cal.model is FitModel.ELLIPSOID:
        return np.zeros((3, 3))
    dz = float(c[2]) - cal.field_strength * math.sin(math.radians(dip_deg))
    s2 = sigma_rel * sigma_rel
    return np.diag([s2 * dz * dz, s2 * dz * dz, s2 * float(c @ c)])


def heading_gradient(m: np.ndarray, roll: float, pitch: float
                     ) -> tuple[float, np.ndarray, float, float, float]:
    """Heading and its derivatives at body field m (FRD) and tilt (rad).

    Returns (heading rad, d/dm (3,) rad per field unit, d/droll, d/dpitch (rad/rad),
    horizontal field magnitude). Heading = atan2(-h_y, h_x), ``CONVENTIONS.md``.
    """
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    t0 = np.array([cp, sr * sp, cr * sp])
    t1 = np.array([0.0, cr, -sr])
    hx = float(t0 @ m)
    hy = float(t1 @ m)
    hh = hx * hx + hy * hy
    hh = max(hh, 1e-300)
    # d psi = (h_y dh_x - h_x dh_y) / |h|^2
    g_m = (hy * t0 - hx * t1) / hh
    dhx_dr = float(np.array([0.0, cr * sp, -sr * sp]) @ m)
    dhy_dr = float(np.array([0.0, -sr, -cr]) @ m)
    dhx_dp = float(np.array([-sp, sr * cp, cr * cp]) @ m)
    g_r = (hy * dhx_dr - hx * dhy_dr) / hh
    g_p = (hy * dhx_dp) / hh
    return math.atan2(-hy, hx), g_m, g_r, g_p, math.sqrt(hh)


def spread_from_calibrator(calibrator: object, cal: Calibration) -> CalibrationSpread:
    """The spread of the fit behind ``cal``, read from an ``OnlineCalibrator``'s public API.

    Uses ``calibrator.information()`` (the coefficients) and
    ``calibrator.covariance(cal.model)``; call it when ``cal`` has just come into
    force (the information then is the one it was fitted on). Returns the empty
    spread when the calibrator cannot give one (e.g. a warm start without data).
    """
    z = calibrator.information()  # type: ignore[attr-defined]
    cov = calibrator.covariance(cal.model)  # type: ignore[attr-defined]
    if cov is None or not np.all(np.isfinite(z)):
        return CalibrationSpread.none()
    try:
        theta, _, _ = quadric.solve(z, cal.model)
        return spread_from_fit(theta, cov, cal.model, cal.field_strength)
    except (np.linalg.LinAlgError, ValueError):
        return CalibrationSpread.none()
