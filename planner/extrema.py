"""Certified extrema of Bernstein polynomials by subdivision (thesis Appendix A.2).

Branch and bound on the convex-hull property (Property 2: on any sub-interval the
polynomial lies between its smallest and largest control point) with de Casteljau
subdivision (Property 3). Every box's lower bound is its smallest coefficient; every
split point's value is an exact sample (the shared end coefficient, Property 1), so the
best sample is an upper bound of the minimum. A box is discarded once its lower bound
cannot beat the best sample by more than the tolerance, which leaves a certified bracket
[lower, upper] of width <= tol around the true minimum.

The engine `minimize_coefficients` works on normalised time tau in [0, 1], on many
problems of the same degree at once, each box split into K pieces by one product with a
precomputed K-way split matrix built from `bernstein_ops.split`. The loop itself is the
compiled kernel `planner._search_kernels.scalar_search`; this module validates, builds
the coefficients and the discard rule (`Threshold`), and returns records. Box bounds are
the scalar hull or, for `planner.rational`, the rational hull.

Squared norms (`min_norm`, `max_norm`, distances) carry a rounding margin
(`norm_sq_rounding`): the brackets stay certified, and for a minimum norm within
~sqrt(margin) of zero the bracket width is that resolution rather than tol.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from math import inf, isfinite, sqrt

import numpy as np

from planner import bernstein_ops as ops
from planner import kernels
from planner.bernstein import Bernstein

#: Samples per degree used to seed the best value before branching.
SEED_SAMPLES_PER_DEGREE = 2
#: Children per box at each branching step (a K-way de Casteljau split).
BRANCHING = 4
EPS = kernels.EPS


@dataclass(frozen=True)
class Extremum:
    """A certified extremum of a scalar quantity over an interval.

    value: the quantity at time t (an attained value).
    t: time (s) where `value` is attained.
    lower, upper: certified bracket of the true extremum, upper - lower <= tol; for a
    minimum `upper == value`, for a maximum `lower == value`.
    """

    value: float
    t: float
    lower: float
    upper: float


@dataclass(frozen=True, eq=False)  # array fields: identity equality
class BatchMinimum:
    """Per-problem result of `minimize_coefficients`, each field of shape (p,).

    value: best sampled value (an upper bound of the minimum), attained at `tau`.
    tau: normalised time in [0, 1]. lower: certified lower bound of the minimum.
    hit: True where the problem stopped early because `value` fell below `stop_below`.
    """

    value: np.ndarray
    tau: np.ndarray
    lower: np.ndarray
    hit: np.ndarray


def time_at(t0: float, tf: float, tau):
    """Time in [t0, tf] (s) of normalised time(s) tau in [0, 1], clamped against rounding."""
    return np.clip(t0 + np.asarray(tau, dtype=float) * (tf - t0), t0, tf)


def check_tol(tol: float, name: str = "tol") -> float:
    """A positive finite tolerance as float, else ValueError naming it."""
    if type(tol) is float and 0.0 < tol < inf:  # the common case, in two tests
        return tol
    try:
        tol = float(tol)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number, got {tol!r}") from None
    if not (isfinite(tol) and tol > 0.0):
        raise ValueError(f"{name} must be a positive finite number, got {tol!r}")
    return tol


def check_scalar(poly: Bernstein, name: str = "poly") -> Bernstein:
    """`poly` if it is a 1-D Bernstein polynomial, else ValueError naming it."""
    if not isinstance(poly, Bernstein):
        raise ValueError(f"{name} must be a Bernstein polynomial, got {type(poly).__name__}")
    if poly.dim != 1:
        raise ValueError(f"{name} must be scalar (dim 1), got dim {poly.dim}")
    return poly


@lru_cache(maxsize=128)
def _seed_grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Seed sample times (G,) and the transposed basis (n+1, G) to evaluate them."""
    tau = np.linspace(0.0, 1.0, SEED_SAMPLES_PER_DEGREE * max(n, 1) + 1)
    basis_t = np.ascontiguousarray(ops.basis_matrix(n, tau).T)
    tau.flags.writeable = False
    basis_t.flags.writeable = False
    return tau, basis_t


