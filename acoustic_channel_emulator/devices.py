"""Emulated devices on real serial ports: simulated modems, ESP32s and a GPS that speak the real
protocols, for the driver tests and for hardware-in-the-loop simulation (``hsurf sim --hil``).

Each device serves one simulated node on a serial endpoint: a pty (:class:`PtyEndpoint`: the
driver opens a stable symlink, ``/dev/pts/N`` behind it can be replaced to emulate an unplugged
and re-plugged adapter) or a TCP port (:class:`TcpEndpoint`, ``socket://HOST:PORT`` for drivers
in containers). The devices use the device halves of the sans-I/O codecs of
:mod:`common.protocols`, so the serial drivers are tested against the same protocol from the
other side:

* :class:`S2CModemDevice` (``S2CDevice``) and :class:`MicroModemModemDevice`
  (``MicroModemDevice``): a node's modem, backed by :class:`DeviceHub`, the channel model
  (:class:`~acoustic_channel_emulator.channel.Medium`) over the shared
  :class:`~acoustic_channel_emulator.world.World` with every channel effect (propagation, airtime,
  half duplex, collisions, loss, quantised and noisy ranging, Doppler). Requests that the medium
  refuses come back as the modem's own refusals (S2C ``BUSY`` / ``ERROR``, Micro-Modem
  ``$CAERR``); the S2C device sends ``SENDEND`` notifications after ``AT@ZX1``, the Micro-Modem
  device ``$CATXF`` when a transmission ends.
* :class:`Esp32Device` (``DeviceCodec``): the low-level controller of ``docs/esp32-protocol.md``
  in front of the world's vehicle plant: BOOT, TELEMETRY at its period, CONFIG / ACK / NACK, and
  the failsafe (thrust to zero and ``COMMAND_TIMEOUT`` after ``timeout_ms`` without a valid
  COMMAND or HEARTBEAT).
* :class:`GpsDevice`: NMEA 0183 ``RMC`` and ``GGA`` of the world's Floater position.

:class:`DeviceServer` runs a whole swarm's devices from a JSON spec (:func:`device_spec`) and
publishes the ground truth (``sim/truth/<node>``) on the bus, as the simulated vehicles do.
"""

from __future__ import annotations

import abc
import asyncio
import contextlib
import dataclasses
import json
import logging
import math
import os
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from acoustic_channel_emulator.channel import ChannelProfile, Medium, Output
from acoustic_channel_emulator.world import World
from common import messages as m
from common.bus import Bus
from common.clock import Clock
from common.keys import FLOATER, Keys
from common.protocols import esp32, s2c
from common.protocols import micromodem as mm
from common.protocols.nmea import encode_sentence
from common.protocols.nmea_gps import KNOT_MPS, LocalTangentPlane
from common.service import ErrorLog

log = logging.getLogger("hsurf.devices")

_EPS = 1e-9


# -- endpoints: the device's end of a serial line ------------------------------------------------


class PtyEndpoint:
    """A pty whose slave is reachable at ``path`` (a symlink), the device holding the master.

    The device also keeps the slave open, so that the master never sees a hang-up while no
    driver has the port open; pyserial flushes stale input when it opens the port.
    :meth:`unplug` closes the master (the driver's reads fail: the port is gone), :meth:`replug`
    opens a new pty and re-points ``path`` at it.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._receiver: Callable[[bytes], None] = lambda _b: None
        self._master: int | None = None
        self._slave: int | None = None
        self._pending = bytearray()
        self._reading = False
        self.dropped = 0

    @property
    def url(self) -> str:
        return str(self.path)

    def set_receiver(self, fn: Callable[[bytes], None]) -> None:
        self._receiver = fn

    def open(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        target = os.ttyname(slave)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".new")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        os.symlink(target, tmp)
        os.replace(tmp, self.path)  # atomic re-point
        self._reading = False
        with contextlib.suppress(RuntimeError):  # no loop yet: start() registers the reader
            asyncio.get_running_loop().add_reader(master, self._readable)
            self._reading = True

    async def start(self) -> None:
        """Open the pty if not yet open, and read it from the running loop."""
        if self._master is None:
            self.open()
        elif not self._reading:
            asyncio.get_running_loop().add_reader(self._master, self._readable)
            self._reading = True

    def _readable(self) -> None:
        if self._master is None:
            return
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:
            return
        except OSError:
            return
        if data:
            self._receiver(data)

    def write(self, data: bytes) -> None:
        if self._master is None:
            self.dropped += len(data)
            return
        buf = self._pending + data if self._pending else data
        try:
            n = os.write(self._master, buf)
        except BlockingIOError:
            n = 0
        except OSError:
            self.dropped += len(buf)
            self._pending.clear()
            return
        rest = buf[n:]
        # Nobody reads the port: keep at most a little, as a UART would overrun.
        if len(rest) > 8192:
            self.dropped += len(rest) - 8192
            rest = rest[-8192:]
        self._pending = bytearray(rest)

    def unplug(self) -> None:
        if self._master is not None:
            if self._reading:
                with contextlib.suppress(Exception):
                    asyncio.get_running_loop().remove_reader(self._master)
            self._reading = False
            for fd in (self._master, self._slave):
                with contextlib.suppress(OSError):
                    os.close(fd)  # type: ignore[arg-type]
        self._master = self._slave = None
        self._pending.clear()
        # The device node goes with the device (as /dev/ttyUSB0 does): a link left pointing at
        # the closed /dev/pts/N opened whatever pty another process got that number for
        # (a driver test on a busy machine "reconnected" to a stranger's pty).
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    def replug(self) -> None:
        self.unplug()
        self.open()

    def close(self) -> None:
        self.unplug()


class TcpEndpoint:
    """A TCP port standing in for a serial line (``socket://HOST:PORT``), one client at a time."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0) -> None:
        self.host, self.port = host, port
        self._receiver: Callable[[bytes], None] = lambda _b: None
        self._server: asyncio.AbstractServer | None = None
        self._writer: asyncio.StreamWriter | None = None
        self.dropped = 0

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"socket://{host}:{self.port}"

    def set_receiver(self, fn: Callable[[bytes], None]) -> None:
        self._receiver = fn

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._client, self.host, self.port)
        self.port = self._server.sockets[0].getsockname()[1]

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self._writer is not None:
            self._writer.close()  # the newest client wins, as a re-opened port would
        self._writer = writer
        try:
            while data := await reader.read(4096):
                self._receiver(data)
        except (ConnectionError, OSError):
            pass
        finally:
            if self._writer is writer:
                self._writer = None
            writer.close()

    def write(self, data: bytes) -> None:
        if self._writer is None or self._writer.is_closing():
            self.dropped += len(data)
            return
        self._writer.write(data)

    def unplug(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def close(self) -> None:
        self.unplug()
        if self._server is not None:
            self._server.close()


Endpoint = PtyEndpoint | TcpEndpoint


# -- the medium behind every emulated modem ------------------------------------------------------


class DeviceHub:
    """The channel model over the world, serving device objects instead of bus keys.

    The same model as :class:`~acoustic_channel_emulator.service.EmulatorService`: a device's
    :meth:`request` returns the medium's immediate answer (``status busy`` or ``error``) so that
    the device can answer its command at once; every later output goes to the handler the node's
    device :meth:`attach` ed, at the time the medium gives.
    """

    def __init__(self, clock: Clock, world: World, profile: ChannelProfile,
                 rng: np.random.Generator) -> None:
        self.clock, self.world, self.profile = clock, world, profile
        # Micro-Modem packets hold up to 8 frames of 256 bytes. The emulated modems read their
        # hosts' lines, decode and print what they receive themselves, and their hosts send
        # the status after a ping answer: none of the channel model's latencies of those.
        water = dataclasses.replace(profile, rx_latency_s=0.0, rx_latency_per_byte_s=0.0,
                                    tx_latency_s=0.0, tx_latency_per_byte_s=0.0,
                                    ping_latency_s=0.0, status_gap_s=0.0,
                                    status_rx_latency_s=0.0)
        self.medium = Medium(water, world.nodes, rng, world.position, world.velocity,
                             max_payload_bytes=mm.MAX_FRAME_BYTES * 8)
        self._handlers: dict[str, Callable[[Output], None]] = {}
        self.modems: dict[str, _ModemDevice] = {}
        # How an emulated modem framed what it sent (Micro-Modem rate, frames, kind), keyed by
        # (sender, payload): the water carries bytes, the receiving modem needs the framing.
        self.packet_meta: _Bounded = _Bounded(256)
        self._wake: asyncio.Event | None = None
        self._stopped = False
        self.requests = 0
        self.ping_data: dict[str, bytes] = {}

    def attach(self, node: str, handler: Callable[[Output], None]) -> None:
        if node not in self.world.nodes:
            raise ValueError(f"node {node!r} is not in the simulation {self.world.nodes}")
        self._handlers[node] = handler

    def _dispatch(self, outputs: list[Output]) -> None:
        for o in outputs:
            h = self._handlers.get(o.node)
            if h is not None:
                h(o)

    def _now(self) -> float:
        now = max(self.clock.now(), self.medium.now)
        self.world.advance_to(now)
        return now

    def request(self, node: str, kind: str, dst: str | None = None, payload: bytes = b"",
                timeout_s: float | None = None, airtime_s: float | None = None) -> list[Output]:
        now = self._now()
        self._dispatch(self.medium.advance(now))
        self.requests += 1
        out = self.medium.request(now, node, kind, dst=dst, payload=payload, timeout_s=timeout_s,
                                  airtime_s=airtime_s)
        if self._wake is not None:
            self._wake.set()
        return out

    async def run(self) -> None:
        self._wake = asyncio.Event()
        while not self._stopped:
            nt = self.medium.next_time()
            timeout = None if nt is None else self.clock.loop_seconds(nt - self.clock.now())
            self._wake.clear()
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._wake.wait(), timeout)
            nt = self.medium.next_time()
            if nt is not None and self.clock.now() >= nt - _EPS:
                t = max(self.clock.now(), nt, self.medium.now)
                self.world.advance_to(t)
                self._dispatch(self.medium.advance(t))

    def stop(self) -> None:
        self._stopped = True
        if self._wake is not None:
            self._wake.set()

    def abandon_ping(self, node: str) -> None:
        """``node``'s modem stops waiting for the answer to its pending ping."""
        now = self._now()
        self._dispatch(self.medium.abandon_ping(now, node))

    def later(self, dt_s: float, fn: Callable[[], None]) -> asyncio.TimerHandle:
        """Call ``fn`` after ``dt_s`` simulated seconds."""
        return asyncio.get_running_loop().call_later(self.clock.loop_seconds(dt_s), fn)


