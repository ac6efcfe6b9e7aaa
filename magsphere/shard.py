"""A sharded fleet instance over Zenoh: membership, frame filter, handovers, replicas.

``magsphere run --vehicle '*' --shard`` (``[fleet] shard = true``). The Zenoh
frontend builds one :class:`FleetShard` and calls it at these points:

1. :meth:`FleetShard.join`, before it subscribes to the vehicles' streams: watch
   the instances' liveliness tokens (``<instances_key>/*``, with history) and ask
   for the live set once, explicitly, so this instance knows the others before it
   decides anything; subscribe to ``vehicle/*/mag/calibration`` (the records
   replica) and fetch the records the others hold (``<records_key>/*``), written
   to the state folder before any pipeline is created.
2. :meth:`FleetShard.accept`, as the ``accept`` filter of every stream
   subscription: the frames of the vehicles this instance does not serve stop
   there (no payload copy, no queue).
3. :meth:`FleetShard.announce`, once subscribed: declare this instance's token.
   The others then hand over the vehicles it now owns, keeping them for
   ``fleet.handover_window_s`` meanwhile (:mod:`magsphere.ownership`).
4. :meth:`FleetShard.tick`, on the processing thread (``Service.housekeeping``):
   drop the pipelines and outputs of the vehicles whose handover is over.

Which way of subscribing is cheaper was measured (``python -m benchmarks.shard_routing``,
docs/benchmarks.md): every instance subscribes to the wildcard and filters by key.
"""

from __future__ import annotations

import logging
import os
import re
import secrets
import socket
import threading
import time
from collections.abc import Callable

from magsphere import vehicle_id
from magsphere.ownership import Ownership
from magsphere.replica import ENCODING_JSON, RecordReplica
from magsphere.service import Service
from magsphere.service_config import ServiceConfig
from magsphere.transport.zenoh_io import ZenohLink, key_for, vehicle_from_key

log = logging.getLogger(__name__)

#: Concrete keys whose vehicle id the frame filter remembers (per stream); past it
#: the map is cleared and rebuilt (a key's id is parsed again, 2 to 5 us).
KEY_CACHE_MAX = 100_000
#: How long (s) one fleet-status summary is reused: a status round asks for it once
#: per vehicle, and it counts over every known vehicle.
STATUS_REUSE_S = 0.2


def default_instance_id() -> str:
    """Host name, process id and a random suffix, as one Zenoh key chunk."""
    host = re.sub(r"[^A-Za-z0-9_.-]", "_", socket.gethostname()) or "host"
    return f"{host}-{os.getpid()}-{secrets.token_hex(2)}"


