"""Tests of the EvoLogics S2C AT codec (common.protocols.s2c), host and modem sides."""

from __future__ import annotations

import itertools
from collections import Counter
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from splitting import assert_split_invariant, feed

from common.protocols.s2c import (
    BROADCAST,
    MAX_IM_BYTES,
    Address,
    Busy,
    DeliveredIm,
    Error,
    ErrorEvent,
    FailedIm,
    LocalProtocolError,
    Ok,
    PropagationTime,
    QueryAddress,
    QueryPropagationTime,
    RecvIm,
    S2CCodec,
    S2CDevice,
    SendIm,
    SetAddress,
    UnknownLine,
    encode_command,
    encode_reply,
    ranging_from_propagation_time,
)

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# Data that would break a naive line parser: line ends, commas, a fake "OK" line, NUL and 0xFF.
NASTY = b"a,b\r\nOK\r\n,\x00\xff\n"


def _host_with_queries(*cmds: Any) -> S2CCodec:
    codec = S2CCodec()
    for c in cmds:
        codec.send(c)
    return codec




SESSION = (
    b"OK\r\n"
    b"DELIVEREDIM,3\r\n"
    b"1234\r\n"
    b"RECVIM,%d,3,1,ack,1180,-43,187,0.0344," % len(NASTY) + NASTY + b"\r\n"
    b"BUSY BACKOFF STATE\r\n"
    b"ERROR WRONG FORMAT\r\n"
    b"FAILEDIM,4\r\n"
    b"RECVIM,1,2,255,noack,900,-60,200,-0.5000,\n\r\n"
    b"SENDEND,1,2,3\r\n"
    b"7\r\n"
)
SESSION_QUERIES = (SendIm(3, b"x", ack=True), QueryPropagationTime(), SendIm(4, b"y", True),
                   SetAddress(2), QueryAddress())
SESSION_EVENTS = [
    Ok("SENDIM"),
    DeliveredIm(3),
    PropagationTime(1234),
    RecvIm(3, 1, True, 1180, -43, 187, 0.0344, NASTY),
    Busy("BACKOFF STATE", "SENDIM"),
    Error("WRONG FORMAT", "!AL"),
    FailedIm(4),
    RecvIm(2, 255, False, 900, -60, 200, -0.5, b"\n"),
    UnknownLine(b"SENDEND,1,2,3"),
    Address(7),
]


# -- host -> modem -------------------------------------------------------------------------------


def test_commands_encode_to_the_documented_bytes() -> None:
    assert encode_command(SendIm(3, b"hello", ack=True)) == b"AT*SENDIM,5,3,ack,hello\n"
    assert encode_command(SendIm(BROADCAST, b"hi")) == b"AT*SENDIM,2,255,noack,hi\n"
    assert encode_command(QueryPropagationTime()) == b"AT?T\n"
    assert encode_command(QueryAddress()) == b"AT?AL\n"
    assert encode_command(SetAddress(12)) == b"AT!AL12\n"


def test_sendim_carries_raw_bytes_and_64_fit() -> None:
    data = bytes(range(64))
    assert encode_command(SendIm(1, data)) == b"AT*SENDIM,64,1,noack," + data + b"\n"


@pytest.mark.parametrize(
    "cmd",
    [
        SendIm(1, b"x" * (MAX_IM_BYTES + 1)),
        SendIm(1, b""),
        SendIm(0, b"x"),
        SendIm(256, b"x"),
        SendIm(True, b"x"),
        SendIm(BROADCAST, b"x", ack=True),
        SetAddress(0),
        SetAddress(255),
        "AT?T",
    ],
)
def test_bad_commands_are_local_protocol_errors(cmd: Any) -> None:
    codec = S2CCodec()
    with pytest.raises(LocalProtocolError):
        codec.send(cmd)
    assert codec.pending == ()  # nothing is remembered for a command that was not sent


# -- modem -> host -------------------------------------------------------------------------------


def test_a_session_decodes_the_same_at_every_split() -> None:
    events = assert_split_invariant(lambda: _host_with_queries(*SESSION_QUERIES), SESSION)
    assert events == SESSION_EVENTS


def test_recvim_data_with_line_ends_and_commas_is_taken_by_length() -> None:
    data = b"\r\n,,,RECVIM,1,2\r\n"
    codec = S2CCodec()
    codec.receive_data(b"RECVIM,%d,9,1,noack,10,-1,2,1.25," % len(data) + data + b"\r\nOK\r\n")
    assert list(codec.events()) == [RecvIm(9, 1, False, 10, -1, 2, 1.25, data), Ok(None)]
    assert not codec.errors


