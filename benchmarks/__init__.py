"""Benchmark scripts (they print numbers; they are not tests).

Run from the repository root, e.g. ``python -m benchmarks.speed`` or
``python -m benchmarks.convergence``; every script takes ``--quick``. See
``docs/benchmarks.md``.
"""
