"""The vehicle link: an agent's ``vehicle/<node>/cmd`` and ``vehicle/<node>/state`` on one side,
its low-level controller on the other.

A :class:`VehicleLink` is a service for ONE agent. Kinds:

* ``sim``: the emulator's simulated vehicles
  (:class:`acoustic_channel_emulator.service.VehicleSimService`, every agent's plant in the one
  World beside the channel model; see ``docs/architecture.md`` for why), nothing runs on the agent;
* ``serial``: :class:`SerialVehicleLink`, the ESP32 over a UART with the protocol of
  ``docs/esp32-protocol.md`` (:class:`~common.protocols.esp32.HostCodec`).

:class:`SerialVehicleLink` does what section 8 of the protocol asks of the host:

* every ``VehicleCommand`` becomes a COMMAND frame; a HEARTBEAT goes out whenever
  ``heartbeat_s`` (0.2 s) pass without one, so the ESP32's own failsafe (``timeout_ms``) only
  fires when the host or the wire is gone;
* the bus-level watchdog: no ``vehicle/<node>/cmd`` for ``cmd_timeout_s`` (3 s) -> COMMAND with
  ``surge_n`` 0 and ``depth_m`` 0 (stop and surface), the link kept alive;
* at every (re)connection, and after a BOOT of the ESP32, the first frame is that zero-thrust
  COMMAND (a link that came back never resumes an old setpoint on its own: the next command from
  the controller does), then a CONFIG (``timeout_ms``, ``telemetry_period_ms`` from
  ``state_rate_hz``) until its ACK (0.2 s, 3 attempts); a BOOT of another protocol version is
  refused and reported, and nothing is driven;
* TELEMETRY -> ``VehicleState {t: host receive time, heading_rad, depth_m, thrust_n = left +
  right, battery_v (absent if NaN), faults}``, at most ``state_rate_hz``; a frame with no heading
  or depth (IMU or depth sensor fault) is counted, not published;
* on stop, a zero-thrust COMMAND is the last frame before the port closes; when the link is lost
  the ESP32's failsafe stops the thrusters ``timeout_ms`` later (``COMMAND_TIMEOUT``).
"""

from __future__ import annotations

import asyncio
import logging
import math
from dataclasses import dataclass, field
from typing import Protocol

from common import messages as m
from common.bus import Bus, BusClosed
from common.clock import Clock
from common.drivers.serial_link import Backoff, SerialLink
from common.keys import Keys, check_node
from common.protocols import esp32
from common.service import ErrorLog, Stopper

log = logging.getLogger("hsurf.drivers.vehicle")


class VehicleLink(Protocol):
    node: str

    async def run(self) -> None: ...

    def stop(self) -> None: ...


@dataclass(frozen=True)
class VehicleLinkSettings:
    url: str
    baudrate: int = 115200
    timeout_ms: int = esp32.DEFAULT_TIMEOUT_MS  # the ESP32's failsafe
    heartbeat_s: float = 0.2
    state_rate_hz: float = 5.0
    cmd_timeout_s: float = 3.0  # bus-level watchdog
    config_timeout_s: float = 0.2
    config_attempts: int = 3
    backoff: Backoff = field(default_factory=Backoff)


