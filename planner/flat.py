"""Flat-output Bernstein transcription (thesis chapter 3, Problem 7) solved with CasADi/IPOPT.

Decision variables: the free Bernstein coefficients of every vehicle's flat output (its
position, (d, N+1) per vehicle) and the common final time t_f. Boundary conditions sit on
the end coefficients (P1): P_0 = start, P_N = goal, and with a boundary velocity v,
P_1 = P_0 + v T / N, P_{N-1} = P_N - v T / N (P6). Speed, acceleration, turn-rate,
obstacle and separation constraints are whole-curve constraints on coefficients
(`planner.constraints`); spatial separation uses one separating hyperplane per sub-square
of (t_i, t_j), or (`solver.spatial_method: min_distance`, thesis sec. 3.4) the certified
minimum distance of each sub-square's two curve pieces (`planner.mindistance`), one
constraint per sub-square whatever N. The problem is built in scaled units (length L, time Ts) as a
block-structured SX NLP (`planner.blocknlp`: exact Jacobians and Hessians assembled per
vehicle / pair) and solved by IPOPT (sparse MUMPS). Pairs that cannot matter are pruned;
certification on all pairs adds back those that fail (`solve_certify_rounds`, shared with
the general planner of `planner.general`).

Initial guesses (`planner.guess`): the straight line bent to the right of travel, and
around obstacles the shortest roadmap paths of several homotopy classes; each meets every
boundary condition, so IPOPT starts from it exactly. A cold plan may solve several starts
(`solver.starts`) and keeps the best certified one. Or a warm start from a previous plan.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, TypeVar

import casadi as ca
import numpy as np

from planner import blocknlp, mindistance, polytopes
from planner import constraints as cons
from planner.bernstein import Bernstein
from planner.bernstein_ops import basis_matrix
from planner.certify import DEFAULT_TOL, Certificate, certify_curves
from planner.constraints import sparse_dm
from planner.guess import (
    Start,
    boundary_signature,
    end_accelerations,
    free_columns,
    initial_guess,
    plan_starts,
    time_guess,
    time_lower_bound,
)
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
#: Per-vehicle constant vectors hold 6 d-vectors (start, goal, 2 velocities, 2 accelerations).
_N_CONST = 6
#: A multi-start solves its further starts in forked processes, one per idle core, when its
#: first start's IPOPT solves took at least this long (s, wall; its NLP build is shared,
#: the children inherit it): forking a planner process costs some 10-50 ms, a start of
#: ch. 4 N = 5 about 20 ms of IPOPT, of cluttered_3 0.3-0.6 s.
PARALLEL_MIN_S = 0.15


@dataclass(frozen=True)
class SolverStats:
    """What IPOPT did: return status, iterations, wall times (s), problem size; over a
    multi-start, `starts` solved and the label of the `start` kept (`planner.guess`);
    `n_separation_constraints`: rows of inter-vehicle separation among n_constraints."""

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
    starts: int = 1
    start: str = ""
    n_separation_constraints: int = 0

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
    better with swaps). The IPOPT instance is kept in `built` for later solves of the same
    NLP. `t_build`: perf_counter() when building began. Returns (x, stats)."""
    sv = mission.solver
    nx, ng = built["x"].shape[0], built["g"].shape[0]
    lbg, ubg = np.full(ng, 10.0 * sv.constr_tol), np.full(ng, np.inf)
    solvers = built.setdefault("solvers", {})  # reused by later starts and rounds
    if (warm, progress) not in solvers:
        opts = {
            "ipopt.max_iter": sv.max_iter, "ipopt.tol": sv.tol,
            "ipopt.constr_viol_tol": sv.constr_tol,
            "ipopt.print_level": 5 if sv.verbose else 0, "ipopt.sb": "yes",
            "print_time": False, "jac_g": built["jac_g"], "hess_lag": built["hess_lag"],
        }
        if built["keep"]:  # Callback blocks have no CasADi derivatives: only ours are used
            opts.update({"no_nlp_grad": True, "calc_lam_x": False, "calc_lam_p": False,
                         "calc_f": False, "calc_g": False})
        if warm:
            opts["ipopt.mu_init"] = WARM_MU_INIT
        else:
            opts["ipopt.mu_strategy"] = "adaptive"
        callback = None
        if progress is not None:
            callback = IterationCallback(nx, ng, lbg, ubg, progress)
            opts["iteration_callback"] = callback
        solvers[(warm, progress)] = (ca.nlpsol(
            name, "ipopt", {"x": built["x"], "f": built["f"], "g": built["g"]}, opts),
            callback)  # the callback must outlive the solver
    solver = solvers[(warm, progress)][0]
    build_time = time.perf_counter() - t_build
    t0 = time.perf_counter()
    sol = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    solve_time = time.perf_counter() - t0
    st = solver.stats()
    stats = SolverStats(
        status=str(st.get("return_status", "unknown")), success=bool(st.get("success")),
        iterations=int(st.get("iter_count", -1)), solve_time_s=solve_time,
        build_time_s=build_time, n_variables=nx, n_constraints=ng,
        objective=float(sol["f"]), n_pairs=n_pairs,
        n_separation_constraints=int(built.get("n_separation", 0)))
    return np.asarray(sol["x"]).ravel(), stats


