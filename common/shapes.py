"""Boundary and path shapes centred on the Floater: ``R_d(theta)`` and ``psi_d(theta)``.

Conventions: x is north, y east, angles in radians. ``theta`` is the bearing of the agent seen
from the Floater, so the point at range ``r`` and bearing ``theta`` is
``(x, y) = (r cos theta, r sin theta)``; increasing ``theta`` is clockwise seen from above.
Headings are compass headings (clockwise from north): moving along ``(dx, dy)`` is heading
``atan2(dy, dx)``.

* ``r_d(theta)``: the desired range at bearing ``theta`` (paper Table 1, ``R_d``). Every shape
  here is star-shaped around the Floater: each ray from it crosses the outline exactly once.
* ``psi_d(theta, direction)``: the compass heading of an agent moving along the outline at
  bearing ``theta``. ``direction=+1`` (``D = +1``) is clockwise seen from above (increasing
  ``theta``; Table 1's clockwise ``psi_d``, e.g. ``theta + 90 deg`` for a circle, Eq. 10);
  ``direction=-1`` is the reverse heading (``+ pi``). Always wrapped to ``[0, 2 pi)``.
* ``spec()``: a text form such as ``circle:30`` that :func:`parse_shape` turns back into an
  equal shape.

Spec forms accepted by :func:`parse_shape` (sizes in metres, positive and finite)::

    circle:R            radius R
    square:L            side L, vertices (+-L/2, +-L/2)
    star:R_OUT,R_IN     isotoxal 4-pointed star: tips (+-R_OUT, 0), (0, +-R_OUT),
                        concave points (+-R_IN, +-R_IN); 0 < R_IN < R_OUT (paper: star:30,10)
    ellipse:A,B         semi-axis A along x (north), B along y (east)
    polygon:x1,y1;x2,y2;...   at least 3 vertices, not self-intersecting, with the Floater
                        (0, 0) strictly inside and every ray from it crossing the outline once
"""

from __future__ import annotations

import bisect
import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import ClassVar

import numpy as np

from common.angles import TWO_PI, wrap_2pi

SPEC_FORMS = (
    "circle:R, square:L, star:R_OUT,R_IN (0 < R_IN < R_OUT), ellipse:A,B, "
    "polygon:x1,y1;x2,y2;... (>= 3 vertices, star-shaped around the Floater at (0, 0)); "
    "sizes in metres, positive and finite"
)


class ShapeError(ValueError):
    """A shape spec or shape parameter that cannot describe a valid boundary/path."""


def _fmt(v: float) -> str:
    """Shortest text that parses back to exactly ``v`` (``30.0`` -> ``"30"``)."""
    v = float(v)
    if v.is_integer() and abs(v) < 1e15:
        return str(int(v))
    return repr(v)


