"""Scenario configuration: one TOML file, validated field by field.

Every section maps to a frozen dataclass; every field has a default (the paper's simulation
set-up of Tables 3 and 6-7), so an empty file, or no file, is the paper's HEB Fencing scenario.
Command-line options override the file. Any wrong value raises :class:`ConfigError`, whose
message names the field (``section.name``), the value and what is allowed; the CLI prints it and
exits with code 2.

See ``docs/scenarios.md`` for every field.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import math
import reprlib
import stat
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

BEHAVIOURS = ("heb-fencing", "heb-milling", "rvb-fencing", "rvb-milling")
INSIDE_BEHAVIOURS = ("keep-heading", "random-turns")
ESTIMATOR_FALLBACKS = ("speed-prior", "min-norm", "speed-prior-mean")
RANGE_DELAYS = ("protocol", "paper-sim")
LAYOUTS = ("random", "explicit")
RANGE_RATE_SOURCES = ("differenced", "doppler", "fused")  # see agent/range_rate.py
FAILSAFE_ACTIONS = ("surface", "stop")  # see agent/service.py and docs/reliability.md
RVB_FENCING_RULES = ("turn-back", "paper")  # agent/controllers.py, docs/robustness.md
# Sane upper bounds: a value beyond them is a typo (or an attack), not a scenario.
MAX_DURATION_S = 1e6  # about 11.6 days of simulated time
MAX_RANGE_M = 10000.0  # five times an acoustic modem's range at sea (2 km)
MIN_RANGE_M = 0.1
MAX_SCENARIO_BYTES = 1_000_000  # a scenario file is a few kB
MAX_NAME_CHARS = 200
MAX_CHANNEL_VALUE = 1e6  # no channel field (m, s, m/s, probabilities) comes near it
REDACTED = "<redacted>"


class ConfigError(ValueError):
    """A configuration value that is wrong: names the field, the value and what is allowed."""

    def __init__(self, field_name: str, value: Any, allowed: str) -> None:
        self.field = field_name
        self.value = value
        self.allowed = allowed
        msg = f"{field_name} = {_SHORT.repr(value)} is invalid: {allowed}"
        # One line whatever the file holds: control characters (a key "\r") are escaped.
        super().__init__("".join(c if c.isprintable() else repr(c)[1:-1] for c in msg))


# Values in messages are cut short: one line, whatever a file holds (a 1 MB string, a table
# nested a thousand deep).
_SHORT = reprlib.Repr()
_SHORT.maxlevel, _SHORT.maxstring, _SHORT.maxother = 3, 80, 80
_SHORT.maxlist = _SHORT.maxtuple = _SHORT.maxdict = 8


@dataclass(frozen=True)
class ControllerConfig:
    surge_n: float = 0.5  # Table 3: f_x
    direction: int = 1  # D: +1 clockwise, -1 counter-clockwise
    k_deg_per_m: float = 20.0  # milling gain k (section 2.4.2)
    k_rate_deg_s: float = 0.0  # RVB milling periodic rate (Eq. 2); 0 in the paper's simulations
    dpsi_deg: float = 20.0  # RVB fencing rotation step (section 2.4.1)
    rvb_fencing: str = "turn-back"  # turn-back (default) | paper (Alg. 1 as written)
    escalate_after: int = 4  # turn-back: growing ranges in a row before a 180 deg turn
    fence_guard: bool = True  # fencing: dead-reckon between ranges, turn back at the fence
    window: int = 5  # HEB FIFO length (Table 3)
    estimator_fallback: str = "speed-prior"  # poorly conditioned HEB window; see agent/estimator
    predict: bool = True  # HEB Milling: carry theta and r forward to now (beyond the paper)
    track: bool = True  # HEB Milling: track (r, theta) between updates, Eq. 11 every tick
    milling_start: str = "slow"  # HEB Milling tracker start: slow | loiter | fit (controllers)
    start_surge_n: float = 0.05  # milling_start = "slow": surge force of the start's loiter
    carry_range: bool = True  # doppler/fused range rate: carry the own range by the Doppler
    doppler_bias: bool = True  # fused: estimate and remove a Doppler bias online (range_rate.py)
    doppler_gate_mps: float = 1.0  # doppler/fused: a Doppler speed beyond this is an outlier
    rate_floor_mps: float = 0.01  # fused range rate: noise floor of every pair (range_rate.py)
    max_theta_std_deg: float = 15.0  # doppler/fused: largest bearing std error of a fit
    doppler_window: int = 10  # doppler/fused: HEB FIFO length (pairs come every broadcast)
    max_correction_deg: float = 90.0  # clip of D k (r - R_d) in Eqs. 1 and 11
    inside: str = "random-turns"  # in-boundary behaviour of fencing (calibrated, see docs)
    inside_period_s: float = 10.0  # random-turns: time between new headings (calibrated)
    tick_s: float = 1.0  # RVB milling heading loop period (Alg. 2)
    depth_m: float = 1.0
    failsafe_timeout_s: float = 30.0  # no own range this long (the floor) -> failsafe (0: off)
    failsafe_cycles: float = 4.0  # ... or this many learned TDMA cycles if longer (0: fixed)
    failsafe_heard_cycles: float = 16.0  # ... cycles while the Floater's broadcasts are heard
    failsafe_action: str = "surface"  # surface (thrust off, depth 0) | stop (thrust off)
    abort_radius_m: float = 0.0  # own range beyond this -> failsafe, surfaced, latched (0: off)


@dataclass(frozen=True)
class VehicleConfig:
    mass_kg: float = 8.0  # dry 4 kg (Table 4) + added mass; see docs/paper-reproduction.md
    heading_rate_deg_s: float = 20.0  # constant slew rate of Eq. 12 (calibrated)
    dt_s: float = 0.1  # plant integration step
    current_x_mps: float = 0.0
    current_y_mps: float = 0.0
    state_rate_hz: float = 5.0  # vehicle-link telemetry rate (heading, depth)
    # Simulated link: a steady sample is repeated only this often (0: every sample; see
    # VehicleSimService). At most 1 s, the agent's heading-history hold.
    state_heartbeat_s: float = 0.8
    wave_velocity_mps: float = 0.0  # amplitude of the wave orbital velocity (agent/plant.py)
    wave_period_s: float = 4.0
    wave_direction_deg: float = 0.0  # where the waves travel to (compass)


@dataclass(frozen=True)
class InitialConfig:
    layout: str = "random"  # random: uniform in a disc around the Floater, random headings
    radius_m: float = 10.0
    positions: tuple[tuple[float, float, float], ...] = ()  # explicit: (x, y, heading_deg) each


@dataclass(frozen=True)
class SchedulerSection:
    guard_s: float | None = None  # None: the channel profile's guard
    miss_limit: int = 3
    probe_every: int = 5
    probe_unheard_every: int = 2  # ... an inactive agent never heard (floater/scheduler.py)
    speed_bound_mps: float = 1.0
    rate_across_gaps: bool = False
    range_delay: str = "protocol"  # "protocol" (Fig. 9) or "paper-sim" (N s, section 2.4)
    poll_every: int = 0  # a status poll slot every this many cycles (0: none), as on Micro-Modems


@dataclass(frozen=True)
class FloaterConfig:
    """The Floater's motion (beyond the paper's still beacon). It starts at (0, 0) at t = 0."""

    velocity_mps: tuple[float, float] = (0.0, 0.0)  # constant (north, east) velocity
    waypoints: tuple[tuple[float, float, float], ...] = ()  # [t_s, x_m, y_m], straight legs
    drift: bool = False  # also drift with the current (vehicle.current_x/y_mps)


@dataclass(frozen=True)
class SecurityConfig:
    """Authenticated acoustic broadcasts (common/auth.py, docs/reliability.md)."""

    auth: str = "off"  # off | commands (broadcasts that carry a command) | all
    key_hex: str = ""  # the fleet key, at least 16 bytes in hex
    key_file: str = ""  # or a file holding it, readable by its owner only (read by load())


@dataclass(frozen=True)
class OutputConfig:
    trajectory_dt_s: float = 0.5
    figure: bool = True


@dataclass(frozen=True)
class ScenarioConfig:
    name: str = "paper-heb-fencing"
    fleet: str = "sim"
    agents: int = 3
    behaviour: str = "heb-fencing"
    shape: str = "circle:30"
    duration_s: float = 1000.0
    seed: int = 1
    profile: str = "paper"
    range_rate: str = "differenced"
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    initial: InitialConfig = field(default_factory=InitialConfig)
    scheduler: SchedulerSection = field(default_factory=SchedulerSection)
    floater: FloaterConfig = field(default_factory=FloaterConfig)
    channel: dict[str, Any] = field(default_factory=dict)  # overrides of the profile's fields
    output: OutputConfig = field(default_factory=OutputConfig)
    security: SecurityConfig = field(default_factory=SecurityConfig)
    faults: tuple[Any, ...] = ()  # [[faults]] tables (acoustic_channel_emulator/faults.py)

    def to_dict(self) -> dict[str, Any]:
        """Every field, secrets included: only for 0600 files (common/files.write_private)."""
        return dataclasses.asdict(self)

    def redacted_dict(self) -> dict[str, Any]:
        """:meth:`to_dict` with the fleet key replaced by ``"<redacted>"``: for result files."""
        d = self.to_dict()
        if d["security"]["key_hex"]:
            d["security"]["key_hex"] = REDACTED
        return d


_SECTIONS: dict[str, type] = {
    "controller": ControllerConfig,
    "vehicle": VehicleConfig,
    "initial": InitialConfig,
    "scheduler": SchedulerSection,
    "floater": FloaterConfig,
    "output": OutputConfig,
    "security": SecurityConfig,
}


def _num(name: str, v: Any, *, lo: float | None = None, hi: float | None = None,
         lo_open: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
        raise ConfigError(name, v, "a finite number is required")
    fv = float(v)
    if lo is not None and (fv < lo or (lo_open and fv == lo)):
        raise ConfigError(name, v, f"must be {'>' if lo_open else '>='} {lo:g}")
    if hi is not None and fv > hi:
        raise ConfigError(name, v, f"must be <= {hi:g}")
    return fv


def _int(name: str, v: Any, *, lo: int | None = None, hi: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ConfigError(name, v, "an integer is required")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ConfigError(name, v, f"allowed range {lo}..{hi}")
    return v


def _choice(name: str, v: Any, allowed: tuple[str, ...]) -> str:
    if v not in allowed:
        raise ConfigError(name, v, f"allowed: {', '.join(allowed)}")
    return str(v)


def _kind(hint: Any) -> tuple[Any, bool]:
    """(the scalar type a field takes, or None for lists/tables/Any; whether None is allowed)."""
    optional = False
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        opts = [h for h in typing.get_args(hint) if h is not type(None)]
        optional = len(opts) < len(typing.get_args(hint))
        hint = opts[0] if len(opts) == 1 else Any
    if hint in (bool, int, float, str):
        return hint, optional
    return (tuple if typing.get_origin(hint) is tuple else None), optional


@functools.cache
def _kinds(cls: type) -> dict[str, tuple[Any, bool]]:
    return {k: _kind(h) for k, h in typing.get_type_hints(cls).items()}


def _check_type(name: str, v: Any, kind: tuple[Any, bool]) -> None:
    """Strict scalar types: a bool is not a number, a string is not a bool, numbers are finite.

    Lists, tables and ``Any`` are checked where they are used (``validate``)."""
    t, optional = kind
    if v is None and optional:
        return
    if t is bool:
        if not isinstance(v, bool):
            raise ConfigError(name, v, "true or false is required")
    elif t is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(name, v, "an integer is required")
    elif t is float:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ConfigError(name, v, "a finite number is required")
    elif t is str:
        if not isinstance(v, str):
            raise ConfigError(name, v, "a string is required")
    elif t is tuple and not isinstance(v, list | tuple):
        raise ConfigError(name, v, "a list is required")


def _build(cls: type, section: str, data: Any) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(section, data, "must be a table")
    kinds = _kinds(cls)
    for k, v in data.items():
        shown = "<hidden>" if section == "security" and k != "auth" else v  # maybe a key
        if k not in kinds:
            raise ConfigError(f"{section}.{k}", shown, f"unknown field; allowed: {sorted(kinds)}")
        _check_type(f"{section}.{k}", v, kinds[k])  # a key is a string: it passes
    return cls(**data)


def validate(cfg: ScenarioConfig) -> ScenarioConfig:
    """Check every value; returns a normalised config or raises :class:`ConfigError`."""
    import numpy as np

    from acoustic_channel_emulator.channel import ChannelConfigError, get_profile
    from common.shapes import ShapeError, parse_shape

    _check_types(cfg)
    if len(cfg.name) > MAX_NAME_CHARS or not cfg.name.isprintable():
        raise ConfigError("name", cfg.name, f"printable text of at most {MAX_NAME_CHARS} "
                          "characters")
    _int("agents", cfg.agents, lo=1, hi=127)
    _choice("behaviour", cfg.behaviour, BEHAVIOURS)
    _num("duration_s", cfg.duration_s, lo=0.0, lo_open=True, hi=MAX_DURATION_S)
    _int("seed", cfg.seed, lo=0, hi=2**63 - 1)
    _choice("range_rate", cfg.range_rate, RANGE_RATE_SOURCES)
    from common.keys import KeyError_, check_fleet

    try:
        check_fleet(cfg.fleet)
    except KeyError_ as e:
        raise ConfigError("fleet", cfg.fleet, str(e)) from e
    try:
        shape = parse_shape(cfg.shape)
    except ShapeError as e:
        raise ConfigError("shape", cfg.shape, str(e)) from e
    r_d = shape.r_d_array(np.linspace(0.0, 2 * math.pi, 721))
    if not (np.all(np.isfinite(r_d)) and r_d.min() >= MIN_RANGE_M and r_d.max() <= MAX_RANGE_M):
        raise ConfigError("shape", cfg.shape, f"the boundary must stay within {MIN_RANGE_M:g}.."
                          f"{MAX_RANGE_M:g} m of the Floater")
    if cfg.behaviour.startswith("rvb") and shape.name != "circle":
        raise ConfigError("shape", cfg.shape, f"{cfg.behaviour} supports only circle:R (RVB is "
                          "range-only, section 2.2)")
    for k, v in cfg.channel.items():  # the profile checks each field's own rule; this, typos
        if isinstance(v, int | float) and not isinstance(v, bool) and abs(v) > MAX_CHANNEL_VALUE:
            raise ConfigError(f"channel.{k}", v, f"at most {MAX_CHANNEL_VALUE:g} in magnitude")
    if "name" in cfg.channel:  # the preset is `profile`; get_profile takes the name itself
        raise ConfigError("channel.name", cfg.channel["name"], "not a channel field: choose the "
                          "preset with profile = \"paper\" | \"pool\" | \"field\"")
    try:
        profile = get_profile(cfg.profile, **cfg.channel)
    except ChannelConfigError as e:
        raise ConfigError("profile/channel", {"profile": cfg.profile, **cfg.channel}, str(e)) from e
    if cfg.range_rate != "differenced":
        if not cfg.behaviour.startswith("heb"):
            raise ConfigError("range_rate", cfg.range_rate, f"{cfg.behaviour} uses ranges only "
                              "(RVB, section 2.2); doppler and fused apply to heb-fencing and "
                              "heb-milling")
        if not profile.doppler:
            raise ConfigError("range_rate", cfg.range_rate, f"needs Doppler, and channel profile "
                              f"{cfg.profile!r} has doppler off: use --profile pool|field, or "
                              "--set channel.doppler=true (docs/beyond-the-paper.md)")
    c = cfg.controller
    _num("controller.surge_n", c.surge_n, lo=0.0, hi=20.0)
    if c.direction not in (1, -1):
        raise ConfigError("controller.direction", c.direction, "allowed: 1 (clockwise), -1")
    _num("controller.k_deg_per_m", c.k_deg_per_m, lo=0.0, hi=1000.0)
    _num("controller.k_rate_deg_s", c.k_rate_deg_s, lo=0.0, hi=90.0)
    _num("controller.dpsi_deg", c.dpsi_deg, lo=0.0, hi=180.0, lo_open=True)
    _choice("controller.rvb_fencing", c.rvb_fencing, RVB_FENCING_RULES)
    _int("controller.escalate_after", c.escalate_after, lo=1, hi=100)
    _int("controller.window", c.window, lo=1, hi=100)
    _int("controller.doppler_window", c.doppler_window, lo=1, hi=100)
    _choice("controller.estimator_fallback", c.estimator_fallback, ESTIMATOR_FALLBACKS)
    if not isinstance(c.predict, bool):
        raise ConfigError("controller.predict", c.predict, "true or false")
    if not isinstance(c.track, bool):
        raise ConfigError("controller.track", c.track, "true or false")
    _choice("controller.milling_start", c.milling_start, ("slow", "loiter", "fit"))
    _num("controller.start_surge_n", c.start_surge_n, lo=0.0, lo_open=True, hi=20.0)
    if not isinstance(c.fence_guard, bool):
        raise ConfigError("controller.fence_guard", c.fence_guard, "true or false")
    if not isinstance(c.carry_range, bool):
        raise ConfigError("controller.carry_range", c.carry_range, "true or false")
    if not isinstance(c.doppler_bias, bool):
        raise ConfigError("controller.doppler_bias", c.doppler_bias, "true or false")
    _num("controller.doppler_gate_mps", c.doppler_gate_mps, lo=0.0, lo_open=True, hi=10.0)
    _num("controller.rate_floor_mps", c.rate_floor_mps, lo=0.0, hi=10.0)
    _num("controller.max_theta_std_deg", c.max_theta_std_deg, lo=0.0, lo_open=True, hi=90.0)
    if c.rate_floor_mps == 0 and profile.doppler_noise_std_mps == 0 and (
            profile.doppler_resolution_mps == 0 and cfg.range_rate != "differenced"):
        raise ConfigError("controller.rate_floor_mps", c.rate_floor_mps, "must be > 0 when the "
                          "profile's Doppler has neither noise nor resolution (infinite weight)")
    _num("controller.max_correction_deg", c.max_correction_deg, lo=0.0, hi=180.0, lo_open=True)
    _choice("controller.inside", c.inside, INSIDE_BEHAVIOURS)
    _num("controller.inside_period_s", c.inside_period_s, lo=0.1, hi=3600.0)
    _num("controller.tick_s", c.tick_s, lo=0.01, hi=60.0)
    _num("controller.depth_m", c.depth_m, lo=0.0, hi=100.0)
    _num("controller.failsafe_timeout_s", c.failsafe_timeout_s, lo=0.0, hi=3600.0)
    _num("controller.failsafe_cycles", c.failsafe_cycles, lo=0.0, hi=100.0)
    _num("controller.failsafe_heard_cycles", c.failsafe_heard_cycles, lo=0.0, hi=1000.0)
    _choice("controller.failsafe_action", c.failsafe_action, FAILSAFE_ACTIONS)
    _num("controller.abort_radius_m", c.abort_radius_m, lo=0.0, hi=100000.0)
    v = cfg.vehicle
    _num("vehicle.mass_kg", v.mass_kg, lo=0.1, hi=1000.0)
    _num("vehicle.heading_rate_deg_s", v.heading_rate_deg_s, lo=0.0, lo_open=True, hi=360.0)
    _num("vehicle.dt_s", v.dt_s, lo=0.001, hi=1.0)  # smaller: a run that never ends
    _num("vehicle.current_x_mps", v.current_x_mps, lo=-5.0, hi=5.0)
    _num("vehicle.current_y_mps", v.current_y_mps, lo=-5.0, hi=5.0)
    _num("vehicle.state_rate_hz", v.state_rate_hz, lo=0.01, hi=100.0)
    _num("vehicle.state_heartbeat_s", v.state_heartbeat_s, lo=0.0, hi=1.0)
    _num("vehicle.wave_velocity_mps", v.wave_velocity_mps, lo=0.0, hi=5.0)
    _num("vehicle.wave_period_s", v.wave_period_s, lo=0.1, hi=60.0)
    _num("vehicle.wave_direction_deg", v.wave_direction_deg, lo=-360.0, hi=360.0)
    i = cfg.initial
    _choice("initial.layout", i.layout, LAYOUTS)
    _num("initial.radius_m", i.radius_m, lo=0.0, hi=MAX_RANGE_M)
    positions: list[tuple[float, float, float]] = []
    for n, p in enumerate(i.positions):
        if not isinstance(p, list | tuple) or len(p) != 3:
            raise ConfigError(f"initial.positions[{n}]", p, "each entry is [x_m, y_m, heading_deg]")
        positions.append(tuple(_num(f"initial.positions[{n}]", q, lo=-MAX_RANGE_M,
                                         hi=MAX_RANGE_M) for q in p))  # type: ignore[arg-type]
    if i.layout == "explicit" and len(positions) < cfg.agents:
        raise ConfigError("initial.positions", list(i.positions),
                          f"layout 'explicit' needs one [x, y, heading_deg] per agent "
                          f"({cfg.agents})")
    s = cfg.scheduler
    if s.guard_s is not None:
        _num("scheduler.guard_s", s.guard_s, lo=0.0, hi=10.0)
    _int("scheduler.miss_limit", s.miss_limit, lo=1, hi=100)
    _int("scheduler.probe_every", s.probe_every, lo=1, hi=1000)
    _int("scheduler.probe_unheard_every", s.probe_unheard_every, lo=1, hi=1000)
    _int("scheduler.poll_every", s.poll_every, lo=0, hi=1000)
    _num("scheduler.speed_bound_mps", s.speed_bound_mps, lo=0.0, hi=20.0)
    _choice("scheduler.range_delay", s.range_delay, RANGE_DELAYS)
    if not isinstance(s.rate_across_gaps, bool):
        raise ConfigError("scheduler.rate_across_gaps", s.rate_across_gaps, "true or false")
    _num("output.trajectory_dt_s", cfg.output.trajectory_dt_s, lo=0.01, hi=0.5)
    from common.auth import MODES, parse_key

    _choice("security.auth", cfg.security.auth, MODES)
    if cfg.security.key_hex == REDACTED:
        raise ConfigError("security.key_hex", REDACTED, "this scenario was written with the key "
                          "redacted: give the fleet key (--set security.key_hex=HEX)")
    if cfg.security.auth != "off":
        try:
            parse_key(cfg.security.key_hex)
        except (ValueError, TypeError) as e:
            raise ConfigError("security.key_hex", "<hidden>", f"a fleet key of at least 16 "
                              f"bytes in hex is required ({e})") from None
    from acoustic_channel_emulator.faults import FaultError, parse_faults

    try:
        faults = tuple(dataclasses.asdict(f) for f in parse_faults(cfg.faults))
    except FaultError as e:
        raise ConfigError(e.field, e.value, e.allowed) from e
    return dataclasses.replace(
        cfg, shape=shape.spec(), faults=faults,
        initial=dataclasses.replace(i, positions=tuple(positions)), floater=_floater(cfg.floater),
    )


def _check_types(cfg: ScenarioConfig) -> None:
    for name, kind in _kinds(ScenarioConfig).items():
        v = getattr(cfg, name)
        if name in _SECTIONS:
            if not isinstance(v, _SECTIONS[name]):
                raise ConfigError(name, v, "must be a table")
            for g, gkind in _kinds(_SECTIONS[name]).items():
                _check_type(f"{name}.{g}", getattr(v, g), gkind)
        elif name == "channel":
            if not isinstance(v, dict):
                raise ConfigError("channel", v, "must be a table of profile overrides")
        elif name == "faults":
            if not isinstance(v, list | tuple):
                raise ConfigError("faults", v, "a list of [[faults]] tables is required")
        else:
            _check_type(name, v, kind)


FLOATER_MAX_SPEED_MPS = 5.0


def _floater(f: FloaterConfig) -> FloaterConfig:
    """Validate and normalise ``[floater]`` (tuples of floats)."""
    if not isinstance(f.drift, bool):
        raise ConfigError("floater.drift", f.drift, "true or false")
    v = f.velocity_mps
    if not isinstance(v, list | tuple) or len(v) != 2:
        raise ConfigError("floater.velocity_mps", v, "[v_north, v_east] in m/s")
    vel = (_num("floater.velocity_mps", v[0], lo=-FLOATER_MAX_SPEED_MPS,
                hi=FLOATER_MAX_SPEED_MPS),
           _num("floater.velocity_mps", v[1], lo=-FLOATER_MAX_SPEED_MPS,
                hi=FLOATER_MAX_SPEED_MPS))
    if not isinstance(f.waypoints, list | tuple):
        raise ConfigError("floater.waypoints", f.waypoints, "a list of [t_s, x_m, y_m]")
    wps: list[tuple[float, float, float]] = []
    prev = (0.0, 0.0, 0.0)  # the Floater starts at (0, 0) at t = 0
    for n, w in enumerate(f.waypoints):
        name = f"floater.waypoints[{n}]"
        if not isinstance(w, list | tuple) or len(w) != 3:
            raise ConfigError(name, w, "each waypoint is [t_s, x_m, y_m]")
        t, x, y = (_num(name, q, lo=-MAX_DURATION_S, hi=MAX_DURATION_S) for q in w)
        if t <= prev[0]:
            raise ConfigError(name, list(w), f"times must increase, after {prev[0]:g} s "
                              "(the Floater starts at (0, 0) at t = 0)")
        speed = math.hypot(x - prev[1], y - prev[2]) / (t - prev[0])
        if speed > FLOATER_MAX_SPEED_MPS:
            raise ConfigError(name, list(w), f"needs {speed:.3g} m/s from the previous point; "
                              f"at most {FLOATER_MAX_SPEED_MPS:g} m/s")
        wps.append((t, x, y))
        prev = (t, x, y)
    if wps and f.drift:
        raise ConfigError("floater.drift", f.drift, "drift moves a Floater with a velocity, not "
                          "one that follows waypoints")
    if wps and vel != (0.0, 0.0):
        raise ConfigError("floater.velocity_mps", list(v), "give velocity_mps or waypoints, "
                          "not both")
    return FloaterConfig(velocity_mps=vel, waypoints=tuple(wps), drift=f.drift)


_TOP = {f.name for f in dataclasses.fields(ScenarioConfig)}


def from_dict(data: dict[str, Any]) -> ScenarioConfig:
    """Build and validate a config from a mapping shaped like the TOML file."""
    if not isinstance(data, dict):
        raise ConfigError("SCENARIO", data, "must be a table of scenario fields")
    data = dict(data)
    kwargs: dict[str, Any] = {}
    scen = data.pop("scenario", {})
    if not isinstance(scen, dict):
        raise ConfigError("scenario", scen, "must be a table")
    for k, v in list(scen.items()) + list(data.items()):
        if k not in _TOP:
            raise ConfigError(k, v, f"unknown field; allowed: {sorted(_TOP)}")
        if k in _SECTIONS:
            kwargs[k] = _build(_SECTIONS[k], k, v)
        elif k == "channel":
            if not isinstance(v, dict):
                raise ConfigError("channel", v, "must be a table of profile overrides")
            kwargs[k] = dict(v)
        else:
            kwargs[k] = v
    try:
        cfg = ScenarioConfig(**kwargs)
    except TypeError as e:
        raise ConfigError("scenario", kwargs, str(e)) from e
    return validate(cfg)


def _read(p: Path) -> dict[str, Any]:
    """The mapping in a scenario file (TOML, or JSON for a resolved scenario)."""
    import json

    kind = "JSON" if p.suffix == ".json" else "TOML"
    try:
        if p.is_dir():
            raise ConfigError("SCENARIO", str(p), "is a folder: a scenario file is required")
        with p.open("rb") as f:
            raw = f.read(MAX_SCENARIO_BYTES + 1)
        if len(raw) > MAX_SCENARIO_BYTES:
            raise ConfigError("SCENARIO", str(p), f"larger than {MAX_SCENARIO_BYTES} bytes: "
                              "not a scenario file")
        text = raw.decode("utf-8")
        # A resolved scenario, as the launcher hands it to processes, is JSON.
        if kind == "JSON":
            data = json.loads(text)
        else:
            import tomllib  # only where a TOML file is read (not on every run's start)

            data = tomllib.loads(text)
    except ConfigError:
        raise
    except FileNotFoundError:
        raise ConfigError("SCENARIO", str(p), "file not found") from None
    except OSError as e:
        raise ConfigError("SCENARIO", str(p), f"cannot read the file ({e.strerror})") from None
    except UnicodeDecodeError as e:
        raise ConfigError("SCENARIO", str(p), f"not UTF-8 text (byte {raw[e.start]:#04x} at "
                          f"offset {e.start})") from None
    except RecursionError:
        raise ConfigError("SCENARIO", str(p), f"not valid {kind} (nested too deeply)") from None
    except ValueError as e:  # tomllib.TOMLDecodeError, json.JSONDecodeError
        raise ConfigError("SCENARIO", str(p), f"not valid {kind} ({e})") from None
    if not isinstance(data, dict):
        raise ConfigError("SCENARIO", str(p), f"{kind} must hold a table of scenario fields")
    return data


def load(path: str | Path | None, overrides: dict[str, Any] | None = None) -> ScenarioConfig:
    """Read a scenario TOML (None: the defaults) and apply ``overrides`` (dotted names allowed)."""
    data: dict[str, Any] = {} if path is None else _read(Path(path))
    flat = data.pop("scenario", {})
    if not isinstance(flat, dict):
        raise ConfigError("scenario", flat, "must be a table")
    merged: dict[str, Any] = {**data, **flat}
    key_file_base = Path(path).parent if path is not None else Path(".")
    for k, v in (overrides or {}).items():
        if "." in k:
            sec, name = k.split(".", 1)
            if sec not in _SECTIONS and sec != "channel":
                raise ConfigError(k, v, f"{sec!r} is not a table; tables: "
                                  f"{', '.join([*_SECTIONS, 'channel'])}")
            base = merged.get(sec, {})
            if not isinstance(base, dict):
                raise ConfigError(sec, base, "must be a table")
            merged[sec] = {**base, name: v}
            if k == "security.key_file":
                key_file_base = Path(".")  # a command-line path is the shell's
        else:
            merged[k] = v
    security = merged.get("security")
    if isinstance(security, dict) and security.get("key_file"):
        merged["security"] = {**security, **_read_key_file(security, key_file_base)}
    return from_dict(merged)


def _read_key_file(sec: dict[str, Any], base: Path) -> dict[str, str]:
    """``security.key_file``: the fleet key from a file only its owner may read (like ssh's
    private keys), so that the scenario itself holds no secret. A relative path is relative to
    the scenario file."""
    f = sec["key_file"]
    if not isinstance(f, str):
        raise ConfigError("security.key_file", f, "a path is required")
    p = Path(f) if Path(f).is_absolute() else base / f
    try:
        mode = p.stat().st_mode
        if not stat.S_ISREG(mode):
            raise ConfigError("security.key_file", f, "a regular file is required")
        if mode & 0o077:
            raise ConfigError("security.key_file", f, f"readable by others (mode "
                              f"{mode & 0o777:o}): chmod 600 {p}")
        with p.open("rb") as fh:
            text = fh.read(4096).decode("ascii").strip()
    except OSError as e:
        raise ConfigError("security.key_file", f, f"cannot read it ({e.strerror})") from None
    except UnicodeDecodeError:
        raise ConfigError("security.key_file", f, "the key in hex is required") from None
    given = sec.get("key_hex")
    if given and given not in (REDACTED, text):  # a resolved scenario carries both, equal
        raise ConfigError("security.key_file", f, "give key_hex or key_file, not both")
    return {"key_hex": text, "key_file": str(p.resolve())}


def cli_value(text: str) -> Any:
    """A value as ``--set`` reads it: numbers, booleans, list literals, else the string."""
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text