def test_recvim_data_may_end_in_carriage_return() -> None:
    codec = S2CCodec()
    codec.receive_data(b"RECVIM,2,1,2,ack,1,2,3,0.0,x\r\r\n")
    assert list(codec.events()) == [RecvIm(1, 2, True, 1, 2, 3, 0.0, b"x\r")]


def test_a_bare_line_feed_after_recvim_data_is_accepted() -> None:
    codec = S2CCodec()
    codec.receive_data(b"RECVIM,2,1,2,ack,1,2,3,0.0,ab\nOK\n")
    assert list(codec.events()) == [RecvIm(1, 2, True, 1, 2, 3, 0.0, b"ab"), Ok(None)]


def test_pending_queries_tell_integers_apart() -> None:
    codec = S2CCodec()
    codec.send(QueryAddress())
    codec.send(QueryPropagationTime())
    assert codec.pending == ("?AL", "?T")
    codec.receive_data(b"5\r\n812\r\n")
    assert list(codec.events()) == [Address(5), PropagationTime(812)]
    assert codec.pending == ()


def test_an_error_answer_pops_the_query_it_answers() -> None:
    codec = S2CCodec()
    codec.send(QueryPropagationTime())
    codec.send(QueryAddress())
    codec.receive_data(b"ERROR NOT ACCEPTED\r\n3\r\n")
    assert list(codec.events()) == [Error("NOT ACCEPTED", "?T"), Address(3)]


def test_clear_pending_forgets_unanswered_commands() -> None:
    codec = S2CCodec()
    codec.send(QueryPropagationTime())
    codec.clear_pending()
    codec.receive_data(b"42\r\n")
    (ev,) = codec.events()
    assert isinstance(ev, ErrorEvent) and ev.kind == "unexpected_answer"
    assert codec.errors == Counter(unexpected_answer=1)


def test_asynchronous_lines_do_not_consume_pending_answers() -> None:
    codec = S2CCodec()
    codec.send(SendIm(3, b"p", ack=True))
    codec.send(QueryPropagationTime())
    codec.receive_data(b"OK\r\nRECVIM,1,3,1,noack,1,1,1,0.0,z\r\nDELIVEREDIM,3\r\n1500\r\n")
    assert list(codec.events())[-1] == PropagationTime(1500)


# -- garbage from the modem ----------------------------------------------------------------------

GOOD = b"DELIVEREDIM,7\r\n"


@pytest.mark.parametrize(
    ("bad", "kind"),
    [
        (b"\x00\xff\xfe\x01garbage\r\n", "garbage"),
        (b"ok lower case\r\n", "garbage"),
        (b"X" * 600 + b"\r\n", "too_long"),
        (b"RECVIM,99,1,2,ack,1,2,3,0.0,abc\r\n", "bad_header"),
        (b"RECVIM,0,1,2,ack,1,2,3,0.0,\r\n", "bad_header"),
        (b"RECVIM,3,1,2,maybe,1,2,3,0.0,abc\r\n", "bad_header"),
        (b"RECVIM,3,1,2,ack,1,2,3,fast,abc\r\n", "bad_header"),
        (b"RECVIM,3,1,999,ack,1,2,3,0.0,abc\r\n", "bad_header"),
        (b"RECVIM,2,1,2,ack,1,2,3,0.0,abc\r\n", "bad_length"),
        (b"RECVIM,3,1,2,ack,1\r\n", "truncated"),
        (b"DELIVEREDIM,x\r\n", "bad_field"),
        (b"FAILEDIM,300\r\n", "bad_field"),
        (b"17\r\n", "unexpected_answer"),
    ],
)
def test_each_error_is_counted_and_parsing_goes_on(bad: bytes, kind: str) -> None:
    stream = GOOD + bad + GOOD
    events = assert_split_invariant(S2CCodec, stream)
    errors = [e for e in events if isinstance(e, ErrorEvent)]
    assert [e.kind for e in errors] == [kind]
    assert events[0] == DeliveredIm(7) and events[-1] == DeliveredIm(7)
    codec = S2CCodec()
    codec.receive_data(stream)
    assert codec.errors == Counter({kind: 1})