def _positive(name: str, value: float, what: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ShapeError(f"{what}: {name} must be a number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        raise ShapeError(f"{what}: {name} must be positive and finite, got {value!r}")
    return v


def _check_direction(direction: int) -> None:
    if direction not in (1, -1):
        raise ShapeError(
            f"direction must be +1 (clockwise, increasing bearing) or -1 (counter-clockwise), "
            f"got {direction!r}"
        )


class Shape(ABC):
    """A closed outline around the Floater, star-shaped with respect to it."""

    name: ClassVar[str] = "shape"

    @abstractmethod
    def r_d_array(self, theta: np.ndarray) -> np.ndarray:
        """Vectorised :meth:`r_d`."""

    @abstractmethod
    def _heading_cw_array(self, theta: np.ndarray) -> np.ndarray:
        """Compass heading for ``D = +1`` at bearings ``theta`` already in ``[0, 2 pi)``."""

    @abstractmethod
    def spec(self) -> str:
        """Text form that :func:`parse_shape` turns back into an equal shape."""

    def r_d(self, theta: float) -> float:
        """Desired range (m) at bearing ``theta`` (Table 1, ``R_d``)."""
        return float(self.r_d_array(np.array([float(theta)]))[0])

    def psi_d(self, theta: float, direction: int = 1) -> float:
        """Desired compass heading at bearing ``theta`` in ``[0, 2 pi)`` (Table 1, ``psi_d``).

        ``direction=+1`` follows the outline clockwise (increasing bearing), ``-1`` reverses it.
        """
        return float(self.psi_d_array(np.array([float(theta)]), direction)[0])

    def psi_d_array(self, theta: np.ndarray, direction: int = 1) -> np.ndarray:
        """Vectorised :meth:`psi_d`."""
        _check_direction(direction)
        h = self._heading_cw_array(wrap_2pi(np.asarray(theta, dtype=float)))
        if direction == -1:
            h = h + math.pi
        return wrap_2pi(h)

    def outline(self, n: int = 360) -> tuple[np.ndarray, np.ndarray]:
        """Closed outline (last point equals the first) as ``x`` (north) and ``y`` (east) arrays."""
        if n < 3:
            raise ShapeError(f"outline needs n >= 3 points, got {n}")
        theta = np.linspace(0.0, TWO_PI, n + 1)
        theta[-1] = 0.0  # close exactly
        r = self.r_d_array(theta)
        return r * np.cos(theta), r * np.sin(theta)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Shape):
            return NotImplemented
        return type(self) is type(other) and self.spec() == other.spec()

    def __hash__(self) -> int:
        return hash((type(self).__name__, self.spec()))

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.spec()!r})"


class Circle(Shape):
    """Circle of ``radius`` around the Floater (Table 1: ``R_d = R_0``, ``psi_d = theta + 90``)."""

    name: ClassVar[str] = "circle"

    def __init__(self, radius: float) -> None:
        self.radius = _positive("radius", radius, "circle")

    def r_d(self, theta: float) -> float:
        return self.radius

    def r_d_array(self, theta: np.ndarray) -> np.ndarray:
        return np.full(np.shape(theta), self.radius, dtype=float)

    def psi_d(self, theta: float, direction: int = 1) -> float:
        _check_direction(direction)
        # Eq. 10: psi_d = theta + 90 deg clockwise; + 180 deg more counter-clockwise
        return wrap_2pi(float(theta) + math.pi / 2 + (math.pi if direction == -1 else 0.0))

    def _heading_cw_array(self, theta: np.ndarray) -> np.ndarray:
        return theta + math.pi / 2

    def spec(self) -> str:
        return f"circle:{_fmt(self.radius)}"


class Ellipse(Shape):
    """Ellipse with semi-axis ``a`` along x (north) and ``b`` along y (east)."""

    name: ClassVar[str] = "ellipse"

    def __init__(self, a: float, b: float) -> None:
        self.a = _positive("semi-axis a", a, "ellipse")
        self.b = _positive("semi-axis b", b, "ellipse")

    def r_d(self, theta: float) -> float:
        c, s = math.cos(theta), math.sin(theta)
        return self.a * self.b / math.hypot(self.b * c, self.a * s)

    def r_d_array(self, theta: np.ndarray) -> np.ndarray:
        th = np.asarray(theta, dtype=float)
        return self.a * self.b / np.hypot(self.b * np.cos(th), self.a * np.sin(th))

    def _heading_cw_array(self, theta: np.ndarray) -> np.ndarray:
        # tangent = outward normal (x/a^2, y/b^2) turned +90 deg: (-y/b^2, x/a^2)
        r = self.r_d_array(theta)
        x, y = r * np.cos(theta), r * np.sin(theta)
        return np.arctan2(x / self.a**2, -y / self.b**2)

    def spec(self) -> str:
        return f"ellipse:{_fmt(self.a)},{_fmt(self.b)}"


def _cross(ax: float, ay: float, bx: float, by: float) -> float:
    return ax * by - ay * bx


