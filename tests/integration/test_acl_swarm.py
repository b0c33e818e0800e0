"""Forbidden puts against a running swarm under the real ACL (``hsurf sim``'s processes and
credentials, lockstep virtual time): no effect on the agents' vehicle commands, thrust or
behaviour, nothing forged ever reaches a subscriber; the same channels work for the users whose
role they are (operator commands, the ``faults`` user's run-time fault).

The attackers are plain eclipse-zenoh clients with the viewer's, the observer's, the recorder's
and agent1's credentials: the forms that passed the old deny-list ACL (a viewer drove agent1's
thrusters with ``hsurf/*/vehicle/agent1/cmd``, a forged broadcast on
``hsurf/*/modem/*/rx/broadcast`` was obeyed, a forged abort stopped the swarm, agent1 drove
agent2) and their concrete and other wildcard forms.
"""

from __future__ import annotations

import asyncio
import json

import msgpack
import zenoh

from common import acoustic
from common import messages as m
from common.keys import Keys, is_concrete
from common.zenoh_bus import ZenohBus
from hsurf.launcher import Launcher, connect_endpoint
from tests.attacks import wildcard_forms
from tests.integration.test_distributed import FLEET, _alive_watch, _until, creds
from tests.integration.test_process_faults import lockstep_topology

__all__ = ["lockstep_topology"]
K = Keys(FLEET)
FORGED_SURGE_N = 0.777  # no controller commands this thrust: seeing it means a forged command


def zclient(la: Launcher, user: str) -> zenoh.Session:
    c = zenoh.Config()
    d = {"mode": "client", "connect/endpoints": [connect_endpoint(la.listen)],
         "scouting/multicast/enabled": False,
         **{k: v for k, v in creds(la, user).items() if not k.startswith("hsurf/")}}
    for k, v in d.items():
        c.insert_json5(k, json.dumps(v))
    return zenoh.open(c)


def attack_puts(user: str) -> list[tuple[str, bytes]]:
    cmd = m.VehicleCommand(t=0.0, surge_n=FORGED_SURGE_N, heading_rad=3.0, depth_m=0.0).encode()
    abort = acoustic.encode_broadcast(acoustic.Broadcast(
        seq=7, entries=(), command=acoustic.Command(seq=201, target=0, op="abort")))
    out: list[tuple[str, bytes]] = []
    for key, payload in (
            (K.vehicle_cmd("agent2"), cmd), (K.vehicle_cmd("agent1"), cmd),
            (K.modem_rx("agent2", "broadcast"),
             m.BroadcastEvent(src="floater", payload=abort, t=0.0).encode()),
            (K.modem_tx("floater", "broadcast"), m.BroadcastRequest(payload=abort).encode()),
            (K.operator_command(),
             m.OperatorCommand(t=0.0, op="abort", request_id="forged").encode()),
            (K.sim_fault(), msgpack.packb({"kind": "blackout", "start_s": 0.0, "end_s": 1e6}))):
        out += [(key, payload), *((w, payload) for w in wildcard_forms(key))]
    # agent1's credentials may drive agent1 (its own key, its role): only the other forms.
    return [(k, p) for k, p in out if not (user == "agent1" and k == K.vehicle_cmd("agent1"))]


async def test_forbidden_puts_have_no_effect_on_a_running_swarm(
        lockstep_topology: Launcher) -> None:
    la = lockstep_topology
    obs = await ZenohBus.open(mode="client", connect=[connect_endpoint(la.listen)],
                              config_json=creds(la, "observer"))
    sessions: list[zenoh.Session] = []
    try:
        alive: dict[str, bool] = {}
        tasks = [asyncio.create_task(_alive_watch(obs, alive))]
        await _until(lambda: all(alive.get(n) for n in la.node_names()), 60, "every token")
        now = [0.0]
        thrust: list[float] = []
        tel: dict[str, list[m.AgentTelemetry]] = {"agent1": [], "agent2": []}
        acks: list[m.OperatorAck] = []
        forged_keys: list[str] = []
        sentinel = asyncio.Event()
        everything = obs.subscribe(K.fleet_all())

        async def read() -> None:
            async for s in everything:
                if not is_concrete(s.key):
                    forged_keys.append(s.key)
                elif s.key == K.clock_progress():
                    now[0] = max(now[0], m.decode(m.ClockGrant, s.payload).t)
                elif s.key in (K.vehicle_state("agent1"), K.vehicle_state("agent2")):
                    thrust.append(m.decode(m.VehicleState, s.payload).thrust_n)
                elif s.key.endswith("/controller"):
                    t = m.decode(m.AgentTelemetry, s.payload)
                    if t.behaviour == "sentinel":
                        sentinel.set()
                    else:
                        tel[s.key.split("/")[-2]].append(t)
                elif s.key == K.operator_ack():
                    acks.append(m.decode(m.OperatorAck, s.payload))

        tasks.append(asyncio.create_task(read()))
        await _until(lambda: all(v and v[-1].state == "running" for v in tel.values()), 120,
                     "both agents running")
        t_attack = now[0]
        # The attack: every forged put from every watching user and from agent1, 3 waves.
        attackers = ("viewer", "observer", "recorder", "agent1")
        for user in attackers:
            sessions.append(zclient(la, user))
        for _ in range(3):
            for user, s in zip(attackers, sessions, strict=True):
                for key, payload in attack_puts(user):
                    s.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        # agent1's session may put its own telemetry: once that arrives, every put it sent
        # before has been through the router (one link, one priority, in order).
        sessions[-1].put(K.agent_telemetry("agent1"), m.AgentTelemetry(
            t=0.0, behaviour="sentinel", state="running").encode(),
            congestion_control=zenoh.CongestionControl.BLOCK)
        await asyncio.wait_for(sentinel.wait(), 60)
        # Two TDMA cycles of simulated time under attack: a forged abort would have ridden the
        # next broadcast, a forged command the next vehicle state.
        await _until(lambda: now[0] >= t_attack + 30, 120, "30 simulated seconds")
        assert forged_keys == []  # no wildcard-keyed sample reached anyone
        assert FORGED_SURGE_N not in thrust and thrust  # no forged thrust ever applied
        for node, ts in tel.items():
            assert {t.state for t in ts} == {"running"}, (node, {t.state for t in ts})
            assert ts[-1].errors == 0, node  # nothing even reached the agent to be refused
        assert not any(a.request_id == "forged" for a in acks)
        assert "fault injected at run time" not in (la.out / "logs" / "emulator.log").read_text()
        # The same channels work for the users whose role they are.
        op = zclient(la, "operator")
        faults = zclient(la, "faults")
        sessions += [op, faults]
        faults.put(K.sim_fault(), msgpack.packb({"kind": "mute", "nodes": ["agent2"],
                                                 "start_s": 1e6, "end_s": 1e6 + 1}),
                   congestion_control=zenoh.CongestionControl.BLOCK)
        op.put(K.operator_command(), m.OperatorCommand(
            t=0.0, op="stop", target=2, request_id="legit").encode(),
            congestion_control=zenoh.CongestionControl.BLOCK)
        await _until(lambda: any(a.request_id == "legit" and a.accepted for a in acks), 120,
                     "the operator's command accepted")
        await _until(lambda: "fault injected at run time" in (
            la.out / "logs" / "emulator.log").read_text(), 60, "the faults user's fault")
        for t in tasks:
            t.cancel()
    finally:
        for s in sessions:
            s.close()
        await obs.close()
