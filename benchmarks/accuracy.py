"""Side by side: accuracy and speed against the field's methods and the Cramér-Rao bound.

Rows are simulated scenarios (``magsphere.sim``), columns the methods of
:mod:`benchmarks.peers` (sphere fit, ArduPilot, MotionCal, TWOSTEP, Crassidis
UKF, the PyPI ``magcal`` package, magsphere online and batch). For every row and
seed a recording is simulated (F = 50 uT, 50 Hz), every method calibrates it,
and the calibration is scored against the truth:

* **heading error**: ``magsphere.sim.heading_error_deg(offset, matrix, rec)``
  -- the calibration alone applied to the clean readings, the best constant
  rotation removed, tilt-compensated with the true attitude, RMS over the
  recording (disturbed samples left out), degrees; median over seeds (a method
  that failed counts as +inf in the median, and the failures are counted);
* **ratio to the bound**: ``sqrt(sum_s RMS_s^2 / sum_s bound_s^2)`` over the seeds
  where the method produced a calibration, with ``bound_s`` the Cramér-Rao bound
  of :mod:`benchmarks.bound` for that recording (distortion, attitudes, noise);
  on rows where it applies (not the level drive, which uses the accelerometer,
  nor the drift, which is not a constant calibration);
* **|B| spread**: ``std(|c|) / mean(|c|)`` of the corrected *clean* readings
  (the paper's Figure 3 measure without the noise floor); "raw" is the
  uncorrected readings;
* **offset error**: ``|K^-1 (offset - g)| / F`` in % (the offset error in field units);
* **samples until < 1 deg**: for the online methods, the first checkpoint from
  which the heading error of the calibration in force stays below 1 deg at every
  later checkpoint (``median_high`` over seeds; "never" when it does not);
* **CPU time per sample**: wall time of ``calibrate`` / samples on the tumble row
  (one core), against a bare 9-parameter numpy RLS update
  (:func:`benchmarks.speed.bare_rls`) timed in the same run, interleaved.

A Monte Carlo section repeats one tumble recording with fresh noise (200 draws
for the fast methods) and gives every method's ``sqrt(mean RMS^2)`` against the
bound: the precise efficiency figure the per-row ratios (a few seeds) can only
approximate. Real recordings from ``../shared/data`` (when present) get the
|B| spread before and after every method (no truth there).

Run from the repository root: ``python -m benchmarks.accuracy [--quick] [--plot]``.
This is a benchmark, not a test: nothing is asserted; targets are stated and
whether they are met is printed.
"""

from __future__ import annotations

import os
import sys

_NUMPY_WAS_IMPORTED = "numpy" in sys.modules
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core: set before numpy is imported

import argparse  # noqa: E402
import math  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from magsphere.online import EstimatorConfig, OnlineCalibrator  # noqa: E402
from magsphere.online.batch import fit_sphere  # noqa: E402

from benchmarks import bound as crb  # noqa: E402
from benchmarks._common import machine_line, pinning_warning, stays_under, table  # noqa: E402
from benchmarks.peers import (  # noqa: E402
    METHODS,
    CalibrationFailed,
    Method,
    available_methods,
)
from benchmarks.speed import bare_rls, interleaved  # noqa: E402
from magsphere import sim  # noqa: E402

F_UT = 50.0
RATE_HZ = 50.0
N_SAMPLES, QUICK_N = 3000, 1500
SEEDS, QUICK_SEEDS = 10, 2
DRIFT_SEEDS, QUICK_DRIFT_SEEDS = 2, 1
DRIFT_RATE_HZ = 10.0
DRIFT_SECONDS, QUICK_DRIFT_SECONDS = 3600.0, 360.0
DRIFT_PER_HOUR = 0.2  # offset drift, fraction of F per hour (random direction)
DRIFT_EVAL_SECONDS = 30.0  # the drift row is scored on the last 30 s
MC_DRAWS_FAST, MC_DRAWS_SLOW = 200, 40
QUICK_MC_DRAWS_FAST, QUICK_MC_DRAWS_SLOW = 12, 3
SLOW = ("motioncal", "crassidis")
TIMING_REPS, QUICK_TIMING_REPS = 3, 1
STAY_UNDER_DEG = 1.0
RATIO_TARGET = 1.1
COST_TARGET = 1.5
PAPER_GAIN = 0.028  # nominal V/uT of the paper's sensor (k ~ 0.028 V/uT)
REPO_ROOT = Path(__file__).resolve().parent.parent
DATA_DIR = REPO_ROOT.parent / "shared" / "data"
REAL = (
    ("ck_explorer_accmag", "mag.csv", "hand-rotated IMU, full sphere (accel used)"),
    ("qmc5883l_tomisuarez", "mag_filtered.csv", "QMC5883L, hand-rotated, strong anisotropy"),
)
OURS = ("magsphere_online", "magsphere_batch")


