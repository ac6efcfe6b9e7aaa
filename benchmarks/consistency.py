"""Consistency of the published heading and its per-sample uncertainty, against truth.

For each simulated scenario (and seed) the recording goes sample by sample
through ``OnlineCalibrator.update`` (as ``replay`` does) and the calibration in
force at each sample, with its spread (``online.uncertainty.spread_from_calibrator``,
taken when it comes into force), goes with the sample to
``online.output_stage.HeadingOutputStage.update``. Per row:

- heading RMS error (deg) against the simulated yaw (no rotation removed),
- median published sigma (deg),
- coverage: fraction of errors inside +-1.96 sigma,
- mean NEES: mean of (error / sigma)^2,
- ``flag>3s``: fraction of samples whose error exceeds 3 sigma that are flagged
  disturbed,

after convergence (samples from ``CONVERGED_S`` after the first acceptance on),
separately for clean samples and for samples carrying an injected disturbance.
Rows with a gyro are run side by side with the x-io Fusion AHRS (``imufusion``,
magnetic rejection on) on the same calibrated field (its heading RMS only: it
publishes no sigma).

BROAD trials (``../shared/data/broad_laidig2021``, when present): the same, with
BROAD's heading error (2 atan(|z/w|) of the earth-frame error quaternion, its
movement phase, no offset removed) against its optical truth, next to BROAD's
published Madgwick/Mahony figures.

Cost: the per-sample cost of the stage (gyro path) beside a bare filterpy
KalmanFilter step (predict + one scalar update) of the same state size (6),
interleaved in the same run.

Run from the repository root: ``python -m benchmarks.consistency [--quick]``.
This is a benchmark, not a test: nothing is asserted.
"""

from __future__ import annotations

import os
import sys

_NUMPY_WAS_IMPORTED = "numpy" in sys.modules
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core, honestly: set before numpy is imported

import argparse  # noqa: E402
import csv  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from magsphere.online import OnlineCalibrator  # noqa: E402
from magsphere.online.attitude import AttitudeConfig  # noqa: E402
from magsphere.online.output_stage import (  # noqa: E402
    HeadingOutputStage,
    OutputStageConfig,
)
from magsphere.online.types import Calibration, FitQuality, SeedModel  # noqa: E402
from magsphere.online.uncertainty import spread_from_calibrator  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from benchmarks import accuracy  # noqa: E402
from benchmarks._common import machine_line, median, pinning_warning, table  # noqa: E402
from magsphere import sim  # noqa: E402

F_UT = 50.0
NOISE_REL = 0.005
RATE_HZ = 50.0
#: "After convergence": from this long after the first acceptance, s.
CONVERGED_S = 20.0
BROAD_DIR = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "broad_laidig2021"
#: BROAD's published heading RMSE (deg): Madgwick common/best, Mahony common/best (SOURCE.md).
BROAD_TRIALS = {
    "02_undisturbed_slow_rotation_B": (43.8, 1.26, 1.20, 2.89, 1.69),
    "07_undisturbed_fast_rotation_B": (43.7, 4.33, 2.82, 4.90, 3.06),
    "11_undisturbed_slow_translation_B": (43.8, 2.61, 2.01, 5.17, 2.54),
    "30_disturbed_stationary_magnet_C": (43.7, 1.81, 1.22, 7.39, 2.56),
    "33_disturbed_attached_magnet_2cm": (44.3, 5.12, 4.73, 8.39, 5.29),
}
#: 1-sigma heading error of BROAD's published calibration, deg: SOURCE.md's
#: "sphere-fit centres within about 2 uT" taken as a 2-sigma offset bound, across
#: the horizontal field (F cos 69.4 deg, about 15.5 uT, the dip measured on the
#: trials): atan(1 / 15.5) = 3.7 deg.
BROAD_HEADING_SIGMA_DEG = math.degrees(math.atan2(1.0, 15.5))
#: The stage's settings for the BROAD IMU: its magnetometer lags the gyro by 3
#: samples (10.5 ms at 285.714 Hz), found from the recordings alone (the lag that
#: best matches the change of the field with -w x m; it is 2-3 samples on each
#: trial), and the timing left after that is taken as 2 ms (1 sigma).
BROAD_STAGE = OutputStageConfig(mag_delay_s=3.0 / 285.714, mag_timing_sigma_s=0.002)
#: The simulated gyro (``sim.gyro_signal``): a MEMS gyro after turn-on calibration.
GYRO_BIAS_RAD_S = 0.01
GYRO_NOISE_RAD_S = 0.002
GYRO_WALK_RAD_S_RT_S = 1e-4
#: The stage's settings for the simulated sensors, as a user would set them from
#: the data sheets (the simulator's noise figures).
#: The gyro's scale-factor term and the accelerometer's lever arm keep their
#: defaults (2 %, 5 cm; the simulator has neither): with them near zero the
#: filter gets over-confident and, after a calibration change on a figure-8,
#: seed 0 locks out for ~15 s (measured: 1.34 deg RMS, coverage 0.82).
SIM_STAGE = OutputStageConfig(
    attitude=AttitudeConfig(gyro_noise_rad_s_rt_hz=GYRO_NOISE_RAD_S / math.sqrt(RATE_HZ),
                            gyro_bias_walk_rad_s_rt_s=GYRO_WALK_RAD_S_RT_S,
                            initial_bias_sigma_rad_s=0.02, accel_noise_m_s2=0.02),
    accel_noise_m_s2=0.02,
)


