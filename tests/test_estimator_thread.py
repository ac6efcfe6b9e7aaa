"""The estimator thread: headings never wait for a fit, nothing is lost or reordered."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from magsphere.online.config import ConfigError
from magsphere.online.types import HeadingOutput

from magsphere import simulate
from magsphere.estimator_thread import DeferredEstimator, EstimatorThread
from magsphere.service import Frame, Service
from magsphere.service_config import ServiceConfig, ServiceSection

F = 50.0


class ListSink:
    def __init__(self) -> None:
        self.outs: list[HeadingOutput] = []

    def heading(self, vehicle: str, out: HeadingOutput) -> None:
        self.outs.append(out)

    def calibration(self, vehicle, cal) -> None:
        pass

    def status(self, vehicle, status) -> None:
        pass


def _service(backlog: int = 50_000) -> tuple[Service, ListSink]:
    sink = ListSink()
    cfg = ServiceConfig(service=ServiceSection(vehicle="o", state_dir="", field_strength=F,
                                               reorder_window_s=0.0,
                                               estimator_backlog=backlog))
    return Service(cfg, sinks=[sink]), sink


def _feed(svc: Service, drive: simulate.Drive, start: int = 0, stop: int | None = None) -> None:
    for i in range(start, len(drive.rec) if stop is None else stop):
        m, a, _ = simulate.samples_at(drive, i)
        svc.process(Frame("accel", "o", a))
        svc.process(Frame("mag", "o", m))


def _block_first_update(est: DeferredEstimator) -> tuple[threading.Event, threading.Event]:
    """Make the inner estimator's next update wait: (entered, release) events."""
    entered, release = threading.Event(), threading.Event()
    inner = est.inner
    real = inner.update

    def slow(field, accel=None):
        inner.update = real  # only this once
        entered.set()
        release.wait(10.0)
        return real(field, accel)

    inner.update = slow
    return entered, release


def test_same_estimate_as_inline_and_every_sample_answered() -> None:
    drive = simulate.make_drive("figure8+level", 3000, 4)
    inline, inline_sink = _service()
    _feed(inline, drive)
    threaded, sink = _service()
    t = threaded.start_estimator_thread()
    # in chunks the estimator thread catches up after: on a loaded machine it could
    # otherwise lag behind the whole feed, and no heading would be answered in the
    # accepted state below (seen once in a full run at load 5)
    for start in range(0, len(drive.rec), 500):
        _feed(threaded, drive, start, min(start + 500, len(drive.rec)))
        assert t.wait_idle(30.0)
    a = inline.vehicles["o"].estimator
    b = threaded.vehicles["o"].estimator
    assert isinstance(b, DeferredEstimator)
    assert b.inner.n_arrived == a.n_arrived == len(drive.rec)
    # the same samples in the same order: the very same calibration
    assert a.calibration is not None and b.inner.calibration is not None
    np.testing.assert_array_equal(a.calibration.offset, b.inner.calibration.offset)
    np.testing.assert_array_equal(a.calibration.matrix, b.inner.calibration.matrix)
    assert b.latest == (b.inner.calibration, b.inner.state)
    assert [o.seq for o in sink.outs] == [o.seq for o in inline_sink.outs]
    assert threaded.status()["estimator_behind"] == 0 and t.errors == 0
    # calibration and state always belong together: no heading before the first
    # accepted state, one for every sample from it on
    first = next(i for i, o in enumerate(sink.outs) if o.state == "accepted")
    assert all(o.heading_deg is None for o in sink.outs[:first])
    assert all(o.state == "accepted" and o.heading_deg is not None
               and math.isfinite(o.heading_deg) for o in sink.outs[first:])
    threaded.shutdown()


def test_headings_do_not_wait_for_a_stalled_estimator() -> None:
    drive = simulate.make_drive("level", 200, 4)
    svc, sink = _service()
    svc.vehicle("o")
    t = svc.start_estimator_thread()
    entered, release = _block_first_update(svc.vehicles["o"].estimator)
    _feed(svc, drive, 0, 1)
    t.flush()  # (Service.run flushes whenever it runs out of frames)
    assert entered.wait(10.0)
    _feed(svc, drive, 1, 50)  # the estimator is stuck in the first update meanwhile
    assert len(sink.outs) == 50 and t.pending == 50  # 1 in progress + 49 waiting
    release.set()
    assert t.wait_idle(10.0)
    assert svc.vehicles["o"].estimator.n_arrived == 50
    svc.shutdown()


def test_full_backlog_is_counted_and_the_headings_still_go_out() -> None:
    drive = simulate.make_drive("level", 200, 4)
    svc, sink = _service(backlog=5)
    svc.vehicle("o")
    t = svc.start_estimator_thread()
    entered, release = _block_first_update(svc.vehicles["o"].estimator)
    _feed(svc, drive, 0, 1)
    t.flush()
    assert entered.wait(10.0)
    _feed(svc, drive, 1, 20)
    st = svc.status()
    assert len(sink.outs) == 20
    # the one in progress and 4 more make the backlog of 5; 15 are counted behind
    assert st["estimator_behind"] == 15 and st["estimator_pending"] == 5
    release.set()
    assert t.wait_idle(10.0)
    assert svc.vehicles["o"].estimator.n_arrived == 5 and t.pending == 0
    svc.shutdown()


def test_samples_go_over_in_batches() -> None:
    """The thread is woken once per BATCH samples, not per sample."""
    from magsphere.estimator_thread import BATCH

    t = EstimatorThread(backlog=10_000)

    class Count:
        n = 0
        calibration = state = None

        def update(self, field, accel=None):
            Count.n += 1

    e = t.wrap(Count())
    for _ in range(BATCH - 1):
        e.update((1.0, 2.0, 3.0))
    assert t._q.qsize() == 0 and t.pending == BATCH - 1  # nothing handed over yet
    e.update((1.0, 2.0, 3.0))
    assert t._q.qsize() == 1  # one batch
    t.start()
    e.update((1.0, 2.0, 3.0))
    assert t.wait_idle(10.0) and Count.n == BATCH + 1
    t.stop()


def test_an_update_that_raises_is_counted_and_the_thread_goes_on() -> None:
    t = EstimatorThread(backlog=100)
    t.start()

    class Boom:
        n = 0
        calibration = state = None

        def update(self, field, accel=None):
            Boom.n += 1
            if Boom.n == 2:
                raise RuntimeError("bug")

    b = t.wrap(Boom())
    for _ in range(5):
        assert b.update((1.0, 2.0, 3.0))
    assert t.wait_idle(10.0)
    assert Boom.n == 5 and t.errors == 1 and t.done == 5 and t.pending == 0
    t.stop()
    assert not t.running


def test_shutdown_estimates_what_is_still_queued() -> None:
    drive = simulate.make_drive("level", 300, 4)
    svc, _ = _service()
    svc.vehicle("o")
    svc.start_estimator_thread()
    _feed(svc, drive)
    svc.shutdown()
    assert svc.vehicles["o"].estimator.n_arrived == 300
    assert not svc.estimator_thread.running


@pytest.mark.parametrize("value", [0, -5])
def test_impossible_backlog_is_refused(value) -> None:
    with pytest.raises(ConfigError, match="service.estimator_backlog"):
        ServiceSection(estimator_backlog=value)
