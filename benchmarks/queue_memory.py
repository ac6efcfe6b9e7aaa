"""Peak memory of the frame queue under a flood of large payloads (issue 16, item 11).

A child process builds a :class:`magsphere.service.Service` with the default
settings and submits ``--frames`` payloads of ``--size`` bytes (60 000: under the
decoders' 64 KiB limit, so a bound in frames alone queued them all) while nothing
takes frames from the queue (a stalled loop), each a new bytes object as a
transport callback makes. A second child does the same with payloads of 70 000
bytes (over the limit). Each prints its peak RSS (``VmHWM``) before and after the
flood, the frames queued and the bytes held; the table shows the growth.

Run from the repository root: ``python -m benchmarks.queue_memory [--quick]``. The
same command from another checkout's root measures that one (commit ee35e3b: the
queue bounded in frames only).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, sys
def hwm():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
from magsphere.service import Frame, Service
from magsphere.service_config import ServiceConfig, ServiceSection
n, size = int(sys.argv[1]), int(sys.argv[2])
svc = Service(ServiceConfig(service=ServiceSection(vehicle="m", state_dir="")))
before = hwm()
for i in range(n):
    svc.submit(Frame("mag", "m", b"x" * size, "application/json"))
st = svc.status()
print(json.dumps({"before_mb": before, "after_mb": hwm(), "queued": st["queue_depth"],
                  "queue_bytes": st.get("queue_bytes"), "dropped": st["dropped"]}))
"""


def run(n: int, size: int) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, str(n), str(size)], check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20_000)
    ap.add_argument("--size", type=int, default=60_000)
    ap.add_argument("--quick", action="store_true", help="2000 frames (CI)")
    a = ap.parse_args(argv)
    n = 2000 if a.quick else a.frames
    print(f"{n} frames submitted, none taken (default [service] settings)\n")
    print("| payload (bytes) | peak RSS before (MB) | after (MB) | growth (MB) | queued | "
          "queued bytes | dropped |")
    print("|---|---|---|---|---|---|---|")
    for size in (a.size, 70_000):
        r = run(n, size)
        print(f"| {size} | {r['before_mb']:.0f} | {r['after_mb']:.0f} | "
              f"{r['after_mb'] - r['before_mb']:.0f} | {r['queued']} | {r['queue_bytes']} | "
              f"{r['dropped']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
