"""CAN bus-off: the service keeps running, reopens the bus and counts the outage.

socketcan/vcan is not available here (no AF_CAN in this kernel), so the bus is
python-can's ``virtual`` interface behind a :class:`can.BusABC` wrapper that,
while the test holds the bus off, behaves as a SocketCAN controller does: one
error frame with CAN_ERR_BUSOFF, then every recv and send raise
``can.CanOperationError`` (ENETDOWN / ENOBUFS), and opening the bus again raises
``can.CanInitializationError`` until the bus is back. Frames sent on the bus
meanwhile are lost, as on a real bus for a node that is off it.
The Service and the CanFrontend run in this process (Service.run on a thread).
"""

from __future__ import annotations

import threading
import time
import uuid

import can
from magsphere.transport.can_io import CAN_ERR_BUSOFF, CanLink, CanSettings
from testkit import wait_until

from magsphere import simulate
from magsphere.can_frontend import CanFrontend
from magsphere.service import Service
from magsphere.service_config import CanSection, ServiceConfig, ServiceSection

F = 50.0


class BusController:
    """What the test controls: whether the bus is off, and the buses opened."""

    def __init__(self, channel: str) -> None:
        self.channel = channel
        self.off = threading.Event()
        self.opened: list[BusOffVirtualBus] = []
        self.open_refused = 0

    def factory(self, settings: CanSettings) -> can.BusABC:
        if self.off.is_set():
            self.open_refused += 1
            raise can.CanInitializationError("bus-off: the controller is not restarted yet")
        bus = BusOffVirtualBus(self.channel, self)
        self.opened.append(bus)
        return bus


class BusOffVirtualBus(can.BusABC):
    """The virtual bus, failing like a SocketCAN controller while ``ctl.off`` is set."""

    def __init__(self, channel: str, ctl: BusController) -> None:
        self._inner = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        self._ctl = ctl
        self._told = False
        self.channel_info = f"virtual {channel} with bus-off injection"
        super().__init__(channel=channel)

    def _recv_internal(self, timeout):
        if self._ctl.off.is_set():
            if not self._told:  # the kernel reports bus-off with one error frame
                self._told = True
                return can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True,
                                   data=bytes(8), timestamp=time.time()), False
            raise can.CanOperationError("Failed to receive: [Errno 100] Network is down",
                                        error_code=100)
        return self._inner.recv(timeout), False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._ctl.off.is_set():
            raise can.CanOperationError(
                "Failed to transmit: [Errno 105] No buffer space available", error_code=105)
        self._inner.send(msg, timeout)

    def shutdown(self) -> None:
        super().shutdown()
        self._inner.shutdown()



def test_bus_off_outage_is_survived_and_counted() -> None:
    channel = f"magsphere-busoff-{uuid.uuid4().hex}"
    cfg = ServiceConfig(
        service=ServiceSection(vehicle="bus1", transport="can", state_dir="",
                               field_strength=F, status_period_s=0.2),
        can=CanSection(interface="virtual", channel=channel, heading_rate_hz=0.0,
                       reconnect_delay_s=0.02))
    settings = CanSettings(interface="virtual", channel=channel, heading_rate_hz=0.0,
                           reconnect_delay_s=0.02, reconnect_max_delay_s=0.1,
                           recv_timeout_s=0.02)
    ctl = BusController(channel)
    link = CanLink(settings, bus_factory=ctl.factory)
    codec = link.codec
    heading_id = codec.message("heading").frame_id
    svc = Service(cfg)
    front = CanFrontend(svc, cfg, link=link)
    svc.sinks.append(front)
    published: list[dict] = []

    class StatusTap:
        def heading(self, vehicle, out) -> None:
            pass

        def calibration(self, vehicle, cal) -> None:
            pass

        def status(self, vehicle, status) -> None:
            published.append(status)

    svc.sinks.append(StatusTap())
    runner = threading.Thread(target=svc.run, name="service-run", daemon=True)
    tx = can.Bus(interface="virtual", channel=channel, ignore_config=True)  # the sensor
    rx = can.Bus(interface="virtual", channel=channel, ignore_config=True)  # a listener
    drive = simulate.make_drive("figure8+level", 3000, 6)
    counters: list[int] = []

    def send(seqs: range) -> None:
        for i in seqs:
            m, a, _ = simulate.samples_at(drive, i)
            tx.send(codec.encode_sample(a))
            tx.send(codec.encode_sample(m))

    def collect(n: int, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while len(counters) < n and time.monotonic() < deadline:
            msg = rx.recv(timeout=0.2)
            if msg is not None and msg.arbitration_id == heading_id:
                counters.append(int(codec.db.decode_message(msg.arbitration_id,
                                                            msg.data)["counter"]))

    try:
        front.start()
        runner.start()
        send(range(0, 1500))
        collect(1500, 30.0)
        assert counters == [i % 256 for i in range(1500)]
        received_before = svc.status()["received"]

        ctl.off.set()  # bus-off
        assert wait_until(lambda: link.counters["bus_errors"] >= 1 and ctl.open_refused >= 2, 10.0)
        send(range(1500, 1600))  # on the bus meanwhile: lost for this node
        time.sleep(0.2)
        assert not link.is_open and runner.is_alive()
        ctl.off.clear()  # the bus recovers
        assert wait_until(lambda: link.is_open, 10.0)
        send(range(1600, 3000))
        collect(1500 + 1400, 30.0)
        assert wait_until(lambda: any(s.get("can", {}).get("reconnects", 0) >= 1
                                      for s in published), 10.0)
        st = svc.status("bus1")
    finally:
        svc.stop_event.set()
        runner.join(30.0)
        front.close()
        tx.shutdown()
        rx.shutdown()
    assert not runner.is_alive()
    # every frame sent while the bus was up was answered, in order; the 100 of the
    # outage never reached this node
    assert counters == [i % 256 for i in list(range(1500)) + list(range(1600, 3000))]
    assert received_before == 2 * 1500
    c = link.counters
    assert c["bus_off_frames"] == 1
    assert c["bus_errors"] == 1 and c["reconnects"] == 1
    assert c["reconnect_failures"] == ctl.open_refused >= 2
    assert c["outage_s"] >= 0.2
    assert c["callback_errors"] == 0
    assert st["dropped"] == {"bad_can_frame:error_frame": 1}
    assert st["received"] == 2 * 2900 + 1
    assert st["vehicle"]["state"] == "accepted"
    # the published status carries the CAN counters, the outage included
    last_can = [s["can"] for s in published if "can" in s][-1]
    assert last_can["reconnects"] == 1 and last_can["outage_s"] >= 0.2
    assert len(ctl.opened) == 2 and ctl.opened[0]._inner is not ctl.opened[1]._inner
