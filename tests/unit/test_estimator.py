"""HEB bearing estimator, Eqs. 5-9."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.estimator import BearingEstimator

R = math.radians
U = 0.34


def _ang_err(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def _feed(est: BearingEstimator, theta: float, headings_deg: list[float], u: float = U) -> None:
    for h in headings_deg:
        psi = R(h)
        est.add(u * math.cos(theta - psi), psi)  # Eq. 5


def test_empty_is_none() -> None:
    assert BearingEstimator().estimate() is None


@pytest.mark.parametrize("theta_deg", [30.0, 120.0, 210.0, 300.0, 0.0, 359.0])
def test_exact_data_all_quadrants(theta_deg: float) -> None:
    est = BearingEstimator(window=5)
    _feed(est, R(theta_deg), [0.0, 50.0, 100.0, 150.0, 200.0])
    e = est.estimate()
    assert e is not None
    assert _ang_err(e.theta, R(theta_deg)) < 1e-9
    assert 0.0 <= e.theta < 2 * math.pi
    assert e.speed == pytest.approx(U)
    assert e.well_conditioned
    assert e.n == 5


def test_noisy_data_roughly() -> None:
    rng = np.random.default_rng(1)
    errors = []
    for _ in range(200):
        theta = rng.uniform(0, 2 * math.pi)
        headings = rng.uniform(0, 360, size=5)
        est = BearingEstimator(window=5)
        for h in headings:
            psi = R(h) + rng.normal(0.0, R(2.0))
            est.add(U * math.cos(theta - R(h)) + rng.normal(0.0, 0.02), psi)
        e = est.estimate()
        assert e is not None
        errors.append(_ang_err(e.theta, theta))
    assert np.median(errors) < R(5.0)


def test_fifo_drops_oldest() -> None:
    est = BearingEstimator(window=3)
    _feed(est, R(250.0), [0.0, 90.0, 180.0])  # wrong bearing, to be pushed out
    _feed(est, R(40.0), [10.0, 70.0, 130.0])
    e = est.estimate()
    assert e is not None
    assert len(est) == 3
    assert _ang_err(e.theta, R(40.0)) < 1e-9
    # one stale sample still inside the window biases the fit
    est2 = BearingEstimator(window=4)
    _feed(est2, R(250.0), [0.0])
    _feed(est2, R(40.0), [10.0, 70.0, 130.0])
    e2 = est2.estimate()
    assert e2 is not None and _ang_err(e2.theta, R(40.0)) > R(1.0)


@pytest.mark.parametrize(("u_r", "expected_deg"), [(0.2, 40.0), (-0.2, 220.0)])
def test_identical_headings_min_norm(u_r: float, expected_deg: float) -> None:
    est = BearingEstimator(window=5)
    for _ in range(5):
        est.add(u_r, R(40.0))
    e = est.estimate()
    assert e is not None
    assert not e.well_conditioned
    assert _ang_err(e.theta, R(expected_deg)) < 1e-9
    assert e.speed == pytest.approx(abs(u_r))


def test_nearly_identical_headings_fall_back() -> None:
    est = BearingEstimator(window=5)
    for k, du in enumerate([0.0, 0.01, -0.01, 0.005, 0.0]):
        est.add(-0.3 + du, R(100.0) + 1e-5 * k)
    e = est.estimate()
    assert e is not None
    assert not e.well_conditioned
    assert _ang_err(e.theta, R(280.0)) < R(0.1)


def test_window_one() -> None:
    est = BearingEstimator(window=1)
    est.add(0.3, R(10.0))
    est.add(-0.3, R(60.0))
    e = est.estimate()
    assert e is not None
    assert e.n == 1
    assert not e.well_conditioned
    assert _ang_err(e.theta, R(240.0)) < 1e-9


def test_non_finite_ignored_and_bad_window() -> None:
    est = BearingEstimator()
    est.add(math.nan, 0.0)
    assert est.estimate() is None
    with pytest.raises(ValueError, match="window"):
        BearingEstimator(window=0)