class SerialVehicleLink:
    kind = "serial"

    def __init__(self, bus: Bus, clock: Clock, keys: Keys, node: str,
                 settings: VehicleLinkSettings) -> None:
        self.bus, self.clock, self.keys = bus, clock, keys
        self.node = check_node(node)
        self.settings = settings
        self.errors = ErrorLog(f"vehicle:{node}")
        self.stopper = Stopper()
        self.link = SerialLink(settings.url, settings.baudrate, on_data=self._on_data,
                               on_state=self._on_state, on_connect=self._on_connect,
                               backoff=settings.backoff, name=f"vehicle link {node}")
        self._k_cmd = keys.vehicle_cmd(node)
        self._k_state = keys.vehicle_state(node)
        self.codec = esp32.HostCodec()
        self.last_cmd: m.VehicleCommand | None = None
        self._last_cmd_t: float | None = None  # simulated time of the last bus command
        self._last_sent: float = -math.inf
        self._watchdog_tripped = False
        self._last_pub = -math.inf
        self._config_seq: int | None = None
        self._config_task: asyncio.Task[None] | None = None
        self.refused_version: int | None = None
        self.boot: esp32.Boot | None = None
        self.last_telemetry: esp32.Telemetry | None = None
        self.acked_config: esp32.Ack | None = None
        self.counts = {"commands": 0, "heartbeats": 0, "watchdog": 0, "states": 0,
                       "telemetry": 0, "nacks": 0, "zero_thrust": 0}

    # -- frames out -----------------------------------------------------------------------------
    def _write(self, msg: esp32.HostMessage) -> bool:
        if self.refused_version is not None and isinstance(msg, esp32.Command):
            return False
        data = self.codec.send(msg)
        ok = self.link.write(data)
        if ok:
            self._last_sent = self.clock.now()
        return ok

    def _heading(self) -> float:
        if self.last_cmd is not None:
            return self.last_cmd.heading_rad
        tel = self.last_telemetry
        if tel is not None and math.isfinite(tel.heading_rad):
            return tel.heading_rad
        return 0.0

    def zero_thrust(self) -> bool:
        """COMMAND surge 0, depth 0 (stop and surface), holding the heading."""
        self.counts["zero_thrust"] += 1
        return self._write(esp32.Command(0.0, self._heading() % (2 * math.pi), 0.0))

    def _command(self, cmd: m.VehicleCommand) -> None:
        self.last_cmd = cmd
        self._last_cmd_t = self.clock.now()
        self._watchdog_tripped = False
        if not self.link.connected:
            self.errors.counts["command_while_disconnected"] += 1
            return
        try:
            if self._write(esp32.Command(cmd.surge_n, cmd.heading_rad % (2 * math.pi),
                                         max(0.0, cmd.depth_m))):
                self.counts["commands"] += 1
        except esp32.LocalProtocolError as e:
            self.errors.record("bad_command", self._k_cmd, e)

    def _configure(self) -> None:
        if self._config_task is not None:
            self._config_task.cancel()
        self._config_task = asyncio.ensure_future(self._config())

    async def _config(self) -> None:
        s = self.settings
        period = max(esp32.TELEMETRY_PERIOD_MS_RANGE[0], round(1000.0 / s.state_rate_hz))
        cfg = esp32.Config(timeout_ms=s.timeout_ms, telemetry_period_ms=int(period))
        for _ in range(s.config_attempts):
            self._config_seq = self.codec.next_seq
            if not self._write(cfg):
                return
            await asyncio.sleep(self.clock.loop_seconds(s.config_timeout_s))
            if self._config_seq is None:
                return  # acknowledged
        self.errors.record("config_not_acknowledged", self.settings.url,
                           f"{s.config_attempts} attempts")

    # -- link events ----------------------------------------------------------------------------
    def _on_connect(self) -> None:
        self.codec = esp32.HostCodec()
        self.zero_thrust()
        self._configure()

    def _on_state(self, state: str, reason: str) -> None:
        if state != "connected":
            self.errors.counts["link_lost" if reason.startswith("port lost") else
                               "reconnecting"] += 1

    def _on_data(self, data: bytes) -> None:
        self.codec.receive_data(data)
        for ev in self.codec.events():
            self._frame(ev)

    def _frame(self, ev: esp32.DeviceMessage | esp32.ErrorEvent) -> None:
        if isinstance(ev, esp32.Telemetry):
            self.last_telemetry = ev
            self.counts["telemetry"] += 1
            self._publish(ev)
        elif isinstance(ev, esp32.Ack):
            if ev.ref_seq == self._config_seq:
                self._config_seq = None
                self.acked_config = ev
        elif isinstance(ev, esp32.Nack):
            self.counts["nacks"] += 1
            self.errors.record("nack", self.settings.url, ev)
        elif isinstance(ev, esp32.Boot):
            self.boot = ev
            if ev.protocol_version != esp32.PROTOCOL_VERSION:
                self.refused_version = ev.protocol_version
                self.errors.record("protocol_version", self.settings.url,
                                   f"ESP32 speaks version {ev.protocol_version}, we "
                                   f"{esp32.PROTOCOL_VERSION}: not driving it")
                return
            self.refused_version = None
            self.zero_thrust()
            self._configure()
        elif isinstance(ev, esp32.ErrorEvent):
            self.errors.record(f"device_{ev.kind}", self.settings.url, ev.detail)

    def _publish(self, tel: esp32.Telemetry) -> None:
        now = self.clock.now()
        if now - self._last_pub < 1.0 / self.settings.state_rate_hz - 1e-6:
            return
        if not (math.isfinite(tel.heading_rad) and math.isfinite(tel.depth_m)):
            self.errors.counts["telemetry_without_heading_or_depth"] += 1
            return
        thrust = tel.surge_thrust_n
        st = m.VehicleState(t=now, heading_rad=tel.heading_rad % (2 * math.pi),
                            depth_m=tel.depth_m, thrust_n=thrust if math.isfinite(thrust) else 0.0,
                            battery_v=tel.battery_v if math.isfinite(tel.battery_v) else None,
                            faults=tel.faults)
        self._last_pub = now
        self.counts["states"] += 1
        self.bus.put(self._k_state, st.encode())

    # -- the service ----------------------------------------------------------------------------
    def _tick(self) -> None:
        now = self.clock.now()
        if not self.link.connected:
            return
        if (not self._watchdog_tripped and self._last_cmd_t is not None
                and now - self._last_cmd_t > self.settings.cmd_timeout_s):
            self._watchdog_tripped = True
            self.counts["watchdog"] += 1
            log.warning("%s: no vehicle command for %.1f s: zero thrust", self.node,
                        now - self._last_cmd_t)
            self.zero_thrust()
        elif (now - self._last_sent >= self.settings.heartbeat_s - 1e-6
              and self._write(esp32.Heartbeat())):
            self.counts["heartbeats"] += 1

    async def run(self) -> None:
        sub = self.stopper.track(self.bus.subscribe(self._k_cmd, maxsize=100))
        link = asyncio.create_task(self.link.run(), name=f"vehicle-link-{self.node}")
        try:
            while True:
                # Wake for the next heartbeat due, or the watchdog, whichever comes first.
                due = self._last_sent + self.settings.heartbeat_s
                if self._last_cmd_t is not None and not self._watchdog_tripped:
                    due = min(due, self._last_cmd_t + self.settings.cmd_timeout_s + 1e-3)
                wait = min(self.settings.heartbeat_s, max(0.0, due - self.clock.now()))
                try:
                    sample = await sub.get_timeout(self.clock.loop_seconds(wait) or 1e-4)
                except BusClosed:
                    return
                if sample is not None and sample.key != self._k_cmd:
                    # A wildcard or foreign key: never drives the thrusters.
                    self.errors.record("bad_key", sample.key,
                                       self.keys.refusal(sample.key, (self._k_cmd,)))
                elif sample is not None:
                    try:
                        cmd = m.decode(m.VehicleCommand, sample.payload, self._k_cmd)
                    except m.MessageError as e:
                        self.errors.record("bad_command", self._k_cmd, e)
                        continue
                    self._command(cmd)
                self._tick()
        finally:
            sub.close()
            # Thrust to zero first, then the port.
            if self.link.connected:
                self.zero_thrust()
                await self.link.drain()
            if self._config_task is not None:
                self._config_task.cancel()
            self.link.stop()
            try:
                await asyncio.wait_for(link, 5.0)
            except (TimeoutError, asyncio.CancelledError):
                link.cancel()

    def stop(self) -> None:
        self.stopper.stop()


__all__ = ["SerialVehicleLink", "VehicleLink", "VehicleLinkSettings"]
