"""Sharding logic without Zenoh: rendezvous hashing, vehicle roles, record replicas, config.

The cross-process behaviour (kill -9, join, over a router) is tests/test_fleet_shard.py.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from collections import Counter

import pytest
from magsphere.online import OnlineCalibrator
from magsphere.online.config import ConfigError, EstimatorConfig
from magsphere.online.record import to_record
from testkit import ROOT, child_env

from magsphere import cli, rendezvous, simulate
from magsphere.ownership import Event, Ownership, Role, next_role
from magsphere.persistence import calibration_path, load_calibration
from magsphere.replica import Offer, RecordReplica
from magsphere.service_config import apply_flags, config_from_document

IDS = [f"veh-{k:04d}" for k in range(1000)]


# --------------------------------------------------------------------------- rendezvous


def test_assignment_spreads_1000_vehicles_evenly() -> None:
    counts = Counter(rendezvous.assignment(IDS, ["a", "b", "c"]).values())
    assert set(counts) == {"a", "b", "c"}
    assert all(abs(n - 1000 / 3) < 60 for n in counts.values()), counts


def test_a_joining_instance_takes_only_its_own_quarter() -> None:
    moves = rendezvous.moved(IDS, ["a", "b", "c"], ["a", "b", "c", "d"])
    assert all(new == "d" for _, new in moves.values())  # nothing moves between a, b, c
    assert 200 <= len(moves) <= 300, len(moves)
    assert set(moves) == {v for v in IDS if rendezvous.owner(v, "abcd") == "d"}


def test_a_leaving_instance_moves_only_its_own_vehicles() -> None:
    before = rendezvous.assignment(IDS, ["a", "b", "c"])
    moves = rendezvous.moved(IDS, ["a", "b", "c"], ["a", "b"])
    assert set(moves) == {v for v, o in before.items() if o == "c"}
    spread = Counter(new for _, new in moves.values())
    assert set(spread) == {"a", "b"} and min(spread.values()) > 100, spread


def test_owner_does_not_depend_on_the_order_of_the_instances() -> None:
    for v in IDS[:100]:
        assert rendezvous.owner(v, ["x", "y", "z"]) == rendezvous.owner(v, ["z", "x", "y"])
    assert rendezvous.owner("v", []) is None


def test_weights_are_the_same_in_another_process() -> None:
    """Not Python's hash(): a child with another hash seed computes the same owners."""
    code = ("from magsphere import rendezvous; import json, sys; "
            "print(json.dumps(rendezvous.assignment(json.loads(sys.argv[1]), 'abc')))")
    env = {**child_env(), "PYTHONHASHSEED": "12345"}
    out = subprocess.run([sys.executable, "-c", code, json.dumps(IDS[:200])], cwd=ROOT,
                         env=env, capture_output=True, text=True, check=True).stdout
    assert json.loads(out) == rendezvous.assignment(IDS[:200], "abc")


# --------------------------------------------------------------------------- roles


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_next_role_table() -> None:
    assert next_role(Role.NOT_OWNED, Event.OWNER_IS_ME) is Role.OWNED
    assert next_role(Role.NOT_OWNED, Event.OWNER_IS_OTHER) is Role.NOT_OWNED
    assert next_role(Role.OWNED, Event.OWNER_IS_OTHER) is Role.HANDING_OUT
    assert next_role(Role.HANDING_OUT, Event.OWNER_IS_OTHER) is Role.HANDING_OUT
    assert next_role(Role.HANDING_OUT, Event.OWNER_IS_ME) is Role.OWNED
    assert next_role(Role.HANDING_OUT, Event.WINDOW_OVER) is Role.NOT_OWNED
    assert next_role(Role.OWNED, Event.WINDOW_OVER) is Role.OWNED


