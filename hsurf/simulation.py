"""One scenario, every service in one process on the in-process bus, under virtual time.

This is ``hsurf run``: the same floater, agent, emulator and vehicle services as the distributed
simulation, with only the bus (in-process) and the clock (virtual) changed. Deterministic for a
seed: the same scenario writes the same files, byte for byte; by default in the order of events
of ``hsurf sim`` (lockstep), which writes the same files too (:func:`in_process`).
"""

from __future__ import annotations

import asyncio
import csv
import dataclasses
import functools
import io
import itertools
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from acoustic_channel_emulator.channel import ChannelProfile, get_profile
from acoustic_channel_emulator.faults import FaultPlan
from acoustic_channel_emulator.service import EmulatorService, VehicleSimService
from acoustic_channel_emulator.world import World
from agent.plant import PlantParams
from agent.range_rate import RateNoise
from agent.service import AgentService, BehaviourParams, ModemTiming
from common import auth
from common import messages as m
from common.bus import Bus, BusClosed, InProcessBus, Sample
from common.clock import Clock, ScaledClock, VirtualClock, VirtualTimeLoop, run_on
from common.config import ScenarioConfig
from common.keys import FLOATER, KeyRejected, Keys, agent_node
from common.metrics import fencing_metrics, milling_metrics
from common.shapes import parse_shape
from floater.commands import mission_of
from floater.scheduler import SchedulerConfig, TdmaScheduler
from floater.service import FloaterService

Row = tuple[float, float, float, float, float, float]  # (t, x, y, psi, u, v)
_COLUMNS = ("t", "x", "y", "psi", "u", "v")


class TruthRecorder:
    """Collects ``sim/truth/*`` samples: the trajectory and the source of every metric.

    ``rows``: node -> ``[(t, x, y, psi, u, v), ...]``. In a one-process run the truth comes
    straight from the world (``VehicleSimService.truth_sink`` = :meth:`take_columns`), one
    instant of the whole swarm at a time, and is kept so: the rows per node are made only if
    someone asks for ``rows``; the metrics and the trajectory read the instants as they are."""

    def __init__(self, bus: Bus, keys: Keys) -> None:
        self.bus, self.keys = bus, keys
        self._rows: dict[str, list[Row]] = {}
        self.errors = 0
        # One-process truth: the node names (Floater first, then the agents in the world's
        # order) and per instant (t, floater (x, y, psi, u, v), xs, ys, psis, us, vs).
        self._nodes: list[str] = []
        self._instants: list[tuple[float, tuple[float, ...], list[float], list[float],
                                   list[float], list[float], list[float]]] = []
        self._table: np.ndarray | None = None  # the instants as (instants, nodes, 6) floats
        self.sub = self.bus.subscribe(self.keys.sim_truth_all())

    @property
    def rows(self) -> dict[str, list[Row]]:
        self._fold()
        return self._rows

    @rows.setter
    def rows(self, value: dict[str, list[Row]]) -> None:
        self._instants, self._table = [], None
        self._rows = value

    async def run(self) -> None:
        try:
            async for s in self.sub:
                self._take(s)
        except BusClosed:
            pass

    def _take(self, s: Sample) -> None:
        key = s.key
        try:
            node = self.keys.expect(key, "sim").node
            tr = m.take(m.Truth, s, key)
        except (KeyRejected, m.MessageError):  # a wildcard or foreign key, a bad payload
            self.errors += 1
            return
        if node is None:
            self.errors += 1
            return
        self._fold()
        self._rows.setdefault(node, []).append((tr.t, tr.x, tr.y, tr.psi, tr.u, tr.v))

    def take(self, t: float, rows: list[tuple[str, float, float, float, float, float]]) -> None:
        """Truth handed over in-process as ``(node, x, y, psi, u, v)`` rows, the same values."""
        self._fold()
        for node, x, y, psi, u, v in rows:
            self._rows.setdefault(node, []).append((t, x, y, psi, u, v))

    def take_columns(self, t: float, nodes: list[str], floater: tuple[float, ...],
                     xs: list[float], ys: list[float], psis: list[float], us: list[float],
                     vs: list[float]) -> None:
        """The truth of one instant in-process (``World.truth_columns``): ``nodes`` is the
        Floater and then the agents of the columns, the same list at every instant."""
        if self._nodes != nodes:
            self._fold()
            self._nodes = list(nodes)
        self._instants.append((t, floater, xs, ys, psis, us, vs))
        self._table = None

    def _fold(self) -> None:
        """The instants kept so far into ``rows`` (whoever reads rows gets them all)."""
        if not self._instants:
            return
        rows = self._rows
        fl, agents = self._nodes[0], self._nodes[1:]
        out = [rows.setdefault(n, []) for n in agents]
        fl_rows = rows.setdefault(fl, [])
        for t, f, xs, ys, psis, us, vs in self._instants:
            fl_rows.append((t, *f))  # type: ignore[arg-type]  # f: the floater's five fields
            for lst, x, y, psi, u, v in zip(out, xs, ys, psis, us, vs, strict=True):
                lst.append((t, x, y, psi, u, v))
        self._instants, self._table = [], None

    def instants_only(self) -> bool:
        """The truth is the one-process instants alone (nothing came over the bus)."""
        return bool(self._instants) and not self._rows

    def table(self) -> np.ndarray:
        """The instants as an array ``[instant, node, (t, x, y, psi, u, v)]`` (instants_only)."""
        if self._table is None:
            inst = self._instants
            t = np.array([i[0] for i in inst], dtype=float)
            n = len(self._nodes)
            tab = np.empty((len(inst), n, 6))
            tab[:, :, 0] = t[:, None]
            tab[:, 0, 1:] = np.array([i[1] for i in inst], dtype=float).reshape(-1, 5)
            for k in range(5):
                tab[:, 1:, k + 1] = np.array([i[2 + k] for i in inst],
                                             dtype=float).reshape(len(inst), n - 1)
            self._table = tab
        return self._table

    def drain(self) -> None:
        while (s := self.sub.get_nowait()) is not None:
            self._take(s)

    def arrays(self, node: str) -> dict[str, np.ndarray]:
        if self.instants_only():
            try:
                j = self._nodes.index(node)
            except ValueError:
                a = np.zeros((0, 6))
            else:
                # The same (n, 6) C-ordered array as from the rows: its columns are views with
                # the same strides, so every reduction over them adds in the same order.
                a = np.ascontiguousarray(self.table()[:, j, :])
        else:
            a = np.array(self.rows.get(node, []), dtype=float).reshape(-1, 6)
        return {k: a[:, i] for i, k in enumerate(_COLUMNS)}


