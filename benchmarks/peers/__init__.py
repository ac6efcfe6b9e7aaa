"""The field's calibration methods, written from their papers and public descriptions.

Every module here is our own code after a published description (the module
docstring says which, and where it approximates the original); none is a copy
of the original source. Each exposes

``calibrate(raw, accel, field_strength, **options) -> (offset, matrix)``
    ``raw`` (N, 3) raw units, ``accel`` (N, 3) m/s^2 FRD or None, ``field_strength``
    F the expected |field| in field units. The result is a calibration
    ``corrected = matrix @ (raw - offset)`` with ``offset`` (3,) raw units and
    ``matrix`` (3, 3) field units per raw unit; :class:`CalibrationFailed` when the
    method produces no calibration (its own acceptance gates refused, or too
    little data).

and, for the methods that run sample by sample (online / sequential),

``curve(raw, accel, field_strength, checkpoints, **options) -> list``
    the calibration the method has in force after ``n`` samples, for every ``n``
    in ``checkpoints`` (ascending): ``(n, offset, matrix)`` or ``None`` when it has
    none yet.

Options every method accepts (and may ignore):

``gain``
    nominal raw units per field unit (a datasheet sensitivity; 1.0 when the raw
    unit is the field unit). Methods with absolute thresholds (ArduPilot's mG
    limits, MotionCal's uT limits) express them relative to ``gain * F``.
``noise_std``
    per-axis magnetometer noise (raw units), for the methods whose published form
    assumes a known noise covariance (Crassidis et al., TWOSTEP); None: the
    method's own default or estimate.

:data:`METHODS` lists them in display order.
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import ModuleType

import numpy as np

__all__ = ["METHODS", "CalibrationFailed", "Method", "as_points", "available_methods"]


class CalibrationFailed(Exception):
    """The method produced no calibration (the message says why)."""


@dataclass(frozen=True)
class Method:
    """One method of the comparison.

    key: short identifier (module name); label: column header; online: runs sample
    by sample and has a ``curve``; requires: an importable module it needs
    (None: nothing beyond the project's dependencies).
    """

    key: str
    label: str
    online: bool
    requires: str | None = None

    @property
    def module(self) -> ModuleType:
        return importlib.import_module(f"benchmarks.peers.{self.key}")

    @property
    def calibrate(self) -> Callable[..., tuple[np.ndarray, np.ndarray]]:
        return self.module.calibrate

    @property
    def curve(self) -> Callable[..., list] | None:
        return getattr(self.module, "curve", None) if self.online else None

    def available(self) -> bool:
        """False when a package it needs is not installed (it is then skipped)."""
        if self.requires is None:
            return True
        return importlib.util.find_spec(self.requires) is not None


METHODS: tuple[Method, ...] = (
    Method("sphere", "sphere fit", online=False),
    Method("ardupilot", "ArduPilot", online=True),
    Method("motioncal", "MotionCal", online=True),
    Method("twostep", "TWOSTEP", online=False),
    Method("crassidis", "Crassidis UKF", online=True),
    Method("magcal_pypi", "magcal (PyPI)", online=False, requires="magcal"),
    Method("magsphere_online", "magsphere online", online=True),
    Method("magsphere_batch", "magsphere batch", online=False),
)


def available_methods(methods: Sequence[Method] = METHODS) -> list[Method]:
    """The methods whose requirements are installed."""
    return [m for m in methods if m.available()]


def as_points(raw: np.ndarray, minimum: int, what: str) -> np.ndarray:
    """``raw`` as a finite float (N, 3) array with N >= minimum, else CalibrationFailed."""
    pts = np.asarray(raw, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise CalibrationFailed(f"{what}: raw must have shape (N, 3), got {pts.shape}")
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if pts.shape[0] < minimum:
        raise CalibrationFailed(f"{what}: needs at least {minimum} samples, got {pts.shape[0]}")
    return pts


def sym_from6(v: np.ndarray) -> np.ndarray:
    """Symmetric 3x3 from (xx, yy, zz, xy, xz, yz)."""
    xx, yy, zz, xy, xz, yz = v
    return np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]], dtype=float)


def sym_to6(m: np.ndarray) -> np.ndarray:
    """(xx, yy, zz, xy, xz, yz) of a symmetric 3x3."""
    return np.array([m[0, 0], m[1, 1], m[2, 2], m[0, 1], m[0, 2], m[1, 2]], dtype=float)


def sqrtm_spd(m: np.ndarray, what: str) -> np.ndarray:
    """Symmetric square root of a symmetric positive definite matrix, else CalibrationFailed."""
    m = 0.5 * (m + m.T)
    w, v = np.linalg.eigh(m)
    if not np.all(np.isfinite(w)) or not np.all(w > 0):
        raise CalibrationFailed(f"{what}: matrix is not positive definite (eigenvalues {w})")
    return (v * np.sqrt(w)) @ v.T
