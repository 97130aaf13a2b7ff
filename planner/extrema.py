"""Certified extrema of Bernstein polynomials by subdivision (thesis Appendix A.2).

Branch and bound on the convex-hull property (Property 2: on any sub-interval the
polynomial lies between its smallest and largest control point) with de Casteljau
subdivision (Property 3). Every box's lower bound is its smallest coefficient; every
split point's value is an exact sample (the shared end coefficient, Property 1), so the
best sample is an upper bound of the minimum. A box is discarded once its lower bound
cannot beat the best sample by more than the tolerance, which leaves a certified bracket
[lower, upper] of width <= tol around the true minimum.

The engine `minimize_coefficients` works on normalised time tau in [0, 1], on many
problems of the same degree at once (one frontier of boxes, each split into K pieces by
one product with a precomputed K-way split matrix built from `bernstein_ops.split`),
with a pluggable box bound so `planner.rational` and `planner.distance` reuse it. A
single problem takes a scalar-bookkeeping path with the same algorithm. Boxes are stored
coefficient index first, (N+1, m, k), so hull reductions run over the leading axis.

Squared norms (`min_norm`, `max_norm`, distances) carry a rounding margin
(`norm_sq_rounding`): the brackets stay certified, and for a minimum norm within
~sqrt(margin) of zero the bracket width is that resolution rather than tol.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from math import sqrt

import numpy as np

from planner import bernstein_ops as ops
from planner.bernstein import Bernstein

#: Boxes narrower than this (in normalised time) are not split further.
MIN_WIDTH = 2.0**-50
#: Frontier size at which subdivision stops (a tolerance below rounding resolution);
#: the bracket stays certified but may be wider than asked.
MAX_BOXES = 4096
#: Samples per degree used to seed the best value before branching.
SEED_SAMPLES_PER_DEGREE = 2
#: Children per box at each branching step (a K-way de Casteljau split).
BRANCHING = 16
EPS = float(np.finfo(float).eps)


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
    try:
        tol = float(tol)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number, got {tol!r}") from None
    if not (np.isfinite(tol) and tol > 0.0):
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


def _scalar_lower(boxes: np.ndarray) -> np.ndarray:
    return boxes[:, 0, :].min(axis=0)


def _scalar_value(point: np.ndarray) -> np.ndarray:
    return point[..., 0]


def _split_boxes(boxes: np.ndarray, split_t: np.ndarray, branching: int) -> np.ndarray:
    """Children (n+1, m, K k) of boxes (n+1, m, k); child j*k + i is piece j of box i."""
    n1, m, k = boxes.shape
    out = (split_t @ boxes.reshape(n1, m * k)).reshape(branching, n1, m, k)
    return out.transpose(1, 2, 0, 3).reshape(n1, m, branching * k)


def minimize_coefficients(
    coef: np.ndarray,
    threshold: Callable[[np.ndarray], np.ndarray],
    *,
    stop_below: np.ndarray | None = None,
    box_lower: Callable[[np.ndarray], np.ndarray] = _scalar_lower,
    point_value: Callable[[np.ndarray], np.ndarray] = _scalar_value,
    branching: int = BRANCHING,
) -> BatchMinimum:
    """Branch-and-bound minimum of p functions given by Bernstein data on tau in [0, 1].

    coef: (p, m, n+1) coefficient rows per problem (m = 1 for a scalar polynomial; m > 1
      when a box's value is built from several polynomials, e.g. a ratio).
    threshold(best) -> (p,): a box whose lower bound is >= threshold[problem] cannot
      improve the answer enough and is discarded (for a plain tolerance: best - tol).
    stop_below: optional (p,); a problem stops as soon as its best value is below it.
    box_lower(boxes (n+1, m, k)) -> (k,): certified lower bound of the function on each
      box (boxes are stored coefficient index first, so hull reductions run over axis 0).
    point_value(x (..., m)) -> (...): exact function value from the coefficient rows'
      values at a point (np.inf where undefined).
    branching: children per split box.
    """
    p, m, n1 = coef.shape
    n = n1 - 1
    tau_seed, basis_t = _seed_grid(n)
    seed_vals = point_value((coef @ basis_t).transpose(0, 2, 1))  # (p, G)
    if p == 1 and n > 0:
        return _minimize_one(coef, seed_vals[0], threshold, stop_below, box_lower,
                             point_value, branching)
    idx = seed_vals.argmin(axis=1)
    rows = np.arange(p)
    best = seed_vals[rows, idx].astype(float)
    best_tau = tau_seed[idx].astype(float)
    hit = np.zeros(p, dtype=bool) if stop_below is None else best < stop_below
    boxes = np.ascontiguousarray(coef.transpose(2, 1, 0))  # (n+1, m, p)
    if n == 0:
        return BatchMinimum(best, best_tau, np.minimum(best, box_lower(boxes)), hit)

    split_t = np.ascontiguousarray(uniform_split(n, branching).T)
    offsets = np.arange(branching) / branching
    boxes = boxes[:, :, ~hit]
    pid = rows[~hit]
    lo = np.zeros(len(pid))
    width = 1.0
    lb = box_lower(boxes)
    dropped_pid, dropped_lb = [], []
    while width > MIN_WIDTH and len(pid) <= MAX_BOXES:
        keep = lb < threshold(best)[pid]
        if stop_below is not None:
            keep &= ~hit[pid]
        dropped_pid.append(pid[~keep])
        dropped_lb.append(lb[~keep])
        boxes, pid, lo, lb = boxes[:, :, keep], pid[keep], lo[keep], lb[keep]
        if len(pid) == 0:
            break
        boxes = _split_boxes(boxes, split_t, branching)
        lo = (offsets[:, None] * width + lo).ravel()
        width /= branching
        pid = np.tile(pid, branching)
        vals = point_value(boxes[0].T)  # exact values at the children's left ends
        improved = vals < best[pid]
        if improved.any():
            cand_pid, cand_val, cand_tau = pid[improved], vals[improved], lo[improved]
            np.minimum.at(best, cand_pid, cand_val)
            winner = cand_val == best[cand_pid]
            best_tau[cand_pid[winner]] = cand_tau[winner]
            if stop_below is not None:
                hit |= best < stop_below
        lb = box_lower(boxes)
    dropped_pid.append(pid)  # boxes left at the resolution limit keep their bounds
    dropped_lb.append(lb)
    lower = np.full(p, np.inf)
    np.minimum.at(lower, np.concatenate(dropped_pid), np.concatenate(dropped_lb))
    return BatchMinimum(best, best_tau, np.minimum(lower, best), hit)


def _as_float(x) -> float:
    return float(np.asarray(x).reshape(-1)[0])


def _minimize_one(coef, seed_vals, threshold, stop_below, box_lower, point_value, branching):
    """`minimize_coefficients` for a single problem (p = 1) with scalar bookkeeping: the
    same algorithm without the per-problem scatter operations that dominate at p = 1."""
    _, m, n1 = coef.shape
    tau_seed, _ = _seed_grid(n1 - 1)
    i = int(seed_vals.argmin())
    best, best_tau = float(seed_vals[i]), float(tau_seed[i])
    stop = -np.inf if stop_below is None else float(stop_below[0])

    def result(lower: float) -> BatchMinimum:
        return BatchMinimum(np.array([best]), np.array([best_tau]),
                            np.array([min(lower, best)]), np.array([best < stop]))

    if best < stop:
        return result(-np.inf)
    split_t = uniform_split(n1 - 1, branching).T
    offsets = np.arange(branching) / branching
    thr = _as_float(threshold(best))
    boxes = coef.transpose(2, 1, 0)  # (n+1, m, 1)
    lo, lb = np.zeros(1), box_lower(boxes)
    width, lower = 1.0, np.inf
    while width > MIN_WIDTH and len(lo) <= MAX_BOXES:
        keep = lb < thr
        n_keep = int(np.count_nonzero(keep))
        if n_keep < len(lo):
            lower = min(lower, float(lb[~keep].min()))
            if n_keep == 0:
                return result(lower)
            boxes, lo = boxes[:, :, keep], lo[keep]
        boxes = _split_boxes(boxes, split_t, branching)
        lo = (offsets[:, None] * width + lo).ravel()
        width /= branching
        vals = point_value(boxes[0].T)  # exact values at the children's left ends
        c = int(vals.argmin())
        if vals[c] < best:
            best, best_tau = float(vals[c]), float(lo[c])
            if best < stop:
                return result(-np.inf)
            thr = _as_float(threshold(best))
        lb = box_lower(boxes)
    return result(min(lower, float(lb.min())))  # boxes left at the resolution limit


def _plain_threshold(tol: float) -> Callable[[np.ndarray], np.ndarray]:
    return lambda best: best - tol


def _scalar_minimum(poly: Bernstein, tol: float, sign: float) -> Extremum:
    coef = sign * poly.cpts[None, :, :]
    res = minimize_coefficients(coef, _plain_threshold(tol))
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


def norm_threshold(tol: float, radius: np.ndarray | float = 0.0,
                   rounding: np.ndarray | float = 0.0):
    """Threshold for minimising h(s) = max(sqrt(s) - radius, 0) over squared norms s.

    Squared norms are known to +-rounding. A box with lower bound lb is discarded when
    h(lb - rounding) >= h(best + rounding) - tol, i.e.
    lb >= (h(best + rounding) - tol + radius)^2 + rounding, or always once
    h(best + rounding) <= max(tol, 2 sqrt(rounding)) (the resolution floor).
    """

    scalar = isinstance(radius, float | int) and isinstance(rounding, float | int)
    if scalar:
        resolved = max(tol, 2.0 * sqrt(rounding))  # below this |c| is noise
    else:
        resolved = np.maximum(tol, 2.0 * np.sqrt(rounding))

    def threshold(best: np.ndarray) -> np.ndarray:
        h = np.maximum(np.sqrt(np.maximum(best + rounding, 0.0)) - radius, 0.0)
        return np.where(h > resolved, np.square(h - tol + radius) + rounding, -np.inf)

    if not scalar:
        return threshold
    r, rho, res = float(radius), float(rounding), float(resolved)

    def scalar_or_vector(best):
        """Plain float arithmetic for the single-problem engine, numpy for batches."""
        if isinstance(best, np.ndarray):
            return threshold(best)
        h = max(sqrt(max(best + rho, 0.0)) - r, 0.0)
        return (h - tol + r) ** 2 + rho if h > res else -np.inf

    return scalar_or_vector


def _curve(curve: Bernstein, name: str = "curve") -> Bernstein:
    if not isinstance(curve, Bernstein):
        raise ValueError(f"{name} must be a Bernstein polynomial, got {type(curve).__name__}")
    return curve


def min_norm_search(cpts: np.ndarray, tol: float, radius: float = 0.0) -> tuple[float, float]:
    """min over tau of max(|c(tau)| - radius, 0) for control points cpts (d, N+1).

    Returns (tau, lower) with `lower` a certified lower bound of min |c| (before the
    radius is subtracted); evaluate the curve at tau for the attained value.
    """
    n = cpts.shape[1] - 1
    gram = cpts.T @ cpts  # its diagonal holds |c_i|^2: the rounding margin for free
    rounding = 4.0 * (n + 1) * EPS * float(gram.diagonal().max())
    coef = (gram.reshape(1, 1, -1) @ ops.product_matrix(n, n))  # (1, 1, 2N+1), Property 5
    res = minimize_coefficients(coef, norm_threshold(tol, float(radius), rounding))
    return float(res.tau[0]), sqrt(max(float(res.lower[0]) - rounding, 0.0))


def _norm_at(curve: Bernstein, tau: float) -> tuple[float, float]:
    t = float(time_at(curve.t0, curve.tf, tau))
    return t, float(np.sqrt(np.square(ops.evaluate(curve.cpts, np.array([tau]))).sum()))


def min_norm(curve: Bernstein, tol: float = 1e-9) -> Extremum:
    """Certified min over t of |curve(t)| (Euclidean norm), upper - lower <= tol
    (to the resolution of `norm_sq_rounding` for minima near zero)."""
    curve, tol = _curve(curve), check_tol(tol)
    tau, lower = min_norm_search(curve.cpts, tol)
    t, value = _norm_at(curve, tau)
    return Extremum(value=value, t=t, lower=min(lower, value), upper=value)


def max_norm(curve: Bernstein, tol: float = 1e-9) -> Extremum:
    """Certified max over t of |curve(t)| (Euclidean norm), upper - lower <= tol."""
    curve, tol = _curve(curve), check_tol(tol)
    rounding = float(norm_sq_rounding(curve.cpts))

    def threshold(best: np.ndarray) -> np.ndarray:
        attained = np.sqrt(np.maximum(-best - rounding, 0.0))
        return rounding - np.square(attained + tol)

    res = minimize_coefficients(-norm_sq_coefficients(curve.cpts)[None], threshold)
    t, value = _norm_at(curve, float(res.tau[0]))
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
