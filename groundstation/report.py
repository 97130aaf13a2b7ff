"""Run report from logs: report.md + PNG figures + summary.json (`coopmav report RUN_DIR`).

A run directory (written by `groundstation.fly` for a flight or `groundstation.simulate`
for an in-process run) holds::

    run.json              RunInfo: kind, mission, vehicle ids, E, rate, γ packet counts,
                          per-vehicle outcome
    plan.json             the plan flown
    vehicle_<id>.jsonl    the agent's CycleLog (cycles + events)
    gamma_<id>.jsonl      the coordinator's history (γ, γ̇, γ̈, neighbours, ‖e_p‖, offset)
    telemetry.tlog        MAVLink telemetry (flights only)

Figures, each titled with the thesis figure it corresponds to: desired vs actual paths in
3-D and 2-D (Figs. 5.3, 6.1); γ, γ̇, γ̈ per vehicle (Figs. 6.3–6.5); ‖x_cd‖ = ‖[Qξ; γ̇ − 1]‖
(Fig. 6.6, ξ = γ − offset); the VT tracking error ‖e_p‖ (Figs. 5.5a, 5.8a); μ̂(t) from the
neighbour sets (Assumption 1, window 1 s, Fig. 6.2); minimum inter-vehicle distance (6.11)
against E (Fig. 6.7).

Metrics are computed on a common time grid (the run's control period), each vehicle's
series interpolated inside its own logged span and NaN outside it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from coordination.coordinator import read_gamma_history
from coordination.law import coordination_error
from coordination.topology import QosEstimator
from offboard.cycle_log import read_cycle_log
from offboard.link import WARNING_SEVERITY, severity_name

#: A vehicle counts as converged once |ξ_i − ξ_j| and |γ̇_i − 1| are all below this.
CONVERGED_TOL = 0.1
#: Window T (s) of the QoS estimate μ̂ (thesis chapter 6 uses T = 1 s).
QOS_WINDOW_S = 1.0
#: Phases in which the vehicle flies the mission (separation and paths are taken there);
#: "resume" hovers in the air after a telemetry stall (`offboard.agent`).
FLYING = ("transit", "track", "hold", "resume")
#: Outcomes of a vehicle whose mission did not end under coopmav's control: it does not
#: count as arrived whatever phases it reached.
STOPPED_PHASES = ("failsafe", "aborted")
#: A mock fleet that kept less than this fraction of its requested speed fell behind real
#: time (`sitl_mock.fleet.BEHIND_FACTOR`).
MOCK_BEHIND_FRACTION = 0.9


@dataclass(frozen=True)
class RunInfo:
    """run.json: what ran. kind "fly" | "simulate"; outcomes: id → {"phase", "reason"};
    notes: free-text lines for the report (faults, warnings). γ packets: sent, lost (never
    arrived: sequence gaps not filled later), rejected (stale, duplicate, malformed, another
    mission, implausible), spoofed (not from whom they claimed: unknown id or address, bad
    or missing signature), out of order (arrived after a newer one); gamma_links: the same
    per receiver and sender, {"rx": {"tx": {accepted, lost, out_of_order, implausible,
    spoofed}}} (`groundstation.fly.gamma_counts`). statustexts: id → what the autopilot
    said (STATUSTEXT: clock time s, MAV_SEVERITY, text); mock_min_speed_fraction: for a
    mock fleet, the least fraction of its requested speed it kept (< 0.9: it fell behind
    real time); clock: how an agent set its mission clock (`source` "host" or the clock
    server's address, `offset_s` and `error_bound_s` to it); tracking_allowance_m: the
    plan's `separation.tracking_allowance` (the curves keep separation_m + 2 of it)."""

    kind: str
    mission: str
    vehicle_ids: tuple[int, ...]
    separation_m: float
    rate_hz: float
    gamma_packets_sent: int
    gamma_packets_lost: int
    outcomes: Mapping[int, Mapping[str, Any]] = field(default_factory=dict)
    notes: tuple[str, ...] = ()
    gamma_packets_rejected: int = 0
    gamma_packets_spoofed: int = 0
    gamma_packets_out_of_order: int = 0
    gamma_links: Mapping[str, Mapping[str, Mapping[str, int]]] = field(default_factory=dict)
    statustexts: Mapping[int, tuple[tuple[float, int, str], ...]] = field(default_factory=dict)
    mock_min_speed_fraction: float | None = None
    clock: Mapping[str, Any] = field(default_factory=dict)
    tracking_allowance_m: float = 0.0


def write_run_info(run_dir: str | Path, info: RunInfo) -> None:
    d = asdict(info)
    d["outcomes"] = {str(k): dict(v) for k, v in info.outcomes.items()}
    d["statustexts"] = {str(k): [list(m) for m in v] for k, v in info.statustexts.items()}
    Path(run_dir, "run.json").write_text(json.dumps(d, indent=1))


def read_run_info(run_dir: str | Path) -> RunInfo:
    path = Path(run_dir, "run.json")
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"report: {path}: missing (not a coopmav run directory)") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"report: {path}: not valid JSON: {exc}") from exc
    try:
        return RunInfo(kind=d["kind"], mission=d["mission"],
                       vehicle_ids=tuple(int(v) for v in d["vehicle_ids"]),
                       separation_m=float(d["separation_m"]), rate_hz=float(d["rate_hz"]),
                       gamma_packets_sent=int(d["gamma_packets_sent"]),
                       gamma_packets_lost=int(d["gamma_packets_lost"]),
                       gamma_packets_rejected=int(d.get("gamma_packets_rejected", 0)),
                       gamma_packets_spoofed=int(d.get("gamma_packets_spoofed", 0)),
                       gamma_packets_out_of_order=int(d.get("gamma_packets_out_of_order", 0)),
                       gamma_links=d.get("gamma_links", {}),
                       outcomes={int(k): v for k, v in d.get("outcomes", {}).items()},
                       notes=tuple(d.get("notes", ())),
                       statustexts={int(k): tuple((float(t), int(sev), str(text))
                                                  for t, sev, text in v)
                                    for k, v in d.get("statustexts", {}).items()},
                       mock_min_speed_fraction=d.get("mock_min_speed_fraction"),
                       clock=d.get("clock", {}),
                       tracking_allowance_m=float(d.get("tracking_allowance_m", 0.0)))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"report: {path}: bad field: {exc}") from exc


