"""Operator commands at the Floater, pure: validation with a reason, and per-agent state.

An operator's :class:`~common.messages.OperatorCommand` is **accepted** (turned into an
:class:`~common.acoustic.Command` that rides in the next broadcasts) or **refused** with a reason
that names the field, the value and what is allowed. A refused request changes nothing: it is
never queued. Refusals:

* out-of-range or malformed values (every limit is in :class:`CommandLimits`), an unknown op or
  argument;
* an unknown agent (the target is neither 0, all agents, nor an agent this Floater serves);
* not permitted in the current mission: the range-only RVB behaviours need a circle, so an RVB
  behaviour on a non-circular boundary, or a non-circular boundary for agents running RVB, is
  refused (the agents would refuse it themselves and never confirm).

Who may command at all is not decided here: the Zenoh router's access control drops a ``viewer``
role's puts on ``operator/command`` before they reach the Floater (``docs/operators.md``).

:class:`CommandTracker` follows each accepted command at each target agent: ``queued`` until a
broadcast carries it, ``sent`` after that, ``applied`` once the agent's ping reply reports its
``cmd_seq``; ``unconfirmed`` when the scheduler's broadcast repeats ran out first (a later reply
can still confirm it).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from common import acoustic
from common.keys import agent_node
from common.shapes import ShapeError, parse_shape

# Arguments each op takes (anything else is refused).
OP_ARGS: dict[str, tuple[str, ...]] = {
    "start": (),
    "stop": (),
    "abort": (),
    "set_behaviour": ("behaviour", "direction", "k_deg_per_m", "k_rate_deg_s", "dpsi_deg"),
    "set_shape": ("shape", "a_m", "b_m"),
}


class Refused(ValueError):
    """An operator request the Floater will not queue; the message is the reason."""


@dataclass(frozen=True, slots=True)
class CommandLimits:
    """What an operator may ask for; every bound inclusive."""

    k_deg_per_m: tuple[float, float] = (0.5, 90.0)  # milling gain
    k_rate_deg_s: tuple[float, float] = (0.0, 30.0)  # RVB milling periodic rate
    dpsi_deg: tuple[float, float] = (1.0, 90.0)  # RVB fencing rotation step
    size_m: tuple[float, float] = (2.0, 1000.0)  # radius, side, star tip, ellipse semi-axes
    star_inner_m: tuple[float, float] = (1.0, 1000.0)  # star concave point (and < the tip)


@dataclass(frozen=True)
class MissionView:
    """The Floater's idea of what the swarm does (from the scenario, then accepted commands)."""

    behaviour: str = "heb-fencing"
    shape: str = "circle:30"
    direction: int = 1
    k_deg_per_m: float = 20.0
    k_rate_deg_s: float = 0.0
    dpsi_deg: float = 20.0
    state: str = "running"
    agents: dict[int, dict[str, str]] = field(default_factory=dict)  # per-agent differences

    def behaviour_of(self, agent_id: int) -> str:
        return self.agents.get(agent_id, {}).get("behaviour", self.behaviour)

    def shape_of(self, agent_id: int) -> str:
        return self.agents.get(agent_id, {}).get("shape", self.shape)


def _number(args: dict[str, Any], name: str, default: float, bounds: tuple[float, float],
            unit: str) -> float:
    v = args.get(name, default)
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise Refused(f"{name} = {v!r} is not a number")
    v = float(v)
    lo, hi = bounds
    if not math.isfinite(v) or not lo <= v <= hi:
        raise Refused(f"{name} = {v:g} {unit} is out of range: allowed {lo:g}..{hi:g} {unit}")
    return v


def shape_spec(shape: str, a_m: float, b_m: float) -> str:
    """The :func:`~common.shapes.parse_shape` spec the agents build from a ``set_shape``."""
    if shape in ("circle", "square"):
        return f"{shape}:{a_m:g}"
    return f"{shape}:{a_m:g},{b_m:g}"


