"""The online estimator: accuracy, gates, state machine, fallbacks, robustness."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from magsphere.online import (
    ConfigError,
    EstimatorConfig,
    EstimatorState,
    FitModel,
    OnlineCalibrator,
    Reason,
)
from magsphere.online.batch import fit_batch, fit_ellipsoid_li_griffiths
from magsphere.online.extraction import calibration_from_ellipsoid
from magsphere.online.heading import magnetic_heading_deg
from magsphere.online.seed_model import PAPER_MODEL, PAPER_OFFSET_V, k_matrix
from magsphere.online.types import FitQuality

from magsphere import sim

F_UT = 50.0
_Q = FitQuality(0, 0.0, 0.0, 0.0, True)


def _run(raw, accel=None, config=None, field_strength=F_UT, **kw):
    est = OnlineCalibrator(config, field_strength=field_strength, **kw)
    est.update_many(raw, accel)
    est.finish()
    return est


def _batch_calibration(raw, field_strength=F_UT):
    return calibration_from_ellipsoid(fit_batch(raw), _Q, field_strength=field_strength)


def _heading_delta_deg(cal_a, cal_b, rec) -> float:
    """Largest heading difference (deg) between two calibrations on clean data."""
    ha = magnetic_heading_deg(cal_a.apply(rec.raw_clean), rec.accel_clean)
    hb = magnetic_heading_deg(cal_b.apply(rec.raw_clean), rec.accel_clean)
    return float(np.max(np.abs((ha - hb + 180.0) % 360.0 - 180.0)))


# ---------------------------------------------------------------- accuracy
def test_paper_values_round_trip():
    """Paper's kx..gamma and offset, 0.5 % noise, 2000 tumbled samples."""
    rng = np.random.default_rng(2012)
    field_nt = 50_000.0
    k = k_matrix(PAPER_MODEL)
    offset = np.array(PAPER_OFFSET_V)
    rec = sim.tumble(
        2000, rng, field_strength=field_nt, distortion=sim.Distortion(k, offset), noise_rel=0.005
    )
    est = _run(rec.raw, field_strength=field_nt, units="nT", convention="seed")
    cal = est.calibration
    assert est.state is EstimatorState.ACCEPTED and cal is not None
    s = cal.seed_model
    for got, want in ((s.kx, PAPER_MODEL.kx), (s.ky, PAPER_MODEL.ky), (s.kz, PAPER_MODEL.kz)):
        assert abs(got / want - 1.0) < 0.005
    for got, want in (
        (s.alpha_deg, PAPER_MODEL.alpha_deg),
        (s.beta_deg, PAPER_MODEL.beta_deg),
        (s.gamma_deg, PAPER_MODEL.gamma_deg),
    ):
        assert abs(got - want) < 0.1
    field_raw = field_nt * PAPER_MODEL.kx  # |K h| in V
    assert np.all(np.abs(cal.offset - offset) < 0.005 * field_raw)
    # seed convention: the matrix is the paper's K^-1, so K^-1 K = I for the fit
    assert cal.convention == "seed"
    assert np.allclose(cal.matrix @ k_matrix(s), np.eye(3), atol=1e-12)


@pytest.mark.parametrize("scale", ["uT", "counts"])
def test_noise_free_recovers_offset_and_matrix(scale):
    rng = np.random.default_rng(7)
    if scale == "uT":
        dist = sim.Distortion.random(rng, F_UT, scale_spread=0.3, max_angle_deg=8)
    else:  # raw counts in the thousands, strong anisotropy (like the QMC5883L log)
        k = np.diag([1596.0, 1085.0, 709.0]) / F_UT @ sim.Distortion.random(
            rng, F_UT, scale_spread=0.0, max_angle_deg=10, offset_rel=0.0
        ).k
        dist = sim.Distortion(k, np.array([6195.0, 248.0, 3480.0]))
    rec = sim.tumble(2000, rng, distortion=dist, noise_rel=0.0)
    est = _run(rec.raw)
    cal = est.calibration
    assert cal is not None and cal.model is FitModel.ELLIPSOID
    k_inv = np.linalg.inv(dist.k)
    radius = F_UT * np.mean(np.linalg.norm(dist.k, axis=0))
    assert np.max(np.abs(cal.offset - dist.offset)) < 1e-6 * radius
    # up to rotation: matrix^T matrix is rotation invariant
    want = k_inv.T @ k_inv
    assert np.max(np.abs(cal.matrix.T @ cal.matrix - want)) < 1e-6 * np.max(np.abs(want))
    # and the batch reference fits agree
    for e in (fit_ellipsoid_li_griffiths(rec.raw), fit_batch(rec.raw)):
        assert np.max(np.abs(e.center - dist.offset)) < 1e-6 * radius


