"""Convex polytope obstacles: separating hyperplanes on the control points keep the
clearance for every t (flat and general planners), certified by GJK on the hull."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from planner import solve
from planner.certify import certify_curves
from planner.distance import Polytope, curve_obstacle_distance
from planner.mission import load_mission, mission_from_dict

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def corridor(method: str = "flat", pieces: int = 8, **over):
    """One vehicle from (0, 0) to (16, 0) with a box across the straight line: a double
    integrator (flat planner) or a single integrator (general planner, Problem 9)."""
    data = {
        "name": "box_in_the_way",
        "dynamics": {"model": "integrator", "dim": 2, "order": 2},
        "limits": {"v_max": 5.0, "a_max": 3.0},
        "obstacle_clearance": 0.5,
        "obstacles": [{"box": {"min": [6.0, -1.0], "max": [9.0, 2.0]}}],
        "order": 7,
        "solver": {"method": method, "obstacle_pieces": pieces},
        "vehicles": [{"id": 1, "start": [0.0, 0.0], "goal": [16.0, 0.0],
                      "start_velocity": [0.0, 0.0], "goal_velocity": [0.0, 0.0]}],
    }
    if method == "general":
        data.update(dynamics={"model": "integrator", "dim": 2, "order": 1},
                    limits={"v_max": 5.0},
                    vehicles=[{"id": 1, "start": [0.0, 0.0], "goal": [16.0, 0.0]}])
    data.update(over)
    return mission_from_dict(data)


def sampled_clearance(plan, poly) -> float:
    c = plan.curves[0]
    pts = c(np.linspace(c.t0, c.tf, 4001)).T
    inside = np.all((pts >= np.min(poly, 0)) & (pts <= np.max(poly, 0)), axis=1)
    assert not inside.any()
    return min(curve_obstacle_distance(c, Polytope(poly)).distance, np.inf)


@pytest.mark.parametrize("method", ["flat", "general"])
def test_a_box_across_the_line_is_avoided_by_the_clearance(method):
    m = corridor(method)
    plan = solve.plan(m)
    assert plan.certified, "\n".join(c.describe() for c in plan.failures())
    (cert,) = [c for c in plan.certificates if c.subject == "vehicle 1 / polytope 0"]
    assert cert.margin >= -1e-6
    free = solve.plan(corridor(method, obstacles=[], obstacle_clearance=0.0))
    # the obstacle-free optimum goes through the box: certification must say so
    (bad,) = [c for c in certify_curves(m, free.curves, pairs=False) if c.kind == "obstacle"]
    assert not bad.ok and bad.margin == pytest.approx(-0.5)  # distance 0: it enters the box
    assert sampled_clearance(plan, m.polytopes[0].vertex_array().T) >= 0.5 - 1e-6


@pytest.mark.parametrize("method", ["flat", "general"])
def test_more_pieces_are_less_conservative(method):
    """The hull of a shorter piece is tighter (P3): with more pieces the detour shrinks
    towards the clearance itself and t_f does not grow."""
    coarse, fine = (solve.plan(corridor(method, pieces=K)) for K in (2, 16))
    clear = [min(c.lower for c in p.certificates if "polytope" in c.subject)
             for p in (coarse, fine)]
    assert coarse.certified and fine.certified
    assert fine.t_final <= coarse.t_final + 1e-6
    assert clear[1] < clear[0] and clear[1] == pytest.approx(0.5, abs=0.02)


def test_warehouse_3_scenario_is_certified_with_active_clearance():
    m = load_mission(SCENARIOS / "warehouse_3.yaml")
    assert len(m.polytopes) == 5 and not m.obstacles
    plan = solve.plan(m)
    assert plan.certified, "\n".join(c.describe() for c in plan.failures())
    margins = [c.margin for c in plan.certificates if "polytope" in c.subject]
    assert len(margins) == 3 * 5 and min(margins) >= -1e-6
    assert min(margins) < 0.1  # some obstacle shapes the optimum


def test_a_start_inside_the_clearance_is_refused():
    m = corridor(vehicles=[{"id": 1, "start": [5.8, 0.0], "goal": [16.0, 0.0]}])
    with pytest.raises(ValueError, match=r"vehicles\[0\]\.start: within the clearance of "
                                         r"polytope obstacle 0 \(short by 0\.3 m\)"):
        solve.plan(m)