@dataclass(frozen=True)
class Scenario:
    key: str
    label: str
    n: int
    accel: bool
    gyro: bool
    build: Callable[[np.random.Generator, int], sim.Recording]
    #: The stage gets the simulator's exact calibration instead of the
    #: OnlineCalibrator's (isolates the output stage from the fit).
    exact: bool = False
    #: A level drive: the estimator is given the simulator's inclination (as
    #: `fit --location` / the service's [location] do), without which its vertical
    #: offset is not observable and no calibration is accepted.
    level: bool = False


def _bursts(rec: sim.Recording, rng: np.random.Generator) -> sim.Recording:
    """Three 5 s bursts of 0.3 F (navigation frame, random horizontal direction) + 1 % spikes."""
    dur = rec.t_s[-1]
    for k in range(3):
        rec = sim.add_burst(rec, dur * (0.3 + 0.2 * k), 5.0, 0.3, rng)
    return sim.add_spikes(rec, rng, 0.01, 2.0)


#: The simulator's inclination (deg) of the level drives, given to their estimator.
SIM_INCLINATION_DEG = 60.0


def _level(rng: np.random.Generator, n: int) -> sim.Recording:
    return sim.level_drive(n, rng, turns=5, max_tilt_deg=5.0, noise_rel=NOISE_REL,
                           distortion=sim.Distortion.random(rng, F_UT),
                           inclination_deg=SIM_INCLINATION_DEG)


