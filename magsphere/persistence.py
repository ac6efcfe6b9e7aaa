"""Calibration records on disk: atomic, durable writes and validated reads.

A write goes to a temporary file in the same folder, is flushed and fsync'ed,
renamed over the target (atomic on POSIX) and the folder is fsync'ed, so a
``kill -9`` or power loss at any moment leaves either the old or the new record,
never a torn one.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from typing import Any

from magsphere.online.record import from_record, to_record
from magsphere.online.types import Calibration, CalibrationError


class PersistError(OSError):
    """The record could not be written (disk full, read-only folder, ...)."""


def write_text_atomic(path: str, text: str, *, durable: bool = True) -> None:
    """Replace ``path`` with ``text`` atomically (fsync'ed when ``durable``)."""
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".magsphere-", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            if durable:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, path)
        if durable:
            dfd = os.open(folder, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def calibration_path(state_dir: str, vehicle: str) -> str:
    """Where a vehicle's record lives: ``STATE_DIR/<vehicle>.calibration.json`` (characters
    other than letters, digits, ``-_.`` replaced by ``_``)."""
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in vehicle)
    return os.path.join(state_dir, f"{safe}.calibration.json")


def _finite_or_none(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite_or_none(v) for v in value]
    return value


def record_json(record: dict[str, Any]) -> str:
    """JSON text of a record; non-finite numbers become null (never NaN tokens)."""
    return json.dumps(_finite_or_none(record), indent=2, allow_nan=False) + "\n"


def save_calibration(path: str, cal: Calibration) -> None:
    """Persist an accepted calibration atomically; raises PersistError."""
    try:
        write_text_atomic(path, record_json(to_record(cal)))
    except OSError as exc:
        raise PersistError(exc.errno, f"cannot persist the calibration to {path}: {exc}") from exc


def load_calibration(path: str) -> Calibration | None:
    """The stored calibration, None when there is none; CalibrationError when unusable."""
    try:
        with open(path, encoding="utf-8") as fh:
            rec = json.load(fh)
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot read: {exc}") from None
    except json.JSONDecodeError as exc:
        raise CalibrationError(f"{path}: not valid JSON: {exc}") from None
    try:
        return from_record(rec)
    except (CalibrationError, TypeError, ValueError) as exc:
        raise CalibrationError(f"{path}: not a usable calibration: {exc}") from None
