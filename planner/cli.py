"""`coopmav plan MISSION.yaml -o plan.json [--plot DIR] [--allow-uncertified]`.

Plans the mission (flat Bernstein planner, Problem 7), shows IPOPT's progress as it runs,
certifies the result and prints a summary table, including whether the plan's separation
margin covers 2ρ, twice Lemma 3's tracking bound for the VT law's gains (the defaults the
agents fly, or --gains) on a vehicle of --vehicle-mass kg whose autopilot tracks thrust within
--thrust-error N and body rates within --rate-error rad/s (`offboard.tracking_bounds`).
Exit status: 0 when the plan is certified (or kept with --allow-uncertified), 1 when it is
not certified (the failing constraints are named with their margins and no plan is
written), 2 for a bad mission.
`register(subparsers)` adds the subcommand to the `coopmav` CLI; `main(argv)` runs it
alone (`python -m planner`).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path

TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing (mypy knows the name)
if TYPE_CHECKING:  # the command imports what it runs: `coopmav --help` loads none of it
    from typing import TextIO

    from planner.plan import Plan

#: A summary row: (item, value, colour of the value or ""), colours of `_ANSI`.
Row = tuple[str, str, str]
#: SGR codes of the colours the command uses, written only to a terminal (`_Out`).
_ANSI = {"red": "31", "green": "32", "yellow": "33", "bold": "1"}
#: Progress line refreshes per second at most (IPOPT calls back every iteration).
_PROGRESS_HZ = 12.5


def register(subparsers) -> argparse.ArgumentParser:
    """Add the `plan` subcommand to an argparse subparsers object."""
    p = subparsers.add_parser("plan", help="plan and certify a mission (writes plan.json)",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("mission", type=Path, help="mission YAML file or a bundled scenario name")
    p.add_argument("-o", "--output", type=Path, default=Path("plan.json"),
                   help="plan file to write (default: plan.json)")
    p.add_argument("--plot", type=Path, metavar="DIR", help="write PNG plots into DIR")
    p.add_argument("--warm-start", type=Path, metavar="PLAN",
                   help="start from a previous plan.json (same vehicles)")
    p.add_argument("--allow-uncertified", action="store_true",
                   help="write the plan even if some constraint is not certified")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress line")
    p.add_argument("--gains", type=float, nargs=3, metavar=("KP", "KV", "KR"), default=None,
                   help="VT law gains for ρ: kp (1/s²), kv (1/s) per unit mass, kR (1/s) "
                        "(default: ControllerConfig's, the thesis's 3 3 5)")
    p.add_argument("--vehicle-mass", type=float, default=1.0, metavar="KG",
                   help="vehicle mass for the tracking bound ρ (default 1 kg, the agent's)")
    p.add_argument("--thrust-error", type=float, default=None, metavar="N",
                   help="autopilot thrust tracking bound γ_T (default 0.02 N per kg)")
    p.add_argument("--rate-error", type=float, default=None, metavar="RAD_S",
                   help="autopilot body-rate tracking bound γ_ω (default 0.02 rad/s)")
    p.set_defaults(func=run)
    return p


def _tracking_rows(plan: Plan, args: argparse.Namespace) -> list[Row]:
    """Rows for Lemma 3's bound ρ and whether the separation margin covers 2ρ (Remark 12:
    with the targets E_d ≥ E + 2ρ apart and ‖e_p‖ ≤ ρ, the vehicles stay E apart).

    The only import of `offboard` from `planner`, kept in its command line: the bound is a
    property of the VT law's gains, which `offboard` owns (`offboard.controller_config`).
    """
    from offboard.controller_config import ControllerConfig  # noqa: PLC0415
    from offboard.tracking_bounds import (  # noqa: PLC0415
        DEFAULT_RATE_ERROR_RADPS,
        DEFAULT_THRUST_ERROR_N_PER_KG,
        VTGains,
        ultimate_bound,
    )

    gains = {} if args.gains is None else dict(zip(("kp", "kv", "kR"), args.gains, strict=True))
    config = ControllerConfig(mass_kg=args.vehicle_mass, **gains)
    gamma_T = (DEFAULT_THRUST_ERROR_N_PER_KG * args.vehicle_mass if args.thrust_error is None
               else args.thrust_error)
    gamma_w = DEFAULT_RATE_ERROR_RADPS if args.rate_error is None else args.rate_error
    b = ultimate_bound(VTGains.from_config(config), gamma_T, gamma_w)
    what = (f"kp {config.kp:g}, kv {config.kv:g}, kR {config.kR:g}, m {config.mass_kg:g} kg, "
            f"γ_T {gamma_T:g} N, γ_ω {gamma_w:g} rad/s")
    if b.feasible:
        rho = (f"{b.rho_m:.4g} m ({what}; λ_pf {b.lambda_pf:.3g}/s, from ‖e_p‖ ≤ "
               f"{b.e_p_max_m:.3g} m)", "")
    else:
        rho = (f"no guarantee: {b.reason} ({what})", "yellow")
    rows = [("tracking bound ρ (Lemma 3)", *rho)]
    certs = [c for c in plan.certificates if c.kind in ("temporal", "spatial")]
    if certs:
        sep = plan.mission.separation
        worst = min(certs, key=lambda c: c.margin)
        over_E = worst.margin + 2.0 * sep.tracking_allowance  # certified lower bound − E
        rows.append(("separation flown / planned",
                     f"E = {sep.distance:g} m flown; planned {sep.planned_distance:g} m "
                     f"(tracking allowance {sep.tracking_allowance:g} m per vehicle)", ""))
        covered = b.feasible and over_E >= 2.0 * b.rho_m
        two_rho = f"{2.0 * b.rho_m:.3g} m" if b.feasible else "unknown"
        rows.append(("separation margin covers 2ρ",
                     f"{'yes' if covered else 'no'} (margin over E {over_E:+.3g} m, "
                     f"2ρ = {two_rho})", "green" if covered else "red"))
    return rows


def _summary(plan: Plan, tracking: Sequence[Row] = ()) -> list[Row]:
    """The summary table's rows: what was planned, its worst certified margins, the
    tracking rows, whether it is certified, and what IPOPT did and took."""
    st = plan.solver or {}

    def worst(kind: str) -> str:
        certs = [c for c in plan.certificates if c.kind == kind]
        if not certs:
            return "-"
        c = min(certs, key=lambda c: c.margin)
        value = c.lower if c.sense == "min" else c.upper
        return f"{value:.4g} (bound {c.bound:.4g}, margin {c.margin:+.3g}, {c.subject})"

    rows: list[Row] = [("vehicles / order", f"{len(plan.curves)} / {plan.mission.order}", ""),
                       ("t_f", f"{plan.t_final:.3f} s", "")]
    for kind, label in (("obstacle", "min obstacle distance"), ("temporal", "min separation"),
                        ("spatial", "min spatial separation"), ("speed_max", "max speed"),
                        ("speed_min", "min speed"), ("accel_max", "max accel"),
                        ("turn_rate", "max |turn rate|")):
        text = worst(kind)
        if text != "-":
            rows.append((label, text, ""))
    rows += tracking
    rows += [
        ("certified", "yes" if plan.certified else "NO", "green" if plan.certified else "red"),
        ("IPOPT", f"{st.get('status')} after {st.get('iterations')} iterations, "
                  f"{st.get('rounds')} round(s) over {st.get('starts', 1)} start(s)"
                  + (f" (kept: {st['start']})" if st.get("starts", 1) > 1 else ""), ""),
        ("size", f"{st.get('n_variables')} variables, {st.get('n_constraints')} constraints",
         ""),
        # build: every start's NLP and IPOPT set-up; solve: every IPOPT run of every start
        # and round (what bench/bench_cli.py reads as the plan's solve)
        ("time", f"build {st.get('build_time_s', 0):.3f} s, solve "
                 f"{st.get('solve_time_s', 0):.3f} s, certify {plan.certify_time_s:.3f} s", ""),
    ]
    return rows


class _Out:
    """One output stream of the command: plain text, coloured (ANSI SGR) only on a terminal
    without NO_COLOR (https://no-color.org). The command prints its summary and messages
    itself rather than through rich, whose import (~30 ms of console, style and table
    modules) was a tenth of a `coopmav plan` in a fresh process (issue 16)."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        try:
            tty = stream.isatty()
        except (AttributeError, ValueError):  # a closed or unusual stream (tests' capture)
            tty = False
        self.tty = tty
        self.color = tty and "NO_COLOR" not in os.environ and os.environ.get("TERM") != "dumb"

    def paint(self, text: str, color: str) -> str:
        """`text` in `color` (a key of `_ANSI`, or "" for none) when colours are on."""
        if not (self.color and color):
            return text
        return f"\x1b[{_ANSI[color]}m{text}\x1b[0m"

    def print(self, text: str = "", color: str = "") -> None:
        print(self.paint(text, color), file=self.stream, flush=True)

    def say(self, label: str, color: str, text: str) -> None:
        """One message line: `label` (e.g. "error:") in `color`, then `text`."""
        self.print(f"{self.paint(label, color)} {text}")

    def table(self, title: str, rows: Sequence[Row]) -> None:
        """A boxed two-column table under a centred title, fitted to the terminal's width
        (COLUMNS, else the terminal's, else 80) by wrapping the values at spaces."""
        import shutil  # noqa: PLC0415
        import textwrap  # noqa: PLC0415

        width = shutil.get_terminal_size((80, 24)).columns
        w_item = max(len(r[0]) for r in rows)
        w_value = max(len(r[1]) for r in rows)
        w_value = max(min(w_value, width - w_item - 7), 10)  # 7: the borders and padding
        inner = w_item + w_value + 5
        lines = [title.center(inner + 2).rstrip(), f"┌{'─' * (w_item + 2)}┬{'─' * (w_value + 2)}┐"]
        for item, value, color in rows:
            parts = textwrap.wrap(value, w_value) or [""]
            for k, part in enumerate(parts):
                label = self.paint(f"{item if k == 0 else '':<{w_item}}", "bold")
                lines.append(f"│ {label} │ {self.paint(f'{part:<{w_value}}', color)} │")
        lines.append(f"└{'─' * (w_item + 2)}┴{'─' * (w_value + 2)}┘")
        self.print("\n".join(lines))


class _ProgressLine:
    """IPOPT's progress on one line of a terminal, rewritten in place at most
    `_PROGRESS_HZ` times a second and erased when planning ends; nothing when the stream
    is not a terminal (a log or a pipe gets the summary only)."""

    def __init__(self, out: _Out, first: str) -> None:
        import shutil  # noqa: PLC0415
        import time  # noqa: PLC0415

        self._out, self._clock, self._next = out, time.monotonic, 0.0
        self._width = shutil.get_terminal_size((80, 24)).columns - 1  # never wraps
        self._show(first)

    def _show(self, text: str) -> None:
        if self._out.tty:
            self._out.stream.write(f"\r\x1b[K{text[:self._width]}")
            self._out.stream.flush()

    def update(self, text: str) -> None:
        now = self._clock()
        if now >= self._next:
            self._next = now + 1.0 / _PROGRESS_HZ
            self._show(text)

    def close(self) -> None:
        self._show("")


def run(args: argparse.Namespace) -> int:
    """Execute `coopmav plan` with parsed arguments; returns the exit status."""
    from planner.mission import load_mission  # noqa: PLC0415
    from planner.plan import Plan  # noqa: PLC0415
    from planner.solve import plan as plan_mission  # noqa: PLC0415

    out, err = _Out(sys.stdout), _Out(sys.stderr)
    checks = [("vehicle-mass", args.vehicle_mass, False), ("thrust-error", args.thrust_error, True),
              ("rate-error", args.rate_error, True)]
    checks += [("gains", g, False) for g in args.gains or ()]
    for name, value, zero_ok in checks:
        if value is not None and not (math.isfinite(value) and (value > 0.0
                                                                or zero_ok and value == 0.0)):
            err.say("error:", "red", f"--{name} must be finite and "
                                     f"{'>= 0' if zero_ok else '> 0'}, got {value}")
            return 2
    try:
        import scenarios

        mission = load_mission(scenarios.resolve(args.mission))
        warm = Plan.load(args.warm_start) if args.warm_start else None
    except (OSError, ValueError) as exc:
        err.say("error:", "red", str(exc))
        return 2
    try:
        if args.quiet:
            plan = plan_mission(mission, warm_start=warm)
        else:
            status = _ProgressLine(err, f"planning {mission.name} ...")
            try:
                def progress(k: int, f: float, viol: float) -> None:
                    status.update(f"planning {mission.name}: IPOPT iteration {k:4d}  "
                                  f"objective {f:.6g}  violation {viol:.2e}")

                plan = plan_mission(mission, warm_start=warm, progress=progress)
            finally:
                status.close()
    except ValueError as exc:
        err.say("error:", "red", str(exc))
        return 2
    out.table(f"plan {plan.mission.name}", _summary(plan, _tracking_rows(plan, args)))
    solver = plan.solver or {}
    if not solver.get("success", False):
        err.say("warning:", "yellow",
                f"IPOPT did not converge ({solver.get('status')})"
                + ("; the problem looks infeasible: relax limits, separation or timing"
                   if "nfeasible" in str(solver.get("status")) else ""))
    if not plan.certified:
        failures = plan.failures()
        err.say("not certified:", "red", f"{len(failures)} constraint(s) fail:")
        for c in failures[:20]:
            err.print(f"  {c.describe()}")
        if len(failures) > 20:
            err.print(f"  ... and {len(failures) - 20} more")
        if not args.allow_uncertified:
            err.print("no plan written (use --allow-uncertified to keep it)")
            return 1
    plan.save(args.output)
    out.print(f"wrote {args.output}")
    if args.plot:
        for f in write_plots_lazy(plan, args.plot):
            out.print(f"wrote {f}")
    return 0


def write_plots_lazy(plan: Plan, out_dir: Path) -> list[Path]:
    """Import matplotlib only when plots are asked for (it is slow to import)."""
    from planner.plots import write_plots  # noqa: PLC0415

    return write_plots(plan, out_dir)


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point: `python -m planner plan MISSION.yaml ...`."""
    ap = argparse.ArgumentParser(prog="python -m planner")
    register(ap.add_subparsers(dest="command", required=True))
    args = ap.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
