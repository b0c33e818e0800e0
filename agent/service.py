"""An agent's controller service: the paper's behaviours over its own modem and vehicle link.

The controller sees only what a real agent sees: its own modem events (``modem/agent<N>/rx/*``)
and its own heading and depth (``vehicle/agent<N>/state``). It never subscribes to simulation
truth. From each broadcast it takes its own entry (range, range rate, age) and time-stamps the
range with when it was *measured*: the broadcast's reception time minus its airtime, minus the
propagation time r/c, minus the entry's age. The range rate is paired with the heading the agent
actually had between its previous and this measurement (its own heading history), which is what
Eq. 5 assumes.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from agent.controllers import (
    Controller,
    HebFencing,
    HebMilling,
    InsideBehaviour,
    KeepHeading,
    RandomTurns,
    RangeUpdate,
    RvbFencing,
    RvbFencingTurnBack,
    RvbMilling,
)
from agent.failsafe import CycleWatch
from agent.heading_history import HeadingHistory
from agent.range_rate import RangeTrack, RateNoise
from common import acoustic, auth
from common import messages as m
from common.bus import Bus, BusClosed, Sample
from common.clock import Clock
from common.keys import Keys, agent_node
from common.service import ErrorLog, Stopper, next_sample
from common.shapes import Circle, Shape, ShapeError, parse_shape

log = logging.getLogger("hsurf.agent")

STATES = ("idle", "running", "stopped", "aborted", "failsafe")
FAILSAFE_ACTIONS = ("surface", "stop")  # thrust off and surface / thrust off, hold depth
ABORT_CONSECUTIVE = 2  # ranges in a row beyond abort_radius_m: one outlier does not surface it


@dataclass(frozen=True)
class BehaviourParams:
    behaviour: str = "heb-fencing"
    shape: str = "circle:30"
    direction: int = 1
    k_deg_per_m: float = 20.0
    k_rate_deg_s: float = 0.0
    dpsi_deg: float = 20.0
    rvb_fencing: str = "turn-back"  # or "paper": Alg. 1 as written (agent/controllers.py)
    escalate_after: int = 4
    fence_guard: bool = True  # fencing: dead-reckon between ranges (agent/controllers.py)
    window: int = 5
    max_correction_deg: float = 90.0
    inside: str = "random-turns"
    inside_period_s: float = 10.0
    estimator_fallback: str = "speed-prior"
    predict: bool = False
    track: bool = False  # HEB Milling: propagate (r, theta) between updates, act every tick
    milling_start: str = "fit"  # HEB Milling tracker start: fit | loiter (agent/controllers.py)
    speed_mps: float | None = None  # the agent's speed model (HEB Milling, fence guard)
    surge_n: float = 0.5  # the surge force it cruises at (Table 3: f_x)
    # (mass kg, X_u, X_uu, heading slew rad/s): its surge model (Eqs. 13-14) and Eq. 12
    hull: tuple[float, float, float, float] | None = None
    start_surge_n: float = 0.05  # HEB Milling, milling_start = "slow": the loiter's force
    range_rate: str = "differenced"  # differenced | doppler | fused (agent/range_rate.py)
    carry_range: bool = True  # doppler/fused: carry the own range forward by the Doppler
    doppler_bias: bool = True  # fused: estimate a Doppler bias online from the ranges
    doppler_gate_mps: float = 1.0  # a Doppler speed beyond this is an outlier (not used)
    rate_noise: RateNoise = field(default_factory=RateNoise)  # modem noise, for fused weights
    max_theta_std_deg: float | None = None  # HEB: noise-aware conditioning test (estimator)
    # Failsafes (docs/reliability.md): no valid own range for max(failsafe_timeout_s,
    # failsafe_cycles * the TDMA cycle the agent learns, agent/failsafe.py) -> state "failsafe"
    # (timeout None: off; cycles 0: the fixed timeout); a range beyond abort_radius_m ->
    # "failsafe" latched until an operator start.
    failsafe_timeout_s: float | None = 30.0
    failsafe_cycles: float = 4.0
    failsafe_heard_cycles: float = 16.0  # ... while broadcasts are still heard (failsafe.py)
    failsafe_action: str = "surface"
    abort_radius_m: float | None = None


@dataclass(frozen=True)
class ModemTiming:
    """What the agent knows of its modem, to date a broadcast's content."""

    data_airtime_s: float = 1.0
    data_airtime_per_byte_s: float = 0.0
    sound_speed_mps: float = 1500.0

    def airtime(self, nbytes: int) -> float:
        return self.data_airtime_s + self.data_airtime_per_byte_s * nbytes


