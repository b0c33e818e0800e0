"""WHOI Micro-Modem driver: :class:`~common.protocols.micromodem.MicroModemParser` on a serial
port (NMEA 0183, 19200 baud by default).

* ``tx/ping {dst}``: ``$CCMPC,<ours>,<dst>``; ``$CAMPR`` (one-way travel time ``tt``) ->
  ``rx/range {range_m = c * tt, travel_time_s = 2 * tt, t = now - tt}``; no ``$CAMPR`` within the
  ping's ``timeout_s``, or a ``$CAERR`` about it -> ``rx/range {timeout: true}``.
* ``$CAMPA`` (we were pinged and answered) -> ``rx/ping``.
* ``tx/unicast`` / ``tx/broadcast``: ``$CCCYC,0,<ours>,<dst or 0>,1,0,1`` (rate 1: a 64-byte
  frame); on the modem's ``$CADRQ`` -> ``$CCTXD,<ours>,<dst>,0,<hex>``; the modem's ``$CATXD``
  echo -> ``status busy``; its ``$CATXF`` (transmission finished) or, failing that, the
  configured airtime -> ``status idle``.
* ``$CARXD`` -> ``rx/unicast`` (DEST ours) or ``rx/broadcast`` (DEST 0); a mini-packet
  ``$CAMUA`` -> the same with its 13 bits as a 2-byte big-endian payload. The Micro-Modem's
  Doppler (``$CACST``) is not decoded: no ``doppler_mps``.
* ``tx/reply``: no counterpart in this command set; counted and ignored.
* ``$CAREV ... INIT`` (the modem rebooted) -> ``status error`` ``modem rebooted``, whatever was in
  flight fails, then ``status idle`` ``reconfigured``; ``$CAERR`` -> ``status error`` with its
  message (and the request it names fails).
"""

from __future__ import annotations

import asyncio
from collections import deque
from dataclasses import dataclass
from typing import Any

from common import messages as m
from common.drivers.modem import AddressError, SerialModemDriver, _Ping
from common.protocols import micromodem as mm

DATA_RATE = 1  # PSK rate 1: frames of 64 bytes, what a 64-byte acoustic packet needs


@dataclass
class _Cycle:
    kind: str
    dst: str | None
    dest: int
    payload: bytes
    timer: asyncio.TimerHandle | None = None
    loaded: bool = False  # CCTXD sent, awaiting the CATXD echo
    sent: bool = False  # transmitting