class _Bounded(dict[Any, Any]):
    """A dict that forgets its oldest entries beyond ``size``."""

    def __init__(self, size: int) -> None:
        super().__init__()
        self.size = size

    def __setitem__(self, key: Any, value: Any) -> None:
        self.pop(key, None)
        super().__setitem__(key, value)
        while len(self) > self.size:
            del self[next(iter(self))]


def _hhmmss() -> str:
    return time.strftime("%H%M%S", time.gmtime())


class _ModemDevice(abc.ABC):
    """Shared by the emulated modems: one node, its endpoint, its address book."""

    def __init__(self, hub: DeviceHub, node: str, addresses: dict[str, int],
                 endpoint: Endpoint, *, ping_timeout_s: float | None = None) -> None:
        self.hub, self.node, self.endpoint = hub, node, endpoint
        self.addresses = dict(addresses)
        self.nodes = {a: n for n, a in self.addresses.items()}
        self.address = self.addresses[node]
        self.ping_timeout_s = ping_timeout_s
        self.errors = ErrorLog(f"device:{node}")
        self._tx_kinds: deque[str] = deque()  # accepted transmissions, oldest first
        self._answering = 0
        endpoint.set_receiver(self.receive)
        hub.attach(node, self._output)
        hub.modems[node] = self

    def inject(self, data: bytes) -> None:
        """Raw bytes to the host (tests: garbled lines)."""
        self.endpoint.write(data)

    @abc.abstractmethod
    def receive(self, data: bytes) -> None:
        """Implemented by each subclass."""

    def _output(self, o: Output) -> None:
        if o.kind == "status":
            st = o.message
            assert isinstance(st, m.ModemStatus)
            if st.state == "busy" and st.reason == "answering ping":
                self._answering += 1
            elif st.state == "idle":
                if self._answering:
                    self._answering -= 1
                elif self._tx_kinds:
                    self._tx_ended(self._tx_kinds.popleft())
            return
        self._event(o)

    def _tx_ended(self, kind: str) -> None:  # noqa: B027  (optional hook, default: nothing)
        """A transmission of this modem ended (devices that report it override this)."""

    @abc.abstractmethod
    def _event(self, o: Output) -> None:
        """Implemented by each subclass."""


