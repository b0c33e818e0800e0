"""The serial modem drivers against emulated S2C and Micro-Modem devices on ptys."""

from __future__ import annotations

import math

import pytest
from driver_rig import ADDRESSES, Rig, status, until, wait_for

from common import messages as m
from common.drivers.serial_link import Backoff

KINDS = ["s2c", "micromodem"]


def _req(rig: Rig, node: str, kind: str, msg: m.Message) -> None:
    rig.bus.put(rig.keys.modem_tx(node, kind), msg.encode())


async def _connected(rig: Rig, *drivers: object) -> None:
    await until(lambda: all(d.link.connected for d in drivers))  # type: ignore[attr-defined]


@pytest.mark.parametrize("kind", KINDS)
async def test_ranging_and_the_pinged_side(rig_factory, kind: str) -> None:
    rig: Rig = await rig_factory()
    _, fl = await rig.modem("floater", kind)
    _, a1 = await rig.modem("agent1", kind)
    rng = rig.bus.subscribe(rig.keys.modem_rx("floater", "range"))
    pinged = rig.bus.subscribe(rig.keys.modem_rx("agent1", "ping"))
    await _connected(rig, fl, a1)
    t0 = rig.clock.now()
    _req(rig, "floater", "ping", m.PingRequest(dst="agent1", t=t0, timeout_s=2.0))
    ev = m.decode(m.RangeEvent, (await wait_for(rng)).payload)
    assert ev.peer == "agent1" and not ev.timeout
    assert ev.range_m == pytest.approx(50.0, abs=0.05)  # 4.7 cm ranging increment
    assert ev.travel_time_s == pytest.approx(2 * ev.range_m / 1500.0, rel=1e-4)
    assert t0 < ev.t < rig.clock.now()  # when the agent answered, not when it was reported
    assert m.decode(m.PingEvent, (await wait_for(pinged)).payload).src == "floater"


@pytest.mark.parametrize("kind", KINDS)
async def test_unicast_and_broadcast(rig_factory, kind: str) -> None:
    rig: Rig = await rig_factory()
    _, fl = await rig.modem("floater", kind)
    _, a1 = await rig.modem("agent1", kind)
    _, a2 = await rig.modem("agent2", kind)
    uni = rig.bus.subscribe(rig.keys.modem_rx("agent1", "unicast"))
    b1 = rig.bus.subscribe(rig.keys.modem_rx("agent1", "broadcast"))
    b2 = rig.bus.subscribe(rig.keys.modem_rx("agent2", "broadcast"))
    st = rig.bus.subscribe(rig.keys.modem_status("floater"))
    await _connected(rig, fl, a1, a2)
    payload = bytes(range(64))  # a full packet, every byte value of a header included
    _req(rig, "floater", "unicast", m.UnicastRequest(dst="agent1", payload=payload))
    got = m.decode(m.UnicastEvent, (await wait_for(uni)).payload)
    assert (got.src, got.payload) == ("floater", payload)
    await wait_for(st, lambda s: status(s).state == "idle" and "done" in status(s).reason)
    _req(rig, "floater", "broadcast", m.BroadcastRequest(payload=b"\r\n,all,\r\n"))
    for sub in (b1, b2):
        ev = m.decode(m.BroadcastEvent, (await wait_for(sub)).payload)
        assert (ev.src, ev.payload) == ("floater", b"\r\n,all,\r\n")
    states = []
    while (s := st.get_nowait()) is not None:
        states.append(status(s).state)
    assert "busy" in states


