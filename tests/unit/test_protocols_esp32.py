"""Tests of the Raspberry Pi <-> ESP32 link codec (common.protocols.esp32) and its spec page."""

from __future__ import annotations

import itertools
import math
import re
import struct
from collections import Counter
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
import splitting
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.protocols.esp32 import (
    DEFAULT_LOW_BATTERY_MV,
    DEFAULT_TELEMETRY_PERIOD_MS,
    DEFAULT_TIMEOUT_MS,
    MAX_FRAME_BYTES,
    PROTOCOL_VERSION,
    Ack,
    Boot,
    Command,
    Config,
    DeviceCodec,
    ErrorEvent,
    Fault,
    Heartbeat,
    HostCodec,
    LocalProtocolError,
    MsgType,
    Nack,
    NackReason,
    RemoteProtocolError,
    Telemetry,
    cobs_decode,
    cobs_encode,
    command_problem,
    config_problem,
    crc16_ccitt_false,
    decode_frame,
    encode_frame,
    encode_message,
)

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
DOC = Path(__file__).resolve().parents[2] / "docs" / "esp32-protocol.md"

HALF_PI_F32 = struct.unpack("<f", struct.pack("<f", math.pi / 2))[0]

HOST_MESSAGES: list[Any] = [
    Command(10.0, HALF_PI_F32, 2.5, seq=7),
    Command(-3.25, 0.0, 0.0, seq=8),
    Heartbeat(seq=9),
    Config(2000, 200, 12000, seq=10),
    Config(0, 0, 0, seq=255),
]
DEVICE_MESSAGES: list[Any] = [
    Boot(PROTOCOL_VERSION, 1, 2, 3, 1, DEFAULT_TIMEOUT_MS, DEFAULT_TELEMETRY_PERIOD_MS,
         DEFAULT_LOW_BATTERY_MV, seq=0),
    Telemetry(123456, 1.5, 2.25, 4.0, 4.5, -1.0, 15.5, int(Fault.LOW_BATTERY), 7, seq=1),
    Ack(10, 2000, 200, 12000, seq=2),
    Nack(int(MsgType.CONFIG), 11, int(NackReason.OUT_OF_RANGE), seq=3),
    Telemetry(2**32 - 1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0xFFFF, 255, seq=4),
]


def hexbytes(text: str) -> bytes:
    return bytes.fromhex(re.sub(r"\s+", "", text))


def feed(make: Callable[[], Any], chunks: list[bytes]) -> tuple[list[Any], Any, Any]:
    return splitting.feed(make, chunks, "frames_lost")


def assert_split_invariant(make: Callable[[], Any], stream: bytes) -> list[Any]:
    return splitting.assert_split_invariant(make, stream, "frames_lost")


def frame_with_good_crc(body: bytes) -> bytes:
    """Any type/seq/payload, framed correctly (to get past COBS and the CRC)."""
    return b"\x00" + cobs_encode(body + struct.pack("<H", crc16_ccitt_false(body))) + b"\x00"


# -- CRC and COBS -------------------------------------------------------------------------------


def test_crc16_ccitt_false_check_value() -> None:
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc16_ccitt_false(b"") == 0xFFFF
    assert crc16_ccitt_false(b"\x02\x00") == 0x7B6D
    # Incremental use gives the same as one pass.
    assert crc16_ccitt_false(b"6789", crc16_ccitt_false(b"12345")) == 0x29B1


def test_crc16_against_a_bitwise_reference() -> None:
    def bitwise(data: bytes) -> int:
        crc = 0xFFFF
        for byte in data:
            for i in range(7, -1, -1):
                bit = (byte >> i) & 1
                top = (crc >> 15) & 1
                crc = (crc << 1) & 0xFFFF
                if top ^ bit:
                    crc ^= 0x1021
        return crc

    for data in (b"", b"\x00", b"\xff" * 9, bytes(range(256)), b"H-SURF"):
        assert crc16_ccitt_false(data) == bitwise(data)


