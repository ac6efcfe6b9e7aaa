"""``magsphere demo``: a simulated vehicle through the online estimator, no hardware.

A vehicle with a distorted magnetometer (the seed paper's error model with a
random soft and hard iron) is driven through a figure-8 calibration motion and
then a level drive; every sample goes through :class:`OnlineCalibrator` one by
one, as the service would feed it. Every ``--every`` samples a line shows the
state, the model and the heading error the calibration in force leaves (the
simulator knows the truth), next to the estimator's own 1-sigma uncertainty.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from magsphere import simulation as sim
from online import EstimatorState, OnlineCalibrator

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


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``demo`` on the CLI's subparsers."""
    p = sub.add_parser(
        "demo", help="a simulated vehicle through the online estimator (no hardware)",
        description=__doc__.split("\n\n")[1].replace("\n", " "),
    )
    p.add_argument("--figure8-samples", type=int, default=1500, metavar="N")
    p.add_argument("--drive-samples", type=int, default=3000, metavar="N")
    p.add_argument("--every", type=int, default=250, metavar="N",
                   help="print a line every N samples (default 250 = 5 s)")
    p.add_argument("--seed", type=int, default=1)
    p.set_defaults(handler=lambda a: run(a.figure8_samples, a.drive_samples,
                                         max(1, a.every), a.seed))


__all__ = ["add_parser", "run"]
