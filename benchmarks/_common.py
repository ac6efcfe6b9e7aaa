"""Helpers shared by the benchmark scripts: thread pinning check, machine line, tables.

The scripts set ``OMP_NUM_THREADS``/``OPENBLAS_NUM_THREADS``/``MKL_NUM_THREADS`` to 1
themselves, at their very top, before numpy is imported (this module imports numpy).
"""

from __future__ import annotations

import datetime
import os
import platform
import statistics
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def cpu_model() -> str:
    """CPU model name from /proc/cpuinfo (Linux), else platform.processor()."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def git_revision() -> str:
    """Short commit of the repository, '+local changes' when the tree is dirty."""
    root = Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain",
                                "--untracked-files=no", "--",
                                "online", "magsphere"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return rev + (" + local changes in online/ or magsphere/" if dirty else "")


def machine_line() -> str:
    """One line: date, commit, python, numpy, cpu count and model, BLAS thread pinning."""
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    threads = ", ".join(f"{v}={os.environ.get(v, 'unset')}" for v in THREAD_VARS)
    return (
        f"date {now} | commit {git_revision()} | python {platform.python_version()} | "
        f"numpy {np.__version__} | cpu count {os.cpu_count()} ({cpu_model()}, "
        f"{platform.machine()}) | {threads}"
    )


def pinning_warning(numpy_was_imported: bool) -> str | None:
    """A warning when numpy was imported before the script could pin its threads."""
    if numpy_was_imported:
        return (
            "WARNING: numpy was imported before this script set the thread variables; "
            "BLAS may use more than one thread."
        )
    return None


def table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A Markdown table (cells converted with str)."""
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    for r in rows:
        out.append("| " + " | ".join(str(c) for c in r) + " |")
    return "\n".join(out)


def median(values: Sequence[float]) -> float:
    return float(statistics.median(values))


def fmt(x: float | None, digits: int = 3) -> str:
    """Number with ``digits`` significant digits; None -> '-'."""
    if x is None:
        return "-"
    if x != x:  # NaN
        return "nan"
    if x in (float("inf"), float("-inf")):
        return "inf"
    return f"{x:.{digits}g}"


def flush() -> None:
    sys.stdout.flush()


def per_rep_ratio(a: Sequence[float], b: Sequence[float]) -> list[float]:
    """Ratio of each repetition's time to the baseline's in the same repetition."""
    return [x / y for x, y in zip(a, b, strict=True)]


def stays_under(ns: Sequence[int], errs: Sequence[float | None], limit: float) -> int | None:
    """First n from which every later error is < limit (None: never)."""
    first = None
    for n, e in zip(ns, errs, strict=True):
        if e is not None and e < limit:
            if first is None:
                first = n
        else:
            first = None
    return first
