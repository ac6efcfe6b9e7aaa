"""Tests of the command line (magsphere/cli.py; CONVENTIONS.md, "Command line")."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import pathlib
import subprocess
import sys
import tomllib
from datetime import datetime

import numpy as np
import pytest
from magsphere.online.config import ConfigError, EstimatorConfig
from magsphere.online.heading import magnetic_heading_deg_scalar
from magsphere.sim import Distortion, stationary, tumble

from magsphere.cli import REPLAY_COLUMNS, main
from magsphere.settings import load_estimator_config

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
F = 50.0
HEADER = "t,state,heading_deg,cx,cy,cz,offset_x,offset_y,offset_z"

RECORD_KEYS = {
    "format": str, "offset": list, "matrix": list, "field_strength": float, "units": str,
    "convention": str, "seed_model": dict, "quality": dict, "state": str, "created": str,
}
QUALITY_KEYS = {
    "samples": int, "coverage": float, "fit_error": float, "condition": float,
    "positive_definite": bool,
}
SEED_KEYS = ("kx", "ky", "kz", "alpha_deg", "beta_deg", "gamma_deg")


def write_log(path: pathlib.Path, rec, *, accel: bool = True, bad_rows: dict | None = None):
    """Write a Recording as a CSV log; ``bad_rows`` maps row index -> mx text."""
    bad_rows = bad_rows or {}
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "mx", "my", "mz"] + (["ax", "ay", "az"] if accel else []))
        for i, (t, m, a) in enumerate(zip(rec.t_s, rec.raw, rec.accel, strict=True)):
            row = [repr(float(t))] + [repr(float(v)) for v in m]
            if i in bad_rows:
                row[1] = bad_rows[i]
            if accel:
                row += [repr(float(v)) for v in a]
            w.writerow(row)
    return path


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    rng = np.random.default_rng(20240601)
    rec = tumble(2000, rng, field_strength=F, distortion=Distortion.random(rng, F), noise_rel=0.005)
    still = stationary(2000, rng, field_strength=F, distortion=Distortion.random(rng, F))
    bad = {5: "nan", 17: "", 400: "inf", 1500: "x"}
    return {
        "rec": rec,
        "tumble": write_log(d / "tumble.csv", rec),
        "tumble_noaccel": write_log(d / "tumble_noaccel.csv", rec, accel=False),
        "tumble_bad": write_log(d / "tumble_bad.csv", rec, bad_rows=bad),
        "bad_rows": bad,
        "stationary": write_log(d / "stationary.csv", still),
    }


def run(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def read_csv(path) -> tuple[str, list[dict[str, str]]]:
    with open(path, newline="", encoding="utf-8") as fh:
        header = fh.readline().rstrip("\n")
        fh.seek(0)
        return header, list(csv.DictReader(fh))


def check_record(rec: dict) -> None:
    """All keys of the conventions' calibration record, with the right types."""
    for key, typ in RECORD_KEYS.items():
        assert key in rec, key
        assert isinstance(rec[key], typ), (key, rec[key])
    assert rec["format"] == "magsphere.calibration/1"
    assert rec["state"] == "accepted"
    assert rec["convention"] in ("symmetric", "seed")
    assert len(rec["offset"]) == 3 and all(isinstance(v, float) for v in rec["offset"])
    assert len(rec["matrix"]) == 3
    assert all(len(r) == 3 and all(isinstance(v, float) for v in r) for r in rec["matrix"])
    assert set(rec["seed_model"]) >= set(SEED_KEYS)
    assert all(isinstance(rec["seed_model"][k], float) for k in SEED_KEYS)
    for key, typ in QUALITY_KEYS.items():
        assert isinstance(rec["quality"][key], typ), (key, rec["quality"].get(key))
    assert rec["quality"]["positive_definite"] is True
    assert 0.0 <= rec["quality"]["coverage"] <= 1.0
    created = datetime.fromisoformat(rec["created"])
    assert created.utcoffset() is not None and created.utcoffset().total_seconds() == 0


