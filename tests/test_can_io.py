"""CAN transport: DBC, codec, link on the virtual bus, log replay.

No hardware: the link runs on python-can's ``virtual`` interface (one unique
channel per test) or on a fake bus injected through the link's bus factory.
"""

from __future__ import annotations

import math
import queue
import random
import threading
import time
import uuid
from collections import Counter
from pathlib import Path

import can
import cantools
import pytest
from magsphere.online.types import AccelSample, GyroSample, HeadingOutput, MagSample
from magsphere.transport.can_io import (
    DEFAULT_DBC_PATH,
    REASON_CORRUPT_LOG,
    REASON_DLC,
    REASON_ERROR_FRAME,
    REASON_ID_TYPE,
    REASON_OUT_OF_RANGE,
    REASON_REMOTE_FRAME,
    REASON_TRUNCATED_LOG,
    REASON_UNKNOWN_ID,
    CanCodec,
    CanLink,
    CanSettings,
    DbcError,
    DbcReason,
    FrameError,
    FrameReason,
    RateLimiter,
    read_log,
    samples_from_log,
)

EXPECTED = {
    # name: (frame id, {signal: (start, length, signed, scale, min, max)})
    "MagRaw": (
        0x100,
        {
            "mx": (0, 16, True, 0.1, -3276.7, 3276.7),
            "my": (16, 16, True, 0.1, -3276.7, 3276.7),
            "mz": (32, 16, True, 0.1, -3276.7, 3276.7),
            "counter": (48, 8, False, 1, 0, 255),
        },
    ),
    "AccelRaw": (
        0x101,
        {
            "ax": (0, 16, True, 0.001, -32.767, 32.767),
            "ay": (16, 16, True, 0.001, -32.767, 32.767),
            "az": (32, 16, True, 0.001, -32.767, 32.767),
            "counter": (48, 8, False, 1, 0, 255),
        },
    ),
    "GyroRaw": (
        0x102,
        {
            "gx": (0, 16, True, 0.0001, -3.2767, 3.2767),
            "gy": (16, 16, True, 0.0001, -3.2767, 3.2767),
            "gz": (32, 16, True, 0.0001, -3.2767, 3.2767),
            "counter": (48, 8, False, 1, 0, 255),
        },
    ),
    "Heading": (
        0x110,
        {
            "heading": (0, 16, False, 0.01, 0, 359.99),
            "true_heading": (16, 16, False, 0.01, 0, 359.99),
            "uncertainty": (32, 16, False, 0.01, 0, 655.34),
            "state": (48, 4, False, 1, 0, 15),
            "heading_valid": (52, 1, False, 1, 0, 1),
            "level_assumed": (53, 1, False, 1, 0, 1),
            "disturbed": (54, 1, False, 1, 0, 1),
            "counter": (56, 8, False, 1, 0, 255),
        },
    ),
    "CompensatedField": (
        0x111,
        {
            "cx": (0, 16, True, 0.01, -327.67, 327.67),
            "cy": (16, 16, True, 0.01, -327.67, 327.67),
            "cz": (32, 16, True, 0.01, -327.67, 327.67),
            "counter": (48, 8, False, 1, 0, 255),
            "saturated": (56, 1, False, 1, 0, 1),
            "units": (57, 2, False, 1, 0, 3),
        },
    ),
}

T0 = 1_700_000_000.0  # epoch-like start of the recorded drives [s]


@pytest.fixture(scope="module")
def db() -> cantools.database.can.Database:
    return cantools.database.load_file(str(DEFAULT_DBC_PATH))


@pytest.fixture(scope="module")
def codec() -> CanCodec:
    return CanCodec()


@pytest.fixture
def channel() -> str:
    return f"magsphere-test-{uuid.uuid4().hex}"


def virtual_settings(channel: str, **kw: object) -> CanSettings:
    return CanSettings(interface="virtual", channel=channel, **kw)


def virtual_bus(channel: str) -> can.BusABC:
    return can.Bus(interface="virtual", channel=channel, ignore_config=True)


def frame(db, name: str, values: dict, t: float = 0.0, **kw: object) -> can.Message:
    message = db.get_message_by_name(name)
    return can.Message(
        timestamp=t,
        arbitration_id=message.frame_id,
        is_extended_id=False,
        data=message.encode(values),
        **kw,
    )


