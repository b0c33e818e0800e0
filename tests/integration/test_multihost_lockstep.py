"""Lockstep across hosts: the compose topology, one network namespace per service, on lockstep
virtual time (``HSURF_CLOCK=lockstep``), gives the same trajectory, byte for byte, as ``hsurf
sim`` on loopback. Every sample crosses a veth and a bridge here; only the order of events on
virtual time decides the result, so the network in between changes nothing.

A second test cuts an agent's link on lockstep: the master drops it when its token goes (after a
2 s lease), and takes it back at the present when the link returns; the run goes to its end.

Needs root and ``ip netns`` (skips otherwise); the namespaces are named after this process's pid
and removed at the end.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from common.config import load
from hsurf.launcher import run_distributed
from tests.integration.test_multihost import (
    CUT,
    HOSTS,
    ROOT,
    ZENOH_CONFIG,
    Net,
    compose_commands,
    netns_unavailable,
)

MISSION_S = 60.0
OVERRIDES = ["--duration", f"{MISSION_S:g}"]

# A recorder in its own namespace: the truth until the master's end, then trajectory.csv.
RECORDER = r'''
import asyncio, json, sys, time
from common import messages as m
from common.keys import Keys
from common.zenoh_bus import ZenohBus

def say(*words):
    print(*words, flush=True)

async def main(connect, fleet, out, zenoh_config):
    from hsurf.simulation import TruthRecorder, trajectory_csv
    keys = Keys(fleet)
    conf = json.load(open(zenoh_config))
    bus = await ZenohBus.open(mode="client", connect=[connect], config_json=conf)
    try:
        rec = TruthRecorder(bus, keys)
        progress = bus.subscribe(keys.clock_progress())
        alive = bus.subscribe_alive(keys.alive("*"))
        say("ready")
        while True:
            s = await progress.get_timeout(0.2)
            while (a := alive.get_nowait()) is not None:
                say("alive", a.key.rsplit("/", 1)[-1], a.payload.decode())
            if s is None:
                continue
            g = m.decode(m.ClockGrant, s.payload)
            say("t", g.t)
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
        say("events", json.dumps(g.events or []))
        say("done", g.reason)
    finally:
        await bus.close()

asyncio.run(main(*sys.argv[1:5]))
'''


class Swarm:
    """The compose services on lockstep, one namespace each, and a recorder in one more."""

    def __init__(self, tmp: Path, tag: str, zenoh_config: dict[str, Any] | None = None) -> None:
        self.tmp = tmp
        self.cmds = compose_commands({"HSURF_EPOCH": "0", "HSURF_CLOCK": "lockstep"})
        self.fleet = self.cmds["emulator"][self.cmds["emulator"].index("--fleet") + 1]
        self.net = Net(f"{tag}{os.getpid()}")
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.logs: dict[str, Path] = {}
        self.zenoh_config = zenoh_config or {}
        self.zdir = tmp / "zenoh"  # the compose file's `zenoh` volume
        self.zcfg = str(self.zdir / "recorder.json")
        self.traj = tmp / "netns-trajectory.csv"
        self.lines: queue.Queue[str] = queue.Queue()

    def spawn(self, name: str, argv: list[str], **kw: Any) -> subprocess.Popen[bytes]:
        self.logs[name] = self.tmp / f"{name}.log"
        with self.logs[name].open("wb") as f:
            kw.setdefault("stdout", f)
            p = subprocess.Popen(["ip", "netns", "exec", self.net.ns(name), sys.executable,
                                  *argv], cwd=ROOT, stdin=subprocess.DEVNULL, stderr=f,
                                 env={**os.environ, "PYTHONPATH": str(ROOT)}, **kw)
        self.procs[name] = p
        return p

    def all_logs(self) -> str:
        return "\n".join(f"--- {n}:\n{p.read_text(errors='replace')[-1500:]}"
                         for n, p in self.logs.items() if p.exists())

    def start(self, overrides: list[str]) -> list[str]:
        """The compose `access` service (credentials and the router's ACL, into a folder for
        the `zenoh` volume), router, recorder (until it is ready), then every node; returns
        the nodes."""
        cmds = {n: [a.replace("/zenoh", str(self.zdir)) for a in c] for n, c in self.cmds.items()}
        subprocess.run([sys.executable, "-m", "hsurf.cli", *cmds["access"]], cwd=ROOT,
                       check=True, capture_output=True, timeout=120,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
        for f in self.zdir.glob("*.json"):  # extra Zenoh settings for every user (the lease)
            f.write_text(json.dumps({**json.loads(f.read_text()), **self.zenoh_config}))
        self.net.create()
        router = self.spawn("router", ["-m", "hsurf.cli", *cmds["router"]])
        script = self.tmp / "recorder.py"
        script.write_text(RECORDER)
        connect = f"tcp/{self.net.addr('router')}:7447"
        for _ in range(100):  # a client exits if it cannot connect: again until the router is up
            rec = self.spawn("recorder", [str(script), connect, self.fleet, str(self.traj),
                                          self.zcfg], stdout=subprocess.PIPE)
            assert rec.stdout is not None
            if rec.stdout.readline().decode().startswith("ready"):
                break
            rec.wait(10)
            assert router.poll() is None, self.all_logs()
        assert rec.poll() is None, self.all_logs()
        threading.Thread(target=self._read, args=(rec.stdout,), daemon=True).start()
        nodes = [n for n in cmds if n != "router" and n in HOSTS]
        for name in nodes:
            self.spawn(name, ["-m", "hsurf.cli", *cmds[name], *overrides])
        return nodes

    def _read(self, stream: Any) -> None:
        for raw in stream:
            self.lines.put(raw.decode().strip())
        self.lines.put("eof")

    def until(self, pred: Callable[[str], bool], timeout_s: float) -> str:
        """The recorder's next line for which ``pred`` holds (the run's own events pace this)."""
        deadline = time.monotonic() + timeout_s
        while True:
            line = self.lines.get(timeout=max(0.1, deadline - time.monotonic()))
            if pred(line) or line == "eof":
                return line

    def stop(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(5)
            if p.poll() is None:
                p.kill()
        self.net.destroy()


@pytest.fixture
def swarm(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Swarm]:
    reason = netns_unavailable()
    if reason:
        pytest.skip(reason)
    sw = Swarm(tmp_path, "hsls", getattr(request, "param", None))
    try:
        yield sw
    finally:
        sw.stop()


def test_lockstep_across_namespaces_is_identical_to_loopback(swarm: Swarm,
                                                             tmp_path: Path) -> None:
    nodes = swarm.start(OVERRIDES)
    done = swarm.until(lambda ln: ln.startswith("done"), 600)  # the master's end (or a crash)
    assert done == "done end", done + swarm.all_logs()
    for name in nodes:  # every node ends by itself at the end grant
        assert swarm.procs[name].wait(30) == 0, (name, swarm.all_logs())
    scenario = ROOT / swarm.cmds["emulator"][1]
    cfg = load(scenario, {"duration_s": MISSION_S, "output.figure": False})
    run_distributed(cfg, tmp_path / "loopback", secure=False)
    here = (tmp_path / "loopback" / "trajectory.csv").read_bytes()
    assert len(here.splitlines()) == 1 + 4 * (2 * int(MISSION_S) + 1)  # Floater + 3 agents
    assert swarm.traj.read_bytes() == here


@pytest.mark.parametrize("swarm", [ZENOH_CONFIG], indirect=True)  # 2 s lease
def test_a_cut_link_is_dropped_then_rejoins_at_the_present(swarm: Swarm) -> None:
    # Long enough that the run is still going when agent3's session reconnects after the
    # restore (Zenoh retries with a growing period): at 200 s the faster lockstep swarm ended
    # first, and the rejoin was never seen ("eof").
    swarm.start(["--duration", "1000"])
    swarm.until(lambda ln: ln.startswith("t ") and float(ln.split()[1]) >= 30, 600)
    swarm.net.cut(CUT)
    down = swarm.until(lambda ln: ln == f"alive {CUT} -", 60)
    assert down == f"alive {CUT} -", swarm.all_logs()
    # Cut until the master has dropped it (MASTER_GRACE_S after its token went, with the
    # master's own link up); a token back sooner is a flap it rides out (resent, no gap).
    deadline = time.monotonic() + 120
    while f"{CUT} dropped from the barrier" not in swarm.logs["emulator"].read_text():
        assert time.monotonic() < deadline, swarm.all_logs()
        time.sleep(0.1)
    swarm.net.restore(CUT)
    up = swarm.until(lambda ln: ln == f"alive {CUT} +", 60)
    assert up == f"alive {CUT} +", swarm.all_logs()
    events = swarm.until(lambda ln: ln.startswith("events"), 600)
    assert events.startswith("events"), events + swarm.all_logs()
    ev = json.loads(events.split(" ", 1)[1])
    assert [e[:2] for e in ev if e[0] == CUT] == [[CUT, "dropped"], [CUT, "joined"]], ev
    assert not [e for e in ev if e[0] != CUT], ev  # nobody else left the barrier
    assert swarm.until(lambda ln: ln.startswith("done"), 120) == "done end"  # no deadlock
    assert swarm.procs[CUT].wait(30) == 0, swarm.all_logs()  # it went on to the end
