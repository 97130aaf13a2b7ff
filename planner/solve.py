"""Plan a mission with the transcription its `solver.method` names.

`flat` is Problem 7 (`planner.flat`: flat outputs as Bernstein polynomials); `general` is
Problem 9 (`planner.general`: states and inputs as Bernstein polynomials, dynamics at the
nodes). Both return a certified-or-not `Plan` of ENU position curves. Each is imported when
a mission asks for it (`coopmav plan` of a flat mission never loads Problem 9).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from planner.flat import Progress
    from planner.mission import Mission
    from planner.plan import Plan


def plan(mission: Mission, *, warm_start: Plan | None = None,
         progress: Progress | None = None) -> Plan:
    """Solve and certify `mission` with `mission.solver.method`."""
    if mission.solver.method == "general":
        from planner.general import plan_mission_general  # noqa: PLC0415

        return plan_mission_general(mission, warm_start=warm_start, progress=progress,
                                    delta_p=mission.solver.delta_p)
    from planner.flat import plan_mission  # noqa: PLC0415

    return plan_mission(mission, warm_start=warm_start, progress=progress)
