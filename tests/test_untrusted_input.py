"""Never trust a file: what a user (or an editor of plan.json) hands the command line is
checked before anything is planned or armed, and every mistake is one line that names the
field, the file or the port — a traceback only with --debug.

- a plan.json edited so two curves meet keeps its "certified" flags: `fly --plan`
  recomputes the certificates from the curves and refuses it;
- mission values out of range (order 200, a goal at 1e300, id 300, altitude −50 m, lon
  1000, v_max 1e-6 m/s, 1000 vehicles) are refused at load with their field path;
- plan.json without t_final, serial:// without pyserial, a busy port: one line each;
- the mission is parsed once, not once per vehicle.
"""

from __future__ import annotations

import json
import socket
import sys

import numpy as np
import pytest
import yaml

import planner.mission
from groundstation.cli import main
from groundstation.flight_plan import load_flight_plan, recertify
from planner.mission import mission_from_dict
from scenarios.generate import abreast, straight_plan

BASE = {"name": "m", "dynamics": {"model": "multirotor"}, "altitude": 5.0,
        "separation": {"kind": "temporal", "distance": 1.0},
        "timing": {"kind": "fixed", "t_final": 10.0}, "cost": {"time": 0.0, "energy": 1.0},
        "vehicles": [{"id": 1, "start": [0.0, 0.0], "goal": [10.0, 0.0]},
                     {"id": 2, "start": [0.0, 3.0], "goal": [10.0, 3.0]}]}


def _fly_error(capsys, *argv: str) -> str:
    """Run `coopmav ARGV`, expect exit 2 and return its one error line (other stderr lines
    may be progress, e.g. the planner's first-run kernel compiles, never a traceback)."""
    assert main(list(argv)) == 2
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("coopmav ")]
    assert len(errors) == 1 and "Traceback" not in err, err
    return errors[0]


# ---------------------------------------------------------------------- forged plans
def _certified_pair(tmp_path):
    mission = abreast(2, spacing=3.0, length=8.0, duration=5.0, altitude=2.0)
    good = recertify(straight_plan(mission), "generated")
    assert good.certified  # what the file will claim
    mission_path = tmp_path / "mission.yaml"
    mission_path.write_text(yaml.safe_dump(mission.to_dict()))
    return good, mission_path


def test_a_plan_edited_so_two_curves_meet_is_refused_despite_its_flags(tmp_path, capsys):
    good, mission_path = _certified_pair(tmp_path)
    data = good.to_dict()
    # Vehicle 2's interior control points moved onto vehicle 1's lane: the curves meet
    # mid-flight while both still start and end where the mission says.
    cpts = np.array(data["vehicles"][1]["control_points"])
    cpts[1:5, 1] = 0.0
    data["vehicles"][1]["control_points"] = cpts.tolist()
    assert data["certificates"]["certified"] is True  # the file still says so
    forged = tmp_path / "plan.json"
    forged.write_text(json.dumps(data))
    err = _fly_error(capsys, "fly", str(mission_path), "--plan", str(forged), "--sim",
                     "--out", str(tmp_path / "run"))
    assert str(forged) in err and "not certified" in err and "temporal vehicles 1-2" in err
    assert not (tmp_path / "run").exists()  # nothing started


def test_a_plan_whose_curve_starts_elsewhere_is_refused(tmp_path):
    good, mission_path = _certified_pair(tmp_path)
    data = good.to_dict()
    data["vehicles"][0]["control_points"][0][2] = 40.0  # starts 38 m higher
    forged = tmp_path / "plan.json"
    forged.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"vehicle 1: the curve's start is 38 m"):
        load_flight_plan(mission_path, forged)


def test_a_plan_that_loosens_its_own_mission_is_judged_by_the_mission_file(tmp_path):
    # E lowered to 0.1 m inside plan.json, the curves 0.5 m apart: the mission file's E =
    # 1 m is what the flight must keep.
    mission = mission_from_dict({**BASE, "vehicles": [
        {"id": 1, "start": [0.0, 0.0], "goal": [10.0, 0.0]},
        {"id": 2, "start": [0.0, 0.5], "goal": [10.0, 0.5]}]})
    loose = mission_from_dict({**BASE, "separation": {"kind": "temporal", "distance": 0.1},
                               "vehicles": mission.to_dict()["vehicles"]})
    plan_path = tmp_path / "plan.json"
    recertify(straight_plan(loose), "loose").save(plan_path)
    mission_path = tmp_path / "mission.yaml"
    mission_path.write_text(yaml.safe_dump(mission.to_dict()))
    assert load_flight_plan(None, plan_path).plan.certified  # on its own terms
    with pytest.raises(ValueError, match=r"temporal vehicles 1-2: 0\.5 >= 1"):
        load_flight_plan(mission_path, plan_path)


def test_a_plan_without_t_final_is_one_line_naming_file_and_field(tmp_path, capsys):
    good, mission_path = _certified_pair(tmp_path)
    data = good.to_dict()
    del data["t_final"]
    bad = tmp_path / "plan.json"
    bad.write_text(json.dumps(data))
    err = _fly_error(capsys, "fly", str(mission_path), "--plan", str(bad), "--sim")
    assert f"plan: {bad}: t_final:" in err


# ---------------------------------------------------------------------- mission ranges
def _with(path: list, value) -> dict:
    data = json.loads(json.dumps(BASE))
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return data


