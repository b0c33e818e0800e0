"""Sans-I/O codec of the EvoLogics S2C modems' AT command interface, command and data mode.

Host -> modem commands end with ``\\n``; modem -> host lines end with ``\\r\\n`` (a bare ``\\n`` is
accepted too). Broadcast address: ``255`` (:data:`BROADCAST`). Instant messages carry 1 to 64
bytes (:data:`MAX_IM_BYTES`).

=====================================  =============================  =============================
host -> modem                          command                        synchronous answer
=====================================  =============================  =============================
``AT*SENDIM,<len>,<dest>,ack|noack,``  :class:`SendIm`                ``OK`` (then, later,
``<data>``                                                            ``DELIVEREDIM`` / ``FAILEDIM``
                                                                      if ``ack``)
``AT?T``                               :class:`QueryPropagationTime`  an integer: microseconds
``AT?AL``                              :class:`QueryAddress`          an integer: the address
``AT!AL<n>``                           :class:`SetAddress`            ``OK``
``AT*SENDPBM,<len>,<dest>,<data>``     :class:`SendPbm`               ``OK`` (the piggy-back message
                                                                      rides the modem's next
                                                                      acknowledgement to ``dest``)
=====================================  =============================  =============================

Data mode
=========

An S2C in data mode (its default, and what EvoLogics' own framework, ``evins``, speaks:
``src/role_at.erl``) sends raw bytes acoustically and takes AT commands only behind the
escape ``+++``: the host writes ``+++AT...\n``; the modem frames every line it sends as
``+++AT<command>:<len>:<body>\r\n``, ``<command>`` the command a synchronous answer answers
(``+++AT*SENDIM:2:OK``, ``+++AT?T:4:1234``) and empty for a notification
(``+++AT:45:RECVIM,6,2,3,ack,221305,-49,189,0.0026,<6 raw bytes>``), ``<len>`` the bytes of
``<body>``. The host codec reads both modes at once (a frame starts with ``+`` where a line
starts; command-mode lines never do) and writes ``+++`` before each command when built with
``data_mode=True``; the device codec strips the escape and notes that the host used it.

Any command may instead be answered ``BUSY <reason>`` or ``ERROR <reason>``.

=========================================================  ====================================
modem -> host line                                         event
=========================================================  ====================================
``OK``                                                     :class:`Ok`
``BUSY <reason>``                                          :class:`Busy`
``ERROR <reason>``                                         :class:`Error`
``DELIVEREDIM,<dest>``                                     :class:`DeliveredIm`
``FAILEDIM,<dest>``                                        :class:`FailedIm`
``RECVIM,[p<pid>,]<len>,<src>,<dst>,ack|noack,``           :class:`RecvIm`
``<duration_us>,<rssi>,<integrity>,<velocity>,<data>``
``RECVPBM,<len>,<src>,<dst>,<duration_us>,<rssi>,``         :class:`RecvPbm`
``<integrity>,<velocity>,<data>``
``ERROR EFAULT`` / ``ERROR OVERLOAD``                       :class:`Fault` (asynchronous: it
                                                           answers no command, as ``evins``
                                                           reads it)
``<integer>``                                              :class:`PropagationTime` or
                                                           :class:`Address`, whichever query is
                                                           pending
another upper-case keyword line (``SENDEND,...``)          :class:`UnknownLine`, counted in
                                                           ``unknown`` (not an error)
=========================================================  ====================================

State
=====

The S2C answers every command with exactly one synchronous line (``OK``, ``BUSY``, ``ERROR``,
or the integer of a query) and reports deliveries and receptions asynchronously. The answers to
``AT?T`` and ``AT?AL`` are bare integers, so :class:`S2CCodec` keeps a FIFO of the commands sent
through :meth:`S2CCodec.send` that await their synchronous answer (``pending``); each ``OK`` /
``BUSY`` / ``ERROR`` / integer pops its head and names it in the event's ``command``. An integer
with no query at the head is ``unexpected_answer``. A driver that gives up waiting (timeout,
modem reset) calls :meth:`S2CCodec.clear_pending`.

``RECVIM`` data is raw bytes and may contain ``\\r\\n`` and commas: after the 9th comma the
parser takes exactly ``<len>`` bytes, then expects ``\\r\\n``. The line machine, per byte:

========  =======================  ============================================================
state     input                    action
========  =======================  ============================================================
LINE      ``\\n``                   handle the line (trailing ``\\r`` dropped; empty: ignored)
LINE      ``,`` completing a       parse the header: valid -> DATA (``len`` bytes); invalid ->
          ``RECVIM`` header         report ``bad_header``, SKIP
LINE      line > ``max_line``      report ``too_long``, SKIP
DATA      ``len`` bytes            TRAILER
TRAILER   ``\\r\\n`` (or ``\\n``)     emit :class:`RecvIm`, LINE
TRAILER   anything else            report ``bad_length`` (the data did not end where ``len``
                                   said), SKIP
SKIP      ``\\n``                   LINE
========  =======================  ============================================================

Error kinds (``errors`` keys): ``garbage`` (a line that is not printable or not a keyword; also
junk before ``RECVIM`` on its line), ``too_long``, ``bad_header``, ``bad_length``,
``truncated`` (a ``RECVIM`` line ending before its 9th comma), ``bad_field`` (an unparsable
number in ``DELIVEREDIM`` / ``FAILEDIM``), ``unexpected_answer``.

Mapping to the modem keys (``docs/keys.md``)
============================================

* ``tx/ping {dst}`` -> ``AT*SENDIM,<n>,<dst>,ack,<a short probe>``; on ``DELIVEREDIM,<dst>``
  -> ``AT?T``; its :class:`PropagationTime` answer -> ``rx/range {peer: dst, range_m =
  ranging_from_propagation_time(us), travel_time_s = 2 * us * 1e-6, t}`` (S2C gives the ONE-WAY
  time, the key the two-way time; ``t`` is when the peer answered: the ``DELIVEREDIM`` arrival
  minus ``us``). ``FAILEDIM,<dst>`` or no ``DELIVEREDIM`` within ``timeout_s`` -> ``rx/range
  {peer: dst, timeout: true}``. S2C acknowledgements carry no data, so ``tx/reply`` has no
  counterpart in this command set.
* ``tx/unicast {dst, payload}`` -> ``AT*SENDIM,<len>,<dst>,noack,<payload>``;
  ``tx/broadcast {payload}`` -> ``AT*SENDIM,<len>,255,noack,<payload>``.
* ``RECVIM`` -> ``rx/broadcast`` when ``dst`` is 255, else ``rx/unicast``, with ``src`` the
  sender's node name, ``payload`` the data and ``doppler_mps`` = ``velocity_mps``. A ``RECVIM``
  flagged ``ack`` addressed to us is one our modem acknowledged, i.e. a ping it answered ->
  also ``rx/ping {src}``.
* ``status``: ``busy`` from a ``SENDIM``'s ``OK`` until its ``DELIVEREDIM`` / ``FAILEDIM``
  (``ack``) or for the message's airtime (``noack``), then ``idle``; a refused command ->
  ``error`` with ``reason`` ``busy: <reason>`` for ``BUSY`` and ``bad request: <reason>`` for
  ``ERROR``.

Sans-I/O, standard library only. :class:`S2CDevice` is the modem's side of the same protocol,
for fake modems.
"""

