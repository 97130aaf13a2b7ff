"""Benchmark of the Bernstein toolbox: against brute-force dense sampling (issue 2), and
against the limits of each operation and BeBOT's algorithms (issue 16).

Prints, per operation, the median CPU time per call of ours and of a baseline run in the
same process, interleaved, the median of their ratio, both errors where they apply, and
the target with its status: "ok" when the target holds with at least 30 % headroom,
"tight" when it holds without, "MISS" otherwise. Headroom is taken on the quantity the
target bounds: a time (ours <= 0.7 x target), a speed ratio to the baseline (ours / base
<= 0.7 x target ratio), or, for the wrappers compared with their bare compiled kernel,
the overhead above the kernel (ours / kernel - 1 <= 0.7 x allowed overhead). Baselines:

- dense: 10^4 samples per curve (errors against a reference minimum, the tighter of our
  result at tol 1e-12 and a scipy refinement of the dense minimum);
- limit: the same work with nothing around it: `cpts @ B` with the basis B precomputed
  for evaluation; for the minimum-distance wrappers, the compiled kernel they call
  (`kernels.norm_search_one`, `norm_search`, `spatial_search`, through the same build's
  entry point, argument conversion included: in the ahead-of-time build that conversion,
  `kernels._checked`, is over a third of norm_search_one's time) on prepared arguments:
  the arrays the wrapper hands it (the curves' control points, the point, the other
  curve's control points flattened, the stacked fleet and its pair indices, the cached
  per-degree tables), built once before timing. The kernel row thus includes the search
  and what the kernels do besides it: forming a - b from the two polygons, evaluating
  both attained points, the time of tau; the wrapper row adds the wrapper's own work
  (input validation, the common interval, the flattened copy of b for
  temporal_distance, stacking the fleet, the result record or matrices);
- BeBOT: the algorithms of BeBOT's `polynomial/bernstein.py` (github.com/caslabuiowa/BeBOT)
  re-implemented here: its plain constructor (no checks), per-row compiled de Casteljau
  split (in place, without BeBOT's per-level allocations: a stronger baseline), per-row
  outer product times the cached product matrix.

The search loops are numba kernels (`planner._search_kernels`), served by `planner.kernels`
from their ahead-of-time build when it is fresh, else from numba's JIT (the header says
which; COOPMAV_KERNELS=jit forces the JIT): every timed function is called once before
timing, so JIT compilation is excluded from the medians, and the "limit" rows call the same
build's bare entry point. The last rows report the first calls instead, from fresh
subprocesses that make the first call of every kernel (`planner.jit.warm_up`) on the JIT
with an empty numba cache (compile), again with that cache filled (load), and from the
ahead-of-time build (`python -m planner.jit` makes it), wall and CPU time. The machine's
load average is printed with the table.
Run: python bench/bench_bernstein.py
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
import timeit
from dataclasses import dataclass
from math import comb, inf

import numpy as np
from numba import njit
from scipy.optimize import minimize
from scipy.spatial import cKDTree

from planner import aot, distance, extrema, kernels
from planner import bernstein_ops as ops
from planner.bernstein import Bernstein
from planner.distance import (
    Sphere,
    collides,
    curve_point_distance,
    pairwise_collisions,
    pairwise_temporal_distance,
    spatial_distance,
    temporal_distance,
)

DENSE = 10_000
TOL = 1e-6
HEADROOM = 0.3

#: Run in a fresh interpreter: the first call of every compiled kernel, timed (wall, CPU).
FIRST_CALLS = """
import time
from planner import jit
wall, cpu = time.perf_counter(), time.process_time()
jit.warm_up()
print(time.perf_counter() - wall, time.process_time() - cpu)
"""


@dataclass(frozen=True)
class Target:
    """What a row must meet: `us` a time per call, `ratio` ours / baseline at most this,
    `overhead` ours / baseline - 1 at most this (a wrapper against its kernel)."""

    kind: str
    value: float

    def describe(self) -> str:
        unit = {"us": " us", "ratio": "x base", "overhead": "x kernel"}[self.kind]
        value = 1.0 + self.value if self.kind == "overhead" else self.value
        return f"<= {value:g}{unit}"

    def status(self, ours: float, ratio: float) -> str:
        """Status of a row: ours (us per call) and the median ratio ours / baseline."""
        measured = {"us": ours, "ratio": ratio, "overhead": ratio - 1.0}[self.kind]
        if measured <= (1.0 - HEADROOM) * self.value:
            return "ok"
        return "tight" if measured <= self.value else "MISS"


# --- BeBOT's algorithms (re-implemented; see the module docstring) ----------------------


class BebotCurve:
    """BeBOT's Bernstein object as its base class builds it: fields set, nothing checked."""

    def __init__(self, cpts, t0=0.0, tf=1.0):
        self._curve = None
        self._tau = None
        self._t0 = float(t0)
        self._tf = float(tf)
        if cpts.ndim == 1:
            self._cpts = np.atleast_2d(cpts)
            self._dim, self._deg = 1, cpts.size - 1
        else:
            self._cpts = cpts
            self._dim, self._deg = cpts.shape[0], cpts.shape[1] - 1

    def split(self, t):
        """Per-row compiled de Casteljau split at time t, then two new objects."""
        left, right = [], []
        for row in self._cpts:
            lo, hi = _bebot_split_row(row, (t - self._t0) / (self._tf - self._t0))
            left.append(lo)
            right.append(hi)
        return (BebotCurve(np.array(left), self._t0, t),
                BebotCurve(np.array(right), t, self._tf))

    def mul(self, other):
        """Per-row product: the flattened outer product times the cached product matrix."""
        m, n = self._deg, other._deg
        coef = _BEBOT_PRODUCT.get((m, n))
        if coef is None:
            coef = _BEBOT_PRODUCT.setdefault((m, n), np.zeros(((m + 1) * (n + 1), m + n + 1)))
            for j in range(m + 1):
                for k in range(n + 1):
                    coef[j * (n + 1) + k, j + k] = comb(m, j) * comb(n, k) / comb(m + n, j + k)
        out = np.empty((self._dim, m + n + 1))
        for d in range(self._dim):
            out[d] = np.dot(np.outer(self._cpts[d], other._cpts[d]).reshape(1, -1), coef)
        return BebotCurve(out, self._t0, self._tf)