# ------------------------------------------------------------------ rows
@dataclass(frozen=True)
class Row:
    """One scenario.

    build(rng, n) -> recording; accel: the accelerometer goes to the methods;
    gain: nominal raw units per uT; bound: the CRB applies; full: full-coverage
    row (the 1.1x target); curve: convergence curves are taken; drift: the long
    drift row (scored on its last samples, its own length and seeds).
    """

    key: str
    label: str
    build: Callable[[np.random.Generator, int], sim.Recording]
    accel: bool = False
    gain: float = 1.0
    bound: bool = True
    full: bool = True
    curve: bool = True
    drift: bool = False


def _tumble(rng: np.random.Generator, n: int, **kw: object) -> sim.Recording:
    dist = kw.pop("distortion", None) or sim.Distortion.random(rng, F_UT)
    return sim.tumble(n, rng, distortion=dist, **kw)


def _burst(rng: np.random.Generator, n: int) -> sim.Recording:
    rec = _tumble(rng, n, noise_rel=0.005)
    t_end = n / RATE_HZ
    return sim.add_burst(rec, 0.35 * t_end, 5.0, rel=0.3)


def _spikes(rng: np.random.Generator, n: int) -> sim.Recording:
    return sim.add_spikes(_tumble(rng, n, noise_rel=0.005), rng, rate=0.01, rel=2.0)


def _drift(rng: np.random.Generator, n: int) -> sim.Recording:
    dist = sim.Distortion.random(rng, F_UT)
    rec = sim.tumble(n, rng, distortion=dist, noise_rel=0.005, rate_hz=DRIFT_RATE_HZ)
    d = rng.normal(size=3)
    d *= DRIFT_PER_HOUR * F_UT * dist.raw_scale / 3600.0 / np.linalg.norm(d)
    return sim.add_offset_drift(rec, d)


ROWS: tuple[Row, ...] = (
    Row("tumble", "full tumble", lambda r, n: _tumble(r, n, noise_rel=0.005)),
    Row("figure8", "figure-8", lambda r, n: sim.figure8(
        n, r, distortion=sim.Distortion.random(r, F_UT), noise_rel=0.005), full=False),
    Row("level", "level drive (accel)", lambda r, n: sim.level_drive(
        n, r, turns=5, max_tilt_deg=5.0, distortion=sim.Distortion.random(r, F_UT),
        noise_rel=0.005), accel=True, bound=False, full=False),
    Row("hemisphere", "hemisphere", lambda r, n: sim.hemisphere(
        n, r, distortion=sim.Distortion.random(r, F_UT), noise_rel=0.005), full=False),
    Row("burst", "tumble + 30 % burst (5 s)", _burst),
    Row("spikes", "tumble + 1 % spikes (2 F)", _spikes),
    Row("drift", "offset drift 0.2 F/h, 1 h at 10 Hz", _drift, bound=False, full=False,
        curve=False, drift=True),
    Row("paper", "paper distortion", lambda r, n: _tumble(
        r, n, noise_rel=0.005, distortion=sim.Distortion.paper()), gain=PAPER_GAIN),
    Row("strong", "strong random distortion", lambda r, n: _tumble(
        r, n, noise_rel=0.005, distortion=sim.Distortion.random(
            r, F_UT, scale_spread=0.4, max_angle_deg=10.0, offset_rel=1.0))),
    Row("noise01", "noise 0.1 %", lambda r, n: _tumble(r, n, noise_rel=0.001)),
    Row("noise2", "noise 2 %", lambda r, n: _tumble(r, n, noise_rel=0.02)),
    Row("quant", "noise 0.1 % + quantisation 0.5 uT", lambda r, n: _tumble(
        r, n, noise_rel=0.001, quantization=0.5)),
)
NOISE_ROWS = (("noise01", 0.1), ("tumble", 0.5), ("noise2", 2.0))


def checkpoints(n: int) -> list[int]:
    """Every 50 samples to 1000, then coarser, ending at n."""
    cps = list(range(50, min(n, 1000) + 1, 50))
    step = 200 if n <= 2000 else 250
    cps += list(range(1000 + step, n, step))
    if cps[-1] != n:
        cps.append(n)
    return cps


# ------------------------------------------------------------------ one run
@dataclass
class Cell:
    heading: float | None = None  # RMS deg; None: failed
    spread: float | None = None
    offset: float | None = None  # % of F
    under: int | None = None  # samples until it stays < 1 deg (None: never / no curve)
    curve: list[float | None] | None = None  # heading RMS at each checkpoint
    fail: str = ""
    seconds: float = 0.0