@dataclass(frozen=True)
class VehicleSeries:
    """One vehicle's logs: cycle arrays (k,) / (k, 3), events, γ history arrays."""

    vehicle_id: int
    cycles: dict[str, np.ndarray]
    events: list[dict]
    gamma: dict[str, Any]
    """γ history: arrays by field, and "neighbours", the heard ids (a tuple per record)."""

    def phase_time(self, phase: str) -> float:
        """Clock time the vehicle entered `phase` (NaN if never)."""
        for e in self.events:
            if e["event"] == "phase" and e["detail"] == phase:
                return float(e["t"])
        return math.nan

    def stop_reason(self) -> str:
        for e in self.events:
            if e["event"] == "stop":
                return str(e["detail"])
        return ""

    def stop_time(self) -> float:
        """Clock time the agent stopped (NaN if it never did)."""
        for e in self.events:
            if e["event"] == "stop":
                return float(e["t"])
        return math.nan


#: PX4's words around a vehicle's stop: refusals/warnings (MAV_SEVERITY ≤ WARNING) from this
#: long before it to this long after it (s) are put next to coopmav's reason.
PX4_WORDS_BEFORE_S, PX4_WORDS_AFTER_S = 5.0, 2.0


def px4_words_at(messages, t_stop: float) -> list[str]:
    """The autopilot's refusals and warnings around t_stop (see PX4_WORDS_*), in order,
    repeats once."""
    if math.isnan(t_stop):
        return []
    said = [text for t, sev, text in messages if sev <= WARNING_SEVERITY
            and t_stop - PX4_WORDS_BEFORE_S <= t <= t_stop + PX4_WORDS_AFTER_S]
    return list(dict.fromkeys(said))


def load_vehicle(run_dir: Path, vid: int) -> VehicleSeries:
    """Read vehicle_<vid>.jsonl and gamma_<vid>.jsonl (missing files give empty series)."""
    arrays, events = read_cycle_log(run_dir / f"vehicle_{vid}.jsonl")
    path = run_dir / f"gamma_{vid}.jsonl"
    grecs = read_gamma_history(path) if path.exists() else []
    gamma: dict[str, Any] = {key: np.array([getattr(g, key) for g in grecs], dtype=float)
             for key in ("t", "gamma", "gamma_dot", "gamma_ddot", "e_p_norm", "offset")}
    gamma["neighbours"] = [g.neighbours for g in grecs]
    return VehicleSeries(vid, arrays, events, gamma)


