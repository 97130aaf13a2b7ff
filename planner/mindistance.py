"""Spatial separation with the minimum-distance algorithm inside the NLP (thesis sec. 3.4).

The thesis enforces spatial separation (eq. 3.22 / 4.17)

    D(P_a, P_b) = min_{s, u in [0, 1]} ||y_a(s) - y_b(u)|| >= E

by computing D with the minimum-distance algorithm (Property 8) at every iterate, so the
NLP has one constraint per vehicle pair whatever the order N ("the number of
constraints is independent of N"). Here the pair's (s, u) square is cut into the
sub-squares of `solver.spatial_pieces` (P3: the curve pieces' control points are linear
in the curves'), and each selected sub-square gets its own minimum-distance constraint
(at most pairs x pieces^2, still independent of N). At the optimum a tight pair often
touches E at two places; one constraint then has a minimiser that jumps between them,
its gradient with it, and IPOPT zigzags without converging (five unicycles, N = 40:
dual infeasibility stuck at 1e-4); in separate sub-squares they are two smooth
constraints. Here D comes from `planner.distance.spatial_distance`
(branch and bound over (s, u), certified to `SEARCH_TOL`), its minimiser polished by a
projected Newton method on f = ||r||^2 / 2, r = y_a(s) - y_b(u) = M(s, u) p, with
p = [vec P_a; vec P_b] (column-major) and y_a(s) = P_a b(s) (A.1).

Derivatives at the minimiser t* = (s*, u*) (envelope / implicit-function theorem, the
derivative of a minimum value):

    grad v = M^T r,   hess v = M^T M - F_pt F_tt^+ F_tp,   v = D^2 / 2,

with F_tt the 2 x 2 Hessian of f in t and F_pt = d(M^T r)/dt, restricted to the times
strictly inside (0, 1) (a time on its bound stays there under small changes of p);
then grad D = grad v / D and hess D = hess v / D - grad v grad v^T / D^3. D is not
differentiable where the minimiser jumps between two near approaches within one
sub-square or the curves touch (D = 0; crossing paths cannot be spatially separated).

Blocks: `PairBlock` turns an SX Function of the pieces' control points into the batched
(fn, jac, hess) Functions of a `planner.blocknlp.Block` over all its sub-squares; the
distance evaluations are CasADi Callbacks, one numpy call per batch (the polishing and
the derivatives are vectorised over the sub-squares; only the certified search runs per
sub-square), sharing one cache of minimisers and gradients per control-point vector.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from functools import lru_cache

import casadi as ca
import numpy as np

from planner.bernstein import Bernstein
from planner.distance import spatial_distance

#: Bracket width of the minimum-distance search, in the planner's scaled lengths (1 =
#: the longest start-goal distance): far below the constraint margin 10 constr_tol, so
#: the distance the NLP sees is the certified one.
SEARCH_TOL = 1e-9
#: Below this distance (scaled) two pieces count as touching: the gradient then pushes
#: them apart across the first piece's tangent (the distance has no gradient there).
TOUCH = 1e-12
#: Projected Newton iterations polishing the search's minimisers.
POLISH_ITERATIONS = 30
#: Minimisers kept per block (the current iterate's sub-squares and line-search trials).
CACHE_SIZE = 4096


@lru_cache(maxsize=64)
def _tables(N: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Binomials C(N, j) and the exponents j, N - j of the degree-N basis (A.1)."""
    j = np.arange(N + 1)
    out = (np.array([math.comb(N, i) for i in j], dtype=float), j, N - j)
    for arr in out:
        arr.flags.writeable = False
    return out


def _bernstein(N: int, t: np.ndarray) -> np.ndarray:
    """(k, N+1) basis values B_{j,N}(t_k) = C(N, j) t^j (1 - t)^(N-j) (A.1), t (k,)."""
    if N < 0:
        return np.zeros((t.size, 0))
    binom, j, rest = _tables(N)
    return binom * t[:, None] ** j * (1.0 - t[:, None]) ** rest