from __future__ import annotations

import abc
import re
from collections import Counter, deque
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, ClassVar

from common.protocols.errors import ErrorEvent, LocalProtocolError, RemoteProtocolError

__all__ = [
    "BROADCAST",
    "MAX_IM_BYTES",
    "Address",
    "Busy",
    "DeliveredIm",
    "Error",
    "ErrorEvent",
    "FailedIm",
    "Fault",
    "LocalProtocolError",
    "Ok",
    "PropagationTime",
    "QueryAddress",
    "QueryPropagationTime",
    "RecvIm",
    "RecvPbm",
    "RemoteProtocolError",
    "S2CCodec",
    "S2CDevice",
    "SendIm",
    "SendPbm",
    "SetAddress",
    "UnknownLine",
    "encode_command",
    "encode_reply",
    "frame",
    "ranging_from_propagation_time",
]

BROADCAST = 255
MAX_IM_BYTES = 64


# -- commands (host -> modem) -------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SendIm:
    """``AT*SENDIM``: an instant message of 1..64 bytes to ``dest`` (255 = broadcast)."""

    dest: int
    data: bytes
    ack: bool = False


@dataclass(frozen=True, slots=True)
class QueryPropagationTime:
    """``AT?T``: the one-way propagation time of the last acknowledged message."""


