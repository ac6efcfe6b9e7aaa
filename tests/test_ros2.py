"""The ROS 2 node (issue 14): rmw_zenoh's wire protocol, checked against an
implementation that is not ours (PyPI ``zenoh-ros2-sdk``: its own key expressions,
liveliness token builder, attachment codec and RIHS01 hashing of the upstream .msg
files in tests/data/ros2_msgs), and end to end across processes.

The process tests open Zenoh sessions on ports 17870-17879: run this file under
the shared lock (``flock /tmp/magsphere-net.lock``).
"""

from __future__ import annotations

import contextlib
import math
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from magsphere.online.config import ConfigError
from magsphere.transport import ros2
from magsphere.transport.ros2_node import Ros2Node
from magsphere.transport.zenoh_io import ZenohLink, ZenohSettings
from testkit import ROOT, child_env, wait_until

from magsphere import simulate
from magsphere.ros2_frontend import (
    EPHEMERAL_LISTEN,
    RMW_ZENOH_ROUTER,
    diagnostic_level,
    ros2_zenoh_settings,
)
from magsphere.service_config import apply_flags, config_from_document

sdk = pytest.importorskip("zenoh_ros2_sdk")
from zenoh_ros2_sdk import keyexpr as sdk_keyexpr  # noqa: E402
from zenoh_ros2_sdk.attachment import Attachment as SdkAttachment  # noqa: E402
from zenoh_ros2_sdk.entity import EndpointEntity, EntityKind, NodeEntity  # noqa: E402
from zenoh_ros2_sdk.message_registry import MessageRegistry  # noqa: E402
from zenoh_ros2_sdk.qos import QosProfile as SdkQos  # noqa: E402
from zenoh_ros2_sdk.qos import QosReliability  # noqa: E402
from zenoh_ros2_sdk.utils import (  # noqa: E402
    get_type_hash,
    load_dependencies_recursive,
    ros2_to_dds_type,
)

MSG_DIR = Path(__file__).parent / "data" / "ros2_msgs"
HOST = "127.0.0.1"
PORT_ROUTER = 17870
PORT_P2P = 17872
TYPES = (ros2.MAGNETIC_FIELD, ros2.IMU, ros2.DIAGNOSTIC_ARRAY)


def ep(port: int) -> str:
    return f"tcp/{HOST}:{port}"


def sdk_hash(ros_type: str) -> str:
    """zenoh-ros2-sdk's RIHS01 hash of the upstream .msg text (and its dependencies)."""
    reg = MessageRegistry(str(MSG_DIR))
    text = reg.get_msg_file_path(ros_type).read_text()
    return get_type_hash(ros_type, msg_definition=text,
                         dependencies=load_dependencies_recursive(ros_type, text, reg))


# ------------------------------------------------------------------ protocol
@pytest.mark.parametrize("ros_type", TYPES)
def test_type_hashes_are_the_distributions_own(ros_type):
    """Our table == rosbags' Jazzy/Kilted/Lyrical stores == the SDK's hash of the
    upstream .msg files (two independent computations of REP 2016)."""
    from rosbags.typesys import Stores, get_typestore

    ours = ros2.TYPE_HASHES[ros_type]
    assert re.fullmatch(r"RIHS01_[0-9a-f]{64}", ours)
    for store in (Stores.ROS2_JAZZY, Stores.ROS2_KILTED, Stores.ROS2_LYRICAL):
        assert get_typestore(store).hash_rihs01(ros_type) == ours, store
    assert sdk_hash(ros_type) == ours