class S2CModemDevice(_ModemDevice):
    """An EvoLogics S2C, in command mode or data mode, for one simulated node.

    In data mode (``mode="data"``, the S2C's default) every line it sends is framed
    ``+++AT<command>:<len>:<body>`` and a host line without the escape ``+++`` would be raw
    data for the acoustic link (not emulated: counted, ignored). In command mode it answers a
    command given behind the escape in frames too, as a modem would. ``AT*SENDPBM`` loads a
    piggy-back message that rides the next acknowledgement of a ping (the medium's ``reply``)
    and comes out at the pinger as ``RECVPBM`` just before its ``DELIVEREDIM``. Lines go out at
    ``baudrate`` (19200 on a serial line; none over TCP, port 9200 on a real S2C).
    """

    def __init__(self, *a: Any, mode: str = "command", baudrate: int | None = 19200,
                 **kw: Any) -> None:
        super().__init__(*a, **kw)
        if mode not in ("command", "data"):
            raise ValueError(f"S2C mode {mode!r}: allowed command, data")
        self.data_mode = mode == "data"
        self.codec = s2c.S2CDevice()
        if isinstance(self.endpoint, TcpEndpoint):
            baudrate = None
        self.uart = _Uart(self.endpoint, self.hub.clock, baudrate)
        self.uart_in = _UartIn(self.hub.clock, baudrate, self._receive)
        self.extended = False
        self.last_us = 0
        self._ping_dest: int | None = None
        self.raw_data = 0

    def _send(self, ev: s2c.Event, answers: str | None = None) -> None:
        """``ev`` to the host; ``answers``: the command it answers (None: a notification)."""
        line = self.codec.send(ev)
        framed = self.data_mode or (answers is not None and self.codec.escaped)
        if framed:
            line = s2c.frame(line, s2c.FRAME_NAME.get(answers, answers) if answers else "")
        self.uart.write(line)

    def receive(self, data: bytes) -> None:
        self.uart_in.feed(data)

    def _receive(self, data: bytes) -> None:
        self.codec.receive_data(data)
        for ev in self.codec.events():
            if self.data_mode and not self.codec.escaped:
                self.raw_data += 1  # data mode: bytes without the escape go to the water
                self.errors.record("raw_data_not_emulated", self.node, ev)
                continue
            self._command(ev)

    def _command(self, ev: s2c.DeviceEvent) -> None:
        if isinstance(ev, s2c.SendIm):
            self._sendim(ev)
        elif isinstance(ev, s2c.SendPbm):
            if ev.dest not in self.nodes or self.nodes[ev.dest] == self.node:
                self._send(s2c.Error("WRONG ADDRESS"), "SENDPBM")
                return
            self.hub.request(self.node, "reply", payload=ev.data)
            self._send(s2c.Ok(), "SENDPBM")
        elif isinstance(ev, s2c.QueryPropagationTime):
            self._send(s2c.PropagationTime(self.last_us), "?T")
        elif isinstance(ev, s2c.QueryAddress):
            self._send(s2c.Address(self.address), "?AL")
        elif isinstance(ev, s2c.SetAddress):
            if ev.address != self.address:
                self.errors.record("address_mismatch", self.node, ev.address)
            self._send(s2c.Ok(), "!AL")
        elif isinstance(ev, s2c.UnknownLine):
            if ev.line == b"AT@ZX1":
                self.extended = True
                self._send(s2c.Ok(), "@ZX")
            else:
                self._send(s2c.Error("UNKNOWN COMMAND"), ev.line[2:12].decode("ascii", "replace"))
        elif isinstance(ev, s2c.ErrorEvent):
            self.errors.record(f"host_{ev.kind}", self.node, ev.detail)
            self._send(s2c.Error("WRONG FORMAT"), "")

    def _sendim(self, ev: s2c.SendIm) -> None:
        if ev.dest == s2c.BROADCAST:
            kind, dst = "broadcast", None
        else:
            dst = self.nodes.get(ev.dest)
            if dst is None or dst == self.node:
                self._send(s2c.Error("WRONG ADDRESS"), "SENDIM")
                return
            kind = "ping" if ev.ack else "unicast"
        if kind == "ping":
            self.hub.ping_data[self.node] = ev.data
            out = self.hub.request(self.node, "ping", dst, timeout_s=self.ping_timeout_s)
        else:
            out = self.hub.request(self.node, kind, dst, ev.data)
        st = next((o.message for o in out if o.node == self.node and o.kind == "status"), None)
        if isinstance(st, m.ModemStatus) and st.state == "error":
            reason = st.reason.split(":", 1)[-1].strip()
            self._send(s2c.Busy(reason) if st.reason.startswith("busy") else s2c.Error(reason),
                       "SENDIM")
            return
        if kind == "ping":
            self._ping_dest = ev.dest
        self._tx_kinds.append(kind)
        self._send(s2c.Ok(), "SENDIM")

    def _tx_ended(self, kind: str) -> None:
        if self.extended:
            airtime = (self.hub.profile.ping_airtime_s if kind == "ping"
                       else self.hub.profile.data_airtime_s)
            # SENDEND,addr,type,usec,dur (evins' sendend_extract)
            self._send(s2c.UnknownLine(b"SENDEND,%d,im,%d,0" % (self.address,
                                                                 int(airtime * 1e6))))

    def _event(self, o: Output) -> None:
        msg = o.message
        if o.kind == "range":
            assert isinstance(msg, m.RangeEvent)
            dest = self.addresses.get(msg.peer, self._ping_dest or 0)
            if msg.timeout:
                self._send(s2c.FailedIm(dest))
            else:
                assert msg.travel_time_s is not None
                self.last_us = round(msg.travel_time_s / 2 * 1e6)
                if msg.payload and 1 <= len(msg.payload) <= s2c.MAX_IM_BYTES:
                    # The acknowledgement carried the peer's piggy-back message.
                    dur = int(self.hub.profile.ping_airtime_s * 1e6)
                    self._send(s2c.RecvPbm(dest, self.address, dur, -50, 200, 0.0,
                                           msg.payload))
                self._send(s2c.DeliveredIm(dest))
        elif o.kind == "ping":
            assert isinstance(msg, m.PingEvent)
            data = self.hub.ping_data.get(msg.src, b"R") or b"R"
            self._recvim(msg.src, self.address, True, data, 0.0)
        elif o.kind in ("unicast", "broadcast"):
            assert isinstance(msg, m.UnicastEvent | m.BroadcastEvent)
            dst = self.address if o.kind == "unicast" else s2c.BROADCAST
            # A Doppler the channel dropped is "nan" (none measured), not a standstill; with the
            # channel's Doppler off the modem's reading is 0.0 (the driver ignores it then).
            v = msg.doppler_mps
            if v is None:
                v = math.nan if self.hub.profile.doppler else 0.0
            self._recvim(msg.src, dst, False, msg.payload, v)

    def _recvim(self, src: str, dst: int, ack: bool, data: bytes, velocity: float) -> None:
        if not 1 <= len(data) <= s2c.MAX_IM_BYTES or src not in self.addresses:
            return
        dur = int(self.hub.profile.data_airtime(len(data)) * 1e6)
        self._send(s2c.RecvIm(self.addresses[src], dst, ack, dur, -50, 200, velocity, data))


class _Uart:
    """The modem's serial output at its baud rate: each write reaches the host when its last
    byte would have left a UART (10 bits a byte, one write after the other), so the host sees
    the serial latency a real modem has (a 40-byte sentence takes 21 ms at 19200 baud)."""

    def __init__(self, endpoint: Endpoint, clock: Clock, baudrate: int | None) -> None:
        self.endpoint, self.clock, self.baudrate = endpoint, clock, baudrate
        self._busy_until = -math.inf

    def write(self, data: bytes) -> None:
        if not self.baudrate:
            self.endpoint.write(data)
            return
        now = self.clock.now()
        end = max(now, self._busy_until) + len(data) * 10.0 / self.baudrate
        self._busy_until = end
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # no loop (a unit test building a device): write at once
            self.endpoint.write(data)
            return
        loop.call_later(self.clock.loop_seconds(end - now), self.endpoint.write, data)


class _UartIn:
    """The modem's serial input at its baud rate: host bytes reach the modem when their last
    byte would have arrived (10 bits a byte, one chunk after the other), as over a real UART: a
    ``$CCMPC`` is read 7 ms after the host wrote it at 19200 baud, a 64-byte ``$CCTXD`` frame
    (hex) 78 ms after. Without it the host's commands took no time on the line."""

    def __init__(self, clock: Clock, baudrate: int | None,
                 deliver: Callable[[bytes], None]) -> None:
        self.clock, self.baudrate, self.deliver = clock, baudrate, deliver
        self._busy_until = -math.inf

    def feed(self, data: bytes) -> None:
        if not self.baudrate or not data:
            self.deliver(data)
            return
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # no loop (a unit test feeding a device by hand): at once
            self.deliver(data)
            return
        now = self.clock.now()
        end = max(now, self._busy_until) + len(data) * 10.0 / self.baudrate
        self._busy_until = end
        loop.call_later(self.clock.loop_seconds(end - now), self.deliver, data)


@dataclass
class _Downlink:
    """A cycle this modem transmits: its frames are collected one CADRQ at a time."""

    cycle: mm.CycleInit
    frames: list[bytes] = field(default_factory=list)
    acks: list[bool] = field(default_factory=list)  # CCTXD's ACK flag of each frame
    timer: asyncio.TimerHandle | None = None


