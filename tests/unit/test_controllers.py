"""The four behaviours (Algs. 1-4), the factory, and closed loops with the plant."""

from __future__ import annotations

import itertools
import math

import pytest

from agent.controllers import (
    Controller,
    ControlOutput,
    HebFencing,
    HebMilling,
    KeepHeading,
    RandomTurns,
    RangeUpdate,
    RvbFencing,
    RvbMilling,
    make_controller,
)
from agent.heading_history import HeadingHistory
from agent.plant import Plant, PlantParams

R = math.radians
TAU = 2 * math.pi
U = 0.34


class CircleDouble:
    """Local test double of a circle shape (Table 1, Eq. 10)."""

    def __init__(self, radius: float) -> None:
        self.radius = radius

    def r_d(self, theta: float) -> float:
        return self.radius

    def psi_d(self, theta: float, direction: int = 1) -> float:
        return (theta + direction * math.pi / 2) % TAU


def _ang_err(a: float, b: float) -> float:
    return abs((a - b + math.pi) % TAU - math.pi)


def _ev(
    t: float, r: float, rate: float | None = None, hd: float | None = None, cur: float = 0.0
) -> RangeUpdate:
    return RangeUpdate(t=t, range_m=r, range_rate_mps=rate, heading_rad=hd, current_heading_rad=cur)


def _feed_heb(
    ctrl: HebFencing | HebMilling,
    theta: float,
    r_last: float,
    headings_deg: tuple[float, ...] = (0.0, 60.0, 120.0, 180.0, 240.0),
    t0: float = 0.0,
) -> ControlOutput:
    """Exact (u_r, psi) pairs for an agent at bearing theta; the last range is r_last."""
    out = None
    for k, h in enumerate(headings_deg):
        psi = R(h)
        out = ctrl.on_range(_ev(t0 + k + 1.0, r_last, U * math.cos(theta - psi), psi, psi))
    assert out is not None
    return out


# ----------------------------------------------------------------------------- HEB fencing


@pytest.mark.parametrize("theta_deg", [20.0, 110.0, 200.0, 290.0])
def test_heb_fencing_outside_heads_for_the_floater(theta_deg: float) -> None:
    ctrl = HebFencing(CircleDouble(30.0))
    out = _feed_heb(ctrl, R(theta_deg), 31.0)
    assert out.outside is True
    assert out.theta_rad is not None and _ang_err(out.theta_rad, R(theta_deg)) < 1e-9
    assert out.heading_cmd_rad is not None
    assert _ang_err(out.heading_cmd_rad, R(theta_deg) + math.pi) < 1e-9  # Alg. 3


def test_heb_fencing_inside_keeps_heading() -> None:
    ctrl = HebFencing(CircleDouble(30.0))
    out = _feed_heb(ctrl, R(50.0), 20.0)
    assert out.outside is False
    assert out.heading_cmd_rad is None  # no command issued yet: nothing to keep
    out = _feed_heb(ctrl, R(50.0), 31.0, t0=10.0)
    fence_cmd = out.heading_cmd_rad
    assert fence_cmd is not None and _ang_err(fence_cmd, R(230.0)) < 1e-9
    out = ctrl.on_range(_ev(20.0, 29.0, -U, fence_cmd, fence_cmd))
    assert out.outside is False
    assert out.heading_cmd_rad == fence_cmd  # KeepHeading: the last command
    assert ctrl.on_tick(21.0, fence_cmd) is None


def test_heb_fencing_without_samples_does_nothing() -> None:
    ctrl = HebFencing(CircleDouble(30.0))
    out = ctrl.on_range(_ev(1.0, 40.0))  # no range rate yet
    assert out == ControlOutput(None, None, None)
    out = ctrl.on_range(_ev(2.0, 40.0, 0.3, None))  # no paired heading
    assert out == ControlOutput(None, None, None)


def test_heb_fencing_random_turns_inside() -> None:
    ctrl = HebFencing(CircleDouble(30.0), inside=RandomTurns(period_s=10.0, seed=3))
    out = _feed_heb(ctrl, R(50.0), 10.0)
    assert out.outside is False and out.heading_cmd_rad is not None
    first = out.heading_cmd_rad
    assert ctrl.on_tick(6.0, first) is None  # period not over
    new = ctrl.on_tick(16.0, first)
    assert new is not None and new != first
    ctrl.reset()
    again = _feed_heb(ctrl, R(50.0), 10.0)
    assert again.heading_cmd_rad == first  # reset re-seeds


