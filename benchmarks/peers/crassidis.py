"""Real-time attitude-independent calibration after Crassidis, Lai & Harman (2005).

Written from J. L. Crassidis, K.-L. Lai and R. R. Harman, "Real-Time
Attitude-Independent Three-Axis Magnetometer Calibration", J. Guidance, Control,
and Dynamics 28(1), 2005 (summarised in ``../shared/notes/peers.md`` §5); our own
code on filterpy's :class:`~filterpy.kalman.UnscentedKalmanFilter` (the paper's
UKF; its EKF is available as ``variant="ekf"``).

State: the bias b (3) and the symmetric scale/non-orthogonality matrix D (6:
D11, D22, D33, D12, D13, D23), 9 constants (no process noise). The measurement
is the scalar check of the paper (and of TWOSTEP):
``(I + D) B_k - b = O A_k H_k + eps_k`` with ``|A_k H_k| = F`` gives

    z_k = |B_k|^2 - F^2 = h_k(x) + v_k,
    h_k(x) = 2 B_k^T (I + D) b - B_k^T (2 D + D^2) B_k - |b|^2,

with the noise bias ``mu = 3 sigma^2`` removed from z_k and the variance
``4 sigma^2 F^2`` (both at D = 0, the paper's small-D approximation of its
state-dependent expressions; a state-dependent variance shrinks towards the
degenerate solution below and pulls the filter into it). One sample at a time.

The calibration in force after sample k is offset ``(I + D)^-1 b`` and matrix
``I + D`` (mapped back to raw units), or none while ``I + D`` is not positive
definite.

Why not the centred form. The paper (like TWOSTEP) also derives a *centred*
measurement, ``z_k - zbar`` against ``L_k - Lbar``, which is linear in
``(c, E) = ((I + D) b, 2 D + D^2)`` and gives its sequential (recursive least
squares) estimator. With a constant reference magnitude -- a vehicle on or near
the ground, never a spacecraft on an orbit -- F cancels from the centred
equations and with it the overall scale of ``I + E``: the centred filter leaves
that direction unobservable and drifts along it (we tried it: ``I + D`` ends
indefinite). The filter therefore processes the full measurement above, which
is also the form of the paper's EKF and UKF.

Initial conditions and robustness. The raw samples are scaled by the nominal
``1 / gain`` and taken relative to the first sample, so the initial state b = 0,
D = 0 is within about F of the truth; P0 = diag(F^2 (3x), 0.2^2 (6x)). The scalar
measurement has a degenerate exact solution, ``I + D -> 0`` with ``|b| = F``; from
initial errors of the size of F the EKF (P0_D = 0.2^2) fell into it or ended
indefinite on 6 of 12 simulated tumbles in our trials and was 4-20x the UKF's
error on the others; the UKF with P0_D = 0.5^2 fell into it on most seeds, with
0.2^2 on none (the paper reports the UKF as the more robust to large initial
errors). Hence the UKF (Merwe scaled sigma points, alpha 1e-3, beta 2, kappa 0)
by default.

Approximations: the noise level is the given ``noise_std`` (the paper assumes a
known noise covariance) or 0.5 % of ``F * gain``; the measurement variance and
bias are evaluated at D = 0 as said above.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter

from . import CalibrationFailed, as_points, sqrtm_spd, sym_from6

DEFAULT_NOISE_REL = 0.005
P0_D = 0.2**2
_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


_UNIT = []
for _i, _j in _PAIRS:
    _u = np.zeros((3, 3))
    _u[_i, _j] = _u[_j, _i] = 1.0
    _UNIT.append(_u)
_UNIT_STACK = np.array(_UNIT)  # (6, 3, 3): d D / d D6_k


def _hx(x: np.ndarray, bm: np.ndarray) -> np.ndarray:
    """h_k(x) for the scaled sample bm (scalar arithmetic: called per sigma point)."""
    b0, b1, b2, d00, d11, d22, d01, d02, d12 = x
    m0, m1, m2 = bm
    w0 = m0 + d00 * m0 + d01 * m1 + d02 * m2
    w1 = m1 + d01 * m0 + d11 * m1 + d12 * m2
    w2 = m2 + d02 * m0 + d12 * m1 + d22 * m2
    return np.array([2.0 * (w0 * b0 + w1 * b1 + w2 * b2)
                     - (w0 * w0 + w1 * w1 + w2 * w2 - m0 * m0 - m1 * m1 - m2 * m2)
                     - (b0 * b0 + b1 * b1 + b2 * b2)])


def _jac(x: np.ndarray, bm: np.ndarray) -> np.ndarray:
    """d h_k / d x (1, 9), for the EKF."""
    b, d = x[:3], sym_from6(x[3:])
    wb = (np.eye(3) + d) @ bm
    out = np.empty((1, 9))
    out[0, :3] = 2.0 * wb - 2.0 * b
    # for a unit symmetric perturbation U of D: 2 B^T U b - B^T (U W + W U) B
    out[0, 3:] = 2.0 * ((_UNIT_STACK @ b) @ bm) - 2.0 * ((_UNIT_STACK @ bm) @ wb)
    return out


def _identity(x: np.ndarray, dt: float) -> np.ndarray:
    return x


class Filter:
    """The filter (UKF or EKF); feed raw samples with :meth:`add`."""

    def __init__(self, field_strength: float, *, gain: float = 1.0,
                 noise_std: float | None = None, variant: str = "ukf") -> None:
        if variant not in ("ukf", "ekf"):
            raise ValueError(f"variant must be 'ukf' or 'ekf', got {variant!r}")
        self.f = float(field_strength)
        self.kappa = 1.0 / float(gain)
        noise = DEFAULT_NOISE_REL * self.f * gain if noise_std is None else float(noise_std)
        s2 = (self.kappa * noise) ** 2
        self.mu = 3.0 * s2
        self.variant = variant
        p0 = np.diag([self.f ** 2] * 3 + [P0_D] * 6)
        if variant == "ukf":
            pts = MerweScaledSigmaPoints(9, alpha=1e-3, beta=2.0, kappa=0.0)
            self.kf = UnscentedKalmanFilter(dim_x=9, dim_z=1, dt=1.0, hx=_hx, fx=_identity,
                                            points=pts)
        else:
            self.kf = ExtendedKalmanFilter(dim_x=9, dim_z=1)
        self.kf.x = np.zeros(9)
        self.kf.P = p0
        self.kf.Q = np.zeros((9, 9))
        self.kf.R = np.array([[4.0 * s2 * self.f * self.f]])
        self.origin: np.ndarray | None = None
        self.k = 0

    def add(self, m: np.ndarray) -> None:
        if self.origin is None:
            self.origin = np.array(m, dtype=float)
        bm = self.kappa * (np.asarray(m, dtype=float) - self.origin)
        z = np.array([float(bm @ bm) - self.f * self.f - self.mu])
        if self.variant == "ukf":
            self.kf.predict()
            self.kf.update(z, bm=bm)
        else:
            self.kf.update(z, HJacobian=_jac, Hx=_hx, args=(bm,), hx_args=(bm,))
        self.k += 1

    def calibration(self) -> tuple[np.ndarray, np.ndarray] | None:
        if self.k < 10:
            return None
        x = np.asarray(self.kf.x, dtype=float).reshape(9)
        if not np.all(np.isfinite(x)):
            return None
        w = np.eye(3) + sym_from6(x[3:])
        try:
            sqrtm_spd(w, "filter")  # I + D must be positive definite
            g = np.linalg.solve(w, x[:3])
        except (CalibrationFailed, np.linalg.LinAlgError):
            return None
        return self.origin + g / self.kappa, self.kappa * w


def _run(raw: np.ndarray, field_strength: float, stops: Sequence[int], gain: float,
         noise_std: float | None, variant: str) -> list:
    flt = Filter(field_strength, gain=gain, noise_std=noise_std, variant=variant)
    pts = np.asarray(raw, dtype=float)
    out = []
    i = 0
    for stop in stops:
        while i < min(stop, pts.shape[0]):
            if np.all(np.isfinite(pts[i])):
                flt.add(pts[i])
            i += 1
        out.append(flt.calibration())
    return out


def calibrate(raw: np.ndarray, accel: np.ndarray | None, field_strength: float, *,
              gain: float = 1.0, noise_std: float | None = None, variant: str = "ukf",
              **_options: object) -> tuple[np.ndarray, np.ndarray]:
    """Every sample through the filter; the state at the end."""
    pts = as_points(raw, 10, "Crassidis")
    out = _run(pts, field_strength, [pts.shape[0]], gain, noise_std, variant)
    if out[-1] is None:
        raise CalibrationFailed(
            f"Crassidis {variant.upper()}: I + D is not positive definite at the end")
    return out[-1]


def curve(raw: np.ndarray, accel: np.ndarray | None, field_strength: float,
          checkpoints: Sequence[int], *, gain: float = 1.0, noise_std: float | None = None,
          variant: str = "ukf", **_options: object) -> list:
    """The filter's calibration after each checkpoint (None while I + D is not PD)."""
    out = _run(raw, field_strength, checkpoints, gain, noise_std, variant)
    return [None if r is None else (n, r[0], r[1]) for n, r in zip(checkpoints, out, strict=True)]
