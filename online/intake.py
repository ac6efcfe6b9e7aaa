"""The intake: the disturbance window every gated sample waits in, and the recent ring.

A gated sample (outlier flag set by :mod:`online.gate`) waits until
``disturbance_half_window`` later samples have arrived. If more than
``disturbance_outlier_fraction`` of the window centred on it are outliers, the
field is disturbed (a passing truck) and it is held out as well; otherwise it is
used. The running fraction of held-out samples (time constant ``change_window``)
is what tells a persistent change of the field model.

:class:`RecentRing` keeps the latest ``recent_samples`` used samples (with their
accelerometer reading and arrival position): the "never worse" comparison, the
drift check, the purge of early spikes and the robust re-seed read them.
"""

from __future__ import annotations

import math

import numpy as np

from .config import EstimatorConfig
from .gate import spikes


class RecentRing:
    """Ring of the latest used samples: raw (N, 3), accel (N, 3), arrival position.

    Position -1 marks samples that are not in the information one by one (the
    inliers of a re-seed), so they are never taken back out.
    """

    def __init__(self, capacity: int) -> None:
        self.raw = np.zeros((capacity, 3))
        self.acc = np.full((capacity, 3), math.nan)
        self.pos = np.zeros(capacity, dtype=np.int64)
        self.n = 0
        self.i = 0

    def samples(self) -> np.ndarray:
        """The samples held (N, 3), a view."""
        return self.raw[: self.n]

    def remember(self, raw: np.ndarray, acc: np.ndarray | None = None,
                 pos: np.ndarray | None = None) -> None:
        cap = self.raw.shape[0]
        raw = raw[-cap:]
        n = raw.shape[0]
        idx = (self.i + np.arange(n)) % cap
        self.raw[idx] = raw
        self.acc[idx] = math.nan if acc is None else acc[-cap:]
        self.pos[idx] = -1 if pos is None else pos[-cap:]
        self.i = (self.i + n) % cap
        self.n = min(self.n + n, cap)

    def clear(self) -> None:
        self.n = self.i = 0

    def drop(self, flags: np.ndarray) -> int:
        """Remove the samples where ``flags`` (N,) is set; returns how many."""
        n = self.n
        keep = ~flags
        k = int(np.count_nonzero(flags))
        self.raw[: n - k] = self.raw[:n][keep]
        self.acc[: n - k] = self.acc[:n][keep]
        self.pos[: n - k] = self.pos[:n][keep]
        self.n = n - k
        self.i = self.n % self.raw.shape[0]
        return k


