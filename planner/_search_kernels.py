"""Compiled (numba) kernels of the Bernstein branch-and-bound searches (Appendix A.2).

Low-level: no validation, no records; `planner.extrema` and `planner.distance` own the
public API and call these. Arrays are C-contiguous float64. All kernels are
`@njit(cache=True)`: the first call in a fresh environment compiles them (seconds) and
stores the machine code next to this file; later processes load it from the cache.

Bounds used (thesis Property 2, convex hull; Property 3, de Casteljau subdivision by a
precomputed K-way split matrix; Property 1, end coefficients are exact samples):

- scalar hull: a box's lower bound is its smallest coefficient;
- rational hull: rows (num, den), lower bound min_i num_i / den_i where den > 0;
- polytope: rows = a curve's d coordinates; lower bound the gap between the control
  points' bounding box and the polytope's, raised to the GJK distance between their
  hulls where the gap alone does not discard the box (values: GJK point distance).

Kernels: `scalar_search` (p problems, any of those bounds), `norm_search` /
`norm_search_batch` (min |c(tau) - center|: Gram matrix -> squared-norm coefficients,
Property 5, search and the attained point in one call), `spatial_search` (two
independent times, separating-axis bounds) and `gjk` (hull distance, `planner.gjk`).

Threshold rules (a box whose lower bound is >= threshold(best) is discarded):
THR_PLAIN best - tol; THR_FIXED a constant; THR_NORM the squared-norm rule of
`extrema.norm_threshold`; THR_MAX_NORM the rule of `extrema.max_norm`.
"""

from __future__ import annotations

from math import inf, sqrt

import numpy as np
from numba import njit

#: Boxes narrower than this (in normalised time) are not split further.
MIN_WIDTH = 2.0**-50
#: Frontier size at which subdivision stops (a tolerance below rounding resolution);
#: the bracket stays certified but may be wider than asked.
MAX_BOXES = 4096
EPS = float(np.finfo(np.float64).eps)

BOUND_HULL = 0
BOUND_RATIO = 1
BOUND_POLYTOPE = 2

#: GJK iteration cap inside the polytope bound (`gjk.gjk_distance`'s default).
GJK_MAX_ITER = 200

THR_PLAIN = 0
THR_FIXED = 1
THR_NORM = 2
THR_MAX_NORM = 3


@njit(cache=True)
def threshold_value(kind: int, par: np.ndarray, best: float) -> float:
    """Discard level for one problem; par = (tol or level, radius, rounding)."""
    if kind == THR_PLAIN:
        return best - par[0]
    if kind == THR_FIXED:
        return par[0]
    tol, radius, rounding = par[0], par[1], par[2]
    if kind == THR_NORM:
        h = max(sqrt(max(best + rounding, 0.0)) - radius, 0.0)
        if h > max(tol, 2.0 * sqrt(rounding)):  # below the resolution |c| is noise
            return (h - tol + radius) ** 2 + rounding
        return -inf
    attained = sqrt(max(-best - rounding, 0.0))  # THR_MAX_NORM
    return rounding - (attained + tol) ** 2


@njit(cache=True)
def _padded(points_rows):
    """Points given as coordinate rows (d, k), d in {2, 3}, as (k, 3) rows (z = 0 in 2-D)."""
    d, k = points_rows.shape
    out = np.zeros((k, 3))
    for x in range(d):
        for c in range(k):
            out[c, x] = points_rows[x, c]
    return out


@njit(cache=True)
def _box_lower(bound, box, thr, V, abs_tol):
    """Certified lower bound of the function on one box (m, n+1); thr: the current
    discard level (the polytope bound skips GJK when the box gap already reaches it)."""
    m, n1 = box.shape
    lb = inf
    if bound == BOUND_HULL:
        for c in range(n1):
            lb = min(lb, box[0, c])
        return lb
    if bound == BOUND_RATIO:
        for c in range(n1):
            if not box[1, c] > 0.0:
                return -inf
            lb = min(lb, box[0, c] / box[1, c])
        return lb
    gap_sq = 0.0  # BOUND_POLYTOPE: bounding-box gap, then GJK on the control hull
    for x in range(m):
        lo, hi = box[x].min(), box[x].max()
        v_lo, v_hi = V[:, x].min(), V[:, x].max()
        g = max(lo - v_hi, v_lo - hi, 0.0)
        gap_sq += g * g
    lb = sqrt(gap_sq)
    if lb < thr:
        lb = max(lb, gjk(_padded(box), V, abs_tol, np.int64(GJK_MAX_ITER))[3])
    return lb