def initial_states(cfg: ScenarioConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = cfg.agents
    if cfg.initial.layout == "explicit":
        p = np.array(cfg.initial.positions[:n], dtype=float)
        return p[:, 0], p[:, 1], np.radians(p[:, 2]) % (2 * math.pi)
    rng = np.random.default_rng([cfg.seed, 7])
    r = cfg.initial.radius_m * np.sqrt(rng.uniform(0, 1, n))
    th = rng.uniform(0, 2 * math.pi, n)
    psi = rng.uniform(0, 2 * math.pi, n)
    return r * np.cos(th), r * np.sin(th), psi


def scheduler_config(cfg: ScenarioConfig, profile: ChannelProfile) -> SchedulerConfig:
    s = cfg.scheduler
    guard = profile.guard_s if s.guard_s is None else s.guard_s
    hold = 0.0
    if s.range_delay == "paper-sim":
        # (N - 1) slots of about one packet each: the range reaches its agent N slots late.
        slot = profile.data_airtime_s + guard + 2 * profile.ping_airtime_s + profile.turnaround_s
        hold = (cfg.agents - 1) * slot
    return SchedulerConfig(
        agents=tuple(range(1, cfg.agents + 1)),
        sound_speed_mps=profile.sound_speed_mps,
        ping_airtime_s=profile.ping_airtime_s,
        turnaround_s=profile.turnaround_s,
        data_airtime_s=profile.data_airtime_s,
        data_airtime_per_byte_s=profile.data_airtime_per_byte_s,
        guard_s=guard,
        min_broadcast_age_s=hold,
        max_range_m=profile.max_range_m,
        speed_bound_mps=s.speed_bound_mps,
        miss_limit=s.miss_limit,
        probe_every=s.probe_every,
        probe_unheard_every=s.probe_unheard_every,
        rate_across_gaps=s.rate_across_gaps,
        poll_every=s.poll_every,
    )


def rate_noise(cfg: ScenarioConfig) -> RateNoise:
    """The modem noise figures an agent weighs its range rates with (agent/range_rate.py)."""
    p = get_profile(cfg.profile, **cfg.channel)
    # the modem's documented white and correlated Doppler noise together (docs/channel.md)
    return RateNoise(doppler_noise_std_mps=math.hypot(p.doppler_noise_std_mps,
                                                      p.doppler_corr_std_mps),
                     doppler_resolution_mps=p.doppler_resolution_mps,
                     range_noise_std_m=p.range_noise_std_m, range_quantum_m=p.range_quantum_m,
                     rate_floor_mps=cfg.controller.rate_floor_mps)


def speed_model(cfg: ScenarioConfig) -> float:
    """The agent's speed model: the steady surge speed of its hull (Table 2 coefficients, Eq. 13
    at rest) at its surge force. A vehicle property the agent is built with, not simulation
    truth (currents and waves are not in it)."""
    from agent.plant import terminal_surge_speed

    return terminal_surge_speed(plant_params(cfg), cfg.controller.surge_n)


def hull_model(cfg: ScenarioConfig) -> tuple[float, float, float, float]:
    """The agent's model of its own hull, ``(mass, X_u, X_uu, slew rate)`` (Eqs. 12-14, Table
    2), like ``speed_model`` a vehicle property the agent is built with."""
    p = plant_params(cfg)
    return (p.mass_kg, p.x_u, p.x_uu, p.heading_rate_rad_s)


def floater_motion(cfg: ScenarioConfig) -> dict[str, Any]:
    """``World`` keyword arguments for the Floater's motion (``[floater]``)."""
    f = cfg.floater
    vx, vy = f.velocity_mps
    if f.drift:
        vx, vy = vx + cfg.vehicle.current_x_mps, vy + cfg.vehicle.current_y_mps
    return {"floater_velocity": (vx, vy), "floater_waypoints": tuple(f.waypoints)}


def behaviour_params(cfg: ScenarioConfig) -> BehaviourParams:
    c = cfg.controller
    return BehaviourParams(
        behaviour=cfg.behaviour, shape=cfg.shape, direction=c.direction,
        k_deg_per_m=c.k_deg_per_m, k_rate_deg_s=c.k_rate_deg_s, dpsi_deg=c.dpsi_deg,
        rvb_fencing=c.rvb_fencing, escalate_after=c.escalate_after, fence_guard=c.fence_guard,
        window=c.window if cfg.range_rate == "differenced" else c.doppler_window,
        max_correction_deg=c.max_correction_deg, inside=c.inside,
        inside_period_s=c.inside_period_s, estimator_fallback=c.estimator_fallback,
        predict=c.predict, track=c.track, milling_start=c.milling_start,
        range_rate=cfg.range_rate,
        doppler_bias=c.doppler_bias, doppler_gate_mps=c.doppler_gate_mps,
        speed_mps=speed_model(cfg) if c.track or c.fence_guard else None,
        surge_n=c.surge_n, hull=hull_model(cfg), start_surge_n=c.start_surge_n,
        carry_range=c.carry_range,
        rate_noise=rate_noise(cfg),
        max_theta_std_deg=None if cfg.range_rate == "differenced" else c.max_theta_std_deg,
        failsafe_timeout_s=c.failsafe_timeout_s or None, failsafe_action=c.failsafe_action,
        failsafe_cycles=c.failsafe_cycles, failsafe_heard_cycles=c.failsafe_heard_cycles,
        abort_radius_m=c.abort_radius_m or None,
    )


def auth_options(cfg: ScenarioConfig) -> dict[str, Any]:
    """The Floater's and the agents' ``auth_mode`` and ``auth_key`` (``[security]``)."""
    s = cfg.security
    key = auth.parse_key(s.key_hex) if s.auth != "off" else None
    return {"auth_mode": s.auth, "auth_key": key}


def auth_capacity(cfg: ScenarioConfig) -> Any:
    """Entries per broadcast, given what ``[security]`` authenticates (8 bytes each)."""
    return functools.partial(auth.capacity, mode=cfg.security.auth)


def plant_params(cfg: ScenarioConfig) -> PlantParams:
    v = cfg.vehicle
    return PlantParams(mass_kg=v.mass_kg, heading_rate_rad_s=math.radians(v.heading_rate_deg_s),
                       current_x_mps=v.current_x_mps, current_y_mps=v.current_y_mps, dt_s=v.dt_s,
                       wave_velocity_mps=v.wave_velocity_mps, wave_period_s=v.wave_period_s,
                       wave_direction_rad=math.radians(v.wave_direction_deg))


def build_world(cfg: ScenarioConfig, t0: float) -> World:
    """The simulated world of ``cfg``: every agent's plant and the Floater's motion."""
    x, y, psi = initial_states(cfg)
    names = [agent_node(i) for i in range(1, cfg.agents + 1)]
    return World(plant_params(cfg), names, x, y, psi, t0=t0, **floater_motion(cfg))


# One builder per node kind, shared by the one-process run (Swarm) and the processes of
# ``hsurf sim`` (hsurf/nodes.py), so that both run exactly the same services.


def emulator_services(cfg: ScenarioConfig, bus: Bus, clock: Clock, keys: Keys, world: World,
                      profile: ChannelProfile) -> tuple[EmulatorService, VehicleSimService]:
    rng = np.random.default_rng([cfg.seed, 1])
    emulator = EmulatorService(bus, clock, keys, world, profile, rng,
                               faults=FaultPlan(list(cfg.faults), seed=cfg.seed))
    vehicles = VehicleSimService(bus, clock, keys, world, state_rate_hz=cfg.vehicle.state_rate_hz,
                                 state_heartbeat_s=cfg.vehicle.state_heartbeat_s or None,
                                 truth_dt_s=cfg.output.trajectory_dt_s,
                                 depth_m=cfg.controller.depth_m)
    return emulator, vehicles


def floater_service(cfg: ScenarioConfig, bus: Bus, clock: Clock, keys: Keys,
                    profile: ChannelProfile, *, poll_every: int | None = None) -> FloaterService:
    """``poll_every``: a status poll slot every this many cycles, for a Floater on its own modem
    (its configuration's ``status_poll_every`` or its driver's); None: the scenario's
    ``scheduler.poll_every`` (0 by default: the emulator's ping answer carries the status)."""
    sc = scheduler_config(cfg, profile)
    if poll_every is not None:
        sc = dataclasses.replace(sc, poll_every=poll_every)
    if isinstance(clock, ScaledClock) and clock.scale > 1.0:
        # The host-side slack after a listen window is wall time (serial lines, process
        # wake-ups): on a clock running X times faster it is X times as many simulated seconds
        # (at time scale 2 a loaded machine's 0.1 s of wall slack lost half of the HIL pings).
        sc = dataclasses.replace(sc, answer_margin_s=sc.answer_margin_s * clock.scale)
    sched = TdmaScheduler(sc, capacity=auth_capacity(cfg))
    return FloaterService(bus, clock, keys, sched, mission=mission_of(cfg), **auth_options(cfg))


def agent_service(cfg: ScenarioConfig, bus: Bus, clock: Clock, keys: Keys, agent_id: int,
                  profile: ChannelProfile) -> AgentService:
    timing = ModemTiming(profile.data_airtime_s, profile.data_airtime_per_byte_s,
                         profile.sound_speed_mps)
    return AgentService(bus, clock, keys, agent_id, behaviour_params(cfg),
                        surge_n=cfg.controller.surge_n, depth_m=cfg.controller.depth_m,
                        timing=timing, tick_s=cfg.controller.tick_s, seed=cfg.seed,
                        **auth_options(cfg))


@dataclass
class Swarm:
    """Every service of one simulated scenario, wired to one bus and one clock."""

    cfg: ScenarioConfig
    bus: Bus
    clock: Clock
    world: World
    emulator: EmulatorService
    vehicles: VehicleSimService
    floater: FloaterService
    agents: list[AgentService]
    recorder: TruthRecorder

    @classmethod
    def build(cls, cfg: ScenarioConfig, bus: Bus, clock: Clock, *,
              truth_on_bus: bool = False) -> Swarm:
        """``truth_on_bus``: publish ``sim/truth/*`` on the bus too (a recorder or a dashboard
        on the same bus needs it); by default it goes straight to the run's own recorder."""
        keys = Keys(cfg.fleet)
        profile = get_profile(cfg.profile, **cfg.channel)
        world = build_world(cfg, clock.now())
        emulator, vehicles = emulator_services(cfg, bus, clock, keys, world, profile)
        recorder = TruthRecorder(bus, keys)
        if not truth_on_bus:
            vehicles.truth_sink = recorder.take_columns
        floater = floater_service(cfg, bus, clock, keys, profile)
        agents = [agent_service(cfg, bus, clock, keys, i, profile)
                  for i in range(1, cfg.agents + 1)]
        return cls(cfg, bus, clock, world, emulator, vehicles, floater, agents, recorder)

    def services(self) -> list[Any]:
        return [self.emulator, self.vehicles, *self.agents, self.floater]

    async def run(self, duration_s: float, progress: Any = None) -> None:
        tasks = [asyncio.create_task(self.recorder.run(), name="recorder")]
        for s in self.services():
            tasks.append(asyncio.create_task(s.run(), name=type(s).__name__))
        t_end = self.clock.now() + duration_s
        try:
            if progress is None:
                await self.clock.sleep_until(t_end)
            else:
                step = max(1.0, duration_s / 100)
                while (now := self.clock.now()) < t_end:
                    await self.clock.sleep_until(min(t_end, now + step))
                    progress(self.clock.now() - (t_end - duration_s))
            until_idle = getattr(asyncio.get_running_loop(), "until_idle", None)
            if until_idle is not None:  # lockstep order: the last instant runs to its end too
                await until_idle()
            else:
                # Services due at t_end too (e.g. the truth sample at t_end) run before the
                # stop, whatever order asyncio gives timers of equal time.
                for _ in range(3):
                    await asyncio.sleep(0)
            for t in tasks[1:]:
                if t.done() and t.exception() is not None:
                    raise t.exception()  # type: ignore[misc]
        finally:
            # Agents first: their ``finally`` puts thrust to zero.
            for s in reversed(self.services()):
                s.stop()
            await asyncio.gather(*tasks[1:], return_exceptions=True)
            self.recorder.drain()
            self.recorder.sub.close()
            await asyncio.gather(tasks[0], return_exceptions=True)

    def error_counts(self) -> dict[str, dict[str, int]]:
        out = {"emulator": dict(self.emulator.errors.counts),
               "vehicles": dict(self.vehicles.errors.counts),
               "floater": dict(self.floater.errors.counts)}
        for a in self.agents:
            out[a.node] = dict(a.errors.counts)
        return out


def paired_by_time(agent: dict[str, np.ndarray], floater: dict[str, np.ndarray]
                   ) -> tuple[np.ndarray, ...]:
    """The agent's ``t, x, y`` and the Floater's ``x, y`` at those same times.

    The two series are paired by time, not by index: a sample lost or late on a real bus (the
    distributed run records over Zenoh) would otherwise pair an agent with where the Floater was
    at another time. The Floater is linearly interpolated at each agent sample; agent samples
    outside the Floater's recorded span are left out. No Floater samples: a still Floater at 0.
    """
    t, x, y = agent["t"], agent["x"], agent["y"]
    ft = floater["t"]
    if len(ft) == 0:
        return t, x, y, np.zeros_like(t), np.zeros_like(t)
    order = np.argsort(ft, kind="stable")
    ft, fxs, fys = ft[order], floater["x"][order], floater["y"][order]
    keep = (t >= ft[0] - 1e-9) & (t <= ft[-1] + 1e-9)
    t, x, y = t[keep], x[keep], y[keep]
    return t, x, y, np.interp(t, ft, fxs), np.interp(t, ft, fys)


def compute_metrics(cfg: ScenarioConfig, rec: TruthRecorder) -> dict[str, Any]:
    """Per agent and for the run, from the true trajectory (Eqs. 16-22)."""
    from common.metrics import (
        aggregate_fencing,
        aggregate_milling,
        dips,
        milling_series,
        outside_summary,
        range_error,
    )

    shape = parse_shape(cfg.shape)
    fl = rec.arrays(FLOATER)
    per: dict[str, Any] = {}
    fencing = cfg.behaviour.endswith("fencing")
    all_dips = []
    series = []
    for i in range(1, cfg.agents + 1):
        node = agent_node(i)
        t, x, y, fx, fy = paired_by_time(rec.arrays(node), fl)
        if fencing:
            e = range_error(x, y, shape, fx, fy)
            per[node] = {**fencing_metrics(t, x, y, shape, fx, fy), **outside_summary(t, e)}
            all_dips.append(dips(t, e))
        else:
            per[node] = milling_metrics(t, x, y, shape, fx, fy)
            series.append(milling_series(t, x, y, shape, fx, fy))
    run = aggregate_fencing(list(per.values()), all_dips) if fencing else aggregate_milling(series)
    if fencing and per:  # unfinished excursions included (common.metrics.outside_summary)
        run["worst_excursion_m"] = max(a["worst_excursion_m"] for a in per.values())
        run["longest_outside_s"] = max(a["longest_outside_s"] for a in per.values())
    return {"behaviour": cfg.behaviour, "shape": cfg.shape, "agents": cfg.agents,
            "profile": cfg.profile, "seed": cfg.seed, "duration_s": cfg.duration_s,
            "range_rate": cfg.range_rate,
            "run": run, "per_agent": per}


def _node_order(nodes: Any) -> list[str]:
    return sorted(nodes, key=lambda n: (n != FLOATER, len(n), n))


def trajectory_csv(rec: TruthRecorder) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["t", "node", "x", "y", "psi", "u", "v"])
    nodes = rec._nodes
    if (rec.instants_only() and nodes == _node_order(nodes)
            and all(_PLAIN_NODE.fullmatch(n) for n in nodes)
            and all(a[0] < b[0] for a, b in itertools.pairwise(rec._instants))):
        # One-process truth, instants in time order, nodes in the file's order: the rows below
        # are already sorted by (t, node), the same lines without merging per node.
        agents = nodes[1:]
        fl = nodes[0]
        lines = []
        for t, f, xs, ys, psis, us, vs in rec._instants:
            ts = f"{t:.3f}"
            lines.append(f"{ts},{fl},{f[0]:.4f},{f[1]:.4f},{f[2]:.5f},{f[3]:.4f},{f[4]:.4f}\n")
            lines.extend([f"{ts},{n},{x:.4f},{y:.4f},{psi:.5f},{u:.4f},{v:.4f}\n"
                          for n, x, y, psi, u, v in zip(agents, xs, ys, psis, us, vs,
                                                        strict=True)])
        buf.writelines(lines)
        return buf.getvalue()
    merged: list[tuple[float, int, str, tuple[float, float, float, float, float, float]]] = []
    order = _node_order(rec.rows)
    for rank, node in enumerate(order):
        for row in rec.rows[node]:
            merged.append((row[0], rank, node, row))
    merged.sort(key=lambda r: (r[0], r[1]))
    if any(not _PLAIN_NODE.fullmatch(node) for node in order):  # csv's quoting, if ever needed
        for t, _rank, node, row in merged:
            w.writerow([f"{t:.3f}", node, f"{row[1]:.4f}", f"{row[2]:.4f}", f"{row[3]:.5f}",
                        f"{row[4]:.4f}", f"{row[5]:.4f}"])
        return buf.getvalue()
    # Node names that csv writes as they are (no quoting): the same lines, formatted at once.
    buf.writelines([f"{t:.3f},{node},{row[1]:.4f},{row[2]:.4f},{row[3]:.5f},{row[4]:.4f},"
                    f"{row[5]:.4f}\n" for t, _rank, node, row in merged])
    return buf.getvalue()


