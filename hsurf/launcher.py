"""``hsurf sim``: the distributed simulation, every service its own OS process over Zenoh.

The launcher starts ``hsurf router`` (a Zenoh router embedded in Python), then the emulator, the
floater and one process per agent, all with the same resolved scenario, the same ``--epoch`` (the
Unix time of simulated t = 0, a few seconds ahead so that every process is up by then) and the
same ``--time-scale``. It waits for every node's liveliness token, records the ground truth
(``sim/truth/*``) for the whole run, stops the processes (agents first, router last) and writes
the same ``metrics.json``, ``trajectory.csv`` and ``figure.png`` as ``hsurf run``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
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


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen[bytes]
    log_path: Path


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
    clock: str = "scaled"  # or "lockstep": virtual time granted by the emulator
    router_wait_s: float = 60.0  # how long a node retries to reach the router at start

    def _zargs(self, user: str) -> list[str]:
        f = self.zenoh_files.get(user)
        return ["--zenoh-config", str(f)] if f else []

    def _spawn(self, name: str, args: list[str]) -> Proc:
        log_path = self.out / "logs" / f"{name}.log"
        log_path.parent.mkdir(parents=True, exist_ok=True)
        f = log_path.open("wb")
        cmd = [sys.executable, "-m", "hsurf.cli", *args]
        env = {**os.environ, **self.env, "PYTHONUNBUFFERED": "1"}
        p = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             env=env)
        f.close()
        proc = Proc(name, p, log_path)
        self.procs.append(proc)
        return proc

    def node_names(self) -> list[str]:
        return ["emulator", FLOATER, *(agent_node(i) for i in range(1, self.cfg.agents + 1))]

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
        clock = (["--clock", "lockstep"] if self.clock == "lockstep" else
                 ["--clock", "scaled", "--epoch", f"{epoch:.6f}",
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

    def stop_all(self, timeout_s: float = 5.0, *,
                 keep_router: bool = False) -> dict[str, int | None]:
        """SIGTERM in order (agents, floater, emulator, router unless ``keep_router``); SIGKILL
        what outlives it."""
        order = sorted(self.procs, key=lambda p: (
            0 if p.name.startswith("agent") else 1 if p.name == FLOATER
            else 2 if p.name == "emulator" else 3))
        codes: dict[str, int | None] = {}
        for group in (0, 1, 2) if keep_router else (0, 1, 2, 3):
            members = [p for p in order if _rank(p.name) == group]
            for p in members:
                if p.popen.poll() is None:
                    p.popen.send_signal(signal.SIGTERM)
            for p in members:
                try:
                    codes[p.name] = p.popen.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    p.popen.kill()
                    codes[p.name] = p.popen.wait()
        return codes


def _rank(name: str) -> int:
    if name.startswith("agent"):
        return 0
    return {FLOATER: 1, "emulator": 2}.get(name, 3)


async def _record(launcher: Launcher, epoch: float, progress: Any,
                  ready: Any = None, record: Any = None) -> tuple[Any, dict[str, Any]]:
    from common.zenoh_bus import ZenohBus
    from hsurf.simulation import TruthRecorder

    cfg = launcher.cfg
    keys = Keys(cfg.fleet)
    clock = ScaledClock(epoch=epoch, scale=launcher.time_scale)
    zconf = None
    if "recorder" in launcher.zenoh_files:
        zconf = json.loads(launcher.zenoh_files["recorder"].read_text())
    bus = await ZenohBus.open(mode="client", connect=[connect_endpoint(launcher.listen)],
                              config_json=zconf)
    mcap = mcap_task = None
    try:
        if record is not None:  # every bus sample of the run, from before t = 0
            from hsurf.recording import McapRecorder

            # Lockstep: fleet time is virtual, the newest t seen is the clock of untimed samples.
            mcap = McapRecorder(bus, keys, record, epoch=epoch,
                                clock=None if launcher.clock == "lockstep" else clock)
            mcap_task = asyncio.create_task(mcap.run())
        alive = bus.subscribe_alive(keys.alive("**"))
        rec = TruthRecorder(bus, keys)
        rec_task = asyncio.create_task(rec.run())
        sched_sub = bus.subscribe(keys.floater_schedule(), maxsize=4)
        want = set(launcher.node_names())
        seen: set[str] = set()
        t_alive = time.time()
        if launcher.clock == "lockstep":  # nobody starts before everyone is up: no epoch
            epoch = time.time() + 60.0 + cfg.agents
        while not want <= seen:
            left = epoch - 0.5 - time.time()
            if left <= 0:
                dead = [p.name for p in launcher.procs if p.popen.poll() is not None]
                raise LaunchError(f"not alive by the epoch: {sorted(want - seen)}"
                                  f"{'; exited: ' + ', '.join(dead) if dead else ''}")
            s = await alive.get_timeout(left)
            if s is not None and s.payload == b"+" and is_concrete(s.key):
                seen.add(s.key.rsplit("/", 1)[-1])
        alive_after = time.time() - t_alive
        alive_at = time.time()
        if ready is not None:
            ready(launcher)
        lockstep_info: dict[str, Any] = {}
        step = max(1.0, cfg.duration_s / 100)
        if launcher.clock == "lockstep":
            lockstep_info = await _follow_lockstep(launcher, bus, alive, progress, rec)
        while launcher.clock != "lockstep" and (now := clock.now()) < cfg.duration_s:
            await clock.sleep_until(min(cfg.duration_s, now + step))
            if progress:
                progress(clock.now())
            dead = [p.name for p in launcher.procs if p.popen.poll() is not None]
            if dead:
                raise LaunchError(f"process(es) exited during the run: {', '.join(dead)}")
        if launcher.clock != "lockstep":  # let the last truth samples arrive
            await asyncio.sleep(max(0.2, 2 * cfg.output.trajectory_dt_s / launcher.time_scale))
        # (lockstep: the end grant came after every truth sample, same session and priority)
        rec.drain()
        rec.sub.close()
        await asyncio.gather(rec_task, return_exceptions=True)
        last = None
        while (smp := sched_sub.get_nowait()) is not None:
            last = smp
        schedule: dict[str, Any] = {}
        if last is not None:
            from common import messages as m

            schedule = m.decode(m.ScheduleTelemetry, last.payload).agents
        info = {"alive_after_s": round(alive_after, 3), "alive_at": alive_at,
                "nodes": sorted(seen),
                "schedule": schedule}
        if lockstep_info:
            info["lockstep"] = lockstep_info
        return rec, info
    finally:
        if mcap is not None and mcap_task is not None:
            # The nodes going offline at the end belong in the recording: stop them first.
            await asyncio.to_thread(launcher.stop_all, keep_router=True)
            await mcap.wait_offline(5.0)
            mcap.close()
            await asyncio.gather(mcap_task, return_exceptions=True)
        await bus.close()


async def _follow_lockstep(launcher: Launcher, bus: Any, alive: Any, progress: Any,
                           rec: Any) -> dict[str, Any]:
    """Follow the time master's grants to the end of the run (an observer: never in the
    barrier). A node that dies is dropped by the master (the run goes on, its modem silent);
    the master dying ends the run with an error."""
    from common import messages as m

    keys = Keys(launcher.cfg.fleet)
    grants = bus.subscribe(keys.clock_progress())
    t = 0.0
    n = 0
    t_wall = time.monotonic()
    emulator = next(p for p in launcher.procs if p.name == "emulator")
    last_progress = -math.inf
    step = max(1.0, launcher.cfg.duration_s / 100)
    while True:
        s = await grants.get_timeout(1.0)
        if s is None:
            if emulator.popen.poll() is not None:
                # The nodes see the master's token go and end by themselves (exit 3).
                deadline = time.monotonic() + 5.0
                while time.monotonic() < deadline and any(
                        p.popen.poll() is None for p in launcher.procs if p.name != "router"):
                    await asyncio.sleep(0.05)
                raise LaunchError(f"the time master (emulator) exited with "
                                  f"{emulator.popen.returncode} at t = {t:.3f} s before the end "
                                  f"of the run (see {emulator.log_path})")
            continue
        if s.key != keys.clock_progress():
            continue  # a wildcard key (hsurf/f/clock/*) is not the master's progress
        g = m.decode(m.ClockGrant, s.payload, s.key)
        n += 1
        t = max(t, g.t)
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
                    "sim_s_per_wall_s": round(t / wall, 1) if wall > 0 else None,
                    "events": g.events or []}


def run_distributed(cfg: ScenarioConfig, out: Path, *, listen: str | None = None,
                    time_scale: float | None = None, start_delay_s: float | None = None,
                    progress: Any = None, figure: bool | None = None,
                    extra_args: list[str] | None = None, secure: bool = True,
                    ready: Any = None, record: str | Path | None = None,
                    hil: str | None = None, clock: str | None = None) -> dict[str, Any]:
    """Run ``cfg`` as separate processes; write the same files as ``hsurf run``.

    ``clock``: ``lockstep`` (the default without ``time_scale``) runs every process on virtual
    time granted by the emulator (:mod:`common.lockstep`): deterministic, as fast as the CPUs
    allow; metrics.json then holds only what the run computed (byte-identical for a seed) and
    the launcher's own figures (wall time, exit codes, grants, gaps) go to distributed.json.
    ``scaled`` runs them on the wall clock times ``time_scale`` (default 10).

    ``secure``: every process authenticates with its own user and random password, and the
    router enforces :func:`access_control` (default deny, each role what it needs); the files
    are in ``out/zenoh/`` (``observer.json``: an independent watching client, ``faults.json``:
    run-time faults on ``sim/fault``). ``ready(launcher)`` is called once every node is alive
    (tests use it to kill or inspect processes). ``record``: an
    MCAP file that receives every bus sample of the run (:mod:`hsurf.recording`). ``hil``: a
    modem kind (``s2c``, ``micromodem``): hardware in the loop, the real serial drivers against
    emulated devices on ptys (:mod:`hsurf.hil`)."""
    from hsurf.simulation import compute_metrics, write_results

    if clock is None:
        clock = "scaled" if time_scale is not None or hil is not None else "lockstep"
    if clock not in ("lockstep", "scaled"):
        raise LaunchError(f"clock {clock!r}: expected 'lockstep' or 'scaled'")
    if clock == "lockstep" and hil is not None:
        raise LaunchError("--hil runs on the scaled clock (serial devices cannot wait)")
    if time_scale is None:
        time_scale = 10.0
    out.mkdir(parents=True, exist_ok=True)
    listen = listen or f"tcp/127.0.0.1:{free_tcp_port()}"
    if start_delay_s is None:
        # Every process imports numpy and opens a Zenoh session: on two cores that is about half
        # a second each, so the allowance grows with the swarm.
        start_delay_s = 6.0 + 0.6 * (cfg.agents + 2)
    launcher = Launcher(cfg, out, listen, time_scale, start_delay_s,
                        extra_args=list(extra_args or []), clock=clock)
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
    t_wall = time.time()
    try:
        launcher.spawn_router()
        if clock == "lockstep":  # no epoch to meet: the nodes come up while the router does
            epoch = time.time()
            launcher.start_services(scenario_json, epoch)
            launcher.wait_router()
        else:  # the epoch's allowance is for the nodes, from a router that listens
            launcher.wait_router()
            epoch = time.time() + start_delay_s
            launcher.start_services(scenario_json, epoch)
        rec, info = asyncio.run(_record(launcher, epoch, progress, ready, record))
        if clock == "lockstep":  # the nodes end by themselves at the end grant
            deadline = time.monotonic() + 5.0
            for p in launcher.procs:
                if p.name != "router":
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        p.popen.wait(max(0.0, deadline - time.monotonic()))
    finally:
        codes = launcher.stop_all()
    metrics = compute_metrics(cfg, _trim(rec, cfg.duration_s))
    # Start-up: from spawning the router to every node's token (the processes start together).
    info["startup_s"] = round(info.pop("alive_at") - t_wall, 3)
    dist = {
        "clock": clock, "wall_s": round(time.time() - t_wall, 2),
        "exit_codes": codes, "listen": listen, **info,
    }
    if clock == "scaled":
        dist["time_scale"] = time_scale
        metrics["distributed"] = dist  # (a scaled run is one draw anyway)
    if hil is not None:
        dist["hil"] = hil
    from common.files import write_atomic

    write_atomic(out / "distributed.json", json.dumps(dist, indent=2, sort_keys=True) + "\n")
    write_results(cfg, out, metrics, rec, cfg.output.figure if figure is None else figure)
    return {**metrics, "distributed": dist}


def _trim(rec: Any, duration_s: float) -> Any:
    for node, rows in rec.rows.items():
        rec.rows[node] = [r for r in rows if r[0] <= duration_s + 1e-6]
    return rec
