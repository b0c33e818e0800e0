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
``$CCCFQ,NAME``                :class:`ConfigQuery`  read a configuration parameter
``$CCCFG,NAME,VALUE``          :class:`ConfigSet`    write a configuration parameter
``$CCALQ,0``                   :class:`ApiQuery`     ask the NMEA API level
=============================  ====================  =======================================

A ``$CCCYC`` whose ADR1 is another modem is an *uplink* request: ADR1 is asked to send its data
to ADR2 (us).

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
``$CAREV,HHMMSS,IDENT,VERSION``        :class:`Revision`          periodic (``AUV``); ``INIT``:
                                                                  the modem rebooted
``$CACFG,NAME,VALUE``                  :class:`Config`            a parameter's value (the
                                                                  answer to CCCFQ and CCCFG)
``$CAALQ,APP,LEVEL``                   :class:`ApiLevel`          the NMEA API level
``$CATXP,N`` / ``$CATXF,N``            :class:`TxStarted` /       a transmission of N bytes
                                       :class:`TxFinished`        starts / ended
``$CARXP,TYPE``                        :class:`RxStarted`         a packet is being received
``$CACST,6,...`` (or version 0)        :class:`CycleStats`        receive statistics: rate,
                                                                  frames, bad frames, SNR, data
                                                                  quality factor, Doppler
``$CAMSG,TYPE,N``                      :class:`Notice`            ``BAD_CRC``, ``PACKET_TIMEOUT``
``$CAERR,HHMMSS,MODULE,NUM,MESSAGE``   :class:`ModemError`        the modem reports an error
``$CATXD`` / ``$CAMPC`` / ``$CAMUC``   :class:`Echo`              echo of our command
anything else                          :class:`UnknownSentence`   counted in ``unknown``
=====================================  =========================  ==============================

Wrong checksums, garbled, truncated or overlong lines, bad numbers and non-hex data are
:class:`ErrorEvent` s counted in ``errors`` (see :mod:`common.protocols.nmea` for the framing
kinds; this module adds ``short_sentence``, ``bad_field``, ``bad_hex``); unknown sentences are
counted in ``unknown`` by address and are not errors. Parsing always goes on.

Mapping to the modem keys
=========================

:mod:`common.drivers.micromodem` (the driver) and ``docs/drivers.md`` (with what judged each
sentence: WHOI's ``acomms`` and Goby's ``MMDriver``).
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
    "DOPPLER_RESOLUTION_MPS",
    "MAX_ADDRESS",
    "MAX_FRAME_BYTES",
    "RATES",
    "Acknowledgement",
    "ApiLevel",
    "ApiQuery",
    "Config",
    "ConfigQuery",
    "ConfigSet",
    "CycleInit",
    "CycleStats",
    "DataRequest",
    "Echo",
    "ErrorEvent",
    "LocalProtocolError",
    "MicroModemDevice",
    "MicroModemParser",
    "MiniPacket",
    "ModemError",
    "Notice",
    "Ping",
    "PingReceived",
    "PingReply",
    "ReceivedData",
    "RemoteProtocolError",
    "Revision",
    "RxStarted",
    "TxData",
    "TxFinished",
    "TxStarted",
    "UnknownSentence",
    "doppler_resolution",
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


@dataclass(frozen=True, slots=True)
class ConfigQuery:
    """``$CCCFQ,NAME``: read parameter ``name`` (``ALL`` / ``TOP``: every one)."""

    name: str


@dataclass(frozen=True, slots=True)
class ConfigSet:
    """``$CCCFG,NAME,VALUE``: write a parameter (the modem echoes ``$CACFG``)."""

    name: str
    value: str


@dataclass(frozen=True, slots=True)
class ApiQuery:
    """``$CCALQ,0``: the NMEA API level."""


Command = Ping | CycleInit | TxData | MiniPacket | ConfigQuery | ConfigSet | ApiQuery

