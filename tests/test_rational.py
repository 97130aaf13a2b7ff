"""Rational Bernstein bounds and the unicycle turn rate (eq. 3.18) against closed forms
and dense sampling + scipy refinement."""

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from reference import refined_min

from planner.bernstein import Bernstein
from planner.rational import Rational, turn_rate, turn_rate_bounds


@st.composite
def rationals(draw):
    """num of degree 1..20 and a positive den (1 + squares keeps it away from zero)."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    n, m = draw(st.integers(1, 20)), draw(st.integers(0, 10))
    t0 = draw(st.floats(-5, 5))
    tf = t0 + draw(st.floats(0.1, 10))
    num = Bernstein(rng.uniform(-10, 10, n + 1), t0, tf)
    root = Bernstein(rng.uniform(-3, 3, m + 1), t0, tf)
    den = root * root + draw(st.floats(0.05, 5.0))
    sign = draw(st.sampled_from([1.0, -1.0]))
    return Rational(num * sign, den * sign)


@given(rationals(), st.sampled_from([1e-3, 1e-6, 1e-9]))
def test_bounds_bracket_the_true_extrema(r, tol):
    lo, hi = r.minimize(tol), r.maximize(tol)
    true_lo = refined_min(r, r.t0, r.tf)
    true_hi = -refined_min(lambda t: -r(t), r.t0, r.tf)
    eps = 1e-9 * max(1.0, abs(true_lo), abs(true_hi))
    assert lo.lower <= true_lo + eps and lo.upper <= true_lo + tol + eps
    assert hi.upper >= true_hi - eps and hi.lower >= true_hi - tol - eps
    assert lo.upper - lo.lower <= tol and hi.upper - hi.lower <= tol
    assert r(lo.t) == pytest.approx(lo.value, abs=eps)
    assert r(hi.t) == pytest.approx(hi.value, abs=eps)


def test_parabola_turn_rate_closed_form():
    # p(t) = (t, t^2) on [-1, 1]: omega = 2 / (1 + 4 t^2), max 2 at t = 0, min 0.4 at the ends
    parabola = Bernstein([[-1.0, 0.0, 1.0], [1.0, -1.0, 1.0]], -1.0, 1.0)
    ts = np.linspace(-1, 1, 11)
    np.testing.assert_allclose(turn_rate(parabola)(ts), 2.0 / (1.0 + 4.0 * ts**2), rtol=1e-12)
    b = turn_rate_bounds(parabola, 1e-9)
    eps = 1e-12  # rounding of the coefficient ratios
    assert b.maximum.lower - eps <= 2.0 <= b.maximum.upper + eps and abs(b.maximum.t) < 1e-4
    assert b.minimum.lower - eps <= 0.4 <= b.minimum.upper + eps
    assert b.max_abs == pytest.approx(2.0, abs=1e-9)


def test_circle_arc_turns_at_one_over_radius():
    # Bernstein approximation of a radius-5 arc at unit angular speed: omega -> 1 (CCW)
    arc = Bernstein.approximate(lambda t: 5.0 * np.array([np.cos(t), np.sin(t)]), 20, 0.0, 1.0)
    b = turn_rate_bounds(arc, 1e-6)
    dense = turn_rate(arc)(np.linspace(0.0, 1.0, 2001))
    assert b.minimum.lower <= dense.min() and b.maximum.upper >= dense.max()
    mirror = Bernstein(arc.cpts * [[1.0], [-1.0]], 0.0, 1.0)  # reflected: clockwise
    bm = turn_rate_bounds(mirror, 1e-6)
    assert bm.maximum.value == pytest.approx(-b.minimum.value, abs=1e-9)
    assert bm.max_abs == pytest.approx(b.max_abs, abs=1e-6)


def test_straight_lines_do_not_turn():
    line = Bernstein([[0.0, 3.0], [1.0, 5.0]], 0.0, 2.0)
    b = turn_rate_bounds(line)
    assert b.minimum.lower == b.maximum.upper == 0.0
    elevated = line.elevate(4)  # same line, degree 5
    assert turn_rate_bounds(elevated).max_abs <= 1e-9


@settings(max_examples=20)
@given(st.integers(0, 2**32 - 1), st.integers(2, 12))
def test_random_planar_paths_match_dense_sampling(seed, n):
    rng = np.random.default_rng(seed)
    steps = rng.normal(size=(2, n)) + np.array([[3.0], [0.0]])  # keeps the speed away from 0
    path = Bernstein(np.hstack([np.zeros((2, 1)), np.cumsum(steps, axis=1)]), 0.0, 5.0)
    assume((path.diff().cpts[0] > 0.5).all())  # x' > 0 keeps the speed away from zero
    b = turn_rate_bounds(path, 1e-6)
    omega = turn_rate(path)
    assert b.minimum.lower <= refined_min(omega, 0.0, 5.0) + 1e-9
    assert b.maximum.upper >= -refined_min(lambda t: -omega(t), 0.0, 5.0) - 1e-9
    assert b.maximum.upper - b.maximum.lower <= 1e-6


def test_vanishing_speed_raises():
    stops = Bernstein([[0.0, 1.0, 1.0], [0.0, 1.0, 1.0]])  # velocity 0 at t = 1
    with pytest.raises(ValueError, match="speed vanishes"):
        turn_rate_bounds(stops)
    point = Bernstein([[1.0], [2.0]])
    with pytest.raises(ValueError, match="curve"):
        turn_rate_bounds(point)


def test_invalid_input_names_the_argument():
    num = Bernstein([1.0, 2.0])
    with pytest.raises(ValueError, match="curve"):
        turn_rate(Bernstein([[0.0, 1.0], [0.0, 1.0], [0.0, 1.0]]))
    with pytest.raises(ValueError, match="curve"):
        turn_rate("not a curve")
    with pytest.raises(ValueError, match="den"):
        Rational(num, Bernstein([1.0, 2.0], 0.0, 2.0))
    with pytest.raises(ValueError, match="den"):
        Rational(num, Bernstein([[1.0, 2.0], [1.0, 1.0]]))
    with pytest.raises(ValueError, match="num"):
        Rational([1.0, 2.0], num)
    with pytest.raises(ValueError, match="den"):
        Rational(num, Bernstein([1.0, -1.0])).maximize()  # den changes sign
    with pytest.raises(ValueError, match="tol"):
        Rational(num, num + 1.0).minimize(tol=-1.0)
    with pytest.raises(ValueError, match="den"):
        Rational(num, Bernstein([1.0, -1.0]))(0.5)
