"""The `coopmav` command line: subcommands, scenario missions, clear errors before arming,
and the library-API example run as a user runs it."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from groundstation.cli import DEMO_MAX_TRACKING_M, demo_passed, main, run_load
from groundstation.report import load_vehicle
from sitl_mock.endpoint import free_udp_ports

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"


def test_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for name in ("plan", "sim", "fly", "agent", "simulate", "demo", "report", "view"):
        assert name in out


DEMO_OK = {"vehicles": 8, "vehicles_arrived": 8, "arrival_spread_s": 0.02,
           "min_separation_m": 0.9, "separation_required_m": 1.0, "max_tracking_error_m": 0.1}


@pytest.mark.parametrize("change, passes", [
    ({}, True),
    ({"min_separation_m": 0.79}, False),  # below E - 2 e_max = 0.8 m
    ({"vehicles_arrived": 7}, False),
    ({"arrival_spread_s": 0.6}, False),
    ({"max_tracking_error_m": DEMO_MAX_TRACKING_M + 0.01, "min_separation_m": 1.0}, False),
    ({"min_separation_m": None}, False),
])
def test_demo_pass_rule_is_the_plan_guarantee(change, passes):
    assert demo_passed({**DEMO_OK, **change}) is passes


def test_a_failed_demo_says_how_busy_the_machine_was():
    text = run_load({**DEMO_OK, "mock_realtime_factor": 0.47, "loop_rate_hz": 35.7,
                     "loop_jitter_p99_s": 0.0825})
    assert text.startswith("mock real-time factor 0.47, agent loop 35.7 Hz with p99 jitter "
                           "82.5 ms, load average ")
    assert text.endswith(f"on {os.cpu_count()} cores")
    assert run_load({}).startswith("mock real-time factor n/a, agent loop n/a Hz")


def test_demo_flies_with_every_option_of_fly(tmp_path, monkeypatch):
    """`demo` is `fly --sim` of the demo scenario: every option `fly` reads is there (an
    option added to `fly` alone made `make demo` fail with an AttributeError), with the
    demo's own values where it has them."""
    import argparse

    import groundstation.cli as cli

    flown: list[tuple[argparse.Namespace, dict]] = []
    monkeypatch.setattr(cli, "cmd_fly", lambda args, **kw: flown.append((args, kw)) or 0)
    main(["demo", "--out", str(tmp_path), "--speed-factor", "2", "--no-live"])
    ((args, kw),) = flown
    assert kw == {"quiet_layout": True}  # the demo's own lines, unless its fleet is split
    fly = vars(cli.build_parser().parse_args(["fly", "m.yaml", "--sim"]))
    assert set(fly) - {"func"} <= set(vars(args))
    assert args.sim and args.connect is None and args.plan is None
    assert Path(args.mission).stem == cli.DEMO_SCENARIO
    assert (args.out, args.speed_factor, args.no_live) == (tmp_path, 2.0, True)
    assert args.tlog_port is None and args.gcs_forward is None


def test_predict_attitude_option_reaches_the_agents():
    """`--predict-attitude` gives the agents PX4 SIH's inner-loop delays (fly and agent);
    left out, they fly without the predictor (`AgentConfig` default None)."""
    from groundstation.cli import _agent_overrides, _flight_config, build_parser
    from groundstation.fly import default_agent_config
    from offboard.agent import PX4_SIH_INNER_LOOP_DELAY_S

    fly = build_parser().parse_args(["fly", "m.yaml", "--sim", "--predict-attitude"])
    assert _flight_config(fly, live=False).agent.inner_loop_delay_s == PX4_SIH_INNER_LOOP_DELAY_S
    agent = build_parser().parse_args(["agent", "--plan", "p.json", "--vehicle", "1",
                                       "--connect", "udp://:14540", "--epoch", "0",
                                       "--start-at", "1", "--predict-attitude"])
    assert (default_agent_config(**_agent_overrides(agent)).inner_loop_delay_s
            == PX4_SIH_INNER_LOOP_DELAY_S)
    plain = build_parser().parse_args(["fly", "m.yaml", "--sim"])
    assert _flight_config(plain, live=False).agent.inner_loop_delay_s is None


def test_estimate_hover_option_reaches_the_agents():
    """`--estimate-hover` / `--no-estimate-hover` set the agents'
    `AgentConfig.estimate_hover_thrust` (fly and agent alike); left out, the default stays."""
    from groundstation.cli import _agent_overrides, _flight_config, build_parser
    from groundstation.fly import default_agent_config
    from offboard.agent import AgentConfig

    for flag, want in (("--estimate-hover", True), ("--no-estimate-hover", False)):
        fly = build_parser().parse_args(["fly", "m.yaml", "--sim", flag])
        assert _flight_config(fly, live=False).agent.estimate_hover_thrust is want
        agent = build_parser().parse_args(["agent", "--plan", "p.json", "--vehicle", "1",
                                           "--connect", "udp://:14540", "--epoch", "0",
                                           "--start-at", "1", flag])
        assert default_agent_config(**_agent_overrides(agent)).estimate_hover_thrust is want
    plain = build_parser().parse_args(["fly", "m.yaml", "--sim"])
    assert (_flight_config(plain, live=False).agent.estimate_hover_thrust
            is AgentConfig().estimate_hover_thrust)


