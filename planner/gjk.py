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

The loop is the compiled kernel `planner._search_kernels.gjk`; its simplex sub-algorithm
finds the closest point to the origin on a segment, triangle (Ericson, "Real-Time
Collision Detection", 5.1.5) or tetrahedron, with every division guarded, so degenerate
(coincident, collinear, coplanar) simplices fall back to their faces and no NaN can
appear. This module validates input and builds the result record.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner import kernels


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


def as_3d(points: np.ndarray) -> np.ndarray:
    """Points (m, 2) embedded in the plane z = 0, or (m, 3) as a C-contiguous copy."""
    out = np.zeros((points.shape[0], 3))
    out[:, : points.shape[1]] = points
    return out


def _as_points(points, name: str) -> np.ndarray:
    arr = np.asarray(points, dtype=float)
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] not in (2, 3):
        raise ValueError(f"{name} must have shape (m, 2) or (m, 3), got {np.shape(points)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (found NaN or inf)")
    return arr


def gjk_distance(points_a, points_b, *, tol: float = kernels.GJK_REL_TOL,
                 max_iter: int = kernels.GJK_MAX_ITER) -> GJKResult:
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
    scale = max(1.0, float(np.abs(A).max()), float(np.abs(B).max()))
    weights_a, weights_b, distance, lower, iterations = kernels.gjk(
        as_3d(A), as_3d(B), tol * scale, int(max_iter))
    return GJKResult(
        distance=distance,
        lower_bound=lower,
        point_a=weights_a @ A,
        point_b=weights_b @ B,
        weights_a=weights_a,
        weights_b=weights_b,
        iterations=iterations,
    )
