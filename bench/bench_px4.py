"""The mock against real PX4 SITL on the same missions (issue 11): what a result on the mock
predicts for PX4.

Missions: the PX4 crossing (`scenarios/px4_crossing_4.yaml`: 6 m circle, antipodes through
the centre at 3 m, E = 1.5 m) with 1 vehicle (id 1 alone), 2 (ids 1 and 3, head-on) and all 4.
Each is planned once (`coopmav plan`) and the same plan.json is flown with `coopmav fly`
on the bundled mock (`--sim`, vehicles spawned at the plan starts) and on a PX4 SITL fleet
(`tests/px4_sitl.py`: its own network namespace, PX4 homes at the plan starts). Printed per
mission and target: max and median ‖e_p‖ = ‖p_d − p̂‖ while tracking (worst and best
vehicle), flown min separation (from the estimates) vs E, arrival spread, max coordination
error after convergence, loop rate and p99 jitter, and the estimate's inconsistency
‖v̂ − d/dt p̂‖ rms (p̂, v̂ as reported; the VT law's velocity feedback meets it as a
force); then the ratio mock / PX4 of each. Needs the PX4 SITL (`$COOPMAV_PX4_SITL`) and root.

The mock flies each mission once per `--mock-seeds` seed (`coopmav fly --sim --seed`): its
estimate errors are a random process (`sitl_mock.estimate`), as EKF2's are, and a maximum
over one vehicle's few seconds of tracking is one draw of it — on the 1-vehicle crossing
0.12–0.18 m over seeds 0–5, while three PX4 flights gave 0.11–0.19 m. So PX4 too flies
each mission several times (`--px4-flights`, one fleet booted per mission, rebooted at the
plan starts between flights as the tests do: `Px4Fleet.idle`), and both columns are the
median over their runs (the range beside it); the ratio is median / median.

    .venv/bin/python bench/bench_px4.py [--missions 1 2 4] [--out out/bench_px4]
                                        [--speed 1.0]   # PX4 and mission clock speed
                                        [--mock-seeds 0 1 2 3 4] [--px4-flights 3]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the PX4 SITL fleet of the test suite

from px4_sitl import Px4Fleet, coopmav_script, locate_launcher, unavailable_reason  # noqa: E402

from groundstation.report import load_vehicle  # noqa: E402

CROSSING = ROOT / "scenarios" / "px4_crossing_4.yaml"
MISSIONS = {1: (1,), 2: (1, 3), 4: (1, 2, 3, 4)}
OWN_NETNS = ["unshare", "--net", "sh", "-c", 'ip link set lo up && exec "$@"', "sh"]
"""Prefix that runs a command in a new network namespace with only its loopback up."""


def mission_file(ids: tuple[int, ...], out: Path) -> Path:
    """The crossing with only vehicles `ids` (renumbered 1..n: PX4 sysids are 1..n)."""
    data = yaml.safe_load(CROSSING.read_text())
    chosen = [v for v in data["vehicles"] if v["id"] in ids]
    for k, v in enumerate(chosen):
        v["id"] = k + 1
    data["vehicles"] = chosen
    data["name"] = f"{data['name']}_{len(ids)}of4"
    if len(chosen) == 1:
        data["separation"] = {"kind": "none"}
    path = out / f"{data['name']}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def coopmav(args: list[str], env: dict, prefix: list[str] = ()) -> None:
    r = subprocess.run([*prefix, str(coopmav_script()), *args], cwd=ROOT, env=env, text=True,
                       capture_output=True, check=False)
    if r.returncode not in (0, 1):
        raise RuntimeError(f"coopmav {args[0]}: {r.stdout[-2000:]} {r.stderr[-2000:]}")


def metrics(run: Path) -> dict:
    s = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() \
        else {}
    ids = json.loads((run / "run.json").read_text())["vehicle_ids"]
    e_max, e_med, incons = [], [], []
    for vid in ids:
        c = load_vehicle(run, vid).cycles
        track = (c["phase"] == "track") & ~c["hold"].astype(bool)
        e = np.linalg.norm(c["e_p_enu"][track], axis=1)
        e_max.append(e.max())
        e_med.append(np.median(e))
        fly = np.isin(c["phase"], ("transit", "track", "hold"))
        t, p, v = c["t"][fly], c["p_enu"][fly], c["v_enu"][fly]
        new = np.flatnonzero(np.any(np.diff(p, axis=0) != 0, axis=1)) + 1  # fresh samples
        t, p, v = t[new], p[new], v[new]
        w = 10  # 0.2 s at 50 Hz: d/dt p̂ by central differences over the window
        dp = (p[2 * w:] - p[:-2 * w]) / (t[2 * w:] - t[:-2 * w])[:, None]
        incons.append(np.sqrt(np.mean(np.sum((v[w:-w] - dp) ** 2, axis=1))))
    return {"e_max_worst": max(e_max), "e_max_best": min(e_max), "e_med": float(np.median(e_med)),
            "sep": s.get("min_separation_m"), "E": s.get("separation_required_m"),
            "spread": s.get("arrival_spread_s"), "coord": s.get("max_coordination_error"),
            "rate": s.get("loop_rate_hz"), "jitter": s.get("loop_jitter_p99_s"),
            "incons": float(np.mean(incons))}


def runs(n: int, args: argparse.Namespace, out: Path) -> dict[str, list[Path]]:
    """The run directories of mission `n`, per target: one per mock seed, one per PX4
    flight."""
    return {"mock": [out / f"mock_{n}_seed{seed}" for seed in args.mock_seeds],
            "px4": [out / f"px4_{n}_flight{k}" for k in range(args.px4_flights)]}


def fly(n: int, args: argparse.Namespace, out: Path, env: dict, speed: list[str]) -> None:
    """Plan mission `n` and fly it on the mock (once per seed) and on a PX4 SITL fleet
    (`--px4-flights` times, every flight from the plan starts)."""
    mission = mission_file(MISSIONS[n], out)
    plan = out / f"plan_{n}.json"
    coopmav(["plan", str(mission), "-o", str(plan), "-q"], env)
    fly_args = ["fly", str(mission), "--plan", str(plan), "--no-live", *speed]
    dirs = runs(n, args, out)
    for seed, run in zip(args.mock_seeds, dirs["mock"], strict=True):
        # The mock binds PX4's ports (14540 + i): a network namespace of its own keeps it
        # clear of anyone else's fleet on the machine.
        coopmav([*fly_args, "--sim", "--seed", str(seed), "--out", str(run)], env,
                prefix=OWN_NETNS)
    starts = [v["start"][:2] for v in yaml.safe_load(mission.read_text())["vehicles"]]
    with Px4Fleet(locate_launcher(), starts, out / f"px4_logs_{n}",
                  speed_factor=args.speed) as fleet:
        for run in dirs["px4"]:
            fleet.idle(at_homes=True)  # the last flight left each vehicle at its goal
            coopmav([*fly_args, *[a for u in fleet.urls for a in ("--connect", u)],
                     "--out", str(run)], fleet.client_env(), prefix=fleet.exec([]))


def fmt(x, spec=".3f") -> str:
    return "—" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--missions", type=int, nargs="+", default=[1, 2, 4], choices=MISSIONS)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--speed", type=float, default=1.0, help="PX4 / mission clock speed (1)")
    ap.add_argument("--report", action="store_true",
                    help="fly nothing: print the table of the runs already in --out")
    ap.add_argument("--mock-seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4],
                    help="seeds the mock flies each mission with (0 1 2 3 4)")
    ap.add_argument("--px4-flights", type=int, default=3,
                    help="flights of each mission on PX4 (3)")
    args = ap.parse_args()
    if args.px4_flights < 1:
        ap.error("--px4-flights: at least 1")
    reason = None if args.report else unavailable_reason()
    if reason:
        print(f"bench_px4: skipped: {reason}")
        return 0
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_px4-"))
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    speed = ["--speed-factor", f"{args.speed:g}"]
    rows = []
    for n in args.missions:
        if not args.report:
            fly(n, args, out, env, speed)
        rows.append((n, {target: [metrics(run) for run in dirs]
                         for target, dirs in runs(n, args, out).items()}))
    load = os.getloadavg()
    print(f"mock vs PX4 SITL (runs in {out}; load average {load[0]:.1f} {load[1]:.1f} "
          f"{load[2]:.1f} on {os.cpu_count()} cores, speed {args.speed:g}; mock: median over "
          f"seeds {' '.join(map(str, args.mock_seeds))}, PX4: median over "
          f"{args.px4_flights} flights)")
    keys = [("e_max_worst", "max ‖e_p‖ worst vehicle (m)"), ("e_max_best", "… best (m)"),
            ("e_med", "median ‖e_p‖ (m)"), ("sep", "min separation (m)"),
            ("spread", "arrival spread (s)"), ("coord", "max coordination error (s)"),
            ("rate", "loop rate (Hz)"), ("jitter", "loop jitter p99 (s)"),
            ("incons", "‖v̂ − d/dt p̂‖ rms (m/s)")]
    print("| vehicles | figure | mock | mock over seeds | PX4 | PX4 over flights "
          "| mock / PX4 |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for n, targets in rows:
        for key, label in keys:
            cells, medians = [], []
            for target in ("mock", "px4"):
                values = [m[key] for m in targets[target] if m[key] is not None]
                medians.append(float(np.median(values)) if values else None)
                cells += [fmt(medians[-1]),
                          f"{fmt(min(values))}–{fmt(max(values))}" if values else "—"]
            a, b = medians
            ratio = a / b if a is not None and b not in (None, 0) else None
            E = targets["px4"][0]["E"]
            note = f" (E = {E:g} m)" if key == "sep" and E else ""
            print(f"| {n} | {label}{note} | {' | '.join(cells)} | {fmt(ratio, '.2f')} |")
    return 0


if __name__ == "__main__":
    t0 = time.monotonic()
    code = main()
    print(f"bench_px4: {time.monotonic() - t0:.0f} s")
    sys.exit(code)
