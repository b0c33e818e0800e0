"""Every service as its own OS process over Zenoh: ``hsurf router|emulator|floater|agent``.

Each process opens one Zenoh client session to the router (``--connect``), holds a liveliness
token at ``hsurf/<fleet>/alive/<node>``, waits for simulated time 0 (the launcher's ``--epoch``),
runs its service(s) on the scaled clock, and stops cleanly on SIGINT/SIGTERM: the services are
stopped (an agent puts thrust to zero first), then the token and the session are closed in
``finally``. The services are exactly those of ``hsurf run``; only the bus and the clock differ.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.clock import ScaledClock
from common.config import ConfigError, ScenarioConfig
from common.keys import FLOATER, Keys, agent_node

log = logging.getLogger("hsurf.nodes")


def since_process_start() -> float:
    """Wall seconds since this process was created (Linux: ``/proc/self/stat``; elsewhere since
    this module was imported): the start-up phases of a lockstep node (``HSURF_LOCKSTEP_STATS``)."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = int(f.read().rsplit(")", 1)[1].split()[19])
        return time.clock_gettime(time.CLOCK_BOOTTIME) - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return time.monotonic() - _IMPORTED


_IMPORTED = time.monotonic()

NODE_KINDS = ("router", "emulator", "floater", "agent")
CLOCKS = ("lockstep", "scaled")


@dataclass(frozen=True)
class NodeOptions:
    kind: str
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    listen: tuple[str, ...] = ()
    fleet: str | None = None
    agent_id: int | None = None
    epoch: float | None = None  # Unix time of simulated t = 0; None: the wall clock
    # Or a file that will hold it: ``hsurf sim`` writes it once every node is up, so a loaded
    # machine's slow start delays t = 0 rather than failing the launch.
    epoch_file: str | None = None
    time_scale: float = 1.0
    clock: str = "scaled"  # "lockstep": virtual time across processes (common/lockstep.py)
    wait_s: float = 0.0  # retry reaching the router this long at start (0: fail at once)
    user: str | None = None
    password: str | None = None
    zenoh_config: dict[str, Any] | None = None
    devices: str | None = None  # emulator: serve emulated serial devices (hsurf.deploy, --hil)
    hardware: Any = None  # floater/agent: hsurf.deploy.NodeConfig, the node's drivers

    @property
    def node(self) -> str:
        if self.kind == "agent":
            assert self.agent_id is not None
            return agent_node(self.agent_id)
        return FLOATER if self.kind == "floater" else self.kind


def plan(opts: NodeOptions, cfg: ScenarioConfig) -> str:
    """What the process would run, for ``--check``."""
    fleet = opts.fleet or cfg.fleet
    clock = ("wall clock" if opts.epoch is None
             else f"scaled clock, epoch {opts.epoch:.3f}, scale {opts.time_scale:g}")
    if opts.epoch_file is not None:
        clock = f"scaled clock, epoch from {opts.epoch_file}, scale {opts.time_scale:g}"
    if opts.clock == "lockstep":
        clock = ("lockstep virtual time, time master" if opts.kind == "emulator"
                 else "lockstep virtual time, granted by the emulator")
    where = (f"listen {', '.join(opts.listen)}" if opts.kind == "router"
             else f"connect {', '.join(opts.connect)}")
    lines = [f"hsurf {opts.kind}: fleet {fleet!r}, {where}, {clock}"]
    if opts.kind == "emulator":
        lines.append(f"  acoustic channel emulator, profile {cfg.profile!r}"
                     f"{' + ' + json.dumps(cfg.channel) if cfg.channel else ''}, "
                     f"simulated vehicles agent1..agent{cfg.agents}, seed {cfg.seed}")
    elif opts.kind == "floater":
        lines.append(f"  TDMA scheduler over agent1..agent{cfg.agents}")
    elif opts.kind == "agent":
        lines.append(f"  {opts.node}: {cfg.behaviour} on {cfg.shape}, "
                     f"f_x {cfg.controller.surge_n} N")
    if opts.kind != "router":
        lines.append(f"  liveliness token {Keys(fleet).alive(opts.node)}")
    return "\n".join(lines)


ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")
MAX_EPOCH = 1e10  # Unix time in the year 2286
MAX_TIME_SCALE = 1000.0


