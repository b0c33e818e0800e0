"""The simulated world: every agent's vehicle plant and the Floater, as one pure object.

Why one world beside the emulator rather than a plant inside each agent's sim driver: the channel
must evaluate true positions at the exact instants signals leave and arrive (ping legs, broadcast
receptions, Doppler), for every pair of nodes. Keeping all plants in one object in the emulator's
process makes those evaluations exact and free, vectorises the integration over the swarm, and
keeps ground truth physically out of the agents' processes: an agent's controller only ever sees
its own modem messages and its own heading and depth from the vehicle link.

The world integrates lazily: ``advance_to(t)`` only moves the world's time; the plant (Eqs. 12-15)
is run from its last time to the world's time, in sub-steps of at most ``dt``, when something
reads or commands it (a position, a heading, the truth, a command), for the whole swarm at once.
Events that read nothing (most receptions) cost no integration; positions between steps are
exactly the explicit-Euler path.

The Floater (beyond the paper's still beacon) starts at ``floater_xy`` and either moves at the
constant ``floater_velocity`` or follows ``floater_waypoints``: ``(t, x, y)`` points, ``t`` in
seconds from the start, reached in order along straight legs at constant speed (from
``floater_xy`` at the start to the first point), holding still after the last.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Sequence

import numpy as np

from agent.plant import Plant, PlantParams
from common.keys import FLOATER


class World:
    def __init__(
        self,
        params: PlantParams,
        agents: list[str],
        x: np.ndarray,
        y: np.ndarray,
        psi: np.ndarray,
        *,
        floater_xy: tuple[float, float] = (0.0, 0.0),
        floater_velocity: tuple[float, float] = (0.0, 0.0),
        floater_waypoints: Sequence[tuple[float, float, float]] = (),
        t0: float = 0.0,
    ) -> None:
        self.agents = list(agents)
        self.index = {n: i for i, n in enumerate(self.agents)}
        self._plant = Plant(params, x, y, psi)
        self.t = t0
        self._t_plant = t0  # the plant's state is at this time (<= self.t)
        self._t0 = t0
        self._floater0 = floater_xy
        self.floater_velocity = floater_velocity
        wps = [(0.0, float(floater_xy[0]), float(floater_xy[1]))]
        for tw, xw, yw in floater_waypoints:
            if not tw > wps[-1][0]:
                raise ValueError(f"floater waypoint times must increase from 0, got {tw!r}")
            wps.append((float(tw), float(xw), float(yw)))
        self._waypoints = wps if len(wps) > 1 else None
        self.last_cmd_t = np.full(len(self.agents), -math.inf)
        # A lower bound of last_cmd_t.min() (commands only ever move an entry later): the cut
        # check at every event needs the true minimum only when the bound is too old.
        self._oldest_cmd_t = -math.inf

    @property
    def nodes(self) -> list[str]:
        return [FLOATER, *self.agents]

    def advance_to(self, t: float) -> None:
        if t - self.t > 0:
            self.t = t

    @property
    def plant(self) -> Plant:
        """The plant at the world's time (integrated on first use since it last moved)."""
        dt = self.t - self._t_plant
        if dt > 0:
            self._plant.advance(dt)
            self._t_plant = self.t
        return self._plant

    def _leg(self, dt: float) -> tuple[tuple[float, float], tuple[float, float]]:
        """Position and velocity along the waypoints ``dt`` seconds after the start."""
        assert self._waypoints is not None
        for (ta, xa, ya), (tb, xb, yb) in itertools.pairwise(self._waypoints):
            if dt < tb:
                vx, vy = (xb - xa) / (tb - ta), (yb - ya) / (tb - ta)
                h = max(0.0, dt - ta)
                return (xa + vx * h, ya + vy * h), (vx, vy)
        _, x, y = self._waypoints[-1]
        return (x, y), (0.0, 0.0)

    def floater_position(self) -> tuple[float, float]:
        return self.floater_at(self.t)[0]

    def floater_at(self, t: float) -> tuple[tuple[float, float], tuple[float, float]]:
        """The Floater's position and ground velocity at simulated time ``t``, which need not be
        the world's: its motion is a function of time alone (a constant velocity or waypoints).
        A GPS fix is dated at its epoch whenever the receiver got to compute it."""
        dt = t - self._t0
        if self._waypoints is not None:
            return self._leg(dt)
        return ((self._floater0[0] + self.floater_velocity[0] * dt,
                 self._floater0[1] + self.floater_velocity[1] * dt), self.floater_velocity)

    def position(self, node: str) -> tuple[float, float]:
        if node == FLOATER:
            return self.floater_position()
        i = self.index[node]
        p = self.plant
        return p.values("x")[i], p.values("y")[i]

    def positions(self) -> dict[str, tuple[float, float]]:
        """Every node's :meth:`position` at once (the same floats)."""
        p = self.plant
        fx, fy = self.floater_position()
        out = {FLOATER: (float(fx), float(fy))}
        out.update(zip(self.agents, zip(p.values("x"), p.values("y"), strict=True), strict=True))
        return out

    def velocity(self, node: str) -> tuple[float, float]:
        if node == FLOATER:
            return self.floater_ground_velocity()
        vx, vy = self.plant.ground_velocity()
        i = self.index[node]
        return float(vx[i]), float(vy[i])

    def floater_ground_velocity(self) -> tuple[float, float]:
        if self._waypoints is not None:
            return self._leg(self.t - self._t0)[1]
        return self.floater_velocity

    def heading(self, node: str) -> float:
        return self.plant.values("psi")[self.index[node]]

    def set_command(self, node: str, surge_n: float, heading_rad: float) -> None:
        i = self.index[node]
        self.plant.set_command(i, surge_n, heading_rad)
        self.last_cmd_t[i] = self.t

    def cut_stale_thrust(self, timeout_s: float) -> list[str]:
        """The low-level controller stops the thrusters when commands stop (ESP32 failsafe)."""
        cut: list[str] = []
        if not self.agents or self.t - self._oldest_cmd_t <= timeout_s:
            return cut  # no command is that old (the common case, checked at every event)
        self._oldest_cmd_t = float(self.last_cmd_t.min())
        if self.t - self._oldest_cmd_t <= timeout_s:
            return cut
        p = self._plant  # commands only: no integration unless a thrust is cut
        for i, n in enumerate(self.agents):
            if self.t - self.last_cmd_t[i] > timeout_s and p.surge_n[i] != 0.0:
                self.plant.set_command(i, 0.0, float(p.heading_cmd[i]))
                cut.append(n)
        return cut

    def truths(self, nodes: Iterable[str]) -> list[tuple[str, float, float, float, float, float]]:
        """``(node, *truth(node))`` for each of ``nodes``: the same floats, the plant read once."""
        p = self.plant
        xs, ys, psis, us, vs = (p.values("x"), p.values("y"), p.values("psi"), p.values("u"),
                                p.values("v"))
        index = self.index
        out: list[tuple[str, float, float, float, float, float]] = []
        for n in nodes:
            i = index.get(n)
            if i is None:
                out.append((n, *self.truth(n)))
            else:
                out.append((n, xs[i], ys[i], psis[i], us[i], vs[i]))
        return out

    def truth_columns(self) -> tuple[tuple[float, float, float, float, float], list[float],
                                     list[float], list[float], list[float], list[float]]:
        """The truth of every node now, the swarm at once: the Floater's ``truth`` and the
        agents' ``x, y, psi, u, v`` as lists in :attr:`agents` order (the same floats as
        :meth:`truth`; new lists, never changed afterwards)."""
        p = self.plant
        return (self.truth(FLOATER), list(p.values("x")), list(p.values("y")),
                list(p.values("psi")), list(p.values("u")), list(p.values("v")))

    def truth(self, node: str) -> tuple[float, float, float, float, float]:
        """(x, y, psi, u, v) of a node now."""
        if node == FLOATER:
            fx, fy = self.floater_position()
            vx, vy = self.floater_ground_velocity()
            return fx, fy, math.atan2(vy, vx) % (2 * math.pi), math.hypot(vx, vy), 0.0
        i = self.index[node]
        p = self.plant
        return (p.values("x")[i], p.values("y")[i], p.values("psi")[i], p.values("u")[i],
                p.values("v")[i])