@lru_cache(maxsize=128)
def uniform_split(n: int, pieces: int) -> np.ndarray:
    """(n+1, pieces*(n+1)) matrix: `c @ M` gives the coefficients of the polynomial on
    [j/pieces, (j+1)/pieces], j = 0..pieces-1, side by side (repeated Property 3)."""
    blocks = []
    rest = np.eye(n + 1)
    for j in range(pieces - 1):
        left, rest = ops.split(rest, 1.0 / (pieces - j))
        blocks.append(left)
    blocks.append(rest)
    out = np.hstack(blocks)
    out.flags.writeable = False
    return out


@lru_cache(maxsize=128)
def _split_rows(n: int, pieces: int) -> np.ndarray:
    """`uniform_split(n, pieces).T` as a C-contiguous (pieces (n+1), n+1) array."""
    out = np.ascontiguousarray(uniform_split(n, pieces).T)
    out.flags.writeable = False
    return out


@dataclass(frozen=True, eq=False)  # array field: identity equality
class Threshold:
    """Discard rule of `minimize_coefficients`: a box whose lower bound is
    >= threshold(best) cannot improve the answer enough and is dropped.

    kind: one of the `_search_kernels.THR_*` rules; params (p, 3) or (1, 3) per problem:
    (tol or fixed level, radius, rounding). Build with `plain_threshold`,
    `fixed_threshold`, `norm_threshold` or `max_norm_threshold`.
    """

    kind: int
    params: np.ndarray

    def __call__(self, best) -> np.ndarray:
        """Threshold per problem for best values (p,) (or a scalar for p = 1)."""
        best = np.atleast_1d(np.asarray(best, dtype=float))
        par = np.broadcast_to(self.params, (best.size, 3))
        return np.array([kernels.threshold_value(self.kind, par[q], float(best[q]))
                         for q in range(best.size)])


def _threshold(kind: int, *columns) -> Threshold:
    cols = np.broadcast_arrays(*(np.asarray(c, dtype=float).reshape(-1) for c in columns))
    return Threshold(kind, np.ascontiguousarray(np.stack(cols, axis=1)))


def plain_threshold(tol: float) -> Threshold:
    """Discard boxes that cannot beat the best sample by more than tol: best - tol."""
    return _threshold(kernels.THR_PLAIN, tol, 0.0, 0.0)


def fixed_threshold(level) -> Threshold:
    """Discard boxes whose lower bound is >= level (scalar or (p,)): certified-clear tests."""
    return _threshold(kernels.THR_FIXED, level, 0.0, 0.0)


def max_norm_threshold(tol: float, rounding) -> Threshold:
    """Rule for minimising -|c|^2 (a maximum norm) known to +-rounding: discard a box
    once its bound cannot beat the attained norm by tol, rounding - (|c|best + tol)^2."""
    return _threshold(kernels.THR_MAX_NORM, tol, 0.0, rounding)


def minimize_coefficients(
    coef: np.ndarray,
    threshold: Threshold,
    *,
    stop_below: np.ndarray | None = None,
    bound: int = kernels.BOUND_HULL,
    obstacle: np.ndarray | None = None,
    branching: int = BRANCHING,
) -> BatchMinimum:
    """Branch-and-bound minimum of p functions given by Bernstein data on tau in [0, 1].

    coef: (p, m, n+1) coefficient rows per problem (m = 1 for a scalar polynomial with
      `bound=BOUND_HULL`; m = 2, rows (num, den), for a ratio with `bound=BOUND_RATIO`).
    threshold: the discard rule (a `Threshold`).
    stop_below: optional (p,); a problem stops as soon as its best value is below it.
    obstacle: polytope vertices (v, d) for `BOUND_POLYTOPE`.
    branching: children per split box (K-way de Casteljau split, Property 3).
    Runs the compiled kernel `_search_kernels.scalar_search`.
    """
    coef = np.array(coef, dtype=float, order="C")
    p, m, n1 = coef.shape
    tau_seed, basis_t = _seed_grid(n1 - 1)
    stop = np.full(p, -np.inf) if stop_below is None else np.array(
        np.broadcast_to(np.asarray(stop_below, dtype=float), (p,)))
    par = np.array(np.broadcast_to(threshold.params, (p, 3)), order="C")
    V = np.zeros((0, 3))
    if obstacle is not None:
        V = np.zeros((len(obstacle), 3))
        V[:, : obstacle.shape[1]] = obstacle
    value, tau, lower, hit = kernels.scalar_search(
        coef, bound, threshold.kind, par, stop, _split_rows(n1 - 1, branching), basis_t,
        tau_seed, V)
    return BatchMinimum(value, tau, lower, hit)


