"""Status polls (``scheduler.poll_every``) in one process: the in-process emulator serves
``tx/poll`` as the Micro-Modem does an uplink (the Floater's cycle init, a ping's airtime, then
the agent's modem sends its host's reply payload back), so ``hsurf run`` models the polls of a
Floater on Micro-Modems (``hsurf sim --hil --hil-modem micromodem`` sets 10)."""

from __future__ import annotations

from common.config import load
from hsurf.simulation import run_scenario


def _run(poll_every: int) -> dict:
    cfg = load(None, {"agents": 3, "duration_s": 200.0, "profile": "pool",
                      "scheduler.poll_every": poll_every, "output.figure": False})
    res = run_scenario(cfg)
    f = res.swarm.floater
    return {"cycles": f.scheduler.cycle, "polls": f.scheduler.polls,
            "answered": f.scheduler.polls_answered, "ranges": f.ranges,
            "served": res.swarm.emulator.polls, "errors": f.errors.total,
            "warnings": dict(f.warnings.counts), "emulator_errors": res.swarm.emulator.errors.total,
            "polled": [f.scheduler.slots[a].t_polled for a in (1, 2, 3)]}


def test_polls_are_served_and_answered_in_one_process() -> None:
    r = _run(1)
    assert r["polls"] >= 20 and r["answered"] >= r["polls"] - 1, r
    assert r["served"] >= r["answered"]
    assert all(t is not None for t in r["polled"])  # round robin over every agent
    assert r["errors"] == 0 and r["emulator_errors"] == 0 and not r["warnings"], r
    assert r["ranges"] >= 3 * (r["cycles"] - 1)  # every agent still ranged every cycle


def test_polls_cost_cycles_and_none_without_them() -> None:
    none, every = _run(0), _run(1)
    assert none["polls"] == none["served"] == 0
    assert every["cycles"] < none["cycles"]  # a poll slot per cycle makes the cycles longer
