"""Initial guesses: roadmap paths around obstacles (`planner.roadmap`) and the starts of a
cold plan (`planner.guess`).

Checked against geometry (the shortest path around a disc is two tangents and an arc),
against dense sampling of the returned paths and curves, and against the boundary
conditions every guess must meet exactly (P1, P6) — never against numbers from a run.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from end_conditions import assert_end_conditions

from planner import flat as flat_planner
from planner import roadmap
from planner.bernstein import Bernstein
from planner.certify import DEFAULT_TOL
from planner.flat import plan_mission
from planner.guess import clearance_regions, path_guess, starts
from planner.mission import load_mission, mission_from_dict
from scenarios.generate import circle_swap

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def around_disc(a: float, R: float) -> float:
    """Shortest path length from (-a, 0) to (a, 0) around a disc of radius R < a at the
    origin: two tangents sqrt(a^2 - R^2) and the arc between their tangent points."""
    return 2.0 * math.sqrt(a * a - R * R) + R * (math.pi - 2.0 * math.acos(R / a))


def sampled_clearance(points: np.ndarray, center, samples: int = 2001) -> float:
    """Least distance from `center` to the polyline `points` (m, 2), densely sampled."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.r_[0.0, np.cumsum(seg)]
    s = np.linspace(0.0, arc[-1], samples)
    xy = np.stack([np.interp(s, arc, points[:, i]) for i in range(2)], axis=1)
    return float(np.linalg.norm(xy - np.asarray(center)[:2], axis=1).min())


def test_two_classes_around_one_disc_are_left_and_right_and_near_the_tangent_path():
    a, R = 100.0, 30.0
    reg = roadmap.region(np.zeros((1, 2)), R)
    paths = roadmap.homotopy_paths([-a, 0.0], [a, 0.0], [reg], 4)
    assert len(paths) >= 2
    left, right = paths[0], paths[1]
    assert left.signature != right.signature
    assert {np.sign(p.points[1:-1, 1]).mean() for p in (left, right)} == {-1.0, 1.0}
    # around a polygon between the discs of its apothem and of its circumradius
    grown = R * (1.0 + roadmap.MARGIN)
    for p in (left, right):
        assert around_disc(a, grown) - 1e-9 <= p.length
        assert p.length <= around_disc(a, grown / math.cos(math.pi / roadmap.SIDES)) + 1e-9
        assert sampled_clearance(p.points, (0.0, 0.0)) >= R
        assert math.isclose(p.length, np.linalg.norm(np.diff(p.points, axis=0), axis=1).sum())
    assert left.length == pytest.approx(right.length, rel=1e-9)  # mirror images


def test_ch4_roadmap_paths_clear_every_obstacle_in_distinct_classes_shortest_first():
    m = load_mission(SCENARIOS / "ch4_single_integrator.yaml")
    v = m.vehicles[0]
    paths = roadmap.homotopy_paths(v.start, v.goal, clearance_regions(m), 8)
    assert len(paths) == 8
    assert len({p.signature for p in paths}) == len(paths)
    lengths = [p.length for p in paths]
    assert lengths == sorted(lengths)
    assert lengths[0] >= math.dist(v.start, v.goal)
    for p in paths:
        np.testing.assert_allclose(p.points[[0, -1]], [v.start, v.goal])
        for ob in m.obstacles:
            assert sampled_clearance(p.points, ob.center) >= ob.radius + m.obstacle_clearance


def test_open_space_has_one_straight_class():
    (only,) = roadmap.homotopy_paths([0.0, 0.0], [10.0, 5.0], [], 8)
    assert only.points.shape == (2, 2) and only.length == pytest.approx(math.hypot(10, 5))


def test_polyline_distance_is_zero_when_crossing_and_the_gap_otherwise():
    a = np.array([[0.0, 0.0], [10.0, 0.0]])
    assert roadmap.polyline_distance(a, np.array([[5.0, -1.0], [5.0, 1.0]])) == 0.0
    assert roadmap.polyline_distance(a, np.array([[0.0, 3.0], [4.0, 2.0], [9.0, 4.0]])) \
        == pytest.approx(2.0)


def assert_meets_boundary_conditions(m, k: int, cp: np.ndarray, t_guess: float) -> None:
    assert_end_conditions(m, k, Bernstein(cp, 0.0, t_guess + m.arrival_offsets()[k]),
                          atol=1e-9)


@pytest.mark.parametrize("name", ["ch4_single_integrator", "five_unicycles_spatial",
                                  "cluttered_3", "warehouse_3"])
def test_every_start_meets_the_boundary_conditions_and_starts_differ(name):
    m = load_mission(SCENARIOS / f"{name}.yaml")
    out = starts(m, 8)
    assert len(out) == 8
    assert len({s.label for s in out}) == len(out)
    for s in out:
        for k, cp in enumerate(s.curves):
            assert cp.shape == (m.dim, m.order + 1)
            assert_meets_boundary_conditions(m, k, cp, s.t_guess)
    for i, s in enumerate(out):
        for o in out[:i]:
            assert any(not np.allclose(a, b) for a, b in zip(s.curves, o.curves, strict=True))


