"""Resources of the service (issue 16 items 11 and 12): the frame queue bounded in
bytes as well as frames, payloads too large refused before they are queued, and
``rate_hz`` a current rate. No network: frames are submitted as the transport
callbacks submit them, with a fake clock."""

from __future__ import annotations

from magsphere.online.types import MagSample
from magsphere.transport import wire

from magsphere.service import Frame, Service
from magsphere.service_config import ServiceConfig, ServiceSection, ZenohSection

F = 50.0


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _service(clock=None, **service) -> Service:
    kw = dict(vehicle="r", state_dir="", field_strength=F, reorder_window_s=0.0)
    kw.update(service)
    cfg = ServiceConfig(service=ServiceSection(**kw), zenoh=ZenohSection(accel=False))
    return Service(cfg, clock=clock) if clock is not None else Service(cfg)


def _mag_json(i: int) -> bytes:
    return wire.mag_to_json(MagSample(i * 0.01, i, (20.0, 5.0, -40.0), 0))


def test_queue_is_bounded_in_bytes_and_drops_the_oldest() -> None:
    svc = _service(queue_size=10_000, queue_max_bytes=1024 * 1024)
    big = b"x" * 60_000  # under the decoders' 64 KiB: a frame the old queue kept
    for _ in range(1000):  # 60 MB submitted while nobody takes frames
        svc.submit(Frame("mag", "r", big, wire.ENCODING_JSON))
    st = svc.status()
    assert st["queue_bytes"] <= 1024 * 1024
    assert st["queue_depth"] == 1024 * 1024 // 60_000 == 17
    assert st["dropped"] == {"queue_full": 1000 - 17}
    # the newest are kept, and a small frame still gets in (drops only the oldest)
    good = _mag_json(7)
    svc.submit(Frame("mag", "r", good, wire.ENCODING_JSON))
    items = []
    while not svc.queue.empty():
        items.append(svc.queue.get_nowait())
    assert items[-1].payload == good and svc.queue.nbytes == 0


def test_a_payload_too_large_is_dropped_before_it_is_queued() -> None:
    svc = _service()
    svc.submit(Frame("mag", "r", b"x" * (wire.MAX_PAYLOAD + 1), wire.ENCODING_JSON))
    svc.submit(Frame("accel", "r", "y" * (wire.MAX_PAYLOAD + 1), wire.ENCODING_JSON))
    assert svc.queue.qsize() == 0 and svc.queue.nbytes == 0
    st = svc.status()
    assert st["received"] == 2
    assert st["dropped"] == {"bad_mag_frame:too_large": 1, "bad_accel_frame:too_large": 1}
    svc.submit(Frame("mag", "r", b"x" * wire.MAX_PAYLOAD, wire.ENCODING_JSON))
    assert svc.queue.qsize() == 1  # at the limit: queued (the decoder refuses it later)


def test_rate_hz_is_the_current_rate_and_goes_to_0_when_the_stream_stops() -> None:
    clock = Clock()
    svc = _service(clock=clock, status_period_s=1.0)
    i = 0
    for _ in range(10):  # 10 s at 100 frames/s
        for _ in range(100):
            svc.submit(Frame("mag", "r", _mag_json(i), wire.ENCODING_JSON))
            svc.process(svc.queue.get_nowait())
            i += 1
            clock.t += 0.01
        svc.periodic()
    assert abs(svc.status()["rate_hz"] - 100.0) < 1.0
    for _ in range(2):  # the stream stops
        clock.t += 1.0
        svc.periodic()
    assert svc.status()["rate_hz"] == 0.0  # the lifetime average would say 83
    svc.submit(Frame("mag", "r", _mag_json(i), wire.ENCODING_JSON))
    clock.t += 1.0
    svc.periodic()
    assert svc.status()["rate_hz"] == 1.0
