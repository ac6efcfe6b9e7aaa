"""The service over Zenoh: subscriptions in, publishers, queryable and liveliness out."""

from __future__ import annotations

import logging
import threading

from magsphere import __version__, vehicle_id
from magsphere.confirmation import ConfirmOutcome
from magsphere.online.types import Calibration, HeadingOutput
from magsphere.provenance import created_of
from magsphere.service import Frame, Service
from magsphere.service_config import ServiceConfig
from magsphere.transport import wire
from magsphere.transport.zenoh_io import ZenohLink, ZenohSettings, key_for, vehicle_from_key

log = logging.getLogger(__name__)

#: How long (s) the compensated-field publisher's "is anyone subscribed" answer is
#: reused before Zenoh is asked again. The compensated payload is encoded and put
#: only while a subscriber matches (it costs 10 to 40 us per sample otherwise
#: wasted); a subscriber that appears is served within this delay. Asking costs 1
#: to 20 us (more under GIL contention), so it is not asked per sample.
MATCHING_RECHECK_S = 0.5


_HEADING_BINARY = wire.binary_encoding("heading")
#: Cached in place of a vehicle id from a key that breaks the id rule (vehicle_id).
_REFUSED_ID = "\0refused"


def zenoh_settings(cfg: ServiceConfig) -> ZenohSettings:
    z = cfg.zenoh
    return ZenohSettings(
        mode=z.mode,
        listen=tuple(z.listen) if z.mode == "peer" else (),
        connect=tuple(z.connect),
        config_file=z.config_file or None,
        connect_timeout_ms=z.connect_timeout_ms if z.mode == "client" else None,
        allow_unauthenticated_remote=z.allow_unauthenticated_remote,
    )


def confirm_handler(service: Service, template: str, vehicle: str | None):
    """The handler of the confirm queryable (``[zenoh.keys] confirm``): ``get
    vehicle/ID/mag/confirm?action=accept|reject[;id=N]``, an operator's answer to a
    held calibration move ([persistence]). The reply is JSON with ``result`` (a
    magsphere.confirmation.ConfirmOutcome). ``vehicle``: the one served, None for a
    fleet (the id is read from the key). Runs on a Zenoh thread and waits for the
    processing thread to apply the answer (Service.confirm)."""

    def handler(query_key: str, params: dict[str, str]):
        vid = vehicle if vehicle is not None else vehicle_from_key(query_key, template)
        action = params.get("action", "")
        raw_id = params.get("id")
        want = (int(raw_id) if raw_id is not None and raw_id.isascii() and raw_id.isdigit()
                and len(raw_id) <= 12 else None)
        if vid is None or not vehicle_id.is_valid(vid):
            reply = {"result": ConfirmOutcome.BAD_REQUEST.value, "message": "no vehicle id"}
        elif raw_id is not None and want is None:
            reply = {"vehicle": vid, "result": ConfirmOutcome.BAD_REQUEST.value,
                     "message": "id must be the pending_id of the status"}
        else:
            reply = service.confirm(vid, action, want)
        log.warning("confirm query on %s (action %s): %s", vehicle_id.shown(query_key),
                    vehicle_id.shown(action), reply.get("result"))
        return wire.status_to_json(reply), wire.ENCODING_JSON

    return handler


