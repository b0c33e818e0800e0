"""The S2C driver in the modem's data mode, over TCP as S2Cs are reached on port 9200, and the
status reply carried by a piggy-back message."""

from __future__ import annotations

import pytest
from driver_rig import Rig, status, until, wait_for

from common import acoustic
from common import messages as m


def _req(rig: Rig, node: str, kind: str, msg: m.Message) -> None:
    rig.bus.put(rig.keys.modem_tx(node, kind), msg.encode())


@pytest.mark.parametrize("tcp", [True, False])
async def test_data_mode_ranging_and_status_reply(rig_factory, tcp: bool) -> None:
    rig: Rig = await rig_factory()
    dev_f, fl = await rig.modem("floater", tcp=tcp, mode="data")
    _, a1 = await rig.modem("agent1", tcp=tcp, mode="data")
    rng = rig.bus.subscribe(rig.keys.modem_rx("floater", "range"))
    await until(lambda: fl.address_confirmed and a1.address_confirmed)  # AT!AL, then AT?AL
    assert fl.codec.frames >= 3  # every answer came framed (+++AT...:<len>:...)
    st = acoustic.StatusReply(behaviour=acoustic.BEHAVIOURS[1], state=acoustic.AGENT_STATES[2],
                              cmd_seq=42, heading_rad=1.5, depth_m=1.0, flags=1)
    _req(rig, "agent1", "reply", m.ReplyPayload(payload=acoustic.encode_status(st)))
    await until(lambda: not a1.codec.pending)  # AT*SENDPBM answered
    _req(rig, "floater", "ping", m.PingRequest(dst="agent1", timeout_s=2.0))
    ev = m.decode(m.RangeEvent, (await wait_for(rng)).payload)
    assert not ev.timeout and ev.range_m == pytest.approx(50.0, abs=0.05)
    # The status rode the acknowledgement (RECVPBM), byte for byte.
    assert ev.payload == acoustic.encode_status(st)
    assert not dev_f.errors.counts and dev_f.raw_data == 0


async def test_data_mode_broadcast_with_doppler(rig_factory) -> None:
    rig: Rig = await rig_factory(floater_velocity=(0.5, 0.0))
    _, fl = await rig.modem("floater", tcp=True, mode="data")
    _, a2 = await rig.modem("agent2", tcp=True, mode="data")
    b2 = rig.bus.subscribe(rig.keys.modem_rx("agent2", "broadcast"))
    await until(lambda: fl.address_confirmed and a2.address_confirmed)
    _req(rig, "floater", "broadcast", m.BroadcastRequest(payload=b"\r\n+++AT:3:OK\r\n"))
    ev = m.decode(m.BroadcastEvent, (await wait_for(b2)).payload)
    assert ev.payload == b"\r\n+++AT:3:OK\r\n"  # raw bytes that look like a frame stay data
    assert ev.doppler_mps == pytest.approx(0.5, abs=0.011)


async def test_modem_faults_and_a_wrong_address_are_reported(rig_factory) -> None:
    rig: Rig = await rig_factory()
    dev, fl = await rig.modem("floater", mode="data")
    st = rig.bus.subscribe(rig.keys.modem_status("floater"))
    await until(lambda: fl.address_confirmed)
    dev.inject(b"+++AT:12:ERROR EFAULT\r\n")  # asynchronous: no command's answer
    err = status(await wait_for(st, lambda s: "fault" in status(s).reason))
    assert err.reason == "modem fault: EFAULT" and fl.errors.counts["modem_fault"] == 1
    dev.address = 9  # a modem that keeps another address
    fl.link.reopen()
    err = status(await wait_for(st, lambda s: "mismatch" in status(s).reason))
    assert err.state == "error" and fl.errors.counts["address_mismatch"] == 1
