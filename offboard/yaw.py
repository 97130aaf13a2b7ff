"""Heading policies for the VT tracking law: the reference direction b̂1r of the desired frame.

The desired frame R_c of thesis eq. (5.5) takes its thrust axis b̂3D from the translational
law and its heading from a reference direction b̂1r (ENU, unit) that must not be parallel to
b̂3D; the law needs b̂1r's time derivative too, for ω_D (no finite differences). Every
policy returns ``(b1r_enu, b1r_dot_enu)`` as 3-tuples of floats. Policies are stateless
(but for `HoldHeading`'s one latch); when their geometric reference degenerates (speed or
distance below a threshold) they fall back to the vehicle's current body x axis with zero
derivative, i.e. they stop commanding yaw.

- `FixedHeading(yaw_enu)` — constant heading (ENU yaw: 0 = east, counter-clockwise).
- `HoldHeading()` — the heading the vehicle has when it is first asked (latched once), so
  the flight commands no yaw at all.
- `FaceVelocity()` — face the horizontal velocity of the virtual target.
- `PointAt(track)` — point b̂1 at a (moving) point, as the thesis §5.3 example points the
  UAV at a ground vehicle; `PointAt.constant_velocity(p0_enu, v_enu)` builds that case.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import ArrayLike

if TYPE_CHECKING:
    from offboard.control import TargetState, VehicleState

Vec3 = tuple[float, float, float]
HeadingRef = tuple[Vec3, Vec3]
"""(b̂1r, d b̂1r/dt) as 3-tuples of floats, ENU (unit, 1/s)."""

_ZERO3: Vec3 = (0.0, 0.0, 0.0)


class YawPolicy(Protocol):
    """Source of the heading reference b̂1r and its time derivative (ENU, unit / 1/s)."""

    def heading(self, state: VehicleState, target: TargetState) -> HeadingRef: ...


def _horizontal_unit(h_x: float, h_y: float, hd_x: float, hd_y: float) -> HeadingRef:
    """Unit vector along (h_x, h_y, 0) and its time derivative given ḣ = (hd_x, hd_y, 0):
    d/dt (h/‖h‖) = (ḣ − u (u·ḣ)) / ‖h‖. Caller guarantees ‖h‖ > 0."""
    n = math.hypot(h_x, h_y)
    ux, uy = h_x / n, h_y / n
    along = ux * hd_x + uy * hd_y
    return (ux, uy, 0.0), ((hd_x - ux * along) / n, (hd_y - uy * along) / n, 0.0)


def current_heading(state: VehicleState) -> HeadingRef:
    """The vehicle's own body x axis R e1 as the reference, with zero rate.

    With R = R_c this reproduces R_c exactly (b̂3D × b̂1D ∥ b̂2D), so the fallback commands no
    yaw motion of its own.
    """
    bx, by, bz = state.R_enu_flu[:, 0].tolist()
    return (bx, by, bz), _ZERO3


class FixedHeading:
    """Constant heading: b̂1r = (cos ψ, sin ψ, 0) with ψ the ENU yaw in rad (0 = east)."""

    def __init__(self, yaw_enu: float) -> None:
        if not math.isfinite(yaw_enu):
            raise ValueError(f"yaw_enu must be finite, got {yaw_enu!r}")
        self.yaw_enu = float(yaw_enu)
        self._b1r: Vec3 = (math.cos(yaw_enu), math.sin(yaw_enu), 0.0)

    def heading(self, state: VehicleState, target: TargetState) -> HeadingRef:
        return self._b1r, _ZERO3


class HoldHeading:
    """Keep the heading the vehicle had at the first call: b̂1r latched from the body x axis
    (horizontal part) then constant, zero derivative — no yaw motion for the whole flight.

    Why a flight may want it: a heading reference that jumps (`FaceVelocity` turning to a
    new course as the target starts to move) leaves an attitude error Ψ(R̃) near 2 for a
    180° turn, outside the region Ψ ≤ c² < 1 of Lemma 3 (5.15), where e_R̃ = ½(R̃ − R̃ᵀ)^∨
    of a yaw-and-tilt error loses its tilt part (it vanishes at a half-turn) and the thrust
    axis goes uncorrected; and the turn itself asks a quadrotor's weak yaw torque for
    seconds (PX4 SIH tracks yaw rate with τ ≈ 0.3 s against 0.05 s on roll and pitch).
    """

    def __init__(self) -> None:
        self._b1r: Vec3 | None = None

    def heading(self, state: VehicleState, target: TargetState) -> HeadingRef:
        if self._b1r is None:
            bx, by, _ = state.R_enu_flu[:, 0].tolist()
            n = math.hypot(bx, by)
            if not (math.isfinite(n) and n > 1e-6):  # no heading to keep yet (pitched 90°)
                return current_heading(state)
            self._b1r = (bx / n, by / n, 0.0)
        return self._b1r, _ZERO3


class FaceVelocity:
    """b̂1r along the virtual target's horizontal velocity ṗ_d; its derivative from p̈_d.

    Below ``min_speed_mps`` of horizontal target speed it falls back to `current_heading`.
    """

    def __init__(self, min_speed_mps: float = 0.3) -> None:
        if not (math.isfinite(min_speed_mps) and min_speed_mps > 0.0):
            raise ValueError(f"min_speed_mps must be > 0, got {min_speed_mps!r}")
        self.min_speed_mps = float(min_speed_mps)

    def heading(self, state: VehicleState, target: TargetState) -> HeadingRef:
        v, a = target.v_enu.tolist(), target.a_enu.tolist()
        if math.hypot(v[0], v[1]) < self.min_speed_mps:
            return current_heading(state)
        return _horizontal_unit(v[0], v[1], a[0], a[1])


class PointAt:
    """b̂1r along the horizontal line of sight from the vehicle to a tracked point (§5.3).

    ``track(t) -> (p_enu (3,), v_enu (3,))`` gives the point's position and velocity at
    mission time t (s). b̂1r = h/‖h‖ with h the horizontal part of p_track − p, and
    ḣ the horizontal part of v_track − v. Closer than ``min_distance_m`` horizontally it
    falls back to `current_heading`.
    """

    def __init__(
        self,
        track: Callable[[float], tuple[ArrayLike, ArrayLike]],
        min_distance_m: float = 0.3,
    ) -> None:
        if not callable(track):
            raise ValueError("track must be callable: t -> (p_enu, v_enu)")
        if not (math.isfinite(min_distance_m) and min_distance_m > 0.0):
            raise ValueError(f"min_distance_m must be > 0, got {min_distance_m!r}")
        self.track = track
        self.min_distance_m = float(min_distance_m)

    @classmethod
    def constant_velocity(
        cls, p0_enu: ArrayLike, v_enu: ArrayLike, t0: float = 0.0, min_distance_m: float = 0.3
    ) -> PointAt:
        """Point at a target moving as p(t) = p0 + v (t − t0) (e.g. the §5.3 ground vehicle)."""
        p0 = np.asarray(p0_enu, dtype=float)
        v = np.asarray(v_enu, dtype=float)
        for name, arr in (("p0_enu", p0), ("v_enu", v)):
            if arr.shape != (3,) or not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} must be 3 finite numbers, got {arr!r}")
        if not math.isfinite(t0):
            raise ValueError("t0 must be finite")
        p0.flags.writeable = False
        v.flags.writeable = False
        return cls(lambda t: (p0 + v * (t - t0), v), min_distance_m)

    def heading(self, state: VehicleState, target: TargetState) -> HeadingRef:
        track_p, track_v = self.track(state.t)
        p_track, v_track = np.asarray(track_p, dtype=float), np.asarray(track_v, dtype=float)
        p, v = state.p_enu.tolist(), state.v_enu.tolist()
        hx, hy = float(p_track[0]) - p[0], float(p_track[1]) - p[1]
        if math.hypot(hx, hy) < self.min_distance_m:
            return current_heading(state)
        return _horizontal_unit(hx, hy, float(v_track[0]) - v[0], float(v_track[1]) - v[1])