def test_online_matches_batch_refinement_heading_error():
    ratios = []
    for seed in range(3):
        rng = np.random.default_rng(100 + seed)
        rec = sim.tumble(2000, rng, distortion=sim.Distortion.random(rng, F_UT), noise_rel=0.005)
        cal = _run(rec.raw).calibration
        batch = _batch_calibration(rec.raw)
        e_online = sim.heading_error_deg(cal.offset, cal.matrix, rec).rms_deg
        e_batch = sim.heading_error_deg(batch.offset, batch.matrix, rec).rms_deg
        ratios.append(e_online / e_batch)
    assert max(ratios) <= 1.10, ratios


def test_heading_uncertainty_tracks_actual_error():
    predicted, actual = [], []
    for seed in range(6):
        rng = np.random.default_rng(300 + seed)
        rec = sim.tumble(1500, rng, distortion=sim.Distortion.random(rng, F_UT), noise_rel=0.01)
        cal = _run(rec.raw).calibration
        predicted.append(cal.heading_uncertainty_deg)
        actual.append(sim.heading_error_deg(cal.offset, cal.matrix, rec).rms_deg)
    ratio = np.mean(actual) / np.mean(predicted)
    assert 0.5 < ratio < 2.0, (predicted, actual)


# ---------------------------------------------------------------- equivalence
@pytest.mark.parametrize("forgetting", [1.0, 0.999])
def test_per_sample_and_vectorised_paths_agree(forgetting):
    rng = np.random.default_rng(11)
    dist = sim.Distortion.random(rng, F_UT)
    rec = sim.tumble(3000, rng, distortion=dist, noise_rel=0.005)
    rec = sim.add_spikes(rec, rng, rate=0.02)
    rec = sim.add_burst(rec, start_s=40.0, duration_s=5.0, rel=0.3)
    raw = rec.raw.copy()
    raw[17] = np.nan
    cfg = EstimatorConfig(forgetting_factor=forgetting)
    one = OnlineCalibrator(cfg, field_strength=F_UT)
    for r, a in zip(raw, rec.accel, strict=True):
        one.update(r, a)
    many = OnlineCalibrator(cfg, field_strength=F_UT)
    many.update_many(raw[:1234], rec.accel[:1234])
    many.update_many(raw[1234:], rec.accel[1234:])
    for est in (one, many):
        est.finish()
    assert one.status == many.status
    za, zb = one.information(), many.information()
    assert np.max(np.abs(za - zb)) <= 1e-9 * np.max(np.abs(za))
    ca, cb = one.calibration, many.calibration
    assert np.max(np.abs(ca.matrix - cb.matrix)) <= 1e-9 * np.max(np.abs(ca.matrix))
    assert np.max(np.abs(ca.offset - cb.offset)) <= 1e-9 * np.max(np.abs(ca.offset))


@pytest.mark.slow
def test_ten_million_samples_no_blow_up():
    """Raw counts in the thousands, 10^7 samples with forgetting: stays finite and right."""
    rng = np.random.default_rng(3)
    k = np.diag([1596.0, 1085.0, 709.0]) / F_UT
    dist = sim.Distortion(k, np.array([6195.0, 248.0, 3480.0]))
    rec = sim.tumble(20_000, rng, distortion=dist, noise_rel=0.005, quantization=1.0)
    cfg = EstimatorConfig(forgetting_factor=0.9999, evaluate_every_accepted=200_000)
    est = OnlineCalibrator(cfg, field_strength=F_UT)
    for _ in range(500):
        est.update_many(rec.raw)
    est.finish()
    assert est.n_used == 10_000_000
    z = est.information()
    assert np.all(np.isfinite(z))
    assert np.all(np.linalg.eigvalsh(z) > -1e-9 * np.max(np.abs(z)))  # stays PSD
    cov = est.covariance()
    assert cov is not None and np.all(np.isfinite(cov))
    cal = est.calibration
    assert sim.heading_error_deg(cal.offset, cal.matrix, rec).rms_deg < 0.3


