"""Gyro-aided heading: a Kalman filter (filterpy) fusing yaw rate with magnetic heading.

State: heading psi (rad, unwrapped) and the gyro's yaw-rate bias b (rad/s).
Prediction integrates the yaw rate psi_dot = (w_y sin(roll) + w_z cos(roll)) /
cos(pitch) (body rates in rad/s, FRD) minus the bias; the magnetic heading is the
measurement. Innovations are wrapped to (-pi, pi] and gated: a measurement more
than ``gate_sigmas`` standard deviations from the prediction is a magnetic
transient and is rejected (counted). After ``max_rejections`` rejections in a row
the filter trusts the magnetometer again and resets its heading to it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter


@dataclass(frozen=True, slots=True)
class HeadingFilterConfig:
    """Noise and gating settings of :class:`HeadingFilter`."""

    #: Gyro rate noise, rad/s (1 sigma per sample, white).
    gyro_noise_rad_s: float = 0.005
    #: Random walk of the gyro bias, rad/s per sqrt(s).
    bias_walk_rad_s: float = 1e-4
    #: Magnetic heading noise, deg (1 sigma) added to the calibration's uncertainty.
    heading_noise_deg: float = 1.0
    #: Innovation gate in standard deviations.
    gate_sigmas: float = 4.0
    #: Rejections in a row after which the heading is reset to the magnetometer
    #: (500 = 10 s at 50 Hz: a disturbance that lasts longer is taken as real).
    max_rejections: int = 500
    #: Initial bias uncertainty, rad/s.
    initial_bias_sigma_rad_s: float = 0.02

    def __post_init__(self) -> None:
        for name in ("gyro_noise_rad_s", "bias_walk_rad_s", "heading_noise_deg", "gate_sigmas",
                     "initial_bias_sigma_rad_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"gyro.{name}: must be a positive number, got {v!r}")
        if not (isinstance(self.max_rejections, int) and self.max_rejections >= 1):
            raise ValueError(f"gyro.max_rejections: must be an integer >= 1, got "
                             f"{self.max_rejections!r}")


def yaw_rate(gyro: tuple[float, float, float], roll_rad: float, pitch_rad: float) -> float:
    """Heading rate (rad/s) from body rates (rad/s, FRD) and the tilt."""
    _, wy, wz = gyro
    c = math.cos(pitch_rad)
    if abs(c) < 1e-6:
        c = math.copysign(1e-6, c)
    return (wy * math.sin(roll_rad) + wz * math.cos(roll_rad)) / c


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class HeadingFilter:
    """Kalman filter on [heading, yaw-rate bias]; see the module docstring."""

    def __init__(self, config: HeadingFilterConfig | None = None) -> None:
        self.config = config or HeadingFilterConfig()
        kf = KalmanFilter(dim_x=2, dim_z=1)
        kf.H = np.array([[1.0, 0.0]])
        self._kf = kf
        self._t: float | None = None
        self.initialised = False
        self.rejected = 0
        self.accepted = 0
        self.resets = 0
        self._in_a_row = 0

    @property
    def heading_deg(self) -> float | None:
        """Filtered heading in [0, 360) deg, None before the first measurement."""
        if not self.initialised:
            return None
        return math.degrees(float(self._kf.x[0, 0])) % 360.0

    @property
    def bias_rad_s(self) -> float:
        """Estimated yaw-rate bias of the gyro (rad/s)."""
        return float(self._kf.x[1, 0])

    def predict_to(self, t_s: float, rate_rad_s: float) -> None:
        """Advance to time t_s integrating the yaw rate (rad/s); ignores going back."""
        if self._t is None or not self.initialised:
            self._t = t_s
            return
        dt = t_s - self._t
        if dt <= 0:
            return
        cfg = self.config
        kf = self._kf
        kf.F = np.array([[1.0, -dt], [0.0, 1.0]])
        kf.B = np.array([[dt], [0.0]])
        q_psi = (cfg.gyro_noise_rad_s * dt) ** 2
        q_b = cfg.bias_walk_rad_s**2 * dt
        kf.Q = np.array([[q_psi, 0.0], [0.0, q_b]])
        kf.predict(u=np.array([[rate_rad_s]]))
        self._t = t_s

    def update(self, t_s: float, heading_deg: float, uncertainty_deg: float | None) -> bool:
        """Fuse a magnetic heading (deg); False when gated out as a transient."""
        cfg = self.config
        sigma = math.radians(math.hypot(cfg.heading_noise_deg, uncertainty_deg or 0.0))
        z = math.radians(heading_deg)
        kf = self._kf
        if not self.initialised:
            kf.x = np.array([[z], [0.0]])
            kf.P = np.diag([sigma**2, cfg.initial_bias_sigma_rad_s**2])
            self.initialised = True
            self._t = t_s
            return True
        kf.R = np.array([[sigma**2]])
        innovation = _wrap_pi(z - float(kf.x[0, 0]))
        s = float(kf.P[0, 0]) + sigma**2
        if abs(innovation) > cfg.gate_sigmas * math.sqrt(s):
            self.rejected += 1
            self._in_a_row += 1
            if self._in_a_row >= cfg.max_rejections:
                kf.x[0, 0] = z
                kf.P[0, 0] = sigma**2
                self.resets += 1
                self._in_a_row = 0
            return False
        self._in_a_row = 0
        kf.update(np.array([[float(kf.x[0, 0]) + innovation]]))
        self.accepted += 1
        return True
