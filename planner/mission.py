"""Mission schema: a typed, validated description of a multi-vehicle planning problem.

A mission (thesis chapter 2, Problem 1) says who starts where, goes where, under which
dynamics (integrator, unicycle eq. 3.15/4.13, multirotor flat output eq. 2.3), limits, with
which obstacles, which separation (temporal eq. 2.4 or spatial eq. 2.5), which timing
(simultaneous arrival eq. 2.7, a schedule of arrival offsets, or a fixed t_f) and which cost.
Positions are local ENU metres (x east, y north, z up) relative to `origin`.

`load_mission(path)` / `mission_from_dict(data)` validate; errors are `ValueError`s naming
the field path (``vehicles[3].goal``). Unknown keys are rejected. Every default lives in
`DEFAULTS` below and nowhere else; every value is range-checked against `RANGES` (and the
mission's own `altitude_floor` and `timing.t_max`) before anything is planned, so no value
reaches the solver that it cannot handle (an order of 200, a goal at 1e300, v_max = 1e-6).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

MODELS = ("integrator", "unicycle", "multirotor")
SEPARATIONS = ("none", "temporal", "spatial")
TIMINGS = ("simultaneous", "schedule", "fixed")
SPATIAL_METHODS = ("hyperplanes", "min_distance")

#: The one place mission defaults are documented (section -> key -> value).
DEFAULTS: dict[str, dict[str, Any]] = {
    "mission": {
        "order": 5,  # Bernstein degree N of every vehicle's flat output
        "altitude": None,  # ENU z (m) given to 2-D start/goal positions of 3-D models
        # lowest ENU z (m) of a 3-D start, goal and `altitude`: the ground at the origin
        "altitude_floor": 0.0,
        "obstacle_clearance": 0.0,  # extra margin (m) kept from every obstacle
        # each {center, radius} (circle/sphere), {vertices: [[x, y(, z)], ...]} (a convex
        # polygon/polyhedron: their convex hull) or {box: {min: [...], max: [...]}}
        "obstacles": [],
    },
    # left at this default, the mission is nowhere: flying real vehicles needs a real one
    "origin": {"lat_deg": 0.0, "lon_deg": 0.0, "alt_m": 0.0},
    # where the vehicles may fly (ENU m): the box min..max if given, else the bounding box
    # of every start, goal and obstacle grown by `margin` on every side; floor / ceiling
    # (3-D only) replace its lowest / highest z (floor: by default no lower than the
    # mission's altitude_floor)
    "geofence": {"margin": 5.0, "min": None, "max": None, "floor": None, "ceiling": None},
    # multirotor: dim 3, order 2; fixed_altitude (3-D only): z stays at the start altitude
    "dynamics": {"model": "integrator", "dim": 2, "order": 1, "fixed_altitude": False},
    "limits": {"v_min": 0.0, "v_max": math.inf, "a_max": math.inf, "omega_max": math.inf},
    # tracking_allowance (m): how far each vehicle may be off its curve in flight; the plan
    # keeps distance + 2 tracking_allowance, so the flown separation is >= distance when
    # every vehicle tracks within it (and the fleet is coordinated)
    "separation": {"kind": "none", "distance": 0.0, "tracking_allowance": 0.0},
    # t_max (s): the longest mission accepted — every vehicle's straight line at v_max, and
    # rest to rest at a_max, must fit in it, as must t_final + offsets (an hour: longer than
    # a multirotor flies on one battery)
    "timing": {"kind": "simultaneous", "t_final": None, "offsets": None, "t_max": 3600.0},
    "cost": {"time": 1.0, "energy": 0.0},
    "solver": {
        "max_iter": 500,  # IPOPT iteration cap
        "tol": 1e-7,  # IPOPT convergence tolerance
        "constr_tol": 1e-7,  # IPOPT constraint violation tolerance
        "subdivisions": 2,  # pieces each constraint polynomial is split into (less conservative)
        "elevation": 0,  # extra degree elevation of constraint polynomials
        # pieces per parameter of the spatial (t_i, t_j) subdivision; None: the spatial
        # method's SPATIAL_PIECES below
        "spatial_pieces": None,
        "obstacle_pieces": 8,  # curve pieces, each with its own hyperplane per polytope
        "max_rounds": 4,  # solve-certify rounds adding pair constraints that were pruned
        "regularization": 1e-4,  # weight of sum_i int ||y_i''(tau)||^2 dtau (unique, smooth)
        "prune_margin": 2.0,  # separation constraints kept where the guess is < E (1 + this) apart
        "t_guess": None,  # initial guess of t_f (s); None: straight line at the speed bound
        "verbose": False,  # print IPOPT's own log
        # a cold start of order > 2 coarse_order first solves at coarse_order and warm-starts
        # from it, elevated (P4): high-order cold starts wander (spatial N = 40)
        "coarse_order": 5,
        # transcription: "flat" (Problem 7, flat outputs) or "general" (Problem 9: states and
        # inputs as Bernstein polynomials, dynamics enforced at the nodes)
        "method": "flat",
        "delta_p": 0.5,  # general: dynamics residual <= N^(-delta_p) at the nodes
        # initial guesses a cold plan solves, keeping the best certified (planner.guess):
        # None = 3 when obstacles stand in a vehicle's way (roadmap paths around them),
        # else 1 (the straight line bent right)
        "starts": None,
        # spatial separation: "hyperplanes" (one separating hyperplane per sub-square of
        # (t_i, t_j), constraints grow with N) or "min_distance" (thesis sec. 3.4: the
        # certified minimum distance of each pair inside the NLP, one constraint per pair)
        "spatial_method": "hyperplanes",
    },
    # start/goal_acceleration (ENU m/s^2): pinned end accelerations; a multirotor without
    # them starts and ends at hover (zero acceleration: it cannot accelerate before tilting)
    "vehicle": {"url": None, "start_velocity": None, "goal_velocity": None,
                "start_acceleration": None, "goal_acceleration": None, "heading": None},
}

#: solver.spatial_pieces by spatial method when not given: hyperplanes 8 (a finer grid
#: shrinks each sub-square's hull conservatism); min_distance 4 (exact anyway: the pieces
#: only keep a pair's two near approaches in separate constraints, see planner.mindistance)
SPATIAL_PIECES = {"hyperplanes": 8, "min_distance": 4}


#: Ranges of the values a mission may hold (inclusive); the limits of what the planner and the
#: flight stack handle, checked at load with the field path.
RANGES: dict[str, tuple[float, float]] = {
    "id": (1, 255),                 # MAVLink system ids: at most 255 vehicles
    "order": (1, 40),               # Bernstein degree N (IPOPT's NLP grows with N²)
    "coordinate_m": (-1e5, 1e5),    # ENU positions, radii, distances: 100 km, where the
                                    # local tangent plane of `origin` still holds
    "speed_mps": (0.0, 1e3),        # finite v_min, v_max, boundary velocities
    "accel_mps2": (0.0, 1e3),       # finite a_max, boundary accelerations
    "omega_radps": (0.0, 1e3),      # finite omega_max
    "lat_deg": (-90.0, 90.0),
    "lon_deg": (-180.0, 180.0),
    "alt_m": (-500.0, 9000.0),      # AMSL of the origin: the Dead Sea shore to Everest
    "solver_count": (1, 100000),    # max_iter
    "solver_pieces": (1, 64),       # subdivisions, spatial_pieces, obstacle_pieces
    "solver_rounds": (1, 50),       # max_rounds
    "solver_starts": (1, 64),       # starts (each a full solve-certify run)
    "elevation": (0, 40),
}


def _fail(path: str, why: str) -> ValueError:
    return ValueError(f"mission: {path}: {why}")


def _check_keys(data: Any, path: str, allowed: AbstractSet[str],
                required: AbstractSet[str] = frozenset()):
    if not isinstance(data, Mapping):
        raise _fail(path or "<root>", f"expected a mapping, got {type(data).__name__}")
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise _fail(f"{path}.{unknown[0]}" if path else unknown[0],
                    f"unknown key (allowed: {', '.join(sorted(allowed))})")
    for key in sorted(required):
        if key not in data:
            raise _fail(f"{path}.{key}" if path else key, "required key missing")


def _num(value: Any, path: str, *, lo: float | None = None, allow_inf: bool = False,
         strict: bool = False, hi: float | None = None) -> float:
    if isinstance(value, str):  # PyYAML reads 1e-6 (no dot) and "inf" as strings
        try:
            value = float(value.strip().lower().replace(".inf", "inf"))
        except ValueError:
            raise _fail(path, f"expected a number, got {value!r}") from None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _fail(path, f"expected a number, got {value!r}")
    value = float(value)
    if math.isnan(value) or (math.isinf(value) and not allow_inf):
        raise _fail(path, f"must be finite, got {value}")
    if lo is not None and (value < lo or (strict and value == lo)):
        raise _fail(path, f"must be {'>' if strict else '>='} {lo}, got {value}")
    if hi is not None and math.isfinite(value) and value > hi:
        raise _fail(path, f"must be <= {hi:g}, got {value:g}")
    return value


def _ranged(value: Any, path: str, what: str, *, allow_inf: bool = False,
            strict: bool = False) -> float:
    """A number within RANGES[what] (inf allowed with allow_inf: unbounded)."""
    lo, hi = RANGES[what]
    return _num(value, path, lo=lo, hi=hi, allow_inf=allow_inf, strict=strict)


def _int(value: Any, path: str, lo: int, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _fail(path, f"expected an integer, got {value!r}")
    if value < lo or (hi is not None and value > hi):
        raise _fail(path, f"must be >= {lo}" + ("" if hi is None else f" and <= {hi}")
                    + f", got {value}")
    return value


def _int_in(value: Any, path: str, what: str, lo: int | None = None) -> int:
    """An integer within RANGES[what] (lo overrides its lower end)."""
    a, b = RANGES[what]
    return _int(value, path, int(a) if lo is None else lo, int(b))


def _choice(value: Any, path: str, options: tuple[str, ...]) -> str:
    if value not in options:
        raise _fail(path, f"expected one of {', '.join(options)}, got {value!r}")
    return value


def _vec(value: Any, path: str, dims: tuple[int, ...],
         what: str = "coordinate_m") -> tuple[float, ...]:
    """A list of len in dims, each component within RANGES[what] (magnitude for speeds
    and accelerations)."""
    if not isinstance(value, list | tuple) or len(value) not in dims:
        want = " or ".join(str(d) for d in dims)
        raise _fail(path, f"expected a list of {want} numbers, got {value!r}")
    hi = RANGES[what][1]
    return tuple(_num(v, f"{path}[{i}]", lo=-hi, hi=hi) for i, v in enumerate(value))


def _sec(data: Mapping, key: str) -> dict:
    """Section `key` of `data` merged over its defaults."""
    raw = data.get(key, {})
    if raw is None:
        raw = {}
    _check_keys(raw, key, set(DEFAULTS[key]))
    return {**DEFAULTS[key], **raw}


@dataclass(frozen=True)
class Origin:
    """Geodetic origin of the local ENU frame (WGS-84 degrees, metres above MSL)."""

    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True)
class GeofenceSpec:
    """The mission's geofence as given (see `DEFAULTS['geofence']`): an explicit box
    `min`..`max` (ENU m, length dim) or None for the mission's bounding box grown by
    `margin` (m); `floor` / `ceiling` (ENU z, m) override the box's z limits."""

    margin: float = 5.0
    min: tuple[float, ...] | None = None
    max: tuple[float, ...] | None = None
    floor: float | None = None
    ceiling: float | None = None


