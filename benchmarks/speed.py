"""Speed and memory of the online calibrator against a bare 9-parameter RLS loop.

Prints Markdown tables:

1. per-sample path: ``OnlineCalibrator.update(row)`` (gates, disturbance window and
   evaluations included: total wall time / samples) with and without the
   accelerometer, against a bare numpy RLS update in covariance form;
2. vectorised path: ``OnlineCalibrator.update_many`` on ~2 million samples, default
   configuration and "fold only" (no change checks), against the bare RLS loop;
3. memory: resident set size (and tracemalloc) while ``update_many`` takes 10
   million samples in chunks, measured in fresh child processes.

Baseline and subject are always measured interleaved in the same run (several
repetitions, order rotated); the tables give medians and the median of the
per-repetition ratios. numpy/BLAS are pinned to one thread. This is a benchmark,
not a test: nothing is asserted.

Run from the repository root: ``python -m benchmarks.speed [--quick]``.
"""

from __future__ import annotations

import os
import sys

_NUMPY_WAS_IMPORTED = "numpy" in sys.modules
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core, honestly: set before numpy is imported

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from magsphere.online import EstimatorConfig, OnlineCalibrator  # noqa: E402

from benchmarks._common import (  # noqa: E402
    machine_line,
    median,
    per_rep_ratio,
    pinning_warning,
    table,
)
from magsphere import sim  # noqa: E402

F_UT = 50.0
REPO_ROOT = Path(__file__).resolve().parent.parent


# ------------------------------------------------------------------ workload
def recording(n: int, seed: int = 1) -> sim.Recording:
    """A tumble followed by a level drive (n samples in all), one random distortion."""
    rng = np.random.default_rng(seed)
    dist = sim.Distortion.random(rng, F_UT)
    n_tumble = n // 2
    tumble = sim.tumble(n_tumble, rng, distortion=dist, noise_rel=0.005)
    drive = sim.level_drive(n - n_tumble, rng, turns=max(1.0, (n - n_tumble) / 2000.0),
                            max_tilt_deg=5.0, distortion=dist, noise_rel=0.005)
    return sim.concat(tumble, drive)


# ------------------------------------------------------------------ baseline
def bare_rls(raw: np.ndarray, lam: float = 1.0, p0: float = 1.0e6) -> np.ndarray:
    """The usual 9-parameter RLS in covariance form, one numpy row at a time.

    phi = [x^2-z^2, y^2-z^2, 2xy, 2xz, 2yz, 2x, 2y, 2z, 1], y = -(x^2+y^2+z^2),
    k = P phi / (lam + phi^T P phi), theta += k (y - phi^T theta),
    P = (P - k (P phi)^T) / lam. Returns theta.
    """
    theta = np.zeros(9)
    p = np.eye(9) * p0
    for row in raw:
        x, y, z = row
        phi = np.array([x * x - z * z, y * y - z * z, 2 * x * y, 2 * x * z, 2 * y * z,
                        2 * x, 2 * y, 2 * z, 1.0])
        target = -(x * x + y * y + z * z)
        p_phi = p @ phi
        k = p_phi / (lam + phi @ p_phi)
        theta += k * (target - phi @ theta)
        p = (p - np.outer(k, p_phi)) / lam
    return theta


def theta_centre(theta: np.ndarray) -> np.ndarray:
    """Centre -A^-1 b of |x|^2 + phi(x)^T theta = 0 (raw units): a sanity check."""
    dxx, dyy, dxy, dxz, dyz, p, q, r, _ = theta
    a = np.array([[1 + dxx, dxy, dxz], [dxy, 1 + dyy, dyz], [dxz, dyz, 1 - dxx - dyy]])
    return -np.linalg.solve(a, np.array([p, q, r]))


def subject_update(raw: np.ndarray, accel: np.ndarray | None) -> OnlineCalibrator:
    """OnlineCalibrator.update per numpy row (accel row too when given)."""
    est = OnlineCalibrator(field_strength=F_UT)
    if accel is None:
        for row in raw:
            est.update(row)
    else:
        for row, acc in zip(raw, accel, strict=True):
            est.update(row, acc)
    return est


# ------------------------------------------------------------------ timing
def interleaved(cases: dict[str, Callable[[], object]], reps: int) -> dict[str, list[float]]:
    """Wall time (s) of every case per repetition; the order rotates each repetition."""
    names = list(cases)
    times: dict[str, list[float]] = {k: [] for k in names}
    for rep in range(reps):
        shift = rep % len(names)
        for name in names[shift:] + names[:shift]:
            t0 = time.perf_counter()
            cases[name]()
            times[name].append(time.perf_counter() - t0)
    return times


