"""Calibration report plots (matplotlib, Agg: no display needed).

:func:`write_report` draws one overview PNG of a log and its calibration:

- raw points in the xy, xz and yz projections with the outline of the fitted
  ellipsoid, and a 3D view with its wireframe;
- the corrected points in the same projections with the circle / sphere of
  radius F;
- |m|/F before and after the calibration on ONE axis over time (or sample
  number), the paper's Figure 3, with the spread of each as numbers (before:
  |raw| over its mean, since the raw field has no F yet);
- a histogram of the residual |corrected|/F - 1;
- the compass-swing curve: heading deviation against heading, before and after,
  relative to a reference heading (the truth when given, else the heading of the
  batch reference fit of the same samples, online/batch.py);
- the sphere coverage: the 80-cell equal-area grid of :mod:`online.coverage`
  (8 bands of equal z x 10 longitude sectors) of the raw directions about the
  offset, as a latitude/longitude image with the sample count per cell;
- the calibration parameters as text (offset, matrix, kx..gamma, F, units,
  quality, model, heading uncertainty).

The verdict (accepted or not, and the figures that decide it) is the title.
When no calibration was accepted, the raw plots are drawn (about the candidate's
offset when one is given, else the mid-range of the data) with the reason.
:func:`write_report_dir` writes the same panels as separate PNGs plus an
``index.md``.

Only numpy and matplotlib (the object API with the Agg canvas; pyplot's global
state is not touched, so it is safe in a service thread).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from magsphere.online.batch import fit_batch
from magsphere.online.coverage import COARSE_BANDS, COARSE_SECTORS, N_COARSE, cell_index
from magsphere.online.extraction import calibration_from_ellipsoid
from magsphere.online.heading import magnetic_heading_deg
from magsphere.online.types import Calibration, CalibrationError, Ellipsoid, FitQuality
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = ["coverage_counts", "verdict", "write_report", "write_report_dir"]

MAX_SCATTER = 20000  # points drawn per scatter (evenly spaced subset)
MAX_LINE = 200000  # points per |m| line
MIN_CELL_SAMPLES = 2  # a coverage cell counts as covered from this many samples (as the estimator)
#: Points the batch reference fit (the swing curve's reference heading) uses.
REFERENCE_FIT_POINTS = 20000
#: Width of the heading bins of the swing curve (deg).
SWING_BIN_DEG = 10.0
#: Bins of the residual histogram.
RESIDUAL_BINS = 80
_PAIRS = ((0, 1, "x", "y"), (0, 2, "x", "z"), (1, 2, "y", "z"))
_RAW_COLOUR = "0.55"
_CORR_COLOUR = "tab:blue"
_FIT_COLOUR = "tab:green"
_REF_COLOUR = "tab:red"


# ---------------------------------------------------------------- helpers
def _subset(n: int, limit: int) -> np.ndarray:
    if n <= limit:
        return np.arange(n)
    return np.linspace(0, n - 1, limit).astype(int)


def _as_raw(raw: np.ndarray) -> np.ndarray:
    arr = np.asarray(raw, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"raw must have shape (N, 3), got {arr.shape}")
    if arr.shape[0] == 0:
        raise ValueError("raw has no samples")
    keep = np.all(np.isfinite(arr), axis=1)
    return arr[keep]


def _centre(raw: np.ndarray, cal: Calibration | None, candidate: Calibration | None) -> tuple[
    np.ndarray, str
]:
    if cal is not None:
        return np.asarray(cal.offset, dtype=float), "calibration offset"
    if candidate is not None:
        return np.asarray(candidate.offset, dtype=float), "candidate offset (not accepted)"
    return 0.5 * (raw.min(axis=0) + raw.max(axis=0)), "mid-range of the data (no fit)"


def coverage_counts(raw: np.ndarray, centre: Sequence[float]) -> np.ndarray:
    """Samples per cell of the 80-cell grid, (8 bands, 10 sectors), directions about ``centre``.

    Band b holds z = cos(colatitude) in [-1 + 2b/8, -1 + 2(b+1)/8) (equal areas),
    sector s the longitude atan2(y, x) in [-180 + 36 s, -180 + 36 (s+1)) degrees.
    """
    d = _as_raw(raw) - np.asarray(centre, dtype=float)
    idx = cell_index(d, COARSE_BANDS, COARSE_SECTORS)
    return np.bincount(idx, minlength=N_COARSE).reshape(COARSE_BANDS, COARSE_SECTORS)


def _ellipse_outline(e: Ellipsoid, i: int, j: int, n: int = 200) -> np.ndarray:
    """Outline (n, 2) of the ellipsoid's shadow on the (i, j) coordinate plane."""
    cov = np.linalg.inv(e.shape)[np.ix_([i, j], [i, j])]
    low = np.linalg.cholesky(cov)
    a = np.linspace(0.0, 2 * math.pi, n)
    return e.center[[i, j]] + (low @ np.vstack([np.cos(a), np.sin(a)])).T


