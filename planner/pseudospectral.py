"""Legendre-Gauss-Lobatto (LGL) pseudospectral baseline: the same missions, constraints at
the nodes only (thesis ch. 4, the comparison of Bernstein against pseudospectral methods).

Each vehicle's position is represented by its values at M+1 LGL nodes on [0, t_f] and
interpolated by the degree-M Lagrange polynomial through them; derivatives use the LGL
differentiation matrix. Boundary conditions, speed, acceleration, turn-rate, obstacle and
separation constraints are imposed *at the nodes* — nothing is guaranteed in between,
which `continuous_violations` measures on the continuous interpolant (dense sampling of
the barycentric interpolant: any sample below a bound is a witnessed violation).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.polynomial import legendre
from scipy.interpolate import BarycentricInterpolator

from planner.bernstein import Bernstein
from planner.flat import SolverStats
from planner.guess import end_accelerations, straight_line_guess, time_lower_bound
from planner.mission import Mission


def lgl_nodes(M: int) -> np.ndarray:
    """(M+1,) LGL nodes on [-1, 1]: the end points and the roots of P_M'."""
    if M < 1:
        raise ValueError(f"M: need at least 2 nodes (M >= 1), got {M}")
    inner = legendre.Legendre.basis(M).deriv().roots() if M > 1 else np.array([])
    return np.concatenate([[-1.0], np.sort(inner.real), [1.0]])


def lgl_differentiation(x: np.ndarray) -> np.ndarray:
    """(M+1, M+1) LGL differentiation matrix on [-1, 1] at the nodes x (from `lgl_nodes`)."""
    M = len(x) - 1
    PM = legendre.Legendre.basis(M)(x)
    D = np.zeros((M + 1, M + 1))
    for i in range(M + 1):
        for j in range(M + 1):
            if i != j:
                D[i, j] = PM[i] / (PM[j] * (x[i] - x[j]))
    D[0, 0] = -M * (M + 1) / 4.0
    D[M, M] = M * (M + 1) / 4.0
    return D


@dataclass(frozen=True)
class PSSolution:
    """Node times (M+1,) on [0, t_f] (s), node positions (n, d, M+1) ENU m, t_f, stats."""

    times: np.ndarray
    positions: np.ndarray
    t_final: float
    stats: SolverStats

    def interpolant(self, k: int) -> BarycentricInterpolator:
        """The degree-M Lagrange interpolant of vehicle k's position: t (s) -> (..., d)."""
        return BarycentricInterpolator(self.times, self.positions[k].T)


