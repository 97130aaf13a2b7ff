"""General Bernstein transcription (thesis chapter 4, Problem 9) solved with CasADi/IPOPT.

Unlike Problem 7 (`planner.flat`), states AND inputs are Bernstein polynomials of order N,
x_N(t) = sum_k xbar_k B_{k,N}(t), u_N(t) = sum_k ubar_k B_{k,N}(t); the decision variables
are their coefficients and t_f. The dynamics x' = f(x, u) are imposed only at the N+1
equidistant nodes t_j = j t_f / N (A.7 nodes) as the relaxed equality of Problem 9,

    || x_N'(t_j) - f(x_N(t_j), u_N(t_j)) || <= N^(-delta_P),   j = 0..N,

in SI units of x' (m/s for positions, rad/s for heading, m/s^2 for velocity). Models:

* ``integrator`` order 1: x = p (d), u = v (d), f = u;
* ``integrator`` order 2: x = (p, v) (2d), u = a (d), f = (v, a);
* ``unicycle`` (eq. 4.13): x = (x, y, psi), u = (V, omega),
  f = (V cos psi, V sin psi, omega); 15 <= V <= 32, |omega| <= 0.3 are bounds on the input
  coefficients, hence for all t (convex hull, P2).

Boundary conditions sit on end coefficients (P1): positions (start/goal); a boundary
velocity pins the input (single integrator), the velocity state (double integrator) or the
heading psi and speed V (unicycle). The position part of x_N gets exactly the flat
planner's whole-curve constraints (its per-vehicle and pair blocks are reused:
speed / acceleration / turn rate / obstacles / temporal separation by coefficient products,
P5, P6, refined by P3/P4; spatial separation by separating hyperplanes per sub-square, or
by the minimum distance of each sub-square's pieces, `planner.mindistance`)
so that the position polynomials certify with `planner.certify.certify_curves` like flat
plans. Separation items are pruned and re-added by solve-certify rounds as in
`planner.flat.plan_mission`. Input norm bounds of the integrators are
whole-curve constraints on the (refined) coefficients of ||u_N||^2.

"Dynamics at nodes only" has a price: between nodes x_N' differs from f(x_N, u_N). The max
of that residual on a dense grid is reported in the solver stats
(`dynamics_residual_max`, next to `dynamics_residual_nodes` and the bound). The position
polynomials may also use the slack N^(-delta_P): with pinned boundary velocities a general
plan can end slightly earlier than the flat one, which pins P_1, P_{N-1} exactly.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from planner import blocknlp, polytopes
from planner import constraints as cons
from planner.bernstein import Bernstein
from planner.bernstein_ops import basis_matrix
from planner.certify import DEFAULT_TOL, Certificate
from planner.constraints import sparse_dm
from planner.flat import (
    FlatProblem,
    Progress,
    Selection,
    SolverStats,
    cached_build,
    min_distance,
    solve_certify_rounds,
    solve_nlp,
    time_lower_bound,
)
from planner.mission import DEFAULTS, Mission
from planner.plan import Plan

#: Default delta_P of the node residual bound N^(-delta_P) (Problem 9): 1/2 matches the
#: N^(-1/2) rate at which Bernstein approximations (A.7) of Lipschitz functions converge.
#: Missions set it with `solver.delta_p`.
DEFAULT_DELTA_P = DEFAULTS["solver"]["delta_p"]
#: Dense samples per polynomial degree used to report the between-node residual.
RESIDUAL_SAMPLES_PER_DEGREE = 64


@dataclass(frozen=True)
class GeneralSolution:
    """Problem 9 result. curves: position polynomials (ENU m, (d, N+1)) over [0, t_k];
    states: full state polynomials (SI, (n_x, N+1)); inputs: input polynomials (SI,
    (n_u, N+1)); t_final (s); residual_nodes / residual_max: max over vehicles of
    ||x_N' - f(x_N, u_N)|| at the nodes / on a dense grid (SI); bound = N^(-delta_P);
    node_residuals: per vehicle (max node residual, node time (s))."""

    curves: tuple[Bernstein, ...]
    states: tuple[Bernstein, ...]
    inputs: tuple[Bernstein, ...]
    t_final: float
    stats: SolverStats
    residual_nodes: float
    residual_max: float
    bound: float
    node_residuals: tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class _Model:
    """State/input layout: x = (p (d), extra (n_extra)), u (n_u); scale factors map scaled
    to SI values (SI = scale * scaled) with lengths / L, times / Ts."""

    n_extra: int
    n_u: int
    x_scale: np.ndarray
    u_scale: np.ndarray


def rhs(model: str, x, u):
    """f(x, u) of the model (4.13 for the unicycle), column-wise on x (n_x, k), u (n_u, k)
    CasADi SX/DM matrices; the same form holds in SI and in the scaled units."""
    if model == "unicycle":
        return ca.vertcat(u[0, :] * ca.cos(x[2, :]), u[0, :] * ca.sin(x[2, :]), u[1, :])
    n_u = u.shape[0]
    if x.shape[0] == n_u:  # single integrator
        return u
    return ca.vertcat(x[n_u:, :], u)  # double integrator


def dynamics_residual(model: str, state: Bernstein, inp: Bernstein, t) -> np.ndarray:
    """||x'(t) - f(x(t), u(t))|| (SI) of state/input polynomials at times t (k,), shape (k,)."""
    t = np.atleast_1d(np.asarray(t, dtype=float))
    r = state.diff()(t) - np.asarray(rhs(model, ca.DM(state(t)), ca.DM(inp(t))))
    return np.linalg.norm(r, axis=0)


