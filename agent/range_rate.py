"""Where an agent's range rate comes from: differenced ranges, Doppler, or both fused.

The paper's HEB (Eqs. 5-9) takes ``u_r`` from two consecutive ranges of the agent's own TDMA slot,
so its update rate falls as ``1 / N`` with ``N`` agents. Its section 2.3 and its conclusion point
at the alternative: the modem measures the Doppler shift of every packet it receives, so every
broadcast of the Floater (whoever's slot it closes) gives every agent an instantaneous radial
speed. This module holds the pure pieces an agent needs for that (no I/O, explicit time):

* :class:`RateNoise`: the documented noise of both sources, as variances, and the weights of
  the fused estimator.
* :class:`RangeTrack`: the range between the agent's own (sparse) ranges, carried forward by
  integrating the Doppler radial speed, optionally as a one-state Kalman filter with delayed
  range measurements.

Sources (``range_rate`` of the scenario):

``differenced`` (the paper): one ``(u_r, psi)`` pair per own range, ``u_r = (r_i - r_{i-1}) /
  (t_i - t_{i-1})`` from the Floater's broadcast, ``psi`` the agent's mean heading between the
  two measurement times.
``doppler``: one pair per broadcast heard (any slot), ``u_r`` the Doppler radial speed the modem
  measured on it (positive separating), ``psi`` the agent's heading at reception (its heading
  history). The range is the latest own range, carried forward to the reception time by the
  integrated Doppler (``carry_range``; without it the latest own range as it is).
``fused``: both kinds of pair in the same FIFO, each weighted by its inverse variance, and the
  estimator solves the weighted least squares of Eq. 7 (see :mod:`agent.estimator`). The range is
  a Kalman filter: predicted by the integrated Doppler, updated by each own range.

Noise model (documented choice)
-------------------------------
Doppler pair: ``var_D = sigma_D^2 + res_D^2 / 12 + floor^2`` (the profile's
``doppler_noise_std_mps``, its resolution as uniform quantisation noise, and a floor).

Differenced pair: two independent range errors of ``var_r = sigma_r^2 + q^2 / 12`` each
(``range_noise_std_m``, ``range_quantum_m``) over the interval ``dt``, so ``var = 2 var_r /
dt^2 + floor^2``. The differenced rate is the *mean* of ``u cos(theta - psi(t))`` over the
interval; with ``theta`` and ``u`` constant that mean is exactly ``R cos(theta - psi_bar)`` where
``psi_bar`` and ``R`` are the direction and length of the mean unit heading vector over the
interval (the circular mean and its mean resultant length). So in the fused window the pair is
``(u_r / R, psi_bar)`` with variance ``var / R^2``: a pair taken across a turn counts for less,
and is not biased by it. (The plain ``differenced`` source keeps the paper's pair as it is.)

``floor`` (``rate_floor_mps``, default 0.01 m/s) stands for what neither formula covers (speed
changes, the model of Eq. 5 itself) and keeps a noiseless profile from giving one source an
infinite weight.

Inverse-variance weighting is the minimum-variance linear unbiased combination of independent
measurements (Gauss-Markov; Aitken's generalised least squares), and it needs nothing the agent
does not know: the noise figures of its own modem.

Range between own measurements
------------------------------
``r(t) = r(t_m) + integral_{t_m}^{t} u_r dt`` with ``u_r`` the Doppler samples, linearly
interpolated between samples and held beyond the first and last. A new own range measured at
``t_m`` (it reaches the agent a slot later: the track keeps the samples) either resets the track
(``kalman=False``: the ``doppler`` source) or corrects it (``kalman=True``: ``fused``): the
integral from the previous anchor to ``t_m`` has variance ``P = P_a + var_D * h * (t_m - t_a)``
(white Doppler noise integrated over samples ``h`` apart, a random walk), the range measurement
``var_r``; the gain is ``K = P / (P + var_r)`` and the new anchor at ``t_m`` is ``r_pred + K
(r_meas - r_pred)`` with variance ``(1 - K) P``. With a noiseless range (``paper``) ``K = 1``.
"""

