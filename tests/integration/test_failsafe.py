"""Agent failsafes under virtual time, with faults injected in the emulator (docs/reliability.md).

Every figure of the failsafe rows of ``docs/reliability.md`` comes from these tests.
"""

from __future__ import annotations

import asyncio
from typing import Any

import msgpack
import pytest

from common import acoustic
from common import messages as m
from common.bus import BusClosed
from common.clock import VirtualClock, run_on
from common.config import ConfigError, load
from common.keys import Keys
from hsurf.simulation import Swarm, in_process, run_scenario


def _run(cfg: Any, probe_node: str = "agent1", inject: Any = None) -> tuple[Swarm, dict]:
    """Run ``cfg``, recording agent1's vehicle commands, status replies and telemetry."""
    loop, bus = in_process()  # the default order, that of hsurf run and hsurf sim
    clock = VirtualClock(loop)
    swarm = Swarm.build(cfg, bus, clock)
    keys = Keys(cfg.fleet)
    seen: dict[str, list] = {"cmd": [], "status": [], "tel": []}
    sub = bus.subscribe([keys.vehicle_cmd(probe_node), keys.modem_tx(probe_node, "reply"),
                         keys.agent_telemetry(probe_node)])

    def take(s: Any) -> None:
            if s.key.endswith("/cmd"):
                seen["cmd"].append(m.decode(m.VehicleCommand, s.payload))
            elif s.key.endswith("/reply"):
                rp = m.decode(m.ReplyPayload, s.payload)
                seen["status"].append((rp.t, acoustic.decode(rp.payload)))
            else:
                seen["tel"].append(m.decode(m.AgentTelemetry, s.payload))

    async def probe() -> None:
        try:
            while (s := await sub.get_timeout(1e6)) is not None:
                take(s)
        except BusClosed:
            pass

    async def main() -> None:
        task = asyncio.create_task(probe())
        extra = asyncio.create_task(inject(bus, clock, keys)) if inject else None
        await swarm.run(cfg.duration_s)
        while (s := sub.get_nowait()) is not None:
            take(s)
        sub.close()
        await asyncio.wait_for(task, 5.0)
        if extra is not None:
            await asyncio.wait_for(extra, 5.0)

    run_on(loop, main())
    return swarm, seen


def test_blackout_enters_failsafe_surfaces_and_resumes() -> None:
    cfg = load(None, {"agents": 2, "duration_s": 320, "output.figure": False,
                      "faults": [{"kind": "blackout", "start_s": 100.0, "end_s": 200.0}]})
    swarm, seen = _run(cfg)
    a1 = swarm.agents[0]
    (t_in, s_in, why), (t_out, s_out, _) = a1.failsafe_log
    assert (s_in, why, s_out) == ("failsafe", "no_range", "running")
    # Entered within one tick of the timeout after the last range before the blackout ...
    assert 100.0 + 30.0 - 3.0 < t_in <= 100.0 + 30.0 + 1.0 + 1e-6
    # ... and resumed on the first range after it (one 2-agent TDMA cycle, ~2.1 s).
    assert 200.0 < t_out < 200.0 + 5.0
    during = [c for c in seen["cmd"] if t_in <= c.t < t_out]
    assert during and all(c.surge_n == 0.0 and c.depth_m == 0.0 for c in during)
    after = [c for c in seen["cmd"] if t_out + 1.0 < c.t < cfg.duration_s - 1.0]
    assert after and all(c.surge_n == 0.5 and c.depth_m == 1.0 for c in after)
    states = {type(p).__name__ + ":" + p.state for t, p in seen["status"] if t_in <= t < t_out}
    assert states == {"StatusReply:failsafe"}
    tel = [x for x in seen["tel"] if t_in <= x.t < t_out]
    assert tel and all(x.state == "failsafe" and x.failsafe == "no_range" for x in tel)
    assert tel[-1].range_age_s > 30.0
    # The agent ran again after the blackout: fenced, ranging.
    assert a1.state in ("running", "stopped")
    assert a1.updates > 80


def test_failsafe_stop_action_holds_depth_and_timeout_zero_is_off() -> None:
    faults = [{"kind": "mute", "nodes": ["agent1"], "start_s": 50.0, "end_s": 150.0}]
    cfg = load(None, {"agents": 1, "duration_s": 200, "output.figure": False, "faults": faults,
                      "controller.failsafe_action": "stop",
                      "controller.failsafe_timeout_s": 10.0})
    swarm, seen = _run(cfg)
    (t_in, _, why), (t_out, _, _) = swarm.agents[0].failsafe_log
    assert why == "no_range" and 59.0 < t_in < 62.0 and 150.0 < t_out < 153.0
    during = [c for c in seen["cmd"] if t_in <= c.t < t_out]
    assert during and all(c.surge_n == 0.0 and c.depth_m == 1.0 for c in during)
    off = load(None, {"agents": 1, "duration_s": 200, "output.figure": False, "faults": faults,
                      "controller.failsafe_timeout_s": 0})
    assert run_scenario(off).swarm.agents[0].failsafe_log == []