def test_junk_before_recvim_on_its_line_is_reported_and_the_message_kept() -> None:
    codec = S2CCodec()
    codec.receive_data(b"\x13\x37RECVIM,1,2,1,noack,1,2,3,0.1,q\r\n")
    events = list(codec.events())
    assert isinstance(events[0], ErrorEvent) and events[0].kind == "garbage"
    assert events[1] == RecvIm(2, 1, False, 1, 2, 3, 0.1, b"q")


def test_unknown_keyword_lines_are_counted_but_are_not_errors() -> None:
    codec = S2CCodec()
    codec.receive_data(b"SENDSTART,1,im,1180,0\r\nSENDEND,1,im,3015,1180\r\nUSBLLONG,1\r\n")
    assert [type(e) for e in codec.events()] == [UnknownLine] * 3
    assert codec.unknown == Counter(SENDSTART=1, SENDEND=1, USBLLONG=1)
    assert not codec.errors


def test_blank_lines_are_ignored() -> None:
    codec = S2CCodec()
    codec.receive_data(b"\r\n\n  \r\nOK\r\n")
    assert list(codec.events()) == [Ok(None)]
    assert not codec.errors


def test_an_overlong_recvim_stream_does_not_swallow_later_lines() -> None:
    codec = S2CCodec()
    codec.receive_data(b"RECVIM,3,1,2,ack,1,2,3,0.0,abcdefgh\r\nOK\r\n")
    events = list(codec.events())
    assert [type(e) for e in events] == [ErrorEvent, Ok]


# -- ranging -------------------------------------------------------------------------------------


def test_ranging_from_propagation_time() -> None:
    assert ranging_from_propagation_time(1_000_000) == pytest.approx(1500.0)
    assert ranging_from_propagation_time(2000, sound_speed=1480.0) == pytest.approx(2.96)
    assert ranging_from_propagation_time(0) == 0.0
    with pytest.raises(ValueError):
        ranging_from_propagation_time(-1)
    with pytest.raises(ValueError):
        ranging_from_propagation_time(10, sound_speed=0.0)


# -- round trips through the other side ----------------------------------------------------------

COMMANDS: list[Any] = [
    SendIm(3, b"hello", ack=True),
    SendIm(BROADCAST, NASTY),
    SendIm(254, bytes(range(64))),
    SendIm(1, b"\n"),
    QueryPropagationTime(),
    QueryAddress(),
    SetAddress(1),
    SetAddress(254),
]


def test_every_command_round_trips_through_the_modem_side() -> None:
    stream = b"".join(encode_command(c) for c in COMMANDS)
    events = assert_split_invariant(S2CDevice, stream)
    assert events == COMMANDS


def test_the_modem_side_reports_unknown_and_garbled_commands() -> None:
    dev = S2CDevice()
    # The SENDIM says 2 bytes but carries 1: its line end is taken as data, and the codec skips
    # to the end of the next line (which is lost) before it is back in step.
    dev.receive_data(b"AT+FOO\n\xff\xfe\nAT*SENDIM,2,3,ack,x\nAT?AL\nAT?T\n")
    events = list(dev.events())
    assert events[0] == UnknownLine(b"AT+FOO")
    assert isinstance(events[1], ErrorEvent) and events[1].kind == "garbage"
    assert isinstance(events[2], ErrorEvent) and events[2].kind == "bad_length"
    assert events[3:] == [QueryPropagationTime()]
    assert dev.errors == Counter(garbage=1, bad_length=1)


REPLIES: list[Any] = [
    Ok("SENDIM"),
    Busy("BACKOFF STATE", "SENDIM"),
    Error("WRONG FORMAT", "?T"),
    DeliveredIm(3),
    FailedIm(255),
    RecvIm(1, 2, True, 1180, -43, 187, 0.0344, NASTY),
    RecvIm(200, 255, False, 0, 0, 0, -1.5, bytes(range(255, 191, -1))),
    PropagationTime(123456),
    Address(9),
    UnknownLine(b"SENDEND,1,im,3015,1180"),
]


def test_every_reply_round_trips_through_the_host_side() -> None:
    queries = (SendIm(1, b"a"), SendIm(1, b"b"), QueryPropagationTime(), QueryPropagationTime(),
               QueryAddress())
    stream = b"".join(encode_reply(r) for r in REPLIES)
    events = assert_split_invariant(lambda: _host_with_queries(*queries), stream)
    assert events == REPLIES