def test_duplicate_measurement_is_used_once() -> None:
    ctrl = HebFencing(CircleDouble(30.0))
    _feed_heb(ctrl, R(50.0), 31.0)
    n = len(ctrl.estimator)
    out = ctrl.on_range(_ev(5.0, 31.0, 0.1, 0.0))  # same t as the last update
    assert out.heading_cmd_rad is None and out.outside is True
    assert len(ctrl.estimator) == n


# ----------------------------------------------------------------------------- RVB fencing


def test_rvb_fencing_flips_exactly_when_increment_grows() -> None:
    dpsi = R(20.0)
    # dr_{i-1} = 1, dr_i = 1.5 > 1: flip D (+1 -> -1), turn -20 deg from the current heading
    c = RvbFencing(30.0)
    for t, r in ((1.0, 30.5), (2.0, 31.5)):
        c.on_range(_ev(t, r, cur=1.0))
    assert c.direction == 1
    out = c.on_range(_ev(3.0, 33.0, cur=1.0))
    assert c.direction == -1
    assert out.outside is True
    assert out.heading_cmd_rad == pytest.approx(1.0 - dpsi)
    # dr_i == dr_{i-1}: no flip (strict)
    c = RvbFencing(30.0)
    for t, r in ((1.0, 30.5), (2.0, 31.5), (3.0, 32.5)):
        out = c.on_range(_ev(t, r, cur=1.0))
    assert c.direction == 1 and out.heading_cmd_rad == pytest.approx(1.0 + dpsi)
    # dr_i < dr_{i-1}: no flip
    c = RvbFencing(30.0, initial_direction=-1)
    for t, r in ((1.0, 30.5), (2.0, 31.5), (3.0, 32.0)):
        out = c.on_range(_ev(t, r, cur=1.0))
    assert c.direction == -1 and out.heading_cmd_rad == pytest.approx(1.0 - dpsi)


def test_rvb_fencing_rotates_from_current_heading_and_wraps() -> None:
    c = RvbFencing(30.0, dpsi_deg=20.0)
    out = c.on_range(_ev(1.0, 31.0, cur=R(350.0)))  # fewer than 3 ranges: no flip test
    assert out.heading_cmd_rad == pytest.approx(R(10.0))
    out = c.on_range(_ev(2.0, 31.2, cur=R(5.0)))
    assert out.heading_cmd_rad == pytest.approx(R(25.0))


def test_rvb_fencing_inside_uses_inside_behaviour() -> None:
    c = RvbFencing(30.0)
    out = c.on_range(_ev(1.0, 31.0, cur=0.0))
    cmd = out.heading_cmd_rad
    out = c.on_range(_ev(2.0, 29.0, cur=1.0))
    assert out.outside is False
    assert out.heading_cmd_rad == cmd  # KeepHeading
    assert out.theta_rad is None


# ----------------------------------------------------------------------------- RVB milling


def test_rvb_milling_acts_only_in_b_and_d() -> None:
    k = R(20.0)
    c = RvbMilling(30.0, direction=1, k_deg_per_m=20.0)
    assert c.on_range(_ev(1.0, 31.0, cur=1.0)).heading_cmd_rad is None  # first range
    # (a) outside, closing: keep
    out = c.on_range(_ev(2.0, 30.8, cur=1.0))
    assert out.heading_cmd_rad is None and out.outside is True
    # (d) outside, moving away: psi_IMU + D k (r - R0), Eqs. 1 and 3
    out = c.on_range(_ev(3.0, 31.0, cur=1.0))
    assert out.heading_cmd_rad == pytest.approx(1.0 + k * 1.0)
    # (b) inside, closing
    out = c.on_range(_ev(4.0, 29.5, cur=1.0))
    assert out.heading_cmd_rad == pytest.approx(1.0 - k * 0.5)
    assert out.outside is False
    # (c) inside, moving away: keep
    assert c.on_range(_ev(5.0, 29.7, cur=1.0)).heading_cmd_rad is None


def test_rvb_milling_counter_clockwise_sign_and_clip() -> None:
    c = RvbMilling(30.0, direction=-1, k_deg_per_m=20.0, max_correction_deg=90.0)
    c.on_range(_ev(1.0, 31.0, cur=2.0))
    out = c.on_range(_ev(2.0, 32.0, cur=2.0))  # (d), 2 m out: -40 deg
    assert out.heading_cmd_rad == pytest.approx(2.0 - R(40.0))
    out = c.on_range(_ev(3.0, 60.0, cur=2.0))  # 30 m out: 600 deg unclipped, clipped to 90
    assert out.heading_cmd_rad == pytest.approx(2.0 - R(90.0))