def check_endpoint(option: str, ep: Any, protocols: tuple[str, ...] = ENDPOINT_PROTOCOLS
                   ) -> tuple[str, str, int]:
    """A Zenoh endpoint ``PROTO/HOST:PORT`` (``unixsock-stream/PATH``); returns (proto, host,
    port) or raises ConfigError naming the option. Metadata (``?...``) and config (``#...``)
    suffixes are allowed, as Zenoh allows them."""
    allowed = f"expected {'|'.join(protocols)}/HOST:PORT, e.g. tcp/127.0.0.1:7447"
    if not isinstance(ep, str) or not ep.isprintable() or any(c.isspace() for c in ep):
        raise ConfigError(option, ep, allowed)
    proto, _, rest = ep.partition("/")
    rest = rest.split("?", 1)[0].split("#", 1)[0]
    if proto not in protocols or not rest:
        raise ConfigError(option, ep, allowed)
    if proto == "unixsock-stream":
        return proto, rest, 0
    host, sep, port = rest.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(option, ep, f"{allowed} (port 1..65535)")
    if host.startswith("[") != host.endswith("]"):
        raise ConfigError(option, ep, f"{allowed} (IPv6 in brackets: tcp/[::1]:7447)")
    return proto, host.strip("[]"), int(port)


def check_time(epoch: float | None, time_scale: float) -> None:
    """``--epoch`` and ``--time-scale``: finite, in range (a NaN epoch never starts)."""
    import math

    if epoch is not None and not (isinstance(epoch, int | float) and math.isfinite(epoch)
                                  and 0 <= epoch <= MAX_EPOCH):
        raise ConfigError("--epoch", epoch, f"Unix time in seconds, 0..{MAX_EPOCH:g}")
    if not (isinstance(time_scale, int | float) and 0 < time_scale <= MAX_TIME_SCALE):
        raise ConfigError("--time-scale", time_scale, f"must be > 0 and <= {MAX_TIME_SCALE:g}")


def check(opts: NodeOptions, cfg: ScenarioConfig) -> None:
    """Validate what the options and the scenario say together; raise ConfigError if wrong."""
    if opts.kind not in NODE_KINDS:
        raise ConfigError("kind", opts.kind, f"allowed: {', '.join(NODE_KINDS)}")
    if opts.kind == "agent" and (opts.agent_id is None or not 1 <= opts.agent_id <= cfg.agents):
        raise ConfigError("--id", opts.agent_id, f"the scenario has agents 1..{cfg.agents}")
    if opts.kind == "router" and not opts.listen:
        raise ConfigError("--listen", None, "hsurf router needs an endpoint, e.g. tcp/0.0.0.0:7447")
    if opts.kind != "router" and not opts.connect:
        raise ConfigError("--connect", None, "an endpoint is required, e.g. tcp/127.0.0.1:7447")
    for name, eps in (("--connect", opts.connect), ("--listen", opts.listen)):
        for ep in eps:
            check_endpoint(name, ep)
    check_time(opts.epoch, opts.time_scale)
    if opts.epoch_file is not None and opts.epoch is not None:
        raise ConfigError("--epoch-file", opts.epoch_file, "give --epoch or --epoch-file, not both")
    if opts.epoch_file is not None and opts.clock == "lockstep":
        raise ConfigError("--epoch-file", opts.epoch_file, "the scaled clock's; lockstep has none")
    if not (opts.wait_s >= 0 and math.isfinite(opts.wait_s)):
        raise ConfigError("--wait", opts.wait_s, "seconds >= 0")
    if opts.clock not in CLOCKS:
        raise ConfigError("--clock", opts.clock, f"allowed: {', '.join(CLOCKS)}")
    if opts.clock == "lockstep" and (opts.devices or opts.hardware is not None):
        raise ConfigError("--clock", opts.clock, "real or emulated serial devices run on the "
                          "scaled clock (lockstep cannot make a serial line wait)")
    if opts.zenoh_config is not None:
        from common.zenoh_bus import make_config

        try:  # builds the config only: an unknown path fails here, not at start-up
            make_config(mode="router" if opts.kind == "router" else "client",
                        config_json=opts.zenoh_config)
        except Exception as e:  # zenoh.ZError
            raise ConfigError("--zenoh-config", opts.zenoh_config, f"refused by Zenoh: {e}") from e


