"""Compiled (numba) kernels of the Bernstein toolbox (Appendix A.2): de Casteljau
subdivision and the branch-and-bound searches.

Low-level: no validation, no records, no I/O; `planner.bernstein_ops`, `planner.extrema`
and `planner.distance` own the public API and call these through `planner.kernels`, which
serves them from their ahead-of-time build (`planner.aot`) when one of this source is
present, else from here. Arrays are C-contiguous float64. The constants live in
`planner.kernels` (numba compiles them in; its cache is keyed on this file only, so after
changing one there, run `python -m planner.jit` with a fresh cache or touch this file).
All kernels are `@njit(cache=True)`: the first call in a fresh environment compiles them
and stores the machine code in numba's cache (`planner.jit` picks a writable cache
directory, announces a compile on stderr, and compiles everything ahead of time:
`python -m planner.jit`); later processes load it from the cache.

Written for a short cold compile as much as for speed (each compiled function costs a
numba pipeline and an LLVM module of its own, and every caller re-optimises the callees
linked into it): few compiled functions, GJK's simplex helpers take and return scalars
(index arguments would be specialised per integer literal), no array-into-slice
assignment (its shape check formats an error message), and numpy's error model
(divisions are guarded here, so no zero-division checks). Entry points:
`split`, `scalar_search`, `norm_search`, `norm_search_one`, `spatial_search`, `gjk` and
`threshold_value`.

Bounds used (thesis Property 2, convex hull; Property 3, de Casteljau subdivision by a
precomputed K-way split matrix; Property 1, end coefficients are exact samples):

- scalar hull: a box's lower bound is its smallest coefficient;
- rational hull: rows (num, den), lower bound min_i num_i / den_i where den > 0;
- polytope: rows = a curve's d coordinates; lower bound the gap between the control
  points' bounding box and the polytope's, raised to the GJK distance between their
  hulls where the gap alone does not discard the box (values: GJK point distance).

Threshold rules (a box whose lower bound is >= threshold(best) is discarded):
THR_PLAIN best - tol; THR_FIXED a constant; THR_NORM the squared-norm rule of
`extrema.norm_threshold`; THR_MAX_NORM the rule of `extrema.max_norm`.
"""

from __future__ import annotations

from math import inf, sqrt

import numpy as np
from numba import njit

from planner import jit
from planner.kernels import (  # constants: compiled into the kernels as they are here
    BOUND_HULL,
    BOUND_POLYTOPE,
    BOUND_RATIO,
    EPS,
    GJK_MAX_ITER,
    GJK_REL_TOL,
    MAX_BOXES,
    MIN_WIDTH,
    THR_FIXED,
    THR_NORM,
    THR_PLAIN,
)

jit.configure()


def kernel(fn):
    """A compiled kernel: `njit(cache=True)` with numpy's error model, cached where
    `planner.jit` chose."""
    with jit.cache_location():
        return njit(cache=True, error_model="numpy")(fn)


@kernel
def threshold_value(kind, par, best):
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


@kernel
def split(cpts, tau):
    """Control points (left, right), each (d, N+1), of the pieces on [0, tau] and [tau, 1]
    of the polynomial with control points cpts (d, N+1): de Casteljau's algorithm
    (Property 3), left[:, r] and right[:, N-r] the end points of its r-th level."""
    d, n1 = cpts.shape
    left = np.empty((d, n1))
    right = np.empty((d, n1))
    work = np.empty(n1)
    for x in range(d):
        for c in range(n1):
            work[c] = cpts[x, c]
        for level in range(n1):
            last = n1 - 1 - level
            left[x, level] = work[0]
            right[x, last] = work[last]
            for i in range(last):
                work[i] = (1.0 - tau) * work[i] + tau * work[i + 1]
    return left, right


@kernel
def _abs_max(a):
    """Largest |entry| of a 2-D array (0 when empty)."""
    out = 0.0
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            out = max(out, abs(a[i, j]))
    return out


# ---------------------------------------------------------------- GJK (planner.gjk)


