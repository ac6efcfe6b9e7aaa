"""magsphere's online estimator: :class:`online.OnlineCalibrator`, default configuration.

The samples go to ``update_many`` (the accelerometer too when the caller passes
it); ``calibrate`` then calls ``finish()`` and returns the calibration in force
(``.calibration.offset``, ``.calibration.matrix``: the symmetric convention, the
magnetometer-to-accelerometer alignment not applied). ``curve`` reads the
calibration in force at each checkpoint *without* finishing the stream, as a
running service would (the last ``disturbance_half_window`` samples are still
pending there).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from magsphere.online import EstimatorConfig, OnlineCalibrator

from . import CalibrationFailed


def _estimator(field_strength: float, config: EstimatorConfig | None) -> OnlineCalibrator:
    return OnlineCalibrator(config, field_strength=field_strength)


def calibrate(raw: np.ndarray, accel: np.ndarray | None, field_strength: float, *,
              config: EstimatorConfig | None = None, **_options: object,
              ) -> tuple[np.ndarray, np.ndarray]:
    """update_many over all samples, finish(), the calibration in force."""
    est = _estimator(field_strength, config)
    est.update_many(np.asarray(raw, dtype=float), accel)
    est.finish()
    cal = est.calibration
    if cal is None:
        raise CalibrationFailed(f"magsphere online: {est.state.value}: {est.message}")
    return np.array(cal.offset), np.array(cal.matrix)


def curve(raw: np.ndarray, accel: np.ndarray | None, field_strength: float,
          checkpoints: Sequence[int], *, config: EstimatorConfig | None = None,
          **_options: object) -> list:
    """The calibration in force after each checkpoint (stream not finished)."""
    est = _estimator(field_strength, config)
    raw = np.asarray(raw, dtype=float)
    acc = None if accel is None else np.asarray(accel, dtype=float)
    out = []
    prev = 0
    for cp in checkpoints:
        cp = min(cp, raw.shape[0])
        if cp > prev:
            est.update_many(raw[prev:cp], None if acc is None else acc[prev:cp])
            prev = cp
        cal = est.calibration
        out.append(None if cal is None else (cp, np.array(cal.offset), np.array(cal.matrix)))
    return out