@dataclass
class Run:
    row: Row
    seed: int
    n: int
    bound: float | None
    bound_curve: list[float | None] | None
    raw_spread: float
    cells: dict[str, Cell] = field(default_factory=dict)


def _score(off: np.ndarray, mat: np.ndarray, rec: sim.Recording, ev: sim.Recording,
           true_offset: np.ndarray) -> tuple[float, float, float]:
    h = sim.heading_error_deg(off, mat, ev).rms_deg
    used = ~ev.disturbed
    spread = sim.field_spread(off, mat, np.asarray(ev.raw_clean)[used])
    oe = np.linalg.solve(rec.distortion.k, np.asarray(off) - true_offset)
    return h, spread, 100.0 * float(np.linalg.norm(oe)) / rec.field_strength


def run_one(row: Row, seed: int, n: int, methods: Sequence[Method]) -> Run:
    rng = np.random.default_rng([ROWS.index(row), seed])
    rec = row.build(rng, n)
    raw = np.array(rec.raw)
    acc = np.array(rec.accel) if row.accel else None
    opts = {"gain": row.gain, "noise_std": crb.effective_sigma(rec)}
    if row.drift:
        ev = rec.subset(slice(-int(DRIFT_EVAL_SECONDS * DRIFT_RATE_HZ), None))
    else:
        ev = rec
    true_offset = rec.distortion.offset + rec.offset_drift[-1]
    bd = crb.heading_bound(rec) if row.bound else None
    cps = checkpoints(len(rec)) if row.curve else []
    bcurve = crb.bound_curve(rec, cps, bd) if (bd is not None and cps) else None
    used = ~ev.disturbed
    raw_spread = sim.field_spread(np.zeros(3), np.eye(3), np.asarray(ev.raw_clean)[used])
    run = Run(row, seed, len(rec), None if bd is None else bd.rms_deg, bcurve, raw_spread)
    for m in methods:
        cell = Cell()
        t0 = time.perf_counter()
        final = None
        try:
            if m.online and cps:
                cur = m.curve(raw, acc, F_UT, cps, **opts)
                errs = []
                for c in cur:
                    try:
                        errs.append(None if c is None else
                                    sim.heading_error_deg(c[1], c[2], rec).rms_deg)
                    except ValueError:
                        errs.append(None)
                cell.curve = errs
                cell.under = stays_under(cps, errs, STAY_UNDER_DEG)
                if m.key == "magsphere_online":
                    final = m.calibrate(raw, acc, F_UT, **opts)
                elif cur[-1] is not None:
                    final = (cur[-1][1], cur[-1][2])
                else:
                    raise CalibrationFailed(f"no calibration in force after {cps[-1]} samples")
            else:
                final = m.calibrate(raw, acc, F_UT, **opts)
        except CalibrationFailed as exc:
            cell.fail = str(exc)
        cell.seconds = time.perf_counter() - t0
        if final is not None:
            try:
                cell.heading, cell.spread, cell.offset = _score(final[0], final[1], rec, ev,
                                                                true_offset)
            except (ValueError, np.linalg.LinAlgError) as exc:
                cell.fail = f"not scorable: {exc}"
        run.cells[m.key] = cell
    return run


# ------------------------------------------------------------------ summaries
def _fmt(x: float | None, digits: int = 3) -> str:
    """``digits`` significant digits, fixed point; '-' for None or infinity."""
    if x is None or not math.isfinite(x):
        return "-" if x is None or math.isinf(x) else "nan"
    if x == 0:
        return "0"
    decimals = max(digits - 1 - int(math.floor(math.log10(abs(x)))), 0)
    if decimals > 6:
        return f"{x:.{digits}g}"
    return f"{x:.{decimals}f}"


def _median_inf(values: list[float | None]) -> float:
    return float(statistics.median([math.inf if v is None else v for v in values]))


def heading_cell(values: list[float | None]) -> str:
    n_fail = sum(v is None for v in values)
    med = _median_inf(values)
    if math.isinf(med):
        return f"fail ×{n_fail}"
    return _fmt(med) + (f" ({n_fail} fail)" if n_fail else "")


def bound_ratio(runs: list[Run], key: str) -> tuple[float | None, int]:
    """sqrt(sum RMS^2 / sum bound^2) over the seeds with a calibration; (ratio, fails)."""
    num = den = 0.0
    fails = 0
    for r in runs:
        c = r.cells.get(key)
        if r.bound is None or c is None:
            continue
        if c.heading is None:
            fails += 1
            continue
        num += c.heading ** 2
        den += r.bound ** 2
    return (math.sqrt(num / den) if den > 0 else None), fails


