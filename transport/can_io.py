"""CAN transport: DBC codec, a self-healing bus link and log-file replay.

Three parts, each usable alone:

- :class:`CanCodec` turns CAN frames into the estimator's input samples
  (:class:`~online.types.MagSample`, :class:`~online.types.AccelSample`,
  :class:`~online.types.GyroSample`) and :class:`~online.types.HeadingOutput`
  into ``Heading`` and ``CompensatedField`` frames, using the DBC
  (``configs/magsphere.dbc`` unless configured otherwise). Every frame that
  cannot be used raises :class:`FrameError`, whose ``reason`` (a
  :class:`FrameReason`, also the start of its text: ``"wrong dlc: ..."``) callers
  count by.
- :class:`CanLink` owns one python-can bus and a receive thread. A bus error on
  receive or send is counted, the bus is shut down and reopened after
  ``reconnect_delay_s`` (doubling on every failed attempt, up to
  ``reconnect_max_delay_s``); the thread never dies of a bus or callback error.
- :func:`read_log` / :func:`samples_from_log` replay log files written by
  python-can or the usual tools (candump ``.log``, ``.asc``, ``.blf``, ``.csv``,
  ``.trc``, optionally ``.gz``).

Frame layout (standard 11-bit ids, 8 bytes, little-endian signals):

==========  ================  ===========================================================
id          message           signals (start bit | length)
==========  ================  ===========================================================
0x100       MagRaw            mx 0|16s, my 16|16s, mz 32|16s (0.1 raw), counter 48|8
0x101       AccelRaw          ax, ay, az (0.001 m/s^2), counter 48|8
0x102       GyroRaw           gx, gy, gz (0.0001 rad/s), counter 48|8
0x110       Heading           heading 0|16, true_heading 16|16, uncertainty 32|16
                              (0.01 deg, 0xFFFF = not available / unknown), state 48|4,
                              heading_valid 52|1, level_assumed 53|1, disturbed 54|1
                              (optional in a custom DBC), counter 56|8
0x111       CompensatedField  cx, cy, cz (0.01, signed), counter 48|8, saturated 56|1,
                              units 57|2 (0 uT, 1 raw, 3 other)
==========  ================  ===========================================================

Timestamps: a sample's ``t_s`` is ``msg.timestamp`` in seconds, the receiving
interface's clock (epoch time on most interfaces). Timestamps read from ``.asc``
files are relative to the start of the file (python-can's default); their
absolute value is not reliable, their spacing is.
"""

from __future__ import annotations

import enum
import importlib.resources
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import cantools
from cantools.database.can import Message as DbcMessage
from magsphere.online.types import AccelSample, GyroSample, HeadingOutput, InvalidSample, MagSample

__all__ = [
    "DEFAULT_DBC_PATH",
    "REASON_CORRUPT_LOG",
    "REASON_DLC",
    "REASON_ERROR_FRAME",
    "REASON_ID_TYPE",
    "REASON_INVALID",
    "REASON_OUT_OF_RANGE",
    "REASON_REMOTE_FRAME",
    "REASON_TRUNCATED_LOG",
    "REASON_UNKNOWN_ID",
    "CanCodec",
    "CanLink",
    "CanSettings",
    "DbcError",
    "DbcReason",
    "FrameError",
    "FrameReason",
    "RateLimiter",
    "Sample",
    "open_bus",
    "read_log",
    "samples_from_log",
]

log = logging.getLogger(__name__)

#: The DBC shipped with the project.
#: The shipped DBC (package data of ``magsphere.configs``; a file on disk in any
#: regular or editable install).
DEFAULT_DBC_PATH = Path(str(importlib.resources.files("magsphere.configs") / "magsphere.dbc"))

#: An input sample decoded from a frame.
Sample = MagSample | AccelSample | GyroSample



class FrameReason(enum.StrEnum):
    """Why a frame or a log record is not used: the code a :class:`FrameError`
    carries. A str enum: the value is the words that start the FrameError text and
    key ``frames_bad_by_reason``; :attr:`code` is the same as an identifier
    (``wrong_dlc``), for counter names."""

    ERROR_FRAME = "error frame"
    REMOTE_FRAME = "remote frame"
    UNKNOWN_ID = "unknown id"
    ID_TYPE = "id type mismatch"
    DLC = "wrong dlc"
    OUT_OF_RANGE = "out of range"
    INVALID = "invalid sample"
    TRUNCATED_LOG = "truncated log"
    CORRUPT_LOG = "corrupt log"

    @property
    def code(self) -> str:
        """The reason as an identifier: ``wrong_dlc``, ``id_type_mismatch``, ..."""
        return self.value.replace(" ", "_")


