"""The modem driver boundary: one node's modem keys on one side, one serial modem on the other.

A :class:`ModemDriver` is a service for ONE node: it consumes that node's requests
(``modem/<node>/tx/ping|unicast|broadcast|reply``) and publishes its events
(``modem/<node>/rx/range|ping|unicast|broadcast``) and ``modem/<node>/status``, exactly the keys
and messages that the acoustic channel emulator serves in simulation (``docs/keys.md``), so
nothing above the driver can tell hardware from simulation. Kinds: ``sim`` (no driver process:
the emulator serves the keys), ``s2c`` (:class:`common.drivers.s2c.S2CDriver`) and ``micromodem``
(:class:`common.drivers.micromodem.MicroModemDriver`).

:class:`SerialModemDriver` is everything the serial drivers share: the bus side, node names to
modem addresses (:class:`AddressBook`), ping timeouts, status publishing, counted device errors
and the :class:`~common.drivers.serial_link.SerialLink` with its reconnection. A driver for
another modem (the Delphis V3, once its interface document is at hand) is a subclass that
implements four hooks around its sans-I/O codec (``docs/drivers.md``):

* ``_reset()``: a fresh codec and protocol state after every (re)connection;
* ``_on_connect()``: the set-up commands to send after every (re)connection;
* ``_on_bytes(data)``: feed the codec, turn its events into bus events;
* ``_request(kind, msg)``: turn one bus request into commands.

Status reports (``ModemStatus``): ``busy`` while the modem transmits, ``idle`` after,
``error`` with the reason for a refused request (``busy: ...``, ``bad request: ...``,
``not connected``) or a modem failure; for the serial port itself ``error`` ``port lost: ...``,
``error`` ``reconnecting`` at each failed attempt to reopen it, then ``idle`` ``connected``.
A refused or failed ping is also reported as ``rx/range {peer, timeout: true}``, so that the
scheduler always learns its fate; a new ping while one is pending supersedes it (the host has
given up the old one: it gets its timeout, and the modem refuses the new one if still busy).
"""

from __future__ import annotations

import abc
import asyncio
import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from common import messages as m
from common.acoustic import PING_REPORT_MARGIN_S
from common.bus import Bus, BusClosed
from common.clock import Clock
from common.drivers.serial_link import Backoff, SerialLink
from common.keys import KeyError_, Keys, check_node
from common.service import ErrorLog, Stopper

log = logging.getLogger("hsurf.drivers.modem")

_REQUESTS: dict[str, type[m.Message]] = {
    "ping": m.PingRequest,
    "unicast": m.UnicastRequest,
    "broadcast": m.BroadcastRequest,
    "reply": m.ReplyPayload,
    "poll": m.PollRequest,
}
MAX_PAYLOAD_BYTES = 64


class ModemDriver(Protocol):
    """What every modem driver is: a service serving one node's modem keys."""

    node: str

    async def run(self) -> None: ...

    def stop(self) -> None: ...


class AddressError(ValueError):
    """A node without a modem address, or an address book that is not one-to-one."""


@dataclass(frozen=True)
class AddressBook:
    """Node names <-> modem addresses (from the configuration); ``broadcast`` is reserved."""

    addresses: Mapping[str, int]
    broadcast: int

    def __post_init__(self) -> None:
        seen: dict[int, str] = {}
        for node, addr in self.addresses.items():
            check_node(node)
            if isinstance(addr, bool) or not isinstance(addr, int) or addr < 0:
                raise AddressError(f"modem address of {node} = {addr!r}: a whole number >= 0")
            if addr == self.broadcast:
                raise AddressError(f"modem address of {node} = {addr} is the broadcast address")
            if addr in seen:
                raise AddressError(f"modem address {addr} given to both {seen[addr]} and {node}")
            seen[addr] = node
        object.__setattr__(self, "_nodes", seen)

    def address(self, node: str) -> int:
        try:
            return self.addresses[node]
        except KeyError:
            raise AddressError(f"node {node!r} has no modem address in the configuration"
                               ) from None

    def node(self, address: int) -> str | None:
        return self._nodes.get(address)  # type: ignore[attr-defined]


