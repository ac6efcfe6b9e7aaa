"""How far one calibration moved from another (the persisted one), in figures an
operator can judge: the offset change in the unit of F and in % of F, the matrix
change, and the heading change at the worst heading.

Used by the service to show how far the calibration in force has moved since the
last persisted one, and to hold a move above a threshold for an operator's
confirmation (magsphere/confirmation.py). Pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .types import Calibration

#: Headings (evenly spaced, level vehicle) the heading change is taken over; its
#: maximum is reported. 1 degree apart: the worst heading of a smooth error
#: curve is found to a small fraction of a degree.
MOVE_HEADINGS = 360


@dataclass(frozen=True, slots=True)
class CalibrationMove:
    """The move from a reference calibration (``old``) to another (``new``).

    offset_change: |old.matrix (new.offset - old.offset)|, the shift the offset
        change gives every corrected sample, in the unit of old's F (uT when F was
        given in uT).
    offset_change_pct: the same in % of old's F.
    matrix_change_rel: ||new.body_matrix - old.body_matrix|| / ||old.body_matrix||
        (Frobenius norms; a relative figure, 0.01 = 1 %).
    heading_change_deg: the largest change of the magnetic heading over the level
        headings, the field taken as the one the old calibration sees at the
        reference inclination (the same reference as the heading uncertainty).
    units: the unit of offset_change.
    """

    offset_change: float
    offset_change_pct: float
    matrix_change_rel: float
    heading_change_deg: float
    units: str

    def as_dict(self) -> dict[str, float | str]:
        return {"offset_change": self.offset_change, "offset_change_pct": self.offset_change_pct,
                "matrix_change_rel": self.matrix_change_rel,
                "heading_change_deg": self.heading_change_deg, "units": self.units}


def calibration_move(old: Calibration, new: Calibration,
                     inclination_deg: float = 60.0) -> CalibrationMove:
    """The move from ``old`` to ``new`` (see :class:`CalibrationMove`).

    The heading change: a true body field of strength F (old's) at every level
    heading, with inclination ``inclination_deg`` (down positive, FRD), is turned
    into the raw reading old's calibration explains (raw = B_old^-1 h + g_old),
    then corrected with new's; the largest heading difference is returned. It is
    what switching from old to new does to a level vehicle's heading.
    """
    b_old = np.asarray(old.body_matrix, dtype=float)
    b_new = np.asarray(new.body_matrix, dtype=float)
    f = float(old.field_strength)
    d_off = np.asarray(new.offset, dtype=float) - np.asarray(old.offset, dtype=float)
    shift = float(np.linalg.norm(np.asarray(old.matrix, dtype=float) @ d_off))
    mat_rel = float(np.linalg.norm(b_new - b_old) / np.linalg.norm(b_old))
    psi = np.linspace(0.0, 2.0 * math.pi, MOVE_HEADINGS, endpoint=False)
    inc = math.radians(inclination_deg)
    horiz = f * math.cos(inc)
    # heading = atan2(-h_y, h_x) (CONVENTIONS.md): h_x = H cos psi, h_y = -H sin psi
    h = np.column_stack([horiz * np.cos(psi), -horiz * np.sin(psi),
                         np.full_like(psi, f * math.sin(inc))])
    raw = np.linalg.solve(b_old, h.T).T + np.asarray(old.offset, dtype=float)
    c = (raw - np.asarray(new.offset, dtype=float)) @ b_new.T
    new_psi = np.arctan2(-c[:, 1], c[:, 0])
    diff = np.angle(np.exp(1j * (new_psi - psi)))
    return CalibrationMove(
        offset_change=shift, offset_change_pct=100.0 * shift / f, matrix_change_rel=mat_rel,
        heading_change_deg=float(np.degrees(np.max(np.abs(diff)))), units=old.units)
