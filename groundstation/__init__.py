"""coopmav.groundstation — the ground-station application: fly a planned mission on PX4 or
the mock, and everything around a run.

Owns: the `coopmav` command line (`cli`), flying a fleet (`fly`: connect, preflight, one
agent per vehicle, Ctrl-C lands), staging checks (`staging`), the flight plan loader
(`flight_plan`, incl. prescribed-path scenarios), the telemetry log and GCS relay (`tlog`),
the run report (`report`), the fleet snapshot every live view reads (`snapshot`), the
live table (`live`) and the in-process closed-loop simulation (`simulate`).

Vehicle-side pieces (the VT law, the MAVLink link, the agent loop) live in `offboard`,
γ coordination in `coordination`, planning in `planner`; this package wires them together.
"""
