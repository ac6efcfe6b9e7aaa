"""Configuration of ``magsphere run``: TOML tables -> frozen dataclasses.

Precedence: built-in defaults < the file given with ``--config`` < command-line
flags (``--vehicle``, ``--listen``, ``--connect``, ``--state-dir``, ``--encoding``,
``--field-strength``). Everything is validated at start; a problem raises
:class:`online.config.ConfigError` naming the table and key. ``configs/service.toml``
documents every option.
"""

from __future__ import annotations

import dataclasses
import datetime
import logging
import math
import os
import tomllib
import typing
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from magsphere import vehicle_id
from magsphere.online.config import ConfigError, EstimatorConfig
from magsphere.online.output_stage import OutputStageConfig
from magsphere.settings import estimator_config_from_table, unknown_key

log = logging.getLogger(__name__)

ENCODINGS = ("json", "binary")
#: Smallest service.queue_max_bytes: one frame of the largest payload decoded (wire.MAX_PAYLOAD).
QUEUE_MIN_BYTES = 64 * 1024
TRANSPORTS = ("zenoh", "can")


@dataclass(frozen=True)
class ServiceSection:
    """``[service]``: what the service is and where it keeps its state."""

    #: Vehicle id used in the keys; "*" serves a fleet (one estimator per vehicle).
    vehicle: str = "demo"
    #: "zenoh" or "can": where frames come from and go to.
    transport: str = "zenoh"
    #: Folder of the persisted calibration records (one file per vehicle).
    state_dir: str = "./state"
    #: Encoding of everything published: "json" or "binary".
    encoding: str = "json"
    #: Expected |field| after correction in ``units``; 0 = unknown (raw units).
    field_strength: float = 0.0
    #: Unit of field_strength (recorded in the calibration).
    units: str = "uT"
    #: "symmetric" or "seed" (the paper's K^-1).
    convention: str = "symmetric"
    #: Seconds between status messages (published and logged).
    status_period_s: float = 5.0
    #: Sensor-to-body (FRD) rotation/permutation applied to raw magnetometer values.
    mount: tuple[tuple[float, ...], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    #: Same for the accelerometer and gyro.
    imu_mount: tuple[tuple[float, ...], ...] = (
        (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)
    )
    #: An accelerometer sample older than this (s) before a magnetometer sample is
    #: not used for tilt compensation (the heading then says "level assumed").
    pair_max_gap_s: float = 0.2
    #: Bound of the queue between the transport threads and the estimator; when it
    #: is full the oldest frame is dropped (counted) and the newest kept.
    queue_size: int = 10_000
    #: Bound (bytes of payload) of the same queue: the oldest frames are dropped
    #: (``queue_full``) to keep the payloads queued under it. A payload larger than
    #: this or than the decoders' 64 KiB is dropped before it is queued
    #: (``bad_KIND_frame:too_large``). >= 65536.
    queue_max_bytes: int = 16 * 1024 * 1024
    #: Most vehicles one process serves in fleet mode (more are counted, dropped).
    max_vehicles: int = 1000
    #: Fleet: a vehicle with no frame for this long (s) is dropped at the next status
    #: round (its calibration persisted; a later frame warm-starts it anew), counted
    #: ``vehicles_expired``. 0 = never.
    vehicle_idle_s: float = 300.0
    #: Fleet: when max_vehicles are served, a new vehicle takes the slot of the one
    #: idle longest if that one has had no frame for at least this long (s; counted
    #: ``vehicles_evicted``): junk ids cannot lock the real vehicles out. A vehicle
    #: sending frames more often than this is never evicted.
    vehicle_evict_idle_s: float = 1.0
    #: Fleet: most new vehicles admitted per second (a token bucket holding one
    #: second's worth: a fleet of up to that many joins at once); frames of further
    #: new ids are dropped in the transport callback, before the queue, counted
    #: ``new_vehicle_rate`` (their vehicle gets in as tokens come back). A pipeline
    #: costs about 1.3 ms to create here (500/s: 65 % of a core): a burst of new ids
    #: must not fill the queue and push the served vehicles' frames out of it.
    new_vehicles_per_s: float = 500.0
    #: Subscribe to the gyro stream and feed it to the output stage's attitude
    #: filter (an error-state Kalman filter, ``[output.stage.attitude]``).
    gyro_fusion: bool = False
    #: Longest wait (s) of a raw sample for the accelerometer sample of its time when
    #: the streams arrive out of order (Zenoh delivers each key on its own thread);
    #: 0 = never wait (the latest accelerometer sample already in is used).
    reorder_window_s: float = 0.25
    #: Python's thread switch interval (s, ``sys.setswitchinterval``) in the service
    #: process. The transport threads and the processing thread share the GIL; with
    #: Python's 5 ms default a frame can wait up to 5 ms for a busy thread to let go,
    #: which alone breaks a 2 ms latency budget under load. In [1e-5, 0.1].
    gil_switch_interval_s: float = 0.0005
    #: Run the estimators' updates (block folds 0.1-0.5 ms, candidate fits 1-3 ms) on
    #: their own thread, so a fit never delays a heading; each raw sample is answered
    #: with the calibration in force when it arrives. Off: inline (replay-exact).
    #: Always inline while a Rerun view ([viz]) reads the estimators.
    estimator_thread: bool = True
    #: Most raw samples waiting for the estimator thread; beyond it a sample is still
    #: answered but not used for estimation (counted: ``estimator_behind``). >= 1.
    estimator_backlog: int = 50_000

    def __post_init__(self) -> None:
        why = None if self.vehicle == "*" else vehicle_id.problem(self.vehicle)
        if why is not None:
            raise ConfigError(f"service.vehicle: not a usable vehicle id "
                              f"{vehicle_id.shown(self.vehicle)}: {why} ('*' serves a fleet)")
        _one_of("service.transport", self.transport, TRANSPORTS)
        _one_of("service.encoding", self.encoding, ENCODINGS)
        _one_of("service.convention", self.convention, ("symmetric", "seed"))
        if not (math.isfinite(self.field_strength) and self.field_strength >= 0):
            raise ConfigError(f"service.field_strength: must be >= 0, got {self.field_strength!r}")
        _positive("service.status_period_s", self.status_period_s)
        _positive("service.pair_max_gap_s", self.pair_max_gap_s)
        if not (math.isfinite(self.reorder_window_s) and 0 <= self.reorder_window_s <= 1.0):
            raise ConfigError(f"service.reorder_window_s: must be in [0, 1] s, got "
                              f"{self.reorder_window_s!r}")
        if not (math.isfinite(self.gil_switch_interval_s)
                and 1e-5 <= self.gil_switch_interval_s <= 0.1):
            raise ConfigError(f"service.gil_switch_interval_s: must be in [1e-05, 0.1] s, got "
                              f"{self.gil_switch_interval_s!r}")
        for name in ("queue_size", "max_vehicles", "estimator_backlog"):
            if getattr(self, name) < 1:
                raise ConfigError(f"service.{name}: must be >= 1, got {getattr(self, name)!r}")
        for name in ("vehicle_idle_s", "vehicle_evict_idle_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"service.{name}: must be >= 0 s, got {v!r}")
        _positive("service.new_vehicles_per_s", self.new_vehicles_per_s)
        if self.queue_max_bytes < QUEUE_MIN_BYTES:
            raise ConfigError(f"service.queue_max_bytes: must be >= {QUEUE_MIN_BYTES} (one "
                              f"largest frame), got {self.queue_max_bytes!r}")
        for name in ("mount", "imu_mount"):
            m = np.array(getattr(self, name), dtype=float)
            # entries of a rotation lie in [-1, 1]: checked first, so that a huge
            # entry is refused without overflowing the product (benchmarks.fuzz)
            if m.shape != (3, 3) or not np.all(np.abs(m) <= 1.0 + 1e-6) or not np.allclose(
                    m @ m.T, np.eye(3), atol=1e-6) or (
                abs(np.linalg.det(m) - 1.0) > 1e-6
            ):
                raise ConfigError(
                    f"service.{name}: must be a 3x3 rotation (orthonormal, det +1), got "
                    f"{getattr(self, name)!r}"
                )


@dataclass(frozen=True)
class LocationSection:
    """``[location]``: where the vehicle is, for the declination (true heading).

    Leave the table out to publish no true heading (it is never guessed).
    """

    latitude_deg: float = math.nan
    longitude_deg: float = math.nan
    altitude_m: float = 0.0
    #: "YYYY-MM-DD", or "today" (the date at start).
    date: str = "today"

    @property
    def configured(self) -> bool:
        return math.isfinite(self.latitude_deg) and math.isfinite(self.longitude_deg)

    def when(self) -> datetime.date:
        if self.date == "today":
            return datetime.datetime.now(datetime.UTC).date()
        try:
            return datetime.date.fromisoformat(self.date)
        except ValueError:
            raise ConfigError(f"location.date: not YYYY-MM-DD or 'today': {self.date!r}") from None

    def __post_init__(self) -> None:
        if self.configured:
            if not -90 <= self.latitude_deg <= 90:
                raise ConfigError(f"location.latitude_deg: out of range: {self.latitude_deg!r}")
            if not -180 <= self.longitude_deg <= 360:
                raise ConfigError(f"location.longitude_deg: out of range: {self.longitude_deg!r}")
            self.when()


@dataclass(frozen=True)
class KeysSection:
    """``[zenoh.keys]``: key templates; ``{vehicle}`` is replaced by the vehicle id."""

    raw: str = "vehicle/{vehicle}/mag/raw"
    accel: str = "vehicle/{vehicle}/imu/accel"
    gyro: str = "vehicle/{vehicle}/imu/gyro"
    heading: str = "vehicle/{vehicle}/heading"
    compensated: str = "vehicle/{vehicle}/mag/compensated"
    calibration: str = "vehicle/{vehicle}/mag/calibration"
    status: str = "vehicle/{vehicle}/mag/status"
    alive: str = "vehicle/{vehicle}/alive/magsphere"
    #: queryable: an operator's answer to a held calibration move ([persistence])
    confirm: str = "vehicle/{vehicle}/mag/confirm"

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if "{vehicle}" not in v:
                raise ConfigError(f"zenoh.keys.{f.name}: must contain '{{vehicle}}', got {v!r}")


@dataclass(frozen=True)
class ZenohSection:
    """``[zenoh]``: the session. Multicast scouting is always off."""

    #: "peer" (embedded, listening) or "client" (to a router).
    mode: str = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    #: Zenoh's own JSON5 config (TLS, access control, user/password), passed through.
    config_file: str = ""
    #: Client mode: how long to try the router at start (ms).
    connect_timeout_ms: int = 2000
    #: Listening on a non-loopback address needs authentication in config_file
    #: (user/password or mutual TLS); true starts without it all the same.
    allow_unauthenticated_remote: bool = False
    #: Subscribe to the accelerometer stream (the gyro stream is subscribed to
    #: when service.gyro_fusion is true).
    accel: bool = True
    keys: KeysSection = field(default_factory=KeysSection)

    def __post_init__(self) -> None:
        _one_of("zenoh.mode", self.mode, ("peer", "client"))
        if self.mode == "client" and not self.connect:
            raise ConfigError("zenoh.connect: client mode needs at least one router endpoint")


@dataclass(frozen=True)
class CanSection:
    """``[can]``: the bus (socketcan on a vehicle, virtual in tests)."""

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 0
    #: DBC describing the frames; empty = the shipped configs/magsphere.dbc.
    dbc: str = ""
    #: Heading frames sent back on the bus per second (0 = one per raw sample).
    heading_rate_hz: float = 10.0
    reconnect_delay_s: float = 1.0

    def __post_init__(self) -> None:
        if self.interface == "udp_multicast":
            raise ConfigError("can.interface: udp_multicast is not supported (multicast)")
        if not (math.isfinite(self.heading_rate_hz) and self.heading_rate_hz >= 0):
            raise ConfigError(f"can.heading_rate_hz: must be >= 0, got {self.heading_rate_hz!r}")
        _positive("can.reconnect_delay_s", self.reconnect_delay_s)


@dataclass(frozen=True)
class ChecksSection:
    """``[checks]``: per-vehicle checks of the raw samples (magsphere/vehicle.py).

    A sample a check refuses is counted (``dropped`` of the status by reason, and
    ``faults`` of the vehicle) and skipped: not folded into the estimator, no
    heading published for it. See docs/reliability.md.
    """

    #: A magnetometer that repeats exactly the same three values for this long (s of
    #: sample time) is stuck; its samples are skipped ("mag_stuck") until the value
    #: changes. 0 = no check.
    stuck_s: float = 0.5
    #: Full-scale range of the magnetometer (raw units): a sample with any axis at or
    #: beyond +-mag_range is saturated ("mag_saturated"). 0 = unknown, no check.
    mag_range: float = 0.0
    #: A raw sample whose |field| is more than this many times the typical |field| of
    #: the vehicle's recent raw samples is skipped ("mag_implausible"). In (1, 1e100].
    max_norm_ratio: float = 4.0
    #: A raw sample up to this much older (s) than the newest one used is skipped
    #: ("mag_time_backwards"; the same t and seq as the previous one: "mag_duplicate");
    #: a larger step back is a clock reset of the sensor ("mag_clock_resets"), and
    #: the sample is used. > 0.
    clock_reset_s: float = 2.0
    #: A step forward in sample time longer than this (s) is counted as a gap
    #: ("mag_gaps"); the sample is used. > 0.
    gap_s: float = 5.0
    #: A sample (raw, accelerometer or gyro, as it arrives) more than this many mean
    #: intervals of its stream ahead of the stream's newest sample is held until the
    #: stream's next sample: if that one is older, the held one was stamped in the
    #: future and is dropped ("mag_time_future", "accel_time_future",
    #: "gyro_time_future"), else it is used (a real gap). One future-stamped frame
    #: then never blocks the genuine samples after it (magsphere/ahead_guard.py).
    #: 0 = no guard; else > 1.
    future_jump_periods: float = 3.0
    #: Longest wait (s, arrival time) of such a held sample for the next sample of
    #: its stream; it is then used. In (0, 10].
    future_hold_s: float = 0.5
    #: Relative tolerance of |corrected field| around the calibration's field strength:
    #: outside [1 - tol, 1 + tol] the field is disturbed and the heading of that sample
    #: is published as null ("heading_withheld_field"; the sample still goes to the
    #: estimator, which gates it itself; the output says disturbed). Not applied to
    #: a sample the output stage's gyro-aided filter answers (it coasts through).
    #: 0 = no check.
    field_tolerance: float = 0.15
    #: Sensor id of the vehicle's magnetometer; raw samples with another id are
    #: skipped ("mag_wrong_sensor"). -1 = the id of the vehicle's first raw sample.
    sensor_id: int = -1
    #: The same for the accelerometer and gyro ("accel_wrong_sensor",
    #: "gyro_wrong_sensor"). -1 = the id of the first sample of each stream.
    imu_sensor_id: int = -1
    #: Two sources on one raw key: a raw sample whose seq does not follow the one
    #: before (not greater, and not the same t and seq: a duplicate), or whose t
    #: steps back by less than clock_reset_s, is an interleaving event; this many
    #: events among the last two_sources_window raw samples flag two publishers
    #: ("mag_two_sources" counts the events). One sensor gives at most one per seq
    #: wrap (CAN: 256 samples) or restart. 0 = no check.
    two_sources_events: int = 3
    #: Raw samples (a count) the interleaving events are counted over. >= 1.
    two_sources_window: int = 100
    #: While two sources are flagged, no raw sample is folded into the estimator
    #: (the calibration in force is kept; headings are still published and the
    #: status says "two_sources": true), so an interleaved second publisher cannot
    #: move the calibration. false: only counted.
    two_sources_freeze: bool = True

    def __post_init__(self) -> None:
        for name in ("stuck_s", "mag_range", "field_tolerance"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"checks.{name}: must be >= 0, got {v!r}")
        if not (math.isfinite(self.max_norm_ratio) and 1 < self.max_norm_ratio <= 1e100):
            raise ConfigError(f"checks.max_norm_ratio: must be in (1, 1e100], got "
                              f"{self.max_norm_ratio!r}")
        _positive("checks.clock_reset_s", self.clock_reset_s)
        _positive("checks.gap_s", self.gap_s)
        if not (math.isfinite(self.future_jump_periods) and (
                self.future_jump_periods == 0 or self.future_jump_periods > 1)):
            raise ConfigError(f"checks.future_jump_periods: must be 0 (no guard) or > 1, "
                              f"got {self.future_jump_periods!r}")
        if not (math.isfinite(self.future_hold_s) and 0 < self.future_hold_s <= 10):
            raise ConfigError(f"checks.future_hold_s: must be in (0, 10] s, got "
                              f"{self.future_hold_s!r}")
        for name in ("sensor_id", "imu_sensor_id"):
            v = getattr(self, name)
            if not -1 <= v <= 65535:
                raise ConfigError(f"checks.{name}: must be -1 or in [0, 65535], got {v!r}")
        if self.two_sources_events < 0:
            raise ConfigError(f"checks.two_sources_events: must be >= 0, got "
                              f"{self.two_sources_events!r}")
        if not 1 <= self.two_sources_window <= 100_000:
            raise ConfigError(f"checks.two_sources_window: must be in [1, 100000], got "
                              f"{self.two_sources_window!r}")


@dataclass(frozen=True)
class PersistenceSection:
    """``[persistence]``: what may be written to the state folder without an operator.

    A calibration whose heading change against the persisted one (the worst level
    heading, at the estimator's reference inclination; magsphere/confirmation.py)
    exceeds ``confirm_move_above_deg`` is held for an operator's confirmation (the
    Zenoh query ``vehicle/ID/mag/confirm?action=accept|reject``, docs/service.md):
    not persisted, and not put in force unless ``unconfirmed_in_force``.
    """

    #: Heading change (deg, worst level heading) above which a new calibration
    #: needs an operator's confirmation before it is persisted. Successive
    #: acceptances of one vehicle move the heading by well under 1 deg; a new
    #: payload or a poisoned stream by tens. 0 = never ask. In [0, 180].
    confirm_move_above_deg: float = 5.0
    #: A held calibration is put in force (headings computed with it, flagged in
    #: the status) instead of keeping the persisted one until it is confirmed.
    unconfirmed_in_force: bool = False
    #: A persisted calibration resting on fewer samples than this (its
    #: ``quality.samples``; 3000 = 60 s at 50 Hz) is young: a new one with twice its
    #: samples replaces it without asking whatever it moves (a cold start's first
    #: fit is often degrees off). From this many on, every larger move is held.
    #: 0 = never young. >= 0.
    confirm_after_samples: int = 3000
    #: The threshold grows by this many times the combined 1-sigma heading
    #: uncertainty (deg) of the persisted and the new calibration: a move their own
    #: uncertainty explains is a refinement (the worst heading of a sinusoidal
    #: error is about 1.4 times its RMS; 4 is about 3 sigma of it). A poisoner's
    #: move against a well-informed calibration (sigma 0.02 deg) meets the threshold
    #: almost as configured. >= 0.
    confirm_sigmas: float = 4.0

    def __post_init__(self) -> None:
        c = self.confirm_sigmas
        if not (isinstance(c, (int, float)) and math.isfinite(c) and 0 <= c <= 100):
            raise ConfigError(f"persistence.confirm_sigmas: must be in [0, 100], got {c!r}")
        if self.confirm_after_samples < 0:
            raise ConfigError(f"persistence.confirm_after_samples: must be >= 0, got "
                              f"{self.confirm_after_samples!r}")
        v = self.confirm_move_above_deg
        if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= 180):
            raise ConfigError(f"persistence.confirm_move_above_deg: must be in [0, 180] deg, "
                              f"got {v!r}")


@dataclass(frozen=True)
class VizSection:
    """``[viz]``: live Rerun view per vehicle (none by default).

    Servers bind 127.0.0.1 only.
    """

    #: Save to this .rrd file ("" = no file).
    save: str = ""
    #: Stream to a running viewer or recorder, e.g. rerun+http://127.0.0.1:9876/proxy.
    connect: str = ""
    #: Serve the recording over gRPC on this loopback port (0 = no).
    serve_grpc_port: int = 0
    #: Start a local viewer (needs a display).
    spawn: bool = False
    #: The ellipsoid and time series at most this often (Hz of sample time).
    ellipsoid_rate_hz: float = 5.0
    #: Every n-th sample's points are logged (outliers always).
    point_decimation: int = 10

    @property
    def enabled(self) -> bool:
        return bool(self.save or self.connect or self.serve_grpc_port or self.spawn)

    def settings(self):
        """The viz package's settings (imported only when the view is enabled)."""
        from magsphere.viz.settings import VizSettings

        return VizSettings(save=self.save or None, connect=self.connect or None,
                           serve_grpc_port=self.serve_grpc_port or None, spawn=self.spawn,
                           ellipsoid_rate_hz=self.ellipsoid_rate_hz,
                           point_decimation=self.point_decimation)

    def __post_init__(self) -> None:
        _positive("viz.ellipsoid_rate_hz", self.ellipsoid_rate_hz)
        if self.point_decimation < 1:
            raise ConfigError(f"viz.point_decimation: must be >= 1, got {self.point_decimation!r}")
        if not 0 <= self.serve_grpc_port < 65536:
            raise ConfigError(f"viz.serve_grpc_port: not a port: {self.serve_grpc_port!r}")
        if self.connect and not self.connect.startswith(("rerun+http://", "rerun+https://",
                                                         "rerun://")):
            raise ConfigError(f"viz.connect: not a Rerun URL: {self.connect!r}")


@dataclass(frozen=True)
class FleetSection:
    """``[fleet]``: several ``--vehicle '*'`` instances sharing the vehicles (docs/service.md).

    With ``shard = true`` each instance declares a liveliness token
    ``<instances_key>/<instance id>``, watches the others' and serves the vehicles
    that rendezvous hashing gives it over the live set; it keeps every other
    vehicle's latest accepted calibration record in its state folder, so it
    warm-starts the vehicles it takes over.
    """

    #: Share the vehicles with the other live instances (needs service.vehicle = "*").
    shard: bool = False
    #: This instance's id (one key chunk); "" = host name, process id and a random suffix.
    instance_id: str = ""
    #: Key prefix of the instances' liveliness tokens; instances with the same prefix
    #: share one fleet.
    instances_key: str = "magsphere/instances"
    #: Key prefix where each instance answers gets with the calibration records it
    #: holds (``<records_key>/<vehicle>``); a joining instance fetches them at start.
    records_key: str = "magsphere/fleet/records"
    #: How long (s) an instance goes on serving a vehicle after another live instance
    #: took it over (the new owner settles meanwhile); both serve it in that time.
    handover_window_s: float = 1.0
    #: How long (s) a starting instance waits for the live set and the records of the
    #: others before it serves.
    join_timeout_s: float = 2.0
    #: Key prefix of a Zenoh router storage that holds the records besides the
    #: instances' state folders ("" = none; docs/service.md, "Router storage"):
    #: each instance puts the records of the vehicles it serves on
    #: ``<storage_key>/<vehicle>`` and a joining instance gets ``<storage_key>/*``
    #: first, so the records outlive every instance (a whole fleet restarted on
    #: empty state folders starts warm). The storage's key_expr must cover
    #: ``<storage_key>/**``.
    storage_key: str = ""

    def __post_init__(self) -> None:
        if self.instance_id and any(c in self.instance_id for c in "/*$?# "):
            raise ConfigError(f"fleet.instance_id: not a usable key chunk: {self.instance_id!r}")
        names = ("instances_key", "records_key") + (("storage_key",) if self.storage_key else ())
        for name in names:
            v = getattr(self, name)
            if not v or v.startswith("/") or v.endswith("/") or any(c in v for c in "*$?# "):
                raise ConfigError(f"fleet.{name}: not a usable key prefix: {v!r}")
        if not (math.isfinite(self.handover_window_s) and 0 <= self.handover_window_s <= 60):
            raise ConfigError(f"fleet.handover_window_s: must be in [0, 60] s, got "
                              f"{self.handover_window_s!r}")
        if not (math.isfinite(self.join_timeout_s) and 0 < self.join_timeout_s <= 60):
            raise ConfigError(f"fleet.join_timeout_s: must be in (0, 60] s, got "
                              f"{self.join_timeout_s!r}")


@dataclass(frozen=True)
class Ros2Section:
    """``[ros2]``: the service as a ROS 2 node on rmw_zenoh's wire protocol (docs/ros2.md).

    The node's Zenoh session is the one ``[zenoh]`` describes (rmw_zenoh's default
    topology: ``mode = "peer"``, ``connect = ["tcp/127.0.0.1:7447"]``, the router of
    the ROS 2 graph); multicast scouting and gossip stay off. Topics relative to
    ``namespace`` unless they start with "/".
    """

    #: Be a ROS 2 node (``magsphere run --ros2``): ROS 2 topics in and out instead
    #: of the native ``vehicle/ID/...`` keys.
    enabled: bool = False
    #: ROS_DOMAIN_ID: the first chunk of every key, in [0, 232].
    domain_id: int = 0
    #: Node namespace ("" = the root namespace "/").
    namespace: str = ""
    node_name: str = "magsphere"
    #: In: sensor_msgs/msg/MagneticField, raw field in tesla, body FLU.
    mag_topic: str = "imu/mag"
    #: In: sensor_msgs/msg/Imu (linear_acceleration m/s^2 and angular_velocity rad/s,
    #: body FLU; orientation ignored).
    imu_topic: str = "imu/data_raw"
    #: Out: sensor_msgs/msg/MagneticField, compensated field in tesla with covariance.
    calibrated_topic: str = "imu/mag_calibrated"
    #: Out: sensor_msgs/msg/Imu carrying only the heading as an ENU yaw quaternion
    #: and its variance (angular velocity and acceleration marked absent).
    heading_topic: str = "imu/heading"
    #: Out: diagnostic_msgs/msg/DiagnosticArray, once per service.status_period_s.
    diagnostics_topic: str = "/diagnostics"
    #: header.frame_id of the outputs ("" = the frame_id of the raw message answered).
    frame_id: str = ""
    #: QoS of the subscriptions (in the liveliness tokens; Zenoh delivers either way):
    #: "best_effort" like the sensor-data profile, or "reliable"; keep-last depth.
    input_reliability: str = "best_effort"
    input_depth: int = 5
    #: QoS of the publishers: "reliable" (Zenoh reliable, congestion drop) or
    #: "best_effort"; keep-last depth.
    output_reliability: str = "reliable"
    output_depth: int = 10

    def __post_init__(self) -> None:
        from magsphere.transport import ros2

        if not 0 <= self.domain_id <= 232:
            raise ConfigError(f"ros2.domain_id: must be in [0, 232], got {self.domain_id!r}")
        try:
            ros2.normalize_namespace(self.namespace)
            ros2.check_node_name(self.node_name)
            for name in ("mag_topic", "imu_topic", "calibrated_topic", "heading_topic",
                         "diagnostics_topic"):
                try:
                    ros2.resolve_topic(self.namespace, getattr(self, name))
                except ros2.Ros2Error as exc:
                    raise ros2.Ros2Error(f"{name}: {exc}") from None
            ros2.qos_from_names(self.input_reliability, self.input_depth)
            ros2.qos_from_names(self.output_reliability, self.output_depth)
        except ros2.Ros2Error as exc:
            raise ConfigError(f"ros2: {exc}") from None
        if self.frame_id and any(c in self.frame_id for c in " \t\n"):
            raise ConfigError(f"ros2.frame_id: no white space, got {self.frame_id!r}")

    def topic(self, name: str) -> str:
        """Fully qualified name of one of the *_topic settings."""
        from magsphere.transport import ros2

        return ros2.resolve_topic(self.namespace, getattr(self, name))


@dataclass(frozen=True)
class OutputSection:
    """``[output]``: what every published heading carries (``online.output_stage``)."""

    #: Per-sample output: every heading carries its own 1-sigma ``uncertainty_deg``,
    #: the ``disturbed`` flag and the field covariance, from the output stage (with
    #: service.gyro_fusion, its gyro-aided attitude filter). false: the calibration's
    #: constant sigma, no flag and no gyro filter (cheaper, not honest off level).
    per_sample: bool = True
    #: 1-sigma heading error, deg, taken for a calibration whose record carries no
    #: fit spread (older records, a foreign record): an isotropic field error of
    #: F sin(sigma) per axis (``online.spread_record``), never a calibration taken
    #: as exact. The record's own heading_uncertainty_deg is used when larger. > 0.
    fallback_calibration_sigma_deg: float = 1.0
    #: The stage's thresholds and noise figures (``[output.stage]``, with its
    #: ``[output.stage.attitude]``).
    stage: OutputStageConfig = field(default_factory=OutputStageConfig)

    def __post_init__(self) -> None:
        _positive("output.fallback_calibration_sigma_deg", self.fallback_calibration_sigma_deg)
        if self.fallback_calibration_sigma_deg >= 90.0:
            raise ConfigError(f"output.fallback_calibration_sigma_deg: must be < 90 deg, got "
                              f"{self.fallback_calibration_sigma_deg!r}")


#: Keys of the former ``[gyro]`` table (the heading filter the output stage's
#: attitude filter replaced) that have an equivalent: (table path, key) under
#: [output.stage]. The others have none and are ignored with a warning.
_GYRO_KEYS_MAPPED = {
    "bias_walk_rad_s": (("stage", "attitude"), "gyro_bias_walk_rad_s_rt_s"),
    "initial_bias_sigma_rad_s": (("stage", "attitude"), "initial_bias_sigma_rad_s"),
    "gate_sigmas": (("stage",), "innovation_gate_sigmas"),
}
_GYRO_KEYS_DROPPED = {
    "gyro_noise_rad_s": "output.stage.attitude.gyro_noise_rad_s_rt_hz (a density: "
                        "the per-sample sigma divided by sqrt(sample rate))",
    "heading_noise_deg": "the per-sample sigma (from the fit's residuals)",
    "max_rejections": "output.stage.max_coast_s (s)",
}


def _gyro_table_into_output(gyro: Any, output: Any, source: str) -> dict[str, Any]:
    """The former ``[gyro]`` table's keys moved into the ``[output]`` table (CHANGELOG).

    A key given under [output.stage] wins over its old name."""
    if not isinstance(gyro, dict):
        raise ConfigError(f"{source}: gyro: must be a table, got {type(gyro).__name__}")
    if output is None:
        output = {}
    if not isinstance(output, dict):
        return output  # refused with its own message by _from_table
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in output.items()}
    names = list(_GYRO_KEYS_MAPPED) + list(_GYRO_KEYS_DROPPED)
    for key, value in gyro.items():
        if key in _GYRO_KEYS_DROPPED:
            log.warning("%s: [gyro] %s is no longer used (the output stage replaced the "
                        "heading filter); see %s", source, key, _GYRO_KEYS_DROPPED[key])
            continue
        if key not in _GYRO_KEYS_MAPPED:
            raise unknown_key(f"{source}: gyro", key, names)
        path, new = _GYRO_KEYS_MAPPED[key]
        node = out
        for part in path:
            sub = node.get(part)
            if sub is None:
                sub = node[part] = {}
            elif isinstance(sub, dict):
                sub = node[part] = dict(sub)
            else:
                return out  # not a table: _from_table says so
            node = sub
        if new not in node:
            node[new] = value
            log.warning("%s: [gyro] %s is now [output.%s] %s", source, key,
                        ".".join(path), new)
    return out


