"""Angle helpers (radians).

Headings are compass headings (clockwise from north, x north, y east); bearings ``theta`` are
measured the same way, so ``(x, y) = (r cos theta, r sin theta)``.

* :func:`wrap_2pi` maps an angle to ``[0, 2 pi)``.
* :func:`wrap_pi` maps an angle to ``(-pi, pi]``.
* :func:`circular_mean` is the (optionally weighted) mean direction of a set of angles.

``wrap_*`` take a float (returning a float) or a numpy array (returning an array).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import overload

import numpy as np

TWO_PI = 2.0 * math.pi


@overload
def wrap_2pi(a: float) -> float: ...
@overload
def wrap_2pi(a: np.ndarray) -> np.ndarray: ...
def wrap_2pi(a: float | np.ndarray) -> float | np.ndarray:
    """``a`` wrapped to ``[0, 2 pi)``."""
    if isinstance(a, np.ndarray):
        r = np.mod(a.astype(float, copy=False), TWO_PI)
        # np.mod(-1e-20, 2pi) rounds to exactly 2pi; fold it back to 0
        return np.where(r >= TWO_PI, r - TWO_PI, r) + 0.0
    r = math.fmod(float(a), TWO_PI)
    if r < 0.0:
        r += TWO_PI
    if r >= TWO_PI:
        r -= TWO_PI
    return r + 0.0  # turns -0.0 into 0.0


@overload
def wrap_pi(a: float) -> float: ...
@overload
def wrap_pi(a: np.ndarray) -> np.ndarray: ...
def wrap_pi(a: float | np.ndarray) -> float | np.ndarray:
    """``a`` wrapped to ``(-pi, pi]``."""
    if isinstance(a, np.ndarray):
        r = wrap_2pi(a)
        return np.where(r > math.pi, r - TWO_PI, r)
    w = wrap_2pi(float(a))
    return w - TWO_PI if w > math.pi else w


def circular_mean(
    angles: Sequence[float] | np.ndarray,
    weights: Sequence[float] | np.ndarray | None = None,
) -> float:
    """Mean direction ``atan2(sum w sin a, sum w cos a)`` in ``(-pi, pi]``.

    Raises ``ValueError`` when there are no angles, the weights do not match or are negative,
    or the resultant vector is zero (the mean direction is then undefined, e.g. for 0 and pi).
    """
    a = np.asarray(angles, dtype=float).ravel()
    if a.size == 0:
        raise ValueError("circular_mean: no angles given")
    if weights is None:
        w = np.ones_like(a)
    else:
        w = np.asarray(weights, dtype=float).ravel()
        if w.shape != a.shape:
            raise ValueError(
                f"circular_mean: {w.size} weights for {a.size} angles; give one weight per angle"
            )
        if np.any(w < 0) or not np.all(np.isfinite(w)):
            raise ValueError("circular_mean: weights must be finite and >= 0")
    if not np.all(np.isfinite(a)):
        raise ValueError("circular_mean: angles must be finite")
    s = float(np.sum(w * np.sin(a)))
    c = float(np.sum(w * np.cos(a)))
    total = float(np.sum(w))
    if total <= 0.0 or math.hypot(s, c) <= 1e-12 * total:
        raise ValueError("circular_mean: the angles cancel out; their mean direction is undefined")
    return wrap_pi(math.atan2(s, c))
