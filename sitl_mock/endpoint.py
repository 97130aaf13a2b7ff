"""MAVLink 2 over UDP for one mock vehicle, where and how PX4 SITL speaks it.

``PortPlan`` holds PX4's SITL port conventions (``ROMFS/px4fmu_common/init.d-posix/
px4-rc.mavlink``): instance i binds its offboard/API link to 14580 + i and sends to
14540 + i (14549 for i > 9), and its GCS link binds 18570 + i and sends to 14550; every
socket is on 127.0.0.1. Bases are configurable (``PortPlan.random_free`` for tests; a bind
base of 0 binds ephemeral ports).

``MavLink`` is one such UDP link (pymavlink ``MAVLink`` codec, optional MAVLink 2 signing).
Like PX4 it sends to one partner only: the send port until the first frame arrives, then the
address that frame came from, for good (``MavlinkReceiver::run``, ``src/modules/mavlink/
mavlink_receiver.cpp``: ``set_client_source_initialized``); frames from anyone else are
still obeyed — PX4 does the same unless signing is on — but answered to the partner. PX4
takes the first datagram of any content as its partner; the mock needs a decodable (with a
key: validly signed) frame, so stray junk does not capture it.

Messages queued during a tick are packed into as few datagrams (≤ ``datagram_bytes``,
default 1400) as possible and sent when the fleet flushes at the end of the tick. That is a
deliberate difference from PX4, which sends one datagram per message: its
``Mavlink::send_start``/``send_bytes``/``send_finish`` (``src/modules/mavlink/
mavlink_main.cpp``) wrap every single message, and ``_buf`` holds exactly one frame.
``datagram_bytes=0`` does that too (about 10 % more CPU at 8 vehicles). MAVLink is a byte
stream, so pymavlink and MAVSDK parse concatenated frames exactly as separate ones; only a
receiver that assumes one message per datagram would notice. Each received datagram is
parsed on its own; undecodable, truncated or wrongly signed bytes are counted in
``LinkCounters`` and dropped.

``VehicleEndpoint`` binds a ``Commander`` to its links: it dispatches received messages
(commands → COMMAND_ACK, offboard setpoints, parameters, PING, TIMESYNC, mission
protocol stubs) and builds its messages. ``StreamSchedule`` holds when each stream is due on
every link of the fleet (PX4's default rates, changeable per link with
SET_MESSAGE_INTERVAL) and queues what is due each tick; ``time_boot_ms`` is simulation time.
High-rate streams (``VECTOR_STREAMS``) are computed and packed for the whole fleet at once
from a ``TelemetryFrame``; the rest come from per-vehicle builders. Both paths are
byte-identical to pymavlink's own packing (tested).
"""

from __future__ import annotations

import errno
import hashlib
import inspect
import math
import operator
import random
import socket
import struct
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

# `all` (common + the dialects): pymavlink 2.4's `common` module predates messages PX4
# sends, such as CURRENT_MODE (436).
from pymavlink.dialects.v20 import all as mavlink
from scipy.spatial.transform import Rotation

from sitl_mock.autopilot import Commander, param_from_wire, param_to_wire
from sitl_mock.dynamics import FleetObservation
from sitl_mock.geo import GeoOrigin
from sitl_mock.wire import PacketError, UnsignedFrames

HOST = "127.0.0.1"
PACKED_DATAGRAM_BYTES = 1400
"""Default datagram budget: frames queued in one tick share datagrams up to this size."""
_SIGNING_EPOCH_UNIX_S = 1420070400.0   # 2015-01-01, MAVLink 2 signing timestamps
_SIGNED_EXEMPT = {mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE,
                  mavlink.MAVLINK_MSG_ID_COLLISION}
"""Accepted unsigned on a signed link: PX4's ``unsigned_messages`` (``src/modules/mavlink/
mavlink_sign_control.cpp``). HEARTBEAT is not among them."""

MAV_PROTOCOL_CAPABILITY_PX4_SITL = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | mavlink.MAV_PROTOCOL_CAPABILITY_FTP
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
    | mavlink.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
"""AUTOPILOT_VERSION.capabilities of PX4 SITL, 59647 as observed (PX4
``src/modules/mavlink/mavlink_main.cpp`` ``Mavlink::send_autopilot_capabilities``)."""
FLIGHT_SW_VERSION = (1 << 24) | (16 << 16) | (0 << 8) | 255
"""PX4 v1.16.0 release build: maj << 24 | min << 16 | patch << 8 | type."""

STATUSTEXT_CHUNK_BYTES = 50
"""STATUSTEXT.text: longer texts go out in chunks sharing an ``id``, ``chunk_seq`` 0, 1, …"""
STATUSTEXT_MAX_BYTES = 126
"""PX4's log text (``msg/MavlinkLog.msg`` text[127], NUL-terminated): longer ones are cut."""

# MAVLink FTP (FILE_TRANSFER_PROTOCOL payload, PX4 ``src/modules/mavlink/mavlink_ftp.h``)
FTP_RSP_ACK, FTP_RSP_NAK = 128, 129
FTP_CMD_RESET_SESSIONS = 2
FTP_SESSION_CMDS = frozenset({1, 5, 7, 15})  # terminate, read, write, burst read
FTP_ERR_INVALID_SESSION, FTP_ERR_FILE_NOT_FOUND = 4, 10
GCS_HEARTBEAT_TIMEOUT_S = 3.0
"""A link counts as having a GCS for this long after a MAV_TYPE_GCS heartbeat on it; PX4
sends STATUSTEXT only then (``src/modules/mavlink/streams/STATUSTEXT.hpp``)."""
ESTIMATOR_FLAGS_OK = 0x3FF
"""ESTIMATOR_STATUS.flags of a converged EKF2 on PX4 SITL (attitude, velocities, relative and
absolute positions, predicted positions)."""
# SYS_STATUS sensor masks of PX4 SITL (SIH): after boot, and while booting (no GPS, checks
# not yet passed: no MAV_SYS_STATUS_PREARM_CHECK health bit).
_SENSORS = (0x0300402F, 0x0301402F, 0x1320C83F)
_SENSORS_BOOTING = (0x0300400F, 0x0301400F, 0x0320883F)


#: The lowest port `free_udp_ports` and `PortPlan.random_free` hand out.
SPARE_PORTS_LO = 20000


