"""The ``hsurf`` command line.

``hsurf run``       one scenario, every service in one process, virtual time
``hsurf reproduce`` every simulation row of the paper's Tables 6 and 7, side by side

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

from common.config import BEHAVIOURS, ConfigError, load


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
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override any scenario field, e.g. --set vehicle.heading_rate_deg_s=25")


def _overrides(a: argparse.Namespace) -> dict[str, Any]:
    o: dict[str, Any] = {}
    for name, key in (("behaviour", "behaviour"), ("shape", "shape"), ("agents", "agents"),
                      ("duration", "duration_s"), ("profile", "profile"), ("seed", "seed")):
        v = getattr(a, name)
        if v is not None:
            o[key] = v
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


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hsurf", description="H-SURF swarm stack")
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="one scenario in one process under virtual time")
    _scenario_args(r)
    r.add_argument("--out", default="out/run", metavar="DIR")
    r.set_defaults(func=cmd_run)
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
