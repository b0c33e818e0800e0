"""Sans-I/O codec of the serial link between the Raspberry Pi host and the ESP32 controller.

The protocol is specified in ``docs/esp32-protocol.md`` (written so that the firmware can be
implemented from it alone); this module is its reference implementation, for both ends:

* :class:`HostCodec`: the Raspberry Pi. ``send(Command | Heartbeat | Config) -> bytes``;
  ``receive_data`` / ``next_event`` give :class:`Telemetry`, :class:`Ack`, :class:`Nack`,
  :class:`Boot` and :class:`ErrorEvent`.
* :class:`DeviceCodec`: the ESP32 side, for the simulated controller. ``send(Telemetry | Ack |
  Nack | Boot) -> bytes``; events :class:`Command`, :class:`Heartbeat`, :class:`Config`,
  :class:`ErrorEvent`.

In short: every frame is ``type (u8) | seq (u8) | payload | CRC-16/CCITT-FALSE (u16 LE)``,
COBS-encoded and sent between two ``0x00`` delimiters; numbers are little-endian, floats IEEE
754 float32. A bad frame is counted in ``errors`` by kind and reported as an
:class:`ErrorEvent`; decoding goes on at the next ``0x00``. Error kinds: ``too_long``,
``bad_cobs``, ``short_frame``, ``bad_crc``, ``unknown_type``, ``wrong_direction``,
``bad_length``. Each codec numbers its own frames (``seq`` 0..255, wrapping) and counts gaps in
the peer's numbering in ``frames_lost``.

Standard library only; no I/O.
"""

from __future__ import annotations

import enum
import math
import struct
from collections import Counter, deque
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, ClassVar

__all__ = [
    "DEFAULT_LOW_BATTERY_MV",
    "DEFAULT_TELEMETRY_PERIOD_MS",
    "DEFAULT_TIMEOUT_MS",
    "MAX_FRAME_BYTES",
    "PROTOCOL_VERSION",
    "Ack",
    "Boot",
    "Command",
    "Config",
    "DeviceCodec",
    "ErrorEvent",
    "Fault",
    "Heartbeat",
    "HostCodec",
    "LocalProtocolError",
    "MsgType",
    "Nack",
    "NackReason",
    "RemoteProtocolError",
    "Telemetry",
    "cobs_decode",
    "cobs_encode",
    "command_problem",
    "config_problem",
    "crc16_ccitt_false",
    "decode_frame",
    "encode_frame",
    "encode_message",
]

PROTOCOL_VERSION = 1
DEFAULT_TIMEOUT_MS = 1000
DEFAULT_TELEMETRY_PERIOD_MS = 100  # 10 Hz
DEFAULT_LOW_BATTERY_MV = 13200
MAX_FRAME_BYTES = 64  # decoded: type + seq + payload + CRC
_MAX_ENCODED = MAX_FRAME_BYTES + 1  # COBS adds one byte per 254 (frames are shorter)

TIMEOUT_MS_RANGE = (100, 60000)
TELEMETRY_PERIOD_MS_RANGE = (10, 10000)
LOW_BATTERY_MV_RANGE = (1000, 60000)


class LocalProtocolError(ValueError):
    """This side tried to send a message the protocol does not allow (our bug)."""


class RemoteProtocolError(ValueError):
    """The other side sent a frame that is not the protocol; codecs count it and go on."""

    def __init__(self, kind: str, detail: str = "", msg_type: int | None = None,
                 seq: int | None = None) -> None:
        super().__init__(f"{kind}: {detail}" if detail else kind)
        self.kind = kind
        self.detail = detail
        self.msg_type = msg_type
        self.seq = seq


class MsgType(enum.IntEnum):
    """Message type byte: bit 7 clear host -> ESP32, set ESP32 -> host."""

    COMMAND = 0x01
    HEARTBEAT = 0x02
    CONFIG = 0x03
    TELEMETRY = 0x81
    ACK = 0x82
    NACK = 0x83
    BOOT = 0x84


class Fault(enum.IntFlag):
    """TELEMETRY ``faults`` bits; bits 6..15 are reserved (sent as 0)."""

    COMMAND_TIMEOUT = 1 << 0
    LEAK = 1 << 1
    LOW_BATTERY = 1 << 2
    IMU_FAULT = 1 << 3
    DEPTH_SENSOR_FAULT = 1 << 4
    THRUSTER_FAULT = 1 << 5


class NackReason(enum.IntEnum):
    BAD_LENGTH = 1
    OUT_OF_RANGE = 2
    UNKNOWN_TYPE = 3
    BAD_VALUE = 4


# -- messages -----------------------------------------------------------------------------------
# ``seq`` None: the sending codec numbers the frame; decoded messages always carry their seq.