# Rates of the Micro-Modem's legacy packets: (frame bytes, frames per packet), as in WHOI's
# acomms (messageparams.Rates) and Goby's MMDriver: FH-FSK, BCH 128:8, DSS 1/15 (64 B),
# DSS 1/7, BCH 64:10, Hamming 14:9, DSS 1/15 (32 B).
RATES: dict[int, tuple[int, int]] = {
    0: (32, 1), 1: (64, 3), 2: (64, 3), 3: (256, 2), 4: (256, 2), 5: (256, 8), 6: (32, 6),
}

# The resolution of $CACST's Doppler field (m/s) as a Micro-Modem prints it. The classic modem's
# firmware (CACST version 0 and 6, which is what we emulate and acomms and Goby parse) prints it
# with one decimal: Goby's logged sentence reads -1.2, the umodem C library's example 0.0, and
# Goby encodes the field with DCCL precision 1 over -3..3 m/s (mm_driver.proto,
# ReceiveStatistics.doppler). A Micro-Modem 2's later CACST (version 8) prints two decimals
# (0.01 in a public 2025 log), which :func:`encode_event` writes for version >= 8.
DOPPLER_RESOLUTION_MPS = 0.1
DOPPLER_RESOLUTION_V8_MPS = 0.01


def doppler_resolution(version: int) -> float:
    """The resolution of the Doppler field of a ``$CACST`` of ``version``."""
    return DOPPLER_RESOLUTION_V8_MPS if version >= 8 else DOPPLER_RESOLUTION_MPS


# $CACST packet types and receive modes (Goby's mm_driver.proto PacketType / ReceiveMode).
PACKET_FSK, PACKET_FSK_MINI, PACKET_PSK, PACKET_PSK_MINI = 1, 2, 3, 4
RX_GOOD, RX_BAD_CRC, RX_PACKET_TIMEOUT = 0, 1, 2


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
class Config:
    """``$CACFG,NAME,VALUE``: the value of one configuration parameter."""

    name: str
    value: str


@dataclass(frozen=True, slots=True)
class ApiLevel:
    """``$CAALQ,APP,LEVEL``."""

    app: str
    level: int


@dataclass(frozen=True, slots=True)
class TxStarted:
    """``$CATXP,N``: the modem starts transmitting N bytes."""

    nbytes: int


@dataclass(frozen=True, slots=True)
class TxFinished:
    """``$CATXF,N``: the modem ended a transmission of N bytes."""

    nbytes: int


@dataclass(frozen=True, slots=True)
class RxStarted:
    """``$CARXP,TYPE``: the modem detected an incoming packet."""

    packet_type: int


@dataclass(frozen=True, slots=True)
class Notice:
    """``$CAMSG,TYPE,N``: ``BAD_CRC`` (frame N was lost), ``PACKET_TIMEOUT`` ..."""

    kind: str
    number: int


@dataclass(frozen=True, slots=True)
class CycleStats:
    """``$CACST``: statistics of one reception (version 6 of firmware 0.93.0.52+, or 0).

    ``toa`` is the time of arrival on the modem's clock (``YYYYMMDDhhmmss.ffffff`` for
    version 6); ``doppler_mps`` the radial speed measured on the packet, m/s, positive when the
    two modems come closer (a Doppler *compression*), written with the resolution of the
    version (:func:`doppler_resolution`: 0.1 m/s, one decimal, before version 8), ``nan`` (written
    ``nan``) when none was measured; ``dqf`` the data quality factor 0..255.
    """

    mode: int
    toa: str
    rate: int
    src: int
    dest: int
    packet_type: int
    nframes: int
    bad_frames: int
    snr_in_db: float
    snr_out_db: float
    mse_db: float
    dqf: int
    doppler_mps: float
    version: int = 6
    clock_mode: int = 0
    mfd_peak: int = 0
    mfd_pow: int = 0
    mfd_ratio: int = 0
    spl: int = 0
    agn: int = 0
    psk_error: int = 0
    snr_rss: int = 0
    snr_sym_db: float = 0.0
    noise: int = 0
    carrier_hz: int = 25000
    bandwidth_hz: int = 5000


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
    | CycleInit | Revision | ModemError | Echo | UnknownSentence | ErrorEvent | Config
    | ApiLevel | TxStarted | TxFinished | RxStarted | Notice | CycleStats
)
DeviceEvent = (
    Ping | CycleInit | TxData | MiniPacket | ConfigQuery | ConfigSet | ApiQuery
    | UnknownSentence | ErrorEvent
)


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


