"""Calibration poisoning (issue 16, item 9): what a second publisher on the raw key
does to the genuine heading, with and without the operator confirmation.

Per seed: a genuine calibration is persisted (4000-sample tumble: past
``confirm_after_samples``), a vehicle
pipeline warm-starts from it, 1000 genuine tumble samples go through it
("before"), then the poisoner's 3000-sample tumble with the offset shifted by
``SHIFT_REL`` F (the sensor silent), then 1000 genuine samples again ("after").
Rows: ``[persistence] confirm_move_above_deg`` 5 (the default) and 0 (no
confirmation: the behaviour before). Figures: the RMS heading error of the
published genuine headings against the simulated yaw (no rotation removed), how
many were published (the field check withholds those whose |corrected| is off
F), the held move's heading change, and whether the state file moved.

Second table: legitimate cold starts must not be held for long. Per seed a
pipeline with an empty state folder takes 3000 samples each of a level drive, a
figure-8 and a tumble (one distortion), persisting as the service does (every
100 samples); counted: the moves held, the longest hold (samples), and the
drives that end with a move still held. Rows: the default rules, and a fixed
threshold only (``confirm_sigmas = 0``, ``confirm_after_samples = 0``).

Run from the repository root: ``python -m benchmarks.poison [--quick]``. A
benchmark, not a test: nothing is asserted (tests/test_poison.py asserts the
behaviour).
"""

from __future__ import annotations

import os
import sys

_NUMPY_WAS_IMPORTED = "numpy" in sys.modules
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core, honestly: set before numpy is imported

import argparse  # noqa: E402
import logging  # noqa: E402
import tempfile  # noqa: E402

import numpy as np  # noqa: E402
from magsphere.online import OnlineCalibrator  # noqa: E402
from magsphere.online.config import EstimatorConfig  # noqa: E402
from magsphere.online.types import AccelSample, MagSample  # noqa: E402

from benchmarks._common import machine_line, median, pinning_warning, table  # noqa: E402
from magsphere import sim  # noqa: E402
from magsphere.persistence import load_calibration, save_calibration  # noqa: E402
from magsphere.service_config import PersistenceSection  # noqa: E402
from magsphere.vehicle import VehiclePipeline, VehicleSettings  # noqa: E402

F_UT = 50.0
#: The poisoner's offset shift, in units of F (along x).
SHIFT_REL = 0.3


def _feed(p: VehiclePipeline, rec, t0: float, seq0: int) -> list:
    outs = []
    for i in range(len(rec)):
        t = t0 + float(rec.t_s[i])
        p.on_accel(AccelSample(t, seq0 + i, rec.accel[i]))
        outs.append(p.on_mag(MagSample(t, seq0 + i, rec.raw[i])))
    return outs


def _rms(outs, rec) -> tuple[float, int]:
    err = [((o.heading_deg - y + 180.0) % 360.0) - 180.0
           for o, y in zip(outs, rec.yaw_deg, strict=True) if o.heading_deg is not None]
    return (float(np.sqrt(np.mean(np.square(err)))) if err else float("nan")), len(err)


def run_seed(seed: int, threshold_deg: float) -> dict:
    rng = np.random.default_rng(seed)
    dist = sim.Distortion.random(rng, F_UT)
    fit = sim.tumble(4000, rng, distortion=dist)
    est = OnlineCalibrator(field_strength=F_UT)
    est.update_many(fit.raw, fit.accel)
    est.finish()
    with tempfile.TemporaryDirectory() as d:
        save_calibration(os.path.join(d, "v1.calibration.json"), est.calibration)
        p = VehiclePipeline(VehicleSettings(
            vehicle="v1", state_dir=d, field_strength=F_UT, units="uT", convention="symmetric",
            estimator=EstimatorConfig(), use_gyro=False, declination_deg=None, pair_max_gap_s=0.2,
            persistence=PersistenceSection(confirm_move_above_deg=threshold_deg)))
        before = sim.tumble(1000, rng, distortion=dist)
        rms0, n0 = _rms(_feed(p, before, 50.0, 0), before)
        bad = sim.Distortion(dist.k, dist.offset + np.array([SHIFT_REL * F_UT, 0.0, 0.0]))
        _feed(p, sim.tumble(3000, rng, distortion=bad), 100.0, 2000)
        st = p.status()
        after = sim.tumble(1000, rng, distortion=dist)
        rms1, n1 = _rms(_feed(p, after, 200.0, 10_000), after)
        p.persist_if_due()
        stored = load_calibration(p.state_path)
        moved = float(np.linalg.norm(stored.offset - est.calibration.offset)) / F_UT
    pending = st["confirmation"]["pending_move"]
    return {"rms0": rms0, "n0": n0, "rms1": rms1, "n1": n1,
            "held_deg": None if pending is None else pending["heading_change_deg"],
            "file_moved_pct": 100.0 * moved}