@dataclass(frozen=True, slots=True)
class QueryAddress:
    """``AT?AL``: this modem's address."""


@dataclass(frozen=True, slots=True)
class SetAddress:
    """``AT!AL<n>``: set this modem's address."""

    address: int


@dataclass(frozen=True, slots=True)
class SendPbm:
    """``AT*SENDPBM``: a piggy-back message for ``dest``, sent with the modem's next
    acknowledgement of one of ``dest``'s instant messages."""

    dest: int
    data: bytes


Command = SendIm | QueryPropagationTime | QueryAddress | SetAddress | SendPbm


# -- events (modem -> host) ---------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Ok:
    """``OK``; ``command`` is the pending command it answers (``SENDIM``, ``!AL``...)."""

    command: str | None = None


@dataclass(frozen=True, slots=True)
class Busy:
    reason: str
    command: str | None = None


@dataclass(frozen=True, slots=True)
class Error:
    reason: str
    command: str | None = None


@dataclass(frozen=True, slots=True)
class DeliveredIm:
    dest: int


@dataclass(frozen=True, slots=True)
class FailedIm:
    dest: int


@dataclass(frozen=True, slots=True)
class RecvIm:
    """``RECVIM``; ``velocity_mps`` is the Doppler radial speed, ``duration_us`` the airtime."""

    src: int
    dst: int
    ack: bool
    duration_us: int
    rssi: int
    integrity: int
    velocity_mps: float
    data: bytes


@dataclass(frozen=True, slots=True)
class RecvPbm:
    """``RECVPBM``: a piggy-back message that came with an acknowledgement."""

    src: int
    dst: int
    duration_us: int
    rssi: int
    integrity: int
    velocity_mps: float
    data: bytes


@dataclass(frozen=True, slots=True)
class Fault:
    """``ERROR EFAULT`` / ``ERROR OVERLOAD``: the modem reports a fault of its own."""

    reason: str


@dataclass(frozen=True, slots=True)
class PropagationTime:
    """Answer to ``AT?T``: one-way propagation time in microseconds."""

    us: int


@dataclass(frozen=True, slots=True)
class Address:
    """Answer to ``AT?AL``."""

    address: int


@dataclass(frozen=True, slots=True)
class UnknownLine:
    """A keyword line this codec does not interpret (counted in ``unknown``)."""

    line: bytes


Event = (
    Ok | Busy | Error | DeliveredIm | FailedIm | RecvIm | RecvPbm | Fault | PropagationTime
    | Address | UnknownLine | ErrorEvent
)
DeviceEvent = (
    SendIm | SendPbm | QueryPropagationTime | QueryAddress | SetAddress | UnknownLine
    | ErrorEvent
)
ASYNC_FAULTS = ("EFAULT", "OVERLOAD")


def ranging_from_propagation_time(us: float, sound_speed: float = 1500.0) -> float:
    """Range in metres from the S2C's one-way propagation time in microseconds."""
    if us < 0 or not sound_speed > 0:
        raise ValueError(f"propagation time {us} us / sound speed {sound_speed} m/s")
    return us * 1e-6 * sound_speed


# -- encoding -----------------------------------------------------------------------------------


def _check_address(name: str, v: int, lo: int, hi: int) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise LocalProtocolError(f"{name} = {v!r} not in {lo}..{hi}")


