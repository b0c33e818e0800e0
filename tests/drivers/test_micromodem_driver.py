"""The Micro-Modem driver against the emulated Micro-Modem, in virtual time over an in-memory line.

The serial line is a :class:`MemoryLine`: the emulated modem's UART paces its sentences at 19200
baud (as a real one does) and the bytes reach the driver at once, on a virtual-time event loop,
so every figure below is exact and the verdicts do not depend on the machine's load.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from acoustic_channel_emulator.channel import get_profile
from acoustic_channel_emulator.devices import DeviceHub, MicroModemModemDevice
from acoustic_channel_emulator.world import World
from agent.plant import PlantParams
from common import acoustic
from common import messages as m
from common.bus import InProcessBus, Subscription
from common.clock import VirtualClock, VirtualTimeLoop, run_on
from common.drivers.micromodem import MicroModemDriver, pack_status, unpack_status
from common.drivers.modem import AddressBook, ModemSettings
from common.keys import Keys

ADDRESSES = {"floater": 1, "agent1": 2, "agent2": 3}


class MemoryLine:
    """Both ends of a serial line in one process: the device's endpoint and the driver's link."""

    def __init__(self) -> None:
        self._receiver: Callable[[bytes], None] = lambda _b: None
        self.driver: MicroModemDriver | None = None
        self.connected = True
        self.reopened = 0
        self._stopped = asyncio.Event()
        self.url = "memory://"

    # the device's end (an Endpoint)
    def set_receiver(self, fn: Callable[[bytes], None]) -> None:
        self._receiver = fn

    def write(self, data: bytes) -> bool:  # both ends write through here
        raise NotImplementedError

    def to_host(self, data: bytes) -> None:
        if self.driver is not None and self.connected:
            asyncio.get_running_loop().call_soon(self.driver._on_data, data)

    def to_device(self, data: bytes) -> bool:
        if not self.connected:
            return False
        asyncio.get_running_loop().call_soon(self._receiver, data)
        return True

    def unplug(self) -> None:
        self.connected = False

    def close(self) -> None:
        self.connected = False

    # the driver's end (a SerialLink)
    async def run(self) -> None:
        assert self.driver is not None
        self.driver._on_link_state("connected", "")
        self.driver._connected()
        await self._stopped.wait()

    def stop(self) -> None:
        self._stopped.set()

    def reopen(self) -> None:
        self.reopened += 1
        assert self.driver is not None
        self.driver._on_link_state("error", "port lost: reopened")
        self.driver._on_link_state("connected", "")
        self.driver._connected()


class _DeviceEnd:
    def __init__(self, line: MemoryLine) -> None:
        self.line = line

    def set_receiver(self, fn: Callable[[bytes], None]) -> None:
        self.line.set_receiver(fn)

    def write(self, data: bytes) -> None:
        self.line.to_host(data)

    def unplug(self) -> None:
        self.line.unplug()

    def close(self) -> None:
        self.line.close()


class _HostEnd:
    def __init__(self, line: MemoryLine) -> None:
        self.line = line

    def write(self, data: bytes) -> bool:
        return self.line.to_device(data)


class Bench:
    def __init__(self, loop: VirtualTimeLoop, **profile: Any) -> None:
        self.clock = VirtualClock(loop)
        x, y = np.array([30.0, -40.0]), np.array([40.0, 0.0])
        self.world = World(PlantParams(), ["agent1", "agent2"], x, y, np.zeros(2),
                           floater_velocity=(0.5, 0.0))
        self.profile = get_profile("pool", **{"range_noise_std_m": 0.0,
                                              "doppler_noise_std_mps": 0.0, **profile})
        self.hub = DeviceHub(self.clock, self.world, self.profile, np.random.default_rng(1))
        self.bus = InProcessBus()
        self.keys = Keys("t")
        self.tasks: list[asyncio.Task[Any]] = [asyncio.ensure_future(self.hub.run())]
        self.devices: dict[str, MicroModemModemDevice] = {}
        self.drivers: dict[str, MicroModemDriver] = {}
        self.lines: dict[str, MemoryLine] = {}

    def modem(self, node: str, *, book: dict[str, int] | None = None, rate: int = 1,
              revisions: bool = False) -> MicroModemDriver:
        line = MemoryLine()
        dev = MicroModemModemDevice(self.hub, node, ADDRESSES, _DeviceEnd(line))  # type: ignore[arg-type]
        settings = ModemSettings(url=line.url, baudrate=19200,
                                 book=AddressBook(book or ADDRESSES, 0),
                                 airtime_s=self.profile.data_airtime_s,
                                 reply_airtime_s=self.profile.ping_airtime_s)
        drv = MicroModemDriver(self.bus, self.clock, self.keys, node, settings)
        drv.rate = rate
        host = _HostEnd(line)
        drv.link = line  # type: ignore[assignment]
        drv.write = host.write  # type: ignore[method-assign]
        line.driver = drv
        self.devices[node], self.drivers[node], self.lines[node] = dev, drv, line
        self.tasks.append(asyncio.ensure_future(drv.run()))
        if revisions:
            self.tasks.append(asyncio.ensure_future(dev.run()))
        return drv

    def put(self, node: str, kind: str, msg: m.Message) -> None:
        self.bus.put(self.keys.modem_tx(node, kind), msg.encode())

    async def close(self) -> None:
        for d in self.drivers.values():
            d.stop()
        for dev in self.devices.values():
            dev.stop()
        self.hub.stop()
        await asyncio.gather(*self.tasks, return_exceptions=True)


async def _next(sub: Subscription, pred: Callable[[Any], bool] = lambda s: True,
                within_s: float = 30.0) -> Any:
    """The next sample matching ``pred`` within ``within_s`` simulated seconds."""
    async def get() -> Any:
        while True:
            s = await sub.get_timeout(None)
            if s is not None and pred(s):
                return s
    return await asyncio.wait_for(get(), within_s)


def _run(main: Callable[[VirtualTimeLoop], Any]) -> Any:
    loop = VirtualTimeLoop(start=0.0)
    return run_on(loop, main(loop))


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
            ev = m.decode(m.RangeEvent, (await _next(rng)).payload)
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

    _run(main)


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
        ev = m.decode(m.RangeEvent, (await _next(rng)).payload)
        got = acoustic.decode(ev.payload)
        assert isinstance(got, acoustic.StatusReply)
        assert (got.behaviour, got.state, got.cmd_seq) == (st.behaviour, st.state, 201)
        await b.close()

    _run(main)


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
        d1 = m.decode(m.BroadcastEvent, (await _next(subs["agent1"])).payload)
        d2 = m.decode(m.BroadcastEvent, (await _next(subs["agent2"])).payload)
        assert d1.payload == payload and d2.payload == payload
        # The Floater drifts north at 0.5 m/s: agent2 (due south) sees it leave at 0.5 m/s, agent1
        # (30 N, 40 E) come closer at 0.5 * 30 / 50 = 0.3 m/s; positive is separating on the bus.
        assert d2.doppler_mps == pytest.approx(0.5, abs=0.011)
        assert d1.doppler_mps == pytest.approx(-0.3, abs=0.011)
        await b.close()

    _run(main)


def test_a_modem_that_keeps_another_address_is_reported() -> None:
    async def main(loop: VirtualTimeLoop) -> None:
        b = Bench(loop)
        st = b.bus.subscribe(b.keys.modem_status("floater"))
        # The configuration gives the Floater agent2's address: the modem refuses SRC 3 and
        # still says it is 1.
        fl = b.modem("floater", book={"floater": 3, "agent1": 2, "agent2": 1})
        err = m.decode(m.ModemStatus, (await _next(
            st, lambda s: "mismatch" in m.decode(m.ModemStatus, s.payload).reason)).payload)
        assert err.state == "error" and not fl.address_confirmed
        assert fl.errors.counts["address_mismatch"] == 1
        await b.close()

    _run(main)


def test_a_silent_modem_is_reported_and_reopened() -> None:
    async def main(loop: VirtualTimeLoop) -> None:
        b = Bench(loop)
        fl = b.modem("floater", revisions=True)
        st = b.bus.subscribe(b.keys.modem_status("floater"))
        await asyncio.sleep(25.0)  # two $CAREV: the driver now expects them
        assert fl._rev_seen and b.lines["floater"].reopened == 0
        b.devices["floater"].stop()  # no more $CAREV, nothing else either
        err = m.decode(m.ModemStatus, (await _next(
            st, lambda s: "silent" in m.decode(m.ModemStatus, s.payload).reason, 60.0)).payload)
        assert err.state == "error" and b.lines["floater"].reopened == 1
        await b.close()

    _run(main)
