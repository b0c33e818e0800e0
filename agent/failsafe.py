"""How long an agent may go without a range before its no-range failsafe fires (pure, no I/O).

A fixed timeout does not fit a TDMA swarm: an agent gets one own range per cycle of the
Floater's round robin (Fig. 9), and the cycle grows with the swarm (about 1.08 s per agent in the
``paper`` profile, 32 s with 30 agents, 137 s with 127). A 30 s timeout fired once a cycle on
every agent of a healthy 30-agent swarm. So the agent learns the cycle it actually lives in from
what it hears, and waits a number of cycles:

``timeout = max(floor_s, cycles * cycle_s)``

``cycle_s`` is the larger of two estimates, both from the agent's own modem events:

* the **own interval**: the median of the last ``history`` intervals between two new own ranges
  (receipt times). A lost update doubles one interval; the median ignores it as long as fewer
  than half of the recent updates were lost.
* the **swarm estimate**: the median interval between two broadcasts heard (one slot: each slot
  of the round robin ends with a broadcast) times the number of agents the agent knows of (every
  agent id seen in a broadcast entry, and itself). Before the agent's first own range this is
  the only estimate, and it grows as the round robin works its way to the agent: after ``j``
  slots the agent has seen about ``j`` ids, so the timeout (``cycles`` times ``j`` slots) stays
  ahead of the time it has waited.

Ids are kept once seen (an agent that left the swarm keeps the estimate longer, which only makes
the failsafe slower, never spurious). The defaults (``floor_s = 30``, ``cycles = 4``) are
documented in docs/reliability.md: four whole cycles without an update, three updates in a row
missed after the last good one, is the sign that the agent is lost or the Floater is gone;
below the floor a small swarm would surface on a few lost packets.

**The Floater heard, the agent not ranged.** After ``miss_limit`` (3) lost pings in a row the
Floater's scheduler marks an agent inactive and pings it again only once every ``probe_every``
(5) cycles (floater/scheduler.py): a healthy agent that lost three updates to packet loss
(2 % of the cycles at 10 % loss per packet, a range needing three packets) is not asked for up to
eight cycles, longer than four. It surfaced with thrust off, and fencing agents that were
outside stayed outside for the failsafe's duration (issue 12). While it still hears the
Floater's broadcasts the Floater is not gone and the agent is within reach; its position is
carried by its controller between ranges (the fencing guard's dead reckoning, HEB Milling's
tracker). So as long as a broadcast was heard within the last ``cycles`` cycles the agent waits
``heard_cycles`` (16) cycles instead: three misses and two probe periods, both probes lost.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable

__all__ = ["CycleWatch"]


def _median(data: Iterable[float]) -> float:
    """``statistics.median`` of non-empty data, the same arithmetic (sorted; the middle one, or
    the mean of the two middle ones): without importing statistics (and with it fractions and
    decimal) into every agent process."""
    s = sorted(data)
    n = len(s)
    i = n // 2
    return s[i] if n % 2 == 1 else (s[i - 1] + s[i]) / 2


class CycleWatch:
    """The agent's estimate of its TDMA cycle and the no-range timeout it implies."""

    def __init__(self, agent_id: int, *, history: int = 8) -> None:
        if history < 1:
            raise ValueError(f"history = {history!r} invalid: must be >= 1")
        self.agent_id = agent_id
        self._own: deque[float] = deque(maxlen=history)
        self._slots: deque[float] = deque(maxlen=2 * history)
        self._ids: set[int] = {agent_id}
        self._t_own: float | None = None
        self._t_bcast: float | None = None
        self._cycle: float | None = None  # cycle_s(), until the next range or broadcast
        self._cycle_stale = False

    def on_own_range(self, t: float) -> None:
        """A new own range reached the agent at ``t`` (its clock)."""
        if self._t_own is not None and t > self._t_own:
            self._own.append(t - self._t_own)
            self._cycle_stale = True
        self._t_own = t

    def on_broadcast(self, t: float, agent_ids: tuple[int, ...] | list[int]) -> None:
        """A broadcast heard at ``t``, carrying entries of ``agent_ids``."""
        if self._t_bcast is not None and t > self._t_bcast:
            self._slots.append(t - self._t_bcast)
            self._cycle_stale = True
        self._t_bcast = t
        n = len(self._ids)
        self._ids.update(agent_ids)
        if len(self._ids) != n:
            self._cycle_stale = True

    @property
    def agents_known(self) -> int:
        return len(self._ids)

    def cycle_s(self) -> float | None:
        """The cycle estimate (None before anything was heard). Computed again only after
        what it depends on changed (it is read on every controller tick)."""
        if not self._cycle_stale:
            return self._cycle
        self._cycle_stale = False
        est = []
        if self._own:
            est.append(_median(self._own))
        if self._slots:
            est.append(_median(self._slots) * len(self._ids))
        self._cycle = max(est) if est else None
        return self._cycle

    def heard_within(self, t: float, window_s: float) -> bool:
        """A broadcast was heard in the last ``window_s`` before ``t``: the Floater is there."""
        return self._t_bcast is not None and t - self._t_bcast <= window_s

    def timeout_s(self, floor_s: float, cycles: float) -> float:
        """``max(floor_s, cycles * cycle_s)``; ``cycles <= 0``: the fixed ``floor_s``."""
        c = self.cycle_s()
        if cycles <= 0 or c is None or not math.isfinite(c):
            return floor_s
        return max(floor_s, cycles * c)
