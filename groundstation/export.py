"""A plan in formats other tools read: GeoJSON, KML and one QGroundControl `.plan` per vehicle.

Everything is geodetic, placed by the mission's `origin` with PX4's map projection
(`offboard.frames.enu_to_geodetic`): each vehicle's planned curve as a polyline, its start
and goal as points, obstacles as polygons (circles and spheres as 48-gons at their
horizontal cross-section, enlarged by the mission's obstacle clearance — the region a vehicle
must keep out of —, polytopes as the convex hull of their horizontal projection).
Altitudes are AMSL in GeoJSON/KML (origin altitude + ENU z) and relative to the planned home
(the mission origin) in the QGC plan, whose items are a NAV_TAKEOFF at the start, the curve
as NAV_WAYPOINTs and a NAV_LAND at the goal — for display and as a fallback mission; the
obstacles go in as exclusion polygons of its geofence.

Pure functions returning plain data or text; `write_exports` is the only I/O.
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import ConvexHull

from offboard.frames import GeodeticPoint, enu_to_geodetic
from planner.mission import Mission
from planner.plan import Plan

FORMATS = ("geojson", "kml", "qgc-plan")

#: MAVLink MAV_CMD / MAV_FRAME values used in QGC plan items (common.xml).
_NAV_WAYPOINT, _NAV_LAND, _NAV_TAKEOFF = 16, 21, 22
_FRAME_GLOBAL_RELATIVE_ALT = 3
_QGC_FIRMWARE_PX4, _QGC_VEHICLE_QUADROTOR = 12, 2
_CIRCLE_SIDES = 48


def origin_of(mission: Mission) -> GeodeticPoint:
    o = mission.origin
    return GeodeticPoint(o.lat_deg, o.lon_deg, o.alt_m)


def _enu3(mission: Mission, p: np.ndarray) -> np.ndarray:
    """(k, d) ENU points → (k, 3): 2-D plans fly at the mission altitude (or 0)."""
    p = np.atleast_2d(np.asarray(p, dtype=float))
    if p.shape[1] == 3:
        return p
    z = mission.altitude if mission.altitude is not None else 0.0
    return np.column_stack([p, np.full(len(p), z)])


def _geodetic(mission: Mission, p_enu: np.ndarray) -> list[GeodeticPoint]:
    origin = origin_of(mission)
    return [enu_to_geodetic(q, origin) for q in _enu3(mission, p_enu)]


def sampled_path(plan: Plan, vehicle_id: int, samples: int) -> np.ndarray:
    """(samples, 3) ENU points of a vehicle's curve at equal time steps over [t0, tf]."""
    if samples < 2:
        raise ValueError(f"samples: need at least 2, got {samples}")
    c = plan.curve(vehicle_id)
    t = np.linspace(c.t0, c.tf, samples)
    return _enu3(plan.mission, np.asarray(c(t)).T)


def obstacle_rings(mission: Mission) -> list[np.ndarray]:
    """Each obstacle's horizontal outline as a closed ring (k, 3) ENU, z at its centre (or the
    mission altitude for 2-D missions); circles grown by the clearance."""
    rings = []
    for ob in mission.obstacles:
        c = np.asarray(ob.center, dtype=float)
        r = ob.radius + mission.obstacle_clearance
        a = np.linspace(0.0, 2.0 * math.pi, _CIRCLE_SIDES + 1)
        xy = np.column_stack([c[0] + r * np.cos(a), c[1] + r * np.sin(a)])
        ring = np.column_stack([xy, np.full(len(xy), c[2])]) if c.size == 3 else xy
        rings.append(_enu3(mission, ring))
    for poly in mission.polytopes:
        v = poly.vertex_array().T  # (m, d)
        hull = ConvexHull(v[:, :2])
        xy = v[hull.vertices, :2]
        xy = np.vstack([xy, xy[:1]])
        z = float(np.mean(v[:, 2])) if v.shape[1] == 3 else None
        rings.append(_enu3(mission, xy) if z is None
                     else np.column_stack([xy, np.full(len(xy), z)]))
    return rings


# --------------------------------------------------------------------------- GeoJSON
def _lonlatalt(points: Sequence[GeodeticPoint]) -> list[list[float]]:
    return [[p.lon_deg, p.lat_deg, p.alt_m] for p in points]


def to_geojson(plan: Plan, samples: int = 200) -> dict[str, Any]:
    """A GeoJSON FeatureCollection (RFC 7946: [lon, lat, alt AMSL]) of the plan."""
    m = plan.mission
    features: list[dict[str, Any]] = []
    for vid in plan.ids:
        path = _geodetic(m, sampled_path(plan, vid, samples))
        props = {"vehicle_id": vid, "t0_s": plan.curve(vid).t0, "tf_s": plan.curve(vid).tf}
        features.append({"type": "Feature", "properties": {**props, "kind": "path"},
                         "geometry": {"type": "LineString", "coordinates": _lonlatalt(path)}})
        for kind, p in (("start", path[0]), ("goal", path[-1])):
            features.append({"type": "Feature", "properties": {"vehicle_id": vid, "kind": kind},
                             "geometry": {"type": "Point", "coordinates": _lonlatalt([p])[0]}})
    for k, ring in enumerate(obstacle_rings(m)):
        features.append({"type": "Feature", "properties": {"kind": "obstacle", "index": k},
                         "geometry": {"type": "Polygon",
                                      "coordinates": [_lonlatalt(_geodetic(m, ring))]}})
    return {"type": "FeatureCollection", "name": m.name, "features": features}


