"""The Floater's polled TDMA scheduler, a pure state machine (paper Fig. 9).

For each active agent in turn: unicast ping -> the agent's modem answers -> the Floater's modem
reports the two-way travel time -> range -> range rate from this and the previous range of that
agent -> one broadcast with what every active agent needs -> next agent.

The scheduler does no I/O and reads no clock: the service calls ``start``, ``on_range``,
``on_ping_timeout`` and ``on_broadcast_done`` with the current time and executes the single
:class:`Action` each returns (a :class:`SendPing` or a :class:`SendBroadcast`, each with the
deadline by which its answer is due).

* A lost ping or answer is a timeout, not a crash. A range rate is only computed between two
  consecutive successful pings of that agent: across a gap the broadcast says "no rate"
  (``rate_across_gaps`` allows it, flagged in the telemetry).
* **Revisits.** ``miss_limit`` consecutive timeouts mark an agent inactive; an inactive agent
  that answers is admitted again at once. An inactive agent is probed (pinged once more) on the
  cycles ``k`` with ``k % every == 1``: ``every = probe_every`` (5) for an agent that answered
  before (it left, or a run of losses took it out: a dead agent costs a fifth of a slot a
  cycle), ``every = probe_unheard_every`` (2) for one the Floater never heard (its modem or
  process came up late, or it started out of reach). An agent that comes up after its first
  ``miss_limit`` pings is then pinged within ``probe_unheard_every`` cycles of coming up, and
  every cycle once it answers: on a lossless channel its own range comes before its no-range
  failsafe (``failsafe_cycles`` = 4 cycles, agent/failsafe.py) without the agent's workaround
  for a swarm it hears but is not ranged in (``failsafe_heard_cycles``, which covers the agents
  that answered before: ``miss_limit`` + 2 ``probe_every`` = 13 < 16 cycles).
  ``test_scheduler_revisits.py`` drives this with the agent's own failsafe (``CycleWatch``).
* **Busy refusals.** A ping the modem refused as busy (still in an earlier exchange, which it
  ends by its own timeout) is a timeout whose next ping waits ``busy_retry_s`` (1 s):
  ``on_ping_timeout(now, busy=True)``, counted in ``busy_retries``; without it every slot of a
  cycle went in a burst of refusals at one instant.
* **Status polls** (``poll_every`` > 0, the Floater on Micro-Modems): a Micro-Modem's ping
  answer carries no data, so an agent's whole status (heading, depth, flags; its 13-bit
  mini-packet after the answer holds only the command sequence, state and behaviour) comes by
  an uplink poll, a :class:`SendPoll` slot of its own at the start of every ``poll_every``-th
  cycle (cycles ``poll_every``, ``2 poll_every``, ...), and of every cycle while a command
  that went out awaits an active target's confirmation (its mini-packet was lost, or came
  before the agent applied it): one agent per poll, an agent that has not confirmed a pending
  command first, then the one whose whole status is oldest. Its window is the poll's cycle
  init (a ping's airtime), the agent's data packet of ``STATUS_BYTES``, ``2 r / c``, the
  turnaround, the guard and ``poll_latency_s`` (both modems' decoding and serial lines); the
  answer is ``on_poll_answer``, no answer by the deadline ``on_poll_timeout``. A poll slot needs the
  modem's uplink (``tx/poll``): 0, no polls, where the ping answer carries the whole status
  (the S2C's piggy-back message, the emulator's reply payload). docs/drivers.md has its cost.
* Slots follow the measured ranges: a ping's deadline is its airtimes and turnaround plus
  ``2 r / c`` for the range expected now (the last range grown by ``speed_bound_mps`` times its
  age) plus a guard, so a cycle is close to its physical minimum.
* After a timeout the broadcast is skipped unless an operator command is pending (there is no new
  range to send), which keeps dead agents from costing a full packet airtime each.
* A broadcast holds at most ``capacity(command)`` entries (12 without a command): the agent just
  ranged always, then the other agents whose current measurement has been broadcast the fewest
  times and then waited longest, so a swarm larger than one packet is carried
  over several broadcasts, fairly.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from common.acoustic import (
    PING_REPORT_MARGIN_S,
    STATUS_BYTES,
    Broadcast,
    BroadcastEntry,
    Command,
    broadcast_capacity,
)


@dataclass(frozen=True, slots=True)
class SchedulerConfig:
    agents: tuple[int, ...]
    sound_speed_mps: float = 1500.0
    ping_airtime_s: float = 0.0
    turnaround_s: float = 0.0
    data_airtime_s: float = 1.0
    data_airtime_per_byte_s: float = 0.0
    guard_s: float = 0.0
    max_range_m: float = 2000.0
    speed_bound_mps: float = 1.0
    miss_limit: int = 3
    probe_every: int = 5  # inactive agents heard before: probed every this many cycles
    probe_unheard_every: int = 2  # inactive agents never heard: probed every this many cycles
    busy_retry_s: float = 1.0  # the next ping after one the modem refused as busy waits this
    rate_across_gaps: bool = False
    command_repeats: int = 3
    # Host-side slack after the modem's listen window (common.acoustic.PING_REPORT_MARGIN_S):
    # the driver gives a ping up this long after its window, the scheduler as long again after.
    answer_margin_s: float = PING_REPORT_MARGIN_S
    poll_every: int = 0  # a status poll slot every this many cycles (0: none)
    poll_latency_s: float = 0.5  # a poll's decoding and serial lines beyond airtimes and travel
    # Entries younger than this are held back from broadcasts. 0 is the protocol of Fig. 9 (a
    # fresh range goes out in the broadcast right after its ping); ``paper-sim`` delay sets it
    # to (N - 1) slots so that each agent's range reaches it N seconds late, as in the paper's
    # own simulator ("1 s for each AUV", section 2.4).
    min_broadcast_age_s: float = 0.0

    def __post_init__(self) -> None:
        if not self.agents:
            raise ValueError("scheduler needs at least one agent id")
        if len(set(self.agents)) != len(self.agents):
            raise ValueError(f"agent ids {self.agents} repeat")
        if self.miss_limit < 1 or self.probe_every < 1 or self.probe_unheard_every < 1:
            raise ValueError("miss_limit, probe_every and probe_unheard_every must be >= 1")
        if self.poll_every < 0 or self.busy_retry_s < 0:
            raise ValueError("poll_every and busy_retry_s must be >= 0")


@dataclass(frozen=True, slots=True)
class SendPing:
    agent_id: int
    at: float  # when to send it (after the guard)
    deadline: float  # the scheduler gives up then, if the modem said nothing
    window_s: float = 0.0  # how long the modem should listen for the answer


@dataclass(frozen=True, slots=True)
class SendBroadcast:
    packet: Broadcast
    deadline: float


@dataclass(frozen=True, slots=True)
class SendPoll:
    """Poll ``agent_id`` for its whole status (an uplink: its modem asks its host for data)."""

    agent_id: int
    at: float
    deadline: float
    window_s: float = 0.0


Action = SendPing | SendBroadcast | SendPoll


@dataclass(slots=True)
class AgentSlot:
    """What the Floater knows of one agent."""

    agent_id: int
    active: bool = True
    t_meas: float | None = None
    range_m: float | None = None
    range_rate_mps: float | None = None
    rate_across_gap: bool = False
    seq: int = -1
    consecutive_misses: int = 0
    last_attempt_ok: bool = False
    attempts: int = 0
    successes: int = 0
    last_broadcast_t: float = -1e18
    times_sent: int = 0  # broadcasts that carried the current measurement
    status: object | None = None  # last StatusReply from its ping answer or a poll
    t_status: float | None = None
    t_polled: float | None = None  # when its last poll was answered (its whole status)


@dataclass
class TdmaScheduler:
    config: SchedulerConfig
    capacity: Callable[[Command | None], int] = broadcast_capacity
    slots: dict[int, AgentSlot] = field(init=False)
    cycle: int = field(init=False, default=0)
    cycle_start: float = field(init=False, default=0.0)
    last_cycle_s: float | None = field(init=False, default=None)
    broadcast_seq: int = field(init=False, default=0)
    timeouts: int = field(init=False, default=0)
    busy_retries: int = field(init=False, default=0)  # pings held back after a busy refusal
    polls: int = field(init=False, default=0)
    polls_answered: int = field(init=False, default=0)
    _queue: list[tuple[str, int]] = field(init=False, default_factory=list)
    _current: int | None = field(init=False, default=None)
    _polling: int | None = field(init=False, default=None)
    _commands: list[tuple[Command, int]] = field(init=False, default_factory=list)

    def __post_init__(self) -> None:
        self.slots = {a: AgentSlot(a) for a in self.config.agents}

    # -- commands -------------------------------------------------------------------------------
    def queue_command(self, command: Command) -> None:
        """Ride ``command`` in the next broadcasts until all targets confirm or repeats run out."""
        self._commands.append((command, self.config.command_repeats))

    def pending_commands(self) -> list[Command]:
        return [c for c, _ in self._commands]

    def _confirmed(self, command: Command) -> bool:
        targets = [
            s for s in self.slots.values()
            if s.active and (command.target == 0 or s.agent_id == command.target)
        ]
        if not targets:
            return False
        return all(
            s.status is not None and getattr(s.status, "cmd_seq", -1) == command.seq
            for s in targets
        )

    # -- the cycle ------------------------------------------------------------------------------
    def _build_cycle(self, now: float) -> None:
        if self._queue:
            return
        if self.cycle > 0:
            self.last_cycle_s = now - self.cycle_start
        self.cycle += 1
        self.cycle_start = now
        c = self.config
        active = [a for a, s in self.slots.items() if s.active]

        def probed(s: AgentSlot) -> bool:
            every = c.probe_every if s.successes else c.probe_unheard_every
            return not active or every == 1 or self.cycle % every == 1

        self._queue = [("ping", a) for a, s in self.slots.items() if s.active or probed(s)]
        # Routine polls from the poll_every-th cycle on: not before the first ranges (at start-up
        # the modems may not be connected yet, and the ranges matter first).
        if c.poll_every and active and (self.cycle % c.poll_every == 0
                                        or self._awaiting_confirmation()):
            self._queue.insert(0, ("poll", self._poll_choice()))

    def _unconfirmed(self, s: AgentSlot) -> bool:
        return any(cmd.target in (0, s.agent_id) and getattr(s.status, "cmd_seq", -1) != cmd.seq
                   for cmd, _ in self._commands)

    def _awaiting_confirmation(self) -> bool:
        """A pending command went out at least once and an active target has not confirmed it."""
        sent = [cmd for cmd, left in self._commands if left < self.config.command_repeats]
        return any(s.active and cmd.target in (0, s.agent_id)
                   and getattr(s.status, "cmd_seq", -1) != cmd.seq
                   for cmd in sent for s in self.slots.values())

    def _poll_choice(self) -> int:
        """The active agent to poll: one that has not confirmed a pending command first, then
        the one whose whole status is oldest (never polled first), then the lowest id."""
        best = min((s for s in self.slots.values() if s.active),
                   key=lambda s: (not self._unconfirmed(s),
                                  -1e18 if s.t_polled is None else s.t_polled, s.agent_id))
        return best.agent_id

    def _expected_range(self, slot: AgentSlot, now: float) -> float:
        if slot.range_m is None or slot.t_meas is None:
            return self.config.max_range_m
        grown = slot.range_m + self.config.speed_bound_mps * max(0.0, now - slot.t_meas)
        return min(self.config.max_range_m, grown)

    def ping_window(self, agent_id: int, now: float) -> float:
        """Airtimes + turnaround + 2 r / c for the range expected now + guard (+1 ms for ties)."""
        c = self.config
        r = self._expected_range(self.slots[agent_id], now)
        return 2 * c.ping_airtime_s + c.turnaround_s + 2 * r / c.sound_speed_mps + c.guard_s + 1e-3

    def ping_deadline(self, agent_id: int, now: float) -> float:
        """The window, the driver's margin, and as much again for its timeout to reach us."""
        return now + self.ping_window(agent_id, now) + 2 * self.config.answer_margin_s

    def poll_window(self, agent_id: int, now: float) -> float:
        """The cycle init (a ping's airtime), the agent's status packet, 2 r / c, turnaround,
        guard and the modems' decoding and serial lines (``poll_latency_s``)."""
        c = self.config
        r = self._expected_range(self.slots[agent_id], now)
        status = c.data_airtime_s + c.data_airtime_per_byte_s * STATUS_BYTES
        return (c.ping_airtime_s + c.turnaround_s + status + 2 * r / c.sound_speed_mps
                + c.guard_s + c.poll_latency_s)

    def _next_ping(self, now: float) -> SendPing | SendPoll:
        self._build_cycle(now)
        kind, agent_id = self._queue.pop(0)
        if kind == "poll":
            self._polling = agent_id
            self.polls += 1
            w = self.poll_window(agent_id, now)
            return SendPoll(agent_id, now, now + w + 2 * self.config.answer_margin_s, w)
        self._current = agent_id
        self.slots[agent_id].attempts += 1
        return SendPing(agent_id, now, self.ping_deadline(agent_id, now),
                        self.ping_window(agent_id, now))

    def start(self, now: float) -> Action:
        return self._next_ping(now)

    @property
    def polling(self) -> int | None:
        """The agent whose poll answer is awaited, if any."""
        return self._polling

    def on_poll_answer(self, now: float, agent_id: int, status: object) -> Action | None:
        """The whole status of ``agent_id`` arrived (its answer to an uplink poll): recorded;
        the next ping if it is the poll awaited now, None otherwise (a late answer)."""
        if not self.record_status(now, agent_id, status) or agent_id != self._polling:
            return None
        self._polling = None
        self.polls_answered += 1
        return self._next_ping(now + self.config.guard_s)

    def record_status(self, now: float, agent_id: int, status: object) -> bool:
        """Keep ``agent_id``'s whole status (a poll's answer) without ending anything; False if
        the agent is unknown."""
        s = self.slots.get(agent_id)
        if s is None or status is None:
            return False
        s.status, s.t_status, s.t_polled = status, now, now
        return True

    def on_poll_timeout(self, now: float) -> Action | None:
        """No answer to the poll by its deadline (or the modem refused it): the next ping."""
        if self._polling is None:
            return None
        self._polling = None
        return self._next_ping(now)

    @property
    def current(self) -> int | None:
        """The agent whose ping answer is awaited, if any."""
        return self._current

    def on_range(
        self, now: float, agent_id: int, range_m: float, t_meas: float, status: object = None
    ) -> Action | None:
        """The modem reported a range to ``agent_id`` measured at ``t_meas``.

        Returns None when it is a late answer to an earlier ping: its range is kept (it is real)
        and the scheduler goes on waiting for the agent it is pinging now.
        """
        if agent_id != self._current:
            self._record(agent_id, range_m, t_meas, status)
            return None
        self._current = None
        self._record(agent_id, range_m, t_meas, status)
        return self._broadcast(now, agent_id)

    def _record(self, agent_id: int, range_m: float, t_meas: float, status: object) -> None:
        s = self.slots.get(agent_id)
        if s is None:
            return
        if s.t_meas is not None and t_meas <= s.t_meas:
            return  # stale or duplicate
        if s.range_m is not None and s.t_meas is not None and (
            s.last_attempt_ok or self.config.rate_across_gaps
        ):
            s.range_rate_mps = (range_m - s.range_m) / (t_meas - s.t_meas)
            s.rate_across_gap = not s.last_attempt_ok
        else:
            s.range_rate_mps = None
            s.rate_across_gap = False
        s.range_m = range_m
        s.t_meas = t_meas
        s.seq = (s.seq + 1) % 4
        s.times_sent = 0
        s.successes += 1
        s.consecutive_misses = 0
        s.last_attempt_ok = True
        s.active = True
        if status is not None:
            s.status = status
            s.t_status = t_meas

    def on_ping_timeout(self, now: float, agent_id: int | None = None, *,
                        busy: bool = False) -> Action | None:
        """No answer by the deadline (or the modem reported a timeout); None if not current.

        ``busy``: the modem refused the ping as busy (still in an earlier exchange, which it
        ends by its own timeout): the next ping waits ``busy_retry_s`` instead of being refused
        too (a broadcast for a pending command still goes at once: the modem refuses it or
        sends it, and the ping after it waits its guard)."""
        aid = self._current if agent_id is None else agent_id
        if aid is None or aid != self._current:
            return None
        self._current = None
        s = self.slots[aid]
        self.timeouts += 1
        s.consecutive_misses += 1
        s.last_attempt_ok = False
        if s.consecutive_misses >= self.config.miss_limit:
            s.active = False
        if self._commands:
            return self._broadcast(now, None)
        if busy:
            self.busy_retries += 1
            return self._next_ping(now + self.config.busy_retry_s)
        return self._next_ping(now)

    def _broadcast(self, now: float, ranged: int | None) -> SendBroadcast:
        command = None
        # Drop commands that every target confirmed or whose repeats ran out.
        kept: list[tuple[Command, int]] = []
        for cmd, left in self._commands:
            if not self._confirmed(cmd) and left > 0:
                kept.append((cmd, left))
        self._commands = kept
        if self._commands:
            cmd, left = self._commands[0]
            command = cmd
            self._commands[0] = (cmd, left - 1)
        cap = self.capacity(command)
        hold = self.config.min_broadcast_age_s
        chosen: list[AgentSlot] = []
        if ranged is not None and self.slots[ranged].range_m is not None and hold <= 0:
            chosen.append(self.slots[ranged])
        others = sorted(
            (
                s for s in self.slots.values()
                if (s.agent_id != ranged or hold > 0) and s.active and s.range_m is not None
                and s.t_meas is not None and now - s.t_meas >= hold - 1e-6
            ),
            # Fewest repeats of its current measurement first, then longest unsent.
            key=lambda s: (s.times_sent, s.last_broadcast_t, s.agent_id),
        )
        chosen.extend(others[: max(0, cap - len(chosen))])
        entries = []
        for s in chosen:
            assert s.range_m is not None and s.t_meas is not None
            s.last_broadcast_t = now
            s.times_sent += 1
            entries.append(
                BroadcastEntry(
                    agent_id=s.agent_id,
                    seq=s.seq,
                    range_m=s.range_m,
                    range_rate_mps=s.range_rate_mps,
                    age_s=max(0.0, now - s.t_meas),
                )
            )
        packet = Broadcast(seq=self.broadcast_seq, entries=tuple(entries), command=command)
        self.broadcast_seq = (self.broadcast_seq + 1) % 256
        c = self.config
        airtime = c.data_airtime_s + c.data_airtime_per_byte_s * 64
        return SendBroadcast(packet, now + airtime + c.guard_s + 0.5)

    def on_broadcast_done(self, now: float) -> SendPing | SendPoll:
        """The broadcast left the modem (status idle): ping the next agent after the guard."""
        at = now + self.config.guard_s
        ping = self._next_ping(at)
        return ping

    # -- what operators see ---------------------------------------------------------------------
    def snapshot(self, now: float) -> dict[str, dict[str, object]]:
        out: dict[str, dict[str, object]] = {}
        for a, s in self.slots.items():
            out[str(a)] = {
                "active": s.active,
                "range_m": s.range_m,
                "range_rate_mps": s.range_rate_mps,
                "age_s": None if s.t_meas is None else now - s.t_meas,
                "success_rate": s.successes / s.attempts if s.attempts else None,
                "attempts": s.attempts,
                "successes": s.successes,
                "misses": s.consecutive_misses,
            }
        return out
