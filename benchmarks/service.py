"""End-to-end speed of ``magsphere run`` over Zenoh on loopback (two processes).

Prints Markdown tables:

a. **latency**: raw frame published -> heading received, the service in a child
   process, publisher and subscriber in this process, paced at 500 Hz (raw +
   accelerometer frame per sample), after LATENCY_WARMUP samples sent in a burst
   (past the estimator's start-up evaluation cadence). Baseline, measured in the
   same run: a bare Zenoh echo child (``--echo-child``) that republishes each raw
   payload unchanged on another key, through the same ZenohLink settings.
   p50/p99/max;
b. **throughput**: N raw frames published as fast as possible (CongestionControl
   BLOCK on the publisher), headings counted as they arrive; the service's own
   counters (status message) say what it dropped and why;
c. **fleet**: fleet mode (``--vehicle '*'``), K vehicles at 50 Hz each, the K
   frames of every 20 ms period spread evenly over it, published by a child
   process (``--publisher-child``; one Python process publishing and receiving
   10 000+ frames/s is itself the bottleneck); received fraction and latency per
   K, measured after 0.5 s in which the K vehicles join (their pipelines are
   created on their first frames: "join max ms" is the worst latency of that
   phase).

d. **scale-out**: the same fleet workload through one Zenoh router (a Python
   router child, ``--router-child``; publisher, subscriber and every instance are
   its clients), against N = 1, 2, 3 ``magsphere run --vehicle '*' --shard``
   instances (separate processes sharing the vehicles by rendezvous hashing),
   beside the bare Python echo through the same router, same run: per N the
   largest K answered completely at p99 < 2 ms, and the CPU per frame summed
   over the instances. All instances are up (and see each other) before the
   first frame: the vehicles are assigned once, no handover runs.

Every vehicle starts warm (a calibration record in the state folder, fitted
offline on the same simulated distortion), so the service runs in the accepted
state, where it spends its life. Both processes share the machine's cores: the
benchmark process (Python publisher and subscriber) is part of what is measured
against, so the achieved send rate is printed too. Targets (issue): p99 < 2 ms,
>= 20 000 frames/s, >= 200 vehicles at 50 Hz. Nothing is asserted.

Loopback only (tcp/127.0.0.1, ports 17550-17599 and, for (d), 17700-17779;
multicast scouting off).
Run from the repository root: ``python -m benchmarks.service [--quick]``.
"""

from __future__ import annotations

import os
import re
import sys

_NUMPY_WAS_IMPORTED = "numpy" in sys.modules
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy is imported (the service child inherits it)

import argparse  # noqa: E402
import ast  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import signal  # noqa: E402
import struct  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import zenoh  # noqa: E402
from magsphere.online import OnlineCalibrator  # noqa: E402
from magsphere.online.types import AccelSample, Calibration, MagSample  # noqa: E402
from magsphere.transport import wire  # noqa: E402
from magsphere.transport.zenoh_io import ZenohLink, ZenohSettings  # noqa: E402

from benchmarks._common import fmt, machine_line, pinning_warning, table  # noqa: E402
from magsphere import simulate  # noqa: E402
from magsphere.persistence import save_calibration  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
HOST = "127.0.0.1"
PORT_BASE = 17550
F_UT = 50.0
SEED = 3
TARGET_P99_MS = 2.0
TARGET_FPS = 20_000
TARGET_VEHICLES = 200
#: Service CPU per frame over the bare Python echo's at TARGET_VEHICLES (issue 15).
TARGET_CPU_RATIO = 1.3
#: Extra arguments of every service child (``--service-config FILE`` adds --config FILE).
SERVICE_ARGS: list[str] = []
#: The native echo binary (``--native-echo PATH``, built from benchmarks/native_echo):
#: the fleet part then also runs it as a baseline without Python.
NATIVE_ECHO: list[str] = []
NATIVE_PATH = "bare zenoh echo, Rust (no Python)"
_HEADING_SEQ = struct.Struct("<I")  # binary heading frame: seq at byte 12 (header 4 + t 8)


def endpoint(port: int) -> str:
    return f"tcp/{HOST}:{port}"


# ------------------------------------------------------------------ workload
def warm_calibration() -> Calibration:
    """The calibration of the benchmark distortion, fitted offline (figure 8 + level)."""
    drive = simulate.make_drive("figure8+level", 3000, SEED)
    est = OnlineCalibrator(field_strength=F_UT)
    for m, a in zip(drive.rec.raw, drive.rec.accel, strict=True):
        est.update(m, a)
    if est.calibration is None:
        raise RuntimeError("benchmark: no calibration from the warm-up drive")
    return est.calibration


def level_payloads(n: int, encoding: str) -> tuple[list[bytes], list[bytes]]:
    """(raw, accel) payloads of a level drive through the benchmark distortion."""
    drive = simulate.make_drive("level", n, SEED)
    raw, acc = [], []
    for i in range(n):
        m, a, _ = simulate.samples_at(drive, i)
        raw.append(wire.encode_payload(m, encoding)[0])
        acc.append(wire.encode_payload(a, encoding)[0])
    return raw, acc


def heading_seq(payload: bytes) -> int:
    """seq of a heading payload (binary: fixed offset; JSON: parsed)."""
    if payload[:2] == wire.MAGIC:
        if payload[3] != wire.KIND_HEADING:  # a raw frame echoed by the baseline child
            return raw_seq(payload)
        return _HEADING_SEQ.unpack_from(payload, 12)[0]
    obj = json.loads(payload)
    return int(obj["seq"])


def raw_seq(payload: bytes) -> int:
    return wire.decode_payload("mag", payload).seq