def validate(req_op: str, target: Any, args: Any, agents: tuple[int, ...], mission: MissionView,
             limits: CommandLimits = CommandLimits(), seq: int = 0) -> acoustic.Command:
    """The acoustic command for a request, or :class:`Refused` with the reason."""
    if req_op not in acoustic.COMMAND_OPS:
        raise Refused(f"op {req_op!r} unknown: allowed {', '.join(acoustic.COMMAND_OPS)}")
    if isinstance(target, bool) or not isinstance(target, int):
        raise Refused(f"target = {target!r} is not an agent number (0: all agents)")
    if target != 0 and target not in agents:
        served = ", ".join(agent_node(a) for a in agents)
        raise Refused(f"unknown agent {target}: this Floater serves {served} (0: all)")
    if not isinstance(args, dict):
        raise Refused(f"args = {args!r} is not a map")
    extra = sorted(set(args) - set(OP_ARGS[req_op]))
    if extra:
        allowed = ", ".join(OP_ARGS[req_op]) or "none"
        raise Refused(f"unknown argument(s) {', '.join(map(str, extra))} for {req_op}: "
                      f"allowed {allowed}")
    targets = list(agents) if target == 0 else [target]
    if req_op == "set_behaviour":
        behaviour = args.get("behaviour")
        if behaviour not in acoustic.BEHAVIOURS:
            raise Refused(f"behaviour = {behaviour!r} unknown: allowed "
                          f"{', '.join(acoustic.BEHAVIOURS)}")
        direction = args.get("direction", 1)
        if direction not in (1, -1) or isinstance(direction, bool):
            raise Refused(f"direction = {direction!r} is invalid: allowed 1 (clockwise) or -1")
        k = _number(args, "k_deg_per_m", 20.0, limits.k_deg_per_m, "deg/m")
        k_rate = _number(args, "k_rate_deg_s", 0.0, limits.k_rate_deg_s, "deg/s")
        dpsi = _number(args, "dpsi_deg", 20.0, limits.dpsi_deg, "deg")
        if behaviour.startswith("rvb"):
            for a in targets:
                if not mission.shape_of(a).startswith("circle"):
                    raise Refused(f"not permitted: {behaviour} is range-only and needs a circle; "
                                  f"{agent_node(a)}'s boundary is {mission.shape_of(a)}")
        return acoustic.Command(seq=seq, target=target, op=req_op, behaviour=behaviour,
                                direction=int(direction), k_deg_per_m=k, k_rate_deg_s=k_rate,
                                dpsi_deg=dpsi)
    if req_op == "set_shape":
        shape = args.get("shape")
        if shape not in acoustic.SHAPE_KINDS:
            raise Refused(f"shape = {shape!r} unknown: allowed {', '.join(acoustic.SHAPE_KINDS)}")
        a_m = _number(args, "a_m", math.nan, limits.size_m, "m") if "a_m" in args else None
        if a_m is None:
            raise Refused(f"set_shape {shape} needs a_m (its size in metres)")
        b_m = 0.0
        if shape == "star":
            b_m = _number(args, "b_m", math.nan, limits.star_inner_m, "m")
            if not b_m < a_m:
                raise Refused(f"b_m = {b_m:g} m is out of range: a star's concave point must be "
                              f"inside its tip (b_m < a_m = {a_m:g} m)")
        elif shape == "ellipse":
            b_m = _number(args, "b_m", math.nan, limits.size_m, "m")
        spec = shape_spec(shape, a_m, b_m)
        try:
            parse_shape(spec)
        except ShapeError as e:
            raise Refused(str(e)) from None
        if shape != "circle":
            for a in targets:
                if mission.behaviour_of(a).startswith("rvb"):
                    raise Refused(f"not permitted: {agent_node(a)} runs "
                                  f"{mission.behaviour_of(a)}, which needs a circle")
        return acoustic.Command(seq=seq, target=target, op=req_op, shape=shape, a_m=a_m,
                                b_m=b_m)
    return acoustic.Command(seq=seq, target=target, op=req_op)


