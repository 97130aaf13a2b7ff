"""PX4-like commander and flight control for the mock SITL — pure logic, no I/O.

``Commander`` is one vehicle's state machine (arming, PX4 main/sub modes, offboard rules,
offboard-loss failsafe, takeoff/hold/land/RTL, auto-disarm, parameters, battery). It takes
sim time ``t_s`` as an argument (never reads a clock) and writes the vehicle's current
setpoint into one row of a shared ``SetpointTable``; ``FlightControl`` turns the whole table
into body-rate and normalised-thrust commands for ``dynamics.QuadrotorSim`` in one
vectorised call (PX4's cascaded position → velocity → attitude → rate structure, P/PI gains
from PX4 defaults). Everything is NED/FRD in the vehicle's *local* frame (origin = its home).

Behaviour follows PX4 ``src/modules/commander`` (Commander.cpp, px4_custom_mode.h),
``src/modules/mavlink/mavlink_receiver.cpp`` and ``src/modules/mavlink/streams/
HEARTBEAT.hpp``, and what PX4 SITL (SIH) was observed to send; where the mock simplifies PX4
it says so next to the code.
"""

from __future__ import annotations

import math
import struct
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20.common import (
    ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
    ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE,
    ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE,
    ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE,
    ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE,
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_FLIGHTTERMINATION,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_INJECT_FAILURE,
    MAV_CMD_NAV_LAND,
    MAV_CMD_NAV_RETURN_TO_LAUNCH,
    MAV_CMD_NAV_TAKEOFF,
    MAV_LANDED_STATE_IN_AIR,
    MAV_LANDED_STATE_LANDING,
    MAV_LANDED_STATE_ON_GROUND,
    MAV_LANDED_STATE_TAKEOFF,
    MAV_MODE_FLAG_AUTO_ENABLED,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_GUIDED_ENABLED,
    MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_MODE_FLAG_STABILIZE_ENABLED,
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_RESULT_UNSUPPORTED,
    MAV_SEVERITY_CRITICAL,
    MAV_SEVERITY_INFO,
    MAV_STATE_ACTIVE,
    MAV_STATE_CRITICAL,
    MAV_STATE_STANDBY,
    MAV_STATE_UNINIT,
    POSITION_TARGET_TYPEMASK_VX_IGNORE,
    POSITION_TARGET_TYPEMASK_VY_IGNORE,
    POSITION_TARGET_TYPEMASK_VZ_IGNORE,
    POSITION_TARGET_TYPEMASK_X_IGNORE,
    POSITION_TARGET_TYPEMASK_Y_IGNORE,
    POSITION_TARGET_TYPEMASK_YAW_IGNORE,
    POSITION_TARGET_TYPEMASK_Z_IGNORE,
)
from scipy.spatial.transform import Rotation

from sitl_mock.dynamics import G_MPS2

# --------------------------------------------------------------------------- PX4 numbers
# MAVLink's own enums are the common dialect's plain ints imported above; what only PX4
# defines is here.
FORCE_DISARM_MAGIC = 21196
#: MAV_CMD_INJECT_FAILURE's sensor units (FAILURE_UNIT: gyro, accelerometer, magnetometer,
#: barometer, GPS) → the MAV_SYS_STATUS_SENSOR bit that goes unhealthy when it is off.
FAILURE_UNIT_SENSOR_BITS = {0: 0x01, 1: 0x02, 2: 0x04, 3: 0x08, 4: 0x20}
_FAILURE_TYPE_OK, _FAILURE_TYPE_OFF = 0, 1
"""param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces a disarm in the air (MAVLink
``common.xml`` MAV_CMD_COMPONENT_ARM_DISARM; PX4 ``src/modules/commander/Commander.cpp``
compares ``param2`` with 21196)."""


