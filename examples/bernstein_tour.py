"""A tour of the Bernstein toolbox, drawn like thesis Figure A.1.

Left: a planar curve (N = 5) with its control polygon and convex hull (Property 2), its
de Casteljau split at t = 0.4 (Property 3), and the certified minimum-distance segments
(Property 8) to a disc obstacle and to a second curve. Right: the same in 3-D with a box
(convex polytope, GJK) obstacle. Writes one PNG:

    python examples/bernstein_tour.py --out out/demo
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402
from scipy.spatial import ConvexHull  # noqa: E402

from planner.bernstein import Bernstein  # noqa: E402
from planner.distance import (  # noqa: E402
    Polytope,
    Sphere,
    curve_obstacle_distance,
    spatial_distance,
)

TOL = 1e-6


def _segment(ax, res, color, label):
    pts = np.column_stack([res.point_a, res.point_b])
    ax.plot(*pts, color=color, lw=2.0, ls="--", marker="o", ms=4,
            label=f"{label}: {res.distance:.4f} m (gap {res.upper - res.lower:.1e})")


def draw_planar(ax) -> None:
    a = Bernstein([[0.0, 1.0, 3.0, 5.0, 6.5, 8.0], [0.0, 4.0, 5.0, -1.0, 1.0, 3.0]], 0.0, 10.0)
    b = Bernstein([[1.0, 4.0, 6.0, 9.0], [-3.0, -1.5, -4.0, -1.0]], 0.0, 10.0)
    disc = Sphere([5.5, 4.2], 1.0)
    t = np.linspace(a.t0, a.tf, 400)

    hull = ConvexHull(a.cpts.T)
    ax.fill(*a.cpts[:, hull.vertices], color="tab:blue", alpha=0.12, label="convex hull")
    ax.plot(*a(t), color="tab:blue", lw=2.5, label="a(t), N = 5")
    ax.plot(*a.cpts, "o:", color="tab:blue", ms=5, label="control points")
    left, right = a.split(4.0)
    ax.plot(*left.cpts, "s-", color="tab:orange", ms=4, lw=1, label="split at t = 4: left")
    ax.plot(*right.cpts, "^-", color="tab:green", ms=4, lw=1, label="split at t = 4: right")
    ax.plot(*b(t), color="tab:purple", lw=2.0, label="b(t), N = 3")
    ax.plot(*b.cpts, "o:", color="tab:purple", ms=4)
    ax.add_patch(plt.Circle(tuple(disc.center), disc.radius, color="tab:red", alpha=0.35))
    _segment(ax, curve_obstacle_distance(a, disc, TOL), "tab:red", "to disc")
    _segment(ax, spatial_distance(a, b, TOL), "black", "to b (spatial)")
    ax.set_aspect("equal")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_title("2-D: hull, split, minimum distances")
    ax.legend(fontsize=7, loc="lower right")


def draw_spatial(ax) -> None:
    a = Bernstein([[0.0, 2.0, 5.0, 6.0, 8.0], [0.0, 5.0, 6.0, 1.0, 2.0],
                   [0.0, 1.0, 4.0, 5.0, 2.0]], 0.0, 10.0)
    b = Bernstein([[8.0, 5.0, 3.0, 0.0], [0.0, -1.0, 3.0, 4.0], [0.0, -2.0, -1.0, 3.0]],
                  0.0, 10.0)
    corners = np.array([[x, y, z] for x in (6.0, 8.0) for y in (4.0, 6.0) for z in (0.0, 1.5)])
    box = Polytope(corners)
    t = np.linspace(a.t0, a.tf, 400)

    hull = ConvexHull(a.cpts.T)
    ax.add_collection3d(Poly3DCollection([a.cpts.T[s] for s in hull.simplices],
                                         facecolor="tab:blue", edgecolor="none", alpha=0.1))
    ax.plot(*a(t), color="tab:blue", lw=2.5, label="a(t), N = 4")
    ax.plot(*a.cpts, "o:", color="tab:blue", ms=4)
    left, right = a.split(5.0)
    ax.plot(*left.cpts, "s-", color="tab:orange", ms=3, lw=1, label="split at t = 5")
    ax.plot(*right.cpts, "^-", color="tab:green", ms=3, lw=1)
    ax.plot(*b(t), color="tab:purple", lw=2.0, label="b(t), N = 3")
    box_hull = ConvexHull(corners)
    ax.add_collection3d(Poly3DCollection([corners[s] for s in box_hull.simplices],
                                         facecolor="tab:red", edgecolor="none", alpha=0.3))
    _segment(ax, curve_obstacle_distance(a, box, TOL), "tab:red", "to box (GJK)")
    _segment(ax, spatial_distance(a, b, TOL), "black", "to b (spatial)")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title("3-D: hull, split, minimum distances")
    ax.legend(fontsize=7, loc="upper left")


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    fig = plt.figure(figsize=(14, 6.5))
    draw_planar(fig.add_subplot(1, 2, 1))
    draw_spatial(fig.add_subplot(1, 2, 2, projection="3d"))
    fig.suptitle("Bernstein polynomials: convex hull, de Casteljau split, certified distances")
    fig.tight_layout()
    path = args.out / "bernstein_tour.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}")
    return path


if __name__ == "__main__":
    main()