def _basis(N: int, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(k, N+1) coefficients c0, c1, c2 with y(t), y'(t), y''(t) = P c0, P c1, P c2 at
    t (k,) (A.1; derivatives by P6: B'_{j,N} = N (B_{j-1,N-1} - B_{j,N-1}))."""
    c0 = _bernstein(N, t)
    c1, c2 = np.zeros_like(c0), np.zeros_like(c0)
    if N >= 1:
        b = N * _bernstein(N - 1, t)
        c1[:, 1:] += b
        c1[:, :-1] -= b
    if N >= 2:
        b = N * (N - 1) * _bernstein(N - 2, t)
        c2[:, 2:] += b
        c2[:, 1:-1] -= 2.0 * b
        c2[:, :-2] += b
    return c0, c1, c2


def _apply(P: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(k, d): P[k] @ c[k] for control points P (k, d, n), coefficients c (k, n)."""
    return np.einsum("kdn,kn->kd", P, c)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("kd,kd->k", a, b)


def _local(Pa: np.ndarray, Pb: np.ndarray, t: np.ndarray):
    """For pieces Pa (k, d, na), Pb (k, d, nb) at times t (k, 2): f = ||r||^2 / 2 (k,),
    r = y_a(s) - y_b(u), its gradient (k, 2) and Hessian (k, 2, 2) in t, and r, r_s =
    y_a'(s), r_u = -y_b'(u), the basis coefficients (a0, a1, b0, b1)."""
    a0, a1, a2 = _basis(Pa.shape[2] - 1, t[:, 0])
    b0, b1, b2 = _basis(Pb.shape[2] - 1, t[:, 1])
    r = _apply(Pa, a0) - _apply(Pb, b0)
    rs, ru = _apply(Pa, a1), -_apply(Pb, b1)
    g = np.stack([_dot(r, rs), _dot(r, ru)], axis=1)
    cross = _dot(rs, ru)
    H = np.empty((t.shape[0], 2, 2))
    H[:, 0, 0] = _dot(rs, rs) + _dot(r, _apply(Pa, a2))
    H[:, 1, 1] = _dot(ru, ru) - _dot(r, _apply(Pb, b2))
    H[:, 0, 1] = H[:, 1, 0] = cross
    return 0.5 * _dot(r, r), g, H, (r, rs, ru, a0, a1, b0, b1)


def _newton_steps(t: np.ndarray, g: np.ndarray, H: np.ndarray) -> np.ndarray:
    """(k, 2) projected Newton steps: times held by their bound (the gradient pushes them
    out) stay; on the free ones a Newton step, or a gradient step of the curvature's size
    where H is not positive definite there."""
    held = ((t <= 0.0) & (g > 0.0)) | ((t >= 1.0) & (g < 0.0))
    both = np.logical_not(np.any(held, axis=1))
    det = H[:, 0, 0] * H[:, 1, 1] - H[:, 0, 1] ** 2
    pd = (H[:, 0, 0] > 0.0) & (det > 1e-14 * (H[:, 0, 0] * H[:, 1, 1] + H[:, 0, 1] ** 2))
    safe = np.where(pd, det, 1.0)
    newton = -np.stack([H[:, 1, 1] * g[:, 0] - H[:, 0, 1] * g[:, 1],
                        H[:, 0, 0] * g[:, 1] - H[:, 0, 1] * g[:, 0]], axis=1) / safe[:, None]
    scale = np.maximum(np.abs(H).reshape(-1, 4).max(axis=1), np.linalg.norm(g, axis=1))
    gradient = -g / np.maximum(scale, 1e-300)[:, None]
    step = np.where((both & pd)[:, None], newton, gradient)
    diag = np.stack([H[:, 0, 0], H[:, 1, 1]], axis=1)
    single = np.where(diag > 0.0, -g / np.where(diag > 0.0, diag, 1.0),
                      -g / np.maximum(np.maximum(np.abs(diag), np.abs(g)), 1e-300))
    step = np.where(both[:, None], step, single)
    return np.where(held, 0.0, step)


def polish(Pa: np.ndarray, Pb: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Projected Newton descent of ||y_a(s) - y_b(u)||^2 / 2 over [0, 1]^2 for each
    piece pair (Pa (k, d, na), Pb (k, d, nb)) from t (k, 2), with backtracking; no
    result is worse than its start. Returns (k, 2)."""
    t = np.clip(np.array(t, dtype=float), 0.0, 1.0)
    f, g, H, _ = _local(Pa, Pb, t)
    active = np.ones(t.shape[0], dtype=bool)
    for _ in range(POLISH_ITERATIONS):
        step = np.clip(t + _newton_steps(t, g, H), 0.0, 1.0) - t
        decrease = -np.einsum("ki,ki->k", g, step)
        # converged to rounding: the predicted decrease is below f's precision
        active &= (np.abs(step).max(axis=1) >= 1e-13) & (decrease > 1e-15 * f)
        if not active.any():
            break
        k = np.flatnonzero(active)
        alpha = np.ones(k.size)
        for _ in range(12):  # backtracking, alpha down to 0.25^11
            tn = t[k] + alpha[:, None] * step[k]
            fn, gn, Hn, _ = _local(Pa[k], Pb[k], tn)
            worse = fn > f[k]
            if not worse.any() or alpha.min() < 1e-6:
                break
            alpha = np.where(worse, 0.25 * alpha, alpha)
        ok = ~worse
        active[k[worse]] = False
        k = k[ok]
        t[k], f[k], g[k], H[k] = tn[ok], fn[ok], gn[ok], Hn[ok]
    return t


def minimisers(Pa: np.ndarray, Pb: np.ndarray, tol: float = SEARCH_TOL) -> np.ndarray:
    """(k, 2) minimisers (s*, u*) of ||y_a(s) - y_b(u)|| over [0, 1]^2 for piece pairs
    Pa (k, d, na), Pb (k, d, nb): the certified search of
    `planner.distance.spatial_distance` (global to `tol`) for each, then `polish`."""
    seeds = np.empty((Pa.shape[0], 2))
    for k in range(Pa.shape[0]):
        res = spatial_distance(Bernstein(Pa[k]), Bernstein(Pb[k]), tol)
        seeds[k] = res.t_a, res.t_b
    return polish(Pa, Pb, seeds)


def distance_derivatives(Pa: np.ndarray, Pb: np.ndarray, t: np.ndarray, order: int):
    """D (k,) = ||y_a(s*) - y_b(u*)|| at the minimisers t (k, 2) of piece pairs Pa
    (k, d, na), Pb (k, d, nb); with order >= 1 the gradients (k, n_p), order >= 2 the
    Hessians (k, n_p, n_p) in p = [vec P_a; vec P_b] (module docstring). r = M p with
    M^T = w0 (x) I_d, w0 = [a0; -b0] (the basis values), so M^T r = w0 (x) r and
    M^T M = (w0 w0^T) (x) I_d. Returns (D, grad or None, hess or None)."""
    k, d = Pa.shape[0], Pa.shape[1]
    _, _, H, (r, rs, ru, a0, a1, b0, b1) = _local(Pa, Pb, t)
    D = np.sqrt(_dot(r, r))
    if order == 0:
        return D, None, None
    w0 = np.concatenate([a0, -b0], axis=1)  # (k, n_c)
    n_p = w0.shape[1] * d
    touch = D < TOUCH  # touching pieces: push apart across a's tangent, no curvature
    tangent = np.linalg.norm(rs[:, :2], axis=1)
    normal = np.zeros((k, d))
    normal[:, 0] = 1.0
    turn = touch & (tangent > 0.0)
    normal[turn, 0] = -rs[turn, 1] / tangent[turn]
    normal[turn, 1] = rs[turn, 0] / tangent[turn]
    unit = np.where(touch[:, None], normal, r / np.where(touch, 1.0, D)[:, None])
    grad = (w0[:, :, None] * unit[:, None, :]).reshape(k, n_p)
    if order == 1:
        return D, grad, None
    eye = np.eye(d)
    hess_v = (w0[:, :, None, None, None] * w0[:, None, None, :, None]
              * eye[None, None, :, None, :]).reshape(k, n_p, n_p)  # (w0 w0^T) (x) I
    zero_b, zero_a = np.zeros_like(b1), np.zeros_like(a1)
    Fs = (w0[:, :, None] * rs[:, None, :]
          + np.concatenate([a1, zero_b], axis=1)[:, :, None] * r[:, None, :]).reshape(k, n_p)
    Fu = (w0[:, :, None] * ru[:, None, :]
          - np.concatenate([zero_a, b1], axis=1)[:, :, None] * r[:, None, :]).reshape(k, n_p)
    F = np.stack([Fs, Fu], axis=2)  # (k, n_p, 2): d(M^T r)/dt
    # - F_pt F_tt^+ F_tp over the times inside (0, 1) (one held by its bound stays there),
    # on curvatures > 1e-12 of the largest
    inside = (t > 0.0) & (t < 1.0)
    both = inside.all(axis=1)
    if both.any():
        w, V = np.linalg.eigh(H[both])
        use = w > 1e-12 * np.abs(w).max(axis=1, keepdims=True)
        FV = F[both] @ V
        hess_v[both] -= (FV * np.where(use, 1.0 / np.where(use, w, 1.0), 0.0)[:, None, :]
                         ) @ np.swapaxes(FV, 1, 2)
    for i in (0, 1):
        one = inside[:, i] & ~both
        if one.any():
            h = H[one, i, i]
            Fi = F[one, :, i]
            inv = np.where(h > 0.0, 1.0 / np.where(h > 0.0, h, 1.0), 0.0)
            hess_v[one] -= inv[:, None, None] * Fi[:, :, None] * Fi[:, None, :]
    Dsafe = np.where(touch, 1.0, D)[:, None, None]
    grad_v = grad * Dsafe[:, :, 0]
    hess = np.where(touch[:, None, None], 0.0,
                    hess_v / Dsafe - grad_v[:, :, None] * grad_v[:, None, :] / Dsafe**3)
    return D, grad, hess


class _Distances:
    """Minimum distances of piece pairs by control-point vector p: minimiser, value and
    gradient of the most recent `CACHE_SIZE` vectors (the value, gradient and Hessian
    Callbacks of one iterate share one search per sub-square; the Hessian, asked once
    per iterate, is not kept)."""

    def __init__(self, shape_a: tuple[int, int], tol: float):
        self.shape_a, self.tol = shape_a, tol
        self._cache: OrderedDict[bytes, tuple] = OrderedDict()

    def _split(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(k, d, na), (k, d, nb) control points of the columns p of P (n_p, k)."""
        d, na = self.shape_a
        k = P.shape[1]
        return (P[:d * na].T.reshape(k, na, d).transpose(0, 2, 1),
                P[d * na:].T.reshape(k, -1, d).transpose(0, 2, 1))

    def __call__(self, P: np.ndarray, order: int) -> np.ndarray:
        """Values (k,), gradients (k, n_p) or Hessians (k, n_p, n_p) for the columns of P."""
        keys = [P[:, j].tobytes() for j in range(P.shape[1])]
        missing = [j for j, key in enumerate(keys) if key not in self._cache]
        Pa, Pb = self._split(P)
        if missing:
            t = minimisers(Pa[missing], Pb[missing], self.tol)
            D, grad, _ = distance_derivatives(Pa[missing], Pb[missing], t, 1)
            for i, j in enumerate(missing):
                self._cache[keys[j]] = (t[i], D[i], grad[i])
        for key in keys:
            self._cache.move_to_end(key)
        while len(self._cache) > CACHE_SIZE:
            self._cache.popitem(last=False)
        entries = [self._cache[key] for key in keys]
        if order == 0:
            return np.array([e[1] for e in entries])
        if order == 1:
            return np.stack([e[2] for e in entries])
        t = np.stack([e[0] for e in entries])
        return distance_derivatives(Pa, Pb, t, 2)[2]


class _Output(ca.Callback):
    """Callback P (n_p, k) -> D (1, k), gradients (n_p, k) or Hessians (n_p, n_p k)."""

    def __init__(self, name: str, distances: _Distances, n_p: int, items: int, order: int):
        ca.Callback.__init__(self)
        self._distances, self._n_p, self._items, self._order = distances, n_p, items, order
        self.construct(name, {"enable_fd": False})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self._n_p, self._items)

    def get_sparsity_out(self, i):
        n, k = self._n_p, self._items
        return ca.Sparsity.dense(*((1, k), (n, k), (n, n * k))[self._order])

    def eval(self, arg):
        out = self._distances(np.asarray(arg[0], dtype=float), self._order)
        if self._order == 0:
            return [out[None, :]]
        if self._order == 1:
            return [out.T]
        return [np.concatenate(list(out), axis=1)]


class PairBlock:
    """Batched fn (U, C) -> (D - E (1, k), 0), jac (U, C) -> dg/du (1, n_u k) and hess
    (U, C, lam_f, lam_g (1, k)) -> lam_g d2g/du2 (n_u, n_u k) of the separation
    g = D(P_a, P_b) - E >= 0 of `items` = k sub-squares (columns of U, C), for
    `planner.blocknlp.Block(fn, ..., derivatives=(jac, hess), keep=self)`.

    points: SX Function (u, c) -> p = [vec P_a; vec P_b] (column-major, scaled) of one
    sub-square's pieces, P_a of shape `shape_a`; distance: E (scaled)."""

    def __init__(self, points: ca.Function, shape_a: tuple[int, int], distance: float,
                 items: int, tol: float = SEARCH_TOL):
        n_u, n_c, n_p = points.size1_in(0), points.size1_in(1), points.size1_out(0)
        distances = _Distances(shape_a, tol)
        self._callbacks = [_Output(f"min_distance_{k}", distances, n_p, items, k)
                           for k in range(3)]
        value, gradient, hessian = self._callbacks
        us, cs, ws = ca.SX.sym("u", n_u), ca.SX.sym("c", n_c), ca.SX.sym("w", n_p)
        ps = points(us, cs)
        J = ca.jacobian(ps, us)
        Hs = ca.SX.sym("H", n_p, n_p)
        lam = ca.SX.sym("lam")
        # per sub-square: dg/du = w^T dp/du; lam (dp/du^T H dp/du + sum_i w_i d2p_i/du2)
        jac_one = ca.Function("min_distance_jac_one", [us, cs, ws], [ws.T @ J])
        hess_one = ca.Function("min_distance_hess_one", [us, cs, ws, Hs, lam],
                               [lam * (J.T @ Hs @ J + ca.hessian(ca.dot(ws, ps), us)[0])])
        U, C = ca.MX.sym("U", n_u, items), ca.MX.sym("C", n_c, items)
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", 1, items)
        P = points.map(items)(U, C)
        G = gradient(P)
        self.fn = ca.Function("min_distance_block", [U, C], [value(P) - distance, 0])
        self.jac = ca.Function("min_distance_jac", [U, C], [jac_one.map(items)(U, C, G)])
        self.hess = ca.Function("min_distance_hess", [U, C, lam_f, lam_g],
                                [hess_one.map(items)(U, C, G, hessian(P), lam_g)])