@dataclass(frozen=True, slots=True)
class Command:
    """Host -> ESP32: surge force, absolute compass heading, absolute depth (0 = surface)."""

    surge_n: float
    heading_rad: float
    depth_m: float = 0.0
    seq: int | None = None


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """Host -> ESP32: keep the last command alive (does not clear COMMAND_TIMEOUT)."""

    seq: int | None = None


@dataclass(frozen=True, slots=True)
class Config:
    """Host -> ESP32: settings; 0 leaves a setting unchanged. Answered by ACK or NACK."""

    timeout_ms: int = 0
    telemetry_period_ms: int = 0
    low_battery_mv: int = 0
    seq: int | None = None


@dataclass(frozen=True, slots=True)
class Telemetry:
    """ESP32 -> host, every telemetry period. NaN in a float means not available."""

    uptime_ms: int
    heading_rad: float
    depth_m: float
    thrust_left_n: float
    thrust_right_n: float
    thrust_vertical_n: float
    battery_v: float
    faults: int
    last_cmd_seq: int
    seq: int | None = None

    @property
    def surge_thrust_n(self) -> float:
        """Total horizontal thrust (``VehicleState.thrust_n``)."""
        return self.thrust_left_n + self.thrust_right_n

    @property
    def fault_flags(self) -> Fault:
        return Fault(self.faults & 0x3F)


@dataclass(frozen=True, slots=True)
class Ack:
    """ESP32 -> host: CONFIG ``ref_seq`` applied; the settings now in force."""

    ref_seq: int
    timeout_ms: int
    telemetry_period_ms: int
    low_battery_mv: int
    seq: int | None = None


@dataclass(frozen=True, slots=True)
class Nack:
    """ESP32 -> host: frame ``ref_seq`` of type ``ref_type`` rejected for ``reason``."""

    ref_type: int
    ref_seq: int
    reason: int
    seq: int | None = None


@dataclass(frozen=True, slots=True)
class Boot:
    """ESP32 -> host: sent once after every reset, with the settings in force (defaults)."""

    protocol_version: int
    fw_major: int
    fw_minor: int
    fw_patch: int
    reset_reason: int
    timeout_ms: int
    telemetry_period_ms: int
    low_battery_mv: int
    seq: int | None = None


@dataclass(frozen=True, slots=True)
class ErrorEvent:
    """A dropped frame. ``line``: its bytes as received (between the delimiters).

    ``msg_type`` / ``seq`` are known for the kinds found after the CRC check
    (``unknown_type``, ``wrong_direction``, ``bad_length``), so that the ESP32 can NACK them.
    """

    kind: str
    line: bytes
    detail: str = ""
    msg_type: int | None = None
    seq: int | None = None


HostMessage = Command | Heartbeat | Config
DeviceMessage = Telemetry | Ack | Nack | Boot
Message = HostMessage | DeviceMessage

_LAYOUT: dict[MsgType, tuple[type[Any], struct.Struct]] = {
    MsgType.COMMAND: (Command, struct.Struct("<fff")),
    MsgType.HEARTBEAT: (Heartbeat, struct.Struct("<")),
    MsgType.CONFIG: (Config, struct.Struct("<HHH")),
    MsgType.TELEMETRY: (Telemetry, struct.Struct("<IffffffHB")),
    MsgType.ACK: (Ack, struct.Struct("<BHHH")),
    MsgType.NACK: (Nack, struct.Struct("<BBB")),
    MsgType.BOOT: (Boot, struct.Struct("<BBBBBHHH")),
}
_TYPE_OF: dict[type[Any], MsgType] = {cls: t for t, (cls, _s) in _LAYOUT.items()}


# -- CRC and COBS -------------------------------------------------------------------------------


