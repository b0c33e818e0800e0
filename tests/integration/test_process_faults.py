"""Process faults in the distributed simulation: the Floater process killed and restarted.

Real processes over Zenoh on loopback (docs/reliability.md): the Floater's death and restart on
lockstep virtual time (a behaviour: the same on an idle and a loaded machine), the router's on the
scaled clock (a network reconnection, which lockstep does not model).
"""

from __future__ import annotations

import asyncio
import json
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from common import messages as m
from common.config import load
from common.keys import Keys
from common.zenoh_bus import ZenohBus
from hsurf.launcher import Launcher, connect_endpoint, free_tcp_port, write_credentials
from tests.integration.test_distributed import FLEET, _alive_watch, _until, creds, scaled_topology

__all__ = ["scaled_topology"]  # the fixture, shared with test_distributed


@pytest.fixture
def lockstep_topology(tmp_path: Path) -> Iterator[Launcher]:
    """Router + emulator + floater + 2 agents on lockstep virtual time, secured, open-ended."""
    cfg = load(None, {"agents": 2, "duration_s": 100_000, "fleet": FLEET})
    la = Launcher(cfg, tmp_path, f"tcp/127.0.0.1:{free_tcp_port()}", time_scale=1.0,
                  clock="lockstep")
    la.zenoh_files = write_credentials(tmp_path / "zenoh", cfg.fleet, la.node_names())
    scen = tmp_path / "scenario.json"
    scen.write_text(json.dumps(cfg.to_dict()))
    la.start_router()
    la.start_services(scen, 0.0)
    try:
        yield la
    finally:
        la.stop_all(timeout_s=3.0)


async def test_floater_killed_and_restarted_rediscovers_its_agents(
        lockstep_topology: Launcher) -> None:
    # On lockstep virtual time, so that every duration below is simulated, whatever the load.
    la = lockstep_topology
    bus = await ZenohBus.open(mode="client", connect=[connect_endpoint(la.listen)],
                              config_json=creds(la, "observer"))
    try:
        alive: dict[str, bool] = {}
        watch = asyncio.create_task(_alive_watch(bus, alive))
        await _until(lambda: all(alive.get(n) for n in la.node_names()), 60, "every token")
        k = Keys(FLEET)
        now = [0.0]  # simulated time, from the master's clock/progress
        fresh: dict[str, float] = {}  # agent id -> simulated time of a fresh range
        states: dict[str, set[str]] = {"agent1": set(), "agent2": set()}
        subs = [bus.subscribe(k.floater_schedule()),
                bus.subscribe([k.agent_telemetry("agent1"), k.agent_telemetry("agent2")]),
                bus.subscribe(k.clock_progress())]

        async def read_sched() -> None:
            async for s in subs[0]:
                tel = m.decode(m.ScheduleTelemetry, s.payload)
                for a, v in tel.agents.items():
                    if v["active"] and v["range_m"] is not None and (v["age_s"] or 99) < 5:
                        fresh[a] = tel.t

        async def read_tel() -> None:
            async for s in subs[1]:
                tel = m.decode(m.AgentTelemetry, s.payload)
                states[s.key.split("/")[-2]].add(tel.state)

        async def read_clock() -> None:
            async for s in subs[2]:
                now[0] = max(now[0], m.decode(m.ClockGrant, s.payload).t)

        tasks = [asyncio.create_task(read_sched()), asyncio.create_task(read_tel()),
                 asyncio.create_task(read_clock()), watch]
        await _until(lambda: "1" in fresh and "2" in fresh, 60, "both agents ranged")
        victim = next(p for p in la.procs if p.name == "floater")
        victim.popen.send_signal(signal.SIGKILL)
        await _until(lambda: alive.get("floater") is False, 15, "the floater's token to vanish")
        t_kill = now[0]
        # 60 simulated seconds without broadcasts: the agents' failsafe (30 s) takes over. The
        # master dropped the Floater from the barrier, so the rest of the swarm goes on.
        await _until(lambda: now[0] >= t_kill + 60, 120, "60 simulated seconds")
        args = victim.popen.args[3:]  # type: ignore[index]
        la.procs.remove(victim)
        la._spawn("floater", list(args))
        before = {a: set(v) for a, v in states.items()}
        for v in states.values():
            v.clear()
        fresh.clear()
        await _until(lambda: alive.get("floater") is True, 60, "the floater's token back")
        t_restart = now[0]
        await _until(lambda: "1" in fresh and "2" in fresh, 120, "both agents ranged again")
        await _until(lambda: all("running" in s for s in states.values()), 120, "resumed")
        assert all("failsafe" in s for s in before.values()), before
        recovered_s = max(fresh.values()) - t_restart
        assert recovered_s < 60.0, recovered_s  # simulated seconds: a TDMA cycle or two
        print(f"both agents ranged again {recovered_s:.1f} simulated s after the restart")
        for t in tasks:
            t.cancel()
    finally:
        await bus.close()


async def test_router_restarted_the_swarm_reconnects_and_goes_on(
        scaled_topology: Launcher) -> None:
    la = scaled_topology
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