def corrected_norms(rec: dict, raw: np.ndarray) -> np.ndarray:
    m = np.array(rec["matrix"])
    return np.linalg.norm((raw - np.array(rec["offset"])) @ m.T, axis=1)


# --------------------------------------------------------------------- fit
def test_fit_full_tumble_with_field_strength(capsys, logs):
    code, out, err = run(capsys, "fit", logs["tumble"], "--field-strength", F)
    assert code == 0, err
    rec = json.loads(out)
    check_record(rec)
    assert rec["units"] == "uT" and rec["field_strength"] == F
    assert rec["model"] == "ellipsoid"
    norms = corrected_norms(rec, logs["rec"].raw)
    assert abs(norms.mean() / F - 1) < 0.005
    assert np.sqrt(np.mean((norms / F - 1) ** 2)) < 0.02
    # one-line summary on stderr
    summary = [ln for ln in err.splitlines() if ln.startswith("fit:")]
    assert len(summary) == 1
    assert "2000 samples read" in summary[0] and "state accepted" in summary[0]
    assert "outliers" in summary[0] and "used" in summary[0]


def test_fit_without_field_strength_is_raw(capsys, logs):
    code, out, err = run(capsys, "fit", logs["tumble"])
    assert code == 0, err
    rec = json.loads(out)
    check_record(rec)
    assert rec["units"] == "raw"
    # F is the geometric mean of the fitted semi-axes, |corrected| ~ F
    m = np.array(rec["matrix"])
    semi = rec["field_strength"] / np.linalg.svd(m, compute_uv=False)
    assert math.isclose(float(np.prod(semi)) ** (1 / 3), rec["field_strength"], rel_tol=1e-9)
    norms = corrected_norms(rec, logs["rec"].raw)
    assert abs(norms.mean() / rec["field_strength"] - 1) < 0.005


