"""Typed values that cross the boundary of ``online/``.

Everything here is a small frozen dataclass or an enum. Arrays held by these
classes are made read-only copies, so a value handed to a transport or a viewer
cannot be changed behind the estimator's back.

Frames and units follow ``CONVENTIONS.md``: body frame FRD, raw magnetometer
values in the sensor's own unit ("raw"), accelerometer values as specific force
in m/s^2.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

#: Standard gravity (m/s^2): |specific force| of a sensor at rest. The one
#: definition in the package (the simulator uses it too).
STANDARD_GRAVITY = 9.80665


class InvalidSample(ValueError):
    """A sample that cannot be used (wrong shape, NaN or infinite values)."""


class CalibrationError(ValueError):
    """A calibration record or matrix that is not usable."""


class EstimatorState(enum.StrEnum):
    """Estimator state after the latest evaluation.

    COLLECTING: not enough samples or sphere coverage for any model yet.
    CONVERGING: a model is supported by the coverage, but its information is not
        yet well conditioned enough to accept it.
    ACCEPTED: a calibration is in force (it may be a fallback model).
    REJECTED: the latest candidate failed a hard gate (not positive definite,
        radius not positive, fit error too high) and no calibration is in force.
    """

    COLLECTING = "collecting"
    CONVERGING = "converging"
    ACCEPTED = "accepted"
    REJECTED = "rejected"


class FitModel(enum.StrEnum):
    """Which part of the error model a fit estimates.

    ELLIPSOID: offset and full 3x3 compensation (9 degrees of freedom).
    PLANE: offset and the horizontal (x-y) soft iron; the z row and column keep
        the nominal (sphere) shape. Used when the vehicle only turns level.
    SPHERE: offset only (hard iron), compensation is a scalar.
    """

    ELLIPSOID = "ellipsoid"
    PLANE = "plane"
    SPHERE = "sphere"


class Reason(enum.StrEnum):
    """Why the latest evaluation ended as it did (the detail is in the message)."""

    ACCEPTED = "accepted"
    KEPT_CURRENT = "kept current calibration"
    TOO_FEW_SAMPLES = "too few samples"
    LOW_COVERAGE = "low coverage"
    NOT_POSITIVE_DEFINITE = "not positive definite"
    RADIUS_NOT_POSITIVE = "radius not positive"
    ILL_CONDITIONED = "ill conditioned"
    FIT_ERROR_TOO_HIGH = "fit error too high"
    NOT_FINITE = "not finite"
    WARM_START = "warm start"
    FIELD_CHANGED = "field changed"
    #: an offset/radius combination the data do not determine (a level ring's
    #: vertical offset): the message names the fix (tilt, or give the inclination)
    NOT_OBSERVABLE = "not observable"


@dataclass(frozen=True, slots=True)
class Ellipsoid:
    """The ellipsoid ``(x - center)^T shape (x - center) = 1`` in raw units.

    ``shape`` is symmetric positive definite; its eigenvalues are 1/semi-axis^2.
    """

    center: np.ndarray
    shape: np.ndarray

    def __post_init__(self) -> None:
        c = np.array(self.center, dtype=float).reshape(3)
        s = np.array(self.shape, dtype=float).reshape(3, 3)
        s = 0.5 * (s + s.T)
        c.setflags(write=False)
        s.setflags(write=False)
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "shape", s)

    @property
    def semi_axes(self) -> np.ndarray:
        """Semi-axis lengths in raw units, ascending order of eigenvalue."""
        return 1.0 / np.sqrt(np.linalg.eigvalsh(self.shape))

    @property
    def mean_radius(self) -> float:
        """Geometric mean of the semi-axes (raw units)."""
        return float(np.linalg.det(self.shape) ** (-1.0 / 6.0))


@dataclass(frozen=True, slots=True)
class SeedModel:
    """The paper's parameters: raw = K h + g, K = diag(kx, ky, kz) N(alpha, beta, gamma).

    kx, ky, kz are in raw units per unit of field strength (for example V/nT, or
    counts/uT); the angles are in degrees.
    """

    kx: float
    ky: float
    kz: float
    alpha_deg: float
    beta_deg: float
    gamma_deg: float


@dataclass(frozen=True, slots=True)
class FitQuality:
    """Gate figures of a fit.

    samples: samples that went into the fit (effective count with forgetting).
    coverage: fraction of sphere-grid cells holding data, 0..1.
    fit_error: relative RMS of |corrected| / F - 1 over the fitted data.
    condition: condition number of the scaled information of the fitted model.
    """

    samples: int
    coverage: float
    fit_error: float
    condition: float
    positive_definite: bool


@dataclass(frozen=True, slots=True, eq=False)
class Calibration:
    """A calibration: ``corrected = matrix @ (raw - offset)``.

    offset: (3,) raw units, sensor frame. matrix: (3, 3) maps raw units to the
    unit of ``field_strength``. ``convention`` is "symmetric" (symmetric square
    root) or "seed" (the paper's K^-1). ``heading_uncertainty_deg`` is the 1-sigma
    heading error this calibration is estimated to leave (None when unknown).
    """

    offset: np.ndarray
    matrix: np.ndarray
    field_strength: float
    units: str
    convention: str
    seed_model: SeedModel
    quality: FitQuality
    model: FitModel = FitModel.ELLIPSOID
    heading_uncertainty_deg: float | None = None
    created: str | None = None
    extra: dict = field(default_factory=dict)
    #: Rotation (3, 3) from the magnetometer's axes to the body (accelerometer)
    #: axes, estimated from the accelerometer; None when not estimated. The field
    #: in the body frame is ``alignment @ matrix @ (raw - offset)``.
    alignment: np.ndarray | None = None

    def __post_init__(self) -> None:
        off = np.array(self.offset, dtype=float).reshape(3)
        mat = np.array(self.matrix, dtype=float).reshape(3, 3)
        if not (np.all(np.isfinite(off)) and np.all(np.isfinite(mat))):
            raise CalibrationError("calibration offset/matrix contain NaN or infinity")
        if not np.isfinite(self.field_strength) or self.field_strength <= 0:
            raise CalibrationError(
                f"field_strength must be a positive number, got {self.field_strength!r}"
            )
        if abs(np.linalg.det(mat)) < 1e-300:
            raise CalibrationError("calibration matrix is singular")
        if self.convention not in ("symmetric", "seed"):
            raise CalibrationError(
                f"convention must be 'symmetric' or 'seed', got {self.convention!r}"
            )
        off.setflags(write=False)
        mat.setflags(write=False)
        object.__setattr__(self, "offset", off)
        object.__setattr__(self, "matrix", mat)
        if self.alignment is not None:
            rot = np.array(self.alignment, dtype=float).reshape(3, 3)
            if not (np.all(np.isfinite(rot)) and np.allclose(rot @ rot.T, np.eye(3), atol=1e-6)
                    and abs(np.linalg.det(rot) - 1.0) < 1e-6):
                raise CalibrationError("alignment must be a rotation matrix (orthonormal, det +1)")
            rot.setflags(write=False)
            object.__setattr__(self, "alignment", rot)

    def apply(self, raw: np.ndarray) -> np.ndarray:
        """Correct raw samples, (3,) or (N, 3) raw units -> field in ``units``."""
        raw = np.asarray(raw, dtype=float)
        return (raw - self.offset) @ self.matrix.T

    @property
    def body_matrix(self) -> np.ndarray:
        """``alignment @ matrix``: raw (minus offset) to the field in the body frame."""
        return self.matrix if self.alignment is None else self.alignment @ self.matrix

    def apply_body(self, raw: np.ndarray) -> np.ndarray:
        """Correct raw samples and rotate them into the body frame (FRD)."""
        raw = np.asarray(raw, dtype=float)
        return (raw - self.offset) @ self.body_matrix.T

    @property
    def ellipsoid(self) -> Ellipsoid:
        """The raw-space ellipsoid this calibration maps onto the sphere of radius F."""
        shape = self.matrix.T @ self.matrix / self.field_strength**2
        return Ellipsoid(self.offset, shape)


def _vec3(value: object, name: str) -> tuple[float, float, float]:
    try:
        x, y, z = (float(v) for v in value)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise InvalidSample(f"{name} must be 3 numbers, got {value!r}") from None
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise InvalidSample(f"{name} must be finite, got {(x, y, z)!r}")
    return (x, y, z)


def _stamp(t_s: object, seq: object) -> tuple[float, int]:
    try:
        t = float(t_s)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise InvalidSample(f"t must be a number of seconds, got {t_s!r}") from None
    if not math.isfinite(t):
        raise InvalidSample(f"t must be finite, got {t_s!r}")
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        raise InvalidSample(f"seq must be a non-negative integer, got {seq!r}")
    return t, seq


@dataclass(frozen=True, slots=True)
class MagSample:
    """A raw magnetometer sample: t in s, field in raw units (sensor mapped to FRD)."""

    t_s: float
    seq: int
    field: tuple[float, float, float]
    sensor_id: int = 0

    def __post_init__(self) -> None:
        t, seq = _stamp(self.t_s, self.seq)
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "field", _vec3(self.field, "field"))


@dataclass(frozen=True, slots=True)
class AccelSample:
    """An accelerometer sample: t in s, specific force in m/s^2, body FRD."""

    t_s: float
    seq: int
    accel: tuple[float, float, float]
    sensor_id: int = 0

    def __post_init__(self) -> None:
        t, seq = _stamp(self.t_s, self.seq)
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "accel", _vec3(self.accel, "accel"))


@dataclass(frozen=True, slots=True)
class GyroSample:
    """A gyroscope sample: t in s, angular rate in rad/s, body FRD."""

    t_s: float
    seq: int
    gyro: tuple[float, float, float]
    sensor_id: int = 0

    def __post_init__(self) -> None:
        t, seq = _stamp(self.t_s, self.seq)
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "gyro", _vec3(self.gyro, "gyro"))


@dataclass(frozen=True, slots=True)
class HeadingOutput:
    """What the service publishes per raw sample used (CONVENTIONS.md "heading").

    t_s and seq are those of the raw sample answered. heading_deg is the
    tilt-compensated magnetic heading in [0, 360) (None until a calibration is in
    force); true_heading_deg only when the declination is known; field is the
    corrected field in ``units`` (None before a calibration); level_assumed is
    True when no accelerometer sample was available for tilt compensation.
    uncertainty_deg is the total 1-sigma heading uncertainty of this sample
    (``online.output_stage``); disturbed: the sample's field disagrees with the
    reference field or the gyro-propagated heading; field_covariance: the
    compensated field's 3x3 covariance, 9 numbers row-major in ``units`` squared
    (None when not estimated).
    """

    t_s: float
    seq: int
    heading_deg: float | None
    true_heading_deg: float | None
    uncertainty_deg: float | None
    state: str
    field: tuple[float, float, float] | None
    units: str
    level_assumed: bool = True
    disturbed: bool = False
    field_covariance: tuple[float, ...] | None = None
