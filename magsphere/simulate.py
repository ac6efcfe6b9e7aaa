"""``magsphere simulate``: a simulated vehicle publishing raw frames.

Over Zenoh (default) it publishes raw magnetometer, accelerometer and, with
``--gyro``, gyro frames on the service's keys; with ``--watch`` it also
subscribes to the service's heading and prints the heading error against the
simulator's truth as the calibration converges. With ``--can-log FILE`` it
writes the same drive as DBC-encoded CAN frames to a log file (candump .log,
.asc, .blf, ... by suffix) that ``magsphere replay-can`` style tools and tests
read back.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from magsphere import sim
from magsphere.online.types import AccelSample, GyroSample, HeadingOutput, MagSample

FIELD_UT = 50.0
SCENARIOS = ("figure8+level", "tumble", "figure8", "level", "tumble+level")


@dataclass(frozen=True)
class Drive:
    """A simulated drive with truth and gyro rates (rad/s, body FRD)."""

    rec: sim.Recording
    gyro: np.ndarray


def body_rates(rec: sim.Recording) -> np.ndarray:
    """Body angular rates (N, 3) rad/s from the attitude truth (finite differences)."""
    rot = Rotation.from_euler(
        "ZYX", np.column_stack([rec.yaw_deg, rec.pitch_deg, rec.roll_deg]), degrees=True)
    if len(rec) < 2:
        return np.zeros((len(rec), 3))
    rates = (rot[:-1].inv() * rot[1:]).as_rotvec() * rec.rate_hz
    return np.vstack([rates, rates[-1:]])


def make_drive(scenario: str, samples: int, seed: int, rate_hz: float = 50.0,
               noise_rel: float = 0.005, max_angle_deg: float = 5.0) -> Drive:
    """The scenario's recording: a random (seeded) soft and hard iron distortion.

    ``max_angle_deg`` bounds the distortion's non-orthogonality and misalignment
    angles (see :meth:`magsphere.sim.Distortion.random`); 0 gives a
    distortion without rotation (per-axis scale factors and offsets only).
    """
    rng = np.random.default_rng(seed)
    dist = sim.Distortion.random(rng, FIELD_UT, scale_spread=0.2, max_angle_deg=max_angle_deg)
    kw = dict(distortion=dist, noise_rel=noise_rel, rate_hz=rate_hz)
    first = max(samples // 3, 1)
    parts = {
        "figure8+level": lambda: sim.concat(
            sim.figure8(first, rng, **kw),
            sim.level_drive(samples - first, rng, turns=max(1, (samples - first) // 600), **kw)),
        "tumble+level": lambda: sim.concat(
            sim.tumble(first, rng, **kw),
            sim.level_drive(samples - first, rng, turns=max(1, (samples - first) // 600), **kw)),
        "tumble": lambda: sim.tumble(samples, rng, **kw),
        "figure8": lambda: sim.figure8(samples, rng, **kw),
        "level": lambda: sim.level_drive(samples, rng, turns=max(1, samples // 600), **kw),
    }
    if scenario not in parts:
        raise ValueError(f"scenario must be one of {', '.join(SCENARIOS)}, got {scenario!r}")
    rec = parts[scenario]()
    if scenario in ("tumble", "tumble+level"):
        gyro = np.zeros((len(rec), 3))  # i.i.d. attitudes: no meaningful rate
    else:
        gyro = body_rates(rec)
    return Drive(rec, gyro)


def samples_at(drive: Drive, i: int, t0: float = 0.0) -> tuple[MagSample, AccelSample, GyroSample]:
    rec = drive.rec
    t = t0 + float(rec.t_s[i])
    return (MagSample(t, i, rec.raw[i]), AccelSample(t, i, rec.accel[i]),
            GyroSample(t, i, drive.gyro[i]))


class HeadingWatch:
    """Collects the service's headings and scores them against the truth."""

    def __init__(self, drive: Drive) -> None:
        self.truth = np.asarray(drive.rec.yaw_deg)
        self.err = np.full(len(drive.rec), np.nan)
        self.state = ["-"] * len(drive.rec)
        self.received = 0
        self.bad = 0
        self.lock = threading.Lock()

    def on_heading(self, out: HeadingOutput) -> None:
        with self.lock:
            self.received += 1
            if not 0 <= out.seq < len(self.err):
                self.bad += 1
                return
            self.state[out.seq] = out.state
            if out.heading_deg is not None:
                self.err[out.seq] = (out.heading_deg - self.truth[out.seq] + 180.0) % 360.0 - 180.0

    def summary(self, upto: int, window: int) -> tuple[str, float, float, float]:
        """(state, rms, offset, rms after offset) over the last ``window`` samples."""
        with self.lock:
            lo = max(0, upto - window)
            e = self.err[lo:upto]
            state = next((s for s in reversed(self.state[:upto]) if s != "-"), "-")
        e = e[np.isfinite(e)]
        if e.size == 0:
            return state, math.nan, math.nan, math.nan
        off = float(np.degrees(np.angle(np.mean(np.exp(1j * np.radians(e))))))
        rest = (e - off + 180.0) % 360.0 - 180.0
        return state, float(np.sqrt(np.mean(e**2))), off, float(np.sqrt(np.mean(rest**2)))


