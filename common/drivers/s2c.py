"""EvoLogics S2C modem driver: :class:`~common.protocols.s2c.S2CCodec` on a serial port.

The mapping of the modem keys to AT commands is the codec's (``common/protocols/s2c.py``):

* ``tx/ping {dst}``: ``AT*SENDIM,1,<dst>,ack,R`` (a one-byte probe); on ``DELIVEREDIM,<dst>``
  the driver asks ``AT?T``, and the one-way propagation time ``us`` it answers gives
  ``rx/range {range_m = c * us, travel_time_s = 2 * us, t = (DELIVEREDIM arrival) - us}``.
  ``FAILEDIM``, a refused command, or no ``DELIVEREDIM`` within the ping's ``timeout_s`` give
  ``rx/range {timeout: true}``.
* ``tx/unicast`` / ``tx/broadcast``: ``AT*SENDIM,<len>,<dst or 255>,noack,<payload>``.
* ``tx/reply`` (an agent's status): ``AT*SENDPBM,<len>,<floater>,<data>``, a piggy-back
  message that the modem sends with its next acknowledgement of the Floater's ping; the
  Floater's modem reports it as ``RECVPBM`` before ``DELIVEREDIM`` and the driver puts it in
  the range's payload. No extra transmission: it costs the cycle a few bytes of the ack.
* ``RECVIM`` -> ``rx/broadcast`` (dst 255) or ``rx/unicast`` (dst ours) with ``doppler_mps`` =
  the ``velocity`` field; an acknowledged ``RECVIM`` addressed to us is a ping we answered ->
  ``rx/ping``.
* ``status``: ``busy`` on a ``SENDIM``'s ``OK``; ``idle`` on the modem's ``SENDEND`` notification
  (extended notifications, ``AT@ZX1``, switched on at connection) or, if the modem sends none,
  after the packet's configured airtime; ``error`` ``busy: <reason>`` on ``BUSY``, ``bad
  request: <reason>`` on ``ERROR``, ``no answer from modem`` when a command goes unanswered.

At every (re)connection the driver sets the modem's address (``AT!AL<n>``) from the address
book and reads it back (``AT?AL``): another address is ``status error address mismatch``.
With ``data_mode`` it speaks the S2C's data mode (``+++AT`` framing, ``common/protocols/s2c.py``);
it reads framed and bare lines alike. ``ERROR EFAULT`` / ``ERROR OVERLOAD`` (the modem's own
faults) are ``status error modem fault: ...``.

A range is dated when the peer acknowledged: the ``DELIVEREDIM`` line's arrival, minus its time
on the serial line, minus the acknowledgement's airtime (``reply_airtime_s``), minus ``us``.
"""

from __future__ import annotations

import asyncio
import math
from collections import deque
from dataclasses import dataclass
from typing import Any

from common import messages as m
from common.drivers.modem import AddressError, SerialModemDriver, _Ping
from common.keys import FLOATER
from common.protocols import s2c

PROBE = b"R"


@dataclass
class _Tx:
    """One transmission the modem accepted (or is about to), until it ends."""

    kind: str
    dst: str | None
    nbytes: int
    timer: asyncio.TimerHandle | None = None
    done: bool = False


@dataclass
class _Pending:
    """A command awaiting its synchronous answer (parallel to the codec's ``pending``)."""

    what: str  # "tx" | "?T" | "!AL" | "@ZX"
    tx: _Tx | None = None
    timer: asyncio.TimerHandle | None = None
    expired: bool = False  # its request already failed (no answer in time)
    ping: _Ping | None = None  # the ping this command serves (its SENDIM, its AT?T)