def mag_frame(db, i: int, t: float = 0.0) -> can.Message:
    return frame(db, "MagRaw", {"mx": 10.0 + i, "my": -20.5, "mz": 0.1 * i, "counter": i % 256}, t)


def accel_frame(db, i: int, t: float = 0.0) -> can.Message:
    return frame(db, "AccelRaw", {"ax": 0.01 * i, "ay": 0.0, "az": -9.81, "counter": i % 256}, t)


def wait_for(predicate, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


# --------------------------------------------------------------------------- DBC


def test_dbc_has_every_message_and_signal(db) -> None:
    assert {n.name for n in db.nodes} == {"MAGSENS", "IMU", "CALSVC"}
    for name, (frame_id, signals) in EXPECTED.items():
        message = db.get_message_by_name(name)
        assert message.frame_id == frame_id
        assert not message.is_extended_frame
        assert message.length == 8
        # A truncated SG_ line loads silently: check the names, not just the count.
        assert {s.name for s in message.signals} == set(signals), name
        used = 0
        for sig_name, (start, length, signed, scale, lo, hi) in signals.items():
            sig = message.get_signal_by_name(sig_name)
            assert (sig.start, sig.length, sig.is_signed) == (start, length, signed), sig_name
            assert sig.byte_order == "little_endian"
            assert sig.scale == pytest.approx(scale) and sig.offset == 0
            assert (sig.minimum, sig.maximum) == (pytest.approx(lo), pytest.approx(hi))
            assert sig.comment and "[" in sig.comment, f"{name}.{sig_name} needs a unit comment"
            used += length
        assert used <= 64
    heading = db.get_message_by_name("Heading")
    state = heading.get_signal_by_name("state").choices
    assert {k: str(v) for k, v in state.items()} == {
        0: "collecting",
        1: "converging",
        2: "accepted",
        3: "rejected",
        15: "unknown",
    }
    assert str(heading.get_signal_by_name("true_heading").choices[0xFFFF]) == "not available"
    assert str(heading.get_signal_by_name("uncertainty").choices[0xFFFF]) == "unknown"


def test_codec_names_a_missing_signal_or_message(tmp_path: Path) -> None:
    text = DEFAULT_DBC_PATH.read_text()
    line = ' SG_ mz : 32|16@1- (0.1,0) [-3276.7|3276.7] "raw" CALSVC\n'
    assert line in text
    missing = tmp_path / "missing-signal.dbc"
    missing.write_text(text.replace(line, ""))
    with pytest.raises(DbcError, match=r"MagRaw \(0x100\) has no signal 'mz'") as info:
        CanCodec(missing)
    assert info.value.reason is DbcReason.MISSING_SIGNAL
    cut = tmp_path / "cut.dbc"
    cut.write_text(text.replace(line, " SG_ mz : 32|16\n"))
    with pytest.raises(DbcError, match=r"cut.dbc: cannot load DBC: .*line 43") as info:
        CanCodec(cut)
    assert info.value.reason is DbcReason.UNREADABLE
    with pytest.raises(DbcError, match=r"no message 'Compass'") as info:
        CanCodec(mag_message="Compass")
    assert info.value.reason is DbcReason.MISSING_MESSAGE
    with pytest.raises(DbcError, match="not found") as info:
        CanCodec(tmp_path / "missing.dbc")
    assert info.value.reason is DbcReason.NOT_FOUND


# --------------------------------------------------------------------------- codec


@pytest.mark.parametrize(
    ("name", "names", "kind", "attr", "limit", "scale"),
    [
        ("MagRaw", ("mx", "my", "mz"), MagSample, "field", 3276.7, 0.1),
        ("AccelRaw", ("ax", "ay", "az"), AccelSample, "accel", 32.767, 0.001),
        ("GyroRaw", ("gx", "gy", "gz"), GyroSample, "gyro", 3.2767, 0.0001),
    ],
)
def test_raw_frames_decode_to_samples(db, codec, name, names, kind, attr, limit, scale) -> None:
    rng = random.Random(7)
    for i in range(50):
        values = {n: rng.uniform(-limit, limit) for n in names}
        if i == 0:
            values = {n: v for n, v in zip(names, (limit, -limit, 0.0), strict=True)}
        t = T0 + 0.01 * i
        sample = codec.decode(frame(db, name, {**values, "counter": (250 + i) % 256}, t))
        assert isinstance(sample, kind)
        assert sample.t_s == t and sample.seq == (250 + i) % 256
        for n, got in zip(names, getattr(sample, attr), strict=True):
            assert abs(got - values[n]) <= 0.5 * scale + 1e-9
        # and back: encode_sample gives the same bytes as cantools did
        again = codec.encode_sample(sample)
        assert codec.decode(again) == sample


def test_encode_sample_clamps_to_dbc_range(codec) -> None:
    msg = codec.encode_sample(MagSample(1.0, 300, (5000.0, -5000.0, 1.23)))
    sample = codec.decode(msg)
    assert sample.field == pytest.approx((3276.7, -3276.7, 1.2))
    assert sample.seq == 300 % 256


def heading_values(rx: can.BusABC, db) -> dict:
    msg = rx.recv(timeout=1.0)
    assert msg is not None and msg.arbitration_id == 0x110 and not msg.is_extended_id
    return db.decode_message(msg.arbitration_id, msg.data)


def test_heading_frames_over_virtual_bus(db, channel) -> None:
    full = HeadingOutput(
        t_s=T0,
        seq=513,
        heading_deg=123.456,
        true_heading_deg=359.996,  # rounds to 360.00 -> wraps to 0.00
        uncertainty_deg=0.834,
        state="accepted",
        field=(21.5, -3.25, 40.0),
        units="uT",
        level_assumed=False,
    )
    empty = HeadingOutput(T0 + 0.1, 514, None, None, None, "collecting", None, "raw", True)
    saturated = HeadingOutput(T0 + 0.2, 7, 10.0, 12.5, 1e6, "rejected", (500.0, 0, -1), "raw")
    odd = HeadingOutput(T0 + 0.3, 8, -0.5, None, math.inf, "bogus", (1.0, 2.0, 3.0), "mG")
    with CanLink(virtual_settings(channel)) as link, virtual_bus(channel) as rx:
        assert link.publish(full)
        got = heading_values(rx, db)
        assert got["heading"] == pytest.approx(123.46, abs=0.0051)
        assert got["true_heading"] == pytest.approx(0.0, abs=0.0051)
        assert got["uncertainty"] == pytest.approx(0.83, abs=0.0051)
        assert str(got["state"]) == "accepted"
        assert (got["heading_valid"], got["level_assumed"], got["counter"]) == (1, 0, 513 % 256)
        comp = rx.recv(timeout=1.0)
        assert comp.arbitration_id == 0x111
        values = db.decode_message(comp.arbitration_id, comp.data)
        assert (values["cx"], values["cy"], values["cz"]) == pytest.approx((21.5, -3.25, 40.0))
        assert (values["saturated"], str(values["units"]), values["counter"]) == (0, "uT", 1)

        assert link.publish(empty)
        got = heading_values(rx, db)
        assert str(got["heading"]) == "not available"
        assert str(got["true_heading"]) == "not available"
        assert str(got["uncertainty"]) == "unknown"
        assert str(got["state"]) == "collecting"
        assert (got["heading_valid"], got["level_assumed"]) == (0, 1)
        raw = db.get_message_by_name("Heading").decode(
            link.codec.encode_heading(empty).data, scaling=False, decode_choices=False
        )
        assert (raw["heading"], raw["true_heading"], raw["uncertainty"]) == (0xFFFF,) * 3

        assert link.publish(saturated)
        got = heading_values(rx, db)
        assert got["uncertainty"] == pytest.approx(655.34)  # saturated, not "unknown"
        assert str(got["state"]) == "rejected"
        values = db.decode_message(0x111, rx.recv(timeout=1.0).data)
        assert values["cx"] == pytest.approx(327.67) and values["saturated"] == 1
        assert str(values["units"]) == "raw"

        assert link.publish(odd)
        got = heading_values(rx, db)
        assert got["heading"] == pytest.approx(359.5)  # -0.5 deg wrapped to [0, 360)
        assert got["uncertainty"] == pytest.approx(655.34)
        assert str(got["state"]) == "unknown"
        values = db.decode_message(0x111, rx.recv(timeout=1.0).data)
        assert str(values["units"]) == "other"
        assert rx.recv(timeout=0.05) is None
        assert link.counters["frames_out"] == 7


def test_no_compensated_frame_without_field(codec) -> None:
    out = HeadingOutput(0.0, 0, None, None, None, "collecting", None, "raw")
    assert codec.encode_compensated(out) is None
    nan = HeadingOutput(0.0, 0, 1.0, None, None, "accepted", (math.nan, 0.0, 0.0), "uT")
    assert codec.encode_compensated(nan) is None


def bad_frames(db) -> list[tuple[can.Message, str]]:
    good = mag_frame(db, 1)
    return [
        (can.Message(arbitration_id=0x100, is_extended_id=False, data=good.data[:6]), REASON_DLC),
        (
            can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes(good.data) + b"\0"),
            REASON_DLC,
        ),
        (can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(8)), REASON_UNKNOWN_ID),
        (can.Message(arbitration_id=0x100, is_extended_id=True, data=good.data), REASON_ID_TYPE),
        (
            can.Message(arbitration_id=0x101, is_extended_id=False, is_remote_frame=True, dlc=8),
            REASON_REMOTE_FRAME,
        ),
        (can.Message(is_error_frame=True), REASON_ERROR_FRAME),
        (
            can.Message(arbitration_id=0x100, is_extended_id=False, data=b"\x00\x80" + bytes(6)),
            REASON_OUT_OF_RANGE,
        ),
    ]


