"""common.shapes and common.angles: R_d / psi_d against geometry (paper Table 1, Eq. 10)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.angles import circular_mean, wrap_2pi, wrap_pi
from common.shapes import (
    Circle,
    Ellipse,
    Polygon,
    Shape,
    ShapeError,
    Square,
    Star,
    parse_shape,
)

DEG = math.pi / 180.0
SHAPES = [
    "circle:30",
    "square:60",
    "star:30,10",
    "ellipse:40,20",
    "polygon:12,-3;20,15;-7,11;-9,-14;4,-8",
]


def ang_diff(a: float, b: float) -> float:
    return abs(wrap_pi(a - b))


def polyline_distance(p: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> float:
    """Distance from point p to the polyline through (xs, ys)."""
    a = np.column_stack([xs[:-1], ys[:-1]])
    ab = np.column_stack([np.diff(xs), np.diff(ys)])
    s = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
    return float(np.min(np.linalg.norm(p - (a + s[:, None] * ab), axis=1)))


def off_vertex_bearings(shape: Shape, n: int = 73) -> np.ndarray:
    """Bearings at least 0.5 deg away from any polygon vertex (where psi_d jumps)."""
    theta = np.linspace(-math.pi, 3 * math.pi, n)
    if isinstance(shape, Polygon):
        phi = np.arctan2([v[1] for v in shape.vertices], [v[0] for v in shape.vertices])
        keep = [all(ang_diff(t, f) > 0.5 * DEG for f in phi) for t in theta]
        theta = theta[keep]
    return theta


# --- angles -------------------------------------------------------------------------------------


def test_wrap_ranges_and_boundaries() -> None:
    assert wrap_pi(math.pi) == pytest.approx(math.pi)
    assert wrap_pi(-math.pi) == pytest.approx(math.pi)  # (-pi, pi]: -pi maps to +pi
    assert wrap_pi(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_2pi(-math.pi / 2) == pytest.approx(3 * math.pi / 2)
    assert wrap_2pi(2 * math.pi) == 0.0
    assert wrap_2pi(-1e-20) == 0.0  # would round to 2 pi without the fold-back
    a = np.array([-7.0, -math.pi, -1e-20, 0.0, math.pi, 2 * math.pi, 9.0])
    w2, w1 = wrap_2pi(a), wrap_pi(a)
    assert isinstance(w2, np.ndarray) and isinstance(w1, np.ndarray)
    assert np.all((w2 >= 0) & (w2 < 2 * math.pi))
    assert np.all((w1 > -math.pi) & (w1 <= math.pi))
    assert np.allclose(np.cos(w2), np.cos(a)) and np.allclose(np.sin(w1), np.sin(a))


def test_circular_mean() -> None:
    assert circular_mean([350 * DEG, 10 * DEG]) == pytest.approx(0.0, abs=1e-12)
    assert circular_mean([170 * DEG, -170 * DEG]) == pytest.approx(math.pi)
    assert circular_mean([0.0, math.pi / 2], weights=[3.0, 1.0]) == pytest.approx(
        math.atan2(1.0, 3.0)
    )
    with pytest.raises(ValueError, match="undefined"):
        circular_mean([0.0, math.pi])
    with pytest.raises(ValueError, match="no angles"):
        circular_mean([])
    with pytest.raises(ValueError, match="weights"):
        circular_mean([0.0, 1.0], weights=[1.0])


# --- R_d and psi_d against the geometry ---------------------------------------------------------


@pytest.mark.parametrize("spec", SHAPES)
def test_r_d_point_lies_on_outline(spec: str) -> None:
    shape = parse_shape(spec)
    exact = isinstance(shape, Polygon)  # polygon outlines contain the vertices: exact polyline
    xs, ys = shape.outline(n=720 if exact else 20000)
    tol = 1e-9 if exact else 1e-3
    for th in np.linspace(-math.pi, 3 * math.pi, 97):
        r = shape.r_d(th)
        assert r > 0
        p = np.array([r * math.cos(th), r * math.sin(th)])
        assert polyline_distance(p, xs, ys) < tol


@pytest.mark.parametrize("spec", SHAPES)
def test_psi_d_is_the_clockwise_tangent(spec: str) -> None:
    shape = parse_shape(spec)
    h = 1e-5
    for th in off_vertex_bearings(shape):
        p0 = shape.r_d(th - h) * np.array([math.cos(th - h), math.sin(th - h)])
        p1 = shape.r_d(th + h) * np.array([math.cos(th + h), math.sin(th + h)])
        d = p1 - p0  # direction of motion for increasing bearing (D = +1)
        heading = math.atan2(d[1], d[0])  # compass: atan2(east, north)
        psi = shape.psi_d(th)
        assert 0.0 <= psi < 2 * math.pi
        assert ang_diff(psi, heading) < 1e-4


@pytest.mark.parametrize("spec", SHAPES)
def test_direction_minus_one_reverses(spec: str) -> None:
    shape = parse_shape(spec)
    for th in np.linspace(0.0, 2 * math.pi, 50):
        cw, ccw = shape.psi_d(th, 1), shape.psi_d(th, -1)
        assert 0.0 <= ccw < 2 * math.pi
        assert ang_diff(ccw, cw + math.pi) < 1e-12
    with pytest.raises(ShapeError, match="direction"):
        shape.psi_d(0.0, 0)


@pytest.mark.parametrize("spec", SHAPES)
def test_array_forms_match_scalars_and_bearing_wraps(spec: str) -> None:
    shape = parse_shape(spec)
    th = np.linspace(-4 * math.pi, 4 * math.pi, 301)
    r = shape.r_d_array(th)
    psi = shape.psi_d_array(th, -1)
    for i, t in enumerate(th):
        assert r[i] == pytest.approx(shape.r_d(t), rel=1e-12)
        assert r[i] == pytest.approx(shape.r_d(t + 2 * math.pi), rel=1e-9)
        assert ang_diff(psi[i], shape.psi_d(t, -1)) < 1e-12


@pytest.mark.parametrize("spec", SHAPES)
def test_outline_is_closed_and_on_r_d(spec: str) -> None:
    shape = parse_shape(spec)
    xs, ys = shape.outline(90)
    assert xs[0] == pytest.approx(xs[-1]) and ys[0] == pytest.approx(ys[-1])
    assert len(xs) >= 91
    assert np.allclose(np.hypot(xs, ys), shape.r_d_array(np.arctan2(ys, xs)), rtol=1e-9)


def test_circle_eq10() -> None:
    c = Circle(30.0)
    for th in np.linspace(-3.0, 9.0, 41):
        assert c.r_d(th) == 30.0
        assert ang_diff(c.psi_d(th), th + 90 * DEG) < 1e-12  # Eq. 10
        assert ang_diff(c.psi_d(th, -1), th - 90 * DEG) < 1e-12
    assert c.psi_d(0.0) == pytest.approx(math.pi / 2)  # due north of the Floater: heading east


def test_square_against_table_1() -> None:
    L = 60.0
    sq = Square(L)
    assert sorted(sq.vertices) == sorted(
        [(30.0, 30.0), (30.0, -30.0), (-30.0, 30.0), (-30.0, -30.0)]
    )
    # edges: north side (bearing 0) heads east, east side south, south side west, west side north
    assert sq.psi_d(0.0) == pytest.approx(90 * DEG)
    assert sq.psi_d(90 * DEG) == pytest.approx(180 * DEG)
    assert sq.psi_d(180 * DEG) == pytest.approx(270 * DEG)
    assert sq.psi_d(270 * DEG) == pytest.approx(0.0, abs=1e-12)
    for th in off_vertex_bearings(sq, 181):
        psi = sq.psi_d(th)
        assert min(ang_diff(psi, k * 90 * DEG) for k in range(4)) < 1e-12  # step function
        # Table 1: R_d = L / (2 cos(theta + alpha)), alpha = psi_d + 90 deg, holds in magnitude
        table = L / (2 * math.cos(th + psi + 90 * DEG))
        assert abs(table) == pytest.approx(sq.r_d(th), rel=1e-12)
        # with this project's signs the exact form has alpha = 90 deg - psi_d (outward normal)
        assert L / (2 * math.cos(th + 90 * DEG - psi)) == pytest.approx(sq.r_d(th), rel=1e-12)
    assert sq.r_d(45 * DEG) == pytest.approx(30 * math.sqrt(2))


def test_polygon_vertex_uses_edge_leaving_clockwise() -> None:
    sq = Square(60.0)
    corner = math.atan2(30.0, 30.0)  # NE corner; the clockwise edge leaving it is the east side
    assert sq.r_d(corner) == pytest.approx(30 * math.sqrt(2))
    assert sq.psi_d(corner) == pytest.approx(180 * DEG)
    assert sq.psi_d(corner - 1e-9) == pytest.approx(90 * DEG)  # just before: the north side


def test_star_vertices_and_concave_points() -> None:
    st = Star(30.0, 10.0)
    for k in range(4):
        assert st.r_d(k * 90 * DEG) == pytest.approx(30.0)
        assert st.r_d(45 * DEG + k * 90 * DEG) == pytest.approx(10 * math.sqrt(2))
    # first segment (30, 0) -> (10, 10): slope m_s = -1/2, heading atan2(10, -20)
    assert st.psi_d(10 * DEG) == pytest.approx(math.atan2(10.0, -20.0))
    assert st.psi_d(10 * DEG, -1) == pytest.approx(wrap_2pi(math.atan2(10.0, -20.0) + math.pi))
    # concave: the midpoint bearing of a segment is closer than both ends would suggest
    assert st.r_d(20 * DEG) < 30.0


def test_ellipse_on_axes() -> None:
    el = Ellipse(40.0, 20.0)
    assert el.r_d(0.0) == pytest.approx(40.0)
    assert el.r_d(90 * DEG) == pytest.approx(20.0)
    assert el.r_d(180 * DEG) == pytest.approx(40.0)
    assert el.r_d(270 * DEG) == pytest.approx(20.0)
    assert el.psi_d(0.0) == pytest.approx(90 * DEG)
    assert el.psi_d(90 * DEG) == pytest.approx(180 * DEG)
    assert el.psi_d(180 * DEG) == pytest.approx(270 * DEG)
    assert el.psi_d(270 * DEG) == pytest.approx(0.0, abs=1e-12)
    for th in np.linspace(0.0, 2 * math.pi, 37):
        r = el.r_d(th)
        x, y = r * math.cos(th), r * math.sin(th)
        assert (x / 40.0) ** 2 + (y / 20.0) ** 2 == pytest.approx(1.0)


def test_ellipse_equal_axes_is_circle() -> None:
    el, c = Ellipse(25.0, 25.0), Circle(25.0)
    for th in np.linspace(0.0, 2 * math.pi, 37):
        assert el.r_d(th) == pytest.approx(c.r_d(th))
        assert ang_diff(el.psi_d(th), c.psi_d(th)) < 1e-12


def test_polygon_winding_order_does_not_matter() -> None:
    verts = [(12.0, -3.0), (20.0, 15.0), (-7.0, 11.0), (-9.0, -14.0), (4.0, -8.0)]
    a, b = Polygon(verts), Polygon(verts[::-1])
    for th in np.linspace(0.0, 2 * math.pi, 61):
        assert a.r_d(th) == pytest.approx(b.r_d(th))
        assert a.psi_d(th) == pytest.approx(b.psi_d(th))


# --- refusals -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("verts", "words"),
    [
        # C-shape: origin inside the material, but the notch makes rays cross three times
        (
            [(10, 10), (-10, 10), (-10, -10), (10, -10), (10, -5), (2, -5), (2, 5), (10, 5)],
            "not star-shaped",
        ),
        ([(5, 5), (5, 15), (15, 15), (15, 5)], "outside"),  # origin not inside
        ([(0, -5), (10, -5), (10, 5), (0, 5)], "lies on edge"),  # origin on the boundary
        (
            [(math.cos(a), math.sin(a)) for a in np.arange(5) * 4 * math.pi / 5],
            "self-intersecting",
        ),  # pentagram
        ([(10, 0), (0, 10), (-10, 0), (-5, 0), (-5, -10)], "lies along a ray"),  # radial edge
        ([(1, 0), (0, 1)], "at least 3"),
        ([(10, 0), (10, 0), (0, 10), (-10, -10)], "coincide"),
        ([(10, 0), (float("nan"), 1), (0, 10)], "finite"),
    ],
)
def test_bad_polygons_refused(verts: list[tuple[float, float]], words: str) -> None:
    with pytest.raises(ShapeError, match=words):
        Polygon(verts)


@pytest.mark.parametrize(
    ("spec", "words"),
    [
        ("circle:-1", "radius must be positive"),
        ("circle:0", "radius must be positive"),
        ("circle:abc", "'abc' is not a number"),
        ("circle:nan", "not finite"),
        ("hexagon:3", "unknown shape 'hexagon'"),
        ("star:10,30", "0 < r_in < r_out"),
        ("star:30", "expected 2"),
        ("ellipse:1,2,3", "expected 2"),
        ("square", "missing ':'"),
        ("polygon:1,2;3,4", "at least 3"),
        ("polygon:1,2;3", "expected 2"),
        ("polygon:5,5;5,15;15,15;15,5", "outside"),
    ],
)
def test_parse_errors_name_spec_problem_and_forms(spec: str, words: str) -> None:
    with pytest.raises(ShapeError) as info:
        parse_shape(spec)
    msg = str(info.value)
    assert repr(spec) in msg
    assert words in msg
    assert "allowed forms" in msg and "circle:R" in msg and "polygon:x1,y1;x2,y2" in msg


def test_constructor_errors() -> None:
    with pytest.raises(ShapeError, match="square: side L must be positive"):
        Square(float("inf"))
    with pytest.raises(ShapeError, match="ellipse: semi-axis b"):
        Ellipse(3.0, -1.0)
    with pytest.raises(ShapeError, match="0 < r_in < r_out"):
        Star(10.0, 10.0)


@pytest.mark.parametrize(
    "spec",
    [
        *SHAPES,
        "circle:30.5",
        "square:0.1",
        "star:30,10.25",
        "ellipse:1e-3,7",
        "polygon:1,0;0,1;-1,0;0,-1.5",
    ],
)
def test_spec_round_trip(spec: str) -> None:
    shape = parse_shape(spec)
    again = parse_shape(shape.spec())
    assert again == shape
    assert again.spec() == shape.spec()
    assert type(again) is type(shape)
    for th in np.linspace(0.0, 2 * math.pi, 13):
        assert again.r_d(th) == shape.r_d(th)


def test_spec_text_and_names() -> None:
    assert Circle(30).spec() == "circle:30"
    assert Square(60).spec() == "square:60"
    assert Star(30, 10).spec() == "star:30,10"
    assert Ellipse(40, 20.5).spec() == "ellipse:40,20.5"
    assert parse_shape("  Circle : 30 ").spec() == "circle:30"
    assert [parse_shape(s).name for s in SHAPES] == [
        "circle",
        "square",
        "star",
        "ellipse",
        "polygon",
    ]
    assert parse_shape("square:60") != parse_shape("polygon:30,-30;30,30;-30,30;-30,-30")