def min_distance(mission: Mission) -> bool:
    """True when spatial separation is one minimum-distance constraint per sub-square
    (`solver.spatial_method`, `planner.mindistance`) instead of a separating hyperplane."""
    return (mission.separation.kind == "spatial"
            and mission.solver.spatial_method == "min_distance")


def cached_build(cache: dict, selection: Selection, build: Callable[[Selection], dict]) -> dict:
    """`build(selection)`, kept in `cache` for the starts and rounds that solve the same
    separation items again (with their IPOPT instances, `solve_nlp`)."""
    key = tuple(sorted(selection.items()))
    if key not in cache:
        cache[key] = build(selection)
    return cache[key]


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
        self._built: dict = {}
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
        return free_columns(self.mission.order, sig)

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

    def min_distance_block(self, sa, sb, items: int) -> mindistance.PairBlock:
        """Spatial separation of one sub-square (t_a in piece p, t_b in piece q of
        `spatial_pieces`) by the minimum distance of the two curve pieces (P3; thesis
        sec. 3.4, `planner.mindistance`), batched over `items` sub-squares: u = [z_a; z_b;
        T], c = [constants_a; constants_b; S_p; S_q] per sub-square."""
        m, N, d = self.mission, self.mission.order, self.mission.dim
        na, nb = (int(np.prod(self.free_shape(x))) for x in (sa, sb))
        nv = _N_CONST * d + 1
        u, c = ca.SX.sym("u", na + nb + 1), ca.SX.sym("c", 2 * nv + 2 * (N + 1) ** 2)
        Pa, _ = self.control_points(sa, u[:na], u[-1], c[:nv])
        Pb, _ = self.control_points(sb, u[na:na + nb], u[-1], c[nv:2 * nv])
        Sp = ca.reshape(c[2 * nv:2 * nv + (N + 1) ** 2], N + 1, N + 1)
        Sq = ca.reshape(c[2 * nv + (N + 1) ** 2:], N + 1, N + 1)
        points = ca.Function("pair_points", [u, c],
                             [ca.vertcat(ca.vec(Pa @ Sp), ca.vec(Pb @ Sq))])
        return mindistance.PairBlock(points, (d, N + 1),
                                     m.separation.planned_distance / self.L, items)

    def build(self, selection: Selection):
        """Block-structured NLP (`planner.blocknlp`) for the separation items in `selection`.

        x = [z_0 ... z_{n-1} (free control points), h (one (n, c) per spatial sub-square),
        o (one (n, c) per `planner.polytopes` item), T (t_f / Ts)]; T is fixed at 1 for fixed
        timing. Spatial separation by `min_distance`: one minimum-distance constraint per
        selected sub-square, no h."""
        m, N, d = self.mission, self.mission.order, self.mission.dim
        n = len(m.vehicles)
        sigs = [self.signature(k) for k in range(n)]
        sizes = [int(np.prod(self.free_shape(sg))) for sg in sigs]
        z_off = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        consts = [self.constants(k) for k in range(n)]
        pairs = sorted(selection)
        items = [(a, b, p, q) for a, b in pairs for p, q in selection[(a, b)]]
        planes = [] if min_distance(m) else items
        h_off = int(z_off[-1])
        o_off = h_off + len(planes) * (d + 1)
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
        S = cons.piece_matrices(N, m.solver.spatial_grid)
        for i, (a, b, p, q) in enumerate(items):
            sub = np.concatenate([consts[a], consts[b], S[p].ravel(order="F"),
                                  S[q].ravel(order="F")])
            if planes:
                hidx = h_off + i * (d + 1) + np.arange(d + 1)
                groups.setdefault(("h", sigs[a], sigs[b]), []).append(
                    (np.concatenate([zidx(a), zidx(b), hidx, [t_idx]]), sub))
            else:
                groups.setdefault(("d", sigs[a], sigs[b]), []).append(
                    (np.concatenate([zidx(a), zidx(b), [t_idx]]), sub))
        blocks = polytopes.blocks(self, sigs, [zidx(k) for k in range(n)], consts, o_off, t_idx)
        n_sep = 0
        for key, rows in groups.items():
            index = np.stack([r[0] for r in rows]).astype(int)
            values = np.stack([r[1] for r in rows])
            if key[0] == "d":
                pb = self.min_distance_block(key[1], key[2], len(rows))
                blk = blocknlp.Block(pb.fn, index, values, (pb.jac, pb.hess), pb)
            else:
                fn = (self.vehicle_block_fn(key[1]) if key[0] == "v"
                      else self.pair_block_fn(key[1], key[2], key[0] == "h",
                                              staggered=key[0] == "t" and key[3]))
                blk = blocknlp.Block(fn, index, values)
            blocks.append(blk)
            if key[0] != "v":
                n_sep += len(rows) * blk.fn.size1_out(0)
        cost = np.zeros(nx)
        cost[t_idx] = m.cost.time if not self.fixed_T else 0.0
        nlp = blocknlp.build(nx, blocks, cost)
        nlp.update(sigs=sigs, z_off=z_off, consts=consts, items=planes, o_off=o_off,
                   t_idx=t_idx, n_separation=n_sep)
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
        K, N = self.mission.solver.spatial_grid, self.mission.order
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
        built = cached_build(self._built, selection, self.build)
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
    K = mission.solver.spatial_grid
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
    K = mission.solver.spatial_grid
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


