"""What a user sets for a flight on the command line, as plain values: the pre-flight limits
(`PreflightLimits`, checked by `groundstation.staging`) and the link-loss policies
(`LINK_LOSS_CHOICES`, applied by `groundstation.fly`).

Imports nothing beyond the standard library, so that `coopmav --help` shows the defaults
without loading numpy, MAVLink or the flight stack.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: What a lost offboard link makes a vehicle do (`FlyConfig.link_loss`, `--link-loss`).
LINK_LOSS_CHOICES = ("land", "keep")


@dataclass(frozen=True)
class PreflightLimits:
    """Bounds of the pre-flight checks (SI units).

    max_transit_m: farthest a vehicle may be from its plan start (the staging transit flies
    that far unplanned). max_transit_speed_mps: fastest the transit may fly (None: the
    agent's transit speed bound). origin_tolerance_m: largest distance between a vehicle's
    EKF origin and the mission origin. min_battery_pct: least charge to take off with.
    max_offboard_loss_s: longest COM_OF_LOSS_T accepted (PX4 keeps flying the last rates
    and thrust that long after the setpoints stop). boot_timeout_s: how long a booting
    vehicle is waited for. health_timeout_s: how long a health problem may last before it
    refuses the vehicle (the health messages come at 0.5–5 Hz, and PX4 sets its last health
    bits a moment after it stops reporting UNINIT).
    """

    max_transit_m: float = 30.0
    max_transit_speed_mps: float | None = None
    origin_tolerance_m: float = 100.0
    min_battery_pct: float = 30.0
    max_offboard_loss_s: float = 2.0
    boot_timeout_s: float = 30.0
    health_timeout_s: float = 5.0

    def __post_init__(self) -> None:
        for name in ("max_transit_m", "origin_tolerance_m", "max_offboard_loss_s",
                     "boot_timeout_s", "health_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"PreflightLimits.{name} must be finite and > 0, got {value}")
        if self.max_transit_speed_mps is not None and not (
                math.isfinite(self.max_transit_speed_mps) and self.max_transit_speed_mps > 0):
            raise ValueError("PreflightLimits.max_transit_speed_mps must be finite and > 0, "
                             f"got {self.max_transit_speed_mps}")
        if not 0.0 <= self.min_battery_pct <= 100.0:
            raise ValueError(f"PreflightLimits.min_battery_pct must be in [0, 100], got "
                             f"{self.min_battery_pct}")
