"""Recursive moments of magnetometer x accelerometer products, and what they give.

For every used sample with an accelerometer reading, the 13 values

    q = [d_x u (3), d_y u (3), d_z u (3), d_x, d_y, d_z, 1]

(``u`` the normalised raw sample, ``d = -f / |f|`` the body-frame down direction
from the specific force ``f``) are folded into ``M = sum q q^T`` with the same
forgetting as the quadric information. Any quantity linear in the corrected field
times ``d`` is a linear function of ``q``, so two estimates can be solved from
``M`` for whatever calibration is current, without storing samples:

- the tilt-aided z row of the plane model (:mod:`online.plane`);
- the **alignment** of the magnetometer to the accelerometer (:func:`alignment`):
  the vertical component of the true field is the same at every attitude,
  ``(R c) . d = V``, where ``c`` is the corrected field and ``R`` the small
  rotation from the magnetometer's axes to the accelerometer's. An ellipsoid fit
  cannot see ``R`` (any rotation of the compensation fits the readings equally
  well), but a few degrees of it tilt the horizontal plane and turn into heading
  error of several degrees. Linearised, ``c.d + theta.(c x d) - V = 0`` is linear
  in ``theta`` and ``V``; a few Gauss-Newton rounds settle it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

N_MOM = 13
I_ONE = 12


def q_index(i: int, j: int) -> int:
    """Index of d_i u_j in q."""
    return 3 * i + j


def rows(u: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """Moment rows q (N, 13) for normalised samples u (N, 3) and specific force (N, 3)."""
    d = -accel / np.linalg.norm(accel, axis=1)[:, None]
    out = np.empty((u.shape[0], N_MOM))
    for i in range(3):
        out[:, 3 * i : 3 * i + 3] = d[:, i : i + 1] * u
    out[:, 9:12] = d
    out[:, 12] = 1.0
    return out


def renormalisation(
    x0_old: np.ndarray, s_old: float, x0_new: np.ndarray, s_new: float
) -> np.ndarray:
    """P (13, 13) with q_old = P q_new for the same sample (u_old = a u_new + t)."""
    a = s_new / s_old
    t = (np.asarray(x0_new, dtype=float) - np.asarray(x0_old, dtype=float)) / s_old
    p = np.eye(N_MOM)
    for i in range(3):
        for j in range(3):
            k = q_index(i, j)
            p[k, k] = a
            p[k, 9 + i] = t[j]
    return p


def product_rows(w: np.ndarray, k: np.ndarray) -> np.ndarray:
    """ell (3, 3, 13): c_a d_b = ell[a, b] . q for c = w u - k (w (3, 3), k (3,))."""
    ell = np.zeros((3, 3, N_MOM))
    for a in range(3):
        for b in range(3):
            ell[a, b, 3 * b : 3 * b + 3] = w[a]
            ell[a, b, 9 + b] = -k[a]
    return ell


@dataclass(frozen=True, slots=True)
class Alignment:
    """Rotation from the magnetometer's axes to the accelerometer's (body) axes.

    ``matrix`` (3, 3): c_body = matrix @ c_sensor. ``rotvec_deg`` its rotation
    vector (deg); ``sigma_deg`` the 1-sigma of each component; ``samples`` the
    accelerometer samples behind it; ``dip_deg`` the fitted dip (inclination) of
    the field.
    """

    matrix: np.ndarray
    rotvec_deg: tuple[float, float, float]
    sigma_deg: tuple[float, float, float]
    samples: float
    dip_deg: float


def alignment(
    moments: np.ndarray, w: np.ndarray, k: np.ndarray, *, prior_sigma_deg: float = 10.0,
    rounds: int = 4,
) -> Alignment | None:
    """Alignment from the moments, for the unit-field calibration c = w u - k.

    A Gaussian prior of ``prior_sigma_deg`` on each rotation component keeps the
    components the data do not excite (rotation about the vertical when the
    vehicle stays level) at zero. None when the moments hold too little.
    """
    n = float(moments[I_ONE, I_ONE])
    if n < 10:
        return None
    total = Rotation.identity()
    w = np.asarray(w, dtype=float)
    k = np.asarray(k, dtype=float)
    prior = math.radians(prior_sigma_deg)
    cov_theta = np.zeros((3, 3))
    v = 0.0
    for _ in range(rounds):
        rw, rk = total.as_matrix() @ w, total.as_matrix() @ k
        ell = product_rows(rw, rk)
        cd = ell[0, 0] + ell[1, 1] + ell[2, 2]
        cross = np.stack([ell[1, 2] - ell[2, 1], ell[2, 0] - ell[0, 2], ell[0, 1] - ell[1, 0]])
        one = np.zeros(N_MOM)
        one[I_ONE] = 1.0
        lmat = np.vstack([cd, cross, -one])  # residual = [1, theta, V] . (L q)
        g = lmat @ moments @ lmat.T
        gyy, gy1 = g[1:, 1:], g[1:, 0]
        # first pass without the prior gives the residual variance
        sol = np.linalg.lstsq(gyy, -gy1, rcond=1e-12)[0]
        beta = np.concatenate([[1.0], sol])
        sigma2 = max(float(beta @ g @ beta) / max(n - 4.0, 1.0), 1e-12)
        ridge = np.diag([sigma2 / prior**2] * 3 + [0.0])
        try:
            sol = np.linalg.solve(gyy + ridge, -gy1)
            cov = sigma2 * np.linalg.inv(gyy + ridge)
        except np.linalg.LinAlgError:
            return None
        theta, v = sol[:3], float(sol[3])
        cov_theta = cov[:3, :3]
        total = Rotation.from_rotvec(theta) * total
        if np.linalg.norm(theta) < 1e-10:
            break
    rv = np.degrees(total.as_rotvec())
    sig = np.degrees(np.sqrt(np.clip(np.diag(cov_theta), 0.0, None)))
    dip = math.degrees(math.asin(max(-1.0, min(1.0, v))))
    return Alignment(total.as_matrix(), tuple(float(x) for x in rv),
                     tuple(float(x) for x in sig), n, dip)
