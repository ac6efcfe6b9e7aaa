"""Sphere fit: hard-iron offset only, the common baseline.

The linear (Kasa) least-squares sphere ``|m|^2 = 2 m . c + (r^2 - |c|^2)``, as in
NXP's 4-element solver, PX4's and ArduPilot's first step and most hobby code. We
call :func:`online.batch.fit_sphere` (the project's implementation of it). The
compensation matrix is the scalar ``F / r``: soft iron is not modelled, so every
scale-factor and non-orthogonality error of the sensor stays in the heading.
"""

from __future__ import annotations

import numpy as np
from magsphere.online.batch import fit_sphere
from magsphere.online.types import CalibrationError

from . import CalibrationFailed, as_points


def calibrate(raw: np.ndarray, accel: np.ndarray | None, field_strength: float,
              **_options: object) -> tuple[np.ndarray, np.ndarray]:
    """Offset from the sphere fit; matrix ``F / r * I``."""
    pts = as_points(raw, 4, "sphere fit")
    try:
        e = fit_sphere(pts)
    except CalibrationError as exc:
        raise CalibrationFailed(str(exc)) from exc
    r = float(e.semi_axes[0])
    return np.array(e.center), np.eye(3) * (field_strength / r)
