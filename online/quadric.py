"""The quadric x^T A x + 2 x^T [p q r]^T + c = 0 in normalised coordinates.

Samples are centred and scaled before anything else, u = (x - x0) / s, so raw
counts in the thousands and uT are handled alike. The quadric is normalised by
trace(A) = 3, which keeps every ellipsoid representable (an ellipsoid has
trace(A) > 0) and is invariant to rotation. With A = I + D, trace(D) = 0:

    Q(u) = |u|^2 + phi(u)^T theta,
    phi(u) = [ux^2 - uz^2, uy^2 - uz^2, 2 ux uy, 2 ux uz, 2 uy uz, 2 ux, 2 uy, 2 uz, 1]
    theta  = [d_xx, d_yy, d_xy, d_xz, d_yz, p, q, r, c]

so fitting is linear least squares on the algebraic residual Q(u). The
information is kept in augmented form: psi(u) = [phi(u); |u|^2], v = [theta; 1],
Q(u) = psi(u)^T v and the cost of theta is v^T Z v with Z = sum psi psi^T.

Fit models are linear subspaces theta = S phi (see :func:`subspace`).
"""

from __future__ import annotations

import numpy as np

from .types import Ellipsoid, FitModel, Reason

N_THETA = 9
N_AUG = 10
#: Index of the constant term of psi (psi_8 = 1): Z[I_ONE, I_ONE] is the weight of the
#: samples in Z (their effective count under forgetting).
I_ONE = 8


def design(u: np.ndarray) -> np.ndarray:
    """Augmented design rows psi(u), (N, 10), for normalised samples u (N, 3)."""
    u = np.asarray(u, dtype=float).reshape(-1, 3)
    x, y, z = u[:, 0], u[:, 1], u[:, 2]
    xx, yy, zz = x * x, y * y, z * z
    out = np.empty((u.shape[0], N_AUG))
    out[:, 0] = xx - zz
    out[:, 1] = yy - zz
    out[:, 2] = 2.0 * x * y
    out[:, 3] = 2.0 * x * z
    out[:, 4] = 2.0 * y * z
    out[:, 5] = 2.0 * x
    out[:, 6] = 2.0 * y
    out[:, 7] = 2.0 * z
    out[:, 8] = 1.0
    out[:, 9] = xx + yy + zz
    return out


