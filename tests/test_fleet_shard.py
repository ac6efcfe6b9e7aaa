"""A sharded fleet across processes (issue 15): kill -9 an instance, restart it, add one.

On loopback only: a Zenoh router child (multicast scouting and gossip off), three
``magsphere run --vehicle '*' --shard`` children in client mode, a
``magsphere simulate`` child publishing 60 vehicles at 20 Hz, and this process
listening to every heading, status and calibration record. Ports 17900-17909 are
this file's. Run it under the shared lock (it opens fixed ports):

    flock /tmp/magsphere-net.lock .venv/bin/python -m pytest -q tests/test_fleet_shard.py
"""

from __future__ import annotations

import contextlib
import json
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from magsphere.transport.zenoh_io import ZenohLink, ZenohSettings
from testkit import ROOT, child_env, wait_until

from magsphere import rendezvous

ROUTER_PORT = 17900
ROUTER = f"tcp/127.0.0.1:{ROUTER_PORT}"
VEHICLES = [f"fleet-{k:04d}" for k in range(60)]
RATE_HZ = 20.0
WINDOW_S = 0.5
#: Where a heading that left the killed instance just before the kill may still be
#: on its way (s): the new owner's headings are those that arrive later.
IN_FLIGHT_S = 0.05

ROUTER_CODE = textwrap.dedent(f"""
    import json, signal, sys, threading, zenoh
    cfg = {{"mode": "router", "listen": {{"endpoints": ["{ROUTER}"]}},
           "connect": {{"endpoints": []}},
           "scouting": {{"multicast": {{"enabled": False}}, "gossip": {{"enabled": False}},
                        "delay": 20}}}}
    conf = zenoh.Config.from_json5(json.dumps(cfg))
    assert conf.get_json("scouting/multicast/enabled") == "false"
    s = zenoh.open(conf)
    print("router up", file=sys.stderr, flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    stop.wait()
    s.close()
""")


def _config(tmp: Path, instance: str) -> Path:
    path = tmp / f"{instance}.toml"
    path.write_text(textwrap.dedent(f"""
        [service]
        status_period_s = 0.25
        field_strength = 50.0
        [zenoh]
        mode = "client"
        connect = ["{ROUTER}"]
        accel = false
        [fleet]
        instance_id = "{instance}"
        handover_window_s = {WINDOW_S}
        join_timeout_s = 2.0
        [estimator]
        min_samples = 60
        evaluate_every = 20
        # the handover timing is measured without the output stage's per-sample cost:
        # with it (250-290 us per frame, docs/benchmarks.md) four instances plus the
        # publisher fall behind on 2 loaded cores and a handed-over vehicle's queued
        # frames are still answered 1.9-2.6 s later (seen twice); the stage's own
        # output is tested in test_service_output.py
        [output]
        per_sample = false
    """))
    return path


class Child:
    def __init__(self, name: str, cmd: list[str], log: Path) -> None:
        self.name, self.log_path = name, log
        with open(log, "wb") as fh:
            self.proc = subprocess.Popen(cmd, cwd=ROOT, env=child_env(),
                                         stdout=subprocess.DEVNULL, stderr=fh)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_log(self, text: str, timeout_s: float = 20.0) -> None:
        ok = wait_until(lambda: text in self.log() or self.proc.poll() is not None, timeout_s,
                        0.02)
        assert ok and text in self.log(), f"{self.name}: no {text!r}:\n{self.log()[-3000:]}"

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)


