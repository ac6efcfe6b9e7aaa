"""Gyro-aided heading filter: smoother heading, transients rejected."""

from __future__ import annotations

import math

import numpy as np
import pytest
from magsphere.online.heading_filter import HeadingFilter, HeadingFilterConfig, yaw_rate


def _wrap180(a):
    return (a + 180.0) % 360.0 - 180.0


def _drive(n=3000, dt=0.02, seed=0):
    rng = np.random.default_rng(seed)
    rate = 0.3 * np.sin(np.arange(n) * dt * 0.5)  # rad/s
    psi = np.cumsum(rate) * dt
    bias = 0.01
    gyro_z = rate + bias + rng.normal(size=n) * 0.005
    mag = np.degrees(psi) + rng.normal(size=n) * 2.0  # noisy magnetic heading
    return np.arange(n) * dt, np.degrees(psi) % 360.0, gyro_z, mag % 360.0


def test_filter_is_smoother_than_the_magnetometer_and_learns_bias():
    t, truth, gyro_z, mag = _drive()
    f = HeadingFilter()
    out = []
    for k in range(len(t)):
        f.predict_to(t[k], yaw_rate((0.0, 0.0, gyro_z[k]), 0.0, 0.0))
        f.update(t[k], mag[k], 0.1)
        out.append(f.heading_deg)
    err_mag = np.sqrt(np.mean(_wrap180(mag[500:] - truth[500:]) ** 2))
    err_kf = np.sqrt(np.mean(_wrap180(np.array(out[500:]) - truth[500:]) ** 2))
    assert err_kf < 0.5 * err_mag
    assert abs(f.bias_rad_s - 0.01) < 0.005


def test_magnetic_transient_is_gated_and_counted():
    t, truth, gyro_z, mag = _drive(seed=1)
    mag = mag.copy()
    mag[1500:1750] = (mag[1500:1750] + 40.0) % 360.0  # a 5 s magnetic disturbance
    f = HeadingFilter()
    worst = 0.0
    for k in range(len(t)):
        f.predict_to(t[k], yaw_rate((0.0, 0.0, gyro_z[k]), 0.0, 0.0))
        f.update(t[k], mag[k], 0.1)
        if 1500 <= k < 1750:
            worst = max(worst, abs(_wrap180(f.heading_deg - truth[k])))
    assert f.rejected >= 200
    assert worst < 5.0


def test_reset_after_persistent_rejection():
    f = HeadingFilter(HeadingFilterConfig(max_rejections=10))
    f.update(0.0, 0.0, 0.1)
    for k in range(1, 40):
        f.predict_to(k * 0.02, 0.0)
        f.update(k * 0.02, 90.0, 0.1)
    assert f.resets >= 1
    assert abs(_wrap180(f.heading_deg - 90.0)) < 5.0


def test_yaw_rate_projection_and_config_validation():
    assert yaw_rate((0.0, 0.0, 1.0), 0.0, 0.0) == pytest.approx(1.0)
    assert yaw_rate((0.0, 1.0, 0.0), math.pi / 2, 0.0) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="gate_sigmas"):
        HeadingFilterConfig(gate_sigmas=-1.0)
