"""Both copies of PX4's map projection against what a real PX4 SITL reported.

``offboard.frames`` (the bridge) and ``sitl_mock.geo`` (the mock, which imports nothing of the
bridge) each implement PX4's ``MapProjection`` (``src/lib/geo/geo.cpp``). The golden file
``tests/data/px4_projection.json`` holds, for EKF origins up to 100 km from the vehicle at
four latitudes, PX4's GPS_GLOBAL_ORIGIN and GLOBAL_POSITION_INT / LOCAL_POSITION_NED pairs of
one EKF2 update (how they were captured: its ``how`` field and
``tests/data/capture_px4_projection.py``).

Tolerance: GLOBAL_POSITION_INT and GPS_GLOBAL_ORIGIN carry 1e-7° (≤ 0.5e-7° rounding each,
≤ 5.6 mm on the ground), LOCAL_POSITION_NED is float32 (≤ 4 mm rounding at 80 km): 1.5 cm
together, 2 cm allowed; altitudes are whole millimetres in both messages (≤ 1 mm together),
2 mm allowed. A sphere of another radius (WGS-84's 6 378 137 m) misses by metres.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from offboard import frames
from offboard.frames import GeodeticPoint, enu_to_geodetic, geodetic_to_enu, ned_to_enu
from sitl_mock.geo import GeoOrigin

GOLDEN = json.loads((Path(__file__).parent / "data" / "px4_projection.json").read_text())
TOL_M = 0.02
TOL_ALT_M = 0.002
TOL_DEG = TOL_M / (frames.EARTH_RADIUS_M * math.pi / 180.0)


def _cases():
    for record in GOLDEN["origins"]:
        o = record["gps_global_origin"]
        origin = GeodeticPoint.from_mavlink(o["latitude"], o["longitude"], o["altitude"])
        for sample in record["samples"]:
            g, loc = sample["global_position_int"], sample["local_position_ned"]
            yield (origin, GeodeticPoint.from_mavlink(g["lat"], g["lon"], g["alt"]),
                   np.array([loc["x"], loc["y"], loc["z"]]))


CASES = list(_cases())
IDS = [f"{o.lat_deg:.2f},{o.lon_deg:.2f}:{p[0]:.0f},{p[1]:.0f}" for o, _, p in CASES]


def test_golden_file_spans_far_origins_and_latitudes():
    """The reference values test something: origins tens of km away, both hemispheres."""
    far = max(float(np.hypot(p[0], p[1])) for _, _, p in CASES)
    lats = {round(o.lat_deg) for o, _, _ in CASES}
    assert far > 50_000.0
    assert min(lats) < -30 and max(lats) > 60 and any(o.lon_deg < 0 for o, _, _ in CASES)


@pytest.mark.parametrize(("origin", "point", "p_ned"), CASES, ids=IDS)
def test_offboard_frames_matches_px4(origin, point, p_ned):
    p_enu = geodetic_to_enu(point, origin)
    np.testing.assert_allclose(p_enu[:2], ned_to_enu(p_ned)[:2], atol=TOL_M)
    assert p_enu[2] == pytest.approx(-p_ned[2], abs=TOL_ALT_M)
    back = enu_to_geodetic(ned_to_enu(p_ned), origin)
    assert back.lat_deg == pytest.approx(point.lat_deg, abs=TOL_DEG)
    assert back.lon_deg == pytest.approx(point.lon_deg,
                                         abs=TOL_DEG / math.cos(math.radians(point.lat_deg)))
    assert back.alt_m == pytest.approx(point.alt_m, abs=TOL_ALT_M)


@pytest.mark.parametrize(("origin", "point", "p_ned"), CASES, ids=IDS)
def test_sitl_mock_geo_matches_px4(origin, point, p_ned):
    geo = GeoOrigin(origin.lat_deg, origin.lon_deg, origin.alt_m)
    got_ned = geo.to_ned(point.lat_deg, point.lon_deg, point.alt_m)
    np.testing.assert_allclose(got_ned[:2], p_ned[:2], atol=TOL_M)
    assert got_ned[2] == pytest.approx(p_ned[2], abs=TOL_ALT_M)
    lat, lon, alt = geo.to_geodetic(p_ned)
    assert float(lat) == pytest.approx(point.lat_deg, abs=TOL_DEG)
    assert float(lon) == pytest.approx(point.lon_deg,
                                       abs=TOL_DEG / math.cos(math.radians(point.lat_deg)))
    assert float(alt) == pytest.approx(point.alt_m, abs=TOL_ALT_M)


def test_another_earth_radius_misses_the_reference(monkeypatch):
    """The golden values pin the radius: WGS-84's equatorial radius is metres off at 80 km."""
    monkeypatch.setattr(frames, "EARTH_RADIUS_M", 6_378_137.0)
    worst = max(float(np.max(np.abs(geodetic_to_enu(pt, o) - ned_to_enu(p))))
                for o, pt, p in CASES)
    assert worst > 1.0
