"""Benchmark of the Bernstein toolbox against brute-force dense sampling (issue 2).

Prints, per operation, the median time per call of our algorithm and of a dense
baseline run in the same process (10^4 samples per curve), their ratio, and both errors
against a reference minimum (the tighter of our result at tol 1e-12 and a scipy
refinement of the dense minimum), so "faster at equal or better accuracy" can be read
off the table. The search loops are numba kernels (`planner._search_kernels`): every
timed function is called once before timing, so JIT compilation is excluded from the
medians; the last two rows report it instead, from fresh subprocesses that make the
first call of every kernel with an empty numba cache (compile) and again with that
cache filled (load). Run: python bench/bench_bernstein.py
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import timeit

import numpy as np
from scipy.optimize import minimize
from scipy.spatial import cKDTree

from planner import bernstein_ops as ops
from planner.bernstein import Bernstein
from planner.distance import (
    Sphere,
    collides,
    curve_point_distance,
    pairwise_collisions,
    pairwise_temporal_distance,
    spatial_distance,
)

DENSE = 10_000
TOL = 1e-6

#: Run in a fresh interpreter: first call of every compiled search kernel, timed.
FIRST_CALLS = """
import time
import numpy as np
from planner.bernstein import Bernstein
from planner.distance import (Sphere, collides, curve_point_distance, pairwise_collisions,
                              pairwise_temporal_distance, spatial_distance)
