"""What a sharded instance pays to receive only its vehicles: wildcard + filter, or per key.

A publisher (this process) sends ``--vehicles`` raw streams at ``--rate-hz``, spread
evenly over each period; a subscriber child owns 1/``--instances`` of the vehicles
(rendezvous hashing, as ``magsphere run --shard``) and receives them one of three ways:

* ``wildcard``: ``vehicle/*/mag/raw`` and no filter: every frame reaches the
  callback (an unsharded fleet process; the baseline);
* ``filter``: the same wildcard with ``ZenohLink.subscribe(accept=...)`` dropping the
  frames of the vehicles it does not own before the payload is copied (what
  ``magsphere/shard.py`` does);
* ``per_key``: one subscription per owned vehicle key: Zenoh routes the others
  away before they reach this process.

Reported: the subscriber's CPU (user + system, ``time.process_time`` of the child)
per second and per owned frame, and the frames its callback got. Ratios are
against the ``wildcard`` run of the same invocation. Loopback only
(tcp/127.0.0.1, ports 17910-17919, multicast scouting off).

    python -m benchmarks.shard_routing [--vehicles 60] [--rate-hz 50] [--seconds 5]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import textwrap
import time

from magsphere.online.types import MagSample
from magsphere.transport import wire
from magsphere.transport.zenoh_io import ZenohLink, ZenohSettings

from benchmarks._common import machine_line, table

PORT = 17910

CHILD = textwrap.dedent("""
    import json, sys, time
    from magsphere import rendezvous
    from magsphere.transport.zenoh_io import ZenohLink, ZenohSettings, vehicle_from_key
    mode, port, seconds, instances, vehicles = (sys.argv[1], int(sys.argv[2]),
        float(sys.argv[3]), json.loads(sys.argv[4]), json.loads(sys.argv[5]))
    mine = {v for v in vehicles if rendezvous.owner(v, instances) == instances[0]}
    got = [0]
    def cb(key, payload, enc, att):
        got[0] += 1
    tmpl = "vehicle/{vehicle}/mag/raw"
    link = ZenohLink(ZenohSettings(mode="peer", listen=(), connect=(f"tcp/127.0.0.1:{port}",)))
    link.open()
    link.wait_for_peers(1, 10.0)
    if mode == "per_key":
        for v in sorted(mine):
            link.subscribe(tmpl.replace("{vehicle}", v), cb)
    else:
        cache = {}
        def accept(key):
            v = cache.get(key)
            if v is None:
                v = cache[key] = vehicle_from_key(key, tmpl)
            return v in mine
        link.subscribe("vehicle/*/mag/raw", cb, accept=accept if mode == "filter" else None)
    print("ready", flush=True)
    sys.stdin.readline()                      # the publisher is warmed up
    got[0] = 0
    c0, t0 = time.process_time(), time.monotonic()
    sys.stdin.readline()                      # the publisher is done
    cpu, wall = time.process_time() - c0, time.monotonic() - t0
    print(json.dumps({"cpu_s": cpu, "wall_s": wall, "got": got[0], "mine": len(mine)}),
          flush=True)
    link.close()
""")


def run(mode: str, vehicles: list[str], instances: list[str], rate_hz: float,
        seconds: float) -> dict:
    link = ZenohLink(ZenohSettings(mode="peer", listen=(f"tcp/127.0.0.1:{PORT}",)))
    link.open()
    try:
        child = subprocess.Popen(
            [sys.executable, "-c", CHILD, mode, str(PORT), str(seconds), json.dumps(instances),
             json.dumps(vehicles)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert child.stdout.readline().strip() == "ready"
        pubs = [link.publisher(f"vehicle/{v}/mag/raw", wire.ENCODING_JSON) for v in vehicles]
        time.sleep(0.3)  # the child's declarations arrive
        payload = wire.mag_to_json(MagSample(1.0, 1, (10.0, -20.0, 30.0)))
        step = 1.0 / (rate_hz * len(pubs))

        def publish(duration: float) -> int:
            n, t0 = 0, time.monotonic()
            end = t0 + duration
            while True:
                due = t0 + n * step
                now = time.monotonic()
                if now >= end:
                    return n
                if due > now:
                    time.sleep(due - now)
                pubs[n % len(pubs)].put(payload)
                n += 1

        publish(1.0)
        child.stdin.write("go\n")
        child.stdin.flush()
        sent = publish(seconds)
        time.sleep(0.2)
        child.stdin.write("done\n")
        child.stdin.flush()
        res = json.loads(child.stdout.readline())
        child.wait(timeout=10)
        res["sent"] = sent
        return res
    finally:
        link.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, default=60)
    ap.add_argument("--instances", type=int, default=3)
    ap.add_argument("--rate-hz", type=float, default=50.0)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--repeat", type=int, default=2)
    a = ap.parse_args(argv)
    vehicles = [f"bench-{k:04d}" for k in range(a.vehicles)]
    instances = [f"inst-{k}" for k in range(a.instances)]
    print(machine_line())
    rows, base = [], None
    for rep in range(a.repeat):
        for mode in ("wildcard", "filter", "per_key"):
            r = run(mode, vehicles, instances, a.rate_hz, a.seconds)
            cpu_per_s = r["cpu_s"] / r["wall_s"]
            per_owned = r["cpu_s"] / max(1, r["sent"] * r["mine"] / a.vehicles) * 1e6
            if mode == "wildcard":
                base = cpu_per_s
            rows.append([str(rep + 1), mode, f"{r['sent']}", f"{r['got']}", f"{r['mine']}",
                         f"{cpu_per_s:.3f}", f"{per_owned:.1f}", f"{cpu_per_s / base:.2f}"])
    print(f"{a.vehicles} vehicles at {a.rate_hz:g} Hz, the subscriber owns 1/{a.instances} "
          f"of them (rendezvous), {a.seconds:g} s per run")
    print(table(["run", "mode", "sent", "callbacks", "owned vehicles", "CPU (cores)",
                 "CPU us per owned frame", "vs wildcard"], rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
