"""Zenoh: the sensor's peer goes away and comes back; access control by user/password.

Loopback only: every session has explicit tcp/127.0.0.1 endpoints and multicast
scouting and gossip off (ZenohLink / make_config force them). Ports 17600-17649
are this file's. The service runs in this process (``Service`` + ``ZenohFrontend``,
``Service.run`` on a thread); every wait is bounded.
"""

from __future__ import annotations

import contextlib
import json
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from magsphere.transport import wire
from magsphere.transport.zenoh_io import ZenohLink, ZenohSettings, make_config
from testkit import child_env, wait_until

from magsphere import simulate
from magsphere.persistence import load_calibration
from magsphere.service import Service
from magsphere.service_config import ServiceConfig, ServiceSection, ZenohSection
from magsphere.zenoh_frontend import ZenohFrontend

ROOT = Path(__file__).resolve().parents[1]
F = 50.0
VEHICLE = "rz"


def ep(port: int) -> str:
    assert 17600 <= port <= 17649, "tests/test_reliability_zenoh.py owns ports 17600-17649"
    return f"tcp/127.0.0.1:{port}"



class Inbox:
    def __init__(self) -> None:
        self.items: list[bytes] = []
        self.lock = threading.Lock()

    def __call__(self, key, payload, encoding, attachment) -> None:
        with self.lock:
            self.items.append(payload)

    def snapshot(self) -> list[bytes]:
        with self.lock:
            return list(self.items)


@contextlib.contextmanager
def _service(port: int, config_file: str = ""):
    cfg = ServiceConfig(
        service=ServiceSection(vehicle=VEHICLE, state_dir="", field_strength=F,
                               status_period_s=0.2),
        zenoh=ZenohSection(listen=(ep(port),), config_file=config_file))
    svc = Service(cfg)
    front = ZenohFrontend(svc, cfg)
    svc.sinks.append(front)
    front.start()
    runner = threading.Thread(target=svc.run, name="service-run", daemon=True)
    runner.start()
    try:
        yield svc, front
    finally:
        svc.stop_event.set()
        runner.join(30.0)
        front.close()
    assert not runner.is_alive()


class Sensor:
    """A sensor peer: publishes raw + accel frames, watches headings and status."""

    def __init__(self, port: int, config_file: str | None = None) -> None:
        self.link = ZenohLink(ZenohSettings(listen=(), connect=(ep(port),),
                                            config_file=config_file)).open()
        self.headings = Inbox()
        self.status = Inbox()
        self.link.subscribe(f"vehicle/{VEHICLE}/heading", self.headings)
        self.link.subscribe(f"vehicle/{VEHICLE}/mag/status", self.status)
        self.raw = self.link.publisher(f"vehicle/{VEHICLE}/mag/raw", wire.ENCODING_JSON,
                                       reliable_block=True)
        self.accel = self.link.publisher(f"vehicle/{VEHICLE}/imu/accel", wire.ENCODING_JSON,
                                         reliable_block=True)

    def send(self, drive: simulate.Drive, seqs: range) -> None:
        for i in seqs:
            m, a, _ = simulate.samples_at(drive, i)
            self.accel.put(wire.accel_to_json(a))
            self.raw.put(wire.mag_to_json(m))

    def heading_seqs(self) -> list[int]:
        return [json.loads(p)["seq"] for p in self.headings.snapshot()]

    def close(self) -> None:
        self.link.close()


def test_sensor_peer_goes_away_and_comes_back() -> None:
    drive = simulate.make_drive("figure8+level", 2400, 5)
    with _service(17600) as (svc, front):
        conn = front.link.connections
        assert conn()["peers"] == 0
        for rnd, seqs in enumerate((range(0, 1200), range(1200, 1800), range(1800, 2400))):
            sensor = Sensor(17600)
            try:
                assert sensor.raw.wait_matching(10.0), f"round {rnd}: no subscriber match"
                assert wait_until(lambda r=rnd: conn()["connected"] == r + 1, 10.0), conn()
                assert not conn()["in_outage"]
                sensor.send(drive, seqs)
                # every raw sample of this round is answered, once, on the new session
                got = wait_until(lambda s=sensor, q=seqs: len(s.heading_seqs()) >= len(q), 30.0)
                assert got, (rnd, len(sensor.heading_seqs()))
                assert sensor.heading_seqs() == list(seqs)
                last = json.loads(sensor.headings.snapshot()[-1])
                if rnd > 0:  # the calibration survived the outage: headings at once
                    assert all(json.loads(p)["heading_deg"] is not None
                               for p in sensor.headings.snapshot())
                assert last["state"] == "accepted" and last["heading_deg"] is not None
                # the outage is in the published status
                st = wait_until(lambda s=sensor, r=rnd: [
                    d for d in map(json.loads, s.status.snapshot())
                    if d["zenoh"]["connected"] == r + 1], 10.0)
                assert st, sensor.status.snapshot()[-1:]
                z = st[-1]["zenoh"]
                assert z["outages"] == rnd and z["disconnected"] == rnd and z["peers"] == 1
                assert (z["outage_s"] > 0) == (rnd > 0)
            finally:
                sensor.close()
            # the peer is gone: counted as an outage, and the service keeps running
            assert wait_until(lambda r=rnd: conn()["outages"] == r + 1, 10.0), conn()
            assert conn()["in_outage"] and conn()["peers"] == 0
            time.sleep(0.2)  # an outage of a few tenths of a second
        st = svc.status(VEHICLE)
        assert st["received"] == 2 * 2400 and st["dropped_total"] == 0
        assert st["vehicle"]["counters"]["headings_out"] == 2400
        c = conn()
        assert c["connected"] == 3 and c["disconnected"] == 3 and c["outages"] == 3
        assert c["outage_s"] >= 0.4



