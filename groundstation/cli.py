"""`coopmav` — the command line of the ground station.

    coopmav plan MISSION.yaml ...            (planner.cli)   plan and certify a mission
    coopmav sim ...                          (sitl_mock.cli) serve mock PX4 vehicles
    coopmav fly MISSION.yaml [--plan P] (--connect URL ... | --sim) [--out DIR]
    coopmav agent --plan P --vehicle K --connect URL --bind H:P --peers H:P ... --epoch T
    coopmav clock-server [--bind H:P]        the time agents share (agent --clock-server)
    coopmav simulate MISSION.yaml [--plan P] [--out DIR] [faults]
    coopmav demo [--out out/demo]            8 mock vehicles fly the square swap over MAVLink
    coopmav report RUN_DIR                   rebuild report.md / PNGs / summary.json
    coopmav view RUN_DIR [--port P]          replay a run in the web view (127.0.0.1)
    coopmav export PLAN --format F [--out D] plan.json as geojson, kml or qgc-plan files

Errors a user can act on (bad files, wrong URL or port, vehicle not answering) are printed
as one line naming the file, port or field and exit with status 2 before anything arms; an
unexpected error is one line too (status 3) — `--debug` (anywhere on the line) shows the
traceback instead. SIGINT, SIGTERM and SIGHUP all stop a flight the same way: every vehicle
still flying is landed, the run directory is written, and the status is 128 + the signal
number (130, 143, 129; `groundstation.shutdown`). `fly`, `demo` and `simulate` take `--web
[PORT]`: the web view (`groundstation.web`) on 127.0.0.1, its URL printed at the start.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from groundstation import settings
from offboard.errors import LinkError
from sitl_mock.keyfile import SigningKeys, key_option

#: Subcommands other packages provide through `register(subparsers)`: the one registry of
#: the command line besides the commands below (an import error here is a bug, not absence).
EXTERNAL_COMMANDS = ("planner.cli", "sitl_mock.cli")
GCS_PORT = 14550  # where PX4 sends its GCS stream and where GCS software listens
DEMO_SCENARIO = "square_swap_8"  # bundled with the package (`scenarios`)


def _host_port(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    try:
        value = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}") from None
    if not host or not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, value


def _peer(text: str) -> tuple[int | None, tuple[str, int]]:
    """``ID@HOST:PORT`` (that vehicle's γ address) or ``HOST:PORT`` → (id or None, address)."""
    vid, sep, rest = text.partition("@")
    if sep and not (vid.isdigit() and 1 <= int(vid) <= 255):
        raise argparse.ArgumentTypeError(f"expected ID@HOST:PORT (ID in 1..255), got {text!r}")
    return (int(vid), _host_port(rest)) if sep else (None, _host_port(text))


def _id_value(text: str) -> tuple[int, str]:
    vid, sep, value = text.partition(":")
    if not sep or not vid.isdigit():
        raise argparse.ArgumentTypeError(f"expected ID:VALUE, got {text!r}")
    return int(vid), value


def _number(text: str, ok: Callable[[float], bool], what: str) -> float:
    """`text` as a float for argparse, refused unless `ok(value)`, saying it expected `what`."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not ok(value):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return value


def _positive(text: str) -> float:
    return _number(text, lambda v: math.isfinite(v) and v > 0, "a finite number > 0")


def _nonnegative(text: str) -> float:
    return _number(text, lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0")


def _fraction(text: str) -> float:
    return _number(text, lambda v: 0.0 <= v <= 1.0, "a fraction in [0, 1]")


def _count(text: str) -> int:
    """An integer >= 1 (argparse type)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def _count_or_auto(text: str) -> int | None:
    """"auto" (None: `groundstation.layout.choose_layout` decides) or an integer >= 1."""
    return None if text == "auto" else _count(text)


def _add_flight_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("out/run"), help="run directory")
    p.add_argument("--rate", type=_positive, default=50.0, help="control rate, Hz (50)")
    p.add_argument("--hold", type=_positive, default=2.0, help="hover at the end, s (2)")
    p.add_argument("--gamma-loss", type=_fraction, default=0.0,
                   help="drop this fraction of received γ packets (fault injection)")
    p.add_argument("--signing-key", type=key_option, action="append", default=[],
                   metavar="[ID:]FILE",
                   help="MAVLink 2 signing key file (64 hex digits, chmod 600): FILE is the "
                        "mission key (every vehicle link and γ), ID:FILE vehicle ID's own "
                        "link key (repeatable); see README 'Signing'")
    p.add_argument("--link-loss", choices=settings.LINK_LOSS_CHOICES, default="land",
                   help="land: before arming, make PX4's offboard-loss failsafe land a "
                        "vehicle whose COM_OBL_RC_ACT would leave it hovering (restored "
                        "after the flight); keep: leave it (default land)")
    p.add_argument("--land-wait", type=_nonnegative, default=30.0, metavar="S",
                   help="on the way out, watch vehicles commanded to land for up to S s (30)")
    p.add_argument("--gamma-transport", choices=settings.GAMMA_TRANSPORTS, default="udp",
                   help="what carries γ between agents: udp (MAVLink frames in datagrams) "
                        "or zenoh (the same frames over Zenoh pub/sub, needs "
                        "coopmav[zenoh]; default udp)")
    p.add_argument("--velocity-blend", type=_nonnegative, default=None, metavar="K",
                   help="crossover (rad/s) of the velocity the tracking law damps: below K "
                        "the derivative of the vehicle's reported position, above it its "
                        "reported velocity; 0 = the reported velocity as it is (default: "
                        "the agent's, AgentConfig.velocity_blend_rad_s)")
    p.add_argument("--position-prediction", type=_nonnegative, default=None, metavar="S",
                   help="the tracking law takes the vehicle's position at the time it runs: "
                        "the reported sample moved on by the velocity over its age, up to "
                        "S s; 0 = the sample as it is (default: the agent's, "
                        "AgentConfig.position_prediction_max_s)")
    p.add_argument("--predict-attitude", action="store_true",
                   help="feed the tracking law the attitude predicted over PX4 SIH's rate-"
                        "loop delay (AgentConfig.inner_loop_delay_s): removes the 2 Hz "
                        "rate-command oscillation, costs some tracking (off by default)")
    p.add_argument("--estimate-hover", action=argparse.BooleanOptionalAction, default=None,
                   help="estimate each vehicle's hover thrust in flight (PX4's hover thrust "
                        "estimator, fed by the agent) and use it instead of MPC_THR_HOVER "
                        "in the thrust mapping (default: the agent's, "
                        "AgentConfig.estimate_hover_thrust)")


