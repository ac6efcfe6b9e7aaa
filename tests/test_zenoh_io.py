"""Tests of transport/zenoh_io.py (Zenoh 1.10 session wrapper; CONVENTIONS.md "Service contract").

Loopback only: every session here disables multicast scouting and gossip and uses
explicit tcp/127.0.0.1 endpoints. Ports 17400-17499 are this file's range; each
test uses its own ports so the file can be run back to back.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import pathlib
import re
import subprocess
import sys
import textwrap
import threading
import time

import psutil
import pytest
import zenoh
from magsphere.transport.zenoh_io import (
    DEFAULT_LISTEN,
    FLEET,
    TransportError,
    ZenohLink,
    ZenohSettings,
    key_for,
    make_config,
    vehicle_from_key,
)
from testkit import wait_until

REPO = pathlib.Path(__file__).resolve().parents[1]
RAW = "vehicle/{vehicle}/mag/raw"


def _ep(port: int) -> str:
    assert 17400 <= port <= 17499, "tests/test_zenoh_io.py owns ports 17400-17499 only"
    return f"tcp/127.0.0.1:{port}"



@contextlib.contextmanager
def _pair(port: int):
    """Two peers in this process: ``a`` listens on 127.0.0.1:port, ``b`` connects to it."""
    a = ZenohLink(ZenohSettings(listen=(_ep(port),)))
    b = ZenohLink(ZenohSettings(listen=(), connect=(_ep(port),)))
    with a, b:
        assert b.wait_for_peers(1, timeout_s=3.0), "peer b did not connect to a"
        assert a.wait_for_peers(1, timeout_s=3.0)
        yield a, b


class _Inbox:
    """Thread-safe list of received (key, payload, encoding, attachment)."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes, str | None, bytes | None]] = []
        self._lock = threading.Lock()

    def __call__(self, key, payload, encoding, attachment) -> None:
        with self._lock:
            self.items.append((key, payload, encoding, attachment))

    def snapshot(self):
        with self._lock:
            return list(self.items)


# ---------------------------------------------------------------------------
# make_config and settings (no sessions)
# ---------------------------------------------------------------------------


def test_make_config_forces_multicast_and_gossip_off_over_the_file(tmp_path):
    f = tmp_path / "zenoh.json5"
    f.write_text(
        textwrap.dedent(
            """\
            // a config that asks for everything unsafe
            {
              mode: "peer",
              listen: { endpoints: ["tcp/[::]:0"] },
              scouting: { multicast: { enabled: true }, gossip: { enabled: true }, delay: 500 },
            }
            """
        )
    )
    assert zenoh.Config.from_file(str(f)).get_json("scouting/multicast/enabled") == "true"
    conf = make_config(ZenohSettings(config_file=str(f), listen=(_ep(17400),)))
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("scouting/gossip/enabled") == "false"
    assert json.loads(conf.get_json("listen/endpoints")) == [_ep(17400)]
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("scouting/delay")) == 20


def test_make_config_defaults_are_loopback_and_explicit():
    conf = make_config(ZenohSettings())
    assert json.loads(conf.get_json("listen/endpoints")) == list(DEFAULT_LISTEN)
    assert json.loads(conf.get_json("connect/endpoints")) == []
    assert conf.get_json("scouting/multicast/enabled") == "false"
    # listen=None without a file must not fall back to zenoh's tcp/[::]:0.
    conf = make_config(ZenohSettings(listen=None, connect=(_ep(17401),)))
    assert json.loads(conf.get_json("listen/endpoints")) == []
    assert json.loads(conf.get_json("connect/endpoints")) == [_ep(17401)]


