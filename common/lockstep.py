"""Lockstep virtual time across processes: the distributed simulation, deterministic.

Every process of a simulated swarm runs its services on a :class:`LockstepLoop`, a
:class:`~common.clock.VirtualTimeLoop` whose time moves only when the time master allows it. The
master is the emulator process (the hub of every simulated interaction: modem requests and
events, vehicle commands and state); the nodes are the Floater and the agents. Conservative
synchronisation: simulated time advances to the next instant anything is due only once every
node has run everything due before it and every simulated message sent before it has been
delivered and processed.

Protocol (keys in :mod:`common.keys`, messages ``ClockGrant`` / ``ClockReport``; the full
description is in ``docs/distributed.md``):

* a node whose loop has nothing runnable (all its tasks wait for a sample or a timer) publishes
  ``clock/report/<node>`` = (its time, its next timer, barrier samples sent, barrier samples
  processed), but only when one of them changed since its last report;
* the master counts, per node, the barrier samples it received from it and sent to it (the
  *barrier keys* are ``modem/**`` and ``vehicle/**``: :func:`common.keys.lockstep_route`). A node
  is *settled* when its last report balances both counts and its next timer is after the
  present. When every node is settled, the master delivers what the nodes sent at this instant
  to its own services, in a fixed order (Floater, then agents by number; each node's samples in
  the order it sent them), so the emulator's random draws never depend on which process the
  scheduler of the machine ran first. When nothing is left to deliver, the master grants
  ``t = min(next timer of every node and of itself)`` on ``clock/grant``;
* a node advances its loop to the granted time when its loop is idle; it runs its own timers of
  that instant before the samples of that instant (it holds the emulator's samples until its
  loop is idle again), so the order in which it sees things never depends on the network.

What is relied upon from Zenoh: a reliable, BLOCK sample is not lost (hop to hop reliability
over TCP); from one session, samples of one priority are delivered in the order they were put,
across keys (ordering per link). Completeness (the counts) needs only the first; determinism
(the emulator's grant reaches a node before the samples the emulator published after it, and a
node's samples reach the emulator in the order it put them) needs the second. So every key a
process publishes in lockstep mode has the same priority, and every barrier, clock and truth key
is BLOCK (:func:`lockstep_qos`).

Failure: the master watches the nodes' liveliness tokens; a node whose token goes is dropped
from the barrier and its modem is muted; a restarted node sends ``join`` and the master answers
with the present grant, so it rejoins at the present. Nodes watch the master's token: if it goes
they stop with :data:`EXIT_MASTER_GONE`. Observers (recorders, dashboards) never report, so they
are never part of the barrier.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import contextvars
import heapq
import logging
import math
import os
import selectors
import time
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from common import messages as m
from common.bus import InProcessBus, QueueSubscription, Sample, _match, validate_keyexpr
from common.clock import (
    _MAX_TIMEOUT,
    FifoTimerHandle,
    VirtualTimeLoop,
)
from common.keys import (
    FLOATER,
    KeyError_,
    KeyRejected,
    Keys,
    agent_id_of,
    is_concrete,
    lockstep_route,
)
from common.zenoh_bus import QoS, ZenohBus

log = logging.getLogger("hsurf.lockstep")

EMULATOR = "emulator"  # the time master's node name (its liveliness token alive/emulator)
EXIT_MASTER_GONE = 3
REPEAT_REPORT_S = 2.0  # wall seconds a blocked node waits before it repeats its report
# Wall seconds a node waits after the master's token went before it takes that as the master's
# death: when our own link is cut, Zenoh may drop the remote tokens a moment before it reports
# the router gone (seen on a loaded machine: the agent ended where it should have waited).
MASTER_GRACE_S = 3.0
# Wall seconds the master waits, once its lost link is back, for a node's token to come back
# before it takes that node for dead (a client reconnects within its retry period, 1-4 s by
# Zenoh's default, on a loaded machine more).
RESYNC_GRACE_S = 30.0

_CC = zenoh.CongestionControl
# One priority for everything a lockstep process publishes (see the module doc): FIFO across
# keys. BLOCK where a loss would break the barrier or the results; telemetry stays DROP (nobody
# in the simulation reads it, and a dead dashboard must not stall the run). None is express:
# Zenoh's batching costs no latency on a free link (it sends what is queued at once) and a put
# then costs the publisher a few microseconds instead of an immediate write of its own (about
# 90 us: docs/benchmarks.md); the master puts tens of thousands of truth samples and grants.
LOCKSTEP_PRIORITY = zenoh.Priority.DATA
LOCKSTEP_EXPRESS = False
_LOSSLESS = QoS(_CC.BLOCK, LOCKSTEP_PRIORITY, LOCKSTEP_EXPRESS)
_LOSSY = QoS(_CC.DROP, LOCKSTEP_PRIORITY, LOCKSTEP_EXPRESS)


def lockstep_qos(key: str) -> QoS:
    """QoS of ``key`` in lockstep mode: same priority for all, DROP only for telemetry."""
    parts = key.split("/", 3)
    return _LOSSY if len(parts) > 2 and parts[2] == "telemetry" else _LOSSLESS


def node_rank(node: str) -> tuple[int, int]:
    """The fixed order in which the master delivers the samples of one instant."""
    if node == FLOATER:
        return (0, 0)
    try:
        return (1, agent_id_of(node))
    except KeyError_:
        return (2, 0)


# -- the loop --------------------------------------------------------------------------------

IDLE, PROCEED = 0, 1


class _LockstepSelector(selectors.DefaultSelector):
    """Never advances time by itself: when the loop is idle it asks the coordinator."""

    def __init__(self) -> None:
        super().__init__()
        self.loop: LockstepLoop | None = None

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        ready = super().select(0)
        loop = self.loop
        if ready or timeout == 0 or loop is None:
            return ready
        coord = loop.coordinator
        if coord is None or coord.free:
            # Not (or no longer) in lockstep: plain virtual time, real waits allowed.
            if timeout is None:
                return super().select(None)
            loop.advance(timeout)
            return ready
        nxt = loop.next_timer()
        blocked = False
        while True:
            if coord.on_idle(loop.time(), nxt) == PROCEED:
                return []
            if coord.free:
                return []
            if not blocked:  # a wait for another process (diagnostics: round trips)
                blocked = True
                coord.blocks += 1
            ready = super().select(coord.poll_s)
            if ready:
                return ready


class LockstepLoop(VirtualTimeLoop):
    """A virtual-time loop whose time a :class:`Coordinator` moves (``set_time``)."""

    def __init__(self, start: float = 0.0) -> None:
        sel = _LockstepSelector()
        asyncio.SelectorEventLoop.__init__(self, sel)
        sel.loop = self
        self._vt = float(start)
        self.allow_real_wait = True
        self.coordinator: Coordinator | None = None
        self._timer_seq = 0

    # Exact time: a timer runs at its own time, and with another only when their times are
    # equal (asyncio runs the timers due before ``time() + _clock_resolution``; VirtualTimeLoop's
    # 1 ns would let a timer a few ulps earlier, such as an observer's ``t += 0.1``, pull a
    # service's timer to its instant, so an observer would change the run).
    @property
    def _clock_resolution(self) -> float:
        return math.ulp(self._vt)

    @_clock_resolution.setter
    def _clock_resolution(self, _value: float) -> None:
        pass  # asyncio's __init__ sets it; it is the ulp of the present, always

    def call_at(self, when: float, callback: Any, *args: Any,  # type: ignore[override]
                context: contextvars.Context | None = None) -> asyncio.TimerHandle:
        """asyncio's ``call_at`` with :class:`~common.clock.FifoTimerHandle`: timers of one
        instant run in the order they were scheduled. So a node's order of events is its own,
        the same in its process (``hsurf sim``) and among the others' timers in one process
        (``hsurf run``), and no observer (an idle task, a timer more) changes it."""
        if when is None:
            raise TypeError("when cannot be None")
        if self._closed or self._debug:  # type: ignore[attr-defined]
            self._check_closed()  # type: ignore[attr-defined]
            self._check_thread()  # type: ignore[attr-defined]
            self._check_callback(callback, "call_at")  # type: ignore[attr-defined]
        self._timer_seq = seq = self._timer_seq + 1
        h = FifoTimerHandle(when, callback, args, self, context, seq)
        heapq.heappush(self._scheduled, h)
        h._scheduled = True
        return h

    def _run_once(self) -> None:
        # asyncio's own iteration: it always selects, and our selector is where time moves
        # (VirtualTimeLoop's fast path would advance time by itself).
        asyncio.base_events.BaseEventLoop._run_once(self)  # type: ignore[attr-defined]

    def next_timer(self) -> float | None:
        """The exact time of the earliest live timer (asyncio pops cancelled heads before
        it selects, so the head is live but for a cancel from another thread)."""
        sched = self._scheduled
        if not sched:
            return None
        if not sched[0].cancelled():
            return sched[0].when()
        live = [h.when() for h in sched if not h.cancelled()]
        return min(live) if live else None

    def set_time(self, t: float) -> None:
        if t > self._vt:
            self._vt = t


# -- the bus ---------------------------------------------------------------------------------

_INBOX = object()  # marks inbox samples in ZenohBus's hand-over buffer
_INBOX_GRANTED = object()  # an inbox sample with an attachment (a grant, or a resend's index)
# A resent barrier sample (after a lost link: router restart) carries RESENT + its 8-byte index
# in its sender's count (+ the grant it carried the first time): the receiver keeps it only if
# it has not had it. A grant is an encoded message (a msgpack map), so it never starts with it.
RESENT = b"R"
_BARRIER_SECTIONS = ("modem", "vehicle")


class LockstepBus(ZenohBus):
    """A :class:`ZenohBus` for lockstep: one inbox subscriber, barrier samples counted and held.

    The inbox (:meth:`common.keys.Keys.lockstep_inbox`, remote samples only) is the one Zenoh
    subscriber through which this process hears the barrier's traffic, in the order it was put;
    the coordinator sees each sample first (``on_arrived``) and hands barrier samples to the
    local subscriptions (``deliver``) when the barrier allows. ``subscribe`` on barrier keys
    inside the inbox is served locally from there; anything else is an ordinary subscription.
    Every put uses :func:`lockstep_qos`; barrier puts are announced to the coordinator.
    """

    coordinator: Coordinator | None = None

    def _setup_lockstep(self, inbox: str) -> None:
        self.inbox_expr = inbox
        self._inbox_pat = validate_keyexpr(inbox)
        self._local: list[tuple[QueueSubscription, list[list[str]]]] = []
        self._inbox_zsub: Any = self.session.declare_subscriber(
            inbox, self._inbox_callback, allowed_origin=zenoh.Locality.REMOTE)

    @classmethod
    async def open_lockstep(cls, inbox: str, **kw: Any) -> LockstepBus:
        bus = await cls.open(**kw)
        assert isinstance(bus, LockstepBus)
        bus._setup_lockstep(inbox)
        return bus

    def put(self, key: str, payload: bytes) -> None:
        if self._closed:
            return
        c = self.coordinator
        route = lockstep_route(key) if c is not None else None
        grant = None
        if route is not None and not route[1]:
            grant = c.before_send(route[0])  # type: ignore[union-attr]
        pub = self._publishers.get(key)
        if pub is None:
            validate_keyexpr(key)
            cc, prio, express = lockstep_qos(key)
            pub = self.session.declare_publisher(key, congestion_control=cc, priority=prio,
                                                 express=express)
            self._publishers[key] = pub
        if grant is None:
            pub.put(payload)
        else:  # the grant rides on the sample: one message fewer per instant
            pub.put(payload, attachment=grant)
        self.published += 1
        if route is not None:
            c.on_sent(route[0], route[1], key, payload, grant)  # type: ignore[union-attr]
        elif c is not None and c.count_truth and key.startswith(c.truth_prefix):
            c.truth[key[len(c.truth_prefix):]] += 1

    def resend(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        """Put again what was put before (a lost link), uncounted: the coordinator's own log."""
        if self._closed:
            return
        pub = self._publishers.get(key)
        if pub is None:
            cc, prio, express = lockstep_qos(key)
            pub = self.session.declare_publisher(key, congestion_control=cc, priority=prio,
                                                 express=express)
            self._publishers[key] = pub
        if attachment is None:
            pub.put(payload)
        else:
            pub.put(payload, attachment=attachment)
        self.published += 1

    def subscribe(self, key_expr: str | list[str], *, maxsize: int = 0) -> QueueSubscription:
        exprs = [key_expr] if isinstance(key_expr, str) else list(key_expr)
        local = [e for e in exprs if self._is_local(e)]
        if not local:
            return super().subscribe(exprs, maxsize=maxsize)
        rest = [e for e in exprs if e not in local]
        if rest:
            sub = super().subscribe(rest, maxsize=maxsize)
            sub.key_exprs = exprs
        else:
            self._check_open()
            sub = QueueSubscription(exprs, maxsize, on_close=self._on_sub_close)
            self._subs[sub] = []
        self._local.append((sub, [validate_keyexpr(e) for e in local]))
        return sub

    def _is_local(self, expr: str) -> bool:
        chunks = validate_keyexpr(expr)
        return (len(chunks) > 3 and chunks[2] in _BARRIER_SECTIONS
                and _includes(self._inbox_pat, chunks))

    def _on_sub_close(self, sub: QueueSubscription) -> None:
        self._local = [(s, p) for s, p in getattr(self, "_local", []) if s is not sub]
        super()._on_sub_close(sub)

    def _inbox_callback(self, zs: zenoh.Sample) -> None:  # Zenoh's thread
        smp = Sample(str(zs.key_expr), zs.payload.to_bytes())
        att = zs.attachment
        if att is None:
            self._hand_over(_INBOX, smp)  # type: ignore[arg-type]
        else:  # a grant riding on the sample
            self._hand_over(_INBOX_GRANTED, (smp, att.to_bytes()))  # type: ignore[arg-type]

    def _drain(self) -> None:
        self._wake_pending = False
        self.wakeups += 1
        buf = self._buffer
        c = self.coordinator
        while buf:
            sub, sample = buf.popleft()
            if sub is _INBOX:
                if c is not None:
                    c.on_arrived(sample)
            elif sub is _INBOX_GRANTED:
                if c is not None:
                    pair: tuple[Sample, bytes] = sample  # type: ignore[assignment]
                    c.on_attached(pair[0], pair[1])
            else:
                sub.push(sample)

    def deliver(self, sample: Sample) -> None:
        """Hand one held barrier sample to every local subscription that matches it."""
        chunks = sample.key.split("/")
        for sub, pats in self._local:
            if any(_match(p, chunks) for p in pats):
                sub.push(sample)

    def _undeclare_all(self) -> None:
        z = getattr(self, "_inbox_zsub", None)
        self._inbox_zsub = None
        if z is not None:
            with contextlib.suppress(zenoh.ZError):
                z.undeclare()
        super()._undeclare_all()