@dataclass(frozen=True)
class Dynamics:
    """Vehicle model: `integrator` (order 1 single / 2 double, dim 2 or 3), `unicycle`
    (2-D flat output (x, y), eq. 3.15/4.13) or `multirotor` (3-D flat output, eq. 2.3).
    `fixed_altitude`: 3-D paths keep z at the start altitude (planned in the x-y plane)."""

    model: str
    dim: int
    order: int
    fixed_altitude: bool = False


@dataclass(frozen=True)
class Limits:
    """Bounds along the whole curve: speed v_min <= ||v|| <= v_max (m/s), ||a|| <= a_max
    (m/s^2), |omega| <= omega_max (rad/s, unicycle turn rate eq. 3.18). inf = unbounded."""

    v_min: float
    v_max: float
    a_max: float
    omega_max: float


@dataclass(frozen=True)
class Obstacle:
    """A circle (2-D) or sphere (3-D) obstacle, ENU metres."""

    center: tuple[float, ...]
    radius: float


@dataclass(frozen=True)
class PolytopeObstacle:
    """A convex polygon (2-D) or polyhedron (3-D) obstacle: the convex hull of `vertices`
    (ENU metres, each of length dim; only the hull's extreme points are kept)."""

    vertices: tuple[tuple[float, ...], ...]

    def vertex_array(self) -> np.ndarray:
        """(dim, m) vertices, ENU metres, one column per vertex."""
        return np.asarray(self.vertices, dtype=float).T


