"""Simulated magnetometer/accelerometer recordings of a vehicle, with ground truth.

Everything here is deterministic given the :class:`numpy.random.Generator` passed
in; there is no I/O and no clock. Only numpy and scipy are used.

Frames and signs (``CONVENTIONS.md``)
-------------------------------------
* World frame: *magnetic* NED (x magnetic north, y east, z down). The Earth field
  in the world frame is ``F * (cos I, 0, sin I)`` with inclination ``I`` (positive
  down, northern hemisphere).
* Body frame: FRD (x forward, y right, z down).
* Attitude: ``R = Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True)``
  is the body-to-world rotation (intrinsic z-y'-x'', i.e. R = Rz(yaw) Ry(pitch)
  Rx(roll)). A world vector ``v`` reads ``R^T v`` in the body frame.
* Magnetometer truth: ``h = R^T B_world`` (field units, e.g. uT).
* Accelerometer: specific force ``f = R^T (0, 0, -g)`` with ``g = 9.80665 m/s^2``,
  so a level vehicle at rest reads ``(0, 0, -g)``.

With this convention the formulas of ``CONVENTIONS.md`` hold exactly (checked in
``tests/test_simulation.py``): ``roll = atan2(-f_y, -f_z)``,
``pitch = atan2(f_x, sqrt(f_y^2 + f_z^2))``, the tilt compensation
``h_x = m_x cos p + m_y sin r sin p + m_z cos r sin p``, ``h_y = m_y cos r - m_z sin r``
and ``heading = atan2(-h_y, h_x)`` give back the simulated yaw, which is therefore
the true *magnetic* heading. No adaptation of the rotation convention was needed.

Error model (the seed paper's): ``raw = K h + g + noise`` where ``K`` (3x3, raw
units per field unit) and ``g`` (3,, raw units) form a :class:`Distortion`.
A calibration ``corrected = matrix @ (raw - offset)`` is exact when
``offset = g`` and ``matrix = K^-1`` (up to a constant rotation, which
magnetometer data alone cannot determine).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass

import numpy as np
from magsphere.online.seed_model import PAPER_MODEL, PAPER_OFFSET_V, k_matrix, n_matrix
from magsphere.online.types import STANDARD_GRAVITY, SeedModel
from scipy.spatial.transform import Rotation

__all__ = [
    "GRAVITY",
    "Distortion",
    "HeadingError",
    "Recording",
    "add_burst",
    "add_offset_drift",
    "add_offset_walk",
    "add_spikes",
    "concat",
    "earth_field",
    "field_spread",
    "figure8",
    "GyroSignal",
    "from_attitude",
    "gyro_signal",
    "heading_error_deg",
    "hemisphere",
    "level_drive",
    "stationary",
    "tumble",
]

#: Standard gravity in m/s^2 (magnitude of the simulated specific force at rest): the
#: estimator's own constant, so the simulated rest reading is what it takes as gravity.
GRAVITY = STANDARD_GRAVITY


def _readonly(a: np.ndarray | list | tuple, shape: tuple[int, ...] | None = None,
              dtype: type = float) -> np.ndarray:
    """A read-only copy of ``a`` as ``dtype``, optionally checked against ``shape``."""
    out = np.array(a, dtype=dtype)
    if shape is not None and out.shape != shape:
        raise ValueError(f"expected shape {shape}, got {out.shape}")
    out.setflags(write=False)
    return out


# --------------------------------------------------------------------------- distortion


@dataclass(frozen=True, eq=False)
class Distortion:
    """Hard- and soft-iron distortion of the paper's model: ``raw = k @ h + offset``.

    Parameters
    ----------
    k : numpy.ndarray, shape (3, 3)
        Raw units per field unit (e.g. V/uT). Maps the true field in the body frame
        (FRD) to the sensor reading without offset. Must be non-singular.
    offset : numpy.ndarray, shape (3,)
        Hard-iron offset ``g`` in raw units.

    Arrays are stored as read-only copies.
    """

    k: np.ndarray
    offset: np.ndarray

    def __post_init__(self) -> None:
        k = _readonly(self.k, (3, 3))
        off = _readonly(np.reshape(np.asarray(self.offset, dtype=float), -1), (3,))
        if not (np.all(np.isfinite(k)) and np.all(np.isfinite(off))):
            raise ValueError("distortion k/offset contain NaN or infinity")
        if abs(np.linalg.det(k)) < 1e-300:
            raise ValueError("distortion k is singular")
        object.__setattr__(self, "k", k)
        object.__setattr__(self, "offset", off)

    def apply(self, h_body: np.ndarray) -> np.ndarray:
        """Raw reading of a true field.

        Parameters
        ----------
        h_body : numpy.ndarray, shape (3,) or (N, 3)
            True magnetic field in the body frame (FRD), field units.

        Returns
        -------
        numpy.ndarray, same shape
            Noise-free raw reading ``h @ k.T + offset`` in raw units.
        """
        return np.asarray(h_body, dtype=float) @ self.k.T + self.offset

    @property
    def raw_scale(self) -> float:
        """Mean column norm of ``k``: raw units per field unit (used for noise levels)."""
        return float(np.mean(np.linalg.norm(self.k, axis=0)))

    def calibration(self) -> tuple[np.ndarray, np.ndarray]:
        """The exact calibration ``(offset, matrix)`` with ``matrix = k^-1``.

        Returns
        -------
        offset : numpy.ndarray, shape (3,)
            Raw units.
        matrix : numpy.ndarray, shape (3, 3)
            Field units per raw unit; ``matrix @ (raw_clean - offset)`` equals the
            true body field.
        """
        return self.offset.copy(), np.linalg.inv(self.k)

    @classmethod
    def from_seed(cls, model: SeedModel, offset: np.ndarray | tuple[float, float, float]
                  ) -> Distortion:
        """Distortion from the paper's parameters.

        Parameters
        ----------
        model : SeedModel
            ``kx, ky, kz`` in raw units per field unit, angles in degrees;
            ``k = diag(kx, ky, kz) N(alpha, beta, gamma)``.
        offset : array_like, shape (3,)
            Hard-iron offset in raw units.
        """
        return cls(k_matrix(model), np.asarray(offset, dtype=float))

    @classmethod
    def paper(cls, field_ut: float = 50.0) -> Distortion:
        """The paper's experiment values, with the field in uT and raw units in volts.

        ``k = k_matrix(PAPER_MODEL) * 1000`` (V/nT -> V/uT, about 0.028 V/uT) and
        ``offset = PAPER_OFFSET_V`` (V). With ``field_ut = 50`` the raw amplitude is
        about 1.4 V around offsets of about 2.5 V.

        Parameters
        ----------
        field_ut : float
            The field strength (uT) the distortion is meant to be used with. ``k`` is
            per uT and does not depend on it; it is only checked to be positive.
        """
        if not (math.isfinite(field_ut) and field_ut > 0):
            raise ValueError(f"field_ut must be positive, got {field_ut!r}")
        return cls(k_matrix(PAPER_MODEL) * 1000.0, np.asarray(PAPER_OFFSET_V, dtype=float))

    @classmethod
    def random(cls, rng: np.random.Generator, field_strength: float,
               scale_spread: float = 0.2, max_angle_deg: float = 5.0,
               offset_rel: float = 0.5, *, gain: float = 1.0) -> Distortion:
        """A random, well-conditioned distortion.

        ``k = gain * diag(s) N(a, b, c) Q`` with per-axis scale factors
        ``s ~ U(1 - scale_spread, 1 + scale_spread)``, the paper's non-orthogonality
        ``N`` with angles ``a, b, c ~ U(-max_angle_deg, max_angle_deg)`` and a
        misalignment rotation ``Q`` about a random axis by ``U(0, max_angle_deg)``.
        The offset is ``U(-offset_rel F, offset_rel F) * gain`` per axis.

        Parameters
        ----------
        rng : numpy.random.Generator
        field_strength : float
            ``F`` in field units; sets the offset range.
        scale_spread : float
            Relative spread of the scale factors, in [0, 1).
        max_angle_deg : float
            Largest non-orthogonality / misalignment angle, degrees.
        offset_rel : float
            Largest offset per axis relative to ``F``.
        gain : float
            Nominal raw units per field unit.
        """
        if not 0 <= scale_spread < 1:
            raise ValueError("scale_spread must be in [0, 1)")
        if not 0 <= max_angle_deg < 45:
            raise ValueError("max_angle_deg must be in [0, 45)")
        scales = rng.uniform(1.0 - scale_spread, 1.0 + scale_spread, 3)
        a, b, c = rng.uniform(-max_angle_deg, max_angle_deg, 3)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        q = Rotation.from_rotvec(axis * math.radians(rng.uniform(0.0, max_angle_deg))).as_matrix()
        k = gain * np.diag(scales) @ n_matrix(a, b, c) @ q
        offset = rng.uniform(-offset_rel, offset_rel, 3) * field_strength * gain
        return cls(k, offset)

    @classmethod
    def identity(cls) -> Distortion:
        """No distortion: ``k = I``, ``offset = 0`` (raw units = field units)."""
        return cls(np.eye(3), np.zeros(3))


def _same_distortion(a: Distortion, b: Distortion) -> bool:
    return bool(np.array_equal(a.k, b.k) and np.array_equal(a.offset, b.offset))


# --------------------------------------------------------------------------- recording


@dataclass(frozen=True, eq=False)
class Recording:
    """A simulated log with ground truth. All arrays are read-only copies.

    Attributes
    ----------
    t_s : numpy.ndarray, shape (N,)
        Sample times in s, starting at 0 for a fresh scenario.
    raw : numpy.ndarray, shape (N, 3)
        Noisy (and, when ``quantization > 0``, quantized) raw magnetometer readings,
        raw units, sensor axes = body FRD. Includes injected disturbances.
    raw_clean : numpy.ndarray, shape (N, 3)
        The same without noise and quantization (``distortion.apply(field_body)``
        plus injected disturbances and drift).
    field_body : numpy.ndarray, shape (N, 3)
        True Earth field in the body frame FRD, field units (e.g. uT). Never
        includes injected disturbances.
    accel : numpy.ndarray, shape (N, 3)
        Specific force in m/s^2, body FRD, with Gaussian noise.
    accel_clean : numpy.ndarray, shape (N, 3)
        Noise-free specific force ``R^T (0, 0, -g)``, m/s^2.
    roll_deg, pitch_deg, yaw_deg : numpy.ndarray, shape (N,)
        True attitude in degrees (ZYX Euler angles of the body-to-world rotation).
        ``yaw_deg`` is the true magnetic heading, wrapped to [0, 360).
    field_strength : float
        ``F``, the Earth field magnitude in field units.
    distortion : Distortion
        The distortion in force (for a :func:`concat` with a distortion change,
        the one of the last part).
    scenario : str
        Name of the scenario(s) that produced the recording.
    disturbed : numpy.ndarray of bool, shape (N,)
        Samples carrying an injected disturbance (burst or spike).
    offset_drift : numpy.ndarray, shape (N, 3)
        Additive offset drift present in ``raw`` (raw units); the true offset at
        sample i is ``distortion.offset + offset_drift[i]``.
    inclination_deg : float
        Magnetic inclination used, degrees (positive down).
    rate_hz : float
        Sample rate, Hz.
    noise_std_raw : float
        Per-axis standard deviation of the magnetometer noise, raw units.
    quantization : float
        Quantization step of ``raw`` in raw units (0 = none).
    """

    t_s: np.ndarray
    raw: np.ndarray
    raw_clean: np.ndarray
    field_body: np.ndarray
    accel: np.ndarray
    accel_clean: np.ndarray
    roll_deg: np.ndarray
    pitch_deg: np.ndarray
    yaw_deg: np.ndarray
    field_strength: float
    distortion: Distortion
    scenario: str
    disturbed: np.ndarray | None = None
    offset_drift: np.ndarray | None = None
    inclination_deg: float = float("nan")
    rate_hz: float = float("nan")
    noise_std_raw: float = 0.0
    quantization: float = 0.0

    def __post_init__(self) -> None:
        n = np.asarray(self.t_s).shape[0]
        set_ = object.__setattr__
        set_(self, "t_s", _readonly(self.t_s, (n,)))
        for name in ("raw", "raw_clean", "field_body", "accel", "accel_clean"):
            set_(self, name, _readonly(getattr(self, name), (n, 3)))
        for name in ("roll_deg", "pitch_deg", "yaw_deg"):
            set_(self, name, _readonly(getattr(self, name), (n,)))
        dist = np.zeros(n, bool) if self.disturbed is None else self.disturbed
        set_(self, "disturbed", _readonly(dist, (n,), bool))
        drift = np.zeros((n, 3)) if self.offset_drift is None else self.offset_drift
        set_(self, "offset_drift", _readonly(drift, (n, 3)))
        set_(self, "field_strength", float(self.field_strength))

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    def subset(self, index: np.ndarray | slice) -> Recording:
        """The samples selected by ``index`` (slice, bool mask or integer indices).

        Times are kept as they are (not shifted).
        """
        per_sample = ("t_s", "raw", "raw_clean", "field_body", "accel", "accel_clean",
                      "roll_deg", "pitch_deg", "yaw_deg", "disturbed", "offset_drift")
        return dataclasses.replace(self, **{k: getattr(self, k)[index] for k in per_sample})


def earth_field(field_strength: float, inclination_deg: float) -> np.ndarray:
    """Earth field in the magnetic NED world frame.

    Parameters
    ----------
    field_strength : float
        ``F``, field units.
    inclination_deg : float
        Inclination ``I`` in degrees, positive down.

    Returns
    -------
    numpy.ndarray, shape (3,)
        ``F * (cos I, 0, sin I)``.
    """
    inc = math.radians(inclination_deg)
    return field_strength * np.array([math.cos(inc), 0.0, math.sin(inc)])


def _rotations(roll_deg: np.ndarray, pitch_deg: np.ndarray, yaw_deg: np.ndarray) -> Rotation:
    """Body-to-world rotations from ZYX Euler angles in degrees."""
    angles = np.column_stack([yaw_deg, pitch_deg, roll_deg])
    return Rotation.from_euler("ZYX", angles, degrees=True)


def _quantize(raw: np.ndarray, step: float) -> np.ndarray:
    return raw if step <= 0 else np.round(raw / step) * step


def _check_common(field_strength: float, noise_rel: float, rate_hz: float,
                  quantization: float) -> None:
    if not (math.isfinite(field_strength) and field_strength > 0):
        raise ValueError(f"field_strength must be positive, got {field_strength!r}")
    if not (math.isfinite(noise_rel) and noise_rel >= 0):
        raise ValueError(f"noise_rel must be >= 0, got {noise_rel!r}")
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be positive, got {rate_hz!r}")
    if not (math.isfinite(quantization) and quantization >= 0):
        raise ValueError(f"quantization must be >= 0, got {quantization!r}")


def _check_n(n: int) -> None:
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")


def from_attitude(roll_deg: np.ndarray, pitch_deg: np.ndarray, yaw_deg: np.ndarray,
                  rng: np.random.Generator, *, field_strength: float = 50.0,
                  inclination_deg: float = 60.0, distortion: Distortion | None = None,
                  noise_rel: float = 0.005, rate_hz: float = 50.0,
                  quantization: float = 0.0, accel_noise: float = 0.02,
                  scenario: str = "custom") -> Recording:
    """A recording along a given attitude trajectory (the builder behind every scenario).

    Parameters
    ----------
    roll_deg, pitch_deg, yaw_deg : array_like, shape (N,)
        True attitude, degrees, ZYX Euler angles of the body-to-world rotation
        (world = magnetic NED, body = FRD).
    rng : numpy.random.Generator
        Source of the noise.
    field_strength : float
        ``F`` in field units (default 50, read as uT).
    inclination_deg : float
        Magnetic inclination, degrees, positive down.
    distortion : Distortion or None
        Sensor distortion; None means :meth:`Distortion.identity`.
    noise_rel : float
        Magnetometer noise: per-axis Gaussian with standard deviation
        ``noise_rel * F * distortion.raw_scale`` raw units.
    rate_hz : float
        Sample rate; ``t_s = arange(N) / rate_hz``.
    quantization : float
        Step (raw units) ``raw`` is rounded to after the noise; 0 = off.
    accel_noise : float
        Per-axis accelerometer noise standard deviation, m/s^2.
    scenario : str
        Name stored in the recording.

    Returns
    -------
    Recording
    """
    _check_common(field_strength, noise_rel, rate_hz, quantization)
    roll, pitch, yaw = np.broadcast_arrays(*(np.atleast_1d(np.asarray(a, dtype=float))
                                             for a in (roll_deg, pitch_deg, yaw_deg)))
    if roll.ndim != 1:
        raise ValueError("attitude angles must be one-dimensional")
    n = roll.shape[0]
    dist = Distortion.identity() if distortion is None else distortion
    rot = _rotations(roll, pitch, yaw)
    field_body = rot.apply(earth_field(field_strength, inclination_deg), inverse=True)
    accel_clean = rot.apply(np.array([0.0, 0.0, -GRAVITY]), inverse=True)
    field_body = np.reshape(field_body, (n, 3))
    accel_clean = np.reshape(accel_clean, (n, 3))
    raw_clean = dist.apply(field_body)
    noise_std = noise_rel * field_strength * dist.raw_scale
    raw = _quantize(raw_clean + rng.normal(0.0, 1.0, (n, 3)) * noise_std, quantization)
    accel = accel_clean + rng.normal(0.0, 1.0, (n, 3)) * accel_noise
    return Recording(
        t_s=np.arange(n) / rate_hz,
        raw=raw,
        raw_clean=raw_clean,
        field_body=field_body,
        accel=accel,
        accel_clean=accel_clean,
        roll_deg=roll,
        pitch_deg=pitch,
        yaw_deg=np.mod(yaw, 360.0),
        field_strength=field_strength,
        distortion=dist,
        scenario=scenario,
        inclination_deg=float(inclination_deg),
        rate_hz=float(rate_hz),
        noise_std_raw=float(noise_std),
        quantization=float(quantization),
    )


# --------------------------------------------------------------------------- scenarios


def _smooth_random(n: int, rng: np.random.Generator, max_abs: float, max_cycles: float,
                   terms: int = 4) -> np.ndarray:
    """Sum of a few random low-frequency sinusoids scaled to a peak in [0.6, 1] max_abs."""
    if max_abs <= 0:
        return np.zeros(n)
    u = np.linspace(0.0, 1.0, n)
    cycles = rng.uniform(0.5, max(max_cycles, 1.0), terms)
    phases = rng.uniform(0.0, 2 * math.pi, terms)
    amps = rng.uniform(0.3, 1.0, terms)
    x = (amps * np.sin(2 * math.pi * np.outer(u, cycles) + phases)).sum(axis=1)
    peak = np.max(np.abs(x))
    if peak <= 0:
        return np.zeros(n)
    return x * (max_abs * rng.uniform(0.6, 1.0) / peak)


def tumble(n: int, rng: np.random.Generator, *, field_strength: float = 50.0,
           inclination_deg: float = 60.0, distortion: Distortion | None = None,
           noise_rel: float = 0.005, rate_hz: float = 50.0, quantization: float = 0.0,
           accel_noise: float = 0.02) -> Recording:
    """Full-sphere coverage: i.i.d. uniformly random orientations (Haar measure).

    Not a physically smooth motion; every sample is an independent attitude. The
    remaining parameters are those of :func:`from_attitude`.
    """
    _check_n(n)
    rot = Rotation.random(n, rng=rng)
    with warnings.catch_warnings():  # gimbal lock is harmless here: R is rebuilt exactly
        warnings.simplefilter("ignore", UserWarning)
        yaw, pitch, roll = rot.as_euler("ZYX", degrees=True).reshape(n, 3).T
    return from_attitude(roll, pitch, yaw, rng, field_strength=field_strength,
                         inclination_deg=inclination_deg, distortion=distortion,
                         noise_rel=noise_rel, rate_hz=rate_hz, quantization=quantization,
                         accel_noise=accel_noise, scenario="tumble")


def figure8(n: int, rng: np.random.Generator, *, field_strength: float = 50.0,
            inclination_deg: float = 60.0, distortion: Distortion | None = None,
            noise_rel: float = 0.005, rate_hz: float = 50.0, quantization: float = 0.0,
            accel_noise: float = 0.02, cycles: float = 5.0, yaw_amp_deg: float = 120.0,
            roll_amp_deg: float = 60.0, pitch_amp_deg: float = 45.0) -> Recording:
    """Hand-held figure-8 motion: good but non-uniform coverage.

    ``yaw = yaw0 + yaw_amp sin(2 pi f t + p1)``, ``roll = roll_amp sin(2 pi sqrt(2) f t
    + p2)``, ``pitch = pitch_amp sin(2 pi phi f t + p3)`` (phi = golden ratio, so the
    three frequencies are incommensurate), with ``f = cycles / duration``, random
    phases and random ``yaw0``. Angles in degrees.

    Parameters
    ----------
    cycles : float
        Number of yaw oscillations over the recording.
    yaw_amp_deg, roll_amp_deg, pitch_amp_deg : float
        Amplitudes, degrees.

    The remaining parameters are those of :func:`from_attitude`.
    """
    _check_n(n)
    u = np.arange(n) / n
    p = rng.uniform(0.0, 2 * math.pi, 3)
    yaw0 = rng.uniform(0.0, 360.0)
    golden = (1.0 + math.sqrt(5.0)) / 2.0
    w = 2 * math.pi * cycles * u
    yaw = yaw0 + yaw_amp_deg * np.sin(w + p[0])
    roll = roll_amp_deg * np.sin(math.sqrt(2.0) * w + p[1])
    pitch = pitch_amp_deg * np.sin(golden * w + p[2])
    return from_attitude(roll, pitch, yaw, rng, field_strength=field_strength,
                         inclination_deg=inclination_deg, distortion=distortion,
                         noise_rel=noise_rel, rate_hz=rate_hz, quantization=quantization,
                         accel_noise=accel_noise, scenario="figure8")


def level_drive(n: int, rng: np.random.Generator, *, turns: float = 5,
                max_tilt_deg: float = 5.0, field_strength: float = 50.0,
                inclination_deg: float = 60.0, distortion: Distortion | None = None,
                noise_rel: float = 0.005, rate_hz: float = 50.0, quantization: float = 0.0,
                accel_noise: float = 0.02, speed_variation: float = 0.3) -> Recording:
    """A ground vehicle driving in circles, nearly level.

    The yaw runs monotonically through ``turns`` full turns (``turns * 360`` degrees
    from the first to the last sample; negative = counter-clockwise) with a smooth
    random turn rate varying by up to ``speed_variation`` around its mean. Roll and
    pitch are smooth random signals with ``|angle| <= max_tilt_deg``.

    Parameters
    ----------
    turns : float
        Number of full turns over the ``n`` samples.
    max_tilt_deg : float
        Bound on ``|roll|`` and ``|pitch|``, degrees.
    speed_variation : float
        Relative variation of the turn rate, in [0, 1).

    The remaining parameters are those of :func:`from_attitude`.
    """
    _check_n(n)
    if not 0 <= speed_variation < 1:
        raise ValueError("speed_variation must be in [0, 1)")
    if max_tilt_deg < 0:
        raise ValueError("max_tilt_deg must be >= 0")
    u = np.linspace(0.0, 1.0, n)
    k = 3
    amps = rng.uniform(0.2, 1.0, k)
    amps *= speed_variation / amps.sum()
    freq = rng.uniform(1.0, max(2.0, 2.0 * abs(turns)), k)
    speed = 1.0 + (amps * np.sin(2 * math.pi * np.outer(u, freq)
                                 + rng.uniform(0, 2 * math.pi, k))).sum(axis=1)
    s = np.cumsum(speed)
    s = (s - s[0]) / (s[-1] - s[0]) if n > 1 else np.zeros(1)
    yaw = rng.uniform(0.0, 360.0) + 360.0 * turns * s
    max_cycles = 2.0 * abs(turns) + 3.0
    roll = _smooth_random(n, rng, max_tilt_deg, max_cycles)
    pitch = _smooth_random(n, rng, max_tilt_deg, max_cycles)
    return from_attitude(roll, pitch, yaw, rng, field_strength=field_strength,
                         inclination_deg=inclination_deg, distortion=distortion,
                         noise_rel=noise_rel, rate_hz=rate_hz, quantization=quantization,
                         accel_noise=accel_noise, scenario="level_drive")


def hemisphere(n: int, rng: np.random.Generator, *, field_strength: float = 50.0,
               inclination_deg: float = 60.0, distortion: Distortion | None = None,
               noise_rel: float = 0.005, rate_hz: float = 50.0, quantization: float = 0.0,
               accel_noise: float = 0.02, max_tilt_deg: float = 80.0) -> Recording:
    """Partial coverage: the body z axis always points into the lower world hemisphere.

    i.i.d. ``roll, pitch ~ U(-max_tilt_deg, max_tilt_deg)``, ``yaw ~ U(0, 360)``
    degrees; with ``max_tilt_deg < 90`` the body z axis has a positive world-down
    component (``cos roll cos pitch > 0``), i.e. the vehicle is never upside down.

    The remaining parameters are those of :func:`from_attitude`.
    """
    _check_n(n)
    if not 0 <= max_tilt_deg < 90:
        raise ValueError("max_tilt_deg must be in [0, 90)")
    roll = rng.uniform(-max_tilt_deg, max_tilt_deg, n)
    pitch = rng.uniform(-max_tilt_deg, max_tilt_deg, n)
    yaw = rng.uniform(0.0, 360.0, n)
    return from_attitude(roll, pitch, yaw, rng, field_strength=field_strength,
                         inclination_deg=inclination_deg, distortion=distortion,
                         noise_rel=noise_rel, rate_hz=rate_hz, quantization=quantization,
                         accel_noise=accel_noise, scenario="hemisphere")


def stationary(n: int, rng: np.random.Generator, *, field_strength: float = 50.0,
               inclination_deg: float = 60.0, distortion: Distortion | None = None,
               noise_rel: float = 0.005, rate_hz: float = 50.0, quantization: float = 0.0,
               accel_noise: float = 0.02,
               attitude_deg: tuple[float, float, float] | None = None) -> Recording:
    """One constant attitude plus noise (degenerate data for negative tests).

    Parameters
    ----------
    attitude_deg : (roll, pitch, yaw) in degrees, or None
        None draws ``roll, pitch ~ U(-10, 10)`` and ``yaw ~ U(0, 360)``.

    The remaining parameters are those of :func:`from_attitude`.
    """
    _check_n(n)
    if attitude_deg is None:
        roll0, pitch0 = rng.uniform(-10.0, 10.0, 2)
        yaw0 = rng.uniform(0.0, 360.0)
    else:
        roll0, pitch0, yaw0 = (float(a) for a in attitude_deg)
    return from_attitude(np.full(n, roll0), np.full(n, pitch0), np.full(n, yaw0), rng,
                         field_strength=field_strength, inclination_deg=inclination_deg,
                         distortion=distortion, noise_rel=noise_rel, rate_hz=rate_hz,
                         quantization=quantization, accel_noise=accel_noise,
                         scenario="stationary")


# --------------------------------------------------------------------------- disturbances


def _with_delta(rec: Recording, delta_raw: np.ndarray, disturbed: np.ndarray | None = None,
                drift: np.ndarray | None = None) -> Recording:
    """New recording with ``delta_raw`` (N, 3) added to raw and raw_clean."""
    raw = _quantize(rec.raw + delta_raw, rec.quantization)
    changes: dict = {"raw": raw, "raw_clean": rec.raw_clean + delta_raw}
    if disturbed is not None:
        changes["disturbed"] = rec.disturbed | disturbed
    if drift is not None:
        changes["offset_drift"] = rec.offset_drift + drift
    return dataclasses.replace(rec, **changes)


def add_burst(rec: Recording, start_s: float, duration_s: float, rel: float = 0.3,
              rng: np.random.Generator | None = None, *,
              direction_world: np.ndarray | None = None) -> Recording:
    """Add a constant external field (e.g. a passing truck, a magnet) during a time window.

    During ``start_s <= t < start_s + duration_s`` a field of magnitude ``rel * F``
    (field units) in a fixed *world* (magnetic NED) direction is added to the field
    the sensor sees, so it enters ``raw`` and ``raw_clean`` through ``k``. It is
    rotated into the body frame with the true attitude of each sample.
    ``field_body`` is unchanged (it stays the Earth-field truth); ``disturbed`` is
    set inside the window.

    Parameters
    ----------
    rec : Recording
    start_s, duration_s : float
        Window in seconds (same time base as ``rec.t_s``); ``duration_s > 0``.
    rel : float
        Magnitude relative to ``F``.
    rng : numpy.random.Generator or None
        When given (and ``direction_world`` is None), a random horizontal direction
        is drawn; otherwise the direction is east ``(0, 1, 0)``, perpendicular to
        the horizontal Earth field (the worst case for heading).
    direction_world : array_like, shape (3,), optional
        Explicit direction in the world frame (normalised here).

    Returns
    -------
    Recording
        A new recording.
    """
    if not duration_s > 0:
        raise ValueError("duration_s must be positive")
    if direction_world is not None:
        d = np.asarray(direction_world, dtype=float).reshape(3)
        norm = np.linalg.norm(d)
        if not norm > 0:
            raise ValueError("direction_world must be non-zero")
        d = d / norm
    elif rng is not None:
        az = rng.uniform(0.0, 2 * math.pi)
        d = np.array([math.cos(az), math.sin(az), 0.0])
    else:
        d = np.array([0.0, 1.0, 0.0])
    mask = (rec.t_s >= start_s) & (rec.t_s < start_s + duration_s)
    delta = np.zeros((len(rec), 3))
    if np.any(mask):
        rot = _rotations(rec.roll_deg[mask], rec.pitch_deg[mask], rec.yaw_deg[mask])
        d_body = np.reshape(rot.apply(d * rel * rec.field_strength, inverse=True), (-1, 3))
        delta[mask] = d_body @ rec.distortion.k.T
    return _with_delta(rec, delta, disturbed=mask)


def add_spikes(rec: Recording, rng: np.random.Generator, rate: float = 0.01,
               rel: float = 2.0) -> Recording:
    """Add random single-sample spikes (glitches).

    Each sample independently, with probability ``rate``, gets a spike of magnitude
    ``rel * F * distortion.raw_scale`` raw units in a uniformly random direction,
    added to ``raw`` and ``raw_clean``; those samples are marked ``disturbed``.

    Returns
    -------
    Recording
        A new recording.
    """
    if not 0 <= rate <= 1:
        raise ValueError("rate must be in [0, 1]")
    n = len(rec)
    mask = rng.random(n) < rate
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    delta = np.where(mask[:, None],
                     dirs * rel * rec.field_strength * rec.distortion.raw_scale, 0.0)
    return _with_delta(rec, delta, disturbed=mask)


def add_offset_drift(rec: Recording, drift_per_s: float | np.ndarray) -> Recording:
    """Add a slow linear drift of the hard-iron offset.

    ``raw`` and ``raw_clean`` get ``drift_per_s * (t - t_0)`` added (raw units;
    scalar or per axis (3,)). ``offset_drift`` records it; ``disturbed`` is not
    changed (drift is a slow model change, not an outlier) and ``distortion``
    keeps the offset at ``t_0``.

    Returns
    -------
    Recording
        A new recording.
    """
    rate = np.broadcast_to(np.asarray(drift_per_s, dtype=float), (3,))
    drift = (rec.t_s - rec.t_s[0])[:, None] * rate
    return _with_delta(rec, drift, drift=drift)


def add_offset_walk(rec: Recording, start_s: float, duration_s: float,
                    total_raw: np.ndarray, end_s: float | None = None) -> Recording:
    """Add an offset that walks linearly from 0 (at ``start_s``) to ``total_raw`` (raw
    units, (3,)) over ``duration_s``, stays there, and is removed at ``end_s`` (None:
    never). A slow, plausible-looking bias (a heater switching on, a poisoning
    peer); ``offset_drift`` records it, ``disturbed`` is not changed.

    Returns
    -------
    Recording
        A new recording.
    """
    if not duration_s > 0:
        raise ValueError("duration_s must be positive")
    total = np.asarray(total_raw, dtype=float).reshape(3)
    frac = np.clip((rec.t_s - start_s) / duration_s, 0.0, 1.0)
    if end_s is not None:
        frac = np.where(rec.t_s >= end_s, 0.0, frac)
    drift = frac[:, None] * total
    return _with_delta(rec, drift, drift=drift)


def concat(*recs: Recording, allow_distortion_change: bool = False) -> Recording:
    """Join recordings in order; time continues.

    Each following part is shifted so that its first sample comes one sample
    period (``1 / rate_hz`` of the part before) after the last sample so far.

    Parameters
    ----------
    *recs : Recording
        At least one; all with the same ``field_strength``.
    allow_distortion_change : bool
        Allow parts with different distortions (e.g. to test re-calibration after
        a change). The result then carries the *last* part's distortion. Apply
        disturbance helpers to the parts before joining them, since they use the
        recording's ``distortion.k``.

    Returns
    -------
    Recording
        ``scenario`` is the parts' names joined by ``+``; scalar metadata other
        than ``field_strength`` come from the last part.
    """
    if not recs:
        raise ValueError("concat needs at least one recording")
    first = recs[0]
    for r in recs[1:]:
        if not math.isclose(r.field_strength, first.field_strength, rel_tol=1e-12):
            raise ValueError("cannot concat recordings with different field_strength")
        if not allow_distortion_change and not _same_distortion(r.distortion, first.distortion):
            raise ValueError("recordings have different distortions "
                             "(pass allow_distortion_change=True)")
    times = []
    t_next: float | None = None
    for r in recs:
        if len(r) == 0:
            times.append(r.t_s)
            continue
        t = r.t_s if t_next is None else r.t_s - r.t_s[0] + t_next
        times.append(t)
        period = 1.0 / r.rate_hz if math.isfinite(r.rate_hz) else 0.0
        t_next = float(t[-1]) + period
    last = recs[-1]

    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(r, name) for r in recs])

    return dataclasses.replace(
        last,
        t_s=np.concatenate(times),
        raw=cat("raw"), raw_clean=cat("raw_clean"), field_body=cat("field_body"),
        accel=cat("accel"), accel_clean=cat("accel_clean"),
        roll_deg=cat("roll_deg"), pitch_deg=cat("pitch_deg"), yaw_deg=cat("yaw_deg"),
        disturbed=cat("disturbed"), offset_drift=cat("offset_drift"),
        scenario="+".join(r.scenario for r in recs),
    )


# --------------------------------------------------------------------------- gyroscope


@dataclass(frozen=True, eq=False)
class GyroSignal:
    """A simulated gyroscope along a recording's attitude (all arrays read-only).

    Attributes
    ----------
    rate_clean : numpy.ndarray, shape (N, 3)
        True body rate, rad/s, FRD: the constant rate that turns the attitude of
        sample ``i - 1`` into that of sample ``i`` over one sample period
        (``R_i = R_(i-1) Exp(w_i dt)``); row 0 repeats row 1.
    rate : numpy.ndarray, shape (N, 3)
        Measured rate ``rate_clean + bias + noise``, rad/s.
    bias : numpy.ndarray, shape (N, 3)
        Bias at each sample, rad/s (initial bias plus random walk).
    noise_rad_s : float
        Per-sample standard deviation of the white rate noise, rad/s.
    """

    rate_clean: np.ndarray
    rate: np.ndarray
    bias: np.ndarray
    noise_rad_s: float

    def __post_init__(self) -> None:
        n = np.asarray(self.rate_clean).shape[0]
        for name in ("rate_clean", "rate", "bias"):
            object.__setattr__(self, name, _readonly(getattr(self, name), (n, 3)))


def gyro_signal(rec: Recording, rng: np.random.Generator, *,
                bias_sigma_rad_s: float = 0.01, noise_rad_s: float = 0.002,
                bias_walk_rad_s_rt_s: float = 1e-4) -> GyroSignal:
    """A MEMS-like gyroscope along ``rec``'s true attitude (``rec`` is not changed).

    Only meaningful for smooth motions (figure-8, level drive, stationary): for
    i.i.d. attitudes (tumble, hemisphere) the rate between samples is not physical.

    Parameters
    ----------
    rec : Recording
        Its ``roll_deg, pitch_deg, yaw_deg`` and ``t_s`` give the true rates.
    rng : numpy.random.Generator
        Source of the bias and noise (a separate generator keeps ``rec`` and the
        other outputs of the simulator exactly as they were).
    bias_sigma_rad_s : float
        Initial bias per axis ~ N(0, bias_sigma_rad_s^2), rad/s (0.01 rad/s is
        about 0.6 deg/s, a MEMS gyro after its turn-on calibration).
    noise_rad_s : float
        White noise per axis and sample, rad/s (0.002 at 50 Hz is a density of
        about 0.016 deg/s/sqrt(Hz)).
    bias_walk_rad_s_rt_s : float
        Bias random walk, rad/s per sqrt(s).
    """
    n = len(rec)
    if n < 2:
        raise ValueError("a gyro signal needs at least two samples")
    for name, v in (("bias_sigma_rad_s", bias_sigma_rad_s), ("noise_rad_s", noise_rad_s),
                    ("bias_walk_rad_s_rt_s", bias_walk_rad_s_rt_s)):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be >= 0, got {v!r}")
    rot = _rotations(rec.roll_deg, rec.pitch_deg, rec.yaw_deg)
    dt = np.diff(rec.t_s)
    if not np.all(dt > 0):
        raise ValueError("sample times must increase")
    step = (rot[:-1].inv() * rot[1:]).as_rotvec()
    clean = np.empty((n, 3))
    clean[1:] = step / dt[:, None]
    clean[0] = clean[1]
    walk = np.zeros((n, 3))
    walk[1:] = np.cumsum(rng.normal(0.0, 1.0, (n - 1, 3)) * np.sqrt(dt)[:, None], axis=0)
    bias = rng.normal(0.0, bias_sigma_rad_s, 3) + bias_walk_rad_s_rt_s * walk
    rate = clean + bias + rng.normal(0.0, noise_rad_s, (n, 3))
    return GyroSignal(rate_clean=clean, rate=rate, bias=bias, noise_rad_s=float(noise_rad_s))


# --------------------------------------------------------------------------- heading


def _roll_pitch_deg(accel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Roll and pitch (degrees) from specific force (m/s^2, FRD), per CONVENTIONS.md."""
    f = np.asarray(accel, dtype=float)
    roll = np.arctan2(-f[..., 1], -f[..., 2])
    pitch = np.arctan2(f[..., 0], np.hypot(f[..., 1], f[..., 2]))
    return np.degrees(roll), np.degrees(pitch)