def test_fit_units_and_convention_options(capsys, logs, tmp_path):
    # --units is the unit of the log's values: converted to uT, F in uT (issue 13)
    code, out, _ = run(capsys, "fit", logs["tumble"], "--field-strength", F, "--convention",
                       "seed")
    assert code == 0
    base = json.loads(out)
    assert (base["units"], base["field_strength"], base["convention"]) == ("uT", F, "seed")
    assert "raw_units" not in base and "input_units" not in base  # a plain CSV: as before
    nt = tmp_path / "tumble_nT.csv"
    with open(logs["tumble"]) as src, open(nt, "w") as dst:
        dst.write(src.readline())
        for line in src:
            v = line.rstrip("\n").split(",")
            dst.write(",".join([v[0]] + [repr(float(x) * 1000.0) for x in v[1:4]] + v[4:]) + "\n")
    code, out, err = run(capsys, "fit", nt, "--field-strength", F, "--units", "nT",
                         "--convention", "seed")
    assert code == 0, err
    rec = json.loads(out)
    assert (rec["units"], rec["raw_units"], rec["input_units"]) == ("uT", "uT", "nT")
    np.testing.assert_allclose(rec["offset"], base["offset"], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(rec["matrix"], base["matrix"], rtol=1e-6, atol=1e-9)
    # a unit it does not know is refused, not recorded as a label
    code, _, err = run(capsys, "fit", logs["tumble"], "--units", "furlongs")
    assert code == 2 and "unknown unit 'furlongs'" in err
    code, _, err = run(capsys, "fit", logs["tumble"], "--units", "counts")
    assert code == 2 and "--scale" in err
    code, out, err = run(capsys, "fit", logs["tumble"], "--units", "counts", "--scale", "0.5",
                         "--field-strength", F / 2)
    assert code == 0, err
    assert json.loads(out)["input_units"] == "counts"


def test_fit_output_file(capsys, logs, tmp_path):
    target = tmp_path / "cal.json"
    code, out, err = run(capsys, "fit", logs["tumble"], "--field-strength", F,
                         "--output", target)
    assert code == 0, err
    assert out == ""
    rec = json.loads(target.read_text(encoding="utf-8"))
    check_record(rec)
    assert str(target) in err
    assert [p.name for p in tmp_path.iterdir()] == ["cal.json"]  # no temporary left over


def test_fit_stationary_has_no_calibration(capsys, logs):
    code, out, err = run(capsys, "fit", logs["stationary"], "--field-strength", F)
    assert code == 3, err
    rec = json.loads(out)
    assert rec["format"] == "magsphere.calibration/1"
    assert rec["state"] in ("collecting", "converging", "rejected")
    assert isinstance(rec["reason"], str) and rec["reason"]
    assert isinstance(rec["quality"]["samples"], int)
    assert isinstance(rec["quality"]["coverage"], float)
    assert "offset" not in rec and "matrix" not in rec
    datetime.fromisoformat(rec["created"])
    assert f"state {rec['state']}" in err


def test_fit_not_accepted_record_is_refused_as_calibration(capsys, logs, tmp_path):
    target = tmp_path / "cal.json"
    assert run(capsys, "fit", logs["stationary"], "-o", target)[0] == 3
    code, _, err = run(capsys, "replay", logs["tumble"], "-o", tmp_path / "o.csv",
                       "--calibration", target)
    assert code == 2 and "only 'accepted' records are usable" in err


@pytest.mark.parametrize("kind", ["missing", "directory", "no_header", "whitespace", "binary"])
def test_fit_unreadable_input(capsys, tmp_path, kind):
    p = tmp_path / "log.csv"
    if kind == "directory":
        p.mkdir()
    elif kind == "no_header":
        p.write_text("0.0,1,2,3\n0.1,1,2,3\n")
    elif kind == "whitespace":
        p.write_text("t mx my mz\n0 1 2 3\n")
    elif kind == "binary":
        p.write_bytes(b"\xff\xfe\x00garbage\x80\x81")
    code, out, err = run(capsys, "fit", p)
    assert code == 2
    assert out == ""
    assert "cannot read log" in err and str(p) in err


def test_fit_counts_skipped_rows(capsys, logs):
    code, out, err = run(capsys, "fit", logs["tumble_bad"], "--field-strength", F)
    assert code == 0
    assert "1996 samples read" in err
    assert "4 rows skipped" in err
    assert "non_finite 2" in err and "missing_value 1" in err and "non_numeric 1" in err


def test_fit_bad_field_strength(capsys, logs):
    for value in ("0", "-3", "nan", "abc"):
        code, out, err = run(capsys, "fit", logs["tumble"], "--field-strength", value)
        assert code == 2 and out == "" and "--field-strength" in err


# --------------------------------------------------------------------- replay
def test_replay_tumble(capsys, logs, tmp_path):
    out_csv = tmp_path / "out.csv"
    code, out, err = run(capsys, "replay", logs["tumble"], "--output", out_csv,
                         "--field-strength", F)
    assert code == 0, err
    header, rows = read_csv(out_csv)
    assert header.startswith(HEADER + ",")
    assert tuple(header.split(",")[:9]) == REPLAY_COLUMNS
    assert header.split(",")[9:] == ["uncertainty_deg", "model", "disturbed"]
    assert len(rows) == 2000
    rec = logs["rec"]
    np.testing.assert_array_equal([float(r["t"]) for r in rows], rec.t_s)

    states = [r["state"] for r in rows]
    assert states[0] == "collecting" and states[-1] == "accepted"
    first = states.index("accepted")
    assert 0 < first < 1000
    assert all(s == "accepted" for s in states[first:])  # a clean log never loses it
    assert set(states[:first]) <= {"collecting", "converging", "rejected"}
    for r in rows[:first]:
        assert all(r[k] == "" for k in REPLAY_COLUMNS[2:] + ("uncertainty_deg", "model",
                                                             "disturbed"))
    for i, r in enumerate(rows[first:], start=first):
        assert r["heading_deg"] != "" and 0.0 <= float(r["heading_deg"]) < 360.0
        assert r["model"] == "ellipsoid"
        c = np.array([float(r[k]) for k in ("cx", "cy", "cz")])
        off = np.array([float(r[k]) for k in ("offset_x", "offset_y", "offset_z")])
        assert abs(np.linalg.norm(c) / F - 1) < 0.05
        assert np.linalg.norm(off - rec.distortion.offset) < 0.05 * F
        if i % 97 == 0:  # the heading is the tilt-compensated one of the corrected sample
            h = magnetic_heading_deg_scalar(*c, *rec.accel[i])
            d = (float(r["heading_deg"]) - h + 180.0) % 360.0 - 180.0
            assert abs(d) < 1e-5
    assert "2000 rows written" in err and "0 rows skipped" in err
    assert "at end of log" in err and "state accepted" in err
    assert out == ""


def test_replay_without_accel_is_level(capsys, logs, tmp_path):
    out_csv = tmp_path / "out.csv"
    code, _, err = run(capsys, "replay", logs["tumble_noaccel"], "-o", out_csv,
                       "--field-strength", F)
    assert code == 0
    assert "heading_deg assumes a level sensor" in err
    _, rows = read_csv(out_csv)
    r = rows[-1]
    c = [float(r[k]) for k in ("cx", "cy", "cz")]
    assert abs(float(r["heading_deg"]) - magnetic_heading_deg_scalar(*c)) < 1e-5


def test_replay_zero_accel_row_has_no_heading(capsys, logs, tmp_path):
    lines = logs["tumble"].read_text().splitlines()
    fields = lines[1901].split(",")  # data row 1900
    lines[1901] = ",".join(fields[:4] + ["0", "0", "0"])
    log = tmp_path / "zero.csv"
    log.write_text("\n".join(lines) + "\n")
    out_csv = tmp_path / "out.csv"
    code, _, err = run(capsys, "replay", log, "-o", out_csv, "--field-strength", F)
    assert code == 0
    _, rows = read_csv(out_csv)
    assert len(rows) == 2000
    assert rows[1900]["heading_deg"] == "" and rows[1900]["cx"] != ""
    assert rows[1899]["heading_deg"] != "" and rows[1901]["heading_deg"] != ""
    assert "1 rows without heading (zero accelerometer reading)" in err


def test_replay_skips_bad_rows(capsys, logs, tmp_path):
    out_csv = tmp_path / "out.csv"
    code, _, err = run(capsys, "replay", logs["tumble_bad"], "-o", out_csv, "--field-strength", F)
    assert code == 0
    _, rows = read_csv(out_csv)
    assert len(rows) == 2000 - len(logs["bad_rows"])
    good_t = np.delete(logs["rec"].t_s, sorted(logs["bad_rows"]))
    np.testing.assert_array_equal([float(r["t"]) for r in rows], good_t)
    assert "4 rows skipped" in err and "non_finite 2" in err
    assert f"{len(rows)} rows written" in err


def test_replay_warm_start(capsys, logs, tmp_path):
    cal = tmp_path / "cal.json"
    assert run(capsys, "fit", logs["tumble"], "--field-strength", F, "-o", cal)[0] == 0
    out_csv = tmp_path / "out.csv"
    code, _, err = run(capsys, "replay", logs["tumble"], "-o", out_csv, "--calibration", cal)
    assert code == 0, err
    _, rows = read_csv(out_csv)
    assert len(rows) == 2000
    assert all(r["state"] == "accepted" for r in rows)
    assert all(r["heading_deg"] != "" for r in rows)
    stored = json.loads(cal.read_text())
    first_off = [float(rows[0][k]) for k in ("offset_x", "offset_y", "offset_z")]
    np.testing.assert_allclose(first_off, stored["offset"], rtol=1e-8)
    c = np.array([float(rows[0][k]) for k in ("cx", "cy", "cz")])
    assert abs(np.linalg.norm(c) / F - 1) < 0.05  # F and units taken from the record


@pytest.mark.parametrize("kind", ["missing", "not_json", "not_object", "bad_matrix", "format"])
def test_replay_bad_calibration(capsys, logs, tmp_path, kind):
    cal = tmp_path / "cal.json"
    if kind != "missing":
        good = tmp_path / "good.json"
        assert run(capsys, "fit", logs["tumble"], "--field-strength", F, "-o", good)[0] == 0
        rec = json.loads(good.read_text())
        text = {
            "not_json": "{not json",
            "not_object": "[1, 2, 3]",
            "bad_matrix": json.dumps({**rec, "matrix": [[1, 0], [0, 1]]}),
            "format": json.dumps({**rec, "format": "other/1"}),
        }[kind]
        cal.write_text(text)
    out_csv = tmp_path / "out.csv"
    code, out, err = run(capsys, "replay", logs["tumble"], "-o", out_csv, "--calibration", cal)
    assert code == 2
    assert "--calibration" in err and str(cal) in err
    assert not out_csv.exists()
    if kind == "bad_matrix":
        assert "matrix" in err


def test_replay_rerun_save_writes_a_recording(capsys, logs, tmp_path):
    out_csv, rrd = tmp_path / "out.csv", tmp_path / "x.rrd"
    code, out, err = run(capsys, "replay", logs["tumble"], "-o", out_csv, "--rerun-save", rrd)
    assert code == 0, err
    assert out_csv.exists() and rrd.exists() and rrd.stat().st_size > 1000


def test_replay_unreadable_input(capsys, tmp_path):
    out_csv = tmp_path / "out.csv"
    code, _, err = run(capsys, "replay", tmp_path / "nope.csv", "-o", out_csv)
    assert code == 2 and "not found" in err
    assert not out_csv.exists()


def test_replay_requires_output(capsys, logs):
    code, _, err = run(capsys, "replay", logs["tumble"])
    assert code == 2 and "--output" in err


def test_replay_stationary_exit_3(capsys, logs, tmp_path):
    out_csv = tmp_path / "out.csv"
    code, _, err = run(capsys, "replay", logs["stationary"], "-o", out_csv, "--field-strength", F)
    assert code == 3
    _, rows = read_csv(out_csv)
    assert len(rows) == 2000 and all(r["heading_deg"] == "" for r in rows)
    assert all(r["state"] != "accepted" for r in rows)


# --------------------------------------------------------------------- config
def write_toml(tmp_path, text: str) -> pathlib.Path:
    p = tmp_path / "cfg.toml"
    p.write_text(text, encoding="utf-8")
    return p


@pytest.mark.parametrize("cmd", ["fit", "replay"])
def test_config_unknown_key(capsys, logs, tmp_path, cmd):
    cfg = write_toml(tmp_path, "[estimator]\nmin_sampels = 100\n")
    extra = ["-o", tmp_path / "out.csv"] if cmd == "replay" else []
    code, out, err = run(capsys, cmd, logs["tumble"], "--config", cfg, *extra)
    assert code == 2 and out == ""
    assert "'min_sampels'" in err and "did you mean 'min_samples'" in err


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ('[estimator]\nmax_fit_error = "5 %"\n', "max_fit_error"),
        ("[estimator]\nevaluate_every = 100.5\n", "evaluate_every"),
        ("[estimator]\nforgetting_factor = 1.5\n", "forgetting_factor"),
        ("[estimator]\noutlier_gate = true\n", "outlier_gate"),
        ("estimator = 3\n", "[estimator]"),
        ("[estimator\n", "not valid TOML"),
    ],
)
def test_config_bad_values(capsys, logs, tmp_path, text, key):
    cfg = write_toml(tmp_path, text)
    code, _, err = run(capsys, "fit", logs["tumble"], "--config", cfg)
    assert code == 2
    assert key in err and str(cfg) in err


