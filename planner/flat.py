"""Flat-output Bernstein transcription (thesis chapter 3, Problem 7) solved with CasADi/IPOPT.

Decision variables: the free Bernstein coefficients of every vehicle's flat output (its
position, (d, N+1) per vehicle) and the common final time t_f. Boundary conditions sit on
the end coefficients (P1): P_0 = start, P_N = goal, and with a boundary velocity v,
P_1 = P_0 + v T / N, P_{N-1} = P_N - v T / N (P6). Speed, acceleration, turn-rate,
obstacle and separation constraints are whole-curve constraints on coefficients
(`planner.constraints`); spatial separation uses one separating hyperplane per sub-square
of (t_i, t_j). The problem is built in scaled units (length L, time Ts) as a
block-structured SX NLP (`planner.blocknlp`: exact Jacobians and Hessians assembled per
vehicle / pair) and solved by IPOPT (sparse MUMPS). Pairs that cannot matter are pruned;
certification on all pairs adds back those that fail (`solve_certify_rounds`, shared with
the general planner of `planner.general`).

Initial guess: the cubic (quintic with pinned end accelerations) Hermite motion along
the straight line as exact Bernstein coefficients, bent to the right of travel so that
symmetric crossings (swaps) do not start in a saddle; it meets every boundary condition,
so IPOPT starts from it exactly. Or a warm start from a previous plan.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, TypeVar

import casadi as ca
import numpy as np

from planner import blocknlp, polytopes
from planner import constraints as cons
from planner.bernstein import Bernstein
from planner.bernstein_ops import (
    approximation_coefficients,
    basis_matrix,
    derivative_matrix,
    elevation_matrix,
)
from planner.certify import DEFAULT_TOL, Certificate, certify_curves
from planner.constraints import sparse_dm
from planner.mission import Mission
from planner.plan import Plan

if TYPE_CHECKING:
    from planner.general import GeneralSolution

#: progress(iteration, objective, constraint violation) called at every IPOPT iteration.
Progress = Callable[[int, float, float], None]
#: IPOPT's initial barrier parameter when warm-starting from a previous solution.
WARM_MU_INIT = 1e-5
#: Separation constraints to impose: vehicle index pair (a < b) -> spatial sub-squares
#: (p, q) of the `spatial_pieces` x `spatial_pieces` grid (empty for temporal separation).
Selection = dict[tuple[int, int], tuple[tuple[int, int], ...]]
#: Fixed-point passes of `initial_guess` between the guess curves and their t_f.
GUESS_TIME_PASSES = 4
#: Initial-guess roundabout: vehicles bend right so that at mid-time n of them would sit
#: on a circle this many E apart (radius spacing * n E / (2 pi)), at most this fraction
#: of their start-goal length sideways. Half the length lets an antipodal swap's ring be as
#: wide as its start circle (n E / pi); a quarter left 100 vehicles E apart, every
#: separation constraint nearly active from the start, and IPOPT crawling (> 10 min).
GUESS_RING_SPACING, GUESS_BEND_CAP = 2.0, 0.5
#: Per-vehicle constant vectors hold 6 d-vectors (start, goal, 2 velocities, 2 accelerations).
_N_CONST = 6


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


@dataclass(frozen=True)
class SolverStats:
    """What IPOPT did: return status, iterations, wall times (s), problem size."""

    status: str
    success: bool
    iterations: int
    solve_time_s: float
    build_time_s: float
    n_variables: int
    n_constraints: int
    objective: float
    n_pairs: int
    rounds: int = 1

    def to_dict(self) -> dict:
        return dict(vars(self))


@dataclass(frozen=True)
class FlatSolution:
    """Curves (one Bernstein per vehicle, position ENU m over [0, t_i]), t_f (s), stats."""

    curves: tuple[Bernstein, ...]
    t_final: float
    stats: SolverStats


class IterationCallback(ca.Callback):
    """Forwards IPOPT iterations to a `Progress` function (objective, max violation)."""

    def __init__(self, nx: int, ng: int, lbg: np.ndarray, ubg: np.ndarray, fn: Progress):
        ca.Callback.__init__(self)
        self._nx, self._ng, self._fn = nx, ng, fn
        self._lbg, self._ubg = lbg, ubg
        self._k = 0
        self.construct("coopmav_progress", {"enable_fd": False})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "ret"

    def get_sparsity_in(self, i):
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.dense(1)
        if name in ("x", "lam_x"):
            return ca.Sparsity.dense(self._nx)
        if name in ("g", "lam_g"):
            return ca.Sparsity.dense(self._ng)
        return ca.Sparsity(0, 0)

    def eval(self, arg):
        g = np.asarray(arg[2]).ravel()
        viol = float(np.max(np.maximum(self._lbg - g, g - self._ubg), initial=0.0))
        self._fn(self._k, float(arg[1]), max(viol, 0.0))
        self._k += 1
        return [0]


def solve_nlp(name: str, mission: Mission, built: dict, x0: np.ndarray, lbx: np.ndarray,
              ubx: np.ndarray, *, progress: Progress | None, warm: bool, n_pairs: int,
              t_build: float) -> tuple[np.ndarray, SolverStats]:
    """Solve a `blocknlp.build` NLP (constraints g >= 10 constr_tol) with IPOPT: exact
    block Jacobian and Hessian, sparse MUMPS, the mission's solver options; `warm`: x0 is a
    previous solution (small fixed barrier), else the adaptive barrier update (copes far
    better with swaps). `t_build`: perf_counter() when building began. Returns (x, stats)."""
    sv = mission.solver
    nx, ng = built["x"].shape[0], built["g"].shape[0]
    lbg, ubg = np.full(ng, 10.0 * sv.constr_tol), np.full(ng, np.inf)
    opts = {
        "ipopt.max_iter": sv.max_iter, "ipopt.tol": sv.tol,
        "ipopt.constr_viol_tol": sv.constr_tol,
        "ipopt.print_level": 5 if sv.verbose else 0, "ipopt.sb": "yes",
        "print_time": False, "jac_g": built["jac_g"], "hess_lag": built["hess_lag"],
    }
    if warm:
        opts["ipopt.mu_init"] = WARM_MU_INIT
    else:
        opts["ipopt.mu_strategy"] = "adaptive"
    callback = None
    if progress is not None:
        callback = IterationCallback(nx, ng, lbg, ubg, progress)
        opts["iteration_callback"] = callback
    solver = ca.nlpsol(name, "ipopt", {"x": built["x"], "f": built["f"], "g": built["g"]},
                       opts)
    build_time = time.perf_counter() - t_build
    t0 = time.perf_counter()
    sol = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    solve_time = time.perf_counter() - t0
    st = solver.stats()
    stats = SolverStats(
        status=str(st.get("return_status", "unknown")), success=bool(st.get("success")),
        iterations=int(st.get("iter_count", -1)), solve_time_s=solve_time,
        build_time_s=build_time, n_variables=nx, n_constraints=ng,
        objective=float(sol["f"]), n_pairs=n_pairs)
    del callback
    return np.asarray(sol["x"]).ravel(), stats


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


def straight_line_guess(mission: Mission, bend: bool = True,
                        t_final: float | None = None) -> list[np.ndarray]:
    """Per vehicle (d, N+1) coefficients of the Hermite motion along the straight
    start-goal line over [0, t_final + offset] (default t_f: `time_guess`), cubic, or
    quintic where end accelerations are pinned (`end_accelerations`), matching the
    boundary velocities (a missing one means constant speed) — exact Bernstein
    coefficients, elevated to N (P4; A.7 approximation if N is lower) — bent to the right
    of travel by `GUESS_RING_SPACING` n E / (2 pi) (a roundabout of n vehicles a little
    more than E apart), at most `GUESS_BEND_CAP` of the length, so that symmetric
    crossings do not start in a saddle.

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
            cp = cp + amp * np.outer(right, bump)
        out.append(cp)
    return out