@dataclass(frozen=True)
class ModemSettings:
    """How to reach one modem and what the driver must know about it."""

    url: str
    baudrate: int
    book: AddressBook
    sound_speed_mps: float = 1500.0
    ping_timeout_s: float = 3.2  # listen window of a ping that does not say its own
    airtime_s: float = 1.0  # data packet airtime: idle after it if the modem does not say so
    airtime_per_byte_s: float = 0.0
    command_timeout_s: float = 2.0  # longest wait for the modem's answer to a command
    # Waited beyond a ping's listen window for the modem's report to cross the serial line
    # (the S2C needs one more command, AT?T, after the acknowledgement): wall time, one
    # constant with the Floater's scheduler, which waits as long again for our timeout
    # (common.acoustic.PING_REPORT_MARGIN_S, docs/drivers.md "Ping deadlines").
    ping_margin_s: float = PING_REPORT_MARGIN_S
    # Airtime of a ping's answer, from the start of the answer to its end at our modem: the
    # range is dated at the start of the answer (when the pinged modem replied).
    reply_airtime_s: float = 0.0
    # EvoLogics data mode: every AT command behind the escape "+++", every modem line framed.
    data_mode: bool = False
    # Micro-Modem packet rate (0..6): its frames' size sets how many a packet needs.
    micromodem_rate: int = 1
    doppler: bool = True  # publish the modem's Doppler speed (doppler_mps) where it gives one
    backoff: Backoff = field(default_factory=Backoff)

    def airtime(self, nbytes: int) -> float:
        return self.airtime_s + self.airtime_per_byte_s * nbytes


@dataclass
class _Ping:
    dst: str
    address: int
    timer: asyncio.TimerHandle | None = None
    t_delivered: float | None = None
    deadline: float = float("inf")  # when the driver gives the ping up (clock time)


