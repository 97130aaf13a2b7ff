"""The MAVLink link to one PX4 vehicle (pymavlink), in the mission's ENU/FLU frames.

`VehicleLink(url)` opens nothing; `connect()` opens the port, waits for the autopilot's
HEARTBEAT (component 1), requests position/attitude streams, reads the parameters the
controller needs and the vehicle's EKF origin, and from then on keeps a thread-safe latest
state. Every PX4 reports LOCAL_POSITION_NED from its own EKF origin; the link maps it into
the mission's shared ENU frame through the origin's geodetic position (GPS_GLOBAL_ORIGIN, or
HOME_POSITION minus home's local position) and the mission origin, so vehicles started 10 m
apart come out 10 m apart.

Processing is explicit: `poll()` reads what arrived — at most `rx_budget_s` of real time and
`rx_max_reads` datagrams per call, the rest waits for the next call (and what overflows the
socket's buffer meanwhile is dropped by the kernel and counted, `rx_overflow`), so no flood
can hold the caller's control cycle —, updates the state, sends our 1 Hz HEARTBEAT, resends
unanswered commands and detects heartbeat loss. Call it from a loop (one thread can serve
many links), or let `start()` run it in a background thread. All times come from the
injected `Clock`. On UDP only the messages the link uses are decoded; the others are
recognised from the frame header and dropped, and the streams it does not use are switched
off at connect (SET_MESSAGE_INTERVAL −1, which PX4's `MavlinkReceiver::set_message_interval`
takes as "stop the stream").

Only the vehicle is heard (`offboard.ports`): the UDP port is bound exclusively (a second
bind of it fails) and is locked onto the vehicle's address by the first valid autopilot
frame — a HEARTBEAT from component 1 of the expected system, validly signed when a key is
set — after which the kernel delivers that address's datagrams only and everything we send
goes there only (before the lock nothing is sent). Datagrams from anyone else that were
already queued are counted (`rx_foreign_source`) and dropped undecoded. With a signing key
every frame must carry a valid signature: unsigned frames (HEARTBEAT included) are counted
(`rx_unsigned`) and change nothing; bad signatures and replays are `rx_bad`.

PX4 behaviour followed here (see docs in the module-level constants): modes are
`custom_mode = main << 16 | sub << 24` with base_mode bit 0; DO_SET_MODE needs param1 bit 0;
SET_ATTITUDE_TARGET type_mask 128 (attitude ignored, body rates + thrust used) — never
THROTTLE_IGNORE (bit 6), which makes PX4 apply zero thrust; commands are resent with an
incremented `confirmation` until a COMMAND_ACK arrives.

pymavlink is the codec only (`pymavlink.dialects.v20.all`, MAVLink 2 from the first byte:
`common` and the dialects — pymavlink 2.4's `common` module predates CURRENT_MODE, which
PX4 sends); the link imports nothing that changes process-wide state.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import math
import select
import struct
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import all as mavlink

from coordination.transport import decode_frame, signing_timestamp_from_unix
from offboard import frames
from offboard.address import parse_address
from offboard.clock import Clock, MonotonicClock
from offboard.errors import LinkError
from offboard.frames import GeodeticPoint
from offboard.ports import StreamPort, UdpPort, open_port
from offboard.sample_clock import SampleClock
from sitl_mock.wire import PacketError, UnsignedFrames

AUTOPILOT_COMPID = 1  # MAV_COMP_ID_AUTOPILOT1: the only component treated as the autopilot
_NON_VEHICLE_TYPES = frozenset(
    {mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_TYPE_GIMBAL}
)
# SET_ATTITUDE_TARGET type_mask: bit 7 = attitude ignored; bits 0-2 clear = body rates used;
# bit 6 (THROTTLE_IGNORE) clear = thrust used.
RATES_THRUST_TYPE_MASK = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
_IDENTITY_Q = (1.0, 0.0, 0.0, 0.0)  # SET_ATTITUDE_TARGET.q, ignored with type_mask bit 7
# MAV_CMD_COMPONENT_ARM_DISARM param2 that disarms even in the air (MAVLink common.xml; PX4
# src/modules/commander/Commander.cpp compares param2 with 21196).
FORCE_DISARM_MAGIC = 21196.0
_INT_PARAM_TYPES = {
    mavlink.MAV_PARAM_TYPE_UINT8: "<I",
    mavlink.MAV_PARAM_TYPE_INT8: "<i",
    mavlink.MAV_PARAM_TYPE_UINT16: "<I",
    mavlink.MAV_PARAM_TYPE_INT16: "<i",
    mavlink.MAV_PARAM_TYPE_UINT32: "<I",
    mavlink.MAV_PARAM_TYPE_INT32: "<i",
}
# Streams PX4 sends on its offboard link by default that the link does not use: turned off
# at connect (SET_MESSAGE_INTERVAL −1) so a process serving many vehicles does not spend
# its time parsing them (ATTITUDE alone is 100 Hz).
DEFAULT_QUIET_STREAMS = ("ATTITUDE", "HIGHRES_IMU", "GLOBAL_POSITION_INT", "ALTITUDE",
                         "VFR_HUD", "GPS_RAW_INT", "ODOMETRY", "ATTITUDE_TARGET")


def quiet_streams(*, imu: bool) -> tuple[str, ...]:
    """`DEFAULT_QUIET_STREAMS`, keeping HIGHRES_IMU (50 Hz) on when `imu`: its specific
    force is what the agent's hover thrust estimate measures (`LinkState.f_flu`)."""
    return tuple(s for s in DEFAULT_QUIET_STREAMS if not (imu and s == "HIGHRES_IMU"))

_RX_MIN_READS = 16  # datagrams a poll reads whatever its time budget (PX4 sends ~3 a cycle)
DEFAULT_PARAMS = ("MPC_THR_HOVER", "THR_MDL_FAC", "COM_OF_LOSS_T", "COM_OBL_RC_ACT")
STATE_STREAM_HZ = 10.0  # CURRENT_MODE / EXTENDED_SYS_STATE rate asked for at connect
# A heartbeat contradicting an accepted ARM/DISARM this soon after the ACK was sent before
# the change (PX4 answers the command, then publishes vehicle_status): it is ignored.
ACK_STATE_GRACE_S = 0.5


class Px4Mode(enum.Enum):
    """PX4 flight modes as (main, sub) custom-mode pairs (PX4
    ``src/modules/commander/px4_custom_mode.h``)."""

    UNKNOWN = (0, 0)
    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    AUTO_READY = (4, 1)
    TAKEOFF = (4, 2)
    HOLD = (4, 3)  # AUTO.LOITER
    MISSION = (4, 4)
    RTL = (4, 5)
    LAND = (4, 6)
    PRECLAND = (4, 9)
    ACRO = (5, 0)
    OFFBOARD = (6, 0)
    STABILIZED = (7, 0)
    TERMINATION = (10, 0)

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> Px4Mode:
        """Decode HEARTBEAT.custom_mode = main << 16 | sub << 24."""
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        mode = _MODES_BY_VALUE.get((main, sub))
        if mode is None and main != 4:  # non-AUTO modes carry no sub mode
            mode = _MODES_BY_VALUE.get((main, 0))
        return mode if mode is not None else cls.UNKNOWN


