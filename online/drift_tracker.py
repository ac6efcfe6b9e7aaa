"""The drift tracker: when to check for offset drift, and the memory it switches to.

At the evaluations under a full-ellipsoid calibration in force (or a
horizontal-plane one, whose horizontal offset it regresses), the tracker
measures the offset shift of the recent samples against it
(:func:`online.drift.offset_shift`) and steps the drift state machine
(:func:`online.drift.next_mode`). A switch to TRACKING makes the information
forget with the drift memory (``drift_memory_samples``); back to STATIC, the
configured forgetting returns. A cheap pre-test on the information gathered
since the latest check (the snapshot of :class:`InformationState`) skips the
full check on long static runs.
"""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np

from . import drift, quadric
from .config import EstimatorConfig
from .coverage import COARSE_BANDS, COARSE_SECTORS, N_COARSE, cell_index
from .information import InformationState
from .types import Calibration, FitModel

#: What the tracker keeps of the time before a drift: the calibration in force, the
#: coarse cells it was fitted on, and a copy of the information then (a few kB).
Before = tuple[Calibration, np.ndarray | None, InformationState]


def drift_memory(config: EstimatorConfig) -> float | None:
    """The drift-tracking memory (samples), None when tracking does not apply."""
    m = config.drift_memory_samples
    configured = config.forgetting_factor
    if m <= 0 or (configured < 1.0 and 1.0 / (1.0 - configured) <= m):
        return None
    return m