def bench_per_sample(n: int, reps: int) -> None:
    rec = recording(n)
    raw = np.array(rec.raw)
    acc = np.array(rec.accel)
    results: dict[str, object] = {}

    def run(name: str, fn: Callable[[], object]) -> Callable[[], object]:
        def go() -> None:
            results[name] = fn()
        return go

    cases = {
        "baseline": run("baseline", lambda: bare_rls(raw)),
        "update": run("update", lambda: subject_update(raw, None)),
        "update_accel": run("update_accel", lambda: subject_update(raw, acc)),
    }
    times = interleaved(cases, reps)
    base = times["baseline"]
    labels = {
        "baseline": "bare RLS loop (baseline)",
        "update": "`update(row)`",
        "update_accel": "`update(row, accel)`",
    }
    rows = []
    for name, label in labels.items():
        us = [t / n * 1e6 for t in times[name]]
        ratio = median(per_rep_ratio(times[name], base))
        rows.append([label, n, f"{median(us):.2f}", f"{min(us):.2f}", f"{max(us):.2f}",
                     f"{ratio:.2f}"])
    print(f"### Per-sample path ({n} samples: tumble then level drive, {reps} repetitions)\n")
    print(table(["path", "samples", "median µs/sample", "min", "max",
                 "ratio to baseline (median of per-rep ratios)"], rows))
    est = results["update"]
    est_a = results["update_accel"]
    centre = theta_centre(results["baseline"])
    print()
    print(f"Subject without accel: state {est.state.value}, model "
          f"{est.model.value if est.model else '-'}, {est.n_evaluations} evaluations, "
          f"{est.n_used} samples used. With accel: model "
          f"{est_a.model.value if est_a.model else '-'}, {est_a.n_evaluations} evaluations.")
    print(f"Baseline sanity: RLS centre {np.round(centre, 2).tolist()} vs true offset "
          f"{np.round(rec.distortion.offset, 2).tolist()} uT (the bare RLS has no gates).")
    print("Target: ratio <= 1.0.\n")


def bench_vectorised(n_base: int, tiles: int, n_rls: int, reps: int) -> None:
    rec = recording(n_base)
    raw = np.ascontiguousarray(np.tile(rec.raw, (tiles, 1)))
    acc = np.ascontiguousarray(np.tile(rec.accel, (tiles, 1)))
    rls_raw = np.array(rec.raw[:n_rls])
    fold_only = EstimatorConfig(evaluate_every_accepted=10**9)
    n = raw.shape[0]
    cases = {
        "default": lambda: OnlineCalibrator(field_strength=F_UT).update_many(raw),
        "default_accel": lambda: OnlineCalibrator(field_strength=F_UT).update_many(raw, acc),
        "fold_only": lambda: OnlineCalibrator(fold_only, field_strength=F_UT).update_many(raw),
        "baseline": lambda: bare_rls(rls_raw),
    }
    times = interleaved(cases, reps)
    base_rate = [n_rls / t for t in times["baseline"]]
    labels = {
        "default": "`update_many(raw)`, default config",
        "default_accel": "`update_many(raw, accel)`, default config",
        "fold_only": "`update_many(raw)`, fold only (no change checks): "
                     "`evaluate_every_accepted=10**9`",
    }
    rows = []
    for name, label in labels.items():
        rate = [n / t for t in times[name]]
        speedup = median([r / b for r, b in zip(rate, base_rate, strict=True)])
        rows.append([label, n, f"{median(times[name]):.3f}", f"{median(rate) / 1e6:.2f}",
                     f"{min(rate) / 1e6:.2f}–{max(rate) / 1e6:.2f}",
                     f"{median(base_rate) / 1e6:.3f}", f"{speedup:.0f}x"])
    print(f"### Vectorised path ({n_base}-sample recording tiled {tiles}x = {n} samples, "
          f"{reps} repetitions)\n")
    print(table(["path", "samples", "median s", "M samples/s (median)", "min–max",
                 f"bare RLS loop M samples/s ({n_rls} samples)", "speed-up vs bare RLS"],
                rows))
    print("\nTarget: >= 5 M samples/s.\n")


# ------------------------------------------------------------------ memory
def _rss_mb() -> tuple[float, float]:
    """(current RSS, peak RSS) in MB of this process.

    Linux: ``VmRSS`` and ``VmHWM`` of /proc/self/status. ``getrusage().ru_maxrss``
    is only the fallback: on Linux it survives fork + exec, so a child would report
    the parent's peak. Elsewhere the current RSS is NaN.
    """
    cur = peak = float("nan")
    try:
        with open("/proc/self/status", encoding="utf-8") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    cur = int(line.split()[1]) / 1024.0
                elif line.startswith("VmHWM:"):
                    peak = int(line.split()[1]) / 1024.0
    except OSError:
        pass
    if peak != peak:  # no /proc: ru_maxrss (KiB on Linux, bytes on macOS)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        if sys.platform == "darwin":
            peak /= 1024.0
    return cur, peak


