"""Heading error of the online calibration versus samples seen, against the batch fit.

For each scenario (tumble, figure8, level drive with the accelerometer) and seed, a
random distortion (``Distortion.random(rng, 50.0)``) and a recording with 0.5 %
noise are simulated. The samples are fed to ``OnlineCalibrator.update_many`` in
pieces; at every checkpoint the calibration in force (``est.calibration``) is read
and scored with ``magsphere.sim.heading_error_deg(offset, matrix, rec)``:
the calibration applied to the *clean* readings of the whole recording, the best
constant rotation removed, RMS over all samples. The same score is computed for
the batch reference fitted on the samples seen so far (``online.batch.fit_batch``:
Li-Griffiths + geometric refinement; for the level drive also the plain
Li-Griffiths fit, both 3-D fits).

Prints one Markdown table per scenario and a summary. This is a benchmark, not a
test: nothing is asserted; targets are stated and whether they are met is printed.

Run from the repository root: ``python -m benchmarks.convergence [--quick] [--plot]``.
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
from collections import Counter  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from magsphere.online import FitModel, OnlineCalibrator  # noqa: E402
from magsphere.online.batch import fit_batch, fit_ellipsoid_li_griffiths  # noqa: E402
from magsphere.online.extraction import calibration_from_ellipsoid  # noqa: E402
from magsphere.online.types import CalibrationError, FitQuality  # noqa: E402

from benchmarks._common import (  # noqa: E402
    machine_line,
    median,
    pinning_warning,
    stays_under,
    table,
)
from magsphere import sim  # noqa: E402

F_UT = 50.0
NOISE_REL = 0.005
CHECKPOINTS = (200, 300, 500, 750, 1000, 1500, 2000, 3000)
QUICK_CHECKPOINTS = (200, 500, 1000, 2000, 3000)
SCENARIOS = ("tumble", "figure8", "level_drive", "level_drive_wmm")
N_SAMPLES = {"tumble": 3000, "figure8": 3000, "level_drive": 3000, "level_drive_wmm": 3000}
RATIO_TARGET = 1.1
LEVEL_TARGET_DEG = 1.0
#: level drive with a location (World Magnetic Model priors): RMS and max targets, deg
WMM_TARGET_RMS_DEG = 0.3
WMM_TARGET_MAX_DEG = 1.0
#: where and when the WMM level drive is driven (Munich; the simulated field is the
#: model's there, the estimator gets the model's inclination as its dip prior)
WMM_LOCATION = (48.14, 11.58, 520.0)
WMM_DATE = (2026, 6, 1)
STAY_UNDER_DEG = 1.0
_Q = FitQuality(0, 0.0, 0.0, 0.0, True)
REPO_ROOT = Path(__file__).resolve().parent.parent


@dataclass
class Point:
    """One checkpoint of one seed."""

    online: float | None  # RMS heading error (deg); None: no calibration in force
    online_max: float | None
    batch: float | None  # None: the batch fit failed
    plain: float | None  # plain Li-Griffiths (level drive only)
    state: str
    detail: str = ""
    ls_now: float | None = None  # ellipsoid LS solution of the information now
    claimed: float | None = None  # the calibration's own 1-sigma heading uncertainty
    cal_samples: int | None = None  # samples in the calibration in force
    coverage: float = 0.0


@dataclass
class Run:
    scenario: str
    seed: int
    points: dict[int, Point] = field(default_factory=dict)
    final_message: str = ""


def simulate(scenario: str, seed: int) -> tuple[sim.Recording, bool]:
    """Recording of the scenario and whether the accelerometer goes to the estimator."""
    rng = np.random.default_rng([SCENARIOS.index(scenario), seed])
    dist = sim.Distortion.random(rng, F_UT)
    n = N_SAMPLES[scenario]
    if scenario == "tumble":
        return sim.tumble(n, rng, distortion=dist, noise_rel=NOISE_REL), False
    if scenario == "figure8":
        return sim.figure8(n, rng, distortion=dist, noise_rel=NOISE_REL), False
    if scenario == "level_drive_wmm":
        g = wmm_field()
        dist = sim.Distortion.random(rng, g.intensity_ut)
        rec = sim.level_drive(n, rng, turns=5, max_tilt_deg=5.0, distortion=dist,
                              noise_rel=NOISE_REL, field_strength=g.intensity_ut,
                              inclination_deg=g.inclination_deg)
        return rec, True
    rec = sim.level_drive(n, rng, turns=5, max_tilt_deg=5.0, distortion=dist,
                          noise_rel=NOISE_REL)
    return rec, True


def wmm_field():
    """The World Magnetic Model's field at WMM_LOCATION on WMM_DATE."""
    import datetime

    from magsphere.geomag import field_at

    return field_at(*WMM_LOCATION, datetime.date(*WMM_DATE))


