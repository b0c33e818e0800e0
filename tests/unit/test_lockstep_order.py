"""The pure parts of lockstep (common/lockstep.py): which keys the barrier counts, their QoS,
the inbox's inclusion rule, and the delivery order of the one-process lockstep bus."""

from __future__ import annotations

import asyncio

import zenoh

from common.bus import validate_keyexpr
from common.clock import VirtualClock, run_on
from common.keys import Keys, lockstep_route
from common.lockstep import (
    LOCKSTEP_PRIORITY,
    LockstepOrderBus,
    LockstepOrderLoop,
    _includes,
    lockstep_qos,
    node_rank,
)

K = Keys("t")


def test_barrier_keys_are_the_simulated_interactions_and_nothing_else() -> None:
    assert lockstep_route(K.modem_tx("agent3", "reply")) == ("agent3", True)
    assert lockstep_route(K.vehicle_cmd("agent1")) == ("agent1", True)
    assert lockstep_route(K.modem_rx("floater", "range")) == ("floater", False)
    assert lockstep_route(K.modem_status("agent2")) == ("agent2", False)
    assert lockstep_route(K.vehicle_state("agent2")) == ("agent2", False)
    for key in (K.sim_truth("agent1"), K.agent_telemetry("agent1"), K.operator_command(),
                K.clock_report("agent1"), K.clock_grant("agent1"), K.clock_progress(),
                K.sim_fault(), "hsurf/t/modem/*/tx/ping", "other/t/modem/agent1/tx/ping"):
        assert lockstep_route(key) is None, key


def test_one_priority_for_every_key_and_no_loss_but_telemetry() -> None:
    keys = [K.modem_tx("floater", "ping"), K.modem_rx("agent1", "broadcast"),
            K.vehicle_cmd("agent1"), K.sim_truth("agent1"), K.clock_grant("agent1"),
            K.clock_report("agent1"), K.clock_progress(), K.operator_ack()]
    for key in keys:
        q = lockstep_qos(key)
        assert q.priority == LOCKSTEP_PRIORITY and q.congestion_control == \
            zenoh.CongestionControl.BLOCK, key
        assert q.express is False, key  # one queue, batched: FIFO across keys, cheap puts
    tel = lockstep_qos(K.agent_telemetry("agent1"))
    assert tel.priority == LOCKSTEP_PRIORITY and tel.express is False
    assert tel.congestion_control == zenoh.CongestionControl.DROP


def test_the_inbox_serves_exactly_what_it_includes() -> None:
    inbox = validate_keyexpr(K.lockstep_inbox("agent1"))
    for key in (K.modem_rx("agent1", "broadcast"), K.vehicle_state("agent1"),
                K.clock_grant("agent1"), "hsurf/t/modem/agent1/rx/*"):
        assert _includes(inbox, validate_keyexpr(key)), key
    for key in (K.modem_rx("agent2", "broadcast"), K.sim_truth("agent1"), "hsurf/t/**",
                "hsurf/t/*/*/rx/broadcast"):
        assert not _includes(inbox, validate_keyexpr(key)), key
    master = validate_keyexpr(K.lockstep_inbox(None))
    assert _includes(master, validate_keyexpr(K.modem_tx_all()))
    assert _includes(master, validate_keyexpr(K.vehicle_cmd_all()))
    assert node_rank("floater") < node_rank("agent2") < node_rank("agent10")


def test_one_process_lockstep_order_nodes_first_then_the_emulator_in_node_order() -> None:
    loop = LockstepOrderLoop(0.0)
    bus = loop.bus = LockstepOrderBus()
    clock = VirtualClock(loop)
    got: list[tuple[float, str]] = []

    async def main() -> None:
        to_master = bus.subscribe([K.modem_tx_all(), K.vehicle_cmd_all()])
        to_agent = bus.subscribe(K.lockstep_inbox("agent1"))
        truth = bus.subscribe(K.sim_truth_all())
        bus.put(K.vehicle_cmd("agent2"), b"a2")  # held until the loop is idle
        bus.put(K.modem_tx("floater", "ping"), b"f")
        bus.put(K.vehicle_state("agent1"), b"s1")
        bus.put(K.sim_truth("agent1"), b"x")  # not a barrier key: delivered at once
        assert truth.get_nowait() is not None and to_agent.get_nowait() is None
        await clock.sleep(0.0)
        for sub in (to_agent, to_master, to_master):
            s = await sub.get()
            got.append((clock.now(), s.key))
        await clock.sleep(1.5)
        got.append((clock.now(), "woke"))

    run_on(loop, main())
    # The emulator's samples reach the nodes first; the nodes' reach the emulator Floater first;
    # all at t = 0; then time jumps exactly to the next timer.
    assert got == [(0.0, K.vehicle_state("agent1")), (0.0, K.modem_tx("floater", "ping")),
                   (0.0, K.vehicle_cmd("agent2")), (1.5, "woke")]


def test_timers_run_at_their_exact_time_and_ties_in_the_order_scheduled() -> None:
    # asyncio breaks ties of its timer heap by the heap's history, and VirtualTimeLoop runs
    # together timers within 1 ns: either way a timer more (an observer's) could reorder or
    # move the services' ones. The lockstep loops order timers by (time, order scheduled) and
    # run each at its own time exactly.
    import random

    loop = LockstepOrderLoop(0.0)
    loop.bus = LockstepOrderBus()
    rng = random.Random(1)
    whens = [rng.choice([0.5, 1.0, 1.5, 0.1 + 0.2, 0.3]) for _ in range(200)]
    ran: list[tuple[int, float]] = []

    async def main() -> None:
        for i, w in enumerate(whens):
            loop.call_at(w, lambda i=i: ran.append((i, loop.time())))
            if i % 7 == 0:  # cancelled timers in between reshape the heap
                loop.call_at(w, lambda: None).cancel()
        await asyncio.sleep(2.0)

    run_on(loop, main())
    expected = sorted(range(len(whens)), key=lambda i: (whens[i], i))
    assert [i for i, _ in ran] == expected
    assert all(t == whens[i] for i, t in ran)  # 0.3 and 0.1 + 0.2 each at its own time