def test_config_is_applied(capsys, logs, tmp_path):
    cfg = write_toml(tmp_path, "[service]\nvehicle = 'x'\n\n[estimator]\nmin_samples = 5000\n")
    code, out, _ = run(capsys, "fit", logs["tumble"], "--config", cfg)
    assert code == 3
    rec = json.loads(out)
    assert rec["state"] == "collecting" and "< 5000" in rec["reason"]


def test_config_missing_file(capsys, logs, tmp_path):
    code, _, err = run(capsys, "fit", logs["tumble"], "--config", tmp_path / "none.toml")
    assert code == 2 and "settings file not found" in err


def test_load_estimator_config(tmp_path):
    assert load_estimator_config(write_toml(tmp_path, "")) == EstimatorConfig()
    cfg = load_estimator_config(write_toml(tmp_path, "[estimator]\nmax_condition = 100\n"))
    assert cfg.max_condition == 100.0 and isinstance(cfg.max_condition, float)
    with pytest.raises(ConfigError, match="block_size"):
        load_estimator_config(write_toml(tmp_path, "[estimator]\nblock_size = 0\n"))


def test_example_config_has_every_field_at_its_default():
    path = REPO / "configs" / "estimator.toml"
    with open(path, "rb") as fh:
        table = tomllib.load(fh)["estimator"]
    names = [f.name for f in dataclasses.fields(EstimatorConfig)]
    assert set(table) == set(names)
    assert load_estimator_config(path) == EstimatorConfig()
    text = path.read_text(encoding="utf-8").splitlines()
    for name in names:  # each key has a comment right above it
        i = next(k for k, ln in enumerate(text) if ln.startswith(f"{name} ="))
        assert text[i - 1].startswith("#"), name


