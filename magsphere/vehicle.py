"""One vehicle's pipeline: samples in, estimator, heading out, calibration persisted.

Transport-independent: it takes the typed samples of :mod:`online.types` (already
mapped into the body frame FRD) and returns :class:`online.types.HeadingOutput`.
The service owns one per vehicle (fleet mode: created on the first frame).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from dataclasses import dataclass

from magsphere.pairing import History
from magsphere.persistence import PersistError, load_calibration, save_calibration
from online.config import EstimatorConfig
from online.estimator import OnlineCalibrator
from online.heading import magnetic_heading_deg_scalar, true_heading_deg_scalar
from online.heading_filter import HeadingFilter, HeadingFilterConfig, yaw_rate
from online.types import (
    AccelSample,
    Calibration,
    CalibrationError,
    GyroSample,
    HeadingOutput,
    MagSample,
)

log = logging.getLogger(__name__)

#: Seconds between two attempts to persist after a failure (disk full, read-only).
PERSIST_RETRY_S = 10.0


@dataclass(frozen=True)
class VehicleSettings:
    """What a vehicle pipeline needs to know (from the service configuration)."""

    vehicle: str
    state_dir: str | None
    field_strength: float | None
    units: str
    convention: str
    estimator: EstimatorConfig
    gyro: HeadingFilterConfig | None
    declination_deg: float | None
    pair_max_gap_s: float


class VehiclePipeline:
    """Estimator, stream pairing, heading (optionally gyro-fused) and persistence."""

    def __init__(self, settings: VehicleSettings, now=time.monotonic) -> None:
        self.settings = settings
        self._now = now
        self.accel = History[AccelSample](max_age_s=5.0)
        self.gyro = History[GyroSample](max_age_s=5.0)
        self.filter = HeadingFilter(settings.gyro) if settings.gyro is not None else None
        self._gyro_t: float | None = None
        self.counters: dict[str, int] = {
            "mag_in": 0, "accel_in": 0, "gyro_in": 0, "headings_out": 0, "level_assumed": 0,
            "persisted": 0, "persist_failures": 0, "mag_out_of_order": 0,
        }
        self.persist_error: str | None = None
        self._persist_due_at = 0.0
        self._dirty = False
        self.warm_start_error: str | None = None
        initial = self._load()
        self.estimator = OnlineCalibrator(
            settings.estimator, field_strength=settings.field_strength, units=settings.units,
            convention=settings.convention, initial=initial,
        )
        self._coef_of: Calibration | None = None  # the calibration self._coef is of
        self._coef: tuple[tuple[float, ...], tuple[float, ...]] = ((), ())
        self._published: Calibration | None = initial  # a warm start is not a change
        self._announced: Calibration | None = None
        self._last_mag_t = -math.inf

    # -------------------------------------------------------------- state file
    @property
    def state_path(self) -> str | None:
        d = self.settings.state_dir
        if d is None:
            return None
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in self.settings.vehicle)
        return os.path.join(d, f"{safe}.calibration.json")

    def _load(self) -> Calibration | None:
        path = self.state_path
        if path is None:
            return None
        try:
            cal = load_calibration(path)
        except CalibrationError as exc:
            self.warm_start_error = str(exc)
            log.error("%s: stored calibration refused, starting cold: %s",
                      self.settings.vehicle, exc)
            return None
        if cal is not None:
            log.info("%s: warm start from %s", self.settings.vehicle, path)
        return cal

    def persist_if_due(self) -> None:
        """Write the calibration in force when it changed (retrying after failures)."""
        path = self.state_path
        cal = self.estimator.calibration
        if path is None or cal is None or not self._dirty or self._now() < self._persist_due_at:
            return
        try:
            os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
            save_calibration(path, cal)
        except (PersistError, OSError) as exc:
            self.counters["persist_failures"] += 1
            self.persist_error = str(exc)
            self._persist_due_at = self._now() + PERSIST_RETRY_S
            log.error("%s: %s (retrying in %.0f s)", self.settings.vehicle, exc, PERSIST_RETRY_S)
            return
        self._dirty = False
        self.persist_error = None
        self.counters["persisted"] += 1

    # ----------------------------------------------------------------- inputs
    def on_accel(self, s: AccelSample) -> None:
        self.counters["accel_in"] += 1
        self.accel.add(s)

    def on_gyro(self, s: GyroSample) -> None:
        self.counters["gyro_in"] += 1
        self.gyro.add(s)

    def on_mag(self, s: MagSample) -> HeadingOutput:
        """Use one raw sample; returns the heading output answering it."""
        self.counters["mag_in"] += 1
        if s.t_s < self._last_mag_t:
            self.counters["mag_out_of_order"] += 1
        self._last_mag_t = max(self._last_mag_t, s.t_s)
        acc = self.accel.latest_not_newer(s.t_s, self.settings.pair_max_gap_s)
        est = self.estimator
        est.update(s.field, None if acc is None else acc.accel)
        cal = est.calibration
        if cal is not self._published and cal is not None:
            self._published = cal
            self._dirty = True
        out = self._heading(s, cal, acc)
        self.counters["headings_out"] += 1
        return out

    def calibration_changed(self) -> Calibration | None:
        """The calibration in force if it changed since the last call, else None."""
        cal = self.estimator.calibration
        if cal is not None and cal is not self._announced:
            self._announced = cal
            return cal
        return None

    # ----------------------------------------------------------------- output
    def _heading(self, s: MagSample, cal: Calibration | None,
                 acc: AccelSample | None) -> HeadingOutput:
        state = self.estimator.state.value
        units = cal.units if cal is not None else ("raw" if self.settings.field_strength is None
                                                    else self.settings.units)
        if cal is None:
            return HeadingOutput(s.t_s, s.seq, None, None, None, state, None, units,
                                 acc is None)
        if cal is not self._coef_of:  # a new calibration: its numbers as Python floats
            self._coef = _correction(cal)
            self._coef_of = cal
        (ox, oy, oz), (m00, m01, m02, m10, m11, m12, m20, m21, m22) = self._coef
        fx, fy, fz = s.field
        fx, fy, fz = fx - ox, fy - oy, fz - oz
        cx = m00 * fx + m01 * fy + m02 * fz
        cy = m10 * fx + m11 * fy + m12 * fz
        cz = m20 * fx + m21 * fy + m22 * fz
        if acc is None:
            self.counters["level_assumed"] += 1
            heading = magnetic_heading_deg_scalar(cx, cy, cz)
            roll = pitch = 0.0
        else:
            ax, ay, az = acc.accel
            heading = magnetic_heading_deg_scalar(cx, cy, cz, ax, ay, az)
            roll = math.atan2(-ay, -az)
            pitch = math.atan2(ax, math.hypot(ay, az))
        unc = cal.heading_uncertainty_deg
        if self.filter is not None:
            heading = self._fuse(s.t_s, heading, unc, roll, pitch)
        true = None
        if self.settings.declination_deg is not None:
            true = true_heading_deg_scalar(heading, self.settings.declination_deg)
        return HeadingOutput(s.t_s, s.seq, heading, true, unc, state, (cx, cy, cz), units,
                             acc is None)

    def _fuse(self, t_s: float, heading: float, unc: float | None, roll: float,
              pitch: float) -> float:
        f = self.filter
        assert f is not None
        g = self.gyro.latest_not_newer(t_s, 1.0)
        if g is not None:
            f.predict_to(t_s, yaw_rate(g.gyro, roll, pitch))
        f.update(t_s, heading, unc)
        return f.heading_deg if f.heading_deg is not None else heading

    def status(self) -> dict:
        """Counters and state for the status message (JSON-ready)."""
        st = self.estimator.status
        cal = self.estimator.calibration
        d = {
            "vehicle": self.settings.vehicle,
            "state": st.state.value,
            "reason": st.reason.value,
            "message": st.message,
            "model": None if cal is None else cal.model.value,
            "heading_uncertainty_deg": None if cal is None else cal.heading_uncertainty_deg,
            "estimator": {k: v for k, v in dataclasses.asdict(st).items()
                          if isinstance(v, (int, float))},
            "counters": dict(self.counters),
            "persist_error": self.persist_error,
            "warm_start_error": self.warm_start_error,
        }
        if self.filter is not None:
            d["gyro_filter"] = {"accepted": self.filter.accepted,
                                "rejected_transients": self.filter.rejected,
                                "resets": self.filter.resets,
                                "bias_rad_s": self.filter.bias_rad_s}
        return d


def _correction(cal: Calibration) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(offset, body matrix row-major) of a calibration as Python floats: the
    per-sample correction in pure Python costs a tenth of the numpy one on a
    3-vector."""
    m = cal.body_matrix
    return (tuple(float(v) for v in cal.offset), tuple(float(v) for v in m.reshape(-1)))