def _scalar_minimum(poly: Bernstein, tol: float, sign: float) -> Extremum:
    coef = sign * poly.cpts[None, :, :]
    res = minimize_coefficients(coef, plain_threshold(tol))
    value, lower = float(res.value[0]), float(res.lower[0])
    t = float(time_at(poly.t0, poly.tf, res.tau[0]))
    if sign > 0:
        return Extremum(value=value, t=t, lower=lower, upper=value)
    return Extremum(value=-value, t=t, lower=-value, upper=-lower)


def minimize(poly: Bernstein, tol: float = 1e-9) -> Extremum:
    """Certified minimum of a scalar polynomial over [t0, tf]: upper - lower <= tol."""
    return _scalar_minimum(check_scalar(poly), check_tol(tol), 1.0)


def maximize(poly: Bernstein, tol: float = 1e-9) -> Extremum:
    """Certified maximum of a scalar polynomial over [t0, tf]: upper - lower <= tol."""
    return _scalar_minimum(check_scalar(poly), check_tol(tol), -1.0)


def norm_sq_coefficients(cpts: np.ndarray) -> np.ndarray:
    """(1, 2N+1) coefficients of |c(tau)|^2 from control points (d, N+1) (Property 5),
    via the Gram matrix of the control points and `bernstein_ops.product_matrix`."""
    n = cpts.shape[1] - 1
    return (cpts.T @ cpts).reshape(1, -1) @ ops.product_matrix(n, n)


def norm_sq_rounding(cpts: np.ndarray) -> np.ndarray:
    """Rounding margin of `norm_sq_coefficients`: 4 (N+1) eps max_i |c_i|^2, per leading
    index of cpts (..., d, N+1). Squared norms lose absolute precision at this level, so
    certified distances near zero are resolved to about its square root."""
    n1 = cpts.shape[-1]
    return 4.0 * n1 * EPS * np.square(cpts).sum(-2).max(-1)


def norm_threshold(tol: float, radius=0.0, rounding=0.0) -> Threshold:
    """Threshold for minimising h(s) = max(sqrt(s) - radius, 0) over squared norms s.

    Squared norms are known to +-rounding. A box with lower bound lb is discarded when
    h(lb - rounding) >= h(best + rounding) - tol, i.e.
    lb >= (h(best + rounding) - tol + radius)^2 + rounding, or always once
    h(best + rounding) <= max(tol, 2 sqrt(rounding)) (the resolution floor).
    radius, rounding: scalars or (p,) per problem.
    """
    return _threshold(kernels.THR_NORM, tol, radius, rounding)


def _curve(curve: Bernstein, name: str = "curve") -> Bernstein:
    if not isinstance(curve, Bernstein):
        raise ValueError(f"{name} must be a Bernstein polynomial, got {type(curve).__name__}")
    return curve


