"""Lockstep across hosts: the compose topology, one network namespace per service, on lockstep
virtual time (``HSURF_CLOCK=lockstep``), gives the same trajectory, byte for byte, as ``hsurf
sim`` on loopback. Every sample crosses a veth and a bridge here; only the order of events on
virtual time decides the result, so the network in between changes nothing.

Needs root and ``ip netns`` (skips otherwise); the namespaces are named after this process's pid
and removed at the end.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from common.config import load
from hsurf.launcher import run_distributed
from tests.integration.test_multihost import (
    HOSTS,
    ROOT,
    Net,
    compose_commands,
    netns_unavailable,
)

MISSION_S = 60.0
OVERRIDES = ["--duration", f"{MISSION_S:g}"]

# A recorder in its own namespace: the truth until the master's end, then trajectory.csv.
RECORDER = r'''
import asyncio, sys, time
from common import messages as m
from common.keys import Keys
from common.zenoh_bus import ZenohBus
from hsurf.simulation import TruthRecorder, trajectory_csv

async def main(connect, fleet, out):
    keys = Keys(fleet)
    bus = await ZenohBus.open(mode="client", connect=[connect])
    try:
        rec = TruthRecorder(bus, keys)
        progress = bus.subscribe(keys.clock_progress())
        print("ready", flush=True)
        while True:
            g = m.decode(m.ClockGrant, (await progress.get()).payload)
            if g.end:
                break
        want = g.truth or {}
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            rec.drain()
            if all(len(rec.rows.get(k, ())) >= v for k, v in want.items()):
                break
            await asyncio.sleep(0.05)
        for node, rows in rec.rows.items():
            rec.rows[node] = [r for r in rows if r[0] <= g.t + 1e-6]
        with open(out, "w") as f:
            f.write(trajectory_csv(rec))
        print("done", g.reason, flush=True)
    finally:
        await bus.close()

asyncio.run(main(*sys.argv[1:4]))
'''


def test_lockstep_across_namespaces_is_identical_to_loopback(tmp_path: Path) -> None:
    reason = netns_unavailable()
    if reason:
        pytest.skip(reason)
    cmds = compose_commands({"HSURF_EPOCH": "0", "HSURF_CLOCK": "lockstep"})
    fleet = cmds["emulator"][cmds["emulator"].index("--fleet") + 1]
    net = Net(f"hsls{os.getpid()}")
    procs: dict[str, subprocess.Popen[bytes]] = {}
    logs: dict[str, Path] = {}

    def spawn(name: str, argv: list[str], **kw: object) -> subprocess.Popen[bytes]:
        logs[name] = tmp_path / f"{name}.log"
        with logs[name].open("wb") as f:
            kw.setdefault("stdout", f)
            p = subprocess.Popen(["ip", "netns", "exec", net.ns(name), sys.executable, *argv],
                                 cwd=ROOT, stdin=subprocess.DEVNULL, stderr=f,
                                 env={**os.environ, "PYTHONPATH": str(ROOT)},
                                 **kw)  # type: ignore[call-overload]
        procs[name] = p
        return p

    def all_logs() -> str:
        return "\n".join(f"--- {n}:\n{p.read_text(errors='replace')[-1500:]}"
                         for n, p in logs.items() if p.exists())

    traj = tmp_path / "netns-trajectory.csv"
    try:
        net.create()
        router = spawn("router", ["-m", "hsurf.cli", *cmds["router"]])
        script = tmp_path / "recorder.py"
        script.write_text(RECORDER)
        connect = f"tcp/{net.addr('router')}:7447"
        # The recorder retries until the router listens (a client exits if it cannot connect).
        rec = None
        for _ in range(100):
            rec = spawn("recorder", [str(script), connect, fleet, str(traj)],
                        stdout=subprocess.PIPE)
            assert rec.stdout is not None
            line = rec.stdout.readline().decode()
            if line.startswith("ready"):
                break
            rec.wait(10)
            assert router.poll() is None, all_logs()
        assert rec is not None and rec.poll() is None, all_logs()
        nodes = [n for n in cmds if n != "router" and n in HOSTS]
        for name in nodes:
            spawn(name, ["-m", "hsurf.cli", *cmds[name], *OVERRIDES])
        assert rec.stdout is not None
        done = rec.stdout.readline().decode()  # blocks until the master's end (or a crash)
        assert done.startswith("done end"), done + all_logs()
        for name in nodes:  # every node ends by itself at the end grant
            assert procs[name].wait(30) == 0, (name, all_logs())
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(5)
            if p.poll() is None:
                p.kill()
        net.destroy()
    scenario = ROOT / cmds["emulator"][1]
    cfg = load(scenario, {"duration_s": MISSION_S, "output.figure": False})
    run_distributed(cfg, tmp_path / "loopback", secure=False)
    here = (tmp_path / "loopback" / "trajectory.csv").read_bytes()
    there = traj.read_bytes()
    assert len(here.splitlines()) == 1 + 4 * (2 * int(MISSION_S) + 1)  # Floater + 3 agents
    assert there == here
