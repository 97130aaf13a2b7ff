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

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from planner import constraints as cons
from planner.bernstein import Bernstein
from planner.bernstein_ops import approximation_coefficients
from planner.mission import Mission

#: progress(iteration, objective, constraint violation) called at every IPOPT iteration.
Progress = Callable[[int, float, float], None]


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


def straight_line_guess(mission: Mission) -> list[np.ndarray]:
    """Per vehicle (d, N+1) coefficients: A.7 approximation of the straight start-goal line,
    bent to the right of travel (peak ~ nE/(2 pi), at most a quarter of the length)."""
    N, n = mission.order, len(mission.vehicles)
    E = mission.separation.distance if mission.separation.kind != "none" else 0.0
    out = []
    for v in mission.vehicles:
        s, g = np.asarray(v.start), np.asarray(v.goal)
        delta = g - s
        length = float(np.linalg.norm(delta))
        right = np.zeros_like(s)
        if length > 0.0 and np.hypot(delta[0], delta[1]) > 1e-9 * length:
            right[:2] = np.array([delta[1], -delta[0]]) / np.hypot(delta[0], delta[1])
        bend = min(max(E, n * E / (2.0 * math.pi)), 0.25 * length)

        def line(t, s=s, delta=delta, right=right, bend=bend):
            return s + t * delta + bend * math.sin(math.pi * t) * right

        out.append(approximation_coefficients(line, N, 0.0, 1.0))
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
    def _vehicle_cpts(self, k: int, T):
        """Symbolic (d, N+1) scaled control points of vehicle k and its free-variable block."""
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
        free = ca.SX.sym(f"p{k}", m.dim, n_free)
        P = ca.horzcat(*cols_head, free, *cols_tail)
        return P, free, len(cols_head)

    def build(self, pairs: Sequence[tuple[int, int]]):
        """Build the SX NLP for the given vehicle pairs; returns a dict used by `solve`."""
        m, N = self.mission, self.mission.order
        opt = m.solver
        K, r = opt.subdivisions, opt.elevation
        Tv = ca.SX.sym("T") if not self.fixed_T else ca.DM(1.0)
        lim = m.limits
        Ts, L = self.Ts, self.L
        v_max, v_min = lim.v_max * Ts / L, lim.v_min * Ts / L
        a_max = lim.a_max * Ts**2 / L
        D1, D2 = cons.unit_derivative(N, 1), cons.unit_derivative(N, 2) if N >= 2 else None
        Ps, frees, heads, g = [], [], [], []
        energy = 0
        for k in range(len(m.vehicles)):
            Tk = Tv + self.offsets[k] / Ts
            P, free, head = self._vehicle_cpts(k, Tk)
            Ps.append(P)
            frees.append(free)
            heads.append(head)
            d1 = P @ D1
            if math.isfinite(v_max):
                g.append(cons.upper_norm(d1, (v_max * Tk) ** 2, K, r))
            if v_min > 0.0:
                g.append(cons.lower_norm(d1, (v_min * Tk) ** 2, K, r))
            if D2 is not None and (math.isfinite(a_max) or m.cost.energy > 0.0):
                d2 = P @ D2
                if math.isfinite(a_max):
                    g.append(cons.upper_norm(d2, (a_max * Tk**2) ** 2, K, r))
                if m.cost.energy > 0.0:
                    h = cons.squared_norm(d2)
                    energy += ca.sum2(h) / h.shape[1] / Tk**3
            if m.dynamics.model == "unicycle" and math.isfinite(lim.omega_max):
                g.append(cons.turn_rate(P, lim.omega_max * Ts * Tk, K, r))
            for ob in m.obstacles:
                radius = (ob.radius + m.obstacle_clearance) / L
                if radius > 0.0:
                    g.append(cons.obstacle_clearance(P, self._scale_point(ob.center), radius,
                                                     K, r))
        E = m.separation.distance / L
        for a, b in pairs:
            if m.separation.kind == "temporal":
                g.append(cons.temporal_separation(Ps[a], Ps[b], E, K, r))
            elif m.separation.kind == "spatial":
                g.append(cons.spatial_separation(Ps[a], Ps[b], E, K))
        x = ca.vertcat(*(ca.vec(f) for f in frees), *([Tv] if not self.fixed_T else []))
        gg = ca.vertcat(*g) if g else ca.SX(0, 1)
        w_e = m.cost.energy * L**2 / Ts**4
        f = m.cost.time * (Tv if not self.fixed_T else 0) + w_e * energy
        return {"x": x, "g": gg, "f": f, "frees": frees, "heads": heads, "P": Ps,
                "pairs": tuple(pairs)}

    # -- solving -------------------------------------------------------------------------
    def _x0(self, built, guess: Sequence[np.ndarray], T_guess: float) -> np.ndarray:
        parts = []
        for k, cp in enumerate(guess):
            scaled = (np.asarray(cp, dtype=float) - self.c0[:, None]) / self.L
            head, n_free = built["heads"][k], built["frees"][k].shape[1]
            parts.append(scaled[:, head:head + n_free].ravel(order="F"))
        if not self.fixed_T:
            parts.append([T_guess / self.Ts])
        return np.concatenate(parts) if parts else np.zeros(0)

    def solve(self, pairs: Sequence[tuple[int, int]], guess: Sequence[np.ndarray] | None = None,
              t_guess: float | None = None, progress: Progress | None = None) -> FlatSolution:
        """Solve with IPOPT from `guess` (per-vehicle (d, N+1) ENU coefficients, default the
        bent straight line) and `t_guess` (s)."""
        m = self.mission
        t_build = time.perf_counter()
        built = self.build(pairs)
        nx, ng = built["x"].shape[0], built["g"].shape[0]
        lbg, ubg = np.full(ng, 10.0 * m.solver.constr_tol), np.full(ng, np.inf)
        opts = {
            "ipopt.max_iter": m.solver.max_iter,
            "ipopt.tol": m.solver.tol,
            "ipopt.constr_viol_tol": m.solver.constr_tol,
            "ipopt.print_level": 5 if m.solver.verbose else 0,
            "ipopt.sb": "yes",
            "ipopt.mu_strategy": "adaptive",
            "print_time": False,
        }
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
            objective=float(sol["f"]), n_pairs=len(pairs))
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
