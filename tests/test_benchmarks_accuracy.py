"""The side-by-side benchmark suite runs, and every peer method is implemented right.

The smoke test runs ``benchmarks.accuracy.main(["--quick"])``: it checks that the
suite finishes and prints its tables, and that every method gives a finite
heading error on the full-tumble row -- not the numbers themselves. The unit
checks feed each peer noise-free data from a distortion its model can represent
and check that it recovers the offset (and the heading) to within its model's
ability.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchmarks import accuracy, bound
from benchmarks.peers import (
    CalibrationFailed,
    ardupilot,
    available_methods,
    crassidis,
    magcal_pypi,
    magsphere_batch,
    magsphere_online,
    motioncal,
    sphere,
    twostep,
)
from magsphere import sim

F = 50.0


def _offset_error(off: np.ndarray, rec: sim.Recording) -> float:
    """|K^-1 (offset - g)| / F."""
    return float(np.linalg.norm(np.linalg.solve(rec.distortion.k, off - rec.distortion.offset))
                 / rec.field_strength)


@pytest.fixture(scope="module")
def clean_tumble() -> sim.Recording:
    rng = np.random.default_rng(123)
    return sim.tumble(2000, rng, distortion=sim.Distortion.random(rng, F), noise_rel=0.0)


# ------------------------------------------------------------------ the suite
@pytest.mark.slow
def test_quick_suite_runs_and_prints_every_table(capsys: pytest.CaptureFixture[str]) -> None:
    assert accuracy.main(["--quick"]) == 0
    out = capsys.readouterr().out
    for title in ("Calibration-alone heading error", "Ratio to the Cramér-Rao bound",
                  "|B| spread", "Offset error", "Samples until the heading error stays",
                  "CPU time per sample", "Efficiency", "Real recordings", "Targets"):
        assert title in out, title
    section = out.split("#### Calibration-alone heading error")[1].split("####")[0]
    lines = section.splitlines()
    header = next(ln for ln in lines if ln.startswith("| scenario"))
    row = next(ln for ln in lines if ln.startswith("| full tumble |"))
    cols = [c.strip() for c in header.strip().strip("|").split("|")]
    cells = [c.strip() for c in row.strip().strip("|").split("|")]
    for m in available_methods():
        value = cells[cols.index(m.label)]
        assert math.isfinite(float(value.split()[0])), (m.label, value)


# ------------------------------------------------------------------ peers
def test_sphere_fit_recovers_a_pure_offset() -> None:
    rng = np.random.default_rng(5)
    dist = sim.Distortion(np.eye(3) * 1.3, np.array([12.0, -7.0, 30.0]))
    rec = sim.tumble(500, rng, distortion=dist, noise_rel=0.0)
    off, mat = sphere.calibrate(rec.raw, None, F)
    assert np.allclose(off, dist.offset, atol=1e-9 * F)
    assert np.allclose(mat, np.eye(3) / 1.3, rtol=1e-9)


@pytest.mark.parametrize("module", [ardupilot, motioncal, twostep, magsphere_online,
                                    magsphere_batch])
def test_peer_recovers_a_noise_free_distortion(module, clean_tumble: sim.Recording) -> None:
    off, mat = module.calibrate(clean_tumble.raw, None, F, gain=1.0, noise_std=1e-4 * F)
    assert _offset_error(off, clean_tumble) < 0.01
    assert sim.heading_error_deg(off, mat, clean_tumble).rms_deg < 0.05


def test_crassidis_ukf_recovers_a_noise_free_distortion(clean_tumble: sim.Recording) -> None:
    off, mat = crassidis.calibrate(clean_tumble.raw, None, F, noise_std=1e-4 * F)
    assert _offset_error(off, clean_tumble) < 0.01
    assert sim.heading_error_deg(off, mat, clean_tumble).rms_deg < 0.05


def test_crassidis_curve_has_a_calibration_at_the_end(clean_tumble: sim.Recording) -> None:
    cur = crassidis.curve(clean_tumble.raw[:600], None, F, [5, 300, 600], noise_std=1e-4 * F)
    assert cur[0] is None  # fewer than 10 samples
    assert cur[-1] is not None and cur[-1][0] == 600


def test_motioncal_solvers_are_exact_on_their_models() -> None:
    rng = np.random.default_rng(9)
    u = rng.normal(size=(200, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.array([10.0, -20.0, 5.0])
    # 4-element: a sphere
    off, invw, b, _ = motioncal.fit4(40.0 * u[:60] + v, F)
    assert np.allclose(off, v) and np.allclose(invw, np.eye(3)) and math.isclose(b, 40.0)
    # 7-element: an axis-aligned ellipsoid
    axes = np.array([45.0, 50.0, 56.0])
    off, invw, b, _ = motioncal.fit7(u[:120] * axes + v, F)
    assert np.allclose(off, v)
    corr = (u[:120] * axes) @ invw.T
    assert np.allclose(np.linalg.norm(corr, axis=1), b)
    # 10-element: a general ellipsoid
    k = sim.Distortion.random(rng, F).k
    off, invw, b, _ = motioncal.fit10(F * u[:150] @ k.T + v, F)
    assert np.allclose(off, v)
    corr = (F * u[:150] @ k.T) @ invw.T
    assert np.allclose(np.linalg.norm(corr, axis=1), b)
    assert math.isclose(np.linalg.det(invw), 1.0)


def test_motioncal_tracks_the_closest_pair_incrementally(clean_tumble: sim.Recording) -> None:
    mc = motioncal.MotionCal(F)
    for m in clean_tumble.raw[:900]:
        mc.add(m)
    p = mc.buf[: mc.n]
    d = np.sum((p[:, None] - p[None]) ** 2, axis=-1)
    np.fill_diagonal(d, np.inf)
    assert mc.n == motioncal.MAGBUFFSIZE
    assert np.allclose(d.min(axis=1), mc._rowmin[: mc.n])
    c = (p - mc.v) @ mc.invw.T
    assert math.isclose(mc.gaps(), motioncal.gaps_error(c), abs_tol=1e-9)


def test_ardupilot_constants_and_buffer() -> None:
    theta = 2.0 * math.asin(ardupilot.MIN_DISTANCE_FACTOR / 2.0)
    assert math.isclose(math.degrees(theta), 6.3, abs_tol=0.1)  # peers.md: ~6.3 deg
    assert math.isclose(ardupilot.TOLERANCE, 0.032)


def test_ardupilot_cannot_calibrate_a_level_drive() -> None:
    rng = np.random.default_rng(3)
    rec = sim.level_drive(3000, rng, distortion=sim.Distortion.random(rng, F), noise_rel=0.005)
    with pytest.raises(CalibrationFailed, match="buffer"):
        ardupilot.calibrate(rec.raw, None, F)


def test_magcal_package_offset_is_the_sample_mean(clean_tumble: sim.Recording) -> None:
    pytest.importorskip("magcal")
    off, mat = magcal_pypi.calibrate(clean_tumble.raw, None, F)
    assert np.allclose(off, np.mean(clean_tumble.raw, axis=0))
    assert _offset_error(off, clean_tumble) < 0.05  # the mean of a uniform tumble
    with pytest.raises(CalibrationFailed, match="500"):
        magcal_pypi.calibrate(clean_tumble.raw[:100], None, F)


# ------------------------------------------------------------------ bound
def test_bound_scales_with_noise_and_samples() -> None:
    rec = bound.scenario(n=1000)
    b1 = bound.heading_bound(rec)
    b2 = bound.heading_bound(rec, sigma=2 * b1.sigma)
    assert math.isclose(b2.rms_deg, 2 * b1.rms_deg, rel_tol=1e-9)
    assert np.all(np.linalg.eigvalsh(b1.fisher) > 0)
    curve = bound.bound_curve(rec, [250, 1000], b1)
    assert math.isclose(curve[-1], b1.rms_deg, rel_tol=1e-9)
    assert 1.6 < curve[0] / curve[-1] < 2.4  # ~ sqrt(4) for i.i.d. attitudes


def test_heading_jacobian_predicts_a_small_error() -> None:
    rec = bound.scenario(n=500)
    bd = bound.heading_bound(rec)
    b, w = bound.true_parameters(rec.distortion)
    rng = np.random.default_rng(0)
    d = rng.normal(size=9) * np.concatenate([np.full(3, 1e-3 * F), np.full(6, 1e-3)])
    actual = sim.heading_error_deg(b + d[:3], w + bound.sym_from_params(d[3:]), rec).rms_deg
    assert math.isclose(bd.heading_rms(d), actual, rel_tol=0.02)


def test_ml_fit_attains_the_bound_roughly() -> None:
    rec = bound.scenario(n=1000)
    res = bound.monte_carlo(rec, {"ml": bound.ml_fit}, draws=30)
    assert 0.75 < res["ml"]["ratio"] < 1.3
