"""Readers (magsphere/readers; docs/readers.md): every format gives the record its CSV gives.

Each test writes (or takes) a log in a foreign format, writes the same samples as a
magsphere CSV in uT and FRD, runs ``magsphere fit`` on both and compares the records.
"""

from __future__ import annotations

import json
import pathlib
import struct
import subprocess
import sys

import numpy as np
import pytest
from magsphere.sim import Distortion, tumble

from magsphere.cli import main

ROOT = pathlib.Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
DATA = ROOT / "tests" / "data"
F = 50.0
#: Keys that say where a record came from (not what was fitted).
SOURCE_KEYS = ("created", "log_calibration", "raw_units", "input_units")


def fit(capsys, *argv) -> tuple[int, dict, str]:
    code = main(["fit", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, json.loads(out) if out.strip() else {}, err


def same_record(a: dict, b: dict, rtol: float = 1e-9, atol: float = 1e-9) -> None:
    a = {k: v for k, v in a.items() if k not in SOURCE_KEYS}
    b = {k: v for k, v in b.items() if k not in SOURCE_KEYS}
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], str | bool) or a[k] is None:
            assert a[k] == b[k], k
        elif isinstance(a[k], dict):
            same_record(a[k], b[k], rtol, atol)
        else:
            np.testing.assert_allclose(a[k], b[k], rtol=rtol, atol=atol, err_msg=k)


def write_csv(path, t, mag, accel=None, gyro=None) -> pathlib.Path:
    cols = ["t", "mx", "my", "mz"] + (["ax", "ay", "az"] if accel is not None else []) + (
        ["gx", "gy", "gz"] if gyro is not None else [])
    parts = [np.asarray(t)[:, None], mag] + [x for x in (accel, gyro) if x is not None]
    np.savetxt(path, np.hstack(parts), delimiter=",", header=",".join(cols), comments="",
               fmt="%.17g")
    return path


@pytest.fixture(scope="module")
def rec():
    rng = np.random.default_rng(1313)
    return tumble(1500, rng, field_strength=F, distortion=Distortion.random(rng, F),
                  noise_rel=0.004)