async def test_s2c_doppler_from_recvim_velocity(rig_factory) -> None:
    # The Floater drifts north at 0.5 m/s: agent2 (due south) sees it recede, agent1 (at
    # 30 N, 40 E) sees it come closer at 0.5 * 30 / 50 = 0.3 m/s.
    rig: Rig = await rig_factory(floater_velocity=(0.5, 0.0))
    _, fl = await rig.modem("floater")
    _, a1 = await rig.modem("agent1")
    _, a2 = await rig.modem("agent2")
    b1 = rig.bus.subscribe(rig.keys.modem_rx("agent1", "broadcast"))
    b2 = rig.bus.subscribe(rig.keys.modem_rx("agent2", "broadcast"))
    await _connected(rig, fl, a1, a2)
    _req(rig, "floater", "broadcast", m.BroadcastRequest(payload=b"x"))
    d1 = m.decode(m.BroadcastEvent, (await wait_for(b1)).payload).doppler_mps
    d2 = m.decode(m.BroadcastEvent, (await wait_for(b2)).payload).doppler_mps
    assert d1 == pytest.approx(-0.3, abs=0.02)
    assert d2 == pytest.approx(0.5, abs=0.02)


@pytest.mark.parametrize("kind", KINDS)
async def test_modem_busy(rig_factory, kind: str) -> None:
    rig: Rig = await rig_factory()
    _, fl = await rig.modem("floater", kind)
    st = rig.bus.subscribe(rig.keys.modem_status("floater"))
    rng = rig.bus.subscribe(rig.keys.modem_rx("floater", "range"))
    await _connected(rig, fl)
    _req(rig, "floater", "broadcast", m.BroadcastRequest(payload=b"first"))
    await wait_for(st, lambda s: status(s).state == "busy")
    # Still transmitting the first packet (1 s of airtime): both are refused by the modem.
    _req(rig, "floater", "broadcast", m.BroadcastRequest(payload=b"second"))
    err = status(await wait_for(st, lambda s: status(s).state == "error"))
    assert err.reason.startswith("busy") and "transmitting" in err.reason
    _req(rig, "floater", "ping", m.PingRequest(dst="agent1", timeout_s=2.0))
    assert m.decode(m.RangeEvent, (await wait_for(rng)).payload).timeout  # never left unsaid
    await wait_for(st, lambda s: status(s).state == "idle")
    # A request the driver cannot map is refused without reaching the modem.
    _req(rig, "floater", "unicast", m.UnicastRequest(dst="agent9", payload=b"x"))
    err = status(await wait_for(st, lambda s: status(s).state == "error"))
    assert "no modem address" in err.reason


async def test_micromodem_reboot(rig_factory) -> None:
    rig: Rig = await rig_factory()
    dev, fl = await rig.modem("floater", "micromodem")
    _, a1 = await rig.modem("agent1", "micromodem")
    st = rig.bus.subscribe(rig.keys.modem_status("floater"))
    rng = rig.bus.subscribe(rig.keys.modem_rx("floater", "range"))
    await _connected(rig, fl, a1)
    _req(rig, "floater", "ping", m.PingRequest(dst="agent1", timeout_s=5.0))
    dev.reboot()  # $CAREV,...,INIT while the ping is in flight
    err = status(await wait_for(st, lambda s: status(s).state == "error"))
    assert err.reason == "modem rebooted"
    assert m.decode(m.RangeEvent, (await wait_for(rng)).payload).timeout
    assert status(await wait_for(st, lambda s: status(s).state == "idle")).reason == \
        "reconfigured"
    assert fl.errors.counts["modem_reboots"] == 1
    # The driver goes on: the next ping ranges (once the medium has given up the old one).
    await until(lambda: rig.hub.requests == 1 and rig.hub.medium.next_time() is None,
                timeout_s=5.0)
    _req(rig, "floater", "ping", m.PingRequest(dst="agent1", timeout_s=2.0))
    ev = m.decode(m.RangeEvent, (await wait_for(rng)).payload)
    assert ev.range_m == pytest.approx(50.0, abs=0.05)


async def test_micromodem_caerr_is_reported(rig_factory) -> None:
    rig: Rig = await rig_factory()
    dev, fl = await rig.modem("floater", "micromodem")
    st = rig.bus.subscribe(rig.keys.modem_status("floater"))
    await _connected(rig, fl)
    dev.inject(b"$CAERR,120000,XPND,3,transponder fault*00\r\n")  # wrong checksum: counted
    from common.protocols.nmea import encode_sentence

    dev.inject(encode_sentence("CAERR", ("120000", "XPND", "3", "transponder fault")))
    err = status(await wait_for(st, lambda s: status(s).state == "error"))
    assert err.reason == "transponder fault"
    assert fl.errors.counts["device_bad_checksum"] == 1


