"""Issue 12: defects found around the paper's cases (one test per defect, each failed on main)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.bus import InProcessBus
from common.config import load
from common.keys import Keys
from common.metrics import fencing_metrics
from common.shapes import parse_shape
from hsurf.cli import _overrides, parser
from hsurf.simulation import TruthRecorder, compute_metrics, paired_by_time


@pytest.mark.parametrize("argv, attr, want", [
    (["run", "--floater-velocity", "-0.05,0.05"], "floater_velocity", "-0.05,0.05"),
    (["run", "--floater-velocity", "-1e-2,-.5"], "floater_velocity", "-1e-2,-.5"),
    (["run", "--duration", "-5"], "duration", -5.0),
    (["monitor", "--datum", "-33.86,151.21"], "datum", "-33.86,151.21"),
    (["run", "--shape", "-3"], "shape", "-3"),
])
def test_negative_values_are_values_for_every_option(argv: list[str], attr: str,
                                                     want: object) -> None:
    a = parser().parse_args(argv)
    assert getattr(a, attr) == want


def test_negative_floater_velocity_reaches_the_scenario() -> None:
    a = parser().parse_args(["run", "--floater-velocity", "-0.05,0.05"])
    assert load(None, _overrides(a)).floater.velocity_mps == (-0.05, 0.05)


def test_an_unknown_dash_option_is_still_an_error() -> None:
    with pytest.raises(SystemExit):
        parser().parse_args(["run", "--floater-velocity", "--nope"])


def _recorder(rows: dict[str, list[tuple[float, ...]]]) -> TruthRecorder:
    rec = TruthRecorder(InProcessBus(), Keys("sim"))
    rec.rows = {k: list(v) for k, v in rows.items()}
    return rec


def test_metrics_pair_agent_and_floater_samples_by_time() -> None:
    # The Floater moves north at 1 m/s; the agent sits 5 m east of it, always inside a 10 m
    # fence. One Floater sample is missing (a sample lost on the bus): paired by index, every
    # later agent sample would be compared with the Floater 0.5 s earlier, and with the
    # Floater's record starting late, with where it was seconds before.
    ts = np.arange(0.0, 60.0, 0.5)
    agent = [(t, t * 1.0, 5.0, 0.0, 0.0, 0.0) for t in ts]
    floater = [(t, t * 1.0, 0.0, 0.0, 0.0, 0.0) for t in ts if not (10.0 <= t < 30.0)]
    cfg = load(None, {"agents": 1, "shape": "circle:5.2"})
    met = compute_metrics(cfg, _recorder({"agent1": agent, "floater": floater}))
    a = met["per_agent"]["agent1"]
    assert a["time_outside_frac"] == 0.0 and a["dips"] == 0
    t, x, y, fx, fy = paired_by_time(_recorder({"agent1": agent}).arrays("agent1"),
                                     _recorder({"floater": floater}).arrays("floater"))
    assert np.allclose(np.hypot(x - fx, y - fy), 5.0)
    assert len(t) == len(ts)
    want = fencing_metrics(t, x, y, parse_shape("circle:5.2"), fx, fy)
    assert want["dips"] == 0


def test_agent_samples_outside_the_floater_record_are_left_out() -> None:
    ts = np.arange(0.0, 20.0, 0.5)
    agent = [(t, t, 5.0, 0.0, 0.0, 0.0) for t in ts]
    floater = [(t, t, 0.0, 0.0, 0.0, 0.0) for t in ts if t >= 4.0]
    t, *_ = paired_by_time(_recorder({"a": agent}).arrays("a"),
                           _recorder({"f": floater}).arrays("f"))
    assert math.isclose(t[0], 4.0) and len(t) == len(ts) - 8


# ----------------------------------------------------------------------------- failsafe cycle


def test_cycle_watch_learns_the_cycle_and_ignores_lost_updates() -> None:
    from agent.failsafe import CycleWatch

    w = CycleWatch(5)
    assert w.timeout_s(30.0, 4.0) == 30.0  # nothing heard: the floor
    t = 0.0
    for k in range(40):  # a 40-agent round robin, 1.1 s slots; agent 5's own range every 44 s
        w.on_broadcast(t, [1 + (k % 40)])
        t += 1.1
    assert w.agents_known == 40
    assert 43.0 < (w.cycle_s() or 0) < 45.0
    for k, lost in enumerate([False, False, True, False, False, False]):
        if not lost:
            w.on_own_range(100.0 + 44.0 * k)
    assert 43.0 < (w.cycle_s() or 0) < 45.0  # the median ignores the doubled interval
    assert w.timeout_s(30.0, 4.0) > 170.0
    assert w.timeout_s(30.0, 0.0) == 30.0  # cycles 0: the fixed timeout
    small = CycleWatch(1)
    for k in range(10):
        small.on_broadcast(1.1 * k, [1, 2])
        small.on_own_range(2.2 * k)
    assert small.timeout_s(30.0, 4.0) == 30.0  # a small swarm keeps the floor


def test_failsafe_cycles_is_validated() -> None:
    from common.config import ConfigError

    with pytest.raises(ConfigError, match=r"controller\.failsafe_cycles"):
        load(None, {"controller.failsafe_cycles": -1})
    assert load(None).controller.failsafe_cycles == 4.0


# ----------------------------------------------------------------------------- RVB Fencing


def _fence_trial(controller: object, heading_deg: float, *, radius: float = 25.0,
                 period_s: float = 2.1, delay_s: float = 1.0, t_max: float = 300.0,
                 theta_deg: float = 0.0) -> tuple[float, float]:
    """A point agent (0.33 m/s, heading slewing 20 deg/s to the command) that leaves a circle
    at bearing ``theta_deg`` with ``heading_deg``; ranges every ``period_s``, each reaching the
    controller ``delay_s`` after it was measured, paired with the mean heading since the
    previous one (what the agent service hands over). Returns (time outside, worst excursion)."""
    from agent.controllers import RangeUpdate

    u, slew, dt = 0.33, math.radians(20.0), 0.05
    th = math.radians(theta_deg)
    x, y = (radius + 0.05) * math.cos(th), (radius + 0.05) * math.sin(th)
    psi = cmd = math.radians(heading_deg)
    pending: list[tuple[float, float, float]] = []  # (t_deliver, t_measured, r)
    hist: list[tuple[float, float, float]] = []  # (t, cos, sin)
    t_next, last_tm, worst, t_in = 0.0, None, 0.0, None
    t = 0.0
    while t < t_max:
        r = math.hypot(x, y)
        worst = max(worst, r - radius)
        if r <= radius and t_in is None and t > 1.0:
            t_in = t
            break
        if t >= t_next:
            pending.append((t + delay_s, t, r))
            t_next += period_s
        while pending and pending[0][0] <= t:
            _, tm, rm = pending.pop(0)
            span = [(c, s) for (th_, c, s) in hist if (last_tm is None or th_ >= last_tm)
                    and th_ <= tm]
            mean = math.atan2(sum(s for _, s in span), sum(c for c, _ in span)) if span else None
            last_tm = tm
            out = controller.on_range(RangeUpdate(t=tm, range_m=rm, range_rate_mps=None,
                                                  heading_rad=mean, current_heading_rad=psi))
            if out.heading_cmd_rad is not None:
                cmd = out.heading_cmd_rad
        err = math.remainder(cmd - psi, 2 * math.pi)
        psi += max(-slew * dt, min(slew * dt, err))
        hist.append((t, math.cos(psi), math.sin(psi)))
        x += u * math.cos(psi) * dt
        y += u * math.sin(psi) * dt
        t += dt
    return (t_in if t_in is not None else t_max), worst


@pytest.mark.parametrize("period_s, delay_s", [(2.1, 1.0), (3.2, 2.2), (6.4, 2.2)])
def test_turn_back_fencing_returns_from_every_heading(period_s: float, delay_s: float) -> None:
    # The promise of the default rvb-fencing: from any heading it leaves with, and either
    # rotation direction, the agent is back inside within 45 s (2, 3 agents; 6 agents or one
    # range in two lost), never more than 5 m out.
    from agent.controllers import RvbFencingTurnBack

    worst_t, worst_e = 0.0, 0.0
    for direction in (1, -1):
        for h in range(-85, 90, 10):  # every heading that leaves the fence at bearing 0
            c = RvbFencingTurnBack(25.0, initial_direction=direction)
            t_out, exc = _fence_trial(c, float(h), period_s=period_s, delay_s=delay_s)
            worst_t, worst_e = max(worst_t, t_out), max(worst_e, exc)
    assert worst_t < 45.0, worst_t  # Alg. 1 as written: 120-300 s, up to 96 m out
    assert worst_e < 5.0, worst_e


def test_turn_back_fencing_holds_a_heading_that_closes() -> None:
    from agent.controllers import RangeUpdate, RvbFencingTurnBack

    c = RvbFencingTurnBack(25.0)
    inward = math.pi  # at bearing 0 the inward radial is 180 deg
    c.on_range(RangeUpdate(t=0.0, range_m=27.0, range_rate_mps=None, heading_rad=inward,
                           current_heading_rad=inward))
    c._cmd = inward  # as if the probe had been commanded and reached
    cmds = [c.on_range(RangeUpdate(t=2.0 * k, range_m=27.0 - 0.66 * k, range_rate_mps=None,
                                   heading_rad=inward, current_heading_rad=inward)
                       ).heading_cmd_rad for k in range(1, 4)]
    assert cmds == [None, None, None]  # Alg. 1 would have rotated by 20 deg each time


def test_paper_rvb_fencing_stays_selectable() -> None:
    from agent.controllers import RvbFencing, RvbFencingTurnBack
    from agent.service import BehaviourParams, build_controller

    rng = np.random.default_rng(0)
    p = BehaviourParams(behaviour="rvb-fencing", shape="circle:25")
    assert isinstance(build_controller(p, rng), RvbFencingTurnBack)
    import dataclasses

    paper = build_controller(dataclasses.replace(p, rvb_fencing="paper"), rng)
    assert isinstance(paper, RvbFencing) and paper.name == "rvb-fencing-paper"
    assert load(None, {"behaviour": "rvb-fencing", "controller.rvb_fencing": "paper"}
                ).controller.rvb_fencing == "paper"
    from common.config import ConfigError

    with pytest.raises(ConfigError, match=r"controller\.rvb_fencing"):
        load(None, {"controller.rvb_fencing": "spiral"})


# ----------------------------------------------------------------------------- HEB tracker


def test_polar_tracker_follows_a_circle_from_late_sparse_ranges() -> None:
    # A point agent circles 12 m around the Floater at 0.34 m/s (heading tangential); ranges
    # every 10.6 s (10 agents), each known 1 s after it was measured, with the rate over the
    # interval and the mean heading; the tracker starts from a bearing 20 deg off. Between
    # updates it must carry the bearing along the circle (the FIFO fit would not: it assumes
    # the bearing constant over 53 s, 100 deg of arc).
    from agent.estimator import PolarTracker

    radius, u = 12.0, 0.34
    omega = u / radius

    def truth(t: float) -> tuple[float, float, float]:
        th = 0.3 + omega * t
        return radius, th, th + math.pi / 2  # r, theta, heading (D = +1)

    trk = PolarTracker()
    trk.propagate(0.0, truth(0.0)[2], u)
    trk.on_range(0.0, radius, 1e-4)
    trk.on_bearing(0.0, 0.3 + math.radians(20.0), math.radians(10.0) ** 2)
    worst_late = 0.0
    t_meas = [10.6 * k for k in range(1, 40)]
    pending = list(t_meas)
    t = 0.0
    while t < t_meas[-1]:
        t += 1.0
        trk.propagate(t, truth(t)[2])
        while pending and pending[0] + 1.0 <= t:
            tm = pending.pop(0)
            r, _, _ = truth(tm)
            trk.on_range(tm, r, 1e-4)
            # the differenced rate is 0 on a circle, the mean heading the mid-interval one
            trk.on_rate(tm - 5.3, 0.0, truth(tm - 5.3)[2], 1e-4)
        if t > 120.0:
            err = abs(math.remainder((trk.theta or 0.0) - truth(t)[1], 2 * math.pi))
            worst_late = max(worst_late, err)
            assert trk.r is not None and abs(trk.r - radius) < 0.1
    assert math.degrees(worst_late) < 2.0


def test_polar_tracker_loses_track_when_the_ranges_disagree() -> None:
    from agent.estimator import PolarTracker

    trk = PolarTracker()
    trk.propagate(0.0, 0.0, 0.3)
    trk.on_range(0.0, 20.0, 1e-4)
    trk.on_bearing(0.0, 0.0, 0.01)
    for k in range(1, 5):  # heading north from bearing 0: the range should grow, it falls
        trk.propagate(2.0 * k, 0.0)
        trk.on_range(2.0 * k, 20.0 - 0.6 * k, 1e-4)
    assert trk.lost == 1 and trk.theta is None


# ----------------------------------------------------------------------------- Doppler bias


def test_fused_range_track_learns_the_doppler_bias_from_the_ranges() -> None:
    # The agent recedes at 0.3 m/s; its modem reads every Doppler 0.06 m/s high (a clock offset
    # and the sound-speed error); own ranges every 10.6 s (10 agents), noisy 0.05 m.
    from agent.range_rate import RangeTrack, RateNoise

    rng = np.random.default_rng(4)
    noise = RateNoise(doppler_noise_std_mps=0.05, doppler_resolution_mps=0.1,
                      range_noise_std_m=0.05)
    trk = RangeTrack(noise, kalman=True, estimate_bias=True)
    plain = RangeTrack(noise, kalman=True)
    errs, errs_plain = [], []
    for k in range(600):
        t = 1.06 * k
        d = 0.3 + 0.06 + float(rng.normal(0, 0.05))
        trk.on_doppler(t, d)
        plain.on_doppler(t, d)
        if k % 10 == 0:
            r = 20.0 + 0.3 * t + float(rng.normal(0, 0.05))
            trk.on_range(t, r)
            plain.on_range(t, r)
        if k > 300 and k % 10 == 9:  # just before the next own range: the longest carry
            errs.append(abs((trk.range_at(t) or 0.0) - (20.0 + 0.3 * t)))
            errs_plain.append(abs((plain.range_at(t) or 0.0) - (20.0 + 0.3 * t)))
    assert abs(trk.bias - 0.06) < 0.015
    assert max(errs) < 0.5 * max(errs_plain)


# ----------------------------------------------------------------------------- fencing guard


def test_turn_back_learns_no_side_from_a_half_turn() -> None:
    # Issue 12, 10 agents on a 10 m fence (seed 5): two settled rates at headings 177 deg apart
    # (340 then 157 deg), the second lower; the rule took that for "the side is +" and turned
    # 82 deg onto the outward radial (the agent went 8.8 m out and stayed 126 s). The sign of
    # a half turn is arbitrary: it must not teach the side.
    from agent.controllers import RangeUpdate, RvbFencingTurnBack

    c = RvbFencingTurnBack(10.0)
    d = math.radians
    seq = [(100.0, 4.0, 340.0), (110.7, 7.5, 340.0),  # inside: the agent's speed, 0.33 m/s
           (177.2, 13.00, 340.0), (187.9, 13.44, 340.0), (198.5, 11.56, 157.0),
           (209.1, 11.04, 157.0)]
    out = None
    for t, r, psi in seq:
        c._cmd = d(psi)  # settled on the heading that produced the rate
        out = c.on_range(RangeUpdate(t=t, range_m=r, range_rate_mps=None, heading_rad=d(psi),
                                     current_heading_rad=d(psi)))
    assert out is not None and out.heading_cmd_rad is not None
    turn = math.degrees(math.remainder(out.heading_cmd_rad - d(157.0), 2 * math.pi))
    assert c._side == 0
    assert abs(turn) <= 20.0 + 1e-9, turn  # a probe (Alg. 1's step), not a jump to one side


def _walk(dr: object, legs: list[tuple[float, float]], u: float = 0.34, t0: float = 0.0,
          x0: float = 5.0, y0: float = 2.0,
          range_every: float = 10.0) -> tuple[float, float, float]:
    """Drive a point agent along ``legs`` (heading deg, seconds), feed ``dr`` the compass every
    1 s and the true range every ``range_every`` s. Returns the final (t, x, y)."""
    t, x, y = t0, x0, y0
    next_r = t0
    for heading, dur in legs:
        psi = math.radians(heading)
        for _ in range(int(dur)):
            if t >= next_r:
                dr.on_range(t, math.hypot(x, y))
                next_r += range_every
            dr.propagate(t, psi, u)  # the compass after an instant turn (same time: no leg)
            t += 1.0
            x, y = x + u * math.cos(psi), y + u * math.sin(psi)
            dr.propagate(t, psi, u)
    return t, x, y


def test_dead_reckoning_finds_the_bearing_from_ranges_and_the_compass() -> None:
    from agent.estimator import DeadReckoning

    dr = DeadReckoning()
    dr.propagate(0.0, 0.0, 0.34)
    # A straight leg leaves the mirror about it open; the turn resolves it.
    t, x, y = _walk(dr, [(30.0, 25), (120.0, 25), (200.0, 20)])
    assert dr.resolved
    px, py, _ = dr.predict(t)[0]
    assert math.hypot(px - x, py - y) < 0.3
    assert dr.worst_range(t) == pytest.approx(math.hypot(x, y), abs=0.3)
    h = dr.inbound_heading(t)
    assert h is not None and math.cos(h - math.atan2(-y, -x)) > 0.99  # straight at the Floater


def test_dead_reckoning_inbound_heading_closes_under_both_mirrors() -> None:
    from agent.estimator import DeadReckoning

    dr = DeadReckoning()
    dr.propagate(0.0, 0.0, 0.34)
    t, _, _ = _walk(dr, [(40.0, 25)])  # one straight leg: two mirror hypotheses
    assert dr.ready and not dr.resolved and len(dr.predict(t)) == 2
    h = dr.inbound_heading(t)
    assert h is not None
    for hx, hy, _ in dr.predict(t):
        assert -(hx * math.cos(h) + hy * math.sin(h)) / math.hypot(hx, hy) > 0.3


def test_heb_milling_start_is_validated_and_loiters_before_a_bearing() -> None:
    from agent.controllers import HebMilling
    from common.config import ConfigError
    from common.shapes import parse_shape

    with pytest.raises(ValueError, match="start"):
        HebMilling(parse_shape("circle:10"), track=True, speed_mps=0.34, start="spiral")
    with pytest.raises(ConfigError, match=r"controller\.milling_start"):
        load(None, {"controller.milling_start": "spiral"})
    c = HebMilling(parse_shape("circle:10"), track=True, speed_mps=0.34, start="loiter")
    cmds = [c.on_tick(float(t), 0.0) for t in range(5)]
    assert all(x is not None for x in cmds)
    import itertools

    steps = [math.remainder(b - a, 2 * math.pi) for a, b in itertools.pairwise(cmds)]
    assert all(s == pytest.approx(0.34 / HebMilling.LOITER_MIN_M) for s in steps)  # circling


def _loiter_turns(c: object, times: list[float]) -> float:
    """Total heading turned by a controller's loiter over ticks at ``times`` (None: unchanged)."""
    cmd: float | None = None
    first: float | None = None
    total = 0.0
    for t in times:
        new = c.on_tick(t, 0.0 if cmd is None else cmd)  # type: ignore[attr-defined]
        if new is None:
            continue
        if cmd is not None:
            total += math.remainder(new - cmd, 2 * math.pi)
        cmd = new
        if first is None:
            first = new
    return total


