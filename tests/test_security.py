"""Security by default (issue 16, item 8): loopback-only unless authenticated, the
shipped access control lets the viewer read the calibration, mutual TLS end to
end. Two processes each: ``magsphere run`` and sessions of this process.

Opens Zenoh sessions on fixed loopback ports 17806-17815: run under the lock
(flock /tmp/magsphere-net.lock).
"""

from __future__ import annotations

import contextlib
import json
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from magsphere.online import OnlineCalibrator
from magsphere.transport import wire
from magsphere.transport.zenoh_io import TransportError, ZenohLink, ZenohSettings, make_config
from testkit import child_env, wait_until
from tlskit import CertificateAuthority

from magsphere import sim, simulate
from magsphere.persistence import save_calibration

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
VEHICLE = "car1"
F = 50.0


def ep(port: int, proto: str = "tcp") -> str:
    assert 17806 <= port <= 17815, "tests/test_security.py owns ports 17806-17815"
    return f"{proto}/127.0.0.1:{port}"


# ------------------------------------------------------------- remote listeners
def _usrpwd_file(tmp_path: Path) -> Path:
    users = tmp_path / "users.txt"
    users.write_text("sensor:pw\n")
    f = tmp_path / "auth.json5"
    f.write_text(json.dumps({"transport": {"auth": {"usrpwd": {
        "user": "svc", "password": "x", "dictionary_file": str(users)}}}}))
    return f


@pytest.mark.parametrize("endpoint", ["tcp/0.0.0.0:17806", "tcp/[::]:17806",
                                      "tcp/192.0.2.10:17806", "tls/0.0.0.0:17806"])
def test_a_remote_listener_without_authentication_is_refused(tmp_path, endpoint):
    """Only make_config runs here: nothing listens on a non-loopback address."""
    with pytest.raises(TransportError, match="allow_unauthenticated_remote"):
        make_config(ZenohSettings(listen=(endpoint,)))
    # explicitly accepted: a config, with a warning
    make_config(ZenohSettings(listen=(endpoint,), allow_unauthenticated_remote=True))
    # authenticated: user/password (any protocol)
    make_config(ZenohSettings(listen=(endpoint,), config_file=str(_usrpwd_file(tmp_path))))


def test_mutual_tls_counts_as_authentication_only_on_tls_endpoints(tmp_path):
    mtls = tmp_path / "mtls.json5"
    mtls.write_text(json.dumps({"transport": {"link": {"tls": {"enable_mtls": True}}}}))
    make_config(ZenohSettings(listen=("tls/0.0.0.0:17806",), config_file=str(mtls)))
    with pytest.raises(TransportError):
        make_config(ZenohSettings(listen=("tcp/0.0.0.0:17806",), config_file=str(mtls)))
    # the shipped configs: loopback, so they start as they are
    for name in ("zenoh-peer.json5", "zenoh-auth.json5", "zenoh-mtls.json5"):
        make_config(ZenohSettings(config_file=str(CONFIGS / name), listen=None))


def test_run_refuses_to_listen_remotely_without_authentication(tmp_path):
    cfg = tmp_path / "svc.toml"
    cfg.write_text('[service]\nvehicle = "car1"\nstate_dir = ""\n')
    proc = subprocess.run(
        [sys.executable, "-m", "magsphere", "run", "--config", str(cfg),
         "--listen", "tcp/192.0.2.10:17806", "--duration", "0.5"],  # TEST-NET: not local
        env=child_env(), cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "no authentication is configured" in proc.stderr
    assert "Traceback" not in proc.stderr


# ------------------------------------------------------------ service processes
class Proc:
    def __init__(self, proc: subprocess.Popen, log: Path) -> None:
        self.proc, self.log = proc, log

    def text(self) -> str:
        return self.log.read_text(errors="replace")


@contextlib.contextmanager
def run_service(tmp_path: Path, port: int, zenoh_config: Path, proto: str = "tcp"):
    state = tmp_path / "state"
    state.mkdir(exist_ok=True)
    toml = tmp_path / f"svc-{port}.toml"
    toml.write_text(
        f'[service]\nvehicle = "{VEHICLE}"\nstate_dir = "{state}"\nfield_strength = {F}\n'
        'status_period_s = 0.2\nreorder_window_s = 0.0\n'
        f'[zenoh]\nconfig_file = "{zenoh_config}"\nlisten = ["{ep(port, proto)}"]\n'
        'accel = false\n')
    log = tmp_path / f"service-{port}.log"
    with open(log, "wb") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "magsphere", "run", "--config", str(toml)],
                                cwd=ROOT, env=child_env(), stdout=subprocess.DEVNULL, stderr=fh)
    p = Proc(proc, log)
    try:
        assert wait_until(lambda: "magsphere running" in p.text() or proc.poll() is not None,
                          30.0), p.text()
        assert proc.poll() is None, p.text()
        yield p
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def _warm_record(tmp_path: Path) -> None:
    """A calibration in force from the start (the service answers gets at once)."""
    rng = np.random.default_rng(5)
    rec = sim.tumble(1500, rng, distortion=sim.Distortion.random(rng, F))
    est = OnlineCalibrator(field_strength=F)
    est.update_many(rec.raw, rec.accel)
    est.finish()
    (tmp_path / "state").mkdir(exist_ok=True)
    save_calibration(str(tmp_path / "state" / f"{VEHICLE}.calibration.json"), est.calibration)