def _segments_intersect(
    p: tuple[float, float],
    q: tuple[float, float],
    r: tuple[float, float],
    s: tuple[float, float],
    eps: float,
) -> bool:
    """Closed segments pq and rs share at least one point (collinear overlap included)."""

    def orient(a: tuple[float, float], b: tuple[float, float], c: tuple[float, float]) -> int:
        v = _cross(b[0] - a[0], b[1] - a[1], c[0] - a[0], c[1] - a[1])
        return 0 if abs(v) <= eps else (1 if v > 0 else -1)

    def on_seg(a: tuple[float, float], b: tuple[float, float], c: tuple[float, float]) -> bool:
        # c collinear with ab: is it within the bounding box of ab?
        return (
            min(a[0], b[0]) - 1e-12 <= c[0] <= max(a[0], b[0]) + 1e-12
            and min(a[1], b[1]) - 1e-12 <= c[1] <= max(a[1], b[1]) + 1e-12
        )

    o1, o2, o3, o4 = orient(p, q, r), orient(p, q, s), orient(r, s, p), orient(r, s, q)
    if o1 != o2 and o3 != o4 and 0 not in (o1, o2, o3, o4):
        return True
    return (
        (o1 == 0 and on_seg(p, q, r))
        or (o2 == 0 and on_seg(p, q, s))
        or (o3 == 0 and on_seg(r, s, p))
        or (o4 == 0 and on_seg(r, s, q))
    )


