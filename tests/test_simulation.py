"""Tests of the simulator and of its heading-error evaluation (magsphere.sim)."""

from __future__ import annotations

import numpy as np
import pytest
from magsphere.online.seed_model import PAPER_MODEL, PAPER_OFFSET_V, k_matrix
from scipy.spatial.transform import Rotation

from magsphere import sim

F = 50.0


def _conventions_heading(m: np.ndarray, f: np.ndarray) -> np.ndarray:
    """CONVENTIONS.md written out independently of the module under test."""
    roll = np.arctan2(-f[:, 1], -f[:, 2])
    pitch = np.arctan2(f[:, 0], np.sqrt(f[:, 1] ** 2 + f[:, 2] ** 2))
    mx, my, mz = m.T
    hx = mx * np.cos(pitch) + my * np.sin(roll) * np.sin(pitch) + mz * np.cos(roll) * np.sin(pitch)
    hy = my * np.cos(roll) - mz * np.sin(roll)
    return np.mod(np.degrees(np.arctan2(-hy, hx)), 360.0), np.degrees(roll), np.degrees(pitch)


def _angdiff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (np.asarray(a) - np.asarray(b) + 180.0) % 360.0 - 180.0


@pytest.mark.parametrize("scenario", [sim.tumble, sim.figure8, sim.level_drive, sim.hemisphere])
def test_conventions_formulas_recover_attitude(scenario):
    rec = scenario(2000, np.random.default_rng(1), distortion=sim.Distortion.paper())
    heading, roll, pitch = _conventions_heading(rec.field_body, rec.accel_clean)
    assert np.max(np.abs(_angdiff(heading, rec.yaw_deg))) < 1e-9
    assert np.max(np.abs(roll - rec.roll_deg)) < 1e-9
    assert np.max(np.abs(pitch - rec.pitch_deg)) < 1e-9
    # the module's private helpers agree with the independent implementation
    r2, p2 = sim._roll_pitch_deg(rec.accel_clean)
    h2 = sim._heading_deg(rec.field_body, r2, p2)
    assert np.max(np.abs(_angdiff(h2, heading))) < 1e-9


def test_level_at_rest_and_north():
    rec = sim.stationary(3, np.random.default_rng(0), attitude_deg=(0.0, 0.0, 0.0),
                         accel_noise=0.0, noise_rel=0.0)
    np.testing.assert_allclose(rec.accel_clean[0], [0.0, 0.0, -sim.GRAVITY], atol=1e-12)
    inc = np.radians(60.0)
    np.testing.assert_allclose(rec.field_body[0], F * np.array([np.cos(inc), 0, np.sin(inc)]),
                               atol=1e-12)
    # heading east: field points to the vehicle's left (-y)
    east = sim.stationary(1, np.random.default_rng(0), attitude_deg=(0.0, 0.0, 90.0))
    assert east.field_body[0, 1] < -1.0 and abs(east.field_body[0, 0]) < 1e-9


def test_recording_truth_consistent():
    d = sim.Distortion.paper()
    rec = sim.tumble(500, np.random.default_rng(2), distortion=d)
    np.testing.assert_allclose(np.linalg.norm(rec.field_body, axis=1), F, rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(rec.accel_clean, axis=1), sim.GRAVITY, rtol=1e-12)
    np.testing.assert_allclose(rec.raw_clean, rec.field_body @ d.k.T + d.offset, atol=1e-12)
    assert np.all((rec.yaw_deg >= 0) & (rec.yaw_deg < 360))
    assert not rec.disturbed.any()
    np.testing.assert_allclose(np.diff(rec.t_s), 1 / 50.0)
    with pytest.raises(ValueError):
        rec.raw[0, 0] = 1.0  # read-only


def test_paper_distortion():
    d = sim.Distortion.paper()
    np.testing.assert_allclose(d.k, k_matrix(PAPER_MODEL) * 1000.0, rtol=1e-15)
    np.testing.assert_allclose(d.offset, PAPER_OFFSET_V)
    seed = sim.Distortion.from_seed(PAPER_MODEL, PAPER_OFFSET_V)
    np.testing.assert_allclose(seed.k * 1000.0, d.k)
    h = np.array([[10.0, -20.0, 30.0]])
    np.testing.assert_allclose(d.apply(h), h @ d.k.T + d.offset)


def test_random_distortion_bounds():
    rng = np.random.default_rng(3)
    for _ in range(20):
        d = sim.Distortion.random(rng, F, scale_spread=0.2, max_angle_deg=5, offset_rel=0.5)
        sv = np.linalg.svd(d.k, compute_uv=False)
        assert 0.7 < sv.min() and sv.max() < 1.3
        assert np.all(np.abs(d.offset) <= 0.5 * F)
    ident = sim.Distortion.identity()
    assert np.array_equal(ident.k, np.eye(3)) and not ident.offset.any()


