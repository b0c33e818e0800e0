"""The ``hsurf`` command line.

``hsurf run``       one scenario, every service in one process, virtual time
``hsurf sim``       the same scenario, every service its own process over Zenoh, scaled time
``hsurf sweep``    a scenario over axes of any fields times seeds, on every core or on Dask
``hsurf reproduce`` every simulation row of the paper's Tables 6 and 7, side by side
``hsurf router|emulator|floater|agent``  one process of the distributed system (``--check``
                    validates the configuration, prints what it would run, exits 0 or 2)
``hsurf monitor``   the operators' web dashboard on a fleet's bus (``docs/operators.md``)
``hsurf record``    every bus sample of a fleet to an MCAP file (and live to Foxglove)
``hsurf replay``    a recorded MCAP file back on a bus, or its range and error figure
``hsurf access``    users, roles and TLS certificates for the Floater's router

Exit codes: 0 success, 2 bad input (an unknown option, a wrong scenario value: the message names
the field, the value and what is allowed), 1 an unexpected failure.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path
from typing import Any, NoReturn

from common.config import BEHAVIOURS, RANGE_RATE_SOURCES, ConfigError, cli_value, load
from common.files import check_out_dir, check_out_file, is_dir, is_file, private_dir

HIL_TIME_SCALE = 5.0  # hsurf sim --hil: the pty round trips stay small in simulated time


# A number or a list of numbers separated by , or ; (e.g. -0.05,0.05 or -33.86,151.21): an
# argument, not an option. argparse's own matcher only knows a single plain number, so
# ``--floater-velocity -0.05,0.05`` was refused ("expected one argument").
_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
NEGATIVE_VALUE = re.compile(rf"^-(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?(?:[,;:]{_NUM})*[,;]?$")


class Parser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` that takes a value starting with ``-`` followed by a number
    (a negative number, a list of numbers) as an option's value, for every option and every
    subcommand (``add_subparsers`` builds its parsers with this class)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = NEGATIVE_VALUE

    def error(self, message: str) -> NoReturn:
        """One line and exit 2, like every other bad input of hsurf."""
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _finite(text: str) -> float:
    """argparse type of every number option: finite (no nan, no inf)."""
    import math

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is invalid: a finite number is required")
    return v


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", metavar="SCENARIO.toml",
                   help="scenario file (default: the paper's HEB Fencing set-up)")
    p.add_argument("--behaviour", choices=BEHAVIOURS)
    p.add_argument("--shape", help="circle:R | square:L | star:R_OUT,R_IN | ellipse:A,B | "
                                   "polygon:x1,y1;x2,y2;...")
    p.add_argument("--agents", type=int, metavar="N")
    p.add_argument("--duration", type=_finite, metavar="S", help="simulated seconds")
    p.add_argument("--profile", help="acoustic channel profile: paper | pool | field | "
                                     "paper-modem-doppler | field-modem-doppler")
    p.add_argument("--seed", type=int)
    p.add_argument("--range-rate", choices=RANGE_RATE_SOURCES,
                   help="HEB range rate: differenced (the paper) | doppler | fused "
                        "(doppler and fused need a profile with Doppler)")
    p.add_argument("--floater-velocity", metavar="VX,VY",
                   help="a Floater moving at constant velocity, m/s north,east (e.g. 0.08,0)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override any scenario field, e.g. --set vehicle.heading_rate_deg_s=25")


def _overrides(a: argparse.Namespace) -> dict[str, Any]:
    o: dict[str, Any] = {}
    for name, key in (("behaviour", "behaviour"), ("shape", "shape"), ("agents", "agents"),
                      ("duration", "duration_s"), ("profile", "profile"), ("seed", "seed"),
                      ("range_rate", "range_rate")):
        v = getattr(a, name)
        if v is not None:
            o[key] = v
    if a.floater_velocity is not None:
        parts = a.floater_velocity.split(",")
        try:
            if len(parts) != 2:
                raise ValueError
            o["floater.velocity_mps"] = [float(parts[0]), float(parts[1])]
        except ValueError:
            raise ConfigError("--floater-velocity", a.floater_velocity,
                              "expected VX,VY in m/s (north, east), e.g. 0.08,0") from None
    for item in a.set:
        if "=" not in item:
            raise ConfigError("--set", item, "expected SECTION.FIELD=VALUE")
        k, v = item.split("=", 1)
        o[k.strip()] = cli_value(v.strip())
    return o


def cmd_run(a: argparse.Namespace) -> int:
    from hsurf.figure_process import FigureProcess

    cfg = load(a.scenario, _overrides(a))
    check_out_dir(a.out)
    # The figure's process imports matplotlib and lays out the axes on the other core while
    # this one imports the simulation and runs it (hsurf/figure_process.py).
    drawer = FigureProcess.start(cfg) if cfg.output.figure else None
    try:
        from hsurf.simulation import run_scenario

        res = run_scenario(cfg, a.out, order=a.order, drawer=drawer)
    finally:
        if drawer is not None:
            drawer.close()
    print(json.dumps(res.metrics["run"], indent=2, sort_keys=True))
    print(f"wrote {a.out}/metrics.json, trajectory.csv, figure.png")
    return 0


def cmd_reproduce(a: argparse.Namespace) -> int:
    from hsurf.reproduce import reproduce_paper

    if a.what != "paper":
        raise ConfigError("reproduce", a.what, "allowed: paper")
    if a.jobs is not None and a.jobs < 1:
        raise ConfigError("--jobs", a.jobs, "must be >= 1")
    if not 1 <= a.seeds <= 1000:
        raise ConfigError("--seeds", a.seeds, "allowed range 1..1000")
    if not a.duration > 0:
        raise ConfigError("--duration", a.duration, "must be > 0")
    load(None, {"duration_s": a.duration})  # the bounds of every scenario's duration
    check_out_dir(a.out)
    reproduce_paper(Path(a.out), seeds=a.seeds, duration_s=a.duration, jobs=a.jobs,
                    cluster=a.cluster, progress=not a.quiet, order=a.order)
    print(f"wrote {a.out}/results.json, paper.md, results.csv and figures/")
    return 0


def cmd_sweep(a: argparse.Namespace) -> int:
    from hsurf.sweep import DaskBackend, LocalBackend, build_spec, expand, run_sweep

    if a.jobs is not None and a.jobs < 1:
        raise ConfigError("--jobs", a.jobs, "must be >= 1")
    if a.cluster and a.jobs is not None:
        raise ConfigError("--jobs", a.jobs, "the cluster's workers decide; give --jobs or "
                                            "--cluster, not both")
    spec = build_spec(file=a.file, scenario=a.scenario, base=_overrides(a), vary=a.vary,
                      seeds=a.seeds, samples=a.samples, random_seed=a.random_seed,
                      order=a.order)
    if a.check:
        runs = expand(spec)
        print(f"hsurf sweep: {len(runs)} runs ({len(runs) // max(1, len(spec.seeds))} points x "
              f"{len(spec.seeds)} seeds), axes: {', '.join(spec.fields) or 'none'}")
        return 0
    backend = DaskBackend(a.cluster) if a.cluster else LocalBackend(a.jobs)
    check_out_dir(a.out)
    res = run_sweep(spec, a.out, backend=backend, retry_failed=a.retry_failed,
                    figures=a.figures, trajectories=a.trajectories, progress=not a.quiet)
    print(f"hsurf sweep: {len(res.runs)} runs, {len(res.ran)} run now, {len(res.reused)} "
          f"already done, {len(res.failed)} failed; wrote {a.out}/results.csv, summary.csv"
          + (", plots/" if spec.fields else "")
          + (", failures.csv (--retry-failed runs them again)" if res.failed else ""))
    return 1 if res.failed else 0


def _order_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--order", choices=("lockstep", "asyncio"), default="lockstep",
                   help="order of the events of one instant: lockstep (default), that of hsurf "
                        "sim, which writes the same trajectory.csv and metrics, byte for byte; "
                        "or asyncio's, the order of the results before lockstep became the "
                        "default (docs/distributed.md)")


def _sweep_parser(sub: Any) -> None:
    sw = sub.add_parser("sweep", help="a scenario over axes of fields x seeds, every core or Dask",
                        description="Run a base scenario (SCENARIO.toml and the options of hsurf "
                                    "run) over axes of any fields times seeds; docs/sweeps.md.")
    _scenario_args(sw)
    sw.add_argument("--file", metavar="SWEEP.toml", help="a sweep file (base, axes, seeds)")
    _order_arg(sw)
    sw.add_argument("--vary", action="append", default=[], metavar="FIELD=V1,V2,...",
                    help="an axis over a field named as in --set (repeatable); FIELD=LO..HI a "
                         "random range (with --samples), FIELD=LO..HI:N N values")
    sw.add_argument("--seeds", type=int, metavar="N", help="seeds per point (from --seed, "
                                                            "default 1)")
    sw.add_argument("--samples", type=int, metavar="N",
                    help="random sweep: N points drawn from the axes instead of the full grid")
    sw.add_argument("--random-seed", type=int, metavar="S", help="seed of the random draws")
    sw.add_argument("--out", required=True, metavar="DIR")
    sw.add_argument("--jobs", type=int, metavar="J", help="local worker processes (default: "
                                                           "every core)")
    sw.add_argument("--cluster", metavar="ADDRESS",
                    help="a Dask scheduler, e.g. tcp://10.0.0.5:8786 (pip install "
                         "'hsurf[cluster]')")
    sw.add_argument("--retry-failed", action="store_true", help="run failed runs again")
    sw.add_argument("--figures", action="store_true", help="also each run's figure.png")
    sw.add_argument("--trajectories", action="store_true",
                    help="also each run's trajectory.csv")
    sw.add_argument("--check", action="store_true",
                    help="validate every run of the sweep, print how many, exit 0 or 2")
    sw.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    sw.set_defaults(func=cmd_sweep)


def _node_args(p: argparse.ArgumentParser, kind: str) -> None:
    if kind == "router":
        p.add_argument("scenario", nargs="?", metavar="SCENARIO", help=argparse.SUPPRESS)
        p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                       help="where the router listens, e.g. tcp/0.0.0.0:7447 (repeatable)")
    else:
        _scenario_args(p)
        p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                       help="the router, e.g. tcp/127.0.0.1:7447 (repeatable)")
        p.add_argument("--epoch", type=_finite, help="Unix time of simulated t = 0 "
                       "(simulation); absent: the wall clock (hardware)")
        p.add_argument("--epoch-file", metavar="FILE",
                       help="wait for FILE to hold the Unix time of simulated t = 0 (hsurf sim "
                            "writes it once every node is up; instead of --epoch)")
        p.add_argument("--time-scale", type=_finite, default=1.0, metavar="X")
        p.add_argument("--clock", choices=("lockstep", "scaled"),
                       default=os.environ.get("HSURF_CLOCK") or None,
                       help="lockstep: virtual time granted by the emulator, deterministic "
                            "(simulation); scaled: --epoch/--time-scale, or the wall clock "
                            "without --epoch (default: $HSURF_CLOCK, else scaled)")
        p.add_argument("--wait", type=_finite, default=0.0, metavar="S",
                       help="retry reaching the router for S seconds at start (default 0: "
                            "exit at once if it is not up)")
        p.add_argument("--user", help="Zenoh user (transport/auth/usrpwd)")
        p.add_argument("--password", help="Zenoh password")
    if kind == "agent":
        p.add_argument("--id", type=int, metavar="N",
                       help="agent number (required without --config)")
    if kind in ("floater", "agent"):
        p.add_argument("--config", metavar="FILE.toml",
                       help="the node's hardware and network: serial ports, modem driver and "
                            "addresses, vehicle link, GPS, router, credentials (docs/deploy.md)")
    if kind == "emulator":
        p.add_argument("--devices", metavar="SPEC.json",
                       help="serve emulated serial devices (modems, ESP32s, GPS) on ptys or TCP "
                            "instead of the modem and vehicle keys (hardware in the loop)")
    p.add_argument("--fleet", help="fleet name (default: the scenario's)")
    p.add_argument("--zenoh-config", metavar="FILE.json",
                   help="extra Zenoh settings: a JSON map of config paths to values")
    p.add_argument("--check", action="store_true",
                   help="validate the configuration, print what would run, exit 0 or 2")


def cmd_node(a: argparse.Namespace) -> int:
    from hsurf.nodes import NodeOptions, check, main_node, plan

    kind = a.command
    if getattr(a, "config", None):
        from hsurf.deploy import cmd_configured

        return cmd_configured(a)
    if kind == "router":
        # A router runs no scenario: the bare defaults (only its fleet is read), not load(),
        # whose checks import numpy and the channel profiles (start-up of hsurf sim).
        from common.config import ScenarioConfig

        cfg = ScenarioConfig()
    else:
        cfg = load(a.scenario, _overrides(a))
    zcfg = None
    if a.zenoh_config:
        try:
            zcfg = json.loads(Path(a.zenoh_config).read_text())
        except (OSError, ValueError) as e:
            raise ConfigError("--zenoh-config", a.zenoh_config, f"unreadable JSON ({e})") from e
    if a.fleet is not None:
        import dataclasses

        from common.keys import KeyError_, check_fleet

        try:
            check_fleet(a.fleet)
        except KeyError_ as e:
            raise ConfigError("--fleet", a.fleet, str(e)) from e
        cfg = dataclasses.replace(cfg, fleet=a.fleet)
    opts = NodeOptions(
        kind=kind,
        connect=tuple(getattr(a, "connect", []) or ["tcp/127.0.0.1:7447"]),
        listen=tuple(getattr(a, "listen", []) or []),
        fleet=cfg.fleet,
        agent_id=getattr(a, "id", None),
        epoch=getattr(a, "epoch", None),
        epoch_file=getattr(a, "epoch_file", None),
        time_scale=getattr(a, "time_scale", 1.0),
        clock=getattr(a, "clock", None) or "scaled",
        wait_s=getattr(a, "wait", 0.0) or 0.0,
        user=getattr(a, "user", None),
        password=getattr(a, "password", None),
        zenoh_config=zcfg,
        devices=getattr(a, "devices", None),
    )
    check(opts, cfg)
    if a.check:
        print(plan(opts, cfg))
        return 0
    return main_node(opts, cfg)


def cmd_sim(a: argparse.Namespace) -> int:
    from hsurf.launcher import LaunchError, RunIncomplete, run_distributed
    from hsurf.nodes import check_endpoint, check_time

    cfg = load(a.scenario, _overrides(a))
    if a.time_scale is None and a.hil:  # serial latency counts in simulated time: HIL is slower
        a.time_scale = HIL_TIME_SCALE
    clock = "scaled" if a.time_scale is not None else os.environ.get("HSURF_CLOCK") or "lockstep"
    if clock not in ("lockstep", "scaled"):
        raise ConfigError("HSURF_CLOCK", clock, "allowed: lockstep, scaled")
    if a.time_scale is not None:
        check_time(None, a.time_scale)
    if not 0 < a.stop_timeout <= 600:
        raise ConfigError("--stop-timeout", a.stop_timeout, "allowed: 0 < S <= 600 (seconds)")
    if a.listen is not None:  # the launcher connects to it: TCP only
        check_endpoint("--listen", a.listen, ("tcp",))
    check_out_dir(a.out)
    if a.record is not None:
        check_out_file(a.record, "--record")
    from tqdm import tqdm

    bar = tqdm(total=cfg.duration_s, unit="sim s", desc="hsurf sim", disable=a.quiet)
    last = [0.0]

    def progress(t: float, status: str = "") -> None:
        bar.update(max(0.0, min(t, cfg.duration_s) - last[0]))
        last[0] = min(t, cfg.duration_s)
        bar.set_postfix_str(status, refresh=False)

    def say(line: str) -> None:  # above the progress line, which stays at the bottom
        bar.write(line, file=sys.stderr)

    try:
        metrics = run_distributed(cfg, Path(a.out), listen=a.listen, time_scale=a.time_scale,
                                  progress=progress, secure=not a.insecure, record=a.record,
                                  hil=a.hil_modem if a.hil else None, clock=clock, say=say,
                                  stop_timeout_s=a.stop_timeout)
    except RunIncomplete as e:
        bar.close()
        print(f"hsurf sim: run incomplete: {e}; what was recorded is in {a.out}/metrics.json "
              f"(incomplete: the reason) and trajectory.csv; logs in {a.out}/logs",
              file=sys.stderr)
        return e.exit_code
    except LaunchError as e:
        bar.close()
        print(f"hsurf sim: error: {e} (logs in {a.out}/logs)", file=sys.stderr)
        return 1
    bar.close()
    print(json.dumps(metrics["run"], indent=2, sort_keys=True))
    for ev in metrics.get("distributed", {}).get("events", []):
        print(f"hsurf sim: t = {ev['t']:.1f} s: {ev['node']} {ev['event']}", file=sys.stderr)
    print(f"wrote {a.out}/metrics.json, trajectory.csv, figure.png, distributed.json")
    return 0


def _zenoh_file(path: str | None) -> dict[str, Any] | None:
    if not path:
        return None
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ConfigError("--zenoh-config", path, f"unreadable JSON ({e})") from e
    if not isinstance(d, dict):
        raise ConfigError("--zenoh-config", path, "expected a JSON map of config paths to values")
    return d


def _datum(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    try:
        lat, lon = (float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError("--datum", text,
                          "expected LAT,LON in degrees, e.g. 43.70,10.30") from None
    if not (-89 <= lat <= 89 and -180 <= lon <= 180):
        raise ConfigError("--datum", text, "latitude within +-89, longitude within +-180")
    return lat, lon


def _connect(endpoints: list[str]) -> list[str]:
    from hsurf.nodes import check_endpoint

    for ep in endpoints:
        check_endpoint("--connect", ep)
    return endpoints or ["tcp/127.0.0.1:7447"]


def _fleet(name: str) -> str:
    from common.keys import KeyError_, check_fleet

    try:
        return check_fleet(name)
    except KeyError_ as e:
        raise ConfigError("--fleet", name, str(e)) from e


def _run_until_signal(main: Any) -> int:
    """Run ``main(stop_event)`` until it returns or SIGINT, SIGTERM or SIGHUP sets the event
    (``main`` then closes its session and files in ``finally``)."""
    import asyncio
    import contextlib
    import signal

    async def go() -> int:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, stop.set)
        return int(await main(stop))

    try:
        return asyncio.run(go())
    except KeyboardInterrupt:
        return 0


def _live_args(a: argparse.Namespace) -> None:
    from hsurf.foxglove_ws import parse_host_port

    if a.wait is not None and a.wait < 0:
        raise ConfigError("--wait", a.wait, "must be >= 0 s (0: do not wait for the router)")
    for opt in ("foxglove", "lichtblick"):
        v = getattr(a, opt)
        if v is not None:
            try:
                parse_host_port(v)
            except ValueError as e:
                raise ConfigError(f"--{opt}", v, str(e)) from None


def cmd_monitor(a: argparse.Namespace) -> int:
    from hsurf.monitor.server import parse_listen, serve_monitor

    try:
        parse_listen(a.listen)
    except ValueError as e:
        raise ConfigError("--listen", a.listen, str(e)) from None
    from hsurf.monitor.router import load_zenoh_config, reader
    from hsurf.monitor.server import dashboard_role

    fleet, datum = _fleet(a.fleet), _datum(a.datum)
    # A credential file that is not there yet is waited for (hsurf sim writes it as it starts).
    zcfg = _zenoh_file(a.zenoh_config) if _exists(a.zenoh_config) else None
    if zcfg is not None:
        dashboard_role(zcfg, a.role, a.zenoh_config)  # a --role the credentials forbid: exit 2
    connect = _connect(a.connect)
    if a.record is not None:
        check_out_file(a.record, "--record")
    _live_args(a)

    async def main(stop: Any) -> int:
        cfg = zcfg if zcfg is not None else await load_zenoh_config(
            a.zenoh_config, who="hsurf monitor", wait_s=a.wait, stop=stop)
        if cfg is None:
            return 0  # stopped while waiting
        return await serve_monitor(connect=connect, fleet=fleet, listen=a.listen,
                                   role=dashboard_role(cfg, a.role, a.zenoh_config),
                                   zenoh_config=cfg, record=a.record, foxglove=a.foxglove,
                                   datum=datum, stop=stop, lichtblick=a.lichtblick,
                                   wait_s=a.wait, zenoh_reload=reader(a.zenoh_config))

    try:
        return _run_until_signal(main)
    except ConfigError:
        raise
    except Exception as e:  # a router that refused us, a port in use...
        print(f"hsurf monitor: error: {e}", file=sys.stderr)
        return 1


def _exists(path: str | None) -> bool:
    return path is None or is_file(path) or is_dir(path)


def cmd_record(a: argparse.Namespace) -> int:
    import asyncio
    import contextlib

    from common.keys import Keys

    fleet, datum = _fleet(a.fleet), _datum(a.datum)
    zcfg = _zenoh_file(a.zenoh_config) if _exists(a.zenoh_config) else None
    _live_args(a)
    if a.duration is not None and not a.duration > 0:
        raise ConfigError("--duration", a.duration, "must be > 0 (wall seconds)")
    connect = _connect(a.connect)
    check_out_file(a.out, "--out")

    async def main(stop: Any) -> int:
        from hsurf.monitor.router import load_zenoh_config, open_when_up, reader
        from hsurf.recording import McapRecorder

        cfg = zcfg if zcfg is not None else await load_zenoh_config(
            a.zenoh_config, who="hsurf record", wait_s=a.wait, stop=stop)
        bus = None if cfg is None else await open_when_up(
            connect, reader(a.zenoh_config), who="hsurf record", wait_s=a.wait, stop=stop)
        if bus is None:
            return 0  # stopped while waiting
        rec = McapRecorder(bus, Keys(fleet), a.out, foxglove=a.foxglove, datum=datum,
                           lichtblick=a.lichtblick)
        await rec.start_live()
        task = asyncio.create_task(rec.run())
        print(f"hsurf record: recording fleet {fleet!r} to {a.out}"
              + (f", live on ws://{rec.foxglove_url}" if a.foxglove else "")
              + (f", {rec.lichtblick.url} (foxglove.websocket.v1)" if rec.lichtblick else ""),
              flush=True)
        try:
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(stop.wait(), a.duration)
        finally:
            await rec.aclose()
            await asyncio.gather(task, return_exceptions=True)
            await bus.close()
        print(f"hsurf record: {sum(rec.counts.values())} messages on {len(rec.counts)} keys "
              f"in {a.out}", flush=True)
        if rec.dropped:
            print(f"hsurf record: {rec.dropped} samples lost: the recorder fell behind the bus "
                  "(its queue was full)", file=sys.stderr, flush=True)
        return 0

    try:
        return _run_until_signal(main)
    except ConfigError:
        raise
    except Exception as e:
        print(f"hsurf record: error: {e}", file=sys.stderr)
        return 1


def cmd_replay(a: argparse.Namespace) -> int:
    if not is_file(a.file):
        raise ConfigError("FILE", a.file, "no such recording")
    if a.figure:
        from hsurf.recording import range_error_figure

        check_out_file(a.figure, "--figure")
        try:
            out = range_error_figure(a.file, a.figure)
        except ValueError as e:
            raise ConfigError("FILE", a.file, str(e)) from None
        print(f"wrote {out}")
        return 0
    speed = float("inf") if a.speed == 0 else a.speed
    if not speed > 0:
        raise ConfigError("--speed", a.speed, "must be > 0 (0: as fast as possible)")
    if a.connect and a.listen:
        raise ConfigError("--listen", a.listen, "give --listen or --connect, not both")
    if not 0 <= a.delay <= 3600:
        raise ConfigError("--delay", a.delay, "allowed range 0..3600 (wall seconds)")
    if a.connect:
        _connect(a.connect)
    if a.listen:
        from hsurf.nodes import check_endpoint

        check_endpoint("--listen", a.listen)
    zcfg = _zenoh_file(a.zenoh_config)
    listen = a.listen or (None if a.connect else "tcp/127.0.0.1:7447")

    async def main(stop: Any) -> int:
        import asyncio
        import contextlib

        from common.zenoh_bus import ZenohBus
        from hsurf.recording import replay

        if listen:
            bus = await ZenohBus.open(mode="router", listen=[listen], config_json=zcfg)
            where = f"its own router on {listen} (connect dashboards there)"
        else:
            bus = await ZenohBus.open(mode="client", connect=a.connect, config_json=zcfg)
            where = f"the bus at {', '.join(a.connect)}"
        try:
            print(f"hsurf replay: {a.file} at x{a.speed:g} on {where}", flush=True)
            if a.delay:
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(stop.wait(), a.delay)
            while not stop.is_set():
                n = await replay(bus, a.file, speed=speed, all_keys=bool(listen) or a.all_keys,
                                 stop=stop)
                print(f"hsurf replay: put {n} samples", flush=True)
                if not a.loop:
                    break
            return 0
        finally:
            await bus.close()

    try:
        return _run_until_signal(main)
    except Exception as e:
        print(f"hsurf replay: error: {e}", file=sys.stderr)
        return 1


def cmd_access(a: argparse.Namespace) -> int:
    from hsurf.access import make_certificates, write_access

    fleet = _fleet(a.fleet)
    if a.agents < 0 or a.agents > 127:
        raise ConfigError("--agents", a.agents, "allowed range 0..127")
    users = {"floater": "floater", **{f"agent{i}": "agent" for i in range(1, a.agents + 1)}}
    if a.sim:  # a simulation of its own (docker-compose.yml): the emulator is the world
        users["emulator"] = "emulator"
    for flag, role, names in (("--operator", "operator", a.operator),
                              ("--viewer", "viewer", a.viewer),
                              ("--observer", "observer", a.observer),
                              ("--recorder", "recorder", a.recorder),
                              ("--service", "recorder", a.service),
                              ("--faults", "faults", a.faults)):
        for n in names:
            if n in users:
                raise ConfigError(flag, n, "user name given twice")
            users[n] = role
    from hsurf.nodes import check_endpoint

    no_tls = a.no_tls or a.sim
    listen = a.listen or ["tcp/0.0.0.0:7447" if no_tls else "tls/0.0.0.0:7447"]
    for ep in listen:
        check_endpoint("--listen", ep)
    tls = None
    if not no_tls:
        if not a.host:
            raise ConfigError("--host", None, "name the Floater's address(es) on the WiFi for "
                                              "its certificate, e.g. --host 192.168.4.1")
        for h in a.host:
            _check_host(h)
    if a.check:  # what it would write, and the ACL built (roles and names checked), no files
        from hsurf.access import access_control

        try:
            access_control(fleet, users, drivers=not a.sim)
        except ValueError as e:
            raise ConfigError("users", sorted(users), str(e)) from None
        print(f"hsurf access: fleet {fleet!r}, {'simulation' if a.sim else 'vehicles'}, "
              f"listen {', '.join(listen)}, {'plain TCP' if no_tls else 'TLS'}; would write "
              f"{a.out}/router.json and a settings file per user: "
              + ", ".join(f"{u} ({r})" for u, r in users.items()))
        return 0
    out = private_dir(check_out_dir(a.out))  # it holds every password and the router's key
    if not no_tls:
        tls = make_certificates(out / "tls", a.host)
    try:
        files = write_access(out, fleet, users, listen=listen, tls=tls, drivers=not a.sim)
    except ValueError as e:
        raise ConfigError("users", sorted(users), str(e)) from None
    print(f"wrote {files['router']} (hsurf router --zenoh-config) and a settings file per user: "
          + ", ".join(f"{u} ({r})" for u, r in users.items())
          + (f"; CA certificate {tls.ca_cert}" if tls else ""))
    return 0


def _check_host(h: str) -> None:
    """An IP address or a DNS name (it goes into the certificate's subjectAltName)."""
    import ipaddress
    import re

    try:
        ipaddress.ip_address(h.strip("[]"))
        return
    except ValueError:
        pass
    label = r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)"
    if len(h) > 253 or not re.fullmatch(rf"{label}(\.{label})*\.?", h):
        raise ConfigError("--host", h, "an IP address or a DNS name, e.g. 192.168.4.1")