def build_controller(p: BehaviourParams, rng: np.random.Generator) -> Controller:
    shape: Shape = parse_shape(p.shape)
    inside: InsideBehaviour
    if p.inside == "keep-heading":
        inside = KeepHeading()
    else:
        inside = RandomTurns(period_s=p.inside_period_s, rng=rng)
    if p.behaviour == "heb-fencing":
        return HebFencing(shape, window=p.window, inside=inside,
                          estimator_fallback=p.estimator_fallback,
                          max_theta_std_deg=p.max_theta_std_deg, guard=p.fence_guard,
                          speed_mps=p.speed_mps)
    if p.behaviour == "heb-milling":
        return HebMilling(shape, direction=p.direction, k_deg_per_m=p.k_deg_per_m,
                          window=p.window, max_correction_deg=p.max_correction_deg,
                          estimator_fallback=p.estimator_fallback, predict=p.predict,
                          max_theta_std_deg=p.max_theta_std_deg, track=p.track,
                          range_var_m2=p.rate_noise.range_var(),
                          speed_mps=p.speed_mps if p.track else None,
                          start=p.milling_start, surge_n=p.surge_n, hull=p.hull,
                          start_surge_n=p.start_surge_n)
    if not isinstance(shape, Circle):
        raise ShapeError(f"{p.behaviour} needs a circle (RVB is range-only), got {p.shape!r}")
    if p.behaviour == "rvb-fencing" and p.rvb_fencing == "paper":
        return RvbFencing(shape.radius, dpsi_deg=p.dpsi_deg, inside=inside)
    if p.behaviour == "rvb-fencing":
        return RvbFencingTurnBack(shape.radius, dpsi_deg=p.dpsi_deg, inside=inside,
                                  escalate_after=p.escalate_after, guard=p.fence_guard,
                                  speed_mps=p.speed_mps)
    if p.behaviour == "rvb-milling":
        return RvbMilling(shape.radius, direction=p.direction, k_deg_per_m=p.k_deg_per_m,
                          k_rate_deg_s=p.k_rate_deg_s, max_correction_deg=p.max_correction_deg)
    raise ValueError(f"behaviour {p.behaviour!r} unknown: allowed {acoustic.BEHAVIOURS}")