#: A round's solution: Problem 7's or Problem 9's (both have .curves, .t_final, .stats).
RoundSolution = TypeVar("RoundSolution", "FlatSolution", "GeneralSolution")
#: solve(selection, guess, t_guess, warm) -> a round's solution.
RoundSolve = Callable[[Selection, Sequence[np.ndarray], float, bool], RoundSolution]


#: One start's solve-certify result: (solution, certificates, build s, solve s,
#: certify s, iterations, rounds).
RoundsResult = tuple[RoundSolution, tuple[Certificate, ...], float, float, float, int, int]


def _rounds(mission: Mission, solve: RoundSolve[RoundSolution], start: Start, warm: bool,
            tol: float, incumbent: float = math.inf) -> RoundsResult[RoundSolution]:
    """Solve-certify rounds from one start; returns (solution, certificates, build s,
    solve s, certify s, iterations, rounds). `incumbent`: objective of the best certified
    plan of earlier starts; a round that fails certification with an objective no lower
    ends this start (the next round only adds constraints to it: it cannot get lower)."""
    guess, t_guess = list(start.curves), start.t_guess
    selection = select_pairs(mission, guess, t_guess)
    build = solve_time = cert = 0.0
    iterations = rounds = 0
    while True:
        rounds += 1
        sol = solve(selection, guess, t_guess, warm and rounds == 1)
        build += sol.stats.build_time_s
        solve_time += sol.stats.solve_time_s
        iterations += sol.stats.iterations
        t0 = time.perf_counter()
        certs = certify_curves(mission, sol.curves, tol=tol)
        cert += time.perf_counter() - t0
        failed = [c for c in certs if not c.ok and c.kind in ("temporal", "spatial")]
        if not failed or rounds >= mission.solver.max_rounds \
                or sol.stats.objective >= incumbent:
            break
        grown = merge_selections(selection, failed_blocks(mission, sol.curves, failed))
        if grown == selection:
            break
        selection, guess, t_guess = grown, [c.cpts for c in sol.curves], sol.t_final
    return sol, certs, build, solve_time, cert, iterations, rounds


def _rank(sol: FlatSolution | GeneralSolution, certs: Sequence[Certificate]
          ) -> tuple[bool, float]:
    """Sort key of a start's result: certified plans first, by objective; then the
    others by their worst certificate violation."""
    worst = max((-c.margin for c in certs if not c.ok), default=0.0)
    return (worst > 0.0, worst if worst > 0.0 else sol.stats.objective)


def _certified_objective(result: RoundsResult) -> float:
    """A start's objective when its plan certified, else inf."""
    worst, key = _rank(*result[:2])
    return math.inf if worst else key


