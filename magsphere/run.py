"""``magsphere run --config FILE``: the calibration service (Zenoh or CAN in and out)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from magsphere.extras import require
from magsphere.online.config import ConfigError
from magsphere.persistence import sweep_temp_files
from magsphere.sdnotify import Notifier
from magsphere.service_config import ENCODINGS, apply_flags, load_service_config

log = logging.getLogger("magsphere.run")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run", help="the calibration service (Zenoh or CAN in and out)",
        description="Run the calibration service: raw magnetometer (and accelerometer, gyro) "
                    "frames in, compensated field, heading, calibration and status out. "
                    "Settings: built-in defaults < --config FILE < these flags. Stops "
                    "cleanly on SIGTERM/SIGINT (the calibration is persisted).",
    )
    p.add_argument("--config", metavar="FILE", help="TOML settings (see configs/service.toml)")
    p.add_argument("--vehicle", metavar="ID", help="vehicle id in the keys ('*' = fleet)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--insecure-listen", action="store_true", default=None,
                   help="listen on a non-loopback address without authentication all the same "
                        "([zenoh] allow_unauthenticated_remote = true): anyone who reaches the "
                        "port may publish raw frames and read every output")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (repeatable)")
    p.add_argument("--state-dir", metavar="DIR", help="where the calibration is persisted")
    p.add_argument("--encoding", choices=ENCODINGS, help="of everything published")
    p.add_argument("--field-strength", type=float, metavar="F",
                   help="expected |field| after correction (unit from the config, default uT)")
    p.add_argument("--shard", action="store_true",
                   help="with --vehicle '*': share the vehicles with the other live instances "
                        "([fleet] shard = true)")
    p.add_argument("--instance-id", metavar="ID",
                   help="this instance's id in a sharded fleet ([fleet] instance_id); keep it "
                        "across restarts so the instance takes back the same vehicles")
    p.add_argument("--ros2", action="store_true", default=None,
                   help="be a ROS 2 node on rmw_zenoh's wire protocol ([ros2] of the config; "
                        "docs/ros2.md)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="stop after S seconds (default: run until SIGTERM/SIGINT)")
    p.add_argument("--log-level", default="INFO", help="logging level (default INFO)")
    p.set_defaults(handler=main)


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        stream=sys.stderr)
    try:
        cfg = apply_flags(load_service_config(args.config), vehicle=args.vehicle,
                          listen=args.listen, connect=args.connect, state_dir=args.state_dir,
                          encoding=args.encoding, field_strength=args.field_strength,
                          shard=args.shard, instance_id=args.instance_id,
                          ros2=args.ros2, insecure_listen=args.insecure_listen)
    except (ConfigError, ValueError) as exc:
        sys.stderr.write(f"magsphere run: {exc}\n")
        return 2
    if cfg.ros2.enabled:
        require("magsphere run --ros2", "ros2")  # one line naming the extra if missing
    else:
        require("magsphere run", cfg.service.transport)
    if cfg.viz.enabled:
        require("magsphere run ([viz] enabled)", "viz", ("rerun",))
    from magsphere.service import (  # needs the extra
        Service,
        declination_and_reason,
        inclination_for,
    )

    try:
        declination, true_heading_reason = declination_and_reason(cfg)
        inclination = inclination_for(cfg)
    except (ConfigError, ValueError) as exc:
        sys.stderr.write(f"magsphere run: {exc}\n")
        return 2
    sys.setswitchinterval(cfg.service.gil_switch_interval_s)
    if cfg.service.state_dir:  # orphans of a writer killed mid-write (kill -9)
        sweep_temp_files(cfg.service.state_dir)
    service = Service(cfg, declination_deg=declination, inclination_deg=inclination)
    service.true_heading_reason = true_heading_reason
    transport = "ros2" if cfg.ros2.enabled else cfg.service.transport
    try:
        if cfg.ros2.enabled:
            from magsphere.ros2_frontend import Ros2Frontend

            front = Ros2Frontend(service, cfg)
        elif cfg.service.transport == "zenoh":
            from magsphere.zenoh_frontend import ZenohFrontend

            front = ZenohFrontend(service, cfg)
        else:
            from magsphere.can_frontend import CanFrontend

            front = CanFrontend(service, cfg)
        service.sinks.append(front)
        viz_sink = None
        if cfg.viz.enabled:
            from magsphere.viz_sink import RerunSink

            viz_sink = RerunSink(service, cfg.viz.settings())
            service.sinks.append(viz_sink)
        front.start()
    except Exception as exc:  # a transport that cannot start: say why, exit 2
        sys.stderr.write(f"magsphere run: cannot start the {transport} transport: {exc}\n")
        return 2

    notify = Notifier()  # systemd Type=notify (a no-op outside systemd)
    service.heartbeat = notify.watchdog_if_due

    def stop(signum, _frame) -> None:
        log.info("signal %d: stopping", signum)
        notify.stopping()  # before the calibrations are persisted
        service.stop_event.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, stop)
        signal.signal(signal.SIGINT, stop)
    try:
        if cfg.service.vehicle != "*":
            # Warm start now, not on the first frame: the persisted calibration is
            # published and answers gets from the start.
            service.vehicle(cfg.service.vehicle)
        log.info("magsphere running: vehicle %s, transport %s, state in %s",
                 cfg.service.vehicle, transport, cfg.service.state_dir)
        notify.ready(f"serving {cfg.service.vehicle}")
        service.run(args.duration)
    finally:
        notify.stopping()
        front.close()
        if viz_sink is not None:
            viz_sink.close()
        st = service.status()
        log.info("stopped: received %d, used %d, dropped %s", st["received"], st["used"],
                 st["dropped"])
        if st["calibrations_lost"]:
            log.error("stopped: %d calibration(s) could not be persisted and are lost (see "
                      "above)", st["calibrations_lost"])
        if st["latency_p99_ms"] is not None:
            log.info("in-service latency of the last %d headings: p50 %.3f ms, p99 %.3f ms, "
                     "max %.3f ms", st["latency_samples"],
                     st["latency_p50_ms"], st["latency_p99_ms"], st["latency_max_ms"])
        notify.close()
    return 0