def test_keys_and_tokens_are_built_as_the_sdk_builds_them():
    qos = ros2.qos_from_names("best_effort", 5)
    node = ros2.NodeInfo(0, "f5b0063eca72ed333a233c039f388b47", 0,
                         ros2.normalize_namespace(""), "magsphere")
    sdk_node = NodeEntity(domain_id=0, session_id=node.zid, node_id=0, node_name="magsphere",
                          namespace="/")
    assert node.token() == sdk_keyexpr.node_liveliness_keyexpr(sdk_node)
    assert node.token() == "@ros2_lv/0/f5b0063eca72ed333a233c039f388b47/0/0/NN/%/%/magsphere"
    for kind, sdk_kind in ((ros2.EntityKind.PUBLISHER, EntityKind.PUBLISHER),
                           (ros2.EntityKind.SUBSCRIPTION, EntityKind.SUBSCRIPTION)):
        e = ros2.Endpoint(node, 3, kind, "/imu/mag", ros2.MAGNETIC_FIELD, qos)
        want = sdk_keyexpr.endpoint_liveliness_keyexpr(EndpointEntity(
            node=sdk_node, entity_id=3, kind=sdk_kind, name="/imu/mag",
            dds_type_name=ros2_to_dds_type(ros2.MAGNETIC_FIELD),
            type_hash=sdk_hash(ros2.MAGNETIC_FIELD),
            qos=SdkQos(reliability=QosReliability.BEST_EFFORT, history_depth=5).encode()))
        assert e.token() == want
    assert ros2.topic_key(7, "/robot1/imu/mag", ros2.MAGNETIC_FIELD) == sdk_keyexpr.topic_keyexpr(
        7, "/robot1/imu/mag", ros2_to_dds_type(ros2.MAGNETIC_FIELD), sdk_hash(ros2.MAGNETIC_FIELD))


def test_qos_token_form():
    """rmw_zenoh leaves the fields equal to its defaults empty (reliable, volatile,
    keep last 42); the SDK's decoder reads ours back."""
    assert ros2.QosProfile().encode() == "::,:,:,:,,"
    assert ros2.qos_from_names("best_effort", 5).encode() == "2::,5:,:,:,,"
    assert ros2.qos_from_names("reliable", 10).encode() == "::,10:,:,:,,"
    back = SdkQos.decode(ros2.qos_from_names("best_effort", 5).encode())
    assert (back.reliability, back.history_depth) == (QosReliability.BEST_EFFORT, 5)
    for q in (ros2.QosProfile(), ros2.qos_from_names("best_effort", 5)):
        assert ros2.QosProfile.decode(q.encode()) == q
    with pytest.raises(ros2.Ros2Error):
        ros2.QosProfile.decode("2:1")


def test_attachment_is_the_sdks_layout_both_ways():
    gid = bytes(range(16))
    ours = ros2.Attachment(17, 1_700_000_000_123_456_789, gid).encode()
    assert len(ours) == 33  # int64, int64, LEB128 length 16, 16 bytes
    got = SdkAttachment.from_bytes(ours)
    assert (got.sequence_id, got.timestamp_ns, got.gid) == (17, 1_700_000_000_123_456_789, gid)
    theirs = SdkAttachment(sequence_id=5, timestamp_ns=42, gid=gid).to_bytes()
    assert ros2.Attachment.decode(theirs) == ros2.Attachment(5, 42, gid)


@pytest.mark.parametrize("data, reason", [
    (None, ros2.DropReason.NO_ATTACHMENT), (b"", ros2.DropReason.NO_ATTACHMENT),
    (b"\x01\x02\x03", ros2.DropReason.BAD_ATTACHMENT),
    (SdkAttachment(1, 2, bytes(24)).to_bytes(), ros2.DropReason.BAD_ATTACHMENT),  # Humble GID
])
def test_attachment_faults_have_their_reason(data, reason):
    with pytest.raises(ros2.Ros2Error) as exc:
        ros2.Attachment.decode(data)
    assert exc.value.reason is reason


def test_gid_is_the_xxh3_of_the_token_low_half_first():
    import xxhash

    tok = "@ros2_lv/0/abc/0/1/MP/%/%/n/%t/x::msg::dds_::T_/RIHS01_00/::,:,:,:,,"
    h = xxhash.xxh3_128(tok.encode())
    assert ros2.gid_of(tok) == h.digest()[8:][::-1] + h.digest()[:8][::-1]