@njit(cache=True)
def _value(bound, x, V, abs_tol):
    """Exact function value from the coefficient rows' values x (m,) at a point; inf
    where undefined."""
    if bound == BOUND_HULL:
        return x[0]
    if bound == BOUND_RATIO:
        return x[0] / x[1] if x[1] > 0.0 else inf
    point = np.zeros((1, 3))
    point[0, : x.size] = x
    return gjk(point, V, abs_tol, np.int64(GJK_MAX_ITER))[2]


@njit(cache=True)
def _search_one(coef, bound, thr_kind, par, stop, split_t, basis_seed, tau_seed, V):
    """Branch-and-bound minimum of one function given by coefficient rows coef (m, n+1);
    par (3,) threshold parameters, stop: return once a sample is below it (-inf: never);
    V (v, 3) polytope vertices for BOUND_POLYTOPE (unused otherwise).
    Returns (value, tau, lower, hit); lower is -inf when hit."""
    m, n1 = coef.shape
    K = split_t.shape[0] // n1
    abs_tol = 0.0
    if bound == BOUND_POLYTOPE:  # GJK tolerance as `gjk.gjk_distance`'s default
        abs_tol = 1e-12 * max(1.0, np.abs(coef).max(), np.abs(V).max())
    best, best_tau = inf, 0.0
    x = np.empty(m)
    for g in range(tau_seed.size):  # seed: exact samples on a grid
        for r in range(m):
            s = 0.0
            for c in range(n1):
                s += coef[r, c] * basis_seed[c, g]
            x[r] = s
        v = _value(bound, x, V, abs_tol)
        if v < best:
            best, best_tau = v, tau_seed[g]
    if best < stop:
        return best, best_tau, -inf, True
    boxes = coef.copy().reshape(1, m, n1)
    lo = np.zeros(1)
    thr = threshold_value(thr_kind, par, best)
    lb = np.array([_box_lower(bound, boxes[0], thr, V, abs_tol)])
    width = 1.0
    lower = inf
    while n1 > 1 and width > MIN_WIDTH and lo.size <= MAX_BOXES:
        thr = threshold_value(thr_kind, par, best)
        n_keep = 0
        for b in range(lo.size):
            if lb[b] < thr:
                n_keep += 1
            else:
                lower = min(lower, lb[b])
        if n_keep == 0:
            break
        children = np.empty((n_keep * K, m, n1))
        child_lo = np.empty(n_keep * K)
        step = width / K
        k = 0
        for b in range(lo.size):
            if not lb[b] < thr:
                continue
            for j in range(K):
                for r in range(m):
                    for c in range(n1):
                        s = 0.0
                        row = j * n1 + c
                        for i in range(n1):
                            s += split_t[row, i] * boxes[b, r, i]
                        children[k, r, c] = s
                child_lo[k] = lo[b] + j * step
                k += 1
        width = step
        boxes, lo = children, child_lo
        c_best = -1
        v_best = best
        for b in range(lo.size):
            for r in range(m):
                x[r] = boxes[b, r, 0]
            v = _value(bound, x, V, abs_tol)  # exact: the child's left end
            if v < v_best:
                v_best, c_best = v, b
        if c_best >= 0:
            best, best_tau = v_best, lo[c_best]
            if best < stop:
                return best, best_tau, -inf, True
            thr = threshold_value(thr_kind, par, best)
        lb = np.empty(lo.size)
        for b in range(lo.size):
            lb[b] = _box_lower(bound, boxes[b], thr, V, abs_tol)
    for b in range(lo.size):  # boxes left at the resolution limit keep their bounds
        lower = min(lower, lb[b])
    return best, best_tau, min(lower, best), False


