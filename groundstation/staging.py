"""Staging: what each vehicle flies from where it is to its plan start, and the checks that
must pass before anything arms (transits certified E apart, P2)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from offboard.agent import AgentConfig, transit_segment
from offboard.control import VirtualTarget
from offboard.frames import GeodeticPoint
from planner.bernstein import Bernstein
from planner.distance import pairwise_temporal_distance
from planner.plan import Plan


class PreflightError(ValueError):
    """A vehicle or the staging is not fit to fly; the message names the vehicle and URL."""


def mission_origin(plan: Plan) -> GeodeticPoint:
    o = plan.mission.origin
    return GeodeticPoint(o.lat_deg, o.lon_deg, o.alt_m)


def agent_segments(curve: Bernstein, rate_hz: float) -> list[Bernstein]:
    """What the agent tracks for one plan curve: the curve itself, preceded by a hover of
    one setpoint period (1/rate_hz s of virtual time) at its start when the curve leaves
    rest with non-zero acceleration.

    Why a hover: the agent's transit (`offboard.agent.transit_segment`) ends on its target's
    start state (p, ṗ, p̈). Arriving at rest with p̈ = a ≠ 0 forces the quintic to approach
    from the side of a, an excursion of a T²/20 (metres: 18 m for a = 4 m/s² over a 9.5 s
    climb); any path into (p, 0, a) passes p + a τ²/2 just before, so no transit avoids it.
    Ending the transit on a hover instead leaves only a step of a in p̈_d at the plan's
    start, which the VT law absorbs.

    Why one period: the transit needs the hover as the target's start *state*; its length
    does nothing for the transit. What the length does is start this vehicle's virtual
    time that much before the plan, while curves needing no hover start at their t0, so
    the fleet begins TRACK with γ disagreeing by it and law (6.5) spends the start of the
    mission removing that coordination error (targets at unequal γ are not E apart). One
    period is the least the setpoint stream resolves — the first TRACK setpoint is the
    hover, the next is on the plan — and no more than the one-cycle spread of TRACK
    starts among agents that run on their own cycles (`coopmav agent`).
    """
    if not (math.isfinite(rate_hz) and rate_hz > 0.0):
        raise ValueError(f"rate_hz must be finite and > 0, got {rate_hz}")
    d = VirtualTarget([curve]).at(curve.t0)
    if np.linalg.norm(d.v_enu) > 1e-9 or np.linalg.norm(d.a_enu) < 1e-9:
        return [curve]
    p = curve.start
    return [Bernstein(np.column_stack([p, p]), curve.t0 - 1.0 / rate_hz, curve.t0), curve]


def staging_transits(plan: Plan, p0_enu: np.ndarray, t0: float, t_start: float,
                     config: AgentConfig) -> list[Bernstein]:
    """The transit each agent will fly (`transit_segment`), from p0_enu (n, 3) at t0 to
    the start of its `agent_segments`, all stretched to end at t_start when that is later."""
    out = []
    for i, c in enumerate(plan.curves):
        target = VirtualTarget(agent_segments(c, config.rate_hz))
        start = target.at(target.t_start + 1e-9)
        seg = transit_segment(p0_enu[i], start, t0, config)
        if t_start > seg.tf:
            seg = transit_segment(p0_enu[i], start, t0,
                                  dataclasses.replace(config, transit_min_s=t_start - t0))
        out.append(seg)
    return out


def check_transits(plan: Plan, transits: Sequence[Bernstein]) -> None:
    """PreflightError if two staging transits come closer than E (certified, P2)."""
    E = plan.mission.separation.distance
    if len(transits) < 2 or E <= 0.0:
        return
    d = pairwise_temporal_distance(list(transits), 1e-3).lower  # they share [t0, t_start]
    ids = plan.ids
    bad = [(d[a, b], ids[a], ids[b]) for a in range(len(ids)) for b in range(a + 1, len(ids))
           if d[a, b] < E]
    if bad:
        dist, a, b = min(bad)
        raise PreflightError(f"staging: the transits of vehicles {a} and {b} to their plan "
                             f"starts come {dist:.2f} m apart (< E = {E:g} m); move them or "
                             "fly them to their starts one at a time")
