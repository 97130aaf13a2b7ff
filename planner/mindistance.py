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

Blocks: `PairBlock` turns an SX Function of the pieces' control points into the
(fn, jac, hess) Functions of a `planner.blocknlp.Block`; the distance evaluations are
CasADi Callbacks sharing one cache of minimisers per control-point vector.
"""

from __future__ import annotations

from collections import OrderedDict

import casadi as ca
import numpy as np
from numba import njit

from planner.bernstein import Bernstein
from planner.distance import spatial_distance

#: Bracket width of the minimum-distance search, in the planner's scaled lengths (1 =
#: the longest start-goal distance): far below the constraint margin 10 constr_tol, so
#: the distance the NLP sees is the certified one.
SEARCH_TOL = 1e-9
#: Below this distance (scaled) two pieces count as touching: the gradient then pushes
#: them apart across the first piece's tangent (the distance has no gradient there).
TOUCH = 1e-12
#: Projected Newton iterations polishing the search's minimiser.
POLISH_ITERATIONS = 30
#: Minimisers kept per block (the current iterate's pairs and a few line-search trials).
CACHE_SIZE = 4096


@njit(cache=True)
def _basis(N: int, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N+1,) coefficients c0, c1, c2 with y(t), y'(t), y''(t) = P c0, P c1, P c2: the
    basis values B_{j,N}(t) (A.1) by the stable recurrence B_{j,n} = (1 - t) B_{j,n-1}
    + t B_{j-1,n-1}, and their derivatives by P6 (B'_{j,N} = N (B_{j-1,N-1} -
    B_{j,N-1}), twice)."""
    rows = np.zeros((3, N + 1))  # degrees N-2, N-1, N of the recurrence (when >= 0)
    b = np.zeros(N + 1)
    b[0] = 1.0
    for n in range(N + 1):
        if n > 0:
            for j in range(n, 0, -1):
                b[j] = (1.0 - t) * b[j] + t * b[j - 1]
            b[0] *= 1.0 - t
        if n >= N - 2:
            rows[n - N + 2, :] = b
    c0 = rows[2].copy()
    c1 = np.zeros(N + 1)
    c2 = np.zeros(N + 1)
    for j in range(N):
        c1[j + 1] += N * rows[1, j]
        c1[j] -= N * rows[1, j]
    for j in range(N - 1):
        w = N * (N - 1) * rows[0, j]
        c2[j + 2] += w
        c2[j + 1] -= 2.0 * w
        c2[j] += w
    return c0, c1, c2


@njit(cache=True)
def _local(Pa: np.ndarray, Pb: np.ndarray, s: float, u: float):
    """f = ||r||^2 / 2 at (s, u), r = y_a(s) - y_b(u), its gradient (2,) and Hessian (2, 2)
    in (s, u), r and r_s = y_a'(s), r_u = -y_b'(u)."""
    a0, a1, a2 = _basis(Pa.shape[1] - 1, s)
    b0, b1, b2 = _basis(Pb.shape[1] - 1, u)
    r = Pa @ a0 - Pb @ b0
    rs, ru = Pa @ a1, -(Pb @ b1)
    g = np.array([r @ rs, r @ ru])
    cross = rs @ ru
    H = np.array([[rs @ rs + r @ (Pa @ a2), cross], [cross, ru @ ru - r @ (Pb @ b2)]])
    return 0.5 * (r @ r), g, H, r, rs, ru


@njit(cache=True)
def _newton_step(g: np.ndarray, H: np.ndarray, free_s: bool, free_u: bool) -> np.ndarray:
    """Newton step on the free times (2,), or a gradient step of the curvature's size
    where H is not positive definite there."""
    step = np.zeros(2)
    if free_s and free_u:
        det = H[0, 0] * H[1, 1] - H[0, 1] ** 2
        if H[0, 0] > 0.0 and det > 1e-14 * (H[0, 0] * H[1, 1] + H[0, 1] ** 2):
            step[0] = -(H[1, 1] * g[0] - H[0, 1] * g[1]) / det
            step[1] = -(H[0, 0] * g[1] - H[0, 1] * g[0]) / det
        else:
            scale = max(np.abs(H).max(), np.sqrt(g @ g), 1e-300)
            step[:] = -g / scale
        return step
    i = 0 if free_s else 1
    h = H[i, i]
    step[i] = -g[i] / h if h > 0.0 else -g[i] / max(abs(h), abs(g[i]), 1e-300)
    return step


