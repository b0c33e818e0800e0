"""The ``hsurf`` command line.

``hsurf run``       one scenario, every service in one process, virtual time
``hsurf sim``       the same scenario, every service its own process over Zenoh, scaled time
``hsurf reproduce`` every simulation row of the paper's Tables 6 and 7, side by side
``hsurf router|emulator|floater|agent``  one process of the distributed system (``--check``
                    validates the configuration, prints what it would run, exits 0 or 2)

Exit codes: 0 success, 2 bad input (an unknown option, a wrong scenario value: the message names
the field, the value and what is allowed), 1 an unexpected failure.
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
from pathlib import Path
from typing import Any

from common.config import BEHAVIOURS, RANGE_RATE_SOURCES, ConfigError, load


def _value(text: str) -> Any:
    """``--set`` values: numbers, booleans, lists as Python/TOML literals, else the string."""
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", metavar="SCENARIO.toml",
                   help="scenario file (default: the paper's HEB Fencing set-up)")
    p.add_argument("--behaviour", choices=BEHAVIOURS)
    p.add_argument("--shape", help="circle:R | square:L | star:R_OUT,R_IN | ellipse:A,B | "
                                   "polygon:x1,y1;x2,y2;...")
    p.add_argument("--agents", type=int, metavar="N")
    p.add_argument("--duration", type=float, metavar="S", help="simulated seconds")
    p.add_argument("--profile", help="acoustic channel profile: paper | pool | field")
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
        o[k.strip()] = _value(v.strip())
    return o


def cmd_run(a: argparse.Namespace) -> int:
    from hsurf.simulation import run_scenario

    cfg = load(a.scenario, _overrides(a))
    res = run_scenario(cfg, a.out)
    print(json.dumps(res.metrics["run"], indent=2, sort_keys=True))
    print(f"wrote {a.out}/metrics.json, trajectory.csv, figure.png")
    return 0


def cmd_reproduce(a: argparse.Namespace) -> int:
    from hsurf.reproduce import reproduce_paper

    if a.what != "paper":
        raise ConfigError("reproduce", a.what, "allowed: paper")
    reproduce_paper(Path(a.out), seeds=a.seeds, duration_s=a.duration, jobs=a.jobs)
    print(f"wrote {a.out}/results.json and {a.out}/paper.md")
    return 0


def _node_args(p: argparse.ArgumentParser, kind: str) -> None:
    if kind == "router":
        p.add_argument("scenario", nargs="?", metavar="SCENARIO", help=argparse.SUPPRESS)
        p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                       help="where the router listens, e.g. tcp/0.0.0.0:7447 (repeatable)")
    else:
        _scenario_args(p)
        p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                       help="the router, e.g. tcp/127.0.0.1:7447 (repeatable)")
        p.add_argument("--epoch", type=float, help="Unix time of simulated t = 0 "
                       "(simulation); absent: the wall clock (hardware)")
        p.add_argument("--time-scale", type=float, default=1.0, metavar="X")
        p.add_argument("--user", help="Zenoh user (transport/auth/usrpwd)")
        p.add_argument("--password", help="Zenoh password")
    if kind == "agent":
        p.add_argument("--id", type=int, required=True, metavar="N", help="agent number")
    p.add_argument("--fleet", help="fleet name (default: the scenario's)")
    p.add_argument("--zenoh-config", metavar="FILE.json",
                   help="extra Zenoh settings: a JSON map of config paths to values")
    p.add_argument("--check", action="store_true",
                   help="validate the configuration, print what would run, exit 0 or 2")


def cmd_node(a: argparse.Namespace) -> int:
    from hsurf.nodes import NodeOptions, check, main_node, plan

    kind = a.command
    cfg = load(None) if kind == "router" else load(a.scenario, _overrides(a))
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
        time_scale=getattr(a, "time_scale", 1.0),
        user=getattr(a, "user", None),
        password=getattr(a, "password", None),
        zenoh_config=zcfg,
    )
    check(opts, cfg)
    if a.check:
        print(plan(opts, cfg))
        return 0
    return main_node(opts, cfg)


def cmd_sim(a: argparse.Namespace) -> int:
    from hsurf.launcher import LaunchError, run_distributed

    cfg = load(a.scenario, _overrides(a))
    if not a.time_scale > 0:
        raise ConfigError("--time-scale", a.time_scale, "must be > 0")
    from tqdm import tqdm

    bar = tqdm(total=cfg.duration_s, unit="sim s", desc="hsurf sim", disable=a.quiet)
    last = [0.0]

    def progress(t: float) -> None:
        bar.update(max(0.0, min(t, cfg.duration_s) - last[0]))
        last[0] = min(t, cfg.duration_s)

    try:
        metrics = run_distributed(cfg, Path(a.out), listen=a.listen, time_scale=a.time_scale,
                                  progress=progress, secure=not a.insecure)
    except LaunchError as e:
        bar.close()
        print(f"hsurf sim: error: {e} (logs in {a.out}/logs)", file=sys.stderr)
        return 1
    bar.close()
    print(json.dumps(metrics["run"], indent=2, sort_keys=True))
    print(f"wrote {a.out}/metrics.json, trajectory.csv, figure.png")
    return 0


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hsurf", description="H-SURF swarm stack")
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="one scenario in one process under virtual time")
    _scenario_args(r)
    r.add_argument("--out", default="out/run", metavar="DIR")
    r.set_defaults(func=cmd_run)
    sm = sub.add_parser("sim", help="the scenario as separate processes over Zenoh")
    _scenario_args(sm)
    sm.add_argument("--time-scale", type=float, default=10.0, metavar="X",
                    help="simulated seconds per wall second (default 10)")
    sm.add_argument("--listen", metavar="ENDPOINT",
                    help="where the router listens (default tcp/127.0.0.1:<free port>)")
    sm.add_argument("--out", default="out/sim", metavar="DIR")
    sm.add_argument("--insecure", action="store_true",
                    help="no authentication and no access control on the router")
    sm.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    sm.set_defaults(func=cmd_sim)
    for kind, help_ in (("router", "a Zenoh router embedded in Python"),
                        ("emulator", "the acoustic channel emulator and simulated vehicles"),
                        ("floater", "the Floater's TDMA scheduler"),
                        ("agent", "one agent's controller")):
        np_ = sub.add_parser(kind, help=help_)
        _node_args(np_, kind)
        np_.set_defaults(func=cmd_node)
    rp = sub.add_parser("reproduce", help="reproduce the paper's simulation tables")
    rp.add_argument("what", choices=["paper"])
    rp.add_argument("--out", default="out/paper", metavar="DIR")
    rp.add_argument("--seeds", type=int, default=9, help="seeds per row (median reported)")
    rp.add_argument("--duration", type=float, default=1000.0)
    rp.add_argument("--jobs", type=int, default=2, help="worker processes")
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
