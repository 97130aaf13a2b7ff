"""Certified minimum distances (Property 8): brackets against fine grids + scipy refinement,
degenerate geometry, collision checks and invalid input."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from reference import refined_min
from scipy.optimize import minimize

from planner.bernstein import Bernstein
from planner.distance import (
    MinDistance,
    Polytope,
    Sphere,
    collides,
    curve_obstacle_distance,
    curve_point_distance,
    pairwise_collisions,
    pairwise_temporal_distance,
    spatial_distance,
    temporal_distance,
)
from planner.extrema import norm_sq_rounding
from planner.gjk import gjk_distance


def refined_min_2d(a: Bernstein, b: Bernstein, k: int = 201) -> float:
    """min |a(s) - b(t)|: grid of k x k, then L-BFGS-B on the squared distance (with its
    gradient) from the best grid cells."""
    s, t = np.linspace(a.t0, a.tf, k), np.linspace(b.t0, b.tf, k)
    pa, pb = a(s), b(t)
    dist = np.sqrt(np.square(pa[:, :, None] - pb[:, None, :]).sum(0))
    best = float(dist.min())
    da, db = a.diff(), b.diff()

    def f(x):
        r = a(x[0]) - b(x[1])
        return float(r @ r), np.array([2 * r @ da(x[0]), -2 * r @ db(x[1])])

    for flat in np.argsort(dist, axis=None)[:4]:
        i, j = np.unravel_index(flat, dist.shape)
        res = minimize(f, [s[i], t[j]], jac=True, method="L-BFGS-B",
                       bounds=[(a.t0, a.tf), (b.t0, b.tf)], options={"ftol": 1e-15})
        best = min(best, float(np.sqrt(max(res.fun, 0.0))))
    return best


@st.composite
def curves(draw, dims=(1, 2, 3), max_degree=20):
    d = draw(st.sampled_from(dims))
    n = draw(st.integers(1, max_degree))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    t0 = draw(st.floats(-5, 5))
    return Bernstein(rng.uniform(-10, 10, size=(d, n + 1)), t0, t0 + draw(st.floats(0.1, 10)))


def assert_bracket(res: MinDistance, ref: float, tol: float, floor: float = 0.0):
    """The bracket holds the reference minimum `ref` (an attained value, so at least the
    true minimum: lower <= ref, and upper may beat it but not lose to it by more than
    the gap), with a gap <= tol (or the squared-norm resolution floor)."""
    gap = max(tol, 2.0 * np.sqrt(floor)) + 1e-12
    assert res.lower <= ref + 1e-9
    assert res.upper <= ref + gap + 1e-9
    assert res.upper - res.lower <= gap
    assert res.distance == res.upper
    assert np.isfinite([res.distance, res.lower, res.t_a]).all()
    assert res.distance == pytest.approx(np.linalg.norm(res.point_a - res.point_b), abs=1e-9)


TOLS = st.sampled_from([1e-3, 1e-6, 1e-9])


@given(curves(), TOLS, st.integers(0, 2**32 - 1))
def test_curve_point_bracket(c, tol, seed):
    point = np.random.default_rng(seed).uniform(-12, 12, size=c.dim)
    res = curve_point_distance(c, point, tol)
    true = refined_min(lambda t: np.linalg.norm(c(t) - point[:, None], axis=0), c.t0, c.tf)
    assert_bracket(res, true, tol, float(norm_sq_rounding(c.cpts - point[:, None])))
    np.testing.assert_allclose(res.point_a, c(res.t_a), atol=1e-12)
    assert res.t_b is None


def test_curve_point_takes_the_point_in_any_layout():
    """The point as a list, an int array, a strided view or a read-only array: the same
    answer, bit for bit, as for a contiguous float64 copy, and the point is not changed."""
    c = Bernstein(np.random.default_rng(3).uniform(-5, 5, size=(3, 7)), 1.0, 4.0)
    want = curve_point_distance(c, np.array([1.0, -2.0, 3.0]))
    read_only = np.array([1.0, -2.0, 3.0])
    read_only.flags.writeable = False
    strided = np.array([[1.0, 9.0], [-2.0, 9.0], [3.0, 9.0]])[:, 0]
    for point in ([1, -2, 3], np.array([1, -2, 3]), strided, read_only):
        got = curve_point_distance(c, point)
        for name in ("distance", "lower", "upper", "t_a", "point_a", "point_b"):
            assert np.array_equal(getattr(got, name), getattr(want, name)), (point, name)
        assert got.t_b is None
        assert np.array_equal(point, [1.0, -2.0, 3.0])


@given(curves(), curves(), TOLS, st.floats(-0.5, 0.5))
def test_temporal_bracket_on_the_common_interval(a, b, tol, shift):
    # b's interval overlaps a's: [t0 + shift * T, tf + shift * T]
    b = Bernstein(np.resize(b.cpts, (a.dim, b.degree + 1)),
                  a.t0 + shift * a.duration, a.tf + shift * a.duration)
    res = temporal_distance(a, b, tol)
    t0, tf = max(a.t0, b.t0), min(a.tf, b.tf)
    true = refined_min(lambda t: np.linalg.norm(a(t) - b(t), axis=0), t0, tf)
    scale = np.abs(a.cpts).max() + np.abs(b.cpts).max()
    floor = 4 * (max(a.degree, b.degree) + 1) * np.finfo(float).eps * a.dim * scale**2
    assert_bracket(res, true, tol, floor)
    assert res.t_a == res.t_b and t0 <= res.t_a <= tf


@settings(max_examples=25)
@given(curves(dims=(2, 3), max_degree=10), curves(dims=(2, 3), max_degree=10), TOLS)
def test_spatial_bracket(a, b, tol):
    b = Bernstein(np.resize(b.cpts, (a.dim, b.degree + 1)), b.t0, b.tf)
    res = spatial_distance(a, b, tol)
    assert_bracket(res, refined_min_2d(a, b), tol)
    np.testing.assert_allclose(res.point_a, a(res.t_a), atol=1e-12)
    np.testing.assert_allclose(res.point_b, b(res.t_b), atol=1e-12)
    # spatial separation never exceeds temporal separation on a common interval
    same = Bernstein(b.cpts, a.t0, a.tf)
    assert res.lower <= temporal_distance(a, same, tol).upper + 1e-12


@given(curves(dims=(2, 3)), st.floats(0.0, 5.0), st.integers(0, 2**32 - 1))
def test_sphere_distance_is_centre_distance_minus_radius(c, radius, seed):
    center = np.random.default_rng(seed).uniform(-10, 10, size=c.dim)
    res = curve_obstacle_distance(c, Sphere(center, radius), 1e-6)
    ref = max(refined_min(lambda t: np.linalg.norm(c(t) - center[:, None], axis=0),
                             c.t0, c.tf) - radius, 0.0)
    gap = max(1e-6, 2 * np.sqrt(float(norm_sq_rounding(c.cpts - center[:, None])))) + 1e-12
    assert res.lower <= ref + 1e-9 and res.upper <= ref + gap + 1e-9
    assert res.upper - res.lower <= gap
    if res.distance > 0:
        assert np.linalg.norm(res.point_b - center) == pytest.approx(radius, abs=1e-9)


@settings(max_examples=12)
@given(curves(dims=(2, 3), max_degree=8), st.integers(0, 2**32 - 1))
def test_polytope_distance_against_dense_gjk(c, seed):
    rng = np.random.default_rng(seed)
    verts = rng.uniform(-3, 3, size=(rng.integers(1, 9), c.dim)) + rng.uniform(-8, 8, c.dim)
    res = curve_obstacle_distance(c, Polytope(verts), 1e-6)
    samples = c(np.linspace(c.t0, c.tf, 801)).T
    dense = min(gjk_distance(p[None], verts).distance for p in samples)
    assert res.lower <= dense + 1e-9
    assert res.upper - res.lower <= 1e-6
    assert gjk_distance(res.point_b[None], verts).distance == pytest.approx(0.0, abs=1e-9)


# --- degenerate geometry ---------------------------------------------------------------

def test_coincident_curves():
    a = Bernstein(np.random.default_rng(2).normal(size=(3, 8)))
    t = temporal_distance(a, a, 1e-9)
    s = spatial_distance(a, a, 1e-9)
    assert t.upper == 0.0 and t.lower == 0.0
    assert s.upper <= 1e-9 and s.lower == 0.0
    assert collides(a, a, 0.1) and collides(a, a, 0.1, spatial=True)


def test_zero_length_curve_is_a_point():
    c = Bernstein(np.tile([[1.0], [2.0], [3.0]], (1, 6)), 0.0, 4.0)
    res = curve_point_distance(c, [4.0, 6.0, 3.0], 1e-9)
    assert res.lower == pytest.approx(5.0, abs=1e-9) and res.upper == pytest.approx(5.0, abs=1e-12)
    line = Bernstein([[0.0, 1.0], [0.0, 0.0], [0.0, 0.0]])
    sp = spatial_distance(c, line, 1e-9)
    assert sp.upper == pytest.approx(np.sqrt(13.0), abs=1e-9)
    assert sp.upper - sp.lower <= 1e-9


def test_line_tangent_to_sphere_touches():
    line = Bernstein([[-2.0, 2.0], [1.0, 1.0]])  # y = 1 touches the unit disc at (0, 1)
    res = curve_obstacle_distance(line, Sphere([0.0, 0.0], 1.0), 1e-9)
    assert res.lower == 0.0 and res.upper <= 1e-9
    np.testing.assert_allclose(res.point_a, [0.0, 1.0], atol=1e-6)
    assert not collides(line, Sphere([0.0, -0.1], 1.0), 0.05)
    assert collides(line, Sphere([0.0, -0.1], 1.0), 0.15)


def test_parallel_lines_spatial_and_temporal():
    a = Bernstein([[0.0, 4.0], [0.0, 0.0], [0.0, 0.0]])
    b = Bernstein([[1.0, 5.0], [2.0, 2.0], [0.0, 0.0]])
    s = spatial_distance(a, b, 1e-9)
    assert s.lower == pytest.approx(2.0, abs=1e-9) and s.upper == pytest.approx(2.0, abs=1e-9)
    t = temporal_distance(a, b, 1e-9)  # b is always 1 ahead: sqrt(1 + 4)
    assert t.upper == pytest.approx(np.sqrt(5.0), abs=1e-9)
    assert t.upper - t.lower <= 1e-9


def test_crossing_segments_degree_one():
    a = Bernstein([[-1.0, 1.0], [0.0, 0.0]])
    b = Bernstein([[0.3, 0.3], [-1.0, 1.0]])
    s = spatial_distance(a, b, 1e-9)
    assert s.lower == 0.0 and s.upper <= 1e-9
    assert s.t_a == pytest.approx(0.65, abs=1e-6) and s.t_b == pytest.approx(0.5, abs=1e-6)
    t = temporal_distance(a, b, 1e-9)  # |(-1 + 2t - 0.3, -(-1 + 2t))| is smallest at t = 0.575
    assert t.upper == pytest.approx(np.sqrt(0.045), abs=1e-9)


def test_polytope_touching_and_inside():
    square = Polytope([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    through = Bernstein([[-1.0, 0.5, 2.0], [0.5, 0.5, 0.5]])
    assert curve_obstacle_distance(through, square).upper == 0.0
    above = Bernstein([[-1.0, 2.0], [2.0, 2.0]])
    res = curve_obstacle_distance(above, square, 1e-9)
    assert res.lower == pytest.approx(1.0, abs=1e-9) and res.upper == pytest.approx(1.0, abs=1e-9)
    assert collides(above, square, 1.1) and not collides(above, square, 0.9)


# --- collision checks ------------------------------------------------------------------

@given(curves(dims=(2, 3), max_degree=10), curves(dims=(2, 3), max_degree=10),
       st.floats(0.5, 1.5))
def test_collides_agrees_with_certified_distances(a, b, factor):
    b = Bernstein(np.resize(b.cpts, (a.dim, b.degree + 1)), a.t0, a.tf)
    for spatial, ref in ((False, temporal_distance(a, b, 1e-9)),
                         (True, spatial_distance(a, b, 1e-9))):
        clearance = ref.upper * factor
        if abs(clearance - ref.upper) > 1e-6:
            assert collides(a, b, clearance, spatial=spatial) == (ref.upper < clearance)
    center = b.cpts[:, 0]
    ref = curve_point_distance(a, center, 1e-9)
    clearance = ref.upper * factor
    if abs(clearance - ref.upper) > 1e-6:
        assert collides(a, center, clearance) == (ref.upper < clearance)
        assert collides(a, Sphere(center, 0.25 * clearance), 0.75 * clearance) == (
            ref.upper < clearance)


def test_collides_far_obstacles_and_zero_clearance():
    c = Bernstein(np.random.default_rng(3).normal(size=(3, 9)))
    assert not collides(c, Sphere([100.0, 0.0, 0.0], 1.0), 5.0)
    assert not collides(c, Polytope(np.eye(3) * 50.0), 5.0)
    assert collides(c, c, 0.0)  # coincident: touching everywhere


def test_touching_is_a_collision_at_zero_clearance():
    """Distance exactly 0 (or exactly the clearance) collides; 1 mm more does not."""
    gap = 1e-3
    tangent = Bernstein([[-2.0, 0.0, 2.0], [1.0, 1.0, 1.0]])  # y = 1 touches the unit disc
    assert collides(tangent, Sphere([0.0, 0.0], 1.0), 0.0)
    assert not collides(tangent, Sphere([0.0, -gap], 1.0), 0.0)
    assert collides(tangent, [0.0, 0.0], 1.0)  # at exactly the clearance
    assert not collides(tangent, [0.0, -gap], 1.0)
    through = Bernstein([[0.0, 1.0, 3.0, 4.0], [0.0, 2.0, 2.0, 0.0]], 0.0, 3.0)
    on_curve = through(1.3)
    assert collides(through, on_curve, 0.0)
    assert not collides(through, on_curve + [0.0, 2.0 + gap], 0.0)  # above the curve's top
    # two aircraft at the same place at the same time (t = 0.5) and nowhere else
    a = Bernstein([[-1.0, 1.0], [0.0, 0.0], [0.0, 0.0]])
    b = Bernstein([[0.0, 0.0], [-1.0, 1.0], [0.0, 0.0]])
    lifted = Bernstein(b.cpts + [[0.0], [0.0], [gap]])
    assert collides(a, b, 0.0) and not collides(a, lifted, 0.0)
    # paths crossing at different times: only the spatial check sees it
    late = Bernstein([[0.3, 0.3], [-1.0, 1.0], [0.0, 0.0]])
    assert collides(a, late, 0.0, spatial=True)
    assert not collides(a, Bernstein(late.cpts + [[0.0], [0.0], [gap]]), 0.0, spatial=True)
    square = Polytope([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    along_edge = Bernstein([[-1.0, 2.0], [1.0, 1.0]])  # slides along the top face
    assert collides(along_edge, square, 0.0)
    assert not collides(Bernstein(along_edge.cpts + [[0.0], [gap]]), square, 0.0)
    fleet = [a, b, lifted]
    hits = pairwise_collisions(fleet, 0.0)
    assert hits[0, 1] and hits[1, 0] and not hits[0, 2] and not hits[1, 2]


def test_pairwise_matches_single_pairs():
    rng = np.random.default_rng(5)
    fleet = [Bernstein(rng.normal(size=(3, 9)) * 3.0, 0.0, 10.0) for _ in range(6)]
    pw = pairwise_temporal_distance(fleet, 1e-7)
    hits = pairwise_collisions(fleet, 1.0)
    assert np.isinf(np.diag(pw.upper)).all() and not hits.diagonal().any()
    for i in range(6):
        for j in range(i + 1, 6):
            ref = temporal_distance(fleet[i], fleet[j], 1e-9)
            assert pw.lower[i, j] <= ref.upper + 1e-12 and ref.lower <= pw.upper[i, j] + 1e-12
            assert pw.upper[i, j] - pw.lower[i, j] <= 1e-7
            assert pw.upper[j, i] == pw.upper[i, j]
            assert hits[i, j] == hits[j, i] == (ref.upper < 1.0)


# --- invalid input ---------------------------------------------------------------------

C2 = Bernstein([[0.0, 1.0], [0.0, 1.0]])


@pytest.mark.parametrize(
    ("call", "name"),
    [
        (lambda: curve_point_distance(C2, [0.0, 0.0, 0.0]), "point"),
        (lambda: curve_point_distance(C2, [np.nan, 0.0]), "point"),
        (lambda: curve_point_distance(C2, np.array([np.inf, 0.0])), "point"),
        (lambda: curve_point_distance(C2, np.zeros(4)), "point"),  # as long as a segment
        (lambda: curve_point_distance(C2, np.zeros((2, 1))), "point"),
        (lambda: curve_point_distance(C2, [0.0, 0.0], tol=0.0), "tol"),
        (lambda: curve_point_distance([[0.0, 1.0]], [0.0]), "curve"),
        (lambda: curve_obstacle_distance(C2, "rock"), "obstacle"),
        (lambda: curve_obstacle_distance(C2, Sphere([0.0, 0.0, 0.0], 1.0)), "obstacle"),
        (lambda: Sphere([0.0, 0.0], -1.0), "Sphere.radius"),
        (lambda: Sphere([[0.0, 0.0]], 1.0), "Sphere.center"),
        (lambda: Polytope([[0.0, 0.0, 0.0, 0.0]]), "Polytope.vertices"),
        (lambda: Polytope([[np.inf, 0.0]]), "Polytope.vertices"),
        (lambda: temporal_distance(C2, Bernstein([[0.0, 1.0]])), "b"),
        (lambda: temporal_distance(C2, Bernstein(C2.cpts, 2.0, 3.0)), "share no time"),
        (lambda: spatial_distance(C2, "curve"), "b"),
        (lambda: collides(C2, C2, -1.0), "clearance"),
        (lambda: collides(C2, C2, float("nan")), "clearance"),
        (lambda: collides(C2, Sphere([0.0, 0.0], 1.0), 1.0, spatial=True), "spatial"),
        (lambda: pairwise_collisions([C2], 1.0), "curves"),
        (lambda: pairwise_temporal_distance([C2, Bernstein(C2.cpts, 0.0, 2.0)]), r"curves\[1\]"),
    ],
)
def test_invalid_input_names_the_argument(call, name):
    with pytest.raises(ValueError, match=name):
        call()