def initial_guess(mission: Mission) -> tuple[list[np.ndarray], float | None]:
    """Cold-start guess: (`straight_line_guess` curves, t_f guess (s) or None for fixed
    timing). t_f is raised until the unbent curves' control polygons respect v_max and
    a_max (`guess_time`); the bend is a detour for deconfliction the solver shortens, and
    timing the guess by it starts IPOPT far too slow. Pinned boundary velocities scale
    the curves with t_f, hence a few fixed-point passes (the curves returned are those of
    the t_f returned)."""
    T = time_guess(mission)
    if mission.timing.kind == "fixed":
        return straight_line_guess(mission, t_final=T), None
    for _ in range(GUESS_TIME_PASSES):
        T_new = guess_time(mission, straight_line_guess(mission, False, T), T)
        if T_new is None or T_new <= T * (1.0 + 1e-3):
            break
        T = T_new
    return straight_line_guess(mission, t_final=T), T


class FlatProblem:
    """Problem 7 for one mission: builds the NLP for a given set of vehicle pairs and solves it.

    Scaled units: lengths / L (largest start-goal distance), times / Ts (t_f guess); the
    shift `c0` (centroid of all boundary points) is removed from positions.
    """

    def __init__(self, mission: Mission):
        self.mission = mission
        if mission.dynamics.model == "unicycle" and mission.order < 2:
            raise ValueError("mission: order: turn-rate constraints need order >= 2")
        pts = np.array([p for v in mission.vehicles for p in (v.start, v.goal)], dtype=float)
        self.c0 = pts.mean(axis=0)
        lengths = [float(np.linalg.norm(np.subtract(v.goal, v.start)))
                   for v in mission.vehicles]
        self.L = float(max(max(lengths), mission.separation.planned_distance, 1e-3))
        self.Ts = time_guess(mission)
        self.fixed_T = mission.timing.kind == "fixed"
        self.offsets = mission.arrival_offsets()
        self._check_boundaries()
        for k in range(len(mission.vehicles)):
            self._free_columns(self.signature(k))

    # -- scaled data -------------------------------------------------------------------
    def _scale_point(self, p) -> np.ndarray:
        return (np.asarray(p, dtype=float) - self.c0) / self.L

    def _check_boundaries(self) -> None:
        m = self.mission
        E = m.separation.planned_distance
        for k, v in enumerate(m.vehicles):
            for key in ("start", "goal"):
                p = np.asarray(getattr(v, key))
                for j, ob in enumerate(m.obstacles):
                    gap = np.linalg.norm(p - ob.center) - ob.radius - m.obstacle_clearance
                    if gap < 0.0:
                        raise ValueError(f"mission: vehicles[{k}].{key}: inside obstacles[{j}] "
                                         f"(clearance short by {-gap:.3g} m)")
        polytopes.check_endpoints(m)
        if m.separation.kind == "none":
            return
        for key in ("start", "goal"):
            P = np.array([getattr(v, key) for v in m.vehicles])
            D = np.linalg.norm(P[:, None, :] - P[None, :, :], axis=-1) + np.eye(len(P)) * 1e300
            a, b = np.unravel_index(np.argmin(D), D.shape)
            if D[a, b] < E:
                raise ValueError(f"mission: vehicles[{max(a, b)}].{key}: {D[a, b]:.3g} m from "
                                 f"vehicles[{min(a, b)}].{key}, closer than separation {E} m")

    # -- building ------------------------------------------------------------------------
    def signature(self, k: int) -> tuple[bool, bool, bool, bool]:
        """Which end conditions vehicle k pins (`boundary_signature`)."""
        return boundary_signature(self.mission, k)

    def _free_columns(self, sig) -> list[int]:
        """Indices of the control points left free by the end conditions `sig` (P1, P6)."""
        N = self.mission.order
        head = [j for j, on in ((1, sig[0]), (2, sig[2])) if on]
        tail = [j for j, on in ((N - 1, sig[1]), (N - 2, sig[3])) if on]
        if max(head, default=0) >= min(tail, default=N):
            raise ValueError(f"mission: order: {N} too low for the boundary conditions")
        return [j for j in range(1, N) if j not in head + tail]

    def free_shape(self, sig) -> tuple[int, int]:
        """(rows, columns) of a vehicle's free control points for a BC signature."""
        m = self.mission
        return (2 if m.dynamics.fixed_altitude else m.dim), len(self._free_columns(sig))

    def constants(self, k: int) -> np.ndarray:
        """Vehicle k's constants c = [start, goal, v_start, v_goal, a_start, a_goal (scaled),
        offset / Ts] (length `_N_CONST` d + 1)."""
        v, d = self.mission.vehicles[k], self.mission.dim
        vel = [np.zeros(d) if w is None else np.asarray(w) * self.Ts / self.L
               for w in (v.start_velocity, v.goal_velocity)]
        acc = [np.zeros(d) if w is None else np.asarray(w) * self.Ts**2 / self.L
               for w in end_accelerations(self.mission, k)]
        return np.concatenate([self._scale_point(v.start), self._scale_point(v.goal), *vel,
                               *acc, [self.offsets[k] / self.Ts]])

    def control_points(self, sig, z, T, c):
        """Scaled control points (d, N+1) from free variables z, scaled t_f T and constants c
        (P1: end points fixed; P6: P_1 = P_0 + v T_k / N, P_{N-1} = P_N - v T_k / N and,
        with w = T_k^2 / (N (N-1)), P_2 = 2 P_1 - P_0 + a w, P_{N-2} = 2 P_{N-1} - P_N + a w)."""
        d, N = self.mission.dim, self.mission.order
        s, g, v0, vf, a0, af = (c[i * d:(i + 1) * d] for i in range(6))
        Tk = T + c[6 * d]
        rows, n_free = self.free_shape(sig)
        free = ca.reshape(z, rows, n_free)
        if rows < d:  # fixed altitude: the z row stays at the start altitude
            free = ca.vertcat(free, ca.repmat(s[2], 1, n_free))
        cols: list = [None] * (N + 1)
        for i, j in enumerate(self._free_columns(sig)):
            cols[j] = free[:, i]
        cols[0], cols[N] = s, g
        if sig[0]:
            cols[1] = s + v0 * Tk / N
        if sig[1]:
            cols[N - 1] = g - vf * Tk / N
        w = Tk**2 / (N * (N - 1))
        if sig[2]:
            cols[2] = 2 * cols[1] - s + a0 * w
        if sig[3]:
            cols[N - 2] = 2 * cols[N - 1] - g + af * w
        return ca.horzcat(*cols), Tk

    def vehicle_block_fn(self, sig) -> ca.Function:
        """Block (u = [z; T], c) -> (g, f): one vehicle's speed, acceleration, turn-rate and
        obstacle constraints (g >= 0 on refined coefficients) and its cost terms."""
        m, N = self.mission, self.mission.order
        K, r = m.solver.subdivisions, m.solver.elevation
        lim, Ts, L = m.limits, self.Ts, self.L
        nz = int(np.prod(self.free_shape(sig)))
        u, c = ca.SX.sym("u", nz + 1), ca.SX.sym("c", _N_CONST * m.dim + 1)
        P, Tk = self.control_points(sig, u[:nz], u[nz], c)

        def refined(h, interior=False):
            return ca.vec(h @ sparse_dm(cons.refine_matrix(h.shape[1] - 1, K, r, interior)))

        # speed / acceleration rows divided by their bound's scale, O(1) in T (unit
        # bounds: ||y'||^2 <= T^2, ||y''||^2 <= T^4): unscaled, the acceleration rows
        # outweighed the rest by (a_max Ts^2 / L)^2 and IPOPT stalled on straight missions
        g = []
        V = refined(cons.speed_core(P))
        if math.isfinite(lim.v_max):
            g.append(Tk**2 - V / (lim.v_max * Ts / L) ** 2)
        if lim.v_min > 0.0:
            g.append(V / (lim.v_min * Ts / L) ** 2 - Tk**2)
        f = 0
        if N >= 2:
            h = cons.accel_core(P)
            if math.isfinite(lim.a_max):
                g.append(Tk**4 - refined(h) / (lim.a_max * Ts**2 / L) ** 2)
            smooth = ca.sum2(h) / h.shape[1]  # int_0^1 ||y''(tau)||^2 dtau (P7)
            w_e = m.cost.energy * L**2 / Ts**4  # sum_i int ||a_i||^2 dt, scaled
            f = w_e * smooth / Tk**3 + m.solver.regularization * smooth / len(m.vehicles)
        if m.dynamics.model == "unicycle" and math.isfinite(lim.omega_max):
            sq, cross = cons.turn_core(P)
            wT = lim.omega_max * Ts * Tk
            g += [wT * refined(sq) - refined(cross), wT * refined(sq) + refined(cross)]
        for ob in m.obstacles:
            R = (ob.radius + m.obstacle_clearance) / L
            if R > 0.0:
                g.append(refined(cons.obstacle_core(P, self._scale_point(ob.center), R), True))
        return ca.Function("vehicle_block", [u, c], [ca.vertcat(*g) if g else ca.SX(0, 1), f])

    def temporal_order(self, a: int, b: int) -> tuple[int, int, bool]:
        """(first, second, staggered): the pair with the earlier arrival first (schedule
        offsets), and whether their arrivals differ (`pair_block_fn(staggered=True)`)."""
        first, second = (a, b) if self.offsets[a] <= self.offsets[b] else (b, a)
        return first, second, bool(self.offsets[first] != self.offsets[second])

    def pair_block_fn(self, sa, sb, hyperplane: bool, staggered: bool = False) -> ca.Function:
        """Block of one separation item: temporal (u = [z_a; z_b; T]) or one spatial
        sub-square's separating hyperplane (u = [z_a; z_b; h; T], c also holds S_p, S_q).

        Temporal, `staggered` (a arrives at T_a before b at T_b, schedule offsets; eq. 2.4
        at equal times t): while both fly, a's curve against b's piece on [0, rho], rho =
        T_a / T_b; then a holds its goal, against b's piece on [rho, 1] (`split_matrices`,
        P3, symbolic in T) — both pieces on the same time interval, so the product property
        (P5) applies. Their shared end (b at T_a) is kept; the fixed ends are dropped."""
        m, N, d = self.mission, self.mission.order, self.mission.dim
        E = m.separation.planned_distance / self.L
        na, nb = (int(np.prod(self.free_shape(x))) for x in (sa, sb))
        nh = d + 1 if hyperplane else 0
        nv = _N_CONST * d + 1
        nc = 2 * nv + (2 * (N + 1) ** 2 if hyperplane else 0)
        u, c = ca.SX.sym("u", na + nb + nh + 1), ca.SX.sym("c", nc)
        T = u[-1]
        Pa, Ta = self.control_points(sa, u[:na], T, c[:nv])
        Pb, Tb = self.control_points(sb, u[na:na + nb], T, c[nv:2 * nv])
        if not hyperplane and staggered:
            Rf = cons.refine_matrix(2 * N, m.solver.subdivisions, m.solver.elevation)
            left, right = cons.split_matrices(N, Ta / Tb)
            held = ca.repmat(Pa[:, N], 1, N + 1)
            g = ca.vertcat(ca.vec(cons.temporal_core(Pa, Pb @ left, E) @ sparse_dm(Rf[:, 1:])),
                           ca.vec(cons.temporal_core(held, Pb @ right, E)
                                  @ sparse_dm(Rf[:, :-1])))
        elif not hyperplane:
            R = sparse_dm(cons.refine_matrix(2 * N, m.solver.subdivisions, m.solver.elevation,
                                             True))
            g = ca.vec(cons.temporal_core(Pa, Pb, E) @ R)
        else:
            off = 2 * nv
            Sp = ca.reshape(c[off:off + (N + 1) ** 2], N + 1, N + 1)
            Sq = ca.reshape(c[off + (N + 1) ** 2:], N + 1, N + 1)
            h = u[na + nb:na + nb + nh]
            g = cons.hyperplane_core(Pa @ Sp, Pb @ Sq, h[:d], h[d], E)
        return ca.Function("pair_block", [u, c], [g, 0])

    def build(self, selection: Selection):
        """Block-structured NLP (`planner.blocknlp`) for the separation items in `selection`.

        x = [z_0 ... z_{n-1} (free control points), h (one (n, c) per spatial sub-square),
        o (one (n, c) per `planner.polytopes` item), T (t_f / Ts)]; T is fixed at 1 for fixed
        timing."""
        m, N, d = self.mission, self.mission.order, self.mission.dim
        n = len(m.vehicles)
        sigs = [self.signature(k) for k in range(n)]
        sizes = [int(np.prod(self.free_shape(sg))) for sg in sigs]
        z_off = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        consts = [self.constants(k) for k in range(n)]
        pairs = sorted(selection)
        items = [(a, b, p, q) for a, b in pairs for p, q in selection[(a, b)]]
        h_off = int(z_off[-1])
        o_off = h_off + len(items) * (d + 1)
        nx = o_off + len(polytopes.items(m)) * (d + 1) + 1
        t_idx = nx - 1

        def zidx(k):
            return np.arange(z_off[k], z_off[k + 1])

        groups: dict = {}
        for k in range(n):
            groups.setdefault(("v", sigs[k]), []).append(
                (np.concatenate([zidx(k), [t_idx]]), consts[k]))
        if m.separation.kind == "temporal":
            for pair in pairs:
                a, b, staggered = self.temporal_order(*pair)
                groups.setdefault(("t", sigs[a], sigs[b], staggered), []).append(
                    (np.concatenate([zidx(a), zidx(b), [t_idx]]),
                     np.concatenate([consts[a], consts[b]])))
        S = cons.piece_matrices(N, m.solver.spatial_pieces)
        for i, (a, b, p, q) in enumerate(items):
            hidx = h_off + i * (d + 1) + np.arange(d + 1)
            groups.setdefault(("h", sigs[a], sigs[b]), []).append(
                (np.concatenate([zidx(a), zidx(b), hidx, [t_idx]]),
                 np.concatenate([consts[a], consts[b], S[p].ravel(order="F"),
                                 S[q].ravel(order="F")])))
        blocks = polytopes.blocks(self, sigs, [zidx(k) for k in range(n)], consts, o_off, t_idx)
        for key, rows in groups.items():
            fn = (self.vehicle_block_fn(key[1]) if key[0] == "v"
                  else self.pair_block_fn(key[1], key[2], key[0] == "h",
                                          staggered=key[0] == "t" and key[3]))
            blocks.append(blocknlp.Block(fn, np.stack([r[0] for r in rows]).astype(int),
                                         np.stack([r[1] for r in rows])))
        cost = np.zeros(nx)
        cost[t_idx] = m.cost.time if not self.fixed_T else 0.0
        nlp = blocknlp.build(nx, blocks, cost)
        nlp.update(sigs=sigs, z_off=z_off, consts=consts, items=items, o_off=o_off,
                   t_idx=t_idx)
        return nlp

    # -- solving -------------------------------------------------------------------------
    def _x0(self, built, guess: Sequence[np.ndarray], T_guess: float) -> np.ndarray:
        x0 = np.zeros(built["x"].shape[0])
        for k, cp in enumerate(guess):
            scaled = (np.asarray(cp, dtype=float) - self.c0[:, None]) / self.L
            rows, _ = self.free_shape(built["sigs"][k])
            x0[built["z_off"][k]:built["z_off"][k + 1]] = \
                scaled[:rows, self._free_columns(built["sigs"][k])].ravel(order="F")
        if built["items"]:
            x0[built["z_off"][-1]:built["o_off"]] = self.hyperplane_guess(built["items"], guess)
        x0[built["o_off"]:built["t_idx"]] = polytopes.hyperplane_guess(self, guess)
        x0[built["t_idx"]] = 1.0 if self.fixed_T else T_guess / self.Ts
        return x0

    def hyperplane_guess(self, items, guess: Sequence[np.ndarray]) -> np.ndarray:
        """Initial (n, c) of each separating hyperplane: the unit vector between the
        centroids of the two pieces' control points and their midpoint's offset."""
        K, N = self.mission.solver.spatial_pieces, self.mission.order
        S = cons.piece_matrices(N, K)
        scaled = [(np.asarray(c, dtype=float) - self.c0[:, None]) / self.L for c in guess]
        out = np.zeros((len(items), self.mission.dim + 1))
        for i, (a, b, p, q) in enumerate(items):
            out[i] = cons.centroid_plane((scaled[a] @ S[p]).mean(axis=1),
                                         (scaled[b] @ S[q]).mean(axis=1))
        return out.ravel()

    def solve(self, selection: Selection, guess: Sequence[np.ndarray] | None = None,
              t_guess: float | None = None, progress: Progress | None = None,
              warm: bool = False) -> FlatSolution:
        """Solve with IPOPT from `guess` (per-vehicle (d, N+1) ENU coefficients, default the
        bent straight line) and `t_guess` (s); `warm`: the guess is a previous solution."""
        m = self.mission
        t_build = time.perf_counter()
        built = self.build(selection)
        nx = built["x"].shape[0]
        lbx, ubx = np.full(nx, -np.inf), np.full(nx, np.inf)
        t_idx = built["t_idx"]
        if self.fixed_T:
            lbx[t_idx] = ubx[t_idx] = 1.0
        else:
            lb = time_lower_bound(m)
            lbx[t_idx] = 1e-3 * lb / self.Ts if lb > 0 else 1e-6
        if guess is None:
            guess, t_guess = initial_guess(m)
        x0 = self._x0(built, guess, self.Ts if t_guess is None else t_guess)
        xs, stats = solve_nlp("coopmav_flat", m, built, x0, lbx, ubx, progress=progress,
                              warm=warm, n_pairs=len(selection), t_build=t_build)
        return FlatSolution(curves=self._curves(built, xs), t_final=float(self.Ts * xs[t_idx]),
                            stats=stats)

    def _curves(self, built, xs: np.ndarray) -> tuple[Bernstein, ...]:
        T = xs[built["t_idx"]]
        curves = []
        for k, sig in enumerate(built["sigs"]):
            z = xs[built["z_off"][k]:built["z_off"][k + 1]]
            P, Tk = self.control_points(sig, ca.DM(z), ca.DM(T), ca.DM(built["consts"][k]))
            cp = np.asarray(P) * self.L + self.c0[:, None]
            curves.append(Bernstein(cp, 0.0, float(Tk) * self.Ts))
        return tuple(curves)


