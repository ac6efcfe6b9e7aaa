"""Visualisation of the online calibration: Rerun (live or a file) and report plots.

- :mod:`viz.rerun_view`: :class:`EstimatorView` streams samples, the fitted
  ellipsoid and the estimator's figures to Rerun (the only module of the project
  that imports ``rerun``).
- :mod:`viz.report`: :func:`write_report` / :func:`write_report_dir`, calibration
  report plots with matplotlib (Agg backend, no display needed).

The names below are imported lazily, so ``import viz`` pulls in neither rerun
(about 0.5 s) nor matplotlib until one of them is used.
"""

from __future__ import annotations

from typing import Any

__all__ = ["EstimatorView", "VizSettings", "write_report", "write_report_dir"]

_LAZY = {
    "EstimatorView": "magsphere.viz.rerun_view",
    "VizSettings": "magsphere.viz.settings",
    "write_report": "magsphere.viz.report",
    "write_report_dir": "magsphere.viz.report",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'viz' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(module), name)