@dataclass(frozen=True)
class ServiceConfig:
    """The whole configuration of ``magsphere run``."""

    service: ServiceSection = field(default_factory=ServiceSection)
    location: LocationSection = field(default_factory=LocationSection)
    zenoh: ZenohSection = field(default_factory=ZenohSection)
    can: CanSection = field(default_factory=CanSection)
    output: OutputSection = field(default_factory=lambda: OutputSection())
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    viz: VizSection = field(default_factory=VizSection)
    checks: ChecksSection = field(default_factory=ChecksSection)
    fleet: FleetSection = field(default_factory=FleetSection)
    ros2: Ros2Section = field(default_factory=Ros2Section)
    persistence: PersistenceSection = field(default_factory=PersistenceSection)

    def __post_init__(self) -> None:
        if self.fleet.shard and (self.service.vehicle != "*" or self.service.transport != "zenoh"
                                 or self.ros2.enabled):
            raise ConfigError("fleet.shard: sharding needs a Zenoh fleet: service.vehicle = "
                              f"\"*\" (--vehicle '*') and transport \"zenoh\", not ROS 2; got "
                              f"vehicle {self.service.vehicle!r}, transport "
                              f"{self.service.transport!r}, ros2 {self.ros2.enabled!r}")


def _one_of(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ConfigError(f"{name}: must be one of {', '.join(allowed)}; got {value!r}")


def _positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ConfigError(f"{name}: must be a positive number, got {value!r}")


def _coerce(where: str, hint: Any, value: Any) -> Any:
    """Check a TOML value against a dataclass field type (and convert lists)."""
    origin = typing.get_origin(hint)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        try:
            return float(value)
        except OverflowError:  # a 400-digit integer (found by benchmarks.fuzz)
            raise ConfigError(f"{where}: number out of range") from None
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        inner = typing.get_args(hint)[0]
        return tuple(_coerce(f"{where}[{i}]", inner, v) for i, v in enumerate(value))
    raise ConfigError(f"{where}: unsupported setting type {hint!r}")


def _from_table(cls: type, table: Any, where: str) -> Any:
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: must be a table, got {type(table).__name__}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in fields(cls)]
    values: dict[str, Any] = {}
    for key, value in table.items():
        if key not in names:
            raise unknown_key(where, key, names)
        h = hints[key]
        if dataclasses.is_dataclass(h):
            values[key] = _from_table(h, value, f"{where}.{key}")
        else:
            values[key] = _coerce(f"{where}.{key}", h, value)
    try:
        return cls(**values)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def config_from_document(doc: dict[str, Any], source: str = "config") -> ServiceConfig:
    """ServiceConfig from a parsed TOML document (unknown tables/keys refused)."""
    sections = {f.name: f for f in fields(ServiceConfig)}
    values: dict[str, Any] = {}
    if "gyro" in doc:  # the former heading filter's table (CHANGELOG: [gyro] -> [output])
        doc = dict(doc)
        doc["output"] = _gyro_table_into_output(doc.pop("gyro"), doc.get("output"), source)
    for name, table in doc.items():
        if name not in sections:
            raise unknown_key(source, name, sections, what="table")
        if name == "estimator":
            values[name] = estimator_config_from_table(table, f"{source}: [estimator]")
        else:
            cls = typing.get_type_hints(ServiceConfig)[name]
            values[name] = _from_table(cls, table, f"{source}: {name}")
    return ServiceConfig(**values)