@njit(cache=True)
def _polish(Pa: np.ndarray, Pb: np.ndarray, s: float, u: float, iterations: int):
    s, u = min(max(s, 0.0), 1.0), min(max(u, 0.0), 1.0)
    f, g, H, _, _, _ = _local(Pa, Pb, s, u)
    for _ in range(iterations):
        free_s = not ((s <= 0.0 and g[0] > 0.0) or (s >= 1.0 and g[0] < 0.0))
        free_u = not ((u <= 0.0 and g[1] > 0.0) or (u >= 1.0 and g[1] < 0.0))
        if not (free_s or free_u):
            break
        step = _newton_step(g, H, free_s, free_u)
        ds = min(max(s + step[0], 0.0), 1.0) - s
        du = min(max(u + step[1], 0.0), 1.0) - u
        if max(abs(ds), abs(du)) < 1e-13 or -(g[0] * ds + g[1] * du) <= 1e-15 * f:
            break  # converged to rounding: the predicted decrease is below f's precision
        alpha = 1.0
        while True:
            fn, gn, Hn, _, _, _ = _local(Pa, Pb, s + alpha * ds, u + alpha * du)
            if fn <= f or alpha < 1e-6:
                break
            alpha *= 0.25
        if fn > f:
            break
        s, u, f, g, H = s + alpha * ds, u + alpha * du, fn, gn, Hn
    return s, u


