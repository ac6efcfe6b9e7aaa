"""magsphere's estimator: online ellipsoid fit of a three-axis magnetometer.

Pure computation (numpy/scipy): no I/O, no clocks, no transport, no viz.
"""

from .config import ConfigError, EstimatorConfig
from .estimator import Decision, EstimatorStatus, OnlineCalibrator
from .extraction import calibration_from_ellipsoid
from .record import from_record, to_record
from .types import (
    Calibration,
    CalibrationError,
    Ellipsoid,
    EstimatorState,
    FitModel,
    FitQuality,
    InvalidSample,
    Reason,
    SeedModel,
)

__all__ = [
    "Calibration",
    "CalibrationError",
    "ConfigError",
    "Decision",
    "Ellipsoid",
    "EstimatorConfig",
    "EstimatorState",
    "EstimatorStatus",
    "FitModel",
    "FitQuality",
    "InvalidSample",
    "OnlineCalibrator",
    "Reason",
    "SeedModel",
    "calibration_from_ellipsoid",
    "from_record",
    "to_record",
]
