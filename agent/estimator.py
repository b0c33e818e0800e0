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

from agent.plant import steady_surge
from common.angles import wrap_2pi

__all__ = ["BearingEstimator", "DeadReckoning", "Estimate", "PolarTracker", "SurgeModel",
           "slew_mean_heading"]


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
        learn_speed: bool = True,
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
        self.learn_speed = learn_speed  # False: speed_prior_mps is the agent's speed model
        self._last_theta: float | None = None
        self._samples: deque[tuple[float, float]] = deque(maxlen=window)
        self._weights: deque[float] = deque(maxlen=window)

    def __len__(self) -> int:
        return len(self._samples)

    def clear(self) -> None:
        self._samples.clear()
        self._weights.clear()
        self._last_theta = None
        if self.learn_speed:
            self.speed_ref = None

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
        weights = self._weights
        if self.max_theta_std is None and weights.count(weights[0]) == n:
            # Equal weights (the differenced range rate): Eq. 7 in closed form, below.
            k1, k2, rank, sv_min = _lstsq2(self._samples, self.rcond)
            u_r = psi = w = None
        else:
            data = np.asarray(self._samples, dtype=np.float64)
            u_r, psi = data[:, 0], data[:, 1]
            a = np.column_stack((np.cos(psi), np.sin(psi)))  # Eq. 8: x1, x2
            w = np.asarray(weights, dtype=np.float64)
            if np.all(w == w[0]):
                k, _res, rank, sv = np.linalg.lstsq(a, u_r, rcond=self.rcond)  # Eq. 7, min-norm
            else:  # weighted Eq. 7 (module doc); conditioning judged on the plain headings
                sw = np.sqrt(w)
                k, _res, rank, _sv = np.linalg.lstsq(a * sw[:, None], u_r * sw,
                                                     rcond=self.rcond)
                sv = np.linalg.svd(a, compute_uv=False)
            k1, k2, sv_min = float(k[0]), float(k[1]), float(sv[-1])
        spread_ok = rank == 2 and n >= 2 and sv_min / math.sqrt(n) >= self._min_sv
        speed = math.hypot(k1, k2)
        if self.max_theta_std is not None and rank == 2 and n >= 2:
            assert w is not None
            # Weights are inverse variances: the fit's covariance is (A^T W A)^-1, and the
            # bearing's standard error is that of K across its own direction, over |K|.
            aw = a * w[:, None]
            cov = np.linalg.inv(a.T @ aw)
            e_perp = np.array([-k2, k1]) / max(speed, 1e-12)
            theta_std = math.sqrt(max(0.0, float(e_perp @ cov @ e_perp))) / max(speed, 1e-12)
            spread_ok = theta_std <= self.max_theta_std
        if spread_ok:
            theta = wrap_2pi(math.atan2(k2, k1))  # Eq. 9
            if self.learn_speed and 0.02 < speed < 5.0:  # plausible: keep it for the fallback
                self.speed_ref = speed if self.speed_ref is None else (
                    0.7 * self.speed_ref + 0.3 * speed)
            method = "lsq"
        elif (self.fallback != "min-norm" and self.speed_ref is not None
              and self._last_theta is not None):
            ur_n, psi_n = self._samples[-1]
            if self.fallback == "speed-prior-mean":
                data = np.asarray(self._samples, dtype=np.float64)
                u_r, psi = data[:, 0], data[:, 1]
                w = np.asarray(weights, dtype=np.float64)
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


