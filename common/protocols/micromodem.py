"""Sans-I/O codec of the WHOI Micro-Modem's NMEA 0183 serial interface.

Sentences are NMEA 0183 with a checksum (:mod:`common.protocols.nmea`), 19200 baud 8N1. The
host talks as ``CC``, the modem answers as ``CA``. Broadcast address: ``0``
(:data:`BROADCAST`).

Host -> modem (:func:`encode_command`)
======================================

=============================  ====================  =======================================
sentence                       command               meaning
=============================  ====================  =======================================
``$CCMPC,SRC,DEST``            :class:`Ping`         start a two-way ranging ping to DEST
``$CCCYC,0,SRC,DEST,R,ACK,N``  :class:`CycleInit`    start a data cycle (rate R, N frames)
``$CCTXD,SRC,DEST,ACK,HEX``    :class:`TxData`       the data of one frame (answers CADRQ)
``$CCMUC,SRC,DEST,HHHH``       :class:`MiniPacket`   a 13-bit mini-packet
=============================  ====================  =======================================

Modem -> host (:class:`MicroModemParser` events)
=================================================

=====================================  =========================  ==============================
sentence                               event                      meaning
=====================================  =========================  ==============================
``$CAMPA,SRC,DEST``                    :class:`PingReceived`      SRC pinged us; we answered
``$CAMPR,SRC,DEST,TRAVELTIME``         :class:`PingReply`         a ping's answer: one-way
                                                                  travel time, seconds
``$CADRQ,HHMMSS,SRC,DEST,ACK,N,F#``    :class:`DataRequest`       the modem wants frame F# (N
                                                                  bytes at most): send CCTXD
``$CARXD,SRC,DEST,ACK,F#,HEX``         :class:`ReceivedData`      a received data frame
``$CAACK,SRC,DEST,F#,ACK``             :class:`Acknowledgement`   frame F# acknowledged
``$CAMUA,SRC,DEST,HHHH``               :class:`MiniPacket`        a received mini-packet
``$CACYC,CMD,SRC,DEST,R,ACK,N``        :class:`CycleInit`         a cycle starts (ours or not)
``$CAREV,HHMMSS,IDENT,VERSION``        :class:`Revision`          ``INIT``: the modem rebooted
``$CAERR,HHMMSS,MODULE,NUM,MESSAGE``   :class:`ModemError`        the modem reports an error
``$CATXD`` / ``$CAMPC`` / ``$CAMUC``   :class:`Echo`              echo of our command
anything else                          :class:`UnknownSentence`   counted in ``unknown``
=====================================  =========================  ==============================

Wrong checksums, garbled, truncated or overlong lines, bad numbers and non-hex data are
:class:`ErrorEvent` s counted in ``errors`` (see :mod:`common.protocols.nmea` for the framing
kinds; this module adds ``short_sentence``, ``bad_field``, ``bad_hex``); unknown sentences are
counted in ``unknown`` by address and are not errors. Parsing always goes on.

Mapping to the modem keys (``docs/keys.md``)
============================================

* ``tx/ping {dst}`` -> ``$CCMPC,<ours>,<dst>``. ``$CAMPR`` -> ``rx/range {peer, range_m =
  c * TRAVELTIME, travel_time_s = 2 * TRAVELTIME}`` (the key carries the two-way time, the
  sentence the one-way time; the peer is whichever of SRC/DEST is not our address). No
  ``$CAMPR`` within the ping's ``timeout_s`` -> ``rx/range {peer, timeout: true}``.
* ``$CAMPA`` -> ``rx/ping {src: SRC}``.
* ``tx/unicast {dst, payload}`` -> ``$CCCYC,0,<ours>,<dst>,R,1,1``; on ``$CADRQ`` ->
  ``$CCTXD,<ours>,<dst>,1,<hex>``. ``tx/broadcast`` the same with DEST 0 and ACK 0. Rate 0 frames
  hold 32 bytes only: the driver picks a rate whose frames hold the 64-byte packets.
* ``$CARXD`` -> ``rx/unicast`` (DEST = ours) or ``rx/broadcast`` (DEST = 0), ``src: SRC``.
* ``status``: busy from ``$CCCYC`` / ``$CCMPC`` to the reply or timeout, ``error`` with the
  message on ``$CAERR``, ``error`` ``modem rebooted`` on ``$CAREV ... INIT`` (the driver then
  reconfigures the modem).
"""

