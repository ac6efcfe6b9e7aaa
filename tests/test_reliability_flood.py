"""Flood: frames faster than the estimator takes them.

The queue between the transport threads and the processing loop is bounded
(``service.queue_size``): when it is full the OLDEST frame is dropped, counted as
``queue_full``, and the newest is kept. Deterministic: a pre-filled queue, and
``Service.run`` held up by a sink that blocks until the flood has been submitted.
"""

from __future__ import annotations

import threading

from magsphere.online.types import Calibration, HeadingOutput, MagSample
from testkit import wait_until

from magsphere import simulate
from magsphere.service import Frame, Service
from magsphere.service_config import ServiceConfig, ServiceSection, ZenohSection

F = 50.0


def _service(queue_size: int, sink) -> Service:
    cfg = ServiceConfig(service=ServiceSection(vehicle="f", state_dir="", field_strength=F,
                                               queue_size=queue_size, reorder_window_s=0.0),
                        zenoh=ZenohSection(accel=False))
    return Service(cfg, sinks=[sink])


def _mags(n: int) -> list[MagSample]:
    drive = simulate.make_drive("level", n, 3)
    return [simulate.samples_at(drive, i)[0] for i in range(n)]


class Sink:
    def __init__(self) -> None:
        self.seqs: list[int] = []

    def heading(self, vehicle: str, out: HeadingOutput) -> None:
        self.seqs.append(out.seq)

    def calibration(self, vehicle: str, cal: Calibration) -> None:
        pass

    def status(self, vehicle: str, status: dict) -> None:
        pass


def test_full_queue_drops_the_oldest_and_keeps_the_newest() -> None:
    sink = Sink()
    svc = _service(8, sink)
    for m in _mags(50):  # nobody takes frames meanwhile
        svc.submit(Frame("mag", "f", m))
    st = svc.status()
    assert st["received"] == 50 and st["queue_depth"] == 8
    assert st["dropped"] == {"queue_full": 42}
    while not svc.queue.empty():
        svc.process(svc.queue.get_nowait())
    assert sink.seqs == list(range(42, 50))  # the newest 8, in order


class BlockingSink(Sink):
    """Blocks in its first heading until released: a stalled estimator/sink."""

    def __init__(self) -> None:
        super().__init__()
        self.entered = threading.Event()
        self.release = threading.Event()

    def heading(self, vehicle: str, out: HeadingOutput) -> None:
        super().heading(vehicle, out)
        if len(self.seqs) == 1:
            self.entered.set()
            assert self.release.wait(30.0)


def test_flood_while_the_loop_is_stalled_keeps_the_newest() -> None:
    sink = BlockingSink()
    svc = _service(10, sink)
    mags = _mags(201)
    runner = threading.Thread(target=svc.run, name="service-run", daemon=True)
    runner.start()
    try:
        svc.submit(Frame("mag", "f", mags[0]))
        assert sink.entered.wait(30.0)  # the loop is now stuck in the sink
        flood = threading.Thread(  # a transport thread floods meanwhile
            target=lambda: [svc.submit(Frame("mag", "f", m)) for m in mags[1:]])
        flood.start()
        flood.join(30.0)
        assert not flood.is_alive()  # submit never blocks, whatever the backlog
        assert svc.status()["dropped"] == {"queue_full": 190}
    finally:
        sink.release.set()
        # stop once the loop has taken everything
        wait_until(lambda: svc.queue.empty() and len(sink.seqs) >= 11, 30.0)
        svc.stop_event.set()
        runner.join(30.0)
    assert not runner.is_alive()
    assert sink.seqs == [0] + list(range(191, 201))  # the one being used, then the newest 10
    st = svc.status()
    assert st["received"] == 201 and st["used"] == 11
    assert st["dropped_total"] == 190 and st["queue_depth"] == 0
