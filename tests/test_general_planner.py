"""General Bernstein planner (thesis chapter 4, Problem 9): states and inputs as Bernstein
polynomials, dynamics imposed at the N+1 nodes within N^(-delta_P), certified positions."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from planner import solve
from planner.flat import plan_mission, time_lower_bound
from planner.general import plan_mission_general, solve_general
from planner.mission import load_mission, mission_from_dict

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def load(name: str, **changes):
    data = load_mission(SCENARIOS / f"{name}.yaml").to_dict()
    data.update(changes)
    return mission_from_dict(data)


def assert_certified(plan):
    assert plan.certified, "\n".join(c.describe() for c in plan.failures())


def unicycle_residual(state, inp, t):
    """||x' - (V cos psi, V sin psi, omega)|| (eq. 4.13) written out independently."""
    x, dx, u = state(t), state.diff()(t), inp(t)
    f = np.vstack([u[0] * np.cos(x[2]), u[0] * np.sin(x[2]), u[1]])
    return np.linalg.norm(dx - f, axis=0)


@pytest.fixture(scope="module")
def ch4():
    return load("ch4_single_integrator")


@pytest.fixture(scope="module")
def ch4_general(ch4):
    return plan_mission_general(ch4)


@pytest.fixture(scope="module")
def five():
    return load("five_unicycles_temporal")


@pytest.fixture(scope="module")
def five_solution(five):
    return solve_general(five)


def test_ch4_general_certified_and_agrees_with_flat(ch4, ch4_general):
    assert_certified(ch4_general)
    assert ch4_general.solver["success"] and ch4_general.solver["method"] == "general"
    assert min(c.lower for c in ch4_general.certificates if c.kind == "obstacle") >= 50.0
    assert ch4_general.t_final >= time_lower_bound(ch4)
    # For the single integrator u = x' / t_f elevated (P4) satisfies the dynamics exactly,
    # so Problem 9 and Problem 7 share the position feasible set: started in the same
    # basin, both planners reach the same minimum time within a few %.
    flat_there = plan_mission(ch4, warm_start=ch4_general)
    assert_certified(flat_there)
    assert abs(flat_there.t_final - ch4_general.t_final) <= 0.02 * flat_there.t_final
    flat = plan_mission(ch4)
    general_there = plan_mission_general(ch4, warm_start=flat)
    assert_certified(general_there)
    assert abs(general_there.t_final - flat.t_final) <= 0.02 * flat.t_final


def test_ch4_residual_bound_tightens_with_delta_p(ch4, ch4_general):
    N = ch4.order
    assert ch4_general.solver["dynamics_bound"] == pytest.approx(N ** -0.5)
    tight = solve_general(ch4, delta_p=1.5)
    assert tight.stats.success and tight.bound == pytest.approx(N ** -1.5)
    # at the nodes the single-integrator residual is ||x' - u|| (f = u)
    for x, u in zip(tight.states, tight.inputs, strict=True):
        t = np.linspace(0.0, x.tf, N + 1)
        assert np.linalg.norm(x.diff()(t) - u(t), axis=0).max() <= tight.bound * (1 + 1e-6)
        # input speed bounds hold for all t: imposed on the coefficients of ||u||^2 split
        # into solver.subdivisions = 2 pieces (P3), whose hulls bound it (P2)
        assert ch4.solver.subdivisions == 2
        for piece in u.norm_sq().split(0.5 * (u.t0 + u.tf)):
            lo, hi = piece.hull_bounds()
            assert lo[0] >= 15.0**2 * (1 - 1e-6) and hi[0] <= 32.0**2 * (1 + 1e-6)


def test_five_unicycles_plan_and_certify(five):
    plan = plan_mission_general(five)
    assert_certified(plan)
    kinds = {c.kind for c in plan.certificates}
    assert {"turn_rate", "speed_min", "speed_max", "obstacle", "temporal", "dynamics"} <= kinds
    assert min(c.lower for c in plan.certificates if c.kind == "temporal") >= 50.0
    stats = plan.solver
    assert stats["dynamics_residual_nodes"] <= stats["dynamics_bound"] * (1 + 1e-6)
    # the dense grid contains the nodes, so it can only see a larger residual
    assert stats["dynamics_residual_max"] >= stats["dynamics_residual_nodes"]
    json.dumps(plan.to_dict(), allow_nan=False)


def test_five_unicycles_spatial_certified():
    plan = plan_mission_general(load("five_unicycles_spatial"))
    assert_certified(plan)
    spatial = [c for c in plan.certificates if c.kind == "spatial"]
    assert len(spatial) == 10 and min(c.lower for c in spatial) >= 50.0


