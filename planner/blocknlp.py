"""Block-structured NLPs with exact derivatives assembled block by block (for many vehicles).

An NLP of many vehicles is a sum of small identical pieces: per-vehicle constraints, per
pair separation constraints. Each *block* is one small SX Function `fn(u, c) -> (g, f)`
of local variables u (a selection x[index] of the decision vector) and constants c,
applied to many items. Generic automatic differentiation of the whole problem costs
O(n_x x graph) for the Jacobian (all vehicles interact, so no column compression); here
the local Jacobian and Lagrangian Hessian of each block are derived once, evaluated per
item, and scattered into the global sparse matrices, so building and evaluating cost
grow linearly with the number of items. The Functions follow CasADi's `nlpsol` option
signatures: jac_g (x, p) -> (g, jac_g_x), hess_lag (x, p, lam_f, lam_g) -> triu(H).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np


@dataclass(frozen=True)
class Block:
    """fn: SX Function (u (nu,), c (nc,)) -> (g (m,), f scalar); index (items, nu) int
    positions of u in x; consts (items, nc). `derivatives`: given (jac (u, c) -> dg/du
    (m, nu), hess (u, c, lam_f, lam_g) -> Lagrangian Hessian (nu, nu)) instead of derived
    from fn, for blocks computed outside CasADi (Callbacks, e.g. `planner.mindistance`;
    their f must be 0: it is not added, so no CasADi derivative reaches them);
    `keep`: an object that must live as long as the NLP (the Callbacks)."""

    fn: ca.Function
    index: np.ndarray
    consts: np.ndarray
    derivatives: tuple[ca.Function, ca.Function] | None = None
    keep: object = None


def _local_derivatives(fn: ca.Function) -> tuple[ca.Function, ca.Function]:
    u = ca.SX.sym("u", fn.size1_in(0))
    c = ca.SX.sym("c", fn.size1_in(1))
    g, f = fn(u, c)
    lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", g.shape[0])
    jac = ca.Function("block_jac", [u, c], [ca.jacobian(g, u)])
    hess = ca.Function("block_hess", [u, c, lam_f, lam_g],
                       [ca.hessian(lam_f * f + ca.dot(lam_g, g), u)[0]])
    return jac, hess


#: Above this many SX instructions (local derivatives x items) the blocks' Functions are
#: called from an MX graph instead of being inlined into one SX graph, whose construction
#: and compilation then dominate (high orders: N = 40 spatial).
INLINE_LIMIT = 4_000_000


def build(nx: int, blocks: list[Block], linear_cost: np.ndarray) -> dict:
    """Expressions and derivative Functions of the NLP
    min linear_cost.x + sum_items f(x[index], c) s.t. g(x[index], c) stacked block by block.

    SX (blocks inlined) unless the blocks' derivatives exceed `INLINE_LIMIT` instructions
    or a block has given `derivatives`, then MX (one mapped call per block). Returns
    {"x", "f", "g", "jac_g", "hess_lag", "keep"}; pass jac_g and hess_lag as nlpsol
    options and keep the dict as long as the solver.
    """
    blocks = [b for b in blocks if b.index.shape[0] > 0]
    derivs = [b.derivatives or _local_derivatives(b.fn) for b in blocks]
    size = sum(b.index.shape[0] * (j.n_instructions() + h.n_instructions())
               for b, (j, h) in zip(blocks, derivs, strict=True) if b.derivatives is None)
    given = any(b.derivatives is not None for b in blocks)
    # The symbol class is chosen at run time (MX for given derivatives or past the inline
    # limit), so typed as Any.
    X: Any = ca.MX if given or size > INLINE_LIMIT else ca.SX
    x, lam_f = X.sym("x", nx), X.sym("lam_f")
    g_parts, f = [], ca.dot(ca.DM(linear_cost), x)
    rows, cols, jvals, hrows, hcols, hvals = [], [], [], [], [], []
    lam_parts, n_g = [], 0
    for blk, (jac, hess) in zip(blocks, derivs, strict=True):
        items, nu = blk.index.shape
        m = blk.fn.size1_out(0)
        U = ca.reshape(x[blk.index.ravel().tolist()], nu, items)  # (nu, items)
        C = ca.DM(blk.consts.T)
        batched = blk.derivatives is not None
        gv, fv = (blk.fn if batched else blk.fn.map(items))(U, C)
        g_parts.append(ca.vec(gv))
        if not batched:
            f += ca.sum2(fv)
        lam = X.sym("lam", m, items)
        lam_parts.append(ca.vec(lam))
        # Jacobian: local (m, nu) blocks -> global rows n_g + k m + r, columns index[k, c]
        J = (jac if batched else jac.map(items))(U, C)
        r, c, k = _triplets(jac, items, nu, batched)
        rows.append(n_g + k * m + r)
        cols.append(blk.index[k, c])
        jvals.append(ca.vec(J.nz[:]) if J.nnz() else X(0, 1))
        # Lagrangian Hessian: local (nu, nu) blocks scattered to (index[k, r], index[k, c])
        H = (hess(U, C, lam_f, lam) if batched
             else hess.map(items)(U, C, ca.repmat(lam_f, 1, items), lam))
        r, c, k = _triplets(hess, items, nu, batched)
        hrows.append(blk.index[k, r])
        hcols.append(blk.index[k, c])
        hvals.append(ca.vec(H.nz[:]) if H.nnz() else X(0, 1))
        n_g += m * items
    g = ca.vertcat(*g_parts) if g_parts else X(0, 1)
    lam_g = ca.vertcat(*lam_parts) if lam_parts else X(0, 1)
    p = X.sym("p", 0)
    Jg = _scatter(X, rows, cols, jvals, n_g, nx)
    H = _scatter(X, hrows, hcols, hvals, nx, nx)
    H = ca.triu(H)
    return {
        "x": x, "f": f, "g": g, "keep": [b.keep for b in blocks if b.keep is not None],
        "jac_g": ca.Function("nlp_jac_g", [x, p], [g, Jg], ["x", "p"], ["g", "jac_g_x"]),
        "hess_lag": ca.Function("nlp_hess_l", [x, p, lam_f, lam_g], [H],
                                ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"]),
    }


def _triplets(fn: ca.Function, items: int, nu: int, batched: bool):
    """(row, local column, item) of the nonzeros of the items' local blocks, in the
    nonzero order of the mapped (or batched) output: a per-item Function's pattern is
    repeated for every item, a batched one's read whole."""
    r, c = (np.asarray(v, dtype=int) for v in fn.sparsity_out(0).get_triplet())
    if batched:
        return r, c % nu, c // nu
    return np.tile(r, items), np.tile(c, items), np.repeat(np.arange(items), len(r))


def _scatter(X, rows, cols, vals, n_rows: int, n_cols: int):
    """Sparse X = SX or MX (n_rows, n_cols) summing values at (row, col) triplets (duplicates
    add), via one constant sparse summation matrix (no per-entry Python work on X)."""
    if not rows:
        return X(n_rows, n_cols)
    r, c = np.concatenate(rows), np.concatenate(cols)
    v = ca.vertcat(*vals)
    key = c.astype(np.int64) * n_rows + r
    uniq, inverse = np.unique(key, return_inverse=True)  # sorted: column-major order
    # S[inverse[k], k] = 1: column k sends triplet k to its unique (row, col) entry
    S = ca.DM(ca.Sparsity.triplet(len(uniq), len(key), inverse.tolist(),
                                  list(range(len(key)))), 1.0)
    pattern = ca.Sparsity.triplet(n_rows, n_cols, (uniq % n_rows).tolist(),
                                  (uniq // n_rows).tolist())
    return X(pattern, S @ v)