def test_abort_radius_surfaces_whatever_the_behaviour_says() -> None:
    # RVB fencing on a 30 m circle with a 12 m abort radius: the agent must cross 12 m.
    cfg = load(None, {"agents": 1, "duration_s": 300, "behaviour": "rvb-fencing",
                      "output.figure": False, "controller.abort_radius_m": 12.0})
    swarm, seen = _run(cfg)
    a1 = swarm.agents[0]
    assert a1.failsafe_log[0][1:] == ("failsafe", "abort_radius")
    assert a1.state == "failsafe" and a1.failsafe == "abort_radius"  # latched
    t_in = a1.failsafe_log[0][0]
    after = [c for c in seen["cmd"] if c.t >= t_in]
    assert after and all(c.surge_n == 0.0 and c.depth_m == 0.0 for c in after)
    assert seen["tel"][-1].failsafe == "abort_radius"


def test_operator_start_leaves_a_latched_failsafe() -> None:
    cfg = load(None, {"agents": 1, "duration_s": 200, "output.figure": False,
                      "controller.abort_radius_m": 12.0, "behaviour": "rvb-fencing"})

    async def start_later(bus: Any, clock: Any, keys: Keys) -> None:
        await clock.sleep(120.0)
        # Let it run out beyond the radius again: a start re-arms, the radius re-latches.
        bus.put(keys.operator_command(), m.OperatorCommand(t=clock.now(), op="start").encode())

    swarm, _ = _run(cfg, inject=start_later)
    log = swarm.agents[0].failsafe_log
    assert log[0][0] < 120.0
    assert swarm.agents[0].failsafe_entries["abort_radius"] >= 1


@pytest.mark.parametrize(("field", "value"), [
    ("controller.failsafe_timeout_s", -1.0), ("controller.failsafe_action", "sink"),
    ("controller.abort_radius_m", "far"),
])
def test_failsafe_config_is_validated(field: str, value: Any) -> None:
    with pytest.raises(ConfigError) as e:
        load(None, {field: value})
    assert e.value.field == field


def test_run_time_fault_over_the_bus() -> None:
    cfg = load(None, {"agents": 1, "duration_s": 150, "output.figure": False})

    async def inject(bus: Any, clock: Any, keys: Keys) -> None:
        await clock.sleep(40.0)
        bus.put(keys.sim_fault(), msgpack.packb({"kind": "blackout", "start_s": 40.0,
                                                 "end_s": 100.0}))
        bus.put(keys.sim_fault(), b"\xc1 junk")

    swarm, _ = _run(cfg, inject=inject)
    assert swarm.emulator.errors.counts == {"bad_fault": 1}
    assert [e[1] for e in swarm.agents[0].failsafe_log] == ["failsafe", "running"]


def test_clock_jump_of_the_agent_modem_is_survived() -> None:
    cfg = load(None, {"agents": 1, "duration_s": 200, "output.figure": False,
                      "faults": [{"kind": "clock_jump", "nodes": ["agent1"], "jump_s": 20.0,
                                  "start_s": 60.0, "end_s": 120.0}]})
    swarm, _ = _run(cfg)
    a1 = swarm.agents[0]
    assert sum(a1.errors.counts.values()) == 0
    assert a1.failsafe_log == []
    assert a1.updates > 100  # kept ranging (a new measurement dated 20 s late is still new)


def test_single_range_outliers_do_not_trip_the_abort_radius() -> None:
    # One range of agent1 is 60 m too long (multipath), beyond the 45 m abort radius: ignored.
    # The agent surfaces only on two such ranges in a row (ABORT_CONSECUTIVE).
    faults = [{"kind": "outlier", "nodes": ["agent1"], "offset_m": 60.0, "p": 1.0,
               "start_s": 100.0, "end_s": 101.5}]
    cfg = load(None, {"agents": 1, "duration_s": 200, "output.figure": False, "faults": faults,
                      "controller.abort_radius_m": 45.0})
    swarm, _ = _run(cfg)
    assert swarm.emulator.faults.counters["fault_outliers"] == 1
    assert swarm.agents[0].failsafe_log == []
    faults[0]["end_s"] = 104.0  # two outliers in a row (one-agent cycle ~1 s)
    cfg2 = load(None, {"agents": 1, "duration_s": 200, "output.figure": False, "faults": faults,
                       "controller.abort_radius_m": 45.0})
    swarm2, _ = _run(cfg2)
    assert swarm2.emulator.faults.counters["fault_outliers"] >= 2
    assert [e[1:] for e in swarm2.agents[0].failsafe_log] == [("failsafe", "abort_radius")]


@pytest.mark.parametrize("agents, duration", [(30, 200.0), (60, 260.0)])
def test_no_failsafe_on_a_lossless_channel_whatever_the_swarm(agents: int,
                                                              duration: float) -> None:
    # Issue 12: with a fixed 30 s timeout every agent of a 30-agent swarm (cycle 32 s) surfaced
    # once a cycle. The timeout follows the cycle the agent learns (agent/failsafe.py).
    res = run_scenario(load(None, {"agents": agents, "duration_s": duration,
                                   "output.figure": False}))
    c = res.metrics["counters"]
    assert all(e == {"no_range": 0, "abort_radius": 0}
               for e in c["failsafe_entries_per_agent"].values())
    assert min(c["range_updates_per_agent"].values()) >= 3  # every agent was ranged
    assert min(c["failsafe_timeout_s_per_agent"].values()) > 3.5 * 1.05 * agents
