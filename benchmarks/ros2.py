"""Latency raw -> heading of ``magsphere run --ros2`` against the native path, same run.

Both services are children started the same way (``benchmarks.service.service_child``,
warm: the benchmark calibration in the state folder, so they run accepted), each
with a client in this process connected peer-to-peer on loopback:

- native: JSON raw + accelerometer frames on ``vehicle/bench/...``, the JSON
  heading back (``benchmarks.service.measure_latency``);
- ROS 2: ``sensor_msgs/Imu`` + ``sensor_msgs/MagneticField`` CDR messages with the
  rmw_zenoh attachment on ``0/imu/...`` keys, the heading ``sensor_msgs/Imu`` back
  (matched to its raw sample by header stamp).

The same drive (level, benchmark distortion), LATENCY_WARMUP samples in a burst
first, then N samples paced at RATE_HZ; latency = monotonic receive time of the
heading minus the send time of its sample (one clock: one process). Prints the
p50/p99/max of both and the ratios ROS 2 / native (issue 14: within 1.3x).
Nothing is asserted. Ports 17880-17889, loopback only, multicast scouting off.

Also the router child the tests use (``--router-child PORT``): zenoh-python in
router mode with gossip on, like rmw_zenoh's ``rmw_zenohd`` (multicast off).

Run from the repository root: ``python -m benchmarks.ros2 [--quick]``.
"""

from __future__ import annotations

import os
import sys

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy is imported (the service child inherits it)

import argparse  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import zenoh  # noqa: E402
from magsphere.transport import ros2  # noqa: E402
from magsphere.transport.ros2_node import Ros2Node  # noqa: E402
from magsphere.transport.zenoh_io import ZenohLink, ZenohSettings  # noqa: E402

from benchmarks import service as bs  # noqa: E402
from benchmarks._common import machine_line, table  # noqa: E402
from magsphere import simulate  # noqa: E402
from magsphere.persistence import save_calibration  # noqa: E402

PORT_BASE = 17880
RATE_HZ = 500.0
TARGET_RATIO = 1.3


# ------------------------------------------------------------------ router child
def router_config(port: int) -> zenoh.Config:
    """A loopback router as rmw_zenohd runs it: gossip on, multicast scouting off."""
    cfg = {"mode": "router", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
           "connect": {"endpoints": []},
           "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True},
                        "delay": 20}}
    conf = zenoh.Config.from_json5(json.dumps(cfg))
    if conf.get_json("scouting/multicast/enabled") != "false":
        raise RuntimeError("router config: multicast scouting is not off")
    return conf


def run_router(port: int) -> int:
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with zenoh.open(router_config(port)):
        print(f"router ready on tcp/127.0.0.1:{port}", flush=True)
        while not stop.wait(0.1):
            pass
    return 0


@contextlib.contextmanager
def router(tmp: Path, port: int) -> Iterator[subprocess.Popen]:
    """A router child on tcp/127.0.0.1:PORT, stopped (SIGTERM, by pid) at exit."""
    log_path = tmp / f"router-{port}.log"
    with open(log_path, "wb") as logf:
        proc = subprocess.Popen([sys.executable, "-m", "benchmarks.ros2", "--router-child",
                                 str(port)], cwd=bs.REPO_ROOT, env=bs._env(), stdout=logf,
                                stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 20
        while b"router ready" not in log_path.read_bytes():
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"router child did not start: {log_path.read_text()}")
            time.sleep(0.02)
        yield proc
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


# ------------------------------------------------------------------ workload
def ros2_payloads(n: int) -> tuple[list[bytes], list[bytes]]:
    """(MagneticField, Imu) CDR payloads of the benchmark's level drive, stamps = t."""
    drive = simulate.make_drive("level", n, bs.SEED)
    mags, imus = [], []
    zero9 = (0.0,) * 9
    for i in range(n):
        m, a, _ = simulate.samples_at(drive, i)
        f = ros2.flu_from_frd(m.field)
        mags.append(ros2.encode_magnetic_field(ros2.MagneticFieldMsg(
            m.t_s, "imu_link", (f[0] * 1e-6, f[1] * 1e-6, f[2] * 1e-6), zero9)))
        imus.append(ros2.encode_imu(ros2.ImuMsg(
            m.t_s, "imu_link", (0.0, 0.0, 0.0, 1.0), ros2.ABSENT_COVARIANCE, (0.0, 0.0, 0.0),
            ros2.ABSENT_COVARIANCE, ros2.flu_from_frd(a.accel), zero9)))
    return mags, imus