def select_pairs(mission: Mission, curves: Sequence[np.ndarray],
                 t_final: float | None = None) -> Selection:
    """The separation constraints that can matter near `curves` (per-vehicle (d, N+1) ENU
    coefficients, vehicle k's over [0, t_final + offset_k]; t_final default `time_guess`):
    a pair (and a spatial sub-square) is kept when its distance on these curves (temporal:
    at equal times, an early arrival holding its goal) is below E (1 + prune_margin).
    Pruned constraints are re-checked by certification after the solve (`plan_mission`)."""
    kind, E = mission.separation.kind, mission.separation.planned_distance
    n = len(curves)
    if kind == "none" or n < 2:
        return {}
    reach = E * (1.0 + mission.solver.prune_margin)
    C = np.stack([np.asarray(c, dtype=float) for c in curves])  # (n, d, N+1)
    N = C.shape[2] - 1
    a_idx, b_idx = np.triu_indices(n, 1)
    if kind == "temporal":
        durations = (time_guess(mission) if t_final is None else t_final) \
            + mission.arrival_offsets()
        t = np.linspace(0.0, durations.max(), 8 * N + 1)
        Y = np.stack([C[k] @ basis_matrix(N, np.minimum(t / durations[k], 1.0)).T
                      for k in range(n)])  # (n, d, S)
        dist = np.linalg.norm(Y[a_idx] - Y[b_idx], axis=1).min(axis=1)
        return {(int(a), int(b)): () for a, b in zip(a_idx[dist < reach], b_idx[dist < reach],
                                                       strict=True)}
    K = mission.solver.spatial_pieces
    pieces = np.stack([C @ S for S in cons.piece_matrices(N, K)], 1)
    lo, hi = pieces.min(axis=3), pieces.max(axis=3)  # (n, K, d) boxes of the pieces' hulls
    gap = np.maximum(0.0, np.maximum(lo[a_idx][:, :, None] - hi[b_idx][:, None],
                                     lo[b_idx][:, None] - hi[a_idx][:, :, None]))
    box_dist = np.linalg.norm(gap, axis=3)  # (pairs, K, K) lower bound of the hull distance
    out: Selection = {}
    for k, (a, b) in enumerate(zip(a_idx, b_idx, strict=True)):
        blocks = tuple((int(p), int(q)) for p, q in zip(*np.nonzero(box_dist[k] < reach),
                                                        strict=True))
        if blocks:
            out[(int(a), int(b))] = blocks
    return out