@njit(cache=True)
def scalar_search(coef, bound, thr_kind, thr_par, stop_below, split_t, basis_seed, tau_seed,
                  V):
    """Branch-and-bound minimum of p functions on tau in [0, 1].

    coef (p, m, n+1) coefficient rows; thr_par (p, 3); stop_below (p,) (-inf: never);
    split_t (K (n+1), n+1) stacked K-way split matrix (child j's coefficient c is row
    j (n+1) + c); basis_seed (n+1, G) and tau_seed (G,) the seed samples.
    Returns value, tau, lower, hit, each (p,); lower is -inf for a stopped problem.
    """
    p = coef.shape[0]
    value = np.empty(p)
    tau = np.empty(p)
    lower = np.empty(p)
    hit = np.zeros(p, dtype=np.bool_)
    for q in range(p):
        value[q], tau[q], lower[q], hit[q] = _search_one(
            coef[q], bound, thr_kind, thr_par[q], stop_below[q], split_t, basis_seed, tau_seed,
            V)
    return value, tau, lower, hit


@njit(cache=True)
def norm_search(cpts, center, tol, radius, weights, split_t, basis_seed, tau_seed):
    """min over tau of max(|c(tau) - center| - radius, 0), control points cpts (d, N+1).

    Minimises the squared norm, a degree-2N polynomial with coefficients
    s_k = sum_{i+j=k} weights[i, j] G_ij (G the Gram matrix of cpts - center,
    weights[i, j] = C(N,i) C(N,j) / C(2N,i+j): Property 5), under the rule THR_NORM with
    the rounding margin 4 (N+1) eps max_i |c_i - center|^2.
    Returns (tau, lower, point, dist): `lower` a certified lower bound of
    min |c - center| (radius not subtracted), point = c(tau) (d,) by de Casteljau
    (Property 3), dist = |point - center| (attained).
    """
    d, n1 = cpts.shape
    rel = np.empty((d, n1))
    for x in range(d):
        for c in range(n1):
            rel[x, c] = cpts[x, c] - center[x]
    coef = np.zeros((1, 2 * n1 - 1))
    diag = 0.0
    for i in range(n1):
        for j in range(n1):
            g = 0.0
            for x in range(d):
                g += rel[x, i] * rel[x, j]
            if i == j:
                diag = max(diag, g)
            coef[0, i + j] += g * weights[i, j]
    rounding = 4.0 * n1 * EPS * diag
    par = np.array([tol, radius, rounding])
    # np.int64(...): plain (non-literal) ints, so `_search_one` compiles once for all callers
    _, tau, lower_sq, _ = _search_one(coef, np.int64(BOUND_HULL), np.int64(THR_NORM), par, -inf,
                                      split_t, basis_seed, tau_seed, np.empty((0, 3)))
    work = cpts.copy()
    for level in range(n1 - 1, 0, -1):
        for c in range(level):
            for x in range(d):
                work[x, c] = (1.0 - tau) * work[x, c] + tau * work[x, c + 1]
    point = work[:, 0].copy()
    dist_sq = 0.0
    for x in range(d):
        dist_sq += (point[x] - center[x]) ** 2
    return tau, sqrt(max(lower_sq - rounding, 0.0)), point, sqrt(dist_sq)


@njit(cache=True)
def _unit_into(out, v):
    """out <- v / |v| (out <- v when |v| = 0)."""
    s = 0.0
    for x in range(v.size):
        s += v[x] * v[x]
    norm = sqrt(s) if s > 0.0 else 1.0
    for x in range(v.size):
        out[x] = v[x] / norm


@njit(cache=True)
def _split_pieces(pieces, split_t, K):
    """Children (k, K, n+1, d) of pieces (k, n+1, d) by the stacked split matrix."""
    k, n1, d = pieces.shape
    out = np.empty((k, K, n1, d))
    for b in range(k):
        for j in range(K):
            for c in range(n1):
                row = j * n1 + c
                for x in range(d):
                    s = 0.0
                    for i in range(n1):
                        s += split_t[row, i] * pieces[b, i, x]
                    out[b, j, c, x] = s
    return out


