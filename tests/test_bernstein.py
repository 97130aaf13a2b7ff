"""Property tests of the Bernstein core against numpy's power-basis polynomial arithmetic."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from numpy.polynomial import Polynomial as P

from planner import bernstein_ops as ops
from planner.bernstein import Bernstein


@st.composite
def curves(draw, max_degree=20, dims=(1, 2, 3), degree=None):
    d = draw(st.sampled_from(dims))
    n = degree if degree is not None else draw(st.integers(1, max_degree))
    seed = draw(st.integers(0, 2**32 - 1))
    t0 = draw(st.floats(-5, 5))
    duration = draw(st.floats(0.1, 10))
    cpts = np.random.default_rng(seed).uniform(-10, 10, size=(d, n + 1))
    return Bernstein(cpts, t0, t0 + duration)


def power_form(curve: Bernstein) -> list[P]:
    """Each row of the curve as a numpy Polynomial in t (seconds), built in the normalised
    time tau = (t - t0) / T (well conditioned) and mapped through numpy's domain/window."""
    n = curve.degree
    tau = P([0.0, 1.0], domain=[curve.t0, curve.tf], window=[0.0, 1.0])
    basis = [ops.binom(n, j) * tau**j * (1 - tau) ** (n - j) for j in range(n + 1)]
    return [sum((c * b for c, b in zip(row, basis, strict=True)), 0 * tau) for row in curve.cpts]


def sample_times(curve: Bernstein, k: int = 57) -> np.ndarray:
    return np.linspace(curve.t0, curve.tf, k)


def close(a, b, scale=10.0, rtol=1e-7):
    np.testing.assert_allclose(a, b, atol=rtol * scale * 2.0, rtol=rtol)


@given(curves())
def test_evaluation_matches_power_basis_and_de_casteljau(curve):
    t = sample_times(curve)
    polys = power_form(curve)
    expected = np.array([p(t) for p in polys])
    close(curve(t), expected)
    for ti in t[::7]:
        close(curve.de_casteljau(ti), curve(ti))
    assert curve(float(t[3])).shape == (curve.dim,)
    assert curve(t).shape == (curve.dim, t.size)


@given(curves())
def test_end_points_are_end_control_points(curve):
    close(curve(curve.t0), curve.start, rtol=1e-12)
    close(curve(curve.tf), curve.end, rtol=1e-12)


@given(st.integers(0, 25), st.lists(st.floats(0, 1), min_size=1, max_size=20))
def test_basis_is_a_nonnegative_partition_of_unity(n, taus):
    B = ops.basis_matrix(n, np.array(taus))
    assert np.all(B >= 0)
    np.testing.assert_allclose(B.sum(axis=1), 1.0, rtol=1e-12)


@given(curves(), st.integers(1, 4))
def test_derivative_matches_power_basis(curve, r):
    polys = power_form(curve)
    t = sample_times(curve)
    expected = np.array([p.deriv(r)(t) if curve.degree >= r else 0 * t for p in polys])
    scale = 10.0 * (2.0 * curve.degree / curve.duration) ** r
    close(curve.diff(r)(t), expected, scale=scale, rtol=1e-6)
    close(curve.diff_same_degree(r)(t), expected, scale=scale, rtol=1e-6)
    assert curve.diff_same_degree(r).degree == curve.degree
    assert curve.diff(r).degree == max(curve.degree - r, 0)


@given(curves())
def test_integral_matches_power_basis(curve):
    expected = [p.integ()(curve.tf) - p.integ()(curve.t0) for p in power_form(curve)]
    close(curve.integral(), expected, scale=10.0 * curve.duration)


@given(curves(), st.integers(0, 6))
def test_degree_elevation_keeps_the_polynomial(curve, r):
    up = curve.elevate(r)
    assert up.degree == curve.degree + r
    t = sample_times(curve)
    close(up(t), curve(t))


@given(curves(max_degree=10), st.integers(1, 10), st.integers(0, 2**32 - 1))
def test_product_dot_and_norm_match_pointwise(curve, m, seed):
    other = Bernstein(
        np.random.default_rng(seed).uniform(-10, 10, (curve.dim, m + 1)), curve.t0, curve.tf
    )
    t = sample_times(curve)
    prod = curve * other
    assert prod.degree == curve.degree + m
    close(prod(t), curve(t) * other(t), scale=100.0)
    close(curve.dot(other)(t)[0], np.sum(curve(t) * other(t), axis=0), scale=300.0)
    close(curve.norm_sq()(t)[0], np.sum(curve(t) ** 2, axis=0), scale=300.0)
    scalar = other[0]
    close((curve * scalar)(t), curve(t) * scalar(t), scale=100.0)
    close((scalar * curve)(t), curve(t) * scalar(t), scale=100.0)


