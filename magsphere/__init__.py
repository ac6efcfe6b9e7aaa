"""magsphere: online three-axis magnetometer calibration service for vehicles."""