@pytest.mark.parametrize(
    ("raw", "encoded"),
    [  # the examples of Cheshire & Baker's COBS, as listed on Wikipedia
        ("00", "01 01"),
        ("00 00", "01 01 01"),
        ("00 11 00", "01 02 11 01"),
        ("11 22 00 33", "03 11 22 02 33"),
        ("11 22 33 44", "05 11 22 33 44"),
        ("11 00 00 00", "02 11 01 01 01"),
        (bytes(range(1, 255)).hex(), "FF" + bytes(range(1, 255)).hex()),
        (bytes(range(0, 255)).hex(), "01 FF" + bytes(range(1, 255)).hex()),
        (bytes(range(1, 256)).hex(), "FF" + bytes(range(1, 255)).hex() + "02 FF"),
        (bytes(range(2, 256)).hex() + "00", "FF" + bytes(range(2, 256)).hex() + "01 01"),
        (bytes(range(3, 256)).hex() + "00 01", "FE" + bytes(range(3, 256)).hex() + "02 01"),
    ],
)
def test_cobs_known_vectors(raw: str, encoded: str) -> None:
    assert cobs_encode(hexbytes(raw)) == hexbytes(encoded)
    assert cobs_decode(hexbytes(encoded)) == hexbytes(raw)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=700))
def test_cobs_round_trip_and_no_zero(data: bytes) -> None:
    enc = cobs_encode(data)
    assert 0 not in enc
    assert len(enc) <= len(data) + len(data) // 254 + 1
    assert cobs_decode(enc) == data


@pytest.mark.parametrize("bad", [b"\x05\x01\x02", b"\x02\x00", b"\x03\x01\x00"])
def test_cobs_decode_refuses_malformed_blocks(bad: bytes) -> None:
    with pytest.raises(RemoteProtocolError) as e:
        cobs_decode(bad)
    assert e.value.kind == "bad_cobs"


# -- frames and messages -------------------------------------------------------------------------


def test_frame_layout() -> None:
    wire = encode_frame(0x02, 0, b"")
    assert wire[0] == 0 and wire[-1] == 0 and 0 not in wire[1:-1]
    decoded = cobs_decode(wire[1:-1])
    assert decoded == b"\x02\x00" + struct.pack("<H", 0x7B6D)


@pytest.mark.parametrize("msg", HOST_MESSAGES + DEVICE_MESSAGES)
def test_every_message_round_trips(msg: Any) -> None:
    wire = encode_message(msg, msg.seq)
    assert decode_frame(wire[1:-1]) == msg
    assert len(cobs_decode(wire[1:-1])) <= MAX_FRAME_BYTES


def test_payload_sizes_match_the_spec() -> None:
    # (type, decoded frame bytes, wire bytes) from the table in docs/esp32-protocol.md.
    sizes = {Command: (16, 19), Heartbeat: (4, 7), Config: (10, 13), Telemetry: (35, 38),
             Ack: (11, 14), Nack: (7, 10), Boot: (15, 18)}
    for msg in HOST_MESSAGES + DEVICE_MESSAGES:
        wire = encode_message(msg, 1)
        assert (len(cobs_decode(wire[1:-1])), len(wire)) == sizes[type(msg)], msg


def test_float32_rounding_is_the_only_loss() -> None:
    msg = Command(1.1, 0.3, 0.7)
    back = decode_frame(encode_message(msg, 0)[1:-1])
    assert isinstance(back, Command)
    for a, b in ((back.surge_n, 1.1), (back.heading_rad, 0.3), (back.depth_m, 0.7)):
        assert a == struct.unpack("<f", struct.pack("<f", b))[0]


def test_telemetry_helpers() -> None:
    tel = DEVICE_MESSAGES[1]
    assert tel.surge_thrust_n == 8.5
    assert tel.fault_flags == Fault.LOW_BATTERY
    assert Telemetry(0, 0, 0, 0, 0, 0, 0, 0xFFC1, 0).fault_flags == Fault.COMMAND_TIMEOUT
    assert [int(f) for f in Fault] == [1, 2, 4, 8, 16, 32]


def test_nan_telemetry_survives_as_not_available() -> None:
    tel = Telemetry(1, math.nan, math.nan, 0.0, 0.0, 0.0, math.nan,
                    int(Fault.IMU_FAULT | Fault.DEPTH_SENSOR_FAULT), 0)
    back = decode_frame(DeviceCodec().send(tel)[1:-1])
    assert isinstance(back, Telemetry)
    assert math.isnan(back.heading_rad) and math.isnan(back.depth_m)
    assert math.isnan(back.battery_v)