def test_identity_calibration_undistorted_zero_error():
    rec = sim.tumble(1000, np.random.default_rng(4))
    err = sim.heading_error_deg(np.zeros(3), np.eye(3), rec)
    assert err.max_deg < 1e-9
    np.testing.assert_allclose(err.rotation, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("kind", ["paper", "random"])
def test_true_calibration_zero_error(kind):
    rng = np.random.default_rng(5)
    d = sim.Distortion.paper() if kind == "paper" else sim.Distortion.random(rng, F)
    rec = sim.tumble(2000, rng, distortion=d)
    offset, matrix = d.calibration()
    err = sim.heading_error_deg(offset, matrix, rec)
    assert err.max_deg < 1e-6 and err.rms_deg < 1e-6
    assert sim.field_spread(offset, matrix, rec.raw_clean) < 1e-12
    np.testing.assert_allclose(sim.heading_error_deg(d.offset, np.linalg.inv(d.k), rec).max_deg,
                               err.max_deg)


def test_wrong_offset_gives_error():
    d = sim.Distortion.paper()
    rec = sim.tumble(2000, np.random.default_rng(6), distortion=d)
    wrong = d.offset + np.array([0.2, 0.0, 0.0]) * F * d.raw_scale
    err = sim.heading_error_deg(wrong, np.linalg.inv(d.k), rec)
    assert err.rms_deg > 1.0 and err.max_deg > 1.0
    assert sim.field_spread(wrong, np.linalg.inv(d.k), rec.raw_clean) > 0.01


def test_rotated_calibration_rotation_removed():
    rng = np.random.default_rng(7)
    d = sim.Distortion.random(rng, F)
    rec = sim.figure8(2000, rng, distortion=d)
    rot = Rotation.from_rotvec([0.2, -0.3, 0.4]).as_matrix()
    err = sim.heading_error_deg(d.offset, rot @ np.linalg.inv(d.k), rec)
    assert err.max_deg < 1e-6
    np.testing.assert_allclose(err.rotation, rot.T, atol=1e-9)
    assert abs(np.linalg.det(err.rotation) - 1.0) < 1e-12


def test_noisy_evaluation_small_but_nonzero():
    d = sim.Distortion.paper()
    rec = sim.tumble(2000, np.random.default_rng(8), distortion=d, noise_rel=0.005)
    err = sim.heading_error_deg(*d.calibration(), rec, use_clean=False)
    assert 0.01 < err.rms_deg < 2.0


@pytest.mark.parametrize("turns", [5, -2, 3.5])
def test_level_drive_tilt_and_turns(turns):
    rec = sim.level_drive(5000, np.random.default_rng(9), turns=turns, max_tilt_deg=5.0)
    assert np.max(np.abs(rec.roll_deg)) <= 5.0 + 1e-12
    assert np.max(np.abs(rec.pitch_deg)) <= 5.0 + 1e-12
    assert np.max(np.abs(rec.roll_deg)) > 1.0  # some tilt actually happens
    yaw = np.degrees(np.unwrap(np.radians(rec.yaw_deg)))
    assert yaw[-1] - yaw[0] == pytest.approx(360.0 * turns, abs=1e-6)
    steps = np.diff(yaw) * np.sign(turns)
    assert np.all(steps > 0)  # monotonic
    assert steps.max() / steps.min() > 1.2  # with speed variation


def test_figure8_ranges():
    rec = sim.figure8(5000, np.random.default_rng(10))
    assert np.max(np.abs(rec.roll_deg)) <= 60.0 + 1e-9
    assert np.max(np.abs(rec.pitch_deg)) <= 45.0 + 1e-9
    assert np.max(np.abs(rec.roll_deg)) > 50.0
    yaw = np.degrees(np.unwrap(np.radians(rec.yaw_deg)))
    assert 200.0 < yaw.max() - yaw.min() <= 240.0 + 1e-9


def test_hemisphere_body_z_down():
    rec = sim.hemisphere(3000, np.random.default_rng(11))
    assert np.all(rec.accel_clean[:, 2] < 0)  # body z has a positive world-down component
    tumble = sim.tumble(3000, np.random.default_rng(11))
    assert np.mean(tumble.accel_clean[:, 2] > 0) > 0.3


def test_stationary_constant():
    rec = sim.stationary(100, np.random.default_rng(12), attitude_deg=(3.0, -4.0, 200.0))
    assert np.ptp(rec.raw_clean, axis=0).max() < 1e-12
    assert np.all(rec.yaw_deg == 200.0)
    assert np.ptp(rec.raw, axis=0).max() > 0


def test_noise_std_matches():
    d = sim.Distortion.paper()
    rec = sim.tumble(20000, np.random.default_rng(13), distortion=d, noise_rel=0.005)
    expected = 0.005 * F * np.mean(np.linalg.norm(d.k, axis=0))
    assert rec.noise_std_raw == pytest.approx(expected)
    std = np.std(rec.raw - rec.raw_clean, axis=0)
    np.testing.assert_allclose(std, expected, rtol=0.1)
    np.testing.assert_allclose(np.std(rec.accel - rec.accel_clean, axis=0), 0.02, rtol=0.1)


def test_quantization():
    q = 0.01
    rec = sim.tumble(500, np.random.default_rng(14), distortion=sim.Distortion.paper(),
                     quantization=q)
    np.testing.assert_allclose(rec.raw / q, np.round(rec.raw / q), atol=1e-9)


def test_reproducible():
    a = sim.figure8(300, np.random.default_rng(15), distortion=sim.Distortion.paper())
    b = sim.figure8(300, np.random.default_rng(15), distortion=sim.Distortion.paper())
    assert np.array_equal(a.raw, b.raw) and np.array_equal(a.accel, b.accel)


def test_burst_only_inside_window():
    rec = sim.level_drive(1000, np.random.default_rng(16), distortion=sim.Distortion.paper())
    burst = sim.add_burst(rec, start_s=5.0, duration_s=4.0, rel=0.3)
    inside = (rec.t_s >= 5.0) & (rec.t_s < 9.0)
    assert np.array_equal(burst.disturbed, inside)
    off = rec.distortion.offset
    d_raw = np.abs(np.linalg.norm(burst.raw - off, axis=1) - np.linalg.norm(rec.raw - off, axis=1))
    assert np.all(d_raw[~inside] == 0.0)
    assert np.all(d_raw[inside] > 0.0)
    assert np.all(np.linalg.norm(burst.raw_clean - rec.raw_clean, axis=1)[inside] > 0.1 * 0.3 * F
                  * rec.distortion.raw_scale)
    assert np.array_equal(burst.field_body, rec.field_body)
    # the disturbance is visible in heading unless its samples are excluded
    cal = rec.distortion.calibration()
    assert sim.heading_error_deg(*cal, burst).max_deg < 1e-6
    assert sim.heading_error_deg(*cal, burst, exclude_disturbed=False).max_deg > 5.0


def test_burst_fixed_in_world():
    rec = sim.tumble(200, np.random.default_rng(17))  # identity distortion
    burst = sim.add_burst(rec, 0.0, 100.0, rel=0.3, direction_world=[0.0, 0.0, 1.0])
    extra = burst.raw_clean - rec.raw_clean
    rot = Rotation.from_euler("ZYX", np.column_stack([rec.yaw_deg, rec.pitch_deg, rec.roll_deg]),
                              degrees=True)
    np.testing.assert_allclose(rot.apply(extra), np.tile([0, 0, 0.3 * F], (200, 1)), atol=1e-9)


def test_spikes_and_drift():
    rng = np.random.default_rng(18)
    rec = sim.tumble(5000, rng, distortion=sim.Distortion.paper())
    spiky = sim.add_spikes(rec, rng, rate=0.01, rel=2.0)
    assert 20 < spiky.disturbed.sum() < 90
    jump = np.linalg.norm(spiky.raw_clean - rec.raw_clean, axis=1)
    np.testing.assert_allclose(jump[spiky.disturbed], 2.0 * F * rec.distortion.raw_scale)
    assert np.all(jump[~spiky.disturbed] == 0)
    drift = sim.add_offset_drift(rec, [0.001, 0.0, -0.002])
    dt = rec.t_s[-1] - rec.t_s[0]
    expected = [0.001 * dt, 0.0, -0.002 * dt]
    np.testing.assert_allclose(drift.raw_clean[-1] - rec.raw_clean[-1], expected)
    np.testing.assert_allclose(drift.offset_drift[-1], expected)
    assert not drift.disturbed.any()


def test_concat():
    rng = np.random.default_rng(19)
    d = sim.Distortion.paper()
    a = sim.tumble(100, rng, distortion=d)
    b = sim.add_burst(sim.level_drive(200, rng, distortion=d), 1.0, 1.0)
    c = sim.concat(a, b)
    assert len(c) == 300 and c.scenario == "tumble+level_drive"
    np.testing.assert_allclose(np.diff(c.t_s), 1 / 50.0)
    assert np.array_equal(c.disturbed[100:], b.disturbed)
    with pytest.raises(ValueError):
        sim.concat(a, sim.tumble(10, rng, distortion=sim.Distortion.identity()))
    mixed = sim.concat(a, sim.tumble(10, rng), allow_distortion_change=True)
    assert np.array_equal(mixed.distortion.k, np.eye(3))


def test_field_spread_identity():
    rec = sim.tumble(500, np.random.default_rng(20))
    assert sim.field_spread(np.zeros(3), np.eye(3), rec.raw_clean) < 1e-12
