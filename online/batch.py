"""Batch reference fits of the magnetometer ellipsoid.

All functions take raw samples as an ``(N, 3)`` array in the sensor's own unit
("raw", for example counts, V or uT) and return an :class:`~online.types.Ellipsoid`
``(x - center)^T shape (x - center) = 1`` in the same unit. Internally every fit
works on centred and scaled points (sample mean subtracted, divided by the RMS
distance from the mean) and maps its result back, so raw counts in the thousands
are handled as well as values of order one.

- :func:`fit_sphere`: linear (Kasa) sphere fit, offset only.
- :func:`fit_ellipsoid_li_griffiths`: ellipsoid-specific algebraic fit of
  Q. Li and J. G. Griffiths, "Least squares ellipsoid specific fitting" (2004).
- :func:`refine_geometric`: nonlinear least squares on ``|W (m - b)| - 1``.
- :func:`fit_batch`: Li-Griffiths followed by the geometric refinement.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.optimize

from .types import CalibrationError, Ellipsoid

__all__ = [
    "MAX_AXIS_RATIO",
    "MIN_POINTS_ELLIPSOID",
    "MIN_POINTS_SPHERE",
    "fit_batch",
    "fit_ellipsoid_li_griffiths",
    "fit_sphere",
    "refine_geometric",
]

#: Fewest samples accepted by the ellipsoid fits (a quadric has 10 coefficients).
MIN_POINTS_ELLIPSOID = 10
#: Fewest samples accepted by the sphere fit (centre and radius: 4 unknowns).
MIN_POINTS_SPHERE = 4

#: Largest semi-axis ratio (condition number of W) a refined fit may have. Beyond
#: it W is treated as singular: the optimiser ran off to infinity along an axis,
#: which is what happens on data from an open quadric (hyperboloid, cylinder).
MAX_AXIS_RATIO = 1e3

#: Li-Griffiths constraint parameter: k J - I^2 = 1 with k = 4.
_LG_K = 4.0

# Index pairs of the 6 free entries of a symmetric 3x3 matrix: diagonal, then
# (0, 1), (0, 2), (1, 2).
_SYM_ROWS = np.array([0, 1, 2, 0, 0, 1])
_SYM_COLS = np.array([0, 1, 2, 1, 2, 2])


def _check_points(points: np.ndarray, minimum: int, what: str) -> np.ndarray:
    """Return ``points`` as a float ``(N, 3)`` array or raise CalibrationError."""
    try:
        pts = np.asarray(points, dtype=float)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{what}: points are not numeric: {exc}") from exc
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise CalibrationError(f"{what}: points must have shape (N, 3), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        bad = int(np.count_nonzero(~np.all(np.isfinite(pts), axis=1)))
        raise CalibrationError(f"{what}: {bad} of {len(pts)} points contain NaN or infinity")
    if len(pts) < minimum:
        raise CalibrationError(f"{what}: needs at least {minimum} points, got {len(pts)}")
    return pts


def _normalise(pts: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray, float]:
    """Centre and scale points: ``(pts - mu) / s`` with s the RMS distance from mu."""
    mu = pts.mean(axis=0)
    d = pts - mu
    s = float(np.sqrt(np.mean(np.sum(d * d, axis=1))))
    if not np.isfinite(s) or s <= 0.0 or s <= 1e-12 * max(1.0, float(np.max(np.abs(mu)))):
        raise CalibrationError(f"{what}: all points coincide (no spread)")
    return d / s, mu, s


def _ellipsoid_from_scaled(
    center_s: np.ndarray, shape_s: np.ndarray, mu: np.ndarray, s: float
) -> Ellipsoid:
    """Map an ellipsoid in scaled coordinates ``x' = (x - mu) / s`` back to raw units."""
    return Ellipsoid(mu + s * center_s, shape_s / (s * s))


