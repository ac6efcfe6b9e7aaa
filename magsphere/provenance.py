"""Where a record came from: its creation time (ISO 8601 UTC) and the software version.

The estimator (online/) has no clock, so the calibrations it accepts carry
``created = None``. The application stamps them here, once per calibration
object, so the record the service persists and the one it publishes (and
answers gets with) say the same ``created`` for the same calibration.
"""

from __future__ import annotations

import collections
import threading
from datetime import UTC, datetime
from typing import Any

from magsphere import __version__
from magsphere.online.record import to_record
from magsphere.online.types import Calibration

#: Calibration objects whose stamp is remembered (newest kept). A fleet service
#: holds one calibration in force per vehicle; this covers a few thousand vehicles.
STAMPS_KEPT = 4096

_lock = threading.Lock()
#: id(cal) -> (cal, created); holding ``cal`` keeps its id from being reused.
_stamps: collections.OrderedDict[int, tuple[Calibration, str]] = collections.OrderedDict()


def now_iso() -> str:
    """The current time, ISO 8601 UTC to the second (e.g. 2026-12-18T14:05:00+00:00)."""
    return datetime.now(UTC).isoformat(timespec="seconds")


def created_of(cal: Calibration) -> str:
    """``cal.created``, or the time this calibration object was first stamped."""
    if cal.created is not None:
        return cal.created
    with _lock:
        hit = _stamps.get(id(cal))
        if hit is not None and hit[0] is cal:
            _stamps.move_to_end(id(cal))
            return hit[1]
        created = now_iso()
        _stamps[id(cal)] = (cal, created)
        while len(_stamps) > STAMPS_KEPT:
            _stamps.popitem(last=False)
        return created


def record_of(cal: Calibration) -> dict[str, Any]:
    """The record of ``cal`` with ``created`` and ``software_version`` filled in."""
    return to_record(cal, created=created_of(cal), software_version=__version__)


__all__ = ["STAMPS_KEPT", "created_of", "now_iso", "record_of"]