def _wire(ax, centre: np.ndarray, shape_inv_sqrt: np.ndarray, colour: str) -> None:
    u = np.linspace(0.0, 2 * math.pi, 25)
    v = np.linspace(0.0, math.pi, 13)
    d = np.stack([np.outer(np.cos(u), np.sin(v)), np.outer(np.sin(u), np.sin(v)),
                  np.outer(np.ones_like(u), np.cos(v))], axis=-1)
    p = d @ shape_inv_sqrt.T + centre
    ax.plot_wireframe(p[..., 0], p[..., 1], p[..., 2], color=colour, linewidth=0.4, alpha=0.6)


def _inv_sqrt(shape: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh(shape)
    return (v / np.sqrt(w)) @ v.T


def _equal_3d(ax, pts: np.ndarray) -> None:
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    mid, half = 0.5 * (lo + hi), 0.5 * float(np.max(hi - lo)) or 1.0
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))


def _note(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", wrap=True, fontsize=9,
            transform=ax.transAxes)
    ax.set_xticks([])
    ax.set_yticks([])


def _fmt(v: float | None, spec: str = ".6g") -> str:
    if v is None:
        return "-"
    return format(float(v), spec) if math.isfinite(v) else str(v)


# ---------------------------------------------------------------- panels
def _draw_projections(axes, raw: np.ndarray, fit: Ellipsoid | None, units: str) -> None:
    sel = raw[_subset(raw.shape[0], MAX_SCATTER)]
    for ax, (i, j, a, b) in zip(axes, _PAIRS, strict=True):
        ax.scatter(sel[:, i], sel[:, j], s=2, c=_RAW_COLOUR, alpha=0.6, linewidths=0,
                   rasterized=True, label="raw")
        if fit is not None:
            out = _ellipse_outline(fit, i, j)
            ax.plot(out[:, 0], out[:, 1], color=_FIT_COLOUR, linewidth=1.2, label="fit")
            ax.plot(*fit.center[[i, j]], marker="+", color=_FIT_COLOUR, markersize=10)
        ax.set_xlabel(f"m{a} ({units})")
        ax.set_ylabel(f"m{b} ({units})")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"raw {a}{b}", fontsize=10)
        ax.grid(True, linewidth=0.3)
    axes[0].legend(loc="upper right", fontsize=7)


def _draw_corrected(axes, corr: np.ndarray | None, f: float | None, units: str,
                    reason: str) -> None:
    if corr is None:
        for ax, (_, _, a, b) in zip(axes, _PAIRS, strict=True):
            ax.set_title(f"corrected {a}{b}", fontsize=10)
            _note(ax, "no calibration accepted:\n" + reason)
        return
    sel = corr[_subset(corr.shape[0], MAX_SCATTER)]
    circle = np.linspace(0.0, 2 * math.pi, 200)
    for ax, (i, j, a, b) in zip(axes, _PAIRS, strict=True):
        ax.scatter(sel[:, i], sel[:, j], s=2, c=_CORR_COLOUR, alpha=0.6, linewidths=0,
                   rasterized=True, label="corrected")
        ax.plot(f * np.cos(circle), f * np.sin(circle), color=_REF_COLOUR, linewidth=1.0,
                label=f"|m| = F = {f:.4g}")
        ax.set_xlabel(f"c{a} ({units})")
        ax.set_ylabel(f"c{b} ({units})")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"corrected {a}{b}", fontsize=10)
        ax.grid(True, linewidth=0.3)
    axes[0].legend(loc="upper right", fontsize=7)