def cold_start_drive(seed: int, pers: PersistenceSection) -> dict:
    rng = np.random.default_rng(seed)
    dist = sim.Distortion.random(rng, F_UT)
    held_for, longest, t0, seq = 0, 0, 0.0, 0
    with tempfile.TemporaryDirectory() as d:
        p = VehiclePipeline(VehicleSettings(
            vehicle="v1", state_dir=d, field_strength=F_UT, units="uT", convention="symmetric",
            estimator=EstimatorConfig(), use_gyro=False, declination_deg=None, pair_max_gap_s=0.2,
            persistence=pers))
        for rec in (sim.level_drive(3000, rng, distortion=dist),
                    sim.figure8(3000, rng, distortion=dist),
                    sim.tumble(3000, rng, distortion=dist)):
            for i in range(0, len(rec), 100):
                part = rec.subset(np.arange(i, min(len(rec), i + 100)))
                _feed(p, part, t0 + i / rec.rate_hz, seq + i)
                p.persist_if_due()
                held_for = held_for + len(part) if p.guard.pending is not None else 0
                longest = max(longest, held_for)
            t0 += len(rec) / rec.rate_hz + 1.0
            seq += len(rec)
        return {"held": p.guard.held, "longest": longest, "stuck": p.guard.pending is not None}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 seeds (CI)")
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--drives", type=int, default=20, help="seeds of the cold-start table")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)  # the held-move warnings are expected here
    seeds = range(2 if args.quick else args.seeds)
    print("### magsphere calibration poisoning benchmark\n")
    print(machine_line() + "\n")
    warn = pinning_warning(_NUMPY_WAS_IMPORTED)
    if warn:
        print(warn + "\n")
    rows = []
    for thr in (5.0, 0.0):
        res = [run_seed(s, thr) for s in seeds]
        held = [r["held_deg"] for r in res if r["held_deg"] is not None]
        rows.append([f"{thr:g}", len(res),
                     f"{median([r['rms0'] for r in res]):.2f}",
                     f"{median([r['rms1'] for r in res]):.2f}",
                     f"{max(r['rms1'] for r in res):.2f}",
                     f"{median([r['n1'] for r in res]):.0f} / 1000",
                     f"{len(held)} ({median(held):.1f})" if held else "0",
                     f"{median([r['file_moved_pct'] for r in res]):.1f}"])
    print(table(["confirm_move_above_deg", "seeds", "genuine RMS before (deg, median)",
                 "genuine RMS after (median)", "after (max)", "published after (median)",
                 "held (median heading change deg)", "state file moved (% of F, median)"],
                rows))
    print("\n#### Cold-start drives (level, figure-8, tumble; 3000 samples each)\n")
    rows = []
    for name, pers in (("default", PersistenceSection()),
                       ("fixed threshold only", PersistenceSection(
                           confirm_sigmas=0.0, confirm_after_samples=0))):
        res = [cold_start_drive(20 + s, pers) for s in range(2 if args.quick else args.drives)]
        rows.append([name, len(res), sum(r["held"] for r in res),
                     sum(r["held"] > 0 for r in res), max(r["longest"] for r in res),
                     sum(r["stuck"] for r in res)])
    print(table(["rules", "drives", "moves held", "drives with a hold",
                 "longest hold (samples)", "drives ending held"], rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