def _lstsq2(samples: deque[tuple[float, float]] | list[tuple[float, float]],
            rcond: float) -> tuple[float, float, int, float]:
    """Eq. 7 for the two unknowns ``K1, K2``, as ``numpy.linalg.lstsq`` gives it (the
    minimum-norm least-squares solution, singular values below ``rcond`` times the largest
    counted as zero) but in closed form: the rows ``(cos psi, sin psi)`` are unit vectors, so
    ``A^T A`` is 2 x 2 with trace ``n``; its eigenvalues are the squared singular values, its
    determinant ``sum_{i<j} sin^2(psi_j - psi_i)`` (Lagrange's identity, no cancellation for
    close headings). Returns ``(K1, K2, rank, smallest singular value)``. Equal to numpy's
    solution to rounding; about 20 times faster on a window of five (numpy's per-call cost)."""
    scc = scs = sss = scb = ssb = 0.0
    psis = []
    for u_r, psi in samples:
        c, s = math.cos(psi), math.sin(psi)
        scc += c * c
        scs += c * s
        sss += s * s
        scb += c * u_r
        ssb += s * u_r
        psis.append(psi)
    det = 0.0
    for i, pi in enumerate(psis):
        for pj in psis[i + 1:]:
            d = math.sin(pj - pi)
            det += d * d
    lam1 = 0.5 * (scc + sss) + math.hypot(0.5 * (scc - sss), scs)
    lam2 = det / lam1 if lam1 > 0.0 else 0.0
    sv1, sv2 = math.sqrt(lam1), math.sqrt(lam2)
    if sv2 > rcond * sv1 and det > 0.0:
        return (sss * scb - scs * ssb) / det, (scc * ssb - scs * scb) / det, 2, sv2
    if lam1 <= 0.0:
        return 0.0, 0.0, 0, 0.0
    # Rank one: K along the principal direction v of A^T A, K = v (v . A^T b) / lam1.
    v1, v2 = (scs, lam1 - scc) if abs(lam1 - scc) >= abs(lam1 - sss) else (lam1 - sss, scs)
    norm = math.hypot(v1, v2)
    if norm == 0.0:  # A^T A = lam1 I: any direction; cannot happen with rank one
        v1, v2, norm = 1.0, 0.0, 1.0
    v1, v2 = v1 / norm, v2 / norm
    f = (v1 * scb + v2 * ssb) / lam1
    return v1 * f, v2 * f, 1, sv2


