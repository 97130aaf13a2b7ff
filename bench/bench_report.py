"""What the run report's figures cost (`groundstation.report`): per PNG and per report, this
tree against a baseline revision's `groundstation/report.py`, in the same process.

Every flight ends in `build_report`, whose seven PNGs took ~2 s of the ~3 s report on this
2-core machine. The bench writes two runs: the chapter 6 mission (`square_swap_8`: 8
vehicles) closed loop in process (`groundstation.simulate`, deterministic), and the same
run's logs stretched to a long flight (`--long-s`, the cycles and γ records repeated
end to end at the run's rate: a real flight of minutes), then rebuilds each run's report
`--repeats` times with this tree's module and the baseline's (`git show REV:groundstation/
report.py`, loaded as a module of its own; default: the last commit before the figures
were made cheaper), interleaved so that a change of machine load hits both alike. The time
of one PNG is measured between consecutive PNG writes (the first from the start of the
figures), so it includes building the figure. Prints per PNG and for the whole report the
median ms of each and the ratio new / baseline, with the machine's load average before and
after.

    .venv/bin/python bench/bench_report.py [--repeats 5] [--baseline REV] [--long-s 180]
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType

import numpy as np

import scenarios
from groundstation import report
from groundstation.simulate import simulate_plan, write_run
from planner.mission import load_mission
from planner.solve import plan as plan_mission

ROOT = Path(__file__).resolve().parents[1]
#: The report's figures before they were drawn once each on an Agg canvas.
BASELINE = "45f9678"


def baseline_module(rev: str) -> ModuleType:
    """`groundstation/report.py` as it was at `rev`, imported as a module of its own."""
    source = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:groundstation/report.py"],
                            capture_output=True, text=True, check=True).stdout
    path = Path(tempfile.mkdtemp(prefix="bench-report-")) / "report_baseline.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("report_baseline", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def stretch(run_dir: Path, out: Path, seconds: float) -> Path:
    """A copy of run_dir whose cycle logs and γ histories repeat end to end (each copy
    shifted by the span of the one before, one control period apart) until they span
    `seconds`: a long flight with the short one's shapes."""
    shutil.copytree(run_dir, out)
    info = json.loads((run_dir / "run.json").read_text())
    dt = 1.0 / float(info["rate_hz"])
    for pattern in ("vehicle_*.jsonl", "gamma_*.jsonl"):
        for path in run_dir.glob(pattern):
            rows = [json.loads(line) for line in path.read_text().splitlines() if line]
            cycles = [r for r in rows if r.get("kind") != "event"]
            t = [r["t"] for r in cycles]
            span = max(t) - min(t) + dt
            copies = max(1, int(np.ceil(seconds / span)))
            lines = []
            for k in range(copies):
                for r in rows:
                    if r.get("kind") == "event" and k > 0:
                        continue  # phases and stops once, from the first copy
                    lines.append(json.dumps({**r, "t": r["t"] + k * span}))
            (out / path.name).write_text("\n".join(lines) + "\n")
    return out


def timed_report(module: ModuleType, run_dir: Path) -> dict[str, float]:
    """Seconds of each PNG (between consecutive writes) and of the whole report."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    marks: list[tuple[str, float]] = []
    print_png = FigureCanvasAgg.print_png

    @functools.wraps(print_png)  # print_figure passes only what its signature takes
    def marked(self, filename, *args, **kwargs):
        result = print_png(self, filename, *args, **kwargs)
        marks.append((Path(filename).name, time.perf_counter()))
        return result

    figures = module._figures

    def timed_figures(*args, **kwargs):
        marks.append(("", time.perf_counter()))
        return figures(*args, **kwargs)

    FigureCanvasAgg.print_png = marked  # type: ignore[method-assign]
    module._figures = timed_figures  # type: ignore[attr-defined]
    try:
        start = time.perf_counter()
        module.build_report(run_dir)
        total = time.perf_counter() - start
    finally:
        FigureCanvasAgg.print_png = print_png  # type: ignore[method-assign]
        module._figures = figures  # type: ignore[attr-defined]
    out = {name: t - marks[k][1] for k, (name, t) in enumerate(marks[1:])}
    out["figures (7 PNGs)"] = marks[-1][1] - marks[0][1]
    out["whole report"] = total
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--baseline", default=BASELINE, help=f"git revision ({BASELINE})")
    ap.add_argument("--long-s", type=float, default=180.0,
                    help="span of the stretched run, s (180)")
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    old = baseline_module(args.baseline)
    with tempfile.TemporaryDirectory(prefix="bench-report-") as tmp:
        short = write_run(simulate_plan(plan_mission(load_mission(
            scenarios.path("square_swap_8")))), Path(tmp) / "short")
        runs = {"square_swap_8": short,
                f"stretched to {args.long_s:g} s": stretch(short, Path(tmp) / "long",
                                                           args.long_s)}
        load_before = os.getloadavg()
        rows: dict[tuple[str, str, str], list[float]] = {}
        for name, run_dir in runs.items():
            for module in (old, report):  # warm-up: imports, font cache, first figures
                timed_report(module, run_dir)
            for _ in range(args.repeats):
                for label, module in (("baseline", old), ("new", report)):
                    for png, seconds in timed_report(module, run_dir).items():
                        rows.setdefault((name, png, label), []).append(seconds)
        load_after = os.getloadavg()
    print(f"report figures: median of {args.repeats} reports per row (baseline {args.baseline} "
          f"and this tree interleaved), {os.cpu_count()} cores, load average "
          f"{load_before[0]:.2f} before, {load_after[0]:.2f} after")
    print(f"{'run':<24}{'figure':<26}{'baseline ms':>12}{'new ms':>9}{'new/base':>10}")
    for name in runs:
        pngs = dict.fromkeys(png for (run, png, _) in rows if run == name)
        for png in pngs:
            base = statistics.median(rows[(name, png, "baseline")]) * 1e3
            new = statistics.median(rows[(name, png, "new")]) * 1e3
            print(f"{name:<24}{png:<26}{base:>12.0f}{new:>9.0f}{new / base:>10.2f}")


if __name__ == "__main__":
    sys.exit(main())