# ---------------------------------------------------------------- gates
def test_degenerate_data_never_accepted_each_with_its_reason():
    rng = np.random.default_rng(5)
    n = 1000
    ang = rng.uniform(0, 2 * np.pi, n)
    flat = np.column_stack([50 * np.cos(ang), 50 * np.sin(ang), np.zeros(n)])
    flat += rng.normal(size=(n, 3)) * 0.2 + [10.0, 20.0, 30.0]
    cluster = rng.normal(size=(n, 3)) * 0.5 + [40.0, 10.0, 5.0]
    two = cluster.copy()
    two[1::2] *= -1.0  # the sensor flips between two orientations
    t = rng.uniform(-1.5, 1.5, n)
    ph = rng.uniform(0, 2 * np.pi, n)
    r = np.sqrt(1 + t**2)
    hyperboloid = np.column_stack([r * np.cos(ph), r * np.sin(ph), t]) * 40.0
    hyperboloid += rng.normal(size=(n, 3)) * 0.2
    expected = {
        "plane of points": (flat, Reason.ILL_CONDITIONED, "vertical excitation"),
        "single cluster": (cluster, Reason.FIT_ERROR_TOO_HIGH, "fit error"),
        "two clusters": (two, Reason.LOW_COVERAGE, "coverage"),
        "hyperboloid": (hyperboloid, Reason.NOT_POSITIVE_DEFINITE, "not positive definite"),
    }
    for name, (pts, reason, text) in expected.items():
        est = OnlineCalibrator(field_strength=F_UT)
        for chunk in np.array_split(pts, 10):
            est.update_many(chunk)
            assert est.calibration is None, name
        est.finish()
        assert est.calibration is None, name
        assert est.state is not EstimatorState.ACCEPTED, name
        assert est.reason is reason, (name, est.message)
        assert text in est.message, (name, est.message)


def test_few_samples_collecting_with_reason():
    rng = np.random.default_rng(1)
    rec = sim.tumble(150, rng)
    est = _run(rec.raw)
    assert est.state is EstimatorState.COLLECTING
    assert est.reason is Reason.TOO_FEW_SAMPLES
    assert est.message == "samples 150 < 200"


def test_low_coverage_message_names_numbers():
    rng = np.random.default_rng(2)
    n = 500  # attitudes within a few degrees: a small cap of the sphere
    rot = sim._rotations(rng.uniform(-10, 10, n), rng.uniform(-10, 10, n), rng.uniform(0, 20, n))
    h = rot.inv().apply(sim.earth_field(F_UT, 60.0))
    est = _run(h + rng.normal(size=h.shape) * 0.2)
    assert est.calibration is None
    assert est.state is EstimatorState.COLLECTING
    assert est.reason is Reason.LOW_COVERAGE
    assert "coverage 6 % < 15 %" in est.message


def test_stationary_sensor_is_refused_as_not_a_surface():
    rng = np.random.default_rng(2)
    est = _run(sim.stationary(500, rng).raw)
    assert est.calibration is None
    assert est.reason is Reason.FIT_ERROR_TOO_HIGH


def test_config_validation_names_the_key():
    with pytest.raises(ConfigError, match="forgetting_factor"):
        EstimatorConfig(forgetting_factor=1.5)
    with pytest.raises(ConfigError, match="max_fit_error"):
        EstimatorConfig(max_fit_error=-0.1)
    with pytest.raises(ConfigError, match="min_samples"):
        EstimatorConfig(min_samples=0)


# ---------------------------------------------------------------- fallbacks
def test_level_drive_plane_model_with_accelerometer():
    """3000 samples, five yaw turns, roll/pitch within +-5 deg, accelerometer in the log,
    the inclination given (without it the vertical offset is not observable:
    tests/test_observability.py); the plane model keeps its nominal z row then."""
    for seed in range(3):
        rng = np.random.default_rng(seed)
        dist = sim.Distortion.random(rng, F_UT, scale_spread=0.2, max_angle_deg=5)
        rec = sim.level_drive(3000, rng, turns=5, max_tilt_deg=5.0, distortion=dist,
                              noise_rel=0.005)
        est = OnlineCalibrator(field_strength=F_UT, inclination_deg=60.0)
        est.update_many(rec.raw, rec.accel)
        est.finish()
        cal = est.calibration
        assert cal is not None and cal.model is FitModel.PLANE, est.message
        assert cal.extra["plane_z_row"] == "nominal"
        err = sim.heading_error_deg(cal.offset, cal.matrix, rec)
        assert err.rms_deg <= 1.0 and err.max_deg <= 1.0, (seed, err.rms_deg, err.max_deg)
        # a plain 3-D ellipsoid fit of the same data is off by several degrees
        plain = calibration_from_ellipsoid(fit_ellipsoid_li_griffiths(rec.raw), _Q,
                                           field_strength=F_UT)
        plain_err = sim.heading_error_deg(plain.offset, plain.matrix, rec)
        assert plain_err.max_deg >= 2.0, (seed, plain_err.max_deg)


