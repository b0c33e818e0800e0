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

Poorly conditioned window (the headings span less than ``min_spread_deg``, default 10 deg): the
least-squares fit still exists but the component of ``K`` across the mean heading is set by
noise, so ``theta`` can jump by up to 180 deg between two updates. This is the steady state of
Milling (the heading turns by about 3 deg over a window of five 1 s updates) and of straight runs
inside a fence. There the estimator uses the constant-speed assumption of Eq. 5 instead: with
``A`` the surge speed learned from the last well-conditioned fits (or ``speed_prior_mps``), the
newest pair gives ``cos(theta - psi) = u_r / A``, i.e. two bearings ``psi +- acos(u_r / A)``, and
it takes the one nearer its previous estimate (continuity). Until a speed is known it falls back
to the minimum-norm solution. ``fallback="min-norm"`` keeps the paper's plain least squares in
every case. ``fallback="speed-prior-mean"`` (beyond the paper, for noisy Doppler rates) uses the
weighted mean ``u_r`` and the circular mean heading of the whole window instead of the newest
pair: with ``sigma`` the noise of one ``u_r``, near radial motion ``acos(u_r / A)`` turns a
noise ``e`` into an angle of about ``sqrt(2 e / A)``, so averaging the window's ``n`` pairs first
matters (with ``sigma = 0.05`` m/s, ``A = 0.34`` m/s: about 31 deg for one pair, 15 deg for the
mean of five; and none once the mean reaches ``-A``, where ``theta = psi + pi`` exactly).

Weights (beyond the paper, for the ``fused`` range rate): each pair may carry a weight ``w``, the
inverse variance of its ``u_r``. The fit is then the weighted least squares of Eq. 7 (Aitken's
generalised least squares for independent errors): minimise ``sum w_i (u_r,i - K1 cos psi_i -
K2 sin psi_i)^2``, i.e. ``numpy.linalg.lstsq`` on rows scaled by ``sqrt(w_i)``; this is the
minimum-variance linear unbiased estimate of ``K`` (Gauss-Markov) when the ``w_i`` are the true
inverse variances. The conditioning test stays on the unweighted headings (it is a question of
geometry). With every weight equal (the default 1) the computation is exactly the paper's.

Noise-aware conditioning (``max_theta_std_deg``, used with the Doppler and fused range rates):
when the weights are true inverse variances the fit's covariance is ``(A^T W A)^-1`` and the
standard error of ``theta`` is that of ``K`` across its own direction divided by ``|K|``; the fit
counts as well conditioned when that is at most ``max_theta_std_deg`` (instead of the geometric
10 deg spread test). This accepts a narrow window when the agent moves across the bearing
(where ``u_r`` is most sensitive to ``theta``) and refuses a wider one when it moves nearly
radially with noisy rates, where the geometric test lets a fit through whose bearing noise
alone moves by tens of degrees.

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
    method: str = "lsq"  # "lsq" (Eq. 9), "speed-prior" or "min-norm" (see the module doc)