@pytest.mark.parametrize("behaviour", ["heb-fencing", "rvb-fencing", "heb-milling"])
def test_loiter_turns_by_time_not_by_call(behaviour: str) -> None:
    """The loiter before the first range (fencing guard, HEB Milling's start) turns u / R per
    second of time: called twice at one instant (a tick and a range, two timers) it turned a
    whole second's worth more each time (``dt = ... else 1.0``)."""
    from agent.controllers import HebFencing, HebMilling, KeepHeading, RvbFencingTurnBack

    shape = parse_shape("circle:30")

    def make() -> object:
        if behaviour == "heb-fencing":
            return HebFencing(shape, inside=KeepHeading(), guard=True, speed_mps=0.34)
        if behaviour == "rvb-fencing":
            return RvbFencingTurnBack(30.0, inside=KeepHeading(), guard=True, speed_mps=0.34)
        return HebMilling(shape, track=True, speed_mps=0.34, start="loiter")

    once = [float(t) for t in range(6)]
    twice = [t for t in once for _ in range(2)]
    half = [0.5 * k for k in range(11)]  # the same 5 s in half-second calls
    want = _loiter_turns(make(), once)
    assert want == pytest.approx(5 * 0.34 / 1.2)
    assert _loiter_turns(make(), twice) == pytest.approx(want)
    assert _loiter_turns(make(), half) == pytest.approx(want)