def _agent_overrides(args) -> dict[str, object]:
    """`AgentConfig` fields set by the flight options (`default_agent_config` overrides)."""
    from offboard.agent import PX4_SIH_INNER_LOOP_DELAY_S

    overrides: dict[str, object] = {"rate_hz": args.rate, "hold_s": args.hold}
    if args.velocity_blend is not None:
        overrides["velocity_blend_rad_s"] = args.velocity_blend
    if args.position_prediction is not None:
        overrides["position_prediction_max_s"] = args.position_prediction
    if args.predict_attitude:
        overrides["inner_loop_delay_s"] = PX4_SIH_INNER_LOOP_DELAY_S
    if args.estimate_hover is not None:
        overrides["estimate_hover_thrust"] = args.estimate_hover
    return overrides


def _add_preflight_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--origin-from-vehicle", type=int, default=None, metavar="ID",
                   help="take the mission origin from this vehicle's EKF origin (printed) "
                        "instead of the mission's origin")
    p.add_argument("--max-transit-m", type=_positive, default=settings.MAX_TRANSIT_M,
                   help="refuse when a vehicle is farther than this from its plan start "
                        f"(m, {settings.MAX_TRANSIT_M:g})")
    p.add_argument("--max-transit-speed", type=_positive, default=None,
                   help="refuse a staging transit faster than this (m/s; default: the "
                        "transit speed bound)")
    p.add_argument("--origin-tolerance-m", type=_positive, default=settings.ORIGIN_TOLERANCE_M,
                   help="refuse when a vehicle's EKF origin is farther than this from the "
                        f"mission origin (m, {settings.ORIGIN_TOLERANCE_M:g})")
    p.add_argument("--min-battery", type=_fraction_pct, default=settings.MIN_BATTERY_PCT,
                   help=f"refuse a vehicle with less charge (%%, {settings.MIN_BATTERY_PCT:g})")
    p.add_argument("--boot-timeout", type=_positive, default=settings.BOOT_TIMEOUT_S,
                   help="how long a booting vehicle is waited for "
                        f"(s, {settings.BOOT_TIMEOUT_S:g})")


