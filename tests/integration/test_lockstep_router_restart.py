"""Lockstep across a router restart: the run goes on, and nothing of it changes.

The swarm of a deployment (docker compose, the multi-host set-up) with ``--clock lockstep``:
router, emulator (the time master), Floater and 2 agents as real processes over Zenoh. The
router is SIGKILLed mid-run and started again on the same port. Every session reconnects; the
master waits rather than dropping the nodes, then both sides resend what the other lacks
(common/lockstep.py). The proof that nothing was lost or reordered: every process's trace of
grants and deliveries (``HSURF_LOCKSTEP_TRACE``, payload hashes with a fixed PYTHONHASHSEED) is
identical to that of the same run without the restart. (``hsurf sim`` itself ends when its
router dies: the router is its child and the run's bus; see docs/distributed.md.)
"""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path

import zenoh

from common import messages as m
from common.config import load
from common.keys import Keys
from common.zenoh_bus import make_config
from hsurf.launcher import Launcher, connect_endpoint, free_tcp_port

FLEET = "rr"
DURATION_S = 400.0
WAIT_S = 300.0  # generous bounds on every wait: a loaded machine is slow, never wrong


def _run(out: Path, restart_at: float | None) -> tuple[dict[str, str], dict[str, str]]:
    """One run to its end; returns each process's trace and log by node name."""
    cfg = load(None, {"behaviour": "heb-milling", "agents": 2, "duration_s": DURATION_S,
                      "profile": "field", "fleet": FLEET, "output.figure": False})
    la = Launcher(cfg, out, f"tcp/127.0.0.1:{free_tcp_port()}", time_scale=1.0,
                  clock="lockstep")
    trace = out / "trace"
    trace.mkdir(parents=True)
    la.env.update(HSURF_LOCKSTEP_TRACE=str(trace), PYTHONHASHSEED="0",
                  HSURF_LOCKSTEP_STATS="1")
    scen = out / "scenario.json"
    scen.write_text(json.dumps(cfg.to_dict()))
    la.start_router()
    la.start_services(scen, 0.0)
    try:
        if restart_at is not None:
            reached = threading.Event()
            zs = zenoh.open(make_config(mode="client", connect=[connect_endpoint(la.listen)]))

            def on(s: zenoh.Sample) -> None:
                if m.decode(m.ClockGrant, s.payload.to_bytes()).t >= restart_at:
                    reached.set()

            sub = zs.declare_subscriber(Keys(FLEET).clock_progress(), on)
            try:
                assert reached.wait(WAIT_S), "the run did not reach the restart time"
            finally:
                sub.undeclare()
                zs.close()
            router = next(p for p in la.procs if p.name == "router")
            router.popen.send_signal(signal.SIGKILL)
            router.popen.wait(timeout=30)
            la.procs.remove(router)
            time.sleep(1.0)  # down for a while: the sessions see their link go
            la.start_router()
        deadline = time.monotonic() + WAIT_S
        nodes = [p for p in la.procs if p.name != "router"]
        while time.monotonic() < deadline and any(p.popen.poll() is None for p in nodes):
            time.sleep(0.1)
        codes = {p.name: p.popen.poll() for p in nodes}
        logs = {p.name: p.log_path.read_text() for p in nodes}
        assert set(codes.values()) == {0}, (codes, logs)
        pid_of = {p.popen.pid: p.name for p in nodes}
        traces = {pid_of[int(f.stem.rsplit("-", 1)[1])]: f.read_text()
                  for f in trace.glob("*.txt")}
        return traces, logs
    finally:
        la.stop_all(timeout_s=5.0)


def test_router_restart_mid_run_changes_nothing(tmp_path: Path) -> None:
    ref, _ = _run(tmp_path / "ref", None)
    got, logs = _run(tmp_path / "restart", DURATION_S / 3)
    assert set(ref) == set(got) == {"emulator", "floater", "agent1", "agent2"}
    # The restart happened and was ridden out (not a drop and a rejoin at the present).
    assert "lost the router" in logs["emulator"], logs["emulator"][-2000:]
    assert "resynchronising" in logs["emulator"]
    assert "dropped from the barrier" not in logs["emulator"], logs["emulator"][-2000:]
    for node in ref:
        assert "order errors 0" in logs[node], (node, logs[node][-1500:])
        assert got[node] == ref[node], node  # every grant and delivery, in the same order
    assert len(ref["emulator"].splitlines()) > 1000