_PLAIN_NODE = re.compile(r"[A-Za-z0-9_.-]+")


def failsafe_time_s(log: list[tuple[float, str, str | None]], t_end: float) -> float:
    """Seconds an agent spent in ``failsafe`` from its transition log (open at the end: until
    ``t_end``)."""
    total, since = 0.0, None
    for t, state, _why in log:
        if state == "failsafe" and since is None:
            since = t
        elif state != "failsafe" and since is not None:
            total += t - since
            since = None
    if since is not None:
        total += max(0.0, t_end - since)
    return total


@dataclass
class RunResult:
    metrics: dict[str, Any]
    out_dir: Path | None
    swarm: Swarm


ORDERS = ("lockstep", "asyncio")


def in_process(order: str = "lockstep") -> tuple[VirtualTimeLoop, InProcessBus]:
    """The event loop and bus of a one-process run, in ``order``:

    * ``lockstep`` (the default): the order of events of the distributed lockstep run
      (``common.lockstep.LockstepOrderBus`` on a ``LockstepOrderLoop``), so ``hsurf run`` and
      ``hsurf sim`` write the same files; timers run at their exact time, ties in the order
      scheduled, so nothing else in the loop (an idle task, an observer on the bus) changes it;
    * ``asyncio``: asyncio's order of one instant (its timer heap, timers within 1 ns together),
      the order of every one-process result before lockstep became the default; the run then
      depends on which other tasks and timers share the loop."""
    if order == "lockstep":
        from common.lockstep import LockstepOrderBus, LockstepOrderLoop

        ls = LockstepOrderLoop(0.0)
        ls.bus = LockstepOrderBus()
        return ls, ls.bus
    if order == "asyncio":
        return VirtualTimeLoop(0.0), InProcessBus()
    raise ValueError(f"order {order!r}: expected one of {', '.join(ORDERS)}")


