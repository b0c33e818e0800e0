"""HEB bearing estimator (Eqs. 5-9).

The agent moves at surge ``u`` with heading ``psi``; seen from the Floater it lies at bearing
``theta`` (compass, clockwise from north), so its range rate is (Eq. 5)

    u_r = u cos(theta - psi) = K1 cos(psi) + K2 sin(psi),   K1 = A cos(theta), K2 = A sin(theta)

(Eqs. 6-8, ``A = u``). Over a FIFO window of ``(u_r, psi)`` pairs, ``(K1, K2)`` is the least
squares fit and ``theta = atan2(K2, K1)`` (Eq. 9), ``A = hypot(K1, K2)``.

Rank-deficient window (all headings the same, or nearly, or a single sample): only the component
of ``K`` along the common heading is observable. We return the **minimum-norm** least-squares
solution (``numpy.linalg.lstsq``), ``K = mean(u_r) * (cos psi, sin psi)``, so ``theta = psi`` when
the agent moves away (``u_r > 0``) and ``theta = psi + pi`` when it closes in (``u_r < 0``), with
``well_conditioned=False``. This is the sensible fallback: it is exact for radial motion (the
common case right after a fencing turn towards the centre), and otherwise still says on which
side of the agent the Floater is. With ``u_r == 0`` exactly it gives ``K = 0`` and ``theta = 0``
(no information, ``speed == 0``).

"Nearly the same": singular values of the design matrix below ``rcond`` times the largest are
treated as zero. For two headings ``delta`` apart the ratio is ``tan(delta / 2)``, so the default
``rcond = 1e-3`` treats headings within about 0.1 deg of each other as one direction; the slow
heading change of steady circle milling (about 0.65 deg/s at 0.34 m/s on 30 m) stays full rank.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from common.angles import wrap_2pi

__all__ = ["BearingEstimator", "Estimate"]


@dataclass(frozen=True)
class Estimate:
    """Eq. 9 result: ``theta`` in [0, 2pi), ``speed = A = hypot(K1, K2)`` (m/s)."""

    theta: float
    speed: float
    well_conditioned: bool
    n: int


class BearingEstimator:
    """FIFO window of ``(u_r, psi)`` pairs (Alg. 3/4: add newest, drop oldest) and Eqs. 7-9."""

    def __init__(self, window: int = 5, rcond: float = 1e-3) -> None:
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f"window = {window!r} invalid: must be an integer >= 1 (Table 3: 5)")
        if not (math.isfinite(rcond) and 0.0 <= rcond < 1.0):
            raise ValueError(f"rcond = {rcond!r} invalid: must be in [0, 1)")
        self.window = window
        self.rcond = float(rcond)
        self._samples: deque[tuple[float, float]] = deque(maxlen=window)

    def __len__(self) -> int:
        return len(self._samples)

    def clear(self) -> None:
        self._samples.clear()

    def add(self, u_r: float, psi: float) -> None:
        """Append one pair (the oldest drops out when the window is full). Non-finite: ignored."""
        if math.isfinite(u_r) and math.isfinite(psi):
            self._samples.append((float(u_r), float(psi)))

    def estimate(self) -> Estimate | None:
        """Least-squares ``theta`` (Eqs. 7-9) over the window, or None with no samples."""
        n = len(self._samples)
        if n == 0:
            return None
        data = np.asarray(self._samples, dtype=np.float64)
        u_r, psi = data[:, 0], data[:, 1]
        a = np.column_stack((np.cos(psi), np.sin(psi)))  # Eq. 8: x1, x2
        k, _res, rank, _sv = np.linalg.lstsq(a, u_r, rcond=self.rcond)  # Eq. 7, min-norm
        k1, k2 = float(k[0]), float(k[1])
        return Estimate(
            theta=wrap_2pi(math.atan2(k2, k1)),  # Eq. 9
            speed=math.hypot(k1, k2),
            well_conditioned=bool(rank == 2),
            n=n,
        )
