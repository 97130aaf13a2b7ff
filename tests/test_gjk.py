"""GJK distance between convex hulls against a convex QP (scipy) and geometric facts."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.optimize import minimize

from planner.gjk import gjk_distance


def qp_distance(A: np.ndarray, B: np.ndarray) -> float:
    """min |lam @ A - mu @ B| over the two simplices of convex weights (SLSQP)."""
    m, n = len(A), len(B)

    def f(x):
        r = x[:m] @ A - x[m:] @ B
        return r @ r

    def grad(x):
        r = x[:m] @ A - x[m:] @ B
        return np.concatenate([2 * A @ r, -2 * B @ r])

    in_a = np.r_[np.ones(m), np.zeros(n)]
    cons = [
        {"type": "eq", "fun": lambda x: in_a @ x - 1, "jac": lambda x: in_a},
        {"type": "eq", "fun": lambda x: (1 - in_a) @ x - 1, "jac": lambda x: 1 - in_a},
    ]
    x0 = np.concatenate([np.full(m, 1 / m), np.full(n, 1 / n)])
    res = minimize(f, x0, jac=grad, bounds=[(0, 1)] * (m + n), constraints=cons,
                   method="SLSQP", options={"ftol": 1e-16, "maxiter": 1000})
    return float(np.sqrt(max(res.fun, 0.0)))


@st.composite
def hull_pairs(draw):
    d = draw(st.sampled_from([2, 3]))
    m, n = draw(st.integers(1, 12)), draw(st.integers(1, 12))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    shift = rng.normal(size=d) * draw(st.floats(0.0, 4.0))
    return rng.normal(size=(m, d)), rng.normal(size=(n, d)) + shift


def check_witness(res, A, B):
    """The result's points are convex combinations of the inputs and its bracket holds."""
    for w, P, p in ((res.weights_a, A, res.point_a), (res.weights_b, B, res.point_b)):
        assert np.all(w >= 0.0) and w.sum() == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(w @ P, p, atol=1e-12)
    assert 0.0 <= res.lower_bound <= res.distance
    assert np.isfinite([res.distance, res.lower_bound]).all()
    assert res.distance == pytest.approx(np.linalg.norm(res.point_a - res.point_b), abs=1e-12)


@given(hull_pairs())
def test_matches_convex_qp(pair):
    A, B = pair
    res = gjk_distance(A, B)
    check_witness(res, A, B)
    assert res.distance == pytest.approx(qp_distance(A, B), abs=1e-6)
    assert res.distance - res.lower_bound <= 1e-9


@given(hull_pairs())
def test_symmetric_and_translation_invariant(pair):
    A, B = pair
    ab, ba = gjk_distance(A, B), gjk_distance(B, A)
    assert ab.distance == pytest.approx(ba.distance, abs=1e-9)
    shift = np.full(A.shape[1], 3.7)
    assert gjk_distance(A + shift, B + shift).distance == pytest.approx(ab.distance, abs=1e-9)


def test_single_points_and_identical_sets():
    a, b = np.array([[1.0, 2.0, 3.0]]), np.array([[4.0, 6.0, 3.0]])
    assert gjk_distance(a, b).distance == pytest.approx(5.0, abs=1e-12)
    A = np.random.default_rng(0).normal(size=(7, 3))
    res = gjk_distance(A, A)
    assert res.intersecting and res.lower_bound == 0.0


def test_touching_cubes_and_containment():
    cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
    touching = gjk_distance(cube, cube + [1.0, 0.0, 0.0])
    assert touching.distance == pytest.approx(0.0, abs=1e-12)
    check_witness(touching, cube, cube + [1.0, 0.0, 0.0])
    inner = 0.25 + 0.5 * cube
    assert gjk_distance(cube, inner).intersecting
    apart = gjk_distance(cube, cube + [2.5, 0.0, 0.0])
    assert apart.distance == pytest.approx(1.5, abs=1e-12)
    assert apart.lower_bound == pytest.approx(1.5, abs=1e-12)


def test_point_inside_and_outside_a_tetrahedron():
    tet = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    inside = gjk_distance(tet, [[0.2, 0.2, 0.2]])
    assert inside.intersecting
    check_witness(inside, tet, np.array([[0.2, 0.2, 0.2]]))
    outside = gjk_distance(tet, [[1.0, 1.0, 1.0]])  # nearest face x + y + z = 1
    assert outside.distance == pytest.approx(2.0 / np.sqrt(3.0), abs=1e-12)
    np.testing.assert_allclose(outside.point_a, [1 / 3, 1 / 3, 1 / 3], atol=1e-12)