@given(curves(), st.integers(1, 15), st.floats(-3, 3))
def test_sum_difference_and_scalar_product(curve, m, k):
    other = Bernstein(np.ones((curve.dim, m + 1)) * np.arange(m + 1), curve.t0, curve.tf)
    t = sample_times(curve)
    close((curve + other)(t), curve(t) + other(t), scale=30.0)
    close((curve - other)(t), curve(t) - other(t), scale=30.0)
    close((k * curve)(t), k * curve(t))
    close((curve + k)(t), curve(t) + k)
    close((k - curve)(t), k - curve(t))


@given(curves(), st.floats(0.01, 0.99))
def test_split_pieces_reproduce_the_curve(curve, frac):
    ts = curve.t0 + frac * curve.duration
    left, right = curve.split(ts)
    assert (left.t0, left.tf, right.t0, right.tf) == (curve.t0, ts, ts, curve.tf)
    tl = np.linspace(curve.t0, ts, 23)
    tr = np.linspace(ts, curve.tf, 23)
    close(left(tl), curve(tl))
    close(right(tr), curve(tr))
    close(left.end, right.start)


@given(curves(), st.floats(0.0, 0.45), st.floats(0.55, 1.0))
def test_segment_and_reparam(curve, fa, fb):
    ta, tb = curve.t0 + fa * curve.duration, curve.t0 + fb * curve.duration
    seg = curve.segment(ta, tb)
    ts = np.linspace(ta, tb, 31)
    close(seg(ts), curve(ts))
    moved = curve.reparam(100.0, 100.0 + 2 * curve.duration)
    close(moved(100.0 + 2 * (sample_times(curve) - curve.t0)), curve(sample_times(curve)))


@given(curves())
def test_curve_stays_in_its_convex_hull_bounds(curve):
    lo, hi = curve.hull_bounds()
    values = curve(np.linspace(curve.t0, curve.tf, 301))
    assert np.all(values >= lo[:, None] - 1e-9)
    assert np.all(values <= hi[:, None] + 1e-9)


def test_approximation_reproduces_linear_functions_and_converges():
    line = Bernstein.approximate(lambda t: np.array([2 * t + 1, -t]), 7, 0.0, 3.0)
    t = np.linspace(0, 3, 50)
    np.testing.assert_allclose(line(t), [2 * t + 1, -t], atol=1e-12)

    def errors(n):
        approx = Bernstein.approximate(np.sin, n, 0.0, np.pi)
        return np.max(np.abs(approx(t * np.pi / 3)[0] - np.sin(t * np.pi / 3)))

    e = [errors(n) for n in (4, 8, 16, 32)]
    # Voronovskaya: N (B_N f - f)(x) -> f''(x) x (1 - x) / 2 in normalised time, so for sin
    # on [0, pi] the error is about pi^2 / (8 N) and halves when N doubles.
    for n, err in zip((4, 8, 16, 32), e, strict=True):
        assert err <= np.pi**2 / (8 * n) * 1.01
    assert all(1.8 < a / b < 2.2 for a, b in zip(e, e[1:], strict=False))


def test_operation_matrices_agree_with_methods():
    rng = np.random.default_rng(3)
    c = rng.normal(size=(2, 7))
    curve = Bernstein(c, 0.0, 2.0)
    np.testing.assert_allclose(c @ ops.derivative_matrix(6, 2.0), curve.diff().cpts)
    a, b = rng.normal(size=5), rng.normal(size=4)
    np.testing.assert_allclose(
        np.outer(a, b).ravel() @ ops.product_matrix(4, 3), ops.product(a, b)[0], atol=1e-12
    )
    L, R = ops.split_matrices(6, 0.5)
    left, right = curve.split(1.0)
    np.testing.assert_allclose(c @ L, left.cpts)
    np.testing.assert_allclose(c @ R, right.cpts)


