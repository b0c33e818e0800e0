"""The emulated Micro-Modem judged by WHOI's own host library, ``acomms`` 3.1.1, unmodified.

Every flow is acomms' public API as a user's script calls it (``connect_serial``,
``send_ping`` / ``wait_for_ping_reply``, ``send_packet_data`` / ``wait_for_data_packet``,
``send_minipacket`` / ``wait_for_minipacket``, ``send_uplink_request``, ``set_config`` /
``get_config``, its listener and queue hooks), on a pty and over TCP. A failing flow is a bug in
the emulator, not in acomms.
"""

from __future__ import annotations

import math
from queue import Queue
from typing import Any

import pytest
from acomms_rig import ADDRESSES, FLOATER_VELOCITY, WAIT_S, AcommsRig, next_of, nmea

# acomms' reader thread dies with a TypeError when disconnect() closes its port under it.
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")

C = 1500.0
QUANTUM_M = 0.047  # the pool profile's ranging increment


def test_connect_learns_the_address_and_settings(rig: AcommsRig) -> None:
    for node, mod in rig.modems.items():
        assert mod.id == ADDRESSES[node]  # connect_serial's $CCCFQ,SRC -> $CACFG,SRC,<id>
    fl = rig.modems["floater"]
    assert fl.query_nmea_api_level() == 11  # $CCALQ -> $CAALQ
    assert fl.get_config("CST", response_timeout=WAIT_S) == {"CST": "1"}
    assert fl.set_config("DTO", 4, response_timeout=WAIT_S) == {"DTO", "4"}
    assert fl.get_config("DTO", response_timeout=WAIT_S) == {"DTO": "4"}
    # acomms reads a group until a line names the group itself, which the emulator does not
    # send (not in what we could read of the protocol): the answer ends when the line goes quiet.
    everything = fl.get_config("ALL", response_timeout=3)
    assert everything is not None and everything["SRC"] == "1"


def test_refusals_are_caerr(rig: AcommsRig) -> None:
    fl = rig.modems["floater"]
    q = rig.messages("floater")
    fl.write_nmea("$CCXYZ,1")
    err = next_of(q, nmea("CAERR"))
    assert err["params"][1] == "NMEA" and "CCXYZ" in err["params"][3]
    fl.write_nmea("$CCCFG,NOPE,1")
    assert next_of(q, nmea("CAERR"))["params"][1] == "CCCFG"
    assert fl.get_config("NOPE", response_timeout=0.5) is None
    fl.write_nmea("$CCCYC,0,1,2,1,0,4")  # rate 1 carries 3 frames at most
    err = next_of(q, lambda m: m["type"] == "CAERR" and m["params"][1] == "CCCYC")
    assert "frames" in err["params"][3]


def test_ping_near(rig: AcommsRig) -> None:
    fl = rig.modems["floater"]
    pinged = rig.messages("agent1")
    mine = rig.messages("floater")
    t0, before = rig.now(), rig.true_range("agent1")
    # acomms' own include_cst=True attaches its CACST queue only once the CAMPR is in, and
    # waits 1 s: the CACST that follows at once was lost on a loaded machine. Listen first.
    csts: Queue[Any] = Queue()
    fl.attach_incoming_cst_queue(csts)
    try:
        fl.send_ping(2)
        owtt = fl.wait_for_ping_reply(2, timeout=10)
        cst = csts.get(timeout=WAIT_S)
    finally:
        fl.detach_incoming_cst_queue(csts)
    after, t1 = rig.true_range("agent1"), rig.now()
    assert owtt is not None
    # The Floater drifts at 0.5 m/s, so the range changes by at most 0.5 m/s: between the two
    # reads it stays within this bracket (not simply between them: a slow, loaded run reaches
    # the Floater's pass by agent1 after ~100 simulated s, where the range turns round).
    slack = math.hypot(*FLOATER_VELOCITY) * (t1 - t0)
    lo, hi = (before + after - slack) / 2, (before + after + slack) / 2
    assert lo - QUANTUM_M <= owtt * C <= hi + QUANTUM_M, (before, after, t1 - t0)
    assert (cst["src"], cst["dest"]) == (2, 1)  # CACST after CAMPR, as WHOI's docs have it
    # The ping itself went out as a transmission, with its byte count, before the reply.
    assert next_of(mine, nmea("CATXF"))["params"] == ["2"]
    campr = next_of(mine, nmea("CAMPR"))
    assert campr["params"][:2] == ["2", "1"]  # SRC the modem that replied, DEST us
    assert next_of(pinged, nmea("CAMPA"))["params"] == ["1", "2"]


def test_ping_out_of_range(rig: AcommsRig) -> None:
    fl = rig.modems["floater"]
    fl.send_ping(4)  # agent3, 400 m: beyond the 300 m of the pool
    assert fl.wait_for_ping_reply(4, timeout=3) is None


