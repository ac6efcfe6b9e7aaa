"""Cost of the Rerun view: per-sample streaming with and without ``EstimatorView``.

A 1 kHz recording (tumble, then a level drive; t steps of 1 ms) goes through
``OnlineCalibrator.update`` one sample at a time, as the service and ``replay``
do: after every sample the corrected field and the tilt-compensated heading are
computed with the calibration in force. The same loop runs

1. without a view (the estimator alone),
2. with an ``EstimatorView`` saving to an ``.rrd`` file (default settings:
   ellipsoid at most 5 Hz of sample time, every 10th point), ``close()`` included,
3. the same with ``point_decimation=1`` (every point: the worst case).

The cases are interleaved in the same run (order rotated per repetition); the
table gives median samples/s, the median of the per-repetition slowdown factors,
the view's cost per sample and the file size per 10 000 samples. numpy/BLAS are
pinned to one thread. Nothing is asserted: this is a benchmark, not a test.
The target is that the service keeps up at 1 kHz with the view on, i.e. at
least 1000 samples/s with a view.

Run from the repository root: ``python -m benchmarks.viz [--quick]``.
"""

from __future__ import annotations

import os
import sys

_NUMPY_WAS_IMPORTED = "numpy" in sys.modules
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core, honestly: set before numpy is imported

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from magsphere.online import OnlineCalibrator  # noqa: E402
from magsphere.online.heading import magnetic_heading_deg_scalar  # noqa: E402

from benchmarks._common import (  # noqa: E402
    machine_line,
    median,
    per_rep_ratio,
    pinning_warning,
    table,
)
from magsphere import sim  # noqa: E402

F_UT = 50.0
RATE_HZ = 1000.0


def recording(n: int, seed: int = 1) -> sim.Recording:
    """n samples at 1 kHz: a tumble, then a level drive, one random distortion."""
    rng = np.random.default_rng(seed)
    dist = sim.Distortion.random(rng, F_UT)
    n_tumble = n // 2
    tumble = sim.tumble(n_tumble, rng, distortion=dist, noise_rel=0.005, rate_hz=RATE_HZ)
    drive = sim.level_drive(n - n_tumble, rng, turns=max(1.0, (n - n_tumble) / 2000.0),
                            max_tilt_deg=5.0, distortion=dist, noise_rel=0.005,
                            rate_hz=RATE_HZ)
    return sim.concat(tumble, drive)


def stream(t_all: list, raw_all: list, acc_all: list, view) -> OnlineCalibrator:
    """The per-sample loop of the service / replay; ``view`` None: no Rerun."""
    est = OnlineCalibrator(field_strength=F_UT)
    cal_seen = None
    off = mat = None
    for i, (x, y, z) in enumerate(raw_all):
        a = acc_all[i]
        est.update((x, y, z), a)
        cal = est.calibration
        corrected = heading = None
        if cal is not None:
            if cal is not cal_seen:
                cal_seen, off, mat = cal, cal.offset.tolist(), cal.body_matrix.tolist()
            dx, dy, dz = x - off[0], y - off[1], z - off[2]
            cx = mat[0][0] * dx + mat[0][1] * dy + mat[0][2] * dz
            cy = mat[1][0] * dx + mat[1][1] * dy + mat[1][2] * dz
            cz = mat[2][0] * dx + mat[2][1] * dy + mat[2][2] * dz
            heading = magnetic_heading_deg_scalar(cx, cy, cz, *a)
            corrected = (cx, cy, cz)
        if view is not None:
            used = view.gate(est, (x, y, z))
            view.log_sample(i, t_all[i], (x, y, z), used, corrected, heading_deg=heading)
            view.log_state(i, t_all[i], est)
    est.finish()
    if view is not None:
        view.log_state(len(raw_all) - 1, t_all[-1], est, force=True)
        view.close()
    return est