@dataclass(frozen=True)
class Separation:
    """Inter-vehicle separation: `temporal` ||p_i(t) - p_j(t)|| >= E (eq. 2.4), `spatial`
    ||p_i(t_i) - p_j(t_j)|| >= E for all t_i, t_j (eq. 2.5), or `none`. E = `distance` (m)
    is what must be flown; the curves are planned and certified with `planned_distance`
    = E + 2 a, a = `tracking_allowance` (m), so two vehicles each within a of their curves
    (and coordinated, Remark 12: ||p_i - p_j|| >= E_plan - e_i - e_j - L|γ_i - γ_j|) keep E."""

    kind: str
    distance: float
    tracking_allowance: float = 0.0

    @property
    def planned_distance(self) -> float:
        """The separation the curves keep, m: E + 2 tracking_allowance (0 for `none`)."""
        return self.distance + 2.0 * self.tracking_allowance if self.kind != "none" else 0.0


@dataclass(frozen=True)
class Timing:
    """`simultaneous` arrival at a common free t_f (eq. 2.7); `schedule`: vehicle k arrives at
    t_f + offsets[k]; `fixed`: everyone arrives at the given t_final (s). t_max (s): the
    longest mission accepted (see `DEFAULTS['timing']`)."""

    kind: str
    t_final: float | None
    offsets: tuple[float, ...] | None
    t_max: float = DEFAULTS["timing"]["t_max"]