@kernel
def _segment(ax, ay, az, bx, by, bz):
    """(t, |p|^2) of the point p = (1 - t) a + t b of segment ab closest to the origin,
    t in [0, 1] (0 for a degenerate segment)."""
    ex, ey, ez = bx - ax, by - ay, bz - az
    den = ex * ex + ey * ey + ez * ez
    t = 0.0
    if den > 0.0:
        t = min(max(-(ax * ex + ay * ey + az * ez) / den, 0.0), 1.0)
    px, py, pz = ax + t * ex, ay + t * ey, az + t * ez
    return t, px * px + py * py + pz * pz


@kernel
def _triangle(ax, ay, az, bx, by, bz, cx, cy, cz):
    """Barycentric weights (wa, wb, wc) of the point of triangle abc closest to the origin
    (Ericson, Real-Time Collision Detection, 5.1.5); a degenerate (collinear or
    coincident) triangle falls back to its best edge."""
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    d1 = -(abx * ax + aby * ay + abz * az)
    d2 = -(acx * ax + acy * ay + acz * az)
    if d1 <= 0.0 and d2 <= 0.0:
        return 1.0, 0.0, 0.0
    d3 = -(abx * bx + aby * by + abz * bz)
    d4 = -(acx * bx + acy * by + acz * bz)
    if d3 >= 0.0 and d4 <= d3:
        return 0.0, 1.0, 0.0
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = min(d1 / (d1 - d3), 1.0) if d1 - d3 > 0.0 else 0.0
        return 1.0 - v, v, 0.0
    d5 = -(abx * cx + aby * cy + abz * cz)
    d6 = -(acx * cx + acy * cy + acz * cz)
    if d6 >= 0.0 and d5 <= d6:
        return 0.0, 0.0, 1.0
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = min(d2 / (d2 - d6), 1.0) if d2 - d6 > 0.0 else 0.0
        return 1.0 - w, 0.0, w
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and d4 - d3 >= 0.0 and d5 - d6 >= 0.0:
        den = (d4 - d3) + (d5 - d6)
        w = min((d4 - d3) / den, 1.0) if den > 0.0 else 0.0
        return 0.0, 1.0 - w, w
    if va > 0.0 and vb > 0.0 and vc > 0.0:
        denom = va + vb + vc
        return va / denom, vb / denom, vc / denom
    t_ab, s_ab = _segment(ax, ay, az, bx, by, bz)
    t_ac, s_ac = _segment(ax, ay, az, cx, cy, cz)
    t_bc, s_bc = _segment(bx, by, bz, cx, cy, cz)
    if s_ab <= s_ac and s_ab <= s_bc:
        return 1.0 - t_ab, t_ab, 0.0
    if s_ac <= s_bc:
        return 1.0 - t_ac, 0.0, t_ac
    return 0.0, 1.0 - t_bc, t_bc


