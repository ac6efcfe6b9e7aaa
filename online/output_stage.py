"""The output stage: attitude, heading, a per-sample heading uncertainty and a disturbance flag.

One call per magnetometer sample (:meth:`HeadingOutputStage.update`), with the
field already corrected by the calibration in force and rotated into the body
frame (``Calibration.apply_body``), and the latest accelerometer and gyro samples
(or None). It returns a :class:`HeadingEstimate`.

How the attitude is found (``HeadingEstimate.source``):

- GYRO: an error-state Kalman filter (``online.attitude``) integrates the gyro,
  takes the accelerometer only while it measures gravity and the magnetometer
  (azimuth, and dip against the reference) only while the sample is not
  disturbed, compared with the attitude ``mag_delay_s`` before and with the
  calibration's error taken as correlated over ``mag_error_correlation_deg`` of
  turn (so it is averaged over attitudes, not followed); through a flagged
  disturbance it coasts on the gyro. Heading = the filter's heading.
- ACCEL: no gyro: roll and pitch from the specific force (``CONVENTIONS.md``),
  whose sigma grows with the dynamic acceleration (``| |f| - g |`` and the jerk);
  heading = atan2(-h_y, h_x) of this sample.
- LEVEL: neither: roll = pitch = 0 with the stated ``level_tilt_sigma_deg``.

The uncertainty combines (``docs/uncertainty.md``): the calibration's covariance
propagated at this sample's field (hence its attitude), the alignment's, the
measurement noise at this attitude (through the horizontal field), the tilt's
(through the heading's tilt derivatives) or the filter's covariance, and the
disturbance. Disturbance checks (``DisturbanceReason``): field magnitude and dip
against the reference field, and, with a gyro, the innovation against the
gyro-propagated heading.

Pure computation: numpy, scipy and filterpy; no I/O, no clocks, no logging set-up.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from .attitude import GRAVITY_M_S2, AttitudeConfig, AttitudeFilter, euler_zyx_rad
from .types import Calibration
from .uncertainty import (
    CalibrationSpread,
    alignment_covariance,
    heading_gradient,
    restricted_covariance,
)

__all__ = [
    "AttitudeSource",
    "DisturbanceReason",
    "HeadingEstimate",
    "HeadingOutputStage",
    "OutputStageConfig",
    "ReferenceField",
    "UncertaintyParts",
]


class AttitudeSource(enum.StrEnum):
    """Where the sample's roll, pitch and heading come from."""

    GYRO = "gyro"    # gyro-aided filter
    ACCEL = "accel"  # accelerometer tilt of this sample, magnetic heading
    LEVEL = "level"  # taken as level (no accelerometer), magnetic heading


class DisturbanceReason(enum.StrEnum):
    """Why a sample is flagged disturbed (the first check that fired)."""

    NONE = "none"
    MAGNITUDE = "magnitude"    # |m| off the reference field strength
    DIP = "dip"                # the field's dip off the reference inclination
    INNOVATION = "innovation"  # the magnetic heading off the gyro-propagated one


@dataclass(frozen=True, slots=True)
class ReferenceField:
    """The field the samples are checked against.

    field_strength: F in the unit of the corrected field (the calibration's F, or
    the World Magnetic Model's at the configured location in the same unit).
    inclination_deg: dip below the horizontal, deg, positive down; None: taken from
    the calibration's alignment record (``alignment.dip_deg``), else learnt from
    the first undisturbed samples.
    """

    field_strength: float
    inclination_deg: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.field_strength) and self.field_strength > 0):
            raise ValueError(f"reference field_strength must be positive, got "
                             f"{self.field_strength!r}")
        inc = self.inclination_deg
        if inc is not None and not (math.isfinite(inc) and -90.0 < inc < 90.0):
            raise ValueError(f"reference inclination_deg must be in (-90, 90), got {inc!r}")