def solve_pseudospectral(mission: Mission, nodes: int) -> PSSolution:
    """Minimum-time (or energy) LGL transcription of `mission` with `nodes` nodes."""
    m, M = mission, nodes - 1
    x = lgl_nodes(M)
    D = lgl_differentiation(x)
    n, d = len(m.vehicles), m.dim
    lim = m.limits
    t_build = time.perf_counter()
    fixed_T = m.timing.kind == "fixed"
    t_fixed = float(m.timing.t_final) if fixed_T and m.timing.t_final is not None else math.nan
    if m.timing.kind == "schedule" and np.ptp(m.arrival_offsets()) > 0.0:
        raise ValueError("pseudospectral: distinct arrival offsets are not supported")
    if mission.polytopes:
        raise ValueError("pseudospectral: polytope obstacles are not transcribed by the "
                         "baseline (circles/spheres only)")
    T = ca.SX.sym("T") if not fixed_T else ca.DM(t_fixed)
    X = [ca.SX.sym(f"x{k}", d, M + 1) for k in range(n)]
    g, lbg, ubg = [], [], []

    def add(expr, lo, hi):
        expr = ca.vec(expr)
        g.append(expr)
        lbg.append(np.full(expr.shape[0], lo))
        ubg.append(np.full(expr.shape[0], hi))

    Dt = ca.DM(D.T)
    energy: Any = 0  # a CasADi expression once terms are added
    for k, v in enumerate(m.vehicles):
        Xk = X[k]
        V = Xk @ Dt * (2.0 / T)  # (d, M+1) velocities at nodes
        A = V @ Dt * (2.0 / T)
        add(Xk[:, 0] - ca.DM(v.start), 0.0, 0.0)
        add(Xk[:, -1] - ca.DM(v.goal), 0.0, 0.0)
        if v.start_velocity is not None:
            add(V[:, 0] - ca.DM(v.start_velocity), 0.0, 0.0)
        if v.goal_velocity is not None:
            add(V[:, -1] - ca.DM(v.goal_velocity), 0.0, 0.0)
        for node, acc in zip((0, -1), end_accelerations(m, k), strict=True):
            if acc is not None:  # same end conditions as the Bernstein problem (hover)
                add(A[:, node] - ca.DM(acc), 0.0, 0.0)
        if m.dynamics.fixed_altitude:
            add(Xk[2, :] - v.start[2], 0.0, 0.0)
        speed_sq = ca.sum1(V**2)
        if math.isfinite(lim.v_max) or lim.v_min > 0.0:
            add(speed_sq, lim.v_min**2, lim.v_max**2 if math.isfinite(lim.v_max) else np.inf)
        if math.isfinite(lim.a_max) and m.dynamics.order == 2:
            add(ca.sum1(A**2), 0.0, lim.a_max**2)
        if m.dynamics.model == "unicycle" and math.isfinite(lim.omega_max):
            cross = V[0, :] * A[1, :] - A[0, :] * V[1, :]
            add(lim.omega_max * speed_sq - cross, 0.0, np.inf)
            add(lim.omega_max * speed_sq + cross, 0.0, np.inf)
        for ob in m.obstacles:
            R = ob.radius + m.obstacle_clearance
            if R > 0.0:
                add(ca.sum1((Xk - ca.DM(ob.center) @ ca.DM.ones(1, M + 1)) ** 2), R**2, np.inf)
        weights = ca.DM(lgl_weights(x)).T
        energy += ca.sum2(ca.sum1(A**2) * weights) * T / 2.0
    E = m.separation.planned_distance
    for a in range(n):
        for b in range(a + 1, n):
            if m.separation.kind == "temporal":
                add(ca.sum1((X[a] - X[b]) ** 2), E**2, np.inf)
            elif m.separation.kind == "spatial":
                gram = X[a].T @ X[b]
                na, nb = ca.sum1(X[a] ** 2), ca.sum1(X[b] ** 2)
                add(na.T @ ca.DM.ones(1, M + 1) + ca.DM.ones(M + 1, 1) @ nb - 2 * gram,
                    E**2, np.inf)
    f = m.cost.time * (T if not fixed_T else 0) + m.cost.energy * energy
    xs = ca.vertcat(*(ca.vec(Xk) for Xk in X), *([T] if not fixed_T else []))
    solver = ca.nlpsol("coopmav_lgl", "ipopt", {"x": xs, "f": f, "g": ca.vertcat(*g)}, {
        "ipopt.max_iter": m.solver.max_iter, "ipopt.tol": m.solver.tol,
        "ipopt.print_level": 5 if m.solver.verbose else 0, "ipopt.sb": "yes",
        "print_time": False})
    T0 = 1.3 * time_lower_bound(m) if not fixed_T else t_fixed
    tau = (x + 1.0) / 2.0
    guess = [Bernstein(c)(tau) for c in straight_line_guess(m)]
    x0 = np.concatenate([gk.ravel(order="F") for gk in guess] + ([[T0]] if not fixed_T else []))
    lbx = np.full(xs.shape[0], -np.inf)
    if not fixed_T:
        lbx[-1] = 1e-3 * T0
    build = time.perf_counter() - t_build
    t0 = time.perf_counter()
    sol = solver(x0=x0, lbx=lbx, lbg=np.concatenate(lbg), ubg=np.concatenate(ubg))
    solve = time.perf_counter() - t0
    st = solver.stats()
    xv = np.asarray(sol["x"]).ravel()
    tf = float(xv[-1]) if not fixed_T else t_fixed
    pos = xv[: n * d * (M + 1)].reshape(n, M + 1, d).transpose(0, 2, 1)
    stats = SolverStats(status=str(st.get("return_status")), success=bool(st.get("success")),
                        iterations=int(st.get("iter_count", -1)), solve_time_s=solve,
                        build_time_s=build, n_variables=xs.shape[0],
                        n_constraints=int(sum(len(b) for b in lbg)),
                        objective=float(sol["f"]), n_pairs=n * (n - 1) // 2)
    return PSSolution(times=tau * tf, positions=pos, t_final=tf, stats=stats)


def lgl_weights(x: np.ndarray) -> np.ndarray:
    """(M+1,) LGL quadrature weights on [-1, 1]: 2 / (M (M+1) P_M(x_i)^2)."""
    M = len(x) - 1
    return 2.0 / (M * (M + 1) * legendre.Legendre.basis(M)(x) ** 2)


def continuous_violations(mission: Mission, sol: PSSolution, samples: int = 20001
                          ) -> dict[str, float]:
    """Worst violation (>= 0, SI units; 0 = none seen) of each constraint kind on the
    continuous LGL interpolants, sampled at `samples` times (every 10th for spatial
    separation): obstacle clearance (m), separation (m, temporal or spatial), speed above
    v_max / below v_min (m/s, exact interpolant derivative). Sampled
    values are attained, so a positive entry is a witnessed violation."""
    t = np.linspace(0.0, sol.t_final, samples)
    n = len(mission.vehicles)
    interp = [sol.interpolant(k) for k in range(n)]
    Y = np.stack([f(t).T for f in interp])  # (n, d, S)
    speed = np.stack([np.linalg.norm(f.derivative(t), axis=1) for f in interp])
    lim = mission.limits
    out = {"obstacle": 0.0, "separation": 0.0, "speed": 0.0}
    for ob in mission.obstacles:
        R = ob.radius + mission.obstacle_clearance
        clear = np.linalg.norm(Y - np.asarray(ob.center)[None, :, None], axis=1).min()
        out["obstacle"] = max(out["obstacle"], R - clear)
    E = mission.separation.planned_distance
    for a in range(n):
        for b in range(a + 1, n):
            if mission.separation.kind == "temporal":
                dist = np.linalg.norm(Y[a] - Y[b], axis=0).min()
            elif mission.separation.kind == "spatial":
                ya, yb = Y[a][:, ::10], Y[b][:, ::10]
                dist = np.linalg.norm(ya[:, :, None] - yb[:, None, :], axis=0).min()
            else:
                continue
            out["separation"] = max(out["separation"], E - dist)
    if math.isfinite(lim.v_max):
        out["speed"] = max(out["speed"], float(speed.max() - lim.v_max))
    if lim.v_min > 0.0:
        out["speed"] = max(out["speed"], float(lim.v_min - speed.min()))
    return {k: max(float(v), 0.0) for k, v in out.items()}