def encode_command(cmd: Command) -> bytes:
    """The bytes of one host command; raises :class:`LocalProtocolError`."""
    if isinstance(cmd, SendIm):
        _check_address("dest", cmd.dest, 1, BROADCAST)
        if not isinstance(cmd.data, bytes | bytearray) or not 1 <= len(cmd.data) <= MAX_IM_BYTES:
            raise LocalProtocolError(
                f"instant message of {len(cmd.data)} bytes, must be 1..{MAX_IM_BYTES}"
            )
        if cmd.ack and cmd.dest == BROADCAST:
            raise LocalProtocolError("a broadcast (dest 255) cannot be acknowledged")
        flag = b"ack" if cmd.ack else b"noack"
        return b"AT*SENDIM,%d,%d,%s,%s\n" % (len(cmd.data), cmd.dest, flag, bytes(cmd.data))
    if isinstance(cmd, QueryPropagationTime):
        return b"AT?T\n"
    if isinstance(cmd, QueryAddress):
        return b"AT?AL\n"
    if isinstance(cmd, SetAddress):
        _check_address("address", cmd.address, 1, BROADCAST - 1)
        return b"AT!AL%d\n" % cmd.address
    if isinstance(cmd, SendPbm):
        _check_address("dest", cmd.dest, 1, BROADCAST - 1)
        if not isinstance(cmd.data, bytes | bytearray) or not 1 <= len(cmd.data) <= MAX_IM_BYTES:
            raise LocalProtocolError(
                f"piggy-back message of {len(cmd.data)} bytes, must be 1..{MAX_IM_BYTES}"
            )
        return b"AT*SENDPBM,%d,%d,%s\n" % (len(cmd.data), cmd.dest, bytes(cmd.data))
    raise LocalProtocolError(f"not an S2C command: {cmd!r}")


_PENDING_NAME = {SendIm: "SENDIM", QueryPropagationTime: "?T", QueryAddress: "?AL",
                 SetAddress: "!AL", SendPbm: "SENDPBM"}
# The command field of a data-mode answer's frame (``+++AT*SENDIM:2:OK``).
FRAME_NAME = {"SENDIM": "*SENDIM", "?T": "?T", "?AL": "?AL", "!AL": "!AL",
              "SENDPBM": "*SENDPBM", "@ZX": "@ZX"}


def frame(line: bytes, command: str = "") -> bytes:
    """One modem line (``encode_reply``'s bytes) as a data-mode frame:
    ``+++AT<command>:<len>:<body>\r\n``; ``command`` empty for a notification."""
    body = line[:-2] if line.endswith(b"\r\n") else line.rstrip(b"\n")
    return b"+++AT%s:%d:%s\r\n" % (command.encode("ascii"), len(body), body)


def _reason(text: str) -> str:
    if any(c in text for c in "\r\n") or not text.isascii():
        raise LocalProtocolError(f"reason {text!r} must be one line of ASCII")
    return text


def encode_reply(ev: Event) -> bytes:
    """What a modem would send for ``ev`` (for fake modems and tests)."""
    if isinstance(ev, Ok):
        return b"OK\r\n"
    if isinstance(ev, Busy):
        return f"BUSY {_reason(ev.reason)}\r\n".encode()
    if isinstance(ev, Error):
        return f"ERROR {_reason(ev.reason)}\r\n".encode()
    if isinstance(ev, DeliveredIm):
        return b"DELIVEREDIM,%d\r\n" % ev.dest
    if isinstance(ev, FailedIm):
        return b"FAILEDIM,%d\r\n" % ev.dest
    if isinstance(ev, RecvIm):
        if not 1 <= len(ev.data) <= MAX_IM_BYTES:
            raise LocalProtocolError(f"instant message of {len(ev.data)} bytes")
        flag = "ack" if ev.ack else "noack"
        head = (
            f"RECVIM,{len(ev.data)},{ev.src},{ev.dst},{flag},{ev.duration_us},{ev.rssi},"
            f"{ev.integrity},{ev.velocity_mps:.4f},"
        )
        return head.encode() + ev.data + b"\r\n"
    if isinstance(ev, RecvPbm):
        if not 1 <= len(ev.data) <= MAX_IM_BYTES:
            raise LocalProtocolError(f"piggy-back message of {len(ev.data)} bytes")
        head = (f"RECVPBM,{len(ev.data)},{ev.src},{ev.dst},{ev.duration_us},{ev.rssi},"
                f"{ev.integrity},{ev.velocity_mps:.4f},")
        return head.encode() + ev.data + b"\r\n"
    if isinstance(ev, Fault):
        return f"ERROR {_reason(ev.reason)}\r\n".encode()
    if isinstance(ev, PropagationTime):
        return b"%d\r\n" % ev.us
    if isinstance(ev, Address):
        return b"%d\r\n" % ev.address
    if isinstance(ev, UnknownLine):
        return ev.line + b"\r\n"
    raise LocalProtocolError(f"no S2C line for {ev!r}")


