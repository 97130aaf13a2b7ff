"""Whole-curve constraints as CasADi expressions of Bernstein coefficients (thesis ch. 3).

Each constraint h(t) >= 0 is written in two parts:

* a *core*: the Bernstein coefficients of h (or of the polynomials h is built from) as a
  polynomial of the control points — products by the product property (P5), derivatives
  by the differentiation matrix (P6). Cores are small SX expressions, mapped over vehicles
  and pairs by the transcription;
* a constant sparse *refinement* matrix: degree elevation (P4) and a fixed subdivision
  into K pieces (P3) of the core's coefficients, which reduces the conservatism.

Coefficients >= 0 after refinement imply h(t) >= 0 for *every* t by the convex-hull
property (P2), not only at nodes. Curves live on tau in [0, 1]; the duration T enters as
powers of T on the bound side, so nothing is divided by T. Control points: (d, N+1)
arrays (CasADi SX/MX or numpy).
"""

from __future__ import annotations

import math
from functools import lru_cache

import casadi as ca
import numpy as np

from planner.bernstein_ops import derivative_matrix, elevation_matrix, product_matrix, split


def sparse_dm(matrix: np.ndarray) -> ca.DM:
    """A constant matrix as a sparse CasADi DM: entries below 1e-15 in magnitude are
    structural zeros. Built by CasADi from triplets in column-major (its nonzero) order;
    scipy.sparse would cost `coopmav plan` more to import than IPOPT takes to solve."""
    m = np.asarray(matrix, dtype=float)
    if m.ndim != 2:
        raise ValueError(f"sparse_dm: expected a 2-D matrix, got shape {m.shape}")
    cols, rows = np.nonzero(~(np.abs(m.T) < 1e-15))  # column-major; NaN stays an entry
    pattern = ca.Sparsity.triplet(m.shape[0], m.shape[1], rows.tolist(), cols.tolist())
    return ca.DM(pattern, m[rows, cols])


def segment_matrix(M: int, a: float, b: float) -> np.ndarray:
    """(M+1, M+1) matrix: `c @ S` are the coefficients of the piece on [a, b] (P3)."""
    _, right = split(np.eye(M + 1), a)
    left, _ = split(right, (b - a) / (1.0 - a))
    return left


def split_matrices(M: int, rho) -> tuple[ca.SX, ca.SX]:
    """(L, R), each (M+1, M+1): `P @ L` and `P @ R` are the control points of the pieces of
    a degree-M curve on [0, rho] and [rho, 1] (de Casteljau subdivision, P3), written out
    as Bernstein polynomials in rho, so rho may be a CasADi expression (a ratio of free
    durations): L[j, i] = B_j^i(rho), R[i+k, i] = B_k^(M-i)(rho)."""
    L, R = ca.SX(M + 1, M + 1), ca.SX(M + 1, M + 1)
    for i in range(M + 1):
        for j in range(i + 1):
            L[j, i] = math.comb(i, j) * rho**j * (1 - rho) ** (i - j)
        for k in range(M - i + 1):
            R[i + k, i] = math.comb(M - i, k) * rho**k * (1 - rho) ** (M - i - k)
    return L, R


@lru_cache(maxsize=256)
def piece_matrices(M: int, pieces: int) -> tuple[np.ndarray, ...]:
    """`pieces` matrices (M+1, M+1): `c @ S[k]` = coefficients on [k/pieces, (k+1)/pieces]."""
    return tuple(segment_matrix(M, k / pieces, (k + 1) / pieces) for k in range(pieces))


@lru_cache(maxsize=512)
def refine_matrix(M: int, pieces: int = 1, elevation: int = 0, interior: bool = False
                  ) -> np.ndarray:
    """(M+1, m) matrix: `c @ R` are the coefficients of a degree-M polynomial after degree
    elevation by `elevation` (P4) and subdivision into `pieces` equal pieces (P3), the
    coefficients shared by adjacent pieces listed once. `interior=True` drops the two end
    coefficients (the values at tau = 0 and 1), for polynomials whose end values are fixed
    by boundary conditions and checked separately. Every column is a convex combination."""
    Me = M + elevation
    blocks = [S if k == pieces - 1 else S[:, :-1]
              for k, S in enumerate(piece_matrices(Me, pieces))]
    R = elevation_matrix(M, elevation) @ np.hstack(blocks)
    R = R[:, 1:-1] if interior else R
    R.flags.writeable = False
    return R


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


def speed_core(P):
    """(1, 2N-1) coefficients of ||y'(tau)||^2; ||v(t)|| = ||y'|| / T (eq. 2.3 speed)."""
    return squared_norm(P @ unit_derivative(P.shape[1] - 1, 1))


def accel_core(P):
    """(1, 2N-3) coefficients of ||y''(tau)||^2; ||a(t)|| = ||y''|| / T^2 (eq. 2.3)."""
    return squared_norm(P @ unit_derivative(P.shape[1] - 1, 2))


def turn_core(P):
    """Rows (s, c), each (1, 2N-1): s = x'^2 + y'^2 and c = x'y'' - x''y' (elevated by 1,
    P4) for a planar curve P (2, N+1). The turn rate is omega = c / (T s) (eq. 3.18), so
    omega_max T s - c >= 0 and omega_max T s + c >= 0 give |omega(t)| <= omega_max."""
    N = P.shape[1] - 1
    d1 = P @ unit_derivative(N, 1)
    d2 = P @ unit_derivative(N, 2)
    c = product_row(d1[0, :], d2[1, :]) - product_row(d2[0, :], d1[1, :])  # degree 2N-3
    return squared_norm(d1), c @ _elevate(2 * N - 3, 1)


def obstacle_core(P, center: np.ndarray, clearance: float):
    """(1, 2N+1) coefficients of ||y - c||^2 - R^2, R = obstacle radius + margin."""
    rel = P - ca.DM(np.asarray(center, dtype=float).reshape(-1, 1)) @ ca.DM.ones(1, P.shape[1])
    return squared_norm(rel) - clearance**2


def temporal_core(Pa, Pb, distance: float):
    """(1, 2N+1) coefficients of ||y_a(t) - y_b(t)||^2 - E^2 (eq. 2.4), same interval."""
    return squared_norm(Pa - Pb) - distance**2


def centroid_plane(centroid_a: np.ndarray, centroid_b: np.ndarray) -> np.ndarray:
    """(d+1,) initial guess (n, c) of a separating hyperplane {x : n.x = c}: the unit vector
    from centroid_b to centroid_a (the first axis if they coincide) through their midpoint."""
    delta = centroid_a - centroid_b
    norm = np.linalg.norm(delta)
    n = delta / norm if norm > 0.0 else np.eye(delta.shape[0])[0]
    return np.r_[n, n @ (centroid_a + centroid_b) / 2.0]


def hyperplane_core(Pa, Pb, normal, offset, distance: float):
    """Column of g >= 0 for a separating hyperplane {x : n.x = c}, ||n|| <= 1, between the
    control-point hulls of two curve pieces Pa, Pb ((d, N+1), pieces by P3):
    n.Pa_i - c - E/2, c - n.Pb_j - E/2 (all i, j) and 1 - ||n||^2. Then
    n.(y_a(s) - y_b(u)) >= E for all (s, u) in the sub-square by the convex hull
    property (P2), hence ||y_a(s) - y_b(u)|| >= E (spatial separation, eq. 2.5)."""
    half = distance / 2.0
    return ca.vertcat(ca.vec(normal.T @ Pa - offset - half),
                      ca.vec(offset - normal.T @ Pb - half), 1.0 - normal.T @ normal)