def test_offset_only_fallback_when_coverage_is_low():
    """A quarter turn of yaw, roll/pitch within +-28 deg: not an ellipsoid, not a
    level turn, so an offset-only fit, good where it was fitted."""
    for seed in (9, 10):
        rng = np.random.default_rng(seed)
        n = 2000
        dist = sim.Distortion.random(rng, F_UT, scale_spread=0.05, max_angle_deg=2)
        rec = sim.from_attitude(
            rng.uniform(-28, 28, n), rng.uniform(-28, 28, n), rng.uniform(0, 90, n), rng,
            distortion=dist, noise_rel=0.005,
        )
        est = _run(rec.raw)
        cal = est.calibration
        assert cal is not None, est.message
        assert cal.model is FitModel.SPHERE, est.message
        assert est.last_coverage < EstimatorConfig().min_coverage_ellipsoid
        err = sim.heading_error_deg(cal.offset, cal.matrix, rec)
        assert err.rms_deg < 3.0  # the unmodelled 5 % soft iron, nothing worse
        assert np.max(np.abs(cal.offset - dist.offset)) < 0.06 * F_UT


def test_figure8_is_fitted_as_ellipsoid_not_sphere():
    """Partial but well-conditioned coverage: the full model, close to the batch fit."""
    for seed in (1, 2, 3):
        rng = np.random.default_rng(seed)
        dist = sim.Distortion.random(rng, F_UT, scale_spread=0.2, max_angle_deg=5.0)
        rec = sim.figure8(1500, rng, distortion=dist, noise_rel=0.005)
        est = _run(rec.raw, rec.accel)
        cal = est.calibration
        assert cal.model is FitModel.ELLIPSOID
        assert est.n_outliers + est.n_disturbed < 0.02 * len(rec)
        assert sim.heading_error_deg(cal.offset, cal.matrix, rec).rms_deg < 0.5


def test_full_yaw_with_limited_tilt_uses_the_plane_model():
    """Full yaw, roll/pitch within +-20 deg, no accelerometer: the plane model."""
    rng = np.random.default_rng(9)
    n = 2000
    dist = sim.Distortion.random(rng, F_UT, scale_spread=0.05, max_angle_deg=2)
    rec = sim.from_attitude(rng.uniform(-20, 20, n), rng.uniform(-20, 20, n),
                            rng.uniform(0, 360, n), rng, distortion=dist, noise_rel=0.005)
    cal = _run(rec.raw).calibration
    assert cal.model is FitModel.PLANE and cal.extra["plane_z_row"] == "nominal"
    assert sim.heading_error_deg(cal.offset, cal.matrix, rec).rms_deg < 1.0


# ---------------------------------------------------------------- robustness
@pytest.mark.slow
def test_windup_hour_of_level_driving_after_full_calibration():
    rng = np.random.default_rng(21)
    dist = sim.Distortion.random(rng, F_UT)
    tumble = sim.tumble(2000, rng, distortion=dist, noise_rel=0.005)
    cfg = EstimatorConfig(forgetting_factor=0.999)
    est = OnlineCalibrator(cfg, field_strength=F_UT)
    est.update_many(tumble.raw, tumble.accel)
    before = est.calibration
    assert before is not None and before.model is FitModel.ELLIPSOID
    err_before = sim.heading_error_deg(before.offset, before.matrix, tumble).rms_deg
    trace_before = np.trace(est.covariance())
    drive = sim.level_drive(180_000, rng, turns=120, max_tilt_deg=5.0, distortion=dist,
                            noise_rel=0.005)
    est.update_many(drive.raw, drive.accel)
    after = est.calibration
    err_after = sim.heading_error_deg(after.offset, after.matrix, tumble).rms_deg
    assert err_after <= max(1.1 * err_before, err_before + 0.02), (err_before, err_after)
    trace_after = np.trace(est.covariance())
    assert trace_after <= 10.0 * trace_before, (trace_before, trace_after)


def test_burst_of_thirty_percent_field_does_not_move_heading():
    rng = np.random.default_rng(31)
    dist = sim.Distortion.random(rng, F_UT)
    rec = sim.tumble(6000, rng, distortion=dist, noise_rel=0.005)
    rec = sim.add_burst(rec, start_s=60.0, duration_s=5.0, rel=0.3)  # samples 3000..3250
    est = OnlineCalibrator(field_strength=F_UT)
    est.update_many(rec.raw[:2990], rec.accel[:2990])
    before = est.calibration
    assert before is not None
    est.update_many(rec.raw[2990:], rec.accel[2990:])
    est.finish()
    assert est.n_outliers + est.n_disturbed >= 200
    assert _heading_delta_deg(before, est.calibration, rec) <= 0.5