def _score(offset: np.ndarray, matrix: np.ndarray, rec: sim.Recording) -> tuple[float, float]:
    err = sim.heading_error_deg(offset, matrix, rec)
    return err.rms_deg, err.max_deg


_FAILURES: dict[str, str] = {}  # scenario -> first batch failure message


def _batch_score(fit, pts: np.ndarray, rec: sim.Recording) -> float | None:
    try:
        cal = calibration_from_ellipsoid(fit(pts), _Q, field_strength=F_UT)
        return _score(cal.offset, cal.matrix, rec)[0]
    except (CalibrationError, ValueError, np.linalg.LinAlgError) as exc:
        _FAILURES.setdefault(rec.scenario, f"{type(exc).__name__}: {exc}")
        return None


def run_one(scenario: str, seed: int, checkpoints: tuple[int, ...]) -> Run:
    rec, with_accel = simulate(scenario, seed)
    raw = np.array(rec.raw)
    acc = np.array(rec.accel) if with_accel else None
    if scenario == "level_drive_wmm":
        g = wmm_field()  # what `fit --location` / the service's [location] pass in
        est = OnlineCalibrator(field_strength=g.intensity_ut, inclination_deg=g.inclination_deg)
    else:
        est = OnlineCalibrator(field_strength=F_UT)
    run = Run(scenario, seed)
    prev = 0
    for cp in checkpoints:
        cp = min(cp, raw.shape[0])
        est.update_many(raw[prev:cp], None if acc is None else acc[prev:cp])
        prev = cp
        cal = est.calibration
        online = online_max = None
        if cal is not None:
            online, online_max = _score(cal.offset, cal.matrix, rec)
        batch = _batch_score(fit_batch, raw[:cp], rec)
        plain = _batch_score(fit_ellipsoid_li_griffiths, raw[:cp], rec) if with_accel else None
        ls_now = None
        if not with_accel:
            e = est.estimate(FitModel.ELLIPSOID)
            if e is not None:
                ls_now = _batch_score(lambda _pts, e=e: e, raw[:cp], rec)
        model = est.model.value if est.model is not None else "-"
        detail = ""
        if cal is not None and cal.model is FitModel.PLANE:
            detail = cal.extra.get("plane_z_row", "")
        run.points[cp] = Point(
            online, online_max, batch, plain, f"{est.state.value}/{model}", detail,
            ls_now=ls_now,
            claimed=None if cal is None else cal.heading_uncertainty_deg,
            cal_samples=None if cal is None else cal.quality.samples,
            coverage=est.last_coverage,
        )
    run.final_message = est.message
    return run


# ------------------------------------------------------------------ summaries
def _med(values: list[float | None]) -> float | None:
    """Median with None counted as +inf; None when the median itself is None/inf."""
    if not values:
        return None
    m = median([math.inf if v is None else v for v in values])
    return None if math.isinf(m) else m


