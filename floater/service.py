"""The Floater scheduler service: the TDMA core (:mod:`floater.scheduler`) over a bus and a clock.

It speaks only the modem keys of its own node (``modem/floater/...``), so the same service runs
against the acoustic channel emulator in simulation and against a serial modem driver on the real
Floater. Operator commands arrive on ``operator/command``: each is accepted or refused with a
reason (:mod:`floater.commands`), answered on ``operator/ack``, and, if accepted, rides in the
next broadcasts; every change of its state at an agent (queued, sent, applied) is published on
``operator/ack`` again. What the swarm was last told goes out on ``telemetry/floater/mission``.
A scheduler with status polls (``SchedulerConfig.poll_every``, the Floater on Micro-Modems)
sends each :class:`~floater.scheduler.SendPoll` as ``tx/poll`` and takes the agent's whole
status from the ``rx/unicast`` it answers with.
"""

from __future__ import annotations

import contextlib
import logging
import math

from common import acoustic, auth
from common import messages as m
from common.bus import Bus, BusClosed, Sample
from common.clock import Clock
from common.keys import FLOATER, KeyError_, Keys, agent_id_of, agent_node
from common.service import ErrorLog, Stopper, next_sample
from floater.commands import (
    CommandLimits,
    CommandTracker,
    MissionView,
    Refused,
    Tracked,
    apply_to_mission,
    validate,
)
from floater.scheduler import SendBroadcast, SendPing, SendPoll, TdmaScheduler

log = logging.getLogger("hsurf.floater")
Action = SendPing | SendBroadcast | SendPoll