def _publish_zenoh(args: argparse.Namespace, drive: Drive, out=sys.stdout) -> int:
    from magsphere.service_config import KeysSection
    from magsphere.transport import wire
    from magsphere.transport.zenoh_io import ZenohLink, ZenohSettings, key_for

    keys = KeysSection()
    vehicles = [args.vehicle] if args.vehicles <= 1 else [
        f"{args.vehicle}-{k:04d}" for k in range(args.vehicles)]
    settings = ZenohSettings(mode="peer", listen=tuple(args.listen or ()),
                             connect=tuple(args.connect or ("tcp/127.0.0.1:7447",)))
    watch = HeadingWatch(drive)
    enc = args.encoding
    # As fast as possible (--speed 0) is a replay: nothing may be dropped, so puts
    # block under congestion. Paced like a sensor, stale frames are dropped instead.
    block = args.speed <= 0
    with ZenohLink(settings) as link:
        pubs = {}
        for v in vehicles:
            pubs[v] = {name: link.publisher(key_for(t, v), wire.encode_payload(
                MagSample(0.0, 0, (0.0, 0.0, 0.0)), enc)[1] if name == "mag" else
                wire.encode_payload(AccelSample(0.0, 0, (0.0, 0.0, 0.0)), enc)[1]
                if name == "accel" else
                wire.encode_payload(GyroSample(0.0, 0, (0.0, 0.0, 0.0)), enc)[1],
                reliable_block=block)
                for name, t in (("mag", keys.raw), ("accel", keys.accel), ("gyro", keys.gyro))}
        if args.watch:
            def on_heading(key, payload, encoding, attachment):
                try:
                    watch.on_heading(wire.decode_heading_payload(payload, encoding))
                except wire.WireError:
                    watch.bad += 1
            link.subscribe(key_for(keys.heading, vehicles[0]), on_heading)
        first = pubs[vehicles[0]]["mag"]
        if not first.wait_matching(args.wait_s):
            out.write(f"simulate: no subscriber on {first.key} after {args.wait_s:g} s "
                      "(is `magsphere run` up?)\n")
            return 3
        period = 0.0 if args.speed <= 0 else 1.0 / (drive.rec.rate_hz * args.speed)
        t_start = time.monotonic()
        every = max(1, int(round(drive.rec.rate_hz * 5)))  # a line per 5 s of drive
        if args.watch:
            out.write(f"{'samples':>7} {'t_s':>7} {'state':>10} {'err_rms_deg':>11} "
                      f"{'offset_deg':>10} {'err_after_offset':>16}\n")
        n = len(drive.rec)
        try:
            for i in range(n):
                m, a, g = samples_at(drive, i)
                for v in vehicles:
                    p = pubs[v]
                    p["accel"].put(wire.encode_payload(a, enc)[0])
                    if args.gyro:
                        p["gyro"].put(wire.encode_payload(g, enc)[0])
                    p["mag"].put(wire.encode_payload(m, enc)[0])
                if period:
                    delay = t_start + (i + 1) * period - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                if args.watch and (i + 1) % every == 0:
                    _line(out, watch, i + 1, drive)
        except KeyboardInterrupt:
            out.write("simulate: interrupted\n")
            return 130
        time.sleep(0.5)  # let the last headings arrive
        if args.watch:
            return _final(out, watch, n, drive)
    out.write(f"simulate: published {n} samples x {len(vehicles)} vehicle(s)\n")
    return 0