def run_scenario(cfg: ScenarioConfig, out_dir: str | Path | None = None,
                 progress: Any = None, figure: bool | None = None,
                 order: str = "lockstep", drawer: Any = None) -> RunResult:
    """Run ``cfg`` under virtual time; write metrics.json, trajectory.csv and figure.png.

    ``order``: see :func:`in_process` (by default that of ``hsurf sim``, which then writes the
    same files). ``drawer``: a :class:`hsurf.figure_process.FigureProcess` started for ``cfg``
    to draw the figure (else it is drawn here)."""
    loop, bus = in_process(order)
    clock = VirtualClock(loop)
    swarm = Swarm.build(cfg, bus, clock)
    run_on(loop, swarm.run(cfg.duration_s, progress))
    return results(cfg, swarm, out_dir, figure, drawer)


def results(cfg: ScenarioConfig, swarm: Swarm, out_dir: str | Path | None = None,
            figure: bool | None = None, drawer: Any = None) -> RunResult:
    """The metrics of a finished one-process run, and its files if ``out_dir``."""
    metrics = compute_metrics(cfg, swarm.recorder)
    metrics["counters"] = {
        "broadcasts": swarm.floater.broadcasts,
        "ranges": swarm.floater.ranges,
        "ping_timeouts": swarm.floater.scheduler.timeouts,
        "channel": dict(sorted(swarm.emulator.medium.counters.items())),
        "range_updates_per_agent": {a.node: a.updates for a in swarm.agents},
        "doppler_updates_per_agent": {a.node: a.doppler_updates for a in swarm.agents},
        "undated_entries_per_agent": {a.node: a.undated for a in swarm.agents},
        "bus_messages": getattr(swarm.bus, "published", None),
        "schedule": swarm.floater.scheduler.snapshot(cfg.duration_s),
        "errors": swarm.error_counts(),
        "faults": dict(sorted(swarm.emulator.faults.counters.items())),
        "failsafe_entries_per_agent": {a.node: dict(a.failsafe_entries) for a in swarm.agents},
        "failsafe_time_s_per_agent": {a.node: failsafe_time_s(a.failsafe_log, cfg.duration_s)
                                      for a in swarm.agents},
        "failsafe_timeout_s_per_agent": {a.node: a.failsafe_timeout() for a in swarm.agents},
    }
    out = None
    if out_dir is not None:
        out = write_results(cfg, Path(out_dir), metrics, swarm.recorder,
                            cfg.output.figure if figure is None else figure, drawer)
    return RunResult(metrics, out, swarm)