from __future__ import annotations

import math
import re
from collections import Counter, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, ClassVar

from common.protocols.nmea import (
    ErrorEvent,
    LocalProtocolError,
    RemoteProtocolError,
    Sentence,
    SentenceReader,
    encode_sentence,
)

__all__ = [
    "BROADCAST",
    "MAX_ADDRESS",
    "MAX_FRAME_BYTES",
    "Acknowledgement",
    "CycleInit",
    "DataRequest",
    "Echo",
    "ErrorEvent",
    "LocalProtocolError",
    "MicroModemDevice",
    "MicroModemParser",
    "MiniPacket",
    "ModemError",
    "Ping",
    "PingReceived",
    "PingReply",
    "ReceivedData",
    "RemoteProtocolError",
    "Revision",
    "TxData",
    "UnknownSentence",
    "encode_command",
    "encode_event",
]

BROADCAST = 0
MAX_ADDRESS = 127
MAX_FRAME_BYTES = 256  # the largest frame of any rate
MAX_RATE = 6
MAX_MINI = 0x1FFF  # mini-packets carry 13 bits


# -- commands (host -> modem) -------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Ping:
    """``$CCMPC``: two-way ranging ping from ``src`` (our address) to ``dest``."""

    src: int
    dest: int


@dataclass(frozen=True, slots=True)
class CycleInit:
    """``$CCCYC`` (command) / ``$CACYC`` (event): a data cycle of ``npkts`` frames."""

    src: int
    dest: int
    rate: int = 0
    ack: bool = False
    npkts: int = 1


@dataclass(frozen=True, slots=True)
class TxData:
    """``$CCTXD``: one frame of data, the answer to a :class:`DataRequest`."""

    src: int
    dest: int
    ack: bool
    data: bytes


@dataclass(frozen=True, slots=True)
class MiniPacket:
    """``$CCMUC`` (command) / ``$CAMUA`` (event): 13 bits of data."""

    src: int
    dest: int
    data: int


Command = Ping | CycleInit | TxData | MiniPacket


# -- events (modem -> host) ---------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PingReceived:
    """``$CAMPA``: ``src`` pinged ``dest`` (us) and the modem answered."""

    src: int
    dest: int


@dataclass(frozen=True, slots=True)
class PingReply:
    """``$CAMPR``: the answer to our ping; ``travel_time_s`` is the ONE-WAY time."""

    src: int
    dest: int
    travel_time_s: float


@dataclass(frozen=True, slots=True)
class DataRequest:
    """``$CADRQ``: the modem asks for frame ``frame`` (at most ``nbytes`` bytes)."""

    time: str
    src: int
    dest: int
    ack: bool
    nbytes: int
    frame: int


@dataclass(frozen=True, slots=True)
class ReceivedData:
    """``$CARXD``: a received data frame."""

    src: int
    dest: int
    ack: bool
    frame: int
    data: bytes


@dataclass(frozen=True, slots=True)
class Acknowledgement:
    """``$CAACK``: frame ``frame`` of a cycle from ``src`` to ``dest`` was acknowledged."""

    src: int
    dest: int
    frame: int
    ack: bool


@dataclass(frozen=True, slots=True)
class Revision:
    """``$CAREV``: periodic identification; ``INIT`` in a field means the modem rebooted."""

    time: str
    ident: str
    version: str

    @property
    def reboot(self) -> bool:
        return "INIT" in (self.ident, *self.version.split(","))


@dataclass(frozen=True, slots=True)
class ModemError:
    """``$CAERR``: an error the modem reports (``message`` is the rest of the sentence)."""

    time: str
    module: str
    message: str


