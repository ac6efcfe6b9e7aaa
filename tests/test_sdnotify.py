"""systemd notify protocol: READY, a watchdog fed from the loop, STOPPING (issue 16).

The end-to-end tests start ``magsphere run`` on loopback ports 17816-17817 with a
fake NOTIFY_SOCKET (a datagram socket in tmp_path): run under the shared lock.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from testkit import child_env

from magsphere.sdnotify import Notifier

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def notify_socket(tmp_path):
    path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(0.05)
    yield path, sock
    sock.close()


def _drain(sock: socket.socket, until: float, stop: str | None = None) -> list[str]:
    out: list[str] = []
    while time.monotonic() < until:
        try:
            out.append(sock.recv(4096).decode())
        except TimeoutError:
            continue
        if stop is not None and out[-1].startswith(stop):
            break
    return out


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_notifier_sends_ready_watchdog_at_half_the_interval_and_stopping(notify_socket):
    path, sock = notify_socket
    clock = Clock()
    n = Notifier({"NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "2000000"}, now=clock)
    assert n.enabled and n.watchdog_interval_s == 2.0
    assert n.ready("serving car1")
    for dt in (0.5, 0.4, 0.2, 0.9, 0.05, 1.0):  # pings due at +1.0, +2.0 (s after ready)
        clock.t += dt
        n.watchdog_if_due()
    n.stopping()
    n.stopping()  # once only
    clock.t += 5.0
    n.watchdog_if_due()  # after STOPPING systemd waits TimeoutStopSec: no more pings
    got = _drain(sock, time.monotonic() + 0.3)
    assert got == ["READY=1\nSTATUS=serving car1", "WATCHDOG=1", "WATCHDOG=1", "STOPPING=1"]


def test_notifier_outside_systemd_and_for_another_pid(notify_socket, tmp_path):
    path, sock = notify_socket
    off = Notifier({})
    assert not off.enabled and not off.ready() and not off.stopping()
    off.watchdog_if_due()
    other = Notifier({"NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "1000",
                      "WATCHDOG_PID": str(os.getpid() + 1)})
    assert other.watchdog_interval_s is None  # the watchdog belongs to another process
    other.watchdog_if_due()
    gone = Notifier({"NOTIFY_SOCKET": str(tmp_path / "absent.sock")})
    assert not gone.ready()  # logged once, never raised
    assert _drain(sock, time.monotonic() + 0.2) == []


def test_abstract_namespace_socket():
    name = f"magsphere-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(b"\0" + name.encode())
    sock.settimeout(1.0)
    try:
        assert Notifier({"NOTIFY_SOCKET": "@" + name}).ready()
        assert sock.recv(100) == b"READY=1"
    finally:
        sock.close()


def _run(tmp_path: Path, path: Path, port: int, *extra: str) -> subprocess.Popen:
    env = child_env() | {"NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "400000"}
    env.pop("WATCHDOG_PID", None)
    cfg = tmp_path / "svc.toml"
    cfg.write_text(f'[service]\nvehicle = "car1"\nstate_dir = "{tmp_path / "state"}"\n'
                   f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n')
    return subprocess.Popen([sys.executable, "-m", "magsphere", "run", "--config", str(cfg),
                             *extra], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def test_run_notifies_ready_feeds_the_watchdog_and_stops(tmp_path, notify_socket):
    path, sock = notify_socket
    proc = _run(tmp_path, path, 17816, "--duration", "2.0")
    try:
        got = _drain(sock, time.monotonic() + 30.0, stop="STOPPING=1")
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert got[0].startswith("READY=1") and got[-1] == "STOPPING=1", got
    pings = got.count("WATCHDOG=1")
    assert pings >= 5, got  # every 0.2 s for 2 s: about 10
    assert set(got[1:-1]) == {"WATCHDOG=1"}


def test_sigterm_sends_stopping_then_exits_0(tmp_path, notify_socket):
    path, sock = notify_socket
    proc = _run(tmp_path, path, 17817)
    try:
        first = _drain(sock, time.monotonic() + 30.0, stop="READY=1")
        assert first and first[-1].startswith("READY=1"), proc.stderr
        proc.send_signal(signal.SIGTERM)
        rest = _drain(sock, time.monotonic() + 20.0, stop="STOPPING=1")
        assert rest and rest[-1] == "STOPPING=1"
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