class FleetShard:
    """This instance's share of the fleet (see the module docstring)."""

    def __init__(self, cfg: ServiceConfig, link: ZenohLink, service: Service,
                 forget_outputs: Callable[[str], None]) -> None:
        self.cfg = cfg
        self.fleet = cfg.fleet
        self.link = link
        self.service = service
        self._forget_outputs = forget_outputs
        self.instance = self.fleet.instance_id or default_instance_id()
        self.ownership = Ownership(self.instance, self.fleet.handover_window_s)
        vehicles = service.vehicles
        self.replica = RecordReplica(cfg.service.state_dir or None,
                                     has_pipeline=lambda v: v in vehicles)
        self._live: set[str] = set()
        self._lock = threading.Lock()
        self._token = None
        self._status: tuple[float, dict] | None = None
        self.join_s: float | None = None
        prefix = self.fleet.instances_key
        self._token_key = f"{prefix}/{self.instance}"
        self._watch_key = f"{prefix}/*"
        self._records_key = self.fleet.records_key
        self._storage_key = self.fleet.storage_key
        self.stored = 0  # records put to the storage
        self._store_pubs: dict[str, object] = {}  # vehicle -> its storage publisher

    # ---------------------------------------------------------- membership
    def _instance_of(self, key: str) -> str | None:
        prefix = self.fleet.instances_key + "/"
        return key[len(prefix):] if key.startswith(prefix) else None

    def _on_token(self, key: str, alive: bool) -> None:
        inst = self._instance_of(key)
        if inst is None or inst == self.instance:
            return
        with self._lock:
            if alive:
                self._live.add(inst)
            else:
                self._live.discard(inst)
            live = set(self._live)
            # under the lock: the watcher thread and join() both call this, and an
            # older set must never be applied after a newer one
            changes = self.ownership.set_members(live)
        if changes or not alive:
            log.info("fleet: instance %s %s; %d instances live, %d vehicles change owner",
                     inst, "joined" if alive else "left", len(live) + 1, len(changes))

    def join(self) -> None:
        """Know the others and their records before serving (see the module docstring)."""
        t0 = time.monotonic()
        timeout = self.fleet.join_timeout_s
        self.link.watch_liveliness(self._watch_key, self._on_token)
        for key in self.link.liveliness_alive(self._watch_key, timeout):
            self._on_token(key, True)
        self.link.subscribe(key_for(self.cfg.zenoh.keys.calibration, "*"), self._on_record)
        fetched = 0
        for key, payload, _enc in self.link.get(f"{self._records_key}/*", timeout):
            vid = key[len(self._records_key) + 1:]
            if vehicle_id.is_valid(vid):
                fetched += 1
                self.replica.offer(vid, payload)
        stored = 0
        if self._storage_key:  # the router storage: records that outlive every instance
            for key, payload, _enc in self.link.get(f"{self._storage_key}/*", timeout):
                vid = key[len(self._storage_key) + 1:]
                if vehicle_id.is_valid(vid):
                    stored += 1
                    self.replica.offer(vid, payload)
        self.replica.flush()  # on disk before any pipeline loads it
        self.replica.start()
        self.link.queryable_many(f"{self._records_key}/*",
                                 lambda _q: self.replica.replies(self._records_key))
        self.service.housekeeping.append(self.tick)
        self.join_s = time.monotonic() - t0
        log.info("fleet: instance %s joining %d other instance(s); %d records fetched, %d "
                 "from the storage, %d vehicles on record, in %.0f ms", self.instance,
                 len(self._live), fetched, stored, len(self.replica.vehicles()),
                 self.join_s * 1e3)

    def announce(self) -> None:
        """Declare this instance's liveliness token (once subscribed)."""
        if self._token is None:
            self._token = self.link.declare_liveliness(self._token_key)

    def _on_record(self, key: str, payload: bytes, encoding, attachment) -> None:
        vid = vehicle_from_key(key, self.cfg.zenoh.keys.calibration)
        if vid is not None and vehicle_id.is_valid(vid):
            self.replica.offer(vid, payload)

    def store(self, vehicle: str, payload: bytes) -> None:
        """A record this instance published for ``vehicle``: to the router storage too
        (processing thread; a put does not wait for the storage)."""
        if not self._storage_key:
            return
        pub = self._store_pubs.get(vehicle)
        if pub is None:  # reliable, blocking: a record must not be dropped under a burst
            pub = self._store_pubs[vehicle] = self.link.publisher(
                f"{self._storage_key}/{vehicle}", ENCODING_JSON, reliable_block=True)
        pub.put(payload)
        self.stored += 1

    # --------------------------------------------------------------- frames
    def accept(self, template: str) -> Callable[[str], bool]:
        """The ``accept(key)`` filter of the stream subscription on ``template``."""
        serves = self.ownership.serves
        vehicles: dict[str, str | None] = {}

        def accept(key: str) -> bool:
            vid = vehicles.get(key, "")
            if vid == "":
                vid = vehicle_from_key(key, template)
                if len(vehicles) >= KEY_CACHE_MAX:
                    vehicles.clear()
                vehicles[key] = vid
            # a bad key or id is the frontend's to count (bad_vehicle_id), before any
            # ownership state is kept for it
            return vid is None or not vehicle_id.is_valid(vid) or serves(vid)

        return accept

    def admits(self, vehicle: str) -> bool:
        """May a pipeline be created for ``vehicle`` (Service.admit); when it may, the
        record still waiting for the replica's writer is on disk first (the pipeline
        loads the file)."""
        if not self.ownership.serves(vehicle):
            return False
        self.replica.write_now(vehicle)
        return True

    # ----------------------------------------------------- processing thread
    def tick(self) -> None:
        """Drop the vehicles whose handover window is over (processing thread)."""
        for vid in self.ownership.due():  # each one once: a failure must not skip the rest
            try:
                self.service.forget(vid)
                self._forget_outputs(vid)
                pub = self._store_pubs.pop(vid, None)
                if pub is not None:
                    pub.undeclare()
                # after the pipeline's last persist: the new owner's newer records,
                # skipped while the pipeline owned the file, replace its own
                self.replica.handed_out(vid)
            except Exception:
                log.exception("fleet: handing over vehicle %s failed", vid)
                continue
            log.info("fleet: vehicle %s handed over", vid)

    def status(self) -> dict:
        """The fleet part of the status (reused for STATUS_REUSE_S)."""
        now = time.monotonic()
        cached = self._status
        if cached is not None and now - cached[0] < STATUS_REUSE_S:
            return cached[1]
        d = {"instance": self.instance, **self.ownership.status(),
             "records": len(self.replica.vehicles()), "stored": self.stored,
             "replica": dict(self.replica.counters)}
        self._status = (now, d)
        return d

    def close(self) -> None:
        """Withdraw the token first (the others take over at once), then stop writing."""
        tok, self._token = self._token, None
        if tok is not None:
            try:
                tok.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        self.replica.close()
