"""A coordinated mission through the library API (copy and adapt; no CLI involved).

Two multirotors swap ends of a 12 m line at 3 m altitude with 1.5 m temporal separation:
plan with the Bernstein planner (certified whole-curve constraints), fly it closed loop in
process (dynamics + VT law + γ consensus), and, with --fly, fly it over MAVLink on the
bundled mock PX4 fleet. Writes a report (report.md, PNGs, summary.json) per run.

    python examples/mission_api.py --out out/example [--fly] [--speed-factor 2]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from groundstation.fly import FlyConfig, fly_sim
from groundstation.report import build_report
from groundstation.simulate import SimConfig, simulate_plan, write_run
from planner.flat import plan_mission
from planner.mission import mission_from_dict

MISSION = {
    "name": "api_swap_2",
    "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0},
    "dynamics": {"model": "multirotor"},
    "limits": {"v_max": 3.0, "a_max": 2.0},
    "altitude": 3.0,
    "order": 7,
    "separation": {"kind": "temporal", "distance": 1.5},
    "vehicles": [
        {"id": 1, "start": [-6.0, 0.0], "goal": [6.0, 0.0],
         "start_velocity": [0, 0, 0], "goal_velocity": [0, 0, 0]},
        {"id": 2, "start": [6.0, 0.0], "goal": [-6.0, 0.0],
         "start_velocity": [0, 0, 0], "goal_velocity": [0, 0, 0]},
    ],
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out/example"))
    ap.add_argument("--fly", action="store_true", help="also fly it on the mock fleet")
    ap.add_argument("--speed-factor", type=float, default=1.0)
    args = ap.parse_args()

    plan = plan_mission(mission_from_dict(MISSION))
    if not plan.certified:
        raise SystemExit(f"plan not certified: {plan.failures()[0]}")
    print(f"planned: t_f = {plan.t_final:.2f} s, certified")

    # 1) in process: deterministic, fast; here with 30 % γ packet loss and a late vehicle.
    result = simulate_plan(plan, SimConfig(loss_probability=0.3, late_start_s={2: 1.0}))
    write_run(result, args.out / "simulate")
    s = build_report(args.out / "simulate")
    print(f"simulate: arrival spread {s['arrival_spread_s']:.3f} s, "
          f"min separation {s['min_separation_m']:.2f} m")

    # 2) over MAVLink on mock PX4 vehicles spawned at the start positions.
    if args.fly:
        flight = fly_sim(plan, args.out / "fly", speed_factor=args.speed_factor,
                         config=FlyConfig())
        s = flight.summary
        print(f"fly: {s['vehicles_arrived']}/{s['vehicles']} arrived, spread "
              f"{s['arrival_spread_s']:.3f} s, min separation {s['min_separation_m']:.2f} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
