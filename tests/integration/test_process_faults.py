"""Process faults in the distributed simulation: the Floater process killed and restarted.

Real processes over Zenoh on loopback, at time scale 10 (docs/reliability.md).
"""

from __future__ import annotations

import asyncio
import signal
import time

from common import messages as m
from common.keys import Keys
from common.zenoh_bus import ZenohBus
from hsurf.launcher import Launcher, connect_endpoint
from tests.integration.test_distributed import FLEET, _alive_watch, _until, creds, topology

__all__ = ["topology"]  # the fixture, shared with test_distributed


async def test_floater_killed_and_restarted_rediscovers_its_agents(topology: Launcher) -> None:
    la = topology
    bus = await ZenohBus.open(mode="client", connect=[connect_endpoint(la.listen)],
                              config_json=creds(la, "observer"))
    try:
        alive: dict[str, bool] = {}
        watch = asyncio.create_task(_alive_watch(bus, alive))
        await _until(lambda: all(alive.get(n) for n in la.node_names()), 20, "every token")
        k = Keys(FLEET)
        fresh: dict[str, float] = {}  # agent id -> wall time of a fresh range in the schedule
        states: dict[str, set[str]] = {"agent1": set(), "agent2": set()}
        subs = [bus.subscribe(k.floater_schedule()),
                bus.subscribe([k.agent_telemetry("agent1"), k.agent_telemetry("agent2")])]

        async def read_sched() -> None:
            async for s in subs[0]:
                tel = m.decode(m.ScheduleTelemetry, s.payload)
                for a, v in tel.agents.items():
                    if v["active"] and v["range_m"] is not None and (v["age_s"] or 99) < 5:
                        fresh[a] = time.monotonic()

        async def read_tel() -> None:
            async for s in subs[1]:
                tel = m.decode(m.AgentTelemetry, s.payload)
                states[s.key.split("/")[-2]].add(tel.state)

        tasks = [asyncio.create_task(read_sched()), asyncio.create_task(read_tel()), watch]
        await _until(lambda: "1" in fresh and "2" in fresh, 30, "both agents ranged")
        victim = next(p for p in la.procs if p.name == "floater")
        victim.popen.send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        await _until(lambda: alive.get("floater") is False, 15, "the floater's token to vanish")
        # 40 simulated seconds without broadcasts: the agents' failsafe (30 s) takes over.
        await asyncio.sleep(4.0)
        args = victim.popen.args[3:]  # type: ignore[index]
        la.procs.remove(victim)
        la._spawn("floater", list(args))
        t_restart = time.monotonic()
        before = {a: set(v) for a, v in states.items()}
        for v in states.values():
            v.clear()
        fresh.clear()
        await _until(lambda: "1" in fresh and "2" in fresh, 30, "both agents ranged again")
        recovered_s = time.monotonic() - t_restart
        await _until(lambda: all("running" in s for s in states.values()), 20, "resumed")
        assert all("failsafe" in s for s in before.values()), before
        assert recovered_s < 20.0
        print(f"floater down {t_restart - t_kill:.1f} s wall; both agents ranged again "
              f"{recovered_s:.1f} s wall after the restart")
        for t in tasks:
            t.cancel()
    finally:
        await bus.close()


async def test_router_restarted_the_swarm_reconnects_and_goes_on(topology: Launcher) -> None:
    la = topology
    k = Keys(FLEET)
    fresh: dict[str, float] = {}

    async def watch_sched(bus: ZenohBus) -> None:
        async for s in bus.subscribe(k.floater_schedule()):
            tel = m.decode(m.ScheduleTelemetry, s.payload)
            for a, v in tel.agents.items():
                if v["active"] and v["range_m"] is not None and (v["age_s"] or 99) < 5:
                    fresh[a] = time.monotonic()

    async def observe(what: str) -> None:
        bus = await ZenohBus.open(mode="client", connect=[connect_endpoint(la.listen)],
                                  config_json=creds(la, "observer"))
        task = asyncio.create_task(watch_sched(bus))
        try:
            await _until(lambda: "1" in fresh and "2" in fresh, 40, what)
        finally:
            task.cancel()
            await bus.close()

    await observe("both agents ranged")
    router = next(p for p in la.procs if p.name == "router")
    router.popen.send_signal(signal.SIGKILL)
    router.popen.wait(timeout=10)
    await asyncio.sleep(2.0)
    la.procs.remove(router)
    t_restart = time.monotonic()
    la.start_router()
    fresh.clear()
    await observe("both agents ranged after the router restart")
    print(f"ranged again {time.monotonic() - t_restart:.1f} s wall after the router restart")
    assert all(p.popen.poll() is None for p in la.procs), [
        (p.name, p.popen.poll()) for p in la.procs]
