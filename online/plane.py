"""Horizontal-plane model, tilt-aided: the z row of the compensation from the accelerometer.

When the vehicle only turns level, the quadric does not see the z scale of the
sensor: z stays nearly constant, so z^2, z and 1 are almost collinear. A plain
3-D fit is then off by degrees, and the plane model (which keeps the nominal z
shape) leaves the z scale wrong, which tilt compensation turns into heading error
whenever the vehicle rolls or pitches.

With an accelerometer the vertical component of the corrected field is known to
be constant: d . c = V, with d = -f / |f| the body-frame down direction. Given the
horizontal rows c_xy = W2 (u_xy - cu_xy) of the plane fit, this is linear in the
z row c_z = w . u + o (relative to the horizontal rows):

    d_z (w . u) + kappa + (d_x c_x + d_y c_y) = 0,   kappa ~ o - V

(d_z o is taken as o: d_z differs from 1 by tilt^2 / 2). The regression is kept
from the accelerometer moments of :mod:`online.accel_moments`, so it is
recursive like the quadric. The z
scale found this way fixes A_zz of the plane quadric, which is then solved again:
its magnitude condition gives the offset (z included) with a consistent scale.
"""

from __future__ import annotations

import math

import numpy as np

from . import quadric
from .accel_moments import I_ONE, q_index
from .extraction import symmetric_sqrt
from .types import FitModel


def _z_row(theta: np.ndarray, moments: np.ndarray) -> np.ndarray | None:
    """z row w (3,) of the compensation, relative to the plane fit's horizontal rows."""
    a, b, c = quadric.theta_to_quadric(theta)
    cu = -np.linalg.solve(a, b)
    rho2 = float(cu @ a @ cu - c)
    if not rho2 > 0:
        return None
    w2 = symmetric_sqrt(a[:2, :2] / rho2)
    coef = np.array(
        [w2[0, 0], w2[0, 1], w2[1, 0], w2[1, 1], -(w2 @ cu[:2])[0], -(w2 @ cu[:2])[1]]
    )
    ia = [q_index(2, 0), q_index(2, 1), q_index(2, 2), I_ONE]  # d_z u, 1
    ib = [q_index(0, 0), q_index(0, 1), q_index(1, 0), q_index(1, 1), 9, 10]  # d_x u_xy, ...
    m_aa = moments[np.ix_(ia, ia)]
    m_ab = moments[np.ix_(ia, ib)]
    try:
        sol = np.linalg.solve(m_aa, -m_ab @ coef)
    except np.linalg.LinAlgError:
        return None
    w = sol[:3] * math.sqrt(rho2)  # in the quadric's own scale: A_zz = w_z^2
    return w if np.all(np.isfinite(w)) and w[2] != 0 else None


def tilt_aided_theta(
    z: np.ndarray, moments: np.ndarray, theta_plane: np.ndarray, iterations: int = 4
) -> np.ndarray | None:
    """Plane-model theta whose z scale A_zz comes from the accelerometer regression.

    The plane quadric is solved again with d_xx + d_yy fixed so that A_zz matches
    the z row found from vertical constancy; the offset and horizontal rows then
    follow from the magnitude condition with a consistent z scale. A few
    iterations settle the coupling between the two. Returns None when singular.
    """
    theta = theta_plane
    for _ in range(iterations):
        w = _z_row(theta, moments)
        if w is None:
            return None
        a, _, _ = quadric.theta_to_quadric(theta)
        a_zz_target = w[2] * w[2]
        q = a_zz_target / (0.5 * (a[0, 0] + a[1, 1]))
        sigma = (1.0 - q) / (1.0 + 0.5 * q)
        fixed = np.zeros(quadric.N_THETA)
        fixed[0] = fixed[1] = 0.5 * sigma
        try:
            theta, _, _ = quadric.solve(z, FitModel.PLANE, fixed=fixed)
        except np.linalg.LinAlgError:
            return None
    return theta
