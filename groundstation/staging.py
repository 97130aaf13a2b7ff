"""Staging: what each vehicle flies from where it is to its plan start, and the checks that
must pass before anything arms.

Every check is a pure function over the plan and what the links report (no I/O), called
from `groundstation.fly.GroundStation.preflight`, and raises `PreflightError` naming the
vehicle, the figure and the bound:

- the mission frame is placed on Earth: `check_origin` (the mission's `origin` must not be
  left at its default, unless it is taken from a vehicle); `check_ekf_origins` (each
  vehicle's EKF origin within a tolerance of the mission origin);
- the plan stays inside the mission's geofence (`mission_geofence`, `check_geofence`,
  certified per coordinate on the Bernstein curves, P2 + subdivision);
- each staging transit is short and slow enough (`check_transit_bounds`) and the transits
  keep E between vehicles (`check_transits`, certified, P2);
- the vehicle is healthy by what PX4 publishes (`health_problems`: SYS_STATUS sensor
  health and the pre-arm bit, GPS fix, estimator flags, home, battery) and its
  offboard-loss failsafe does something useful (`offboard_loss_failsafe`: COM_OF_LOSS_T,
  COM_OBL_RC_ACT).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from groundstation import settings
from offboard import frames
from offboard.agent import AgentConfig, transit_segment
from offboard.control import VirtualTarget
from offboard.frames import GeodeticPoint
from offboard.link import (
    PREARM_CHECK_BIT,
    WARNING_SEVERITY,
    StatusText,
    VehicleHealth,
    sensor_names,
)
from planner import extrema
from planner.bernstein import Bernstein
from planner.distance import pairwise_temporal_distance
from planner.mission import Mission
from planner.plan import Plan


class PreflightError(ValueError):
    """A vehicle or the staging is not fit to fly; the message names the vehicle and URL."""


@dataclass(frozen=True)
class PreflightLimits:
    """Bounds of the pre-flight checks (SI units).

    max_transit_m: farthest a vehicle may be from its plan start (the staging transit flies
    that far unplanned). max_transit_speed_mps: fastest the transit may fly (None: the
    agent's transit speed bound). origin_tolerance_m: largest distance between a vehicle's
    EKF origin and the mission origin. min_battery_pct: least charge to take off with.
    max_offboard_loss_s: longest COM_OF_LOSS_T accepted (PX4 keeps flying the last rates
    and thrust that long after the setpoints stop). boot_timeout_s: how long a booting
    vehicle is waited for. health_timeout_s: how long a health problem may last before it
    refuses the vehicle (the health messages come at 0.5–5 Hz, and PX4 sets its last health
    bits a moment after it stops reporting UNINIT).
    """

    max_transit_m: float = settings.MAX_TRANSIT_M
    max_transit_speed_mps: float | None = None
    origin_tolerance_m: float = settings.ORIGIN_TOLERANCE_M
    min_battery_pct: float = settings.MIN_BATTERY_PCT
    max_offboard_loss_s: float = 2.0
    boot_timeout_s: float = settings.BOOT_TIMEOUT_S
    health_timeout_s: float = 5.0

    def __post_init__(self) -> None:
        for name in ("max_transit_m", "origin_tolerance_m", "max_offboard_loss_s",
                     "boot_timeout_s", "health_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"PreflightLimits.{name} must be finite and > 0, got {value}")
        if self.max_transit_speed_mps is not None and not (
                math.isfinite(self.max_transit_speed_mps) and self.max_transit_speed_mps > 0):
            raise ValueError("PreflightLimits.max_transit_speed_mps must be finite and > 0, "
                             f"got {self.max_transit_speed_mps}")
        if not 0.0 <= self.min_battery_pct <= 100.0:
            raise ValueError(f"PreflightLimits.min_battery_pct must be in [0, 100], got "
                             f"{self.min_battery_pct}")


def mission_origin(plan: Plan) -> GeodeticPoint:
    o = plan.mission.origin
    return GeodeticPoint(o.lat_deg, o.lon_deg, o.alt_m)


def check_origin(mission: Mission) -> None:
    """PreflightError if the mission's origin was left at its default (0°, 0°, 0 m): real
    vehicles would be placed thousands of km from where the plan is."""
    if mission.origin_is_default:
        o = mission.origin
        raise PreflightError(
            f"mission {mission.name!r}: origin is left at its default ({o.lat_deg:g}, "
            f"{o.lon_deg:g}, {o.alt_m:g}), so the plan is nowhere near real vehicles: give "
            "the mission's origin {lat_deg, lon_deg, alt_m} (where its ENU frame sits), or "
            "take it from a vehicle with --origin-from-vehicle ID")


def check_ekf_origins(origin: GeodeticPoint, vehicle_origins: Mapping[int, GeodeticPoint],
                      tolerance_m: float) -> None:
    """PreflightError if a vehicle's EKF origin (GPS_GLOBAL_ORIGIN / HOME_POSITION) is
    farther than tolerance_m from the mission origin (the worst one is named)."""
    worst = None
    for vid, o in vehicle_origins.items():
        d = frames.geodetic_to_enu(o, origin)
        dist = float(np.linalg.norm(d))
        if dist > tolerance_m and (worst is None or dist > worst[0]):
            worst = (dist, vid, o, d)
    if worst is not None:
        dist, vid, o, d = worst
        raise PreflightError(
            f"vehicle {vid}: its EKF origin ({o.lat_deg:.7f}, {o.lon_deg:.7f}, {o.alt_m:.1f} "
            f"m) is {_km(dist)} from the mission origin ({origin.lat_deg:.7f}, "
            f"{origin.lon_deg:.7f}, {origin.alt_m:.1f} m; east {d[0]:.0f} m, north "
            f"{d[1]:.0f} m, up {d[2]:.0f} m), more than the {tolerance_m:g} m tolerance: is "
            "the mission's origin where the vehicles are?")


def _km(dist_m: float) -> str:
    return f"{dist_m / 1000.0:,.1f} km" if dist_m >= 10_000.0 else f"{dist_m:.1f} m"


# ------------------------------------------------------------------------- geofence
@dataclass(frozen=True)
class Geofence:
    """An axis-aligned box lo..hi in mission ENU (m, shape (dim,)); `source` says where it
    came from (for messages)."""

    lo: np.ndarray
    hi: np.ndarray
    source: str

    def describe(self) -> str:
        lo = ", ".join(f"{x:.1f}" for x in self.lo)
        hi = ", ".join(f"{x:.1f}" for x in self.hi)
        return f"[{lo}] .. [{hi}] m ({self.source})"


def mission_geofence(mission: Mission) -> Geofence:
    """The mission's geofence (`planner.mission.GeofenceSpec`): the given box, else the
    bounding box of every start, goal and obstacle (spheres/circles by their extent,
    polytopes by their vertices) grown by `margin`; then `floor` / `ceiling` on z, the
    floor defaulting to the mission's `altitude_floor` (the ground) for 3-D missions."""
    g = mission.geofence
    if g.min is not None:
        lo, hi, source = np.array(g.min, float), np.array(g.max, float), "given in the mission"
    else:
        points = [np.asarray(p, float) for v in mission.vehicles for p in (v.start, v.goal)]
        for ob in mission.obstacles:
            c = np.asarray(ob.center, float)
            points += [c - ob.radius - mission.obstacle_clearance,
                       c + ob.radius + mission.obstacle_clearance]
        for poly in mission.polytopes:
            points += list(poly.vertex_array().T)
        pts = np.array(points)
        lo, hi = pts.min(axis=0) - g.margin, pts.max(axis=0) + g.margin
        source = f"starts, goals and obstacles + {g.margin:g} m"
    if g.floor is not None:
        lo[2] = g.floor
    elif lo.size == 3:  # no lower than the mission's ground (`altitude_floor`)
        lo[2] = max(lo[2], mission.altitude_floor)
    if g.ceiling is not None:
        hi[2] = g.ceiling
    if g.floor is not None or g.ceiling is not None:
        source += ", floor/ceiling given"
    return Geofence(lo, hi, source)


def check_geofence(fence: Geofence, curves: Mapping[int, Sequence[Bernstein]],
                   what: str = "plan", tol: float = 1e-3) -> None:
    """PreflightError if a curve of `curves` (vehicle id → its segments) leaves the fence.
    A coordinate whose control points are all inside is inside (convex hull, P2); otherwise
    its certified extrema (`planner.extrema`, bracket ≤ tol) decide, and the worst
    excursion is named with where and when it happens."""
    worst = None
    axes = "xyz"
    for vid, segments in curves.items():
        for seg in segments:
            for j in range(seg.dim):
                c = seg.cpts[j]
                if c.min() >= fence.lo[j] and c.max() <= fence.hi[j]:
                    continue
                poly = seg[j]
                for ext, bound, sign in ((extrema.minimize(poly, tol), fence.lo[j], -1.0),
                                         (extrema.maximize(poly, tol), fence.hi[j], 1.0)):
                    out = sign * (ext.value - bound)
                    if out > 0.0 and (worst is None or out > worst[0]):
                        worst = (out, vid, axes[j], ext.value, ext.t, bound)
    if worst is not None:
        out, vid, axis, value, t, bound = worst
        raise PreflightError(
            f"vehicle {vid}: the {what} leaves the geofence {fence.describe()}: "
            f"{axis} = {value:.2f} m at t = {t:.2f} s, {out:.2f} m beyond {bound:.2f} m")


# ------------------------------------------------------------------------- transits


def agent_segments(curve: Bernstein, rate_hz: float) -> list[Bernstein]:
    """What the agent tracks for one plan curve: the curve itself, preceded by a hover of
    one setpoint period (1/rate_hz s of virtual time) at its start when the curve leaves
    rest with non-zero acceleration.

    Why a hover: the agent's transit (`offboard.agent.transit_segment`) ends on its target's
    start state (p, ṗ, p̈). Arriving at rest with p̈ = a ≠ 0 forces the quintic to approach
    from the side of a, an excursion of a T²/20 (metres: 18 m for a = 4 m/s² over a 9.5 s
    climb); any path into (p, 0, a) passes p + a τ²/2 just before, so no transit avoids it.
    Ending the transit on a hover instead leaves only a step of a in p̈_d at the plan's
    start, which the VT law absorbs.

    Why one period: the transit needs the hover as the target's start *state*; its length
    does nothing for the transit. What the length does is start this vehicle's virtual
    time that much before the plan, while curves needing no hover start at their t0, so
    the fleet begins TRACK with γ disagreeing by it and law (6.5) spends the start of the
    mission removing that coordination error (targets at unequal γ are not E apart). One
    period is the least the setpoint stream resolves — the first TRACK setpoint is the
    hover, the next is on the plan — and no more than the one-cycle spread of TRACK
    starts among agents that run on their own cycles (`coopmav agent`).
    """
    if not (math.isfinite(rate_hz) and rate_hz > 0.0):
        raise ValueError(f"rate_hz must be finite and > 0, got {rate_hz}")
    d = VirtualTarget([curve]).at(curve.t0)
    if np.linalg.norm(d.v_enu) > 1e-9 or np.linalg.norm(d.a_enu) < 1e-9:
        return [curve]
    p = curve.start
    return [Bernstein(np.column_stack([p, p]), curve.t0 - 1.0 / rate_hz, curve.t0), curve]


def staging_transits(plan: Plan, p0_enu: np.ndarray, t0: float, t_start: float,
                     config: AgentConfig) -> list[Bernstein]:
    """The transit each agent will fly (`transit_segment`), from p0_enu (n, 3) at t0 to
    the start of its `agent_segments`, all stretched to end at t_start when that is later."""
    out = []
    for i, c in enumerate(plan.curves):
        target = VirtualTarget(agent_segments(c, config.rate_hz))
        start = target.at(target.t_start + 1e-9)
        seg = transit_segment(p0_enu[i], start, t0, config)
        if t_start > seg.tf:
            seg = transit_segment(p0_enu[i], start, t0,
                                  dataclasses.replace(config, transit_min_s=t_start - t0))
        out.append(seg)
    return out


def check_transits(plan: Plan, transits: Sequence[Bernstein]) -> None:
    """PreflightError if two staging transits come closer than E (certified, P2)."""
    E = plan.mission.separation.distance
    if len(transits) < 2 or E <= 0.0:
        return
    d = pairwise_temporal_distance(list(transits), 1e-3).lower  # they share [t0, t_start]
    ids = plan.ids
    bad = [(d[a, b], ids[a], ids[b]) for a in range(len(ids)) for b in range(a + 1, len(ids))
           if d[a, b] < E]
    if bad:
        dist, a, b = min(bad)
        raise PreflightError(f"staging: the transits of vehicles {a} and {b} to their plan "
                             f"starts come {dist:.2f} m apart (< E = {E:g} m); move them or "
                             "fly them to their starts one at a time")


def check_transit_bounds(ids: Sequence[int], p0_enu: np.ndarray, transits: Sequence[Bernstein],
                         max_transit_m: float, max_speed_mps: float) -> None:
    """PreflightError if a vehicle is farther than max_transit_m from its plan start (the
    transit's end) or its transit flies faster than max_speed_mps (certified maximum of
    ‖ṗ‖, `planner.extrema.max_speed`): the transit is flown unplanned and uncoordinated."""
    for vid, p0, seg in zip(ids, p0_enu, transits, strict=True):
        d = seg.end - np.asarray(p0, float)
        dist = float(np.linalg.norm(d))
        if dist > max_transit_m:
            raise PreflightError(
                f"vehicle {vid} is {_km(dist)} from its plan start (east {d[0]:.1f} m, north "
                f"{d[1]:.1f} m, up {d[2]:.1f} m), farther than --max-transit-m "
                f"{max_transit_m:g} m: move it there, or check the mission's origin and "
                "start positions")
        speed = extrema.max_speed(seg, 1e-3).value
        if speed > max_speed_mps * (1.0 + 1e-6):
            raise PreflightError(
                f"vehicle {vid}: its transit to the plan start needs {speed:.2f} m/s, more "
                f"than {max_speed_mps:g} m/s (the plan starts fast: {_speed_at_start(seg):.2f} "
                "m/s); start the plan from rest or allow a faster transit")


def _speed_at_start(seg: Bernstein) -> float:
    """Speed (m/s) at the end of a transit, where the plan starts."""
    return float(np.linalg.norm(seg.diff().end)) if seg.degree > 0 else 0.0


# ------------------------------------------------------------------------- vehicle health
#: ESTIMATOR_STATUS_FLAGS the flight needs (attitude, horizontal and vertical velocity,
#: relative horizontal and absolute vertical position), and the ones that condemn it (GPS
#: glitch, accelerometer error). CONST_POS_MODE (0x80) is not one: PX4 SITL reports flags
#: 0x3ff, it included, at rest on the ground with a 3-D fix.
ESTIMATOR_NEEDED = {0x01: "attitude", 0x02: "horizontal velocity", 0x04: "vertical velocity",
                    0x08: "horizontal position", 0x20: "vertical position"}
ESTIMATOR_BAD = {0x400: "GPS glitch", 0x800: "accelerometer error"}
GPS_FIX_NAMES = {0: "none (no GPS)", 1: "none", 2: "2-D", 3: "3-D", 4: "DGPS", 5: "RTK float",
                 6: "RTK fixed", 7: "static", 8: "PPP"}


def health_problems(h: VehicleHealth, min_battery_pct: float) -> list[str]:
    """Why a vehicle is not fit to arm, from what PX4 publishes (empty: fit). SYS_STATUS:
    sensors present and enabled but unhealthy, PX4's pre-arm bit (its arming checks);
    GPS_RAW_INT: a 3-D fix; ESTIMATOR_STATUS (when streamed): the flags the flight needs;
    HOME_POSITION received; battery charge (when reported)."""
    out = []
    if h.sensors_health is None:
        out.append("no SYS_STATUS (sensor health unknown)")
    else:
        bad = h.unhealthy_sensors
        if bad:
            out.append(f"unhealthy: {sensor_names(bad)}")
        if not h.sensors_health & PREARM_CHECK_BIT:
            out.append("PX4's arming checks do not pass (SYS_STATUS pre-arm bit clear)")
    if h.gps_fix_type is None:
        out.append("no GPS_RAW_INT (GPS fix unknown)")
    elif h.gps_fix_type < 3:
        out.append(f"GPS fix {GPS_FIX_NAMES.get(h.gps_fix_type, h.gps_fix_type)} "
                   f"({h.gps_satellites} satellites), a 3-D fix is needed")
    if h.estimator_flags is not None:
        missing = [name for bit, name in ESTIMATOR_NEEDED.items() if not h.estimator_flags & bit]
        if missing:
            out.append("estimator has no valid " + ", ".join(missing))
        flagged = [name for bit, name in ESTIMATOR_BAD.items() if h.estimator_flags & bit]
        if flagged:
            out.append("estimator reports " + ", ".join(flagged))
    if not h.home_known:
        out.append("no home position (HOME_POSITION)")
    pct = h.battery_remaining_pct
    if pct is not None and pct >= 0 and pct < min_battery_pct:
        out.append(f"battery at {pct} % (< {min_battery_pct:g} %)")
    return out


class OffboardLossAction(NamedTuple):
    """One COM_OBL_RC_ACT value: its short name, what PX4 then does, and whether that is
    any use with no pilot on the sticks."""

    name: str
    what: str
    useful: bool


#: What PX4 does when the offboard setpoints stop, by COM_OBL_RC_ACT (PX4
#: `src/modules/commander/failsafe/failsafe.cpp`, `fromOffboardLossActParam`).
OFFBOARD_LOSS_ACTIONS = {
    0: OffboardLossAction("position hold", "switches to Position mode and hovers where it is",
                          True),
    1: OffboardLossAction("altitude hold", "switches to Altitude mode, which holds no "
                          "position without a pilot", False),
    2: OffboardLossAction("stabilized", "switches to Stabilized mode, which holds neither "
                          "position nor altitude without a pilot", False),
    3: OffboardLossAction("return", "returns to launch (RTL)", True),
    4: OffboardLossAction("land", "lands where it is", True),
    5: OffboardLossAction("hold", "holds where it is (AUTO.LOITER)", True),
    6: OffboardLossAction("terminate", "terminates the flight (motors off: it falls)", False),
    7: OffboardLossAction("disarm", "disarms (motors off: it falls)", False),
}
#: What PX4 does when it stops hearing our GCS heartbeat, by NAV_DLL_ACT.
DATALINK_LOSS_ACTIONS = {0: "does nothing more", 1: "holds", 2: "returns to launch", 3: "lands",
                         5: "terminates the flight", 6: "disarms"}


def offboard_loss_failsafe(params: Mapping[str, float], max_loss_s: float) -> tuple[str, str]:
    """(what PX4 will do when coopmav's setpoints stop, why that is refused or "") from the
    vehicle's COM_OF_LOSS_T / COM_OBL_RC_ACT (and NAV_DLL_ACT / COM_DL_LOSS_T if read).
    Refused: an action that holds no position without a pilot or drops the vehicle, an
    unknown action, a COM_OF_LOSS_T that is not positive or longer than max_loss_s (PX4
    flies the last rates and thrust until then), or parameters that were not read."""
    loss_t, action = params.get("COM_OF_LOSS_T"), params.get("COM_OBL_RC_ACT")
    if loss_t is None or action is None:
        missing = [n for n, v in (("COM_OF_LOSS_T", loss_t), ("COM_OBL_RC_ACT", action))
                   if v is None]
        return ("unknown", f"its offboard-loss failsafe is unknown ({', '.join(missing)} not "
                "read)")
    known = OFFBOARD_LOSS_ACTIONS.get(int(action))
    what, useful = (known.what, known.useful) if known else (
        f"does action {int(action)} (unknown)", False)
    text = (f"if coopmav's setpoints stop, PX4 {what} after {loss_t:g} s (COM_OF_LOSS_T "
            f"{loss_t:g}, COM_OBL_RC_ACT {int(action)})")
    dll, dll_t = params.get("NAV_DLL_ACT"), params.get("COM_DL_LOSS_T")
    if dll is not None:
        text += (f"; without coopmav's heartbeat for {dll_t:g} s it "
                 f"{DATALINK_LOSS_ACTIONS.get(int(dll), f'does action {int(dll)}')} "
                 f"(NAV_DLL_ACT {int(dll)})" if dll_t is not None else "")
    if not useful:
        return text, f"COM_OBL_RC_ACT {int(action)}: PX4 {what}; set it to 4 (land), 5 " \
                     "(hold), 3 (return) or 0 (position)"
    if not 0.0 < loss_t <= max_loss_s:
        return text, (f"COM_OF_LOSS_T {loss_t:g} s: PX4 would keep flying the last setpoint "
                      f"that long; at most {max_loss_s:g} s is accepted")
    return text, ""


def px4_words(texts: Sequence[StatusText], since: float = -math.inf, limit: int = 3) -> str:
    """"; PX4 says: …" with the last `limit` refusals/warnings (severity ≤ WARNING) received
    at or after `since`, or "" if there are none."""
    said = [st.text for st in texts if st.severity <= WARNING_SEVERITY and st.t >= since]
    said = list(dict.fromkeys(reversed(said)))[:limit][::-1]  # repeats once, latest last
    return "; PX4 says: " + " | ".join(said) if said else ""
