"""Tests of the WHOI Micro-Modem codec and of the NMEA framing it shares with GPS."""

from __future__ import annotations

import itertools
from collections import Counter
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from splitting import assert_split_invariant, feed

from common.protocols import micromodem as mm
from common.protocols.micromodem import (
    BROADCAST,
    MAX_FRAME_BYTES,
    Acknowledgement,
    CycleInit,
    DataRequest,
    Echo,
    ErrorEvent,
    LocalProtocolError,
    MicroModemDevice,
    MicroModemParser,
    MiniPacket,
    ModemError,
    Ping,
    PingReceived,
    PingReply,
    ReceivedData,
    Revision,
    TxData,
    UnknownSentence,
    encode_command,
    encode_event,
)
from common.protocols.nmea import (
    RemoteProtocolError,
    Sentence,
    SentenceReader,
    checksum,
    decode_sentence,
    encode_sentence,
)

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])




def with_cs(body: str) -> bytes:
    """A sentence with its checksum computed here, independently of the codec."""
    cs = 0
    for ch in body:
        cs ^= ord(ch)
    return f"${body}*{cs:02X}\r\n".encode()


# -- NMEA sentences ------------------------------------------------------------------------------


def test_checksum_of_a_micromodem_ping_by_hand() -> None:
    # C=0x43 C=0x43 M=0x4D P=0x50 C=0x43 ,=0x2C 1=0x31 ,=0x2C 2=0x32
    # 43^43 = 00; ^4D = 4D; ^50 = 1D; ^43 = 5E; ^2C = 72; ^31 = 43; ^2C = 6F; ^32 = 5D
    assert checksum("CCMPC,1,2") == 0x5D
    assert encode_command(Ping(1, 2)) == b"$CCMPC,1,2*5D\r\n"


def test_decode_sentence_splits_fields_and_keeps_empty_ones() -> None:
    s = decode_sentence(b"$CAMPR,1,2,,*" + b"%02X" % checksum("CAMPR,1,2,,"))
    assert s == Sentence("CAMPR", ("1", "2", "", ""))
    assert (s.talker, s.type) == ("CA", "MPR")


def test_lower_case_checksum_digits_are_accepted() -> None:
    assert decode_sentence(b"$CCMPC,1,2*5d").address == "CCMPC"


@pytest.mark.parametrize(
    ("line", "kind"),
    [
        (b"$CCMPC,1,2*5E", "bad_checksum"),
        (b"$CCMPC,1,2", "missing_checksum"),
        (b"$CCMPC,1,2*5", "bad_checksum_field"),
        (b"$CCMPC,1,2*G1", "bad_checksum_field"),
        (b"$CCM\xffPC,1,2*5D", "non_ascii"),
        (b"$cc,1*" + b"%02X" % checksum("cc,1"), "bad_address"),
        (b"CCMPC,1,2*5D", "garbled"),
    ],
)
def test_decode_sentence_names_the_damage(line: bytes, kind: str) -> None:
    with pytest.raises(RemoteProtocolError) as e:
        decode_sentence(line)
    assert e.value.kind == kind


def test_encode_sentence_refuses_reserved_characters() -> None:
    for bad in ("a,b", "a*b", "a$b", "a\r\n", "é"):
        with pytest.raises(LocalProtocolError):
            encode_sentence("CCTXD", ("1", bad))
    with pytest.raises(LocalProtocolError):
        encode_sentence("cc", ())


GOOD = with_cs("CAMPA,3,1")


@pytest.mark.parametrize(
    ("bad", "kind"),
    [
        (b"\x00\x01\xfe binary junk\r\n", "garbage"),
        (b"$CAMPR,1,2", "truncated"),  # no line end: the next '$' cuts it off
        (b"$CA" + b"A" * 2000 + b"\r\n", "too_long"),
        (b"$CAMPA,3,1*00\r\n", "bad_checksum"),
        (b"$CAMPA,3,1\r\n", "missing_checksum"),
        (with_cs("CARXD,1,2,0,1,ABCX"), "bad_hex"),
        (with_cs("CARXD,1,2,0,1,ABC"), "bad_hex"),
        (with_cs("CAMPR,1,2,fast"), "bad_field"),
        (with_cs("CAMPR,1,2,-0.5"), "bad_field"),
        (with_cs("CAMPA,x,1"), "bad_field"),
        (with_cs("CARXD,1,2,7,1,AB"), "bad_field"),
        (with_cs("CAMUA,1,2,FFFF"), "bad_field"),
        (with_cs("CAMPR,1,2"), "short_sentence"),
        (with_cs("CADRQ,000000,1,2,0"), "short_sentence"),
    ],
)
def test_each_error_is_counted_and_parsing_goes_on(bad: bytes, kind: str) -> None:
    stream = GOOD + bad + GOOD
    events = assert_split_invariant(MicroModemParser, stream)
    assert events[0] == PingReceived(3, 1) and events[-1] == PingReceived(3, 1)
    assert [e.kind for e in events if isinstance(e, ErrorEvent)] == [kind]
    p = MicroModemParser()
    p.receive_data(stream)
    assert p.errors == Counter({kind: 1})