def _interp(t_grid: np.ndarray, t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """y(t) on t_grid inside [t[0], t[-1]], NaN outside; y (k,) or (k, d)."""
    if t.size == 0:
        shape = (t_grid.size,) + y.shape[1:]
        return np.full(shape, np.nan)
    y2 = y.reshape(t.size, -1)
    out = np.column_stack([np.interp(t_grid, t, y2[:, j]) for j in range(y2.shape[1])])
    out[(t_grid < t[0]) | (t_grid > t[-1])] = np.nan
    return out.reshape((t_grid.size,) + y.shape[1:])


@dataclass(frozen=True)
class Timeline:
    """Fleet series on a common grid t (K,): p, p_d (K, n, 3) where flying, γ, γ̇, γ̈,
    offset (K, n) while coordinating, e_p (K, n), mu_hat (K,)."""

    t: np.ndarray
    p_enu: np.ndarray
    p_d_enu: np.ndarray
    gamma: np.ndarray
    gamma_dot: np.ndarray
    gamma_ddot: np.ndarray
    offset: np.ndarray
    e_p: np.ndarray
    mu_hat: np.ndarray


def build_timeline(series: list[VehicleSeries], rate_hz: float) -> Timeline:
    """Resample every vehicle onto one grid spanning all flying cycles. When no vehicle
    flew (refused before taking off), the grid is the single instant of the first thing
    logged, every series NaN: the report then has outcomes and messages, no figures."""
    spans = []
    for s in series:
        if s.cycles:
            fly = np.isin(s.cycles["phase"], FLYING)
            if fly.any():
                spans.append((s.cycles["t"][fly][0], s.cycles["t"][fly][-1]))
    if spans:
        t0, t1 = min(a for a, _ in spans), max(b for _, b in spans)
        t = np.arange(t0, t1 + 0.5 / rate_hz, 1.0 / rate_hz)
    else:
        logged = [float(e["t"]) for s in series for e in s.events]
        t = np.array([min(logged, default=0.0)])
        series = [dataclasses.replace(s, cycles={}) for s in series]
    n, K = len(series), t.size
    p, pd = np.full((K, n, 3), np.nan), np.full((K, n, 3), np.nan)
    g, gd, gdd, off, ep = (np.full((K, n), np.nan) for _ in range(5))
    for i, s in enumerate(series):
        if s.cycles:
            fly = np.isin(s.cycles["phase"], FLYING)
            tc = s.cycles["t"][fly]
            p[:, i] = _interp(t, tc, s.cycles["p_enu"][fly])
            pd[:, i] = _interp(t, tc, s.cycles["p_d_enu"][fly])
        tg = s.gamma["t"]
        for dst, key in ((g, "gamma"), (gd, "gamma_dot"), (gdd, "gamma_ddot"), (off, "offset"),
                         (ep, "e_p_norm")):
            dst[:, i] = _interp(t, tg, s.gamma[key])
    # μ̂ from the neighbour sets: i hears j at t if j is in i's latest record (zero-order hold).
    ids = [s.vehicle_id for s in series]
    qos = QosEstimator(n, QOS_WINDOW_S) if n > 1 else None
    mu = np.full(K, np.nan)
    for k in range(K):
        if qos is None:
            break
        adj = np.zeros((n, n), dtype=bool)
        for i, s in enumerate(series):
            tg = s.gamma["t"]
            j = int(np.searchsorted(tg, t[k], side="right")) - 1
            if j >= 0 and t[k] - tg[j] <= 0.5:
                for vid in s.gamma["neighbours"][j]:
                    if vid in ids:
                        adj[i, ids.index(vid)] = True
        qos.update(float(t[k]), adj)
        mu[k] = qos.mu_hat()
    return Timeline(t, p, pd, g, gd, gdd, off, ep, mu)


def _pairwise_min(p: np.ndarray) -> np.ndarray:
    """Minimum inter-vehicle distance at each sample of p (K, n, 3), NaN-aware, (K,): NaN
    where fewer than two vehicles have a position (always, for a one-vehicle run)."""
    n = p.shape[1]
    if n < 2:
        return np.full(p.shape[0], np.nan)
    d = np.linalg.norm(p[:, :, None, :] - p[:, None, :, :], axis=-1)
    d[:, np.arange(n), np.arange(n)] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        valid = ~np.all(np.isnan(d.reshape(d.shape[0], -1)), axis=1)
        out = np.full(d.shape[0], np.nan)
        if valid.any():
            out[valid] = np.nanmin(d[valid].reshape(valid.sum(), -1), axis=1)
    return out


def _x_cd(tl: Timeline) -> np.ndarray:
    """‖x_cd‖ over the vehicles coordinating at each sample (NaN with fewer than 2)."""
    out = np.full(tl.t.size, np.nan)
    for k in range(tl.t.size):
        m = ~np.isnan(tl.gamma[k])
        if m.sum() >= 2:
            out[k] = coordination_error(tl.gamma[k, m], tl.gamma_dot[k, m], tl.offset[k, m])
    return out


def _spread(tl: Timeline) -> tuple[np.ndarray, np.ndarray]:
    """max_ij |ξ_i − ξ_j| and max_i |γ̇_i − 1| per sample (NaN with fewer than 2)."""
    xi = tl.gamma - tl.offset
    with warnings.catch_warnings():  # rows with < 2 vehicles are all-NaN: masked below
        warnings.simplefilter("ignore", RuntimeWarning)
        cnt = np.sum(~np.isnan(xi), axis=1)
        spread = np.where(cnt >= 2, np.nanmax(xi, axis=1) - np.nanmin(xi, axis=1), np.nan)
        rate = np.where(cnt >= 2, np.nanmax(np.abs(tl.gamma_dot - 1.0), axis=1), np.nan)
    return spread, rate


def summarize(info: RunInfo, series: list[VehicleSeries], tl: Timeline) -> dict:
    """The summary.json figures (see module docstring)."""
    arrivals = {s.vehicle_id: s.phase_time("hold") for s in series}
    phases = {s.vehicle_id: info.outcomes.get(s.vehicle_id, {}).get("phase", "unknown")
              for s in series}
    # Arrived on its own: reached its goal (HOLD) and the agent ended the mission itself. A
    # vehicle whose run ended in a failsafe (PX4 took over, its heartbeat was lost) or an
    # abort reached HOLD perhaps, but the mission did not finish there under coopmav.
    arrived = [t for vid, t in arrivals.items()
               if not math.isnan(t) and phases[vid] not in STOPPED_PHASES]
    track_e = []
    for s in series:
        if s.cycles:
            m = (s.cycles["phase"] == "track") & ~np.asarray(s.cycles["hold"], dtype=bool)
            if m.any():
                track_e.append(float(np.max(np.linalg.norm(s.cycles["e_p_enu"][m], axis=1))))
    spread, rate = _spread(tl)
    # On-line offset changes (phase changes) restart convergence: look after the last one.
    changed = np.any(np.abs(np.diff(np.nan_to_num(tl.offset), axis=0)) > 1e-9, axis=1)
    t_change = tl.t[1:][changed][-1] if changed.any() else -math.inf
    ok = (spread < CONVERGED_TOL) & (rate < CONVERGED_TOL) & (tl.t >= t_change)
    t_conv = float(tl.t[np.argmax(ok)]) if ok.any() else math.nan
    starts = [s.phase_time("track") for s in series]
    started = [t for t in starts if not math.isnan(t)]
    t_ref = min(started, default=float(tl.t[0]))
    # μ̂ is a sliding-window mean: it speaks for the fleet one window after the last
    # vehicle began tracking (a late starter is a fault the γ law handles, not a lost link).
    t_all = max(started, default=float(tl.t[0]))
    coordinating = np.sum(~np.isnan(tl.gamma), axis=1) >= 2
    mu_window = coordinating & (tl.t >= t_all + QOS_WINDOW_S) & ~np.isnan(tl.mu_hat)
    after = tl.t >= t_conv if ok.any() else np.zeros(tl.t.size, bool)
    max_coord = float(np.nanmax(spread[after])) if np.any(after & ~np.isnan(spread)) else None
    sep = _pairwise_min(tl.p_enu)
    rates, jitters = [], []
    for s in series:
        if s.cycles and s.cycles["t"].size > 2:
            rates.append(1.0 / float(np.median(np.diff(s.cycles["t"]))))
            jitters.append(float(np.percentile(np.abs(s.cycles["jitter_s"]), 99)))
    sent, lost = info.gamma_packets_sent, info.gamma_packets_lost

    def num(x):
        return None if x is None or not math.isfinite(x) else float(x)

    return {
        "kind": info.kind,
        "mission": info.mission,
        "vehicles": len(info.vehicle_ids),
        "vehicles_arrived": len(arrived),
        "vehicles_failsafe": sum(p == "failsafe" for p in phases.values()),
        "vehicles_aborted": sum(p == "aborted" for p in phases.values()),
        "arrival_times_s": {str(k): num(v) for k, v in arrivals.items()},
        "arrival_spread_s": num(max(arrived) - min(arrived)) if arrived else None,
        "track_start_s": num(t_ref),
        "coordination_time_s": num(t_conv - t_ref) if ok.any() else None,
        "max_coordination_error": num(max_coord),
        "min_separation_m": num(float(np.nanmin(sep))) if np.any(~np.isnan(sep)) else None,
        "separation_required_m": info.separation_m,
        "separation_planned_m": info.separation_m + 2.0 * info.tracking_allowance_m,
        "tracking_allowance_m": info.tracking_allowance_m,
        "max_tracking_error_m": num(max(track_e)) if track_e else None,
        "loop_rate_hz": num(float(np.median(rates))) if rates else None,
        "loop_jitter_p99_s": num(max(jitters)) if jitters else None,
        "gamma_packets_sent": sent,
        "gamma_packets_lost": lost,
        "gamma_loss_fraction": num(lost / sent) if sent else None,
        "gamma_packets_rejected": info.gamma_packets_rejected,
        "gamma_packets_spoofed": info.gamma_packets_spoofed,
        "gamma_packets_out_of_order": info.gamma_packets_out_of_order,
        "gamma_links": info.gamma_links,
        "min_mu_hat": num(float(tl.mu_hat[mu_window].min())) if mu_window.any() else None,
        "outcomes": {str(s.vehicle_id): {
            "phase": info.outcomes.get(s.vehicle_id, {}).get("phase", "unknown"),
            "reason": info.outcomes.get(s.vehicle_id, {}).get("reason", s.stop_reason()),
            "px4": px4_words_at(info.statustexts.get(s.vehicle_id, ()), s.stop_time()),
            "health": [e["detail"] for e in s.events if e["event"] == "health"]}
            for s in series},
        "autopilot_warnings": sum(sev <= WARNING_SEVERITY for msgs in info.statustexts.values()
                                  for _, sev, _ in msgs),
        "mock_min_speed_fraction": info.mock_min_speed_fraction,
        "mock_fell_behind_real_time": (None if info.mock_min_speed_fraction is None
                                      else info.mock_min_speed_fraction < MOCK_BEHIND_FRACTION),
    }


#: Resolution of the report's PNGs (dots per inch).
FIGURE_DPI = 90


def _figures(run_dir: Path, info: RunInfo, tl: Timeline, t_ref: float) -> list[tuple[str, str]]:
    """Write the report's PNGs (module docstring) into run_dir; (file name, title) each.

    matplotlib's object API (`Figure` on an Agg canvas, no pyplot state), each figure laid
    out once (`Figure.tight_layout`) and drawn once, straight into its PNG at `FIGURE_DPI`
    (`FigureCanvasAgg.print_png`): `Figure.savefig` after a tight layout draws it twice, as
    `tight_layout` leaves a placeholder layout engine, for which `print_figure` first draws
    the figure to place its artists (matplotlib 3.11). `bench/bench_report.py`, the
    chapter 6 run: the seven figures 0.87 of the time they took drawn twice (1.05 against
    1.22 s, load 2.5-3.3), 0.76 on a 180 s flight."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ids = info.vehicle_ids
    t = tl.t - t_ref  # seconds since tracking began (negative: staging)
    out: list[tuple[str, str]] = []

    def figure(width_in: float, height_in: float) -> Figure:
        return Figure(figsize=(width_in, height_in), dpi=FIGURE_DPI)

    def save(fig: Figure, name: str, title: str) -> None:
        canvas = FigureCanvasAgg(fig)  # before the layout, whose text extents its renderer measures
        fig.tight_layout()
        canvas.print_png(run_dir / name)
        out.append((name, title))

    fig = figure(7, 6)
    ax = fig.add_subplot(projection="3d")
    for i, vid in enumerate(ids):
        (line,) = ax.plot(*tl.p_enu[:, i].T, label=f"{vid}")
        ax.plot(*tl.p_d_enu[:, i].T, "--", color=line.get_color(), lw=0.8)
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_zlabel("z up (m)")
    ax.legend(fontsize=7, ncol=2)
    save(fig, "paths_3d.png", "Desired (dashed) vs actual paths, 3-D (Fig. 5.3b)")
    fig = figure(6, 6)
    ax = fig.subplots()
    for i, vid in enumerate(ids):
        (line,) = ax.plot(tl.p_enu[:, i, 0], tl.p_enu[:, i, 1], label=f"{vid}")
        ax.plot(tl.p_d_enu[:, i, 0], tl.p_d_enu[:, i, 1], "--", color=line.get_color(), lw=0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.legend(fontsize=7, ncol=2)
    save(fig, "paths_2d.png", "Desired (dashed) vs actual paths, top view (Fig. 6.1)")
    fig = figure(7, 7)
    axes = fig.subplots(3, 1, sharex=True)
    for i, vid in enumerate(ids):
        for ax, y in zip(axes, (tl.gamma, tl.gamma_dot, tl.gamma_ddot), strict=True):
            ax.plot(t, y[:, i], label=f"{vid}")
    for ax, lab in zip(axes, ("γ (s)", "γ̇", "γ̈ (1/s)"), strict=True):
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=4)
    axes[-1].set_xlabel("t since tracking began (s)")
    save(fig, "gamma.png", "Virtual time γ and its rates (Figs. 6.3–6.5)")
    for name, y, lab, title in (
        ("coordination_error.png", _x_cd(tl), "‖x_cd‖", "Coordination error ‖x_cd‖ (Fig. 6.6)"),
        ("tracking_error.png", tl.e_p, "‖e_p‖ (m)", "VT tracking error ‖e_p‖ (Figs. 5.5a, 5.8a)"),
        ("mu_hat.png", tl.mu_hat, "μ̂", "QoS estimate μ̂(t), T = 1 s (Assumption 1, Fig. 6.2)"),
    ):
        fig = figure(7, 3)
        ax = fig.subplots()
        if y.ndim == 2:
            for i, vid in enumerate(ids):
                ax.plot(t, y[:, i], label=f"{vid}")
            ax.legend(fontsize=7, ncol=4)
        else:
            ax.plot(t, y)
        ax.set_xlabel("t since tracking began (s)")
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
        save(fig, name, title)
    fig = figure(7, 3)
    ax = fig.subplots()
    ax.plot(t, _pairwise_min(tl.p_enu), label="min ‖p_i − p_j‖")
    ax.axhline(info.separation_m, color="r", ls="--", label=f"E = {info.separation_m:g} m")
    ax.set_xlabel("t since tracking began (s)")
    ax.set_ylabel("m")
    ax.legend()
    ax.grid(alpha=0.3)
    save(fig, "separation.png", "Minimum inter-vehicle distance (6.11) vs E (Fig. 6.7)")
    return out


def _cell(text: str) -> str:
    """Text for a markdown table cell."""
    return text.replace("|", "\\|").replace("\n", " ")


def _fmt(x, unit: str = "") -> str:
    if x is None:
        return "—"
    if isinstance(x, float):
        return f"{x:.3g}{unit}"
    return f"{x}{unit}"


def build_report(run_dir: str | Path) -> dict:
    """Read the logs in `run_dir`, write report.md, the PNGs and summary.json; return the
    summary dict. ValueError when run_dir is not a run directory."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"report: {run_dir}: not a directory")
    info = read_run_info(run_dir)
    series = [load_vehicle(run_dir, vid) for vid in info.vehicle_ids]
    tl = build_timeline(series, info.rate_hz)
    summary = summarize(info, series, tl)
    Path(run_dir, "summary.json").write_text(json.dumps(summary, indent=1))
    flew = bool(np.any(~np.isnan(tl.p_enu)))
    figures = _figures(run_dir, info, tl, summary["track_start_s"]) if flew else []
    s = summary
    rows = [
        ("vehicles arrived", f"{s['vehicles_arrived']} / {s['vehicles']}"),
        ("vehicles ended in failsafe / aborted",
         f"{s['vehicles_failsafe']} / {s['vehicles_aborted']}"),
        ("arrival-time spread", _fmt(s["arrival_spread_s"], " s")),
        ("coordination reached (after tracking began)", _fmt(s["coordination_time_s"], " s")),
        ("max coordination error after convergence (max |ξ_i − ξ_j|)",
         _fmt(s["max_coordination_error"], " s")),
        ("min separation", f"{_fmt(s['min_separation_m'], ' m')} (E = {info.separation_m:g} m"
         + (f"; planned {s['separation_planned_m']:g} m with a tracking allowance of "
            f"{info.tracking_allowance_m:g} m per vehicle)" if info.tracking_allowance_m
            else ")")),
        ("max tracking error ‖e_p‖ (track)", _fmt(s["max_tracking_error_m"], " m")),
        ("loop rate (median)", _fmt(s["loop_rate_hz"], " Hz")),
        ("loop jitter p99", _fmt(s["loop_jitter_p99_s"], " s")),
        ("γ packets sent / lost", f"{s['gamma_packets_sent']} / {s['gamma_packets_lost']}"),
        ("γ packets rejected / spoofed / out of order",
         f"{s['gamma_packets_rejected']} / {s['gamma_packets_spoofed']} / "
         f"{s['gamma_packets_out_of_order']}"),
        ("min μ̂ (while coordinating, T = 1 s)", _fmt(s["min_mu_hat"])),
        ("autopilot refusals / warnings (STATUSTEXT ≤ WARNING)", _fmt(s["autopilot_warnings"])),
        ("sensors the autopilot reported unhealthy (SYS_STATUS)", "; ".join(
            f"vehicle {vid}: {' → '.join(o['health'])}" for vid, o in s["outcomes"].items()
            if o["health"]) or "none"),
    ]
    if s["mock_fell_behind_real_time"]:
        rows.append(("mock autopilot pace (least fraction of the requested speed)",
                     f"{s['mock_min_speed_fraction']:.2f}: fell behind real time"))
    lines = [f"# coopmav {info.kind} report: {info.mission}", "",
             "| figure | value |", "| --- | --- |"]
    lines += [f"| {a} | {b} |" for a, b in rows]
    lines += ["", "## Vehicles", "", "| id | arrival (s after tracking began) | outcome | "
              "coopmav's reason | the autopilot said |", "| --- | --- | --- | --- | --- |"]
    t0 = s["track_start_s"]
    for vid in info.vehicle_ids:
        arr = s["arrival_times_s"][str(vid)]
        o = s["outcomes"][str(vid)]
        lines.append(f"| {vid} | {_fmt(None if arr is None else arr - t0)} | {o['phase']} | "
                     f"{_cell(o['reason'])} | {_cell(' / '.join(o['px4']) or '—')} |")
    if info.gamma_links:
        lines += ["", "## γ links (receiver ← sender)", "",
                  "| rx ← tx | accepted | lost | out of order | implausible | spoofed |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for rx, senders in info.gamma_links.items():
            for tx, c in senders.items():
                lines.append(f"| {rx} ← {tx} | {c['accepted']} | {c['lost']} | "
                             f"{c['out_of_order']} | {c['implausible']} | {c['spoofed']} |")
    if info.notes:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in info.notes]
    if any(info.statustexts.values()):
        lines += ["", "## Autopilot messages (STATUSTEXT)", ""]
        for vid in info.vehicle_ids:
            for t, sev, text in info.statustexts.get(vid, ()):
                lines.append(f"- vehicle {vid}, t = {t - t0:+.2f} s: {severity_name(sev)}: "
                             f"{text}")
    lines += ["", "## Figures", ""]
    if not flew:
        lines += ["No vehicle flew (every one stopped before its transit): no figures."]
    for name, title in figures:
        lines += [f"### {title}", "", f"![{title}]({name})", ""]
    Path(run_dir, "report.md").write_text("\n".join(lines))
    return summary
