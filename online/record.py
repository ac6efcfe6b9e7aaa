"""The calibration record (CONVENTIONS.md, format "magsphere.calibration/1") as a dict.

This module maps a :class:`Calibration` to and from plain JSON-ready values and
parses record text with limits; it does no I/O. ``parse_record_json`` and
``from_record`` check syntax and meaning and raise only :class:`RecordError` (a
CalibrationError with a :class:`RecordReason` code) naming the offending key, so a
corrupt, hostile or hand-edited record is refused clearly and never crashes a reader.
"""

from __future__ import annotations

import enum
import json
import math
import re
from typing import Any

import numpy as np

from .seed_model import k_matrix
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


class RecordReason(enum.StrEnum):
    """Why a record was refused (produced where the fault is found, never parsed from text)."""

    TOO_LARGE = "too_large"            # text longer than MAX_RECORD_CHARS
    TOO_DEEP = "too_deep"              # nesting deeper than MAX_RECORD_DEPTH
    NUMBER_TOO_LONG = "number_too_long"  # a number literal of more than MAX_NUMBER_DIGITS
    NOT_JSON = "not_json"              # syntax error, NaN/Infinity token, duplicate key
    BAD_STRING = "bad_string"          # a string that is not Unicode text (lone surrogate)
    UNREADABLE = "unreadable"          # the file cannot be read or is not UTF-8
    NOT_OBJECT = "not_object"          # the record (or a part that must be) is no object
    WRONG_FORMAT = "wrong_format"      # "format" is not magsphere.calibration/1
    NOT_ACCEPTED = "not_accepted"      # "state" is not "accepted"
    MISSING = "missing"                # a required key is absent
    NOT_NUMBER = "not_number"          # a value that must be a number is not one
    NOT_FINITE = "not_finite"          # NaN or infinity where a number is used
    OUT_OF_RANGE = "out_of_range"      # a number outside its documented range
    BAD_SHAPE = "bad_shape"            # a vector or matrix of the wrong shape
    BAD_MATRIX = "bad_matrix"          # not symmetric positive definite / not the seed K^-1
    BAD_VALUE = "bad_value"            # any other value of the wrong kind (units, model, ...)


class RecordError(CalibrationError):
    """A calibration record that is refused; ``reason`` is a :class:`RecordReason`.

    The one error type of the record readers (text, dict): whatever the input, they
    return a Calibration or raise this (a CalibrationError, so a ValueError).
    """

    def __init__(self, reason: RecordReason, message: str) -> None:
        super().__init__(message)
        self.reason = reason


#: Longest record text accepted (characters). A record is about 2 kB; a state file
#: or reply a thousand times larger is not one, and is refused before parsing.
MAX_RECORD_CHARS = 1 << 20
#: Deepest nesting of arrays/objects accepted in a record (a record needs 3).
MAX_RECORD_DEPTH = 32
#: Longest number literal accepted (digits and signs, exponent included). A double
#: needs 17 significant digits; a 400-digit integer overflows a float.
MAX_NUMBER_DIGITS = 40
#: Largest magnitude of any number of a record (offset, matrix, field strength,
#: seed gains, in their own units). No sensor unit comes near it; it keeps every
#: product of the calibration finite in double precision.
MAX_ABS_VALUE = 1.0e12
#: Largest relative fit error (RMS of |corrected|/F - 1) a usable record can carry:
#: at 1 (100 %) the calibration explains nothing of the field.
MAX_FIT_ERROR = 1.0
#: Relative tolerance (of the largest entry) of the symmetric-matrix check and of
#: the seed check K^-1 K = I; JSON round trips are exact, hand edits are not.
MATRIX_REL_TOL = 1.0e-6

_STRUCT = re.compile(r'"(?:[^"\\]|\\.)*"|[\[\]{}]')


def _fail(reason: RecordReason, text: str) -> RecordError:
    return RecordError(reason, f"calibration record: {text}")


def _check_depth(text: str) -> None:
    """Refuse nesting deeper than MAX_RECORD_DEPTH before the parser recurses into it."""
    depth = 0
    for tok in _STRUCT.findall(text):
        if tok in "[{":
            depth += 1
            if depth > MAX_RECORD_DEPTH:
                raise _fail(RecordReason.TOO_DEEP, f"nested deeper than {MAX_RECORD_DEPTH} levels")
        elif tok in "]}":
            depth -= 1