@dataclass
class Seen:
    """What this process heard: (arrival, ...) per vehicle, thread-safe."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    headings: dict[str, list[tuple[float, int, str, bool]]] = field(
        default_factory=lambda: defaultdict(list))
    records: dict[str, list[tuple[float, str]]] = field(default_factory=lambda: defaultdict(list))
    status: dict[str, tuple[float, str]] = field(default_factory=dict)  # vehicle -> newest
    by_instance: dict[str, dict] = field(default_factory=dict)  # instance -> newest fleet

    def on_heading(self, key, payload, encoding, attachment) -> None:
        h = json.loads(payload)
        with self.lock:
            self.headings[key.split("/")[1]].append(
                (time.monotonic(), h["seq"], h["state"], h["heading_deg"] is not None))

    def on_record(self, key, payload, encoding, attachment) -> None:
        with self.lock:
            self.records[key.split("/")[1]].append((time.monotonic(), json.loads(payload)[
                "created"]))

    def on_status(self, key, payload, encoding, attachment) -> None:
        st = json.loads(payload)
        fl = st["fleet"]
        with self.lock:
            self.status[key.split("/")[1]] = (time.monotonic(), fl["instance"])
            self.by_instance[fl["instance"]] = {**fl, "dropped": st["dropped"]}

    def servers(self, since: float) -> dict[str, str]:
        """vehicle -> the instance of its newest status, among statuses newer than since."""
        with self.lock:
            return {v: inst for v, (t, inst) in self.status.items() if t > since}


def _expected(instances: list[str]) -> dict[str, str]:
    return {v: rendezvous.owner(v, instances) for v in VEHICLES}


def _settled(seen: Seen, instances: list[str], since: float) -> bool:
    return seen.servers(since) == _expected(instances)


def _handed_out(seen: Seen, instances: list[str], total: int) -> bool:
    """The newest statuses of these instances count ``total`` handovers out, none running."""
    with seen.lock:
        fl = [seen.by_instance.get(i, {}) for i in instances]
    return (all(f.get("handing_out") == 0 for f in fl)
            and sum(f.get("handovers_out", 0) for f in fl) == total)


def _double_served(heads: list[tuple[float, int, str, bool]], t0: float) -> list[float]:
    """Lengths (s) of the stretches after t0 in which a vehicle's seqs were answered twice
    (a stretch ends where no seq was answered twice for 10 sample periods)."""
    first: dict[int, float] = {}
    dup: list[float] = []
    for t, seq, _, _ in heads:
        if t <= t0:
            continue
        if seq in first:
            dup.append(first[seq])
        else:
            first[seq] = t
    dup.sort()
    spans, start = [], None
    for i, t in enumerate(dup):
        if start is None:
            start = t
        if i + 1 == len(dup) or dup[i + 1] - t > 10 / RATE_HZ:
            spans.append(t - start + 1 / RATE_HZ)
            start = None
    return spans


def test_kill_restart_and_join_hand_over_with_replicated_calibrations(tmp_path) -> None:
    children: dict[str, Child] = {}
    seen = Seen()

    def instance(name: str) -> Child:
        c = Child(name, [sys.executable, "-m", "magsphere", "run", "--config",
                         str(_config(tmp_path, name)), "--vehicle", "*", "--shard",
                         "--state-dir", str(tmp_path / f"state-{name}")],
                  tmp_path / f"{name}-{time.monotonic_ns()}.log")
        children[f"{name}-{len(children)}"] = c
        return c

    with contextlib.ExitStack() as stack:
        router = Child("router", [sys.executable, "-c", ROUTER_CODE], tmp_path / "router.log")
        stack.callback(lambda: [c.stop() for c in (*children.values(), router)])
        router.wait_log("router up", 10.0)
        link = ZenohLink(ZenohSettings(mode="client", connect=(ROUTER,), connect_timeout_ms=5000))
        link.open()
        stack.callback(link.close)
        link.subscribe("vehicle/*/heading", seen.on_heading)
        link.subscribe("vehicle/*/mag/calibration", seen.on_record)
        link.subscribe("vehicle/*/mag/status", seen.on_status)

        live = ["i1", "i2", "i3"]
        procs = {n: instance(n) for n in live}
        for c in procs.values():
            c.wait_log("magsphere running")
        assert wait_until(lambda: len(link.liveliness_alive("magsphere/instances/*", 1.0)) == 3,
                          10.0)
        sim = Child("simulate", [sys.executable, "-m", "magsphere", "simulate", "--vehicle",
                                 "fleet", "--vehicles", str(len(VEHICLES)), "--connect", ROUTER,
                                 "--rate-hz", str(RATE_HZ), "--scenario", "tumble",
                                 "--samples", "1400", "--speed", "1"], tmp_path / "sim.log")
        children["simulate"] = sim
        t_start = time.monotonic()

        # -- 3 instances: each vehicle served by its rendezvous owner, all calibrated
        def calibrated() -> bool:
            with seen.lock:
                return all(seen.records.get(v) and seen.headings.get(v) and
                           seen.headings[v][-1][2] == "accepted" for v in VEHICLES)
        assert wait_until(calibrated, 30.0, 0.1), (sim.log(), procs["i1"].log()[-2000:])
        assert wait_until(lambda: _settled(seen, live, t_start), 5.0, 0.05), seen.servers(t_start)

        # -- kill -9 i3: its vehicles are served again within 2 s, warm from its record
        lost = sorted(v for v, o in _expected(live).items() if o == "i3")
        with seen.lock:
            last_record = {v: seen.records[v][-1][1] for v in lost}
        procs["i3"].proc.send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        procs["i3"].proc.wait(timeout=5)
        live = ["i1", "i2"]

        def resumed() -> bool:
            with seen.lock:
                return all(any(t > t_kill + IN_FLIGHT_S for t, *_ in seen.headings[v])
                           for v in lost)
        assert wait_until(resumed, 5.0, 0.02)
        gaps, firsts = {}, {}
        with seen.lock:
            for v in lost:
                first = next(h for h in seen.headings[v] if h[0] > t_kill + IN_FLIGHT_S)
                gaps[v], firsts[v] = first[0] - t_kill, first
        assert max(gaps.values()) < 2.0, gaps
        assert all(f[2] == "accepted" and f[3] for f in firsts.values()), firsts
        # the new owner announced the very record i3 had published last
        assert wait_until(lambda: all(
            any(t > t_kill and c == last_record[v] for t, c in seen.records[v]) for v in lost),
            5.0, 0.05), {v: seen.records[v][-2:] for v in lost}
        t_after_kill = time.monotonic()
        assert wait_until(lambda: _settled(seen, live, t_after_kill), 5.0, 0.05)

        # -- i3 restarts (same id, as systemd would): it takes back exactly its vehicles
        t_back = time.monotonic()
        procs["i3"] = instance("i3")
        procs["i3"].wait_log("magsphere running")
        live = ["i1", "i2", "i3"]
        assert wait_until(lambda: _handed_out(seen, live, len(lost)) and
                          _settled(seen, live, time.monotonic() - 0.6), 10.0, 0.05), (
            seen.servers(t_back), seen.by_instance)

        # -- a fourth instance joins: only its vehicles move, about a quarter
        before = _expected(live)
        t_join = time.monotonic()
        procs["i4"] = instance("i4")
        procs["i4"].wait_log("magsphere running")
        live = ["i1", "i2", "i3", "i4"]
        after = _expected(live)
        moved = {v for v in VEHICLES if before[v] != after[v]}
        assert all(after[v] == "i4" for v in moved)
        # about a quarter: 9 of 60 with these ids (a binomial draw, 15 +- 3.4 expected;
        # tests/test_shard.py shows the fraction on 1000 ids)
        assert 0.1 <= len(moved) / len(VEHICLES) <= 0.4, len(moved)
        # (the statuses' counters, not only who publishes: a status may predate the join)
        assert wait_until(lambda: _handed_out(seen, live, len(lost) + len(moved)) and
                          _settled(seen, live, time.monotonic() - 0.6), 10.0, 0.05), (
            seen.servers(t_join), seen.by_instance)
        t_end = time.monotonic()
        time.sleep(0.5)
        sim_alive = sim.proc.poll() is None
        with seen.lock:
            heads = {v: list(h) for v, h in seen.headings.items()}
            fleet = {i: dict(seen.by_instance[i]) for i in live}

    assert sim_alive, "the publisher ended before the test did: raise --samples"
    # counted by the instances: handovers and the time two instances served a vehicle
    assert sum(fleet[i]["handovers_out"] for i in live) == len(lost) + len(moved), fleet
    assert sum(fleet[i]["handovers_in"] for i in ("i1", "i2")) == len(lost), fleet
    for i in live:
        assert fleet[i]["double_served_max_s"] <= WINDOW_S + 0.3, fleet
        assert fleet[i]["owned_vehicles"] == sum(1 for o in after.values() if o == i), fleet
    # seen from outside: a vehicle answered twice for no longer than the window (+ the
    # new owner's start before its token reached the old one)
    spans = {v: _double_served(heads[v], t_back) for v in VEHICLES}
    longest = {v: max(s, default=0.0) for v, s in spans.items()}
    assert max(longest.values()) <= WINDOW_S + 0.5, sorted(longest.items(), key=lambda x: -x[1])
    # the vehicles moved at i3's return and i4's join were served by both for a while
    # (overlap, not a gap, by design); no other vehicle ever was
    assert {v for v, s in spans.items() if s} <= set(lost) | moved, spans
    # nothing lost: from the first accepted heading on, every seq up to the end answered,
    # except, for the killed instance's vehicles, the frames before the takeover
    for v in VEHICLES:
        seqs = sorted({s for _, s, _, _ in heads[v]})
        t_last = max(t for t, *_ in heads[v] if t <= t_end)
        last = max(s for t, s, _, _ in heads[v] if t <= t_last)
        start = next(s for t, s, st, _ in heads[v] if st == "accepted")
        missing = sorted(set(range(start, last + 1)) - set(seqs))
        if v in lost:
            assert len(missing) <= 2.0 * RATE_HZ, (v, missing)
        else:
            assert missing == [], (v, missing)
