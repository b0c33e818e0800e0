"""Sans-I/O codec of the acoustic packets (at most 64 bytes each).

A MessagePack map per packet would not fit a useful swarm in the modem's 64-byte payload, so the
acoustic payloads (the ``payload`` of the ``tx/broadcast``, ``tx/reply``/``tx/unicast`` and
``rx/...`` modem messages) use this compact, bit-packed, big-endian format. This module only turns
dataclasses into bytes and back: no I/O, no clocks, standard library only.

Two packets exist: the Floater's **broadcast** (latest range, range rate and measurement age of up
to 12 agents, plus at most one pending operator command) and the agent's **status reply** (what an
agent's modem attaches to its answer to the Floater's ping).

Byte 0 of every packet
======================

=====  ==========================================================================
bits   meaning
=====  ==========================================================================
7..4   packet type: ``0x1`` broadcast, ``0x2`` broadcast with a command section,
       ``0x3`` status reply; ``0x0`` and ``0x4..0xF`` are reserved (rejected)
3..0   format version, currently ``1`` (anything else is rejected)
=====  ==========================================================================

So byte 0 is ``0x11``, ``0x21`` or ``0x31``.

Broadcast (type 1 or 2)
=======================

======  =====  ================================================================
offset  size   field
======  =====  ================================================================
0       1      type/version (``0x11`` no command, ``0x21`` command present)
1       1      broadcast seq, 0..255 (wraps)
2       3..12  command section, only if type 2 (see below)
..      5*N    N entries, N = remaining length / 5 (the remainder must be 0)
======  =====  ================================================================

N is implied by the packet length: a packet cut exactly at an entry boundary is
indistinguishable from a shorter broadcast (the modem's own CRC guards against that). Agent ids
must be distinct within one broadcast.

Entry (5 bytes = 40 bits, big-endian, most significant bit first)
-----------------------------------------------------------------

======  ====  =====================================================================
bits    size  field
======  ====  =====================================================================
39..33  7     agent_id, 1..127 (0 is rejected)
32..31  2     seq: the Floater's ranging-measurement counter of this agent, mod 4
30..15  16    range, unsigned, units 0.02 m: 0..65535 = 0..1310.70 m; larger values
              saturate to 65535
14..7   8     range rate, two's complement, units 0.01 m/s: -127..+127 =
              -1.27..+1.27 m/s (clipped); -128 (``0x80``) = not available
6..0    7     age: time from the measurement to the start of this broadcast, units
              0.1 s: 0..126 = 0..12.6 s; 127 = "12.7 s or more" (saturated)
======  ====  =====================================================================

i.e. ``value = id << 33 | seq << 31 | range << 15 | (rate & 0xFF) << 7 | age`` written as
5 big-endian bytes. Example: agent 5, seq 2, 123.46 m, -0.35 m/s, 1.5 s gives
``0B 0C 0E EE 8F``.

Command section (3 header bytes + op arguments)
-----------------------------------------------

Offsets are from the start of the section (packet byte 2).

======  ====  =====================================================================
offset  size  field
======  ====  =====================================================================
0       1     command seq, 0..255 (the operator's command counter)
1       1     target: 0 = all agents, else agent id 1..127 (bit 7 must be 0)
2       1     op: 0 start, 1 stop, 2 abort, 3 set_behaviour, 4 set_shape
======  ====  =====================================================================

Arguments, by op (floats are IEEE 754 big-endian: float16 = ``struct`` ``>e``, float32 = ``>f``):

* ``start`` / ``stop`` / ``abort``: none (command = 3 bytes).
* ``set_behaviour`` (7 bytes, command = 10 bytes):

  ======  ====  ================================================================
  offset  size  field
  ======  ====  ================================================================
  3       1     bits 1..0 behaviour (0 heb-fencing, 1 heb-milling, 2 rvb-fencing,
                3 rvb-milling); bit 2 direction (0: D = +1 clockwise, 1: D = -1);
                bits 7..3 reserved, must be 0
  4       2     k, milling gain, deg/m, float16
  6       2     k_rate, deg/s, float16
  8       2     dpsi, RVB fencing rotation step, deg, float16
  ======  ====  ================================================================

* ``set_shape`` (9 bytes, command = 12 bytes):

  ======  ====  ================================================================
  offset  size  field
  ======  ====  ================================================================
  3       1     shape: 0 circle, 1 square, 2 star, 3 ellipse (other values rejected)
  4       4     a: circle radius / square side / star outer vertex / ellipse A, m,
                float32
  8       4     b: star inner (concave) coordinate / ellipse B, m, float32
  ======  ====  ================================================================

Non-finite floats are rejected both ways. Fields of :class:`Command` that do not belong to its
op are not transmitted (decode gives their defaults).

Entries that fit (``broadcast_capacity``): 12 with no command (2 + 60 = 62 bytes), 11 with
start/stop/abort (2 + 3 + 55 = 60), 10 with set_behaviour (2 + 10 + 50 = 62) or set_shape
(2 + 12 + 50 = 64).

Status reply (type 3, exactly 6 bytes)
======================================

======  ====  =====================================================================
offset  size  field
======  ====  =====================================================================
0       1     type/version ``0x31``
1       1     bits 7..6 behaviour (codes as above); bits 5..3 state (0 idle,
              1 running, 2 stopped, 3 aborted, 4 failsafe; 5..7 rejected);
              bits 2..0 reserved, must be 0
2       1     cmd_seq: last operator command seq applied, 0..255
3       1     compass heading, units 360/256 deg, 0..255 (heading wrapped to [0, 360))
4       1     depth, units 0.1 m, 0..255 = 0..25.5 m (outside: rejected)
5       1     flags (bit 0 estimator valid, bit 1 outside boundary, others free)
======  ====  =====================================================================

Encoding
========

Values are rounded to the nearest code (Python ``round``: ties to even). A value whose code is
out of range raises :class:`AcousticCodecError`, except the entry's range (saturates), range rate
(clipped) and age (saturates). Integer fields accept anything with ``__index__`` (``int``, numpy
integers) and reject floats. ``decode`` validates every field and raises
:class:`AcousticCodecError` (a ``ValueError``) naming the byte and field for any malformed input.
"""

