"""LGL pseudospectral baseline: exact spectral operators, and the thesis's point — with
constraints at the nodes only, the continuous path violates the clearance between nodes
(chapter 4, single integrator), where the Bernstein plan is certified for all t."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from planner.mission import load_mission
from planner.pseudospectral import (
    continuous_violations,
    lgl_differentiation,
    lgl_nodes,
    lgl_weights,
    solve_pseudospectral,
)

CH4 = Path(__file__).resolve().parents[1] / "scenarios" / "ch4_single_integrator.yaml"


@pytest.mark.parametrize("M", [1, 2, 5, 12])
def test_lgl_differentiation_is_exact_on_degree_m_polynomials(M):
    x = lgl_nodes(M)
    assert x[0] == -1.0 and x[-1] == 1.0 and np.all(np.diff(x) > 0)
    D = lgl_differentiation(x)
    rng = np.random.default_rng(M)
    p = np.polynomial.Polynomial(rng.normal(size=M + 1))
    np.testing.assert_allclose(D @ p(x), p.deriv()(x), atol=1e-9 * (1 + M**2))


@pytest.mark.parametrize("M", [2, 5, 12])
def test_lgl_quadrature_is_exact_to_degree_2m_minus_1(M):
    x, w = lgl_nodes(M), lgl_weights(lgl_nodes(M))
    rng = np.random.default_rng(M)
    p = np.polynomial.Polynomial(rng.normal(size=2 * M))
    exact = p.integ()(1.0) - p.integ()(-1.0)
    assert w @ p(x) == pytest.approx(exact, rel=1e-10, abs=1e-10)


@pytest.mark.parametrize("nodes", [5, 20, 100])
def test_pseudospectral_violates_clearance_between_nodes(nodes):
    m = load_mission(CH4)
    sol = solve_pseudospectral(m, nodes)
    assert sol.stats.success
    R = m.obstacles[0].radius + m.obstacle_clearance
    # at the nodes the clearance holds ...
    for ob in m.obstacles:
        at_nodes = np.linalg.norm(sol.positions[0] - np.asarray(ob.center)[:, None], axis=0)
        assert at_nodes.min() >= R - 1e-3
    # ... but the continuous interpolant cuts into it between nodes
    worst = continuous_violations(m, sol)
    assert worst["obstacle"] > 0.1