@pytest.mark.parametrize("kind", KINDS)
async def test_port_disappears_and_comes_back(rig_factory, kind: str) -> None:
    rig: Rig = await rig_factory()
    dev, fl = await rig.modem("floater", kind)
    _, a1 = await rig.modem("agent1", kind)
    fl.link.backoff = Backoff(initial_s=0.05, max_s=0.4, jitter=0.25)
    st = rig.bus.subscribe(rig.keys.modem_status("floater"))
    rng = rig.bus.subscribe(rig.keys.modem_rx("floater", "range"))
    await _connected(rig, fl, a1)
    dev.endpoint.unplug()  # the USB adapter is pulled: the pty master closes
    lost = status(await wait_for(st, lambda s: status(s).state == "error"))
    assert lost.reason.startswith("port lost")
    for _ in range(3):  # the link keeps trying, and says so each time
        assert status(await wait_for(st)).reason == "reconnecting"
    _req(rig, "floater", "ping", m.PingRequest(dst="agent1", timeout_s=2.0))
    assert m.decode(m.RangeEvent, (await wait_for(rng)).payload).timeout  # not connected
    assert status(await wait_for(st, lambda s: status(s).reason == "not connected")).state == \
        "error"
    dev.endpoint.replug()  # a new pty behind the same path
    back = status(await wait_for(st, lambda s: status(s).state == "idle"))
    assert back.reason == "connected"
    assert fl.link.connects == 2 and fl.link.losses == 1
    _req(rig, "floater", "ping", m.PingRequest(dst="agent1", timeout_s=2.0))
    ev = m.decode(m.RangeEvent, (await wait_for(rng)).payload)
    assert ev.range_m == pytest.approx(50.0, abs=0.05)


async def test_garbled_lines_are_counted_and_survived(rig_factory) -> None:
    rig: Rig = await rig_factory()
    dev, a1 = await rig.modem("agent1")
    uni = rig.bus.subscribe(rig.keys.modem_rx("agent1", "unicast"))
    await _connected(rig, a1)
    junk = (b"\x00\xffnoise\r\n"  # not a modem line
            b"RECVIM,4,1,2,noack,1000,-50,200,0.1,toolong\r\n"  # data longer than its len
            b"RECVIM,3,1,2,noack\r\n"  # truncated header
            b"DELIVEREDIM,abc\r\n"  # bad number
            + b"X" * 600 + b"\r\n")  # too long
    good = b"RECVIM,5,1,2,noack,1000,-50,200,0.1000,hello\r\n"
    for i in range(0, len(junk), 7):  # in odd pieces, as a UART delivers them
        dev.inject(junk[i:i + 7])
    dev.inject(good)
    ev = m.decode(m.UnicastEvent, (await wait_for(uni)).payload)
    assert (ev.src, ev.payload, ev.doppler_mps) == ("floater", b"hello", 0.1)
    kinds = {k for k in a1.errors.counts if k.startswith("device_")}
    assert kinds >= {"device_garbage", "device_bad_length", "device_truncated",
                     "device_bad_field", "device_too_long"}


async def test_s2c_over_tcp_socket_url(rig_factory) -> None:
    rig: Rig = await rig_factory()
    _, fl = await rig.modem("floater", tcp=True)
    _, a1 = await rig.modem("agent1", tcp=True)
    assert fl.settings.url.startswith("socket://127.0.0.1:")
    rng = rig.bus.subscribe(rig.keys.modem_rx("floater", "range"))
    await _connected(rig, fl, a1)
    _req(rig, "floater", "ping", m.PingRequest(dst="agent1", timeout_s=2.0))
    ev = m.decode(m.RangeEvent, (await wait_for(rng)).payload)
    assert ev.range_m == pytest.approx(50.0, abs=0.05)


