"""The agent's own record of the heading it actually had, by time.

HEB (Eqs. 5-9) pairs each range rate ``u_r`` with the heading the agent had *while* that range
change happened, i.e. between the measurement times of two ranges. The agent feeds every heading
sample it gets from its IMU / vehicle link here and later asks for the mean over an interval.

Model between samples (documented choice): the heading varies **linearly along the shorter way
round** from one sample to the next, so a vehicle slewing at a constant rate is represented
exactly. After the newest sample the heading is held for at most ``hold_s`` seconds (the IMU
report may lag the query slightly); before the oldest retained sample nothing is known.

``mean_between(t0, t1)`` is the circular mean of that piecewise-linear heading, weighted by time:
the integral of the unit vector ``(cos psi, sin psi)`` over ``[t0, t1]`` (computed exactly per
segment), then ``atan2``. A sample at the same time as the previous one is a step (a zero-length
segment).
"""

from __future__ import annotations

import bisect
import itertools
import math

from common.angles import TWO_PI as _TWO_PI
from common.angles import wrap_2pi

__all__ = ["HeadingHistory"]


class HeadingHistory:
    """Ring buffer of ``(t, heading)`` samples covering the last ``horizon_s`` seconds."""

    _TRIM_BATCH = 64  # drop stale samples in batches (amortised O(1) per add)

    def __init__(self, horizon_s: float = 120.0, hold_s: float = 1.0) -> None:
        if not (math.isfinite(horizon_s) and horizon_s > 0.0):
            raise ValueError(f"horizon_s = {horizon_s!r} invalid: must be finite and > 0")
        if not (math.isfinite(hold_s) and hold_s >= 0.0):
            raise ValueError(f"hold_s = {hold_s!r} invalid: must be finite and >= 0")
        self.horizon_s = float(horizon_s)
        self.hold_s = float(hold_s)
        self._t: list[float] = []
        self._h: list[float] = []  # unwrapped: consecutive samples differ by the shorter way
        self.rejected = 0  # out-of-order or non-finite samples ignored

    def __len__(self) -> int:
        return len(self._t)

    @property
    def t_first(self) -> float | None:
        return self._t[0] if self._t else None

    @property
    def t_last(self) -> float | None:
        return self._t[-1] if self._t else None

    def clear(self) -> None:
        self._t.clear()
        self._h.clear()

    def add(self, t: float, heading_rad: float) -> None:
        """Record the heading at time ``t``; ``t`` must not decrease (else ignored and counted)."""
        if not (math.isfinite(t) and math.isfinite(heading_rad)):
            self.rejected += 1
            return
        ts, hs = self._t, self._h
        if ts and t < ts[-1]:
            self.rejected += 1
            return
        # store unwrapped so linear interpolation goes the shorter way (across 0/2pi too)
        if hs:
            last = hs[-1]
            # wrap_pi(heading_rad - last), inlined (the same operations): per vehicle state
            w = math.fmod(float(heading_rad - last), _TWO_PI)
            if w < 0.0:
                w += _TWO_PI
            if w >= _TWO_PI:
                w -= _TWO_PI
            w += 0.0
            h = last + (w - _TWO_PI if w > math.pi else w)
        else:
            h = wrap_2pi(heading_rad)
        ts.append(float(t))
        hs.append(h)
        # _trim() exactly when it has a batch to drop (ts[B] <= cut: bisect's k >= B), without
        # the bisect at every other sample.
        b = self._TRIM_BATCH
        if len(ts) > b and ts[b] <= ts[-1] - self.horizon_s:
            self._trim()

    def _trim(self) -> None:
        cut = self._t[-1] - self.horizon_s
        # keep the last sample at or before the cut so the horizon's start is still covered
        k = bisect.bisect_right(self._t, cut) - 1
        if k >= self._TRIM_BATCH:
            del self._t[:k]
            del self._h[:k]

    def _covered(self, t: float) -> bool:
        if not self._t:
            return False
        t_lo = max(self._t[0], self._t[-1] - self.horizon_s)
        return t_lo <= t <= self._t[-1] + self.hold_s

    def _value(self, t: float) -> float:
        """Unwrapped heading at a covered time ``t``."""
        ts = self._t
        if t >= ts[-1]:
            return self._h[-1]
        i = bisect.bisect_right(ts, t)  # ts[i-1] <= t < ts[i]
        t0, t1 = ts[i - 1], ts[i]
        h0, h1 = self._h[i - 1], self._h[i]
        if t1 == t0:
            return h1
        return h0 + (h1 - h0) * (t - t0) / (t1 - t0)

    def at(self, t: float) -> float | None:
        """Heading at time ``t`` in [0, 2pi), or None if no sample covers ``t``."""
        if not self._covered(t):
            return None
        return wrap_2pi(self._value(t))

    def mean_between(self, t0: float, t1: float) -> float | None:
        """Time-weighted circular mean heading over ``[t0, t1]`` in [0, 2pi), or None.

        None unless the whole interval is covered, and None if the headings cancel out (e.g.
        exactly one full turn: no mean direction). ``t0 == t1`` gives ``at(t0)``; ``t1 < t0`` is a
        ValueError.
        """
        got = self.resultant_between(t0, t1)
        return None if got is None or got[1] <= 1e-9 else got[0]

    def resultant_between(self, t0: float, t1: float) -> tuple[float, float] | None:
        """``(mean heading, mean resultant length)`` over ``[t0, t1]``, or None if not covered.

        The length ``R`` in [0, 1] of the time-averaged unit heading vector: 1 for a constant
        heading, less across a turn. With constant speed ``u`` and bearing ``theta`` the mean of
        ``u cos(theta - psi(t))`` over the interval is exactly ``u R cos(theta - mean)``.
        """
        if t1 < t0:
            raise ValueError(f"mean_between: t1 = {t1!r} is before t0 = {t0!r}")
        if not (self._covered(t0) and self._covered(t1)):
            return None
        if t1 == t0:
            h = self.at(t0)
            return None if h is None else (h, 1.0)
        # breakpoints: t0, the sample times strictly inside (t0, t1), t1
        ts = self._t
        lo = bisect.bisect_right(ts, t0)
        hi = bisect.bisect_left(ts, t1)
        knots = [t0, *ts[lo:hi], t1]
        sx = sy = 0.0
        for a, b in itertools.pairwise(knots):
            dt = b - a
            if dt <= 0.0:
                continue
            # on [a, b] the heading is linear (one segment, or the hold after the last sample)
            ha = self._value_right(a)
            hb = self._value_left(b)
            dh = hb - ha
            if abs(dh) < 1e-9:
                hm = 0.5 * (ha + hb)
                sx += math.cos(hm) * dt
                sy += math.sin(hm) * dt
            else:
                # exact integral of (cos, sin) of a linear angle
                sx += (math.sin(hb) - math.sin(ha)) / dh * dt
                sy += (math.cos(ha) - math.cos(hb)) / dh * dt
        length = min(1.0, math.hypot(sx, sy) / (t1 - t0))
        if length <= 1e-9:
            return (0.0, 0.0)  # the headings cancel out (e.g. one full turn): no mean direction
        return wrap_2pi(math.atan2(sy, sx)), length

    def _value_right(self, t: float) -> float:
        """Heading just after ``t`` (the later sample wins at a step)."""
        ts = self._t
        i = bisect.bisect_right(ts, t)
        if i > 0 and ts[i - 1] == t:
            return self._h[i - 1]
        return self._value(t)

    def _value_left(self, t: float) -> float:
        """Heading just before ``t`` (the earlier sample wins at a step)."""
        ts = self._t
        i = bisect.bisect_left(ts, t)
        if i < len(ts) and ts[i] == t:
            return self._h[i]  # end of the segment that arrives at this sample
        return self._value(t)
