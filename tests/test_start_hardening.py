"""What a start finds: orphaned temporary files, an expired World Magnetic Model
(issue 16, items 11 and 12). The last test starts ``magsphere run`` on loopback:
run this file under the shared lock (flock /tmp/magsphere-net.lock)."""

from __future__ import annotations

import datetime
import fcntl
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from testkit import child_env

from magsphere import simulate
from magsphere.geomag import GeomagError, GeomagReason, field_at, model_life_span
from magsphere.persistence import (
    TMP_ORPHAN_AGE_S,
    load_calibration,
    sweep_temp_files,
    write_text_atomic,
)
from magsphere.service import Frame, Service, declination_and_reason
from magsphere.service_config import LocationSection, ServiceConfig, ServiceSection

ROOT = Path(__file__).resolve().parents[1]
PORT = 17800  # this file's own port (no other test uses it)
F = 50.0
OLD = time.time() - 10 * TMP_ORPHAN_AGE_S - 10


def _orphan(folder: Path, name: str, age_s: float | None = None) -> Path:
    p = folder / name
    p.write_text("{torn")
    t = OLD if age_s is None else time.time() - age_s
    os.utime(p, (t, t))
    return p


def test_sweep_removes_only_our_orphans_in_the_state_dir(tmp_path):
    state = tmp_path / "state"
    state.mkdir()
    orphan = _orphan(state, ".magsphere-abc123.tmp")
    young = _orphan(state, ".magsphere-young.tmp", age_s=0.0)
    live = _orphan(state, ".magsphere-live.tmp")
    other = [_orphan(state, n) for n in ("other.tmp", ".magsphere-x.json", "car1.calibration.json",
                                         "magsphere-abc.tmp")]
    (state / "sub").mkdir()
    nested = _orphan(state / "sub", ".magsphere-nested.tmp")
    target = _orphan(tmp_path, "precious.txt")
    (state / ".magsphere-link.tmp").symlink_to(target)
    (state / ".magsphere-dir.tmp").mkdir()
    with open(live, "rb") as fh:  # a writer of another instance, alive: holds the lock
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        removed = sweep_temp_files(str(state))
    assert removed == [orphan.name]
    assert not orphan.exists()
    for p in [young, live, nested, target, *other]:
        assert p.exists(), p
    assert (state / ".magsphere-link.tmp").is_symlink() and (state / ".magsphere-dir.tmp").is_dir()
    assert sweep_temp_files(str(tmp_path / "absent")) == []


def test_a_writer_killed_mid_write_leaves_an_orphan_the_sweep_removes(tmp_path):
    target = tmp_path / "rec.json"
    write_text_atomic(str(target), '{"old": 1}\n')
    code = ("import sys, os, signal\n"
            "from magsphere.persistence import write_text_atomic\n"
            "import magsphere.persistence as p\n"
            "real = os.replace\n"
            "def die(*a):\n"
            "    os.kill(os.getpid(), signal.SIGKILL)\n"
            "p.os.replace = die\n"
            f"write_text_atomic({str(target)!r}, 'x' * 100000)\n")
    proc = subprocess.run([sys.executable, "-c", code], env=child_env(), cwd=ROOT)
    assert proc.returncode == -signal.SIGKILL
    tmps = list(tmp_path.glob(".magsphere-*.tmp"))
    assert len(tmps) == 1  # the orphan a kill -9 leaves
    assert sweep_temp_files(str(tmp_path)) == []  # too young to be sure
    os.utime(tmps[0], (OLD, OLD))
    assert sweep_temp_files(str(tmp_path)) == [tmps[0].name]
    assert target.read_text() == '{"old": 1}\n'


def test_the_model_past_its_life_span_is_a_reason_not_an_exit():
    first, end, _ = model_life_span()
    after = datetime.date(int(end) + 1, 6, 1)
    with pytest.raises(GeomagError) as ei:
        field_at(45.0, 7.0, 0.0, after)
    assert ei.value.reason is GeomagReason.OUTSIDE_LIFE_SPAN
    with pytest.raises(GeomagError) as ei:
        field_at(95.0, 7.0, 0.0, datetime.date(int(first), 6, 1))
    assert ei.value.reason is GeomagReason.BAD_INPUT
    loc = LocationSection(latitude_deg=45.0, longitude_deg=7.0, date=after.isoformat())
    cfg = ServiceConfig(service=ServiceSection(vehicle="v", state_dir="", field_strength=F,
                                               reorder_window_s=0.0), location=loc)
    decl, reason = declination_and_reason(cfg)
    assert decl is None and reason == "outside_life_span"
    ok = ServiceConfig(location=LocationSection(latitude_deg=45.0, longitude_deg=7.0,
                                                date=f"{int(first)}-06-01"))
    decl, reason = declination_and_reason(ok)
    assert decl is not None and np.isfinite(decl) and reason is None
    # the service goes on: magnetic heading published, true heading null, reason shown
    svc = Service(cfg)  # run.py: declination_deg=None when the model expired
    svc.true_heading_reason = "outside_life_span"
    outs = []
    drive = simulate.make_drive("tumble", 1500, 3)
    for i in range(1500):
        m, _, _ = simulate.samples_at(drive, i)
        out = svc.process(Frame("mag", "v", m, None, time.monotonic_ns()))
        if out is not None:
            outs.append(out)
    assert outs[-1].heading_deg is not None and outs[-1].true_heading_deg is None
    assert svc.status("v")["true_heading_reason"] == "outside_life_span"


def test_run_starts_after_the_model_expired_and_sweeps_the_state_dir(tmp_path):
    """`magsphere run` with a location dated after WMM's validity: it runs (exit 0 at
    the end of --duration, not exit 2) and says why there is no true heading."""
    _, end, _ = model_life_span()
    state = tmp_path / "state"
    state.mkdir()
    orphan = _orphan(state, ".magsphere-k9.tmp")
    cfg = tmp_path / "svc.toml"
    cfg.write_text(f'[service]\nvehicle = "car1"\nstate_dir = "{state}"\n'
                   f'[location]\nlatitude_deg = 45.0\nlongitude_deg = 7.0\n'
                   f'date = "{int(end) + 3}-01-01"\n'
                   '[zenoh]\nlisten = ["tcp/127.0.0.1:%d"]\n' % PORT)
    proc = subprocess.run(
        [sys.executable, "-m", "magsphere", "run", "--config", str(cfg), "--duration", "1.0"],
        env=child_env(), cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "no true heading" in proc.stderr and "outside the life span" in proc.stderr
    assert "magsphere running" in proc.stderr
    assert not orphan.exists()
    assert load_calibration(str(state / "car1.calibration.json")) is None