@pytest.mark.parametrize("option, field", [
    ("--velocity-blend", "velocity_blend_rad_s"),
    ("--position-prediction", "position_prediction_max_s"),
    ("--sensor-fault-land", "sensor_fault_s")])
def test_agent_tuning_options_reach_the_agents(capsys, option, field):
    """`--velocity-blend K` and `--position-prediction S` set the agents' `AgentConfig`
    field (fly and agent alike); left out, the agent's default stays; a negative value is
    refused."""
    from groundstation.cli import _agent_overrides, _flight_config, build_parser
    from groundstation.fly import default_agent_config
    from offboard.agent import AgentConfig

    fly = build_parser().parse_args(["fly", "m.yaml", "--sim", option, "0.06"])
    assert getattr(_flight_config(fly, live=False).agent, field) == 0.06
    agent = build_parser().parse_args(["agent", "--plan", "p.json", "--vehicle", "1",
                                       "--connect", "udp://:14540", "--epoch", "0",
                                       "--start-at", "1", option, "0"])
    assert getattr(default_agent_config(**_agent_overrides(agent)), field) == 0.0
    plain = build_parser().parse_args(["fly", "m.yaml", "--sim"])
    assert (getattr(_flight_config(plain, live=False).agent, field)
            == getattr(AgentConfig(), field))
    with pytest.raises(SystemExit):
        build_parser().parse_args(["fly", "m.yaml", "--sim", option, "-1"])
    assert option in capsys.readouterr().err


def test_sensor_fault_land_off_leaves_sensor_faults_to_px4():
    from groundstation.cli import _flight_config, build_parser

    fly = build_parser().parse_args(["fly", "m.yaml", "--sim", "--sensor-fault-land", "off"])
    assert _flight_config(fly, live=False).agent.sensor_fault_s == math.inf


def simulate(tmp_path, scenario: str, *extra: str) -> dict:
    """Run `coopmav simulate` (scenario: a file in scenarios/ or a path) into tmp_path."""
    assert main(["simulate", str(SCENARIOS / scenario), "--out", str(tmp_path), *extra]) == 0
    return json.loads((tmp_path / "summary.json").read_text())


def test_ch7_line_and_semicircle_stay_abreast(tmp_path):
    s = simulate(tmp_path, "ch7_line_semicircle.yaml", "--gamma0", "2:1.0")
    assert s["vehicles_arrived"] == 2 and s["min_separation_m"] >= 1.0
    v1, v2 = load_vehicle(tmp_path, 1), load_vehicle(tmp_path, 2)
    x1, x2 = v1.cycles["p_enu"][:, 0], v2.cycles["p_enu"][:, 0]
    t = v1.cycles["t"]
    settled = t > t[0] + 4.0  # after γ coordination removed the initial 1 s lead
    assert np.abs(x1 - x2)[settled].max() < 0.5  # abreast along y: the same x
    y2 = v2.cycles["p_enu"][:, 1]
    assert y2.max() - y2.min() > 2.0  # the semicircle really bulged 2.5 m out


def test_ch7_phase_on_orbit_follows_the_commanded_phases(tmp_path):
    s = simulate(tmp_path, "ch7_phase_on_orbit.yaml")
    assert s["vehicles_arrived"] == 2 and s["min_separation_m"] >= 1.0
    p1 = load_vehicle(tmp_path, 1).cycles["p_enu"]
    p2 = load_vehicle(tmp_path, 2).cycles["p_enu"]
    t = load_vehicle(tmp_path, 1).cycles["t"]
    phase = np.degrees(np.arctan2(p2[:, 1], p2[:, 0]) - np.arctan2(p1[:, 1], p1[:, 0])) % 360
    for t_check, want in ((5.5, 180.0), (12.5, 90.0), (19.5, 180.0), (27.0, 270.0)):
        k = int(np.searchsorted(t, t[0] + t_check))
        assert abs((phase[k] - want + 180.0) % 360.0 - 180.0) < 8.0, (t_check, phase[k])


def test_road_search_lanes_are_searched_abreast(tmp_path):
    s = simulate(tmp_path, "road_search.yaml", "--loss", "0.3")
    assert s["vehicles_arrived"] == 3
    assert s["min_separation_m"] >= 1.5
    assert s["arrival_spread_s"] < 0.1
    xs = [load_vehicle(tmp_path, v).cycles["p_enu"][:, 0] for v in (1, 2, 3)]
    t = load_vehicle(tmp_path, 1).cycles["t"]
    search = t > t[0] + 10.0
    spread = np.ptp(np.array([x[search] for x in xs]), axis=0)
    assert spread.max() < 0.5