class MicroModemModemDevice(_ModemDevice):
    """A WHOI Micro-Modem (NMEA interface, legacy packets), for one simulated node.

    What it does, from the Micro-Modem Software Interface Guide as WHOI's own host library
    (``acomms``) and Goby's ``MMDriver`` use it (``tests/conformance`` drives it with acomms):

    * ``$CCCFQ`` / ``$CCCFG``: the configuration parameters in :attr:`DEFAULTS` (``SRC`` is
      the modem's address; setting it re-addresses the modem), answered by ``$CACFG``;
      ``ALL``/``TOP`` list them all; ``$CCALQ`` -> ``$CAALQ``. Unknown parameters and
      sentences get ``$CAERR``.
    * ``$CCMPC``: ``$CAMPC`` echo, ``$CATXP``/``$CATXF`` around the ping, then
      ``$CAMPR,<replier>,<us>,<one-way s>`` and ``$CACST``; the pinged modem says ``$CAMPA``.
    * ``$CCCYC`` with ADR1 = us: ``$CACYC`` echo, ``$CADRQ`` for every frame of the rate
      (:data:`~common.protocols.micromodem.RATES`; rate 0 first sends its cycle-init
      mini-packet), each answered by ``$CCTXD`` (``$CATXD`` echo), then ``$CATXP,<bytes>`` and
      ``$CATXF,<bytes>``; no ``$CCTXD`` within ``DTO`` s -> ``$CAERR,...,DATA_TIMEOUT,<frame>``.
      ACK=1: the receiver acknowledges and the sender reports ``$CAACK`` per frame.
    * ``$CCCYC`` with ADR2 = us and ADR1 another modem: an uplink request (a cycle-init
      mini-packet); ADR1's modem then asks its host for the data (``$CACYC``, ``$CADRQ``) and
      sends it to us.
    * ``$CCMUC``: a 13-bit mini-packet, ``$CAMUC`` echo, ``$CAMUA`` at the receiver.
    * Every reception: ``$CARXP`` (``RXP,1``), ``$CACYC`` with the true rate, frames and ack,
      ``$CARXD`` per frame, ``$CACST`` (``CST,1``) with the Doppler speed, SNR, data quality
      factor and bad frames.
    * ``$CAREV,...,AUV,<version>`` every :attr:`REV_PERIOD_S` s while ``REV,1``.

    Timing is the channel profile's: data packets take its data airtime (whatever the rate),
    pings, mini-packets, cycle inits and acknowledgements its ping airtime. What the model does
    not know, it makes up plainly: SNR falls 20 dB a decade of range from 30 dB at 10 m, the
    data quality factor follows the SNR, a delivered packet has no bad frames.
    """

    VERSION = "0.93.0.52"
    REV_PERIOD_S = 10.0  # "the classic CAREV period" (acomms messageparams.Casst)
    MINI_BYTES = 2  # a mini-packet, ping or cycle init on air: 13 bits
    DECODE_S = 0.2  # from CARXP (the packet's end) to the decoded frames: the driver's rx_decode_s
    DEFAULTS: ClassVar[dict[str, str]] = {
        "SRC": "0", "CST": "1", "REV": "1", "RXP": "1", "XST": "0", "DTO": "5", "TAT": "50",
        "ASD": "0", "PCM": "0", "AGC": "1", "BR1": "3", "CTO": "10", "MOD": "0", "NRV": "0",
        "DOP": "1", "POW": "-100",
    }

    @classmethod
    def rx_latency(cls, baudrate: int = 19200) -> tuple[float, float]:
        """From a one-frame packet's end in the water to its last line at the host, as this
        emulated modem gives it: ``(fixed s, s per payload byte)``: the decode time, then
        ``$CACYC``, ``$CARXD`` (two hex digits a byte) and ``$CACST`` at ``baudrate``, 10 bits a
        byte (the channel model's ``rx_latency_s`` / ``rx_latency_per_byte_s`` for
        ``hsurf run`` of a Micro-Modem swarm, ``hsurf.hil.modem_scenario``)."""
        dev = mm.MicroModemDevice()
        stats = mm.CycleStats(mode=mm.RX_GOOD, toa="20260101120000.000000", rate=1, src=1,
                              dest=0, packet_type=mm.PACKET_PSK, nframes=1, bad_frames=0,
                              snr_in_db=20.0, snr_out_db=18.0, mse_db=-15.0, dqf=180,
                              doppler_mps=-0.1, snr_rss=160)
        lines = (dev.send(mm.CycleInit(1, 0, 1, False, 1))
                 + dev.send(mm.ReceivedData(1, 0, False, 1, b"\x00")) + dev.send(stats))
        byte_s = 10.0 / baudrate
        return cls.DECODE_S + (len(lines) - 2) * byte_s, 2 * byte_s

    @classmethod
    def tx_latency(cls, baudrate: int = 19200) -> tuple[float, float, float]:
        """From a host's request to its packet's start in the water, as this emulated modem
        and a host that answers at once give it: ``(fixed s, s per payload byte, ping s)``.
        A one-frame packet: the host's ``$CCCYC``, the modem's ``$CACYC`` and ``$CADRQ``, the
        host's ``$CCTXD`` (two hex digits a byte); a ping: the host's ``$CCMPC``; at
        ``baudrate``, 10 bits a byte (the channel model's ``tx_latency_s``,
        ``tx_latency_per_byte_s`` and ``ping_latency_s``, ``hsurf.hil.modem_scenario``)."""
        host, dev = mm.MicroModemParser(), mm.MicroModemDevice()
        cyc = mm.CycleInit(1, 0, 1, False, 1)
        one = host.send(mm.TxData(1, 0, False, b"\x00"))
        lines = (host.send(cyc) + dev.send(cyc)
                 + dev.send(mm.DataRequest(_hhmmss(), 1, 0, False, mm.RATES[1][0], 1)))
        byte_s = 10.0 / baudrate
        return ((len(lines) + len(one) - 2) * byte_s, 2 * byte_s,
                len(host.send(mm.Ping(1, 2))) * byte_s)

    @classmethod
    def status_lines(cls, baudrate: int = 19200) -> tuple[float, float]:
        """A status mini-packet after a ping answer: ``(s on the pinged modem's line before
        it is sent, s on the pinger's after it arrived)``: the modem's ``$CAMPA`` and its host's
        ``$CCMUC``; then ``$CARXP`` and ``$CAMUA`` at the pinger, at ``baudrate``."""
        host, dev = mm.MicroModemParser(), mm.MicroModemDevice()
        mini = mm.MiniPacket(2, 1, 0x1FFF)
        byte_s = 10.0 / baudrate
        before = len(dev.send(mm.PingReceived(1, 2))) + len(host.send(mini))
        after = len(dev.send(mm.RxStarted(mm.PACKET_FSK_MINI))) + len(dev.send(mini))
        return before * byte_s, after * byte_s

    def __init__(self, *a: Any, baudrate: int | None = 19200, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.codec = mm.MicroModemDevice()
        # Over TCP too: a Micro-Modem is reached through a serial-to-Ethernet bridge, its UART
        # behind it still runs at the baud rate.
        self.uart = _Uart(self.endpoint, self.hub.clock, baudrate)
        self.uart_in = _UartIn(self.hub.clock, baudrate, self._receive)
        self.config = dict(self.DEFAULTS, SRC=str(self.address),
                           TAT=str(round(self.hub.profile.turnaround_s * 1000)))
        self._downlink: _Downlink | None = None
        self._ping_dest: int | None = None
        self._stopped = asyncio.Event()

    # -- output ---------------------------------------------------------------------------
    def _send(self, ev: mm.Event) -> None:
        self.uart.write(self.codec.send(ev))

    def _err(self, module: str, reason: str, num: int = 1) -> None:
        self._send(mm.ModemError(_hhmmss(), module, f"{num},{reason}"))

    def _on(self, name: str) -> bool:
        return self.config.get(name, "0") not in ("0", "")

    def reboot(self) -> None:
        """The modem restarts: everything in flight is forgotten, ``$CAREV ... INIT``."""
        self._abort_downlink()
        self.codec = mm.MicroModemDevice()
        self._send(mm.Revision(_hhmmss(), "INIT", self.VERSION))

    async def run(self) -> None:
        """The periodic ``$CAREV`` (while ``REV`` is on)."""
        while not self._stopped.is_set():
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._stopped.wait(),
                                       self.hub.clock.loop_seconds(self.REV_PERIOD_S))
            if not self._stopped.is_set() and self._on("REV"):
                self._send(mm.Revision(_hhmmss(), "AUV", self.VERSION))

    def stop(self) -> None:
        self._stopped.set()

    # -- host commands ----------------------------------------------------------------------
    def receive(self, data: bytes) -> None:
        self.uart_in.feed(data)

    def _receive(self, data: bytes) -> None:
        self.codec.receive_data(data)
        for ev in self.codec.events():
            self._command(ev)

    def _status_of(self, out: list[Output]) -> m.ModemStatus | None:
        st = next((o.message for o in out if o.node == self.node and o.kind == "status"), None)
        return st if isinstance(st, m.ModemStatus) else None

    def _refused(self, module: str, out: list[Output]) -> bool:
        st = self._status_of(out)
        if st is not None and st.state == "error":
            self._err(module, st.reason)
            return True
        return False

    def _command(self, ev: mm.DeviceEvent) -> None:
        if isinstance(ev, mm.ConfigQuery):
            self._config_query(ev.name)
        elif isinstance(ev, mm.ConfigSet):
            self._config_set(ev.name, ev.value)
        elif isinstance(ev, mm.ApiQuery):
            self._send(mm.ApiLevel("uMMemulated", 11))
        elif isinstance(ev, mm.Ping):
            self._ping(ev)
        elif isinstance(ev, mm.CycleInit):
            self._cycle(ev)
        elif isinstance(ev, mm.TxData):
            self._txd(ev)
        elif isinstance(ev, mm.MiniPacket):
            self._mini(ev)
        elif isinstance(ev, mm.UnknownSentence):
            self._err("NMEA", f"unknown sentence {ev.address}", 3)
        elif isinstance(ev, mm.ErrorEvent):
            self.errors.record(f"host_{ev.kind}", self.node, ev.detail)
            self._err("NMEA", f"bad sentence: {ev.kind}", 2)

    def _config_query(self, name: str) -> None:
        if name.upper() in ("ALL", "TOP"):
            for k, v in self.config.items():
                self._send(mm.Config(k, v))
        elif name.lower() == "info":
            self._send(mm.Config("info.firmware_version", self.VERSION))
        elif name.upper() in self.config:
            self._send(mm.Config(name.upper(), self.config[name.upper()]))
        else:
            self._err("CCCFQ", f"unknown parameter {name}")

    def _config_set(self, name: str, value: str) -> None:
        key = name.upper()
        if key not in self.config:
            self._err("CCCFG", f"unknown parameter {name}")
            return
        if not value.lstrip("-").isdigit():
            self._err("CCCFG", f"bad value {value!r} for {key}")
            return
        if key == "SRC":
            addr = int(value)
            if not 1 <= addr <= mm.MAX_ADDRESS:
                self._err("CCCFG", f"SRC {value} not in 1..{mm.MAX_ADDRESS}")
                return
            owner = self.nodes.get(addr)
            if owner is not None and owner != self.node:
                self._err("CCCFG", f"SRC {value} is the address of {owner}")
                return
            self._readdress(addr)
        self.config[key] = str(int(value))
        self._send(mm.Config(key, self.config[key]))

    def _readdress(self, addr: int) -> None:
        # Every emulated modem of the hub learns the new address (they share one water).
        for dev in self.hub.modems.values():
            dev.addresses[self.node] = addr
            dev.nodes = {a: n for n, a in dev.addresses.items()}
        self.address = addr

    def _ping(self, ev: mm.Ping) -> None:
        dst = self.nodes.get(ev.dest)
        if dst is None or ev.src != self.address or dst == self.node:
            self._err("CCMPC", "bad address")
            return
        # A new ping: the modem stops listening for the answer to any earlier one.
        self.hub.abandon_ping(self.node)
        if self._refused("CCMPC", self.hub.request(self.node, "ping", dst,
                                                   timeout_s=self.ping_timeout_s)):
            return
        self._ping_dest = ev.dest
        self._tx_kinds.append("ping")
        self._send(mm.Echo("CAMPC", (str(ev.src), str(ev.dest))))
        self._send(mm.TxStarted(self.MINI_BYTES))

    def _cycle(self, ev: mm.CycleInit) -> None:
        if ev.rate not in mm.RATES:
            self._err("CCCYC", f"bad rate {ev.rate}")
            return
        if not 1 <= ev.npkts <= mm.RATES[ev.rate][1]:
            self._err("CCCYC", f"rate {ev.rate} carries 1..{mm.RATES[ev.rate][1]} frames")
            return
        if ev.src == self.address:  # a downlink: we send
            if ev.dest != mm.BROADCAST and (ev.dest not in self.nodes or ev.dest == ev.src):
                self._err("CCCYC", "bad address")
                return
            if ev.ack and ev.dest == mm.BROADCAST:
                self._err("CCCYC", "a broadcast cannot be acknowledged")
                return
            if self._downlink is not None:
                self._err("CCCYC", "busy: cycle in progress")
                return
            self._send(ev)  # $CACYC
            self._start_downlink(ev)
        elif ev.dest == self.address and ev.src in self.nodes:  # an uplink request
            self._send(ev)
            kind = "unicast"
            meta = {"kind": "ci", "rate": ev.rate, "ack": ev.ack, "npkts": ev.npkts}
            payload = bytes([0xC1, ev.rate, ev.npkts])
            self.hub.packet_meta[(self.node, payload)] = meta
            if self._refused("CCCYC", self.hub.request(
                    self.node, kind, self.nodes[ev.src], payload,
                    airtime_s=self.hub.profile.ping_airtime_s)):
                return
            self._tx_kinds.append(f"ci:{self.MINI_BYTES}")
            self._send(mm.TxStarted(self.MINI_BYTES))
        else:
            self._err("CCCYC", "bad address")

    def _start_downlink(self, cyc: mm.CycleInit) -> None:
        self._downlink = _Downlink(cyc)
        if cyc.rate == 0:
            # FH-FSK: the cycle init goes out as a mini-packet of its own before the data.
            self._send(mm.TxStarted(self.MINI_BYTES))
            self.hub.later(self.hub.profile.ping_airtime_s, self._ci_sent)
        else:
            self._request_frame()

    def _ci_sent(self) -> None:
        if self._downlink is not None:
            self._send(mm.TxFinished(self.MINI_BYTES))
            self._request_frame()

    def _request_frame(self) -> None:
        d = self._downlink
        assert d is not None
        c = d.cycle
        k = len(d.frames) + 1
        self._send(mm.DataRequest(_hhmmss(), c.src, c.dest, c.ack, mm.RATES[c.rate][0], k))
        if d.timer is not None:
            d.timer.cancel()
        d.timer = self.hub.later(float(self.config["DTO"]), lambda: self._data_timeout(d, k))

    def _data_timeout(self, d: _Downlink, k: int) -> None:
        if self._downlink is not d or len(d.frames) + 1 != k:
            return
        self._send(mm.ModemError(_hhmmss(), "DATA_TIMEOUT", str(k)))
        if d.frames:
            self._transmit(d)
        else:
            self._abort_downlink()

    def _abort_downlink(self) -> None:
        d, self._downlink = self._downlink, None
        if d is not None and d.timer is not None:
            d.timer.cancel()

    def _txd(self, ev: mm.TxData) -> None:
        d = self._downlink
        if d is None or ev.src != d.cycle.src or ev.dest != d.cycle.dest:
            self._err("CCTXD", "no cycle for this data")
            return
        if not ev.data:  # the host has nothing more: send what it gave
            if d.frames:
                self._transmit(d)
            else:
                self._abort_downlink()
            return
        size = mm.RATES[d.cycle.rate][0]
        if len(ev.data) > size:
            self._err("CCTXD", f"frame of {len(ev.data)} bytes, rate {d.cycle.rate} holds "
                               f"{size}")
            return
        d.frames.append(ev.data)
        d.acks.append(ev.ack or d.cycle.ack)
        self._send(mm.Echo("CATXD", (str(ev.src), str(ev.dest), str(int(ev.ack)),
                                     ev.data.hex().upper())))
        if len(d.frames) < d.cycle.npkts:
            self._request_frame()
        else:
            self._transmit(d)

    def _transmit(self, d: _Downlink) -> None:
        if d.timer is not None:
            d.timer.cancel()
        self._downlink = None
        c = d.cycle
        payload = b"".join(d.frames)
        self.hub.packet_meta[(self.node, payload)] = {
            "kind": "data", "rate": c.rate, "ack": c.ack, "acks": list(d.acks),
            "frames": [len(f) for f in d.frames]}
        if c.dest == mm.BROADCAST:
            kind, dst = "broadcast", None
        else:
            kind, dst = "unicast", self.nodes[c.dest]
        if self._refused("CCTXD", self.hub.request(self.node, kind, dst, payload)):
            return
        self._tx_kinds.append(f"data:{len(payload)}")
        self._send(mm.TxStarted(len(payload)))

    def _mini(self, ev: mm.MiniPacket) -> None:
        if ev.src != self.address or (ev.dest != mm.BROADCAST and ev.dest not in self.nodes):
            self._err("CCMUC", "bad address")
            return
        payload = ev.data.to_bytes(2, "big")
        self.hub.packet_meta[(self.node, payload)] = {"kind": "mini"}
        kind, dst = (("broadcast", None) if ev.dest == mm.BROADCAST
                     else ("unicast", self.nodes[ev.dest]))
        if self._refused("CCMUC", self.hub.request(self.node, kind, dst, payload,
                                                   airtime_s=self.hub.profile.ping_airtime_s)):
            return
        self._tx_kinds.append(f"mini:{self.MINI_BYTES}")
        self._send(mm.Echo("CAMUC", (str(ev.src), str(ev.dest), f"{ev.data:04X}")))
        self._send(mm.TxStarted(self.MINI_BYTES))

    def _tx_ended(self, kind: str) -> None:
        what, _, n = kind.partition(":")
        if what in ("ping", "ack"):
            # The acknowledgement too: acomms waits for its CATXF (WaitingForMinipacketTxf).
            self._send(mm.TxFinished(self.MINI_BYTES))
        elif what in ("data", "mini", "ci"):
            self._send(mm.TxFinished(int(n)))

    # -- receptions -------------------------------------------------------------------------
    def _stats(self, src: int, dest: int, rate: int, ptype: int, nframes: int,
               peer: str, doppler_mps: float | None) -> mm.CycleStats:
        x0, y0 = self.hub.world.position(self.node)
        x1, y1 = self.hub.world.position(peer)
        d = max(10.0, math.hypot(x1 - x0, y1 - y0))
        snr = max(-10.0, min(30.0, 30.0 - 20.0 * math.log10(d / 10.0)))
        dqf = int(max(0, min(255, round(40 + 7 * snr))))
        now = time.time()
        toa = time.strftime("%Y%m%d%H%M%S", time.gmtime(now)) + f".{int(now % 1 * 1e6):06d}"
        # The channel's Doppler is positive when the two separate; the modem's Doppler speed
        # is positive when they come closer (a compression of the signal), and it is printed
        # with one decimal (mm.DOPPLER_RESOLUTION_MPS): what the modem reports, not the channel.
        # A Doppler the channel dropped is "nan" (none measured: acomms' float() and Goby's
        # lexical_cast read it as a number that is none), not 0.0, a measured standstill; with
        # the channel's Doppler off, 0.0 (the driver then ignores it).
        res = mm.doppler_resolution(6)
        if doppler_mps is None:
            dop = math.nan if self.hub.profile.doppler else 0.0
        else:
            dop = round(round(-doppler_mps / res) * res, 6) + 0.0
        return mm.CycleStats(mode=mm.RX_GOOD, toa=toa, rate=rate, src=src, dest=dest,
                             packet_type=ptype, nframes=nframes, bad_frames=0,
                             snr_in_db=snr, snr_out_db=max(0.0, snr - 2.0),
                             mse_db=-min(20.0, max(0.0, snr - 5.0)), dqf=dqf,
                             doppler_mps=dop, snr_rss=int(max(0, min(255, 100 + 3 * snr))))

    def _cst(self, *a: Any) -> None:
        if self._on("CST"):
            self._send(self._stats(*a))

    def _rxp(self, ptype: int) -> None:
        if self._on("RXP"):
            self._send(mm.RxStarted(ptype))

    def _event(self, o: Output) -> None:
        msg = o.message
        if o.kind == "range":
            assert isinstance(msg, m.RangeEvent)
            if not msg.timeout and msg.peer in self.addresses:
                assert msg.travel_time_s is not None
                src = self.addresses[msg.peer]
                # (No CARXP: a modem says it when the answer begins, an airtime before this; sent
                # now it would only delay CAMPR on the line.)
                # SRC is the modem that replied, DEST us (the one that pinged).
                self._send(mm.PingReply(src, self.address, msg.travel_time_s / 2))
                self._cst(src, self.address, 0, mm.PACKET_FSK_MINI, 1, msg.peer, None)
        elif o.kind == "ping":
            assert isinstance(msg, m.PingEvent)
            if msg.src in self.addresses:
                src = self.addresses[msg.src]
                self._send(mm.PingReceived(src, self.address))
                self._cst(src, self.address, 0, mm.PACKET_FSK_MINI, 1, msg.src, None)
        elif o.kind in ("unicast", "broadcast"):
            assert isinstance(msg, m.UnicastEvent | m.BroadcastEvent)
            if msg.src not in self.addresses or not msg.payload:
                return
            src = self.addresses[msg.src]
            dest = self.address if o.kind == "unicast" else mm.BROADCAST
            meta = self.hub.packet_meta.get((msg.src, msg.payload))
            if meta is None:  # from a modem that sent no frame layout: 64-byte frames
                meta = {"kind": "data", "rate": 1, "ack": False,
                        "frames": [len(msg.payload[i:i + 64])
                                   for i in range(0, len(msg.payload), 64)]}
            self._received(msg.src, src, dest, msg.payload, meta, msg.doppler_mps)

    def _received(self, peer: str, src: int, dest: int, payload: bytes, meta: dict[str, Any],
                  doppler: float | None) -> None:
        kind = meta["kind"]
        if kind == "mini":
            self._rxp(mm.PACKET_FSK_MINI)
            self._send(mm.MiniPacket(src, dest, int.from_bytes(payload[:2], "big") & mm.MAX_MINI))
            self._cst(src, dest, 0, mm.PACKET_FSK_MINI, 1, peer, doppler)
        elif kind == "ack":
            for k in meta["frames"]:
                self._send(mm.Acknowledgement(src, self.address, k, True))
        elif kind == "ci":
            # An uplink request: our host is asked for data to ``src``.
            self._rxp(mm.PACKET_FSK_MINI)
            cyc = mm.CycleInit(self.address, src, int(meta["rate"]), bool(meta["ack"]),
                               int(meta["npkts"]))
            self._send(cyc)  # $CACYC naming us as the source
            self._cst(src, dest, 0, mm.PACKET_FSK_MINI, 1, peer, doppler)
            if self._downlink is None:
                self._start_downlink(cyc)
        else:
            rate, ack, sizes = int(meta["rate"]), bool(meta["ack"]), list(meta["frames"])
            acks = list(meta.get("acks", [ack] * len(sizes)))
            ptype = mm.PACKET_FSK if rate == 0 else mm.PACKET_PSK
            self._rxp(ptype)
            # A real modem says CARXP when the packet starts and decodes it after its airtime;
            # the medium reports it at its end, so the decoded frames follow CARXP a little
            # later (hosts such as acomms attach their frame queues on CARXP).
            self.hub.later(self.DECODE_S, lambda: self._decoded(
                peer, src, dest, rate, ack, acks, sizes, ptype, payload, doppler))

    def _decoded(self, peer: str, src: int, dest: int, rate: int, ack: bool, acks: list[bool],
                 sizes: list[int], ptype: int, payload: bytes, doppler: float | None) -> None:
        self._send(mm.CycleInit(src, dest, rate, ack, len(sizes)))
        at = 0
        for k, n in enumerate(sizes, 1):
            self._send(mm.ReceivedData(src, dest, acks[k - 1], k, payload[at:at + n]))
            at += n
        self._cst(src, dest, rate, ptype, len(sizes), peer, doppler)
        wanted = [k for k, a in enumerate(acks, 1) if a]
        if wanted and dest == self.address:
            self._acknowledge(peer, wanted)

    def _acknowledge(self, peer: str, frames: list[int]) -> None:
        payload = bytes([0xAC, *frames])
        self.hub.packet_meta[(self.node, payload)] = {"kind": "ack", "frames": frames}
        out = self.hub.request(self.node, "unicast", peer, payload,
                               airtime_s=self.hub.profile.ping_airtime_s)
        st = self._status_of(out)
        if st is None or st.state != "error":
            self._tx_kinds.append("ack")


