"""Tests of the 64-byte acoustic packet codec (common.acoustic)."""

from __future__ import annotations

import math
import struct
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.acoustic import (
    AGENT_STATES,
    BEHAVIOURS,
    COMMAND_OPS,
    MAX_PACKET_BYTES,
    SHAPE_KINDS,
    AcousticCodecError,
    Broadcast,
    BroadcastEntry,
    Command,
    StatusReply,
    broadcast_capacity,
    command_size,
    decode,
    encode_broadcast,
    encode_status,
)

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])

RANGE_RES = 0.02
RANGE_MAX = 1310.7
RATE_RES = 0.01
RATE_MAX = 1.27
AGE_RES = 0.1
AGE_SAT = 12.7
EPS = 1e-9


# --------------------------------------------------------------------------- helpers


def entry(agent_id: int = 1, **kw: object) -> BroadcastEntry:
    fields: dict[str, object] = {
        "seq": 0,
        "range_m": 10.0,
        "range_rate_mps": 0.0,
        "age_s": 0.5,
    }
    fields.update(kw)
    return BroadcastEntry(agent_id=agent_id, **fields)  # type: ignore[arg-type]


def entries(n: int) -> tuple[BroadcastEntry, ...]:
    return tuple(
        BroadcastEntry(
            agent_id=i + 1,
            seq=i % 4,
            range_m=10.0 + 3.5 * i,
            range_rate_mps=0.1 * (i - 6),
            age_s=0.3 * i,
        )
        for i in range(n)
    )


def one_of_each_command() -> list[Command]:
    return [
        Command(seq=1, target=0, op="start"),
        Command(seq=2, target=3, op="stop"),
        Command(seq=3, target=0, op="abort"),
        Command(
            seq=4,
            target=0,
            op="set_behaviour",
            behaviour="rvb-milling",
            direction=-1,
            k_deg_per_m=12.5,
            k_rate_deg_s=1.5,
            dpsi_deg=20.0,
        ),
        Command(seq=5, target=7, op="set_shape", shape="star", a_m=30.0, b_m=10.0),
    ]


def f16(x: float) -> float:
    return float(struct.unpack(">e", struct.pack(">e", x))[0])


def f32(x: float) -> float:
    return float(struct.unpack(">f", struct.pack(">f", x))[0])


def valid_broadcast_bytes() -> bytes:
    return encode_broadcast(Broadcast(seq=9, entries=entries(3)))


def with_command_bytes(command: Command, n: int = 2) -> bytes:
    return encode_broadcast(Broadcast(seq=9, entries=entries(n), command=command))


def valid_status() -> StatusReply:
    return StatusReply(
        behaviour="heb-milling",
        state="running",
        cmd_seq=42,
        heading_rad=math.pi / 2,
        depth_m=2.5,
        flags=0b11,
    )


def assert_entry_close(orig: BroadcastEntry, dec: BroadcastEntry) -> None:
    assert dec.agent_id == orig.agent_id
    assert dec.seq == orig.seq
    assert abs(dec.range_m - min(orig.range_m, RANGE_MAX)) <= RANGE_RES / 2 + EPS
    assert 0.0 <= dec.range_m <= RANGE_MAX
    if orig.range_rate_mps is None:
        assert dec.range_rate_mps is None
    else:
        clipped = max(-RATE_MAX, min(RATE_MAX, orig.range_rate_mps))
        assert dec.range_rate_mps is not None
        assert abs(dec.range_rate_mps - clipped) <= RATE_RES / 2 + EPS
    if orig.age_s >= AGE_SAT:
        assert dec.age_s == AGE_SAT
    else:
        assert abs(dec.age_s - orig.age_s) <= AGE_RES / 2 + EPS
    assert 0.0 <= dec.age_s <= AGE_SAT


