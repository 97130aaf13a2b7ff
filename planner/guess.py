"""Initial guesses for the planners' NLPs (Problems 7 and 9), and the boundary conditions
every guess meets.

The NLPs are non-convex: IPOPT converges to the local optimum of the basin its start
falls in. The straight line is a good start in open space (bent to the right of travel,
a roundabout, so symmetric crossings do not start in a saddle), and the worst one through
obstacles: thesis ch. 4 single integrator, N = 5 — from the line through the three
obstacles IPOPT weaves between them (72.4 s); started on one side of all three, 65.1 s.

A *start* (`Start`) is one guess: per vehicle exact Bernstein coefficients (d, N+1) that
meet every pinned boundary condition (P1, P6), and a t_f guess. `starts(mission, count)`
gives distinct ones, in this order:

* roadmap starts (when obstacles stand in some vehicle's way): per vehicle the shortest
  obstacle-free polylines of several homotopy classes (`planner.roadmap`), fitted by
  least squares on the free control points of the straight-line guess; fleet
  combinations in order of total path length, interleaved with
* line starts: the straight line bent right, left, not at all, twice or half as much.

`solver.starts` says how many a cold plan solves (each through its own solve-certify
rounds; the best certified plan wins); by default (None) the `AUTO_STARTS` roadmap
starts when obstacles stand in the way, else the bent line alone, which costs nothing
more on easy missions.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from planner import roadmap
from planner.bernstein import Bernstein
from planner.bernstein_ops import (
    approximation_coefficients,
    basis_matrix,
    derivative_matrix,
    elevation_matrix,
)
from planner.mission import Mission
from planner.plan import Plan

#: Fixed-point passes of `initial_guess` between the guess curves and their t_f.
GUESS_TIME_PASSES = 4
#: Initial-guess roundabout: vehicles bend right so that at mid-time n of them would sit
#: on a circle this many E apart (radius spacing * n E / (2 pi)), at most this fraction
#: of their start-goal length sideways. Half the length lets an antipodal swap's ring be as
#: wide as its start circle (n E / pi); a quarter left 100 vehicles E apart, every
#: separation constraint nearly active from the start, and IPOPT crawling (> 10 min).
GUESS_RING_SPACING, GUESS_BEND_CAP = 2.0, 0.5
#: Starts of a cold plan when obstacles stand in some vehicle's way and `solver.starts`
#: is not given: the three shortest fleet combinations of roadmap classes. Path length
#: alone does not rank them: a low-degree curve cannot weave (ch. 4, N = 5: the shortest
#: class weaves and ends 11 % slower), and a detour of one vehicle can deconflict the
#: others (cluttered_3: the third combination is 2.4 % faster than the first).
AUTO_STARTS = 3
#: Bend factors of the line starts, in order (1: the roundabout right, -1: left).
LINE_BENDS = (1.0, -1.0, 0.0, 2.0, 0.5, -2.0, -0.5)
#: Spatial separation: of this many times the wanted roadmap combinations, those with
#: the fewest pairs of paths closer than E are kept (paths that cross, or squeeze a
#: vehicle between a neighbour and an obstacle, cannot be spatially separated there,
#: eq. 2.5: such starts end in slower basins or do not certify).
SPATIAL_POOL = 4
#: Samples per degree of the least-squares fit of a roadmap path.
FIT_SAMPLES_PER_DEGREE = 8


def end_accelerations(mission: Mission, k: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Vehicle k's pinned (start, goal) accelerations (ENU m/s^2, (d,)) or None (free).

    A multirotor without given ones starts and ends at hover: zero acceleration, since
    at rest it cannot accelerate horizontally before tilting (eq. 2.3 flat output)."""
    v = mission.vehicles[k]
    hover = np.zeros(mission.dim) if mission.dynamics.model == "multirotor" else None

    def pinned(a) -> np.ndarray | None:
        return hover if a is None else np.asarray(a, dtype=float)

    return pinned(v.start_acceleration), pinned(v.goal_acceleration)


def boundary_signature(mission: Mission, k: int) -> tuple[bool, bool, bool, bool]:
    """Which end conditions vehicle k pins: (v_start, v_goal, a_start, a_goal)."""
    v = mission.vehicles[k]
    a0, af = end_accelerations(mission, k)
    return (v.start_velocity is not None, v.goal_velocity is not None,
            a0 is not None, af is not None)


