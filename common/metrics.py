"""Fencing and Milling metrics (paper Eqs. 16-22), computed from the TRUE trajectory.

All inputs are one agent's true positions ``x`` (north), ``y`` (east) in metres, sampled at
times ``t`` (seconds, increasing); the Floater may be fixed or move (give its positions as arrays
of the same length). The means below are means over samples, as in the paper, so sample the
trajectory at a fixed rate.

Range error (Eq. 20)
    ``e(t) = r(t) - R_d(theta(t))``: the agent's range from the Floater minus the desired range of
    the shape at the agent's bearing. ``e > 0`` means outside the boundary / path, ``e <= 0``
    inside or on it.

Fencing (Eqs. 16-19)
    A *dip* is a stretch of trajectory outside the boundary: it starts when the agent exits
    (``e`` goes from ``<= 0`` to ``> 0``) and ends when it is back inside (``e`` returns to
    ``<= 0``). Both instants are found by linear interpolation between samples. A dip still open
    when the record ends is not counted, nor is the first stretch if the record starts outside
    (its exit was not seen). The paper's experimental rule for an agent that turns back without
    crossing in (cut the dip at the closest approach) is not applied: such an excursion counts
    as one longer dip.

    * ``p_i`` (peak of dip i, Eq. 16): the largest ``e`` sampled during the dip.
    * MRE, maximum range error (Eq. 17): the largest ``p_i``.
    * MPE, mean peak error (Eq. 18): the mean of the ``p_i``.
    * ART, average return time (Eq. 19): the mean dip duration (return time minus exit time).
    * ``time_outside_frac``: the fraction of the record spent outside (``e > 0``).

    With no dips, MRE, MPE and ART are 0.0. For a whole run the dips of all agents are pooled:
    MRE is the largest peak of any dip, MPE and ART are means over all dips of all agents.

Milling (Eqs. 20-22)
    Counting starts when the agent first reaches its path: the first sample with
    ``|e| <= 0.05 m``, or the first sign change of ``e`` (the time is then the interpolated
    crossing). The approach before that is excluded.

    * MRE, maximum range error: the largest outward error, ``max(0, max e)``.
    * accuracy ``mu`` (Eq. 22): the mean of ``e`` (the bias; ``mean r - R_0`` for a circle).
    * precision ``sigma`` (Eqs. 21-22): the RMS of ``e - mean e``. For a circle this is
      exactly the paper's RMS of ``r - mean r``, because ``R_d`` is constant. For a square, star
      or ellipse ``r`` changes along the path by design, so ``r - mean r`` would measure the
      shape rather than the tracking; ``e - mean e`` measures how much the tracking error
      spreads about its bias, and reduces to the paper's definition on a circle.

    An agent that never reaches its path has ``reached = False`` and MRE, ``mu``, ``sigma`` =
    ``None``. For a whole run the counted samples of all agents are pooled: MRE is the largest,
    ``mu`` the mean of all ``e``, ``sigma`` the RMS of all ``e - mean e`` where each agent's
    own mean is subtracted from its own samples.

Every function returns plain Python ``float``/``int``/``bool``/``None`` values (JSON-ready).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from common.shapes import Shape

REACH_TOL_M = 0.05
SETTLE_MODES = ("first-reach", "none")


@dataclass(frozen=True)
class Dip:
    """One excursion outside the boundary (Eq. 16): exit time, return time, peak ``p_i``."""

    t_start: float
    t_end: float
    peak_m: float

    @property
    def duration_s(self) -> float:
        """Return time ``Delta t_ret`` of this dip (Eq. 19)."""
        return self.t_end - self.t_start

    def to_dict(self) -> dict[str, float]:
        return {**asdict(self), "duration_s": self.duration_s}


def _series(name: str, a: np.ndarray | float, n: int | None = None) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if n is not None:
        if arr.ndim == 0:
            return np.full(n, float(arr))
        if arr.shape != (n,):
            raise ValueError(f"{name} has shape {arr.shape}; expected a scalar or ({n},)")
    elif arr.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return arr


def _times(t: np.ndarray, n: int) -> np.ndarray:
    tt = _series("t", t, n)
    if n > 1 and np.any(np.diff(tt) < 0):
        raise ValueError("t must be non-decreasing")
    return tt


def range_error(
    x: np.ndarray,
    y: np.ndarray,
    shape: Shape,
    floater_x: np.ndarray | float = 0.0,
    floater_y: np.ndarray | float = 0.0,
) -> np.ndarray:
    """``e = r - R_d(theta)`` for every sample (Eq. 20); the Floater may be scalars or arrays."""
    xx = _series("x", x)
    yy = _series("y", y, len(xx))
    dx = xx - _series("floater_x", floater_x, len(xx))
    dy = yy - _series("floater_y", floater_y, len(xx))
    return np.hypot(dx, dy) - shape.r_d_array(np.arctan2(dy, dx))


def _cross_time(t0: float, t1: float, e0: float, e1: float) -> float:
    """Time at which the line through (t0, e0), (t1, e1) is 0 (e0 and e1 on opposite sides)."""
    if e1 == e0:
        return t1
    return t0 + (t1 - t0) * (0.0 - e0) / (e1 - e0)


def dips(t: np.ndarray, e: np.ndarray) -> list[Dip]:
    """Completed dips of the error series ``e(t)`` (see the module doc)."""
    ee = _series("e", e)
    tt = _times(t, len(ee))
    out: list[Dip] = []
    outside = ee > 0.0
    start: int | None = None  # index of the first sample outside in the current dip
    t_exit = 0.0
    for i in range(1, len(ee)):
        if outside[i] and not outside[i - 1]:
            start = i
            t_exit = _cross_time(tt[i - 1], tt[i], ee[i - 1], ee[i])
        elif outside[i - 1] and not outside[i] and start is not None:
            t_ret = _cross_time(tt[i - 1], tt[i], ee[i - 1], ee[i])
            out.append(Dip(float(t_exit), float(t_ret), float(np.max(ee[start:i]))))
            start = None
    return out


def outside_summary(t: np.ndarray, e: np.ndarray) -> dict[str, float]:
    """How far and how long an agent was outside, *unfinished excursions included* (the paper's
    dips of Eqs. 16-19 count only the excursions that came back).

    ``worst_excursion_m``: the largest ``e`` of the record (negative if never outside);
    ``longest_outside_s``: the longest stretch with ``e > 0`` (crossings interpolated; one still
    open at the end counts up to the end, one open at the start from the start);
    ``time_outside_frac``: as in :func:`fencing_metrics`.
    """
    ee = _series("e", e)
    tt = _times(t, len(ee))
    if len(ee) == 0:
        return {"worst_excursion_m": 0.0, "longest_outside_s": 0.0, "time_outside_frac": 0.0}
    longest = 0.0
    t_out: float | None = float(tt[0]) if ee[0] > 0.0 else None
    for i in range(1, len(ee)):
        if ee[i] > 0.0 and not ee[i - 1] > 0.0:
            t_out = _cross_time(tt[i - 1], tt[i], ee[i - 1], ee[i])
        elif ee[i - 1] > 0.0 and not ee[i] > 0.0 and t_out is not None:
            longest = max(longest, _cross_time(tt[i - 1], tt[i], ee[i - 1], ee[i]) - t_out)
            t_out = None
    if t_out is not None:
        longest = max(longest, float(tt[-1]) - t_out)
    return {"worst_excursion_m": float(np.max(ee)), "longest_outside_s": float(longest),
            "time_outside_frac": _time_outside_frac(tt, ee)}


def _time_outside_frac(t: np.ndarray, e: np.ndarray) -> float:
    if len(e) < 2 or t[-1] <= t[0]:
        return float(np.mean(e > 0.0)) if len(e) else 0.0
    total = 0.0
    for i in range(1, len(e)):
        dt = t[i] - t[i - 1]
        a, b = e[i - 1], e[i]
        if a > 0.0 and b > 0.0:
            total += dt
        elif a > 0.0 or b > 0.0:  # one side out: the linearly interpolated part above 0
            total += dt * max(a, b) / (abs(a) + abs(b))
    return float(total / (t[-1] - t[0]))


def _fencing_summary(ds: list[Dip]) -> dict[str, Any]:
    if not ds:
        return {"mre_m": 0.0, "mpe_m": 0.0, "art_s": 0.0, "dips": 0}
    peaks = [d.peak_m for d in ds]
    return {
        "mre_m": float(max(peaks)),  # Eq. 17
        "mpe_m": float(sum(peaks) / len(peaks)),  # Eq. 18
        "art_s": float(sum(d.duration_s for d in ds) / len(ds)),  # Eq. 19
        "dips": len(ds),
    }


def fencing_metrics(
    t: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    shape: Shape,
    floater_x: np.ndarray | float = 0.0,
    floater_y: np.ndarray | float = 0.0,
) -> dict[str, Any]:
    """One agent's Fencing metrics: ``mre_m``, ``mpe_m``, ``art_s``, ``dips``,
    ``time_outside_frac`` (Eqs. 16-19). Use :func:`dips` for the dips themselves."""
    e = range_error(x, y, shape, floater_x, floater_y)
    tt = _times(t, len(e))
    return {**_fencing_summary(dips(tt, e)), "time_outside_frac": _time_outside_frac(tt, e)}


def aggregate_fencing(per_agent: list[dict[str, Any]], all_dips: list[list[Dip]]) -> dict[str, Any]:
    """Run-level Fencing metrics from every agent's dips, pooled.

    ``per_agent`` (the :func:`fencing_metrics` dicts, may be empty) only feeds
    ``time_outside_frac``, the mean over agents (``None`` without it).
    """
    if per_agent and len(per_agent) != len(all_dips):
        raise ValueError(f"{len(per_agent)} per-agent results but {len(all_dips)} dip lists")
    pooled = [d for ds in all_dips for d in ds]
    fracs = [float(a["time_outside_frac"]) for a in per_agent if "time_outside_frac" in a]
    return {
        **_fencing_summary(pooled),
        "time_outside_frac": float(sum(fracs) / len(fracs)) if fracs else None,
        "agents": len(all_dips),
    }


def _settle_index(
    t: np.ndarray, e: np.ndarray, settle: str, tol: float
) -> tuple[int | None, float | None]:
    """First counted sample and the time the path was first reached."""
    if settle not in SETTLE_MODES:
        raise ValueError(f"settle must be one of {SETTLE_MODES}, got {settle!r}")
    if len(e) == 0:
        return None, None
    if settle == "none":
        return 0, float(t[0])
    for i in range(len(e)):
        if abs(e[i]) <= tol:
            return i, float(t[i])
        if i > 0 and (e[i - 1] > 0.0) != (e[i] > 0.0):
            return i, float(_cross_time(t[i - 1], t[i], e[i - 1], e[i]))
    return None, None


def _counted(
    t: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    shape: Shape,
    floater_x: np.ndarray | float,
    floater_y: np.ndarray | float,
    settle: str,
    reach_tol_m: float,
) -> tuple[np.ndarray, float | None]:
    """Counted part of ``e`` and the time the path was first reached (``None``: never)."""
    e = range_error(x, y, shape, floater_x, floater_y)
    k, t_reach = _settle_index(_times(t, len(e)), e, settle, reach_tol_m)
    return (e[k:], t_reach) if k is not None else (e[:0], None)


def milling_series(
    t: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    shape: Shape,
    floater_x: np.ndarray | float = 0.0,
    floater_y: np.ndarray | float = 0.0,
    settle: str = "first-reach",
    reach_tol_m: float = REACH_TOL_M,
) -> tuple[np.ndarray, np.ndarray]:
    """The counted ``e`` and ``e - mean e`` of one agent (empty if it never reached its path);
    feed a list of these to :func:`aggregate_milling`."""
    counted, _ = _counted(t, x, y, shape, floater_x, floater_y, settle, reach_tol_m)
    return counted, counted - (counted.mean() if counted.size else 0.0)


def _milling_summary(e: np.ndarray, em: np.ndarray) -> dict[str, Any]:
    if e.size == 0:
        return {"mre_m": None, "mu_m": None, "sigma_m": None, "samples": 0}
    return {
        "mre_m": float(max(0.0, float(np.max(e)))),
        "mu_m": float(np.mean(e)),  # Eq. 22, accuracy
        "sigma_m": float(math.sqrt(float(np.mean(em**2)))),  # Eqs. 21-22, precision
        "samples": int(e.size),
    }


def milling_metrics(
    t: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    shape: Shape,
    floater_x: np.ndarray | float = 0.0,
    floater_y: np.ndarray | float = 0.0,
    settle: str = "first-reach",
    reach_tol_m: float = REACH_TOL_M,
) -> dict[str, Any]:
    """One agent's Milling metrics: ``reached``, ``t_reach_s``, ``mre_m``, ``mu_m``, ``sigma_m``,
    ``samples`` (Eqs. 20-22). ``settle="none"`` counts the whole record."""
    counted, t_reach = _counted(t, x, y, shape, floater_x, floater_y, settle, reach_tol_m)
    em = counted - (counted.mean() if counted.size else 0.0)
    return {"reached": t_reach is not None, "t_reach_s": t_reach, **_milling_summary(counted, em)}


def aggregate_milling(per_agent_series: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, Any]:
    """Run-level Milling metrics from each agent's counted ``(e, e - mean e)`` (see
    :func:`milling_series`), pooled over all samples of all agents."""
    es = [np.asarray(e, dtype=float).ravel() for e, _ in per_agent_series]
    ems = [np.asarray(em, dtype=float).ravel() for _, em in per_agent_series]
    for i, (e, em) in enumerate(zip(es, ems, strict=True)):
        if e.shape != em.shape:
            raise ValueError(f"agent {i}: e has {e.size} samples but e - mean e has {em.size}")
    e_all = np.concatenate(es) if es else np.zeros(0)
    em_all = np.concatenate(ems) if ems else np.zeros(0)
    return {
        **_milling_summary(e_all, em_all),
        "agents": len(es),
        "agents_reached": sum(1 for e in es if e.size),
    }