def measure_ros2(port: int, n: int, rate_hz: float, payloads: tuple[list[bytes], list[bytes]],
                 drive_rate_hz: float = 50.0) -> bs.LatencyResult:
    mags, imus = payloads
    w = bs.LATENCY_WARMUP
    got: list[tuple[int, bytes]] = []
    link = ZenohLink(ZenohSettings(mode="peer", listen=(), connect=(bs.endpoint(port),)))
    with link:
        if not link.wait_for_peers(1, 10.0):
            raise RuntimeError(f"could not connect to {bs.endpoint(port)}")
        node = Ros2Node(link, 0, "", "bench_client")
        qos = ros2.qos_from_names("best_effort", 5)
        mag_pub = node.publisher("/imu/mag", ros2.MAGNETIC_FIELD, qos)
        imu_pub = node.publisher("/imu/data_raw", ros2.IMU, qos)
        key = ros2.topic_key(0, "/imu/heading", ros2.IMU)

        def on_heading(sample: zenoh.Sample) -> None:  # timestamped on zenoh's thread
            got.append((time.monotonic_ns(), sample.payload.to_bytes()))

        link.session.declare_subscriber(key, zenoh.handlers.Callback(on_heading,
                                                                     indirect=False))
        if not mag_pub.wait_matching(10.0):
            raise RuntimeError("no ROS 2 subscription on /imu/mag")
        time.sleep(0.3)  # our subscription reaches the service
        for i in range(w):
            imu_pub.put(imus[i])
            mag_pub.put(mags[i])
        _wait_quiet(got, w)
        got.clear()
        time.sleep(0.2)

        def send(i: int) -> None:
            imu_pub.put(imus[w + i])
            mag_pub.put(mags[w + i])

        sent, late = bs.pace(np.arange(n) / rate_hz, send)
        _wait_quiet(got, n)
        rx = list(got)
        node.close()
    lat = []
    for t_rx, payload in rx:
        i = int(round(ros2.decode_imu(payload).stamp_s * drive_rate_hz)) - w
        if 0 <= i < n:
            lat.append(t_rx - sent[i])
    return bs.LatencyResult("magsphere run --ros2 (CDR)", n, len(lat),
                            np.array(lat, dtype=np.int64), late)


def _wait_quiet(got: list, expected: int, quiet_s: float = 0.5, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    last, since = -1, time.monotonic()
    while time.monotonic() < deadline and len(got) < expected:
        if len(got) != last:
            last, since = len(got), time.monotonic()
        elif time.monotonic() - since > quiet_s:
            return
        time.sleep(0.02)


def bench(tmp: Path, quick: bool) -> list[bs.LatencyResult]:
    n = int(RATE_HZ * (1.0 if quick else 4.0))
    state = tmp / "state"
    state.mkdir(parents=True, exist_ok=True)
    save_calibration(str(state / "bench.calibration.json"), bs.warm_calibration())
    native = bs.level_payloads(bs.LATENCY_WARMUP + n, "json")
    cdr = ros2_payloads(bs.LATENCY_WARMUP + n)
    out = []
    with bs.service_child(tmp, PORT_BASE, "bench", "json"):
        out.append(bs.measure_latency(PORT_BASE, "json", n, RATE_HZ, "magsphere run (json)",
                                      native))
    with bs.service_child(tmp, PORT_BASE + 1, "bench", "json", ("--ros2",)):
        out.append(measure_ros2(PORT_BASE + 1, n, RATE_HZ, cdr))
    return out


def report(res: list[bs.LatencyResult]) -> None:
    print(machine_line())
    print()
    print(f"Latency raw -> heading, {res[0].sent} samples paced at {RATE_HZ:g} Hz "
          "(raw + accelerometer per sample), warm service, peer-to-peer loopback:")
    print()
    rows = [[r.name, str(r.sent), str(r.received), f"{bs.ms(r.lat_ns, 50):.3f}",
             f"{bs.ms(r.lat_ns, 99):.3f}", f"{r.lat_ns.max() / 1e6:.3f}" if len(r.lat_ns)
             else "-", f"{r.late_s * 1e3:.2f}"] for r in res]
    print(table(["path", "sent", "received", "p50 ms", "p99 ms", "max ms", "send late ms"],
                rows))
    nat, r2 = res
    p50 = bs.ms(r2.lat_ns, 50) / bs.ms(nat.lat_ns, 50)
    p99 = bs.ms(r2.lat_ns, 99) / bs.ms(nat.lat_ns, 99)
    print()
    print(f"ROS 2 / native: p50 {p50:.2f}x, p99 {p99:.2f}x (target <= {TARGET_RATIO:g}x)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="1 s per path instead of 4 s")
    ap.add_argument("--router-child", type=int, metavar="PORT", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.router_child:
        return run_router(args.router_child)
    with tempfile.TemporaryDirectory(prefix="magsphere-ros2-bench-") as tmp:
        report(bench(Path(tmp), args.quick))
    return 0


if __name__ == "__main__":
    sys.exit(main())