def free_columns(N: int, sig) -> list[int]:
    """Indices of the degree-N control points left free by the end conditions `sig`
    (`boundary_signature`): P_0, P_N are the end points (P1); a pinned velocity fixes
    P_1 / P_{N-1}, a pinned acceleration P_2 / P_{N-2} (P6)."""
    head = [j for j, on in ((1, sig[0]), (2, sig[2])) if on]
    tail = [j for j, on in ((N - 1, sig[1]), (N - 2, sig[3])) if on]
    if max(head, default=0) >= min(tail, default=N):
        raise ValueError(f"mission: order: {N} too low for the boundary conditions")
    return [j for j in range(1, N) if j not in head + tail]


def time_lower_bound(mission: Mission) -> float:
    """A lower bound on t_f (s) from the straight-line distances and v_max / a_max."""
    lengths = [float(np.linalg.norm(np.subtract(v.goal, v.start))) for v in mission.vehicles]
    lim = mission.limits
    bounds = [0.0]
    for length in lengths:
        if math.isfinite(lim.v_max):
            bounds.append(length / lim.v_max)
        if math.isfinite(lim.a_max) and mission.dynamics.order == 2:
            bounds.append(2.0 * math.sqrt(length / lim.a_max))
    return max(bounds)


def time_guess(mission: Mission) -> float:
    """Default t_f guess (s): the fixed t_f, `solver.t_guess`, or 1.3 `time_lower_bound`."""
    if mission.timing.kind == "fixed" and mission.timing.t_final is not None:
        return float(mission.timing.t_final)
    if mission.solver.t_guess is not None:
        return mission.solver.t_guess
    lb = time_lower_bound(mission)
    if lb <= 0.0:
        raise ValueError(
            "mission: limits: a free final time needs a finite v_max (or a_max) to be bounded")
    return 1.3 * lb


def guess_time(mission: Mission, guess: Sequence[np.ndarray],
               t_min: float | None = None) -> float | None:
    """t_f (s) at which the guess curves' control polygons already respect v_max and
    a_max (convex hull, P2), at least `t_min` (default `time_guess`); None for fixed
    timing."""
    if mission.timing.kind == "fixed":
        return None
    T = time_guess(mission) if t_min is None else t_min
    lim, N = mission.limits, mission.order
    for cp, off in zip(guess, mission.arrival_offsets(), strict=True):
        if math.isfinite(lim.v_max):
            speed = np.linalg.norm(cp @ derivative_matrix(N, 1.0, 1), axis=0).max()
            T = max(T, speed / lim.v_max - off)
        if math.isfinite(lim.a_max) and N >= 2:
            acc = np.linalg.norm(cp @ derivative_matrix(N, 1.0, 2), axis=0).max()
            T = max(T, math.sqrt(acc / lim.a_max) - off)
    return T


def _bump(N: int, a: int, b: int) -> np.ndarray | None:
    """(N+1,) Bernstein coefficients of tau^a (1 - tau)^b / its peak (1 at tau = a/(a+b)):
    B_a^(a+b) / C(a+b, a) (P1) elevated to degree N (P4); None when a + b > N. Its
    first a-1 (b-1) derivatives vanish at tau = 0 (1), so adding it keeps pinned ends."""
    M = a + b
    if M > N:
        return None
    c = np.zeros(M + 1)
    c[a] = 1.0 / (math.comb(M, a) * (a / M) ** a * (b / M) ** b)
    return c @ elevation_matrix(M, N - M)


