"""Where an :class:`~viz.rerun_view.EstimatorView` sends its data (no rerun import here)."""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["VizSettings"]

_URL_SCHEMES = ("rerun+http://", "rerun+https://", "rerun://")


@dataclass(frozen=True, slots=True)
class VizSettings:
    """Sinks and rates of an :class:`~viz.rerun_view.EstimatorView`; no sink by default.

    save: path of an ``.rrd`` file to write (footer written on ``close()``).
    connect: URL of a running viewer or recorder, e.g.
        ``rerun+http://127.0.0.1:9876/proxy``.
    serve_grpc_port: serve the recording over gRPC on this port, bound to
        127.0.0.1 only (a viewer connects with ``rerun+http://127.0.0.1:PORT/proxy``).
    spawn: start a local viewer and stream to it (needs a display).
    ellipsoid_rate_hz: the ellipsoid, the arrows and the time series are logged at
        most at this rate of *sample* time (not wall time).
    point_decimation: every n-th sample's raw and corrected point, |m| and heading
        is logged (outliers always are).
    strict: raise on malformed data instead of warning (Rerun strict mode, for tests).
    """

    save: str | None = None
    connect: str | None = None
    serve_grpc_port: int | None = None
    spawn: bool = False
    ellipsoid_rate_hz: float = 5.0
    point_decimation: int = 10
    strict: bool = False

    def __post_init__(self) -> None:
        if not (isinstance(self.ellipsoid_rate_hz, int | float)
                and math.isfinite(self.ellipsoid_rate_hz) and self.ellipsoid_rate_hz > 0):
            raise ValueError(
                f"ellipsoid_rate_hz must be a positive number, got {self.ellipsoid_rate_hz!r}"
            )
        if (isinstance(self.point_decimation, bool) or not isinstance(self.point_decimation, int)
                or self.point_decimation < 1):
            raise ValueError(
                f"point_decimation must be an integer >= 1, got {self.point_decimation!r}"
            )
        port = self.serve_grpc_port
        if port is not None and (isinstance(port, bool) or not isinstance(port, int)
                                 or not 0 < port < 65536):
            raise ValueError(f"serve_grpc_port must be a port number 1..65535, got {port!r}")
        if self.connect is not None and not self.connect.startswith(_URL_SCHEMES):
            raise ValueError(
                f"connect must be a Rerun URL such as rerun+http://127.0.0.1:9876/proxy, "
                f"got {self.connect!r}"
            )
        if self.save is not None and not str(self.save):
            raise ValueError("save must be a file path")

    @property
    def enabled(self) -> bool:
        """True when at least one sink is chosen."""
        return bool(self.save or self.connect or self.serve_grpc_port or self.spawn)