class GeneralProblem:
    """Problem 9 for one mission. Reuses `FlatProblem` for validation, scaling (c0, L, Ts)
    and its per-vehicle / pair whole-curve constraint blocks on the positions."""

    def __init__(self, mission: Mission, delta_p: float = DEFAULT_DELTA_P):
        if not (isinstance(delta_p, int | float) and math.isfinite(delta_p) and delta_p > 0):
            raise ValueError(f"delta_p: must be a finite number > 0, got {delta_p!r}")
        dyn = mission.dynamics
        if dyn.model not in ("integrator", "unicycle"):
            raise ValueError(f"mission: dynamics.model: {dyn.model!r} is not supported by the "
                             "general planner (integrator, unicycle); use the flat planner")
        for k, v in enumerate(mission.vehicles):
            for key in ("start_acceleration", "goal_acceleration"):
                if getattr(v, key, None) is not None:
                    raise ValueError(f"mission: vehicles[{k}].{key}: not supported by the "
                                     "general planner")
        self.mission, self.delta_p = mission, float(delta_p)
        self.flat = FlatProblem(mission)
        self._built: dict = {}
        self.N, self.d = mission.order, mission.dim
        self.bound = float(self.N) ** (-self.delta_p)
        L, Ts, d = self.flat.L, self.flat.Ts, self.d
        if dyn.model == "unicycle":
            self.model = _Model(1, 2, np.array([L, L, 1.0]), np.array([L / Ts, 1.0 / Ts]))
        elif dyn.order == 1:
            self.model = _Model(0, d, np.full(d, L), np.full(d, L / Ts))
        else:
            self.model = _Model(d, d, np.r_[np.full(d, L), np.full(d, L / Ts)],
                                np.full(d, L / Ts**2))
        # all position columns 1..N-1 free: velocity BCs live on states / inputs here
        self.sig = tuple(False for _ in self.flat.signature(0))
        self.nz = int(np.prod(self.flat.free_shape(self.sig)))
        self.nw = self.nz + (self.model.n_extra + self.model.n_u) * (self.N + 1)
        self._check_boundary_speeds()

    # -- boundary conditions and bounds (SI) -------------------------------------------
    def _check_boundary_speeds(self) -> None:
        """Boundary velocities pinned on a speed input (unicycle V, single-integrator u)
        must respect the speed limits, or the input bounds are infeasible."""
        lim, dyn = self.mission.limits, self.mission.dynamics
        if dyn.model == "integrator" and dyn.order == 2:
            return
        for k, v in enumerate(self.mission.vehicles):
            for key in ("start_velocity", "goal_velocity"):
                w = getattr(v, key)
                if w is not None and not lim.v_min <= float(np.linalg.norm(w)) <= lim.v_max:
                    raise ValueError(f"mission: vehicles[{k}].{key}: speed "
                                     f"{np.linalg.norm(w):.4g} m/s outside limits "
                                     f"[{lim.v_min}, {lim.v_max}]")

    def _bounds(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """SI bounds (lo, hi) of vehicle k's extra-state and input coefficients, each
        (n_extra + n_u, N+1): boundary conditions (P1) and unicycle input bounds."""
        m, N, d = self.mission, self.N, self.d
        v, lim = m.vehicles[k], m.limits
        rows = self.model.n_extra + self.model.n_u
        lo, hi = np.full((rows, N + 1), -np.inf), np.full((rows, N + 1), np.inf)

        def pin(r, col, value):
            lo[r, col] = hi[r, col] = value

        if m.dynamics.model == "unicycle":
            lo[1], hi[1] = lim.v_min, lim.v_max
            lo[2], hi[2] = -lim.omega_max, lim.omega_max
            psi0 = None
            if v.start_velocity is not None:
                psi0 = math.atan2(v.start_velocity[1], v.start_velocity[0])
                pin(0, 0, psi0)
                pin(1, 0, float(np.linalg.norm(v.start_velocity)))
            if v.goal_velocity is not None:
                psif = math.atan2(v.goal_velocity[1], v.goal_velocity[0])
                if psi0 is not None:  # unwrapped: the goal heading nearest the start one
                    psif = psi0 + math.remainder(psif - psi0, 2.0 * math.pi)
                pin(0, N, psif)
                pin(1, N, float(np.linalg.norm(v.goal_velocity)))
            return lo, hi
        # integrators: the velocity rows are the input (order 1) or the velocity state
        for col, w in ((0, v.start_velocity), (N, v.goal_velocity)):
            if w is not None:
                for i in range(d):
                    pin(i, col, w[i])
        if m.dynamics.fixed_altitude:  # no vertical motion: z velocity (and accel) zero
            for r in range(2, rows, d):
                pin(r, slice(None), 0.0)
        return lo, hi

    # -- blocks ------------------------------------------------------------------------
    def _extra_u_scale(self) -> np.ndarray:
        """(n_extra + n_u, 1) SI value of one scaled unit of each extra-state / input row."""
        return np.r_[self.model.x_scale[self.d:], self.model.u_scale][:, None]

    def _flatten(self, a: np.ndarray) -> np.ndarray:
        """(n_extra + n_u, N+1) extra-state and input rows -> their slice of w (`_split`)."""
        ne = self.model.n_extra
        return np.r_[a[:ne].ravel(order="F"), a[ne:].ravel(order="F")]

    def _split(self, w):
        """(z, X_extra (n_extra, N+1), U (n_u, N+1)) views of one vehicle's variables."""
        N, ne, nu = self.N, self.model.n_extra, self.model.n_u
        z = w[:self.nz]
        xe = ca.reshape(w[self.nz:self.nz + ne * (N + 1)], ne, N + 1)
        u = ca.reshape(w[self.nz + ne * (N + 1):], nu, N + 1)
        return z, xe, u

    def _dynamics_block_fn(self) -> ca.Function:
        """Block (u = [w; T], c) -> (g, 0), g >= 0: the node residual bound of Problem 9,
        T_k^2 - ||diag(x_scale / (Ts delta)) (X'(tau_j) - T_k f(X(tau_j), U(tau_j)))||^2
        (scaled, tau = t / t_k; equivalent to ||x_N'(t_j) - f|| <= delta in SI), and for
        integrators the input norm bounds on refined coefficients of ||U||^2 (P5, P3)."""
        m, N = self.mission, self.N
        lim, Ts = m.limits, self.flat.Ts
        uu = ca.SX.sym("u", self.nw + 1)
        c = ca.SX.sym("c", self.flat.constants(0).shape[0])
        z, xe, U = self._split(uu[:self.nw])
        P, Tk = self.flat.control_points(self.sig, z, uu[self.nw], c)
        X = ca.vertcat(P, xe) if self.model.n_extra else P
        tau = np.arange(N + 1) / N
        Xn = X @ ca.DM(basis_matrix(N, tau).T)
        dXn = X @ cons.unit_derivative(N, 1) @ ca.DM(basis_matrix(N - 1, tau).T)
        Un = U @ ca.DM(basis_matrix(N, tau).T)
        w = ca.DM(self.model.x_scale / (Ts * self.bound))
        res = ca.diag(w) @ (dXn - Tk * rhs(m.dynamics.model, Xn, Un))
        g = [(Tk**2 - ca.sum1(res**2)).T]
        if m.dynamics.model == "integrator":
            R = sparse_dm(cons.refine_matrix(2 * N, m.solver.subdivisions, m.solver.elevation))
            sq = ca.vec(cons.squared_norm(U) @ R)
            top = lim.v_max if m.dynamics.order == 1 else lim.a_max
            bottom = lim.v_min if m.dynamics.order == 1 else 0.0
            scale = self.model.u_scale[0]  # SI per scaled unit of the input
            if math.isfinite(top):
                g.append((top / scale) ** 2 - sq)
            if bottom > 0.0:
                g.append(sq - (bottom / scale) ** 2)
        return ca.Function("dynamics_block", [uu, c], [ca.vertcat(*g), 0])

    def build(self, selection: Selection) -> dict:
        """Block NLP: x = [w_0 .. w_{n-1}, h (one (n, c) per spatial sub-square), o (one
        (n, c) per `planner.polytopes` item), T], w_k =
        [z_k (free position columns), X_extra, U (column-major)]; blocks: the flat vehicle
        constraints on [z_k; T], the dynamics on [w_k; T], and the flat separation blocks
        of the pairs / sub-squares in `selection` (temporal: [z_a; z_b; T]; spatial:
        [z_a; z_b; h; T], or [z_a; z_b; T] by minimum distance, with the sub-square
        matrices as constants)."""
        m, d = self.mission, self.d
        n = len(m.vehicles)
        pairs = sorted(selection)
        subsquares = [(a, b, p, q) for a, b in pairs for p, q in selection[(a, b)]]
        items = [] if min_distance(m) else subsquares  # hyperplanes
        h_off = n * self.nw
        o_off = h_off + len(items) * (d + 1)
        nx = o_off + len(polytopes.items(m)) * (d + 1) + 1
        t_idx = nx - 1
        consts = [self.flat.constants(k) for k in range(n)]
        w_idx = [k * self.nw + np.arange(self.nw) for k in range(n)]
        z_idx = [w[:self.nz] for w in w_idx]
        blocks = [
            blocknlp.Block(self.flat.vehicle_block_fn(self.sig),
                           np.stack([np.r_[z, t_idx] for z in z_idx]), np.stack(consts)),
            blocknlp.Block(self._dynamics_block_fn(),
                           np.stack([np.r_[w, t_idx] for w in w_idx]), np.stack(consts)),
        ]
        blocks += polytopes.blocks(self.flat, [self.sig] * n, z_idx, consts, o_off, t_idx)
        sep = []  # separation blocks
        if m.separation.kind == "temporal" and pairs:
            ordered = [self.flat.temporal_order(a, b) for a, b in pairs]
            for staggered in (False, True):
                group = [(a, b) for a, b, s in ordered if s == staggered]
                if group:
                    sep.append(blocknlp.Block(
                        self.flat.pair_block_fn(self.sig, self.sig, False, staggered),
                        np.stack([np.r_[z_idx[a], z_idx[b], t_idx] for a, b in group]),
                        np.stack([np.r_[consts[a], consts[b]] for a, b in group])))
        S = cons.piece_matrices(self.N, m.solver.spatial_grid)
        if min_distance(m) and subsquares:
            pb = self.flat.min_distance_block(self.sig, self.sig, len(subsquares))
            sep.append(blocknlp.Block(
                pb.fn, np.stack([np.r_[z_idx[a], z_idx[b], t_idx] for a, b, _, _ in subsquares]),
                np.stack([np.r_[consts[a], consts[b], S[p].ravel(order="F"),
                                S[q].ravel(order="F")] for a, b, p, q in subsquares]),
                (pb.jac, pb.hess), pb))
        if items:
            sep.append(blocknlp.Block(
                self.flat.pair_block_fn(self.sig, self.sig, True),
                np.stack([np.r_[z_idx[a], z_idx[b], h_off + i * (d + 1) + np.arange(d + 1),
                                t_idx] for i, (a, b, _, _) in enumerate(items)]),
                np.stack([np.r_[consts[a], consts[b], S[p].ravel(order="F"),
                                S[q].ravel(order="F")] for a, b, p, q in items])))
        blocks += sep
        cost = np.zeros(nx)
        cost[t_idx] = 0.0 if self.flat.fixed_T else m.cost.time
        n_sep = sum(b.index.shape[0] * b.fn.size1_out(0) for b in sep)
        nlp = blocknlp.build(nx, blocks, cost)
        nlp.update(consts=consts, t_idx=t_idx, items=items, h_off=h_off, o_off=o_off,
                   n_separation=n_sep)
        return nlp

    # -- initial guess -----------------------------------------------------------------
    def _guess_w(self, k: int, cpts: np.ndarray, t_guess: float) -> np.ndarray:
        """Scaled variables of vehicle k from a position guess (d, N+1, ENU m) flown over
        [0, t_guess]: derivatives (P6, elevated P4) for the integrators; for the unicycle
        psi = heading and V = speed of the guess at the nodes (A.7), omega = psi'. Given
        boundary velocities v first set P_1 = P_0 + v t / N, P_{N-1} = P_N - v t / N (P6)
        so that the derived states meet the pinned boundary conditions."""
        m, N = self.mission, self.N
        v = m.vehicles[k]
        cp = np.array(cpts, dtype=float)
        if v.start_velocity is not None and N >= 2:
            cp[:, 1] = cp[:, 0] + np.asarray(v.start_velocity) * t_guess / N
        if v.goal_velocity is not None and N >= 2:
            cp[:, N - 1] = cp[:, N] - np.asarray(v.goal_velocity) * t_guess / N
        p = Bernstein(cp, 0.0, t_guess)
        if m.dynamics.model == "unicycle":
            tn = np.linspace(0.0, t_guess, N + 1)
            vel = p.diff()(tn)
            psi = Bernstein(np.unwrap(np.arctan2(vel[1], vel[0]))[None, :], 0.0, t_guess)
            extra_u = np.vstack([psi.cpts, np.linalg.norm(vel, axis=0),
                                 psi.diff().elevate(1).cpts])
        elif m.dynamics.order == 1:
            extra_u = p.diff().elevate(1).cpts
        else:
            extra_u = np.vstack([p.diff().elevate(1).cpts, p.diff(2).elevate(2).cpts])
        lo, hi = self._bounds(k)
        extra_u = np.clip(extra_u, lo, hi)
        rows, _ = self.flat.free_shape(self.sig)
        z = ((p.cpts - self.flat.c0[:, None]) / self.flat.L)[:rows, 1:N].ravel(order="F")
        return np.r_[z, self._flatten(extra_u / self._extra_u_scale())]

    # -- solving -----------------------------------------------------------------------
    def solve(self, selection: Selection, guess: Sequence[np.ndarray], t_guess: float,
              progress: Progress | None = None, warm: bool = False) -> GeneralSolution:
        """Solve with IPOPT the separation items of `selection` (`planner.flat.Selection`)
        from per-vehicle position guesses (d, N+1, ENU m) flown over [0, t_guess] (s);
        `warm`: the guess is a previous solution."""
        m, Ts = self.mission, self.flat.Ts
        t_build = time.perf_counter()
        built = cached_build(self._built, selection, self.build)
        nx, t_idx = built["x"].shape[0], built["t_idx"]
        lbx, ubx = np.full(nx, -np.inf), np.full(nx, np.inf)
        scale = self._extra_u_scale()
        x0 = np.zeros(nx)
        for k in range(len(m.vehicles)):
            lo, hi = self._bounds(k)
            sl = slice(k * self.nw + self.nz, (k + 1) * self.nw)
            lbx[sl], ubx[sl] = self._flatten(lo / scale), self._flatten(hi / scale)
            x0[k * self.nw:(k + 1) * self.nw] = self._guess_w(
                k, guess[k], t_guess + self.flat.offsets[k])
        if built["items"]:
            x0[built["h_off"]:built["o_off"]] = self.flat.hyperplane_guess(built["items"], guess)
        x0[built["o_off"]:t_idx] = polytopes.hyperplane_guess(self.flat, guess)
        if self.flat.fixed_T:
            lbx[t_idx] = ubx[t_idx] = x0[t_idx] = 1.0
        else:
            lb = time_lower_bound(m)
            lbx[t_idx] = 1e-3 * lb / Ts if lb > 0 else 1e-6
            x0[t_idx] = t_guess / Ts
        xs, stats = solve_nlp("coopmav_general", m, built, x0, lbx, ubx, progress=progress,
                              warm=warm, n_pairs=len(selection), t_build=t_build)
        return self._solution(built, xs, stats)

    def _solution(self, built, xs: np.ndarray, stats: SolverStats) -> GeneralSolution:
        L, c0, Ts, N = self.flat.L, self.flat.c0, self.flat.Ts, self.N
        T = xs[built["t_idx"]]
        curves, states, inputs = [], [], []
        dense_res, per_vehicle = 0.0, []
        for k, c in enumerate(built["consts"]):
            z, xe, u = self._split(ca.DM(xs[k * self.nw:(k + 1) * self.nw]))
            P, Tk = self.flat.control_points(self.sig, z, ca.DM(T), ca.DM(c))
            tk = float(Tk) * Ts
            p = np.asarray(P) * L + c0[:, None]
            x = np.vstack([p, np.asarray(xe) * self.model.x_scale[self.d:, None]])
            state = Bernstein(x, 0.0, tk)
            inp = Bernstein(np.asarray(u) * self.model.u_scale[:, None], 0.0, tk)
            curves.append(Bernstein(p, 0.0, tk))
            states.append(state)
            inputs.append(inp)
            model = self.mission.dynamics.model
            nodes = np.linspace(0.0, tk, N + 1)
            dense = np.linspace(0.0, tk, RESIDUAL_SAMPLES_PER_DEGREE * N + 1)
            at_nodes = dynamics_residual(model, state, inp, nodes)
            j = int(np.argmax(at_nodes))
            per_vehicle.append((float(at_nodes[j]), float(nodes[j])))
            dense_res = max(dense_res, float(dynamics_residual(model, state, inp, dense).max()))
        return GeneralSolution(tuple(curves), tuple(states), tuple(inputs), float(T * Ts),
                               stats, max(r for r, _ in per_vehicle), dense_res, self.bound,
                               tuple(per_vehicle))


def _solve_rounds(mission: Mission, warm_start: Plan | None, progress: Progress | None,
                  delta_p: float, tol: float):
    """`planner.flat.solve_certify_rounds` with Problem 9. Returns (solution, certificates,
    certify time s)."""
    problem = GeneralProblem(mission, delta_p)

    def solve(selection, guess, t_guess, warm):
        return problem.solve(selection, guess, t_guess, progress, warm=warm)

    return solve_certify_rounds(mission, solve, warm_start, tol, parallel=progress is None)


def solve_general(mission: Mission, *, warm_start: Plan | None = None,
                  progress: Progress | None = None, delta_p: float = DEFAULT_DELTA_P,
                  tol: float = DEFAULT_TOL) -> GeneralSolution:
    """Solve Problem 9 for `mission` with its states and inputs (solve-certify rounds of
    the separation items; see `plan_mission_general` for the certified Plan).
    `warm_start`: a previous plan whose position curves (degree <= order, elevated P4)
    seed the positions; states and inputs are derived from them."""
    return _solve_rounds(mission, warm_start, progress, delta_p, tol)[0]


def plan_mission_general(mission: Mission, *, warm_start: Plan | None = None,
                         progress: Progress | None = None, tol: float = DEFAULT_TOL,
                         delta_p: float = DEFAULT_DELTA_P) -> Plan:
    """Solve Problem 9 and certify the position polynomials (`certify_curves`, bracket
    width `tol`) exactly like flat plans, plus one "dynamics" certificate per vehicle: the
    node residual max_j ||x_N'(t_j) - f|| (evaluated exactly at the N+1 nodes) against
    N^(-delta_P), so a solve that missed the dynamics does not pass as certified; check
    `plan.certified`. The solver stats add method "general", delta_p, the node bound and
    the max dynamics residual at the nodes and between them (dense grid), SI units."""
    sol, certs, cert_time = _solve_rounds(mission, warm_start, progress, delta_p, tol)
    certs += tuple(
        Certificate("dynamics", f"vehicle {v.id}", "max", r, r, sol.bound, (t,), (v.id,))
        for v, (r, t) in zip(mission.vehicles, sol.node_residuals, strict=True))
    stats = {**sol.stats.to_dict(), "method": "general", "delta_p": float(delta_p),
             "dynamics_bound": sol.bound, "dynamics_residual_nodes": sol.residual_nodes,
             "dynamics_residual_max": sol.residual_max}
    return Plan(mission=mission, curves=sol.curves, t_final=sol.t_final, certificates=certs,
                solver=stats, certify_time_s=cert_time)