@njit(cache=True)
def _project_extremes(q, u):
    """min over control points of q (k, K, n+1, d) . u (d,) and the max, each (k, K)."""
    k, K, n1, d = q.shape
    lo = np.full((k, K), inf)
    hi = np.full((k, K), -inf)
    for b in range(k):
        for j in range(K):
            for c in range(n1):
                s = 0.0
                for x in range(d):
                    s += q[b, j, c, x] * u[x]
                lo[b, j] = min(lo[b, j], s)
                hi[b, j] = max(hi[b, j], s)
    return lo, hi


@njit(cache=True)
def _piece_boxes(q):
    """Bounding boxes (lo, hi), each (k, K, d), of the control points of q (k, K, n+1, d)."""
    k, K, n1, d = q.shape
    lo = np.empty((k, K, d))
    hi = np.empty((k, K, d))
    for b in range(k):
        for j in range(K):
            for x in range(d):
                mn = mx = q[b, j, 0, x]
                for c in range(1, n1):
                    mn = min(mn, q[b, j, c, x])
                    mx = max(mx, q[b, j, c, x])
                lo[b, j, x] = mn
                hi[b, j, x] = mx
    return lo, hi


@njit(cache=True)
def spatial_search(A, B, split_a, split_b, basis_a, tau_a_seed, basis_b, tau_b_seed, tol,
                   stop_below):
    """Branch and bound over (tau_a, tau_b) in [0, 1]^2 for min |a(tau_a) - b(tau_b)|.

    A (na+1, d), B (nb+1, d) control points (one per row); split_a (K (na+1), na+1),
    split_b stacked K-way split matrices; basis_* (n+1, G), tau_*_seed (G,) seed grids.
    Each level splits both pieces of every open pair into K (K^2 child pairs), samples
    the children's corners (end control points are exact, Property 1) and keeps the pairs
    whose separating-axis lower bound (box gap, the parent pair's centroid direction and
    the best normal so far, Property 2) can still beat the best sample by tol, or, with
    stop_below > -inf, is below stop_below. Returns (best, tau_a, tau_b, lower, hit).
    """
    na1, d = A.shape
    nb1 = B.shape[0]
    K = split_a.shape[0] // na1
    ga, gb = tau_a_seed.size, tau_b_seed.size
    sa = np.zeros((ga, d))
    sb = np.zeros((gb, d))
    for g in range(ga):
        for c in range(na1):
            for x in range(d):
                sa[g, x] += basis_a[c, g] * A[c, x]
    for g in range(gb):
        for c in range(nb1):
            for x in range(d):
                sb[g, x] += basis_b[c, g] * B[c, x]
    best = inf
    tau_a = tau_b = 0.0
    u_best = np.zeros(d)
    diff = np.empty(d)
    for i in range(ga):
        for j in range(gb):
            s = 0.0
            for x in range(d):
                s += (sa[i, x] - sb[j, x]) ** 2
            if s < best:
                best, tau_a, tau_b = s, tau_a_seed[i], tau_b_seed[j]
                for x in range(d):
                    diff[x] = sa[i, x] - sb[j, x]
    best = sqrt(best)
    _unit_into(u_best, diff)
    if best < stop_below:
        return best, tau_a, tau_b, 0.0, True
    limit_stop = stop_below > -inf
    pa = A.reshape(1, na1, d).copy()
    pb = B.reshape(1, nb1, d).copy()
    lo_a = np.zeros(1)
    lo_b = np.zeros(1)
    lb_open = np.zeros(1)
    width = 1.0
    lower = inf
    u_par = np.empty(d)
    while width > MIN_WIDTH and pa.shape[0] <= MAX_BOXES:
        k = pa.shape[0]
        qa = _split_pieces(pa, split_a, K)
        qb = _split_pieces(pb, split_b, K)
        step = width / K
        # exact corner samples of every child pair
        improved = False
        for b in range(k):
            for i in range(K):
                for ea in range(2):
                    ca = ea * (na1 - 1)
                    for j in range(K):
                        for eb in range(2):
                            cb = eb * (nb1 - 1)
                            s = 0.0
                            for x in range(d):
                                s += (qa[b, i, ca, x] - qb[b, j, cb, x]) ** 2
                            s = sqrt(s)
                            if s < best:
                                best = s
                                tau_a = lo_a[b] + i * step + ea * step
                                tau_b = lo_b[b] + j * step + eb * step
                                for x in range(d):
                                    diff[x] = qa[b, i, ca, x] - qb[b, j, cb, x]
                                improved = True
        if improved:
            _unit_into(u_best, diff)
            if best < stop_below:
                return best, tau_a, tau_b, 0.0, True
        thr = stop_below if limit_stop else best - tol
        a_best_lo, _ = _project_extremes(qa, u_best)
        a_min, a_max = _piece_boxes(qa)
        b_min, b_max = _piece_boxes(qb)
        _, b_best_hi = _project_extremes(qb, u_best)
        lb = np.empty((k, K, K))
        n_keep = 0
        for b in range(k):
            for x in range(d):
                ma = 0.0
                for c in range(na1):
                    ma += pa[b, c, x]
                mb = 0.0
                for c in range(nb1):
                    mb += pb[b, c, x]
                diff[x] = ma / na1 - mb / nb1
            _unit_into(u_par, diff)
            for i in range(K):
                a_par_lo = inf
                for c in range(na1):
                    s = 0.0
                    for x in range(d):
                        s += qa[b, i, c, x] * u_par[x]
                    a_par_lo = min(a_par_lo, s)
                for j in range(K):
                    gap_sq = 0.0
                    for x in range(d):
                        g = max(a_min[b, i, x] - b_max[b, j, x], b_min[b, j, x] - a_max[b, i, x],
                                0.0)
                        gap_sq += g * g
                    b_par_hi = -inf
                    for c in range(nb1):
                        s = 0.0
                        for x in range(d):
                            s += qb[b, j, c, x] * u_par[x]
                        b_par_hi = max(b_par_hi, s)
                    v = max(sqrt(gap_sq), a_best_lo[b, i] - b_best_hi[b, j],
                            a_par_lo - b_par_hi)
                    lb[b, i, j] = v
                    if v < thr:
                        n_keep += 1
                    else:
                        lower = min(lower, v)
        if n_keep == 0:
            return best, tau_a, tau_b, min(lower, best), False
        new_pa = np.empty((n_keep, na1, d))
        new_pb = np.empty((n_keep, nb1, d))
        lo_a_new = np.empty(n_keep)
        lo_b_new = np.empty(n_keep)
        lb_open = np.empty(n_keep)
        r = 0
        for b in range(k):
            for i in range(K):
                for j in range(K):
                    if lb[b, i, j] < thr:
                        new_pa[r] = qa[b, i]
                        new_pb[r] = qb[b, j]
                        lo_a_new[r] = lo_a[b] + i * step
                        lo_b_new[r] = lo_b[b] + j * step
                        lb_open[r] = lb[b, i, j]
                        r += 1
        pa, pb, lo_a, lo_b = new_pa, new_pb, lo_a_new, lo_b_new
        width = step
    for r in range(lb_open.size):  # pieces left at the resolution limit
        lower = min(lower, lb_open[r])
    return best, tau_a, tau_b, min(lower, best), False


