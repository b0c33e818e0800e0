"""The Micro-Modem driver (and the S2C driver's range dating) against the emulated modems, in
virtual time over an in-memory line.

The serial line is ``memory_rig.MemoryLine``: exact timing, whatever the machine's load.
"""

from __future__ import annotations

import asyncio
from typing import Any

import pytest
from memory_rig import Bench, next_sample, run_bench

from common import acoustic
from common import messages as m
from common.clock import VirtualTimeLoop
from common.drivers.micromodem import pack_status, unpack_status
from common.protocols import micromodem as mm


def test_range_is_dated_when_the_agent_answered_within_10_ms() -> None:
    async def main(loop: VirtualTimeLoop) -> None:
        b = Bench(loop)
        fl = b.modem("floater")
        b.modem("agent1")
        truth: list[float] = []
        dev_event = b.devices["floater"]._event

        def spy(o: Any) -> None:  # the medium's truth: the instant agent1 answered
            if o.kind == "range" and not o.message.timeout:
                truth.append(o.message.t)
            dev_event(o)

        b.devices["floater"]._event = spy  # type: ignore[method-assign]
        rng = b.bus.subscribe(b.keys.modem_rx("floater", "range"))
        await asyncio.sleep(1.0)
        assert fl.address_confirmed
        errors, naive = [], []
        for _ in range(5):
            b.put("floater", "ping", m.PingRequest(dst="agent1", timeout_s=2.0))
            ev = m.decode(m.RangeEvent, (await next_sample(rng)).payload)
            arrival = b.clock.now()
            assert not ev.timeout
            errors.append(ev.t - truth[-1])
            naive.append((arrival - ev.travel_time_s / 2) - truth[-1])  # the old dating
            await asyncio.sleep(2.0)
        assert len(truth) == 5
        assert max(abs(e) for e in errors) < 0.010
        # Without the answer's airtime (0.15 s) and the serial line, a range looked 0.15 s newer
        # than it was (and the status hold makes arrival later still).
        assert min(naive) > 0.15
        await b.close()

    run_bench(main)


def test_status_reply_rides_a_minipacket_into_the_range() -> None:
    async def main(loop: VirtualTimeLoop) -> None:
        b = Bench(loop)
        b.modem("floater")
        b.modem("agent1")
        rng = b.bus.subscribe(b.keys.modem_rx("floater", "range"))
        st = acoustic.StatusReply(behaviour=acoustic.BEHAVIOURS[2], state=acoustic.AGENT_STATES[1],
                                  cmd_seq=201, heading_rad=1.0, depth_m=2.0, flags=1)
        await asyncio.sleep(1.0)
        b.put("agent1", "reply", m.ReplyPayload(payload=acoustic.encode_status(st)))
        await asyncio.sleep(0.1)
        b.put("floater", "ping", m.PingRequest(dst="agent1", timeout_s=2.0))
        ev = m.decode(m.RangeEvent, (await next_sample(rng)).payload)
        got = acoustic.decode(ev.payload)
        assert isinstance(got, acoustic.StatusReply)
        assert (got.behaviour, got.state, got.cmd_seq) == (st.behaviour, st.state, 201)
        await b.close()

    run_bench(main)


def test_status_bits_round_trip() -> None:
    for beh in acoustic.BEHAVIOURS:
        for state in acoustic.AGENT_STATES:
            st = acoustic.StatusReply(behaviour=beh, state=state, cmd_seq=77, heading_rad=0.0,
                                      depth_m=0.0, flags=0)
            bits = pack_status(acoustic.encode_status(st))
            assert bits is not None and bits <= 0x1FFF
            back = acoustic.decode(unpack_status(bits))
            assert isinstance(back, acoustic.StatusReply)
            assert (back.behaviour, back.state, back.cmd_seq) == (beh, state, 77)