# -- the line machine shared by both sides -------------------------------------------------------

_LINE, _DATA, _TRAILER, _SKIP, _FRAME_HEAD, _FRAME_BODY, _FRAME_END = range(7)
_LINE_SPECIAL = re.compile(rb"[,\n]")
_INT = re.compile(rb"-?\d+")
_UINT = re.compile(rb"\d+")
_DECIMAL = re.compile(rb"-?(\d+(\.\d*)?|\.\d+)")
_FRAME = re.compile(rb"\+\+\+AT([^:]{0,16}):(\d{1,4}):")
_FRAME_HEAD_MAX = 28  # "+++AT" + a command of up to 16 characters + ":9999:"


def _next_frame(data: bytes) -> int | None:
    """Where a data-mode frame (or the start of one, at the end of ``data``) begins."""
    for i in range(len(data)):
        tail = data[i:i + 5]
        if data[i] == 0x2B and b"+++AT"[:len(tail)] == tail:
            return i
    return None


def _printable(line: bytes) -> bool:
    return all(0x20 <= b <= 0x7E for b in line)


def _uint(text: bytes, name: str, hi: int) -> int:
    if not _UINT.fullmatch(text) or int(text) > hi:
        raise RemoteProtocolError("bad_header", f"{name} = {text[:20]!r}")
    return int(text)