class FloaterService:
    MISSION_EVERY_S = 5.0

    def __init__(self, bus: Bus, clock: Clock, keys: Keys, scheduler: TdmaScheduler,
                 *, mission: MissionView | None = None,
                 limits: CommandLimits | None = None, auth_mode: str = "off",
                 auth_key: bytes | None = None) -> None:
        self.bus, self.clock, self.keys, self.scheduler = bus, clock, keys, scheduler
        # Authenticated broadcasts (common/auth.py): which ones, the fleet key, replay counter.
        self.auth_mode = auth_mode if auth_key else "off"
        self.auth_key = auth_key
        self.auth_counter = 0
        self.mission = mission or MissionView()
        self.limits = limits or CommandLimits()
        self.tracker = CommandTracker()
        self._mission_t = -math.inf
        self.errors = ErrorLog("floater")  # bad input: counted, dropped
        self.warnings = ErrorLog("floater")  # not input errors: a modem that missed a deadline
        self.stopper = Stopper()
        self._cmd_seq = 0
        self.broadcasts = 0
        self.ranges = 0
        self._k_range = keys.modem_rx(FLOATER, "range")
        self._k_unicast = keys.modem_rx(FLOATER, "unicast")
        self._k_poll = keys.modem_tx(FLOATER, "poll")
        self._k_status = keys.modem_status(FLOATER)
        self._k_operator = keys.operator_command()
        self._k_ping = keys.modem_tx(FLOATER, "ping")
        self._k_bcast = keys.modem_tx(FLOATER, "broadcast")
        self._k_sched = keys.floater_schedule()
        self._k_ack = keys.operator_ack()
        self._k_mission = keys.floater_mission()

    # -- operator commands -------------------------------------------------------------------
    def submit(self, req: m.OperatorCommand) -> acoustic.Command:
        """Validate an operator request and queue its acoustic command for the next broadcast;
        raises :class:`~floater.commands.Refused` (nothing queued) with the reason."""
        agents = tuple(self.scheduler.slots)
        seq = self._cmd_seq % 255 + 1  # 1..255: an agent starts at cmd_seq 0, "nothing applied"
        cmd = validate(req.op, req.target, req.args, agents, self.mission, self.limits, seq)
        try:
            acoustic.encode_broadcast(acoustic.Broadcast(seq=0, entries=(), command=cmd))
        except acoustic.AcousticCodecError as e:
            raise Refused(str(e)) from None
        self._cmd_seq = seq
        self.scheduler.queue_command(cmd)
        self.tracker.add(req.request_id, cmd, agents)
        self.mission = apply_to_mission(self.mission, cmd, agents)
        self._mission_t = -math.inf  # publish the new mission at the next telemetry
        return cmd

    def _ack(self, request_id: str, accepted: bool, reason: str = "", op: str = "",
             target: int = 0, tracked: Tracked | None = None) -> None:
        ack = m.OperatorAck(
            t=self.clock.now(), request_id=request_id, accepted=accepted, reason=reason, op=op,
            target=target, cmd_seq=tracked.command.seq if tracked else None,
            agents=tracked.nodes() if tracked else {},
        )
        self.bus.publish(self._k_ack, ack)

    def _acks(self, changed: list[Tracked]) -> None:
        for t in changed:
            self._ack(t.request_id, True, op=t.command.op, target=t.command.target, tracked=t)

    def _operator(self, payload: bytes) -> None:
        try:
            req = m.decode(m.OperatorCommand, payload, self._k_operator)
        except (m.MessageError, ValueError, TypeError) as e:
            self.errors.record("bad_operator_command", self._k_operator, e)
            return
        try:
            self.submit(req)
        except Refused as e:
            # Answered with the reason; an operator's refused request is not bad input.
            self.warnings.record("refused_operator_command", self._k_operator, e)
            target = req.target if isinstance(req.target, int) else 0
            self._ack(req.request_id, False, str(e), op=req.op, target=target)
            return
        self._acks(self.tracker.tracked[-1:])

    def _publish_mission(self, now: float) -> None:
        if now - self._mission_t < self.MISSION_EVERY_S:
            return
        self._mission_t = now
        mi = self.mission
        self.bus.publish_lazy(self._k_mission, lambda: m.Mission(
            t=now, behaviour=mi.behaviour, shape=mi.shape, direction=mi.direction,
            k_deg_per_m=mi.k_deg_per_m, k_rate_deg_s=mi.k_rate_deg_s, dpsi_deg=mi.dpsi_deg,
            state=mi.state, agents={agent_node(a): v for a, v in sorted(mi.agents.items())}))

    # -- the loop ----------------------------------------------------------------------------
    @property
    def busy_retries(self) -> int:
        """Pings held back after a busy refusal (the scheduler's ``busy_retry_s``)."""
        return self.scheduler.busy_retries

    def _send(self, action: Action) -> None:
        now = self.clock.now()
        if isinstance(action, SendPing):
            req = m.PingRequest(dst=agent_node(action.agent_id), t=now, timeout_s=action.window_s)
            self.bus.publish(self._k_ping, req)
        elif isinstance(action, SendPoll):
            self.bus.publish(self._k_poll, m.PollRequest(dst=agent_node(action.agent_id), t=now,
                                                         timeout_s=action.window_s))
        else:
            pkt = action.packet
            if self.auth_mode == "all" or (self.auth_mode == "commands"
                                           and pkt.command is not None):
                assert self.auth_key is not None
                self.auth_counter = max(self.auth_counter + 1, int(now))
                payload = auth.seal(pkt, self.auth_key, self.keys.fleet, self.auth_counter)
            else:
                payload = acoustic.encode_broadcast(pkt)
            self.bus.publish(self._k_bcast, m.BroadcastRequest(payload=payload, t=now))
            self.broadcasts += 1
            if action.packet.command is not None:
                self._acks(self.tracker.on_broadcast(action.packet.command.seq))

    def _telemetry(self) -> None:
        s = self.scheduler
        now = self.clock.now()
        # Built only if someone listens (publish_lazy calls this at once).
        self.bus.publish_lazy(self._k_sched, lambda: m.ScheduleTelemetry(
            t=now, cycle_s=s.last_cycle_s or 0.0, agents=s.snapshot(now),
            errors=self.errors.total))
        if self.tracker.tracked:
            pending = {c.seq for c in s.pending_commands()}
            self._acks(self.tracker.on_dropped(pending, s.cycle, s.queue_command))
        self._publish_mission(now)

    def _bad_key(self, key: str) -> None:
        """A sample on none of the inbox keys (a wildcard or foreign key): counted, ignored."""
        inbox = (self._k_range, self._k_status, self._k_operator, self._k_unicast)
        self.errors.record("bad_key", key, self.keys.refusal(key, inbox))

    def _range(self, sample: Sample) -> tuple[int, m.RangeEvent] | None:
        try:
            ev = m.take(m.RangeEvent, sample, self._k_range)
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

    def _polled(self, sample: Sample) -> tuple[int, acoustic.StatusReply] | None:
        """An agent's whole status, its answer to a poll (``rx/unicast``); None otherwise."""
        try:
            ev = m.take(m.UnicastEvent, sample, self._k_unicast)
            aid = agent_id_of(ev.src)
        except (m.MessageError, KeyError_) as e:
            self.errors.record("bad_unicast", self._k_unicast, e)
            return None
        if aid not in self.scheduler.slots:
            self.errors.record("unknown_agent", self._k_unicast, ev.src)
            return None
        try:
            pkt = acoustic.decode(ev.payload)
        except acoustic.AcousticCodecError as e:
            # Not an answer to a poll: e.g. an agent's status mini-packet that came after its
            # range was released (2 bytes). Not bad input: nothing is wrong with it.
            self.warnings.record("unicast_not_status", f"{self._k_unicast} from {ev.src}", e)
            return None
        return (aid, pkt) if isinstance(pkt, acoustic.StatusReply) else None

    async def run(self) -> None:
        keys = [self._k_range, self._k_status, self._k_operator]
        if self.scheduler.config.poll_every > 0:
            keys.append(self._k_unicast)
        sub = self.stopper.track(self.bus.subscribe(keys, maxsize=1000))
        sched = self.scheduler
        try:
            action: Action = sched.start(self.clock.now())
            while True:
                if isinstance(action, SendPing | SendPoll) and action.at > self.clock.now():
                    # Guard time: handle operator commands meanwhile.
                    while True:
                        sample = await next_sample(sub, self.clock, action.at)
                        if sample is None:
                            break
                        if sample.key == self._k_operator:
                            self._operator(sample.payload)
                        elif sample.key == self._k_unicast:
                            self._on_polled(sample, None)
                        elif sample.key not in (self._k_range, self._k_status):
                            self._bad_key(sample.key)
                self._send(action)
                deadline = action.deadline
                busy_seen = False  # an idle counts only after this broadcast's busy
                refused_busy = False  # the modem refused this ping: still busy with an old one
                nxt: Action | None = None
                while nxt is None:
                    sample = await next_sample(sub, self.clock, deadline)
                    now = self.clock.now()
                    if sample is None:  # deadline passed
                        if isinstance(action, SendPing):
                            nxt = sched.on_ping_timeout(now)
                        elif isinstance(action, SendPoll):
                            self.warnings.record("poll_not_answered", self._k_unicast,
                                                 agent_node(action.agent_id))
                            nxt = sched.on_poll_timeout(now)
                        else:
                            self.warnings.record("broadcast_not_confirmed", self._k_status, now)
                            nxt = sched.on_broadcast_done(now)
                        continue
                    if sample.key == self._k_operator:
                        self._operator(sample.payload)
                    elif sample.key == self._k_unicast:
                        nxt = self._on_polled(sample, now)
                    elif sample.key == self._k_range:
                        got = self._range(sample)
                        if got is None:
                            continue
                        aid, ev = got
                        if ev.timeout:
                            if isinstance(action, SendPing):
                                nxt = sched.on_ping_timeout(now, aid, busy=refused_busy)
                        else:
                            assert ev.range_m is not None
                            self.ranges += 1
                            status = self._status_reply(ev)
                            nxt = sched.on_range(now, aid, ev.range_m, ev.t, status)
                            if status is not None and self.tracker.tracked:
                                self._acks(self.tracker.on_status(aid, status.cmd_seq))
                            if not isinstance(action, SendPing):
                                nxt = None  # late answer while broadcasting: recorded only
                    elif sample.key == self._k_status and isinstance(action, SendPoll):
                        # The modem refused the uplink request ($CAERR): the poll is over.
                        with contextlib.suppress(m.MessageError):
                            st = m.take(m.ModemStatus, sample, self._k_status)
                            if st.state == "error":
                                self.warnings.record("poll_refused", self._k_status, st.reason)
                                nxt = sched.on_poll_timeout(now)
                    elif sample.key == self._k_status and isinstance(action, SendPing):
                        # A refused ping: the modem is still in an earlier exchange (its answer
                        # came after our deadline: a slow serial line, a loaded host), or its
                        # driver has no port yet (``not connected``: at start-up, while the
                        # serial link reconnects). Its timeout follows; the next ping waits
                        # instead of being refused too, or every slot of the cycle would be
                        # spent in a burst of refusals (60 pings in 0.7 s at a HIL start-up).
                        with contextlib.suppress(m.MessageError):
                            st = m.take(m.ModemStatus, sample, self._k_status)
                            refused_busy = refused_busy or (st.state == "error" and (
                                st.reason.startswith("busy") or st.reason == "not connected"))
                    elif sample.key == self._k_status and isinstance(action, SendBroadcast):
                        try:
                            st = m.take(m.ModemStatus, sample, self._k_status)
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
                    elif sample.key != self._k_status:
                        self._bad_key(sample.key)
                action = nxt
        except BusClosed:
            return
        finally:
            sub.close()

    def _on_polled(self, sample: Sample, now: float | None) -> Action | None:
        """An ``rx/unicast``: an agent's whole status, its answer to our poll. Recorded (and
        its command confirmations acknowledged); the next action if it ends the poll under way
        (``now`` given), None otherwise."""
        got = self._polled(sample)
        if got is None:
            return None
        aid, status = got
        if now is None:  # waiting out a guard: the next action is already chosen
            self.scheduler.record_status(self.clock.now(), aid, status)
            nxt = None
        else:
            nxt = self.scheduler.on_poll_answer(now, aid, status)
        if self.tracker.tracked:
            self._acks(self.tracker.on_status(aid, status.cmd_seq))
        return nxt

    def stop(self) -> None:
        self.stopper.stop()