@dataclass(frozen=True)
class Cost:
    """Objective: time * t_f + energy * sum_i int ||accel_i||^2 dt."""

    time: float
    energy: float


@dataclass(frozen=True)
class SolverOptions:
    """IPOPT and transcription options (see `DEFAULTS['solver']` for meanings)."""

    max_iter: int
    tol: float
    constr_tol: float
    subdivisions: int
    elevation: int
    spatial_pieces: int | None
    obstacle_pieces: int
    max_rounds: int
    regularization: float
    prune_margin: float
    t_guess: float | None
    verbose: bool
    coarse_order: int
    method: str
    delta_p: float
    starts: int | None = None
    spatial_method: str = "hyperplanes"

    @property
    def spatial_grid(self) -> int:
        """Pieces per parameter of the spatial (t_i, t_j) grid: `spatial_pieces`, or the
        spatial method's `SPATIAL_PIECES`."""
        return (SPATIAL_PIECES[self.spatial_method] if self.spatial_pieces is None
                else self.spatial_pieces)


@dataclass(frozen=True)
class VehicleSpec:
    """One vehicle: id (MAVLink system id), start/goal position (ENU m, shape (dim,)),
    optional boundary velocities (ENU m/s), boundary accelerations (ENU m/s^2) and
    MAVLink connection URL."""

    id: int
    start: tuple[float, ...]
    goal: tuple[float, ...]
    start_velocity: tuple[float, ...] | None = None
    goal_velocity: tuple[float, ...] | None = None
    url: str | None = None
    start_acceleration: tuple[float, ...] | None = None
    goal_acceleration: tuple[float, ...] | None = None


