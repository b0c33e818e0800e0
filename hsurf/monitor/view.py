"""What the dashboard shows, computed from bus samples: pure (no I/O, no asyncio, no Zenoh).

:class:`FleetView` takes every sample of one fleet (``on_sample``) and the liveliness changes
(``on_alive``) and keeps what an operator needs:

* per agent, what the **Floater** knows (the operators' only source on hardware, where the
  agents are under water): range, range rate, age of the measurement, ranging success rate,
  active or not, from ``telemetry/floater/schedule``; behaviour, state, compass heading, depth and
  the last applied command from the agent's ping-reply status (``modem/floater/rx/range``);
* what the agent's controller itself reports when it is reachable (``telemetry/<node>/controller``,
  simulation and tethered tests): heading command, bearing estimate, inside/outside;
* the link mark: ``lost`` when the Floater marked the agent inactive (missed pings), ``offline``
  when its process's liveliness token vanished, ``stale`` when its newest range or telemetry is
  older than ``stale_cycles`` TDMA cycles, else ``ok``;
* the map: the Floater's position (its GPS, ``telemetry/floater/gps``, or ``sim/truth/floater``
  in simulation, whichever came last), the boundary of ``telemetry/floater/mission``, each
  agent's range ring and, in simulation, the true tracks (``sim/truth/<node>``);
* schedule figures (cycle time, update rate per agent), range and range-error series per agent,
  an event log, and the operator commands with their per-agent state from ``operator/ack``.

Times: ``t`` of the samples is the fleet's time (simulated seconds, or Unix time on hardware);
the view's "now" is the newest ``t`` seen. ``wall`` arguments are the caller's monotonic clock,
used only for how long the bus has been silent and for command answers that never came.
"""

from __future__ import annotations

import collections
import math
import uuid
from dataclasses import dataclass, field
from typing import Any

from common import acoustic
from common import messages as m
from common.keys import FLOATER, agent_id_of, is_concrete
from common.shapes import ShapeError, parse_shape

SERIES_MAX = 4000
EVENTS_MAX = 500
TRACK_DT_S = 1.0  # one track and error point per agent per simulated second
ACK_TIMEOUT_S = 5.0
NO_ANSWER = ("no answer from the Floater within {:g} s: not permitted for this connection by the "
             "router's access control (viewer role), or the Floater is unreachable")
PALETTE = ("#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4", "#f032e6",
           "#bfef45", "#469990", "#9a6324", "#800000", "#808000")


def _deg(rad: float | None) -> float | None:
    """A compass angle in [0, 360) to 0.1 degree (359.96 rounds to 0.0, not 360.0)."""
    return None if rad is None else round(math.degrees(rad) % 360.0, 1) % 360.0


def _r(v: float | None, nd: int = 2) -> float | None:
    return None if v is None or not math.isfinite(v) else round(v, nd)


@dataclass
class AgentView:
    node: str
    agent_id: int
    color: str
    alive: bool | None = None
    sched: dict[str, Any] = field(default_factory=dict)
    sched_t: float | None = None
    status: acoustic.StatusReply | None = None
    status_t: float | None = None
    tel: m.AgentTelemetry | None = None
    tel_t: float | None = None
    truth: m.Truth | None = None
    successes: int = 0
    rate_hist: collections.deque[tuple[float, int]] = field(
        default_factory=lambda: collections.deque(maxlen=64))
    link: str = "unknown"
    last_track_t: float = -math.inf