@njit(cache=True)
def norm_search_batch(cpts, tol, weights, split_t, basis_seed, tau_seed):
    """`norm_search` about the origin (radius 0) for each of P control polygons
    cpts (P, d, N+1). Returns tau, lower, dist, each (P,)."""
    p, d, _ = cpts.shape
    origin = np.zeros(d)
    tau = np.empty(p)
    lower = np.empty(p)
    dist = np.empty(p)
    for q in range(p):
        tau[q], lower[q], _, dist[q] = norm_search(cpts[q], origin, tol, 0.0, weights,
                                                   split_t, basis_seed, tau_seed)
    return tau, lower, dist


# ---------------------------------------------------------------- GJK (planner.gjk)


@njit(cache=True)
def _dot3(p, q):
    return p[0] * q[0] + p[1] * q[1] + p[2] * q[2]


@njit(cache=True)
def _ratio(num, den):
    """num / den clamped to [0, 1]; 0 for a non-positive denominator."""
    if den <= 0.0:
        return 0.0
    return min(max(num / den, 0.0), 1.0)


@njit(cache=True)
def _closest_segment(a, b):
    """Barycentric weights (2,) of the point of segment ab closest to the origin."""
    ab = b - a
    t = _ratio(-_dot3(a, ab), _dot3(ab, ab))
    return np.array([1.0 - t, t])


