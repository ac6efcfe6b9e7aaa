"""Tests of online/heading.py against the formulas of CONVENTIONS.md."""

from __future__ import annotations

import math

import numpy as np
import pytest
from magsphere.online.heading import (
    horizontal_field,
    magnetic_heading_deg,
    magnetic_heading_deg_scalar,
    roll_pitch_rad,
    true_heading_deg,
)
from scipy.spatial.transform import Rotation

G = 9.80665
LEVEL = np.array([0.0, 0.0, -G])
B_NED = np.array([20.0, 0.0, 45.0])  # uT, magnetic north and down (declination 0)


def ang_diff(a, b):
    """Smallest absolute difference of two angles (deg)."""
    d = np.mod(np.asarray(a) - np.asarray(b) + 180.0, 360.0) - 180.0
    return np.abs(d)


def body_from_ypr(yaw_deg: float, pitch_deg: float, roll_deg: float):
    """Body field and specific force for body-to-NED R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r = Rotation.from_euler("ZYX", [yaw_deg, pitch_deg, roll_deg], degrees=True).as_matrix()
    return r.T @ B_NED, r.T @ np.array([0.0, 0.0, -G])


def test_level_cardinal_directions():
    # heading = atan2(-h_y, h_x) with h = m when level
    assert magnetic_heading_deg(np.array([20.0, 0.0, 45.0])) == 0.0
    assert magnetic_heading_deg(np.array([0.0, -20.0, 45.0])) == pytest.approx(90.0)
    assert magnetic_heading_deg(np.array([-20.0, 0.0, 45.0])) == pytest.approx(180.0)
    assert magnetic_heading_deg(np.array([0.0, 20.0, 45.0])) == pytest.approx(270.0)
    # an explicit level accelerometer changes nothing
    m = np.array([3.0, -4.0, 40.0])
    assert magnetic_heading_deg(m, LEVEL) == pytest.approx(magnetic_heading_deg(m), abs=1e-12)
    assert magnetic_heading_deg(m) == pytest.approx(math.degrees(math.atan2(4.0, 3.0)))


def test_level_vehicle_facing_east_reads_field_on_minus_y():
    m, f = body_from_ypr(90.0, 0.0, 0.0)
    np.testing.assert_allclose(m, [0.0, -20.0, 45.0], atol=1e-12)
    assert magnetic_heading_deg(m, f) == pytest.approx(90.0)


def test_wrap_to_0_360():
    # just below north (a tiny positive h_y) wraps to just below 360, never negative
    h = magnetic_heading_deg(np.array([1.0, 1e-3, 0.0]))
    assert 359.9 < h < 360.0
    # a tiny h_y must not produce 360.0 (np.mod(-1e-17, 360) == 360.0)
    tiny = magnetic_heading_deg(np.array([1.0, 1e-300, 0.0]))
    assert 0.0 <= tiny < 360.0
    assert 0.0 <= magnetic_heading_deg_scalar(1.0, 1e-300, 0.0) < 360.0
    many = magnetic_heading_deg(np.random.default_rng(1).normal(size=(1000, 3)))
    assert np.all((many >= 0.0) & (many < 360.0))


@pytest.mark.parametrize(
    "yaw,pitch,roll",
    [
        (0.0, 0.0, 0.0),
        (30.0, 10.0, -20.0),
        (135.0, -25.0, 15.0),
        (200.0, 40.0, 60.0),
        (315.0, -60.0, -120.0),
        (359.5, 5.0, 170.0),
    ],
)
def test_tilt_round_trip(yaw, pitch, roll):
    m, f = body_from_ypr(yaw, pitch, roll)
    r, p = roll_pitch_rad(f)
    assert math.degrees(r) == pytest.approx(roll, abs=1e-9)
    assert math.degrees(p) == pytest.approx(pitch, abs=1e-9)
    h_x, h_y = horizontal_field(m, r, p)
    # the level-frame field is B_NED turned by -yaw about down
    assert float(h_x) == pytest.approx(B_NED[0] * math.cos(math.radians(yaw)), abs=1e-9)
    assert float(h_y) == pytest.approx(-B_NED[0] * math.sin(math.radians(yaw)), abs=1e-9)
    assert ang_diff(magnetic_heading_deg(m, f), yaw) < 1e-9
    assert ang_diff(magnetic_heading_deg_scalar(*m, *f), yaw) < 1e-9


def test_tilt_round_trip_vectorised():
    rng = np.random.default_rng(7)
    n = 500
    ypr = np.column_stack(
        [rng.uniform(0, 360, n), rng.uniform(-85, 85, n), rng.uniform(-179, 179, n)]
    )
    rot = Rotation.from_euler("ZYX", ypr, degrees=True).as_matrix()
    m = np.einsum("nji,j->ni", rot, B_NED)
    f = np.einsum("nji,j->ni", rot, np.array([0.0, 0.0, -G]))
    heading = magnetic_heading_deg(m, f)
    assert heading.shape == (n,)
    assert np.max(ang_diff(heading, ypr[:, 0])) < 1e-9
    roll, pitch = roll_pitch_rad(f)
    assert np.max(np.abs(np.degrees(pitch) - ypr[:, 1])) < 1e-9
    assert np.max(ang_diff(np.degrees(roll), ypr[:, 2])) < 1e-9


def test_scalar_matches_vectorised():
    rng = np.random.default_rng(3)
    m = rng.normal(scale=30.0, size=(2000, 3))
    f = rng.normal(scale=5.0, size=(2000, 3)) + LEVEL
    vec = magnetic_heading_deg(m, f)
    sca = np.array([magnetic_heading_deg_scalar(*mi, *fi) for mi, fi in zip(m, f, strict=True)])
    assert np.max(ang_diff(vec, sca)) < 1e-9
    vec_level = magnetic_heading_deg(m)
    sca_level = np.array([magnetic_heading_deg_scalar(*mi) for mi in m])
    assert np.max(ang_diff(vec_level, sca_level)) < 1e-9


def test_shapes_and_types():
    m = np.array([20.0, -5.0, 40.0])
    assert isinstance(magnetic_heading_deg(m), float)
    assert isinstance(magnetic_heading_deg(m, LEVEL), float)
    out = magnetic_heading_deg(np.tile(m, (4, 1)), LEVEL)  # one accel row for all
    assert out.shape == (4,)
    r, p = roll_pitch_rad(LEVEL)
    assert np.ndim(r) == 0 and float(r) == 0.0 and float(p) == 0.0
    r, p = roll_pitch_rad(np.tile(LEVEL, (3, 1)))
    assert r.shape == (3,) and p.shape == (3,)


def test_true_heading():
    assert true_heading_deg(350.0, 15.0) == pytest.approx(5.0)
    assert true_heading_deg(10.0, -15.0) == pytest.approx(355.0)
    assert isinstance(true_heading_deg(10.0, 1.0), float)
    np.testing.assert_allclose(true_heading_deg(np.array([0.0, 180.0]), 2.5), [2.5, 182.5])
    assert 0.0 <= true_heading_deg(1e-300, -1e-300 * 2) < 360.0


def test_bad_input_raises():
    m = np.array([[1.0, 2.0, 3.0], [1.0, np.nan, 3.0], [np.inf, 0.0, 0.0]])
    with pytest.raises(ValueError, match="field row 1"):
        magnetic_heading_deg(m)
    good = np.ones((3, 3))
    accel = np.array([[0.0, 0.0, -G], [0.0, 0.0, -G], [0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="accel row 2 has zero norm"):
        magnetic_heading_deg(good, accel)
    with pytest.raises(ValueError, match="accel row 0 is not finite"):
        roll_pitch_rad(np.array([np.nan, 0.0, -G]))
    with pytest.raises(ValueError, match="rows"):
        magnetic_heading_deg(good, np.tile(LEVEL, (2, 1)))
    with pytest.raises(ValueError, match="shape"):
        magnetic_heading_deg(np.ones(4))
    with pytest.raises(ValueError, match="not finite"):
        magnetic_heading_deg_scalar(1.0, math.nan, 0.0)
    with pytest.raises(ValueError, match="not finite"):
        magnetic_heading_deg_scalar(1.0, 0.0, 0.0, 0.0, math.inf, -G)
    with pytest.raises(ValueError, match="zero norm"):
        magnetic_heading_deg_scalar(1.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="all of ax, ay, az"):
        magnetic_heading_deg_scalar(1.0, 0.0, 0.0, 0.0, None, -G)
    with pytest.raises(ValueError, match="declination_deg is not finite"):
        true_heading_deg(10.0, math.nan)
    with pytest.raises(ValueError, match="index 1"):
        true_heading_deg(np.array([1.0, math.inf]), 0.0)


def test_true_heading_scalar_matches_the_vectorised_one():
    from magsphere.online.heading import true_heading_deg_scalar

    rng = np.random.default_rng(5)
    for mag, dec in zip(rng.uniform(0, 360, 200), rng.uniform(-30, 30, 200), strict=True):
        assert true_heading_deg_scalar(float(mag), float(dec)) == pytest.approx(
            float(true_heading_deg(mag, dec)), abs=1e-9)
    assert true_heading_deg_scalar(359.5, 1.0) == pytest.approx(0.5)
    assert 0.0 <= true_heading_deg_scalar(-1e-17, 0.0) < 360.0
    with pytest.raises(ValueError, match="not finite"):
        true_heading_deg_scalar(float("nan"), 1.0)
