"""A 1 GB log through ``magsphere fit`` and ``magsphere replay``: streamed, flat memory.

Writes a simulated CSV log (t_s, mx, my, mz, ax, ay, az: a tumble through a random
distortion, repeated with increasing time) of about ``--size-mb`` MB in a temporary
folder, then runs ``fit`` and ``replay`` on it in fresh child processes and on a
small log of the same kind (the baseline, side by side), and prints a Markdown
table: rows, file size, wall time, rows/s, peak RSS (``VmHWM``), the growth of the
peak against the small log and the progress lines the command printed
(``--progress always``: one every ``magsphere.progress.LINE_PERIOD_S`` s, the last
at 100 %). Flat = the peak does not grow with the file.
The replay output (about the size of the input) is written next to it and deleted.

Run from the repository root: ``python -m benchmarks.big_log [--size-mb 1024] [--quick]``.
"""

from __future__ import annotations

import os
import sys

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from benchmarks._common import fmt, machine_line, table  # noqa: E402
from magsphere import sim  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
BLOCK_ROWS = 2000
SMALL_ROWS = 20_000
HEADER = "t_s,mx,my,mz,ax,ay,az\n"

# The child reports its own peak RSS (VmHWM of /proc/self/status: getrusage's
# ru_maxrss would carry the parent's peak across fork + exec on Linux).
CHILD = """
import sys
from magsphere.cli import main
code = main(sys.argv[1:])
hwm = [ln for ln in open("/proc/self/status") if ln.startswith("VmHWM")][0].split()[1]
print("HWM_KB", hwm, "CODE", code)
"""


def write_log(path: Path, rows: int, seed: int = 0) -> int:
    """A CSV of at least ``rows`` rows (whole blocks); returns the rows written."""
    rng = np.random.default_rng(seed)
    rec = sim.tumble(BLOCK_ROWS, rng, distortion=sim.Distortion.random(rng, 50.0),
                     noise_rel=0.005)
    # the value columns of a block formatted once; only the time column changes
    values = [",".join(f"{v:.5f}" for v in row) for row in np.column_stack([rec.raw, rec.accel])]
    dt = float(rec.t_s[1] - rec.t_s[0])
    n_blocks = -(-rows // BLOCK_ROWS)
    with open(path, "w", buffering=1 << 20) as fh:
        fh.write(HEADER)
        for k in range(n_blocks):
            t0 = k * BLOCK_ROWS * dt
            fh.write("".join(f"{t0 + i * dt:.3f},{v}\n" for i, v in enumerate(values)))
    return n_blocks * BLOCK_ROWS


def run_child(args: list[str]) -> tuple[float, int, int, list[str]]:
    """(wall s, peak RSS kB, exit code, progress lines) of ``magsphere ARGS`` in a fresh
    process."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", CHILD, *args], capture_output=True, text=True,
                          cwd=REPO_ROOT, check=False)
    wall = time.perf_counter() - t0
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("HWM_KB")]
    if not line:
        raise RuntimeError(f"magsphere {args[0]} failed:\n{proc.stderr[-3000:]}")
    _, hwm, _, code = line[0].split()
    progress = [ln for ln in proc.stderr.splitlines() if "%" in ln and "samples," in ln]
    return wall, int(hwm), int(code), progress


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.big_log", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size-mb", type=float, default=1024.0, help="size of the big log (MB)")
    ap.add_argument("--quick", action="store_true", help="a 40 MB log (CI smoke run)")
    args = ap.parse_args(argv)
    size_mb = 40.0 if args.quick else args.size_mb
    print("## magsphere big-log benchmark" + (" (--quick)" if args.quick else "") + "\n")
    print(machine_line() + "\n")
    with tempfile.TemporaryDirectory(prefix="magsphere-biglog-") as d:
        tmp = Path(d)
        small, big = tmp / "small.csv", tmp / "big.csv"
        write_log(small, SMALL_ROWS)
        row_bytes = small.stat().st_size / SMALL_ROWS
        t0 = time.perf_counter()
        rows = write_log(big, int(size_mb * 2**20 / row_bytes))
        gen_s = time.perf_counter() - t0
        print(f"Big log: {rows} rows, {big.stat().st_size / 2**20:.0f} MB, written in "
              f"{gen_s:.0f} s.\n")
        out_rows = []
        for cmd in ("fit", "replay"):
            peaks = {}
            for name, path, n in (("small", small, SMALL_ROWS), ("big", big, rows)):
                extra = ["--output", str(tmp / f"{name}.out.csv")] if cmd == "replay" else []
                wall, hwm, code, progress = run_child(
                    [cmd, str(path), "--field-strength", "50", "--progress", "always", *extra])
                peaks[name] = hwm
                last = progress[-1].split("] ")[-1].split("%")[0].strip() if progress else "-"
                out_rows.append([cmd, name, n, fmt(path.stat().st_size / 2**20), fmt(wall),
                                 fmt(n / wall), fmt(hwm / 1024), code,
                                 "-" if name == "small"
                                 else fmt((hwm - peaks["small"]) / 1024),
                                 f"{len(progress)} (last {last} %)"])
                (tmp / f"{name}.out.csv").unlink(missing_ok=True)
        print(table(["command", "log", "rows", "MB", "wall s", "rows/s", "peak RSS MB",
                     "exit", "peak growth vs small MB", "progress lines"], out_rows))
        print("\nFlat memory: the peak RSS of the big log within a few MB of the small log's "
              "(the whole big log as float arrays would be "
              f"{rows * 7 * 8 / 2**20:.0f} MB).")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
