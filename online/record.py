"""The calibration record (CONVENTIONS.md, format "magsphere.calibration/1") as a dict.

This module maps a :class:`Calibration` to and from plain JSON-ready values; it
does no I/O. ``from_record`` validates everything and raises CalibrationError
naming the offending key, so a corrupt or hand-edited file is refused clearly.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .types import Calibration, CalibrationError, FitModel, FitQuality, SeedModel

FORMAT = "magsphere.calibration/1"
_SEED_KEYS = ("kx", "ky", "kz", "alpha_deg", "beta_deg", "gamma_deg")


def to_record(
    cal: Calibration, *, created: str | None = None, software_version: str | None = None
) -> dict[str, Any]:
    """JSON-ready record of an accepted calibration.

    ``created`` (ISO 8601 UTC) fills in a calibration that has none (this module
    has no clock: the caller passes the time); ``software_version`` is added unless
    the calibration already carries one (a stored record keeps its origin's).
    """
    q = cal.quality
    rec: dict[str, Any] = {
        "format": FORMAT,
        "offset": [float(v) for v in cal.offset],
        "matrix": [[float(v) for v in row] for row in cal.matrix],
        "field_strength": float(cal.field_strength),
        "units": cal.units,
        "convention": cal.convention,
        "seed_model": {k: float(getattr(cal.seed_model, k)) for k in _SEED_KEYS},
        "quality": {
            "samples": int(q.samples),
            "coverage": float(q.coverage),
            "fit_error": float(q.fit_error),
            "condition": float(q.condition) if math.isfinite(q.condition) else None,
            "positive_definite": bool(q.positive_definite),
        },
        "state": "accepted",
        "created": cal.created if cal.created is not None else created,
        "model": cal.model.value,
        "heading_uncertainty_deg": cal.heading_uncertainty_deg,
    }
    if software_version is not None:
        rec["software_version"] = software_version
    rec.update(cal.extra)
    if cal.alignment is not None:
        info = dict(cal.extra.get("alignment", {}))
        info["matrix"] = [[float(v) for v in row] for row in cal.alignment]
        rec["alignment"] = info
    return rec


def _number(rec: dict[str, Any], key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CalibrationError(f"calibration record: {key} must be a finite number, got {value!r}")
    return float(value)


def _vector(rec: dict[str, Any], key: str, shape: tuple[int, ...]) -> np.ndarray:
    if key not in rec:
        raise CalibrationError(f"calibration record: missing key {key!r}")
    try:
        arr = np.array(rec[key], dtype=float)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"calibration record: {key} is not numeric: {exc}") from None
    if arr.shape != shape:
        raise CalibrationError(
            f"calibration record: {key} must have shape {shape}, got {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"calibration record: {key} contains NaN or infinity")
    return arr


def from_record(rec: Any) -> Calibration:
    """Calibration from a record dict (validated; raises CalibrationError)."""
    if not isinstance(rec, dict):
        raise CalibrationError("calibration record must be a JSON object")
    if rec.get("format") != FORMAT:
        raise CalibrationError(
            f"calibration record: format must be {FORMAT!r}, got {rec.get('format')!r}"
        )
    if rec.get("state") != "accepted":
        raise CalibrationError(
            f"calibration record: state is {rec.get('state')!r}, only 'accepted' records are usable"
        )
    offset = _vector(rec, "offset", (3,))
    matrix = _vector(rec, "matrix", (3, 3))
    f = _number(rec, "field_strength", rec.get("field_strength"))
    units = rec.get("units")
    if not isinstance(units, str) or not units:
        raise CalibrationError("calibration record: units must be a non-empty string")
    seed_raw = rec.get("seed_model")
    if not isinstance(seed_raw, dict):
        raise CalibrationError("calibration record: seed_model must be an object")
    seed = SeedModel(**{k: _number(rec, f"seed_model.{k}", seed_raw.get(k)) for k in _SEED_KEYS})
    q = rec.get("quality")
    if not isinstance(q, dict):
        raise CalibrationError("calibration record: quality must be an object")
    cond = q.get("condition")
    quality = FitQuality(
        samples=int(_number(rec, "quality.samples", q.get("samples"))),
        coverage=_number(rec, "quality.coverage", q.get("coverage")),
        fit_error=_number(rec, "quality.fit_error", q.get("fit_error")),
        condition=math.inf if cond is None else _number(rec, "quality.condition", cond),
        positive_definite=bool(q.get("positive_definite")),
    )
    if not quality.positive_definite:
        raise CalibrationError("calibration record: quality.positive_definite is not true")
    try:
        model = FitModel(rec.get("model", "ellipsoid"))
    except ValueError:
        raise CalibrationError(f"calibration record: unknown model {rec.get('model')!r}") from None
    unc = rec.get("heading_uncertainty_deg")
    unc = None if unc is None else _number(rec, "heading_uncertainty_deg", unc)
    alignment = None
    if rec.get("alignment") is not None:
        al = rec["alignment"]
        if not isinstance(al, dict) or "matrix" not in al:
            raise CalibrationError("calibration record: alignment must be an object with 'matrix'")
        alignment = _vector(al, "matrix", (3, 3))
    created = rec.get("created")
    known = {
        "format", "offset", "matrix", "field_strength", "units", "convention", "seed_model",
        "quality", "state", "created", "model", "heading_uncertainty_deg",
    }
    return Calibration(
        offset=offset, matrix=matrix, field_strength=f, units=units,
        convention=rec.get("convention"), seed_model=seed, quality=quality, model=model,
        heading_uncertainty_deg=unc, created=created if isinstance(created, str) else None,
        extra={k: v for k, v in rec.items() if k not in known},
        alignment=alignment,
    )