def merge_selections(a: Selection, b: Selection) -> Selection:
    """Union of two selections (pairs and their spatial sub-squares)."""
    return {k: tuple(sorted(set(a.get(k, ())) | set(b.get(k, ())))) for k in a.keys() | b.keys()}


def failed_blocks(mission: Mission, curves: Sequence[Bernstein], failures) -> Selection:
    """Selection entries for failed separation certificates: the pair, and for spatial
    separation the 3 x 3 sub-squares around the certified argmin (t_i, t_j)."""
    index = {v.id: k for k, v in enumerate(mission.vehicles)}
    K = mission.solver.spatial_pieces
    out: Selection = {}
    for c in failures:
        a, b = index[c.ids[0]], index[c.ids[1]]
        if c.kind == "temporal":
            out[(min(a, b), max(a, b))] = ()
            continue
        cells = [min(int(K * (t - curves[k].t0) / curves[k].duration), K - 1)
                 for k, t in zip((a, b), c.t, strict=True)]
        if a > b:
            a, b, cells = b, a, cells[::-1]
        out[(a, b)] = tuple((p, q) for p in range(cells[0] - 1, cells[0] + 2)
                            for q in range(cells[1] - 1, cells[1] + 2)
                            if 0 <= p < K and 0 <= q < K)
    return out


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


