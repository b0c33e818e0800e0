"""common.metrics on hand-built trajectories with known answers (paper Eqs. 16-22)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from common.metrics import (
    Dip,
    aggregate_fencing,
    aggregate_milling,
    dips,
    fencing_metrics,
    milling_metrics,
    milling_series,
    range_error,
)
from common.shapes import Circle, Square, parse_shape

R0 = 30.0
BEARING = 0.7  # radial out-and-back trajectories run along this bearing


def radial(
    e: np.ndarray, radius: float = R0, bearing: float = BEARING
) -> tuple[np.ndarray, np.ndarray]:
    """x, y of an agent on a fixed bearing whose range is radius + e."""
    r = radius + e
    return r * math.cos(bearing), r * math.sin(bearing)


def piecewise(t: np.ndarray, knots: list[tuple[float, float]]) -> np.ndarray:
    kt, ke = zip(*knots, strict=True)
    return np.interp(t, kt, ke)


# samples at 0.2 + 0.3 k: the boundary crossings at 3, 7, 11, ... fall between samples
T = 0.2 + 0.3 * np.arange(61)  # 0.2 .. 18.2 s
ONE_DIP = [(0.0, -1.0), (2.0, -1.0), (5.0, 2.0), (8.0, -1.0), (20.0, -1.0)]
# second dip: exit at 11.2, peak 1 at 12.2 (a sample), back at 13.2 -> duration 2
TWO_DIPS = [*ONE_DIP[:-1], (10.2, -1.0), (12.2, 1.0), (14.2, -1.0), (20.0, -1.0)]


# --- range error ----------------------------------------------------------------------------------


def test_range_error_circle_and_square() -> None:
    x = np.array([30.0, 0.0, -31.0, 10.0])
    y = np.array([0.0, 29.0, 0.0, 10.0])
    assert np.allclose(range_error(x, y, Circle(R0)), [0.0, -1.0, 1.0, math.hypot(10, 10) - 30])
    # square side 60: R_d(45 deg) = 30 sqrt 2, so the corner is on the boundary
    assert np.allclose(
        range_error(np.array([30.0, 31.0]), np.array([30.0, 0.0]), Square(60)), [0, 1]
    )


def test_range_error_moving_floater() -> None:
    t = np.linspace(0.0, 10.0, 11)
    fx, fy = 2.0 * t, -1.0 * t  # Floater drifting
    x, y = fx + 31.0 * math.cos(0.3), fy + 31.0 * math.sin(0.3)  # agent 31 m from it
    assert np.allclose(range_error(x, y, Circle(R0), fx, fy), 1.0)
    with pytest.raises(ValueError, match="floater_x"):
        range_error(x, y, Circle(R0), fx[:-1], fy)


def test_inputs_validated() -> None:
    with pytest.raises(ValueError, match="NaN"):
        range_error(np.array([1.0, np.nan]), np.array([0.0, 0.0]), Circle(R0))
    with pytest.raises(ValueError, match="non-decreasing"):
        dips(np.array([0.0, 2.0, 1.0]), np.array([-1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="shape"):
        dips(np.array([0.0, 1.0]), np.array([-1.0, 1.0, -1.0]))


# --- fencing ----------------------------------------------------------------------------------


def test_single_radial_dip_exact() -> None:
    e = piecewise(T, ONE_DIP)
    (d,) = dips(T, e)
    assert d.t_start == pytest.approx(3.0) and d.t_end == pytest.approx(7.0)
    assert d.peak_m == pytest.approx(2.0)  # a sample falls at t = 5
    assert d.duration_s == pytest.approx(4.0)
    x, y = radial(e)
    m = fencing_metrics(T, x, y, Circle(R0))
    assert m["dips"] == 1
    assert m["mre_m"] == pytest.approx(2.0)
    assert m["mpe_m"] == pytest.approx(2.0)
    assert m["art_s"] == pytest.approx(4.0)
    assert m["time_outside_frac"] == pytest.approx(4.0 / 18.0)


def test_two_dips_pooled_in_one_record() -> None:
    e = piecewise(T, TWO_DIPS)
    ds = dips(T, e)
    assert [(round(d.t_start, 9), round(d.t_end, 9), round(d.peak_m, 9)) for d in ds] == [
        (3.0, 7.0, 2.0),
        (11.2, 13.2, 1.0),
    ]
    m = fencing_metrics(T, *radial(e), Circle(R0))
    assert m["dips"] == 2
    assert m["mre_m"] == pytest.approx(2.0)  # Eq. 17: max p_i
    assert m["mpe_m"] == pytest.approx(1.5)  # Eq. 18: mean p_i
    assert m["art_s"] == pytest.approx(3.0)  # Eq. 19: mean duration
    assert m["time_outside_frac"] == pytest.approx(6.0 / 18.0)


def test_open_dip_at_end_and_outside_start_not_counted() -> None:
    # starts outside (back in at 1), one full dip 3..7, then leaves at 15 and never returns
    knots = [(0.0, 1.0), (2.0, -1.0), (5.0, 2.0), (8.0, -1.0), (14.0, -1.0), (18.2, 3.2)]
    e = piecewise(T, knots)
    ds = dips(T, e)
    assert len(ds) == 1
    assert ds[0].t_start == pytest.approx(3.0) and ds[0].t_end == pytest.approx(7.0)
    m = fencing_metrics(T, *radial(e), Circle(R0))
    assert (m["dips"], m["mre_m"], m["art_s"]) == (1, pytest.approx(2.0), pytest.approx(4.0))
    # the open excursion reaches 3.2 m but is not a dip; its time outside still counts, as does
    # the start (outside from the first sample at 0.2 s until 1 s)
    assert m["time_outside_frac"] == pytest.approx((0.8 + 4.0 + 3.2) / 18.0)


def test_no_dips_gives_zeros() -> None:
    e = -0.5 + 0.2 * np.sin(T)
    m = fencing_metrics(T, *radial(e), Circle(R0))
    assert m == {"mre_m": 0.0, "mpe_m": 0.0, "art_s": 0.0, "dips": 0, "time_outside_frac": 0.0}


def test_touching_the_boundary_is_not_a_dip_but_sample_on_it_delimits() -> None:
    t = np.arange(6.0)
    assert dips(t, np.array([-1.0, 0.0, -1.0, 0.0, 0.0, -2.0])) == []
    # e = 0 at t=1 then outside: the exit is t=1 exactly; e = 0 at t=4 ends it exactly
    (d,) = dips(t, np.array([-1.0, 0.0, 1.0, 3.0, 0.0, -1.0]))
    assert (d.t_start, d.t_end, d.peak_m) == (1.0, 4.0, 3.0)


def test_fencing_on_square_with_non_radial_track() -> None:
    # agent runs east along x = 31 (1 m beyond the north side of a 60 m square) between y = -10
    # and 10, inside before and after: r = 31 / cos theta and R_d = 30 / cos theta, so
    # e = 1 / cos theta = hypot(31, y) / 31, largest at the ends
    y = np.linspace(-10.0, 10.0, 201)
    x = np.full_like(y, 31.0)
    xi, yi = np.full(5, 29.0), np.linspace(-20.0, -11.0, 5)
    xo, yo = np.full(5, 29.0), np.linspace(11.0, 20.0, 5)
    xs, ys = np.concatenate([xi, x, xo]), np.concatenate([yi, y, yo])
    t = np.arange(len(xs), dtype=float)
    e = range_error(xs, ys, Square(60))
    assert np.allclose(e[5:-5], np.hypot(31.0, y) / 31.0)
    m = fencing_metrics(t, xs, ys, Square(60))
    assert m["dips"] == 1 and m["mre_m"] == pytest.approx(math.hypot(31.0, 10.0) / 31.0)
    assert m["mpe_m"] == m["mre_m"]


def test_aggregate_fencing_pools_dips_not_agent_means() -> None:
    a = [Dip(3.0, 7.0, 2.0)]
    b = [Dip(1.0, 3.0, 1.0), Dip(10.0, 11.0, 0.5)]
    per_agent = [{"time_outside_frac": 0.2}, {"time_outside_frac": 0.1}]
    run = aggregate_fencing(per_agent, [a, b])
    assert run["dips"] == 3 and run["agents"] == 2
    assert run["mre_m"] == pytest.approx(2.0)
    assert run["mpe_m"] == pytest.approx(3.5 / 3)  # not (2 + 0.75) / 2
    assert run["art_s"] == pytest.approx(7.0 / 3)
    assert run["time_outside_frac"] == pytest.approx(0.15)
    empty = aggregate_fencing([], [[], []])
    assert (empty["dips"], empty["mre_m"], empty["time_outside_frac"]) == (0, 0.0, None)
    with pytest.raises(ValueError, match="per-agent"):
        aggregate_fencing(per_agent, [a])


def test_fencing_results_are_plain_json() -> None:
    e = piecewise(T, TWO_DIPS)
    m = fencing_metrics(T, *radial(e), Circle(R0))
    ds = dips(T, e)
    run = aggregate_fencing([m], [ds])
    text = json.dumps({"agent": m, "run": run, "dips": [d.to_dict() for d in ds]})
    assert json.loads(text)["run"]["dips"] == 2
    assert all(type(v) in (float, int) for v in m.values())


# --- milling ----------------------------------------------------------------------------------


def milling_track(amp: float, offset: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Approach from e = -10 to e = -1, then orbit a 30 m circle at e = offset + amp sin(...).

    The orbit starts at the phase where e = 0 (so the path is first reached at t0 = 50 s) and
    covers 5 whole periods of the sinusoid with 40 samples each, so over the counted part the
    mean of the sinusoid is 0 and its RMS amp / sqrt 2.
    """
    dt = 0.5
    t_app = np.arange(0.0, 50.0, dt)  # 100 samples
    e_app = np.linspace(-10.0, -1.0, len(t_app))
    t_orb = 50.0 + np.arange(200) * dt
    phase0 = math.asin(-offset / amp)
    e_orb = offset + amp * np.sin(2 * math.pi * (t_orb - 50.0) / 20.0 + phase0)
    t = np.concatenate([t_app, t_orb])
    e = np.concatenate([e_app, e_orb])
    theta = 2 * math.pi * t / 300.0  # going round clockwise
    r = R0 + e
    return t, r * np.cos(theta), r * np.sin(theta)