from __future__ import annotations

import functools
import math
import operator
import struct
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = [
    "AGENT_STATES",
    "BEHAVIOURS",
    "COMMAND_OPS",
    "ENTRY_BYTES",
    "MAX_PACKET_BYTES",
    "SHAPE_KINDS",
    "STATUS_BYTES",
    "AcousticCodecError",
    "Broadcast",
    "BroadcastEntry",
    "Command",
    "StatusReply",
    "broadcast_capacity",
    "command_size",
    "decode",
    "encode_broadcast",
    "encode_status",
]

MAX_PACKET_BYTES = 64
VERSION = 1

TYPE_BROADCAST = 0x1
TYPE_BROADCAST_COMMAND = 0x2
TYPE_STATUS = 0x3

BROADCAST_HEADER_BYTES = 2
ENTRY_BYTES = 5
COMMAND_HEADER_BYTES = 3
STATUS_BYTES = 6

BEHAVIOURS = ("heb-fencing", "heb-milling", "rvb-fencing", "rvb-milling")
AGENT_STATES = ("idle", "running", "stopped", "aborted", "failsafe")
SHAPE_KINDS = ("circle", "square", "star", "ellipse")
COMMAND_OPS = ("start", "stop", "abort", "set_behaviour", "set_shape")

# Resolutions and limits of the entry fields.
RANGE_RESOLUTION_M = 0.02
RANGE_MAX_CODE = 0xFFFF
RANGE_MAX_M = round(RANGE_MAX_CODE * RANGE_RESOLUTION_M, 2)  # 1310.7
RANGE_RATE_RESOLUTION_MPS = 0.01
RANGE_RATE_MAX_CODE = 127
RANGE_RATE_MAX_MPS = round(RANGE_RATE_MAX_CODE * RANGE_RATE_RESOLUTION_MPS, 2)  # 1.27
RANGE_RATE_NONE_CODE = -128
AGE_RESOLUTION_S = 0.1
AGE_SATURATED_CODE = 127
AGE_SATURATED_S = round(AGE_SATURATED_CODE * AGE_RESOLUTION_S, 1)  # 12.7, "or more"
DEPTH_RESOLUTION_M = 0.1
DEPTH_MAX_M = 25.5
HEADING_CODES = 256

# Host-side slack after a ping's listen window, one constant for the modem drivers
# (``ModemSettings.ping_margin_s``) and the Floater's scheduler (``SchedulerConfig.
# answer_margin_s``), docs/drivers.md "Ping deadlines": a driver gives a ping up this long after
# its window (the modem's report may still be crossing the serial line: a Micro-Modem's
# ``$CAMPR``, the S2C's ``AT?T`` round trip), and the scheduler waits as long again for that
# timeout to reach it over the bus, so that the driver, not the scheduler, ends a ping (a
# scheduler that gave up first sent its next ping while the driver still waited: the driver's
# late timeout then ended the new ping). Wall time: on a clock running X times faster it is X
# times as many simulated seconds (``hsurf sim --hil`` at time scale 5: 1 s).
PING_REPORT_MARGIN_S = 0.2

