"""WHOI Micro-Modem driver: :class:`~common.protocols.micromodem.MicroModemParser` on a serial
port (NMEA 0183, 19200 baud by default), used as WHOI's acomms and Goby's MMDriver use it.

* At every (re)connection: ``$CCCFG,SRC,<ours>`` (the address from the address book),
  ``CST,1`` (receive statistics), ``REV,1`` (the periodic ``$CAREV``, our watchdog), ``RXP,1``,
  then ``$CCCFQ,SRC`` and ``$CCCFQ,TAT``: a modem that reports another address is an error on
  the status key (``address mismatch``); ``TAT`` is its ping turnaround.
* ``tx/ping {dst}``: ``$CCMPC,<ours>,<dst>``; ``$CAMPR,<dst>,<ours>,<tt>`` (one-way travel
  time) -> ``rx/range {range_m = c * tt, travel_time_s = 2 * tt, t}``, ``t`` the instant the
  pinged modem answered: the host's arrival time of the sentence's last byte, minus the
  sentence's time on the serial line (10 bits a byte at ``baudrate``), minus the answer's
  airtime (``reply_airtime_s``), minus ``tt``. No ``$CAMPR`` within the ping's ``timeout_s``,
  or a ``$CAERR`` about it -> ``rx/range {timeout: true}``.
* ``$CAMPA`` (we were pinged and answered) -> ``rx/ping``; then, if the agent has given a
  ``tx/reply``, its status as a mini-packet (``$CCMUC``, 13 bits: command sequence, state,
  behaviour) to the pinger once the answer is on its way. The pinger holds the range until that
  mini-packet arrives (at most ``status_window_s``) and publishes it in the range's payload.
* ``tx/unicast`` / ``tx/broadcast``: ``$CCCYC,0,<ours>,<dst or 0>,<rate>,0,<frames>`` with as many
  frames of the rate (:data:`~common.protocols.micromodem.RATES`) as the payload needs; each
  ``$CADRQ`` -> ``$CCTXD`` of that frame; the last frame's ``$CATXD`` echo -> ``status busy``;
  ``$CATXF`` (or, from a modem that never sends it, the configured airtime) -> ``status idle``.
* A received cycle (``$CACYC`` from another modem, ``$CARXD`` per frame, then ``$CACST``) ->
  ``rx/unicast`` (DEST ours) or ``rx/broadcast`` (DEST 0) with the frames joined, and
  ``doppler_mps`` from ``$CACST`` (its Doppler speed is positive when closing; ours when
  separating). A ``$CACST`` with bad frames drops the packet (counted). A mini-packet
  ``$CAMUA`` that is not a status reply -> its 13 bits as a 2-byte payload.
* Uplinks: another modem's ``$CCCYC`` naming us as the source makes our modem ask us for a frame
  (``$CACYC`` and ``$CADRQ`` with SRC ours, no cycle of ours pending): an agent answers with its
  whole status reply (heading, depth and flags too, which a mini-packet cannot hold).
  :meth:`MicroModemDriver.poll` (``tx/poll {dst}``) sends such a request; the frame comes back
  as ``rx/unicast``.
* ``$CACST``'s Doppler has 0.1 m/s resolution on the classic modem
  (:data:`~common.protocols.micromodem.DOPPLER_RESOLUTION_MPS`).
* ``$CAREV ... INIT`` (the modem rebooted) -> ``status error`` ``modem rebooted``, whatever was in
  flight fails, the set-up is sent again, ``status idle`` ``reconfigured``. Once the modem has
  sent a periodic ``$CAREV``, three periods without a word from it -> ``status error``
  ``modem silent`` and the port is reopened. ``$CAERR`` -> ``status error`` with its message
  (and the request it names fails).
"""

from __future__ import annotations

import asyncio
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from common import acoustic
from common import messages as m
from common.drivers.modem import AddressError, SerialModemDriver, _Ping
from common.keys import FLOATER
from common.protocols import micromodem as mm

