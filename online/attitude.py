"""Gyro-aided attitude: an error-state Kalman filter (filterpy) on attitude error and gyro bias.

Frames follow ``CONVENTIONS.md``: body FRD, world = *magnetic* NED (x magnetic
north, y east, z down); the nominal attitude ``R`` is the body-to-world rotation,
so that ``scipy.spatial.transform.Rotation.from_matrix(R).as_euler("ZYX")`` gives
(heading, pitch, roll) with exactly the senses of ``online.heading``.

State (error state, 6): ``dtheta`` (3, rad, world frame: ``R_true = Exp(dtheta) R``)
and ``db`` (3, rad/s, gyro bias error). The error state is zero after every
update: the estimate is injected into the nominal ``R`` and bias ``b``.

- Prediction: ``R <- R Exp((w - b) dt)``; ``dtheta' = -R db`` so
  ``F = [[I, -R dt], [0, I]]``, Q from the gyro's angle random walk and the bias
  random walk.
- Accelerometer (only when it measures gravity, i.e. ``| |f| - g |`` and the jerk
  are below their gates): ``f = R^T Exp(-dtheta) (0, 0, -g)`` gives
  ``H = [R^T [a_w]x, 0]`` with ``a_w = (0, 0, -g)``. A rotation about the world
  vertical does not change ``f``: the accelerometer never moves the heading.
- Magnetometer (only when the caller says it is undisturbed): the field rotated
  into the world, ``v = R m``, must point to magnetic north: the measurement is its
  azimuth ``atan2(v_y, v_x)`` (0 for the truth) with ``H = dphi/dv [v]x``. Only the
  heading is taken from it (a scalar update), so a field with a wrong dip cannot
  tilt the attitude; separately, when the caller knows the inclination, the
  field's dip is a second scalar update (``dip_innovation``).

The filter itself knows nothing about calibrations or disturbances: the output
stage (``online.output_stage``) decides what is fused and with which noise.
Pure computation: numpy, scipy and filterpy only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.spatial.transform import Rotation

from .types import STANDARD_GRAVITY

__all__ = ["AttitudeConfig", "AttitudeFilter", "GRAVITY_M_S2", "euler_zyx_rad", "skew"]

#: Standard gravity, m/s^2 (the specific force at rest has this magnitude): the
#: package's one definition, online.types.STANDARD_GRAVITY.
GRAVITY_M_S2 = STANDARD_GRAVITY


def skew(v: np.ndarray) -> np.ndarray:
    """The cross-product matrix ``[v]x`` with ``[v]x u = v x u``."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _exp_so3(phi: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``phi`` (rad), Rodrigues' formula."""
    x, y, z = float(phi[0]), float(phi[1]), float(phi[2])
    a2 = x * x + y * y + z * z
    if a2 < 1e-16:
        s, c = 1.0, 0.5  # sin(a)/a and (1 - cos a)/a^2 to second order
    else:
        a = math.sqrt(a2)
        s, c = math.sin(a) / a, (1.0 - math.cos(a)) / a2
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    return np.array([
        [1.0 - c * (yy + zz), c * xy - s * z, c * xz + s * y],
        [c * xy + s * z, 1.0 - c * (xx + zz), c * yz - s * x],
        [c * xz - s * y, c * yz + s * x, 1.0 - c * (xx + yy)],
    ])


def euler_zyx_rad(r: np.ndarray) -> tuple[float, float, float]:
    """(heading, pitch, roll) in rad of a body-to-world rotation matrix, ZYX intrinsic.

    Heading in (-pi, pi], pitch in [-pi/2, pi/2], roll in (-pi, pi].
    """
    pitch = math.asin(max(-1.0, min(1.0, -float(r[2, 0]))))
    heading = math.atan2(float(r[1, 0]), float(r[0, 0]))
    roll = math.atan2(float(r[2, 1]), float(r[2, 2]))
    return heading, pitch, roll