@pytest.mark.parametrize(
    "msg",
    [
        Command(math.nan, 0.0, 0.0),
        Command(0.0, math.inf, 0.0),
        Command(0.0, 0.0, -0.5),
        Command(1e39, 0.0, 0.0),
        Command(True, 0.0, 0.0),
        Config(timeout_ms=50),
        Config(telemetry_period_ms=20000),
        Config(low_battery_mv=70000),
        Config(timeout_ms=-1),
        Ack(256, 1, 1, 1),
        "not a message",
    ],
)
def test_bad_messages_are_local_protocol_errors(msg: Any) -> None:
    with pytest.raises(LocalProtocolError):
        encode_message(msg, 0)


def test_each_side_only_sends_its_own_messages() -> None:
    with pytest.raises(LocalProtocolError):
        HostCodec().send(DEVICE_MESSAGES[1])
    with pytest.raises(LocalProtocolError):
        DeviceCodec().send(Heartbeat())  # type: ignore[arg-type]  # the point of the test
    with pytest.raises(LocalProtocolError):
        HostCodec().send(Heartbeat(seq=256))


def test_problems_the_device_must_nack() -> None:
    assert config_problem(Config()) is None
    assert config_problem(Config(100, 10, 1000)) is None
    assert config_problem(Config(60000, 10000, 60000)) is None
    assert "timeout_ms" in (config_problem(Config(timeout_ms=99)) or "")
    assert command_problem(Command(1.0, 7.0, 3.0)) is None  # headings wrap; any finite value
    assert command_problem(Command(math.nan, 0.0, 0.0)) is not None
    assert command_problem(Command(0.0, 0.0, -1.0)) is not None


# -- sequence numbers ----------------------------------------------------------------------------


def test_the_codec_numbers_its_frames_and_wraps() -> None:
    host, dev = HostCodec(), DeviceCodec()
    for _ in range(300):
        dev.receive_data(host.send(Heartbeat()))
    seqs = [e.seq for e in dev.events()]
    assert seqs == [i & 0xFF for i in range(300)]
    assert dev.frames_lost == 0 and not dev.errors
    assert host.next_seq == 300 & 0xFF


def test_gaps_count_as_lost_frames_and_boot_restarts_counting() -> None:
    host = HostCodec()
    dev = DeviceCodec()
    stream = b"".join(dev.send(replace(m, seq=s)) for m, s in (
        (DEVICE_MESSAGES[1], 10), (DEVICE_MESSAGES[1], 11), (DEVICE_MESSAGES[1], 14),
        (DEVICE_MESSAGES[0], 0), (DEVICE_MESSAGES[1], 1),
    ))
    host.receive_data(stream)
    assert len(list(host.events())) == 5
    assert host.frames_lost == 2


def test_an_explicit_seq_is_kept_and_continues_the_count() -> None:
    host = HostCodec()
    wire = host.send(Heartbeat(seq=41))
    assert cobs_decode(wire[1:-1])[1] == 41
    assert host.next_seq == 42


# -- streams and damage --------------------------------------------------------------------------


def host_stream() -> bytes:
    host = HostCodec()
    return b"".join(host.send(replace(m, seq=None)) for m in HOST_MESSAGES)


def test_a_host_stream_decodes_the_same_at_every_split() -> None:
    events = assert_split_invariant(DeviceCodec, host_stream())
    assert events == [replace(m, seq=i) for i, m in enumerate(HOST_MESSAGES)]


def test_a_device_stream_decodes_the_same_at_every_split() -> None:
    stream = b"".join(encode_message(m, m.seq) for m in DEVICE_MESSAGES)
    assert assert_split_invariant(HostCodec, stream) == DEVICE_MESSAGES


def test_a_bad_crc_frame_is_dropped_and_the_next_good_one_decodes() -> None:
    good = encode_message(DEVICE_MESSAGES[1], 1)
    body = bytearray(cobs_decode(good[1:-1]))
    body[5] ^= 0x01  # one flipped bit in the heading
    bad = b"\x00" + cobs_encode(bytes(body)) + b"\x00"
    events = assert_split_invariant(HostCodec, bad + good)
    assert isinstance(events[0], ErrorEvent) and events[0].kind == "bad_crc"
    assert events[1] == DEVICE_MESSAGES[1]
    host = HostCodec()
    host.receive_data(bad + good)
    assert host.errors == Counter(bad_crc=1)


def test_binary_junk_between_frames_spoils_no_frame() -> None:
    f1 = encode_message(DEVICE_MESSAGES[1], 1)
    f2 = encode_message(DEVICE_MESSAGES[2], 2)
    junk = bytes(range(1, 200))  # no zero: one garbage "frame" between two delimiters
    events = assert_split_invariant(HostCodec, f1 + junk + f2)
    assert events[0] == DEVICE_MESSAGES[1] and events[-1] == DEVICE_MESSAGES[2]
    assert [e.kind for e in events if isinstance(e, ErrorEvent)] == ["too_long"]