def information(u: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """sum_k w_k psi(u_k) psi(u_k)^T (10, 10) for normalised samples u (N, 3).

    Same as ``design(u).T @ design(u)`` but builds the design rows transposed
    (one contiguous row per coefficient), which is several times faster.
    """
    u = np.asarray(u, dtype=float).reshape(-1, 3)
    x, y, z = u[:, 0], u[:, 1], u[:, 2]
    pt = np.empty((N_AUG, u.shape[0]))
    np.multiply(x, x, out=pt[9])
    np.multiply(z, z, out=pt[7])
    np.subtract(pt[9], pt[7], out=pt[0])
    np.multiply(y, y, out=pt[1])
    pt[9] += pt[1]
    pt[9] += pt[7]
    pt[1] -= pt[7]
    np.multiply(x, 2.0 * y, out=pt[2])
    np.multiply(x, 2.0 * z, out=pt[3])
    np.multiply(y, 2.0 * z, out=pt[4])
    np.multiply(x, 2.0, out=pt[5])
    np.multiply(y, 2.0, out=pt[6])
    np.multiply(z, 2.0, out=pt[7])
    pt[8] = 1.0
    if weights is None:
        return pt @ pt.T
    return (pt * weights) @ pt.T


# d psi / d u along axis a is linear in u: _DPSI_C[a] @ u + _DPSI_D[a] (10,)
_DPSI_C = np.zeros((3, N_AUG, 3))
_DPSI_D = np.zeros((3, N_AUG))
for _a, _rows in enumerate((
    {0: (2, 0, 0), 2: (0, 2, 0), 3: (0, 0, 2), 9: (2, 0, 0)},
    {1: (0, 2, 0), 2: (2, 0, 0), 4: (0, 0, 2), 9: (0, 2, 0)},
    {0: (0, 0, -2), 1: (0, 0, -2), 3: (2, 0, 0), 4: (0, 2, 0), 9: (0, 0, 2)},
)):
    for _r, _v in _rows.items():
        _DPSI_C[_a, _r] = _v
    _DPSI_D[_a, 5 + _a] = 2.0


def _noise_information_slow(z: np.ndarray) -> np.ndarray:
    n, s1, s2 = moments(z)
    out = np.zeros((N_AUG, N_AUG))
    for c, d in zip(_DPSI_C, _DPSI_D, strict=True):
        cs = c @ s1
        out += c @ s2 @ c.T + np.outer(cs, d) + np.outer(d, cs) + n * np.outer(d, d)
    s_psi = z[:, 8]  # sum w psi
    out[:, 9] += 3.0 * s_psi
    out[9, :] += 3.0 * s_psi
    return out


def noise_information(z: np.ndarray) -> np.ndarray:
    """The noise part of Z per unit noise variance, N (10, 10).

    For samples u + n with isotropic noise of variance sigma^2 per axis (normalised
    units), E[Z] = Z_clean + sigma^2 N + O(sigma^4), with
    N = sum_k w_k (J_k J_k^T + h psi_k^T + psi_k h^T), J_k = d psi / d u at u_k
    (10, 3) and h = E[psi(u + n) - psi(u)] / sigma^2 = 3 e_9 (the |u|^2 entry).
    J is linear in u, so N is a fixed linear map of the first and second moments
    of the samples, i.e. of the column sum w psi that Z holds (:func:`moments`):
    no per-sample work. Evaluated at the noisy samples the error is O(sigma^4).
    """
    return _NOISE_MAP @ z[:, 8]


def debiased(z: np.ndarray, z_data: np.ndarray, rounds: int,
             theta: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Z with the noise bias removed (hyper-accurate least squares), and sigma^2.

    The algebraic fit of noisy samples is biased at O(sigma^2): the noise adds
    sigma^2 N to Z (:func:`noise_information`). On a partial sphere this bias
    moves the centre along the covered cap (it trades for the radius), and it was
    the largest error of the online fit on a hemisphere. sigma^2 is estimated from
    the ellipsoid fit's own residual, sigma^2 = v^T Z_data v / v^T N v (the
    noise-induced cost), ``rounds`` times, each on the corrected fit. ``z`` is the
    information to correct (prior included), ``z_data`` the samples' part (the
    prior's ideal samples carry no noise); ``theta``, when given, is the ellipsoid
    solution of ``z`` (saves the first solve). Returns (z, 0.0) unchanged when the
    correction cannot be made (singular, no positive estimate).
    """
    if rounds <= 0:
        return z, 0.0
    nz = noise_information(z_data)
    zc, sigma2 = z, 0.0
    for i in range(rounds):
        if i > 0 or theta is None:
            try:
                theta, _, _ = solve(zc, FitModel.ELLIPSOID)
            except np.linalg.LinAlgError:
                return z, 0.0
        v = np.append(theta, 1.0)
        den = float(v @ nz @ v)
        s2 = float(v @ z_data @ v) / den if den > 0 else 0.0
        if not (np.isfinite(s2) and s2 > 0):
            return z, 0.0
        sigma2 = s2
        zc = z - sigma2 * nz
    return zc, sigma2


def theta_to_quadric(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(A, b, c) of the normalised quadric from theta (trace(A) = 3)."""
    d_xx, d_yy, d_xy, d_xz, d_yz, p, q, r, c = (float(v) for v in theta)
    a = np.array(
        [
            [1.0 + d_xx, d_xy, d_xz],
            [d_xy, 1.0 + d_yy, d_yz],
            [d_xz, d_yz, 1.0 - d_xx - d_yy],
        ]
    )
    return a, np.array([p, q, r]), c


def quadric_to_theta(a: np.ndarray, b: np.ndarray, c: float) -> np.ndarray:
    """theta of a quadric (A, b, c); the quadric is rescaled to trace(A) = 3."""
    k = 3.0 / float(np.trace(a))
    a, b, c = a * k, np.asarray(b) * k, c * k
    return np.array(
        [a[0, 0] - 1.0, a[1, 1] - 1.0, a[0, 1], a[0, 2], a[1, 2], b[0], b[1], b[2], c]
    )


def subspace(model: FitModel) -> np.ndarray:
    """Basis S (9, k) with theta = S phi for each fit model.

    ELLIPSOID: all 9 coefficients. PLANE: D has only a horizontal part
    (d_xz = d_yz = 0, d_yy = -d_xx so A_zz = 1): 6 coefficients. SPHERE: D = 0: 4.
    """
    eye = np.eye(N_THETA)
    if model is FitModel.ELLIPSOID:
        return eye
    if model is FitModel.SPHERE:
        return eye[:, 5:]
    horiz = np.zeros((N_THETA, 1))
    horiz[0, 0], horiz[1, 0] = 1.0, -1.0
    return np.hstack([horiz, eye[:, 2:3], eye[:, 5:]])


def solve(
    z: np.ndarray, model: FitModel, fixed: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares theta in a model's subspace from the augmented information Z.

    theta = S phi + fixed (``fixed`` is an optional constant part, (9,)). Returns
    (theta (9,), reduced information (k, k), minimum cost). Raises
    numpy.linalg.LinAlgError when the reduced information is singular.
    """
    s = subspace(model)
    zff_full = z[:N_THETA, :N_THETA]
    zf1 = z[:N_THETA, N_THETA]
    const = float(z[N_THETA, N_THETA])
    if fixed is not None:
        zf1 = zf1 + zff_full @ fixed
        const += float(fixed @ (zff_full @ fixed) + 2.0 * fixed @ z[:N_THETA, N_THETA])
    zff = s.T @ zff_full @ s
    rhs = s.T @ zf1
    chol = np.linalg.cholesky(zff)
    phi = -np.linalg.solve(chol.T, np.linalg.solve(chol, rhs))
    cost = const + float(rhs @ phi)
    theta = s @ phi if fixed is None else s @ phi + fixed
    return theta, zff, max(cost, 0.0)


def ellipsoid_from_theta(
    theta: np.ndarray, x0: np.ndarray, scale: float
) -> tuple[Ellipsoid | None, str]:
    """The raw-space ellipsoid of theta, or (None, reason text) when it is not one."""
    e, _, why = check_ellipsoid(theta, x0, scale)
    return e, why


def check_ellipsoid(
    theta: np.ndarray, x0: np.ndarray, scale: float
) -> tuple[Ellipsoid | None, Reason | None, str]:
    """The raw-space ellipsoid of theta, or (None, reason, detail) when it is not one.

    The reason is found here, where the test fails: NOT_FINITE (a coefficient is
    NaN or infinite), NOT_POSITIVE_DEFINITE (Cholesky of A fails),
    RADIUS_NOT_POSITIVE (the implied radius^2 is not positive).
    """
    a, b, c = theta_to_quadric(theta)
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and np.isfinite(c)):
        return None, Reason.NOT_FINITE, "not finite"
    try:
        np.linalg.cholesky(a)
    except np.linalg.LinAlgError:
        eig = np.linalg.eigvalsh(a)
        eig_text = np.array2string(eig, precision=3)
        return None, Reason.NOT_POSITIVE_DEFINITE, (
            f"not positive definite (eigenvalues of A {eig_text})")
    center_u = -np.linalg.solve(a, b)
    rho2 = float(center_u @ a @ center_u - c)
    if not rho2 > 0:
        return None, Reason.RADIUS_NOT_POSITIVE, (
            f"radius not positive (implied radius^2 {rho2:.3g})")
    center = np.asarray(x0, dtype=float) + scale * center_u
    return Ellipsoid(center, a / (scale * scale * rho2)), None, ""


def ellipsoid_to_theta(e: Ellipsoid, x0: np.ndarray, scale: float) -> np.ndarray:
    """theta (normalised coordinates x0, scale) of a raw-space ellipsoid."""
    cu = (e.center - np.asarray(x0, dtype=float)) / scale
    a = e.shape * scale * scale
    b = -a @ cu
    c = float(cu @ a @ cu) - 1.0
    return quadric_to_theta(a, b, c)


def moments(z: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(weight N, sum u (3,), sum u u^T (3, 3)) of the samples in Z (psi_8 = 1)."""
    s = z[:, 8]
    szz = (s[9] - s[0] - s[1]) / 3.0
    sxx, syy = s[0] + szz, s[1] + szz
    s2 = np.array(
        [[sxx, s[2] / 2, s[3] / 2], [s[2] / 2, syy, s[4] / 2], [s[3] / 2, s[4] / 2, szz]]
    )
    return float(s[8]), s[5:8] / 2.0, s2


# Fixed well-spread points used to express one normalisation in another.
_PROBE = np.random.default_rng(12345).uniform(-1.0, 1.0, size=(24, 3))


def renormalisation(
    x0_old: np.ndarray, s_old: float, x0_new: np.ndarray, s_new: float
) -> np.ndarray:
    """Matrix L (10, 10) with psi(u_old) = L psi(u_new) for the same raw point.

    The augmented information transforms as Z_new = L^-1 Z_old L^-T (psi is a
    basis of quadratic polynomials, so the map is linear and exact).
    """
    x = np.asarray(x0_new, dtype=float) + s_new * _PROBE
    p_old = design((x - np.asarray(x0_old, dtype=float)) / s_old)
    p_new = design(_PROBE)
    sol, *_ = np.linalg.lstsq(p_new, p_old, rcond=None)
    return sol.T


def transform_information(z: np.ndarray, lmat: np.ndarray) -> np.ndarray:
    """Z_new = L^-1 Z L^-T, kept symmetric."""
    li = np.linalg.inv(lmat)
    zn = li @ z @ li.T
    return 0.5 * (zn + zn.T)


def _noise_map() -> np.ndarray:
    """(10, 10, 10): N = map @ z[:, 8] (N is linear in the column sum w psi)."""
    out = np.empty((N_AUG, N_AUG, N_AUG))
    for k in range(N_AUG):
        z = np.zeros((N_AUG, N_AUG))
        z[k, 8] = z[8, k] = 1.0
        out[:, :, k] = _noise_information_slow(z)
    return out


_NOISE_MAP = _noise_map()
