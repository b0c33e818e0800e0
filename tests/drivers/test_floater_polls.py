"""The Floater service on Micro-Modems with status polls: the real scheduler and service over the
real drivers and emulated modems (in-memory serial lines at 19200 baud, virtual time).

A poll slot (``SchedulerConfig.poll_every``) sends ``tx/poll``; the Floater's driver sends the
uplink request, the agent's driver answers with its whole status (heading, depth, flags), and the
service hands it to the scheduler, which confirms commands with it."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest
from memory_rig import Bench, run_bench

from common import acoustic
from common import messages as m
from common.clock import VirtualTimeLoop
from floater.scheduler import SchedulerConfig, TdmaScheduler
from floater.service import FloaterService


def full_status(cmd_seq: int) -> acoustic.StatusReply:
    return acoustic.StatusReply(behaviour="heb-fencing", state="running", cmd_seq=cmd_seq,
                                heading_rad=1.0, depth_m=1.5, flags=1)


def scheduler(b: Bench, poll_every: int) -> TdmaScheduler:
    p = b.profile
    return TdmaScheduler(SchedulerConfig(
        agents=(1, 2), sound_speed_mps=p.sound_speed_mps, ping_airtime_s=p.ping_airtime_s,
        turnaround_s=p.turnaround_s, data_airtime_s=p.data_airtime_s,
        data_airtime_per_byte_s=p.data_airtime_per_byte_s, guard_s=p.guard_s,
        max_range_m=p.max_range_m, poll_every=poll_every))


def run_floater(poll_every: int, duration_s: float, *, command_at: float | None = None,
                mini: bool = True) -> dict[str, Any]:
    """The Floater pinging (and polling) agent1 and agent2 for ``duration_s``; what it saw."""
    out: dict[str, Any] = {}

    async def main(loop: VirtualTimeLoop) -> None:
        b = Bench(loop)
        b.modem("floater")
        agents = [b.modem("agent1"), b.modem("agent2")]
        if not mini:  # no status mini-packet after the ping answer: polls only
            for d in agents:
                d._send_status = lambda _pinger: None
        await asyncio.sleep(1.0)  # the drivers subscribe to their requests
        for a in ("agent1", "agent2"):
            b.put(a, "reply", m.ReplyPayload(payload=acoustic.encode_status(full_status(0))))
        await asyncio.sleep(0.1)
        sched = scheduler(b, poll_every)
        fl = FloaterService(b.bus, b.clock, b.keys, sched)
        t0 = b.clock.now()
        task = asyncio.ensure_future(fl.run())
        req = None
        if command_at is not None:
            await asyncio.sleep(command_at)
            req = fl.submit(m.OperatorCommand(t=b.clock.now(), request_id="r1", op="stop", target=0,
                                                args={}))
            for a in ("agent1", "agent2"):  # the agents apply it: their status says so
                b.put(a, "reply", m.ReplyPayload(
                    payload=acoustic.encode_status(full_status(req.seq))))
            await asyncio.sleep(duration_s - command_at)
        else:
            await asyncio.sleep(duration_s)
        fl.stop()
        await asyncio.gather(task, return_exceptions=True)
        out.update(sched=sched, floater=fl, polls=sched.polls, answered=sched.polls_answered,
                   cycles=sched.cycle, ranges=fl.ranges, command=req,
                   warnings=dict(fl.warnings.counts), errors=dict(fl.errors.counts),
                   uplinks=[d.uplinks for d in agents],
                   mean_cycle_s=(sched.cycle_start - t0) / max(1, sched.cycle - 1))
        await b.close()

    run_bench(main)
    return out


def test_polls_bring_the_agents_whole_status() -> None:
    r = run_floater(poll_every=1, duration_s=60.0)
    sched = r["sched"]
    assert r["polls"] >= 5 and r["answered"] >= r["polls"] - 1, r  # the last may be under way
    assert not r["warnings"].get("poll_not_answered"), r["warnings"]
    assert not r["errors"], r["errors"]
    assert all(sched.slots[a].t_polled is not None for a in (1, 2))
    assert sum(u["answered"] for u in r["uplinks"]) >= r["answered"]
    # Both agents still ranged every cycle.
    assert r["ranges"] >= 2 * (r["cycles"] - 1)


def test_a_command_is_confirmed_by_a_poll_without_mini_packets() -> None:
    r = run_floater(poll_every=1, duration_s=60.0, command_at=10.0, mini=False)
    cmd = r["command"]
    assert cmd is not None
    sched = r["sched"]
    assert sched.pending_commands() == []  # confirmed by every agent's polled status
    assert all(getattr(sched.slots[a].status, "cmd_seq", None) == cmd.seq for a in (1, 2))
    t = r["floater"].tracker.tracked[-1]
    assert all(v == "applied" for v in t.nodes().values()), t.nodes()


@pytest.mark.parametrize("poll_every", [0])
def test_without_polls_nothing_is_polled(poll_every: int) -> None:
    r = run_floater(poll_every=poll_every, duration_s=20.0)
    assert r["polls"] == 0 and all(u["answered"] == 0 for u in r["uplinks"])
