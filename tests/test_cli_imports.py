"""The command line's help costs no more than Python and argparse: `coopmav --help` and every
subcommand's `--help` (and `python -m planner plan --help`, `python -m sitl_mock --help`)
import none of the heavy libraries — each command imports what it runs when it runs
(issue 16; the latency itself is measured by bench/bench_cli.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numpy", "scipy", "casadi", "numba", "pymavlink", "matplotlib")

_PROBE = r"""
import contextlib, io, json, sys

from groundstation.cli import build_parser, main

def helps(entry, argv):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        try:
            entry(argv)
        except SystemExit as exc:
            assert exc.code == 0, (argv, exc.code)
    return out.getvalue()

commands = sorted(build_parser()._subparsers._group_actions[0].choices)
texts = {"coopmav": helps(main, ["--help"])}
texts.update({name: helps(main, [name, "--help"]) for name in commands})
import planner.cli, sitl_mock.cli
texts["python -m planner plan"] = helps(planner.cli.main, ["plan", "--help"])
texts["python -m sitl_mock"] = helps(sitl_mock.cli.main, ["--help"])
print(json.dumps({"texts": texts, "modules": sorted(sys.modules)}))
"""


def test_help_of_every_command_imports_no_heavy_library():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-c", _PROBE], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120, check=True)
    result = json.loads(proc.stdout)
    texts = result["texts"]
    for name in ("plan", "sim", "fly", "agent", "simulate", "demo", "report", "export"):
        assert name in texts and texts[name].startswith("usage: coopmav "), name
    assert "--max-transit-m" in texts["fly"] and "--link-loss {land,keep}" in texts["agent"]
    assert "--boot S" in texts["sim"] and "--boot S" in texts["python -m sitl_mock"]
    assert "--allow-uncertified" in texts["python -m planner plan"]
    loaded = {name.partition(".")[0] for name in result["modules"]}
    assert not loaded & set(HEAVY), f"--help imported {sorted(loaded & set(HEAVY))}"


def test_command_list_without_options_is_the_full_parsers_help():
    from groundstation.cli import build_parser

    assert build_parser(commands_only=True).format_help() == build_parser().format_help()


_PLAN_PROBE = r"""
import contextlib, io, json, sys

from groundstation.cli import main

with contextlib.redirect_stdout(io.StringIO()):
    code = main(["plan", sys.argv[1], "-o", sys.argv[2], "-q"])
from planner import kernels
print(json.dumps({"code": code, "kernels": kernels.backend(), "modules": sorted(sys.modules)}))
"""


def test_plan_imports_only_what_it_runs(tmp_path):
    """`coopmav plan` of the ch. 4 problem loads neither a plotting backend, nor rich (its
    table and progress line are plain text), nor SciPy (no polytope obstacles), nor the
    Problem 9 transcription it does not use, nor the flight stack; on the kernels'
    ahead-of-time build, no numba either (issue 16)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    mission = ROOT / "scenarios" / "ch4_single_integrator.yaml"
    proc = subprocess.run([sys.executable, "-c", _PLAN_PROBE, str(mission),
                           str(tmp_path / "plan.json")], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300, check=True)
    result = json.loads(proc.stdout)
    assert result["code"] == 0
    modules = set(result["modules"])
    loaded = {name.partition(".")[0] for name in modules}
    assert not loaded & {"rich", "matplotlib", "scipy", "pymavlink"}, sorted(loaded)
    assert not modules & {"planner.general", "planner.plots", "offboard.agent",
                          "offboard.link"}
    assert ("numba" in loaded) is (result["kernels"] == "jit")