# -- the ESP32 low-level controller -------------------------------------------------------------


class Esp32Device:
    """The ESP32 of ``docs/esp32-protocol.md`` in front of one agent's plant in the world."""

    def __init__(self, world: World, node: str, clock: Clock, endpoint: Endpoint, *,
                 battery_v: float = 15.5, fw: tuple[int, int, int] = (1, 0, 0)) -> None:
        self.world, self.node, self.clock, self.endpoint = world, node, clock, endpoint
        self.battery_v = battery_v
        self.fw = fw
        self.codec = esp32.DeviceCodec()
        self.timeout_ms = esp32.DEFAULT_TIMEOUT_MS
        self.period_ms = esp32.DEFAULT_TELEMETRY_PERIOD_MS
        self.low_battery_mv = esp32.DEFAULT_LOW_BATTERY_MV
        self.timed_out = True  # from reset until the first COMMAND
        self.last_valid: float | None = None
        self.depth_cmd = 0.0
        self.last_cmd_seq = 0
        self.rx_enabled = True
        self.commands = 0
        self.heartbeats = 0
        self.failsafes = 0
        self._stopped = asyncio.Event()
        endpoint.set_receiver(self.receive)

    def cut(self, cut: bool = True) -> None:
        """A broken wire from the host: nothing the host sends arrives (tests)."""
        self.rx_enabled = not cut

    def _send(self, msg: esp32.DeviceMessage) -> None:
        self.endpoint.write(self.codec.send(msg))

    def boot(self) -> None:
        self.codec = esp32.DeviceCodec()
        self.timeout_ms = esp32.DEFAULT_TIMEOUT_MS
        self.period_ms = esp32.DEFAULT_TELEMETRY_PERIOD_MS
        self.timed_out = True
        self._zero()
        self._send(esp32.Boot(esp32.PROTOCOL_VERSION, *self.fw, 1, self.timeout_ms,
                              self.period_ms, self.low_battery_mv))

    def _zero(self) -> None:
        i = self.world.index[self.node]
        self.world.advance_to(self.clock.now())
        self.world.plant.set_command(i, 0.0, float(self.world.plant.heading_cmd[i]))

    def receive(self, data: bytes) -> None:
        if not self.rx_enabled:
            return
        self.codec.receive_data(data)
        for ev in self.codec.events():
            self._frame(ev)

    def _frame(self, ev: esp32.HostMessage | esp32.ErrorEvent) -> None:
        now = self.clock.now()
        if isinstance(ev, esp32.Command):
            assert ev.seq is not None
            if esp32.command_problem(ev) is not None:
                self._send(esp32.Nack(esp32.MsgType.COMMAND, ev.seq, esp32.NackReason.BAD_VALUE))
                return
            self.commands += 1
            self.last_valid = now
            self.timed_out = False
            self.last_cmd_seq = ev.seq
            self.depth_cmd = ev.depth_m
            self.world.advance_to(now)
            self.world.set_command(self.node, ev.surge_n, ev.heading_rad % (2 * math.pi))
        elif isinstance(ev, esp32.Heartbeat):
            self.heartbeats += 1
            self.last_valid = now
        elif isinstance(ev, esp32.Config):
            assert ev.seq is not None
            if esp32.config_problem(ev) is not None:
                self._send(esp32.Nack(esp32.MsgType.CONFIG, ev.seq,
                                      esp32.NackReason.OUT_OF_RANGE))
                return
            self.last_valid = now
            self.timeout_ms = ev.timeout_ms or self.timeout_ms
            self.period_ms = ev.telemetry_period_ms or self.period_ms
            self.low_battery_mv = ev.low_battery_mv or self.low_battery_mv
            self._send(esp32.Ack(ev.seq, self.timeout_ms, self.period_ms, self.low_battery_mv))
        elif isinstance(ev, esp32.ErrorEvent) and ev.msg_type is not None and ev.seq is not None:
            if ev.kind == "unknown_type":
                self._send(esp32.Nack(ev.msg_type, ev.seq, esp32.NackReason.UNKNOWN_TYPE))
            elif ev.kind == "bad_length":
                self._send(esp32.Nack(ev.msg_type, ev.seq, esp32.NackReason.BAD_LENGTH))

    def _check_failsafe(self, now: float) -> None:
        if self.timed_out:
            return
        if self.last_valid is None or now - self.last_valid > self.timeout_ms / 1000.0:
            self.timed_out = True
            self.failsafes += 1
            self._zero()

    def telemetry(self) -> esp32.Telemetry:
        now = self.clock.now()
        self.world.advance_to(now)
        i = self.world.index[self.node]
        half = float(self.world.plant.surge_n[i]) / 2.0
        faults = esp32.Fault.COMMAND_TIMEOUT if self.timed_out else 0
        if self.battery_v * 1000 < self.low_battery_mv:
            faults |= esp32.Fault.LOW_BATTERY
        return esp32.Telemetry(int(now * 1000) & 0xFFFFFFFF, self.world.heading(self.node),
                               self.depth_cmd, half, half, 0.0, self.battery_v, int(faults),
                               self.last_cmd_seq)

    async def run(self) -> None:
        self.boot()
        next_tel = self.clock.now()
        while not self._stopped.is_set():
            now = self.clock.now()
            self._check_failsafe(now)
            if now >= next_tel - _EPS:
                self._send(self.telemetry())
                next_tel += self.period_ms / 1000.0
                if next_tel < now:
                    next_tel = now + self.period_ms / 1000.0
            # Wake for the next telemetry frame or the instant the failsafe would fire.
            wake = next_tel
            if not self.timed_out and self.last_valid is not None:
                wake = min(wake, self.last_valid + self.timeout_ms / 1000.0 + 1e-3)
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._stopped.wait(),
                                       self.clock.loop_seconds(wake - self.clock.now()))

    def stop(self) -> None:
        self._stopped.set()