def _includes(outer: list[str], inner: list[str]) -> bool:
    """True when every key matched by ``inner`` is matched by ``outer``."""
    if not outer:
        return not inner
    if outer[0] == "**":
        return any(_includes(outer[1:], inner[k:]) for k in range(len(inner) + 1))
    if not inner or inner[0] == "**":
        return False
    if outer[0] == "*" or outer[0] == inner[0]:
        return (outer[0] == "*" or inner[0] != "*") and _includes(outer[1:], inner[1:])
    return False


# -- coordinators ----------------------------------------------------------------------------


class Coordinator:
    """What a :class:`LockstepLoop` asks when idle; subclasses are the master and the nodes."""

    poll_s = 1.0  # a blocked loop re-checks this often (liveliness also wakes it at once)
    count_truth = False
    truth_prefix = ""

    def __init__(self, bus: LockstepBus, keys: Keys, loop: LockstepLoop) -> None:
        self.bus, self.keys, self.loop = bus, keys, loop
        self.free = False  # set when the run is over: the loop goes back to plain virtual time
        self.finished: asyncio.Future[str] = loop.create_future()
        self.grants = 0
        self.blocks = 0  # times the loop had to wait for another process
        self.reports = 0  # reports sent (a node) or taken (the master)
        self.order_errors = 0  # samples that overtook a grant or a report (must stay 0)
        self.truth: collections.Counter[str] = collections.Counter()
        trace = os.environ.get("HSURF_LOCKSTEP_TRACE")  # a folder: one event file per process
        self.trace = None if not trace else open(  # noqa: SIM115 - a debugging aid
            os.path.join(trace, f"{type(self).__name__}-{os.getpid()}.txt"), "w")
        bus.coordinator = self
        loop.coordinator = self

    def before_send(self, node: str) -> bytes | None:
        """The master is about to put a barrier sample addressed to ``node``: the grant to
        attach to it, if the node has not been granted the present yet."""
        return None

    def on_grant(self, payload: bytes) -> None:
        """A grant reached this process (on its own key or attached to a sample)."""

    def on_attached(self, sample: Sample, attachment: bytes) -> None:
        """An inbox sample with an attachment: a grant riding on it, or a resend's index."""
        if attachment[:1] == RESENT:
            index = int.from_bytes(attachment[1:9], "big")
            if not self.take_resent(sample, index):
                return
            attachment = attachment[9:]
        if attachment:
            self.on_grant(attachment)
        self.on_arrived(sample)

    def take_resent(self, sample: Sample, index: int) -> bool:
        """A resent barrier sample, ``index`` in its sender's count: True if it is the next one
        expected (it was lost), False if it arrived the first time (it is dropped)."""
        return False

    def on_sent(self, node: str, to_master: bool, key: str, payload: bytes,
                grant: bytes | None) -> None:
        """A barrier sample was put (``to_master``: a node's, else the master's to ``node``)."""

    def _link_up(self) -> bool:
        """Whether this session still has its router (zenoh's own view of the transport)."""
        return bool(self._routers())

    def _routers(self) -> list[str]:
        try:
            return [str(z) for z in self.bus.session.info.routers_zid()]
        except Exception:  # zenoh.ZError on a closing session: count it as down
            return []

    def on_arrived(self, sample: Sample) -> None:
        """An inbox sample reached this process (on the loop, in arrival order)."""

    def on_idle(self, now: float, next_t: float | None) -> int:
        raise NotImplementedError  # pragma: no cover - abstract

    def finish(self, reason: str) -> None:
        self.free = True
        if not self.finished.done():
            self.finished.set_result(reason)
        if self.trace:
            self.trace.close()
            self.trace = None