def under_cell(runs: list[Run], key: str) -> tuple[str, float]:
    vals = [r.cells[key].under for r in runs if r.cells[key].curve is not None]
    if not vals:
        return "-", math.inf
    med = statistics.median_high([math.inf if v is None else v for v in vals])
    never = sum(v is None for v in vals)
    if math.isinf(med):
        return f"never ({never}/{len(vals)})", math.inf
    return f"{med:g}" + (f" ({never} never)" if never else ""), float(med)


def tables(all_runs: dict[str, list[Run]], methods: Sequence[Method]) -> dict[str, str]:
    keys = [m.key for m in methods]
    labels = [m.label for m in methods]
    out: dict[str, str] = {}
    # heading error
    rows = []
    for row in ROWS:
        runs = all_runs.get(row.key)
        if not runs:
            continue
        b = [r.bound for r in runs if r.bound is not None]
        cells = [heading_cell([r.cells[k].heading for r in runs]) for k in keys]
        rows.append([row.label, len(runs), _fmt(statistics.median(b)) if b else "-"] + cells)
    out["heading"] = table(["scenario", "seeds", "bound"] + labels, rows)
    # ratio to the bound
    rows = []
    for row in ROWS:
        runs = all_runs.get(row.key)
        if not runs or not row.bound:
            continue
        cells = []
        for k in keys:
            ratio, fails = bound_ratio(runs, k)
            cells.append("fail" if ratio is None else _fmt(ratio, 3) + (
                f" ({fails} fail)" if fails else ""))
        rows.append([row.label + (" (full coverage)" if row.full else ""), len(runs)] + cells)
    out["ratio"] = table(["scenario", "seeds"] + labels, rows)
    # spread
    rows = []
    for row in ROWS:
        runs = all_runs.get(row.key)
        if not runs:
            continue
        raw = statistics.median([r.raw_spread for r in runs])
        cells = []
        for k in keys:
            v = [r.cells[k].spread for r in runs if r.cells[k].spread is not None]
            cells.append(_fmt(100 * statistics.median(v)) if v else "fail")
        rows.append([row.label, _fmt(100 * raw)] + cells)
    out["spread"] = table(["scenario", "raw"] + labels, rows)
    # offset
    rows = []
    for row in ROWS:
        runs = all_runs.get(row.key)
        if not runs:
            continue
        cells = []
        for k in keys:
            v = [r.cells[k].offset for r in runs if r.cells[k].offset is not None]
            cells.append(_fmt(statistics.median(v)) if v else "fail")
        rows.append([row.label] + cells)
    out["offset"] = table(["scenario"] + labels, rows)
    # samples until < 1 deg
    online = [m for m in methods if m.online]
    rows = []
    for row in ROWS:
        runs = all_runs.get(row.key)
        if not runs or not row.curve:
            continue
        bc = [stays_under(checkpoints(r.n), r.bound_curve, STAY_UNDER_DEG)
              for r in runs if r.bound_curve is not None]
        bcell = "-"
        if bc:
            med = statistics.median_high([math.inf if v is None else v for v in bc])
            bcell = "never" if math.isinf(med) else f"{med:g}"
        rows.append([row.label, runs[0].n, bcell] + [under_cell(runs, m.key)[0] for m in online])
    out["under"] = table(["scenario", "samples", "bound < 1 deg"] + [m.label for m in online],
                         rows)
    return out


# ------------------------------------------------------------------ drift diagnostic
#: (label, EstimatorConfig overrides) of the drift diagnostic; the first is the default.
DRIFT_CONFIGS: tuple[tuple[str, dict], ...] = (
    ("default (drift tracking, memory 1000 once detected)", {}),
    ("drift tracking off", {"drift_memory_samples": 0}),
    ("tracking, memory 500 once detected", {"drift_memory_samples": 500.0}),
    ("fixed forgetting 0.999 (memory 1000), prior capped", {"forgetting_factor": 0.999}),
    ("fixed forgetting 0.999, no prior", {"forgetting_factor": 0.999,
                                          "prior_weight_samples": 0.0}),
)


