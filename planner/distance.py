"""Certified minimum distances for Bernstein curves (thesis Property 8, Appendix A.2).

All answers are `MinDistance` records with an attained distance (an upper bound, realised
by the returned points) and a certified lower bound, upper - lower <= tol (metres for
position curves). Curves are `Bernstein` polynomials of any dimension d (2-D and 3-D in
practice; polytopes need d in {2, 3} for GJK).

- curve-point, curve-sphere and curve-curve *temporal* distances minimise the squared
  norm |c(t) - x|^2, a scalar Bernstein polynomial of degree 2N (Property 5), with the
  subdivision branch and bound of `planner.extrema` (hull bounds, de Casteljau splits);
- curve-polytope distance bounds each sub-curve by the GJK distance between its
  control-point hull and the polytope (Property 2 + `planner.gjk`);
- curve-curve *spatial* distance (independent times t_a, t_b) is a branch and bound over
  pairs of sub-curves, bounded below by separating axes of their control-point hulls
  (box gaps, the current best normal, and the centroid direction);
- `collides` answers "within clearance?" (touching counts: with clearance 0 a touching
  curve collides) with early exit: a bounding-box rejection, a GJK test on the whole
  control polygons, then the search stopped at the first violating sample or as soon as
  every box is certified clear;
- `pairwise_temporal_distance` / `pairwise_collisions` do all pairs of a fleet in one
  compiled call (the separation check of eqs. 2.4/2.5).

The search loops (and GJK) are numba kernels in `planner._search_kernels`; this module
validates input, prepares control points and builds the result records.

Precision: squared norms carry a rounding margin `extrema.norm_sq_rounding` (about
1e-15 x size^2), so for minima within ~1e-7 x size of zero (touching or crossing) the
certified gap is that resolution rather than tol; the bracket itself stays valid.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from math import inf, isfinite, nextafter

import numpy as np

from planner import bernstein_ops as ops
from planner import kernels
from planner.bernstein import Bernstein
from planner.extrema import (
    Threshold,
    check_tol,
    fixed_threshold,
    minimize_coefficients,
    norm_search,
    norm_sq_coefficients,
    norm_sq_rounding,
    norm_tables,
    plain_threshold,
    scalar_time,
    uniform_split,
)
from planner.gjk import gjk_distance

#: Pieces per curve at each level of the spatial (two-time) search.
SPATIAL_BRANCHING = 4
#: Samples per degree per curve seeding the spatial search.
SPATIAL_SEED_PER_DEGREE = 3

_FLOAT64 = np.dtype(np.float64)  # a singleton: `a.dtype is _FLOAT64` for native float arrays


def _vector(value, name: str, dim: int | None = None) -> np.ndarray:
    """value as a finite float64 vector of shape (d,) (d = dim if given), else ValueError;
    value itself when it already is a C-contiguous float64 ndarray."""
    if type(value) is np.ndarray and value.dtype is _FLOAT64 and value.ndim == 1:
        arr = np.ascontiguousarray(value)
    else:
        arr = np.array(value, dtype=float)
    if arr.ndim != 1 or arr.size < 1:
        raise ValueError(f"{name} must be a vector of shape (d,), got shape {np.shape(value)}")
    if dim is not None and arr.size != dim:
        raise ValueError(f"{name} has dimension {arr.size}, expected {dim}")
    if not all(map(isfinite, arr.tolist())):  # cheaper than np.isfinite for short vectors
        raise ValueError(f"{name} must be finite (found NaN or inf)")
    return arr


def _frozen_vector(value, name: str, dim: int | None = None) -> np.ndarray:
    """`_vector` as a read-only copy (never value itself)."""
    arr = _vector(value, name, dim)
    arr = arr.copy() if arr is value else arr
    arr.setflags(write=False)
    return arr


def _check_point_result(point, name: str, dim: int) -> None:
    """For an attained distance that is not finite: ValueError if the point given to
    `kernels.norm_search_one` as b was not finite (else the distance overflowed, and the
    result stands). The distance to a curve with finite control points is finite unless
    the point is not (or it overflows), so callers test the result instead of the point:
    one test on a finite answer; the search itself is harmless on NaN or inf (its loops
    are bounded, it only reads)."""
    _vector(point, name, dim)


@dataclass(frozen=True, eq=False)  # array fields: identity equality
class Sphere:
    """Ball obstacle (a disc in 2-D): center (d,) in metres, radius >= 0 in metres."""

    center: np.ndarray
    radius: float

    def __post_init__(self):
        object.__setattr__(self, "center", _frozen_vector(self.center, "Sphere.center"))
        radius = float(self.radius)
        if not (np.isfinite(radius) and radius >= 0.0):
            raise ValueError(f"Sphere.radius must be finite and >= 0, got {self.radius!r}")
        object.__setattr__(self, "radius", radius)

    @property
    def dim(self) -> int:
        return self.center.size


@dataclass(frozen=True, eq=False)  # array fields: identity equality
class Polytope:
    """Convex polytope obstacle given by its vertices (m, d), d in {2, 3}, metres.

    Any point set is accepted; the obstacle is its convex hull.
    """

    vertices: np.ndarray

    def __post_init__(self):
        arr = np.array(self.vertices, dtype=float)
        if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] not in (2, 3):
            raise ValueError(
                f"Polytope.vertices must have shape (m, 2) or (m, 3), got {np.shape(self.vertices)}"
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError("Polytope.vertices must be finite (found NaN or inf)")
        arr.flags.writeable = False
        object.__setattr__(self, "vertices", arr)

    @property
    def dim(self) -> int:
        return self.vertices.shape[1]


@dataclass(eq=False, slots=True)  # array fields: identity equality
class MinDistance:
    """Certified minimum distance between a curve and another set.

    distance: |point_a - point_b| (attained, equals `upper`); lower <= true min <= upper,
    upper - lower <= tol. t_a: time (s) on the first curve where point_a = a(t_a);
    t_b: time on the second curve (equal to t_a for temporal distance, None when the
    other set is a point or an obstacle). point_a, point_b: shape (d,).
    A plain result record (slots, not frozen: the frozen dataclass's per-field
    `object.__setattr__` would be a tenth of a small query's time).
    """

    distance: float
    lower: float
    upper: float
    t_a: float
    t_b: float | None
    point_a: np.ndarray = field(repr=False)
    point_b: np.ndarray = field(repr=False)


@dataclass(frozen=True, eq=False)  # array fields: identity equality
class PairwiseDistance:
    """All-pairs temporal separation of n curves: arrays of shape (n, n), symmetric.

    lower, upper: certified bracket of min_t |c_i(t) - c_j(t)|; t: the time attaining
    `upper`. Diagonal entries are +inf (a curve is not compared with itself).
    """

    lower: np.ndarray
    upper: np.ndarray
    t: np.ndarray


def _check_curve(curve, name: str) -> Bernstein:
    if not isinstance(curve, Bernstein):
        raise ValueError(f"{name} must be a Bernstein polynomial, got {type(curve).__name__}")
    return curve


def _check_same_dim(a: Bernstein, other_dim: int, name: str) -> None:
    if a.dim != other_dim:
        raise ValueError(f"{name} has dimension {other_dim}, expected {a.dim} (the curve's)")


def _time(curve: Bernstein, tau: float) -> float:
    return scalar_time(curve.t0, curve.tf, tau)


def curve_point_distance(curve: Bernstein, point, tol: float = 1e-6) -> MinDistance:
    """min_t |curve(t) - point| with a certified bracket (Property 8); point (d,)."""
    if not isinstance(curve, Bernstein):
        _check_curve(curve, "curve")
    a = curve._cpts  # the slots, not the properties: a fifth of this wrapper's own time
    d, n1 = a.shape
    # the kernel's b: the point itself when it is a float64 (d,), of any strides (the
    # kernel copies it; its finiteness is tested on the result), else a validated copy
    b = point
    if not (type(b) is np.ndarray and b.dtype is _FLOAT64 and b.ndim == 1 and len(b) == d):
        b = _vector(point, "point", d)
    t, lower, upper, point_a, point_b = kernels.norm_search_one(
        a, b, curve._t0, curve._tf, check_tol(tol), 0.0, *norm_tables(n1 - 1))
    if not isfinite(upper):
        _check_point_result(point, "point", d)
    return MinDistance(upper, lower, upper, t, None, point_a, point_b)


def _sphere_distance(curve: Bernstein, sphere: Sphere, tol: float) -> MinDistance:
    _check_same_dim(curve, sphere.dim, "obstacle")
    r, center = sphere.radius, sphere.center
    t, lower, norm, point_a, _ = kernels.norm_search_one(
        curve.cpts, center, curve.t0, curve.tf, tol, r, *norm_tables(curve.degree))
    offset = point_a - center
    point_b = center + offset * (r / norm) if norm > r else point_a.copy()
    dist = max(norm - r, 0.0)
    return MinDistance(dist, max(lower - r, 0.0), dist, t, None, point_a, point_b)


def _polytope_search(cpts: np.ndarray, V: np.ndarray, threshold: Threshold,
                     stop: float = -inf) -> tuple[float, float, float, bool]:
    """Compiled subdivision search for min_tau dist(c(tau), conv(V)), control points
    cpts (d, N+1), V (v, d): sub-curves bounded below by their bounding-box gap and the
    GJK distance of their control-point hull to the polytope (Property 2), halved by de
    Casteljau (Property 3). Returns (best, tau, lower, hit); lower is -inf when hit."""
    res = minimize_coefficients(cpts[None], threshold, stop_below=np.array([stop]),
                                bound=kernels.BOUND_POLYTOPE, obstacle=V, branching=2)
    return float(res.value[0]), float(res.tau[0]), float(res.lower[0]), bool(res.hit[0])


def _polytope_distance(curve: Bernstein, poly: Polytope, tol: float) -> MinDistance:
    _check_same_dim(curve, poly.dim, "obstacle")
    best, tau, lower, _ = _polytope_search(curve.cpts, poly.vertices, plain_threshold(tol))
    t = _time(curve, tau)
    point_a = curve(t)
    g = gjk_distance(point_a[None, :], poly.vertices)
    upper = min(best, g.distance)
    return MinDistance(upper, min(lower, upper), upper, t, None, point_a, g.point_b)


def curve_obstacle_distance(
    curve: Bernstein, obstacle: Sphere | Polytope, tol: float = 1e-6
) -> MinDistance:
    """Certified distance from a curve to a `Sphere` or convex `Polytope` (0 if it enters).

    point_b is the closest point on the obstacle (on the surface for a sphere).
    """
    curve = _check_curve(curve, "curve")
    tol = check_tol(tol)
    if isinstance(obstacle, Sphere):
        return _sphere_distance(curve, obstacle, tol)
    if isinstance(obstacle, Polytope):
        return _polytope_distance(curve, obstacle, tol)
    raise ValueError(f"obstacle must be a Sphere or a Polytope, got {type(obstacle).__name__}")


def _common_interval(a: Bernstein, b: Bernstein) -> tuple[Bernstein, Bernstein]:
    """Both curves restricted to their common time interval, at a common degree."""
    if a.t0 == b.t0 and a.tf == b.tf and a.degree == b.degree:
        return a, b
    t0, tf = max(a.t0, b.t0), min(a.tf, b.tf)
    if not tf > t0:
        raise ValueError(
            f"a on [{a.t0}, {a.tf}] and b on [{b.t0}, {b.tf}] share no time interval"
        )
    if (a.t0, a.tf) != (t0, tf):
        a = a.segment(t0, tf)
    if (b.t0, b.tf) != (t0, tf):
        b = b.segment(t0, tf)
    n = max(a.degree, b.degree)
    return a.elevate(n - a.degree), b.elevate(n - b.degree)


def _check_pair(a, b) -> tuple[Bernstein, Bernstein]:
    a, b = _check_curve(a, "a"), _check_curve(b, "b")
    _check_same_dim(a, b.dim, "b")
    return a, b


def temporal_distance(a: Bernstein, b: Bernstein, tol: float = 1e-6) -> MinDistance:
    """min_t |a(t) - b(t)| over the common time interval (temporal separation, Property 8
    applied to the difference polynomial a - b), with a certified bracket."""
    if not (isinstance(a, Bernstein) and isinstance(b, Bernstein)):
        _check_pair(a, b)  # raises
    tol = check_tol(tol)
    A, B, t0, tf = a.cpts, b.cpts, a.t0, a.tf
    if A.shape != B.shape or t0 != b.t0 or tf != b.tf:  # else already `_common_interval`'s
        _check_same_dim(a, b.dim, "b")
        a, b = _common_interval(a, b)
        A, B, t0, tf = a.cpts, b.cpts, a.t0, a.tf
    t, lower, upper, point_a, point_b = kernels.norm_search_one(  # B.ravel(): a view
        A, B.ravel(), t0, tf, tol, 0.0, *norm_tables(A.shape[1] - 1))
    return MinDistance(upper, lower, upper, t, t, point_a, point_b)


@lru_cache(maxsize=128)
def _spatial_tables(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stacked K-way split matrix (K (n+1), n+1), seed basis (n+1, G) and seed times (G,)
    of the spatial search for degree n."""
    tau = np.linspace(0.0, 1.0, SPATIAL_SEED_PER_DEGREE * max(n, 1) + 1)
    out = (np.ascontiguousarray(uniform_split(n, SPATIAL_BRANCHING).T),
           np.ascontiguousarray(ops.basis_matrix(n, tau).T), tau)
    for arr in out:
        arr.flags.writeable = False
    return out


def _spatial_search(A: np.ndarray, B: np.ndarray, tol: float, stop_below: float = -inf):
    """Branch and bound over (tau_a, tau_b) in [0, 1]^2 for min |a(tau_a) - b(tau_b)|, for
    control points A (d, na+1), B (d, nb+1) (curves' `cpts`: read-only C-contiguous
    float64, as the kernel takes them), floats tol, stop_below; the compiled
    `_search_kernels.spatial_search`. Returns (best, tau_a, tau_b, lower, hit, point_a,
    point_b)."""
    split_a, basis_a, seed_a = _spatial_tables(A.shape[1] - 1)
    split_b, basis_b, seed_b = (_spatial_tables(B.shape[1] - 1) if B.shape[1] != A.shape[1]
                                else (split_a, basis_a, seed_a))
    return kernels.spatial_search(A, B, split_a, split_b, basis_a, seed_a, basis_b, seed_b, tol,
                                  stop_below)


def spatial_distance(a: Bernstein, b: Bernstein, tol: float = 1e-6) -> MinDistance:
    """min over t_a, t_b (independently) of |a(t_a) - b(t_b)|: spatial separation of the
    two paths (Property 8), with a certified bracket upper - lower <= tol."""
    a, b = _check_pair(a, b)
    tol = check_tol(tol)
    upper, tau_a, tau_b, lower, _, pa, pb = _spatial_search(a.cpts, b.cpts, tol)
    return MinDistance(upper, min(lower, upper), upper, _time(a, tau_a), _time(b, tau_b), pa, pb)


def _check_clearance(clearance: float) -> float:
    try:
        clearance = float(clearance)
    except (TypeError, ValueError):
        raise ValueError(f"clearance must be a number, got {clearance!r}") from None
    if not (isfinite(clearance) and clearance >= 0.0):
        raise ValueError(f"clearance must be finite and >= 0, got {clearance!r}")
    return clearance


def _clear_level(level: float) -> float:
    """The smallest float above level: a lower bound >= it proves the value > level."""
    return nextafter(level, inf)


def _boxes_apart(cpts: np.ndarray, lo: np.ndarray, hi: np.ndarray, level_sq: float) -> bool:
    """True when the squared gap between the bounding box of cpts (d, N+1) and the box
    [lo, hi] (d,) is at least level_sq: then so is the curve's (Property 2)."""
    gap = np.maximum(np.maximum(cpts.min(axis=1) - hi, lo - cpts.max(axis=1)), 0.0)
    return float(gap @ gap) >= level_sq


def _point_collides(cpts: np.ndarray, center: np.ndarray, reach: float,
                    bounds: tuple[np.ndarray, np.ndarray] | None = None) -> bool:
    """True unless min_tau |c(tau) - center| > reach is certified, for control points
    cpts (d, N+1): touching (distance = reach) and distances within the squared-norm
    resolution of reach count as collisions. bounds: the control points' per-axis
    bounds if known (`Bernstein.hull_bounds`)."""
    lo, hi = bounds if bounds is not None else (cpts.min(axis=1), cpts.max(axis=1))
    near_sq = far_sq = 0.0  # the control box's nearest and farthest corner from the centre
    for low, high, x in zip(lo.tolist(), hi.tolist(), center.tolist(), strict=True):
        low, high = low - x, high - x  # exact bounds of cpts - x (rounding is monotone)
        near = low if low > 0.0 else (high if high < 0.0 else 0.0)
        near_sq += near * near
        far_sq += max(-low, high) ** 2
    # squared norms are known to +-rounding (at most `norm_sq_rounding` of cpts - center,
    # bounded by the farthest corner): certified clear once a box's lower bound reaches
    # reach^2 + 2 rounding (strictly above), a collision once a sample falls below
    clear = _clear_level(reach * reach + 8.0 * cpts.shape[1] * kernels.EPS * far_sq)
    if near_sq >= clear:
        return False  # the control points' bounding box is clear (Property 2)
    rel = cpts - center[:, None]
    if np.square(rel[:, [0, -1]]).sum(0).min() < clear:
        return True  # an end point (Property 1) is already too close
    level = np.array([clear])
    res = minimize_coefficients(norm_sq_coefficients(rel)[None], fixed_threshold(level),
                                stop_below=level)
    return bool(res.hit[0] or res.lower[0] < clear)


def _spatial_resolution(A: np.ndarray, B: np.ndarray) -> float:
    """Rounding margin (metres) of the spatial search's samples and separating-axis bounds
    for control points A, B (d, n+1): 4 (n+1) eps times the largest coordinate."""
    n1 = max(A.shape[1], B.shape[1])
    return 4.0 * n1 * kernels.EPS * max(float(np.abs(A).max()), float(np.abs(B).max()))


def collides(curve: Bernstein, other, clearance: float, *, spatial: bool = False) -> bool:
    """True iff `curve` comes within `clearance` (metres) of `other`: touching counts.

    other: a point (d,), a `Sphere`, a `Polytope`, or another `Bernstein` curve; for a
    curve the comparison is temporal (same t) unless `spatial=True` (any t_a, t_b).
    With clearance 0 a curve that touches `other` collides: a distance <= the
    floating-point resolution of the certificate (about 1e-7 x the coordinates' size for
    squared norms, 1e-12 x for polytopes) is a collision; so is any curve that cannot be
    certified farther than `clearance` at that resolution.
    Exits early: bounding boxes and hulls first, then the subdivision search stops at the
    first sample within the clearance or when every piece is certified clear.
    """
    curve = _check_curve(curve, "curve")
    clearance = _check_clearance(clearance)
    if isinstance(other, Bernstein):
        _check_same_dim(curve, other.dim, "other")
        if not spatial:
            a, b = _common_interval(curve, other)
            return _point_collides(a.cpts - b.cpts, np.zeros(curve.dim), clearance)
        A, B = curve.cpts, other.cpts
        clear = _clear_level(clearance + 2.0 * _spatial_resolution(A, B))
        if _boxes_apart(A, B.min(axis=1), B.max(axis=1), clear * clear):
            return False
        if A.shape[0] in (2, 3) and gjk_distance(A.T, B.T).lower_bound >= clear:
            return False  # control hulls apart (GJK works in 2-D and 3-D)
        _, _, _, lower, hit, _, _ = _spatial_search(A, B, 0.0, stop_below=clear)
        return hit or lower < clear  # not certified clear counts as a collision
    if spatial:
        raise ValueError("spatial=True needs other to be a Bernstein curve")
    if isinstance(other, Sphere):
        _check_same_dim(curve, other.dim, "other")
        return _point_collides(curve.cpts, other.center, clearance + other.radius,
                               curve.hull_bounds())
    if isinstance(other, Polytope):
        _check_same_dim(curve, other.dim, "other")
        V = other.vertices
        # GJK values and bounds are known to +-its tolerance (`gjk.gjk_distance`)
        scale = max(1.0, float(np.abs(curve.cpts).max()), float(np.abs(V).max()))
        clear = _clear_level(clearance + 2.0 * kernels.GJK_REL_TOL * scale)
        if _boxes_apart(curve.cpts, V.min(axis=0), V.max(axis=0), clear * clear):
            return False
        if gjk_distance(curve.cpts.T, V).lower_bound >= clear:
            return False
        _, _, lower, hit = _polytope_search(curve.cpts, V, fixed_threshold(clear), clear)
        return hit or lower < clear
    point = _frozen_vector(other, "other", curve.dim)
    return _point_collides(curve.cpts, point, clearance, curve.hull_bounds())


def _fleet(curves) -> tuple[np.ndarray, Bernstein]:
    """Read-only control points (n, d, N+1) of n >= 2 curves sharing one interval, at a
    common degree, and the first curve."""
    curves = list(curves)
    if len(curves) < 2:
        raise ValueError(f"curves must hold at least two curves, got {len(curves)}")
    first = _check_curve(curves[0], "curves[0]")
    (dim, n1), t0, tf = first.cpts.shape, first.t0, first.tf
    same_degree = True
    for k, c in enumerate(curves):
        if not isinstance(c, Bernstein):
            _check_curve(c, f"curves[{k}]")
        shape = c.cpts.shape
        if shape[0] != dim:
            raise ValueError(f"curves[{k}] has dimension {shape[0]}, expected {dim}")
        if c.t0 != t0 or c.tf != tf:
            raise ValueError(
                f"curves[{k}] is defined on [{c.t0}, {c.tf}], expected [{t0}, {tf}] like curves[0]"
            )
        same_degree = same_degree and shape[1] == n1
    if same_degree:
        cpts = [c.cpts for c in curves]
    else:
        n = max(c.degree for c in curves)
        cpts = [c.cpts if c.degree == n else c.elevate(n - c.degree).cpts for c in curves]
    # (n d, N+1) rows to (n, d, N+1): np.stack's result, without its per-array expand_dims
    stacked = np.concatenate(cpts).reshape(len(cpts), dim, -1)
    stacked.setflags(write=False)
    return stacked, first


def _fleet_differences(curves) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs (i, j), i < j, and control points (P, d, N+1) of c_i - c_j at a common degree."""
    stacked, _ = _fleet(curves)
    i, j = _pairs(len(stacked))
    return i, j, stacked[i] - stacked[j]


@lru_cache(maxsize=64)
def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j), i < j < n, read-only (np.triu_indices, cached)."""
    i, j = np.triu_indices(n, 1)
    i.setflags(write=False)
    j.setflags(write=False)
    return i, j


@lru_cache(maxsize=64)
def _flat_pairs(n: int) -> np.ndarray:
    """Flat indices into (n, n) of the pairs (i, j), i < j, then of (j, i), read-only."""
    i, j = _pairs(n)
    out = np.concatenate((i * n + j, j * n + i))
    out.setflags(write=False)
    return out


def _norm_sq_batch(diff: np.ndarray) -> np.ndarray:
    """(P, 1, 2N+1) coefficients of |c_p(tau)|^2 for control points diff (P, d, N+1)."""
    n = diff.shape[2] - 1
    gram = np.swapaxes(diff, 1, 2) @ diff
    return (gram.reshape(len(diff), -1) @ ops.product_matrix(n, n))[:, None, :]


def pairwise_temporal_distance(curves, tol: float = 1e-6) -> PairwiseDistance:
    """Certified min_t |c_i(t) - c_j(t)| for every pair of curves sharing one interval.

    All pairs are searched in one compiled call (`extrema.norm_search` on the curves'
    stacked control points and the pairs' indices).
    """
    tol = check_tol(tol)
    stacked, ref = _fleet(curves)
    n = len(stacked)
    i, j = _pairs(n)
    t, lower, _, _, dist = norm_search(stacked, stacked, i, j, ref.t0, ref.tf, tol)
    flat = np.full((3, n * n), np.inf)  # lower, upper, t; symmetric
    vals = np.array((lower, dist, t))
    flat[:, _flat_pairs(n)] = np.concatenate((vals, vals), axis=1)
    out = flat.reshape(3, n, n)
    return PairwiseDistance(lower=out[0], upper=out[1], t=out[2])


def pairwise_collisions(curves, clearance: float) -> np.ndarray:
    """(n, n) boolean matrix: True where curves i and j come within `clearance` of each
    other at the same time (temporal separation check of a fleet; touching counts, as in
    `collides`), False on the diagonal."""
    clearance = _check_clearance(clearance)
    i, j, diff = _fleet_differences(curves)
    n = int(j[-1]) + 1
    # per pair as `_point_collides`: certified clear strictly above reach^2 + 2 rounding
    clear = np.nextafter(clearance * clearance + 2.0 * norm_sq_rounding(diff), inf)  # (P,)
    ends = np.square(diff[:, :, [0, -1]]).sum(1).min(1) < clear
    box_gap = np.maximum(np.maximum(diff.min(2), -diff.max(2)), 0.0)  # (P, d)
    open_ = ~ends & (np.square(box_gap).sum(1) < clear)  # boxes reach the origin
    hit = ends.copy()
    if open_.any():
        level = clear[open_]
        res = minimize_coefficients(_norm_sq_batch(diff[open_]), fixed_threshold(level),
                                    stop_below=level)
        hit[open_] = res.hit | (res.lower < level)
    out = np.zeros((n, n), dtype=bool)
    out[i, j] = hit
    out[j, i] = hit
    return out
