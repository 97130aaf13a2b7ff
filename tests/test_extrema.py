"""Certified extrema by subdivision: brackets against a fine grid + scipy refinement."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from reference import refined_min

from planner.bernstein import Bernstein
from planner.extrema import (
    fixed_threshold,
    max_acceleration,
    max_norm,
    max_norm_threshold,
    max_speed,
    maximize,
    min_norm,
    min_speed,
    minimize,
    minimize_coefficients,
    norm_search,
    norm_sq_coefficients,
    norm_sq_rounding,
    norm_threshold,
    plain_threshold,
)


@st.composite
def polys(draw, dims=(1,), max_degree=20):
    d = draw(st.sampled_from(dims))
    n = draw(st.integers(1, max_degree))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    t0 = draw(st.floats(-5, 5))
    return Bernstein(rng.uniform(-10, 10, size=(d, n + 1)), t0, t0 + draw(st.floats(0.1, 10)))


TOLS = st.sampled_from([1e-3, 1e-6, 1e-9])


def assert_bracket(ext, ref: float, tol: float, scale: float, floor: float = 0.0,
                   kind: str = "exact"):
    """The bracket holds the reference extremum `ref` and its gap is within tol (or the
    resolution floor of squared norms, `norm_sq_rounding`).

    kind "exact": ref is accurate (smooth polynomial), so lower <= ref <= upper;
    "min" / "max": ref is only an attained value (a norm has a kink at zero), so it is on
    the far side of the true extremum: lower <= ref (min) or upper >= ref (max), and the
    attained value of ours may beat ref but not lose to it by more than the gap.
    """
    eps = 1e-10 * max(scale, 1.0)
    gap = max(tol, 2.0 * np.sqrt(floor)) + eps
    assert ext.upper - ext.lower <= gap
    assert np.isfinite([ext.value, ext.t, ext.lower, ext.upper]).all()
    if kind in ("exact", "min"):
        assert ext.lower <= ref + eps
        assert ext.upper >= ref - eps if kind == "exact" else ext.upper <= ref + gap + eps
    if kind in ("exact", "max"):
        assert ext.upper >= ref - eps
        assert ext.lower <= ref + eps if kind == "exact" else ext.lower >= ref - gap - eps


@given(polys(), TOLS)
def test_minimum_bracket_contains_true_minimum(p, tol):
    ext = minimize(p, tol)
    true = refined_min(lambda t: p(t)[0], p.t0, p.tf)
    assert_bracket(ext, true, tol, np.abs(p.cpts).max())
    assert ext.value == ext.upper
    assert p(ext.t)[0] == pytest.approx(ext.value, abs=1e-9)
    assert p.t0 <= ext.t <= p.tf


@given(polys(), TOLS)
def test_maximum_bracket_contains_true_maximum(p, tol):
    ext = maximize(p, tol)
    true = -refined_min(lambda t: -p(t)[0], p.t0, p.tf)
    assert_bracket(ext, true, tol, np.abs(p.cpts).max())
    assert ext.value == ext.lower
    assert p(ext.t)[0] == pytest.approx(ext.value, abs=1e-9)


@given(polys(dims=(1, 2, 3)), TOLS)
def test_norm_extrema(c, tol):
    lo, hi = min_norm(c, tol), max_norm(c, tol)
    norm = lambda t: np.linalg.norm(c(t), axis=0)  # noqa: E731
    scale, floor = np.abs(c.cpts).max(), norm_sq_rounding(c.cpts)
    assert_bracket(lo, refined_min(norm, c.t0, c.tf), tol, scale, floor, "min")
    assert_bracket(hi, -refined_min(lambda t: -norm(t), c.t0, c.tf), tol, scale, floor, "max")
    assert lo.upper <= hi.upper


@settings(max_examples=15)
@given(polys(dims=(2, 3), max_degree=10))
def test_speed_and_acceleration_bounds(c):
    vel, acc = c.diff(), c.diff(2)
    speed = lambda t: np.linalg.norm(vel(t), axis=0)  # noqa: E731
    accel = lambda t: np.linalg.norm(acc(t), axis=0)  # noqa: E731
    s1, f1 = np.abs(vel.cpts).max(), norm_sq_rounding(vel.cpts)
    s2, f2 = np.abs(acc.cpts).max(), norm_sq_rounding(acc.cpts)
    top_speed = -refined_min(lambda t: -speed(t), c.t0, c.tf)
    assert_bracket(max_speed(c, 1e-6), top_speed, 1e-6, s1, f1, "max")
    assert_bracket(min_speed(c, 1e-6), refined_min(speed, c.t0, c.tf), 1e-6, s1, f1, "min")
    top_acc = -refined_min(lambda t: -accel(t), c.t0, c.tf)
    assert_bracket(max_acceleration(c, 1e-6), top_acc, 1e-6, s2, f2, "max")


def test_linear_and_constant_polynomials_are_exact():
    line = Bernstein([3.0, -1.0], 2.0, 4.0)
    lo, hi = minimize(line), maximize(line)
    assert (lo.value, lo.t, lo.lower) == (-1.0, 4.0, -1.0)
    assert (hi.value, hi.t, hi.upper) == (3.0, 2.0, 3.0)
    const = Bernstein([[2.5, 2.5, 2.5]])
    assert minimize(const).lower == minimize(const).upper == 2.5
    single = Bernstein([[7.0]])
    assert maximize(single).value == 7.0


def test_double_minimum_finds_the_lower_one():
    # (2 tau - 1)^2 ((2 tau - 1)^2 - 1) + 0.1 tau: two wells, the left one deeper
    p = Bernstein.approximate(lambda t: (2 * t - 1) ** 4 - (2 * t - 1) ** 2 + 0.1 * t, 40)
    ext = minimize(p, 1e-10)
    true = refined_min(lambda t: p(t)[0], 0.0, 1.0)
    assert_bracket(ext, true, 1e-10, 1.0)
    assert ext.t < 0.5


def test_batch_engine_matches_single_problems():
    rng = np.random.default_rng(4)
    coef = rng.normal(size=(6, 1, 12))
    batch = minimize_coefficients(coef, plain_threshold(1e-8))
    for k in range(6):
        single = minimize(Bernstein(coef[k]), 1e-8)
        assert batch.lower[k] <= single.upper + 1e-12
        assert single.lower <= batch.value[k] + 1e-12
        assert batch.value[k] - batch.lower[k] <= 1e-8


def test_batch_norm_search_matches_min_norm():
    rng = np.random.default_rng(6)
    cpts = rng.normal(size=(5, 3, 7))
    coef = np.stack([norm_sq_coefficients(c) for c in cpts])
    batch = minimize_coefficients(coef, norm_threshold(1e-7))
    for k in range(5):
        single = min_norm(Bernstein(cpts[k]), 1e-7)
        assert np.sqrt(batch.value[k]) == pytest.approx(single.value, abs=1e-6)
        assert np.sqrt(max(batch.lower[k], 0.0)) <= single.upper + 1e-12


def test_stop_below_exits_early():
    coef = np.array([[[1.0, -1.0, 1.0]]])  # min 0 at tau = 0.5
    threshold = np.array([0.5])
    res = minimize_coefficients(coef, fixed_threshold(threshold), stop_below=threshold)
    assert res.hit[0] and res.value[0] < 0.5
    clear = minimize_coefficients(coef + 1.0, fixed_threshold(threshold),
                                  stop_below=threshold)
    assert not clear.hit[0] and clear.lower[0] >= 0.5


@pytest.mark.parametrize("tol", [0.0, -1.0, float("nan"), float("inf"), "abc"])
def test_invalid_tolerance_names_tol(tol):
    with pytest.raises(ValueError, match="tol"):
        minimize(Bernstein([0.0, 1.0]), tol)


def test_invalid_polynomials_name_the_argument():
    with pytest.raises(ValueError, match="poly"):
        minimize(Bernstein([[0.0, 1.0], [1.0, 2.0]]))
    with pytest.raises(ValueError, match="poly"):
        maximize(np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match="curve"):
        max_norm([[0.0, 1.0]])


def _h(s: float, radius: float) -> float:
    return max(np.sqrt(max(s, 0.0)) - radius, 0.0)


@given(st.floats(0.0, 1e4), st.sampled_from([1e-3, 1e-6, 1e-9]), st.floats(0.0, 5.0),
       st.sampled_from([0.0, 1e-14, 1e-8]))
def test_norm_threshold_discards_only_boxes_that_cannot_improve(best, tol, radius, rounding):
    # a box with squared-norm bound lb >= threshold cannot beat the attained distance
    # h(best + rounding) by more than tol, even with lb off by the rounding margin
    thr = float(norm_threshold(tol, radius, rounding)(best)[0])
    attained = _h(best + rounding, radius)
    if thr == -np.inf:
        assert attained <= max(tol, 2.0 * np.sqrt(rounding)) + 1e-12
    else:
        for lb in (thr, thr * (1 + 1e-9) + 1e-12, thr + 10.0):
            assert _h(lb - rounding, radius) >= attained - tol - 1e-9 * max(1.0, attained)


@given(st.floats(0.0, 1e4), st.sampled_from([1e-3, 1e-6]), st.sampled_from([0.0, 1e-12]))
def test_max_norm_threshold_discards_only_boxes_that_cannot_improve(norm, tol, rounding):
    # minimising -|c|^2: a box with bound lb >= threshold has |c| <= attained + tol
    best = -(norm**2) - rounding
    thr = float(max_norm_threshold(tol, rounding)(best)[0])
    assert np.sqrt(max(rounding - thr, 0.0)) <= norm + tol + 1e-9 * max(1.0, norm)
    assert np.sqrt(max(rounding - (thr - 1.0), 0.0)) > norm + tol - 1e-9 * max(1.0, norm)


def test_plain_and_fixed_thresholds_per_problem():
    best = np.array([1.0, -2.0, 5.0])
    np.testing.assert_array_equal(plain_threshold(0.25)(best), best - 0.25)
    levels = np.array([3.0, 4.0, 5.0])
    np.testing.assert_array_equal(fixed_threshold(levels)(best), levels)


def test_batch_norm_search_matches_single_searches():
    rng = np.random.default_rng(11)
    cpts = rng.normal(size=(7, 3, 9)) * 3.0
    cpts.flags.writeable = False
    origin = np.zeros((1, 3, 1))  # B: one point, the origin, for every problem
    origin.flags.writeable = False
    ia, ib = np.arange(7), np.zeros(7, dtype=np.int64)
    ia.flags.writeable = ib.flags.writeable = False
    tau, lower, _, _, dist = norm_search(cpts, origin, ia, ib, 0.0, 1.0, 1e-7)
    for k in range(7):
        single = min_norm(Bernstein(cpts[k]), 1e-7)
        attained = float(np.linalg.norm(Bernstein(cpts[k])(float(tau[k]))))
        assert dist[k] == pytest.approx(attained, abs=1e-12)
        assert lower[k] <= single.upper + 1e-12 and single.lower <= dist[k] + 1e-12
        assert dist[k] - lower[k] <= 1e-7 + 1e-12


def test_stop_below_reports_no_lower_bound_for_a_stopped_problem():
    coef = np.array([[[1.0, -1.0, 1.0]], [[2.0, 1.5, 2.0]]])  # minima 0 and 1.75
    level = np.array([0.5, 0.5])
    res = minimize_coefficients(coef, fixed_threshold(level), stop_below=level)
    assert res.hit.tolist() == [True, False]
    assert res.lower[0] == -np.inf and res.value[0] < 0.5
    assert 0.5 <= res.lower[1] <= 1.75 + 1e-12
