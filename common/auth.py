"""Authenticated acoustic broadcasts: a truncated HMAC-SHA256 and a replay counter (pure, no I/O).

Two packet types beside the plain ones of :mod:`common.acoustic` (whose decoder still rejects
them, and whose types 1, 2 and 3 are unchanged):

=====  =====================================================================================
type   packet
=====  =====================================================================================
0x4    authenticated broadcast, no command (byte 0 ``0x41``)
0x5    authenticated broadcast with a command section (byte 0 ``0x51``)
=====  =====================================================================================

======  =====  ================================================================
offset  size   field
======  =====  ================================================================
0       1      type/version (``0x41`` or ``0x51``)
1       1      broadcast seq, as in a plain broadcast
2       4      replay counter, unsigned big-endian, strictly increasing per fleet
6       3..12  command section, only if type 5 (as in :mod:`common.acoustic`)
..      5*N    N entries (as in :mod:`common.acoustic`)
end-4   4      MAC: the first 4 bytes of HMAC-SHA256(key, b"H-SURF/" + fleet + b"/" +
               every byte before the MAC)
======  =====  ================================================================

Cost: 8 bytes (counter 4 + MAC 4) per authenticated broadcast. Entries that fit: 10 with no
command (12 plain), 10 with start/stop/abort (11), 8 with set_behaviour or set_shape (10).

A receiver accepts a packet only if its MAC verifies with the fleet's key and its counter is
larger than the largest it accepted before; it counts every rejection by reason
(``bad_mac``, ``replay``, ``malformed``). The Floater's counter is ``max(previous + 1, int(t))``
with ``t`` its clock in seconds, so it keeps growing across a restart of the Floater on the wall
clock (or the scaled simulation clock). A 4-byte MAC gives a forger a 1 in 2**32 chance per try;
at one acoustic packet a second that is one success in ~136 years of continuous forging.
"""

from __future__ import annotations

import hashlib
import hmac

from common import acoustic

TYPE_AUTH_BROADCAST = 0x4
TYPE_AUTH_BROADCAST_COMMAND = 0x5
COUNTER_BYTES = 4
MAC_BYTES = 4
OVERHEAD_BYTES = COUNTER_BYTES + MAC_BYTES
MODES = ("off", "commands", "all")  # which broadcasts the Floater authenticates
MIN_KEY_BYTES = 16


class AuthError(ValueError):
    """An authenticated packet that is rejected; ``reason`` is bad_mac, replay or malformed."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


def is_authenticated(data: bytes) -> bool:
    return bool(data) and data[0] >> 4 in (TYPE_AUTH_BROADCAST, TYPE_AUTH_BROADCAST_COMMAND)


def capacity(command: acoustic.Command | None, mode: str = "all") -> int:
    """Entries that fit in a broadcast carrying ``command`` when ``mode`` authenticates it."""
    plain = acoustic.broadcast_capacity(command)
    if mode == "all" or (mode == "commands" and command is not None):
        return (acoustic.MAX_PACKET_BYTES - OVERHEAD_BYTES - acoustic.BROADCAST_HEADER_BYTES
                - (0 if command is None else acoustic.command_size(command))
                ) // acoustic.ENTRY_BYTES
    return plain


def _mac(key: bytes, fleet: str, body: bytes) -> bytes:
    return hmac.new(key, b"H-SURF/" + fleet.encode() + b"/" + body,
                    hashlib.sha256).digest()[:MAC_BYTES]


def seal(b: acoustic.Broadcast, key: bytes, fleet: str, counter: int) -> bytes:
    """Encode ``b`` as an authenticated broadcast (type 4 or 5) with ``counter``."""
    if not 0 <= counter < 2 ** (8 * COUNTER_BYTES):
        raise acoustic.AcousticCodecError(f"replay counter {counter} out of range")
    inner = acoustic.encode_broadcast(b)
    ptype = TYPE_AUTH_BROADCAST if b.command is None else TYPE_AUTH_BROADCAST_COMMAND
    body = bytes((ptype << 4 | acoustic.VERSION, inner[1])) + counter.to_bytes(
        COUNTER_BYTES, "big") + inner[2:]
    out = body + _mac(key, fleet, body)
    if len(out) > acoustic.MAX_PACKET_BYTES:
        raise acoustic.AcousticCodecError(
            f"authenticated broadcast of {len(out)} bytes exceeds {acoustic.MAX_PACKET_BYTES}: "
            f"at most {capacity(b.command)} entries")
    return out


def open_packet(data: bytes, key: bytes, fleet: str,
                last_counter: int | None) -> tuple[acoustic.Broadcast, int]:
    """Verify and decode an authenticated broadcast; returns ``(broadcast, counter)``.

    Raises :class:`AuthError` (bad_mac, replay, malformed); the caller stores the counter."""
    data = bytes(data)
    if not is_authenticated(data) or len(data) < 2 + OVERHEAD_BYTES or len(data) > 64:
        raise AuthError("malformed", f"{len(data)} bytes, not an authenticated broadcast")
    body, mac = data[:-MAC_BYTES], data[-MAC_BYTES:]
    if not hmac.compare_digest(mac, _mac(key, fleet, body)):
        raise AuthError("bad_mac")
    counter = int.from_bytes(body[2:2 + COUNTER_BYTES], "big")
    if last_counter is not None and counter <= last_counter:
        raise AuthError("replay", f"counter {counter} <= {last_counter}")
    ptype = acoustic.TYPE_BROADCAST if data[0] >> 4 == TYPE_AUTH_BROADCAST else (
        acoustic.TYPE_BROADCAST_COMMAND)
    inner = bytes((ptype << 4 | (data[0] & 0x0F), body[1])) + body[2 + COUNTER_BYTES:]
    try:
        pkt = acoustic.decode(inner)
    except acoustic.AcousticCodecError as e:
        raise AuthError("malformed", str(e)) from e
    assert isinstance(pkt, acoustic.Broadcast)
    return pkt, counter


def parse_key(hex_key: str) -> bytes:
    """The fleet key from its hex form; ValueError if not hex or shorter than 16 bytes."""
    key = bytes.fromhex(hex_key)
    if len(key) < MIN_KEY_BYTES:
        raise ValueError(f"key of {len(key)} bytes: at least {MIN_KEY_BYTES} (32 hex digits)")
    return key