def test_spikes_are_gated_and_counted():
    rng = np.random.default_rng(41)
    rec = sim.tumble(4000, rng, distortion=sim.Distortion.random(rng, F_UT), noise_rel=0.005)
    spiky = sim.add_spikes(rec, rng, rate=0.01, rel=2.0)
    est = _run(spiky.raw)
    assert est.n_outliers >= 0.5 * np.count_nonzero(spiky.disturbed[1000:])
    cal = est.calibration
    assert sim.heading_error_deg(cal.offset, cal.matrix, rec).rms_deg < 0.2


def test_never_worse_keeps_current_on_worse_candidate():
    """A calibration in force is kept when a candidate does worse on recent data.

    The gates are opened so the noisy samples are used (not gated out as a field
    change): the candidates are fitted to them and are 10x worse in heading than
    the calibration in force, and none of them may replace it."""
    rng = np.random.default_rng(51)
    dist = sim.Distortion.random(rng, F_UT)
    good = sim.tumble(3000, rng, distortion=dist, noise_rel=0.002)
    est = _run(good.raw)
    current = est.calibration
    # candidates are fitted to very noisy data of the same sensor
    noisy = sim.tumble(3000, rng, distortion=dist, noise_rel=0.04)
    cfg = EstimatorConfig(max_fit_error=0.2, outlier_gate=0.5, outlier_gate_min=0.5)
    est2 = OnlineCalibrator(cfg, field_strength=F_UT, initial=current)
    est2.update_many(noisy.raw[:600])
    est2.update_many(good.raw[:1000])
    est2.finish()
    assert est2.n_outliers == 0 and est2.n_evaluations >= 5  # the noisy samples were used
    cand = est2.candidate
    assert cand is not None and cand is not current
    err_cur = sim.heading_error_deg(current.offset, current.matrix, good).rms_deg
    err_cand = sim.heading_error_deg(cand.offset, cand.matrix, good).rms_deg
    assert err_cand > 3.0 * err_cur  # the candidate is worse: replacing would hurt
    assert est2.calibration is current and est2.counters.acceptances == 0
    assert est2.reason is Reason.KEPT_CURRENT and est2.state is EstimatorState.ACCEPTED


def test_never_worse_rule_on_the_recent_error_and_the_uncertainty():
    """The replacement rule itself: worse on recent data is never taken, however
    certain; better by min_improvement is; no worse and more certain is."""
    from magsphere.online.decision import FitFigures, decide

    rng = np.random.default_rng(52)
    rec = sim.tumble(2000, rng, distortion=sim.Distortion.random(rng, F_UT))
    current = _run(rec.raw).calibration
    cfg = EstimatorConfig()
    certain = replace(current, heading_uncertainty_deg=0.1 * current.heading_uncertainty_deg)
    vague = replace(current, heading_uncertainty_deg=2.0 * current.heading_uncertainty_deg)

    def verdict(e_new, e_cur, cand, final=False):
        fig = FitFigures(2000, FitModel.ELLIPSOID, 0.9, ellipsoid=cand.ellipsoid, condition=10.0,
                         fit_error=0.001, heading_uncertainty_deg=0.1, recent_error=e_new,
                         current_recent_error=e_cur, final=final)
        d = decide(cfg, fig, current, cand)
        assert (d.reason is Reason.ACCEPTED) == d.replace_current
        return d.replace_current

    assert not verdict(0.015, 0.01, certain)  # 1.5x worse: kept, even far more certain
    assert not verdict(0.015, 0.01, certain, final=True)
    assert not verdict(0.0105, 0.01, certain)  # beyond min_improvement worse
    assert verdict(0.0097, 0.01, vague)  # better by more than min_improvement
    assert not verdict(0.0099, 0.01, vague)  # better, but within the margin, less certain
    assert verdict(0.0101, 0.01, certain)  # no worse and more certain
    assert not verdict(0.0101, 0.01, current)  # no worse, equally certain: hysteresis
    assert verdict(0.0101, 0.01, current, final=True)  # ... except at the end of a log


def test_warm_start_is_in_force_from_the_first_sample():
    rng = np.random.default_rng(61)
    rec = sim.tumble(2000, rng, distortion=sim.Distortion.random(rng, F_UT))
    cal = _run(rec.raw).calibration
    est = OnlineCalibrator(field_strength=F_UT, initial=cal)
    assert est.state is EstimatorState.ACCEPTED and est.reason is Reason.WARM_START
    est.update(rec.raw[0])
    assert est.calibration is cal