def _services(opts: NodeOptions, cfg: ScenarioConfig, bus: Any, clock: Any) -> list[Any]:
    from acoustic_channel_emulator.channel import get_profile
    from hsurf.simulation import agent_service, build_world, emulator_services, floater_service

    keys = Keys(opts.fleet or cfg.fleet)
    profile = get_profile(cfg.profile, **cfg.channel)
    hw = getattr(opts.hardware, "modem", None)
    if hw is not None and hw.driver != "sim":
        # A real modem: its airtime and sound speed (the node's config), not the profile's.
        import dataclasses

        profile = dataclasses.replace(profile, data_airtime_s=hw.airtime_s,
                                      data_airtime_per_byte_s=hw.airtime_per_byte_s,
                                      sound_speed_mps=hw.sound_speed_mps)
    if opts.kind == "emulator":
        world = build_world(cfg, max(0.0, clock.now()))
        if opts.devices:
            import numpy as np

            from acoustic_channel_emulator.devices import DeviceServer, device_spec

            rng = np.random.default_rng([cfg.seed, 1])
            return [DeviceServer(bus, clock, keys, world, profile, rng, device_spec(opts.devices),
                                 truth_dt_s=cfg.output.trajectory_dt_s)]
        from common.drivers.gps import SimGps

        return [SimGps(bus, clock, keys, world),
                *emulator_services(cfg, bus, clock, keys, world, profile)]
    if opts.kind == "floater":
        poll = None  # the scenario's
        if hw is not None and hw.driver != "sim":
            from common.drivers import modem_driver_class

            poll = hw.status_poll_every
            if poll is None:
                poll = modem_driver_class(hw.driver).status_poll_every
        return [floater_service(cfg, bus, clock, keys, profile, poll_every=poll)]
    assert opts.agent_id is not None
    return [agent_service(cfg, bus, clock, keys, opts.agent_id, profile)]


def _connect(opts: NodeOptions) -> tuple[list[str], dict[str, Any] | None]:
    """Endpoints and Zenoh settings; with ``--wait S`` Zenoh retries (every 50-250 ms) until the
    router listens, for at most S seconds (without it a client fails at once)."""
    if not opts.wait_s > 0:
        return list(opts.connect), opts.zenoh_config
    eps = [ep if "#" in ep else f"{ep}#retry_period_init_ms=50;retry_period_max_ms=250"
           for ep in opts.connect]
    return eps, {"connect/timeout_ms": int(opts.wait_s * 1000), **(opts.zenoh_config or {})}


SUPERVISOR_ENV = "HSURF_SUPERVISOR_PID"  # set by hsurf.launcher in its children's environment
SUPERVISOR_POLL_ENV = "HSURF_SUPERVISOR_POLL"  # set: watch the parent's pid, not PDEATHSIG
PR_SET_PDEATHSIG = 1  # linux/prctl.h