def test_a_join_hands_over_after_the_window_only() -> None:
    clock = Clock()
    own = Ownership("a", window_s=1.0, now=clock)
    own.set_members(["a", "b"])
    served = {v for v in IDS if own.serves(v)}
    assert served == {v for v in IDS if rendezvous.owner(v, "ab") == "a"}
    changes = own.set_members(["a", "b", "c"])
    to_c = {v for v in served if rendezvous.owner(v, "abc") == "c"}
    assert {h.vehicle for h in changes} == to_c and all(h.new_owner == "c" for h in changes)
    assert all(own.serves(v) and own.role(v) is Role.HANDING_OUT for v in to_c)
    clock.t += 0.5
    assert own.due() == []
    clock.t += 0.6
    assert set(own.due()) == to_c
    assert not any(own.serves(v) for v in to_c)
    st = own.status()
    assert st["handovers_out"] == len(to_c) and st["handing_out"] == 0
    assert st["owned_vehicles"] == len(served) - len(to_c)
    assert st["double_served_s"] == pytest.approx(1.1 * len(to_c))
    assert st["double_served_max_s"] == pytest.approx(1.1)


def test_a_leave_hands_in_at_once_and_a_quick_return_cancels_the_handover() -> None:
    clock = Clock()
    own = Ownership("a", window_s=1.0, now=clock)
    own.set_members(["a", "b"])
    for v in IDS:
        own.serves(v)
    b_had = {v for v in IDS if not own.serves(v)}
    own.set_members(["a"])  # b died
    assert all(own.serves(v) for v in IDS)
    assert own.status()["handovers_in"] == len(b_had)
    own.set_members(["a", "b"])  # b is back within the window: a hands out again...
    own.set_members(["a"])  # ... and b goes again before the window ended: cancelled
    assert own.status()["handovers_cancelled"] == len(b_had)
    clock.t += 5.0
    assert own.due() == [] and all(own.serves(v) for v in IDS)


def test_unchanged_live_set_changes_nothing() -> None:
    own = Ownership("a", window_s=1.0, now=Clock())
    own.set_members(["a", "b"])
    own.serves("v1")
    assert own.set_members(["b"]) == []  # "a" is always in its own live set
    assert own.status()["membership_changes"] == 1


# --------------------------------------------------------------------------- replicas


def _record(seed: int, created: str) -> bytes:
    d = simulate.make_drive("tumble", 400, seed, 10.0)
    est = OnlineCalibrator(EstimatorConfig(), field_strength=50.0, units="uT")
    est.update_many(d.rec.raw)
    rec = to_record(est.calibration)
    rec["created"] = created
    return json.dumps(rec).encode()


def test_replica_keeps_the_newest_accepted_record_on_disk(tmp_path) -> None:
    served: set[str] = {"mine"}
    rep = RecordReplica(str(tmp_path), has_pipeline=served.__contains__)
    new, old = _record(1, "2026-12-18T10:00:01+00:00"), _record(2, "2026-12-18T10:00:00+00:00")
    assert rep.offer("v1", new) is Offer.KEPT
    assert rep.offer("v1", old) is Offer.OLDER  # out of order: never replaces a newer one
    rejected = json.loads(new)
    rejected["state"] = "rejected"
    assert rep.offer("v1", json.dumps(rejected).encode()) is Offer.NOT_ACCEPTED
    assert rep.offer("v1", b"{not json") is Offer.INVALID
    assert rep.offer("v1", json.dumps({"state": "accepted"}).encode()) is Offer.INVALID
    assert rep.offer("mine", new) is Offer.KEPT
    rep.flush()
    assert rep.payload("v1") == new
    cal = load_calibration(calibration_path(str(tmp_path), "v1"))
    assert cal is not None and cal.offset.tolist() == json.loads(new)["offset"]
    # a vehicle with a pipeline here persists its own record: not written over
    assert not os.path.exists(calibration_path(str(tmp_path), "mine"))
    assert rep.counters["written"] == 1 and rep.counters["skipped_served"] == 1
    assert sorted(k for k, _, _ in rep.replies("recs")) == ["recs/mine", "recs/v1"]