@pytest.mark.parametrize("rate", [1, 6])  # one 64-byte frame, or two frames of 32 bytes
def test_broadcast_frames_and_doppler_from_cacst(rate: int) -> None:
    async def main(loop: VirtualTimeLoop) -> None:
        b = Bench(loop)
        b.modem("floater", rate=rate)
        b.modem("agent1", rate=rate)
        b.modem("agent2", rate=rate)
        subs = {n: b.bus.subscribe(b.keys.modem_rx(n, "broadcast")) for n in ("agent1", "agent2")}
        await asyncio.sleep(1.0)
        payload = bytes(range(64))
        b.put("floater", "broadcast", m.BroadcastRequest(payload=payload))
        d1 = m.decode(m.BroadcastEvent, (await next_sample(subs["agent1"])).payload)
        d2 = m.decode(m.BroadcastEvent, (await next_sample(subs["agent2"])).payload)
        assert d1.payload == payload and d2.payload == payload
        # The Floater drifts north at 0.5 m/s: agent2 (due south) sees it leave at 0.5 m/s, agent1
        # (30 N, 40 E) come closer at 0.5 * 30 / 50 = 0.3 m/s; positive is separating on the bus.
        assert d2.doppler_mps == pytest.approx(0.5, abs=0.011)
        assert d1.doppler_mps == pytest.approx(-0.3, abs=0.011)
        await b.close()

    run_bench(main)


def test_a_modem_that_keeps_another_address_is_reported() -> None:
    async def main(loop: VirtualTimeLoop) -> None:
        b = Bench(loop)
        st = b.bus.subscribe(b.keys.modem_status("floater"))
        # The configuration gives the Floater agent2's address: the modem refuses SRC 3 and
        # still says it is 1.
        fl = b.modem("floater", book={"floater": 3, "agent1": 2, "agent2": 1})
        err = m.decode(m.ModemStatus, (await next_sample(
            st, lambda s: "mismatch" in m.decode(m.ModemStatus, s.payload).reason)).payload)
        assert err.state == "error" and not fl.address_confirmed
        assert fl.errors.counts["address_mismatch"] == 1
        await b.close()

    run_bench(main)


def test_a_silent_modem_is_reported_and_reopened() -> None:
    async def main(loop: VirtualTimeLoop) -> None:
        b = Bench(loop)
        fl = b.modem("floater", revisions=True)
        st = b.bus.subscribe(b.keys.modem_status("floater"))
        await asyncio.sleep(25.0)  # two $CAREV: the driver now expects them
        assert fl._rev_seen and b.lines["floater"].reopened == 0
        b.devices["floater"].stop()  # no more $CAREV, nothing else either
        err = m.decode(m.ModemStatus, (await next_sample(
            st, lambda s: "silent" in m.decode(m.ModemStatus, s.payload).reason, 60.0)).payload)
        assert err.state == "error" and b.lines["floater"].reopened == 1
        # Still silent after the port was reopened: said again, reopened again.
        await next_sample(st, lambda s: "silent" in m.decode(m.ModemStatus, s.payload).reason,
                          60.0)
        assert b.lines["floater"].reopened == 2
        await b.close()

    run_bench(main)


@pytest.mark.parametrize("status", [False, True])
def test_s2c_range_is_dated_when_the_agent_acknowledged_within_10_ms(status: bool) -> None:
    async def main(loop: VirtualTimeLoop) -> None:
        b = Bench(loop)
        b.modem("floater", kind="s2c")
        b.modem("agent1", kind="s2c")
        truth: list[float] = []
        dev_event = b.devices["floater"]._event

        def spy(o: Any) -> None:
            if o.kind == "range" and not o.message.timeout:
                truth.append(o.message.t)
            dev_event(o)

        b.devices["floater"]._event = spy  # type: ignore[method-assign]
        rng = b.bus.subscribe(b.keys.modem_rx("floater", "range"))
        await asyncio.sleep(1.0)
        if status:  # a RECVPBM goes ahead of DELIVEREDIM on the line
            st = acoustic.StatusReply(behaviour=acoustic.BEHAVIOURS[0],
                                      state=acoustic.AGENT_STATES[1], cmd_seq=3,
                                      heading_rad=0.0, depth_m=0.0, flags=0)
            b.put("agent1", "reply", m.ReplyPayload(payload=acoustic.encode_status(st)))
            await asyncio.sleep(0.2)
        errors = []
        for _ in range(3):
            b.put("floater", "ping", m.PingRequest(dst="agent1", timeout_s=2.0))
            ev = m.decode(m.RangeEvent, (await next_sample(rng)).payload)
            assert not ev.timeout and (ev.payload is not None) == status
            errors.append(ev.t - truth[-1])
            await asyncio.sleep(2.0)
        assert max(abs(e) for e in errors) < 0.010, errors
        await b.close()

    run_bench(main)