class _LineStream(abc.ABC):
    """Lines ending in ``\\n``; message types whose tail is ``<len>`` raw bytes; data-mode
    frames ``+++AT<command>:<len>:<body>\\r\\n`` around any of them."""

    # prefix -> commas up to the raw data (one more after an optional ``p<pid>,`` field)
    _tails: ClassVar[dict[bytes, int]]
    _line_shape: ClassVar[re.Pattern[bytes]]  # what a well-formed line of this side looks like
    _frames: ClassVar[bool] = False  # this side reads data-mode frames

    def __init__(self, *, max_line: int = 512) -> None:
        if max_line < 32:
            raise ValueError("max_line must be at least 32")
        self.max_line = max_line
        self.errors: Counter[str] = Counter()
        self.unknown: Counter[str] = Counter()
        self._out: deque[Any] = deque()
        self._state = _LINE
        self._buf = bytearray()
        self._data = bytearray()
        self._need = 0
        self._cr = False
        self._header: Any = None
        self._fhead = bytearray()
        self._fbody = bytearray()
        self._fcmd = b""
        self._inner = False
        self.frames = 0  # data-mode frames read
        self.frame_command: str | None = None  # the command field of the frame being read

    def receive_data(self, data: bytes) -> None:
        pos, n = 0, len(data)
        while pos < n:
            st = self._state
            if st == _LINE:
                if (self._frames and not self._inner and not self._buf
                        and data[pos] == 0x2B):  # "+": a data-mode frame starts
                    self._state = _FRAME_HEAD
                    self._fhead.clear()
                    continue
                m = _LINE_SPECIAL.search(data, pos)
                end = n if m is None else m.start()
                if end > pos and not self._append(data[pos:end]):
                    pos = end  # now SKIP; the special byte is SKIP's to look at
                    continue
                if m is None:
                    break
                pos = end + 1
                if data[end] == 0x0A:
                    self._complete_line()
                elif self._append(b","):
                    self._maybe_header()
            elif st == _DATA:
                take = min(self._need, n - pos)
                self._data += data[pos:pos + take]
                self._need -= take
                pos += take
                if self._need == 0:
                    self._state = _TRAILER
                    self._cr = False
            elif st == _TRAILER:
                ch = data[pos]
                pos += 1
                if ch == 0x0D and not self._cr:
                    self._cr = True
                elif ch == 0x0A:
                    self._state = _LINE
                    self._out.append(self._binary(self._header, bytes(self._data)))
                    self._data.clear()
                else:
                    self._error("bad_length", bytes(self._buf) + bytes(self._data),
                                "the data is not followed by the line end")
                    self._data.clear()
                    self._state = _SKIP
                if self._state != _TRAILER:
                    self._buf.clear()
            elif st == _FRAME_HEAD:
                ch = data[pos]
                pos += 1
                self._fhead.append(ch)
                if ch == 0x3A and self._fhead.count(b":") == 2:  # the second ":"
                    fm = _FRAME.fullmatch(bytes(self._fhead))
                    if fm is None:
                        self._error("bad_frame", bytes(self._fhead), "not +++AT<cmd>:<len>:")
                        self._state = _SKIP
                    else:
                        self._fcmd = fm.group(1)
                        self._need = int(fm.group(2))
                        self._fbody.clear()
                        self._state = _FRAME_BODY if self._need else _FRAME_END
                        self._cr = False
                elif ch == 0x0A or len(self._fhead) > _FRAME_HEAD_MAX:
                    self._error("bad_frame", bytes(self._fhead), "not +++AT<cmd>:<len>:")
                    self._state = _LINE if ch == 0x0A else _SKIP
            elif st == _FRAME_BODY:
                take = min(self._need, n - pos)
                self._fbody += data[pos:pos + take]
                self._need -= take
                pos += take
                if self._need == 0:
                    self._state = _FRAME_END
                    self._cr = False
            elif st == _FRAME_END:
                ch = data[pos]
                pos += 1
                if ch == 0x0D and not self._cr:
                    self._cr = True
                elif ch == 0x0A:
                    self._state = _LINE
                    self._framed(bytes(self._fcmd), bytes(self._fbody))
                else:
                    self._error("bad_length", bytes(self._fhead) + bytes(self._fbody),
                                "the frame's body is not followed by the line end")
                    # Resynchronise on the next frame inside what was taken for the body (a
                    # wrong length must not swallow the frame after it).
                    rest = bytes(self._fbody) + bytes([ch])
                    at = _next_frame(rest)
                    self._state = _SKIP if ch != 0x0A else _LINE
                    if at is not None:
                        self._state = _LINE
                        self.receive_data(rest[at:])
            else:  # _SKIP
                i = data.find(b"\n", pos)
                if i < 0:
                    break
                pos = i + 1
                self._state = _LINE

    def _framed(self, command: bytes, body: bytes) -> None:
        """One data-mode frame: its body is one line of the protocol, parsed as such."""
        self.frames += 1
        self.frame_command = command.decode("ascii", "replace")
        self._inner = True
        try:
            self.receive_data(body + b"\r\n")
            if self._state != _LINE:  # the body was not one whole line
                self._error("bad_frame", body[:60], "the frame's body is not one whole line")
                self._buf.clear()
                self._data.clear()
                self._state = _LINE
        finally:
            self._inner = False
            self.frame_command = None

    def next_event(self) -> Any:
        return self._out.popleft() if self._out else None

    def _events(self) -> Iterator[Any]:
        while self._out:
            yield self._out.popleft()

    def _error(self, kind: str, line: bytes, detail: str = "") -> None:
        self.errors[kind] += 1
        self._out.append(ErrorEvent(kind, line, detail))

    def _append(self, chunk: bytes) -> bool:
        if len(self._buf) + len(chunk) > self.max_line:
            line = bytes((self._buf + chunk)[: self.max_line])
            self._error("too_long", line, f"no line end within {self.max_line} bytes")
            self._buf.clear()
            self._state = _SKIP
            return False
        self._buf += chunk
        return True

    def _maybe_header(self) -> None:
        for prefix, commas in self._tails.items():
            idx = self._buf.find(prefix)
            if idx < 0:
                continue
            after = self._buf[idx + len(prefix):]
            if after.startswith(b"p"):  # a protocol id (``RECVIM,p0,...``, evins)
                commas += 1
            if self._buf.count(b",", idx) != commas:
                return
            junk = bytes(self._buf[:idx])
            if junk == b"+++":
                self._escaped()
            elif junk.strip():
                self._error("garbage", junk, f"bytes before {prefix!r}")
            header = bytes(self._buf[idx:])
            try:
                self._need, self._header = self._parse_header(prefix, header)
            except RemoteProtocolError as e:
                self._error(e.kind, header, e.detail)
                self._buf.clear()
                self._state = _SKIP
                return
            del self._buf[:idx]
            self._data.clear()
            self._state = _DATA
            return

    def _escaped(self) -> None:  # noqa: B027  (optional hook, default: nothing)
        """The device side: a command came behind the data-mode escape ``+++``."""

    def _complete_line(self) -> None:
        line = bytes(self._buf[:-1] if self._buf.endswith(b"\r") else self._buf)
        self._buf.clear()
        if not line.strip():
            return
        if any(p in line for p in self._tails):
            self._error("truncated", line, "line ends inside a header of raw data")
            return
        if not _printable(line) or not self._line_shape.fullmatch(line):
            self._error("garbage", line, "not a modem line")
            return
        try:
            ev = self._line(line)
        except RemoteProtocolError as e:
            self._error(e.kind, line, e.detail)
            return
        if ev is not None:
            self._out.append(ev)

    def _unknown(self, line: bytes) -> UnknownLine:
        key = re.split(rb"[ ,]", line, maxsplit=1)[0].decode("ascii", "replace")
        self.unknown[key] += 1
        return UnknownLine(line)

    # overridden by each side
    @abc.abstractmethod
    def _parse_header(self, prefix: bytes, header: bytes) -> tuple[int, Any]:
        """Implemented by each subclass."""

    @abc.abstractmethod
    def _binary(self, header: Any, data: bytes) -> Any:
        """Implemented by each subclass."""

    @abc.abstractmethod
    def _line(self, line: bytes) -> Any:
        """Implemented by each subclass."""


