"""Behaviour fingerprint: the records and replay outputs of fixed-seed scenarios.

For every scenario of ``benchmarks.accuracy --quick`` and
``benchmarks.convergence --quick`` (their seeds and sizes), the recording is
written to a CSV log and run through ``magsphere fit`` and ``magsphere replay``
(the command line, in process), and through ``OnlineCalibrator.update_many`` at
the accuracy checkpoints. What comes out (the record without its ``created``
time and ``software_version``, the replay CSV, every update_many calibration in
full precision) is
written one file per scenario and seed, so two trees can be compared line by
line: a refactoring that claims "behaviour unchanged" must leave every file
identical to the last printed digit.

    python -m benchmarks.identity --write DIR      # fingerprint of this tree
    python -m benchmarks.identity --compare DIR    # exit 1 and the first
                                                   # differing line per file
    python -m benchmarks.identity --against REV    # fingerprint git revision REV
                                                   # (in a temporary worktree, a
                                                   # child process), then compare

REV must contain this script (commit 0d2687b or later).
"""

from __future__ import annotations

import argparse
import contextlib
import difflib
import hashlib
import io
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from benchmarks import accuracy, convergence

_TREE = Path(__file__).resolve().parents[1]
if (_TREE / "magsphere" / "simulation.py").exists():  # pragma: no cover - before the move
    from magsphere import simulation as sim  # type: ignore[no-redef]
    from online import OnlineCalibrator  # type: ignore[no-redef]
    from online.record import to_record  # type: ignore[no-redef]
else:
    from magsphere.online import OnlineCalibrator
    from magsphere.online.record import to_record

    from magsphere import sim

from magsphere import cli  # noqa: E402

F_UT = 50.0


def _cases() -> list[tuple[str, sim.Recording, bool]]:
    """(name, recording, accelerometer used) for every quick scenario and seed."""
    out = []
    for row in accuracy.ROWS:
        n = (int(accuracy.QUICK_DRIFT_SECONDS * accuracy.DRIFT_RATE_HZ) if row.drift
             else accuracy.QUICK_N)
        seeds = accuracy.QUICK_DRIFT_SEEDS if row.drift else accuracy.QUICK_SEEDS
        for seed in range(seeds):
            rng = np.random.default_rng([accuracy.ROWS.index(row), seed])
            out.append((f"accuracy-{row.key}-{seed}", row.build(rng, n), row.accel))
    for scenario in convergence.SCENARIOS:
        for seed in range(2):
            rec, with_accel = convergence.simulate(scenario, seed)
            out.append((f"convergence-{scenario}-{seed}", rec, with_accel))
    return out


def _write_log(path: Path, rec: sim.Recording, with_accel: bool) -> None:
    raw = np.asarray(rec.raw)
    t = np.asarray(rec.t_s)
    cols = ["t", "mx", "my", "mz"] + (["ax", "ay", "az"] if with_accel else [])
    data = [t[:, None], raw] + ([np.asarray(rec.accel)] if with_accel else [])
    np.savetxt(path, np.hstack(data), delimiter=",", header=",".join(cols), comments="",
               fmt="%.17g")