class NodeClock(Coordinator):
    """A node (Floater or agent) in the barrier of the master."""

    def __init__(self, bus: LockstepBus, keys: Keys, loop: LockstepLoop, node: str) -> None:
        super().__init__(bus, keys, loop)
        self.node = node
        self.sent = 0
        self.received = 0  # barrier samples delivered to the services
        self.arrived = 0  # barrier samples that reached the inbox
        self.incarnation = int.from_bytes(os.urandom(4), "big")
        self.joined: asyncio.Future[float] = loop.create_future()
        self._k_report = keys.clock_report(node)
        self._k_grant = keys.clock_grant(node)
        # Grants and barrier samples, in the order they arrived (which is the order put).
        self.inbox: collections.deque[Sample | m.ClockGrant] = collections.deque()
        self._k_master = keys.alive(EMULATOR)
        self._master = bus.subscribe_alive(self._k_master)
        self._last: tuple[Any, ...] | None = None
        self._join_sent = -math.inf
        self.master_seen = False
        self._master_gone_wall: float | None = None  # when the master's token went (monotonic)
        self.discarded = 0
        self._granted_once = False
        self._reported_at = -math.inf
        self._seq = 0  # the latest grant taken (a resent one is dropped)
        # What this node sent the master that a later grant has not yet confirmed: (index, t,
        # key, payload); resent after a lost link (the master keeps what it lacked).
        self.log: collections.deque[tuple[int, float, str, bytes]] = collections.deque()
        self._resync = False  # the master's token went and came back: messages may be lost
        self.resent = 0

    def on_sent(self, node: str, to_master: bool, key: str, payload: bytes,
                grant: bytes | None) -> None:
        if to_master:
            self.log.append((self.sent, self.loop.time(), key, payload))
            self.sent += 1

    def take_resent(self, sample: Sample, index: int) -> bool:
        if index < self.arrived:
            return False  # it arrived the first time
        if index > self.arrived:
            self.order_errors += 1
            log.error("%s: resent sample %d, %d arrived", self.node, index, self.arrived)
        return True

    def _resend(self) -> None:
        for index, _t, key, payload in self.log:
            self.bus.resend(key, payload, RESENT + index.to_bytes(8, "big"))
            self.resent += 1

    def on_arrived(self, sample: Sample) -> None:
        if sample.key == self._k_grant:
            self.on_grant(sample.payload)
            return
        route = lockstep_route(sample.key)
        if route is None or route[1]:
            return  # not a barrier sample for us (e.g. the Floater's GPS telemetry)
        self.arrived += 1
        self.inbox.append(sample)

    def on_grant(self, payload: bytes) -> None:
        try:
            g = m.decode(m.ClockGrant, payload, self._k_grant)
        except m.MessageError as e:
            log.warning("%s: bad clock grant: %s", self.node, e)
            return
        if g.seq <= self._seq and self._granted_once:
            return  # resent after a lost link, and it had come the first time
        self._seq = g.seq
        self._resync = False
        log_ = self.log
        while log_ and log_[0][1] < g.t:  # the master had them all before it granted g.t
            log_.popleft()
        if not self._granted_once or g.reason == "join":
            # Before its first grant, a node drops what reached it: the master did not count it
            # (a restarted node hears the emulator before the master knows it is back); a join
            # grant also sets both counts to the master's.
            self._granted_once = True
            self.discarded += len(self.inbox)
            self.inbox.clear()
            self.arrived = self.received = g.sent
        elif g.sent != self.arrived and not g.end:
            self.order_errors += 1
            log.error("%s: grant t = %.6f after %d samples, %d arrived", self.node, g.t,
                      g.sent, self.arrived)
        self.inbox.append(g)

    def _report(self, now: float, next_t: float | None, join: bool) -> None:
        self.reports += 1
        r = m.ClockReport(node=self.node, t=now, next_t=next_t, sent=self.sent,
                          received=self.received, incarnation=self.incarnation, join=join)
        self.bus.put(self._k_report, r.encode())

    def on_idle(self, now: float, next_t: float | None) -> int:
        while (s := self._master.get_nowait()) is not None:
            if s.key != self._k_master:
                continue  # a wildcard token (hsurf/f/alive/*) is not the master's
            if s.payload == b"+":
                if not self.master_seen or self._master_gone_wall is not None:
                    # A master (re)appeared: ask it at once; after a lost link (ours or its
                    # own), what was in flight may be lost: resend what it may lack.
                    self._join_sent = -math.inf
                    self._resync = self.joined.done()
                    self._last = None
                self.master_seen = True
                self._master_gone_wall = None
            elif self.master_seen and self._master_gone_wall is None:
                self._master_gone_wall = time.monotonic()
        if self._master_gone_wall is not None:
            if not self._link_up():
                # Our own link is down (every remote token went with it): not the master's
                # death. Wait for the link; the master takes us back when it returns.
                log.warning("%s: lost the router at t = %.3f s; waiting for it", self.node, now)
                self.master_seen = False
                self._master_gone_wall = None
            elif time.monotonic() - self._master_gone_wall > MASTER_GRACE_S:
                log.error("%s: the time master (emulator) is gone at t = %.3f s: ending",
                          self.node, now)
                self.finish("master gone")
                return PROCEED
        inbox = self.inbox
        if inbox:
            head = inbox[0]
            if isinstance(head, m.ClockGrant):
                inbox.popleft()
                if head.end:
                    self.finish(head.reason or "end")
                    return PROCEED
                self.grants += 1
                if self.trace:
                    print(f"{head.t!r} grant {head.seq}", file=self.trace)
                self.loop.set_time(head.t)
                if not self.joined.done():
                    self.joined.set_result(head.t)
                return PROCEED
            # Samples up to the next grant: they were sent at the present instant.
            while inbox and not isinstance(inbox[0], m.ClockGrant):
                smp = inbox.popleft()
                assert isinstance(smp, Sample)
                if self.trace:
                    print(f"{now!r} deliver {smp.key} {hash(smp.payload)}", file=self.trace)
                self.bus.deliver(smp)
                self.received += 1
            return PROCEED
        if not self.joined.done():
            # Ask for the present; again as soon as the master's token appears (its inbox is
            # declared before its token), and every few seconds in case a join was lost.
            wall = time.monotonic()
            if wall - self._join_sent > 2.0:
                self._join_sent = wall
                self._report(now, None, True)
            return IDLE
        state = (next_t, self.sent, self.received)
        wall = time.monotonic()
        # The same report again after a long wait: a master that dropped us (a cut link whose
        # lease ran out) takes it as a rejoin once our token is back; one that lost what we
        # sent (a router restart) gets it again first (it keeps only what it lacked).
        repeat = state == self._last
        if not repeat or wall - self._reported_at > REPEAT_REPORT_S:
            if self._resync or repeat:
                self._resend()
            self._last = state
            self._reported_at = wall
            self._report(now, next_t, False)
        return IDLE


