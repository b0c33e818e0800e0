"""An in-memory serial line between emulated modems and the real drivers, in virtual time.

The emulated modem's UART paces its lines at 19200 baud (as a real one does) and the bytes reach
the driver at once, on a virtual-time event loop, so every figure is exact and does not depend
on the machine's load. Used by ``test_micromodem_driver.py`` and
``benchmarks/bench_status_reply.py``.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

import numpy as np

from acoustic_channel_emulator.channel import get_profile
from acoustic_channel_emulator.devices import DeviceHub, MicroModemModemDevice, S2CModemDevice
from acoustic_channel_emulator.world import World
from agent.plant import PlantParams
from common import messages as m
from common.bus import InProcessBus, Subscription
from common.clock import VirtualClock, VirtualTimeLoop, run_on
from common.drivers.micromodem import MicroModemDriver
from common.drivers.modem import AddressBook, ModemSettings
from common.drivers.s2c import S2CDriver
from common.keys import Keys

ADDRESSES = {"floater": 1, "agent1": 2, "agent2": 3}


class MemoryLine:
    """Both ends of a serial line in one process: the device's endpoint and the driver's link."""

    def __init__(self) -> None:
        self._receiver: Callable[[bytes], None] = lambda _b: None
        self.driver: Any = None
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
        self.devices: dict[str, Any] = {}
        self.drivers: dict[str, Any] = {}
        self.lines: dict[str, MemoryLine] = {}

    def modem(self, node: str, *, book: dict[str, int] | None = None, rate: int = 1,
              revisions: bool = False, kind: str = "micromodem") -> Any:
        line = MemoryLine()
        end: Any = _DeviceEnd(line)
        dev: Any
        if kind == "s2c":
            dev = S2CModemDevice(self.hub, node, ADDRESSES, end)
        else:
            dev = MicroModemModemDevice(self.hub, node, ADDRESSES, end)
        settings = ModemSettings(url=line.url, baudrate=19200,
                                 book=AddressBook(book or ADDRESSES, 255 if kind == "s2c" else 0),
                                 airtime_s=self.profile.data_airtime_s,
                                 reply_airtime_s=self.profile.ping_airtime_s)
        drv: Any
        if kind == "s2c":
            drv = S2CDriver(self.bus, self.clock, self.keys, node, settings)
        else:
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
            if hasattr(dev, "stop"):
                dev.stop()
        self.hub.stop()
        await asyncio.gather(*self.tasks, return_exceptions=True)


async def next_sample(sub: Subscription, pred: Callable[[Any], bool] = lambda s: True,
                within_s: float = 30.0) -> Any:
    """The next sample matching ``pred`` within ``within_s`` simulated seconds."""
    async def get() -> Any:
        while True:
            s = await sub.get_timeout(None)
            if s is not None and pred(s):
                return s
    return await asyncio.wait_for(get(), within_s)


def run_bench(main: Callable[[VirtualTimeLoop], Any]) -> Any:
    loop = VirtualTimeLoop(start=0.0)
    return run_on(loop, main(loop))