def test_carried_ranges_are_not_measurements() -> None:
    """A Doppler-carried range (``RangeUpdate.carried``) moves neither the fencing guard's dead
    reckoning nor the milling tracker; the own range it brings (``own_range``) does, at its own
    measurement time. (The milling start's dead reckoning takes both: see HebMilling.)"""
    from agent.controllers import HebFencing, HebMilling, KeepHeading, RangeUpdate

    shape = parse_shape("circle:30")
    fen = HebFencing(shape, inside=KeepHeading(), guard=True, speed_mps=0.34)
    mil = HebMilling(shape, track=True, speed_mps=0.34, start="loiter")
    for c in (fen, mil):
        c.on_tick(0.0, 0.0)
        c.on_range(RangeUpdate(t=2.0, range_m=12.0, range_rate_mps=0.1, heading_rad=0.0,
                               current_heading_rad=0.0, t_now=2.2, pairs=((0.1, 0.0, 400.0),),
                               carried=True, own_range=(1.0, 11.9)))
        for k in range(3, 8):  # carried ranges only, drifting (a biased Doppler)
            c.on_range(RangeUpdate(t=float(k), range_m=12.0 + k, range_rate_mps=0.1,
                                   heading_rad=0.0, current_heading_rad=0.0, t_now=k + 0.2,
                                   pairs=((0.1, 0.0, 400.0),), carried=True))
    assert fen.tracker.fix is not None and fen.tracker.fix[:2] == (1.0, 11.9)
    assert mil.tracker.r == pytest.approx(11.9)


