"""Calibration poisoning end to end over Zenoh on loopback (issue 16, item 9):
``magsphere run`` with the default (unauthenticated) config and a second local
peer publishing a plausible tumble with a shifted offset on the raw key. The
move is held (not persisted, not in force) until an operator's confirm query;
a reject query or a restart keeps the persisted calibration. With
configs/zenoh-auth.json5 only the ``operator`` identity reaches the confirm
queryable.

Starts service processes on fixed loopback ports 18731-18735: run under the lock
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
from pathlib import Path

import numpy as np
from magsphere.online import OnlineCalibrator
from magsphere.online.types import AccelSample, MagSample
from magsphere.transport import wire
from magsphere.transport.zenoh_io import ZenohLink, ZenohSettings
from testkit import child_env, wait_until

from magsphere import sim
from magsphere.persistence import load_calibration, save_calibration

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
VEHICLE = "car1"
F = 50.0
SHIFT = np.array([0.3 * F, 0.0, 0.0])


def ep(port: int) -> str:
    assert 18731 <= port <= 18735, "tests/test_poison_zenoh.py owns ports 18731-18735"
    return f"tcp/127.0.0.1:{port}"


@contextlib.contextmanager
def run_service(tmp_path: Path, port: int, zenoh_config: Path | None = None):
    toml = tmp_path / f"svc-{port}.toml"
    zc = f'config_file = "{zenoh_config}"\n' if zenoh_config else ""
    toml.write_text(
        f'[service]\nvehicle = "{VEHICLE}"\nstate_dir = "{tmp_path / "state"}"\n'
        f'field_strength = {F}\nstatus_period_s = 0.2\nreorder_window_s = 0.0\n'
        f'[zenoh]\nlisten = ["{ep(port)}"]\n{zc}')
    log = tmp_path / "service.log"
    with open(log, "ab") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "magsphere", "run", "--config", str(toml)],
                                cwd=ROOT, env=child_env(), stdout=subprocess.DEVNULL, stderr=fh)

    def text() -> str:
        return log.read_text(errors="replace")

    try:
        assert wait_until(lambda: "magsphere running" in text() or proc.poll() is not None,
                          30.0), text()
        assert proc.poll() is None, text()
        yield text
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == 0, text()


class Peer:
    """A session of this process: publishes raw frames, reads the status, asks."""

    def __init__(self, port: int, config: Path | None = None) -> None:
        self.link = ZenohLink(ZenohSettings(listen=(), connect=(ep(port),),
                                            config_file=str(config) if config else None)).open()
        self.lock = threading.Lock()
        self.status: list[dict] = []
        self.link.subscribe(f"vehicle/{VEHICLE}/mag/status", self._on_status)
        self.seq = 0

    def _on_status(self, key, payload, encoding, attachment) -> None:
        with self.lock:
            self.status.append(json.loads(payload))

    def confirmation(self) -> dict | None:
        with self.lock:
            st = self.status[-1] if self.status else None
        return None if st is None or "vehicle" not in st else st["vehicle"]["confirmation"]

    def publish(self, rec: sim.Recording, t0: float) -> None:
        """A recording as raw and accelerometer frames (the peer's own counter)."""
        mag = self.link.publisher(f"vehicle/{VEHICLE}/mag/raw", wire.ENCODING_JSON,
                                  reliable_block=True)
        acc = self.link.publisher(f"vehicle/{VEHICLE}/imu/accel", wire.ENCODING_JSON,
                                  reliable_block=True)
        for i in range(len(rec)):
            t = t0 + float(rec.t_s[i])
            acc.put(wire.accel_to_json(AccelSample(t, self.seq, rec.accel[i])))
            mag.put(wire.mag_to_json(MagSample(t, self.seq, rec.raw[i])))
            self.seq += 1

    def calibration(self):
        replies = [r for r in self.link.get_replies(f"vehicle/{VEHICLE}/mag/calibration", 3.0)
                   if r.ok]
        assert len(replies) == 1
        return wire.calibration_from_json(replies[0].payload)

    def confirm(self, **params: str) -> list:
        return [json.loads(r.payload) for r in self.link.get_replies(
            f"vehicle/{VEHICLE}/mag/confirm", 8.0, parameters=params) if r.ok]

    def close(self) -> None:
        self.link.close()


def _genuine(tmp_path: Path):
    rng = np.random.default_rng(21)
    dist = sim.Distortion.random(rng, F)
    rec = sim.tumble(4000, rng, distortion=dist)
    est = OnlineCalibrator(field_strength=F)
    est.update_many(rec.raw, rec.accel)
    est.finish()
    (tmp_path / "state").mkdir(exist_ok=True)
    state = tmp_path / "state" / f"{VEHICLE}.calibration.json"
    save_calibration(str(state), est.calibration)
    return dist, est.calibration, rng, state


def _shifted(a, b) -> bool:
    return bool(np.allclose(np.asarray(a) - np.asarray(b), SHIFT, atol=0.05 * F))


def test_a_poisoning_peer_is_held_until_confirmed_and_a_restart_keeps_the_old(tmp_path):
    port = 18731
    dist, good, rng, state = _genuine(tmp_path)
    bad = sim.Distortion(dist.k, dist.offset + SHIFT)
    with run_service(tmp_path, port) as text:
        peer = Peer(port)  # no credentials: the default config admits any local peer
        try:
            assert peer.link.wait_for_peers(1, 10.0)
            peer.publish(sim.tumble(3000, rng, distortion=bad), 100.0)
            assert wait_until(lambda: (peer.confirmation() or {}).get("state") == "pending",
                              60.0), (peer.confirmation(), text())
            conf = peer.confirmation()
            assert conf["pending_id"] == 1 and conf["pending_move"]["heading_change_deg"] > 30.0
            # not persisted, not in force
            assert np.allclose(load_calibration(str(state)).offset, good.offset)
            assert np.allclose(peer.calibration().offset, good.offset)
            # refused: the persisted one stays
            assert [r["result"] for r in peer.confirm(action="reject")] == ["rejected"]
            assert np.allclose(load_calibration(str(state)).offset, good.offset)
            # the poisoner again: held again (id 2); this time the operator confirms
            peer.publish(sim.tumble(3000, rng, distortion=bad), 200.0)
            assert wait_until(lambda: (peer.confirmation() or {}).get("pending_id") == 2
                              and peer.confirmation()["state"] == "pending", 60.0), text()
            assert peer.confirm(action="accept", id="1")[0]["result"] == "stale_id"
            reply = peer.confirm(action="accept", id="2")
            assert reply[0]["result"] == "accepted" and reply[0]["persisted"] is True, reply
            assert _shifted(load_calibration(str(state)).offset, good.offset)
            assert _shifted(peer.calibration().offset, good.offset)
            # back to the genuine sensor: that move is held in its turn ...
            peer.publish(sim.tumble(3000, rng, distortion=dist), 300.0)
            assert wait_until(lambda: (peer.confirmation() or {}).get("pending_id") == 3
                              and peer.confirmation()["state"] == "pending", 60.0), text()
        finally:
            peer.close()
    # ... and a restart (SIGTERM, exit 0) forgets it: the persisted one is kept
    assert _shifted(load_calibration(str(state)).offset, good.offset)
    with run_service(tmp_path, port) as text:
        peer = Peer(port)
        try:
            assert peer.link.wait_for_peers(1, 10.0)
            assert _shifted(peer.calibration().offset, good.offset)
            assert wait_until(lambda: peer.confirmation() is not None, 10.0), text()
            assert peer.confirmation()["state"] == "none"
            assert peer.confirm(action="accept")[0]["result"] == "nothing_pending"
        finally:
            peer.close()
    assert "held for an operator's confirmation" in text()


def _auth_copy(tmp_path: Path) -> tuple[Path, dict[str, Path]]:
    users = tmp_path / "zenoh-users.txt"
    shutil.copy(CONFIGS / "zenoh-users.example.txt", users)
    text, n = re.subn(r'dictionary_file: "[^"]*"', f'dictionary_file: "{users}"',
                      (CONFIGS / "zenoh-auth.json5").read_text())
    assert n == 1
    svc = tmp_path / "zenoh-auth.json5"
    svc.write_text(text)
    ids = {}
    for user in ("sensor", "viewer", "operator"):
        f = tmp_path / f"{user}.json5"
        f.write_text(json.dumps({"transport": {"auth": {"usrpwd": {
            "user": user, "password": f"change-me-{user}"}}}}))
        ids[user] = f
    return svc, ids


def test_only_the_operator_identity_reaches_the_confirm_queryable(tmp_path):
    port = 18732
    _genuine(tmp_path)
    svc_cfg, ids = _auth_copy(tmp_path)
    with run_service(tmp_path, port, svc_cfg):
        peers = {u: Peer(port, ids[u]) for u in ids}
        try:
            for p in peers.values():
                assert p.link.wait_for_peers(1, 10.0)
            assert [r["result"] for r in peers["operator"].confirm(action="reject")] == [
                "nothing_pending"]
            assert peers["sensor"].confirm(action="accept") == []
            assert peers["viewer"].confirm(action="accept") == []
            # the operator reads the outputs as a viewer does
            assert peers["operator"].calibration().field_strength == F
        finally:
            for p in peers.values():
                p.close()