def assert_command_close(orig: Command, dec: Command) -> None:
    assert (dec.seq, dec.target, dec.op) == (orig.seq, orig.target, orig.op)
    if orig.op == "set_behaviour":
        assert dec.behaviour == orig.behaviour
        assert dec.direction == orig.direction
        for name in ("k_deg_per_m", "k_rate_deg_s", "dpsi_deg"):
            x, y = getattr(orig, name), getattr(dec, name)
            assert y == f16(x)
            assert abs(y - x) <= abs(x) * 2.0**-11 + 2.0**-25
        assert dec.shape is None
    elif orig.op == "set_shape":
        assert dec.shape == orig.shape
        for name in ("a_m", "b_m"):
            x, y = getattr(orig, name), getattr(dec, name)
            assert y == f32(x)
            assert abs(y - x) <= abs(x) * 2.0**-24 + 1e-45
        assert dec.behaviour is None
    else:
        assert dec == Command(seq=orig.seq, target=orig.target, op=orig.op)


# --------------------------------------------------------------------------- strategies

entry_st = st.builds(
    BroadcastEntry,
    agent_id=st.integers(1, 127),
    seq=st.integers(0, 3),
    range_m=st.floats(0.0, 1500.0),
    range_rate_mps=st.none() | st.floats(-3.0, 3.0),
    age_s=st.floats(0.0, 30.0),
)

f16_st = st.floats(-65000.0, 65000.0)
f32_st = st.floats(-1e7, 1e7)

command_st = st.one_of(
    st.builds(
        Command,
        seq=st.integers(0, 255),
        target=st.integers(0, 127),
        op=st.sampled_from(("start", "stop", "abort")),
    ),
    st.builds(
        Command,
        seq=st.integers(0, 255),
        target=st.integers(0, 127),
        op=st.just("set_behaviour"),
        behaviour=st.sampled_from(BEHAVIOURS),
        direction=st.sampled_from((1, -1)),
        k_deg_per_m=f16_st,
        k_rate_deg_s=f16_st,
        dpsi_deg=f16_st,
    ),
    st.builds(
        Command,
        seq=st.integers(0, 255),
        target=st.integers(0, 127),
        op=st.just("set_shape"),
        shape=st.sampled_from(SHAPE_KINDS),
        a_m=f32_st,
        b_m=f32_st,
    ),
)


@st.composite
def broadcast_st(draw: st.DrawFn) -> Broadcast:
    command = draw(st.none() | command_st)
    cap = broadcast_capacity(command)
    es = draw(st.lists(entry_st, max_size=cap, unique_by=lambda e: e.agent_id))
    return Broadcast(seq=draw(st.integers(0, 255)), entries=tuple(es), command=command)


status_st = st.builds(
    StatusReply,
    behaviour=st.sampled_from(BEHAVIOURS),
    state=st.sampled_from(AGENT_STATES),
    cmd_seq=st.integers(0, 255),
    heading_rad=st.floats(-20.0, 20.0),
    depth_m=st.floats(0.0, 25.5),
    flags=st.integers(0, 255),
)


# --------------------------------------------------------------------------- constants


def test_public_constants() -> None:
    assert MAX_PACKET_BYTES == 64
    assert BEHAVIOURS == ("heb-fencing", "heb-milling", "rvb-fencing", "rvb-milling")
    assert AGENT_STATES == ("idle", "running", "stopped", "aborted", "failsafe")
    assert SHAPE_KINDS == ("circle", "square", "star", "ellipse")
    assert COMMAND_OPS == ("start", "stop", "abort", "set_behaviour", "set_shape")
    assert issubclass(AcousticCodecError, ValueError)


# --------------------------------------------------------------------------- exact bytes


def test_hand_computed_entry_bytes() -> None:
    # agent 5 = 0000101, seq 2 = 10, range 123.46 m / 0.02 = 6173 = 0001100000011101,
    # rate -0.35 m/s / 0.01 = -35 = 0xDD = 11011101, age 1.5 s / 0.1 = 15 = 0001111:
    # 00001011 00001100 00001110 11101110 10001111 = 0B 0C 0E EE 8F
    e = BroadcastEntry(agent_id=5, seq=2, range_m=123.46, range_rate_mps=-0.35, age_s=1.5)
    data = encode_broadcast(Broadcast(seq=7, entries=(e,)))
    assert data == bytes([0x11, 0x07, 0x0B, 0x0C, 0x0E, 0xEE, 0x8F])
    assert decode(data) == Broadcast(seq=7, entries=(e,))


