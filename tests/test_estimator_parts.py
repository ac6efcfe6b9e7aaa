"""The estimator's collaborators, its exported counters and its documented settings."""

from __future__ import annotations

import dataclasses
import math
import pathlib
import tomllib

import numpy as np
import pytest
from magsphere.online import (
    ConfigError,
    EstimatorConfig,
    EstimatorCounters,
    EstimatorState,
    FitModel,
    OnlineCalibrator,
    Reason,
    quadric,
)
from magsphere.online.config import SECTIONS, section_fields, toml_template
from magsphere.online.decision import Decision, FitFigures, decide, outcome
from magsphere.online.drift import DriftMode
from magsphere.online.information import InformationState

from magsphere import sim

F_UT = 50.0
REPO = pathlib.Path(__file__).resolve().parents[1]


def _run(raw, accel=None, config=None):
    est = OnlineCalibrator(config, field_strength=F_UT)
    est.update_many(raw, accel)
    est.finish()
    return est


# ---------------------------------------------------------------- counters
def _counter_attributes(est: OnlineCalibrator) -> dict[str, int]:
    """Every ``n_*`` counter the calibrator has (attributes and properties)."""
    names = {n for n in dir(est) if n.startswith("n_")}
    return {n: getattr(est, n) for n in names}


def test_every_counter_is_exported_in_the_status():
    rng = np.random.default_rng(5)
    rec = sim.tumble(3000, rng, distortion=sim.Distortion.random(rng, F_UT), noise_rel=0.005)
    spiky = sim.add_spikes(rec, rng, rate=0.05, rel=2.0)
    raw = np.array(spiky.raw)
    raw[10] = np.nan
    est = _run(raw, rec.accel)
    st = est.status
    c = st.counters
    assert isinstance(c, EstimatorCounters) and st.drift_mode is est.drift_mode
    counters = _counter_attributes(est)
    assert len(counters) >= 14
    for name, value in counters.items():
        assert getattr(c, name[2:]) == value, name
    # the status' own fields are the same counts
    assert (st.samples_used, st.outliers, st.disturbed, st.non_finite, st.evaluations) == (
        c.used, c.outliers, c.disturbed, c.non_finite, c.evaluations)
    assert st.samples_received == c.arrived + c.non_finite == len(raw)
    assert c.non_finite == 1 and c.reseeds == 1  # 5 % spikes: the cold fit is re-seeded
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.used = 0  # type: ignore[misc]


def test_accelerometer_counters_count_each_unusable_reading():
    """Dynamic and broken accelerometer readings of used samples, counted exactly."""
    rng = np.random.default_rng(8)
    rec = sim.tumble(1500, rng, distortion=sim.Distortion.random(rng, F_UT), noise_rel=0.005)
    acc = np.array(rec.accel)
    acc[20:120] *= 1.5  # |f| = 14.7 m/s^2: braking, not the gravity direction
    acc[130:180, 1] = np.nan  # a broken reading (y lost)
    acc[180:190] = 0.0  # no specific force at all
    est = _run(rec.raw, acc)
    c = est.counters
    assert c.used == len(rec)  # clean data: every sample used, so every reading judged
    assert c.dynamic_accel == 100
    assert c.bad_accel == 60


def test_cold_start_spike_is_purged_and_counted():
    """The spike before the first acceptance is taken back out and counted."""
    rng = np.random.default_rng(304)
    clean = sim.tumble(3000, rng, distortion=sim.Distortion.random(rng, F_UT), noise_rel=0.005)
    raw = np.array(clean.raw)
    d = clean.distortion
    far = -(raw[:300] - d.offset).mean(axis=0)
    raw[60] = d.offset + 1.3 * F_UT * d.raw_scale * far / np.linalg.norm(far)
    c = _run(raw).counters
    assert c.purged >= 1 and c.outliers >= c.purged
    assert c.used == c.arrived - c.outliers - c.disturbed
    assert _run(clean.raw).counters.purged == 0


# ---------------------------------------------------------------- information state
def _state_with(raw, acc, lam=1.0):
    cfg = EstimatorConfig(forgetting_factor=lam)
    info = InformationState(cfg)
    info.start(raw[0])
    pos = np.arange(raw.shape[0])
    info.fold(raw, acc, np.ones(raw.shape[0], dtype=bool), pos)
    return info