class SerialModemDriver(abc.ABC):
    """The bus side and the transport of a serial modem driver; subclasses add the codec."""

    kind = "serial"
    # How often the Floater's scheduler gives a status poll (``tx/poll``) a slot over this
    # modem, in cycles (``SchedulerConfig.poll_every``): 0 where a ping's answer carries the
    # agent's whole status.
    status_poll_every = 0

    def __init__(self, bus: Bus, clock: Clock, keys: Keys, node: str,
                 settings: ModemSettings) -> None:
        self.bus, self.clock, self.keys = bus, clock, keys
        self.node = check_node(node)
        self.settings = settings
        self.book = settings.book
        self.address = self.book.address(node)
        self.errors = ErrorLog(f"{self.kind}:{node}")
        self.stopper = Stopper()
        self.link = SerialLink(settings.url, settings.baudrate, on_data=self._on_data,
                               on_state=self._on_link_state, on_connect=self._connected,
                               backoff=settings.backoff, name=f"{self.kind} modem {node}")
        self._ping: _Ping | None = None
        self._status_key = keys.modem_status(node)
        self._rx_keys = {k: keys.modem_rx(node, k) for k in ("range", "ping", "unicast",
                                                               "broadcast")}
        self._tx_keys = {keys.modem_tx(node, k): k for k in _REQUESTS}
        self.published: dict[str, int] = dict.fromkeys((*self._rx_keys, "status"), 0)
        self.last_status: m.ModemStatus | None = None
        self._closed = False
        self._reset()

    # -- hooks for the codec side ------------------------------------------------------------
    @abc.abstractmethod
    def _reset(self) -> None:
        """Implemented by each subclass."""

    @abc.abstractmethod
    def _on_connect(self) -> None:
        """Implemented by each subclass."""

    @abc.abstractmethod
    def _on_bytes(self, data: bytes) -> None:
        """Implemented by each subclass."""

    @abc.abstractmethod
    def _request(self, kind: str, msg: Any) -> None:
        """Implemented by each subclass."""

    # -- helpers for the codec side ----------------------------------------------------------
    def now(self) -> float:
        return self.clock.now()

    def write(self, data: bytes) -> bool:
        return self.link.write(data)

    def later(self, dt_s: float, fn: Callable[[], None]) -> asyncio.TimerHandle:
        """Call ``fn`` after ``dt_s`` simulated seconds (modem timing follows the clock)."""
        return asyncio.get_running_loop().call_later(self.clock.loop_seconds(dt_s), fn)

    def status(self, state: str, reason: str = "") -> None:
        if self._closed:
            return  # a late timer after stop: the bus may be gone
        st = m.ModemStatus(state=state, t=self.now(), reason=reason)
        self.last_status = st
        self.published["status"] += 1
        self.bus.put(self._status_key, st.encode())

    def publish(self, kind: str, msg: m.Message) -> None:
        if self._closed:
            return
        self.published[kind] += 1
        self.bus.put(self._rx_keys[kind], msg.encode())

    def byte_time_s(self) -> float:
        """A byte's time on the serial line (10 bits; nothing over TCP)."""
        url = self.settings.url
        if url.startswith("socket://") or self.settings.baudrate <= 0:
            return 0.0
        return 10.0 / self.settings.baudrate

    def device_error(self, kind: str, detail: object) -> None:
        """A line or frame from the modem that was dropped (counted, the first few logged)."""
        self.errors.record(f"device_{kind}", self.settings.url, detail)

    def peer(self, address: int) -> str | None:
        node = self.book.node(address)
        if node is None:
            self.errors.record("unknown_address", self.settings.url, f"modem address {address}")
        return node

    def wall_s(self, seconds: float) -> float:
        """``seconds`` of host-side slack (serial lines, process wake-ups: wall time) in
        simulated seconds: on a clock running X > 1 times faster X times as many, as the
        Floater's scheduler scales its own (``hsurf.simulation.floater_service``)."""
        return seconds * max(1.0, float(getattr(self.clock, "scale", 1.0)))

    def ping_margin_s(self) -> float:
        """``ping_margin_s`` in simulated seconds (:meth:`wall_s`)."""
        return self.wall_s(self.settings.ping_margin_s)

    def start_ping(self, dst: str, timeout_s: float | None) -> _Ping | None:
        """Register a ping to ``dst``; None (and a timeout published) if it cannot start."""
        if self._ping is not None:
            # The host has given up the previous ping (its own deadline passed first): so does
            # the driver. If the modem is still busy with it, the modem refuses the new one.
            self.end_ping(self._ping, None, why="superseded by a new ping")
        try:
            addr = self.book.address(dst)
        except AddressError as e:
            self.refuse("ping", dst, f"bad request: {e}")
            return None
        wait = self.settings.ping_timeout_s if timeout_s is None else max(0.0, timeout_s)
        wait += self.ping_margin_s()
        p = _Ping(dst, addr, deadline=self.now() + wait)
        p.timer = self.later(wait, lambda: self.end_ping(p, None, why="no answer in its window"))
        self._ping = p
        return p

    def end_ping(self, p: _Ping, range_m: float | None, *, t: float | None = None,
                 travel_time_s: float | None = None, why: str = "failed",
                 payload: bytes | None = None) -> None:
        """Resolve ping ``p``: a range, or a timeout (``range_m`` None, counted by ``why``)."""
        if self._ping is not p:
            return
        if range_m is None and not self._closed:
            self.errors.record("ping_timeout", p.dst, why)
        self._ping = None
        if p.timer is not None:
            p.timer.cancel()
        if range_m is None:
            self.publish("range", m.RangeEvent(peer=p.dst, t=self.now(), timeout=True))
        else:
            self.publish("range", m.RangeEvent(peer=p.dst, t=self.now() if t is None else t,
                                               range_m=range_m, travel_time_s=travel_time_s,
                                               payload=payload))
        self._ping_ended(p)

    def _ping_ended(self, p: _Ping) -> None:  # noqa: B027  (optional hook, default: nothing)
        """Subclasses: a ping was resolved (status bookkeeping)."""

    def refuse(self, kind: str, dst: str | None, reason: str) -> None:
        self.status("error", reason)
        if kind == "ping" and dst is not None:
            self.publish("range", m.RangeEvent(peer=dst, t=self.now(), timeout=True))

    def check_payload(self, kind: str, payload: bytes, dst: str | None) -> bool:
        if not 1 <= len(payload) <= MAX_PAYLOAD_BYTES:
            self.refuse(kind, dst, f"bad request: {kind} payload of {len(payload)} bytes, "
                                   f"must be 1..{MAX_PAYLOAD_BYTES}")
            return False
        return True

    # -- the transport ------------------------------------------------------------------------
    def _on_data(self, data: bytes) -> None:
        self._on_bytes(data)

    def _connected(self) -> None:
        self._on_connect()

    def _on_link_state(self, state: str, reason: str) -> None:
        if state == "connected":
            self.status("idle", "connected")
            return
        self._lost()
        self.status("error", reason)

    def _lost(self) -> None:
        """The port is gone: whatever was in flight will never be answered."""
        if self._ping is not None:
            self.end_ping(self._ping, None)
        self._reset()

    # -- the service ----------------------------------------------------------------------------
    def _handle(self, key: str, payload: bytes) -> None:
        kind = self._tx_keys.get(key)
        if kind is None:  # a wildcard or foreign key (Zenoh delivers those as written)
            self.errors.record("bad_key", key, self.keys.refusal(key, self._tx_keys))
            return
        try:
            msg = m.decode(_REQUESTS[kind], payload, key)
            if kind in ("ping", "unicast", "poll"):
                check_node(msg.dst)  # type: ignore[attr-defined]
        except (m.MessageError, KeyError_) as e:
            self.errors.record("bad_request", key, e)
            self.status("error", f"bad request: {e}")
            return
        if kind != "reply" and not self.link.connected:
            self.refuse(kind, getattr(msg, "dst", None), "not connected")
            return
        self._request(kind, msg)

    async def run(self) -> None:
        sub = self.stopper.track(self.bus.subscribe(list(self._tx_keys), maxsize=100))
        link = asyncio.create_task(self.link.run(), name=f"{self.kind}-link-{self.node}")
        try:
            while True:
                try:
                    sample = await sub.get_timeout(None)
                except BusClosed:
                    return
                if sample is not None:
                    self._handle(sample.key, sample.payload)
        finally:
            sub.close()
            self.link.stop()
            try:
                await asyncio.wait_for(link, 5.0)
            except (TimeoutError, asyncio.CancelledError):
                link.cancel()
            self._closed = True
            self._lost()  # cancels what is in flight

    def stop(self) -> None:
        self.link.stop()
        self.stopper.stop()
