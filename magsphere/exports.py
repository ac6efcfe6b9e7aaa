"""A calibration in the autopilots' own terms: the conversion maths (pure, no I/O).

Each target applies its own correction formula to the field its driver
delivers; the parameter sets here are chosen so that formula gives back our
``corrected = matrix @ (raw - offset)`` (docs/exports.md has the derivations):

ArduPilot (``AP_Compass_Backend::correct_field``), field in milligauss after
the board/``COMPASS_ORIENT`` rotation::

    mag += COMPASS_OFS;  if 1/1.5 <= COMPASS_SCALE <= 1.5: mag *= COMPASS_SCALE
    mag = [[DIA_X, ODI_X, ODI_Y], [ODI_X, DIA_Y, ODI_Z], [ODI_Y, ODI_Z, DIA_Z]] @ mag

PX4 (``calibration::Magnetometer::Correct``), field in gauss in the sensor frame::

    corrected = R_rot @ (S @ (data - CAL_MAGn_{X,Y,Z}OFF))
    S = [[XSCALE, XODIAG, YODIAG], [XODIAG, YSCALE, ZODIAG], [YODIAG, ZODIAG, ZSCALE]]

ROS 2 (our YAML for a driver node), tesla, REP 103 FLU axes::

    corrected = matrix @ (raw - offset)

Whatever a target cannot hold is refused with an :class:`ExportError` whose
``reason`` is an :class:`ExportRefusal` code set where the problem is found.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from magsphere.online.types import Calibration

#: Gauss per unit of every magnetic unit the exports accept (1 G = 1e-4 T).
GAUSS_PER_UNIT: dict[str, float] = {
    "T": 1e4, "mT": 10.0, "uT": 1e-2, "µT": 1e-2, "nT": 1e-5, "G": 1.0, "mG": 1e-3,
}

#: ArduPilot applies COMPASS_SCALE only inside [1/1.5, 1.5] and silently ignores it
#: otherwise (``Compass::have_scale_factor``, COMPASS_MIN/MAX_SCALE_FACTOR in
#: AP_Compass_config.h). Dimensionless.
ARDUPILOT_SCALE_MIN = 1.0 / 1.5
ARDUPILOT_SCALE_MAX = 1.5
#: Calibrations ArduPilot stores in parameters (COMPASS_OFS, OFS2, OFS3).
ARDUPILOT_INSTANCES = 3
#: ArduPilot's pre-arm check refuses offsets longer than COMPASS_OFFS_MAX (default
#: 1800 mG in current firmware); beyond it the export warns. Milligauss.
ARDUPILOT_OFFS_MAX_MGAUSS = 1800.0
#: PX4 keeps CAL_MAG0 .. CAL_MAG3 (``Magnetometer::MAX_SENSOR_COUNT``).
PX4_INSTANCES = 4
#: Largest asymmetry |M - M^T|_max / |M|_max a matrix may have to be written as
#: diagonal + off-diagonal terms (both targets' matrices are symmetric). Above
#: float rounding of a symmetric square root, far below a real asymmetry.
SYMMETRY_REL_TOL = 1e-9

#: REP 103 (FLU body) from our FRD body axes: y and z change sign.
FRD_TO_FLU = np.diag([1.0, -1.0, -1.0])


class ExportRefusal(enum.StrEnum):
    """Why a record cannot be written in a target's terms."""

    RAW_UNITS_UNKNOWN = "raw units unknown"
    UNKNOWN_UNITS = "unknown units"
    NOT_SYMMETRIC = "matrix not symmetric"
    SCALE_OUT_OF_RANGE = "scale out of range"
    SCALE_NOT_POSITIVE = "scale not positive"
    INSTANCE_OUT_OF_RANGE = "instance out of range"


class ExportError(ValueError):
    """The target cannot represent the record; ``reason`` says which way."""

    def __init__(self, reason: ExportRefusal, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True, slots=True)
class ParameterSet:
    """Named parameter values in the target's units, in writing order, plus notes.

    ``notes`` are facts the user must know that the parameters cannot carry
    (e.g. an alignment that is not exported), written as comments and on stderr.
    """

    target: str
    values: tuple[tuple[str, float], ...]
    notes: tuple[str, ...] = ()

    def as_dict(self) -> dict[str, float]:
        return dict(self.values)


# ----------------------------------------------------------------- units
def gauss_per(unit: str, what: str) -> float:
    """Gauss per ``unit``; ExportError when the unit is not a magnetic unit we know."""
    try:
        return GAUSS_PER_UNIT[unit]
    except KeyError:
        known = ", ".join(k for k in GAUSS_PER_UNIT if k != "µT")
        raise ExportError(
            ExportRefusal.UNKNOWN_UNITS,
            f"{what} {unit!r} is not a magnetic unit the export can convert ({known})",
        ) from None


