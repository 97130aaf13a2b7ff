"""Communication topology, its quality of service (Assumption 1) and simulated links.

Conventions: an adjacency matrix ``A`` (n, n) has A[i, j] = True when vehicle i currently
receives vehicle j (j ∈ N_i); the diagonal is ignored. The Laplacian is L = D − A with D the
in-degrees, so (L ξ)_i = Σ_{j∈N_i}(ξ_i − ξ_j), exactly the consensus term of (6.5). Packet
loss makes links one-way, so A need not be symmetric; the QoS estimate then uses the
Laplacian of the mirror graph W = (A + Aᵀ)/2 (a one-way link counts as half an edge; it is
positive semi-definite, and for undirected graphs it is L itself).

QoS (Assumption 1): (1/(nT)) ∫_{t−T}^{t} Q L(τ) Qᵀ dτ ≥ μ I_{n−1}; ``QosEstimator`` computes
μ̂(t) as the smallest eigenvalue of that window average. ``lambda_cd`` is the guaranteed
convergence rate (6.8) for a given μ, ``lambda_cd_max`` its maximum over a/b (Remark 13).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def _adjacency(adjacency: ArrayLike) -> BoolArray:
    a = np.asarray(adjacency)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"adjacency must be a square (n, n) matrix, got shape {a.shape}")
    a = a.astype(bool)
    np.fill_diagonal(a, False)
    return a


def adjacency_from_neighbours(n: int, neighbours: Sequence[Iterable[int]]) -> BoolArray:
    """(n, n) adjacency with A[i, j] = True for j in neighbours[i] (0-based indices)."""
    if len(neighbours) != n:
        raise ValueError(f"neighbours must list {n} neighbour sets, got {len(neighbours)}")
    a = np.zeros((n, n), dtype=bool)
    for i, nbrs in enumerate(neighbours):
        for j in nbrs:
            if not 0 <= j < n:
                raise ValueError(f"neighbours[{i}] contains {j}, outside 0..{n - 1}")
            a[i, j] = j != i
    return a


def laplacian(adjacency: ArrayLike) -> FloatArray:
    """L = D − A (n, n) of the (possibly directed) graph; rows sum to zero, L1 = 0."""
    a = _adjacency(adjacency).astype(np.float64)
    return np.diag(a.sum(axis=1)) - a


def q_matrix(n: int) -> FloatArray:
    """Q (n−1, n) of Remark 4: Q1 = 0, QQᵀ = I_{n−1}, QᵀQ = I_n − 11ᵀ/n (Helmert rows)."""
    if n < 2:
        raise ValueError(f"n must be >= 2 for Q_n, got {n}")
    return scipy.linalg.helmert(n)


def is_connected(adjacency: ArrayLike) -> bool:
    """True when the undirected version of the graph is connected (λ₂(L_sym) > 0)."""
    a = _adjacency(adjacency)
    a = a | a.T
    n = a.shape[0]
    seen = np.zeros(n, dtype=bool)
    seen[0] = True
    frontier = seen.copy()
    while frontier.any():
        frontier = a[frontier].any(axis=0) & ~seen
        seen |= frontier
    return bool(seen.all())


def _rate_args(a: float, b: float, mu: float, window_s: float, delta_lambda: float) -> None:
    for name, value in (("a", a), ("b", b), ("window_s", window_s)):
        if not (np.isfinite(value) and value > 0.0):
            raise ValueError(f"{name} must be finite and > 0, got {value}")
    if not (np.isfinite(mu) and mu >= 0.0):
        raise ValueError(f"mu must be finite and >= 0, got {mu}")
    if not 0.0 < delta_lambda < 1.0:
        raise ValueError(f"delta_lambda must be in (0, 1), got {delta_lambda}")


def lambda_cd(a: float, b: float, mu: float, window_s: float, n: int, *,
              delta_lambda: float) -> float:
    """Guaranteed rate λ_cd of ‖x_cd(t)‖ ≤ κ₁‖x_cd(0)‖e^{−λ_cd t} + … (6.7), as (6.8) prints it:

        λ_cd = (a/b) n μ δ_λ̄ / (T (1 + (a/b) n T)²),   0 < δ_λ̄ < 1,

    i.e. δ_λ̄ times the rate λ̄_cd of the reduced consensus dynamics φ̇ = −(a/b) Q L Qᵀ φ
    (B.32) that Appendix B.4.1 takes from its reference [162, Lemma 5] under the PE condition
    (2.23) of Assumption 1 (μ dimensionless, T = window_s in s). The expression is not
    dimensionally homogeneous — (a/b) is 1/s, so the value is in 1/s²; read with T in
    seconds it is a rate in 1/s, and its T-dependence is the thesis's (the 1/T factor makes
    short windows count for more than a homogeneous μ/T scaling would).
    """
    _rate_args(a, b, mu, window_s, delta_lambda)
    if n < 2:
        raise ValueError(f"n must be >= 2, got {n}")
    k = a / b
    return float(k * n * mu * delta_lambda / (window_s * (1.0 + k * n * window_s) ** 2))


def lambda_cd_max(mu: float, window_s: float, *, delta_lambda: float) -> float:
    """max over a, b > 0 of λ_cd (6.8): μ δ_λ̄ / (4 T²), reached at a/b = 1/(nT) (Remark 13)."""
    _rate_args(1.0, 1.0, mu, window_s, delta_lambda)
    return float(mu * delta_lambda / (4.0 * window_s**2))


class QosEstimator:
    """Sliding-window estimate μ̂(t) = λ_min((1/(nT)) ∫_{t−T}^{t} Q L(τ) Qᵀ dτ) (Assumption 1).

    L is the mirror-graph Laplacian (module docstring), so μ̂ ≥ 0 for any graph sequence.
    ``update(t, adjacency)`` records the graph that holds from t on (zero-order hold until
    the next update). Before a full window has elapsed the average is taken over the
    history available, so μ̂ is defined from the second update on.
    """

    def __init__(self, n: int, window_s: float = 1.0) -> None:
        if not (np.isfinite(window_s) and window_s > 0.0):
            raise ValueError(f"window_s must be finite and > 0, got {window_s}")
        self.n = n
        self.window_s = float(window_s)
        self._q = q_matrix(n)
        self._segments: deque[tuple[float, float, FloatArray]] = deque()
        self._last: tuple[float, FloatArray] | None = None

    def update(self, t: float, adjacency: ArrayLike) -> None:
        """Record that ``adjacency`` (n, n) holds from time t (s, non-decreasing)."""
        if not np.isfinite(t):
            raise ValueError(f"t must be finite, got {t}")
        a = _adjacency(adjacency).astype(np.float64)
        if a.shape != (self.n, self.n):
            raise ValueError(f"adjacency must be ({self.n}, {self.n}), got {a.shape}")
        w = 0.5 * (a + a.T)
        m = self._q @ (np.diag(w.sum(axis=1)) - w) @ self._q.T
        if self._last is not None:
            t_prev, m_prev = self._last
            if t < t_prev:
                raise ValueError(f"t must not decrease: {t} < {t_prev}")
            if t > t_prev:
                self._segments.append((t_prev, t, m_prev))
        self._last = (float(t), m)
        start = t - self.window_s
        while self._segments and self._segments[0][1] <= start:
            self._segments.popleft()

    def mu_hat(self) -> float:
        """Current μ̂ (dimensionless); NaN until two updates have been recorded."""
        if not self._segments:
            return float("nan")
        t_now = self._segments[-1][1]
        start = t_now - self.window_s
        total = np.zeros((self.n - 1, self.n - 1))
        covered = 0.0
        for t0, t1, m in self._segments:
            dt = t1 - max(t0, start)
            if dt > 0.0:
                total += dt * m
                covered += dt
        # the average is positive semi-definite; clip eigvalsh's rounding (−1e-17) at 0
        return max(0.0, float(np.linalg.eigvalsh(total / (self.n * covered))[0]))


# --- simulated links -------------------------------------------------------------------


class LinkModel(Protocol):
    """Which links are up at time t for vehicles at p_enu (n, 3): (n, n) adjacency."""

    def adjacency(self, t: float, p_enu: FloatArray, rng: np.random.Generator) -> BoolArray: ...


@dataclass(frozen=True)
class AllToAll:
    """Every vehicle hears every other one."""

    def adjacency(self, t: float, p_enu: FloatArray, rng: np.random.Generator) -> BoolArray:
        n = p_enu.shape[0]
        return ~np.eye(n, dtype=bool)


@dataclass(frozen=True)
class RangeLimited:
    """Vehicles hear each other when at most range_m apart (metres, ENU distance): §6.3.2
    links UAS_i and UAS_j "only if ‖p_i(t) − p_j(t)‖ ≤ 20 m"."""

    range_m: float = 20.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.range_m) and self.range_m > 0.0):
            raise ValueError(f"range_m must be finite and > 0, got {self.range_m}")

    def adjacency(self, t: float, p_enu: FloatArray, rng: np.random.Generator) -> BoolArray:
        d = np.linalg.norm(p_enu[:, None, :] - p_enu[None, :, :], axis=-1)
        a = d <= self.range_m
        np.fill_diagonal(a, False)
        return a


@dataclass(frozen=True)
class RandomLoss:
    """``base`` links, each direction independently lost with probability loss_probability."""

    base: LinkModel
    loss_probability: float

    def __post_init__(self) -> None:
        if not 0.0 <= self.loss_probability <= 1.0:
            raise ValueError(f"loss_probability must be in [0, 1], got {self.loss_probability}")

    def adjacency(self, t: float, p_enu: FloatArray, rng: np.random.Generator) -> BoolArray:
        a = self.base.adjacency(t, p_enu, rng)
        return a & (rng.random(a.shape) >= self.loss_probability)


@dataclass(frozen=True)
class Switching:
    """Cycle through fixed graphs, each held for dwell_s seconds (piecewise-constant L(t)).

    With graphs whose union over one cycle is connected, Assumption 1 holds with
    T = len(graphs)·dwell_s even when every single graph is disconnected (Remark 6).
    """

    graphs: tuple[BoolArray, ...]
    dwell_s: float

    def __post_init__(self) -> None:
        if not self.graphs:
            raise ValueError("graphs must not be empty")
        if not (np.isfinite(self.dwell_s) and self.dwell_s > 0.0):
            raise ValueError(f"dwell_s must be finite and > 0, got {self.dwell_s}")
        graphs = tuple(_adjacency(g) for g in self.graphs)
        if len({g.shape for g in graphs}) != 1:
            raise ValueError("graphs must all have the same shape")
        object.__setattr__(self, "graphs", graphs)

    @property
    def period_s(self) -> float:
        return len(self.graphs) * self.dwell_s

    def adjacency(self, t: float, p_enu: FloatArray, rng: np.random.Generator) -> BoolArray:
        k = int(np.floor(t / self.dwell_s + 1e-9)) % len(self.graphs)
        return self.graphs[k]


@dataclass(frozen=True)
class RandomGraphs:
    """A fresh Erdős–Rényi graph (undirected, edge probability p_edge) every dwell_s seconds.

    Time-varying, often disconnected, but persistently exciting in the mean for p_edge > 0.
    The graph for each dwell slot is drawn from a generator seeded with (seed, slot), so the
    sequence is reproducible and independent of how often ``adjacency`` is called.
    """

    n: int
    p_edge: float
    dwell_s: float
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.p_edge <= 1.0:
            raise ValueError(f"p_edge must be in [0, 1], got {self.p_edge}")
        if not (np.isfinite(self.dwell_s) and self.dwell_s > 0.0):
            raise ValueError(f"dwell_s must be finite and > 0, got {self.dwell_s}")

    def adjacency(self, t: float, p_enu: FloatArray, rng: np.random.Generator) -> BoolArray:
        slot = int(np.floor(t / self.dwell_s + 1e-9))
        draw = np.random.default_rng((self.seed, slot)).random((self.n, self.n))
        upper = np.triu(draw < self.p_edge, k=1)
        return upper | upper.T


def path_edges(n: int) -> tuple[BoolArray, ...]:
    """n−1 graphs each holding one edge (k, k+1) of a path, both directions.

    Every graph is disconnected (n > 2) yet their union is the connected path graph: the
    "connected only in the integral sense" case of Remark 6.
    """
    graphs = []
    for k in range(n - 1):
        g = np.zeros((n, n), dtype=bool)
        g[k, k + 1] = g[k + 1, k] = True
        graphs.append(g)
    return tuple(graphs)


def ring(n: int) -> BoolArray:
    """Undirected ring (cycle) graph on n vehicles."""
    idx = np.arange(n)
    g = np.zeros((n, n), dtype=bool)
    g[idx, (idx + 1) % n] = True
    g[(idx + 1) % n, idx] = True
    np.fill_diagonal(g, False)
    return g