class S2CDriver(SerialModemDriver):
    kind = "s2c"

    def _reset(self) -> None:
        self.codec = s2c.S2CCodec(data_mode=self.settings.data_mode)
        self._t_line = 0.0
        self._line_len = 0
        self._pbm: dict[int, bytes] = {}  # piggy-back messages heard, by sender
        self._pbm_t: dict[int, float] = {}  # ... and when their line began
        self.address_confirmed = False
        for p in getattr(self, "_pending", ()):
            if p.timer is not None:
                p.timer.cancel()
        for tx in getattr(self, "_inflight", ()):
            if tx.timer is not None:
                tx.timer.cancel()
        self._pending: deque[_Pending] = deque()
        # Transmissions the modem accepted, oldest first. With extended notifications each
        # stays here until its own SENDEND (even if already reported idle by its ping's end or
        # the airtime timer), so that a SENDEND is never taken for a later transmission's.
        self._inflight: deque[_Tx] = deque()
        self._sendend = False
        self._ping_tx: _Tx | None = None

    def _send(self, cmd: Any, what: str, tx: _Tx | None = None,
              ping: _Ping | None = None) -> None:
        data = self.codec.send(cmd)
        p = _Pending(what, tx, ping=ping)
        p.timer = self.later(self.settings.command_timeout_s, lambda: self._no_answer(p))
        self._pending.append(p)
        self.write(data)

    def _on_connect(self) -> None:
        self._reset()
        # Extended notifications (SENDEND), answered OK or ERROR; the codec has no command
        # class for it.
        data = self.codec.send_raw(b"AT@ZX1\n", "@ZX")
        p = _Pending("@ZX")
        p.timer = self.later(self.settings.command_timeout_s, lambda: self._no_answer(p))
        self._pending.append(p)
        self.write(data)
        self._send(s2c.SetAddress(self.address), "!AL")
        self._send(s2c.QueryAddress(), "?AL")

    # -- requests -----------------------------------------------------------------------------
    def _request(self, kind: str, msg: Any) -> None:
        if kind == "reply":
            if self.node == FLOATER or not 1 <= len(msg.payload) <= s2c.MAX_IM_BYTES:
                self.errors.counts["reply_not_carried"] += 1
                return
            try:
                floater = self.book.address(FLOATER)
            except AddressError:
                self.errors.counts["reply_not_carried"] += 1
                return
            # The status rides the acknowledgement of the Floater's next ping.
            self._send(s2c.SendPbm(floater, bytes(msg.payload)), "pbm")
            return
        if kind == "poll":
            # The S2C has no uplink: an agent's whole status rides its acknowledgement (above).
            self.refuse(kind, msg.dst, "bad request: the S2C has no uplink poll")
            return
        if kind == "ping":
            p = self.start_ping(msg.dst, msg.timeout_s)
            if p is None:
                return
            tx = _Tx("ping", msg.dst, len(PROBE))
            self._ping_tx = tx
            self._send(s2c.SendIm(p.address, PROBE, ack=True), "tx", tx, ping=p)
            return
        dst = msg.dst if kind == "unicast" else None
        if not self.check_payload(kind, msg.payload, dst):
            return
        try:
            dest = s2c.BROADCAST if dst is None else self.book.address(dst)
        except AddressError as e:
            self.refuse(kind, dst, f"bad request: {e}")
            return
        self._send(s2c.SendIm(dest, msg.payload, ack=False), "tx", _Tx(kind, dst,
                                                                         len(msg.payload)))

    # -- modem events --------------------------------------------------------------------------
    def _pop(self) -> _Pending | None:
        if not self._pending:
            return None
        p = self._pending.popleft()
        if p.timer is not None:
            p.timer.cancel()
        return p

    def _no_answer(self, p: _Pending) -> None:
        """A command unanswered for ``command_timeout_s``: its request fails now.

        The entry stays queued, expired, so that a late answer still pops it and the answers
        that follow stay matched to their commands (the S2C answers every command, in order);
        only if no answer comes for three times as long is it taken as lost and dropped.
        """
        if p not in self._pending:
            return
        if not p.expired:
            p.expired = True
            self.errors.record("no_answer", self.settings.url, p.what)
            self.status("error", "no answer from modem")
            if p.ping is not None:
                self.end_ping(p.ping, None, why="no answer from modem")
            p.timer = self.later(2 * self.settings.command_timeout_s, lambda: self._no_answer(p))
            return
        # Lost: drop it and everything queued before it, in both FIFOs.
        while self._pending:
            q = self._pending.popleft()
            if self.codec._pending:
                self.codec._pending.popleft()
            if q.timer is not None:
                q.timer.cancel()
            if q is p:
                break

    def _finish(self, tx: _Tx) -> None:
        if tx.done:
            return
        tx.done = True
        if tx.timer is not None:
            tx.timer.cancel()
        if not self._sendend and tx in self._inflight:
            self._inflight.remove(tx)
        self.status("idle", f"tx {tx.kind} done")

    def _ping_ended(self, p: _Ping) -> None:
        if self._ping_tx is not None:
            self._finish(self._ping_tx)
            self._ping_tx = None

    def _answer(self, ev: s2c.Ok | s2c.Busy | s2c.Error) -> None:
        p = self._pop()
        if p is None:
            self.device_error("unexpected_answer", ev)
            return
        if p.expired:
            self.errors.counts["late_answer"] += 1
            if not (isinstance(ev, s2c.Ok) and p.what == "tx" and p.tx is not None
                    and p.tx.kind != "ping"):
                return
            # A late OK: the modem does send the packet; report it busy, then idle.
        if isinstance(ev, s2c.Ok):
            if p.what == "@ZX":
                self._sendend = True
            if p.what == "tx" and p.tx is not None:
                tx = p.tx
                self._inflight.append(tx)
                while len(self._inflight) > 16:  # SENDENDs lost on the line: do not grow
                    self._inflight.popleft()
                self.status("busy", f"tx {tx.kind}")
                if tx.kind != "ping":
                    tx.timer = self.later(self.settings.airtime(tx.nbytes),
                                          lambda: self._finish(tx))
            return
        reason = ("busy: " if isinstance(ev, s2c.Busy) else "bad request: ") + (ev.reason or "?")
        if p.what == "@ZX":
            return  # a modem without extended notifications: idle after the airtime instead
        if p.what == "tx" and p.tx is not None:
            p.tx.done = True
            if p.tx is self._ping_tx:
                self._ping_tx = None
        self.status("error", reason)
        if p.ping is not None:
            self.end_ping(p.ping, None, why=reason)

    def _on_bytes(self, data: bytes) -> None:
        now, bt = self.now(), self.byte_time_s()
        start = 0
        while start < len(data):  # line by line, each dated by the bytes after it
            end = data.find(b"\n", start)
            end = len(data) if end < 0 else end + 1
            self._t_line = now - (len(data) - end) * bt
            self._line_len = end - start
            self.codec.receive_data(data[start:end])
            for ev in self.codec.events():
                self._event(ev)
            start = end

    def _event(self, ev: s2c.Event) -> None:
        if isinstance(ev, s2c.Ok | s2c.Busy | s2c.Error):
            self._answer(ev)
        elif isinstance(ev, s2c.DeliveredIm):
            p = self._ping
            if p is not None and ev.dest == p.address and p.t_delivered is None:
                # When the acknowledgement began: its line's arrival, less the line's time on
                # the serial line and the acknowledgement's airtime (the travel time follows).
                ack_end = self._t_line - self._line_len * self.byte_time_s()
                # A piggy-back message of that acknowledgement came just before, on the line
                # ahead of DELIVEREDIM: the acknowledgement ended when that line began.
                t_pbm = self._pbm_t.get(ev.dest)
                if t_pbm is not None and 0.0 <= ack_end - t_pbm < 0.5:
                    ack_end = t_pbm
                p.t_delivered = ack_end - self.settings.reply_airtime_s
                # Delivered: the range is coming; only the answer to AT?T can time out now.
                if p.timer is not None:
                    p.timer.cancel()
                self._send(s2c.QueryPropagationTime(), "?T", ping=p)
        elif isinstance(ev, s2c.FailedIm):
            p = self._ping
            if p is not None and ev.dest == p.address:
                self.end_ping(p, None, why="FAILEDIM")
        elif isinstance(ev, s2c.PropagationTime):
            q = self._pop()
            if q is not None and q.expired:
                self.errors.counts["late_answer"] += 1
                return
            p = None if q is None else q.ping
            if p is None or p is not self._ping or p.t_delivered is None:
                self.device_error("unexpected_answer", ev)
                return
            one_way = ev.us * 1e-6
            r = s2c.ranging_from_propagation_time(ev.us, self.settings.sound_speed_mps)
            self.end_ping(p, r, t=p.t_delivered - one_way, travel_time_s=2 * one_way,
                          payload=self._pbm.pop(p.address, None))
        elif isinstance(ev, s2c.Address):
            q = self._pop()
            if q is not None and q.what == "?AL":
                if ev.address == self.address:
                    self.address_confirmed = True
                else:
                    self.errors.counts["address_mismatch"] += 1
                    self.status("error", f"address mismatch: the modem is {ev.address}, the "
                                         f"configuration says {self.address}")
        elif isinstance(ev, s2c.RecvPbm):
            if ev.dst == self.address and self.peer(ev.src) is not None:
                self._pbm[ev.src] = ev.data
                self._pbm_t[ev.src] = self._t_line - self._line_len * self.byte_time_s()
        elif isinstance(ev, s2c.Fault):
            self.errors.counts["modem_fault"] += 1
            self.status("error", f"modem fault: {ev.reason}")
        elif isinstance(ev, s2c.RecvIm):
            self._received(ev)
        elif isinstance(ev, s2c.UnknownLine):
            if ev.line.startswith(b"SENDEND"):
                if self._inflight:
                    self._finish(self._inflight.popleft())
            else:
                self.errors.counts["unknown_line"] += 1
        elif isinstance(ev, s2c.ErrorEvent):
            self.device_error(ev.kind, f"{ev.detail} {ev.line[:60]!r}")

    def _received(self, ev: s2c.RecvIm) -> None:
        src = self.peer(ev.src)
        if src is None:
            return
        # The message ended in the water when its RECVIM line began on the serial line.
        now = self._t_line - self._line_len * self.byte_time_s()
        if ev.ack:
            if ev.dst == self.address:
                self.publish("ping", m.PingEvent(src=src, t=now))
            return
        doppler = ev.velocity_mps if self.settings.doppler else None
        if doppler is not None and not math.isfinite(doppler):
            doppler = None  # the modem measured none (nan): absent, not a standstill
        if ev.dst == s2c.BROADCAST:
            self.publish("broadcast", m.BroadcastEvent(src=src, payload=ev.data, t=now,
                                                       doppler_mps=doppler))
        elif ev.dst == self.address:
            self.publish("unicast", m.UnicastEvent(src=src, payload=ev.data, t=now,
                                                   doppler_mps=doppler))
