"""Supervision of ``hsurf sim``, ``hsurf monitor`` and ``hsurf record``, tried from outside.

The real command line runs as a subprocess (2 agents, the default clock); the test kills its
children as an operator would (SIGKILL by pid, found by command line), restarts one with the
command line the launcher wrote (``OUT/logs/<node>.cmd``), signals the launcher, and judges by
what the operating system says (psutil: processes and listening sockets), what an independent
Zenoh client saw, and the files written. Nothing is timed: every wait is on a log line, a token,
a process's exit or a file, with a generous timeout.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import psutil
import pytest

from hsurf.launcher import free_tcp_port

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
TIMEOUT_S = 120.0  # generous: a loaded 2-core machine starts five Python processes slowly


class Cli:
    """One ``hsurf`` process; its stderr lines are read as they come."""

    def __init__(self, args: list[str]) -> None:
        self.p = subprocess.Popen([sys.executable, "-m", "hsurf.cli", *args], env=ENV,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  stdin=subprocess.DEVNULL)
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        for stream in (self.p.stdout, self.p.stderr):
            threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream: object) -> None:
        for raw in stream:  # type: ignore[attr-defined]
            self.lines.put(raw.decode(errors="replace").rstrip())

    def wait_line(self, text: str, timeout: float = TIMEOUT_S) -> str:
        end = time.monotonic() + timeout
        for ln in self.seen:
            if text in ln:
                return ln
        while time.monotonic() < end:
            try:
                ln = self.lines.get(timeout=0.2)
            except queue.Empty:
                if self.p.poll() is not None and self.lines.empty():
                    break
                continue
            self.seen.append(ln)
            if text in ln:
                return ln
        raise AssertionError(f"no line with {text!r}; got:\n" + "\n".join(self.seen))

    def finish(self, timeout: float = TIMEOUT_S) -> int:
        rc = self.p.wait(timeout)
        while not self.lines.empty():
            self.seen.append(self.lines.get())
        return rc


def run_procs(marker: str) -> list[psutil.Process]:
    """Every live process whose command line names ``marker`` (the run's own folder)."""
    found = []
    for p in psutil.process_iter(["cmdline", "status"]):
        with_marker = any(marker in a for a in (p.info["cmdline"] or []))
        if with_marker and p.info["status"] != psutil.STATUS_ZOMBIE and p.pid != os.getpid():
            found.append(p)
    return found


def node_proc(out: Path, kind: str, agent_id: int | None = None) -> psutil.Process:
    for p in run_procs(str(out)):
        args = p.info["cmdline"]
        if "hsurf.cli" in args and args[args.index("hsurf.cli") + 1] == kind and (
                agent_id is None or args[args.index("--id") + 1] == str(agent_id)):
            return p
    raise AssertionError(f"no {kind} {agent_id or ''} process of {out}")


def listening(port: int) -> bool:
    return any(c.laddr and c.laddr.port == port and c.status == psutil.CONN_LISTEN
               for c in psutil.net_connections(kind="tcp"))


def wait_until(pred: object, what: str, timeout: float = 30.0) -> None:
    end = time.monotonic() + timeout
    while not pred():  # type: ignore[operator]
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def assert_nothing_left(out: Path, port: int) -> None:
    """No process of the run and nothing listening on its router's port (a new router binds)."""
    wait_until(lambda: not run_procs(str(out)), f"every process of {out} to exit")
    wait_until(lambda: not listening(port), f"port {port} to be free")
    with socket.socket() as s:  # what the next hsurf sim's router does on that port
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
        s.listen()


@pytest.fixture
def out(tmp_path: Path) -> Iterator[Path]:
    """The run's folder; whatever the test's verdict, no process of it outlives the test."""
    d = tmp_path / "run"
    yield d
    for p in run_procs(str(d)):
        p.kill()


def sim(out: Path, port: int, duration_s: float, *extra: str) -> Cli:
    return Cli(["sim", "--agents", "2", "--duration", f"{duration_s:g}", "--out", str(out),
                "--listen", f"tcp/127.0.0.1:{port}", "-q", "--set", "output.figure=false",
                *extra])


def metrics(out: Path) -> dict[str, object]:
    return json.loads((out / "metrics.json").read_text())


def distributed(out: Path) -> dict[str, object]:
    """The launcher's own record of the run (whatever the clock)."""
    return json.loads((out / "distributed.json").read_text())


def test_agent_killed_for_good(out: Path) -> None:
    """On the default clock (lockstep): the run goes to its end without agent2, exit 0."""
    port = free_tcp_port()
    run = sim(out, port, 300)
    run.wait_line("t = 0: the mission starts")
    node_proc(out, "agent", 2).send_signal(signal.SIGKILL)
    line = run.wait_line("agent2 died (killed by SIGKILL)")
    assert "the swarm goes on" in line and str(out / "logs" / "agent2.cmd") in line
    assert run.finish() == 0, "\n".join(run.seen)
    d = distributed(out)
    assert d["complete"] is True and d["lockstep"]["end_t"] == 300.0
    ev = [(e["node"], e["event"], e["exit_code"]) for e in d["events"]]
    assert ev == [("agent2", "died", -9)]
    t_died = d["events"][0]["t"]
    assert 0 < t_died < 300
    assert d["downtime_s"]["agent2"] == pytest.approx(300 - t_died, abs=0.01)
    assert d["downtime_s"]["agent1"] == 0.0 and d["restarted_by_hand"] == []
    # The time master saw the same: agent2 dropped from the barrier, nobody else.
    assert [(e[0], e[1]) for e in d["lockstep"]["events"]] == [("agent2", "dropped")]
    assert d["schedule"]["1"]["successes"] > 0  # agent1 ranged to the end
    assert "incomplete" not in metrics(out) and metrics(out)["run"] is not None
    rows = (out / "trajectory.csv").read_text().splitlines()
    assert any(",agent2," in r for r in rows)  # its vehicle stays in the water, recorded
    assert_nothing_left(out, port)


def test_floater_killed_and_restarted_by_hand(out: Path) -> None:
    """The Floater SIGKILLed and started again by hand from its .cmd file: it rejoins.

    On the scaled clock: a restart by hand takes wall time, which the scaled clock turns into a
    fixed simulated span whatever the load (on lockstep the span depends on how busy the CPUs
    are, and a fast run could end first)."""
    port = free_tcp_port()
    # 20 s wall; a generous stop timeout: the hand-started Floater must stop by itself at the end.
    run = sim(out, port, 400, "--time-scale", "20", "--stop-timeout", "60")
    run.wait_line("t = 0: the mission starts")
    node_proc(out, "floater").send_signal(signal.SIGKILL)
    line = run.wait_line("floater died (killed by SIGKILL)")
    cmd = out / "logs" / "floater.cmd"
    assert str(cmd) in line  # the log says how to restart it
    # The operator restarts it by hand, with its own command line, from another shell.
    by_hand = subprocess.Popen(["sh", str(cmd)], env=ENV, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        run.wait_line("floater rejoined")
        rc = run.finish()
        assert rc == 0, "\n".join(run.seen)
        assert by_hand.wait(30) == 0  # the launcher stopped it at the end of the run (SIGTERM)
    finally:
        if by_hand.poll() is None:
            by_hand.kill()
    d = distributed(out)
    assert d["complete"] is True
    assert metrics(out)["distributed"]["events"] == d["events"]  # scaled: in metrics.json too
    ev = [(e["node"], e["event"], e["exit_code"]) for e in d["events"]]
    assert ev == [("floater", "died", -9), ("floater", "rejoined", None)]
    t = {e["event"]: e["t"] for e in d["events"]}
    assert 0 <= t["died"] <= t["rejoined"] < 400
    assert d["downtime_s"]["floater"] == pytest.approx(t["rejoined"] - t["died"], abs=0.01)
    assert d["downtime_s"]["agent1"] == d["downtime_s"]["agent2"] == 0.0
    assert d["restarted_by_hand"] == ["floater"]
    print(f"events {d['events']}; downtime {d['downtime_s']}; stop {d['stop_s']} s")
    # The restarted Floater (a fresh scheduler: its counts start at its start) ranged both
    # agents again. (Whether the last schedule has both active depends on the load: on the
    # scaled clock a starved process misses pings.)
    for a in ("1", "2"):
        assert d["schedule"][a]["successes"] > 0, d["schedule"]
    assert metrics(out)["run"] is not None
    assert_nothing_left(out, port)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP])
