"""Array kernels for Bernstein polynomials (thesis Appendix A.2, Properties 1-8).

Coefficients (control points) of a d-dimensional polynomial of degree N are an array of
shape (d, N+1); time is normalised to tau in [0, 1] unless a duration T is passed. The
linear operations are returned as matrices so that `cpts @ M` works on numpy arrays and on
CasADi SX/MX expressions alike (the planner builds its NLP with them).

Nothing here validates user input: `planner.bernstein.Bernstein` does that.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache
from math import comb

import numpy as np

from planner import kernels


def binom(n: int, k: int) -> int:
    """Binomial coefficient C(n, k); 0 outside 0 <= k <= n."""
    return comb(n, k) if 0 <= k <= n else 0


@lru_cache(maxsize=256)
def _binom_row(n: int) -> np.ndarray:
    row = np.array([comb(n, k) for k in range(n + 1)], dtype=float)
    row.flags.writeable = False
    return row


@lru_cache(maxsize=256)
def _exponents(N: int) -> np.ndarray:
    """Column (N+1, 1) of the exponents 0..N."""
    out = np.arange(N + 1.0)[:, None]
    out.setflags(write=False)
    return out


@lru_cache(maxsize=256)
def _vector_tables(N: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(C(N, j), j, N - j), each (N+1,), for `basis_vector`."""
    e = _exponents(N)[:, 0]
    return _binom_row(N), e, e[::-1]


def basis_rows(N: int, tau: np.ndarray) -> np.ndarray:
    """Basis values as rows, shape (N+1, k), at normalised times tau (k,): for a few
    times by powers, else by running products (np.cumprod down the rows), a handful of
    array operations whatever N and k."""
    k = tau.shape[0]
    if k <= 4:
        e = _exponents(N)
        return _binom_row(N)[:, None] * (tau**e) * ((1.0 - tau) ** e[::-1])
    up = np.empty((N + 1, k))
    down = np.empty((N + 1, k))
    up[0] = 1.0
    down[0] = 1.0
    up[1:] = tau
    down[1:] = 1.0 - tau
    np.cumprod(up, axis=0, out=up)
    np.cumprod(down, axis=0, out=down)
    up *= _binom_row(N)[:, None]
    up *= down[::-1]
    return up


def basis_vector(N: int, tau: float) -> np.ndarray:
    """Basis values B_{j,N}(tau) (N+1,) at one normalised time tau (A.2)."""
    binom, up, down = _vector_tables(N)
    return binom * np.power(tau, up) * np.power(1.0 - tau, down)


def basis_matrix(N: int, tau: np.ndarray) -> np.ndarray:
    """Bernstein basis B_{j,N}(tau) = C(N,j) tau^j (1-tau)^(N-j) (A.2), shape (len(tau), N+1)."""
    return basis_rows(N, np.asarray(tau, dtype=float).ravel()).T