def watch_supervisor() -> bool:
    """A child of ``hsurf sim`` dies with it: on Linux the kernel sends it SIGTERM when the
    launcher exits, even by SIGKILL (``prctl(PR_SET_PDEATHSIG)``), so it stops as on any
    SIGTERM (thrust to zero first). PDEATHSIG follows the *thread* that started the child, so a
    child started from another thread (a test's callback), or on another system, has a
    watchdog thread instead that sends itself SIGTERM once the parent's pid changes. Returns
    False if the launcher is already gone. A node started by hand has no supervisor."""
    pid = os.environ.pop(SUPERVISOR_ENV, None)
    poll = os.environ.pop(SUPERVISOR_POLL_ENV, None) is not None
    if not pid:
        return True
    parent = int(pid)
    if sys.platform.startswith("linux") and not poll:
        import ctypes

        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM))
    else:
        import threading

        threading.Thread(target=_watch_parent, args=(parent,), daemon=True,
                         name="supervisor-watch").start()
    return os.getppid() == parent  # after prctl: a parent gone just before is seen here


def _watch_parent(parent: int) -> None:
    import time as _time

    while os.getppid() == parent:
        _time.sleep(0.5)
    os.kill(os.getpid(), signal.SIGTERM)


def _install_signals(stop: Callable[[], None]) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop)


async def serve(opts: NodeOptions, cfg: ScenarioConfig, *, ready: Callable[[], None] | None = None
                ) -> int:
    """Run one node until SIGINT/SIGTERM; returns the process exit code."""
    from common.zenoh_bus import ZenohBus

    stopped = asyncio.Event()
    _install_signals(stopped.set)
    if opts.clock == "lockstep" and opts.kind != "router":
        return await _serve_lockstep(opts, cfg, stopped, ready)
    if opts.kind == "router":
        bus = await ZenohBus.open(mode="router", listen=list(opts.listen),
                                  config_json=opts.zenoh_config)
        try:
            print(f"hsurf router: listening on {', '.join(opts.listen)}", flush=True)
            if ready:
                ready()
            await stopped.wait()
            return 0
        finally:
            await bus.close()
    clock = (ScaledClock(epoch=opts.epoch, scale=opts.time_scale) if opts.epoch is not None
             else ScaledClock(epoch=math.inf, scale=opts.time_scale) if opts.epoch_file
             else ScaledClock(epoch=0.0, scale=1.0))
    connect, zconf = _connect(opts)
    bus = await ZenohBus.open(mode="client", connect=connect, user=opts.user,
                              password=opts.password, config_json=zconf)
    services: list[Any] = []
    try:
        keys = Keys(opts.fleet or cfg.fleet)
        bus.declare_alive(keys.alive(opts.node))
        # Built before t = 0 so that imports and set-up do not delay the start.
        services = _services(opts, cfg, bus, clock)
        if opts.hardware is not None:  # the node's serial drivers (hsurf.deploy)
            from hsurf.deploy import driver_services

            services = [*driver_services(opts.hardware, bus, clock, keys), *services]
        if ready:
            ready()
        if opts.epoch_file is not None:
            epoch = await wait_epoch_file(Path(opts.epoch_file), stopped)
            if epoch is None:
                return 0
            clock.epoch = epoch
        if opts.epoch is not None or opts.epoch_file is not None:
            # Everyone starts at simulated t = 0, whenever its process came up.
            waiter = asyncio.create_task(clock.sleep_until(0.0))
            stopper = asyncio.create_task(stopped.wait())
            await asyncio.wait({waiter, stopper}, return_when=asyncio.FIRST_COMPLETED)
            waiter.cancel()
            stopper.cancel()
            if stopped.is_set():
                return 0
        tasks = [asyncio.create_task(s.run(), name=type(s).__name__) for s in services]
        stop_task = asyncio.create_task(stopped.wait())
        await asyncio.wait({*tasks, stop_task}, return_when=asyncio.FIRST_COMPLETED)
        for s in services:
            s.stop()
        results = await asyncio.gather(*tasks, return_exceptions=True)
        stop_task.cancel()
        failed = [r for r in results if isinstance(r, BaseException)]
        for r in failed:
            log.error("%s: service failed: %r", opts.node, r)
        return 1 if failed else 0
    finally:
        await bus.close()


