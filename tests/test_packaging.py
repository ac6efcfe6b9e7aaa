"""Project basics: version, licence, extras (one line when missing), record provenance."""

from __future__ import annotations

import importlib.metadata
import json
import subprocess
import sys
import textwrap
import tomllib
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
from magsphere.online import OnlineCalibrator
from magsphere.online.record import from_record, to_record
from magsphere.transport import wire

import magsphere
from magsphere import cli, extras, provenance, sim
from magsphere.persistence import load_calibration, save_calibration

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


@pytest.fixture(scope="module")
def cal():
    rng = np.random.default_rng(11)
    rec = sim.tumble(2000, rng, distortion=sim.Distortion.random(rng, 50.0))
    est = OnlineCalibrator(field_strength=50.0)
    est.update_many(rec.raw, rec.accel)
    est.finish()
    assert est.calibration is not None and est.calibration.created is None
    return est.calibration


# ----------------------------------------------------------------- version, licence
def test_version_has_one_source(capsys):
    assert magsphere.__version__ == importlib.metadata.version("magsphere")
    assert magsphere.__version__ == PYPROJECT["project"]["version"]
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"magsphere {magsphere.__version__}"


def test_licence_is_the_apache_text_the_metadata_names():
    text = (ROOT / "LICENSE").read_text()
    assert PYPROJECT["project"]["license"] == "Apache-2.0"
    assert "Apache License" in text and "Version 2.0, January 2004" in text
    assert "TERMS AND CONDITIONS FOR USE, REPRODUCTION, AND DISTRIBUTION" in text
    assert "END OF TERMS AND CONDITIONS" in text  # the full text, not a stub
    assert (ROOT / "CHANGELOG.md").read_text().startswith("# Changelog")
    assert {"Homepage", "Changelog"} <= set(PYPROJECT["project"]["urls"])


# ----------------------------------------------------------------- extras
def _dist(req: str) -> str:
    return req.split("[")[0].split("=")[0].split(">")[0].split("<")[0].strip().lower()


def test_base_dependencies_are_the_estimators_only():
    assert {_dist(r) for r in PYPROJECT["project"]["dependencies"]} == {
        "numpy", "scipy", "filterpy"}
    opt = PYPROJECT["project"]["optional-dependencies"]
    assert set(extras.EXTRA_MODULES) <= set(opt)
    assert opt["all"] == ["magsphere[zenoh,can,viz,logs,ros2]"]
    assert "magsphere[all]" in opt["test"]  # the README's commands keep working


@pytest.mark.parametrize("blocked, argv, extra", [
    ("zenoh", ["run", "--duration", "0.1"], "zenoh"),
    ("orjson", ["run", "--duration", "0.1"], "zenoh"),
    ("zenoh", ["simulate", "--samples", "10"], "zenoh"),
    ("cantools", ["simulate", "--samples", "10", "--can-log", "x.log"], "can"),
    ("zenoh", ["demo"], "zenoh"),
    ("rerun", ["replay", "LOG", "--output", "OUT", "--rerun-save", "x.rrd"], "viz"),
    ("pymavlink", ["fit", "BIN"], "logs"),  # the readers' own check, same one line
])
def test_a_missing_extra_gives_one_line(monkeypatch, capsys, tmp_path, blocked, argv, extra):
    log = tmp_path / "log.csv"
    log.write_text("t,mx,my,mz\n0,1,2,3\n")
    (tmp_path / "flight.bin").write_bytes(b"")
    names = {"LOG": str(log), "OUT": str(tmp_path / "o.csv"), "BIN": str(tmp_path / "flight.bin")}
    argv = [names.get(a, a) for a in argv]
    if argv[0] == "run":
        argv += ["--state-dir", str(tmp_path / "state")]
    monkeypatch.chdir(tmp_path)
    monkeypatch.setitem(sys.modules, blocked, None)  # import of it now fails
    code = cli.main(argv)
    out, err = capsys.readouterr()
    command = "magsphere " + argv[0]
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and "Traceback" not in err
    assert f"needs the '{extra}' extra" in err and f"pip install 'magsphere[{extra}]'" in err
    assert err.startswith(command)
    assert not (tmp_path / "state").exists() and not (tmp_path / "x.rrd").exists()