def _fraction_pct(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 <= value <= 100.0:
        raise argparse.ArgumentTypeError(f"expected a percentage in [0, 100], got {text!r}")
    return value


def _flight_config(args, live: bool):
    from groundstation.fly import FlyConfig, default_agent_config
    from groundstation.staging import PreflightLimits

    limits = PreflightLimits()
    if hasattr(args, "max_transit_m"):
        limits = PreflightLimits(
            max_transit_m=args.max_transit_m, max_transit_speed_mps=args.max_transit_speed,
            origin_tolerance_m=args.origin_tolerance_m, min_battery_pct=args.min_battery,
            boot_timeout_s=args.boot_timeout)
    return FlyConfig(agent=default_agent_config(**_agent_overrides(args)),
                     gamma_drop=args.gamma_loss, live=live,
                     connect_timeout_s=getattr(args, "connect_timeout", 10.0),
                     signing=SigningKeys.from_options(args.signing_key),
                     link_loss=args.link_loss, land_wait_s=args.land_wait,
                     preflight=limits,
                     origin_from_vehicle=getattr(args, "origin_from_vehicle", None),
                     gamma_transport=args.gamma_transport,
                     agent_processes=getattr(args, "agent_processes", None) or 1)


def _progress(text: str) -> None:
    """A ground-station message (PX4's words, pre-flight waits) on stdout, as it happens."""
    print(text, flush=True)


def _print_summary(summary: dict) -> None:
    import json

    keys = ("vehicles", "vehicles_arrived", "vehicles_failsafe", "arrival_spread_s",
            "min_separation_m", "max_tracking_error_m", "max_coordination_error",
            "gamma_packets_sent", "gamma_packets_lost", "gamma_packets_rejected",
            "gamma_packets_spoofed", "gamma_packets_out_of_order", "autopilot_warnings")
    print(json.dumps({k: summary.get(k) for k in keys}, indent=1))
    if summary.get("mock_fell_behind_real_time"):
        print(f"the mock autopilot fell behind real time: it kept "
              f"{summary['mock_min_speed_fraction']:.2f} of the requested speed at worst "
              "(late heartbeats and telemetry: outcomes may be the mock's, not the flight's)")


def _finish(command: str, summary: dict, run_dir: Path) -> int:
    """Print a run's outcome and return the exit status it deserves: 1 when the report
    could not be written (the error is printed, no report path is named) or when a vehicle
    did not arrive on its own (each one's outcome is printed), else 0."""
    error = summary.get("error")
    if error is not None:
        print(f"coopmav {command}: report not written: {error} (logs in {run_dir})",
              file=sys.stderr)
        return 1
    _print_summary(summary)
    report = Path(run_dir) / "report.md"
    if report.exists():
        print(f"report: {report}")
    if summary.get("vehicles_arrived") == summary.get("vehicles"):
        return 0
    for vid, outcome in (summary.get("outcomes") or {}).items():
        if outcome.get("phase") != "done":
            px4 = " | ".join(outcome.get("px4") or ())
            print(f"coopmav {command}: vehicle {vid}: {outcome.get('phase')}: "
                  f"{outcome.get('reason')}" + (f"; PX4 says: {px4}" if px4 else ""),
                  file=sys.stderr)
    return 1


# ---------------------------------------------------------------------- web view
def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port in 0..65535, got {text!r}")
    return value


def _add_web_option(p: argparse.ArgumentParser, during: str) -> None:
    p.add_argument("--web", type=_port, nargs="?", const=0, default=None, metavar="PORT",
                   help=f"serve the web view on 127.0.0.1:PORT {during} (PORT 0 or none: a "
                        "free port; the URL is printed at the start)")


def _start_web(port: int):
    from groundstation.web import WebView

    try:
        web = WebView(port).start()
    except OSError as exc:
        raise OSError(f"--web {port}: cannot listen on 127.0.0.1:{port}: {exc}") from exc
    print(f"web view: {web.url}", flush=True)
    return web


def _with_web(command):
    """`command(args)` with `args.web_view`: the started `WebView` for --web (else None),
    stopped when the command ends."""
    def run(args) -> int:
        args.web_view = _start_web(args.web) if getattr(args, "web", None) is not None else None
        try:
            return command(args)
        finally:
            if args.web_view is not None:
                args.web_view.stop()
    return run


def _serve_replay(web, source) -> None:
    """Push `source` (a `ReplaySource`) to `web` until Ctrl-C (or SIGTERM/SIGHUP), which
    ends it normally."""
    web.show(source.plan)
    web.follow(source, "replay")
    try:  # the line says Ctrl-C is welcome: from its first byte on, it is handled here
        print(f"web view: replaying {source.info.mission} ({source.t_end - source.t_start:.1f}"
              f" s of mission time at {source.speed:g}x, looping) at {web.url} until Ctrl-C",
              flush=True)
        while True:
            time.sleep(3600.0)
    except KeyboardInterrupt:
        print("web view: stopped", flush=True)


def cmd_view(args) -> int:
    from groundstation.web import ReplaySource

    source = ReplaySource(args.run_dir, speed=args.speed)  # before anything listens
    web = _start_web(args.port)
    try:
        _serve_replay(web, source)
    finally:
        web.stop()
    return 0


# ---------------------------------------------------------------------- fly / demo
def cmd_fly(args, *, quiet_layout: bool = False) -> int:
    """`coopmav fly`; `quiet_layout`: say the layout only if it splits the work over
    processes (the demo's own lines otherwise)."""
    import dataclasses
    import signal

    from groundstation.flight_plan import load_flight_plan
    from groundstation.fly import GroundStation, fly_sim
    from groundstation.layout import choose_layout
    from groundstation.shutdown import Interrupted, describe

    fp = load_flight_plan(args.mission, args.plan)
    layout = choose_layout(len(fp.plan.ids), args.rate, os.cpu_count(), sim=args.sim,
                           agent_processes=args.agent_processes, mock_process=args.mock_process,
                           gamma_transport=args.gamma_transport, quiet=quiet_layout)
    if layout.worth_saying:
        print(layout.line(), flush=True)
    cfg = dataclasses.replace(_flight_config(args, live=not args.no_live),
                              schedules=fp.schedules, agent_processes=layout.agent_processes)
    web = getattr(args, "web_view", None)  # --web: follows the ground station once built
    if web is not None:
        web.show(fp.plan)
    if args.sim:
        result = fly_sim(fp.plan, args.out, speed_factor=args.speed_factor, config=cfg,
                         free_ports=False, say=_progress,
                         gcs_forward=args.gcs_forward or ("127.0.0.1", GCS_PORT),
                         on_start=web.attach if web is not None else None,
                         mock_process=layout.mock_process, seed=args.seed)
    else:
        urls = args.connect or [v.url for v in fp.plan.mission.vehicles]
        if any(u is None for u in urls):
            raise ValueError("fly: give --connect URL once per vehicle (or url: in the "
                             "mission's vehicles), or --sim")
        cfg = dataclasses.replace(cfg, tlog_port=args.tlog_port or None,
                                  gcs_forward=args.gcs_forward)
        from offboard.clock import ScaledClock

        gs = GroundStation(fp.plan, urls, args.out, config=cfg,
                           clock=ScaledClock(args.speed_factor), say=_progress)
        if web is not None:
            web.attach(gs)
        try:
            gs.preflight()
            result = gs.run()
        finally:
            gs.close()
    code = _finish("fly", result.summary, result.run_dir)
    for e in result.exits:
        if not e.safe:
            print(f"WARNING: {e.line()}", file=sys.stderr)
    if result.interrupted:
        signum = result.signum or signal.SIGINT
        print(f"coopmav fly: interrupted ({describe(Interrupted(signum))}): the vehicles "
              "still flying were landed", file=sys.stderr)
        return 128 + signum
    return code


#: Largest tracking error (m) the demo accepts: the mock flies with the thesis gains on
#: its EKF2-like estimate (sitl_mock.estimate.PX4_LIKE), on which the 8-vehicle demo's
#: worst vehicle tracks to 0.21-0.27 m at 10 m/s (with the position taken at the law's
#: time, `AgentConfig.position_prediction_max_s`; 0.22-0.32 m without, from one-cycle
#: jumps of v x 20 ms). PX4 SITL tracks the 4-vehicle crossing to 0.09-0.15 m
#: (bench/bench_px4.py).
DEMO_MAX_TRACKING_M = 0.3


def demo_passed(summary: dict) -> bool:
    """The demo's pass rule on a run summary: every vehicle arrives, within 0.5 s of each
    other, tracking within DEMO_MAX_TRACKING_M, and flown separation at least what the plan
    guarantees: its targets keep E, each vehicle is within e_max of its target, so
    ||p_i - p_j|| >= E - 2 e_max (m)."""
    need = ("arrival_spread_s", "min_separation_m", "max_tracking_error_m")
    if summary.get("vehicles_arrived") != summary.get("vehicles") or any(
            summary.get(k) is None for k in need):
        return False
    e_max = summary["max_tracking_error_m"]
    return (summary["arrival_spread_s"] <= 0.5 and e_max <= DEMO_MAX_TRACKING_M
            and summary["min_separation_m"] >= summary["separation_required_m"] - 2 * e_max)


def cmd_demo(args) -> int:
    import json

    import scenarios

    mission = scenarios.path(DEMO_SCENARIO)
    print(f"planning {mission.name} (8 vehicles, Bernstein N = 7, IPOPT) ...", flush=True)
    code = cmd_fly(demo_fly_args(args, mission), quiet_layout=True)
    if code > 128:  # interrupted: the vehicles were landed and the run written
        return code
    path = args.out / "summary.json"
    summary = json.loads(path.read_text()) if path.exists() else {}
    ok = bool(summary) and demo_passed(summary)
    print("demo: " + ("PASS" if ok else "FAIL") + f" (8 arrive, spread <= 0.5 s, tracking error "
          f"<= {DEMO_MAX_TRACKING_M} m, separation >= E - 2 max tracking error)")
    if not ok:
        print("demo: ran under " + run_load(summary))
    return code if code else (0 if ok else 1)


def demo_fly_args(demo_args: argparse.Namespace, mission: Path) -> argparse.Namespace:
    """The `fly` options the demo flies with: `fly MISSION --sim` with fly's own defaults
    (so an option added to `fly` needs nothing here), the demo's options over them, no
    telemetry port and no GCS relay."""
    args = build_parser(command="fly").parse_args(["fly", str(mission), "--sim"])
    for name, value in vars(demo_args).items():
        if name not in ("command", "func"):
            setattr(args, name, value)
    args.tlog_port, args.gcs_forward = None, None
    return args


def run_load(summary: dict) -> str:
    """How busy the machine was during a run, from what the run measured of itself: the
    mock's real-time factor, the agents' loop rate and jitter, and the load average."""
    def fmt(key: str, spec: str, scale: float = 1.0) -> str:
        value = summary.get(key)
        return "n/a" if value is None else format(value * scale, spec)

    load1, _, _ = os.getloadavg()
    return (f"mock real-time factor {fmt('mock_realtime_factor', '.2f')}, agent loop "
            f"{fmt('loop_rate_hz', '.1f')} Hz with p99 jitter "
            f"{fmt('loop_jitter_p99_s', '.1f', 1e3)} ms, load average {load1:.1f} on "
            f"{os.cpu_count()} cores")


# ---------------------------------------------------------------------- agent
def cmd_agent(args) -> int:
    from coordination.coordinator import (
        FLIGHT_GAINS,
        ConsensusCoordinator,
        VehicleCapability,
        gamma_limits_for_plan,
    )
    from coordination.law import CoordinationLaw
    from coordination.transport import GammaEndpoint, GammaTransport
    from groundstation.flight_plan import load_flight_plan
    from groundstation.fly import (
        AIRFRAME_PARAMS,
        controller_for,
        default_agent_config,
        gamma_counts,
        gamma_envelope,
        land_fleet,
        offboard_loss_action,
        secure_link_loss,
    )
    from groundstation.report import RunInfo, write_run_info
    from groundstation.shutdown import Interrupted, deferred, describe
    from groundstation.staging import agent_segments, check_origin, mission_origin, px4_words
    from groundstation.tlog import TlogRecorder
    from offboard.agent import VehicleAgent
    from offboard.cycle_log import CycleLog
    from offboard.link import DEFAULT_PARAMS, LinkError, VehicleLink, quiet_streams

    fp = load_flight_plan(args.mission, args.plan)
    plan = fp.plan
    if args.vehicle not in plan.ids:
        raise ValueError(f"agent: --vehicle {args.vehicle}: not in the plan (ids {plan.ids})")
    check_origin(plan.mission)
    k = plan.ids.index(args.vehicle)
    keys = _flight_config(args, live=False).signing
    tagged = {vid for vid, _ in args.peers}
    if len(tagged) > 1 and None in tagged:
        raise ValueError("agent: --peers: give every peer as ID@HOST:PORT or none")
    others = [vid for vid in plan.ids if vid != args.vehicle]
    peers: list[tuple[str, int]] | dict[int, tuple[str, int]]
    if None in tagged:
        peers = [address for _, address in args.peers]
    else:
        peers = dict(args.peers)
        if not set(peers) <= set(others):
            raise ValueError(f"agent: --peers: ids {sorted(set(peers) - set(others))} are "
                             f"not other vehicles of the plan ({others})")
    clock, clock_info = _agent_clock(args, keys.mission)
    link = VehicleLink(args.connect, clock=clock, mission_origin=mission_origin(plan),
                       target_system=args.vehicle, params=DEFAULT_PARAMS + AIRFRAME_PARAMS,
                       signing_key=keys.for_vehicle(args.vehicle), quiet_streams=quiet_streams(
                           imu=default_agent_config(**_agent_overrides(args))
                           .estimate_hover_thrust))
    law = CoordinationLaw(FLIGHT_GAINS, gamma_limits_for_plan(plan.curves, VehicleCapability()))
    segments = agent_segments(plan.curves[k], args.rate)
    envelope = gamma_envelope(law, [agent_segments(c, args.rate) for c in plan.curves],
                              fp.schedules, args.start_at)
    common = dict(peer_ids=others, rx_drop_probability=args.gamma_loss, seed=args.vehicle,
                  key=keys.mission, envelope=envelope, max_rate_hz=2.0 * args.rate)
    transport: GammaEndpoint
    if args.gamma_transport == "zenoh":
        from coordination.zenoh_transport import ZenohGammaTransport

        transport = ZenohGammaTransport(args.vehicle, clock.now, mode=args.zenoh_mode,
                                        listen=args.zenoh_listen or None,
                                        connect=args.zenoh_connect, **common)
        where = "--zenoh-listen/--zenoh-connect"
    else:
        transport = GammaTransport(args.vehicle, clock.now, bind=args.bind, peers=peers,
                                   **common)
        where = f"--bind {args.bind[0]}:{args.bind[1]}"
    coord = ConsensusCoordinator(law, transport, schedule=fp.schedules.get(args.vehicle))
    vid = args.vehicle
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tlog = None
    if args.tlog_port:
        try:
            tlog = TlogRecorder(out / f"telemetry_{vid}.tlog", args.tlog_port).start()
        except OSError as exc:
            raise ValueError(f"agent: --tlog-port {args.tlog_port}: {exc}") from exc
    agent = None
    notes: list[str] = [clock_info["line"]]
    restore = None
    error: BaseException | None = None
    try:
        try:
            link.connect(10.0)
        except LinkError as exc:
            raise ValueError(f"agent: vehicle {vid} ({args.connect}) not answering: "
                             f"{exc}") from exc
        try:
            transport.open()
        except OSError as exc:
            raise ValueError(f"agent: {where}: {exc}") from exc
        before = offboard_loss_action(link.params)
        if args.link_loss == "land":
            try:
                restore = secure_link_loss(link)
            except LinkError as exc:
                raise ValueError(f"agent: vehicle {vid} ({args.connect}): cannot make a lost "
                                 f"link land it: {exc}") from exc
        notes.append(f"offboard-loss failsafe: {before}" + (
            "" if restore is None else " would leave it in the air on a lost link: set to 4 "
            "(land) for the flight"))
        agent = VehicleAgent(link, segments, clock,
                             coordinator=coord,
                             controller=controller_for(link.params),
                             config=default_agent_config(**_agent_overrides(args)),
                             log=CycleLog(out / f"vehicle_{vid}.jsonl"),
                             start_t=args.start_at)
        agent.run(timeout_s=args.start_at - clock.now() + 3 * plan.t_final + 90)
    except BaseException as exc:  # a signal (the agent already sent NAV_LAND), or a fault
        error = exc
    with deferred() as late:  # land and write the run whatever arrives now
        exit_state = None
        if agent is not None:
            if error is not None:
                why = (f"interrupted ({describe(error)})" if isinstance(error, KeyboardInterrupt)
                       else f"agent error: {type(error).__name__}: {error}")
                agent.abort(why)
            exit_state = land_fleet({vid: link}, clock, wait_s=args.land_wait, gcs=tlog)[0]
            notes.append(exit_state.line())
            st = link.state()
            if restore is not None and not st.armed and not st.lost:
                try:
                    link.set_param("COM_OBL_RC_ACT", restore)
                    notes.append(f"COM_OBL_RC_ACT restored to {int(restore)}")
                except LinkError as exc:
                    notes.append(f"COM_OBL_RC_ACT not restored: {exc}")
            elif restore is not None:
                notes.append("COM_OBL_RC_ACT left at 4 (land): the vehicle was "
                             + ("unreachable" if st.lost else "not down yet"))
        coord.write_history(out / f"gamma_{vid}.jsonl")
        transport.close()
        link.close()
        if tlog is not None:
            tlog.stop()
        if agent is not None:
            report = agent.report()
            outcome = {"phase": report.phase.value, "reason": report.reason,
                       "exit": exit_state.detail if exit_state else "",
                       "exit_safe": exit_state.safe if exit_state else False}
            write_run_info(out, RunInfo(
                kind="agent", mission=plan.mission.name, vehicle_ids=(vid,),
                separation_m=float(plan.mission.separation.distance), rate_hz=args.rate,
                tracking_allowance_m=plan.mission.separation.tracking_allowance,
                **gamma_counts({vid: transport.stats}),
                outcomes={vid: outcome}, notes=tuple(notes),
                statustexts={vid: tuple((st.t, st.severity, st.text)
                                        for st in link.statustexts())},
                clock={k: v for k, v in clock_info.items() if k != "line"}))
            said = px4_words(link.statustexts(), since=agent.stopped_at - 5.0) \
                if report.phase.value != "done" else ""
            print(f"vehicle {vid}: {report.phase.value} ({report.reason}){said}; at exit: "
                  f"{exit_state.detail if exit_state else 'not recorded'}", flush=True)
    if error is None and late.signum is not None:
        error = Interrupted(late.signum)
    if error is not None:
        raise error
    return 0 if report.phase.value == "done" else 1


def _agent_clock(args, key: bytes | None):
    """The agent's mission clock (`EpochClock` on --epoch) and how it was set: on this
    host's Unix time, or — with --clock-server — on it corrected by the measured offset to
    the server (`coordination.timesync`), refused when the offset or its error bound is
    over --max-clock-offset / --max-clock-error."""
    import time

    from coordination.timesync import ClockSyncError, measure_offset
    from offboard.clock import EpochClock

    if args.clock_server is None:
        clock = EpochClock(args.epoch, args.speed_factor)
        line = ("mission clock on this host's clock (no --clock-server): agents on other "
                "hosts agree only as well as their clocks do")
        return clock, {"source": "host", "offset_s": 0.0, "error_bound_s": None, "line": line}
    try:
        off = measure_offset(args.clock_server, key=key, sysid=args.vehicle)
    except ClockSyncError as exc:
        raise ValueError(f"agent: --clock-server: {exc}") from exc
    _progress(f"vehicle {args.vehicle}: {off.line()}")
    if off.error_bound_s > args.max_clock_error:
        raise ValueError(
            f"agent: {off.line()}: error bound {off.error_bound_s * 1e3:.2f} ms is over "
            f"--max-clock-error {args.max_clock_error * 1e3:g} ms (a slow or asymmetric path "
            "to the clock server); the agents could not start together")
    if abs(off.offset_s) > args.max_clock_offset:
        raise ValueError(
            f"agent: {off.line()}: this host's clock is over --max-clock-offset "
            f"{args.max_clock_offset:g} s off; set it (NTP) first — MAVLink 2 signing "
            "timestamps from a clock that far off are refused by its peers")
    clock = EpochClock(args.epoch, args.speed_factor,
                       unix_time=lambda: time.time() + off.offset_s)
    return clock, {"source": f"{off.server[0]}:{off.server[1]}", "offset_s": off.offset_s,
                   "error_bound_s": off.error_bound_s, "line": off.line()}


def cmd_clock_server(args) -> int:
    import time

    from coordination.timesync import ClockServer

    keys = SigningKeys.from_options(args.signing_key)
    try:
        server = ClockServer(args.bind, key=keys.mission).start()
    except OSError as exc:
        raise ValueError(f"clock-server: --bind {args.bind[0]}:{args.bind[1]}: {exc}") from exc
    host, port = server.address
    print(f"clock server: answering TIMESYNC on {host}:{port} with this host's Unix time "
          f"({time.time():.3f}); Ctrl-C stops", flush=True)
    try:
        while True:
            time.sleep(1.0)
    finally:
        server.stop()
        print(f"clock server: {server.answered} answered, {server.rejected} rejected",
              flush=True)


# ---------------------------------------------------------------------- simulate / report
def cmd_simulate(args) -> int:
    from groundstation.flight_plan import load_flight_plan
    from groundstation.report import build_report
    from groundstation.simulate import SimConfig, Wind, simulate_plan, write_run

    fp = load_flight_plan(args.mission, args.plan, require_certified=False)
    winds = []
    for vid, text in args.wind:
        try:
            e, n, u = (float(x) for x in text.split(","))
        except ValueError:
            raise ValueError(f"--wind {vid}:{text}: expected ID:E,N,U (m/s)") from None
        winds.append(Wind(vid, (e, n, u)))

    def floats(pairs, what):
        try:
            return {vid: float(v) for vid, v in pairs}
        except ValueError:
            raise ValueError(f"--{what}: expected ID:SECONDS") from None

    cfg = SimConfig(rate_hz=args.rate, loss_probability=args.loss, range_m=args.range,
                    late_start_s=floats(args.late, "late"),
                    link_loss_s=floats(args.link_loss, "link-loss"),
                    gamma0=floats(args.gamma0, "gamma0"), wind=tuple(winds),
                    schedules=fp.schedules, hold_s=args.hold, seed=args.seed)
    if args.web_view is not None:
        args.web_view.show(fp.plan)
    result = simulate_plan(fp.plan, cfg)
    write_run(result, args.out)
    code = _finish("simulate", build_report(args.out), args.out)
    if args.web_view is not None:  # computed faster than real time: shown as a replay
        from groundstation.web import ReplaySource

        _serve_replay(args.web_view, ReplaySource(args.out))
    return code


def cmd_report(args) -> int:
    from groundstation.report import build_report

    return _finish("report", build_report(args.run_dir), args.run_dir)


def cmd_export(args) -> int:
    from groundstation.export import write_exports
    from planner.plan import Plan

    try:
        plan = Plan.load(args.plan)
    except OSError as exc:
        raise ValueError(f"export: {args.plan}: cannot read: {exc}") from exc
    for path in write_exports(plan, args.format, args.out, samples=args.samples):
        print(f"wrote {path}")
    return 0


# ---------------------------------------------------------------------- parser
class _CommandListing:
    """Stands in for a subcommand's parser and drops its options: all that `coopmav --help`
    (or a line naming no command) prints of a subcommand is its name and help, and building
    every subcommand's parser costs more than argparse takes to start. Every method
    (add_argument, add_mutually_exclusive_group, set_defaults, ...) does nothing and
    returns the stand-in."""

    def __init__(self, **kwargs) -> None:
        pass

    def __getattr__(self, name: str):
        return lambda *args, **kwargs: self


def build_parser(commands_only: bool = False, command: str | None = None
                 ) -> argparse.ArgumentParser:
    """The `coopmav` parser; with commands_only, its subcommands have no options (enough
    to list them, not to parse one); with `command`, only that subcommand has its options
    (enough to parse a line that names it: `main` builds no other command's parser)."""
    parser = argparse.ArgumentParser(prog="coopmav", description=__doc__.split("\n\n")[0])
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of an error instead of one line")

    def subparser(**kwargs) -> argparse.ArgumentParser:
        # argparse names a subcommand's parser "coopmav NAME" (its prog) before making it
        if commands_only or command is not None and kwargs["prog"].split()[-1] != command:
            return _CommandListing()  # type: ignore[return-value]
        return argparse.ArgumentParser(**kwargs)

    factory: type[argparse.ArgumentParser] = subparser  # type: ignore[assignment]
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                parser_class=factory)
    for name in EXTERNAL_COMMANDS:
        importlib.import_module(name).register(sub)

    p = sub.add_parser("fly", help="fly a coordinated mission over MAVLink")
    p.add_argument("mission", help="mission YAML (planned) or prescribed-path scenario")
    p.add_argument("--plan", help="fly this plan.json instead of planning")
    target = p.add_mutually_exclusive_group()
    target.add_argument("--connect", action="append", metavar="URL",
                        help="vehicle URL, once per vehicle in mission order "
                             "(udpin://127.0.0.1:14540, udp://:14540, udpout://, tcp://, "
                             "serial:///dev/X[:BAUD], MAVProxy's udpin:H:P or /dev/X,BAUD)")
    target.add_argument("--sim", action="store_true",
                        help="start bundled mock vehicles at the mission's start positions")
    p.add_argument("--mock-process", action=argparse.BooleanOptionalAction, default=None,
                   help="with --sim: serve the mock from a process of its own (a core of its "
                        "own for a large fleet; the mission runs on real time, not the "
                        "mock's); default: when the fleet is more than one process holds")
    p.add_argument("--agent-processes", type=_count_or_auto, default=None, metavar="N|auto",
                   help="serve the agents from N worker processes (a large fleet on several "
                        "cores; γ over UDP; with --sim the mock gets a process of its own "
                        "too); default auto: 1 (all in the ground station) while one "
                        "process holds the fleet at --rate, else as many as it needs "
                        "(groundstation.layout; the choice is printed)")
    p.add_argument("--seed", type=int, default=0,
                   help="with --sim: seed of the mock's estimate errors, wind and noise (0)")
    p.add_argument("--speed-factor", type=_positive, default=1.0,
                   help="mission clock (and --sim mock) speed vs real time (1)")
    p.add_argument("--tlog-port", type=int, default=GCS_PORT,
                   help="with --connect: record the vehicles' GCS stream arriving on this "
                        f"UDP port as telemetry.tlog ({GCS_PORT}, PX4's; 0 = none)")
    p.add_argument("--gcs-forward", type=_host_port, default=None,
                   help="relay the recorded GCS stream to a GCS at HOST:PORT (with --sim "
                        f"the default is 127.0.0.1:{GCS_PORT}, where MAVSDK/MAVProxy listen)")
    p.add_argument("--connect-timeout", type=_positive, default=10.0,
                   help="seconds each vehicle has to answer (10)")
    p.add_argument("--no-live", action="store_true", help="no live table")
    _add_flight_options(p)
    _add_preflight_options(p)
    _add_web_option(p, "during the flight")
    p.set_defaults(func=_with_web(cmd_fly))

    p = sub.add_parser("agent", help="one vehicle's agent (companion computer)")
    p.add_argument("--plan", required=True, help="plan.json")
    p.add_argument("--mission", default=None,
                   help="prescribed-path scenario (for its on-line phase changes)")
    p.add_argument("--vehicle", type=int, required=True, help="vehicle id (MAVLink sysid)")
    p.add_argument("--connect", required=True, metavar="URL", help="vehicle URL")
    p.add_argument("--bind", type=_host_port, default=("127.0.0.1", 0),
                   help="γ transport bind HOST:PORT")
    p.add_argument("--peers", type=_peer, nargs="*", default=[],
                   help="other agents' γ addresses, ID@HOST:PORT (each id heard from its "
                        "own address only) or HOST:PORT (ids from the plan)")
    p.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer",
                   help="with --gamma-transport zenoh: peer (meshed with the other agents "
                        "at --zenoh-connect) or client (of the Zenoh router at "
                        "--zenoh-connect); default peer")
    p.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable; "
                        "a peer's default tcp/127.0.0.1:0)")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint of another agent or a router, e.g. "
                        "tcp/10.0.0.2:7447 (repeatable)")
    p.add_argument("--epoch", type=float, required=True,
                   help="Unix time of mission clock zero, shared by every agent")
    p.add_argument("--start-at", type=float, required=True,
                   help="mission-clock time (s) at which tracking starts, shared")
    p.add_argument("--speed-factor", type=_positive, default=1.0)
    p.add_argument("--tlog-port", type=int, default=0,
                   help="record the autopilot's GCS stream arriving here as .tlog (0 = none)")
    p.add_argument("--clock-server", type=_host_port, default=None, metavar="HOST:PORT",
                   help="run the mission clock on the time of this `coopmav clock-server` "
                        "(--epoch is in its time), not on this host's clock")
    p.add_argument("--max-clock-error", type=_positive, default=0.005, metavar="S",
                   help="refuse to start when the clock offset is known only to worse than "
                        "this (0.005 s)")
    p.add_argument("--max-clock-offset", type=_positive, default=60.0, metavar="S",
                   help="refuse to start when this host's clock is farther than this from "
                        "the clock server's (60 s)")
    _add_flight_options(p)
    p.set_defaults(func=cmd_agent)

    p = sub.add_parser("clock-server",
                       help="answer agents' TIMESYNC with this host's time (agents on "
                            "several hosts: `agent --clock-server`)")
    p.add_argument("--bind", type=_host_port, default=("127.0.0.1", 14600), metavar="HOST:PORT",
                   help="UDP address to answer on (127.0.0.1:14600; a LAN address for "
                        "companion computers)")
    p.add_argument("--signing-key", type=key_option, action="append", default=[],
                   metavar="[ID:]FILE", help="sign with the mission key (as the agents)")
    p.set_defaults(func=cmd_clock_server)

    p = sub.add_parser("simulate", help="closed loop in process (dynamics, VT, γ law)")
    p.add_argument("mission")
    p.add_argument("--plan")
    p.add_argument("--out", type=Path, default=Path("out/simulate"))
    p.add_argument("--rate", type=_positive, default=50.0)
    p.add_argument("--hold", type=float, default=2.0)
    p.add_argument("--loss", type=_fraction, default=0.0, help="γ packet loss probability")
    p.add_argument("--range", type=_positive, default=None, help="link range, m")
    p.add_argument("--late", type=_id_value, action="append", default=[], metavar="ID:S")
    p.add_argument("--link-loss", type=_id_value, action="append", default=[], metavar="ID:S")
    p.add_argument("--gamma0", type=_id_value, action="append", default=[], metavar="ID:S")
    p.add_argument("--wind", type=_id_value, action="append", default=[], metavar="ID:E,N,U")
    p.add_argument("--seed", type=int, default=0)
    _add_web_option(p, "(the run, computed faster than real time, is replayed once written, "
                       "until Ctrl-C)")
    p.set_defaults(func=_with_web(cmd_simulate))

    p = sub.add_parser("demo", help="8 mock vehicles fly the square swap (make demo)")
    p.add_argument("--speed-factor", type=_positive, default=1.0)
    p.add_argument("--no-live", action="store_true")
    _add_flight_options(p)
    _add_web_option(p, "during the flight")
    p.set_defaults(func=_with_web(cmd_demo), out=Path("out/demo"))

    p = sub.add_parser("export", help="a plan as GeoJSON, KML or QGroundControl .plan files")
    p.add_argument("plan", type=Path, help="plan.json (from coopmav plan or a run directory)")
    p.add_argument("--format", required=True, choices=("geojson", "kml", "qgc-plan"),
                   help="geojson / kml: one file of the fleet; qgc-plan: one .plan per vehicle")
    p.add_argument("--out", type=Path, default=Path("."), help="directory to write into (.)")
    p.add_argument("--samples", type=int, default=200, help="points per curve (200)")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("report", help="rebuild a run's report from its logs")
    p.add_argument("run_dir", type=Path)
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("view", help="replay a run's logs in the web view until Ctrl-C")
    p.add_argument("run_dir", type=Path, help="run directory (fly, demo or simulate --out)")
    p.add_argument("--port", type=_port, default=0, help="127.0.0.1 port (0: a free one)")
    p.add_argument("--speed", type=_positive, default=1.0, help="replay speed vs real time (1)")
    p.set_defaults(func=cmd_view)
    for p in sub.choices.values():  # `coopmav fly ... --debug` too
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help="show the traceback of an error instead of one line")
    return parser


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def _say(text: str) -> None:
    try:
        print(text, file=sys.stderr, flush=True)
    except OSError:  # the terminal is gone (SIGHUP)
        pass