@pytest.mark.parametrize("kind", ["micromodem", "s2c"])
def test_a_reception_is_dated_when_the_packet_ended_within_10_ms(kind: str) -> None:
    # What the agents date their ranges by and read their heading at (agent/service.py).
    async def main(loop: VirtualTimeLoop) -> None:
        b = Bench(loop)
        b.modem("floater", kind=kind)
        b.modem("agent1", kind=kind)
        truth: list[float] = []
        dev_event = b.devices["agent1"]._event

        def spy(o: Any) -> None:  # the medium's truth: the end of the packet at agent1
            if o.kind == "broadcast":
                truth.append(o.message.t)
            dev_event(o)

        b.devices["agent1"]._event = spy  # type: ignore[method-assign]
        sub = b.bus.subscribe(b.keys.modem_rx("agent1", "broadcast"))
        await asyncio.sleep(1.0)
        errors = []
        for i in range(3):
            b.put("floater", "broadcast", m.BroadcastRequest(payload=bytes([i]) * 64))
            ev = m.decode(m.BroadcastEvent, (await next_sample(sub)).payload)
            errors.append(ev.t - truth[-1])
            await asyncio.sleep(2.0)
        assert max(abs(e) for e in errors) < 0.010, errors
        await b.close()

    run_bench(main)


def test_an_uplink_poll_brings_the_agents_whole_status() -> None:
    # A mini-packet holds 13 bits (command sequence, state, behaviour); an uplink poll brings the
    # whole 6-byte status reply, heading, depth and flags too.
    async def main(loop: VirtualTimeLoop) -> None:
        b = Bench(loop)
        fl = b.modem("floater")
        ag = b.modem("agent1")
        uni = b.bus.subscribe(b.keys.modem_rx("floater", "unicast"))
        await asyncio.sleep(1.0)
        assert fl.poll("agent1")  # nothing to send yet: the agent does not answer
        with pytest.raises(asyncio.TimeoutError):
            await next_sample(uni, within_s=8.0)
        assert ag.uplinks == {"answered": 0, "unanswered": 1}
        st = acoustic.StatusReply(behaviour="heb-milling", state="failsafe", cmd_seq=201,
                                  heading_rad=1.0, depth_m=2.3, flags=3)
        b.put("agent1", "reply", m.ReplyPayload(payload=acoustic.encode_status(st)))
        await asyncio.sleep(0.1)
        t0 = b.clock.now()
        fl.poll("agent1")
        ev = m.decode(m.UnicastEvent, (await next_sample(uni)).payload)
        assert ev.src == "agent1" and ev.payload == acoustic.encode_status(st)
        back = acoustic.decode(ev.payload)
        assert isinstance(back, acoustic.StatusReply)
        assert (back.depth_m, back.flags, back.cmd_seq) == (2.3, 3, 201)
        assert back.heading_rad == pytest.approx(1.0, abs=0.013)  # 360/256 degree units
        assert ag.uplinks["answered"] == 1
        # What a poll costs (pool profile: its cycle init, the agent's packet and the lines):
        # about 1.4 s, against 0.18 s for the status mini-packet (docs/drivers.md).
        assert 1.0 < b.clock.now() - t0 < 2.5
        await b.close()

    run_bench(main)