def spare_ports_hi() -> int:
    """One past the highest port `free_udp_ports` hands out: the kernel's first ephemeral
    port (Linux ``ip_local_port_range``; 32768 where unreadable). A port of that range that
    is free now can be taken at any moment by any process's bind(0) or unconnected send: on
    a busy machine that happened between a test's choice and the mock's bind ("Address
    already in use")."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            first = int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        first = 32768
    return first if first > SPARE_PORTS_LO + 1000 else 32768


@dataclass(frozen=True)
class PortPlan:
    """UDP ports of a fleet; instance ``i`` uses ``*_base + i``. Defaults are PX4 SITL's.

    ``api_send_max_offset`` reproduces PX4's clamp (instances above 9 all send to 14549);
    ``None`` gives every instance its own port. ``gcs_link=False`` drops the GCS link.
    """

    api_bind_base: int = 14580
    api_send_base: int = 14540
    gcs_bind_base: int = 18570
    gcs_send_port: int = 14550
    api_send_max_offset: int | None = 9
    gcs_link: bool = True

    def __post_init__(self) -> None:
        for name in ("api_bind_base", "api_send_base", "gcs_bind_base", "gcs_send_port"):
            value = getattr(self, name)
            if not isinstance(value, int) or not 0 <= value <= 65535:
                raise ValueError(f"PortPlan.{name} must be a port number, got {value!r}")

    @classmethod
    def random_free(cls, n: int, *, gcs_link: bool = False, rng: random.Random | None = None,
                    lo: int = SPARE_PORTS_LO, hi: int | None = None) -> PortPlan:
        """A plan for ``n`` instances whose ports are all free on 127.0.0.1 right now, with
        random bases in [lo, hi) (for tests that run beside other fleets; hi defaults to
        `spare_ports_hi`, below the ports the kernel hands out by itself)."""
        rng = rng if rng is not None else random.Random()
        hi = spare_ports_hi() if hi is None else hi
        for _ in range(200):
            bases = [rng.randrange(lo, hi - n) for _ in range(3)]
            plan = cls(api_bind_base=bases[0], api_send_base=bases[1], gcs_bind_base=bases[2],
                       gcs_send_port=rng.randrange(lo, hi), api_send_max_offset=None,
                       gcs_link=gcs_link)
            ports = [p for i in range(n) for p in (plan.api_bind(i), plan.api_send(i),
                                                  plan.gcs_bind(i))]
            if len(set(ports) | {plan.gcs_send_port}) == len(ports) + 1 and ports_free(ports):
                return plan
        raise OSError("no free block of UDP ports found on 127.0.0.1")

    def api_bind(self, i: int) -> int:
        """Bind port of instance ``i``'s API link (0 = ephemeral when the base is 0)."""
        return self.api_bind_base + i if self.api_bind_base else 0

    def api_send(self, i: int) -> int:
        offset = i if self.api_send_max_offset is None else min(i, self.api_send_max_offset)
        return self.api_send_base + offset

    def gcs_bind(self, i: int) -> int:
        return self.gcs_bind_base + i if self.gcs_bind_base else 0

    def client_url(self, i: int) -> str:
        """What a client (MAVSDK/pymavlink) of instance ``i`` connects with."""
        return f"udpin://{HOST}:{self.api_send(i)}"


def free_udp_ports(n: int, rng: random.Random | None = None) -> list[int]:
    """``n`` distinct UDP ports free on 127.0.0.1 right now, at random in
    [SPARE_PORTS_LO, `spare_ports_hi`): outside the kernel's ephemeral range."""
    rng = rng if rng is not None else random.Random()
    for _ in range(200):
        ports = rng.sample(range(SPARE_PORTS_LO, spare_ports_hi()), n)
        if ports_free(ports):
            return ports
    raise OSError(f"no {n} free UDP ports found on 127.0.0.1")


def ports_free(ports: list[int]) -> bool:
    """True when every UDP port in ``ports`` can be bound on 127.0.0.1 right now."""
    socks = []
    try:
        for port in ports:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            s.bind((HOST, port))
        return True
    except OSError:
        return False
    finally:
        for s in socks:
            s.close()


@dataclass
class LinkCounters:
    """What a link received: datagrams, decoded messages and the dropped rest."""

    datagrams: int = 0
    messages: int = 0
    malformed: int = 0
    truncated: int = 0
    bad_signature: int = 0
    wrong_target: int = 0
    rejected_setpoints: int = 0
    send_errors: int = 0
    handler_errors: int = 0
    last_error: str = ""

    @property
    def dropped(self) -> int:
        return self.malformed + self.truncated + self.bad_signature


_CRC = struct.Struct("<H")

#: What the bridge sends a vehicle at the loop rate, decoded without pymavlink when a
#: datagram holds one unsigned frame (`UnsignedFrames`): message id → decoder.
_FAST_IN = {cls.id: UnsignedFrames(cls) for cls in (
    mavlink.MAVLink_set_attitude_target_message, mavlink.MAVLink_heartbeat_message)}


class _Framer:
    """Pre-compiled unsigned MAVLink 2 framing of one pymavlink message class.

    Produces exactly ``cls(*args).pack(mav)`` (payload in wire order, trailing zeros trimmed,
    CRC-16/MCRF4XX with CRC_EXTRA, via pymavlink's own ``fastcrc`` binding) without building
    a message object; ``tests/test_sitl_robustness.py`` checks byte equality. Telemetry is
    most of the mock's CPU, hence this fast path; signed links use pymavlink itself.
    """

    def __init__(self, cls) -> None:
        self.cls = cls
        self.id_bytes = cls.id.to_bytes(3, "little")
        self.crc_extra = bytes([cls.crc_extra])
        self.struct = cls.unpacker
        params = list(inspect.signature(cls.__init__).parameters.values())[1:]
        self.defaults = tuple(p.default for p in params)
        self.plan = []
        for k, name in enumerate(cls.ordered_fieldnames):
            i = cls.fieldnames.index(name)
            flat = cls.array_lengths[k] if cls.fieldtypes[i] != "char" else 0
            self.plan.append((i, flat))
        self.has_arrays = any(flat for _, flat in self.plan)
        self.getter = operator.itemgetter(*(i for i, _ in self.plan))
        self.dtype = _wire_dtype(cls)

    def payload(self, args: tuple) -> bytes:
        """Trimmed wire payload of ``cls(*args)``."""
        if len(args) < len(self.defaults):
            args = tuple(args) + self.defaults[len(args):]
        if self.has_arrays:
            values = []
            for i, flat in self.plan:
                if flat:
                    values.extend(args[i])
                else:
                    values.append(args[i])
        else:
            values = self.getter(args)
        return self.struct.pack(*values).rstrip(b"\0") or b"\0"


