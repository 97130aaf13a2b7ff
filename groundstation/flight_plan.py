"""What a ground station flies: a `FlightPlan` (plan + on-line offset schedules) loaded from
plan.json, from a prescribed-path scenario (format `coopmav-paths`: chapter 7's orbits and
abreast lines), or planned from a mission file."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from coordination.coordinator import OffsetSchedule
from planner.bernstein import Bernstein
from planner.plan import Plan

#: Marker of a prescribed-path scenario file (the planner's mission schema plans paths
#: between start and goal; chapter 7's orbits and abreast lines are prescribed instead).
PATHS_FORMAT = "coopmav-paths"


@dataclass(frozen=True)
class FlightPlan:
    """What a ground station flies: the plan and the on-line offset schedules (by id)."""

    plan: Plan
    schedules: Mapping[int, OffsetSchedule] = field(default_factory=dict)


def _path_function(spec: Mapping, where: str) -> tuple[Callable[[float], np.ndarray], float]:
    """(p(t) ENU m, natural duration s) of a prescribed path spec."""
    kind = spec.get("kind")
    try:
        if kind in ("circle", "arc"):
            c = np.asarray(spec["center"], dtype=float)
            r = float(spec["radius"])
            a0 = np.radians(float(spec.get("phase_deg", spec.get("start_deg", 0.0))))
            if kind == "circle":
                period = float(spec["period"])
                sweep, duration = 2.0 * np.pi * float(spec.get("turns", 1.0)), None
            else:
                sweep = np.radians(float(spec["sweep_deg"]))
                duration = float(spec["duration"])
                period = 2.0 * np.pi * duration / abs(sweep)
            w = 2.0 * np.pi / period * np.sign(sweep)
            total = duration if duration is not None else abs(sweep) / abs(w)
            if c.shape != (3,) or r <= 0 or period <= 0:
                raise ValueError("center must be [x, y, z], radius and period > 0")
            return (lambda t: c + r * np.array([np.cos(a0 + w * t), np.sin(a0 + w * t), 0.0]),
                    total)
        if kind == "line":
            a = np.asarray(spec["start"], dtype=float)
            b = np.asarray(spec["goal"], dtype=float)
            T = float(spec["duration"])
            profile = spec.get("profile", "linear")
            if a.shape != (3,) or b.shape != (3,) or T <= 0:
                raise ValueError("start/goal must be [x, y, z] and duration > 0")
            if profile not in ("linear", "cosine"):
                raise ValueError(f"profile must be linear or cosine, got {profile!r}")
            if profile == "cosine":  # rest to rest: the projection of a uniform semicircle
                return (lambda t: a + (b - a) * 0.5 * (1.0 - np.cos(np.pi * t / T))), T
            return (lambda t: a + (b - a) * t / T), T
        if kind == "polyline":
            pts = np.asarray(spec["points"], dtype=float)
            if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2:
                raise ValueError("points must be >= 2 [x, y, z]")
            times = np.asarray(spec["times"], dtype=float)
            if times.shape != (len(pts),) or times[0] != 0.0 or np.any(np.diff(times) <= 0):
                raise ValueError("times must start at 0, increase, one per point")
            # piecewise constant velocity between timed points; the fit rounds the corners
            return (lambda t: np.array([np.interp(t, times, pts[:, j]) for j in range(3)]),
                    float(times[-1]))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"scenario: {where}: {exc}") from exc
    raise ValueError(f"scenario: {where}.kind: expected circle, arc, line or polyline, "
                     f"got {kind!r}")


def fit_path(f: Callable[[float], np.ndarray], N: int, duration: float) -> Bernstein:
    """Degree-N Bernstein curve on [0, duration] fitted to f by least squares on 8N
    samples, end points interpolated exactly (P1)."""
    from planner.bernstein_ops import basis_matrix

    tau = np.linspace(0.0, 1.0, 8 * N + 1)
    B = basis_matrix(N, tau)
    Y = np.array([f(duration * s) for s in tau])  # (k, 3)
    inner, *_ = np.linalg.lstsq(B[:, 1:-1], Y - np.outer(B[:, 0], Y[0])
                                - np.outer(B[:, -1], Y[-1]), rcond=None)
    cpts = np.vstack([Y[0], inner, Y[-1]]).T
    return Bernstein(cpts, 0.0, duration)


def plan_from_paths(data: Mapping, source: str = "scenario") -> FlightPlan:
    """Build a `FlightPlan` from a prescribed-path scenario (format `PATHS_FORMAT`).

    Keys: name, origin, separation (E, m), order (degree N), vehicles [{id, path}], with
    path kinds circle {center, radius, period, turns, phase_deg}, arc {center, radius,
    start_deg, sweep_deg, duration}, line {start, goal, duration, profile linear|cosine}
    and polyline {points, times} (reach point k at times[k]; corners rounded by the fit);
    optional
    phase_changes [{t, phase_deg: {id: deg}}] for circles: from t seconds after tracking
    began, vehicle id keeps that phase relative to its nominal one (offset = Δφ P / 360°).
    """
    from planner.mission import mission_from_dict

    allowed = {"format", "name", "origin", "separation", "order", "vehicles", "phase_changes"}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ValueError(f"scenario: {source}: {unknown[0]}: unknown key")
    N = int(data.get("order", 24))
    vehicles = data.get("vehicles")
    if not isinstance(vehicles, list) or not vehicles:
        raise ValueError(f"scenario: {source}: vehicles: expected a non-empty list")
    curves, periods = [], {}
    for k, v in enumerate(vehicles):
        if not isinstance(v, Mapping) or "id" not in v or "path" not in v:
            raise ValueError(f"scenario: {source}: vehicles[{k}]: needs id and path")
        f, T = _path_function(v["path"], f"vehicles[{k}].path")
        curves.append(fit_path(f, N, T))
        if v["path"].get("kind") == "circle":
            periods[int(v["id"])] = float(v["path"]["period"])
    t_final = max(c.tf for c in curves)
    curves = [c if abs(c.tf - t_final) < 1e-9 else c.reparam(0.0, t_final) for c in curves]
    E = float(data.get("separation", 0.0))
    mission = mission_from_dict({
        "name": data.get("name", source), "origin": data.get("origin") or {},
        "dynamics": {"model": "multirotor"}, "order": N,
        "separation": {"kind": "temporal" if E > 0 else "none", "distance": E},
        "timing": {"kind": "fixed", "t_final": t_final}, "cost": {"time": 0.0, "energy": 1.0},
        "vehicles": [{"id": int(v["id"]), "start": c.start.tolist(), "goal": c.end.tolist()}
                     for v, c in zip(vehicles, curves, strict=True)]})
    plan = Plan(mission=mission, curves=tuple(curves), t_final=t_final)
    changes = data.get("phase_changes") or []
    schedules: dict[int, OffsetSchedule] = {}
    for vid, period in periods.items():
        times, offsets = [0.0], [0.0]
        for j, ch in enumerate(changes):
            phases = {int(a): float(b) for a, b in (ch.get("phase_deg") or {}).items()}
            if vid in phases:
                times.append(float(ch["t"]))
                offsets.append(phases[vid] / 360.0 * period)
            if set(phases) - set(periods):
                raise ValueError(f"scenario: {source}: phase_changes[{j}]: phase changes "
                                 "apply to circle paths only")
        if len(times) > 1:
            schedules[vid] = OffsetSchedule(tuple(times), tuple(offsets))
    return FlightPlan(plan, schedules)


def load_flight_plan(mission_path: str | Path | None, plan_path: str | Path | None = None,
                     *, require_certified: bool = True, progress=None) -> FlightPlan:
    """The plan to fly: plan.json if given (checked against the mission file when both are
    given, and re-certified: `recertify`), else a prescribed-path scenario, else the
    planner's solution of the mission (`planner.solve.plan`: flat or general per
    `solver.method`). With require_certified, a plan whose certificates fail raises
    ValueError naming the worst constraint."""
    import yaml

    import scenarios
    from planner.mission import mission_from_dict

    data = None
    if mission_path is not None:
        path = mission_path = scenarios.resolve(mission_path)
        try:
            data = yaml.safe_load(path.read_text())
        except (OSError, UnicodeDecodeError) as exc:
            raise ValueError(f"mission: {path}: cannot read: {exc}") from exc
        except yaml.YAMLError as exc:
            raise ValueError(f"mission: {path}: not valid YAML: {exc}") from exc
    paths = isinstance(data, Mapping) and data.get("format") == PATHS_FORMAT
    if plan_path is not None:
        try:
            plan = Plan.load(plan_path)
        except OSError as exc:
            raise ValueError(f"plan: {plan_path}: cannot read: {exc}") from exc
        schedules: Mapping[int, OffsetSchedule] = {}
        if paths and isinstance(data, Mapping):
            schedules = plan_from_paths(data, str(mission_path)).schedules
        elif data is not None:
            try:
                mission = mission_from_dict(data)  # parsed once, whatever the fleet size
            except ValueError as exc:
                raise ValueError(f"mission: {mission_path}: "
                                 f"{str(exc).removeprefix('mission: ')}") from exc
            if tuple(v.id for v in mission.vehicles) != plan.ids:
                raise ValueError(f"plan: {plan_path}: vehicles {plan.ids} do not match the "
                                 f"mission's {tuple(v.id for v in mission.vehicles)}")
            plan = dataclasses.replace(plan, mission=mission)
        plan = recertify(plan, str(plan_path), require_certified=require_certified)
        return FlightPlan(plan, schedules)
    if data is None or mission_path is None:
        raise ValueError("mission: give a mission file or --plan plan.json")
    if paths:
        return plan_from_paths(data, str(mission_path))
    from planner.solve import plan as plan_mission

    try:
        mission = mission_from_dict(data)
    except ValueError as exc:
        raise ValueError(f"mission: {mission_path}: "
                         f"{str(exc).removeprefix('mission: ')}") from exc
    plan = plan_mission(mission, progress=progress)
    if require_certified and not plan.certified:
        worst = plan.failures()
        why = f"{worst[0].kind} {worst[0].subject}: margin {worst[0].margin:.3g}" if worst \
            else "no certificates"
        raise ValueError(f"plan: {mission_path}: the plan is not certified ({why})")
    return FlightPlan(plan)


#: How far (m) a plan curve's end may be from its mission start/goal: the planner pins the
#: end control points exactly (P1), so only a float round trip separates them.
ENDPOINT_TOL_M = 1e-6


def recertify(plan: Plan, source: str, *, require_certified: bool = True) -> Plan:
    """`plan` with its certificates recomputed from its curves and mission
    (`planner.certify.certify_curves`, every constraint on the whole curves, P2), never
    read from the file, and with every curve checked to start and end where the mission
    says. With require_certified, ValueError naming `source` and the worst constraint if
    one fails."""
    import time

    from planner.certify import certify_curves

    for v, c in zip(plan.mission.vehicles, plan.curves, strict=True):
        for key, want, got in (("start", v.start, c.start), ("goal", v.goal, c.end)):
            gap = float(np.linalg.norm(np.asarray(want) - got))
            if gap > ENDPOINT_TOL_M and require_certified:
                raise ValueError(f"plan: {source}: vehicle {v.id}: the curve's {key} is "
                                 f"{gap:.3g} m from the mission's {key}")
    t0 = time.perf_counter()
    certificates = certify_curves(plan.mission, plan.curves)
    plan = dataclasses.replace(plan, certificates=certificates,
                               certify_time_s=time.perf_counter() - t0)
    if require_certified and not all(c.ok for c in certificates):
        worst = plan.failures()[0]
        raise ValueError(f"plan: {source}: not certified (recomputed, the file's flags are not "
                         f"trusted): {worst.describe()}")
    return plan