# The reasons under their former names (FrameError.reason is one of them).
REASON_ERROR_FRAME = FrameReason.ERROR_FRAME
REASON_REMOTE_FRAME = FrameReason.REMOTE_FRAME
REASON_UNKNOWN_ID = FrameReason.UNKNOWN_ID
REASON_ID_TYPE = FrameReason.ID_TYPE
REASON_DLC = FrameReason.DLC
REASON_OUT_OF_RANGE = FrameReason.OUT_OF_RANGE
REASON_INVALID = FrameReason.INVALID
REASON_TRUNCATED_LOG = FrameReason.TRUNCATED_LOG
REASON_CORRUPT_LOG = FrameReason.CORRUPT_LOG


class DbcReason(enum.Enum):
    """Why a DBC cannot be used (the code a :class:`DbcError` carries)."""

    NOT_FOUND = "not_found"            # no file at the path
    UNREADABLE = "unreadable"          # cantools cannot parse it
    MISSING_MESSAGE = "missing_message"  # a configured message name is not in it
    MISSING_SIGNAL = "missing_signal"  # a message lacks a signal the codec needs
    MISSING_CHOICES = "missing_choices"  # a signal lacks the value names (VAL_) needed

# Signal names the codec relies on, per message role.
_VECTOR_SIGNALS = {
    "mag": ("mx", "my", "mz"),
    "accel": ("ax", "ay", "az"),
    "gyro": ("gx", "gy", "gz"),
    "compensated": ("cx", "cy", "cz"),
}
_REQUIRED_SIGNALS = {
    "mag": ("mx", "my", "mz", "counter"),
    "accel": ("ax", "ay", "az", "counter"),
    "gyro": ("gx", "gy", "gz", "counter"),
    "heading": (
        "heading",
        "true_heading",
        "uncertainty",
        "state",
        "heading_valid",
        "level_assumed",
        "counter",
    ),
    "compensated": ("cx", "cy", "cz", "counter", "saturated", "units"),
}
_STATE_NAMES = ("collecting", "converging", "accepted", "rejected", "unknown")
_UNIT_NAMES = ("uT", "raw", "other")

#: Raw value meaning "not available" / "unknown" in the 16-bit heading signals.
_NOT_AVAILABLE_U16 = 0xFFFF
#: Largest raw uncertainty that is a value (655.34 deg; larger ones saturate here).
_UNCERTAINTY_MAX_RAW = 0xFFFE
#: Size of a BLF file header (bytes); a header saying this size was never finalised.
_BLF_HEADER_SIZE = 144


class FrameError(ValueError):
    """A CAN frame (or log record) that cannot be used.

    ``reason`` is a :class:`FrameReason` (the ``REASON_*`` names), ``detail`` says
    what was wrong; ``str(err)`` is ``"<reason>: <detail>"``. Count by ``reason``,
    never by the text.
    """

    def __init__(self, reason: FrameReason, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = FrameReason(reason)
        self.detail = detail


class DbcError(ValueError):
    """The DBC cannot be loaded or lacks a message or signal the codec needs;
    ``reason`` (a :class:`DbcReason`) says which."""

    def __init__(self, message: str, *, reason: DbcReason) -> None:
        super().__init__(message)
        self.reason = reason


# --------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class CanSettings:
    """How to reach the bus and which DBC messages to use.

    interface, channel, bitrate: passed to ``can.Bus`` (bitrate in bit/s; None
        leaves the interface's own setting). Config files and CAN_* environment
        variables are ignored (``ignore_config=True``).
    dbc_path: the DBC; message names select its messages.
    heading_rate_hz: rate of Heading/CompensatedField frames sent back [Hz];
        0 sends one per raw sample answered.
    reconnect_delay_s: wait before reopening a failed bus [s]; doubles on each
        failed attempt up to reconnect_max_delay_s [s].
    recv_timeout_s: receive poll period [s]; bounds how long stop() takes.
    send_timeout_s: ``bus.send`` timeout [s] (None blocks).
    bus_options: extra keyword arguments for ``can.Bus`` (interface specific).
    """

    interface: str = "socketcan"
    channel: str | int | None = "can0"
    bitrate: int | None = None
    dbc_path: Path = DEFAULT_DBC_PATH
    mag_message: str = "MagRaw"
    accel_message: str = "AccelRaw"
    gyro_message: str = "GyroRaw"
    heading_message: str = "Heading"
    compensated_message: str = "CompensatedField"
    heading_rate_hz: float = 0.0
    receive_own_messages: bool = False
    reconnect_delay_s: float = 0.5
    reconnect_max_delay_s: float = 10.0
    recv_timeout_s: float = 0.1
    send_timeout_s: float | None = 0.1
    bus_options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "dbc_path", Path(self.dbc_path))
        if self.interface == "udp_multicast":
            raise ValueError("interface udp_multicast is not supported (multicast on the host)")
        if not (math.isfinite(self.heading_rate_hz) and self.heading_rate_hz >= 0):
            raise ValueError(f"heading_rate_hz must be >= 0 Hz, got {self.heading_rate_hz!r}")
        for name in ("reconnect_delay_s", "reconnect_max_delay_s", "recv_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number of seconds, got {value!r}")
        if self.reconnect_max_delay_s < self.reconnect_delay_s:
            raise ValueError(
                f"reconnect_max_delay_s ({self.reconnect_max_delay_s}) must be >= "
                f"reconnect_delay_s ({self.reconnect_delay_s})"
            )
        if self.bitrate is not None and (isinstance(self.bitrate, bool) or self.bitrate <= 0):
            raise ValueError(f"bitrate must be a positive integer (bit/s), got {self.bitrate!r}")


