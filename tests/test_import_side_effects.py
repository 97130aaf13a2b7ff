"""Importing coopmav changes nothing process-wide: not the environment, not pymavlink's wire
version or dialect (a host application that already uses mavutil keeps what it chose)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("planner", "offboard", "coordination", "sitl_mock", "groundstation", "scenarios")

_PROBE = r"""
import importlib, json, os, pkgutil, sys
from pymavlink import mavutil

def state():
    return {"environ": dict(os.environ), "dialect": mavutil.current_dialect,
            "mavlink": mavutil.mavlink.__name__,
            "wire": mavutil.mavlink.WIRE_PROTOCOL_VERSION}

before = state()
names = []
for package in sys.argv[1:]:
    names.append(package)
    module = importlib.import_module(package)
    for info in pkgutil.walk_packages(module.__path__, package + "."):
        if not info.name.endswith(".__main__"):   # __main__ runs a program when imported
            names.append(info.name)
            importlib.import_module(info.name)
print(json.dumps({"before": before, "after": state(), "modules": names}))
"""


def test_importing_every_module_leaves_environment_and_mavutil_alone():
    env = {k: v for k, v in os.environ.items() if k != "MAVLINK20"}
    env["PYTHONPATH"] = str(ROOT)
    proc = subprocess.run([sys.executable, "-c", _PROBE, *PACKAGES], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120, check=True)
    result = json.loads(proc.stdout)
    assert "offboard.link" in result["modules"] and "groundstation.cli" in result["modules"]
    before, after = result["before"], result["after"]
    changed = {k for k in before["environ"].keys() | after["environ"].keys()
               if before["environ"].get(k) != after["environ"].get(k)}
    assert not changed, f"importing coopmav changed os.environ: {sorted(changed)}"
    assert {k: after[k] for k in ("dialect", "mavlink", "wire")} == \
        {k: before[k] for k in ("dialect", "mavlink", "wire")}