_ARG_BYTES = {"start": 0, "stop": 0, "abort": 0, "set_behaviour": 7, "set_shape": 9}
_F16 = struct.Struct(">e")
_F32 = struct.Struct(">f")


class AcousticCodecError(ValueError):
    """An acoustic packet, or a value to put in one, that the format cannot carry."""


@dataclass(frozen=True, slots=True)
class BroadcastEntry:
    """One agent's latest ranging result, as the Floater broadcasts it."""

    agent_id: int
    seq: int
    range_m: float
    range_rate_mps: float | None
    age_s: float


@dataclass(frozen=True, slots=True)
class Command:
    """An operator command riding in a broadcast; only the op's own arguments are sent."""

    seq: int
    target: int
    op: str
    behaviour: str | None = None
    direction: int = 1
    k_deg_per_m: float = 20.0
    k_rate_deg_s: float = 0.0
    dpsi_deg: float = 20.0
    shape: str | None = None
    a_m: float = 0.0
    b_m: float = 0.0


@dataclass(frozen=True, slots=True)
class Broadcast:
    """The Floater's broadcast: entries for up to 12 agents and at most one command."""

    seq: int
    entries: tuple[BroadcastEntry, ...]
    command: Command | None = None


@dataclass(frozen=True, slots=True)
class StatusReply:
    """What an agent's modem attaches to its ping answer (6 bytes on the wire)."""

    behaviour: str
    state: str
    cmd_seq: int
    heading_rad: float
    depth_m: float
    flags: int = 0


# --------------------------------------------------------------------------- encode helpers


def _int(value: object, lo: int, hi: int, field: str) -> int:
    try:
        v = operator.index(value)  # type: ignore[arg-type]
    except TypeError:
        raise AcousticCodecError(
            f"{field}: expected an integer, got {type(value).__name__} {value!r}"
        ) from None
    if not lo <= v <= hi:
        raise AcousticCodecError(f"{field}: {v} is outside {lo}..{hi}")
    return v


def _float(value: object, field: str) -> float:
    if isinstance(value, str | bytes | bytearray):
        raise AcousticCodecError(f"{field}: expected a number, got {type(value).__name__}")
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise AcousticCodecError(
            f"{field}: expected a number, got {type(value).__name__} {value!r}"
        ) from None
    if math.isnan(v):
        raise AcousticCodecError(f"{field}: NaN cannot be encoded")
    return v


def _finite(value: object, field: str) -> float:
    v = _float(value, field)
    if math.isinf(v):
        raise AcousticCodecError(f"{field}: {v} cannot be encoded (not finite)")
    return v


def _enum(value: object, names: tuple[str, ...], field: str) -> int:
    if not isinstance(value, str) or value not in names:
        raise AcousticCodecError(f"{field}: {value!r} is not one of {', '.join(names)}")
    return names.index(value)


def _pack_float(fmt: struct.Struct, value: object, field: str) -> bytes:
    v = _finite(value, field)
    try:
        return fmt.pack(v)
    except (OverflowError, struct.error):
        kind = "float16" if fmt is _F16 else "float32"
        raise AcousticCodecError(f"{field}: {v} is too large for {kind}") from None


def _entry_codes(e: BroadcastEntry, where: str) -> int:
    agent_id = _int(e.agent_id, 1, 127, f"{where} agent_id")
    seq = _int(e.seq, 0, 3, f"{where} seq")

    r = _float(e.range_m, f"{where} range_m")
    if r < -RANGE_RESOLUTION_M / 2:
        raise AcousticCodecError(f"{where} range_m: {r} m is negative")
    r_code = RANGE_MAX_CODE if r >= RANGE_MAX_M else max(0, round(r / RANGE_RESOLUTION_M))

    if e.range_rate_mps is None:
        rate_code = RANGE_RATE_NONE_CODE
    else:
        rr = _float(e.range_rate_mps, f"{where} range_rate_mps")
        rr = max(-RANGE_RATE_MAX_MPS, min(RANGE_RATE_MAX_MPS, rr))
        rate_code = round(rr / RANGE_RATE_RESOLUTION_MPS)
        rate_code = max(-RANGE_RATE_MAX_CODE, min(RANGE_RATE_MAX_CODE, rate_code))

    age = _float(e.age_s, f"{where} age_s")
    if age < -AGE_RESOLUTION_S / 2:
        raise AcousticCodecError(f"{where} age_s: {age} s is negative")
    if age >= AGE_SATURATED_S:
        age_code = AGE_SATURATED_CODE
    else:
        age_code = min(AGE_SATURATED_CODE, max(0, round(age / AGE_RESOLUTION_S)))

    return agent_id << 33 | seq << 31 | r_code << 15 | (rate_code & 0xFF) << 7 | age_code