# ---------------------------------------------------------------- alignment
def test_magnetometer_to_accelerometer_misalignment_is_estimated():
    """A sensor rotated by a few degrees: the ellipsoid cannot see it, the accelerometer can."""
    from scipy.spatial.transform import Rotation

    for seed in range(3):
        rng = np.random.default_rng(400 + seed)
        dist = sim.Distortion.random(rng, F_UT, scale_spread=0.2, max_angle_deg=5.0)
        fig8 = sim.figure8(1500, rng, distortion=dist, noise_rel=0.005)
        drive = sim.level_drive(3000, rng, turns=5, distortion=dist, noise_rel=0.005)
        rec = sim.concat(fig8, drive)
        est = _run(rec.raw, rec.accel)
        cal = est.calibration
        assert cal.alignment is not None and "alignment" in cal.extra
        # body_matrix @ K is (up to scale) the identity: the residual rotation is tiny
        r = cal.body_matrix @ dist.k
        residual = Rotation.from_matrix(r / np.cbrt(np.linalg.det(r))).magnitude()
        assert math.degrees(residual) < 0.2
        # the plain symmetric matrix leaves degrees of heading error in the level drive
        lvl = slice(1500, None)
        for m, limit in ((cal.body_matrix, 1.0), (cal.matrix, None)):
            h = magnetic_heading_deg((rec.raw_clean[lvl] - cal.offset) @ m.T,
                                     rec.accel_clean[lvl])
            err = (h - rec.yaw_deg[lvl] + 180.0) % 360.0 - 180.0
            rms = float(np.sqrt(np.mean(err**2)))
            if limit is not None:
                assert rms < limit, (seed, rms)
            else:
                unaligned = rms
        assert unaligned > 1.0  # the test case does need the alignment


def test_alignment_can_be_disabled_and_without_accel_is_absent():
    rng = np.random.default_rng(410)
    rec = sim.tumble(2000, rng, distortion=sim.Distortion.random(rng, F_UT))
    assert _run(rec.raw).calibration.alignment is None
    off = _run(rec.raw, rec.accel, config=EstimatorConfig(alignment_prior_deg=0.0))
    assert off.calibration.alignment is None
    on = _run(rec.raw, rec.accel)
    assert on.calibration.alignment is not None


def test_noise_information_is_the_noise_part_of_z():
    """E[Z(u + n)] - Z(u) = sigma^2 N(Z): the Jacobian part against finite
    differences, the whole against a Monte Carlo of noisy copies."""
    from magsphere.online import quadric

    rng = np.random.default_rng(3)
    u = rng.normal(size=(40, 3))
    w = rng.uniform(0.5, 2.0, 40)
    z = quadric.information(u, w)
    jj = np.zeros((10, 10))
    for k in range(u.shape[0]):
        jac = np.zeros((10, 3))
        for a in range(3):
            du = np.zeros(3)
            du[a] = 1e-4
            jac[:, a] = (quadric.design(u[k] + du)[0] - quadric.design(u[k] - du)[0]) / 2e-4
        jj += w[k] * jac @ jac.T
    h = np.zeros((10, 10))
    h[:, 9] += 3.0 * z[:, 8]
    h[9, :] += 3.0 * z[:, 8]
    assert np.max(np.abs(quadric.noise_information(z) - h - jj)) < 1e-6 * np.max(np.abs(jj))
    sigma = 0.05
    draws = np.array([quadric.information(u + sigma * rng.normal(size=u.shape), w)
                      for _ in range(3000)])
    bias = draws.mean(axis=0) - z
    se = draws.std(axis=0) / math.sqrt(draws.shape[0])
    assert np.max(np.abs(bias - sigma**2 * quadric.noise_information(z)) / (se + 1e-12)) < 5.0


def test_noise_bias_removed_on_a_hemisphere():
    """2 % noise on a hemisphere: the algebraic fit's O(sigma^2) bias moves the
    centre by ~0.8 % of F (0.35 deg of heading); with the correction it is gone."""
    for seed in range(2):
        rng = np.random.default_rng(7 + seed)
        rec = sim.hemisphere(20000, rng, distortion=sim.Distortion.random(rng, F_UT),
                             noise_rel=0.02)
        errs = {}
        default = EstimatorConfig().noise_bias_rounds
        for rounds in (default, 0):
            cal = _run(rec.raw, config=EstimatorConfig(noise_bias_rounds=rounds)).calibration
            off = np.linalg.solve(rec.distortion.k, cal.offset - rec.distortion.offset)
            errs[rounds] = (sim.heading_error_deg(cal.offset, cal.matrix, rec).rms_deg,
                            float(np.linalg.norm(off)) / F_UT)
        (h_on, off_on), (h_off, off_off) = errs[default], errs[0]
        assert h_on < 0.1 and off_on < 0.002, errs
        assert h_off > 0.25 and off_off > 0.005, errs  # what the correction removes