async def wait_epoch_file(path: Path, stopped: asyncio.Event, poll_s: float = 0.05
                          ) -> float | None:
    """The epoch that ``hsurf sim`` writes to ``path`` (atomically) once every node is up;
    None if stopped first. A file that does not hold a valid epoch is a ConfigError."""
    while not stopped.is_set():
        try:
            text = path.read_text()
        except FileNotFoundError:
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(stopped.wait(), poll_s)
            continue
        except (OSError, UnicodeDecodeError) as e:
            raise ConfigError("--epoch-file", str(path), f"unreadable ({e})") from e
        try:
            epoch = float(text.strip())
        except ValueError:
            raise ConfigError("--epoch-file", str(path),
                              f"holds {text[:40]!r}, not a Unix time") from None
        try:
            check_time(epoch, 1.0)
        except ConfigError as e:
            raise ConfigError("--epoch-file", str(path), e.allowed) from None
        return epoch
    return None


async def _serve_lockstep(opts: NodeOptions, cfg: ScenarioConfig, stopped: asyncio.Event,
                          ready: Callable[[], None] | None) -> int:
    """One node on lockstep virtual time: the emulator is the time master, the others wait for
    its grants (common/lockstep.py). Same services as on the scaled clock."""
    from common.clock import VirtualClock
    from common.lockstep import (
        EXIT_MASTER_GONE,
        LockstepBus,
        LockstepLoop,
        MasterClock,
        NodeClock,
    )

    stats = bool(os.environ.get("HSURF_LOCKSTEP_STATS"))
    phases = [("imports", since_process_start())] if stats else []
    loop = asyncio.get_running_loop()
    if not isinstance(loop, LockstepLoop):
        raise RuntimeError("a lockstep node runs on a LockstepLoop (see main_node)")
    keys = Keys(opts.fleet or cfg.fleet)
    master = opts.kind == "emulator"
    connect, zconf = _connect(opts)
    # Every key is BLOCK here and nothing may be lost: a put held by a full queue waits (10 s,
    # not the 1 s of the scaled clock) before Zenoh gives the link up, so a starved machine
    # slows the run rather than dropping a node from it.
    zconf = {"transport/link/tx/queue/congestion_control/block/wait_before_close": 10_000_000,
             **(zconf or {})}
    bus = await LockstepBus.open_lockstep(
        keys.lockstep_inbox(None if master else opts.node), mode="client",
        connect=connect, user=opts.user, password=opts.password, config_json=zconf)
    if stats:
        phases.append(("session", since_process_start()))
    clock = VirtualClock(loop)
    services: list[Any] = []
    coord: MasterClock | NodeClock
    try:
        if master:
            coord = MasterClock(bus, keys, loop, end_t=cfg.duration_s,
                                expected=[FLOATER, *(agent_node(i)
                                                     for i in range(1, cfg.agents + 1))])
        else:
            coord = NodeClock(bus, keys, loop, opts.node)
        bus.declare_alive(keys.alive(opts.node))
        services = _services(opts, cfg, bus, clock)
        if isinstance(coord, MasterClock):
            _mute_the_dead(coord, services)
        if stats:
            phases.append(("services", since_process_start()))
        if ready:
            ready()
        gate: asyncio.Future[Any] = (coord.start_future if isinstance(coord, MasterClock)
                                     else coord.joined)
        stopper: asyncio.Future[Any] = asyncio.ensure_future(stopped.wait())
        finished: asyncio.Future[Any] = coord.finished
        await asyncio.wait({gate, stopper, finished}, return_when=asyncio.FIRST_COMPLETED)
        if stats:  # wall seconds from the process's creation to the end of each phase
            phases.append(("first grant", since_process_start()))
            print(f"lockstep: {opts.node}: start-up " + ", ".join(
                f"{name} {t:.3f} s" for name, t in phases)
                + f" (CPU {time.process_time():.3f} s)", file=sys.stderr, flush=True)
        if not gate.done():
            coord.finish("stopped")
            stopper.cancel()
            return EXIT_MASTER_GONE if coord.finished.result() == "master gone" else 0
        tasks = [asyncio.create_task(s.run(), name=type(s).__name__) for s in services]
        await asyncio.wait({*tasks, stopper, finished}, return_when=asyncio.FIRST_COMPLETED)
        reason = coord.finished.result() if coord.finished.done() else "stopped"
        for s in services:
            s.stop()
        results = await asyncio.gather(*tasks, return_exceptions=True)
        coord.finish(reason)  # from here on the loop no longer waits for grants
        stopper.cancel()
        failed = [r for r in results if isinstance(r, BaseException)]
        for r in failed:
            log.error("%s: service failed: %r", opts.node, r)
        if os.environ.get("HSURF_LOCKSTEP_STATS"):
            print(f"lockstep: {opts.node}: {reason} after {coord.grants} grants, "
                  f"{coord.blocks} waits, {coord.reports} reports, "
                  f"{getattr(coord, 'releases', 0)} releases, {coord_resent(coord)} resent, "
                  f"{bus.published} puts, "
                  f"{bus.wakeups} wake-ups, CPU "
                  f"{time.process_time():.2f} s (main thread {time.thread_time():.2f} s), "
                  f"order errors {coord.order_errors}",
                  file=sys.stderr, flush=True)
        if isinstance(coord, MasterClock):
            await coord.wait_nodes_gone(3.0)
        if reason == "master gone":
            print(f"hsurf {opts.kind}: the time master (emulator) is gone: run ended",
                  file=sys.stderr, flush=True)
            return EXIT_MASTER_GONE
        return 1 if failed else 0
    finally:
        await bus.close()