#: ROS time (s) of the simulated drive's first sample in ``--ros2`` (header stamps):
#: a plausible system time, so the stamps look like those of a live robot.
ROS2_EPOCH_S = 1_700_000_000.0


def _publish_ros2(args: argparse.Namespace, drive: Drive, out=sys.stdout) -> int:
    """The drive as a ROS 2 node ``magsphere_sim`` on rmw_zenoh's wire protocol:
    MagneticField (T) on imu/mag and Imu (specific force, and rates with --gyro) on
    imu/data_raw, body FLU (REP 103), header stamps ROS2_EPOCH_S + t."""
    from magsphere.ros2_frontend import EPHEMERAL_LISTEN, RMW_ZENOH_ROUTER
    from magsphere.service_config import Ros2Section
    from magsphere.transport import ros2
    from magsphere.transport.ros2_node import Ros2Node
    from magsphere.transport.zenoh_io import ZenohLink, ZenohSettings

    r = Ros2Section(namespace=args.namespace, domain_id=args.domain_id)
    listen = tuple(args.listen or (EPHEMERAL_LISTEN,))
    connect = tuple(args.connect or (() if args.listen else (RMW_ZENOH_ROUTER,)))
    qos = ros2.qos_from_names("best_effort", 5)  # what sensor drivers use
    watch = HeadingWatch(drive)
    rate = drive.rec.rate_hz
    with ZenohLink(ZenohSettings(mode="peer", listen=listen, connect=connect,
                                 gossip=True)) as link:
        node = Ros2Node(link, r.domain_id, r.namespace, "magsphere_sim")
        mag = node.publisher(r.topic("mag_topic"), ros2.MAGNETIC_FIELD, qos)
        imu = node.publisher(r.topic("imu_topic"), ros2.IMU, qos)
        if args.watch:
            def on_heading(key, payload, att):
                try:
                    m = ros2.decode_imu(payload)
                except ros2.Ros2Error:
                    watch.bad += 1
                    return
                i = int(round((m.stamp_s - ROS2_EPOCH_S) * rate))
                hdg = ros2.heading_from_yaw_enu(ros2.yaw_from_quaternion(m.orientation))
                watch.on_heading(HeadingOutput(m.stamp_s, i, hdg, None, None, "accepted", None,
                                               "uT"))

            node.subscribe(r.topic("heading_topic"), ros2.IMU, qos, on_heading,
                           lambda reason, detail: None)
        if not mag.wait_matching(args.wait_s):
            out.write(f"simulate: no subscriber on {mag.key} after {args.wait_s:g} s "
                      "(is `magsphere run --ros2` up?)\n")
            return 3
        period = 0.0 if args.speed <= 0 else 1.0 / (rate * args.speed)
        t_start = time.monotonic()
        absent = ros2.ABSENT_COVARIANCE
        zero9 = (0.0,) * 9
        n = len(drive.rec)
        try:
            for i in range(n):
                m, a, g = samples_at(drive, i, ROS2_EPOCH_S)
                imu.put(ros2.encode_imu(ros2.ImuMsg(
                    m.t_s, "imu_link", (0.0, 0.0, 0.0, 1.0), absent,
                    ros2.flu_from_frd(g.gyro) if args.gyro else (0.0, 0.0, 0.0),
                    zero9 if args.gyro else absent, ros2.flu_from_frd(a.accel), zero9)))
                f = ros2.flu_from_frd(m.field)  # uT -> T
                mag.put(ros2.encode_magnetic_field(ros2.MagneticFieldMsg(
                    m.t_s, "imu_link", (f[0] * 1e-6, f[1] * 1e-6, f[2] * 1e-6), zero9)))
                if period:
                    delay = t_start + (i + 1) * period - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
        except KeyboardInterrupt:
            out.write("simulate: interrupted\n")
            return 130
        time.sleep(0.5)  # let the last headings arrive
        node.close()
        if args.watch:
            return _final(out, watch, n, drive)
    out.write(f"simulate: published {n} samples as ROS 2 node /magsphere_sim\n")
    return 0


def _line(out, watch: HeadingWatch, upto: int, drive: Drive) -> None:
    state, rms, off, rest = watch.summary(upto, int(drive.rec.rate_hz * 5))
    t = float(drive.rec.t_s[upto - 1])
    def fmt(x):
        return ("-" if not math.isfinite(x) else f"{x:.2f}")
    out.write(f"{upto:7d} {t:7.1f} {state:>10} {fmt(rms):>11} {fmt(off):>10} "
              f"{fmt(rest):>16}\n")
    out.flush()


