"""NMEA 0183 sentences: checksum, encoding, decoding and a resynchronising stream reader.

Shared by the WHOI Micro-Modem (:mod:`common.protocols.micromodem`) and GPS receivers
(:mod:`common.protocols.nmea_gps`). Sans-I/O, standard library only.

A sentence is ``$<address>,<field>,...,<field>*<CS>\\r\\n``: printable ASCII, the address is a
two-letter talker and a three-letter type (``GPGGA``, ``CAMPR``) or a proprietary ``P...``
address, and ``CS`` is two hex digits, the XOR of every character strictly between ``$`` and
``*``. Example: the body of ``$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47``
XORs to ``0x47``.

The stream reader is a byte-at-a-time state machine (so the events do not depend on how the
byte stream is split), resynchronising on ``$`` and on the line feed:

=========  ==========================  =====================================================
state      byte                        action
=========  ==========================  =====================================================
IDLE       ``$``                       report preceding junk (``garbage``), go SENTENCE
IDLE       ``\\n``                      report preceding junk (``garbage``)
IDLE       other                       collect as junk (blank junk is not reported)
SENTENCE   ``\\n``                      decode the sentence (one trailing ``\\r`` dropped)
SENTENCE   ``$``                       report ``truncated``, start a new sentence
SENTENCE   other, line > ``max_line``  report ``too_long``, go SKIP
SKIP       ``$`` / ``\\n``               go SENTENCE / IDLE
=========  ==========================  =====================================================

Error kinds (the keys of ``errors``): ``garbage``, ``truncated``, ``too_long``, ``non_ascii``,
``garbled`` (a reserved character where it cannot be), ``bad_checksum_field``,
``bad_checksum``, ``missing_checksum``, ``bad_address``. Every one is reported as an
:class:`ErrorEvent` and counted; reading goes on with the next sentence.
"""

from __future__ import annotations

import re
from collections import Counter, deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

from common.protocols.errors import ErrorEvent, LocalProtocolError, RemoteProtocolError

__all__ = [
    "ErrorEvent",
    "LocalProtocolError",
    "RemoteProtocolError",
    "Sentence",
    "SentenceReader",
    "checksum",
    "decode_sentence",
    "encode_sentence",
]


@dataclass(frozen=True, slots=True)
class Sentence:
    """One checked sentence: ``address`` (``GPRMC``) and its comma-separated fields."""

    address: str
    fields: tuple[str, ...]
    raw: bytes = field(default=b"", compare=False, repr=False)

    @property
    def talker(self) -> str:
        return "P" if self.address.startswith("P") else self.address[:2]

    @property
    def type(self) -> str:
        return self.address[1:] if self.address.startswith("P") else self.address[2:]


_ADDRESS = re.compile(r"[A-Z][A-Z0-9]{2,9}")
_HEX2 = re.compile(r"[0-9A-Fa-f]{2}")
_RESERVED_IN_FIELD = frozenset("$*,!\\^~\r\n")


def checksum(body: str | bytes) -> int:
    """XOR of the characters between ``$`` and ``*`` (pass exactly those)."""
    data = body.encode("ascii") if isinstance(body, str) else body
    cs = 0
    for b in data:
        cs ^= b
    return cs


def encode_sentence(address: str, fields: Iterable[object]) -> bytes:
    """``$ADDRESS,f1,...*CS\\r\\n``; ``None`` fields are empty, others go through ``str``."""
    if not _ADDRESS.fullmatch(address):
        raise LocalProtocolError(f"bad NMEA address {address!r}")
    parts = [address]
    for f in fields:
        s = "" if f is None else str(f)
        bad = [c for c in s if c in _RESERVED_IN_FIELD or not " " <= c <= "~"]
        if bad:
            raise LocalProtocolError(f"{address}: field {s!r} holds reserved characters {bad!r}")
        parts.append(s)
    body = ",".join(parts)
    return f"${body}*{checksum(body):02X}\r\n".encode("ascii")