def test_malformed_frames_raise_frame_error(db, codec) -> None:
    cases = bad_frames(db)
    texts = []
    for msg, reason in cases:
        with pytest.raises(FrameError) as info:
            codec.decode(msg)
        assert info.value.reason == reason
        assert str(info.value).startswith(reason + ": ")
        assert isinstance(info.value, ValueError)
        texts.append(str(info.value))
    assert "6 data bytes, expected 8" in texts[0] and "9 data bytes" in texts[1]
    assert "0x7FF" in texts[2] and "extended (29-bit)" in texts[3]


def test_own_output_frames_decode_to_none(codec) -> None:
    out = HeadingOutput(1.0, 2, 90.0, None, 1.0, "accepted", (1.0, 2.0, 3.0), "uT")
    assert codec.decode(codec.encode_heading(out)) is None
    assert codec.decode(codec.encode_compensated(out)) is None


# --------------------------------------------------------------------------- link


def test_link_delivers_good_and_bad_frames(db, channel) -> None:
    got: list = []
    bad: list[tuple[FrameError, can.Message | None]] = []
    link = CanLink(virtual_settings(channel, recv_timeout_s=0.05))
    link.start(got.append, lambda err, msg: bad.append((err, msg)))
    try:
        faulty = [m for m, _ in bad_frames(db)] + [
            can.Message(arbitration_id=0x102, is_extended_id=False, data=bytes(2)),
            can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes(8)),
            can.Message(arbitration_id=0x101, is_extended_id=True, data=bytes(8)),
        ]
        assert len(faulty) == 10
        with virtual_bus(channel) as tx:
            for i in range(100):
                tx.send(mag_frame(db, i))
                tx.send(accel_frame(db, i))
                if i % 10 == 5:
                    tx.send(faulty[i // 10])
            assert wait_for(lambda: len(got) + len(bad) >= 210)
    finally:
        t0 = time.monotonic()
        link.stop()
        assert time.monotonic() - t0 < 1.0
    link.close()
    assert len(got) == 200 and len(bad) == 10
    mags = [s for s in got if isinstance(s, MagSample)]
    accels = [s for s in got if isinstance(s, AccelSample)]
    assert [s.seq for s in mags] == list(range(100)) == [s.seq for s in accels]
    assert mags[3].field == pytest.approx((13.0, -20.5, 0.3))
    c = link.counters
    assert c["frames_in"] == 210
    assert sum(c["frames_bad_by_reason"].values()) == 10
    assert c["frames_bad_by_reason"][REASON_DLC] == 3
    assert c["frames_bad_by_reason"][REASON_ID_TYPE] == 2
    assert c["bus_errors"] == 0 and c["reconnects"] == 0
    # the callback gets the error itself: its reason code, the frame it is about
    assert Counter(err.reason for err, _ in bad) == c["frames_bad_by_reason"]
    assert all(isinstance(err.reason, FrameReason) and msg is not None for err, msg in bad)


def test_callback_errors_are_counted_not_fatal(db, channel) -> None:
    got: list = []

    def on_sample(sample) -> None:
        if sample.seq == 3:
            raise RuntimeError("consumer bug")
        got.append(sample)

    with CanLink(virtual_settings(channel, recv_timeout_s=0.05)) as link:
        link.start(on_sample, lambda err, msg: None)
        with virtual_bus(channel) as tx:
            for i in range(10):
                tx.send(mag_frame(db, i))
            assert wait_for(lambda: len(got) == 9)
        link.stop()
        assert link.counters["callback_errors"] == 1


class FakeBus:
    """A bus whose recv fails ``fail_recv`` times (after ``good_first`` frames)."""

    def __init__(self, frames: queue.Queue, fail_recv: int = 0, good_first: int = 0) -> None:
        self.frames = frames
        self.fail_recv = fail_recv
        self.good_first = good_first
        self.sent: list[can.Message] = []
        self.fail_send = 0
        self.closed = False

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.closed:
            raise can.CanOperationError("Cannot operate on a closed bus")
        if self.good_first > 0:
            self.good_first -= 1
        elif self.fail_recv > 0:
            self.fail_recv -= 1
            raise can.CanOperationError("bus off (simulated)")
        try:
            return self.frames.get(timeout=timeout)
        except queue.Empty:
            return None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.fail_send > 0:
            self.fail_send -= 1
            raise can.CanOperationError("Transmit failed (simulated)")
        self.sent.append(msg)

    def shutdown(self) -> None:
        self.closed = True


def test_link_survives_bus_errors(db) -> None:
    frames: queue.Queue = queue.Queue()
    for i in range(20):
        frames.put(mag_frame(db, i))
    plan = [
        FakeBus(frames, fail_recv=1_000_000, good_first=5),  # dies after 5 frames
        can.CanInitializationError("device not back yet (simulated)"),
        FakeBus(frames, fail_recv=1),  # fails once more right after reopening
        FakeBus(frames),
    ]
    buses: list[FakeBus] = []
    lock = threading.Lock()

    def factory(settings: CanSettings) -> FakeBus:
        with lock:
            item = plan.pop(0) if plan else FakeBus(frames)
        if isinstance(item, Exception):
            raise item
        buses.append(item)
        return item

    settings = CanSettings(
        interface="fake", channel="x", reconnect_delay_s=0.01, reconnect_max_delay_s=0.05,
        recv_timeout_s=0.02,
    )  # fmt: skip
    got: list[MagSample] = []
    with CanLink(settings, bus_factory=factory) as link:
        link.start(got.append, lambda err, msg: None)
        assert wait_for(lambda: len(got) == 20)
        link.stop()
        c = link.counters
    assert [s.seq for s in got] == list(range(20))
    assert c["bus_errors"] == 2
    assert c["reconnect_failures"] == 1
    assert c["reconnects"] == 2
    assert c["outage_s"] > 0.0
    assert buses[0].closed and buses[1].closed  # failed buses were shut down
    assert buses[2].closed  # close() shut the last one down


def test_send_error_counts_and_reopens(codec) -> None:
    frames: queue.Queue = queue.Queue()
    first = FakeBus(frames)
    first.fail_send = 1
    buses = [first]

    def factory(settings: CanSettings) -> FakeBus:
        if not buses:
            buses.append(FakeBus(frames))
        return buses.pop(0)

    settings = CanSettings(interface="fake", channel="x", reconnect_delay_s=0.01)
    out = HeadingOutput(1.0, 1, 45.0, None, 2.0, "accepted", None, "uT")
    link = CanLink(settings, codec, bus_factory=factory)
    link.open()
    assert not link.send(codec.encode_heading(out))  # fails: bus dropped
    assert not link.is_open
    time.sleep(0.02)
    assert link.send(codec.encode_heading(out))  # reopened by send (no thread running)
    c = link.counters
    assert (c["bus_errors"], c["reconnects"], c["frames_out"], c["frames_out_dropped"]) == (
        1,
        1,
        1,
        1,
    )
    link.close()


def test_open_failure_is_raised_at_once() -> None:
    with pytest.raises(can.CanInterfaceNotImplementedError, match="no-such-interface.*virtual"):
        CanLink(CanSettings(interface="no-such-interface", channel="x")).open()


def test_rate_limiter() -> None:
    assert all(RateLimiter(0).allow(t) for t in (0.0, 0.0, 0.001))
    limiter = RateLimiter(10.0)
    rng = random.Random(3)
    times = [0.01 * i + rng.uniform(-0.002, 0.002) for i in range(1000)]  # 100 Hz, jittered
    passed = [t for t in times if limiter.allow(t)]
    assert 99 <= len(passed) <= 101  # 10 Hz over 10 s: jitter does not lower the rate
    assert min(b - a for a, b in zip(passed, passed[1:], strict=False)) > 0.09 - 0.005
    assert limiter.allow(5.0)  # clock went backwards: restart
    with pytest.raises(ValueError):
        RateLimiter(-1.0)


def test_heading_rate_limit_on_link(channel) -> None:
    with CanLink(virtual_settings(channel, heading_rate_hz=5.0)) as link:
        sent = [
            link.publish(HeadingOutput(T0 + 0.01 * i, i, 1.0, None, None, "accepted", None, "uT"))
            for i in range(100)
        ]
        assert sum(sent) == 5
        assert link.counters["headings_rate_limited"] == 95


def test_settings_validation() -> None:
    with pytest.raises(ValueError, match="heading_rate_hz"):
        CanSettings(heading_rate_hz=-1)
    with pytest.raises(ValueError, match="reconnect_delay_s"):
        CanSettings(reconnect_delay_s=0)
    with pytest.raises(ValueError, match="bitrate"):
        CanSettings(bitrate=0)
    with pytest.raises(ValueError, match="udp_multicast"):
        CanSettings(interface="udp_multicast")
    assert CanSettings(dbc_path="x.dbc").dbc_path == Path("x.dbc")
    assert CanSettings().dbc_path == DEFAULT_DBC_PATH and DEFAULT_DBC_PATH.is_file()


# --------------------------------------------------------------------------- logs


def drive(db) -> list[can.Message]:
    """300 frames: interleaved mag/accel/gyro at µs-level jittered times, plus a
    few frames that are not samples (bad ones and our own Heading output)."""
    rng = random.Random(11)
    msgs: list[can.Message] = []
    for i in range(300):
        t = T0 + (i * 5000 + rng.randint(0, 999)) * 1e-6
        kind = i % 3
        if i in (50, 150):
            msgs.append(can.Message(timestamp=t, arbitration_id=0x100, data=bytes(8)))  # extended
        elif i == 100:
            msgs.append(can.Message(timestamp=t, arbitration_id=0x100, is_extended_id=False,
                                    data=bytes(4)))  # fmt: skip
        elif i == 200:
            msgs.append(can.Message(timestamp=t, arbitration_id=0x110, is_extended_id=False,
                                    data=bytes(8)))  # fmt: skip
        elif kind == 0:
            values = {"mx": rng.uniform(-500, 500), "my": rng.uniform(-500, 500),
                      "mz": rng.uniform(-500, 500), "counter": i % 256}  # fmt: skip
            msgs.append(frame(db, "MagRaw", values, t))
        elif kind == 1:
            values = {"ax": rng.uniform(-2, 2), "ay": rng.uniform(-2, 2), "az": -9.81,
                      "counter": i % 256}  # fmt: skip
            msgs.append(frame(db, "AccelRaw", values, t))
        else:
            values = {"gx": rng.uniform(-1, 1), "gy": 0.0, "gz": 0.5, "counter": i % 256}
            msgs.append(frame(db, "GyroRaw", values, t))
    return msgs


def write_log(path: Path, msgs: list[can.Message]) -> Path:
    with can.Logger(str(path)) as logger:
        for m in msgs:
            logger.on_message_received(m)
    return path


def values_of(sample) -> tuple:
    return (type(sample).__name__, sample.seq, getattr(sample, "field", None)
            or getattr(sample, "accel", None) or sample.gyro)  # fmt: skip


def test_log_formats_give_the_same_samples(db, codec, tmp_path: Path) -> None:
    msgs = drive(db)
    records = {
        suffix: list(samples_from_log(write_log(tmp_path / f"drive{suffix}", msgs), codec))
        for suffix in (".log", ".blf", ".asc")
    }
    for suffix, recs in records.items():
        assert len(recs) == 299, suffix  # the Heading frame is not an input: skipped
        reasons = [r for _, s, r in recs if s is None]
        assert [r.reason for r in reasons] == [
            REASON_ID_TYPE,
            REASON_DLC,
            REASON_ID_TYPE,
        ], suffix
    log_, blf, asc = records[".log"], records[".blf"], records[".asc"]

    def rel_us(recs):
        return [round((t - recs[0][0]) * 1e6) for t, _, _ in recs]

    assert [values_of(s) for _, s, _ in log_ if s] == [values_of(s) for _, s, _ in blf if s]
    assert [values_of(s) for _, s, _ in asc if s] == [values_of(s) for _, s, _ in blf if s]
    assert [str(r) for *_, r in log_] == [str(r) for *_, r in blf] == [str(r) for *_, r in asc]
    assert rel_us(log_) == rel_us(blf)
    assert all(abs(a[0] - b[0]) < 1e-6 for a, b in zip(log_, blf, strict=True))
    # .asc: times are relative to the file start; compare the spacing only.
    blf_rel = [t - blf[0][0] for t, _, _ in blf]
    asc_rel = [t - asc[0][0] for t, _, _ in asc]
    assert max(abs(a - b) for a, b in zip(asc_rel, blf_rel, strict=True)) <= 1e-6
    # the samples carry the frame time
    assert all(s.t_s == t for t, s, _ in blf if s)


def test_truncated_blf_ends_with_a_record(db, codec, tmp_path: Path) -> None:
    full = write_log(tmp_path / "drive.blf", drive(db))
    data = full.read_bytes()
    for cut in (len(data) // 2, 100, 40, len(data) - 2):
        path = tmp_path / f"cut{cut}.blf"
        path.write_bytes(data[:cut])
        recs = list(samples_from_log(path, codec))
        t_last, sample, error = recs[-1]
        assert sample is None and error.reason is REASON_TRUNCATED_LOG, error
        assert str(error).startswith(REASON_TRUNCATED_LOG + ": ") and path.name in str(error)
        assert len(recs) - 1 < 299 or cut == len(data) - 2
        assert all(r is None or r.reason is not REASON_TRUNCATED_LOG for *_, r in recs[:-1])
        if len(recs) > 1:
            assert t_last == recs[-2][0]
        # the lower level raises FrameError at the end, after the readable frames
        it = read_log(path)
        with pytest.raises(FrameError, match=REASON_TRUNCATED_LOG):
            for _ in it:
                pass


def test_corrupt_blf_ends_with_a_record(db, codec, tmp_path: Path) -> None:
    data = bytearray(write_log(tmp_path / "drive.blf", drive(db)).read_bytes())
    data[400] ^= 0xFF  # inside the compressed container
    path = tmp_path / "corrupt.blf"
    path.write_bytes(bytes(data))
    recs = list(samples_from_log(path, codec))
    assert recs[-1][2].reason is REASON_CORRUPT_LOG
    assert str(recs[-1][2]).startswith(REASON_CORRUPT_LOG + ": ")


def test_cut_candump_log_line_is_a_bad_record(db, codec, tmp_path: Path) -> None:
    text = write_log(tmp_path / "drive.log", drive(db)).read_text()
    cut = tmp_path / "cut.log"
    cut.write_text(text[: text.rindex("#") + 5])  # last line ends two bytes into the data
    recs = list(samples_from_log(cut, codec))
    assert recs[-1][2].reason is REASON_DLC
    cut.write_text(text + "(17000")  # a last line cut inside the timestamp
    recs = list(samples_from_log(cut, codec))
    assert len(recs) == 300 and recs[-1][2].reason is REASON_CORRUPT_LOG


def test_read_log_rejects_unknown_format(tmp_path: Path) -> None:
    path = tmp_path / "drive.xyz"
    path.write_text("")
    with pytest.raises(ValueError, match="unsupported log format"):
        next(read_log(path))
    with pytest.raises(FileNotFoundError):
        next(read_log(tmp_path / "missing.blf"))
