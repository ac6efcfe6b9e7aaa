"""Property-based tests (hypothesis): the estimator's public functions never raise
anything but the documented errors and never let NaN out."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from magsphere.online import EstimatorConfig, OnlineCalibrator
from magsphere.online.heading import (
    horizontal_field,
    magnetic_heading_deg,
    magnetic_heading_deg_scalar,
    roll_pitch_rad,
)
from magsphere.online.types import InvalidSample, MagSample

from magsphere import sim

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
anyfloat = st.floats(allow_nan=True, allow_infinity=True, width=64)
vec = st.tuples(anyfloat, anyfloat, anyfloat)

SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


def _good_tumble(n=600, seed=0):
    rng = np.random.default_rng(seed)
    return sim.tumble(n, rng, distortion=sim.Distortion.random(rng, 50.0), noise_rel=0.005)


def _check_outputs(est: OnlineCalibrator) -> None:
    cal = est.calibration
    if cal is not None:
        assert np.all(np.isfinite(cal.offset)) and np.all(np.isfinite(cal.matrix))
        assert math.isfinite(cal.field_strength) and cal.field_strength > 0
        u = cal.heading_uncertainty_deg
        assert u is None or math.isfinite(u)
    st_ = est.status
    assert st_.samples_received >= st_.samples_used
    assert isinstance(est.message, str) and est.message


@SETTINGS
@given(st.lists(vec, min_size=0, max_size=400))
def test_update_takes_any_floats(samples):
    est = OnlineCalibrator(EstimatorConfig(min_samples=20, evaluate_every=25), field_strength=50.0)
    for s in samples:
        ok = est.update(s)
        assert ok == all(math.isfinite(v) for v in s)
    est.finish()
    _check_outputs(est)
    assert est.status.non_finite == sum(not all(math.isfinite(v) for v in s) for s in samples)


@SETTINGS
@given(st.lists(st.tuples(finite, finite, finite), min_size=0, max_size=300),
       st.lists(vec, min_size=0, max_size=300))
def test_good_data_mixed_with_garbage_still_calibrates(garbage, accel):
    rec = _good_tumble()
    est = OnlineCalibrator(field_strength=50.0)
    est.update_many(rec.raw[:300], rec.accel[:300])
    for i, g in enumerate(garbage):
        est.update(g, accel[i] if i < len(accel) else None)
    est.update_many(rec.raw[300:], rec.accel[300:])
    est.finish()
    _check_outputs(est)


@SETTINGS
@given(st.integers(min_value=0, max_value=5), st.floats(min_value=1e-3, max_value=1e4))
def test_any_scale_and_offset(seed, scale):
    """Raw units of any size: the same calibration, mapped to the scaled units.

    corrected = M' (s raw + c - g') = (s M') (raw - (g' - c) / s): the fit of the
    scaled samples, mapped back, is the fit of the original ones."""
    rec = _good_tumble(seed=seed)
    base = OnlineCalibrator(field_strength=50.0)
    base.update_many(rec.raw)
    base.finish()
    raw = rec.raw * scale + 1000.0 * scale
    est = OnlineCalibrator(field_strength=50.0)
    est.update_many(raw)
    est.finish()
    _check_outputs(est)
    b, c = base.calibration, est.calibration
    assert c is not None and c.model is b.model and est.state is base.state
    offset = (c.offset - 1000.0 * scale) / scale
    matrix = c.matrix * scale
    np.testing.assert_allclose(offset, b.offset, rtol=0, atol=1e-9 * 50.0)
    np.testing.assert_allclose(matrix, b.matrix, rtol=0, atol=1e-9 * np.abs(b.matrix).max())
    assert sim.heading_error_deg(offset, matrix, rec).rms_deg < 0.2


@SETTINGS
@given(vec, st.one_of(st.none(), vec))
def test_heading_raises_only_value_error_and_never_returns_nan(m, a):
    try:
        h = magnetic_heading_deg_scalar(*m) if a is None else magnetic_heading_deg_scalar(*m, *a)
    except ValueError:
        return
    assert 0.0 <= h < 360.0


realistic = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False)


@SETTINGS
@given(st.tuples(realistic, realistic, realistic),
       st.tuples(realistic, realistic, realistic).filter(lambda f: np.linalg.norm(f) > 0.1))
def test_scalar_and_vector_heading_agree(m, a):
    roll, pitch = roll_pitch_rad(np.array(a))
    hx, hy = horizontal_field(np.array(m), roll, pitch)
    if np.hypot(hx, hy) < 1e-3 * (1.0 + np.linalg.norm(m)):
        return  # field along the vertical: heading undefined, any value is right
    h = magnetic_heading_deg_scalar(*m, *a)
    hv = magnetic_heading_deg(np.array(m), np.array(a))
    assert abs(((hv - h) + 180.0) % 360.0 - 180.0) < 1e-6


@SETTINGS
@given(anyfloat, st.integers(min_value=-5, max_value=2**40), vec)
def test_sample_types_validate(t, seq, field):
    try:
        s = MagSample(t, seq, field)
    except InvalidSample:
        assert not (math.isfinite(t) and seq >= 0 and all(math.isfinite(v) for v in field))
        return
    assert math.isfinite(s.t_s) and all(math.isfinite(v) for v in s.field)