def apply_to_mission(mission: MissionView, cmd: acoustic.Command,
                     agents: tuple[int, ...]) -> MissionView:
    """The mission after the agents apply ``cmd`` (what the dashboard draws)."""
    import dataclasses

    per = {a: dict(v) for a, v in mission.agents.items()}
    if cmd.op in ("start", "stop", "abort"):
        state = {"start": "running", "stop": "stopped", "abort": "aborted"}[cmd.op]
        return dataclasses.replace(mission, state=state) if cmd.target == 0 else mission
    if cmd.op == "set_behaviour":
        assert cmd.behaviour is not None
        if cmd.target == 0:
            for v in per.values():
                v.pop("behaviour", None)
            return dataclasses.replace(
                mission, behaviour=cmd.behaviour, direction=cmd.direction,
                k_deg_per_m=cmd.k_deg_per_m, k_rate_deg_s=cmd.k_rate_deg_s,
                dpsi_deg=cmd.dpsi_deg, agents={a: v for a, v in per.items() if v})
        per.setdefault(cmd.target, {})["behaviour"] = cmd.behaviour
        return dataclasses.replace(mission, agents=per)
    assert cmd.shape is not None
    spec = shape_spec(cmd.shape, cmd.a_m, cmd.b_m)
    if cmd.target == 0:
        for v in per.values():
            v.pop("shape", None)
        return dataclasses.replace(mission, shape=spec, agents={a: v for a, v in per.items() if v})
    per.setdefault(cmd.target, {})["shape"] = spec
    return dataclasses.replace(mission, agents=per)


@dataclass
class Tracked:
    request_id: str
    command: acoustic.Command
    states: dict[int, str]  # agent id -> queued | sent | applied | unconfirmed
    dropped_cycle: int | None = None  # the scheduler's cycle when it stopped repeating it
    requeues: int = 0

    def nodes(self) -> dict[str, str]:
        return {agent_node(a): s for a, s in sorted(self.states.items())}


@dataclass
class CommandTracker:
    """Per-agent state of the accepted commands still worth reporting (the last ``keep``)."""

    keep: int = 16
    max_requeues: int = 3
    tracked: list[Tracked] = field(default_factory=list)

    def add(self, request_id: str, command: acoustic.Command, agents: tuple[int, ...]) -> Tracked:
        targets = list(agents) if command.target == 0 else [command.target]
        t = Tracked(request_id, command, dict.fromkeys(targets, "queued"))
        self.tracked.append(t)
        del self.tracked[: max(0, len(self.tracked) - self.keep)]
        return t

    def on_broadcast(self, seq: int) -> list[Tracked]:
        """A broadcast carried command ``seq``: its queued targets are now ``sent``."""
        changed = []
        for t in self.tracked:
            if t.command.seq == seq:
                moved = False
                for a, s in t.states.items():
                    if s == "queued":
                        t.states[a] = "sent"
                        moved = True
                if moved:
                    changed.append(t)
        return changed

    def on_status(self, agent_id: int, cmd_seq: int) -> list[Tracked]:
        """An agent's ping reply says it applied command ``cmd_seq``."""
        changed = []
        for t in self.tracked:
            if t.command.seq == cmd_seq and t.states.get(agent_id) in ("sent", "unconfirmed"):
                t.states[agent_id] = "applied"
                changed.append(t)
        return changed

    def on_dropped(self, pending_seqs: set[int], cycle: int,
                   requeue: Callable[[acoustic.Command], None] | None = None) -> list[Tracked]:
        """Commands no longer pending in the scheduler whose targets are still ``sent`` a full
        TDMA cycle later (each agent has been pinged since): the newest command is queued again
        (``requeue``, at most ``max_requeues`` times; an agent ignores a seq it already applied),
        an older one, or one out of requeues, becomes ``unconfirmed`` at those targets."""
        changed = []
        for t in self.tracked:
            if t.command.seq in pending_seqs:
                continue
            if t.dropped_cycle is None:
                t.dropped_cycle = cycle
            if cycle < t.dropped_cycle + 2:
                continue
            waiting = any(s == "sent" for s in t.states.values())
            if (waiting and requeue is not None and t is self.tracked[-1]
                    and t.requeues < self.max_requeues):
                t.requeues += 1
                t.dropped_cycle = None
                requeue(t.command)
                continue
            moved = False
            for a, s in t.states.items():
                if s == "sent":
                    t.states[a] = "unconfirmed"
                    moved = True
            if moved:
                changed.append(t)
        return changed


def mission_of(cfg: Any) -> MissionView:
    """The mission a scenario (:class:`~common.config.ScenarioConfig`) starts with."""
    c = cfg.controller
    return MissionView(behaviour=cfg.behaviour, shape=cfg.shape, direction=c.direction,
                       k_deg_per_m=c.k_deg_per_m, k_rate_deg_s=c.k_rate_deg_s,
                       dpsi_deg=c.dpsi_deg)