def drift_forgetting(seeds: int, n: int) -> str:
    """The drift row again, magsphere online in the configurations of :data:`DRIFT_CONFIGS`."""
    row = next(r for r in ROWS if r.drift)
    rows = []
    for label, overrides in DRIFT_CONFIGS:
        errs, offs, found = [], [], []
        for seed in range(seeds):
            rng = np.random.default_rng([ROWS.index(row), seed])
            rec = row.build(rng, n)
            ev = rec.subset(slice(-int(DRIFT_EVAL_SECONDS * DRIFT_RATE_HZ), None))
            est = OnlineCalibrator(EstimatorConfig(**overrides), field_strength=F_UT)
            step = int(10 * DRIFT_RATE_HZ)  # 10 s pieces: when the drift was detected
            raw = np.array(rec.raw)
            detected = None
            for i in range(0, raw.shape[0], step):
                est.update_many(raw[i:i + step])
                if est.n_drift_switches and detected is None:
                    detected = (i + step) / DRIFT_RATE_HZ
            found.append("never" if detected is None else f"{detected:.0f} s")
            est.finish()
            cal = est.calibration
            if cal is None:
                errs.append(None)
                continue
            h, _, oe = _score(cal.offset, cal.matrix, rec, ev,
                              rec.distortion.offset + rec.offset_drift[-1])
            errs.append(h)
            offs.append(oe)
        when = ", ".join(found)
        rows.append([label, heading_cell(errs), _fmt(statistics.median(offs)) if offs else "fail",
                     when])
    return table(["magsphere online configuration", "heading RMS deg (last 30 s)",
                  "offset error % of F", "drift detected after"], rows)


# ------------------------------------------------------------------ timing
def timing(methods: Sequence[Method], n: int, reps: int) -> tuple[str, dict[str, float]]:
    rng = np.random.default_rng([ROWS.index(ROWS[0]), 0])
    rec = ROWS[0].build(rng, n)
    raw = np.array(rec.raw)
    opts = {"gain": 1.0, "noise_std": crb.effective_sigma(rec)}

    def per_sample() -> None:
        est = OnlineCalibrator(field_strength=F_UT)
        for r in raw:
            est.update(r)
        est.finish()

    cases: dict[str, Callable[[], object]] = {"bare RLS": lambda: bare_rls(raw)}
    for m in methods:
        cases[m.key] = (lambda m=m: _try(m.calibrate, raw, None, F_UT, **opts))
    cases["magsphere_online_update"] = per_sample
    times = interleaved(cases, reps)
    us = {k: 1e6 * statistics.median(v) / n for k, v in times.items()}
    base = us["bare RLS"]
    label = {m.key: m.label for m in methods}
    label["magsphere_online"] = "magsphere online: `update_many` + `finish`"
    label["magsphere_online_update"] = "magsphere online: `update(row)` per sample + `finish`"
    label["bare RLS"] = "bare 9-parameter numpy RLS (`benchmarks.speed.bare_rls`)"
    rows = [[label[k], f"{us[k]:.2f}", f"{us[k] / base:.2f}"] for k in cases]
    txt = table(["method", "µs per sample (median)", "× bare RLS"], rows)
    return txt, us


def _try(fn: Callable, *a: object, **kw: object) -> object:
    try:
        return fn(*a, **kw)
    except CalibrationFailed:
        return None


# ------------------------------------------------------------------ Monte Carlo
MC_SCENARIOS = ("tumble", "hemisphere", "burst", "spikes")
ML_LABEL = "ML (weighted geometric, bound.ml_fit)"


def efficiency(methods: Sequence[Method], n: int, fast: int, slow: int,
               ) -> tuple[str, dict[str, dict]]:
    """Monte Carlo over noise draws on seed 0 of each of :data:`MC_SCENARIOS`."""
    results: dict[str, dict] = {}
    for key in MC_SCENARIOS:
        row = next(r for r in ROWS if r.key == key)
        rec = row.build(np.random.default_rng([ROWS.index(row), 0]), n)
        sigma = crb.effective_sigma(rec)

        def wrap(m: Method, sigma: float = sigma) -> Callable:
            return lambda raw, f: m.calibrate(raw, None, f, gain=1.0, noise_std=sigma)

        fits = {m.label: wrap(m) for m in methods}
        draws = {m.label: (slow if m.key in SLOW else fast) for m in methods}
        if not np.any(rec.disturbed):  # ML on all samples: only without disturbances
            fits[ML_LABEL] = crb.ml_fit
            draws[ML_LABEL] = fast
        results[key] = crb.monte_carlo(
            rec, fits, draws, errors=(CalibrationFailed, ValueError, np.linalg.LinAlgError))
    names = [m.label for m in methods] + [ML_LABEL]
    rows = []
    for name in names:
        cells = []
        for key in MC_SCENARIOS:
            r = results[key].get(name)
            if r is None:
                cells.append("-")
                continue
            ok = r["draws"] - r["fails"]
            cell = f"{_fmt(r['ratio'], 3)} ± {_fmt(r['ratio'] * r['se'] / r['rms'], 1)}" if ok \
                else "fail"
            if r["fails"] and ok:
                cell += f" ({r['fails']} fail)"
            cells.append(cell + f" [{r['draws']}]")
        rows.append([name] + cells)
    bounds = ["bound (deg)"] + [_fmt(results[k]["_bound"]["rms"], 3) for k in MC_SCENARIOS]
    labels = {r.key: r.label for r in ROWS}
    txt = table(["method"] + [labels[k] for k in MC_SCENARIOS], [bounds] + rows)
    return txt, results


