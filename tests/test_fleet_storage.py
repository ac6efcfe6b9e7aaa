"""Router storage as a record store (issue 15): the records outlive every instance.

``[fleet] storage_key``: each sharded instance puts the records of the vehicles it
serves on ``<storage_key>/<vehicle>``, and a joining instance gets
``<storage_key>/*`` before it serves. Shown here: instance A serves a vehicle
(warm, from its state folder) and stops; instance B starts alone, on an EMPTY
state folder, with no other instance alive to fetch from: its first heading of
that vehicle is ``accepted``, from the record the storage kept.

The storage: by default a **Python stand-in** (:class:`StandInStorage`, in this
process, on the router session): a subscriber on ``<storage_key>/**`` that keeps
the latest payload per key and a queryable on the same key expression that
answers a get with every stored key, the put/get semantics of a zenohd
storage_manager storage with the memory volume. When ``MAGSPHERE_ZENOHD`` names a
zenohd binary and ``MAGSPHERE_ZENOHD_PLUGINS`` the folder of its
``libzenoh_plugin_storage_manager.so``, the same test runs against a real zenohd
router with that storage (the config docs/service.md shows); otherwise that case
is skipped and says why.

Loopback only, ports 17990-17993 are this file's. Run it under the shared lock:

    flock /tmp/magsphere-net.lock .venv/bin/python -m pytest -q tests/test_fleet_storage.py
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
import zenoh
from magsphere.online import OnlineCalibrator
from magsphere.online.config import EstimatorConfig
from magsphere.online.record import to_record
from magsphere.transport import wire
from testkit import ROOT, child_env, wait_until

from magsphere import simulate

STORAGE_KEY = "test/store/records"
VEHICLE = "stor-1"


def _router_conf(port: int) -> zenoh.Config:
    cfg = {"mode": "router", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
           "connect": {"endpoints": []},
           "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False},
                        "delay": 20}}
    conf = zenoh.Config.from_json5(json.dumps(cfg))
    assert conf.get_json("scouting/multicast/enabled") == "false"
    return conf


class StandInStorage:
    """A Python stand-in for a zenohd memory storage on ``<key>/**`` (NOT zenohd):
    keeps the latest PUT per key, answers gets with what it keeps."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.data: dict[str, bytes] = {}
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(f"{key}/**", self._on_put)
        self._qbl = session.declare_queryable(f"{key}/**", self._on_query)

    def _on_put(self, sample: zenoh.Sample) -> None:
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.data[str(sample.key_expr)] = sample.payload.to_bytes()
            else:
                self.data.pop(str(sample.key_expr), None)

    def _on_query(self, query: zenoh.Query) -> None:
        with self._lock:
            items = list(self.data.items())
        for k, payload in items:
            if query.key_expr.intersects(zenoh.KeyExpr(k)):
                query.reply(k, payload, encoding=zenoh.Encoding.APPLICATION_JSON)


def _zenohd_config(path: Path, port: int, plugins: str) -> None:
    path.write_text(textwrap.dedent(f"""
        {{
          mode: "router",
          listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }},
          connect: {{ endpoints: [] }},
          scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},
          plugins_loading: {{ enabled: true, search_dirs: ["{plugins}"] }},
          plugins: {{
            storage_manager: {{
              storages: {{
                magsphere_records: {{ key_expr: "{STORAGE_KEY}/**", volume: "memory" }},
              }},
            }},
          }},
        }}
    """))


def _record_file(folder: Path) -> dict:
    d = simulate.make_drive("tumble", 400, 5, 10.0)
    est = OnlineCalibrator(EstimatorConfig(), field_strength=50.0, units="uT")
    est.update_many(d.rec.raw)
    rec = to_record(est.calibration)
    rec["created"] = "2026-12-18T10:00:00+00:00"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{VEHICLE}.calibration.json").write_text(json.dumps(rec))
    return rec


def _instance(tmp: Path, port: int, name: str, state: Path) -> subprocess.Popen:
    conf = tmp / f"{name}.toml"
    conf.write_text(textwrap.dedent(f"""
        [service]
        field_strength = 50.0
        status_period_s = 0.25
        [zenoh]
        mode = "client"
        connect = ["tcp/127.0.0.1:{port}"]
        accel = false
        [fleet]
        instance_id = "{name}"
        storage_key = "{STORAGE_KEY}"
        join_timeout_s = 1.0
    """))
    log = open(tmp / f"{name}.log", "wb")
    cmd = [sys.executable, "-m", "magsphere", "run", "--config", str(conf), "--vehicle", "*",
           "--shard", "--state-dir", str(state), "--log-level", "INFO"]
    return subprocess.Popen(cmd, cwd=ROOT, env=child_env(), stdout=subprocess.DEVNULL,
                            stderr=log)


def _log(tmp: Path, name: str) -> str:
    return (tmp / f"{name}.log").read_text(errors="replace")


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def _storages():
    exe, plugins = os.environ.get("MAGSPHERE_ZENOHD"), os.environ.get("MAGSPHERE_ZENOHD_PLUGINS")
    yield pytest.param("stand-in", id="python-stand-in-storage")
    real = bool(exe and plugins and os.access(exe, os.X_OK))
    yield pytest.param("zenohd", id="zenohd-memory-storage", marks=pytest.mark.skipif(
        not real, reason="no zenohd here: set MAGSPHERE_ZENOHD (the binary) and "
                         "MAGSPHERE_ZENOHD_PLUGINS (the folder of its storage_manager plugin)"))


@pytest.mark.parametrize("storage", list(_storages()))
def test_a_new_instance_on_an_empty_state_folder_starts_warm_from_the_storage(
        tmp_path, storage) -> None:
    port = 17990 if storage == "stand-in" else 17991
    procs: list[subprocess.Popen] = []
    router = None
    if storage == "stand-in":
        session = zenoh.open(_router_conf(port))
        store = StandInStorage(session, STORAGE_KEY)
    else:
        cfg = tmp_path / "zenohd.json5"
        _zenohd_config(cfg, port, os.environ["MAGSPHERE_ZENOHD_PLUGINS"])
        router = subprocess.Popen([os.environ["MAGSPHERE_ZENOHD"], "-c", str(cfg)],
                                  stdout=subprocess.DEVNULL,
                                  stderr=open(tmp_path / "zenohd.log", "wb"))
        procs.append(router)
        time.sleep(0.5)
        cconf = {"mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                 "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
        session = zenoh.open(zenoh.Config.from_json5(json.dumps(cconf)))
        store = None
    heads: list[tuple[str, dict]] = []
    lock = threading.Lock()

    def on_heading(sample: zenoh.Sample) -> None:
        with lock:
            heads.append((str(sample.key_expr), json.loads(sample.payload.to_bytes())))

    try:
        session.declare_subscriber("vehicle/*/heading", on_heading)
        pub = session.declare_publisher(f"vehicle/{VEHICLE}/mag/raw",
                                        encoding=zenoh.Encoding.APPLICATION_JSON)
        drive = simulate.make_drive("level", 4000, 7)
        seq = [0]

        def publish_until(pred, timeout_s: float) -> bool:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline and seq[0] < 4000:
                m, _a, _ = simulate.samples_at(drive, seq[0])
                pub.put(wire.encode_payload(m, "json")[0])
                seq[0] += 1
                if pred():
                    return True
                time.sleep(0.02)
            return False

        def stored() -> list:
            if store is not None:
                return [k for k in store.data if k.endswith("/" + VEHICLE)]
            return [r for r in session.get(f"{STORAGE_KEY}/*", timeout=1.0) if r.ok]

        # -- A serves the vehicle, warm from its state folder: its record goes to the storage
        rec = _record_file(tmp_path / "state-a")
        a = _instance(tmp_path, port, "a", tmp_path / "state-a")
        procs.append(a)
        assert wait_until(lambda: "magsphere running" in _log(tmp_path, "a"), 20, 0.05), \
            _log(tmp_path, "a")
        assert publish_until(lambda: bool(heads) and bool(stored()), 15), (
            f"no record in the storage:\n{_log(tmp_path, 'a')[-3000:]}")
        _stop(a)
        assert a.returncode == 0
        # -- B alone, EMPTY state folder, nobody to fetch from but the storage
        with lock:
            heads.clear()
        b = _instance(tmp_path, port, "b", tmp_path / "state-b")
        procs.append(b)
        assert wait_until(lambda: "magsphere running" in _log(tmp_path, "b"), 20, 0.05), \
            _log(tmp_path, "b")
        assert publish_until(lambda: bool(heads), 15), _log(tmp_path, "b")[-3000:]
        with lock:
            key, first = heads[0]
        assert key == f"vehicle/{VEHICLE}/heading"
        assert first["state"] == "accepted" and first["heading_deg"] is not None, first
        assert "1 from the storage" in _log(tmp_path, "b"), _log(tmp_path, "b")[-3000:]
        on_disk = json.loads((tmp_path / "state-b" / f"{VEHICLE}.calibration.json").read_text())
        assert on_disk["offset"] == pytest.approx(rec["offset"])
    finally:
        for p in procs[::-1]:
            if p is not router:
                _stop(p)
        session.close()
        if router is not None:
            router.terminate()
            router.wait(timeout=10)