#: Short batch commands whose outputs are all written and closed when they return. Run as
#: the program (`main()` without argv), they collect cyclic garbage rarely (the first
#: generation every `BATCH_GC_THRESHOLD` allocations instead of 700: their objects are
#: freed by reference counting, and each full collection passes over every object numpy and
#: CasADi made, ~20 ms of a `coopmav plan`), and end without the interpreter's final
#: collections (`gc.freeze`: ~30 ms more, and nothing is left for them to finalize). Issue 16.
BATCH_COMMANDS = ("plan",)
BATCH_GC_THRESHOLD = 50_000


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `coopmav` console script (argv None: `sys.argv`, as the program)."""
    as_program = argv is None
    argv = sys.argv[1:] if argv is None else list(argv)
    # the first positional argument names the command (the options before it take no
    # value); none: the line can only ask for the list
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(commands_only=command is None, command=command)
    args = parser.parse_args(argv)
    from groundstation.shutdown import ShutdownSignals, describe, exit_code

    program = f"coopmav {args.command}"
    batch = as_program and args.command in BATCH_COMMANDS
    if batch:
        import gc  # noqa: PLC0415

        gc.set_threshold(BATCH_GC_THRESHOLD, *gc.get_threshold()[1:])
    try:
        with ShutdownSignals(program):
            code = int(args.func(args) or 0)
        if batch:
            gc.freeze()
        return code
    except KeyboardInterrupt as exc:  # SIGINT, SIGTERM, SIGHUP (groundstation.shutdown)
        _say(f"{program}: interrupted ({describe(exc)})")
        return exit_code(exc)
    except (ValueError, LinkError, OSError) as exc:
        if args.debug:
            raise
        _say(f"{program}: {_one_line(exc)}")
        return 2
    except Exception as exc:
        if args.debug:
            raise
        _say(f"{program}: unexpected error: {type(exc).__name__}: {_one_line(exc)} (run with "
             "--debug for the traceback)")
        return 3


if __name__ == "__main__":
    sys.exit(main())