# ------------------------------------------------------------------ ROS 2
@pytest.mark.parametrize("ext", ["mcap", "db3"])
def test_ros2_bag_gives_the_csv_record(capsys, rec, tmp_path, ext):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    mf, imu_t = ts.types["sensor_msgs/msg/MagneticField"], ts.types["sensor_msgs/msg/Imu"]
    hdr, stamp = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    vec, quat = ts.types["geometry_msgs/msg/Vector3"], ts.types["geometry_msgs/msg/Quaternion"]
    t = 100.0 + np.arange(len(rec)) * 0.02
    gyro = np.random.default_rng(2).normal(0, 0.1, (len(rec), 3))
    raw, acc = np.asarray(rec.raw), np.asarray(rec.accel)

    def flu(v):  # FRD -> FLU (REP 103)
        return vec(x=float(v[0]), y=-float(v[1]), z=-float(v[2]))

    bag = tmp_path / "drive"
    plugin = StoragePlugin.MCAP if ext == "mcap" else StoragePlugin.SQLITE3
    with Writer(bag, version=9, storage_plugin=plugin) as w:
        c_mag = w.add_connection("/imu/mag", mf.__msgtype__, typestore=ts)
        c_imu = w.add_connection("/imu/data_raw", imu_t.__msgtype__, typestore=ts)
        for i, ti in enumerate(t):
            ns = int(round(ti * 1e9))
            h = hdr(stamp=stamp(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="imu")
            m = imu_t(header=h, orientation=quat(x=0.0, y=0.0, z=0.0, w=1.0),
                      orientation_covariance=np.zeros(9), angular_velocity=flu(gyro[i]),
                      angular_velocity_covariance=np.zeros(9),
                      linear_acceleration=flu(acc[i]), linear_acceleration_covariance=np.zeros(9))
            w.write(c_imu, ns - 1000, ts.serialize_cdr(m, imu_t.__msgtype__))
            f = mf(header=h, magnetic_field=flu(raw[i] * 1e-6),
                   magnetic_field_covariance=np.zeros(9))
            w.write(c_mag, ns, ts.serialize_cdr(f, mf.__msgtype__))
    mcap = bag / f"drive.{ext}"
    assert mcap.is_file()
    csv = write_csv(tmp_path / "drive.csv", np.round(t * 1e9) * 1e-9, raw, acc, gyro)
    code_a, a, err = fit(capsys, mcap, "--field-strength", F)
    assert code_a == 0, err
    code_b, b, _ = fit(capsys, csv, "--field-strength", F, "--units", "uT")
    assert code_a == code_b
    assert (a["input_units"], a["raw_units"], a["units"]) == ("T", "uT", "uT")
    same_record(a, b, rtol=1e-7, atol=1e-9)  # T -> uT rounding only
    # the topic is chosen by --topic; a missing one is refused with the topics there are
    code, _, err = fit(capsys, mcap, "--topic", "/nope")
    assert code == 2 and "/imu/mag" in err


# ------------------------------------------------------------------ CAN
def test_candump_log_gives_the_csv_record(capsys, rec, tmp_path):
    import can
    from magsphere.online.types import AccelSample, MagSample
    from magsphere.transport.can_io import CanCodec

    codec = CanCodec()
    raw = np.round(np.asarray(rec.raw) * 10) / 10  # the DBC's 0.1 resolution
    acc = np.round(np.asarray(rec.accel) * 1000) / 1000  # 0.001 m/s^2
    t = 1700000000.0 + np.arange(len(rec)) * 0.02
    log = tmp_path / "drive.log"
    with can.Logger(str(log)) as lg:
        for i, ti in enumerate(t):
            a = codec.encode_sample(AccelSample(float(ti) - 0.001, i % 256, tuple(acc[i])))
            a.timestamp = float(ti) - 0.001
            lg.on_message_received(a)
            m = codec.encode_sample(MagSample(float(ti), i % 256, tuple(raw[i])))
            m.timestamp = float(ti)
            lg.on_message_received(m)
    csv = write_csv(tmp_path / "drive.csv", t, raw, acc)
    code_a, a, err = fit(capsys, log, "--field-strength", F)
    assert code_a == 0, err
    code_b, b, _ = fit(capsys, csv, "--field-strength", F)
    assert code_a == code_b
    same_record(a, b, rtol=1e-6, atol=1e-6)  # the frames' integer scaling round trip
    # replay gives the same rows too
    outs = []
    for src in (log, csv):
        out = tmp_path / f"{src.suffix[1:]}.replay.csv"
        assert main(["replay", str(src), "-o", str(out), "--field-strength", str(F)]) == 0
        outs.append(np.genfromtxt(out, delimiter=",", names=True, dtype=None, encoding="utf-8"))
    capsys.readouterr()
    x, y = outs
    assert x.shape == y.shape == (len(rec),)
    assert (x["state"] == y["state"]).all()
    np.testing.assert_array_equal(x["t"], y["t"])
    np.testing.assert_allclose(x["heading_deg"], y["heading_deg"], atol=1e-6, equal_nan=True)


def test_ros2_bag_corrupt_message_is_counted_and_skipped(capsys, rec, tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    mf = ts.types["sensor_msgs/msg/MagneticField"]
    hdr, stamp = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    vec = ts.types["geometry_msgs/msg/Vector3"]
    raw = np.asarray(rec.raw)
    bag = tmp_path / "drive"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/imu/mag", mf.__msgtype__, typestore=ts)
        for i in range(len(raw)):
            ns = 10**9 + i * 20_000_000
            if i in (100, 700):  # two messages whose CDR is garbage
                w.write(c, ns, b"\x00\x01\x00\x00\xff")
                continue
            h = hdr(stamp=stamp(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="imu")
            v = raw[i] * 1e-6
            f = mf(header=h, magnetic_field=vec(x=v[0], y=-v[1], z=-v[2]),
                   magnetic_field_covariance=np.zeros(9))
            w.write(c, ns, ts.serialize_cdr(f, mf.__msgtype__))
    code, record, err = fit(capsys, bag / "drive.mcap", "--field-strength", F)
    assert code == 0, err
    assert "Traceback" not in err and "bad_message" in err
    assert record["quality"]["samples"] <= len(raw) - 2


# ------------------------------------------------------------------ ArduPilot
def _df_fmt(type_id: int, name: str, fmt: str, cols: str, length: int) -> bytes:
    return b"\xa3\x95\x80" + struct.pack("<BB4s16s64s", type_id, length, name.encode(),
                                         fmt.encode(), cols.encode())


def write_dataflash(path, t, logged, ofs, mot, accel, gyro, params) -> None:
    """A DataFlash log as ArduPilot writes one: FMT, PARM, IMU and MAG records."""
    out = bytearray(_df_fmt(128, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns", 89))
    out += _df_fmt(64, "PARM", "QNf", "TimeUS,Name,Value", 31)
    out += _df_fmt(65, "MAG", "QBhhhhhhhhhBI",
                   "TimeUS,I,MagX,MagY,MagZ,OfsX,OfsY,OfsZ,MOX,MOY,MOZ,Health,S", 35)
    out += _df_fmt(66, "IMU", "QBffffff", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ", 36)
    for name, value in params.items():
        out += b"\xa3\x95\x40" + struct.pack("<Q16sf", 0, name.encode(), value)
    for i, ti in enumerate(t):
        us = int(round(ti * 1e6))
        out += b"\xa3\x95\x42" + struct.pack("<QB6f", us - 500, 0, *gyro[i], *accel[i])
        for inst in (0, 1):  # a second compass, which --instance 0 must not take
            m = logged[i] if inst == 0 else logged[i] * 0.5
            out += b"\xa3\x95\x41" + struct.pack("<QB9hBI", us, inst, *np.round(m).astype(int),
                                                 *ofs, *mot[i], 1, us % 2**32)
    pathlib.Path(path).write_bytes(bytes(out))


def _plain_dataflash(path, rec, params=None) -> None:
    n = len(rec)
    write_dataflash(path, 10.0 + np.arange(n) * 0.02, np.asarray(rec.raw) * 10.0,
                    np.zeros(3, dtype=int), np.zeros((n, 3), dtype=int),
                    np.asarray(rec.accel), np.zeros((n, 3)), params or {})


def test_ardupilot_corrupt_fmt_records_end_in_a_note_not_a_hang(rec, tmp_path):
    """An FMT of length 0 (a reader that never advances) and one whose length does
    not match its layout are refused; the records before them still give the fit."""
    log = tmp_path / "corrupt.bin"
    _plain_dataflash(log, rec)
    tail = (_df_fmt(202, "BAD", "Q", "TimeUS", 0) + b"\xa3\x95\xca" + bytes(40)
            + _df_fmt(203, "BAD2", "Q", "TimeUS", 5) + b"\xa3\x95\xcb" + bytes(8))
    log.write_bytes(log.read_bytes() + tail)
    r = subprocess.run([sys.executable, "-m", "magsphere", "fit", str(log),
                        "--field-strength", "50"], capture_output=True, text=True, timeout=120)
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode == 0, r.stderr
    assert "FMT record for type 202 refused" in r.stderr
    assert "FMT record for type 203 refused" in r.stderr


def test_ardupilot_singular_logged_correction_is_one_line(capsys, rec, tmp_path):
    log = tmp_path / "singular.bin"
    _plain_dataflash(log, rec, {"COMPASS_DIA_X": 1.0, "COMPASS_DIA_Y": 1.0,
                                "COMPASS_DIA_Z": 1.0, "COMPASS_ODI_X": 1.0,
                                "COMPASS_ODI_Y": 1.0, "COMPASS_ODI_Z": 1.0})
    assert main(["fit", str(log)]) == 2
    err = capsys.readouterr().err
    assert "singular matrix" in err and "Traceback" not in err


def test_ardupilot_bin_undoes_arducopter_correction_and_gives_the_csv_record(capsys, rec,
                                                                               tmp_path):
    n = len(rec)
    raw_mg = np.asarray(rec.raw) * 10.0  # uT -> mG
    acc, gyro = np.asarray(rec.accel), np.random.default_rng(3).normal(0, 0.1, (n, 3))
    ofs = np.array([-120, 45, 210])
    mot = np.zeros((n, 3), dtype=int)
    mot[n // 2:] = [15, -8, 4]  # motor compensation switched on half way
    # as PARM stores them: float32
    dia = np.array([1.04, 0.97, 1.01], dtype=np.float32).astype(float)
    odi = np.array([0.02, -0.01, 0.015], dtype=np.float32).astype(float)
    scale = float(np.float32(1.02))
    d = np.array([[dia[0], odi[0], odi[1]], [odi[0], dia[1], odi[2]], [odi[1], odi[2], dia[2]]])
    # AP_Compass_Backend::correct_field: mag += offsets; mag *= scale; mag = D mag; mag += mot
    logged = (scale * (raw_mg + ofs)) @ d.T + mot
    params = {"COMPASS_DIA_X": dia[0], "COMPASS_DIA_Y": dia[1], "COMPASS_DIA_Z": dia[2],
              "COMPASS_ODI_X": odi[0], "COMPASS_ODI_Y": odi[1], "COMPASS_ODI_Z": odi[2],
              "COMPASS_SCALE": scale, "COMPASS_OFS_X": -120.0, "COMPASS_OFS2_X": 7.0}
    t = 10.0 + np.arange(n) * 0.02
    log = tmp_path / "flight.bin"
    write_dataflash(log, t, logged, ofs, mot, acc, gyro, params)

    from magsphere.readers import ReadOptions, open_log

    st, chunks = open_log(str(log), ReadOptions())
    got = list(chunks)
    rd = np.concatenate([c.raw for c in got])
    assert rd.shape == (n, 3)
    # the logged field is integer mG: the raw comes back to within that rounding (in uT)
    np.testing.assert_allclose(rd, np.asarray(rec.raw), atol=0.06)
    np.testing.assert_allclose(np.concatenate([c.accel for c in got]), acc, rtol=1e-6)
    np.testing.assert_allclose(np.concatenate([c.gyro for c in got]), gyro, rtol=1e-6)
    assert st.log_calibration["parameters"]["COMPASS_SCALE"] == pytest.approx(scale)
    assert "COMPASS_OFS2_X" not in st.log_calibration["parameters"]  # instance 1's

    # the same samples as a CSV: ArduPilot's correction undone by its formula, here
    undone = np.linalg.solve(d, (np.round(logged) - mot).T).T / scale - ofs
    csv = write_csv(tmp_path / "flight.csv", t, undone * 0.1, acc, gyro)
    code_a, a, err = fit(capsys, log, "--field-strength", F)
    assert code_a == 0, err
    code_b, b, _ = fit(capsys, csv, "--field-strength", F, "--units", "uT")
    same_record(a, b, rtol=1e-7, atol=1e-9)
    assert a["log_calibration"]["source"] == "ardupilot"
    assert a["input_units"] == "mG"
    # the fit of the raw is the true distortion, not ArduPilot's corrected field
    np.testing.assert_allclose(a["offset"], rec.distortion.offset, atol=0.3)
    # compass instance 1 is a different sensor
    code, c, _ = fit(capsys, log, "--instance", "1", "--field-strength", F)
    assert not np.allclose(c.get("offset", [0, 0, 0]), a["offset"], atol=1.0)


def _pymavlink_reference(log, inst):
    """The log read with pymavlink's own DFReader_binary, ArduPilot's correction
    undone here from its formula (AP_Compass_Backend::correct_field:
    logged = D (s (raw + ofs)) + mot), each field sample paired with the latest
    IMU (instance 0) sample not newer and at most 0.2 s older."""
    from pymavlink import DFReader

    r = DFReader.DFReader_binary(str(log))
    params, imu, rows = {}, None, []
    mag_type = "MAG" if inst == 0 else f"MAG{inst + 1}"
    sfx = "" if inst == 0 else str(inst + 1)
    while (m := r.recv_msg()) is not None:
        kind = m.get_type()
        if kind == "PARM":
            params[m.Name] = m.Value
        elif kind == "IMU":
            imu = (m.TimeUS * 1e-6, [m.AccX, m.AccY, m.AccZ], [m.GyrX, m.GyrY, m.GyrZ])
        elif kind == mag_type:
            t = m.TimeUS * 1e-6
            d = np.array([[params[f"COMPASS_DIA{sfx}_X"], params[f"COMPASS_ODI{sfx}_X"],
                           params[f"COMPASS_ODI{sfx}_Y"]],
                          [params[f"COMPASS_ODI{sfx}_X"], params[f"COMPASS_DIA{sfx}_Y"],
                           params[f"COMPASS_ODI{sfx}_Z"]],
                          [params[f"COMPASS_ODI{sfx}_Y"], params[f"COMPASS_ODI{sfx}_Z"],
                           params[f"COMPASS_DIA{sfx}_Z"]]])
            s = params.get(f"COMPASS_SCALE{sfx}", 0.0) or 1.0
            logged = np.array([m.MagX, m.MagY, m.MagZ], float)
            mot = np.array([m.MOfsX, m.MOfsY, m.MOfsZ], float)
            raw = np.linalg.solve(d, logged - mot) / s - np.array([m.OfsX, m.OfsY, m.OfsZ])
            paired = imu is not None and imu[0] <= t and t - imu[0] <= 0.2
            nan3 = [np.nan] * 3
            rows.append([t, *raw, *(imu[1] if paired else nan3), *(imu[2] if paired else nan3)])
    return np.array(rows), params


@pytest.mark.parametrize("inst", [0, 1, 2])
def test_ardupilot_bin_from_pymavlink_gives_the_csv_record(capsys, tmp_path, inst):
    """pymavlink's own test log (ArduPlane 3.8, three compasses as MAG, MAG2, MAG3,
    the pre-3.6 layout with MOfsX..Z): our reader recovers the raw field pymavlink's
    reader and ArduPilot's formula give, and fit gives the record of that CSV."""
    from magsphere.readers import ReadOptions, open_log

    log = DATA / "pymavlink_test.BIN"
    ref, params = _pymavlink_reference(log, inst)
    assert len(ref) == 8
    sfx = "" if inst == 0 else str(inst + 1)
    assert params[f"COMPASS_DIA{sfx}_X"] != 1.0 or inst > 0  # instance 0 has a real D
    st, chunks = open_log(str(log), ReadOptions(instance=inst))
    got = list(chunks)
    np.testing.assert_allclose(np.concatenate([c.t_s for c in got]), ref[:, 0], rtol=0,
                               atol=1e-9)
    np.testing.assert_allclose(np.concatenate([c.raw for c in got]), ref[:, 1:4] * 0.1,
                               rtol=1e-12, atol=1e-9)  # mG -> uT
    np.testing.assert_allclose(np.concatenate([c.accel for c in got]), ref[:, 4:7], rtol=1e-6)
    assert st.log_calibration["parameters"][f"COMPASS_OFS{sfx}_X"] == pytest.approx(
        params[f"COMPASS_OFS{sfx}_X"])
    csv = write_csv(tmp_path / "ref.csv", ref[:, 0], ref[:, 1:4] * 0.1, ref[:, 4:7],
                    ref[:, 7:10])
    code_a, a, err = fit(capsys, log, "--instance", inst)
    code_b, b, _ = fit(capsys, csv, "--units", "uT")
    assert code_a == code_b, err
    same_record(a, b, rtol=1e-7, atol=1e-9)
    assert a["log_calibration"]["source"] == "ardupilot" and a["input_units"] == "mG"


def test_ardupilot_pre36_motor_compensation_is_undone(capsys, rec, tmp_path):
    """Logs before ArduPilot 3.6 name the motor compensation MOfsX..Z (not MOX..Z)."""
    n = len(rec)
    raw_mg = np.asarray(rec.raw) * 10.0
    mot = np.zeros((n, 3), dtype=int)
    mot[n // 3:] = [40, -25, 12]
    logged = raw_mg + mot  # no offsets or matrix in force: logged = raw + mot
    out = bytearray(_df_fmt(128, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns", 89))
    out += _df_fmt(65, "MAG", "QhhhhhhhhhBI",
                   "TimeUS,MagX,MagY,MagZ,OfsX,OfsY,OfsZ,MOfsX,MOfsY,MOfsZ,Health,S", 34)
    for i in range(n):
        us = 10_000_000 + i * 20_000
        out += b"\xa3\x95\x41" + struct.pack("<Q9hBI", us, *np.round(logged[i]).astype(int),
                                               0, 0, 0, *mot[i], 1, us)
    log = tmp_path / "old.bin"
    log.write_bytes(bytes(out))
    from magsphere.readers import ReadOptions, open_log

    _, chunks = open_log(str(log), ReadOptions())
    rd = np.concatenate([c.raw for c in chunks])
    np.testing.assert_allclose(rd, np.asarray(rec.raw), atol=0.06)


# ------------------------------------------------------------------ PX4
def test_px4_ulg_from_pyulog_gives_the_csv_record(capsys, tmp_path):
    from pyulog import ULog

    log = DATA / "px4_sample_log_small.ulg"
    code_a, a, err = fit(capsys, log)
    assert code_a in (0, 3), err
    assert a["log_calibration"]["source"] == "px4"
    assert a["log_calibration"]["parameters"]["CAL_MAG1_XOFF"] == pytest.approx(0.028978, 1e-4)
    # the same samples, read here with pyulog and PX4's correction undone by its formula
    u = ULog(str(log))
    p = u.initial_parameters
    vm = u.get_dataset("vehicle_magnetometer").data
    t = vm["timestamp"] * 1e-6  # this log has no timestamp_sample
    m = np.column_stack([vm[f"magnetometer_ga[{i}]"] for i in range(3)]).astype(float)
    s = np.diag([p["CAL_MAG1_XSCALE"], p["CAL_MAG1_YSCALE"], p["CAL_MAG1_ZSCALE"]])
    off = np.array([p["CAL_MAG1_XOFF"], p["CAL_MAG1_YOFF"], p["CAL_MAG1_ZOFF"]])
    raw_g = np.linalg.solve(s, m.T).T + off  # Magnetometer::Correct: S (raw - off)
    sc = u.get_dataset("sensor_combined").data
    ta = (sc["timestamp"].astype(np.int64) + sc["accelerometer_timestamp_relative"]) * 1e-6
    acc = np.column_stack([sc[f"accelerometer_m_s2[{i}]"] for i in range(3)]).astype(float)
    gyr = np.column_stack([sc[f"gyro_rad[{i}]"] for i in range(3)]).astype(float)
    k = np.searchsorted(ta, t, side="right") - 1
    ok = k >= 0  # the first field sample comes before any IMU sample: skipped by both
    assert (t[ok] - ta[k[ok]] <= 0.2).all() and (~ok).sum() == 1
    csv = write_csv(tmp_path / "px4.csv", t, raw_g * 100.0,
                    np.where(ok[:, None], acc[k], np.nan), np.where(ok[:, None], gyr[k], np.nan))
    code_b, b, _ = fit(capsys, csv, "--units", "uT")
    assert code_a == code_b
    same_record(a, b, rtol=1e-7, atol=1e-9)


# ------------------------------------------------------------------ units, extras
@pytest.mark.parametrize("rel", ["iphone_simorxb/mag_uncal.csv", "ximu_fusion_example/mag.csv"])
def test_accel_in_g_is_detected_and_gives_an_alignment(capsys, rel):
    path = SHARED / rel
    if not path.is_file():
        pytest.skip(f"{path} not available")
    code, r, err = fit(capsys, path)
    assert code == 0, err
    assert "alignment" in r
    assert "accelerometer in g" in err
    # forced to m/s^2 the same file has no usable gravity: no alignment
    code, r2, _ = fit(capsys, path, "--accel-units", "m/s2")
    assert "alignment" not in r2


def test_unusable_accelerometer_is_said(capsys, rec, tmp_path):
    csv = write_csv(tmp_path / "a.csv", np.arange(len(rec)) * 0.02, np.asarray(rec.raw),
                    np.asarray(rec.accel) * 1000.0)  # mm/s^2: neither g nor m/s^2
    code, r, err = fit(capsys, csv, "--field-strength", F)
    assert "accelerometer not used" in err and "9.8" in err and "--accel-units" in err
    assert "alignment" not in r


def test_mount_maps_sensor_axes_to_body(capsys, rec, tmp_path):
    # the sensor is mounted upside down (x,-y,-z): its CSV holds the axes flipped
    flip = np.diag([1.0, -1.0, -1.0])
    t = np.arange(len(rec)) * 0.02
    body = write_csv(tmp_path / "body.csv", t, np.asarray(rec.raw), np.asarray(rec.accel))
    sensor = write_csv(tmp_path / "sensor.csv", t, np.asarray(rec.raw) @ flip,
                       np.asarray(rec.accel) @ flip)
    _, a, _ = fit(capsys, body, "--field-strength", F)
    _, b, _ = fit(capsys, sensor, "--field-strength", F, "--mount", "x,-y,-z")
    same_record(a, b)
    _, c, _ = fit(capsys, sensor, "--field-strength", F)
    assert not np.allclose(c["offset"], a["offset"])
    code, _, err = fit(capsys, sensor, "--mount", "x,y,-z")
    assert code == 2 and "not a rotation" in err


def test_missing_library_gives_one_line_naming_the_extra(tmp_path):
    log = tmp_path / "x.bin"
    log.write_bytes(b"\xa3\x95")
    code = ("import sys; sys.modules['pymavlink'] = None\n"
            "from magsphere.cli import main\nsys.exit(main(['fit', sys.argv[1]]))")
    p = subprocess.run([sys.executable, "-c", code, str(log)], capture_output=True, text=True,
                       check=False)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert "'logs' extra" in lines[0] and "pip install 'magsphere[logs]'" in lines[0]


def test_format_flag_overrides_the_extension(capsys, rec, tmp_path):
    p = write_csv(tmp_path / "drive.dat.bin", np.arange(len(rec)) * 0.02, np.asarray(rec.raw))
    code, _, err = fit(capsys, p, "--format", "csv", "--field-strength", F)
    assert code == 0, err
    code, _, err = fit(capsys, p, "--format", "nope")
    assert code == 2 and "unknown format" in err
    # options that mean nothing for a format are refused, not ignored
    code, _, err = fit(capsys, p, "--format", "csv", "--instance", "2")
    assert code == 2 and "--instance is for" in err
    code, _, err = fit(capsys, p, "--format", "csv", "--topic", "/imu/mag")
    assert code == 2 and "--topic is for" in err


def test_csv_columns_flag(capsys, rec, tmp_path):
    t = np.arange(len(rec)) * 0.02
    p = tmp_path / "other.csv"
    data = np.column_stack([t, np.asarray(rec.raw)])
    np.savetxt(p, data, delimiter=";", header="time;mag_x;mag_y;mag_z", comments="",
               fmt="%.17g")
    base = write_csv(tmp_path / "ours.csv", t, np.asarray(rec.raw))
    _, a, _ = fit(capsys, base, "--field-strength", F)
    code, b, err = fit(capsys, p, "--field-strength", F, "--columns",
                       "t=time,mx=mag_x,my=mag_y,mz=mag_z")
    assert code == 0, err
    same_record(a, b)


def test_px4_imu_falls_back_to_sensor_accel_and_gyro():
    from types import SimpleNamespace as NS

    from magsphere.readers import px4

    ta = np.array([1_000_000, 1_010_000, 1_020_000])
    accel = NS(name="sensor_accel", multi_id=0,
               data={"timestamp_sample": ta, "timestamp": ta + 5, "x": np.array([0.1, 0.2, 0.3]),
                     "y": np.zeros(3), "z": np.full(3, -9.8)})
    tg = np.array([995_000, 1_015_000])
    gyro = NS(name="sensor_gyro", multi_id=0,
              data={"timestamp_sample": tg, "timestamp": tg, "x": np.array([1.0, 2.0]),
                    "y": np.zeros(2), "z": np.zeros(2)})
    t, a, g = px4._imu(NS(data_list=[accel, gyro]))
    np.testing.assert_allclose(t, [1.0, 1.01, 1.02])
    np.testing.assert_allclose(a[:, 0], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(g[:, 0], [1.0, 1.0, 2.0])  # the gyro held at each accel time
    assert px4._imu(NS(data_list=[])) is None


def test_binary_formats_count_times_stepping_back(capsys, rec, tmp_path):
    import can
    from magsphere.online.types import MagSample
    from magsphere.transport.can_io import CanCodec

    codec = CanCodec()
    t = 50.0 + np.arange(len(rec)) * 0.02
    t[700] = t[650]  # one frame stamped in the past (with its own field)
    log = tmp_path / "back.log"
    with can.Logger(str(log)) as lg:
        for i, ti in enumerate(t):
            m = codec.encode_sample(MagSample(float(ti), i % 256, tuple(rec.raw[i])))
            m.timestamp = float(ti)
            lg.on_message_received(m)
    code, _, err = fit(capsys, log, "--field-strength", F)
    assert "1 samples have a time before the previous sample's" in err
