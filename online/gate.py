"""The gate: which arriving samples disagree with what is known (outliers).

A sample is an *outlier* when it is out of range (saturation, a bit flip), when
its corrected magnitude is off the calibration in force (or, before any, off the
cold-start gate of a robust re-seed), or when its field dip below the horizontal
(with a quasi-static accelerometer) is off the fitted dip. In directions the
calibration was not fitted on it is an extrapolation, so the gates there are
``uncovered_gate_factor`` wider. The gate also screens accelerometer readings:
only a quasi-static specific force is the gravity direction.
"""

from __future__ import annotations

import numpy as np

from . import drift
from .config import EstimatorConfig
from .coverage import COARSE_BANDS, COARSE_SECTORS, cell_index
from .extraction import symmetric_sqrt
from .types import STANDARD_GRAVITY, Calibration, Ellipsoid, FitModel


def quasi_static(acc: np.ndarray, tolerance: float) -> np.ndarray:
    """True where the specific force (m/s^2) is within ``tolerance`` of |g|."""
    with np.errstate(invalid="ignore", over="ignore"):
        n = np.linalg.norm(acc, axis=1)
        return np.isfinite(n) & (np.abs(n - STANDARD_GRAVITY) <= tolerance)


def spikes(context: np.ndarray, first: int, count: int, half: int, gate: float,
           spread_factor: float) -> np.ndarray:
    """True where one of ``context[first : first + count]`` is an isolated spike.

    ``context`` (M, 3) are consecutive raw samples; a sample is tested only with
    ``half`` neighbours on each side in it. A sample is a spike when it is more than ``gate`` (raw
    units) from both its neighbours and from the per-component median of the
    ``2 half + 1`` samples centred on it, and that distance is more than
    ``spread_factor`` times the window's own spread (the distance of its third
    farthest sample from that median: a Hampel filter on the vector that lets a
    double spike through), and at most one other sample of the window is beyond
    ``gate`` from the median. Motion moves the
    field smoothly, so along a monotonic stretch the centred median *is* the
    sample: a fast turn (large steps between samples) is no spike, and a step (a
    burst switching on) has one large difference, not two; attitudes that jump
    at every sample (a shuffled recording) have a window spread as large as the
    jumps. This needs no calibration, so it also holds spikes out before the
    first one is accepted, when no magnitude gate exists and a 2 F spike leans
    on the fit (and on the accelerometer moments) with the weight of hundreds
    of samples.
    """
    out = np.zeros(count, dtype=bool)
    m = context.shape[0]
    if count <= 0 or m < 3 or half < 1:
        return out
    idx = first + np.arange(count)
    x = context[idx]
    g2 = gate * gate
    dp = x - context[np.maximum(idx - 1, 0)]
    dn = x - context[np.minimum(idx + 1, m - 1)]
    # only samples with the whole window (the first and last ``half`` of a stream are
    # not tested: a clipped window cannot tell an isolated sample)
    far = ((np.einsum("ij,ij->i", dp, dp) > g2) & (np.einsum("ij,ij->i", dn, dn) > g2)
           & (idx >= half) & (idx < m - half))
    cand = np.nonzero(far)[0]
    if cand.size == 0:
        return out
    # windows of the candidates (clipped at the ends of the context)
    win = np.clip(idx[cand][:, None] + np.arange(-half, half + 1), 0, m - 1)
    w = context[win]  # (C, 2 half + 1, 3)
    med = np.median(w, axis=1)
    dist = np.linalg.norm(w - med[:, None, :], axis=2)
    dev = np.linalg.norm(x[cand] - med, axis=1)
    # isolated: besides the sample, at most one other of the window (a double spike)
    # is beyond the gate, and the sample is spread_factor times farther out than the
    # rest of the window but that one; a sensor flipping between two attitudes, or
    # attitudes jumping at every sample, are no spikes
    others = np.count_nonzero(dist > gate, axis=1) - 1
    spread = np.sort(dist, axis=1)[:, -3]  # the third farthest: the centre and one other out
    out[cand] = (dev > gate) & (dev > spread_factor * spread) & (others <= 1)
    return out


def off_shell(raw: np.ndarray, offset: np.ndarray, w_unit: np.ndarray, gate: float) -> np.ndarray:
    """True where | |w_unit (raw - offset)| - 1 | > gate (compared squared, no sqrt)."""
    c = (raw - offset) @ w_unit.T
    m2 = np.einsum("ij,ij->i", c, c)
    return (m2 > (1.0 + gate) ** 2) | (m2 < (1.0 - gate) ** 2)


