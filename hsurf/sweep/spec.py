"""What a sweep is: a base scenario, axes over scenario fields, seeds; expanded into runs.

Pure: no I/O beyond reading the sweep file, no simulation. Every point of the sweep is validated
by :func:`common.config.load` before anything runs, so a wrong ``--vary`` value or sweep file
fails at once with the scenario's own message (field, value, what is allowed), exit code 2.

Fields are named as in ``hsurf run --set`` (``controller.surge_n``, ``agents``, ``shape``). Axis
values are lists (grid: the Cartesian product of every axis), ranges ``{min, max, num}`` (a grid
of ``num`` evenly spaced values), or ranges ``{min, max}`` drawn at random (``samples`` points,
each axis independently, from the sweep's ``random_seed``). Each point runs once per seed.
"""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import itertools
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.config import ConfigError, ScenarioConfig, cli_value, load

MODES = ("grid", "random")
MAX_RUNS = 100_000  # runs in one sweep (as --seeds)
_FILE_KEYS = ("scenario", "seeds", "mode", "samples", "random_seed", "set", "vary", "case")


@dataclass(frozen=True)
class Axis:
    """One varied field: explicit ``values``, or a range ``lo``..``hi`` (``num`` points on a grid,
    or drawn at random; ``log`` spacing)."""

    field: str
    values: tuple[Any, ...] = ()
    lo: float | None = None
    hi: float | None = None
    num: int | None = None
    log: bool = False

    @property
    def is_range(self) -> bool:
        return self.lo is not None

    def grid(self) -> tuple[Any, ...]:
        if not self.is_range:
            return self.values
        if self.num is None:
            raise ConfigError(f"vary.{self.field}", {"min": self.lo, "max": self.hi},
                              "a range without num needs mode = random (--samples N); give "
                              "num = N for N evenly spaced values, or a list of values")
        assert self.lo is not None and self.hi is not None
        integer = isinstance(self.lo, int) and isinstance(self.hi, int) and not self.log
        out = []
        for i in range(self.num):
            f = i / (self.num - 1) if self.num > 1 else 0.0
            v = (math.exp(math.log(self.lo) + f * (math.log(self.hi) - math.log(self.lo)))
                 if self.log else self.lo + f * (self.hi - self.lo))
            out.append(round(v) if integer else float(v))
        return tuple(dict.fromkeys(out))  # integer grids may repeat a value

    def draw(self, rng: Any) -> Any:
        if not self.is_range:
            return self.values[int(rng.integers(len(self.values)))]
        assert self.lo is not None and self.hi is not None
        if isinstance(self.lo, int) and isinstance(self.hi, int) and not self.log:
            return int(rng.integers(self.lo, self.hi + 1))
        if self.log:
            return float(math.exp(rng.uniform(math.log(self.lo), math.log(self.hi))))
        return float(rng.uniform(self.lo, self.hi))


@dataclass(frozen=True)
class SweepSpec:
    """A base scenario (file and ``--set`` overrides) with axes, seeds and a sampling mode."""

    scenario: str | None = None
    base: dict[str, Any] = field(default_factory=dict)
    axes: tuple[Axis, ...] = ()
    # Named sets of overrides that are not a grid (e.g. the paper's table rows); each runs with
    # every point of the axes. Their fields are columns of the table like the axes'.
    cases: tuple[dict[str, Any], ...] = ()
    seeds: tuple[int, ...] = (1,)
    mode: str = "grid"
    samples: int = 0
    random_seed: int = 0
    # The order of events of every run (hsurf.simulation.in_process): lockstep, the default, or
    # asyncio, the old reference (``--order asyncio``).
    order: str = "lockstep"

    @property
    def fields(self) -> tuple[str, ...]:
        case_fields = dict.fromkeys(k for c in self.cases for k in c)
        return (*case_fields, *(a.field for a in self.axes if a.field not in case_fields))

    def points(self) -> list[dict[str, Any]]:
        """Every point of the sweep in a fixed order (cases, then the grid: the first axis
        varies slowest)."""
        grid = self._grid_points()
        if not self.cases:
            return grid
        return [{**c, **g} for c in self.cases for g in grid]

    def _grid_points(self) -> list[dict[str, Any]]:
        if not self.axes:
            return [{}]
        if self.mode == "grid":
            grids = [a.grid() for a in self.axes]
            return [dict(zip((a.field for a in self.axes), combo, strict=True))
                    for combo in itertools.product(*grids)]
        import numpy as np

        rng = np.random.default_rng([self.random_seed, 14])
        return [{a.field: a.draw(rng) for a in self.axes} for _ in range(self.samples)]

    def to_dict(self) -> dict[str, Any]:
        d = {"scenario": self.scenario, "set": self.base, "seeds": list(self.seeds),
             "cases": list(self.cases),
             "mode": self.mode, "samples": self.samples, "random_seed": self.random_seed,
             "vary": {a.field: _axis_dict(a) for a in self.axes}}
        if self.order != "lockstep":
            d["order"] = self.order
        return d


