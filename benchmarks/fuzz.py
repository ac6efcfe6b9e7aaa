"""Fuzz every decoder of the service: 0 exceptions other than its documented error type.

Random mutation of valid seeds (no hypothesis/atheris): bit flips, random bytes,
inserted, deleted, duplicated and truncated ranges, splices of hostile tokens
(``1e999``, ``NaN``, 400- and 5000-digit integers, lone surrogates, deep nesting,
NUL, invalid UTF-8) and, for JSON, structural edits (a value replaced by a
hostile one of any type). Each case goes to its decoder; the outcome is either
a value, the decoder's documented error, or a finding (any other exception).

    python -m benchmarks.fuzz                 # >= 10^6 cases (a few minutes)
    python -m benchmarks.fuzz --quick         # CI smoke: a few seconds
    python -m benchmarks.fuzz --only wire.json --cases 50000 --seed 3

Decoders and their documented error types:

| target        | decoder                                              | error           |
|---------------|------------------------------------------------------|-----------------|
| wire.binary   | transport.wire.decode_any / decode_payload(binary)   | WireError       |
| wire.json     | decode_payload(json), heading/status/calibration_from_json | WireError |
| can.dbc       | transport.can_io.CanCodec.decode (configs/magsphere.dbc) | FrameError  |
| csv.rows      | magsphere.csvlog.read_log (a file per case)          | LogFormatError  |
| config.toml   | magsphere.service_config.load_service_config         | ConfigError     |
| record.json   | online.record.record_from_json, persistence.load_calibration | RecordError |

CDR (ROS 2) is added by registering a target: ``TARGETS.append(Target(...))``
in a module listed in ``EXTRA_TARGET_MODULES`` (imported when present), with
seeds of valid messages and the CDR decoder's documented error type.

Exit status 1 when any finding was seen; the first findings of each target are
printed with their input and traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import random
import sys
import tempfile
import time
import traceback
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import can  # noqa: E402
import numpy as np  # noqa: E402
from magsphere.online import OnlineCalibrator  # noqa: E402
from magsphere.online.config import ConfigError  # noqa: E402
from magsphere.online.record import RecordError, record_from_json, to_record  # noqa: E402
from magsphere.online.types import AccelSample, GyroSample, HeadingOutput, MagSample  # noqa: E402
from magsphere.transport import wire  # noqa: E402
from magsphere.transport.can_io import CanCodec, CanSettings, FrameError  # noqa: E402

from magsphere import sim  # noqa: E402
from magsphere.csvlog import LogFormatError, read_log  # noqa: E402
from magsphere.persistence import load_calibration, record_json  # noqa: E402
from magsphere.service_config import load_service_config  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
#: Modules that may add targets (e.g. the ROS 2 CDR decoder), imported when present.
EXTRA_TARGET_MODULES = ("benchmarks.fuzz_cdr",)
#: Findings kept (printed) per target.
KEEP_FINDINGS = 3

HOSTILE_TOKENS = [
    b"1e999", b"-1e999", b"NaN", b"Infinity", b"-0", b"0x10", b"1_000", b"\xd9\xa1\xd9\xa2",
    b"9" * 400, b"9" * 5000, b"-" + b"9" * 30, b"1e-400", b"4.9e-324", b"1.7976931348623157e308",
    b'"\\ud800"', b'"\\udfff\\ud800"', b'"\\u0000"', b'""', b"null", b"true", b"false",
    b"[]", b"{}", b"[" * 2000 + b"]" * 2000, b"{\"a\":" * 200 + b"1" + b"}" * 200,
    b"\x00", b"\xff\xfe", b"\xc3\x28", b"\xed\xa0\x80", b'"', b",", b":", b"\n", b"\r\n",
    b"=", b"[service]", b"[[x]]", b"'''", b'"""', b"#", b"\\", b"\t",
]
HOSTILE_VALUES: list = [
    10 ** 400, -(10 ** 30), 2 ** 64, 1e308, -1e308, 5e-324, 0, -1, 0.0, -0.0, True, False, None,
    "", "\ud800", "x" * 10_000, [], {}, [[[[[[]]]]]], [1, 2], [1, 2, 3, 4], {"a": 1},
    "accepted", "uT", 1.5, 360.0, -360.0, 4294967296, 65536,
]


@dataclass
class Target:
    """One decoder under fuzz."""

    name: str
    seeds: list[bytes]
    decode: Callable[[bytes, random.Random], object]
    errors: tuple[type[BaseException], ...]
    json_seeds: bool = False  # structural JSON mutation applies
    weight: float = 1.0  # share of the cases