@dataclass(frozen=True, slots=True)
class Echo:
    """The modem's echo of a host command (``CATXD``, ``CAMPC``, ``CAMUC``)."""

    address: str
    fields: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class UnknownSentence:
    """A well-formed sentence this codec does not interpret (counted in ``unknown``)."""

    address: str
    fields: tuple[str, ...]
    line: bytes


Event = (
    PingReceived | PingReply | DataRequest | ReceivedData | Acknowledgement | MiniPacket
    | CycleInit | Revision | ModemError | Echo | UnknownSentence | ErrorEvent
)
DeviceEvent = Ping | CycleInit | TxData | MiniPacket | UnknownSentence | ErrorEvent


# -- field helpers -------------------------------------------------------------------------------


def _need(s: Sentence, n: int) -> tuple[str, ...]:
    if len(s.fields) < n:
        raise RemoteProtocolError(
            "short_sentence", f"{s.address} has {len(s.fields)} fields, needs {n}"
        )
    return s.fields


def _int(text: str, name: str) -> int:
    if not text.isascii() or not text.isdigit():
        raise RemoteProtocolError("bad_field", f"{name} = {text!r} is not a whole number")
    return int(text)


def _flag(text: str, name: str) -> bool:
    if text not in ("0", "1"):
        raise RemoteProtocolError("bad_field", f"{name} = {text!r} is not 0 or 1")
    return text == "1"


_DECIMAL = re.compile(r"-?(\d+(\.\d*)?|\.\d+)")


def _float(text: str, name: str) -> float:
    if not _DECIMAL.fullmatch(text):
        raise RemoteProtocolError("bad_field", f"{name} = {text!r} is not a decimal number")
    v = float(text)
    if not math.isfinite(v):
        raise RemoteProtocolError("bad_field", f"{name} = {text!r} is out of range")
    return v


def _hex(text: str, name: str) -> bytes:
    if len(text) % 2 or not all(c in "0123456789abcdefABCDEF" for c in text):
        raise RemoteProtocolError("bad_hex", f"{name} = {text[:40]!r} is not hex bytes")
    return bytes.fromhex(text)


def _mini(text: str) -> int:
    if not 1 <= len(text) <= 4 or not all(c in "0123456789abcdefABCDEF" for c in text):
        raise RemoteProtocolError("bad_hex", f"mini-packet {text!r} is not 1..4 hex digits")
    v = int(text, 16)
    if v > MAX_MINI:
        raise RemoteProtocolError("bad_field", f"mini-packet {text!r} exceeds 13 bits")
    return v


# -- modem -> host -------------------------------------------------------------------------------


def _campa(s: Sentence) -> PingReceived:
    f = _need(s, 2)
    return PingReceived(_int(f[0], "SRC"), _int(f[1], "DEST"))


def _campr(s: Sentence) -> PingReply:
    f = _need(s, 3)
    t = _float(f[2], "TRAVELTIME")
    if t < 0:
        raise RemoteProtocolError("bad_field", f"TRAVELTIME = {f[2]!r} is negative")
    return PingReply(_int(f[0], "SRC"), _int(f[1], "DEST"), t)


def _cadrq(s: Sentence) -> DataRequest:
    f = _need(s, 6)
    return DataRequest(
        f[0], _int(f[1], "SRC"), _int(f[2], "DEST"), _flag(f[3], "ACK"), _int(f[4], "N"),
        _int(f[5], "F#"),
    )


def _carxd(s: Sentence) -> ReceivedData:
    f = _need(s, 5)
    return ReceivedData(
        _int(f[0], "SRC"), _int(f[1], "DEST"), _flag(f[2], "ACK"), _int(f[3], "F#"),
        _hex(f[4], "HEX"),
    )


def _caack(s: Sentence) -> Acknowledgement:
    f = _need(s, 4)
    return Acknowledgement(
        _int(f[0], "SRC"), _int(f[1], "DEST"), _int(f[2], "F#"), _flag(f[3], "ACK")
    )


def _camua(s: Sentence) -> MiniPacket:
    f = _need(s, 3)
    return MiniPacket(_int(f[0], "SRC"), _int(f[1], "DEST"), _mini(f[2]))


