"""The four boundary behaviours of the paper, as pure event-driven state machines.

* :class:`RvbFencing` - Alg. 1 (range-only fencing, circle around the Floater).
* :class:`RvbMilling` - Alg. 2, Eqs. 1-4 (range-only milling on a circle).
* :class:`HebFencing` - Alg. 3 (bearing estimate, Eqs. 5-9, any star-shaped boundary).
* :class:`HebMilling` - Alg. 4, Eq. 11 (bearing estimate, any path with R_d and psi_d).

No I/O and no clock: the agent service calls ``on_range`` for every new range it gets (from the
Floater's broadcast), ``on_tick`` periodically (1 s), and sends a returned heading command to the
vehicle. Time is explicit in every call.

Conventions: x north, y east, radians, compass headings (clockwise from north) in [0, 2pi);
``theta`` is the agent's bearing as seen from the Floater, so the range rate (positive moving
away) is ``u cos(theta - psi)`` (Eq. 5). ``D = +1`` mills clockwise (increasing theta), ``-1``
counter-clockwise. Gains are given in degrees (as in the paper) and converted once.

Common rules for all controllers:

* An update whose ``t`` is not later than the last one processed (a repeated broadcast of the
  same measurement) or whose range is not finite is ignored: the output repeats the last
  ``outside``/``theta`` with ``heading_cmd_rad=None``. Each range is used once.
* ``ControlOutput.heading_cmd_rad = None`` means "keep the current command".
* The controller remembers the last command it issued; that is the ``current_cmd`` handed to the
  in-boundary behaviour and the base of the Eq. 4 increment.
"""

from __future__ import annotations

import inspect
import math
from collections import deque
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from agent.estimator import (
    BearingEstimator,
    DeadReckoning,
    Estimate,
    PolarTracker,
    SurgeModel,
    slew_mean_heading,
)
from common.angles import wrap_2pi, wrap_pi

__all__ = [
    "BEHAVIOURS",
    "ControlOutput",
    "Controller",
    "HebFencing",
    "HebMilling",
    "InsideBehaviour",
    "KeepHeading",
    "PathShape",
    "RandomTurns",
    "RangeUpdate",
    "RvbFencing",
    "RvbFencingTurnBack",
    "RvbMilling",
    "make_controller",
]

_TAU = 2.0 * math.pi


def _same_angle(a: float | None, b: float | None) -> bool:
    if a is None or b is None:
        return a is b
    return abs(wrap_pi(a - b)) < 1e-12


# ----------------------------------------------------------------------------- interfaces


@runtime_checkable
class PathShape(Protocol):
    """Boundary or path in polar form around the Floater (Table 1)."""

    def r_d(self, theta: float) -> float: ...

    def psi_d(self, theta: float, direction: int = 1) -> float: ...


@dataclass(frozen=True)
class RangeUpdate:
    """One new range for this agent, as the controller sees it.

    ``t``: when the range was *measured* (not when the broadcast arrived). ``range_rate_mps``:
    u_r (positive moving away), None if unknown (first range, or across a gap). ``heading_rad``:
    the mean heading the agent had while that range change happened (from its own heading
    history), None if unknown. ``current_heading_rad``: the IMU heading now (psi_IMU).
    """

    t: float
    range_m: float
    range_rate_mps: float | None
    heading_rad: float | None
    current_heading_rad: float
    t_now: float | None = None  # when the controller acts (for prediction; None: unknown)
    rate_interval_s: float | None = None  # span of the range-rate difference, if known
    # HEB only: (u_r, psi, weight) pairs to add instead of (range_rate_mps, heading_rad), e.g.
    # a Doppler and a differenced pair with inverse-variance weights (agent/range_rate.py).
    pairs: tuple[tuple[float, float, float], ...] | None = None
    # Doppler / fused range rate (agent/range_rate.py): ``range_m`` is the own range carried to
    # ``t`` by the integrated Doppler, not a measurement at ``t`` (``carried``); ``own_range`` is
    # ``(t_m, r_m)`` of the new own range this update brings, if it brings one. An estimator
    # that takes ranges as measurements takes only these: a carried range repeats the last own
    # range plus the Doppler it already gets as pairs, with errors that grow and are correlated.
    carried: bool = False
    own_range: tuple[float, float] | None = None
    # The time each of ``pairs`` belongs to (None: all at ``t``): a Doppler at its reception, a
    # differenced rate at the middle of its interval (a cycle: 32 s with 30 agents).
    pair_times: tuple[float, ...] | None = None

    def measured(self) -> tuple[float, float] | None:
        """The range measured by this update, ``(t_m, r_m)``, if any."""
        return self.own_range if self.carried else (self.t, self.range_m)


@dataclass(frozen=True)
class ControlOutput:
    """``heading_cmd_rad``: new absolute heading command, None = keep the current command.
    ``outside``: beyond the boundary / path (None = not known yet). ``theta_rad``: HEB bearing
    estimate (None for RVB or before the first estimate)."""

    heading_cmd_rad: float | None
    outside: bool | None
    theta_rad: float | None


class InsideBehaviour(Protocol):
    """What to do inside the fence (Alg. 1/3 "execute any desired in-boundary commands")."""

    def command(
        self, t: float, current_cmd: float | None, current_heading: float
    ) -> float | None: ...


class Controller(Protocol):
    name: str

    def on_range(self, ev: RangeUpdate) -> ControlOutput: ...

    def on_tick(self, t: float, current_heading: float) -> float | None: ...

    def reset(self) -> None: ...


# ----------------------------------------------------------------------------- in-boundary


class KeepHeading:
    """Keep the last heading command (the paper's pool tests): returns ``current_cmd``."""

    def command(self, t: float, current_cmd: float | None, current_heading: float) -> float | None:
        return current_cmd

    def reset(self) -> None:
        pass


class RandomTurns:
    """Every ``period_s`` pick a new heading uniformly in [0, 2pi) (seeded, reproducible).

    For simulations, where the paper does not say what the agents did inside the fence. The
    first call picks a heading; later calls keep ``current_cmd`` until ``period_s`` has passed.
    Randomness: the given ``rng`` (numpy Generator, shared with the caller) or, without one, a
    ``numpy.random.default_rng(seed)`` that ``reset()`` re-creates (same sequence again).
    """

    def __init__(
        self,
        period_s: float = 30.0,
        seed: int | None = 0,
        rng: np.random.Generator | None = None,
    ) -> None:
        _check_positive("period_s", period_s)
        self.period_s = float(period_s)
        self.seed = seed
        self._own_rng = rng is None
        self._rng = rng if rng is not None else np.random.default_rng(seed)
        self._next_t: float | None = None

    def reset(self) -> None:
        if self._own_rng:
            self._rng = np.random.default_rng(self.seed)
        self._next_t = None

    def command(self, t: float, current_cmd: float | None, current_heading: float) -> float | None:
        if self._next_t is None or t >= self._next_t:
            self._next_t = t + self.period_s
            return float(self._rng.uniform(0.0, _TAU))
        return current_cmd


