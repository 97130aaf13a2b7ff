"""Run report from logs (groundstation.report) on hand-made logs with known answers."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from coordination.coordinator import GammaRecord, write_gamma_history
from groundstation.report import RunInfo, build_report, write_run_info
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
