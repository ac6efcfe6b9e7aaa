"""The service as a ROS 2 node: sensor_msgs in, compensated field, heading and
diagnostics out, on rmw_zenoh's own key expressions (no bridge; docs/ros2.md).

In: ``sensor_msgs/msg/MagneticField`` (raw, tesla, FLU) and ``sensor_msgs/msg/Imu``
(specific force and body rates, FLU); the header stamp is the sample time and
the attachment's sequence number the sample's seq. Every vector is rotated to FRD
(``transport.ros2.frd_from_flu``) and the field scaled from tesla to
``service.units`` before the service sees it; the configured ``mount`` applies to
the FRD vector as for any transport.

Out, per raw sample answered: the compensated ``MagneticField`` (FLU, tesla, with
covariance) and the heading as a ``sensor_msgs/msg/Imu`` whose orientation is the
yaw about ENU up (REP 103), with the yaw variance from the sample's uncertainty,
roll and pitch marked not estimated and the angular velocity and acceleration
marked absent (REP 145: covariance element 0 = -1). Why an Imu: it is the standard
type that carries an orientation *with* covariance, so robot_localization fuses it
as it is (``imu0_config`` with yaw only) and rqt_plot / PlotJuggler plot it
(PlotJuggler shows the quaternion as roll/pitch/yaw); QuaternionStamped has no
covariance. The true heading is used when ``[location]`` gives the declination,
the magnetic one otherwise (the diagnostics say which). Once per status period a
``diagnostic_msgs/msg/DiagnosticArray`` on /diagnostics carries the calibration
state and the counters.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time

from magsphere.online.types import (
    AccelSample,
    Calibration,
    GyroSample,
    HeadingOutput,
    InvalidSample,
    MagSample,
)
from magsphere.service import Frame, Service
from magsphere.service_config import ServiceConfig, ZenohSection
from magsphere.transport import ros2
from magsphere.transport.ros2_node import Ros2Node
from magsphere.transport.zenoh_io import ZenohLink, ZenohSettings, key_for
from magsphere.zenoh_frontend import MATCHING_RECHECK_S, confirm_handler, zenoh_settings

log = logging.getLogger(__name__)

#: Where rmw_zenoh's router listens by default (docs/design.md of ros2/rmw_zenoh).
RMW_ZENOH_ROUTER = "tcp/127.0.0.1:7447"

#: Tesla -> the service's field unit (``service.units``); "raw" and other units are
#: taken as uT, the unit the default field strength is given in.
TESLA_TO_UNITS = {"T": 1.0, "mT": 1e3, "uT": 1e6, "nT": 1e9, "G": 1e4, "mG": 1e7}


#: Where the node listens when ``[zenoh] listen`` is left at its default (whose port
#: is the router's): loopback, a port the OS picks (rmw_zenoh: tcp/localhost:0).
#: Other peers learn it by gossip and connect to it directly.
EPHEMERAL_LISTEN = "tcp/127.0.0.1:0"


def ros2_zenoh_settings(cfg: ServiceConfig) -> ZenohSettings:
    """The node's session, as rmw_zenoh's: a peer with gossip scouting on (unicast,
    through the router: how peers find each other; multicast stays off). ``[zenoh]``
    listen/connect are used, except that a listen list left at its default becomes
    EPHEMERAL_LISTEN, and with no connect endpoint and no listen endpoint given the
    node connects to the router of rmw_zenoh's default topology, tcp/127.0.0.1:7447."""
    z = cfg.zenoh
    if z.mode != "peer":
        return dataclasses.replace(zenoh_settings(cfg), gossip=True)
    default_listen = tuple(z.listen) == tuple(ZenohSection().listen)
    listen = (EPHEMERAL_LISTEN,) if default_listen else tuple(z.listen)
    connect = tuple(z.connect) or ((RMW_ZENOH_ROUTER,) if default_listen else ())
    return ZenohSettings(mode="peer", listen=listen, connect=connect,
                         config_file=z.config_file or None, gossip=True)


def diagnostic_level(state: str | None) -> int:
    """DiagnosticStatus level of an estimator state: OK once accepted, WARN while
    collecting or converging, ERROR when rejected, STALE before any sample."""
    if state == "accepted":
        return ros2.LEVEL_OK
    if state in ("collecting", "converging"):
        return ros2.LEVEL_WARN
    if state == "rejected":
        return ros2.LEVEL_ERROR
    return ros2.LEVEL_STALE