SCENARIOS = (
    Scenario("tumble", "tumble (accel)", 3000, True, False,
             lambda r, n: sim.tumble(n, r, distortion=sim.Distortion.random(r, F_UT),
                                     noise_rel=NOISE_REL)),
    Scenario("figure8", "figure-8 (accel)", 3000, True, False,
             lambda r, n: sim.figure8(n, r, distortion=sim.Distortion.random(r, F_UT),
                                      noise_rel=NOISE_REL)),
    Scenario("figure8_gyro", "figure-8 (accel+gyro)", 3000, True, True,
             lambda r, n: sim.figure8(n, r, distortion=sim.Distortion.random(r, F_UT),
                                      noise_rel=NOISE_REL)),
    Scenario("hemisphere", "hemisphere (accel)", 3000, True, False,
             lambda r, n: sim.hemisphere(n, r, distortion=sim.Distortion.random(r, F_UT),
                                         noise_rel=NOISE_REL)),
    Scenario("level_accel", "level drive (accel)", 3000, True, False, _level, level=True),
    Scenario("level_gyro", "level drive (accel+gyro)", 3000, True, True, _level, level=True),
    Scenario("level_mag", "level drive (mag only)", 3000, False, False, _level, level=True),
    Scenario("disturbed_gyro", "disturbed drive (accel+gyro)", 6000, True, True,
             lambda r, n: _bursts(_level(r, n), r), level=True),
    Scenario("disturbed", "disturbed drive (accel)", 6000, True, False,
             lambda r, n: _bursts(_level(r, n), r), level=True),
    Scenario("disturbed_gyro_exact", "disturbed drive (accel+gyro), exact calibration",
             6000, True, True, lambda r, n: _bursts(_level(r, n), r), exact=True),
    Scenario("disturbed_exact", "disturbed drive (accel), exact calibration", 6000, True,
             False, lambda r, n: _bursts(_level(r, n), r), exact=True),
    Scenario("drift", "offset drift 0.2 F/h, tumble at 10 Hz, 20 min (accel)", 12000, True,
             False, lambda r, n: accuracy._drift(r, n)),
    Scenario("spikes", "tumble + 1 % spikes (accel)", 3000, True, False,
             lambda r, n: sim.add_spikes(
                 sim.tumble(n, r, distortion=sim.Distortion.random(r, F_UT),
                            noise_rel=NOISE_REL), r, 0.01, 2.0)),
    Scenario("paper", "paper's distortion, tumble (accel)", 3000, True, False,
             lambda r, n: sim.tumble(n, r, distortion=sim.Distortion.paper(F_UT),
                                     noise_rel=NOISE_REL)),
)


# ------------------------------------------------------------------ running
@dataclass
class Run:
    err: np.ndarray        # heading error, deg (nan where no heading)
    sigma: np.ndarray      # published sigma, deg
    flagged: np.ndarray    # published disturbed flag
    converged: np.ndarray  # after convergence
    fusion_err: np.ndarray | None = None
    seconds_per_sample: float = math.nan


def _wrap180(d: np.ndarray) -> np.ndarray:
    return (np.asarray(d) + 180.0) % 360.0 - 180.0


def _have_fusion() -> bool:
    try:
        import imufusion  # noqa: F401
    except ImportError:  # optional: the "bench" extra; the column then shows "-"
        return False
    return True


def _fusion(rate_hz: float):
    import imufusion

    ahrs = imufusion.Ahrs()
    ahrs.set_settings(imufusion.AhrsSettings(
        sample_rate=rate_hz, convention=imufusion.CONVENTION_NED, gain=0.5,
        gyroscope_range=2000.0, acceleration_rejection=10.0, magnetic_rejection=10.0,
        rejection_timeout=int(5 * rate_hz)))
    ahrs.set_sample_period(1.0 / rate_hz)
    return ahrs


def exact_calibration(rec: sim.Recording) -> Calibration:
    """The simulator's own calibration (matrix = k^-1, no misalignment), as a record would be."""
    off, mat = rec.distortion.calibration()
    return Calibration(off, mat, rec.field_strength, "uT", "symmetric",
                       SeedModel(1.0, 1.0, 1.0, 0.0, 0.0, 0.0),
                       FitQuality(len(rec), 1.0, NOISE_REL, 1.0, True), alignment=np.eye(3),
                       extra={"alignment": {"sigma_deg": [0.02, 0.02, 0.02], "dip_deg": None}})


class _Fixed:
    """Stands in for the OnlineCalibrator when the stage gets a fixed calibration."""

    def __init__(self, cal: Calibration) -> None:
        self.calibration = cal

    def update(self, raw: np.ndarray, accel: np.ndarray | None) -> None:
        pass