@dataclass(frozen=True, slots=True)
class AttitudeConfig:
    """Noise settings of :class:`AttitudeFilter` (units in the names)."""

    #: Gyro white rate noise as a density (angle random walk), rad/s/sqrt(Hz).
    #: A MEMS gyro is 0.002-0.02 deg/s/sqrt(Hz); the default is deliberately on the
    #: safe side (0.1 deg/s/sqrt(Hz)) so an unknown gyro does not make the filter
    #: overconfident.
    gyro_noise_rad_s_rt_hz: float = 2e-3
    #: Gyro scale-factor (and cross-axis) error, relative, 1 sigma: integrating a
    #: rate w for dt leaves an attitude error of about this times |w| dt (a MEMS
    #: gyro: 0.5-2 %; it dominates the drift under fast rotation).
    gyro_scale_sigma_rel: float = 0.02
    #: Random walk of the gyro bias, rad/s per sqrt(s).
    gyro_bias_walk_rad_s_rt_s: float = 2e-4
    #: Initial 1-sigma of the gyro bias, rad/s (about 1.1 deg/s).
    initial_bias_sigma_rad_s: float = 0.02
    #: Initial 1-sigma of roll and pitch when taken from the accelerometer, deg.
    initial_tilt_sigma_deg: float = 2.0
    #: Initial 1-sigma of roll and pitch without an accelerometer (taken as level), deg.
    initial_level_sigma_deg: float = 10.0
    #: Accelerometer noise per axis (1 sigma), m/s^2, before the dynamic inflation.
    accel_noise_m_s2: float = 0.05

    def __post_init__(self) -> None:
        for name in ("gyro_noise_rad_s_rt_hz", "gyro_bias_walk_rad_s_rt_s", "gyro_scale_sigma_rel",
                     "initial_bias_sigma_rad_s", "initial_tilt_sigma_deg",
                     "initial_level_sigma_deg", "accel_noise_m_s2"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"attitude.{name}: must be a positive number, got {v!r}")


