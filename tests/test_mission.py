"""Mission schema: every scenario loads; bad input names the field path."""

from __future__ import annotations

import copy
import math
import re
from pathlib import Path

import pytest
import yaml

from planner.mission import DEFAULTS, load_mission, mission_from_dict
from scenarios.generate import circle_swap, circle_swap_radius

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
#: The planner's missions (other scenario files, e.g. prescribed paths, have other formats).
MISSIONS = ["ch4_single_integrator", "five_unicycles_temporal", "five_unicycles_spatial",
            "v_formation_11", "square_swap_8", "cluttered_3", "circle_swap_8", "warehouse_3"]

BASE = {
    "name": "t",
    "dynamics": {"model": "integrator", "dim": 2, "order": 1},
    "limits": {"v_max": 10.0},
    "separation": {"kind": "temporal", "distance": 1.0},
    "vehicles": [
        {"id": 1, "start": [0.0, 0.0], "goal": [10.0, 0.0]},
        {"id": 2, "start": [0.0, 5.0], "goal": [10.0, 5.0]},
        {"id": 3, "start": [0.0, 9.0], "goal": [10.0, 9.0]},
        {"id": 4, "start": [0.0, 13.0], "goal": [10.0, 13.0]},
    ],
}


def with_change(path: list, value):
    data = copy.deepcopy(BASE)
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return data


@pytest.mark.parametrize("name", MISSIONS)
def test_every_scenario_loads_and_round_trips(name):
    m = load_mission(SCENARIOS / f"{name}.yaml")
    assert m.vehicles and m.order >= 1
    again = mission_from_dict(m.to_dict())
    assert again == m


def test_defaults_apply_and_are_documented_once():
    m = mission_from_dict(BASE)
    assert m.order == DEFAULTS["mission"]["order"]
    assert m.timing.kind == DEFAULTS["timing"]["kind"]
    assert m.solver.max_iter == DEFAULTS["solver"]["max_iter"]
    assert math.isinf(m.limits.a_max) and m.limits.v_min == 0.0


@pytest.mark.parametrize(
    ("path", "value", "field"),
    [
        (["vehicles", 3, "goal"], [1.0, 2.0, 3.0], "vehicles[3].goal"),
        (["vehicles", 3, "goal"], "north", "vehicles[3].goal"),
        (["vehicles", 1, "start", 0], float("nan"), "vehicles[1].start[0]"),
        (["vehicles", 2, "colour"], "red", "vehicles[2].colour"),
        (["vehicles", 2, "id"], 1, "vehicles[2].id"),
        (["vehicles", 0, "start_acceleration"], [1.0], "vehicles[0].start_acceleration"),
        (["limits", "v_max"], -1.0, "limits.v_max"),
        (["limits", "speed"], 3.0, "limits.speed"),
        (["separation", "kind"], "sideways", "separation.kind"),
        (["timing"], {"kind": "fixed"}, "timing.t_final"),
        (["timing"], {"kind": "schedule", "offsets": [0.0]}, "timing.offsets"),
        (["dynamics", "order"], 3, "dynamics.order"),
        (["order"], 0, "order"),
        (["unknown_top"], 1, "unknown_top"),
        (["obstacles"], [{"center": [1.0], "radius": 1.0}], "obstacles[0].center"),
        (["solver"], {"max_iter": "many"}, "solver.max_iter"),
        (["solver"], {"starts": 0}, "solver.starts"),
        (["solver"], {"starts": 2.5}, "solver.starts"),
        (["solver"], {"spatial_method": "gjk"}, "solver.spatial_method"),
    ],
)
def test_errors_name_the_field_path(path, value, field):
    with pytest.raises(ValueError) as err:
        mission_from_dict(with_change(path, value))
    assert field in str(err.value)


def test_start_positions_closer_than_separation_are_rejected():
    from planner.flat import FlatProblem

    data = with_change(["vehicles", 1, "start"], [0.0, 0.5])
    with pytest.raises(ValueError, match=r"vehicles\[1\]\.start"):
        FlatProblem(mission_from_dict(data))


