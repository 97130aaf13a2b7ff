"""Where a flight's work runs on this machine: the ground station's default layout.

`coopmav fly` serves every agent from one thread of the ground station's process (with
`--sim`, the mock fleet in that process too) unless the fleet is more than one process
can serve at the control rate; then the mock gets a process of its own and the agents go
to worker processes (`groundstation.workers`). `choose_layout` is that rule, a pure
function of the fleet size, the control rate and the machine's cores; explicit options
(`--agent-processes N`, `--mock-process` / `--no-mock-process`) override it. The chosen
layout says whether it is worth a line to the user (`Layout.worth_saying`): always, unless
the caller asked for quiet (the demo), which still hears of a fleet split over processes.

The budgets are what `bench/bench_mission.py` measured on a 2-core machine at 50 Hz: with
the mock and every agent in one process, 12 vehicles hold the loop rate and real time, 16
hold the loop rate with the mock a little behind (0.98× real time) and 24 do not (0.65×);
with the mock in its own process and the agents in 3 workers, 32 hold (≈ 11 vehicles a
worker). The load of a process grows with the vehicle-cycles it serves a second (telemetry
decoded, γ received from every neighbour, setpoints sent), so the budgets are in
vehicle-cycles per second.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: Vehicle-cycles per second one process holds with the mock fleet in it: 12 vehicles at
#: 50 Hz (bench_mission, 2 cores, quiet: 12 at RTF 1.000; 16 at 0.978-0.984, where 2
#: workers held 1.000 with a quarter of the jitter).
ONE_PROCESS_VEHICLE_HZ = 12 * 50.0
#: Vehicle-cycles per second one agent worker holds: 32 vehicles at 50 Hz over 3 workers
#: held (bench_mission, 2 cores), 11 vehicles at 50 Hz each.
WORKER_VEHICLE_HZ = 11 * 50.0


@dataclass(frozen=True)
class Layout:
    """The processes of a flight: `agent_processes` serving the agents (1: the ground
    station's own thread), with a mock fleet (`sim`) whether it runs in a process of its
    own (`mock_process`), and `why`, said to the user; `quiet`: the caller says only a
    split layout (`worth_saying`)."""

    agent_processes: int
    mock_process: bool
    sim: bool
    why: str
    quiet: bool = False

    @property
    def worth_saying(self) -> bool:
        """Whether `line` is for the user: always, but with `quiet` only when the work is
        split over processes (agent workers or the mock's own process)."""
        return not self.quiet or self.agent_processes > 1 or self.mock_process

    def line(self) -> str:
        """One line for the user: the layout chosen and why."""
        where = (f"agents in {self.agent_processes} worker processes"
                 if self.agent_processes > 1 else "agents in the ground station's process")
        if self.sim:
            where += (", mock in its own process" if self.mock_process else
                      ", mock in the ground station's process")
        return f"layout: {where} ({self.why})"


def choose_layout(n_vehicles: int, rate_hz: float, cores: int | None, *, sim: bool,
                  agent_processes: int | None = None, mock_process: bool | None = None,
                  gamma_transport: str = "udp", quiet: bool = False) -> Layout:
    """The layout for `n_vehicles` at `rate_hz` on a machine of `cores` (None: unknown, 1
    assumed); `agent_processes` / `mock_process` given (not None) are the user's and kept.
    Auto: one process while n · rate ≤ `ONE_PROCESS_VEHICLE_HZ`; beyond, the mock in its
    own process (with `sim`) and ⌈n · rate / `WORKER_VEHICLE_HZ`⌉ agent workers (at least
    2, at most one per vehicle) — unless the machine has one core (processes would add no
    CPU) or γ goes over Zenoh (the workers carry γ over UDP). `quiet`: the caller wants
    to hear only of a split layout (`Layout.worth_saying`). ValueError for a contradiction
    (agent workers with the mock kept in the ground station's process)."""
    if n_vehicles < 1 or not (math.isfinite(rate_hz) and rate_hz > 0.0):
        raise ValueError(f"layout: need n_vehicles >= 1 and a rate > 0, got {n_vehicles}, "
                         f"{rate_hz}")
    load = n_vehicles * rate_hz
    if agent_processes is not None:
        if sim and agent_processes > 1 and mock_process is False:
            raise ValueError("--no-mock-process: agents in worker processes run on the "
                             "real-time mission clock, which needs the mock in its own "
                             "process")
        mock = sim and (agent_processes > 1 if mock_process is None else mock_process)
        return Layout(agent_processes, mock, sim,
                      f"as asked: --agent-processes {agent_processes}", quiet)
    over = load > ONE_PROCESS_VEHICLE_HZ
    fleet = f"{n_vehicles} vehicles at {rate_hz:g} Hz"
    budget = (f"one process holds {ONE_PROCESS_VEHICLE_HZ / rate_hz:.0f} at {rate_hz:g} Hz "
              "(bench_mission)")
    if not over:
        why = f"auto: {fleet}; {budget}"
        workers = 1
    elif (cores or 1) < 2:
        why = f"auto: {fleet}, more than {budget}, but one core: processes add no CPU"
        workers = 1
    elif gamma_transport != "udp":
        why = (f"auto: {fleet}, more than {budget}, but γ over {gamma_transport}: agent "
               "workers carry γ over UDP only")
        workers = 1
    else:
        workers = min(n_vehicles, max(2, math.ceil(load / WORKER_VEHICLE_HZ)))
        why = (f"auto: {fleet}, more than {budget}; a worker holds "
               f"{WORKER_VEHICLE_HZ / rate_hz:.0f} (--agent-processes 1 keeps one process)")
    if mock_process is not None:
        if sim and workers > 1 and not mock_process:
            workers = 1
            why += "; --no-mock-process keeps the agents in one process"
        return Layout(workers, sim and mock_process, sim, why, quiet)
    return Layout(workers, sim and over and (cores or 1) >= 2, sim, why, quiet)
