"""TWOSTEP (Alonso & Shuster 2002), the "complete linear" version: bias and D.

Written from R. Alonso and M. D. Shuster, "TWOSTEP: A fast robust algorithm for
attitude-independent magnetometer-bias determination" and "Complete linear
attitude-independent magnetometer calibration" (J. Astronaut. Sci. 50(4), 2002),
as summarised in ``../shared/notes/peers.md`` §5; our own numpy code.

Model: the measurement B_k (raw) satisfies ``(I + D) B_k - b = O A_k H_k + eps_k``
with D symmetric and |A_k H_k| = |H_k| = F (attitude independent: only the
reference field *magnitude* is used). Squaring gives the scalar measurement

    z_k = |B_k|^2 - F^2 = L_k theta - c^T (I + E)^-1 c + v_k,
    theta = (c, E),  c = (I + D) b,  E = 2 D + D^2,
    L_k = [2 B_k^T, -S_k],  S_k = (B1^2, B2^2, B3^2, 2 B1 B2, 2 B1 B3, 2 B2 B3),

where v_k has mean ``mu = sigma^2 tr(I + E)`` and variance
``sigma_k^2 ~ 4 sigma^2 |(I + D) h_k|^2`` (h_k the corrected field).

1. **Centred step**: subtracting the (weighted) averages removes the quartic term
   ``c^T (I + E)^-1 c`` and mu, leaving linear least squares for theta (weights
   equal: sigma_k is the same for every sample when D ~ 0 and |H_k| = F).
   With a *constant* reference magnitude F cancels from the centred equations,
   and so does the overall scale of I + E: ``(c, I + E) -> s (c, I + E)`` fits them
   equally well (the paper's spacecraft see |H_k| vary along the orbit, which
   fixes it; a vehicle on the ground never does). We therefore solve the centred
   step with ``trace(E) = 0`` and restore the scale from the uncentred mean
   equation, ``mean((B - g)^T (I + E) (B - g)) = F^2 + 3 sigma^2``, before step 2.
2. **Gauss-Newton** on the exact (uncentred) negative log-likelihood
   ``sum (z_k - mu - L_k theta + c^T (I + E)^-1 c)^2 / sigma_k^2`` from the centred
   estimate, with sigma_k^2 re-evaluated at every iterate, until the step's
   Fisher-weighted norm is below 1e-12 (or 50 iterations).

Then ``I + D = (I + E)^(1/2)`` (symmetric root; I + E must be positive definite),
offset ``(I + E)^-1 c`` and matrix ``I + D``.

Approximations: the data are first centred on their mean and scaled by
``F / rms|B - mean|`` (exact change of variables, for conditioning only; it makes
D small, as the paper assumes for its first-step weights). When ``noise_std`` is
not given, sigma is estimated from the centred step's residuals
(``var(v) ~ 4 sigma^2 F^2``); the paper takes the noise covariance as known.
"""

from __future__ import annotations

import math

import numpy as np

from . import CalibrationFailed, as_points, sqrtm_spd, sym_from6, sym_to6

_MAX_ITER = 50
_TOL = 1e-12
# theta = _TRACELESS @ phi: c free (3), E with E33 = -E11 - E22 (8 free in all)
_TRACELESS = np.zeros((9, 8))
_TRACELESS[:3, :3] = np.eye(3)
_TRACELESS[3, 3] = _TRACELESS[4, 4] = 1.0
_TRACELESS[5, 3] = _TRACELESS[5, 4] = -1.0
_TRACELESS[6:, 5:] = np.eye(3)


def _design(b: np.ndarray) -> np.ndarray:
    x, y, z = b.T
    s = np.column_stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z])
    return np.column_stack([2.0 * b, -s])


def _sym6_outer(g: np.ndarray) -> np.ndarray:
    return np.array([g[0] ** 2, g[1] ** 2, g[2] ** 2, 2 * g[0] * g[1], 2 * g[0] * g[2],
                     2 * g[1] * g[2]])