def test_a_deeper_missing_module_is_named_by_its_extra(monkeypatch, capsys):
    def handler(_args):
        raise ModuleNotFoundError("No module named 'pymavlink'", name="pymavlink")

    monkeypatch.setattr(cli, "_cmd_export", handler)  # build_parser reads it at call
    assert cli.main(["export", "x.json", "--format", "json"]) == 2
    err = capsys.readouterr().err
    assert err == "magsphere export needs the 'logs' extra: pip install 'magsphere[logs]'\n"


def test_fit_replay_export_without_any_extra(tmp_path):
    """The base install's commands import none of the optional libraries."""
    rng = np.random.default_rng(5)
    rec = sim.tumble(2000, rng, distortion=sim.Distortion.random(rng, 50.0))
    log = tmp_path / "log.csv"
    np.savetxt(log, np.column_stack([rec.t_s, rec.raw, rec.accel]), delimiter=",",
               header="t,mx,my,mz,ax,ay,az", comments="", fmt="%.17g")
    blocked = sorted({m for mods in extras.EXTRA_MODULES.values() for m in mods})
    script = textwrap.dedent(f"""
        import sys
        for m in {blocked!r}:
            sys.modules[m] = None
        from magsphere import cli
        log, d = {str(log)!r}, {str(tmp_path)!r}
        assert cli.main(["fit", log, "--field-strength", "50", "-o", d + "/cal.json"]) == 0
        assert cli.main(["replay", log, "-o", d + "/out.csv", "--field-strength", "50"]) == 0
        assert cli.main(["export", d + "/cal.json", "--format", "ardupilot", "--raw-units",
                         "uT", "-o", d + "/cal.parm"]) == 0
        loaded = sorted(m for m in {blocked!r} if sys.modules.get(m) is not None)
        assert not loaded, loaded
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          cwd=tmp_path, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "COMPASS_OFS_X" in (tmp_path / "cal.parm").read_text()


# ----------------------------------------------------------------- provenance
def _utc(text: str) -> datetime:
    created = datetime.fromisoformat(text)
    assert created.utcoffset() is not None and created.utcoffset().total_seconds() == 0
    return created


def test_service_records_carry_created_and_version(tmp_path, cal):
    """Persisted and published records of one calibration say the same created time."""
    path = tmp_path / "v.calibration.json"
    save_calibration(str(path), cal)
    stored = json.loads(path.read_text())
    _utc(stored["created"])
    assert stored["software_version"] == magsphere.__version__
    published = json.loads(wire.calibration_to_json(
        cal, created=provenance.created_of(cal), software_version=magsphere.__version__))
    assert published["created"] == stored["created"]
    assert published["software_version"] == magsphere.__version__
    # a stored record keeps its own created and version through a warm start
    back = load_calibration(str(path))
    assert back.created == stored["created"]
    again = provenance.record_of(from_record(dict(stored, software_version="0.0.1")))
    assert again["created"] == stored["created"] and again["software_version"] == "0.0.1"
    # online/ has no clock: without a time passed in, created stays empty
    assert to_record(cal)["created"] is None and "software_version" not in to_record(cal)


def test_fit_records_carry_created_and_version(capsys, tmp_path):
    rng = np.random.default_rng(6)
    rec = sim.tumble(1500, rng, distortion=sim.Distortion.random(rng, 50.0))
    log = tmp_path / "log.csv"
    np.savetxt(log, np.column_stack([rec.t_s, rec.raw]), delimiter=",", header="t,mx,my,mz",
               comments="", fmt="%.17g")
    assert cli.main(["fit", str(log), "--field-strength", "50"]) == 0
    out = json.loads(capsys.readouterr().out)
    _utc(out["created"])
    assert out["software_version"] == magsphere.__version__
    still = tmp_path / "still.csv"
    still.write_text("t,mx,my,mz\n" + "".join(f"{i},1,2,3\n" for i in range(50)))
    assert cli.main(["fit", str(still)]) == 3
    out = json.loads(capsys.readouterr().out)
    assert out["state"] != "accepted" and out["software_version"] == magsphere.__version__
    _utc(out["created"])