def _cycle(s: Sentence) -> CycleInit:
    f = _need(s, 6)
    _int(f[0], "CMD")
    return CycleInit(
        _int(f[1], "ADR1"), _int(f[2], "ADR2"), _int(f[3], "RATE"), _flag(f[4], "ACK"),
        _int(f[5], "NPKT"),
    )


def _carev(s: Sentence) -> Revision:
    f = (*s.fields, "", "")
    return Revision(f[0], f[1], ",".join(s.fields[2:]))


def _caerr(s: Sentence) -> ModemError:
    f = (*s.fields, "", "")
    return ModemError(f[0], f[1], ",".join(s.fields[2:]))


def _echo(s: Sentence) -> Echo:
    return Echo(s.address, s.fields)


# -- host -> modem (parsed by the device side) ---------------------------------------------------


def _ccmpc(s: Sentence) -> Ping:
    f = _need(s, 2)
    return Ping(_int(f[0], "SRC"), _int(f[1], "DEST"))


def _cctxd(s: Sentence) -> TxData:
    f = _need(s, 4)
    return TxData(_int(f[0], "SRC"), _int(f[1], "DEST"), _flag(f[2], "ACK"), _hex(f[3], "HEX"))


def _ccmuc(s: Sentence) -> MiniPacket:
    f = _need(s, 3)
    return MiniPacket(_int(f[0], "SRC"), _int(f[1], "DEST"), _mini(f[2]))


class _Parser:
    """Shared machinery: an NMEA reader plus a table of sentence handlers."""

    _handlers: ClassVar[dict[str, Callable[[Sentence], object]]] = {}

    def __init__(self, *, max_line: int = 1024) -> None:
        self.errors: Counter[str] = Counter()
        self.unknown: Counter[str] = Counter()
        self._reader = SentenceReader(max_line=max_line, errors=self.errors)
        self._out: deque[Any] = deque()

    def receive_data(self, data: bytes) -> None:
        self._reader.receive_data(data)
        for item in self._reader.events():
            if isinstance(item, ErrorEvent):
                self._out.append(item)
                continue
            handler = self._handlers.get(item.address)
            if handler is None:
                self.unknown[item.address] += 1
                self._out.append(UnknownSentence(item.address, item.fields, item.raw))
                continue
            try:
                self._out.append(handler(item))
            except RemoteProtocolError as e:
                self.errors[e.kind] += 1
                self._out.append(ErrorEvent(e.kind, item.raw, e.detail))


class MicroModemParser(_Parser):
    """Host side: modem bytes in, :data:`Event` s out."""

    _handlers: ClassVar[dict[str, Callable[[Sentence], object]]] = {
        "CAMPA": _campa, "CAMPR": _campr, "CADRQ": _cadrq, "CARXD": _carxd, "CAACK": _caack,
        "CAMUA": _camua, "CACYC": _cycle, "CAREV": _carev, "CAERR": _caerr,
        "CATXD": _echo, "CAMPC": _echo, "CAMUC": _echo,
    }

    def next_event(self) -> Event | None:
        return self._out.popleft() if self._out else None

    def events(self) -> Iterator[Event]:
        while self._out:
            yield self._out.popleft()

    def send(self, command: Command) -> bytes:
        return encode_command(command)


class MicroModemDevice(_Parser):
    """Device side, for fake modems: host bytes in, :data:`Command` s out."""

    _handlers: ClassVar[dict[str, Callable[[Sentence], object]]] = {
        "CCMPC": _ccmpc, "CCCYC": _cycle, "CCTXD": _cctxd, "CCMUC": _ccmuc,
    }

    def next_event(self) -> DeviceEvent | None:
        return self._out.popleft() if self._out else None

    def events(self) -> Iterator[DeviceEvent]:
        while self._out:
            yield self._out.popleft()

    def send(self, event: Event) -> bytes:
        return encode_event(event)


# -- encoding ----------------------------------------------------------------------------------


def _check_address(name: str, v: int) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= MAX_ADDRESS:
        raise LocalProtocolError(f"{name} = {v!r} is not a modem address 0..{MAX_ADDRESS}")