def test_replica_writer_thread_writes_what_is_offered(tmp_path) -> None:
    rep = RecordReplica(str(tmp_path), has_pipeline=lambda v: False)
    rep.start()
    try:
        rep.offer("v2", _record(3, "2026-12-18T10:00:00+00:00"))
    finally:
        rep.close()  # writes what is pending first
    assert load_calibration(calibration_path(str(tmp_path), "v2")) is not None


class _StubClock:
    """Ownership's clock, moved by hand (the handover window)."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _fleet_shard(tmp_path, vehicle: str, window_s: float = 1.0):
    """A FleetShard over a real Service (state folder tmp_path), no Zenoh: the link is
    only used by join/announce, which these tests do not call. ``vehicle`` is owned
    here ("a") while "b" is not live."""
    from magsphere.service import Service
    from magsphere.shard import FleetShard

    cfg = apply_flags(config_from_document({"service": {"vehicle": "*",
                                                        "field_strength": 50.0},
                                            "fleet": {"instance_id": "a",
                                                      "handover_window_s": window_s}}),
                      shard=True, state_dir=str(tmp_path))
    service = Service(cfg)
    forgotten: list[str] = []
    shard = FleetShard(cfg, link=None, service=service, forget_outputs=forgotten.append)
    clock = _StubClock()
    shard.ownership = Ownership("a", window_s, now=clock)
    service.admit = shard.admits
    assert shard.admits(vehicle)
    return shard, service, clock, forgotten


def _other_owner(vehicle: str) -> str:
    """An instance id that out-weighs "a" for ``vehicle``."""
    return next(i for i in (f"b{k}" for k in range(100))
                if rendezvous.owner(vehicle, ["a", i]) == i)


def test_a_handover_out_leaves_the_newest_record_on_disk_not_the_pipelines(tmp_path) -> None:
    """Issue 15: the new owner's records published in the handover window were skipped
    (the pipeline here owned the file) and the pipeline's last persist left its own,
    older record: the file was one record stale after the handover out."""
    own_rec, new_owner_rec = (_record(1, "2026-12-18T10:00:00+00:00"),
                              _record(2, "2026-12-18T10:00:05+00:00"))
    path = calibration_path(str(tmp_path), "v1")
    with open(path, "wb") as fh:
        fh.write(own_rec)
    shard, service, clock, forgotten = _fleet_shard(tmp_path, "v1", window_s=1.0)
    assert service.vehicle("v1") is not None  # warm from own_rec
    assert shard.replica.offer("v1", own_rec) is Offer.KEPT  # its own publication, heard back
    other = _other_owner("v1")
    shard.ownership.set_members(["a", other])  # the new owner joins: window starts
    # the new owner publishes during the window; the pipeline here still owns the file
    assert shard.replica.offer("v1", new_owner_rec) is Offer.KEPT
    shard.replica.flush()
    assert shard.replica.counters["skipped_served"] == 1
    clock.t += 1.5
    shard.tick()  # window over: pipeline dropped (persisted), outputs forgotten
    shard.replica.flush()
    assert forgotten == ["v1"] and "v1" not in service.vehicles
    on_disk = json.loads(open(path, "rb").read())
    assert on_disk["created"] == "2026-12-18T10:00:05+00:00"
    assert on_disk["offset"] == json.loads(new_owner_rec)["offset"]
    assert shard.replica.counters["rewritten_after_handover"] == 1


def test_a_handover_in_loads_the_record_still_waiting_for_the_writer(tmp_path) -> None:
    """A record queued for the writer thread when the pipeline is created must be on
    disk first: once the pipeline exists the writer skips it, and the pipeline would
    start from the record before it."""
    old, new = (_record(3, "2026-12-18T10:00:00+00:00"),
                _record(4, "2026-12-18T10:00:09+00:00"))
    shard, service, _clock, _ = _fleet_shard(tmp_path, "v2")
    shard.replica.offer("v2", old)
    shard.replica.flush()  # on disk: the previous owner's older record
    shard.replica.offer("v2", new)  # pending: the writer thread is not started here
    p = service.vehicle("v2")
    assert p is not None and p.estimator.calibration is not None
    assert p.estimator.calibration.offset.tolist() == pytest.approx(
        json.loads(new)["offset"])


# --------------------------------------------------------------------------- config


def test_shard_needs_a_zenoh_fleet() -> None:
    with pytest.raises(ConfigError, match="fleet.shard"):
        config_from_document({"fleet": {"shard": True}})
    cfg = config_from_document({"service": {"vehicle": "*"}})
    assert not cfg.fleet.shard and apply_flags(cfg, shard=True).fleet.shard
    with pytest.raises(ConfigError, match="fleet.shard"):
        apply_flags(config_from_document({}), shard=True)


@pytest.mark.parametrize("table, key", [({"handover_window_s": -1.0}, "handover_window_s"),
                                        ({"instance_id": "a/b"}, "instance_id"),
                                        ({"instances_key": "x/*"}, "instances_key"),
                                        ({"join_timeout_s": 0.0}, "join_timeout_s")])
def test_impossible_fleet_values_are_refused(table, key) -> None:
    with pytest.raises(ConfigError, match=f"fleet.{key}"):
        config_from_document({"service": {"vehicle": "*"}, "fleet": table})


def _unit(name: str) -> dict[str, dict[str, str]]:
    """A systemd unit file as section -> key -> value (a repeated key: last wins, as
    none of ours repeats one)."""
    sections: dict[str, dict[str, str]] = {}
    cur = None
    for raw in (ROOT / "configs" / name).read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            cur = sections.setdefault(line[1:-1], {})
            continue
        assert cur is not None and "=" in line, f"{name}: not a unit line: {raw!r}"
        key, value = line.split("=", 1)
        assert key.strip() not in cur, f"{name}: {key} given twice"
        cur[key.strip()] = value.strip()
    return sections


#: Keys of the single unit's [Service] that are not hardening (the template differs
#: there on purpose: command line, state folder, description).
_NOT_HARDENING = {"ExecStart", "StateDirectory", "WorkingDirectory"}


def test_systemd_template_is_notify_with_watchdog_and_the_single_units_hardening() -> None:
    """configs/magsphere@.service is Type=notify with the single unit's watchdog (the
    service feeds it, magsphere/sdnotify.py) and every key of its [Service] section
    (hardening, limits, restart policy) with the same value, except that a fleet
    instance needs no CAN socket."""
    single, tmpl = _unit("magsphere.service")["Service"], _unit("magsphere@.service")["Service"]
    assert tmpl["Type"] == "notify" and tmpl["NotifyAccess"] == "main"
    assert float(tmpl["WatchdogSec"]) > 0 and tmpl["WatchdogSec"] == single["WatchdogSec"]
    families = set(single["RestrictAddressFamilies"].split())
    assert set(tmpl["RestrictAddressFamilies"].split()) == families - {"AF_CAN"}
    for key, value in single.items():
        if key in _NOT_HARDENING or key == "RestrictAddressFamilies":
            continue
        assert tmpl.get(key) == value, f"magsphere@.service {key}: {tmpl.get(key)!r}, " \
                                       f"the single unit has {value!r}"


def test_systemd_template_runs_sharded_instances() -> None:
    """configs/magsphere@.service: its ExecStart parses as `magsphere run` and gives each
    instance a stable id and its own state folder."""
    svc = _unit("magsphere@.service")["Service"]
    argv = shlex.split(svc["ExecStart"])
    assert argv[0].endswith("/magsphere")
    args = cli.build_parser().parse_args(argv[1:])
    assert args.vehicle == "*" and args.shard
    assert args.instance_id == "%H-%i" and args.state_dir == "/var/lib/magsphere/%i"
    assert svc["StateDirectory"] == "magsphere/%i" and svc["Restart"] == "on-failure"
    assert svc["KillSignal"] == "SIGTERM" and svc["User"] not in ("root", "0")
    cfg = apply_flags(config_from_document({}), vehicle=args.vehicle, shard=args.shard,
                      instance_id="host-1")
    assert cfg.fleet.shard and cfg.fleet.instance_id == "host-1"
