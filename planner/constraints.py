"""Whole-curve constraints as CasADi expressions of Bernstein coefficients (thesis ch. 3).

Every builder returns a column of expressions `g` with the convention g >= 0. Each entry is
a Bernstein coefficient of a polynomial h(t) (after an optional degree elevation, P4, and a
fixed subdivision into K pieces, P3), so by the convex-hull property (P2) g >= 0 implies
h(t) >= 0 for *every* t, not only at nodes. Products of polynomials use the product
property (P5), derivatives the differentiation matrix (P6).

Curves are on the unit interval tau in [0, 1]; a time scale T (the duration, possibly a
decision variable) enters as powers of T on the bound side, so nothing is divided by T.
Inputs are CasADi SX/MX (or numpy) arrays of control points with shape (d, N+1).
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import casadi as ca
import numpy as np
import scipy.sparse as sp

from planner.bernstein_ops import derivative_matrix, elevation_matrix, product_matrix, split


def sparse_dm(matrix: np.ndarray) -> ca.DM:
    """A constant matrix as a sparse CasADi DM (zeros are structural, so SX products skip them)."""
    m = np.where(np.abs(matrix) < 1e-15, 0.0, matrix)
    return ca.DM(sp.csc_matrix(m))


@lru_cache(maxsize=512)
def _refine_np(M: int, pieces: int, elevation: int, interior: bool) -> np.ndarray:
    E = elevation_matrix(M, elevation)
    Me = M + elevation
    blocks = []
    for k in range(pieces):
        left = _segment_np(Me, k / pieces, (k + 1) / pieces)
        blocks.append(left if k == pieces - 1 else left[:, :-1])  # shared end points once
    R = E @ np.hstack(blocks)
    return R[:, 1:-1] if interior else R


@lru_cache(maxsize=512)
def refine_matrix(M: int, pieces: int = 1, elevation: int = 0, interior: bool = False) -> ca.DM:
    """(M+1, m) matrix: `c @ R` are the coefficients of a degree-M polynomial after degree
    elevation by `elevation` (P4) and subdivision into `pieces` equal pieces (P3), with
    the coefficients shared by adjacent pieces listed once. `interior=True` drops the two
    end coefficients (the values at tau = 0 and 1), for polynomials whose end values are
    fixed by boundary conditions and checked separately."""
    return sparse_dm(_refine_np(M, pieces, elevation, interior))


@lru_cache(maxsize=256)
def unit_derivative(N: int, r: int = 1) -> ca.DM:
    """(N+1, N+1-r) sparse DM of the r-th derivative w.r.t. tau on [0, 1] (P6)."""
    return sparse_dm(derivative_matrix(N, 1.0, r))


@lru_cache(maxsize=256)
def _product(N: int, M: int) -> ca.DM:
    return sparse_dm(product_matrix(N, M))


@lru_cache(maxsize=256)
def _elevate(N: int, r: int) -> ca.DM:
    return sparse_dm(elevation_matrix(N, r))


def product_row(a, b):
    """(1, N+M+1) coefficients of the product of scalar polynomials a (1, N+1), b (1, M+1) (P5)."""
    N, M = a.shape[1] - 1, b.shape[1] - 1
    return ca.vec(b.T @ a).T @ _product(N, M)


def squared_norm(Q):
    """(1, 2M+1) coefficients of ||q(tau)||^2 for control points Q (d, M+1) (P5)."""
    M = Q.shape[1] - 1
    return ca.vec(Q.T @ Q).T @ _product(M, M)


def _column(row):
    return ca.vec(row)


def upper_norm(Q, bound_sq, pieces: int, elevation: int):
    """Coefficients of bound_sq - ||q||^2 (>= 0 means ||q(tau)|| <= sqrt(bound_sq) for all tau).

    Used for speed (Q = P D1, bound_sq = v_max^2 T^2) and acceleration
    (Q = P D2, bound_sq = a_max^2 T^4) bounds, eq. 2.3 / 3.16.
    """
    h = squared_norm(Q)
    M = h.shape[1] - 1
    return _column(bound_sq - h @ refine_matrix(M, pieces, elevation))


def lower_norm(Q, bound_sq, pieces: int, elevation: int):
    """Coefficients of ||q||^2 - bound_sq (>= 0 means ||q(tau)|| >= sqrt(bound_sq)): v_min."""
    h = squared_norm(Q)
    M = h.shape[1] - 1
    return _column(h @ refine_matrix(M, pieces, elevation) - bound_sq)


def obstacle_clearance(P, center: np.ndarray, clearance: float, pieces: int, elevation: int,
                       interior: bool = True):
    """Coefficients of ||y - c||^2 - R^2 for a sphere/circle of radius R = r + E around c
    (thesis ch. 3 obstacle avoidance); P (d, N+1), center (d,)."""
    rel = P - ca.DM(np.asarray(center, dtype=float).reshape(-1, 1)) @ ca.DM.ones(1, P.shape[1])
    h = squared_norm(rel)
    M = h.shape[1] - 1
    return _column(h @ refine_matrix(M, pieces, elevation, interior) - clearance**2)


def temporal_separation(Pa, Pb, distance: float, pieces: int, elevation: int,
                        interior: bool = True):
    """Coefficients of ||y_a(t) - y_b(t)||^2 - E^2 (eq. 2.4) for curves on the same interval."""
    h = squared_norm(Pa - Pb)
    M = h.shape[1] - 1
    return _column(h @ refine_matrix(M, pieces, elevation, interior) - distance**2)


@lru_cache(maxsize=256)
def _piece_matrices(M: int, pieces: int) -> tuple[ca.DM, ...]:
    return tuple(sparse_dm(_segment_np(M, k / pieces, (k + 1) / pieces)) for k in range(pieces))


def _segment_np(M: int, a: float, b: float) -> np.ndarray:
    """(M+1, M+1) matrix: `c @ S` are the coefficients of the piece on [a, b] (P3)."""
    _, right = split(np.eye(M + 1), a)
    left, _ = split(right, (b - a) / (1.0 - a))
    return left


def spatial_separation(Pa, Pb, distance: float, pieces: int,
                       blocks: Sequence[tuple[int, int]]):
    """Coefficients of the tensor-product polynomial g(s, u) = ||y_a(s) - y_b(u)||^2 - E^2
    of bidegree (2N, 2N) (eq. 2.5) on the sub-squares `blocks` of a `pieces` x `pieces`
    subdivision of [0, 1]^2 (P3 in each parameter): g >= 0 at every coefficient of a block
    implies separation E for all (t_a, t_b) in it. g = ||y_a(s)||^2 + ||y_b(u)||^2
    - 2 y_a(s).y_b(u); the cross term has bidegree (N, N) with coefficients Pa^T Pb and is
    elevated to (2N, 2N) (P4). Pa, Pb: (d, N+1)."""
    N = Pa.shape[1] - 1
    if Pb.shape[1] - 1 != N:
        raise ValueError("spatial_separation: Pa and Pb must have the same degree")
    E = _elevate(N, N)
    A = squared_norm(Pa)  # (1, 2N+1)
    B = squared_norm(Pb)
    ones = ca.DM.ones(1, 2 * N + 1)
    G = A.T @ ones + ones.T @ B - 2.0 * (E.T @ (Pa.T @ Pb) @ E) - distance**2
    S = _piece_matrices(2 * N, pieces)
    return ca.vertcat(*(ca.vec(S[p].T @ G @ S[q]) for p, q in blocks))


def turn_rate(P, omega_T, pieces: int, elevation: int):
    """Coefficients of omega_max T s -+ c, with c = x'y'' - x''y' and s = x'^2 + y'^2
    (tau-derivatives): both >= 0 imply |omega(t)| = |c| / (T s) <= omega_max (eq. 3.18) for
    all t when s > 0. P (2, N+1); omega_T = omega_max * T."""
    N = P.shape[1] - 1
    d1 = P @ unit_derivative(N, 1)
    d2 = P @ unit_derivative(N, 2)
    c = product_row(d1[0, :], d2[1, :]) - product_row(d2[0, :], d1[1, :])  # degree 2N-3
    c = c @ _elevate(2 * N - 3, 1)
    s = squared_norm(d1)  # degree 2N-2
    R = refine_matrix(2 * N - 2, pieces, elevation)
    return ca.vertcat(_column((omega_T * s - c) @ R), _column((omega_T * s + c) @ R))