# --------------------------------------------------------------------------- KML
_KML_NS = "http://www.opengis.net/kml/2.2"


def _kml_coords(points: Sequence[GeodeticPoint]) -> str:
    return " ".join(f"{p.lon_deg:.9f},{p.lat_deg:.9f},{p.alt_m:.3f}" for p in points)


def _placemark(doc: ET.Element, name: str, geometry: str, coords: str) -> None:
    pm = ET.SubElement(doc, "Placemark")
    ET.SubElement(pm, "name").text = name
    if geometry == "Polygon":
        g = ET.SubElement(pm, "Polygon")
        ET.SubElement(g, "altitudeMode").text = "absolute"
        ring = ET.SubElement(ET.SubElement(g, "outerBoundaryIs"), "LinearRing")
        ET.SubElement(ring, "coordinates").text = coords
        return
    g = ET.SubElement(pm, geometry)
    ET.SubElement(g, "altitudeMode").text = "absolute"
    ET.SubElement(g, "coordinates").text = coords


def to_kml(plan: Plan, samples: int = 200) -> str:
    """A KML 2.2 document of the plan (altitudes absolute, AMSL)."""
    m = plan.mission
    ET.register_namespace("", _KML_NS)
    root = ET.Element("kml", xmlns=_KML_NS)
    doc = ET.SubElement(root, "Document")
    ET.SubElement(doc, "name").text = m.name
    for vid in plan.ids:
        path = _geodetic(m, sampled_path(plan, vid, samples))
        _placemark(doc, f"vehicle {vid} path", "LineString", _kml_coords(path))
        _placemark(doc, f"vehicle {vid} start", "Point", _kml_coords(path[:1]))
        _placemark(doc, f"vehicle {vid} goal", "Point", _kml_coords(path[-1:]))
    for k, ring in enumerate(obstacle_rings(m)):
        _placemark(doc, f"obstacle {k}", "Polygon", _kml_coords(_geodetic(m, ring)))
    return ET.tostring(root, encoding="unicode", xml_declaration=True)


# --------------------------------------------------------------------------- QGC .plan
def _item(seq: int, command: int, p: GeodeticPoint, rel_alt: float,
          param1: float = 0.0) -> dict[str, Any]:
    return {"type": "SimpleItem", "autoContinue": True, "command": command, "doJumpId": seq,
            "frame": _FRAME_GLOBAL_RELATIVE_ALT,
            "params": [param1, 0, 0, None, p.lat_deg, p.lon_deg, rel_alt]}


def to_qgc_plan(plan: Plan, vehicle_id: int, waypoints: int = 20) -> dict[str, Any]:
    """QGroundControl plan file (format version 1) for one vehicle: takeoff at its start,
    `waypoints` points along its curve, land at its goal; obstacles as fence exclusions."""
    m = plan.mission
    origin = origin_of(m)
    enu = sampled_path(plan, vehicle_id, waypoints)
    geo = _geodetic(m, enu)
    c = plan.curve(vehicle_id)
    duration = c.tf - c.t0
    length = float(np.sum(np.linalg.norm(np.diff(enu, axis=0), axis=1)))
    items = [_item(1, _NAV_TAKEOFF, geo[0], float(enu[0, 2]))]
    items += [_item(k + 2, _NAV_WAYPOINT, g, float(e[2]))
              for k, (g, e) in enumerate(zip(geo[1:-1], enu[1:-1], strict=True))]
    items.append(_item(len(items) + 1, _NAV_LAND, geo[-1], 0.0))
    fences = [{"inclusion": False, "version": 1,
               "polygon": [[p.lat_deg, p.lon_deg] for p in _geodetic(m, ring)[:-1]]}
              for ring in obstacle_rings(m)]
    speed = length / duration if duration > 0 else 0.0
    return {
        "fileType": "Plan", "version": 1, "groundStation": "coopmav",
        "mission": {"version": 2, "firmwareType": _QGC_FIRMWARE_PX4,
                    "vehicleType": _QGC_VEHICLE_QUADROTOR, "cruiseSpeed": speed,
                    "hoverSpeed": speed, "globalPlanAltitudeMode": 1, "items": items,
                    "plannedHomePosition": [origin.lat_deg, origin.lon_deg, origin.alt_m]},
        "geoFence": {"version": 2, "circles": [], "polygons": fences},
        "rallyPoints": {"version": 2, "points": []},
    }


# --------------------------------------------------------------------------- files
def write_exports(plan: Plan, fmt: str, out: str | Path, samples: int = 200) -> list[Path]:
    """Write `plan` as `fmt` (one of FORMATS) into the directory `out`; returns the files."""
    if fmt not in FORMATS:
        raise ValueError(f"export: --format {fmt!r}: expected one of {', '.join(FORMATS)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stem = plan.mission.name
    if fmt == "geojson":
        path = out / f"{stem}.geojson"
        path.write_text(json.dumps(to_geojson(plan, samples), indent=1))
        return [path]
    if fmt == "kml":
        path = out / f"{stem}.kml"
        path.write_text(to_kml(plan, samples))
        return [path]
    paths = []
    for vid in plan.ids:
        path = out / f"{stem}_vehicle_{vid}.plan"
        path.write_text(json.dumps(to_qgc_plan(plan, vid), indent=1))
        paths.append(path)
    return paths
