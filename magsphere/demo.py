"""``magsphere demo``: the main job end to end, no router, no hardware.

It starts the service (``magsphere run``, a Zenoh peer listening on loopback
tcp/127.0.0.1:7447, state in a temporary folder) in a child process, then
publishes a simulated vehicle to it (``magsphere simulate``: a figure-8
calibration motion, then a level drive, through a random soft and hard iron)
and prints the heading error the service's published headings have against the
simulator's truth as the calibration converges. It stops by itself (or on
Ctrl-C) and stops the service. ``--offline`` runs the estimator in-process
instead, printing the heading error of the calibration in force.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from magsphere import sim
from magsphere.online import EstimatorState, OnlineCalibrator

FIELD_UT = 50.0


def _line(n: int, t_s: float, est: OnlineCalibrator, rec: sim.Recording) -> str:
    cal = est.calibration
    if cal is None:
        err = unc = "-"
        model = "-"
    else:
        he = sim.heading_error_deg(cal.offset, cal.matrix, rec)
        err = f"{he.rms_deg:6.2f}"
        unc = "-" if cal.heading_uncertainty_deg is None else f"{cal.heading_uncertainty_deg:6.2f}"
        model = cal.model.value
    return (f"{n:7d} {t_s:8.1f} {est.state.value:>11} {model:>9} {err:>9} {unc:>9}"
            f"  {est.message}")


def run(samples_fig8: int, samples_drive: int, every: int, seed: int, out=sys.stdout) -> int:
    """Run the demo; returns 0 when a calibration is in force at the end, else 3."""
    rng = np.random.default_rng(seed)
    dist = sim.Distortion.random(rng, FIELD_UT, scale_spread=0.2, max_angle_deg=5.0)
    fig8 = sim.figure8(samples_fig8, rng, distortion=dist, noise_rel=0.005)
    drive = sim.level_drive(samples_drive, rng, turns=max(1, samples_drive // 600),
                            distortion=dist, noise_rel=0.005)
    rec = sim.concat(fig8, drive)
    est = OnlineCalibrator(field_strength=FIELD_UT)
    out.write(f"simulated vehicle: figure-8 ({samples_fig8} samples) then level drive "
              f"({samples_drive} samples) at {rec.rate_hz:g} Hz, |B| = {FIELD_UT:g} uT\n")
    out.write(f"{'samples':>7} {'t_s':>8} {'state':>11} {'model':>9} {'err_deg':>9} "
              f"{'1sig_deg':>9}  message\n")
    try:
        for i in range(len(rec)):
            est.update(rec.raw[i], rec.accel[i])
            if (i + 1) % every == 0:
                out.write(_line(i + 1, float(rec.t_s[i]), est, rec) + "\n")
        est.finish()
    except KeyboardInterrupt:
        out.write("interrupted\n")
    out.write(_line(len(rec), float(rec.t_s[-1]), est, rec) + "\n")
    s = est.status
    out.write(f"received {s.samples_received}, used {s.samples_used}, outliers {s.outliers}, "
              f"disturbed {s.disturbed}\n")
    cal = est.calibration
    if cal is not None:
        he = sim.heading_error_deg(cal.offset, cal.matrix, rec)
        out.write(f"final: {cal.model.value} calibration, heading error RMS {he.rms_deg:.2f} deg, "
                  f"max {he.max_deg:.2f} deg (truth from the simulator)\n")
    return 0 if est.state is EstimatorState.ACCEPTED else 3


def run_end_to_end(endpoint: str, samples: int, speed: float, seed: int,
                   out=sys.stdout) -> int:
    """Service in a child process + simulated vehicle over Zenoh on loopback."""
    import signal
    import subprocess
    import tempfile

    from magsphere import simulate

    with tempfile.TemporaryDirectory(prefix="magsphere-demo-") as state:
        cmd = [sys.executable, "-m", "magsphere", "run", "--vehicle", "demo", "--listen",
               endpoint, "--state-dir", state, "--field-strength", str(FIELD_UT),
               "--log-level", "WARNING"]
        out.write(f"service: {' '.join(cmd[1:])}\n")
        child = subprocess.Popen(cmd)
        try:
            args = argparse.Namespace(
                vehicle="demo", vehicles=1, connect=[endpoint], listen=None,
                scenario="figure8+level", samples=samples, rate_hz=50.0, speed=speed,
                encoding="json", gyro=False, seed=seed, noise=0.005, watch=True, wait_s=15.0,
                can_log=None)
            out.write(f"simulated vehicle: figure-8 then level drive, {samples} samples at "
                      f"50 Hz, played at {speed:g}x\n")
            code = simulate.main(args)
        except KeyboardInterrupt:
            code = 130
        finally:
            child.send_signal(signal.SIGTERM)
            try:
                child.wait(timeout=10)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
        out.write(f"service stopped (exit {child.returncode})\n")
        return code


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``demo`` on the CLI's subparsers."""
    p = sub.add_parser(
        "demo", help="service + simulated vehicle over Zenoh on loopback (no hardware)",
        description=__doc__.split("\n\n")[1].replace("\n", " "),
    )
    p.add_argument("--endpoint", default="tcp/127.0.0.1:7447",
                   help="loopback endpoint the service listens on")
    p.add_argument("--samples", type=int, default=4500, metavar="N")
    p.add_argument("--speed", type=float, default=10.0, help="times real time (default 10)")
    p.add_argument("--offline", action="store_true",
                   help="run the estimator in-process (no Zenoh, no service)")
    p.add_argument("--every", type=int, default=250, metavar="N",
                   help="--offline: print a line every N samples (default 250 = 5 s)")
    p.add_argument("--seed", type=int, default=1)

    def handler(a: argparse.Namespace) -> int:
        if a.offline:
            first = max(a.samples // 3, 1)
            return run(first, a.samples - first, max(1, a.every), a.seed)
        return run_end_to_end(a.endpoint, a.samples, a.speed, a.seed)

    p.set_defaults(handler=handler)


__all__ = ["add_parser", "run"]
