"""Calibration records on disk: atomic, durable writes and validated reads.

A write (magsphere/atomic_file.py) goes to a temporary file in the same folder,
is flushed and fsync'ed, renamed over the target (atomic on POSIX) and the folder
is fsync'ed, so a ``kill -9`` or power loss at any moment leaves either the old or
the new record, never a torn one.
"""

from __future__ import annotations

import fcntl
import json
import logging
import math
import os
import stat
import time
from typing import Any

from magsphere import vehicle_id
from magsphere.atomic_file import TMP_PREFIX, TMP_SUFFIX, write_text_atomic
from magsphere.online.record import (
    MAX_RECORD_CHARS,
    RecordError,
    RecordReason,
    from_record,
    parse_record_json,
)
from magsphere.online.types import Calibration
from magsphere.provenance import record_of

__all__ = ["TMP_ORPHAN_AGE_S", "TMP_PREFIX", "TMP_SUFFIX", "PersistError", "calibration_path",
           "load_calibration", "record_json", "save_calibration", "sweep_temp_files",
           "write_text_atomic"]

log = logging.getLogger(__name__)

#: A writer holds an exclusive flock on its temporary file until it is renamed, so
#: a file whose lock can be taken has no writer left (kill -9 releases the lock).
#: Files younger than this (s, modification time) are left alone all the same: the
#: lock is taken a few microseconds after the file is created.
TMP_ORPHAN_AGE_S = 1.0


class PersistError(OSError):
    """The record could not be written (disk full, read-only folder, ...)."""


def calibration_path(state_dir: str, vehicle: str) -> str:
    """Where a vehicle's record lives: ``STATE_DIR/<vehicle_id.state_file_name(vehicle)>``
    (the file its pipeline reads and writes)."""
    return os.path.join(state_dir, vehicle_id.state_file_name(vehicle))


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
        write_text_atomic(path, record_json(record_of(cal)))
    except OSError as exc:
        raise PersistError(exc.errno, f"cannot persist the calibration to {path}: {exc}") from exc


def load_calibration(path: str) -> Calibration | None:
    """The stored calibration, None when there is none; RecordError when unusable.

    RecordError (a CalibrationError) is the only error: an unreadable, oversized,
    hostile or meaningless file is refused with its reason, never a crash.
    """
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read(MAX_RECORD_CHARS + 1)  # bounded: a huge file is not read whole
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise RecordError(RecordReason.UNREADABLE, f"{path}: cannot read: {exc}") from None
    try:
        return from_record(parse_record_json(text))
    except RecordError as exc:
        raise RecordError(exc.reason, f"{path}: not a usable calibration: {exc}") from None


def sweep_temp_files(folder: str, now: float | None = None) -> list[str]:
    """Remove orphaned ``.magsphere-*.tmp`` files of ``folder`` (not its subfolders).

    Only regular files of our own name pattern whose writer is gone (their flock
    can be taken) and older than TMP_ORPHAN_AGE_S are removed: never a symlink, a
    folder, anyone else's file or the file of a live writer (another instance
    sharing the folder). Returns the names removed; errors are logged, never
    raised (a sweep must not stop a start).
    """
    now = time.time() if now is None else now
    removed: list[str] = []
    try:
        entries = list(os.scandir(folder))
    except OSError as exc:
        if not isinstance(exc, FileNotFoundError):
            log.warning("cannot sweep temporary files in %s: %s", folder, exc)
        return removed
    for e in entries:
        if not (e.name.startswith(TMP_PREFIX) and e.name.endswith(TMP_SUFFIX)):
            continue
        try:
            st = e.stat(follow_symlinks=False)
            if not stat.S_ISREG(st.st_mode) or now - st.st_mtime < TMP_ORPHAN_AGE_S:
                continue
            fd = os.open(e.path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
            try:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    continue  # a live writer
                os.unlink(e.path)
            finally:
                os.close(fd)
        except OSError as exc:
            log.warning("cannot remove the temporary file %s: %s", e.path, exc)
            continue
        removed.append(e.name)
    if removed:
        log.info("removed %d orphaned temporary file(s) in %s", len(removed), folder)
    return removed
