"""The service publishes each sample's own sigma and disturbance flag (issue 12).

``magsphere run`` as a child process (loopback only, multicast scouting off, port
17770 of this file's range 17770-17779), warm-started on a calibration of the
vehicle; a simulated tumble with a burst of an added field (0.3 F, 5 s) goes in over
Zenoh; every heading and compensated-field message is checked. Run under the shared
lock (``flock /tmp/magsphere-net.lock``).
"""

from __future__ import annotations

import json

import numpy as np
from magsphere.online import OnlineCalibrator
from magsphere.online.types import AccelSample, MagSample
from magsphere.transport import wire
from test_service import Collector, peer, publishers, service, sync

from magsphere import sim
from magsphere.persistence import save_calibration

F = 50.0
PORT = 17770


def test_headings_carry_their_own_sigma_and_the_disturbed_flag(tmp_path) -> None:
    rng = np.random.default_rng(1277)
    dist = sim.Distortion.random(rng, F)
    fit = sim.tumble(2500, rng, distortion=dist, noise_rel=0.005)
    est = OnlineCalibrator(field_strength=F)
    est.update_many(fit.raw, fit.accel)
    est.finish()
    state = tmp_path / "state"
    state.mkdir()
    save_calibration(str(state / "car7.calibration.json"), est.calibration)
    rec = sim.tumble(1500, rng, distortion=dist, noise_rel=0.005)  # 30 s at 50 Hz
    rec = sim.add_burst(rec, 12.0, 5.0, 0.3, rng)
    n = len(rec)
    heads, comp = Collector(), Collector()
    with service(tmp_path, PORT, "--vehicle", "car7", "--state-dir", str(state),
                 "--field-strength", str(F)):
        with peer(PORT) as link:
            link.subscribe("vehicle/car7/heading", heads)
            link.subscribe("vehicle/car7/mag/compensated", comp)
            sync(link, "car7")
            raw, acc = publishers(link, "car7")
            for i in range(n):
                t = 100.0 + float(rec.t_s[i])
                acc.put(wire.accel_to_json(AccelSample(t, i, rec.accel[i])))
                raw.put(wire.mag_to_json(MagSample(t, i, rec.raw[i])))
            got = heads.wait(n, 20.0)
            got_comp = comp.wait(n, 5.0)
    assert len(got) == n
    msgs = sorted((json.loads(p) for _, p, _ in got), key=lambda m: m["seq"])
    assert [m["seq"] for m in msgs] == list(range(n))
    assert all(type(m["disturbed"]) is bool and m["state"] == "accepted" for m in msgs)
    flag = np.array([m["disturbed"] for m in msgs])
    burst = rec.disturbed
    assert burst.sum() > 200
    assert flag[burst].mean() > 0.9, flag[burst].mean()
    assert flag[~burst].mean() < 0.05, flag[~burst].mean()
    sig = np.array([np.nan if m["uncertainty_deg"] is None else m["uncertainty_deg"]
                    for m in msgs])
    clean = ~burst & ~flag
    assert np.all(np.isfinite(sig[clean]))
    # the sample's own sigma: it follows the attitude, it is not one per calibration
    assert len(np.unique(np.round(sig[clean], 6))) > 500
    assert np.percentile(sig[clean], 95) > 1.25 * np.percentile(sig[clean], 5)
    # inflated (or withheld, far off F) where flagged
    shown = flag & np.isfinite(sig)
    assert np.median(sig[shown]) > 5.0 * np.median(sig[clean])
    comps = [json.loads(p) for _, p, _ in got_comp]
    assert len(comps) == n
    assert all(len(c["covariance"]) == 9 for c in comps)
    c = np.array(comps[0]["covariance"]).reshape(3, 3)
    assert np.allclose(c, c.T) and np.all(np.linalg.eigvalsh(c) > 0)