def test_rvb_milling_periodic_increment() -> None:
    # Eq. 2: psi_dot = D k_rate R0 / r = 10 deg/s * 2 / 4 = 5 deg/s, Eq. 4 every tick
    c = RvbMilling(2.0, direction=1, k_rate_deg_s=10.0)
    c.on_range(_ev(0.5, 4.0, cur=1.0))
    assert c.on_tick(1.0, 1.0) is None  # starts the timer
    cmd = c.on_tick(2.0, 1.0)
    assert cmd == pytest.approx(1.0 + R(5.0))
    cmd = c.on_tick(3.0, 1.2)
    assert cmd == pytest.approx(1.0 + R(10.0))  # builds on the command, not the IMU
    c.on_range(_ev(3.5, 1.5, cur=1.0))  # r < R0: no increment
    assert c.on_tick(4.0, 1.0) is None
    c0 = RvbMilling(2.0, k_rate_deg_s=0.0)
    c0.on_range(_ev(0.5, 4.0))
    c0.on_tick(1.0, 0.0)
    assert c0.on_tick(2.0, 0.0) is None


# ----------------------------------------------------------------------------- HEB milling


@pytest.mark.parametrize("theta_deg", [10.0, 100.0, 190.0, 280.0])
def test_heb_milling_on_path_is_tangent(theta_deg: float) -> None:
    for d in (1, -1):
        c = HebMilling(CircleDouble(30.0), direction=d)
        out = _feed_heb(c, R(theta_deg), 30.0)
        assert out.heading_cmd_rad is not None
        assert _ang_err(out.heading_cmd_rad, R(theta_deg + d * 90.0)) < 1e-9  # Eq. 10


@pytest.mark.parametrize("direction", [1, -1])
@pytest.mark.parametrize("theta_deg", [45.0, 225.0])
def test_heb_milling_turns_inward_outside_and_outward_inside(
    direction: int, theta_deg: float
) -> None:
    theta = R(theta_deg)
    c = HebMilling(CircleDouble(30.0), direction=direction, k_deg_per_m=20.0)
    out = _feed_heb(c, theta, 31.0)
    cmd = out.heading_cmd_rad
    assert cmd is not None and out.outside is True
    assert math.cos(theta - cmd) < -0.3  # range rate negative: inward (Eq. 5)
    assert _ang_err(cmd, theta + direction * R(110.0)) < 1e-9
    c = HebMilling(CircleDouble(30.0), direction=direction, k_deg_per_m=20.0)
    out = _feed_heb(c, theta, 29.0)
    assert out.heading_cmd_rad is not None and math.cos(theta - out.heading_cmd_rad) > 0.3
    c = HebMilling(CircleDouble(30.0), direction=direction)
    out = _feed_heb(c, theta, 60.0)  # clipped: straight at the Floater
    assert out.heading_cmd_rad is not None
    assert _ang_err(out.heading_cmd_rad, theta + math.pi) < 1e-9


# ----------------------------------------------------------------------------- factory


def test_make_controller_builds_each_behaviour() -> None:
    shape = CircleDouble(30.0)
    cases: dict[str, dict[str, object]] = {
        "heb-fencing": {"shape": shape, "window": 5, "inside": KeepHeading()},
        "heb-milling": {"shape": shape, "direction": -1, "k_deg_per_m": 10.0},
        "rvb-fencing": {"shape_radius_m": 30.0, "dpsi_deg": 20.0},
        "rvb-milling": {"radius_m": 2.0, "k_rate_deg_s": 5.0},
    }
    for name, params in cases.items():
        c: Controller = make_controller(name, **params)
        assert c.name == name
    assert isinstance(make_controller("HEB_Fencing", shape=shape), HebFencing)


def test_make_controller_errors_name_parameter_value_and_allowed() -> None:
    with pytest.raises(ValueError, match=r"'orbit'.*heb-fencing.*rvb-milling"):
        make_controller("orbit")
    with pytest.raises(ValueError, match=r"radius = 30.*allowed are shape_radius_m"):
        make_controller("rvb-fencing", radius=30.0)
    with pytest.raises(ValueError, match=r"shape missing"):
        make_controller("heb-milling")
    with pytest.raises(ValueError, match=r"direction = 2 invalid: must be 1 .* or -1"):
        make_controller("heb-milling", shape=CircleDouble(30.0), direction=2)
    with pytest.raises(ValueError, match=r"window = 0 invalid"):
        make_controller("heb-fencing", shape=CircleDouble(30.0), window=0)
    with pytest.raises(ValueError, match=r"shape_radius_m = -1"):
        make_controller("rvb-fencing", shape_radius_m=-1.0)
    with pytest.raises(ValueError, match=r"shape = 30"):
        make_controller("heb-fencing", shape=30.0)