def test_cdr_round_trip_and_malformed_payloads():
    m = ros2.MagneticFieldMsg(1_700_000_000.25, "imu_link", (2e-5, -1e-6, 4.5e-5),
                              tuple(float(i) for i in range(9)))
    b = ros2.encode_magnetic_field(m)
    assert b[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation header
    back = ros2.decode_magnetic_field(b)
    assert back.frame_id == m.frame_id and back.field_t == m.field_t
    assert back.covariance == m.covariance and abs(back.stamp_s - m.stamp_s) < 1e-6
    for bad in (b[:20], b"\x00\x01\x00\x00" + b"\xff" * 8, b""):
        with pytest.raises(ros2.Ros2Error) as exc:
            ros2.decode_magnetic_field(bad)
        assert exc.value.reason is ros2.DropReason.BAD_CDR


# ------------------------------------------------------------------ frames
def test_body_vectors_flu_to_frd():
    # REP 103/145: level at rest a ROS IMU reads +9.81 up (FLU); ours reads -9.81 (FRD, down)
    assert ros2.frd_from_flu((0.0, 0.0, 9.81)) == (0.0, 0.0, -9.81)
    # a point to the left (FLU +y) is FRD -y; forward stays forward
    assert ros2.frd_from_flu((1.0, 2.0, 3.0)) == (1.0, -2.0, -3.0)
    rng = np.random.default_rng(0)
    v = rng.normal(size=3)
    assert np.allclose(ros2.flu_from_frd(ros2.frd_from_flu(v)), v)
    c = np.array([[1.0, 0.1, 0.2], [0.1, 2.0, 0.3], [0.2, 0.3, 3.0]])
    r = ros2.covariance_flu_from_frd(c)
    assert np.allclose(r, [[1.0, -0.1, -0.2], [-0.1, 2.0, 0.3], [-0.2, 0.3, 3.0]])


@pytest.mark.parametrize("heading, yaw_deg", [(0.0, 90.0), (90.0, 0.0), (180.0, -90.0),
                                              (270.0, 180.0), (45.0, 45.0), (300.0, 150.0)])
def test_heading_to_enu_yaw(heading, yaw_deg):
    """North (0) faces ENU +y (yaw 90); east (90) faces ENU +x (yaw 0)."""
    yaw = ros2.yaw_enu_from_heading(heading)
    assert math.isclose(math.degrees(yaw), yaw_deg, abs_tol=1e-9) or (
        yaw_deg == 180.0 and math.isclose(abs(math.degrees(yaw)), 180.0))
    q = ros2.quaternion_from_yaw(yaw)
    assert math.isclose(ros2.heading_from_yaw_enu(ros2.yaw_from_quaternion(q)) % 360.0,
                        heading, abs_tol=1e-9)
    # the quaternion turns body forward (x) onto the heading's ENU direction
    from scipy.spatial.transform import Rotation

    fwd = Rotation.from_quat(q).apply([1.0, 0.0, 0.0])
    h = math.radians(heading)
    assert np.allclose(fwd, [math.sin(h), math.cos(h), 0.0], atol=1e-12)


# ------------------------------------------------------------------ config
def test_ros2_config_section_and_flag():
    cfg = config_from_document({"ros2": {"namespace": "robot1", "domain_id": 7}})
    assert not cfg.ros2.enabled
    assert cfg.ros2.topic("mag_topic") == "/robot1/imu/mag"
    assert cfg.ros2.topic("diagnostics_topic") == "/diagnostics"
    assert apply_flags(cfg, ros2=True).ros2.enabled
    for bad in ({"domain_id": 300}, {"namespace": "a//b"}, {"node_name": "9x"},
                {"mag_topic": "imu/mag/"}, {"input_reliability": "sometimes"},
                {"output_depth": 0}):
        with pytest.raises(ConfigError, match="ros2"):
            config_from_document({"ros2": bad})


def test_session_follows_rmw_zenoh_default_topology():
    s = ros2_zenoh_settings(config_from_document({}))
    assert (s.mode, s.listen, s.connect, s.gossip) == (
        "peer", (EPHEMERAL_LISTEN,), (RMW_ZENOH_ROUTER,), True)
    s = ros2_zenoh_settings(config_from_document({"zenoh": {"connect": [ep(PORT_ROUTER)]}}))
    assert (s.listen, s.connect) == ((EPHEMERAL_LISTEN,), (ep(PORT_ROUTER),))
    s = ros2_zenoh_settings(config_from_document({"zenoh": {"listen": [ep(PORT_P2P)]}}))
    assert (s.listen, s.connect) == ((ep(PORT_P2P),), ())


def test_diagnostic_levels():
    assert [diagnostic_level(s) for s in ("accepted", "collecting", "converging", "rejected",
                                          None)] == [0, 1, 1, 2, 3]


# ------------------------------------------------------------------ processes
@contextlib.contextmanager
def child(tmp: Path, name: str, args: list[str], ready: str | None):
    log = tmp / f"{name}.log"
    with open(log, "wb") as fh:
        proc = subprocess.Popen([sys.executable, "-m", *args], cwd=ROOT, env=child_env(),
                                stdout=fh, stderr=subprocess.STDOUT)
    try:
        if ready is not None:
            ok = wait_until(lambda: ready in log.read_text(errors="replace")
                            or proc.poll() is not None, 30.0, 0.02)
            assert ok and proc.poll() is None, f"{name}: no {ready!r}:\n{log.read_text()}"
        yield proc, log
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)


