"""Capture PX4's map projection from a real PX4 SITL into ``px4_projection.json``.

Run once per PX4 build, by hand (it is not a test), against one PX4 SITL instance in its
own network namespace; the script reads, per EKF origin, what PX4 itself reports::

    export PX4_SITL_NETNS=capture9 PX4_SITL_FIRST=9 PX4_SITL_STATE=/tmp/px4-capture9
    for base in "47.397742 8.545594 488" "69.6496 18.956 10" "-33.8688 151.2093 40" \\
                "61.2181 -149.9003 30"; do
        read -r PX4_SITL_LAT0 PX4_SITL_LON0 PX4_SITL_ALT0 <<<"$base"
        export PX4_SITL_LAT0 PX4_SITL_LON0 PX4_SITL_ALT0
        px4-sitl start 1 && px4-sitl wait
        ip netns exec capture9 python tests/data/capture_px4_projection.py --port 14549 \\
            --append tests/data/px4_projection.json
        px4-sitl stop
    done
    ip netns delete capture9

The vehicle sits on the ground at its home. For each offset (north, east) in metres the
script sends SET_GPS_GLOBAL_ORIGIN with the origin moved by that offset (PX4
``mavlink_receiver.cpp`` ``handle_message_set_gps_global_origin`` → EKF2
``setEkfGlobalOrigin``, which keeps the global position and re-expresses the local one
about the new origin), then records GPS_GLOBAL_ORIGIN and the GLOBAL_POSITION_INT /
LOCAL_POSITION_NED pairs that carry the same ``time_boot_ms`` (both come from one EKF2
update). The local position is then PX4's ``MapProjection::project`` of the global one
about the origin (``src/lib/geo/geo.cpp``), in float32 as PX4 publishes it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

# (north, east) offsets of the EKF origin from the vehicle, m: the vehicle's local position
# is then roughly minus these. 0 first (PX4's own origin at boot, the vehicle's home).
OFFSETS_NE_M = ((0.0, 0.0), (-1_500.0, 2_500.0), (20_000.0, -35_000.0), (-80_000.0, -60_000.0))
SAMPLES_PER_ORIGIN = 3


def _wait(conn, kind: str, timeout_s: float, cond=lambda m: True):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = conn.recv_match(type=kind, blocking=True, timeout=0.5)
        if msg is not None and cond(msg):
            return msg
    raise TimeoutError(f"no {kind} in {timeout_s} s")


def _origin(conn):
    conn.mav.command_long_send(conn.target_system, 1, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE,
                               0, mavutil.mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
                               0, 0, 0, 0, 0, 0)
    return _wait(conn, "GPS_GLOBAL_ORIGIN", 10.0)


def _pairs(conn, n: int) -> list[dict]:
    """n GLOBAL_POSITION_INT / LOCAL_POSITION_NED pairs with equal time_boot_ms."""
    globals_by_t: dict[int, object] = {}
    locals_by_t: dict[int, object] = {}
    out: list[dict] = []
    deadline = time.monotonic() + 30.0
    while len(out) < n and time.monotonic() < deadline:
        msg = conn.recv_match(type=["GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"],
                              blocking=True, timeout=0.5)
        if msg is None:
            continue
        table = globals_by_t if msg.get_type() == "GLOBAL_POSITION_INT" else locals_by_t
        table[msg.time_boot_ms] = msg
        t = msg.time_boot_ms
        if t in globals_by_t and t in locals_by_t:
            g, loc = globals_by_t.pop(t), locals_by_t.pop(t)
            out.append({"time_boot_ms": t,
                        "global_position_int": {"lat": g.lat, "lon": g.lon, "alt": g.alt},
                        "local_position_ned": {"x": loc.x, "y": loc.y, "z": loc.z}})
            time.sleep(0.3)   # spread the samples over EKF noise
    if len(out) < n:
        raise TimeoutError("GLOBAL_POSITION_INT / LOCAL_POSITION_NED pairs not found")
    return out


def capture(port: int) -> list[dict]:
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=245)
    conn.wait_heartbeat(timeout=30)
    for name in ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"):
        msg_id = getattr(mavutil.mavlink, f"MAVLINK_MSG_ID_{name}")
        conn.mav.command_long_send(conn.target_system, 1,
                                   mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                   msg_id, 50_000, 0, 0, 0, 0, 0)
    home = _origin(conn)
    here = _wait(conn, "GLOBAL_POSITION_INT", 10.0)
    lat0, lon0, alt0 = here.lat * 1e-7, here.lon * 1e-7, home.altitude * 1e-3
    records = []
    for north, east in OFFSETS_NE_M:
        origin = home
        if (north, east) != (0.0, 0.0):
            lat = lat0 + math.degrees(north / 6_371_000.0)
            lon = lon0 + math.degrees(east / (6_371_000.0 * math.cos(math.radians(lat0))))
            for _attempt in range(10):   # PX4 sends GPS_GLOBAL_ORIGIN when it changes
                conn.mav.set_gps_global_origin_send(conn.target_system, round(lat * 1e7),
                                                    round(lon * 1e7), round(alt0 * 1e3) + 7_000,
                                                    int(time.time() * 1e6))
                try:
                    origin = _wait(conn, "GPS_GLOBAL_ORIGIN", 3.0,
                                   lambda m, lat=lat: abs(m.latitude - round(lat * 1e7)) <= 1)
                    break
                except TimeoutError:
                    continue
            else:
                raise TimeoutError("PX4 did not take the new GPS_GLOBAL_ORIGIN")
            time.sleep(1.0)
        records.append({
            "gps_global_origin": {"latitude": origin.latitude, "longitude": origin.longitude,
                                  "altitude": origin.altitude},
            "samples": _pairs(conn, SAMPLES_PER_ORIGIN),
        })
        print(f"origin {origin.latitude} {origin.longitude}: {records[-1]['samples'][0]}",
              file=sys.stderr)
    return records


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, required=True, help="udpin port of PX4's API link")
    parser.add_argument("--append", type=Path, required=True, help="golden JSON file")
    parser.add_argument("--px4", default="PX4-Autopilot 752ecd3d1baddf7fa01da6bd424fc71e2bcc2f6f "
                        "px4_sitl_default, SIH", help="the PX4 build, recorded in the file")
    args = parser.parse_args()
    doc = (json.loads(args.append.read_text()) if args.append.exists()
           else {"px4": args.px4, "how": __doc__.strip(), "origins": []})
    doc["origins"].extend(capture(args.port))
    args.append.write_text(json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
