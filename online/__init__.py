"""magsphere's estimator: online ellipsoid fit of a three-axis magnetometer.

Pure computation (numpy/scipy): no I/O, no clocks, no transport, no viz.
"""

from .config import ConfigError, EstimatorConfig
from .estimator import Decision, OnlineCalibrator
from .extraction import calibration_from_ellipsoid
from .record import RecordError, RecordReason, from_record, record_from_json, to_record
from .status import EstimatorCounters, EstimatorStatus
from .types import (
    AccelSample,
    Calibration,
    CalibrationError,
    Ellipsoid,
    EstimatorState,
    FitModel,
    FitQuality,
    GyroSample,
    HeadingOutput,
    InvalidSample,
    MagSample,
    Reason,
    SeedModel,
)

__all__ = [
    "AccelSample",
    "Calibration",
    "CalibrationError",
    "ConfigError",
    "Decision",
    "Ellipsoid",
    "EstimatorConfig",
    "EstimatorCounters",
    "EstimatorState",
    "EstimatorStatus",
    "FitModel",
    "FitQuality",
    "GyroSample",
    "HeadingOutput",
    "InvalidSample",
    "MagSample",
    "OnlineCalibrator",
    "Reason",
    "RecordError",
    "RecordReason",
    "SeedModel",
    "calibration_from_ellipsoid",
    "from_record",
    "record_from_json",
    "to_record",
]