@pytest.mark.parametrize("nbytes", [17, 64])
def test_a_reception_reaches_the_host_as_late_as_the_channel_model_says(nbytes: int) -> None:
    # hsurf run of a Micro-Modem swarm delays each reception by rx_latency_s + rx_latency_per_
    # byte_s * n (hsurf.hil.modem_scenario): the same lag as the serial driver's, within 10 ms.
    from acoustic_channel_emulator.devices import MicroModemModemDevice

    fixed, per_byte = MicroModemModemDevice.rx_latency()

    async def main(loop: VirtualTimeLoop) -> None:
        b = Bench(loop)
        b.modem("floater")
        b.modem("agent1")
        sub = b.bus.subscribe(b.keys.modem_rx("agent1", "broadcast"))
        await asyncio.sleep(1.0)
        lags = []
        for i in range(3):
            b.put("floater", "broadcast", m.BroadcastRequest(payload=bytes([i]) * nbytes))
            ev = m.decode(m.BroadcastEvent, (await next_sample(sub)).payload)
            lags.append(b.clock.now() - ev.t)  # published at, less the packet's end
            await asyncio.sleep(2.0)
        assert max(abs(lag - (fixed + per_byte * nbytes)) for lag in lags) < 0.010, lags
        await b.close()

    run_bench(main)


@pytest.mark.parametrize("kind", ["micromodem", "s2c"])
def test_a_doppler_the_channel_drops_is_absent_not_zero(kind: str) -> None:
    """The channel drops the Doppler of every packet (``doppler_dropout_prob`` 1): the emulated
    modem says so (``nan``, docs/drivers.md) and ``rx/broadcast`` has no ``doppler_mps``; a
    0.0 would be taken by the agents' Doppler and fused range rates for a measured standstill."""
    async def main(loop: VirtualTimeLoop) -> None:
        b = Bench(loop, doppler=True, doppler_dropout_prob=1.0)
        b.modem("floater", kind=kind)
        b.modem("agent1", kind=kind)
        sub = b.bus.subscribe(b.keys.modem_rx("agent1", "broadcast"))
        await asyncio.sleep(1.0)
        b.put("floater", "broadcast", m.BroadcastRequest(payload=bytes(range(20))))
        ev = m.decode(m.BroadcastEvent, (await next_sample(sub)).payload)
        assert ev.payload == bytes(range(20))
        assert ev.doppler_mps is None
        assert not b.drivers["agent1"].errors.counts, b.drivers["agent1"].errors.counts
        await b.close()

    run_bench(main)


def test_the_emulated_modem_reads_host_lines_at_its_baud_rate() -> None:
    """A query written at t0 is read when its last byte has crossed the line at 19200 baud,
    and its answer reaches the host when its own last byte has: t0 + (in + out) x 10 / 19200."""
    async def main(loop: VirtualTimeLoop) -> None:
        b = Bench(loop)
        drv = b.modem("floater")
        await asyncio.sleep(1.0)  # set-up lines and their answers are over
        seen: list[tuple[float, bytes]] = []
        drv._on_data = lambda data: seen.append((b.clock.now(), data))
        query = mm.MicroModemParser().send(mm.ConfigQuery("SRC"))
        t0 = b.clock.now()
        b.lines["floater"].to_device(query)
        while not seen:
            await asyncio.sleep(0.001)
        t, answer = seen[0]
        assert answer.startswith(b"$CACFG,SRC,1")
        byte_s = 10.0 / 19200
        assert t - t0 == pytest.approx((len(query) + len(answer)) * byte_s, abs=1e-6)
        await b.close()

    run_bench(main)


def _transmissions(med: Any) -> list[tuple[float, str]]:
    """(start time, kind) of every packet ``med`` puts in the water from now on."""
    starts: list[tuple[float, str]] = []
    orig = med._transmit

    def spy(t: float, src: str, kind: str, *a: Any) -> None:
        starts.append((t, kind))
        orig(t, src, kind, *a)

    med._transmit = spy
    return starts