def service_rows(rec: sim.Recording, reps: int) -> None:
    """The service's own pipeline (decode-free: typed frames) with and without the
    Rerun sink saving to a file, at 1 kHz sample time."""
    import dataclasses

    from magsphere.online.types import AccelSample, MagSample

    from magsphere.service import Frame, Service
    from magsphere.service_config import ServiceConfig, ServiceSection, VizSection
    from magsphere.viz_sink import RerunSink

    frames = []
    for i in range(len(rec)):
        t = float(rec.t_s[i])
        frames.append(Frame("accel", "bench", AccelSample(t, i, rec.accel[i])))
        frames.append(Frame("mag", "bench", MagSample(t, i, rec.raw[i])))
    tmp = Path(tempfile.mkdtemp(prefix="magsphere_viz_service_"))
    times: dict[str, list[float]] = {"service": [], "service + Rerun sink": []}
    for rep in range(reps):
        for name in (list(times) if rep % 2 == 0 else list(times)[::-1]):
            cfg = dataclasses.replace(
                ServiceConfig(), service=ServiceSection(vehicle="bench", state_dir="",
                                                        field_strength=50.0),
                viz=VizSection(save=str(tmp / f"s{rep}.rrd")))
            svc = Service(cfg)
            sink = None
            if name != "service":
                sink = RerunSink(svc, cfg.viz.settings())
                svc.sinks.append(sink)
            t0 = time.perf_counter()
            for f in frames:
                svc.process(f)
            if sink is not None:
                sink.close()
            times[name].append(time.perf_counter() - t0)
    for f in tmp.iterdir():
        f.unlink()
    tmp.rmdir()
    n = len(rec)
    rows = []
    for name, ts in times.items():
        rate = [n / t for t in ts]
        rows.append([name, f"{median(rate):,.0f}", f"{min(rate):,.0f}",
                     "yes" if min(rate) >= RATE_HZ else "NO"])
    print(f"### The service pipeline ({n} magnetometer + {n} accelerometer frames, "
          f"{reps} interleaved repetitions)\n")
    print(table(["pipeline", "magnetometer samples/s (median)", "min",
                 "keeps up at 1 kHz"], rows))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer samples and repetitions")
    args = ap.parse_args(argv)
    n, reps = (20_000, 3) if args.quick else (100_000, 5)

    t_start = time.perf_counter()
    print("### magsphere Rerun view benchmark\n")
    print(machine_line())
    warn = pinning_warning(_NUMPY_WAS_IMPORTED)
    if warn:
        print(warn)
    print()

    from magsphere.viz.rerun_view import EstimatorView, VizSettings  # rerun import: not timed

    rec = recording(n)
    t_all, raw_all, acc_all = rec.t_s.tolist(), rec.raw.tolist(), rec.accel.tolist()
    tmp = Path(tempfile.mkdtemp(prefix="magsphere_viz_bench_"))
    cases = {
        "none": None,
        "viz": {},
        "viz_every_point": {"point_decimation": 1},
    }
    times: dict[str, list[float]] = {k: [] for k in cases}
    sizes: dict[str, list[int]] = {k: [] for k in cases}
    states = {}
    names = list(cases)
    for rep in range(reps):
        shift = rep % len(names)
        for name in names[shift:] + names[:shift]:
            kw = cases[name]
            path = tmp / f"{name}_{rep}.rrd"
            t0 = time.perf_counter()
            view = None
            if kw is not None:
                view = EstimatorView(recording_id=f"bench-{name}-{rep}",
                                     settings=VizSettings(save=str(path), **kw))
            est = stream(t_all, raw_all, acc_all, view)
            times[name].append(time.perf_counter() - t0)
            if kw is not None:
                sizes[name].append(path.stat().st_size)
                path.unlink()
            states[name] = (est.state.value, est.n_evaluations)
    tmp.rmdir()

    base = times["none"]
    labels = {
        "none": "estimator alone (update + correct + heading per sample)",
        "viz": "+ EstimatorView, save .rrd (defaults: ellipsoid <= 5 Hz, every 10th point)",
        "viz_every_point": "+ EstimatorView, save .rrd, point_decimation=1 (every point)",
    }
    rows = []
    for name, label in labels.items():
        rate = [n / t for t in times[name]]
        slow = median(per_rep_ratio(times[name], base))
        extra_us = median([(t - b) / n * 1e6 for t, b in zip(times[name], base, strict=True)])
        size = f"{median(sizes[name]) / 1024 * 10_000 / n:.0f}" if sizes[name] else "-"
        keeps_up = "yes" if min(rate) >= RATE_HZ else "NO"
        rows.append([label, f"{median(rate):,.0f}", f"{min(rate):,.0f}–{max(rate):,.0f}",
                     f"{slow:.2f}" if name != "none" else "1",
                     f"{extra_us:.1f}" if name != "none" else "-", size, keeps_up])
    print(f"### Per-sample streaming, {n} samples at 1 kHz sample time "
          f"({n / RATE_HZ:.0f} s of data), {reps} interleaved repetitions\n")
    print(table(["loop", "samples/s (median)", "min–max", "slowdown (median of per-rep "
                 "ratios)", "view cost µs/sample", "file KiB per 10k samples",
                 "keeps up at 1 kHz (min rate >= 1000/s)"], rows))
    st = states["none"]
    print(f"\nEnd state: {st[0]}, {st[1]} evaluations (the same in every case: the view "
          "only reads the estimator).")
    print(f"Target: >= {RATE_HZ:.0f} samples/s with the view; the table gives the slowdown.")
    print()
    service_rows(rec, reps)
    print(f"\nTotal benchmark time {time.perf_counter() - t_start:.1f} s.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
