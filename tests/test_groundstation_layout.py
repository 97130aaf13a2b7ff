"""The ground station's default layout (`groundstation.layout.choose_layout`) and how `coopmav
fly` takes it: one process for a small fleet, the mock and worker processes beyond what one
process holds at the rate, explicit options kept."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from groundstation.cli import build_parser, demo_fly_args
from groundstation.layout import ONE_PROCESS_VEHICLE_HZ, WORKER_VEHICLE_HZ, choose_layout


def test_a_fleet_one_process_holds_stays_in_one_process():
    n = int(ONE_PROCESS_VEHICLE_HZ // 50.0)
    for vehicles in (1, 8, n):
        lay = choose_layout(vehicles, 50.0, 2, sim=True)
        assert (lay.agent_processes, lay.mock_process) == (1, False), lay
        assert "auto" in lay.why and "mock in the ground station's process" in lay.line()


def test_beyond_one_process_the_mock_and_the_agents_get_processes_by_their_budget():
    for vehicles, rate in ((32, 50.0), (24, 50.0), (17, 50.0), (13, 50.0), (16, 100.0), (64, 50.0)):
        load = vehicles * rate
        assert load > ONE_PROCESS_VEHICLE_HZ
        lay = choose_layout(vehicles, rate, 2, sim=True)
        assert lay.mock_process
        assert lay.agent_processes == max(2, math.ceil(load / WORKER_VEHICLE_HZ))
        assert lay.agent_processes * WORKER_VEHICLE_HZ >= load  # each worker within budget
        assert f"agents in {lay.agent_processes} worker processes" in lay.line()
    # The measured case: 32 at 50 Hz held with 3 workers.
    assert choose_layout(32, 50.0, 2, sim=True).agent_processes == 3
    # Real vehicles: no mock to move.
    real = choose_layout(32, 50.0, 2, sim=False)
    assert (real.agent_processes, real.mock_process) == (3, False)
    assert "mock" not in real.line()
    # Never more workers than vehicles.
    assert choose_layout(2, 1000.0, 2, sim=True).agent_processes == 2


def test_one_core_or_gamma_over_zenoh_keep_the_agents_in_one_process():
    for cores in (1, None):
        lay = choose_layout(32, 50.0, cores, sim=True)
        assert (lay.agent_processes, lay.mock_process) == (1, False)
        assert "one core" in lay.why
    zenoh = choose_layout(32, 50.0, 2, sim=True, gamma_transport="zenoh")
    assert zenoh.agent_processes == 1 and zenoh.mock_process and "zenoh" in zenoh.why


def test_explicit_options_override_the_rule():
    lay = choose_layout(32, 50.0, 2, sim=True, agent_processes=1)
    assert (lay.agent_processes, lay.mock_process) == (1, False) and "as asked" in lay.why
    lay = choose_layout(8, 50.0, 2, sim=True, agent_processes=2)
    assert (lay.agent_processes, lay.mock_process) == (2, True)
    lay = choose_layout(8, 50.0, 2, sim=True, mock_process=True)
    assert (lay.agent_processes, lay.mock_process) == (1, True)
    lay = choose_layout(32, 50.0, 2, sim=True, mock_process=False)
    assert (lay.agent_processes, lay.mock_process) == (1, False)
    assert "--no-mock-process" in lay.why
    with pytest.raises(ValueError, match="no-mock-process"):
        choose_layout(8, 50.0, 2, sim=True, agent_processes=2, mock_process=False)
    with pytest.raises(ValueError):
        choose_layout(0, 50.0, 2, sim=True)


def test_fly_defaults_to_auto_and_the_demo_keeps_its_lines():
    args = build_parser(command="fly").parse_args(["fly", "m.yaml", "--sim"])
    assert args.agent_processes is None and args.mock_process is None
    args = build_parser(command="fly").parse_args(
        ["fly", "m.yaml", "--sim", "--agent-processes", "3", "--no-mock-process"])
    assert args.agent_processes == 3 and args.mock_process is False
    args = build_parser(command="fly").parse_args(
        ["fly", "m.yaml", "--sim", "--agent-processes", "auto", "--mock-process"])
    assert args.agent_processes is None and args.mock_process is True
    demo = build_parser(command="demo").parse_args(["demo"])
    fly = demo_fly_args(demo, Path("m.yaml"))
    assert fly.agent_processes is None and fly.mock_process is None


def test_a_quiet_layout_is_said_only_when_it_splits_the_work():
    """`fly` says every layout; the demo (quiet) hears only of agent workers or the mock's
    own process."""
    one = 8
    split = math.ceil(ONE_PROCESS_VEHICLE_HZ / 50.0) + 1
    assert choose_layout(one, 50.0, 2, sim=True).worth_saying
    assert not choose_layout(one, 50.0, 2, sim=True, quiet=True).worth_saying
    assert choose_layout(split, 50.0, 2, sim=True, quiet=True).worth_saying
    assert choose_layout(one, 50.0, 2, sim=True, quiet=True, mock_process=True).worth_saying
    assert choose_layout(one, 50.0, 2, sim=True, quiet=True, agent_processes=2).worth_saying
    assert not choose_layout(split, 50.0, 1, sim=True, quiet=True).worth_saying  # one core