def test_signal_stops_every_process_thrust_zero_first(out: Path, sig: signal.Signals) -> None:
    import asyncio

    from common import messages as m
    from common.keys import Keys
    from common.zenoh_bus import ZenohBus

    port = free_tcp_port()
    # A generous stop timeout: on a loaded machine the graceful stop may need more than the
    # default 2 s, after which the launcher SIGKILLs (see the test below); here every node must
    # stop by itself, agents first with thrust zero.
    # Long enough never to end by itself before the signal, however fast lockstep runs.
    run = sim(out, port, 100_000, "--record", str(out / "run.mcap"), "--stop-timeout", "60")
    run.wait_line("every node is up")
    last: dict[str, float] = {}  # agent -> surge of its last vehicle command
    seen = threading.Event()

    async def observe(stop: threading.Event) -> None:
        conf = json.loads((out / "zenoh" / "observer.json").read_text())
        bus = await ZenohBus.open(mode="client", connect=[f"tcp/127.0.0.1:{port}"],
                                  config_json=conf)
        try:
            k = Keys("sim")
            sub = bus.subscribe([k.vehicle_cmd("agent1"), k.vehicle_cmd("agent2"),
                                 k.clock_progress()])
            t = [0.0]  # simulated time: the launcher's own record of it is clock/progress too
            while not stop.is_set():
                s = await sub.get_timeout(0.2)
                if s is not None and s.key == k.clock_progress():
                    t[0] = max(t[0], m.decode(m.ClockGrant, s.payload).t)
                elif s is not None:
                    last[s.key.split("/")[-2]] = m.decode(m.VehicleCommand, s.payload).surge_n
                if len(last) == 2 and all(v > 0 for v in last.values()) and t[0] > 0:
                    seen.set()
        finally:
            await bus.close()

    stop_observer = threading.Event()
    th = threading.Thread(target=asyncio.run, args=(observe(stop_observer),), daemon=True)
    th.start()
    try:
        wait_until(seen.is_set, "both agents thrusting", TIMEOUT_S)
        run.p.send_signal(sig)
        rc = run.finish()
        assert rc == 128 + sig, "\n".join(run.seen)
        assert_nothing_left(out, port)
    finally:
        stop_observer.set()
        th.join(30)
    assert last == {"agent1": 0.0, "agent2": 0.0}  # the agents' last word: thrust zero
    d = distributed(out)
    assert d["complete"] is False and sig.name in d["incomplete_reason"]
    assert sig.name in metrics(out)["incomplete"]  # the results say so themselves
    assert set(d["exit_codes"].values()) == {0}, d["exit_codes"]  # all stopped, none killed
    assert 0 < d["t_end_s"] < 100_000
    print(f"{sig.name}: every child stopped {d['stop_s']:.2f} s after the signal")
    from mcap.reader import make_reader

    with (out / "run.mcap").open("rb") as f:  # finalized: it has its summary
        assert make_reader(f).get_summary() is not None


