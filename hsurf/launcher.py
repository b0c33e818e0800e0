"""``hsurf sim``: the distributed simulation, every service its own OS process over Zenoh.

The launcher starts ``hsurf router`` (a Zenoh router embedded in Python), then the emulator, the
floater and one process per agent, all with the same resolved scenario and, on the scaled clock,
the same ``--time-scale`` and ``--epoch-file OUT/epoch``: the launcher waits for every node's
liveliness token, then writes the epoch (the Unix time of simulated t = 0, a moment ahead) there,
so a slow start (a loaded machine) delays t = 0 instead of failing the launch. It records the
ground truth (``sim/truth/*``) for the whole run, stops the processes (agents first, router
last) and writes the same ``metrics.json``, ``trajectory.csv`` and ``figure.png`` as ``hsurf run``.

Supervision (docs/distributed.md): the children share one process group and die with the
launcher (``PR_SET_PDEATHSIG``, :func:`hsurf.nodes.watch_supervisor`); a Floater or agent that
dies is logged and recorded and the swarm goes on; one restarted by hand with its command line
(``OUT/logs/<node>.cmd``) rejoins, seen by its liveliness token; SIGINT, SIGTERM and SIGHUP stop
every child and the results of what was recorded are always written.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.clock import ScaledClock
from common.config import ScenarioConfig
from common.keys import FLOATER, Keys, agent_node, is_concrete

# The ACL and the credentials live in hsurf.access; re-exported for hand-built launchers (tests).
from hsurf.access import ROLE_FIELD, access_control, write_credentials  # noqa: F401


class LaunchError(RuntimeError):
    pass


def write_scenario_files(cfg: ScenarioConfig, out: Path) -> Path:
    """``OUT/scenario.json`` with the fleet key redacted (world-readable, a result file) and the
    full scenario in ``OUT/zenoh/scenario.json`` (0600 in a 0700 folder, beside the
    credentials), whose path the processes get on their command line."""
    from common.files import private_dir, write_atomic, write_private

    write_atomic(out / "scenario.json",
                 json.dumps(cfg.redacted_dict(), indent=2, sort_keys=True) + "\n")
    return write_private(private_dir(out / "zenoh") / "scenario.json",
                         json.dumps(cfg.to_dict(), indent=2, sort_keys=True) + "\n")


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def connect_endpoint(listen: str) -> str:
    """Where clients connect for a router listening on ``listen`` (0.0.0.0 -> 127.0.0.1)."""
    return listen.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]")


# The run cannot go on without these: the bus and the simulated world.
CRITICAL = ("router", "emulator")
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
# Set in every child's environment: the node dies with the launcher (hsurf.nodes.watch_supervisor).
SUPERVISOR_ENV = "HSURF_SUPERVISOR_PID"
SUPERVISOR_POLL_ENV = "HSURF_SUPERVISOR_POLL"
END_STOP_S = 30.0  # the stop timeout after a run that went to its end
END_WAIT_S = 60.0  # lockstep's end: how long the nodes may take to end by themselves
AGENTS_SHARE = 0.3  # of the stop timeout, for the agents (thrust to zero) before the others


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen[bytes]
    log_path: Path
    cmd_path: Path | None = None


@dataclass
class NodeEvent:
    t: float  # simulated seconds
    node: str
    event: str  # "died" | "rejoined"
    exit_code: int | None  # None: not known (a node restarted by hand died, or a rejoin)

    def as_dict(self) -> dict[str, Any]:
        return {"t": round(self.t, 3), "node": self.node, "event": self.event,
                "exit_code": self.exit_code}


class Supervision:
    """Which node is up, from its process's exit and its liveliness token; no I/O, explicit time.

    A node is *up* once its token is seen. It *died* when the launcher's process for it exits
    (exit code known) or, for a node restarted by hand (no process of the launcher's), when its
    token vanishes. A dead node whose token comes back has *rejoined*. A token that vanishes
    while the launcher's process still runs is not a death (a router hiccup); it is counted.
    """

    def __init__(self, nodes: list[str]) -> None:
        self.nodes = list(nodes)
        self.state: dict[str, str] = dict.fromkeys(nodes, "starting")  # starting|up|down
        self.events: list[NodeEvent] = []
        self.down_since: dict[str, float] = {}
        self.downtime_s: dict[str, float] = dict.fromkeys(nodes, 0.0)
        self.by_hand: set[str] = set()  # rejoined with no live process of the launcher's
        self.token_flaps: dict[str, int] = dict.fromkeys(nodes, 0)

    def token(self, node: str, present: bool, t: float, process_running: bool
              ) -> NodeEvent | None:
        if node not in self.state:
            return None
        st = self.state[node]
        if present:
            if st == "down":
                self.state[node] = "up"
                if not process_running:  # no process of the launcher's: started by hand
                    self.by_hand.add(node)
                self.downtime_s[node] += max(0.0, t - self.down_since.pop(node))
                return self._event(t, node, "rejoined", None)
            self.state[node] = "up"
            return None
        if st == "up":
            if process_running:
                self.token_flaps[node] += 1
                return None
            return self._died(node, t, None)
        return None

    def exited(self, node: str, code: int | None, t: float) -> NodeEvent | None:
        if self.state.get(node) == "down":
            return None
        return self._died(node, t, code)

    def _died(self, node: str, t: float, code: int | None) -> NodeEvent:
        self.state[node] = "down"
        self.down_since[node] = t
        return self._event(t, node, "died", code)

    def _event(self, t: float, node: str, event: str, code: int | None) -> NodeEvent:
        e = NodeEvent(t, node, event, code)
        self.events.append(e)
        return e

    def down(self) -> list[str]:
        return [n for n in self.nodes if self.state[n] == "down"]

    def close(self, t: float) -> dict[str, float]:
        """Per node simulated seconds down, counting the nodes still down at ``t``."""
        out = dict(self.downtime_s)
        for n, since in self.down_since.items():
            out[n] += max(0.0, t - since)
        return {n: round(v, 3) for n, v in out.items()}


def run_processes(marker: str) -> list[tuple[int, list[str]]]:
    """Processes (pid, argv) whose command line has ``marker`` as an argument, from /proc (Linux;
    elsewhere none): the nodes of one run, including those restarted by hand."""
    found: list[tuple[int, list[str]]] = []
    me = os.getpid()
    with contextlib.suppress(OSError):
        for d in os.listdir("/proc"):
            if not d.isdigit() or int(d) == me:
                continue
            try:
                argv = Path(f"/proc/{d}/cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            args = [a.decode(errors="replace") for a in argv if a]
            if marker in args and "hsurf.cli" in args:
                found.append((int(d), args))
    return found


def _node_of(args: list[str]) -> str:
    """The node name of an ``hsurf.cli`` command line."""
    i = args.index("hsurf.cli")
    kind = args[i + 1] if i + 1 < len(args) else "?"
    if kind == "agent" and "--id" in args:
        return agent_node(int(args[args.index("--id") + 1]))
    return FLOATER if kind == "floater" else kind


@dataclass
class Launcher:
    cfg: ScenarioConfig
    out: Path
    listen: str
    time_scale: float
    start_delay_s: float = 8.0
    procs: list[Proc] = field(default_factory=list)
    extra_args: list[str] = field(default_factory=list)
    env: dict[str, str] = field(default_factory=dict)
    zenoh_files: dict[str, Path] = field(default_factory=dict)  # user -> config (secure runs)
    node_args: dict[str, list[str]] = field(default_factory=dict)  # process -> extra (--hil)
    # The children's process group, led by the first child: in the launcher's session but not
    # its group, so a terminal's Ctrl-C or hang-up reaches the launcher only, which stops them in
    # order. (A new group only if every member of the old one is gone.)
    pgid: int | None = None
    pgids: list[int] = field(default_factory=list)
    stop_timeout_s: float = 2.0  # every child stopped within this (SIGKILL for the slow ones)
    clock: str = "scaled"  # or "lockstep": virtual time granted by the emulator
    router_wait_s: float = 60.0  # how long a node retries to reach the router at start
    # Scaled clock: the nodes wait for this file to hold the epoch, written once all are up
    # (start_delay_s is then how long they may take to come up); None: --epoch at launch.
    epoch_file: Path | None = None
    scenario_json: Path | None = None

    def _zargs(self, user: str) -> list[str]:
        f = self.zenoh_files.get(user)
        return ["--zenoh-config", str(f)] if f else []

    def _spawn(self, name: str, args: list[str]) -> Proc:
        """Start one child in the run's process group, its output in ``logs/<name>.log`` and its
        command line in ``logs/<name>.cmd`` (a shell script: restart the node by hand with it)."""
        logs = self.out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        log_path, cmd_path = logs / f"{name}.log", logs / f"{name}.cmd"
        cmd = [sys.executable, "-m", "hsurf.cli", *args]
        pass_env = dict(self.env)
        if "PYTHONPATH" in os.environ and "PYTHONPATH" not in pass_env:
            pass_env["PYTHONPATH"] = os.environ["PYTHONPATH"]
        line = shlex.join([*(["env", *(f"{k}={v}" for k, v in pass_env.items())]
                             if pass_env else []), *cmd])
        cmd_path.write_text(f"#!/bin/sh\n# hsurf sim: {name}; run this to restart it by hand "
                            f"(it rejoins the run)\nexec {line}\n")
        cmd_path.chmod(0o700)
        env = {**os.environ, **self.env, "PYTHONUNBUFFERED": "1",
               SUPERVISOR_ENV: str(os.getpid())}
        if threading.current_thread() is not threading.main_thread():
            env[SUPERVISOR_POLL_ENV] = "1"  # PDEATHSIG would follow this thread, not us
        with log_path.open("wb") as f:
            f.write(f"# {line}\n".encode())
            f.flush()
            try:  # one process group for the run, led by the first child (the router)
                p = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, env=env,
                                     process_group=self.pgid or 0)
            except (subprocess.SubprocessError, PermissionError):  # that group is gone: a new one
                p = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, env=env, process_group=0)
                self.pgid = None
        if self.pgid is None:
            self.pgid = p.pid
            self.pgids.append(p.pid)
        proc = Proc(name, p, log_path, cmd_path)
        self.procs.append(proc)
        return proc

    def node_names(self) -> list[str]:
        return ["emulator", FLOATER, *(agent_node(i) for i in range(1, self.cfg.agents + 1))]

    def current(self, name: str) -> Proc | None:
        """The latest process started for ``name``."""
        return next((p for p in reversed(self.procs) if p.name == name), None)

    def start_router(self) -> Proc:
        """Spawn the router and wait until it listens."""
        self.spawn_router()
        return self.wait_router()

    def spawn_router(self) -> Proc:
        return self._spawn("router", ["router", "--listen", self.listen,
                                      *self._zargs("router"), *self.extra_args])

    def wait_router(self) -> Proc:
        proc = next(p for p in self.procs if p.name == "router")
        host_port = self.listen.split("/", 1)[1]
        host, _, port = host_port.rpartition(":")
        host = "127.0.0.1" if host in ("0.0.0.0", "") else host.strip("[]")
        # As long as the nodes retry to reach it: started with them, it shares the cores.
        wait_s = max(15.0, self.router_wait_s)
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            if proc.popen.poll() is not None:
                raise LaunchError(f"router exited with {proc.popen.returncode}: "
                                  f"{proc.log_path.read_text()[-2000:]}")
            with contextlib.suppress(OSError), socket.create_connection((host, int(port)), 0.2):
                return proc
            time.sleep(0.05)
        raise LaunchError(f"router did not listen on {self.listen} within {wait_s:g} s")

    def start_services(self, scenario_json: Path, epoch: float) -> None:
        self.scenario_json = scenario_json
        clock = (["--clock", "lockstep"] if self.clock == "lockstep" else
                 ["--clock", "scaled",
                  *(["--epoch-file", str(self.epoch_file)] if self.epoch_file is not None
                    else ["--epoch", f"{epoch:.6f}"]),
                  "--time-scale", f"{self.time_scale:g}"])
        # --wait: the nodes start while the router does (each retries until it listens).
        common = ["--connect", connect_endpoint(self.listen), "--fleet", self.cfg.fleet,
                  "--wait", f"{self.router_wait_s:g}", *clock, *self.extra_args]
        na = self.node_args
        self._spawn("emulator", ["emulator", str(scenario_json), *common,
                                 *self._zargs("emulator"), *na.get("emulator", [])])
        self._spawn(FLOATER, ["floater", str(scenario_json), *common, *self._zargs(FLOATER),
                              *na.get(FLOATER, [])])
        for i in range(1, self.cfg.agents + 1):
            n = agent_node(i)
            self._spawn(n, ["agent", str(scenario_json), "--id", str(i), *common,
                            *self._zargs(n), *na.get(n, [])])

    def strays(self) -> list[tuple[int, str]]:
        """Nodes of this run that the launcher did not start (restarted by hand): (pid, node)."""
        if self.scenario_json is None:
            return []
        mine = {p.popen.pid for p in self.procs}
        return [(pid, _node_of(args)) for pid, args in run_processes(str(self.scenario_json))
                if pid not in mine]

    def stop_rank(self, rank: int, deadline: float) -> None:
        """SIGTERM every live process of one rank (0 agents, 1 floater and emulator, 2 router),
        those restarted by hand too; wait for them until ``deadline`` (monotonic)."""
        members = [p for p in self.procs if _rank(p.name) == rank and p.popen.poll() is None]
        for p in members:
            with contextlib.suppress(ProcessLookupError):
                p.popen.send_signal(signal.SIGTERM)
        strays = [pid for pid, node in self.strays() if _rank(node) == rank]
        for pid in strays:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGTERM)
        while time.monotonic() < deadline:
            if all(p.popen.poll() is not None for p in members) and not any(
                    _pid_alive(pid) for pid in strays):
                return
            time.sleep(0.02)

    def stop_all(self, timeout_s: float | None = None, *,
                 keep_router: bool = False) -> dict[str, int | None]:
        """Stop every child within ``timeout_s`` (default :attr:`stop_timeout_s`): SIGTERM by
        rank (agents first: thrust to zero, then the Floater and the emulator, the router last
        unless ``keep_router``), then, at 85 % of it, SIGKILL to the whole process group and to
        the nodes restarted by hand. Returns the exit code per node (-9: it had to be killed)."""
        timeout_s = self.stop_timeout_s if timeout_s is None else timeout_s
        t0 = time.monotonic()
        for rank, share in ((0, AGENTS_SHARE), (1, 0.6), (2, 0.85)):
            if rank < 2 or not keep_router:
                self.stop_rank(rank, t0 + share * timeout_s)
        if not keep_router:
            for pgid in self.pgids:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(pgid, signal.SIGKILL)
        for pid, node in self.strays():
            if _rank(node) < 2 or not keep_router:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.kill(pid, signal.SIGKILL)
        codes: dict[str, int | None] = {}
        for p in self.procs:
            if keep_router and _rank(p.name) == 2:
                continue
            if p.popen.poll() is None:
                p.popen.kill()
            codes[p.name] = p.popen.wait()
        return codes


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    with contextlib.suppress(OSError):  # a zombie is not alive
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    return True


def _rank(name: str) -> int:
    if name.startswith("agent"):
        return 0
    return 1 if name in (FLOATER, "emulator") else 2


class RunIncomplete(LaunchError):
    """The run ended before its duration (a signal, the router or the emulator died, a node
    never came up). The results of what was recorded are written all the same (``metrics``,
    with ``distributed.complete`` false)."""

    def __init__(self, reason: str, metrics: dict[str, Any], signum: int | None = None) -> None:
        super().__init__(reason)
        self.metrics = metrics
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum if self.signum else 1


class _Stopped(BaseException):  # raised by a signal handler, like KeyboardInterrupt
    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


@dataclass
class RunState:
    """What the run has gathered so far; kept outside :func:`_record` so that whatever ends the
    run, the results of what was recorded can be written."""

    sup: Supervision
    rec: Any = None  # hsurf.simulation.TruthRecorder once the bus is open
    info: dict[str, Any] = field(default_factory=dict)
    reason: str | None = None  # why the run is incomplete; None: it ran its duration
    signum: int | None = None
    t_end: float = 0.0
    t_stop: float | None = None  # time.monotonic() when the stop began (a signal, the end)


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _code(c: int | None) -> str:
    if c is None:
        return "exit code unknown"
    if c < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-c).name}"
    return f"exit {c}"


async def _record(launcher: Launcher, epoch: float, progress: Any,
                  ready: Any = None, record: Any = None, *, st: RunState | None = None,
                  say: Any = _say) -> tuple[Any, dict[str, Any]]:
    """Record the truth and supervise the nodes until the run's end, a stop signal or the loss
    of the router or the emulator; ``st`` keeps what was gathered whatever happens.

    Supervision looks only at process state and liveliness tokens, not at the clock: the
    scaled clock or the lockstep grants only say what simulated time it is."""
    from common.zenoh_bus import ZenohBus
    from hsurf.simulation import TruthRecorder

    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    st = st or RunState(Supervision([*launcher.node_names(), "router"]))
    sup = st.sup
    sup.state["router"] = "up"  # it has no token: its process says

    def on_signal(signum: int) -> None:
        st.signum = st.signum or signum
        st.t_stop = st.t_stop or time.monotonic()
        stop.set()

    for sig in STOP_SIGNALS:
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, on_signal, sig)

    cfg = launcher.cfg
    keys = Keys(cfg.fleet)
    lockstep = launcher.clock == "lockstep"
    clock = ScaledClock(epoch=epoch, scale=launcher.time_scale)
    granted = [0.0]  # lockstep: the latest simulated time the master granted

    def now() -> float:
        return granted[0] if lockstep else clock.now()

    zconf = None
    if "recorder" in launcher.zenoh_files:
        zconf = json.loads(launcher.zenoh_files["recorder"].read_text())
    bus = await ZenohBus.open(mode="client", connect=[connect_endpoint(launcher.listen)],
                              config_json=zconf)
    mcap = mcap_task = None
    reported: set[int] = set()  # pids whose exit is recorded
    ready_nodes: set[str] = set()
    lost_nodes: list[str] = []  # those the run cannot go on without, dead

    def poll() -> str | None:
        """Record the exits; the first node the run cannot go on without, if one died."""
        for p in launcher.procs:
            code = p.popen.poll()
            if code is None or p.popen.pid in reported or launcher.current(p.name) is not p:
                continue
            reported.add(p.popen.pid)
            ev = sup.exited(p.name, code, now())
            if ev is None or p.name not in ready_nodes | {"router"}:
                continue
            if p.name in CRITICAL:
                say(f"hsurf sim: the {_critical(p.name, lockstep)} died ({_code(code)}) at "
                    f"t = {ev.t:.1f} s: the run cannot go on without it; stopping (logs in "
                    f"{p.log_path})")
                lost_nodes.append(p.name)
            else:
                say(f"hsurf sim: {p.name} died ({_code(code)}) at t = {ev.t:.1f} s; the swarm "
                    f"goes on without it. Restart it by hand: sh {p.cmd_path}")
        return lost_nodes[0] if lost_nodes else None

    def on_token(s: Any) -> None:
        if not is_concrete(s.key):  # a wildcard token is nobody's
            return
        node = s.key.rsplit("/", 1)[-1]
        present = s.payload == b"+"
        if not present:
            poll()  # an exit first, with its code, before the token's loss
        p = launcher.current(node)
        running = p is not None and p.popen.poll() is None
        ev = sup.token(node, present, now(), running)
        if ev is not None and ev.event == "rejoined":
            say(f"hsurf sim: {node} rejoined at t = {ev.t:.1f} s (down "
                f"{sup.downtime_s[node]:.1f} s in all)")
        elif ev is not None:
            say(f"hsurf sim: {node} (restarted by hand) died at t = {ev.t:.1f} s; the swarm "
                f"goes on without it")

    def status() -> str:
        return ", ".join(f"{n} down" for n in sup.down())

    follow: asyncio.Task[dict[str, Any]] | None = None
    try:
        if record is not None:  # every bus sample of the run, from before t = 0
            from hsurf.recording import McapRecorder

            # Lockstep: fleet time is virtual, the newest t seen is the clock of untimed samples.
            mcap = McapRecorder(bus, keys, record, epoch=epoch,
                                clock=None if lockstep else clock)
            mcap_task = asyncio.create_task(mcap.run())
        alive = bus.subscribe_alive(keys.alive("**"))
        st.rec = rec = TruthRecorder(bus, keys)
        rec_task = asyncio.create_task(rec.run())
        sched_sub = bus.subscribe(keys.floater_schedule(), maxsize=4)
        if lockstep:  # the master waits for every node before t = 0: no epoch, only patience
            epoch = time.time() + 60.0 + cfg.agents
            follow = asyncio.create_task(_follow_lockstep(
                launcher, bus, (lambda t: progress(t, status())) if progress else None, rec,
                granted))
        want = launcher.node_names()
        t_alive = time.time()
        if launcher.epoch_file is not None:  # t = 0 is set once all are up: time to come up
            epoch = t_alive + launcher.start_delay_s
        # 1. Every node up before t = 0; one that never comes up fails the launch.
        while not all(sup.state[n] == "up" for n in want):
            if stop.is_set():
                break
            left = epoch - 0.5 - time.time()
            missing = [n for n in want if sup.state[n] != "up"]
            dead = [p for p in launcher.procs if p.popen.poll() is not None]
            if dead or left <= 0:
                st.reason = ((f"not up within {launcher.start_delay_s:g} s: "
                              if launcher.epoch_file is not None else "not up by t = 0: ")
                             + ", ".join(missing) if not dead else
                             "exited before it was up: " + ", ".join(
                                 f"{p.name} ({_code(p.popen.returncode)}, see {p.log_path})"
                                 for p in dead))
                return rec, st.info
            s = await alive.get_timeout(min(left, 0.25))
            if s is not None:
                on_token(s)
        st.info.update(alive_after_s=round(time.time() - t_alive, 3), alive_at=time.time(),
                       nodes=sorted(n for n in want if sup.state[n] == "up"))
        if launcher.epoch_file is not None and not stop.is_set():
            from common.files import write_atomic

            # A moment ahead: every node polls the file (50 ms) and must reach t = 0 together.
            epoch = time.time() + 1.0 + 0.1 * len(want)
            write_atomic(launcher.epoch_file, f"{epoch:.6f}\n")
            clock.epoch = epoch
            if mcap is not None:
                mcap.epoch = epoch
            st.info["epoch_unix_s"] = round(epoch, 6)
        if not stop.is_set():
            ready_nodes.update(want)
            say(f"hsurf sim: every node is up ({', '.join(sorted(want))}); a node that dies is "
                f"logged and the swarm goes on; restart one by hand with sh "
                f"{launcher.out / 'logs'}/<node>.cmd")
            if ready is not None:
                ready(launcher)
        # 2. The run: supervision by process state and liveliness, whatever the clock.
        started = False
        while not stop.is_set():
            t = now()
            if follow.done() if follow is not None else t >= cfg.duration_s:
                break
            if not started and (t > 0.0 if lockstep else t >= 0.0):  # lockstep: a first grant
                started = True
                say(f"hsurf sim: t = 0: the mission starts ({cfg.duration_s:g} simulated s)")
            wait = 0.25 if lockstep else min(
                0.25, max(0.01, (cfg.duration_s - t) / launcher.time_scale))
            if follow is not None:  # lockstep: the end grant ends this wait at once
                get = asyncio.ensure_future(alive.get_timeout(wait))
                await asyncio.wait({get, follow}, return_when=asyncio.FIRST_COMPLETED)
                if not get.done():
                    get.cancel()  # (a sample stays queued until a get takes it)
                    await asyncio.gather(get, return_exceptions=True)
                s = get.result() if get.done() and not get.cancelled() else None
            else:
                s = await alive.get_timeout(wait)
            if now() >= cfg.duration_s:  # lockstep's end grant: the nodes end by themselves now
                continue
            while s is not None:
                on_token(s)
                s = alive.get_nowait()
            lost = poll()
            if lost == "emulator" and lockstep:
                # The master exits right after its end grant, which may still be on its way.
                end = time.monotonic() + 2.0
                while now() < cfg.duration_s and time.monotonic() < end:
                    await asyncio.sleep(0.05)
                if now() >= cfg.duration_s:
                    continue
            if lost is not None:
                st.reason = (f"the {_critical(lost, lockstep)} died at t = {now():.1f} s "
                             "before the end of the run")
                if lockstep and lost == "emulator":
                    # The nodes see the master's token go and end by themselves (exit 3).
                    deadline = time.monotonic() + END_WAIT_S
                    while time.monotonic() < deadline and any(
                            p.popen.poll() is None for p in launcher.procs
                            if p.name != "router"):
                        await asyncio.sleep(0.05)
                break
            if progress and not lockstep:
                progress(t, status())
        if follow is not None and follow.done() and st.reason is None and not stop.is_set():
            try:
                st.info["lockstep"] = follow.result()
            except LaunchError as e:
                st.reason = str(e)
            else:  # the nodes end by themselves at the end grant (slowly on a loaded machine)
                deadline = time.monotonic() + END_WAIT_S
                while time.monotonic() < deadline and any(
                        p.popen.poll() is None for p in launcher.procs if p.name != "router"):
                    await asyncio.sleep(0.05)
        st.t_end = max(0.0, min(now(), cfg.duration_s))
        if stop.is_set():
            st.reason = (f"stopped by {signal.Signals(st.signum or signal.SIGTERM).name} at "
                         f"t = {st.t_end:.1f} s")
            say(f"hsurf sim: {st.reason}: stopping every process, agents first")
        st.t_stop = st.t_stop or time.monotonic()
        if st.reason is None and not lockstep:  # let the last truth samples arrive
            # (lockstep: the end grant came after every truth sample, same session and priority)
            await asyncio.sleep(max(0.2, 2 * cfg.output.trajectory_dt_s / launcher.time_scale))
        rec.drain()
        rec.sub.close()
        await asyncio.gather(rec_task, return_exceptions=True)
        last = None
        while (smp := sched_sub.get_nowait()) is not None:
            last = smp
        if last is not None:
            from common import messages as m

            with contextlib.suppress(m.MessageError):
                st.info["schedule"] = m.decode(m.ScheduleTelemetry, last.payload).agents
        return rec, st.info
    finally:
        if follow is not None and not follow.done():
            follow.cancel()
            await asyncio.gather(follow, return_exceptions=True)
        if mcap is not None and mcap_task is not None:
            # The nodes going offline at the end belong in the recording: stop them first
            # (agents first: their last command, thrust zero, is recorded too).
            st.t_stop = st.t_stop or time.monotonic()
            budget = launcher.stop_timeout_s if st.reason else max(launcher.stop_timeout_s,
                                                                   END_STOP_S)
            await asyncio.to_thread(launcher.stop_all, 0.7 * budget, keep_router=True)
            await mcap.wait_offline(5.0 if st.reason is None else max(
                0.1, st.t_stop + 0.8 * budget - time.monotonic()))
            mcap.close()
            await asyncio.gather(mcap_task, return_exceptions=True)
            if mcap.dropped:
                say(f"hsurf sim: --record lost {mcap.dropped} samples: the recorder fell behind "
                    "the run (its queue was full)")
        await bus.close()


def _critical(node: str, lockstep: bool) -> str:
    return "emulator (the time master)" if lockstep and node == "emulator" else node


async def _follow_lockstep(launcher: Launcher, bus: Any, progress: Any, rec: Any,
                           granted: list[float]) -> dict[str, Any]:
    """Follow the time master's grants to the end of the run (an observer: never in the
    barrier); ``granted[0]`` is the latest simulated time. A node that dies is dropped by the
    master (the run goes on, its modem silent); the master's death is seen by the supervision
    (:func:`_record`)."""
    from common import messages as m

    keys = Keys(launcher.cfg.fleet)
    grants = bus.subscribe(keys.clock_progress())
    t = 0.0
    n = 0
    t_wall = time.monotonic()
    ready_at: float | None = None  # Unix time of the master's first grant (t = 0 to every node)
    last_progress = -math.inf
    step = max(1.0, launcher.cfg.duration_s / 100)
    while True:
        s = await grants.get_timeout(1.0)
        if s is None:
            continue
        if s.key != keys.clock_progress():
            continue  # a wildcard key (hsurf/f/clock/*) is not the master's progress
        g = m.decode(m.ClockGrant, s.payload, s.key)
        if ready_at is None:
            ready_at = time.time()
        n += 1
        t = max(t, g.t)
        granted[0] = t
        if progress and (g.end or t - last_progress >= step):
            last_progress = t
            progress(t)
        if g.end:
            wall = time.monotonic() - t_wall
            if g.reason != "end":
                raise LaunchError(f"the time master ended the run at t = {t:.3f} s: {g.reason}")
            # The truth comes through another subscriber (no order between the two): wait
            # until we hold as many samples as the emulator says it published.
            want = {k: int(v) for k, v in (g.truth or {}).items()}
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline:
                rec.drain()
                if all(len(rec.rows.get(k, ())) >= v for k, v in want.items()):
                    break
                await asyncio.sleep(0.02)
            else:
                got = {k: len(rec.rows.get(k, ())) for k in want}
                raise LaunchError(f"ground truth incomplete after the end: {got} of {want}")
            return {"progress_samples": n, "end_t": t, "wall_s": round(wall, 3),
                    "ready_at": ready_at, "ended_at": time.time(),
                    "sim_s_per_wall_s": round(t / wall, 1) if wall > 0 else None,
                    "events": g.events or []}


class _NoRecord:
    rows: dict[str, list[Any]] = {}  # noqa: RUF012

    def arrays(self, node: str) -> dict[str, Any]:
        import numpy as np

        return {k: np.zeros(0) for k in ("t", "x", "y", "psi", "u", "v")}


def run_distributed(cfg: ScenarioConfig, out: Path, *, listen: str | None = None,
                    time_scale: float | None = None, start_delay_s: float | None = None,
                    progress: Any = None, figure: bool | None = None,
                    extra_args: list[str] | None = None, secure: bool = True,
                    ready: Any = None, record: str | Path | None = None,
                    hil: str | None = None, clock: str | None = None, say: Any = _say,
                    stop_timeout_s: float = 2.0) -> dict[str, Any]:
    """Run ``cfg`` as separate processes; write the same files as ``hsurf run``.

    ``clock``: ``lockstep`` (the default without ``time_scale``) runs every process on virtual
    time granted by the emulator (:mod:`common.lockstep`): deterministic, as fast as the CPUs
    allow; metrics.json then holds only what the run computed (byte-identical for a seed) and
    the launcher's own figures (wall time, exit codes, grants, gaps, supervision events) go to
    distributed.json. ``scaled`` runs them on the wall clock times ``time_scale`` (default 10).

    ``secure``: every process authenticates with its own user and random password, and the
    router enforces :func:`access_control` (default deny, each role what it needs); the files
    are in ``out/zenoh/`` (``observer.json``: an independent watching client, ``faults.json``:
    run-time faults on ``sim/fault``). ``ready(launcher)`` is called once every node is alive
    (tests use it to kill or inspect processes). ``record``: an
    MCAP file that receives every bus sample of the run (:mod:`hsurf.recording`). ``hil``: a
    modem kind (``s2c``, ``micromodem``): hardware in the loop, the real serial drivers against
    emulated devices on ptys (:mod:`hsurf.hil`). ``progress(t, status)`` is called as simulated
    time goes on (``status``: the nodes down); ``say(line)`` gets what the operator should read
    (a node died, rejoined; default: stderr).

    Supervision: a Floater or agent that dies is logged and recorded (``events``,
    ``downtime_s`` in distributed.json) and the swarm goes on; restarted by hand with its
    command line (``out/logs/<node>.cmd``) it rejoins. SIGINT, SIGTERM and SIGHUP stop every
    child (agents first; within ``stop_timeout_s``, SIGKILL for the slow ones) and so does the
    loss of the router or the emulator: the results of what was recorded are written all the
    same (metrics.json then has ``incomplete``: the reason), then :class:`RunIncomplete` is
    raised."""
    from hsurf.simulation import compute_metrics, write_results

    if clock is None:
        clock = "scaled" if time_scale is not None or hil is not None else "lockstep"
    if clock not in ("lockstep", "scaled"):
        raise LaunchError(f"clock {clock!r}: expected 'lockstep' or 'scaled'")
    if clock == "lockstep" and hil is not None:
        raise LaunchError("--hil runs on the scaled clock (serial devices cannot wait)")
    if time_scale is None:
        time_scale = 10.0
    if hil is not None:  # what the emulated modems can report (a Micro-Modem's Doppler: 0.1 m/s)
        from hsurf.hil import modem_scenario

        cfg = modem_scenario(cfg, hil)
    out = Path(out).resolve()  # the nodes' command lines name absolute paths (logs/<node>.cmd)
    out.mkdir(parents=True, exist_ok=True)
    listen = listen or f"tcp/127.0.0.1:{free_tcp_port()}"
    # How long the nodes may take to come up (the scaled clock's t = 0 waits for them all):
    # each imports numpy and opens a Zenoh session, about half a second on two idle cores and
    # ten times that on a loaded machine; only a node that never comes up fails the launch.
    start_delay_s = max(start_delay_s or 0.0, 60.0 + 2.0 * (cfg.agents + 2))
    launcher = Launcher(cfg, out, listen, time_scale, start_delay_s,
                        extra_args=list(extra_args or []), stop_timeout_s=stop_timeout_s,
                        clock=clock, epoch_file=out / "epoch" if clock == "scaled" else None)
    if secure:
        launcher.zenoh_files = write_credentials(out / "zenoh", cfg.fleet,
                                                 launcher.node_names(), drivers=hil is not None)
    if hil is not None:
        from hsurf.hil import prepare

        launcher.node_args = prepare(cfg, out, listen, hil)
    scenario_json = write_scenario_files(cfg, out)  # the private one, for the processes
    print(f"hsurf sim: router listening on {listen} (connect clients to "
          f"{connect_endpoint(listen)}); fleet {cfg.fleet!r}, "
          + ("lockstep virtual time" if clock == "lockstep" else f"time scale {time_scale:g}")
          + (f"; observer credentials in {out / 'zenoh' / 'observer.json'}" if secure else ""),
          flush=True)
    st = RunState(Supervision([*launcher.node_names(), "router"]))
    t_wall = time.time()
    main_thread = threading.current_thread() is threading.main_thread()
    previous = {s: signal.getsignal(s) for s in STOP_SIGNALS} if main_thread else {}

    def raise_stop(signum: int, _frame: Any) -> None:
        st.t_stop = st.t_stop or time.monotonic()
        raise _Stopped(signum)

    def note_stop(signum: int, _frame: Any) -> None:  # while stopping: stop as planned
        st.signum = st.signum or signum

    for s in previous:
        signal.signal(s, raise_stop)
    try:
        try:
            launcher.spawn_router()
            if clock == "lockstep":  # no epoch to meet: the nodes come up while the router does
                epoch = time.time()
                launcher.start_services(scenario_json, epoch)
                launcher.wait_router()
            else:  # t = 0 once every node is up: they wait for OUT/epoch (_record writes it)
                assert launcher.epoch_file is not None
                launcher.epoch_file.unlink(missing_ok=True)
                launcher.start_services(scenario_json, math.inf)
                launcher.wait_router()
                epoch = time.time() + start_delay_s  # until then: the deadline to come up
            asyncio.run(_record(launcher, epoch, progress, ready, record, st=st, say=say))
        except _Stopped as e:
            st.signum = e.signum
            st.reason = f"stopped by {signal.Signals(e.signum).name} while starting"
        except LaunchError as e:
            st.reason = str(e)
        except Exception as e:
            import traceback

            traceback.print_exc()
            st.reason = f"unexpected error: {type(e).__name__}: {e}"
    finally:
        for s in previous:
            signal.signal(s, note_stop)
        t_stop = st.t_stop or time.monotonic()
        # A signal or a failure: within the stop timeout. The run's normal end: no hurry, every
        # process may exit by itself (a loaded machine is slow to, and exit codes tell).
        codes = launcher.stop_all(None if st.reason else max(stop_timeout_s, END_STOP_S))
        t_gone = time.time()
        stop_s = time.monotonic() - t_stop  # from the signal (or the run's end) to no child left
        for s, h in previous.items():
            signal.signal(s, h)
    rec: Any = st.rec if st.rec is not None else _NoRecord()
    try:
        metrics = compute_metrics(cfg, _trim(rec, cfg.duration_s))
    except Exception as e:  # nothing recorded: the run ended before t = 0
        metrics = {"behaviour": cfg.behaviour, "shape": cfg.shape, "agents": cfg.agents,
                   "run": None, "metrics_error": f"{type(e).__name__}: {e}"}
    t_end = st.t_end if st.reason else cfg.duration_s
    if "alive_at" in st.info:
        # Start-up: from spawning the router to every node's token (the processes start together).
        st.info["startup_s"] = round(st.info.pop("alive_at") - t_wall, 3)
    ended_at = (st.info.get("lockstep") or {}).pop("ended_at", None)
    if ended_at is not None:
        # Lockstep: from the master's end grant to every child gone (the nodes end by themselves).
        st.info["end_s"] = round(t_gone - ended_at, 3)
    ready_at = (st.info.get("lockstep") or {}).pop("ready_at", None)
    if ready_at is not None:
        # Lockstep: from spawning the router to the master's t = 0 grant (every node joined).
        st.info["ready_s"] = round(ready_at - t_wall, 3)
    dist: dict[str, Any] = {
        "clock": clock, "wall_s": round(time.time() - t_wall, 2),
        "exit_codes": codes, "stop_s": round(stop_s, 3), "listen": listen,
        "alive_after_s": None, "nodes": [], "schedule": {}, **st.info,
        "complete": st.reason is None, "incomplete_reason": st.reason,
        "t_end_s": round(t_end, 3),
        "events": [e.as_dict() for e in st.sup.events],
        "downtime_s": {n: v for n, v in st.sup.close(t_end).items() if n != "router"},
        "restarted_by_hand": sorted(st.sup.by_hand),
        "restart_commands": {p.name: str(p.cmd_path) for p in launcher.procs
                             if p.cmd_path is not None and p.name != "router"},
    }
    if st.reason is not None:  # marked in the results themselves, whatever the clock
        metrics["incomplete"] = st.reason
    if clock == "scaled":
        dist["time_scale"] = time_scale
        metrics["distributed"] = dist  # (a scaled run is one draw anyway)
    if hil is not None:
        dist["hil"] = hil
    from common.files import write_atomic

    write_atomic(out / "distributed.json", json.dumps(dist, indent=2, sort_keys=True) + "\n")
    draw = (cfg.output.figure if figure is None else figure) and st.reason is None
    write_results(cfg, out, metrics, rec, draw)
    if st.reason is not None:
        raise RunIncomplete(st.reason, {**metrics, "distributed": dist}, st.signum)
    return {**metrics, "distributed": dist}


def _trim(rec: Any, duration_s: float) -> Any:
    for node, rows in rec.rows.items():
        rec.rows[node] = [r for r in rows if r[0] <= duration_s + 1e-6]
    return rec