def polish(Pa: np.ndarray, Pb: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Projected Newton descent of ||y_a(s) - y_b(u)||^2 / 2 over [0, 1]^2 from t (2,),
    with backtracking; the result is never worse than t. A time is held by its bound
    while the gradient pushes it out."""
    return np.array(_polish(np.ascontiguousarray(Pa, dtype=float),
                            np.ascontiguousarray(Pb, dtype=float), float(t[0]), float(t[1]),
                            POLISH_ITERATIONS))


def minimiser(Pa: np.ndarray, Pb: np.ndarray, tol: float = SEARCH_TOL) -> np.ndarray:
    """(s*, u*) of min ||y_a(s) - y_b(u)|| over [0, 1]^2: the certified search of
    `planner.distance.spatial_distance` (global to `tol`), then `polish`."""
    res = spatial_distance(Bernstein(Pa), Bernstein(Pb), tol)
    return polish(Pa, Pb, np.array([res.t_a, res.t_b]))


def distance_derivatives(Pa: np.ndarray, Pb: np.ndarray, t: np.ndarray, order: int):
    """D = ||y_a(s*) - y_b(u*)|| at the minimiser t (2,), with order >= 1 its gradient
    (n_p,) and order >= 2 its Hessian (n_p, n_p) in p = [vec P_a; vec P_b] (module
    docstring). r = M p with M^T = w0 (x) I_d, w0 = [a0; -b0] (the basis values), so
    M^T r = w0 (x) r and M^T M = (w0 w0^T) (x) I_d. Returns (D, grad or None, hess or None)."""
    d = Pa.shape[0]
    Pa, Pb = np.ascontiguousarray(Pa, dtype=float), np.ascontiguousarray(Pb, dtype=float)
    _, _, H, r, rs, ru = _local(Pa, Pb, float(t[0]), float(t[1]))
    a0, a1, _ = _basis(Pa.shape[1] - 1, float(t[0]))
    b0, b1, _ = _basis(Pb.shape[1] - 1, float(t[1]))
    D = float(np.sqrt(r @ r))
    if order == 0:
        return D, None, None
    w0 = np.concatenate([a0, -b0])
    if D < TOUCH:  # touching pieces: push apart across a's tangent, no curvature
        normal = np.zeros(d)
        normal[0] = 1.0
        if d >= 2 and np.any(rs[:2]):
            normal[:2] = np.array([-rs[1], rs[0]]) / np.hypot(rs[0], rs[1])
        grad = np.outer(w0, normal).ravel()
        return D, grad, (None if order == 1 else np.zeros((grad.size, grad.size)))
    grad_v = np.outer(w0, r).ravel()
    grad = grad_v / D
    if order == 1:
        return D, grad, None
    n_p = w0.size * d
    hess_v = (np.outer(w0, w0)[:, None, :, None] * np.eye(d)[None, :, None, :]).reshape(n_p, n_p)
    inside = (t > 0.0) & (t < 1.0)
    if inside.any():
        zero_a, zero_b = np.zeros(a0.size), np.zeros(b0.size)
        Fps = np.outer(w0, rs).ravel() + np.outer(np.concatenate([a1, zero_b]), r).ravel()
        Fpu = np.outer(w0, ru).ravel() + np.outer(np.concatenate([zero_a, -b1]), r).ravel()
        F = np.column_stack([Fps, Fpu])[:, inside]
        w, V = np.linalg.eigh(H[np.ix_(inside, inside)])
        keep = w > 1e-12 * max(np.abs(w).max(), 1e-300)
        if keep.any():
            FV = F @ V[:, keep]
            hess_v -= (FV / w[keep]) @ FV.T
    hess = hess_v / D - np.outer(grad_v, grad_v) / D**3
    return D, grad, hess


class _Distances:
    """Minimum distance of a piece pair per control-point vector p: minimiser, value and
    gradient of the most recent `CACHE_SIZE` vectors (the value, gradient and Hessian
    Callbacks of one iterate share one search per sub-square; the Hessian, asked once
    per iterate, is not kept)."""

    def __init__(self, shape_a: tuple[int, int], tol: float):
        self.shape_a, self.tol = shape_a, tol
        self._cache: OrderedDict[bytes, list] = OrderedDict()

    def __call__(self, p: np.ndarray, order: int):
        key = p.tobytes()
        entry = self._cache.get(key)
        if entry is None:
            d, na = self.shape_a
            Pa, Pb = p[:d * na].reshape(na, d).T, p[d * na:].reshape(-1, d).T
            t = minimiser(Pa, Pb, self.tol)
            entry = [Pa, Pb, t, *distance_derivatives(Pa, Pb, t, min(order, 1))[:2]]
            self._cache[key] = entry
            if len(self._cache) > CACHE_SIZE:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        Pa, Pb, t, D, grad = entry
        if order == 0:
            return D
        if order == 1:
            if grad is None:
                grad = entry[4] = distance_derivatives(Pa, Pb, t, 1)[1]
            return grad
        return distance_derivatives(Pa, Pb, t, 2)[2]


class _Output(ca.Callback):
    """Callback p (n_p,) -> D (1, 1), its gradient (1, n_p) or its Hessian (n_p, n_p)."""

    def __init__(self, name: str, distances: _Distances, n_p: int, order: int):
        ca.Callback.__init__(self)
        self._distances, self._n_p, self._order = distances, n_p, order
        self.construct(name, {"enable_fd": False})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self._n_p)

    def get_sparsity_out(self, i):
        shape = ((1, 1), (1, self._n_p), (self._n_p, self._n_p))[self._order]
        return ca.Sparsity.dense(*shape)

    def eval(self, arg):
        out = self._distances(np.asarray(arg[0], dtype=float).ravel(), self._order)
        return [out[None, :] if self._order == 1 else out]


class PairBlock:
    """fn (u, c) -> (D - E, 0), jac (u, c) -> dg/du (1, n_u) and hess (u, c, lam_f, lam_g)
    -> lam_g d2g/du2 (n_u, n_u) of the separation g = D(P_a, P_b) - E >= 0 of one pair,
    for `planner.blocknlp.Block(fn, ..., derivatives=(jac, hess), keep=self)`.

    points: SX Function (u, c) -> p = [vec P_a; vec P_b] (column-major, scaled), P_a of
    shape `shape_a`; distance: E (scaled)."""

    def __init__(self, points: ca.Function, shape_a: tuple[int, int], distance: float,
                 tol: float = SEARCH_TOL):
        n_u, n_c, n_p = points.size1_in(0), points.size1_in(1), points.size1_out(0)
        distances = _Distances(shape_a, tol)
        self._callbacks = [_Output(f"min_distance_{k}", distances, n_p, k) for k in range(3)]
        value, gradient, hessian = self._callbacks
        us, cs = ca.SX.sym("u", n_u), ca.SX.sym("c", n_c)
        ps = points(us, cs)
        ws = ca.SX.sym("w", n_p)
        jp = ca.Function("points_jac", [us, cs], [ca.jacobian(ps, us)])
        hp = ca.Function("points_hess", [us, cs, ws], [ca.hessian(ca.dot(ws, ps), us)[0]])
        u, c = ca.MX.sym("u", n_u), ca.MX.sym("c", n_c)
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g")
        p = points(u, c)
        J = jp(u, c)
        grad = gradient(p)
        self.fn = ca.Function("min_distance_block", [u, c], [value(p) - distance, 0])
        self.jac = ca.Function("min_distance_jac", [u, c], [grad @ J])
        self.hess = ca.Function("min_distance_hess", [u, c, lam_f, lam_g],
                                [lam_g * (J.T @ hessian(p) @ J + hp(u, c, grad.T))])