class DriftTracker:
    """Drift state (mode, confirmations), the latest shift measured, and its counters."""

    def __init__(self, config: EstimatorConfig) -> None:
        self.config = config
        self.memory = drift_memory(config)
        self.step = drift.DriftStep(drift.DriftMode.STATIC, 0, 0)
        self.last_shift: drift.OffsetShift | None = None
        self.n_switches = 0
        self.checked_at = -(1 << 62)  # sample position of the latest check
        #: the calibration in force (and its gate cells) when drift tracking last
        #: began: the one to return to if the bias goes away
        self.before: Before | None = None
        self.gate_cells: np.ndarray | None = None
        self._first_hit: Before | None = None

    @property
    def mode(self) -> drift.DriftMode:
        return self.step.mode

    def reset(self, pos: int) -> None:
        """The fit restarts at ``pos``: back to STATIC, no confirmation pending (the
        calibration before the latest drift is kept, to return to)."""
        self.step = drift.DriftStep(drift.DriftMode.STATIC, 0, pos)

    def returned(self, pos: int) -> None:
        """The calibration before the drift is back in force at ``pos``, with its
        information (the configured memory): tracking ends (a switch, if it was on)."""
        if self.step.mode is drift.DriftMode.TRACKING:
            self.n_switches += 1
        self.step = drift.DriftStep(drift.DriftMode.STATIC, 0, pos)
        self.before = None
        self._first_hit = None
        self.last_shift = None

    def check(self, gap: int, cal: Calibration | None, gating: bool, info: InformationState,
              recent: np.ndarray, gate_cells: np.ndarray | None, pos: int,
              coverage: float) -> str:
        """One step of the drift state machine at arrival position ``pos``, if the
        latest check is ``gap`` samples old; the reason of a switch (empty: none).

        ``recent`` are the recent used samples, ``gate_cells`` the coarse cells the
        calibration in force was fitted on, ``coverage`` the data coverage (the
        prior is re-anchored on a switch to tracking)."""
        cfg = self.config
        memory = self.memory
        self.gate_cells = gate_cells
        if (memory is None or cal is None or not gating
                or cal.model not in (FitModel.ELLIPSOID, FitModel.PLANE)):
            self.step = replace(self.step, hits=0, last_hit=None)
            return ""
        if pos - self.checked_at < max(gap, cfg.recent_samples):
            return ""  # never the same recent samples twice
        self.checked_at = pos
        info.decay_to(pos)
        level = cal.model is FitModel.PLANE
        quiet = self.step.mode is drift.DriftMode.STATIC and self.step.hits == 0
        # the pre-test's offset-only fit needs the z offset observed: not on level turns
        moved = self._moved_since_snapshot(info, cal, pos) if quiet and not level else None
        info.take_snapshot(pos)
        if quiet and moved is not None and moved <= cfg.drift_min_offset:
            # pre-test: the samples since the latest check, fitted with the shape of
            # the calibration in force, put the centre within drift_min_offset of it:
            # no drift to see (the full check below costs 5x more)
            self.last_shift = None
            return ""
        cells = cell_index(recent - cal.offset, COARSE_BANDS, COARSE_SECTORS)
        if gate_cells is not None:
            # only where the calibration was fitted: elsewhere it is an extrapolation
            # and the recent samples disagree with it without any drift
            fitted = gate_cells[cells]
            recent, cells = recent[fitted], cells[fitted]
        w_unit = cal.matrix / cal.field_strength
        covered = np.count_nonzero(np.bincount(cells, minlength=N_COARSE)) / N_COARSE
        if not level and covered < cfg.drift_min_coverage:
            level = drift.level_turns(recent, cal.offset, w_unit, cfg.drift_max_level_spread)
        if level:
            # level turns: the horizontal offset shift, over the azimuths turned through
            # (a slow bias walking during level driving bent the plane fit silently)
            min_coverage = cfg.drift_min_azimuth_coverage
            shift = drift.offset_shift(recent, cal.offset, w_unit, horizontal=True)
        elif covered < cfg.drift_min_coverage:
            min_coverage, shift = cfg.drift_min_coverage, None  # too few directions to tell
        else:
            min_coverage = cfg.drift_min_coverage
            shift = drift.offset_shift(recent, cal.offset, w_unit, cells)
        self.last_shift = shift
        seen = drift.is_drift(shift, cfg.drift_min_offset, cfg.drift_sigmas,
                              min_coverage, cfg.drift_misfit_factor)
        if seen and self.step.mode is drift.DriftMode.STATIC and self.step.hits == 0:
            # the first check that saw the drift: the calibration in force then is
            # the one from before it (by the switch the fit has followed it a while)
            self._first_hit = (cal, gate_cells, copy.deepcopy(info))
        step = drift.next_mode(
            self.step, seen, pos, confirmations=cfg.drift_confirmations,
            spacing=cfg.recent_samples,
            min_cosine=cfg.drift_min_agreement,
            quiet_samples=cfg.drift_quiet_memories * memory, shift=shift,
        )
        switch = step.mode is not self.step.mode
        self.step = step
        if switch:
            self._switch(step.mode, info, cal, pos, coverage, level=level)
        return step.reason

    def _switch(self, mode: drift.DriftMode, info: InformationState, cal: Calibration,
                pos: int, coverage: float, *, level: bool = False) -> None:
        """Switch the forgetting between the configured one and the drift memory.

        On level turns (``level``) no prior is anchored: a prior on the whole
        ellipsoid would let the full model be fitted to a ring (the prior standing
        in for the directions never seen) and carry the walked z offset along."""
        self.n_switches += 1
        if mode is drift.DriftMode.TRACKING:
            self.before = self._first_hit or (cal, self.gate_cells, copy.deepcopy(info))
            self._first_hit = None
            info.forget_with_memory(self.memory, pos)
            if self.config.prior_weight_samples > 0 and not level:
                info.anchor_prior(cal.ellipsoid, coverage, pos)
        else:
            info.forget_as_configured(cal.ellipsoid, pos)

    @staticmethod
    def _moved_since_snapshot(info: InformationState, cal: Calibration,
                              pos: int) -> float | None:
        """|centre shift| / mean radius of the samples since the latest drift check,
        fitted with the shape of ``cal``; None when it cannot be told."""
        z_win = info.since_snapshot(pos)
        if z_win is None:
            return None
        theta = quadric.ellipsoid_to_theta(cal.ellipsoid, info.x0, info.scale)
        fixed = theta.copy()
        fixed[5:] = 0.0  # offset-only fit with the calibration's shape
        try:
            t_win, _, _ = quadric.solve(z_win, FitModel.SPHERE, fixed=fixed)
        except np.linalg.LinAlgError:
            return None
        e_win, _ = quadric.ellipsoid_from_theta(t_win, info.x0, info.scale)
        if e_win is None:
            return None
        w = cal.matrix / cal.field_strength  # unit field: the shift in units of F
        return float(np.linalg.norm(w @ (e_win.center - cal.ellipsoid.center)))


__all__ = ["Before", "DriftTracker", "drift_memory"]
