"""PNG plots of a plan, in the spirit of thesis Figures 3.3-3.7 and 4.1-4.7.

`write_plots(plan, out_dir)` writes paths.png (x-y paths with control polygons, obstacles
and their clearance), profiles.png (speed, acceleration and turn rate against their
bounds) and separation.png (pairwise distances against E). Uses matplotlib's object API
(`Figure`, no pyplot state), so it is safe in threads and headless.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Polygon
from scipy.spatial import ConvexHull

from planner.plan import Plan

#: Samples per curve used for drawing (drawing only: certification is exact).
SAMPLES = 600


def _times(plan: Plan) -> np.ndarray:
    return np.linspace(0.0, max(c.tf for c in plan.curves), SAMPLES)


def plot_paths(plan: Plan, path: Path) -> Path:
    """x-y paths (ENU, m) with control points, start/goal markers and obstacles."""
    m = plan.mission
    fig = Figure(figsize=(7, 6))
    ax = fig.add_subplot()
    for v, c in zip(m.vehicles, plan.curves, strict=True):
        y = c(np.linspace(c.t0, c.tf, SAMPLES))
        (line,) = ax.plot(y[0], y[1], lw=1.6, label=f"{v.id}")
        ax.plot(c.cpts[0], c.cpts[1], "o--", ms=3, lw=0.6, color=line.get_color(), alpha=0.5)
        ax.plot(*c.start[:2], "s", color=line.get_color())
        ax.plot(*c.end[:2], "*", ms=10, color=line.get_color())
    for ob in m.obstacles:
        center_xy = (ob.center[0], ob.center[1])
        ax.add_patch(Circle(center_xy, ob.radius, color="0.4", alpha=0.6))
        if m.obstacle_clearance > 0.0:
            ax.add_patch(Circle(center_xy, ob.radius + m.obstacle_clearance, fill=False,
                                ls="--", color="0.3"))
    for poly in m.polytopes:
        xy = poly.vertex_array()[:2].T
        ax.add_patch(Polygon(xy[ConvexHull(xy).vertices], color="0.4", alpha=0.6))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title(f"{m.name}: paths, control points (t_f = {plan.t_final:.2f} s)")
    if len(m.vehicles) <= 16:
        ax.legend(title="vehicle", fontsize=7, loc="best")
    fig.savefig(path, dpi=110)
    return path


def plot_profiles(plan: Plan, path: Path) -> Path:
    """Speed (and acceleration, turn rate where bounded) against time and the bounds."""
    m, lim = plan.mission, plan.mission.limits
    rows = ["speed"]
    if m.dynamics.order == 2 or math.isfinite(lim.a_max):
        rows.append("accel")
    if m.dynamics.model == "unicycle":
        rows.append("turn")
    fig = Figure(figsize=(8, 2.6 * len(rows)))
    axes = fig.subplots(len(rows), 1, sharex=True, squeeze=False)[:, 0]
    for c in plan.curves:
        t = np.linspace(c.t0, c.tf, SAMPLES)
        vel, acc = c.diff()(t), c.diff(2)(t) if c.degree >= 2 else np.zeros((c.dim, SAMPLES))
        axes[0].plot(t, np.linalg.norm(vel, axis=0), lw=1)
        if "accel" in rows:
            axes[rows.index("accel")].plot(t, np.linalg.norm(acc, axis=0), lw=1)
        if "turn" in rows:
            omega = (vel[0] * acc[1] - acc[0] * vel[1]) / np.sum(vel**2, axis=0)
            axes[rows.index("turn")].plot(t, omega, lw=1)
    bounds = {"speed": [lim.v_min, lim.v_max], "accel": [lim.a_max],
              "turn": [-lim.omega_max, lim.omega_max]}
    labels = {"speed": "speed (m/s)", "accel": "accel (m/s²)", "turn": "turn rate (rad/s)"}
    for ax, row in zip(axes, rows, strict=True):
        for b in bounds[row]:
            if math.isfinite(b) and (b != 0.0 or row == "turn"):
                ax.axhline(b, color="k", ls="--", lw=0.8)
        ax.set_ylabel(labels[row])
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("t (s)")
    axes[0].set_title(f"{m.name}: profiles against bounds")
    fig.savefig(path, dpi=110)
    return path


def plot_separation(plan: Plan, path: Path) -> Path:
    """Temporal: ||p_i(t) - p_j(t)|| for the closest pairs and the minimum over all pairs
    against E. Spatial: each pair's certified minimum distance against E."""
    m = plan.mission
    E = m.separation.planned_distance
    fig = Figure(figsize=(8, 4))
    ax = fig.add_subplot()
    n = len(plan.curves)
    if m.separation.kind == "spatial" or n < 2:
        certs = sorted((c for c in plan.certificates if c.kind == "spatial"),
                       key=lambda c: c.lower)
        ax.bar(range(len(certs)), [c.lower for c in certs], color="tab:blue")
        ax.set_xticks(range(len(certs)), [c.subject.split()[-1] for c in certs],
                      rotation=90, fontsize=6)
        ax.set_ylabel("certified min spatial distance (m)")
    else:
        t = _times(plan)
        Y = np.stack([plan.sample(v.id, t).p_enu for v in m.vehicles])  # (n, d, S)
        a, b = np.triu_indices(n, 1)
        D = np.linalg.norm(Y[a] - Y[b], axis=1)  # (pairs, S)
        for k in np.argsort(D.min(axis=1))[:8]:
            ax.plot(t, D[k], lw=0.8, label=f"{m.vehicles[a[k]].id}-{m.vehicles[b[k]].id}")
        ax.plot(t, D.min(axis=0), "k", lw=1.8, label="min over pairs")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("temporal distance (m)")
        ax.legend(fontsize=7, ncol=3)
        ax.set_ylim(0.0, max(3.0 * E, 1.0) if E > 0 else None)
    if E > 0.0:
        ax.axhline(E, color="r", ls="--", lw=1, label="E")
    ax.set_title(f"{m.name}: {m.separation.kind} separation (E = {E:g} m)")
    ax.grid(alpha=0.3)
    fig.savefig(path, dpi=110)
    return path


def write_plots(plan: Plan, out_dir: str | Path) -> list[Path]:
    """Write paths.png, profiles.png and separation.png (if separated) into `out_dir`."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = [plot_paths(plan, out / "paths.png"), plot_profiles(plan, out / "profiles.png")]
    if plan.mission.separation.kind != "none" and len(plan.curves) > 1:
        files.append(plot_separation(plan, out / "separation.png"))
    return files