class BearingEstimator:
    """FIFO window of ``(u_r, psi)`` pairs (Alg. 3/4: add newest, drop oldest) and Eqs. 7-9."""

    FALLBACKS = ("speed-prior", "min-norm", "speed-prior-mean")

    def __init__(
        self,
        window: int = 5,
        rcond: float = 1e-3,
        *,
        min_spread_deg: float = 10.0,
        fallback: str = "speed-prior",
        speed_prior_mps: float | None = None,
        max_theta_std_deg: float | None = None,
    ) -> None:
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f"window = {window!r} invalid: must be an integer >= 1 (Table 3: 5)")
        if not (math.isfinite(rcond) and 0.0 <= rcond < 1.0):
            raise ValueError(f"rcond = {rcond!r} invalid: must be in [0, 1)")
        if fallback not in self.FALLBACKS:
            raise ValueError(f"fallback = {fallback!r} invalid: allowed {self.FALLBACKS}")
        if not (math.isfinite(min_spread_deg) and 0.0 <= min_spread_deg < 180.0):
            raise ValueError(f"min_spread_deg = {min_spread_deg!r} invalid: must be in [0, 180)")
        if max_theta_std_deg is not None and not (
                math.isfinite(max_theta_std_deg) and max_theta_std_deg > 0):
            raise ValueError(f"max_theta_std_deg = {max_theta_std_deg!r} invalid: must be > 0")
        self.max_theta_std = None if max_theta_std_deg is None else math.radians(
            max_theta_std_deg)
        self.window = window
        self.rcond = float(rcond)
        self.fallback = fallback
        # For two headings delta apart the smaller singular value of the (row-normalised) design
        # matrix is sin(delta / 2).
        self._min_sv = math.sin(math.radians(min_spread_deg) / 2.0)
        self.speed_ref = speed_prior_mps
        self._last_theta: float | None = None
        self._samples: deque[tuple[float, float]] = deque(maxlen=window)
        self._weights: deque[float] = deque(maxlen=window)

    def __len__(self) -> int:
        return len(self._samples)

    def clear(self) -> None:
        self._samples.clear()
        self._weights.clear()
        self._last_theta = None

    def add(self, u_r: float, psi: float, weight: float = 1.0) -> None:
        """Append one pair (the oldest drops out when the window is full). Non-finite: ignored.

        ``weight``: inverse variance of ``u_r`` (see the module doc), finite and > 0."""
        if math.isfinite(u_r) and math.isfinite(psi) and math.isfinite(weight) and weight > 0:
            self._samples.append((float(u_r), float(psi)))
            self._weights.append(float(weight))

    def estimate(self) -> Estimate | None:
        """Least-squares ``theta`` (Eqs. 7-9) over the window, or None with no samples."""
        n = len(self._samples)
        if n == 0:
            return None
        data = np.asarray(self._samples, dtype=np.float64)
        u_r, psi = data[:, 0], data[:, 1]
        a = np.column_stack((np.cos(psi), np.sin(psi)))  # Eq. 8: x1, x2
        w = np.asarray(self._weights, dtype=np.float64)
        if np.all(w == w[0]):
            k, _res, rank, sv = np.linalg.lstsq(a, u_r, rcond=self.rcond)  # Eq. 7, min-norm
        else:  # weighted Eq. 7 (module doc); conditioning judged on the plain headings
            sw = np.sqrt(w)
            k, _res, rank, _sv = np.linalg.lstsq(a * sw[:, None], u_r * sw, rcond=self.rcond)
            sv = np.linalg.svd(a, compute_uv=False)
        k1, k2 = float(k[0]), float(k[1])
        spread_ok = rank == 2 and n >= 2 and float(sv[-1]) / math.sqrt(n) >= self._min_sv
        speed = math.hypot(k1, k2)
        if self.max_theta_std is not None and rank == 2 and n >= 2:
            # Weights are inverse variances: the fit's covariance is (A^T W A)^-1, and the
            # bearing's standard error is that of K across its own direction, over |K|.
            aw = a * w[:, None]
            cov = np.linalg.inv(a.T @ aw)
            e_perp = np.array([-k2, k1]) / max(speed, 1e-12)
            theta_std = math.sqrt(max(0.0, float(e_perp @ cov @ e_perp))) / max(speed, 1e-12)
            spread_ok = theta_std <= self.max_theta_std
        if spread_ok:
            theta = wrap_2pi(math.atan2(k2, k1))  # Eq. 9
            if 0.02 < speed < 5.0:  # a plausible surge speed: keep it for the fallback
                self.speed_ref = speed if self.speed_ref is None else (
                    0.7 * self.speed_ref + 0.3 * speed)
            method = "lsq"
        elif (self.fallback != "min-norm" and self.speed_ref is not None
              and self._last_theta is not None):
            ur_n, psi_n = float(u_r[-1]), float(psi[-1])
            if self.fallback == "speed-prior-mean":
                ur_n = float(np.average(u_r, weights=w))
                psi_n = math.atan2(float(np.average(np.sin(psi), weights=w)),
                                   float(np.average(np.cos(psi), weights=w)))
            off = math.acos(max(-1.0, min(1.0, ur_n / self.speed_ref)))
            cands = (wrap_2pi(psi_n + off), wrap_2pi(psi_n - off))
            last = self._last_theta
            theta = min(cands, key=lambda c: abs(math.remainder(c - last, 2 * math.pi)))
            speed = self.speed_ref
            method = "speed-prior"
        else:
            theta = wrap_2pi(math.atan2(k2, k1))  # Eq. 9 on the min-norm solution
            method = "min-norm"
        self._last_theta = theta
        return Estimate(theta=theta, speed=speed, well_conditioned=bool(spread_ok), n=n,
                        method=method)
