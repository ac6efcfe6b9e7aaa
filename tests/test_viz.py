"""Tests of viz/: the Rerun view of the estimator (read back from .rrd files) and the report.

Rerun runs in strict mode here (malformed data raises instead of warning). The
.rrd files are read back with ``rerun.chunk.RrdReader`` and checked with the
``rerun rrd verify`` command of the rerun-sdk wheel.
"""

from __future__ import annotations

import csv
import json
import math
import os
import pathlib
import signal
import socket
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

rr = pytest.importorskip("rerun")
pytest.importorskip("matplotlib")

from magsphere.online.batch import fit_batch  # noqa: E402
from magsphere.online.estimator import OnlineCalibrator  # noqa: E402
from magsphere.online.types import Ellipsoid  # noqa: E402
from magsphere.sim import Distortion, figure8, stationary, tumble  # noqa: E402
from magsphere.viz.report import coverage_counts, write_report, write_report_dir  # noqa: E402
from magsphere.viz.rerun_view import (  # noqa: E402
    EstimatorView,
    VizSettings,
    ellipsoid_pose,
    gate_passes,
    rerun_cli_path,
)

from magsphere.cli import main  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
CK_LOG = SHARED / "ck_explorer_accmag" / "mag.csv"
F = 50.0
ROOT = "/vehicle/replay"


@pytest.fixture(autouse=True)
def strict_rerun():
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(False)


def write_log(path: pathlib.Path, rec, *, accel: bool = True) -> pathlib.Path:
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "mx", "my", "mz"] + (["ax", "ay", "az"] if accel else []))
        for t, m, a in zip(rec.t_s, rec.raw, rec.accel, strict=True):
            row = [repr(float(t))] + [repr(float(v)) for v in m]
            if accel:
                row += [repr(float(v)) for v in a]
            w.writerow(row)
    return path


def rerun_exe() -> str:
    """The rerun CLI: the console script next to sys.executable, else the wheel's binary."""
    beside = pathlib.Path(sys.executable).with_name("rerun")
    if beside.is_file():
        return str(beside)
    exe = rerun_cli_path()
    if exe is None:
        pytest.skip("no rerun CLI in this environment")
    return exe


def rrd_verify(path: pathlib.Path) -> subprocess.CompletedProcess:
    return subprocess.run([rerun_exe(), "rrd", "verify", str(path)], capture_output=True,
                          text=True, timeout=120)


def read_rrd(path: pathlib.Path) -> tuple[object, dict[str, list]]:
    """(reader, {entity path: [record batches of its temporal chunks]})."""
    rd = rr.chunk.RrdReader(str(path))
    out: dict[str, list] = {}
    for c in rd.stream().to_chunks():
        if not c.is_static:
            out.setdefault(c.entity_path, []).append(c.to_record_batch())
    return rd, out


def column(batches: list, name: str) -> list[tuple[int, object]]:
    """(sample, value) of every row of ``name`` in the batches, sorted by sample."""
    rows = []
    for rb in batches:
        if name in rb.schema.names:
            rows += list(zip(rb.column("sample").to_pylist(), rb.column(name).to_pylist(),
                             strict=True))
    return sorted(rows, key=lambda r: r[0])


# ------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    """A hand-held figure-8 (upper hemisphere, converges over time) with a distortion."""
    d = tmp_path_factory.mktemp("viz")
    rng = np.random.default_rng(7)
    rec = figure8(6000, rng, field_strength=F, distortion=Distortion.random(rng, F),
                  noise_rel=0.005, cycles=8)
    return {"rec": rec, "log": write_log(d / "figure8.csv", rec), "dir": d}


@pytest.fixture(scope="module")
def replayed(sim):
    d = sim["dir"]
    rrd, out = d / "out.rrd", d / "out.csv"
    code = main(["replay", str(sim["log"]), "--output", str(out), "--rerun-save", str(rrd)])
    assert code == 0
    return {"rrd": rrd, "csv": out, **sim}


# ------------------------------------------------------------------ replay --rerun-save
def test_replay_rerun_save_verifies(replayed):
    res = rrd_verify(replayed["rrd"])
    assert res.returncode == 0, res.stdout + res.stderr
    assert "verified without error" in res.stdout + res.stderr