def _drifting_tumble(seed: int, n: int, per_hour: float = 0.2, rate_hz: float = 10.0):
    """Tumble with a linear offset drift of ``per_hour`` F per hour (random direction)."""
    rng = np.random.default_rng(seed)
    dist = sim.Distortion.random(rng, F_UT)
    rec = sim.tumble(n, rng, distortion=dist, noise_rel=0.005, rate_hz=rate_hz)
    d = rng.normal(size=3)
    d *= per_hour * F_UT * dist.raw_scale / 3600.0 / np.linalg.norm(d)
    return sim.add_offset_drift(rec, d)


def _last_heading_error(cal, rec, n_last: int = 300) -> float:
    return sim.heading_error_deg(cal.offset, cal.matrix, rec.subset(slice(-n_last, None))).rms_deg


def test_offset_drift_is_detected_and_tracked():
    """0.2 F/h for 20 min at 10 Hz: without tracking the fit averages the run and
    lags by degrees; the drift is detected and the heading follows it."""
    from magsphere.online.drift import DriftMode

    rec = _drifting_tumble(5, 12000)
    est = _run(rec.raw)
    assert est.drift_mode is DriftMode.TRACKING and est.n_drift_switches == 1
    assert est.calibration.model is FitModel.ELLIPSOID
    err = _last_heading_error(est.calibration, rec)
    assert err < 0.6, err
    untracked = _run(rec.raw, config=EstimatorConfig(drift_memory_samples=0)).calibration
    assert _last_heading_error(untracked, rec) > 3 * err  # what tracking is for


def test_static_recordings_never_switch_to_drift_tracking():
    for seed in range(3):
        rng = np.random.default_rng(40 + seed)
        rec = sim.tumble(20000, rng, distortion=sim.Distortion.random(rng, F_UT), noise_rel=0.005)
        est = _run(rec.raw)
        assert est.n_drift_switches == 0, (seed, est.last_drift_shift)


def test_drift_tracking_ends_when_the_drift_stops():
    from magsphere.online.drift import DriftMode

    drifting = _drifting_tumble(6, 12000)
    rng = np.random.default_rng(60)
    end = drifting.distortion.offset + drifting.offset_drift[-1]
    still = sim.tumble(16000, rng, distortion=replace(drifting.distortion, offset=end),
                       noise_rel=0.005, rate_hz=10.0)
    rec = sim.concat(drifting, still, allow_distortion_change=True)
    est = OnlineCalibrator(field_strength=F_UT)
    est.update_many(np.asarray(drifting.raw))
    assert est.drift_mode is DriftMode.TRACKING
    est.update_many(np.asarray(still.raw))
    est.finish()
    assert est.drift_mode is DriftMode.STATIC and est.n_drift_switches == 2
    assert _last_heading_error(est.calibration, rec) < 0.2


@pytest.mark.parametrize("seed", [4, 7])
def test_cold_start_spike_in_an_empty_direction_is_purged(seed):
    """A 1.3 F spike before the first acceptance, in a direction no sample covers
    yet: the purge at the first acceptance takes it back out (its gate there used
    to be the loose one of uncovered cells, and the error grew 1.6-1.9x)."""
    rng = np.random.default_rng(300 + seed)
    clean = sim.tumble(3000, rng, distortion=sim.Distortion.random(rng, F_UT), noise_rel=0.005)
    raw = np.array(clean.raw)
    d = clean.distortion
    far = -(raw[:300] - d.offset).mean(axis=0)
    raw[60] = d.offset + 1.3 * F_UT * d.raw_scale * far / np.linalg.norm(far)
    errs = []
    for r in (clean.raw, raw):
        cal = _run(r).calibration
        errs.append(sim.heading_error_deg(cal.offset, cal.matrix, clean).rms_deg)
    assert errs[1] < 1.1 * errs[0], errs


def test_offset_shift_regression_recovers_a_known_shift():
    from magsphere.online.drift import is_drift, offset_shift

    rng = np.random.default_rng(11)
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    w = np.diag([1.1, 0.9, 1.0]) / 40.0  # unit field = w @ (raw - offset)
    offset = np.array([5.0, -3.0, 2.0])
    delta = np.array([0.004, -0.002, 0.003])  # in units of F
    raw = offset + np.linalg.solve(w, (d + delta + 0.002 * rng.normal(size=d.shape)).T).T
    sh = offset_shift(raw, offset, w)
    assert np.allclose(sh.shift, delta, atol=5e-4) and sh.sigmas > 20 and sh.coverage > 0.9
    assert sh.misfit < 0.001
    assert is_drift(sh, 0.001, 6.0, 0.3, 3.0)
    # the same samples on a narrow arc: not enough directions to call it drift
    cap = offset_shift(raw[d[:, 2] > 0.5], offset, w)
    assert cap is not None and cap.coverage < 0.3
    assert not is_drift(cap, 0.001, 6.0, 0.3, 3.0)