def run_stage(t: np.ndarray, raw: np.ndarray, accel: np.ndarray | None,
              gyro: np.ndarray | None, *, field_strength: float, config: OutputStageConfig,
              with_fusion: bool = False, fixed: Calibration | None = None,
              initial: Calibration | None = None,
              inclination_deg: float | None = None) -> tuple[list, int, float, list | None]:
    """(estimates, first-acceptance index or -1, s/sample, Fusion rotations or None).

    fixed: a calibration used throughout instead of the OnlineCalibrator's;
    initial: the OnlineCalibrator's warm start (in force at once, refined online).
    """
    est = (OnlineCalibrator(field_strength=field_strength, initial=initial,
                            inclination_deg=inclination_deg) if fixed is None
           else _Fixed(fixed))
    stage = HeadingOutputStage(config)
    seen = None
    first = -1
    out = []
    rate = 1.0 / float(np.median(np.diff(t)))
    with_fusion = with_fusion and _have_fusion()
    fus = None
    fus_rot: list | None = [] if with_fusion and gyro is not None else None
    spent = 0.0
    for i in range(t.shape[0]):
        a = None if accel is None else accel[i]
        est.update(raw[i], a)
        cal = est.calibration
        if cal is not seen:
            spread = None
            if cal is not None and fixed is None and cal is not initial:
                spread = spread_from_calibrator(est, cal)
            stage.set_calibration(cal, spread)
            seen = cal
            if first < 0 and cal is not None:
                first = i
        m = None if cal is None else cal.apply_body(raw[i])
        g = None if gyro is None else gyro[i]
        t0 = time.perf_counter()
        out.append(stage.update(float(t[i]), m, a, g))
        spent += time.perf_counter() - t0
        if fus_rot is not None and fus is None and m is not None:
            fus = _fusion(rate)  # started with the first calibration, as the stage's heading
        if fus is None and fus_rot is not None:
            fus_rot.append(np.array([math.nan] * 4))
        elif fus is not None:
            acc_g = -(a if a is not None else np.array([0.0, 0.0, -9.80665])) / 9.80665
            gyro_deg = np.degrees(g)
            if m is None:
                fus.update_no_magnetometer(gyro_deg, acc_g)
            else:
                fus.update(gyro_deg, acc_g, m)
            fus_rot.append(fus.get_quaternion().copy())
    return out, first, spent / t.shape[0], fus_rot