def _operator_parsers(sub: Any) -> None:
    ac = sub.add_parser("access", help="users, roles and TLS certificates for the Floater's router")
    ac.add_argument("--out", required=True, metavar="DIR")
    ac.add_argument("--fleet", default="sim")
    ac.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                    help="where the router listens (default tls/0.0.0.0:7447)")
    ac.add_argument("--host", action="append", default=[], metavar="ADDRESS",
                    help="the Floater's address clients connect to, in its certificate")
    ac.add_argument("--agents", type=int, default=3, metavar="N", help="users agent1..agentN")
    ac.add_argument("--operator", action="append", default=[], metavar="NAME")
    ac.add_argument("--viewer", action="append", default=[], metavar="NAME")
    ac.add_argument("--observer", action="append", default=[], metavar="NAME",
                    help="a watching client (same rights as --viewer)")
    ac.add_argument("--recorder", action="append", default=[], metavar="NAME",
                    help="hsurf record (watches, puts nothing)")
    ac.add_argument("--service", action="append", default=[], metavar="NAME",
                    help="a recorder or other service that never commands (= --recorder)")
    ac.add_argument("--faults", action="append", default=[], metavar="NAME",
                    help="may put sim/fault (run-time faults in a simulation) and watch")
    ac.add_argument("--no-tls", action="store_true", help="user/password over plain TCP")
    ac.add_argument("--sim", action="store_true",
                    help="for a simulation (docker-compose.yml): an 'emulator' user serves the "
                         "modems and vehicles, the nodes run no drivers; plain TCP")
    ac.add_argument("--check", action="store_true",
                    help="validate the options and print what would be written; write nothing")
    ac.set_defaults(func=cmd_access)
    def zenoh_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                       help="the Floater's router, e.g. tls/192.168.4.1:7447 (repeatable; "
                            "default tcp/127.0.0.1:7447)")
        p.add_argument("--zenoh-config", metavar="FILE.json",
                       help="Zenoh settings: user/password, TLS certificates (docs/operators.md)")
        p.add_argument("--fleet", default="sim", help="fleet name (default sim)")
        p.add_argument("--datum", metavar="LAT,LON",
                       help="latitude,longitude of local x/y = 0 for Foxglove's map")
        p.add_argument("--foxglove", metavar="HOST:PORT",
                       help="also serve every sample live to Foxglove (foxglove.sdk.v1)")
        p.add_argument("--wait", type=_finite, metavar="S",
                       help="give up after S s if the router (or the --zenoh-config file) is "
                            "not there yet (default: keep waiting, with backoff, until Ctrl-C)")
        p.add_argument("--lichtblick", metavar="HOST:PORT",
                       help="also serve every sample live over foxglove.websocket.v1 "
                            "(Lichtblick, Foxglove Studio 1.x)")

    mo = sub.add_parser("monitor", help="the operators' web dashboard")
    zenoh_args(mo)
    mo.add_argument("--listen", default="127.0.0.1:8080", metavar="HOST:PORT",
                    help="where the dashboard is served (default 127.0.0.1:8080)")
    mo.add_argument("--role", choices=("operator", "viewer"), default=None,
                    help="the page's role (default: the credential file's hsurf/role, else "
                         "operator); viewer: the page only watches. A role the credentials do "
                         "not have is refused (the router's access control decides anyway)")
    mo.add_argument("--record", metavar="FILE.mcap", help="record every sample meanwhile")
    mo.set_defaults(func=cmd_monitor)
    rc = sub.add_parser("record", help="record every bus sample of a fleet to MCAP")
    zenoh_args(rc)
    rc.add_argument("--out", required=True, metavar="FILE.mcap")
    rc.add_argument("--duration", type=_finite, metavar="S", help="stop after S wall seconds")
    rc.set_defaults(func=cmd_record)
    rpl = sub.add_parser("replay", help="play a recorded MCAP file back on a bus")
    rpl.add_argument("file", metavar="FILE.mcap")
    rpl.add_argument("--listen", metavar="ENDPOINT",
                     help="replay on a router of its own listening here (default "
                          "tcp/127.0.0.1:7447); point hsurf monitor at it")
    rpl.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                     help="replay onto an existing bus instead (acting keys are skipped)")
    rpl.add_argument("--zenoh-config", metavar="FILE.json")
    rpl.add_argument("--speed", type=_finite, default=1.0, metavar="X",
                     help="times the recorded pace (default 1; 0: as fast as possible)")
    rpl.add_argument("--loop", action="store_true", help="start again at the end")
    rpl.add_argument("--delay", type=_finite, default=0.0, metavar="S",
                     help="wait S seconds before playing (let dashboards connect)")
    rpl.add_argument("--all-keys", action="store_true",
                     help="with --connect, replay operator/command, modem tx and vehicle cmd too")
    rpl.add_argument("--figure", metavar="PNG",
                     help="do not replay: write the range and range-error figure per agent")
    rpl.set_defaults(func=cmd_replay)