def test_hand_computed_none_rate_and_saturated_age_bytes() -> None:
    # agent 127, seq 3, range 0, rate None (-128 = 0x80), age saturated (127):
    # 1111111 11 0000000000000000 10000000 1111111 = FF 80 00 40 7F
    e = BroadcastEntry(agent_id=127, seq=3, range_m=0.0, range_rate_mps=None, age_s=99.0)
    data = encode_broadcast(Broadcast(seq=0, entries=(e,)))
    assert data == bytes([0x11, 0x00, 0xFF, 0x80, 0x00, 0x40, 0x7F])
    (dec,) = decode(data).entries  # type: ignore[union-attr]
    assert dec == BroadcastEntry(127, 3, 0.0, None, 12.7)


def test_hand_computed_command_bytes() -> None:
    cmd = Command(seq=5, target=0, op="set_shape", shape="circle", a_m=30.0, b_m=0.0)
    data = encode_broadcast(Broadcast(seq=1, entries=(), command=cmd))
    assert data == bytes.fromhex("21 01 05 00 04 00 41f00000 00000000")
    beh = Command(seq=6, target=2, op="set_behaviour", behaviour="heb-fencing", direction=-1)
    data = encode_broadcast(Broadcast(seq=1, entries=(), command=beh))
    # behaviour byte 0b100 (code 0, D = -1); 20.0 = 0x4D00, 0.0 = 0x0000 in float16
    assert data == bytes.fromhex("21 01 06 02 03 04 4d00 0000 4d00")
    stop = encode_broadcast(Broadcast(seq=2, entries=(), command=Command(9, 0, "stop")))
    assert stop == bytes.fromhex("21 02 09 00 01")


def test_hand_computed_status_bytes() -> None:
    data = encode_status(valid_status())
    # heb-milling = 1 << 6, running = 1 << 3; heading pi/2 = 64/256 turn; depth 25 * 0.1 m
    assert data == bytes([0x31, 0x48, 42, 64, 25, 0x03])
    assert decode(data) == valid_status()
    assert len(data) <= 8


# --------------------------------------------------------------------------- round trips


@FUZZ
@given(broadcast_st())
def test_broadcast_round_trip(b: Broadcast) -> None:
    data = encode_broadcast(b)
    assert len(data) <= MAX_PACKET_BYTES
    dec = decode(data)
    assert isinstance(dec, Broadcast)
    assert dec.seq == b.seq
    assert len(dec.entries) == len(b.entries)
    for orig, got in zip(b.entries, dec.entries, strict=True):
        assert_entry_close(orig, got)
    if b.command is None:
        assert dec.command is None
    else:
        assert dec.command is not None
        assert_command_close(b.command, dec.command)
    # what decodes re-encodes to the same bytes
    assert encode_broadcast(dec) == data


@FUZZ
@given(status_st)
def test_status_round_trip(s: StatusReply) -> None:
    data = encode_status(s)
    assert len(data) == 6
    dec = decode(data)
    assert isinstance(dec, StatusReply)
    assert (dec.behaviour, dec.state, dec.cmd_seq, dec.flags) == (
        s.behaviour,
        s.state,
        s.cmd_seq,
        s.flags,
    )
    assert 0.0 <= dec.heading_rad < 2 * math.pi
    diff = (dec.heading_rad - s.heading_rad + math.pi) % (2 * math.pi) - math.pi
    assert abs(diff) <= math.pi / 256 + EPS
    assert abs(dec.depth_m - s.depth_m) <= 0.05 + EPS
    assert encode_status(dec) == data