# -- GPS -----------------------------------------------------------------------------------------

GPS_EPOCH_UNIX = 1_704_067_200.0  # 2024-01-01T00:00:00Z: simulated t = 0 on the GPS's clock


def nmea_position(lat: float, lon: float) -> tuple[str, str, str, str]:
    """Degrees -> (``ddmm.mmmmmm``, N|S, ``dddmm.mmmmmm``, E|W)."""
    def split(v: float, width: int) -> str:
        a = abs(v)
        d = int(a)
        minutes = (a - d) * 60.0
        if round(minutes, 6) >= 60.0:
            d, minutes = d + 1, 0.0
        return f"{d:0{width}d}{minutes:09.6f}"
    return split(lat, 2), "N" if lat >= 0 else "S", split(lon, 3), "E" if lon >= 0 else "W"


def gps_sentences(t_unix: float, lat: float, lon: float, speed_mps: float,
                  course_rad: float) -> bytes:
    """An ``RMC`` and a ``GGA`` sentence for one fix."""
    tm = time.gmtime(t_unix)
    hms = f"{tm.tm_hour:02d}{tm.tm_min:02d}{tm.tm_sec:02d}.{int((t_unix % 1) * 100):02d}"
    date = f"{tm.tm_mday:02d}{tm.tm_mon:02d}{tm.tm_year % 100:02d}"
    la, ns, lo, ew = nmea_position(lat, lon)
    course = math.degrees(course_rad) % 360.0
    rmc = encode_sentence("GPRMC", (hms, "A", la, ns, lo, ew, f"{speed_mps / KNOT_MPS:.2f}",
                                    f"{course:.1f}", date, "", "", "A"))
    gga = encode_sentence("GPGGA", (hms, la, ns, lo, ew, 1, 10, "0.8", "0.0", "M", "0.0", "M",
                                    "", ""))
    return rmc + gga