@pytest.mark.parametrize("victim", ["router", "emulator"])
def test_router_or_emulator_lost_ends_the_run_with_results(out: Path, victim: str) -> None:
    port = free_tcp_port()
    run = sim(out, port, 2000)
    run.wait_line("t = 0: the mission starts")
    if victim == "router":
        p = next(p for p in run_procs(str(out)) if p.info["cmdline"][3:4] == ["router"])
    else:
        p = node_proc(out, "emulator")
    p.send_signal(signal.SIGKILL)
    run.wait_line(f"the {victim}")  # ... died (killed by SIGKILL) ...: the run cannot go on
    assert run.finish() == 1, "\n".join(run.seen)
    assert any("run incomplete" in ln for ln in run.seen)
    assert_nothing_left(out, port)
    assert victim in metrics(out)["incomplete"]
    d = distributed(out)
    assert d["complete"] is False
    assert (victim, "died", -9) in [(e["node"], e["event"], e["exit_code"]) for e in d["events"]]


def test_launcher_sigkilled_its_children_follow(out: Path) -> None:
    port = free_tcp_port()
    run = sim(out, port, 2000)
    run.wait_line("every node is up")
    procs = run_procs(str(out))
    assert len(procs) == 6  # the launcher, router, emulator, floater, 2 agents
    groups = {os.getpgid(p.pid) for p in procs if p.pid != run.p.pid}
    assert len(groups) == 1 and groups != {os.getpgid(run.p.pid)}  # theirs, not the launcher's
    run.p.send_signal(signal.SIGKILL)  # no handler runs: the kernel tells the children
    run.finish()
    assert_nothing_left(out, port)