def test_round_trip_keeps_exact_values_on_the_grid() -> None:
    es = (
        BroadcastEntry(1, 0, 0.0, 0.0, 0.0),
        BroadcastEntry(2, 1, 30.02, 1.27, 12.6),
        BroadcastEntry(3, 2, 1310.7, -1.27, 12.7),
        BroadcastEntry(4, 3, 0.02, -0.01, 0.1),
    )
    assert decode(encode_broadcast(Broadcast(seq=255, entries=es))) == Broadcast(255, es)


def test_command_fields_of_other_ops_are_not_sent() -> None:
    cmd = Command(seq=1, target=0, op="start", behaviour="heb-milling", shape="circle", a_m=3)
    dec = decode(encode_broadcast(Broadcast(seq=0, entries=(), command=cmd)))
    assert isinstance(dec, Broadcast)
    assert dec.command == Command(seq=1, target=0, op="start")


def test_numpy_integers_and_floats_are_accepted() -> None:
    e = BroadcastEntry(
        agent_id=np.int64(3),  # type: ignore[arg-type]
        seq=np.uint8(1),  # type: ignore[arg-type]
        range_m=np.float64(12.34),
        range_rate_mps=np.float32(0.25),  # type: ignore[arg-type]
        age_s=np.float64(0.2),
    )
    dec = decode(encode_broadcast(Broadcast(seq=np.int32(4), entries=(e,))))  # type: ignore[arg-type]
    assert dec == Broadcast(seq=4, entries=(BroadcastEntry(3, 1, 12.34, 0.25, 0.2),))


def test_decode_accepts_bytearray_and_memoryview() -> None:
    data = valid_broadcast_bytes()
    assert decode(bytearray(data)) == decode(data)
    assert decode(memoryview(data)) == decode(data)


# --------------------------------------------------------------------------- byte budget


def test_twelve_entries_fit_without_command() -> None:
    data = encode_broadcast(Broadcast(seq=0, entries=entries(12)))
    assert len(data) == 62
    assert len(data) <= MAX_PACKET_BYTES
    assert broadcast_capacity(None) == 12
    dec = decode(data)
    assert isinstance(dec, Broadcast)
    assert [e.agent_id for e in dec.entries] == list(range(1, 13))


def test_encode_refuses_thirteen_entries() -> None:
    with pytest.raises(AcousticCodecError, match="13 entries"):
        encode_broadcast(Broadcast(seq=0, entries=entries(13)))


@pytest.mark.parametrize(
    ("op", "size", "capacity"),
    [
        ("start", 3, 11),
        ("stop", 3, 11),
        ("abort", 3, 11),
        ("set_behaviour", 10, 10),
        ("set_shape", 12, 10),
    ],
)
def test_capacity_with_each_command(op: str, size: int, capacity: int) -> None:
    (cmd,) = [c for c in one_of_each_command() if c.op == op]
    assert command_size(cmd) == size
    assert broadcast_capacity(cmd) == capacity
    data = encode_broadcast(Broadcast(seq=1, entries=entries(capacity), command=cmd))
    assert len(data) == 2 + size + 5 * capacity
    assert len(data) <= MAX_PACKET_BYTES
    dec = decode(data)
    assert isinstance(dec, Broadcast)
    assert len(dec.entries) == capacity
    with pytest.raises(AcousticCodecError, match=f"at most {capacity}"):
        encode_broadcast(Broadcast(seq=1, entries=entries(capacity + 1), command=cmd))


def test_command_size_rejects_unknown_op() -> None:
    with pytest.raises(AcousticCodecError, match="op"):
        command_size(Command(seq=0, target=0, op="dance"))


# --------------------------------------------------------------------------- None, saturation


def test_none_range_rate_round_trips_and_differs_from_minus_clip() -> None:
    es = (
        entry(1, range_rate_mps=None),
        entry(2, range_rate_mps=-1.28),
        entry(3, range_rate_mps=-9),
    )
    dec = decode(encode_broadcast(Broadcast(seq=0, entries=es)))
    assert isinstance(dec, Broadcast)
    assert [e.range_rate_mps for e in dec.entries] == [None, -1.27, -1.27]