_CTYPES = {"uint8_t": "u1", "int8_t": "i1", "uint16_t": "u2", "int16_t": "i2",
           "uint32_t": "u4", "int32_t": "i4", "uint64_t": "u8", "int64_t": "i8",
           "float": "f4", "double": "f8"}


def _wire_dtype(cls) -> np.dtype:
    """Packed little-endian numpy dtype of ``cls``'s payload, fields in wire order."""
    fields: list[tuple[Any, ...]] = []
    for k, name in enumerate(cls.ordered_fieldnames):
        ctype = cls.fieldtypes[cls.fieldnames.index(name)]
        length = cls.array_lengths[k]
        if ctype == "char":
            fields.append((name, f"S{max(length, 1)}"))
        elif length:
            fields.append((name, "<" + _CTYPES[ctype], (length,)))
        else:
            fields.append((name, "<" + _CTYPES[ctype]))
    dtype = np.dtype(fields)
    if dtype.itemsize != cls.unpacker.size:
        raise ValueError(f"{cls.msgname}: numpy layout {dtype.itemsize} B != wire size")
    return dtype


def _framer(cls) -> _Framer:
    framer = _FRAMERS.get(cls)
    if framer is None:
        framer = _FRAMERS[cls] = _Framer(cls)
    return framer


_FRAMERS: dict[type, _Framer] = {}


# Default stream rates (Hz) on the offboard/API link and the GCS link: PX4's
# ``src/modules/mavlink/mavlink_main.cpp`` ``Mavlink::configure_streams_to_default``
# (MAVLINK_MODE_ONBOARD and MAVLINK_MODE_NORMAL), as observed from PX4 SITL.
API_RATES_HZ = {
    "HEARTBEAT": 1.0, "ATTITUDE": 100.0, "ATTITUDE_QUATERNION": 50.0, "HIGHRES_IMU": 50.0,
    "LOCAL_POSITION_NED": 30.0, "GLOBAL_POSITION_INT": 50.0, "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0, "TIMESYNC": 10.0, "ALTITUDE": 10.0, "VFR_HUD": 10.0,
    "GPS_RAW_INT": 8.0, "HOME_POSITION": 0.5, "GPS_GLOBAL_ORIGIN": 0.5, "BATTERY_STATUS": 0.5,
    "ESTIMATOR_STATUS": 1.0, "CURRENT_MODE": 0.5,
}
GCS_RATES_HZ = {
    "HEARTBEAT": 1.0, "ATTITUDE": 50.0, "ATTITUDE_QUATERNION": 50.0,
    "LOCAL_POSITION_NED": 50.0, "GLOBAL_POSITION_INT": 50.0, "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 1.0, "ALTITUDE": 1.0, "VFR_HUD": 4.0, "GPS_RAW_INT": 5.0,
    "HOME_POSITION": 0.5, "GPS_GLOBAL_ORIGIN": 0.5, "BATTERY_STATUS": 0.5,
}


class _SignatureFirst(mavlink.MAVLink):
    """pymavlink's codec, checking a frame's signature before it records the stream's
    timestamp (pymavlink does it the other way round, so one forged frame with a far-future
    timestamp would lock the real sender out; PX4's C library checks the signature first,
    ``mavlink_signature_check`` in ``mavlink_helpers.h``)."""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        h = hashlib.sha256(self.signing.secret_key)
        h.update(msgbuf[:-6])
        if h.digest()[:6] != msgbuf[-6:]:
            return False
        return super().check_signature(msgbuf, srcSystem, srcComponent)


