"""Operator commands at the Floater (validation, per-agent state) and the dashboard's view model."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from common import acoustic
from common import messages as m
from common.clock import VirtualClock
from common.config import load
from common.keys import Keys
from floater.commands import (
    CommandLimits,
    CommandTracker,
    MissionView,
    Refused,
    apply_to_mission,
    validate,
)
from hsurf.monitor.view import FleetView
from hsurf.simulation import Swarm, in_process

AGENTS = (1, 2, 3)


@pytest.mark.parametrize(("op", "target", "args", "reason"), [
    ("fly", 0, {}, "op 'fly' unknown: allowed start, stop, abort, set_behaviour, set_shape"),
    ("start", 9, {}, "unknown agent 9: this Floater serves agent1, agent2, agent3 (0: all)"),
    ("set_shape", 0, {"shape": "circle", "a_m": 5000}, "a_m = 5000 m is out of range: allowed "
     "2..1000 m"),
    ("set_shape", 0, {"shape": "circle"}, "set_shape circle needs a_m"),
    ("set_shape", 0, {"shape": "star", "a_m": 30, "b_m": 40}, "b_m = 40 m is out of range"),
    ("set_shape", 0, {"shape": "hexagon", "a_m": 30}, "shape = 'hexagon' unknown"),
    ("set_behaviour", 0, {"behaviour": "heb-milling", "k_deg_per_m": 500},
     "k_deg_per_m = 500 deg/m is out of range: allowed 0.5..90 deg/m"),
    ("set_behaviour", 0, {"behaviour": "heb-milling", "direction": 0}, "direction = 0"),
    ("set_behaviour", 0, {"behaviour": "warp"}, "behaviour = 'warp' unknown"),
    ("set_behaviour", 0, {"behaviour": "heb-milling", "k_deg_per_m": "x"}, "is not a number"),
    ("stop", 0, {"now": True}, "unknown argument(s) now for stop: allowed none"),
])
def test_refusals_name_the_field_the_value_and_what_is_allowed(
        op: str, target: int, args: dict[str, Any], reason: str) -> None:
    with pytest.raises(Refused) as e:
        validate(op, target, args, AGENTS, MissionView())
    assert reason in str(e.value)


def test_rvb_needs_a_circle_so_the_mission_decides_what_is_permitted() -> None:
    square = MissionView(shape="square:60")
    with pytest.raises(Refused, match="not permitted: rvb-fencing is range-only"):
        validate("set_behaviour", 0, {"behaviour": "rvb-fencing"}, AGENTS, square)
    rvb = MissionView(behaviour="rvb-milling")
    with pytest.raises(Refused, match="not permitted: agent1 runs rvb-milling"):
        validate("set_shape", 0, {"shape": "square", "a_m": 40}, AGENTS, rvb)
    ok = validate("set_shape", 2, {"shape": "circle", "a_m": 12.5}, AGENTS, rvb, seq=7)
    assert ok == acoustic.Command(seq=7, target=2, op="set_shape", shape="circle", a_m=12.5)
    mi = apply_to_mission(rvb, ok, AGENTS)
    assert mi.shape_of(2) == "circle:12.5" and mi.shape_of(1) == "circle:30"
    tight = CommandLimits(size_m=(2.0, 10.0))
    with pytest.raises(Refused, match=r"allowed 2..10 m"):
        validate("set_shape", 0, {"shape": "circle", "a_m": 12.5}, AGENTS, rvb, tight)


def test_tracker_follows_each_target_from_queued_to_applied_and_requeues_the_newest() -> None:
    tr = CommandTracker()
    cmd = acoustic.Command(seq=4, target=0, op="stop")
    t = tr.add("r1", cmd, AGENTS)
    assert t.nodes() == {"agent1": "queued", "agent2": "queued", "agent3": "queued"}
    assert tr.on_broadcast(4) == [t] and set(t.states.values()) == {"sent"}
    tr.on_status(2, 4)
    tr.on_status(3, 3)  # an older seq confirms nothing
    assert t.nodes() == {"agent1": "sent", "agent2": "applied", "agent3": "sent"}
    again: list[acoustic.Command] = []
    assert tr.on_dropped(set(), cycle=10, requeue=again.append) == []  # one cycle of grace
    tr.on_dropped(set(), cycle=12, requeue=again.append)
    assert again == [cmd] and t.requeues == 1  # the newest command is sent again
    tr.max_requeues = 1
    tr.on_dropped(set(), cycle=13, requeue=again.append)
    assert tr.on_dropped(set(), cycle=15, requeue=again.append) == [t]
    assert t.nodes() == {"agent1": "unconfirmed", "agent2": "applied", "agent3": "unconfirmed"}
    tr.on_status(1, 4)  # a late reply still confirms it
    assert t.states[1] == "applied"


def _swarm_with(requests: list[tuple[float, m.OperatorCommand]], duration: float = 80.0
                ) -> tuple[Swarm, FleetView, list[m.OperatorAck], list[acoustic.Command]]:
    cfg = load(None, {"agents": 3, "duration_s": duration})
    loop, bus = in_process()  # the default order, that of hsurf run and hsurf sim
    clock = VirtualClock(loop)
    swarm = Swarm.build(cfg, bus, clock)
    keys = Keys(cfg.fleet)
    view = FleetView(cfg.fleet)
    sub = bus.subscribe(keys.fleet_all())
    acks: list[m.OperatorAck] = []
    carried: list[acoustic.Command] = []

    async def feed() -> None:
        async for s in sub:
            view.on_sample(s.key, s.payload, clock.now())
            if s.key == keys.operator_ack():
                acks.append(m.decode(m.OperatorAck, s.payload))
            elif s.key == keys.modem_tx("floater", "broadcast"):
                pkt = acoustic.decode(m.decode(m.BroadcastRequest, s.payload).payload)
                assert isinstance(pkt, acoustic.Broadcast)
                if pkt.command is not None:
                    carried.append(pkt.command)

    async def send() -> None:
        for at, req in requests:
            await clock.sleep_until(at)
            bus.put(keys.operator_command(), req.encode())

    async def main() -> None:
        tasks = [asyncio.create_task(feed()), asyncio.create_task(send())]
        await swarm.run(cfg.duration_s)
        sub.close()
        await asyncio.gather(*tasks)

    asyncio.set_event_loop(loop)
    try:
        loop.run_until_complete(main())
    finally:
        asyncio.set_event_loop(None)
        loop.close()
    view.snapshot(0.0)
    return swarm, view, acks, carried


def test_accepted_command_reaches_applied_at_every_agent_and_refused_changes_nothing() -> None:
    good = m.OperatorCommand(t=0, op="set_behaviour", request_id="good",
                             args={"behaviour": "heb-milling", "direction": -1})
    bad = m.OperatorCommand(t=0, op="set_shape", request_id="bad",
                            args={"shape": "circle", "a_m": 5000.0})
    swarm, view, acks, carried = _swarm_with([(20.0, good), (50.0, bad)])
    first = [a for a in acks if a.request_id == "good"]
    assert first[0].accepted and first[0].agents == dict.fromkeys(
        ("agent1", "agent2", "agent3"), "queued")
    assert first[-1].agents == dict.fromkeys(("agent1", "agent2", "agent3"), "applied")
    assert {"sent"} <= {s for a in first for s in a.agents.values()}
    (refusal,) = [a for a in acks if a.request_id == "bad"]
    assert not refusal.accepted and "a_m = 5000 m is out of range" in refusal.reason
    # Nothing changed: no broadcast carried anything but command 1, every agent still mills on
    # the 30 m circle with command 1 applied.
    assert {c.seq for c in carried} == {1}
    for a in swarm.agents:
        assert (a.params.behaviour, a.params.shape, a.cmd_seq) == ("heb-milling", "circle:30", 1)
    assert swarm.floater.mission.shape == "circle:30"
    cmds = {c.request_id: c for c in view.commands.values()}
    assert cmds["bad"].status == "refused" and cmds["good"].status == "accepted"
    assert view.mission is not None and view.mission.behaviour == "heb-milling"


def test_view_marks_stale_offline_and_lost() -> None:
    keys = Keys("v")
    view = FleetView("v", stale_cycles=2.5)
    sched = {"1": {"active": True, "range_m": 20.0, "range_rate_mps": 0.1, "age_s": 0.5,
                   "success_rate": 1.0, "attempts": 5, "successes": 5, "misses": 0},
             "2": {"active": True, "range_m": 25.0, "range_rate_mps": None, "age_s": 0.5,
                   "success_rate": 1.0, "attempts": 5, "successes": 5, "misses": 0}}
    tel = m.AgentTelemetry(t=10.0, behaviour="heb-fencing", state="running", heading_rad=3.3)
    for node in ("agent1", "agent2"):
        view.on_sample(keys.agent_telemetry(node), tel.encode(), 0.0)
        view.on_alive(node, True, 0.0)
    view.on_sample(keys.floater_schedule(),
                   m.ScheduleTelemetry(t=10.0, cycle_s=3.0, agents=sched).encode(), 0.0)
    rows = {r["node"]: r for r in view.snapshot(0.0)["agents"]}
    assert [rows[n]["link"] for n in ("agent1", "agent2")] == ["ok", "ok"]
    assert rows["agent1"]["heading_deg"] == pytest.approx(189.1, abs=0.1)  # compass, degrees
    view.on_alive("agent2", False, 1.0)  # its process died
    sched["1"] = {**sched["1"], "active": False, "misses": 3}
    view.on_sample(keys.floater_schedule(),
                   m.ScheduleTelemetry(t=14.0, cycle_s=3.0, agents=sched).encode(), 1.0)
    rows = {r["node"]: r for r in view.snapshot(1.0)["agents"]}
    assert rows["agent1"]["link_text"] == "LINK LOST (3 missed pings)"
    assert rows["agent2"]["link_text"] == "OFFLINE (process gone)" and rows["agent2"]["stale"]
    view.on_alive("agent2", True, 2.0)
    view.on_sample(keys.floater_schedule(),
                   m.ScheduleTelemetry(t=30.0, cycle_s=3.0, agents=sched).encode(), 2.0)
    rows = {r["node"]: r for r in view.snapshot(2.0)["agents"]}
    assert rows["agent2"]["link"] == "stale"  # 20 s of 3 s cycles since its last telemetry
    texts = [e[2] for e in view.events.since(0)]
    assert any("agent2 process is gone" in t for t in texts)
    assert any("agent1: link lost" in t for t in texts)


def test_viewer_dashboard_refuses_commands_itself_and_unanswered_ones_say_why() -> None:
    view = FleetView("v", role="viewer")
    c, req = view.new_command("stop", 0, {}, 0.0)
    assert req is None and c.status == "refused" and "not permitted" in c.reason
    op = FleetView("v", role="operator", ack_timeout_s=5.0)
    c, req = op.new_command("stop", 0, {}, 0.0)
    assert req is not None and req.request_id == c.request_id
    op.expire(4.0)
    assert c.status == "pending"
    op.expire(6.0)
    assert c.status == "unanswered" and "not permitted" in c.reason


def test_compass_angles_stay_below_360() -> None:
    import math

    from hsurf.monitor.view import _deg

    assert _deg(math.radians(359.96)) == 0.0  # rounds to 360.0, which is north: 0.0
    assert _deg(math.radians(-0.04)) == 0.0
    assert _deg(math.radians(359.94)) == 359.9
    assert _deg(None) is None