def test_backoff_is_exponential_capped_and_jittered() -> None:
    import random

    b = Backoff(initial_s=0.1, max_s=1.0, factor=2.0, jitter=0.25, rng=random.Random(3))
    delays = [b.next() for _ in range(8)]
    bases = [0.1, 0.2, 0.4, 0.8, 1.0, 1.0, 1.0, 1.0]
    for d, base in zip(delays, bases, strict=True):
        assert 0.75 * base <= d <= 1.25 * base
    assert len({round(d, 6) for d in delays[4:]}) == 4  # jitter: no lockstep at the cap
    b.reset()
    assert b.next() <= 0.125
    assert not math.isnan(delays[0]) and ADDRESSES["floater"] == 1


async def test_s2c_late_answers_stay_matched_to_their_commands(rig_factory) -> None:
    rig: Rig = await rig_factory()
    dev, fl = await rig.modem("floater")
    _, a1 = await rig.modem("agent1")
    st = rig.bus.subscribe(rig.keys.modem_status("floater"))
    rng = rig.bus.subscribe(rig.keys.modem_rx("floater", "range"))
    await _connected(rig, fl, a1)
    held: list[bytes] = []
    dev.endpoint.set_receiver(held.append)  # the modem stalls: commands pile up unanswered
    _req(rig, "floater", "broadcast", m.BroadcastRequest(payload=b"late"))
    err = status(await wait_for(st, lambda s: status(s).state == "error"))
    assert err.reason == "no answer from modem"  # after command_timeout_s (2 s)
    _req(rig, "floater", "ping", m.PingRequest(dst="agent1", timeout_s=5.0))
    await until(lambda: len(held) >= 2)
    dev.endpoint.set_receiver(dev.receive)
    for chunk in held:  # the modem wakes up: OK for the broadcast, BUSY for the ping
        dev.receive(chunk)
    assert m.decode(m.RangeEvent, (await wait_for(rng)).payload).timeout
    await wait_for(st, lambda s: status(s).state == "idle" and "broadcast" in status(s).reason)
    # At least the broadcast's OK came late; on a loaded host the held ping's answers may too
    # (the driver's command timeout is wall time). What matters is below: nothing mismatched.
    assert fl.errors.counts["late_answer"] >= 1
    _req(rig, "floater", "ping", m.PingRequest(dst="agent1", timeout_s=2.0))
    ev = m.decode(m.RangeEvent, (await wait_for(rng)).payload)
    assert ev.range_m == pytest.approx(50.0, abs=0.05)  # answers still matched
    assert "device_unexpected_answer" not in fl.errors.counts


async def test_s2c_late_sendend_is_not_the_next_transmissions(rig_factory) -> None:
    rig: Rig = await rig_factory()
    dev, fl = await rig.modem("floater")
    _, a1 = await rig.modem("agent1")
    st = rig.bus.subscribe(rig.keys.modem_status("floater"))
    rng = rig.bus.subscribe(rig.keys.modem_rx("floater", "range"))
    await _connected(rig, fl, a1)
    await until(lambda: fl._sendend)  # AT@ZX1 acknowledged
    ended = dev._tx_ended
    late: list[str] = []

    def hold_the_pings_sendend(kind: str) -> None:
        if kind == "ping" and not late:
            late.append(kind)
        else:
            ended(kind)

    dev._tx_ended = hold_the_pings_sendend  # type: ignore[method-assign]
    _req(rig, "floater", "ping", m.PingRequest(dst="agent1", timeout_s=2.0))
    assert not m.decode(m.RangeEvent, (await wait_for(rng)).payload).timeout
    _req(rig, "floater", "broadcast", m.BroadcastRequest(payload=b"one second on air"))
    busy = status(await wait_for(st, lambda s: status(s).reason == "tx broadcast"))
    ended(late.pop())  # the ping's SENDEND, late: it must not end the broadcast
    idle = status(await wait_for(st, lambda s: status(s).state == "idle"
                                 and status(s).t > busy.t))
    assert idle.reason == "tx broadcast done"
    assert idle.t - busy.t >= 0.9  # its own SENDEND, after its 1 s of airtime
