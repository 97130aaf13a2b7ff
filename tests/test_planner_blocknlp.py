"""Block-assembled exact derivatives equal CasADi's whole-problem AD (planner.blocknlp)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from planner import blocknlp
from planner.blocknlp import Block, build


@pytest.mark.parametrize("symbolic", ["SX", "MX"])
@pytest.mark.parametrize("seed", range(3))
def test_block_jacobian_and_hessian_match_plain_ad(seed, symbolic, monkeypatch):
    """Inlined (SX) and called (MX, for large blocks) assemblies are both exact."""
    if symbolic == "MX":
        monkeypatch.setattr(blocknlp, "INLINE_LIMIT", 0)
    rng = np.random.default_rng(seed)
    u, c = ca.SX.sym("u", 3), ca.SX.sym("c", 2)
    g = ca.vertcat(u[0] * u[1] - c[0], ca.sin(u[2]) * u[0] ** 2 + c[1], u[1] ** 3)
    fn = ca.Function("f", [u, c], [g, u[0] ** 2 * u[2] + c[0] * u[1]])
    vg = ca.Function("v", [u, c], [u[:2] ** 2 - c, ca.exp(u[2])])
    nx = 6
    # repeated indices make blocks overlap, so scattered entries must add up
    idx = rng.integers(0, nx, size=(5, 3))
    idx2 = rng.integers(0, nx, size=(4, 3))
    blocks = [Block(fn, idx, rng.normal(size=(5, 2))), Block(vg, idx2, rng.normal(size=(4, 2)))]
    cost = rng.normal(size=nx)
    nlp = build(nx, blocks, cost)
    x = nlp["x"]
    X = getattr(ca, symbolic)
    assert isinstance(x, X)
    lam_f, lam_g = X.sym("lf"), X.sym("lg", nlp["g"].shape[0])
    J_ref = ca.Function("j", [x], [ca.jacobian(nlp["g"], x)])
    H_ref = ca.Function("h", [x, lam_f, lam_g],
                        [ca.triu(ca.hessian(lam_f * nlp["f"] + ca.dot(lam_g, nlp["g"]), x)[0])])
    xv, lv = rng.normal(size=nx), rng.normal(size=nlp["g"].shape[0])
    g_val, J = nlp["jac_g"](xv, [])
    np.testing.assert_allclose(np.array(J), np.array(J_ref(xv)), atol=1e-12)
    np.testing.assert_allclose(np.array(g_val).ravel(),
                               np.array(ca.Function("g", [x], [nlp["g"]])(xv)).ravel())
    H = nlp["hess_lag"](xv, [], 0.7, lv)
    np.testing.assert_allclose(np.array(H), np.array(H_ref(xv, 0.7, lv)), atol=1e-12)


def test_sparse_dm_keeps_every_entry_and_only_those_above_1e_15_in_column_major_order():
    from planner.constraints import sparse_dm

    rng = np.random.default_rng(3)
    for shape in [(1, 1), (3, 5), (7, 2), (12, 12), (0, 3)]:
        m = rng.normal(size=shape) * (rng.random(shape) < 0.4)
        if m.size:
            m.flat[0] = 1e-16  # below the threshold: a structural zero
        dm = sparse_dm(m)
        kept = np.abs(m) >= 1e-15
        assert dm.shape == shape and dm.nnz() == int(kept.sum())
        np.testing.assert_array_equal(np.array(ca.densify(dm)), np.where(kept, m, 0.0))
        rows, cols = dm.sparsity().get_triplet()
        assert [(c, r) for r, c in zip(rows, cols, strict=True)] == sorted(
            zip(*np.nonzero(kept.T), strict=True))
    with pytest.raises(ValueError, match="2-D"):
        sparse_dm(np.ones(3))