_BEBOT_PRODUCT: dict = {}


@njit(cache=False)
def _bebot_split_row(c, tau):
    """De Casteljau on one row: the first and last entries of every level."""
    n1 = c.size
    left, right, work = np.empty(n1), np.empty(n1), c.copy()
    for level in range(n1):
        left[level] = work[0]
        right[n1 - 1 - level] = work[n1 - 1 - level]
        for i in range(n1 - 1 - level):
            work[i] = (1.0 - tau) * work[i] + tau * work[i + 1]
    return left, right


def paired_median_us(ours, base, repeat: int = 21) -> tuple[float, float, float]:
    """(ours, base, ratio): median CPU time (us) per call of ours() and of base(), and the
    median over repeats of their ratio ours / base. Both are warmed up first (so JIT
    compilation is excluded) and their repeats interleaved, so that a pair sees the same
    machine load; CPU time of this process (`time.process_time`) rather than wall time,
    so that other processes' load on a shared machine weighs less. Inner loops are
    auto-scaled to about 40 ms."""
    samples = []
    for fn in (ours, base):
        fn()
        timer = timeit.Timer(fn, timer=time.process_time)
        samples.append((timer, max(1, timer.autorange()[0] // 5), []))
    for _ in range(repeat):
        for timer, number, out in samples:
            out.append(timer.timeit(number) / number)
    (_, _, mine), (_, _, theirs) = samples
    ratio = statistics.median(a / b for a, b in zip(mine, theirs, strict=True))
    return statistics.median(mine) * 1e6, statistics.median(theirs) * 1e6, ratio


def first_calls_s(cache_dir: str | None) -> tuple[float, float]:
    """(wall, CPU) seconds of the first call of every kernel in a fresh interpreter: on the
    JIT with its numba cache in cache_dir (empty: compile; filled: load from the cache), or
    from the ahead-of-time build when cache_dir is None."""
    env = dict(os.environ, COOPMAV_KERNELS="aot" if cache_dir is None else "jit")
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = cache_dir
    out = subprocess.run([sys.executable, "-c", FIRST_CALLS], env=env, check=True,
                         capture_output=True, text=True)
    wall, cpu = out.stdout.split()[-2:]
    return float(wall), float(cpu)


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


def limit_rows(rng: np.random.Generator) -> list[tuple]:
    """Rows against the limit of each operation and against BeBOT (issue 16)."""
    rows = []
    c10 = Bernstein(rng.normal(size=(3, 11)), 0.0, 10.0)
    o10 = Bernstein(rng.normal(size=(3, 11)), 0.0, 10.0)
    ts = np.linspace(0.0, 10.0, 1000)
    basis = ops.basis_rows(10, ts / 10.0)
    cpts = np.array(c10.cpts)
    err = np.abs(c10(ts) - cpts @ basis).max()
    rows.append(("evaluate 1000 pts, repeated times", *paired_median_us(
        lambda: c10(ts), lambda: cpts @ basis), f"{err:.1e}", "-",
        "limit: cpts @ B, B precomputed", Target("ratio", 2.0)))

    bb, bo = BebotCurve(np.array(c10.cpts), 0.0, 10.0), BebotCurve(np.array(o10.cpts), 0.0, 10.0)
    err = max(np.abs(c10.split(3.0)[k].cpts - bb.split(3.0)[k]._cpts).max() for k in (0, 1))
    rows.append(("split (N=10, 3-D)", *paired_median_us(
        lambda: c10.split(3.0), lambda: bb.split(3.0)), f"{err:.1e}", "-",
        "BeBOT: per-row compiled de Casteljau", Target("ratio", 1.0)))
    err = np.abs((c10 * o10).cpts - bb.mul(bo)._cpts).max()
    rows.append(("product (N=10 x 10, 3-D)", *paired_median_us(
        lambda: c10 * o10, lambda: bb.mul(bo)), f"{err:.1e}", "-",
        "BeBOT: per-row outer product @ matrix", Target("ratio", 1.0)))
    arr = np.array(c10.cpts)
    rows.append(("internal construction (_trusted)", *paired_median_us(
        lambda: Bernstein._trusted(arr, 0.0, 10.0), lambda: BebotCurve(arr, 0.0, 10.0)),
        "-", "-", "BeBOT: fields set, no checks", None))
    rows.append(("user construction (validated)", *paired_median_us(
        lambda: Bernstein(arr, 0.0, 10.0), lambda: BebotCurve(arr, 0.0, 10.0)),
        "-", "-", "BeBOT: fields set, no checks", None))

    # minimum-distance wrappers against their bare kernels on prepared arguments
    a = Bernstein(rng.normal(size=(3, 11)) * 4.0, 0.0, 10.0)
    b = Bernstein(rng.normal(size=(3, 11)) * 4.0 + 6.0, 0.0, 10.0)
    split_t, basis_t, seed = distance._spatial_tables(10)
    At, Bt = a.cpts, b.cpts
    rows.append(("spatial_distance (3-D, N=10)", *paired_median_us(
        lambda: spatial_distance(a, b, TOL),
        lambda: kernels.spatial_search(At, Bt, split_t, split_t, basis_t, seed, basis_t, seed,
                                       TOL, -inf)),
        "-", "-", "limit: kernels.spatial_search", Target("overhead", 0.3)))
    c5 = Bernstein(rng.normal(size=(2, 6)) * 5.0, 0.0, 10.0)
    p = np.array([1.0, 2.0])
    tables5 = extrema.norm_tables(5)
    rows.append(("curve_point_distance (2-D, N=5)", *paired_median_us(
        lambda: curve_point_distance(c5, p, TOL),
        lambda: kernels.norm_search_one(c5.cpts, p, 0.0, 10.0, TOL, 0.0, *tables5)),
        "-", "-", "limit: kernels.norm_search_one", Target("overhead", 0.3)))
    tables10 = extrema.norm_tables(10)
    b_flat = b.cpts.flatten()
    rows.append(("temporal_distance (3-D, N=10)", *paired_median_us(
        lambda: temporal_distance(a, b, TOL),
        lambda: kernels.norm_search_one(a.cpts, b_flat, 0.0, 10.0, TOL, 0.0, *tables10)),
        "-", "-", "limit: kernels.norm_search_one", Target("overhead", 0.3)))
    vehicles = fleet(rng)
    i, j = np.triu_indices(len(vehicles), 1)
    i.flags.writeable = j.flags.writeable = False
    stacked = np.stack([v.cpts for v in vehicles])
    stacked.flags.writeable = False
    tables8 = extrema.norm_tables(8)
    rows.append(("pairwise_temporal_distance (11 vehicles)", *paired_median_us(
        lambda: pairwise_temporal_distance(vehicles, TOL),
        lambda: kernels.norm_search(stacked, stacked, i, j, 0.0, 55.0, TOL, 0.0, *tables8)),
        "-", "-", "limit: kernels.norm_search, 55 pairs", Target("overhead", 0.3)))
    return rows


def dense_rows(rng: np.random.Generator) -> list[tuple]:
    """Rows against dense sampling (issue 2)."""
    rows = []

    # 1. evaluate 1000 points, N = 10, 3-D (baseline: de Casteljau point by point)
    c10 = Bernstein(rng.normal(size=(3, 11)), 0.0, 10.0)
    ts = np.linspace(0.0, 10.0, 1000)
    timing = paired_median_us(lambda: c10(ts), lambda: [c10.de_casteljau(t) for t in ts],
                              repeat=5)
    err = np.abs(c10(ts) - np.array([c10.de_casteljau(t) for t in ts]).T).max()
    rows.append(("evaluate 1000 pts (N=10, 3-D)", *timing, f"{err:.1e}", "-",
                 "de Casteljau per point", Target("us", 100.0)))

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
                 "10^4 samples", Target("us", 50.0)))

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
                 f"{d_dense - ref:.1e}", "10^4 x 10^4 samples, k-d tree", Target("us", 500.0)))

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
                 "exact", "sampled", "10^4 samples", Target("us", 20.0)))
    return rows


