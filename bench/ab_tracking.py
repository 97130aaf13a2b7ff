"""A/B table of flown tracking from run directories (e.g. PX4 SIH flights of
tests/test_px4_sitl.py kept with ``--basetemp``): per vehicle track, the mean vertical error
e_z (whole track and its last 3.5 s), max and rms ‖e_p‖, and the last hover thrust the agent
applied (its "hover" events, `AgentConfig.estimate_hover_thrust`); per arm the medians, and
with two arms Mann–Whitney p-values.

    python bench/ab_tracking.py off=/var/tmp/runA1 off=/var/tmp/runA2 on=/var/tmp/runB1

Every ``vehicle_<id>.jsonl`` below a directory is one track (``*current*`` links skipped).
Print the machine's load next to the figures (`uptime`) when you quote them.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import numpy as np

from groundstation.report import load_vehicle
from offboard.cycle_log import read_cycle_log

LATE_S = 3.5  # the end of the track: where an on-line hover thrust estimate has settled
_HOVER = re.compile(r"hover thrust ([0-9.]+)")


def track_figures(run: Path, vid: int) -> dict[str, float]:
    cycles = load_vehicle(run, vid).cycles
    track = (cycles["phase"] == "track") & ~cycles["hold"].astype(bool)
    t, e = cycles["t"][track], cycles["e_p_enu"][track]
    norm = np.linalg.norm(e, axis=1)
    late = t >= t[-1] - LATE_S
    _, events = read_cycle_log(run / f"vehicle_{vid}.jsonl")
    hover = [float(m.group(1)) for ev in events if ev["event"] == "hover"
             and (m := _HOVER.search(ev["detail"]))]
    return {"ez_mm": 1e3 * float(e[:, 2].mean()), "ez_late_mm": 1e3 * float(e[late, 2].mean()),
            "max_m": float(norm.max()), "rms_m": float(np.sqrt((norm ** 2).mean())),
            "hover": hover[-1] if hover else float("nan")}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("arms", nargs="+", metavar="ARM=DIR")
    args = ap.parse_args(argv)
    arms: dict[str, list[dict[str, float]]] = {}
    for spec in args.arms:
        arm, _, root = spec.partition("=")
        for path in sorted(Path(root).glob("**/vehicle_*.jsonl")):
            if "current" in str(path.parent):
                continue
            vid = int(path.stem.split("_")[1])
            row = track_figures(path.parent, vid)
            arms.setdefault(arm, []).append(row)
            print(f"{arm:10s} {str(path.parent)[-40:]:40s} v{vid} "
                  + " ".join(f"{k} {v:.4g}" for k, v in row.items()))
    print()
    for arm, rows in arms.items():
        col = {k: np.array([r[k] for r in rows]) for k in rows[0]}
        hover = col["hover"][np.isfinite(col["hover"])]
        applied = f"{hover.min():.4f}–{hover.max():.4f}" if hover.size else "MPC_THR_HOVER"
        print(f"{arm}: n={len(rows)} e_z mean {col['ez_mm'].mean():+.1f} mm, last {LATE_S:g} s "
              f"{col['ez_late_mm'].mean():+.1f} mm | max ‖e_p‖ median "
              f"{np.median(col['max_m']):.3f} worst {col['max_m'].max():.3f} m | rms ‖e_p‖ "
              f"median {np.median(col['rms_m']):.3f} m | hover applied {applied}")
    if len(arms) == 2:
        from scipy.stats import mannwhitneyu

        (a, rows_a), (b, rows_b) = arms.items()
        for k in ("ez_mm", "ez_late_mm", "max_m", "rms_m"):
            x, y = [r[k] for r in rows_a], [r[k] for r in rows_b]
            print(f"  {k}: Mann–Whitney p = {mannwhitneyu(x, y).pvalue:.3f} ({a} median "
                  f"{np.median(x):.4g}, {b} median {np.median(y):.4g})")


if __name__ == "__main__":
    main()