def test_replay_rrd_ellipsoid_converges_to_batch_fit(replayed):
    rd, ent = read_rrd(replayed["rrd"])
    assert [r.application_id for r in rd.recordings()] == ["magsphere"]
    fits = [p for p in ent if p.startswith(ROOT) and p.endswith("/mag/fit")]
    assert fits == [f"{ROOT}/mag/fit"]
    rows = column(ent[fits[0]], "Ellipsoids3D:centers")
    assert len(rows) >= 5
    centres = np.array([v[0] for _, v in rows])
    assert np.ptp(centres, axis=0).max() > 1.0  # the centre moves while it converges
    half = np.array([v[0] for _, v in column(ent[fits[0]], "Ellipsoids3D:half_sizes")])
    assert np.all(half > 0)
    batch = fit_batch(replayed["rec"].raw)
    err = np.linalg.norm(centres[-1] - batch.center)
    assert err < 0.01 * batch.mean_radius, (centres[-1], batch.center)
    # the last ellipsoid also has the batch fit's size
    assert math.isclose(float(np.prod(half[-1])) ** (1 / 3), batch.mean_radius, rel_tol=0.01)


def test_replay_rrd_points_scalars_log_blueprint(replayed):
    rd, ent = read_rrd(replayed["rrd"])
    n = len(replayed["rec"].raw)
    raw = column(ent[f"{ROOT}/mag/raw"], "Points3D:positions")
    corrected = column(ent[f"{ROOT}/mag/corrected"], "Points3D:positions")
    assert n // 10 - 5 <= len(raw) <= n  # decimated by point_decimation = 10
    assert len(corrected) > 100
    assert all(len(v) == 1 for _, v in raw)  # one point per row: the cloud accumulates
    np.testing.assert_allclose(raw[-1][1][0], replayed["rec"].raw[raw[-1][0]], rtol=1e-6)
    # corrected points lie on the sphere of radius F (raw units here: F = mean radius)
    c = np.array([v[0] for _, v in corrected[len(corrected) // 2:]])
    mag = np.linalg.norm(c, axis=1)
    assert np.std(mag) / np.mean(mag) < 0.03
    for path in ("plots/offset", "plots/field/raw_norm", "plots/field/corrected_norm",
                 "plots/seed/gain", "plots/seed/angle_deg", "plots/quality/coverage",
                 "plots/quality/fit_error", "plots/heading/magnetic_deg"):
        assert column(ent[f"{ROOT}/{path}"], "Scalars:scalars"), path
    offs = column(ent[f"{ROOT}/plots/offset"], "Scalars:scalars")
    assert all(len(v) == 3 for _, v in offs)
    assert rd.blueprints()
    texts = [v[0] for _, v in column(ent[f"{ROOT}/log"], "TextLog:text")]
    assert any(t.startswith("collecting") for t in texts)
    assert any(t.startswith("accepted") for t in texts)
    assert len(texts) < 50  # state changes only, not per sample


def test_replay_output_same_with_and_without_rerun(replayed, tmp_path):
    """The view only reads the estimator: the CSV is byte-identical."""
    plain = tmp_path / "plain.csv"
    assert main(["replay", str(replayed["log"]), "--output", str(plain)]) == 0
    assert plain.read_bytes() == replayed["csv"].read_bytes()


def test_replay_rerun_save_unwritable(sim, tmp_path, capsys):
    out = tmp_path / "out.csv"
    code = main(["replay", str(sim["log"]), "--output", str(out),
                 "--rerun-save", str(tmp_path / "no" / "such" / "dir" / "x.rrd")])
    err = capsys.readouterr().err
    assert code == 2 and "--rerun-save" in err
    assert not out.exists()


@pytest.mark.skipif(not CK_LOG.exists(), reason="shared data set ck_explorer_accmag absent")
def test_replay_real_log_rerun_save_verifies(tmp_path):
    rrd = tmp_path / "ck.rrd"
    code = main(["replay", str(CK_LOG), "--output", str(tmp_path / "ck.csv"),
                 "--rerun-save", str(rrd)])
    assert code in (0, 3)
    res = rrd_verify(rrd)
    assert res.returncode == 0, res.stdout + res.stderr
    _, ent = read_rrd(rrd)
    assert column(ent[f"{ROOT}/mag/fit"], "Ellipsoids3D:centers")
    assert column(ent[f"{ROOT}/mag/raw"], "Points3D:positions")


# ------------------------------------------------------------------ EstimatorView directly
def test_view_without_sink_is_disabled():
    v = EstimatorView(recording_id="none")
    assert not v.enabled and v.rec is None
    est = OnlineCalibrator()
    est.update((1.0, 2.0, 3.0))
    v.log_sample(0, 0.0, (1.0, 2.0, 3.0), True, None)
    v.log_state(0, 0.0, est)
    v.close()


def test_view_default_root_and_outliers(tmp_path):
    rng = np.random.default_rng(3)
    rec = tumble(1500, rng, field_strength=F, distortion=Distortion.random(rng, F))
    path = tmp_path / "v.rrd"
    est = OnlineCalibrator(field_strength=F)
    with EstimatorView(recording_id="veh 42/a", settings=VizSettings(
            save=str(path), point_decimation=5, strict=True)) as v:
        assert v.root == "/vehicle/veh_42_a"
        for i, (m, t) in enumerate(zip(rec.raw, rec.t_s, strict=True)):
            spike = i % 97 == 0 and i > 800
            x = m * 1.5 if spike else m
            est.update(tuple(x))
            cal = est.calibration
            v.log_sample(i, t, x, v.gate(est, x), None if cal is None else cal.apply(x))
            v.log_state(i, t, est)
        est.finish()
        v.log_state(i, t, est, force=True)
    assert rrd_verify(path).returncode == 0
    _, ent = read_rrd(path)
    colours = [c for rb in ent["/vehicle/veh_42_a/mag/raw"]
               for c in rb.column("Points3D:colors").to_pylist()]
    # red outliers (every spike is kept despite the decimation) and green/grey used points
    assert sum(1 for c in colours if c[0] == 0xE62828FF) >= 5
    assert len(colours) >= 1500 // 5
    assert gate_passes(est, rec.raw[-1]) and not gate_passes(est, rec.raw[-1] * 1.5)


def test_ellipsoid_pose_is_a_proper_rotation():
    rng = np.random.default_rng(11)
    for _ in range(20):
        a = rng.normal(size=(3, 3))
        shape = a @ a.T + 0.5 * np.eye(3)
        e = Ellipsoid(rng.normal(size=3), shape)
        centre, half, q = ellipsoid_pose(e)
        from scipy.spatial.transform import Rotation

        r = Rotation.from_quat(q).as_matrix()
        assert np.isclose(np.linalg.det(r), 1.0)
        rebuilt = r @ np.diag(1.0 / half**2) @ r.T
        np.testing.assert_allclose(rebuilt, e.shape, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(centre, e.center)


@pytest.mark.parametrize("kwargs", [
    {"ellipsoid_rate_hz": 0.0}, {"ellipsoid_rate_hz": math.nan}, {"point_decimation": 0},
    {"serve_grpc_port": 70000}, {"connect": "http://127.0.0.1:9876"},
])
def test_viz_settings_refuses(kwargs):
    with pytest.raises(ValueError):
        VizSettings(**kwargs)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_grpc_binds_loopback_only():
    psutil = pytest.importorskip("psutil")
    port = _free_port()
    v = EstimatorView(recording_id="served", settings=VizSettings(serve_grpc_port=port))
    try:
        deadline = time.monotonic() + 5
        listening = []
        while time.monotonic() < deadline and not listening:
            listening = [c for c in psutil.Process().net_connections(kind="inet")
                         if c.status == psutil.CONN_LISTEN and c.laddr.port == port]
            time.sleep(0.05)
        assert listening, "the gRPC server did not start"
        assert {c.laddr.ip for c in listening} <= {"127.0.0.1"}
    finally:
        v.close()


def test_connect_streams_to_a_recorder(tmp_path):
    """Live path: a loopback recorder (rerun --save) receives what the view sends."""
    exe = rerun_cli_path()
    if exe is None:
        pytest.skip("no rerun binary")
    port, path = _free_port(), tmp_path / "live.rrd"
    proc = subprocess.Popen([exe, "--bind", "127.0.0.1", "--port", str(port), "--save",
                             str(path)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.05)
        rng = np.random.default_rng(5)
        rec = tumble(1000, rng, field_strength=F, distortion=Distortion.random(rng, F))
        est = OnlineCalibrator()
        v = EstimatorView(recording_id="live", settings=VizSettings(
            connect=f"rerun+http://127.0.0.1:{port}/proxy"))
        for i, (m, t) in enumerate(zip(rec.raw, rec.t_s, strict=True)):
            est.update(tuple(m))
            v.log_sample(i, t, m, True, None)
            v.log_state(i, t, est)
        v.close()
        time.sleep(0.5)
    finally:
        os.killpg(proc.pid, signal.SIGINT)  # the recorder writes no footer when stopped
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no footer": expected for a stopped recorder
        _, ent = read_rrd(path)
    assert len(column(ent["/vehicle/live/mag/raw"], "Points3D:positions")) == 100
    assert column(ent["/vehicle/live/mag/fit"], "Ellipsoids3D:centers")


# ------------------------------------------------------------------ report
def _png_stats(path: pathlib.Path) -> tuple[float, int]:
    """(fraction of non-white pixels, number of distinct colours)."""
    import matplotlib.image as mpimg

    img = mpimg.imread(str(path))[..., :3]
    q = np.round(img * 255).astype(np.uint8)
    non_white = float(np.mean(np.any(q < 245, axis=-1)))
    distinct = len(np.unique(q.reshape(-1, 3), axis=0))
    return non_white, distinct


@pytest.mark.slow
def test_fit_plot_and_report_dir(sim, tmp_path, capsys):
    png, rdir, cal_json = tmp_path / "report.png", tmp_path / "rep", tmp_path / "cal.json"
    code = main(["fit", str(sim["log"]), "--field-strength", "50", "--output", str(cal_json),
                 "--plot", str(png), "--report", str(rdir)])
    assert code == 0
    assert json.loads(cal_json.read_text())["state"] == "accepted"
    non_white, distinct = _png_stats(png)
    assert non_white > 0.10 and distinct > 200, (non_white, distinct)
    for name in ("report.png", "projections.png", "magnitude.png", "coverage.png"):
        nw, dc = _png_stats(rdir / name)
        assert nw > 0.05 and dc > 50, (name, nw, dc)
    index = (rdir / "index.md").read_text()
    assert "![coverage](coverage.png)" in index and "kx ky kz" in index and "50 uT" in index


def test_fit_plot_without_calibration(tmp_path, capsys):
    rng = np.random.default_rng(2)
    log = write_log(tmp_path / "still.csv", stationary(800, rng, field_strength=F,
                                                       distortion=Distortion.random(rng, F)))
    png = tmp_path / "still.png"
    code = main(["fit", str(log), "--plot", str(png)])
    out = capsys.readouterr().out
    assert code == 3  # unchanged by --plot
    assert json.loads(out)["state"] != "accepted"
    non_white, distinct = _png_stats(png)
    assert non_white > 0.05 and distinct > 50


def test_fit_plot_unwritable(sim, tmp_path, capsys):
    bad = tmp_path / "file"
    bad.write_text("x")
    code = main(["fit", str(sim["log"]), "--plot", str(bad / "r.png")])
    assert code == 2 and "--plot" in capsys.readouterr().err


def test_coverage_counts_grid():
    # one direction per cell centre gives one sample in every cell
    bands, sectors = 8, 10
    z = -1 + (np.arange(bands) + 0.5) * 2 / bands
    lon = -np.pi + (np.arange(sectors) + 0.5) * 2 * np.pi / sectors
    zz, ll = np.meshgrid(z, lon, indexing="ij")
    r = np.sqrt(1 - zz**2)
    d = np.stack([r * np.cos(ll), r * np.sin(ll), zz], axis=-1).reshape(-1, 3)
    centre = np.array([1.0, -2.0, 3.0])
    counts = coverage_counts(centre + 40 * d, centre)
    assert counts.shape == (8, 10) and np.all(counts == 1)


def test_write_report_api(tmp_path):
    rng = np.random.default_rng(4)
    rec = tumble(1200, rng, field_strength=F, distortion=Distortion.random(rng, F))
    est = OnlineCalibrator(field_strength=F)
    est.update_many(rec.raw)
    est.finish()
    p = write_report(rec.raw, est.calibration, None, tmp_path / "sub" / "r.png")
    assert pathlib.Path(p).is_file()
    files = write_report_dir(tmp_path / "d", rec.raw, est.calibration, rec.t_s)
    assert all(pathlib.Path(f).is_file() for f in files)
    with pytest.raises(ValueError):
        write_report(np.zeros((0, 3)), None, None, tmp_path / "x.png")
