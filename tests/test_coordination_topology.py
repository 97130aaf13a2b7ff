"""Topology, Q_n (Remark 4), the QoS estimate μ̂ (Assumption 1), λ_cd (6.8), link models."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from coordination.topology import (
    AllToAll,
    QosEstimator,
    RandomGraphs,
    RandomLoss,
    RangeLimited,
    Switching,
    adjacency_from_neighbours,
    is_connected,
    lambda_cd,
    lambda_cd_max,
    laplacian,
    path_edges,
    q_matrix,
    ring,
)


@pytest.mark.parametrize("n", [2, 3, 8, 31])
def test_q_matrix_satisfies_remark_4(n):
    q = q_matrix(n)
    assert q.shape == (n - 1, n)
    np.testing.assert_allclose(q @ np.ones(n), 0.0, atol=1e-12)
    np.testing.assert_allclose(q @ q.T, np.eye(n - 1), atol=1e-12)
    np.testing.assert_allclose(q.T @ q, np.eye(n) - np.ones((n, n)) / n, atol=1e-12)


def test_laplacian_from_neighbour_sets():
    adj = adjacency_from_neighbours(4, [{1, 2}, {0}, {0, 3}, {2}])
    lap = laplacian(adj)
    np.testing.assert_allclose(lap.sum(axis=1), 0.0)
    xi = np.array([1.0, 2.0, 4.0, 8.0])
    np.testing.assert_allclose(lap @ xi, [(1 - 2) + (1 - 4), 2 - 1, (4 - 1) + (4 - 8), 8 - 4])
    with pytest.raises(ValueError, match=r"neighbours\[1\]"):
        adjacency_from_neighbours(2, [{1}, {5}])
    with pytest.raises(ValueError, match="adjacency"):
        laplacian(np.ones((2, 3)))


@settings(max_examples=40, deadline=None)
@given(n=st.integers(3, 12), p=st.floats(0.1, 0.9), seed=st.integers(0, 2**31 - 1))
def test_mu_hat_of_a_fixed_graph_is_its_algebraic_connectivity_over_n(n, p, seed):
    """For constant undirected L, (1/nT)∫QLQᵀ = QLQᵀ/n whose λ_min is λ₂(L)/n."""
    rng = np.random.default_rng(seed)
    upper = np.triu(rng.random((n, n)) < p, 1)
    adj = upper | upper.T
    qos = QosEstimator(n, window_s=1.0)
    for k in range(30):
        qos.update(0.1 * k, adj)
    lam2 = np.sort(np.linalg.eigvalsh(laplacian(adj)))[1]
    assert qos.mu_hat() == pytest.approx(lam2 / n, abs=1e-9)
    assert (qos.mu_hat() > 1e-9) == is_connected(adj)


def test_complete_graph_has_unit_qos():
    qos = QosEstimator(8, 1.0)
    for k in range(11):
        qos.update(0.1 * k, AllToAll().adjacency(0.0, np.zeros((8, 3)), None))
    assert qos.mu_hat() == pytest.approx(1.0)


def test_graph_disconnected_at_every_instant_is_connected_in_the_integral_sense():
    """Remark 6: each graph holds one edge, yet over one cycle μ̂ > 0."""
    n, dwell = 6, 0.1
    links = Switching(path_edges(n), dwell)
    qos = QosEstimator(n, window_s=links.period_s)
    rng = np.random.default_rng(0)
    p = np.zeros((n, 3))
    for k in range(200):
        adj = links.adjacency(k * 0.01, p, rng)
        assert not is_connected(adj)
        qos.update(k * 0.01, adj)
    lam2_path = 2.0 * (1.0 - np.cos(np.pi / n))  # λ₂ of the union (a path graph)
    # the window average is L_path/(n−1) (each edge active 1/(n−1) of the time)
    assert qos.mu_hat() == pytest.approx(lam2_path / (n - 1) / n, rel=1e-6)


def test_window_forgets_old_graphs():
    qos = QosEstimator(4, window_s=0.5)
    full = ~np.eye(4, dtype=bool)
    empty = np.zeros((4, 4), dtype=bool)
    for k in range(100):
        qos.update(0.01 * k, full)
    for k in range(100, 160):
        qos.update(0.01 * k, empty)
    assert qos.mu_hat() == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="decrease"):
        qos.update(0.0, empty)


def test_lambda_cd_is_6_8_as_printed():
    """(6.8): λ_cd = (a/b) n μ δ_λ̄ / (T (1 + (a/b) n T)²), i.e. δ_λ̄ λ̄_cd of Appendix B.4.1.
    By hand for a = 1.5, b = 3.6, n = 8, μ = 0.5, T = 2 s, δ_λ̄ = 0.9: a/b = 5/12,
    (a/b) n T = 20/3, so λ_cd = (5/12 · 8 · 0.5 · 0.9 / 2) / (23/3)² = 0.75 · 9/529."""
    assert lambda_cd(1.5, 3.6, 0.5, 2.0, 8, delta_lambda=0.9) == pytest.approx(0.75 * 9 / 529)
    # linear in δ_λ̄ and in μ; at T = 1 s the 1/T factor is invisible
    one = lambda_cd(1.5, 3.6, 0.5, 1.0, 8, delta_lambda=0.5)
    assert lambda_cd(1.5, 3.6, 0.5, 1.0, 8, delta_lambda=0.25) == pytest.approx(one / 2)
    assert lambda_cd(1.5, 3.6, 0.25, 1.0, 8, delta_lambda=0.5) == pytest.approx(one / 2)
    assert lambda_cd(1.5, 3.6, 0.0, 1.0, 8, delta_lambda=0.5) == 0.0
    for bad in (0.0, 1.0):
        with pytest.raises(ValueError, match="delta_lambda"):
            lambda_cd(1.5, 3.6, 0.5, 1.0, 8, delta_lambda=bad)
    with pytest.raises(ValueError, match="mu"):
        lambda_cd(1.5, 3.6, -0.1, 1.0, 8, delta_lambda=0.5)


@pytest.mark.parametrize("window", [0.5, 1.0, 2.0])
def test_lambda_cd_is_best_at_remark_13_ratio(window):
    """Remark 13: λ_cd peaks at a/b = 1/(nT) with value μ δ_λ̄ / (4 T²)."""
    n, mu, b, delta = 8, 0.6, 3.0, 0.7
    ratios = np.linspace(0.002, 1.0, 5000)
    rates = [lambda_cd(r * b, b, mu, window, n, delta_lambda=delta) for r in ratios]
    best = ratios[int(np.argmax(rates))]
    assert best == pytest.approx(1.0 / (n * window), rel=0.02)
    assert max(rates) == pytest.approx(mu * delta / (4 * window**2), rel=1e-3)
    assert lambda_cd_max(mu, window, delta_lambda=delta) == pytest.approx(
        lambda_cd(b / (n * window), b, mu, window, n, delta_lambda=delta))


def test_link_models():
    rng = np.random.default_rng(1)
    p = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [25.0, 0.0, 0.0]])
    adj = RangeLimited(20.0).adjacency(0.0, p, rng)
    np.testing.assert_array_equal(adj, [[0, 1, 0], [1, 0, 1], [0, 1, 0]])
    # §6.3.2: "only if ‖p_i − p_j‖ ≤ 20 m" — exactly 20 m apart is a link
    edge = np.array([[-20.0, -20.0, 10.0], [0.0, -20.0, 10.0], [20.0, -20.0, 10.0]])
    np.testing.assert_array_equal(RangeLimited(20.0).adjacency(0.0, edge, rng),
                                  [[0, 1, 0], [1, 0, 1], [0, 1, 0]])
    lossy = RandomLoss(AllToAll(), 0.3)
    kept = np.mean([lossy.adjacency(0.0, np.zeros((10, 3)), rng).sum() / 90 for _ in range(200)])
    assert kept == pytest.approx(0.7, abs=0.02)
    graphs = RandomGraphs(n=6, p_edge=0.4, dwell_s=0.2, seed=5)
    a1 = graphs.adjacency(0.05, np.zeros((6, 3)), rng)
    np.testing.assert_array_equal(a1, graphs.adjacency(0.15, np.zeros((6, 3)), rng))
    np.testing.assert_array_equal(a1, a1.T)
    assert is_connected(ring(5)) and not is_connected(np.zeros((3, 3)))