@pytest.mark.parametrize("lam", [1.0, 0.999])
def test_removing_folded_samples_leaves_every_sum_as_without_them(lam):
    rng = np.random.default_rng(2)
    rec = sim.tumble(600, rng, distortion=sim.Distortion.random(rng, F_UT), noise_rel=0.005)
    raw, acc = np.array(rec.raw), np.array(rec.accel)
    info = _state_with(raw, acc, lam)
    drop = np.zeros(len(raw), dtype=bool)
    drop[[5, 77, 300, 599]] = True
    info.take_snapshot(info.ref_pos)
    info.remove(raw[drop], acc[drop], np.nonzero(drop)[0])
    # the same samples folded without the dropped ones (same positions, same weights)
    ref = InformationState(EstimatorConfig(forgetting_factor=lam))
    ref.start(raw[0])
    keep = np.nonzero(~drop)[0]
    ref.fold(raw[keep], acc[keep], np.ones(keep.size, dtype=bool), keep)
    ref.decay_to(info.ref_pos)
    scale = np.max(np.abs(ref.z))
    assert np.max(np.abs(info.z - ref.z)) <= 1e-9 * scale
    assert np.max(np.abs(info.moments - ref.moments)) <= 1e-9 * np.max(np.abs(ref.moments))
    np.testing.assert_allclose(info.coarse_weights(), ref.coarse_weights(), atol=1e-9)
    assert info.snapshot is None  # a snapshot of Z with the samples would lie now


def test_renormalising_keeps_the_fit_and_maps_prior_and_snapshot():
    rng = np.random.default_rng(3)
    dist = sim.Distortion.random(rng, F_UT)
    rec = sim.tumble(800, rng, distortion=dist, noise_rel=0.005)
    raw = np.array(rec.raw)
    info = _state_with(raw, np.full(raw.shape, np.nan), lam=0.999)
    theta, _, _ = quadric.solve(info.total(info.ref_pos), FitModel.ELLIPSOID)
    before, _ = quadric.ellipsoid_from_theta(theta, info.x0, info.scale)
    info.anchor_prior(before, 0.5, info.ref_pos)
    info.take_snapshot(info.ref_pos)
    x0_old = info.x0.copy()
    info.renormalise(info.ref_pos)
    assert np.linalg.norm(info.x0 - x0_old) > 0  # the first sample is far off the centre
    for z in (info.total(info.ref_pos), info.z_prior, info.snapshot[0]):
        theta, _, _ = quadric.solve(z, FitModel.ELLIPSOID)
        e, _ = quadric.ellipsoid_from_theta(theta, info.x0, info.scale)
        np.testing.assert_allclose(e.center, before.center, rtol=0, atol=1e-6 * F_UT)
        np.testing.assert_allclose(e.shape, before.shape, rtol=1e-6)


# ---------------------------------------------------------------- decision
def test_a_quadric_that_is_not_finite_is_reported_as_such():
    theta = np.zeros(quadric.N_THETA)
    theta[5] = math.nan
    e, why, detail = quadric.check_ellipsoid(theta, np.zeros(3), 1.0)
    assert e is None and why is Reason.NOT_FINITE and detail == "not finite"
    cfg = EstimatorConfig()
    figures = FitFigures(1000, FitModel.ELLIPSOID, 0.9, not_ellipsoid=why,
                         not_ellipsoid_detail=detail)
    d = decide(cfg, figures, None, None)
    assert (d.state, d.reason) == (EstimatorState.REJECTED, Reason.NOT_FINITE)
    theta = np.zeros(quadric.N_THETA)
    theta[0] = 3.0  # A = diag(4, 1, -2): not positive definite
    assert quadric.check_ellipsoid(theta, np.zeros(3), 1.0)[1] is Reason.NOT_POSITIVE_DEFINITE
    theta = np.zeros(quadric.N_THETA)
    theta[8] = 2.0  # |u|^2 + 2 = 0: no real radius
    assert quadric.check_ellipsoid(theta, np.zeros(3), 1.0)[1] is Reason.RADIUS_NOT_POSITIVE