def test_surge_model_is_the_plants_surge() -> None:
    """The agent's own surge model (agent/estimator.SurgeModel, Eqs. 13-14) gives the distance
    the plant runs from rest, at a slow force and after the switch to cruise, to the mm."""
    from agent.estimator import SurgeModel
    from agent.plant import Plant, PlantParams

    pp = PlantParams()
    plant = Plant(pp, [0.0], [0.0], [0.0])
    model = SurgeModel(pp.mass_kg, pp.x_u, pp.x_uu)
    model.advance(0.0, 0.05)
    plant.set_command(0, 0.05, 0.0)
    run = 0.0
    for k in range(1, 41):
        force = 0.05 if k <= 20 else 0.5
        if k == 21:
            plant.set_command(0, 0.5, 0.0)
        plant.advance(1.0)
        run += model.advance(float(k), force)
        assert run == pytest.approx(plant.values("x")[0], abs=1e-3)
    assert model.u == pytest.approx(model.steady(0.5), rel=0.01)
    assert model.steady(0.05) == pytest.approx(0.0995, abs=1e-3)
    assert model.advance(40.0, 0.5) == model.mean  # the same instant again: the same interval


def test_slow_start_asks_for_little_thrust_until_it_has_a_bearing() -> None:
    """Issue 12, circle 10 m with 10 agents: agents launched near the path crossed it on their
    start loiter at cruise (1.2 m circles, and straight back to the launch point after one
    range), before the tracker had a bearing. The slow start loiters at ``start_surge_n`` (about
    0.1 m/s) while the agent may be within SLOW_WITHIN_M of the path, then cruises."""
    from agent.controllers import HebMilling, RangeUpdate

    hull = (8.0, 0.1, 4.04, math.radians(20.0))
    with pytest.raises(ValueError, match="slow"):
        HebMilling(parse_shape("circle:10"), track=True, speed_mps=0.34, start="slow")
    c = HebMilling(parse_shape("circle:10"), track=True, speed_mps=0.34, start="slow",
                   surge_n=0.5, hull=hull, start_surge_n=0.05)
    assert c.surge_request == 0.05  # before anything: the agent may be anywhere
    c.on_tick(0.0, 0.0)
    c.on_tick(1.0, 0.0)
    assert c.surge_request == 0.05
    c.on_range(RangeUpdate(t=1.5, range_m=9.0, range_rate_mps=None, heading_rad=None,
                           current_heading_rad=0.0, t_now=2.0))
    assert c.surge_request == 0.05  # 1 m from its path
    far = HebMilling(parse_shape("circle:30"), track=True, speed_mps=0.34, start="slow",
                     surge_n=0.5, hull=hull)
    far.on_tick(0.0, 0.0)
    far.on_range(RangeUpdate(t=1.5, range_m=9.0, range_rate_mps=None, heading_rad=None,
                             current_heading_rad=0.0, t_now=2.0))
    assert far.surge_request == 0.5  # 21 m inside: the cruise loiter
    assert HebMilling(parse_shape("circle:10"), track=True, speed_mps=0.34,
                      start="loiter").surge_request is None  # the configured force
    from common.config import load as load_cfg
    from hsurf.simulation import behaviour_params

    p = behaviour_params(load_cfg(None, {"behaviour": "heb-milling"}))
    assert p.milling_start == "slow" and p.hull == hull and p.surge_n == 0.5


def test_slew_mean_heading_follows_eq_12() -> None:
    """The leg's heading by Eq. 12: a 15 deg command at 20 deg/s turns for 0.75 s and holds for
    0.25 s, so the leg's mean direction is 9.4 deg on, not the 7.5 deg of the two end headings
    (the slow start's dead reckoning turned by that much per tick)."""
    from agent.estimator import slew_mean_heading

    rate = math.radians(20.0)
    mean, end = slew_mean_heading(0.0, math.radians(15.0), rate, 1.0, steps=200)
    assert math.degrees(end) == pytest.approx(15.0)
    assert math.degrees(mean) == pytest.approx(9.375, abs=0.05)
    mean, end = slew_mean_heading(0.0, math.radians(-60.0), rate, 1.0, steps=200)
    assert math.degrees(end) == pytest.approx(-20.0) and math.degrees(mean) == pytest.approx(
        -10.0, abs=0.05)  # turning all the way: the middle heading
    assert slew_mean_heading(1.0, 1.0, rate, 1.0) == (pytest.approx(1.0), pytest.approx(1.0))