def test_a_fake_modem_and_the_host_codec_talk() -> None:
    host, modem = S2CCodec(), S2CDevice()
    modem.receive_data(host.send(SendIm(5, b"ping\r\n", ack=True)))
    (cmd,) = modem.events()
    assert cmd == SendIm(5, b"ping\r\n", True)
    host.receive_data(modem.send(Ok()) + modem.send(DeliveredIm(cmd.dest)))
    modem.receive_data(host.send(QueryPropagationTime()))
    assert list(modem.events()) == [QueryPropagationTime()]
    host.receive_data(modem.send(PropagationTime(666_667)))
    events = list(host.events())
    assert events == [Ok("SENDIM"), DeliveredIm(5), PropagationTime(666_667)]
    last = events[-1]
    assert isinstance(last, PropagationTime)
    assert ranging_from_propagation_time(last.us) == pytest.approx(1000.0, abs=1e-3)


def test_replies_that_cannot_be_sent_are_local_errors() -> None:
    with pytest.raises(LocalProtocolError):
        encode_reply(Busy("two\r\nlines"))
    with pytest.raises(LocalProtocolError):
        encode_reply(RecvIm(1, 2, False, 0, 0, 0, 0.0, b"x" * 65))
    with pytest.raises(LocalProtocolError):
        encode_reply(QueryAddress())  # type: ignore[arg-type]  # a command is no reply


# -- properties ---------------------------------------------------------------------------------


@FUZZ
@given(st.binary(max_size=400))
def test_random_bytes_never_raise_on_the_host_side(data: bytes) -> None:
    codec = _host_with_queries(QueryPropagationTime(), QueryAddress())
    codec.receive_data(data)
    codec.receive_data(b"\r\n")
    events = list(codec.events())
    assert sum(isinstance(e, ErrorEvent) for e in events) == sum(codec.errors.values())


@FUZZ
@given(st.binary(max_size=400))
def test_random_bytes_never_raise_on_the_modem_side(data: bytes) -> None:
    dev = S2CDevice()
    dev.receive_data(data)
    dev.receive_data(b"\n")
    events = list(dev.events())
    assert sum(isinstance(e, ErrorEvent) for e in events) == sum(dev.errors.values())


_PIECES = st.sampled_from(
    [encode_reply(r) for r in REPLIES] + [b"\x00\xffjunk\r\n", b"RECVIM,5,1,2,ack,1", b"\r\n",
                                          b"X" * 70, b"RECVIM,2,1,2,ack,1,2,3,0.0,abc\r\n"]
)


@FUZZ
@given(st.lists(_PIECES, max_size=12), st.lists(st.integers(0, 2000), max_size=6))
def test_events_do_not_depend_on_how_the_stream_is_split(pieces: list[bytes],
                                                         cuts: list[int]) -> None:
    stream = b"".join(pieces)
    bounds = sorted({0, len(stream), *(c % (len(stream) + 1) for c in cuts)})
    chunks = [stream[a:b] for a, b in itertools.pairwise(bounds)]

    def make() -> S2CCodec:
        return _host_with_queries(*[QueryAddress()] * 20)

    assert feed(make, chunks) == feed(make, [stream])


# -- data mode (``+++AT<command>:<len>:<body>``) -------------------------------------------------
# Outside judges: EvoLogics' own framework, evins (src/role_at.erl: bes_split, answer_split,
# recv_extract_helper), and traffic logged from real modems: the RECVIM frames below are a TCP
# (port 9200) capture quoted in a public ROS 2 node for a Blueye drone's EvoLogics USBL; "ERROR
# EFAULT" is the asynchronous fault an EvoLogics test script expects ("+++AT:12:ERROR EFAULT");
# "+++AT!AR:2:OK" is the answer a public USBL driver (Brazilian-Institute-of-Robotics/
# drivers-usbl_evologics) waits for; RECVIM with a protocol id ("p0") is evins' newer layout.

import common.protocols.s2c as s2c  # noqa: E402

LOGGED = (
    b"+++AT:45:RECVIM,6,2,3,ack,221305,-49,189,0.0026,E\x1d\x00\xf4\xff%\r\n"
    b"+++AT:45:RECVIM,6,2,3,ack,221305,-50,172,0.0228,E\x1d\x00\xf3\xff%\r\n"
    b"+++AT:46:RECVIM,6,2,3,ack,221305,-49,211,-0.0095,E\x1d\x00\xf4\xff%\r\n"
    b"+++AT:46:RECVIM,6,2,3,ack,221305,-51,132,-0.0185,E\x1d\x00\xf4\xff$\r\n"
    b"+++AT:12:ERROR EFAULT\r\n"
    b"+++AT:61:RECVIM,p0,18,2,3,ack,340015,-32,133,0.0534,[lat 63.44 lon 10]\r\n"
)