_MODES_BY_VALUE = {m.value: m for m in Px4Mode}


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE from EXTENDED_SYS_STATE."""

    UNDEFINED = mavlink.MAV_LANDED_STATE_UNDEFINED
    ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
    IN_AIR = mavlink.MAV_LANDED_STATE_IN_AIR
    TAKEOFF = mavlink.MAV_LANDED_STATE_TAKEOFF
    LANDING = mavlink.MAV_LANDED_STATE_LANDING


class ConnectTimeout(LinkError):
    """No autopilot heartbeat (or origin/parameter) within the connect timeout."""


class CommandRejected(LinkError):
    """The vehicle answered a command with a result other than ACCEPTED."""

    def __init__(self, url: str, command: str, result: str) -> None:
        super().__init__(f"{url}: {command} rejected by the vehicle: {result}")
        self.command = command
        self.result = result


class CommandTimeout(LinkError):
    """No COMMAND_ACK after all retries."""


@dataclass(frozen=True)
class LinkEvent:
    """Something the vehicle or link did: `kind` in {"connected", "lost", "regained",
    "mode", "armed", "disarmed", "landed_state", "origin", "statustext", "health",
    "warning"}; `t` is clock time, `detail` human-readable ("health": SYS_STATUS's set of
    sensors present and enabled but unhealthy changed)."""

    t: float
    kind: str
    detail: str


@dataclass(frozen=True)
class LinkStats:
    """Counters since `open()`: decoded messages (`rx_messages`, of which `rx_foreign`
    came from another system/component), malformed, badly signed or replayed frames and
    datagram bytes that are no frame (`rx_bad`), unsigned frames on a signed link
    (`rx_unsigned`), UDP frames of messages the link does not use, dropped undecoded
    (`rx_skipped`), datagrams from an address other than the vehicle's (`rx_foreign_source`),
    polls that ran out of receive budget (`rx_budget_spent`), datagrams the kernel dropped
    because the socket's buffer was full (`rx_overflow`), and what was sent (`tx_unsent`:
    frames with nowhere to go before the vehicle was heard, or that the OS refused)."""

    rx_messages: int
    rx_bad: int
    rx_unsigned: int
    rx_foreign: int
    rx_foreign_source: int
    rx_skipped: int
    rx_budget_spent: int
    rx_overflow: int
    tx_setpoints: int
    tx_commands: int
    tx_heartbeats: int
    tx_unsent: int


@dataclass(frozen=True)
class LinkState:
    """Latest vehicle state. Times `t_*` are clock seconds of receipt (NaN = never).

    Raw PX4 values: `p_ned`, `v_ned` (m, m/s, local NED of the vehicle's own EKF origin),
    `q_ned_frd` (w, x, y, z: attitude of FRD relative to NED), `omega_frd` (rad/s, FRD body
    rates relative to NED, expressed in FRD). Mission frame: `p_enu`, `v_enu` (shared
    mission ENU), `R_enu_flu` (maps FLU vectors to ENU), `omega_flu`; `p_enu` is valid only
    when `origin_known` (or no mission origin was given: then ENU of the vehicle's origin).
    IMU (HIGHRES_IMU, if its stream is on: `quiet_streams`): `f_flu` the accelerometers'
    specific force (m/s², FLU; thrust and drag over mass, gravity not included: 9.8 m/s²
    up at rest), `imu_time_usec` PX4's sample time (0 = never heard), `t_imu` receipt.
    `t_position_sampled`: when PX4 took the position sample, on this clock (its
    `time_boot_ms` mapped by `offboard.sample_clock.SampleClock`; ≤ `t_position`).
    `unhealthy_sensors`: SYS_STATUS sensors present and enabled but not healthy, less the
    pre-arm bit (MAV_SYS_STATUS_SENSOR bits; 0 = all healthy or never heard).
    """

    sysid: int
    compid: int
    autopilot: int
    armed: bool
    mode: Px4Mode
    custom_mode: int
    system_status: int
    landed_state: LandedState
    lost: bool
    origin_known: bool
    t_heartbeat: float
    t_position: float
    t_attitude: float
    time_boot_ms: int
    p_ned: np.ndarray
    v_ned: np.ndarray
    q_ned_frd: np.ndarray
    omega_frd: np.ndarray
    p_enu: np.ndarray
    v_enu: np.ndarray
    R_enu_flu: np.ndarray
    omega_flu: np.ndarray
    f_flu: np.ndarray = field(default_factory=lambda: _frozen(np.full(3, np.nan)))
    imu_time_usec: int = 0
    t_imu: float = math.nan
    t_position_sampled: float = math.nan
    unhealthy_sensors: int = 0

    def position_age(self, now: float) -> float:
        """Seconds since the last LOCAL_POSITION_NED (inf if never)."""
        return _age(now, self.t_position)

    def attitude_age(self, now: float) -> float:
        """Seconds since the last ATTITUDE_QUATERNION (inf if never)."""
        return _age(now, self.t_attitude)

    def heartbeat_age(self, now: float) -> float:
        """Seconds since the last autopilot HEARTBEAT (inf if never)."""
        return _age(now, self.t_heartbeat)


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


_LINK_STATE_FIELDS = frozenset(f.name for f in dataclasses.fields(LinkState))


def _snapshot(**values: Any) -> LinkState:
    """`LinkState(**values)`, every field given, filled at once: a frozen dataclass's
    `__init__` sets its 27 fields one `object.__setattr__` at a time, a third of a
    snapshot's cost on the receive path (17 µs of 45 on a 2-core machine). Still frozen."""
    if values.keys() != _LINK_STATE_FIELDS:
        raise TypeError(f"LinkState fields: missing {sorted(_LINK_STATE_FIELDS - values.keys())}, "
                        f"unknown {sorted(values.keys() - _LINK_STATE_FIELDS)}")
    state = object.__new__(LinkState)
    state.__dict__.update(values)
    return state


def _age(now: float, t: float) -> float:
    return math.inf if math.isnan(t) else now - t


#: MAV_SEVERITY names by value (STATUSTEXT.severity).
SEVERITY_NAMES = ("EMERGENCY", "ALERT", "CRITICAL", "ERROR", "WARNING", "NOTICE", "INFO",
                  "DEBUG")
#: Severities up to this one (MAV_SEVERITY_WARNING) are refusals, failsafes and warnings.
WARNING_SEVERITY = mavlink.MAV_SEVERITY_WARNING
_STATUSTEXT_CHUNK = 50  # STATUSTEXT.text is char[50]


def state_name(system_status: int) -> str:
    """HEARTBEAT.system_status (MAV_STATE) as a word ("UNINIT", "STANDBY")."""
    entry = mavlink.enums["MAV_STATE"].get(system_status)
    return entry.name.removeprefix("MAV_STATE_") if entry is not None else str(system_status)


def severity_name(severity: int) -> str:
    """MAV_SEVERITY as a word ("CRITICAL"); out-of-range values as "SEVERITY n"."""
    return SEVERITY_NAMES[severity] if 0 <= severity < len(SEVERITY_NAMES) else \
        f"SEVERITY {severity}"


@dataclass(frozen=True)
class StatusText:
    """One (reassembled) STATUSTEXT of the vehicle: clock time of its first chunk, MAV_SEVERITY,
    text."""

    t: float
    severity: int
    text: str

    def __str__(self) -> str:
        return f"{severity_name(self.severity)}: {self.text}"


class StatustextAssembler:
    """Reassembles MAVLink 2 STATUSTEXT chunks (pure, no I/O).

    A text longer than 50 characters is sent as chunks that share `id`, numbered by
    `chunk_seq` 0, 1, …; a chunk shorter than 50 characters (NUL-padded) ends it
    (PX4 `src/modules/mavlink/streams/STATUSTEXT.hpp`; a text of exactly k·50 characters
    has no shorter chunk after it). `feed` returns the texts it completed; `flush(now)`
    also gives up on texts whose next chunk has not come within `timeout_s` (a lost chunk,
    or one of those k·50-character texts), keeping what arrived. A chunk that does not
    continue its id's text (a gap in chunk_seq, a new chunk 0) completes the old one first.
    """

    def __init__(self, timeout_s: float = 0.5) -> None:
        self.timeout_s = timeout_s
        self._open: dict[int, tuple[float, int, int, list[str]]] = {}  # id → t, sev, seq, parts

    def feed(self, now: float, severity: int, text: str | bytes, msg_id: int = 0,
             chunk_seq: int = 0) -> list[StatusText]:
        if isinstance(text, bytes):
            text = text.decode("utf-8", "replace")
        text = text.split("\x00", 1)[0]
        done = self.flush(now)
        last = len(text) < _STATUSTEXT_CHUNK
        part = self._open.pop(msg_id, None)
        if part is not None and chunk_seq != part[2] + 1:
            done.append(_status_text(part))
            part = None
        if part is None:
            part = (now, int(severity), chunk_seq, [text])
        else:
            part = (part[0], part[1], chunk_seq, [*part[3], text])
        if last:
            done.append(_status_text(part))
        else:
            self._open[msg_id] = part
        return done

    def flush(self, now: float) -> list[StatusText]:
        """Texts whose next chunk is overdue (all of them with now = inf)."""
        stale = [k for k, part in self._open.items() if now - part[0] > self.timeout_s]
        return [_status_text(self._open.pop(k)) for k in stale]


def _status_text(part: tuple[float, int, int, list[str]]) -> StatusText:
    return StatusText(part[0], part[1], "".join(part[3]).rstrip())


#: MAV_SYS_STATUS_SENSOR bits named in pre-flight messages.
SENSOR_NAMES = {
    0x01: "gyro", 0x02: "accelerometer", 0x04: "magnetometer", 0x08: "barometer",
    0x10: "differential pressure", 0x20: "GPS", 0x40: "optical flow", 0x80: "vision position",
    0x100: "laser position", 0x200: "ground truth", 0x400: "rate control",
    0x800: "attitude control", 0x1000: "yaw control", 0x2000: "altitude control",
    0x4000: "position control", 0x8000: "motor outputs", 0x10000: "RC receiver",
    0x20000: "gyro 2", 0x40000: "accelerometer 2", 0x80000: "magnetometer 2",
    0x100000: "geofence", 0x200000: "AHRS", 0x400000: "terrain", 0x800000: "reverse motor",
    0x1000000: "logging", 0x2000000: "battery", 0x4000000: "proximity", 0x8000000: "satcom",
    0x10000000: "pre-arm checks", 0x20000000: "obstacle avoidance", 0x40000000: "propulsion",
}
PREARM_CHECK_BIT = 0x10000000  # MAV_SYS_STATUS_PREARM_CHECK: PX4's arming checks pass
#: The sensors a multicopter's state estimate rests on (gyros, accelerometers,
#: magnetometers, barometer, GPS, AHRS): one of them unhealthy in flight and its position
#: and attitude can no longer be trusted to hold a planned separation.
NAVIGATION_SENSOR_BITS = 0x01 | 0x02 | 0x04 | 0x08 | 0x20 | 0x20000 | 0x40000 | 0x80000 \
    | 0x200000


def sensor_names(bits: int) -> str:
    """The MAV_SYS_STATUS_SENSOR bits set in `bits`, named (`SENSOR_NAMES`), comma-joined."""
    return ", ".join(name for bit, name in SENSOR_NAMES.items() if bits & bit)


@dataclass(frozen=True)
class VehicleHealth:
    """What the vehicle published about its health (None / NaN = never received).

    SYS_STATUS: `sensors_present`, `sensors_enabled`, `sensors_health` (MAV_SYS_STATUS_SENSOR
    bit masks; PX4 sets `PREARM_CHECK_BIT` in health when its arming checks pass),
    `battery_remaining_pct` (−1 = unknown), `battery_voltage_v`. GPS_RAW_INT: `gps_fix_type`
    (GPS_FIX_TYPE, 3 = 3-D), `gps_satellites`. ESTIMATOR_STATUS: `estimator_flags`
    (ESTIMATOR_STATUS_FLAGS). HOME_POSITION: `home_known`. HEARTBEAT: `system_status`
    (MAV_STATE). Times are clock seconds of receipt.
    """

    system_status: int
    sensors_present: int | None
    sensors_enabled: int | None
    sensors_health: int | None
    battery_remaining_pct: int | None
    battery_voltage_v: float
    gps_fix_type: int | None
    gps_satellites: int | None
    estimator_flags: int | None
    home_known: bool
    t_sys_status: float
    t_gps: float
    t_estimator: float

    @property
    def unhealthy_sensors(self) -> int:
        """Bits present and enabled but not healthy (how QGC and MAVSDK read SYS_STATUS)."""
        if self.sensors_present is None or self.sensors_enabled is None \
                or self.sensors_health is None:
            return 0
        return self.sensors_present & self.sensors_enabled & ~self.sensors_health


def decode_param_value(value: float, param_type: int) -> float:
    """PARAM_VALUE.param_value → number; integer types are bit-cast into the float field."""
    fmt = _INT_PARAM_TYPES.get(param_type)
    if fmt is None:
        return float(value)
    return float(struct.unpack(fmt, struct.pack("<f", value))[0])


class _PortWriter:
    """The codec's output file: every packed frame goes to the port (the vehicle only)."""

    def __init__(self, port: UdpPort | StreamPort) -> None:
        self.port = port

    def write(self, data: bytes) -> None:
        self.port.send(bytes(data))


@dataclass
class _Pending:
    """A command awaiting COMMAND_ACK (internal, mutated only under the link lock)."""

    command: int
    name: str
    params: tuple[float, ...]
    attempts: int = 0
    t_sent: float = -math.inf
    result: int | None = None
    done: bool = False
    failed: str = ""


class PendingCommand:
    """Handle on a command sent with `send_command()`; poll `done`/`check()` from a loop."""

    def __init__(self, link: VehicleLink, pending: _Pending) -> None:
        self._link = link
        self._pending = pending

    @property
    def name(self) -> str:
        return self._pending.name

    @property
    def done(self) -> bool:
        """True once ACKed (any result) or out of retries."""
        return self._pending.done

    def check(self) -> bool:
        """True if accepted, False while waiting; raises CommandRejected/CommandTimeout."""
        p = self._pending
        if not p.done:
            return False
        if p.failed:
            raise CommandTimeout(p.failed)
        if p.result != mavlink.MAV_RESULT_ACCEPTED:
            raise CommandRejected(self._link.url, p.name, _result_name(p.result))
        return True


def _result_name(result: int | None) -> str:
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"result {result}"


def _command_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"command {command}"


@dataclass
class _Telemetry:
    """Mutable latest values (internal, guarded by the link lock)."""

    sysid: int = 0
    compid: int = 0
    autopilot: int = 0
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    landed_state: LandedState = LandedState.UNDEFINED
    lost: bool = False
    t_heartbeat: float = math.nan
    t_position: float = math.nan
    t_position_sampled: float = math.nan
    t_attitude: float = math.nan
    time_boot_ms: int = 0
    # The latest samples as floats: arrays are made of them once per sample, when a
    # snapshot asks (`VehicleLink.state`), not for every message heard.
    p_ned: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    v_ned: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    q_ned_frd: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)  # unit
    omega_frd: tuple[float, float, float] = (0.0, 0.0, 0.0)
    f_flu: np.ndarray = field(default_factory=lambda: _frozen(np.full(3, np.nan)))
    imu_time_usec: int = 0
    t_imu: float = math.nan
    origin: GeodeticPoint | None = None
    origin_from_home: bool = False
    pos_seq: int = 0  # LOCAL_POSITION_NED / ATTITUDE_QUATERNION counters (cache keys)
    att_seq: int = 0
    # (armed, until): the armed state an accepted ARM/DISARM ACK set, and until when (clock
    # s) a heartbeat saying otherwise is one PX4 sent before the change (stale).
    armed_ack: tuple[bool, float] | None = None
    sys_status: tuple[int, int, int, int, float] | None = None  # present, enabled, health, %, V
    t_sys_status: float = math.nan
    unhealthy_sensors: int = 0  # of the last SYS_STATUS, less the pre-arm bit
    gps: tuple[int, int] | None = None  # fix type, satellites
    t_gps: float = math.nan
    estimator_flags: int | None = None
    t_estimator: float = math.nan
    home_known: bool = False


class VehicleLink:
    """MAVLink link to one PX4 autopilot; the constructor does no I/O.

    Args:
        url: `udpin://127.0.0.1:14540` (PX4 SITL instance 0), `udpout://host:port`,
            `tcp://host:port`, `serial:///dev/ttyACM0:921600`, or any other form
            `offboard.address.parse_address` accepts (MAVSDK's and MAVProxy's).
        clock: time source for timestamps, timeouts and heartbeat rate.
        mission_origin: geodetic origin of the shared mission ENU frame; None → the
            vehicle's own EKF origin (single-vehicle use).
        target_system: expected vehicle system id (None → first autopilot heard).
        source_system, source_component: our ids (defaults: 245, MAV_COMP_ID_ONBOARD_COMPUTER).
        heartbeat_type: MAV_TYPE of our heartbeat, GCS (default) or ONBOARD_CONTROLLER. PX4
            sends its STATUSTEXTs — every refusal reason, failsafe and warning — only on a
            link that hears a GCS heartbeat (`src/modules/mavlink/streams/STATUSTEXT.hpp`
            sends while `is_gcs_connected()`, set by `mavlink_receiver.cpp`'s heartbeat
            handler for MAV_TYPE_GCS), so the link heartbeats as a GCS. What that implies:
            PX4 counts this link as its ground-station connection. Its "No connection to
            the GCS" pre-flight check (NAV_DLL_ACT ≠ 0) passes while we poll, and when our
            1 Hz heartbeat stops (the process dies or stops polling) PX4 declares the GCS
            lost after COM_DL_LOSS_T (10 s) and runs its data-link-loss failsafe,
            NAV_DLL_ACT (0 disabled, 1 hold, 2 return, 3 land, 5 terminate, 6 disarm) — in
            addition to, and 9 s after, the offboard-loss failsafe that setpoints stopping
            trigger (COM_OF_LOSS_T 1 s, COM_OBL_RC_ACT).
        signing_key: 32-byte MAVLink 2 signing key: outgoing frames are signed, and every
            incoming frame must be validly signed (no message is exempt: an unsigned
            HEARTBEAT is counted and changes nothing).
        signing_link_id: our signing link id (0..255).
        telemetry_hz: requested LOCAL_POSITION_NED and ATTITUDE_QUATERNION rate (≥ 50).
        heartbeat_timeout_s: silence after which the vehicle is `lost` (MAVSDK uses 3 s).
        ack_timeout_s, retries: command resend period and number of sends (MAVSDK: 0.5, 4).
        quiet_streams: message names whose streams are switched off at connect.
        params: parameters read at connect; ones not answered after `retries` requests are
            reported as a "warning" event and left out of `params` (callers use defaults).
        on_event: callback for every `LinkEvent` (called from the polling thread).
        rx_budget_s, rx_max_reads: receive work one `poll()` may do (real seconds, reads);
            what is left waits in the socket for the next poll.
    """

    def __init__(
        self,
        url: str,
        *,
        clock: Clock | None = None,
        mission_origin: GeodeticPoint | None = None,
        target_system: int | None = None,
        source_system: int = 245,
        source_component: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
        heartbeat_type: int = mavlink.MAV_TYPE_GCS,
        signing_key: bytes | None = None,
        signing_link_id: int = 0,
        telemetry_hz: float = 50.0,
        heartbeat_timeout_s: float = 3.0,
        ack_timeout_s: float = 0.5,
        retries: int = 4,
        params: Sequence[str] = DEFAULT_PARAMS,
        quiet_streams: Sequence[str] = DEFAULT_QUIET_STREAMS,
        on_event: Callable[[LinkEvent], None] | None = None,
        rx_budget_s: float = 0.002,
        rx_max_reads: int = 256,
    ) -> None:
        self.address = parse_address(url)
        self.url = url
        if target_system is not None and not 1 <= target_system <= 255:
            raise ValueError(f"target_system must be in 1..255, got {target_system}")
        if not 1 <= source_system <= 255 or not 0 <= source_component <= 255:
            raise ValueError("source_system must be in 1..255 and source_component in 0..255")
        if heartbeat_type not in (mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_TYPE_GCS):
            raise ValueError("heartbeat_type must be MAV_TYPE_ONBOARD_CONTROLLER or MAV_TYPE_GCS")
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError(f"signing_key must be 32 bytes, got {len(signing_key)}")
        if not 0 <= signing_link_id <= 255:
            raise ValueError(f"signing_link_id must be in 0..255, got {signing_link_id}")
        if not (math.isfinite(telemetry_hz) and telemetry_hz >= 50.0):
            raise ValueError(f"telemetry_hz must be >= 50, got {telemetry_hz}")
        for name, value in (("heartbeat_timeout_s", heartbeat_timeout_s),
                            ("ack_timeout_s", ack_timeout_s)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        if retries < 1:
            raise ValueError(f"retries must be >= 1, got {retries}")
        if not (math.isfinite(rx_budget_s) and rx_budget_s > 0.0):
            raise ValueError(f"rx_budget_s must be finite and > 0, got {rx_budget_s}")
        if rx_max_reads < 1:
            raise ValueError(f"rx_max_reads must be >= 1, got {rx_max_reads}")
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self.mission_origin = mission_origin
        self.target_system = target_system
        self.source_system = source_system
        self.source_component = source_component
        self.heartbeat_type = heartbeat_type
        self.telemetry_hz = float(telemetry_hz)
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.ack_timeout_s = float(ack_timeout_s)
        self.retries = int(retries)
        self.rx_budget_s = float(rx_budget_s)
        self.rx_max_reads = int(rx_max_reads)
        self.param_names = tuple(params)
        self.quiet_stream_ids = []
        for name in quiet_streams:
            msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}", None)
            if msg_id is None:
                raise ValueError(f"quiet_streams: unknown MAVLink message {name!r}")
            self.quiet_stream_ids.append(msg_id)
        self._signing_key = signing_key
        self._signing_link_id = signing_link_id
        # Unsigned hot streams decoded without pymavlink; with a key every frame is checked
        # (an unsigned one refused) by `decode_frame`.
        self._fast = _FAST_STREAMS if signing_key is None else None
        self._on_event = on_event

        self._port: UdpPort | StreamPort | None = None
        self._mav: Any = None  # pymavlink codec (untyped): sequence numbers, signing state
        self._stream_parser: Any = None  # the same, keyless: TCP/serial framing
        self._lock = threading.RLock()  # state, counters, pending commands
        self._tx_lock = threading.Lock()  # the codec's sequence numbers / signing state
        self._tm = _Telemetry()
        self._position_clock = SampleClock()
        self._identified = False
        self._params: dict[str, float] = {}
        self._param_types: dict[str, int] = {}  # MAV_PARAM_TYPE as the vehicle reported it
        self._param_waiting: set[str] = set()
        self._next_param_request = math.inf
        self._param_tries = 0
        self._pending: dict[int, collections.deque[_Pending]] = {}  # per command id, FIFO
        self._events: collections.deque[LinkEvent] = collections.deque(maxlen=256)
        self._statustext: collections.deque[StatusText] = collections.deque(maxlen=64)
        self._assembler = StatustextAssembler()
        self._heard: dict[tuple[int, int], tuple[int, int]] = {}  # (sysid, compid) → type, ap
        self._next_heartbeat = -math.inf
        self._t_open = 0.0
        self._peer: tuple[str, int] | None = None  # the UDP peer locked onto, kept by close()
        self._backlog_since: float | None = None  # clock time polls began to leave data
        self._counts = dict.fromkeys(
            ("rx_messages", "rx_bad", "rx_unsigned", "rx_foreign", "rx_foreign_source",
             "rx_skipped", "rx_budget_spent", "rx_overflow", "tx_setpoints", "tx_commands",
             "tx_heartbeats", "tx_unsent"), 0)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._version = 0  # bumped by every message from the vehicle and by its loss
        self._snapshot: tuple[int, LinkState] | None = None  # (version, state())
        self._pos_cache: tuple = (None,)  # (key, p_ned, v_ned, p_enu, v_enu)
        self._att_cache: tuple = (None,)  # (key, q_ned_frd, omega_frd, R_enu_flu, omega_flu)

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> None:
        """Open the port (binds/connects the socket, `offboard.ports`). Idempotent. Opened
        again after `close()`, a UDP link stays locked onto the vehicle it identified."""
        if self._port is not None:
            return
        try:
            port = open_port(self.address)
        except (OSError, ValueError) as exc:
            raise LinkError(f"{self.url}: cannot open: {exc}") from exc
        mav = mavlink.MAVLink(_PortWriter(port), srcSystem=self.source_system,
                              srcComponent=self.source_component)
        mav.robust_parsing = True
        if self._signing_key is not None:
            mav.signing.secret_key = self._signing_key
            mav.signing.sign_outgoing = True
            mav.signing.link_id = self._signing_link_id
            mav.signing.timestamp = signing_timestamp_from_unix(time.time())
        self._mav = mav
        if not port.datagrams:
            self._stream_parser = mavlink.MAVLink(None)
            self._stream_parser.robust_parsing = True
        elif self._identified and self._peer is not None and port.peer is None:
            try:  # reopened: the vehicle identified before is the only one heard
                port.lock(self._peer)
            except OSError as exc:
                port.close()
                raise LinkError(f"{self.url}: cannot open: {exc}") from exc
        self._port = port
        self._t_open = self.clock.now()
        self._next_heartbeat = self._t_open

    @property
    def local_address(self) -> tuple[str, int] | None:
        """(host, port) our UDP/TCP socket is bound to, once open (useful with port 0)."""
        return None if self._port is None else self._port.local_address

    @property
    def peer_address(self) -> tuple[str, int] | None:
        """The vehicle's address the link is locked onto (None before it was heard)."""
        return None if self._port is None else self._port.peer

    def connect(self, timeout: float = 10.0, *, background: bool = True) -> VehicleLink:
        """Open, wait for the autopilot heartbeat, request streams, read parameters and the
        vehicle origin. `timeout` (clock seconds) bounds each stage; raises ConnectTimeout
        naming the URL. With `background`, a daemon thread keeps polling afterwards."""
        self.open()
        deadline = self.clock.now() + timeout
        self._wait(lambda: self._identified, deadline, lambda: self._no_autopilot(timeout))
        self._event("connected", f"sysid {self._tm.sysid} autopilot {self._tm.autopilot}")
        if self._tm.autopilot != mavlink.MAV_AUTOPILOT_PX4:
            self._event("warning", f"autopilot {self._tm.autopilot} is not PX4 (12): modes "
                                   "are sent as PX4 custom modes")
        interval_us = 1e6 / self.telemetry_hz
        requests = [
            self.send_command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                              (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, interval_us)),
            self.send_command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                              (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, interval_us)),
        ]
        requests += [self.send_command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, -1.0))
                     for msg_id in self.quiet_stream_ids]
        requests += self._state_stream_requests()
        # The origin is always asked for (takeoff needs it); connect waits for it only
        # when positions must be mapped into a mission frame.
        requests += [
            self.send_command(mavlink.MAV_CMD_REQUEST_MESSAGE,
                              (mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,)),
            self.send_command(mavlink.MAV_CMD_REQUEST_MESSAGE,
                              (mavlink.MAVLINK_MSG_ID_HOME_POSITION,)),
        ]
        self._request_params(self.param_names)
        deadline = self.clock.now() + timeout
        self._wait(lambda: all(r.done for r in requests) and not self._param_waiting
                   and (self.mission_origin is None or self._tm.origin is not None),
                   deadline, self._connect_missing)
        for r in requests:
            try:
                r.check()
            except LinkError as exc:
                self._event("warning", str(exc))
        if background:
            self.start()
        return self

    def _no_autopilot(self, timeout: float) -> str:
        """Why no vehicle was identified: nothing heard, or heartbeats from others."""
        text = f"no autopilot heartbeat within {timeout:g} s"
        with self._lock:
            heard = sorted(self._heard.items())
        if not heard:
            return text
        who = ", ".join(f"sysid {sysid}, compid {compid}" + (
            f" (type {hb_type}, a GCS/companion, not a vehicle)"
            if hb_type in _NON_VEHICLE_TYPES else "") for (sysid, compid), (hb_type, _) in heard)
        want = (f"the mission's vehicle {self.target_system}" if self.target_system is not None
                else f"an autopilot (component {AUTOPILOT_COMPID})")
        return f"{text}: heartbeats arrive from {who} on this link, not {want}"

    def _state_stream_requests(self) -> list[PendingCommand]:
        """Ask for the fastest sources of mode and landed state: CURRENT_MODE (PX4 sends it
        when vehicle_status changes, at most at the interval: `streams/CURRENT_MODE.hpp`)
        and EXTENDED_SYS_STATE at `STATE_STREAM_HZ`. PX4 refuses a faster HEARTBEAT
        (SET_MESSAGE_INTERVAL answers FAILED), so armed comes from the arm ACK too."""
        interval_us = 1e6 / STATE_STREAM_HZ
        return [self.send_command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, interval_us))
                for msg_id in (mavlink.MAVLINK_MSG_ID_CURRENT_MODE,
                               mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE)]

    def _connect_missing(self) -> str:
        missing = []
        if self.mission_origin is not None and self._tm.origin is None:
            missing.append("vehicle origin (GPS_GLOBAL_ORIGIN / HOME_POSITION)")
        if self._param_waiting:
            missing.append("parameters " + ", ".join(sorted(self._param_waiting)))
        return "no " + " and ".join(missing) if missing else "no answer to stream requests"

    def start(self) -> None:
        """Run `poll()` in a daemon thread until `close()`."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"link {self.url}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.poll(0.02)

    def close(self) -> None:
        """Stop the background thread and close the port. Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._port is not None:
            with self._lock:
                self._port_counts()
                if self._port.datagrams:
                    self._peer = self._port.peer
            self._port.close()
            self._port = None

    def __enter__(self) -> VehicleLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ polling
    def fileno(self) -> int:
        """The port's file descriptor (for `select` over many links)."""
        return self._require_open().fileno()

    def poll(self, timeout: float = 0.0) -> int:
        """Process what arrived, within the receive budget, then housekeeping (heartbeat
        out, command resends, loss detection). Waits up to `timeout` real seconds for the
        first datagram. Returns the number of messages processed."""
        port = self._require_open()
        if timeout > 0.0:
            try:
                select.select([port.fileno()], [], [], timeout)
            except (OSError, ValueError):  # closed under us by close()
                return 0
        with self._lock:
            if self._port is None:
                return 0
            n = self._receive(port)
            self._housekeeping()
        return n

    def _receive(self, port: UdpPort | StreamPort) -> int:
        """Read and handle datagrams (or stream chunks) oldest first until none is left,
        `rx_max_reads` were read or `rx_budget_s` of real time is spent (`rx_budget_spent`)
        — but at least `_RX_MIN_READS`, a cycle's telemetry on a loaded machine; the rest
        stays queued in the socket for the next poll."""
        n = 0
        drained = False
        t_end = time.perf_counter() + self.rx_budget_s
        for k in range(self.rx_max_reads):
            item = port.read()
            if item is None:
                drained = True
                break
            data, source = item
            if not port.datagrams:
                n += self._parse(data)
            elif port.peer is not None and source != port.peer:
                self._counts["rx_foreign_source"] += 1  # queued before the lock
            else:
                n += self._receive_datagram(data, source)
            if k >= _RX_MIN_READS and time.perf_counter() >= t_end:
                self._counts["rx_budget_spent"] += 1
                break
        else:
            self._counts["rx_budget_spent"] += 1
        if drained:
            self._backlog_since = None
        elif self._backlog_since is None:
            self._backlog_since = self.clock.now()
        return n

    def _port_counts(self) -> None:
        """Copy what the port counted (kernel drops, frames not sent) into the counters."""
        if self._port is not None:
            self._counts["rx_overflow"] = self._port.dropped()
            self._counts["tx_unsent"] = self._port.unsent + self._port.send_errors

    def _parse(self, data: bytes) -> int:
        """Bytes of a stream (TCP, serial): framed by a keyless parser, each frame then
        decoded (CRC, signature) like a datagram's."""
        n = 0
        for msg in self._stream_parser.parse_buffer(data) or ():
            if msg.get_type() == "BAD_DATA":
                self._counts["rx_bad"] += 1
            else:
                n += self._decode(msg.get_msgbuf(), None)
        return n

    def _receive_datagram(self, data: bytes, source: tuple[str, int] | None) -> int:
        """One UDP datagram, which carries whole frames. A MAVLink 2 frame of a message the
        link has no handler for is counted (`rx_skipped`) and dropped from its header alone
        (PX4 streams a dozen kinds; parsing them all would cost more than the control law);
        the others are decoded (CRC, signature, fields). Bytes that do not start a complete
        frame (garbage, a truncated frame) are one `rx_bad`: a datagram is never resynced
        byte by byte, which is what made junk expensive."""
        frames_, rest = split_frames(data)
        n = 0
        for frame in frames_:
            v2 = frame[0] == mavlink.PROTOCOL_MARKER_V2
            if v2 and frame[7] | frame[8] << 8 | frame[9] << 16 not in _HANDLED_IDS:
                self._counts["rx_skipped"] += 1
            elif v2 and frame[2] & ~mavlink.MAVLINK_IFLAG_SIGNED:
                self._counts["rx_bad"] += 1  # unknown incompat flag: refused
            elif v2 and not frame[2] and self._fast is not None and (
                    fast := self._fast.get(frame[7] | frame[8] << 8 | frame[9] << 16)):
                try:
                    fields = fast[0].unpack(frame)
                except PacketError:
                    self._counts["rx_bad"] += 1
                    continue
                self._handle(fast[1](*fields, frame[5], frame[6]), source)
                n += 1
            else:
                n += self._decode(frame, source)
        if rest or not data:
            self._counts["rx_bad"] += 1
        return n

    def _decode(self, frame: bytes, source: tuple[str, int] | None) -> int:
        try:
            msg = decode_frame(self._mav, frame)
        except PacketError as exc:
            self._counts["rx_unsigned" if exc.kind == "unsigned" else "rx_bad"] += 1
            return 0
        self._handle(msg, source)
        return 1

    def _require_open(self) -> UdpPort | StreamPort:
        if self._port is None:
            raise LinkError(f"{self.url}: link is not open (call connect())")
        return self._port

    def _wait(self, predicate: Callable[[], bool], deadline: float, why) -> None:
        while True:
            with self._lock:
                if predicate():
                    return
            if self.clock.now() >= deadline:
                text = why() if callable(why) else why
                raise ConnectTimeout(f"{self.url}: {text}")
            if self._thread is not None:
                time.sleep(0.002)
            else:
                self.poll(0.01)

    # ------------------------------------------------------------------ receive side
    def _handle(self, msg, source: tuple[str, int] | None) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self._counts["rx_bad"] += 1
            return
        self._counts["rx_messages"] += 1
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if mtype == "HEARTBEAT" and not self._identified:
            if len(self._heard) < 16:  # who else talks here, for the connect error
                self._heard[src] = (msg.type, msg.autopilot)
            self._identify(msg, src, source)
        tm = self._tm
        if not self._identified or src != (tm.sysid, tm.compid):
            self._counts["rx_foreign"] += 1
            return
        self._version += 1
        now = self.clock.now()
        handler = _HANDLERS.get(mtype)
        if handler is not None:
            try:
                handler(self, msg, now)
            except (ValueError, TypeError, OverflowError, UnicodeError):
                self._counts["rx_bad"] += 1  # a malformed field: count, drop, keep serving

    def _identify(self, msg, src: tuple[int, int], source: tuple[str, int] | None) -> None:
        """The first valid autopilot HEARTBEAT (decoded, so validly signed when a key is
        set) names the vehicle, and its address is the only one heard from then on."""
        if src[1] != AUTOPILOT_COMPID or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
            return
        if msg.type in _NON_VEHICLE_TYPES:
            return
        if self.target_system is not None and src[0] != self.target_system:
            return
        port = self._port
        if source is not None and port is not None and port.peer is None:
            try:
                port.lock(source)
            except OSError:
                return
        self._tm.sysid, self._tm.compid = src
        self._tm.autopilot = msg.autopilot
        self._identified = True

    def _on_heartbeat(self, msg, now: float) -> None:
        tm = self._tm
        was_armed = bool(tm.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        old_mode = self._mode()
        first = math.isnan(tm.t_heartbeat)
        tm.base_mode, tm.custom_mode = msg.base_mode, msg.custom_mode
        if tm.armed_ack is not None:
            ack_armed, until = tm.armed_ack
            if now >= until:
                tm.armed_ack = None
            elif bool(tm.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED) != ack_armed:
                tm.base_mode ^= mavlink.MAV_MODE_FLAG_SAFETY_ARMED  # stale: sent before the ACK
        tm.system_status = msg.system_status
        tm.t_heartbeat = now
        if tm.lost:
            tm.lost = False
            self._event("regained", f"heartbeat after {self.heartbeat_timeout_s:g} s silence")
        armed = bool(tm.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        if armed != was_armed or first:
            self._event("armed" if armed else "disarmed", "")
        mode = self._mode()
        if mode != old_mode or first:
            self._event("mode", mode.name)

    def _on_current_mode(self, msg, now: float) -> None:
        """CURRENT_MODE.custom_mode is HEARTBEAT's word for the mode PX4 is in, sent when it
        changes: the mode without waiting for the 1 Hz heartbeat."""
        tm = self._tm
        if math.isnan(tm.t_heartbeat) or msg.custom_mode == tm.custom_mode:
            return
        old_mode = self._mode()
        tm.custom_mode = msg.custom_mode
        tm.base_mode |= mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        mode = self._mode()
        if mode != old_mode:
            self._event("mode", f"{mode.name} (CURRENT_MODE)")

    def _set_armed_from_ack(self, armed: bool, now: float) -> None:
        """An accepted ARM/DISARM: PX4 changed state before answering (`Commander.cpp`)."""
        tm = self._tm
        tm.armed_ack = (armed, now + ACK_STATE_GRACE_S)
        if bool(tm.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED) != armed:
            tm.base_mode ^= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            self._event("armed" if armed else "disarmed", "COMMAND_ACK")

    def _on_sys_status(self, msg, now: float) -> None:
        tm = self._tm
        volts = math.nan if msg.voltage_battery == 0xFFFF else msg.voltage_battery / 1000.0
        tm.sys_status = (msg.onboard_control_sensors_present,
                         msg.onboard_control_sensors_enabled,
                         msg.onboard_control_sensors_health, msg.battery_remaining, volts)
        tm.t_sys_status = now
        bad = (msg.onboard_control_sensors_present & msg.onboard_control_sensors_enabled
               & ~msg.onboard_control_sensors_health & ~PREARM_CHECK_BIT)
        if bad != tm.unhealthy_sensors:
            self._event("health", f"unhealthy: {sensor_names(bad)}" if bad
                        else f"healthy again: {sensor_names(tm.unhealthy_sensors)}")
            tm.unhealthy_sensors = bad

    def _on_gps_raw_int(self, msg, now: float) -> None:
        self._tm.gps = (msg.fix_type, msg.satellites_visible)
        self._tm.t_gps = now

    def _on_estimator_status(self, msg, now: float) -> None:
        self._tm.estimator_flags = msg.flags
        self._tm.t_estimator = now

    def _mode(self) -> Px4Mode:
        tm = self._tm
        if not tm.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return Px4Mode.UNKNOWN
        return Px4Mode.from_custom_mode(tm.custom_mode)

    def _on_local_position(self, msg, now: float) -> None:
        tm = self._tm
        tm.p_ned = (float(msg.x), float(msg.y), float(msg.z))
        tm.v_ned = (float(msg.vx), float(msg.vy), float(msg.vz))
        tm.time_boot_ms = msg.time_boot_ms
        tm.t_position = now
        tm.t_position_sampled = self._position_clock.sample_time(msg.time_boot_ms * 1e-3, now)
        tm.pos_seq += 1

    def _on_attitude_quaternion(self, msg, now: float) -> None:
        w, x, y, z = msg.q1, msg.q2, msg.q3, msg.q4
        norm = math.sqrt(w * w + x * x + y * y + z * z)
        omega = (float(msg.rollspeed), float(msg.pitchspeed), float(msg.yawspeed))
        if not (math.isfinite(norm) and norm > 0.5 and all(map(math.isfinite, omega))):
            self._counts["rx_bad"] += 1
            return
        tm = self._tm
        tm.q_ned_frd = (w / norm, x / norm, y / norm, z / norm)
        tm.omega_frd = omega
        tm.t_attitude = now
        tm.att_seq += 1

    def _on_highres_imu(self, msg, now: float) -> None:
        if msg.fields_updated & 0x7 != 0x7:  # HIGHRES_IMU_UPDATED_XACC | _YACC | _ZACC
            return
        f_frd = (float(msg.xacc), float(msg.yacc), float(msg.zacc))
        if not all(map(math.isfinite, f_frd)):
            self._counts["rx_bad"] += 1
            return
        tm = self._tm
        tm.f_flu = _frozen(np.array(frames.frd_to_flu_xyz(*f_frd)))
        tm.imu_time_usec = msg.time_usec
        tm.t_imu = now

    def _on_extended_sys_state(self, msg, now: float) -> None:
        try:
            landed = LandedState(msg.landed_state)
        except ValueError:
            landed = LandedState.UNDEFINED
        if landed != self._tm.landed_state:
            self._tm.landed_state = landed
            self._event("landed_state", landed.name)

    def _on_gps_global_origin(self, msg, now: float) -> None:
        self._set_origin(lambda: GeodeticPoint.from_mavlink(msg.latitude, msg.longitude,
                                                            msg.altitude), from_home=False)

    def _on_home_position(self, msg, now: float) -> None:
        """Origin = home minus home's local NED position (used if no GPS_GLOBAL_ORIGIN)."""
        self._tm.home_known = True
        if self._tm.origin is not None and not self._tm.origin_from_home:
            return
        def origin() -> GeodeticPoint:
            home = GeodeticPoint.from_mavlink(msg.latitude, msg.longitude, msg.altitude)
            home_enu = frames.ned_to_enu([msg.x, msg.y, msg.z])
            return frames.enu_to_geodetic(-home_enu, home)

        self._set_origin(origin, from_home=True)

    def _set_origin(self, make: Callable[[], GeodeticPoint], *, from_home: bool) -> None:
        try:
            origin = make()
        except ValueError:  # out-of-range or non-finite fields: a malformed packet
            self._counts["rx_bad"] += 1
            return
        if origin != self._tm.origin:
            self._tm.origin = origin
            self._tm.origin_from_home = from_home
            src = "HOME_POSITION" if from_home else "GPS_GLOBAL_ORIGIN"
            self._event("origin", f"{src} {origin.lat_deg:.7f} {origin.lon_deg:.7f} "
                                  f"{origin.alt_m:.2f}")

    def _on_command_ack(self, msg, now: float) -> None:
        sysid, compid = getattr(msg, "target_system", 0), getattr(msg, "target_component", 0)
        if (sysid and sysid != self.source_system) or (compid and compid != self.source_component):
            return  # PX4 ACKs the requester: this one answers another client's command
        queue = self._pending.get(msg.command)
        if not queue:
            return
        p = queue[0]
        if msg.result == mavlink.MAV_RESULT_IN_PROGRESS:
            p.t_sent = now  # progress: keep waiting without resending
            return
        p.result = msg.result
        p.done = True
        if (p.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM
                and msg.result == mavlink.MAV_RESULT_ACCEPTED):
            self._set_armed_from_ack(p.params[0] > 0.5, now)
        self._next_in_queue(queue, now)

    def _next_in_queue(self, queue: collections.deque[_Pending], now: float) -> None:
        """Drop the finished head; transmit the next command with the same id, if any."""
        queue.popleft()
        if queue:
            self._transmit_command(queue[0], now)

    def _on_param_value(self, msg, now: float) -> None:
        name = msg.param_id
        if isinstance(name, bytes):
            name = name.decode("ascii", "replace")
        name = name.rstrip("\x00")
        value = decode_param_value(msg.param_value, msg.param_type)
        if math.isfinite(value):
            self._params[name] = value
            self._param_types[name] = msg.param_type
            self._param_waiting.discard(name)

    def _on_statustext(self, msg, now: float) -> None:
        for st in self._assembler.feed(now, int(msg.severity), msg.text,
                                       getattr(msg, "id", 0), getattr(msg, "chunk_seq", 0)):
            self._add_statustext(st)

    def _add_statustext(self, st: StatusText) -> None:
        self._statustext.append(st)
        self._event("statustext", str(st))

    # ------------------------------------------------------------------ housekeeping
    def _housekeeping(self) -> None:
        now = self.clock.now()
        for st in self._assembler.flush(now):
            self._add_statustext(st)
        if now >= self._next_heartbeat:
            self._send_heartbeat()
            self._next_heartbeat = max(self._next_heartbeat + 1.0, now + 0.5)
        tm = self._tm
        # Not while unread datagrams may hold the heartbeat (a backlog after a pause or under
        # a flood), unless the socket has not been emptied for a whole timeout; silence is
        # counted from the port's (re)opening at the earliest: a closed port hears nothing
        # (the ground station closes its links while agent workers fly the vehicles).
        since = self._backlog_since
        if (self._identified and not tm.lost
                and (since is None or now - since > self.heartbeat_timeout_s)
                and now - max(tm.t_heartbeat, self._t_open) > self.heartbeat_timeout_s):
            tm.lost = True
            self._version += 1
            self._event("lost", f"no heartbeat for {now - tm.t_heartbeat:.2f} s")
        for queue in self._pending.values():
            if not queue or now - queue[0].t_sent < self.ack_timeout_s:
                continue
            p = queue[0]
            if p.attempts >= self.retries:
                p.done = True
                p.failed = (f"{self.url}: no COMMAND_ACK for {p.name} after {p.attempts} "
                            f"tries ({self.ack_timeout_s:g} s apart)")
                self._next_in_queue(queue, now)
            else:
                self._transmit_command(p, now)
        if self._param_waiting and now >= self._next_param_request:
            self._param_tries += 1
            if self._param_tries >= self.retries:  # e.g. THR_MDL_FAC on a vehicle without it
                self._event("warning", "parameters not answered: "
                            + ", ".join(sorted(self._param_waiting)))
                self._param_waiting.clear()
            else:
                for name in self._param_waiting:
                    self._send_param_request(name)
                self._next_param_request = now + self.ack_timeout_s

    def _event(self, kind: str, detail: str) -> None:
        event = LinkEvent(self.clock.now(), kind, detail)
        self._events.append(event)
        if self._on_event is not None:
            self._on_event(event)

    def _send_heartbeat(self) -> None:
        with self._tx_lock:
            self._mav.heartbeat_send(
                self.heartbeat_type, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                mavlink.MAV_STATE_ACTIVE)
        self._counts["tx_heartbeats"] += 1

    # ------------------------------------------------------------------ parameters
    def _request_params(self, names: Sequence[str]) -> None:
        with self._lock:
            for name in names:
                if len(name) > 16:
                    raise ValueError(f"parameter name {name!r} is longer than 16 characters")
                self._param_waiting.add(name)
                self._send_param_request(name)
            self._next_param_request = self.clock.now() + self.ack_timeout_s
            self._param_tries = 0

    def _send_param_request(self, name: str) -> None:
        with self._tx_lock:
            self._mav.param_request_read_send(
                self._tm.sysid, AUTOPILOT_COMPID, name.encode("ascii"), -1)

    @property
    def params(self) -> Mapping[str, float]:
        """Parameters read so far (name → value; integers as float)."""
        with self._lock:
            return dict(self._params)

    def read_param(self, name: str, timeout: float = 3.0) -> float:
        """Read one parameter by name (PARAM_REQUEST_READ, index −1), blocking."""
        with self._lock:
            self._params.pop(name, None)
        self._request_params([name])
        self._wait(lambda: name in self._params or name not in self._param_waiting,
                   self.clock.now() + timeout, f"no PARAM_VALUE for {name} within {timeout:g} s")
        with self._lock:
            if name not in self._params:
                raise LinkError(f"{self.url}: no PARAM_VALUE for {name} after "
                                f"{self.retries} requests")
            return self._params[name]

    def set_param(self, name: str, value: float, timeout: float = 3.0) -> float:
        """PARAM_SET a parameter already read (its type is the one the vehicle reported;
        integers bit-cast into the float field as PX4 expects) and wait for the vehicle's
        PARAM_VALUE to show it, resending every `ack_timeout_s`. Returns the stored value;
        LinkError naming the URL if it never shows."""
        with self._lock:
            if name not in self._param_types:
                raise LinkError(f"{self.url}: {name}: read it before setting it")
            ptype = self._param_types[name]
        fmt = _INT_PARAM_TYPES.get(ptype)
        wire = struct.unpack("<f", struct.pack(fmt, int(value)) if fmt is not None
                             else struct.pack("<f", value))[0]
        want = float(int(value)) if fmt is not None else wire  # as the vehicle stores it
        deadline = self.clock.now() + timeout
        while True:
            with self._lock:
                self._params.pop(name, None)
            with self._tx_lock:
                self._mav.param_set_send(self._tm.sysid, AUTOPILOT_COMPID,
                                              name.encode("ascii"), wire, ptype)
            try:
                self._wait(lambda: name in self._params,
                           min(deadline, self.clock.now() + self.ack_timeout_s), "")
            except ConnectTimeout:
                pass
            with self._lock:
                got = self._params.get(name)
            if got is not None and got == want:
                return got
            if self.clock.now() >= deadline:
                raise LinkError(f"{self.url}: {name} = {value:g} not confirmed within "
                                f"{timeout:g} s (vehicle says {got})")

    # ------------------------------------------------------------------ state
    def state(self) -> LinkState:
        """Snapshot of the latest state, with mission-frame (ENU/FLU) values.

        Snapshots are immutable and shared: a new one is made only after a message from
        the vehicle (or its loss); the frame conversions run once per received sample."""
        with self._lock:
            if self._snapshot is not None and self._snapshot[0] == self._version:
                return self._snapshot[1]
            tm = self._tm
            # Handlers replace these arrays on every message, never mutate them.
            origin = tm.origin
            origin_known = self.mission_origin is None or origin is not None
            pos, att = self._pos_cache, self._att_cache
            if pos[0] != (tm.pos_seq, origin):
                pos = self._pos_cache = ((tm.pos_seq, origin), _frozen(np.array(tm.p_ned)),
                                         _frozen(np.array(tm.v_ned)),
                                         *self._to_mission(tm.p_ned, tm.v_ned, origin,
                                                           origin_known))
            if att[0] != tm.att_seq:
                att = self._att_cache = (
                    tm.att_seq, _frozen(np.array(tm.q_ned_frd)), _frozen(np.array(tm.omega_frd)),
                    _frozen(np.array(frames.R_enu_flu_rows_from_q_ned_frd(*tm.q_ned_frd))),
                    _frozen(np.array(frames.frd_to_flu_xyz(*tm.omega_frd))))
            state = _snapshot(
                sysid=tm.sysid, compid=tm.compid, autopilot=tm.autopilot,
                armed=bool(tm.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
                mode=self._mode(), custom_mode=tm.custom_mode,
                system_status=tm.system_status, landed_state=tm.landed_state, lost=tm.lost,
                origin_known=origin_known, t_heartbeat=tm.t_heartbeat,
                t_position=tm.t_position, t_attitude=tm.t_attitude,
                time_boot_ms=tm.time_boot_ms, p_ned=pos[1], v_ned=pos[2],
                q_ned_frd=att[1], omega_frd=att[2],
                p_enu=pos[3], v_enu=pos[4], R_enu_flu=att[3], omega_flu=att[4],
                f_flu=tm.f_flu, imu_time_usec=tm.imu_time_usec, t_imu=tm.t_imu,
                t_position_sampled=tm.t_position_sampled,
                unhealthy_sensors=tm.unhealthy_sensors,
            )
            self._snapshot = (self._version, state)
            return state

    def _to_mission(self, p_ned: tuple[float, float, float], v_ned: tuple[float, float, float],
                    origin: GeodeticPoint | None, origin_known: bool
                    ) -> tuple[np.ndarray, np.ndarray]:
        """Local NED of the vehicle's EKF origin → mission ENU (position, velocity)."""
        if not (origin_known and all(map(math.isfinite, (*p_ned, *v_ned)))):
            nan = _frozen(np.full(3, np.nan))
            return nan, nan
        if self.mission_origin is None:
            p_enu = frames.ned_to_enu_xyz(*p_ned)
        else:
            assert origin is not None  # origin_known
            p_enu = frames.local_ned_to_mission_enu_xyz(*p_ned, origin, self.mission_origin)
        return _frozen(np.array(p_enu)), _frozen(np.array(frames.ned_to_enu_xyz(*v_ned)))

    @property
    def vehicle_origin(self) -> GeodeticPoint | None:
        with self._lock:
            return self._tm.origin

    def events(self) -> list[LinkEvent]:
        """Remove and return the events recorded since the last call."""
        with self._lock:
            out = list(self._events)
            self._events.clear()
            return out

    def statustexts(self) -> list[StatusText]:
        """The last 64 (reassembled) STATUSTEXTs of the vehicle, oldest first."""
        with self._lock:
            return list(self._statustext)

    def health(self) -> VehicleHealth:
        """What the vehicle published about its health so far (`VehicleHealth`)."""
        with self._lock:
            tm = self._tm
            present, enabled, healthy, pct, volts = tm.sys_status or (None, None, None, None,
                                                                       math.nan)
            fix, sats = tm.gps or (None, None)
            return VehicleHealth(
                system_status=tm.system_status, sensors_present=present,
                sensors_enabled=enabled, sensors_health=healthy, battery_remaining_pct=pct,
                battery_voltage_v=volts, gps_fix_type=fix, gps_satellites=sats,
                estimator_flags=tm.estimator_flags, home_known=tm.home_known,
                t_sys_status=tm.t_sys_status, t_gps=tm.t_gps, t_estimator=tm.t_estimator)

    def heard_heartbeats(self) -> dict[tuple[int, int], tuple[int, int]]:
        """(sysid, compid) → (MAV_TYPE, MAV_AUTOPILOT) of every heartbeat heard before the
        vehicle was identified (at most 16 sources)."""
        with self._lock:
            return dict(self._heard)

    def set_mission_origin(self, origin: GeodeticPoint) -> None:
        """Map positions into the mission frame of `origin` from now on (e.g. an origin
        taken from a vehicle after connecting)."""
        with self._lock:
            self.mission_origin = origin
            self._pos_cache = (None, None, None)
            self._version += 1

    def stats(self) -> LinkStats:
        with self._lock:
            self._port_counts()
            return LinkStats(**self._counts)

    # ------------------------------------------------------------------ setpoints
    def send_rates_thrust(self, omega_flu: np.ndarray, thrust_norm: float) -> None:
        """SET_ATTITUDE_TARGET with body rates (rad/s, FLU relative to ENU, expressed in FLU,
        sent as FRD) and collective thrust in [0, 1]; type_mask 128 (attitude ignored),
        addressed to the vehicle's sysid/compid. Raises ValueError on NaN/inf or range."""
        omega_flu = np.asarray(omega_flu, dtype=float)
        if omega_flu.shape != (3,) or not all(map(math.isfinite, w := omega_flu.tolist())):
            raise ValueError(f"omega_flu must be a finite (3,) vector, got {omega_flu!r}")
        thrust_norm = float(thrust_norm)
        if not (math.isfinite(thrust_norm) and 0.0 <= thrust_norm <= 1.0):
            raise ValueError(f"thrust_norm must be in [0, 1], got {thrust_norm}")
        self._require_open()
        if not self._identified:
            raise LinkError(f"{self.url}: no vehicle identified yet (call connect())")
        roll, pitch, yaw = frames.flu_to_frd_xyz(*w)
        time_boot_ms = int((self.clock.now() - self._t_open) * 1000.0) & 0xFFFFFFFF
        with self._tx_lock:
            self._mav.set_attitude_target_send(
                time_boot_ms, self._tm.sysid, self._tm.compid, RATES_THRUST_TYPE_MASK,
                _IDENTITY_Q, roll, pitch, yaw, thrust_norm)
        with self._lock:
            self._counts["tx_setpoints"] += 1

    # ------------------------------------------------------------------ commands
    def send_command(self, command: int, params: Sequence[float] = ()) -> PendingCommand:
        """Send COMMAND_LONG (params padded with 0 to 7) without blocking; `poll()` resends
        it every `ack_timeout_s` up to `retries` times. COMMAND_ACK names only the command
        id, so commands with the same id are queued and sent one after another."""
        params = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        if len(params) != 7:
            raise ValueError(f"command {_command_name(command)}: at most 7 params")
        self._require_open()
        if not self._identified:
            raise LinkError(f"{self.url}: no vehicle identified yet (call connect())")
        with self._lock:
            p = _Pending(command, _command_name(command), params)
            queue = self._pending.setdefault(command, collections.deque())
            queue.append(p)
            if len(queue) == 1:
                self._transmit_command(p, self.clock.now())
        return PendingCommand(self, p)

    def _transmit_command(self, p: _Pending, now: float) -> None:
        with self._tx_lock:
            self._mav.command_long_send(
                self._tm.sysid, AUTOPILOT_COMPID, p.command, min(p.attempts, 255), *p.params)
        p.attempts += 1
        p.t_sent = now
        self._counts["tx_commands"] += 1

    def command(self, command: int, params: Sequence[float] = ()) -> None:
        """Send a command and block until ACCEPTED; raises CommandRejected (naming the
        command and MAV_RESULT) or CommandTimeout."""
        pending = self.send_command(command, params)
        self._wait(lambda: pending.done, math.inf, "")
        pending.check()

    def request_message(self, name: str) -> PendingCommand:
        """Non-blocking MAV_CMD_REQUEST_MESSAGE for message `name` ("GPS_RAW_INT"): PX4
        sends it once, then ACKs (also for a stream switched off at connect)."""
        msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}", None)
        if msg_id is None:
            raise ValueError(f"request_message: unknown MAVLink message {name!r}")
        return self.send_command(mavlink.MAV_CMD_REQUEST_MESSAGE, (float(msg_id),))

    def set_mode_command(self, mode: Px4Mode) -> PendingCommand:
        """Non-blocking DO_SET_MODE(1, main, sub) (PX4 reads the mode only if param1 bit 0)."""
        if mode is Px4Mode.UNKNOWN:
            raise ValueError("mode must be a concrete Px4Mode, not UNKNOWN")
        main, sub = mode.value
        return self.send_command(
            mavlink.MAV_CMD_DO_SET_MODE,
            (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub))

    def set_mode(self, mode: Px4Mode, confirm_timeout: float = 3.0) -> None:
        """Switch mode, blocking until ACCEPTED and the heartbeat shows it."""
        pending = self.set_mode_command(mode)
        self._wait(lambda: pending.done, math.inf, "")
        pending.check()
        self._wait(lambda: self._mode() == mode, self.clock.now() + confirm_timeout,
                   f"{mode.name} accepted but not shown in HEARTBEAT within "
                   f"{confirm_timeout:g} s")

    def arm_command(self, arm: bool = True, *, force: bool = False) -> PendingCommand:
        """Non-blocking MAV_CMD_COMPONENT_ARM_DISARM (force → param2 = 21196)."""
        return self.send_command(
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
            (1.0 if arm else 0.0, FORCE_DISARM_MAGIC if force else 0.0))

    def arm(self) -> None:
        """Arm, blocking until ACCEPTED."""
        pending = self.arm_command(True)
        self._wait(lambda: pending.done, math.inf, "")
        pending.check()

    def disarm(self, *, force: bool = False) -> None:
        """Disarm (force: even in the air — the vehicle falls), blocking until ACCEPTED."""
        pending = self.arm_command(False, force=force)
        self._wait(lambda: pending.done, math.inf, "")
        pending.check()

    def takeoff(self, height_m: float) -> None:
        """MAV_CMD_NAV_TAKEOFF to `height_m` above the vehicle's origin (param7 is AMSL)."""
        if not (math.isfinite(height_m) and height_m > 0.0):
            raise ValueError(f"height_m must be finite and > 0, got {height_m}")
        with self._lock:
            origin = self._tm.origin
        if origin is None:
            raise LinkError(f"{self.url}: takeoff needs the vehicle origin (not received)")
        nan = math.nan  # PX4: NaN = keep current (yaw, lat, lon)
        self.command(mavlink.MAV_CMD_NAV_TAKEOFF,
                     (0.0, 0.0, 0.0, nan, nan, nan, origin.alt_m + height_m))

    def land(self) -> None:
        """Switch to AUTO.LAND (1, 4, 6)."""
        self.set_mode(Px4Mode.LAND)

    def cancel_commands(self, command: int, reason: str) -> int:
        """Stop waiting for (and resending) every queued `command`; their handles raise
        CommandTimeout(reason). A late ACK for one of them is then ignored. Returns how
        many were cancelled."""
        with self._lock:
            queue = self._pending.pop(command, None) or ()
            for p in queue:
                p.done = True
                p.failed = f"{self.url}: {p.name} cancelled: {reason}"
        return len(queue)

    def land_now(self) -> PendingCommand:
        """Emergency landing at the current position, superseding any mode change in flight.

        A HOLD or other DO_SET_MODE still awaiting its ACK is cancelled first — resent
        after the landing, it would undo it — and the landing goes out as MAV_CMD_NAV_LAND
        (PX4's Commander switches to AUTO.LAND "at current position"; yaw, lat, lon, alt
        sent as NaN), a command id of its own, so its ACK cannot be mistaken for the
        cancelled command's."""
        self.cancel_commands(mavlink.MAV_CMD_DO_SET_MODE, "superseded by an emergency landing")
        nan = math.nan
        return self.send_command(mavlink.MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, nan, nan, nan, nan))

    def hold(self) -> None:
        """Switch to AUTO.LOITER / hold (1, 4, 3)."""
        self.set_mode(Px4Mode.HOLD)


def split_frames(data: bytes) -> tuple[list[bytes], bytes]:
    """(complete MAVLink frames, rest) of a datagram, walked by their headers (v1 and v2,
    signed or not; no CRC check). One datagram may carry several frames (PX4 sends one per
    datagram; sitl_mock packs them by default); the rest, from the first bytes that do not
    start a complete frame (garbage, a truncated frame), is returned whole."""
    frames, i, size = [], 0, len(data)
    while i < size:
        marker = data[i]
        if marker == mavlink.PROTOCOL_MARKER_V2 and size - i >= _V2_MIN_FRAME_LEN:
            end = i + _V2_MIN_FRAME_LEN + data[i + 1]
            if data[i + 2] & mavlink.MAVLINK_IFLAG_SIGNED:
                end += mavlink.MAVLINK_SIGNATURE_BLOCK_LEN
        elif marker == mavlink.PROTOCOL_MARKER_V1 and size - i >= _V1_MIN_FRAME_LEN:
            end = i + _V1_MIN_FRAME_LEN + data[i + 1]
        else:
            break
        if end > size:
            break
        frames.append(data[i:end])
        i = end
    return frames, data[i:]


_HANDLERS = {
    "HEARTBEAT": VehicleLink._on_heartbeat,
    "LOCAL_POSITION_NED": VehicleLink._on_local_position,
    "ATTITUDE_QUATERNION": VehicleLink._on_attitude_quaternion,
    "HIGHRES_IMU": VehicleLink._on_highres_imu,
    "EXTENDED_SYS_STATE": VehicleLink._on_extended_sys_state,
    "GPS_GLOBAL_ORIGIN": VehicleLink._on_gps_global_origin,
    "HOME_POSITION": VehicleLink._on_home_position,
    "COMMAND_ACK": VehicleLink._on_command_ack,
    "PARAM_VALUE": VehicleLink._on_param_value,
    "STATUSTEXT": VehicleLink._on_statustext,
    "CURRENT_MODE": VehicleLink._on_current_mode,
    "SYS_STATUS": VehicleLink._on_sys_status,
    "GPS_RAW_INT": VehicleLink._on_gps_raw_int,
    "ESTIMATOR_STATUS": VehicleLink._on_estimator_status,
}
_HANDLED_IDS = frozenset(getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in _HANDLERS)


def _fields_type(cls: type) -> type:
    """A tuple of a message's fields by name (wire order, an array as name_0, name_1 …)
    answering what `VehicleLink._handle` asks a pymavlink message (its type and source)."""
    names = [name if n == 0 else f"{name}_{k}"
             for name, n in zip(cls.ordered_fieldnames, cls.array_lengths,  # type: ignore
                                strict=True)
             for k in range(max(n, 1))]
    base: Any = collections.namedtuple(cls.msgname.title().replace("_", ""),  # type: ignore
                                       [*names, "src_system", "src_component"])
    msgname = cls.msgname  # type: ignore[attr-defined]
    src = len(names)  # the source system's index, its component's next

    class Fields(base):
        __slots__ = ()

        def get_type(self) -> str:
            return msgname

        def get_srcSystem(self) -> int:  # noqa: N802 - pymavlink's name
            return self[src]

        def get_srcComponent(self) -> int:  # noqa: N802 - pymavlink's name
            return self[src + 1]

    return Fields


#: The streams an agent's link hears, decoded without pymavlink when unsigned
#: (`UnsignedFrames`): message id → (unpacker, fields type). At the loop rate the
#: telemetry; between, the state streams (CURRENT_MODE and EXTENDED_SYS_STATE at
#: `STATE_STREAM_HZ`, SYS_STATUS at 5 Hz: a fifth of the frames a vehicle sends at 50 Hz,
#: and pymavlink decodes one in about three times a fast frame's time) and the other
#: periodic ones. Their handlers read scalar fields only (arrays come flattened, strings
#: unstripped: STATUSTEXT, PARAM_VALUE and COMMAND_ACK stay with pymavlink).
_FAST_STREAMS = {cls.id: (UnsignedFrames(cls), _fields_type(cls)) for cls in (
    mavlink.MAVLink_attitude_quaternion_message, mavlink.MAVLink_local_position_ned_message,
    mavlink.MAVLink_highres_imu_message, mavlink.MAVLink_heartbeat_message,
    mavlink.MAVLink_current_mode_message, mavlink.MAVLink_extended_sys_state_message,
    mavlink.MAVLink_sys_status_message, mavlink.MAVLink_estimator_status_message,
    mavlink.MAVLink_gps_raw_int_message, mavlink.MAVLink_gps_global_origin_message,
    mavlink.MAVLink_home_position_message)}
_V2_MIN_FRAME_LEN = 12  # MAVLink 2 header (10) + CRC (2), empty payload
_V1_MIN_FRAME_LEN = 8  # MAVLink 1 header (6) + CRC (2), empty payload
