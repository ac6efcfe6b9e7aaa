"""The estimators' updates on their own thread, so a candidate fit never delays a heading.

``OnlineCalibrator.update`` mostly appends a sample to a buffer, but every block
it folds the samples in (0.1 to 0.5 ms) and every evaluation it fits and judges
candidate calibrations (1 to 3 ms). Run inline, those stalls hold up every frame
queued behind them. With the estimator thread, the processing thread answers each
raw sample at once with the calibration in force (a reference read, atomic in
Python) and hands the sample to this thread, which updates the estimators in
arrival order (one thread for every vehicle: one estimator is never updated by two
threads). Both threads share the interpreter lock, so the processing thread gets
it back within the switch interval (``service.gil_switch_interval_s``) during a fit.

The samples waiting for the estimator thread are bounded (``service.estimator_backlog``):
beyond it a sample still gets its heading but is not used for estimation, and is
counted (``estimator_behind`` in the status). Nothing is dropped silently.

Used by ``magsphere run``; in-process callers of :meth:`Service.process` (tests,
replays) keep the inline, deterministic updates unless they start the thread.
"""

from __future__ import annotations

import logging
import queue
import threading
from typing import Any

from magsphere.online.estimator import OnlineCalibrator

log = logging.getLogger(__name__)

#: Errors of the estimator thread logged in full; after them, one line every
#: _LOG_EVERY (each is counted in ``estimator_errors``).
_LOG_FIRST = 5
_LOG_EVERY = 1000

#: Samples handed to the estimator thread at once. Waking a thread costs more than
#: an update (a context switch, a hand-over of the interpreter lock, and on a busy
#: machine a wait for a core), so samples go over in batches: when BATCH are ready,
#: or when the processing thread runs out of frames (``flush``).
BATCH = 64

_STOP = object()


class EstimatorThread:
    """One worker thread running ``update`` of many estimators, in arrival order."""

    def __init__(self, backlog: int) -> None:
        if backlog < 1:
            raise ValueError(f"estimator backlog must be >= 1, got {backlog!r}")
        self.backlog = backlog
        self._q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._batch: list[tuple[DeferredEstimator, Any, Any]] = []  # processing thread's
        self._handed = 0  # samples handed to the thread (processing thread writes)
        self._thread = threading.Thread(target=self._run, name="magsphere-estimator",
                                        daemon=True)
        self.behind = 0  # samples not used for estimation: the backlog was full
        self.done = 0  # updates run
        self.errors = 0  # updates that raised (logged, counted)

    # ---------------------------------------------------------------- control
    def start(self) -> None:
        self._thread.start()

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def wrap(self, est: OnlineCalibrator) -> DeferredEstimator:
        """``est`` with its updates run on this thread (every read goes to ``est``)."""
        return DeferredEstimator(est, self)

    def submit(self, est: DeferredEstimator, field: Any, accel: Any) -> bool:
        """Queue one update (processing thread only); False, counted in ``behind``,
        when the backlog is full."""
        if self.pending >= self.backlog:
            self.behind += 1
            return False
        b = self._batch
        b.append((est, field, accel))
        if len(b) >= BATCH:
            self.flush()
        return True

    def flush(self) -> None:
        """Hand the samples batched so far to the thread (processing thread only)."""
        if self._batch:
            batch, self._batch = self._batch, []
            self._handed += len(batch)
            self._q.put(batch)

    @property
    def pending(self) -> int:
        """Updates queued and not run yet (batched or handed over)."""
        return self._handed + len(self._batch) - self.done

    def wait_idle(self, timeout_s: float = 10.0) -> bool:
        """Wait until every update queued before this call has run."""
        self.flush()
        if not self.running:
            return self.pending == 0
        marker = threading.Event()
        self._q.put(marker)
        return marker.wait(timeout_s)

    def stop(self, timeout_s: float = 30.0) -> None:
        """Run the updates still queued, then stop the thread."""
        self.flush()
        if self.running:
            self._q.put(_STOP)
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.error("estimator thread still busy after %.0f s (%d updates queued)",
                          timeout_s, self.pending)

    # ----------------------------------------------------------------- worker
    def _run(self) -> None:
        get = self._q.get
        while True:
            item = get()
            if item is _STOP:
                return
            if isinstance(item, threading.Event):
                item.set()
                continue
            for est, field, accel in item:
                try:
                    inner = est.inner
                    inner.update(field, accel)
                    # one reference assignment: the reader sees this pair or the last one
                    est.latest = (inner.calibration, inner.state)
                except Exception:  # a bug must not stop the estimation of every vehicle
                    self.errors += 1
                    if self.errors <= _LOG_FIRST or self.errors % _LOG_EVERY == 0:
                        log.exception("estimator update failed (error %d)", self.errors)
                self.done += 1


class DeferredEstimator:
    """An :class:`OnlineCalibrator` whose ``update`` runs on an :class:`EstimatorThread`.

    ``update`` returns at once (True when queued). ``calibration`` and ``state`` are
    the pair the estimator thread left after its latest update, taken as one at each
    ``update`` call: between two calls they always belong together (never a new
    calibration with an old state). Every other attribute is read from the wrapped
    estimator (``inner``) as it is.
    """

    __slots__ = ("inner", "_thread", "latest", "_seen")

    def __init__(self, inner: OnlineCalibrator, thread: EstimatorThread) -> None:
        self.inner = inner
        self._thread = thread
        self.latest = (inner.calibration, inner.state)  # written by the estimator thread
        self._seen = self.latest

    def update(self, field: Any, accel: Any = None) -> bool:
        self._seen = self.latest
        return self._thread.submit(self, field, accel)

    @property
    def thread(self) -> EstimatorThread:
        """The thread running its updates (to wrap a replacement estimator)."""
        return self._thread

    @property
    def calibration(self):
        return self._seen[0]

    @property
    def state(self):
        return self._seen[1]

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)