# --------------------------------------------------------------------------- codec


def _clamp_int(value: int, lo: int, hi: int) -> int:
    return lo if value < lo else hi if value > hi else value


class CanCodec:
    """Frames <-> samples through the DBC.

    Raises DbcError at construction when the DBC cannot be loaded or lacks a
    configured message or one of the signals listed in ``_REQUIRED_SIGNALS``.
    """

    def __init__(
        self,
        dbc_path: str | os.PathLike[str] = DEFAULT_DBC_PATH,
        *,
        mag_message: str = "MagRaw",
        accel_message: str = "AccelRaw",
        gyro_message: str = "GyroRaw",
        heading_message: str = "Heading",
        compensated_message: str = "CompensatedField",
    ) -> None:
        path = Path(dbc_path)
        try:
            self.db = cantools.database.load_file(str(path))
        except FileNotFoundError:
            raise DbcError(f"{path}: DBC file not found", reason=DbcReason.NOT_FOUND) from None
        except Exception as exc:  # cantools raises several types for bad files
            raise DbcError(f"{path}: cannot load DBC: {exc}",
                           reason=DbcReason.UNREADABLE) from None
        names = {
            "mag": mag_message,
            "accel": accel_message,
            "gyro": gyro_message,
            "heading": heading_message,
            "compensated": compensated_message,
        }
        self._messages: dict[str, DbcMessage] = {}
        for role, name in names.items():
            try:
                message = self.db.get_message_by_name(name)
            except KeyError:
                known = ", ".join(sorted(m.name for m in self.db.messages)) or "none"
                raise DbcError(f"{path}: no message {name!r} ({role}); messages: {known}",
                               reason=DbcReason.MISSING_MESSAGE) from None
            have = {s.name for s in message.signals}
            for signal in _REQUIRED_SIGNALS[role]:
                if signal not in have:
                    raise DbcError(
                        f"{path}: message {name} (0x{message.frame_id:X}) has no signal "
                        f"{signal!r}; signals: {', '.join(sorted(have)) or 'none'}",
                        reason=DbcReason.MISSING_SIGNAL,
                    )
            self._messages[role] = message
        self.path = path
        self._by_id: dict[tuple[int, bool], DbcMessage] = {
            (m.frame_id, bool(m.is_extended_frame)): m for m in self.db.messages
        }
        self._input_role = {self._messages[r].frame_id: r for r in ("mag", "accel", "gyro")}
        self._state_raw = self._choice_map(heading_message, "state", _STATE_NAMES)
        self._unit_raw = self._choice_map(compensated_message, "units", _UNIT_NAMES)
        heading = self._messages["heading"]
        #: The heading message has the optional ``disturbed`` signal (the shipped DBC
        #: does; a DBC written before it still works, without the flag).
        self._heading_disturbed = any(s.name == "disturbed" for s in heading.signals)
        self._max_u16 = {
            s: (1 << heading.get_signal_by_name(s).length) - 1
            for s in ("heading", "true_heading", "uncertainty")
        }

    @classmethod
    def from_settings(cls, settings: CanSettings) -> CanCodec:
        """Codec for the DBC and message names in ``settings``."""
        return cls(
            settings.dbc_path,
            mag_message=settings.mag_message,
            accel_message=settings.accel_message,
            gyro_message=settings.gyro_message,
            heading_message=settings.heading_message,
            compensated_message=settings.compensated_message,
        )

    def _choice_map(self, message: str, signal: str, needed: tuple[str, ...]) -> dict[str, int]:
        choices = self.db.get_message_by_name(message).get_signal_by_name(signal).choices or {}
        mapping = {getattr(v, "name", str(v)): int(k) for k, v in choices.items()}
        missing = [n for n in needed if n not in mapping]
        if missing:
            raise DbcError(
                f"{self.path}: signal {message}.{signal} needs value names (VAL_) for "
                f"{', '.join(missing)}",
                reason=DbcReason.MISSING_CHOICES,
            )
        return mapping

    def message(self, role: str) -> DbcMessage:
        """The DBC message for a role: "mag", "accel", "gyro", "heading", "compensated"."""
        return self._messages[role]

    # ----------------------------------------------------------------- decode

    def decode(self, msg: can.Message) -> Sample | None:
        """The sample a frame carries; None for a valid frame of a DBC message that
        is not an input (e.g. our own Heading frames seen on the bus).

        t_s = msg.timestamp [s], seq = the frame's counter (0..255, rolling).

        Raises FrameError (reason first) for error and remote frames, an id that
        is not in the DBC, an 11/29-bit id type that differs from the DBC, a data
        length that is not the DBC length (short or long), and a value outside
        the signal's DBC range (e.g. raw -32768 in a raw sample).
        """
        if msg.is_error_frame:
            raise FrameError(REASON_ERROR_FRAME, f"error frame (id 0x{msg.arbitration_id:X})")
        if msg.is_remote_frame:
            raise FrameError(REASON_REMOTE_FRAME, f"remote frame for id 0x{msg.arbitration_id:X}")
        ext = bool(msg.is_extended_id)
        message = self._by_id.get((msg.arbitration_id, ext))
        if message is None:
            other = self._by_id.get((msg.arbitration_id, not ext))
            if other is not None:
                got = "extended (29-bit)" if ext else "standard (11-bit)"
                want = "extended (29-bit)" if other.is_extended_frame else "standard (11-bit)"
                raise FrameError(
                    REASON_ID_TYPE,
                    f"id 0x{msg.arbitration_id:X} arrived as {got}, "
                    f"DBC message {other.name} is {want}",
                )
            kind = "extended" if ext else "standard"
            raise FrameError(
                REASON_UNKNOWN_ID, f"{kind} id 0x{msg.arbitration_id:X} is not in the DBC"
            )
        data = bytes(msg.data)
        if len(data) != message.length:
            raise FrameError(
                REASON_DLC,
                f"{message.name} (0x{message.frame_id:X}) has {len(data)} data bytes, "
                f"expected {message.length}",
            )
        role = self._input_role.get(message.frame_id)
        if role is None or message is not self._messages[role]:
            return None
        try:
            values = message.decode(data, decode_choices=False)
        except Exception as exc:  # cantools DecodeError and friends; DLC is checked above
            raise FrameError(REASON_INVALID, f"{message.name}: cannot decode: {exc}") from None
        names = _VECTOR_SIGNALS[role]
        for name in names:
            sig = message.get_signal_by_name(name)
            half = 0.5 * abs(sig.scale)
            v = values[name]
            if (sig.minimum is not None and v < sig.minimum - half) or (
                sig.maximum is not None and v > sig.maximum + half
            ):
                raise FrameError(
                    REASON_OUT_OF_RANGE,
                    f"{message.name}.{name} = {v:g} outside [{sig.minimum}, {sig.maximum}]",
                )
        vec = tuple(float(values[n]) for n in names)
        seq = int(values["counter"])
        try:
            if role == "mag":
                return MagSample(msg.timestamp, seq, vec)
            if role == "accel":
                return AccelSample(msg.timestamp, seq, vec)
            return GyroSample(msg.timestamp, seq, vec)
        except InvalidSample as exc:
            raise FrameError(REASON_INVALID, f"{message.name}: {exc}") from None

    # ----------------------------------------------------------------- encode

    def _frame(self, message: DbcMessage, raw: dict[str, int], t_s: float | None) -> can.Message:
        data = message.encode(raw, scaling=False, strict=False)
        return can.Message(
            timestamp=t_s if t_s is not None and math.isfinite(t_s) else 0.0,
            arbitration_id=message.frame_id,
            is_extended_id=bool(message.is_extended_frame),
            data=data,
        )

    @staticmethod
    def _raw_signed(message: DbcMessage, name: str, value: float) -> tuple[int, bool]:
        """Raw integer for a physical value, clamped to the DBC range; (raw, clamped)."""
        sig = message.get_signal_by_name(name)
        lo = round((sig.minimum - sig.offset) / sig.scale)
        hi = round((sig.maximum - sig.offset) / sig.scale)
        if math.isnan(value):
            return 0, True
        if math.isinf(value):
            return (hi if value > 0 else lo), True
        raw = round((value - sig.offset) / sig.scale)
        clamped = _clamp_int(raw, lo, hi)
        return clamped, clamped != raw

    def encode_sample(self, sample: Sample) -> can.Message:
        """A MagRaw/AccelRaw/GyroRaw frame for a sample (for simulators and tests).

        Values outside the DBC range are clamped to it (logged at debug);
        counter = seq mod 256; the frame timestamp is t_s.
        """
        if isinstance(sample, MagSample):
            role, vec = "mag", sample.field
        elif isinstance(sample, AccelSample):
            role, vec = "accel", sample.accel
        elif isinstance(sample, GyroSample):
            role, vec = "gyro", sample.gyro
        else:
            raise TypeError(f"not a sample: {type(sample).__name__}")
        message = self._messages[role]
        raw: dict[str, int] = {}
        for name, value in zip(_VECTOR_SIGNALS[role], vec, strict=True):
            raw[name], clamped = self._raw_signed(message, name, value)
            if clamped:
                log.debug("%s.%s = %r clamped to the DBC range", message.name, name, value)
        raw["counter"] = sample.seq % 256
        return self._frame(message, raw, sample.t_s)

    def _angle_raw(self, name: str, value: float | None) -> int:
        """Raw 0.01 deg heading value wrapped to [0, 360); 0xFFFF when not available."""
        if value is None or not math.isfinite(value):
            return self._max_u16[name]
        return round(value * 100.0) % 36000

    def encode_heading(self, out: HeadingOutput) -> can.Message:
        """The Heading frame for one output (never raises on a valid HeadingOutput).

        heading/true_heading: 0.01 deg wrapped to [0, 360), None -> 0xFFFF (not
        available, heading_valid = 0). uncertainty: None/NaN -> 0xFFFF (unknown),
        above 655.34 deg -> 655.34 (saturated), negative -> 0. An unknown state
        string is sent as 15 "unknown". counter = seq mod 256.
        """
        message = self._messages["heading"]
        heading_ok = out.heading_deg is not None and math.isfinite(out.heading_deg)
        if out.heading_deg is not None and not heading_ok:
            log.warning("heading %r is not finite; sent as not available", out.heading_deg)
        u = out.uncertainty_deg
        if u is None or math.isnan(u):
            u_raw = self._max_u16["uncertainty"]
        else:
            u_max = min(_UNCERTAINTY_MAX_RAW, self._max_u16["uncertainty"] - 1)
            u_raw = _clamp_int(round(u * 100.0) if math.isfinite(u) else u_max, 0, u_max)
        state = str(out.state)
        state_raw = self._state_raw.get(state)
        if state_raw is None:
            log.warning("state %r has no DBC value; sent as 'unknown'", state)
            state_raw = self._state_raw["unknown"]
        raw = {
            "heading": self._angle_raw("heading", out.heading_deg),
            "true_heading": self._angle_raw("true_heading", out.true_heading_deg),
            "uncertainty": u_raw,
            "state": state_raw,
            "heading_valid": int(heading_ok),
            "level_assumed": int(bool(out.level_assumed)),
            "counter": out.seq % 256,
        }
        if self._heading_disturbed:  # a DBC written before the signal has no bit for it
            raw["disturbed"] = int(bool(out.disturbed))
        return self._frame(message, raw, out.t_s)

    def encode_compensated(self, out: HeadingOutput) -> can.Message | None:
        """The CompensatedField frame, or None when the output has no field.

        Components are 0.01 per bit, clamped to the DBC range with ``saturated``
        set when any was clamped; a non-finite component gives None (logged).
        units: "uT" -> 0, "raw" -> 1, anything else -> 3 "other".
        """
        if out.field is None:
            return None
        if not all(math.isfinite(v) for v in out.field):
            log.warning("compensated field %r is not finite; frame not sent", out.field)
            return None
        message = self._messages["compensated"]
        raw: dict[str, int] = {}
        saturated = False
        for name, value in zip(_VECTOR_SIGNALS["compensated"], out.field, strict=True):
            raw[name], clamped = self._raw_signed(message, name, float(value))
            saturated |= clamped
        raw["counter"] = out.seq % 256
        raw["saturated"] = int(saturated)
        raw["units"] = self._unit_raw.get(out.units, self._unit_raw["other"])
        return self._frame(message, raw, out.t_s)


