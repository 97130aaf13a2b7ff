"""Flat-output Bernstein transcription (thesis chapter 3, Problem 7) solved with CasADi/IPOPT.

Decision variables: the free Bernstein coefficients of every vehicle's flat output (its
position, (d, N+1) per vehicle) and the common final time t_f. Boundary conditions sit on
the end coefficients (P1): P_0 = start, P_N = goal, and with a boundary velocity v,
P_1 = P_0 + v T / N, P_{N-1} = P_N - v T / N (P6). Speed, acceleration, turn-rate,
obstacle and separation constraints are whole-curve constraints on coefficients
(`planner.constraints`). The problem is built in scaled units (length L, time Ts) as one SX
NLP with exact derivatives and solved by IPOPT (sparse MUMPS).

Initial guess: the A.7 approximation of the straight line, bent slightly to the right of
travel so that symmetric crossings (swaps) do not start in a saddle; or a warm start.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from planner import constraints as cons
from planner.bernstein import Bernstein
from planner.bernstein_ops import approximation_coefficients, basis_matrix
from planner.certify import DEFAULT_TOL, certify_curves
from planner.constraints import sparse_dm
from planner.mission import Mission
from planner.plan import Plan

#: progress(iteration, objective, constraint violation) called at every IPOPT iteration.
Progress = Callable[[int, float, float], None]
#: Separation constraints to impose: vehicle index pair (a < b) -> spatial sub-squares
#: (p, q) of the `spatial_pieces` x `spatial_pieces` grid (empty for temporal separation).
#: Above this (constraints x variables) the NLP stays an MX graph instead of being expanded
#: to SX: slower derivative evaluation, but building cost independent of expression size.
EXPAND_LIMIT = 2_000_000
#: IPOPT's initial barrier parameter when warm-starting from a previous solution.
WARM_MU_INIT = 1e-5
Selection = dict[tuple[int, int], tuple[tuple[int, int], ...]]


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


class _IterationCallback(ca.Callback):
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


def _time_guess(mission: Mission) -> float:
    if mission.timing.kind == "fixed":
        return float(mission.timing.t_final)
    if mission.solver.t_guess is not None:
        return mission.solver.t_guess
    lb = time_lower_bound(mission)
    if lb <= 0.0:
        raise ValueError(
            "mission: limits: a free final time needs a finite v_max (or a_max) to be bounded")
    return 1.3 * lb


def straight_line_guess(mission: Mission, bend: bool = True) -> list[np.ndarray]:
    """Per vehicle (d, N+1) coefficients: A.7 approximation of the cubic Hermite motion
    along the straight start-goal line that matches the boundary velocities (over the
    t_f guess; a missing velocity means constant speed), bent to the right of travel by
    about n E / pi (a roundabout of n vehicles E apart, with room), at most a quarter of
    the length, so symmetric crossings do not start in a saddle."""
    N, n = mission.order, len(mission.vehicles)
    E = mission.separation.distance if mission.separation.kind != "none" else 0.0
    T = _time_guess(mission)
    out = []
    for k, v in enumerate(mission.vehicles):
        s, g = np.asarray(v.start), np.asarray(v.goal)
        delta = g - s
        length = float(np.linalg.norm(delta))
        Tk = T + mission.arrival_offsets()[k]
        m0 = delta if v.start_velocity is None else np.asarray(v.start_velocity) * Tk
        m1 = delta if v.goal_velocity is None else np.asarray(v.goal_velocity) * Tk
        right = np.zeros_like(s)
        if length > 0.0 and np.hypot(delta[0], delta[1]) > 1e-9 * length:
            right[:2] = np.array([delta[1], -delta[0]]) / np.hypot(delta[0], delta[1])
        amp = min(max(E, n * E / math.pi), 0.25 * length) if bend else 0.0

        def motion(t, s=s, g=g, m0=m0, m1=m1, right=right, amp=amp):
            h = ((2 * t - 3) * t * t + 1, ((t - 2) * t + 1) * t, (3 - 2 * t) * t * t,
                 (t - 1) * t * t)
            return h[0] * s + h[1] * m0 + h[2] * g + h[3] * m1 + amp * math.sin(math.pi * t) * right

        out.append(approximation_coefficients(motion, N, 0.0, 1.0))
    return out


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
        lengths = [np.linalg.norm(np.subtract(v.goal, v.start)) for v in mission.vehicles]
        self.L = float(max(max(lengths), mission.separation.distance, 1e-3))
        self.Ts = _time_guess(mission)
        self.fixed_T = mission.timing.kind == "fixed"
        self.offsets = mission.arrival_offsets()
        if (mission.separation.kind == "temporal" and mission.timing.kind == "schedule"
                and np.ptp(self.offsets) > 0.0):
            raise ValueError("mission: timing.offsets: temporal separation with distinct "
                             "arrival offsets is not supported; use spatial separation")
        self._check_boundaries()

    # -- scaled data -------------------------------------------------------------------
    def _scale_point(self, p) -> np.ndarray:
        return (np.asarray(p, dtype=float) - self.c0) / self.L

    def _check_boundaries(self) -> None:
        m = self.mission
        E = m.separation.distance
        for k, v in enumerate(m.vehicles):
            for key in ("start", "goal"):
                p = np.asarray(getattr(v, key))
                for j, ob in enumerate(m.obstacles):
                    gap = np.linalg.norm(p - ob.center) - ob.radius - m.obstacle_clearance
                    if gap < 0.0:
                        raise ValueError(f"mission: vehicles[{k}].{key}: inside obstacles[{j}] "
                                         f"(clearance short by {-gap:.3g} m)")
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
    def _vehicle_cpts(self, k: int, T, sym):
        """Symbolic (d, N+1) scaled control points of vehicle k, its free-variable block
        (a `sym` SX/MX matrix) and the number of fixed leading columns."""
        m, N = self.mission, self.mission.order
        v = m.vehicles[k]
        s, g = self._scale_point(v.start), self._scale_point(v.goal)
        vel_scale = self.Ts / self.L
        cols_head = [ca.DM(s)]
        cols_tail = [ca.DM(g)]
        if v.start_velocity is not None:
            cols_head.append(ca.DM(s) + ca.DM(np.asarray(v.start_velocity) * vel_scale) * T / N)
        if v.goal_velocity is not None:
            cols_tail.insert(0, ca.DM(g) - ca.DM(np.asarray(v.goal_velocity) * vel_scale) * T / N)
        n_free = N + 1 - len(cols_head) - len(cols_tail)
        if n_free < 0:
            raise ValueError(f"mission: order: {N} too low for the boundary conditions of "
                             f"vehicles[{k}]")
        if m.dynamics.fixed_altitude:  # z row constant: only x, y are free
            free = sym.sym(f"p{k}", 2, n_free)
            z = ca.DM.ones(1, n_free) * s[2]
            P = ca.horzcat(*cols_head, ca.vertcat(free, z), *cols_tail)
        else:
            free = sym.sym(f"p{k}", m.dim, n_free)
            P = ca.horzcat(*cols_head, free, *cols_tail)
        return P, free, len(cols_head)

    def _vehicle_core(self) -> tuple[ca.Function, list[str]]:
        """SX Function P (d, N+1) -> the per-vehicle constraint cores (`planner.constraints`)
        that this mission needs, and their names."""
        m, N = self.mission, self.mission.order
        lim = m.limits
        P = ca.SX.sym("P", m.dim, N + 1)
        outs = {"speed": cons.speed_core(P)}
        if N >= 2:
            outs["accel"] = cons.accel_core(P)
        if m.dynamics.model == "unicycle" and math.isfinite(lim.omega_max):
            outs["turn_s"], outs["turn_c"] = cons.turn_core(P)
        obstacles = [cons.obstacle_core(P, self._scale_point(ob.center),
                                        (ob.radius + m.obstacle_clearance) / self.L)
                     for ob in m.obstacles if ob.radius + m.obstacle_clearance > 0.0]
        if obstacles:
            outs["obstacles"] = ca.horzcat(*obstacles)
        return ca.Function("vehicle_core", [P], list(outs.values())), list(outs)

    def build(self, selection: Selection):
        """Build the NLP with separation constraints for the pairs (and, for spatial
        separation, the (t_i, t_j) sub-squares) in `selection`. The graph is MX: SX cores
        mapped over vehicles and pairs, then constant sparse refinement matrices, so the
        building cost grows with the number of vehicles/pairs, not of expressions."""
        m, N, opt = self.mission, self.mission.order, self.mission.solver
        K, r = opt.subdivisions, opt.elevation
        lim, Ts, L = m.limits, self.Ts, self.L
        n = len(m.vehicles)
        Tv = ca.MX.sym("T") if not self.fixed_T else ca.DM(1.0)
        T_list = [Tv + self.offsets[k] / Ts for k in range(n)]
        T_row = ca.horzcat(*T_list)  # (1, n) scaled durations
        Ps, frees, heads = [], [], []
        for k in range(n):
            P, free, head = self._vehicle_cpts(k, T_list[k], ca.MX)
            Ps.append(P)
            frees.append(free)
            heads.append(head)
        F, names = self._vehicle_core()
        res = F.map(n)(ca.horzcat(*Ps))
        res = dict(zip(names, [res] if len(names) == 1 else res, strict=True))

        def per_vehicle(h, length):  # mapped (1, length n) -> (length, n)
            return ca.reshape(h, length, n)

        def refined(h, length, interior=False):
            R = sparse_dm(cons.refine_matrix(length - 1, K, r, interior))
            return R.T @ per_vehicle(h, length)

        def bound(row, rows):
            return ca.DM.ones(rows, 1) @ row

        g, energy, regular = [], 0, 0
        v_max, v_min = lim.v_max * Ts / L, lim.v_min * Ts / L
        a_max = lim.a_max * Ts**2 / L
        V = refined(res["speed"], 2 * N - 1)
        if math.isfinite(v_max):
            g.append(ca.vec(bound((v_max * T_row) ** 2, V.shape[0]) - V))
        if v_min > 0.0:
            g.append(ca.vec(V - bound((v_min * T_row) ** 2, V.shape[0])))
        if "accel" in res:
            if math.isfinite(a_max):
                A = refined(res["accel"], 2 * N - 3)
                g.append(ca.vec(bound((a_max * T_row**2) ** 2, A.shape[0]) - A))
            # int_0^1 ||y''(tau)||^2 dtau (P7) per vehicle
            smooth = ca.sum1(per_vehicle(res["accel"], 2 * N - 3)) / (2 * N - 3)
            energy = ca.sum2(smooth / T_row**3)  # sum_i int ||a_i||^2 dt, scaled
            regular = ca.sum2(smooth) / n
        if "turn_s" in res:
            S, C = refined(res["turn_s"], 2 * N - 1), refined(res["turn_c"], 2 * N - 1)
            wT = bound(lim.omega_max * Ts * T_row, S.shape[0])
            g += [ca.vec(wT * S - C), ca.vec(wT * S + C)]
        if "obstacles" in res:
            R = sparse_dm(cons.refine_matrix(2 * N, K, r, True))
            g.append(ca.vec(R.T @ ca.reshape(res["obstacles"], 2 * N + 1, -1)))
        pairs = sorted(selection)
        E = m.separation.distance / L
        a_, b_ = ca.SX.sym("Pa", m.dim, N + 1), ca.SX.sym("Pb", m.dim, N + 1)
        if m.separation.kind == "temporal" and pairs:
            F = ca.Function("temporal_core", [a_, b_], [cons.temporal_core(a_, b_, E)])
            out = F.map(len(pairs))(ca.horzcat(*(Ps[a] for a, _ in pairs)),
                                    ca.horzcat(*(Ps[b] for _, b in pairs)))
            R = sparse_dm(cons.refine_matrix(2 * N, K, r, True))
            g.append(ca.vec(R.T @ ca.reshape(out, 2 * N + 1, len(pairs))))
        # spatial: one separating hyperplane (n, c) per selected sub-square (a, b, p, q)
        items = [(a, b, p, q) for a, b in pairs for p, q in selection[(a, b)]]
        H = ca.MX.sym("h", m.dim + 1, len(items))
        if items:
            S = [ca.DM(Sk) for Sk in cons.piece_matrices(N, opt.spatial_pieces)]
            h_ = ca.SX.sym("h", m.dim + 1)
            F = ca.Function("hyperplane", [a_, b_, h_],
                            [cons.hyperplane_core(a_, b_, h_[:m.dim], h_[m.dim], E)])
            out = F.map(len(items))(ca.horzcat(*(Ps[a] @ S[p] for a, _, p, _ in items)),
                                    ca.horzcat(*(Ps[b] @ S[q] for _, b, _, q in items)), H)
            g.append(ca.vec(out))
        x = ca.vertcat(*(ca.vec(f) for f in frees), ca.vec(H),
                       *([Tv] if not self.fixed_T else []))
        w_e = m.cost.energy * L**2 / Ts**4
        f = (m.cost.time * (Tv if not self.fixed_T else 0) + w_e * energy
             + opt.regularization * regular)
        return {"x": x, "g": ca.vertcat(*g), "f": f, "frees": frees, "heads": heads, "P": Ps,
                "items": items}

    # -- solving -------------------------------------------------------------------------
    def _x0(self, built, guess: Sequence[np.ndarray], T_guess: float) -> np.ndarray:
        parts = []
        for k, cp in enumerate(guess):
            scaled = (np.asarray(cp, dtype=float) - self.c0[:, None]) / self.L
            free = built["frees"][k]
            head, rows, n_free = built["heads"][k], free.shape[0], free.shape[1]
            parts.append(scaled[:rows, head:head + n_free].ravel(order="F"))
        if built["items"]:
            parts.append(self._hyperplane_guess(built["items"], guess))
        if not self.fixed_T:
            parts.append([T_guess / self.Ts])
        return np.concatenate(parts) if parts else np.zeros(0)

    def _hyperplane_guess(self, items, guess: Sequence[np.ndarray]) -> np.ndarray:
        """Initial (n, c) of each separating hyperplane: the unit vector between the
        centroids of the two pieces' control points and their midpoint's offset."""
        K, N = self.mission.solver.spatial_pieces, self.mission.order
        S = cons.piece_matrices(N, K)
        scaled = [(np.asarray(c, dtype=float) - self.c0[:, None]) / self.L for c in guess]
        out = np.zeros((len(items), self.mission.dim + 1))
        for i, (a, b, p, q) in enumerate(items):
            ca_, cb_ = (scaled[a] @ S[p]).mean(axis=1), (scaled[b] @ S[q]).mean(axis=1)
            delta = ca_ - cb_
            norm = np.linalg.norm(delta)
            nvec = delta / norm if norm > 0.0 else np.eye(self.mission.dim)[0]
            out[i, :-1] = nvec
            out[i, -1] = nvec @ (ca_ + cb_) / 2.0
        return out.ravel()

    def solve(self, selection: Selection, guess: Sequence[np.ndarray] | None = None,
              t_guess: float | None = None, progress: Progress | None = None,
              warm: bool = False) -> FlatSolution:
        """Solve with IPOPT from `guess` (per-vehicle (d, N+1) ENU coefficients, default the
        bent straight line) and `t_guess` (s); `warm`: the guess is a previous solution."""
        m = self.mission
        t_build = time.perf_counter()
        built = self.build(selection)
        nx, ng = built["x"].shape[0], built["g"].shape[0]
        lbg, ubg = np.full(ng, 10.0 * m.solver.constr_tol), np.full(ng, np.inf)
        opts = {
            "ipopt.max_iter": m.solver.max_iter,
            "ipopt.tol": m.solver.tol,
            "ipopt.constr_viol_tol": m.solver.constr_tol,
            "ipopt.print_level": 5 if m.solver.verbose else 0,
            "ipopt.sb": "yes",
            "print_time": False,
            # SX-expand the mapped graph (fast exact Hessians) unless it is very large
            "expand": ng * nx < EXPAND_LIMIT,
        }
        if warm:  # start near the optimum: a small barrier keeps IPOPT there
            opts["ipopt.mu_init"] = WARM_MU_INIT
        callback = None
        if progress is not None:
            callback = _IterationCallback(nx, ng, lbg, ubg, progress)
            opts["iteration_callback"] = callback
        nlp = {"x": built["x"], "f": built["f"], "g": built["g"]}
        solver = ca.nlpsol("coopmav_flat", "ipopt", nlp, opts)
        lbx, ubx = np.full(nx, -np.inf), np.full(nx, np.inf)
        if not self.fixed_T:
            lbx[-1] = 1e-3 * time_lower_bound(m) / self.Ts if time_lower_bound(m) > 0 else 1e-6
        guess = straight_line_guess(m) if guess is None else guess
        x0 = self._x0(built, guess, self.Ts if t_guess is None else t_guess)
        build_time = time.perf_counter() - t_build
        t0 = time.perf_counter()
        sol = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        solve_time = time.perf_counter() - t0
        st = solver.stats()
        xs = np.asarray(sol["x"]).ravel()
        T = self.Ts * (xs[-1] if not self.fixed_T else 1.0)
        curves = self._curves(built, xs)
        stats = SolverStats(
            status=str(st.get("return_status", "unknown")), success=bool(st.get("success")),
            iterations=int(st.get("iter_count", -1)), solve_time_s=solve_time,
            build_time_s=build_time, n_variables=nx, n_constraints=ng,
            objective=float(sol["f"]), n_pairs=len(selection))
        del callback
        return FlatSolution(curves=curves, t_final=float(T), stats=stats)

    def _curves(self, built, xs: np.ndarray) -> tuple[Bernstein, ...]:
        values = ca.Function("coopmav_cpts", [built["x"]], built["P"])(xs)
        values = [values] if isinstance(values, ca.DM) else values
        T_val = xs[-1] if not self.fixed_T else 1.0
        curves = []
        for k, P in enumerate(values):
            cp = np.asarray(P) * self.L + self.c0[:, None]
            tf = (T_val + self.offsets[k] / self.Ts) * self.Ts
            curves.append(Bernstein(cp, 0.0, float(tf)))
        return tuple(curves)


def select_pairs(mission: Mission, curves: Sequence[np.ndarray]) -> Selection:
    """The separation constraints that can matter near `curves` (per-vehicle (d, N+1) ENU
    coefficients on a common interval): a pair (and a spatial sub-square) is kept when
    its distance on these curves is below E (1 + prune_margin). Pruned constraints are
    re-checked by certification after the solve (`plan_mission`)."""
    kind, E = mission.separation.kind, mission.separation.distance
    n = len(curves)
    if kind == "none" or n < 2:
        return {}
    reach = E * (1.0 + mission.solver.prune_margin)
    C = np.stack([np.asarray(c, dtype=float) for c in curves])  # (n, d, N+1)
    N = C.shape[2] - 1
    a_idx, b_idx = np.triu_indices(n, 1)
    if kind == "temporal":
        tau = np.linspace(0.0, 1.0, 8 * N + 1)
        Y = C @ basis_matrix(N, tau).T  # (n, d, S)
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


def _merge(a: Selection, b: Selection) -> Selection:
    return {k: tuple(sorted(set(a.get(k, ())) | set(b.get(k, ())))) for k in a.keys() | b.keys()}


def _failed_blocks(mission: Mission, curves: Sequence[Bernstein], failures) -> Selection:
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


def _warm_guess(mission: Mission, warm: Sequence[Bernstein]) -> list[np.ndarray]:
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


def plan_mission(mission: Mission, *, warm_start: Plan | None = None,
                 progress: Progress | None = None, tol: float = DEFAULT_TOL) -> Plan:
    """Solve Problem 7 for `mission` and certify the result (see `planner.certify`).

    Separation constraints start with the pairs that can matter near the initial guess
    (`select_pairs`); after each solve the plan is certified on all pairs and pruned pairs
    found violated are added, then the problem is re-solved warm-started, for at most
    `solver.max_rounds` rounds. `warm_start`: a previous plan (degree <= order; elevated,
    P4). The returned plan carries solver stats and certificates; check `plan.certified`.
    """
    problem = FlatProblem(mission)
    if warm_start is not None:
        guess = _warm_guess(mission, warm_start.curves)
        t_guess = warm_start.t_final if mission.timing.kind != "fixed" else None
    else:
        guess, t_guess = straight_line_guess(mission), None
    selection = select_pairs(mission, guess)
    if warm_start is None and mission.separation.kind == "temporal":
        selection = _merge(selection, select_pairs(mission, straight_line_guess(mission, False)))
    total_build = total_solve = total_cert = 0.0
    iterations = rounds = 0
    while rounds < mission.solver.max_rounds:
        rounds += 1
        sol = problem.solve(selection, guess, t_guess, progress,
                            warm=warm_start is not None or rounds > 1)
        total_build += sol.stats.build_time_s
        total_solve += sol.stats.solve_time_s
        iterations += sol.stats.iterations
        t0 = time.perf_counter()
        certs = certify_curves(mission, sol.curves, tol=tol)
        total_cert += time.perf_counter() - t0
        failed = [c for c in certs if not c.ok and c.kind in ("temporal", "spatial")]
        if not failed:
            break
        grown = _merge(_merge(selection, select_pairs(mission, [c.cpts for c in sol.curves])),
                       _failed_blocks(mission, sol.curves, failed))
        if grown == selection:
            break
        selection, guess, t_guess = grown, [c.cpts for c in sol.curves], sol.t_final
    stats = dataclasses.replace(sol.stats, build_time_s=total_build, solve_time_s=total_solve,
                                iterations=iterations, rounds=rounds)
    return Plan(mission=mission, curves=sol.curves, t_final=sol.t_final, certificates=certs,
                solver=stats.to_dict(), certify_time_s=total_cert)