class MavLink:
    """One UDP MAVLink 2 link bound to ``HOST:bind_port``; it sends to ``HOST:send_port``
    until the first valid frame arrives and to that frame's source from then on."""

    def __init__(self, sysid: int, bind_port: int, send_port: int, rates_hz: dict[str, float],
                 schedule: StreamSchedule, owner: VehicleEndpoint, *,
                 signing_key: bytes | None = None, link_id: int = 0,
                 unix_time: Callable[[], float] | None = None,
                 outbox: list[MavLink] | None = None,
                 datagram_bytes: int = PACKED_DATAGRAM_BYTES) -> None:
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError("signing_key must be 32 bytes")
        self.bind_port = bind_port
        self.peer: tuple[str, int] = (HOST, send_port)
        self.peer_locked = False
        self.counters = LinkCounters()
        self.mav = _SignatureFirst(None, srcSystem=sysid, srcComponent=1)
        self._src = bytes((sysid, 1))
        self.mav.robust_parsing = True
        if signing_key is not None:
            if unix_time is None:
                raise ValueError("unix_time is required with a signing_key")
            sig = self.mav.signing
            sig.secret_key = signing_key
            sig.sign_outgoing = True
            sig.link_id = link_id
            sig.timestamp = int((unix_time() - _SIGNING_EPOCH_UNIX_S) * 1e5)
            sig.allow_unsigned_callback = lambda _mav, msg_id: msg_id in _SIGNED_EXEMPT
        self.fast_in = signing_key is None
        """Unsigned link: a datagram of one setpoint or heartbeat is decoded by `_FAST_IN`."""
        self.fast = signing_key is None and mavlink.mcrf4xx is not None
        """Unsigned link with pymavlink's C CRC available: frames are built directly."""
        self.default_intervals_s = {name: 1.0 / hz for name, hz in rates_hz.items()}
        self.sock: socket.socket | None = None
        self._out = bytearray()
        self._chunks: list[bytearray] = []
        self.outbox: list[MavLink] = [] if outbox is None else outbox
        """Links with queued bytes register here once; the owner ``flush``es them."""
        self.datagram_bytes = datagram_bytes
        """Frames share a datagram up to this many bytes; 0 = one frame each, as PX4."""
        self.statustext_id = 0
        """Next STATUSTEXT ``id`` on this link (PX4: one counter per link, from 0)."""
        self.gcs_heard_s = -math.inf
        """Sim time of the last MAV_TYPE_GCS heartbeat received on this link."""
        self._schedule = schedule
        self._column = schedule.add(self, owner)

    def open(self) -> None:
        """Bind the socket (non-blocking)."""
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((HOST, self.bind_port))
        except OSError as exc:
            sock.close()
            raise OSError(exc.errno, f"UDP {HOST}:{self.bind_port}: {exc.strerror}") from exc
        sock.setblocking(False)
        self.bind_port = sock.getsockname()[1]
        self.sock = sock

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    # ------------------------------------------------------------ receive
    def receive(self) -> list:
        """Drain the socket; returns decoded messages (bad bytes counted and dropped)."""
        out: list = []
        if self.sock is None:
            return out
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:   # e.g. ICMP-induced ECONNREFUSED: keep serving
                return out
            msgs = self.decode_datagram(data)
            if msgs:
                if not self.peer_locked:
                    self.peer, self.peer_locked = (addr[0], addr[1]), True
                out.extend(msgs)

    def decode_datagram(self, data: bytes) -> list:
        """Decode one datagram on its own (a stream parser would glue truncated frames)."""
        c = self.counters
        c.datagrams += 1
        if self.fast_in and len(data) >= 12 and data[0] == 0xFD and data[2] == 0:
            fast = _FAST_IN.get(data[7] | data[8] << 8 | data[9] << 16)
            if fast is not None:
                try:
                    msg = fast.message(data)
                except PacketError:
                    pass  # not one whole good frame: pymavlink's parse below counts it
                else:
                    c.messages += 1
                    return [msg]
        dropped_before = c.dropped
        mav = self.mav
        good = []
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception:   # pymavlink raises assorted errors on hostile bytes
            msgs = []
            c.malformed += 1
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                if "signature" in str(getattr(m, "reason", "")).lower():
                    c.bad_signature += 1
                else:
                    c.malformed += 1
            else:
                good.append(m)
        if mav.buf_len() > 0:
            c.truncated += 1
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        if not good and c.dropped == dropped_before:
            c.malformed += 1   # e.g. an empty datagram: nothing usable, still counted
        c.messages += len(good)
        return good

    # ------------------------------------------------------------ send
    def queue(self, msg) -> None:
        """Pack ``msg`` (signed if a key is set) into the outgoing buffer. ``pack`` uses but
        does not advance the sequence number (pymavlink's ``send`` does), so do it here."""
        mav = self.mav
        self._append(msg.pack(mav))
        mav.seq = (mav.seq + 1) & 0xFF

    def queue_fields(self, cls, args: tuple) -> None:
        """Queue ``cls(*args)``; unsigned links frame it without a message object."""
        if not self.fast:
            self.queue(cls(*args))
            return
        framer = _framer(cls)
        self.queue_payload(framer, framer.payload(args))

    def queue_payload(self, framer: _Framer, payload: bytes) -> None:
        """Queue a trimmed wire payload of ``framer.cls`` as an unsigned MAVLink 2 frame
        (pymavlink's ``_pack``: header, payload, CRC-16/MCRF4XX over all but the magic byte
        plus CRC_EXTRA); only on ``fast`` links."""
        mav = self.mav
        seq = mav.seq
        mav.seq = (seq + 1) & 0xFF
        core = bytes((len(payload), 0, 0, seq)) + self._src + framer.id_bytes + payload
        crc = mavlink.mcrf4xx(framer.crc_extra, mavlink.mcrf4xx(core, 0xFFFF))
        self._append(b"\xfd" + core + _CRC.pack(crc))

    def _append(self, buf: bytes) -> None:
        out = self._out
        if not out:
            if not self._chunks:
                self.outbox.append(self)
        elif len(out) + len(buf) > self.datagram_bytes:
            self._chunks.append(out)   # a full datagram, never written again
            out = self._out = bytearray()
        out += buf

    def flush(self) -> None:
        """Send everything queued to the current peer."""
        chunks = self._chunks
        if self._out:
            chunks.append(self._out)
            self._out = bytearray()
        sock = self.sock
        if sock is not None:
            for chunk in chunks:
                try:
                    sock.sendto(chunk, self.peer)
                except OSError as exc:
                    if exc.errno not in (errno.ECONNREFUSED, errno.EAGAIN, errno.ENOBUFS):
                        raise
                    self.counters.send_errors += 1
        chunks.clear()

    def set_interval(self, name: str, interval_us: float, now_s: float) -> None:
        """SET_MESSAGE_INTERVAL semantics: −1 off, 0 default, else µs; a stream switched on
        is sent at the next emission."""
        if interval_us == 0:
            interval = self.default_intervals_s.get(name)
        else:
            interval = interval_us * 1e-6 if interval_us > 0 else None
        self._schedule.set(self._column, name, interval, now_s)

    def interval_s(self, name: str) -> float | None:
        """Current interval of stream ``name`` on this link (None = not streaming)."""
        return self._schedule.interval_s(self._column, name)


_MAG_NED_GAUSS = np.array([0.21, 0.01, 0.42])
"""Earth magnetic field at the default home, gauss, NED (published by HIGHRES_IMU)."""