def fit(raw: np.ndarray, field_strength: float, noise_std: float | None = None,
        ) -> tuple[np.ndarray, np.ndarray, dict]:
    """TWOSTEP on raw samples. Returns (offset, matrix, info)."""
    pts = as_points(raw, 10, "TWOSTEP")
    f = float(field_strength)
    mu0 = pts.mean(axis=0)
    rms = float(np.sqrt(np.mean(np.sum((pts - mu0) ** 2, axis=1))))
    if not rms > 0:
        raise CalibrationFailed("TWOSTEP: all samples coincide")
    kappa = f / rms
    b = kappa * (pts - mu0)
    z = np.sum(b * b, axis=1) - f * f
    lmat = _design(b)
    # 1. centred step, trace(E) = 0 (see the module docstring), then the scale
    lc = lmat - lmat.mean(axis=0)
    zc = z - z.mean()
    red = lc @ _TRACELESS
    phi, _, rank, _ = np.linalg.lstsq(red, zc, rcond=None)
    if rank < 8:
        raise CalibrationFailed(f"TWOSTEP: centred design has rank {rank} < 8 (too little "
                                "attitude variety)")
    theta = _TRACELESS @ phi
    if noise_std is None:
        res = zc - red @ phi
        sigma2 = float(np.mean(res * res)) / (4.0 * f * f)
    else:
        sigma2 = (kappa * float(noise_std)) ** 2
    sigma2 = max(sigma2, 1e-30 * f * f)
    m0 = np.eye(3) + sym_from6(theta[3:])
    try:
        g0 = np.linalg.solve(m0, theta[:3])
    except np.linalg.LinAlgError as exc:
        raise CalibrationFailed("TWOSTEP: centred estimate has a singular I + E") from exc
    q = np.einsum("ij,jk,ik->i", b - g0, m0, b - g0)
    scale = (f * f + 3.0 * sigma2) / float(np.mean(q))
    if not scale > 0:
        raise CalibrationFailed("TWOSTEP: centred estimate is not an ellipsoid")
    m0 = scale * m0
    theta = np.concatenate([m0 @ g0, sym_to6(m0 - np.eye(3))])
    centred = theta.copy()
    # 2. Gauss-Newton on the exact likelihood
    eye6 = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    n_iter = 0
    converged = False
    for n_iter in range(1, _MAX_ITER + 1):  # noqa: B007
        c, e = theta[:3], sym_from6(theta[3:])
        m = np.eye(3) + e
        try:
            g = np.linalg.solve(m, c)
        except np.linalg.LinAlgError as exc:
            raise CalibrationFailed("TWOSTEP: I + E is singular") from exc
        mu = sigma2 * float(np.trace(m))
        r = z - mu - lmat @ theta + float(c @ g)
        try:
            d = sqrtm_spd(m, "TWOSTEP")
        except CalibrationFailed:
            d = np.eye(3)
        h = b @ d - (d @ g)  # corrected field (rows), (I + D) B - (I + D) g
        var = 4.0 * sigma2 * np.einsum("ij,ij->i", h @ d, h @ d) + 2.0 * sigma2 * sigma2 * float(
            np.trace(m @ m))
        w = 1.0 / np.maximum(var, 1e-300)
        jac = np.empty((len(z), 9))
        jac[:, :3] = -lmat[:, :3] + 2.0 * g
        jac[:, 3:] = -lmat[:, 3:] - _sym6_outer(g) - sigma2 * eye6
        fisher = jac.T @ (jac * w[:, None])
        try:
            step = -np.linalg.solve(fisher, jac.T @ (w * r))
        except np.linalg.LinAlgError as exc:
            raise CalibrationFailed("TWOSTEP: Fisher information is singular") from exc
        theta = theta + step
        if float(step @ fisher @ step) < _TOL:
            converged = True
            break
    c, e = theta[:3], sym_from6(theta[3:])
    m = np.eye(3) + e
    d = sqrtm_spd(m, "TWOSTEP: I + E")
    g = np.linalg.solve(m, c)
    offset = mu0 + g / kappa
    matrix = kappa * d
    if not (np.all(np.isfinite(offset)) and np.all(np.isfinite(matrix))):
        raise CalibrationFailed("TWOSTEP: result is not finite")
    info = {"iterations": n_iter, "converged": converged, "sigma": math.sqrt(sigma2) / kappa,
            "centred_theta": centred}
    return offset, matrix, info


def calibrate(raw: np.ndarray, accel: np.ndarray | None, field_strength: float, *,
              noise_std: float | None = None, **_options: object,
              ) -> tuple[np.ndarray, np.ndarray]:
    """TWOSTEP (centred step, then Gauss-Newton) on all samples."""
    offset, matrix, _ = fit(raw, field_strength, noise_std)
    return offset, matrix
