"""Plan exports read back by real parsers: GeoJSON (`geojson`), KML (`fastkml`) and QGC plan
files (JSON schema of QGC's documented plan format), and placed where the mission says."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import geojson
import jsonschema
import numpy as np
import pytest
from fastkml import kml

from groundstation.export import to_geojson, to_kml, to_qgc_plan, write_exports
from offboard.frames import GeodeticPoint, geodetic_to_enu
from planner.mission import mission_from_dict
from scenarios.generate import straight_plan

SCHEMA = json.loads((Path(__file__).parent / "data" / "qgc_plan.schema.json").read_text())
ORIGIN = {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0}


@pytest.fixture(scope="module")
def plan():
    mission = mission_from_dict({
        "name": "yard", "origin": ORIGIN, "dynamics": {"model": "multirotor"},
        "timing": {"kind": "fixed", "t_final": 10.0}, "order": 5, "obstacle_clearance": 1.0,
        "obstacles": [{"center": [10.0, 5.0, 5.0], "radius": 2.0},
                      {"vertices": [[20.0, 0.0, 0.0], [24.0, 0.0, 0.0], [22.0, 3.0, 0.0],
                                    [20.0, 0.0, 9.0], [24.0, 0.0, 9.0], [22.0, 3.0, 9.0],
                                    [22.0, 1.0, 4.0]]}],
        "vehicles": [{"id": 1, "start": [0.0, 0.0, 5.0], "goal": [30.0, 0.0, 5.0]},
                     {"id": 2, "start": [0.0, 10.0, 8.0], "goal": [30.0, 10.0, 8.0]}]})
    return straight_plan(mission)


def _enu(lon, lat, alt):
    return geodetic_to_enu(GeodeticPoint(lat, lon, alt), GeodeticPoint(**{
        "lat_deg": ORIGIN["lat_deg"], "lon_deg": ORIGIN["lon_deg"], "alt_m": ORIGIN["alt_m"]}))


def test_geojson_is_valid_and_puts_every_curve_where_the_plan_has_it(plan):
    text = json.dumps(to_geojson(plan, samples=50))
    parsed = geojson.loads(text)
    assert parsed.is_valid, parsed.errors()
    obj = json.loads(text)  # full precision (geojson rounds to 1e-6 deg, ~0.1 m)
    paths = [f for f in obj["features"] if f["properties"]["kind"] == "path"]
    assert [f["properties"]["vehicle_id"] for f in paths] == [1, 2]
    for f in paths:
        c = plan.curve(f["properties"]["vehicle_id"])
        t = np.linspace(c.t0, c.tf, 50)
        back = np.array([_enu(*xyz) for xyz in f["geometry"]["coordinates"]])
        np.testing.assert_allclose(back, np.asarray(c(t)).T, atol=1e-3)
    obstacles = [f for f in obj["features"] if f["properties"]["kind"] == "obstacle"]
    assert len(obstacles) == 2 and all(f["geometry"]["type"] == "Polygon" for f in obstacles)
    ring = np.array([_enu(*xyz) for xyz in obstacles[0]["geometry"]["coordinates"][0]])
    r = np.linalg.norm(ring[:, :2] - [10.0, 5.0], axis=1)  # radius 2 + clearance 1
    np.testing.assert_allclose(r, 3.0, atol=1e-3)
    hull = np.array([_enu(*xyz) for xyz in obstacles[1]["geometry"]["coordinates"][0]])
    assert len(hull) == 4  # 3 hull vertices (the interior point dropped), closed


def test_kml_parses_with_a_kml_library_and_holds_paths_points_and_polygons(plan):
    doc = kml.KML.from_string(to_kml(plan, samples=30).encode())
    placemarks = list(doc.features[0].features)
    names = [p.name for p in placemarks]
    assert names[:3] == ["vehicle 1 path", "vehicle 1 start", "vehicle 1 goal"]
    assert {"obstacle 0", "obstacle 1"} <= set(names)
    path = placemarks[0].geometry
    assert len(path.coords) == 30
    lon, lat, alt = path.coords[-1]
    np.testing.assert_allclose(_enu(lon, lat, alt), [30.0, 0.0, 5.0], atol=1e-3)


def test_qgc_plans_match_the_documented_format_and_fly_the_curve(plan):
    for vid in plan.ids:
        doc = to_qgc_plan(plan, vid, waypoints=12)
        jsonschema.validate(doc, SCHEMA)
        items = doc["mission"]["items"]
        assert [i["command"] for i in (items[0], items[-1])] == [22, 21]  # takeoff … land
        assert len(items) == 12 and [i["doJumpId"] for i in items] == list(range(1, 13))
        c = plan.curve(vid)
        first = items[0]["params"]
        np.testing.assert_allclose(_enu(first[5], first[4], ORIGIN["alt_m"] + first[6]),
                                   c.start, atol=1e-3)
        assert len(doc["geoFence"]["polygons"]) == 2
        assert not any(p["inclusion"] for p in doc["geoFence"]["polygons"])
        assert doc["mission"]["cruiseSpeed"] == pytest.approx(30.0 / 10.0, rel=1e-3)


def test_the_cli_writes_each_format_and_refuses_an_unknown_one(plan, tmp_path):
    plan_path = tmp_path / "plan.json"
    plan.save(plan_path)
    for fmt, count in (("geojson", 1), ("kml", 1), ("qgc-plan", 2)):
        out = tmp_path / fmt
        r = subprocess.run([sys.executable, "-m", "groundstation", "export", str(plan_path),
                            "--format", fmt, "--out", str(out)],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert len(list(out.iterdir())) == count
        assert all(line.startswith("wrote ") for line in r.stdout.splitlines())
    with pytest.raises(ValueError, match="expected one of"):
        write_exports(plan, "shapefile", tmp_path)


def test_a_two_dimensional_plan_flies_at_the_mission_altitude(tmp_path):
    mission = mission_from_dict({
        "name": "flat", "origin": ORIGIN, "dynamics": {"model": "integrator", "dim": 2},
        "altitude": 12.0, "timing": {"kind": "fixed", "t_final": 5.0},
        "vehicles": [{"id": 3, "start": [0.0, 0.0], "goal": [10.0, 0.0]}]})
    plan = straight_plan(mission)
    [path] = write_exports(plan, "geojson", tmp_path)
    coords = json.loads(path.read_text())["features"][0]["geometry"]["coordinates"]
    assert all(math.isclose(c[2], ORIGIN["alt_m"] + 12.0, abs_tol=1e-9) for c in coords)
