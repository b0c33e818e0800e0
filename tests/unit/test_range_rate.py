"""Doppler and fused range rate (agent/range_rate.py): noise model, range track, weighted fit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.estimator import BearingEstimator
from agent.heading_history import HeadingHistory
from agent.range_rate import RangeTrack, RateNoise

U = 0.34


def _ang_err(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2 * math.pi))


def test_noise_model_variances() -> None:
    n = RateNoise(doppler_noise_std_mps=0.05, doppler_resolution_mps=0.01,
                  range_noise_std_m=0.2, range_quantum_m=0.047, rate_floor_mps=0.01)
    assert n.doppler_var() == pytest.approx(0.05**2 + 0.01**2 / 12 + 0.01**2)
    assert n.range_var() == pytest.approx(0.2**2 + 0.047**2 / 12)
    # two independent range errors over the interval, plus the floor
    assert n.differenced_var(1.6) == pytest.approx(2 * n.range_var() / 1.6**2 + 0.01**2)
    # a pair taken across a turn (mean resultant 0.5) counts four times less
    assert n.differenced_weight(1.6, 0.5) == pytest.approx(n.differenced_weight(1.6) / 4)
    # the pool's differenced rate over one 1.6 s cycle is far noisier than its Doppler ...
    assert n.differenced_var(1.6) > 10 * n.doppler_var()
    # ... a noiseless profile still gives finite weights (the floor)
    z = RateNoise(0.0, 0.0, 0.0, 0.0, rate_floor_mps=0.0)
    assert math.isfinite(z.doppler_weight()) and math.isfinite(z.differenced_weight(1.0))
    with pytest.raises(ValueError, match="doppler_noise_std_mps"):
        RateNoise(doppler_noise_std_mps=-1.0)


def test_range_track_integrates_doppler_exactly_for_linear_rates() -> None:
    tr = RangeTrack(RateNoise())
    assert tr.range_at(5.0) is None
    for k in range(20):  # u_r = 0.1 + 0.01 t, sampled every second
        tr.on_doppler(float(k), 0.1 + 0.01 * k)
    tr.on_range(2.0, 30.0)
    expected = 30.0 + 0.1 * (12.5 - 2.0) + 0.005 * (12.5**2 - 2.0**2)
    assert tr.range_at(12.5) == pytest.approx(expected, abs=1e-12)
    hold = RangeTrack(RateNoise(), carry=False)
    hold.on_doppler(0.0, 1.0)
    hold.on_range(0.0, 30.0)
    hold.on_doppler(10.0, 1.0)
    assert hold.range_at(10.0) == 30.0  # the latest own range as it is


def test_doppler_track_resets_and_kalman_track_filters_range_noise() -> None:
    rng = np.random.default_rng(3)
    noise = RateNoise(doppler_noise_std_mps=0.05, range_noise_std_m=0.2)
    reset, kf = RangeTrack(noise), RangeTrack(noise, kalman=True)
    err_reset, err_kf = [], []
    t = 0.0
    for k in range(600):  # the agent runs radially out and back: r = 30 + 3 sin(t / 20)
        t = 1.0 * k
        u = 3.0 / 20.0 * math.cos(t / 20.0) + rng.normal(0, 0.05)
        for tr in (reset, kf):
            tr.on_doppler(t, u)
        if k % 10 == 0:  # an own range every 10 broadcasts, noisy
            z = 30 + 3 * math.sin(t / 20.0) + rng.normal(0, 0.2)
            reset.on_range(t, z)
            kf.on_range(t, z)
        if k > 50:
            true = 30 + 3 * math.sin(t / 20.0)
            err_reset.append(reset.range_at(t) - true)  # type: ignore[operator]
            err_kf.append(kf.range_at(t) - true)  # type: ignore[operator]
    assert kf.innovations > 50
    rms_reset = float(np.sqrt(np.mean(np.square(err_reset))))
    rms_kf = float(np.sqrt(np.mean(np.square(err_kf))))
    assert rms_reset == pytest.approx(0.2, rel=0.35)  # dominated by the range noise
    assert rms_kf < 0.85 * rms_reset
    # A noiseless range: gain 1, the Kalman track is the reset track.
    a, b = RangeTrack(RateNoise(), kalman=True), RangeTrack(RateNoise())
    for tr in (a, b):
        tr.on_doppler(0.0, 0.3)
        tr.on_range(0.0, 10.0)
        tr.on_doppler(5.0, 0.3)
        tr.on_range(5.0, 11.0)
    assert a.range_at(6.0) == pytest.approx(b.range_at(6.0)) == pytest.approx(11.3)  # type: ignore[arg-type]


def test_weighted_fit_beats_the_plain_one_on_mixed_noise() -> None:
    """Fused: 4 noisy Doppler pairs and 1 precise differenced pair; weights = 1 / variance."""
    rng = np.random.default_rng(7)
    theta = math.radians(40.0)
    plain_err, weighted_err = [], []
    for _ in range(400):
        plain, weighted = BearingEstimator(5), BearingEstimator(5)
        for h, sd in ((0.0, 0.01), (30.0, 0.08), (60.0, 0.08), (90.0, 0.08), (120.0, 0.08)):
            psi = math.radians(h)
            u = U * math.cos(theta - psi) + rng.normal(0, sd)
            plain.add(u, psi)
            weighted.add(u, psi, 1.0 / sd**2)
        pe, we = plain.estimate(), weighted.estimate()
        assert pe is not None and we is not None
        plain_err.append(_ang_err(pe.theta, theta))
        weighted_err.append(_ang_err(we.theta, theta))
    assert np.sqrt(np.mean(np.square(weighted_err))) < 0.9 * np.sqrt(np.mean(np.square(plain_err)))


def test_equal_weights_are_the_papers_fit_bit_for_bit() -> None:
    a, b = BearingEstimator(5), BearingEstimator(5)
    for h in (0.0, 20.0, 45.0, 80.0, 130.0):
        psi = math.radians(h)
        u = U * math.cos(1.0 - psi) + 0.01 * math.sin(3 * psi)
        a.add(u, psi)
        b.add(u, psi, 400.0)
    ea, eb = a.estimate(), b.estimate()
    assert ea == eb


def test_noise_aware_conditioning_refuses_a_narrow_noisy_window() -> None:
    """Doppler noise 0.05 m/s, five pairs spanning 20 deg, moving nearly radially: theta is
    uncertain by tens of degrees and the fit is refused; moving tangentially it is accepted."""
    w = 1.0 / 0.05**2
    est = BearingEstimator(5, max_theta_std_deg=15.0)
    geo = BearingEstimator(5)  # the paper's geometric test: 20 deg > 10 deg, accepted
    theta = math.radians(190.0)  # heading 0-20 deg: straight at the Floater
    for e in (est, geo):
        e.speed_ref = U
        e._last_theta = theta
        for h in (0.0, 5.0, 10.0, 15.0, 20.0):
            psi = math.radians(h)
            e.add(U * math.cos(theta - psi), psi, w)
    got, ref = est.estimate(), geo.estimate()
    assert got is not None and ref is not None
    assert ref.well_conditioned and ref.method == "lsq"
    assert not got.well_conditioned and got.method == "speed-prior"
    assert _ang_err(got.theta, theta) < 1e-6  # exact data: the fallback is exact too
    wide = BearingEstimator(5, max_theta_std_deg=15.0)
    theta = math.radians(100.0)  # the same headings, now across the bearing: well determined
    for h in (0.0, 5.0, 10.0, 15.0, 20.0):
        psi = math.radians(h)
        wide.add(U * math.cos(theta - psi), psi, w)
    e = wide.estimate()
    assert e is not None and e.well_conditioned


def test_speed_prior_mean_averages_the_window() -> None:
    theta = math.radians(200.0)
    e = BearingEstimator(5, fallback="speed-prior-mean")
    e.speed_ref, e._last_theta = U, theta
    ur = [U * math.cos(theta - 0.5) + d for d in (0.02, -0.02, 0.01, -0.01, 0.0)]
    for u in ur:
        e.add(u, 0.5)
    got = e.estimate()
    assert got is not None and got.method == "speed-prior"
    assert _ang_err(got.theta, theta) < 1e-9  # the noise averages out exactly here
    with pytest.raises(ValueError, match="max_theta_std_deg"):
        BearingEstimator(5, max_theta_std_deg=0.0)


def test_resultant_corrects_a_differenced_rate_across_a_turn() -> None:
    """mean of u cos(theta - psi(t)) over a turn = u R cos(theta - mean psi), exactly."""
    h = HeadingHistory()
    for k in range(0, 101):  # a 90 deg turn in 10 s, sampled at 10 Hz
        h.add(k * 0.1, math.radians(9.0 * k * 0.1))
    theta = math.radians(170.0)
    ts = np.linspace(0.0, 10.0, 100_001)
    mean_ur = float(np.mean(U * np.cos(theta - np.radians(9.0 * ts))))
    got = h.resultant_between(0.0, 10.0)
    assert got is not None
    psi_bar, length = got
    assert psi_bar == pytest.approx(math.radians(45.0))
    assert length == pytest.approx(math.sin(math.pi / 4) / (math.pi / 4), rel=1e-9)
    assert mean_ur / length == pytest.approx(U * math.cos(theta - psi_bar), rel=1e-4)
    assert h.mean_between(0.0, 10.0) == pytest.approx(psi_bar)
