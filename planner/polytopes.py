"""Whole-curve clearance from convex polytope obstacles by separating hyperplanes.

A curve piece (P3: the coefficients of y on [p/K, (p+1)/K]) keeps at least D from a
polytope conv(V) if some hyperplane {x : n.x = c}, ||n|| <= 1, has every control point of
the piece on one side and every vertex on the other, D apart along n: by the convex hull
property (P2) n.(y(tau) - v) >= D for all tau in the piece and all v in conv(V), hence
||y(tau) - v|| >= D. One hyperplane (n, c) per (vehicle, polytope, piece) is a decision
variable, as for spatial separation (`constraints.hyperplane_core`); the constraints are
smooth in (control points, n, c), so IPOPT sees exact derivatives and satisfaction at the
coefficients holds for every t. Variables are in the planner's scaled frame
((x - c0) / L, `planner.flat.FlatProblem`).
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np

from planner import blocknlp
from planner import constraints as cons
from planner.gjk import gjk_distance
from planner.mission import Mission

#: One hyperplane item: (vehicle index k, polytope index j, piece p of `obstacle_pieces`).
Item = tuple[int, int, int]


def items(mission: Mission) -> list[Item]:
    """Every (vehicle, polytope, piece) that gets a separating hyperplane."""
    K = mission.solver.obstacle_pieces
    return [(k, j, p) for k in range(len(mission.vehicles))
            for j in range(len(mission.polytopes)) for p in range(K)]


def check_endpoints(mission: Mission) -> None:
    """ValueError naming the vehicle field when a start or goal lies within
    `obstacle_clearance` of a polytope (no plan can then keep the clearance)."""
    for k, v in enumerate(mission.vehicles):
        for key in ("start", "goal"):
            p = np.asarray(getattr(v, key), dtype=float)[None, :]
            for j, poly in enumerate(mission.polytopes):
                gap = gjk_distance(p, poly.vertex_array().T).distance - mission.obstacle_clearance
                if gap < 0.0:
                    raise ValueError(f"mission: vehicles[{k}].{key}: within the clearance of "
                                     f"polytope obstacle {j} (short by {-gap:.3g} m)")


def _block_fn(problem, sig, n_vertices: int) -> ca.Function:
    """Block (u = [z_k; n; c; T], consts = [vehicle constants; S_p; V]) -> (g, 0):
    `constraints.hyperplane_core` between piece p of vehicle k and the vertices V (d, m)."""
    m = problem.mission
    d, N = m.dim, m.order
    nz = int(np.prod(problem.free_shape(sig)))
    nv = problem.constants(0).shape[0]
    u = ca.SX.sym("u", nz + d + 2)
    c = ca.SX.sym("c", nv + (N + 1) ** 2 + d * n_vertices)
    P, _ = problem.control_points(sig, u[:nz], u[-1], c[:nv])
    S = ca.reshape(c[nv:nv + (N + 1) ** 2], N + 1, N + 1)
    V = ca.reshape(c[nv + (N + 1) ** 2:], d, n_vertices)
    h = u[nz:nz + d + 1]
    g = cons.hyperplane_core(P @ S, V, h[:d], h[d], m.obstacle_clearance / problem.L)
    return ca.Function("polytope_block", [u, c], [g, 0])


def _scaled_vertices(problem, j: int) -> np.ndarray:
    return (problem.mission.polytopes[j].vertex_array() - problem.c0[:, None]) / problem.L


def blocks(problem, sigs: Sequence, z_idx: Sequence[np.ndarray], consts: Sequence[np.ndarray],
           h_off: int, t_idx: int) -> list[blocknlp.Block]:
    """The NLP blocks of every `items` hyperplane; item i's (n, c) sits at
    x[h_off + i (d+1) : h_off + (i+1) (d+1)]. problem: a `planner.flat.FlatProblem`;
    sigs / z_idx / consts: per-vehicle boundary signature, free-variable positions in x and
    constants."""
    m = problem.mission
    d = m.dim
    S = cons.piece_matrices(m.order, m.solver.obstacle_pieces)
    groups: dict = {}
    for i, (k, j, p) in enumerate(items(m)):
        V = _scaled_vertices(problem, j)
        groups.setdefault((sigs[k], V.shape[1]), []).append(
            (np.concatenate([z_idx[k], h_off + i * (d + 1) + np.arange(d + 1), [t_idx]]),
             np.concatenate([consts[k], S[p].ravel(order="F"), V.ravel(order="F")])))
    return [blocknlp.Block(_block_fn(problem, sig, nverts),
                           np.stack([r[0] for r in rows]).astype(int),
                           np.stack([r[1] for r in rows]))
            for (sig, nverts), rows in groups.items()]


def hyperplane_guess(problem, guess: Sequence[np.ndarray]) -> np.ndarray:
    """Initial (n, c) of every item, flattened: the unit vector from the polytope's vertex
    centroid to the piece's control-point centroid (of the guess curves, (d, N+1) ENU m)
    and the offset of their midpoint."""
    m = problem.mission
    S = cons.piece_matrices(m.order, m.solver.obstacle_pieces)
    out = []
    for k, j, p in items(m):
        piece = ((np.asarray(guess[k], dtype=float) - problem.c0[:, None]) / problem.L) @ S[p]
        out.append(cons.centroid_plane(piece.mean(axis=1),
                                       _scaled_vertices(problem, j).mean(axis=1)))
    return np.concatenate(out) if out else np.zeros(0)