class Ros2Frontend:
    """Feeds a :class:`Service` from ROS 2 topics and publishes its outputs (a Sink)."""

    def __init__(self, service: Service, cfg: ServiceConfig) -> None:
        if cfg.service.vehicle == "*":
            raise ValueError("service.vehicle: a ROS 2 node serves one vehicle (run one node "
                             "per namespace); '*' (fleet) needs the native Zenoh keys")
        self.service = service
        self.cfg = cfg
        self.r = cfg.ros2
        self.vehicle = cfg.service.vehicle
        self.link = ZenohLink(ros2_zenoh_settings(cfg))
        self.scale = TESLA_TO_UNITS.get(cfg.service.units, 1e6)
        self.node: Ros2Node | None = None
        self._frame_in = ""  # frame_id of the latest raw message
        self._sigma: float | None = None  # per-axis 1-sigma of the compensated field (units)
        self._cal_match = [False, 0.0]  # [anyone on the calibrated topic, next check]
        self._lock = threading.Lock()
        self.heading_reference = "true" if service.declination_deg is not None else "magnetic"

    # ------------------------------------------------------------------ start
    def start(self) -> None:
        r = self.r
        self.link.open()
        node = self.node = Ros2Node(self.link, r.domain_id, r.namespace, r.node_name)
        q_in = ros2.qos_from_names(r.input_reliability, r.input_depth)
        q_out = ros2.qos_from_names(r.output_reliability, r.output_depth)
        self.pub_calibrated = node.publisher(r.topic("calibrated_topic"), ros2.MAGNETIC_FIELD,
                                             q_out)
        self.pub_heading = node.publisher(r.topic("heading_topic"), ros2.IMU, q_out)
        self.pub_diagnostics = node.publisher(r.topic("diagnostics_topic"),
                                              ros2.DIAGNOSTIC_ARRAY, q_out)
        node.subscribe(r.topic("mag_topic"), ros2.MAGNETIC_FIELD, q_in, self._on_mag,
                       self._dropper("mag"))
        self._want_accel = self.cfg.zenoh.accel
        self._want_gyro = self.cfg.service.gyro_fusion
        if self._want_accel or self._want_gyro:
            node.subscribe(r.topic("imu_topic"), ros2.IMU, q_in, self._on_imu,
                           self._dropper("accel"))
        # the operator's confirmation of held calibration moves: the native key, on the
        # same Zenoh session (ROS 2 has no such service in this node)
        keys = self.cfg.zenoh.keys
        self.link.queryable(key_for(keys.confirm, self.vehicle),
                            confirm_handler(self.service, keys.confirm, self.vehicle))
        log.info("ROS 2 node %s (domain %d, zid %s): %s, %s in; %s, %s, %s out",
                 node.fully_qualified_name, r.domain_id, node.info.zid, r.topic("mag_topic"),
                 r.topic("imu_topic"), r.topic("calibrated_topic"), r.topic("heading_topic"),
                 r.topic("diagnostics_topic"))

    def _dropper(self, kind: str):
        drop = self.service.drop

        def on_drop(reason: ros2.DropReason, detail: str) -> None:
            drop(f"bad_{kind}_frame:{reason}", detail)

        return on_drop

    def _on_mag(self, key: str, payload: bytes, att: ros2.Attachment) -> None:
        arrived = time.monotonic_ns()
        try:
            msg = ros2.decode_magnetic_field(payload)
            s = self.scale
            f = ros2.frd_from_flu(msg.field_t)
            sample = MagSample(msg.stamp_s, att.sequence_number, (f[0] * s, f[1] * s, f[2] * s))
        except ros2.Ros2Error as exc:
            self.service.drop(f"bad_mag_frame:{exc.reason}", str(exc))
            return
        except InvalidSample as exc:
            self.service.drop("invalid_mag", str(exc))
            return
        self._frame_in = msg.frame_id
        self.service.submit(Frame("mag", self.vehicle, sample, None, arrived))

    def _on_imu(self, key: str, payload: bytes, att: ros2.Attachment) -> None:
        arrived = time.monotonic_ns()
        try:
            msg = ros2.decode_imu(payload)
        except ros2.Ros2Error as exc:
            self.service.drop(f"bad_accel_frame:{exc.reason}", str(exc))
            return
        seq = att.sequence_number
        try:  # REP 145: covariance element 0 = -1 means "this quantity is absent"
            if self._want_accel and msg.linear_acceleration_covariance[0] != -1.0:
                self.service.submit(Frame("accel", self.vehicle, AccelSample(
                    msg.stamp_s, seq, ros2.frd_from_flu(msg.linear_acceleration)), None, arrived))
            if self._want_gyro and msg.angular_velocity_covariance[0] != -1.0:
                self.service.submit(Frame("gyro", self.vehicle, GyroSample(
                    msg.stamp_s, seq, ros2.frd_from_flu(msg.angular_velocity)), None, arrived))
        except InvalidSample as exc:
            self.service.drop("invalid_accel", str(exc))

    # ------------------------------------------------------------------ sink
    def _calibrated_matching(self, now: float) -> bool:
        m = self._cal_match
        if now >= m[1]:
            m[0] = self.pub_calibrated.matching
            m[1] = now + MATCHING_RECHECK_S
        return m[0]

    def _field_covariance(self, out: HeadingOutput) -> tuple[float, ...]:
        """Row-major covariance (T^2, FLU) of the compensated field: the output's own
        per-sample one (``HeadingOutput.field_covariance``, FRD, units^2) when it has
        one, else isotropic from the calibration's fit error (|corrected|/F RMS times
        F per axis; ``output.per_sample`` off), else all zero (unknown)."""
        cov = out.field_covariance
        if cov is not None:
            c = ros2.covariance_flu_from_frd(cov) / self.scale**2
            return tuple(float(v) for v in c.reshape(-1))
        sigma = self._sigma
        if sigma is None:
            return (0.0,) * 9
        var = (sigma / self.scale) ** 2
        return (var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, var)

    def heading(self, vehicle: str, out: HeadingOutput) -> None:
        frame = self.r.frame_id or self._frame_in
        if out.field is not None and self._calibrated_matching(time.monotonic()):
            f = ros2.flu_from_frd(out.field)
            inv = 1.0 / self.scale
            self.pub_calibrated.put(ros2.encode_magnetic_field(ros2.MagneticFieldMsg(
                out.t_s, frame, (f[0] * inv, f[1] * inv, f[2] * inv),
                self._field_covariance(out))))
        hdg = out.true_heading_deg if out.true_heading_deg is not None else out.heading_deg
        if hdg is None:
            return  # no calibration yet: nothing to say (the diagnostics tell why)
        yaw = ros2.yaw_enu_from_heading(hdg)
        self.pub_heading.put(ros2.encode_imu(ros2.ImuMsg(
            out.t_s, frame, ros2.quaternion_from_yaw(yaw),
            ros2.heading_orientation_covariance(out.uncertainty_deg),
            (0.0, 0.0, 0.0), ros2.ABSENT_COVARIANCE, (0.0, 0.0, 0.0), ros2.ABSENT_COVARIANCE)))

    def calibration(self, vehicle: str, cal: Calibration) -> None:
        fe = cal.quality.fit_error
        self._sigma = fe * cal.field_strength if math.isfinite(fe) else None
        log.info("%s: calibration in force: %s model, heading uncertainty %s deg", vehicle,
                 cal.model.value, cal.heading_uncertainty_deg)

    def status(self, vehicle: str, status: dict) -> None:
        v = status.get("vehicle") or {}
        state = v.get("state")
        values = [("state", str(state)), ("reason", str(v.get("reason"))),
                  ("heading_reference", self.heading_reference),
                  ("received", str(status.get("received"))), ("used", str(status.get("used"))),
                  ("dropped_total", str(status.get("dropped_total")))]
        values += [(f"dropped.{k}", str(n)) for k, n in sorted(status.get("dropped", {}).items())]
        for k in ("latency_p50_ms", "latency_p99_ms", "rate_hz"):
            if status.get(k) is not None:
                values.append((k, f"{status[k]:.4g}"))
        if v.get("heading_uncertainty_deg") is not None:
            values.append(("heading_uncertainty_deg", f"{v['heading_uncertainty_deg']:.4g}"))
        name = f"{self.node.fully_qualified_name.lstrip('/')}: magnetometer calibration"
        st = ros2.DiagnosticStatus(diagnostic_level(state), name,
                                   str(v.get("message") or state or "no samples yet"),
                                   vehicle, tuple(values))
        self.pub_diagnostics.put(ros2.encode_diagnostic_array(time.time(), [st]))
        status.setdefault("ros2", {"node": self.node.fully_qualified_name,
                                   "zid": self.node.info.zid,
                                   **self.link.connections()})

    # ------------------------------------------------------------------ stop
    def close(self) -> None:
        if self.node is not None:
            self.node.close()
        self.link.close()

