"""Certification of a plan's whole-curve constraints with exact Bernstein algorithms.

After every solve each constraint is re-checked on the continuous curves — not on
coefficients, not on samples — with certified brackets [lower, upper] from
`planner.extrema` (speed/acceleration extrema), `planner.distance` (curve-point, all-pairs
temporal and spatial curve-curve distances, eq. 2.4/2.5)
and `planner.rational` (unicycle turn rate, eq. 3.18). A certificate's `margin` is the
worst case over its bracket: margin >= 0 proves the constraint for all t; margin < 0 means
it may fail (by at most |margin|).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from planner import distance, extrema, rational
from planner.bernstein import Bernstein
from planner.mission import Mission

#: Default absolute bracket width of every certified extremum (units of the quantity).
DEFAULT_TOL = 1e-6


@dataclass(frozen=True)
class Certificate:
    """One certified constraint.

    kind: speed_max | speed_min | accel_max | turn_rate | obstacle | temporal | spatial.
    subject: what it is about ("vehicle 3", "vehicle 3 / obstacle 1" (a circle/sphere,
    distance from its centre), "vehicle 3 / polytope 0" (distance from its hull),
    "vehicles 2-5").
    sense: "max" (quantity <= bound) or "min" (quantity >= bound).
    lower, upper: certified bracket of the extreme value of the quantity (SI units).
    bound: the limit. t: time(s) (s) where the extreme value is attained.
    ids: ids of the vehicles involved (one, or two for separation).
    margin: bound - upper (max) or lower - bound (min); >= 0 proves the constraint.
    """

    kind: str
    subject: str
    sense: str
    lower: float
    upper: float
    bound: float
    t: tuple[float, ...]
    ids: tuple[int, ...] = ()

    @property
    def margin(self) -> float:
        return self.bound - self.upper if self.sense == "max" else self.lower - self.bound

    @property
    def ok(self) -> bool:
        return self.margin >= 0.0

    def describe(self) -> str:
        """A one-line human-readable statement, e.g. for CLI errors."""
        rel = "<=" if self.sense == "max" else ">="
        val = self.upper if self.sense == "max" else self.lower
        at = ", ".join(f"{x:.3f}" for x in self.t)
        state = "ok" if self.ok else f"VIOLATED by {-self.margin:.4g}"
        return (f"{self.kind} {self.subject}: {val:.6g} {rel} {self.bound:.6g} "
                f"(t = {at} s) {state}")

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "subject": self.subject, "sense": self.sense,
                "lower": float(self.lower), "upper": float(self.upper),
                "bound": float(self.bound), "t": [float(x) for x in self.t],
                "ids": [int(x) for x in self.ids], "margin": float(self.margin),
                "ok": bool(self.ok)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Certificate:
        try:
            return cls(kind=str(d["kind"]), subject=str(d["subject"]), sense=str(d["sense"]),
                       lower=float(d["lower"]), upper=float(d["upper"]),
                       bound=float(d["bound"]), t=tuple(float(x) for x in d["t"]),
                       ids=tuple(int(x) for x in d.get("ids", ())))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"plan: certificates: malformed item {d!r}: {exc}") from exc


def _max(kind: str, subject: str, ext: extrema.Extremum, bound: float,
         ids: tuple[int, ...]) -> Certificate:
    return Certificate(kind, subject, "max", ext.lower, ext.upper, bound, (ext.t,), ids)


def _min(kind: str, subject: str, ext: extrema.Extremum, bound: float,
         ids: tuple[int, ...]) -> Certificate:
    return Certificate(kind, subject, "min", ext.lower, ext.upper, bound, (ext.t,), ids)


def temporal_distance(a: Bernstein, b: Bernstein, tol: float) -> extrema.Extremum:
    """Certified min over t of ||a(t) - b(t)|| (eq. 2.4) for curves that start together;
    if one arrives earlier it then holds its goal, so the rest of the other curve is
    measured against that point (`planner.distance`)."""
    if a.t0 != b.t0:
        raise ValueError("temporal_distance: curves must share their start time")
    first, last = (a, b) if a.tf <= b.tf else (b, a)
    res = distance.temporal_distance(first, last, tol)
    out = extrema.Extremum(res.distance, res.t_a, res.lower, res.upper)
    if last.tf > first.tf:
        rest = distance.curve_point_distance(last.segment(first.tf, last.tf), first.end, tol)
        if rest.upper < out.upper:
            out = extrema.Extremum(rest.distance, rest.t_a, rest.lower, rest.upper)
    return out


def _turn_rate(curve: Bernstein, tol: float) -> extrema.Extremum:
    """Certified bracket of max_t |omega(t)| (eq. 3.18) via `planner.rational`."""
    b = rational.turn_rate_bounds(curve, tol)
    hi, lo = b.maximum, b.minimum
    t = hi.t if hi.upper >= -lo.lower else lo.t
    return extrema.Extremum(value=max(hi.value, -lo.value), t=t,
                            lower=max(hi.lower, -lo.upper), upper=b.max_abs)


def certify_curves(mission: Mission, curves: tuple[Bernstein, ...],
                   pairs: bool = True, tol: float = DEFAULT_TOL) -> tuple[Certificate, ...]:
    """Certificates of every constraint of `mission` on `curves` (one per vehicle): speed
    and acceleration bounds (eq. 2.3), turn rate (eq. 3.18), obstacle clearance (circles and
    spheres from their centre, polytopes from their hull by GJK), and with
    `pairs` the separation of every vehicle pair (eq. 2.4 / 2.5)."""
    lim = mission.limits
    out: list[Certificate] = []
    for v, c in zip(mission.vehicles, curves, strict=True):
        who, ids = f"vehicle {v.id}", (v.id,)
        if math.isfinite(lim.v_max):
            out.append(_max("speed_max", who, extrema.max_speed(c, tol), lim.v_max, ids))
        if lim.v_min > 0.0:
            out.append(_min("speed_min", who, extrema.min_speed(c, tol), lim.v_min, ids))
        if math.isfinite(lim.a_max) and c.degree >= 2:
            out.append(_max("accel_max", who, extrema.max_acceleration(c, tol), lim.a_max,
                            ids))
        if mission.dynamics.model == "unicycle" and math.isfinite(lim.omega_max):
            out.append(_max("turn_rate", who, _turn_rate(c, tol), lim.omega_max, ids))
        for j, ob in enumerate(mission.obstacles):
            res = distance.curve_point_distance(c, np.asarray(ob.center), tol)
            ext = extrema.Extremum(res.distance, res.t_a, res.lower, res.upper)
            out.append(_min("obstacle", f"{who} / obstacle {j}", ext,
                            ob.radius + mission.obstacle_clearance, ids))
        for j, poly in enumerate(mission.polytopes):
            res = distance.curve_obstacle_distance(c, distance.Polytope(poly.vertex_array().T),
                                                   tol)
            ext = extrema.Extremum(res.distance, res.t_a, res.lower, res.upper)
            out.append(_min("obstacle", f"{who} / polytope {j}", ext,
                            mission.obstacle_clearance, ids))
    if not pairs or mission.separation.kind == "none" or len(curves) < 2:
        return tuple(out)
    E = mission.separation.planned_distance
    n = len(curves)
    all_pairs = [(a, b) for a in range(n) for b in range(a + 1, n)]
    same = all(c.t0 == curves[0].t0 and c.tf == curves[0].tf for c in curves)
    def pair(a: int, b: int) -> tuple[str, tuple[int, int]]:
        ids = (mission.vehicles[a].id, mission.vehicles[b].id)
        return f"vehicles {ids[0]}-{ids[1]}", ids

    if mission.separation.kind == "temporal":
        if same:
            pw = distance.pairwise_temporal_distance(curves, tol)
            extremes = [extrema.Extremum(float(pw.upper[a, b]), float(pw.t[a, b]),
                                         float(pw.lower[a, b]), float(pw.upper[a, b]))
                        for a, b in all_pairs]
        else:
            extremes = [temporal_distance(curves[a], curves[b], tol) for a, b in all_pairs]
        for (a, b), ext in zip(all_pairs, extremes, strict=True):
            who, pair_ids = pair(a, b)
            out.append(_min("temporal", who, ext, E, pair_ids))
    else:
        for a, b in all_pairs:
            res = distance.spatial_distance(curves[a], curves[b], tol)
            t = (res.t_a,) if res.t_b is None else (res.t_a, res.t_b)
            who, pair_ids = pair(a, b)
            out.append(Certificate("spatial", who, "min", res.lower, res.upper, E, t, pair_ids))
    return tuple(out)