@dataclass
class Result:
    cases: int = 0
    ok: int = 0
    refused: int = 0
    findings: Counter = field(default_factory=Counter)
    examples: list[str] = field(default_factory=list)
    seconds: float = 0.0


# ----------------------------------------------------------------- mutation
def mutate_bytes(data: bytes, rng: random.Random) -> bytes:
    b = bytearray(data)
    for _ in range(rng.choice((1, 1, 1, 2, 2, 3, 4, 8))):
        op = rng.randrange(8)
        n = len(b)
        if op == 0 and n:  # bit flip
            i = rng.randrange(n)
            b[i] ^= 1 << rng.randrange(8)
        elif op == 1 and n:  # random byte
            b[rng.randrange(n)] = rng.randrange(256)
        elif op == 2:  # insert random bytes
            i = rng.randrange(n + 1)
            b[i:i] = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 9)))
        elif op == 3 and n:  # delete a range
            i = rng.randrange(n)
            del b[i:i + rng.randrange(1, 17)]
        elif op == 4 and n:  # duplicate a range
            i = rng.randrange(n)
            j = min(n, i + rng.randrange(1, 65))
            b[j:j] = b[i:j]
        elif op == 5:  # truncate
            del b[rng.randrange(n + 1):]
        else:  # hostile token: inserted or replacing a range
            tok = rng.choice(HOSTILE_TOKENS)
            i = rng.randrange(n + 1)
            j = i + (rng.randrange(0, 12) if rng.random() < 0.5 else 0)
            b[i:j] = tok
    return bytes(b)


def _hostile(rng: random.Random):
    v = rng.choice(HOSTILE_VALUES)
    return rng.uniform(-1e6, 1e6) if v == 1.5 else v


def mutate_json(data: bytes, rng: random.Random) -> bytes:
    """Replace one value (at any depth) of a JSON seed by a hostile one."""
    try:
        obj = json.loads(data)
    except ValueError:
        return mutate_bytes(data, rng)
    paths: list[tuple] = []

    def walk(o, path: tuple) -> None:
        paths.append(path)
        if isinstance(o, dict):
            for k, v in o.items():
                walk(v, (*path, k))
        elif isinstance(o, list):
            for i, v in enumerate(o):
                walk(v, (*path, i))

    walk(obj, ())
    for _ in range(rng.choice((1, 1, 2, 3))):
        path = rng.choice(paths)
        if not path:
            obj = _hostile(rng)
            break
        node = obj
        try:
            for k in path[:-1]:
                node = node[k]
            if isinstance(node, dict) and rng.random() < 0.15:
                node.pop(path[-1], None)  # a key missing
            elif isinstance(node, dict) and rng.random() < 0.1:
                node[rng.choice(["\ud800", "", "x" * 300, "format", "extra"])] = _hostile(rng)
            else:
                node[path[-1]] = _hostile(rng)
        except (KeyError, IndexError, TypeError):
            continue
    try:
        return json.dumps(obj).encode("utf-8", "surrogatepass")
    except (ValueError, TypeError, RecursionError):
        return data


def make_case(t: Target, rng: random.Random) -> bytes:
    r = rng.random()
    if r < 0.03:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(0, 200)))
    seed = rng.choice(t.seeds)
    if t.json_seeds and r < 0.5:
        out = mutate_json(seed, rng)
        return mutate_bytes(out, rng) if rng.random() < 0.2 else out
    return mutate_bytes(seed, rng)


# ------------------------------------------------------------------ targets
def _samples(n: int, rng: np.random.Generator):
    for i in range(n):
        v = tuple(float(x) for x in rng.normal(0, 40, 3))
        yield MagSample(float(i) * 0.02, i, v, i % 3)
        yield AccelSample(float(i) * 0.02, i, (0.1, -0.2, -9.81), 0)
        yield GyroSample(float(i) * 0.02, i, (0.01, 0.0, -0.02), 0)
        yield HeadingOutput(float(i) * 0.02, i, 12.5 * i % 360, None if i % 2 else 3.0,
                            0.8, "accepted", v, "uT", bool(i % 2))


def _record_seeds() -> list[bytes]:
    rng = np.random.default_rng(0)
    out = []
    for conv, fs in (("symmetric", 50.0), ("seed", 50.0), ("symmetric", None)):
        rec = sim.tumble(1500, rng, distortion=sim.Distortion.random(rng, 50.0))
        est = OnlineCalibrator(field_strength=fs, convention=conv)
        est.update_many(rec.raw, rec.accel)
        est.finish()
        out.append(record_json(to_record(est.calibration)).encode())
    return out


