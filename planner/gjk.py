"""GJK (Gilbert-Johnson-Keerthi) distance between the convex hulls of two point sets.

Used on Bernstein control points: by the convex-hull property (thesis Property 2) the
distance between the hulls of two control polygons is a lower bound of the distance
between the curves (Property 8). Works in 2-D and 3-D (2-D inputs are embedded in the
plane z = 0). Point sets are arrays of shape (m, d), one point per row (scipy's
convention; a Bernstein curve's control points are `curve.cpts.T`).

Besides the distance and the closest points, the result carries a witness: the convex
weights that express each closest point in its own set, and a certified lower bound from
the separating direction v = point_a - point_b (min_i a_i . v - max_j b_j . v) / |v|, so
`lower_bound <= distance` is a duality gap anyone can check.

The simplex sub-algorithm works on plain floats: closest point to the origin on a
segment, triangle (Ericson, "Real-Time Collision Detection", 5.1.5) or tetrahedron, with
every division guarded, so degenerate (coincident, collinear, coplanar) simplices fall
back to their faces and no NaN can appear.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import sqrt

import numpy as np

Vec = tuple[float, float, float]


@dataclass(frozen=True, eq=False)  # array fields: identity equality
class GJKResult:
    """Distance between conv(points_a) and conv(points_b).

    distance: |point_a - point_b| >= 0 (0 when the hulls intersect, up to rounding).
    lower_bound: certified lower bound on the true distance, 0 <= lower_bound <= distance.
    point_a, point_b: closest points, shape (d,), in the hulls of points_a / points_b.
    weights_a, weights_b: convex weights (m,), (n,): point_a = weights_a @ points_a.
    iterations: GJK iterations used.
    """

    distance: float
    lower_bound: float
    point_a: np.ndarray
    point_b: np.ndarray
    weights_a: np.ndarray
    weights_b: np.ndarray
    iterations: int

    @property
    def intersecting(self) -> bool:
        """True when the hulls touch or overlap (certified distance is zero)."""
        return self.distance == 0.0


def _sub(p: Vec, q: Vec) -> Vec:
    return (p[0] - q[0], p[1] - q[1], p[2] - q[2])


def _dot(p: Vec, q: Vec) -> float:
    return p[0] * q[0] + p[1] * q[1] + p[2] * q[2]


def _cross(p: Vec, q: Vec) -> Vec:
    return (p[1] * q[2] - p[2] * q[1], p[2] * q[0] - p[0] * q[2], p[0] * q[1] - p[1] * q[0])


def _combo(points: list[Vec], lam: list[float]) -> Vec:
    x = y = z = 0.0
    for p, w in zip(points, lam, strict=True):
        x += w * p[0]
        y += w * p[1]
        z += w * p[2]
    return (x, y, z)


def _ratio(num: float, den: float) -> float:
    """num / den clamped to [0, 1]; 0 for a non-positive denominator."""
    if den <= 0.0:
        return 0.0
    return min(max(num / den, 0.0), 1.0)


def _closest_segment(a: Vec, b: Vec) -> list[float]:
    """Barycentric weights of the point of segment ab closest to the origin."""
    ab = _sub(b, a)
    t = _ratio(-_dot(a, ab), _dot(ab, ab))
    return [1.0 - t, t]


def _closest_triangle(a: Vec, b: Vec, c: Vec) -> list[float]:
    """Barycentric weights of the point of triangle abc closest to the origin."""
    ab, ac = _sub(b, a), _sub(c, a)
    d1, d2 = -_dot(ab, a), -_dot(ac, a)
    if d1 <= 0.0 and d2 <= 0.0:
        return [1.0, 0.0, 0.0]
    d3, d4 = -_dot(ab, b), -_dot(ac, b)
    if d3 >= 0.0 and d4 <= d3:
        return [0.0, 1.0, 0.0]
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = _ratio(d1, d1 - d3)
        return [1.0 - v, v, 0.0]
    d5, d6 = -_dot(ab, c), -_dot(ac, c)
    if d6 >= 0.0 and d5 <= d6:
        return [0.0, 0.0, 1.0]
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = _ratio(d2, d2 - d6)
        return [1.0 - w, 0.0, w]
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and d4 - d3 >= 0.0 and d5 - d6 >= 0.0:
        w = _ratio(d4 - d3, (d4 - d3) + (d5 - d6))
        return [0.0, 1.0 - w, w]
    if va > 0.0 and vb > 0.0 and vc > 0.0:
        denom = va + vb + vc
        return [va / denom, vb / denom, vc / denom]
    # Degenerate (collinear or coincident) triangle: the closest point is on an edge.
    return _best_of_faces([a, b, c], [(0, 1), (0, 2), (1, 2)])


def _closest_tetrahedron(pts: list[Vec]) -> list[float]:
    """Barycentric weights of the point of a tetrahedron closest to the origin."""
    a, b, c, d = pts
    ab, ac, ad = _sub(b, a), _sub(c, a), _sub(d, a)
    n = _cross(ac, ad)
    det = _dot(ab, n)
    scale = sqrt(_dot(ab, ab) * _dot(ac, ac) * _dot(ad, ad))
    if abs(det) > 1e-12 * scale:
        # Solve [ab ac ad] mu = -a by Cramer's rule; the origin is inside iff all weights >= 0.
        m = (-a[0], -a[1], -a[2])
        mu1 = _dot(m, n) / det
        mu2 = _dot(ab, _cross(m, ad)) / det
        mu3 = _dot(ab, _cross(ac, m)) / det
        lam = [1.0 - mu1 - mu2 - mu3, mu1, mu2, mu3]
        if min(lam) >= 0.0:
            return lam
    return _best_of_faces(pts, [(0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)])


def _best_of_faces(pts: list[Vec], faces: list[tuple[int, ...]]) -> list[float]:
    """Weights of the closest point over the given faces (segments or triangles)."""
    best_lam: list[float] = []
    best_sq = float("inf")
    for face in faces:
        sub = [pts[i] for i in face]
        local = _closest_segment(*sub) if len(face) == 2 else _closest_triangle(*sub)
        p = _combo(sub, local)
        sq = _dot(p, p)
        if sq < best_sq:
            best_sq = sq
            best_lam = [0.0] * len(pts)
            for i, w in zip(face, local, strict=True):
                best_lam[i] = w
    return best_lam


def _closest_simplex(pts: list[Vec]) -> list[float]:
    """Barycentric weights of the point of conv(pts) (1 to 4 points) closest to the origin."""
    k = len(pts)
    if k == 1:
        return [1.0]
    if k == 2:
        return _closest_segment(*pts)
    if k == 3:
        return _closest_triangle(*pts)
    return _closest_tetrahedron(pts)


def _as_points(points, name: str) -> np.ndarray:
    arr = np.asarray(points, dtype=float)
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] not in (2, 3):
        raise ValueError(f"{name} must have shape (m, 2) or (m, 3), got {np.shape(points)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (found NaN or inf)")
    return arr


def gjk_distance(points_a, points_b, *, tol: float = 1e-12, max_iter: int = 200) -> GJKResult:
    """Distance between conv(points_a) (m, d) and conv(points_b) (n, d), d in {2, 3}.

    Gilbert-Johnson-Keerthi on the Minkowski difference A - B with the support map
    s(v) = a_argmin(a.v) - b_argmax(b.v). Stops when |v| - lower_bound <= tol * scale
    (scale = largest coordinate magnitude, at least 1), when the support point is already
    in the simplex, or when |v| stops decreasing; always returns finite values.
    """
    A = _as_points(points_a, "points_a")
    B = _as_points(points_b, "points_b")
    if A.shape[1] != B.shape[1]:
        raise ValueError(
            f"points_a and points_b must have the same dimension, got {A.shape[1]} and {B.shape[1]}"
        )
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be a positive number, got {tol!r}")
    d = A.shape[1]
    if d == 2:
        A3 = np.column_stack([A, np.zeros(len(A))])
        B3 = np.column_stack([B, np.zeros(len(B))])
    else:
        A3, B3 = A, B
    scale = max(1.0, float(np.abs(A).max()), float(np.abs(B).max()))
    abs_tol = tol * scale

    def point(ia: int, ib: int) -> Vec:
        pa, pb = A3[ia], B3[ib]
        return (float(pa[0] - pb[0]), float(pa[1] - pb[1]), float(pa[2] - pb[2]))

    simplex = [(0, 0)]
    pts = [point(0, 0)]
    lam = [1.0]
    v = pts[0]
    lower = 0.0
    iterations = 0
    while iterations < max_iter:
        vv = _dot(v, v)
        if vv <= abs_tol * abs_tol:
            break
        iterations += 1
        v_arr = np.array(v)
        ia = int(np.argmin(A3 @ v_arr))
        ib = int(np.argmax(B3 @ v_arr))
        w = point(ia, ib)
        norm_v = sqrt(vv)
        lower = max(lower, _dot(v, w) / norm_v)
        if norm_v - lower <= abs_tol or (ia, ib) in simplex:
            break
        cand_pts = [*pts, w]
        cand_lam = _closest_simplex(cand_pts)
        v_new = _combo(cand_pts, cand_lam)
        if _dot(v_new, v_new) >= vv:
            break  # no strict progress: the current point is optimal to rounding
        keep = [i for i, x in enumerate(cand_lam) if x > 0.0]
        cand_simplex = [*simplex, (ia, ib)]
        simplex = [cand_simplex[i] for i in keep]
        pts = [cand_pts[i] for i in keep]
        total = sum(cand_lam[i] for i in keep)
        lam = [cand_lam[i] / total for i in keep]
        v = _combo(pts, lam)
        if len(pts) == 4:
            break  # positive weights on a tetrahedron: the origin is inside, hulls overlap

    weights_a = np.zeros(len(A))
    weights_b = np.zeros(len(B))
    for (ia, ib), x in zip(simplex, lam, strict=True):
        weights_a[ia] += x
        weights_b[ib] += x
    point_a = weights_a @ A
    point_b = weights_b @ B
    distance = float(np.linalg.norm(point_a - point_b))
    if distance <= abs_tol:
        distance, lower = 0.0, 0.0
    else:
        sep = point_a - point_b
        lower = max(lower, float((A @ sep).min() - (B @ sep).max()) / distance)
    return GJKResult(
        distance=distance,
        lower_bound=min(max(lower, 0.0), distance),
        point_a=point_a,
        point_b=point_b,
        weights_a=weights_a,
        weights_b=weights_b,
        iterations=iterations,
    )