class Polygon(Shape):
    """Polygon star-shaped around the Floater (Table 1's square and star are special cases).

    ``R_d(theta)`` is the range at which the ray from the Floater at bearing ``theta`` meets the
    edge it crosses; ``psi_d`` is that edge's direction, followed clockwise (increasing bearing)
    for ``D = +1``. Exactly at a vertex the edge *leaving* that vertex clockwise is used, i.e. the
    edge a ``D = +1`` agent enters there (for ``D = -1`` this is the reverse of the edge the agent
    has just left). The vertices may be given in either winding order.
    """

    name: ClassVar[str] = "polygon"

    def __init__(self, vertices: Sequence[tuple[float, float]]) -> None:
        what = self._what()
        try:
            pts = [(float(x), float(y)) for x, y in vertices]
        except (TypeError, ValueError):
            raise ShapeError(f"{what}: vertices must be (x, y) number pairs") from None
        if len(pts) < 3:
            raise ShapeError(f"{what}: needs at least 3 vertices, got {len(pts)}")
        if not all(math.isfinite(c) for p in pts for c in p):
            raise ShapeError(f"{what}: vertex coordinates must be finite")
        self.vertices: tuple[tuple[float, float], ...] = tuple(pts)
        self._validate(pts, what)

        # internal order: increasing bearing (D = +1), starting at the smallest bearing
        area2 = sum(_cross(*pts[i], *pts[(i + 1) % len(pts)]) for i in range(len(pts)))
        ordered = pts if area2 > 0 else pts[::-1]
        bearings = [wrap_2pi(math.atan2(y, x)) for x, y in ordered]
        k0 = min(range(len(ordered)), key=bearings.__getitem__)
        ordered = ordered[k0:] + ordered[:k0]
        self._vx = np.array([p[0] for p in ordered])
        self._vy = np.array([p[1] for p in ordered])
        self._phi = np.array(bearings[k0:] + bearings[:k0])
        self._phi_list: list[float] = self._phi.tolist()
        nx, ny = np.roll(self._vx, -1), np.roll(self._vy, -1)
        self._dx, self._dy = nx - self._vx, ny - self._vy
        self._pxq = self._vx * ny - self._vy * nx  # cross(P, Q) of each edge
        self._heading = wrap_2pi(np.arctan2(self._dy, self._dx))

    def _what(self) -> str:
        return self.name

    @staticmethod
    def _validate(pts: list[tuple[float, float]], what: str) -> None:
        n = len(pts)
        scale = max(max(abs(x), abs(y)) for x, y in pts)
        eps = 1e-12 * scale * scale
        edges = [(pts[i], pts[(i + 1) % n]) for i in range(n)]
        for i, (p, q) in enumerate(edges):
            if math.hypot(q[0] - p[0], q[1] - p[1]) <= 1e-9 * scale:
                raise ShapeError(f"{what}: vertices {i} and {(i + 1) % n} coincide at {p}")
        # simple polygon: non-adjacent edges must not touch, adjacent ones must not fold back
        for i in range(n):
            for j in range(i + 1, n):
                p, q = edges[i]
                r, s = edges[j]
                adjacent = j == i + 1 or (i == 0 and j == n - 1)
                if adjacent:
                    # shared vertex is fine; a collinear fold-back (overlap) is not
                    shared, a, b = (q, p, s) if j == i + 1 else (p, q, r)
                    u = (a[0] - shared[0], a[1] - shared[1])
                    v = (b[0] - shared[0], b[1] - shared[1])
                    if abs(_cross(*u, *v)) <= eps and u[0] * v[0] + u[1] * v[1] > 0:
                        raise ShapeError(
                            f"{what}: edges {i} and {j} overlap (the outline folds back at "
                            f"{shared}); the polygon is self-intersecting"
                        )
                elif _segments_intersect(p, q, r, s, eps):
                    raise ShapeError(
                        f"{what}: edges {i} ({p} -> {q}) and {j} ({r} -> {s}) intersect; "
                        "the polygon is self-intersecting"
                    )
        crosses = [_cross(*p, *q) for p, q in edges]
        for i, ((p, q), c) in enumerate(zip(edges, crosses, strict=True)):
            dot = p[0] * q[0] + p[1] * q[1]
            if abs(c) <= eps and dot <= 0:
                raise ShapeError(
                    f"{what}: the Floater (0, 0) lies on edge {i} ({p} -> {q}); "
                    "it must be strictly inside"
                )
        winding = (
            sum(
                math.atan2(c, p[0] * q[0] + p[1] * q[1])
                for (p, q), c in zip(edges, crosses, strict=True)
            )
            / TWO_PI
        )
        if abs(winding) < 0.5:
            raise ShapeError(
                f"{what}: the Floater (0, 0) is outside the polygon; it must be strictly inside"
            )
        sign = 1.0 if winding > 0 else -1.0
        for i, ((p, q), c) in enumerate(zip(edges, crosses, strict=True)):
            if c * sign <= eps:
                kind = (
                    "lies along a ray from" if abs(c) <= eps else "runs backwards in bearing around"
                )
                raise ShapeError(
                    f"{what}: not star-shaped around the Floater (0, 0): edge {i} ({p} -> {q}) "
                    f"{kind} the origin, so some ray from the origin meets the outline more than "
                    "once"
                )

    def _edge_index(self, theta: np.ndarray) -> np.ndarray:
        """Edge crossed by the ray at each bearing (``theta`` in ``[0, 2 pi)``)."""
        k = np.searchsorted(self._phi, theta, side="right") - 1
        return np.where(k < 0, len(self._phi) - 1, k)  # below the first vertex: closing edge

    def r_d(self, theta: float) -> float:
        th = wrap_2pi(float(theta))
        k = bisect.bisect_right(self._phi_list, th) - 1
        c, s = math.cos(th), math.sin(th)
        # ray r (cos, sin) meets P + s (Q - P): r = cross(P, Q) / cross(u, Q - P)
        return float(self._pxq[k] / (c * self._dy[k] - s * self._dx[k]))

    def r_d_array(self, theta: np.ndarray) -> np.ndarray:
        th = wrap_2pi(np.asarray(theta, dtype=float))
        k = self._edge_index(th)
        return self._pxq[k] / (np.cos(th) * self._dy[k] - np.sin(th) * self._dx[k])

    def _heading_cw_array(self, theta: np.ndarray) -> np.ndarray:
        return self._heading[self._edge_index(theta)]

    def outline(self, n: int = 360) -> tuple[np.ndarray, np.ndarray]:
        """Closed outline: ``n`` evenly spaced bearings plus every vertex, in bearing order."""
        if n < 3:
            raise ShapeError(f"outline needs n >= 3 points, got {n}")
        theta = np.unique(np.concatenate([np.linspace(0.0, TWO_PI, n, endpoint=False), self._phi]))
        r = self.r_d_array(theta)
        x, y = r * np.cos(theta), r * np.sin(theta)
        return np.append(x, x[0]), np.append(y, y[0])

    def spec(self) -> str:
        return "polygon:" + ";".join(f"{_fmt(x)},{_fmt(y)}" for x, y in self.vertices)


