"""The scheduler's revisit policy and busy backoff, driven by hand (no bus, no clock).

The revisit test runs the pure scheduler against the agent's own failsafe core
(``agent.failsafe.CycleWatch``) on a lossless channel: an agent whose modem comes up late (its
first pings lost) must get its own range before its no-range failsafe (``failsafe_cycles`` = 4
of the cycle it estimates) fires, without the agent's workaround for a Floater it hears but
is not ranged by (``failsafe_heard_cycles``). The old policy (probed every 5 cycles like an agent
heard before) let it fire.
"""

from __future__ import annotations

import pytest

from agent.failsafe import CycleWatch
from common.acoustic import Command
from floater.scheduler import SchedulerConfig, SendBroadcast, SendPing, TdmaScheduler

POOL = {"ping_airtime_s": 0.15, "turnaround_s": 0.1, "guard_s": 0.2, "data_airtime_s": 1.0,
        "max_range_m": 300.0}


def ping(a: object) -> SendPing:
    assert isinstance(a, SendPing), a
    return a


def test_busy_refusal_holds_the_next_ping_back() -> None:
    s = TdmaScheduler(SchedulerConfig(agents=(1, 2)))
    p = ping(s.start(0.0))
    nxt = ping(s.on_ping_timeout(0.5, p.agent_id, busy=True))
    assert nxt.at == pytest.approx(0.5 + s.config.busy_retry_s)
    assert nxt.deadline == pytest.approx(s.ping_deadline(nxt.agent_id, nxt.at))
    assert s.busy_retries == 1
    plain = ping(s.on_ping_timeout(2.0, nxt.agent_id))  # a plain timeout: at once
    assert plain.at == 2.0 and s.busy_retries == 1
    # A pending command still goes out at once (the broadcast is not a ping).
    s.queue_command(Command(seq=1, target=0, op="stop"))
    assert isinstance(s.on_ping_timeout(3.0, plain.agent_id, busy=True), SendBroadcast)


def _probes(s: TdmaScheduler, silent: int, cycles: int) -> list[int]:
    """Cycles in which ``silent`` was pinged, every other agent answering."""
    t, a, out = 0.0, s.start(0.0), []
    while s.cycle <= cycles:
        p = ping(a)
        t += 1.0
        if p.agent_id == silent:
            out.append(s.cycle)
            a = s.on_ping_timeout(t)
            continue
        s.on_range(t, p.agent_id, 10.0, t - 0.01)
        t += 1.0
        a = s.on_broadcast_done(t)
    return out


def test_never_heard_agents_are_revisited_sooner_than_agents_heard_before() -> None:
    c = SchedulerConfig(agents=(1, 2, 3), miss_limit=3, probe_every=5, probe_unheard_every=2)
    never = _probes(TdmaScheduler(c), silent=3, cycles=20)
    assert never == [1, 2, 3, 5, 7, 9, 11, 13, 15, 17, 19]  # 3 misses, then every 2 cycles
    heard = TdmaScheduler(c)
    heard.slots[3].successes = 1  # it answered once, long ago
    assert _probes(heard, silent=3, cycles=20) == [1, 2, 3, 6, 11, 16]
    with pytest.raises(ValueError):
        SchedulerConfig(agents=(1,), probe_unheard_every=0)


def _late_agent_fires(n: int, t_up: float, unheard_every: int) -> bool:
    """A lossless channel (every agent at 50 m); agent ``n`` comes up at ``t_up``. True if its
    no-range failsafe (the defaults: 4 cycles, 30 s floor; no heard workaround) fires before its
    first own range reaches it."""
    s = TdmaScheduler(SchedulerConfig(agents=tuple(range(1, n + 1)),
                                      probe_unheard_every=unheard_every, **POOL))  # type: ignore[arg-type]
    watch = CycleWatch(n)
    answer = 2 * 0.15 + 0.1 + 2 * 50 / 1500
    t, a = 0.0, s.start(0.0)
    while t < t_up + 1000.0:
        if isinstance(a, SendPing):
            t = max(t, a.at)
            if a.agent_id != n or t >= t_up:
                t += answer
                a = s.on_range(t, a.agent_id, 50.0, t - 0.1)
            else:
                t += a.window_s + s.config.answer_margin_s  # the driver's timeout
                a = s.on_ping_timeout(t)
            continue
        assert isinstance(a, SendBroadcast)
        t += s.config.data_airtime_s
        if t >= t_up:
            ids = [e.agent_id for e in a.packet.entries]
            if t - t_up > watch.timeout_s(30.0, 4.0):
                return True
            if n in ids:
                return False
            watch.on_broadcast(t, ids)
        a = s.on_broadcast_done(t)
    raise AssertionError("never ranged")


@pytest.mark.parametrize("n", [10, 20, 30])
def test_a_late_agent_is_ranged_before_its_failsafe_fires(n: int) -> None:
    # Every phase of the first 10 cycles or so (a slot is about 1.7 s).
    starts = [3.0 + 0.137 * n * k for k in range(120)]
    assert not [t for t in starts if _late_agent_fires(n, t, unheard_every=2)]
    # The old policy: probed every 5 cycles, as an agent heard before.
    assert [t for t in starts if _late_agent_fires(n, t, unheard_every=5)]