class S2CCodec(_LineStream):
    """Host side: modem bytes in, :data:`Event` s out; commands in, bytes out.

    Reads command-mode lines and data-mode frames alike; ``data_mode`` makes :meth:`send`
    put the escape ``+++`` before every command.
    """

    _tails: ClassVar[dict[bytes, int]] = {b"RECVIM,": 9, b"RECVPBM,": 8}
    _line_shape = re.compile(rb"[A-Z][A-Z0-9_]*([ ,].*)?|-?\d+")
    _frames = True

    def __init__(self, *, max_line: int = 512, data_mode: bool = False) -> None:
        super().__init__(max_line=max_line)
        self._pending: deque[str] = deque()
        self.data_mode = data_mode

    @property
    def pending(self) -> tuple[str, ...]:
        """Commands sent that still await their synchronous answer, oldest first."""
        return tuple(self._pending)

    def clear_pending(self) -> None:
        self._pending.clear()

    def send(self, command: Command) -> bytes:
        """Encode ``command`` and remember it awaits an answer."""
        data = encode_command(command)
        self._pending.append(_PENDING_NAME[type(command)])
        return b"+++" + data if self.data_mode else data

    def send_raw(self, line: bytes, name: str) -> bytes:
        """A command this codec has no class for (``AT@ZX1``), awaiting an answer as ``name``."""
        self._pending.append(name)
        return (b"+++" if self.data_mode else b"") + line

    def next_event(self) -> Event | None:
        return super().next_event()

    def events(self) -> Iterator[Event]:
        return self._events()

    def _pop(self) -> str | None:
        return self._pending.popleft() if self._pending else None

    def _parse_header(self, prefix: bytes, header: bytes) -> tuple[int, Any]:
        f = header.split(b",")[1:]
        if f and f[0].startswith(b"p"):  # RECVIM,p<pid>,...: the protocol id is not ours
            f = f[1:]
        n = _uint(f[0], "len", 1 << 16)
        if not 1 <= n <= MAX_IM_BYTES:
            raise RemoteProtocolError("bad_header", f"len {n} not in 1..{MAX_IM_BYTES}")
        src = _uint(f[1], "src", 255)
        dst = _uint(f[2], "dst", 255)
        if prefix == b"RECVPBM,":
            f = [*f[:3], b"noack", *f[3:]]  # no flag field: the same layout from here on
        if f[3] not in (b"ack", b"noack", b"force"):
            raise RemoteProtocolError("bad_header", f"flag {f[3][:20]!r}")
        duration = _uint(f[4], "duration", 1 << 32)
        if not _INT.fullmatch(f[5]) or not _INT.fullmatch(f[6]) or not (
                _DECIMAL.fullmatch(f[7]) or f[7].lower() == b"nan"):  # nan: no Doppler measured
            raise RemoteProtocolError("bad_header", "rssi, integrity or velocity")
        return n, (prefix, src, dst, f[3] == b"ack", duration, int(f[5]), int(f[6]),
                   float(f[7]))

    def _binary(self, header: Any, data: bytes) -> RecvIm | RecvPbm:
        prefix, src, dst, ack, duration, rssi, integrity, velocity = header
        if prefix == b"RECVPBM,":
            return RecvPbm(src, dst, duration, rssi, integrity, velocity, data)
        return RecvIm(src, dst, ack, duration, rssi, integrity, velocity, data)

    def _line(self, line: bytes) -> Event | None:
        if line == b"OK":
            return Ok(self._pop())
        if line == b"BUSY" or line.startswith(b"BUSY "):
            return Busy(line[5:].decode("ascii").strip(), self._pop())
        if line == b"ERROR" or line.startswith(b"ERROR "):
            reason = line[6:].decode("ascii").strip()
            if reason in ASYNC_FAULTS and not self.frame_command:
                return Fault(reason)  # a fault of the modem's, no command's answer
            return Error(reason, self._pop())
        for prefix, cls in ((b"DELIVEREDIM,", DeliveredIm), (b"FAILEDIM,", FailedIm)):
            if line.startswith(prefix):
                text = line[len(prefix):]
                if not _UINT.fullmatch(text) or int(text) > 255:
                    raise RemoteProtocolError("bad_field", f"address {text[:20]!r}")
                return cls(int(text))
        if _INT.fullmatch(line):
            head = self._pending[0] if self._pending else None
            if head == "?T":
                self._pending.popleft()
                return PropagationTime(int(line))
            if head == "?AL":
                self._pending.popleft()
                return Address(int(line))
            raise RemoteProtocolError("unexpected_answer", f"no query awaits it (head {head})")
        return self._unknown(line)