def write_results(cfg: ScenarioConfig, out: Path, metrics: dict[str, Any], rec: TruthRecorder,
                  figure: bool, drawer: Any = None) -> Path:
    """metrics.json, trajectory.csv, scenario.json (fleet key redacted) and figure.png.

    Each file is written whole (temporary file + rename) and metrics.json last, after the
    previous run's is removed: a folder with a metrics.json holds one whole run (``hsurf sim``
    marks one that ended early ``distributed.complete: false``, with its reason). With a
    ``drawer`` (:class:`hsurf.figure_process.FigureProcess`) the figure is drawn by its process
    while the other files are written."""
    from common.files import write_atomic

    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").unlink(missing_ok=True)
    if figure and drawer is not None:
        from hsurf.figure_process import tracks_of

        drawer.draw(tracks_of(rec), metrics["run"], out / "figure.png")
    write_atomic(out / "trajectory.csv", trajectory_csv(rec))
    write_atomic(out / "scenario.json",
                 json.dumps(cfg.redacted_dict(), indent=2, sort_keys=True) + "\n")
    if figure and drawer is not None:
        drawer.wait()
    elif figure:
        from hsurf.figures import run_figure

        run_figure(cfg, rec, metrics, out / "figure.png")
    write_atomic(out / "metrics.json", json.dumps(metrics, indent=2, sort_keys=True) + "\n")
    return out