@dataclass
class CommandView:
    request_id: str
    op: str
    target: int
    args: dict[str, Any]
    wall: float
    t: float | None
    status: str = "pending"  # pending | accepted | refused | unanswered
    reason: str = ""
    cmd_seq: int | None = None
    agents: dict[str, str] = field(default_factory=dict)

    def refused_field(self) -> str | None:
        """The argument a refusal names (``a_m = 5000 m is out of range ...``), for the form."""
        if self.status != "refused":
            return None
        if self.reason.startswith("unknown agent"):
            return "target"
        name = self.reason.split(" = ", 1)[0] if " = " in self.reason else ""
        return name if name.isidentifier() else None

    def to_json(self) -> dict[str, Any]:
        states = set(self.agents.values())
        return {"request_id": self.request_id, "op": self.op, "target": self.target,
                "args": self.args, "status": self.status, "reason": self.reason,
                "refused_field": self.refused_field(),
                "cmd_seq": self.cmd_seq, "agents": dict(self.agents),
                "all": states.pop() if len(states) == 1 else ("mixed" if states else "")}


class Series:
    """Append-only points with a global sequence number, so each client asks for what is new."""

    def __init__(self, counter: list[int], maxlen: int = SERIES_MAX) -> None:
        self._n = counter
        self.points: collections.deque[tuple[int, tuple[float, ...]]] = collections.deque(
            maxlen=maxlen)

    def add(self, *p: float) -> None:
        self._n[0] += 1
        self.points.append((self._n[0], p))

    def since(self, seq: int) -> list[tuple[float, ...]]:
        out = []
        for n, p in reversed(self.points):
            if n <= seq:
                break
            out.append(p)
        out.reverse()
        return out


