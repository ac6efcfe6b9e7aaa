"""magsphere's batch reference fit: :func:`online.batch.fit_batch`.

Li & Griffiths' ellipsoid-specific algebraic fit followed by Levenberg-Marquardt
on the geometric residual ``|W (m - b)| - 1`` (W symmetric), turned into a
calibration with :func:`online.extraction.calibration_from_ellipsoid` (symmetric
convention, field strength F).
"""

from __future__ import annotations

import numpy as np
from magsphere.online.batch import fit_batch
from magsphere.online.extraction import calibration_from_ellipsoid
from magsphere.online.types import CalibrationError, FitQuality

from . import CalibrationFailed, as_points

_Q = FitQuality(0, 0.0, 0.0, 0.0, True)


def calibrate(raw: np.ndarray, accel: np.ndarray | None, field_strength: float,
              **_options: object) -> tuple[np.ndarray, np.ndarray]:
    """fit_batch on all samples."""
    pts = as_points(raw, 10, "magsphere batch")
    try:
        cal = calibration_from_ellipsoid(fit_batch(pts), _Q, field_strength=field_strength)
    except (CalibrationError, np.linalg.LinAlgError) as exc:
        raise CalibrationFailed(f"fit_batch: {exc}") from exc
    return np.array(cal.offset), np.array(cal.matrix)