@kernel
def _closest_simplex(P, k, lam):
    """lam[0..k-1] <- barycentric weights of the point of conv(P[0..k-1]) (1 to 4 rows of
    P (4, 3)) closest to the origin, lam[k..3] <- 0. Returns that point's |.|^2.
    A tetrahedron: Cramer's rule when the origin is inside, else its best face."""
    for r in range(4):
        lam[r] = 0.0
    if k == 1:
        lam[0] = 1.0
    elif k == 2:
        t, _ = _segment(P[0, 0], P[0, 1], P[0, 2], P[1, 0], P[1, 1], P[1, 2])
        lam[0], lam[1] = 1.0 - t, t
    elif k == 3:
        lam[0], lam[1], lam[2] = _triangle(P[0, 0], P[0, 1], P[0, 2], P[1, 0], P[1, 1],
                                           P[1, 2], P[2, 0], P[2, 1], P[2, 2])
    else:
        inside = False
        e1x, e1y, e1z = P[1, 0] - P[0, 0], P[1, 1] - P[0, 1], P[1, 2] - P[0, 2]
        e2x, e2y, e2z = P[2, 0] - P[0, 0], P[2, 1] - P[0, 1], P[2, 2] - P[0, 2]
        e3x, e3y, e3z = P[3, 0] - P[0, 0], P[3, 1] - P[0, 1], P[3, 2] - P[0, 2]
        mx, my, mz = -P[0, 0], -P[0, 1], -P[0, 2]
        # n = e2 x e3; det = e1 . n; mu_1 = m . n / det, mu_2 = e1 . (m x e3) / det,
        # mu_3 = e1 . (e2 x m) / det (Cramer's rule for m = mu_1 e1 + mu_2 e2 + mu_3 e3)
        nx, ny, nz = e2y * e3z - e2z * e3y, e2z * e3x - e2x * e3z, e2x * e3y - e2y * e3x
        det = e1x * nx + e1y * ny + e1z * nz
        scale = sqrt((e1x * e1x + e1y * e1y + e1z * e1z) * (e2x * e2x + e2y * e2y + e2z * e2z)
                     * (e3x * e3x + e3y * e3y + e3z * e3z))
        if abs(det) > 1e-12 * scale:
            mu1 = (mx * nx + my * ny + mz * nz) / det
            mu2 = (e1x * (my * e3z - mz * e3y) + e1y * (mz * e3x - mx * e3z)
                   + e1z * (mx * e3y - my * e3x)) / det
            mu3 = (e1x * (e2y * mz - e2z * my) + e1y * (e2z * mx - e2x * mz)
                   + e1z * (e2x * my - e2y * mx)) / det
            mu0 = 1.0 - mu1 - mu2 - mu3
            if mu0 >= 0.0 and mu1 >= 0.0 and mu2 >= 0.0 and mu3 >= 0.0:
                lam[0], lam[1], lam[2], lam[3] = mu0, mu1, mu2, mu3
                inside = True
        if not inside:
            best_sq = inf
            for skip in range(3, -1, -1):  # faces (0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)
                i = 1 if skip == 0 else 0
                j = i + 1 if i + 1 != skip else i + 2
                l = 2 if skip == 3 else 3
                wi, wj, wl = _triangle(P[i, 0], P[i, 1], P[i, 2], P[j, 0], P[j, 1], P[j, 2],
                                       P[l, 0], P[l, 1], P[l, 2])
                sq = 0.0
                for x in range(3):
                    sq += (wi * P[i, x] + wj * P[j, x] + wl * P[l, x]) ** 2
                if sq < best_sq:
                    best_sq = sq
                    for r in range(4):
                        lam[r] = 0.0
                    lam[i], lam[j], lam[l] = wi, wj, wl
    sq = 0.0
    for x in range(3):
        v = 0.0
        for r in range(k):
            v += lam[r] * P[r, x]
        sq += v * v
    return sq


@kernel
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
    pts = np.zeros((4, 3))  # simplex points in rows 0..k-1, a candidate in row k
    lam = np.zeros(4)
    cand_lam = np.zeros(4)
    v = np.empty(3)
    for x in range(3):
        pts[0, x] = A[0, x] - B[0, x]
        v[x] = pts[0, x]
    lam[0] = 1.0
    k = 1
    lower = 0.0
    iterations = 0
    while iterations < max_iter:
        vv = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
        if vv <= abs_tol * abs_tol:
            break
        iterations += 1
        ia, ib = 0, 0
        lo_a, hi_b = inf, -inf
        for i in range(m):
            s = A[i, 0] * v[0] + A[i, 1] * v[1] + A[i, 2] * v[2]
            if s < lo_a:
                lo_a, ia = s, i
        for j in range(n):
            s = B[j, 0] * v[0] + B[j, 1] * v[1] + B[j, 2] * v[2]
            if s > hi_b:
                hi_b, ib = s, j
        norm_v = sqrt(vv)
        lower = max(lower, (lo_a - hi_b) / norm_v)  # v . (a - b) / |v|
        if norm_v - lower <= abs_tol:
            break
        seen = False
        for r in range(k):
            if s_ia[r] == ia and s_ib[r] == ib:
                seen = True
        if seen:
            break
        for x in range(3):
            pts[k, x] = A[ia, x] - B[ib, x]
        if _closest_simplex(pts, k + 1, cand_lam) >= vv:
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
                for x in range(3):
                    pts[kept, x] = pts[r, x]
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
    distance = sqrt(sep[0] * sep[0] + sep[1] * sep[1] + sep[2] * sep[2])
    if distance <= abs_tol:
        return weights_a, weights_b, 0.0, 0.0, iterations
    lo_a, hi_b = inf, -inf
    for i in range(m):
        lo_a = min(lo_a, A[i, 0] * sep[0] + A[i, 1] * sep[1] + A[i, 2] * sep[2])
    for j in range(n):
        hi_b = max(hi_b, B[j, 0] * sep[0] + B[j, 1] * sep[1] + B[j, 2] * sep[2])
    lower = max(lower, (lo_a - hi_b) / distance)
    return weights_a, weights_b, distance, min(max(lower, 0.0), distance), iterations