def _crc_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) if c & 0x8000 else (c << 1)
        table.append(c & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16_ccitt_false(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, xorout 0. '123456789' ->
    0x29B1."""
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]
    return crc


def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing: the result holds no 0x00."""
    out = bytearray(b"\x00")
    code_at, code = 0, 1
    last = len(data) - 1
    for i, b in enumerate(data):
        if b:
            out.append(b)
            code += 1
        if not b or (code == 0xFF and i < last):
            out[code_at] = code
            code_at, code = len(out), 1
            out.append(0)
    out[code_at] = code
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Inverse of :func:`cobs_encode`; raises RemoteProtocolError (``bad_cobs``)."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        if code == 0:
            raise RemoteProtocolError("bad_cobs", f"zero byte at {i}")
        end = i + code
        if end > n:
            raise RemoteProtocolError("bad_cobs", f"block of {code - 1} bytes at {i} runs past "
                                                  f"the frame's {n} bytes")
        block = data[i + 1:end]
        if 0 in block:
            raise RemoteProtocolError("bad_cobs", "zero byte inside a block")
        out += block
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


# -- frames --------------------------------------------------------------------------------------


def _u(name: str, v: int, bits: int) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < (1 << bits):
        raise LocalProtocolError(f"{name} = {v!r} is not a u{bits}")


def encode_frame(msg_type: int, seq: int, payload: bytes) -> bytes:
    """``0x00 | COBS(type | seq | payload | CRC16 LE) | 0x00``."""
    _u("type", msg_type, 8)
    _u("seq", seq, 8)
    body = bytes((msg_type, seq)) + payload
    if len(body) + 2 > MAX_FRAME_BYTES:
        raise LocalProtocolError(f"frame of {len(body) + 2} bytes > {MAX_FRAME_BYTES}")
    body += struct.pack("<H", crc16_ccitt_false(body))
    return b"\x00" + cobs_encode(body) + b"\x00"


def _payload(msg: Message) -> bytes:
    t = _TYPE_OF.get(type(msg))
    if t is None:
        raise LocalProtocolError(f"not an ESP32 link message: {msg!r}")
    layout = _LAYOUT[t][1]
    if isinstance(msg, Command):
        for name in ("surge_n", "heading_rad", "depth_m"):
            v = getattr(msg, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise LocalProtocolError(f"COMMAND {name} = {v!r} is not a finite number")
            if abs(v) > 3.4e38:
                raise LocalProtocolError(f"COMMAND {name} = {v!r} overflows float32")
        if msg.depth_m < 0:
            raise LocalProtocolError(f"COMMAND depth_m = {msg.depth_m} is above the surface")
        return layout.pack(msg.surge_n, msg.heading_rad, msg.depth_m)
    if isinstance(msg, Config):
        problem = config_problem(msg)
        if problem is not None:
            raise LocalProtocolError(f"CONFIG {problem}")
    values = [getattr(msg, f) for f in msg.__dataclass_fields__ if f != "seq"]
    try:
        return layout.pack(*values)
    except (struct.error, TypeError, OverflowError) as e:
        raise LocalProtocolError(f"{t.name}: {e}") from e


def encode_message(msg: Message, seq: int) -> bytes:
    """One message as a delimited frame with sequence number ``seq`` (``msg.seq`` ignored)."""
    payload = _payload(msg)  # raises LocalProtocolError for a non-message
    return encode_frame(_TYPE_OF[type(msg)], seq, payload)


def decode_frame(line: bytes) -> Message:
    """One frame's bytes (between the 0x00 delimiters) as a message, direction not checked.

    Raises RemoteProtocolError naming the kind of damage.
    """
    if len(line) > _MAX_ENCODED:
        raise RemoteProtocolError("too_long", f"{len(line)} bytes > {_MAX_ENCODED}")
    frame = cobs_decode(line)
    if len(frame) < 4:
        raise RemoteProtocolError("short_frame", f"{len(frame)} bytes, at least 4")
    body, (crc,) = frame[:-2], struct.unpack("<H", frame[-2:])
    got = crc16_ccitt_false(body)
    if got != crc:
        raise RemoteProtocolError("bad_crc", f"frame says {crc:04X}, computed {got:04X}")
    t_byte, seq, payload = body[0], body[1], body[2:]
    try:
        t = MsgType(t_byte)
    except ValueError:
        raise RemoteProtocolError("unknown_type", f"type {t_byte:#04x}", t_byte, seq) from None
    cls, layout = _LAYOUT[t]
    if len(payload) != layout.size:
        raise RemoteProtocolError(
            "bad_length", f"{t.name} payload of {len(payload)} bytes, expected {layout.size}",
            t_byte, seq,
        )
    return cls(*layout.unpack(payload), seq=seq)


def config_problem(cfg: Config) -> str | None:
    """Why the ESP32 must NACK (OUT_OF_RANGE) this CONFIG, or None if it is acceptable."""
    for name, (lo, hi) in (("timeout_ms", TIMEOUT_MS_RANGE),
                           ("telemetry_period_ms", TELEMETRY_PERIOD_MS_RANGE),
                           ("low_battery_mv", LOW_BATTERY_MV_RANGE)):
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, int) or (v != 0 and not lo <= v <= hi):
            return f"{name} = {v!r} is neither 0 (unchanged) nor in {lo}..{hi}"
    return None


def command_problem(cmd: Command) -> str | None:
    """Why the ESP32 must NACK (BAD_VALUE) this COMMAND, or None if it is acceptable."""
    for name in ("surge_n", "heading_rad", "depth_m"):
        if not math.isfinite(getattr(cmd, name)):
            return f"{name} is not finite"
    if cmd.depth_m < 0:
        return "depth_m is negative"
    return None


# -- stream codecs -------------------------------------------------------------------------------


class _FrameStream:
    """0x00-delimited frames in, messages / ErrorEvents out; messages in, frames out."""

    _receives: ClassVar[frozenset[MsgType]]
    _sends: ClassVar[frozenset[MsgType]]
    _rx_direction: ClassVar[int]  # bit 7 of the types this side receives

    def __init__(self) -> None:
        self.errors: Counter[str] = Counter()
        self.frames_lost = 0
        self._buf = bytearray()
        self._skipping = False
        self._out: deque[Any] = deque()
        self._tx_seq = 0
        self._rx_seq: int | None = None

    def receive_data(self, data: bytes) -> None:
        for i, chunk in enumerate(data.split(b"\x00")):
            if i:
                self._delimiter()
            if chunk and not self._skipping:
                if len(self._buf) + len(chunk) > _MAX_ENCODED:
                    line = bytes((self._buf + chunk)[:_MAX_ENCODED])
                    self._error(RemoteProtocolError(
                        "too_long", f"no 0x00 within {_MAX_ENCODED} bytes"), line)
                    self._buf.clear()
                    self._skipping = True
                else:
                    self._buf += chunk

    def next_event(self) -> Any:
        return self._out.popleft() if self._out else None

    def _events(self) -> Iterator[Any]:
        while self._out:
            yield self._out.popleft()

    def _send(self, msg: Message) -> bytes:
        t = _TYPE_OF.get(type(msg))
        if t is None or t not in self._sends:
            raise LocalProtocolError(f"{type(msg).__name__} is not sent from this side")
        seq = self._tx_seq if msg.seq is None else msg.seq
        frame = encode_frame(t, seq, _payload(msg))
        self._tx_seq = (seq + 1) & 0xFF
        return frame

    def _error(self, e: RemoteProtocolError, line: bytes) -> None:
        self.errors[e.kind] += 1
        self._out.append(ErrorEvent(e.kind, line, e.detail, e.msg_type, e.seq))

    def _delimiter(self) -> None:
        line = bytes(self._buf)
        self._buf.clear()
        if self._skipping:
            self._skipping = False
            return
        if not line:
            return  # back-to-back delimiters
        try:
            msg = decode_frame(line)
            t = _TYPE_OF[type(msg)]
            if t not in self._receives:
                raise RemoteProtocolError(
                    "wrong_direction", f"{t.name} is not sent to this side", t, msg.seq
                )
        except RemoteProtocolError as e:
            if e.msg_type is not None and (e.msg_type & 0x80) != self._rx_direction:
                e = RemoteProtocolError("wrong_direction", e.detail, e.msg_type, e.seq)
            self._error(e, line)
            return
        assert msg.seq is not None
        if t is MsgType.BOOT:
            self._rx_seq = None
        if self._rx_seq is not None:
            self.frames_lost += (msg.seq - self._rx_seq - 1) & 0xFF
        self._rx_seq = msg.seq
        self._out.append(msg)


class HostCodec(_FrameStream):
    """The Raspberry Pi's end: sends COMMAND / HEARTBEAT / CONFIG, receives the rest."""

    _receives = frozenset((MsgType.TELEMETRY, MsgType.ACK, MsgType.NACK, MsgType.BOOT))
    _sends = frozenset((MsgType.COMMAND, MsgType.HEARTBEAT, MsgType.CONFIG))
    _rx_direction = 0x80

    def send(self, msg: HostMessage) -> bytes:
        """The frame of ``msg``, numbered by this codec unless ``msg.seq`` is set."""
        return self._send(msg)

    @property
    def next_seq(self) -> int:
        """The seq the next :meth:`send` without an explicit seq will use (match ACKs)."""
        return self._tx_seq

    def next_event(self) -> DeviceMessage | ErrorEvent | None:
        return super().next_event()

    def events(self) -> Iterator[DeviceMessage | ErrorEvent]:
        return self._events()


class DeviceCodec(_FrameStream):
    """The ESP32's end (for the simulated controller): sends TELEMETRY / ACK / NACK / BOOT."""

    _receives = frozenset((MsgType.COMMAND, MsgType.HEARTBEAT, MsgType.CONFIG))
    _sends = frozenset((MsgType.TELEMETRY, MsgType.ACK, MsgType.NACK, MsgType.BOOT))
    _rx_direction = 0x00

    def send(self, msg: DeviceMessage) -> bytes:
        return self._send(msg)

    def next_event(self) -> HostMessage | ErrorEvent | None:
        return super().next_event()

    def events(self) -> Iterator[HostMessage | ErrorEvent]:
        return self._events()

