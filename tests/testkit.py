"""Helpers the test modules share: polling with a deadline, a child's environment."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

ROOT = Path(__file__).resolve().parents[1]
T = TypeVar("T")


def wait_until(pred: Callable[[], T], timeout_s: float, step: float = 0.005) -> T:
    """Poll ``pred`` every ``step`` s until it returns a truthy value or ``timeout_s``
    passed; return its last value."""
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v or time.monotonic() >= deadline:
            return v
        time.sleep(step)


def child_env() -> dict[str, str]:
    """Environment of a child process: the repository importable, numpy on one thread."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = "1"
    return env