def _axis_dict(a: Axis) -> Any:
    if not a.is_range:
        return list(a.values)
    d: dict[str, Any] = {"min": a.lo, "max": a.hi}
    if a.num is not None:
        d["num"] = a.num
    if a.log:
        d["log"] = True
    return d


@dataclass(frozen=True)
class Run:
    """One scenario of the sweep: a point, a seed and the resolved, validated configuration."""

    index: int
    point: dict[str, Any]
    seed: int
    cfg: ScenarioConfig
    run_id: str


def _split_top(text: str) -> list[str]:
    """Split on commas outside brackets (``[0.08,0],[0,0.08]`` is two values)."""
    parts: list[str] = []
    cur: list[str] = []
    depth = 0
    for ch in text:
        if ch in "[(":
            depth += 1
        elif ch in "])":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    parts.append("".join(cur))
    return parts


def parse_vary(item: str) -> Axis:
    """``FIELD=V1,V2,...`` | ``FIELD=[V1, V2]`` (a list literal, for values with commas, e.g.
    ``shape=["circle:30","star:30,10"]``) | ``FIELD=LO..HI`` (a random range, with --samples) |
    ``FIELD=LO..HI:N`` (N evenly spaced values)."""
    if "=" not in item:
        raise ConfigError("--vary", item, "expected FIELD=V1,V2,... (FIELD as in --set)")
    name, text = (s.strip() for s in item.split("=", 1))
    if not name:
        raise ConfigError("--vary", item, "expected FIELD=V1,V2,... (FIELD as in --set)")
    if not text:
        raise ConfigError(f"--vary {name}", text, "at least one value is required")
    if ".." in text and not text.startswith("["):
        lo_t, rest = text.split("..", 1)
        num = None
        if ":" in rest:
            rest, num_t = rest.rsplit(":", 1)
            num = cli_value(num_t)
        return _range_axis(f"--vary {name}", name, {"min": cli_value(lo_t), "max": cli_value(rest),
                                                    **({"num": num} if num is not None else {})})
    if text.startswith("["):
        try:
            values = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            raise ConfigError(f"--vary {name}", text, "not a valid list literal") from None
        if not isinstance(values, list):
            raise ConfigError(f"--vary {name}", text, "expected a list of values")
    else:
        values = [cli_value(v.strip()) for v in _split_top(text)]
    return _list_axis(f"--vary {name}", name, values)


def _list_axis(where: str, name: str, values: list[Any]) -> Axis:
    if not values:
        raise ConfigError(where, values, "at least one value is required")
    keyed = [json.dumps(v, sort_keys=True) for v in values]
    if len(set(keyed)) != len(keyed):
        raise ConfigError(where, values, "a value is given twice")
    return Axis(name, values=tuple(values))


def _range_axis(where: str, name: str, d: dict[str, Any]) -> Axis:
    unknown = set(d) - {"min", "max", "num", "log"}
    if unknown:
        raise ConfigError(where, d, f"unknown key(s) {sorted(unknown)}; allowed: min, max, num, "
                                    "log")
    lo, hi = d.get("min"), d.get("max")
    for v in (lo, hi):
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ConfigError(where, d, "min and max must be finite numbers")
    assert lo is not None and hi is not None
    if not lo < hi:
        raise ConfigError(where, d, "min must be < max")
    num = d.get("num")
    if num is not None and (isinstance(num, bool) or not isinstance(num, int)
                            or not 1 <= num <= MAX_RUNS):
        raise ConfigError(where, d, f"num must be an integer in 1..{MAX_RUNS}")
    log = d.get("log", False)
    if not isinstance(log, bool):
        raise ConfigError(where, d, "log must be true or false")
    if log and lo <= 0:
        raise ConfigError(where, d, "a log range needs min > 0")
    return Axis(name, lo=lo, hi=hi, num=num, log=log)


