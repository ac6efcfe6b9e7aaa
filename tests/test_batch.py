"""Tests of the batch reference fits in ``online/batch.py``.

Data are generated from the error model raw = K h + g (CONVENTIONS.md) with h on
the sphere of radius F, so the true ellipsoid is known in closed form:
center = g, shape = K^-T K^-1 / F^2.
"""

from __future__ import annotations

import pathlib

import numpy as np
import pytest
from magsphere.online.batch import (
    _geometric_jacobian,
    _geometric_residuals,
    fit_batch,
    fit_ellipsoid_li_griffiths,
    fit_sphere,
    refine_geometric,
)
from magsphere.online.seed_model import PAPER_MODEL, PAPER_OFFSET_V, k_matrix
from magsphere.online.types import CalibrationError, Ellipsoid

DATA_DIR = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "ck_explorer_accmag"
TOL = 1e-6


# --------------------------------------------------------------------------- helpers


def rotation(rx_deg: float, ry_deg: float, rz_deg: float) -> np.ndarray:
    """Rotation R = Rz Ry Rx (angles in degrees)."""
    ax, ay, az = np.radians([rx_deg, ry_deg, rz_deg])
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def unit_vectors(rng: np.random.Generator, n: int) -> np.ndarray:
    u = rng.normal(size=(n, 3))
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def make_points(
    k: np.ndarray, g: np.ndarray, field: float, n: int = 600, seed: int = 0
) -> tuple[np.ndarray, Ellipsoid]:
    """Noise-free raw = K h + g with |h| = field, and the true ellipsoid."""
    rng = np.random.default_rng(seed)
    h = field * unit_vectors(rng, n)
    raw = h @ k.T + g
    k_inv = np.linalg.inv(k)
    return raw, Ellipsoid(g, k_inv.T @ k_inv / field**2)


def geometric_rms(points: np.ndarray, ell: Ellipsoid) -> float:
    """RMS of |W (m - b)| - 1 for any W with W^T W = shape."""
    d = points - ell.center
    q = np.einsum("ij,jk,ik->i", d, ell.shape, d)
    return float(np.sqrt(np.mean((np.sqrt(q) - 1.0) ** 2)))


def assert_recovers(fit: Ellipsoid, true: Ellipsoid, tol: float = TOL) -> None:
    scale = true.mean_radius
    center_err = np.linalg.norm(fit.center - true.center) / scale
    shape_err = np.linalg.norm(fit.shape - true.shape) / np.linalg.norm(true.shape)
    assert center_err <= tol, f"center error {center_err:.3g} (relative to radius) > {tol}"
    assert shape_err <= tol, f"shape error {shape_err:.3g} (relative) > {tol}"


# K = diag(0.8..1.3) x small rotation/shear, field in uT.
K_UT = (
    np.diag([1.3, 0.8, 1.05])
    @ rotation(4.0, -3.0, 7.0)
    @ np.array([[1.0, 0.04, -0.03], [0.0, 1.0, 0.05], [0.0, 0.0, 1.0]])
)
G_UT = np.array([12.0, -30.0, 7.5])

# Raw counts: semi-axes 1596/1085/709 with a rotation, offset in the thousands.
K_COUNTS = rotation(25.0, -40.0, 60.0) @ np.diag([1596.0, 1085.0, 709.0])
G_COUNTS = np.array([6195.0, 248.0, 3480.0])

CASES = {
    "uT": (K_UT, G_UT, 50.0),
    "paper_V": (k_matrix(PAPER_MODEL), np.array(PAPER_OFFSET_V), 50_000.0),  # V/nT, nT
    "counts": (K_COUNTS, G_COUNTS, 1.0),
}