def test_reset_forgets_state() -> None:
    c = RvbFencing(30.0)
    for t, r in ((1.0, 30.5), (2.0, 31.5), (3.0, 33.0)):
        c.on_range(_ev(t, r))
    assert c.direction == -1
    c.reset()
    assert c.direction == 1 and c.current_cmd is None
    assert c.on_range(_ev(1.0, 31.0)).heading_cmd_rad is not None  # t may restart


# ----------------------------------------------------------------------------- closed loop


def _closed_loop(
    ctrl: Controller, x0: float, y0: float, psi0_deg: float, duration_s: int = 600
) -> list[float]:
    """Plant + controller, exact range and range rate every 1 s from the true state; the
    range rate is paired with the mean heading over that second from a HeadingHistory."""
    plant = Plant(PlantParams(), [x0], [y0], [R(psi0_deg)])
    plant.set_command(0, 0.5, R(psi0_deg))
    hist = HeadingHistory()
    hist.add(0.0, float(plant.psi[0]))
    h = plant.params.dt_s
    sub = round(1.0 / h)
    ranges: list[float] = []
    r_prev: float | None = None
    for k in range(1, duration_s + 1):
        for j in range(1, sub + 1):
            plant.step(h)
            hist.add(k - 1 + j * h, float(plant.psi[0]))
        t = float(k)
        r = math.hypot(plant.x[0], plant.y[0])
        rate = None if r_prev is None else r - r_prev
        paired = None if r_prev is None else hist.mean_between(t - 1.0, t)
        r_prev = r
        out = ctrl.on_range(RangeUpdate(t, r, rate, paired, float(plant.psi[0])))
        if out.heading_cmd_rad is not None:
            plant.set_command(0, 0.5, out.heading_cmd_rad)
        tick = ctrl.on_tick(t, float(plant.psi[0]))
        if tick is not None:
            plant.set_command(0, 0.5, tick)
        ranges.append(r)
    return ranges


@pytest.mark.parametrize("inside", [KeepHeading(), RandomTurns(period_s=20.0, seed=1)])
def test_closed_loop_heb_fencing_stays_inside(inside: KeepHeading | RandomTurns) -> None:
    ranges = _closed_loop(HebFencing(CircleDouble(30.0), inside=inside), 5.0, 3.0, 60.0)
    assert max(ranges) > 30.0  # it did reach the fence
    assert max(ranges) < 33.0
    exits = sum(1 for a, b in itertools.pairwise(ranges) if a <= 30.0 < b)
    assert exits >= 2


@pytest.mark.parametrize("direction", [1, -1])
@pytest.mark.parametrize(("x0", "y0", "psi0"), [(20.0, 0.0, 45.0), (5.0, 3.0, 200.0)])
def test_closed_loop_heb_milling_settles_on_circle(
    direction: int, x0: float, y0: float, psi0: float
) -> None:
    ranges = _closed_loop(HebMilling(CircleDouble(30.0), direction=direction), x0, y0, psi0)
    assert max(abs(r - 30.0) for r in ranges[300:]) < 0.5


def test_heb_milling_prediction_carries_theta_forward_along_the_motion() -> None:
    """Beyond Alg. 4: with ``predict`` the bearing moves on by u sin(psi - theta) / r per second
    of lead (the agent on the path at theta = 0 heading 90 deg sweeps clockwise)."""
    outs = []
    for predict in (False, True):
        ctrl = HebMilling(CircleDouble(30.0), predict=predict)
        headings = (60.0, 75.0, 90.0, 105.0, 120.0)
        for i, h in enumerate(headings):
            psi = R(h)
            ev = RangeUpdate(t=float(i), range_m=30.0, range_rate_mps=U * math.cos(0.0 - psi),
                             heading_rad=psi, current_heading_rad=R(90.0), t_now=i + 2.0,
                             rate_interval_s=1.0)
            out = ctrl.on_range(ev)
        outs.append(out)
    plain, pred = outs
    assert plain.theta_rad is not None and pred.theta_rad is not None
    assert _ang_err(plain.theta_rad, 0.0) < R(0.5)  # Eq. 9 on exact data
    lead = 2.0 + 0.5  # to now, plus half the rate interval
    assert math.remainder(pred.theta_rad - plain.theta_rad, TAU) == pytest.approx(
        U / 30.0 * lead, rel=0.05)