def _encode_command(c: Command) -> bytes:
    if not isinstance(c, Command):
        raise AcousticCodecError(f"command: expected a Command, got {type(c).__name__}")
    seq = _int(c.seq, 0, 255, "command seq")
    target = _int(c.target, 0, 127, "command target")
    op = _enum(c.op, COMMAND_OPS, "command op")
    out = bytearray((seq, target, op))
    if c.op == "set_behaviour":
        behaviour = _enum(c.behaviour, BEHAVIOURS, "command behaviour")
        direction = _int(c.direction, -1, 1, "command direction")
        if direction == 0:
            raise AcousticCodecError("command direction: must be +1 (clockwise) or -1, got 0")
        out.append(behaviour | (0x04 if direction == -1 else 0))
        out += _pack_float(_F16, c.k_deg_per_m, "command k_deg_per_m")
        out += _pack_float(_F16, c.k_rate_deg_s, "command k_rate_deg_s")
        out += _pack_float(_F16, c.dpsi_deg, "command dpsi_deg")
    elif c.op == "set_shape":
        out.append(_enum(c.shape, SHAPE_KINDS, "command shape"))
        out += _pack_float(_F32, c.a_m, "command a_m")
        out += _pack_float(_F32, c.b_m, "command b_m")
    return bytes(out)


# --------------------------------------------------------------------------- public encode


def command_size(command: Command) -> int:
    """Bytes the command section takes in a broadcast (3 + the op's arguments)."""
    if not isinstance(command, Command):
        raise AcousticCodecError(f"command: expected a Command, got {type(command).__name__}")
    _enum(command.op, COMMAND_OPS, "command op")
    return COMMAND_HEADER_BYTES + _ARG_BYTES[command.op]


def broadcast_capacity(command: Command | None) -> int:
    """Largest number of entries a broadcast carrying ``command`` can hold (12 with none)."""
    used = BROADCAST_HEADER_BYTES + (0 if command is None else command_size(command))
    return (MAX_PACKET_BYTES - used) // ENTRY_BYTES


def encode_broadcast(b: Broadcast) -> bytes:
    """Encode a broadcast; raises :class:`AcousticCodecError` if it does not fit or is invalid."""
    if not isinstance(b, Broadcast):
        raise AcousticCodecError(f"broadcast: expected a Broadcast, got {type(b).__name__}")
    seq = _int(b.seq, 0, 255, "broadcast seq")
    try:
        entries: Sequence[BroadcastEntry] = tuple(b.entries)
    except TypeError:
        raise AcousticCodecError(
            f"broadcast entries: expected a sequence, got {type(b.entries).__name__}"
        ) from None
    capacity = broadcast_capacity(b.command)
    if len(entries) > capacity:
        what = "no command" if b.command is None else f"a {b.command.op} command"
        raise AcousticCodecError(
            f"broadcast entries: {len(entries)} entries do not fit in {MAX_PACKET_BYTES} bytes "
            f"with {what} (at most {capacity})"
        )
    ptype = TYPE_BROADCAST if b.command is None else TYPE_BROADCAST_COMMAND
    out = bytearray((ptype << 4 | VERSION, seq))
    if b.command is not None:
        out += _encode_command(b.command)
    seen: set[int] = set()
    for i, e in enumerate(entries):
        where = f"entry {i}"
        if not isinstance(e, BroadcastEntry):
            raise AcousticCodecError(f"{where}: expected a BroadcastEntry, got {type(e).__name__}")
        value = _entry_codes(e, where)
        agent_id = value >> 33
        if agent_id in seen:
            raise AcousticCodecError(f"{where} agent_id: agent {agent_id} appears twice")
        seen.add(agent_id)
        out += value.to_bytes(ENTRY_BYTES, "big")
    assert len(out) <= MAX_PACKET_BYTES
    return bytes(out)


