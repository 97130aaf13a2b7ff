"""Spatial separation by the minimum distance inside the NLP (thesis sec. 3.4,
`solver.spatial_method: min_distance`, `planner.mindistance`).

The distance and its derivatives are checked against the certified branch and bound of
`planner.distance` (finite differences of the certified minimum), the NLP's separation
constraint count against N, and the plans by certification, dense sampling and the
inclusion of the hyperplane feasible set in the minimum-distance one.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from planner.bernstein import Bernstein
from planner.distance import spatial_distance
from planner.flat import FlatProblem, plan_mission
from planner.general import plan_mission_general
from planner.mindistance import distance_derivatives, minimisers
from planner.mission import load_mission

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def certified(p: np.ndarray, N: int, d: int = 2) -> float:
    """The certified minimum distance of the two curves stacked in p (module layout)."""
    n = d * (N + 1)
    A, B = p[:n].reshape(N + 1, d).T, p[n:].reshape(N + 1, d).T
    return spatial_distance(Bernstein(A), Bernstein(B), 1e-13).distance


def derivatives(A: np.ndarray, B: np.ndarray, order: int = 2):
    """(minimiser (2,), D, gradient, Hessian) of one pair through the batched functions."""
    t = minimisers(A[None], B[None])
    D, grad, hess = distance_derivatives(A[None], B[None], t, order)
    return t[0], D[0], (None if grad is None else grad[0]), (None if hess is None else hess[0])


def pair(kind: str, N: int = 5):
    """Two planar degree-N curves whose closest points are inside both (kind "inside"),
    at one end of the first ("end"), or at an end of each ("ends")."""
    x = np.linspace(0.0, 1.0, N + 1)
    if kind == "inside":  # an arch over a sagging curve: closest near both middles
        A = np.vstack([x, 0.6 - 0.8 * (x - 0.5) ** 2])
        B = np.vstack([x + 0.05, 1.2 + 0.9 * (x - 0.45) ** 2])
    elif kind == "end":  # b passes over a's end point
        A = np.vstack([x - 1.0, 0.1 * x])
        B = np.vstack([0.3 * np.cos(np.pi * x), 0.4 + 0.3 * np.sin(np.pi * x)])
    else:  # two curves leaving each other: closest at their starts
        A = np.vstack([-x, 0.2 * x**2])
        B = np.vstack([0.3 + x, 0.1 - 0.3 * x])
    return A, B


@pytest.mark.parametrize("kind", ["inside", "end", "ends"])
def test_gradient_and_hessian_are_those_of_the_certified_minimum(kind):
    A, B = pair(kind)
    N = A.shape[1] - 1
    t, D, grad, hess = derivatives(A, B)
    inside = (t > 0.0) & (t < 1.0)
    assert inside.sum() == {"inside": 2, "end": 1, "ends": 0}[kind]
    p = np.r_[A.T.ravel(), B.T.ravel()]
    assert D == pytest.approx(certified(p, N), abs=1e-12)
    h = 1e-6
    fd = np.array([(certified(p + h * e, N) - certified(p - h * e, N)) / (2 * h)
                   for e in np.eye(p.size)])
    np.testing.assert_allclose(grad, fd, atol=1e-7)

    def gradient(q):
        n = 2 * (N + 1)
        Aq, Bq = q[:n].reshape(N + 1, 2).T, q[n:].reshape(N + 1, 2).T
        return derivatives(Aq, Bq, 1)[2]

    fd2 = np.array([(gradient(p + h * e) - gradient(p - h * e)) / (2 * h)
                    for e in np.eye(p.size)])
    np.testing.assert_allclose(hess, fd2, atol=1e-5)
    np.testing.assert_allclose(hess, hess.T, atol=1e-12)


def test_minimisers_attain_the_certified_minimum_one_by_one_or_batched():
    rng = np.random.default_rng(7)
    A = rng.normal(size=(20, 2, 6))
    B = rng.normal(size=(20, 2, 6)) + np.array([[3.0], [0.0]])
    t = minimisers(A, B)
    D, grad, hess = distance_derivatives(A, B, t, 2)
    for k in range(20):
        res = spatial_distance(Bernstein(A[k]), Bernstein(B[k]), 1e-10)
        assert res.lower - 1e-12 <= D[k] <= res.upper + 1e-12
        tk, Dk, gk, Hk = derivatives(A[k], B[k])
        np.testing.assert_allclose(tk, t[k], atol=1e-12)
        np.testing.assert_allclose(gk, grad[k], atol=1e-12)
        np.testing.assert_allclose(Hk, hess[k], atol=1e-9)


def five(N: int, method: str, **solver):
    m = load_mission(SCENARIOS / "five_unicycles_spatial.yaml")
    return dataclasses.replace(m, order=N, solver=dataclasses.replace(
        m.solver, spatial_method=method, **solver))


@pytest.fixture(scope="module")
def planes():
    """five_unicycles_spatial separated by hyperplanes, from one start (the bent line)."""
    plan = plan_mission(five(5, "hyperplanes", starts=1))
    assert plan.certified
    return plan


def test_separation_constraints_do_not_grow_with_the_order():
    """One constraint per separation item whatever N (thesis sec. 3.4); the hyperplane
    transcription needs 2 (N+1) + 1 per item."""
    selection = {(0, 1): ((2, 2), (2, 3), (3, 3)), (1, 2): ((1, 1),), (2, 3): ((0, 0),)}
    counts = {}
    for N in (5, 9):
        for method in ("min_distance", "hyperplanes"):
            built = FlatProblem(five(N, method)).build(selection)
            counts[N, method] = built["n_separation"]
    assert counts[5, "min_distance"] == counts[9, "min_distance"] == 5
    assert counts[5, "hyperplanes"] == 5 * (2 * 6 + 1)
    assert counts[9, "hyperplanes"] == 5 * (2 * 10 + 1)


def dense_spatial_separation(plan, samples: int = 1501) -> float:
    Y = [c(np.linspace(c.t0, c.tf, samples)) for c in plan.curves]
    return min(np.linalg.norm(Y[a][:, :, None] - Y[b][:, None, :], axis=0).min()
               for a in range(len(Y)) for b in range(a + 1, len(Y)))


def test_min_distance_plan_certifies_and_is_no_slower_than_hyperplanes(planes):
    """A hyperplane-separated plan is feasible for the minimum-distance constraints (they
    are exact where hyperplanes are sufficient), so warm-started there the minimum-distance
    problem ends no later; it certifies, dense sampling agrees, with far fewer
    separation constraints."""
    exact = plan_mission(five(5, "min_distance"), warm_start=planes)
    assert exact.certified, [c.describe() for c in exact.failures()]
    assert exact.t_final <= planes.t_final * (1 + 1e-4)
    assert dense_spatial_separation(exact) >= exact.mission.separation.planned_distance - 1e-6
    assert exact.solver["n_separation_constraints"] < planes.solver["n_separation_constraints"]


def test_cold_min_distance_plan_certifies():
    plan = plan_mission(five(5, "min_distance", starts=1))
    assert plan.certified, [c.describe() for c in plan.failures()]
    assert dense_spatial_separation(plan) >= plan.mission.separation.planned_distance - 1e-6


def test_general_planner_min_distance_plan_certifies():
    """Problem 9 with the minimum-distance separation (the same blocks on its positions)."""
    plan = plan_mission_general(five(5, "min_distance", starts=1))
    assert plan.certified, [c.describe() for c in plan.failures()]
    assert dense_spatial_separation(plan) >= plan.mission.separation.planned_distance - 1e-6
    assert plan.solver["n_separation_constraints"] > 0


def test_min_distance_keeps_the_planned_distance_with_a_tracking_allowance():
    """With tracking allowance a the curves must keep E + 2 a (`planned_distance`): the
    minimum-distance constraints use it, not E (there the pair's separation is active)."""
    m = five(5, "min_distance", starts=1)
    m = dataclasses.replace(m, separation=dataclasses.replace(m.separation,
                                                              tracking_allowance=0.5))
    plan = plan_mission(m)
    assert plan.certified, [c.describe() for c in plan.failures()]
    assert dense_spatial_separation(plan) >= m.separation.distance + 1.0 - 1e-6