def fit_sphere(points: np.ndarray) -> Ellipsoid:
    """Linear (Kasa) least-squares sphere fit: hard-iron offset only.

    Solves ``|m|^2 = 2 m . c + (r^2 - |c|^2)`` in the least-squares sense.

    Parameters
    ----------
    points : np.ndarray, shape (N, 3)
        Raw magnetometer samples (raw units), N >= 4, not all coplanar.

    Returns
    -------
    Ellipsoid
        ``center`` (3,) in raw units; ``shape`` (3, 3) = I / r^2 with r the fitted
        radius in raw units.

    Raises
    ------
    CalibrationError
        Too few points, NaN/infinite input, coplanar points or a non-positive radius.
    """
    what = "sphere fit"
    pts = _check_points(points, MIN_POINTS_SPHERE, what)
    x, mu, s = _normalise(pts, what)
    design = np.column_stack([2.0 * x, np.ones(len(x))])
    rhs = np.sum(x * x, axis=1)
    sol, _, rank, _ = np.linalg.lstsq(design, rhs, rcond=None)
    if rank < 4:
        raise CalibrationError(f"{what}: points are degenerate (coplanar), design rank {rank} < 4")
    c = sol[:3]
    r2 = float(sol[3] + c @ c)
    if not (np.all(np.isfinite(sol)) and np.isfinite(r2)) or r2 <= 0.0:
        raise CalibrationError(f"{what}: radius^2 = {r2:.6g} is not positive")
    return _ellipsoid_from_scaled(c, np.eye(3) / r2, mu, s)


def _li_griffiths_constraint(k: float = _LG_K) -> np.ndarray:
    """The 6x6 constraint matrix C1 with ``v1^T C1 v1 = k J - I^2``, v1 = (a, b, c, f, g, h)."""
    c1 = np.zeros((6, 6))
    c1[:3, :3] = k / 2.0 - 1.0
    np.fill_diagonal(c1[:3, :3], -1.0)
    c1[3:, 3:] = -k * np.eye(3)
    return c1


def fit_ellipsoid_li_griffiths(points: np.ndarray) -> Ellipsoid:
    """Ellipsoid-specific least-squares fit of Li and Griffiths (2004).

    The quadric ``a x^2 + b y^2 + c z^2 + 2f yz + 2g xz + 2h xy + 2p x + 2q y + 2r z
    + d = 0`` minimises the algebraic residual subject to ``4J - I^2 = 1``
    (``I = a + b + c``, ``J = ab + bc + ca - f^2 - g^2 - h^2``, k = 4). The
    quadratic block solves the generalised eigenproblem
    ``(S11 - S12 S22^-1 S21) v1 = lambda C1 v1`` and the eigenvector with
    ``v1^T C1 v1 > 0`` (the single positive eigenvalue) is taken; the linear block
    is ``v2 = -S22^-1 S21 v1``. The fit runs on centred and scaled points.

    Parameters
    ----------
    points : np.ndarray, shape (N, 3)
        Raw magnetometer samples (raw units), N >= 10.

    Returns
    -------
    Ellipsoid
        ``center`` (3,) in raw units (the offset ``-A^-1 [p q r]^T``) and ``shape``
        (3, 3) in 1/raw^2, positive definite.

    Raises
    ------
    CalibrationError
        Fewer than 10 points, NaN/infinite input, degenerate data, or a result
        that is not a real ellipsoid (A not positive definite, radius^2 <= 0).
        The fit returns an ellipsoid for any data (that is its point), so data
        from a hyperboloid are not detected here; :func:`refine_geometric` is.

    Notes
    -----
    With k = 4 the constraint ``4J - I^2 > 0`` holds for every ellipsoid whose
    longest semi-axis is less than twice the shortest (and for some more elongated
    ones, depending on the middle axis). Noisy data from an ellipsoid outside that
    set are fitted with a biased, rounder ellipsoid; noise-free data still give
    the exact ellipsoid whenever it satisfies the constraint.
    """
    what = "Li-Griffiths ellipsoid fit"
    pts = _check_points(points, MIN_POINTS_ELLIPSOID, what)
    xs, mu, s = _normalise(pts, what)
    x, y, z = xs.T
    design = np.column_stack(
        [x * x, y * y, z * z, 2 * y * z, 2 * x * z, 2 * x * y, 2 * x, 2 * y, 2 * z, np.ones_like(x)]
    )
    scatter = design.T @ design
    s11, s12, s22 = scatter[:6, :6], scatter[:6, 6:], scatter[6:, 6:]
    try:
        s22_inv_s21 = np.linalg.solve(s22, s12.T)
    except np.linalg.LinAlgError as exc:
        raise CalibrationError(f"{what}: points are degenerate (linear block singular)") from exc
    if np.linalg.cond(s22) > 1e12:
        raise CalibrationError(f"{what}: points are degenerate (coplanar or collinear)")
    reduced = s11 - s12 @ s22_inv_s21
    reduced = 0.5 * (reduced + reduced.T)
    c1 = _li_griffiths_constraint()
    # C1 is invertible and M is symmetric positive semi-definite, so the
    # eigenvalues are real; exactly one eigenvector has v^T C1 v > 0. Selecting
    # by that sign (not by the sign of lambda) stays right for noise-free data,
    # where the wanted eigenvalue is 0 up to rounding.
    _, vecs = scipy.linalg.eig(reduced, c1)
    vecs = np.real(vecs)
    vecs = vecs / np.linalg.norm(vecs, axis=0)
    constraint = np.einsum("ij,ik,kj->j", vecs, c1, vecs)
    best = int(np.argmax(constraint))
    if not constraint[best] > 0.0:
        raise CalibrationError(f"{what}: no eigenvector satisfies 4J - I^2 > 0")
    v1 = vecs[:, best]
    v2 = -s22_inv_s21 @ v1
    a_mat = np.array(
        [[v1[0], v1[5], v1[4]], [v1[5], v1[1], v1[3]], [v1[4], v1[3], v1[2]]], dtype=float
    )
    lin = v2[:3]
    d = float(v2[3])
    if np.trace(a_mat) < 0.0:  # the eigenvector's sign is arbitrary
        a_mat, lin, d = -a_mat, -lin, -d
    if not (np.all(np.isfinite(a_mat)) and np.all(np.isfinite(lin)) and np.isfinite(d)):
        raise CalibrationError(f"{what}: result is not finite")
    try:
        np.linalg.cholesky(a_mat)
    except np.linalg.LinAlgError as exc:
        eig = np.linalg.eigvalsh(a_mat)
        raise CalibrationError(
            f"{what}: quadric is not an ellipsoid (A not positive definite, "
            f"eigenvalues {np.array2string(eig, precision=4)})"
        ) from exc
    center = -np.linalg.solve(a_mat, lin)
    rho = float(center @ a_mat @ center - d)  # (x - c)^T A (x - c) = rho
    if not np.isfinite(rho) or rho <= 0.0:
        raise CalibrationError(
            f"{what}: quadric is not a real ellipsoid (implied radius^2 = {rho:.6g} <= 0)"
        )
    return _ellipsoid_from_scaled(center, a_mat / rho, mu, s)


