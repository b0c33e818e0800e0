"""The Floater's TDMA scheduler, driven by hand: ping, range, rate, broadcast, next agent."""

from __future__ import annotations

import pytest

from common.acoustic import PING_REPORT_MARGIN_S, Command, encode_broadcast
from floater.scheduler import SchedulerConfig, SendBroadcast, SendPing, TdmaScheduler


def sched(n: int = 3, **kw: object) -> TdmaScheduler:
    return TdmaScheduler(SchedulerConfig(agents=tuple(range(1, n + 1)), **kw))  # type: ignore[arg-type]


def ping(a: object) -> SendPing:
    assert isinstance(a, SendPing), a
    return a


def bcast(a: object) -> SendBroadcast:
    assert isinstance(a, SendBroadcast), a
    return a


def test_round_robin_and_range_rate_from_consecutive_ranges() -> None:
    s = sched(2)
    p = ping(s.start(0.0))
    assert p.agent_id == 1
    b = bcast(s.on_range(0.1, 1, 20.0, 0.05))
    assert [e.agent_id for e in b.packet.entries] == [1]
    assert b.packet.entries[0].range_rate_mps is None  # first range: no rate yet
    p = ping(s.on_broadcast_done(1.1))
    assert p.agent_id == 2
    bcast(s.on_range(1.2, 2, 10.0, 1.15))
    assert ping(s.on_broadcast_done(2.2)).agent_id == 1
    b = bcast(s.on_range(2.3, 1, 21.0, 2.25))
    e1 = next(e for e in b.packet.entries if e.agent_id == 1)
    assert e1.range_rate_mps == pytest.approx((21.0 - 20.0) / (2.25 - 0.05))
    assert e1.seq == 1
    assert encode_broadcast(b.packet)  # it fits the 64-byte codec
    assert {e.agent_id for e in b.packet.entries} == {1, 2}
    e2 = next(e for e in b.packet.entries if e.agent_id == 2)
    assert e2.age_s == pytest.approx(2.3 - 1.15)


def test_no_rate_across_a_gap_unless_asked() -> None:
    s = sched(1)
    ping(s.start(0.0))
    bcast(s.on_range(0.1, 1, 20.0, 0.05))
    ping(s.on_broadcast_done(1.1))
    nxt = ping(s.on_ping_timeout(4.0))  # lost: straight to the next ping, no broadcast
    assert nxt.agent_id == 1
    b = bcast(s.on_range(4.1, 1, 22.0, 4.05))
    assert b.packet.entries[0].range_rate_mps is None
    s2 = sched(1, rate_across_gaps=True)
    ping(s2.start(0.0))
    bcast(s2.on_range(0.1, 1, 20.0, 0.0))
    ping(s2.on_broadcast_done(1.1))
    ping(s2.on_ping_timeout(4.0))
    b = bcast(s2.on_range(4.1, 1, 22.0, 4.0))
    assert b.packet.entries[0].range_rate_mps == pytest.approx(0.5)
    assert s2.slots[1].rate_across_gap


def test_silent_agent_goes_inactive_is_probed_and_readmitted() -> None:
    # Never heard: probed as often as one heard before (test_scheduler_revisits.py has both).
    s = sched(2, miss_limit=2, probe_every=3, probe_unheard_every=3)
    t = 0.0
    a = s.start(t)
    seen: list[int] = []
    for _ in range(30):
        p = ping(a)
        seen.append(p.agent_id)
        t += 1.0
        if p.agent_id == 2:
            a = ping(s.on_ping_timeout(t))
            continue
        bcast(s.on_range(t, 1, 10.0, t - 0.01))
        t += 1.0
        a = s.on_broadcast_done(t)
    assert not s.slots[2].active
    # Active agent 1 every cycle; inactive agent 2 only on probe cycles.
    assert seen.count(1) > 2 * seen.count(2)
    assert seen.count(2) >= 3
    # Agent 2 answers a probe: admitted at once.
    while ping(a).agent_id != 2:
        bcast(s.on_range(t, 1, 10.0, t - 0.01))
        a = s.on_broadcast_done(t + 1.0)
        t += 2.0
    bcast(s.on_range(t, 2, 30.0, t - 0.02))
    assert s.slots[2].active