# ---------------------------------------------------------------- scalar searches


@kernel
def _padded(points_rows):
    """Points given as coordinate rows (d, k), d in {2, 3}, as (k, 3) rows (z = 0 in 2-D)."""
    d, k = points_rows.shape
    out = np.zeros((k, 3))
    for x in range(d):
        for c in range(k):
            out[c, x] = points_rows[x, c]
    return out


@kernel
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
        lo, hi = inf, -inf
        for c in range(n1):
            lo, hi = min(lo, box[x, c]), max(hi, box[x, c])
        v_lo, v_hi = inf, -inf
        for r in range(V.shape[0]):
            v_lo, v_hi = min(v_lo, V[r, x]), max(v_hi, V[r, x])
        g = max(lo - v_hi, v_lo - hi, 0.0)
        gap_sq += g * g
    lb = sqrt(gap_sq)
    if lb < thr:
        lb = max(lb, gjk(_padded(box), V, abs_tol, np.int64(GJK_MAX_ITER))[3])
    return lb


@kernel
def _value(bound, x, V, abs_tol):
    """Exact function value from the coefficient rows' values x (m,) at a point; inf
    where undefined."""
    if bound == BOUND_HULL:
        return x[0]
    if bound == BOUND_RATIO:
        return x[0] / x[1] if x[1] > 0.0 else inf
    point = np.zeros((1, 3))
    for r in range(x.size):
        point[0, r] = x[r]
    return gjk(point, V, abs_tol, np.int64(GJK_MAX_ITER))[2]


@kernel
def _search_one(coef, bound, thr_kind, par, stop, split_t, basis_seed, tau_seed, V):
    """Branch-and-bound minimum of one function given by coefficient rows coef (m, n+1);
    par (3,) threshold parameters, stop: return once a sample is below it (-inf: never);
    V (v, 3) polytope vertices for BOUND_POLYTOPE (unused otherwise).
    Returns (value, tau, lower, hit); lower is -inf when hit."""
    m, n1 = coef.shape
    K = split_t.shape[0] // n1
    abs_tol = 0.0
    if bound == BOUND_POLYTOPE:  # GJK tolerance as `gjk.gjk_distance`'s default
        abs_tol = GJK_REL_TOL * max(1.0, _abs_max(coef), _abs_max(V))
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
    lb = np.empty(1)
    lb[0] = _box_lower(bound, boxes[0], thr, V, abs_tol)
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


@kernel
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


@kernel
def _time(t0, tf, tau):
    """Time in [t0, tf] of normalised time tau, clamped against rounding
    (`extrema.scalar_time`, the same operations)."""
    return min(max(t0 + tau * (tf - t0), t0), tf)


@kernel
def _norm_pair(a, b, tol, radius, weights, split_t, basis_seed, tau_seed, point_a, point_b,
               rel, work, coef, par, no_obstacle):
    """min over tau of max(|a(tau) - b(tau)| - radius, 0) for control polygons a (d, N+1)
    and b (d, N+1), or b (d, 1) a fixed point, on the same normalised time.

    Minimises the squared norm of a - b, a degree-2N polynomial with coefficients
    s_k = sum_{i+j=k} weights[i, j] G_ij (G the Gram matrix of the control points of
    a - b, weights[i, j] = C(N,i) C(N,j) / C(2N,i+j): Property 5), under the rule THR_NORM
    with the rounding margin 4 (N+1) eps max_i |a_i - b_i|^2.
    Writes point_a = a(tau), point_b = b(tau) (d,) by de Casteljau (Property 3; b itself
    when it is a point); rel, work (d, N+1), coef (1, 2N+1), par (3,) are scratch.
    Returns (tau, lower, dist): dist = |point_a - point_b| (attained), lower <= dist a
    certified lower bound of min |a - b| (radius not subtracted).
    """
    d, n1 = a.shape
    fixed = b.shape[1] == 1
    for x in range(d):
        for c in range(n1):
            rel[x, c] = a[x, c] - b[x, 0 if fixed else c]
    for c in range(2 * n1 - 1):
        coef[0, c] = 0.0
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
    par[0], par[1], par[2] = tol, radius, rounding
    # np.int64(...): plain (non-literal) ints, so `_search_one` compiles once for all
    _, t, lower_sq, _ = _search_one(coef, np.int64(BOUND_HULL), np.int64(THR_NORM), par,
                                    -inf, split_t, basis_seed, tau_seed, no_obstacle)
    for side in range(1 if fixed else 2):  # a(tau), then b(tau) unless b is a point
        src = a if side == 0 else b
        out = point_a if side == 0 else point_b
        for x in range(d):
            for c in range(n1):
                work[x, c] = src[x, c]
        for level in range(n1 - 1, 0, -1):
            for c in range(level):
                for x in range(d):
                    work[x, c] = (1.0 - t) * work[x, c] + t * work[x, c + 1]
        for x in range(d):
            out[x] = work[x, 0]
    if fixed:
        for x in range(d):
            point_b[x] = b[x, 0]
    dist_sq = 0.0
    for x in range(d):
        dist_sq += (point_a[x] - point_b[x]) ** 2
    dist = sqrt(dist_sq)
    return t, min(sqrt(max(lower_sq - rounding, 0.0)), dist), dist