def test_make_config_listen_none_keeps_the_file_and_connect_is_forced(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text(
        '{listen: {endpoints: ["tcp/127.0.0.1:17402"]}, '
        'connect: {endpoints: ["tcp/127.0.0.1:17403"]}}'
    )
    conf = make_config(ZenohSettings(config_file=str(f), listen=None))
    assert json.loads(conf.get_json("listen/endpoints")) == [_ep(17402)]
    assert json.loads(conf.get_json("connect/endpoints")) == [_ep(17403)]
    conf = make_config(ZenohSettings(config_file=str(f), listen=None, connect=(_ep(17404),)))
    assert json.loads(conf.get_json("connect/endpoints")) == [_ep(17404)]


def test_make_config_file_without_listen_never_gets_zenohs_all_interfaces_default(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{mode: "peer"}')
    assert "[::]" in zenoh.Config.from_file(str(f)).get_json("listen/endpoints")
    conf = make_config(ZenohSettings(config_file=str(f), listen=None))
    assert json.loads(conf.get_json("listen/endpoints")) == []


def test_client_mode_settings():
    with pytest.raises(TransportError, match="connect endpoint"):
        ZenohSettings(mode="client")
    conf = make_config(ZenohSettings(mode="client", connect=(_ep(17405),), connect_timeout_ms=300))
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("listen/endpoints")) == []  # a client does not listen
    assert json.loads(conf.get_json("connect/timeout_ms")) == 300
    with pytest.raises(TransportError, match="connect_timeout_ms"):
        ZenohSettings(mode="client", connect=(_ep(17405),), connect_timeout_ms=-1)


def test_client_mode_with_a_file_without_connect_raises(tmp_path):
    f = tmp_path / "client.json5"
    f.write_text('{mode: "client"}')
    with pytest.raises(TransportError, match="connect endpoint"):
        make_config(ZenohSettings(mode="client", config_file=str(f)))


@pytest.mark.parametrize(
    "endpoint, match",
    [
        ("127.0.0.1:7447", "not a Zenoh locator"),
        ("tcp/127.0.0.1", "not a Zenoh locator"),
        ("http/127.0.0.1:80", "not supported"),
        ("tcp/127.0.0.1:70000", "out of range"),
        ("udp/224.0.0.224:7446", "multicast"),
        ("udp/[ff02::1]:7446", "multicast"),
    ],
)
def test_bad_endpoints_raise(endpoint, match):
    with pytest.raises(TransportError, match=match):
        ZenohSettings(listen=(endpoint,))
    with pytest.raises(TransportError, match=match):
        ZenohSettings(connect=(endpoint,))


def test_other_settings_errors(tmp_path):
    with pytest.raises(TransportError, match="mode"):
        ZenohSettings(mode="router")
    with pytest.raises(TransportError, match="not a single string"):
        ZenohSettings(listen="tcp/127.0.0.1:7447")  # type: ignore[arg-type]
    with pytest.raises(TransportError, match="does not exist"):
        ZenohSettings(config_file=str(tmp_path / "missing.json5"))
    bad = tmp_path / "bad.json5"
    bad.write_text("{scouting: {multicast: {enable: false}}}")  # typo: enable
    with pytest.raises(TransportError, match="cannot load Zenoh config file"):
        make_config(ZenohSettings(config_file=str(bad)))


def test_valid_endpoints_and_non_loopback_listen_only_warns(caplog):
    ZenohSettings(
        listen=("tcp/[::1]:7447", "tls/localhost:7448", "quic/127.0.0.1:7449"),
        connect=("udp/127.0.0.1:7450", "tcp/router.example:7447"),
    )
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    with caplog.at_level(logging.WARNING, logger="magsphere.transport.zenoh_io"):
        ZenohSettings(listen=("tcp/192.0.2.10:7447",))  # TEST-NET, never opened here
    assert any("not a loopback address" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("name", ["zenoh-peer.json5", "zenoh-client.json5"])
def test_example_configs_are_valid_and_safe(name):
    path = REPO / "configs" / name
    raw = zenoh.Config.from_file(str(path))
    # The shipped files themselves say so, not only make_config.
    assert raw.get_json("scouting/multicast/enabled") == "false"
    assert raw.get_json("scouting/gossip/enabled") == "false"
    for key in ("listen/endpoints", "connect/endpoints"):
        for ep in json.loads(raw.get_json(key)):
            assert ep.startswith("tcp/127.0.0.1:"), (key, ep)
    mode = json.loads(raw.get_json("mode"))
    make_config(ZenohSettings(mode=mode, config_file=str(path), listen=None))

    # The commented security blocks (TLS, user/password, access control) use real keys.
    lines, out, code = path.read_text().splitlines(), [], False
    for line in lines:
        if re.match(r"^  // (transport|access_control): \{", line):
            code = True
        out.append(line.replace("  // ", "  ", 1) if code else line)
        if code and line == "  // },":
            code = False
    uncommented = pathlib.Path(os.environ.get("TMPDIR", "/tmp")) / f"magsphere-test-{name}"
    try:
        uncommented.write_text("\n".join(out))
        conf = zenoh.Config.from_file(str(uncommented))
        assert json.loads(conf.get_json("transport/auth/usrpwd/user"))
        assert json.loads(conf.get_json("transport/link/tls/root_ca_certificate"))
    finally:
        uncommented.unlink(missing_ok=True)


# ---------------------------------------------------------------------------
# Keys
# ---------------------------------------------------------------------------


def test_key_for_and_vehicle_from_key():
    assert key_for(RAW, "demo") == "vehicle/demo/mag/raw"
    assert key_for("vehicle/{vehicle}/mag/calibration", "truck-07") == (
        "vehicle/truck-07/mag/calibration"
    )
    assert key_for(RAW, FLEET) == "vehicle/*/mag/raw"  # the fleet subscription
    for bad in ("", "a/b", "**", "v*", "v$*", "a?b", "a#b", " v"):
        with pytest.raises(TransportError, match="vehicle id"):
            key_for(RAW, bad)
    with pytest.raises(TransportError, match="placeholder"):
        key_for("vehicle/mag/raw", "demo")
    with pytest.raises(TransportError, match="not valid"):
        key_for("vehicle//{vehicle}/raw", "demo")

    assert vehicle_from_key("vehicle/demo/mag/raw", RAW) == "demo"
    assert vehicle_from_key("vehicle/a.b_c-1/mag/raw", RAW) == "a.b_c-1"
    assert vehicle_from_key("vehicle/a/b/mag/raw", RAW) is None
    assert vehicle_from_key("vehicle/demo/mag/rawx", RAW) is None
    assert vehicle_from_key("x/vehicle/demo/mag/raw", RAW) is None
    assert vehicle_from_key("fleet/eu/veh-7/status", "fleet/**/veh-{vehicle}/status") == "7"
    assert vehicle_from_key("fleet/veh-7/status", "fleet/**/veh-{vehicle}/status") == "7"
    assert vehicle_from_key("site/x/v9/heading", "site/*/{vehicle}/heading") == "v9"


# ---------------------------------------------------------------------------
# Two peers in one process
# ---------------------------------------------------------------------------


def test_pub_sub_bytes_with_encoding_and_attachment():
    with _pair(17410) as (a, b):
        t0 = time.perf_counter()
        inbox = _Inbox()
        sub = a.subscribe("vehicle/demo/mag/raw", inbox)
        pub = b.publisher("vehicle/demo/mag/raw", "application/json")
        bin_pub = b.publisher(
            "vehicle/demo/mag/raw", "zenoh/bytes;magsphere.raw/1", reliable_block=True
        )
        assert pub.wait_matching(3.0) and bin_pub.wait_matching(3.0)
        pub.put(b'{"t": 1.0, "seq": 1, "field": [1, 2, 3]}')
        bin_pub.put(b"\x00\x01\x02\xff", attachment=b"seq=2")
        assert wait_until(lambda: len(inbox.snapshot()) >= 2, 3.0)
        got = inbox.snapshot()
        assert got[0] == (
            "vehicle/demo/mag/raw",
            b'{"t": 1.0, "seq": 1, "field": [1, 2, 3]}',
            "application/json",
            None,
        )
        assert got[1] == (
            "vehicle/demo/mag/raw",
            b"\x00\x01\x02\xff",
            "zenoh/bytes;magsphere.raw/1",
            b"seq=2",
        )
        assert sub.received == 2 and a.counters["received"] == 2
        assert pub.puts == 1
        assert time.perf_counter() - t0 < 3.0

        sub.undeclare()
        assert wait_until(lambda: not pub.matching, 3.0)
    with pytest.raises(TransportError, match="put on"):
        pub.put(b"after close")
    with pytest.raises(TransportError, match="not open"):
        a.subscribe("vehicle/demo/mag/raw", inbox)


def test_wildcard_subscription_declares_each_key_seen_up_to_its_cap():
    """A fleet (wildcard) subscription declares the concrete keys it sees to Zenoh, so
    their routes are cached (benchmarks.service): once per key, at most ``declare_keys``
    of them; the keys past the cap are delivered all the same and counted; nothing is
    declared for a concrete subscription; closing undeclares them."""
    with _pair(17434) as (a, b):
        fleet, one = _Inbox(), _Inbox()
        sub = a.subscribe("vehicle/*/mag/raw", fleet, declare_keys=3)
        plain = a.subscribe("vehicle/v0/mag/raw", one)
        pubs = [b.publisher(f"vehicle/v{j}/mag/raw", "text/plain", reliable_block=True)
                for j in range(5)]
        assert all(p.wait_matching(3.0) for p in pubs)
        for rep in range(3):
            for j, p in enumerate(pubs):
                p.put(f"{j}:{rep}".encode())
        assert wait_until(lambda: len(fleet.snapshot()) == 15, 3.0)
        got = {(k, pl) for k, pl, _, _ in fleet.snapshot()}
        assert got == {(f"vehicle/v{j}/mag/raw", f"{j}:{r}".encode())
                       for j in range(5) for r in range(3)}  # all of them, cap or not
        assert wait_until(lambda: len(one.snapshot()) == 3, 3.0)
        assert sub.keys_declared == 3 and plain.keys_declared == 0
        assert a.counters["keys_declared"] == 3
        # the 2 keys past the cap: each of their 3 samples counted, none remembered
        assert a.counters["samples_keys_over_cap"] == 6
        assert a.counters["keys_not_declared"] == 0
        sub.undeclare()
        assert sub.keys_declared == 0


def test_callback_exception_is_counted_and_later_samples_arrive(caplog):
    good = _Inbox()

    def callback(key, payload, encoding, attachment):
        if payload == b"boom":
            raise ValueError("bad sample")
        good(key, payload, encoding, attachment)

    with _pair(17412) as (a, b), caplog.at_level(logging.ERROR,
                                                  logger="magsphere.transport.zenoh_io"):
        sub = a.subscribe("vehicle/demo/mag/raw", callback)
        pub = b.publisher("vehicle/demo/mag/raw", "text/plain", reliable_block=True)
        assert pub.wait_matching(3.0)
        for p in (b"one", b"boom", b"two", b"boom", b"three"):
            pub.put(p)
        assert wait_until(lambda: len(good.snapshot()) == 3, 3.0)
        assert [g[1] for g in good.snapshot()] == [b"one", b"two", b"three"]
        assert wait_until(lambda: a.counters["callback_errors"] == 2, 1.0)
        assert sub.errors == 2 and sub.received == 5
    assert any("raised" in r.getMessage() and r.exc_info for r in caplog.records)


def test_queryable_reply_and_reply_err():
    record = {"format": "magsphere.calibration/1", "offset": [1.0, 2.0, 3.0]}
    state: dict[str, dict] = {}
    seen: list[tuple[str, dict[str, str]]] = []

    def handler(key, params):
        seen.append((key, params))
        if params.get("fail") == "1":
            raise RuntimeError("handler bug")
        if "rec" not in state:
            return None
        return json.dumps(state["rec"]).encode(), "application/json"

    with _pair(17414) as (a, b):
        a.queryable("vehicle/demo/mag/calibration", handler)
        # The declaration reaches b shortly after the connection: retry until answered.
        replies = wait_until(lambda: b.get_replies("vehicle/demo/mag/calibration", 0.5), 3.0)
        assert len(replies) == 1 and not replies[0].ok
        assert replies[0].payload == b"no calibration yet"
        assert replies[0].encoding == "text/plain"
        assert b.get("vehicle/demo/mag/calibration", 0.5) == []

        state["rec"] = record
        got = b.get("vehicle/demo/mag/calibration", 1.0)
        assert len(got) == 1
        key, payload, encoding = got[0]
        assert key == "vehicle/demo/mag/calibration"
        assert json.loads(payload) == record and encoding == "application/json"

        # wildcard query, parameters, and a failing handler
        got = b.get("vehicle/*/mag/calibration", 1.0, parameters={"n": "3"})
        assert [g[0] for g in got] == ["vehicle/demo/mag/calibration"]
        assert seen[-1] == ("vehicle/*/mag/calibration", {"n": "3"})
        err = b.get_replies("vehicle/demo/mag/calibration", 1.0, parameters={"fail": "1"})
        assert [(r.ok, r.payload) for r in err] == [(False, b"internal error")]
        assert a.counters["query_handler_errors"] == 1
        # nobody answers here: empty at once
        t0 = time.monotonic()
        assert b.get("vehicle/other/mag/calibration", 1.0) == []
        assert time.monotonic() - t0 < 0.9


def test_fleet_queryable_replies_on_the_concrete_vehicle_key():
    def handler(key, params):
        v = vehicle_from_key(key, "vehicle/{vehicle}/mag/calibration")
        return json.dumps({"vehicle": v}).encode(), "application/json"

    with _pair(17432) as (a, b):
        a.queryable(key_for("vehicle/{vehicle}/mag/calibration", FLEET), handler)
        got = wait_until(lambda: b.get("vehicle/v7/mag/calibration", 0.5), 3.0)
        assert got == [("vehicle/v7/mag/calibration", b'{"vehicle": "v7"}', "application/json")]
        # a wildcard get on a wildcard queryable has no single key to answer on
        err = b.get_replies("vehicle/*/mag/calibration", 1.0)
        assert len(err) == 1 and not err[0].ok and b"ambiguous" in err[0].payload


def test_liveliness_token_seen_and_gone_after_undeclare():
    with _pair(17416) as (a, b):
        tok = a.declare_liveliness("vehicle/demo/alive/calib_service")
        alive = wait_until(lambda: b.liveliness_alive("vehicle/demo/alive/**", 0.5), 3.0)
        assert alive == ["vehicle/demo/alive/calib_service"]
        assert b.liveliness_alive("vehicle/*/alive/*", 0.5) == alive
        tok.undeclare()
        assert wait_until(lambda: b.liveliness_alive("vehicle/demo/alive/**", 0.5) == [], 3.0)


def test_wildcard_fleet_subscription_extracts_vehicle_ids():
    with _pair(17418) as (a, b):
        inbox = _Inbox()
        a.subscribe(key_for(RAW, FLEET), inbox)
        pubs = {v: b.publisher(key_for(RAW, v), "application/json") for v in ("v1", "truck-2")}
        other = b.publisher("vehicle/v1/imu/accel", "application/json")
        for p in pubs.values():
            assert p.wait_matching(3.0)
        for i in range(3):
            for v, p in pubs.items():
                p.put(json.dumps({"seq": i, "v": v}).encode())
            other.put(b"{}")
        assert wait_until(lambda: len(inbox.snapshot()) >= 6, 3.0)
        time.sleep(0.05)
        got = inbox.snapshot()
        assert len(got) == 6
        by_vehicle: dict[str, list[int]] = {}
        for key, payload, encoding, _ in got:
            v = vehicle_from_key(key, RAW)
            assert v == json.loads(payload)["v"] and encoding == "application/json"
            by_vehicle.setdefault(v, []).append(json.loads(payload)["seq"])
        assert by_vehicle == {"v1": [0, 1, 2], "truck-2": [0, 1, 2]}


def test_latency_of_a_few_hundred_messages_in_process():
    n = 300
    lat_ns: list[int] = []
    done = threading.Event()

    def cb(key, payload, encoding, attachment):
        lat_ns.append(time.monotonic_ns() - int(payload))
        if len(lat_ns) == n:
            done.set()

    with _pair(17420) as (a, b):
        a.subscribe("bench/lat", cb)
        pub = b.publisher("bench/lat", "text/plain", reliable_block=True)
        assert pub.wait_matching(3.0)
        for _ in range(n):
            pub.put(str(time.monotonic_ns()).encode())
            time.sleep(0.0005)
        assert done.wait(3.0), f"only {len(lat_ns)} of {n} received"
    lat_ns.sort()
    p50, p99 = lat_ns[n // 2] / 1e6, lat_ns[int(n * 0.99)] / 1e6
    # Loose bound for 2 shared cores; the measured values are in the report.
    assert p50 < 20.0 and p99 < 100.0, (p50, p99)


def test_client_to_unreachable_endpoint_fails_fast_with_a_hint():
    link = ZenohLink(ZenohSettings(mode="client", connect=(_ep(17422),)))
    t0 = time.monotonic()
    with pytest.raises(TransportError, match="router/peer"):
        link.open()
    assert time.monotonic() - t0 < 2.0
    assert not link.is_open


def test_client_mode_talks_to_a_listening_peer():
    with (
        ZenohLink(ZenohSettings(listen=(_ep(17424),))) as a,
        ZenohLink(
            ZenohSettings(mode="client", connect=(_ep(17424),), connect_timeout_ms=1000)
        ) as c,
    ):
        inbox = _Inbox()
        a.subscribe("vehicle/c/heading", inbox)
        pub = c.publisher("vehicle/c/heading", "application/json")
        assert pub.wait_matching(3.0)
        pub.put(b"{}")
        assert wait_until(lambda: inbox.snapshot(), 3.0)[0][1:3] == (b"{}", "application/json")


def test_sockets_are_tcp_loopback_only_and_no_udp():
    with _pair(17426) as (a, b):
        a.subscribe("vehicle/demo/mag/raw", lambda *args: None)
        conns = psutil.Process().net_connections(kind="inet")
        udp = [c for c in conns if c.type == 2]  # socket.SOCK_DGRAM
        assert udp == [], f"UDP sockets open (multicast scouting?): {udp}"
        tcp = [c for c in conns if c.type == 1]
        assert any(c.status == psutil.CONN_LISTEN and c.laddr.port == 17426 for c in tcp)
        for c in tcp:
            assert c.laddr.ip in ("127.0.0.1", "::1"), c
            if c.raddr:
                assert c.raddr.ip in ("127.0.0.1", "::1"), c
        # exactly one listener: the explicit one (no tcp/[::]:0 default)
        assert [c.laddr for c in tcp if c.status == psutil.CONN_LISTEN] == [("127.0.0.1", 17426)]


# ---------------------------------------------------------------------------
# Across processes
# ---------------------------------------------------------------------------

CHILD = """
import sys, time
from magsphere.transport.zenoh_io import ZenohLink, ZenohSettings
port, n = int(sys.argv[1]), int(sys.argv[2])
t0 = time.perf_counter()
with ZenohLink(ZenohSettings(listen=(), connect=(f"tcp/127.0.0.1:{port}",))) as link:
    t_open = time.perf_counter() - t0
    pub = link.publisher("vehicle/proc/mag/raw", "zenoh/bytes;seq/1", reliable_block=True)
    if not pub.wait_matching(5.0):
        sys.exit(3)
    for i in range(n):
        pub.put(f"{i} {time.monotonic_ns()}".encode(), attachment=str(i).encode())
    sys.stdout.write(f"open_s={t_open:.4f}\\n")
    sys.stdout.flush()
    sys.stdin.read()   # stay connected until the parent closes stdin
"""


def test_cross_process_peer_receives_50_in_order():
    port, n = 17430, 50
    inbox = _Inbox()
    env = dict(os.environ, PYTHONPATH=str(REPO))
    with ZenohLink(ZenohSettings(listen=(_ep(port),))) as a:
        a.subscribe("vehicle/proc/mag/raw", inbox)
        child = subprocess.Popen(
            [sys.executable, "-c", CHILD, str(port), str(n)],
            cwd=str(REPO),
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        try:
            ok = wait_until(lambda: len(inbox.snapshot()) >= n or child.poll() is not None, 8.0)
            assert ok and len(inbox.snapshot()) >= n, (
                f"got {len(inbox.snapshot())} of {n}; child rc={child.poll()}"
            )
            time.sleep(0.05)
            got = inbox.snapshot()
            assert len(got) == n
            seqs = [int(p.split()[0]) for _, p, _, _ in got]
            assert seqs == list(range(n))
            assert all(enc == "zenoh/bytes;seq/1" for _, _, enc, _ in got)
            assert [int(att) for _, _, _, att in got] == seqs
            out, err = child.communicate(input=b"", timeout=5.0)
            assert child.returncode == 0, err.decode()
            assert out.decode().startswith("open_s=")
        finally:
            if child.poll() is None:
                os.kill(child.pid, 9)
                child.wait(timeout=5.0)