def test_milling_offset_sinusoid_exact() -> None:
    amp = 0.5
    t, x, y = milling_track(amp)
    m = milling_metrics(t, x, y, Circle(R0))
    assert m["reached"] is True
    assert m["t_reach_s"] == pytest.approx(50.0)
    assert m["samples"] == 200
    assert m["mu_m"] == pytest.approx(0.1, abs=1e-9)  # Eq. 22 accuracy
    assert m["sigma_m"] == pytest.approx(amp / math.sqrt(2), abs=1e-9)  # Eq. 22 precision
    e = range_error(x, y, Circle(R0))[100:]
    assert m["mre_m"] == pytest.approx(float(e.max()))
    assert 0.1 + amp - 0.01 < m["mre_m"] <= 0.1 + amp + 1e-9


def test_milling_sigma_equals_rms_of_r_minus_mean_r_on_circle() -> None:
    t, x, y = milling_track(0.3)
    m = milling_metrics(t, x, y, Circle(R0))
    r = np.hypot(x, y)[100:]
    assert m["sigma_m"] == pytest.approx(float(np.sqrt(np.mean((r - r.mean()) ** 2))))  # Eq. 21
    assert m["mu_m"] == pytest.approx(float(r.mean()) - R0)


def test_settle_excludes_the_approach() -> None:
    t, x, y = milling_track(0.5)
    counted = milling_metrics(t, x, y, Circle(R0))
    whole = milling_metrics(t, x, y, Circle(R0), settle="none")
    assert whole["samples"] == 300 and whole["t_reach_s"] == 0.0
    assert whole["mu_m"] < -1.0  # the approach drags the mean far inside
    assert counted["mu_m"] == pytest.approx(0.1, abs=1e-9)
    with pytest.raises(ValueError, match="settle"):
        milling_metrics(t, x, y, Circle(R0), settle="later")


