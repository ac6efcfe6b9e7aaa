"""Observability of a fit: which offset/radius combinations the data do not determine,
and the dip prior that pins the classic one (the vertical offset of a level ring).

A fit model is solved in the quadric coefficients theta = S phi (:mod:`online.quadric`);
what a user cares about is the offset and the field radius. The information of
the coefficients, ``zff`` (k, k), is mapped to the physical parameters

    p = (shape terms of the model, centre / rho (3), log rho)

(centre and radius rho in the normalised coordinates, so p is dimensionless), and
scaled to the relative magnitude residual |m|/F - 1 (the algebraic residual of a
sample near the quadric is 2 rho^2 times it). The shape terms are marginalised
(Schur complement) and the 4 x 4 information left is eigen-analysed: its smallest
eigenvalue per sample, lambda_min / n, is the mean square change of |m|/F per unit
move of the weakest (offset, radius) combination, so

    excitation = sqrt(lambda_min / n)

says how much the data see that combination at all (independent of the noise and
of the number of samples: more samples of the same attitudes never make it
observable). Measured on simulated recordings (tools: /tmp-free, see
docs/design.md "Observability"): level drives with tilt <= 5 deg 0.4-1.6 %, a full
yaw with +-20 deg of tilt 7.6 %, a quarter turn with +-28 deg 4.4-5.4 %, figure-8
18 %, tumble 48 %. The weakest direction of a level ring is (vertical offset,
radius) with weights about (0.8, 0.6): moving the centre along body z and the
radius together leaves a horizontal ring on the sphere.

The dip prior (:func:`dip_pinned_centre_z`): with the field inclination known, the
vertical component of the corrected field of a level vehicle is F sin(I), so the
centre's z is the samples' mean z less tan(I) times the horizontal radius (in the
model's own metric); the model is then solved again with that centre z fixed
(linear: for the sphere and the plane models A is block diagonal, centre_z =
-r / A_zz). The field strength adds nothing here: the fitted matrix is scaled to F
whatever the raw units, so |m| = F holds by construction; only the dip carries
information about the geometry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import quadric
from .types import FitModel

#: Names of the physical (offset, radius) parameters, in the order of the direction.
PARAMETER_NAMES = ("offset x", "offset y", "offset z", "field radius")
#: A parameter takes part in a weak combination when its weight in the unit
#: eigenvector is at least this (an eighth of the squared norm).
_PART = 0.35


@dataclass(frozen=True, slots=True)
class Observability:
    """How well the data determine the offset and radius of one fit.

    ``excitation``: RMS change of |m|/F per unit (relative) move of the weakest
    offset/radius combination (see module). ``direction``: that combination, a unit
    vector over :data:`PARAMETER_NAMES`. ``vertical``: the offset's part of it lies
    mostly along body z (the classic level-ring case).
    """

    excitation: float
    direction: tuple[float, float, float, float]

    @property
    def vertical(self) -> bool:
        off = np.abs(np.asarray(self.direction[:3]))
        return bool(off[2] >= off.max() and off[2] >= _PART)

    @property
    def names(self) -> str:
        """The parameters that make up the weakest combination, e.g. "offset z, field radius"."""
        d = np.abs(np.asarray(self.direction))
        parts = [n for n, w in zip(PARAMETER_NAMES, d, strict=True) if w >= _PART]
        return ", ".join(parts) if parts else PARAMETER_NAMES[int(np.argmax(d))]


def _constant_derivatives() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """dA, db, dc0 / d theta (9, 3, 3), (9, 3), (9,): constant (A is linear in theta,
    trace(A) = 3 kept: A_zz = 1 - d_xx - d_yy)."""
    da = np.zeros((quadric.N_THETA, 3, 3))
    da[0, 0, 0], da[0, 2, 2] = 1.0, -1.0
    da[1, 1, 1], da[1, 2, 2] = 1.0, -1.0
    for k, (i, j) in zip((2, 3, 4), ((0, 1), (0, 2), (1, 2)), strict=True):
        da[k, i, j] = da[k, j, i] = 1.0
    db = np.zeros((quadric.N_THETA, 3))
    db[5:8] = np.eye(3)
    dc0 = np.zeros(quadric.N_THETA)
    dc0[8] = 1.0
    return da, db, dc0


_DA, _DB, _DC0 = _constant_derivatives()
_SUBSPACE = {m: quadric.subspace(m) for m in FitModel}


def _centre_radius_jacobian(theta: np.ndarray) -> tuple[np.ndarray, float]:
    """d (centre / rho, log rho) / d theta (4, 9), and rho, in closed form.

    With centre c = -A^-1 b and rho^2 = c^T A c - c0: dc = -A^-1 (dA c + db) and
    d rho^2 = -c^T dA c - 2 c^T db - dc0. Raises ValueError when rho^2 <= 0.
    """
    a, b, c0 = quadric.theta_to_quadric(theta)
    cu = -np.linalg.solve(a, b)
    rho2 = float(cu @ a @ cu - c0)
    if not rho2 > 0:
        raise ValueError("radius not positive")
    rho = math.sqrt(rho2)
    da_c = _DA @ cu  # (9, 3)
    dcu = -np.linalg.solve(a, (da_c + _DB).T)  # (3, 9)
    drho2 = -(da_c @ cu) - 2.0 * (_DB @ cu) - _DC0
    drho = drho2 / (2.0 * rho)
    jac = np.empty((4, quadric.N_THETA))
    jac[:3] = dcu / rho - np.outer(cu, drho) / rho2
    jac[3] = drho / rho
    return jac, rho


def analyse(theta: np.ndarray, zff: np.ndarray, weight: float,
            model: FitModel) -> Observability | None:
    """The weakest offset/radius combination of a solved fit (see module).

    ``theta`` (9,) the solution, ``zff`` (k, k) the model's information of its
    coefficients (from :func:`online.quadric.solve`), ``weight`` the samples'
    weight in it. The marginal covariance of p = (centre / rho, log rho) is
    J C J^T with C the coefficients' covariance per unit residual variance
    (4 rho^4 zff^-1: the relative magnitude residual is the algebraic one over
    2 rho^2); its largest eigenvalue is the inverse of the smallest marginal
    information. None when the quadric has no positive radius or zff is singular.
    """
    s = _SUBSPACE[model]
    try:
        jac, rho = _centre_radius_jacobian(theta)
        cov = np.linalg.inv(zff) * (4.0 * rho**4)
    except (ValueError, np.linalg.LinAlgError):
        return None
    js = jac @ s
    cg = js @ cov @ js.T
    w, v = np.linalg.eigh(0.5 * (cg + cg.T))
    if not (np.all(np.isfinite(w)) and w[-1] > 0 and weight > 0):
        return None
    vec = v[:, -1] * (1.0 if v[2, -1] >= 0 else -1.0)
    return Observability(1.0 / math.sqrt(weight * float(w[-1])),
                         tuple(float(x) for x in vec))


def _horizontal_moments(z: np.ndarray, theta: np.ndarray):
    """The sample moments of information ``z`` about the centre of quadric ``theta``
    (normalised units): (n, mean, second moments, covariance, A, centre,
    mean |W_h (u_h - c_h)|^2), the last the horizontal part through A's 2x2 block;
    None when the moments are empty."""
    n, su, s2 = quadric.moments(z)
    if not n > 0:
        return None
    a, b, _ = quadric.theta_to_quadric(theta)
    cu = -np.linalg.solve(a, b)
    mean = su / n
    cov = s2 / n - np.outer(mean, mean)
    ah = a[:2, :2]
    dh = mean[:2] - cu[:2]
    hh = float(np.sum(ah * cov[:2, :2]) + dh @ ah @ dh)
    return n, mean, s2, cov, a, cu, hh


def dip_pinned_centre_z(z: np.ndarray, theta: np.ndarray, inclination_deg: float,
                        moments: np.ndarray | None = None) -> float | None:
    """Centre z (normalised units) that gives the corrected field the dip
    ``inclination_deg``, the horizontal part of ``theta`` and a nominal z scale kept.

    With W_h = A_h^(1/2) (A's horizontal block; A_zz = 1, the plane model's nominal
    z) and an unknown common scale s, the corrected field is
    c = s (W_h (u_h - c_h), u_z - centre_z). Two averages fix (s, centre_z):

        dip:        s mean(d . c') = sin(I),   c' = (W_h (u_h - c_h), u_z - centre_z)
        magnitude:  s^2 mean(|c'|^2) = 1,

    d the body-frame down direction: from the accelerometer moments ``moments``
    (:mod:`online.accel_moments`) when given, so tilts do not bias the dip, else
    (0, 0, 1), a level vehicle. Eliminating s leaves a quadratic in centre_z; the
    root whose vertical component has the sign of sin(I) is taken (for a level ring
    it is centre_z = mean z - tan(I) |c'_h|). Returns None when the moments are
    empty or there is no such root.
    """
    from .accel_moments import I_ONE, q_index
    from .extraction import symmetric_sqrt

    hm = _horizontal_moments(z, theta)
    if hm is None:
        return None
    n, mean, s2, cov, a, cu, hh = hm
    ah = a[:2, :2]
    z1, z2 = float(mean[2]), float(s2[2, 2] / n)
    if not np.all(np.linalg.eigvalsh(ah) > 0):
        return None  # the horizontal part is no ellipse: nothing to pin
    if moments is not None and moments[I_ONE, I_ONE] > 0:
        na = float(moments[I_ONE, I_ONE])
        m = moments[I_ONE] / na  # means of q: d_i u_j, d_i, 1
        wh = symmetric_sqrt(ah)
        p_h = 0.0  # mean (d_x c'_x + d_y c'_y)
        for i in range(2):
            for j in range(2):
                p_h += wh[i, j] * (m[q_index(i, j)] - cu[j] * m[9 + i])
        zd, dz = float(m[q_index(2, 2)]), float(m[11])
    else:
        p_h, zd, dz = 0.0, z1, 1.0
    sin_i = math.sin(math.radians(inclination_deg))
    # (p_h + zd - dz x)^2 = sin^2 I (hh + z2 - 2 z1 x + x^2), x = centre_z
    e = p_h + zd
    qa = dz * dz - sin_i * sin_i
    qb = -2.0 * e * dz + 2.0 * sin_i * sin_i * z1
    qc = e * e - sin_i * sin_i * (hh + z2)
    disc = qb * qb - 4.0 * qa * qc
    if not (hh > 0 and disc >= 0 and qa != 0):
        return None
    roots = ((-qb + math.sqrt(disc)) / (2 * qa), (-qb - math.sqrt(disc)) / (2 * qa))
    ok = [x for x in roots if (e - dz * x) * sin_i > 0]
    if not ok:
        return None
    return float(min(ok, key=lambda x: abs(x - z1)))


def solve_with_centre_z(z: np.ndarray, model: FitModel, centre_z: float,
                        fixed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares theta of ``model`` with the centre's z fixed at ``centre_z``.

    For the sphere and the plane models A has no xz/yz terms, so centre_z = -r / A_zz:
    fixing it fixes r once A_zz is known. A_zz comes from ``fixed`` (the tilt-aided
    plane fixes d_xx + d_yy) or is the nominal 1. Returns (theta, reduced information).
    Raises numpy.linalg.LinAlgError when singular, ValueError for the full ellipsoid.
    """
    if model is FitModel.ELLIPSOID:
        raise ValueError("the full ellipsoid couples the centre's z to d_xz, d_yz")
    base = np.zeros(quadric.N_THETA) if fixed is None else np.asarray(fixed, dtype=float).copy()
    a_zz = 1.0 - base[0] - base[1]
    base[7] = -a_zz * centre_z
    s = quadric.subspace(model)
    keep = [i for i in range(s.shape[1]) if s[7, i] == 0.0]  # all but the r column
    # solve in the model's subspace without the r column, r (and the rest of base) fixed
    s_red = s[:, keep]
    zff_full = z[: quadric.N_THETA, : quadric.N_THETA]
    zf1 = z[: quadric.N_THETA, quadric.N_THETA] + zff_full @ base
    zff = s_red.T @ zff_full @ s_red
    chol = np.linalg.cholesky(zff)
    phi = -np.linalg.solve(chol.T, np.linalg.solve(chol, s_red.T @ zf1))
    return s_red @ phi + base, zff




def tilt_from_field(z: np.ndarray, theta: np.ndarray) -> float | None:
    """Tilt seen (deg), estimated from the field alone (no accelerometer): the spread of
    the corrected vertical component against the horizontal radius.

    A vehicle tilted by t at a random heading moves c_z by up to H sin(t); twice the
    standard deviation of c_z over the samples, against H, stands in for the largest
    tilt (an estimate: a slope always faced the same way reads as less). None when the
    moments are empty.
    """
    hm = _horizontal_moments(z, theta)
    if hm is None:
        return None
    _, _, _, cov, a, _, h2 = hm
    vz = float(a[2, 2]) * max(float(cov[2, 2]), 0.0)
    if not h2 > 0:
        return None
    return math.degrees(math.asin(min(1.0, 2.0 * math.sqrt(vz / h2))))


__all__ = ["PARAMETER_NAMES", "Observability", "analyse", "dip_pinned_centre_z",
           "solve_with_centre_z", "tilt_from_field"]