# ----------------------------------------------------------------------------- validation


def _check_positive(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{name} = {value!r} invalid: must be a finite number > 0")
    if value <= 0:
        raise ValueError(f"{name} = {value!r} invalid: must be > 0")
    return float(value)


def _check_nonneg(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{name} = {value!r} invalid: must be a finite number >= 0")
    if value < 0:
        raise ValueError(f"{name} = {value!r} invalid: must be >= 0")
    return float(value)


def _check_direction(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | float) or value not in (1, -1):
        raise ValueError(
            f"{name} = {value!r} invalid: must be 1 (clockwise) or -1 (counter-clockwise)"
        )
    return int(value)


def _check_window(name: str, value: Any) -> int:
    ok = isinstance(value, int) or (isinstance(value, float) and value.is_integer())
    if isinstance(value, bool) or not ok or value < 1:
        raise ValueError(f"{name} = {value!r} invalid: must be an integer >= 1 (paper: 5)")
    return int(value)


def _check_shape(name: str, value: Any) -> PathShape:
    if not (callable(getattr(value, "r_d", None)) and callable(getattr(value, "psi_d", None))):
        raise ValueError(
            f"{name} = {value!r} invalid: must be a shape with r_d(theta) and "
            "psi_d(theta, direction) methods"
        )
    return value


def _check_inside(name: str, value: Any) -> InsideBehaviour:
    if value is None:
        return KeepHeading()
    if not callable(getattr(value, "command", None)):
        raise ValueError(
            f"{name} = {value!r} invalid: must have command(t, current_cmd, current_heading) "
            "(e.g. KeepHeading() or RandomTurns())"
        )
    return value


def _clip(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))


# ----------------------------------------------------------------------------- base


class _Base:
    name: str = ""

    def __init__(self) -> None:
        self._last_t: float | None = None
        self._cmd: float | None = None
        self._outside: bool | None = None
        self._theta: float | None = None
        self._loiter_t: float | None = None  # when the loiter last turned (see _loiter_dt)

    @property
    def current_cmd(self) -> float | None:
        """The last heading command this controller issued (None before the first)."""
        return self._cmd

    def reset(self) -> None:
        _Base.__init__(self)

    def _loiter_dt(self, t: float) -> float:
        """Time the loiter circle turns through at ``t``: since it last turned, none at the
        same instant (a tick and a range at one time, or two ticks: a whole second's turn each
        before), a tick's 1 s at its first turn."""
        dt = 1.0 if self._loiter_t is None else max(0.0, t - self._loiter_t)
        if self._loiter_t is None or t > self._loiter_t:
            self._loiter_t = t
        return dt

    def _accept(self, ev: RangeUpdate) -> bool:
        if not (math.isfinite(ev.t) and math.isfinite(ev.range_m)):
            return False
        if self._last_t is not None and ev.t <= self._last_t:
            return False  # the same measurement again (or an older one)
        self._last_t = ev.t
        return True

    def _ignored(self) -> ControlOutput:
        return ControlOutput(None, self._outside, self._theta)

    def _emit(self, cmd: float | None, outside: bool | None, theta: float | None) -> ControlOutput:
        if cmd is not None:
            cmd = wrap_2pi(cmd)
            self._cmd = cmd
        self._outside = outside
        self._theta = theta
        return ControlOutput(cmd, outside, theta)


class _FencingBase(_Base):
    """Shared in-boundary handling of the fencing behaviours, and the guard.

    **Guard** (``guard=True``, beyond the paper): Algs. 1 and 3 act only when a range arrives,
    and a range comes once a TDMA cycle (32 s with 30 agents). An agent that crosses the fence
    just after a range is then outside for up to a cycle before it knows, and as long again to
    come back: more than 60 s. The guard carries the agent's position between ranges by dead
    reckoning from its ranges, compass and speed model (:class:`agent.estimator.DeadReckoning`)
    and, at every tick, acts on the *present* position: as soon as any hypothesis it keeps is
    beyond ``R_d`` it commands a heading that closes on the Floater under all of them (the
    fencing command of Alg. 3, ``theta + 180 deg``, on the predicted bearing), and it lets the
    in-boundary behaviour go on once every hypothesis is ``guard_margin_m`` back inside.
    """

    def __init__(self, inside: InsideBehaviour, guard: bool = False,
                 speed_mps: float | None = None, guard_margin_m: float = 1.0) -> None:
        super().__init__()
        self.inside = inside
        self.guard = bool(guard)
        if speed_mps is not None:
            _check_positive("speed_mps", speed_mps)
        self.speed_mps = speed_mps
        self.guard_margin_m = _check_nonneg("guard_margin_m", guard_margin_m)
        self.tracker = DeadReckoning()
        self._guarding = False
        self.guard_turns = 0  # times the guard turned the agent back (tests, telemetry)

    @property
    def _guard_on(self) -> bool:
        return self.guard and self.speed_mps is not None

    def reset(self) -> None:
        super().reset()
        self.tracker.clear()
        self._guarding = False
        self.guard_turns = 0
        reset = getattr(self.inside, "reset", None)
        if callable(reset):
            reset()

    def _r_d(self, theta: float | None) -> float:
        raise NotImplementedError

    def _dr_range(self, ev: RangeUpdate, prior_theta: float | None = None) -> float:
        """Feed the dead reckoning with this range; return the controller's present time."""
        now = ev.t_now if ev.t_now is not None else ev.t
        if self._guard_on:
            assert self.speed_mps is not None
            self.tracker.propagate(now, ev.current_heading_rad, self.speed_mps)
            own = ev.measured()
            if own is not None:  # not a Doppler-carried range: the mirrors need measured ones
                self.tracker.on_range(own[0], own[1], prior_theta)
        return now

    def _beyond(self, t: float, margin: float = 0.0) -> bool:
        """Some hypothesis of the dead reckoning is beyond ``R_d - margin`` at ``t``."""
        hs = [h for h in self.tracker.predict(t) if h[2] >= 0.05]
        if not hs:
            worst = self.tracker.worst_range(t)
            return worst is not None and worst > self._r_d(None) - margin
        return any(math.hypot(x, y) > self._r_d(math.atan2(y, x) % _TAU) - margin
                   for x, y, _ in hs)

    def _closes_all(self, t: float, heading: float, min_cos: float = 0.3) -> bool:
        """``heading`` closes on the Floater at ``min_cos`` u or faster under every
        hypothesis."""
        for x, y, w in self.tracker.predict(t):
            n = math.hypot(x, y)
            if w >= 0.05 and n > 1e-9 and -(x * math.cos(heading) + y * math.sin(heading)) / n \
                    < min_cos:
                return False
        return True

    def _guard_tick(self, t: float, current_heading: float) -> float | None:
        """The guard at a tick: the inbound heading if the agent is (predicted) beyond the
        fence, else None; releases once every hypothesis is ``guard_margin_m`` inside."""
        if not self._guard_on:
            return None
        assert self.speed_mps is not None
        self.tracker.propagate(t, current_heading, self.speed_mps)  # from the launch on
        if self.tracker.fix is None:
            # No range yet: nothing says where the fence is; stay where launched (a tight
            # circle, u / 1.2 m) rather than wander off (one range per 32 s with 30 agents).
            dt = self._loiter_dt(t)
            base = self._cmd if self._cmd is not None else current_heading
            self._guarding = True
            return base + self.speed_mps / self.LOITER_M * dt
        if self._beyond(t):
            if not self._guarding:
                self.guard_turns += 1
            self._guarding = True
        elif self._guarding and not self._beyond(t, self.guard_margin_m):
            self._guarding = False
        if not self._guarding:
            return None
        cmd = self.tracker.inbound_heading(t)
        if cmd is not None and self._cmd is not None and abs(wrap_pi(cmd - self._cmd)) < \
                self.REAIM_RAD:
            return self._cmd  # close enough: do not make the vehicle slew for a few degrees
        return cmd

    REAIM_RAD: ClassVar[float] = math.radians(10.0)
    LOITER_M: ClassVar[float] = 1.2

    def _inside_cmd(self, t: float, current_heading: float) -> float | None:
        return self.inside.command(t, self._cmd, current_heading)

    def on_tick(self, t: float, current_heading: float) -> float | None:
        """Inside the fence, give a timed in-boundary behaviour its chance (unless the guard
        turns the agent back); outside, the guard re-aims a resolved inbound heading."""
        if self._outside:
            # Outside: re-aim on the dead-reckoned present, if it gives a heading that closes.
            cmd = self._guard_tick(t, current_heading) if self._guard_on else None
            if cmd is None or not (self.tracker.resolved or self._closes_all(t, cmd)):
                return None
        else:
            cmd = self._guard_tick(t, current_heading)
        if cmd is None and self._outside is not False:
            return None
        if cmd is None:
            cmd = self._inside_cmd(t, current_heading)
        if cmd is None or _same_angle(cmd, self._cmd):
            return None
        self._cmd = wrap_2pi(cmd)
        return self._cmd


# ----------------------------------------------------------------------------- RVB


class RvbFencing(_FencingBase):
    """Alg. 1, RVB Fencing on a circle of ``shape_radius_m`` around the Floater, as written
    (``rvb-fencing-paper``; :class:`RvbFencingTurnBack` is the default ``rvb-fencing``).

    On each new range ``r(t_i)`` with ``r(t_i) > R``: if the last three ranges are known and
    ``dr_i > dr_{i-1}`` (``dr_i = r(t_i) - r(t_{i-1})``) flip ``D``; then command
    ``current heading + dpsi * D``. Before three ranges exist the flip test is skipped (the
    rotation is still applied). Inside: the in-boundary behaviour. The increments are raw range
    differences, as in the paper (updates are assumed roughly regular).
    """

    name: str = "rvb-fencing-paper"

    def __init__(
        self,
        shape_radius_m: float,
        dpsi_deg: float = 20.0,
        inside: InsideBehaviour | None = None,
        initial_direction: int = 1,
    ) -> None:
        super().__init__(_check_inside("inside", inside))
        self.shape_radius_m = _check_positive("shape_radius_m", shape_radius_m)
        self.dpsi_deg = _check_positive("dpsi_deg", dpsi_deg)
        self.initial_direction = _check_direction("initial_direction", initial_direction)
        self._dpsi = math.radians(self.dpsi_deg)
        self._ranges: deque[float] = deque(maxlen=3)
        self.direction = self.initial_direction

    def _r_d(self, theta: float | None) -> float:
        return self.shape_radius_m

    def reset(self) -> None:
        super().reset()
        self._ranges.clear()
        self.direction = self.initial_direction

    def on_range(self, ev: RangeUpdate) -> ControlOutput:
        if not self._accept(ev):
            return self._ignored()
        self._ranges.append(ev.range_m)
        r = ev.range_m
        if r > self.shape_radius_m:
            if len(self._ranges) == 3:
                r_im2, r_im1, r_i = self._ranges
                dr_prev = r_im1 - r_im2  # dr_{i-1}
                dr = r_i - r_im1  # dr_i
                if dr > dr_prev:
                    self.direction = -self.direction  # rotating away from the boundary
            return self._emit(ev.current_heading_rad + self._dpsi * self.direction, True, None)
        return self._emit(self._inside_cmd(ev.t, ev.current_heading_rad), False, None)


class RvbFencingTurnBack(_FencingBase):
    """Range-only fencing that turns back (beyond the paper; the default ``rvb-fencing``).

    Why not Alg. 1 as written: it rotates the command by ``dpsi`` on *every* range outside, also
    while the range is already falling, so an agent that found an inward heading turns away from
    it again; and its only correction, flipping the rotation when the range difference grew,
    compares differences measured before the heading that caused them had taken effect, so under
    delay it can flip back and forth about an outward heading. Agents left a 25 m fence for good
    (docs/robustness.md).

    This rule uses the same inputs (ranges and when they were measured, the compass and the
    agent's own heading history), and no bearing estimate. With ``u`` the agent's speed (the
    largest ``|u_r|`` of its recent ranges) and ``beta`` the angle between its heading and the
    outward radial, a range rate is ``u_r = u cos(beta)`` (Eq. 5): the rate says how far the
    heading is from straight out, ``|beta| = acos(u_r / u)``, but not on which side. Two rates
    taken at headings ``delta`` apart say the side: if turning by ``delta`` lowered the rate,
    ``beta`` has the sign of ``delta``. A rate counts only when it was measured while the agent
    had the commanded heading (*settled*: the mean heading over its interval,
    ``RangeUpdate.heading_rad``, within ``dpsi`` of the command); while the vehicle is still
    turning nothing new is commanded (at most ``settle_updates`` updates).

    On a settled range outside, with ``psi`` the heading that produced it:

    1. **Falling fast** (``u_r <= -hold_fraction u``): hold the heading.
    2. **Side known**: turn straight to the estimated inward radial, ``psi + side (pi -
       |beta|)``; one turn, not a rotation per update.
    3. **Side unknown, nearly straight out** (``u_r >= 0.8 u``): turn by 180 deg.
    4. **Side unknown**: probe, ``psi + D dpsi`` (Alg. 1's step).
    5. **Escalate**: after ``escalate_after`` settled growing ranges in a row, whatever the
       above, turn by 180 deg.

    Why it turns back: every settled growing update either learns the side (then rule 2 turns it
    inside the inward half-plane, where the range falls while the bearing moves less than the
    error allowed) or probes by ``dpsi``; after at most ``escalate_after`` growing updates rule 5
    reverses a heading that kept the range growing. It never rotates back and forth while the
    range grows, and never turns away from a heading that closes fast.
    """

    name: str = "rvb-fencing"

    def __init__(
        self,
        shape_radius_m: float,
        dpsi_deg: float = 20.0,
        inside: InsideBehaviour | None = None,
        initial_direction: int = 1,
        escalate_after: int = 4,
        hold_fraction: float = 0.8,
        settle_updates: int = 3,
        guard: bool = False,
        speed_mps: float | None = None,
        guard_margin_m: float = 1.0,
    ) -> None:
        super().__init__(_check_inside("inside", inside), guard, speed_mps, guard_margin_m)
        self.shape_radius_m = _check_positive("shape_radius_m", shape_radius_m)
        self.dpsi_deg = _check_positive("dpsi_deg", dpsi_deg)
        self.initial_direction = _check_direction("initial_direction", initial_direction)
        self.escalate_after = _check_window("escalate_after", escalate_after)
        self.hold_fraction = _check_positive("hold_fraction", hold_fraction)
        self.settle_updates = _check_window("settle_updates", settle_updates)
        self._dpsi = math.radians(self.dpsi_deg)
        self.turnbacks = 0  # escalations (rule 5), for tests and telemetry
        self._clear()

    def _clear(self) -> None:
        self.direction = self.initial_direction
        self._prev: tuple[float, float] | None = None  # (t, r) of the previous range
        self._speeds: deque[float] = deque(maxlen=30)
        self._excursion()

    def _excursion(self) -> None:
        self._last: tuple[float, float] | None = None  # settled (u_r, psi) before this one
        self._side = 0
        self._growing = 0
        self._unsettled = 0

    def reset(self) -> None:
        super().reset()
        self.turnbacks = 0
        self._clear()

    def _r_d(self, theta: float | None) -> float:
        return self.shape_radius_m

    def on_range(self, ev: RangeUpdate) -> ControlOutput:
        if not self._accept(ev):
            return self._ignored()
        r = ev.range_m
        now = self._dr_range(ev)
        rate = None
        if self._prev is not None and ev.t > self._prev[0]:
            rate = (r - self._prev[1]) / (ev.t - self._prev[0])
            self._speeds.append(abs(rate))
        self._prev = (ev.t, r)
        if r <= self.shape_radius_m:
            self._excursion()
            self._outside = False
            guard = self._guard_tick(now, ev.current_heading_rad)
            if guard is not None:
                return self._emit(guard, False, None)
            return self._emit(self._inside_cmd(ev.t, ev.current_heading_rad), False, None)
        if self._guard_on and self.tracker.ready:
            # Dead reckoning (guard): straight in if the side is known, else the heading that
            # closes under both mirror hypotheses, when it does (Alg. 1's aim, without probing).
            cmd = self.tracker.inbound_heading(now)
            if cmd is not None and (self.tracker.resolved or self._closes_all(now, cmd)):
                self._guarding = True
                self._excursion()
                return self._emit(cmd, True, None)
        base = self._cmd if self._cmd is not None else ev.current_heading_rad
        if rate is None:
            back = self.tracker.inbound_heading(now) if self._guard_on else None
            if back is not None:  # the first range, outside: back the way it came (guard)
                self._guarding = True
                return self._emit(back, True, None)
            return self._emit(base + self._dpsi * self.direction, True, None)
        psi = ev.heading_rad if ev.heading_rad is not None else ev.current_heading_rad
        if abs(wrap_pi(psi - base)) > self._dpsi and self._unsettled < self.settle_updates:
            self._unsettled += 1
            return self._emit(None, True, None)  # still turning: judge the command later
        self._unsettled = 0
        speed = max(0.05, max(self._speeds))
        if self._last is not None:
            r1, psi1 = self._last
            delta = wrap_pi(psi - psi1)
            # Two headings more than 120 deg apart say nothing reliable about the side (the
            # sign of a near-180 deg turn is arbitrary); only nearer pairs teach it.
            if (math.radians(5.0) < abs(delta) <= math.radians(120.0)
                    and abs(rate - r1) > 0.02 * speed):
                self._side = (1 if delta > 0 else -1) * (1 if rate < r1 else -1)
        self._last = (rate, psi)
        self._growing = self._growing + 1 if rate >= 0.0 else 0
        if self._growing >= self.escalate_after:  # rule 5
            self._growing = 0
            self._last = None
            self.turnbacks += 1
            return self._emit(psi + math.pi, True, None)
        if rate <= -self.hold_fraction * speed:  # rule 1
            return self._emit(None, True, None)
        if self._side:  # rule 2
            beta = math.acos(max(-1.0, min(1.0, rate / speed)))
            return self._emit(psi + self._side * (math.pi - beta), True, None)
        if rate >= 0.8 * speed:  # rule 3
            self._last = None
            return self._emit(psi + math.pi, True, None)
        return self._emit(psi + self._dpsi * self.direction, True, None)  # rule 4


class RvbMilling(_Base):
    """Alg. 2, RVB Milling on a circle of ``radius_m`` (R0), direction ``D``.

    Range update: with ``dr_i = r(t_i) - r(t_{i-1})``, only in conditions (b) ``r < R0, dr < 0``
    and (d) ``r > R0, dr > 0``: ``psi_cmd = psi_IMU + D k (r - R0)`` (Eqs. 1, 3). In (a) and (c)
    the command is kept. The correction is clipped to ``+-max_correction_deg``: unclipped, the
    paper's 20 deg/m at 30 m off the path would ask for 600 deg, i.e. wrap past a full turn.

    Tick (Eqs. 2, 4), only if ``k_rate_deg_s > 0`` and the last range ``r > R0``:
    ``psi_cmd += D k_rate R0 / r * dt``, with ``dt`` the time since the previous tick (the first
    tick only starts the timer). The base is the last command, or the IMU heading if none yet.
    """

    name: str = "rvb-milling"

    def __init__(
        self,
        radius_m: float,
        direction: int = 1,
        k_deg_per_m: float = 20.0,
        k_rate_deg_s: float = 0.0,
        max_correction_deg: float = 90.0,
    ) -> None:
        super().__init__()
        self.radius_m = _check_positive("radius_m", radius_m)
        self.direction = _check_direction("direction", direction)
        self.k_deg_per_m = _check_nonneg("k_deg_per_m", k_deg_per_m)
        self.k_rate_deg_s = _check_nonneg("k_rate_deg_s", k_rate_deg_s)
        self.max_correction_deg = _check_positive("max_correction_deg", max_correction_deg)
        self._k = math.radians(self.k_deg_per_m)
        self._k_rate = math.radians(self.k_rate_deg_s)
        self._max_corr = math.radians(self.max_correction_deg)
        self._last_r: float | None = None
        self._last_tick: float | None = None

    def reset(self) -> None:
        super().reset()
        self._last_r = None
        self._last_tick = None

    def on_range(self, ev: RangeUpdate) -> ControlOutput:
        if not self._accept(ev):
            return self._ignored()
        r, r_prev = ev.range_m, self._last_r
        self._last_r = r
        outside = r > self.radius_m
        if r_prev is None:
            return self._emit(None, outside, None)
        dr = r - r_prev
        closing_inside = r < self.radius_m and dr < 0.0  # condition (b)
        leaving_outside = r > self.radius_m and dr > 0.0  # condition (d)
        if closing_inside or leaving_outside:
            corr = _clip(self.direction * self._k * (r - self.radius_m), self._max_corr)  # Eq. 1
            return self._emit(ev.current_heading_rad + corr, outside, None)  # Eq. 3
        return self._emit(None, outside, None)  # (a), (c): keep heading

    def on_tick(self, t: float, current_heading: float) -> float | None:
        last, self._last_tick = self._last_tick, t
        if self._k_rate <= 0.0 or last is None or self._last_r is None:
            return None
        dt = t - last
        r = self._last_r
        if dt <= 0.0 or not r > self.radius_m:
            return None
        psi_dot = self.direction * self._k_rate * self.radius_m / r  # Eq. 2
        base = self._cmd if self._cmd is not None else current_heading
        self._cmd = wrap_2pi(base + psi_dot * dt)  # Eq. 4
        return self._cmd


# ----------------------------------------------------------------------------- HEB


class _HebBase:
    """Shared HEB front end: Alg. 3/4's add / drop oldest / estimate."""

    estimator: BearingEstimator

    def _update_estimate(self, ev: RangeUpdate) -> Estimate | None:
        if ev.pairs is not None:
            for u_r, psi, weight in ev.pairs:
                self.estimator.add(u_r, psi, weight)
        elif ev.range_rate_mps is not None and ev.heading_rad is not None:
            self.estimator.add(ev.range_rate_mps, ev.heading_rad)
        return self.estimator.estimate()


class HebFencing(_HebBase, _FencingBase):
    """Alg. 3, HEB Fencing on any boundary ``R_d(theta)``.

    On each new range: add ``(u_r, psi)`` when both are known, estimate ``theta`` (Eqs. 7-9); if
    ``r > R_d(theta)`` command ``theta + pi`` (straight at the Floater), else the in-boundary
    behaviour. Before the first estimate (no samples yet) nothing is commanded and ``outside``
    is None. A rank-deficient estimate (see :mod:`agent.estimator`) is used as it is.
    """

    name: str = "heb-fencing"

    def __init__(
        self, shape: PathShape, window: int = 5, inside: InsideBehaviour | None = None,
        estimator_fallback: str = "speed-prior", max_theta_std_deg: float | None = None,
        guard: bool = False, speed_mps: float | None = None, guard_margin_m: float = 1.0,
    ) -> None:
        _FencingBase.__init__(self, _check_inside("inside", inside), guard, speed_mps,
                              guard_margin_m)
        self.shape = _check_shape("shape", shape)
        self.window = _check_window("window", window)
        self.estimator = BearingEstimator(self.window, fallback=estimator_fallback,
                                          max_theta_std_deg=max_theta_std_deg)

    def reset(self) -> None:
        _FencingBase.reset(self)
        self.estimator.clear()

    def _r_d(self, theta: float | None) -> float:
        if theta is None:  # bearing unknown: the nearest point of the boundary
            # The same 72 samples every time for a shape (the guard asks at every tick while
            # no bearing is known: with many agents, most ticks): computed once per shape.
            shape, cached = self._r_d_nearest
            if shape is not self.shape:
                cached = min(self.shape.r_d(k * _TAU / 72) for k in range(72))
                self._r_d_nearest = (self.shape, cached)
            return cached
        return self.shape.r_d(theta)

    _r_d_nearest: tuple[Any, float] = (None, math.nan)

    def on_range(self, ev: RangeUpdate) -> ControlOutput:
        if not self._accept(ev):
            return self._ignored()
        est = self._update_estimate(ev)
        now = self._dr_range(ev, est.theta if est is not None else None)
        if est is None:
            # No bearing yet (Alg. 3 needs a rate): only the guard can act.
            return self._emit(self._guard_tick(now, ev.current_heading_rad), None, None)
        theta = est.theta
        if self._guard_on and self.tracker.resolved:
            # Guard: Alg. 3 on the dead-reckoned present (r, theta), not the stale FIFO fit.
            x, y, _ = self.tracker.predict(now)[0]
            theta = math.atan2(y, x) % _TAU
            if math.hypot(x, y) > self.shape.r_d(theta) or ev.range_m > self.shape.r_d(theta):
                return self._emit(theta + math.pi, True, theta)
        elif ev.range_m > self.shape.r_d(theta):
            inbound = self.tracker.inbound_heading(now) if self._guard_on else None
            if inbound is not None and self.tracker.ready and self._closes_all(now, inbound):
                # The mirror is not resolved yet, but a heading closes under both hypotheses:
                # better than the FIFO fit of one or two pairs (Eq. 9 needs a spread).
                return self._emit(inbound, True, theta)
            return self._emit(theta + math.pi, True, theta)
        self._outside = False
        guard = self._guard_tick(now, ev.current_heading_rad)
        if guard is not None:
            return self._emit(guard, False, theta)
        return self._emit(self._inside_cmd(ev.t, ev.current_heading_rad), False, theta)


class HebMilling(_HebBase, _Base):
    """Alg. 4, HEB Milling on any path ``(R_d(theta), psi_d(theta, D))``.

    ``psi_cmd = psi_d(theta, D) + D k (r - R_d(theta))`` (Eq. 11). Sign check: for a circle and
    ``D = +1``, ``psi_d = theta + 90 deg`` (Eq. 10) and outside (``r > R``) the correction is
    positive, turning the heading towards ``theta + 180 deg`` (inwards); for ``D = -1``,
    ``psi_d = theta - 90 deg`` and the correction is negative, towards ``theta - 180 deg``, also
    inwards. So Eq. 11 is used as printed, with ``psi_d`` taking the direction. The correction
    is clipped to ``+-max_correction_deg`` (90 deg: at most straight in or straight out).
    Before the first estimate nothing is commanded.
    """

    name: str = "heb-milling"

    def __init__(
        self,
        shape: PathShape,
        direction: int = 1,
        k_deg_per_m: float = 20.0,
        window: int = 5,
        max_correction_deg: float = 90.0,
        estimator_fallback: str = "speed-prior",
        predict: bool = False,
        max_theta_std_deg: float | None = None,
        track: bool = False,
        range_var_m2: float = 0.0,
        speed_mps: float | None = None,
        start: str = "fit",
        surge_n: float | None = None,
        hull: tuple[float, float, float, float] | None = None,
        start_surge_n: float = 0.05,
    ) -> None:
        _Base.__init__(self)
        if speed_mps is not None:
            _check_positive("speed_mps", speed_mps)
        if start not in self.STARTS:
            raise ValueError(f"start = {start!r} invalid: must be one of {', '.join(self.STARTS)}")
        self.speed_mps = speed_mps
        self.start = start
        # "slow" (beyond the paper): the start loiters at the surge force start_surge_n, its
        # speed from the hull's own surge model (Eqs. 13-14, agent/estimator.SurgeModel).
        self.surge_n = None if surge_n is None else _check_positive("surge_n", surge_n)
        self.start_surge_n = _check_positive("start_surge_n", start_surge_n)
        if start == "slow" and (hull is None or surge_n is None or speed_mps is None):
            raise ValueError("start = 'slow' needs surge_n, hull (mass, X_u, X_uu, slew rate), "
                             "speed_mps")
        self.hull = hull
        self.surge_model = SurgeModel(*hull[:3]) if hull is not None and surge_n is not None else (
            None)
        self._leg: tuple[float, float, float | None] | None = None  # (t, heading, mean) last
        self._tracked_ranges = 0  # own ranges the tracker took since it has its bearing
        self._arrived: int | None = None  # own ranges since the track first reached the path
        self._leg_cmd: float | None = None  # the command in force since
        self._force = self.start_surge_n if start == "slow" else surge_n
        self._slow_start = start == "slow"  # decided again at the first own range
        # With a slow loiter the legs between ranges are short and the surge model exact to
        # centimetres: a tight likelihood tells the mirror apart in one more range.
        self.start_fix = DeadReckoning(sigma_m=0.1 + 3.0 * math.sqrt(range_var_m2)) if (
            start == "slow") else DeadReckoning()
        self._ready_since: float | None = None  # when the tracker last got its bearing
        self._start_ranges = 0  # ranges seen by the start's dead reckoning
        self._carried_range: tuple[float, float] | None = None  # (t, r) the last carried one
        self.predict = bool(predict)
        self.track = bool(track)
        self.range_var_m2 = _check_nonneg("range_var_m2", range_var_m2)
        self.tracker = PolarTracker()
        self.shape = _check_shape("shape", shape)
        self.direction = _check_direction("direction", direction)
        self.k_deg_per_m = _check_nonneg("k_deg_per_m", k_deg_per_m)
        self.window = _check_window("window", window)
        self.max_correction_deg = _check_positive("max_correction_deg", max_correction_deg)
        self._k = math.radians(self.k_deg_per_m)
        self._max_corr = math.radians(self.max_correction_deg)
        # With a speed model (``speed_mps``, the steady surge of the agent's own hull at its
        # surge force) the estimator's speed-prior fallback uses it instead of learning one.
        self.estimator = BearingEstimator(self.window, fallback=estimator_fallback,
                                          max_theta_std_deg=max_theta_std_deg,
                                          speed_prior_mps=speed_mps,
                                          learn_speed=speed_mps is None)

    def reset(self) -> None:
        _Base.reset(self)
        self.estimator.clear()
        self.tracker.clear()
        self.start_fix.clear()
        self._ready_since = None
        self._start_ranges = 0
        self._carried_range = None
        if self.surge_model is not None:
            self.surge_model.clear()
        self._force = self.start_surge_n if self.start == "slow" else self.surge_n
        self._slow_start = self.start == "slow"
        self._leg, self._leg_cmd = None, None
        self._tracked_ranges = 0
        self._arrived = None

    @property
    def surge_request(self) -> float | None:
        """The surge force the agent wants now (None: its configured one)."""
        return self._force if self.start == "slow" else None

    def _speed(self, t: float) -> float | None:
        """The mean own speed since the last event (the surge model), else the speed model."""
        if self.surge_model is None or self._force is None:
            return self.speed_mps
        return self.surge_model.advance(t, self._force)

    def _heading_of_leg(self, t: float, psi: float) -> float | None:
        """The slow start: the mean heading since the last event by Eq. 12 (the vehicle slews
        at its constant rate to the command and holds it), None if unknown or if the heading
        now disagrees with that model (a command it did not get)."""
        if self.start != "slow" or self.hull is None:
            return None
        last = self._leg
        if last is not None and t <= last[0]:
            return last[2]
        mean = None
        if last is not None and self._leg_cmd is not None:
            m, end = slew_mean_heading(last[1], self._leg_cmd, self.hull[3], t - last[0])
            if abs(math.remainder(end - psi, _TAU)) < math.radians(3.0):
                mean = m
        self._leg = (t, psi, mean)
        return mean

    def _set_force(self, t: float) -> None:
        if self.start != "slow":
            return
        self._leg_cmd = self._cmd
        if not self.tracker.ready:
            self._tracked_ranges = 0
        slow = self._slow_start and (
            self._loitering() or self._tracked_ranges < self.CONFIRM_RANGES)
        if not slow and self._force != self.surge_n and self.tracker.ready:
            # To cruise now: the rates of the acceleration are no Eq. 5 either.
            self._ready_since = t + self.ACCEL_S
        self._force = self.start_surge_n if slow else self.surge_n

    # How the tracker starts (``track``): "fit", the first well-conditioned FIFO fit (Eq. 9),
    # Alg. 4 on the FIFO estimate until then; "loiter", beyond the paper: until the tracker has a
    # bearing the agent circles where it is (no drift across a small path before it knows where
    # the path is) and the bearing also comes from the dead reckoning of its ranges
    # (:class:`agent.estimator.DeadReckoning`: the mirror of two ranges, resolved by the turn).
    # "slow": the loiter start at a reduced surge force (start_surge_n, about 0.1 m/s at
    # 0.05 N) on a tight circle while the agent may be near its path (before its first range,
    # or with it within SLOW_WITHIN_M of the path): the agent stays within about 0.6 m of where
    # it was until the tracker has a bearing, then cruises.
    STARTS: ClassVar[tuple[str, ...]] = ("fit", "loiter", "slow")
    SLOW_WITHIN_M: ClassVar[float] = 3.0
    SLOW_RATE: ClassVar[float] = math.radians(15.0)  # turn rate of the slow loiter
    ACCEL_S: ClassVar[float] = 10.0  # from the slow loiter to 97 % of cruise speed (0.5 N)
    # Own ranges the tracker takes at the slow speed (Eq. 11 on its track) before cruising: the
    # start's bearing is good to a few degrees, which at cruise speed across the radial drifts
    # the range 0.3-0.6 m before the next own range with 30 agents (32 s); one range at slow
    # speed corrects it while it is a third of that.
    CONFIRM_RANGES: ClassVar[int] = 1
    LOITER_MIN_M: ClassVar[float] = 1.2  # the tightest loiter circle (u / 1.2 m: 16 deg/s)
    LOITER_MAX_M: ClassVar[float] = 6.0
    DR_THETA_VAR: ClassVar[float] = math.radians(5.0) ** 2
    DR_RESOLVED: ClassVar[float] = 0.97  # weight of the mirror hypothesis the start takes
    FIT_AFTER: ClassVar[int] = 8  # ranges of loiter after which a fit may start it all the same
    CARRIED_MARGIN_M: ClassVar[float] = 0.3  # error allowed a Doppler-carried range (a cycle)

    def _loitering(self) -> bool:
        return self.track and self.start != "fit" and self.speed_mps is not None and (
            not self.tracker.ready)

    def _loiter_cmd(self, t: float, current_heading: float, dt: float) -> float:
        """Circle on a radius that cannot reach the path: a third of the way left to it by the
        last range and the worst-case distance run since, within [1.2, 6] m."""
        assert self.speed_mps is not None
        if self._slow_start:
            base = self._cmd if self._cmd is not None else current_heading
            return base + self.direction * self.SLOW_RATE * dt
        worst = self.start_fix.worst_range(t)
        if worst is not None and self._carried_range is not None:
            # Doppler: the carried range is a tighter bound than the last own range plus all
            # the distance run since (a cycle is 32 s with 30 agents: 11 m).
            t_c, r_c = self._carried_range
            worst = min(worst, r_c + self.CARRIED_MARGIN_M + self.speed_mps * max(0.0, t - t_c))
        rho = self.LOITER_MIN_M
        if worst is not None:
            r_min = min(self.shape.r_d(k * _TAU / 72) for k in range(72))
            rho = min(self.LOITER_MAX_M, max(self.LOITER_MIN_M, (r_min - worst) / 3.0))
            if worst > r_min - 0.5:
                # It may be at the path already: close in (the fencing guard's rule).
                inbound = self.start_fix.inbound_heading(t)
                if inbound is not None:
                    return inbound
        base = self._cmd if self._cmd is not None else current_heading
        return base + self.direction * self.speed_mps / rho * dt

    # Bearing variance of one FIFO fit by how it was obtained (agent/estimator.py): a
    # well-conditioned least-squares fit, the speed-prior fallback, the min-norm fallback.
    THETA_VAR: ClassVar[dict[str, float]] = {
        "lsq": math.radians(10.0) ** 2, "speed-prior": math.radians(15.0) ** 2,
        "min-norm": math.radians(60.0) ** 2}

    def rate_var_mps2(self, interval_s: float | None) -> float:
        """Variance of a differenced range rate: two ranges over the interval, plus a floor."""
        dt = interval_s if interval_s and interval_s > 0 else 1.0
        return 2.0 * self.range_var_m2 / dt ** 2 + 0.01 ** 2

    def _command(self, theta: float, r: float) -> tuple[float, bool]:
        r_d = self.shape.r_d(theta)
        corr = _clip(self.direction * self._k * (r - r_d), self._max_corr)
        return self.shape.psi_d(theta, self.direction) + corr, r > r_d  # Eq. 11

    # The slow start (beyond the paper): Eq. 11 on the range the agent may be at, its track
    # plus RANGE_MARGIN_SD of its standard deviation, not on the track alone (between sparse
    # own ranges the track's range drifts with its bearing error; outwards is what MRE counts).
    RANGE_MARGIN_SD: ClassVar[float] = 1.0
    MARGIN_RANGES: ClassVar[int] = 3

    def _command_tracked(self) -> tuple[float, bool]:
        assert self.tracker.r is not None and self.tracker.theta is not None
        r = self.tracker.r
        if self.start == "slow" and (self._arrived is None or self._arrived < self.MARGIN_RANGES):
            r += self.RANGE_MARGIN_SD * math.sqrt(max(0.0, float(self.tracker.p[0, 0])))
            if self._arrived is None and r >= self.shape.r_d(self.tracker.theta) - 0.1:
                self._arrived = 0  # at its path, as far as it may know: count its ranges
        return self._command(self.tracker.theta, r)

    def _on_range_tracked(self, ev: RangeUpdate, est: Estimate) -> ControlOutput:
        """``track``: the range and the fit correct the tracker; Eq. 11 acts on its present."""
        now = ev.t_now if ev.t_now is not None else ev.t
        speed = self._speed(now) or self.estimator.speed_ref or est.speed
        self.tracker.propagate(now, ev.current_heading_rad, speed,
                               self._heading_of_leg(now, ev.current_heading_rad))
        own = ev.measured()
        if own is not None:  # not a Doppler-carried range (its error grows between own ones,
            # and it repeats the Doppler the tracker gets as pairs)
            self.tracker.on_range(own[0], own[1], self.range_var_m2)

        half = 0.5 * ev.rate_interval_s if ev.rate_interval_s else 0.0
        # A well-conditioned FIFO fit (Eq. 9) starts the filter, and starts it again if the
        # ranges say it lost track; once it runs, each pair is its own measurement of the
        # bearing at its own time (the fit assumes theta constant over its window, false on a
        # small path or with a long cycle).
        loiter = self.start != "fit" and not self.tracker.ready
        hyps = self.start_fix.predict(ev.t) if loiter else []
        if hyps and hyps[0][2] >= self.DR_RESOLVED:
            # The dead-reckoned bearing: the fit's pairs are taken over the loiter, whose
            # heading turns through most of a circle within one rate interval.
            x, y, _ = hyps[0]
            self.tracker.on_bearing(ev.t, math.atan2(y, x) % _TAU, self.DR_THETA_VAR)
        if est.method == "lsq" and (not loiter or self._start_ranges >= self.FIT_AFTER):
            self.tracker.on_bearing(ev.t - half, est.theta, self.THETA_VAR["lsq"])
        if not self.tracker.ready:
            self._ready_since = None
            if self._loitering():
                return self._emit(None, None, None)  # on_tick loiters
            return self._on_range_untracked(ev, est)
        if self._ready_since is None:
            # The rates that began before now span the loiter (with the slow start, also the
            # acceleration to cruise, ACCEL_S: Eq. 5 holds for neither).
            self._ready_since = now + (self.ACCEL_S if self._slow_start else 0.0)
        if self.start != "fit" and ev.rate_interval_s is not None and (
                ev.t - ev.rate_interval_s < self._ready_since):
            # A differenced rate over the loiter: the heading turned through most of a circle,
            # so its mean is no heading of Eq. 5. The range alone corrects the track.
            cmd, outside = self._command_tracked()
            return self._emit(cmd, outside, self.tracker.theta)
        if ev.pairs is not None:
            times = ev.pair_times if ev.pair_times is not None and len(ev.pair_times) == len(
                ev.pairs) else (ev.t,) * len(ev.pairs)
            own = ev.measured()
            for (u_r, psi, w), t_pair in zip(ev.pairs, times, strict=True):
                if self.start != "fit" and own is not None and t_pair < own[0] and (
                        2.0 * t_pair - own[0] < self._ready_since):
                    # fused: a differenced pair (dated at the middle of its interval, which
                    # ends at the own range) over the loiter: as above, no heading of Eq. 5
                    continue
                self.tracker.on_rate(t_pair, u_r, psi, 1.0 / w)
        elif ev.range_rate_mps is not None and ev.heading_rad is not None:
            self.tracker.on_rate(ev.t - half, ev.range_rate_mps, ev.heading_rad,
                                 self.rate_var_mps2(ev.rate_interval_s))
        assert self.tracker.r is not None and self.tracker.theta is not None
        cmd, outside = self._command_tracked()
        return self._emit(cmd, outside, self.tracker.theta)

    def on_range(self, ev: RangeUpdate) -> ControlOutput:
        out = self._on_range(ev)
        self._set_force(ev.t_now if ev.t_now is not None else ev.t)
        return out

    def _on_range(self, ev: RangeUpdate) -> ControlOutput:
        if not self._accept(ev):
            return self._ignored()
        est = self._update_estimate(ev)
        if self.tracker.ready and ev.measured() is not None:
            self._tracked_ranges += 1
            if self._arrived is not None:
                self._arrived += 1
        if self.track and self.start != "fit" and self.speed_mps is not None:
            now = ev.t_now if ev.t_now is not None else ev.t
            self.start_fix.propagate(now, ev.current_heading_rad, self._speed(now) or 0.0,
                                     self._heading_of_leg(now, ev.current_heading_rad))
            own = ev.measured()
            if own is not None:
                self.start_fix.on_range(*own)  # no fit prior: its pairs are loiter
                self._start_ranges += 1
                if self.start == "slow" and self._start_ranges == 1:
                    # Far inside its path the agent may loiter at cruise (the "loiter" start)
                    r_min = min(self.shape.r_d(k * _TAU / 72) for k in range(72))
                    self._slow_start = own[1] > r_min - self.SLOW_WITHIN_M
            if ev.carried:
                # A Doppler-carried range bounds the loiter (where the agent may be now) but is
                # no fix for the mirror geometry (its error grows between own ranges).
                self._carried_range = (ev.t, ev.range_m)
        if est is None:
            return self._emit(None, None, None)
        if self.track:
            return self._on_range_tracked(ev, est)
        return self._on_range_untracked(ev, est)

    def _on_range_untracked(self, ev: RangeUpdate, est: Estimate) -> ControlOutput:
        theta, r = est.theta, ev.range_m
        if self.predict and ev.t_now is not None and est.speed > 0 and r > 1.0:
            # Beyond the paper: carry theta (estimated over the rate interval, centred half of it
            # back) and r (measured at ev.t) forward to now along the agent's own heading, so
            # Eq. 11 acts on where the agent is rather than where it was.
            psi = ev.current_heading_rad
            lead_r = max(0.0, ev.t_now - ev.t)
            lead_theta = lead_r + 0.5 * (ev.rate_interval_s or 0.0)
            theta = wrap_2pi(theta + est.speed * math.sin(psi - theta) / r * lead_theta)
            r = r + est.speed * math.cos(theta - psi) * lead_r
        r_d = self.shape.r_d(theta)
        corr = _clip(self.direction * self._k * (r - r_d), self._max_corr)
        cmd = self.shape.psi_d(theta, self.direction) + corr  # Eq. 11
        return self._emit(cmd, r > r_d, theta)

    def on_tick(self, t: float, current_heading: float) -> float | None:
        """``track``: carry the tracker to ``t`` and act on it (Eq. 11 every tick); before it
        has a bearing, ``start = "loiter"`` circles."""
        cmd = self._on_tick(t, current_heading)
        self._set_force(t)
        return cmd

    def _on_tick(self, t: float, current_heading: float) -> float | None:
        if self._loitering():
            assert self.speed_mps is not None
            self.start_fix.propagate(t, current_heading, self._speed(t) or 0.0,
                                     self._heading_of_leg(t, current_heading))
            dt = self._loiter_dt(t)
            self._cmd = wrap_2pi(self._loiter_cmd(t, current_heading, dt))
            return self._cmd
        if not self.track or not self.tracker.ready:
            return None
        self.tracker.propagate(t, current_heading, self._speed(t),
                               self._heading_of_leg(t, current_heading))
        assert self.tracker.r is not None and self.tracker.theta is not None
        cmd, self._outside = self._command_tracked()
        self._theta = self.tracker.theta
        self._cmd = wrap_2pi(cmd)
        return self._cmd


# ----------------------------------------------------------------------------- factory

BEHAVIOURS: dict[str, type[Any]] = {
    HebFencing.name: HebFencing,
    HebMilling.name: HebMilling,
    RvbFencing.name: RvbFencing,
    RvbFencingTurnBack.name: RvbFencingTurnBack,
    RvbMilling.name: RvbMilling,
}


def make_controller(behaviour: str, **params: Any) -> Controller:
    """Build a controller by name: ``heb-fencing``, ``heb-milling``, ``rvb-fencing``,
    ``rvb-milling`` (case and ``_``/``-`` insensitive). An unknown name, an unknown or missing
    parameter, or a bad value is a ValueError naming the parameter, the value and what is
    allowed."""
    key = str(behaviour).strip().lower().replace("_", "-")
    cls = BEHAVIOURS.get(key)
    if cls is None:
        raise ValueError(
            f"behaviour = {behaviour!r} unknown: must be one of {', '.join(sorted(BEHAVIOURS))}"
        )
    sig = inspect.signature(cls.__init__)
    allowed = [p for p in sig.parameters if p != "self"]
    for pname, value in params.items():
        if pname not in allowed:
            raise ValueError(
                f"parameter {pname} = {value!r} unknown for {key}: allowed are {', '.join(allowed)}"
            )
    required = [p for p in allowed if sig.parameters[p].default is inspect.Parameter.empty]
    for pname in required:
        if pname not in params:
            raise ValueError(
                f"parameter {pname} missing for {key}: required are {', '.join(required)}"
            )
    controller: Controller = cls(**params)
    return controller