# ------------------------------------------------------------------ real data
def _direction_spread(off: np.ndarray, mat: np.ndarray, raw: np.ndarray) -> float:
    """Smallest eigenvalue of the scatter of corrected unit directions (1/3: uniform)."""
    c = (raw - off) @ np.asarray(mat).T
    u = c / np.linalg.norm(c, axis=1, keepdims=True)
    return float(np.linalg.eigvalsh(u.T @ u / u.shape[0])[0])


def real_recordings(methods: Sequence[Method], quick: bool) -> tuple[str, list[str]] | None:
    """The table, and notes (failures, degenerate calibrations)."""
    from magsphere.csvlog import read_log

    rows = []
    notes = []
    for folder, name, what in REAL:
        path = DATA_DIR / folder / name
        if not path.is_file():
            continue
        log = read_log(path)
        raw = np.array(log.raw)
        acc = None if log.accel is None else np.array(log.accel)
        if quick and raw.shape[0] > 3000:
            step = int(math.ceil(raw.shape[0] / 3000))
            raw = raw[::step]
            acc = None if acc is None else acc[::step]
        sph = fit_sphere(raw)
        f = float(sph.semi_axes[0])
        ref = _direction_spread(sph.center, np.eye(3), raw)
        cells = []
        for m in methods:
            try:
                off, mat = m.calibrate(raw, acc, f, gain=1.0)
                cell = _fmt(100 * sim.field_spread(off, mat, raw))
                d = _direction_spread(off, mat, raw)
                if d < 0.25 * ref:
                    cell += " (degenerate)"
                    notes.append(
                        f"{folder}, {m.label}: degenerate calibration, the corrected "
                        f"directions collapse (smallest eigenvalue of their scatter {d:.3g} vs "
                        f"{ref:.3g} after the sphere fit; matrix singular values "
                        f"{np.round(np.linalg.svd(mat, compute_uv=False), 3).tolist()})")
                cells.append(cell)
            except CalibrationFailed as exc:
                cells.append("fail")
                notes.append(f"{folder}, {m.label}: {exc}")
        before = 100 * sim.field_spread(np.zeros(3), np.eye(3), raw)
        rows.append([f"{folder}/{name} ({what})", raw.shape[0], _fmt(before)] + cells)
    if not rows:
        return None
    return table(["recording", "samples", "raw"] + [m.label for m in methods], rows), notes