class Peer:
    """A session of this process with one identity: subscribes to the outputs."""

    def __init__(self, port: int, config: Path | None, proto: str = "tcp") -> None:
        self.link = ZenohLink(ZenohSettings(listen=(), connect=(ep(port, proto),),
                                            config_file=str(config) if config else None)).open()
        self.lock = threading.Lock()
        self.headings: list[int] = []
        self.status: list[dict] = []
        self.link.subscribe(f"vehicle/{VEHICLE}/heading", self._on_heading)
        self.link.subscribe(f"vehicle/{VEHICLE}/mag/status", self._on_status)

    def _on_heading(self, key, payload, encoding, attachment) -> None:
        with self.lock:
            self.headings.append(json.loads(payload)["seq"])

    def _on_status(self, key, payload, encoding, attachment) -> None:
        with self.lock:
            self.status.append(json.loads(payload))

    def send_raw(self, seqs: range, drive) -> None:
        pub = self.link.publisher(f"vehicle/{VEHICLE}/mag/raw", wire.ENCODING_JSON,
                                  reliable_block=True)
        for i in seqs:
            m, _, _ = simulate.samples_at(drive, i)
            pub.put(wire.mag_to_json(m))

    def calibration_replies(self) -> list:
        return [r for r in self.link.get_replies(f"vehicle/{VEHICLE}/mag/calibration", 3.0)
                if r.ok]

    def received(self) -> int | None:
        with self.lock:
            return self.status[-1]["received"] if self.status else None

    def close(self) -> None:
        self.link.close()


def _auth_copy(tmp_path: Path) -> tuple[Path, dict[str, Path]]:
    """configs/zenoh-auth.json5 with its users file (plus a user of no role) in tmp."""
    users = tmp_path / "zenoh-users.txt"
    shutil.copy(CONFIGS / "zenoh-users.example.txt", users)
    with open(users, "a") as fh:
        fh.write("guest:change-me-guest\n")  # admitted, but no policy names it
    text, n = re.subn(r'dictionary_file: "[^"]*"', f'dictionary_file: "{users}"',
                      (CONFIGS / "zenoh-auth.json5").read_text())
    assert n == 1
    svc = tmp_path / "zenoh-auth.json5"
    svc.write_text(text)
    ids = {}
    for user, pw in (("sensor", "change-me-sensor"), ("viewer", "change-me-viewer"),
                     ("guest", "change-me-guest")):
        f = tmp_path / f"{user}.json5"
        f.write_text(json.dumps({"transport": {"auth": {"usrpwd": {"user": user,
                                                                   "password": pw}}}}))
        ids[user] = f
    return svc, ids