def test_multirotor_altitude_fills_z_and_fixed_altitude_is_checked():
    data = {
        "name": "alt", "dynamics": {"model": "multirotor", "fixed_altitude": True},
        "limits": {"v_max": 5.0, "a_max": 2.0}, "altitude": 12.0, "order": 5,
        "vehicles": [{"id": 7, "start": [0.0, 0.0], "goal": [5.0, 0.0]}],
    }
    m = mission_from_dict(data)
    assert m.vehicles[0].start == (0.0, 0.0, 12.0) and m.dim == 3
    data["vehicles"][0]["goal"] = [5.0, 0.0, 20.0]
    with pytest.raises(ValueError, match=r"vehicles\[0\]\.goal"):
        mission_from_dict(data)
    data["vehicles"][0]["goal"] = [5.0, 0.0]
    data["vehicles"][0]["goal_acceleration"] = [0.0, 0.0, 1.0]
    with pytest.raises(ValueError, match=r"vehicles\[0\]\.goal_acceleration"):
        mission_from_dict(data)
    del data["vehicles"][0]["goal_acceleration"]
    data["dynamics"]["dim"] = 2
    with pytest.raises(ValueError, match=r"dynamics\.dim"):
        mission_from_dict(data)


def test_yaml_errors_are_value_errors(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n")
    with pytest.raises(ValueError, match="not valid YAML"):
        load_mission(bad)


@pytest.mark.parametrize("n", [2, 3, 17, 128])
def test_circle_swap_generator_is_valid_and_antipodal(n):
    m = mission_from_dict(circle_swap(n))
    assert len(m.vehicles) == n
    r = circle_swap_radius(n)
    for v in m.vehicles:
        assert math.hypot(*v.start[:2]) == pytest.approx(r, rel=1e-6)
        assert v.goal[:2] == pytest.approx(tuple(-x for x in v.start[:2]), abs=1e-6)
    # neighbours start at least 2 E apart
    p0, p1 = m.vehicles[0].start, m.vehicles[1].start
    assert math.dist(p0, p1) >= 2 * m.separation.distance - 1e-9


def test_circle_swap_8_file_is_the_generator_output():
    on_disk = yaml.safe_load((SCENARIOS / "circle_swap_8.yaml").read_text())
    assert mission_from_dict(on_disk) == mission_from_dict(circle_swap(8))


def test_polytope_obstacles_box_and_vertex_hull():
    data = with_change(["obstacles"], [
        {"center": [5.0, 2.0], "radius": 0.5},
        {"box": {"min": [2.0, 6.0], "max": [3.0, 8.0]}},
        {"vertices": [[6.0, 6.0], [8.0, 6.0], [7.0, 8.0], [7.0, 7.0]]},  # (7, 7) is inside
    ])
    data["obstacle_clearance"] = 0.2
    m = mission_from_dict(data)
    assert len(m.obstacles) == 1 and len(m.polytopes) == 2
    box, tri = m.polytopes
    assert sorted(box.vertices) == [(2.0, 6.0), (2.0, 8.0), (3.0, 6.0), (3.0, 8.0)]
    assert sorted(tri.vertices) == [(6.0, 6.0), (7.0, 8.0), (8.0, 6.0)]
    assert tri.vertex_array().shape == (2, 3)
    assert mission_from_dict(m.to_dict()) == m


@pytest.mark.parametrize("obstacle, clearance, path", [
    ({"vertices": [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]}, 0.1, "obstacles[0].vertices"),
    ({"vertices": [[0.0, 0.0], [1.0, 1.0]]}, 0.1, "obstacles[0].vertices"),
    ({"vertices": [[0.0, 0.0], [1.0, 0.0], [0.0, "x"]]}, 0.1, "obstacles[0].vertices[2][1]"),
    ({"box": {"min": [0.0, 0.0], "max": [1.0, 0.0]}}, 0.1, "obstacles[0].box"),
    ({"box": {"min": [0.0, 0.0]}}, 0.1, "obstacles[0].box.max"),
    ({"box": {"min": [0.0, 0.0], "max": [1.0, 1.0]}, "radius": 1.0}, 0.1,
     "obstacles[0].radius"),
    ({"box": {"min": [0.0, 0.0], "max": [1.0, 1.0]}}, 0.0, "obstacle_clearance"),
])
def test_bad_polytope_names_the_field(obstacle, clearance, path):
    data = with_change(["obstacles"], [obstacle])
    data["obstacle_clearance"] = clearance
    with pytest.raises(ValueError, match=rf"mission: {re.escape(path)}:"):
        mission_from_dict(data)
