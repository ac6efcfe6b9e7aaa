"""Tilt-compensated magnetic heading from a corrected field and the specific force.

Everything follows ``CONVENTIONS.md`` ("Frames and signs"):

- body frame FRD (x forward, y right, z down); the accelerometer gives specific
  force in m/s^2, so at rest and level it reads (0, 0, -9.81);
- roll = atan2(-f_y, -f_z), pitch = atan2(f_x, sqrt(f_y^2 + f_z^2));
- h_x = m_x cos p + m_y sin r sin p + m_z cos r sin p, h_y = m_y cos r - m_z sin r;
- magnetic heading = atan2(-h_y, h_x) in degrees, wrapped to [0, 360); without an
  accelerometer the vehicle is taken as level (roll = pitch = 0).

Sense of the angles. With the body-to-NED rotation R = Rz(yaw) Ry(pitch) Rx(roll)
(intrinsic z-y'-x'', i.e. ``scipy.spatial.transform.Rotation.from_euler("ZYX",
[yaw, pitch, roll])``), a body field m = R^T B_ned and a specific force
f = R^T (0, 0, -g), these formulas return exactly that roll and pitch, and the
heading equals the yaw: positive yaw turns the nose from north towards east
(clockwise seen from above), positive pitch raises the nose, positive roll lowers
the right wing. The heading is 90 when the vehicle faces magnetic east, where a
level magnetometer reads the horizontal field on -y.

The module is pure computation: numpy and math only, no I/O, no clocks.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "horizontal_field",
    "magnetic_heading_deg",
    "magnetic_heading_deg_scalar",
    "roll_pitch_rad",
    "true_heading_deg",
]


def _wrap360(deg: np.ndarray) -> np.ndarray:
    """Wrap angles (deg) into [0, 360); ``np.mod`` alone can return 360.0 for tiny negatives."""
    out = np.mod(deg, 360.0)
    return np.where(out >= 360.0, 0.0, out)


def _wrap360_scalar(deg: float) -> float:
    """Scalar twin of :func:`_wrap360` (deg -> deg in [0, 360))."""
    out = deg % 360.0
    return 0.0 if out >= 360.0 else out


def _as_rows(values: np.ndarray, name: str) -> np.ndarray:
    """Return ``values`` as a float (N, 3) array, checking shape and finiteness.

    Raises
    ------
    ValueError
        Wrong shape, or a non-finite entry (the message names the first bad row).
    """
    arr = np.asarray(values, dtype=float)
    if arr.ndim == 1:
        arr = arr.reshape(1, -1)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (3,) or (N, 3), got {np.shape(values)}")
    bad = ~np.all(np.isfinite(arr), axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"{name} row {i} is not finite: {arr[i].tolist()}")
    return arr


def roll_pitch_rad(accel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Roll and pitch (rad) from the specific force.

    Parameters
    ----------
    accel : array, shape (3,) or (N, 3)
        Specific force in m/s^2, body frame FRD (reads (0, 0, -9.81) at rest, level).

    Returns
    -------
    roll, pitch : arrays, shape () for a (3,) input or (N,)
        roll = atan2(-f_y, -f_z) in (-pi, pi], pitch = atan2(f_x, sqrt(f_y^2 + f_z^2))
        in [-pi/2, pi/2]. At pitch +-90 deg (f_y = f_z = 0) roll is undefined and
        comes out as atan2 of the signed zeros.

    Raises
    ------
    ValueError
        Wrong shape, a non-finite value or a zero-norm row (names the first bad row).
    """
    single = np.ndim(accel) == 1
    f = _as_rows(accel, "accel")
    zero = ~np.any(f != 0.0, axis=1)
    if zero.any():
        i = int(np.argmax(zero))
        raise ValueError(f"accel row {i} has zero norm: tilt is undefined")
    fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
    roll = np.arctan2(-fy, -fz)
    pitch = np.arctan2(fx, np.hypot(fy, fz))  # hypot: no overflow for huge values
    if single:
        return roll[0], pitch[0]
    return roll, pitch


def horizontal_field(
    field: np.ndarray, roll_rad: np.ndarray | float, pitch_rad: np.ndarray | float
) -> tuple[np.ndarray, np.ndarray]:
    """Field de-rotated into the level frame: the components (h_x, h_y).

    Parameters
    ----------
    field : array, shape (3,) or (N, 3)
        Corrected magnetic field, body frame FRD, any unit.
    roll_rad, pitch_rad : float or array broadcastable to (N,)
        Roll and pitch in rad (as from :func:`roll_pitch_rad`).

    Returns
    -------
    h_x, h_y : arrays
        Horizontal components in the unit of ``field``:
        h_x = m_x cos p + m_y sin r sin p + m_z cos r sin p, h_y = m_y cos r - m_z sin r.
    """
    m = np.asarray(field, dtype=float)
    mx, my, mz = m[..., 0], m[..., 1], m[..., 2]
    sr, cr = np.sin(roll_rad), np.cos(roll_rad)
    sp, cp = np.sin(pitch_rad), np.cos(pitch_rad)
    h_x = mx * cp + my * sr * sp + mz * cr * sp
    h_y = my * cr - mz * sr
    return h_x, h_y


