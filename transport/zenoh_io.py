"""A thin, safe layer over one Zenoh session (eclipse-zenoh 1.10).

This module moves *bytes plus an encoding string*; it knows nothing about
samples or calibration records (``transport/wire.py`` turns those into bytes).
What it adds on top of ``zenoh`` itself:

* ``make_config`` builds a ``zenoh.Config`` that is safe by construction:
  mode, listen and connect endpoints come from ``ZenohSettings`` (optionally on
  top of Zenoh's own JSON5 file, where TLS, user/password and access control
  live), and multicast scouting and gossip are **always** forced off, last,
  and re-checked. Zenoh's defaults (multicast scouting on UDP 224.0.0.224:7446,
  a peer listener on ``tcp/[::]:0``, i.e. all interfaces) never apply.
* ``ZenohLink`` wraps one session. User callbacks run on Zenoh-owned threads;
  every exception they raise is caught, logged (rate limited) and counted, so
  it never escapes into Zenoh and later samples keep arriving.
* ``key_for`` / ``vehicle_from_key`` build and parse the per-vehicle keys of
  the service contract (``vehicle/{vehicle}/mag/raw`` and friends).
* ``ZenohLink.connections()`` counts the sessions that connect to and leave
  this one (Zenoh's transport events), and the outages: stretches with no other
  session connected after one had been (a sensor peer gone and back).

Encodings are plain strings such as ``"application/json"`` or
``"zenoh/bytes;magsphere.raw/1"``. A received sample whose encoding is Zenoh's
default (``zenoh/bytes`` with no schema, which is also what an unset encoding
looks like on the wire) is reported with encoding ``None``.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_LISTEN",
    "FLEET",
    "GetReply",
    "Publisher",
    "Subscription",
    "TransportError",
    "ZenohLink",
    "ZenohSettings",
    "key_for",
    "make_config",
    "vehicle_from_key",
]

DEFAULT_LISTEN: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
LOCATOR_PROTOCOLS = ("tcp", "udp", "quic", "tls")
MODES = ("peer", "client")
NO_CALIBRATION_TEXT = "no calibration yet"

# How many callback exceptions are logged with a traceback before logging
# switches to one line every ``_LOG_EVERY`` errors (a broken callback at
# 10 kHz must not flood the log).
_LOG_FIRST = 5
_LOG_EVERY = 1000
#: Default cap on the concrete keys one wildcard subscription declares to Zenoh
#: (see ``ZenohLink.subscribe``): one key per vehicle of a fleet of up to 4096.
DECLARE_KEYS_MAX = 4096

SampleCallback = Callable[[str, bytes, "str | None", "bytes | None"], None]
QueryHandler = Callable[[str, dict[str, str]], "tuple[bytes, str] | None"]


class TransportError(RuntimeError):
    """A transport cannot be configured, opened or used; the message says what to change."""


# ---------------------------------------------------------------------------
# Endpoints and settings
# ---------------------------------------------------------------------------

# proto/address[?metadata][#config]; the address is host:port with an IPv4
# address, a bracketed IPv6 address, or a host name.
_LOCATOR_RE = re.compile(
    r"^(?P<proto>[a-z0-9]+)/"
    r"(?P<host>\[[0-9A-Fa-f:.%a-zA-Z0-9]+\]|[A-Za-z0-9_.\-]+)"
    r":(?P<port>[0-9]{1,5})"
    r"(?:\?[^#]*)?(?:#.*)?$"
)


def _parse_endpoint(endpoint: str, what: str) -> tuple[str, str, int]:
    """Return (protocol, host, port) of a Zenoh locator or raise TransportError."""
    if not isinstance(endpoint, str):
        raise TransportError(f"{what} endpoint {endpoint!r} is not a string")
    m = _LOCATOR_RE.match(endpoint.strip())
    if m is None:
        raise TransportError(
            f"{what} endpoint {endpoint!r} is not a Zenoh locator; expected "
            f"PROTO/HOST:PORT with PROTO one of {', '.join(LOCATOR_PROTOCOLS)}, "
            "for example tcp/127.0.0.1:7447 or tcp/[::1]:7447"
        )
    proto, host, port = m.group("proto"), m.group("host"), int(m.group("port"))
    if proto not in LOCATOR_PROTOCOLS:
        raise TransportError(
            f"{what} endpoint {endpoint!r}: protocol {proto!r} is not supported here; "
            f"use one of {', '.join(LOCATOR_PROTOCOLS)} (for example tcp/127.0.0.1:7447)"
        )
    if port > 65535:
        raise TransportError(f"{what} endpoint {endpoint!r}: port {port} is out of range")
    host = host[1:-1] if host.startswith("[") else host
    addr = _ip(host)
    if addr is not None and addr.is_multicast:
        raise TransportError(
            f"{what} endpoint {endpoint!r} is a multicast address; magsphere never uses "
            "multicast. Use a unicast address such as tcp/127.0.0.1:7447"
        )
    return proto, host, port


def _ip(host: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    try:
        return ipaddress.ip_address(host.split("%", 1)[0])
    except ValueError:
        return None


def _is_loopback_host(host: str) -> bool:
    addr = _ip(host)
    if addr is None:
        return host.lower() == "localhost"
    return addr.is_loopback


@dataclass(frozen=True)
class ZenohSettings:
    """How to open the Zenoh session.

    mode: ``"peer"`` (default) or ``"client"`` (needs ``connect`` endpoints, to a
        router or a listening peer).
    listen: endpoints a peer listens on. A tuple is forced into the config
        (``()`` means "no listener": the peer only connects out). ``None`` keeps
        whatever ``config_file`` says, and means no listener when there is no
        file or the file sets none (Zenoh's own default is ``tcp/[::]:0``, all
        interfaces). Ignored in client mode (a client does not listen here).
        A non-loopback listen address is allowed but logged as a warning: it
        exposes the service beyond this machine.
    connect: endpoints to connect to. Non-empty is forced into the config;
        empty keeps the file's (or none).
    config_file: Zenoh's own JSON5/JSON/YAML config, loaded first. TLS,
        user/password authentication and access control are configured there
        (see ``configs/zenoh-peer.json5``). Multicast scouting is forced off
        whatever the file says, gossip to ``gossip``.
    connect_timeout_ms: client mode only: how long ``open`` keeps trying the
        connect endpoints before it fails (Zenoh's default is 0: fail at once).
    allow_unauthenticated_remote: a peer listening on a non-loopback address
        (``tcp/0.0.0.0:7447``, a LAN address) must authenticate the sessions it
        admits (user/password ``transport/auth/usrpwd/dictionary_file``, or TLS
        endpoints with ``transport/link/tls/enable_mtls``); otherwise ``make_config``
        refuses, unless this is True (anyone who reaches the port may then
        publish raw frames and read every output).
    scouting_delay_ms: how long ``open`` may wait for scouting. Zenoh's default
        is 500 ms; measured here, a peer whose connect endpoint is down took
        501 ms to open with it and 21 ms with 20 (a reachable one: about 3 ms
        either way). ``None`` keeps the file's value.
    gossip: gossip scouting (unicast: peers learn each other's locators from the
        sessions they already have, and connect directly). Off by default, as
        multicast scouting always is. rmw_zenoh's default topology needs it on: its
        router does not forward data between peers, it only tells them of each
        other (docs/ros2.md); measured here, two peers behind a router with gossip
        off exchanged nothing, with it on (and listening) they did.
    """

    mode: str = "peer"
    listen: tuple[str, ...] | None = DEFAULT_LISTEN
    connect: tuple[str, ...] = ()
    config_file: str | None = None
    connect_timeout_ms: int | None = None
    scouting_delay_ms: int | None = 20
    allow_unauthenticated_remote: bool = False
    gossip: bool = False

    def __post_init__(self) -> None:
        # Accept lists (from JSON/TOML configs) but store tuples.
        if isinstance(self.listen, str) or isinstance(self.connect, str):
            raise TransportError(
                "listen and connect are sequences of endpoints, not a single string; "
                "write listen=('tcp/127.0.0.1:7447',)"
            )
        if self.listen is not None:
            object.__setattr__(self, "listen", tuple(self.listen))
        object.__setattr__(self, "connect", tuple(self.connect or ()))
        self.validate()

    def validate(self) -> None:
        if self.mode not in MODES:
            raise TransportError(
                f"Zenoh mode {self.mode!r} is not supported; use 'peer' (default) or 'client'"
            )
        for ep in self.listen or ():
            _, host, _ = _parse_endpoint(ep, "listen")
            if self.mode == "peer" and not _is_loopback_host(host):
                log.warning(
                    "Zenoh listen endpoint %s is not a loopback address: the service will be "
                    "reachable from other machines (configure TLS/access control in the "
                    "Zenoh config file if that is intended)",
                    ep,
                )
        for ep in self.connect:
            _parse_endpoint(ep, "connect")
        if self.mode == "client":
            if not self.connect and self.config_file is None:
                raise TransportError(
                    "Zenoh client mode needs at least one connect endpoint (a router or a "
                    "listening peer), e.g. --connect tcp/127.0.0.1:7447; multicast scouting "
                    "is disabled, so nothing is discovered automatically"
                )
            if self.listen and self.listen != DEFAULT_LISTEN:
                log.warning("Zenoh client mode ignores listen endpoints %s", list(self.listen))
        if self.connect_timeout_ms is not None:
            if not isinstance(self.connect_timeout_ms, int) or self.connect_timeout_ms < 0:
                raise TransportError(
                    f"connect_timeout_ms={self.connect_timeout_ms!r}: use an integer >= 0 "
                    "(milliseconds; -1/infinite would make a client hang in open)"
                )
            if self.mode != "client":
                log.warning(
                    "connect_timeout_ms is only used in client mode; a peer keeps retrying "
                    "its connect endpoints in the background"
                )
        if self.scouting_delay_ms is not None and (
            not isinstance(self.scouting_delay_ms, int) or self.scouting_delay_ms < 0
        ):
            raise TransportError(
                f"scouting_delay_ms={self.scouting_delay_ms!r}: use an integer >= 0"
            )
        if self.config_file is not None and not Path(self.config_file).is_file():
            raise TransportError(
                f"Zenoh config file {self.config_file!r} does not exist or is not a file"
            )


# ---------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------


def _insert(conf: zenoh.Config, key: str, value: Any) -> None:
    try:
        conf.insert_json5(key, json.dumps(value))
    except Exception as exc:  # zenoh.ZError
        raise TransportError(f"cannot set Zenoh config {key}={value!r}: {exc}") from exc


def make_config(settings: ZenohSettings) -> zenoh.Config:
    """Build the Zenoh config for ``settings`` (see ``ZenohSettings``).

    Order: the config file (if any), then mode/listen/connect/timeouts from the
    settings, then multicast scouting and gossip forced off. Both are re-read
    and must be ``false``; otherwise this raises TransportError.
    """
    if settings.config_file is not None:
        try:
            conf = zenoh.Config.from_file(settings.config_file)
        except Exception as exc:  # zenoh.ZError: parse error, unknown key, extension
            raise TransportError(
                f"cannot load Zenoh config file {settings.config_file!r}: {exc}"
            ) from exc
    else:
        conf = zenoh.Config()

    _insert(conf, "mode", settings.mode)
    if settings.mode == "client":
        _insert(conf, "listen/endpoints", [])
        if settings.connect_timeout_ms is not None:
            _insert(conf, "connect/timeout_ms", settings.connect_timeout_ms)
    elif settings.listen is not None:
        _insert(conf, "listen/endpoints", list(settings.listen))
    elif (
        settings.config_file is None or conf.get_json("listen/endpoints") == _zenoh_default_listen()
    ):
        # Never fall back to Zenoh's default peer listener tcp/[::]:0 (all interfaces).
        _insert(conf, "listen/endpoints", [])
    if settings.connect:
        _insert(conf, "connect/endpoints", list(settings.connect))
    if settings.scouting_delay_ms is not None:
        _insert(conf, "scouting/delay", settings.scouting_delay_ms)

    # Last, whatever came before: no multicast scouting; gossip only when asked for.
    _insert(conf, "scouting/multicast/enabled", False)
    _insert(conf, "scouting/gossip/enabled", bool(settings.gossip))
    want = {"scouting/multicast/enabled": "false",
            "scouting/gossip/enabled": "true" if settings.gossip else "false"}
    for key, value in want.items():
        got = conf.get_json(key)
        if got != value:
            raise TransportError(f"Zenoh config {key} is {got!r} after forcing it to {value}")

    _check_effective_listen(conf, settings.mode, settings.allow_unauthenticated_remote)
    if settings.mode == "client" and conf.get_json("connect/endpoints") in ("[]", "null"):
        raise TransportError(
            "Zenoh client mode needs at least one connect endpoint, and neither the settings "
            f"nor {settings.config_file!r} give one; add e.g. --connect tcp/127.0.0.1:7447"
        )
    return conf


def _zenoh_default_listen() -> str:
    """Zenoh's built-in listen endpoints (as JSON): what applies when a file sets none."""
    return zenoh.Config().get_json("listen/endpoints")


def _json_at(conf: zenoh.Config, key: str) -> Any:
    try:
        return json.loads(conf.get_json(key))
    except Exception:  # zenoh.ZError: a key this zenoh version does not know
        return None


def _authenticates(conf: zenoh.Config, proto: str) -> bool:
    """True when a session reaching ``proto`` endpoints must prove who it is."""
    if _json_at(conf, "transport/auth/usrpwd/dictionary_file"):
        return True
    return proto in ("tls", "quic") and _json_at(conf, "transport/link/tls/enable_mtls") is True


def _check_effective_listen(conf: zenoh.Config, mode: str,
                            allow_unauthenticated_remote: bool = False) -> None:
    """Refuse a non-loopback listener without authentication; warn about the others."""
    raw = json.loads(conf.get_json("listen/endpoints"))
    if isinstance(raw, dict):  # Zenoh's per-mode default {"router": [...], "peer": [...]}
        raw = raw.get(mode, [])
    for ep in raw or []:
        try:
            proto, host, _ = _parse_endpoint(ep, "listen")
        except TransportError:
            log.warning("Zenoh listen endpoint %s (from the config file) is unusual", ep)
            continue
        if _is_loopback_host(host):
            continue
        if not _authenticates(conf, proto):
            if not allow_unauthenticated_remote:
                raise TransportError(
                    f"Zenoh listen endpoint {ep} is reachable from other machines and no "
                    "authentication is configured: anyone could publish raw frames and read "
                    "every output. Listen on loopback (tcp/127.0.0.1:7447), or give a Zenoh "
                    "config_file with user/password (configs/zenoh-auth.json5) or mutual TLS "
                    "(configs/zenoh-mtls.json5), or set zenoh.allow_unauthenticated_remote = "
                    "true (magsphere run --insecure-listen) to accept the risk"
                )
            log.warning("Zenoh listens on %s WITHOUT authentication "
                        "(allow_unauthenticated_remote = true)", ep)
        else:
            log.warning(
                "Zenoh will listen on %s, which is not loopback-only (authenticated)", ep,
            )


# ---------------------------------------------------------------------------
# Keys
# ---------------------------------------------------------------------------

_VEHICLE = "{vehicle}"
FLEET = "*"  # key_for(template, FLEET): every vehicle (one key chunk wildcard)
_BAD_VEHICLE_CHARS = set("/*$?#")


def key_for(template: str, vehicle: str) -> str:
    """``key_for("vehicle/{vehicle}/mag/raw", "demo") -> "vehicle/demo/mag/raw"``.

    The vehicle id must be one non-empty key chunk (no ``/``, no wildcard or
    reserved characters ``* $ ? #``), or exactly ``FLEET`` (``"*"``), which gives
    the fleet key expression (``vehicle/*/mag/raw``) for subscriptions and
    queryables. The result must be a valid, canonical key expression.
    """
    if _VEHICLE not in template:
        raise TransportError(f"key template {template!r} has no {_VEHICLE} placeholder")
    if vehicle != FLEET and (
        not vehicle or _BAD_VEHICLE_CHARS.intersection(vehicle) or vehicle != vehicle.strip()
    ):
        raise TransportError(
            f"vehicle id {vehicle!r} cannot be used in a key: it must be non-empty and must "
            "not contain '/', '*', '$', '?', '#' or surrounding spaces ('*' alone means "
            "every vehicle)"
        )
    key = template.replace(_VEHICLE, vehicle)
    try:
        return str(zenoh.KeyExpr(key))
    except Exception as exc:  # zenoh.ZError
        raise TransportError(f"key {key!r} (from {template!r}) is not valid: {exc}") from exc


def _template_regex(template: str) -> re.Pattern[str]:
    if template.count(_VEHICLE) != 1:
        raise TransportError(f"key template {template!r} must contain {_VEHICLE} exactly once")
    # Matched against "/" + key, so every chunk pattern carries its leading "/".
    rx = ""
    for chunk in template.split("/"):
        if chunk == "**":
            rx += "(?:/[^/]+)*"
        elif chunk == "*":
            rx += "/[^/]+"
        else:
            rx += "/" + "(?P<vehicle>[^/]+)".join(re.escape(p) for p in chunk.split(_VEHICLE))
    return re.compile("^" + rx + "$")


_TEMPLATE_CACHE: dict[str, re.Pattern[str]] = {}


def vehicle_from_key(key: str, template: str) -> str | None:
    """The vehicle id in ``key`` according to ``template``, or None if it does not match.

    ``vehicle_from_key("vehicle/demo/mag/raw", "vehicle/{vehicle}/mag/raw") -> "demo"``.
    Used with a fleet subscription such as ``vehicle/*/mag/raw``.
    """
    rx = _TEMPLATE_CACHE.get(template)
    if rx is None:
        rx = _TEMPLATE_CACHE.setdefault(template, _template_regex(template))
    m = rx.match("/" + str(key))
    return m.group("vehicle") if m else None


def _is_wild(key: str) -> bool:
    return any(c in ("*", "**") or "$*" in c for c in key.split("/"))


# ---------------------------------------------------------------------------
# Session wrapper
# ---------------------------------------------------------------------------


def _encoding_str(enc: zenoh.Encoding | None) -> str | None:
    if enc is None:
        return None
    s = str(enc)
    return None if s == "zenoh/bytes" else s


@dataclass(frozen=True)
class GetReply:
    """One reply to ``ZenohLink.get_replies``: a sample (ok) or an error (not ok)."""

    ok: bool
    key: str | None
    payload: bytes
    encoding: str | None


class Publisher:
    """A declared publisher on one key with a fixed encoding."""

    def __init__(self, link: ZenohLink, pub: zenoh.Publisher, key: str, encoding: str) -> None:
        self._link = link
        self._pub = pub
        self._encoding = zenoh.Encoding(encoding)
        self.key = key
        self.encoding = encoding
        self.puts = 0

    def put(self, payload: bytes, *, attachment: bytes | None = None) -> None:
        """Publish ``payload`` with this publisher's encoding (set on every put).

        With no matching subscriber the data is silently dropped (Zenoh behaviour).
        """
        try:
            self._pub.put(payload, encoding=self._encoding, attachment=attachment)
        except zenoh.ZError as exc:
            raise TransportError(f"put on {self.key!r} failed: {exc}") from exc
        self.puts += 1

    @property
    def matching(self) -> bool:
        """True when at least one subscriber matches this key (uses ``.matching``:
        the MatchingStatus object itself is always truthy)."""
        try:
            return bool(self._pub.matching_status.matching)
        except zenoh.ZError:
            return False

    def wait_matching(self, timeout_s: float) -> bool:
        """Wait until a subscriber matches, at most ``timeout_s``; return ``matching``."""
        deadline = time.monotonic() + timeout_s
        while not self.matching:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.002)
        return True

    def undeclare(self) -> None:
        try:
            self._pub.undeclare()
        except zenoh.ZError:
            pass