@lru_cache(maxsize=128)
def norm_tables(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Read-only tables of `_search_kernels.norm_search` and `norm_search_one` for degree
    n: product weights (n+1, n+1) (the nonzeros of `bernstein_ops.product_matrix(n, n)`,
    Property 5), the split matrix, seed basis and seed times of the degree-2n squared
    norm."""
    idx = np.arange(n + 1)
    weights = np.ascontiguousarray(
        ops.product_matrix(n, n).reshape(n + 1, n + 1, 2 * n + 1)[
            idx[:, None], idx[None, :], idx[:, None] + idx[None, :]])
    weights.flags.writeable = False
    tau_seed, basis_t = _seed_grid(2 * n)
    return weights, _split_rows(2 * n, BRANCHING), basis_t, tau_seed


def norm_search(A: np.ndarray, B: np.ndarray, ia: np.ndarray, ib: np.ndarray, t0: float,
                tf: float, tol: float, radius: float = 0.0
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Unchecked: min over t in [t0, tf] of max(|a(t) - b(t)| - radius, 0) for the problems
    (a, b) = (A[ia[q]], B[ib[q]]) by the compiled `_search_kernels.norm_search`
    (Properties 2, 3, 5), with the tables of the degree of A.

    Prepared arguments only (callers validate user input first): A (PA, d, N+1) and
    B (PB, d, N+1) or (PB, d, 1) (points) read-only C-contiguous float64 stacks (read-only
    for all callers alike, so that the JIT compiles one signature), ia, ib (P,) read-only
    int64, floats t0 < tf, tol > 0 and radius >= 0.
    Returns t (the time attaining dist, `scalar_time`), lower (<= dist, a certified lower
    bound of min |a - b|, radius not subtracted), point_a = a(t), point_b = b(t) (P, d),
    dist = |point_a - point_b|, each (P,) but the points.
    """
    return kernels.norm_search(A, B, ia, ib, t0, tf, tol, radius,
                               *norm_tables(A.shape[2] - 1))


def scalar_time(t0: float, tf: float, tau: float) -> float:
    """`time_at` for one tau, in plain float arithmetic."""
    return min(max(t0 + tau * (tf - t0), t0), tf)


def min_norm(curve: Bernstein, tol: float = 1e-9) -> Extremum:
    """Certified min over t of |curve(t)| (Euclidean norm), upper - lower <= tol
    (to the resolution of `norm_sq_rounding` for minima near zero)."""
    curve, tol = _curve(curve), check_tol(tol)
    # the kernel's b, the origin: a fresh (writable) array, as every caller passes b
    t, lower, value, _, _ = kernels.norm_search_one(curve.cpts, np.zeros(curve.dim), curve.t0,
                                                    curve.tf, tol, 0.0,
                                                    *norm_tables(curve.degree))
    return Extremum(value=value, t=t, lower=lower, upper=value)


def max_norm(curve: Bernstein, tol: float = 1e-9) -> Extremum:
    """Certified max over t of |curve(t)| (Euclidean norm), upper - lower <= tol."""
    curve, tol = _curve(curve), check_tol(tol)
    rounding = float(norm_sq_rounding(curve.cpts))
    res = minimize_coefficients(-norm_sq_coefficients(curve.cpts)[None],
                                max_norm_threshold(tol, rounding))
    tau = float(res.tau[0])
    value = float(np.linalg.norm(ops.evaluate(curve.cpts, np.array([tau]))))
    t = scalar_time(curve.t0, curve.tf, tau)
    upper = sqrt(max(rounding - float(res.lower[0]), 0.0))
    return Extremum(value=value, t=t, lower=value, upper=max(upper, value))


def max_speed(curve: Bernstein, tol: float = 1e-9) -> Extremum:
    """Certified max over t of |d curve/dt| (units of the curve per second)."""
    return max_norm(_curve(curve).diff(), tol)


def min_speed(curve: Bernstein, tol: float = 1e-9) -> Extremum:
    """Certified min over t of |d curve/dt| (units of the curve per second)."""
    return min_norm(_curve(curve).diff(), tol)


def max_acceleration(curve: Bernstein, tol: float = 1e-9) -> Extremum:
    """Certified max over t of |d^2 curve/dt^2| (units of the curve per second^2)."""
    return max_norm(_curve(curve).diff(2), tol)