class MainMode(IntEnum):
    """PX4 main modes (``src/modules/commander/px4_custom_mode.h``)."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    TERMINATION = 10


class AutoSubMode(IntEnum):
    """PX4 AUTO sub modes (``src/modules/commander/px4_custom_mode.h``)."""

    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6
    PRECLAND = 9


# Module-level aliases of enum members: attribute lookups on an Enum class are slow
# (EnumType.__getattr__ in Python 3.11) and these sit on the per-tick path.
_M_MANUAL, _M_ALTCTL, _M_POSCTL, _M_AUTO = (MainMode.MANUAL, MainMode.ALTCTL, MainMode.POSCTL,
                                            MainMode.AUTO)
_M_ACRO, _M_OFFBOARD, _M_STABILIZED = MainMode.ACRO, MainMode.OFFBOARD, MainMode.STABILIZED
_S_READY, _S_TAKEOFF, _S_LOITER = AutoSubMode.READY, AutoSubMode.TAKEOFF, AutoSubMode.LOITER
_S_MISSION, _S_RTL, _S_LAND = AutoSubMode.MISSION, AutoSubMode.RTL, AutoSubMode.LAND

_MANUAL_INPUT = {_M_MANUAL, _M_ALTCTL, _M_POSCTL, _M_ACRO,
                 _M_STABILIZED}
_STABILIZE = {_M_ALTCTL, _M_POSCTL, _M_STABILIZED}


_AUTO_MODE_FLAGS = (MAV_MODE_FLAG_AUTO_ENABLED | MAV_MODE_FLAG_GUIDED_ENABLED
                    | MAV_MODE_FLAG_STABILIZE_ENABLED)
_ROLL_PITCH_RATE_IGNORE = (ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                           | ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE)
_POSITION_IGNORE = (POSITION_TARGET_TYPEMASK_X_IGNORE, POSITION_TARGET_TYPEMASK_Y_IGNORE,
                    POSITION_TARGET_TYPEMASK_Z_IGNORE)
_VELOCITY_IGNORE = (POSITION_TARGET_TYPEMASK_VX_IGNORE, POSITION_TARGET_TYPEMASK_VY_IGNORE,
                    POSITION_TARGET_TYPEMASK_VZ_IGNORE)


def custom_mode_word(main: int, sub: int) -> int:
    """PX4 ``custom_mode`` of HEARTBEAT: ``main << 16 | sub << 24``."""
    return (main << 16) | (sub << 24)


# --------------------------------------------------------------------------- parameters
@dataclass(frozen=True)
class ParamSpec:
    """One parameter: PX4 name (≤ 16 chars), default, MAVLink type, and its valid range."""

    name: str
    default: float
    type: int = MAV_PARAM_TYPE_REAL32
    lo: float = -math.inf
    hi: float = math.inf


PARAM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("COM_DISARM_LAND", 2.0, lo=-1.0, hi=20.0),
    ParamSpec("COM_DISARM_PRFLT", 10.0, lo=-1.0, hi=90.0),
    ParamSpec("COM_OBL_RC_ACT", 0, MAV_PARAM_TYPE_INT32, 0, 7),
    ParamSpec("COM_OF_LOSS_T", 1.0, lo=0.0, hi=60.0),
    ParamSpec("MAV_FWDEXTSP", 1, MAV_PARAM_TYPE_INT32, 0, 1),
    ParamSpec("MC_YAW_P", 2.8, lo=0.0, hi=5.0),
    ParamSpec("MAV_SYS_ID", 1, MAV_PARAM_TYPE_INT32, 1, 250),
    ParamSpec("MIS_TAKEOFF_ALT", 2.5, lo=0.0, hi=80.0),
    ParamSpec("MPC_LAND_SPEED", 0.7, lo=0.3, hi=4.0),
    ParamSpec("MPC_THR_HOVER", 0.5, lo=0.1, hi=0.8),
    ParamSpec("MPC_TKO_SPEED", 1.5, lo=0.5, hi=5.0),
    ParamSpec("NAV_DLL_ACT", 0, MAV_PARAM_TYPE_INT32, 0, 6),
    ParamSpec("SYS_FAILURE_EN", 0, MAV_PARAM_TYPE_INT32, 0, 1),
    ParamSpec("COM_DL_LOSS_T", 10.0, lo=5.0, hi=300.0),
    ParamSpec("SIH_KDV", 0.9, lo=0.0, hi=10.0),
    ParamSpec("SIH_MASS", 1.0, lo=0.05, hi=50.0),
    ParamSpec("SIM_DELAY", 0.032, lo=0.0, hi=1.0),
    ParamSpec("SIM_NOISE_P", 0.0, lo=0.0, hi=10.0),
    ParamSpec("SIM_NOISE_V", 0.0, lo=0.0, hi=10.0),
    ParamSpec("SIM_RATE_TAU", 0.052, lo=0.001, hi=1.0),
    ParamSpec("SIM_THR_DELAY", 0.012, lo=0.0, hi=1.0),
    ParamSpec("SIM_THR_TAU", 0.03, lo=0.001, hi=1.0),
    ParamSpec("SIM_YAW_DELAY", 0.12, lo=0.0, hi=1.0),
    ParamSpec("SIM_YAW_TAU", 0.325, lo=0.001, hi=1.0),
    ParamSpec("THR_MDL_FAC", 0.0, lo=0.0, hi=1.0),
)
"""Parameters the mock models. ``SIH_*`` as PX4's SIH simulator; ``SIM_*`` are mock-only
physics knobs (inner-loop time constants, command delay, observation noise)."""

PHYSICS_PARAMS = {
    "SIH_MASS": "mass_kg",
    "SIH_KDV": "linear_drag_n_s_per_m",
    "SIM_DELAY": "input_delay_s",
    "SIM_NOISE_P": "noise_p_m",
    "SIM_NOISE_V": "noise_v_mps",
    "SIM_RATE_TAU": "rate_time_constant_s",
    "SIM_THR_DELAY": "thrust_input_delay_s",
    "SIM_THR_TAU": "thrust_time_constant_s",
    "SIM_YAW_DELAY": "yaw_input_delay_s",
    "SIM_YAW_TAU": "yaw_rate_time_constant_s",
    "THR_MDL_FAC": "thrust_model_factor",
}
"""Parameter name → ``QuadrotorParams`` field it drives."""


def param_to_wire(value: float, param_type: int) -> float:
    """Value for PARAM_VALUE.param_value: INT32 is bit-cast into the float (PX4 does so)."""
    if param_type == MAV_PARAM_TYPE_INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def param_from_wire(raw: float, param_type: int) -> float:
    """Inverse of ``param_to_wire`` for PARAM_SET."""
    if param_type == MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", raw))[0])
    return float(raw)


class ParamStore:
    """Ordered parameter table with PX4 semantics (index = position in ``PARAM_SPECS``)."""

    def __init__(self, overrides: dict[str, float] | None = None) -> None:
        self._specs = {s.name: s for s in PARAM_SPECS}
        self._names = [s.name for s in PARAM_SPECS]
        self._values = {s.name: float(s.default) for s in PARAM_SPECS}
        for name, value in (overrides or {}).items():
            self.set(name, value)

    def __len__(self) -> int:
        return len(self._names)

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def index(self, name: str) -> int:
        """Position of ``name`` in the table (KeyError if unknown)."""
        return self._names.index(name)

    def name_at(self, index: int) -> str:
        return self._names[index]

    def type_of(self, name: str) -> int:
        return self._specs[name].type

    def set(self, name: str, value: float) -> float:
        """Set ``name`` (ValueError if unknown, out of range or not finite); returns it."""
        spec = self._specs.get(name)
        if spec is None:
            raise ValueError(f"unknown parameter {name!r}")
        if not math.isfinite(value) or not spec.lo <= value <= spec.hi:
            raise ValueError(f"parameter {name} = {value} outside [{spec.lo}, {spec.hi}]")
        if spec.type == MAV_PARAM_TYPE_INT32:
            value = float(round(value))
        self._values[name] = float(value)
        return self._values[name]


# --------------------------------------------------------------------------- setpoints
class SetpointKind(IntEnum):
    """What a row of the ``SetpointTable`` asks of ``FlightControl``."""

    IDLE = 0
    RATES = 1
    ATTITUDE = 2
    POSITION = 3


# Plain ints: numpy compares/assigns them without probing the Enum for array protocols.
_K_IDLE, _K_RATES = int(SetpointKind.IDLE), int(SetpointKind.RATES)
_K_ATTITUDE, _K_POSITION = int(SetpointKind.ATTITUDE), int(SetpointKind.POSITION)


class SetpointTable:
    """Per-vehicle setpoints, one row per vehicle, written by each ``Commander``.

    ``omega_frd`` (n, 3) rad/s and ``thrust_norm`` (n,) for RATES; ``q_wxyz`` (n, 4) attitude
    of FRD relative to NED plus ``thrust_norm`` for ATTITUDE; ``p_ned`` / ``v_ned`` (n, 3)
    local NED (NaN component = not controlled) and ``yaw_rad`` (n,) for POSITION.
    ``hover_thrust_norm`` (n,) is each vehicle's ``MPC_THR_HOVER``.
    """

    def __init__(self, n: int) -> None:
        self.n = n
        self.kind = np.zeros(n, dtype=int)
        self.omega_frd = np.zeros((n, 3))
        self.thrust_norm = np.zeros(n)
        self.q_wxyz = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        self.p_ned = np.full((n, 3), np.nan)
        self.v_ned = np.full((n, 3), np.nan)
        self.yaw_rad = np.zeros(n)
        self.hover_thrust_norm = np.full(n, 0.5)


# PX4 multicopter defaults (mc_pos_control / mc_att_control params).
_KP_POS = np.array([0.95, 0.95, 1.0])          # MPC_XY_P, MPC_Z_P, 1/s
_KP_VEL = np.array([1.8, 1.8, 4.0])            # MPC_XY_VEL_P_ACC, MPC_Z_VEL_P_ACC, 1/s
_KI_VEL = np.array([0.4, 0.4, 2.0])            # MPC_XY_VEL_I_ACC, MPC_Z_VEL_I_ACC, 1/s²
_KP_ATT = np.array([6.5, 6.5, 2.8])            # MC_ROLL_P, MC_PITCH_P, MC_YAW_P, 1/s
_VEL_XY_MAX = 12.0                             # MPC_XY_VEL_MAX, m/s
_VEL_UP_MAX, _VEL_DN_MAX = 3.0, 1.5            # MPC_Z_VEL_MAX_UP / _DN, m/s
_TILT_MAX = math.radians(45.0)                 # MPC_TILTMAX_AIR
_THR_MIN = 0.12                                # MPC_THR_MIN
_INTEG_MAX = 0.5 * G_MPS2                      # integrator clamp, m/s²


def _rotation_from_b3_yaw(b3: NDArray, yaw: NDArray) -> NDArray:
    """R_ned_frd (n, 3, 3) whose body z is ``b3`` (n, 3, unit) and heading is ``yaw`` (n,):
    b2 = b3 × x_c / ‖·‖ with x_c = (cos ψ, sin ψ, 0), b1 = b2 × b3 (columns of R)."""
    c, s = np.cos(yaw), np.sin(yaw)
    x, y, z = b3[:, 0], b3[:, 1], b3[:, 2]
    R = np.empty((b3.shape[0], 3, 3))
    b2x, b2y, b2z = -z * s, z * c, x * s - y * c
    norm = np.sqrt(b2x * b2x + b2y * b2y + b2z * b2z)
    b2x, b2y, b2z = b2x / norm, b2y / norm, b2z / norm
    R[:, 0, 1], R[:, 1, 1], R[:, 2, 1] = b2x, b2y, b2z
    R[:, 0, 0], R[:, 1, 0], R[:, 2, 0] = b2y * z - b2z * y, b2z * x - b2x * z, b2x * y - b2y * x
    R[:, :, 2] = b3
    return R


def _rotation_from_q_wxyz(q: NDArray) -> NDArray:
    """Rotation matrices (n, 3, 3) from unit quaternions (n, 4) in MAVLink order."""
    return Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()


class FlightControl:
    """Vectorised PX4-style cascade: position P → velocity PI → thrust vector → attitude P.

    ``compute`` maps a ``SetpointTable`` and the local states (``p_ned``, ``v_ned`` (n, 3),
    ``R_ned_frd`` (n, 3, 3), ``on_ground`` (n,)) to ``omega_sp_frd`` (n, 3) rad/s and
    ``thrust_norm`` (n,) in [0, 1]. The attitude law is ω = −K_R e_R with
    e_R = ½ (R_dᵀR − RᵀR_d)^∨ (the geometric error of thesis eq. 5.11).
    """

    def __init__(self, n: int, decimation: int = 5) -> None:
        if decimation < 1:
            raise ValueError(f"decimation must be >= 1, got {decimation}")
        self.n = n
        self.decimation = decimation
        self._integ = np.zeros((n, 3))
        self._count = 0
        self._kind = np.full(n, -1)
        self._omega_hold = np.zeros((n, 3))
        self._thrust_hold = np.zeros(n)
        self._rates = np.zeros(0, dtype=int)

    def compute(self, table: SetpointTable, p_ned, v_ned, R_ned_frd, on_ground, dt_s: float):
        """Commands for every vehicle; position/attitude rows are recomputed every
        ``decimation`` calls (PX4 runs mc_pos_control at ≈ 50 Hz) or when a row's kind
        changes, and held in between; RATES rows pass straight through. The returned
        arrays must not be modified."""
        kind = table.kind
        if self._count % self.decimation == 0 or not np.array_equal(kind, self._kind):
            self._count = 0
            self._kind = kind.copy()
            pos = kind == _K_POSITION
            att = kind == _K_ATTITUDE
            self._rates = np.flatnonzero(kind == _K_RATES)
            self._integ[~pos] = 0.0
            self._omega_hold = np.zeros((self.n, 3))
            self._thrust_hold = np.zeros(self.n)
            if pos.any() or att.any():
                self._slow(table, pos, att, p_ned, v_ned, R_ned_frd, on_ground,
                           dt_s * self.decimation)
        self._count += 1
        if not self._rates.size:
            return self._omega_hold, self._thrust_hold
        omega = self._omega_hold.copy()
        thrust = self._thrust_hold.copy()
        omega[self._rates] = table.omega_frd[self._rates]
        thrust[self._rates] = np.clip(table.thrust_norm[self._rates], 0.0, 1.0)
        return omega, thrust

    def _slow(self, table, pos, att, p_ned, v_ned, R_ned_frd, on_ground, dt_s):
        if pos.all():    # the common case: no fancy indexing
            Rd, self._thrust_hold = self._position(table, None, p_ned, v_ned, R_ned_frd,
                                                   on_ground, dt_s)
            R, sel = R_ned_frd, None
        else:
            R_des = np.repeat(np.eye(3)[None], self.n, axis=0)
            if att.any():
                R_des[att] = _rotation_from_q_wxyz(table.q_wxyz[att])
                self._thrust_hold[att] = table.thrust_norm[att]
            if pos.any():
                R_des[pos], self._thrust_hold[pos] = self._position(
                    table, pos, p_ned, v_ned, R_ned_frd, on_ground, dt_s)
            sel = pos | att
            R, Rd = R_ned_frd[sel], R_des[sel]
        A = np.swapaxes(Rd, 1, 2) @ R                  # S = R_dᵀR − RᵀR_d = A − Aᵀ
        e_R = np.empty((A.shape[0], 3))
        e_R[:, 0] = A[:, 2, 1] - A[:, 1, 2]
        e_R[:, 1] = A[:, 0, 2] - A[:, 2, 0]
        e_R[:, 2] = A[:, 1, 0] - A[:, 0, 1]
        e_R *= -0.5 * _KP_ATT
        if sel is None:
            self._omega_hold = e_R
        else:
            self._omega_hold[sel] = e_R

    def _position(self, table, sel, p_ned, v_ned, R_ned_frd, on_ground, dt_s):
        """Rows ``sel`` (None = all) → (R_des (m, 3, 3), thrust_norm (m,))."""
        def take(a):
            return a if sel is None else a[sel]
        p_sp, v_ff, p, v = take(table.p_ned), take(table.v_ned), take(p_ned), take(v_ned)
        v_sp = np.where(np.isnan(p_sp), 0.0, _KP_POS * (p_sp - p))
        v_sp += np.where(np.isnan(v_ff), 0.0, v_ff)
        speed_xy = np.sqrt(v_sp[:, 0] ** 2 + v_sp[:, 1] ** 2)[:, None]
        v_sp[:, :2] *= np.minimum(1.0, _VEL_XY_MAX / np.maximum(speed_xy, 1e-9))
        v_sp[:, 2] = np.minimum(np.maximum(v_sp[:, 2], -_VEL_UP_MAX), _VEL_DN_MAX)
        err = v_sp - v
        flying = ~take(on_ground)
        if flying.all():
            integ = np.minimum(np.maximum(take(self._integ) + _KI_VEL * err * dt_s,
                                          -_INTEG_MAX), _INTEG_MAX)
        else:
            integ = take(self._integ).copy()
            integ[flying] = np.minimum(np.maximum(integ[flying] + _KI_VEL * err[flying] * dt_s,
                                                  -_INTEG_MAX), _INTEG_MAX)
        if sel is None:
            self._integ = integ
        else:
            self._integ[sel] = integ
        f = _KP_VEL * err + integ                           # desired acceleration, NED
        f[:, 2] = np.minimum(f[:, 2] - G_MPS2, -0.1 * G_MPS2)   # specific force; thrust up
        f_xy = np.sqrt(f[:, 0] ** 2 + f[:, 1] ** 2)[:, None]
        f[:, :2] *= np.minimum(1.0, -f[:, 2:3] * math.tan(_TILT_MAX) / np.maximum(f_xy, 1e-9))
        b3 = f / -np.sqrt((f * f).sum(axis=1))[:, None]
        R_des = _rotation_from_b3_yaw(b3, take(table.yaw_rad))
        thrust = take(table.hover_thrust_norm) * (
            (f * take(R_ned_frd)[:, :, 2]).sum(axis=1) / -G_MPS2)
        return R_des, np.minimum(np.maximum(thrust, _THR_MIN), 1.0)


# --------------------------------------------------------------------------- commander
@dataclass(frozen=True)
class StatusText:
    """A STATUSTEXT the vehicle wants to send (severity per MAV_SEVERITY)."""

    severity: int
    text: str


@dataclass(frozen=True)
class Battery:
    """Battery reading: voltage V, current A, consumed mAh, remaining fraction [0, 1]."""

    voltage_v: float
    current_a: float
    consumed_mah: float
    remaining: float


_BATTERY_CELLS = 4
_BATTERY_CAPACITY_MAH = 5000.0


class Commander:
    """PX4-like commander of one vehicle (instance ``i``, system id ``i + 1``).

    Feed it commands/setpoints with the sim time of arrival, call ``update`` once per
    physics step with the vehicle's local state, and read ``base_mode``/``custom_mode``/
    ``system_status``/``landed_state``; queued STATUSTEXTs come from ``pop_status_texts``.
    """

    def __init__(self, instance: int, table: SetpointTable,
                 params: dict[str, float] | None = None, home_alt_m: float = 0.0, *,
                 boot_s: float = 0.0) -> None:
        if not 0 <= instance < table.n:
            raise ValueError(f"instance must be in [0, {table.n}), got {instance}")
        if not (math.isfinite(boot_s) and boot_s >= 0.0):
            raise ValueError(f"boot_s must be finite and >= 0, got {boot_s}")
        self.instance = instance
        self.boot_s = boot_s
        """Sim seconds of boot: PX4 reports system_status UNINIT and refuses to arm until
        its pre-flight checks first pass (3–5 s on PX4 SITL)."""
        self.t_s = 0.0
        self.sysid = instance + 1
        self.home_alt_m = float(home_alt_m)
        """AMSL of the vehicle's home, the origin of its local frame (NAV_TAKEOFF is AMSL)."""
        self.params = ParamStore({"MAV_SYS_ID": self.sysid, **(params or {})})
        self._table = table
        self.armed = False
        self.main_mode = _M_AUTO
        self.sub_mode = _S_LOITER
        self.failsafe = False
        self.landed = True
        self.failed_sensors = 0
        """MAV_SYS_STATUS_SENSOR bits switched off by MAV_CMD_INJECT_FAILURE: SYS_STATUS
        reports them unhealthy (the physics and the estimate do not change)."""
        self._texts: list[StatusText] = []
        self.status_history: deque[StatusText] = deque(maxlen=64)
        """The most recent STATUSTEXTs, for inspection (sending drains ``pop_status_texts``)."""
        self._armed_at = 0.0
        self._landed_at = 0.0
        self._flown = False
        self._last_offboard_t: float | None = None
        self._offboard_kind = _K_IDLE
        self._of_rates = np.zeros(3)
        self._of_q = np.array([1.0, 0.0, 0.0, 0.0])
        self._of_thrust = 0.0
        self._of_p = np.full(3, np.nan)
        self._of_v = np.full(3, np.nan)
        self._of_yaw: float | None = None
        self._hold_p = (0.0, 0.0, 0.0)
        self._hold_yaw = 0.0
        self._takeoff_z = -2.5
        self._takeoff_amsl: float | None = None  # NAV_TAKEOFF param7; None: MIS_TAKEOFF_ALT
        self._mode_t0 = 0.0
        self._rtl_landing = False
        self._p = [0.0, 0.0, 0.0]
        self._yaw = 0.0
        self._consumed_mah = 0.0
        self._current_a = 0.0
        self._last_position: tuple | None = None
        table.hover_thrust_norm[instance] = self.params["MPC_THR_HOVER"]

    # ------------------------------------------------------------ status words
    @property
    def custom_mode(self) -> int:
        sub = self.sub_mode if self.main_mode == _M_AUTO else 0
        return custom_mode_word(int(self.main_mode), int(sub))

    @property
    def base_mode(self) -> int:
        """HEARTBEAT base_mode as PX4 composes it (``src/modules/mavlink/streams/
        HEARTBEAT.hpp`` from vehicle_control_mode; observed: AUTO.LOITER 0x1d, OFFBOARD with
        body rates 0x01)."""
        mode = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            mode |= MAV_MODE_FLAG_SAFETY_ARMED
        if self.main_mode in _MANUAL_INPUT:
            mode |= MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.main_mode in _STABILIZE:
            mode |= MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.main_mode == _M_AUTO:
            mode |= _AUTO_MODE_FLAGS
        return mode

    @property
    def booting(self) -> bool:
        """True until `boot_s` of sim time have passed."""
        return self.t_s < self.boot_s

    @property
    def prearm_ok(self) -> bool:
        """PX4's arming checks pass for the current mode: booted, and not in OFFBOARD
        without an offboard signal (PX4 SITL left disarmed in OFFBOARD reports UNINIT until
        setpoints stream or the mode changes), and no sensor switched off."""
        return not self.booting and not self.failed_sensors and not (self.main_mode == _M_OFFBOARD
                                         and not self.offboard_signal(self.t_s))

    @property
    def system_status(self) -> int:
        """MAV_STATE: uninit (booting, or disarmed with its arming checks failing), standby,
        active, or critical when armed in failsafe (PX4 ``HEARTBEAT.hpp``)."""
        if not self.armed:
            return MAV_STATE_STANDBY if self.prearm_ok else MAV_STATE_UNINIT
        return MAV_STATE_CRITICAL if self.failsafe else MAV_STATE_ACTIVE

    @property
    def landed_state(self) -> int:
        if self.landed:
            return MAV_LANDED_STATE_ON_GROUND
        if self.armed and self.main_mode == _M_AUTO:
            if self.sub_mode == _S_TAKEOFF:
                return MAV_LANDED_STATE_TAKEOFF
            if self.sub_mode == _S_LAND or self._rtl_landing:
                return MAV_LANDED_STATE_LANDING
        return MAV_LANDED_STATE_IN_AIR

    def mode_name(self) -> str:
        if self.main_mode == _M_AUTO:
            return f"AUTO.{self.sub_mode.name}"
        return self.main_mode.name

    @property
    def has_status_texts(self) -> bool:
        return bool(self._texts)

    def pop_status_texts(self) -> list[StatusText]:
        texts, self._texts = self._texts, []
        return texts

    def battery(self) -> Battery:
        remaining = max(0.0, 1.0 - self._consumed_mah / _BATTERY_CAPACITY_MAH)
        voltage = _BATTERY_CELLS * (3.5 + 0.7 * remaining) - 0.01 * self._current_a
        return Battery(voltage, self._current_a, self._consumed_mah, remaining)

    def offboard_signal(self, t_s: float) -> bool:
        """True while the last accepted offboard setpoint is younger than COM_OF_LOSS_T."""
        return (self._last_offboard_t is not None
                and t_s - self._last_offboard_t <= self.params["COM_OF_LOSS_T"])

    def _say(self, severity: int, text: str) -> None:
        self._texts.append(StatusText(severity, text))
        self.status_history.append(self._texts[-1])

    # ------------------------------------------------------------ parameters
    def set_param(self, name: str, value: float) -> float:
        """PARAM_SET: stores and applies the value (ValueError if invalid)."""
        if name == "MAV_SYS_ID" and value != self.sysid:
            raise ValueError("MAV_SYS_ID is fixed by the instance number in the mock")
        stored = self.params.set(name, value)
        if name == "MPC_THR_HOVER":
            self._table.hover_thrust_norm[self.instance] = stored
        return stored

    # ------------------------------------------------------------ commands
    def command(self, command_id: int, p: tuple[float, ...], t_s: float) -> int | None:
        """Handle a COMMAND_LONG/INT (NaN params read as 0); returns MAV_RESULT or None if
        the commander does not know the command (the endpoint answers it then)."""
        raw = tuple(float(x) for x in p) + (math.nan,) * (7 - len(p))
        p7 = tuple(0.0 if not math.isfinite(x) else x for x in raw[:7])
        if command_id == MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm_disarm(p7, t_s)
        if command_id == MAV_CMD_DO_SET_MODE:
            if not int(p7[0]) & 1:
                return MAV_RESULT_DENIED  # PX4 reads custom modes only with bit 0 set
            try:
                main = MainMode(int(p7[1]))
                sub = AutoSubMode(int(p7[2])) if main == _M_AUTO else _S_READY
            except ValueError:
                return MAV_RESULT_DENIED
            return self._set_mode(main, sub, t_s)
        if command_id == MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(raw[6], t_s)
        if command_id == MAV_CMD_NAV_LAND:
            # PX4 Commander.cpp: AUTO.LAND where the vehicle is (params unused), with this text.
            result = self._set_mode(_M_AUTO, _S_LAND, t_s)
            if result == MAV_RESULT_ACCEPTED:
                self._say(MAV_SEVERITY_INFO, "Landing at current position")
            return result
        if command_id == MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self._set_mode(_M_AUTO, _S_RTL, t_s)
        if command_id == MAV_CMD_INJECT_FAILURE:
            return self._inject_failure(int(p7[0] + 0.5), int(p7[1] + 0.5))
        if command_id == MAV_CMD_DO_FLIGHTTERMINATION:
            if p7[0] > 0.5:
                self._say(MAV_SEVERITY_CRITICAL, "Flight termination active")
                self._disarm()
            return MAV_RESULT_ACCEPTED
        return None

    def _inject_failure(self, unit: int, kind: int) -> int:
        """MAV_CMD_INJECT_FAILURE (param1 unit, param2 type) as PX4 takes it: denied unless
        SYS_FAILURE_EN (``src/modules/mavlink/mavlink_receiver.cpp``); a sensor switched off
        or back on as PX4's sensor simulators do it (types OFF and OK,
        ``src/modules/simulation/sensor_baro_sim/SensorBaroSim.cpp`` and its siblings);
        other units and types unsupported. (The PX4 SIH build the tests fly answers nothing
        to it, for any sensor: there its sensors cannot be failed on purpose.)"""
        if not self.params["SYS_FAILURE_EN"]:
            return MAV_RESULT_DENIED
        bit = FAILURE_UNIT_SENSOR_BITS.get(unit)
        if bit is None or kind not in (_FAILURE_TYPE_OK, _FAILURE_TYPE_OFF):
            return MAV_RESULT_UNSUPPORTED
        self.failed_sensors = self.failed_sensors | bit if kind == _FAILURE_TYPE_OFF \
            else self.failed_sensors & ~bit
        return MAV_RESULT_ACCEPTED

    def _takeoff(self, alt_amsl: float, t_s: float) -> int:
        """NAV_TAKEOFF as PX4 reads it (navigator ``navigator_main.cpp`` stores param7 as the
        takeoff altitude AMSL, ``takeoff.cpp`` ``set_takeoff_position`` applies it): climb
        where the vehicle is to param7; NaN takes MIS_TAKEOFF_ALT above the current
        altitude ("Using default takeoff altitude"); below the current altitude it stays
        there ("Already higher than takeoff altitude"). A repeated command re-targets."""
        result = self._set_mode(_M_AUTO, _S_TAKEOFF, t_s)
        if result != MAV_RESULT_ACCEPTED:
            return result
        here = self.home_alt_m - self._p[2]
        if not math.isfinite(alt_amsl):
            self._takeoff_amsl = None
            self._say(MAV_SEVERITY_INFO, "Using default takeoff altitude: "
                      f"{self.params['MIS_TAKEOFF_ALT']:.1f} m")
        else:
            self._takeoff_amsl = alt_amsl
            if alt_amsl < here:
                self._say(MAV_SEVERITY_CRITICAL, "Already higher than takeoff altitude")
        self._takeoff_z = self._takeoff_target_z()
        return result

    def _takeoff_target_z(self) -> float:
        """Local NED z (down) the takeoff climbs to, from where the vehicle is now."""
        here = self.home_alt_m - self._p[2]
        if self._takeoff_amsl is None:
            return self._p[2] - self.params["MIS_TAKEOFF_ALT"]
        return self.home_alt_m - max(self._takeoff_amsl, here)

    def _arm_disarm(self, p: tuple[float, ...], t_s: float) -> int:
        if p[0] > 0.5:
            if self.armed:
                return MAV_RESULT_ACCEPTED
            if t_s < self.boot_s or self.failed_sensors:  # PX4 Commander::arm(): the health
                # and arming checks fail
                self._say(MAV_SEVERITY_CRITICAL,
                          "Arming denied: Resolve system health failures first")
                return MAV_RESULT_TEMPORARILY_REJECTED
            if self.main_mode == _M_OFFBOARD and not self.offboard_signal(t_s):
                self._say(MAV_SEVERITY_CRITICAL, "Arming denied: no offboard signal")
                return MAV_RESULT_TEMPORARILY_REJECTED
            if self.main_mode == _M_AUTO and self.sub_mode == _S_LAND:
                self._say(MAV_SEVERITY_CRITICAL, "Arming denied: not in a takeoff-capable mode")
                return MAV_RESULT_TEMPORARILY_REJECTED
            self.armed = True
            self._armed_at = t_s
            self._flown = not self.landed
            self.failsafe = False
            self._enter_mode_setpoints(t_s)
            self._say(MAV_SEVERITY_INFO, "Armed by external command")
            return MAV_RESULT_ACCEPTED
        if not self.armed:
            return MAV_RESULT_ACCEPTED
        if not self.landed and int(p[1]) != FORCE_DISARM_MAGIC:
            self._say(MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return MAV_RESULT_DENIED
        self._disarm()
        self._say(MAV_SEVERITY_INFO, "Disarmed by external command")
        return MAV_RESULT_ACCEPTED

    def _disarm(self) -> None:
        self.armed = False
        self.failsafe = False

    def _set_mode(self, main: MainMode, sub: AutoSubMode, t_s: float) -> int:
        if self.armed:
            if main == _M_OFFBOARD and not self.offboard_signal(t_s):
                self._say(MAV_SEVERITY_CRITICAL,
                          "Switching to Offboard is currently not available: no offboard signal")
                return MAV_RESULT_TEMPORARILY_REJECTED
            if main in (_M_MANUAL, _M_ACRO, _M_STABILIZED):
                self._say(MAV_SEVERITY_CRITICAL, "Switching mode denied: no manual control")
                return MAV_RESULT_TEMPORARILY_REJECTED
            if main == _M_AUTO and sub == _S_MISSION:
                self._say(MAV_SEVERITY_CRITICAL, "Switching to Mission denied: no mission")
                return MAV_RESULT_TEMPORARILY_REJECTED
        if main == self.main_mode and (main != _M_AUTO or sub == self.sub_mode):
            return MAV_RESULT_ACCEPTED  # duplicates (MAVSDK retries) are idempotent
        if not (main == _M_AUTO and sub == _S_TAKEOFF):
            self._takeoff_amsl = None  # a takeoff altitude holds for that takeoff only
        self.main_mode, self.sub_mode = main, sub
        self.failsafe = False
        self._enter_mode_setpoints(t_s)
        return MAV_RESULT_ACCEPTED

    def _enter_mode_setpoints(self, t_s: float) -> None:
        self._mode_t0 = t_s
        self._hold_p = (self._p[0], self._p[1], self._p[2])
        self._hold_yaw = self._yaw
        self._rtl_landing = False
        self._takeoff_z = self._takeoff_target_z()

    # ------------------------------------------------------------ offboard setpoints
    def attitude_target(self, type_mask: int, q_wxyz, rates_frd, thrust: float, t_s: float) -> bool:
        """SET_ATTITUDE_TARGET (PX4 mavlink_receiver rules); False = ignored as invalid."""
        if not self.params["MAV_FWDEXTSP"]:
            return False
        use_rates = not (type_mask & _ROLL_PITCH_RATE_IGNORE)
        use_att = not (type_mask & ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE)
        # THROTTLE_IGNORE: PX4 applies zero thrust.
        thrust = 0.0 if type_mask & ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE else thrust
        if not math.isfinite(thrust):
            return False
        # Attitude wins when bit 7 is clear (PX4 mavlink_receiver: attitude before rates).
        if use_att:
            q = np.asarray(q_wxyz, dtype=float)
            norm = float(np.linalg.norm(q))
            if not np.all(np.isfinite(q)) or norm < 1e-6:
                return False
            self._offboard_kind = _K_ATTITUDE
            self._of_q = q / norm
        elif use_rates:
            yaw_rate = (0.0 if type_mask & ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
                        else rates_frd[2])
            rates = (rates_frd[0], rates_frd[1], yaw_rate)
            if not all(math.isfinite(r) for r in rates):
                return False
            self._offboard_kind = _K_RATES
            self._of_rates = np.array(rates, dtype=float)
        else:
            return False
        self._of_thrust = min(max(float(thrust), 0.0), 1.0)
        self._last_offboard_t = t_s
        return True

    def position_target(self, type_mask: int, p_ned, v_ned, yaw: float, t_s: float) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED (position/velocity/yaw)."""
        if not self.params["MAV_FWDEXTSP"]:
            return False
        p = np.where([type_mask & bit for bit in _POSITION_IGNORE], np.nan, p_ned).astype(float)
        v = np.where([type_mask & bit for bit in _VELOCITY_IGNORE], np.nan, v_ned).astype(float)
        if np.isinf(p).any() or np.isinf(v).any() or (np.isnan(p) & np.isnan(v)).all():
            return False
        self._offboard_kind = _K_POSITION
        self._of_p, self._of_v = p, v
        self._of_yaw = (yaw if not type_mask & POSITION_TARGET_TYPEMASK_YAW_IGNORE
                        and math.isfinite(yaw) else None)
        self._last_offboard_t = t_s
        return True

    # ------------------------------------------------------------ periodic update
    def update(self, t_s: float, dt_s: float, p_ned, yaw_rad: float, on_ground: bool,
               thrust_frac: float) -> None:
        """Advance the state machine to ``t_s`` and write this vehicle's setpoint row.

        ``p_ned`` local NED position (m, 3 numbers), ``yaw_rad`` heading, ``on_ground`` from
        the land detector, ``thrust_frac`` = thrust / max thrust (drives the battery model).
        """
        self.t_s = t_s
        self._p = p_ned
        self._yaw = yaw_rad
        if on_ground != self.landed:
            self.landed = on_ground
            self._landed_at = t_s
        if self.armed and not on_ground:
            self._flown = True
        self._current_a = (1.0 + 30.0 * thrust_frac) if self.armed else 0.3
        self._consumed_mah += self._current_a * dt_s / 3.6
        self._auto_disarm(t_s)
        self._offboard_failsafe(t_s)
        self._write_setpoint(t_s)

    def _auto_disarm(self, t_s: float) -> None:
        if not (self.armed and self.landed):
            return
        if self._flown:
            limit, why = self.params["COM_DISARM_LAND"], "landing"
            since = self._landed_at
        else:
            limit, why = self.params["COM_DISARM_PRFLT"], "no takeoff"
            since = self._armed_at
            if self.main_mode == _M_AUTO and self.sub_mode == _S_TAKEOFF:
                return
        if limit > 0.0 and t_s - since > limit:
            self._disarm()
            self._say(MAV_SEVERITY_INFO, f"Disarmed by auto disarm after {why}")

    def _offboard_failsafe(self, t_s: float) -> None:
        if not (self.armed and self.main_mode == _M_OFFBOARD) or self.offboard_signal(t_s):
            return
        action = int(self.params["COM_OBL_RC_ACT"])
        self._say(MAV_SEVERITY_CRITICAL, "Failsafe activated: offboard signal lost")
        # COM_OBL_RC_ACT: 0 position, 1 altitude, 2 stabilized (both held like position here,
        # there is no RC), 3 return, 4 land, 5 hold, 6 terminate, 7 disarm.
        if action in (6, 7):
            self._disarm()
            return
        main, sub = {
            0: (_M_POSCTL, _S_READY), 1: (_M_ALTCTL, _S_READY),
            2: (_M_POSCTL, _S_READY), 3: (_M_AUTO, _S_RTL),
            4: (_M_AUTO, _S_LAND), 5: (_M_AUTO, _S_LOITER),
        }[action]
        self.main_mode, self.sub_mode = main, sub
        self._enter_mode_setpoints(t_s)
        self.failsafe = True

    def _write_setpoint(self, t_s: float) -> None:
        tab, i = self._table, self.instance
        if not self.armed:
            tab.kind[i] = _K_IDLE
            return
        if self.main_mode == _M_OFFBOARD:
            kind = self._offboard_kind
            tab.kind[i] = kind
            if kind == _K_RATES:
                tab.omega_frd[i] = self._of_rates
                tab.thrust_norm[i] = self._of_thrust
            elif kind == _K_ATTITUDE:
                tab.q_wxyz[i] = self._of_q
                tab.thrust_norm[i] = self._of_thrust
            elif kind == _K_POSITION:
                yaw = self._hold_yaw if self._of_yaw is None else self._of_yaw
                self._position(self._of_p, self._of_v, yaw)
            return
        sub = self.sub_mode if self.main_mode == _M_AUTO else None
        nan = math.nan
        if sub == _S_TAKEOFF:
            # Smooth climb at MPC_TKO_SPEED to MIS_TAKEOFF_ALT, then AUTO.LOITER (PX4).
            speed = self.params["MPC_TKO_SPEED"]
            z_ref = max(self._takeoff_z, self._hold_p[2] - speed * (t_s - self._mode_t0))
            climbing = z_ref > self._takeoff_z
            self._position((self._hold_p[0], self._hold_p[1], z_ref),
                           (nan, nan, -speed if climbing else 0.0), self._hold_yaw)
            if not climbing and abs(self._p[2] - self._takeoff_z) < 0.2:
                self.sub_mode = _S_LOITER
                self._hold_p = (self._hold_p[0], self._hold_p[1], self._takeoff_z)
                self._say(MAV_SEVERITY_INFO, "Takeoff complete")
            return
        if sub == _S_RTL and not self._rtl_landing:
            self._position((0.0, 0.0, self._hold_p[2]), (nan, nan, nan), self._hold_yaw)
            if math.hypot(self._p[0], self._p[1]) < 1.0:
                self._rtl_landing = True
                self._hold_p = (0.0, 0.0, self._p[2])
            return
        if sub in (_S_LAND, _S_RTL):
            if self.landed and self._flown:
                tab.kind[i] = _K_IDLE   # touched down: spool down, wait auto-disarm
                return
            self._position((self._hold_p[0], self._hold_p[1], nan),
                           (nan, nan, self.params["MPC_LAND_SPEED"]), self._hold_yaw)
            return
        if self.landed and not self._flown:
            tab.kind[i] = _K_IDLE   # hold/position on the ground: stay idle
            return
        self._position(self._hold_p, (nan, nan, nan), self._hold_yaw)

    def _position(self, p, v, yaw: float) -> None:
        tab, i = self._table, self.instance
        key = (tuple(p), tuple(v), yaw)
        if tab.kind[i] == _K_POSITION and key == self._last_position:
            return   # unchanged (hold): skip the row writes
        self._last_position = key
        tab.kind[i] = _K_POSITION
        tab.p_ned[i] = p
        tab.v_ned[i] = v
        tab.yaw_rad[i] = yaw