def straight_line_guess(mission: Mission, bend: float = 1.0,
                        t_final: float | None = None) -> list[np.ndarray]:
    """Per vehicle (d, N+1) coefficients of the Hermite motion along the straight
    start-goal line over [0, t_final + offset] (default t_f: `time_guess`), cubic, or
    quintic where end accelerations are pinned (`end_accelerations`), matching the
    boundary velocities (a missing one means constant speed) — exact Bernstein
    coefficients, elevated to N (P4; A.7 approximation if N is lower) — bent to the right
    of travel by `bend` times `GUESS_RING_SPACING` n E / (2 pi) (a roundabout of n
    vehicles a little more than E apart), at most `GUESS_BEND_CAP` of the length, so that
    symmetric crossings do not start in a saddle (bend < 0: to the left; 0: straight).

    The bend is a multiple of `_bump`, flat to the pinned order at both ends, so the
    guess meets every boundary condition of `FlatProblem` exactly (P1, P6): the solver
    starts from this very curve, and pair selection, hyperplanes and `guess_time` see it."""
    N, n = mission.order, len(mission.vehicles)
    E = mission.separation.planned_distance
    T = time_guess(mission) if t_final is None else t_final
    out = []
    for k, v in enumerate(mission.vehicles):
        s, g = np.asarray(v.start, dtype=float), np.asarray(v.goal, dtype=float)
        delta = g - s
        length = float(np.linalg.norm(delta))
        Tk = T + mission.arrival_offsets()[k]
        m0 = delta if v.start_velocity is None else np.asarray(v.start_velocity) * Tk
        m1 = delta if v.goal_velocity is None else np.asarray(v.goal_velocity) * Tk
        a0, af = end_accelerations(mission, k)
        if a0 is None and af is None:  # cubic Hermite as Bernstein coefficients (P6)
            line = np.column_stack([s, s + m0 / 3, g - m1 / 3, g])
        else:  # quintic: also y''(0) = a0 Tk^2, y''(1) = af Tk^2 (P6); free ends: line's
            a0 = np.zeros_like(s) if a0 is None else a0 * Tk**2
            af = np.zeros_like(s) if af is None else af * Tk**2
            line = np.column_stack([s, s + m0 / 5, s + 2 * m0 / 5 + a0 / 20,
                                    g - 2 * m1 / 5 + af / 20, g - m1 / 5, g])
        deg = line.shape[1] - 1
        cp = (line @ elevation_matrix(deg, N - deg) if N >= deg
              else approximation_coefficients(Bernstein(line), N, 0.0, 1.0))
        sig = boundary_signature(mission, k)
        bump = _bump(N, 1 + sig[0] + sig[2], 1 + sig[1] + sig[3])
        if bend and bump is not None and length > 0.0 and np.hypot(*delta[:2]) > 1e-9 * length:
            right = np.zeros_like(s)
            right[:2] = np.array([delta[1], -delta[0]]) / np.hypot(delta[0], delta[1])
            amp = min(max(E, GUESS_RING_SPACING * n * E / (2.0 * math.pi)),
                      GUESS_BEND_CAP * length)
            cp = cp + bend * amp * np.outer(right, bump)
        out.append(cp)
    return out


def _timed(mission: Mission, curves_at: Callable[[float], list[np.ndarray]]) -> float | None:
    """t_f guess (s) of curves that depend on it (pinned boundary velocities scale with
    t_f): a few fixed-point passes of `guess_time`; None for fixed timing."""
    T = time_guess(mission)
    if mission.timing.kind == "fixed":
        return None
    for _ in range(GUESS_TIME_PASSES):
        T_new = guess_time(mission, curves_at(T), T)
        if T_new is None or T_new <= T * (1.0 + 1e-3):
            break
        T = T_new
    return T


def initial_guess(mission: Mission, bend: float = 1.0) -> tuple[list[np.ndarray], float | None]:
    """The line start: (`straight_line_guess` curves, t_f guess (s) or None for fixed
    timing). t_f is raised until the unbent curves' control polygons respect v_max and
    a_max (`guess_time`); the bend is a detour for deconfliction the solver shortens, and
    timing the guess by it starts IPOPT far too slow. The curves returned are those of
    the t_f returned."""
    T = _timed(mission, lambda T: straight_line_guess(mission, 0.0, T))
    return straight_line_guess(mission, bend, time_guess(mission) if T is None else T), T


def clearance_regions(mission: Mission) -> list[roadmap.Region]:
    """Planar (x, y) convex polygons containing every obstacle's clearance region: a
    circle / sphere of radius r + obstacle_clearance, a polytope's projected hull grown by
    obstacle_clearance (`roadmap.region`)."""
    c = mission.obstacle_clearance
    out = [roadmap.region(np.asarray(ob.center)[None, :2], ob.radius + c)
           for ob in mission.obstacles if ob.radius + c > 0.0]
    return out + [roadmap.region(p.vertex_array().T[:, :2], c) for p in mission.polytopes]