class _Member:
    __slots__ = ("granted", "incarnation", "log", "next_t", "received", "recv_from",
                 "reported", "resync", "sent", "sent_to", "t")

    def __init__(self, incarnation: int) -> None:
        self.incarnation = incarnation
        self.sent_to = 0  # barrier samples the master sent to the node
        self.recv_from = 0  # barrier samples of the node that reached the master
        self.sent = 0  # as last reported by the node
        self.received = 0
        self.next_t: float | None = None
        self.t = -math.inf
        self.granted = -math.inf  # the last time granted to it
        self.reported = False
        # What the master put for it that its reports have not yet confirmed, in order:
        # (index of a sample in sent_to, or None for a grant on its own key; t; key; payload;
        # the grant riding on a sample). Resent after a lost link (the node keeps what it lacked).
        self.log: collections.deque[tuple[int | None, float, str, bytes, bytes | None]] = \
            collections.deque()
        self.resync = False  # the master's link was lost: the next report may ask for resends


class MasterClock(Coordinator):
    """The time master, in the emulator process.

    ``expected``: the nodes to wait for before t = 0 (at most ``start_timeout_s`` wall seconds,
    then the run starts with those present and the others join when they come). ``end_t``: the
    last instant granted; after it the master publishes the end. ``on_drop(node, t)`` /
    ``on_join(node, t)``: the emulator mutes / unmutes that node's modem.

    Grants are lazy: a node is granted the present only when it has a timer due now or just
    before the master puts the first sample addressed to it at this instant, so an agent that
    has nothing to do at an instant is not woken.
    """

    count_truth = True

    def __init__(self, bus: LockstepBus, keys: Keys, loop: LockstepLoop, *,
                 expected: Iterable[str], end_t: float = math.inf,
                 start_timeout_s: float = 60.0,
                 on_drop: Callable[[str, float], None] | None = None,
                 on_join: Callable[[str, float], None] | None = None,
                 progress_every_s: float | None = None) -> None:
        super().__init__(bus, keys, loop)
        self.expected = set(expected)
        self.end_t = end_t
        self.start_timeout_s = start_timeout_s
        self.on_drop, self.on_join = on_drop, on_join
        self.members: dict[str, _Member] = {}
        self.alive: set[str] = set()
        self.held: dict[str, list[Sample]] = {}
        self.started = False
        self.start_future: asyncio.Future[float] = loop.create_future()
        self.seq = 0
        self.t = 0.0
        self.dropped: list[tuple[str, float]] = []
        self.joined_late: list[tuple[str, float]] = []
        self.releases = 0
        self.discarded = 0
        self.resent = 0  # samples and grants put again after a lost link
        self.resent_in = 0  # resent samples of the nodes that it lacked
        self.link_losses = 0  # times its own link to the router was lost (a router restart)
        self._link_lost_wall: float | None = None  # since when (monotonic): the barrier waits
        self._resync_wall: float | None = None  # when it came back: who stays gone is dropped
        self._router_zids: list[str] = []
        self._pending: dict[str, float] = {}  # node -> when its token went (monotonic)
        self.truth_prefix = keys.sim_truth_all()[:-1]
        self.progress_every_s = (progress_every_s if progress_every_s is not None
                                 else max(1.0, min(end_t / 200, 5.0)))
        self._next_progress = 0.0
        self._t_open = time.monotonic()
        self._k_progress = keys.clock_progress()
        self._report_prefix = keys.clock_all()[:-2]
        self._alive = bus.subscribe_alive(keys.alive("*"))

    # counting (barrier samples, by the node of their key)
    def before_send(self, node: str) -> bytes | None:
        mem = self.members.get(node)
        if mem is not None and mem.granted < self.t:
            return self._grant_payload(node, mem, self.t)
        return None

    def on_sent(self, node: str, to_master: bool, key: str, payload: bytes,
                grant: bytes | None) -> None:
        mem = self.members.get(node)
        if mem is not None and not to_master:
            mem.log.append((mem.sent_to, self.t, key, payload, grant))
            mem.sent_to += 1

    def take_resent(self, sample: Sample, index: int) -> bool:
        route = lockstep_route(sample.key)
        mem = self.members.get(route[0]) if route is not None else None
        if mem is None or index < mem.recv_from:
            return False  # it arrived the first time (or its node is not in the barrier)
        if index > mem.recv_from:
            self.order_errors += 1
            log.error("lockstep: resent sample %d of %s, %d arrived", index, route, mem.recv_from)
        self.resent_in += 1
        return True

    def _resend(self, mem: _Member) -> None:
        """Put again what ``mem``'s node may lack (after a lost link): it keeps what it had not
        had (samples by index, grants by ``seq``), in the order first put."""
        for index, _t, key, payload, grant in mem.log:
            if index is None:
                self.bus.resend(key, payload, None)
            else:
                self.bus.resend(key, payload, RESENT + index.to_bytes(8, "big") + (grant or b""))
            self.resent += 1

    def on_arrived(self, sample: Sample) -> None:
        key = sample.key
        route = lockstep_route(key)
        if route is not None:
            node, to_master = route
            if not to_master:
                return
            mem = self.members.get(node)
            if mem is None:
                self.discarded += 1  # a dropped node's last words, or a node not in the run
                return
            mem.recv_from += 1
            self.held.setdefault(node, []).append(sample)
        elif (key.startswith(self._report_prefix) and key.endswith("/report")
              and is_concrete(key)):  # hsurf/f/clock/*/report is no node's report
            self._take_report(sample)

    def _grant_payload(self, node: str, mem: _Member, t: float, *, end: bool = False,
                       reason: str | None = None) -> bytes:
        self.seq += 1
        mem.granted = t
        if self.trace:
            print(f"{t!r} grant {node} {self.seq}", file=self.trace)
        return m.ClockGrant(t=t, seq=self.seq, sent=mem.sent_to, end=end, reason=reason).encode()

    def _grant(self, node: str, mem: _Member, t: float, *, end: bool = False,
               reason: str | None = None) -> None:
        key = self.keys.clock_grant(node)
        payload = self._grant_payload(node, mem, t, end=end, reason=reason)
        mem.log.append((None, t, key, payload, None))
        self.bus.put(key, payload)

    def _progress(self, t: float, *, end: bool = False, reason: str | None = None) -> None:
        events: list[Any] = sorted(
            [(tt, n, "dropped") for n, tt in self.dropped]
            + [(tt, n, "joined") for n, tt in self.joined_late])
        events = [[n, what, tt] for tt, n, what in events]
        g = m.ClockGrant(t=t, seq=self.seq, end=end, reason=reason,
                         truth=dict(sorted(self.truth.items())) if end else None,
                         events=events if end else None)
        self.bus.put(self._k_progress, g.encode())

    def _drop(self, node: str, now: float, why: str) -> None:
        self._pending.pop(node, None)
        if self.members.pop(node, None) is None:
            return
        self.held.pop(node, None)
        self.dropped.append((node, now))
        log.warning("lockstep: %s dropped from the barrier at t = %.3f s (%s)", node, now, why)
        if self.on_drop is not None:
            self.on_drop(node, now)

    def _take_report(self, s: Sample) -> None:
        try:
            r = m.decode(m.ClockReport, s.payload, s.key)
        except m.MessageError as e:
            log.warning("lockstep: bad clock report: %s", e)
            return
        now = self.t
        mem = self.members.get(r.node)
        if mem is None or mem.incarnation != r.incarnation:
            # A new incarnation joins; a known one we dropped comes back once its token is back
            # (its link was cut for longer than the lease), at the present.
            back = mem is None and self.started and r.node in self.alive
            if not (r.join or back):
                return  # a stale report of a dropped incarnation
            if mem is not None:
                self._drop(r.node, now, "restarted")
            self._pending.pop(r.node, None)  # its new token came: not a death to come
            mem = _Member(r.incarnation)
            mem.received = mem.sent_to = r.received
            mem.sent = mem.recv_from = r.sent
            self.members[r.node] = mem
            # In the fixed order (not that of the joins): the grants of one instant, and so
            # their seq numbers, are the same from run to run (HSURF_LOCKSTEP_TRACE diffs).
            self.members = dict(sorted(self.members.items(), key=lambda kv: node_rank(kv[0])))
            if self.started:
                self.joined_late.append((r.node, now))
                log.warning("lockstep: %s joins at t = %.3f s", r.node, now)
                if self.on_join is not None:
                    self.on_join(r.node, now)
                self._grant(r.node, mem, now, reason="join")  # tells it the present
            return
        if r.join:
            return  # a repeated join (it waited for the others): our answer is on its way
        repeat = (mem.reported and (r.sent, r.received, r.next_t, r.t)
                  == (mem.sent, mem.received, mem.next_t, mem.t))
        if r.sent != mem.recv_from and not (mem.resync or repeat):
            self.order_errors += 1
            log.error("lockstep: %s reports %d sent, %d arrived before the report", r.node,
                      r.sent, mem.recv_from)
        mem.sent, mem.received, mem.next_t, mem.t = r.sent, r.received, r.next_t, r.t
        mem.reported = True
        self.reports += 1
        lg = mem.log
        while lg and ((lg[0][0] is not None and lg[0][0] < r.received)
                      or (lg[0][0] is None and lg[0][1] < r.t)):
            lg.popleft()  # it has these (samples by count, grants by its time)
        if r.received < mem.sent_to and (mem.resync or repeat):
            # After a lost link, or the same report after a long wait: what we sent may be
            # lost. Resend; it keeps only what it lacks.
            self._resend(mem)
        if r.sent == mem.recv_from:
            mem.resync = False

    def _take_alive(self, now: float) -> None:
        while (s := self._alive.get_nowait()) is not None:
            try:
                node = self.keys.expect(s.key, "alive").node
            except KeyRejected:
                continue  # a wildcard token names no process
            assert node is not None
            if s.payload == b"+":
                self.alive.add(node)
                mem = self.members.get(node)
                if self._pending.pop(node, None) is not None and mem is not None:
                    # Its token went and came back: its link flapped, and what was in flight
                    # may be lost. It reports again, each side resends what the other lacks.
                    mem.resync = True
                    mem.reported = False
                continue
            self.alive.discard(node)
            if node in self.members and self._link_lost_wall is None:
                self._pending.setdefault(node, time.monotonic())

    def _check_pending(self, now: float) -> None:
        """Tokens gone: our own link lost (every remote token goes with it, a moment before
        Zenoh reports the router gone; or it came back to a new router), or the node's death,
        once the link is still up MASTER_GRACE_S later."""
        if not self._pending or self._link_lost_wall is not None:
            return
        routers = self._routers()
        if not routers or (self._router_zids and routers != self._router_zids):
            self._pending.clear()  # a router restart, not the nodes' deaths: the barrier waits
            self._link_lost_wall = time.monotonic()
            self.link_losses += 1
            log.warning("lockstep: lost the router at t = %.3f s; waiting for it", now)
            return
        wall = time.monotonic()
        for node, since in sorted(self._pending.items()):
            if wall - since > MASTER_GRACE_S:
                del self._pending[node]
                self._drop(node, now, "its liveliness token is gone")

    def _check_link(self, now: float) -> bool:
        """After a lost link: False while it is down; once back, every node must report again
        (each resends what we may lack, we resend what it may lack) and a node whose token
        stays gone for RESYNC_GRACE_S after that is dropped (it died meanwhile)."""
        if self._link_lost_wall is not None:
            if not self._link_up():
                return False
            self._link_lost_wall = None
            self._router_zids = self._routers()
            self._resync_wall = time.monotonic()
            self._pending.clear()  # who stays gone is dropped after RESYNC_GRACE_S, below
            log.warning("lockstep: the router is back at t = %.3f s: resynchronising", now)
            for mem in self.members.values():
                mem.resync = True
                mem.reported = False
        if self._resync_wall is not None and time.monotonic() - self._resync_wall > \
                RESYNC_GRACE_S:
            self._resync_wall = None
            for node in sorted(set(self.members) - self.alive):
                self._drop(node, now, "its liveliness token did not come back")
        return True

    def _settled(self, mem: _Member, now: float) -> bool:
        return (mem.reported and mem.received == mem.sent_to and mem.sent == mem.recv_from
                and (mem.next_t is None or mem.next_t > now))

    def on_idle(self, now: float, next_t: float | None) -> int:
        self._take_alive(now)
        self._check_pending(now)
        if not self._check_link(now):
            return IDLE
        if not self.started:
            waited = time.monotonic() - self._t_open
            if not self.expected <= set(self.members) and waited < self.start_timeout_s:
                return IDLE
            missing = sorted(self.expected - set(self.members))
            if missing:
                log.warning("lockstep: starting without %s (not up after %.0f s)",
                            ", ".join(missing), waited)
            self.started = True
            self.t = now
            self._router_zids = self._routers()
            for node, mem in sorted(self.members.items()):
                self._grant(node, mem, now)
            self._progress(now)
            self.start_future.set_result(now)
            return PROCEED
        for mem in self.members.values():
            if not self._settled(mem, now):
                return IDLE
        if self.held:
            held, self.held = self.held, {}
            for node in sorted(held, key=node_rank):
                for s in held[node]:
                    if self.trace:
                        print(f"{now!r} deliver {s.key} {hash(s.payload)}", file=self.trace)
                    self.bus.deliver(s)
            self.releases += 1
            return PROCEED
        t = next_t
        for mem in self.members.values():
            if mem.next_t is not None and (t is None or mem.next_t < t):
                t = mem.next_t
        if t is None:
            log.error("lockstep: nothing is scheduled anywhere at t = %.3f s: ending", now)
            self._end(now, "nothing scheduled")
            return PROCEED
        if t > self.end_t:
            self._end(now, "end")
            return PROCEED
        self.t = t
        self.grants += 1
        self.loop.set_time(t)
        for node, mem in self.members.items():
            # Exact time, as in LockstepLoop: a node is due at t only if its timer is at t.
            if mem.next_t is not None and mem.next_t <= t:
                self._grant(node, mem, t)
        if t >= self._next_progress:
            self._next_progress = t + self.progress_every_s
            self._progress(t)
        return PROCEED

    async def wait_nodes_gone(self, timeout_s: float) -> None:
        """After the end: keep our token (and the session) until the nodes have left, so that
        none of them takes the end for the master's death."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            while (s := self._alive.get_nowait()) is not None:
                node = s.key.rsplit("/", 1)[-1]
                (self.alive.add if s.payload == b"+" else self.alive.discard)(node)
            if not (self.alive & (self.expected | set(self.members))):
                return
            await asyncio.to_thread(time.sleep, 0.02)

    def _end(self, now: float, reason: str) -> None:
        for node, mem in sorted(self.members.items()):
            self._grant(node, mem, now, end=True, reason=reason)
        self._progress(now, end=True, reason=reason)
        self.finish(reason)


# -- the lockstep order in one process ---------------------------------------------------------


class _PhasedSelector(selectors.DefaultSelector):
    """When the loop is idle: deliver what the bus holds, else jump to the next timer."""

    def __init__(self) -> None:
        super().__init__()
        self.loop: LockstepOrderLoop | None = None

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        ready = super().select(0)
        loop = self.loop
        if ready or timeout == 0 or loop is None:
            return ready
        loop.on_idle()
        return []


class LockstepOrderLoop(LockstepLoop):
    """A :class:`LockstepLoop` for one process: time jumps to the next timer exactly (as the
    master grants it) once :class:`LockstepOrderBus` has nothing left to deliver."""

    def __init__(self, start: float = 0.0) -> None:
        sel = _PhasedSelector()
        asyncio.SelectorEventLoop.__init__(self, sel)
        sel.loop = self
        self._vt = float(start)
        self.allow_real_wait = False
        self.coordinator = None
        self._timer_seq = 0
        self.bus: LockstepOrderBus | None = None
        self.idle_waiters: list[asyncio.Future[None]] = []

    def on_idle(self) -> None:
        """Nothing is runnable and no timer is due: deliver what the bus holds (the nodes'
        samples of this instant), else wake the waiters of the instant's end, else move time
        to the next timer."""
        bus = self.bus
        if bus is not None and bus.release():
            return
        waiters, self.idle_waiters = self.idle_waiters, []
        if waiters:  # everything of this instant is done: wake those who waited for that
            for w in waiters:
                if not w.done():
                    w.set_result(None)
            return
        nxt = self.next_timer()
        if nxt is None:
            raise RuntimeError("virtual time deadlock: no timer is scheduled and nothing is "
                               "ready to run")
        self.set_time(nxt)

    def _run_once(self) -> None:
        """asyncio's iteration (``BaseEventLoop._run_once``: the same cancelled-timer clean-up,
        timeout, due timers and callbacks, in the same order) with :class:`_PhasedSelector`'s
        work called directly where asyncio would select with a non-zero timeout: no ``epoll``
        call per iteration when no file descriptor but the loop's own is registered (the
        in-process run). Same events in the same order as the selector path."""
        if self._debug or len(self._selector._fd_to_key) > 1:  # type: ignore[attr-defined]
            asyncio.base_events.BaseEventLoop._run_once(self)  # type: ignore[attr-defined]
            return
        sched, ready = self._drop_cancelled(), self._ready
        # asyncio's timeout: the selector is asked to wait (and so the idle work is done)
        # unless something is ready or a timer is due now (timeout 0).
        if not ready and not self._stopping and (
                not sched or min(max(0, sched[0]._when - self._vt), _MAX_TIMEOUT) != 0):
            self.on_idle()
        vt = self._vt
        self._run_due(sched, ready, vt + math.ulp(vt))  # = self._clock_resolution

    async def until_idle(self) -> None:
        """Return once everything due at the present instant has run and been delivered (the
        master's last instant: it grants ``end_t`` and waits until all is quiet there)."""
        fut: asyncio.Future[None] = self.create_future()
        self.idle_waiters.append(fut)
        await fut


class LockstepOrderBus(InProcessBus):
    """The in-process bus with the delivery order of the distributed lockstep run.

    Barrier samples are held and delivered when the loop is idle: first what the emulator sent
    the nodes (each node's in the order put), then, once the nodes have nothing left to do, what
    the nodes sent the emulator (Floater first, agents by number, each in the order put). Every
    other key is delivered at once. With :class:`LockstepOrderLoop` this is, event for event,
    what ``hsurf sim`` does across processes, so the two write the same files.
    """

    def __init__(self) -> None:
        super().__init__()
        # node -> [(sample, its subscribers)], in the order put
        self._to_node: dict[str, list[tuple[Sample, list[Any]]]] = {}
        self._to_master: dict[str, list[tuple[Sample, list[Any]]]] = {}
        self._routes: dict[str, tuple[str, bool] | None] = {}
        self._ranks: dict[str, tuple[int, int]] = {}

    def _rank(self, node: str) -> tuple[int, int]:
        r = self._ranks.get(node)
        if r is None:
            r = self._ranks[node] = node_rank(node)
        return r

    def _route(self, key: str) -> tuple[str, bool] | None:
        try:
            return self._routes[key]
        except KeyError:
            r = self._routes[key] = lockstep_route(key)
            return r

    def _hold(self, route: tuple[str, bool], sample: Sample) -> None:
        # A bad key raises at the put, as InProcessBus.put. The subscriber list is the bus's
        # cached one for the key (kept up to date in place by subscribe and close), so release
        # delivers to whoever subscribes then, without looking the key up again.
        subs = self._subscribers(sample.key)
        held = self._to_master if route[1] else self._to_node
        held.setdefault(route[0], []).append((sample, subs))

    def put(self, key: str, payload: bytes) -> None:
        route = self._route(key)
        if route is None:
            super().put(key, payload)
            return
        self._hold(route, Sample(key, payload))

    def publish(self, key: str, message: Any) -> None:
        route = self._route(key)
        if route is None:
            super().publish(key, message)
            return
        self._hold(route, Sample(key, None, message) if message.canonical()
                   else Sample(key, message.encode()))

    def release(self) -> bool:
        """Deliver what the emulator sent the nodes, else what the nodes sent the emulator (in
        :func:`node_rank` order, each node's in the order put); False when nothing is held."""
        held = self._to_node
        if held:
            self._to_node = {}
        else:
            held = self._to_master
            if not held:
                return False
            self._to_master = {}
        for node in sorted(held, key=self._rank) if len(held) > 1 else held:
            samples = held[node]
            self.published += len(samples)  # counted when delivered, as before
            for sample, subs in samples:
                for sub in subs:
                    sub.push(sample)
        return True


__all__ = ["EMULATOR", "EXIT_MASTER_GONE", "LOCKSTEP_PRIORITY", "LockstepBus", "LockstepLoop",
           "LockstepOrderBus", "LockstepOrderLoop", "MasterClock", "NodeClock", "lockstep_qos",
           "node_rank"]