@kernel
def norm_search(A, B, ia, ib, t0, tf, tol, radius, weights, split_t, basis_seed, tau_seed):
    """`_norm_pair` for P = ia.size problems (a, b) = (A[ia[q]], B[ib[q]]): control
    polygons A (PA, d, N+1), B (PB, d, N+1) or (PB, d, 1) (points) on the time interval
    [t0, tf]. Returns t (P,) (`_time`), lower (P,), point_a (P, d), point_b (P, d),
    dist (P,).
    """
    p = ia.size
    d, n1 = A.shape[1], A.shape[2]
    t = np.empty(p)
    lower = np.empty(p)
    point_a = np.empty((p, d))
    point_b = np.empty((p, d))
    dist = np.empty(p)
    rel = np.empty((d, n1))
    work = np.empty((d, n1))
    coef = np.empty((1, 2 * n1 - 1))
    par = np.empty(3)
    no_obstacle = np.empty((0, 3))
    m = B.shape[2]
    # each B[ib[q]] copied: `_norm_pair` takes b writable, as norm_search_one passes it,
    # so that it compiles once for both
    b = np.empty((d, m))
    for q in range(p):
        for x in range(d):
            for c in range(m):
                b[x, c] = B[ib[q], x, c]
        tau, lower[q], dist[q] = _norm_pair(
            A[ia[q]], b, tol, radius, weights, split_t, basis_seed, tau_seed,
            point_a[q], point_b[q], rel, work, coef, par, no_obstacle)
        t[q] = _time(t0, tf, tau)
    return t, lower, point_a, point_b, dist


@kernel
def norm_search_one(a, b, t0, tf, tol, radius, weights, split_t, basis_seed, tau_seed):
    """`_norm_pair` for one problem, answered in the form a distance record takes:
    control polygon a (d, N+1), b the other's control points (d, N+1) or a point (d, 1),
    flattened row-major to (d (N+1),) or (d,); [t0, tf] a's time interval. a is
    read-only (a curve's control points); b read-only (a view of a curve's) or writable
    (the caller's point): the JIT compiles this entry for both, and `_norm_pair` once, for
    the writable copy of b made here.
    Returns (t, lower, dist, point_a, point_b): t the time attaining dist (`_time`),
    points (d,).
    """
    d, n1 = a.shape
    m = b.size // d
    b2 = np.empty((d, m))
    for x in range(d):
        for c in range(m):
            b2[x, c] = b[x * m + c]
    point_a = np.empty(d)
    point_b = np.empty(d)
    tau, lower, dist = _norm_pair(a, b2, tol, radius, weights, split_t, basis_seed, tau_seed,
                                  point_a, point_b, np.empty((d, n1)), np.empty((d, n1)),
                                  np.empty((1, 2 * n1 - 1)), np.empty(3), np.empty((0, 3)))
    return _time(t0, tf, tau), lower, dist, point_a, point_b


# ---------------------------------------------------------------- spatial search