def test_outcome_keeps_the_calibration_in_force_accepted():
    rng = np.random.default_rng(61)
    rec = sim.tumble(2000, rng, distortion=sim.Distortion.random(rng, F_UT))
    cal = _run(rec.raw).calibration
    d = Decision(EstimatorState.CONVERGING, Reason.ILL_CONDITIONED, "plane fit: x", FitModel.PLANE)
    assert outcome(d, None) == (EstimatorState.CONVERGING, Reason.ILL_CONDITIONED, "plane fit: x")
    state, reason, message = outcome(d, cal)
    assert state is EstimatorState.ACCEPTED and reason is Reason.ILL_CONDITIONED
    assert message == f"kept current {cal.model.value} calibration; candidate: plane fit: x"


# ---------------------------------------------------------------- settings
def test_example_config_is_generated_from_the_field_docs():
    path = REPO / "configs" / "estimator.toml"
    assert path.read_text(encoding="utf-8") == toml_template(), (
        "configs/estimator.toml differs from online.config.toml_template(); regenerate it "
        "with the command in its header")
    table = tomllib.loads(toml_template())["estimator"]
    assert EstimatorConfig(**table) == EstimatorConfig()


def test_every_setting_has_a_section_a_doc_and_a_range():
    names = [f.name for f in dataclasses.fields(EstimatorConfig)]
    by_section = [n for s in SECTIONS for n in section_fields(s)]
    assert sorted(by_section) == sorted(names)  # each field in exactly one section
    lines = toml_template().splitlines()
    for f in dataclasses.fields(EstimatorConfig):
        assert len(f.metadata["doc"]) > 20, f.name
        # the comment block right above the key is the doc, the range and the default
        i = lines.index(f"{f.name} = {f.default!r}")
        j = i
        while lines[j - 1] != "#":
            j -= 1
        said = " ".join(ln[2:] for ln in lines[j:i])
        assert said == f"{f.metadata['doc']} Valid: {f.metadata['valid'].text}; " + (
            f"default {f.default!r}."), f.name
    with pytest.raises(KeyError, match="unknown section"):
        section_fields("gate")


def _outside(valid, default):
    """A value just outside the valid range (None when every number is valid)."""
    if valid.integer:
        return 0.5 if valid.lo is None or valid.lo < 1 else valid.lo - 1
    if valid.zero_or_at_least is not None:
        return valid.zero_or_at_least / 2
    if valid.lo is not None:
        return valid.lo if valid.lo_open else valid.lo - 1.0
    return valid.hi if valid.hi_open else valid.hi + 1.0


@pytest.mark.parametrize("f", dataclasses.fields(EstimatorConfig), ids=lambda f: f.name)
def test_each_range_is_enforced_and_names_the_key(f):
    valid = f.metadata["valid"]
    assert valid.ok(f.default)
    bad = _outside(valid, f.default)
    with pytest.raises(ConfigError, match=f"^{f.name}: must be"):
        EstimatorConfig(**{f.name: bad})


def test_the_new_thresholds_drive_the_estimator():
    """The re-seed and renormalisation settings are the ones the code uses."""
    rng = np.random.default_rng(5)
    rec = sim.tumble(3000, rng, distortion=sim.Distortion.random(rng, F_UT), noise_rel=0.005)
    spiky = sim.add_spikes(rec, rng, rate=0.05, rel=2.0)
    base = _run(spiky.raw)
    assert base.counters.reseeds == 1
    # a floor above every residual keeps all samples, spikes too: no shell, no re-seed
    loose = _run(spiky.raw, config=EstimatorConfig(reseed_residual_floor=10.0))
    assert loose.counters.reseeds == 0
    one_heading = _run(rec.raw, config=EstimatorConfig(uncertainty_headings=1))
    every = _run(rec.raw)
    u1 = one_heading.calibration.heading_uncertainty_deg
    assert u1 != every.calibration.heading_uncertainty_deg


def test_status_reports_the_drift_mode():
    est = OnlineCalibrator(field_strength=F_UT)
    assert est.status.drift_mode is DriftMode.STATIC