@pytest.mark.parametrize(
    ("kw", "field", "expected"),
    [
        ({"range_m": 1310.7}, "range_m", 1310.7),
        ({"range_m": 1310.71}, "range_m", 1310.7),
        ({"range_m": 5000.0}, "range_m", 1310.7),
        ({"range_m": math.inf}, "range_m", 1310.7),
        ({"range_m": -0.005}, "range_m", 0.0),
        ({"range_rate_mps": 1.27}, "range_rate_mps", 1.27),
        ({"range_rate_mps": 1.3}, "range_rate_mps", 1.27),
        ({"range_rate_mps": math.inf}, "range_rate_mps", 1.27),
        ({"range_rate_mps": -50.0}, "range_rate_mps", -1.27),
        ({"range_rate_mps": -math.inf}, "range_rate_mps", -1.27),
        ({"age_s": 12.6}, "age_s", 12.6),
        ({"age_s": 12.7}, "age_s", 12.7),
        ({"age_s": 13.0}, "age_s", 12.7),
        ({"age_s": 1e9}, "age_s", 12.7),
        ({"age_s": math.inf}, "age_s", 12.7),
    ],
)
def test_saturation_and_clipping(kw: dict[str, float], field: str, expected: float) -> None:
    dec = decode(encode_broadcast(Broadcast(seq=0, entries=(entry(1, **kw),))))
    assert isinstance(dec, Broadcast)
    assert getattr(dec.entries[0], field) == expected


# --------------------------------------------------------------------------- encode errors


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"agent_id": 0}, "agent_id"),
        ({"agent_id": 128}, "agent_id"),
        ({"agent_id": 3.0}, "agent_id"),
        ({"seq": 4}, "seq"),
        ({"seq": -1}, "seq"),
        ({"range_m": -1.0}, "range_m"),
        ({"range_m": -math.inf}, "range_m"),
        ({"range_m": math.nan}, "range_m"),
        ({"range_m": "12"}, "range_m"),
        ({"range_rate_mps": math.nan}, "range_rate_mps"),
        ({"age_s": -0.2}, "age_s"),
        ({"age_s": -math.inf}, "age_s"),
        ({"age_s": math.nan}, "age_s"),
    ],
)
def test_encode_rejects_bad_entry(kw: dict[str, Any], match: str) -> None:
    e = replace(entry(1), **kw)
    with pytest.raises(AcousticCodecError, match=match):
        encode_broadcast(Broadcast(seq=0, entries=(entry(2), e)))


def test_encode_rejects_bad_broadcast() -> None:
    with pytest.raises(AcousticCodecError, match="seq"):
        encode_broadcast(Broadcast(seq=256, entries=()))
    with pytest.raises(AcousticCodecError, match="twice"):
        encode_broadcast(Broadcast(seq=0, entries=(entry(4), entry(4))))
    with pytest.raises(AcousticCodecError, match="Broadcast"):
        encode_broadcast("not a broadcast")  # type: ignore[arg-type]
    with pytest.raises(AcousticCodecError, match="BroadcastEntry"):
        encode_broadcast(Broadcast(seq=0, entries=((1, 0, 1.0, 0.0, 0.0),)))  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("cmd", "match"),
    [
        (Command(seq=256, target=0, op="start"), "command seq"),
        (Command(seq=0, target=128, op="start"), "target"),
        (Command(seq=0, target=-1, op="start"), "target"),
        (Command(seq=0, target=0, op="explode"), "op"),
        (Command(seq=0, target=0, op="set_behaviour"), "behaviour"),
        (Command(seq=0, target=0, op="set_behaviour", behaviour="swim"), "behaviour"),
        (Command(0, 0, "set_behaviour", behaviour="heb-milling", direction=0), "direction"),
        (Command(0, 0, "set_behaviour", behaviour="heb-milling", direction=2), "direction"),
        (Command(0, 0, "set_behaviour", behaviour="heb-milling", k_deg_per_m=7e4), "float16"),
        (Command(0, 0, "set_behaviour", behaviour="heb-milling", dpsi_deg=math.nan), "dpsi"),
        (Command(0, 0, "set_behaviour", behaviour="heb-milling", k_rate_deg_s=math.inf), "rate"),
        (Command(seq=0, target=0, op="set_shape"), "shape"),
        (Command(seq=0, target=0, op="set_shape", shape="blob"), "shape"),
        (Command(0, 0, "set_shape", shape="circle", a_m=1e39), "float32"),
        (Command(0, 0, "set_shape", shape="ellipse", b_m=-math.inf), "b_m"),
    ],
)
def test_encode_rejects_bad_command(cmd: Command, match: str) -> None:
    with pytest.raises(AcousticCodecError, match=match):
        encode_broadcast(Broadcast(seq=0, entries=(), command=cmd))


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"behaviour": "heb"}, "behaviour"),
        ({"state": "sleeping"}, "state"),
        ({"cmd_seq": 256}, "cmd_seq"),
        ({"cmd_seq": -1}, "cmd_seq"),
        ({"heading_rad": math.nan}, "heading"),
        ({"heading_rad": math.inf}, "heading"),
        ({"depth_m": -0.1}, "depth"),
        ({"depth_m": 25.6}, "depth"),
        ({"depth_m": 1e308}, "depth"),
        ({"flags": 256}, "flags"),
        ({"flags": -1}, "flags"),
    ],
)
def test_encode_rejects_bad_status(kw: dict[str, Any], match: str) -> None:
    with pytest.raises(AcousticCodecError, match=match):
        encode_status(replace(valid_status(), **kw))