def evaluate(cpts: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Values at normalised times tau (k,), shape (d, k), via the basis matrix."""
    return cpts @ basis_rows(cpts.shape[1] - 1, np.asarray(tau, dtype=float).ravel())


def de_casteljau(cpts: np.ndarray, tau: float) -> np.ndarray:
    """Value at one normalised time tau by de Casteljau's algorithm (Property 3), shape (d,)."""
    c = np.array(cpts, dtype=float)
    for _ in range(c.shape[1] - 1):
        c = (1.0 - tau) * c[:, :-1] + tau * c[:, 1:]
    return c[:, 0]


def split(cpts: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """Control points of the pieces on [0, tau] and [tau, 1] (Property 3), each (d, N+1),
    by de Casteljau's algorithm (the compiled kernel `planner.kernels.split`, loaded on
    first use: evaluating curves, an agent's whole use of this module, loads no kernel)."""
    return kernels.split(np.array(cpts, dtype=float, order="C"), float(tau))


@lru_cache(maxsize=256)
def split_matrices(N: int, tau: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Matrices (L, R), each (N+1, N+1), with `cpts @ L`, `cpts @ R` the two split pieces."""
    left, right = split(np.eye(N + 1), tau)
    left.flags.writeable = False
    right.flags.writeable = False
    return left, right


@lru_cache(maxsize=1024)
def _derivative_matrix_unit(N: int, r: int) -> np.ndarray:
    D = np.eye(N + 1)
    for n in range(N, N - r, -1):
        step = np.zeros((n + 1, n))
        idx = np.arange(n)
        step[idx, idx] = -n
        step[idx + 1, idx] = n
        D = D @ step
    D.flags.writeable = False
    return D


def derivative_matrix(N: int, T: float = 1.0, r: int = 1) -> np.ndarray:
    """(N+1, N+1-r) matrix: `cpts @ D` are the coefficients of the r-th time derivative
    (Property 6) of a degree-N polynomial on an interval of length T (seconds)."""
    return _derivative_matrix_unit(N, r) / float(T) ** r


@lru_cache(maxsize=1024)
def elevation_matrix(N: int, r: int) -> np.ndarray:
    """(N+1, N+r+1) matrix: `cpts @ E` are the coefficients after degree elevation by r
    (Property 4): c'_k = sum_j C(N,j) C(r,k-j) / C(N+r,k) c_j."""
    E = np.zeros((N + 1, N + r + 1))
    for k in range(N + r + 1):
        for j in range(max(0, k - r), min(N, k) + 1):
            E[j, k] = comb(N, j) * comb(r, k - j) / comb(N + r, k)
    E.flags.writeable = False
    return E


def same_degree_derivative_matrix(N: int, T: float = 1.0, r: int = 1) -> np.ndarray:
    """(N+1, N+1) matrix: r-th derivative written as a degree-N polynomial (Remark 16)."""
    return derivative_matrix(N, T, r) @ elevation_matrix(N - r, r)


@lru_cache(maxsize=1024)
def product_matrix(N: int, M: int) -> np.ndarray:
    """((N+1)(M+1), N+M+1) matrix P for the product property (Property 5).

    With a (N+1,) and b (M+1,) coefficient vectors, `np.outer(a, b).ravel() @ P` are the
    N+M+1 coefficients of the product: c_k = sum_{i+j=k} C(N,i) C(M,j) / C(N+M,k) a_i b_j.
    Row index is i*(M+1) + j (row-major ravel of the outer product).
    """
    P = np.zeros(((N + 1) * (M + 1), N + M + 1))
    for i in range(N + 1):
        for j in range(M + 1):
            P[i * (M + 1) + j, i + j] = comb(N, i) * comb(M, j) / comb(N + M, i + j)
    P.flags.writeable = False
    return P


def product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Coefficients of the row-wise product of a (d, N+1) and b (d, M+1) (Property 5).

    Either operand may have one row, broadcast against the other's rows. Result
    (d, N+M+1): the row-wise outer products a_i b_j times `product_matrix(N, M)`.
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    a, b = (a if a.ndim == 2 else a.reshape(1, -1)), (b if b.ndim == 2 else b.reshape(1, -1))
    outer = a[:, :, None] * b[:, None, :]
    return outer.reshape(outer.shape[0], -1) @ product_matrix(a.shape[1] - 1, b.shape[1] - 1)


def integral_weights(N: int, T: float = 1.0) -> np.ndarray:
    """(N+1,) weights w with `cpts @ w` the definite integral over the interval (Property 7)."""
    return np.full(N + 1, float(T) / (N + 1))


def approximation_coefficients(
    f: Callable[[float], np.ndarray], N: int, t0: float, tf: float
) -> np.ndarray:
    """Bernstein approximation of f on [t0, tf] (A.7): c_k = f(t0 + k (tf - t0) / N).

    `f` maps a time in seconds to a value of shape (d,) (or a scalar); result (d, N+1).
    """
    times = t0 + (tf - t0) * np.arange(N + 1) / N if N > 0 else np.array([t0])
    return np.column_stack([np.atleast_1d(np.asarray(f(float(t)), dtype=float)) for t in times])