def _final(out, watch: HeadingWatch, n: int, drive: Drive) -> int:
    window = min(n, int(drive.rec.rate_hz * 20))
    state, rms, off, rest = watch.summary(n, window)
    out.write(f"headings received {watch.received} of {n}; last {window} samples: heading "
              f"error RMS {rms:.2f} deg, constant offset {off:.2f} deg, RMS after removing it "
              f"{rest:.2f} deg (state {state})\n")
    out.write("(a constant rotation of the sensor is not observable from magnetometer data; "
              "see docs/design.md)\n")
    return 0 if state == "accepted" and math.isfinite(rest) else 3


def _write_can_log(args: argparse.Namespace, drive: Drive, out=sys.stdout) -> int:
    import can

    from magsphere.transport.can_io import CanCodec, CanSettings

    codec = CanCodec.from_settings(CanSettings(interface="virtual", channel="sim"))
    t0 = 1_700_000_000.0
    with can.Logger(args.can_log) as logger:
        for i in range(len(drive.rec)):
            m, a, g = samples_at(drive, i, t0)
            for s in ((a, g, m) if args.gyro else (a, m)):
                msg = codec.encode_sample(s)
                msg.timestamp = s.t_s
                logger.on_message_received(msg)
    out.write(f"simulate: wrote {len(drive.rec)} samples to {args.can_log}\n")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate", help="a simulated vehicle publishing raw frames",
        description=__doc__.split("\n\n")[1].replace("\n", " "),
    )
    p.add_argument("--vehicle", default="demo", metavar="ID")
    p.add_argument("--vehicles", type=int, default=1, metavar="N",
                   help="simulate a fleet of N vehicles ID-0000..: the same drive each")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint of the service (default tcp/127.0.0.1:7447)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT")
    p.add_argument("--scenario", choices=SCENARIOS, default="figure8+level")
    p.add_argument("--samples", type=int, default=4500, metavar="N")
    p.add_argument("--rate-hz", type=float, default=50.0)
    p.add_argument("--speed", type=float, default=1.0,
                   help="times real time (0 = as fast as possible)")
    p.add_argument("--encoding", choices=("json", "binary"), default="json")
    p.add_argument("--gyro", action="store_true", help="also publish gyro frames")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--noise", type=float, default=0.005, help="noise, fraction of the field")
    p.add_argument("--max-angle-deg", type=float, default=5.0, metavar="DEG",
                   help="largest non-orthogonality/misalignment angle of the simulated "
                        "distortion (default 5; 0 = scale factors and offsets only, no rotation)")
    p.add_argument("--watch", action="store_true",
                   help="subscribe to the heading and print its error against the truth")
    p.add_argument("--wait-s", type=float, default=10.0,
                   help="how long to wait for the service to subscribe")
    p.add_argument("--ros2", action="store_true",
                   help="publish as a ROS 2 node on rmw_zenoh's wire protocol: "
                        "sensor_msgs/MagneticField on imu/mag, sensor_msgs/Imu on imu/data_raw "
                        "(default connect: the rmw_zenoh router tcp/127.0.0.1:7447)")
    p.add_argument("--namespace", default="", help="ROS 2 namespace of the topics (--ros2)")
    p.add_argument("--domain-id", type=int, default=0, help="ROS_DOMAIN_ID (--ros2)")
    p.add_argument("--can-log", metavar="FILE",
                   help="write DBC-encoded CAN frames to this log instead of publishing")
    p.set_defaults(handler=main)


def main(args: argparse.Namespace) -> int:
    if args.samples < 1 or args.vehicles < 1:
        sys.stderr.write("magsphere simulate: --samples and --vehicles must be >= 1\n")
        return 2
    max_angle = getattr(args, "max_angle_deg", 5.0)  # demo builds its own Namespace
    if not 0 <= max_angle < 45:
        sys.stderr.write("magsphere simulate: --max-angle-deg must be in [0, 45)\n")
        return 2
    drive = make_drive(args.scenario, args.samples, args.seed, args.rate_hz, args.noise,
                       max_angle)
    if args.can_log:
        return _write_can_log(args, drive)
    if getattr(args, "ros2", False):
        return _publish_ros2(args, drive)
    return _publish_zenoh(args, drive)
