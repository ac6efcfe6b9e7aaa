"""Units and axes of log inputs: magnetometer unit conversion, accelerometer unit
detection, the sensor-to-body mount (docs/readers.md, "Units and frames").

Pure functions on numpy arrays; the readers and the CLI use them.
"""

from __future__ import annotations

import math

import numpy as np

from magsphere.csvlog import LogFormatError
from magsphere.online.types import STANDARD_GRAVITY

__all__ = [
    "ACCEL_G_BAND",
    "ACCEL_MS2_BAND",
    "ACCEL_UNITS",
    "G0_M_S2",
    "MAG_UNITS",
    "detect_accel_units",
    "mag_factor_ut",
    "parse_mount",
]

#: Micro-tesla per unit of each magnetometer unit ``--units`` takes (``counts``
#: needs ``--scale``, in uT per count). 1 G = 100 uT, 1 mG = 0.1 uT.
MAG_UNITS: dict[str, float] = {
    "T": 1e6, "mT": 1e3, "uT": 1.0, "nT": 1e-3, "G": 100.0, "mG": 0.1,
}
_ALIASES = {"µT": "uT", "μT": "uT", "tesla": "T", "gauss": "G", "Gs": "G", "Ga": "G",
            "mGauss": "mG", "mgauss": "mG", "milligauss": "mG"}

#: Standard gravity (m/s^2): an accelerometer logged in g is multiplied by it.
G0_M_S2 = STANDARD_GRAVITY  # m/s^2 per g
#: Accelerometer units ``--accel-units`` takes (m/s^2 per unit).
ACCEL_UNITS = {"m/s2": 1.0, "g": G0_M_S2}
#: Median |a| of the first block of samples (about the gravity at rest; motion
#: averages out in the median) inside this band means the log is in g ...
ACCEL_G_BAND = (0.5, 1.5)
#: ... and inside this one (m/s^2) that it is in m/s^2. Anything else is not an
#: accelerometer in either unit: it is not used, and the user is told why.
ACCEL_MS2_BAND = (4.9, 14.7)


def mag_factor_ut(units: str, scale: float | None) -> tuple[str, float]:
    """(canonical unit name, uT per unit) of ``--units`` (``counts`` uses ``scale``)."""
    name = _ALIASES.get(units, units)
    if name == "counts":
        if scale is None:
            raise LogFormatError("--units counts needs --scale (micro-tesla per count, e.g. "
                                 "--scale 0.15 for a sensor at 0.15 uT/LSB)")
        return name, float(scale)
    if scale is not None:
        raise LogFormatError(f"--scale is only for --units counts (got --units {units})")
    if name not in MAG_UNITS:
        raise LogFormatError(f"--units: unknown unit {units!r}; use one of "
                             f"{', '.join(MAG_UNITS)} or counts (with --scale)")
    return name, MAG_UNITS[name]


def detect_accel_units(accel: np.ndarray) -> tuple[str | None, float]:
    """("g" | "m/s2" | None, median |a|) from a block of accelerometer samples.

    None when the median magnitude fits neither band (or no sample is finite).
    """
    a = np.asarray(accel, dtype=float).reshape(-1, 3)
    ok = np.all(np.isfinite(a), axis=1)
    if not ok.any():
        return None, math.nan
    med = float(np.median(np.linalg.norm(a[ok], axis=1)))
    if ACCEL_G_BAND[0] <= med <= ACCEL_G_BAND[1]:
        return "g", med
    if ACCEL_MS2_BAND[0] <= med <= ACCEL_MS2_BAND[1]:
        return "m/s2", med
    return None, med


_AXES = {"x": 0, "y": 1, "z": 2}


def parse_mount(spec: str) -> np.ndarray:
    """The sensor-to-body rotation of ``--mount SPEC`` (body = M @ sensor).

    SPEC names, for body x, y, z (FRD) in turn, the sensor axis it is, with a sign:
    ``x,-y,-z`` (a sensor with z up and y left), ``y,x,-z`` (ENU/FLU-style axes).
    Nine numbers (rows of M) are taken too. M must be a rotation (det +1).
    """
    parts = [p.strip().lower() for p in spec.split(",") if p.strip()]
    if len(parts) == 3 and all(p.lstrip("+-") in _AXES for p in parts):
        m = np.zeros((3, 3))
        for row, p in enumerate(parts):
            m[row, _AXES[p.lstrip("+-")]] = -1.0 if p.startswith("-") else 1.0
    elif len(parts) == 9:
        try:
            m = np.array([float(p) for p in parts]).reshape(3, 3)
        except ValueError:
            raise LogFormatError(f"--mount: {spec!r}: nine numbers expected") from None
    else:
        raise LogFormatError(f"--mount: {spec!r}: give the sensor axis of body x,y,z "
                             "(e.g. x,-y,-z) or nine numbers (rows of the rotation)")
    if not (np.all(np.isfinite(m)) and np.allclose(m @ m.T, np.eye(3), atol=1e-6)
            and abs(np.linalg.det(m) - 1.0) < 1e-6):
        raise LogFormatError(f"--mount: {spec!r} is not a rotation (orthonormal, det +1); "
                             "a mirror image (det -1) means one axis sign is wrong")
    return m
