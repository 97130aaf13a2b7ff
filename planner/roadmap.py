"""Shortest paths around obstacles, one per homotopy class (a roadmap for initial guesses).

The planners' NLPs are non-convex in the obstacle constraints: a start on one side of an
obstacle converges to the best path on that side. This module finds, for one vehicle in
the horizontal plane, the shortest obstacle-free polylines from start to goal in the
several *homotopy classes* (which side of each obstacle the path passes):

* each obstacle's clearance region is replaced by a convex polygon containing it: a
  circle (sphere) of radius r + clearance by the regular `SIDES`-gon circumscribing it,
  a polytope by the hull of its projected vertices grown by the circumscribed polygon of
  the clearance (Minkowski sum); both grown by `MARGIN` more, room for the smooth curve
  that will be fitted through the path;
* the visibility graph of the polygons' vertices (an edge joins two points when the
  segment between them enters no polygon's interior; Cyrus-Beck clipping against the
  polygons' half-planes) holds the shortest path of every class (Lozano-Perez and Wesley
  1979);
* a class is told by its h-signature (Bhattacharya, Likhachev and Kumar 2012): one ray
  per obstacle, cast from its centre to the left of the start-goal direction, and the
  parity of the path's crossings of each ray. A* over (vertex, signature) states finds
  the shortest path of each class, best first.

Everything is planar (x, y) ENU metres; 3-D callers project (the altitude of the guess
follows the straight line). Pure numpy, no I/O.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: Sides of the polygon that stands in for a circular clearance region.
SIDES = 8
#: Extra relative growth of every clearance polygon (room for the fitted curve).
MARGIN = 0.05
#: Obstacles farther than this fraction of the start-goal length from the straight
#: segment (or beyond its ends) still block sight lines but give no signature bit: going
#: round them is never among the short classes.
CORRIDOR = 0.5
#: A* expansions at most per query (a guard; the bench missions need a few hundred).
MAX_EXPANSIONS = 200_000


@dataclass(frozen=True)
class Region:
    """A convex clearance polygon: vertices (m, 2) counter-clockwise, half-planes
    normals (m, 2) / offsets (m,) with n.x <= h inside, and the point its ray starts from."""

    vertices: np.ndarray
    normals: np.ndarray
    offsets: np.ndarray
    center: np.ndarray


@dataclass(frozen=True)
class RoadmapPath:
    """One homotopy class's shortest path: points (m, 2) from start to goal, its length
    (m), and its signature (bit j: the path passes relevant obstacle j on its left)."""

    points: np.ndarray
    length: float
    signature: int


def _unit_polygon(sides: int) -> np.ndarray:
    """(sides, 2) vertices of the regular polygon whose inscribed circle is the unit one."""
    ang = 2.0 * math.pi * (np.arange(sides) + 0.5) / sides
    return np.column_stack([np.cos(ang), np.sin(ang)]) / math.cos(math.pi / sides)


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Vertices (m, 2) of the convex hull of points (k, 2), counter-clockwise, without
    collinear points (Andrew's monotone chain; scipy.spatial's Qhull gives the same set,
    tests/test_planner_guess.py, but takes longer to import than a plan takes to solve).
    ValueError when the points span no area."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    pts = pts[np.lexsort((pts[:, 1], pts[:, 0]))]  # sorted by x, then y
    # distinct rows (np.unique(axis=0) does the same but imports numpy.ma on every plan)
    pts = pts[np.concatenate(([True], np.any(pts[1:] != pts[:-1], axis=1)))]

    def chain(seq: np.ndarray) -> list[np.ndarray]:
        out: list[np.ndarray] = []
        for p in seq:
            while len(out) >= 2 and _cross(out[-2], out[-1], p) <= 0.0:
                out.pop()
            out.append(p)
        return out

    lower, upper = chain(pts), chain(pts[::-1])
    hull = np.array(lower[:-1] + upper[:-1])
    if len(hull) < 3:
        raise ValueError(f"convex hull: the {len(pts)} distinct points span no area")
    return hull


def _cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """z of (a - o) x (b - o): > 0 when o, a, b turn counter-clockwise."""
    return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))


def region(points: np.ndarray, grow: float) -> Region:
    """The clearance polygon of the convex hull of `points` (k, 2) grown by `grow` (m)
    (Minkowski sum with the circumscribed `SIDES`-gon of radius grow), times 1 + `MARGIN`
    about its centroid. A single point and grow > 0 give a circle's polygon."""
    pts = np.atleast_2d(np.asarray(points, dtype=float))
    if grow > 0.0:
        pts = (pts[:, None, :] + grow * _unit_polygon(SIDES)[None]).reshape(-1, 2)
    verts = convex_hull(pts)
    center = verts.mean(axis=0)
    verts = center + (1.0 + MARGIN) * (verts - center)
    edge = np.roll(verts, -1, axis=0) - verts
    normals = np.column_stack([edge[:, 1], -edge[:, 0]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return Region(verts, normals, np.einsum("ij,ij->i", normals, verts), center)


def _blocked(p: np.ndarray, q: np.ndarray, regions: Sequence[Region],
             exempt: np.ndarray, eps: float) -> np.ndarray:
    """(E,) True where segment p[e] -> q[e] ((E, 2) each) enters the interior of a region
    (Cyrus-Beck: the parameter interval inside every half-plane is non-empty), regions
    with exempt[e, j] ignored."""
    out = np.zeros(len(p), dtype=bool)
    w = q - p
    for j, reg in enumerate(regions):
        a = w @ reg.normals.T  # (E, m): rate of n.x along the segment
        b = reg.offsets[None, :] - p @ reg.normals.T - eps  # slack at the start
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = b / a
        lo = np.max(np.where(a < 0.0, ratio, 0.0), axis=1, initial=0.0)
        hi = np.min(np.where(a > 0.0, ratio, 1.0), axis=1, initial=1.0)
        parallel_out = np.any((a == 0.0) & (b <= 0.0), axis=1)
        out |= (lo < hi) & ~parallel_out & ~exempt[:, j]
    return out


def _crossings(p: np.ndarray, q: np.ndarray, origins: np.ndarray,
               direction: np.ndarray) -> np.ndarray:
    """(E,) signature bits of segments p -> q ((E, 2)): bit j set where the segment
    crosses the ray origins[j] + lam direction, lam >= 0, at a parameter t in [0, 1)."""
    w = q - p
    out = np.zeros(len(p), dtype=np.int64)
    det = w[:, 0] * (-direction[1]) + w[:, 1] * direction[0]  # det [w, -direction]
    for j, c in enumerate(origins):
        r = c - p
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (r[:, 0] * (-direction[1]) + r[:, 1] * direction[0]) / det
            lam = (w[:, 0] * r[:, 1] - w[:, 1] * r[:, 0]) / det
        hit = (det != 0.0) & (t >= 0.0) & (t < 1.0) & (lam >= 0.0)
        out |= hit.astype(np.int64) << j
    return out


def _inside(points: np.ndarray, regions: Sequence[Region], eps: float) -> np.ndarray:
    """(k, R) True where point k lies strictly inside region j."""
    return np.stack([np.all(points @ r.normals.T < r.offsets[None, :] - eps, axis=1)
                     for r in regions], axis=1) if regions else np.zeros((len(points), 0), bool)


def homotopy_paths(start, goal, regions: Sequence[Region], count: int) -> list[RoadmapPath]:
    """Up to `count` shortest start-goal paths (planar, m) of distinct homotopy classes
    around `regions`, shortest first. A start or goal inside a region ignores that region
    on its own edges (the clearance polygon is larger than the clearance itself)."""
    s, g = np.asarray(start, dtype=float)[:2], np.asarray(goal, dtype=float)[:2]
    delta = g - s
    length = float(np.hypot(*delta))
    if length == 0.0 or not regions:
        return [RoadmapPath(np.stack([s, g]), length, 0)]
    u = delta / length
    left = np.array([-u[1], u[0]])
    scale = max(length, max(float(np.abs(r.vertices - s).max()) for r in regions))
    eps = 1e-9 * scale
    # signature bits: obstacles near the segment, within its span
    relevant = []
    for reg in regions:
        along = (reg.vertices - s) @ u
        side = (reg.vertices - s) @ left
        near = along.max() >= 0.0 and along.min() <= length
        gap = float(np.abs(side).min()) if side.min() * side.max() > 0.0 else 0.0
        if near and gap <= CORRIDOR * length:
            relevant.append(reg.center)
    origins = np.array(relevant).reshape(-1, 2)
    verts = np.concatenate([r.vertices for r in regions])
    nodes = np.concatenate([[s, g], verts])
    inside = _inside(nodes, regions, eps)
    keep = np.logical_not(np.any(inside, axis=1))
    keep[:2] = True
    idx = np.flatnonzero(keep)
    nodes, inside = nodes[idx], inside[idx]
    i, j = np.triu_indices(len(nodes), 1)
    free = ~_blocked(nodes[i], nodes[j], regions, inside[i] | inside[j], eps)
    i, j = i[free], j[free]
    lengths = np.linalg.norm(nodes[j] - nodes[i], axis=1)
    bits = _crossings(nodes[i], nodes[j], origins, left)
    back = _crossings(nodes[j], nodes[i], origins, left)
    adjacency: list[list[tuple[int, float, int]]] = [[] for _ in range(len(nodes))]
    for a, b, w, m_ab, m_ba in zip(i.tolist(), j.tolist(), lengths.tolist(), bits.tolist(),
                                   back.tolist(), strict=True):
        adjacency[a].append((b, w, m_ab))
        adjacency[b].append((a, w, m_ba))
    h = np.linalg.norm(nodes - g, axis=1).tolist()
    best: dict[tuple[int, int], float] = {(0, 0): 0.0}
    parent: dict[tuple[int, int], tuple[int, int] | None] = {(0, 0): None}
    heap = [(h[0], 0.0, 0, 0)]
    found: list[RoadmapPath] = []
    expansions = 0
    while heap and len(found) < count and expansions < MAX_EXPANSIONS:
        _, cost, node, sig = heapq.heappop(heap)
        if cost > best.get((node, sig), math.inf):
            continue
        expansions += 1
        if node == 1:
            chain: list[int] = []
            state: tuple[int, int] | None = (node, sig)
            while state is not None:
                chain.append(state[0])
                state = parent[state]
            found.append(RoadmapPath(nodes[chain[::-1]], cost, sig))
            continue
        for nxt, w, m in adjacency[node]:
            key = (nxt, sig ^ m)
            c = cost + w
            if c < best.get(key, math.inf) - eps:
                best[key] = c
                parent[key] = (node, sig)
                heapq.heappush(heap, (c + h[nxt], c, nxt, sig ^ m))
    return found



def _point_segment(x: np.ndarray, p: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Distances from points x to segments p -> p + r (broadcast, last axis 2)."""
    t = np.clip(np.sum((x - p) * r, -1) / np.maximum(np.sum(r * r, -1), 1e-300), 0.0, 1.0)
    return np.linalg.norm(x - (p + t[..., None] * r), axis=-1)


def polyline_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Minimum distance (m) between the planar polylines a (m, 2) and b (k, 2): 0 where
    two segments cross, else the least end point to segment distance."""
    p, r = a[:-1, None], a[1:, None] - a[:-1, None]  # (m-1, 1, 2)
    q, s = b[None, :-1], b[None, 1:] - b[None, :-1]  # (1, k-1, 2)

    def cross(u, v):
        return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]

    hit = ((cross(r, q - p) * cross(r, q + s - p) < 0.0)
           & (cross(s, p - q) * cross(s, p + r - q) < 0.0))
    if hit.any():
        return 0.0
    return float(min(_point_segment(q, p, r).min(), _point_segment(q + s, p, r).min(),
                     _point_segment(p, q, s).min(), _point_segment(p + r, q, s).min()))