@pytest.mark.parametrize(
    ("build", "name"),
    [
        (lambda: Bernstein([[0.0, np.nan]]), "cpts"),
        (lambda: Bernstein([[0.0, np.inf]]), "cpts"),
        (lambda: Bernstein([0.0, 1.0], 1.0, 1.0), "tf"),
        (lambda: Bernstein([0.0, 1.0], 2.0, 1.0), "tf"),
        (lambda: Bernstein([0.0, 1.0], 0.0, np.inf), "interval"),
        (lambda: Bernstein(np.zeros((2, 3))) + Bernstein(np.zeros((3, 3))), "other"),
        (lambda: Bernstein(np.zeros((2, 3))) * Bernstein(np.zeros((3, 3))), "other"),
        (lambda: Bernstein(np.zeros((2, 3))) + Bernstein(np.zeros((2, 3)), 0, 2), "other"),
        (lambda: Bernstein(np.zeros((2, 3))).dot(Bernstein(np.zeros((3, 3)))), "other"),
        (lambda: Bernstein(np.zeros((2, 3))).split(1.0), "t"),
        (lambda: Bernstein(np.zeros((2, 3))).segment(-1.0, 0.5), "ta, tb"),
        (lambda: Bernstein(np.zeros((2, 3))).diff(-1), "r"),
        (lambda: Bernstein(np.zeros((2, 3)))(np.nan), "t"),
        (lambda: Bernstein(np.zeros((2, 0))), "cpts"),
    ],
)
def test_invalid_input_names_the_argument(build, name):
    with pytest.raises(ValueError, match=name):
        build()


def test_is_immutable():
    curve = Bernstein([[0.0, 1.0, 2.0]])
    with pytest.raises(ValueError):
        curve.cpts[0, 0] = 5.0


def test_cached_basis_evaluation_equals_uncached():
    """Sampling at the same times again (the basis is cached per degree, interval and
    times) gives exactly the uncached values; other intervals, degrees and changed times
    never reuse a stale basis."""
    rng = np.random.default_rng(11)
    curve = Bernstein(rng.normal(size=(3, 9)), 1.0, 4.0)

    def uncached(c, t):
        return ops.evaluate(c.cpts, (t - c.t0) / c.duration)

    t = np.linspace(1.0, 4.0, 301)
    first = curve(t)
    np.testing.assert_array_equal(first, uncached(curve, t))
    np.testing.assert_array_equal(curve(t.copy()), first)  # equal times, another array
    close(curve(t), np.array([p(t) for p in power_form(curve)]))
    same_interval = Bernstein(rng.normal(size=(2, 9)), 1.0, 4.0)
    np.testing.assert_array_equal(same_interval(t), uncached(same_interval, t))
    for other in (Bernstein(curve.cpts, 0.0, 5.0), Bernstein(rng.normal(size=(3, 6)), 1.0, 4.0)):
        np.testing.assert_array_equal(other(t), uncached(other, t))
    t[100] = 2.5  # the caller changes the times in place
    np.testing.assert_array_equal(curve(t), uncached(curve, t))
    t[5] = np.nan
    with pytest.raises(ValueError, match="t must be finite"):
        curve(t)
    for scalar in (2.2, 3, np.float64(1.5)):
        close(curve(scalar), curve.de_casteljau(float(scalar)), rtol=1e-12)


C23 = Bernstein(np.arange(6.0).reshape(2, 3), 0.0, 2.0)


@pytest.mark.parametrize(
    ("call", "name"),
    [
        (lambda: C23 + np.nan, "other"),
        (lambda: C23 - np.inf, "other"),
        (lambda: np.inf - C23, "other"),
        (lambda: C23 * np.nan, "other"),
        (lambda: 2.0 * C23 * np.inf, "other"),
        (lambda: C23.reparam(0.0, np.nan), "interval"),
        (lambda: C23.reparam(1.0, 1.0), "tf"),
        (lambda: C23[2:], "index"),
        (lambda: C23(np.inf), "t"),
        (lambda: C23(np.array([0.5, np.nan])), "t"),
        (lambda: C23.split(np.nan), "t"),
        (lambda: C23.segment(0.5, np.nan), "interval"),
        (lambda: C23.elevate(1.5), "r"),
    ],
)
def test_user_input_is_validated_on_internal_construction_paths(call, name):
    """Operations build their results with the unchecked constructor: the user's part of
    every such path (scalars, times, intervals, indices) is still checked."""
    with pytest.raises(ValueError, match=name):
        call()


def test_results_of_operations_are_read_only_and_own_their_data():
    cpts = np.random.default_rng(12).normal(size=(2, 5))
    curve = Bernstein(cpts, 0.0, 3.0)
    cpts[:] = 0.0  # the caller's array is copied
    assert np.abs(curve.cpts).max() > 0.0
    results = [curve + 1.0, curve - curve, -curve, 2.0 * curve, curve * curve, curve.dot(curve),
               curve.diff(), curve.diff_same_degree(2), curve.elevate(2), curve[1], curve[::-1],
               *curve.split(1.0), curve.segment(0.5, 2.0), curve.reparam(1.0, 2.0)]
    for res in results:
        assert res.cpts.flags.c_contiguous and res.cpts.dtype == np.float64
        with pytest.raises(ValueError):
            res.cpts[0, 0] = 1.0
    assert np.abs(curve.cpts).max() > 0.0