# ---------------------------------------------------------- disturbance and change
def test_slow_ramp_of_external_field_does_not_move_the_calibration():
    """A parked car: a world-fixed field growing to 20 % of F over 60 s, staying 60 s,
    then gone. The accepted calibration moves the heading by < 0.5 deg."""
    rng = np.random.default_rng(33)
    dist = sim.Distortion.random(rng, F_UT)
    rec = sim.tumble(12_000, rng, distortion=dist, noise_rel=0.005)  # 240 s at 50 Hz
    ramped = rec
    for k in range(20):  # the ramp, 3 s steps from 1 % to 20 % of F
        ramped = sim.add_burst(ramped, start_s=60.0 + 3.0 * k, duration_s=3.0,
                               rel=0.01 * (k + 1), direction_world=[0.3, 1.0, 0.2])
    ramped = sim.add_burst(ramped, start_s=120.0, duration_s=60.0, rel=0.2,
                           direction_world=[0.3, 1.0, 0.2])  # parked alongside
    est = OnlineCalibrator(field_strength=F_UT)
    est.update_many(ramped.raw[:2990], ramped.accel[:2990])
    before = est.calibration
    assert before is not None and before.model is FitModel.ELLIPSOID
    in_force = [before]
    for i in range(2990, len(ramped), 250):
        est.update_many(ramped.raw[i:i + 250], ramped.accel[i:i + 250])
        if est.calibration is not in_force[-1]:
            in_force.append(est.calibration)
    est.finish()
    in_force.append(est.calibration)
    worst = max(_heading_delta_deg(before, cal, rec) for cal in in_force)
    assert worst < 0.5, worst


def test_real_change_is_reported_reaccepted_within_bound_and_never_worse():
    """A new payload shifts the offset by 20 % of F: the estimator says so (field
    changed), accepts a new calibration within 1500 samples of the change, and no
    calibration put in force meanwhile is worse on the new truth than the old one."""
    rng = np.random.default_rng(72)
    dist = sim.Distortion.random(rng, F_UT)
    first = sim.tumble(3000, rng, distortion=dist, noise_rel=0.005)
    shifted = sim.Distortion(dist.k, dist.offset + 0.2 * F_UT * np.array([0.0, 1.0, 0.0]))
    second = sim.tumble(6000, rng, distortion=shifted, noise_rel=0.005)
    est = OnlineCalibrator(field_strength=F_UT)
    est.update_many(first.raw)
    old = est.calibration
    assert old is not None

    def err(cal) -> float:
        return sim.heading_error_deg(cal.offset, cal.matrix, second).rms_deg

    old_err = err(old)
    assert old_err > 2.0  # the change matters
    reasons, reaccepted_at, in_force = set(), None, []
    for i in range(0, len(second), 100):
        est.update_many(second.raw[i:i + 100])
        reasons.add(est.status.reason)
        cal = est.calibration
        if cal is not old and (not in_force or cal is not in_force[-1]):
            in_force.append(cal)
            if reaccepted_at is None and err(cal) < 0.5:
                reaccepted_at = i + 100
    assert est.n_changes >= 1 and Reason.FIELD_CHANGED in reasons, reasons
    assert reaccepted_at is not None and reaccepted_at <= 1500, reaccepted_at
    assert all(err(cal) <= old_err for cal in in_force), [err(c) for c in in_force]
    est.finish()
    new = est.calibration
    assert new is not old and err(new) < 0.2
    assert math.isfinite(new.heading_uncertainty_deg)


def test_coverage_cell_index_matches_its_definition():
    """Equal-area cells: band from z = cos(colatitude), sector from the longitude."""
    from magsphere.online.coverage import cell_index

    rng = np.random.default_rng(8)
    d = np.vstack([rng.normal(size=(5000, 3)) * 40.0, np.eye(3), -np.eye(3),
                   [[0.0, 0.0, 0.0], [-1.0, -0.0, 0.0], [-1.0, 1e-18, 0.0]]])
    norm = np.linalg.norm(d, axis=1)
    norm[norm == 0] = 1.0
    z = np.clip(d[:, 2] / norm, -1.0, 1.0)
    for bands, sectors in ((16, 20), (8, 10)):
        band = np.minimum(((z + 1.0) * 0.5 * bands).astype(int), bands - 1)
        lon = np.arctan2(d[:, 1], d[:, 0])
        sector = np.minimum(((lon + np.pi) / (2 * np.pi) * sectors).astype(int), sectors - 1)
        np.testing.assert_array_equal(cell_index(d, bands, sectors), band * sectors + sector)
