"""The PyPI package ``magcal`` (1.0.1), called through its own API.

``magcal.MagnetometerCalibrator`` (``magcal/core.py``) collects samples into
``raw_data`` and ``calibrate(method="ellipsoid")`` fits them (it refuses fewer
than 500 samples). Its ellipsoid fit (``ellipsoid_fit``) takes the **sample
mean** as the hard-iron offset and fits ``x^T A x = 1`` to the mean-centred data
by linear least squares (no linear terms), then
``transform_matrix = V sqrt(|eig(A)|) V^T``; ``apply_calibration`` gives
``transform_matrix @ (m - center)``, of magnitude about 1. We set ``raw_data``,
call ``calibrate`` (its console report is swallowed) and scale the transform by
F. Nothing is re-implemented: the numbers are the package's.

Because the offset is the sample mean, the fit is only right when the attitudes
are spread evenly over the sphere; on a figure-8, a hemisphere or a level drive
the mean is pulled towards the directions visited most.
"""

from __future__ import annotations

import contextlib
import io

import numpy as np

from . import CalibrationFailed, as_points


def calibrate(raw: np.ndarray, accel: np.ndarray | None, field_strength: float,
              **_options: object) -> tuple[np.ndarray, np.ndarray]:
    """``MagnetometerCalibrator.calibrate(method="ellipsoid")`` on all samples."""
    pts = as_points(raw, 1, "magcal")
    try:
        from magcal import MagnetometerCalibrator
    except ImportError as exc:  # the "bench" extra is not installed
        raise CalibrationFailed(f"magcal is not installed: {exc}") from exc
    cal = MagnetometerCalibrator()
    cal.raw_data = pts.tolist()
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            params = cal.calibrate(method="ellipsoid")
    except Exception as exc:  # the package raises bare Exception (e.g. < 500 samples)
        raise CalibrationFailed(f"magcal: {exc}") from exc
    center = np.asarray(params["center"], dtype=float)
    transform = np.real(np.asarray(params["transform_matrix"], dtype=complex))
    matrix = field_strength * transform
    if not (np.all(np.isfinite(center)) and np.all(np.isfinite(matrix))):
        raise CalibrationFailed("magcal: result is not finite")
    return center, matrix