# --------------------------------------------------------------------- misc
def test_run_with_a_missing_config_is_refused(capsys, tmp_path):
    code, out, err = run(capsys, "run", "--config", tmp_path / "x.toml")
    assert code == 2 and out == "" and "not found" in err


def test_help_and_usage(capsys):
    code, out, _ = run(capsys, "--help")
    assert code == 0 and "fit" in out and "replay" in out
    code, out, _ = run(capsys, "run", "--help")
    assert code == 0 and "--listen" in out and "--state-dir" in out
    assert run(capsys)[0] == 2
    assert run(capsys, "bogus")[0] == 2
    code, _, err = run(capsys, "fit", "x.csv", "--no-such-option")
    assert code == 2 and "--no-such-option" in err


def test_python_dash_m(logs, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run(
        [sys.executable, "-m", "magsphere", "fit", str(logs["tumble"]), "--field-strength", "50"],
        capture_output=True, text=True, cwd=tmp_path, env=env, timeout=60, check=False,
    )
    assert proc.returncode == 0, proc.stderr
    check_record(json.loads(proc.stdout))
    proc = subprocess.run(
        [sys.executable, "-m", "magsphere", "fit", str(tmp_path / "missing.csv")],
        capture_output=True, text=True, cwd=tmp_path, env=env, timeout=60, check=False,
    )
    assert proc.returncode == 2 and proc.stdout == "" and "not found" in proc.stderr


# --------------------------------------------------------------------- real logs
def shared(rel: str) -> pathlib.Path:
    p = SHARED / rel
    if not p.is_file():
        pytest.skip(f"{p} not available")
    return p


@pytest.mark.parametrize(
    "rel", ["ck_explorer_accmag/mag.csv", "qmc5883l_tomisuarez/mag_filtered.csv"]
)
def test_real_full_sphere_logs_are_accepted(capsys, rel):
    code, out, err = run(capsys, "fit", shared(rel))
    assert code == 0, err
    rec = json.loads(out)
    check_record(rec)
    assert rec["model"] == "ellipsoid" and rec["units"] == "raw"


def test_real_ck_explorer_matches_batch_fit(capsys):
    code, out, _ = run(capsys, "fit", shared("ck_explorer_accmag/mag.csv"))
    assert code == 0
    # SOURCE.md: 10-coefficient quadric offset [0.1481, 0.3892, -0.05887]
    np.testing.assert_allclose(json.loads(out)["offset"], [0.1481, 0.3892, -0.05887], atol=1e-3)


def test_real_qmc5883l_matches_batch_fit(capsys):
    code, out, _ = run(capsys, "fit", shared("qmc5883l_tomisuarez/mag_filtered.csv"))
    assert code == 0
    # SOURCE.md: 10-coefficient quadric offset [6195, 248.3, 3480], semi-axes 1596/1085/708.8
    rec = json.loads(out)
    np.testing.assert_allclose(rec["offset"], [6195, 248.3, 3480], atol=15.0)
    semi = np.sort(rec["field_strength"] / np.linalg.svd(np.array(rec["matrix"]), compute_uv=False))
    np.testing.assert_allclose(semi, [708.8, 1085, 1596], rtol=0.02)


def test_real_ximu_partial_coverage_is_never_a_full_ellipsoid(capsys):
    code, out, err = run(capsys, "fit", shared("ximu_fusion_example/mag.csv"))
    rec = json.loads(out)
    assert code in (0, 3), err
    if code == 0:
        assert rec["state"] == "accepted"
        assert rec["model"] in ("sphere", "plane")
    else:
        assert rec["state"] != "accepted" and rec["reason"]


def _replay_rows(capsys, tmp_path, rel):
    out_csv = tmp_path / "out.csv"
    code, _, err = run(capsys, "replay", shared(rel), "--output", out_csv)
    with open(out_csv, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return code, err, rows


@pytest.mark.parametrize(
    "rel", ["ck_explorer_accmag/mag.csv", "qmc5883l_tomisuarez/mag_filtered.csv"]
)
def test_real_replay_full_sphere_accepts_an_ellipsoid(capsys, tmp_path, rel):
    code, err, rows = _replay_rows(capsys, tmp_path, rel)
    assert code == 0, err
    assert rows[-1]["state"] == "accepted" and rows[-1]["model"] == "ellipsoid"
    # heading appears with the first calibration and stays
    first = next(i for i, r in enumerate(rows) if r["heading_deg"])
    assert all(r["heading_deg"] for r in rows[first:])
    assert all(not r["heading_deg"] for r in rows[:first])


def test_real_replay_partial_coverage_falls_back(capsys, tmp_path):
    code, err, rows = _replay_rows(capsys, tmp_path, "ximu_fusion_example/mag.csv")
    assert code in (0, 3), err
    models = {r["model"] for r in rows if r["model"]}
    assert "ellipsoid" not in models, models


def test_replay_refuses_duplicates_and_reports_out_of_order(capsys, logs, tmp_path):
    # issue 16 item 7: a repeated row (same time and field) is refused as the service
    # refuses mag_duplicate; a time stepping back is used in order and reported
    lines = pathlib.Path(logs["tumble"]).read_text().splitlines()
    dup = lines[:101] + [lines[100]] + lines[101:]
    back = dup[:301] + [dup[150]] + dup[301:]  # an old sample again, later in the file
    p = tmp_path / "dup.csv"
    p.write_text("\n".join(back) + "\n")
    out = tmp_path / "out.csv"
    code, _, err = run(capsys, "replay", p, "-o", out, "--field-strength", F)
    assert code == 0, err
    _, rows = read_csv(out)
    assert len(rows) == len(lines) - 1 + 1  # every original row, the back-step, no duplicate
    assert "duplicate 1" in err and "first at lines 102" in err
    assert "1 samples have a time before the previous sample's (first at lines 302)" in err