def test_five_unicycles_node_residual_inputs_and_boundaries(five, five_solution):
    sol = five_solution
    N = five.order
    assert sol.stats.success
    assert sol.bound == pytest.approx(N ** -0.5)
    worst_nodes = 0.0
    for v, x, u in zip(five.vehicles, sol.states, sol.inputs, strict=True):
        nodes = np.linspace(0.0, x.tf, N + 1)
        worst_nodes = max(worst_nodes, unicycle_residual(x, u, nodes).max())
        # V and omega bounds on coefficients => for all t (convex hull, P2); the slack is
        # IPOPT's relative bound relaxation (bound_relax_factor 1e-8 of the scaled bound)
        assert u.cpts[0].min() >= 15.0 * (1 - 1e-6) and u.cpts[0].max() <= 32.0 * (1 + 1e-6)
        assert np.abs(u.cpts[1]).max() <= 0.3 * (1 + 1e-6)
        # boundary conditions on end coefficients: position, heading east, speed 20 m/s
        np.testing.assert_allclose(x.start[:2], v.start, atol=1e-9)
        np.testing.assert_allclose(x.end[:2], v.goal, atol=1e-6)
        np.testing.assert_allclose([x.start[2], x.end[2], u.start[0], u.end[0]],
                                   [0.0, 0.0, 20.0, 20.0], atol=1e-7)
    assert worst_nodes <= sol.bound * (1 + 1e-6)
    assert worst_nodes == pytest.approx(sol.residual_nodes, rel=1e-9)


def test_double_integrator_velocity_state():
    m = mission_from_dict({
        "name": "double", "dynamics": {"model": "integrator", "dim": 2, "order": 2},
        "limits": {"v_max": 10.0, "a_max": 2.0}, "order": 6,
        "obstacles": [{"center": [50.0, 2.0], "radius": 10.0}],
        "vehicles": [{"id": 1, "start": [0.0, 0.0], "goal": [100.0, 0.0],
                      "start_velocity": [0.0, 0.0], "goal_velocity": [0.0, 0.0]}]})
    plan = plan_mission_general(m)
    assert_certified(plan)
    assert {"speed_max", "accel_max", "obstacle"} <= {c.kind for c in plan.certificates}
    sol = solve_general(m, warm_start=plan)
    x, a = sol.states[0], sol.inputs[0]
    np.testing.assert_allclose(x.start[2:], 0.0, atol=1e-9)  # rest-to-rest: v state pinned
    np.testing.assert_allclose(x.end[2:], 0.0, atol=1e-9)
    nodes = np.linspace(0.0, x.tf, m.order + 1)
    f = np.vstack([x(nodes)[2:], a(nodes)])  # f = (v, a)
    assert np.linalg.norm(x.diff()(nodes) - f, axis=0).max() <= sol.bound * (1 + 1e-6)
    # from rest to rest over 100 m with |a| <= 2: bang-bang time 2 sqrt(100 / 2)
    assert sol.t_final >= 2.0 * math.sqrt(50.0)


def test_progress_reports_iterations(ch4):
    seen = []
    solve_general(ch4, progress=lambda k, f, viol: seen.append((k, f, viol)))
    assert seen and [s[0] for s in seen] == list(range(len(seen)))
    assert all(math.isfinite(f) and v >= 0.0 for _, f, v in seen)


@pytest.mark.parametrize(("mission", "kwargs", "field"), [
    ("ch4_single_integrator", {"delta_p": 0.0}, "delta_p"),
    ("ch4_single_integrator", {"delta_p": math.nan}, "delta_p"),
])
def test_bad_input_names_the_field(mission, kwargs, field):
    with pytest.raises(ValueError, match=field):
        plan_mission_general(load(mission), **kwargs)


def test_bad_model_and_boundary_speed_name_the_field(ch4, five, ch4_general):
    with pytest.raises(ValueError, match="dynamics.model"):
        plan_mission_general(mission_from_dict(
            {**ch4.to_dict(), "dynamics": {"model": "multirotor"}, "altitude": 10.0,
             "obstacles": []}))
    data = five.to_dict()
    data["vehicles"][2]["start_velocity"] = [40.0, 0.0]
    with pytest.raises(ValueError, match=r"vehicles\[2\]\.start_velocity"):
        plan_mission_general(mission_from_dict(data))
    ch4_data = ch4.to_dict()
    ch4_data["vehicles"][0]["goal_velocity"] = [10.0, 0.0]  # below v_min = 15 m/s
    with pytest.raises(ValueError, match=r"vehicles\[0\]\.goal_velocity"):
        plan_mission_general(mission_from_dict(ch4_data))
    with pytest.raises(ValueError, match="warm_start"):
        plan_mission_general(five, warm_start=ch4_general)