class TelemetryFrame:
    """Observed states of a whole fleet at one instant, ready for telemetry (SI units).

    Built from a ``dynamics.FleetObservation``; attributes are arrays with a leading vehicle
    axis, computed on first use only: ``p_ned``/``v_ned`` local NED relative to each
    vehicle's home; ``q_wxyz`` and ``euler_rad`` (roll, pitch, yaw) of FRD relative to NED;
    ``omega_frd`` rad/s; ``accel_frd`` specific force m/s²; ``mag_frd`` gauss;
    ``lat_deg``/``lon_deg``/``alt_m`` geodetic; ``thrust_frac`` = thrust / max thrust;
    ``home_*`` are lists. ``payloads(name)`` packs one stream for every vehicle at once.
    """

    def __init__(self, obs: FleetObservation, spawn_ned: np.ndarray, origin: GeoOrigin,
                 max_thrust_n: np.ndarray, homes: tuple[list, list, list]) -> None:
        self.t_s = obs.t_s
        self.n = obs.p_ned.shape[0]
        self.t_ms = int(obs.t_s * 1000.0)
        self.t_us = int(obs.t_s * 1e6)
        self.t_ns = int(obs.t_s * 1e9)
        self._obs = obs
        self._spawn = spawn_ned
        self._origin = origin
        self._max_thrust = max_thrust_n
        self.home_lat_deg, self.home_lon_deg, self.home_alt_m = homes
        self._payloads: dict[str, tuple[np.ndarray, list[bytes]]] = {}

    @cached_property
    def p_ned(self) -> np.ndarray:
        return self._obs.p_ned - self._spawn

    @property
    def v_ned(self) -> np.ndarray:
        return self._obs.v_ned

    @cached_property
    def q_wxyz(self) -> np.ndarray:
        # QuadrotorSim keeps R orthonormal to < 1e-10, so SciPy's projection can be skipped.
        q = Rotation.from_matrix(self._obs.R_ned_frd, assume_valid=True).as_quat()[:, [3, 0, 1, 2]]
        return q * np.where(q[:, :1] < 0.0, -1.0, 1.0)

    @cached_property
    def euler_rad(self) -> np.ndarray:
        R = self._obs.R_ned_frd   # ZYX (yaw-pitch-roll) angles of R_ned_frd
        out = np.empty((self.n, 3))
        out[:, 0] = np.arctan2(R[:, 2, 1], R[:, 2, 2])
        out[:, 1] = -np.arcsin(np.minimum(np.maximum(R[:, 2, 0], -1.0), 1.0))
        out[:, 2] = np.arctan2(R[:, 1, 0], R[:, 0, 0])
        return out

    @property
    def omega_frd(self) -> np.ndarray:
        return self._obs.omega_frd

    @property
    def accel_frd(self) -> np.ndarray:
        return self._obs.specific_force_frd

    @cached_property
    def mag_frd(self) -> np.ndarray:
        return np.einsum("nji,j->ni", self._obs.R_ned_frd, _MAG_NED_GAUSS)

    @cached_property
    def _geodetic(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        lat, lon, _ = self._origin.to_geodetic(self._obs.p_ned)
        alt = np.asarray(self.home_alt_m) - self._obs.p_ned[:, 2]   # ground = own home alt
        return lat, lon, alt

    @property
    def lat_deg(self) -> np.ndarray:
        return self._geodetic[0]

    @property
    def lon_deg(self) -> np.ndarray:
        return self._geodetic[1]

    @property
    def alt_m(self) -> np.ndarray:
        return self._geodetic[2]

    @cached_property
    def thrust_frac(self) -> np.ndarray:
        return self._obs.thrust_n / self._max_thrust

    def payloads(self, name: str) -> tuple[np.ndarray, list[bytes]]:
        """Stream ``name`` of ``VECTOR_STREAMS`` for every vehicle: the wire-layout records
        (n,) and each vehicle's trimmed payload bytes (cached per frame)."""
        cached = self._payloads.get(name)
        if cached is None:
            cls, fields = VECTOR_STREAMS[name]
            records = np.zeros(self.n, _framer(cls).dtype)
            for field_name, value in fields(self).items():
                records[field_name] = value
            size, raw = records.dtype.itemsize, records.tobytes()
            cached = (records, [raw[k:k + size].rstrip(b"\0") or b"\0"
                                for k in range(0, size * self.n, size)])
            self._payloads[name] = cached
        return cached

    def message_args(self, name: str, i: int) -> tuple:
        """Constructor arguments of vehicle ``i``'s ``name`` message (for pymavlink)."""
        cls = VECTOR_STREAMS[name][0]
        row = self.payloads(name)[0][i]
        return tuple(row[f].tolist() for f in cls.fieldnames)


def _attitude_fields(f: TelemetryFrame) -> dict:
    e, w = f.euler_rad, f.omega_frd
    return {"time_boot_ms": f.t_ms, "roll": e[:, 0], "pitch": e[:, 1], "yaw": e[:, 2],
            "rollspeed": w[:, 0], "pitchspeed": w[:, 1], "yawspeed": w[:, 2]}


def _attitude_quaternion_fields(f: TelemetryFrame) -> dict:
    q, w = f.q_wxyz, f.omega_frd
    return {"time_boot_ms": f.t_ms, "q1": q[:, 0], "q2": q[:, 1], "q3": q[:, 2],
            "q4": q[:, 3], "rollspeed": w[:, 0], "pitchspeed": w[:, 1], "yawspeed": w[:, 2]}


def _highres_imu_fields(f: TelemetryFrame) -> dict:
    a, w, m, alt = f.accel_frd, f.omega_frd, f.mag_frd, f.alt_m
    return {"time_usec": f.t_us, "xacc": a[:, 0], "yacc": a[:, 1], "zacc": a[:, 2],
            "xgyro": w[:, 0], "ygyro": w[:, 1], "zgyro": w[:, 2],
            "xmag": m[:, 0], "ymag": m[:, 1], "zmag": m[:, 2],
            "abs_pressure": 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588,   # ISA, hPa
            "pressure_alt": alt, "temperature": 20.0, "fields_updated": 0x1FFF}


def _local_position_fields(f: TelemetryFrame) -> dict:
    p, v = f.p_ned, f.v_ned
    return {"time_boot_ms": f.t_ms, "x": p[:, 0], "y": p[:, 1], "z": p[:, 2],
            "vx": v[:, 0], "vy": v[:, 1], "vz": v[:, 2]}


def _global_position_fields(f: TelemetryFrame) -> dict:
    v, alt = f.v_ned, f.alt_m
    return {"time_boot_ms": f.t_ms, "lat": np.rint(f.lat_deg * 1e7),
            "lon": np.rint(f.lon_deg * 1e7), "alt": np.rint(alt * 1e3),
            "relative_alt": np.rint((alt - np.asarray(f.home_alt_m)) * 1e3),
            "vx": np.rint(v[:, 0] * 100.0), "vy": np.rint(v[:, 1] * 100.0),
            "vz": np.rint(v[:, 2] * 100.0),
            "hdg": np.rint(np.degrees(f.euler_rad[:, 2]) * 100.0) % 36000}


def _timesync_fields(f: TelemetryFrame) -> dict:
    return {"tc1": 0, "ts1": f.t_ns}


def _altitude_fields(f: TelemetryFrame) -> dict:
    alt = f.alt_m
    rel = alt - np.asarray(f.home_alt_m)
    return {"time_usec": f.t_us, "altitude_monotonic": alt, "altitude_amsl": alt,
            "altitude_local": -f.p_ned[:, 2], "altitude_relative": rel,
            "altitude_terrain": np.nan, "bottom_clearance": rel}


def _vfr_hud_fields(f: TelemetryFrame) -> dict:
    v = f.v_ned
    speed = np.hypot(v[:, 0], v[:, 1])
    return {"airspeed": speed, "groundspeed": speed,
            "heading": np.rint(np.degrees(f.euler_rad[:, 2])) % 360,
            "throttle": np.rint(100.0 * f.thrust_frac), "alt": f.alt_m, "climb": -v[:, 2]}


def _gps_raw_fields(f: TelemetryFrame) -> dict:
    v = f.v_ned
    return {"time_usec": f.t_us, "fix_type": 3, "lat": np.rint(f.lat_deg * 1e7),
            "lon": np.rint(f.lon_deg * 1e7), "alt": np.rint(f.alt_m * 1e3), "eph": 70,
            "epv": 90, "vel": np.rint(np.hypot(v[:, 0], v[:, 1]) * 100.0),
            "cog": np.rint(np.degrees(np.arctan2(v[:, 1], v[:, 0])) * 100.0) % 36000,
            "satellites_visible": 12}


VECTOR_STREAMS = {
    "ATTITUDE": (mavlink.MAVLink_attitude_message, _attitude_fields),
    "ATTITUDE_QUATERNION": (mavlink.MAVLink_attitude_quaternion_message,
                            _attitude_quaternion_fields),
    "HIGHRES_IMU": (mavlink.MAVLink_highres_imu_message, _highres_imu_fields),
    "LOCAL_POSITION_NED": (mavlink.MAVLink_local_position_ned_message,
                           _local_position_fields),
    "GLOBAL_POSITION_INT": (mavlink.MAVLink_global_position_int_message,
                            _global_position_fields),
    "TIMESYNC": (mavlink.MAVLink_timesync_message, _timesync_fields),
    "ALTITUDE": (mavlink.MAVLink_altitude_message, _altitude_fields),
    "VFR_HUD": (mavlink.MAVLink_vfr_hud_message, _vfr_hud_fields),
    "GPS_RAW_INT": (mavlink.MAVLink_gps_raw_int_message, _gps_raw_fields),
}
"""High-rate streams computed from the fleet's states for all vehicles at once:
name → (pymavlink class, fields(frame) → {field: value or (n,) array})."""


class StreamSchedule:
    """When each periodic stream is next due on each link of a fleet, as (stream, link)
    arrays, so that one comparison per tick finds everything due however many vehicles fly.

    Each link streams at its own intervals (PX4's per-link defaults, changed by
    SET_MESSAGE_INTERVAL); a stream due at ``t`` is next due one interval later (never
    more than one interval behind ``t``, so a slow tick does not cause a burst). Links
    register with ``add``; ``emit`` queues every due message, fleet-wide vectorised payloads
    for ``VECTOR_STREAMS`` on unsigned links and the owner's builders otherwise.
    """

    NAMES = tuple(dict.fromkeys((*API_RATES_HZ, *GCS_RATES_HZ)))
    """Every periodic stream, in the order messages are queued within a tick."""

    def __init__(self) -> None:
        self._row = {name: k for k, name in enumerate(self.NAMES)}
        self._framers = [_framer(VECTOR_STREAMS[name][0]) if name in VECTOR_STREAMS else None
                         for name in self.NAMES]
        self._links: list[tuple[MavLink, VehicleEndpoint]] = []
        self._interval = np.empty((len(self.NAMES), 0))   # s; inf = not streaming
        self._next = np.empty((len(self.NAMES), 0))       # sim s; inf = not streaming

    def add(self, link: MavLink, owner: VehicleEndpoint) -> int:
        """Register ``link`` (built by ``owner``) with its default intervals, all due at
        once; returns its column."""
        interval = np.full((len(self.NAMES), 1), math.inf)
        for name, value in link.default_intervals_s.items():
            interval[self._row[name], 0] = value
        self._interval = np.hstack((self._interval, interval))
        self._next = np.hstack((self._next, np.where(np.isinf(interval), math.inf, 0.0)))
        self._links.append((link, owner))
        return len(self._links) - 1

    def set(self, column: int, name: str, interval_s: float | None, now_s: float) -> None:
        """Stream ``name`` on link ``column`` every ``interval_s`` from ``now_s`` (None = off)."""
        k = self._row[name]
        on = interval_s is not None
        self._interval[k, column] = interval_s if on else math.inf
        self._next[k, column] = now_s if on else math.inf

    def interval_s(self, column: int, name: str) -> float | None:
        """Interval of ``name`` on link ``column``, s (None = not streaming)."""
        k = self._row.get(name)
        value = math.inf if k is None else float(self._interval[k, column])
        return None if math.isinf(value) else value

    def emit(self, t_s: float, get_frame: Callable[[], TelemetryFrame]) -> None:
        """Queue every stream due at ``t_s`` on its link (building the frame only if
        something is due) and advance the due times."""
        nxt = self._next
        due = nxt <= t_s + 1e-9
        if not due.any():
            return
        rows, cols = np.nonzero(due)
        interval = self._interval[rows, cols]
        nxt[rows, cols] = np.maximum(nxt[rows, cols] + interval, t_s - interval)
        frame = get_frame()
        links, names, framers = self._links, self.NAMES, self._framers
        last = -1
        for k, col in zip(rows.tolist(), cols.tolist(), strict=True):
            if k != last:   # rows come sorted: one payload lookup per stream
                last, framer = k, framers[k]
                if framer is not None:
                    payloads = frame.payloads(names[k])[1]
            link, owner = links[col]
            if framer is not None and link.fast:
                link.queue_payload(framer, payloads[owner.instance])
            else:
                owner.queue_stream(link, names[k], frame)


class VehicleEndpoint:
    """The MAVLink face of one mock vehicle: API link (+ optional GCS link) and dispatch."""

    def __init__(self, commander: Commander, ports: PortPlan, schedule: StreamSchedule, *,
                 outbox: list[MavLink] | None = None, signing_key: bytes | None = None,
                 datagram_bytes: int = PACKED_DATAGRAM_BYTES,
                 unix_time: Callable[[], float] | None = None,
                 on_param_set: Callable[[str, float], None] | None = None) -> None:
        self.commander = commander
        self.instance = i = commander.instance
        def link(bind_port: int, send_port: int, rates_hz: dict[str, float],
                 link_id: int) -> MavLink:
            return MavLink(commander.sysid, bind_port, send_port, rates_hz, schedule, self,
                           signing_key=signing_key, link_id=link_id, unix_time=unix_time,
                           outbox=outbox, datagram_bytes=datagram_bytes)

        self.api = link(ports.api_bind(i), ports.api_send(i), API_RATES_HZ, 0)
        self.links = [self.api]
        if ports.gcs_link:
            self.links.append(link(ports.gcs_bind(i), ports.gcs_send_port, GCS_RATES_HZ, 1))
        self._param_set_hook = on_param_set
        self._frame: TelemetryFrame | None = None
        self._builders = {
            "HEARTBEAT": self._heartbeat, "SYS_STATUS": self._sys_status,
            "EXTENDED_SYS_STATE": self._ext_sys_state, "HOME_POSITION": self._home_position,
            "GPS_GLOBAL_ORIGIN": self._gps_origin, "BATTERY_STATUS": self._battery_status,
            "AUTOPILOT_VERSION": self._autopilot_version,
            "ESTIMATOR_STATUS": self._estimator_status, "CURRENT_MODE": self._current_mode,
        }
        self._ids = {getattr(mavlink, f"MAVLINK_MSG_ID_{name}"): name
                     for name in (*self._builders, *VECTOR_STREAMS)}
        self._handlers = {
            "COMMAND_LONG": self._on_command_long, "COMMAND_INT": self._on_command_int,
            "SET_ATTITUDE_TARGET": self._on_attitude_target,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_position_target,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read, "PARAM_SET": self._on_param_set,
            "PING": self._on_ping, "TIMESYNC": self._on_timesync,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "FILE_TRANSFER_PROTOCOL": self._on_ftp,
            "HEARTBEAT": self._on_heartbeat,
        }

    def open(self) -> None:
        opened = []
        try:
            for link in self.links:
                link.open()
                opened.append(link)
        except OSError:
            for link in opened:
                link.close()
            raise

    def close(self) -> None:
        for link in self.links:
            link.close()

    @property
    def sysid(self) -> int:
        return self.commander.sysid

    # ------------------------------------------------------------ receive / dispatch
    def handle(self, link: MavLink, msg, frame: TelemetryFrame) -> None:
        """Act on one decoded message that arrived on ``link`` at ``frame.t_s``."""
        self._use_frame(frame)
        handler = self._handlers.get(msg.get_type())
        if handler is not None:
            handler(link, msg)

    def _targets_me(self, link: MavLink, msg) -> bool:
        ok = (msg.target_system in (0, self.sysid) and msg.target_component in (0, 1))
        if not ok:
            link.counters.wrong_target += 1
        return ok

    def _ack(self, link: MavLink, msg, command: int, result: int) -> None:
        link.queue(mavlink.MAVLink_command_ack_message(
            command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_command_long(self, link, msg) -> None:
        if self._targets_me(link, msg):
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                 msg.param7)
            self._command(link, msg, msg.command, p)

    def _on_command_int(self, link, msg) -> None:
        if self._targets_me(link, msg):
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
            self._command(link, msg, msg.command, p)

    def _command(self, link, msg, command: int, p) -> None:
        t_s = self._current_frame.t_s
        result = self.commander.command(command, p, t_s)
        if result is None:
            result = self._endpoint_command(link, msg, command, p)
        self._ack(link, msg, command, result)
        self.queue_status_texts()

    def _endpoint_command(self, link, msg, command: int, p) -> int:
        t_s = self._current_frame.t_s
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            name = self._ids.get(msg_id)
            if name is None and p[1] == -1 and msg_id in mavlink.mavlink_map:
                return mavlink.MAV_RESULT_ACCEPTED  # disabling a stream the mock never sends
            if name is None or name == "AUTOPILOT_VERSION":
                return mavlink.MAV_RESULT_DENIED
            if name == "HEARTBEAT":
                return mavlink.MAV_RESULT_FAILED  # PX4 keeps its heartbeat at 1 Hz (observed)
            link.set_interval(name, p[1] if math.isfinite(p[1]) else 0.0, t_s)
            return mavlink.MAV_RESULT_ACCEPTED
        if command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            name = self._ids.get(int(p[0]) if math.isfinite(p[0]) else -1)
            interval = link.interval_s(name) if name else None
            link.queue(mavlink.MAVLink_message_interval_message(
                int(p[0]) if math.isfinite(p[0]) else 0,
                -1 if interval is None else round(interval * 1e6)))
            return mavlink.MAV_RESULT_ACCEPTED
        if command in (mavlink.MAV_CMD_REQUEST_MESSAGE,
                       mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                       mavlink.MAV_CMD_GET_HOME_POSITION):
            if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
                name = self._ids.get(int(p[0]) if math.isfinite(p[0]) else -1)
            elif command == mavlink.MAV_CMD_GET_HOME_POSITION:
                name = "HOME_POSITION"
            else:
                name = "AUTOPILOT_VERSION"
            if name is None:
                return mavlink.MAV_RESULT_UNSUPPORTED
            self._queue_stream(link, name)   # PX4 sends the message, then the ACK
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _on_attitude_target(self, link, msg) -> None:
        if not self._targets_me(link, msg):
            return
        ok = self.commander.attitude_target(
            msg.type_mask, msg.q, (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate),
            msg.thrust, self._current_frame.t_s)
        if not ok:
            link.counters.rejected_setpoints += 1

    def _on_position_target(self, link, msg) -> None:
        if not self._targets_me(link, msg):
            return
        ok = msg.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED and self.commander.position_target(
            msg.type_mask, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz), msg.yaw,
            self._current_frame.t_s)
        if not ok:
            link.counters.rejected_setpoints += 1

    def _param_value(self, name: str):
        store = self.commander.params
        ptype = store.type_of(name)
        return mavlink.MAVLink_param_value_message(
            name.encode(), param_to_wire(store[name], ptype), ptype, len(store), store.index(name))

    def _on_param_request_list(self, link, msg) -> None:
        if self._targets_me(link, msg):
            for name in self.commander.params:
                link.queue(self._param_value(name))

    def _on_param_request_read(self, link, msg) -> None:
        if not self._targets_me(link, msg):
            return
        store = self.commander.params
        try:
            if msg.param_index >= 0:
                name = store.name_at(msg.param_index)
            else:
                name = _param_name(msg.param_id)
                store.index(name)
        except (IndexError, ValueError):
            return   # PX4 stays silent about unknown parameters
        link.queue(self._param_value(name))

    def _on_param_set(self, link, msg) -> None:
        if not self._targets_me(link, msg):
            return
        name = _param_name(msg.param_id)
        store = self.commander.params
        try:
            store.index(name)
        except ValueError:
            return
        # PX4 reads the 4 raw bytes as the parameter's own type, whatever param_type says.
        value = param_from_wire(msg.param_value, store.type_of(name))
        try:
            stored = self.commander.set_param(name, value)
        except ValueError as exc:
            self.status_text(mavlink.MAV_SEVERITY_WARNING, str(exc))
        else:
            if self._param_set_hook is not None:
                self._param_set_hook(name, stored)
        link.queue(self._param_value(name))

    def _on_ping(self, link, msg) -> None:
        if msg.target_system == 0:   # a request, not someone's answer
            link.queue(mavlink.MAVLink_ping_message(
                msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_timesync(self, link, msg) -> None:
        if msg.tc1 == 0:
            link.queue(mavlink.MAVLink_timesync_message(self._current_frame.t_ns, msg.ts1))

    def _on_mission_request_list(self, link, msg) -> None:
        if self._targets_me(link, msg):
            link.queue(mavlink.MAVLink_mission_count_message(
                msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type))

    def _on_ftp(self, link, msg) -> None:
        """MAVLink FTP as PX4's ``MavlinkFTP::_process_request`` answers it on a vehicle
        with nothing to offer (the mock has no file system): ResetSessions is ACKed; what
        needs an open session NAKs InvalidSession (4); every path NAKs FileNotFound (10).
        The reply echoes the request with seq + 1, req_opcode = opcode, size 1 and the
        error in data[0], to the sender's system and component (as PX4 SITL answered
        MAVProxy here; target_network 0). So MAVProxy's parameter download by FTP fails at
        once and it falls back to PARAM_REQUEST_LIST, as it does against PX4."""
        if msg.target_system != self.sysid:
            return
        p = bytearray(msg.payload)
        seq, opcode = p[0] | p[1] << 8, p[3]
        p[0:2] = ((seq + 1) & 0xFFFF).to_bytes(2, "little")
        p[5] = opcode
        if opcode == FTP_CMD_RESET_SESSIONS:
            p[3], p[4] = FTP_RSP_ACK, 0
        else:
            p[3], p[4] = FTP_RSP_NAK, 1
            p[12] = (FTP_ERR_INVALID_SESSION if opcode in FTP_SESSION_CMDS
                     else FTP_ERR_FILE_NOT_FOUND)
        link.queue(mavlink.MAVLink_file_transfer_protocol_message(
            0, msg.get_srcSystem(), msg.get_srcComponent(), list(p)))

    def _on_heartbeat(self, link, msg) -> None:
        if msg.type == mavlink.MAV_TYPE_GCS:
            link.gcs_heard_s = self._current_frame.t_s

    def status_text(self, severity: int, text: str) -> None:
        """STATUSTEXT as PX4's ``streams/STATUSTEXT.hpp`` sends it, on every link that
        heard a GCS heartbeat within `GCS_HEARTBEAT_TIMEOUT_S` (PX4 sends none to a link
        without a GCS): a text of more than 50 bytes in 50-byte chunks (the last one
        NUL-padded), all with the link's next ``id`` and ``chunk_seq`` 0, 1, …; one of up to
        50 bytes in one."""
        raw = text.encode()[:STATUSTEXT_MAX_BYTES]
        n = STATUSTEXT_CHUNK_BYTES
        t_s = self.commander.t_s
        for link in self.links:
            if t_s - link.gcs_heard_s > GCS_HEARTBEAT_TIMEOUT_S:
                continue
            text_id = link.statustext_id
            link.statustext_id = (text_id + 1) & 0xFFFF
            for k in range(max(1, -(-len(raw) // n))):
                link.queue(mavlink.MAVLink_statustext_message(
                    severity, raw[k * n:(k + 1) * n], text_id, k))

    # ------------------------------------------------------------ telemetry
    def queue_status_texts(self) -> None:
        """Queue the commander's pending STATUSTEXTs on every link."""
        for text in self.commander.pop_status_texts():
            self.status_text(text.severity, text.text)

    def queue_stream(self, link: MavLink, name: str, frame: TelemetryFrame) -> None:
        """Queue this vehicle's ``name`` message on ``link``, built from ``frame``."""
        self._use_frame(frame)
        self._queue_stream(link, name)

    def _use_frame(self, frame: TelemetryFrame) -> None:
        self._frame = frame

    @property
    def _current_frame(self) -> TelemetryFrame:
        """The frame of the tick being handled (set by `handle` / `queue_stream`)."""
        if self._frame is None:
            raise RuntimeError("VehicleEndpoint: no telemetry frame yet (handle or "
                               "queue_stream sets it)")
        return self._frame

    def _queue_stream(self, link: MavLink, name: str) -> None:
        """Queue this vehicle's ``name`` message on ``link`` from the current frame."""
        vec = VECTOR_STREAMS.get(name)
        if vec is None:
            link.queue_fields(*self._builders[name]())
        elif link.fast:
            payloads = self._current_frame.payloads(name)[1]
            link.queue_payload(_framer(vec[0]), payloads[self.instance])
        else:
            link.queue(vec[0](*self._current_frame.message_args(name, self.instance)))

    def _heartbeat(self):
        c = self.commander
        return mavlink.MAVLink_heartbeat_message, (
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, c.base_mode, c.custom_mode,
            c.system_status, 3)

    def _sys_status(self):
        b = self.commander.battery()
        c = self.commander
        sensors = _SENSORS_BOOTING if c.booting else _SENSORS if c.prearm_ok else (
            *_SENSORS[:2], _SENSORS[2] & ~mavlink.MAV_SYS_STATUS_PREARM_CHECK)
        return mavlink.MAVLink_sys_status_message, (
            *sensors[:2], sensors[2] & ~c.failed_sensors, 250, round(b.voltage_v * 1000.0),
            round(b.current_a * 100.0), round(b.remaining * 100.0), 0, 0, 0, 0, 0, 0)

    def _estimator_status(self):
        return mavlink.MAVLink_estimator_status_message, (
            self._current_frame.t_us, ESTIMATOR_FLAGS_OK, 0.1, 0.1, 0.1, 0.1, 0.0, 0.0, 0.5, 0.8)

    def _current_mode(self):
        c = self.commander.custom_mode
        return mavlink.MAVLink_current_mode_message, (0, c, c)

    def _ext_sys_state(self):
        return mavlink.MAVLink_extended_sys_state_message, (
            mavlink.MAV_VTOL_STATE_UNDEFINED, self.commander.landed_state)

    def _home_position(self):
        f, i = self._frame, self.instance
        return mavlink.MAVLink_home_position_message, (
            round(f.home_lat_deg[i] * 1e7), round(f.home_lon_deg[i] * 1e7),
            round(f.home_alt_m[i] * 1e3), 0.0, 0.0, 0.0, (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0,
            self._current_frame.t_us)

    def _gps_origin(self):
        f, i = self._frame, self.instance
        return mavlink.MAVLink_gps_global_origin_message, (
            round(f.home_lat_deg[i] * 1e7), round(f.home_lon_deg[i] * 1e7),
            round(f.home_alt_m[i] * 1e3), self._current_frame.t_us)

    def _battery_status(self):
        b = self.commander.battery()
        cells = [round(b.voltage_v * 1000.0 / 4)] * 4 + [65535] * 6
        return mavlink.MAVLink_battery_status_message, (
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767, cells,
            round(b.current_a * 100.0), round(b.consumed_mah), -1, round(b.remaining * 100.0))

    def _autopilot_version(self):
        return mavlink.MAVLink_autopilot_version_message, (
            MAV_PROTOCOL_CAPABILITY_PX4_SITL, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8,
            [0] * 8, 0, 0, self.sysid)


def _param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.split("\x00", 1)[0]