class AgentService:
    def __init__(
        self,
        bus: Bus,
        clock: Clock,
        keys: Keys,
        agent_id: int,
        params: BehaviourParams,
        *,
        surge_n: float = 0.5,
        depth_m: float = 1.0,
        timing: ModemTiming | None = None,
        tick_s: float = 1.0,
        autostart: bool = True,
        seed: int = 0,
        auth_mode: str = "off",
        auth_key: bytes | None = None,
    ) -> None:
        self.bus, self.clock, self.keys = bus, clock, keys
        # Authenticated broadcasts (common/auth.py): with a key, commands are obeyed only from
        # authenticated broadcasts; with mode "all", plain broadcasts are not used at all.
        self.auth_mode = auth_mode if auth_key else "off"
        self.auth_key = auth_key
        self.auth_counter: int | None = None
        self.auth_rejected: dict[str, int] = {}
        self.agent_id = agent_id
        self.node = agent_node(agent_id)
        self.params = params
        self.surge_n = surge_n
        self.depth_m = depth_m
        self.timing = timing or ModemTiming()
        self.tick_s = tick_s
        self.rng = np.random.default_rng([seed, agent_id])
        self.controller = build_controller(params, self.rng)
        self.state = "running" if autostart else "idle"
        self.history = HeadingHistory()
        self.heading: float | None = None
        self.heading_cmd: float | None = None
        self.cmd_seq = 0
        self.errors = ErrorLog(self.node)
        self.stopper = Stopper()
        self.updates = 0
        self.doppler_updates = 0
        self.undated = 0
        self.track = RangeTrack(params.rate_noise, kalman=params.range_rate == "fused",
                                carry=params.carry_range,
                                estimate_bias=params.range_rate == "fused" and params.doppler_bias)
        self.doppler_rejected = 0  # Doppler speeds beyond doppler_gate_mps
        self._last_seq: int | None = None
        self._last_tm: float | None = None
        self._last_out: bool | None = None
        self._last_theta: float | None = None
        self.failsafe: str | None = None  # why the agent is in "failsafe": no_range | abort_radius
        self.failsafe_entries: dict[str, int] = {"no_range": 0, "abort_radius": 0}
        self.failsafe_log: list[tuple[float, str, str | None]] = []  # (t, new state, reason)
        self._last_valid_t: float | None = None  # clock time of the last valid own range
        self._beyond = 0  # consecutive own ranges beyond abort_radius_m
        self.cycle = CycleWatch(agent_id)  # the TDMA cycle this agent lives in (failsafe)
        self._k_bcast = keys.modem_rx(self.node, "broadcast")
        self._k_state = keys.vehicle_state(self.node)
        self._k_cmd = keys.vehicle_cmd(self.node)
        self._k_reply = keys.modem_tx(self.node, "reply")
        self._k_tel = keys.agent_telemetry(self.node)

    # -- outputs ------------------------------------------------------------------------------
    def _thrust(self) -> float:
        if self.state != "running":
            return 0.0
        # A controller may ask for less (HEB Milling's slow start, agent/controllers.py)
        want = getattr(self.controller, "surge_request", None)
        return self.surge_n if want is None else float(want)

    def _send_vehicle(self) -> None:
        heading = self.heading_cmd if self.heading_cmd is not None else (self.heading or 0.0)
        surface = self.state == "aborted" or (
            self.state == "failsafe" and (self.params.failsafe_action == "surface"
                                          or self.failsafe == "abort_radius"))
        depth = 0.0 if surface else self.depth_m
        cmd = m.VehicleCommand(t=self.clock.now(), surge_n=self._thrust(),
                               heading_rad=heading % (2 * math.pi), depth_m=depth)
        self.bus.publish(self._k_cmd, cmd)

    def _send_status(self) -> None:
        flags = (1 if self._last_theta is not None else 0) | (2 if self._last_out else 0)
        st = acoustic.StatusReply(
            behaviour=self.params.behaviour, state=self.state, cmd_seq=self.cmd_seq,
            heading_rad=(self.heading or 0.0) % (2 * math.pi), depth_m=self.depth_m, flags=flags,
        )
        self.bus.publish(self._k_reply, m.ReplyPayload(payload=acoustic.encode_status(st),
                                                       t=self.clock.now()))

    # -- inputs -------------------------------------------------------------------------------
    def _on_state(self, sample: Sample) -> None:
        try:
            st = m.take(m.VehicleState, sample, self._k_state)
        except m.MessageError as e:
            self.errors.record("bad_vehicle_state", self._k_state, e)
            return
        self.heading = st.heading_rad
        self.history.add(st.t, st.heading_rad)
        if self.heading_cmd is None:
            self.heading_cmd = st.heading_rad  # hold the heading we start with

    def apply_command(self, cmd: acoustic.Command) -> None:
        if cmd.seq == self.cmd_seq:
            return  # repeated in later broadcasts
        if cmd.op == "start":
            self.state = "running"
            self.failsafe = None
            self._last_valid_t = self.clock.now()  # a fresh failsafe timeout from the start
        elif cmd.op == "stop":
            self.state = "stopped"
            self.failsafe = None
        elif cmd.op == "abort":
            self.state = "aborted"
            self.failsafe = None
        elif cmd.op in ("set_behaviour", "set_shape"):
            p = self.params
            if cmd.op == "set_behaviour" and cmd.behaviour is not None:
                p = dataclasses.replace(p, behaviour=cmd.behaviour, direction=cmd.direction,
                                        k_deg_per_m=cmd.k_deg_per_m, k_rate_deg_s=cmd.k_rate_deg_s,
                                        dpsi_deg=cmd.dpsi_deg)
            elif cmd.op == "set_shape" and cmd.shape is not None:
                spec = f"{cmd.shape}:{cmd.a_m:g}" if cmd.shape in ("circle", "square") else (
                    f"{cmd.shape}:{cmd.a_m:g},{cmd.b_m:g}")
                p = dataclasses.replace(p, shape=spec)
            try:
                self.controller = build_controller(p, self.rng)
                self.params = p
            except (ShapeError, ValueError) as e:
                self.errors.record("refused_command", self._k_bcast, e)
                return
        self.cmd_seq = cmd.seq
        self._send_vehicle()
        self._send_status()

    def _on_broadcast(self, sample: Sample) -> None:
        try:
            ev = m.take(m.BroadcastEvent, sample, self._k_bcast)
            sealed = auth.is_authenticated(ev.payload)
            pkt = self._open(ev.payload) if sealed else acoustic.decode(ev.payload)
        except (m.MessageError, acoustic.AcousticCodecError) as e:
            self.errors.record("bad_broadcast", self._k_bcast, e)
            return
        if pkt is None:
            return  # rejected by authentication, counted
        if not isinstance(pkt, acoustic.Broadcast):
            self.errors.record("unexpected_packet", self._k_bcast, type(pkt).__name__)
            return
        if self.auth_mode != "off" and not sealed:
            if self.auth_mode == "all":
                self._reject("unauthenticated")
                return
            if pkt.command is not None:
                self._reject("unauthenticated_command")  # the ranges are still used
                pkt = dataclasses.replace(pkt, command=None)
        self.cycle.on_broadcast(self.clock.now(), [e.agent_id for e in pkt.entries])
        if pkt.command is not None and pkt.command.target in (0, self.agent_id):
            self.apply_command(pkt.command)
        mine = next((e for e in pkt.entries if e.agent_id == self.agent_id), None)
        if self.params.range_rate != "differenced":
            self._on_broadcast_doppler(ev, mine)
            return
        if mine is None:
            return
        own = self._new_own(ev, mine)
        if own is None:
            return
        tm, t_prev = own
        paired = None
        interval = None
        if t_prev is not None:
            paired = self.history.mean_between(t_prev, tm)
            interval = tm - t_prev
        if self.state != "running":
            return
        self._act(RangeUpdate(
            t=tm, range_m=mine.range_m, range_rate_mps=mine.range_rate_mps,
            heading_rad=paired, current_heading_rad=self._current(), t_now=self.clock.now(),
            rate_interval_s=interval,
        ), tm)

    def _bad_key(self, key: str) -> None:
        """A sample on none of the inbox keys (a wildcard or foreign key): counted, ignored."""
        self.errors.record("bad_key", key, self.keys.refusal(key, (self._k_bcast, self._k_state)))

    def _reject(self, reason: str) -> None:
        self.auth_rejected[reason] = self.auth_rejected.get(reason, 0) + 1
        self.errors.record("auth_rejected", self._k_bcast, reason)

    def _open(self, payload: bytes) -> acoustic.Broadcast | None:
        if self.auth_key is None:
            self._reject("no_key")
            return None
        try:
            pkt, counter = auth.open_packet(payload, self.auth_key, self.keys.fleet,
                                            self.auth_counter)
        except auth.AuthError as e:
            self._reject(e.reason)
            return None
        self.auth_counter = counter
        return pkt

    def _current(self) -> float:
        return self.heading if self.heading is not None else 0.0

    def _new_own(self, ev: m.BroadcastEvent,
                 mine: acoustic.BroadcastEntry) -> tuple[float, float | None] | None:
        """Date the own entry; None if it is not a new measurement. Returns ``(t_measured,
        t_previous)``, ``t_previous`` only when the entry's rate spans two consecutive ones.

        An entry whose age saturated (12.7 s or more, a swarm whose cycle is longer than that)
        cannot be dated: it is a repeat of a measurement this agent already had from the fresh
        broadcast after its ping, or, if that one was lost, unusable (counted in ``undated``).
        """
        if mine.age_s >= acoustic.AGE_SATURATED_S - 1e-9:
            if mine.seq != self._last_seq:
                self.undated += 1
            return None
        tm = (ev.t - self.timing.airtime(len(ev.payload))
              - mine.range_m / self.timing.sound_speed_mps - mine.age_s)
        if self._last_tm is not None:
            if mine.seq == self._last_seq and abs(tm - self._last_tm) < 1.0:
                return None  # the same measurement, broadcast again
            if tm <= self._last_tm:
                return None
        consecutive = (
            self._last_seq is not None and self._last_tm is not None
            and (mine.seq - self._last_seq) % 4 == 1
        )
        t_prev = self._last_tm if consecutive and mine.range_rate_mps is not None else None
        self._last_seq, self._last_tm = mine.seq, tm
        self.updates += 1
        self._on_valid_range(mine.range_m)
        return tm, t_prev

    def _on_broadcast_doppler(self, ev: m.BroadcastEvent,
                              mine: acoustic.BroadcastEntry | None) -> None:
        """``doppler`` / ``fused`` range rate: one update per broadcast heard (agent/range_rate).

        The pair is (the Doppler radial speed the modem measured on this broadcast, the heading
        at reception); ``fused`` adds the differenced pair of a new own range, both weighted by
        their inverse variances. The range is the own range carried to the reception time.
        """
        pairs: list[tuple[float, float, float]] = []
        times: list[float] = []  # the time of each pair (controllers.RangeUpdate.pair_times)
        noise = self.params.rate_noise
        own_range: tuple[float, float] | None = None
        if mine is not None and (own := self._new_own(ev, mine)) is not None:
            tm, t_prev = own
            own_range = (tm, mine.range_m)
            self.track.on_range(tm, mine.range_m)
            if self.params.range_rate == "fused" and t_prev is not None:
                assert mine.range_rate_mps is not None
                res = self.history.resultant_between(t_prev, tm)
                if res is not None and res[1] > 0.2:  # a pair taken across a U-turn says little
                    psi_bar, length = res
                    pairs.append((mine.range_rate_mps / length, psi_bar,
                                  noise.differenced_weight(tm - t_prev, length)))
                    times.append(0.5 * (t_prev + tm))
        psi_rx = self.history.at(ev.t)
        d = ev.doppler_mps
        if d is not None and abs(d) > self.params.doppler_gate_mps:
            self.doppler_rejected += 1  # faster than the agent and the Floater can go
            d = None
        if d is not None and psi_rx is not None:
            self.track.on_doppler(ev.t, d)
            d -= self.track.bias  # fused: the bias the ranges show (0 otherwise)
            pairs.append((d, psi_rx, noise.doppler_weight()))
            times.append(ev.t)
            self.doppler_updates += 1
        r = self.track.range_at(ev.t)
        if r is None or self.state != "running" or not pairs:
            return
        self._act(RangeUpdate(
            t=ev.t, range_m=r, range_rate_mps=d, heading_rad=psi_rx,
            current_heading_rad=self._current(), t_now=self.clock.now(), pairs=tuple(pairs),
            carried=True, own_range=own_range, pair_times=tuple(times),
        ), self.track.t_anchor if self.track.t_anchor is not None else ev.t)

    def _act(self, upd: RangeUpdate, t_range: float) -> None:
        now = self.clock.now()
        out = self.controller.on_range(upd)
        self._last_out = out.outside
        self._last_theta = out.theta_rad
        if out.heading_cmd_rad is not None:
            self.heading_cmd = out.heading_cmd_rad % (2 * math.pi)
            self._send_vehicle()
        # Telemetry: built only if someone listens (publish_lazy calls this at once).
        self.bus.publish_lazy(self._k_tel, lambda: m.AgentTelemetry(
            t=now, behaviour=self.params.behaviour, state=self.state, range_m=upd.range_m,
            range_rate_mps=upd.range_rate_mps, range_age_s=now - t_range,
            theta_rad=out.theta_rad, heading_cmd_rad=self.heading_cmd, heading_rad=self.heading,
            outside=out.outside, cmd_seq=self.cmd_seq, errors=self.errors.total,
            failsafe=self.failsafe,
        ))
        self._send_status()

    # -- failsafes ----------------------------------------------------------------------------
    def _enter_failsafe(self, reason: str) -> None:
        if self.state == "failsafe" and self.failsafe == reason:
            return
        log.warning("%s: failsafe (%s), action %s", self.node, reason,
                    "surface" if reason == "abort_radius" else self.params.failsafe_action)
        self.state, self.failsafe = "failsafe", reason
        self.failsafe_entries[reason] += 1
        self.failsafe_log.append((self.clock.now(), "failsafe", reason))
        self._send_vehicle()
        self._send_status()
        self._send_failsafe_telemetry()

    def _on_valid_range(self, range_m: float) -> None:
        self._last_valid_t = self.clock.now()
        self.cycle.on_own_range(self._last_valid_t)
        r_abort = self.params.abort_radius_m
        self._beyond = self._beyond + 1 if r_abort is not None and range_m > r_abort else 0
        if self._beyond >= ABORT_CONSECUTIVE and self.state in ("running", "failsafe"):
            self._enter_failsafe("abort_radius")  # latched: only an operator start resumes
        elif self.state == "failsafe" and self.failsafe == "no_range":
            log.info("%s: ranging back, resuming", self.node)
            self.state, self.failsafe = "running", None
            # The vehicle stopped (thrust off) meanwhile: a controller that carries the agent's
            # state by its speed model (HEB Milling's tracker) would have it far off.
            tracker = getattr(self.controller, "tracker", None)
            if tracker is not None:
                tracker.clear()
            self.failsafe_log.append((self.clock.now(), "running", None))
            self._send_vehicle()
            self._send_status()

    def failsafe_timeout(self) -> float | None:
        """The no-range timeout now: the floor, or that many cycles of the learned TDMA cycle."""
        floor = self.params.failsafe_timeout_s
        if floor is None:
            return None
        timeout = self.cycle.timeout_s(floor, self.params.failsafe_cycles)
        heard = self.params.failsafe_heard_cycles
        if heard > self.params.failsafe_cycles and self.cycle.heard_within(self.clock.now(),
                                                                           timeout):
            # The Floater is there, this agent is not being ranged (agent/failsafe.py).
            return self.cycle.timeout_s(floor, heard)
        return timeout

    def _check_failsafe(self) -> None:
        timeout = self.failsafe_timeout()
        now = self.clock.now()
        if self._last_valid_t is None:
            self._last_valid_t = now
        if timeout is not None and self.state == "running" and now - self._last_valid_t > timeout:
            self._enter_failsafe("no_range")
        elif self.state == "failsafe":
            self._send_failsafe_telemetry()

    def _send_failsafe_telemetry(self) -> None:
        now = self.clock.now()
        age = None if self._last_valid_t is None else now - self._last_valid_t
        tel = m.AgentTelemetry(
            t=now, behaviour=self.params.behaviour, state=self.state, range_age_s=age,
            heading_cmd_rad=self.heading_cmd, heading_rad=self.heading, cmd_seq=self.cmd_seq,
            errors=self.errors.total, failsafe=self.failsafe,
        )
        self.bus.publish(self._k_tel, tel)

    def _on_tick(self) -> None:
        self._check_failsafe()
        if self.state == "running" and self.heading is not None:
            new = self.controller.on_tick(self.clock.now(), self.heading)
            if new is not None:
                self.heading_cmd = new % (2 * math.pi)
        self._send_vehicle()  # also the heartbeat the low-level controller expects

    async def run(self) -> None:
        sub = self.stopper.track(self.bus.subscribe([self._k_bcast, self._k_state]))
        # The vehicle state is only recorded (heading, heading history) and read when the agent
        # acts, on a broadcast or its tick: queued without waking it, taken in order before
        # whatever wakes it (common/bus.py, set_quiet).
        sub.set_quiet([self._k_state])
        self._send_status()
        next_tick = self.clock.now()
        try:
            while True:
                try:
                    sample = await next_sample(sub, self.clock, next_tick)
                except BusClosed:
                    return
                if sample is None:
                    self._on_tick()
                    next_tick += self.tick_s
                    continue
                # This sample and whatever else is queued, in order (a queued sample always
                # comes before the tick: get_timeout returns it first), without a wait each.
                k_state, k_bcast = self._k_state, self._k_bcast
                while sample is not None:
                    if sample.key == k_state:
                        self._on_state(sample)
                    elif sample.key == k_bcast:
                        self._on_broadcast(sample)
                    else:  # a wildcard or foreign key (Zenoh delivers those as written)
                        self._bad_key(sample.key)
                    sample = sub.get_nowait()
        finally:
            # Thrust to zero first, whatever stopped us.
            self.state = "stopped" if self.state == "running" else self.state
            self._send_vehicle()
            sub.close()

    def stop(self) -> None:
        self.stopper.stop()
