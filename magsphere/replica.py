"""The latest accepted calibration record of every vehicle of a shared fleet.

Every sharded instance keeps, for every vehicle whose record it sees (published
on ``vehicle/*/mag/calibration`` or fetched from the others when it joins), the
newest accepted one: in memory (it answers the others' fetches with them) and,
for the vehicles it has no pipeline for, on disk in its state folder as
``<vehicle>.calibration.json``, written atomically and durably by
:func:`magsphere.persistence.write_text_atomic`. When the vehicle's owner dies or
hands it over, the new owner's pipeline loads that file: a warm start from the
record its previous owner published. The vehicles it serves itself are
persisted by their pipelines, not here.

Records are ordered by their ``created`` time; an older one never replaces a
newer one. Disk writes run on a thread of their own (a transport thread must not
wait for an fsync); the last record of a vehicle waiting there replaces the one
before it.

Around a handover the file and the pipeline meet, and the file must never be a
record behind the newest one seen:

* **out** (this instance drops its pipeline): records the new owner published
  during the handover window were not written (the pipeline still owned the
  file), and the pipeline's last persist wrote its own, older one. The caller
  calls :meth:`RecordReplica.handed_out` after the pipeline is gone: the newest
  record held is written again.
* **in** (a pipeline is about to be created): a record still waiting for the
  writer thread would be skipped once the pipeline exists, and the pipeline
  would load the one before it. The caller calls :meth:`RecordReplica.write_now`
  first.
"""

from __future__ import annotations

import datetime
import enum
import json
import logging
import os
import threading
from collections.abc import Callable

from magsphere.online.record import from_record
from magsphere.persistence import calibration_path, record_json, write_text_atomic

log = logging.getLogger(__name__)

ENCODING_JSON = "application/json"


class Offer(enum.Enum):
    """What became of a record offered to the replica (counted by name)."""

    KEPT = "kept"
    OLDER = "older"
    NOT_ACCEPTED = "not_accepted"
    INVALID = "invalid"


def _created(rec: dict) -> datetime.datetime | None:
    text = rec.get("created")
    if not isinstance(text, str):
        return None
    try:
        t = datetime.datetime.fromisoformat(text)
    except ValueError:
        return None
    return t if t.tzinfo is not None else t.replace(tzinfo=datetime.UTC)


_EPOCH = datetime.datetime(1970, 1, 1, tzinfo=datetime.UTC)


class RecordReplica:
    """Records by vehicle; ``has_pipeline(vehicle)`` says which ones not to write."""

    def __init__(self, state_dir: str | None, has_pipeline: Callable[[str], bool]) -> None:
        self.state_dir = state_dir
        self._has_pipeline = has_pipeline
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._records: dict[str, tuple[datetime.datetime, bytes, str]] = {}
        self._pending: dict[str, str] = {}  # vehicle -> record text to write
        # held from taking a pending record to its write done: write_now must not
        # return while the writer thread is still writing that vehicle's file
        self._io = threading.Lock()
        self._closed = False
        self.counters: dict[str, int] = {o.value: 0 for o in Offer}
        self.counters.update(written=0, write_failures=0, skipped_served=0,
                             rewritten_after_handover=0)
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------- intake
    def offer(self, vehicle: str, payload: bytes) -> Offer:
        """A record seen for ``vehicle`` (any thread)."""
        verdict, entry = self._judge(payload)
        with self._lock:
            if verdict is Offer.KEPT:
                old = self._records.get(vehicle)
                if old is not None and old[0] > entry[0]:
                    verdict = Offer.OLDER
                else:
                    self._records[vehicle] = entry
                    if self.state_dir is not None:
                        self._pending[vehicle] = entry[2]
                        self._wake.notify()
            self.counters[verdict.value] += 1
        return verdict

    @staticmethod
    def _judge(payload: bytes) -> tuple[Offer, tuple]:
        try:
            rec = json.loads(payload)
            if not isinstance(rec, dict):
                return Offer.INVALID, ()
            if rec.get("state") != "accepted":
                return Offer.NOT_ACCEPTED, ()
            from_record(rec)  # usable by a pipeline's warm start (else refused there)
        except (ValueError, TypeError, ArithmeticError, KeyError, AttributeError):
            return Offer.INVALID, ()
        return Offer.KEPT, (_created(rec) or _EPOCH, bytes(payload), record_json(rec))

    # --------------------------------------------------------------- reads
    def payload(self, vehicle: str) -> bytes | None:
        with self._lock:
            e = self._records.get(vehicle)
        return None if e is None else e[1]

    def vehicles(self) -> list[str]:
        with self._lock:
            return sorted(self._records)

    def replies(self, prefix: str) -> list[tuple[str, bytes, str]]:
        """Every record held, as ``(<prefix>/<vehicle>, payload, encoding)`` replies."""
        with self._lock:
            items = [(v, e[1]) for v, e in self._records.items()]
        return [(f"{prefix}/{v}", p, ENCODING_JSON) for v, p in items]

    # ---------------------------------------------------------- handovers
    def handed_out(self, vehicle: str) -> bool:
        """``vehicle``'s pipeline here is gone: queue the newest record held for disk
        (it may be newer than the one that pipeline persisted last). False if none."""
        with self._lock:
            e = self._records.get(vehicle)
            if e is None or self.state_dir is None:
                return False
            self._pending[vehicle] = e[2]
            self._wake.notify()
        self.counters["rewritten_after_handover"] += 1
        return True

    def write_now(self, vehicle: str) -> bool:
        """Write ``vehicle``'s pending record on the calling thread, before a pipeline
        for it is created (which loads the file). False if nothing was pending."""
        with self._io:
            with self._lock:
                text = self._pending.pop(vehicle, None)
            if text is None:
                return False
            self._write(vehicle, text)
        return True

    # --------------------------------------------------------------- disk
    def start(self) -> None:
        if self.state_dir is None or self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name="magsphere-replica", daemon=True)
        self._thread.start()

    def flush(self) -> None:
        """Write what is pending now, on the calling thread."""
        while True:
            with self._io:
                with self._lock:
                    if not self._pending:
                        return
                    vehicle = next(iter(self._pending))
                    text = self._pending.pop(vehicle)
                self._write(vehicle, text)

    def _run(self) -> None:
        while True:
            with self._lock:
                while not self._pending and not self._closed:
                    self._wake.wait()
                if self._closed and not self._pending:
                    return
            with self._io:
                with self._lock:
                    if not self._pending:  # write_now took it meanwhile
                        continue
                    vehicle = next(iter(self._pending))
                    text = self._pending.pop(vehicle)
                self._write(vehicle, text)

    def _write(self, vehicle: str, text: str) -> None:
        if self._has_pipeline(vehicle):  # its pipeline persists its own record
            self.counters["skipped_served"] += 1
            return
        path = calibration_path(self.state_dir, vehicle)
        try:
            os.makedirs(self.state_dir, exist_ok=True)
            write_text_atomic(path, text)
        except OSError as exc:
            self.counters["write_failures"] += 1
            log.error("cannot keep the replicated record of %s in %s: %s", vehicle, path, exc)
            return
        self.counters["written"] += 1

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._wake.notify()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            self._thread = None