def encode_status(s: StatusReply) -> bytes:
    """Encode an agent's status reply (6 bytes)."""
    if not isinstance(s, StatusReply):
        raise AcousticCodecError(f"status: expected a StatusReply, got {type(s).__name__}")
    behaviour = _enum(s.behaviour, BEHAVIOURS, "status behaviour")
    state = _enum(s.state, AGENT_STATES, "status state")
    cmd_seq = _int(s.cmd_seq, 0, 255, "status cmd_seq")
    heading = _finite(s.heading_rad, "status heading_rad")
    turns = (heading % (2.0 * math.pi)) / (2.0 * math.pi)
    heading_code = round(turns * HEADING_CODES) % HEADING_CODES
    depth = _finite(s.depth_m, "status depth_m")
    depth_code = round(depth / DEPTH_RESOLUTION_M) if -1.0 <= depth <= DEPTH_MAX_M + 1.0 else -1
    if not 0 <= depth_code <= 255:
        raise AcousticCodecError(f"status depth_m: {depth} m is outside 0..{DEPTH_MAX_M} m")
    flags = _int(s.flags, 0, 255, "status flags")
    return bytes(
        (
            TYPE_STATUS << 4 | VERSION,
            behaviour << 6 | state << 3,
            cmd_seq,
            heading_code,
            depth_code,
            flags,
        )
    )


# --------------------------------------------------------------------------- decode


def _decode_entry(chunk: bytes, offset: int, index: int) -> BroadcastEntry:
    value = int.from_bytes(chunk, "big")
    agent_id = value >> 33
    if agent_id == 0:
        raise AcousticCodecError(
            f"byte {offset} (entry {index}, agent_id): agent id 0 is not allowed"
        )
    seq = (value >> 31) & 0x3
    r_code = (value >> 15) & 0xFFFF
    rate_raw = (value >> 7) & 0xFF
    rate_code = rate_raw - 256 if rate_raw & 0x80 else rate_raw
    age_code = value & 0x7F
    rate = (
        None
        if rate_code == RANGE_RATE_NONE_CODE
        else round(rate_code * RANGE_RATE_RESOLUTION_MPS, 2)
    )
    return BroadcastEntry(
        agent_id=agent_id,
        seq=seq,
        range_m=round(r_code * RANGE_RESOLUTION_M, 2),
        range_rate_mps=rate,
        age_s=round(age_code * AGE_RESOLUTION_S, 1),
    )


def _unpack_float(fmt: struct.Struct, data: bytes, offset: int, field: str) -> float:
    (v,) = fmt.unpack_from(data, offset)
    if not math.isfinite(v):
        raise AcousticCodecError(f"byte {offset} (command {field}): {v} is not finite")
    return float(v)


def _decode_command(data: bytes, offset: int) -> tuple[Command, int]:
    n = len(data)
    if n < offset + COMMAND_HEADER_BYTES:
        raise AcousticCodecError(
            f"byte {n}: truncated command header (needs bytes {offset}..{offset + 2}, "
            f"packet has {n} bytes)"
        )
    seq, target, op_code = data[offset], data[offset + 1], data[offset + 2]
    if target > 127:
        raise AcousticCodecError(
            f"byte {offset + 1} (command target): {target} is not 0 (all) or an agent id 1..127"
        )
    if op_code >= len(COMMAND_OPS):
        raise AcousticCodecError(f"byte {offset + 2} (command op): unknown op code {op_code}")
    op = COMMAND_OPS[op_code]
    args = offset + COMMAND_HEADER_BYTES
    end = args + _ARG_BYTES[op]
    if n < end:
        raise AcousticCodecError(
            f"byte {n}: truncated {op} command (needs {end - offset} bytes from byte {offset}, "
            f"packet has {n} bytes)"
        )
    if op == "set_behaviour":
        arg = data[args]
        if arg & 0xF8:
            raise AcousticCodecError(
                f"byte {args} (command behaviour): reserved bits set in 0x{arg:02x}"
            )
        command = Command(
            seq=seq,
            target=target,
            op=op,
            behaviour=BEHAVIOURS[arg & 0x03],
            direction=-1 if arg & 0x04 else 1,
            k_deg_per_m=_unpack_float(_F16, data, args + 1, "k_deg_per_m"),
            k_rate_deg_s=_unpack_float(_F16, data, args + 3, "k_rate_deg_s"),
            dpsi_deg=_unpack_float(_F16, data, args + 5, "dpsi_deg"),
        )
    elif op == "set_shape":
        shape_code = data[args]
        if shape_code >= len(SHAPE_KINDS):
            raise AcousticCodecError(
                f"byte {args} (command shape): unknown shape code {shape_code}"
            )
        command = Command(
            seq=seq,
            target=target,
            op=op,
            shape=SHAPE_KINDS[shape_code],
            a_m=_unpack_float(_F32, data, args + 1, "a_m"),
            b_m=_unpack_float(_F32, data, args + 5, "b_m"),
        )
    else:
        command = Command(seq=seq, target=target, op=op)
    return command, end