@pytest.mark.parametrize("path, value, field", [
    (["order"], 200, "order"),
    (["vehicles", 0, "goal"], [1e300, 0.0], "vehicles[0].goal[0]"),
    (["vehicles", 0, "id"], 300, "vehicles[0].id"),
    (["altitude"], -50.0, "altitude"),
    (["origin"], {"lat_deg": 47.0, "lon_deg": 1000.0, "alt_m": 0.0}, "origin.lon_deg"),
    (["limits"], {"v_max": 1e-6}, "limits.v_max"),
    (["limits"], {"a_max": 1e-9}, "limits.a_max"),
    (["timing", "t_final"], 1e7, "timing.t_final"),
    (["vehicles", 1, "start_velocity"], [0.0, 0.0, 1e9], "vehicles[1].start_velocity[2]"),
    (["solver"], {"max_iter": 10**9}, "solver.max_iter"),
])
def test_out_of_range_mission_values_are_refused_at_load_naming_the_field(
        tmp_path, capsys, path, value, field):
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(_with(path, value)))
    err = _fly_error(capsys, "fly", str(bad), "--sim", "--out", str(tmp_path / "run"))
    assert f"mission: {bad}: {field}:" in err
    assert not (tmp_path / "run").exists()


def test_v_max_that_implies_an_absurd_flight_time_says_how_long(tmp_path):
    with pytest.raises(ValueError, match=r"limits\.v_max: vehicle 1 needs at least 1e\+07 s "
                                         r"for its 10 m .* timing\.t_max = 3600 s"):
        mission_from_dict(_with(["limits"], {"v_max": 1e-6}))


def test_a_3d_start_below_the_altitude_floor_is_refused():
    data = _with(["vehicles", 0, "start"], [0.0, 0.0, -1.0])
    with pytest.raises(ValueError, match=r"vehicles\[0\]\.start: z = -1 m is below "
                                         r"altitude_floor"):
        mission_from_dict(data)
    data["altitude_floor"] = -2.0  # a mission flown from a roof
    assert mission_from_dict(data).vehicles[0].start[2] == -1.0


def test_fleet_limit_is_checked_before_any_vehicle_is_parsed(monkeypatch):
    parsed = []
    real = planner.mission._vehicle
    monkeypatch.setattr(planner.mission, "_vehicle",
                        lambda *a: parsed.append(a[1]) or real(*a))
    vehicles = [{"id": k + 1, "start": [float(k), 0.0], "goal": [float(k), 5.0]}
                for k in range(1000)]
    with pytest.raises(ValueError, match=r"vehicles: 1000 vehicles: at most 255"):
        mission_from_dict({**BASE, "vehicles": vehicles})
    assert parsed == []


def test_the_mission_is_parsed_once_whatever_the_fleet_size(tmp_path, monkeypatch):
    n = 200
    data = {**BASE, "separation": {"kind": "none", "distance": 0.0},
            "vehicles": [{"id": k + 1, "start": [3.0 * k, 0.0], "goal": [3.0 * k, 5.0]}
                         for k in range(n)]}
    mission_path, plan_path = tmp_path / "mission.yaml", tmp_path / "plan.json"
    mission_path.write_text(yaml.safe_dump(data))
    straight_plan(mission_from_dict(data)).save(plan_path)
    calls = []
    real = planner.mission.mission_from_dict
    monkeypatch.setattr(planner.mission, "mission_from_dict",
                        lambda d: calls.append(1) or real(d))
    monkeypatch.setattr("planner.plan.mission_from_dict", planner.mission.mission_from_dict)
    fp = load_flight_plan(mission_path, plan_path)
    assert len(fp.plan.curves) == n
    assert len(calls) == 2  # the plan's own mission, then the mission file


# ---------------------------------------------------------------------- ports, devices
def test_serial_url_without_pyserial_is_one_line_naming_the_url(tmp_path, capsys,
                                                                monkeypatch):
    good, mission_path = _certified_pair(tmp_path)
    plan_path = tmp_path / "plan.json"
    good.save(plan_path)
    monkeypatch.setitem(sys.modules, "serial", None)  # import serial → ImportError
    url = "serial:///dev/ttyACM9:57600"
    err = _fly_error(capsys, "fly", str(mission_path), "--plan", str(plan_path), "--connect",
                     url, "--connect", "udpin://127.0.0.1:0", "--tlog-port", "0", "--out",
                     str(tmp_path / "run"), "--no-live")
    assert url in err and "pyserial" in err


def test_a_busy_port_is_named(capsys):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        err = _fly_error(capsys, "sim", "--api-bind-base", str(port), "--no-gcs",
                         "--duration", "0.1")
    assert f"127.0.0.1:{port}" in err


# ---------------------------------------------------------------------- --debug
def test_debug_shows_the_traceback_and_unexpected_errors_are_one_line(tmp_path, capsys,
                                                                      monkeypatch):
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(_with(["order"], 200)))
    with pytest.raises(ValueError, match="order"):
        main(["--debug", "fly", str(bad), "--sim"])
    with pytest.raises(ValueError, match="order"):
        main(["fly", str(bad), "--sim", "--debug"])

    def broken(*args, **kwargs):
        raise RuntimeError("solver\nexploded")

    monkeypatch.setattr("groundstation.flight_plan.load_flight_plan", broken)
    assert main(["fly", str(bad), "--sim"]) == 3
    err = capsys.readouterr().err.strip()
    assert err == ("coopmav fly: unexpected error: RuntimeError: solver exploded (run with "
                   "--debug for the traceback)")