def test_logged_data_mode_frames_decode_at_every_split() -> None:
    events = assert_split_invariant(S2CCodec, LOGGED)
    assert events == [
        RecvIm(2, 3, True, 221305, -49, 189, 0.0026, b"E\x1d\x00\xf4\xff%"),
        RecvIm(2, 3, True, 221305, -50, 172, 0.0228, b"E\x1d\x00\xf3\xff%"),
        RecvIm(2, 3, True, 221305, -49, 211, -0.0095, b"E\x1d\x00\xf4\xff%"),
        RecvIm(2, 3, True, 221305, -51, 132, -0.0185, b"E\x1d\x00\xf4\xff$"),
        s2c.Fault("EFAULT"),  # asynchronous: it answers no command
        RecvIm(2, 3, True, 340015, -32, 133, 0.0534, b"[lat 63.44 lon 10]"),
    ]


def test_data_mode_answers_are_matched_to_their_commands() -> None:
    codec = S2CCodec(data_mode=True)
    assert codec.send(SetAddress(2)) == b"+++AT!AL2\n"  # the escape before every command
    assert codec.send(QueryPropagationTime()) == b"+++AT?T\n"
    assert codec.send(SendIm(3, b"hi", ack=True)) == b"+++AT*SENDIM,2,3,ack,hi\n"
    stream = (b"+++AT!AL:2:OK\r\n" b"+++AT?T:4:1234\r\n" b"+++AT*SENDIM:12:BUSY BACKOFF\r\n"
              b"+++AT:13:DELIVEREDIM,3\r\n")
    codec.receive_data(stream)
    assert list(codec.events()) == [Ok("!AL"), PropagationTime(1234),
                                    Busy("BACKOFF", "SENDIM"), DeliveredIm(3)]
    assert codec.frames == 4 and not codec.errors


def test_command_and_data_mode_lines_mix() -> None:
    stream = b"OK\r\n+++AT:13:DELIVEREDIM,3\r\nFAILEDIM,4\r\n"
    events = assert_split_invariant(lambda: _host_with_queries(SendIm(3, b"x")), stream)
    assert events == [Ok("SENDIM"), DeliveredIm(3), FailedIm(4)]


@pytest.mark.parametrize(("bad", "kind"), [
    (b"+++AT:5:OK\r\n", "bad_length"),  # the body is 2 bytes, not 5
    (b"+++XY:2:OK\r\n", "bad_frame"),
    (b"+++AT:OK\r\n", "bad_frame"),
    (b"+++AT:3:ok!\r\n", "garbage"),  # a body that is no modem line
])
def test_bad_frames_are_counted_and_reading_goes_on(bad: bytes, kind: str) -> None:
    codec = S2CCodec()
    codec.receive_data(bad + b"+++AT:13:DELIVEREDIM,7\r\n")
    events = list(codec.events())
    assert events[-1] == DeliveredIm(7)
    assert codec.errors[kind] >= 1


def test_piggy_back_messages() -> None:
    assert encode_command(s2c.SendPbm(1, b"st,\r\n")) == b"AT*SENDPBM,5,1,st,\r\n\n"
    dev = S2CDevice()
    dev.receive_data(b"+++AT*SENDPBM,5,1,st,\r\n\n")
    assert list(dev.events()) == [s2c.SendPbm(1, b"st,\r\n")] and dev.escaped
    line = encode_reply(s2c.RecvPbm(2, 1, 5000, -40, 190, 0.12, b"st,\r\n"))
    assert line == b"RECVPBM,5,2,1,5000,-40,190,0.1200,st,\r\n\r\n"
    events = assert_split_invariant(S2CCodec, s2c.frame(line) + line)
    assert events == [s2c.RecvPbm(2, 1, 5000, -40, 190, 0.12, b"st,\r\n")] * 2


def test_the_modem_side_notes_the_escape() -> None:
    dev = S2CDevice()
    dev.receive_data(b"+++AT?T\n")
    assert list(dev.events()) == [QueryPropagationTime()] and dev.escaped
    dev.receive_data(b"AT?AL\n")
    assert list(dev.events()) == [QueryAddress()] and not dev.escaped
    dev.receive_data(b"+++AT*SENDIM,1,2,ack,R\n")
    assert list(dev.events()) == [SendIm(2, b"R", True)] and dev.escaped
    assert s2c.frame(b"OK\r\n", "*SENDIM") == b"+++AT*SENDIM:2:OK\r\n"