def _arrays(out: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    h = np.array([math.nan if o.heading_deg is None else o.heading_deg for o in out])
    s = np.array([math.nan if o.uncertainty_deg is None else o.uncertainty_deg for o in out])
    d = np.array([o.disturbed for o in out])
    return h, s, d


def _fusion_heading(quats: list) -> np.ndarray:
    q = np.array(quats)  # w, x, y, z; nan before the first calibration
    out = np.full(q.shape[0], math.nan)
    ok = np.all(np.isfinite(q), axis=1)
    out[ok] = Rotation.from_quat(q[ok][:, [1, 2, 3, 0]]).as_euler("ZYX", degrees=True)[:, 0]
    return out


def run_scenario(sc: Scenario, seed: int, n: int) -> tuple[Run, sim.Recording]:
    rng = np.random.default_rng([1200 + SCENARIOS.index(sc), seed])
    rec = sc.build(rng, n)
    gyro = None
    if sc.gyro:
        gyro = sim.gyro_signal(rec, np.random.default_rng([2200 + SCENARIOS.index(sc), seed]),
                               bias_sigma_rad_s=GYRO_BIAS_RAD_S, noise_rad_s=GYRO_NOISE_RAD_S,
                               bias_walk_rad_s_rt_s=GYRO_WALK_RAD_S_RT_S).rate
    out, first, cost, fus = run_stage(rec.t_s, rec.raw, rec.accel if sc.accel else None, gyro,
                                      field_strength=F_UT, config=SIM_STAGE,
                                      with_fusion=sc.gyro,
                                      fixed=exact_calibration(rec) if sc.exact else None,
                                      inclination_deg=SIM_INCLINATION_DEG if sc.level else None)
    h, s, d = _arrays(out)
    conv = np.zeros(len(rec), bool)
    if first >= 0:
        conv = rec.t_s >= rec.t_s[first] + CONVERGED_S
    run = Run(_wrap180(h - rec.yaw_deg), s, d, conv, seconds_per_sample=cost)
    if fus is not None:
        run.fusion_err = _wrap180(_fusion_heading(fus) - rec.yaw_deg)
    return run, rec


# ------------------------------------------------------------------ scoring
def score(err: np.ndarray, sigma: np.ndarray, flagged: np.ndarray, mask: np.ndarray) -> dict:
    m = mask & np.isfinite(err) & np.isfinite(sigma)
    if not np.any(m):
        return {}
    e, s = err[m], sigma[m]
    big = np.abs(e) > 3.0 * s
    return {
        "n": int(m.sum()),
        "rms": float(np.sqrt(np.mean(e**2))),
        "sigma": float(np.median(s)),
        "coverage": float(np.mean(np.abs(e) <= 1.96 * s)),
        "nees": float(np.mean((e / s) ** 2)),
        "flag3": float(np.mean(flagged[m][big])) if np.any(big) else math.nan,
    }


def _cells(sc: dict) -> list[str]:
    if not sc:
        return ["-"] * 5
    f3 = "-" if math.isnan(sc["flag3"]) else f"{sc['flag3']:.2f}"
    return [f"{sc['rms']:.2f}", f"{sc['sigma']:.2f}", f"{sc['coverage']:.3f}",
            f"{sc['nees']:.2f}", f3]


def _pool(runs: list[Run], disturbed: list[np.ndarray], want_disturbed: bool) -> dict:
    err = np.concatenate([r.err for r in runs])
    sig = np.concatenate([r.sigma for r in runs])
    flg = np.concatenate([r.flagged for r in runs])
    conv = np.concatenate([r.converged for r in runs])
    dist = np.concatenate(disturbed)
    return score(err, sig, flg, conv & (dist if want_disturbed else ~dist))


def _fusion_rms(runs: list[Run], disturbed: list[np.ndarray], want_disturbed: bool) -> str:
    if runs[0].fusion_err is None:
        return "-"
    e = np.concatenate([r.fusion_err for r in runs])
    conv = np.concatenate([r.converged for r in runs])
    dist = np.concatenate(disturbed)
    m = conv & (dist if want_disturbed else ~dist)
    return f"{np.sqrt(np.mean(e[m] ** 2)):.2f}" if np.any(m) else "-"


def simulated_table(seeds: int, quick: bool) -> tuple[str, list[float]]:
    headers = ["scenario", "part", "samples", "heading RMS deg", "median sigma deg",
               "coverage 1.96s", "mean NEES", "flag>3s", "Fusion RMS deg"]
    rows = []
    costs = []
    for sc in SCENARIOS:
        n = sc.n // 2 if quick else sc.n
        runs, dists = [], []
        for seed in range(seeds):
            run, rec = run_scenario(sc, seed, n)
            runs.append(run)
            dists.append(rec.disturbed)
            if sc.gyro:
                costs.append(run.seconds_per_sample)
        for part, want in (("clean", False), ("disturbed", True)):
            s = _pool(runs, dists, want)
            if not s:
                continue
            rows.append([sc.label, part, s["n"], *_cells(s), _fusion_rms(runs, dists, want)])
    return table(headers, rows), costs


# ------------------------------------------------------------------ BROAD
def _read_csv(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        head = next(reader)
        data = np.array([[float(x) for x in row] for row in reader])
    return {k: data[:, i] for i, k in enumerate(head)}


def broad_heading_error(r_est: Rotation, r_true: Rotation) -> np.ndarray:
    """BROAD's heading error, deg: 2 atan(|z / w|) of the earth-frame error quaternion."""
    q = (r_est * r_true.inv()).as_quat()  # x, y, z, w
    return np.degrees(2.0 * np.arctan2(np.abs(q[:, 2]), np.abs(q[:, 3])))


def broad_calibration(field_ut: float) -> Calibration:
    """BROAD's own calibration (its field is published calibrated): identity, F given.

    The heading uncertainty it is stated with is ``BROAD_HEADING_SIGMA_DEG``
    (3.7 deg; it was 1 deg, which is atan(2 uT / 16 uT) / 7 rather than the
    stated 2-sigma bound's / 2); the alignment is the identity with 0.5 deg per axis.
    """
    return Calibration(np.zeros(3), np.eye(3), field_ut, "uT", "symmetric",
                       SeedModel(1.0, 1.0, 1.0, 0.0, 0.0, 0.0),
                       FitQuality(1000, 1.0, 0.01, 1.0, True),
                       heading_uncertainty_deg=BROAD_HEADING_SIGMA_DEG,
                       alignment=np.eye(3),
                       extra={"alignment": {"sigma_deg": [0.5, 0.5, 0.5], "dip_deg": None}})


def broad_table(limit: int | None) -> str | None:
    if not BROAD_DIR.is_dir():
        return None
    headers = ["trial", "calibration", "part", "samples", "with heading", "no heading (n)",
               "heading RMS deg",
               "median sigma deg", "coverage 1.96s", "mean NEES", "flag>3s", "Fusion RMS deg",
               "Madgwick common/best", "Mahony common/best"]
    rows = []
    for trial, (field, mc, mb, hc, hb) in BROAD_TRIALS.items():
        d = _read_csv(BROAD_DIR / f"{trial}.csv")
        tr = _read_csv(BROAD_DIR / f"{trial}_truth.csv")
        n = d["t"].shape[0] if limit is None else min(limit, d["t"].shape[0])
        raw = np.column_stack([d["mx"], d["my"], d["mz"]])[:n]
        acc = np.column_stack([d["ax"], d["ay"], d["az"]])[:n]
        gyr = np.column_stack([d["gx"], d["gy"], d["gz"]])[:n]
        truth_ok = np.isfinite(tr["heading_deg"][:n])
        move_all = (tr["movement"][:n] == 1) & truth_ok
        r_true_all = Rotation.from_euler("ZYX", np.column_stack(
            [tr["heading_deg"], tr["pitch_deg"], tr["roll_deg"]])[:n][truth_ok], degrees=True)
        dev = tr["field_dev_uT"][:n]
        disturbed_truth = np.isfinite(dev) & (dev > 0.1 * field)
        for start, initial, fixed in (
                ("BROAD's calibration, fixed", None, broad_calibration(field)),
                ("online, cold", None, None),
                ("online, warm from BROAD's", broad_calibration(field), None)):
            out, _, _, fus = run_stage(d["t"][:n], raw, acc, gyr, field_strength=field,
                                       config=BROAD_STAGE, with_fusion=True,
                                       initial=initial, fixed=fixed)
            has = np.array([o.heading_deg is not None for o in out])
            est = np.array([[o.heading_deg or 0.0, o.pitch_deg, o.roll_deg] for o in out])
            err = np.full(n, math.nan)
            err[truth_ok] = broad_heading_error(
                Rotation.from_euler("ZYX", est[truth_ok], degrees=True), r_true_all)
            err[~has] = math.nan
            q = np.array(fus) if fus is not None else np.full((n, 4), math.nan)
            qok = np.all(np.isfinite(q), axis=1) & truth_ok
            fus_err = np.full(n, math.nan)
            fe = np.full(int(truth_ok.sum()), math.nan)
            sel = qok[truth_ok]
            if np.any(sel):
                fe[sel] = broad_heading_error(Rotation.from_quat(q[qok][:, [1, 2, 3, 0]]),
                                              r_true_all[sel])
            fus_err[truth_ok] = fe
            _, s, flagged = _arrays(out)
            for part, mask in (("clean", move_all & ~disturbed_truth),
                               ("disturbed (dev > 10 % F)", move_all & disturbed_truth),
                               ("all (BROAD's score)", move_all)):
                sc = score(err, s, flagged, mask)
                if not sc:
                    continue
                with_h = f"{np.mean(has[mask]):.2f}"
                fm = fus_err[mask]
                fr = f"{np.sqrt(np.nanmean(fm ** 2)):.2f}" if np.any(np.isfinite(fm)) else "-"
                rows.append([trial, start, part, sc["n"], with_h, int(np.sum(mask & ~has)),
                             *_cells(sc), fr,
                             f"{mc} / {mb}", f"{hc} / {hb}"])
    return table(headers, rows)


# ------------------------------------------------------------------ cost
def cost_table(n: int, reps: int) -> str:
    """Stage (gyro path, full: attitude + uncertainty + checks) vs a bare filterpy step."""
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(7)
    rec = _level(rng, n)
    gyro = sim.gyro_signal(rec, rng).rate
    cal = exact_calibration(rec)
    field = cal.apply_body(rec.raw)

    def stage_run() -> None:
        st = HeadingOutputStage(SIM_STAGE)
        st.set_calibration(cal)
        for i in range(n):
            st.update(float(rec.t_s[i]), field[i], rec.accel[i], gyro[i])

    def stage_no_gyro() -> None:
        st = HeadingOutputStage(SIM_STAGE)
        st.set_calibration(cal)
        for i in range(n):
            st.update(float(rec.t_s[i]), field[i], rec.accel[i], None)

    def bare() -> None:
        kf = KalmanFilter(dim_x=6, dim_z=1)
        kf.F = np.eye(6)
        kf.Q = np.eye(6) * 1e-6
        kf.H = np.zeros((1, 6))
        kf.H[0, 2] = 1.0
        kf.R = np.array([[1e-4]])
        z = np.zeros((1, 1))
        for _ in range(n):
            kf.predict()
            kf.update(z)

    cases = {"bare filterpy KalmanFilter(6) predict + scalar update": bare,
             "HeadingOutputStage.update, accel + gyro": stage_run,
             "HeadingOutputStage.update, accel only": stage_no_gyro}
    times: dict[str, list[float]] = {k: [] for k in cases}
    for rep in range(reps):
        names = list(cases)
        names = names[rep % len(names):] + names[:rep % len(names)]
        for k in names:
            t0 = time.perf_counter()
            cases[k]()
            times[k].append((time.perf_counter() - t0) / n)
    base = times["bare filterpy KalmanFilter(6) predict + scalar update"]
    rows = []
    for k, v in times.items():
        ratios = [a / b for a, b in zip(v, base, strict=True)]
        rows.append([k, f"{median(v) * 1e6:.1f}", f"{median(ratios):.2f}"])
    return table(["per sample", "us (median)", "x bare filterpy step"], rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--quick", action="store_true", help="CI smoke: 1 seed, half length, "
                    "BROAD truncated to 6000 rows")
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--no-broad", action="store_true")
    args = ap.parse_args(argv)
    seeds = args.seeds if args.seeds is not None else (1 if args.quick else 3)
    warn = pinning_warning(_NUMPY_WAS_IMPORTED)
    if warn:
        print(warn)
    print(machine_line())
    print()
    print(f"Simulated: {seeds} seed(s), F = {F_UT:g} uT, noise {100 * NOISE_REL:g} % of F, "
          f"{RATE_HZ:g} Hz, `Distortion.random` unless noted; gyro: bias N(0, "
          f"{GYRO_BIAS_RAD_S} rad/s), noise {GYRO_NOISE_RAD_S} rad/s per sample, walk "
          f"{GYRO_WALK_RAD_S_RT_S} rad/s/sqrt(s); after convergence = from {CONVERGED_S:g} s "
          "after the first acceptance; 'disturbed' = samples carrying an injected "
          "disturbance (truth); level and disturbed drives: the estimator is given the "
          f"simulator's inclination ({SIM_INCLINATION_DEG:g} deg), without which a level "
          "drive's vertical offset is not observable.")
    print()
    tab, _ = simulated_table(seeds, args.quick)
    print(tab)
    print()
    if not args.no_broad:
        bt = broad_table(6000 if args.quick else None)
        if bt is None:
            print(f"BROAD: {BROAD_DIR} not found, skipped")
        else:
            print("BROAD (stage defaults, OnlineCalibrator with BROAD's field strength; "
                  "'disturbed' = field_dev_uT > 10 % of F):")
            print()
            print(bt)
        print()
    print("Cost (same run, interleaved):")
    print()
    print(cost_table(1000 if args.quick else 3000, 3 if args.quick else 5))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
