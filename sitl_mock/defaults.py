"""Defaults of the mock fleet that its command line shows (`sitl_mock.cli`), as plain
numbers: this module imports nothing, so that `coopmav --help` does not load numpy or
MAVLink. `sitl_mock.fleet` builds its configuration from them."""

BOOT_S = 2.0
"""Default boot time (sim s): system_status UNINIT, arming refused. PX4 SITL takes 3–5 s;
the mock is quicker so that tests stay short."""