def hyperboloid_points(seed: int, z_limit: float, n: int = 300) -> np.ndarray:
    """Points on x^2 + y^2 - z^2 = 1 (|z| <= sinh(z_limit)), scaled and shifted."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(-z_limit, z_limit, n)
    phi = rng.uniform(0.0, 2.0 * np.pi, n)
    pts = np.column_stack([np.cosh(t) * np.cos(phi), np.cosh(t) * np.sin(phi), np.sinh(t)])
    return pts * 40.0 + np.array([5.0, -3.0, 10.0])


# --------------------------------------------------------------------------- noise-free recovery


@pytest.mark.parametrize("case", CASES)
def test_li_griffiths_noise_free(case: str) -> None:
    k, g, field = CASES[case]
    raw, true = make_points(k, g, field)
    assert_recovers(fit_ellipsoid_li_griffiths(raw), true)


@pytest.mark.parametrize("case", CASES)
def test_fit_batch_noise_free(case: str) -> None:
    k, g, field = CASES[case]
    raw, true = make_points(k, g, field, seed=1)
    assert_recovers(fit_batch(raw), true)


@pytest.mark.parametrize("case", CASES)
def test_refine_geometric_noise_free_from_sphere_start(case: str) -> None:
    # Start from the sphere fit (wrong shape, biased offset): the refinement
    # alone must reach the true ellipsoid.
    k, g, field = CASES[case]
    raw, true = make_points(k, g, field, seed=2)
    start = fit_sphere(raw)
    assert np.linalg.norm(start.shape - true.shape) > 1e-3 * np.linalg.norm(true.shape)
    assert_recovers(refine_geometric(raw, start), true)


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (6195.0, 248.0, 3480.0), (2.4, 2.5, 2.7)])
@pytest.mark.parametrize("radius", [1.0, 50.0, 1000.0])
def test_sphere_fit_noise_free(offset: tuple[float, float, float], radius: float) -> None:
    rng = np.random.default_rng(3)
    g = np.array(offset)
    raw = g + radius * unit_vectors(rng, 200)
    fit = fit_sphere(raw)
    assert_recovers(fit, Ellipsoid(g, np.eye(3) / radius**2))


# --------------------------------------------------------------------------- with noise


@pytest.mark.parametrize("case", CASES)
def test_refine_lowers_geometric_cost_with_noise(case: str) -> None:
    k, g, field = CASES[case]
    raw, true = make_points(k, g, field, n=1000, seed=4)
    rng = np.random.default_rng(40)
    radius = true.mean_radius
    noisy = raw + rng.normal(scale=0.005 * radius, size=raw.shape)  # 0.5 % noise
    lg = fit_ellipsoid_li_griffiths(noisy)
    refined = refine_geometric(noisy, lg)
    rms_lg, rms_ref, rms_true = (geometric_rms(noisy, e) for e in (lg, refined, true))
    assert rms_ref <= rms_lg
    # It minimises the cost over all (b, W), the true ellipsoid included.
    assert rms_ref <= rms_true
    # And it lands near the truth (noise level 0.5 %).
    assert np.linalg.norm(refined.center - true.center) / radius < 0.005
    assert np.allclose(np.sort(refined.semi_axes), np.sort(true.semi_axes), rtol=0.005)
    # fit_batch is exactly this two-step fit.
    batch = fit_batch(noisy)
    assert_recovers(batch, refined, tol=1e-9)


def test_refine_is_scale_and_offset_equivariant() -> None:
    # Same data in uT and as counts (x 137.3 + 5000): the fits must map onto each other.
    k, g, field = CASES["uT"]
    raw, _ = make_points(k, g, field, n=500, seed=5)
    rng = np.random.default_rng(50)
    noisy = raw + rng.normal(scale=0.3, size=raw.shape)
    a, shift = 137.3, np.array([5000.0, -2000.0, 800.0])
    fit_ut = fit_batch(noisy)
    fit_counts = fit_batch(noisy * a + shift)
    mapped = Ellipsoid(fit_ut.center * a + shift, fit_ut.shape / a**2)
    assert_recovers(fit_counts, mapped, tol=1e-7)


def test_geometric_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(6)
    x = rng.normal(size=(50, 3))
    params = np.array([0.1, -0.2, 0.05, 1.2, 0.9, 1.1, 0.1, -0.05, 0.08])
    jac = _geometric_jacobian(params, x)
    eps = 1e-6
    num = np.empty_like(jac)
    for j in range(len(params)):
        dp = np.zeros_like(params)
        dp[j] = eps
        up, down = _geometric_residuals(params + dp, x), _geometric_residuals(params - dp, x)
        num[:, j] = (up - down) / (2 * eps)
    np.testing.assert_allclose(jac, num, rtol=1e-6, atol=1e-8)


# --------------------------------------------------------------------------- degenerate input


@pytest.mark.parametrize(("seed", "z_limit"), [(0, 0.3), (1, 0.7), (2, 1.0), (3, 1.5)])
def test_hyperboloid_is_rejected(seed: int, z_limit: float) -> None:
    pts = hyperboloid_points(seed, z_limit)
    with pytest.raises(CalibrationError, match="ellipsoid"):
        fit_batch(pts)


@pytest.mark.parametrize("func", [fit_ellipsoid_li_griffiths, fit_batch])
def test_too_few_points(func) -> None:
    raw, _ = make_points(*CASES["uT"], n=9)
    with pytest.raises(CalibrationError, match="at least 10 points"):
        func(raw)
    func(make_points(*CASES["uT"], n=10)[0])  # 10 is enough


def test_too_few_points_refine_and_sphere() -> None:
    raw, true = make_points(*CASES["uT"], n=9)
    with pytest.raises(CalibrationError, match="at least 10 points"):
        refine_geometric(raw, true)
    with pytest.raises(CalibrationError, match="at least 4 points"):
        fit_sphere(raw[:3])


@pytest.mark.parametrize("bad", [np.nan, np.inf])
@pytest.mark.parametrize("func", [fit_sphere, fit_ellipsoid_li_griffiths, fit_batch])
def test_non_finite_input(func, bad: float) -> None:
    raw, _ = make_points(*CASES["uT"], n=100)
    raw[17, 1] = bad
    with pytest.raises(CalibrationError, match="NaN or infinity"):
        func(raw)


def test_non_finite_input_refine() -> None:
    raw, true = make_points(*CASES["uT"], n=100)
    raw[3, 2] = np.nan
    with pytest.raises(CalibrationError, match="NaN or infinity"):
        refine_geometric(raw, true)


def test_refine_rejects_non_positive_definite_start() -> None:
    raw, true = make_points(*CASES["uT"], n=100)
    with pytest.raises(CalibrationError, match="positive definite"):
        refine_geometric(raw, Ellipsoid(true.center, np.diag([1.0, 1.0, -1.0])))


@pytest.mark.parametrize("func", [fit_sphere, fit_ellipsoid_li_griffiths, fit_batch])
def test_coplanar_points(func) -> None:
    rng = np.random.default_rng(7)
    phi = rng.uniform(0, 2 * np.pi, 200)
    pts = np.column_stack([30 * np.cos(phi) + 4, 20 * np.sin(phi) - 1, np.full_like(phi, 3.0)])
    with pytest.raises(CalibrationError, match="degenerate"):
        func(pts)


@pytest.mark.parametrize("func", [fit_sphere, fit_ellipsoid_li_griffiths, fit_batch])
def test_wrong_shape(func) -> None:
    with pytest.raises(CalibrationError, match=r"shape \(N, 3\)"):
        func(np.zeros((20, 2)))


# --------------------------------------------------------------------------- real data


def test_real_log_matches_independent_li_griffiths_offset() -> None:
    path = DATA_DIR / "mag.csv"
    if not path.exists():
        pytest.skip(f"{path} not available")
    data = np.genfromtxt(path, delimiter=",", names=True)
    raw = np.column_stack([data["mx"], data["my"], data["mz"]])
    raw = raw[np.all(np.isfinite(raw), axis=1)]
    # Li-Griffiths offset from the independent analysis in SOURCE.md.
    reference = np.array([0.1481, 0.3892, -0.05887])
    lg = fit_ellipsoid_li_griffiths(raw)
    assert np.max(np.abs(lg.center - reference)) < 5e-4
    batch = fit_batch(raw)
    assert np.max(np.abs(batch.center - reference)) < 0.005
    assert geometric_rms(raw, batch) <= geometric_rms(raw, lg)