def test_path_guess_takes_the_side_of_its_path():
    """A degree-7 curve fitted to each class's path around a disc on the start-goal line
    passes the disc on that side, where the straight line goes through its centre; a
    least-squares fit cuts the path's corners, so it keeps most, not all, of the radius."""
    m = mission_from_dict({
        "name": "one_disc", "dynamics": {"model": "integrator", "dim": 2, "order": 1},
        "limits": {"v_max": 10.0}, "order": 7,
        "obstacles": [{"center": [50.0, 0.0], "radius": 10.0}],
        "vehicles": [{"id": 1, "start": [0.0, 0.0], "goal": [100.0, 0.0],
                      "start_velocity": [10.0, 0.0], "goal_velocity": [10.0, 0.0]}]})
    line = np.column_stack([np.linspace(0.0, 100.0, 8), np.zeros(8)]).T
    paths = roadmap.homotopy_paths([0.0, 0.0], [100.0, 0.0], clearance_regions(m), 2)
    tau = np.linspace(0.0, 1.0, 2001)
    for p in paths:
        cp = path_guess(m, 0, line, p.points)
        np.testing.assert_allclose(cp[:, [0, 1, -2, -1]], line[:, [0, 1, -2, -1]])
        y = Bernstein(cp)(tau)
        side = np.sign(p.points[1:-1, 1].mean())
        mid = np.abs(y[0] - 50.0) < 10.0
        assert np.all(side * y[1, mid] > 0.0)
        assert np.linalg.norm(y - np.array([[50.0], [0.0]]), axis=0).min() >= 0.9 * 10.0


def test_multi_start_only_where_obstacles_stand_in_the_way():
    """Open space keeps the single bent-line start (no extra cost on easy missions); ch4's
    obstacles on the line get the roadmap starts."""
    swap = plan_mission(mission_from_dict(circle_swap(2)))
    assert swap.solver["starts"] == 1 and swap.solver["start"].startswith("line")
    m = load_mission(SCENARIOS / "ch4_single_integrator.yaml")
    assert len(starts(m, 3)) == 3
    assert all(s.label.startswith("roadmap") for s in starts(m, 3))


def test_convex_hull_is_qhulls_counter_clockwise_and_refuses_no_area():
    from scipy.spatial import ConvexHull

    rng = np.random.default_rng(7)
    grid = np.array([[x, y] for x in range(4) for y in range(3)], dtype=float)  # collinear
    octagon = roadmap._unit_polygon(roadmap.SIDES)
    sets = [rng.normal(size=(n, 2)) * 50.0 for n in (3, 4, 10, 200)]
    sets += [grid, np.vstack([grid, grid]), octagon, np.vstack([octagon, [[0.0, 0.0]]])]
    for pts in sets:
        hull = roadmap.convex_hull(pts)
        want = pts[ConvexHull(pts).vertices]
        assert sorted(map(tuple, hull.tolist())) == sorted(map(tuple, want.tolist()))
        x, y = hull.T
        area2 = float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
        assert area2 == pytest.approx(2.0 * ConvexHull(pts).volume, rel=1e-12)  # ccw: > 0
    for flat in (np.zeros((1, 2)), np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])):
        with pytest.raises(ValueError, match="span no area"):
            roadmap.convex_hull(flat)


def test_forked_starts_give_the_sequential_plan(monkeypatch):
    """Starts solved in a forked process (`flat.PARALLEL_MIN_S` 0: always) return the
    results of solving them here: same kept start, t_f, iterations over all starts."""
    m = load_mission(SCENARIOS / "ch4_single_integrator.yaml")
    monkeypatch.setattr(flat_planner, "PARALLEL_MIN_S", math.inf)
    here = plan_mission(m)
    monkeypatch.setattr(flat_planner, "PARALLEL_MIN_S", 0.0)
    monkeypatch.setattr(flat_planner, "spare_cores", lambda: 1)  # however loaded the machine
    forks = []

    def counted(*args):
        forks.append(args)
        return solve_forked(*args)

    solve_forked = flat_planner._forked
    monkeypatch.setattr(flat_planner, "_forked", counted)
    forked = plan_mission(m)
    assert len(forks) == 1  # the two further starts went to the forked worker and here
    assert forked.certified and here.certified
    assert forked.solver["start"] == here.solver["start"]
    assert forked.solver["starts"] == here.solver["starts"] == 3
    assert forked.solver["iterations"] == here.solver["iterations"]
    assert forked.t_final == pytest.approx(here.t_final, rel=1e-9)


def test_a_start_that_cannot_beat_the_incumbent_ends_after_its_first_round():
    """Rounds only add constraints: once a round's objective is no lower than the best
    certified one, the start stops there (and without an incumbent it goes on)."""
    m = load_mission(SCENARIOS / "five_unicycles_spatial.yaml")
    problem = flat_planner.FlatProblem(m)
    calls: list[float] = []

    def solve(selection, guess, t_guess, warm):
        sol = problem.solve(selection, guess, t_guess, None, warm=warm)
        calls.append(sol.stats.objective)
        return sol

    start = next(s for s in starts(m, 3) if s.label == "roadmap 1")
    rounds = flat_planner._rounds(m, solve, start, False, DEFAULT_TOL)[-1]
    assert rounds >= 2 and len(calls) == rounds  # it fails certification after round 1
    first = calls[0]
    calls.clear()
    assert flat_planner._rounds(m, solve, start, False, DEFAULT_TOL, incumbent=first)[-1] == 1
    assert calls == [pytest.approx(first)]