@kernel
def _unit_into(out, v):
    """out <- v / |v| (out <- v when |v| = 0)."""
    s = 0.0
    for x in range(v.size):
        s += v[x] * v[x]
    norm = sqrt(s) if s > 0.0 else 1.0
    for x in range(v.size):
        out[x] = v[x] / norm


@kernel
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


@kernel
def _project_extremes(q, u):
    """min over control points of q (k, K, n+1, d) . u (d,) and the max, each (k, K)."""
    k, K, n1, d = q.shape
    lo = np.empty((k, K))
    hi = np.empty((k, K))
    for b in range(k):
        for j in range(K):
            mn, mx = inf, -inf
            for c in range(n1):
                s = 0.0
                for x in range(d):
                    s += q[b, j, c, x] * u[x]
                mn, mx = min(mn, s), max(mx, s)
            lo[b, j], hi[b, j] = mn, mx
    return lo, hi


@kernel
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


@kernel
def spatial_search(A, B, split_a, split_b, basis_a, tau_a_seed, basis_b, tau_b_seed, tol,
                   stop_below):
    """Branch and bound over (tau_a, tau_b) in [0, 1]^2 for min |a(tau_a) - b(tau_b)|.

    A (d, na+1), B (d, nb+1) control points (the curves' coefficient arrays);
    split_a (K (na+1), na+1), split_b stacked K-way split matrices; basis_* (n+1, G),
    tau_*_seed (G,) seed grids.
    Each level splits both pieces of every open pair into K (K^2 child pairs), samples
    the children's corners (end control points are exact, Property 1) and keeps the pairs
    whose separating-axis lower bound (box gap, the parent pair's centroid direction and
    the best normal so far, Property 2) can still beat the best sample by tol, or, with
    stop_below > -inf, is below stop_below. Returns (best, tau_a, tau_b, lower, hit,
    point_a, point_b): point_a = a(tau_a), point_b = b(tau_b) (d,) the attained pair.
    """
    d, na1 = A.shape
    nb1 = B.shape[1]
    K = split_a.shape[0] // na1
    ga, gb = tau_a_seed.size, tau_b_seed.size
    sa = np.zeros((ga, d))
    sb = np.zeros((gb, d))
    for g in range(ga):
        for c in range(na1):
            for x in range(d):
                sa[g, x] += basis_a[c, g] * A[x, c]
    for g in range(gb):
        for c in range(nb1):
            for x in range(d):
                sb[g, x] += basis_b[c, g] * B[x, c]
    best = inf
    tau_a = tau_b = 0.0
    point_a = np.empty(d)
    point_b = np.empty(d)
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
                    point_a[x], point_b[x] = sa[i, x], sb[j, x]
    best = sqrt(best)
    for x in range(d):
        diff[x] = point_a[x] - point_b[x]
    _unit_into(u_best, diff)
    if best < stop_below:
        return best, tau_a, tau_b, 0.0, True, point_a, point_b
    limit_stop = stop_below > -inf
    pa = np.empty((1, na1, d))  # pieces hold one control point per row
    pb = np.empty((1, nb1, d))
    for x in range(d):
        for c in range(na1):
            pa[0, c, x] = A[x, c]
        for c in range(nb1):
            pb[0, c, x] = B[x, c]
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
                                    point_a[x], point_b[x] = qa[b, i, ca, x], qb[b, j, cb, x]
                                improved = True
        if improved:
            for x in range(d):
                diff[x] = point_a[x] - point_b[x]
            _unit_into(u_best, diff)
            if best < stop_below:
                return best, tau_a, tau_b, 0.0, True, point_a, point_b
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
            return best, tau_a, tau_b, min(lower, best), False, point_a, point_b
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
                        for c in range(na1):
                            for x in range(d):
                                new_pa[r, c, x] = qa[b, i, c, x]
                        for c in range(nb1):
                            for x in range(d):
                                new_pb[r, c, x] = qb[b, j, c, x]
                        lo_a_new[r] = lo_a[b] + i * step
                        lo_b_new[r] = lo_b[b] + j * step
                        lb_open[r] = lb[b, i, j]
                        r += 1
        pa, pb, lo_a, lo_b = new_pa, new_pb, lo_a_new, lo_b_new
        width = step
    for r in range(lb_open.size):  # pieces left at the resolution limit
        lower = min(lower, lb_open[r])
    return best, tau_a, tau_b, min(lower, best), False, point_a, point_b