def _start_service(port: int, state: Path, log: Path) -> subprocess.Popen:
    with open(log, "ab") as f:
        proc = subprocess.Popen(
            [sys.executable, "-m", "magsphere", "run", "--listen", ep(port), "--vehicle", VEHICLE,
             "--state-dir", str(state), "--field-strength", str(F)],
            cwd=ROOT, env=child_env(), stdout=subprocess.DEVNULL, stderr=f)
    n = log.read_text().count("magsphere running")
    ok = wait_until(
        lambda: log.read_text().count("magsphere running") > n or proc.poll() is not None, 30.0)
    assert ok and proc.poll() is None, log.read_text()[-3000:]
    return proc


def test_service_killed_and_restarted_the_sensor_session_reconnects(tmp_path) -> None:
    """``magsphere run`` is killed (-9) mid-drive and started again on the same port
    and state folder: the sensor's peer session (kept open all along) reconnects by
    itself, the headings come back, accepted from the first one (the calibration
    persisted before the crash), and the sensor side counts the outage."""
    port, state, log = 17620, tmp_path / "state", tmp_path / "service.log"
    drive = simulate.make_drive("figure8+level", 2400, 5)
    proc = _start_service(port, state, log)
    sensor = Sensor(port)
    try:
        assert sensor.raw.wait_matching(20.0)
        sensor.send(drive, range(0, 1200))
        assert wait_until(lambda: len(sensor.heading_seqs()) >= 1200, 30.0)
        assert json.loads(sensor.headings.snapshot()[-1])["state"] == "accepted"
        record = state / f"{VEHICLE}.calibration.json"
        assert wait_until(record.exists, 10.0)
        proc.kill()  # SIGKILL: no clean shutdown
        proc.wait(10.0)
        assert wait_until(lambda: sensor.link.connections()["outages"] == 1, 10.0)
        assert load_calibration(str(record)) is not None  # intact after kill -9
        sensor.send(drive, range(1200, 1250))  # nobody there: lost, and no error here
        proc = _start_service(port, state, log)
        assert wait_until(lambda: sensor.link.connections()["connected"] == 2, 20.0)
        assert sensor.raw.wait_matching(20.0)
        n0 = len(sensor.heading_seqs())
        sensor.send(drive, range(1250, 2400))
        assert wait_until(lambda: len(sensor.heading_seqs()) >= n0 + 1150, 30.0)
        after = [json.loads(p) for p in sensor.headings.snapshot()[n0:]]
        assert [h["seq"] for h in after] == list(range(1250, 2400))
        assert after[0]["state"] == "accepted" and after[0]["heading_deg"] is not None
        assert sensor.heading_seqs()[:1200] == list(range(1200))
        c = sensor.link.connections()
        assert c["connected"] == 2 and c["disconnected"] == 1 and c["outages"] == 1
        assert c["outage_s"] > 0 and not c["in_outage"]
    finally:
        sensor.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(20.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10.0)
    assert proc.returncode == 0, log.read_text()[-3000:]
    assert "warm start" in log.read_text()


# --------------------------------------------------------------------------- auth

AUTH_CONFIG = ROOT / "configs" / "zenoh-auth.json5"
SENSOR_CONFIG = ROOT / "configs" / "zenoh-auth-sensor.json5"
USERS = ROOT / "configs" / "zenoh-users.example.txt"