class S2CDevice(_LineStream):
    """Modem side, for fake modems: host bytes in, :data:`DeviceEvent` s out.

    ``escaped`` tells whether the last command came behind the data-mode escape ``+++``.
    """

    _tails: ClassVar[dict[bytes, int]] = {b"AT*SENDIM,": 4, b"AT*SENDPBM,": 3}
    _line_shape = re.compile(rb"AT.*|\+\+\+.*")

    def __init__(self, *, max_line: int = 512) -> None:
        super().__init__(max_line=max_line)
        self.escaped = False

    def next_event(self) -> DeviceEvent | None:
        return super().next_event()

    def events(self) -> Iterator[DeviceEvent]:
        return self._events()

    def send(self, event: Event) -> bytes:
        return encode_reply(event)

    def _escaped(self) -> None:
        self.escaped = True

    def _parse_header(self, prefix: bytes, header: bytes) -> tuple[int, Any]:
        f = header.split(b",")[1:]
        if f and f[0].startswith(b"p"):
            f = f[1:]
        n = _uint(f[0], "len", 1 << 16)
        if not 1 <= n <= MAX_IM_BYTES:
            raise RemoteProtocolError("bad_header", f"len {n} not in 1..{MAX_IM_BYTES}")
        dest = _uint(f[1], "dest", 255)
        if prefix == b"AT*SENDPBM,":
            return n, (prefix, dest, False)
        if f[2] not in (b"ack", b"noack"):
            raise RemoteProtocolError("bad_header", f"flag {f[2][:20]!r}")
        return n, (prefix, dest, f[2] == b"ack")

    def _binary(self, header: Any, data: bytes) -> SendIm | SendPbm:
        prefix, dest, ack = header
        if prefix == b"AT*SENDPBM,":
            return SendPbm(dest, data)
        return SendIm(dest, data, ack)

    def _complete_line(self) -> None:
        # Commands come with or without the escape; a SENDIM's escape is seen by its header.
        if self._buf.startswith(b"+++"):
            self.escaped = True
            del self._buf[:3]
        elif self._buf.strip():
            self.escaped = False
        super()._complete_line()

    def _maybe_header(self) -> None:
        before = self.escaped
        self.escaped = False
        super()._maybe_header()
        if self._state != _DATA:
            self.escaped = before

    def _line(self, line: bytes) -> DeviceEvent | None:
        if line == b"AT?T":
            return QueryPropagationTime()
        if line == b"AT?AL":
            return QueryAddress()
        if line.startswith(b"AT!AL") and _UINT.fullmatch(line[5:]):
            return SetAddress(int(line[5:]))
        return self._unknown(line)