def test_status_heading_wraps() -> None:
    for heading, code in [(-math.pi / 2, 192), (2 * math.pi, 0), (5 * math.pi, 128), (1e300, None)]:
        data = encode_status(replace(valid_status(), heading_rad=heading))
        if code is not None:
            assert data[3] == code
        dec = decode(data)
        assert isinstance(dec, StatusReply)
        assert 0.0 <= dec.heading_rad < 2 * math.pi


# --------------------------------------------------------------------------- decode errors


def test_decode_empty() -> None:
    with pytest.raises(AcousticCodecError, match="empty"):
        decode(b"")


@pytest.mark.parametrize("byte0", [0x01, 0x00, 0x41, 0x51, 0xF1])
def test_decode_unknown_type(byte0: int) -> None:
    with pytest.raises(AcousticCodecError, match=r"byte 0.*type"):
        decode(bytes([byte0]) + valid_broadcast_bytes()[1:])


@pytest.mark.parametrize("byte0", [0x10, 0x12, 0x1F, 0x20, 0x22, 0x30, 0x32])
def test_decode_bad_version(byte0: int) -> None:
    with pytest.raises(AcousticCodecError, match=r"byte 0.*version"):
        decode(bytes([byte0]) + valid_broadcast_bytes()[1:])


def test_decode_too_long() -> None:
    data = bytes([0x11, 0x00]) + b"".join(
        encode_broadcast(Broadcast(0, (e,)))[2:] for e in entries(13)
    )
    assert len(data) == 67
    with pytest.raises(AcousticCodecError, match="64"):
        decode(data)
    with pytest.raises(AcousticCodecError, match="64"):
        decode(valid_broadcast_bytes() + bytes(80))


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (bytes([0x11]), "truncated broadcast header"),
        (bytes([0x21]), "truncated broadcast header"),
        (bytes([0x21, 0x00, 0x01]), "truncated command header"),
        (bytes([0x21, 0x00, 0x01, 0x00]), "truncated command header"),
        (bytes([0x21, 0x00, 0x01, 0x00, 0x03, 0x00, 0x4D]), "truncated set_behaviour"),
        (bytes([0x21, 0x00, 0x01, 0x00, 0x04, 0x00]), "truncated set_shape"),
        (bytes([0x31, 0x48, 42, 64, 25]), "truncated status"),
        (bytes([0x31]), "truncated status"),
    ],
)
def test_decode_truncated(data: bytes, match: str) -> None:
    with pytest.raises(AcousticCodecError, match=match):
        decode(data)