def test_stop_goes_by_rank_and_kills_what_ignores_sigterm(tmp_path: Path) -> None:
    """The stop order (agents, then Floater and emulator, then router) and the deadline: a
    child that ignores SIGTERM is SIGKILLed; the others get SIGTERM in order all the same."""
    from common.config import load
    from hsurf.launcher import Launcher, Proc

    # A generous timeout: the well-behaved ones must exit by themselves however loaded the
    # machine (the one that ignores SIGTERM costs 30 % of it, then the kill comes at 85 %).
    la = Launcher(load(None, {"agents": 1}), tmp_path, "tcp/127.0.0.1:1", 1.0,
                  stop_timeout_s=20.0)
    order = tmp_path / "order"
    code = ("import signal, sys, time\n"
            "name, ignore = sys.argv[1], sys.argv[2] == '1'\n"
            "def on_term(*_):\n"
            f"    open({str(order)!r}, 'a').write(name + '\\n')\n"
            "    if not ignore: sys.exit(0)\n"
            "signal.signal(signal.SIGTERM, on_term)\n"
            "print('ready', flush=True)\n"
            "while True: time.sleep(1)\n")
    try:
        for name, ignore in (("agent1", "1"), ("floater", "0"), ("emulator", "0"),
                             ("router", "0")):
            p = subprocess.Popen([sys.executable, "-c", code, name, ignore],
                                 stdout=subprocess.PIPE, process_group=la.pgid or 0)
            assert p.stdout is not None and p.stdout.readline() == b"ready\n"
            if la.pgid is None:
                la.pgid = p.pid
                la.pgids.append(p.pid)
            la.procs.append(Proc(name, p, tmp_path / f"{name}.log"))
        assert {os.getpgid(p.popen.pid) for p in la.procs} == {la.pgid}  # one group
        codes = la.stop_all()
    finally:
        for p in la.procs:
            if p.popen.poll() is None:
                p.popen.kill()
    assert codes == {"agent1": -9, "floater": 0, "emulator": 0, "router": 0}
    got = order.read_text().split()
    assert got[0] == "agent1" and set(got[1:3]) == {"floater", "emulator"} and got[3] == "router"


@pytest.mark.parametrize("watch", ["pdeathsig", "poll"])
def test_a_node_dies_with_the_process_that_started_it(watch: str) -> None:
    """Both ways a child learns that the launcher is gone: PR_SET_PDEATHSIG, and the watchdog
    thread (a child started from another thread than the main one, or not on Linux)."""
    port = free_tcp_port()
    env = {"HSURF_SUPERVISOR_POLL": "1"} if watch == "poll" else {}
    parent = subprocess.Popen([sys.executable, "-c", (
        "import os, subprocess, sys, time\n"
        f"env = {{**os.environ, 'HSURF_SUPERVISOR_PID': str(os.getpid()), **{env!r}}}\n"
        "p = subprocess.Popen([sys.executable, '-m', 'hsurf.cli', 'router', '--listen', "
        f"'tcp/127.0.0.1:{port}'], env=env)\n"
        "print(p.pid, flush=True)\n"
        "time.sleep(600)\n")], env=ENV, stdout=subprocess.PIPE)
    try:
        assert parent.stdout is not None
        child = psutil.Process(int(parent.stdout.readline()))
        wait_until(lambda: listening(port), "the router to listen", TIMEOUT_S)
        parent.send_signal(signal.SIGKILL)  # nothing of the parent runs: the child must notice
        parent.wait(30)
        child.wait(60)  # (not our child: its exit code is its new parent's)
        assert not child.is_running()
        wait_until(lambda: not listening(port), f"port {port} to be free")
    finally:
        parent.kill()


@pytest.fixture(scope="module")
def router(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    port = free_tcp_port()
    r = Cli(["router", "--listen", f"tcp/127.0.0.1:{port}"])
    r.wait_line("listening on")
    yield f"tcp/127.0.0.1:{port}"
    r.p.send_signal(signal.SIGTERM)
    r.finish(30)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP])
@pytest.mark.parametrize("tool", ["monitor", "record"])
def test_monitor_and_record_stop_on_signal(router: str, tmp_path: Path, tool: str,
                                           sig: signal.Signals) -> None:
    from mcap.reader import make_reader

    mcap = tmp_path / "x.mcap"
    web = free_tcp_port()
    args = (["monitor", "--listen", f"127.0.0.1:{web}", "--record", str(mcap)]
            if tool == "monitor" else ["record", "--out", str(mcap)])
    cli = Cli([*args, "--connect", router])
    cli.wait_line("dashboard on" if tool == "monitor" else "recording fleet")
    cli.p.send_signal(sig)
    assert cli.finish(60) == 0, "\n".join(cli.seen)
    assert not listening(web)
    with mcap.open("rb") as f:  # finalized: footer and summary written
        assert make_reader(f).get_summary() is not None
