"""Run report from logs (groundstation.report) on hand-made logs with known answers."""

from __future__ import annotations

import dataclasses
import json
import math
import re

import numpy as np
import pytest

from coordination.coordinator import GammaRecord, write_gamma_history
from groundstation.report import RunInfo, build_report, read_run_info, write_run_info
from offboard.cycle_log import CycleLog

RATE = 50.0


def write_logs(run_dir, one_way: bool = False):
    """Two vehicles flying +x at 1 m/s, 2 m apart in y until vehicle 2 closes to 1.2 m;
    vehicle 1 arrives at t = 3.0 s, vehicle 2 at 3.2 s; γ_2 lags by 0.5 e^{−2t}."""
    t = np.arange(0.0, 4.0 + 1e-9, 1.0 / RATE)
    y2 = np.where(t < 2.0, 2.0, 2.0 - 0.8 * np.minimum(t - 2.0, 1.0))
    arrival = {1: 3.0, 2: 3.2}
    err = {1: 0.1, 2: 0.3}
    for vid in (1, 2):
        log = CycleLog(run_dir / f"vehicle_{vid}.jsonl")
        log.event(0.0, "phase", "track")
        hist = []
        phase = "track"
        for k, tk in enumerate(t):
            if phase == "track" and tk >= arrival[vid] - 1e-9:
                phase = "hold"
                log.event(float(tk), "phase", phase)
            p = [float(tk), 0.0 if vid == 1 else float(y2[k]), 3.0]
            e = [err[vid] * math.sin(tk), 0.0, 0.0]
            log.cycle(t=float(tk), phase=phase, gamma=float(tk), gamma_dot=1.0, gamma_ddot=0.0,
                      mode="OFFBOARD", armed=True, p_enu=p, v_enu=[1.0, 0.0, 0.0],
                      p_d_enu=[p[0] + e[0], p[1], p[2]], v_d_enu=[1.0, 0.0, 0.0],
                      e_p_enu=e, e_v_enu=[0.0, 0.0, 0.0], psi_R=0.0,
                      omega_flu=[0.0, 0.0, 0.0], thrust_norm=0.5, hold=False,
                      latency_s=0.001, jitter_s=0.002 * (k % 2), pos_age_s=0.01)
            lag = 0.5 * math.exp(-2.0 * tk) if vid == 2 else 0.0
            heard = (2,) if vid == 1 else (() if one_way else (1,))
            hist.append(GammaRecord(float(tk), float(tk) - lag, 1.0 + lag, 0.0, heard,
                                    abs(e[0]), 0.0))
        log.close()
        write_gamma_history(run_dir / f"gamma_{vid}.jsonl", hist)
    write_run_info(run_dir, RunInfo("fly", "hand-made", (1, 2), 1.0, RATE, 1000, 100,
                                    {1: {"phase": "done", "reason": "landed"},
                                     2: {"phase": "done", "reason": "landed"}}, ("a note",)))


def test_summary_figures_match_the_logs(tmp_path):
    write_logs(tmp_path)
    s = build_report(tmp_path)
    assert s["vehicles"] == s["vehicles_arrived"] == 2
    assert s["arrival_spread_s"] == pytest.approx(0.2)
    assert s["min_separation_m"] == pytest.approx(1.2, abs=1e-9)
    t_track = np.arange(0.0, 3.2 - 1e-9, 1.0 / RATE)  # vehicle 2 (the larger error) tracks
    assert s["max_tracking_error_m"] == pytest.approx(0.3 * np.abs(np.sin(t_track)).max())
    assert s["gamma_packets_sent"] == 1000 and s["gamma_loss_fraction"] == pytest.approx(0.1)
    assert s["loop_rate_hz"] == pytest.approx(RATE)
    assert s["loop_jitter_p99_s"] == pytest.approx(0.002)
    # γ_2 lags by 0.5 e^{−2t}: below 0.1 from t = ln(5)/2 on, and |γ̇ − 1| likewise.
    assert s["coordination_time_s"] == pytest.approx(math.log(5) / 2, abs=0.03)
    assert s["max_coordination_error"] < 0.1
    assert s["min_mu_hat"] == pytest.approx(1.0)  # two vehicles hearing each other
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk == json.loads(json.dumps(s))
    md = (tmp_path / "report.md").read_text()
    assert "a note" in md and "![" in md
    for png in ("paths_3d.png", "gamma.png", "separation.png", "mu_hat.png"):
        assert (tmp_path / png).stat().st_size > 5000