def units_of(cal: Calibration, raw_units: str | None) -> tuple[float, float]:
    """(gauss per raw unit, gauss per corrected unit) of a calibration.

    The raw unit comes from ``raw_units`` (stated by the user) or the record's own
    ``raw_units`` key; a record in "raw" units keeps the raw unit after correction.
    """
    stated = raw_units if raw_units is not None else cal.extra.get("raw_units")
    if stated is None or stated in ("raw", "counts"):
        raise ExportError(
            ExportRefusal.RAW_UNITS_UNKNOWN,
            "the record does not say in which unit its raw samples (and offset) are "
            f"(units {cal.units!r}, no 'raw_units'); the autopilots take the field in "
            "gauss (PX4), milligauss (ArduPilot) or tesla (ROS): state it with "
            "--raw-units U (T, mT, uT, nT, G, mG)",
        )
    g_raw = gauss_per(stated, "raw unit")
    g_cor = g_raw if cal.units == "raw" else gauss_per(cal.units, "record units")
    return g_raw, g_cor


def _symmetric(mat: np.ndarray, target: str) -> np.ndarray:
    asym = float(np.max(np.abs(mat - mat.T)))
    size = float(np.max(np.abs(mat)))
    if asym > SYMMETRY_REL_TOL * size:
        raise ExportError(
            ExportRefusal.NOT_SYMMETRIC,
            f"{target} takes a symmetric matrix (diagonal + off-diagonal terms) but the "
            f"record's matrix is not symmetric (largest |M - M^T| = {asym:.3g}, "
            f"{asym / size:.2g} of its largest term; {_matrix_shape(mat)}): "
            "fit with --convention symmetric",
        )
    return 0.5 * (mat + mat.T)


def _matrix_shape(mat: np.ndarray) -> str:
    """A short description of a non-symmetric matrix's shape (for the refusal)."""
    lower = np.allclose(np.triu(mat, 1), 0.0)
    upper = np.allclose(np.tril(mat, -1), 0.0)
    return "triangular, as the paper's K^-1" if (lower or upper) else "a general matrix"


def _alignment_note(cal: Calibration) -> tuple[str, ...]:
    if cal.alignment is None:
        return ()
    angle = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(cal.alignment) - 1.0) / 2.0))))
    return (
        f"the record's magnetometer-to-body alignment ({angle:.2f} deg) is not in these "
        "parameters (the target's matrix is symmetric and cannot hold a rotation); set the "
        "sensor orientation on the autopilot",
    )


# ----------------------------------------------------------------- targets
def ardupilot(cal: Calibration, instance: int = 0, raw_units: str | None = None) -> ParameterSet:
    """COMPASS_OFS*, DIA*, ODI*, SCALE* reproducing ``cal`` in milligauss.

    ArduPilot's matrix is applied after ``mag *= SCALE``; the shape goes into DIA/ODI
    normalised to determinant 1 and the size into SCALE, as ArduPilot's own
    calibrator splits them. Refused: a scale ArduPilot would ignore, a matrix that
    is not symmetric, unknown raw units, an instance without parameters.
    """
    if not 0 <= instance < ARDUPILOT_INSTANCES:
        raise ExportError(
            ExportRefusal.INSTANCE_OUT_OF_RANGE,
            f"ArduPilot stores calibrations for compass instances 0..{ARDUPILOT_INSTANCES - 1}, "
            f"not {instance}",
        )
    g_raw, g_cor = units_of(cal, raw_units)
    mg_raw, mg_cor = g_raw * 1e3, g_cor * 1e3
    # out_mG = mg_cor * M (raw - o) with raw = raw_mG / mg_raw  =>  A = (mg_cor/mg_raw) M
    a = _symmetric(np.asarray(cal.matrix, dtype=float) * (mg_cor / mg_raw), "ArduPilot")
    det = float(np.linalg.det(a))
    if det <= 0.0:
        raise ExportError(
            ExportRefusal.SCALE_NOT_POSITIVE,
            f"the matrix has determinant {det:.3g} <= 0 (a reflection): no ArduPilot "
            "COMPASS_SCALE/DIA set reproduces it",
        )
    scale = det ** (1.0 / 3.0)
    if not ARDUPILOT_SCALE_MIN <= scale <= ARDUPILOT_SCALE_MAX:
        raise ExportError(
            ExportRefusal.SCALE_OUT_OF_RANGE,
            f"the calibration needs COMPASS_SCALE = {scale:.4g} (field {mg_raw:g} mG per raw "
            f"unit to {mg_cor:g} mG per {cal.units}); ArduPilot applies only "
            f"{ARDUPILOT_SCALE_MIN:.4g}..{ARDUPILOT_SCALE_MAX:g} and ignores it otherwise "
            "(Compass::have_scale_factor), so the corrected field would be off by that factor",
        )
    shape = a / scale
    ofs = -np.asarray(cal.offset, dtype=float) * mg_raw  # ArduPilot adds its offsets
    n = "" if instance == 0 else str(instance + 1)
    values = [
        (f"COMPASS_OFS{n}_X", ofs[0]), (f"COMPASS_OFS{n}_Y", ofs[1]), (f"COMPASS_OFS{n}_Z", ofs[2]),
        (f"COMPASS_DIA{n}_X", shape[0, 0]), (f"COMPASS_DIA{n}_Y", shape[1, 1]),
        (f"COMPASS_DIA{n}_Z", shape[2, 2]),
        (f"COMPASS_ODI{n}_X", shape[0, 1]), (f"COMPASS_ODI{n}_Y", shape[0, 2]),
        (f"COMPASS_ODI{n}_Z", shape[1, 2]),
        (f"COMPASS_SCALE{n}", scale),
    ]
    notes = list(_alignment_note(cal))
    length = float(np.linalg.norm(ofs))
    if length > ARDUPILOT_OFFS_MAX_MGAUSS:
        notes.append(
            f"offsets are {length:.0f} mG long; ArduPilot's pre-arm check refuses more than "
            f"COMPASS_OFFS_MAX (default {ARDUPILOT_OFFS_MAX_MGAUSS:.0f} mG)"
        )
    return ParameterSet("ardupilot", tuple((k, float(v)) for k, v in values), tuple(notes))