def decode_sentence(line: bytes, *, require_checksum: bool = True) -> Sentence:
    """Check and split one sentence (``$`` up to, without, the line ending).

    Raises :class:`RemoteProtocolError` naming what is wrong.
    """
    raw = line
    if line.endswith(b"\r\n"):
        line = line[:-2]
    elif line.endswith((b"\n", b"\r")):
        line = line[:-1]
    if not line.startswith(b"$"):
        raise RemoteProtocolError("garbled", "does not start with '$'")
    if any(b < 0x20 or b > 0x7E for b in line):
        raise RemoteProtocolError("non_ascii", "non-printable byte in sentence")
    text = line.decode("ascii")
    star = text.find("*")
    if star >= 0:
        cs_text = text[star + 1:]
        if not _HEX2.fullmatch(cs_text):
            raise RemoteProtocolError("bad_checksum_field", f"checksum field {cs_text!r}")
        body = text[1:star]
        want = int(cs_text, 16)
        got = checksum(body)
        if got != want:
            raise RemoteProtocolError(
                "bad_checksum", f"sentence says {want:02X}, body XORs to {got:02X}"
            )
    else:
        if require_checksum:
            raise RemoteProtocolError("missing_checksum", "no '*CS'")
        body = text[1:]
    if "$" in body or "!" in body:
        raise RemoteProtocolError("garbled", "reserved character inside sentence")
    parts = body.split(",")
    if not _ADDRESS.fullmatch(parts[0]):
        raise RemoteProtocolError("bad_address", f"address {parts[0]!r}")
    return Sentence(parts[0], tuple(parts[1:]), raw)


_IDLE, _SENTENCE, _SKIP = 0, 1, 2
_SPECIAL = re.compile(rb"[$\n]")


class SentenceReader:
    """Bytes in, :class:`Sentence` / :class:`ErrorEvent` out (see the module docstring).

    ``errors`` counts every dropped line by kind; pass a ``Counter`` to share it with a parser
    that wraps this reader.
    """

    def __init__(
        self,
        *,
        max_line: int = 256,
        require_checksum: bool = True,
        errors: Counter[str] | None = None,
    ) -> None:
        if max_line < 8:
            raise ValueError("max_line must be at least 8")
        self.max_line = max_line
        self.require_checksum = require_checksum
        self.errors: Counter[str] = Counter() if errors is None else errors
        self._state = _IDLE
        self._buf = bytearray()
        self._junk_dirty = False
        self._out: deque[Sentence | ErrorEvent] = deque()

    def receive_data(self, data: bytes) -> None:
        pos, n = 0, len(data)
        while pos < n:
            m = _SPECIAL.search(data, pos)
            end = n if m is None else m.start()
            if end > pos:
                self._absorb(data[pos:end])
            if m is None:
                break
            self._special(data[end])
            pos = end + 1

    def next_event(self) -> Sentence | ErrorEvent | None:
        return self._out.popleft() if self._out else None

    def events(self) -> Iterator[Sentence | ErrorEvent]:
        while self._out:
            yield self._out.popleft()

    # -- state machine ---------------------------------------------------------------------

    def _error(self, kind: str, line: bytes, detail: str = "") -> None:
        self.errors[kind] += 1
        self._out.append(ErrorEvent(kind, line, detail))

    def _absorb(self, chunk: bytes) -> None:
        if self._state == _IDLE:
            room = self.max_line - len(self._buf)
            if room > 0:
                self._buf += chunk[:room]
            if chunk.strip():
                self._junk_dirty = True
        elif self._state == _SENTENCE:
            if len(self._buf) + len(chunk) > self.max_line:
                line = bytes((self._buf + chunk)[: self.max_line])
                self._error("too_long", line, f"no line end within {self.max_line} bytes")
                self._buf.clear()
                self._state = _SKIP
            else:
                self._buf += chunk
        # _SKIP: discard

    def _flush_junk(self) -> None:
        if self._junk_dirty:
            self._error("garbage", bytes(self._buf).rstrip(b"\r"), "bytes outside a sentence")
        self._junk_dirty = False
        self._buf.clear()

    def _special(self, byte: int) -> None:
        if byte == 0x24:  # '$'
            if self._state == _IDLE:
                self._flush_junk()
            elif self._state == _SENTENCE:
                self._error("truncated", bytes(self._buf), "a new '$' before the line end")
            self._buf.clear()
            self._buf += b"$"
            self._state = _SENTENCE
            return
        # '\n'
        if self._state == _IDLE:
            self._flush_junk()
        elif self._state == _SENTENCE:
            line = bytes(self._buf[:-1] if self._buf.endswith(b"\r") else self._buf)
            self._buf.clear()
            try:
                self._out.append(decode_sentence(line, require_checksum=self.require_checksum))
            except RemoteProtocolError as e:
                self._error(e.kind, line, e.detail)
        self._state = _IDLE
