"""Soak: hours of simulated driving at 50 Hz through a vehicle pipeline, as fast as possible.

A calibration figure-8, then repeated level drives with occasional disturbance
bursts and spikes, fed sample by sample (magnetometer and accelerometer) to the
same :class:`magsphere.vehicle.VehiclePipeline` the service uses, with
forgetting on; with ``--service``, as JSON frames through
:meth:`magsphere.service.Service.process` (decoding, stream pairing, sample
checks, sinks; no transport). Reported: samples/s, RSS at start and end (flat
memory), the drift of the accepted calibration (heading error of the calibration
in force on the calibration figure-8, every simulated hour), the error of the
headings published (on clean samples, and how many disturbed samples got a
heading more than 5 deg off), the samples the sample checks refused, exceptions
(expected none).

    python -m benchmarks.soak                    # 24 simulated hours
    python -m benchmarks.soak --hours 1          # shorter
    python -m benchmarks.soak --hours 24 --service
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from magsphere.online.config import EstimatorConfig  # noqa: E402
from magsphere.online.types import AccelSample, MagSample  # noqa: E402
from magsphere.transport import wire  # noqa: E402

from benchmarks._common import machine_line, table  # noqa: E402
from magsphere import sim  # noqa: E402
from magsphere.service import Frame, Service  # noqa: E402
from magsphere.service_config import ChecksSection, ServiceConfig, ServiceSection  # noqa: E402
from magsphere.vehicle import VehiclePipeline, VehicleSettings  # noqa: E402

RATE_HZ = 50.0
F_UT = 50.0
#: A published heading this far (deg) from the truth counts as wrong.
WRONG_DEG = 5.0
#: --no-checks: every sample check that can be turned off is off ([checks]).
CHECKS_OFF = ChecksSection(stuck_s=0.0, max_norm_ratio=1e100, clock_reset_s=1e-9,
                           field_tolerance=0.0)


class _Outs:
    """A sink keeping the headings of the current block by seq."""

    def __init__(self) -> None:
        self.by_seq: dict[int, float | None] = {}

    def heading(self, vehicle: str, out) -> None:
        self.by_seq[out.seq] = out.heading_deg

    def calibration(self, vehicle: str, cal) -> None:
        pass

    def status(self, vehicle: str, status: dict) -> None:
        pass


def rss_mb() -> float:
    """Resident set size of this process (MB), from /proc (Linux)."""
    try:
        with open("/proc/self/status", encoding="utf-8") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def soak(hours: float, seed: int = 0, out=sys.stdout, service: bool = False,
         checks: ChecksSection | None = None) -> dict:
    """Run the soak; returns the figures (also printed as a table).

    service: feed JSON frames through Service.process instead of the pipeline.
    """
    machine = machine_line()  # at start: the code that runs (the tree may change meanwhile)
    rng = np.random.default_rng(seed)
    dist = sim.Distortion.random(rng, F_UT, scale_spread=0.2, max_angle_deg=5.0)
    fig8 = sim.figure8(3000, rng, distortion=dist, noise_rel=0.005)
    hour = int(RATE_HZ * 3600)
    block = 6000  # 2 min of driving per generated block
    n_total = int(hours * hour)
    cfg = EstimatorConfig(forgetting_factor=0.9999)
    with tempfile.TemporaryDirectory(prefix="magsphere-soak-") as state:
        settings = VehicleSettings(
            vehicle="soak", state_dir=state, field_strength=F_UT, units="uT",
            convention="symmetric", estimator=cfg, use_gyro=False, declination_deg=None,
            pair_max_gap_s=0.2, checks=checks or ChecksSection())
        sink = _Outs()
        if service:
            svc = Service(ServiceConfig(
                service=ServiceSection(vehicle="soak", state_dir=state, field_strength=F_UT,
                                       units="uT", reorder_window_s=0.0),
                estimator=cfg, checks=checks or ChecksSection()), sinks=[sink])
            p = svc.vehicle("soak")
        else:
            svc = None
            p = VehiclePipeline(settings)
        seq = 0
        t = 0.0
        # published headings: error on clean samples (sum of squares, n, max), and
        # disturbed samples answered more than WRONG_DEG off
        acc = {"sq": 0.0, "n": 0, "max": 0.0, "wrong_disturbed": 0, "disturbed_answered": 0,
               "answered": 0, "clean_missing": 0}

        def feed(rec: sim.Recording, score: bool = True) -> None:
            nonlocal seq, t
            sink.by_seq.clear()
            seq0 = seq
            for i in range(len(rec)):
                a = AccelSample(t, seq, rec.accel[i])
                m = MagSample(t, seq, rec.raw[i])
                if svc is not None:
                    svc.process(Frame("accel", "soak", wire.accel_to_json(a),
                                      wire.ENCODING_JSON))
                    svc.process(Frame("mag", "soak", wire.mag_to_json(m), wire.ENCODING_JSON))
                else:
                    p.on_accel(a)
                    o = p.on_mag(m)
                    if o is not None:
                        sink.by_seq[o.seq] = o.heading_deg
                seq += 1
                t += 1.0 / RATE_HZ
            if svc is not None:
                svc.periodic()
            p.persist_if_due()
            if not score:
                return
            idx = np.arange(len(rec))
            h = np.array([sink.by_seq.get(seq0 + i, np.nan) for i in idx], dtype=float)
            answered = np.isfinite(h)
            acc["answered"] += int(answered.sum())
            err = np.abs((h - rec.yaw_deg + 180.0) % 360.0 - 180.0)
            clean = answered & ~rec.disturbed
            acc["clean_missing"] += int(np.count_nonzero(~answered & ~rec.disturbed))
            if clean.any():
                acc["sq"] += float(np.sum(err[clean] ** 2))
                acc["n"] += int(clean.sum())
                acc["max"] = max(acc["max"], float(err[clean].max()))
            dist = answered & rec.disturbed
            acc["disturbed_answered"] += int(dist.sum())
            acc["wrong_disturbed"] += int(np.count_nonzero(err[dist] > WRONG_DEG))

        feed(fig8, score=False)
        cal0 = p.estimator.calibration
        err0 = sim.heading_error_deg(cal0.offset, cal0.matrix, fig8).rms_deg
        rss0 = rss_mb()
        t0 = time.perf_counter()
        rows = []
        errors = 0
        done = 0
        next_report = hour
        while done < n_total:
            n = min(block, n_total - done)
            drive = sim.level_drive(n, rng, turns=max(1, n // 1500), distortion=dist,
                                    noise_rel=0.005)
            if rng.uniform() < 0.2:
                drive = sim.add_burst(drive, float(rng.uniform(0, drive.t_s[-1] - 5.0)), 5.0,
                                      rel=0.3, rng=rng)
            drive = sim.add_spikes(drive, rng, rate=0.001)
            try:
                feed(drive)
            except Exception as exc:  # counted: the soak must show none
                errors += 1
                out.write(f"exception: {exc!r}\n")
            done += n
            if done >= next_report or done >= n_total:
                cal = p.estimator.calibration
                err = sim.heading_error_deg(cal.offset, cal.matrix, fig8).rms_deg
                rows.append([f"{done / hour:.2f}", f"{rss_mb():.1f}", f"{err:.3f}",
                             p.estimator.status.acceptances, p.estimator.status.outliers,
                             p.estimator.status.disturbed])
                next_report += hour
        dt = time.perf_counter() - t0
        rss1 = rss_mb()
    out.write(f"started {machine}\n\n")
    out.write(f"Soak: {hours:g} simulated hours at {RATE_HZ:g} Hz ({n_total} samples) after a "
              f"3000-sample figure-8; forgetting 0.9999; bursts and spikes; through "
              f"{'Service.process (JSON frames)' if service else 'VehiclePipeline'}"
              f"{'; sample checks off' if checks is CHECKS_OFF else ''}.\n\n")
    out.write(table(["hours", "RSS MB", "heading err of cal deg (figure-8 truth)",
                     "acceptances", "outliers", "disturbed"], rows) + "\n\n")
    figures = {
        "path": "Service.process (JSON frames)" if service else "VehiclePipeline",
        "samples": n_total, "seconds": dt, "samples_per_s": n_total / dt if dt > 0 else 0.0,
        "rss_start_mb": rss0, "rss_end_mb": rss1, "err_start_deg": err0,
        "err_end_deg": float(rows[-1][2]) if rows else err0,
        "err_max_deg": max((float(r[2]) for r in rows), default=err0),
        "exceptions": errors,
        "headings_published": acc["answered"],
        "no_heading": n_total - acc["answered"],
        "undisturbed_without_heading": acc["clean_missing"],
        "published_clean_rms_deg": (acc["sq"] / acc["n"]) ** 0.5 if acc["n"] else float("nan"),
        "published_clean_max_deg": acc["max"],
        "disturbed_answered": acc["disturbed_answered"],
        f"disturbed_answered_over_{WRONG_DEG:g}_deg": acc["wrong_disturbed"],
        "refused_by_checks": {k: v for k, v in p.faults.items() if v},
    }
    if svc is not None:
        st = svc.status()
        figures["service_dropped"] = st["dropped"]
        figures["service_used_frames"] = st["used"]
    out.write(table(["figure", "value"], [[k, f"{v:.3f}" if isinstance(v, float) else v]
                                          for k, v in figures.items()]) + "\n")
    return figures


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hours", type=float, default=24.0)
    ap.add_argument("--quick", action="store_true", help="0.1 simulated hours")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--service", action="store_true",
                    help="JSON frames through Service.process (default: VehiclePipeline)")
    ap.add_argument("--no-checks", action="store_true",
                    help="the sample checks that can be turned off, off ([checks])")
    a = ap.parse_args(argv)
    soak(0.1 if a.quick else a.hours, a.seed, service=a.service,
         checks=CHECKS_OFF if a.no_checks else None)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