def test_fixed_time_minimum_energy_double_integrator():
    """Fixed t_f, energy cost (int ||a||^2 dt): rest to rest over 100 m in 20 s. The
    minimum-energy profile is the cubic with peak |a| = 6 D / t_f^2 = 1.5 m/s^2 < a_max."""
    m = mission_from_dict({
        "name": "energy", "dynamics": {"model": "integrator", "dim": 2, "order": 2},
        "limits": {"a_max": 2.0}, "order": 5, "timing": {"kind": "fixed", "t_final": 20.0},
        "cost": {"time": 0.0, "energy": 1.0},
        "vehicles": [{"id": 1, "start": [0.0, 0.0], "goal": [100.0, 0.0],
                      "start_velocity": [0.0, 0.0], "goal_velocity": [0.0, 0.0]}]})
    plan = plan_mission_general(m)
    assert_certified(plan)
    assert plan.solver["success"]
    assert plan.t_final == pytest.approx(20.0)
    t = np.linspace(0.0, 20.0, 41)
    s = plan.sample(1, t)
    cubic = 100.0 * (3 * (t / 20.0) ** 2 - 2 * (t / 20.0) ** 3)
    # dynamics only within N^(-1/2) at the nodes: the path matches the cubic to a few m
    assert np.abs(s.p_enu[0] - cubic).max() <= 5.0
    assert np.abs(s.p_enu[1]).max() <= 1.0


def test_missed_dynamics_is_not_certified(five):
    """A solve stopped after 2 iterations leaves the unicycle node residual above
    N^(-delta_P) (the guess's heading is sampled, not integrated): the "dynamics"
    certificates say so and the plan is not certified."""
    data = five.to_dict()
    stopped = mission_from_dict({**data, "solver": {**data["solver"], "max_iter": 2}})
    plan = plan_mission_general(stopped, delta_p=3.0)
    assert not plan.solver["success"]
    dyn = [c for c in plan.certificates if c.kind == "dynamics"]
    assert len(dyn) == 5 and dyn[0].bound == pytest.approx(5.0**-3.0)
    assert not all(c.ok for c in dyn) and not plan.certified


def test_fixed_altitude_and_schedule():
    """3-D single integrator with fixed altitude keeps z (and the z input) at rest; with a
    schedule vehicle 2 arrives 2 s after vehicle 1, both at the speed bound (20 m, 5 m/s)."""
    m = mission_from_dict({
        "name": "alt", "dynamics": {"model": "integrator", "dim": 3, "order": 1,
                                    "fixed_altitude": True},
        "limits": {"v_max": 5.0}, "order": 4, "separation": {"kind": "spatial", "distance": 1.0},
        "timing": {"kind": "schedule", "offsets": [0.0, 2.0]},
        "vehicles": [{"id": 1, "start": [0.0, 0.0, 3.0], "goal": [20.0, 0.0, 3.0]},
                     {"id": 2, "start": [20.0, 5.0, 3.0], "goal": [0.0, 5.0, 3.0]}]})
    sol = solve_general(m)
    assert sol.stats.success
    for x, u in zip(sol.states, sol.inputs, strict=True):
        np.testing.assert_allclose(x.cpts[2], 3.0, atol=1e-12)
        np.testing.assert_allclose(u.cpts[2], 0.0, atol=1e-12)
    assert sol.t_final == pytest.approx(20.0 / 5.0, rel=1e-4)
    assert sol.curves[1].tf - sol.curves[0].tf == pytest.approx(2.0)
    plan = plan_mission_general(m, warm_start=plan_mission(m))
    assert_certified(plan)


@pytest.mark.parametrize("method", ["flat", "general"])
def test_solver_method_selects_the_transcription(ch4, method):
    mission = load("ch4_single_integrator",
                   solver={**ch4.to_dict()["solver"], "method": method, "delta_p": 1.0})
    plan = solve.plan(mission)
    assert_certified(plan)
    assert (plan.solver.get("method") == "general") == (method == "general")
    if method == "general":
        assert plan.solver["delta_p"] == 1.0


def test_unknown_solver_method_names_the_field(ch4):
    with pytest.raises(ValueError, match=r"solver\.method"):
        load("ch4_single_integrator", solver={**ch4.to_dict()["solver"], "method": "pseudo"})