@dataclass(frozen=True, slots=True)
class OutputStageConfig:
    """Thresholds and noise figures of :class:`HeadingOutputStage` (units in the names)."""

    #: Attitude filter noise settings (used when a gyro is there).
    attitude: AttitudeConfig = AttitudeConfig()
    #: Without an accelerometer the vehicle is taken as level with this 1-sigma tilt
    #: per axis, deg (a car on roads: a few degrees; set it for the vehicle).
    level_tilt_sigma_deg: float = 5.0
    #: Accelerometer white noise per axis (1 sigma), m/s^2 (set it for the sensor).
    accel_noise_m_s2: float = 0.03
    #: Dynamic-acceleration inflation. | |f| - g | sees an acceleration across
    #: gravity only at second order: the acceleration a_h that, across g, changes
    #: |f| by delta is sqrt(2 g delta + delta^2), and it tilts f by atan(a_h / g).
    #: delta is taken after subtracting ``accel_noise_sigmas`` noise sigmas; the
    #: tilt sigma gets this factor times atan(a_h / g).
    accel_dynamic_factor: float = 1.0
    #: Noise sigmas subtracted from | |f| - g | before it counts as acceleration.
    accel_noise_sigmas: float = 2.0
    #: Jerk inflation: the tilt sigma grows by this factor times | |f_k| - |f_(k-1)| | / g
    #: (rad); the change of the magnitude, since a rotation alone turns f.
    accel_jerk_factor: float = 1.0
    #: With a gyro the accelerometer is fused only when | |f| - g | is below this, m/s^2.
    accel_gravity_gate_m_s2: float = 0.5
    #: ... and the change of |f| from the previous sample is below this, m/s^2.
    accel_jerk_gate_m_s2: float = 1.0
    #: Distance of the accelerometer from the centre of rotation, m (1 sigma):
    #: turning at w (rad/s) with angular acceleration dw/dt, it senses about
    #: |w|^2 r + |dw/dt| r besides gravity; that goes into the noise of the update.
    accel_lever_arm_m: float = 0.05
    #: With a gyro, the accelerometer is fused only when its NEES (3 degrees of
    #: freedom) against the predicted gravity is below this (16.3: 99.9 %).
    accel_gate_nees: float = 16.3
    #: Without an estimated alignment, 1-sigma misalignment per axis of the
    #: magnetometer to the body, deg.
    unaligned_sigma_deg: float = 1.0
    #: 1-sigma of the soft-iron entries a restricted model (PLANE, SPHERE) does not
    #: fit, relative (a magnetometer's cross-axis terms and scale spread: 0.05-0.2).
    restricted_soft_iron_sigma_rel: float = 0.1
    #: Inclination taken for a restricted model's "attitudes seen" when no
    #: reference dip is known, deg.
    default_inclination_deg: float = 60.0
    #: Magnitude check: flagged when | |m| - F | exceeds this many sigma of |m| ...
    magnitude_gate_sigmas: float = 4.0
    #: ... and this fraction of F (calibration and model error floor), relative.
    magnitude_gate_floor_rel: float = 0.02
    #: With a gyro, the innovation against the gyro-propagated heading is the
    #: primary check; the magnitude check's floor is then this (relative): a
    #: local field that differs by a few % without turning the heading is not
    #: worth coasting on the gyro for.
    gyro_magnitude_floor_rel: float = 0.05
    #: ... and the dip check's floor, deg.
    gyro_dip_floor_deg: float = 5.0
    #: Dip check: flagged when the dip is off by more than this many sigma ...
    dip_gate_sigmas: float = 4.0
    #: ... and more than this, deg.
    dip_gate_floor_deg: float = 2.0
    #: Undisturbed samples the dip reference is learnt from when none is given.
    dip_learn_samples: int = 200
    #: Gyro innovation check: flagged beyond this many sigma of the innovation.
    innovation_gate_sigmas: float = 4.0
    #: A flagged sample's heading sigma grows by this factor times the heading
    #: error a disturbance of the observed size could cause (no gyro to coast on).
    disturbance_inflation: float = 1.0
    #: The filter coasts at most this long, s; then it takes the magnetometer again
    #: (a "disturbance" that lasts is a changed field or a filter that went wrong).
    max_coast_s: float = 20.0
    #: The calibration's (and alignment's) heading error is not white: it is a
    #: function of the attitude, the same for every sample until the sensor has
    #: turned by about this angle, deg. The filter takes it as white noise with
    #: the same low-frequency power (variance x correlation time), so it averages
    #: it over the attitudes it sees instead of following it sample by sample.
    mag_error_correlation_deg: float = 60.0
    #: ... and the correlation time is at most this, s (at rest) ...
    mag_error_correlation_max_s: float = 5.0
    #: ... and at least this, s, however fast the turn: a disturbance from
    #: the surroundings stays while the sensor is near it, whatever its attitude.
    mag_error_correlation_min_s: float = 3.0
    #: 1-sigma timing error between the magnetometer and gyro samples, s: turning at
    #: |w| rad/s it turns the field by |w| times this (a MEMS magnetometer's own
    #: output filter and sampling skew: a few ms).
    mag_timing_sigma_s: float = 0.005
    #: After ``max_coast_s`` of coasting, the magnetometer heading is taken again
    #: only once the field has passed the magnitude and dip checks for this long, s.
    coast_reset_consistent_s: float = 2.0
    #: The magnetometer's delay behind the gyro, s (its output filter and read-out):
    #: each field sample is compared with the attitude this long before. 0: none.
    #: It can be found from the recording alone: the lag that best matches the
    #: change of the field with -w x m (the BROAD IMU: 3 samples, 10.5 ms).
    mag_delay_s: float = 0.0
    #: With a gyro, fuse the field's dip against the reference inclination too
    #: (it corrects the tilt across the field; see ``AttitudeFilter.dip_innovation``).
    fuse_dip: bool = True

    def __post_init__(self) -> None:
        for name in ("level_tilt_sigma_deg", "accel_noise_m_s2", "accel_gravity_gate_m_s2",
                     "accel_jerk_gate_m_s2", "unaligned_sigma_deg", "magnitude_gate_sigmas",
                     "magnitude_gate_floor_rel", "dip_gate_sigmas", "dip_gate_floor_deg",
                     "innovation_gate_sigmas", "max_coast_s", "restricted_soft_iron_sigma_rel",
                     "gyro_magnitude_floor_rel", "gyro_dip_floor_deg", "accel_gate_nees",
                     "accel_lever_arm_m", "mag_error_correlation_deg",
                     "mag_error_correlation_max_s", "coast_reset_consistent_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"output.{name}: must be a positive number, got {v!r}")
        for name in ("accel_dynamic_factor", "accel_jerk_factor", "disturbance_inflation",
                     "mag_timing_sigma_s", "mag_error_correlation_min_s", "mag_delay_s",
                     "accel_noise_sigmas"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"output.{name}: must be a number >= 0, got {v!r}")
        if not (isinstance(self.dip_learn_samples, int) and self.dip_learn_samples >= 1):
            raise ValueError(f"output.dip_learn_samples: must be an integer >= 1, got "
                             f"{self.dip_learn_samples!r}")


@dataclass(frozen=True, slots=True)
class UncertaintyParts:
    """The 1-sigma heading parts of a sample, deg (combined as a root sum of squares)."""

    calibration_deg: float
    alignment_deg: float
    noise_deg: float     # white magnetometer noise (ACCEL/LEVEL); 0 with GYRO (in filter_deg)
    tilt_deg: float      # tilt sigma through the heading's tilt derivative (ACCEL/LEVEL)
    filter_deg: float    # the attitude filter's heading sigma (GYRO)
    disturbance_deg: float


@dataclass(frozen=True, slots=True, eq=False)
class HeadingEstimate:
    """One output sample.

    heading_deg: magnetic heading in [0, 360) (None before a calibration is in
    force); uncertainty_deg: its total 1-sigma; disturbed: the sample's field
    disagrees with the reference or the gyro-propagated heading (``reason`` says
    which check); roll_deg, pitch_deg: the attitude used; field_covariance: (3, 3)
    covariance of the compensated body field in the unit of F squared (None
    without a calibration); level_assumed: no accelerometer and no gyro tilt.
    """

    t_s: float
    heading_deg: float | None
    uncertainty_deg: float | None
    disturbed: bool
    roll_deg: float
    pitch_deg: float
    field_covariance: np.ndarray | None
    source: AttitudeSource
    reason: DisturbanceReason = DisturbanceReason.NONE
    level_assumed: bool = False
    parts: UncertaintyParts | None = None

    def __post_init__(self) -> None:
        if self.field_covariance is not None:
            c = np.array(self.field_covariance, dtype=float).reshape(3, 3)
            c.setflags(write=False)
            object.__setattr__(self, "field_covariance", c)


#: Recent samples kept for ``mag_delay_s`` (at 1 kHz: 64 ms of delay at most).
_PAST_SAMPLES = 64


def _deg(rad: float) -> float:
    return rad * (180.0 / math.pi)


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class HeadingOutputStage:
    """Per-sample attitude, heading, uncertainty and disturbance flag; see the module doc.

    Parameters
    ----------
    config : the thresholds.
    reference : the field to check against; None: the calibration's F (and its dip,
        else a learnt one).
    """

    def __init__(self, config: OutputStageConfig | None = None,
                 reference: ReferenceField | None = None) -> None:
        self.config = config or OutputStageConfig()
        self.reference = reference
        self.calibration: Calibration | None = None
        self._spread = CalibrationSpread.none()
        self._filter = AttitudeFilter(self.config.attitude)
        self._t: float | None = None
        self._last_accel: np.ndarray | None = None
        self._dip_sum = 0.0
        self._dip_n = 0
        self._coast_since: float | None = None
        self._field_ok_since: float | None = None
        #: (t_s, gyro step) of the recent samples, for a lagging magnetometer
        self._past: deque[tuple[float, np.ndarray]] = deque(maxlen=_PAST_SAMPLES)
        self._new_calibration = False
        self._last_gyro: np.ndarray | None = None
        self.n_disturbed = 0
        self.n_coast_resets = 0

    # ------------------------------------------------------------ set-up
    def set_calibration(self, cal: Calibration | None,
                        spread: CalibrationSpread | None = None) -> None:
        """Take the calibration in force (and its spread: None = taken as exact)."""
        if cal is not self.calibration:
            self._dip_sum, self._dip_n = 0.0, 0
            # a new calibration moves every field a little: that step is not a
            # disturbance, so the filter takes the next clean sample's heading anew
            self._new_calibration = self.calibration is not None and cal is not None
        self.calibration = cal
        self._spread = spread if spread is not None else CalibrationSpread.none()

    def _reference_dip_deg(self) -> float | None:
        ref = self.reference
        if ref is not None and ref.inclination_deg is not None:
            return ref.inclination_deg
        cal = self.calibration
        if cal is not None and cal.alignment is not None:
            al = cal.extra.get("alignment")
            if al is not None and al.get("dip_deg") is not None:
                return float(al["dip_deg"])
        if self._dip_n >= self.config.dip_learn_samples:
            return self._dip_sum / self._dip_n
        return None

    # ------------------------------------------------------------ per sample
    def update(self, t_s: float, field_body: np.ndarray | None,
               accel: np.ndarray | None = None, gyro: np.ndarray | None = None
               ) -> HeadingEstimate:
        """One magnetometer sample.

        t_s: time in s. field_body: ``calibration.apply_body(raw)`` (unit of F,
        FRD) or None before a calibration. accel: specific force m/s^2 FRD or None.
        gyro: body rates rad/s FRD over the interval since the previous call, or None.
        """
        cfg = self.config
        dt = 0.0 if self._t is None else max(t_s - self._t, 0.0)
        self._t = t_s
        f = None if accel is None else np.asarray(accel, dtype=float)
        jerk = 0.0
        if f is not None and self._last_accel is not None:
            # change of |f|, not of f: a rotation turns f without any acceleration
            jerk = abs(float(np.linalg.norm(f)) - float(np.linalg.norm(self._last_accel)))
        if f is not None:
            self._last_accel = f
        filt = self._filter
        use_gyro = gyro is not None
        if use_gyro and filt.initialised:
            filt.predict(np.asarray(gyro, dtype=float), dt)
        cal = self.calibration
        if field_body is None or cal is None:
            if use_gyro and filt.initialised:
                h, p, r = filt.euler()
                return HeadingEstimate(t_s, None, None, False, _deg(r), _deg(p), None,
                                       AttitudeSource.GYRO)
            roll, pitch = self._tilt(f)
            return HeadingEstimate(t_s, None, None, False, _deg(roll), _deg(pitch), None,
                                   AttitudeSource.ACCEL if f is not None else AttitudeSource.LEVEL,
                                   level_assumed=f is None)
        m = np.asarray(field_body, dtype=float)
        f_strength = cal.field_strength if self.reference is None else self.reference.field_strength
        # ---- field covariance: calibration (mag axes -> body), alignment, noise
        a = cal.alignment
        c = m if a is None else a.T @ m
        s_cal = self._spread.covariance(c)
        if self._spread.d.shape[0] == 0 and cal.heading_uncertainty_deg is not None:
            # no spread (e.g. a calibration loaded from a record): its per-calibration
            # heading uncertainty stands in, as a field error across the horizontal field
            h_sig = math.radians(cal.heading_uncertainty_deg) * math.hypot(float(c[0]), float(c[1]))
            s_cal = np.diag([h_sig * h_sig, h_sig * h_sig, 0.0])
        dip_ref = self._reference_dip_deg()
        s_cal = s_cal + restricted_covariance(
            cal, c, cfg.default_inclination_deg if dip_ref is None else dip_ref,
            cfg.restricted_soft_iron_sigma_rel)
        if a is not None:
            s_cal = a @ s_cal @ a.T
        s_al = alignment_covariance(cal, m, cfg.unaligned_sigma_deg)
        sigma_n = max(cal.quality.fit_error, 1e-6) * cal.field_strength
        s_sys = s_cal + s_al
        # ---- attitude
        if use_gyro:
            est = self._gyro_sample(t_s, m, f, jerk, s_cal, s_al, s_sys, sigma_n, f_strength,
                                    gyro, dt)
            self._last_gyro = np.asarray(gyro, dtype=float)
            return est
        roll, pitch = self._tilt(f)
        sig_tilt = self._tilt_sigma(f, jerk)
        psi, g_m, g_r, g_p, h_h = heading_gradient(m, roll, pitch)
        var_cal = float(g_m @ s_cal @ g_m)
        var_al = float(g_m @ s_al @ g_m)
        var_n = sigma_n**2 * float(g_m @ g_m)
        var_tilt = (g_r * g_r + g_p * g_p) * sig_tilt**2
        down = None if f is None else -f / max(float(np.linalg.norm(f)), 1e-12)
        reason, excess = self._check(m, down, sigma_n, s_sys, f_strength, sig_tilt)
        var_dist = 0.0
        cov = s_sys + np.eye(3) * sigma_n**2
        if reason is not DisturbanceReason.NONE:
            # the field is off by at least `excess`; in the worst direction that
            # turns the heading by atan(excess / h)
            d_rad = math.atan2(excess, max(h_h, 1e-12)) * cfg.disturbance_inflation
            var_dist = d_rad * d_rad
            cov = cov + np.eye(3) * excess**2
            self.n_disturbed += 1
        elif down is not None and f is not None:
            self._learn_dip(m, down, abs(float(np.linalg.norm(f)) - GRAVITY_M_S2))
        total = math.sqrt(var_cal + var_al + var_n + var_tilt + var_dist)
        parts = UncertaintyParts(_deg(math.sqrt(var_cal)), _deg(math.sqrt(var_al)),
                                 _deg(math.sqrt(var_n)), _deg(math.sqrt(var_tilt)), 0.0,
                                 _deg(math.sqrt(var_dist)))
        return HeadingEstimate(
            t_s, _deg(psi) % 360.0, _deg(total), reason is not DisturbanceReason.NONE,
            _deg(roll), _deg(pitch), cov,
            AttitudeSource.ACCEL if f is not None else AttitudeSource.LEVEL, reason,
            level_assumed=f is None, parts=parts,
        )

    # ------------------------------------------------------------ gyro path
    def _gyro_sample(self, t_s: float, m: np.ndarray, f: np.ndarray | None, jerk: float,
                     s_cal: np.ndarray, s_al: np.ndarray, s_sys: np.ndarray, sigma_n: float,
                     f_strength: float, gyro_rad_s: np.ndarray, dt: float) -> HeadingEstimate:
        cfg = self.config
        filt = self._filter
        if not filt.initialised:
            roll, pitch = self._tilt(f)
            psi, g_m, _, _, _ = heading_gradient(m, roll, pitch)
            tilt_sigma = math.radians(cfg.attitude.initial_tilt_sigma_deg if f is not None
                                      else cfg.attitude.initial_level_sigma_deg)
            filt.initialise(roll, pitch, psi, tilt_sigma=tilt_sigma,
                            heading_sigma=math.radians(10.0))
        # accelerometer: only while it measures gravity
        if f is not None:
            dyn = abs(float(np.linalg.norm(f)) - GRAVITY_M_S2)
            if dyn <= cfg.accel_gravity_gate_m_s2 and jerk <= cfg.accel_jerk_gate_m_s2:
                a_h = cfg.accel_dynamic_factor * self._across_g(dyn)
                w = np.asarray(gyro_rad_s, dtype=float)
                w2 = float(w @ w)
                dw = 0.0 if self._last_gyro is None or dt <= 0 else float(
                    np.linalg.norm(w - self._last_gyro)) / dt
                a_rot = cfg.accel_lever_arm_m * (w2 + dw)
                sig = math.sqrt(cfg.accel_noise_m_s2**2 + a_h * a_h + a_rot * a_rot
                                + (cfg.accel_jerk_factor * jerk) ** 2)
                filt.update_accel(f, sig, cfg.accel_gate_nees)
        if cfg.mag_delay_s > 0.0:
            self._past.append((t_s, filt.last_step))
        r = self._delayed_rotation(t_s)
        heading, pitch, roll = euler_zyx_rad(r)
        down = r[2, :]  # world z (down) in body axes
        p = filt.covariance
        tilt_var = 0.5 * float(p[0, 0] + p[1, 1])
        _, g_m, _, _, h_h = heading_gradient(m, roll, pitch)
        var_white = sigma_n**2 * float(g_m @ g_m)
        # a magnetometer sampled a little apart from the gyro sees the field of a
        # slightly different attitude: |w| times the timing error, rad
        w_b = np.asarray(gyro_rad_s, dtype=float) - filt.bias
        var_white += float(w_b @ w_b) * cfg.mag_timing_sigma_s**2
        reason, excess = self._check(m, down, sigma_n, s_sys, f_strength, math.sqrt(tilt_var),
                                     gyro=True)
        if reason is DisturbanceReason.NONE:
            if self._field_ok_since is None:
                self._field_ok_since = t_s
        else:
            self._field_ok_since = None
        # magnetometer heading: innovation check against the gyro-propagated heading
        phi, h = filt.heading_innovation(m, r)
        var_sys = float(g_m @ s_sys @ g_m)
        s_innov = filt.heading_variance_of(h) + var_white + var_sys
        if reason is DisturbanceReason.NONE and self._new_calibration:
            psi_m = heading_gradient(m, roll, pitch)[0] + self._delay_turn(heading)
            filt.reset_heading(psi_m, math.sqrt(var_white + var_sys))
            self._new_calibration = False
            r = self._delayed_rotation(t_s)
            phi, h = filt.heading_innovation(m, r)
        elif reason is DisturbanceReason.NONE and abs(phi) > cfg.innovation_gate_sigmas * math.sqrt(
                s_innov):
            reason = DisturbanceReason.INNOVATION
            excess = max(excess, abs(math.sin(phi)) * h_h)
        if reason is DisturbanceReason.NONE:
            # the calibration's error is averaged over the attitudes seen (see
            # mag_error_correlation_deg); the alignment's is one rotation for every
            # attitude, so it is not averaged: it is added to the published sigma
            var_c = float(g_m @ s_cal @ g_m)
            n_corr = self._correlation_samples(gyro_rad_s, dt)
            sig_h = math.sqrt(var_white + var_c * n_corr)
            dip_ref = self._reference_dip_deg()
            if not cfg.fuse_dip or dip_ref is None:
                filt.update_heading(phi, h, sig_h)
            else:
                # the dip holds the tilt across the field (the accelerometer rarely
                # measures gravity alone under handheld motion); its noise: the
                # field's white noise and calibration error across |m|, averaged alike
                nm = float(np.linalg.norm(m))
                var_dw = (sigma_n / nm) ** 2 + float(w_b @ w_b) * cfg.mag_timing_sigma_s**2
                u = m / nm
                var_dc = max(float(np.trace(s_cal)) - float(u @ s_cal @ u), 0.0) / (2.0 * nm * nm)
                z_dip, h_dip = filt.dip_innovation(m, math.radians(dip_ref), r)
                filt.update_heading_and_dip(phi, h, sig_h, z_dip, h_dip,
                                            math.sqrt(var_dw + var_dc * n_corr))
            self._coast_since = None
            if f is not None:
                self._learn_dip(m, down, abs(float(np.linalg.norm(f)) - GRAVITY_M_S2))
        else:
            self.n_disturbed += 1
            if self._coast_since is None:
                self._coast_since = t_s
            elif (t_s - self._coast_since > cfg.max_coast_s and self._field_ok_since is not None
                  and t_s - self._field_ok_since >= cfg.coast_reset_consistent_s):
                # the field has its reference magnitude and dip again for a while, yet
                # the heading still disagrees: the filter went wrong (a disturbance
                # the checks did not see bent it), so take the magnetometer again.
                # While the field itself is off (a magnet attached), the filter
                # keeps coasting however long that lasts, its sigma growing.
                psi_m = heading_gradient(m, roll, pitch)[0] + self._delay_turn(heading)
                filt.reset_heading(psi_m, math.sqrt(var_white + var_sys))
                self._coast_since = None
                self.n_coast_resets += 1
        heading, pitch, roll = filt.euler()
        j = _yaw_jacobian(filt.rotation)
        var_filter = float(j @ filt.covariance[0:3, 0:3] @ j)
        var_cal = float(g_m @ s_cal @ g_m)
        var_al = float(g_m @ s_al @ g_m)
        total = math.sqrt(var_filter + var_al)
        cov = s_sys + np.eye(3) * sigma_n**2
        if reason is not DisturbanceReason.NONE:
            cov = cov + np.eye(3) * excess**2
        parts = UncertaintyParts(_deg(math.sqrt(var_cal)), _deg(math.sqrt(var_al)), 0.0, 0.0,
                                 _deg(math.sqrt(var_filter)), 0.0)
        return HeadingEstimate(
            t_s, _deg(heading) % 360.0, _deg(total), reason is not DisturbanceReason.NONE,
            _deg(roll), _deg(pitch), cov, AttitudeSource.GYRO, reason, parts=parts,
        )

    # ------------------------------------------------------------ helpers
    def _delayed_rotation(self, t_s: float) -> np.ndarray:
        """The filter's rotation ``mag_delay_s`` before t_s: the current one (with every
        correction so far) turned back by the gyro steps in between."""
        filt = self._filter
        delay = self.config.mag_delay_s
        if delay <= 0.0:
            return filt.rotation
        past = self._past
        target = t_s - delay + 1e-9
        r = filt.rotation
        for t_k, step in reversed(past):
            if t_k <= target:
                break
            r = r @ step.T
        return r

    def _delay_turn(self, delayed_heading: float) -> float:
        """Heading turned (rad) from the delayed attitude to now, by the gyro."""
        return _wrap_pi(self._filter.euler()[0] - delayed_heading)

    def _correlation_samples(self, gyro_rad_s: np.ndarray, dt: float) -> float:
        """How many consecutive samples share one calibration heading error (>= 1)."""
        if dt <= 0.0:
            return 1.0
        cfg = self.config
        w = np.asarray(gyro_rad_s, dtype=float) - self._filter.bias
        rate = math.sqrt(float(w @ w))
        tau = cfg.mag_error_correlation_max_s
        corr = math.radians(cfg.mag_error_correlation_deg)
        if rate * tau > corr:
            tau = max(corr / rate, cfg.mag_error_correlation_min_s)
        return max(tau / dt, 1.0)

    def _tilt(self, f: np.ndarray | None) -> tuple[float, float]:
        if f is None:
            return 0.0, 0.0
        fx, fy, fz = float(f[0]), float(f[1]), float(f[2])
        if fx == 0.0 and fy == 0.0 and fz == 0.0:
            return 0.0, 0.0
        return math.atan2(-fy, -fz), math.atan2(fx, math.hypot(fy, fz))

    def _tilt_sigma(self, f: np.ndarray | None, jerk: float) -> float:
        """1-sigma tilt per axis (rad) of the accelerometer tilt, or of the level assumption."""
        cfg = self.config
        if f is None:
            return math.radians(cfg.level_tilt_sigma_deg)
        dyn = abs(float(np.linalg.norm(f)) - GRAVITY_M_S2)
        t_dyn = cfg.accel_dynamic_factor * math.atan2(self._across_g(dyn), GRAVITY_M_S2)
        s = math.sqrt((cfg.accel_noise_m_s2 / GRAVITY_M_S2) ** 2 + t_dyn * t_dyn
                      + (cfg.accel_jerk_factor * jerk / GRAVITY_M_S2) ** 2)
        return min(s, math.pi / 2)

    def _across_g(self, dyn_m_s2: float) -> float:
        """The acceleration across gravity (m/s^2) that changes |f| by dyn_m_s2, less noise."""
        d = max(dyn_m_s2 - self.config.accel_noise_sigmas * self.config.accel_noise_m_s2, 0.0)
        return math.sqrt(2.0 * GRAVITY_M_S2 * d + d * d)

    def _learn_dip(self, m: np.ndarray, down: np.ndarray, dyn_m_s2: float) -> None:
        if self._dip_n >= self.config.dip_learn_samples or dyn_m_s2 > 0.2:
            return
        norm = float(np.linalg.norm(m))
        if norm > 0:
            self._dip_sum += math.degrees(math.asin(max(-1.0, min(1.0, float(m @ down) / norm))))
            self._dip_n += 1

    def _check(self, m: np.ndarray, down: np.ndarray | None, sigma_n: float, s_sys: np.ndarray,
               f_strength: float, tilt_sigma: float, gyro: bool = False
               ) -> tuple[DisturbanceReason, float]:
        """(reason, size of the disturbing field the check implies, in the unit of F)."""
        cfg = self.config
        mag_floor = cfg.gyro_magnitude_floor_rel if gyro else cfg.magnitude_gate_floor_rel
        dip_floor = cfg.gyro_dip_floor_deg if gyro else cfg.dip_gate_floor_deg
        norm = float(np.linalg.norm(m))
        u = m / max(norm, 1e-300)
        sig_mag = math.sqrt(sigma_n**2 + float(u @ s_sys @ u))
        dev = abs(norm - f_strength)
        gate = max(cfg.magnitude_gate_sigmas * sig_mag, mag_floor * f_strength)
        if dev > gate:
            # the disturbance that, across the field, changes |m| by dev: the one
            # that turns the heading most for the observed magnitude change
            return DisturbanceReason.MAGNITUDE, math.sqrt(2.0 * f_strength * dev + dev * dev)
        dip_ref = self._reference_dip_deg()
        if down is not None and dip_ref is not None and norm > 0:
            dip = math.degrees(math.asin(max(-1.0, min(1.0, float(m @ down) / norm))))
            sig_dip = math.degrees(math.hypot(tilt_sigma, sig_mag / norm))
            gate_dip = max(cfg.dip_gate_sigmas * sig_dip, dip_floor)
            err = abs(dip - dip_ref)
            if err > gate_dip:
                return DisturbanceReason.DIP, norm * math.tan(math.radians(min(err, 80.0)))
        return DisturbanceReason.NONE, 0.0


def _yaw_jacobian(r: np.ndarray) -> np.ndarray:
    """d heading / d dtheta (3,) for a world-frame rotation error, heading = atan2(R10, R00)."""
    r0 = r[:, 0]
    den = max(float(r0[0] ** 2 + r0[1] ** 2), 1e-12)
    # d r0 = dtheta x r0 = -[r0]x dtheta
    k = np.array([[0.0, -r0[2], r0[1]], [r0[2], 0.0, -r0[0]], [-r0[1], r0[0], 0.0]])
    return -(r0[0] * k[1, :] - r0[1] * k[0, :]) / den