class GpsDevice:
    """A GPS receiver on the Floater: ``RMC`` + ``GGA`` of the world's Floater at ``rate_hz``."""

    def __init__(self, world: World, clock: Clock, endpoint: Endpoint, datum: tuple[float, float],
                 *, rate_hz: float = 1.0) -> None:
        self.world, self.clock, self.endpoint = world, clock, endpoint
        self.plane = LocalTangentPlane(*datum)
        self.period_s = 1.0 / rate_hz
        self._stopped = asyncio.Event()
        endpoint.set_receiver(lambda _b: None)

    def fix(self, t: float | None = None) -> bytes:
        """The sentences of the fix at simulated time ``t`` (default: now). Like a real receiver
        the fix is dated at its epoch (k / rate_hz) and gives the position of that instant,
        however late the host let us send it."""
        t = self.clock.now() if t is None else t
        (x, y), (vx, vy) = self.world.floater_at(t)
        lat, lon = self.plane.to_latlon(x, y)
        return gps_sentences(GPS_EPOCH_UNIX + t, lat, lon, math.hypot(vx, vy),
                             math.atan2(vy, vx))

    async def run(self) -> None:
        k = math.ceil(max(0.0, self.clock.now()) / self.period_s)
        while not self._stopped.is_set():
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._stopped.wait(), self.clock.loop_seconds(
                    k * self.period_s - self.clock.now()))
            if self._stopped.is_set():
                return
            self.endpoint.write(self.fix(k * self.period_s))
            k += 1

    def stop(self) -> None:
        self._stopped.set()