def px4(cal: Calibration, instance: int = 0, raw_units: str | None = None) -> ParameterSet:
    """CAL_MAG{n}_{X,Y,Z}OFF, _{X,Y,Z}SCALE, _{X,Y,Z}ODIAG reproducing ``cal`` in gauss.

    PX4 subtracts its offsets and applies one symmetric matrix in the sensor frame
    before its rotation (CAL_MAGn_ROT), so the whole matrix goes into SCALE/ODIAG.
    Refused: a matrix that is not symmetric, a non-positive diagonal (PX4's
    ``set_scale`` keeps the old scale then), unknown raw units, an instance PX4 has
    no parameters for.
    """
    if not 0 <= instance < PX4_INSTANCES:
        raise ExportError(
            ExportRefusal.INSTANCE_OUT_OF_RANGE,
            f"PX4 has calibration parameters CAL_MAG0..CAL_MAG{PX4_INSTANCES - 1}, not {instance}",
        )
    g_raw, g_cor = units_of(cal, raw_units)
    s = _symmetric(np.asarray(cal.matrix, dtype=float) * (g_cor / g_raw), "PX4")
    diag = np.diag(s)
    if not np.all(diag > 0.0):
        raise ExportError(
            ExportRefusal.SCALE_NOT_POSITIVE,
            f"PX4 accepts only positive CAL_MAG{instance}_*SCALE (Magnetometer::set_scale) and "
            f"this calibration needs {', '.join(f'{v:.4g}' for v in diag)}",
        )
    off = np.asarray(cal.offset, dtype=float) * g_raw
    p = f"CAL_MAG{instance}_"
    values = [
        (p + "XOFF", off[0]), (p + "YOFF", off[1]), (p + "ZOFF", off[2]),
        (p + "XSCALE", s[0, 0]), (p + "YSCALE", s[1, 1]), (p + "ZSCALE", s[2, 2]),
        (p + "XODIAG", s[0, 1]), (p + "YODIAG", s[0, 2]), (p + "ZODIAG", s[1, 2]),
    ]
    return ParameterSet("px4", tuple((k, float(v)) for k, v in values), _alignment_note(cal))


@dataclass(frozen=True, slots=True)
class RosCalibration:
    """The calibration for a ROS 2 node: tesla, REP 103 FLU axes, row-major matrices.

    ``corrected = matrix @ (raw - offset)`` with raw the ``sensor_msgs/MagneticField``
    field (T, FLU); ``alignment`` (or None) then rotates it into the body frame.
    """

    offset_t: tuple[float, float, float]
    matrix: tuple[float, ...]
    alignment: tuple[float, ...] | None
    field_strength_t: float


def ros(cal: Calibration, raw_units: str | None = None) -> RosCalibration:
    """The calibration in ROS terms (tesla, FLU); refused only for unknown units."""
    g_raw, g_cor = units_of(cal, raw_units)
    t_raw, t_cor = g_raw * 1e-4, g_cor * 1e-4
    p = FRD_TO_FLU
    mat = p @ np.asarray(cal.matrix, dtype=float) @ p * (t_cor / t_raw)
    off = p @ np.asarray(cal.offset, dtype=float) * t_raw
    align = None
    if cal.alignment is not None:
        align = tuple(float(v) for v in (p @ cal.alignment @ p).ravel())
    return RosCalibration(
        offset_t=(float(off[0]), float(off[1]), float(off[2])),
        matrix=tuple(float(v) for v in mat.ravel()),
        alignment=align,
        field_strength_t=float(cal.field_strength) * t_cor,
    )


__all__ = [
    "ARDUPILOT_INSTANCES", "ARDUPILOT_OFFS_MAX_MGAUSS", "ARDUPILOT_SCALE_MAX",
    "ARDUPILOT_SCALE_MIN", "FRD_TO_FLU", "GAUSS_PER_UNIT", "PX4_INSTANCES", "SYMMETRY_REL_TOL",
    "ExportError", "ExportRefusal", "ParameterSet", "RosCalibration", "ardupilot", "gauss_per",
    "px4", "ros", "units_of",
]
