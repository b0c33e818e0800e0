"""The Floater scheduler service: the TDMA core (:mod:`floater.scheduler`) over a bus and a clock.

It speaks only the modem keys of its own node (``modem/floater/...``), so the same service runs
against the acoustic channel emulator in simulation and against a serial modem driver on the real
Floater. Operator commands arrive on ``operator/command`` and ride in the next broadcast.
"""

from __future__ import annotations

import logging

from common import acoustic
from common import messages as m
from common.bus import Bus, BusClosed
from common.clock import Clock
from common.keys import FLOATER, KeyError_, Keys, agent_id_of, agent_node
from common.service import ErrorLog, Stopper, next_sample
from floater.scheduler import SendBroadcast, SendPing, TdmaScheduler

log = logging.getLogger("hsurf.floater")


class FloaterService:
    def __init__(self, bus: Bus, clock: Clock, keys: Keys, scheduler: TdmaScheduler) -> None:
        self.bus, self.clock, self.keys, self.scheduler = bus, clock, keys, scheduler
        self.errors = ErrorLog("floater")
        self.stopper = Stopper()
        self._cmd_seq = 0
        self.broadcasts = 0
        self.ranges = 0
        self._k_range = keys.modem_rx(FLOATER, "range")
        self._k_status = keys.modem_status(FLOATER)
        self._k_operator = keys.operator_command()
        self._k_ping = keys.modem_tx(FLOATER, "ping")
        self._k_bcast = keys.modem_tx(FLOATER, "broadcast")
        self._k_sched = keys.floater_schedule()

    # -- operator commands -------------------------------------------------------------------
    def submit(self, req: m.OperatorCommand) -> acoustic.Command:
        """Turn an operator request into an acoustic command queued for the next broadcast."""
        self._cmd_seq = (self._cmd_seq + 1) % 256
        a = req.args
        cmd = acoustic.Command(
            seq=self._cmd_seq,
            target=req.target,
            op=req.op,
            behaviour=a.get("behaviour"),
            direction=int(a.get("direction", 1)),
            k_deg_per_m=float(a.get("k_deg_per_m", 20.0)),
            k_rate_deg_s=float(a.get("k_rate_deg_s", 0.0)),
            dpsi_deg=float(a.get("dpsi_deg", 20.0)),
            shape=a.get("shape"),
            a_m=float(a.get("a_m", 0.0)),
            b_m=float(a.get("b_m", 0.0)),
        )
        acoustic.encode_broadcast(acoustic.Broadcast(seq=0, entries=(), command=cmd))  # validates
        self.scheduler.queue_command(cmd)
        return cmd

    def _operator(self, payload: bytes) -> None:
        try:
            req = m.decode(m.OperatorCommand, payload, self._k_operator)
            self.submit(req)
        except (m.MessageError, acoustic.AcousticCodecError, ValueError, TypeError) as e:
            self.errors.record("bad_operator_command", self._k_operator, e)

    # -- the loop ----------------------------------------------------------------------------
    def _send(self, action: SendPing | SendBroadcast) -> None:
        now = self.clock.now()
        if isinstance(action, SendPing):
            req = m.PingRequest(dst=agent_node(action.agent_id), t=now, timeout_s=action.window_s)
            self.bus.put(self._k_ping, req.encode())
        else:
            payload = acoustic.encode_broadcast(action.packet)
            self.bus.put(self._k_bcast, m.BroadcastRequest(payload=payload, t=now).encode())
            self.broadcasts += 1

    def _telemetry(self) -> None:
        s = self.scheduler
        now = self.clock.now()
        tel = m.ScheduleTelemetry(t=now, cycle_s=s.last_cycle_s or 0.0, agents=s.snapshot(now),
                                  errors=self.errors.total)
        self.bus.put(self._k_sched, tel.encode())

    def _range(self, payload: bytes) -> tuple[int, m.RangeEvent] | None:
        try:
            ev = m.decode(m.RangeEvent, payload, self._k_range)
            aid = agent_id_of(ev.peer)
        except (m.MessageError, KeyError_) as e:
            self.errors.record("bad_range_event", self._k_range, e)
            return None
        if aid not in self.scheduler.slots:
            self.errors.record("unknown_agent", self._k_range, ev.peer)
            return None
        return aid, ev

    def _status_reply(self, ev: m.RangeEvent) -> acoustic.StatusReply | None:
        if not ev.payload:
            return None
        try:
            pkt = acoustic.decode(ev.payload)
        except acoustic.AcousticCodecError as e:
            self.errors.record("bad_status_reply", f"{self._k_range} from {ev.peer}", e)
            return None
        return pkt if isinstance(pkt, acoustic.StatusReply) else None

    async def run(self) -> None:
        sub = self.stopper.track(
            self.bus.subscribe([self._k_range, self._k_status, self._k_operator], maxsize=1000)
        )
        sched = self.scheduler
        try:
            action: SendPing | SendBroadcast = sched.start(self.clock.now())
            while True:
                if isinstance(action, SendPing) and action.at > self.clock.now():
                    # Guard time: handle operator commands meanwhile.
                    while True:
                        sample = await next_sample(sub, self.clock, action.at)
                        if sample is None:
                            break
                        if sample.key == self._k_operator:
                            self._operator(sample.payload)
                self._send(action)
                deadline = action.deadline
                busy_seen = False  # an idle counts only after this broadcast's busy
                nxt: SendPing | SendBroadcast | None = None
                while nxt is None:
                    sample = await next_sample(sub, self.clock, deadline)
                    now = self.clock.now()
                    if sample is None:  # deadline passed
                        if isinstance(action, SendPing):
                            nxt = sched.on_ping_timeout(now)
                        else:
                            self.errors.record("broadcast_not_confirmed", self._k_status, now)
                            nxt = sched.on_broadcast_done(now)
                        continue
                    if sample.key == self._k_operator:
                        self._operator(sample.payload)
                    elif sample.key == self._k_range:
                        got = self._range(sample.payload)
                        if got is None:
                            continue
                        aid, ev = got
                        if ev.timeout:
                            if isinstance(action, SendPing):
                                nxt = sched.on_ping_timeout(now, aid)
                        else:
                            assert ev.range_m is not None
                            self.ranges += 1
                            nxt = sched.on_range(now, aid, ev.range_m, ev.t, self._status_reply(ev))
                            if not isinstance(action, SendPing):
                                nxt = None  # late answer while broadcasting: recorded only
                    elif sample.key == self._k_status and isinstance(action, SendBroadcast):
                        try:
                            st = m.decode(m.ModemStatus, sample.payload, self._k_status)
                        except m.MessageError as e:
                            self.errors.record("bad_status", self._k_status, e)
                            continue
                        if st.state == "busy":
                            busy_seen = True
                        elif st.state == "idle" and busy_seen:
                            nxt = sched.on_broadcast_done(now)
                            self._telemetry()
                        elif st.state == "error":
                            self.errors.record("modem_error", self._k_status, st.reason)
                            nxt = sched.on_broadcast_done(now)
                action = nxt
        except BusClosed:
            return
        finally:
            sub.close()

    def stop(self) -> None:
        self.stopper.stop()