# ------------------------------------------------------------------ children
@dataclass
class Child:
    proc: subprocess.Popen
    log_path: Path
    port: int
    cpu_ready_s: float = float("nan")  # the child's CPU time (user + system) when ready
    cpu_s: float = float("nan")  # CPU time from ready to just before stop()

    def final_counters(self) -> dict:
        """received/used/dropped from the service's last log line (after stop()), and
        ``cpu_s``: the service's CPU time (all its threads) from ready to stop."""
        out: dict = {"cpu_s": self.cpu_s}
        for line in reversed(self.log_path.read_text(errors="replace").splitlines()):
            m = re.search(r"in-service latency .*: p50 ([\d.]+) ms, p99 ([\d.]+) ms", line)
            if m and "service_p50_ms" not in out:
                out["service_p50_ms"], out["service_p99_ms"] = float(m.group(1)), float(m.group(2))
            m = re.search(r"stopped: received (\d+), used (\d+), dropped (\{.*\})", line)
            if m:
                out.update({"received": int(m.group(1)), "used": int(m.group(2)),
                            "dropped": ast.literal_eval(m.group(3))})
                return out
        return out

    def stop(self) -> int:
        """SIGTERM, then SIGKILL after 10 s; the exit code."""
        if self.proc.poll() is None:
            self.cpu_s = cpu_time_s(self.proc.pid) - self.cpu_ready_s
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def cpu_time_s(pid: int) -> float:
    """User + system CPU time (s) of a process so far, all threads (/proc/PID/stat)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class CpuSampler:
    """CPU time (s, user + system, all threads) of some processes, sampled every
    ``period_s`` on a thread, so the cores each used over a time window can be read."""

    def __init__(self, pids: dict[str, int], period_s: float = 0.02) -> None:
        self.pids = pids
        self.period_s = period_s
        self._t: list[int] = []
        self._cpu: dict[str, list[float]] = {name: [] for name in pids}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="cpu-sampler", daemon=True)

    def _run(self) -> None:
        while True:
            self._t.append(time.monotonic_ns())
            for name, pid in self.pids.items():
                self._cpu[name].append(cpu_time_s(pid))
            if self._stop.wait(self.period_s):
                return

    def __enter__(self) -> CpuSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def cores(self, name: str, t0_ns: int, t1_ns: int) -> float:
        """Mean cores used by process ``name`` from t0_ns to t1_ns (monotonic ns)."""
        if len(self._t) < 2 or t1_ns <= t0_ns:
            return float("nan")
        t = np.array(self._t, dtype=float)
        c0, c1 = np.interp([t0_ns, t1_ns], t, np.array(self._cpu[name]))
        return float((c1 - c0) / ((t1_ns - t0_ns) / 1e9))


def _wait_for_line(child: Child, text: str, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if child.proc.poll() is not None:
            raise RuntimeError(f"child exited ({child.proc.returncode}):\n"
                               + child.log_path.read_text(errors="replace")[-3000:])
        if text in child.log_path.read_text(errors="replace"):
            return
        time.sleep(0.02)
    raise RuntimeError(f"child not ready after {timeout_s} s:\n"
                       + child.log_path.read_text(errors="replace")[-3000:])


@contextlib.contextmanager
def _child(log_path: Path, port: int, cmd: list[str], ready: str) -> Iterator[Child]:
    """Start ``cmd`` (output to ``log_path``), wait for its ``ready`` line, stop it after."""
    with open(log_path, "wb") as logf:
        proc = subprocess.Popen(cmd, cwd=REPO_ROOT, env=_env(), stdout=logf,
                                stderr=subprocess.STDOUT)
    child = Child(proc, log_path, port)
    try:
        _wait_for_line(child, ready)
        child.cpu_ready_s = cpu_time_s(proc.pid)
        yield child
    finally:
        child.stop()


def service_child(tmp: Path, port: int, vehicle: str, encoding: str,
                  extra: tuple[str, ...] = ()) -> contextlib.AbstractContextManager[Child]:
    cmd = [sys.executable, "-m", "magsphere", "run", "--vehicle", vehicle,
           "--listen", endpoint(port), "--state-dir", str(tmp / "state"), "--field-strength",
           str(F_UT), "--encoding", encoding, "--log-level", "INFO", *SERVICE_ARGS, *extra]
    return _child(tmp / f"service-{port}.log", port, cmd, "magsphere running")


def echo_child(tmp: Path, port: int, native: bool = False, via_router: bool = False
               ) -> contextlib.AbstractContextManager[Child]:
    cmd = ([*NATIVE_ECHO, str(port)] if native
           else [sys.executable, "-m", "benchmarks.service", "--echo-child", str(port)]
           + (["--echo-client"] if via_router else []))
    return _child(tmp / f"echo-{port}.log", port, cmd, "echo ready")


def router_child(tmp: Path, port: int) -> contextlib.AbstractContextManager[Child]:
    cmd = [sys.executable, "-m", "benchmarks.service", "--router-child", str(port)]
    return _child(tmp / f"router-{port}.log", port, cmd, "router ready")


def run_router(port: int) -> int:
    """A Zenoh router on ``port`` (loopback, multicast scouting and gossip off)."""
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    cfg = {"mode": "router", "listen": {"endpoints": [endpoint(port)]},
           "connect": {"endpoints": []},
           "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False},
                        "delay": 20}}
    conf = zenoh.Config.from_json5(json.dumps(cfg))
    if conf.get_json("scouting/multicast/enabled") != "false":
        raise RuntimeError("router: multicast scouting not off")
    with zenoh.open(conf):
        print("router ready", flush=True)
        while not stop.wait(0.1):
            pass
    return 0


def run_echo(port: int, as_client: bool = False) -> int:
    """The baseline child: republish every raw payload unchanged on the vehicle's
    heading key (listening on ``port``, or a client of the router there)."""
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    settings = (ZenohSettings(mode="client", connect=(endpoint(port),)) if as_client
                else ZenohSettings(mode="peer", listen=(endpoint(port),)))
    with ZenohLink(settings) as link:
        pubs: dict[str, object] = {}

        def on_raw(key: str, payload: bytes, encoding: str | None, attachment) -> None:
            out_key = key.rsplit("/mag/raw", 1)[0] + "/heading"
            pub = pubs.get(out_key)
            if pub is None:
                pub = pubs[out_key] = link.publisher(out_key, encoding or wire.ENCODING_JSON)
            pub.put(payload)

        link.subscribe("vehicle/*/mag/raw", on_raw)
        print("echo ready", flush=True)
        while not stop.wait(0.1):
            pass
    return 0


# ------------------------------------------------------------------ client side
@dataclass
class Client:
    """This process's peer: publishers per vehicle, one heading subscription."""

    link: ZenohLink
    encoding: str
    headings: list[tuple[int, str, bytes]] = field(default_factory=list)

    def subscribe(self) -> None:
        """Headings of every vehicle, timestamped on Zenoh's receiving thread."""
        subscribe_headings(self.link, self.headings)

    def start(self, vehicles: list[str]) -> dict[str, tuple[object, object]]:
        self.subscribe()
        mag_enc = wire.encode_payload(MagSample(0.0, 0, (0.0, 0.0, 0.0)), self.encoding)[1]
        acc_enc = wire.encode_payload(AccelSample(0.0, 0, (0.0, 0.0, 0.0)), self.encoding)[1]
        pubs = {}
        for v in vehicles:
            pubs[v] = (self.link.publisher(f"vehicle/{v}/mag/raw", mag_enc, reliable_block=True),
                       self.link.publisher(f"vehicle/{v}/imu/accel", acc_enc,
                                           reliable_block=True))
        for raw_pub, _ in pubs.values():
            if not raw_pub.wait_matching(10.0):
                raise RuntimeError(f"no subscriber on {raw_pub.key}")
        # A round trip to the service: our subscriptions, declared before it, are known there.
        self.link.get_replies("vehicle/" + vehicles[0] + "/mag/calibration", 2.0)
        time.sleep(0.05)
        return pubs