def _f(x: float | None, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _ratios(points: list[Point], ref: str = "batch") -> list[float]:
    """online / reference per seed, where both exist (ref: 'batch' or 'plain')."""
    out = []
    for p in points:
        r = getattr(p, ref)
        if p.online is not None and r is not None and r > 0:
            out.append(p.online / r)
    return out


def _states(points: list[Point]) -> str:
    c = Counter(p.state + (f" ({p.detail})" if p.detail else "") for p in points)
    return ", ".join(f"{k} ×{v}" for k, v in c.most_common())


def run_stays_under(run: Run, limit: float) -> int | None:
    """First checkpoint from which the online error is < limit at every later one."""
    cps = sorted(run.points)
    return stays_under(cps, [run.points[cp].online for cp in cps], limit)


def _batch_cell(values: list[float | None]) -> str:
    """Median of the successful fits; 'fail' when none succeeded, '(k fail)' when some."""
    ok = [v for v in values if v is not None]
    if not ok:
        return "fail"
    n_fail = len(values) - len(ok)
    return _f(median(ok)) + (f" ({n_fail} fail)" if n_fail else "")


def scenario_table(scenario: str, runs: list[Run], checkpoints: tuple[int, ...]) -> str:
    with_plain = scenario.startswith("level_drive")
    headers = ["samples", "online RMS deg (median)", "online RMS deg (worst seed)",
               "batch RMS deg (median)"]
    if with_plain:
        headers.append("plain Li-Griffiths RMS deg (median)")
    headers.append("ratio online/batch (median)")
    if with_plain:
        headers.append("ratio online/plain (median)")
    else:
        headers.append("online LS of all samples so far, RMS deg (median)")
    headers += ["claimed 1-sigma deg (median)", "samples in calibration (median)",
                "coverage (median)", "calibrated seeds", "online state/model"]
    rows = []
    for cp in checkpoints:
        pts = [r.points[cp] for r in runs if cp in r.points]
        online = [p.online for p in pts]
        n_cal = sum(v is not None for v in online)
        ratios = _ratios(pts)
        row = [cp, _f(_med(online)), _f(max(online)) if n_cal == len(pts) else "-",
               _batch_cell([p.batch for p in pts])]
        if with_plain:
            row.append(_batch_cell([p.plain for p in pts]))
        row.append(_f(median(ratios), 2) if ratios else "-")
        if with_plain:
            plain_ratios = _ratios(pts, "plain")
            row.append(_f(median(plain_ratios), 2) if plain_ratios else "-")
        else:
            row.append(_f(_med([p.ls_now for p in pts])))
        samples = _med([None if p.cal_samples is None else float(p.cal_samples) for p in pts])
        row += [_f(_med([p.claimed for p in pts]), 2),
                "-" if samples is None else f"{samples:g}",
                _f(median([p.coverage for p in pts]), 2), f"{n_cal}/{len(pts)}", _states(pts)]
        rows.append(row)
    return table(headers, rows)


def summary_rows(scenario: str, runs: list[Run], final: int) -> list[list[str]]:
    pts = [r.points[final] for r in runs]
    ratios = _ratios(pts)
    reference = "fit_batch"
    if scenario.startswith("level_drive") and not ratios:
        ratios = _ratios(pts, "plain")
        reference = "plain Li-Griffiths (fit_batch failed on every seed)"
    online = [p.online for p in pts]
    online_max = [p.online_max for p in pts]
    all_cal = all(v is not None for v in online)
    worst_rms = max(online) if all_cal else None
    worst_max = max(online_max) if all_cal else None
    r_med = median(ratios) if ratios else None
    r_max = max(ratios) if ratios else None
    if scenario == "level_drive":
        # no field strength or inclination: the vertical offset is not observable
        target = "refused: not observable (no inclination / location)"
        met = all(p.online is None for p in pts) and all(
            "vertical axis not excited" in r.final_message for r in runs)
    elif scenario == "level_drive_wmm":
        target = (f"online RMS <= {WMM_TARGET_RMS_DEG:g} deg and max <= "
                  f"{WMM_TARGET_MAX_DEG:g} deg (every seed)")
        met = (all_cal and worst_rms <= WMM_TARGET_RMS_DEG
               and worst_max <= WMM_TARGET_MAX_DEG)
    else:
        target = f"ratio <= {RATIO_TARGET:g} (every seed)"
        met = r_max is not None and len(ratios) == len(pts) and r_max <= RATIO_TARGET
    ls_ratios = [p.ls_now / p.batch for p in pts
                 if p.ls_now is not None and p.batch is not None and p.batch > 0]
    ls_cell = (f"{median(ls_ratios):.2f} / {max(ls_ratios):.2f}" if ls_ratios else "-")
    under = [run_stays_under(r, STAY_UNDER_DEG) for r in runs]
    under_med = statistics.median_high([math.inf if u is None else u for u in under])
    under_med = None if math.isinf(under_med) else under_med
    under_worst = "never" if any(u is None for u in under) else str(max(under))
    return [[
        scenario, str(final), reference, _f(r_med, 2), _f(r_max, 2), _f(_med(online)),
        _f(worst_rms),
        _f(worst_max), target, "yes" if met else "NO", ls_cell,
        "never" if under_med is None else f"{under_med:g}", under_worst,
    ]]


def plot(all_runs: dict[str, list[Run]], checkpoints: tuple[int, ...], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, axes = plt.subplots(1, len(all_runs), figsize=(5 * len(all_runs), 4), sharey=True)
    for ax, (scenario, runs) in zip(np.atleast_1d(axes), all_runs.items(), strict=True):
        for key, label, style in (("online", "online (calibration in force)", "o-"),
                                  ("ls_now", "online LS of all samples so far", "x-."),
                                  ("batch", "batch (fit_batch)", "s--"),
                                  ("plain", "plain Li-Griffiths", "^:")):
            xs, ys = [], []
            for cp in checkpoints:
                vals = [getattr(r.points[cp], key) for r in runs if cp in r.points]
                if all(v is None for v in vals):
                    continue
                m = _med(vals)
                if m is not None:
                    xs.append(cp)
                    ys.append(m)
            if xs:
                ax.plot(xs, ys, style, label=label)
        ax.axhline(STAY_UNDER_DEG, color="grey", lw=0.8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(list(checkpoints))
        ax.set_xticklabels([str(c) for c in checkpoints], rotation=45)
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_title(scenario)
        ax.set_xlabel("samples seen")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize="small")
    np.atleast_1d(axes)[0].set_ylabel("RMS heading error, deg (median over seeds)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.convergence", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true",
                        help="2 seeds, fewer checkpoints (CI checks that the script runs)")
    parser.add_argument("--seeds", type=int, default=None, help="number of seeds (default 5, 2)")
    parser.add_argument("--plot", action="store_true",
                        help="write docs/convergence.png (matplotlib, Agg backend)")
    parser.add_argument("--plot-path", type=Path, default=REPO_ROOT / "docs" / "convergence.png")
    args = parser.parse_args(argv)
    seeds = args.seeds or (2 if args.quick else 5)
    checkpoints = QUICK_CHECKPOINTS if args.quick else CHECKPOINTS

    print("## magsphere convergence benchmark" + (" (--quick)" if args.quick else "") + "\n")
    print(machine_line() + "\n")
    warning = pinning_warning(_NUMPY_WAS_IMPORTED)
    if warning:
        print(warning + "\n")
    print(f"Seeds 0..{seeds - 1}, noise_rel {NOISE_REL}, field {F_UT:g} uT, "
          f"`Distortion.random(rng, {F_UT:g})`; level drive: turns=5, max_tilt_deg=5, "
          "accelerometer passed to the estimator; level_drive_wmm: the same drive in the "
          f"World Magnetic Model's field at {WMM_LOCATION[0]:g}, {WMM_LOCATION[1]:g} on "
          f"{WMM_DATE[0]}-{WMM_DATE[1]:02d}-{WMM_DATE[2]:02d}, whose field strength and "
          "inclination the estimator is given (as `fit --location` and the service's "
          "[location] do). Errors: RMS heading error (deg) of the "
          "calibration alone on the clean readings of the whole recording, best constant "
          "rotation removed. '-' = no calibration in force (or no ratio).\n")
    t0 = time.perf_counter()
    all_runs: dict[str, list[Run]] = {}
    summary = []
    for scenario in SCENARIOS:
        runs = [run_one(scenario, s, checkpoints) for s in range(seeds)]
        all_runs[scenario] = runs
        print(f"### {scenario} (n = {N_SAMPLES[scenario]})\n")
        print(scenario_table(scenario, runs, checkpoints))
        print()
        final = max(runs[0].points)
        per_seed = []
        for r in runs:
            p = r.points[final]
            ratio = _ratios([p])
            extra = []
            if scenario.startswith("level_drive"):
                plain_ratio = _ratios([p], "plain")
                extra = [_f(p.plain), _f(plain_ratio[0], 2) if plain_ratio else "-"]
            per_seed.append([r.seed, _f(p.online), _f(p.online_max), _f(p.batch),
                             _f(ratio[0], 2) if ratio else "-", *extra, p.state,
                             r.final_message])
        if scenario in _FAILURES:
            print(f"First batch failure: {_FAILURES[scenario]}\n")
        print(f"Per seed at {final} samples:\n")
        print(table(["seed", "online RMS deg", "online max deg", "batch RMS deg",
                     "ratio online/batch"]
                    + (["plain LG RMS deg", "ratio online/plain"]
                       if scenario.startswith("level_drive") else [])
                    + ["state/model", "last estimator message"], per_seed))
        print()
        summary += summary_rows(scenario, runs, final)
    print("### Summary once coverage is complete (final checkpoint)\n")
    print(table(["scenario", "samples", "reference", "ratio online/reference (median)",
                 "ratio (max over seeds)",
                 "online RMS deg (median)", "online RMS deg (worst)", "online max deg (worst)",
                 "target", "met", "online LS of all samples / batch (median / max)",
                 "samples until online stays < 1 deg (median_high)",
                 "(worst seed)"], summary))
    print("\nFor the level drive the batch fits are 3-D ellipsoid fits of nearly planar data "
          "and are expected to be much worse; the ratio is reported but the target there is "
          f"the online RMS error <= {LEVEL_TARGET_DEG:g} deg.")
    if args.plot:
        plot(all_runs, checkpoints, args.plot_path)
        shown = args.plot_path.resolve()
        if shown.is_relative_to(REPO_ROOT):
            shown = shown.relative_to(REPO_ROOT)
        print(f"\nPlot written to {shown}")
    print(f"\nTotal benchmark time {time.perf_counter() - t0:.1f} s.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
