"""Latency of the `coopmav` command line against the floor it cannot go below (issue 16 item 2).

Each figure is the median wall time of --repeats fresh processes, the commands run round-robin
(so that a change of machine load hits every row alike), after one warm-up run of each (which
writes the bytecode caches and loads the planner's kernel cache into the page cache):

- `coopmav --help` (`python -m groundstation --help`) against its floor, a bare
  `python -c` that imports argparse and prints a parser's help;
- `coopmav plan` of the thesis's ch. 4 problem (`scenarios/ch4_single_integrator.yaml`)
  against `python -c "import numpy, scipy, casadi"` plus the solve time the plan reports
  (IPOPT's, summed over its starts and rounds); build and certify times are shown beside it,
  and, for reference, what numba's JIT costs a process (`JIT_FLOOR`): planning loads the
  kernels' ahead-of-time build (`planner.aot`, made by `python -m planner.jit`) without
  numba when it is fresh (the header says which build the plan used), else the JIT.

Targets: help ≤ 1.2 × its floor; plan ≤ 1.5 × (imports + solve), judged on the ratio of
medians; the ratio of minima is printed beside it (on a shared machine the least of the runs
is the least disturbed). The load average is printed before and after (the figures are only
comparable on an idle machine; the ratios are measured in the same run).

    .venv/bin/python bench/bench_cli.py [--repeats 7]
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "scenarios" / "ch4_single_integrator.yaml"
HELP_TARGET = 1.2
PLAN_TARGET = 1.5
#: What numba's JIT costs a process: its import and the first kernel loaded from its cache
#: (numba builds its CPU target then, whichever kernel it is, and that imports scipy.linalg
#: for BLAS). A plan on the JIT pays it; one on the ahead-of-time build does not.
JIT_FLOOR = ("import os; os.environ['COOPMAV_KERNELS'] = 'jit'; import numpy, scipy, casadi; "
             "from planner import bernstein_ops; bernstein_ops.split(numpy.ones((1, 3)), 0.5)")
#: The "time" row of `coopmav plan`'s summary table.
_TIMES = re.compile(r"build ([\d.]+) s, solve ([\d.]+) s, certify ([\d.]+) s")


def _run(argv: list[str], cwd: Path, env: dict[str, str]) -> tuple[float, str]:
    """(wall seconds, stdout) of one fresh process; raises if it fails."""
    start = time.perf_counter()
    proc = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} exited {proc.returncode}: {proc.stderr[-2000:]}")
    return wall, proc.stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=7, help="fresh processes per row (>= 5)")
    args = ap.parse_args()
    if args.repeats < 5:
        ap.error("--repeats must be >= 5")
    py = sys.executable
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["COLUMNS"] = "120"  # one table layout whatever the terminal
    with tempfile.TemporaryDirectory() as tmp:
        cwd = Path(tmp)
        commands = {
            "coopmav --help": [py, "-m", "groundstation", "--help"],
            "python -c pass": [py, "-c", "pass"],
            "python -c pass + argparse": [
                py, "-c", "import argparse; argparse.ArgumentParser(prog='x').print_help()"],
            "coopmav plan ch4": [py, "-m", "groundstation", "plan", str(MISSION),
                                 "-o", str(cwd / "plan.json"), "-q"],
            "import numpy, scipy, casadi": [py, "-c", "import numpy, scipy, casadi"],
            "+ numba, its 1st cached kernel": [py, "-c", JIT_FLOOR],
        }
        walls: dict[str, list[float]] = {name: [] for name in commands}
        times: list[tuple[float, float, float]] = []
        load_before = os.getloadavg()
        for k in range(args.repeats + 1):  # round 0 warms up and is not counted
            for name, argv in commands.items():
                wall, out = _run(argv, cwd, env)
                if k == 0:
                    continue
                walls[name].append(wall)
                if name == "coopmav plan ch4":
                    found = _TIMES.search(out)
                    if found is None:
                        raise RuntimeError(f"coopmav plan printed no time row:\n{out}")
                    times.append(tuple(float(x) for x in found.groups()))  # type: ignore[arg-type]
        load_after = os.getloadavg()

    probe = "from planner import kernels; print(kernels.backend())"
    build_used = _run([py, "-c", probe], ROOT, env)[1].strip()
    med = {name: statistics.median(w) for name, w in walls.items()}
    build, solve, certify = (statistics.median(t[i] for t in times) for i in range(3))
    print(f"coopmav CLI latency: median of {args.repeats} fresh processes per row "
          f"(round-robin), {os.cpu_count()} cores, load average "
          f"{load_before[0]:.2f} before, {load_after[0]:.2f} after; kernels: {build_used}")
    print(f"{'row':<40}{'median s':>10}{'min s':>9}{'max s':>9}")
    for name, w in walls.items():
        print(f"{name:<40}{med[name]:>10.3f}{min(w):>9.3f}{max(w):>9.3f}")
    for label, value in (("plan: build (reported)", build), ("plan: solve (reported)", solve),
                         ("plan: certify (reported)", certify)):
        print(f"{label:<40}{value:>10.3f}")
    lo = {name: min(w) for name, w in walls.items()}
    plan, base = "coopmav plan ch4", "import numpy, scipy, casadi"
    rows = [  # label, numerator row, denominator rows, reported seconds added, target
        ("coopmav --help / (pass + argparse)", "coopmav --help",
         ("python -c pass + argparse",), 0.0, HELP_TARGET),
        ("coopmav plan / (imports + solve)", plan, (base,), solve, PLAN_TARGET),
        ("coopmav plan / (imports + build + solve + certify)", plan, (base,),
         build + solve + certify, None),
        ("coopmav plan / (+ numba, kernel + solve + certify)", plan,
         ("+ numba, its 1st cached kernel",), solve + certify, None),
    ]
    print()
    print(f"{'ratio (of medians; of minima, less disturbed by load)':<56}{'median':>8}"
          f"{'min':>7}{'target':>8}  met")
    for label, num, den, extra, target in rows:
        r_med = med[num] / (sum(med[d] for d in den) + extra)
        r_min = lo[num] / (sum(lo[d] for d in den) + extra)
        verdict = "(for reference)" if target is None else (
            "yes" if r_med <= target else "NO")
        print(f"{label:<56}{r_med:>8.2f}{r_min:>7.2f}"
              f"{'-' if target is None else format(target, '.2f'):>8}  {verdict}")

if __name__ == "__main__":
    main()