def _check_pair(src: int, dest: int, ack: bool = False) -> None:
    _check_address("src", src)
    _check_address("dest", dest)
    if src == dest:
        raise LocalProtocolError(f"src and dest are both {src}")
    if ack and dest == BROADCAST:
        raise LocalProtocolError("a broadcast (dest 0) cannot be acknowledged")


def _b(flag: bool) -> int:
    return 1 if flag else 0


def encode_command(cmd: Command) -> bytes:
    """One host command as a checked sentence; raises :class:`LocalProtocolError`."""
    if isinstance(cmd, Ping):
        _check_pair(cmd.src, cmd.dest)
        if cmd.dest == BROADCAST:
            raise LocalProtocolError("cannot ping the broadcast address")
        return encode_sentence("CCMPC", (cmd.src, cmd.dest))
    if isinstance(cmd, CycleInit):
        _check_pair(cmd.src, cmd.dest, cmd.ack)
        if not 0 <= cmd.rate <= MAX_RATE:
            raise LocalProtocolError(f"rate {cmd.rate} not in 0..{MAX_RATE}")
        if not 1 <= cmd.npkts <= 8:
            raise LocalProtocolError(f"npkts {cmd.npkts} not in 1..8")
        return encode_sentence(
            "CCCYC", (0, cmd.src, cmd.dest, cmd.rate, _b(cmd.ack), cmd.npkts)
        )
    if isinstance(cmd, TxData):
        _check_pair(cmd.src, cmd.dest, cmd.ack)
        if not 1 <= len(cmd.data) <= MAX_FRAME_BYTES:
            raise LocalProtocolError(
                f"frame of {len(cmd.data)} bytes, must be 1..{MAX_FRAME_BYTES}"
            )
        return encode_sentence(
            "CCTXD", (cmd.src, cmd.dest, _b(cmd.ack), cmd.data.hex().upper())
        )
    if isinstance(cmd, MiniPacket):
        _check_pair(cmd.src, cmd.dest)
        if not 0 <= cmd.data <= MAX_MINI:
            raise LocalProtocolError(f"mini-packet {cmd.data:#x} exceeds 13 bits")
        return encode_sentence("CCMUC", (cmd.src, cmd.dest, f"{cmd.data:04X}"))
    raise LocalProtocolError(f"not a Micro-Modem command: {cmd!r}")


def encode_event(ev: Event) -> bytes:
    """What a modem would send for ``ev`` (for fake modems and tests)."""
    if isinstance(ev, PingReceived):
        return encode_sentence("CAMPA", (ev.src, ev.dest))
    if isinstance(ev, PingReply):
        return encode_sentence("CAMPR", (ev.src, ev.dest, f"{ev.travel_time_s:.6f}"))
    if isinstance(ev, DataRequest):
        return encode_sentence(
            "CADRQ", (ev.time, ev.src, ev.dest, _b(ev.ack), ev.nbytes, ev.frame)
        )
    if isinstance(ev, ReceivedData):
        return encode_sentence(
            "CARXD", (ev.src, ev.dest, _b(ev.ack), ev.frame, ev.data.hex().upper())
        )
    if isinstance(ev, Acknowledgement):
        return encode_sentence("CAACK", (ev.src, ev.dest, ev.frame, _b(ev.ack)))
    if isinstance(ev, MiniPacket):
        return encode_sentence("CAMUA", (ev.src, ev.dest, f"{ev.data:04X}"))
    if isinstance(ev, CycleInit):
        return encode_sentence(
            "CACYC", (0, ev.src, ev.dest, ev.rate, _b(ev.ack), ev.npkts)
        )
    if isinstance(ev, Revision):
        return encode_sentence("CAREV", (ev.time, ev.ident, *ev.version.split(",")))
    if isinstance(ev, ModemError):
        return encode_sentence("CAERR", (ev.time, ev.module, *ev.message.split(",")))
    if isinstance(ev, Echo | UnknownSentence):
        return encode_sentence(ev.address, ev.fields)
    raise LocalProtocolError(f"no sentence for {ev!r}")
