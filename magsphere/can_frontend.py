"""The service over CAN: DBC frames in (python-can + cantools), heading frames out."""

from __future__ import annotations

import logging

from magsphere.online.types import AccelSample, Calibration, GyroSample, HeadingOutput, MagSample
from magsphere.service import Frame, Service
from magsphere.service_config import ServiceConfig
from magsphere.transport.can_io import DEFAULT_DBC_PATH, CanLink, CanSettings, FrameError

log = logging.getLogger(__name__)


def can_settings(cfg: ServiceConfig) -> CanSettings:
    c = cfg.can
    return CanSettings(
        interface=c.interface, channel=c.channel, bitrate=c.bitrate or None,
        dbc_path=c.dbc or DEFAULT_DBC_PATH, heading_rate_hz=c.heading_rate_hz,
        reconnect_delay_s=c.reconnect_delay_s,
    )


class CanFrontend:
    """Feeds a :class:`Service` from a CAN bus and sends heading frames back (a Sink).

    CAN has no vehicle id on the wire: the bus belongs to ``service.vehicle``.
    """

    def __init__(self, service: Service, cfg: ServiceConfig, link: CanLink | None = None) -> None:
        if cfg.service.vehicle == "*":
            raise ValueError("service.vehicle: a CAN bus serves one vehicle; '*' (fleet) "
                             "needs Zenoh")
        self.service = service
        self._clock_ns = service.clock_ns  # arrival stamps on the service's clock
        self.vehicle = cfg.service.vehicle
        self.link = link if link is not None else CanLink(can_settings(cfg))

    def start(self) -> None:
        self.link.start(self._on_sample, self._on_bad)
        log.info("CAN bus %s %s: receiving", self.link.settings.interface,
                 self.link.settings.channel)

    def _on_sample(self, sample: MagSample | AccelSample | GyroSample) -> None:
        kind = ("mag" if isinstance(sample, MagSample) else
                "accel" if isinstance(sample, AccelSample) else "gyro")
        self.service.submit(Frame(kind, self.vehicle, sample, None, self._clock_ns()))

    def _on_bad(self, err: FrameError, msg) -> None:
        # counted by the code the codec set: bad_can_frame:wrong_dlc, ...
        self.service.drop("bad_can_frame:" + err.reason.code, str(err))

    # ------------------------------------------------------------------ sink
    def heading(self, vehicle: str, out: HeadingOutput) -> None:
        self.link.publish(out)

    def calibration(self, vehicle: str, cal: Calibration) -> None:
        log.info("%s: calibration in force: %s model, heading uncertainty %s deg", vehicle,
                 cal.model.value, cal.heading_uncertainty_deg)

    def status(self, vehicle: str, status: dict) -> None:
        status.setdefault("can", self.link.counters)

    def close(self) -> None:
        self.link.close()
