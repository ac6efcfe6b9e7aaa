"""Calibration poisoning (issue 16, item 9): how far the calibration in force moved
from the persisted one, the operator confirmation of large moves, and two
publishers interleaved on one raw key. In process (no Zenoh here; the end-to-end
runs are in tests/test_poison_zenoh.py)."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from magsphere.online import OnlineCalibrator
from magsphere.online.calibration_move import calibration_move
from magsphere.online.config import EstimatorConfig
from magsphere.online.types import (
    AccelSample,
    Calibration,
    FitModel,
    FitQuality,
    MagSample,
    SeedModel,
)

from magsphere import sim
from magsphere.confirmation import (
    ConfirmOutcome,
    MoveEvent,
    MoveGuard,
    MoveReason,
    MoveState,
    decide,
)
from magsphere.persistence import load_calibration, save_calibration
from magsphere.service import Service
from magsphere.service_config import (
    ChecksSection,
    PersistenceSection,
    ServiceConfig,
    ServiceSection,
)
from magsphere.sources import SourceWatch
from magsphere.vehicle import VehiclePipeline, VehicleSettings

F = 50.0
SHIFT = np.array([0.3 * F, 0.0, 0.0])  # the poisoner's offset shift (raw units)


def _cal(offset=(0.0, 0.0, 0.0), matrix=None, *, model=FitModel.ELLIPSOID, coverage=1.0,
         sigma=0.02, samples=5000) -> Calibration:
    matrix = np.eye(3) if matrix is None else matrix
    return Calibration(offset, matrix, F, "uT", "symmetric", SeedModel(1, 1, 1, 0, 0, 0),
                       FitQuality(samples, coverage, 0.01, 2.0, True), model=model,
                       heading_uncertainty_deg=sigma)


# ------------------------------------------------------------- the move figures
def test_move_figures_of_a_known_offset_shift():
    old = _cal()
    assert calibration_move(old, old).heading_change_deg < 1e-9
    # a 5 uT shift along x: a level field of H = F cos 60 = 25 uT turns by up to
    # asin(5 / 25) = 11.54 deg (where the shift is across the field)
    mv = calibration_move(old, _cal(offset=(5.0, 0.0, 0.0)), inclination_deg=60.0)
    assert mv.offset_change == pytest.approx(5.0)
    assert mv.offset_change_pct == pytest.approx(10.0)
    assert mv.matrix_change_rel == 0.0
    assert mv.heading_change_deg == pytest.approx(math.degrees(math.asin(0.2)), abs=0.02)
    # the same shift along z (down) does not turn a level heading at all
    assert calibration_move(old, _cal(offset=(0.0, 0.0, 5.0))).heading_change_deg < 1e-9
    # the offset change is in field units: through the old matrix (raw in counts)
    old2 = _cal(matrix=np.eye(3) * 0.5)  # 2 counts per uT
    mv2 = calibration_move(old2, Calibration((10.0, 0, 0), np.eye(3) * 0.5, F, "uT", "symmetric",
                                             old2.seed_model, old2.quality))
    assert mv2.offset_change == pytest.approx(5.0)
    # a matrix change: 2 % larger everywhere moves no heading
    mv3 = calibration_move(old, _cal(matrix=np.eye(3) * 1.02))
    assert mv3.matrix_change_rel == pytest.approx(0.02)
    assert mv3.heading_change_deg < 1e-9


def test_decide_every_transition():
    kw = dict(has_reference=True, threshold_deg=5.0, pending_in_force=False)
    none, pending = MoveState.NONE, MoveState.PENDING
    d = decide(MoveEvent.NEW_CALIBRATION, none, move_deg=1.0, **kw)
    assert (d.state, d.reason, d.in_force, d.persist, d.hold) == (
        none, MoveReason.WITHIN_THRESHOLD, True, True, False)
    d = decide(MoveEvent.NEW_CALIBRATION, none, move_deg=6.0, **kw)
    assert (d.state, d.reason, d.in_force, d.persist, d.hold) == (
        pending, MoveReason.OVER_THRESHOLD, False, False, True)
    d = decide(MoveEvent.NEW_CALIBRATION, none, move_deg=6.0,
               **{**kw, "pending_in_force": True})
    assert (d.in_force, d.persist, d.hold) == (True, False, True)
    d = decide(MoveEvent.NEW_CALIBRATION, pending, move_deg=None,
               **{**kw, "has_reference": False})
    assert (d.state, d.reason, d.persist) == (none, MoveReason.NO_REFERENCE, True)
    d = decide(MoveEvent.NEW_CALIBRATION, none, move_deg=90.0, **{**kw, "threshold_deg": 0.0})
    assert (d.reason, d.persist) == (MoveReason.CONFIRMATION_OFF, True)
    d = decide(MoveEvent.NEW_CALIBRATION, none, move_deg=40.0, better_informed=True, **kw)
    assert (d.state, d.reason, d.in_force, d.persist) == (
        none, MoveReason.BETTER_INFORMED, True, True)
    d = decide(MoveEvent.ACCEPT, pending, move_deg=None, **kw)
    assert (d.state, d.reason, d.in_force, d.persist) == (none, MoveReason.CONFIRMED, True, True)
    d = decide(MoveEvent.REJECT, pending, move_deg=None, **kw)
    assert (d.state, d.reason, d.in_force, d.persist) == (none, MoveReason.REJECTED, False, False)


def test_a_young_or_uncertain_persisted_calibration_may_be_refined_without_asking():
    """Seen in simulated level drives: a first plane fit (775 samples, sigma 0.54 deg)
    followed by one 12 deg away (2400 samples); another (sigma 1.1 deg) by one 5.6
    deg away (sigma 0.8). Refinements, not held. A mature calibration (>= 3000
    samples, sigma 0.02 deg) is protected whatever a stream brings."""
    plane = dict(model=FitModel.PLANE, coverage=0.125)
    # a move the two uncertainties explain
    shift = (3.0, 0.0, 0.0)  # asin(3 / 25): 6.9 deg of heading
    uncertain = _cal(sigma=1.1, **plane)
    g = MoveGuard(uncertain, 5.0, 60.0, False)
    new = _cal(shift, sigma=0.8, **plane)
    assert g.threshold_for(new) == pytest.approx(5.0 + 4.0 * math.hypot(1.1, 0.8))
    g.propose(new)
    assert g.state is MoveState.NONE and g.reason is MoveReason.WITHIN_THRESHOLD
    g = MoveGuard(uncertain, 5.0, 60.0, False, sigmas=0.0)  # confirm_sigmas = 0: held
    g.propose(new)
    assert g.state is MoveState.PENDING and g.in_force is uncertain and g.to_persist is None
    # a young one (775 samples) replaced by one on twice its samples, whatever the move
    far = (15.0, 0.0, 0.0)
    young = _cal(sigma=0.54, samples=775, **plane)
    g = MoveGuard(young, 5.0, 60.0, False)
    g.propose(_cal(far, sigma=0.76, samples=1200, **plane))  # not yet twice: held
    assert g.state is MoveState.PENDING
    new = _cal(far, sigma=0.76, samples=2400, **plane)
    g.propose(new)
    assert g.reason is MoveReason.BETTER_INFORMED and g.to_persist is new and g.in_force is new
    # a mature one: a poisoner's move is held however many samples it brings
    g = MoveGuard(_cal(samples=3000), 5.0, 60.0, False)
    g.propose(_cal(far, samples=10**6))
    assert g.state is MoveState.PENDING and g.pending_threshold_deg < 5.2


# ---------------------------------------------------------- pipeline: confirmation
def _genuine(tmp_path, seed=3):
    """A distortion, its calibration persisted in tmp_path, and a generator."""
    rng = np.random.default_rng(seed)
    dist = sim.Distortion.random(rng, F)
    rec = sim.tumble(4000, rng, distortion=dist)  # mature: >= confirm_after_samples
    est = OnlineCalibrator(field_strength=F)
    est.update_many(rec.raw, rec.accel)
    est.finish()
    save_calibration(str(tmp_path / "v1.calibration.json"), est.calibration)
    return dist, est.calibration, rng


def _settings(tmp_path, **kw) -> VehicleSettings:
    base = dict(vehicle="v1", state_dir=str(tmp_path), field_strength=F, units="uT",
                convention="symmetric", estimator=EstimatorConfig(), use_gyro=False,
                declination_deg=None, pair_max_gap_s=0.2)
    base.update(kw)
    return VehicleSettings(**base)


def _feed(p: VehiclePipeline, rec, t0: float, seq0: int = 0):
    outs = []
    for i in range(len(rec)):
        t = t0 + float(rec.t_s[i])
        p.on_accel(AccelSample(t, seq0 + i, rec.accel[i]))
        outs.append(p.on_mag(MagSample(t, seq0 + i, rec.raw[i])))
    return outs


def _heading_rms(outs, rec, published: float = 0.9) -> float:
    """RMS heading error of the published headings (at least this fraction of them)."""
    err = [((o.heading_deg - y + 180.0) % 360.0) - 180.0
           for o, y in zip(outs, rec.yaw_deg, strict=True) if o.heading_deg is not None]
    assert len(err) > published * len(rec)
    return float(np.sqrt(np.mean(np.square(err))))


def test_a_poisoned_tumble_is_held_not_persisted_until_confirmed(tmp_path):
    dist, good, rng = _genuine(tmp_path)
    p = VehiclePipeline(_settings(tmp_path))
    poisoned = sim.tumble(3000, rng, distortion=sim.Distortion(dist.k, dist.offset + SHIFT))
    _feed(p, poisoned, 100.0)
    p.persist_if_due()
    st = p.status()
    conf = st["confirmation"]
    assert conf["state"] == "pending" and conf["reason"] == "over_threshold"
    assert conf["pending_id"] == 1 and conf["held"] == 1
    mv = conf["pending_move"]
    assert mv["heading_change_deg"] > 30.0 and 30.0 < mv["offset_change_pct"] < 42.0
    assert mv["units"] == "uT"
    # the estimator found the shifted offset, but it is neither persisted nor in force
    assert np.allclose(p.estimator.calibration.offset - good.offset, SHIFT, atol=0.05 * F)
    assert np.allclose(load_calibration(p.state_path).offset, good.offset)
    assert st["calibration_move"]["heading_change_deg"] < 1e-6
    # genuine samples keep their accurate headings (the persisted calibration)
    genuine = sim.tumble(500, rng, distortion=dist)
    assert _heading_rms(_feed(p, genuine, 200.0, 10_000), genuine) < 2.0
    # a stale id is refused; the operator's confirmation persists the move
    assert p.confirm("accept", 7)["result"] == ConfirmOutcome.STALE_ID.value
    assert p.confirm("maybe", None)["result"] == ConfirmOutcome.BAD_REQUEST.value
    reply = p.confirm("accept", 1)
    assert reply == {"result": "accepted", "pending_id": 1, "persisted": True,
                     "persist_error": None}
    stored = load_calibration(p.state_path)
    assert np.allclose(stored.offset - good.offset, SHIFT, atol=0.05 * F)
    assert p.calibration_changed() is p.guard.in_force
    st = p.status()
    assert st["confirmation"]["state"] == "none" and st["confirmation"]["confirmed"] == 1
    assert st["calibration_move"]["heading_change_deg"] < 1e-6  # it is the persisted one now
    assert p.confirm("accept", None)["result"] == ConfirmOutcome.NOTHING_PENDING.value


def test_a_rejected_move_or_a_restart_keeps_the_persisted_calibration(tmp_path):
    dist, good, rng = _genuine(tmp_path, seed=4)
    bad = sim.Distortion(dist.k, dist.offset + SHIFT)
    p = VehiclePipeline(_settings(tmp_path))
    _feed(p, sim.tumble(3000, rng, distortion=bad), 100.0)
    assert p.status()["confirmation"]["state"] == "pending"
    assert p.confirm("reject", None)["result"] == "rejected"
    p.persist_if_due()
    assert np.allclose(load_calibration(p.state_path).offset, good.offset)
    # the estimator starts again from the persisted calibration (as after a restart)
    assert np.allclose(p.estimator.calibration.offset, good.offset)
    assert p.status()["confirmation"]["rejected"] == 1
    # the poisoner goes on: held again, under a new id
    _feed(p, sim.tumble(3000, rng, distortion=bad), 200.0, 10_000)
    assert p.status()["confirmation"]["state"] == "pending"
    assert p.status()["confirmation"]["pending_id"] == 2
    # a restart forgets the held move and warm-starts from the persisted one
    p.persist_if_due()
    q = VehiclePipeline(_settings(tmp_path))
    assert np.allclose(q.estimator.calibration.offset, good.offset)
    assert q.status()["confirmation"]["state"] == "none"


def test_without_confirmation_the_poisoned_tumble_is_persisted(tmp_path):
    """confirm_move_above_deg = 0 is the behaviour before: the move is persisted and
    the genuine headings are tens of degrees off (issue 16: 0.59 -> 30.1 deg RMS)."""
    dist, good, rng = _genuine(tmp_path, seed=5)
    p = VehiclePipeline(_settings(
        tmp_path, persistence=PersistenceSection(confirm_move_above_deg=0.0)))
    _feed(p, sim.tumble(3000, rng, distortion=sim.Distortion(dist.k, dist.offset + SHIFT)), 100.0)
    p.persist_if_due()
    assert np.allclose(load_calibration(p.state_path).offset - good.offset, SHIFT, atol=0.05 * F)
    assert p.status()["calibration_move"]["heading_change_deg"] < 1e-6  # persisted: no move
    genuine = sim.tumble(500, rng, distortion=dist)
    # (about half are withheld by the field check: |corrected| is off F)
    assert _heading_rms(_feed(p, genuine, 200.0, 10_000), genuine, 0.3) > 10.0


def test_in_force_unconfirmed_is_flagged_and_shows_the_move(tmp_path):
    dist, good, rng = _genuine(tmp_path, seed=6)
    p = VehiclePipeline(_settings(
        tmp_path, persistence=PersistenceSection(unconfirmed_in_force=True)))
    _feed(p, sim.tumble(3000, rng, distortion=sim.Distortion(dist.k, dist.offset + SHIFT)), 100.0)
    p.persist_if_due()
    st = p.status()
    assert st["confirmation"]["state"] == "pending" and st["confirmation"]["pending_in_force"]
    assert st["calibration_move"]["heading_change_deg"] > 30.0  # in force, not persisted
    assert np.allclose(load_calibration(p.state_path).offset, good.offset)


def test_small_moves_and_a_cold_start_are_persisted_without_asking(tmp_path):
    rng = np.random.default_rng(8)
    dist = sim.Distortion.random(rng, F)
    p = VehiclePipeline(_settings(tmp_path))  # nothing persisted: no reference
    _feed(p, sim.tumble(2000, rng, distortion=dist), 0.0)
    p.persist_if_due()
    first = load_calibration(p.state_path)
    assert first is not None and p.status()["confirmation"]["reason"] in (
        "no_reference", "within_threshold")
    # a slight change (0.5 % of F): refined and persisted, no confirmation asked
    small = sim.Distortion(dist.k, dist.offset + np.array([0.005 * F, 0.0, 0.0]))
    _feed(p, sim.tumble(4000, rng, distortion=small), 100.0, 10_000)
    p.persist_if_due()
    assert p.status()["confirmation"]["held"] == 0
    assert p.counters["persisted"] >= 1


def test_service_confirm_from_another_thread_is_applied_by_the_loop(tmp_path):
    dist, good, rng = _genuine(tmp_path, seed=9)
    cfg = ServiceConfig(service=ServiceSection(vehicle="v1", state_dir=str(tmp_path),
                                               field_strength=F, estimator_thread=False,
                                               reorder_window_s=0.0))
    svc = Service(cfg)
    p = svc.vehicle("v1")
    _feed(p, sim.tumble(3000, rng, distortion=sim.Distortion(dist.k, dist.offset + SHIFT)), 100.0)
    replies: list[dict] = []
    asker = threading.Thread(target=lambda: replies.append(svc.confirm("v1", "accept")))
    asker.start()
    assert svc.confirm("nobody", "accept", timeout_s=0.0)["result"] == "busy"
    while asker.is_alive():  # the processing loop's periodic work applies it
        svc.periodic()
        asker.join(0.01)
    assert replies[0]["result"] == "accepted" and replies[0]["vehicle"] == "v1"
    assert np.allclose(load_calibration(p.state_path).offset - good.offset, SHIFT, atol=0.05 * F)


# ------------------------------------------------------------------ two sources
def test_one_sensor_with_a_rolling_counter_or_a_restart_is_not_two_sources():
    w = SourceWatch(3, 100)
    events = sum(w.take(i * 0.02, i % 256) for i in range(3000))  # CAN's rolling counter
    assert events == 11 and not w.flagged  # one per wrap
    events = sum(w.take(0.02 * i, i) for i in range(50))  # a restart: seq and time anew
    assert events == 1 and not w.flagged
    w2 = SourceWatch(3, 100)
    assert sum(w2.take(0.02 * i, 0) for i in range(500)) == 0  # a sensor that never counts
    assert sum(w2.take(0.02 * 499, 0) for _ in range(5)) == 0  # exact repeats: duplicates


def test_two_interleaved_publishers_are_flagged_within_a_few_samples():
    w = SourceWatch(3, 100)
    n = 0
    for k in range(200):
        w.take(0.02 * k, 1000 + k)           # the sensor
        n += w.take(0.02 * k + 0.01, k)      # a second publisher, its own counter
        if w.flagged:
            break
    assert w.flagged and k <= 3
    # a copy of the sensor's seq at a later time is an event as well
    w = SourceWatch(3, 100)
    for k in range(10):
        w.take(0.02 * k, k)
        w.take(0.02 * k + 0.01, k)
    assert w.flagged
    # the flag ends once the window holds fewer events
    for k in range(10, 200):
        w.take(0.02 * k, k)
    assert not w.flagged


def test_an_interleaved_poisoner_is_flagged_and_cannot_move_the_calibration(tmp_path):
    dist, good, rng = _genuine(tmp_path, seed=10)
    bad = sim.Distortion(dist.k, dist.offset + SHIFT)
    p = VehiclePipeline(_settings(
        tmp_path, persistence=PersistenceSection(confirm_move_above_deg=0.0)))
    genuine = sim.tumble(3000, rng, distortion=dist)
    poison = sim.tumble(3000, rng, distortion=bad)
    for i in range(3000):
        t = 100.0 + float(genuine.t_s[i])
        p.on_accel(AccelSample(t, 5000 + i, genuine.accel[i]))
        p.on_mag(MagSample(t, 5000 + i, genuine.raw[i]))
        p.on_mag(MagSample(t + 0.01, i, poison.raw[i]))  # its own counter, between
    st = p.status()
    assert st["two_sources"] is True
    assert st["faults"]["mag_two_sources"] >= 2900
    assert st["counters"]["mag_not_estimated_two_sources"] >= 5900
    assert np.allclose(p.estimator.calibration.offset, good.offset)
    p.persist_if_due()
    assert np.allclose(load_calibration(p.state_path).offset, good.offset)


def test_two_sources_check_off_feeds_the_mixture_to_the_estimator(tmp_path):
    """The same stream with the check off (the behaviour before): nothing flagged,
    every sample folded in. Here the estimator's own fit-error gate refuses the
    mixture of two ellipsoids, so the calibration does not move either; with the
    check on nothing of it reaches the estimator in the first place."""
    dist, good, rng = _genuine(tmp_path, seed=10)
    bad = sim.Distortion(dist.k, dist.offset + SHIFT)
    p = VehiclePipeline(_settings(
        tmp_path, persistence=PersistenceSection(confirm_move_above_deg=0.0),
        checks=ChecksSection(two_sources_events=0)))
    genuine = sim.tumble(3000, rng, distortion=dist)
    poison = sim.tumble(3000, rng, distortion=bad)
    for i in range(3000):
        t = 100.0 + float(genuine.t_s[i])
        p.on_accel(AccelSample(t, 5000 + i, genuine.accel[i]))
        p.on_mag(MagSample(t, 5000 + i, genuine.raw[i]))
        p.on_mag(MagSample(t + 0.01, i, poison.raw[i]))
    st = p.status()
    assert st["two_sources"] is False and st["faults"]["mag_two_sources"] == 0
    assert st["counters"]["mag_not_estimated_two_sources"] == 0
    assert st["reason"] == "fit error too high"


# ------------------------------------------------------------ --insecure-listen
def test_insecure_listen_flag_is_the_explicit_opt_in(tmp_path):
    """Nothing listens here: the check runs when the Zenoh config is built."""
    from magsphere.transport.zenoh_io import TransportError, make_config

    from magsphere.cli import build_parser
    from magsphere.service_config import apply_flags
    from magsphere.zenoh_frontend import zenoh_settings

    args = build_parser().parse_args(["run", "--listen", "tcp/0.0.0.0:18733"])
    cfg = apply_flags(ServiceConfig(), listen=args.listen, insecure_listen=args.insecure_listen)
    with pytest.raises(TransportError, match="--insecure-listen"):
        make_config(zenoh_settings(cfg))
    args = build_parser().parse_args(["run", "--listen", "tcp/0.0.0.0:18733",
                                      "--insecure-listen"])
    cfg = apply_flags(ServiceConfig(), listen=args.listen, insecure_listen=args.insecure_listen)
    assert cfg.zenoh.allow_unauthenticated_remote
    make_config(zenoh_settings(cfg))  # accepted (with a warning)


def test_over_can_moves_are_persisted_without_asking(tmp_path):
    """CAN has no query to confirm with: the service turns the confirmation off."""
    base = dict(vehicle="v1", state_dir=str(tmp_path), field_strength=F, estimator_thread=False)
    can = Service(ServiceConfig(service=ServiceSection(transport="can", **base)))
    assert can.vehicle("v1").guard.threshold_deg == 0.0
    zen = Service(ServiceConfig(service=ServiceSection(**base)))
    assert zen.vehicle("v1").guard.threshold_deg == 5.0


def test_a_record_with_a_refused_alignment_estimate_loads_again(tmp_path):
    """Found by the end-to-end poisoning run: the poisoner's calibration carried a
    refused alignment estimate ({"refused": "misalignment ...", no matrix}); the
    service persisted it and then could not load its own record."""
    from magsphere.online.record import from_record, to_record

    extra = {"alignment": {"rotation_deg": [30.0, 0.0, 0.0], "sigma_deg": [0.1, 0.1, 0.1],
                           "samples": 900, "dip_deg": 60.0,
                           "refused": "misalignment 30.0 deg > 10.0 deg: check the mount"}}
    cal = Calibration((1.0, 2.0, 3.0), np.eye(3), F, "uT", "symmetric",
                      SeedModel(1, 1, 1, 0, 0, 0), FitQuality(1000, 1.0, 0.01, 2.0, True),
                      extra=extra)
    path = str(tmp_path / "v.calibration.json")
    save_calibration(path, cal)
    back = load_calibration(path)
    assert back.alignment is None and np.allclose(back.offset, cal.offset)
    kept = back.extra.get("alignment_refused", back.extra.get("alignment"))
    assert kept["refused"].startswith("misalignment")
    assert from_record(to_record(back)).alignment is None