def subscribe_headings(link: ZenohLink, into: list) -> None:
    """Append (monotonic_ns, key, payload) of every heading to ``into``.

    The callback runs on the thread that receives from the link (not one Python
    thread per subscription), so receiving costs as little as Python allows.
    """
    def on_heading(sample: zenoh.Sample) -> None:
        into.append((time.monotonic_ns(), str(sample.key_expr), sample.payload.to_bytes()))

    link.session.declare_subscriber("vehicle/*/heading",
                                    zenoh.handlers.Callback(on_heading, indirect=False))


@contextlib.contextmanager
def client(port: int, encoding: str) -> Iterator[Client]:
    link = ZenohLink(ZenohSettings(mode="peer", listen=(), connect=(endpoint(port),)))
    link.open()
    try:
        if not link.wait_for_peers(1, 10.0):
            raise RuntimeError(f"could not connect to {endpoint(port)}")
        yield Client(link, encoding)
    finally:
        link.close()


def pace(schedule_s: np.ndarray, send) -> tuple[np.ndarray, float]:
    """Call send(i) for every i at (or just after) schedule_s[i] (s from now).

    Everything due is sent, then the loop sleeps until the next item. Returns
    the monotonic_ns send times and the largest lateness (s) behind schedule.
    """
    sent = np.zeros(len(schedule_s), dtype=np.int64)
    t0 = time.perf_counter() + 0.01
    late = 0.0
    i, n = 0, len(schedule_s)
    while i < n:
        now = time.perf_counter()
        while i < n and t0 + schedule_s[i] <= now:
            sent[i] = time.monotonic_ns()
            send(i)
            late = max(late, now - (t0 + schedule_s[i]))
            i += 1
            now = time.perf_counter()
        if i < n:
            d = t0 + schedule_s[i] - time.perf_counter()
            if d > 0:
                time.sleep(d)
    return sent, late