def _sint(text: str, name: str) -> int:
    body = text[1:] if text[:1] in "+-" else text
    if not body.isascii() or not body.isdigit():
        raise RemoteProtocolError("bad_field", f"{name} = {text!r} is not a whole number")
    return int(text)


def _flag(text: str, name: str) -> bool:
    if text not in ("0", "1"):
        raise RemoteProtocolError("bad_field", f"{name} = {text!r} is not 0 or 1")
    return text == "1"


_DECIMAL = re.compile(r"[-+]?(\d+(\.\d*)?|\.\d+)")


def _float(text: str, name: str) -> float:
    if not _DECIMAL.fullmatch(text):
        raise RemoteProtocolError("bad_field", f"{name} = {text!r} is not a decimal number")
    v = float(text)
    if not math.isfinite(v):
        raise RemoteProtocolError("bad_field", f"{name} = {text!r} is out of range")
    return v


def _doppler(text: str) -> float:
    """``$CACST``'s Doppler speed; ``nan`` (no Doppler measured on the packet: how the emulated
    modem reports a Doppler the channel dropped, docs/drivers.md) -> ``math.nan``."""
    if text.lower() == "nan":
        return math.nan
    return _float(text, "DOP")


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


def _cacfg(s: Sentence) -> Config:
    f = _need(s, 1)
    return Config(f[0], ",".join(f[1:]))


def _caalq(s: Sentence) -> ApiLevel:
    f = _need(s, 2)
    return ApiLevel(f[0], _int(f[1], "LEVEL"))


def _count(s: Sentence) -> int:
    # Old firmware sends the bare sentence: no byte count.
    return _int(s.fields[0], "N") if s.fields and s.fields[0] else 0


def _catxp(s: Sentence) -> TxStarted:
    return TxStarted(_count(s))


def _catxf(s: Sentence) -> TxFinished:
    return TxFinished(_count(s))


def _carxp(s: Sentence) -> RxStarted:
    return RxStarted(_sint(s.fields[0], "TYPE") if s.fields and s.fields[0] else -1)


def _camsg(s: Sentence) -> Notice:
    f = (*s.fields, "", "")
    n = f[1]
    return Notice(f[0], _sint(n, "N") if n.lstrip("+-").isdigit() else 0)


def _cacst(s: Sentence) -> CycleStats:
    f = s.fields
    version = _int(f[0], "VERSION") if f else 0
    if version >= 6:
        g = _need(s, 30)[1:]  # from MODE on
    else:
        # Version 0 (firmware before 0.93.0.52): no version field, no clock mode in front of
        # the matched-filter fields (WHOI acomms cyclestats.py, Goby mm_driver.cpp).
        g = _need(s, 29)
        version = 0
    try:
        return CycleStats(
            mode=_sint(g[0], "MODE"), toa=g[1], clock_mode=_sint(g[2], "CLK"),
            mfd_peak=_sint(g[3], "MFD_PEAK"), mfd_pow=_sint(g[4], "MFD_POW"),
            mfd_ratio=_sint(g[5], "MFD_RATIO"), spl=_sint(g[6], "SPL"), agn=_sint(g[7], "AGN"),
            rate=_sint(g[12], "RATE"), src=_int(g[13], "SRC"), dest=_int(g[14], "DEST"),
            psk_error=_sint(g[15], "PSK_ERROR"), packet_type=_sint(g[16], "TYPE"),
            nframes=_int(g[17], "NFRAMES"), bad_frames=_int(g[18], "NBAD"),
            snr_rss=_sint(g[19], "SNR_RSS"), snr_in_db=_float(g[20], "SNR_IN"),
            snr_out_db=_float(g[21], "SNR_OUT"), snr_sym_db=_float(g[22], "SNR_SYM"),
            mse_db=_float(g[23], "MSE"), dqf=_int(g[24], "DQF"),
            doppler_mps=_doppler(g[25]), noise=_sint(g[26], "NOISE"),
            carrier_hz=_int(g[27], "CARRIER"), bandwidth_hz=_int(g[28], "BW"), version=version,
        )
    except IndexError:
        raise RemoteProtocolError("short_sentence", f"CACST has {len(f)} fields") from None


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