def test_figures_cite_the_thesis_figures_they_reproduce(tmp_path):
    """Each figure names its counterpart in the thesis: γ, γ̇, γ̈ are Figs. 6.3–6.5 (a–c),
    ‖x_cd‖ Fig. 6.6, μ̂ Fig. 6.2, the minimum distance (6.11) Fig. 6.7, ‖e_p‖ Figs. 5.5a/5.8a,
    the paths Figs. 5.3b / 6.1."""
    write_logs(tmp_path)
    build_report(tmp_path)
    titles = dict(re.findall(r"!\[(.*?)\]\((.*?)\)", (tmp_path / "report.md").read_text()))
    figure_of = {png: title for title, png in titles.items()}
    expected = {"paths_3d.png": "Fig. 5.3b", "paths_2d.png": "Fig. 6.1",
                "gamma.png": "Figs. 6.3–6.5", "coordination_error.png": "Fig. 6.6",
                "tracking_error.png": "Figs. 5.5a, 5.8a", "mu_hat.png": "Fig. 6.2",
                "separation.png": "Fig. 6.7"}
    assert set(figure_of) == set(expected)
    for png, fig in expected.items():
        assert f"({fig})" in figure_of[png] or f", {fig})" in figure_of[png], figure_of[png]


def test_one_way_link_halves_mu_hat(tmp_path):
    write_logs(tmp_path, one_way=True)
    assert build_report(tmp_path)["min_mu_hat"] == pytest.approx(0.5)


def test_not_a_run_directory_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="run.json: missing"):
        build_report(tmp_path)
    (tmp_path / "run.json").write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        build_report(tmp_path)
    with pytest.raises(ValueError, match="not a directory"):
        build_report(tmp_path / "nope")


def _rewrite_run(run_dir, **changes):
    info = dataclasses.replace(read_run_info(run_dir), **changes)
    write_run_info(run_dir, info)


def test_a_vehicle_that_failsafed_after_its_goal_did_not_arrive_on_its_own(tmp_path):
    """Both vehicles reach HOLD in the logs, but vehicle 2 ended in PX4's failsafe (its
    heartbeat lost, as under an overloaded mock): it is not counted as arrived, the
    failsafe is counted, and `coopmav report` exits 1 naming it next to what PX4 said."""
    write_logs(tmp_path)
    _rewrite_run(tmp_path, outcomes={1: {"phase": "done", "reason": "landed"},
                                     2: {"phase": "failsafe", "reason": "heartbeat lost"}},
                 statustexts={2: ((3.5, 2, "Failsafe activated"), (3.6, 6, "Takeoff"),
                                  (30.0, 4, "long after"))},
                 mock_min_speed_fraction=0.5)
    s = build_report(tmp_path)
    assert (s["vehicles_arrived"], s["vehicles_failsafe"], s["vehicles_aborted"]) == (1, 1, 0)
    assert s["arrival_spread_s"] == 0.0  # only vehicle 1 arrived
    assert s["outcomes"]["2"]["px4"] == []  # no stop event in the hand-made log
    assert s["mock_fell_behind_real_time"] and s["mock_min_speed_fraction"] == 0.5
    assert s["autopilot_warnings"] == 2
    md = (tmp_path / "report.md").read_text()
    assert "| vehicles arrived | 1 / 2 |" in md
    assert "| vehicles ended in failsafe / aborted | 1 / 0 |" in md
    assert "CRITICAL: Failsafe activated" in md