def _parse_number(kind: type, literal: str) -> Any:
    if len(literal) > MAX_NUMBER_DIGITS:
        raise _fail(RecordReason.NUMBER_TOO_LONG,
                    f"a number of {len(literal)} characters (more than {MAX_NUMBER_DIGITS})")
    return kind(literal)


def _bad_constant(name: str) -> Any:
    raise _fail(RecordReason.NOT_JSON, f"non-finite number {name} is not allowed")


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _fail(RecordReason.NOT_JSON, f"duplicate key {key[:40]!r}")
        out[key] = value
    return out


def parse_record_json(text: str) -> Any:
    """JSON text of a record parsed with limits; raises RecordError, never anything else.

    Bounded in size (MAX_RECORD_CHARS), depth (MAX_RECORD_DEPTH) and number length
    (MAX_NUMBER_DIGITS); NaN/Infinity tokens and duplicate keys are refused.
    """
    if not isinstance(text, str):
        raise _fail(RecordReason.NOT_JSON, f"expected text, got {type(text).__name__}")
    if len(text) > MAX_RECORD_CHARS:
        raise _fail(RecordReason.TOO_LARGE,
                    f"{len(text)} characters, more than {MAX_RECORD_CHARS}")
    _check_depth(text)
    try:
        return json.loads(
            text, parse_int=lambda s: _parse_number(int, s),
            parse_float=lambda s: _parse_number(float, s),
            parse_constant=_bad_constant, object_pairs_hook=_no_duplicates,
        )
    except RecordError:
        raise
    except json.JSONDecodeError as exc:
        raise _fail(RecordReason.NOT_JSON, f"not valid JSON: {exc}") from None
    except (ValueError, RecursionError) as exc:  # guards; the limits above come first
        raise _fail(RecordReason.NOT_JSON, f"not valid JSON: {exc}") from None


def record_from_json(text: str) -> Calibration:
    """Calibration from the JSON text of a record (parse_record_json, then from_record)."""
    return from_record(parse_record_json(text))


def _check_strings(value: Any, path: str, depth: int = 0) -> None:
    """Every string (and key) is Unicode text and the nesting is bounded."""
    if depth > MAX_RECORD_DEPTH:
        raise _fail(RecordReason.TOO_DEEP, f"{path} is nested deeper than {MAX_RECORD_DEPTH}")
    if isinstance(value, str):
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            raise _fail(RecordReason.BAD_STRING,
                        f"{path} holds a string that is not Unicode text "
                        "(a lone surrogate)") from None
    elif isinstance(value, dict):
        for k, v in value.items():
            _check_strings(k, f"{path} key", depth + 1)
            _check_strings(v, f"{path}.{k}", depth + 1)
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_strings(v, f"{path}[{i}]", depth + 1)