def _decode_broadcast(data: bytes, with_command: bool) -> Broadcast:
    n = len(data)
    if n < BROADCAST_HEADER_BYTES:
        raise AcousticCodecError(f"byte {n}: truncated broadcast header (broadcast seq missing)")
    seq = data[1]
    offset = BROADCAST_HEADER_BYTES
    command: Command | None = None
    if with_command:
        command, offset = _decode_command(data, offset)
    rest = n - offset
    if rest % ENTRY_BYTES:
        full = rest // ENTRY_BYTES
        raise AcousticCodecError(
            f"byte {offset + full * ENTRY_BYTES}: {rest % ENTRY_BYTES} trailing bytes after "
            f"{full} entries (entries are {ENTRY_BYTES} bytes; truncated or corrupt packet)"
        )
    entries: list[BroadcastEntry] = []
    seen: set[int] = set()
    for index, start in enumerate(range(offset, n, ENTRY_BYTES)):
        entry = _decode_entry(data[start : start + ENTRY_BYTES], start, index)
        if entry.agent_id in seen:
            raise AcousticCodecError(
                f"byte {start} (entry {index}, agent_id): agent {entry.agent_id} appears twice"
            )
        seen.add(entry.agent_id)
        entries.append(entry)
    return Broadcast(seq=seq, entries=tuple(entries), command=command)


def _decode_status(data: bytes) -> StatusReply:
    n = len(data)
    if n < STATUS_BYTES:
        raise AcousticCodecError(
            f"byte {n}: truncated status reply ({n} bytes, needs {STATUS_BYTES})"
        )
    if n > STATUS_BYTES:
        raise AcousticCodecError(
            f"byte {STATUS_BYTES}: {n - STATUS_BYTES} trailing bytes after the status reply"
        )
    b1 = data[1]
    if b1 & 0x07:
        raise AcousticCodecError(f"byte 1 (status): reserved bits set in 0x{b1:02x}")
    state_code = (b1 >> 3) & 0x07
    if state_code >= len(AGENT_STATES):
        raise AcousticCodecError(f"byte 1 (status state): unknown state code {state_code}")
    return StatusReply(
        behaviour=BEHAVIOURS[b1 >> 6],
        state=AGENT_STATES[state_code],
        cmd_seq=data[2],
        heading_rad=data[3] * (2.0 * math.pi / HEADING_CODES),
        depth_m=round(data[4] * DEPTH_RESOLUTION_M, 1),
        flags=data[5],
    )


def decode(data: bytes | bytearray | memoryview) -> Broadcast | StatusReply:
    """Decode one acoustic packet; raises :class:`AcousticCodecError` for anything malformed."""
    if type(data) is bytes:  # the common case (every agent, every broadcast): no copy, no union
        return _decode_bytes(data)
    if not isinstance(data, bytes | bytearray | memoryview):
        raise AcousticCodecError(f"packet: expected bytes, got {type(data).__name__}")
    return _decode_bytes(bytes(data))


@functools.lru_cache(maxsize=256)
def _decode_bytes(data: bytes) -> Broadcast | StatusReply:
    # Every agent hears the same broadcast: it is decoded once (the results are frozen).
    n = len(data)
    if n == 0:
        raise AcousticCodecError("byte 0: empty packet")
    if n > MAX_PACKET_BYTES:
        raise AcousticCodecError(f"packet: {n} bytes, more than {MAX_PACKET_BYTES}")
    ptype, version = data[0] >> 4, data[0] & 0x0F
    if ptype not in (TYPE_BROADCAST, TYPE_BROADCAST_COMMAND, TYPE_STATUS):
        raise AcousticCodecError(f"byte 0 (packet type): unknown packet type {ptype}")
    if version != VERSION:
        raise AcousticCodecError(
            f"byte 0 (version): unsupported version {version} (this codec reads {VERSION})"
        )
    if ptype == TYPE_STATUS:
        return _decode_status(data)
    return _decode_broadcast(data, with_command=ptype == TYPE_BROADCAST_COMMAND)