@njit(cache=True)
def _sq_norm_of(pts, lam):
    s = 0.0
    for x in range(3):
        v = 0.0
        for i in range(lam.size):
            v += lam[i] * pts[i, x]
        s += v * v
    return s


@njit(cache=True)
def _closest_triangle(a, b, c):
    """Barycentric weights (3,) of the point of triangle abc closest to the origin
    (Ericson, Real-Time Collision Detection, 5.1.5); a degenerate (collinear or
    coincident) triangle falls back to its best edge."""
    ab, ac = b - a, c - a
    d1, d2 = -_dot3(ab, a), -_dot3(ac, a)
    if d1 <= 0.0 and d2 <= 0.0:
        return np.array([1.0, 0.0, 0.0])
    d3, d4 = -_dot3(ab, b), -_dot3(ac, b)
    if d3 >= 0.0 and d4 <= d3:
        return np.array([0.0, 1.0, 0.0])
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = _ratio(d1, d1 - d3)
        return np.array([1.0 - v, v, 0.0])
    d5, d6 = -_dot3(ab, c), -_dot3(ac, c)
    if d6 >= 0.0 and d5 <= d6:
        return np.array([0.0, 0.0, 1.0])
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = _ratio(d2, d2 - d6)
        return np.array([1.0 - w, 0.0, w])
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and d4 - d3 >= 0.0 and d5 - d6 >= 0.0:
        w = _ratio(d4 - d3, (d4 - d3) + (d5 - d6))
        return np.array([0.0, 1.0 - w, w])
    if va > 0.0 and vb > 0.0 and vc > 0.0:
        denom = va + vb + vc
        return np.array([va / denom, vb / denom, vc / denom])
    pts = np.empty((3, 3))
    pts[0], pts[1], pts[2] = a, b, c
    best_lam = np.zeros(3)
    best_sq = inf
    for i, j in ((0, 1), (0, 2), (1, 2)):
        local = _closest_segment(pts[i], pts[j])
        lam = np.zeros(3)
        lam[i], lam[j] = local[0], local[1]
        sq = _sq_norm_of(pts, lam)
        if sq < best_sq:
            best_sq, best_lam = sq, lam
    return best_lam


@njit(cache=True)
def _closest_tetrahedron(pts):
    """Barycentric weights (4,) of the point of a tetrahedron pts (4, 3) closest to the
    origin: Cramer's rule when the origin is inside, else the best face."""
    a = pts[0]
    ab, ac, ad = pts[1] - a, pts[2] - a, pts[3] - a
    n = np.cross(ac, ad)
    det = _dot3(ab, n)
    scale = sqrt(_dot3(ab, ab) * _dot3(ac, ac) * _dot3(ad, ad))
    if abs(det) > 1e-12 * scale:
        m = -a
        mu1 = _dot3(m, n) / det
        mu2 = _dot3(ab, np.cross(m, ad)) / det
        mu3 = _dot3(ab, np.cross(ac, m)) / det
        lam = np.array([1.0 - mu1 - mu2 - mu3, mu1, mu2, mu3])
        if lam.min() >= 0.0:
            return lam
    best_lam = np.zeros(4)
    best_sq = inf
    for i, j, k in ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)):
        local = _closest_triangle(pts[i], pts[j], pts[k])
        lam = np.zeros(4)
        lam[i], lam[j], lam[k] = local[0], local[1], local[2]
        sq = _sq_norm_of(pts, lam)
        if sq < best_sq:
            best_sq, best_lam = sq, lam
    return best_lam