def _draw_3d(ax, pts: np.ndarray, colour: str, title: str, centre: np.ndarray | None,
             shape_inv_sqrt: np.ndarray | None, wire_colour: str) -> None:
    sel = pts[_subset(pts.shape[0], MAX_SCATTER // 4)]
    ax.scatter(sel[:, 0], sel[:, 1], sel[:, 2], s=1, c=colour, alpha=0.5, depthshade=False,
               rasterized=True)
    if centre is not None and shape_inv_sqrt is not None:
        _wire(ax, centre, shape_inv_sqrt, wire_colour)
    _equal_3d(ax, sel)
    ax.set_title(title, fontsize=10)
    ax.tick_params(labelsize=6)


def _spread_pct(ratio: np.ndarray) -> tuple[float, float, float]:
    """(RMS of ratio - 1, 1st and 99th percentile of ratio - 1), in %."""
    d = 100.0 * (ratio - 1.0)
    lo, hi = np.percentile(d, [1.0, 99.0])
    return float(np.sqrt(np.mean(d * d))), float(lo), float(hi)


def _draw_magnitude(ax, raw: np.ndarray, corr: np.ndarray | None, t_s: np.ndarray | None,
                    cal: Calibration | None, raw_units: str) -> None:
    """|m|/F before and after on one axis (one scale: the spread compares at a glance)."""
    n = raw.shape[0]
    sel = _subset(n, MAX_LINE)
    x = t_s[sel] if t_s is not None else sel
    mag_raw = np.linalg.norm(raw, axis=1)
    before = mag_raw / float(np.mean(mag_raw))
    rms_b, lo_b, hi_b = _spread_pct(before)
    ax.plot(x, before[sel], color=_RAW_COLOUR, linewidth=0.6,
            label=f"before: |raw| / mean |raw| ({np.mean(mag_raw):.4g} {raw_units}): "
                  f"RMS {rms_b:.2f} %, 1-99 % [{lo_b:+.2f}, {hi_b:+.2f}] %")
    title = "|m| / F before and after calibration (one scale)"
    if corr is not None and cal is not None:
        after = np.linalg.norm(corr, axis=1) / cal.field_strength
        rms_a, lo_a, hi_a = _spread_pct(after)
        ax.plot(x, after[sel], color=_CORR_COLOUR, linewidth=0.6,
                label=f"after: |corrected| / F (F = {cal.field_strength:.4g} {cal.units}): "
                      f"RMS {rms_a:.2f} %, 1-99 % [{lo_a:+.2f}, {hi_a:+.2f}] %")
        title += f": spread {rms_b:.2f} % -> {rms_a:.2f} % RMS"
    else:
        title = "|raw| / mean |raw| (no calibration accepted)"
    ax.axhline(1.0, color=_REF_COLOUR, linewidth=0.8, linestyle="--", label="1 (|m| = F)")
    ax.set_xlabel("t (s)" if t_s is not None else "sample")
    ax.set_ylabel("|m| / F")
    ax.grid(True, linewidth=0.3)
    # below the axes: inside, it would hide the trace it describes
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=3, fontsize=8,
              frameon=False)
    ax.set_title(title, fontsize=10)


def _draw_residuals(ax, corr: np.ndarray | None, cal: Calibration | None, reason: str) -> None:
    ax.set_title("residual |corrected| / F - 1", fontsize=10)
    if corr is None or cal is None:
        _note(ax, "no calibration accepted:\n" + reason)
        return
    res = 100.0 * (np.linalg.norm(corr, axis=1) / cal.field_strength - 1.0)
    lo, hi = np.percentile(res, [0.5, 99.5])
    span = max(hi - lo, 1e-9)
    ax.hist(res, bins=RESIDUAL_BINS, range=(lo - 0.1 * span, hi + 0.1 * span),
            color=_CORR_COLOUR, alpha=0.8)
    rms = float(np.sqrt(np.mean(res * res)))
    p95 = float(np.percentile(np.abs(res), 95.0))
    ax.axvline(0.0, color=_REF_COLOUR, linewidth=0.8, linestyle="--")
    ax.text(0.02, 0.97, f"RMS {rms:.3f} %\nmean {np.mean(res):+.3f} %\n|r| 95 % {p95:.3f} %\n"
            f"n = {res.shape[0]}", ha="left", va="top", fontsize=8, family="monospace",
            transform=ax.transAxes)
    ax.set_xlabel("residual (% of F)")
    ax.set_ylabel("samples")
    ax.grid(True, linewidth=0.3)


class _Swing:
    """Heading deviation (deg) against the reference heading, before and after."""

    def __init__(self, reference: np.ndarray, before: np.ndarray, after: np.ndarray | None,
                 what: str, level: bool) -> None:
        self.reference, self.before, self.after = reference, before, after
        self.what, self.level = what, level


def _wrap180(deg: np.ndarray) -> np.ndarray:
    return (np.asarray(deg) + 180.0) % 360.0 - 180.0


def _swing(raw: np.ndarray, accel: np.ndarray | None, cal: Calibration | None,
           reference_heading_deg: np.ndarray | None) -> _Swing | None:
    """The swing data, or None when there is no reference heading to compare with."""
    tilt = None
    if accel is not None:
        ok = np.all(np.isfinite(accel), axis=1) & (np.linalg.norm(accel, axis=1) > 0.0)
        raw, accel = raw[ok], accel[ok]
        if reference_heading_deg is not None:
            reference_heading_deg = np.asarray(reference_heading_deg)[ok]
        tilt = accel
    if raw.shape[0] == 0:
        return None
    if reference_heading_deg is not None:
        ref, what = np.asarray(reference_heading_deg, dtype=float), "the true heading"
    else:
        sel = _subset(raw.shape[0], REFERENCE_FIT_POINTS)
        try:
            e = fit_batch(raw[sel])
            f = cal.field_strength if cal is not None else None
            ref_cal = calibration_from_ellipsoid(
                e, FitQuality(int(sel.shape[0]), 0.0, 0.0, math.inf, True), field_strength=f)
        except (CalibrationError, ValueError, np.linalg.LinAlgError):
            return None
        body = ref_cal.matrix if cal is None or cal.alignment is None else (
            cal.alignment @ ref_cal.matrix)
        ref = np.atleast_1d(magnetic_heading_deg((raw - ref_cal.offset) @ body.T, tilt))
        what = "the batch reference fit's heading (same samples)"
    before = _wrap180(np.atleast_1d(magnetic_heading_deg(raw, tilt)) - ref)
    after = None
    if cal is not None:
        corr = (raw - cal.offset) @ cal.body_matrix.T
        after = _wrap180(np.atleast_1d(magnetic_heading_deg(corr, tilt)) - ref)
    return _Swing(ref, before, after, what, tilt is None)


def _binned(ref: np.ndarray, dev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    edges = np.arange(0.0, 360.0 + SWING_BIN_DEG, SWING_BIN_DEG)
    idx = np.clip(np.digitize(ref, edges) - 1, 0, edges.shape[0] - 2)
    centres = 0.5 * (edges[:-1] + edges[1:])
    med = np.full(centres.shape, np.nan)
    for b in range(centres.shape[0]):
        hit = dev[idx == b]
        if hit.size:
            med[b] = float(np.median(hit))
    return centres, med


def _draw_swing(ax, swing: _Swing | None) -> None:
    ax.set_title("compass swing: heading deviation against heading", fontsize=10)
    if swing is None:
        _note(ax, "no reference heading (the batch reference fit failed)")
        return
    sel = _subset(swing.reference.shape[0], MAX_SCATTER // 2)
    series = [("before", swing.before, _RAW_COLOUR)]
    if swing.after is not None:
        series.append(("after", swing.after, _CORR_COLOUR))
    for name, dev, colour in series:
        ax.scatter(swing.reference[sel], dev[sel], s=1, c=colour, alpha=0.25, linewidths=0,
                   rasterized=True)
        centres, med = _binned(swing.reference, dev)
        worst = float(np.nanmax(np.abs(med)))
        rms = float(np.sqrt(np.mean(dev * dev)))
        ax.plot(centres, med, color=colour, linewidth=1.8, marker="o", markersize=3,
                label=f"{name}: median per {SWING_BIN_DEG:g} deg, worst {worst:.2f} deg, "
                      f"RMS {rms:.2f} deg")
    ax.axhline(0.0, color=_REF_COLOUR, linewidth=0.8, linestyle="--")
    ax.set_xlim(0.0, 360.0)
    ax.set_xticks(np.arange(0, 361, 45))
    ax.set_xlabel("reference heading (deg)" + ("; level assumed (no accelerometer)"
                                              if swing.level else ""))
    ax.set_ylabel("deviation (deg)")
    ax.text(0.01, 0.02, f"reference: {swing.what}", fontsize=7, transform=ax.transAxes)
    ax.grid(True, linewidth=0.3)
    ax.legend(loc="upper right", fontsize=8)


def verdict(cal: Calibration | None, reason: str = "") -> str:
    """One line: accepted or not, and the figures that decide it."""
    if cal is None:
        return "NOT ACCEPTED: " + (reason or "no calibration")
    q = cal.quality
    unc = cal.heading_uncertainty_deg
    return (f"ACCEPTED: {cal.model.value} model, fit error {100 * q.fit_error:.2f} %, "
            f"coverage {100 * q.coverage:.0f} %"
            + ("" if unc is None else f", heading uncertainty {unc:.2f} deg (1 sigma)"))


def _draw_coverage(ax, raw: np.ndarray, centre: np.ndarray, what: str) -> float:
    counts = coverage_counts(raw, centre)
    covered = counts >= MIN_CELL_SAMPLES
    frac = float(np.mean(covered))
    img = np.where(counts > 0, np.log10(np.maximum(counts, 1)), np.nan)
    im = ax.imshow(img, origin="lower", extent=(-180.0, 180.0, -1.0, 1.0), aspect="auto",
                   cmap="viridis", interpolation="nearest")
    d = raw[_subset(raw.shape[0], MAX_SCATTER // 4)] - centre
    norm = np.linalg.norm(d, axis=1)
    ok = norm > 0
    lon = np.degrees(np.arctan2(d[ok, 1], d[ok, 0]))
    z = d[ok, 2] / norm[ok]
    ax.scatter(lon, z, s=1, c="white", alpha=0.4, linewidths=0, rasterized=True)
    dz = 2.0 / COARSE_BANDS
    dl = 360.0 / COARSE_SECTORS
    for b in range(COARSE_BANDS):
        for s in range(COARSE_SECTORS):
            x0, y0 = -180.0 + s * dl, -1.0 + b * dz
            if not covered[b, s]:
                ax.add_patch(_hatch_rect(x0, y0, dl, dz))
            ax.text(x0 + dl / 2, y0 + dz / 2, str(int(counts[b, s])), ha="center",
                    va="center", fontsize=6, color="white" if counts[b, s] else "0.3")
    for b in range(1, COARSE_BANDS):
        ax.axhline(-1.0 + b * dz, color="0.8", linewidth=0.3)
    for s in range(1, COARSE_SECTORS):
        ax.axvline(-180.0 + s * dl, color="0.8", linewidth=0.3)
    lat = np.array([-90, -60, -30, 0, 30, 60, 90])
    ax.set_yticks(np.sin(np.radians(lat)))
    ax.set_yticklabels([f"{v}°" for v in lat])
    ax.set_xticks(np.arange(-180, 181, 60))
    ax.set_xlabel("longitude atan2(y, x) (deg)")
    ax.set_ylabel("latitude (equal-area z axis)")
    ax.set_title(f"coverage {100 * frac:.0f} % of {N_COARSE} cells (>= {MIN_CELL_SAMPLES} "
                 f"samples); raw directions about the {what}", fontsize=9)
    cb = ax.figure.colorbar(im, ax=ax, fraction=0.04, pad=0.01)
    cb.set_label("log10 samples per cell", fontsize=7)
    return frac


def _hatch_rect(x0: float, y0: float, w: float, h: float):
    from matplotlib.patches import Rectangle

    return Rectangle((x0, y0), w, h, fill=False, hatch="///", edgecolor="0.6", linewidth=0)


def parameters_text(cal: Calibration | None, *, reason: str = "", samples: int | None = None,
                    coverage: float | None = None) -> str:
    """The calibration parameters as plain text (monospace lines)."""
    lines: list[str] = []
    if samples is not None:
        lines.append(f"samples in log    {samples}")
    if coverage is not None:
        lines.append(f"coverage (report) {100 * coverage:.1f} % of 80 cells")
    if cal is None:
        lines.append("state             no calibration accepted")
        if reason:
            lines.append(f"reason            {reason}")
        return "\n".join(lines)
    q, sm = cal.quality, cal.seed_model
    off = ", ".join(f"{v:.6g}" for v in cal.offset)
    lines += [
        f"model             {cal.model.value}   convention {cal.convention}",
        f"F                 {cal.field_strength:.6g} {cal.units}",
        f"offset            [{off}] (raw)",
        "matrix            corrected = matrix @ (raw - offset)",
    ]
    for row in cal.matrix:
        lines.append("                  [" + ", ".join(f"{v: .6g}" for v in row) + "]")
    lines += [
        f"kx ky kz          {sm.kx:.6g}  {sm.ky:.6g}  {sm.kz:.6g}  (raw per {cal.units})",
        f"alpha beta gamma  {sm.alpha_deg:.4f}  {sm.beta_deg:.4f}  {sm.gamma_deg:.4f}  deg",
        f"quality           samples {q.samples}, coverage {100 * q.coverage:.1f} %, "
        f"fit error {_fmt(100 * q.fit_error, '.3g')} %",
        f"                  condition {_fmt(q.condition, '.3g')}, positive definite "
        f"{q.positive_definite}",
        f"heading uncert.   {_fmt(cal.heading_uncertainty_deg, '.3g')} deg (1 sigma)",
    ]
    if cal.alignment is not None:
        rot = cal.extra.get("alignment", {}).get("rotation_deg")
        if rot is not None:
            lines.append("alignment         rotation " + ", ".join(f"{v:.2f}" for v in rot)
                         + " deg (mag -> body)")
    if cal.created:
        lines.append(f"created           {cal.created}")
    if reason:
        lines.append(f"note              {reason}")
    return "\n".join(lines)


def _draw_text(ax, text: str) -> None:
    ax.axis("off")
    ax.text(0.0, 1.0, text, ha="left", va="top", family="monospace", fontsize=8,
            transform=ax.transAxes)
    ax.set_title("calibration", fontsize=10, loc="left")


# ---------------------------------------------------------------- figures
class _Data:
    """What every panel needs, computed once."""

    def __init__(self, raw, cal, t_s, candidate, reason, raw_units, accel=None,
                 reference_heading_deg=None) -> None:
        arr = np.asarray(raw, dtype=float)
        if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] == 0:
            raise ValueError(f"raw must have shape (N, 3) with N > 0, got {arr.shape}")
        keep = np.all(np.isfinite(arr), axis=1)
        if not np.any(keep):
            raise ValueError("raw has no finite sample")
        self.raw = arr[keep]
        self.t_s = None
        if t_s is not None:
            t = np.asarray(t_s, dtype=float).reshape(-1)
            if t.shape[0] != arr.shape[0]:
                raise ValueError(f"t_s has {t.shape[0]} values for {arr.shape[0]} samples")
            self.t_s = t[keep]
        acc = None
        if accel is not None:
            acc = np.asarray(accel, dtype=float)
            if acc.shape != arr.shape:
                raise ValueError(f"accel must have shape {arr.shape}, got {acc.shape}")
            acc = acc[keep]
        ref = None
        if reference_heading_deg is not None:
            ref = np.asarray(reference_heading_deg, dtype=float).reshape(-1)
            if ref.shape[0] != arr.shape[0]:
                raise ValueError(f"reference_heading_deg has {ref.shape[0]} values for "
                                 f"{arr.shape[0]} samples")
            ref = ref[keep]
        self.cal = cal
        self.candidate = candidate
        self.reason = reason or ""
        self.raw_units = raw_units
        self.fit = cal.ellipsoid if cal is not None else (
            candidate.ellipsoid if candidate is not None else None)
        self.corr = cal.apply(self.raw) if cal is not None else None
        self.centre, self.centre_what = _centre(self.raw, cal, candidate)
        self.swing = _swing(self.raw, acc, cal, ref)


def _projection_panels(fig, gs, data: _Data, row: int) -> None:
    axes_raw = [fig.add_subplot(gs[row, k]) for k in range(3)]
    _draw_projections(axes_raw, data.raw, data.fit, data.raw_units)
    ax3 = fig.add_subplot(gs[row, 3], projection="3d")
    _draw_3d(ax3, data.raw, _RAW_COLOUR, "raw 3D", data.fit.center if data.fit else None,
             _inv_sqrt(data.fit.shape) if data.fit else None, _FIT_COLOUR)
    axes_c = [fig.add_subplot(gs[row + 1, k]) for k in range(3)]
    cal = data.cal
    _draw_corrected(axes_c, data.corr, cal.field_strength if cal else None,
                    cal.units if cal else "", data.reason)
    ax3c = fig.add_subplot(gs[row + 1, 3], projection="3d")
    if data.corr is not None:
        _draw_3d(ax3c, data.corr, _CORR_COLOUR, "corrected 3D", np.zeros(3),
                 np.eye(3) * cal.field_strength, _REF_COLOUR)
    else:
        ax3c.set_axis_off()
        ax3c.set_title("corrected 3D: no calibration", fontsize=10)


def _save(fig: Figure, path: str | os.PathLike[str], dpi: int) -> None:
    FigureCanvasAgg(fig)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(os.fspath(path), dpi=dpi, facecolor="white")


def write_report(
    raw: np.ndarray,
    cal: Calibration | None,
    t_s: np.ndarray | None,
    path_png: str | os.PathLike[str],
    *,
    reason: str | None = None,
    candidate: Calibration | None = None,
    title: str | None = None,
    raw_units: str = "raw",
    dpi: int = 90,
    accel: np.ndarray | None = None,
    reference_heading_deg: np.ndarray | None = None,
) -> str:
    """Write the overview PNG of a log (raw (N, 3), t_s (N,) s or None) and its calibration.

    ``cal`` None: no calibration was accepted; ``reason`` says why, and the raw
    panels use ``candidate`` (the last unaccepted fit) when given. ``accel`` (N, 3)
    m/s^2 tilt-compensates the swing curve's headings (level assumed without);
    ``reference_heading_deg`` (N,) is the true heading when known (simulations).
    Returns the path.
    """
    data = _Data(raw, cal, t_s, candidate, reason, raw_units, accel, reference_heading_deg)
    fig = Figure(figsize=(18, 24), layout="constrained")
    gs = fig.add_gridspec(5, 4, height_ratios=[1, 1, 0.7, 0.8, 1.1])
    _projection_panels(fig, gs, data, 0)
    _draw_magnitude(fig.add_subplot(gs[2, :]), data.raw, data.corr, data.t_s, cal, raw_units)
    _draw_residuals(fig.add_subplot(gs[3, :2]), data.corr, cal, data.reason)
    _draw_swing(fig.add_subplot(gs[3, 2:]), data.swing)
    frac = _draw_coverage(fig.add_subplot(gs[4, :2]), data.raw, data.centre, data.centre_what)
    _draw_text(fig.add_subplot(gs[4, 2:]),
               parameters_text(cal, reason=data.reason, samples=data.raw.shape[0],
                               coverage=frac))
    head = title or "magsphere calibration report"
    fig.suptitle(f"{head}\n{verdict(cal, data.reason)}", fontsize=14,
                 color="black" if cal is not None else "tab:red")
    _save(fig, path_png, dpi)
    return os.fspath(path_png)


def write_report_dir(
    directory: str | os.PathLike[str],
    raw: np.ndarray,
    cal: Calibration | None,
    t_s: np.ndarray | None = None,
    *,
    reason: str | None = None,
    candidate: Calibration | None = None,
    title: str | None = None,
    raw_units: str = "raw",
    dpi: int = 90,
    accel: np.ndarray | None = None,
    reference_heading_deg: np.ndarray | None = None,
) -> list[str]:
    """Write ``report.png`` (the overview), ``projections.png``, ``magnitude.png``,
    ``residuals.png``, ``swing.png``, ``coverage.png`` and ``index.md`` (verdict,
    parameters and links) into ``directory``.

    Returns the paths written.
    """
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    data = _Data(raw, cal, t_s, candidate, reason, raw_units, accel, reference_heading_deg)
    written = [write_report(raw, cal, t_s, out / "report.png", reason=reason,
                            candidate=candidate, title=title, raw_units=raw_units, dpi=dpi,
                            accel=accel, reference_heading_deg=reference_heading_deg)]

    fig = Figure(figsize=(18, 9), layout="constrained")
    _projection_panels(fig, fig.add_gridspec(2, 4), data, 0)
    _save(fig, out / "projections.png", dpi)
    written.append(os.fspath(out / "projections.png"))

    fig = Figure(figsize=(14, 4.5), layout="constrained")
    _draw_magnitude(fig.add_subplot(), data.raw, data.corr, data.t_s, cal, raw_units)
    _save(fig, out / "magnitude.png", dpi)
    written.append(os.fspath(out / "magnitude.png"))

    fig = Figure(figsize=(8, 4.5), layout="constrained")
    _draw_residuals(fig.add_subplot(), data.corr, cal, data.reason)
    _save(fig, out / "residuals.png", dpi)
    written.append(os.fspath(out / "residuals.png"))

    fig = Figure(figsize=(10, 5), layout="constrained")
    _draw_swing(fig.add_subplot(), data.swing)
    _save(fig, out / "swing.png", dpi)
    written.append(os.fspath(out / "swing.png"))

    fig = Figure(figsize=(10, 6), layout="constrained")
    frac = _draw_coverage(fig.add_subplot(), data.raw, data.centre, data.centre_what)
    _save(fig, out / "coverage.png", dpi)
    written.append(os.fspath(out / "coverage.png"))

    text = parameters_text(cal, reason=data.reason, samples=data.raw.shape[0], coverage=frac)
    heading = title or ("Calibration report" if cal is not None
                        else "Report: no calibration accepted")
    md = [
        f"# {heading}", "", f"**{verdict(cal, data.reason)}**", "",
        "![overview](report.png)", "",
        "## Calibration", "", "```", text, "```", "",
        "## Raw and corrected points", "", "![projections](projections.png)", "",
        "## |m| / F before and after", "", "![magnitude](magnitude.png)", "",
        "## Residuals", "", "![residuals](residuals.png)", "",
        "## Compass swing (heading deviation against heading)", "",
        "![swing](swing.png)", "",
        f"## Sphere coverage ({100 * frac:.0f} % of {N_COARSE} cells)", "",
        "![coverage](coverage.png)", "",
    ]
    (out / "index.md").write_text("\n".join(md), encoding="utf-8")
    written.append(os.fspath(out / "index.md"))
    return written