def test_blank_lines_and_bare_carriage_returns_are_not_errors() -> None:
    p = MicroModemParser()
    p.receive_data(b"\r\n\r\n" + GOOD + b"\n \r\n")
    assert list(p.events()) == [PingReceived(3, 1)]
    assert not p.errors


def test_a_sentence_after_junk_on_the_same_line_is_kept() -> None:
    p = MicroModemParser()
    p.receive_data(b"\xde\xad" + GOOD)
    events = list(p.events())
    assert isinstance(events[0], ErrorEvent) and events[0].kind == "garbage"
    assert events[1] == PingReceived(3, 1)


def test_reader_counts_into_a_shared_counter() -> None:
    errors: Counter[str] = Counter()
    r = SentenceReader(errors=errors)
    r.receive_data(b"$GPXXX,1*00\r\n")
    (ev,) = r.events()
    assert isinstance(ev, ErrorEvent) and errors == Counter(bad_checksum=1)


# -- modem -> host -------------------------------------------------------------------------------


def test_the_documented_sentences_decode() -> None:
    stream = b"".join(with_cs(b) for b in [
        "CAMPA,3,1",
        "CAMPR,1,3,0.6667",
        "CADRQ,120000,1,3,1,64,1",
        "CARXD,3,1,1,1,48656C6C6F",
        "CAACK,1,3,1,1",
        "CAMUA,3,0,1ABC",
        "CACYC,0,1,3,2,1,1",
        "CAREV,000011,INIT,0.93.0.30",
        "CAREV,120000,AUV,0.93.0.30",
        "CAERR,120000,SERIAL,1,BAD_SENTENCE",
        "CATXD,1,3,1,5",
        "CAXST,20240101,120000,1,2",
    ])
    events = assert_split_invariant(MicroModemParser, stream)
    assert events[:11] == [
        PingReceived(3, 1),
        PingReply(1, 3, 0.6667),
        DataRequest("120000", 1, 3, True, 64, 1),
        ReceivedData(3, 1, True, 1, b"Hello"),
        Acknowledgement(1, 3, 1, True),
        MiniPacket(3, 0, 0x1ABC),
        CycleInit(1, 3, 2, True, 1),
        Revision("000011", "INIT", "0.93.0.30"),
        Revision("120000", "AUV", "0.93.0.30"),
        ModemError("120000", "SERIAL", "1,BAD_SENTENCE"),
        Echo("CATXD", ("1", "3", "1", "5")),
    ]
    unknown = events[11]
    assert isinstance(unknown, UnknownSentence)
    assert unknown.address == "CAXST" and unknown.fields == ("20240101", "120000", "1", "2")


def test_revision_init_means_reboot() -> None:
    assert Revision("000011", "INIT", "0.93.0.30").reboot
    assert not Revision("120000", "AUV", "0.93.0.30").reboot
    p = MicroModemParser()
    p.receive_data(with_cs("CAREV,000011,0.93,INIT"))
    (ev,) = p.events()
    assert isinstance(ev, Revision) and ev.reboot


def test_unknown_sentences_are_counted_apart_from_errors() -> None:
    p = MicroModemParser()
    p.receive_data(with_cs("CAXST,1") + with_cs("CAXST,2") + with_cs("CASHF,1"))
    assert [type(e) for e in p.events()] == [UnknownSentence] * 3
    assert p.unknown == Counter(CAXST=2, CASHF=1)
    assert not p.errors


def test_received_data_decodes_hex_of_any_case() -> None:
    p = MicroModemParser()
    p.receive_data(with_cs("CARXD,3,0,0,1,00ff10Ab"))
    assert list(p.events()) == [ReceivedData(3, BROADCAST, False, 1, b"\x00\xff\x10\xab")]


# -- host -> modem -------------------------------------------------------------------------------