from __future__ import annotations

import bisect
import itertools
import math
from dataclasses import dataclass

__all__ = ["RANGE_RATE_SOURCES", "RangeTrack", "RateNoise"]

RANGE_RATE_SOURCES = ("differenced", "doppler", "fused")
_MIN_VAR = 1e-12  # a noiseless source still gets a finite weight


@dataclass(frozen=True)
class RateNoise:
    """Noise figures of the agent's modem (from the channel profile), see the module doc."""

    doppler_noise_std_mps: float = 0.05
    doppler_resolution_mps: float = 0.01
    range_noise_std_m: float = 0.0
    range_quantum_m: float = 0.0
    rate_floor_mps: float = 0.01

    def __post_init__(self) -> None:
        for name in ("doppler_noise_std_mps", "doppler_resolution_mps", "range_noise_std_m",
                     "range_quantum_m", "rate_floor_mps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (
                    math.isfinite(v) and v >= 0):
                raise ValueError(f"RateNoise.{name} = {v!r} invalid: must be finite and >= 0")

    def doppler_var(self) -> float:
        """Variance of one Doppler radial speed (m/s)^2."""
        return (self.doppler_noise_std_mps ** 2 + self.doppler_resolution_mps ** 2 / 12.0
                + self.rate_floor_mps ** 2)

    def range_var(self) -> float:
        """Variance of one range (m^2)."""
        return self.range_noise_std_m ** 2 + self.range_quantum_m ** 2 / 12.0

    def differenced_var(self, interval_s: float, resultant: float = 1.0) -> float:
        """Variance of a differenced pair over ``interval_s``, corrected by the mean resultant
        length ``resultant`` of the heading over the interval (module doc)."""
        if not (interval_s > 0 and 0 < resultant <= 1.0 + 1e-12):
            raise ValueError(f"interval_s = {interval_s!r}, resultant = {resultant!r} invalid")
        var = 2.0 * self.range_var() / interval_s ** 2 + self.rate_floor_mps ** 2
        return var / resultant ** 2

    def doppler_weight(self) -> float:
        return 1.0 / max(self.doppler_var(), _MIN_VAR)

    def differenced_weight(self, interval_s: float, resultant: float = 1.0) -> float:
        return 1.0 / max(self.differenced_var(interval_s, resultant), _MIN_VAR)


