"""The agent's heading history (time-weighted circular mean, linear between samples)."""

from __future__ import annotations

import math

import pytest

from agent.heading_history import HeadingHistory

R = math.radians


def _ang_err(a: float | None, b: float) -> float:
    assert a is not None
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def test_empty_and_uncovered() -> None:
    h = HeadingHistory()
    assert h.at(0.0) is None
    assert h.mean_between(0.0, 1.0) is None
    h.add(10.0, R(45))
    assert h.at(9.9) is None  # before the first sample
    assert h.mean_between(9.0, 10.0) is None
    assert h.at(10.0) == pytest.approx(R(45))


def test_constant_heading() -> None:
    h = HeadingHistory()
    for k in range(11):
        h.add(k * 0.1, R(123))
    assert h.mean_between(0.0, 1.0) == pytest.approx(R(123))
    assert h.at(0.55) == pytest.approx(R(123))


def test_linear_between_samples() -> None:
    h = HeadingHistory()
    h.add(0.0, 0.0)
    h.add(1.0, R(90))
    assert h.at(0.5) == pytest.approx(R(45))
    assert h.mean_between(0.0, 1.0) == pytest.approx(R(45))
    # a sub-interval of a segment
    assert h.mean_between(0.0, 0.5) == pytest.approx(R(22.5))


def test_wrap_the_short_way() -> None:
    h = HeadingHistory()
    h.add(0.0, R(350))
    h.add(1.0, R(10))
    assert _ang_err(h.at(0.5), 0.0) < 1e-9  # not 180
    assert _ang_err(h.mean_between(0.0, 1.0), 0.0) < 1e-9
    assert h.at(0.75) == pytest.approx(R(5))


def test_time_weighted() -> None:
    # a step at t = 1 (two samples at the same time): 0 for 1 s, then 90 deg for 3 s
    h = HeadingHistory()
    h.add(0.0, 0.0)
    h.add(1.0, 0.0)
    h.add(1.0, R(90))
    h.add(4.0, R(90))
    expected = math.atan2(3.0, 1.0)
    assert h.mean_between(0.0, 4.0) == pytest.approx(expected)
    assert h.at(1.0) == pytest.approx(R(90))  # the later sample wins at a step


def test_hold_after_last_sample() -> None:
    h = HeadingHistory(hold_s=1.0)
    h.add(0.0, R(10))
    h.add(1.0, R(20))
    assert h.at(1.8) == pytest.approx(R(20))
    assert h.mean_between(1.0, 2.0) == pytest.approx(R(20))
    assert h.at(2.5) is None
    assert h.mean_between(0.0, 2.5) is None


def test_out_of_order_ignored_and_counted() -> None:
    h = HeadingHistory()
    h.add(1.0, R(10))
    h.add(0.5, R(200))
    h.add(math.nan, R(200))
    h.add(2.0, R(20))
    assert h.rejected == 2
    assert len(h) == 2
    assert h.at(1.5) == pytest.approx(R(15))


def test_horizon_bounds_memory() -> None:
    h = HeadingHistory(horizon_s=10.0)
    for k in range(5001):  # 500 s at 10 Hz
        h.add(k * 0.1, R(30))
    assert len(h) < 10.0 / 0.1 + 70
    assert h.mean_between(100.0, 101.0) is None
    assert h.mean_between(491.0, 500.0) == pytest.approx(R(30))


def test_reversed_interval() -> None:
    h = HeadingHistory()
    h.add(0.0, 0.0)
    h.add(2.0, 0.0)
    with pytest.raises(ValueError, match="before"):
        h.mean_between(1.5, 1.0)
    assert h.mean_between(1.0, 1.0) == pytest.approx(0.0)


def test_full_turn_has_no_mean() -> None:
    h = HeadingHistory()
    for k in range(5):
        h.add(float(k), R(90.0 * k))  # one full turn at a constant rate over 4 s
    assert h.mean_between(0.0, 4.0) is None
    assert h.mean_between(0.0, 2.0) == pytest.approx(R(90.0))