@pytest.mark.parametrize("extra", [1, 2, 3, 4])
def test_decode_trailing_bytes_broadcast(extra: int) -> None:
    data = valid_broadcast_bytes() + bytes(range(1, extra + 1))
    with pytest.raises(AcousticCodecError, match=f"byte 17: {extra} trailing bytes"):
        decode(data)


def test_decode_trailing_bytes_after_command() -> None:
    data = with_command_bytes(Command(seq=0, target=0, op="abort"), n=0) + b"\x01\x02"
    with pytest.raises(AcousticCodecError, match="byte 5: 2 trailing bytes"):
        decode(data)


def test_decode_trailing_bytes_status() -> None:
    with pytest.raises(AcousticCodecError, match="byte 6: 1 trailing"):
        decode(encode_status(valid_status()) + b"\x00")


def test_decode_agent_id_zero() -> None:
    data = bytearray(valid_broadcast_bytes())
    data[7] &= 0x01  # second entry (bytes 7..11): clear the 7 id bits
    with pytest.raises(AcousticCodecError, match=r"byte 7 \(entry 1, agent_id\).*0"):
        decode(bytes(data))


def test_decode_duplicate_agent_id() -> None:
    data = valid_broadcast_bytes()
    dup = data[:7] + data[2:7]
    with pytest.raises(AcousticCodecError, match=r"byte 7.*twice"):
        decode(dup)


@pytest.mark.parametrize(
    ("offset", "value", "match"),
    [
        (3, 128, r"byte 3 \(command target\)"),
        (3, 255, r"byte 3 \(command target\)"),
        (4, 5, r"byte 4 \(command op\): unknown op code 5"),
        (4, 255, r"byte 4 \(command op\)"),
    ],
)
def test_decode_bad_command_header(offset: int, value: int, match: str) -> None:
    data = bytearray(with_command_bytes(Command(seq=0, target=0, op="start")))
    data[offset] = value
    with pytest.raises(AcousticCodecError, match=match):
        decode(bytes(data))


def test_decode_bad_shape_code() -> None:
    cmd = Command(seq=0, target=0, op="set_shape", shape="ellipse", a_m=5.0, b_m=3.0)
    data = bytearray(with_command_bytes(cmd))
    for code in (4, 7, 255):
        data[5] = code
        with pytest.raises(AcousticCodecError, match=r"byte 5 \(command shape\)"):
            decode(bytes(data))


def test_decode_reserved_behaviour_bits() -> None:
    cmd = Command(seq=0, target=0, op="set_behaviour", behaviour="rvb-fencing")
    data = bytearray(with_command_bytes(cmd))
    data[5] |= 0x08
    with pytest.raises(AcousticCodecError, match=r"byte 5 \(command behaviour\): reserved"):
        decode(bytes(data))


@pytest.mark.parametrize(
    ("op", "offset", "raw"),
    [
        ("set_behaviour", 6, b"\x7e\x00"),  # float16 NaN in k
        ("set_behaviour", 8, b"\x7c\x00"),  # float16 +inf in k_rate
        ("set_behaviour", 10, b"\xfc\x00"),  # float16 -inf in dpsi
        ("set_shape", 6, b"\x7f\xc0\x00\x00"),  # float32 NaN in a
        ("set_shape", 10, b"\x7f\x80\x00\x00"),  # float32 +inf in b
    ],
)
def test_decode_non_finite_command_floats(op: str, offset: int, raw: bytes) -> None:
    (cmd,) = [c for c in one_of_each_command() if c.op == op]
    data = bytearray(with_command_bytes(cmd))
    data[offset : offset + len(raw)] = raw
    with pytest.raises(AcousticCodecError, match=rf"byte {offset} .*not finite"):
        decode(bytes(data))


@pytest.mark.parametrize("state_code", [5, 6, 7])
def test_decode_bad_state_code(state_code: int) -> None:
    data = bytearray(encode_status(valid_status()))
    data[1] = (data[1] & 0xC7) | state_code << 3
    with pytest.raises(AcousticCodecError, match=r"byte 1 \(status state\)"):
        decode(bytes(data))