class AttitudeFilter:
    """Error-state Kalman filter on [attitude error (world), gyro bias]; see the module doc.

    Call :meth:`initialise` once (from the accelerometer tilt or level, and a
    heading), then per sample :meth:`predict` with the gyro, and the updates the
    caller decides on. Angles in rad unless the name says deg.
    """

    def __init__(self, config: AttitudeConfig | None = None) -> None:
        self.config = config or AttitudeConfig()
        kf = KalmanFilter(dim_x=6, dim_z=1)
        kf.x = np.zeros((6, 1))
        self._kf = kf
        self.rotation = np.eye(3)
        self.bias = np.zeros(3)
        self.initialised = False
        #: body-frame rotation of the last :meth:`predict` (the gyro step alone)
        self.last_step = np.eye(3)
        self._a_w = np.array([0.0, 0.0, -GRAVITY_M_S2])
        self._eye3 = np.eye(3)
        self._f = np.eye(6)  # reused transition and noise matrices (hot path)
        self._q = np.zeros((6, 6))
        self._skew_a_w = skew(self._a_w)

    # ------------------------------------------------------------ set-up
    def initialise(self, roll: float, pitch: float, heading: float, *, tilt_sigma: float,
                   heading_sigma: float) -> None:
        """Start at (roll, pitch, heading) rad with the given 1-sigma (rad)."""
        cfg = self.config
        self.rotation = Rotation.from_euler("ZYX", [heading, pitch, roll]).as_matrix()
        self.bias = np.zeros(3)
        p = np.zeros((6, 6))
        p[0, 0] = p[1, 1] = tilt_sigma**2
        p[2, 2] = heading_sigma**2
        p[3:, 3:] = np.eye(3) * cfg.initial_bias_sigma_rad_s**2
        self._kf.P = p
        self._kf.x = np.zeros((6, 1))
        self.initialised = True

    def reset_heading(self, heading: float, heading_sigma: float) -> None:
        """Replace the heading (rad) keeping roll and pitch (after a long disturbance)."""
        h, p, r = euler_zyx_rad(self.rotation)
        self.rotation = Rotation.from_euler("ZYX", [heading, p, r]).as_matrix()
        pm = self._kf.P
        pm[2, :] = 0.0
        pm[:, 2] = 0.0
        pm[2, 2] = heading_sigma**2

    # ------------------------------------------------------------ steps
    def predict(self, gyro_rad_s: np.ndarray, dt_s: float) -> None:
        """Integrate one body-rate sample (rad/s, FRD) over dt_s seconds."""
        if dt_s <= 0.0:
            self.last_step = self._eye3
            return
        cfg = self.config
        w = np.asarray(gyro_rad_s, dtype=float) - self.bias
        r = self.rotation
        f = self._f
        f[0:3, 3:6] = r * (-dt_s)
        q = self._q
        turn = cfg.gyro_scale_sigma_rel * math.sqrt(float(w @ w)) * dt_s
        qa = cfg.gyro_noise_rad_s_rt_hz**2 * dt_s + turn * turn
        qb = cfg.gyro_bias_walk_rad_s_rt_s**2 * dt_s
        q[0, 0] = q[1, 1] = q[2, 2] = qa
        q[3, 3] = q[4, 4] = q[5, 5] = qb
        self._kf.predict(F=f, Q=q)
        step = _exp_so3(w * dt_s)
        self.last_step = step
        r = r @ step
        # re-orthonormalise (cheap polar step) so rounding never builds up
        self.rotation = 1.5 * r - 0.5 * r @ r.T @ r

    def grow_tilt(self, sigma_rad: float, dt_s: float) -> None:
        """Without a gyro: random-walk the attitude by sigma_rad per sqrt(s)."""
        self._kf.P[0:3, 0:3] += self._eye3 * (sigma_rad**2 * max(dt_s, 0.0))

    def update_accel(self, accel_m_s2: np.ndarray, sigma_m_s2: float,
                     gate_nees: float = math.inf) -> bool:
        """Fuse a specific force (m/s^2, FRD) taken as gravity.

        Skipped (returns False) when its NEES against the prediction exceeds
        ``gate_nees``: an acceleration across gravity the tilt's covariance cannot
        explain (it leaves |f| nearly unchanged, so only this test sees it).
        """
        r = self.rotation
        z = np.asarray(accel_m_s2, dtype=float) - r.T @ self._a_w
        h = np.zeros((3, 6))
        h[:, 0:3] = r.T @ self._skew_a_w
        rm = np.eye(3) * sigma_m_s2**2
        if math.isfinite(gate_nees):
            s = h @ self._kf.P @ h.T + rm
            if float(z @ np.linalg.solve(s, z)) > gate_nees:
                return False
        self._update(z.reshape(3, 1), h, rm)
        return True

    def heading_innovation(self, field_body: np.ndarray,
                           rotation: np.ndarray | None = None) -> tuple[float, np.ndarray]:
        """(azimuth of the field in the world (rad), its H row (1, 6)) at the nominal attitude.

        The azimuth is 0 when the nominal heading is right; it is minus the heading
        error of the nominal attitude. rotation: the nominal attitude of a moment
        shortly before (a magnetometer that lags the gyro), whose world-frame error
        is taken as the current one; None: the current attitude.
        """
        r = self.rotation if rotation is None else rotation
        v = r @ np.asarray(field_body, dtype=float)
        hh = v[0] * v[0] + v[1] * v[1]
        phi = math.atan2(v[1], v[0])
        dphi_dv = np.array([-v[1], v[0], 0.0]) / max(hh, 1e-300)
        h = np.zeros((1, 6))
        h[0, 0:3] = dphi_dv @ skew(v)
        return phi, h

    def dip_innovation(self, field_body: np.ndarray, dip_rad: float,
                       rotation: np.ndarray | None = None) -> tuple[float, np.ndarray]:
        """(dip of the field in the world minus ``dip_rad`` (rad), its H row (1, 6)).

        The field's dip against a known inclination sees the tilt about the
        horizontal axis across magnetic north, which the azimuth does not; with a
        steep field a small tilt error turns the azimuth by tan(dip) times as much.
        rotation: as in :meth:`heading_innovation`.
        """
        r = self.rotation if rotation is None else rotation
        v = r @ np.asarray(field_body, dtype=float)
        n2 = float(v @ v)
        n = math.sqrt(max(n2, 1e-300))
        s = max(-1.0, min(1.0, float(v[2]) / n))
        c = max(math.sqrt(1.0 - s * s), 1e-9)
        ddip_dv = (np.array([0.0, 0.0, 1.0]) - v * (float(v[2]) / max(n2, 1e-300))) / (n * c)
        h = np.zeros((1, 6))
        h[0, 0:3] = ddip_dv @ skew(v)
        return math.asin(s) - dip_rad, h

    def heading_variance_of(self, h: np.ndarray) -> float:
        """Prior variance (rad^2) of the measurement with row h: H P H^T."""
        return float((h @ self._kf.P @ h.T).item())

    def update_heading(self, phi: float, h: np.ndarray, sigma_rad: float) -> float:
        """Fuse the field azimuth phi (rad) from :meth:`heading_innovation`; returns NEES."""
        return self._update(np.array([[phi]]), h, np.array([[sigma_rad**2]]))

    def update_heading_and_dip(self, phi: float, h: np.ndarray, sigma_rad: float,
                               dip_err: float, h_dip: np.ndarray, sigma_dip_rad: float) -> float:
        """Fuse the azimuth (:meth:`heading_innovation`) and the dip error
        (:meth:`dip_innovation`) in one update (independent noises); returns NEES."""
        return self._update(np.array([[phi], [dip_err]]), np.vstack([h, h_dip]),
                            np.diag([sigma_rad**2, sigma_dip_rad**2]))

    def _update(self, z: np.ndarray, h: np.ndarray, r: np.ndarray) -> float:
        kf = self._kf
        kf.x = np.zeros((6, 1))
        kf.update(z, R=r, H=h)
        dx = kf.x[:, 0]
        self.rotation = _exp_so3(dx[0:3]) @ self.rotation
        self.bias = self.bias + dx[3:6]
        kf.x = np.zeros((6, 1))
        return float(kf.mahalanobis) ** 2

    # ------------------------------------------------------------ reading
    @property
    def covariance(self) -> np.ndarray:
        """Error covariance (6, 6): attitude error (world, rad^2) and bias ((rad/s)^2)."""
        return self._kf.P

    def euler(self) -> tuple[float, float, float]:
        """(heading, pitch, roll) in rad."""
        return euler_zyx_rad(self.rotation)