def wire_targets() -> list[Target]:
    rng = np.random.default_rng(1)
    samples = list(_samples(8, rng))
    binary = [wire.encode_payload(s, "binary")[0] for s in samples]
    js = [wire.encode_payload(s, "json")[0] for s in samples]
    status = wire.status_to_json({"state": "accepted", "received": 10, "dropped": {"x": 1},
                                  "rate_hz": 50.0, "vehicle": {"faults": {"mag_zero": 0}}})
    records = _record_seeds()
    kinds = ("mag", "accel", "gyro", "heading")

    def dec_binary(data: bytes, r: random.Random):
        if r.random() < 0.5:
            return wire.decode_any(data)
        kind = r.choice(kinds)
        return wire.decode_payload(kind, data, wire.binary_encoding(kind) if r.random() < 0.5
                                   else None)

    def dec_json(data: bytes, r: random.Random):
        pick = r.randrange(8)
        if pick < 4:
            return wire.decode_payload(kinds[pick], data, wire.ENCODING_JSON
                                       if r.random() < 0.7 else None)
        if pick == 4:
            return wire.heading_from_json(data)
        if pick == 5:
            return wire.status_from_json(data)
        return wire.calibration_from_json(data)

    return [
        Target("wire.binary", binary, dec_binary, (wire.WireError,), weight=2.0),
        Target("wire.json", [*js, status, *records], dec_json, (wire.WireError,),
               json_seeds=True, weight=2.0),
    ]


def can_target() -> Target:
    codec = CanCodec.from_settings(CanSettings(interface="virtual", channel="fuzz"))
    rng = np.random.default_rng(2)
    msgs = [codec.encode_sample(s) for s in _samples(8, rng)
            if not isinstance(s, HeadingOutput)]
    ids = sorted({m.arbitration_id for m in msgs})
    seeds = [bytes([m.arbitration_id >> 8 & 0xFF, m.arbitration_id & 0xFF]) + bytes(m.data)
             for m in msgs]

    def dec(data: bytes, r: random.Random):
        arb = (data[0] << 8 | data[1]) if len(data) >= 2 else r.randrange(0x800)
        if r.random() < 0.2:
            arb = r.choice([*ids, r.randrange(0x800), r.randrange(1 << 29)])
        ext = r.random() < 0.05 or arb >= 0x800
        msg = can.Message(arbitration_id=arb, data=data[2:2 + 64], is_extended_id=ext,
                          is_remote_frame=r.random() < 0.02, is_error_frame=r.random() < 0.02,
                          is_fd=len(data) > 10, timestamp=r.choice([0.0, 1e9, -1.0, 12.5]),
                          check=False)
        return codec.decode(msg)

    return Target("can.dbc", seeds, dec, (FrameError,), weight=1.5)