class Intake:
    """Samples waiting for their disturbance window, and the running bad fraction.

    ``n_decided`` samples have left the window (used or held out); positions are
    arrival positions counted from 0.
    """

    def __init__(self, config: EstimatorConfig) -> None:
        self.config = config
        self.raw = np.zeros((0, 3))
        self.acc = np.zeros((0, 3))
        self.flag = np.zeros(0, dtype=bool)
        self.history = np.zeros(0, dtype=bool)  # outlier flags of the latest decided
        self.bad_fraction = 0.0  # running fraction of outlier/disturbed samples
        self.n_decided = 0
        self.n_outliers = 0
        self.n_disturbed = 0
        self.n_spikes = 0
        # spike test (online.gate.spikes): the latest decided samples (its left
        # neighbours), how many pending samples were tested, the gate (raw units)
        self.before = np.zeros((0, 3))
        self.n_spike_tested = 0
        self.spike_gate = 0.0

    def count_purged(self, k: int) -> None:
        """``k`` used samples were taken back out as outliers after all."""
        self.n_outliers += k

    def forget_bad_fraction(self) -> None:
        """Start the running bad fraction afresh (after a restart or a dropped gate)."""
        self.bad_fraction = 0.0

    def add(self, raw: np.ndarray, acc: np.ndarray, flags: np.ndarray,
            spike_gate: float = 0.0) -> None:
        """Gated samples (N, 3) with their outlier flags join the window.

        ``spike_gate`` (raw units, 0: off) is the spike test's distance
        (``spike_gate_rel`` of the field radius): the pending samples whose
        ``spike_half_window`` right neighbours have arrived are tested, and a
        spike is flagged an outlier like any gated sample."""
        if self.raw.shape[0] == 0:
            self.raw, self.acc, self.flag = raw, acc, flags
        else:
            self.raw = np.concatenate([self.raw, raw])
            self.acc = np.concatenate([self.acc, acc])
            self.flag = np.concatenate([self.flag, flags])
        self.spike_gate = spike_gate
        self._test_spikes(self.flag.shape[0] - self.config.spike_half_window)

    def regate(self, flags: np.ndarray) -> None:
        """A new gate came into force: the pending samples it flags (``flags``, one
        per pending sample) are outliers too. They were gated at arrival against
        what was known then (before a first calibration: nothing), and a single
        2 F spike among 500 samples is a 6 % RMS fit error."""
        if flags.shape[0] and np.any(flags):
            self.flag = self.flag | flags

    def _test_spikes(self, upto: int) -> None:
        """Spike-test the pending samples not yet tested, up to index ``upto``."""
        start = self.n_spike_tested
        if upto <= start:
            return
        if self.spike_gate > 0 and self.config.spike_half_window > 0:
            nb = self.before.shape[0]
            context = np.concatenate([self.before, self.raw]) if nb else self.raw
            found = spikes(context, nb + start, upto - start, self.config.spike_half_window,
                           self.spike_gate, self.config.spike_spread_factor)
            if np.any(found):
                self.flag = self.flag.copy()
                self.flag[start:upto] |= found
                self.n_spikes += int(np.count_nonzero(found))
        self.n_spike_tested = upto

    def take_ready(self, *, final: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Decide the samples whose window is complete (all of them when ``final``):
        returns the used ones (raw, accel, arrival positions), None when none was
        ready."""
        half = self.config.disturbance_half_window
        n_pend = self.flag.shape[0]
        n_ready = n_pend if final else max(n_pend - half, 0)
        if n_ready == 0:
            return None
        # a sample is decided only once spike-tested (at the end of the stream, and
        # with a disturbance window shorter than the spike window, on fewer neighbours)
        self._test_spikes(n_ready)
        outlier = self.flag[:n_ready]
        keep_a = 1.0 - 1.0 / self.config.change_window
        if not (np.any(self.flag) or np.any(self.history)):
            # fast path: no outlier anywhere in the windows, every sample is used
            self.bad_fraction *= keep_a**n_ready
            pos = self.n_decided + np.arange(n_ready)
            used = (self.raw[:n_ready], self.acc[:n_ready], pos)
        else:
            h = self.history.shape[0]
            flags = np.concatenate([self.history, self.flag]).astype(np.int64)
            csum = np.concatenate([[0], np.cumsum(flags)])
            j = np.arange(n_ready) + h
            lo = np.maximum(j - half, 0)
            hi = np.minimum(j + half + 1, flags.shape[0])
            frac = (csum[hi] - csum[lo]) / (hi - lo)
            disturbed = (~outlier) & (frac > self.config.disturbance_outlier_fraction)
            use = ~(outlier | disturbed)
            self.n_outliers += int(np.count_nonzero(outlier))
            self.n_disturbed += int(np.count_nonzero(disturbed))
            wts = keep_a ** np.arange(n_ready - 1, -1, -1, dtype=float)
            self.bad_fraction = keep_a**n_ready * self.bad_fraction + (1.0 - keep_a) * float(
                wts @ (~use).astype(float)
            )
            pos = self.n_decided + np.nonzero(use)[0]
            used = (self.raw[:n_ready][use], self.acc[:n_ready][use], pos)
        self.n_decided += n_ready
        keep = max(half, 0)
        self.history = np.concatenate([self.history, outlier])[-keep:] if keep else (
            np.zeros(0, dtype=bool)
        )
        k = self.config.spike_half_window
        if k > 0:
            self.before = np.concatenate([self.before, self.raw[:n_ready]])[-k:]
        self.n_spike_tested -= n_ready
        self.raw = self.raw[n_ready:]
        self.acc = self.acc[n_ready:]
        self.flag = self.flag[n_ready:]
        return used


__all__ = ["Intake", "RecentRing"]