# --------------------------------------------------------------------------- rate limiter


class RateLimiter:
    """Lets events through at most at ``rate_hz`` on average (0 = all of them).

    Driven by the caller's clock (e.g. the sample time t_s), so it works the
    same live and in replay. Deadlines advance by whole periods, so jitter in the
    input does not lower the output rate; after a gap or a clock step backwards
    it restarts.
    """

    def __init__(self, rate_hz: float) -> None:
        if not (math.isfinite(rate_hz) and rate_hz >= 0):
            raise ValueError(f"rate_hz must be >= 0, got {rate_hz!r}")
        self.period_s = 1.0 / rate_hz if rate_hz > 0 else 0.0
        self._next: float | None = None

    def allow(self, t_s: float) -> bool:
        """True when an event at time t_s [s] may pass."""
        if self.period_s == 0.0:
            return True
        nxt = self._next
        if nxt is None or t_s < nxt - self.period_s or t_s >= nxt + self.period_s:
            self._next = t_s + self.period_s  # first event, gap, or clock went backwards
            return True
        if t_s >= nxt:
            self._next = nxt + self.period_s
            return True
        return False


# --------------------------------------------------------------------------- link


def open_bus(settings: CanSettings) -> can.BusABC:
    """Open the bus described by ``settings`` (config files and env ignored).

    Raises can.CanInterfaceNotImplementedError for an unknown interface (with
    ``ignore_config=True`` python-can itself raises a bare NotImplementedError),
    or the interface's own error (CanInitializationError, OSError, ...).
    """
    kwargs: dict[str, Any] = dict(settings.bus_options)
    if settings.bitrate is not None:
        kwargs["bitrate"] = settings.bitrate
    try:
        return can.Bus(
            interface=settings.interface,
            channel=settings.channel,
            ignore_config=True,
            receive_own_messages=settings.receive_own_messages,
            **kwargs,
        )
    except can.CanError:
        raise
    except NotImplementedError as exc:
        raise can.CanInterfaceNotImplementedError(
            f"{exc} (known: {', '.join(sorted(can.interfaces.VALID_INTERFACES))})"
        ) from exc