def _cli(argv: list[str]) -> tuple[int, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(argv)
    return code, out.getvalue()


def _fingerprint(name: str, rec: sim.Recording, with_accel: bool, tmp: Path) -> str:
    log = tmp / f"{name}.csv"
    _write_log(log, rec, with_accel)
    lines = [f"# {name}"]
    code, text = _cli(["fit", str(log), "--field-strength", str(F_UT)])
    record = json.loads(text)
    record.pop("created", None)
    record.pop("software_version", None)  # the version string changes between trees
    lines += [f"fit exit {code}", json.dumps(record, sort_keys=True, indent=1)]
    replay_out = tmp / f"{name}.replay.csv"
    code, _ = _cli(["replay", str(log), "--output", str(replay_out),
                    "--field-strength", str(F_UT)])
    lines += [f"replay exit {code}", replay_out.read_text()]
    raw = np.asarray(rec.raw)
    acc = np.asarray(rec.accel) if with_accel else None
    est = OnlineCalibrator(field_strength=F_UT)
    prev = 0
    for cp in accuracy.checkpoints(len(rec)):
        est.update_many(raw[prev:cp], None if acc is None else acc[prev:cp])
        prev = cp
        cal = est.calibration
        d = None if cal is None else to_record(cal)
        if d is not None:
            d.pop("created", None)
        lines.append(f"update_many {cp} {est.state.value} {json.dumps(d, sort_keys=True)}")
    return "\n".join(lines) + "\n"


#: Run in the child of ``--against``: the installed (editable) magsphere maps its
#: subpackages to *this* checkout's folders, so the child maps them to the other
#: tree's folders first.
_CHILD = """
import importlib.util, runpy, sys
tree = sys.argv.pop(1)
sys.path.insert(0, tree)
class _Tree:
    @staticmethod
    def find_spec(name, path=None, target=None):
        parts = name.split(".")
        if len(parts) != 2 or parts[0] != "magsphere":
            return None
        folder = tree + "/" + parts[1]
        init = folder + "/__init__.py"
        import os
        if not os.path.exists(init):
            return None
        return importlib.util.spec_from_file_location(
            name, init, submodule_search_locations=[folder])
sys.meta_path.insert(0, _Tree)
runpy.run_module("benchmarks.identity", run_name="__main__", alter_sys=True)
"""


def _write_revision(rev: str, out: str) -> None:
    """Fingerprint git revision ``rev`` into ``out`` (a worktree, a child process)."""
    with tempfile.TemporaryDirectory() as tmp:
        tree = str(Path(tmp) / "tree")
        subprocess.run(["git", "-C", str(_TREE), "worktree", "add", "--detach", "-q", tree,
                        rev], check=True)
        try:
            env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
            subprocess.run([sys.executable, "-c", _CHILD, tree, "--write", out], cwd=tree,
                           env=env, check=True, stdout=subprocess.DEVNULL)
        finally:
            subprocess.run(["git", "-C", str(_TREE), "worktree", "remove", "--force", tree],
                           check=False)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--write", metavar="DIR", help="write this tree's fingerprint to DIR")
    g.add_argument("--compare", metavar="DIR", help="compare this tree against DIR")
    g.add_argument("--against", metavar="REV", help="compare this tree against git REV")
    args = ap.parse_args(argv)
    if args.against:
        ref_dir = tempfile.mkdtemp(prefix="identity-")
        _write_revision(args.against, ref_dir)
        args.compare = ref_dir
    differ = 0
    cases = _cases()
    with tempfile.TemporaryDirectory() as tmp:
        for name, rec, with_accel in cases:
            text = _fingerprint(name, rec, with_accel, Path(tmp))
            digest = hashlib.sha256(text.encode()).hexdigest()[:16]
            if args.write:
                Path(args.write).mkdir(parents=True, exist_ok=True)
                (Path(args.write) / f"{name}.txt").write_text(text)
                print(f"{name}: {digest}")
                continue
            ref_path = Path(args.compare) / f"{name}.txt"
            if not ref_path.is_file():  # a scenario the reference does not have yet
                differ += 1
                print(f"{name}: NEW (not in the reference; {digest})")
                continue
            ref = ref_path.read_text()
            if ref == text:
                print(f"{name}: identical ({digest})")
                continue
            differ += 1
            diff = difflib.unified_diff(ref.splitlines(), text.splitlines(), "before",
                                        "after", n=0, lineterm="")
            first = [line for _, line in zip(range(6), diff, strict=False)]
            print(f"{name}: DIFFERS\n  " + "\n  ".join(first))
    if args.compare:
        print(f"{differ} of {len(cases)} fingerprints differ")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