def load_service_config(path: str | None) -> ServiceConfig:
    """Read a TOML file (None: all defaults)."""
    if path is None:
        return ServiceConfig()
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: settings file not found") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read settings file: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:  # tomllib decodes the bytes itself (found by fuzzing)
        raise ConfigError(f"{path}: not UTF-8 text: {exc.reason} at byte {exc.start}") from None
    except RecursionError:  # tomllib recurses per nested array (found by fuzzing)
        raise ConfigError(f"{path}: not valid TOML: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer of more than 4300 digits (found by fuzzing)
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return config_from_document(doc, os.fspath(path))


def apply_flags(
    cfg: ServiceConfig,
    *,
    vehicle: str | None = None,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    state_dir: str | None = None,
    encoding: str | None = None,
    field_strength: float | None = None,
    shard: bool | None = None,
    instance_id: str | None = None,
    ros2: bool | None = None,
    insecure_listen: bool | None = None,
) -> ServiceConfig:
    """Command-line flags over the file (only the flags given)."""
    svc, zen = cfg.service, cfg.zenoh
    svc_changes: dict[str, Any] = {}
    if vehicle is not None:
        svc_changes["vehicle"] = vehicle
    if state_dir is not None:
        svc_changes["state_dir"] = state_dir
    if encoding is not None:
        svc_changes["encoding"] = encoding
    if field_strength is not None:
        svc_changes["field_strength"] = float(field_strength)
    zen_changes: dict[str, Any] = {}
    if listen:
        zen_changes["listen"] = tuple(listen)
    if connect:
        zen_changes["connect"] = tuple(connect)
    if insecure_listen:
        zen_changes["allow_unauthenticated_remote"] = True
    fleet_changes: dict[str, Any] = {}
    if shard:
        fleet_changes["shard"] = True
    if instance_id is not None:
        fleet_changes["instance_id"] = instance_id
    try:
        fleet = dataclasses.replace(cfg.fleet, **fleet_changes) if fleet_changes else cfg.fleet
        return dataclasses.replace(
            cfg,
            service=dataclasses.replace(svc, **svc_changes) if svc_changes else svc,
            zenoh=dataclasses.replace(zen, **zen_changes) if zen_changes else zen,
            fleet=fleet,
            ros2=dataclasses.replace(cfg.ros2, enabled=True) if ros2 else cfg.ros2,
        )
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"command line: {exc}") from None
