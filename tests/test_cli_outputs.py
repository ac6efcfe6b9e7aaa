"""Where fit and replay write (issue 16 items 5 and 6; magsphere/output_file.py)."""

from __future__ import annotations

import errno
import json
import os
import pathlib
import stat
import subprocess
import sys
import threading

import numpy as np
import pytest
from magsphere.sim import Distortion, tumble

from magsphere import output_file
from magsphere.cli import main

F = 50.0


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    d = tmp_path_factory.mktemp("out")
    rng = np.random.default_rng(16)
    rec = tumble(1200, rng, field_strength=F, distortion=Distortion.random(rng, F))
    p = d / "drive.csv"
    data = np.column_stack([np.arange(len(rec)) * 0.02, rec.raw, rec.accel])
    np.savetxt(p, data, delimiter=",", header="t,mx,my,mz,ax,ay,az", comments="", fmt="%.17g")
    return p


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_replay_onto_its_own_input_is_refused(capsys, log, tmp_path):
    copy = tmp_path / "drive.csv"
    copy.write_bytes(log.read_bytes())
    before = copy.read_bytes()
    code, _, err = run(capsys, "replay", copy, "-o", copy)
    assert code == 2 and "is the input log" in err
    assert copy.read_bytes() == before
    link = tmp_path / "alias.csv"  # the same file by another name
    link.symlink_to(copy)
    code, _, err = run(capsys, "replay", copy, "-o", link, "--field-strength", F)
    assert code == 2 and "is the input log" in err
    assert copy.read_bytes() == before
    code, _, err = run(capsys, "replay", copy, "-o", tmp_path / "out.csv", "--rerun-save", copy)
    assert code == 2 and "--rerun-save" in err and copy.read_bytes() == before
    code, _, err = run(capsys, "fit", copy, "-o", copy)
    assert code == 2 and copy.read_bytes() == before
    code, _, err = run(capsys, "fit", copy, "--plot", copy)
    assert code == 2 and "--plot" in err and copy.read_bytes() == before


def test_fit_output_through_a_symlink_keeps_the_link(capsys, log, tmp_path):
    target = tmp_path / "real.json"
    target.write_text("old")
    os.chmod(target, 0o644)
    link = tmp_path / "cal.json"
    link.symlink_to(target)
    code, _, err = run(capsys, "fit", log, "--field-strength", F, "-o", link)
    assert code == 0, err
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert json.loads(target.read_text())["state"] == "accepted"
    assert stat.S_IMODE(target.stat().st_mode) == 0o644  # the file keeps its permissions
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.json", "real.json"]


def test_fit_output_onto_a_fifo_is_refused_and_the_fifo_kept(capsys, log, tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    opened = []

    def reader():  # would see data if fit wrote into the FIFO; unblocks open otherwise
        with open(fifo, "rb") as fh:
            opened.append(fh.read())

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    code, _, err = run(capsys, "fit", log, "--field-strength", F, "-o", fifo)
    assert code == 2 and "is a FIFO" in err
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    with open(fifo, "wb"):
        pass  # let the reader finish
    th.join(5)
    assert opened == [b""]
    code, _, err = run(capsys, "replay", log, "-o", fifo)
    assert code == 2 and "is a FIFO" in err and stat.S_ISFIFO(os.lstat(fifo).st_mode)


def test_new_output_file_gets_the_umask_mode(capsys, log, tmp_path):
    out = tmp_path / "new.csv"
    old = os.umask(0o022)
    try:
        code, _, err = run(capsys, "replay", log, "-o", out)
    finally:
        os.umask(old)
    assert code in (0, 3), err
    assert stat.S_IMODE(out.stat().st_mode) == 0o644


def test_fit_to_a_full_stdout_is_a_clear_error(log):
    # issue 16 item 6: `fit > /dev/full` ended in a traceback
    with open(os.devnull, "rb") as null_in, open("/dev/full", "w") as full:
        p = subprocess.run([sys.executable, "-m", "magsphere", "fit", str(log),
                            "--field-strength", str(F)], stdin=null_in, stdout=full,
                           stderr=subprocess.PIPE, text=True, check=False, timeout=120)
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr and "Exception ignored" not in p.stderr
    assert "cannot write the record to stdout: No space left on device" in p.stderr


class _FullDisk:
    """A file whose writes fail as on a full disk after ``room`` characters."""

    def __init__(self, fh, room: int) -> None:
        self._fh, self._room = fh, room

    def write(self, text: str) -> int:
        self._room -= len(text)
        if self._room < 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self._fh.write(text)

    def __getattr__(self, name):
        return getattr(self._fh, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._fh.close()


@pytest.mark.parametrize("cmd", ["replay", "fit"])
def test_full_disk_leaves_no_partial_file(capsys, log, tmp_path, monkeypatch, cmd):
    real_fdopen = os.fdopen

    def fdopen(fd, *a, **k):
        return _FullDisk(real_fdopen(fd, *a, **k), room=2000 if cmd == "replay" else 200)

    monkeypatch.setattr(output_file.os, "fdopen", fdopen)
    out = tmp_path / "out.csv"
    out.write_text("previous run\n")
    code, _, err = run(capsys, cmd, log, "-o", out, "--field-strength", F)
    assert code == 2, err
    assert "No space left on device" in err and "Traceback" not in err
    assert out.read_text() == "previous run\n"  # the old file untouched
    assert [p.name for p in tmp_path.iterdir()] == ["out.csv"]  # no temporary left


def test_full_disk_for_a_new_file_leaves_nothing(capsys, log, tmp_path, monkeypatch):
    real_fdopen = os.fdopen
    monkeypatch.setattr(output_file.os, "fdopen",
                        lambda fd, *a, **k: _FullDisk(real_fdopen(fd, *a, **k), room=100))
    code, _, err = run(capsys, "replay", log, "-o", tmp_path / "new.csv")
    assert code == 2 and "No space left on device" in err
    assert list(pathlib.Path(tmp_path).iterdir()) == []


def test_the_start_up_sweep_keeps_a_long_output_write_in_progress(tmp_path) -> None:
    """``--output`` uses the records' writer (magsphere/atomic_file.py): its flock
    tells the sweep of a starting service that the temporary file has a live writer
    (the old copy of the writer took no lock: the sweep removed the file and the
    output failed)."""
    import time

    from magsphere.output_file import atomic_output
    from magsphere.persistence import TMP_ORPHAN_AGE_S, sweep_temp_files

    out = tmp_path / "out.csv"
    with atomic_output(str(out)) as fh:
        fh.write("t_s,heading\n")
        fh.flush()
        later = time.time() + 10 * TMP_ORPHAN_AGE_S  # the file is old enough to sweep
        assert sweep_temp_files(str(tmp_path), now=later) == []
        fh.write("0.0,1.0\n")
    assert out.read_text() == "t_s,heading\n0.0,1.0\n"
    assert [p.name for p in tmp_path.iterdir()] == ["out.csv"]