@pytest.mark.parametrize(("rate", "nbytes", "frames"), [(1, 150, 3), (5, 600, 3), (0, 20, 1)])
def test_data_packets(rig: AcommsRig, rate: int, nbytes: int, frames: int) -> None:
    fl, a1 = rig.modems["floater"], rig.modems["agent1"]
    sent = rig.messages("floater")
    csts: Queue[Any] = Queue()
    a1.attach_incoming_cst_queue(csts)
    data = bytearray((i * 7 + rate) % 256 for i in range(nbytes))
    closing = rig.closing_mps("agent1")
    fl.send_packet_data(2, data, rate_num=rate)
    got = a1.wait_for_data_packet(timeout=30)
    assert got == data
    drqs = [next_of(sent, nmea("CADRQ")) for _ in range(frames)]
    assert [int(d["params"][5]) for d in drqs] == list(range(1, frames + 1))
    assert next_of(sent, nmea("CATXF"), 15)["params"] == [str(nbytes)]
    cst = next_of(csts, lambda c: c["src"] == 1)
    assert (cst["rate_num"], cst["num_frames"], cst["bad_frames_num"]) == (rate, frames, 0)
    assert cst["dest"] == 2 and cst["snr_in"] > 0 and 0 < cst["dqf"] <= 255
    # closing at 0.5 m/s (leaving, once the Floater has passed agent1), to 0.1 m/s
    assert cst["dop"] == pytest.approx(closing, abs=0.06)
    a1.detach_incoming_cst_queue(csts)


def test_acknowledged_packet(rig: AcommsRig) -> None:
    fl = rig.modems["floater"]
    acks: list[Any] = []
    fl.ack_listeners.append(lambda ack, msg: acks.append(ack))
    q = rig.messages("floater")
    fl.send_packet_data(3, bytearray(b"ack me" * 20), rate_num=1, ack=True)
    assert rig.modems["agent2"].wait_for_data_packet(timeout=15) == bytearray(b"ack me" * 20)
    next_of(q, lambda m: m["type"] == "CAACK" and m["params"][2] == "2")
    assert [(a.src, a.dest, a.frame_num) for a in acks] == [(3, 1, 1), (3, 1, 2)]


def test_broadcast(rig: AcommsRig) -> None:
    fl = rig.modems["floater"]
    queues = {n: Queue() for n in ("agent1", "agent2", "agent3")}
    for n, q in queues.items():
        rig.modems[n].attach_packetrx_queue(q)
    fl.send_packet_data(0, bytearray(b"to everyone"), rate_num=1)
    for n in ("agent1", "agent2"):
        pkt = queues[n].get(timeout=15)
        assert (pkt.cycleinfo.src, pkt.cycleinfo.dest) == (1, 0)
        assert bytes(pkt.frames[0].data) == b"to everyone"
    # agent3 is out of range: it heard nothing (the next packet it gets is its own test's).
    assert queues["agent3"].empty()
    for n, q in queues.items():
        rig.modems[n].detach_packetrx_queue(q)


def test_minipacket(rig: AcommsRig) -> None:
    fl = rig.modems["floater"]
    q = rig.messages("floater")
    fl.send_minipacket(2, "1ABC")
    assert rig.modems["agent1"].wait_for_minipacket(timeout=10) == "1ABC"
    assert next_of(q, nmea("CAMUC"))["params"] == ["1", "2", "1ABC"]
    assert next_of(q, nmea("CATXF"))["params"] == ["2"]


def test_uplink(rig: AcommsRig) -> None:
    fl, a2 = rig.modems["floater"], rig.modems["agent2"]
    a2.set_uplink_data_function(lambda drq: bytearray(b"status of agent2"))
    asked = rig.messages("agent2")
    fl.send_uplink_request(3, rate_num=1)  # $CCCYC,0,3,1,...: agent2, send us your data
    assert fl.wait_for_data_packet(timeout=15) == bytearray(b"status of agent2")
    cyc = next_of(asked, nmea("CACYC"))
    assert cyc["params"][1:3] == ["3", "1"]  # agent2's modem names itself the source
    assert next_of(asked, nmea("CADRQ"))["params"][1:3] == ["3", "1"]


def test_periodic_revision(rig: AcommsRig) -> None:
    a3 = rig.modems["agent3"]
    revs: list[Any] = []
    a3.carev_listeners.append(revs.append)
    try:
        assert a3.set_config("REV", 1, response_timeout=WAIT_S) == {"REV", "1"}
        msg = next_of(rig.messages("agent3"), nmea("CAREV"), 15)
        assert msg["params"][1] == "AUV"
        assert a3.fw_version == msg["params"][2]  # acomms reads the firmware version from it
        assert revs
    finally:
        a3.set_config("REV", 0, response_timeout=WAIT_S)


def test_doppler_sign_follows_the_geometry(rig: AcommsRig) -> None:
    # The Floater drifts north: it comes closer to agent1 (north of it) and leaves agent2
    # (south of it) at 0.5 m/s; the Micro-Modem's Doppler speed is positive when closing.
    fl = rig.modems["floater"]
    dops = {}
    for n in ("agent1", "agent2"):
        q: Queue[Any] = Queue()
        rig.modems[n].attach_incoming_cst_queue(q)
        dops[n] = q
    c1, c2 = rig.closing_mps("agent1"), rig.closing_mps("agent2")
    assert c2 == pytest.approx(-0.5, abs=1e-6)  # always south of the Floater
    fl.send_packet_data(0, bytearray(b"doppler"), rate_num=1)
    d1 = next_of(dops["agent1"], lambda c: c["src"] == 1)["dop"]
    d2 = next_of(dops["agent2"], lambda c: c["src"] == 1)["dop"]
    # +0.5 while the Floater comes up to agent1, -0.5 once it has passed it (slow tests)
    assert d1 == pytest.approx(c1, abs=0.06) and d2 == pytest.approx(c2, abs=0.06)