def coord_resent(coord: Any) -> int:
    """Samples and grants a coordinator put again after a lost link (diagnostics)."""
    return int(getattr(coord, "resent", 0))


def _mute_the_dead(master: Any, services: list[Any]) -> None:
    """A node dropped from the barrier is gone from the water too: its modem goes silent."""
    import dataclasses
    import math

    from acoustic_channel_emulator.service import EmulatorService

    emu = next((s for s in services if isinstance(s, EmulatorService)), None)
    if emu is None:
        return

    def drop(node: str, t: float) -> None:
        emu.faults.add({"kind": "mute", "start_s": t, "nodes": [node]})

    def join(node: str, t: float) -> None:
        emu.faults.faults = [
            dataclasses.replace(f, end_s=t) if f.kind == "mute" and f.nodes == (node,)
            and math.isinf(f.end_s) and f.start_s <= t else f for f in emu.faults.faults]

    master.on_drop, master.on_join = drop, join


def main_node(opts: NodeOptions, cfg: ScenarioConfig) -> int:
    if not watch_supervisor():
        print(f"hsurf {opts.kind}: the launcher that started it is gone", file=sys.stderr)
        return 1
    try:
        if opts.clock == "lockstep" and opts.kind != "router":
            from common.clock import run_on
            from common.lockstep import LockstepLoop

            code = run_on(LockstepLoop(0.0), serve(opts, cfg))
        else:
            code = asyncio.run(serve(opts, cfg))
    except KeyboardInterrupt:
        code = 0
    except ConfigError as e:  # found only at run time (e.g. a bad --epoch-file)
        print(f"hsurf {opts.kind}: {e}", file=sys.stderr)
        code = 2
    except Exception as e:  # a router that cannot be reached, a port in use...
        print(f"hsurf {opts.kind}: error: {e}", file=sys.stderr)
        code = 1
    # Done, thrust zero and session closed: a SIGTERM during the interpreter's teardown (slow
    # on a loaded machine) must not turn this exit code into "killed" (SIGKILL still ends us).
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    return code