def _sdk_session_env(monkeypatch) -> None:
    """The SDK's session as rmw_zenoh's default (peer, gossip on), but loopback only:
    multicast off, listening on 127.0.0.1 only."""
    monkeypatch.setenv("ZENOH_CONFIG_OVERRIDE",
                       'scouting/multicast/enabled=false;listen/endpoints=["tcp/127.0.0.1:0"];'
                       "scouting/delay=20")


def test_router_topology_simulator_in_heading_out_decoded_by_the_sdk(tmp_path, monkeypatch):
    """rmw_zenoh's default topology: a router, the service and the simulator as peers
    connecting to it. The SDK (not ours: its own keys from its own hash of the
    upstream .msg files) decodes the compensated field and the heading; heading error
    after convergence <= 1 deg RMS; attachments and liveliness tokens as documented."""
    from zenoh_ros2_sdk import ROS2Subscriber, message_registry
    from zenoh_ros2_sdk.session import ZenohSession

    from benchmarks.ros2 import router

    # the SDK reads the upstream .msg files (it would clone them from GitHub otherwise)
    monkeypatch.setattr(message_registry, "_registry", MessageRegistry(str(MSG_DIR)))
    _sdk_session_env(monkeypatch)
    n, rate = 2500, 50.0
    drive = simulate.make_drive("figure8+level", n, 1, rate, 0.005, 0.0)
    truth = np.asarray(drive.rec.yaw_deg)
    with router(tmp_path, PORT_ROUTER), child(tmp_path, "service", [
            "magsphere", "run", "--ros2", "--connect", ep(PORT_ROUTER), "--state-dir",
            str(tmp_path / "state"), "--field-strength", "50"], "magsphere running"):
        fields, heads, atts = [], [], []
        lock = threading.Lock()
        ZenohSession._instance = None
        subs = []
        try:
            subs.append(ROS2Subscriber("/imu/mag_calibrated", ros2.MAGNETIC_FIELD,
                                       lambda m: fields.append(m), router_port=PORT_ROUTER,
                                       type_hash=sdk_hash(ros2.MAGNETIC_FIELD)))
            subs.append(ROS2Subscriber("/imu/heading", ros2.IMU, lambda m: heads.append(m),
                                       router_port=PORT_ROUTER, type_hash=sdk_hash(ros2.IMU)))
            sess = ZenohSession.get_instance()
            heading_key = f"0/imu/heading/{ros2_to_dds_type(ros2.IMU)}/{sdk_hash(ros2.IMU)}"

            def on_raw(sample):
                a = sample.attachment
                with lock:
                    atts.append(None if a is None else a.to_bytes())

            subs.append(sess.session.declare_subscriber(heading_key, on_raw))
            time.sleep(1.0)
            tokens = sorted(str(r.ok.key_expr) for r in
                            sess.session.liveliness().get("@ros2_lv/0/**", timeout=3.0)
                            if r.ok is not None)
            with child(tmp_path, "simulate", [
                    "magsphere", "simulate", "--ros2", "--connect", ep(PORT_ROUTER),
                    "--samples", str(n), "--speed", "5", "--max-angle-deg", "0"], None) as (
                    sim, sim_log):
                assert sim.wait(timeout=120) == 0, sim_log.read_text()
            wait_until(lambda: len(heads) > 0.8 * n, 5.0, 0.05)
        finally:
            for s in subs:
                with contextlib.suppress(Exception):
                    s.close() if hasattr(s, "close") else s.undeclare()
            with contextlib.suppress(Exception):
                ZenohSession.get_instance().session.close()
            ZenohSession._instance = None

    # liveliness: the node and each of its endpoints, in the documented form
    ours = [t for t in tokens if t.endswith("/%/%/magsphere") or "/%/%/magsphere/" in t]
    node = [t for t in ours if "/NN/" in t]
    assert len(node) == 1 and re.fullmatch(r"@ros2_lv/0/[0-9a-f]+/0/0/NN/%/%/magsphere", node[0])
    zid = node[0].split("/")[2]
    want = {("MS", "%imu%mag", ros2.MAGNETIC_FIELD, "2::,5:,:,:,,"),
            ("MS", "%imu%data_raw", ros2.IMU, "2::,5:,:,:,,"),
            ("MP", "%imu%mag_calibrated", ros2.MAGNETIC_FIELD, "::,10:,:,:,,"),
            ("MP", "%imu%heading", ros2.IMU, "::,10:,:,:,,"),
            ("MP", "%diagnostics", ros2.DIAGNOSTIC_ARRAY, "::,10:,:,:,,")}
    got = set()
    for t in ours:
        p = t.split("/")
        if p[5] == "NN":
            continue
        assert p[:4] == ["@ros2_lv", "0", zid, "0"] and p[6:9] == ["%", "%", "magsphere"], t
        ros_type = next(k for k in TYPES if ros2_to_dds_type(k) == p[10])
        assert p[11] == sdk_hash(ros_type)
        SdkQos.decode(p[12])  # parses
        got.add((p[5], p[9], ros_type, p[12]))
    assert got == want

    # attachments: (seq, source time, GID) on every message; seq counts up from 1
    assert atts and all(a is not None for a in atts)
    parsed = [SdkAttachment.from_bytes(a) for a in atts]
    seqs = [a.sequence_id for a in parsed]
    assert seqs[0] >= 1 and seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert all(len(a.gid) == 16 for a in parsed) and len({a.gid for a in parsed}) == 1
    assert all(abs(a.timestamp_ns / 1e9 - time.time()) < 600 for a in parsed)

    # the heading, decoded by the SDK: error against the truth after convergence
    assert len(heads) > 0.8 * n, f"{len(heads)} headings of {n}"
    err = np.full(n, np.nan)
    for m in heads:
        i = int(round((m.header.stamp.sec + m.header.stamp.nanosec * 1e-9
                       - simulate.ROS2_EPOCH_S) * rate))
        q = m.orientation
        hdg = ros2.heading_from_yaw_enu(math.atan2(2 * (q.w * q.z + q.x * q.y),
                                                   1 - 2 * (q.y**2 + q.z**2)))
        err[i] = (hdg - truth[i] + 180.0) % 360.0 - 180.0
        assert m.angular_velocity_covariance[0] == -1.0
        assert m.linear_acceleration_covariance[0] == -1.0
        assert m.orientation_covariance[8] > 0.0
    tail = err[-1000:]
    tail = tail[np.isfinite(tail)]
    assert tail.size > 800
    rms = float(np.sqrt(np.mean(tail**2)))
    assert rms <= 1.0, f"heading error RMS {rms:.2f} deg after convergence"

    # the compensated field: tesla, |B| = 50 uT, with a covariance
    assert fields
    last = fields[-200:]
    norms = [math.sqrt(f.magnetic_field.x**2 + f.magnetic_field.y**2 + f.magnetic_field.z**2)
             for f in last]
    assert np.allclose(norms, 50e-6, rtol=0.05)
    assert all(f.magnetic_field_covariance[0] > 0 for f in last)
    assert all(f.header.frame_id == "imu_link" for f in last)