class ZenohFrontend:
    """Feeds a :class:`Service` from Zenoh and publishes its outputs (a Sink)."""

    def __init__(self, service: Service, cfg: ServiceConfig) -> None:
        self.service = service
        self.cfg = cfg
        self.link = ZenohLink(zenoh_settings(cfg))
        self.keys = cfg.zenoh.keys
        self.fleet = cfg.service.vehicle == "*"
        self._pubs: dict[tuple[str, str], object] = {}
        # vehicle -> [compensated publisher, matching, monotonic time of the next check]
        self._outs: dict[str, list] = {}
        self._tokens: dict[str, object] = {}
        self._records: dict[str, bytes] = {}
        self._lock = threading.Lock()
        self._subs: list = []
        self._queryable = None
        self.encoding = cfg.service.encoding
        self.shard = None  # a sharded fleet instance (magsphere/shard.py)
        service.vehicle_dropped.append(self.forget)  # an idle slot freed: its outputs go
        if cfg.fleet.shard:
            from magsphere.shard import FleetShard

            self.shard = FleetShard(cfg, self.link, service, self.forget)
            service.admit = self.shard.admits

    # ------------------------------------------------------------------ start
    def start(self) -> None:
        self.link.open()
        vid = "*" if self.fleet else self.cfg.service.vehicle
        streams = [("mag", self.keys.raw)]
        if self.cfg.zenoh.accel:
            streams.append(("accel", self.keys.accel))
        if self.cfg.service.gyro_fusion:
            streams.append(("gyro", self.keys.gyro))
        shard = self.shard
        if shard is not None:
            shard.join()  # the live set and the others' records before any frame
        for kind, template in streams:  # a fleet: each vehicle's key declared (cached routes)
            self._subs.append(self.link.subscribe(
                key_for(template, vid), self._on_frame(kind, template),
                declare_keys=2 * self.cfg.service.max_vehicles,
                accept=shard.accept(template) if shard is not None else None))
        self._queryable = self.link.queryable(key_for(self.keys.calibration, vid), self._on_query)
        self.link.queryable(key_for(self.keys.confirm, vid), confirm_handler(
            self.service, self.keys.confirm, None if self.fleet else self.cfg.service.vehicle))
        if not self.fleet:
            self._alive(self.cfg.service.vehicle)
        if shard is not None:
            shard.announce()
        log.info("zenoh %s session open: listen %s connect %s, subscribed %s",
                 self.cfg.zenoh.mode, list(self.cfg.zenoh.listen), list(self.cfg.zenoh.connect),
                 [key_for(t, vid) for _, t in streams])

    def _on_frame(self, kind: str, template: str):
        submit, drop, clock_ns = self.service.submit, self.service.drop, self.service.clock_ns
        fleet, vehicle = self.fleet, self.cfg.service.vehicle
        vehicles: dict[str, str | None] = {}  # fleet: key -> vehicle id (no regex per frame)
        limit = 4 * self.cfg.service.max_vehicles

        def callback(key: str, payload: bytes, encoding: str | None, attachment) -> None:
            if fleet:
                vid = vehicles.get(key, "")
                if vid == "":
                    vid = vehicle_from_key(key, template)
                    if vid is not None and not vehicle_id.is_valid(vid):
                        vid = _REFUSED_ID  # refused before it reaches a file, key or log line
                    if len(vehicles) >= limit:
                        vehicles.clear()
                    vehicles[key] = vid
            else:
                vid = vehicle
            if vid is None:
                drop("bad_key", vehicle_id.shown(key))
                return
            if vid is _REFUSED_ID:
                drop("bad_vehicle_id", vehicle_id.shown(key))
                return
            submit(Frame(kind, vid, payload, encoding, clock_ns()))

        return callback

    def _on_query(self, query_key: str, params: dict[str, str]):
        vid = vehicle_from_key(query_key, self.keys.calibration) if self.fleet else (
            self.cfg.service.vehicle)
        with self._lock:
            rec = self._records.get(vid) if vid is not None else None
        if rec is None:
            return None
        return rec, wire.ENCODING_JSON

    def _alive(self, vehicle: str) -> None:
        if vehicle not in self._tokens:
            self._tokens[vehicle] = self.link.declare_liveliness(key_for(self.keys.alive, vehicle))

    def _pub(self, vehicle: str, stream: str, template: str, encoding: str):
        k = (vehicle, stream)
        pub = self._pubs.get(k)
        if pub is None:
            pub = self.link.publisher(key_for(template, vehicle), encoding)
            self._pubs[k] = pub
            if self.fleet:
                self._alive(vehicle)
        return pub

    def _compensated_out(self, vehicle: str, encoding: str, now: float):
        """The compensated-field publisher, or None while nobody subscribes to it."""
        entry = self._outs.get(vehicle)
        if entry is None:
            pub = self._pub(vehicle, "compensated", self.keys.compensated, encoding)
            entry = self._outs[vehicle] = [pub, pub.matching, now + MATCHING_RECHECK_S]
        elif now >= entry[2]:
            entry[1] = entry[0].matching
            entry[2] = now + MATCHING_RECHECK_S
        return entry[0] if entry[1] else None

    # ------------------------------------------------------------------ sink
    def heading(self, vehicle: str, out: HeadingOutput) -> None:
        enc = wire.ENCODING_JSON if self.encoding == "json" else _HEADING_BINARY
        head = self._pub(vehicle, "heading", self.keys.heading, enc)
        comp = self._compensated_out(vehicle, enc, self.service.clock())
        if self.encoding == "json":
            head.put(wire.heading_to_json(out))
            if comp is not None:
                comp.put(wire.compensated_to_json(out))
        else:  # the binary heading frame carries the compensated field too
            payload = wire.encode_heading(out)
            head.put(payload)
            if comp is not None:
                comp.put(payload)

    def calibration(self, vehicle: str, cal: Calibration) -> None:
        payload = wire.calibration_to_json(cal, created=created_of(cal),
                                           software_version=__version__)
        with self._lock:
            self._records[vehicle] = payload
        self._pub(vehicle, "calibration", self.keys.calibration, wire.ENCODING_JSON).put(payload)
        if self.shard is not None:
            self.shard.store(vehicle, payload)

    def status(self, vehicle: str, status: dict) -> None:
        # sessions gone and back; the link's counters (callback errors, keys declared...)
        status.setdefault("zenoh", {**self.link.connections(), "counters": self.link.counters})
        if self.shard is not None and "fleet" not in status:
            fl = self.shard.status()
            status["fleet"] = fl
            for k in ("owned_vehicles", "handovers_in", "handovers_out", "double_served_s"):
                status[k] = fl[k]
        self._pub(vehicle, "status", self.keys.status, wire.ENCODING_JSON).put(
            wire.status_to_json(status))

    def forget(self, vehicle: str) -> None:
        """No outputs for ``vehicle`` any more (handed over to another instance):
        its publishers, liveliness token and queryable answer go."""
        for k in [k for k in self._pubs if k[0] == vehicle]:
            self._pubs.pop(k).undeclare()
        self._outs.pop(vehicle, None)
        tok = self._tokens.pop(vehicle, None)
        if tok is not None:
            try:
                tok.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closing
                pass
        with self._lock:
            self._records.pop(vehicle, None)

    # ------------------------------------------------------------------ stop
    def close(self) -> None:
        if self.shard is not None:
            self.shard.close()
        for tok in self._tokens.values():
            try:
                tok.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        self.link.close()