@dataclass(frozen=True)
class Mission:
    """A validated mission (see the module docstring and `DEFAULTS`)."""

    name: str
    origin: Origin
    dynamics: Dynamics
    limits: Limits
    separation: Separation
    timing: Timing
    cost: Cost
    order: int
    vehicles: tuple[VehicleSpec, ...]
    obstacles: tuple[Obstacle, ...] = ()
    obstacle_clearance: float = 0.0
    polytopes: tuple[PolytopeObstacle, ...] = ()
    altitude: float | None = None
    solver: SolverOptions = field(default_factory=lambda: _solver({}))
    altitude_floor: float = DEFAULTS["mission"]["altitude_floor"]
    geofence: GeofenceSpec = field(default_factory=GeofenceSpec)

    @property
    def origin_is_default(self) -> bool:
        """True when `origin` was left at its default: the frame is placed nowhere real."""
        return self.origin == Origin(**DEFAULTS["origin"])

    @property
    def dim(self) -> int:
        """Dimension d of every vehicle's position (2 or 3)."""
        return self.dynamics.dim

    def arrival_offsets(self) -> np.ndarray:
        """(n,) arrival time offsets (s) of each vehicle relative to the common t_f."""
        if self.timing.kind == "schedule":
            return np.asarray(self.timing.offsets, dtype=float)
        return np.zeros(len(self.vehicles))

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form accepted back by `mission_from_dict` (used in plan.json)."""

        def inf_safe(x):
            return "inf" if isinstance(x, float) and math.isinf(x) else x

        def vec(v):
            return None if v is None else list(v)

        return {
            "name": self.name,
            "origin": vars(self.origin).copy(),
            "geofence": {k: list(v) if isinstance(v, tuple) else v
                         for k, v in vars(self.geofence).items()},
            "dynamics": vars(self.dynamics).copy(),
            "limits": {k: inf_safe(v) for k, v in vars(self.limits).items()},
            "separation": vars(self.separation).copy(),
            "timing": {"kind": self.timing.kind, "t_final": self.timing.t_final,
                       "offsets": vec(self.timing.offsets), "t_max": self.timing.t_max},
            "cost": vars(self.cost).copy(),
            "order": self.order,
            "altitude": self.altitude,
            "altitude_floor": self.altitude_floor,
            "obstacle_clearance": self.obstacle_clearance,
            "obstacles": [{"center": list(o.center), "radius": o.radius}
                          for o in self.obstacles]
                         + [{"vertices": [list(v) for v in o.vertices]} for o in self.polytopes],
            "solver": vars(self.solver).copy(),
            "vehicles": [
                {"id": v.id, "start": list(v.start), "goal": list(v.goal),
                 "start_velocity": vec(v.start_velocity), "goal_velocity": vec(v.goal_velocity),
                 "start_acceleration": vec(v.start_acceleration),
                 "goal_acceleration": vec(v.goal_acceleration), "url": v.url}
                for v in self.vehicles
            ],
        }


def _solver(raw: Mapping) -> SolverOptions:
    s = {**DEFAULTS["solver"], **raw}
    t_guess = s["t_guess"]
    if not isinstance(s["verbose"], bool):
        raise _fail("solver.verbose", f"expected true/false, got {s['verbose']!r}")
    return SolverOptions(
        max_iter=_int_in(s["max_iter"], "solver.max_iter", "solver_count"),
        tol=_num(s["tol"], "solver.tol", lo=0.0, strict=True),
        constr_tol=_num(s["constr_tol"], "solver.constr_tol", lo=0.0, strict=True),
        subdivisions=_int_in(s["subdivisions"], "solver.subdivisions", "solver_pieces"),
        elevation=_int_in(s["elevation"], "solver.elevation", "elevation"),
        spatial_pieces=(None if s["spatial_pieces"] is None
                        else _int_in(s["spatial_pieces"], "solver.spatial_pieces",
                                     "solver_pieces")),
        obstacle_pieces=_int_in(s["obstacle_pieces"], "solver.obstacle_pieces",
                                "solver_pieces"),
        max_rounds=_int_in(s["max_rounds"], "solver.max_rounds", "solver_rounds"),
        regularization=_num(s["regularization"], "solver.regularization", lo=0.0),
        prune_margin=_num(s["prune_margin"], "solver.prune_margin", lo=0.0),
        t_guess=None if t_guess is None else _num(t_guess, "solver.t_guess", lo=0.0, strict=True,
                                                  hi=DEFAULTS["timing"]["t_max"]),
        verbose=s["verbose"],
        coarse_order=_int_in(s["coarse_order"], "solver.coarse_order", "order", lo=2),
        method=_choice(s["method"], "solver.method", ("flat", "general")),
        delta_p=_num(s["delta_p"], "solver.delta_p", lo=0.0, strict=True),
        starts=(None if s["starts"] is None
                else _int_in(s["starts"], "solver.starts", "solver_starts")),
        spatial_method=_choice(s["spatial_method"], "solver.spatial_method",
                               SPATIAL_METHODS),
    )


def _dynamics(data: Mapping) -> Dynamics:
    raw = _sec(data, "dynamics")
    model = _choice(raw["model"], "dynamics.model", MODELS)
    fixed_alt = raw["fixed_altitude"]
    if not isinstance(fixed_alt, bool):
        raise _fail("dynamics.fixed_altitude", f"expected true/false, got {fixed_alt!r}")
    if model in ("unicycle", "multirotor"):
        fixed = {"dim": 2, "order": 1} if model == "unicycle" else {"dim": 3, "order": 2}
        for key, value in fixed.items():
            if key in (data.get("dynamics") or {}) and raw[key] != value:
                raise _fail(f"dynamics.{key}", f"fixed to {value} for {model}")
        dim, order = fixed["dim"], fixed["order"]
    else:
        dim = _int(raw["dim"], "dynamics.dim", 2)
        order = _int(raw["order"], "dynamics.order", 1)
        if dim not in (2, 3):
            raise _fail("dynamics.dim", f"must be 2 or 3, got {dim}")
        if order not in (1, 2):
            raise _fail("dynamics.order",
                        f"must be 1 (single) or 2 (double integrator), got {order}")
    if fixed_alt and dim != 3:
        raise _fail("dynamics.fixed_altitude", "only meaningful for 3-D models")
    return Dynamics(model, dim, order, fixed_alt)


def _vehicle(raw: Any, k: int, dim: int, altitude: float | None) -> VehicleSpec:
    path = f"vehicles[{k}]"
    _check_keys(raw, path, {"id", "start", "goal"} | set(DEFAULTS["vehicle"]),
                {"id", "start", "goal"})
    v = {**DEFAULTS["vehicle"], **raw}

    def position(key: str) -> tuple[float, ...]:
        p = _vec(v[key], f"{path}.{key}", (dim, 2) if dim == 3 else (dim,))
        if len(p) == 2 and dim == 3:
            if altitude is None:
                raise _fail(f"{path}.{key}", "2-D position for a 3-D model needs `altitude`")
            p = (*p, altitude)
        return p

    def derivative(key: str, what: str) -> tuple[float, ...] | None:
        return None if v[key] is None else _vec(v[key], f"{path}.{key}", (dim,), what)

    start_velocity = derivative("start_velocity", "speed_mps")
    goal_velocity = derivative("goal_velocity", "speed_mps")
    start_accel = derivative("start_acceleration", "accel_mps2")
    goal_accel = derivative("goal_acceleration", "accel_mps2")
    if v["heading"] is not None:
        raise _fail(f"{path}.heading", "not supported by the planner; give start_velocity")
    if v["url"] is not None and not isinstance(v["url"], str):
        raise _fail(f"{path}.url", f"expected a string, got {v['url']!r}")
    return VehicleSpec(id=_int_in(v["id"], f"{path}.id", "id"), start=position("start"),
                       goal=position("goal"), start_velocity=start_velocity,
                       goal_velocity=goal_velocity, url=v["url"],
                       start_acceleration=start_accel, goal_acceleration=goal_accel)


def mission_from_dict(data: Any) -> Mission:
    """Validate plain data (as parsed from YAML; anything but a mapping is refused) into a
    `Mission`; ValueError names the field."""
    top = set(DEFAULTS["mission"]) | {"name", "origin", "dynamics", "limits", "separation",
                                      "timing", "cost", "solver", "vehicles", "geofence"}
    _check_keys(data, "", top, {"name", "vehicles"})
    m = {**DEFAULTS["mission"], **data}
    if not isinstance(m["name"], str) or not m["name"]:
        raise _fail("name", f"expected a non-empty string, got {m['name']!r}")
    o = _sec(data, "origin")
    origin = Origin(*(_ranged(o[key], f"origin.{key}", key)
                      for key in ("lat_deg", "lon_deg", "alt_m")))
    dynamics = _dynamics(data)
    li = _sec(data, "limits")
    limits = Limits(
        v_min=_ranged(li["v_min"], "limits.v_min", "speed_mps"),
        v_max=_ranged(li["v_max"], "limits.v_max", "speed_mps", strict=True, allow_inf=True),
        a_max=_ranged(li["a_max"], "limits.a_max", "accel_mps2", strict=True, allow_inf=True),
        omega_max=_ranged(li["omega_max"], "limits.omega_max", "omega_radps", strict=True,
                          allow_inf=True),
    )
    if limits.v_min >= limits.v_max:
        raise _fail("limits.v_min", f"must be < v_max ({limits.v_max}), got {limits.v_min}")
    if dynamics.model == "unicycle" and limits.v_min <= 0.0:
        raise _fail("limits.v_min", "a unicycle needs v_min > 0 (turn rate eq. 3.18)")
    se = _sec(data, "separation")
    separation = Separation(_choice(se["kind"], "separation.kind", SEPARATIONS),
                            _num(se["distance"], "separation.distance", lo=0.0,
                                 hi=RANGES["coordinate_m"][1]),
                            _num(se["tracking_allowance"], "separation.tracking_allowance",
                                 lo=0.0, hi=RANGES["coordinate_m"][1]))
    if separation.kind != "none" and separation.distance <= 0.0:
        raise _fail("separation.distance", f"must be > 0 for {separation.kind} separation")
    raw_vehicles = m["vehicles"]
    if not isinstance(raw_vehicles, list) or not raw_vehicles:
        raise _fail("vehicles", "expected a non-empty list of vehicles")
    most = int(RANGES["id"][1])
    if len(raw_vehicles) > most:  # before any per-vehicle work
        raise _fail("vehicles", f"{len(raw_vehicles)} vehicles: at most {most} (one MAVLink "
                    "system id each)")
    floor = _ranged(m["altitude_floor"], "altitude_floor", "coordinate_m")
    altitude = None if m["altitude"] is None else _ranged(m["altitude"], "altitude",
                                                          "coordinate_m")
    if altitude is not None and dynamics.dim == 3 and altitude < floor:
        raise _fail("altitude", f"must be >= altitude_floor ({floor:g} m), got {altitude:g}")
    vehicles = tuple(_vehicle(v, k, dynamics.dim, altitude) for k, v in enumerate(raw_vehicles))
    if dynamics.dim == 3:
        for k, v in enumerate(vehicles):
            for key in ("start", "goal"):
                if getattr(v, key)[2] < floor:
                    raise _fail(f"vehicles[{k}].{key}", f"z = {getattr(v, key)[2]:g} m is below "
                                f"altitude_floor ({floor:g} m)")
    if dynamics.fixed_altitude:
        for k, v in enumerate(vehicles):
            for key in ("goal", "start_velocity", "goal_velocity", "start_acceleration",
                        "goal_acceleration"):
                val = getattr(v, key)
                want = v.start[2] if key == "goal" else 0.0
                if val is not None and val[2] != want:
                    raise _fail(f"vehicles[{k}].{key}",
                                f"z must be {want} with dynamics.fixed_altitude")
    seen: dict[int, int] = {}
    for k, v in enumerate(vehicles):
        if v.id in seen:
            raise _fail(f"vehicles[{k}].id", f"duplicate id {v.id} (also vehicles[{seen[v.id]}])")
        seen[v.id] = k
    ti = _sec(data, "timing")
    kind = _choice(ti["kind"], "timing.kind", TIMINGS)
    t_max = _num(ti["t_max"], "timing.t_max", lo=0.0, strict=True)
    t_final = offsets = None
    if kind == "fixed":
        if ti["t_final"] is None:
            raise _fail("timing.t_final", "required for fixed timing")
        t_final = _num(ti["t_final"], "timing.t_final", lo=0.0, strict=True, hi=t_max)
    elif ti["t_final"] is not None:
        raise _fail("timing.t_final", f"only allowed with fixed timing, not {kind}")
    if kind == "schedule":
        raw_off = ti["offsets"]
        if not isinstance(raw_off, list) or len(raw_off) != len(vehicles):
            raise _fail("timing.offsets", f"expected a list of {len(vehicles)} offsets (s)")
        offsets = tuple(_num(x, f"timing.offsets[{i}]", lo=0.0, hi=t_max)
                        for i, x in enumerate(raw_off))
    elif ti["offsets"] is not None:
        raise _fail("timing.offsets", f"only allowed with schedule timing, not {kind}")
    timing = Timing(kind, t_final, offsets, t_max)
    _check_duration(vehicles, limits, t_max)
    co = _sec(data, "cost")
    cost = Cost(_num(co["time"], "cost.time", lo=0.0), _num(co["energy"], "cost.energy", lo=0.0))
    if cost.time == 0.0 and cost.energy == 0.0:
        raise _fail("cost", "time and energy weights are both zero")
    if cost.time == 0.0 and kind != "fixed" and limits.v_min == 0.0:
        raise _fail("cost.time", "an energy-only cost needs fixed timing (or v_min > 0)")
    order = _int_in(m["order"], "order", "order")
    if dynamics.order == 2 and order < 3:
        raise _fail("order", "a double integrator/multirotor needs order >= 3 (velocity BCs)")
    if not isinstance(m["obstacles"], list):
        raise _fail("obstacles", "expected a list")
    obstacles, polytopes = [], []
    for k, ob in enumerate(m["obstacles"]):
        path = f"obstacles[{k}]"
        if isinstance(ob, Mapping) and ("vertices" in ob or "box" in ob):
            polytopes.append(_polytope(ob, path, dynamics.dim))
            continue
        _check_keys(ob, path, {"center", "radius", "vertices", "box"}, {"center", "radius"})
        center = _vec(ob["center"], f"{path}.center", (dynamics.dim,))
        obstacles.append(Obstacle(center, _num(ob["radius"], f"{path}.radius", lo=0.0,
                                               hi=RANGES["coordinate_m"][1])))
    clearance = _num(m["obstacle_clearance"], "obstacle_clearance", lo=0.0,
                     hi=RANGES["coordinate_m"][1])
    if polytopes and clearance == 0.0:
        raise _fail("obstacle_clearance", "polytope obstacles need a clearance > 0 (m), the "
                    "distance every vehicle keeps from them")
    raw_solver = data.get("solver") or {}
    _check_keys(raw_solver, "solver", set(DEFAULTS["solver"]))
    return Mission(
        name=m["name"], origin=origin, dynamics=dynamics, limits=limits, separation=separation,
        timing=timing, cost=cost, order=order, vehicles=vehicles, obstacles=tuple(obstacles),
        polytopes=tuple(polytopes),
        obstacle_clearance=clearance,
        altitude=altitude, solver=_solver(raw_solver), altitude_floor=floor,
        geofence=_geofence(data, dynamics.dim),
    )


def _check_duration(vehicles: tuple[VehicleSpec, ...], limits: Limits, t_max: float) -> None:
    """ValueError when a vehicle's limits cannot bring it to its goal within t_max: the
    straight line at v_max takes d / v_max, rest to rest at a_max at least 2 sqrt(d / a_max)
    (half the way accelerating, half braking)."""
    for v in vehicles:
        d = math.dist(v.start, v.goal)
        for key, bound, t_min in (("v_max", limits.v_max, d / limits.v_max),
                                  ("a_max", limits.a_max, 2.0 * math.sqrt(d / limits.a_max))):
            if t_min > t_max:
                raise _fail(f"limits.{key}", f"vehicle {v.id} needs at least {t_min:.3g} s for "
                            f"its {d:.3g} m at {key} = {bound:g}, more than timing.t_max = "
                            f"{t_max:g} s")


def _geofence(data: Mapping, dim: int) -> GeofenceSpec:
    raw = _sec(data, "geofence")
    lo = None if raw["min"] is None else _vec(raw["min"], "geofence.min", (dim,))
    hi = None if raw["max"] is None else _vec(raw["max"], "geofence.max", (dim,))
    if lo is None or hi is None:
        if lo is not None or hi is not None:
            raise _fail("geofence.min" if lo is None else "geofence.max",
                        "give both min and max (or neither: the mission's bounding box)")
    elif any(a >= b for a, b in zip(lo, hi, strict=True)):
        raise _fail("geofence.max", f"must exceed min {list(lo)} in every coordinate, got "
                    f"{list(hi)}")
    z = {}
    for key in ("floor", "ceiling"):
        if raw[key] is not None and dim != 3:
            raise _fail(f"geofence.{key}", "only meaningful for 3-D models")
        z[key] = None if raw[key] is None else _ranged(raw[key], f"geofence.{key}",
                                                       "coordinate_m")
    if z["floor"] is not None and z["ceiling"] is not None and z["floor"] >= z["ceiling"]:
        raise _fail("geofence.ceiling", f"must exceed the floor ({z['floor']}), got "
                    f"{z['ceiling']}")
    return GeofenceSpec(margin=_num(raw["margin"], "geofence.margin", lo=0.0,
                                    hi=RANGES["coordinate_m"][1]), min=lo,
                        max=hi, floor=z["floor"], ceiling=z["ceiling"])


def _polytope(ob: Mapping, path: str, dim: int) -> PolytopeObstacle:
    """A `PolytopeObstacle` from {vertices: [...]} or {box: {min, max}} (ENU m)."""
    from scipy.spatial import ConvexHull, QhullError

    _check_keys(ob, path, {"vertices", "box"})
    if "vertices" in ob and "box" in ob:
        raise _fail(path, "give vertices or box, not both")
    if "box" in ob:
        _check_keys(ob["box"], f"{path}.box", {"min", "max"}, {"min", "max"})
        lo = np.array(_vec(ob["box"]["min"], f"{path}.box.min", (dim,)))
        hi = np.array(_vec(ob["box"]["max"], f"{path}.box.max", (dim,)))
        if np.any(hi <= lo):
            raise _fail(f"{path}.box", f"max {hi.tolist()} must exceed min {lo.tolist()} "
                        "in every coordinate")
        corners = np.array(np.meshgrid(*zip(lo, hi, strict=True), indexing="ij"))
        return PolytopeObstacle(tuple(map(tuple, corners.reshape(dim, -1).T.tolist())))
    raw = ob["vertices"]
    if not isinstance(raw, list) or len(raw) < dim + 1:
        raise _fail(f"{path}.vertices", f"expected a list of at least {dim + 1} points")
    pts = np.array([_vec(v, f"{path}.vertices[{i}]", (dim,)) for i, v in enumerate(raw)])
    try:
        hull = ConvexHull(pts)
    except QhullError:
        raise _fail(f"{path}.vertices", f"the points span no {dim}-D volume (collinear or "
                    "coplanar)") from None
    return PolytopeObstacle(tuple(map(tuple, pts[np.sort(hull.vertices)].tolist())))


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission YAML file; errors name the file and the field."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ValueError(f"mission: {path}: not valid YAML: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise ValueError(f"mission: {path}: not a text file: {exc}") from exc
    try:
        return mission_from_dict(data)
    except ValueError as exc:
        raise ValueError(f"mission: {path}: {str(exc).removeprefix('mission: ')}") from exc