def path_guess(mission: Mission, k: int, line: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Vehicle k's line guess `line` (d, N+1) moved onto the planar polyline `points`
    (m, 2) from its start to its goal: least squares on the free control points
    (`free_columns`) between the curve at FIT_SAMPLES_PER_DEGREE N + 1 times and the
    polyline point at the same fraction of its length as the line's point of the
    start-goal segment. The pinned columns stay, so every boundary condition holds."""
    N = mission.order
    free = free_columns(N, boundary_signature(mission, k))
    s, g = line[:2, 0], line[:2, -1]
    delta = g - s
    if not free or len(points) <= 2 or not np.any(delta):
        return line
    tau = np.linspace(0.0, 1.0, FIT_SAMPLES_PER_DEGREE * N + 1)
    B = basis_matrix(N, tau)
    xy = line[:2] @ B.T
    frac = np.maximum.accumulate(np.clip((delta @ (xy - s[:, None])) / (delta @ delta), 0, 1))
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.r_[0.0, np.cumsum(seg)]
    target = np.stack([np.interp(frac * arc[-1], arc, points[:, i]) for i in range(2)])
    shift, *_ = np.linalg.lstsq(B[:, free], (target - xy).T, rcond=None)
    out = np.array(line, dtype=float)
    out[:2, free] += shift.T
    return out


@dataclass(frozen=True)
class Start:
    """One start of a cold plan: label (what it is, e.g. "roadmap 0", "line, bend -1"),
    curves per vehicle (d, N+1) ENU m over [0, t_guess + offset], t_guess (s; the fixed
    t_f for fixed timing)."""

    label: str
    curves: tuple[np.ndarray, ...]
    t_guess: float


def _combinations(lengths: Sequence[Sequence[float]], count: int) -> list[tuple[int, ...]]:
    """Up to `count` per-vehicle class choices (index tuples) in order of total length,
    best first: lengths[k] holds vehicle k's class lengths, ascending."""
    first = tuple(0 for _ in lengths)
    heap, seen = [(0.0, first)], {first}
    out: list[tuple[int, ...]] = []
    while heap and len(out) < count:
        extra, combo = heapq.heappop(heap)
        out.append(combo)
        for k, r in enumerate(combo):
            if r + 1 < len(lengths[k]):
                nxt = combo[:k] + (r + 1,) + combo[k + 1:]
                if nxt not in seen:
                    seen.add(nxt)
                    heapq.heappush(heap, (extra + lengths[k][r + 1] - lengths[k][r], nxt))
    return out


def _roadmaps(mission: Mission, count: int) -> list[list[roadmap.RoadmapPath]]:
    """Per vehicle up to `count` shortest paths of distinct homotopy classes."""
    regions = clearance_regions(mission)
    return [roadmap.homotopy_paths(v.start, v.goal, regions, count) for v in mission.vehicles]


def _in_the_way(paths: Sequence[Sequence[roadmap.RoadmapPath]]) -> bool:
    """True when some vehicle's shortest class is not the straight line, or it has others."""
    return any(len(p) > 1 or len(p[0].points) > 2 for p in paths)


def auto_starts(mission: Mission,
                paths: Sequence[Sequence[roadmap.RoadmapPath]] | None = None) -> int:
    """How many starts a cold plan solves: `solver.starts`, or by default `AUTO_STARTS`
    when obstacles stand in some vehicle's way (`planner.roadmap`; `paths`: the
    mission's `_roadmaps` of at least 2 classes when already found), else 1."""
    if mission.solver.starts is not None:
        return mission.solver.starts
    if not (mission.obstacles or mission.polytopes):
        return 1
    return AUTO_STARTS if _in_the_way(_roadmaps(mission, 2) if paths is None else paths) else 1


def _roadmap_starts(mission: Mission, count: int,
                    paths: Sequence[Sequence[roadmap.RoadmapPath]] | None = None
                    ) -> list[Start]:
    """Up to `count` roadmap starts (none when no obstacle stands in a vehicle's way): per
    vehicle a homotopy class's shortest path (`path_guess` onto the unbent line; the
    bent line for a vehicle whose path is straight), fleet combinations in order of total
    path length (spatial separation: of those with the fewest paths closer than E,
    `SPATIAL_POOL`). `paths`: the mission's `_roadmaps` of `count` classes, if found."""
    if not (mission.obstacles or mission.polytopes):
        return []
    paths = _roadmaps(mission, count) if paths is None else paths
    if not _in_the_way(paths):
        return []

    def along(combo):
        def curves_at(T):
            bent, line = straight_line_guess(mission, 1.0, T), straight_line_guess(mission, 0.0, T)
            return [bent[k] if paths[k][r].points.shape[0] <= 2
                    else path_guess(mission, k, line[k], paths[k][r].points)
                    for k, r in enumerate(combo)]
        return curves_at

    combos = _combinations([[p.length for p in vp] for vp in paths], SPATIAL_POOL * count)
    if mission.separation.kind == "spatial":  # paths closer than E cannot stay so (eq. 2.5)
        n, E = len(paths), mission.separation.planned_distance

        def conflicts(combo):
            return sum(roadmap.polyline_distance(paths[a][combo[a]].points,
                                                 paths[b][combo[b]].points) < E
                       for a in range(n) for b in range(a + 1, n))

        counts = [conflicts(c) for c in combos]
        combos = [c for c, x in zip(combos, counts, strict=True) if x == min(counts)]
    out = []
    for i, combo in enumerate(combos[:count]):
        curves_at = along(combo)
        T = _timed(mission, curves_at)
        T = time_guess(mission) if T is None else T
        out.append(Start(f"roadmap {i}", tuple(curves_at(T)), T))
    return out


def _line_start(mission: Mission, bend: float) -> Start:
    guess, T = initial_guess(mission, bend)
    return Start(f"line, bend {bend:g}", tuple(guess), time_guess(mission) if T is None else T)


def starts(mission: Mission, count: int,
           paths: Sequence[Sequence[roadmap.RoadmapPath]] | None = None) -> list[Start]:
    """Up to `count` distinct cold starts: the first `AUTO_STARTS` roadmap starts, then
    line starts (`LINE_BENDS`) and further roadmap starts in turn; without obstacles in
    the way, the line starts alone (the first is the bent line). `paths`: the mission's
    `_roadmaps` of `count` classes, if already found."""
    road = _roadmap_starts(mission, count, paths) if count > 1 else []
    out: list[Start] = []

    def add(s: Start) -> None:
        if not any(math.isclose(s.t_guess, o.t_guess) and all(
                np.allclose(a, b) for a, b in zip(s.curves, o.curves, strict=True))
                for o in out):
            out.append(s)

    for s in road[:AUTO_STARTS]:
        add(s)
    for i in range(max(len(road), len(LINE_BENDS))):
        if len(out) >= count:
            break
        if i < len(LINE_BENDS):
            add(_line_start(mission, LINE_BENDS[i]))
        if AUTO_STARTS + i < len(road):
            add(road[AUTO_STARTS + i])
    return out[:count]


def warm_guess(mission: Mission, warm: Sequence[Bernstein]) -> list[np.ndarray]:
    """A previous plan's curves as (d, N+1) coefficients of the mission's order (P4)."""
    if len(warm) != len(mission.vehicles):
        raise ValueError(f"warm_start: {len(warm)} curves for {len(mission.vehicles)} vehicles")
    out = []
    for k, c in enumerate(warm):
        if c.dim != mission.dim or c.degree > mission.order:
            raise ValueError(f"warm_start: curve {k} has dim {c.dim} / degree {c.degree}; "
                             f"mission needs dim {mission.dim}, degree <= {mission.order}")
        out.append(c.elevate(mission.order - c.degree).cpts if c.degree < mission.order
                   else c.cpts)
    return out


def plan_starts(mission: Mission, warm_start: Plan | None) -> list[Start]:
    """The starts a plan solves: a previous plan's curves and t_f (`warm_guess`), or
    `auto_starts` cold `starts`; fixed timing: its t_f."""
    if warm_start is None:
        if mission.solver.starts is None and (mission.obstacles or mission.polytopes):
            paths = _roadmaps(mission, AUTO_STARTS)  # found once for both
            return starts(mission, auto_starts(mission, paths), paths)
        return starts(mission, auto_starts(mission))
    t_guess = time_guess(mission) if mission.timing.kind == "fixed" else warm_start.t_final
    return [Start("warm start", tuple(warm_guess(mission, warm_start.curves)), t_guess)]
