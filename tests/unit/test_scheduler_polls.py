"""Status polls in the TDMA schedule (``poll_every``): a slot of their own, driven by hand."""

from __future__ import annotations

import pytest

from common.acoustic import STATUS_BYTES, Command, StatusReply
from floater.scheduler import SchedulerConfig, SendBroadcast, SendPing, SendPoll, TdmaScheduler

POOL = {"ping_airtime_s": 0.15, "turnaround_s": 0.1, "guard_s": 0.2, "data_airtime_s": 1.0,
        "data_airtime_per_byte_s": 0.01, "max_range_m": 300.0, "speed_bound_mps": 0.0}


def status(cmd_seq: int = 0) -> StatusReply:
    return StatusReply(behaviour="heb-fencing", state="running", cmd_seq=cmd_seq,
                       heading_rad=1.0, depth_m=1.5, flags=1)


def cycle(s: TdmaScheduler, t: float, a: object) -> tuple[float, object, list[object]]:
    """Answer every ping and poll of one cycle; return the time, the next action, the actions."""
    seen: list[object] = []
    c = s.cycle
    while s.cycle == c or not seen:
        seen.append(a)
        t += 0.5
        if isinstance(a, SendPoll):
            a = s.on_poll_answer(t, a.agent_id, status())
        elif isinstance(a, SendPing):
            assert isinstance(s.on_range(t, a.agent_id, 30.0, t - 0.1), SendBroadcast)
            a = s.on_broadcast_done(t + 1.0)
        else:
            raise AssertionError(a)
    return t, a, seen


def test_no_polls_unless_asked() -> None:
    s = TdmaScheduler(SchedulerConfig(agents=(1, 2), **POOL))  # type: ignore[arg-type]
    t, a = 0.0, s.start(0.0)
    for _ in range(5):
        t, a, seen = cycle(s, t, a)
        assert not any(isinstance(x, SendPoll) for x in seen)


def test_a_poll_slot_every_poll_every_cycles_round_robin() -> None:
    s = TdmaScheduler(SchedulerConfig(agents=(1, 2, 3), poll_every=2, **POOL))  # type: ignore[arg-type]
    t, a = 0.0, s.start(0.0)
    polled = []
    for k in range(1, 9):
        t, a, seen = cycle(s, t, a)
        polls = [x for x in seen if isinstance(x, SendPoll)]
        assert len(polls) == (1 if k % 2 == 0 else 0), (k, seen)
        if polls:
            assert seen[0] is polls[0]  # the poll opens its cycle, before the pings
            polled.append(polls[0].agent_id)
        assert [x.agent_id for x in seen if isinstance(x, SendPing)] == [1, 2, 3]
    assert polled == [1, 2, 3, 1]  # the oldest whole status first
    assert (s.polls, s.polls_answered) == (4, 4)
    assert s.slots[1].status == status()


def test_poll_window_and_timeout() -> None:
    s = TdmaScheduler(SchedulerConfig(agents=(1, 2), poll_every=1, **POOL))  # type: ignore[arg-type]
    p = s.start(0.0)
    assert isinstance(p, SendPoll) and p.agent_id == 1
    c = s.config
    want = (0.15 + 0.1 + 1.0 + 0.01 * STATUS_BYTES + 2 * 300 / 1500 + 0.2 + c.poll_latency_s)
    assert p.window_s == pytest.approx(want)
    assert p.deadline == pytest.approx(p.window_s + 2 * c.answer_margin_s)
    nxt = s.on_poll_timeout(p.deadline)
    assert isinstance(nxt, SendPing) and nxt.agent_id == 1
    assert s.on_poll_timeout(p.deadline + 1) is None  # nothing awaited
    # A late answer is kept, and ends nothing.
    assert s.on_poll_answer(p.deadline + 1, 1, status(5)) is None
    assert s.slots[1].status == status(5) and s.current == 1


def test_an_agent_that_has_not_confirmed_a_command_is_polled_first() -> None:
    s = TdmaScheduler(SchedulerConfig(agents=(1, 2, 3), poll_every=1, **POOL))  # type: ignore[arg-type]
    t, a = 0.0, s.start(0.0)
    t, a, _ = cycle(s, t, a)  # agent 1 polled (every cycle); all ranged
    s.slots[1].status = status(9)
    s.slots[3].status = status(9)
    s.queue_command(Command(seq=9, target=0, op="stop"))
    assert isinstance(a, SendPoll) and a.agent_id == 2
    # Its poll answer confirms it: the command no longer rides the broadcasts.
    nxt = s.on_poll_answer(t + 1.0, 2, status(9))
    assert isinstance(nxt, SendPing)
    b = s.on_range(t + 2.0, nxt.agent_id, 30.0, t + 1.9)
    assert isinstance(b, SendBroadcast) and b.packet.command is None


def test_a_command_awaiting_confirmation_opens_each_cycle_with_a_poll() -> None:
    s = TdmaScheduler(SchedulerConfig(agents=(1, 2), poll_every=100, **POOL))  # type: ignore[arg-type]
    t, a, seen = cycle(s, 0.0, s.start(0.0))
    t, a, seen = cycle(s, t, a)
    assert not any(isinstance(x, SendPoll) for x in seen)  # cycles 1, 2: none due
    s.queue_command(Command(seq=4, target=2, op="stop"))
    t, a, seen = cycle(s, t, a)  # cycle 3 broadcasts it; agent 2's status says 0
    assert not any(isinstance(x, SendPoll) for x in seen)  # not sent when cycle 3 began
    assert isinstance(a, SendPoll) and a.agent_id == 2  # cycle 4 asks agent 2 first
    nxt = s.on_poll_answer(t + 1.0, 2, status(4))  # it applied it
    t, a, seen = cycle(s, t + 1.0, nxt)
    t, a, seen = cycle(s, t, a)
    assert not any(isinstance(x, SendPoll) for x in seen)  # confirmed: no more polls
    assert s.pending_commands() == []