class PolarTracker:
    """The agent's range and bearing from the Floater between range updates (beyond the paper).

    An extended Kalman filter on the state ``x = (r, theta)``, carried forward by the agent's own
    kinematics (Eq. 5 and its bearing counterpart), with ``psi`` its compass heading and ``u``
    its speed model:

        dr/dt = u cos(theta - psi),    dtheta/dt = u sin(psi - theta) / r

    ``propagate(t, psi)`` integrates them from the last time to ``t`` in steps of at most
    0.5 s (the heading of the leg is the circular mean of the previous and the new compass
    reading), with the covariance ``P <- F P F^T + Q h``, ``F`` the Jacobian of one step and
    ``Q = diag(q_r, q_theta)`` per second (speed and heading errors of the model). The full
    covariance matters: a bearing error makes the range drift (``dr/dtheta = -u sin(theta -
    psi)``), so the ranges alone correct the bearing.

    Measurements reach the agent after they were made. Each is compared with the prediction
    the filter had made for its own time (kept for ``horizon_s``), and the innovation updates the
    present state (the "delayed innovation" form; the error of a leg of a few seconds carries
    over almost unchanged):

    * ``on_range(t_m, r_m, var)``: ``H = (1, 0)``, the modem's variance (at least
      ``min_range_var``);
    * ``on_bearing(t, theta, var)``: the FIFO fit's bearing (Eq. 9), ``H = (0, 1)``, with the
      variance the caller gives; an innovation beyond ``gate`` standard deviations is refused
      (the fit's fallback can pick the mirror bearing), unless ``max_refusals`` in a row were,
      then the filter takes the fit as its new bearing (it had lost track).

    The first range and the first bearing initialise the state.
    """

    def __init__(self, *, q_r: float = 1e-3, q_theta: float = 2e-5,
                 min_range_var: float = 1e-4, horizon_s: float = 120.0,
                 gate: float = 3.0, max_refusals: int = 3) -> None:
        self.q_r, self.q_theta = q_r, q_theta
        self.min_range_var = min_range_var
        self.horizon_s = horizon_s
        self.gate, self.max_refusals = gate, max_refusals
        self.t: float | None = None
        self.r: float | None = None
        self.theta: float | None = None
        self.p = np.diag([1.0, 1.0])
        self.speed: float | None = None
        self.refused = 0
        self.lost = 0
        self._refusals = 0
        self._psi: float | None = None
        self._past: deque[tuple[float, float, float]] = deque()  # (t, r, theta) predicted

    @property
    def ready(self) -> bool:
        return self.r is not None and self.theta is not None and self.t is not None

    def clear(self) -> None:
        self.__init__(q_r=self.q_r, q_theta=self.q_theta,  # type: ignore[misc]
                      min_range_var=self.min_range_var, horizon_s=self.horizon_s,
                      gate=self.gate, max_refusals=self.max_refusals)

    def propagate(self, t: float, psi: float, speed: float | None = None,
                  psi_mean: float | None = None) -> None:
        """Carry the state to ``t`` with the compass heading ``psi`` (now); ``psi_mean``: the
        mean heading of the leg if the caller knows it better (:func:`slew_mean_heading`)."""
        if speed is not None and math.isfinite(speed) and speed > 0:
            self.speed = speed
        psi0 = self._psi if self._psi is not None else psi
        self._psi = psi
        if self.t is None or t <= self.t:
            self.t = t if self.t is None else self.t
            return
        if not self.ready or self.speed is None:
            self.t = t
            return
        assert self.r is not None and self.theta is not None
        dt_total = t - self.t
        steps = max(1, math.ceil(dt_total / 0.5))
        h = dt_total / steps
        psi_m = psi_mean if psi_mean is not None else math.atan2(
            math.sin(psi0) + math.sin(psi), math.cos(psi0) + math.cos(psi))
        r, th, u, p = self.r, self.theta, self.speed, self.p
        q = np.diag([self.q_r * h, self.q_theta * h])
        for _ in range(steps):
            rr = max(r, 0.5)
            c, sn = math.cos(th - psi_m), math.sin(th - psi_m)
            f = np.array([[1.0, -u * sn * h], [u * sn / rr ** 2 * h, 1.0 - u * c / rr * h]])
            r_new = r + u * c * h
            th = th - u * sn / rr * h
            r = max(0.0, r_new)
            p = f @ p @ f.T + q
        self.r, self.theta, self.p = r, wrap_2pi(th), p
        self.t = t
        self._past.append((t, r, self.theta))
        while self._past and self._past[0][0] < t - self.horizon_s:
            self._past.popleft()

    def _predicted_at(self, t: float) -> tuple[float, float] | None:
        """The filter's own prediction of ``(r, theta)`` for the past time ``t``."""
        if not self._past or t < self._past[0][0]:
            return None
        prev = self._past[0]
        for row in self._past:
            if row[0] >= t:
                if row[0] == prev[0]:
                    return row[1], row[2]
                a = (t - prev[0]) / (row[0] - prev[0])
                dth = math.remainder(row[2] - prev[2], 2 * math.pi)
                return prev[1] + a * (row[1] - prev[1]), prev[2] + a * dth
            prev = row
        return prev[1], prev[2]  # after the last prediction: the present state

    def _update(self, innov: float, h: np.ndarray, var: float) -> None:
        assert self.r is not None and self.theta is not None
        s = float(h @ self.p @ h) + var
        k = (self.p @ h) / s
        self.r = max(0.0, self.r + float(k[0]) * innov)
        self.theta = wrap_2pi(self.theta + float(k[1]) * innov)
        self.p = (np.eye(2) - np.outer(k, h)) @ self.p

    def on_range(self, t_m: float, r_m: float, var: float) -> None:
        if not (math.isfinite(t_m) and math.isfinite(r_m)):
            return
        var = max(var, self.min_range_var)
        if self.r is None:
            self.r = r_m
            self.p[0, 0] = var
            self.t = t_m if self.t is None else self.t
            return
        if self.theta is None:
            self.r = r_m
            return
        pred = self._predicted_at(t_m)
        innov = r_m - (pred[0] if pred is not None else self.r)
        if innov ** 2 > self.gate ** 2 * (float(self.p[0, 0]) + var) and abs(innov) > 0.5:
            self._refusals += 1  # the ranges disagree with the track
            if self._refusals >= self.max_refusals:
                self.lose_track()
                self.r = r_m
                return
        else:
            self._refusals = 0
        self._update(innov, np.array([1.0, 0.0]), var)

    def lose_track(self) -> None:
        """Forget the bearing (the ranges disagreed with the track ``max_refusals`` times in a
        row): the next well-conditioned bearing fit starts it again."""
        self.theta = None
        self.lost += 1
        self._refusals = 0
        self._past.clear()
        self.p = np.diag([float(self.p[0, 0]), 1.0])

    def on_rate(self, t: float, u_r: float, psi: float, var: float) -> None:
        """A range rate ``u_r`` at time ``t`` (the middle of a differenced interval, or a
        Doppler's reception) with the heading ``psi`` the agent had: Eq. 5, ``u_r = u cos(theta
        - psi)``, linearised about the filter's bearing for ``t`` (``H = (0, -u sin(theta -
        psi))``: most informative across the bearing, none when moving radially)."""
        if not self.ready or self.speed is None or not (
                math.isfinite(t) and math.isfinite(u_r) and math.isfinite(psi)) or var <= 0:
            return
        pred = self._predicted_at(t)
        th = pred[1] if pred is not None else self.theta
        assert th is not None
        u = self.speed
        innov = u_r - u * math.cos(th - psi)
        h = np.array([0.0, -u * math.sin(th - psi)])
        if innov ** 2 > self.gate ** 2 * (float(h @ self.p @ h) + var) * 4:
            self.refused += 1  # an outlier (or the wrong side): the bearing fit decides
            return
        self._update(innov, h, var)

    def on_bearing(self, t_theta: float, theta: float, var: float) -> None:
        """A bearing fit (Eq. 9) starts the track (and starts it again after it was lost); once
        the track runs the fit is not used: it assumes the bearing constant over its window,
        which the ranges and rates do not need."""
        if not (math.isfinite(t_theta) and math.isfinite(theta)) or var <= 0:
            return
        if self.theta is None:
            self.theta = wrap_2pi(theta)
            self.p[1, 1] = var
            self.p[0, 1] = self.p[1, 0] = 0.0


