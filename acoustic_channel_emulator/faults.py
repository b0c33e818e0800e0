"""Fault injection for the acoustic channel emulator: pure, explicit time, no I/O.

A :class:`FaultPlan` is a list of :class:`Fault` windows ``[start_s, end_s)`` that the
:class:`~acoustic_channel_emulator.channel.Medium` consults at every reception, and the emulator
service when it publishes. Scenarios script them (``[[faults]]`` tables, see
``docs/reliability.md``); at run time :meth:`FaultPlan.add` appends one (the emulator also takes
them on ``hsurf/<fleet>/sim/fault``).

Kinds
-----
``loss``       extra loss with probability ``p`` on receptions at (or sent from) ``nodes``
               (empty: every node), combined with the channel's own: ``1 - (1 - p0)(1 - p)``.
``blackout``   every reception lost (``loss`` with ``p = 1``).
``mute``       the modems of ``nodes`` neither hear nor are heard: a modem that stops answering.
``outlier``    each range measured to one of ``nodes`` is off by ``offset_m`` with probability
               ``p`` (a multipath or a bad detection).
``clock_jump`` every time stamp the modems of ``nodes`` report is shifted by ``jump_s``.

The outliers draw from their own generator (seeded by ``seed``), so a plan never changes the
channel's own random sequence: with no fault active a run is identical to one without a plan.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

FAULT_KINDS = ("loss", "blackout", "mute", "outlier", "clock_jump")
_FIELDS = ("kind", "start_s", "end_s", "nodes", "p", "offset_m", "jump_s")


class FaultError(ValueError):
    """A fault that is not allowed: names the field, the value and what is allowed."""

    def __init__(self, field_name: str, value: Any, allowed: str) -> None:
        self.field = field_name
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field_name} = {value!r} is invalid: {allowed}")


@dataclass(frozen=True)
class Fault:
    kind: str
    start_s: float = 0.0
    end_s: float = math.inf
    nodes: tuple[str, ...] = ()  # empty: every node
    p: float = 1.0  # loss probability (loss) or outlier probability (outlier)
    offset_m: float = 0.0  # outlier
    jump_s: float = 0.0  # clock_jump

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.end_s

    def hits(self, node: str) -> bool:
        return not self.nodes or node in self.nodes


def _number(name: str, v: Any, lo: float | None = None, hi: float | None = None,
            inf_ok: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or math.isnan(v) or (
            math.isinf(v) and not inf_ok):
        raise FaultError(name, v, "a finite number is required")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise FaultError(name, v, f"allowed range {lo:g}..{hi:g}" if hi is not None
                         else f"must be >= {lo:g}")
    return float(v)


def parse_fault(d: Mapping[str, Any] | Fault, where: str = "faults[0]") -> Fault:
    """A validated :class:`Fault` from a scenario table; raises :class:`FaultError`."""
    if isinstance(d, Fault):
        d = {k: getattr(d, k) for k in _FIELDS}
    if not isinstance(d, Mapping):
        raise FaultError(where, d, "a table with kind, start_s, end_s, ...")
    for k in d:
        if k not in _FIELDS:
            raise FaultError(f"{where}.{k}", d[k], f"unknown field; allowed: {list(_FIELDS)}")
    kind = d.get("kind")
    if kind not in FAULT_KINDS:
        raise FaultError(f"{where}.kind", kind, f"allowed: {', '.join(FAULT_KINDS)}")
    start = _number(f"{where}.start_s", d.get("start_s", 0.0), lo=0.0)
    end = _number(f"{where}.end_s", d.get("end_s", math.inf), lo=0.0, inf_ok=True)
    if end <= start:
        raise FaultError(f"{where}.end_s", end, f"must be > start_s = {start:g}")
    nodes = d.get("nodes", ())
    if isinstance(nodes, str) or not isinstance(nodes, list | tuple) or not all(
            isinstance(n, str) and n for n in nodes):
        raise FaultError(f"{where}.nodes", nodes, "a list of node names, e.g. [\"agent1\"]")
    p = _number(f"{where}.p", d.get("p", 1.0), lo=0.0, hi=1.0)
    if kind == "blackout":
        p = 1.0
    offset = _number(f"{where}.offset_m", d.get("offset_m", 0.0), lo=-10000.0, hi=10000.0)
    jump = _number(f"{where}.jump_s", d.get("jump_s", 0.0), lo=-1e6, hi=1e6)
    return Fault(kind=kind, start_s=start, end_s=end, nodes=tuple(nodes), p=p, offset_m=offset,
                 jump_s=jump)


def parse_faults(items: Iterable[Any]) -> tuple[Fault, ...]:
    if isinstance(items, Mapping | str) or not isinstance(items, Iterable):
        raise FaultError("faults", items, "a list of [[faults]] tables")
    return tuple(parse_fault(d, f"faults[{i}]") for i, d in enumerate(items))


@dataclass
class FaultPlan:
    faults: list[Fault] = field(default_factory=list)
    seed: int = 0
    counters: dict[str, int] = field(default_factory=lambda: dict.fromkeys(
        ("fault_lost", "fault_muted", "fault_outliers"), 0))

    def __post_init__(self) -> None:
        self.faults = [parse_fault(f) for f in self.faults]
        self._rng = np.random.default_rng([self.seed, 77])

    def add(self, fault: Fault | Mapping[str, Any]) -> Fault:
        f = parse_fault(fault, "fault")
        self.faults.append(f)
        return f

    def _active(self, t: float, kinds: tuple[str, ...]) -> Iterable[Fault]:
        return (f for f in self.faults if f.kind in kinds and f.active(t))

    def muted(self, t: float, node: str) -> bool:
        return any(f.hits(node) for f in self._active(t, ("mute",)))

    def loss_probability(self, t: float, src: str, dst: str, p0: float) -> float:
        """The loss probability of a reception at ``dst`` of a packet from ``src``."""
        keep = 1.0 - p0
        for f in self._active(t, ("loss", "blackout")):
            if f.hits(dst) or f.hits(src):
                keep *= 1.0 - f.p
        return 1.0 - keep

    def range_offset(self, t: float, peer: str) -> float:
        off = 0.0
        for f in self._active(t, ("outlier",)):
            if f.hits(peer) and float(self._rng.random()) < f.p:
                off += f.offset_m
                self.counters["fault_outliers"] += 1
        return off

    def clock_offset(self, t: float, node: str) -> float:
        return sum(f.jump_s for f in self._active(t, ("clock_jump",)) if f.hits(node))


__all__ = ["FAULT_KINDS", "Fault", "FaultError", "FaultPlan", "parse_fault", "parse_faults"]