class Square(Polygon):
    """Square of side ``L`` centred on the Floater with vertices ``(+-L/2, +-L/2)`` (Table 1).

    Table 1's ``R_d = L / (2 cos(theta + alpha))`` with ``alpha = psi_d + 90 deg`` holds in
    magnitude; with this module's sign conventions the exact form is
    ``R_d = L / (2 cos(theta - n))`` with ``n`` the bearing of the edge's outward normal
    (``n = psi_d - 90 deg`` for ``D = +1``).
    """

    name: ClassVar[str] = "square"

    def __init__(self, side: float) -> None:
        self.side = _positive("side L", side, "square")
        h = self.side / 2.0
        super().__init__([(h, -h), (h, h), (-h, h), (-h, -h)])

    def spec(self) -> str:
        return f"square:{_fmt(self.side)}"


class Star(Polygon):
    """Isotoxal 4-pointed star: tips ``(+-r_out, 0)``, ``(0, +-r_out)``, concave points
    ``(+-r_in, +-r_in)`` (paper: ``r_out = 30``, ``r_in = 10``; Table 1's 8 segments)."""

    name: ClassVar[str] = "star"

    def __init__(self, r_out: float, r_in: float) -> None:
        self.r_out = _positive("r_out", r_out, "star")
        self.r_in = _positive("r_in", r_in, "star")
        if not self.r_in < self.r_out:
            raise ShapeError(f"star: needs 0 < r_in < r_out, got r_out={r_out!r}, r_in={r_in!r}")
        o, i = self.r_out, self.r_in
        super().__init__([(o, 0), (i, i), (0, o), (-i, i), (-o, 0), (-i, -i), (0, -o), (i, -i)])

    def spec(self) -> str:
        return f"star:{_fmt(self.r_out)},{_fmt(self.r_in)}"


def _numbers(text: str, count: int | None) -> list[float]:
    parts = [p.strip() for p in text.split(",")]
    if count is not None and len(parts) != count:
        raise ShapeError(f"expected {count} number(s) separated by ',', got {len(parts)}")
    out = []
    for p in parts:
        try:
            v = float(p)
        except ValueError:
            raise ShapeError(f"{p!r} is not a number") from None
        if not math.isfinite(v):
            raise ShapeError(f"{p!r} is not finite")
        out.append(v)
    return out


def parse_shape(spec: str) -> Shape:
    """Shape from its text form, e.g. ``"circle:30"``, ``"star:30,10"`` (see the module doc).

    Raises :class:`ShapeError` naming the spec, the problem and the allowed forms.
    """
    if not isinstance(spec, str):
        raise ShapeError(f"shape spec must be a string, got {spec!r}; allowed forms: {SPEC_FORMS}")
    kind, sep, args = spec.strip().partition(":")
    kind = kind.strip().lower()
    try:
        if not sep:
            raise ShapeError("missing ':' between the shape name and its sizes")
        if kind == "circle":
            return Circle(*_numbers(args, 1))
        if kind == "square":
            return Square(*_numbers(args, 1))
        if kind == "star":
            r_out, r_in = _numbers(args, 2)
            return Star(r_out, r_in)
        if kind == "ellipse":
            a, b = _numbers(args, 2)
            return Ellipse(a, b)
        if kind == "polygon":
            verts = []
            for n, pair in enumerate(args.split(";")):
                if not pair.strip():
                    raise ShapeError(f"vertex {n} is empty (stray ';'?)")
                x, y = _numbers(pair, 2)
                verts.append((x, y))
            return Polygon(verts)
        raise ShapeError(f"unknown shape {kind!r}")
    except ShapeError as exc:
        raise ShapeError(f"bad shape spec {spec!r}: {exc}; allowed forms: {SPEC_FORMS}") from None