DATA_RATE = 1  # the default rate (ModemSettings.micromodem_rate): 64-byte frames, one a packet
REV_PERIOD_S = 10.0  # the Micro-Modem's $CAREV period
SILENT_PERIODS = 3  # $CAREV periods without a word from the modem before it counts as lost
SETUP = (("CST", "1"), ("REV", "1"), ("RXP", "1"))


@dataclass
class _Cycle:
    kind: str
    dst: str | None
    dest: int
    frames: list[bytes]
    timer: asyncio.TimerHandle | None = None
    loaded: int = 0  # frames handed to the modem
    sent: bool = False  # transmitting
    done: bool = False

    @property
    def nbytes(self) -> int:
        return sum(len(f) for f in self.frames)


@dataclass
class _Rx:
    """A cycle being received: its $CACYC, then frames until its $CACST."""

    src: int
    dest: int
    npkts: int
    frames: dict[int, bytes] = field(default_factory=dict)
    t: float = 0.0
    timer: asyncio.TimerHandle | None = None


def pack_status(payload: bytes) -> int | None:
    """An agent's status reply (``common.acoustic``, 6 bytes) as 13 bits: cmd_seq (8), state (3),
    behaviour (2); None when it is not one."""
    try:
        st = acoustic.decode(payload)
    except acoustic.AcousticCodecError:
        return None
    if not isinstance(st, acoustic.StatusReply):
        return None
    beh = acoustic.BEHAVIOURS.index(st.behaviour)
    state = acoustic.AGENT_STATES.index(st.state)
    return (st.cmd_seq & 0xFF) << 5 | (state & 0x7) << 2 | (beh & 0x3)


def unpack_status(bits: int) -> bytes:
    """13 bits of :func:`pack_status` -> a status reply packet (heading, depth and flags are not
    carried: 0)."""
    st = acoustic.StatusReply(
        behaviour=acoustic.BEHAVIOURS[bits & 0x3], state=acoustic.AGENT_STATES[(bits >> 2) & 0x7],
        cmd_seq=(bits >> 5) & 0xFF, heading_rad=0.0, depth_m=0.0, flags=0)
    return acoustic.encode_status(st)