def test_segments_parallel_skew_and_collinear():
    seg = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    parallel = seg + [0.3, 2.0, 0.0]
    assert gjk_distance(seg, parallel).distance == pytest.approx(2.0, abs=1e-12)
    skew = np.array([[0.5, -1.0, 1.5], [0.5, 1.0, 1.5]])
    res = gjk_distance(seg, skew)
    assert res.distance == pytest.approx(1.5, abs=1e-12)
    np.testing.assert_allclose(res.point_a, [0.5, 0.0, 0.0], atol=1e-12)
    collinear_gap = seg + [3.0, 0.0, 0.0]
    assert gjk_distance(seg, collinear_gap).distance == pytest.approx(2.0, abs=1e-12)
    overlap = seg + [0.5, 0.0, 0.0]
    assert gjk_distance(seg, overlap).intersecting


def test_degenerate_repeated_and_coplanar_points_stay_finite():
    rng = np.random.default_rng(1)
    flat = np.column_stack([rng.normal(size=(9, 2)), np.zeros(9)])  # coplanar in 3-D
    repeated = np.repeat(rng.normal(size=(2, 3)), 5, axis=0)  # a segment given 10 times
    line = np.outer(np.linspace(-1, 1, 6), [1.0, 2.0, -1.0])  # collinear points
    for A in (flat, repeated, line):
        for B in (flat + [0.1, 0.2, 0.5], repeated, line + 1e-9, line):
            res = gjk_distance(A, B)
            check_witness(res, A, B)
            assert res.distance == pytest.approx(qp_distance(A, B), abs=1e-6)


def test_two_dimensional_known_distance_and_large_coordinates():
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    tri = np.array([[2.0, 2.0], [3.0, 2.0], [2.0, 3.0]])
    res = gjk_distance(square, tri)
    assert res.distance == pytest.approx(np.sqrt(2.0), abs=1e-12)
    assert res.point_a.shape == (2,)
    far = gjk_distance(square + 1e3, tri + 1e3)
    assert far.distance == pytest.approx(np.sqrt(2.0), abs=1e-9)


@pytest.mark.parametrize(
    ("a", "b", "name"),
    [
        (np.zeros((0, 3)), np.zeros((1, 3)), "points_a"),
        (np.zeros((2, 3)), np.zeros((2, 4)), "points_b"),
        (np.zeros((2, 3)), np.zeros((2, 2)), "same dimension"),
        (np.array([[np.nan, 0.0]]), np.zeros((1, 2)), "points_a"),
        (np.zeros((1, 2)), np.array([[0.0, np.inf]]), "points_b"),
        (np.zeros(3), np.zeros((1, 3)), "points_a"),
    ],
)
def test_invalid_input_names_the_argument(a, b, name):
    with pytest.raises(ValueError, match=name):
        gjk_distance(a, b)


def test_invalid_tolerance():
    with pytest.raises(ValueError, match="tol"):
        gjk_distance(np.zeros((1, 2)), np.ones((1, 2)), tol=0.0)


@given(hull_pairs(), st.integers(1, 3))
def test_early_stop_keeps_a_certified_bracket(pair, max_iter):
    # stopped after a few iterations, the witness and lower bound stay valid:
    # lower_bound <= true distance <= distance
    A, B = pair
    res = gjk_distance(A, B, max_iter=max_iter)
    check_witness(res, A, B)
    assert res.iterations <= max_iter
    true = qp_distance(A, B)
    assert res.lower_bound <= true + 1e-6 and true <= res.distance + 1e-6


@given(hull_pairs())
def test_planar_sets_equal_their_embedding_in_space(pair):
    A, B = pair
    if A.shape[1] == 3:
        A, B = A[:, :2], B[:, :2]
    flat, lifted = gjk_distance(A, B), gjk_distance(np.c_[A, np.zeros(len(A))],
                                                     np.c_[B, np.zeros(len(B))])
    assert flat.point_a.shape == (2,)
    assert flat.distance == lifted.distance and flat.lower_bound == lifted.lower_bound
    np.testing.assert_array_equal(flat.weights_a, lifted.weights_a)