def wait_quiet(c: Client, expected: int, quiet_s: float = 0.5, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    last, last_change = -1, time.monotonic()
    while time.monotonic() < deadline and len(c.headings) < expected:
        n = len(c.headings)
        if n != last:
            last, last_change = n, time.monotonic()
        elif time.monotonic() - last_change > quiet_s:
            return
        time.sleep(0.02)


def ms(ns: np.ndarray, q: float) -> float:
    return float(np.percentile(ns, q)) / 1e6 if len(ns) else float("nan")


# ------------------------------------------------------------------ (a) latency
@dataclass
class LatencyResult:
    name: str
    sent: int
    received: int
    lat_ns: np.ndarray
    late_s: float


#: Samples sent (as fast as possible, not measured) before a latency measurement: a
#: (warm-)started estimator evaluates candidate fits every 100 samples during its
#: first 1000 (about 2.5 ms each on the service's thread); past them it evaluates
#: every 1500 samples or 10 % growth, which is the steady state measured here.
LATENCY_WARMUP = 1200


def measure_latency(port: int, encoding: str, n: int, rate_hz: float, name: str,
                    payloads: tuple[list[bytes], list[bytes]]) -> LatencyResult:
    """Samples 0..LATENCY_WARMUP-1 in a burst, then n samples paced at rate_hz (measured)."""
    raw, acc = payloads
    w = LATENCY_WARMUP
    with client(port, encoding) as c:
        pubs = c.start(["bench"])
        raw_pub, acc_pub = pubs["bench"]
        for i in range(w):
            acc_pub.put(acc[i])
            raw_pub.put(raw[i])
        wait_quiet(c, w)
        c.headings.clear()
        time.sleep(0.2)

        def send(i: int) -> None:
            acc_pub.put(acc[w + i])
            raw_pub.put(raw[w + i])

        sent, late = pace(np.arange(n) / rate_hz, send)
        wait_quiet(c, n)
        got = list(c.headings)
    lat = []
    for t_rx, _key, payload in got:
        i = heading_seq(payload) - w  # (an echoed raw frame too)
        if 0 <= i < n:
            lat.append(t_rx - sent[i])
    return LatencyResult(name, n, len(lat), np.array(lat, dtype=np.int64), late)


def bench_latency(tmp: Path, quick: bool, encodings: list[str]) -> list[LatencyResult]:
    rate = 500.0
    n = int(rate * (1.0 if quick else 4.0))
    out = []
    port = PORT_BASE
    for enc in encodings:
        payloads = level_payloads(LATENCY_WARMUP + n, enc)
        with echo_child(tmp, port):
            out.append(measure_latency(port, enc, n, rate, f"bare zenoh echo ({enc})", payloads))
        port += 1
        with service_child(tmp, port, "bench", enc):
            out.append(measure_latency(port, enc, n, rate, f"magsphere run ({enc})", payloads))
        port += 1
    return out


# ------------------------------------------------------------------ (b) throughput
@dataclass
class ThroughputResult:
    name: str
    frames: int
    publish_s: float
    received: int
    span_s: float
    counters: dict


def bench_throughput(tmp: Path, quick: bool, encodings: list[str],
                     port0: int) -> list[ThroughputResult]:
    n = 20_000 if quick else 100_000
    out = []
    for k, enc in enumerate(encodings):
        raw, _ = level_payloads(n, enc)
        with service_child(tmp, port0 + k, "bench", enc) as svc:
            with client(port0 + k, enc) as c:
                raw_pub, _ = c.start(["bench"])["bench"]
                t0 = time.monotonic_ns()
                for p in raw:
                    raw_pub.put(p)
                t1 = time.monotonic_ns()
                wait_quiet(c, n, quiet_s=1.0, timeout_s=60.0)
                got = list(c.headings)
        span = ((got[-1][0] - t0) / 1e9) if got else float("nan")
        out.append(ThroughputResult(f"raw only ({enc})", n, (t1 - t0) / 1e9, len(got), span,
                                    svc.final_counters()))
    return out


# ------------------------------------------------------------ (b2) sustained rate
@dataclass
class SustainedResult:
    rate_hz: float
    sent: int
    send_rate: float
    received: int
    lat_ns: np.ndarray
    counters: dict


SUSTAINED_WARM = 2000  # samples sent paced before the measured ones (not measured)


def bench_sustained(tmp: Path, quick: bool, encoding: str, port0: int,
                    rates: list[float]) -> list[SustainedResult]:
    """One vehicle paced at each rate by the publisher child (not this process, which
    subscribes to the headings): the rate is sustained when every frame is used and
    answered (no drop) with the latency staying bounded."""
    duration = 1.0 if quick else 3.0
    out = []
    for k, rate in enumerate(rates):
        port = port0 + k
        n = int(rate * duration)
        spec_file = tmp / f"sustained-{k}.json"
        result = tmp / f"sustained-{k}.npz"
        spec_file.write_text(json.dumps({"port": port, "vehicles": 1, "warm": SUSTAINED_WARM,
                                         "per_vehicle": n, "encoding": encoding,
                                         "period_s": 1.0 / rate, "out": str(result)}))
        with service_child(tmp, port, "veh-0000", encoding) as svc:
            with client(port, encoding) as c:
                c.subscribe()
                run_publisher_child(spec_file, 60 + 3 * duration, "sustained-rate")
                wait_quiet(c, SUSTAINED_WARM + n)
                got = list(c.headings)
        data = np.load(result)
        sent = data["sent"]
        lat = [t_rx - sent[i - SUSTAINED_WARM] for t_rx, _key, payload in got
               if 0 <= (i := heading_seq(payload)) - SUSTAINED_WARM < n]
        out.append(SustainedResult(rate, n, float(data["rate"]), len(lat),
                                   np.array(lat, dtype=np.int64), svc.final_counters()))
    return out


# ------------------------------------------------------------------ (c) fleet
@dataclass
class FleetResult:
    path: str  # "magsphere run" or "bare zenoh echo"
    vehicles: int
    sent: int
    received: int
    lat_ns: np.ndarray
    late_s: float
    send_rate: float
    join_ms: float
    counters: dict
    #: mean cores used over the measured phase: "publisher" (the child, its own
    #: figure), "service" (the echo child or magsphere run) and "subscriber" (this process)
    cores: dict[str, float]


FLEET_WARM = 25  # samples per vehicle while the vehicles join (0.5 s, not measured)


def fleet_phase(pubs: list, raw: list[bytes], first: int, count: int, period_s: float = 0.02
                ) -> tuple[np.ndarray, float, float]:
    """Samples first..first+count-1 of K vehicles, frame f (sample first + f // K of
    vehicle f % K) at f * period_s / K: (send times, largest lateness s, frames/s)."""
    k = len(pubs)

    def send(f: int) -> None:
        pubs[f % k].put(raw[first + f // k])

    t0 = time.perf_counter()
    sent, late = pace(np.arange(count * k) * (period_s / k), send)
    return sent, late, len(sent) / (time.perf_counter() - t0)


def run_publisher_child(spec_file: Path, timeout_s: float, what: str) -> None:
    """Run the publisher child (``--publisher-child SPEC``) to its end."""
    proc = subprocess.Popen([sys.executable, "-m", "benchmarks.service", "--publisher-child",
                             str(spec_file)], cwd=REPO_ROOT, env=_env())
    try:
        rc = proc.wait(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    if rc != 0:
        raise RuntimeError(f"{what} publisher child exited {rc}")


def run_publisher(spec_file: str) -> int:
    """The fleet publisher child: K vehicles at 50 Hz; send times saved to spec["out"]."""
    spec = json.loads(Path(spec_file).read_text())
    n_veh, warm, per_vehicle = spec["vehicles"], spec["warm"], spec["per_vehicle"]
    period = spec.get("period_s", 0.02)  # of each vehicle's samples
    raw, _ = level_payloads(warm + per_vehicle, spec["encoding"])
    enc = wire.encode_payload(MagSample(0.0, 0, (0.0, 0.0, 0.0)), spec["encoding"])[1]
    settings = ZenohSettings(mode="peer", listen=(), connect=(endpoint(spec["port"]),))
    with ZenohLink(settings) as link:
        if not link.wait_for_peers(1, 10.0):
            return 3
        pubs = [link.publisher(f"vehicle/veh-{j:04d}/mag/raw", enc, reliable_block=True)
                for j in range(n_veh)]
        if not all(p.wait_matching(10.0) for p in pubs):
            return 3
        sent_warm, _, _ = fleet_phase(pubs, raw, 0, warm, period)
        time.sleep(1.0)  # the joins' backlog drains
        cpu0 = time.process_time()
        sent, late, rate = fleet_phase(pubs, raw, warm, per_vehicle, period)
        cores = (time.process_time() - cpu0) / max((sent[-1] - sent[0]) / 1e9, 1e-9)
        np.savez(spec["out"], sent_warm=sent_warm, sent=sent, late=np.array(late),
                 rate=np.array(rate), cores=np.array(cores))
        time.sleep(0.3)
    return 0


def bench_fleet(tmp: Path, quick: bool, encoding: str, port0: int,
                counts: list[int]) -> list[FleetResult]:
    """Three processes: the service, a publisher child (K vehicles), this one subscribing.

    The K vehicles join (FLEET_WARM samples each, the worst latency is "join max"),
    then `duration` seconds are measured.
    """
    duration = 1.5 if quick else 3.0
    warm, per_vehicle = FLEET_WARM, int(50 * duration)
    out = []
    paths = ["bare zenoh echo", *([NATIVE_PATH] if NATIVE_ECHO else []), "magsphere run"]
    runs = [(n, path) for n in counts for path in paths]
    for k, (n_veh, path) in enumerate(runs):
        port = port0 + k
        spec_file = tmp / f"fleet-{k}.json"
        result = tmp / f"fleet-{k}.npz"
        spec_file.write_text(json.dumps({"port": port, "vehicles": n_veh, "warm": warm,
                                         "per_vehicle": per_vehicle, "encoding": encoding,
                                         "out": str(result)}))
        child = (echo_child(tmp, port, native=path == NATIVE_PATH) if path.startswith("bare")
                 else service_child(tmp, port, "*", encoding))
        with child as svc:
            with client(port, encoding) as c:
                c.subscribe()
                if not path.startswith("bare"):
                    c.link.get_replies("vehicle/veh-0000/mag/calibration", 2.0)  # round trip
                with CpuSampler({"service": svc.proc.pid, "subscriber": os.getpid()}) as cpu:
                    run_publisher_child(spec_file, 60 + 3 * duration, "fleet")
                    wait_quiet(c, (warm + per_vehicle) * n_veh)
                got = list(c.headings)
        data = np.load(result)
        sent_warm, sent = data["sent_warm"], data["sent"]
        cores = {"publisher": float(data["cores"])}
        cores.update({name: cpu.cores(name, int(sent[0]), int(sent[-1]))
                      for name in ("service", "subscriber")})
        join, lat = [], []
        for t_rx, key, payload in got:
            j = int(key.split("/")[1][4:])
            i = heading_seq(payload)
            if i < warm:
                join.append(t_rx - sent_warm[i * n_veh + j])
            elif i - warm < per_vehicle:
                lat.append(t_rx - sent[(i - warm) * n_veh + j])
        out.append(FleetResult(path, n_veh, len(sent), len(lat), np.array(lat, dtype=np.int64),
                               float(data["late"]), float(data["rate"]),
                               max(join, default=float("nan")) / 1e6, svc.final_counters(),
                               cores))
    return out


# ------------------------------------------------------------------ (d) scale-out
SCALEOUT_PORT_BASE = 17700  # 17700-17779: one router port per run
SCALEOUT_INSTANCES = (1, 2, 3)


@dataclass
class ScaleoutResult:
    path: str  # "bare zenoh echo" or "magsphere run --shard"
    instances: int  # service instances (1 for the echo)
    vehicles: int
    sent: int
    received: int
    lat_ns: np.ndarray
    late_s: float
    #: user + system CPU (s) of the echo or of every instance, ready to stop, summed
    cpu_s: float
    #: (instance id, vehicles it published headings for)
    served: dict[str, int]
    dropped: dict


def shard_instance_child(tmp: Path, router_port: int, index: int, encoding: str
                         ) -> contextlib.AbstractContextManager[Child]:
    """``magsphere run --vehicle '*' --shard``, a client of the router, its own state
    folder (a copy of the warm records) and a fixed instance id."""
    state = tmp / f"state-{router_port}-{index}"
    if not state.exists():
        state.mkdir()
        for f in (tmp / "state").glob("*.calibration.json"):
            (state / f.name).write_bytes(f.read_bytes())
    conf = tmp / f"shard-{router_port}-{index}.toml"
    conf.write_text(f'[zenoh]\nmode = "client"\nconnect = ["{endpoint(router_port)}"]\n')
    cmd = [sys.executable, "-m", "magsphere", "run", *SERVICE_ARGS, "--config", str(conf),
           "--vehicle", "*", "--shard", "--instance-id", f"bench-{index}",
           "--state-dir", str(state), "--field-strength", str(F_UT), "--encoding", encoding,
           "--log-level", "INFO"]
    return _child(tmp / f"shard-{router_port}-{index}.log", router_port, cmd,
                  "magsphere running")


def bench_scaleout(tmp: Path, quick: bool, encoding: str, counts: list[int],
                   instances: tuple[int, ...] = SCALEOUT_INSTANCES) -> list[ScaleoutResult]:
    """Per K: the bare echo, then N sharded instances for each N, all through one
    router child per run (publisher child, this process and the instances its clients)."""
    duration = 1.5 if quick else 3.0
    warm, per_vehicle = FLEET_WARM, int(50 * duration)
    runs = [(k, 0) for k in counts] + [(k, n) for k in counts for n in instances]
    runs.sort()
    out = []
    for r, (n_veh, n_inst) in enumerate(runs):
        port = SCALEOUT_PORT_BASE + r
        spec_file = tmp / f"scaleout-{r}.json"
        result = tmp / f"scaleout-{r}.npz"
        spec_file.write_text(json.dumps({"port": port, "vehicles": n_veh, "warm": warm,
                                         "per_vehicle": per_vehicle, "encoding": encoding,
                                         "out": str(result)}))
        with contextlib.ExitStack() as stack:
            stack.enter_context(router_child(tmp, port))
            if n_inst == 0:
                children = [stack.enter_context(echo_child(tmp, port, via_router=True))]
            else:  # one after the other: each joins knowing the ones before it
                children = [stack.enter_context(shard_instance_child(tmp, port, i, encoding))
                            for i in range(n_inst)]
            with client(port, encoding) as c:
                c.subscribe()
                if n_inst:
                    c.link.get_replies("vehicle/veh-0000/mag/calibration", 2.0)  # round trip
                run_publisher_child(spec_file, 60 + 3 * duration, "scale-out")
                wait_quiet(c, (warm + per_vehicle) * n_veh)
                got = list(c.headings)
            stack.close()  # stops the children: their CPU time and last counters
            counters = [ch.final_counters() for ch in children]
        data = np.load(result)
        sent = data["sent"]
        lat = []
        for t_rx, key, payload in got:
            j = int(key.split("/")[1][4:])
            i = heading_seq(payload)
            if warm <= i < warm + per_vehicle:
                lat.append(t_rx - sent[(i - warm) * n_veh + j])
        dropped: dict = {}
        for cnt in counters:
            for reason, n in (cnt.get("dropped") or {}).items():
                dropped[reason] = dropped.get(reason, 0) + n
        served = {f"bench-{i}": _served_count(ch.log_path) for i, ch in enumerate(children)
                  } if n_inst else {}
        out.append(ScaleoutResult(
            "magsphere run --shard" if n_inst else "bare zenoh echo", max(n_inst, 1), n_veh,
            len(sent), len(lat), np.array(lat, dtype=np.int64), float(data["late"]),
            float(sum(ch.cpu_s for ch in children)), served, dropped))
    return out


def _served_count(log_path: Path) -> int:
    """Pipelines an instance created (its share of the vehicles), from its log."""
    return log_path.read_text(errors="replace").count(": pipeline created")


# ------------------------------------------------------------------ report
def report(lat: list[LatencyResult], thr: list[ThroughputResult], fleet: list[FleetResult],
           fleet_encoding: str, sustained: list[SustainedResult] | None = None,
           scaleout: list[ScaleoutResult] | None = None) -> None:
    if lat:
        report_latency(lat)
    if thr:
        report_throughput(thr)
    if sustained:
        report_sustained(sustained, fleet_encoding)
    if fleet:
        report_fleet(fleet, fleet_encoding)
    if scaleout:
        report_scaleout(scaleout, fleet_encoding)


def cpu_ratio_line(fleet: list[FleetResult], vehicles: int = TARGET_VEHICLES) -> str:
    """The service's CPU per frame over the bare Python echo's at ``vehicles`` (c)."""
    def per_frame(path: str) -> float:
        for r in fleet:
            if r.path == path and r.vehicles == vehicles:
                return 1e6 * r.counters.get("cpu_s", float("nan")) / (
                    r.sent + FLEET_WARM * r.vehicles)
        return float("nan")

    svc, echo = per_frame("magsphere run"), per_frame("bare zenoh echo")
    ratio = svc / echo if echo > 0 else float("nan")
    verdict = ("met" if ratio <= TARGET_CPU_RATIO else "NOT met") if ratio == ratio else "n/a"
    return (f"CPU per frame at {vehicles} vehicles, service / bare Python echo (same run): "
            f"{fmt(svc)} / {fmt(echo)} µs = **{fmt(ratio)}x** (target <= "
            f"{TARGET_CPU_RATIO:g}x: {verdict})")


def report_scaleout(res: list[ScaleoutResult], encoding: str) -> None:
    print(f"### (d) scale-out: N sharded instances through one router, K vehicles at 50 Hz "
          f"({encoding})\n")
    rows = []
    best: dict[tuple[str, int], int] = {}
    for r in res:
        frac = r.received / r.sent if r.sent else float("nan")
        p99 = ms(r.lat_ns, 99)
        rows.append([r.path, r.instances, r.vehicles, r.sent, r.received, f"{frac:.4f}",
                     fmt(ms(r.lat_ns, 50)), fmt(p99),
                     fmt(float(r.lat_ns.max()) / 1e6 if len(r.lat_ns) else float("nan")),
                     fmt(r.late_s * 1e3),
                     fmt(1e6 * r.cpu_s / (r.sent + FLEET_WARM * r.vehicles)),
                     " / ".join(str(n) for n in r.served.values()) or "-",
                     r.dropped or ("-" if r.path.startswith("bare") else "none")])
        if frac >= 0.999 and p99 < TARGET_P99_MS:
            k = (r.path, r.instances)
            best[k] = max(best.get(k, 0), r.vehicles)
    print(table(["path", "instances", "vehicles", "frames sent", "headings received",
                 "received fraction", "p50 ms", "p99 ms", "max ms", "publisher late max ms",
                 "CPU µs/frame (all instances)", "vehicles per instance", "dropped"], rows))
    counts = sorted({r.vehicles for r in res})
    print(f"\nVehicles served (every frame answered, p99 < {TARGET_P99_MS:g} ms), largest K "
          f"of {counts} tried:\n")
    summary = [["bare zenoh echo (via router)", best.get(("bare zenoh echo", 1), "none")]]
    for n in sorted({r.instances for r in res if not r.path.startswith("bare")}):
        summary.append([f"magsphere x{n}", best.get(("magsphere run --shard", n), "none")])
    print(table(["path", "vehicles at p99 < 2 ms"], summary))
    print(f"\nEvery process (router, publisher child, instances, this subscriber) shares "
          f"the machine's {os.cpu_count()} cores: past them more instances add no CPU, "
          "only routing and hand-offs. Each instance receives every frame (wildcard "
          "subscription) and drops the others' vehicles in its `accept` filter.\n")


def report_latency(lat: list[LatencyResult]) -> None:
    print("### (a) latency: raw frame published -> heading received (500 Hz, raw + accel, "
          f"after {LATENCY_WARMUP} warm-up samples)\n")
    rows = []
    for r in lat:
        rows.append([r.name, r.sent, r.received, fmt(ms(r.lat_ns, 50)), fmt(ms(r.lat_ns, 99)),
                     fmt(float(r.lat_ns.max()) / 1e6 if len(r.lat_ns) else float("nan")),
                     fmt(r.late_s * 1e3)])
    print(table(["path", "sent", "received", "p50 ms", "p99 ms", "max ms",
                 "publisher late max ms"], rows))
    worst = max((ms(r.lat_ns, 99) for r in lat if r.name.startswith("magsphere")),
                default=float("nan"))
    print(f"\nTarget p99 < {TARGET_P99_MS:g} ms: "
          f"{'met' if worst < TARGET_P99_MS else 'NOT met'} (worst service p99 {fmt(worst)} ms)\n")


def report_throughput(thr: list[ThroughputResult]) -> None:
    print("### (b) throughput: raw frames as fast as possible (publisher BLOCK)\n")
    rows = []
    for r in thr:
        st = r.counters
        rows.append([r.name, r.frames, fmt(r.frames / r.publish_s), st.get("used", "-"),
                     r.received, fmt(r.received / r.span_s if r.span_s > 0 else float("nan")),
                     st.get("dropped", {}) or "none"])
    print(table(["frames", "published", "published/s", "used by service", "headings received",
                 "received/s", "service dropped"], rows))
    best = max((r.received / r.span_s for r in thr if r.span_s > 0), default=float("nan"))
    print(f"\nTarget >= {TARGET_FPS} frames/s: {'met' if best >= TARGET_FPS else 'NOT met'} "
          f"(best {fmt(best)} headings/s)\n")


def report_sustained(res: list[SustainedResult], encoding: str) -> None:
    print(f"### (b2) sustained rate: one vehicle paced by a publisher process ({encoding})\n")
    rows, best = [], 0.0
    for r in res:
        dropped = r.counters.get("dropped") or {}
        ok = r.received == r.sent and not dropped
        if ok:
            best = max(best, r.rate_hz)
        rows.append([fmt(r.rate_hz), r.sent, fmt(r.send_rate), r.received,
                     fmt(ms(r.lat_ns, 50)), fmt(ms(r.lat_ns, 99)),
                     fmt(r.counters.get("service_p99_ms", float("nan"))),
                     fmt(1e6 * r.counters.get("cpu_s", float("nan"))
                         / (r.sent + SUSTAINED_WARM)),
                     dropped or "none", "yes" if ok else "no"])
    print(table(["target rate /s", "frames", "sent/s", "headings received", "p50 ms", "p99 ms",
                 "in-service p99 ms", "service CPU µs/frame", "service dropped", "sustained"],
                rows))
    print(f"\nTarget >= {TARGET_FPS} frames/s sustained (all used and answered, nothing "
          f"dropped): {'met' if best >= TARGET_FPS else 'NOT met'} (highest rate sustained: "
          f"{fmt(best) if best else 'none'} /s)\n")


def report_fleet(fleet: list[FleetResult], fleet_encoding: str) -> None:
    print(f"### (c) fleet: K vehicles at 50 Hz each, spread over 20 ms ({fleet_encoding})\n")
    rows = []
    ok = served = 0
    for r in fleet:
        frac = r.received / r.sent if r.sent else float("nan")
        p99 = ms(r.lat_ns, 99)
        rows.append([r.path, r.vehicles, r.sent, fmt(r.send_rate), r.received, f"{frac:.4f}",
                     fmt(ms(r.lat_ns, 50)), fmt(p99),
                     fmt(float(r.lat_ns.max()) / 1e6 if len(r.lat_ns) else float("nan")),
                     fmt(r.late_s * 1e3), fmt(r.join_ms),
                     fmt(r.counters.get("service_p50_ms", float("nan"))),
                     fmt(r.counters.get("service_p99_ms", float("nan"))),
                     fmt(1e6 * r.counters.get("cpu_s", float("nan"))
                         / (r.sent + FLEET_WARM * r.vehicles)),
                     r.counters.get("dropped") or ("-" if r.path.startswith("bare")
                                                   else "none"),
                     " + ".join(fmt(r.cores.get(k, float("nan")))
                                for k in ("publisher", "service", "subscriber"))
                     + f" = {fmt(sum(r.cores.values()))}"])
        if r.path.startswith("magsphere") and frac >= 0.999:
            if p99 < TARGET_P99_MS:
                ok = max(ok, r.vehicles)
            if not r.counters.get("dropped"):
                served = max(served, r.vehicles)
    print(table(["path", "vehicles", "frames sent", "sent/s", "headings received",
                 "received fraction", "p50 ms", "p99 ms", "max ms", "publisher late max ms",
                 "join max ms", "in-service p50 ms", "in-service p99 ms",
                 "service CPU µs/frame", "service dropped",
                 "cores: publisher + service + subscriber"], rows))
    print("\nbare zenoh echo (baseline, same run): a child that republishes every raw "
          "payload unchanged on the vehicle's heading key through one publisher per vehicle "
          "(`--echo-child`): the floor Zenoh and Python set on this machine."
          + (f" {NATIVE_PATH}: the same echo in Rust (benchmarks/native_echo), Zenoh's "
             "own floor here." if NATIVE_ECHO else ""))
    print("\nservice CPU: user + system time of the service process (all its threads: "
          "Zenoh's, the processing and the estimator thread) from ready to stop, over every "
          "frame it was sent.")
    print(f"\ncores: the mean CPU cores each process used over the measured phase (the "
          f"publisher child's own figure; the others sampled from /proc every 20 ms), of "
          f"the {os.cpu_count()} this machine has: when the total nears that, every "
          f"process waits for a core and the latency is the machine's, not one process's.")
    print("\nin-service: from the service's transport callback to the heading handed to "
          "Zenoh, over the last 8192 headings (the service's own figure, status keys "
          "latency_p50_ms/latency_p99_ms); the rest of the end-to-end figure is Zenoh, "
          "the publisher and this process's subscriber on the same two cores.")
    print(f"\nTarget >= {TARGET_VEHICLES} vehicles at 50 Hz (all received, p99 < "
          f"{TARGET_P99_MS:g} ms): {'met' if ok >= TARGET_VEHICLES else 'NOT met'} "
          f"(largest K meeting it: {ok or 'none'}; largest K with every frame answered "
          f"and none dropped, at any latency: {served or 'none'})")
    print("\n" + cpu_ratio_line(fleet) + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.service", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="shorter runs (CI)")
    parser.add_argument("--encoding", choices=("json", "binary", "both"), default="both",
                        help="payload encoding for (a) and (b) (default both)")
    parser.add_argument("--fleet-encoding", choices=("json", "binary"), default="json")
    parser.add_argument("--vehicles", type=int, nargs="*", default=None,
                        help="fleet sizes for (c) (default 50 100 200 300; --quick 50 200)")
    parser.add_argument("--rates", type=float, nargs="*", default=None,
                        help="paced rates for (b2) (default 10000 20000 25000 30000; "
                             "--quick 10000 20000)")
    parser.add_argument("--scaleout-vehicles", type=int, nargs="*", default=None,
                        help="fleet sizes for (d) (default 50 100 200 300; --quick 50 150)")
    parser.add_argument("--only", choices=("latency", "throughput", "sustained", "fleet",
                                           "scaleout"),
                        nargs="*",
                        default=None, help="run only these parts (default: all)")
    parser.add_argument("--service-config", metavar="FILE", default=None,
                        help="a service TOML passed to every service child (A/B runs)")
    parser.add_argument("--native-echo", metavar="PATH", default=None,
                        help="the native echo binary (cargo build --release --manifest-path "
                             "benchmarks/native_echo/Cargo.toml): a third path in (c)")
    parser.add_argument("--echo-child", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--echo-client", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--router-child", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--publisher-child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.echo_child is not None:
        return run_echo(args.echo_child, as_client=args.echo_client)
    if args.router_child is not None:
        return run_router(args.router_child)
    if args.publisher_child is not None:
        return run_publisher(args.publisher_child)
    encodings = ["json", "binary"] if args.encoding == "both" else [args.encoding]
    if args.service_config:
        SERVICE_ARGS[:] = ["--config", str(Path(args.service_config).resolve())]
    if args.native_echo:
        exe = Path(args.native_echo).resolve()
        if not os.access(exe, os.X_OK):
            parser.error(f"--native-echo {args.native_echo}: not an executable file (build it: "
                         "cargo build --release --manifest-path benchmarks/native_echo/Cargo.toml)")
        NATIVE_ECHO[:] = [str(exe)]
    counts = args.vehicles or ([50, 200] if args.quick else [50, 100, 200, 300])
    print("## magsphere service benchmark" + (" (--quick)" if args.quick else "") + "\n")
    print(machine_line() + "\n")
    load = os.getloadavg()[0]
    print(f"load average (1 min) before the run: {load:.2f}"
          + (" -- other processes are using the CPU: the figures below are pessimistic"
             if load > 0.5 else "") + "\n")
    warn = pinning_warning(_NUMPY_WAS_IMPORTED)
    if warn:
        print(warn + "\n")
    cal = warm_calibration()
    with tempfile.TemporaryDirectory(prefix="magsphere-bench-") as d:
        tmp = Path(d)
        state = tmp / "state"
        state.mkdir()
        scale_counts = args.scaleout_vehicles or ([50, 150] if args.quick
                                                  else [50, 100, 200, 300])
        for v in ["bench"] + [f"veh-{j:04d}" for j in range(max(counts + scale_counts))]:
            save_calibration(str(state / f"{v}.calibration.json"), cal)
        parts = set(args.only or ("latency", "throughput", "sustained", "fleet", "scaleout"))
        lat = bench_latency(tmp, args.quick, encodings) if "latency" in parts else []
        thr = (bench_throughput(tmp, args.quick, encodings, PORT_BASE + 10)
               if "throughput" in parts else [])
        rates = args.rates or ([10_000, 20_000] if args.quick
                               else [10_000, 20_000, 25_000, 30_000])
        sustained = (bench_sustained(tmp, args.quick, args.fleet_encoding, PORT_BASE + 30,
                                     rates) if "sustained" in parts else [])
        fleet = (bench_fleet(tmp, args.quick, args.fleet_encoding, PORT_BASE + 20, counts)
                 if "fleet" in parts else [])
        scaleout = (bench_scaleout(tmp, args.quick, args.fleet_encoding, scale_counts)
                    if "scaleout" in parts else [])
    report(lat, thr, fleet, args.fleet_encoding, sustained, scaleout)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