class DeadReckoning:
    """Where the agent is relative to the Floater between range updates, from ranges alone plus
    its own compass and speed model (beyond the paper; used by the fencing guard).

    The agent integrates its own displacement ``D(t) = int u (cos psi, sin psi) dt`` (x north,
    y east; Eq. 5's kinematics with the compass heading ``psi`` and the speed model ``u``).
    Two ranges ``r_p`` (at ``t_p``) and ``r_m`` (at ``t_m``) and the displacement between them,
    ``s = D(t_m) - D(t_p)``, fix the earlier position up to a mirror about ``s``:

        r_m^2 = r_p^2 + |s|^2 + 2 r_p |s| cos(theta_p - phi_s)

    (the law of cosines; for a short straight leg it is Eq. 5, ``dr = |s| cos(theta - psi)``),
    so ``theta_p = phi_s +- acos(...)``, and the positions now are those plus ``s`` and the
    displacement since. Both hypotheses are carried, each with a weight; at every new range the
    carried ones predict it (a Gaussian likelihood, ``sigma = sigma_m + sigma_per_m |s|``) and
    the new mirror pair inherits the weight of the carried hypothesis it lies near. A leg that
    is not collinear with the last one tells the mirror apart (the wrong hypothesis predicts a
    wrong range); ``resolved`` is a weight of ``resolve_at`` or more. ``prior_theta`` (HEB: the
    bearing of the FIFO fit, Eq. 9) tilts the weights towards that bearing.

    Before two ranges with a displacement between them the bearing is unknown; ``predict``
    then gives no hypothesis and ``worst_range`` the bound ``r + |d|``.
    """

    def __init__(self, *, sigma_m: float = 0.5, sigma_per_m: float = 0.05,
                 min_leg_m: float = 0.3, resolve_at: float = 0.9, history_s: float = 900.0,
                 prior_kappa: float = 2.0) -> None:
        self.sigma_m, self.sigma_per_m = sigma_m, sigma_per_m
        self.min_leg_m, self.resolve_at = min_leg_m, resolve_at
        self.history_s, self.prior_kappa = history_s, prior_kappa
        self.clear()

    def clear(self) -> None:
        self._path: deque[tuple[float, float, float]] = deque()  # (t, Dx, Dy)
        self._psi: float | None = None
        self.fix: tuple[float, float, float, float] | None = None  # (t, r, Dx, Dy) last range
        self.hyps: list[tuple[float, float, float]] = []  # (x, y, w) at the last range's time

    # -- displacement -----------------------------------------------------------------------
    def propagate(self, t: float, psi: float, speed: float,
                  psi_mean: float | None = None) -> None:
        """Integrate the own displacement to ``t`` (heading: ``psi_mean`` if given, else the
        mean of the last and this one)."""
        if not (math.isfinite(t) and math.isfinite(psi)):
            return
        if not self._path:
            self._path.append((t, 0.0, 0.0))
            self._psi = psi
            return
        t0, x0, y0 = self._path[-1]
        if t <= t0:
            self._psi = psi
            return
        psi0 = self._psi if self._psi is not None else psi
        psi_m = psi_mean if psi_mean is not None else math.atan2(
            math.sin(psi0) + math.sin(psi), math.cos(psi0) + math.cos(psi))
        dt = t - t0
        u = speed if math.isfinite(speed) and speed > 0 else 0.0
        self._path.append((t, x0 + u * math.cos(psi_m) * dt, y0 + u * math.sin(psi_m) * dt))
        self._psi = psi
        while len(self._path) > 2 and self._path[1][0] < t - self.history_s:
            self._path.popleft()

    def displacement_at(self, t: float) -> tuple[float, float]:
        """``D(t)``, linearly interpolated (held before the first and after the last sample)."""
        path = self._path
        if not path:
            return 0.0, 0.0
        last = path[-1]
        if t >= last[0]:
            return last[1], last[2]
        if t <= path[0][0]:
            return path[0][1], path[0][2]
        i = len(path) - 2
        while i > 0 and path[i][0] > t:  # ranges are recent: search from the end
            i -= 1
        prev, nxt = path[i], path[i + 1]
        a = (t - prev[0]) / (nxt[0] - prev[0])
        return prev[1] + a * (nxt[1] - prev[1]), prev[2] + a * (nxt[2] - prev[2])

    # -- ranges -----------------------------------------------------------------------------
    def on_range(self, t_m: float, r_m: float, prior_theta: float | None = None) -> None:
        if not (math.isfinite(t_m) and math.isfinite(r_m)) or r_m < 0:
            return
        dx, dy = self.displacement_at(t_m)
        fix, self.fix = self.fix, (t_m, r_m, dx, dy)
        if fix is None:
            return
        sx, sy = dx - fix[2], dy - fix[3]
        leg = math.hypot(sx, sy)
        sig = self.sigma_m + self.sigma_per_m * leg
        carried = []
        for x, y, w in self.hyps:
            cx, cy = x + sx, y + sy
            e = math.hypot(cx, cy) - r_m
            carried.append((cx, cy, w * math.exp(-0.5 * (e / sig) ** 2)))
        new: list[tuple[float, float, float]] = []
        r_p = fix[1]
        if leg >= self.min_leg_m and r_p > 0:
            c = (r_m ** 2 - r_p ** 2 - leg ** 2) / (2.0 * r_p * leg)
            a = math.acos(max(-1.0, min(1.0, c)))
            phi = math.atan2(sy, sx)
            for th in (phi + a, phi - a):
                new.append((r_p * math.cos(th) + sx, r_p * math.sin(th) + sy, 1.0))
        elif carried:  # no usable leg: keep the carried ones at the measured range
            for cx, cy, w in carried:
                n = math.hypot(cx, cy)
                k = r_m / n if n > 1e-9 else 0.0
                new.append((cx * k, cy * k, w))
        if carried and leg >= self.min_leg_m:
            tot = sum(w for *_, w in carried) or 1.0
            pos_sig = 2.0 * sig
            out = []
            for nx, ny, _ in new:
                w = sum(cw / tot * math.exp(-0.5 * (math.hypot(nx - cx, ny - cy) / pos_sig) ** 2)
                        for cx, cy, cw in carried)
                out.append((nx, ny, w + 0.01))
            new = out
        if prior_theta is not None and math.isfinite(prior_theta):
            new = [(x, y, w * math.exp(self.prior_kappa
                                       * (math.cos(math.atan2(y, x) - prior_theta) - 1.0)))
                   for x, y, w in new]
        tot = sum(w for *_, w in new)
        self.hyps = [(x, y, w / tot) for x, y, w in new] if tot > 0 else []

    # -- what it says now ---------------------------------------------------------------------
    @property
    def ready(self) -> bool:
        return bool(self.hyps)

    @property
    def resolved(self) -> bool:
        return bool(self.hyps) and max(w for *_, w in self.hyps) >= self.resolve_at

    def predict(self, t: float) -> list[tuple[float, float, float]]:
        """The hypotheses ``(x, y, w)`` carried to ``t`` (heaviest first)."""
        if self.fix is None:
            return []
        dx, dy = self.displacement_at(t)
        ox, oy = dx - self.fix[2], dy - self.fix[3]
        return sorted(((x + ox, y + oy, w) for x, y, w in self.hyps), key=lambda h: -h[2])

    def worst_range(self, t: float, min_weight: float = 0.05) -> float | None:
        """The largest range now of any hypothesis weighing ``min_weight`` or more; with no
        hypothesis, the bound ``r + |d|`` from the last range."""
        if self.fix is None:
            return None
        hs = [h for h in self.predict(t) if h[2] >= min_weight]
        if hs:
            return max(math.hypot(x, y) for x, y, _ in hs)
        dx, dy = self.displacement_at(t)
        return self.fix[1] + math.hypot(dx - self.fix[2], dy - self.fix[3])

    def inbound_heading(self, t: float, min_weight: float = 0.05) -> float | None:
        """A heading that closes on the Floater under every hypothesis weighing ``min_weight``:
        straight in for one; for two, the bisector of their inward directions (it closes on
        both unless they are nearly opposite). With none (one range so far), back towards
        where the agent started (launched inside the fence: the one place it knows is
        inside). None if nothing is known."""
        if self.fix is None:
            return None
        hs = [h for h in self.predict(t) if h[2] >= min_weight]
        if not hs:
            dx, dy = self.displacement_at(t)  # the launch is at D = 0 (inside the fence)
            return math.atan2(-dy, -dx) if math.hypot(dx, dy) > 1e-6 else None
        vx = vy = 0.0
        for x, y, _ in hs:
            n = math.hypot(x, y)
            if n > 1e-9:
                vx, vy = vx - x / n, vy - y / n
        if math.hypot(vx, vy) < 1e-6:
            x, y, _ = hs[0]
            return math.atan2(-y, -x)
        return math.atan2(vy, vx)