# -- a whole swarm's devices -------------------------------------------------------------------


MODEM_DEVICES: dict[str, type[_ModemDevice]] = {
    "s2c": S2CModemDevice,
    "micromodem": MicroModemModemDevice,
}


@dataclass(frozen=True)
class DeviceEntry:
    """One emulated device: ``kind`` (``s2c``, ``micromodem``, ``esp32``, ``gps``) of ``node``,
    served on a pty at ``path`` or on TCP at ``tcp`` (``HOST:PORT``)."""

    node: str
    kind: str
    path: str | None = None
    tcp: str | None = None
    mode: str | None = None  # s2c: "command" (default) or "data"

    def endpoint(self) -> Endpoint:
        if self.path is not None:
            return PtyEndpoint(self.path)
        assert self.tcp is not None
        host, _, port = self.tcp.rpartition(":")
        return TcpEndpoint(host or "127.0.0.1", int(port))


def device_spec(path: str | Path) -> dict[str, Any]:
    """Read a device spec: ``{"addresses": {node: address}, "devices": [{node, kind, path |
    tcp}], "gps_datum": [lat, lon], "gps_rate_hz": 1}``."""
    spec = json.loads(Path(path).read_text())
    if not isinstance(spec, dict) or not isinstance(spec.get("devices"), list):
        raise ValueError(f"{path}: a device spec is a map with a 'devices' list")
    return spec


class DeviceServer:
    """Every emulated device of one simulation, plus the ground truth on the bus."""

    def __init__(self, bus: Bus, clock: Clock, keys: Keys, world: World, profile: ChannelProfile,
                 rng: np.random.Generator, spec: dict[str, Any], *,
                 truth_dt_s: float = 0.5) -> None:
        self.bus, self.clock, self.keys, self.world = bus, clock, keys, world
        self.hub = DeviceHub(clock, world, profile, rng)
        self.truth_dt_s = truth_dt_s
        self.spec = spec
        self.entries = [DeviceEntry(**d) for d in spec["devices"]]
        self.addresses: dict[str, int] = {str(k): int(v) for k, v in
                                          spec.get("addresses", {}).items()}
        datum = spec.get("gps_datum", (43.7, 10.4))
        self.datum = (float(datum[0]), float(datum[1]))
        self.gps_rate_hz = float(spec.get("gps_rate_hz", 1.0))
        self.devices: dict[tuple[str, str], Any] = {}
        self.endpoints: list[Endpoint] = []
        self._stopped = asyncio.Event()
        for e in self.entries:
            if e.node not in world.nodes:
                raise ValueError(f"device {e.kind} of {e.node!r}: no such node in the simulation")
            if e.kind not in (*MODEM_DEVICES, "esp32", "gps"):
                raise ValueError(f"device kind {e.kind!r} unknown: allowed "
                                 f"{', '.join((*MODEM_DEVICES, 'esp32', 'gps'))}")
        # The ptys exist from now on (before simulated t = 0), so drivers can open them early.
        for e in self.entries:
            ep = e.endpoint()
            if isinstance(ep, PtyEndpoint):
                ep.open()
            self.endpoints.append(ep)

    async def start(self) -> None:
        """Start every endpoint and build its device (from the event loop)."""
        for e, ep in zip(self.entries, self.endpoints, strict=True):
            await ep.start()
            dev: Any
            if e.kind in MODEM_DEVICES:
                kw: dict[str, Any] = {"mode": e.mode} if e.mode else {}
                dev = MODEM_DEVICES[e.kind](self.hub, e.node, self.addresses, ep, **kw)
            elif e.kind == "esp32":
                dev = Esp32Device(self.world, e.node, self.clock, ep)
            else:
                dev = GpsDevice(self.world, self.clock, ep, self.datum, rate_hz=self.gps_rate_hz)
            self.devices[(e.node, e.kind)] = dev
            log.info("device %s of %s on %s", e.kind, e.node, ep.url)

    def _publish_truth(self, t: float) -> None:
        for n in self.world.nodes:
            x, y, psi, u, v = self.world.truth(n)
            self.bus.put(self.keys.sim_truth(n), m.Truth(t=t, x=x, y=y, psi=psi, u=u, v=v).encode())

    async def _truth(self) -> None:
        k = math.ceil(max(0.0, self.clock.now()) / self.truth_dt_s - 1e-9)
        while not self._stopped.is_set():
            t = k * self.truth_dt_s
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._stopped.wait(),
                                       self.clock.loop_seconds(t - self.clock.now()))
            if self._stopped.is_set():
                return
            self.world.advance_to(max(t, self.world.t))
            self._publish_truth(t)
            k += 1

    async def run(self) -> None:
        if not self.devices:
            await self.start()
        tasks = [asyncio.create_task(self.hub.run(), name="device-hub"),
                 asyncio.create_task(self._truth(), name="truth")]
        for (node, kind), dev in self.devices.items():
            if hasattr(dev, "run"):
                tasks.append(asyncio.create_task(dev.run(), name=f"{kind}-{node}"))
        try:
            await self._stopped.wait()
        finally:
            self.hub.stop()
            for dev in self.devices.values():
                if hasattr(dev, "stop"):
                    dev.stop()
            await asyncio.gather(*tasks, return_exceptions=True)
            for ep in self.endpoints:
                ep.close()

    def stop(self) -> None:
        self._stopped.set()


__all__ = [
    "FLOATER",
    "DeviceEntry",
    "DeviceHub",
    "DeviceServer",
    "Esp32Device",
    "GpsDevice",
    "MicroModemModemDevice",
    "PtyEndpoint",
    "S2CModemDevice",
    "TcpEndpoint",
    "device_spec",
    "gps_sentences",
]