@njit(cache=True)
def _closest_simplex(pts):
    """Barycentric weights of the point of conv(pts) (1 to 4 points, rows) closest to 0."""
    k = pts.shape[0]
    if k == 1:
        return np.ones(1)
    if k == 2:
        return _closest_segment(pts[0], pts[1])
    if k == 3:
        return _closest_triangle(pts[0], pts[1], pts[2])
    return _closest_tetrahedron(pts)


@njit(cache=True)
def gjk(A, B, abs_tol, max_iter):
    """Gilbert-Johnson-Keerthi distance between conv(A) (m, 3) and conv(B) (n, 3).

    Support map s(v) = a_argmin(a.v) - b_argmax(b.v) on the Minkowski difference; stops
    when |v| - lower <= abs_tol, when the support point is already in the simplex, when
    |v| stops decreasing, or on a full tetrahedron (overlap). Every division is guarded.
    Returns (weights_a (m,), weights_b (n,), distance, lower, iterations): closest points
    weights_a @ A and weights_b @ B, certified 0 <= lower <= distance (the separating
    direction's gap), both 0 when the distance is within abs_tol of zero.
    """
    m, n = A.shape[0], B.shape[0]
    s_ia = np.zeros(4, dtype=np.int64)
    s_ib = np.zeros(4, dtype=np.int64)
    pts = np.empty((4, 3))
    lam = np.zeros(4)
    pts[0] = A[0] - B[0]
    lam[0] = 1.0
    k = 1
    v = pts[0].copy()
    lower = 0.0
    iterations = 0
    while iterations < max_iter:
        vv = _dot3(v, v)
        if vv <= abs_tol * abs_tol:
            break
        iterations += 1
        ia, ib = 0, 0
        lo_a, hi_b = inf, -inf
        for i in range(m):
            s = _dot3(A[i], v)
            if s < lo_a:
                lo_a, ia = s, i
        for j in range(n):
            s = _dot3(B[j], v)
            if s > hi_b:
                hi_b, ib = s, j
        w = A[ia] - B[ib]
        norm_v = sqrt(vv)
        lower = max(lower, _dot3(v, w) / norm_v)
        if norm_v - lower <= abs_tol:
            break
        seen = False
        for r in range(k):
            if s_ia[r] == ia and s_ib[r] == ib:
                seen = True
        if seen:
            break
        cand = np.empty((k + 1, 3))
        cand[:k] = pts[:k]
        cand[k] = w
        cand_lam = _closest_simplex(cand)
        if _sq_norm_of(cand, cand_lam) >= vv:
            break  # no strict progress: the current point is optimal to rounding
        s_ia[k], s_ib[k] = ia, ib
        total = 0.0
        for r in range(k + 1):
            if cand_lam[r] > 0.0:
                total += cand_lam[r]
        kept = 0
        for r in range(k + 1):
            if cand_lam[r] > 0.0:
                s_ia[kept], s_ib[kept] = s_ia[r], s_ib[r]
                pts[kept] = cand[r]
                lam[kept] = cand_lam[r] / total
                kept += 1
        k = kept
        for x in range(3):
            v[x] = 0.0
            for r in range(k):
                v[x] += lam[r] * pts[r, x]
        if k == 4:
            break  # positive weights on a tetrahedron: the origin is inside, hulls overlap
    weights_a = np.zeros(m)
    weights_b = np.zeros(n)
    for r in range(k):
        weights_a[s_ia[r]] += lam[r]
        weights_b[s_ib[r]] += lam[r]
    sep = np.zeros(3)
    for x in range(3):
        for i in range(m):
            sep[x] += weights_a[i] * A[i, x]
        for j in range(n):
            sep[x] -= weights_b[j] * B[j, x]
    distance = sqrt(_dot3(sep, sep))
    if distance <= abs_tol:
        return weights_a, weights_b, 0.0, 0.0, iterations
    lo_a, hi_b = inf, -inf
    for i in range(m):
        lo_a = min(lo_a, _dot3(A[i], sep))
    for j in range(n):
        hi_b = max(hi_b, _dot3(B[j], sep))
    lower = max(lower, (lo_a - hi_b) / distance)
    return weights_a, weights_b, distance, min(max(lower, 0.0), distance), iterations