def _cccfq(s: Sentence) -> ConfigQuery:
    return ConfigQuery(_need(s, 1)[0])


def _cccfg(s: Sentence) -> ConfigSet:
    f = _need(s, 2)
    return ConfigSet(f[0], ",".join(f[1:]))


def _ccalq(s: Sentence) -> ApiQuery:
    return ApiQuery()


def _cctxd_any(s: Sentence) -> TxData:
    # The device side also accepts an empty frame: hosts send one to say "no more data"
    # (Goby's MMDriver answers a CADRQ it has nothing for with a blank CCTXD).
    f = _need(s, 3)
    data = _hex(f[3], "HEX") if len(f) > 3 else b""
    return TxData(_int(f[0], "SRC"), _int(f[1], "DEST"), _flag(f[2], "ACK"), data)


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
        "CATXD": _echo, "CAMPC": _echo, "CAMUC": _echo, "CACFG": _cacfg, "CAALQ": _caalq,
        "CATXP": _catxp, "CATXF": _catxf, "CARXP": _carxp, "CACST": _cacst, "CAMSG": _camsg,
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
        "CCMPC": _ccmpc, "CCCYC": _cycle, "CCTXD": _cctxd_any, "CCMUC": _ccmuc,
        "CCCFQ": _cccfq, "CCCFG": _cccfg, "CCALQ": _ccalq,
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
    if isinstance(cmd, ConfigQuery):
        return encode_sentence("CCCFQ", (cmd.name,))
    if isinstance(cmd, ConfigSet):
        return encode_sentence("CCCFG", (cmd.name, cmd.value))
    if isinstance(cmd, ApiQuery):
        return encode_sentence("CCALQ", (0,))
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
    if isinstance(ev, Config):
        return encode_sentence("CACFG", (ev.name, ev.value))
    if isinstance(ev, ApiLevel):
        return encode_sentence("CAALQ", (ev.app, ev.level))
    if isinstance(ev, TxStarted):
        return encode_sentence("CATXP", (ev.nbytes,))
    if isinstance(ev, TxFinished):
        return encode_sentence("CATXF", (ev.nbytes,))
    if isinstance(ev, RxStarted):
        return encode_sentence("CARXP", (ev.packet_type,))
    if isinstance(ev, Notice):
        return encode_sentence("CAMSG", (ev.kind, ev.number))
    if isinstance(ev, CycleStats):
        return encode_sentence("CACST", _cst_fields(ev))
    if isinstance(ev, Echo | UnknownSentence):
        return encode_sentence(ev.address, ev.fields)
    raise LocalProtocolError(f"no sentence for {ev!r}")


def _cst_fields(c: CycleStats) -> tuple[object, ...]:
    dop = f"{c.doppler_mps:.2f}" if c.version >= 8 else f"{c.doppler_mps:.1f}"
    body = (c.mfd_peak, c.mfd_pow, c.mfd_ratio, c.spl, c.agn, 0, 0, 0, 0, c.rate, c.src, c.dest,
            c.psk_error, c.packet_type, c.nframes, c.bad_frames, c.snr_rss,
            f"{c.snr_in_db:.1f}", f"{c.snr_out_db:.1f}", f"{c.snr_sym_db:.1f}",
            f"{c.mse_db:.1f}", c.dqf, dop, c.noise, c.carrier_hz,
            c.bandwidth_hz)
    if c.version >= 6:
        return (c.version, c.mode, c.toa, c.clock_mode, *body)
    return (c.mode, c.toa, c.clock_mode, *body)
