"""hsurf sim on lockstep virtual time: real processes, real Zenoh sessions, deterministic.

Each run here is a few seconds of wall time whatever the machine's load: the processes wait for
each other, so a loaded machine changes how long a run takes, never what happens in it.
"""

from __future__ import annotations

import json
import signal
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh

from common import messages as m
from common.config import load
from common.keys import Keys
from common.zenoh_bus import make_config
from hsurf.launcher import Launcher, LaunchError, connect_endpoint, run_distributed
from hsurf.simulation import run_scenario

FLEET = "ls"


def _cfg(**over: Any) -> Any:
    base = {"behaviour": "heb-milling", "agents": 2, "duration_s": 60, "fleet": FLEET,
            "output.figure": False}
    return load(None, {**base, **over})


def test_same_seed_twice_gives_byte_identical_results_and_those_of_hsurf_run(
        tmp_path: Path) -> None:
    # The field profile: random loss and noise, so any difference of order would show.
    cfg = _cfg(profile="field")
    a = run_distributed(cfg, tmp_path / "a")
    # The second run has a watcher on every key of the fleet (as a dashboard or a recorder):
    # observers are never part of the barrier, so it changes nothing.
    watched: list[int] = []
    sessions: list[Any] = []
    subs: list[Any] = []

    def watch(la: Launcher) -> None:
        conf = json.loads(la.zenoh_files["observer"].read_text())
        zs = zenoh.open(make_config(mode="client", connect=[connect_endpoint(la.listen)],
                                    config_json=conf))
        sessions.append(zs)
        subs.append(zs.declare_subscriber(Keys(FLEET).fleet_all(),
                                          lambda _s: watched.append(1)))

    try:
        b = run_distributed(cfg, tmp_path / "b", ready=watch)
    finally:
        for sub in subs:
            sub.undeclare()
        for zs in sessions:
            zs.close()
    assert len(watched) > 1000  # it saw the run go by
    for f in ("trajectory.csv", "metrics.json"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    for d in (a, b):
        assert d["distributed"]["clock"] == "lockstep"
        assert set(d["distributed"]["exit_codes"].values()) == {0}, d["distributed"]
        assert d["distributed"]["lockstep"]["end_t"] == 60.0
    rows = (tmp_path / "a" / "trajectory.csv").read_text().splitlines()[1:]
    assert len(rows) == 3 * (60 * 2 + 1)  # Floater + 2 agents, every 0.5 s from 0 to 60 s
    sim = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert "distributed" not in sim
    assert json.loads((tmp_path / "a" / "distributed.json").read_text())["clock"] == "lockstep"
    # hsurf run (its default order, lockstep): one process, the same events in the same order.
    run = run_scenario(cfg, tmp_path / "run").metrics
    assert (tmp_path / "run" / "trajectory.csv").read_bytes() == \
        (tmp_path / "a" / "trajectory.csv").read_bytes()
    assert {k: v for k, v in run.items() if k != "counters"} == sim  # hsurf run adds counters
    assert run["counters"]["channel"]["lost_random"] > 0  # the draws were exercised


class _Progress:
    """Follows ``clock/progress`` from its own Zenoh session (an observer, like a dashboard)
    and calls ``act(t)`` from Zenoh's thread at each sample."""

    def __init__(self, la: Launcher, act: Callable[[float], None]) -> None:
        conf = json.loads(la.zenoh_files["observer"].read_text())
        self.session = zenoh.open(make_config(mode="client",
                                              connect=[connect_endpoint(la.listen)],
                                              config_json=conf))
        self.act = act

        def on(s: zenoh.Sample) -> None:
            self.act(m.decode(m.ClockGrant, s.payload.to_bytes()).t)

        self.sub = self.session.declare_subscriber(Keys(FLEET).clock_progress(), on)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def test_agent_killed_and_restarted_mid_run_rejoins_at_the_present(tmp_path: Path) -> None:
    cfg = _cfg(duration_s=120)
    state: dict[str, Any] = {"killed": False, "restarted": False}
    watchers: list[_Progress] = []
    lock = threading.Lock()

    def ready(la: Launcher) -> None:
        def act(t: float) -> None:
            with lock:
                if t >= 30 and not state["killed"]:
                    state["killed"] = True
                    victim = next(p for p in la.procs if p.name == "agent2")
                    victim.popen.send_signal(signal.SIGKILL)
                    state["args"] = list(victim.popen.args[3:])  # type: ignore[index]
                    victim.popen.wait()
                    la.procs.remove(victim)
                    la._spawn("agent2", state["args"])  # comes up while the run goes on
                    state["restarted"] = True

        watchers.append(_Progress(la, act))

    try:
        met = run_distributed(cfg, tmp_path, ready=ready)
    finally:
        for w in watchers:
            w.close()
    assert state["killed"] and state["restarted"]
    d = met["distributed"]
    events = d["lockstep"]["events"]
    drops = [e for e in events if e[0] == "agent2" and e[1] == "dropped"]
    joins = [e for e in events if e[0] == "agent2" and e[1] == "joined"]
    assert len(drops) == 1 and 30 <= drops[0][2] < 120, events
    assert len(joins) == 1 and drops[0][2] <= joins[0][2] < 120, events
    assert not [e for e in events if e[0] != "agent2"], events  # nobody else left the barrier
    assert d["lockstep"]["end_t"] == 120.0  # no deadlock: the run went to its end
    assert d["exit_codes"]["agent2"] == 0 and d["exit_codes"]["agent1"] == 0, d["exit_codes"]
    # The gap: while agent2 was away its modem was silent, so the Floater missed pings to it.
    sched = d["schedule"]["2"]
    assert sched["misses"] > 0 or sched["attempts"] > sched["successes"], sched
    assert d["schedule"]["1"]["successes"] > 10


def test_master_dying_ends_the_run_with_a_clear_message(tmp_path: Path) -> None:
    cfg = _cfg(duration_s=600)
    watchers: list[_Progress] = []
    launchers: list[Launcher] = []

    def ready(la: Launcher) -> None:
        launchers.append(la)
        done = threading.Event()

        def act(t: float) -> None:
            if t >= 20 and not done.is_set():
                done.set()
                next(p for p in la.procs if p.name == "emulator").popen.send_signal(
                    signal.SIGKILL)

        watchers.append(_Progress(la, act))

    try:
        with pytest.raises(LaunchError, match="time master"):
            run_distributed(cfg, tmp_path, ready=ready)
    finally:
        for w in watchers:
            w.close()
    la = launchers[0]
    # Every node saw the master go and said so (exit 3), rather than waiting forever.
    for p in la.procs:
        if p.name in ("floater", "agent1", "agent2"):
            assert p.popen.returncode == 3, (p.name, p.popen.returncode)
            assert "time master (emulator) is gone" in p.log_path.read_text()