# ------------------------------------------------------------------ plots
def plot(all_runs: dict[str, list[Run]], methods: Sequence[Method], out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    curve_rows = [r for r in ROWS if r.curve and r.key in all_runs
                  and r.key in ("tumble", "figure8", "level", "hemisphere")]
    online = [m for m in methods if m.online]
    fig, axes = plt.subplots(1, len(curve_rows), figsize=(4.6 * len(curve_rows), 4),
                             sharey=True, squeeze=False)
    for ax, row in zip(axes[0], curve_rows, strict=True):
        runs = all_runs[row.key]
        cps = checkpoints(runs[0].n)
        for m in online:
            med = [_median_inf([r.cells[m.key].curve[i] if r.cells[m.key].curve else None
                                for r in runs]) for i in range(len(cps))]
            y = [v if math.isfinite(v) else np.nan for v in med]
            ax.plot(cps, y, label=m.label, marker=".", ms=3)
        if runs[0].bound_curve is not None:
            b = [_median_inf([r.bound_curve[i] for r in runs]) for i in range(len(cps))]
            ax.plot(cps, [v if math.isfinite(v) else np.nan for v in b], "k--", label="CRB")
        ax.axhline(STAY_UNDER_DEG, color="grey", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylim(top=100.0)
        ax.set_title(row.label)
        ax.set_xlabel("samples")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("heading error RMS, deg (median over seeds)")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    p = out_dir / "accuracy_convergence.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(p)
    # error vs noise
    fig, ax = plt.subplots(figsize=(6, 4.5))
    noise = [lvl for key, lvl in NOISE_ROWS if key in all_runs]
    keys = [key for key, _ in NOISE_ROWS if key in all_runs]
    for m in methods:
        y = [_median_inf([r.cells[m.key].heading for r in all_runs[k]]) for k in keys]
        ax.plot(noise, [v if math.isfinite(v) else np.nan for v in y], marker="o", label=m.label)
    b = [statistics.median([r.bound for r in all_runs[k]]) for k in keys]
    ax.plot(noise, b, "k--", label="CRB")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("noise, % of F per axis")
    ax.set_ylabel("heading error RMS, deg (median over seeds)")
    ax.set_title("full tumble: heading error vs noise")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    p = out_dir / "accuracy_noise.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(p)
    return written


# ------------------------------------------------------------------ targets
def targets(all_runs: dict[str, list[Run]], methods: Sequence[Method], us: dict[str, float],
            eff: dict) -> str:
    keys = [m.key for m in methods]
    lines = []
    rows = []
    # 1. within 1.1x of the bound on full-coverage rows
    for row in ROWS:
        runs = all_runs.get(row.key)
        if not runs or not row.full:
            continue
        ratio, fails = bound_ratio(runs, "magsphere_online")
        met = ratio is not None and fails == 0 and ratio <= RATIO_TARGET
        rows.append([f"ratio to bound ≤ {RATIO_TARGET:g}", row.label, _fmt(ratio, 3),
                     "yes" if met else "NO"])
    labels = {r.key: r.label for r in ROWS}
    for key, res in eff.items():
        mc = res.get("magsphere online")
        row = next(r for r in ROWS if r.key == key)
        if mc is None or not row.full:
            continue
        rows.append([f"ratio to bound ≤ {RATIO_TARGET:g}",
                     f"{labels[key]}: Monte Carlo, {mc['draws']} draws",
                     f"{_fmt(mc['ratio'], 3)} ± {_fmt(mc['ratio'] * mc['se'] / mc['rms'], 1)}",
                     "yes" if mc["ratio"] <= RATIO_TARGET else "NO"])
    # 2. no worse than the best other method
    peers = [k for k in keys if k not in OURS]
    label = {m.key: m.label for m in methods}
    for row in ROWS:
        runs = all_runs.get(row.key)
        if not runs:
            continue
        ours = _median_inf([r.cells["magsphere_online"].heading for r in runs])
        best_k = min(peers, key=lambda k: _median_inf([r.cells[k].heading for r in runs]))
        best = _median_inf([r.cells[best_k].heading for r in runs])
        ratio = ours / best if best > 0 and math.isfinite(best) else math.nan
        verdict = "yes" if ours <= best else (
            "no (within 5 %)" if ours <= 1.05 * best else "NO")
        rows.append(["≤ best other method (median heading)", row.label,
                     f"{_fmt(ours)} vs {_fmt(best)} ({label[best_k]}): ×{ratio:.2f}", verdict])
    # 3. converges no later than ArduPilot
    for row in ROWS:
        runs = all_runs.get(row.key)
        if not runs or not row.curve:
            continue
        ours, o = under_cell(runs, "magsphere_online")
        ap, a = under_cell(runs, "ardupilot")
        met = o <= a
        rows.append(["< 1 deg no later than ArduPilot", row.label, f"{ours} vs {ap}",
                     "yes" if met else "NO"])
    # 4. per-sample cost
    if us:
        r = us["magsphere_online_update"] / us["bare RLS"]
        rows.append([f"per-sample cost ≤ {COST_TARGET:g}× bare RLS", "tumble, `update(row)`",
                     f"{us['magsphere_online_update']:.2f} vs {us['bare RLS']:.2f} µs: ×{r:.2f}",
                     "yes" if r <= COST_TARGET else "NO"])
    lines.append(table(["target (magsphere online)", "scenario", "figure", "met"], rows))
    return "\n".join(lines)


# ------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.accuracy",
                                 description=__doc__.split("\n", 1)[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (CI; < 60 s)")
    ap.add_argument("--plot", action="store_true",
                    help="write docs/accuracy_convergence.png and docs/accuracy_noise.png")
    ap.add_argument("--seeds", type=int, default=None, help="seeds per row")
    ap.add_argument("--plot-dir", type=Path, default=REPO_ROOT / "docs")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    quick = args.quick
    n = QUICK_N if quick else N_SAMPLES
    seeds = args.seeds or (QUICK_SEEDS if quick else SEEDS)
    drift_seeds = QUICK_DRIFT_SEEDS if quick else DRIFT_SEEDS
    drift_n = int((QUICK_DRIFT_SECONDS if quick else DRIFT_SECONDS) * DRIFT_RATE_HZ)
    methods = available_methods()
    skipped = [m.label for m in METHODS if m not in methods]

    warn = pinning_warning(_NUMPY_WAS_IMPORTED)
    if warn:
        print(warn)
    print("### magsphere side-by-side accuracy benchmark\n")
    print(machine_line())
    print(f"\n{'--quick: ' if quick else ''}{n} samples per recording at {RATE_HZ:g} Hz, "
          f"{seeds} seeds per row (drift row: {drift_n} samples at {DRIFT_RATE_HZ:g} Hz, "
          f"{drift_seeds} seed(s), scored on the last {DRIFT_EVAL_SECONDS:g} s); F = {F_UT:g} uT; "
          "distortion `Distortion.random(rng, 50)` unless the row says otherwise.")
    if skipped:
        print(f"\nSkipped (not installed): {', '.join(skipped)}.")
    all_runs: dict[str, list[Run]] = {}
    row_seconds: dict[str, float] = {}
    for row in ROWS:
        t0 = time.perf_counter()
        count, length = (drift_seeds, drift_n) if row.drift else (seeds, n)
        all_runs[row.key] = [run_one(row, s, length, methods) for s in range(count)]
        row_seconds[row.key] = time.perf_counter() - t0
        sys.stdout.flush()
    tabs = tables(all_runs, methods)
    print("\n#### Calibration-alone heading error, RMS deg (median over seeds)\n")
    print("`bound`: the Cramér-Rao bound of the recording (median over seeds); `fail`: no "
          "calibration (counted as +inf in the median).\n")
    print(tabs["heading"])
    print("\n#### Ratio to the Cramér-Rao bound: sqrt(Σ RMS² / Σ bound²) over seeds\n")
    print(tabs["ratio"])
    print("\n#### |B| spread std/mean of the corrected clean readings, % (median over seeds)\n")
    print(tabs["spread"])
    print("\n#### Offset error |K⁻¹ (offset − g)| / F, % (median over seeds)\n")
    print(tabs["offset"])
    print("\n#### Samples until the heading error stays < 1 deg (online methods, median_high)\n")
    print("Checkpoints every 50 samples to 1000, then every 200/250. `bound < 1 deg`: where the "
          "Cramér-Rao bound of the samples so far stays below 1 deg.\n")
    print(tabs["under"])
    print("\nDrift row, magsphere online in other configurations (the tables use the default, "
          "first line):\n")
    print(drift_forgetting(drift_seeds, drift_n))
    fails = {}
    for row in ROWS:
        for r in all_runs.get(row.key, []):
            for k, c in r.cells.items():
                if c.fail:
                    fails.setdefault((row.label, k), c.fail)
    if fails:
        print("\nFirst failure message per scenario and method:\n")
        label = {m.key: m.label for m in methods}
        for (rl, k), msg in fails.items():
            print(f"* {rl}, {label[k]}: {msg}")
    sys.stdout.flush()

    reps = QUICK_TIMING_REPS if quick else TIMING_REPS
    ttxt, us = timing(methods, n, reps)
    print(f"\n#### CPU time per sample (full tumble, {n} samples, one core, {reps} "
          "repetition(s) interleaved)\n")
    print(ttxt)
    sys.stdout.flush()

    fast, slow = ((QUICK_MC_DRAWS_FAST, QUICK_MC_DRAWS_SLOW) if quick
                  else (MC_DRAWS_FAST, MC_DRAWS_SLOW))
    etxt, eff = efficiency(methods, n, fast, slow)
    print(f"\n#### Efficiency: ratio to the bound, sqrt(mean RMS²) / bound over fresh noise "
          f"draws ({n} samples, seed 0 of each row; [draws]: {fast}, {slow} for "
          f"{', '.join(m.label for m in methods if m.key in SLOW)})\n")
    print("± is one standard error. The ML fit (the maximum-likelihood estimate of the bound's "
          "model) is run on the rows without disturbances.\n")
    print(etxt)
    sys.stdout.flush()

    real = real_recordings(methods, quick)
    print("\n#### Real recordings: |B| spread std/mean, % (no truth; F = sphere-fit radius)\n")
    if real is None:
        print(f"Skipped: no recordings under {DATA_DIR}.")
    else:
        if quick:
            print("(--quick: every k-th sample, about 3000 per recording)\n")
        print(real[0])
        if real[1]:
            print()
            for note in real[1]:
                print(f"* {note}")

    print("\n#### Targets\n")
    print(targets(all_runs, methods, us, eff))
    if args.plot:
        for p in plot(all_runs, methods, args.plot_dir):
            shown = p.resolve()
            if shown.is_relative_to(REPO_ROOT):
                shown = shown.relative_to(REPO_ROOT)
            print(f"\nPlot written to {shown}")
    per_row = ", ".join(f"{k} {v:.1f}" for k, v in row_seconds.items())
    print(f"\nSeconds per row: {per_row}.")
    print(f"\nTotal benchmark time {time.perf_counter() - t_start:.1f} s.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