def parser() -> argparse.ArgumentParser:
    p = Parser(prog="hsurf", description="H-SURF swarm stack")
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="one scenario in one process under virtual time")
    _scenario_args(r)
    r.add_argument("--out", default="out/run", metavar="DIR")
    _order_arg(r)
    r.set_defaults(func=cmd_run)
    sm = sub.add_parser("sim", help="the scenario as separate processes over Zenoh")
    _scenario_args(sm)
    sm.add_argument("--time-scale", type=_finite, default=None, metavar="X",
                    help=f"run on the wall clock times X (live demos, dashboards, --hil: "
                         f"default {HIL_TIME_SCALE:g} there); without it every process runs on "
                         f"lockstep virtual time, deterministic and as fast as the CPUs allow "
                         f"($HSURF_CLOCK=scaled: scale 10)")
    sm.add_argument("--listen", metavar="ENDPOINT",
                    help="where the router listens (default tcp/127.0.0.1:<free port>)")
    sm.add_argument("--out", default="out/sim", metavar="DIR")
    sm.add_argument("--insecure", action="store_true",
                    help="no authentication and no access control on the router")
    sm.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    sm.add_argument("--stop-timeout", type=float, default=2.0, metavar="S",
                    help="on SIGINT/SIGTERM/SIGHUP or at the end, every process is stopped "
                         "within S wall seconds, agents first; SIGKILL for the slow ones "
                         "(default 2)")
    sm.add_argument("--record", metavar="FILE.mcap",
                    help="record every bus sample of the run to an MCAP file")
    sm.add_argument("--hil", action="store_true",
                    help="hardware in the loop: the real serial modem, ESP32 and GPS drivers "
                         "against emulated devices on ptys (docs/drivers.md)")
    sm.add_argument("--hil-modem", choices=("s2c", "micromodem"), default="s2c",
                    help="the modem the emulated devices speak with --hil (default s2c)")
    sm.set_defaults(func=cmd_sim)
    for kind, help_ in (("router", "a Zenoh router embedded in Python"),
                        ("emulator", "the acoustic channel emulator and simulated vehicles"),
                        ("floater", "the Floater's TDMA scheduler"),
                        ("agent", "one agent's controller")):
        np_ = sub.add_parser(kind, help=help_)
        _node_args(np_, kind)
        np_.set_defaults(func=cmd_node)
    _operator_parsers(sub)
    _sweep_parser(sub)
    rp = sub.add_parser("reproduce", help="reproduce the paper's simulation tables")
    rp.add_argument("what", choices=["paper"])
    rp.add_argument("--out", default="out/paper", metavar="DIR")
    rp.add_argument("--seeds", type=int, default=9, help="seeds per row (median reported)")
    rp.add_argument("--duration", type=_finite, default=1000.0)
    _order_arg(rp)
    rp.add_argument("--jobs", type=int, help="local worker processes (default: every core)")
    rp.add_argument("--cluster", metavar="ADDRESS", help="run on a Dask cluster, e.g. "
                                                         "tcp://10.0.0.5:8786 (docs/sweeps.md)")
    rp.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    rp.set_defaults(func=cmd_reproduce)
    return p


def main(argv: list[str] | None = None) -> int:
    import logging

    args = parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args))
    except ConfigError as e:
        print(f"hsurf: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
