"""The calibration record: round trip and refusal of bad records."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
from magsphere.online import OnlineCalibrator
from magsphere.online.record import FORMAT, from_record, to_record
from magsphere.online.types import CalibrationError

from magsphere import sim


@pytest.fixture(scope="module")
def cal():
    rng = np.random.default_rng(0)
    rec = sim.tumble(2000, rng, distortion=sim.Distortion.random(rng, 50.0))
    est = OnlineCalibrator(field_strength=50.0)
    est.update_many(rec.raw, rec.accel)
    est.finish()
    return est.calibration


def test_round_trip_keeps_everything(cal):
    rec = json.loads(json.dumps(to_record(cal)))
    assert rec["format"] == FORMAT and rec["state"] == "accepted"
    for key in ("offset", "matrix", "field_strength", "units", "convention", "seed_model",
                "quality", "created"):
        assert key in rec
    back = from_record(rec)
    assert np.allclose(back.offset, cal.offset) and np.allclose(back.matrix, cal.matrix)
    assert back.alignment is not None and np.allclose(back.alignment, cal.alignment)
    assert np.allclose(back.body_matrix, cal.body_matrix)
    assert back.seed_model == cal.seed_model and back.model is cal.model


@pytest.mark.parametrize("edit, key", [
    (lambda r: r.update(format="other/1"), "format"),
    (lambda r: r.update(state="rejected"), "state"),
    (lambda r: r.update(offset=[1, 2]), "offset"),
    (lambda r: r["matrix"][0].__setitem__(0, None), "matrix"),
    (lambda r: r.update(field_strength=-1), "field_strength"),
    (lambda r: r["seed_model"].pop("kx"), "seed_model.kx"),
    (lambda r: r["quality"].update(positive_definite=False), "positive_definite"),
    (lambda r: r["alignment"].update(matrix=[[2, 0, 0], [0, 1, 0], [0, 0, 1]]), "alignment"),
])
def test_bad_records_are_refused_naming_the_key(cal, edit, key):
    rec = copy.deepcopy(json.loads(json.dumps(to_record(cal))))
    edit(rec)
    with pytest.raises(CalibrationError, match=key):
        from_record(rec)


def test_a_refused_alignment_is_written_and_read_back_without_a_matrix():
    """A fit whose accelerometer alignment was refused (a misaligned mount) reports
    the estimate without a matrix; the record it writes must load again (a warm
    start or a confirmed calibration was refused as corrupt)."""
    rng = np.random.default_rng(5)
    tilt = sim.Distortion.random(rng, 50.0)
    rec = sim.tumble(3000, rng, distortion=tilt)
    # the accelerometer mounted 25 deg off the magnetometer about x
    c, s = np.cos(np.radians(25.0)), np.sin(np.radians(25.0))
    rot = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    est = OnlineCalibrator(field_strength=50.0)
    est.update_many(rec.raw, np.asarray(rec.accel) @ rot.T)
    est.finish()
    cal = est.calibration
    assert cal is not None and cal.alignment is None
    assert "refused" in cal.extra["alignment"] and "matrix" not in cal.extra["alignment"]
    back = from_record(json.loads(json.dumps(to_record(cal))))
    assert back.alignment is None and "refused" in back.extra["alignment"]
    assert np.allclose(back.offset, cal.offset)
    broken = json.loads(json.dumps(to_record(cal)))
    del broken["alignment"]["refused"]
    with pytest.raises(CalibrationError, match="alignment"):
        from_record(broken)