COMMANDS: list[Any] = [
    Ping(1, 3),
    CycleInit(1, 3, rate=2, ack=True, npkts=1),
    CycleInit(1, BROADCAST, rate=0, ack=False, npkts=3),
    TxData(1, 3, True, bytes(range(64))),
    TxData(1, BROADCAST, False, b"\x00"),
    TxData(5, 6, False, bytes(MAX_FRAME_BYTES)),
    MiniPacket(1, 3, 0x1FFF),
    MiniPacket(1, BROADCAST, 0),
    mm.ConfigQuery("SRC"),
    mm.ConfigSet("SRC", "3"),
    mm.ApiQuery(),
]


def test_commands_encode_to_the_documented_sentences() -> None:
    assert encode_command(CycleInit(1, 3, 2, True, 1)) == with_cs("CCCYC,0,1,3,2,1,1")
    assert encode_command(TxData(1, 3, True, b"Hi")) == with_cs("CCTXD,1,3,1,4869")
    assert encode_command(MiniPacket(1, 3, 0x1ABC)) == with_cs("CCMUC,1,3,1ABC")


def test_every_command_round_trips_through_the_modem_side() -> None:
    stream = b"".join(encode_command(c) for c in COMMANDS)
    events = assert_split_invariant(MicroModemDevice, stream)
    assert events == COMMANDS


@pytest.mark.parametrize(
    "cmd",
    [
        Ping(1, 128),
        Ping(-1, 2),
        Ping(2, 2),
        Ping(1, BROADCAST),
        CycleInit(1, BROADCAST, ack=True),
        CycleInit(1, 2, rate=7),
        CycleInit(1, 2, npkts=0),
        TxData(1, 2, False, b""),
        TxData(1, 2, False, bytes(MAX_FRAME_BYTES + 1)),
        TxData(1, BROADCAST, True, b"x"),
        MiniPacket(1, 2, 0x2000),
        "$CCMPC,1,2",
    ],
)
def test_bad_commands_are_local_protocol_errors(cmd: Any) -> None:
    with pytest.raises(LocalProtocolError):
        encode_command(cmd)


EVENTS: list[Any] = [
    PingReceived(3, 1),
    PingReply(1, 3, 0.6667),
    PingReply(1, 3, 0.0),
    DataRequest("235959", 1, 3, False, 32, 2),
    ReceivedData(3, 1, True, 1, bytes(range(256))),
    ReceivedData(3, 0, False, 2, b""),
    Acknowledgement(1, 3, 1, False),
    MiniPacket(3, 1, 0x0042),
    CycleInit(3, 1, 1, False, 2),
    Revision("000011", "INIT", "0.93.0.30"),
    ModemError("120000", "DSP", "BAD_CRC"),
    Echo("CAMPC", ("1", "3")),
    mm.Config("SRC", "1"),
    mm.Config("ALL", ""),
    mm.ApiLevel("uMM", 11),
    mm.TxStarted(192),
    mm.TxFinished(2),
    mm.RxStarted(3),
    mm.Notice("BAD_CRC", 2),
    mm.CycleStats(mode=0, toa="20260101120000.250000", rate=1, src=2, dest=1, packet_type=3,
                  nframes=3, bad_frames=1, snr_in_db=12.5, snr_out_db=10.0, mse_db=-9.5,
                  dqf=180, doppler_mps=-0.3),
]


def test_every_event_round_trips_through_the_host_side() -> None:
    stream = b"".join(encode_event(e) for e in EVENTS)
    events = assert_split_invariant(MicroModemParser, stream)
    assert events == EVENTS


def test_a_fake_modem_and_the_host_parser_talk() -> None:
    host, modem = MicroModemParser(), MicroModemDevice()
    modem.receive_data(host.send(Ping(1, 3)))
    (cmd,) = modem.events()
    assert cmd == Ping(1, 3)
    host.receive_data(modem.send(Echo("CAMPC", ("1", "3"))) + modem.send(PingReply(3, 1, 0.5)))
    assert list(host.events()) == [Echo("CAMPC", ("1", "3")), PingReply(3, 1, 0.5)]


def test_cacst_of_a_real_modem_as_goby_logged_it() -> None:
    # Version 0 (firmware before 0.93.0.52), from Goby's mm_driver.proto comment.
    p = MicroModemParser()
    p.receive_data(with_cs("CACST,0,223413.0000,0,1440,25,0175,0166,75,01,01,01,03,1,007,006,0,"
                           "3,3,0,146,03,04,-100,-1,000,-1.2,45,10000,2000"))
    (cst,) = p.events()
    assert isinstance(cst, mm.CycleStats) and cst.version == 0
    assert (cst.rate, cst.src, cst.dest, cst.packet_type, cst.nframes, cst.bad_frames) == \
        (1, 7, 6, mm.PACKET_PSK, 3, 0)
    assert (cst.snr_in_db, cst.dqf, cst.doppler_mps, cst.carrier_hz) == (3.0, 0, -1.2, 10000)