class RangeTrack:
    """The agent's range between its own measurements, carried by integrated Doppler.

    ``on_range(t_m, r)`` for each new own range (``t_m`` its measurement time), ``on_doppler(t,
    u)`` for each Doppler sample (times not decreasing), ``range_at(t)`` for the range now. See
    the module doc for the model. Samples older than ``horizon_s`` before the anchor are dropped.
    """

    def __init__(self, noise: RateNoise | None = None, *, kalman: bool = False,
                 carry: bool = True, horizon_s: float = 120.0,
                 estimate_bias: bool = False, bias_q: float = 1e-7) -> None:
        self.noise = noise or RateNoise()
        self.kalman = kalman
        # Doppler bias (beyond the paper, issue 12): with ``estimate_bias`` the Kalman filter has
        # a second state, a constant bias ``b`` of the Doppler speeds (clock offsets, sound-speed
        # error, see docs/channel.md), observed through the ranges: r(t_m) = r(t_a) +
        # integral(d - b). ``bias_q``: its random-walk variance per second.
        self.estimate_bias = estimate_bias
        self.bias_q = bias_q
        self.bias = 0.0
        self.p_bias = 0.05 ** 2
        self.p_rb = 0.0
        self.carry = carry
        self.horizon_s = horizon_s
        self._t: list[float] = []
        self._u: list[float] = []
        self.t_anchor: float | None = None
        self.r_anchor: float | None = None
        self.p_anchor = 0.0  # variance of r_anchor
        self.innovations = 0

    def on_doppler(self, t: float, u: float) -> None:
        if not (math.isfinite(t) and math.isfinite(u)):
            return
        if self._t and t < self._t[-1]:
            return
        self._t.append(float(t))
        self._u.append(float(u))
        self._trim()

    def _trim(self) -> None:
        if self.t_anchor is None:
            cut = self._t[-1] - self.horizon_s
        else:
            cut = min(self.t_anchor, self._t[-1]) - self.horizon_s
        k = bisect.bisect_left(self._t, cut)
        if k > 64:
            del self._t[:k]
            del self._u[:k]

    def _u_at(self, t: float) -> float:
        ts, us = self._t, self._u
        i = bisect.bisect_right(ts, t)
        if i == 0:
            return us[0]
        if i == len(ts):
            return us[-1]
        t0, t1 = ts[i - 1], ts[i]
        return us[i - 1] + (us[i] - us[i - 1]) * (t - t0) / (t1 - t0) if t1 > t0 else us[i]

    def integral(self, t0: float, t1: float) -> float:
        """Integral of the interpolated Doppler over ``[t0, t1]`` (negative if ``t1 < t0``)."""
        if not self._t or t1 == t0:
            return 0.0
        if t1 < t0:
            return -self.integral(t1, t0)
        ts = self._t
        lo = bisect.bisect_right(ts, t0)
        hi = bisect.bisect_left(ts, t1)
        knots = [t0, *ts[lo:hi], t1]
        total = 0.0
        for a, b in itertools.pairwise(knots):
            if b > a:
                total += 0.5 * (self._u_at(a) + self._u_at(b)) * (b - a)  # exact: linear pieces
        return total

    def _spacing(self) -> float:
        """Mean spacing of the recent Doppler samples (for the random-walk variance)."""
        n = min(len(self._t), 8)
        if n < 2:
            return 1.0
        return (self._t[-1] - self._t[-n]) / (n - 1)

    def on_range(self, t_m: float, r: float) -> None:
        """A new own range ``r`` measured at ``t_m``."""
        if not (math.isfinite(t_m) and math.isfinite(r)):
            return
        if self.t_anchor is not None and t_m <= self.t_anchor:
            return
        if not self.kalman or self.t_anchor is None or self.r_anchor is None or not self.carry:
            self.t_anchor, self.r_anchor = float(t_m), float(r)
            self.p_anchor = self.noise.range_var()
            return
        dt = t_m - self.t_anchor
        pred = self.r_anchor + self.integral(self.t_anchor, t_m) - self.bias * dt
        p = self.p_anchor + self.noise.doppler_var() * self._spacing() * dt
        var_r = max(self.noise.range_var(), 1e-6 if self.estimate_bias else 0.0)
        if self.estimate_bias:  # two states (r, b): F = [[1, -dt], [0, 1]], H = [1, 0]
            p_rr = p - 2 * dt * self.p_rb + dt * dt * self.p_bias
            p_rb = self.p_rb - dt * self.p_bias
            p_bb = self.p_bias + self.bias_q * dt
            s = p_rr + var_r
            k_r, k_b = p_rr / s, p_rb / s
            innov = r - pred
            self.r_anchor = pred + k_r * innov
            self.bias += k_b * innov
            self.p_anchor = (1.0 - k_r) * p_rr
            self.p_rb = (1.0 - k_r) * p_rb
            self.p_bias = p_bb - k_b * p_rb
        else:
            gain = p / (p + var_r) if p + var_r > 0 else 1.0
            self.r_anchor = pred + gain * (r - pred)
            self.p_anchor = (1.0 - gain) * p
        self.t_anchor = float(t_m)
        self.innovations += 1

    def range_at(self, t: float) -> float | None:
        """The range at ``t`` (None before the first own range)."""
        if self.r_anchor is None or self.t_anchor is None:
            return None
        if not self.carry:
            return self.r_anchor
        return max(0.0, self.r_anchor + self.integral(self.t_anchor, t)
                   - self.bias * (t - self.t_anchor))
