"""Cost of the per-sample output on the service path (in process, no transport).

One ``VehiclePipeline`` per row, warm-started on a calibration of the simulated
vehicle (the accepted state, where the service spends its life), fed a figure-8
drive sample by sample (``on_accel``/``on_gyro``/``on_mag``, the path the service's
processing thread takes once the streams are aligned), estimator inline. Rows:
``output.per_sample = false`` (the calibration's constant sigma: the path before
the output stage), per-sample without a gyro, per-sample with the gyro stream.
Prints µs per raw sample (median of the repetitions), the ratio against the first
row and what it leaves of one core at 1 kHz per vehicle. Nothing is asserted.

Run from the repository root: ``python -m benchmarks.output_cost [--quick]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

_NUMPY_WAS_IMPORTED = "numpy" in sys.modules
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy is imported

import numpy as np  # noqa: E402
from magsphere.online import OnlineCalibrator  # noqa: E402
from magsphere.online.config import EstimatorConfig  # noqa: E402
from magsphere.online.types import AccelSample, GyroSample, MagSample  # noqa: E402

from benchmarks._common import machine_line, median, pinning_warning, table  # noqa: E402
from magsphere import sim  # noqa: E402
from magsphere.vehicle import VehiclePipeline, VehicleSettings  # noqa: E402

F = 50.0


def _pipeline(cal, *, per_sample: bool, gyro: bool) -> VehiclePipeline:
    p = VehiclePipeline(VehicleSettings(
        vehicle="bench", state_dir=None, field_strength=F, units="uT", convention="symmetric",
        estimator=EstimatorConfig(), use_gyro=gyro, declination_deg=None,
        pair_max_gap_s=0.2, per_sample=per_sample))
    p.estimator = OnlineCalibrator(field_strength=F, initial=cal)
    return p


def _run(cal, rec, rate, *, per_sample: bool, gyro: bool) -> float:
    """Seconds per raw sample over the drive."""
    p = _pipeline(cal, per_sample=per_sample, gyro=gyro)
    acc = [AccelSample(float(t), i, a) for i, (t, a) in enumerate(zip(rec.t_s, rec.accel,
                                                                     strict=True))]
    mag = [MagSample(float(t), i, m) for i, (t, m) in enumerate(zip(rec.t_s, rec.raw,
                                                                   strict=True))]
    gyr = [GyroSample(float(t), i, g) for i, (t, g) in enumerate(zip(rec.t_s, rate,
                                                                    strict=True))]
    t0 = time.perf_counter()
    for i in range(len(mag)):
        p.on_accel(acc[i])
        if gyro:
            p.on_gyro(gyr[i])
        p.on_mag(mag[i])
    return (time.perf_counter() - t0) / len(mag)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs (CI)")
    args = ap.parse_args(argv)
    n, reps = (1000, 3) if args.quick else (5000, 5)
    rng = np.random.default_rng(12)
    dist = sim.Distortion.random(rng, F)
    fit = sim.tumble(3000, rng, distortion=dist, noise_rel=0.005)
    est = OnlineCalibrator(field_strength=F)
    est.update_many(fit.raw, fit.accel)
    est.finish()
    cal = est.calibration
    rec = sim.figure8(n, rng, distortion=dist, noise_rel=0.005)
    rate = sim.gyro_signal(rec, np.random.default_rng(13)).rate
    rows = (("output.per_sample = false (constant sigma, no flag)", False, False),
            ("per-sample output, accelerometer", True, False),
            ("per-sample output, accelerometer + gyro", True, True))
    times: dict[str, list[float]] = {name: [] for name, _, _ in rows}
    for _ in range(reps):  # interleaved, so a change of machine load hits every row
        for name, per_sample, gyro in rows:
            times[name].append(_run(cal, rec, rate, per_sample=per_sample, gyro=gyro))
    base = median(times[rows[0][0]])
    out = []
    for name, _, _ in rows:
        t = median(times[name])
        out.append([name, f"{t * 1e6:.1f}", f"{t / base:.2f}", f"{t * 1000 * 100:.0f} %"])
    print("## Per-sample output cost on the service path (benchmarks.output_cost"
          f"{' --quick' if args.quick else ''})\n")
    print(machine_line())
    warn = pinning_warning(_NUMPY_WAS_IMPORTED)
    if warn:
        print(f"\n{warn}")
    print(f"\n{n} samples of a figure-8, warm start, median of {reps} interleaved runs\n")
    print(table(["path", "µs / raw sample", "ratio", "one core at 1 kHz"], out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
