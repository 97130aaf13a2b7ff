"""Defaults of what a user sets for a flight on the command line, as plain values: the
pre-flight limits (`groundstation.staging.PreflightLimits` takes its defaults from here) and
the link-loss policies (`LINK_LOSS_CHOICES`, applied by `groundstation.fly`) and the γ
transports (`GAMMA_TRANSPORTS`).

Imports nothing, so that `coopmav --help` shows the defaults without loading numpy, MAVLink
or the flight stack.
"""

#: What a lost offboard link makes a vehicle do (`FlyConfig.link_loss`, `--link-loss`).
LINK_LOSS_CHOICES = ("land", "keep")

#: How γ travels between the agents (`FlyConfig.gamma_transport`, `--gamma-transport`): UDP
#: (`coordination.transport`) or Zenoh (`coordination.zenoh_transport`).
GAMMA_TRANSPORTS = ("udp", "zenoh")

# The defaults of PreflightLimits that the command line shows (SI units; what each bounds:
# its docstring).
MAX_TRANSIT_M = 30.0
ORIGIN_TOLERANCE_M = 100.0
MIN_BATTERY_PCT = 30.0
BOOT_TIMEOUT_S = 30.0