def spare_cores() -> int:
    """Cores this process may use (`os.sched_getaffinity`) that the system's 1-minute
    load average (which counts this process) leaves idle, rounded: a forked start on a
    busy machine only competes with this one."""
    import os

    return max(0, int(len(os.sched_getaffinity(0)) - os.getloadavg()[0] + 0.5))


def _forked(mission: Mission, solve: RoundSolve[RoundSolution], starts: Sequence[Start],
            warm: bool, tol: float, incumbent: float,
            workers: int) -> list[RoundsResult[RoundSolution]]:
    """`_rounds` of `starts` split between this process and `workers` - 1 forked
    children: start i runs in worker i mod workers. The children inherit the NLPs built
    so far (`cached_build`) and return their results through a pipe. Returns the results
    in the order of `starts`."""
    import multiprocessing  # only where a start costs PARALLEL_MIN_S (import latency)

    workers = min(len(starts), workers)
    ctx = multiprocessing.get_context("fork")
    children = []
    for w in range(1, workers):
        receive, send = ctx.Pipe(duplex=False)

        def work(w=w, send=send):
            send.send([_rounds(mission, solve, s, warm, tol, incumbent)
                       for s in starts[w::workers]])
            send.close()

        child = ctx.Process(target=work, daemon=True)
        child.start()
        send.close()
        children.append((w, child, receive))
    out: list = [None] * len(starts)
    mine = [_rounds(mission, solve, s, warm, tol, incumbent) for s in starts[::workers]]
    out[::workers] = mine
    for w, child, receive in children:
        try:
            out[w::workers] = receive.recv()
        except EOFError:  # the child died: solve its starts here
            out[w::workers] = [_rounds(mission, solve, s, warm, tol, incumbent)
                               for s in starts[w::workers]]
        receive.close()
        child.join()
    return out


def solve_certify_rounds(
    mission: Mission, solve: RoundSolve[RoundSolution], warm_start: Plan | None,
    tol: float = DEFAULT_TOL, parallel: bool = False,
) -> tuple[RoundSolution, tuple[Certificate, ...], float]:
    """Coarse-to-fine solve-certify rounds, shared by Problems 7 and 9, from each start of
    `guess.plan_starts` (a warm start, or `solver.starts` cold ones): separation items
    start with those that can matter near the start (`select_pairs`); after each solve
    the curves are certified on ALL pairs and the failed separation items
    (`failed_blocks`) are added, then the problem is re-solved from the last solution,
    for at most `solver.max_rounds` rounds. The first round is warm (small barrier) only
    from `warm_start`: later rounds start outside the added constraints, where the
    adaptive barrier does far better. Of several starts the best certified result is kept
    (lowest objective); a start's rounds end once its objective cannot beat the best
    certified one of the starts before it (`_rounds`). `parallel`: when the first start's
    IPOPT solves took `PARALLEL_MIN_S` or more, the others are solved here and in forked
    processes, one per idle core (`spare_cores`, `_forked`; `solve` must then report no
    progress; not from a process running other threads). Returns
    (solution with build / solve times, iterations and rounds summed over all starts in
    its stats, certificates, certification time s)."""
    starts = plan_starts(mission, warm_start)
    warm = warm_start is not None
    results = [_rounds(mission, solve, starts[0], warm, tol)]
    incumbent = _certified_objective(results[0])
    rest = starts[1:]
    spare = 0
    if parallel and len(rest) > 1 and results[0][3] >= PARALLEL_MIN_S \
            and threading.active_count() == 1:  # forking a threaded process can deadlock
        spare = spare_cores()
    if spare:
        results += _forked(mission, solve, rest, warm, tol, incumbent, 1 + spare)
    else:
        for s in rest:
            results.append(_rounds(mission, solve, s, warm, tol, incumbent))
            incumbent = min(incumbent, _certified_objective(results[-1]))
    best = min(range(len(results)), key=lambda i: _rank(*results[i][:2]))
    sol, certs = results[best][:2]
    build = sum(r[2] for r in results)
    solve_time = sum(r[3] for r in results)
    cert = sum(r[4] for r in results)
    iterations = sum(r[5] for r in results)
    rounds = sum(r[6] for r in results)
    stats = dataclasses.replace(sol.stats, build_time_s=build, solve_time_s=solve_time,
                                iterations=iterations, rounds=rounds, starts=len(starts),
                                start=starts[best].label)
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

    sol, certs, total_cert = solve_certify_rounds(mission, solve, warm_start, tol,
                                                  parallel=progress is None)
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
