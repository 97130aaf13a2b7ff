"""Planner benchmark: prints tables (not a test).

1. Every scenario: median of 3 cold plans (build + IPOPT, certification timed separately),
   the starts the default solves (`solver.starts`, `planner.guess`), IPOPT iterations,
   variables/constraints, t_f, certified minimum margins; then the best of 8 diverse
   starts (`guess.starts(mission, 8)`: roadmap classes and bent lines) with its time and
   how far the default t_f is above it (issue 12: <= 1 %); beside it the LGL
   pseudospectral baseline (same problem, constraints at nodes only): its time and its
   true worst violation measured on the continuous interpolant.
2. ch4 quality: Bernstein t_f for N = 5, 8, 12, 20 against the straight-line bound.
3. Spatial separation by sub-square hyperplanes vs by the minimum distance inside the
   NLP (thesis sec. 3.4, `solver.spatial_method`): five_unicycles_spatial N = 5, 20, 40
   and v_formation_11 spatial; separation constraints, t_f, CPU and wall time, and the
   CPU ratio min_distance / hyperplanes of the same row (same process). N = 40 needs
   minutes; --quick skips it.
4. Circle-swap scaling, n = 2, 4, 8, 16, 32 at N = 8 (and 100 with --big).
With --big the scenario table also has five_unicycles_spatial at N = 40 (issue: certified).
Times on this shared 2-core machine depend on others' load: CPU seconds and the ratios
are the figures to compare; the load average is printed with each table.

Targets (issue 3): ch4 (N = 5) <= 0.1 s, cluttered_3 <= 1 s, square_swap_8 <= 1 s,
v_formation_11 <= 3 s, 32-vehicle swap <= 60 s, 100-vehicle joint solve <= 10 min;
five_unicycles_spatial at N = 40 <= 60 s (ours). Issue 12: ch4 N = 5 <= 65.3 s certified.
Usage: python bench/bench_planner.py [--quick] [--big] [--only scenarios|ch4|spatial|scaling]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from planner.flat import plan_mission  # noqa: E402
from planner.mission import load_mission, mission_from_dict  # noqa: E402
from planner.pseudospectral import continuous_violations, solve_pseudospectral  # noqa: E402
from scenarios.generate import circle_swap  # noqa: E402

SCEN = ROOT / "scenarios"
TARGETS = {"ch4_single_integrator": 0.1, "cluttered_3": 1.0, "square_swap_8": 1.0,
           "v_formation_11": 3.0, "v_formation_11 (spatial)": 3.0,
           "five_unicycles_spatial (N = 40)": 60.0}
PS_NODES = 20
#: Diverse starts of the "best of" column (issue 12).
BEST_OF = 8


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.1f} {five:.1f} {fifteen:.1f} (2 cores)"


def with_solver(m, **changes):
    return dataclasses.replace(m, solver=dataclasses.replace(m.solver, **changes))


def variant(name: str, **changes):
    m = load_mission(SCEN / f"{name.split()[0]}.yaml")
    for field, value in changes.items():
        m = dataclasses.replace(m, **{field: value})
    return m


def scenarios(big: bool):
    yield "ch4_single_integrator", variant("ch4_single_integrator")
    yield "five_unicycles_temporal", variant("five_unicycles_temporal")
    yield "five_unicycles_spatial", variant("five_unicycles_spatial")
    if big:
        yield "five_unicycles_spatial (N = 40)", variant("five_unicycles_spatial", order=40)
    yield "v_formation_11", variant("v_formation_11")
    m = variant("v_formation_11")
    yield "v_formation_11 (spatial)", dataclasses.replace(
        m, separation=dataclasses.replace(m.separation, kind="spatial"))
    yield "square_swap_8", variant("square_swap_8")
    yield "cluttered_3", variant("cluttered_3")
    yield "warehouse_3", variant("warehouse_3")  # polytopes: no PS baseline


def timed_plans(m, reps: int):
    runs = []
    for _ in range(reps):
        t0 = time.perf_counter()
        plan = plan_mission(m)
        total = time.perf_counter() - t0
        runs.append((total - plan.certify_time_s, plan))
    runs.sort(key=lambda r: r[0])
    return runs[len(runs) // 2]


def margin(plan, kinds) -> str:
    certs = [c for c in plan.certificates if c.kind in kinds]
    return f"{min(c.margin for c in certs):+.3g}" if certs else "-"


def scenario_table(console: Console, reps: int, big: bool) -> None:
    table = Table(title=f"Bernstein planner vs LGL pseudospectral ({PS_NODES} nodes), "
                        f"median of {reps}; best of {BEST_OF} starts; {load()}")
    for col in ("scenario", "solve s", "target", "cert s", "starts", "iter", "vars/cons",
                "t_f s", "certified", "sep margin m", "obst margin m",
                f"best of {BEST_OF} t_f", f"best of {BEST_OF} s", "default above best",
                "PS s", "PS t_f", "PS true viol m"):
        table.add_column(col, justify="right" if col != "scenario" else "left")
    for name, m in scenarios(big):
        solve, plan = timed_plans(m, reps)
        st = plan.solver
        target = TARGETS.get(name)
        t0 = time.perf_counter()
        best = plan_mission(with_solver(m, starts=BEST_OF))
        best_s = time.perf_counter() - t0 - best.certify_time_s
        above = (plan.t_final / best.t_final - 1.0) * 100.0
        try:
            ps = solve_pseudospectral(m, PS_NODES)
            viol = continuous_violations(m, ps)
            ps_cols = (f"{ps.stats.solve_time_s + ps.stats.build_time_s:.3f}",
                       f"{ps.t_final:.2f}", f"{max(viol.values()):.3g}")
        except ValueError as exc:  # the baseline does not transcribe this mission
            ps_cols = ("-", "-", "n/a: " + str(exc).split(": ", 1)[-1][:28])
        table.add_row(
            name, f"{solve:.3f}", f"{target:g}" if target else "-", f"{plan.certify_time_s:.3f}",
            str(st["starts"]), str(st["iterations"]),
            f"{st['n_variables']}/{st['n_constraints']}",
            f"{plan.t_final:.3f}", "yes" if plan.certified else "NO",
            margin(plan, ("temporal", "spatial")), margin(plan, ("obstacle",)),
            f"{best.t_final:.3f}" + ("" if best.certified else " (NO)"),
            f"{best_s:.2f} ({best.solver['starts']})", f"{above:+.2f} %", *ps_cols)
    console.print(table)


def ch4_table(console: Console) -> None:
    base = variant("ch4_single_integrator")
    bound = math.dist(base.vehicles[0].start, base.vehicles[0].goal) / base.limits.v_max
    table = Table(title=f"ch4 single integrator: t_f vs N (straight-line bound {bound:.2f} s)")
    for col in ("method", "N / nodes", "t_f s", "time s", "certified / true clearance viol m"):
        table.add_column(col, justify="right")
    prev = None
    for N in (5, 8, 12, 20):
        t0 = time.perf_counter()
        plan = plan_mission(dataclasses.replace(base, order=N), warm_start=prev)
        table.add_row("Bernstein", str(N), f"{plan.t_final:.3f}",
                      f"{time.perf_counter() - t0:.3f}", "yes" if plan.certified else "NO")
        prev = plan
    for nodes in (5, 20, 100):
        ps = solve_pseudospectral(base, nodes)
        viol = continuous_violations(base, ps)["obstacle"]
        table.add_row("LGL PS", str(nodes), f"{ps.t_final:.3f}",
                      f"{ps.stats.solve_time_s + ps.stats.build_time_s:.3f}", f"{viol:.3g}")
    console.print(table)


def spatial_table(console: Console, quick: bool) -> None:
    table = Table(title="spatial separation: sub-square hyperplanes vs minimum distance in the "
                        f"NLP (thesis sec. 3.4); {load()}")
    for col in ("mission", "N", "method", "sep cons", "all cons", "iter", "t_f s",
                "certified", "sep margin m", "wall s", "CPU s", "CPU vs hyperplanes"):
        table.add_column(col, justify="right" if col not in ("mission", "method") else "left")
    five = variant("five_unicycles_spatial")
    v11 = variant("v_formation_11")
    v11 = dataclasses.replace(v11, separation=dataclasses.replace(v11.separation, kind="spatial"))
    rows = [("five_unicycles_spatial", five, N) for N in ((5, 20) if quick else (5, 20, 40))]
    rows.append(("v_formation_11 (spatial)", v11, v11.order))
    for name, base, N in rows:
        cpu_planes = None
        for method in ("hyperplanes", "min_distance"):
            m = with_solver(dataclasses.replace(base, order=N), spatial_method=method)
            wall0, cpu0 = time.perf_counter(), time.process_time()
            plan = plan_mission(m)
            wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
            cpu_planes = cpu if cpu_planes is None else cpu_planes
            st = plan.solver
            table.add_row(name, str(N), method, str(st["n_separation_constraints"]),
                          str(st["n_constraints"]), str(st["iterations"]),
                          f"{plan.t_final:.3f}", "yes" if plan.certified else "NO",
                          margin(plan, ("spatial",)), f"{wall:.2f}", f"{cpu:.2f}",
                          f"{cpu / cpu_planes:.2f}")
            console.print(f"  {name} N = {N} {method}: {wall:.1f} s", highlight=False)
    console.print(table)


def scaling_table(console: Console, sizes) -> None:
    table = Table(title="circle swap scaling (N = 8, temporal E = 1 m, simultaneous arrival)")
    for col in ("n", "pairs kept", "vars/cons", "rounds", "iter", "build s", "IPOPT s",
                "cert s", "total s", "t_f s", "certified", "sep margin m"):
        table.add_column(col, justify="right")
    for n in sizes:
        m = mission_from_dict(circle_swap(n))
        t0 = time.perf_counter()
        plan = plan_mission(m)
        total = time.perf_counter() - t0
        st = plan.solver
        table.add_row(str(n), f"{st['n_pairs']}/{n * (n - 1) // 2}",
                      f"{st['n_variables']}/{st['n_constraints']}", str(st["rounds"]),
                      str(st["iterations"]), f"{st['build_time_s']:.2f}",
                      f"{st['solve_time_s']:.2f}", f"{plan.certify_time_s:.2f}", f"{total:.2f}",
                      f"{plan.t_final:.3f}", "yes" if plan.certified else "NO",
                      margin(plan, ("temporal",)))
        console.print(f"  circle swap n = {n}: {total:.1f} s", highlight=False)
    console.print(table)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help="1 repetition, scaling up to n = 8, no N = 40 spatial rows")
    ap.add_argument("--big", action="store_true",
                    help="add the 100-vehicle swap and the N = 40 spatial row")
    ap.add_argument("--only", choices=("scenarios", "ch4", "spatial", "scaling"),
                    help="print only this table")
    ap.add_argument("--scaling-only", type=int, nargs="+", metavar="N",
                    help="only the circle-swap scaling table, for these fleet sizes")
    args = ap.parse_args()
    console = Console(highlight=False, width=260)
    if args.scaling_only:
        scaling_table(console, args.scaling_only)
        return 0
    if args.only in (None, "scenarios"):
        scenario_table(console, 1 if args.quick else 3, args.big)
    if args.only in (None, "ch4"):
        ch4_table(console)
    if args.only in (None, "spatial"):
        spatial_table(console, args.quick)
    if args.only in (None, "scaling"):
        sizes = [2, 4, 8] if args.quick else [2, 4, 8, 16, 32]
        scaling_table(console, sizes + ([100] if args.big else []))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