@pytest.mark.parametrize("bits", [0x01, 0x02, 0x04, 0x07])
def test_decode_status_reserved_bits(bits: int) -> None:
    data = bytearray(encode_status(valid_status()))
    data[1] |= bits
    with pytest.raises(AcousticCodecError, match=r"byte 1.*reserved"):
        decode(bytes(data))


@pytest.mark.parametrize("value", ["11 07", None, [0x11, 0x07], 17])
def test_decode_rejects_non_bytes(value: object) -> None:
    with pytest.raises(AcousticCodecError, match="expected bytes"):
        decode(value)  # type: ignore[arg-type]


def test_every_status_code_decodes_or_raises_by_enum() -> None:
    ok = 0
    for b1 in range(256):
        data = bytes([0x31, b1, 0, 0, 0, 0])
        if b1 & 0x07 or (b1 >> 3) & 0x07 > 4:
            with pytest.raises(AcousticCodecError):
                decode(data)
        else:
            dec = decode(data)
            assert isinstance(dec, StatusReply)
            assert dec.behaviour == BEHAVIOURS[b1 >> 6]
            assert dec.state == AGENT_STATES[(b1 >> 3) & 0x07]
            ok += 1
    assert ok == 4 * 5


# --------------------------------------------------------------------------- fuzzing


def _check_arbitrary(data: bytes) -> None:
    try:
        dec = decode(data)
    except AcousticCodecError as exc:
        assert str(exc)
        return
    assert isinstance(dec, Broadcast | StatusReply)
    assert len(data) <= MAX_PACKET_BYTES
    # whatever decodes is canonical: it re-encodes to the very same bytes
    if isinstance(dec, Broadcast):
        assert encode_broadcast(dec) == data
    else:
        assert encode_status(dec) == data


@FUZZ
@given(st.binary(max_size=80))
def test_decode_arbitrary_bytes(data: bytes) -> None:
    _check_arbitrary(data)


@FUZZ
@given(st.sampled_from([0x11, 0x21, 0x31]), st.binary(max_size=79))
def test_decode_arbitrary_bytes_with_valid_header(byte0: int, rest: bytes) -> None:
    _check_arbitrary(bytes([byte0]) + rest)


@FUZZ
@given(broadcast_st())
def test_every_truncation_of_a_broadcast_raises_or_is_an_entry_prefix(b: Broadcast) -> None:
    data = encode_broadcast(b)
    full = decode(data)
    assert isinstance(full, Broadcast)
    body = 2 + (0 if b.command is None else command_size(b.command))
    for k in range(len(data)):
        cut = data[:k]
        if k >= body and (k - body) % 5 == 0:
            # cut exactly at an entry boundary: a valid, shorter broadcast (documented)
            dec = decode(cut)
            assert isinstance(dec, Broadcast)
            assert dec.seq == full.seq
            assert dec.command == full.command
            assert dec.entries == full.entries[: (k - body) // 5]
        else:
            with pytest.raises(AcousticCodecError):
                decode(cut)


@FUZZ
@given(status_st)
def test_every_truncation_of_a_status_raises(s: StatusReply) -> None:
    data = encode_status(s)
    for k in range(len(data)):
        with pytest.raises(AcousticCodecError):
            decode(data[:k])


@pytest.mark.parametrize("cmd", one_of_each_command(), ids=lambda c: c.op)
def test_every_truncation_of_a_full_packet_with_command(cmd: Command) -> None:
    data = with_command_bytes(cmd, n=broadcast_capacity(cmd))
    body = 2 + command_size(cmd)
    raised = 0
    for k in range(len(data)):
        if k >= body and (k - body) % 5 == 0:
            dec = decode(data[:k])
            assert isinstance(dec, Broadcast)
            assert len(dec.entries) == (k - body) // 5
        else:
            with pytest.raises(AcousticCodecError):
                decode(data[:k])
            raised += 1
    assert raised == len(data) - (broadcast_capacity(cmd))
