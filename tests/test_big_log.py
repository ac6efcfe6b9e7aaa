"""Logs are streamed: memory stays flat whatever the size of the file."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from magsphere import sim

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CHILD = """
import resource, sys
sys.argv = ["magsphere"] + sys.argv[1:]
from magsphere.cli import main
code = main(sys.argv[1:])
print("RSS_KB", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, "CODE", code)
"""


def _write(path, n, rng):
    rec = sim.tumble(2000, rng, distortion=sim.Distortion.random(rng, 50.0), noise_rel=0.005)
    with open(path, "w") as fh:
        fh.write("t_s,mx,my,mz,ax,ay,az\n")
        rows = np.column_stack([rec.raw, rec.accel])
        for k in range(n // 2000):
            t0 = k * 2000 * 0.02
            block = np.column_stack([t0 + rec.t_s, rows])
            np.savetxt(fh, block, delimiter=",", fmt="%.6f")


def _peak_rss_kb(cmd: str, path, tmp_path) -> int:
    args = [cmd, str(path)] + (["--output", str(tmp_path / f"{path.stem}.out.csv")]
                               if cmd == "replay" else [])
    env = dict(os.environ, PYTHONPATH=ROOT)
    proc = subprocess.run([sys.executable, "-c", CHILD, *args], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=600, check=False)
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RSS_KB")]
    assert line, proc.stderr[-2000:]
    _, rss, _, code = line[0].split()
    assert code == "0", proc.stderr[-2000:]
    return int(rss)


@pytest.mark.slow
def test_fit_and_replay_memory_is_flat(tmp_path):
    rng = np.random.default_rng(0)
    small, big = tmp_path / "small.csv", tmp_path / "big.csv"
    _write(small, 20_000, rng)
    _write(big, 400_000, rng)  # about 30 MB of CSV: 20x the rows
    assert big.stat().st_size > 20 * 2**20
    for cmd in ("fit", "replay"):
        grow_mb = (_peak_rss_kb(cmd, big, tmp_path) - _peak_rss_kb(cmd, small, tmp_path)) / 1024
        # the whole file as float arrays would be > 20 MB; streamed it is a few MB
        assert grow_mb < 12.0, (cmd, grow_mb)