def magnetic_heading_deg(
    field: np.ndarray, accel: np.ndarray | None = None
) -> np.ndarray | float:
    """Magnetic heading (deg, [0, 360)) = atan2(-h_y, h_x), tilt-compensated with ``accel``.

    Parameters
    ----------
    field : array, shape (3,) or (N, 3)
        Corrected magnetic field, body frame FRD, any unit.
    accel : array, shape (3,) or (N, 3), optional
        Specific force in m/s^2, FRD. A single (3,) row is used for every field row.
        None: the vehicle is taken as level (roll = pitch = 0).

    Returns
    -------
    float for a (3,) field with a (3,) or no accel, else array (N,) of degrees.
    A zero horizontal field gives 0 (atan2(0, 0)).

    Raises
    ------
    ValueError
        Wrong shapes, row counts that differ, a non-finite value in either input, or
        a zero-norm accel row. The message names the first bad row; nothing is
        returned as NaN.
    """
    single = np.ndim(field) == 1 and (accel is None or np.ndim(accel) == 1)
    m = _as_rows(field, "field")
    if accel is None:
        h_x, h_y = m[:, 0], m[:, 1]
    else:
        f = _as_rows(accel, "accel")
        if f.shape[0] not in (1, m.shape[0]) and m.shape[0] != 1:
            raise ValueError(
                f"field has {m.shape[0]} rows but accel has {f.shape[0]}; "
                "give one accel row per field row, or a single one"
            )
        roll, pitch = roll_pitch_rad(f)
        h_x, h_y = horizontal_field(m, roll, pitch)
    heading = _wrap360(np.degrees(np.arctan2(-h_y, h_x)))
    if single:
        return float(heading[0])
    return heading


def magnetic_heading_deg_scalar(
    mx: float,
    my: float,
    mz: float,
    ax: float | None = None,
    ay: float | None = None,
    az: float | None = None,
) -> float:
    """One sample of :func:`magnetic_heading_deg` in pure Python (per-sample hot path).

    Parameters
    ----------
    mx, my, mz : float
        Corrected magnetic field, body frame FRD, any unit.
    ax, ay, az : float, optional
        Specific force in m/s^2, FRD; all three or none (none: level).

    Returns
    -------
    float
        Magnetic heading in degrees, [0, 360); equal to the vectorised result to
        about 1e-12 deg (as angles, so 0 and 359.999... count as close).

    Raises
    ------
    ValueError
        A non-finite value, a zero-norm accel, or only some of ax, ay, az given.
    """
    isfinite = math.isfinite
    if not (isfinite(mx) and isfinite(my) and isfinite(mz)):
        raise ValueError(f"field is not finite: {[mx, my, mz]}")
    if ax is None and ay is None and az is None:
        h_x, h_y = mx, my
    else:
        if ax is None or ay is None or az is None:
            raise ValueError("give all of ax, ay, az or none of them")
        if not (isfinite(ax) and isfinite(ay) and isfinite(az)):
            raise ValueError(f"accel is not finite: {[ax, ay, az]}")
        if ax == 0.0 and ay == 0.0 and az == 0.0:
            raise ValueError("accel has zero norm: tilt is undefined")
        roll = math.atan2(-ay, -az)
        pitch = math.atan2(ax, math.hypot(ay, az))
        sr, cr = math.sin(roll), math.cos(roll)
        sp, cp = math.sin(pitch), math.cos(pitch)
        h_x = mx * cp + my * sr * sp + mz * cr * sp
        h_y = my * cr - mz * sr
    return _wrap360_scalar(math.degrees(math.atan2(-h_y, h_x)))


def true_heading_deg_scalar(magnetic_deg: float, declination_deg: float) -> float:
    """One sample of :func:`true_heading_deg` in pure Python (deg, [0, 360)).

    Raises ValueError on a non-finite input.
    """
    if not (math.isfinite(magnetic_deg) and math.isfinite(declination_deg)):
        raise ValueError(f"not finite: magnetic {magnetic_deg!r}, declination {declination_deg!r}")
    return _wrap360_scalar(magnetic_deg + declination_deg)


def true_heading_deg(
    magnetic_deg: np.ndarray | float, declination_deg: np.ndarray | float
) -> np.ndarray | float:
    """True heading (deg, [0, 360)) = magnetic heading + declination (east positive).

    Parameters
    ----------
    magnetic_deg : float or array
        Magnetic heading in degrees.
    declination_deg : float or array (broadcastable)
        Magnetic declination in degrees, east positive (e.g. from the World Magnetic
        Model, ``magsphere.geomag.field_at``).

    Returns
    -------
    float when both inputs are scalars, else an array of degrees in [0, 360).

    Raises
    ------
    ValueError
        A non-finite input (names the first bad index for arrays).
    """
    mag = np.asarray(magnetic_deg, dtype=float)
    dec = np.asarray(declination_deg, dtype=float)
    for name, arr in (("magnetic_deg", mag), ("declination_deg", dec)):
        bad = ~np.isfinite(arr)
        if bad.any():
            i = np.unravel_index(int(np.argmax(bad)), arr.shape)
            where = f" at index {i[0] if len(i) == 1 else i}" if arr.ndim else ""
            raise ValueError(f"{name} is not finite{where}")
    out = _wrap360(mag + dec)
    if out.ndim == 0:
        return float(out)
    return out
