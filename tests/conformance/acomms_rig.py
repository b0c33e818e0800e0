"""The rig of the conformance tests: emulated Micro-Modems driven by WHOI's ``acomms``, unmodified.

The emulator (a :class:`~acoustic_channel_emulator.devices.DeviceServer` on the scaled clock)
runs its asyncio loop on a thread of its own; acomms is a threaded, blocking library and runs in
the test's thread, exactly as a user's script would. Each node's modem is served on a pty or on
TCP. acomms 3.1.1 cannot speak TCP itself on Python 3 (both ``TcpConnection`` and
``TcpClientConnection`` mix ``str`` and ``bytes`` and never deliver a line), so over TCP it opens a
pty that a bridge joins to the device's TCP port, as Goby's documentation does with
``socat pty,raw,echo=0,link=... TCP:host:port``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from queue import Empty, Queue
from typing import Any

import numpy as np
from acomms.micromodem import Micromodem
from acomms.unifiedlog import UnifiedLog

from acoustic_channel_emulator.channel import get_profile
from acoustic_channel_emulator.devices import DeviceServer, PtyEndpoint
from acoustic_channel_emulator.world import World
from agent.plant import PlantParams
from common.bus import InProcessBus
from common.clock import ScaledClock
from common.drivers.micromodem import MicroModemDriver
from common.drivers.modem import AddressBook, ModemSettings
from common.keys import Keys

SCALE = 4.0
# acomms waits 2 s for a configuration answer by default: a loaded machine took longer.
WAIT_S = 30.0
ADDRESSES = {"floater": 1, "agent1": 2, "agent2": 3, "agent3": 4}
# agent1 50 m north of the Floater, agent2 40 m south, agent3 400 m east: beyond the pool
# profile's 300 m, out of range. The Floater drifts north at 0.5 m/s: it closes on agent1 and
# leaves agent2 at 0.5 m/s (the Doppler speeds), and the ranges change as it goes.
POSITIONS = {"agent1": (50.0, 0.0), "agent2": (-40.0, 0.0), "agent3": (0.0, 400.0)}
FLOATER_VELOCITY = (0.5, 0.0)


@dataclass
class AcommsRig:
    tmp: Path
    transport: str
    loop: asyncio.AbstractEventLoop
    server: DeviceServer
    modems: dict[str, Micromodem] = field(default_factory=dict)
    bridges: list[Any] = field(default_factory=list)
    log: UnifiedLog | None = None
    bus: InProcessBus | None = None
    drivers: dict[str, MicroModemDriver] = field(default_factory=dict)  # ours, not acomms

    def call(self, fn: Callable[[], Any]) -> Any:
        """Run ``fn`` on the emulator's loop and return its result."""
        async def run() -> Any:
            return fn()
        return asyncio.run_coroutine_threadsafe(run(), self.loop).result(10)

    def now(self) -> float:
        """The emulator's simulated time now."""
        return float(self.call(self.server.clock.now))

    def true_range(self, node: str) -> float:
        """The true distance from the Floater to ``node`` now (the World's ground truth)."""
        def measure() -> float:
            w = self.server.world
            w.advance_to(max(w.t, self.server.clock.now()))
            (x0, y0), (x1, y1) = w.position("floater"), w.position(node)
            return math.hypot(x1 - x0, y1 - y0)
        return float(self.call(measure))

    def closing_mps(self, node: str) -> float:
        """How fast the Floater and ``node`` come closer now (the Micro-Modem's Doppler speed,
        positive when closing), from the World's truth: the Floater drifts and passes agent1
        after about 100 simulated s, which a loaded machine's slow tests reach."""
        def measure() -> float:
            w = self.server.world
            w.advance_to(max(w.t, self.server.clock.now()))
            (x0, y0), (x1, y1) = w.position("floater"), w.position(node)
            d = math.hypot(x1 - x0, y1 - y0)
            return (FLOATER_VELOCITY[0] * (x1 - x0) + FLOATER_VELOCITY[1] * (y1 - y0)) / d
        return float(self.call(measure))

    def device(self, node: str) -> Any:
        return self.server.devices[(node, "micromodem")]

    def messages(self, node: str) -> Queue[Any]:
        """Every NMEA message acomms parses for ``node`` from now on (acomms' own queue API)."""
        q: Queue[Any] = Queue()
        self.modems[node].attach_incoming_msg_queue(q)
        return q


def set_config(mod: Micromodem, name: str, value: int) -> dict[str, str] | None:
    """``mod.set_config(name, value)`` without acomms' race: acomms writes ``$CCCFG`` and only
    then attaches the queue it waits on, so an answer read in between is lost (seen on a
    loaded machine: a rig's set-up got None). For set-up; the tests judge acomms' own calls."""
    q: Queue[Any] = Queue()
    mod.attach_incoming_msg_queue(q)
    try:
        mod.write_nmea({"type": "CCCFG", "params": [name, str(value)]})
        msg = next_of(q, lambda m: m["type"] == "CACFG" and m["params"][0] == name, WAIT_S)
        return {msg["params"][0], msg["params"][1]}  # the set acomms' set_config returns
    finally:
        mod.detach_incoming_msg_queue(q)