def start_guess(mission: Mission, warm_start: Plan | None
                ) -> tuple[list[np.ndarray], float]:
    """(per-vehicle (d, N+1) ENU coefficients, t_f guess s): a previous plan's curves and
    t_f (`warm_guess`), or the cold `initial_guess`; fixed timing: its t_f."""
    t_guess: float | None
    if warm_start is not None:
        guess, t_guess = warm_guess(mission, warm_start.curves), warm_start.t_final
    else:
        guess, t_guess = initial_guess(mission)
    if mission.timing.kind == "fixed" or t_guess is None:   # None only for fixed timing
        t_guess = time_guess(mission)
    return guess, t_guess


#: A round's solution: Problem 7's or Problem 9's (both have .curves, .t_final, .stats).
RoundSolution = TypeVar("RoundSolution", "FlatSolution", "GeneralSolution")


def solve_certify_rounds(
    mission: Mission,
    solve: Callable[[Selection, Sequence[np.ndarray], float, bool], RoundSolution],
    warm_start: Plan | None, tol: float = DEFAULT_TOL,
) -> tuple[RoundSolution, tuple[Certificate, ...], float]:
    """Coarse-to-fine solve-certify rounds, shared by Problems 7 and 9: separation items
    start with those that can matter near the guess (`start_guess`, `select_pairs`); after
    each solve the curves are certified on ALL pairs and the failed separation items
    (`failed_blocks`) are added, then the problem is re-solved from the last solution,
    for at most `solver.max_rounds` rounds. The first round is warm (small barrier) only
    from `warm_start`: later rounds start outside the added constraints, where the
    adaptive barrier does far better. Returns (solution with summed build / solve times,
    iterations and rounds in its stats, certificates, certification time s)."""
    guess, t_guess = start_guess(mission, warm_start)
    selection = select_pairs(mission, guess, t_guess)
    build = solve_time = cert = 0.0
    iterations = rounds = 0
    while True:
        rounds += 1
        sol = solve(selection, guess, t_guess, warm_start is not None and rounds == 1)
        build += sol.stats.build_time_s
        solve_time += sol.stats.solve_time_s
        iterations += sol.stats.iterations
        t0 = time.perf_counter()
        certs = certify_curves(mission, sol.curves, tol=tol)
        cert += time.perf_counter() - t0
        failed = [c for c in certs if not c.ok and c.kind in ("temporal", "spatial")]
        if not failed or rounds >= mission.solver.max_rounds:
            break
        grown = merge_selections(selection, failed_blocks(mission, sol.curves, failed))
        if grown == selection:
            break
        selection, guess, t_guess = grown, [c.cpts for c in sol.curves], sol.t_final
    stats = dataclasses.replace(sol.stats, build_time_s=build, solve_time_s=solve_time,
                                iterations=iterations, rounds=rounds)
    return dataclasses.replace(sol, stats=stats), certs, cert