class MicroModemDriver(SerialModemDriver):
    kind = "micromodem"

    def _reset(self) -> None:
        self.codec = mm.MicroModemParser()
        for c in getattr(self, "_cycles", ()):
            if c.timer is not None:
                c.timer.cancel()
        self._cycles: deque[_Cycle] = deque()
        self._ping_busy = False
        # CATXFs still due for cycles the airtime timer already ended (once the modem has
        # shown it sends them), so that a late CATXF never ends a later cycle.
        self._txf_seen = getattr(self, "_txf_seen", False)
        self._stale_txf = 0

    def _on_connect(self) -> None:
        self._reset()

    # -- requests -----------------------------------------------------------------------------
    def _request(self, kind: str, msg: Any) -> None:
        if kind == "reply":
            self.errors.counts["reply_not_carried"] += 1
            return
        if kind == "ping":
            p = self.start_ping(msg.dst, msg.timeout_s)
            if p is None:
                return
            try:
                self.write(self.codec.send(mm.Ping(self.address, p.address)))
            except mm.LocalProtocolError as e:
                self.end_ping(p, None)
                self.status("error", f"bad request: {e}")
            return
        dst = msg.dst if kind == "unicast" else None
        if not self.check_payload(kind, msg.payload, dst):
            return
        try:
            dest = mm.BROADCAST if dst is None else self.book.address(dst)
            data = self.codec.send(mm.CycleInit(self.address, dest, DATA_RATE, False, 1))
        except (AddressError, mm.LocalProtocolError) as e:
            self.refuse(kind, dst, f"bad request: {e}")
            return
        c = _Cycle(kind, dst, dest, bytes(msg.payload))
        c.timer = self.later(self.settings.command_timeout_s, lambda: self._no_request(c))
        self._cycles.append(c)
        self.write(data)

    def _no_request(self, c: _Cycle) -> None:
        if c in self._cycles and not c.sent:
            self._cycles.remove(c)
            self.errors.record("no_data_request", self.settings.url, c.kind)
            self.status("error", "no answer from modem")

    # -- modem events --------------------------------------------------------------------------
    def _on_bytes(self, data: bytes) -> None:
        self.codec.receive_data(data)
        for ev in self.codec.events():
            self._event(ev)

    def _ping_ended(self, p: _Ping) -> None:
        if self._ping_busy:
            self._ping_busy = False
            self.status("idle", "tx ping done")

    def _finish(self, c: _Cycle, *, by_timer: bool = False) -> None:
        if c in self._cycles:
            if by_timer and self._txf_seen:
                self._stale_txf += 1
            self._cycles.remove(c)
            if c.timer is not None:
                c.timer.cancel()
            self.status("idle", f"tx {c.kind} done")

    def _event(self, ev: mm.Event) -> None:
        if isinstance(ev, mm.PingReply):
            p = self._ping
            peer = ev.src if ev.src != self.address else ev.dest
            if p is not None and peer == p.address:
                tt = ev.travel_time_s
                self.end_ping(p, self.settings.sound_speed_mps * tt, t=self.now() - tt,
                              travel_time_s=2 * tt)
        elif isinstance(ev, mm.PingReceived):
            src = self.peer(ev.src)
            if src is not None and ev.dest == self.address:
                self.publish("ping", m.PingEvent(src=src, t=self.now()))
        elif isinstance(ev, mm.DataRequest):
            c = next((c for c in self._cycles if not c.loaded and c.dest == ev.dest), None)
            if c is None or ev.src != self.address:
                self.device_error("unexpected_data_request", ev)
                return
            if len(c.payload) > ev.nbytes:
                self._cycles.remove(c)
                self.status("error", f"bad request: {len(c.payload)} bytes, the modem's frame "
                                     f"holds {ev.nbytes}")
                return
            c.loaded = True
            self.write(self.codec.send(mm.TxData(self.address, c.dest, False, c.payload)))
        elif isinstance(ev, mm.Echo):
            if ev.address == "CATXD":
                c = next((c for c in self._cycles if c.loaded and not c.sent), None)
                if c is not None:
                    c.sent = True
                    if c.timer is not None:
                        c.timer.cancel()
                    cycle = c  # bound now: the lambda runs after ``c`` is rebound
                    c.timer = self.later(self.settings.airtime(len(c.payload)),
                                         lambda: self._finish(cycle, by_timer=True))
                    self.status("busy", f"tx {c.kind}")
            elif ev.address == "CAMPC" and self._ping is not None:
                self._ping_busy = True
                self.status("busy", "tx ping")
        elif isinstance(ev, mm.ReceivedData):
            self._received(ev.src, ev.dest, ev.data)
        elif isinstance(ev, mm.MiniPacket):
            self._received(ev.src, ev.dest, ev.data.to_bytes(2, "big"))
        elif isinstance(ev, mm.Revision):
            if ev.reboot:
                self._rebooted()
        elif isinstance(ev, mm.ModemError):
            self._modem_error(ev)
        elif isinstance(ev, mm.UnknownSentence):
            if ev.address == "CATXF":
                self._txf_seen = True
                if self._stale_txf:
                    self._stale_txf -= 1
                    return
                c = next((c for c in self._cycles if c.sent), None)
                if c is not None:
                    self._finish(c)
            else:
                self.errors.counts["unknown_sentence"] += 1
        elif isinstance(ev, mm.ErrorEvent):
            self.device_error(ev.kind, f"{ev.detail} {ev.line[:60]!r}")
        # CycleInit ($CACYC) announces a cycle: nothing to do.

    def _received(self, src_addr: int, dest: int, data: bytes) -> None:
        src = self.peer(src_addr)
        if src is None or not data:
            return
        now = self.now()
        if dest == mm.BROADCAST:
            self.publish("broadcast", m.BroadcastEvent(src=src, payload=data, t=now))
        elif dest == self.address:
            self.publish("unicast", m.UnicastEvent(src=src, payload=data, t=now))

    def _rebooted(self) -> None:
        self.errors.counts["modem_reboots"] += 1
        self.status("error", "modem rebooted")
        if self._ping is not None:
            self.end_ping(self._ping, None, why="modem rebooted")
        self._reset()
        self.status("idle", "reconfigured")

    def _modem_error(self, ev: mm.ModemError) -> None:
        reason = ev.message.split(",", 1)[-1] if "," in ev.message else ev.message
        self.errors.counts["modem_errors"] += 1
        module = ev.module.upper()
        if "MPC" in module and self._ping is not None:
            self._ping_busy = False
            self.status("error", reason)
            self.end_ping(self._ping, None, why=reason)
            return
        c = None
        if "TXD" in module:
            c = next((c for c in self._cycles if c.loaded and not c.sent), None)
        elif "CYC" in module:
            c = next((c for c in self._cycles if not c.loaded), None)
        if c is not None:
            self._cycles.remove(c)
            if c.timer is not None:
                c.timer.cancel()
        self.status("error", reason)