def test_slot_deadline_follows_the_measured_range() -> None:
    s = sched(2, ping_airtime_s=0.1, turnaround_s=0.05, guard_s=0.1, speed_bound_mps=0.0,
              max_range_m=1500.0)
    p = ping(s.start(0.0))
    assert p.window_s == pytest.approx(0.25 + 2 * 1500 / 1500 + 0.1, abs=2e-3)  # unknown: max
    # The driver's margin after the window, and as much again for its timeout to reach us.
    assert p.deadline == pytest.approx(p.window_s + 2 * PING_REPORT_MARGIN_S)
    bcast(s.on_range(0.3, 1, 15.0, 0.2))
    s.on_broadcast_done(1.3)
    bcast(s.on_range(1.6, 2, 750.0, 1.5))
    p = ping(s.on_broadcast_done(2.6))
    assert p.agent_id == 1
    assert p.at == pytest.approx(2.7)
    assert p.window_s == pytest.approx(0.25 + 2 * 15 / 1500 + 0.1, abs=2e-3)
    assert s.ping_window(2, 0.0) == pytest.approx(0.25 + 2 * 750 / 1500 + 0.1, abs=2e-3)


def test_large_swarm_is_carried_fairly_over_several_broadcasts() -> None:
    n = 30
    s = sched(n)
    t = 0.0
    a = s.start(t)
    counts = dict.fromkeys(range(1, n + 1), 0)
    last_seen = dict.fromkeys(range(1, n + 1), 0)
    worst_gap = 0
    for k in range(4 * n):
        p = ping(a)
        t += 0.1
        b = bcast(s.on_range(t, p.agent_id, 10.0 + p.agent_id, t))
        assert len(b.packet.entries) == min(12, k + 1)
        assert b.packet.entries[0].agent_id == p.agent_id
        for e in b.packet.entries:
            if k >= 2 * n:  # after the first cycles every agent has a range
                counts[e.agent_id] += 1
                worst_gap = max(worst_gap, k - last_seen[e.agent_id])
            last_seen[e.agent_id] = k
        t += 1.0
        a = s.on_broadcast_done(t)
    # Each broadcast carries 12 of 30: every agent about 12/30 of the time, none starved.
    assert max(counts.values()) - min(counts.values()) <= 3
    # Each measurement is repeated about 12 times per 30-broadcast cycle, soon after it is taken.
    assert min(counts.values()) >= 2 * 11
    assert worst_gap <= n


def test_command_rides_until_confirmed() -> None:
    from common.acoustic import StatusReply

    s = sched(1)
    cmd = Command(seq=7, target=0, op="stop")
    s.queue_command(cmd)
    ping(s.start(0.0))
    b = bcast(s.on_range(0.1, 1, 10.0, 0.05))
    assert b.packet.command == cmd
    ping(s.on_broadcast_done(1.1))
    ok = StatusReply(behaviour="heb-fencing", state="stopped", cmd_seq=7, heading_rad=0.0,
                     depth_m=1.0)
    b = bcast(s.on_range(1.2, 1, 10.0, 1.15, ok))
    assert b.packet.command is None
    assert s.pending_commands() == []


def test_late_answer_is_recorded_not_acted_on() -> None:
    s = sched(2)
    ping(s.start(0.0))
    nxt = ping(s.on_ping_timeout(3.0))
    assert nxt.agent_id == 2
    assert s.on_range(3.1, 1, 12.0, 2.9) is None
    assert s.slots[1].range_m == 12.0
    assert s.current == 2


def test_bad_config_refused() -> None:
    with pytest.raises(ValueError):
        SchedulerConfig(agents=())
    with pytest.raises(ValueError):
        SchedulerConfig(agents=(1, 1))


def test_paper_sim_delay_holds_fresh_ranges_back() -> None:
    s = sched(3, min_broadcast_age_s=2.0)
    ping(s.start(0.0))
    b = bcast(s.on_range(0.1, 1, 20.0, 0.05))
    assert b.packet.entries == ()  # agent 1's range is too fresh to go out yet
    ping(s.on_broadcast_done(1.1))
    b = bcast(s.on_range(1.2, 2, 10.0, 1.15))
    assert b.packet.entries == ()
    ping(s.on_broadcast_done(2.2))
    b = bcast(s.on_range(2.3, 3, 15.0, 2.25))
    assert [e.agent_id for e in b.packet.entries] == [1]  # 2.25 s old now
    assert b.packet.entries[0].age_s == pytest.approx(2.25)