def next_of(q: Queue[Any], pred: Callable[[Any], bool], timeout_s: float = 10.0) -> Any:
    """The first item of ``q`` for which ``pred`` holds, within ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        try:
            item = q.get(timeout=left)
        except Empty:
            break
        if pred(item):
            return item
    raise AssertionError(f"nothing matching within {timeout_s} s")


def nmea(kind: str) -> Callable[[Any], bool]:
    return lambda msg: msg["type"] == kind


async def _bridge(pty: PtyEndpoint, url: str) -> asyncio.StreamWriter:
    host, port = url.removeprefix("socket://").rsplit(":", 1)
    reader, writer = await asyncio.open_connection(host, int(port))
    pty.set_receiver(writer.write)

    async def pump() -> None:
        while data := await reader.read(4096):
            pty.write(data)

    asyncio.get_running_loop().create_task(pump())
    return writer


@contextlib.contextmanager
def acomms_rig(tmp: Path, transport: str, *, respond_to_uplinks: bool = True,
               ours: tuple[str, ...] = (), **profile: Any) -> Iterator[AcommsRig]:
    """The rig; the nodes in ``ours`` are driven by our :class:`MicroModemDriver` (on the
    emulator's loop, on the same bus) instead of acomms."""
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, name="emulator", daemon=True)
    thread.start()
    agents = list(POSITIONS)
    world = World(PlantParams(), agents, np.array([POSITIONS[a][0] for a in agents]),
                  np.array([POSITIONS[a][1] for a in agents]), np.zeros(len(agents)),
                  floater_velocity=FLOATER_VELOCITY)
    prof = get_profile("pool", **{"range_noise_std_m": 0.0, "doppler_noise_std_mps": 0.0,
                                  **profile})
    devices = []
    for n in ADDRESSES:
        devices.append({"node": n, "kind": "micromodem",
                        **({"path": str(tmp / f"{n}-modem")} if transport == "pty"
                           else {"tcp": "127.0.0.1:0"})})
    spec = {"addresses": ADDRESSES, "devices": devices}
    clock = ScaledClock(epoch=time.time(), scale=SCALE)

    bus = InProcessBus()

    async def start() -> tuple[DeviceServer, list[Any]]:
        srv = DeviceServer(bus, clock, Keys("t"), world, prof, np.random.default_rng(1), spec)
        await srv.start()
        asyncio.get_running_loop().create_task(srv.run())
        bridges: list[Any] = []
        if transport == "tcp":
            for n, ep in zip(ADDRESSES, srv.endpoints, strict=True):
                pty = PtyEndpoint(tmp / f"{n}-modem")
                await pty.start()
                bridges.append((pty, await _bridge(pty, ep.url)))
        return srv, bridges

    srv, bridges = asyncio.run_coroutine_threadsafe(start(), loop).result(10)
    name = f"acomms_{transport}_{id(srv)}"
    log = UnifiedLog(log_path=str(tmp / "acomms_logs"), rootname=name)
    rig = AcommsRig(tmp, transport, loop, srv, bridges=bridges, log=log, bus=bus)
    try:
        for n in ours:
            settings = ModemSettings(url=str(tmp / f"{n}-modem"), baudrate=19200,
                                     book=AddressBook(ADDRESSES, 0),
                                     airtime_s=prof.data_airtime_s,
                                     reply_airtime_s=prof.ping_airtime_s)
            drv = MicroModemDriver(bus, clock, Keys("t"), n, settings)
            rig.drivers[n] = drv
            loop.call_soon_threadsafe(lambda d=drv: loop.create_task(d.run()))
        for n in ADDRESSES:
            if n in ours:
                continue
            mod = Micromodem(name=n, unified_log=log, respond_to_uplinks=respond_to_uplinks)
            mod.connect_serial(str(tmp / f"{n}-modem"), 19200)
            rig.modems[n] = mod
        yield rig
    finally:
        for mod in rig.modems.values():
            with contextlib.suppress(Exception):
                mod.disconnect()
        for drv in rig.drivers.values():
            loop.call_soon_threadsafe(drv.stop)

        async def stop() -> None:
            srv.stop()
            for pty, writer in bridges:
                writer.close()
                pty.close()
            await asyncio.sleep(0.05)

        with contextlib.suppress(Exception):
            asyncio.run_coroutine_threadsafe(stop(), loop).result(10)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(10)
        loop.close()
        root = logging.getLogger(name)
        for h in list(root.handlers):
            h.close()
            root.removeHandler(h)