def _number(key: str, value: Any, lo: float = -MAX_ABS_VALUE, hi: float = MAX_ABS_VALUE) -> float:
    """A finite number in [lo, hi] (bool is not a number; huge integers are refused)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _fail(RecordReason.MISSING if value is None else RecordReason.NOT_NUMBER,
                    f"{key} must be a finite number, got {_short(value)}")
    try:
        f = float(value)
    except OverflowError:
        raise _fail(RecordReason.OUT_OF_RANGE, f"{key} is out of range") from None
    if not math.isfinite(f):
        raise _fail(RecordReason.NOT_FINITE, f"{key} must be a finite number, got {f!r}")
    if not lo <= f <= hi:
        raise _fail(RecordReason.OUT_OF_RANGE, f"{key} = {f:g} is outside [{lo:g}, {hi:g}]")
    return f


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value) if not isinstance(value, (int, float)) or isinstance(value, bool) \
        or abs(value) < 10 ** 30 else f"a number of {len(str(int(value)))} digits"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _vector(rec: dict[str, Any], key: str, shape: tuple[int, ...]) -> np.ndarray:
    if key not in rec:
        raise _fail(RecordReason.MISSING, f"missing key {key!r}")
    value = rec[key]
    rows = value if len(shape) == 2 and isinstance(value, list) else [value]
    if not all(isinstance(r, list) and len(r) == shape[-1] for r in rows) or \
            len(rows) != (shape[0] if len(shape) == 2 else 1):
        got = f"{len(value)} elements" if isinstance(value, list) else _short(value)
        raise _fail(RecordReason.BAD_SHAPE, f"{key} must have shape {shape}, got {got}")
    nums = [[_number(f"{key}[{i}][{j}]" if len(shape) == 2 else f"{key}[{j}]", v)
             for j, v in enumerate(r)] for i, r in enumerate(rows)]
    return np.array(nums, dtype=float).reshape(shape)


def _check_matrix(matrix: np.ndarray, convention: Any, seed: SeedModel) -> None:
    """The matrix means what its convention says (CONVENTIONS.md, error model)."""
    scale = float(np.max(np.abs(matrix)))
    if scale == 0.0:
        raise _fail(RecordReason.BAD_MATRIX, "matrix is zero")
    if convention == "symmetric":
        if np.max(np.abs(matrix - matrix.T)) > MATRIX_REL_TOL * scale:
            raise _fail(RecordReason.BAD_MATRIX,
                        "matrix is not symmetric (convention 'symmetric')")
        eig = np.linalg.eigvalsh(0.5 * (matrix + matrix.T))
        if eig[0] <= MATRIX_REL_TOL * scale:
            raise _fail(RecordReason.BAD_MATRIX,
                        f"matrix is not positive definite (smallest eigenvalue {eig[0]:.3g})")
    elif convention == "seed":
        # the paper's K^-1: its own check is K^-1 K = I with K from seed_model
        if not (seed.kx > 0 and seed.ky > 0 and seed.kz > 0):
            raise _fail(RecordReason.OUT_OF_RANGE, "seed_model gains kx, ky, kz must be > 0")
        if max(abs(seed.alpha_deg), abs(seed.beta_deg), abs(seed.gamma_deg)) >= 90.0:
            raise _fail(RecordReason.OUT_OF_RANGE,
                        "seed_model angles must lie within (-90, 90) degrees")
        if np.max(np.abs(matrix @ k_matrix(seed) - np.eye(3))) > MATRIX_REL_TOL:
            raise _fail(RecordReason.BAD_MATRIX,
                        "matrix is not K^-1 of its seed_model (convention 'seed')")
    else:
        raise _fail(RecordReason.BAD_VALUE,
                    f"convention must be 'symmetric' or 'seed', got {_short(convention)}")


#: Most one-sigma steps of a record's "spread" (online.spread_record.MAX_SPREAD_STEPS).
MAX_SPREAD_STEPS = 9


def _check_spread(value: Any) -> None:
    """``spread``: {"steps": K <= MAX_SPREAD_STEPS lists of 12 finite numbers}."""
    if not isinstance(value, dict) or "steps" not in value:
        raise _fail(RecordReason.NOT_OBJECT, "spread must be an object with 'steps' or null")
    steps = value["steps"]
    if not isinstance(steps, list) or not 1 <= len(steps) <= MAX_SPREAD_STEPS:
        got = f"{len(steps)} steps" if isinstance(steps, list) else _short(steps)
        raise _fail(RecordReason.BAD_SHAPE,
                    f"spread.steps must be 1..{MAX_SPREAD_STEPS} lists of 12 numbers, got {got}")
    for i, step in enumerate(steps):
        if not isinstance(step, list) or len(step) != 12:
            got = f"{len(step)} elements" if isinstance(step, list) else _short(step)
            raise _fail(RecordReason.BAD_SHAPE,
                        f"spread.steps[{i}] must be 12 numbers (a 3x4 map), got {got}")
        for j, v in enumerate(step):
            _number(f"spread.steps[{i}][{j}]", v)


def from_record(rec: Any) -> Calibration:
    """Calibration from a record dict, checked for meaning; raises RecordError only.

    Beyond the syntax: every number finite and within MAX_ABS_VALUE, the field
    strength positive, the matrix symmetric positive definite (convention
    "symmetric") or K^-1 of its own seed_model (convention "seed"), the quality
    figures in range (samples >= 1, coverage in (0, 1], fit error in
    [0, MAX_FIT_ERROR], condition >= 1), the heading uncertainty in [0, 180] deg,
    the calibration spread (``spread``: 1..MAX_SPREAD_STEPS steps of 12 finite
    numbers, or absent/null), every string Unicode text.
    """
    try:
        return _from_record(rec)
    except RecordError:
        raise
    except CalibrationError as exc:  # from the Calibration dataclass's own checks
        raise _fail(RecordReason.BAD_VALUE, str(exc)) from None


def _from_record(rec: Any) -> Calibration:
    if not isinstance(rec, dict):
        raise _fail(RecordReason.NOT_OBJECT, "must be a JSON object")
    _check_strings(rec, "record")
    if rec.get("format") != FORMAT:
        raise _fail(RecordReason.WRONG_FORMAT,
                    f"format must be {FORMAT!r}, got {_short(rec.get('format'))}")
    if rec.get("state") != "accepted":
        raise _fail(RecordReason.NOT_ACCEPTED,
                    f"state is {_short(rec.get('state'))}, only 'accepted' records are usable")
    offset = _vector(rec, "offset", (3,))
    matrix = _vector(rec, "matrix", (3, 3))
    f = _number("field_strength", rec.get("field_strength"))
    if f <= 0:
        raise _fail(RecordReason.OUT_OF_RANGE, f"field_strength must be > 0, got {f:g}")
    units = rec.get("units")
    if not isinstance(units, str) or not units or len(units) > 32:
        raise _fail(RecordReason.BAD_VALUE,
                    "units must be a non-empty string of at most 32 characters")
    seed_raw = rec.get("seed_model")
    if not isinstance(seed_raw, dict):
        raise _fail(RecordReason.NOT_OBJECT, "seed_model must be an object")
    seed = SeedModel(**{k: _number(f"seed_model.{k}", seed_raw.get(k)) for k in _SEED_KEYS})
    convention = rec.get("convention")
    _check_matrix(matrix, convention, seed)
    q = rec.get("quality")
    if not isinstance(q, dict):
        raise _fail(RecordReason.NOT_OBJECT, "quality must be an object")
    cond = q.get("condition")
    samples = _number("quality.samples", q.get("samples"), 1.0)
    if samples != int(samples):
        raise _fail(RecordReason.OUT_OF_RANGE, "quality.samples must be a whole number")
    coverage = _number("quality.coverage", q.get("coverage"), 0.0, 1.0)
    if coverage <= 0.0:
        raise _fail(RecordReason.OUT_OF_RANGE, "quality.coverage must be > 0")
    quality = FitQuality(
        samples=int(samples),
        coverage=coverage,
        fit_error=_number("quality.fit_error", q.get("fit_error"), 0.0, MAX_FIT_ERROR),
        condition=math.inf if cond is None else _number("quality.condition", cond, 1.0,
                                                        math.inf),
        positive_definite=q.get("positive_definite") is True,
    )
    if not quality.positive_definite:
        raise _fail(RecordReason.BAD_VALUE, "quality.positive_definite is not true")
    try:
        model = FitModel(rec.get("model", "ellipsoid"))
    except ValueError:
        raise _fail(RecordReason.BAD_VALUE,
                    f"unknown model {_short(rec.get('model'))}") from None
    unc = rec.get("heading_uncertainty_deg")
    unc = None if unc is None else _number("heading_uncertainty_deg", unc, 0.0, 180.0)
    alignment = None
    if rec.get("alignment") is not None:
        al = rec["alignment"]
        if not isinstance(al, dict):
            raise _fail(RecordReason.NOT_OBJECT, "alignment must be an object with 'matrix'")
        if "matrix" in al:
            alignment = _vector(al, "matrix", (3, 3))
        elif not isinstance(al.get("refused"), str):
            # an estimate the fit refused is reported without a matrix (and not applied)
            raise _fail(RecordReason.NOT_OBJECT, "alignment must be an object with 'matrix' "
                        "(or, when the estimate was refused, 'refused' saying why)")
    validity = rec.get("validity")
    if validity is not None:
        if not isinstance(validity, dict):
            raise _fail(RecordReason.NOT_OBJECT, "validity must be an object or null")
        tilt = validity.get("max_tilt_deg")
        if tilt is not None:
            _number("validity.max_tilt_deg", tilt, 0.0, 180.0)
    if rec.get("spread") is not None:
        _check_spread(rec["spread"])
    created = rec.get("created")
    known = {
        "format", "offset", "matrix", "field_strength", "units", "convention", "seed_model",
        "quality", "state", "created", "model", "heading_uncertainty_deg",
    }
    return Calibration(
        offset=offset, matrix=matrix, field_strength=f, units=units,
        convention=convention, seed_model=seed, quality=quality, model=model,
        heading_uncertainty_deg=unc, created=created if isinstance(created, str) else None,
        extra={k: v for k, v in rec.items() if k not in known},
        alignment=alignment,
    )