def plan_mission(mission: Mission, *, warm_start: Plan | None = None,
                 progress: Progress | None = None, tol: float = DEFAULT_TOL) -> Plan:
    """Solve Problem 7 for `mission` and certify the result (see `planner.certify`) in
    solve-certify rounds (`solve_certify_rounds`). `warm_start`: a previous plan (degree
    <= order; elevated, P4). The returned plan carries solver stats and certificates;
    check `plan.certified`. A cold start of order > 2 `solver.coarse_order` is
    warm-started from the plan at `coarse_order` (when that plan certifies); its time is
    included in the stats.
    """
    problem = FlatProblem(mission)
    coarse = None
    if warm_start is None and mission.order > 2 * mission.solver.coarse_order:
        coarse = plan_mission(dataclasses.replace(mission, order=mission.solver.coarse_order),
                              progress=progress, tol=tol)
        warm_start = coarse if coarse.certified else None

    def solve(selection, guess, t_guess, warm):
        return problem.solve(selection, guess, t_guess, progress, warm=warm)

    sol, certs, total_cert = solve_certify_rounds(mission, solve, warm_start, tol)
    stats = sol.stats
    if coarse is not None:
        coarse_stats = coarse.solver or {}   # plan_mission always records its solver stats
        stats = dataclasses.replace(
            stats, build_time_s=stats.build_time_s + coarse_stats["build_time_s"],
            solve_time_s=stats.solve_time_s + coarse_stats["solve_time_s"],
            iterations=stats.iterations + coarse_stats["iterations"],
            rounds=stats.rounds + coarse_stats["rounds"])
        total_cert += coarse.certify_time_s
    return Plan(mission=mission, curves=sol.curves, t_final=sol.t_final, certificates=certs,
                solver=stats.to_dict(), certify_time_s=total_cert)
