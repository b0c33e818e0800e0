"""The router's ACL is one wall; every service is the second (Keys.expect): on an open bus with
no ACL at all, forged samples under wildcard, foreign and wrong-node keys are counted and never
acted on, and nothing crashes.

A swarm runs twice on virtual time, same seed: once alone, once while an attacker injects, as
an open Zenoh router would deliver them (tests/attacks.py), vehicle commands at full thrust,
an abort broadcast (authentication off, so a plain broadcast on the agent's own key would be
obeyed), operator aborts, forged ranges, modem requests, vehicle states and a blackout fault.
The two runs' trajectories must be the same to the last bit, and each service must have
counted what reached it.
"""

from __future__ import annotations

import asyncio

import msgpack
import numpy as np

from common import acoustic
from common import messages as m
from common.clock import VirtualClock, run_on
from common.config import load
from common.keys import Keys
from hsurf.simulation import Swarm, in_process
from tests.attacks import inject, wildcard_forms

FLEET = "sim"
K = Keys(FLEET)
DURATION_S = 60.0
ATTACK_FROM_S, ATTACK_EVERY_S, ATTACKS = 15.0, 2.0, 10


def forged() -> list[tuple[str, bytes]]:
    """(key, payload) of one wave of the attack: every family in its wildcard forms, and
    concrete keys of nodes that are not in the swarm or not of that kind."""
    cmd = m.VehicleCommand(t=0.0, surge_n=77.0, heading_rad=0.0, depth_m=0.0).encode()
    abort = acoustic.encode_broadcast(acoustic.Broadcast(
        seq=1, entries=(), command=acoustic.Command(seq=200, target=0, op="abort")))
    bcast = m.BroadcastEvent(src="floater", payload=abort, t=0.0).encode()
    op = m.OperatorCommand(t=0.0, op="abort", request_id="forged").encode()
    rng = m.RangeEvent(peer="agent1", t=0.0, range_m=999.0, travel_time_s=1.3).encode()
    ping = m.PingRequest(dst="agent1", t=0.0).encode()
    breq = m.BroadcastRequest(payload=abort, t=0.0).encode()
    state = m.VehicleState(t=0.0, heading_rad=3.0, depth_m=9.0, thrust_n=77.0).encode()
    fault = msgpack.packb({"kind": "blackout", "start_s": 0.0, "end_s": 1e6})
    out: list[tuple[str, bytes]] = []
    for key, payload in ((K.vehicle_cmd("agent1"), cmd), (K.modem_rx("agent1", "broadcast"), bcast),
                         (K.operator_command(), op), (K.modem_rx("floater", "range"), rng),
                         (K.modem_tx("floater", "ping"), ping),
                         (K.modem_tx("floater", "broadcast"), breq),
                         (K.vehicle_state("agent2"), state), (K.sim_fault(), fault)):
        out += [(w, payload) for w in wildcard_forms(key)]
    # Concrete, this fleet, but no such node (or not a vehicle): refused by the emulator.
    out += [(K.vehicle_cmd("agent9"), cmd), (K.vehicle_cmd("floater"), cmd),
            (K.modem_tx("agent9", "ping"), ping)]
    return out


def run(attack: bool) -> tuple[Swarm, dict[str, int]]:
    cfg = load(None, {"agents": 2, "duration_s": DURATION_S, "fleet": FLEET,
                      "output.figure": False})
    loop, bus = in_process()  # the default order, that of hsurf run and hsurf sim
    clock = VirtualClock(loop)
    swarm = Swarm.build(cfg, bus, clock)
    reached: dict[str, int] = {}

    async def attacker() -> None:
        for i in range(ATTACKS):
            await clock.sleep_until(ATTACK_FROM_S + i * ATTACK_EVERY_S)
            if attack:
                for key, payload in forged():
                    reached[key] = reached.get(key, 0) + inject(bus, key, payload)

    async def main() -> None:
        # The calm run has no attacker task at all: in the default (lockstep) order a task more
        # in the loop changes nothing (in asyncio's order it reordered the services' timers of
        # one instant: its heap breaks ties by its own history).
        task = asyncio.create_task(attacker()) if attack else None
        await swarm.run(DURATION_S)
        if task is not None:
            await task

    run_on(loop, main())
    return swarm, reached


def truth(s: Swarm) -> dict[str, list[tuple[float, ...]]]:
    return {n: list(rows) for n, rows in s.recorder.rows.items()}


def test_forged_wildcard_samples_change_nothing_and_are_counted() -> None:
    calm, _ = run(attack=False)
    hit, reached = run(attack=True)
    assert sum(reached.values()) > 0  # the attack reached the services' subscriptions...
    assert truth(hit) == truth(calm)  # ...and the swarm moved exactly as without it
    assert all(len(r) > 100 for r in truth(hit).values())
    for a_hit, a_calm in zip(hit.agents, calm.agents, strict=True):
        assert a_hit.state == a_calm.state == "stopped"  # ran to the end: no forged abort
        assert a_hit.cmd_seq == a_calm.cmd_seq
    assert not hit.emulator.faults.faults  # no forged blackout
    assert hit.floater.ranges == calm.floater.ranges
    # Every service counted what reached it as a bad key (and nothing before the attack).
    errs = hit.error_counts()
    for name in ("emulator", "vehicles", "floater", "agent1", "agent2"):
        assert errs[name].get("bad_key", 0) > 0, (name, errs[name])
        assert calm.error_counts()[name].get("bad_key", 0) == 0
    # The agents report them in their telemetry's error count, as the dashboards show.
    assert all(a.errors.total >= a.errors.counts["bad_key"] > 0 for a in hit.agents)
    # What the emulator refused by node (concrete keys of nodes that are not vehicles/modems).
    assert hit.vehicles.errors.counts["bad_command"] >= 2 * ATTACKS
    assert hit.emulator.errors.counts["bad_request"] >= ATTACKS
    # Nothing that reached the emulator's world carried the forged thrust.
    x_hit = np.array([r[1:3] for r in hit.recorder.rows["agent1"]])
    x_calm = np.array([r[1:3] for r in calm.recorder.rows["agent1"]])
    assert np.array_equal(x_hit, x_calm)