class Gate:
    """Outlier gates against the calibration in force.

    ``gating`` is off while the fit restarts after a field change (the calibration
    in force is known to be off); ``cells`` are the coarse cells the calibration
    in force was fitted on (None: all); ``dip_deg`` its fitted dip (None: no
    alignment, no dip gate); ``cold_ref`` the robust re-seed's (centre, W) that
    gates before any calibration is in force.
    """

    def __init__(self, config: EstimatorConfig) -> None:
        self.config = config
        self.gating = True
        self.cold_ref: tuple[np.ndarray, np.ndarray] | None = None
        self.cells: np.ndarray | None = None
        self.dip_deg: float | None = None

    # ------------------------------------------------------------ changes
    def enforce(self, cal: Calibration, cells: np.ndarray | None) -> None:
        """Gate against ``cal`` from now on, in the coarse ``cells`` it was fitted on."""
        self.gating = True
        self.cells = cells
        al = cal.extra.get("alignment") if cal.alignment is not None else None
        self.dip_deg = None if al is None else float(al["dip_deg"])

    def suspend(self) -> None:
        """No gating against the calibration in force (it is known to be off)."""
        self.gating = False

    def drop_cold_ref(self) -> None:
        """The cold-start gate disagrees with the data: gate nothing before a calibration."""
        self.cold_ref = None

    def cold_start(self, e: Ellipsoid) -> None:
        """Before any calibration: gate against the robust fit ``e`` (cold_outlier_gate)."""
        self.cold_ref = (e.center.copy(), symmetric_sqrt(e.shape))

    # ------------------------------------------------------------ range
    def beyond_limits(self, raw: np.ndarray) -> np.ndarray:
        """True where a component is beyond ``max_abs_raw``."""
        # one full reduction first: the per-row test only when something is off
        if float(np.abs(raw).max()) > self.config.max_abs_raw:
            return np.max(np.abs(raw), axis=1) > self.config.max_abs_raw
        return np.zeros(raw.shape[0], dtype=bool)

    def far_from(self, raw: np.ndarray, x0: np.ndarray, scale: float,
                 absurd: np.ndarray) -> np.ndarray:
        """``absurd``, and also where a sample is ``max_sample_radius`` radii from x0."""
        dev = np.abs(raw - x0)
        limit = self.config.max_sample_radius * scale
        if float(dev.max()) > limit:
            absurd |= np.max(dev, axis=1) > limit
        return absurd

    # ------------------------------------------------------------ outliers
    def outliers(self, raw: np.ndarray, acc: np.ndarray, cal: Calibration | None) -> np.ndarray:
        """True where a sample is an outlier against ``cal`` (magnitude or dip)."""
        if cal is not None and self.gating and cal.model is FitModel.PLANE:
            # the plane model holds near the level attitudes it was fitted on: there
            # the full model's gates; elsewhere (tilted, or no accelerometer) the
            # wide gate of a restricted model
            level = self._level(acc)
            flags = self._magnitude(raw, cal, tight=False)
            if np.any(level):
                flags[level] = self._magnitude(raw[level], cal, tight=True)
                if self.dip_deg is not None:
                    flags[level] |= self._dip_gate(raw[level], acc[level], cal)
            return flags
        flags = self._magnitude(raw, cal, tight=cal is not None
                                and cal.model is FitModel.ELLIPSOID)
        if (cal is not None and self.gating and self.dip_deg is not None
                and cal.model is FitModel.ELLIPSOID):
            flags |= self._dip_gate(raw, acc, cal)
        return flags

    def _level(self, acc: np.ndarray) -> np.ndarray:
        """True where a quasi-static accelerometer shows a tilt within
        ``plane_gate_max_tilt_deg`` (no reading: False)."""
        static = quasi_static(acc, self.config.static_accel_tolerance)
        out = np.zeros(acc.shape[0], dtype=bool)
        if np.any(static):
            a = acc[static]
            cos_tilt = -a[:, 2] / np.linalg.norm(a, axis=1)  # FRD: gravity reads -z at rest
            out[static] = cos_tilt >= np.cos(np.radians(self.config.plane_gate_max_tilt_deg))
        return out

    def _dip_gate(self, raw: np.ndarray, acc: np.ndarray, cal: Calibration) -> np.ndarray:
        """The dip gate, looser in the cells the calibration was not fitted on."""
        dip = self._dip(raw, acc, cal, self.config.dip_gate_deg)
        if self.cells is not None and np.any(dip):
            # where the calibration was not fitted it is an extrapolation: a
            # sample there is news unless it is far off (the looser gate)
            cells = cell_index(raw - cal.offset, COARSE_BANDS, COARSE_SECTORS)
            loose = self._dip(
                raw, acc, cal, self.config.dip_gate_deg * self.config.uncovered_gate_factor)
            dip = np.where(self.cells[cells], dip, loose)
        return dip

    def _dip(self, raw: np.ndarray, acc: np.ndarray, cal: Calibration,
             gate_deg: float) -> np.ndarray:
        """True where the field's dip below the horizontal (from a quasi-static
        accelerometer) is off by more than gate_deg: a disturbance that keeps
        the magnitude (a horizontal field added at the right heading) still turns
        the field out of its dip."""
        static = quasi_static(acc, self.config.static_accel_tolerance)
        if not np.any(static):
            return np.zeros(raw.shape[0], dtype=bool)
        c = (raw[static] - cal.offset) @ cal.body_matrix.T
        d = -acc[static] / np.linalg.norm(acc[static], axis=1)[:, None]
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.einsum("ij,ij->i", c, d) / np.linalg.norm(c, axis=1)
        dip = np.degrees(np.arcsin(np.clip(s, -1.0, 1.0)))
        out = np.zeros(raw.shape[0], dtype=bool)
        out[static] = ~(np.abs(dip - self.dip_deg) <= gate_deg)
        return out

    def _magnitude(self, raw: np.ndarray, cal: Calibration | None, *,
                   tight: bool) -> np.ndarray:
        """Magnitude gate: ``tight`` at a multiple of the fit error (a full model's
        residual is the noise, and so is a tilt-aided plane's near level), else the
        wide ``outlier_gate`` of a restricted model, whose residual is systematic.
        A 0.3 F burst across a 60 deg field changes |B| by 4 % and the dip by 4 deg,
        and the heading by 31 deg: the wide gate let it into a plane fit."""
        cfg = self.config
        if cal is not None and self.gating:
            gate = self.noise_gate(cal.quality.fit_error) if tight else cfg.outlier_gate
            w_unit = cal.matrix / cal.field_strength
            flags = off_shell(raw, cal.offset, w_unit, gate)
            if self.cells is not None and np.any(flags):
                # outside the directions the calibration was fitted on: looser gate
                cells = cell_index(raw - cal.offset, COARSE_BANDS, COARSE_SECTORS)
                loose = off_shell(raw, cal.offset, w_unit, gate * cfg.uncovered_gate_factor)
                flags = np.where(self.cells[cells], flags, loose)
            return flags
        if cal is None and self.cold_ref is not None:
            return off_shell(raw, *self.cold_ref, cfg.cold_outlier_gate)
        return np.zeros(raw.shape[0], dtype=bool)

    def purge_flags(self, raw: np.ndarray, cal: Calibration | None,
                    acc: np.ndarray | None = None) -> np.ndarray:
        """Outliers among samples the calibration in force was fitted on: the gate is
        ``outlier_sigmas`` times a robust residual scale (median absolute residual),
        without the looser gate of uncovered cells (the calibration is no
        extrapolation for them, and its fit error is inflated by the spikes). With
        ``acc`` (N, 3) and a dip in force, the dip gate too (full model, or a plane
        near level): a burst that came before anything could gate it keeps the
        magnitude within a few % but turns the dip."""
        cfg = self.config
        if cal is None or raw.shape[0] == 0:
            return np.zeros(raw.shape[0], dtype=bool)
        c = (raw - cal.offset) @ (cal.matrix / cal.field_strength).T
        res = np.abs(np.linalg.norm(c, axis=1) - 1.0)
        gate = cfg.outlier_gate
        if cal.model is FitModel.ELLIPSOID:
            gate = self.noise_gate(drift.MEDIAN_ABS_TO_SIGMA * float(np.median(res)))
        flags = res > gate
        if acc is not None and self.dip_deg is not None:
            if cal.model is FitModel.ELLIPSOID:
                flags |= self._dip(raw, acc, cal, cfg.dip_gate_deg)
            elif cal.model is FitModel.PLANE:
                level = self._level(acc)
                if np.any(level):
                    flags[level] |= self._dip(raw[level], acc[level], cal, cfg.dip_gate_deg)
        return flags

    def noise_gate(self, sigma: float) -> float:
        """Outlier gate (relative |field| residual) of a full ellipsoid model whose
        residual noise is ``sigma``: outlier_sigmas of it, within [outlier_gate_min,
        outlier_gate]."""
        cfg = self.config
        return min(max(cfg.outlier_sigmas * sigma, cfg.outlier_gate_min), cfg.outlier_gate)

    # ------------------------------------------------------------ accelerometer
    def gravity_rows(self, acc: np.ndarray) -> tuple[np.ndarray | None, int, int]:
        """(rows whose specific force is a usable gravity direction, or None when no
        row has an accelerometer reading; unusable readings; dynamic readings)."""
        missing = np.isnan(acc[:, 0])
        if np.all(missing):
            return None, 0, 0
        lo, hi = self.config.min_accel_magnitude, self.config.max_accel_magnitude
        good = np.all(np.isfinite(acc), axis=1) & np.all(np.abs(acc) < hi, axis=1)
        norm = np.linalg.norm(np.where(good[:, None], acc, 1.0), axis=1)
        good &= (norm > lo) & (norm < hi)
        n_bad = int(np.count_nonzero(~good & ~missing))
        # only a quasi-static specific force is the gravity direction
        static = np.abs(norm - STANDARD_GRAVITY) <= self.config.static_accel_tolerance
        n_dynamic = int(np.count_nonzero(good & ~static))
        good &= static
        return good, n_bad, n_dynamic


__all__ = ["Gate", "off_shell", "quasi_static", "spikes"]