def test_viewer_gets_the_calibration_and_only_the_sensor_reaches_the_estimator(tmp_path):
    port = 17807
    svc_cfg, ids = _auth_copy(tmp_path)
    _warm_record(tmp_path)
    drive = simulate.make_drive("tumble", 200, 6)
    with run_service(tmp_path, port, svc_cfg):
        viewer, sensor, guest = (Peer(port, ids[u]) for u in ("viewer", "sensor", "guest"))
        nobody = Peer(port, None)  # no credentials: never admitted
        try:
            for p in (viewer, sensor, guest):
                assert p.link.wait_for_peers(1, 10.0)
            assert not nobody.link.wait_for_peers(1, 1.0)
            # the documented viewer read: exactly one reply, a usable record
            replies = viewer.calibration_replies()
            assert len(replies) == 1
            cal = wire.calibration_from_json(replies[0].payload)
            assert cal.field_strength == F
            assert len(sensor.calibration_replies()) == 1
            assert guest.calibration_replies() == [] and nobody.calibration_replies() == []
            # raw frames: only the sensor's reach the estimator
            viewer.send_raw(range(0, 50), drive)
            guest.send_raw(range(50, 100), drive)
            nobody.send_raw(range(100, 150), drive)
            sensor.send_raw(range(150, 200), drive)
            assert wait_until(lambda: len(viewer.headings) >= 50, 20.0)
            time.sleep(0.6)  # a few status periods
            assert sorted(viewer.headings) == list(range(150, 200))
            assert sorted(sensor.headings) == list(range(150, 200))
            assert viewer.received() == 50
            # identities without a read policy get no output at all
            assert guest.headings == [] and nobody.headings == []
            assert guest.status == [] and nobody.status == []
        finally:
            for p in (viewer, sensor, guest, nobody):
                p.close()


# ------------------------------------------------------------------- mutual TLS
def _tls_copy(path: Path, tls: dict[str, Path], dest: Path) -> Path:
    """A shipped TLS config with its certificate paths pointing at ``tls``."""
    text = path.read_text()
    for key, value in tls.items():
        text, n = re.subn(rf'{key}: "[^"]*"', f'{key}: "{value}"', text)
        assert n == 1, key
    dest.write_text(text)
    return dest


def test_mutual_tls_end_to_end_with_the_shipped_configs(tmp_path):
    port = 17808
    ca = CertificateAuthority(tmp_path / "ca")
    rogue = CertificateAuthority(tmp_path / "rogue", "rogue-ca")
    svc_cert, svc_key = ca.issue("magsphere-service")
    svc_cfg = _tls_copy(CONFIGS / "zenoh-mtls.json5", {
        "root_ca_certificate": ca.ca_path, "listen_certificate": svc_cert,
        "listen_private_key": svc_key}, tmp_path / "svc-mtls.json5")

    def client(name: str, issuer: CertificateAuthority, cn: str, mtls: bool = True) -> Path:
        cert, key = issuer.issue(cn)
        f = _tls_copy(CONFIGS / "zenoh-mtls-client.json5", {
            "root_ca_certificate": ca.ca_path, "connect_certificate": cert,
            "connect_private_key": key}, tmp_path / f"{name}.json5")
        if not mtls:  # the client example as it was shipped: no enable_mtls
            f.write_text(f.read_text().replace("enable_mtls: true,", ""))
        return f

    _warm_record(tmp_path)
    drive = simulate.make_drive("tumble", 100, 7)
    with run_service(tmp_path, port, svc_cfg, proto="tls") as svc:
        sensor = Peer(port, client("sensor", ca, "sensor"), "tls")
        viewer = Peer(port, client("viewer", ca, "viewer"), "tls")
        refused = [Peer(port, client("rogue", rogue, "sensor"), "tls"),
                   Peer(port, client("no-mtls", ca, "sensor", mtls=False), "tls")]
        try:
            assert sensor.link.wait_for_peers(1, 10.0) and viewer.link.wait_for_peers(1, 10.0)
            for p in refused:
                assert not p.link.wait_for_peers(1, 1.0)
            assert len(viewer.calibration_replies()) == 1
            for p in refused:
                assert p.calibration_replies() == []
                p.send_raw(range(0, 50), drive)
            viewer.send_raw(range(0, 50), drive)  # CN "viewer": read-only
            sensor.send_raw(range(50, 100), drive)
            assert wait_until(lambda: len(viewer.headings) >= 50, 20.0), svc.text()
            time.sleep(0.6)
            assert sorted(sensor.headings) == list(range(50, 100))
            assert viewer.received() == 50
            assert all(p.headings == [] for p in refused)
        finally:
            for p in (sensor, viewer, *refused):
                p.close()