def test_report_exit_status_and_printed_paths_tell_the_truth(tmp_path, capsys):
    from groundstation.cli import main

    write_logs(tmp_path)
    assert main(["report", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert f"report: {tmp_path / 'report.md'}" in out and (tmp_path / "report.md").exists()
    _rewrite_run(tmp_path, outcomes={1: {"phase": "done", "reason": "landed"},
                                     2: {"phase": "failsafe", "reason": "heartbeat lost"}})
    assert main(["report", str(tmp_path)]) == 1
    assert "vehicle 2: failsafe: heartbeat lost" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["report", str(empty)]) == 2
    captured = capsys.readouterr()
    assert "run.json: missing" in captured.err and "report:" not in captured.out


def test_finish_prints_a_failed_report_and_names_no_file(tmp_path, capsys):
    from groundstation.cli import _finish

    assert _finish("fly", {"error": "ValueError: boom"}, tmp_path) == 1
    captured = capsys.readouterr()
    assert "report not written: ValueError: boom" in captured.err
    assert "report:" not in captured.out


def test_one_vehicle_run_gets_a_full_report(tmp_path):
    write_logs(tmp_path)
    for path in tmp_path.glob("*_2.jsonl"):
        path.unlink()
    _rewrite_run(tmp_path, vehicle_ids=(1,), outcomes={1: {"phase": "done",
                                                           "reason": "landed"}})
    s = build_report(tmp_path)
    assert s["vehicles"] == s["vehicles_arrived"] == 1
    assert s["min_separation_m"] is None and s["max_coordination_error"] is None
    assert s["max_tracking_error_m"] == pytest.approx(0.1 * np.abs(np.sin(
        np.arange(0.0, 3.0 - 1e-9, 1.0 / RATE))).max())
    for png in ("paths_3d.png", "tracking_error.png", "separation.png"):
        assert (tmp_path / png).stat().st_size > 5000


def test_a_run_where_nothing_flew_still_reports_outcomes_and_messages(tmp_path):
    refused = "arm refused: MAV_RESULT_TEMPORARILY_REJECTED"
    for vid in (1, 2):
        log = CycleLog(tmp_path / f"vehicle_{vid}.jsonl")
        log.event(2.0, "phase", "prestream")
        log.event(4.1, "stop", refused)
        log.close()
    write_run_info(tmp_path, RunInfo(
        "fly", "refused", (1, 2), 1.0, RATE, 0, 0,
        {vid: {"phase": "aborted", "reason": refused} for vid in (1, 2)},
        statustexts={1: ((4.1, 2, "Arm auth: No response"),
                         (4.15, 2, "Arming denied: Resolve system health failures first"))}))
    s = build_report(tmp_path)
    assert s["vehicles_arrived"] == 0 and s["vehicles_aborted"] == 2
    assert s["min_separation_m"] is None and s["outcomes"]["2"]["px4"] == []
    assert s["outcomes"]["1"]["px4"] == ["Arm auth: No response",
                                         "Arming denied: Resolve system health failures first"]
    md = (tmp_path / "report.md").read_text()
    assert "arm refused" in md and "Arm auth: No response" in md and "no figures" in md


def test_sensors_the_autopilot_reported_unhealthy_are_named_per_vehicle(tmp_path):
    """The link's "health" events (SYS_STATUS's unhealthy set changed) reach the summary per
    vehicle and the report's figures table; a run without any says "none"."""
    write_logs(tmp_path)
    assert build_report(tmp_path)["outcomes"]["1"]["health"] == []
    assert "| sensors the autopilot reported unhealthy (SYS_STATUS) | none |" in (
        tmp_path / "report.md").read_text()
    with (tmp_path / "vehicle_2.jsonl").open("a") as f:
        for t, detail in ((2.0, "unhealthy: barometer"), (2.5, "unhealthy: barometer, GPS")):
            f.write(json.dumps({"kind": "event", "t": t, "event": "health", "detail": detail})
                    + "\n")
    s = build_report(tmp_path)
    assert s["outcomes"]["2"]["health"] == ["unhealthy: barometer", "unhealthy: barometer, GPS"]
    assert s["outcomes"]["1"]["health"] == []
    assert ("| sensors the autopilot reported unhealthy (SYS_STATUS) | vehicle 2: unhealthy: "
            "barometer → unhealthy: barometer, GPS |") in (tmp_path / "report.md").read_text()