def _model_timing(nbytes: int) -> dict[str, float]:
    """The channel model of ``hsurf run`` of a Micro-Modem swarm (``hsurf.hil.modem_scenario``,
    pool profile): when a broadcast and a ping start after their requests, and, after a ping
    answer, when the status mini-packet starts and when the pinger's host has the range."""
    import numpy as np

    from acoustic_channel_emulator.channel import Medium, get_profile
    from common.config import load
    from hsurf.hil import modem_scenario

    cfg = modem_scenario(load(None, {"profile": "pool", "agents": 1}), "micromodem")
    prof = get_profile(cfg.profile, **{**cfg.channel, "range_noise_std_m": 0.0})
    where = {"floater": (0.0, 0.0), "agent1": (30.0, 40.0)}
    med = Medium(prof, list(where), np.random.default_rng(1), where.__getitem__,
                 lambda n: (0.0, 0.0))
    starts = _transmissions(med)
    got: list[tuple[float, Any]] = []

    def run(t: float, *req: Any, **kw: Any) -> None:
        got.extend((t, o) for o in med.request(t, *req, **kw))
        while (nt := med.next_time()) is not None:
            got.extend((nt, o) for o in med.advance(nt))

    run(1.0, "floater", "broadcast", payload=bytes(nbytes))
    run(5.0, "agent1", "reply", payload=b"\x01\x02\x03\x04\x05\x06")
    run(5.0, "floater", "ping", "agent1", timeout_s=2.0)
    (t_range, rng), = [(t, o.message) for t, o in got if o.kind == "range"]
    t_answer = rng.t
    status = t_answer + prof.ping_airtime_s + getattr(prof, "status_gap_s", 0.0)  # (before: none)
    return {"broadcast": starts[0][0] - 1.0, "ping": starts[1][0] - 5.0,
            "status_gap": status - (t_answer + prof.ping_airtime_s),
            "range_after_status": t_range - (status + prof.status_airtime_s)
            - rng.travel_time_s / 2}


@pytest.mark.parametrize("nbytes", [17, 64])
def test_packets_leave_as_late_as_the_channel_model_says(nbytes: int) -> None:
    """hsurf run of a Micro-Modem swarm (``hsurf.hil.modem_scenario``) starts a broadcast, a
    ping and the status mini-packet after a ping answer as late as the serial driver and the
    emulated modem do (the host's lines at 19200 baud first), and the pinger's host has the
    range as late, within 2 ms. Before, the model started each at once: a 64-byte broadcast
    0.115 s early, a HIL slot 0.2 s longer than hsurf run's (docs/benchmarks.md)."""
    async def main(loop: VirtualTimeLoop) -> None:
        b = Bench(loop)
        b.modem("floater")
        b.modem("agent1")
        med = b.hub.medium
        starts = _transmissions(med)
        bc = b.bus.subscribe(b.keys.modem_rx("agent1", "broadcast"))
        rng = b.bus.subscribe(b.keys.modem_rx("floater", "range"))
        await asyncio.sleep(1.0)
        t0 = b.clock.now()
        b.put("floater", "broadcast", m.BroadcastRequest(payload=bytes(nbytes)))
        await next_sample(bc)
        bcast = starts[-1][0] - t0
        st = acoustic.StatusReply(behaviour=acoustic.BEHAVIOURS[2], state=acoustic.AGENT_STATES[1],
                                  cmd_seq=7, heading_rad=1.0, depth_m=2.0, flags=1)
        b.put("agent1", "reply", m.ReplyPayload(payload=acoustic.encode_status(st)))
        await asyncio.sleep(1.5)
        starts.clear()
        t0 = b.clock.now()
        b.put("floater", "ping", m.PingRequest(dst="agent1", timeout_s=2.0))
        ev = m.decode(m.RangeEvent, (await next_sample(rng)).payload)
        t_range = b.clock.now()
        assert ev.payload  # the status came with it
        (t_ping, _), (t_ans, _), (t_status, kind) = starts
        assert kind == "unicast"  # the mini-packet
        air = b.profile.ping_airtime_s
        rig = {"broadcast": bcast, "ping": t_ping - t0, "status_gap": t_status - (t_ans + air),
               "range_after_status": t_range - (t_status + air) - ev.travel_time_s / 2}
        model = _model_timing(nbytes)
        assert all(abs(rig[k] - model[k]) < 0.002 for k in rig), (rig, model)
        await b.close()

    run_bench(main)