class SurgeModel:
    """The agent's own surge speed from the surge force it commands (beyond the paper: the
    tracker and the dead reckoning otherwise take the steady cruise speed from the start).

    The surge row of the paper's vehicle model, Eqs. 13-14 with ``v = 0``:
    ``m du/dt = f_x - X_uu u|u| - X_u u``, the hull's own coefficients (Table 2; ``m`` dry plus
    added mass), integrated in explicit Euler steps of ``dt_s`` as the plant does. The vehicle
    starts at rest (``u0``). ``advance(t, f_x)`` carries the speed to ``t`` with ``f_x`` held
    since the last call and returns the mean speed over that interval (distance / time), the
    speed a leg of dead reckoning needs; at 0.5 N from rest the vehicle takes about 10 s to
    reach 0.33 m/s and runs 1.3 m less than at cruise speed throughout.
    """

    def __init__(self, mass_kg: float, x_u: float, x_uu: float, *, u0: float = 0.0,
                 dt_s: float = 0.1) -> None:
        if not (mass_kg > 0 and x_u >= 0 and x_uu >= 0 and dt_s > 0):
            raise ValueError(f"surge model: mass {mass_kg!r} > 0, drag {x_u!r}, {x_uu!r} >= 0")
        self.mass_kg, self.x_u, self.x_uu, self.dt_s = mass_kg, x_u, x_uu, dt_s
        self.u0 = u0
        self.u = u0
        self.t: float | None = None
        self.mean = u0  # mean speed over the last interval advanced

    def clear(self) -> None:
        self.u, self.t, self.mean = self.u0, None, self.u0

    def steady(self, f_x: float) -> float:
        """The steady speed at ``f_x``: ``X_uu u|u| + X_u u = f_x`` (Eq. 13 = 0)."""
        return steady_surge(self.x_u, self.x_uu, f_x)

    def advance(self, t: float, f_x: float) -> float:
        if not math.isfinite(t):
            return self.mean
        if self.t is None:
            self.t = t
            return self.u
        if t <= self.t:  # the same instant again (a range and a tick): the same interval's
            return self.mean
        total = t - self.t
        steps = max(1, math.ceil(total / self.dt_s - 1e-9))
        h = total / steps
        u, dist = self.u, 0.0
        for _ in range(steps):
            u += (f_x - self.x_uu * u * abs(u) - self.x_u * u) / self.mass_kg * h
            dist += u * h  # Eq. 15 integrates the updated velocity, as the plant does
        self.u, self.t = u, t
        self.mean = dist / total
        return self.mean


def slew_mean_heading(psi0: float, cmd: float, rate: float, dt: float,
                      steps: int = 20) -> tuple[float, float]:
    """The heading over a leg by Eq. 12: from ``psi0`` towards the command ``cmd`` the shorter
    way round at the constant slew ``rate`` (rad/s), held once there. Returns the direction
    of the leg's mean velocity (the circular mean of the heading over ``dt``) and the heading at
    its end. A loiter that turns 15 deg a tick at a slew of 20 deg/s turns for 0.75 s and holds
    0.25 s: the mean of the two end headings is 1.9 deg behind the leg's real direction, and
    the dead reckoning of a tight circle turns by as much (a 2-3 deg bearing error after the
    three ranges of the start)."""
    d = math.remainder(cmd - psi0, 2.0 * math.pi)
    if dt <= 0 or rate <= 0:
        return psi0, psi0
    turn = min(abs(d) / rate, dt)
    sx = sy = 0.0
    h = dt / steps
    for k in range(steps):
        tk = (k + 0.5) * h
        psi = psi0 + math.copysign(rate * min(tk, turn), d)
        sx, sy = sx + math.cos(psi), sy + math.sin(psi)
    end = psi0 + math.copysign(rate * turn, d)
    return math.atan2(sy, sx), end