def memory_child(total: int, chunk: int, marks: list[int], mode: str) -> None:
    """Feed ``total`` samples in chunks; print JSON of memory at the marks (child process)."""
    rec = recording(20_000)
    block = np.ascontiguousarray(np.tile(rec.raw, (max(1, chunk // 20_000), 1))[:chunk])
    est = OnlineCalibrator(field_strength=F_UT)
    if mode == "tracemalloc":
        tracemalloc.start()
    out = []

    def mark(fed: int) -> None:
        cur, peak = _rss_mb()
        row = {"fed": fed, "rss_mb": cur, "peak_rss_mb": peak}
        if mode == "tracemalloc":
            t_cur, t_peak = tracemalloc.get_traced_memory()
            row["traced_mb"] = t_cur / 2**20
            row["traced_peak_mb"] = t_peak / 2**20
            tracemalloc.reset_peak()
        out.append(row)

    mark(0)
    fed = 0
    t0 = time.perf_counter()
    pending = sorted(m for m in marks if 0 < m <= total)
    while pending:
        take = min(chunk, pending[0] - fed)  # chunks end exactly on the marks
        est.update_many(block[:take])
        fed += take
        if fed == pending[0]:
            mark(fed)
            pending.pop(0)
    elapsed = time.perf_counter() - t0
    print(json.dumps({"marks": out, "seconds": elapsed, "state": est.state.value,
                      "n_used": est.n_used, "evaluations": est.n_evaluations}))


def bench_memory(total: int, chunk: int) -> None:
    first = total // 10
    marks = [first, total]
    results = {}
    for mode in ("rss", "tracemalloc"):
        cmd = [sys.executable, "-m", "benchmarks.speed", "--memory-child", str(total),
               "--chunk", str(chunk), "--mode", mode]
        env = dict(os.environ)
        proc = subprocess.run(cmd, cwd=REPO_ROOT, env=env, capture_output=True, text=True,
                              check=True)
        results[mode] = json.loads(proc.stdout.strip().splitlines()[-1])
    rss = {m["fed"]: m for m in results["rss"]["marks"]}
    tr = {m["fed"]: m for m in results["tracemalloc"]["marks"]}
    rows = []
    for fed in [0, *marks]:
        r, t = rss[fed], tr[fed]
        rows.append([f"{fed / 1e6:g} M", f"{r['rss_mb']:.1f}", f"{r['peak_rss_mb']:.1f}",
                     f"{t['traced_mb']:.2f}", f"{t['traced_peak_mb']:.2f}"])
    d_rss = rss[total]["peak_rss_mb"] - rss[first]["peak_rss_mb"]
    d_tr = tr[total]["traced_mb"] - tr[first]["traced_mb"]
    print(f"### Memory: `update_many` over {total / 1e6:g} M samples in chunks of {chunk} "
          "(fresh child processes)\n")
    print(table(["samples fed", "RSS MB (VmRSS)", "peak RSS MB (VmHWM)",
                 "tracemalloc current MB",
                 "tracemalloc peak MB (since previous row)"], rows))
    print(f"\nGrowth from {first / 1e6:g} M to {total / 1e6:g} M samples: peak RSS "
          f"{d_rss:+.1f} MB, traced {d_tr:+.3f} MB. The row at 0 includes the interpreter, "
          f"numpy/scipy and the {chunk}-sample input block. Child run time "
          f"{results['rss']['seconds']:.1f} s (RSS run), "
          f"{results['tracemalloc']['seconds']:.1f} s (tracemalloc run); final state "
          f"{results['rss']['state']}, {results['rss']['evaluations']} evaluations.\n")


# ------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.speed", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true",
                        help="small sizes (a few seconds; CI checks that the script runs)")
    parser.add_argument("--reps", type=int, default=None, help="repetitions (default 7, 3)")
    parser.add_argument("--memory-child", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--chunk", type=int, default=100_000, help=argparse.SUPPRESS)
    parser.add_argument("--mode", default="rss", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.memory_child is not None:
        total = args.memory_child
        memory_child(total, args.chunk, [total // 10, total], args.mode)
        return 0

    reps = args.reps or (3 if args.quick else 7)
    print("## magsphere speed benchmark" + (" (--quick)" if args.quick else "") + "\n")
    print(machine_line() + "\n")
    warning = pinning_warning(_NUMPY_WAS_IMPORTED)
    if warning:
        print(warning + "\n")
    t0 = time.perf_counter()
    if args.quick:
        bench_per_sample(2_000, reps)
        bench_vectorised(20_000, 10, 2_000, reps)
        bench_memory(1_000_000, args.chunk)
    else:
        bench_per_sample(20_000, reps)
        bench_vectorised(20_000, 100, 20_000, reps)
        bench_memory(10_000_000, args.chunk)
    print(f"Total benchmark time {time.perf_counter() - t0:.1f} s.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