class FleetView:
    def __init__(self, fleet: str, *, role: str = "operator", stale_cycles: float = 2.5,
                 ack_timeout_s: float = ACK_TIMEOUT_S) -> None:
        if not role:
            raise ValueError("a dashboard needs a role (operator, viewer, observer, ...)")
        self.fleet = fleet
        self.prefix = f"hsurf/{fleet}/"
        self.role = role
        self.can_command = role == "operator"  # every other role only watches
        self.stale_cycles = stale_cycles
        self.ack_timeout_s = ack_timeout_s
        self.agents: dict[str, AgentView] = {}
        self.now: float | None = None  # newest fleet time seen
        self.last_wall: float | None = None
        self.cycle_s: float | None = None
        self._cycles: collections.deque[float] = collections.deque(maxlen=8)
        self.floater_alive: bool | None = None
        self.floater_xy: tuple[float, float] | None = None
        self.floater_src = ""
        self.floater_latlon: tuple[float, float] | None = None
        self.floater_errors = 0
        self.mission: m.Mission | None = None
        self.samples = 0
        self.bad = 0
        self.bad_keys = 0  # samples refused by key (wildcard, other fleet)
        self.keys_seen: collections.Counter[str] = collections.Counter()
        self._counter = [0]
        self.tracks: dict[str, Series] = {}
        self.ranges: dict[str, Series] = {}
        self.errors: dict[str, Series] = {}
        self.events = Series(self._counter, EVENTS_MAX)
        self.commands: dict[str, CommandView] = {}
        self.generation = 0  # bumped when the fleet's time goes back (a new run, a replay)
        self._bounds_cache: tuple[Any, list[dict[str, Any]]] | None = None

    # -- helpers -------------------------------------------------------------------------------
    def event(self, text: str, level: str = "info") -> None:
        self.events.add(self.now if self.now is not None else math.nan, level, text)  # type: ignore[arg-type]

    def _agent(self, node: str) -> AgentView | None:
        a = self.agents.get(node)
        if a is None:
            try:
                aid = agent_id_of(node)
            except ValueError:
                return None
            a = AgentView(node, aid, PALETTE[(aid - 1) % len(PALETTE)])
            self.agents[node] = a
            self.agents = dict(sorted(self.agents.items(), key=lambda kv: kv[1].agent_id))
            for d in (self.tracks, self.ranges, self.errors):
                d[node] = Series(self._counter)
            self.event(f"{node} appeared")
        return a

    def _time(self, t: float, wall: float) -> None:
        if self.now is not None and t < self.now - 30.0:
            self._reset()
        if self.now is None or t > self.now:
            self.now = t
        self.last_wall = wall

    def _reset(self) -> None:
        self.generation += 1
        for d in (self.tracks, self.ranges, self.errors):
            for k in d:
                d[k] = Series(self._counter)
        for a in self.agents.values():
            a.last_track_t = -math.inf
            a.rate_hist.clear()
            a.sched, a.sched_t, a.tel, a.tel_t = {}, None, None, None
            a.status, a.status_t = None, None
        self.now = None
        self.event("the fleet's time went back: a new run or a replay started", "warn")

    # -- input ---------------------------------------------------------------------------------
    def on_sample(self, key: str, payload: bytes, wall: float) -> None:
        if not key.startswith(self.prefix) or not is_concrete(key):
            self.bad_keys += 1  # a wildcard or foreign key: never shown as a fleet's state
            return
        self.samples += 1
        rest = key[len(self.prefix):]
        parts = rest.split("/")
        self.keys_seen[rest] += 1
        try:
            if rest == "telemetry/floater/schedule":
                self._schedule(m.decode(m.ScheduleTelemetry, payload, key), wall)
            elif rest == "telemetry/floater/mission":
                self._mission(m.decode(m.Mission, payload, key), wall)
            elif parts[0] == "telemetry" and len(parts) == 3 and parts[2] == "controller":
                self._telemetry(parts[1], m.decode(m.AgentTelemetry, payload, key), wall)
            elif rest == "modem/floater/rx/range":
                self._range(m.decode(m.RangeEvent, payload, key), wall)
            elif parts[:2] == ["sim", "truth"] and len(parts) == 3:
                self._truth(parts[2], m.decode(m.Truth, payload, key), wall)
            elif rest == "operator/ack":
                self._ack(m.decode(m.OperatorAck, payload, key))
            elif rest == "telemetry/floater/gps":
                self._gps(m.decode(m.GpsFix, payload, key), wall)
        except (m.MessageError, ValueError, acoustic.AcousticCodecError):
            self.bad += 1

    def on_alive(self, node: str, up: bool, wall: float) -> None:
        if node == FLOATER:
            if self.floater_alive is not None and up != self.floater_alive:
                self.event(f"Floater process {'is back' if up else 'is gone'}",
                           "info" if up else "error")
            self.floater_alive = up
            return
        a = self._agent(node)
        if a is None:
            return
        if a.alive is not None and up != a.alive:
            self.event(f"{node} process {'is back' if up else 'is gone (liveliness lost)'}",
                       "info" if up else "error")
        a.alive = up

    def _schedule(self, s: m.ScheduleTelemetry, wall: float) -> None:
        self._time(s.t, wall)
        if s.cycle_s > 0:
            self.cycle_s = s.cycle_s
            self._cycles.append(s.cycle_s)
        if s.errors > self.floater_errors:
            self.event(f"Floater counted {s.errors - self.floater_errors} bad input(s)", "warn")
        self.floater_errors = s.errors
        for k, e in s.agents.items():
            try:
                node = f"agent{int(k)}"
            except ValueError:
                continue
            a = self._agent(node)
            if a is None or not isinstance(e, dict):
                continue
            was_active = a.sched.get("active")
            a.sched, a.sched_t = e, s.t
            if was_active is True and e.get("active") is False:
                self.event(f"{node}: link lost, the Floater marked it inactive after "
                           f"{e.get('misses')} missed pings", "error")
            elif was_active is False and e.get("active") is True:
                self.event(f"{node}: answered again, admitted")
            succ = int(e.get("successes") or 0)
            if succ > a.successes and e.get("range_m") is not None:
                age = float(e.get("age_s") or 0.0)
                self.ranges[node].add(round(s.t - age, 2), round(float(e["range_m"]), 3))
            a.successes = succ
            a.rate_hist.append((s.t, succ))

    def _mission(self, mi: m.Mission, wall: float) -> None:
        self._time(mi.t, wall)
        old = self.mission
        if old is None or (old.shape, old.behaviour, old.state) != (mi.shape, mi.behaviour,
                                                                  mi.state):
            self.event(f"mission: {mi.behaviour} on {mi.shape}, {mi.state}")
        self.mission = mi

    def _telemetry(self, node: str, tel: m.AgentTelemetry, wall: float) -> None:
        self._time(tel.t, wall)
        a = self._agent(node)
        if a is not None:
            a.tel, a.tel_t = tel, tel.t

    def _range(self, ev: m.RangeEvent, wall: float) -> None:
        self._time(ev.t, wall)
        if ev.timeout or not ev.payload:
            return
        a = self._agent(ev.peer)
        if a is None:
            return
        pkt = acoustic.decode(ev.payload)
        if isinstance(pkt, acoustic.StatusReply):
            if a.status is not None and a.status.state != pkt.state:
                self.event(f"{a.node}: {a.status.state} -> {pkt.state}")
            a.status, a.status_t = pkt, ev.t

    def _truth(self, node: str, tr: m.Truth, wall: float) -> None:
        self._time(tr.t, wall)
        if node == FLOATER:
            self.floater_xy = (tr.x, tr.y)
            self.floater_src = "simulation truth"
            return
        a = self._agent(node)
        if a is None:
            return
        a.truth = tr
        if tr.t - a.last_track_t >= TRACK_DT_S:
            a.last_track_t = tr.t
            self.tracks[node].add(round(tr.t, 2), round(tr.x, 2), round(tr.y, 2))
            e = self._range_error(tr)
            if e is not None:
                self.errors[node].add(round(tr.t, 2), round(e, 3))

    def _gps(self, fix: m.GpsFix, wall: float) -> None:
        self._time(fix.t, wall)
        self.floater_xy = (fix.x, fix.y)
        self.floater_src = "GPS" if fix.source == "serial" else f"GPS ({fix.source})"
        if fix.lat is not None and fix.lon is not None:
            self.floater_latlon = (fix.lat, fix.lon)

    def _shape(self, node: str | None = None) -> Any:
        if self.mission is None:
            return None
        spec = self.mission.shape
        if node is not None:
            spec = self.mission.agents.get(node, {}).get("shape", spec)
        try:
            return parse_shape(spec)
        except ShapeError:
            return None

    def _range_error(self, tr: m.Truth) -> float | None:
        shape = self._shape()
        if shape is None:
            return None
        fx, fy = self.floater_xy or (0.0, 0.0)
        dx, dy = tr.x - fx, tr.y - fy
        return math.hypot(dx, dy) - shape.r_d(math.atan2(dy, dx) % (2 * math.pi))

    # -- commands ------------------------------------------------------------------------------
    def new_command(self, op: str, target: int, args: dict[str, Any],
                    wall: float) -> tuple[CommandView, m.OperatorCommand | None]:
        """A command the operator asked for; the request to put on ``operator/command``, or
        None when this dashboard may not command (it is refused here, with the reason)."""
        rid = uuid.uuid4().hex[:12]
        c = CommandView(rid, op, target, args, wall, self.now)
        self.commands[rid] = c
        if len(self.commands) > 50:
            del self.commands[next(iter(self.commands))]
        if not self.can_command:
            c.status = "refused"
            c.reason = (f"not permitted: this dashboard is connected as {self.role} "
                        "(watching only)")
            self.event(f"{op} refused: {c.reason}", "warn")
            return c, None
        self.event(f"{op} {self._target(target)} sent to the Floater")
        req = m.OperatorCommand(t=self.now if self.now is not None else 0.0, op=op,
                                target=target, args=args, request_id=rid)
        return c, req

    @staticmethod
    def _target(target: int) -> str:
        return "to all agents" if target == 0 else f"to agent{target}"

    def _ack(self, ack: m.OperatorAck) -> None:
        c = self.commands.get(ack.request_id)
        if c is None:  # someone else's command (another operator): show it too
            c = CommandView(ack.request_id, ack.op, ack.target, {}, math.nan, ack.t)
            self.commands[ack.request_id] = c
        first = c.status in ("pending", "unanswered")
        c.status = "accepted" if ack.accepted else "refused"
        c.reason, c.cmd_seq = ack.reason, ack.cmd_seq
        before = dict(c.agents)
        c.agents = {str(k): str(v) for k, v in ack.agents.items()}
        if first:
            what = f"{c.op} {self._target(c.target)}"
            if ack.accepted:
                self.event(f"{what} ACCEPTED as command #{ack.cmd_seq}")
            else:
                self.event(f"{what} REFUSED: {ack.reason}", "warn")
        for node, st in c.agents.items():
            if before.get(node) != st and st in ("applied", "unconfirmed"):
                self.event(f"command #{ack.cmd_seq} {st} on {node}",
                           "info" if st == "applied" else "warn")

    def expire(self, wall: float) -> None:
        for c in self.commands.values():
            if c.status == "pending" and wall - c.wall > self.ack_timeout_s:
                c.status = "unanswered"
                c.reason = NO_ANSWER.format(self.ack_timeout_s)
                self.event(f"{c.op}: {c.reason}", "warn")

    # -- output --------------------------------------------------------------------------------
    def _link(self, a: AgentView) -> tuple[str, str]:
        # A cycle is as long as its slowest recent one: a timeout or a far agent lengthens it.
        cyc = max(self._cycles, default=0.0)
        now = self.now
        if a.sched.get("active") is False:
            return "lost", f"LINK LOST ({a.sched.get('misses')} missed pings)"
        if a.alive is False:
            return "offline", "OFFLINE (process gone)"
        if now is not None and cyc > 0:
            ages = []
            if a.sched_t is not None and a.sched.get("age_s") is not None:
                ages.append(("range", float(a.sched["age_s"]) + now - a.sched_t))
            if a.tel_t is not None:
                ages.append(("telemetry", now - a.tel_t))
            for what, age in ages:
                if age > self.stale_cycles * cyc:
                    return "stale", f"STALE ({what} {age / cyc:.1f} cycles old)"
        if a.sched_t is None and a.tel_t is None:
            return "unknown", "no data"
        if a.sched_t is not None and a.sched.get("range_m") is None:
            return "unknown", "no range yet"
        return "ok", "ok"

    def _rate_hz(self, a: AgentView) -> float | None:
        h = a.rate_hist
        if len(h) < 2:
            return None
        window = [p for p in h if p[0] >= h[-1][0] - 60.0]
        if len(window) < 2 or window[-1][0] <= window[0][0]:
            return None
        return (window[-1][1] - window[0][1]) / (window[-1][0] - window[0][0])

    def _agent_row(self, a: AgentView) -> dict[str, Any]:
        link, text = self._link(a)
        if link != a.link and a.link != "unknown" and link in ("stale", "lost", "offline"):
            self.event(f"{a.node}: {text}", "warn")
        a.link = link
        now = self.now
        s, st, tel = a.sched, a.status, a.tel
        age = None
        if s.get("age_s") is not None and a.sched_t is not None and now is not None:
            age = float(s["age_s"]) + now - a.sched_t
        heading = tel.heading_rad if tel is not None and tel.heading_rad is not None else (
            st.heading_rad if st is not None else None)
        return {
            "node": a.node, "id": a.agent_id, "color": a.color, "alive": a.alive,
            "link": link, "link_text": text, "stale": link in ("stale", "lost", "offline"),
            "range_m": _r(s.get("range_m")), "range_rate_mps": _r(s.get("range_rate_mps"), 3),
            "age_s": _r(age, 1), "success_rate": _r(s.get("success_rate"), 3),
            "attempts": s.get("attempts"), "misses": s.get("misses"), "active": s.get("active"),
            "update_rate_hz": _r(self._rate_hz(a), 3),
            "behaviour": st.behaviour if st else (tel.behaviour if tel else None),
            "state": st.state if st else (tel.state if tel else None),
            "failsafe": tel.failsafe if tel is not None and tel.state == "failsafe" else None,
            "cmd_seq": st.cmd_seq if st else (tel.cmd_seq if tel else None),
            "heading_deg": _deg(heading),
            "heading_cmd_deg": _deg(tel.heading_cmd_rad) if tel else None,
            "theta_deg": _deg(tel.theta_rad) if tel else None,
            "outside": tel.outside if tel else (bool(st.flags & 2) if st else None),
            "depth_m": st.depth_m if st else None,
            "telemetry_age_s": _r(now - a.tel_t, 1) if now is not None and a.tel_t else None,
            "x": _r(a.truth.x) if a.truth else None, "y": _r(a.truth.y) if a.truth else None,
            "true_heading_deg": _deg(a.truth.psi) if a.truth else None,
        }

    def boundaries(self) -> list[dict[str, Any]]:
        if self.mission is None:
            return []
        key = (self.mission.shape, tuple(sorted(
            (n, d.get("shape", "")) for n, d in self.mission.agents.items())))
        if self._bounds_cache is not None and self._bounds_cache[0] == key:
            return self._bounds_cache[1]
        out = self._outlines()
        self._bounds_cache = (key, out)
        return out

    def _outlines(self) -> list[dict[str, Any]]:
        assert self.mission is not None
        specs = {self.mission.shape: "all"}
        for node, d in self.mission.agents.items():
            if "shape" in d:
                specs.setdefault(d["shape"], node)
        out = []
        for spec, who in specs.items():
            try:
                xs, ys = parse_shape(spec).outline(180)
            except ShapeError:
                continue
            out.append({"spec": spec, "for": who,
                        "points": [[round(float(x), 2), round(float(y), 2)]
                                   for x, y in zip(xs, ys, strict=True)]})
        return out

    def snapshot(self, wall: float) -> dict[str, Any]:
        self.expire(wall)
        mi = self.mission
        silent = None if self.last_wall is None else round(wall - self.last_wall, 1)
        return {
            "fleet": self.fleet, "role": self.role, "can_command": self.can_command,
            "t": _r(self.now, 1),
            "generation": self.generation, "silent_s": silent,
            "floater": {"alive": self.floater_alive,
                        "x": _r(self.floater_xy[0]) if self.floater_xy else None,
                        "y": _r(self.floater_xy[1]) if self.floater_xy else None,
                        "source": self.floater_src, "errors": self.floater_errors,
                        "lat": _r(self.floater_latlon[0], 6) if self.floater_latlon else None,
                        "lon": _r(self.floater_latlon[1], 6) if self.floater_latlon else None},
            "schedule": {"cycle_s": _r(self.cycle_s, 2), "stale_cycles": self.stale_cycles},
            "mission": None if mi is None else {
                "behaviour": mi.behaviour, "shape": mi.shape, "direction": mi.direction,
                "k_deg_per_m": mi.k_deg_per_m, "k_rate_deg_s": mi.k_rate_deg_s,
                "dpsi_deg": mi.dpsi_deg, "state": mi.state, "agents": mi.agents},
            "agents": [self._agent_row(a) for a in self.agents.values()],
            "boundaries": self.boundaries(),
            "commands": [c.to_json() for c in reversed(self.commands.values())],
            "samples": self.samples,
        }

    def series_since(self, seq: int) -> dict[str, Any]:
        """Points added after ``seq`` (0: everything kept), and the newest ``seq``."""
        return {
            "seq": self._counter[0],
            "tracks": {n: s.since(seq) for n, s in self.tracks.items()},
            "ranges": {n: s.since(seq) for n, s in self.ranges.items()},
            "errors": {n: s.since(seq) for n, s in self.errors.items()},
            "events": self.events.since(seq),
        }
