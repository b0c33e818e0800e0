"""The rig of the driver tests: a small world, its emulated devices on ptys, the real drivers.

Everything runs in the test's event loop on the scaled clock (10 simulated seconds per wall
second), with the in-process bus between the drivers and the test; the drivers open the ptys'
symlinks exactly as they would open ``/dev/ttyUSB0``.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from acoustic_channel_emulator.channel import get_profile
from acoustic_channel_emulator.devices import (
    DeviceHub,
    Esp32Device,
    GpsDevice,
    MicroModemModemDevice,
    PtyEndpoint,
    S2CModemDevice,
    TcpEndpoint,
)
from acoustic_channel_emulator.world import World
from agent.plant import PlantParams
from common import messages as m
from common.bus import InProcessBus, Sample, Subscription
from common.clock import ScaledClock
from common.drivers.gps import GpsSettings, SerialGps
from common.drivers.micromodem import MicroModemDriver
from common.drivers.modem import AddressBook, ModemSettings
from common.drivers.s2c import S2CDriver
from common.drivers.serial_link import Backoff
from common.drivers.vehicle import SerialVehicleLink, VehicleLinkSettings
from common.keys import Keys

SCALE = 10.0
FAST_BACKOFF = dict(initial_s=0.02, max_s=0.2, jitter=0.25)
ADDRESSES = {"floater": 1, "agent1": 2, "agent2": 3}


async def wait_for(sub: Subscription, pred: Callable[[Sample], bool] = lambda s: True,
                   timeout_s: float = 5.0) -> Sample:
    """The first sample on ``sub`` for which ``pred`` holds, within ``timeout_s`` wall seconds."""
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError(f"nothing matching on {sub.key_expr} within {timeout_s} s")
        s = await sub.get_timeout(left)
        if s is not None and pred(s):
            return s


async def until(cond: Callable[[], bool], timeout_s: float = 5.0) -> None:
    """Wait until ``cond()`` holds; polled on the loop (for device-side state), bounded."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        await asyncio.sleep(0.005)


def status(s: Sample) -> m.ModemStatus:
    return m.decode(m.ModemStatus, s.payload)


@dataclass
class Rig:
    tmp: Path
    clock: ScaledClock
    world: World
    hub: DeviceHub
    bus: InProcessBus = field(default_factory=InProcessBus)
    keys: Keys = field(default_factory=lambda: Keys("t"))
    tasks: list[asyncio.Task[Any]] = field(default_factory=list)
    services: list[Any] = field(default_factory=list)
    endpoints: list[Any] = field(default_factory=list)

    def start(self, service: Any) -> Any:
        self.services.append(service)
        self.tasks.append(asyncio.create_task(service.run()))
        return service

    async def endpoint(self, name: str, tcp: bool = False) -> PtyEndpoint | TcpEndpoint:
        ep: PtyEndpoint | TcpEndpoint = TcpEndpoint() if tcp else PtyEndpoint(self.tmp / name)
        await ep.start()
        self.endpoints.append(ep)
        return ep

    async def modem(self, node: str, kind: str = "s2c", *, tcp: bool = False,
                    doppler: bool = True, mode: str = "command") -> tuple[Any, Any]:
        """An emulated modem of ``node`` and the real driver on its port (``mode``: the S2C's
        command or data mode, on both sides)."""
        ep = await self.endpoint(f"{node}-modem", tcp)
        drv_cls = S2CDriver if kind == "s2c" else MicroModemDriver
        dev: Any
        if kind == "s2c":
            dev = S2CModemDevice(self.hub, node, ADDRESSES, ep, mode=mode)
        else:
            dev = MicroModemModemDevice(self.hub, node, ADDRESSES, ep)
        book = AddressBook(ADDRESSES, 255 if kind == "s2c" else 0)
        settings = ModemSettings(url=ep.url, baudrate=19200, book=book, doppler=doppler,
                                 airtime_s=self.hub.profile.data_airtime_s,
                                 reply_airtime_s=self.hub.profile.ping_airtime_s,
                                 data_mode=mode == "data", backoff=Backoff(**FAST_BACKOFF))
        drv = self.start(drv_cls(self.bus, self.clock, self.keys, node, settings))
        return dev, drv

    async def vehicle(self, node: str = "agent1", **kw: Any) -> tuple[Esp32Device,
                                                                       SerialVehicleLink]:
        ep = await self.endpoint(f"{node}-esp32")
        dev = Esp32Device(self.world, node, self.clock, ep)
        self.start(dev)
        drv = self.start(SerialVehicleLink(self.bus, self.clock, self.keys, node,
                                           VehicleLinkSettings(url=ep.url,
                                                               backoff=Backoff(**FAST_BACKOFF),
                                                               **kw)))
        return dev, drv

    async def gps(self, datum: tuple[float, float]) -> tuple[GpsDevice, SerialGps]:
        ep = await self.endpoint("floater-gps")
        dev = GpsDevice(self.world, self.clock, ep, datum, rate_hz=2.0)
        self.start(dev)
        drv = self.start(SerialGps(self.bus, self.clock, self.keys,
                                   GpsSettings(url=ep.url, datum=datum,
                                               backoff=Backoff(**FAST_BACKOFF))))
        return dev, drv

    async def close(self) -> None:
        for s in reversed(self.services):
            s.stop()
        self.hub.stop()
        done, pending = await asyncio.wait(self.tasks, timeout=5.0)
        for t in pending:
            t.cancel()
        for t in done:
            if not t.cancelled() and t.exception() is not None:
                raise t.exception()  # type: ignore[misc]
        for ep in self.endpoints:
            ep.close()


def make_world(floater_velocity: tuple[float, float] = (0.0, 0.0)) -> World:
    # agent1 50 m from the Floater, agent2 40 m; both still (no thrust, no current).
    x = np.array([30.0, -40.0])
    y = np.array([40.0, 0.0])
    psi = np.array([0.0, 0.0])
    return World(PlantParams(), ["agent1", "agent2"], x, y, psi,
                 floater_velocity=floater_velocity)


@pytest.fixture
async def rig_factory(tmp_path: Path) -> AsyncIterator[Callable[..., Any]]:
    rigs: list[Rig] = []

    async def make(*, floater_velocity: tuple[float, float] = (0.0, 0.0),
                   **profile: Any) -> Rig:
        clock = ScaledClock(epoch=time.time(), scale=SCALE)
        world = make_world(floater_velocity)
        prof = get_profile("pool", **{"range_noise_std_m": 0.0, "doppler_noise_std_mps": 0.0,
                                      **profile})
        hub = DeviceHub(clock, world, prof, np.random.default_rng(1))
        rig = Rig(tmp_path, clock, world, hub)
        rig.tasks.append(asyncio.create_task(hub.run()))
        rigs.append(rig)
        return rig

    yield make
    for r in rigs:
        with contextlib.suppress(Exception):
            await asyncio.wait_for(r.close(), 10.0)
