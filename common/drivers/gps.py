"""The Floater's GPS: its position as x north / y east metres around a datum, on
``telemetry/floater/gps`` (:meth:`common.keys.Keys.floater_gps`, message
:class:`common.messages.GpsFix`), for the scheduler and the operators.

Kinds: ``serial`` (:class:`SerialGps`: NMEA 0183 ``RMC`` / ``GGA`` from a receiver, parsed by
:class:`~common.protocols.nmea_gps.GpsParser`, mapped to the local tangent plane at the datum),
``sim`` (:class:`SimGps`: the World's Floater position, in the emulator's process) and ``none``.

:class:`SerialGps` publishes one ``GpsFix`` per receiver epoch (the RMC and GGA of one second
give one fix, with the latest RMC's speed and course and the latest GGA's hdop and satellites)
and only valid fixes; without a configured datum the first valid fix becomes it
(and says so in the log). Bad sentences are counted (``errors``) and skipped.
"""

from __future__ import annotations

import asyncio
import logging
import math
from dataclasses import dataclass, field
from typing import Any

from common import messages as m
from common.bus import Bus
from common.clock import Clock
from common.drivers.serial_link import Backoff, SerialLink
from common.keys import Keys
from common.protocols import nmea_gps
from common.service import ErrorLog, Stopper

log = logging.getLogger("hsurf.drivers.gps")


@dataclass(frozen=True)
class GpsSettings:
    url: str
    baudrate: int = 9600
    datum: tuple[float, float] | None = None  # (lat, lon) degrees; None: the first valid fix
    backoff: Backoff = field(default_factory=Backoff)


class SerialGps:
    kind = "serial"

    def __init__(self, bus: Bus, clock: Clock, keys: Keys, settings: GpsSettings) -> None:
        self.bus, self.clock, self.keys = bus, clock, keys
        self.settings = settings
        self.node = "floater"
        self.errors = ErrorLog("gps")
        self.stopper = Stopper()
        self.plane = None if settings.datum is None else nmea_gps.LocalTangentPlane(
            *settings.datum)
        self.parser = nmea_gps.GpsParser(plane=self.plane)
        self.link = SerialLink(settings.url, settings.baudrate, on_data=self._on_data,
                               on_state=self._on_state, backoff=settings.backoff, name="gps")
        self._key = keys.floater_gps()
        self._last_tod: float | None = None
        self._speed: float | None = None
        self._course: float | None = None
        self._hdop: float | None = None
        self._sats: int | None = None
        self.fixes = 0
        self.invalid = 0
        self.last: m.GpsFix | None = None

    def _on_state(self, state: str, reason: str) -> None:
        if state != "connected":
            self.errors.counts["link_lost" if reason.startswith("port lost") else
                               "reconnecting"] += 1

    def _on_data(self, data: bytes) -> None:
        self.parser.receive_data(data)
        for ev in self.parser.events():
            if isinstance(ev, nmea_gps.GpsFix):
                self._fix(ev)
            elif isinstance(ev, nmea_gps.ErrorEvent):
                self.errors.record(f"device_{ev.kind}", self.settings.url,
                                   f"{ev.detail} {ev.line[:60]!r}")

    def _fix(self, fix: nmea_gps.GpsFix) -> None:
        if not fix.valid or fix.lat is None or fix.lon is None:
            self.invalid += 1
            return
        # RMC carries speed and course, GGA the quality: a fix has the latest of each.
        if fix.sentence == "RMC":
            self._speed, self._course = fix.speed_mps, fix.course_rad
        else:
            self._hdop, self._sats = fix.hdop, fix.sats
        if fix.time_of_day_s is not None and fix.time_of_day_s == self._last_tod:
            return  # the other sentence of the same epoch
        self._last_tod = fix.time_of_day_s
        if self.plane is None:
            self.plane = nmea_gps.LocalTangentPlane(fix.lat, fix.lon)
            self.parser.plane = self.plane
            log.warning("gps: no datum configured; the first fix (%.7f, %.7f) is the datum",
                        fix.lat, fix.lon)
        x, y = self.plane.to_xy(fix.lat, fix.lon)
        msg = m.GpsFix(t=self.clock.now(), x=x, y=y, lat=fix.lat, lon=fix.lon, t_fix=fix.t_utc,
                       speed_mps=self._speed, course_rad=self._course, hdop=self._hdop,
                       sats=self._sats, source="serial")
        self.last = msg
        self.fixes += 1
        self.bus.put(self._key, msg.encode())

    async def run(self) -> None:
        link = asyncio.create_task(self.link.run(), name="gps-link")
        try:
            await self.stopper.event.wait()
        finally:
            self.link.stop()
            try:
                await asyncio.wait_for(link, 5.0)
            except (TimeoutError, asyncio.CancelledError):
                link.cancel()

    def stop(self) -> None:
        self.link.stop()
        self.stopper.stop()


class SimGps:
    """The World's Floater position as GPS fixes (``source: sim``), at ``rate_hz``."""

    kind = "sim"

    def __init__(self, bus: Bus, clock: Clock, keys: Keys, world: Any, *,
                 datum: tuple[float, float] = (43.7, 10.4), rate_hz: float = 1.0) -> None:
        self.bus, self.clock, self.keys, self.world = bus, clock, keys, world
        self.plane = nmea_gps.LocalTangentPlane(*datum)
        self.period_s = 1.0 / rate_hz
        self.stopper = Stopper()
        self._key = keys.floater_gps()
        self.fixes = 0

    def fix(self) -> m.GpsFix:
        now = self.clock.now()
        self.world.advance_to(now)
        x, y = self.world.floater_position()
        vx, vy = self.world.floater_ground_velocity()
        lat, lon = self.plane.to_latlon(x, y)
        return m.GpsFix(t=now, x=float(x), y=float(y), lat=lat, lon=lon,
                        speed_mps=math.hypot(vx, vy), course_rad=math.atan2(vy, vx) % (2 * math.pi),
                        source="sim")

    async def run(self) -> None:
        k = math.ceil(max(0.0, self.clock.now()) / self.period_s - 1e-9)
        while not self.stopper.stopped:
            try:
                await asyncio.wait_for(self.stopper.event.wait(),
                                       self.clock.loop_seconds(k * self.period_s -
                                                               self.clock.now()))
                return
            except TimeoutError:
                pass
            self.bus.put(self._key, self.fix().encode())
            self.fixes += 1
            k += 1

    def stop(self) -> None:
        self.stopper.stop()