def _client(port: int) -> ZenohLink:
    link = ZenohLink(ZenohSettings(mode="peer", listen=(), connect=(ep(port),)))
    link.open()
    assert link.wait_for_peers(1, 10.0)
    return link


def test_p2p_bad_messages_counted_and_dropped_while_good_ones_flow(tmp_path):
    """Peer to peer, no router: malformed CDR, a wrong type hash and a missing
    attachment are counted by reason (the service's /diagnostics say so) and
    dropped; the good messages interleaved with them are all used."""
    cfg = tmp_path / "svc.toml"
    cfg.write_text("[service]\nstatus_period_s = 0.3\n")
    good_n = 60
    with child(tmp_path, "service", ["magsphere", "run", "--ros2", "--config", str(cfg),
                                     "--listen", ep(PORT_P2P), "--state-dir",
                                     str(tmp_path / "state")], "magsphere running"):
        link = _client(PORT_P2P)
        try:
            diags: list[dict] = []
            node = Ros2Node(link, 0, "", "fault_injector")
            qos = ros2.qos_from_names("best_effort", 5)
            mag = node.publisher("/imu/mag", ros2.MAGNETIC_FIELD, qos)
            assert mag.wait_matching(10.0)

            def on_diag(key, payload, att):
                _, statuses = ros2.decode_diagnostic_array(payload)
                diags.append(dict(statuses[0].values))

            node.subscribe("/diagnostics", ros2.DIAGNOSTIC_ARRAY, qos, on_diag,
                           lambda r, d: None)
            s = link.session
            key = mag.key
            wrong_hash = key.rsplit("/", 1)[0] + "/RIHS01_" + "0" * 64
            att = ros2.Attachment(1, time.time_ns(), mag.gid).encode()
            bad = {"cdr": 0, "hash": 0, "att": 0}
            for i in range(good_n):
                f = ros2.flu_from_frd((20.0 + i * 0.1, -5.0, 40.0))
                payload = ros2.encode_magnetic_field(ros2.MagneticFieldMsg(
                    100.0 + i * 0.02, "imu_link", tuple(x * 1e-6 for x in f), (0.0,) * 9))
                mag.put(payload)
                if i % 3 == 0:
                    s.put(key, payload[:17], attachment=att)
                    bad["cdr"] += 1
                if i % 4 == 0:
                    s.put(wrong_hash, payload, attachment=att)
                    bad["hash"] += 1
                if i % 5 == 0:
                    s.put(key, payload)
                    bad["att"] += 1
                time.sleep(0.002)

            def settled():
                if not diags:
                    return None
                d = diags[-1]
                return d if int(d.get("used", 0)) >= good_n else None

            d = wait_until(settled, 10.0, 0.05)
            node.close()
        finally:
            link.close()
    assert d, f"diagnostics: {diags[-1:]}"
    assert int(d["used"]) == good_n
    assert int(d["dropped.bad_mag_frame:bad_cdr"]) == bad["cdr"]
    assert int(d["dropped.bad_mag_frame:wrong_type_hash"]) == bad["hash"]
    assert int(d["dropped.bad_mag_frame:no_attachment"]) == bad["att"]
    assert int(d["received"]) == good_n + sum(bad.values())
    assert d["state"] in ("collecting", "converging") and d["heading_reference"] == "magnetic"


def test_heading_covariance_never_claims_an_exact_yaw():
    """A known sigma gives its variance; an unknown one is 'not estimated' (a large
    variance), never 0, which a fusion stack would read as an exact heading."""
    c = np.reshape(ros2.heading_orientation_covariance(2.0), (3, 3))
    assert c[2, 2] == pytest.approx(np.radians(2.0) ** 2)
    unknown = np.reshape(ros2.heading_orientation_covariance(None), (3, 3))
    assert unknown[2, 2] == ros2.VARIANCE_NOT_ESTIMATED_RAD2
    assert unknown[0, 0] == unknown[1, 1] == ros2.VARIANCE_NOT_ESTIMATED_RAD2