from planner.extrema import max_speed
from planner.rational import turn_rate_bounds
c = Bernstein(np.array([[0.0, 1.0, 3.0, 4.0], [0.0, 2.0, 2.0, 0.0], [0.0, 1.0, 1.0, 0.0]]))
o = Bernstein(c.cpts + 3.0)
start = time.perf_counter()
curve_point_distance(c, np.zeros(3))
spatial_distance(c, o)
pairwise_temporal_distance([c, o])
pairwise_collisions([c, o], 1.0)
collides(c, Sphere([0.0, 0.0, 9.0], 1.0), 1.0)
max_speed(c)
turn_rate_bounds(Bernstein(c.cpts[:2]))
print(time.perf_counter() - start)
"""


def paired_median_us(ours, base, repeat: int = 15) -> tuple[float, float]:
    """Median wall time (us) per call of ours() and of base(), warmed up first (so JIT
    compilation is excluded), with their repeats interleaved so that both see the same
    machine load (auto-scaled inner loops)."""
    samples = []
    for fn in (ours, base):
        fn()
        timer = timeit.Timer(fn)
        samples.append((timer, max(1, timer.autorange()[0] // 5), []))
    for _ in range(repeat):
        for timer, number, out in samples:
            out.append(timer.timeit(number) / number)
    return tuple(statistics.median(out) * 1e6 for _, _, out in samples)


def first_call_us(cache_dir: str) -> float:
    """Wall time (us) of the first call of every kernel in a fresh interpreter whose
    numba cache lives in cache_dir (empty: compile; filled: load from the cache)."""
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run([sys.executable, "-c", FIRST_CALLS], env=env, check=True,
                         capture_output=True, text=True)
    return float(out.stdout.split()[-1]) * 1e6


def dense_samples(curve: Bernstein) -> np.ndarray:
    """(d, DENSE) samples of the curve at uniform times."""
    return curve(np.linspace(curve.t0, curve.tf, DENSE))


def refine_pair(a: Bernstein, b: Bernstein, s0: float, t0: float) -> float:
    """Local min of |a(s) - b(t)| from (s0, t0) (L-BFGS-B on the squared distance)."""
    da, db = a.diff(), b.diff()

    def f(x):
        r = a(x[0]) - b(x[1])
        return float(r @ r), np.array([2 * r @ da(x[0]), -2 * r @ db(x[1])])

    res = minimize(f, [s0, t0], jac=True, method="L-BFGS-B",
                   bounds=[(a.t0, a.tf), (b.t0, b.tf)], options={"ftol": 1e-16, "gtol": 1e-14})
    return float(np.sqrt(max(res.fun, 0.0)))


def fleet(rng: np.random.Generator, n: int = 11, degree: int = 8) -> list[Bernstein]:
    """n vehicles flying from a line into a 'V' (thesis ch. 3/4 case), metres, 55 s."""
    out = []
    for i in range(n):
        start = np.array([100.0 * i, 0.0, 50.0])
        end = np.array([500.0 + 60.0 * (i - n // 2), 1500.0 - 80.0 * abs(i - n // 2), 50.0])
        line = np.linspace(start, end, degree + 1).T
        wiggle = rng.normal(scale=25.0, size=line.shape)
        wiggle[:, [0, -1]] = 0.0
        out.append(Bernstein(line + wiggle, 0.0, 55.0))
    return out


def main() -> None:
    rng = np.random.default_rng(7)
    rows = []

    # 1. evaluate 1000 points, N = 10, 3-D (baseline: de Casteljau point by point)
    c10 = Bernstein(rng.normal(size=(3, 11)), 0.0, 10.0)
    ts = np.linspace(0.0, 10.0, 1000)
    ours, base = paired_median_us(lambda: c10(ts), lambda: [c10.de_casteljau(t) for t in ts],
                                  repeat=5)
    err = np.abs(c10(ts) - np.array([c10.de_casteljau(t) for t in ts]).T).max()
    rows.append(("evaluate 1000 pts (N=10, 3-D)", ours, base, f"{err:.1e}", "-",
                 "de Casteljau per point", 100.0))

    # 2. curve-point distance, 2-D, N = 5
    c5 = Bernstein(rng.normal(size=(2, 6)) * 5.0, 0.0, 10.0)
    p = np.array([1.0, 2.0])

    def dense_point():
        return float(np.sqrt(np.square(dense_samples(c5) - p[:, None]).sum(0)).min())

    ref = min(curve_point_distance(c5, p, 1e-12).upper, dense_point())
    res = curve_point_distance(c5, p, TOL)
    rows.append(("curve-point (2-D, N=5)",
                 *paired_median_us(lambda: curve_point_distance(c5, p, TOL), dense_point),
                 f"{res.upper - ref:.1e}", f"{dense_point() - ref:.1e}",
                 "10^4 samples", 50.0))

    # 3. curve-curve spatial distance, 3-D, N = 10, tol 1e-6
    a = Bernstein(rng.normal(size=(3, 11)) * 4.0, 0.0, 10.0)
    b = Bernstein(rng.normal(size=(3, 11)) * 4.0 + 6.0, 0.0, 10.0)

    def dense_spatial():
        sa, sb = dense_samples(a), dense_samples(b)
        d, j = cKDTree(sb.T).query(sa.T)
        i = int(d.argmin())
        return float(d[i]), i, int(j[i])

    d_dense, i, j = dense_spatial()
    grid = np.linspace(0.0, 10.0, DENSE)
    ref = min(spatial_distance(a, b, 1e-12).upper, refine_pair(a, b, grid[i], grid[j]), d_dense)
    res = spatial_distance(a, b, TOL)
    rows.append(("curve-curve spatial (3-D, N=10)",
                 *paired_median_us(lambda: spatial_distance(a, b, TOL), dense_spatial, repeat=5),
                 f"{res.upper - ref:.1e}",
                 f"{d_dense - ref:.1e}", "10^4 x 10^4 samples, k-d tree", 500.0))

    # 4. all-pairs temporal separation, 11 vehicles, N = 8; E = 60 m (two pairs violate it)
    vehicles = fleet(rng)
    E = 60.0
    basis = ops.basis_matrix(8, np.linspace(0.0, 1.0, DENSE))
    iu = np.triu_indices(len(vehicles), 1)

    def dense_pairs():
        pts = np.stack([v.cpts for v in vehicles]) @ basis.T  # (n, 3, DENSE)
        sep = np.sqrt(np.square(pts[iu[0]] - pts[iu[1]]).sum(1)).min(1)
        return sep

    sep_dense = dense_pairs()
    exact = pairwise_temporal_distance(vehicles, 1e-12).upper[iu]
    pw = pairwise_temporal_distance(vehicles, TOL)
    rows.append(("11-vehicle all-pairs min separation",
                 *paired_median_us(lambda: pairwise_temporal_distance(vehicles, TOL), dense_pairs),
                 f"{np.abs(pw.upper[iu] - exact).max():.1e}",
                 f"{np.abs(sep_dense - exact).max():.1e}", "10^4 samples x 55 pairs", None))
    hits = pairwise_collisions(vehicles, E)[iu]
    rows.append((f"11-vehicle separation check (E={E:g} m)",
                 *paired_median_us(lambda: pairwise_collisions(vehicles, E), dense_pairs),
                 f"{int(hits.sum())} hits", f"{int((sep_dense < E).sum())} hits",
                 "10^4 samples x 55 pairs", None))

    # 5. collides when clear by a wide margin
    far = Sphere([200.0, 0.0, 0.0], 5.0)

    def dense_collides():
        return bool(np.sqrt(np.square(dense_samples(c10) - far.center[:, None]).sum(0)).min()
                    < far.radius + 1.0)

    assert collides(c10, far, 1.0) == dense_collides()
    rows.append(("collides, clear by a wide margin",
                 *paired_median_us(lambda: collides(c10, far, 1.0), dense_collides),
                 "exact", "sampled", "10^4 samples", 20.0))

    with tempfile.TemporaryDirectory() as cache_dir:
        compile_us = first_call_us(cache_dir)
        load_us = first_call_us(cache_dir)
    rows.append(("first calls, JIT compile (empty cache)", compile_us, None, "-", "-",
                 "all kernels, fresh process", None))
    rows.append(("first calls, load from numba cache", load_us, None, "-", "-",
                 "all kernels, fresh process", None))

    head = (f"{'operation':40s} {'ours us':>9s} {'dense us':>10s} {'ratio':>7s} "
            f"{'err ours':>10s} {'err dense':>10s} {'target us':>9s}  baseline")
    print(head)
    print("-" * len(head))
    for name, ours_us, base_us, e_ours, e_dense, baseline, target in rows:
        tgt = "-" if target is None else (f"{target:g} " + ("ok" if ours_us <= target else "MISS"))
        base = "-" if base_us is None else f"{base_us:.1f}"
        ratio = "-" if base_us is None else f"{base_us / ours_us:.1f}x"
        print(f"{name:40s} {ours_us:9.1f} {base:>10s} {ratio:>7s} "
              f"{e_ours:>10s} {e_dense:>10s} {tgt:>9s}  {baseline}")


if __name__ == "__main__":
    main()