def test_junk_with_zeros_between_frames() -> None:
    f1 = encode_message(DEVICE_MESSAGES[1], 1)
    f2 = encode_message(DEVICE_MESSAGES[2], 2)
    junk = b"\x13\x00\x00\xff\xfe\x00\x05\x01\x00"
    events = assert_split_invariant(HostCodec, f1 + junk + f2)
    assert events[0] == DEVICE_MESSAGES[1] and events[-1] == DEVICE_MESSAGES[2]
    assert all(isinstance(e, ErrorEvent) for e in events[1:-1])


@pytest.mark.parametrize(
    ("bad", "kind", "msg_type", "seq"),
    [
        (b"\x00\x01\x01\x00", "short_frame", None, None),  # COBS of two zero bytes
        (b"\x00\x09\x01\x02\x00", "bad_cobs", None, None),
        (b"\x00" + bytes(range(1, 101)) + b"\x00", "too_long", None, None),
        (frame_with_good_crc(b"\x07\x05"), "wrong_direction", 0x07, 5),  # bit 7 clear
        (frame_with_good_crc(b"\x01\x06" + b"\x00" * 11), "wrong_direction", 0x01, 6),
        (frame_with_good_crc(b"\x8f\x06"), "unknown_type", 0x8F, 6),
        (frame_with_good_crc(b"\x81\x06" + b"\x00" * 30), "bad_length", 0x81, 6),
        (frame_with_good_crc(b"\x82\x06" + b"\x00" * 8), "bad_length", 0x82, 6),
    ],
)
def test_each_host_side_error_is_counted_and_decoding_goes_on(bad: bytes, kind: str,
                                                             msg_type: int | None,
                                                             seq: int | None) -> None:
    good = encode_message(DEVICE_MESSAGES[2], 2)
    events = assert_split_invariant(HostCodec, good + bad + good)
    errors = [e for e in events if isinstance(e, ErrorEvent)]
    assert [(e.kind, e.msg_type, e.seq) for e in errors] == [(kind, msg_type, seq)]
    assert events[0] == DEVICE_MESSAGES[2] and events[-1] == DEVICE_MESSAGES[2]


@pytest.mark.parametrize(
    ("bad", "kind", "msg_type"),
    [
        (frame_with_good_crc(b"\x01\x03" + b"\x00" * 11), "bad_length", 0x01),
        (frame_with_good_crc(b"\x02\x03\x00"), "bad_length", 0x02),
        (frame_with_good_crc(b"\x04\x03"), "unknown_type", 0x04),
        (frame_with_good_crc(b"\x81\x03" + b"\x00" * 31), "wrong_direction", 0x81),
        (frame_with_good_crc(b"\x90\x03"), "wrong_direction", 0x90),
    ],
)
def test_the_device_side_gets_what_it_needs_to_nack(bad: bytes, kind: str, msg_type: int) -> None:
    dev = DeviceCodec()
    dev.receive_data(bad + HostCodec().send(Heartbeat()))
    err, hb = dev.events()
    assert isinstance(err, ErrorEvent) and (err.kind, err.msg_type, err.seq) == (kind, msg_type, 3)
    assert hb == Heartbeat(seq=0)
    assert dev.errors == Counter({kind: 1})


def test_a_simulated_controller_and_the_host_talk() -> None:
    host, esp = HostCodec(), DeviceCodec()
    # The ESP32 boots and says so.
    host.receive_data(esp.send(Boot(PROTOCOL_VERSION, 0, 1, 0, 1, DEFAULT_TIMEOUT_MS,
                                    DEFAULT_TELEMETRY_PERIOD_MS, DEFAULT_LOW_BATTERY_MV)))
    (boot,) = host.events()
    assert isinstance(boot, Boot) and boot.protocol_version == PROTOCOL_VERSION
    # The host configures it; the ESP32 applies valid settings and rejects bad ones.
    config_seq = host.next_seq
    esp.receive_data(host.send(Config(timeout_ms=3000)))
    esp.receive_data(frame_with_good_crc(b"\x03\x63" + struct.pack("<HHH", 5, 0, 0)))
    answers = b""
    for ev in esp.events():
        assert isinstance(ev, Config)
        assert ev.seq is not None
        if config_problem(ev) is None:
            answers += esp.send(Ack(ev.seq, ev.timeout_ms or DEFAULT_TIMEOUT_MS,
                                    DEFAULT_TELEMETRY_PERIOD_MS, DEFAULT_LOW_BATTERY_MV))
        else:
            answers += esp.send(Nack(MsgType.CONFIG, ev.seq, NackReason.OUT_OF_RANGE))
    host.receive_data(answers)
    ack, nack = host.events()
    assert ack == Ack(config_seq, 3000, 100, DEFAULT_LOW_BATTERY_MV, seq=1)
    assert nack == Nack(int(MsgType.CONFIG), 0x63, int(NackReason.OUT_OF_RANGE), seq=2)