def _sym_from_params(w6: np.ndarray) -> np.ndarray:
    w = np.empty((3, 3))
    w[_SYM_ROWS, _SYM_COLS] = w6
    w[_SYM_COLS, _SYM_ROWS] = w6
    return w


def _geometric_residuals(params: np.ndarray, x: np.ndarray) -> np.ndarray:
    u = x - params[:3]
    v = u @ _sym_from_params(params[3:])  # W symmetric: (W u)^T = u^T W
    return np.sqrt(np.sum(v * v, axis=1)) - 1.0


def _geometric_jacobian(params: np.ndarray, x: np.ndarray) -> np.ndarray:
    w = _sym_from_params(params[3:])
    u = x - params[:3]
    v = u @ w
    n = np.sqrt(np.sum(v * v, axis=1))
    g = v / np.maximum(n, 1e-300)[:, None]  # d|v| / dv
    jac = np.empty((len(x), 9))
    jac[:, :3] = -(g @ w)  # dv/db = -W
    rows, cols = _SYM_ROWS, _SYM_COLS
    jac[:, 3:6] = g[:, :3] * u[:, :3]
    off = rows[3:], cols[3:]
    jac[:, 6:] = g[:, off[0]] * u[:, off[1]] + g[:, off[1]] * u[:, off[0]]
    return jac


