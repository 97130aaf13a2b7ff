"""Flat Bernstein planner (Problem 7): every scenario plans and certifies; physics bounds.

Checks are against the mission's own bounds and physics (straight-line / bang-coast-bang
time bounds, feasibility inclusion temporal ⊇ spatial, degree elevation), and against an
independent dense sampling of the returned curves — never against numbers from a run.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from end_conditions import assert_end_conditions

from planner.cli import main as cli_main
from planner.flat import FlatProblem, plan_mission, time_lower_bound
from planner.mission import load_mission, mission_from_dict
from planner.plan import Plan
from planner.plots import write_plots
from scenarios.generate import circle_swap

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def load(name: str, **changes):
    m = load_mission(SCENARIOS / f"{name}.yaml")
    data = m.to_dict()
    for key, value in changes.items():
        section, _, field = key.partition("__")
        if field:
            data[section] = {**data[section], field: value}
        else:
            data[section] = value
    return mission_from_dict(data)


def dense_checks(plan: Plan, samples: int = 4001) -> None:
    """Independent check of every constraint on a dense time grid (tolerance 1e-6), up to
    the last arrival (an early arrival holds its goal)."""
    m, lim = plan.mission, plan.mission.limits
    t = np.linspace(0.0, max(c.tf for c in plan.curves), samples)
    Y = np.stack([plan.sample(v.id, t).p_enu for v in m.vehicles])
    V = np.stack([plan.sample(v.id, t).v_enu for v in m.vehicles])
    A = np.stack([plan.sample(v.id, t).a_enu for v in m.vehicles])
    speed = np.linalg.norm(V, axis=1)
    assert speed.max() <= lim.v_max + 1e-6
    assert speed.min() >= lim.v_min - 1e-6
    if math.isfinite(lim.a_max):
        assert np.linalg.norm(A, axis=1).max() <= lim.a_max + 1e-6
    if m.dynamics.model == "unicycle":
        omega = (V[:, 0] * A[:, 1] - A[:, 0] * V[:, 1]) / speed**2
        assert np.abs(omega).max() <= lim.omega_max + 1e-6
    for ob in m.obstacles:
        clear = np.linalg.norm(Y - np.asarray(ob.center)[None, :, None], axis=1).min()
        assert clear >= ob.radius + m.obstacle_clearance - 1e-6
    if m.separation.kind == "temporal":
        a, b = np.triu_indices(len(m.vehicles), 1)
        assert np.linalg.norm(Y[a] - Y[b], axis=1).min() >= m.separation.distance - 1e-6
    for k, c in enumerate(plan.curves):
        assert_end_conditions(m, k, c, atol=1e-6)


def assert_certified(plan: Plan) -> None:
    assert plan.certified, [c.describe() for c in plan.failures()]
    dense_checks(plan)


@pytest.fixture(scope="module")
def ch4_plan():
    return plan_mission(load("ch4_single_integrator"))


def test_ch4_bernstein_keeps_clearance_for_all_t(ch4_plan):
    assert_certified(ch4_plan)
    obstacles = [c for c in ch4_plan.certificates if c.kind == "obstacle"]
    assert len(obstacles) == 3 and min(c.lower for c in obstacles) >= 50.0
    # minimum time is bounded below by the straight line at full speed: 2022 m / 32 m/s
    straight = math.dist((-500, -900), (1500, -600)) / 32.0
    assert ch4_plan.t_final >= straight


def test_ch4_n5_passes_all_three_obstacles_on_one_side(ch4_plan):
    """From the straight line through the obstacles IPOPT weaves between them (72.43 s);
    the roadmap starts around them (`planner.guess`) reach the one-sided optima, which
    certify at 65.22 s (north) and 65.10 s (south) — issue 12 asks for <= 65.3 s."""
    assert_certified(ch4_plan)
    assert ch4_plan.t_final <= 65.3
    c, sides = ch4_plan.curves[0], []
    t = np.linspace(c.t0, c.tf, 20001)
    y, v = c(t), c.diff()(t)
    for ob in ch4_plan.mission.obstacles:
        k = int(np.argmin(np.linalg.norm(y - np.asarray(ob.center)[:, None], axis=0)))
        rel = np.asarray(ob.center) - y[:, k]
        sides.append(np.sign(v[0, k] * rel[1] - v[1, k] * rel[0]))  # + obstacle on the left
    assert len(set(sides)) == 1


def test_ch4_final_time_does_not_grow_with_order(ch4_plan):
    """A degree-5 plan elevated to degree 8 (P4) is feasible for the degree-8 problem, so
    the warm-started degree-8 optimum is no longer; both stay above the straight-line bound."""
    m8 = load("ch4_single_integrator", order=8)
    p8 = plan_mission(m8, warm_start=ch4_plan)
    assert_certified(p8)
    assert p8.t_final <= ch4_plan.t_final * (1 + 1e-4)
    assert p8.t_final >= time_lower_bound(m8)


@pytest.fixture(scope="module")
def five_spatial():
    return plan_mission(load("five_unicycles_spatial"))


def test_five_unicycles_temporal_certified():
    plan = plan_mission(load("five_unicycles_temporal"))
    assert_certified(plan)
    kinds = {c.kind for c in plan.certificates}
    assert {"turn_rate", "speed_min", "speed_max", "obstacle", "temporal"} <= kinds


def test_five_unicycles_spatial_certified_and_not_faster_than_temporal(five_spatial):
    assert_certified(five_spatial)
    spatial = [c for c in five_spatial.certificates if c.kind == "spatial"]
    assert len(spatial) == 10 and min(c.lower for c in spatial) >= 50.0
    # a spatially separated plan is temporally separated: the temporal problem warm-started
    # there ends no later (temporal feasible set contains the spatial one); the tolerance
    # covers the tiny smoothing term of the objective (solver.regularization)
    temporal = plan_mission(load("five_unicycles_temporal"), warm_start=five_spatial)
    assert_certified(temporal)
    assert temporal.t_final <= five_spatial.t_final * (1 + 1e-4)


def test_square_swap_8_simultaneous_near_thesis_time(tmp_path):
    plan = plan_mission(load("square_swap_8"))
    assert_certified(plan)
    plan.save(tmp_path / "plan.json")
    back = Plan.load(tmp_path / "plan.json")
    assert back.certified and back.certificates == plan.certificates
    files = write_plots(back, tmp_path / "plots")
    assert {f.name for f in files} == {"paths.png", "profiles.png", "separation.png"}
    assert all(f.stat().st_size > 10_000 for f in files)
    # corners travel the 56.6 m diagonal from rest to rest: at least d/v + v/a
    # (bang-coast-bang); the thesis reports about 8.8 s for this mission
    d, v, a = math.hypot(40.0, 40.0), 10.0, 4.0
    assert d / v + v / a <= plan.t_final <= 1.1 * 8.8
    assert all(c.tf == plan.t_final for c in plan.curves)
    for c in plan.curves:
        np.testing.assert_allclose(c.cpts[2], 10.0)


def multirotor_hop(**vehicle):
    return mission_from_dict({
        "name": "hop", "dynamics": {"model": "multirotor"}, "order": 6,
        "limits": {"v_max": 5.0, "a_max": 3.0},
        "vehicles": [{"id": 1, "start": [0.0, 0.0, 5.0], "goal": [20.0, 5.0, 8.0],
                      "start_velocity": [0.0, 0.0, 0.0], "goal_velocity": [0.0, 0.0, 0.0],
                      **vehicle}]})


def test_multirotor_starts_and_ends_at_hover_unless_given_an_acceleration():
    """At rest a multirotor must tilt before it accelerates horizontally: its plan starts
    and ends with zero acceleration (P1 on y''); a given end acceleration is pinned."""
    hover = plan_mission(multirotor_hop())
    assert_certified(hover)  # dense_checks asserts the end accelerations
    np.testing.assert_allclose(hover.curves[0].diff(2).cpts[:, [0, -1]], 0.0, atol=1e-9)
    given = plan_mission(multirotor_hop(start_acceleration=[1.0, 0.5, 0.0]))
    assert_certified(given)
    np.testing.assert_allclose(given.curves[0].diff(2).start, [1.0, 0.5, 0.0], atol=1e-9)
    # four end conditions per side need N + 1 >= 6 control points
    with pytest.raises(ValueError, match="order"):
        FlatProblem(mission_from_dict({**multirotor_hop().to_dict(), "order": 4}))


def test_cluttered_3_certified():
    plan = plan_mission(load("cluttered_3"))
    assert_certified(plan)
    assert plan.mission.order == 7 and len(plan.mission.obstacles) == 6


@pytest.mark.parametrize("kind", ["temporal", "spatial"])
def test_v_formation_11_certified(kind):
    plan = plan_mission(load("v_formation_11", separation__kind=kind))
    assert_certified(plan)
    assert plan.mission.order == 8 and len(plan.curves) == 11


def test_circle_swap_certifies_and_warm_start_is_cheap():
    m = mission_from_dict(circle_swap(6))
    cold = plan_mission(m)
    assert_certified(cold)
    warm = plan_mission(m, warm_start=cold)
    assert_certified(warm)
    assert warm.solver["iterations"] <= cold.solver["iterations"]
    assert warm.t_final == pytest.approx(cold.t_final, rel=1e-4)


def test_circle_swap_8_as_fast_as_two_vehicles():
    """Eight hovering multirotors fit through the centre in a roundabout about as fast as
    two: the same bang-coast-bang bound binds, so t_f stays near the two-vehicle one (a
    guess that broke the pinned hover conditions once sent IPOPT to its iteration cap,
    t_f about 6 x larger). The initial guess meets every boundary condition exactly."""
    from planner.guess import initial_guess

    m8 = mission_from_dict(circle_swap(8))
    guess, t_guess = initial_guess(m8)
    problem = FlatProblem(m8)
    built = problem.build({})
    start = problem._curves(built, problem._x0(built, guess, t_guess))
    for cp, curve in zip(guess, start, strict=True):
        np.testing.assert_allclose(curve.cpts, cp, atol=1e-9)
    two, eight = plan_mission(mission_from_dict(circle_swap(2))), plan_mission(m8)
    assert_certified(two)
    assert_certified(eight)
    assert eight.solver["success"]
    assert (1.0 - 1e-3) * two.t_final <= eight.t_final <= 1.3 * two.t_final


@pytest.mark.parametrize("n", [8, 32, 100])
def test_circle_swap_guess_is_a_roundabout_with_room(n):
    """The cold-start guess of an antipodal swap keeps every pair > 1.5 E apart at every
    common time: a roundabout whose ring has room for n vehicles. Capping the bend at a
    quarter of the path length left 100 vehicles about E apart on the ring (every
    separation constraint nearly active), and IPOPT crawled: > 10 min instead of < 1."""
    from planner.bernstein_ops import basis_matrix
    from planner.guess import initial_guess

    m = mission_from_dict(circle_swap(n))
    guess, _ = initial_guess(m)
    C = np.stack(guess)
    Y = C @ basis_matrix(C.shape[2] - 1, np.linspace(0.0, 1.0, 401)).T  # (n, d, samples)
    a, b = np.triu_indices(n, 1)
    assert np.linalg.norm(Y[a] - Y[b], axis=1).min() > 1.5 * m.separation.distance


def test_schedule_with_temporal_separation_keeps_e_at_equal_times():
    """A 4-vehicle swap arriving one second apart (schedule, eq. 2.7 offsets) with temporal
    separation (eq. 2.4 at equal times t): each pair is constrained on a common time
    interval by splitting the later curve at the earlier arrival (symbolic in t_f)."""
    data = circle_swap(4)
    data["timing"] = {"kind": "schedule", "offsets": [0.0, 1.0, 2.0, 3.0]}
    plan = plan_mission(mission_from_dict(data))
    assert_certified(plan)
    np.testing.assert_allclose([c.tf for c in plan.curves], plan.t_final + np.arange(4.0))
    assert min(c.lower for c in plan.certificates if c.kind == "temporal") >= 1.0 - 1e-6


PARK = {
    "name": "park", "dynamics": {"model": "multirotor", "fixed_altitude": True},
    "altitude": 5.0, "limits": {"v_max": 3.0, "a_max": 2.0}, "order": 8,
    "separation": {"kind": "temporal", "distance": 2.0},
    "timing": {"kind": "schedule", "offsets": [0.0, 12.0]},
    "vehicles": [
        {"id": 1, "start": [0.0, -15.0], "goal": [0.0, 0.0], "start_velocity": [0, 0, 0],
         "goal_velocity": [0, 0, 0]},
        {"id": 2, "start": [-15.0, 0.0], "goal": [15.0, 0.0], "start_velocity": [0, 0, 0],
         "goal_velocity": [0, 0, 0]}],
}


@pytest.mark.parametrize("method", ["flat", "general"])
def test_early_arrival_holds_its_goal_and_the_later_vehicle_goes_round(method):
    """Vehicle 1 parks at (0, 0), on vehicle 2's straight path, 12 s before vehicle 2
    arrives: vehicle 2 must pass the parked vehicle E away (without the hold constraint
    the plan drives through it: distance 0)."""
    from planner.solve import plan as plan_any

    data = dict(PARK, solver={"method": method})
    if method == "general":  # the general planner has no multirotor model
        data["dynamics"] = {"model": "integrator", "dim": 2, "order": 2}
        data["vehicles"] = [dict(v, start_velocity=[0.0, 0.0], goal_velocity=[0.0, 0.0])
                            for v in PARK["vehicles"]]
    plan = plan_any(mission_from_dict(data))
    assert plan.certified, [c.describe() for c in plan.failures()]
    if method == "flat":  # Problem 9 meets the boundary velocities only at its nodes
        dense_checks(plan)
    first, second = plan.curves
    (cert,) = [c for c in plan.certificates if c.kind == "temporal"]
    assert cert.t[0] > first.tf and cert.lower >= 2.0 - 1e-6  # closest while 1 is parked
    t = np.linspace(first.tf, second.tf, 2001)
    assert np.linalg.norm(second(t) - first.end[:, None], axis=0).min() >= 2.0 - 1e-6


def straight_dash(goal, **solver):
    """One double integrator, rest to rest from the origin to `goal`, free space."""
    return mission_from_dict({
        "name": "dash", "dynamics": {"model": "integrator", "dim": 2, "order": 2}, "order": 7,
        "limits": {"v_max": 5.0, "a_max": 3.0}, "solver": solver,
        "vehicles": [{"id": 1, "start": [0.0, 0.0], "goal": goal,
                      "start_velocity": [0.0, 0.0], "goal_velocity": [0.0, 0.0]}]})


@pytest.mark.parametrize("goal", [[16.0, 0.0], [16.0, 1.0]])
def test_straight_double_integrator_dash_converges_near_best_time(goal):
    """A trivial mission once ran IPOPT into its iteration cap at t_f 5.97 s (unscaled
    acceleration rows, (a_max Ts^2 / L)^2 ~ 45 times the rest): it must converge within
    2 % of the t_f found with a strong regularisation (which converges, but is biased
    upwards) and not beat the bang-coast-bang bound 16 / v_max + v_max / a_max."""
    plan = plan_mission(straight_dash(goal))
    assert plan.solver["status"] == "Solve_Succeeded"
    assert_certified(plan)
    best = plan_mission(straight_dash(goal, regularization=1e-2))
    assert best.certified
    assert 16.0 / 5.0 + 5.0 / 3.0 <= plan.t_final <= 1.02 * best.t_final


def infeasible_ch4():
    return load("ch4_single_integrator", timing={"kind": "fixed", "t_final": 40.0})


def test_infeasible_mission_is_not_certified_and_says_why():
    """2022 m in 40 s needs 50 m/s > v_max = 32 m/s: no plan can be certified."""
    plan = plan_mission(infeasible_ch4())
    assert not plan.certified and not plan.solver["success"]
    assert any(c.kind == "speed_max" for c in plan.failures())


def test_plan_json_shape_round_trip_and_sampling(ch4_plan, tmp_path):
    path = tmp_path / "plan.json"
    ch4_plan.save(path)
    raw = json.loads(path.read_text())
    assert raw["format"] == "coopmav-plan" and raw["version"] == 1 and raw["frame"] == "ENU"
    assert raw["t_final"] == ch4_plan.t_final
    (veh,) = raw["vehicles"]
    assert veh["id"] == 1 and veh["t0"] == 0.0 and veh["tf"] == ch4_plan.t_final
    assert len(veh["control_points"]) == 6 and all(len(p) == 2 for p in veh["control_points"])
    assert {"certificates", "solver", "mission"} <= raw.keys()
    back = Plan.load(path)
    np.testing.assert_array_equal(back.curves[0].cpts, ch4_plan.curves[0].cpts)
    assert back.certified and back.mission == ch4_plan.mission
    # p, v, a, j are consistent derivatives; outside [t0, tf] the vehicle holds still
    t, h = 20.0, 1e-4
    s, sp, sm = (back.sample(1, x) for x in (t, t + h, t - h))
    np.testing.assert_allclose(s.v_enu, (sp.p_enu - sm.p_enu) / (2 * h), rtol=1e-6)
    np.testing.assert_allclose(s.a_enu, (sp.v_enu - sm.v_enu) / (2 * h), rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(s.j_enu, (sp.a_enu - sm.a_enu) / (2 * h), rtol=1e-4, atol=1e-9)
    late = back.sample(1, back.t_final + 5.0)
    np.testing.assert_allclose(late.p_enu, back.curves[0].end)
    assert not late.v_enu.any()
    with pytest.raises(ValueError, match="vehicle_id"):
        back.sample(99, 1.0)


def test_plan_file_errors_name_the_field(ch4_plan, tmp_path):
    data = ch4_plan.to_dict()
    data["format"] = "other"
    with pytest.raises(ValueError, match="format"):
        Plan.from_dict(data)
    data = ch4_plan.to_dict()
    data["vehicles"][0]["control_points"][2][0] = "x"
    with pytest.raises(ValueError, match=r"vehicles\[0\]"):
        Plan.from_dict(data)


def test_cli_plans_writes_plots_and_fails_uncertified(tmp_path, capsys):
    out = tmp_path / "plan.json"
    rc = cli_main(["plan", str(SCENARIOS / "ch4_single_integrator.yaml"), "-o", str(out),
                   "--plot", str(tmp_path / "plots"), "-q"])
    assert rc == 0 and Plan.load(out).certified
    assert {p.name for p in (tmp_path / "plots").iterdir()} == {"paths.png", "profiles.png"}
    bad = tmp_path / "bad.yaml"
    bad.write_text(json.dumps(infeasible_ch4().to_dict()))  # JSON is YAML
    out2 = tmp_path / "bad.json"
    rc = cli_main(["plan", str(bad), "-o", str(out2), "-q"])
    err = capsys.readouterr().err
    assert rc == 1 and not out2.exists()
    assert "speed_max vehicle 1" in err and "VIOLATED by" in err
    rc = cli_main(["plan", str(bad), "-o", str(out2), "-q", "--allow-uncertified"])
    assert rc == 0 and not Plan.load(out2).certified
    bad.write_text("name: x\nvehicles: [{id: 1, start: [0, 0], goal: [1]}]\n")
    assert cli_main(["plan", str(bad), "-o", str(out2), "-q"]) == 2
    assert "vehicles[0].goal" in capsys.readouterr().err
