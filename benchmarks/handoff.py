"""What the hand-off to the processing thread costs, without Zenoh (issue 15, item 2).

200 warm vehicles, JSON raw frames arriving one at a time (a producer thread
sleeping between frames, about 10 000 frames/s as in ``benchmarks.service`` (c)),
each frame either

- **queued**: ``Service.submit`` on the producer thread, ``Service.run`` taking it on
  the processing thread (the service as it runs: a thread wake-up and an
  interpreter-lock hand-over per frame when frames arrive alone), or
- **inline**: ``Service.process`` on the producer thread itself (no hand-off).

Sinks encode the heading JSON and publish nothing. Prints the process's CPU time
(all threads: producer, processing, estimator) per frame for each, interleaved
repetitions, and the ratio queued / inline in the same run. The difference is
what one hand-off per frame costs on this machine; Zenoh's own threads and the
Python callback thread (``benchmarks.service``) come on top. Nothing is asserted.

Run from the repository root: ``python -m benchmarks.handoff [--quick]``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Iterator  # noqa: E402

from magsphere.transport import wire  # noqa: E402

from benchmarks._common import fmt, machine_line, median, table  # noqa: E402
from benchmarks.service import level_payloads, warm_calibration  # noqa: E402
from magsphere.persistence import save_calibration  # noqa: E402
from magsphere.service import Frame, Service  # noqa: E402
from magsphere.service_config import config_from_document  # noqa: E402

VEHICLES = 200
PERIOD_S = 1e-4  # between two frames: 10 000 frames/s
WARM = 30  # samples per vehicle before the measured ones (pipelines created)


class _EncodeSink:
    def heading(self, vehicle, out) -> None:
        wire.heading_to_json(out)

    def calibration(self, vehicle, cal) -> None:
        pass

    def status(self, vehicle, status) -> None:
        pass


def _frames(raw: list[bytes], first: int, last: int) -> Iterator[Frame]:
    for i in range(first, last):
        for j in range(VEHICLES):
            yield Frame("mag", f"veh-{j:04d}", raw[i], wire.ENCODING_JSON, time.monotonic_ns())


def _paced(frames: Iterator[Frame], fn: Callable[[Frame], object]) -> int:
    """fn(frame) every PERIOD_S, sleeping (no CPU) in between; frames sent."""
    t0, n = time.perf_counter(), 0
    for f in frames:
        dt = t0 + n * PERIOD_S - time.perf_counter()
        if dt > 0:
            time.sleep(dt)
        fn(f)
        n += 1
    return n


def run_once(state: str, raw: list[bytes], samples: int, mode: str) -> float:
    """CPU µs per frame of the whole process, ``mode`` "queued" or "inline"."""
    cfg = config_from_document({"service": {"vehicle": "*", "state_dir": state,
                                            "field_strength": 50.0,
                                            "new_vehicles_per_s": 100_000}})
    svc = Service(cfg, [_EncodeSink()])
    est = svc.start_estimator_thread()
    for f in _frames(raw, 0, WARM):
        svc.process(f)
    est.wait_idle()
    loop = None
    if mode == "queued":
        loop = threading.Thread(target=svc.run, name="processing", daemon=True)
        loop.start()
        time.sleep(0.1)
    sent: list[int] = []
    fn = svc.submit if mode == "queued" else svc.process
    producer = threading.Thread(
        target=lambda: sent.append(_paced(_frames(raw, WARM, WARM + samples), fn)))
    c0 = time.process_time()
    producer.start()
    producer.join()
    if loop is not None:
        while svc.queue.qsize():
            time.sleep(0.005)
    est.wait_idle()
    cpu = time.process_time() - c0
    if loop is not None:
        svc.stop_event.set()
        loop.join()
    return 1e6 * cpu / sent[0]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.handoff", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="shorter runs (CI)")
    args = parser.parse_args(argv)
    samples, reps = (60, 1) if args.quick else (270, 3)
    print("## magsphere hand-off benchmark" + (" (--quick)" if args.quick else "") + "\n")
    print(machine_line() + "\n")
    print(f"load average (1 min) before the run: {os.getloadavg()[0]:.2f}\n")
    cal = warm_calibration()
    raw, _ = level_payloads(WARM + samples, "json")
    res: dict[str, list[float]] = {"inline": [], "queued": []}
    with tempfile.TemporaryDirectory(prefix="magsphere-handoff-") as state:
        for j in range(VEHICLES):
            save_calibration(os.path.join(state, f"veh-{j:04d}.calibration.json"), cal)
        for _ in range(reps):
            for mode in ("inline", "queued"):
                res[mode].append(run_once(state, raw, samples, mode))
    rows = [[m, VEHICLES * samples, " / ".join(fmt(x) for x in v), fmt(median(v))]
            for m, v in res.items()]
    print(table(["path", "frames per run", "CPU µs/frame (each run)", "median"], rows))
    ratio = median(res["queued"]) / median(res["inline"])
    print(f"\nqueued / inline (same run): {fmt(ratio)}x; one hand-off per frame costs "
          f"{fmt(median(res['queued']) - median(res['inline']))} µs of CPU here.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