# -- the spec page -------------------------------------------------------------------------------


def doc_text() -> str:
    return re.sub(r"[ \t]+", " ", DOC.read_text())


def test_the_documented_crc_vector_and_parameters() -> None:
    text = doc_text()
    assert "`0x29B1`" in text and "`0x1021`" in text and "`0xFFFF`" in text
    assert "`0x7B6D`" in text and "`0x2EB0`" in text
    body = b"\x01\x07" + struct.pack("<fff", 10.0, math.pi / 2, 2.5)
    assert crc16_ccitt_false(body) == 0x2EB0


def test_the_documented_command_example() -> None:
    wire = encode_message(Command(10.0, math.pi / 2, 2.5), 7)
    assert wire.hex(" ").upper() in doc_text()
    assert wire == hexbytes("00 03 01 07 01 07 20 41 DB 0F C9 3F 01 05 20 40 B0 2E 00")
    assert decode_frame(wire[1:-1]) == Command(10.0, HALF_PI_F32, 2.5, seq=7)


def test_the_documented_heartbeat_example() -> None:
    wire = encode_message(Heartbeat(), 0)
    assert wire.hex(" ").upper() in doc_text()


def test_the_documented_telemetry_example() -> None:
    text = DOC.read_text()
    block = text[text.index("decoded: 81 2A"):]
    decoded_hex = block[len("decoded:"):block.index("wire:")]
    wire_hex = block[block.index("wire:") + len("wire:"):block.index("```")]
    tel = DEVICE_MESSAGES[1]
    wire = encode_message(tel, 42)
    assert hexbytes(wire_hex) == wire
    assert hexbytes(decoded_hex) == cobs_decode(wire[1:-1])
    assert decode_frame(wire[1:-1]) == replace(tel, seq=42)


def test_the_documented_fault_bits_and_types() -> None:
    text = doc_text()
    for f in Fault:
        assert f"| `0x{int(f):04X}` | `{f.name}` |" in text, f.name
    for t in MsgType:
        assert f"| `0x{int(t):02X}` | {t.name} |" in text, t.name


# -- properties ---------------------------------------------------------------------------------


@FUZZ
@given(st.binary(max_size=400))
def test_random_bytes_never_raise_on_either_side(data: bytes) -> None:
    good = encode_message(DEVICE_MESSAGES[1], 1)
    host = HostCodec()
    host.receive_data(data)
    host.receive_data(good)
    events = list(host.events())
    assert events[-1] == DEVICE_MESSAGES[1]  # back in step after any garbage
    assert sum(isinstance(e, ErrorEvent) for e in events) == sum(host.errors.values())
    dev = DeviceCodec()
    dev.receive_data(data)
    dev.receive_data(HostCodec().send(Heartbeat()))
    assert list(dev.events())[-1] == Heartbeat(seq=0)


_PIECES = st.sampled_from(
    [encode_message(m, m.seq) for m in DEVICE_MESSAGES]
    + [b"\x00", b"\xff\xfe\x13", bytes(range(1, 90)), frame_with_good_crc(b"\x07\x05"),
       encode_message(DEVICE_MESSAGES[1], 1)[:-3]]
)


@FUZZ
@given(st.lists(_PIECES, max_size=12), st.lists(st.integers(0, 2000), max_size=6))
def test_events_do_not_depend_on_how_the_stream_is_split(pieces: list[bytes],
                                                         cuts: list[int]) -> None:
    stream = b"".join(pieces)
    bounds = sorted({0, len(stream), *(c % (len(stream) + 1) for c in cuts)})
    chunks = [stream[a:b] for a, b in itertools.pairwise(bounds)]
    assert feed(HostCodec, chunks) == feed(HostCodec, [stream])