class Subscription:
    """A callback subscription; ``received``/``errors`` count samples and callback failures."""

    def __init__(self, key_expr: str) -> None:
        self.key_expr = key_expr
        self.received = 0
        self.errors = 0
        #: samples refused by the subscription's ``accept`` filter (approximate)
        self.refused = 0
        self._sub: Any = None
        #: concrete keys seen on a wildcard subscription -> their declared KeyExpr (None: not)
        self._declared: dict[str, Any] = {}
        self._session: zenoh.Session | None = None  # that declared them

    @property
    def keys_declared(self) -> int:
        """How many concrete keys of this (wildcard) subscription are declared to Zenoh."""
        return sum(1 for k in list(self._declared.values()) if k is not None)

    def undeclare(self) -> None:
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except zenoh.ZError:
                pass
            self._sub = None
        for ke in list(self._declared.values()):
            if ke is not None and self._session is not None:
                try:
                    self._session.undeclare(ke)
                except zenoh.ZError:  # the session is closed: nothing left to undeclare
                    pass
        self._declared.clear()


class ZenohLink:
    """One Zenoh session, opened with ``make_config(settings)``.

    Use as a context manager, or call ``open()`` / ``close()``. ``counters``
    holds totals of received samples, user-callback errors and queries.
    """

    def __init__(self, settings: ZenohSettings | None = None) -> None:
        self.settings = settings if settings is not None else ZenohSettings()
        self._session: zenoh.Session | None = None
        self._lock = threading.Lock()
        self._declare_lock = threading.Lock()  # one declaration per key seen
        self._counters: dict[str, int] = {
            "received": 0,
            "callback_errors": 0,
            "queries": 0,
            "query_handler_errors": 0,
            "deletes_ignored": 0,
            "keys_declared": 0,
            "keys_not_declared": 0,
            "samples_keys_over_cap": 0,
        }
        self._entities: list[Any] = []
        self.open_seconds: float | None = None
        # transport events (sessions of other peers/routers/clients to this one)
        self._remotes: set[str] = set()
        self._conn: dict[str, Any] = {"connected": 0, "disconnected": 0, "outages": 0,
                                      "outage_s": 0.0}
        self._outage_since: float | None = None
        self._transport_listener: Any = None

    # -- lifecycle ---------------------------------------------------------
    def open(self) -> ZenohLink:
        if self._session is not None:
            return self
        conf = make_config(self.settings)
        t0 = time.perf_counter()
        try:
            self._session = zenoh.open(conf)
        except Exception as exc:  # zenoh.ZError
            s = self.settings
            hint = (
                "is the router/peer at the connect endpoint running?"
                if s.mode == "client"
                else "is another process already listening on that port?"
            )
            raise TransportError(
                f"cannot open Zenoh {s.mode} session (listen={list(s.listen or ())}, "
                f"connect={list(s.connect)}): {exc}; {hint}"
            ) from exc
        self.open_seconds = time.perf_counter() - t0
        try:
            self._transport_listener = self._session.info.declare_transport_events_listener(
                self._on_transport, history=True)
        except Exception:  # an older zenoh: no connection counts, nothing else changes
            log.warning("zenoh transport events unavailable: no connection counters",
                        exc_info=True)
        log.info(
            "zenoh %s session %s open in %.1f ms (listen=%s connect=%s)",
            self.settings.mode,
            self._session.zid(),
            self.open_seconds * 1e3,
            list(self.settings.listen or ()) if self.settings.mode == "peer" else [],
            list(self.settings.connect),
        )
        return self

    def close(self) -> None:
        session, self._session = self._session, None
        self._entities.clear()
        if session is None:
            return
        listener, self._transport_listener = self._transport_listener, None
        if listener is not None:
            try:
                listener.undeclare()
            except Exception:  # closing anyway
                pass
        try:
            session.close()
        except Exception:  # closing twice or during teardown
            log.debug("zenoh session close raised", exc_info=True)

    def __enter__(self) -> ZenohLink:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._session is not None

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise TransportError("Zenoh session is not open; call open() or use 'with ZenohLink'")
        return self._session

    @property
    def counters(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counters)

    def _count(self, name: str, n: int = 1) -> int:
        with self._lock:
            v = self._counters.get(name, 0) + n
            self._counters[name] = v
            return v

    # -- info --------------------------------------------------------------
    def _on_transport(self, event: Any) -> None:
        """Zenoh transport event: another session connected (PUT) or left (DELETE)."""
        try:
            zid = str(event.transport.zid)
            put = event.kind == zenoh.SampleKind.PUT
        except Exception:  # nothing may escape into zenoh's thread
            log.debug("unreadable transport event", exc_info=True)
            return
        now = time.monotonic()
        with self._lock:
            c = self._conn
            if put:
                if zid in self._remotes:
                    return
                self._remotes.add(zid)
                c["connected"] += 1
                if self._outage_since is not None:
                    c["outage_s"] += now - self._outage_since
                    self._outage_since = None
            else:
                if zid not in self._remotes:
                    return
                self._remotes.discard(zid)
                c["disconnected"] += 1
                if not self._remotes:
                    c["outages"] += 1
                    self._outage_since = now
            n = len(self._remotes)
        log.info("zenoh: %s %s %s (%d connected)", str(getattr(event.transport, "whatami", "")),
                 zid, "connected" if put else "left", n)

    def connections(self) -> dict[str, Any]:
        """Sessions connected now (``peers``), connections and disconnections since
        open, ``outages`` (times the last connected session left) and ``outage_s``
        (seconds with none connected after the first one, a running outage included)."""
        with self._lock:
            d = dict(self._conn)
            d["peers"] = len(self._remotes)
            if self._outage_since is not None:
                d["outage_s"] += time.monotonic() - self._outage_since
            d["in_outage"] = self._outage_since is not None
        return d

    def peers(self) -> list[str]:
        """Zenoh ids of the peers and routers this session is connected to."""
        info = self.session.info
        return [str(z) for z in info.peers_zid()] + [str(z) for z in info.routers_zid()]

    def wait_for_peers(self, n: int = 1, timeout_s: float = 2.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while len(self.peers()) < n:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)
        return True

    # -- pub/sub -------------------------------------------------------------
    def subscribe(self, key_expr: str, callback: SampleCallback, *,
                  declare_keys: int = DECLARE_KEYS_MAX,
                  accept: Callable[[str], bool] | None = None) -> Subscription:
        """Call ``callback(key, payload, encoding, attachment)`` for every PUT on ``key_expr``.

        Runs on a Zenoh thread; keep it short. Exceptions are caught, logged and
        counted (``counters["callback_errors"]`` and ``Subscription.errors``).

        On a wildcard ``key_expr``, each concrete key seen is declared to Zenoh
        (``Session.declare_keyexpr``), at most ``declare_keys`` of them: Zenoh then
        routes that key's later samples from a cached route instead of matching
        the key against every declared resource on each sample (benchmarks.service,
        docs/service.md). Samples of keys past the cap are delivered all the same,
        routed uncached, and counted in ``counters["samples_keys_over_cap"]``; a key
        Zenoh refuses to declare is counted in ``counters["keys_not_declared"]``.

        ``accept(key)``, when given, is asked first: a sample whose key it refuses
        is counted (``Subscription.refused``) and goes no further (no payload copy,
        no callback). A sharded fleet instance filters the vehicles it does not
        serve this way.
        """
        _check_key(key_expr)
        sub = Subscription(key_expr)
        sub._session = self.session
        declared = sub._declared if _is_wild(key_expr) else None
        cap = max(0, int(declare_keys))

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                if sample.kind != zenoh.SampleKind.PUT:
                    self._count("deletes_ignored")
                    return
                key = str(sample.key_expr)
                if accept is not None and not accept(key):
                    sub.refused += 1  # a lost increment under a thread race is harmless
                    return
                with self._lock:  # callbacks may run on several zenoh threads
                    sub.received += 1
                    self._counters["received"] += 1
                if declared is not None and key not in declared:
                    self._declare_seen(declared, key, cap)
                att = sample.attachment
                callback(
                    key,
                    sample.payload.to_bytes(),
                    _encoding_str(sample.encoding),
                    att.to_bytes() if att is not None else None,
                )
            except BaseException:  # nothing may escape into zenoh's thread
                with self._lock:
                    sub.errors += 1
                    self._counters["callback_errors"] += 1
                    n = self._counters["callback_errors"]
                if n <= _LOG_FIRST:
                    log.exception("subscriber callback for %s raised (error %d)", key_expr, n)
                elif n % _LOG_EVERY == 0:
                    log.error("subscriber callbacks have raised %d times so far", n)

        try:
            sub._sub = self.session.declare_subscriber(key_expr, on_sample)
        except zenoh.ZError as exc:
            raise TransportError(f"cannot subscribe to {key_expr!r}: {exc}") from exc
        self._entities.append(sub)
        return sub

    def _declare_seen(self, declared: dict[str, Any], key: str, cap: int) -> None:
        """Declare ``key`` (a concrete key seen on a wildcard subscription), up to ``cap``."""
        with self._declare_lock:
            if key in declared:  # another zenoh thread was first
                return
            if len(declared) >= cap:  # not remembered either: the dict stays bounded
                self._count("samples_keys_over_cap")
                return
            try:
                declared[key] = self.session.declare_keyexpr(key)
            except zenoh.ZError as exc:
                declared[key] = None
                self._count("keys_not_declared")
                log.warning("cannot declare key %r to zenoh (its samples route uncached): %s",
                            key, exc)
                return
        self._count("keys_declared")

    def publisher(self, key: str, encoding: str, *, reliable_block: bool = False) -> Publisher:
        """Declare a publisher on the concrete ``key``.

        ``reliable_block=True`` uses CongestionControl.BLOCK (no silent drops under
        a burst, at the cost of blocking put); the default DROP never blocks.
        express is off so Zenoh may batch.
        """
        _check_key(key)
        if _is_wild(key):
            raise TransportError(f"cannot publish on {key!r}: it contains wildcards")
        cc = zenoh.CongestionControl.BLOCK if reliable_block else zenoh.CongestionControl.DROP
        try:
            enc = zenoh.Encoding(encoding)
            pub = self.session.declare_publisher(
                key, encoding=enc, congestion_control=cc, express=False
            )
        except zenoh.ZError as exc:
            raise TransportError(f"cannot declare publisher on {key!r}: {exc}") from exc
        p = Publisher(self, pub, key, encoding)
        self._entities.append(p)
        return p

    # -- queries -------------------------------------------------------------
    def queryable(self, key: str, handler: QueryHandler) -> Any:
        """Answer gets on ``key`` with ``handler(query_key, parameters)``.

        The handler returns ``(payload, encoding)``, or None, which is answered
        with ``reply_err`` text/plain "no calibration yet". A handler exception
        is logged, counted and answered with reply_err "internal error".
        Returns the zenoh Queryable (``undeclare()``).
        """
        _check_key(key)
        declared_wild = _is_wild(key)

        def answer(query: zenoh.Query) -> None:
            self._count("queries")
            qkey = str(query.key_expr)
            try:
                result = handler(qkey, dict(query.parameters))
            except BaseException:  # nothing may escape into zenoh's thread
                n = self._count("query_handler_errors")
                if n <= _LOG_FIRST:
                    log.exception("query handler for %s raised", key)
                query.reply_err(b"internal error", encoding=zenoh.Encoding.TEXT_PLAIN)
                return
            if result is None:
                query.reply_err(NO_CALIBRATION_TEXT.encode(), encoding=zenoh.Encoding.TEXT_PLAIN)
                return
            payload, encoding = result
            reply_key = key if not declared_wild else qkey
            if _is_wild(reply_key):
                query.reply_err(
                    f"query {qkey!r} is ambiguous for {key!r}; ask for one key".encode(),
                    encoding=zenoh.Encoding.TEXT_PLAIN,
                )
                return
            query.reply(reply_key, payload, encoding=zenoh.Encoding(encoding))

        def on_query(query: zenoh.Query) -> None:
            # ``with query`` finalizes the query when the block ends. Without it the
            # querier waits for its timeout whenever something still references the
            # Query, e.g. a traceback kept by a logging handler.
            try:
                with query:
                    answer(query)
            except BaseException:  # nothing may escape into zenoh's thread
                n = self._count("query_handler_errors")
                if n <= _LOG_FIRST:
                    log.exception("replying to a query on %s failed", key)

        return self._declare_queryable(key, on_query)

    def _declare_queryable(self, key: str, on_query: Callable[[Any], None]) -> Any:
        """Declare ``on_query`` on ``key``; undeclared with the link."""
        try:
            q = self.session.declare_queryable(key, on_query)
        except zenoh.ZError as exc:
            raise TransportError(f"cannot declare queryable on {key!r}: {exc}") from exc
        self._entities.append(q)
        return q

    def get_replies(
        self, key_expr: str, timeout_s: float, *, parameters: dict[str, str] | None = None
    ) -> list[GetReply]:
        """Every reply (ok and error) to a get on ``key_expr``, within ``timeout_s``.

        A queryable that does not answer in time shows up as an error "Timeout".
        """
        sel: Any = zenoh.Selector(key_expr, parameters) if parameters else key_expr
        out: list[GetReply] = []
        try:
            for r in self.session.get(sel, timeout=timeout_s):
                if r.ok is not None:
                    s = r.ok
                    out.append(
                        GetReply(
                            True, str(s.key_expr), s.payload.to_bytes(), _encoding_str(s.encoding)
                        )
                    )
                else:
                    e = r.err
                    out.append(
                        GetReply(False, None, e.payload.to_bytes(), _encoding_str(e.encoding))
                    )
        except zenoh.ZError as exc:
            raise TransportError(f"get {key_expr!r} failed: {exc}") from exc
        return out

    def get(
        self, key_expr: str, timeout_s: float, *, parameters: dict[str, str] | None = None
    ) -> list[tuple[str, bytes, str | None]]:
        """The successful replies ``(key, payload, encoding)``; errors are logged at debug."""
        out = []
        for r in self.get_replies(key_expr, timeout_s, parameters=parameters):
            if r.ok:
                out.append((r.key or key_expr, r.payload, r.encoding))
            else:
                log.debug("get %s: error reply %r", key_expr, r.payload[:200])
        return out

    # -- liveliness ----------------------------------------------------------
    def declare_liveliness(self, key: str) -> zenoh.LivelinessToken:
        """Declare a liveliness token (``undeclare()`` it, or close the session)."""
        _check_key(key)
        try:
            tok = self.session.liveliness().declare_token(key)
        except zenoh.ZError as exc:
            raise TransportError(f"cannot declare liveliness token {key!r}: {exc}") from exc
        self._entities.append(tok)
        return tok

    def watch_liveliness(self, key_expr: str,
                         callback: Callable[[str, bool], None]) -> Any:
        """Call ``callback(key, alive)`` as tokens under ``key_expr`` appear (True) and
        go (False), the tokens alive now included (Zenoh's ``history``).

        Runs on a Zenoh thread; exceptions are caught, logged and counted
        (``counters["callback_errors"]``). Returns the subscriber (``undeclare()``).
        """
        _check_key(key_expr)

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except BaseException:  # nothing may escape into zenoh's thread
                n = self._count("callback_errors")
                if n <= _LOG_FIRST:
                    log.exception("liveliness callback for %s raised", key_expr)

        try:
            sub = self.session.liveliness().declare_subscriber(key_expr, on_sample,
                                                               history=True)
        except zenoh.ZError as exc:
            raise TransportError(f"cannot watch liveliness {key_expr!r}: {exc}") from exc
        self._entities.append(sub)
        return sub

    def queryable_many(self, key: str,
                       handler: Callable[[str], list[tuple[str, bytes, str]]]) -> Any:
        """Answer gets on ``key`` (a key expression) with every ``(reply key, payload,
        encoding)`` that ``handler(query_key)`` returns (none: no reply).

        Reply keys must lie within the query's key expression (Zenoh's rule);
        others are skipped and counted (``counters["replies_outside_query"]``).
        """
        _check_key(key)

        def on_query(query: zenoh.Query) -> None:
            try:
                with query:  # finalized when done (see queryable)
                    self._count("queries")
                    qkey = str(query.key_expr)
                    want = zenoh.KeyExpr(qkey)
                    for rkey, payload, encoding in handler(qkey):
                        if not want.intersects(zenoh.KeyExpr(rkey)):
                            self._count("replies_outside_query")
                            continue
                        query.reply(rkey, payload, encoding=zenoh.Encoding(encoding))
            except BaseException:  # nothing may escape into zenoh's thread
                n = self._count("query_handler_errors")
                if n <= _LOG_FIRST:
                    log.exception("query handler for %s raised", key)

        return self._declare_queryable(key, on_query)

    def liveliness_alive(self, key_expr: str, timeout_s: float) -> list[str]:
        """Sorted keys of the liveliness tokens alive under ``key_expr``."""
        try:
            replies = self.session.liveliness().get(key_expr, timeout=timeout_s)
            return sorted({str(r.ok.key_expr) for r in replies if r.ok is not None})
        except zenoh.ZError as exc:
            raise TransportError(f"liveliness get {key_expr!r} failed: {exc}") from exc


def _check_key(key_expr: str) -> None:
    try:
        zenoh.KeyExpr(key_expr)
    except Exception as exc:  # zenoh.ZError
        raise TransportError(f"{key_expr!r} is not a valid Zenoh key expression: {exc}") from exc