def _auth_files(tmp_path: Path) -> tuple[str, str]:
    """The shipped configs with the users file at its place under tmp_path."""
    users = tmp_path / "zenoh-users.txt"
    shutil.copy(USERS, users)
    text = AUTH_CONFIG.read_text()
    text, n = re.subn(r'dictionary_file: "[^"]*"', f'dictionary_file: "{users}"', text)
    assert n == 1
    service = tmp_path / "zenoh-auth.json5"
    service.write_text(text)
    return str(service), str(SENSOR_CONFIG)


def _sensor_config(tmp_path: Path, name: str, user: str | None, password: str | None) -> str:
    p = tmp_path / f"{name}.json5"
    if user is None:
        p.write_text("{}\n")
    else:
        p.write_text(json.dumps({"transport": {"auth": {"usrpwd": {
            "user": user, "password": password}}}}))
    return str(p)


def test_shipped_auth_configs_are_loopback_and_need_credentials() -> None:
    for path in (AUTH_CONFIG, SENSOR_CONFIG):
        conf = make_config(ZenohSettings(config_file=str(path), listen=None))
        assert conf.get_json("scouting/multicast/enabled") == "false"
        for key in ("listen/endpoints", "connect/endpoints"):
            for e in json.loads(conf.get_json(key)):
                assert e.startswith("tcp/127.0.0.1:"), (path, key, e)
    auth = make_config(ZenohSettings(config_file=str(AUTH_CONFIG), listen=None))
    assert json.loads(auth.get_json("transport/auth/usrpwd/dictionary_file"))
    users = [ln.split(":")[0] for ln in USERS.read_text().splitlines()
             if ln and not ln.startswith("#")]
    sensor_user = json.loads(make_config(ZenohSettings(config_file=str(SENSOR_CONFIG))).get_json(
        "transport/auth/usrpwd/user"))
    assert sensor_user in users


@pytest.mark.parametrize("who", ["no credentials", "wrong password", "unknown user"])
def test_peer_without_the_right_credentials_is_refused(tmp_path, who) -> None:
    port = {"no credentials": 17610, "wrong password": 17611, "unknown user": 17612}[who]
    service_cfg, good_cfg = _auth_files(tmp_path)
    bad_cfg = {
        "no credentials": _sensor_config(tmp_path, "none", None, None),
        "wrong password": _sensor_config(tmp_path, "wrong", "sensor", "not-the-password"),
        "unknown user": _sensor_config(tmp_path, "unknown", "intruder", "change-me-sensor"),
    }[who]
    drive = simulate.make_drive("level", 50, 2)
    with _service(port, service_cfg) as (svc, front):
        bad = Sensor(port, bad_cfg)
        try:
            # the session opens (a peer retries in the background) but is never admitted
            assert not bad.link.wait_for_peers(1, 2.0)
            bad.send(drive, range(0, 50))
            time.sleep(0.3)
            assert svc.status()["received"] == 0
            assert bad.heading_seqs() == []
            assert front.link.connections()["connected"] == 0
        finally:
            bad.close()
        # the same service admits the sensor with the shipped credentials
        good = Sensor(port, good_cfg)
        try:
            assert good.raw.wait_matching(10.0)
            good.send(drive, range(0, 50))
            assert wait_until(lambda: len(good.heading_seqs()) >= 50, 30.0)
            assert good.heading_seqs() == list(range(50))
            assert front.link.connections()["connected"] == 1
        finally:
            good.close()


def test_viewer_reads_headings_but_its_raw_frames_are_denied(tmp_path) -> None:
    """The access control of configs/zenoh-auth.json5: the user "viewer" is admitted
    and receives the headings, but its puts on vehicle/*/mag/raw are denied; the
    user "sensor" may publish them."""
    port = 17613
    service_cfg, sensor_cfg = _auth_files(tmp_path)
    viewer_cfg = _sensor_config(tmp_path, "viewer", "viewer", "change-me-viewer")
    drive = simulate.make_drive("level", 100, 2)
    with _service(port, service_cfg) as (svc, front):
        viewer = Sensor(port, viewer_cfg)
        sensor = Sensor(port, sensor_cfg)
        try:
            assert viewer.link.wait_for_peers(1, 5.0)  # admitted
            assert sensor.raw.wait_matching(10.0)
            viewer.send(drive, range(0, 50))  # denied at the service
            sensor.send(drive, range(50, 100))
            assert wait_until(lambda: len(viewer.heading_seqs()) >= 50, 30.0)
            time.sleep(0.3)
            assert viewer.heading_seqs() == list(range(50, 100))  # the sensor's only
            assert sensor.heading_seqs() == list(range(50, 100))
            assert svc.status()["received"] == 2 * 50  # raw + accel of the sensor
        finally:
            viewer.close()
            sensor.close()
