"""Generated scenarios: the antipodal circle swap (scaling runs) and the abreast line.

`circle_swap(n)` returns the mission dict (the YAML schema of `planner.mission`): n
multirotors evenly spaced on a circle at a fixed altitude fly rest to rest to the
antipodal point, all crossing the centre, with temporal separation E and simultaneous
arrival. The radius grows with n so that neighbours start at least 2 E apart.
`python -m scenarios.generate N [-o FILE]` writes it as YAML (`scenarios/circle_swap_8.yaml`
was produced this way).

`abreast(n)` returns the `Mission` of n multirotors side by side flying parallel straight
lines in a fixed time, and `straight_plan(mission)` its plan without a solve (rest-to-rest
straight lines): the short missions of the closed-loop tests and the mission benchmark.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

import numpy as np
import yaml

from planner.bernstein import Bernstein
from planner.mission import Mission, mission_from_dict
from planner.plan import Plan

#: Defaults of the generated circle swap (metres, m/s, m/s^2).
CIRCLE_SWAP: dict[str, float] = {"separation": 1.0, "altitude": 10.0, "v_max": 10.0,
                                  "a_max": 4.0, "min_radius": 20.0}
CIRCLE_SWAP_ORDER = 8


def circle_swap_radius(n: int, separation: float = CIRCLE_SWAP["separation"]) -> float:
    """Radius (m) with neighbours >= 2 E apart on the circle, at least `min_radius`."""
    if n < 2:
        raise ValueError(f"n: need at least 2 vehicles, got {n}")
    return max(CIRCLE_SWAP["min_radius"], separation / math.sin(math.pi / n))


def circle_swap(n: int, order: int = CIRCLE_SWAP_ORDER,
                separation: float = CIRCLE_SWAP["separation"]) -> dict[str, Any]:
    """Mission dict of the n-vehicle antipodal circle swap (ENU metres, ids 1..n)."""
    if not 2 <= n <= 128:
        raise ValueError(f"n: the circle swap is generated for 2..128 vehicles, got {n}")
    r = circle_swap_radius(n, separation)
    alt = CIRCLE_SWAP["altitude"]
    vehicles = []
    for k in range(n):
        phi = 2.0 * math.pi * k / n
        start = [round(r * math.cos(phi), 6), round(r * math.sin(phi), 6)]
        vehicles.append({"id": k + 1, "start": start, "goal": [-start[0], -start[1]],
                         "start_velocity": [0.0, 0.0, 0.0], "goal_velocity": [0.0, 0.0, 0.0]})
    return {
        "name": f"circle_swap_{n}",
        "dynamics": {"model": "multirotor", "fixed_altitude": True},
        "limits": {"v_max": CIRCLE_SWAP["v_max"], "a_max": CIRCLE_SWAP["a_max"]},
        "altitude": alt,
        "order": order,
        "separation": {"kind": "temporal", "distance": separation},
        "timing": {"kind": "simultaneous"},
        "cost": {"time": 1.0},
        "vehicles": vehicles,
    }


#: Defaults of the abreast line (metres, seconds): lanes `spacing` apart along y, each
#: `length` along +x at `altitude`, flown in `duration`, temporal separation `separation`.
ABREAST = {"spacing": 3.0, "length": 10.0, "duration": 6.0, "altitude": 3.0,
           "separation": 1.0}
#: Where the abreast missions are: PX4 SITL's default home (PX4_HOME_LAT/LON/ALT), so that
#: they fly on PX4 SITL (and on the mock, which spawns at the mission origin) as they are.
PX4_SITL_HOME = {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0}


def abreast(n: int, spacing: float = ABREAST["spacing"], length: float = ABREAST["length"],
            duration: float = ABREAST["duration"], altitude: float = ABREAST["altitude"],
            separation: float = ABREAST["separation"]) -> Mission:
    """Mission of n multirotors abreast: vehicle k (id k + 1) flies from (0, spacing·k,
    altitude) to (length, spacing·k, altitude) (ENU m about `PX4_SITL_HOME`), all arriving
    at the fixed t_final = duration (s), temporal separation E = separation (m). Fly it
    with `straight_plan`."""
    if n < 1:
        raise ValueError(f"n: need at least 1 vehicle, got {n}")
    starts = [[0.0, spacing * k, altitude] for k in range(n)]
    return mission_from_dict({
        "name": f"abreast_{n}", "origin": PX4_SITL_HOME, "dynamics": {"model": "multirotor"},
        "separation": {"kind": "temporal", "distance": separation},
        "timing": {"kind": "fixed", "t_final": duration}, "cost": {"time": 0.0, "energy": 1.0},
        "vehicles": [{"id": k + 1, "start": a, "goal": [a[0] + length, a[1], a[2]]}
                     for k, a in enumerate(starts)]})


def straight_plan(mission: Mission) -> Plan:
    """The mission's plan without a solve: each vehicle on the straight line start → goal
    over [0, t_final], rest to rest — a quintic whose triple end control points give zero
    velocity and acceleration at both ends (P1, P6). It carries no certificates, so
    `Plan.certified` is False; it needs `timing.kind: fixed`."""
    if mission.timing.kind != "fixed" or mission.timing.t_final is None:
        raise ValueError(f"timing.kind: a straight plan needs 'fixed' (a given t_final), "
                         f"got {mission.timing.kind!r}")
    t_final = float(mission.timing.t_final)
    curves = []
    for v in mission.vehicles:
        a, b = np.asarray(v.start, dtype=float), np.asarray(v.goal, dtype=float)
        curves.append(Bernstein(np.column_stack([a, a, a, b, b, b]), 0.0, t_final))
    return Plan(mission=mission, curves=tuple(curves), t_final=t_final)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m scenarios.generate",
                                 description="write the n-vehicle circle swap mission as YAML")
    ap.add_argument("n", type=int, help="number of vehicles (2..128)")
    ap.add_argument("--order", type=int, default=CIRCLE_SWAP_ORDER, help="Bernstein degree")
    ap.add_argument("-o", "--output", help="output file (default: stdout)")
    args = ap.parse_args(argv)
    text = (f"# Generated by `python -m scenarios.generate {args.n}`: antipodal circle swap.\n"
            + yaml.safe_dump(circle_swap(args.n, args.order), sort_keys=False,
                             default_flow_style=None))
    if args.output:
        with open(args.output, "w") as fh:
            fh.write(text)
    else:
        print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