def _axis_from_file(name: str, v: Any) -> Axis:
    where = f"vary.{name}"
    if isinstance(v, dict):
        return _range_axis(where, name, v)
    if isinstance(v, list):
        return _list_axis(where, name, v)
    raise ConfigError(where, v, "a list of values, or a table {min, max[, num][, log]}")


def _seeds(v: Any, where: str = "seeds", first: int = 1) -> tuple[int, ...]:
    if isinstance(v, int) and not isinstance(v, bool):
        if not 1 <= v <= 100000:
            raise ConfigError(where, v, "allowed range 1..100000")
        return tuple(range(first, first + v))
    if isinstance(v, list) and v and all(isinstance(s, int) and not isinstance(s, bool)
                                         and s >= 0 for s in v):
        if len(set(v)) != len(v):
            raise ConfigError(where, v, "a seed is given twice")
        return tuple(v)
    raise ConfigError(where, v, "a count N (seeds first..first+N-1) or a list of seeds >= 0")


def read_sweep_file(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError("--file", str(p), "file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError("--file", str(p), f"unreadable ({e})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError("--file", str(p), f"not valid TOML ({e})") from None
    for k in data:
        if k not in _FILE_KEYS:
            raise ConfigError(k, data[k],
                              f"unknown sweep-file key; allowed: {', '.join(_FILE_KEYS)}")
    scen = data.get("scenario")
    if scen is not None:
        if not isinstance(scen, str):
            raise ConfigError("scenario", scen, "the path of a scenario TOML file")
        sp = Path(scen)
        data["scenario"] = str(sp if sp.is_absolute() else p.parent / sp)
    for k in ("set", "vary"):
        if not isinstance(data.get(k, {}), dict):
            raise ConfigError(k, data[k], "must be a table of FIELD = value(s)")
    return data


def build_spec(*, file: str | Path | None = None, scenario: str | None = None,
               base: dict[str, Any] | None = None, vary: list[str] | tuple[str, ...] = (),
               seeds: int | None = None, samples: int | None = None,
               random_seed: int | None = None, order: str = "lockstep") -> SweepSpec:
    """A sweep from a sweep file and/or the command line (the command line wins); ``order``:
    the order of events of every run (``hsurf.simulation.in_process``)."""
    from hsurf.simulation import ORDERS

    if order not in ORDERS:
        raise ConfigError("--order", order, f"allowed: {', '.join(ORDERS)}")
    data = read_sweep_file(file) if file is not None else {}
    axes: dict[str, Axis] = {n: _axis_from_file(n, v) for n, v in data.get("vary", {}).items()}
    for item in vary:
        a = parse_vary(item)
        axes[a.field] = a
    merged_base = {**_flatten(data.get("set", {})), **(base or {})}
    for name in axes:
        merged_base.pop(name, None)
    first = merged_base.pop("seed", 1)
    if isinstance(first, bool) or not isinstance(first, int) or first < 0:
        raise ConfigError("seed", first, "an integer >= 0 (the first seed of the sweep)")
    seeds_v: tuple[int, ...]
    if seeds is not None:
        seeds_v = _seeds(seeds, "--seeds", first)
    elif "seeds" in data:
        seeds_v = _seeds(data["seeds"], "seeds", first)
    else:
        seeds_v = (first,)
    if "seed" in axes:
        raise ConfigError("--vary seed", list(axes["seed"].values), "use --seeds N (or seeds = "
                                                                     "[...] in the sweep file)")
    mode = data.get("mode", "grid")
    n_samples = samples if samples is not None else data.get("samples", 0)
    if samples is not None:
        mode = "random"
    if mode not in MODES:
        raise ConfigError("mode", mode, f"allowed: {', '.join(MODES)}")
    if mode == "random" and (isinstance(n_samples, bool) or not isinstance(n_samples, int)
                             or not 1 <= n_samples <= MAX_RUNS):
        raise ConfigError("samples" if samples is None else "--samples", n_samples,
                              f"random mode needs samples = N in 1..{MAX_RUNS}")
    rs = random_seed if random_seed is not None else data.get("random_seed", 0)
    if isinstance(rs, bool) or not isinstance(rs, int) or rs < 0:
        raise ConfigError("random_seed", rs, "an integer >= 0")
    cases = data.get("case", [])
    if not isinstance(cases, list) or not all(isinstance(c, dict) and c for c in cases):
        raise ConfigError("case", cases, "[[case]] tables of FIELD = value, one per case")
    spec = SweepSpec(scenario=scenario if scenario is not None else data.get("scenario"),
                     base=merged_base, axes=tuple(axes.values()), seeds=seeds_v, mode=mode,
                     cases=tuple(_flatten(c) for c in cases),
                     samples=n_samples if mode == "random" else 0, random_seed=rs,
                     order=order)
    points = spec.samples if mode == "random" else math.prod(len(a.grid()) for a in spec.axes)
    n_runs = max(1, len(spec.cases)) * points * len(spec.seeds)
    if n_runs > MAX_RUNS:  # a typo, not a sweep: expanding it would not end
        raise ConfigError("sweep", n_runs, f"at most {MAX_RUNS} runs (points x seeds) in one "
                          "sweep")
    return spec


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``[set]`` may hold dotted keys or sub-tables; both become ``--set`` names."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict) and name != "channel" and not prefix:
            out.update(_flatten(v, f"{name}."))
        else:
            out[name] = v
    return out


# -- identity of a run --------------------------------------------------------------------------

_CODE_DIRS = ("common", "agent", "floater", "acoustic_channel_emulator")
_CODE_FILES = ("hsurf/simulation.py",)
_code_version: str | None = None


def code_version() -> str:
    """A hash of the source that decides a run's result (the simulation's packages), so that a
    sweep re-runs what a code change may have changed, and a worker on other code is caught."""
    global _code_version
    if _code_version is None:
        import numpy

        root = Path(__file__).resolve().parents[2]
        h = hashlib.sha256(f"numpy {numpy.__version__}\n".encode())
        files = [root / f for f in _CODE_FILES]
        for d in _CODE_DIRS:
            files.extend((root / d).rglob("*.py"))
        for f in sorted(files, key=lambda f: f.relative_to(root).as_posix()):
            h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
        _code_version = h.hexdigest()[:16]
    return _code_version


def scenario_dict(cfg: ScenarioConfig) -> dict[str, Any]:
    """The resolved scenario as JSON data (what a worker rebuilds the run from)."""
    return json.loads(json.dumps(cfg.to_dict(), sort_keys=True))


def run_id(cfg: ScenarioConfig, code: str, order: str = "lockstep") -> str:
    d = scenario_dict(cfg)
    d["output"].pop("figure", None)  # drawing a figure does not change a result
    key: dict[str, Any] = {"scenario": d, "code": code}
    if order != "lockstep":  # another order is another result (the default's ids unchanged)
        key["order"] = order
    text = json.dumps(key, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def cost(cfg: ScenarioConfig) -> float:
    """A run's expected cost, relative: to start the longest runs first, so that a sweep does not
    end with one core busy on a long run and the others idle. CPU time per 1000 simulated
    seconds is about 0.9 s + 0.19 s per agent (docs/benchmarks.md), so simulated seconds times
    (agents + 5)."""
    return cfg.duration_s * (cfg.agents + 5)


def expand(spec: SweepSpec) -> list[Run]:
    """Every run of the sweep, validated, in table order (points, then seeds)."""
    code = code_version()
    runs: list[Run] = []
    seen: dict[str, int] = {}
    for point in spec.points():
        for seed in spec.seeds:
            over = {**spec.base, **point, "seed": seed}
            cfg = load(spec.scenario, over)
            cfg = dataclasses.replace(cfg, output=dataclasses.replace(cfg.output, figure=False))
            rid = run_id(cfg, code, spec.order)
            if rid in seen:  # e.g. a random draw repeated, or a value equal after validation
                continue
            seen[rid] = len(runs)
            runs.append(Run(len(runs), point, seed, cfg, rid))
    return runs