def test_plan_then_simulate_the_saved_plan(tmp_path):
    import yaml

    sys.path.insert(0, str(ROOT / "examples"))
    from mission_api import MISSION

    mission = tmp_path / "m.yaml"
    mission.write_text(yaml.safe_dump(MISSION))
    plan = tmp_path / "new" / "plan.json"  # a directory that does not exist yet
    assert main(["plan", str(mission), "-o", str(plan), "-q"]) == 0
    s = simulate(tmp_path / "run", str(mission), "--plan", str(plan))
    assert s["vehicles_arrived"] == 2
    # The plan keeps E = 1.5 m between the targets; flown, each vehicle may be off its
    # target by the tracking error, so |p_i - p_j| >= E - 2 max ||e_p||.
    assert s["min_separation_m"] >= 1.5 - 2 * s["max_tracking_error_m"]
    assert s["max_tracking_error_m"] < 0.1


def test_report_rebuilds_from_logs(tmp_path, capsys):
    simulate(tmp_path, "ch7_line_semicircle.yaml")
    (tmp_path / "summary.json").unlink()
    assert main(["report", str(tmp_path)]) == 0
    assert json.loads((tmp_path / "summary.json").read_text())["vehicles"] == 2


@pytest.mark.parametrize("content, message", [
    ("name: x\nvehicles: [{id: 1, start: [0, 0], goal: [1, 1]}]\nbogus: 1\n", "bogus"),
    ("name: x\nvehicles: [{id: 1, start: [0, 0]}]\n", "vehicles[0].goal"),
    ("name: [unclosed\n", "not valid YAML"),
])
def test_bad_mission_file_is_a_clear_error(tmp_path, capsys, content, message):
    bad = tmp_path / "bad.yaml"
    bad.write_text(content)
    assert main(["fly", str(bad), "--sim", "--out", str(tmp_path / "run")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()  # nothing started


def test_bad_plan_file_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "plan.json"
    bad.write_text('{"format": "something-else"}')
    mission = str(SCENARIOS / "ch7_line_semicircle.yaml")
    assert main(["fly", mission, "--plan", str(bad), "--sim"]) == 2
    assert "format" in capsys.readouterr().err


def test_wrong_url_and_silent_vehicle_fail_before_arming(tmp_path, capsys):
    mission = str(SCENARIOS / "ch7_line_semicircle.yaml")
    assert main(["fly", mission, "--connect", "bogus://x", "--connect", "bogus://y",
                 "--tlog-port", "0", "--out", str(tmp_path), "--no-live"]) == 2
    assert "bogus://x" in capsys.readouterr().err
    assert main(["fly", mission, "--connect", "udpin://127.0.0.1:1"]) == 2
    assert "one --connect per vehicle" in capsys.readouterr().err
    silent = [f"udpin://127.0.0.1:{port}" for port in free_udp_ports(2)]
    assert main(["fly", mission, "--connect", silent[0], "--connect", silent[1],
                 "--connect-timeout", "0.3", "--tlog-port", "0", "--out", str(tmp_path),
                 "--no-live"]) == 2
    err = capsys.readouterr().err
    assert "vehicle 1" in err and "not answering" in err
    assert not list(tmp_path.glob("vehicle_*.jsonl"))  # no agent ever ran


def test_library_example_runs(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / "mission_api.py"),
                           "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    s = json.loads((tmp_path / "simulate" / "summary.json").read_text())
    assert s["vehicles_arrived"] == 2
    # The plan keeps E = 1.5 m between the targets; flown, each vehicle may be off its
    # target by the tracking error, so |p_i - p_j| >= E - 2 max ||e_p||.
    assert s["min_separation_m"] >= 1.5 - 2 * s["max_tracking_error_m"]
    assert s["max_tracking_error_m"] < 0.1


def test_an_agent_refuses_a_mission_left_at_the_default_origin(tmp_path, capsys):
    import dataclasses

    from planner.mission import DEFAULTS, Origin
    from scenarios.generate import abreast, straight_plan

    plan = straight_plan(abreast(1))
    plan = dataclasses.replace(plan, mission=dataclasses.replace(
        plan.mission, origin=Origin(**DEFAULTS["origin"])))
    plan.save(tmp_path / "plan.json")
    (port,) = free_udp_ports(1)
    assert main(["agent", "--plan", str(tmp_path / "plan.json"), "--vehicle", "1",
                 "--connect", f"udpin://127.0.0.1:{port}", "--epoch", "0", "--start-at", "10",
                 "--out", str(tmp_path / "run")]) == 2
    assert "origin is left at its default" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