def test_cacst_version_6_is_what_acomms_reads() -> None:
    from acomms.cyclestats import CycleStats as AcommsCycleStats
    from acomms.micromodem import Message

    c = mm.CycleStats(mode=0, toa="20260101120000.250000", rate=5, src=2, dest=1,
                      packet_type=3, nframes=8, bad_frames=0, snr_in_db=12.5, snr_out_db=10.0,
                      mse_db=-9.5, dqf=180, doppler_mps=0.42)
    theirs = AcommsCycleStats.from_nmea_msg(Message(encode_event(c).decode()))
    # The Doppler field has the classic modem's one decimal (0.1 m/s).
    assert (theirs["rate_num"], theirs["src"], theirs["dest"], theirs["num_frames"],
            theirs["bad_frames_num"], theirs["dqf"], theirs["dop"], theirs["snr_in"]) == \
        (5, 2, 1, 8, 0, 180, 0.4, 12.5)
    assert theirs["toa"].microsecond == 250000


def test_cacst_doppler_has_the_resolution_of_its_version() -> None:
    # Versions 0 and 6 (the classic Micro-Modem: Goby's logged "-1.2", DCCL precision 1) print
    # one decimal; version 8 (a Micro-Modem 2's, "0.01" in a public log) two.
    base = dict(mode=0, toa="20260101120000.250000", rate=1, src=2, dest=1, packet_type=3,
                nframes=1, bad_frames=0, snr_in_db=12.5, snr_out_db=10.0, mse_db=-9.5, dqf=180,
                doppler_mps=-0.27)
    assert mm.doppler_resolution(0) == mm.doppler_resolution(6) == mm.DOPPLER_RESOLUTION_MPS
    assert mm.DOPPLER_RESOLUTION_MPS == 0.1
    for version, text in ((6, b",-0.3,"), (0, b",-0.3,"), (8, b",-0.27,")):
        line = encode_event(mm.CycleStats(**base, version=version))  # type: ignore[arg-type]
        assert text in line
        p = MicroModemParser()
        p.receive_data(line)
        (cst,) = p.events()
        assert isinstance(cst, mm.CycleStats) and cst.doppler_mps == float(text.strip(b","))


def test_the_modem_side_treats_other_commands_as_unknown() -> None:
    dev = MicroModemDevice()
    dev.receive_data(with_cs("CCPDT,1,1,1,1,1000,1,0,0,0") + with_cs("CCTXD,1,2,1,XYZ1"))
    events = list(dev.events())
    assert isinstance(events[0], UnknownSentence) and events[0].address == "CCPDT"
    assert isinstance(events[1], ErrorEvent) and events[1].kind == "bad_hex"
    assert dev.unknown == Counter(CCPDT=1) and dev.errors == Counter(bad_hex=1)


# -- properties ---------------------------------------------------------------------------------


@FUZZ
@given(st.binary(max_size=400))
def test_random_bytes_never_raise(data: bytes) -> None:
    p = MicroModemParser()
    p.receive_data(data)
    p.receive_data(b"\r\n" + GOOD)
    events = list(p.events())
    assert events[-1] == PingReceived(3, 1)  # back in step after any garbage
    assert sum(isinstance(e, ErrorEvent) for e in events) == sum(p.errors.values())


@FUZZ
@given(st.binary(max_size=400))
def test_random_bytes_never_raise_on_the_modem_side(data: bytes) -> None:
    dev = MicroModemDevice()
    dev.receive_data(data)
    dev.receive_data(b"\r\n" + encode_command(Ping(1, 2)))
    assert list(dev.events())[-1] == Ping(1, 2)


_PIECES = st.sampled_from(
    [encode_event(e) for e in EVENTS]
    + [b"\xff\x00junk", b"$CAMPR,1", b"\r\n", b"$CAMPA,3,1*00\r\n", b"$", b"\n", b"A" * 300]
)


@FUZZ
@given(st.lists(_PIECES, max_size=12), st.lists(st.integers(0, 5000), max_size=6))
def test_events_do_not_depend_on_how_the_stream_is_split(pieces: list[bytes],
                                                         cuts: list[int]) -> None:
    stream = b"".join(pieces)
    bounds = sorted({0, len(stream), *(c % (len(stream) + 1) for c in cuts)})
    chunks = [stream[a:b] for a, b in itertools.pairwise(bounds)]
    assert feed(MicroModemParser, chunks) == feed(MicroModemParser, [stream])
