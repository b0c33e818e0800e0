"""Vehicle plant, Eqs. 12-15 and Table 2."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.plant import Plant, PlantParams, terminal_surge_speed

F_X = 0.5  # Table 3


def _terminal_u(f: float) -> float:
    # X_uu u|u| + X_u u = f, u > 0
    return (-0.1 + math.sqrt(0.1**2 + 4 * 4.04 * f)) / (2 * 4.04)


def test_terminal_surge_speed() -> None:
    p = Plant(PlantParams(), [0.0], [0.0], [0.0])
    p.set_command(0, F_X, 0.0)
    p.advance(120.0)
    assert _terminal_u(F_X) == pytest.approx(0.3396, abs=1e-4)
    assert p.u[0] == pytest.approx(_terminal_u(F_X), rel=1e-6)
    assert terminal_surge_speed(PlantParams(), F_X) == pytest.approx(_terminal_u(F_X))
    assert p.v[0] == 0.0


def test_heading_slews_at_set_rate_and_lands_on_command() -> None:
    params = PlantParams(heading_rate_rad_s=math.radians(30.0))
    p = Plant(params, [0.0], [0.0], [0.0])
    p.set_command(0, 0.0, math.radians(90.0))
    p.advance(1.0)
    assert p.psi[0] == pytest.approx(math.radians(30.0))
    p.advance(1.0)
    assert p.psi[0] == pytest.approx(math.radians(60.0))
    p.advance(1.5)
    assert p.psi[0] == math.radians(90.0)  # exactly on the command, no overshoot
    p.advance(1.0)
    assert p.psi[0] == math.radians(90.0)


@pytest.mark.parametrize(("start", "cmd", "half_way"), [(350.0, 10.0, 355.0), (10.0, 350.0, 5.0)])
def test_heading_slews_the_short_way_across_north(
    start: float, cmd: float, half_way: float
) -> None:
    p = Plant(PlantParams(), [0.0], [0.0], [math.radians(start)])
    p.set_command(0, 0.0, math.radians(cmd))
    p.advance(1.0 / 6.0)  # 5 deg at 30 deg/s
    assert p.psi[0] == pytest.approx(math.radians(half_way))
    p.advance(1.0)
    assert p.psi[0] == pytest.approx(math.radians(cmd))
    assert 0.0 <= p.psi[0] < 2 * math.pi


@pytest.mark.parametrize(
    ("psi_deg", "axis"), [(0.0, "x"), (90.0, "y"), (180.0, "-x"), (270.0, "-y")]
)
def test_straight_line_along_heading(psi_deg: float, axis: str) -> None:
    u0 = _terminal_u(F_X)
    psi = math.radians(psi_deg)
    p = Plant(PlantParams(), [0.0], [0.0], [psi], u=[u0])
    p.set_command(0, F_X, psi)
    p.advance(10.0)
    d = u0 * 10.0
    expected = {"x": (d, 0.0), "y": (0.0, d), "-x": (-d, 0.0), "-y": (0.0, -d)}[axis]
    assert p.x[0] == pytest.approx(expected[0], abs=1e-6)
    assert p.y[0] == pytest.approx(expected[1], abs=1e-6)


def test_sway_is_positive_to_port() -> None:
    # Eq. 15 as printed: heading north, positive sway moves west (-y)
    p = Plant(PlantParams(), [0.0], [0.0], [0.0], v=[0.1])
    vx, vy = p.ground_velocity()
    assert vx[0] == pytest.approx(0.0, abs=1e-12)
    assert vy[0] == pytest.approx(-0.1)
    p.advance(5.0)
    assert p.y[0] < 0.0
    assert 0.0 < p.v[0] < 0.1  # sway drag (Eq. 13) decays it


def test_current_drifts_a_stopped_vehicle() -> None:
    params = PlantParams(current_x_mps=0.1, current_y_mps=-0.2)
    p = Plant(params, [1.0], [2.0], [math.radians(45.0)])
    p.advance(10.0)
    assert p.x[0] == pytest.approx(2.0)
    assert p.y[0] == pytest.approx(0.0, abs=1e-9)
    assert p.u[0] == 0.0
    vx, vy = p.ground_velocity()
    assert (vx[0], vy[0]) == pytest.approx((0.1, -0.2))


def test_advance_equals_steps() -> None:
    params = PlantParams(dt_s=0.05)
    a = Plant(params, [0.0], [0.0], [0.3])
    b = Plant(params, [0.0], [0.0], [0.3])
    for p in (a, b):
        p.set_command(0, F_X, 2.0)
    a.advance(1.0)
    for _ in range(20):
        b.step(0.05)
    for name in ("x", "y", "psi", "u", "v"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-12, atol=1e-12)
    assert a.t == pytest.approx(1.0)


def test_advance_reaches_any_time_exactly() -> None:
    p = Plant(PlantParams(dt_s=0.05), [0.0], [0.0], [0.0])
    p.advance(0.37)
    assert p.t == pytest.approx(0.37, abs=1e-12)
    p.advance(0.0)
    assert p.t == pytest.approx(0.37, abs=1e-12)
    with pytest.raises(ValueError, match="dt_total"):
        p.advance(-1.0)


def test_vectorised_equals_separate_plants() -> None:
    params = PlantParams()
    x0, y0, psi0 = [0.0, 5.0, -3.0], [1.0, -2.0, 4.0], [0.0, 3.0, 6.0]
    cmds = [(0.5, 1.0), (0.3, 5.5), (0.7, 0.2)]
    together = Plant(params, x0, y0, psi0)
    alone = [Plant(params, [x0[i]], [y0[i]], [psi0[i]]) for i in range(3)]
    for i, (f, h) in enumerate(cmds):
        together.set_command(i, f, h)
        alone[i].set_command(0, f, h)
    together.advance(20.0)
    for i in range(3):
        alone[i].advance(20.0)
        for name in ("x", "y", "psi", "u", "v"):
            assert getattr(together, name)[i] == pytest.approx(getattr(alone[i], name)[0])


def test_bad_inputs() -> None:
    with pytest.raises(ValueError, match="mass_kg"):
        PlantParams(mass_kg=0.0)
    with pytest.raises(ValueError, match="length"):
        Plant(PlantParams(), [0.0, 1.0], [0.0], [0.0, 0.0])
    p = Plant(PlantParams(), [0.0], [0.0], [0.0])
    with pytest.raises(ValueError, match="finite"):
        p.set_command(0, math.nan, 0.0)


def test_advance_is_step_bit_for_bit_and_keeps_the_waves() -> None:
    """advance() integrates a few vehicles in plain floats (skipping what cannot change): the
    same numbers as step(), to the last bit, with and without sway; with waves it takes step()
    (the float path has no wave term)."""
    rng = np.random.default_rng(3)
    for trial in range(40):
        n = int(rng.integers(1, 6))
        pp = PlantParams(current_x_mps=0.05 * (trial % 2), current_y_mps=-0.03 * (trial % 3 == 0),
                         wave_velocity_mps=0.1 if trial % 5 == 0 else 0.0)
        init = (rng.uniform(-30, 30, n), rng.uniform(-30, 30, n), rng.uniform(0, 6.28, n))
        v0 = rng.uniform(-0.1, 0.1, n) if trial % 2 else None
        a, b = Plant(pp, *init, v=v0), Plant(pp, *init, v=v0)
        for i in range(n):
            cmd, f = float(rng.uniform(0, 6.28)), float(rng.choice([0.0, 0.5, 1.0]))
            a.set_command(i, f, cmd)
            b.set_command(i, f, cmd)
        for dt in rng.choice([0.1, 0.05, 0.37, 1e-4, 0.2], size=15):
            a.advance(float(dt))
            h = pp.dt_s
            k = max(1, math.ceil(dt / h - 1e-9))
            for d in [h] * (k - 1) + [float(dt) - (k - 1) * h]:
                b.step(d)
            for f in ("x", "y", "psi", "u", "v"):
                assert np.array_equal(getattr(a, f), getattr(b, f)), (trial, f)