class CaseFile:
    """A file rewritten in place per case (pwrite + ftruncate: 10 us here, where
    truncating open() takes 2.7 ms on this file system)."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)
        self._fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)

    def write(self, data: bytes) -> str:
        os.pwrite(self._fd, data, 0)
        os.ftruncate(self._fd, len(data))
        return self.path


def _file_target(name: str, seeds: list[bytes], reader, errors, tmp: Path,
                 suffix: str, weight: float, json_seeds: bool = False) -> Target:
    case = CaseFile(tmp / f"case{suffix}")

    def dec(data: bytes, r: random.Random):
        return reader(case.write(data))

    return Target(name, seeds, dec, errors, json_seeds=json_seeds, weight=weight)


def csv_target(tmp: Path) -> Target:
    rng = np.random.default_rng(3)
    rec = sim.tumble(30, rng)
    rows = "".join(f"{t:.3f},{m[0]:.4f},{m[1]:.4f},{m[2]:.4f},{a[0]:.3f},{a[1]:.3f},{a[2]:.3f}\n"
                   for t, m, a in zip(rec.t_s, rec.raw, rec.accel, strict=True))
    seeds = [("t,mx,my,mz,ax,ay,az\n" + rows).encode(),
             ("t_s,mx,my,mz\n" + "".join(ln.rsplit(",", 3)[0] + "\n"
                                         for ln in rows.splitlines())).encode(),
             b't,mx,my,mz,gx,gy,gz,other\n1,2,3,4,0,0,0,x\n2,"3",4,5,0,0,0,"y,z"\n']
    return _file_target("csv.rows", seeds, read_log, (LogFormatError,), tmp, ".csv", 0.5)


def config_target(tmp: Path) -> Target:
    shipped = (ROOT / "configs" / "service.toml").read_text()
    site = shipped.replace("# latitude_deg =", "latitude_deg =").replace(
        "# longitude_deg =", "longitude_deg =").replace("# field_strength =", "field_strength =")
    seeds = [shipped.encode(), site.encode(),
             b'[service]\nvehicle = "*"\nqueue_size = 10\n[zenoh]\nlisten = ["tcp/127.0.0.1:1"]\n',
             b'[checks]\nmax_norm_ratio = 4.0\nstuck_s = 0.5\n[gyro]\n',
             b'[estimator]\nmax_fit_error = 0.05\nmin_coverage_ellipsoid = 0.3\n']
    return _file_target("config.toml", seeds, load_service_config, (ConfigError,), tmp,
                        ".toml", 0.5)


def record_targets(tmp: Path) -> list[Target]:
    seeds = _record_seeds()

    def dec(data: bytes, r: random.Random):
        # text as a caller could hold it: undecodable bytes as lone surrogates, or U+FFFD
        return record_from_json(data.decode("utf-8", "surrogateescape" if r.random() < 0.5
                                            else "replace"))

    case = CaseFile(tmp / "v.calibration.json")

    def dec_file(data: bytes, r: random.Random):
        return load_calibration(case.write(data))

    return [Target("record.json", seeds, dec, (RecordError,), json_seeds=True, weight=1.5),
            Target("record.file", seeds, dec_file, (RecordError,), json_seeds=True, weight=0.5)]


def all_targets(tmp: Path) -> list[Target]:
    targets = [*wire_targets(), can_target(), csv_target(tmp), config_target(tmp),
               *record_targets(tmp)]
    for mod in EXTRA_TARGET_MODULES:
        try:
            extra = importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name != mod:
                raise
            continue
        targets.extend(extra.targets(tmp))
    return targets


# --------------------------------------------------------------------- run
def run_target(t: Target, cases: int, seed: int) -> Result:
    rng = random.Random(f"{seed}:{t.name}")
    res = Result()
    t0 = time.perf_counter()
    for _ in range(cases):
        data = make_case(t, rng)
        res.cases += 1
        try:
            t.decode(data, rng)
            res.ok += 1
        except t.errors:
            res.refused += 1
        except Exception as exc:  # a finding: not the documented error type
            where = traceback.extract_tb(exc.__traceback__)[-1]
            key = f"{type(exc).__name__} at {Path(where.filename).name}:{where.lineno}"
            if res.findings[key] == 0 and len(res.examples) < KEEP_FINDINGS:
                res.examples.append(f"input {data[:300]!r}{'...' if len(data) > 300 else ''}"
                                    f"\n{traceback.format_exc(limit=6)}")
            res.findings[key] += 1
    res.seconds = time.perf_counter() - t0
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="CI smoke: 600 cases per target")
    ap.add_argument("--cases", type=int, default=None,
                    help="total cases, shared by weight (default 1 050 000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", action="append", help="run only this target (repeatable)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="magsphere-fuzz-") as d:
        targets = all_targets(Path(d))
        if args.only:
            targets = [t for t in targets if t.name in args.only]
            if not targets:
                ap.error(f"no target named {args.only}")
        total_w = sum(t.weight for t in targets)
        total = args.cases if args.cases is not None else (
            600 * len(targets) if args.quick else 1_050_000)
        print(f"fuzz: seed {args.seed}, {total} cases over {len(targets)} targets", flush=True)
        print(f"{'target':<13} {'cases':>9} {'decoded':>9} {'refused':>9} {'findings':>8} "
              f"{'cases/s':>9}  documented error")
        grand = Counter()
        failures = []
        for t in targets:
            n = max(1, math.ceil(total * t.weight / total_w))
            res = run_target(t, n, args.seed)
            bad = sum(res.findings.values())
            grand.update(cases=res.cases, ok=res.ok, refused=res.refused, findings=bad)
            rate = res.cases / res.seconds if res.seconds > 0 else float("inf")
            print(f"{t.name:<13} {res.cases:>9} {res.ok:>9} {res.refused:>9} {bad:>8} "
                  f"{rate:>9.0f}  {'/'.join(e.__name__ for e in t.errors)}", flush=True)
            if bad:
                failures.append((t, res))
        print(f"{'total':<13} {grand['cases']:>9} {grand['ok']:>9} {grand['refused']:>9} "
              f"{grand['findings']:>8}")
        for t, res in failures:
            print(f"\n== {t.name}: findings by type")
            for key, n in res.findings.most_common():
                print(f"  {n:>7}  {key}")
            for ex in res.examples:
                print("  --\n  " + ex.replace("\n", "\n  "))
    return 1 if grand["findings"] else 0


if __name__ == "__main__":
    sys.exit(main())