def refine_geometric(points: np.ndarray, initial: Ellipsoid, *, max_iter: int = 100) -> Ellipsoid:
    """Geometric refinement: least squares on ``r_i = |W (m_i - b)| - 1``.

    The 9 parameters are the offset b (3) and a symmetric W (6 entries); the
    start is ``b = initial.center`` and W the symmetric square root of
    ``initial.shape``. Solved with ``scipy.optimize.least_squares`` (method "lm",
    analytic Jacobian) on centred and scaled points. LM only accepts steps that
    lower the cost, so the result never has a larger RMS residual than the start.

    Parameters
    ----------
    points : np.ndarray, shape (N, 3)
        Raw magnetometer samples (raw units), N >= 10.
    initial : Ellipsoid
        Starting ellipsoid in raw units (for example from
        :func:`fit_ellipsoid_li_griffiths`); its shape must be positive definite.
    max_iter : int, optional
        Maximum number of residual evaluations (``max_nfev`` of the solver).

    Returns
    -------
    Ellipsoid
        ``center`` = b (3,) in raw units and ``shape`` = W^T W (3, 3) in 1/raw^2.

    Raises
    ------
    CalibrationError
        Too few points, NaN/infinite input, an initial shape that is not positive
        definite, no convergence within ``max_iter`` evaluations, or a result that
        is not finite or has W not positive definite (including numerically
        singular: semi-axis ratio above :data:`MAX_AXIS_RATIO`). Data from an open
        quadric such as a hyperboloid end here: the cost keeps falling as one
        semi-axis grows without bound.
    """
    what = "geometric refinement"
    pts = _check_points(points, MIN_POINTS_ELLIPSOID, what)
    if max_iter < 1:
        raise ValueError(f"max_iter must be >= 1, got {max_iter}")
    shape0 = np.asarray(initial.shape, dtype=float)
    center0 = np.asarray(initial.center, dtype=float)
    if not (np.all(np.isfinite(shape0)) and np.all(np.isfinite(center0))):
        raise CalibrationError(f"{what}: initial ellipsoid is not finite")
    evals, evecs = np.linalg.eigh(shape0)
    if not np.all(evals > 0.0):
        raise CalibrationError(f"{what}: initial shape is not positive definite")
    w0 = (evecs * np.sqrt(evals)) @ evecs.T
    x, mu, s = _normalise(pts, what)
    # Scaled coordinates x' = (x - mu) / s: b' = (b - mu) / s, W' = s W.
    b0s = (center0 - mu) / s
    w0s = s * w0
    p0 = np.concatenate([b0s, w0s[_SYM_ROWS, _SYM_COLS]])
    try:
        res = scipy.optimize.least_squares(
            _geometric_residuals,
            p0,
            jac=_geometric_jacobian,
            method="lm",
            args=(x,),
            max_nfev=max_iter,
        )
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise CalibrationError(f"{what}: optimiser failed: {exc}") from exc
    p = res.x
    if not np.all(np.isfinite(p)):
        raise CalibrationError(f"{what}: result is not finite")
    if res.status <= 0:
        raise CalibrationError(
            f"{what}: did not converge within max_iter={max_iter} evaluations "
            f"({res.message}); the data may not determine an ellipsoid"
        )
    ws = _sym_from_params(p[3:])
    w_eig = np.linalg.eigvalsh(ws)
    try:
        np.linalg.cholesky(ws)
    except np.linalg.LinAlgError as exc:
        raise CalibrationError(
            f"{what}: W is not positive definite (eigenvalues "
            f"{np.array2string(w_eig, precision=4)}); the data do not lie on an ellipsoid"
        ) from exc
    ratio = float(w_eig[-1] / w_eig[0]) if w_eig[0] > 0.0 else np.inf
    if not ratio <= MAX_AXIS_RATIO:
        raise CalibrationError(
            f"{what}: W is numerically singular (semi-axis ratio {ratio:.3g} > "
            f"{MAX_AXIS_RATIO:g}); the data do not lie on a closed ellipsoid"
        )
    return _ellipsoid_from_scaled(p[:3], ws.T @ ws, mu, s)


def fit_batch(points: np.ndarray) -> Ellipsoid:
    """Batch reference fit: Li-Griffiths, then geometric refinement.

    Parameters
    ----------
    points : np.ndarray, shape (N, 3)
        Raw magnetometer samples (raw units), N >= 10.

    Returns
    -------
    Ellipsoid
        ``center`` (3,) in raw units, ``shape`` (3, 3) in 1/raw^2.

    Raises
    ------
    CalibrationError
        As :func:`fit_ellipsoid_li_griffiths` and :func:`refine_geometric`.
    """
    return refine_geometric(points, fit_ellipsoid_li_griffiths(points))
