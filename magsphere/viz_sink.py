"""The service's Rerun output: one live view per vehicle (a Sink of the service).

Chosen by the ``[viz]`` table (none by default); with ``save`` each vehicle gets its
own file, ``<stem>.<vehicle>.rrd``. The raw sample is recovered from
the published heading output (``raw = offset + (alignment matrix)^-1 field``), so
the service needs no extra hook; before a calibration is in force only the state
is logged.
"""

from __future__ import annotations

import dataclasses
import logging
import os

import numpy as np

from magsphere.online.types import Calibration, HeadingOutput
from magsphere.service import Service

log = logging.getLogger(__name__)


def per_vehicle_path(path: str, vehicle: str) -> str:
    """``drive.rrd`` -> ``drive.<vehicle>.rrd``: one recording file per vehicle."""
    stem, ext = os.path.splitext(path)
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in vehicle)
    return f"{stem}.{safe}{ext or '.rrd'}"


class RerunSink:
    """Feeds a :class:`viz.rerun_view.EstimatorView` per vehicle from the service."""

    def __init__(self, service: Service, settings) -> None:
        self.service = service
        self.settings = settings
        self._views: dict = {}
        self._inv: dict[str, tuple[Calibration, np.ndarray]] = {}

    def _view(self, vehicle: str):
        v = self._views.get(vehicle)
        if v is None:
            from magsphere.viz.rerun_view import EstimatorView  # rerun only when asked for

            settings = self.settings
            if settings.save:
                settings = dataclasses.replace(settings, save=per_vehicle_path(settings.save,
                                                                               vehicle))
            v = EstimatorView(recording_id=f"magsphere-{vehicle}",
                              entity_root=f"vehicle/{vehicle}", settings=settings)
            self._views[vehicle] = v
        return v

    def heading(self, vehicle: str, out: HeadingOutput) -> None:
        p = self.service.vehicles.get(vehicle)
        if p is None:
            return
        view = self._view(vehicle)
        est = p.estimator
        cal = est.calibration
        if cal is not None and out.field is not None:
            cached = self._inv.get(vehicle)
            if cached is None or cached[0] is not cal:
                cached = (cal, np.linalg.inv(cal.body_matrix))
                self._inv[vehicle] = cached
            raw = cal.offset + cached[1] @ np.asarray(out.field)
            view.log_sample(out.seq, out.t_s, raw, view.gate(est, raw), out.field,
                            heading_deg=out.heading_deg)
        view.log_state(out.seq, out.t_s, est)

    def calibration(self, vehicle: str, cal: Calibration) -> None:
        pass  # the view logs the calibration with the state

    def status(self, vehicle: str, status: dict) -> None:
        pass

    def close(self) -> None:
        for v in self._views.values():
            try:
                v.close()
            except Exception:  # closing anyway
                log.exception("closing a Rerun view failed")
        self._views.clear()