def test_reach_by_sign_change_interpolates_time() -> None:
    t = np.arange(20.0)
    e = np.where(t <= 10.0, -1.0, 1.0)  # jumps from -1 at t=10 to +1 at t=11
    x, y = radial(e)
    m = milling_metrics(t, x, y, Circle(R0))
    assert m["t_reach_s"] == pytest.approx(10.5)
    assert m["samples"] == 9  # t = 11 .. 19
    assert m["mu_m"] == pytest.approx(1.0) and m["sigma_m"] == pytest.approx(0.0, abs=1e-9)
    assert m["mre_m"] == pytest.approx(1.0)


def test_milling_never_reached() -> None:
    t = np.arange(50.0)
    x, y = radial(np.full(50, -5.0))
    m = milling_metrics(t, x, y, Circle(R0))
    assert m == {
        "reached": False,
        "t_reach_s": None,
        "mre_m": None,
        "mu_m": None,
        "sigma_m": None,
        "samples": 0,
    }
    json.dumps(m)
    e, em = milling_series(t, x, y, Circle(R0))
    assert e.size == 0 and em.size == 0


def test_milling_mre_is_zero_when_always_inside() -> None:
    t = np.arange(30.0)
    e = -0.02 - 0.01 * np.sin(t)  # within 0.05 m from the start, never outside
    m = milling_metrics(t, *radial(e), Circle(R0))
    assert m["t_reach_s"] == 0.0 and m["samples"] == 30
    assert m["mre_m"] == 0.0