def _heading_deg(m: np.ndarray, roll_deg: np.ndarray, pitch_deg: np.ndarray) -> np.ndarray:
    """Tilt-compensated magnetic heading in [0, 360) degrees, per CONVENTIONS.md.

    ``m`` is the (calibrated) field in the body frame FRD, any unit.
    """
    m = np.asarray(m, dtype=float)
    r = np.radians(roll_deg)
    p = np.radians(pitch_deg)
    mx, my, mz = m[..., 0], m[..., 1], m[..., 2]
    hx = mx * np.cos(p) + my * np.sin(r) * np.sin(p) + mz * np.cos(r) * np.sin(p)
    hy = my * np.cos(r) - mz * np.sin(r)
    return np.mod(np.degrees(np.arctan2(-hy, hx)), 360.0)


def _wrap180(deg: np.ndarray) -> np.ndarray:
    """Wrap angles (degrees) to (-180, 180]."""
    return 180.0 - np.mod(180.0 - np.asarray(deg, dtype=float), 360.0)


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Proper rotation R minimising sum |R src_i - dst_i|^2 (rows are vectors)."""
    u, _, vt = np.linalg.svd(src.T @ dst)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    d = 1.0 if d == 0 else d
    return vt.T @ np.diag([1.0, 1.0, d]) @ u.T


@dataclass(frozen=True, eq=False)
class HeadingError:
    """Heading error left by a calibration (see :func:`heading_error_deg`).

    Attributes
    ----------
    rms_deg, max_deg, mean_deg : float
        RMS, maximum of the absolute value, and signed mean of the error over the
        used samples, degrees.
    per_sample_deg : numpy.ndarray, shape (N,)
        Error of every sample (computed heading - true yaw) wrapped to (-180, 180],
        degrees; also for samples not used in the statistics.
    rotation : numpy.ndarray, shape (3, 3)
        The best-fit rotation R* applied to the corrected field before computing
        the heading (I for a calibration without rotation ambiguity).
    used : numpy.ndarray of bool, shape (N,)
        Samples that entered R* and the statistics.
    """

    rms_deg: float
    max_deg: float
    mean_deg: float
    per_sample_deg: np.ndarray
    rotation: np.ndarray
    used: np.ndarray


def heading_error_deg(offset: np.ndarray, matrix: np.ndarray, rec: Recording, *,
                      use_clean: bool = True, exclude_disturbed: bool = True) -> HeadingError:
    """Heading error of a calibration alone, against the recording's truth.

    1. ``c = matrix @ (raw - offset)`` with ``raw = rec.raw_clean`` (or ``rec.raw``
       when ``use_clean`` is False).
    2. R* = the proper rotation (Kabsch/SVD, det = +1) minimising
       ``sum |R c_i/|c_i| - h_i/|h_i||^2`` with ``h = rec.field_body``: magnetometer
       data determine a calibration only up to such a rotation, so it is removed.
    3. The tilt-compensated heading of ``R* c`` with the *true* roll and pitch
       (``rec.roll_deg``, ``rec.pitch_deg``) is compared to ``rec.yaw_deg``.

    Parameters
    ----------
    offset : array_like, shape (3,)
        Raw units.
    matrix : array_like, shape (3, 3)
        Field units per raw unit.
    rec : Recording
    use_clean : bool
        Evaluate on the noise-free raw readings (isolates the calibration error).
    exclude_disturbed : bool
        Leave samples marked ``disturbed`` out of R* and the statistics (they still
        get a per-sample error).

    Returns
    -------
    HeadingError

    Notes
    -----
    With only one field direction (a stationary recording) R* is not unique; any
    rotation mapping the direction onto the truth gives the same headings for
    noise-free data.
    """
    offset = np.asarray(offset, dtype=float).reshape(3)
    matrix = np.asarray(matrix, dtype=float).reshape(3, 3)
    raw = rec.raw_clean if use_clean else rec.raw
    c = (raw - offset) @ matrix.T
    used = ~rec.disturbed if exclude_disturbed else np.ones(len(rec), bool)
    if not np.any(used):
        raise ValueError("no samples to evaluate (all disturbed)")
    cn = np.linalg.norm(c, axis=1, keepdims=True)
    hn = np.linalg.norm(rec.field_body, axis=1, keepdims=True)
    if np.any(cn[used] <= 0) or not np.all(np.isfinite(c[used])):
        raise ValueError("corrected field is zero or not finite")
    rot = _kabsch((c / cn)[used], (rec.field_body / hn)[used])
    heading = _heading_deg(c @ rot.T, rec.roll_deg, rec.pitch_deg)
    err = _wrap180(heading - rec.yaw_deg)
    e = err[used]
    return HeadingError(
        rms_deg=float(np.sqrt(np.mean(e**2))),
        max_deg=float(np.max(np.abs(e))),
        mean_deg=float(np.mean(e)),
        per_sample_deg=_readonly(err),
        rotation=_readonly(rot),
        used=_readonly(used, dtype=bool),
    )


def field_spread(offset: np.ndarray, matrix: np.ndarray, raw: np.ndarray) -> float:
    """Relative spread of the corrected field magnitude.

    Parameters
    ----------
    offset : array_like, shape (3,)
        Raw units.
    matrix : array_like, shape (3, 3)
        Field units per raw unit.
    raw : array_like, shape (N, 3)
        Raw readings.

    Returns
    -------
    float
        ``std(|c|) / mean(|c|)`` (population std) with ``c = matrix @ (raw - offset)``;
        0 for a perfect calibration of noise-free data.
    """
    c = (np.asarray(raw, dtype=float) - np.asarray(offset, dtype=float).reshape(3)) @ \
        np.asarray(matrix, dtype=float).reshape(3, 3).T
    mag = np.linalg.norm(c, axis=1)
    return float(np.std(mag) / np.mean(mag))