class MicroModemDriver(SerialModemDriver):
    kind = "micromodem"
    # A ping answer carries no data and the status mini-packet after it only 13 bits: the
    # Floater polls one agent's whole status every this many cycles (docs/drivers.md).
    status_poll_every = 10
    # Waited for an agent's status mini-packet beyond its airtime and travel: two serial lines
    # and the pinged host's reaction.
    status_margin_s = 0.3
    # The pinged host writes its status mini-packet this long after its modem's answer ended.
    status_write_margin_s = 0.02
    # From the end of a received packet to its first decoded line ($CACYC): the emulated
    # modem's; a receptions' time (rx/broadcast t, the agents' heading at reception and the age
    # of their ranges) is its end, so measure your modem's if it differs.
    rx_decode_s = 0.2

    def _reset(self) -> None:
        # The packet rate: the configuration's, unless set on the driver since.
        self.rate: int = self.__dict__.get("rate", self.settings.micromodem_rate)
        self.codec = mm.MicroModemParser()
        for c in getattr(self, "_cycles", ()):
            if c.timer is not None:
                c.timer.cancel()
        self._cycles: deque[_Cycle] = deque()
        # What the modem transmits, oldest first: a "ping" or a cycle; each CATXF ends one.
        self._on_air: deque[Any] = deque(maxlen=8)
        self._ping_busy = False
        self._rx: _Rx | None = None
        self._poll_echo: tuple[int, int] | None = None  # (SRC, DEST) of our uplink's $CACYC
        self._held: tuple[_Ping, float, float, float, asyncio.TimerHandle] | None = None
        self._t_line = 0.0
        self._line_len = 0
        self.turnaround_s = getattr(self, "turnaround_s", 0.05)
        self.address_confirmed = False
        self._reply: bytes | None = getattr(self, "_reply", None)
        # Uplinks (another modem polled us for our data): answered, or not (nothing to send).
        self.uplinks: dict[str, int] = getattr(self, "uplinks", {"answered": 0, "unanswered": 0})
        self._last_heard: float | None = None
        self._rev_seen = getattr(self, "_rev_seen", False)
        w = getattr(self, "_watchdog", None)
        if w is not None:
            w.cancel()
        self._watchdog: asyncio.TimerHandle | None = None

    def _on_connect(self) -> None:
        self._reset()
        self._setup()
        if self._rev_seen:  # a modem known to send $CAREV must speak again after a reopen
            self._last_heard = self.now()
            self._arm_watchdog()

    def _setup(self) -> None:
        for name, value in (("SRC", str(self.address)), *SETUP):
            self.write(self.codec.send(mm.ConfigSet(name, value)))
        self.write(self.codec.send(mm.ConfigQuery("SRC")))
        self.write(self.codec.send(mm.ConfigQuery("TAT")))

    # -- requests -----------------------------------------------------------------------------
    def _request(self, kind: str, msg: Any) -> None:
        if kind == "reply":
            self._reply = bytes(msg.payload)
            if pack_status(self._reply) is None:
                self.errors.counts["reply_not_carried"] += 1
            return
        if kind == "poll":
            self._release(None)
            if not self.poll(msg.dst):
                self.errors.counts["poll_not_sent"] += 1
            return
        if kind == "ping":
            self._release(None)  # a range still awaiting its status goes out now, without it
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
        size, most = mm.RATES[self.rate]
        data = bytes(msg.payload)
        frames = [data[i:i + size] for i in range(0, len(data), size)]
        if len(frames) > most:
            self.refuse(kind, dst, f"bad request: {len(data)} bytes need {len(frames)} frames, "
                                   f"rate {self.rate} carries {most}")
            return
        try:
            dest = mm.BROADCAST if dst is None else self.book.address(dst)
            cmd = self.codec.send(mm.CycleInit(self.address, dest, self.rate, False,
                                               len(frames)))
        except (AddressError, mm.LocalProtocolError) as e:
            self.refuse(kind, dst, f"bad request: {e}")
            return
        c = _Cycle(kind, dst, dest, frames)
        c.timer = self.later(self.settings.command_timeout_s, lambda: self._no_request(c))
        self._cycles.append(c)
        self.write(cmd)

    def _no_request(self, c: _Cycle) -> None:
        if c in self._cycles and not c.sent:
            self._cycles.remove(c)
            self.errors.record("no_data_request", self.settings.url, c.kind)
            self.status("error", "no answer from modem")

    # -- modem events --------------------------------------------------------------------------
    def _byte_s(self) -> float:
        return 10.0 / self.settings.baudrate if self.settings.baudrate > 0 else 0.0

    def _on_bytes(self, data: bytes) -> None:
        now = self.now()
        self._heard(now)
        # Line by line, each dated when its last byte came in: the bytes after it in this
        # chunk took their time on the line after it.
        start = 0
        while start < len(data):
            end = data.find(b"\n", start)
            end = len(data) if end < 0 else end + 1
            self._t_line = now - (len(data) - end) * self._byte_s()
            self._line_len = end - start
            self.codec.receive_data(data[start:end])
            for ev in self.codec.events():
                self._event(ev)
            start = end

    def _heard(self, now: float) -> None:
        self._last_heard = now
        if self._rev_seen and self._watchdog is None:
            self._arm_watchdog()

    def _arm_watchdog(self) -> None:
        if self._watchdog is not None:
            self._watchdog.cancel()
        self._watchdog = self.later(REV_PERIOD_S, self._check_silence)

    def _check_silence(self) -> None:
        self._watchdog = None
        if self._last_heard is None or self._closed:
            return
        silent = self.now() - self._last_heard
        if silent >= SILENT_PERIODS * REV_PERIOD_S:
            self.errors.counts["modem_silent"] += 1
            self.status("error", f"modem silent for {silent:.0f} s")
            self._last_heard = None
            self.link.reopen()
            return
        self._arm_watchdog()

    def _ping_ended(self, p: _Ping) -> None:
        if self._ping_busy:
            self._ping_busy = False
            self.status("idle", "tx ping done")

    def _finish(self, c: _Cycle) -> None:
        if not c.done:
            c.done = True
            if c in self._cycles:
                self._cycles.remove(c)
            if c.timer is not None:
                c.timer.cancel()
            self.status("idle", f"tx {c.kind} done")

    def _event(self, ev: mm.Event) -> None:
        if isinstance(ev, mm.PingReply):
            self._ping_reply(ev)
        elif isinstance(ev, mm.PingReceived):
            src = self.peer(ev.src)
            if src is not None and ev.dest == self.address:
                self.publish("ping", m.PingEvent(src=src, t=self.now()))
                self._send_status(ev.src)
        elif isinstance(ev, mm.DataRequest):
            self._data_request(ev)
        elif isinstance(ev, mm.Echo):
            self._echo(ev)
        elif isinstance(ev, mm.TxFinished):
            while self._on_air:
                what = self._on_air.popleft()
                if isinstance(what, _Cycle):
                    self._finish(what)
                    break
                if what == "ping":
                    break
                # "mini": our status reply went out; look for the transmission it ended
                break
        elif isinstance(ev, mm.CycleInit):
            if self._poll_echo == (ev.src, ev.dest):
                self._poll_echo = None  # the echo of our uplink request, not a reception
            elif ev.src != self.address:
                self._rx_start(ev)
        elif isinstance(ev, mm.ReceivedData):
            self._rx_frame(ev)
        elif isinstance(ev, mm.CycleStats):
            self._rx_stats(ev)
        elif isinstance(ev, mm.MiniPacket):
            self._mini(ev)
        elif isinstance(ev, mm.Config):
            self._config(ev)
        elif isinstance(ev, mm.Revision):
            if ev.reboot:
                self._rebooted()
            elif not self._rev_seen:
                self._rev_seen = True
                self._arm_watchdog()
        elif isinstance(ev, mm.ModemError):
            self._modem_error(ev)
        elif isinstance(ev, mm.UnknownSentence):
            self.errors.counts["unknown_sentence"] += 1
        elif isinstance(ev, mm.ErrorEvent):
            self.device_error(ev.kind, f"{ev.detail} {ev.line[:60]!r}")
        # TxStarted, RxStarted, Acknowledgement, ApiLevel, Notice: nothing to do.

    def _config(self, ev: mm.Config) -> None:
        if ev.name == "SRC":
            try:
                addr = int(ev.value)
            except ValueError:
                addr = -1
            if addr != self.address:
                self.errors.counts["address_mismatch"] += 1
                self.status("error", f"address mismatch: the modem is {ev.value}, the "
                                     f"configuration says {self.address}")
            else:
                self.address_confirmed = True
        elif ev.name == "TAT" and ev.value.isdigit():
            self.turnaround_s = int(ev.value) / 1000.0

    def _ping_reply(self, ev: mm.PingReply) -> None:
        p = self._ping
        # SRC is the modem that answered, DEST us; some hosts have seen it the other way round.
        peer = ev.src if ev.src != self.address else ev.dest
        if p is None or peer != p.address:
            return
        tt = ev.travel_time_s
        t = self._t_line - self._line_len * self._byte_s() - self.settings.reply_airtime_s - tt
        rng = self.settings.sound_speed_mps * tt
        window = min(self.settings.reply_airtime_s + 2 * tt + self.wall_s(self.status_margin_s),
                     p.deadline - self.now() - 0.01)
        if self._reply_expected() and window > 0:
            # Hold the range for the status mini-packet that follows the answer (it leaves the
            # pinged modem right after its answer and takes one mini-packet airtime and tt), but
            # never past the ping's own deadline: the scheduler waits no longer than that.
            if p.timer is not None:
                p.timer.cancel()
            timer = self.later(window, lambda: self._release(None))
            self._held = (p, rng, t, tt, timer)
            return
        self.end_ping(p, rng, t=t, travel_time_s=2 * tt)

    def _reply_expected(self) -> bool:
        # The Floater pings the agents, and their status replies come back to it.
        return self.node == FLOATER

    def _release(self, payload: bytes | None) -> None:
        if self._held is None:
            return
        p, rng, t, tt, timer = self._held
        self._held = None
        timer.cancel()
        if self._ping is not p:
            return
        if payload is None:
            self.end_ping(p, rng, t=t, travel_time_s=2 * tt)
            return
        self._ping = None
        if p.timer is not None:
            p.timer.cancel()
        self.publish("range", m.RangeEvent(peer=p.dst, t=t, range_m=rng, travel_time_s=2 * tt,
                                           payload=payload))
        self._ping_ended(p)

    def _send_status(self, pinger: int) -> None:
        bits = pack_status(self._reply) if self._reply else None
        if bits is None:
            return
        cmd = self.codec.send(mm.MiniPacket(self.address, pinger, bits))
        # After the modem's own answer: turnaround plus its airtime, and a little margin.
        wait = self.turnaround_s + self.settings.reply_airtime_s + self.status_write_margin_s
        self.later(wait, lambda: self._write_status(cmd))

    def _write_status(self, cmd: bytes) -> None:
        if self.write(cmd):
            self._on_air.append("mini")

    def _mini(self, ev: mm.MiniPacket) -> None:
        if self._held is not None and ev.src == self._held[0].address and ev.dest == self.address:
            self._release(unpack_status(ev.data))
            return
        self._received(ev.src, ev.dest, ev.data.to_bytes(2, "big"), None,
                       self._t_line - self._line_len * self._byte_s())

    def _data_request(self, ev: mm.DataRequest) -> None:
        c = next((c for c in self._cycles if c.dest == ev.dest and c.loaded < len(c.frames)
                  and ev.frame == c.loaded + 1), None)
        if c is None and ev.src == self.address:
            self._uplink(ev)
            return
        if c is None or ev.src != self.address:
            self.device_error("unexpected_data_request", ev)
            return
        frame = c.frames[c.loaded]
        if len(frame) > ev.nbytes:
            self._cycles.remove(c)
            self.status("error", f"bad request: a frame of {len(frame)} bytes, the modem's "
                                 f"frame holds {ev.nbytes}")
            return
        c.loaded += 1
        self.write(self.codec.send(mm.TxData(self.address, c.dest, False, frame)))

    def poll(self, dst: str) -> bool:
        """Poll ``dst`` for its data with an uplink (``$CCCYC,0,<dst>,<ours>,<rate>,0,1``, as a
        polling host such as Goby's AMAC does): ``dst``'s modem asks its host for a frame, and
        the frame comes back as an ``rx/unicast`` from ``dst``; an agent's driver answers with
        its whole status reply (:meth:`_uplink`). False if the request could not be written.
        ``tx/poll {dst}`` calls it: the Floater's scheduler gives a poll a slot of its own
        (``SchedulerConfig.poll_every``, docs/drivers.md)."""
        try:
            peer = self.book.address(dst)
            cmd = self.codec.send(mm.CycleInit(peer, self.address, self.rate, False, 1))
        except (AddressError, mm.LocalProtocolError) as e:
            self.status("error", f"bad request: {e}")
            return False
        self._poll_echo = (peer, self.address)
        return bool(self.write(cmd))

    def _uplink(self, ev: mm.DataRequest) -> None:
        """Another modem polled us (an uplink: its ``$CCCYC`` named us as the source, so our
        modem asks for our data): an agent answers with its whole status reply, 6 bytes with
        heading, depth and flags, which a mini-packet's 13 bits cannot hold. A node with
        nothing to say (no status yet, or more than the frame holds) does not answer: its modem
        gives up after its ``DTO`` and sends nothing."""
        data = self._reply or b""
        if not data or len(data) > ev.nbytes:
            self.uplinks["unanswered"] += 1
            return
        self.uplinks["answered"] += 1
        self.write(self.codec.send(mm.TxData(self.address, ev.dest, False, data)))

    def _echo(self, ev: mm.Echo) -> None:
        if ev.address == "CATXD":
            c = next((c for c in self._cycles if c.loaded == len(c.frames) and not c.sent), None)
            if c is not None:
                c.sent = True
                if c.timer is not None:
                    c.timer.cancel()
                cycle = c  # bound now: the lambda runs after ``c`` is rebound
                c.timer = self.later(self.settings.airtime(c.nbytes), lambda: self._finish(cycle))
                self._on_air.append(c)
                self.status("busy", f"tx {c.kind}")
        elif ev.address == "CAMPC" and self._ping is not None:
            self._ping_busy = True
            self._on_air.append("ping")
            self.status("busy", "tx ping")

    # -- receiving ------------------------------------------------------------------------------
    def _rx_end_time(self) -> float:
        """When the packet being reported ended in the water: its first decoded line's start
        on the serial line, less the modem's decode latency."""
        return self._t_line - self._line_len * self._byte_s() - self.rx_decode_s

    def _rx_start(self, ev: mm.CycleInit) -> None:
        self._rx_flush()
        self._rx = _Rx(ev.src, ev.dest, ev.npkts, t=self._rx_end_time())

    def _rx_frame(self, ev: mm.ReceivedData) -> None:
        rx = self._rx
        if rx is None or (rx.src, rx.dest) != (ev.src, ev.dest):
            # A frame without its cycle (an old modem, or a lost CACYC): one frame, one packet.
            self._rx_flush()
            self._rx = rx = _Rx(ev.src, ev.dest, 1, t=self._rx_end_time())
        rx.frames[ev.frame] = ev.data
        if len(rx.frames) >= rx.npkts and rx.timer is None:
            # CACST comes next; a modem with CST off never sends it.
            cur = rx
            rx.timer = self.later(self.settings.command_timeout_s,
                                  lambda: self._rx_flush(only=cur))

    def _rx_stats(self, ev: mm.CycleStats) -> None:
        rx = self._rx
        if rx is None or (rx.src, rx.dest) != (ev.src, ev.dest):
            return  # statistics of a ping or mini-packet
        if ev.bad_frames > 0 or ev.mode != mm.RX_GOOD:
            self.errors.counts["rx_bad_frames"] += 1
            self._rx_drop()
            return
        dop = -ev.doppler_mps if self.settings.doppler else None
        self._rx_flush(doppler=dop)

    def _rx_drop(self) -> None:
        rx, self._rx = self._rx, None
        if rx is not None and rx.timer is not None:
            rx.timer.cancel()

    def _rx_flush(self, doppler: float | None = None, only: _Rx | None = None) -> None:
        rx = self._rx
        if rx is None or (only is not None and rx is not only):
            return
        self._rx_drop()
        if not rx.frames:
            return
        data = b"".join(rx.frames[k] for k in sorted(rx.frames))
        self._received(rx.src, rx.dest, data, doppler, rx.t)

    def _received(self, src_addr: int, dest: int, data: bytes, doppler: float | None,
                  t: float | None = None) -> None:
        src = self.peer(src_addr)
        if src is None or not data:
            return
        now = self.now() if t is None else t
        if doppler is not None and not math.isfinite(doppler):
            doppler = None
        if dest == mm.BROADCAST:
            self.publish("broadcast", m.BroadcastEvent(src=src, payload=data, t=now,
                                                       doppler_mps=doppler))
        elif dest == self.address:
            self.publish("unicast", m.UnicastEvent(src=src, payload=data, t=now,
                                                   doppler_mps=doppler))

    def _rebooted(self) -> None:
        self.errors.counts["modem_reboots"] += 1
        self.status("error", "modem rebooted")
        if self._ping is not None:
            self.end_ping(self._ping, None, why="modem rebooted")
        self._reset()
        self._setup()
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
        if "TXD" in module or module == "DATA_TIMEOUT":
            c = next((c for c in self._cycles if c.loaded and not c.sent), None)
            if module == "DATA_TIMEOUT":
                reason = f"data timeout at frame {ev.message}"
        elif "CYC" in module:
            c = next((c for c in self._cycles if not c.loaded), None)
        if c is not None:
            self._cycles.remove(c)
            if c.timer is not None:
                c.timer.cancel()
        self.status("error", reason)