def test_milling_on_square_uses_e_not_r() -> None:
    # riding the square path 0.2 m outside: r varies from 30 to 42 m, e is a constant 0.2
    # (never within 0.05 m of the path, so count the whole record)
    sq = parse_shape("square:60")
    theta = np.linspace(0.0, 2 * math.pi, 721)[:-1]
    r = sq.r_d_array(theta) + 0.2
    t = np.arange(len(theta), dtype=float)
    x, y = r * np.cos(theta), r * np.sin(theta)
    assert milling_metrics(t, x, y, sq)["reached"] is False
    m = milling_metrics(t, x, y, sq, settle="none")
    assert m["mu_m"] == pytest.approx(0.2)
    assert m["sigma_m"] == pytest.approx(0.0, abs=1e-9)
    assert float(np.std(r)) > 3.0  # what the naive RMS of r - mean r would have reported


def test_aggregate_milling_pooled() -> None:
    a = (np.array([1.0, 3.0]), np.array([-1.0, 1.0]))  # mean 2
    b = (np.array([10.0, 10.0, 10.0, 14.0]), np.array([-1.0, -1.0, -1.0, 3.0]))  # mean 11
    never = (np.zeros(0), np.zeros(0))
    run = aggregate_milling([a, b, never])
    assert run["mre_m"] == pytest.approx(14.0)
    assert run["mu_m"] == pytest.approx(48.0 / 6)
    assert run["sigma_m"] == pytest.approx(math.sqrt(14.0 / 6))
    assert (run["samples"], run["agents"], run["agents_reached"]) == (6, 3, 2)
    nothing = aggregate_milling([never])
    assert (nothing["mu_m"], nothing["sigma_m"], nothing["mre_m"]) == (None, None, None)
    with pytest.raises(ValueError, match="agent 0"):
        aggregate_milling([(np.zeros(2), np.zeros(3))])


def test_aggregate_milling_from_series_matches_single_agent() -> None:
    t, x, y = milling_track(0.5)
    single = milling_metrics(t, x, y, Circle(R0))
    run = aggregate_milling([milling_series(t, x, y, Circle(R0))])
    for k in ("mre_m", "mu_m", "sigma_m", "samples"):
        assert run[k] == pytest.approx(single[k])
    json.dumps(run)


def test_outside_summary_counts_unfinished_excursions() -> None:
    from common.metrics import outside_summary

    t = np.arange(0.0, 10.0, 1.0)
    e = np.array([-1, 1, 1, -1, -1, 1, 2, 3, 4, 5], dtype=float)  # the second never returns
    s = outside_summary(t, e)
    assert s["worst_excursion_m"] == 5.0
    assert math.isclose(s["longest_outside_s"], 9.0 - 4.5)
    assert outside_summary(t, -np.ones(10))["longest_outside_s"] == 0.0