#: Error class bit of a SocketCAN error frame's id: the controller went bus-off
#: (linux/can/error.h CAN_ERR_BUSOFF).
CAN_ERR_BUSOFF = 0x40

SampleCallback = Callable[[Sample], None]
BadFrameCallback = Callable[["FrameError", "can.Message | None"], None]


class CanLink:
    """One CAN bus, a receive thread and a send path that survive bus errors.

    ``start(on_sample, on_bad)`` runs the receive thread: every frame is decoded
    with the codec; samples go to ``on_sample``, unusable frames to
    ``on_bad(error, msg)`` with the :class:`FrameError` (its ``reason`` to count by).
    Frames of DBC messages that are not inputs are counted as ``frames_ignored``.
    Callback exceptions are logged and counted (``callback_errors``).

    An error frame reporting bus-off (SocketCAN's CAN_ERR_BUSOFF) counts
    ``bus_off_frames`` (and is a bad frame, reason "error frame", as every error
    frame). A ``can.CanError`` or ``OSError`` from recv or send counts ``bus_errors``;
    the bus is shut down and reopened by the receive thread (or by ``send`` when
    no thread runs) after the backoff delay. ``reconnects`` counts successful
    reopenings, ``reconnect_failures`` failed ones, ``outage_s`` the total time
    without a bus [s]. The first open (``open()``/``__enter__``/``start``)
    raises on failure, so configuration errors surface at once.

    ``stop()`` ends the receive thread (within about recv_timeout_s); ``close()``
    also shuts the bus down. As a context manager: open on enter, close on exit.
    """

    def __init__(
        self,
        settings: CanSettings,
        codec: CanCodec | None = None,
        *,
        bus_factory: Callable[[CanSettings], can.BusABC] | None = None,
    ) -> None:
        self.settings = settings
        self.codec = codec if codec is not None else CanCodec.from_settings(settings)
        self._bus_factory = bus_factory if bus_factory is not None else open_bus
        self.heading_limiter = RateLimiter(settings.heading_rate_hz)
        self._lock = threading.Lock()
        self._bus: can.BusABC | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._delay_s = settings.reconnect_delay_s
        self._next_attempt = 0.0  # monotonic time of the next reopen attempt
        self._outage_since: float | None = None  # monotonic start of the current outage
        self._warned_reasons: set[str] = set()
        self._counters: dict[str, Any] = {
            "frames_in": 0,
            "frames_bad_by_reason": {},
            "frames_ignored": 0,
            "frames_out": 0,
            "frames_out_dropped": 0,
            "headings_rate_limited": 0,
            "bus_errors": 0,
            "reconnects": 0,
            "reconnect_failures": 0,
            "outage_s": 0.0,
            "callback_errors": 0,
            "bus_off_frames": 0,
        }

    # ----------------------------------------------------------------- lifecycle

    def __enter__(self) -> CanLink:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        """True while a bus is open (False during an outage)."""
        return self._bus is not None

    @property
    def counters(self) -> dict[str, Any]:
        """A snapshot of the counters (outage_s includes a running outage)."""
        with self._lock:
            snap = dict(self._counters)
            snap["frames_bad_by_reason"] = dict(self._counters["frames_bad_by_reason"])
            if self._outage_since is not None:
                snap["outage_s"] += time.monotonic() - self._outage_since
        return snap

    def open(self) -> None:
        """Open the bus if it is not open; raises the interface's error on failure."""
        with self._lock:
            if self._bus is not None:
                return
        bus = self._bus_factory(self.settings)
        with self._lock:
            self._bus = bus
        log.info("CAN bus open: %s %s", self.settings.interface, self.settings.channel)

    def start(self, on_sample: SampleCallback, on_bad: BadFrameCallback) -> None:
        """Open the bus if needed and start the receive thread."""
        if self._thread is not None and self._thread.is_alive():
            raise RuntimeError("CanLink already started")
        self.open()
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._run, args=(on_sample, on_bad), name="magsphere-can-rx", daemon=True
        )
        self._thread.start()

    def stop(self, timeout_s: float | None = None) -> None:
        """Stop the receive thread and wait for it (default: recv_timeout_s + 1 s)."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(self.settings.recv_timeout_s + 1.0 if timeout_s is None else timeout_s)
            if thread.is_alive():
                log.warning("CAN receive thread did not stop in time (blocked in a callback?)")

    def close(self) -> None:
        """Stop the receive thread and shut the bus down."""
        self.stop()
        with self._lock:
            bus, self._bus = self._bus, None
            if self._outage_since is not None:
                self._counters["outage_s"] += time.monotonic() - self._outage_since
                self._outage_since = None
        if bus is not None:
            self._shutdown(bus)

    # ----------------------------------------------------------------- errors, reconnect

    @staticmethod
    def _shutdown(bus: can.BusABC) -> None:
        try:
            bus.shutdown()
        except Exception:  # a broken bus may fail to close; it is dropped anyway
            log.debug("bus shutdown failed", exc_info=True)

    def _bus_failed(self, bus: can.BusABC, exc: BaseException, where: str) -> None:
        """Count the error and drop ``bus`` (once, if it is still the current bus)."""
        now = time.monotonic()
        with self._lock:
            if self._bus is not bus:
                return  # already handled (send and recv both failed on it)
            self._counters["bus_errors"] += 1
            self._bus = None
            self._outage_since = now
            self._next_attempt = now + self._delay_s
            delay = self._delay_s
        log.warning("CAN bus error on %s: %s; reopening in %.2f s", where, exc, delay)
        self._shutdown(bus)

    def _try_reopen(self) -> None:
        """One reopen attempt; on failure the delay doubles (bounded)."""
        try:
            bus = self._bus_factory(self.settings)
        except Exception as exc:  # any interface error: keep trying with backoff
            with self._lock:
                self._counters["reconnect_failures"] += 1
                self._delay_s = min(self._delay_s * 2.0, self.settings.reconnect_max_delay_s)
                self._next_attempt = time.monotonic() + self._delay_s
                delay = self._delay_s
            log.warning("CAN bus reopen failed: %s; next attempt in %.2f s", exc, delay)
            return
        now = time.monotonic()
        with self._lock:
            spare = bus if self._bus is not None else None  # reopened meanwhile elsewhere
            if spare is None:
                self._bus = bus
                self._counters["reconnects"] += 1
                if self._outage_since is not None:
                    self._counters["outage_s"] += now - self._outage_since
                    self._outage_since = None
                # A bus that fails right after reopening keeps the longer delay.
                self._delay_s = min(self._delay_s * 2.0, self.settings.reconnect_max_delay_s)
        if spare is not None:
            self._shutdown(spare)
            return
        log.info("CAN bus reopened: %s %s", self.settings.interface, self.settings.channel)

    # ----------------------------------------------------------------- receive

    def _run(self, on_sample: SampleCallback, on_bad: BadFrameCallback) -> None:
        poll = self.settings.recv_timeout_s
        while not self._stop.is_set():
            bus = self._bus
            if bus is None:
                wait = self._next_attempt - time.monotonic()
                if wait > 0:
                    self._stop.wait(min(wait, poll))
                else:
                    self._try_reopen()
                continue
            try:
                msg = bus.recv(timeout=poll)
            except (can.CanError, OSError) as exc:
                self._bus_failed(bus, exc, "recv")
                continue
            except Exception as exc:  # a driver bug must not kill the thread
                log.exception("unexpected error from bus.recv")
                self._bus_failed(bus, exc, "recv")
                continue
            self._delay_s = self.settings.reconnect_delay_s  # bus works: reset backoff
            if msg is not None:
                self._handle(msg, on_sample, on_bad)

    def _handle(
        self, msg: can.Message, on_sample: SampleCallback, on_bad: BadFrameCallback
    ) -> None:
        with self._lock:
            self._counters["frames_in"] += 1
            if msg.is_error_frame and msg.arbitration_id & CAN_ERR_BUSOFF:
                self._counters["bus_off_frames"] += 1  # the controller went bus-off
        try:
            sample = self.codec.decode(msg)
        except FrameError as exc:
            with self._lock:
                by_reason = self._counters["frames_bad_by_reason"]
                by_reason[exc.reason] = by_reason.get(exc.reason, 0) + 1
            if exc.reason not in self._warned_reasons:
                self._warned_reasons.add(exc.reason)
                log.warning("bad CAN frame (further ones of this kind at debug): %s", exc)
            else:
                log.debug("bad CAN frame: %s", exc)
            self._call(on_bad, exc, msg)
            return
        if sample is None:
            with self._lock:
                self._counters["frames_ignored"] += 1
            return
        self._call(on_sample, sample)

    def _call(self, callback: Callable[..., None], *args: Any) -> None:
        try:
            callback(*args)
        except Exception:  # the receive thread outlives any callback bug
            with self._lock:
                self._counters["callback_errors"] += 1
            log.exception("CAN callback %r failed", callback)

    # ----------------------------------------------------------------- send

    def send(self, msg: can.Message) -> bool:
        """Send one frame; False (counted in frames_out_dropped) when the bus is
        down or the send failed (a failed send also counts a bus error)."""
        bus = self._bus
        if bus is None and (self._thread is None or not self._thread.is_alive()):
            if time.monotonic() >= self._next_attempt:
                self._try_reopen()  # nobody else will
            bus = self._bus
        if bus is None:
            with self._lock:
                self._counters["frames_out_dropped"] += 1
            return False
        try:
            bus.send(msg, timeout=self.settings.send_timeout_s)
        except (can.CanError, OSError) as exc:
            with self._lock:
                self._counters["frames_out_dropped"] += 1
            self._bus_failed(bus, exc, "send")
            return False
        with self._lock:
            self._counters["frames_out"] += 1
        self._delay_s = self.settings.reconnect_delay_s  # bus works: reset backoff
        return True

    def publish(self, out: HeadingOutput) -> bool:
        """Send the Heading (and CompensatedField, when there is a field) frames
        for one output, rate limited to heading_rate_hz on out.t_s. True when
        the Heading frame went out."""
        if not self.heading_limiter.allow(out.t_s):
            with self._lock:
                self._counters["headings_rate_limited"] += 1
            return False
        sent = self.send(self.codec.encode_heading(out))
        comp = self.codec.encode_compensated(out)
        if comp is not None:
            self.send(comp)
        return sent


# --------------------------------------------------------------------------- logs


def _log_suffix(path: Path) -> str:
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes and suffixes[-1] == ".gz":
        suffixes = suffixes[:-1]
    return suffixes[-1] if suffixes else ""


def _describe(exc: BaseException) -> str:
    """``module.Type: text`` for an exception from a log reader (zlib.error, ...)."""
    kind = type(exc)
    name = kind.__qualname__
    if kind.__module__ != "builtins":
        name = f"{kind.__module__}.{name}"
    return f"{name}: {exc}" if str(exc) else name


def read_log(path: str | os.PathLike[str]) -> Iterator[can.Message]:
    """The frames of a log file, in file order (format by suffix, via can.LogReader).

    Supported: candump ``.log``, ``.asc`` (timestamps relative to the file start),
    ``.blf``, ``.csv``, ``.trc``, each optionally gzipped (``.log.gz``).

    Every frame that can be read is yielded first. Then, if the reader failed
    part way or the file is shorter than its BLF header says, iteration ends by
    raising FrameError with reason ``"truncated log"`` (file cut short) or
    ``"corrupt log"`` (unparsable content), naming the file and the number of
    frames read. FileNotFoundError and an unsupported suffix (ValueError) are
    raised at the first ``next()``.
    """
    p = Path(path)
    suffix = _log_suffix(p)
    if suffix not in can.io.MESSAGE_READERS:
        raise ValueError(
            f"{p}: unsupported log format {suffix or '(no suffix)'!r}; "
            f"use one of {', '.join(sorted(can.io.MESSAGE_READERS))}"
        )
    if not p.is_file():
        raise FileNotFoundError(f"{p}: log file not found")
    size = p.stat().st_size
    try:
        reader = can.LogReader(p)
    except Exception as exc:  # readers raise struct.error, BLFParseError, ValueError, ...
        short = suffix == ".blf" and size < _BLF_HEADER_SIZE
        reason = REASON_TRUNCATED_LOG if short else REASON_CORRUPT_LOG
        detail = _describe(exc)
        raise FrameError(reason, f"{p}: cannot read the header ({size} bytes): {detail}") from None
    declared = getattr(reader, "file_size", 0) if isinstance(reader, can.BLFReader) else 0
    cut = p.suffix.lower() == ".blf" and declared > _BLF_HEADER_SIZE and size < declared
    count = 0
    error: Exception | None = None
    frames = iter(reader)
    try:
        while True:
            try:
                msg = next(frames)
            except StopIteration:
                break
            except Exception as exc:  # any parse failure ends the file, reported below
                error = exc
                break
            count += 1
            yield msg
    finally:
        try:
            reader.stop()
        except Exception:
            log.debug("closing log reader failed", exc_info=True)
    if cut:
        raise FrameError(
            REASON_TRUNCATED_LOG,
            f"{p}: file has {size} bytes, its BLF header says {declared}; "
            f"{count} frames read before the cut",
        )
    if error is not None:
        raise FrameError(
            REASON_CORRUPT_LOG,
            f"{p}: reading stopped after {count} frames: {_describe(error)}",
        )


def samples_from_log(
    path: str | os.PathLike[str], codec: CanCodec
) -> Iterator[tuple[float, Sample | None, FrameError | None]]:
    """``(t_s, sample, None)`` per usable frame and ``(t_s, None, error)`` per
    unusable one (a :class:`FrameError`: count by its ``reason``), in file order;
    frames of non-input DBC messages are skipped.

    A truncated or corrupt file does not raise: the last record is then
    ``(t_last, None, error)`` with reason ``TRUNCATED_LOG`` or ``CORRUPT_LOG`` and
    t_last the timestamp of the last frame read (NaN when none was).
    """
    frames = read_log(path)
    t_last = math.nan
    while True:
        try:
            msg = next(frames)
        except StopIteration:
            return
        except FrameError as exc:
            log.warning("%s", exc)
            yield (t_last, None, exc)
            return
        t_last = msg.timestamp
        try:
            sample = codec.decode(msg)
        except FrameError as exc:
            yield (msg.timestamp, None, exc)
            continue
        if sample is not None:
            yield (msg.timestamp, sample, None)