def print_table(rows: list[tuple]) -> None:
    head = (f"{'operation':42s} {'ours us':>9s} {'base us':>9s} {'ratio':>6s} "
            f"{'err ours':>9s} {'err base':>9s} {'target':>15s} {'status':>6s}  baseline")
    print(head)
    print("-" * len(head))
    for name, ours_us, base_us, ratio, e_ours, e_base, baseline, target in rows:
        tgt = "-" if target is None else target.describe()
        status = "-" if target is None else target.status(ours_us, ratio)
        print(f"{name:42s} {ours_us:9.1f} {base_us:9.1f} {ratio:6.3g} "
              f"{e_ours:>9s} {e_base:>9s} {tgt:>15s} {status:>6s}  {baseline}")


def main() -> None:
    load_before = os.getloadavg()[0]
    rng = np.random.default_rng(7)
    rows = dense_rows(rng) + limit_rows(rng)
    with tempfile.TemporaryDirectory() as cache_dir:
        cold = first_calls_s(cache_dir)
        warm = first_calls_s(cache_dir)
    firsts = [("JIT, compile (empty numba cache)", cold), ("JIT, load from the numba cache", warm)]
    if aot.find() is not None:
        firsts.append(("ahead-of-time build", first_calls_s(None)))
    load_after = os.getloadavg()[0]
    print(f"load average (1 min) {load_before:.2f} before, {load_after:.2f} after; "
          f"{os.cpu_count()} CPUs; kernels: {kernels.backend()}; us: median CPU time per call; "
          "ratio: median of ours / base over interleaved repeats")
    print_table(rows)
    for label, (wall, cpu) in firsts:
        print(f"first calls of every kernel, {label + ':':34s} {wall:6.2f} s wall, "
              f"{cpu:6.2f} s CPU (fresh process, planner.jit.warm_up)")


if __name__ == "__main__":
    main()
