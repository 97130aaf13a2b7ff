"""UDP transport of virtual time γ between agents, as MAVLink 2 DEBUG_VECT "GAMMA".

Wire format (one MAVLink 2 frame per UDP datagram, dialect ``common``, so PX4 (``-f``),
mavlink-router and MAVProxy forward it; header sysid = sender's vehicle id):

    name      = "GAMMA"
    time_usec = sender's mission-clock time t, integer µs (uint64, exact)
    x         = γ − time_usec·1e-6   (float32: γ's lead over the clock, not γ itself)
    y         = γ̇                    (float32)
    z         = mission_id·2¹⁶ + (seq mod 2¹⁶)  (float32, an exact integer < 2²⁴)

Why x = γ − t: γ grows with the mission, and float32 resolves γ itself only to 2⁻²⁴γ
(6.1e-5 s at γ = 1000 s). Coordinated virtual time stays close to clock time (γ̇ ≈ 1), so
the large part travels exactly in time_usec and float32 carries only the small lead;
the receiver rebuilds γ = time_usec·1e-6 + x in float64 with error ≤ 2⁻²⁴|γ − t|
(≈ 6e-8 s for a 1 s lead) at any mission length. A 16-bit sequence wraps after 11 min at
100 Hz; ordering uses serial-number arithmetic (RFC 1982), far wider than the timeout.

The receiver keeps the latest message per neighbour; a neighbour not heard for longer than
``timeout_s`` (receiver clock) drops out of N_i. Packets are counted and ignored when
stale (|now − t_sent| > timeout_s: the mission clock is shared by the fleet), duplicate,
out of order, from another mission, malformed, unsigned or forged (MAVLink 2 signing with a
32-byte fleet key, on by default when a key is given; replayed frames count as forged).
Time comes from the injected ``now()`` (mission clock, s); the caller drives the send rate.

Fan-out: unicast to a peer list, or one shared "group" address every agent binds (with
SO_REUSEADDR) and sends to: a multicast group joined on the loopback interface (TTL 0, so
nothing leaves the host) or the loopback broadcast address 127.255.255.255 (SO_BROADCAST).
"""

from __future__ import annotations

import ipaddress
import math
import socket
import struct
import sys
import time
from collections import deque
from collections.abc import Callable, Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any, Self

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from coordination.law import GammaLimits
from sitl_mock.wire import PacketError, UnsignedFrames

GAMMA_NAME = "GAMMA"
SEQ_MODULO = 1 << 16
_SIGNING_EPOCH_UNIX_S = 1420070400.0  # 2015-01-01T00:00:00Z, MAVLink signing timestamp origin
_COMPONENT_ID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER
_SO_MEMINFO = 55  # Linux <asm-generic/socket.h>: u32 sk_meminfo[SK_MEMINFO_VARS]
_SK_MEMINFO_DROPS = 8  # index of the drop counter in it (<linux/sock_diag.h>)
_SK_MEMINFO_VARS = 9


def decode_frame(mav: mavlink2.MAVLink, frame: bytes | bytearray):
    """Decode one whole MAVLink frame with ``mav``; raise ``PacketError`` of kind unsigned
    (``mav`` has a key and the frame is not signed — no message is exempt), forged (bad
    signature or a replayed signing timestamp) or malformed (header, length, CRC, fields).

    pymavlink records a stream's signing timestamp before it checks the signature, so a
    forged frame claiming a far-future timestamp would lock the real sender out; it is put
    back when the signature fails. Shared by the γ transport and ``offboard.link`` (which
    decodes with pymavlink's ``all`` dialect: each dialect module has its own MAVError)."""
    mav_error = sys.modules[type(mav).__module__].MAVError
    keyed = mav.signing.secret_key is not None
    signed = frame[0] == mavlink2.PROTOCOL_MARKER_V2 and bool(
        frame[2] & mavlink2.MAVLINK_IFLAG_SIGNED
    )
    if keyed and not signed:
        raise PacketError("unsigned", "frame is not signed and a key is set")
    stream = previous = None
    if keyed and len(frame) > 13:
        stream = (frame[-13], frame[5], frame[6])  # (link id, sysid, compid)
        previous = mav.signing.stream_timestamps.get(stream)
    try:
        return mav.decode(bytearray(frame))
    except mav_error as exc:
        if "signature" in str(exc):
            if stream is not None:
                if previous is None:
                    mav.signing.stream_timestamps.pop(stream, None)
                else:
                    mav.signing.stream_timestamps[stream] = previous
            raise PacketError("forged", str(exc)) from None
        raise PacketError("malformed", str(exc)) from None
    except (struct.error, IndexError, ValueError, UnicodeDecodeError) as exc:
        raise PacketError("malformed", str(exc)) from None


@dataclass(frozen=True)
class GammaMessage:
    """One γ report: vehicle_id (MAVLink sysid 1..255), mission_id (0..255), seq (0..65535),
    t (sender's mission-clock time, s, µs resolution), gamma (s), gamma_dot (—)."""

    vehicle_id: int
    mission_id: int
    seq: int
    t: float
    gamma: float
    gamma_dot: float

    def __post_init__(self) -> None:
        if not 1 <= self.vehicle_id <= 255:
            raise ValueError(f"vehicle_id must be in 1..255, got {self.vehicle_id}")
        if not 0 <= self.mission_id <= 255:
            raise ValueError(f"mission_id must be in 0..255, got {self.mission_id}")
        if not 0 <= self.seq < SEQ_MODULO:
            raise ValueError(f"seq must be in 0..{SEQ_MODULO - 1}, got {self.seq}")
        if not (math.isfinite(self.t) and self.t >= 0.0):  # math: n² of these a cycle
            raise ValueError(f"t must be finite and >= 0, got {self.t}")
        for name in ("gamma", "gamma_dot"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)}")

    def predicted_gamma(self, t: float) -> float:
        """γ extrapolated to time t with the reported rate: γ + γ̇ (t − t_sent) (s)."""
        return self.gamma + self.gamma_dot * (t - self.t)


@dataclass(frozen=True)
class Neighbour:
    """Latest accepted report of a neighbour and when it arrived (receiver clock, s)."""

    message: GammaMessage
    t_received: float

    def age(self, now: float) -> float:
        return now - self.t_received


@dataclass(frozen=True)
class PeerStats:
    """What one receiver got from one mission peer: reports accepted, sequence numbers
    skipped (gaps: not there when a newer report came) and of those how many arrived late
    (not used), so lost = gaps − late counts only reports that never arrived (a stale or
    implausible one arrived: it is rejected, not lost); duplicates; reports rejected as
    implausible; datagrams that claimed this peer's id from another address (spoofed)."""

    accepted: int = 0
    gaps: int = 0
    late: int = 0
    duplicate: int = 0
    out_of_order: int = 0
    implausible: int = 0
    spoofed: int = 0

    @property
    def lost(self) -> int:
        return self.gaps - self.late


@dataclass(frozen=True)
class TransportStats:
    """Counters since ``open()``; every received datagram lands in exactly one of
    accepted, stale, duplicate, out_of_order, wrong_mission, malformed, unsigned, forged,
    other (valid MAVLink but not GAMMA), own (our own multicast echo), dropped_injected,
    spoofed (an id that is not a mission peer, or a peer's id from an address that is not
    that peer's), implausible (γ, γ̇ or a sequence jump the law or the sender could not
    produce, `GammaEnvelope`). Besides: gaps (sequence numbers skipped), late (skipped
    ones that arrived afterwards, counted in out_of_order), lost = gaps − late, expired
    (neighbours dropped for silence), budget_spent (polls that left datagrams for the next
    one), overflow (datagrams the kernel dropped at the full socket), and ``peers``: the
    same per mission peer (`PeerStats`, by vehicle id)."""

    sent: int = 0
    send_errors: int = 0
    received: int = 0
    accepted: int = 0
    stale: int = 0
    duplicate: int = 0
    out_of_order: int = 0
    wrong_mission: int = 0
    malformed: int = 0
    unsigned: int = 0
    forged: int = 0
    other: int = 0
    own: int = 0
    dropped_injected: int = 0
    spoofed: int = 0
    implausible: int = 0
    gaps: int = 0
    late: int = 0
    expired: int = 0
    budget_spent: int = 0
    overflow: int = 0
    peers: Mapping[int, PeerStats] = field(default_factory=dict)

    @property
    def lost(self) -> int:
        """Reports a peer sent that never arrived (sequence gaps not filled later)."""
        return self.gaps - self.late

    @property
    def rejected(self) -> int:
        """Datagrams dropped for what they said: stale, duplicate, another mission,
        malformed, not GAMMA, implausible."""
        return (self.stale + self.duplicate + self.wrong_mission + self.malformed
                + self.other + self.implausible)

    @property
    def impostor(self) -> int:
        """Datagrams that were not what they claimed to be: spoofed, unsigned on a signed
        mission, forged or replayed signatures."""
        return self.spoofed + self.unsigned + self.forged


@dataclass(frozen=True)
class GammaEnvelope:
    """What law (6.5) under the bounds (2.16) can put on the wire, so that a report it could
    not have produced is rejected (`GammaTransport(envelope=...)`).

    Every vehicle starts coordinating at ``t_start`` (s, mission clock) with γ(t_start) in
    [gamma0_min, gamma0_max] and reports ξ = γ − offset with its offset in [offset_min,
    offset_max]; γ̇ stays in [γ̇_min, γ̇_max] (2.16, the law clamps it inside the
    integration). So at τ = t − t_start ≥ 0 a report must have γ̇ in its bounds and

        ξ ∈ [γ0_min − o_max + γ̇_min τ,  γ0_max − o_min + γ̇_max τ],
        |ξ_j − ξ_i(t)| ≤ (γ0_max − γ0_min) + (o_max − o_min) + (γ̇_max − γ̇_min) τ

    against one's own ξ_i; ``slack_s`` widens both (an agent begins within a cycle of
    t_start; float32 on the wire). Nothing is sent before t_start − slack_s.
    """

    gamma_dot_min: float
    gamma_dot_max: float
    t_start: float
    gamma0_min: float
    gamma0_max: float
    offset_min: float = 0.0
    offset_max: float = 0.0
    slack_s: float = 0.5

    def __post_init__(self) -> None:
        for name in ("t_start", "gamma0_min", "gamma0_max", "offset_min", "offset_max",
                     "slack_s", "gamma_dot_min"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"GammaEnvelope.{name} must be finite, got "
                                 f"{getattr(self, name)}")
        if not 0.0 <= self.gamma_dot_min <= 1.0 <= self.gamma_dot_max:
            raise ValueError("GammaEnvelope: need 0 <= gamma_dot_min <= 1 <= gamma_dot_max")
        if self.gamma0_min > self.gamma0_max or self.offset_min > self.offset_max:
            raise ValueError("GammaEnvelope: a minimum exceeds its maximum")
        if self.slack_s < 0.0:
            raise ValueError(f"GammaEnvelope.slack_s must be >= 0, got {self.slack_s}")

    @classmethod
    def for_fleet(cls, limits: GammaLimits, t_start: float, gamma0: Sequence[float],
                  offsets: Sequence[float], slack_s: float) -> GammaEnvelope:
        """The envelope of a fleet whose vehicles start at ``gamma0`` and use ``offsets``
        (every offset any vehicle's schedule holds, 0 for a vehicle without one)."""
        return cls(limits.gamma_dot_min, limits.gamma_dot_max, float(t_start),
                   float(min(gamma0)), float(max(gamma0)), float(min(offsets, default=0.0)),
                   float(max(offsets, default=0.0)), float(slack_s))

    def check(self, msg: GammaMessage, own: GammaMessage | None) -> str:
        """Why ``msg`` is implausible ("" if it is not); ``own`` is the last report we sent."""
        tol = 1e-6 * max(1.0, abs(msg.gamma_dot))
        if not self.gamma_dot_min - tol <= msg.gamma_dot <= self.gamma_dot_max + tol:
            return f"γ̇ = {msg.gamma_dot:g} outside [{self.gamma_dot_min:g}, " \
                   f"{self.gamma_dot_max:g}]"
        tau = msg.t - self.t_start
        if tau < -self.slack_s:
            return f"sent {-tau:.3g} s before coordination starts"
        tau = max(tau, 0.0)
        fast = self.gamma_dot_max * tau if tau > 0.0 else 0.0  # γ̇_max may be inf
        lo = self.gamma0_min - self.offset_max + self.gamma_dot_min * tau - self.slack_s
        hi = self.gamma0_max - self.offset_min + fast + self.slack_s
        if not lo <= msg.gamma <= hi:
            return f"ξ = {msg.gamma:.6g} outside [{lo:.6g}, {hi:.6g}] at τ = {tau:.3g} s"
        if own is not None:
            spread = ((self.gamma0_max - self.gamma0_min) + (self.offset_max - self.offset_min)
                      + fast - self.gamma_dot_min * tau + self.slack_s)
            gap = abs(msg.gamma - own.predicted_gamma(msg.t))
            if gap > spread:
                return f"ξ {gap:.6g} s from ours, more than {spread:.6g} s"
        return ""


class _Sink:
    """File-like sink for ``mavlink2.MAVLink``: keeps the bytes of the last frame written."""

    def __init__(self) -> None:
        self.frame = b""

    def write(self, data: bytes) -> None:
        self.frame = bytes(data)


class GammaCodec:
    """Encode/decode GAMMA frames for one vehicle, with optional MAVLink 2 signing.

    key: 32-byte fleet secret or None; sign: sign outgoing frames (default: when a key is
    given); with a key, unsigned incoming frames are rejected. signing_timestamp: initial
    signing timestamp (units of 10 µs since 2015-01-01, must not go backwards across runs).
    """

    def __init__(
        self,
        vehicle_id: int,
        mission_id: int = 0,
        key: bytes | None = None,
        sign: bool | None = None,
        signing_timestamp: int = 0,
        link_id: int = 0,
    ) -> None:
        if not 1 <= vehicle_id <= 255:
            raise ValueError(f"vehicle_id must be in 1..255, got {vehicle_id}")
        if not 0 <= mission_id <= 255:
            raise ValueError(f"mission_id must be in 0..255, got {mission_id}")
        if key is not None and len(key) != 32:
            raise ValueError(f"key must be 32 bytes, got {len(key)}")
        if sign and key is None:
            raise ValueError("sign=True needs a key")
        if not 0 <= link_id <= 255:
            raise ValueError(f"link_id must be in 0..255, got {link_id}")
        self.vehicle_id = vehicle_id
        self.mission_id = mission_id
        self._sink = _Sink()
        self._mav = mavlink2.MAVLink(self._sink, srcSystem=vehicle_id, srcComponent=_COMPONENT_ID)
        self.key = key
        if key is not None:
            self._mav.signing.secret_key = bytes(key)
            self._mav.signing.sign_outgoing = True if sign is None else bool(sign)
            self._mav.signing.timestamp = int(signing_timestamp)
            self._mav.signing.link_id = link_id

    def encode(self, msg: GammaMessage) -> bytes:
        """One MAVLink 2 frame carrying ``msg`` (layout in the module docstring)."""
        if msg.vehicle_id != self.vehicle_id:
            raise ValueError(f"msg.vehicle_id {msg.vehicle_id} != codec's {self.vehicle_id}")
        time_usec = int(round(msg.t * 1e6))
        lead = msg.gamma - time_usec * 1e-6
        z = msg.mission_id * SEQ_MODULO + msg.seq
        self._mav.send(
            self._mav.debug_vect_encode(GAMMA_NAME.encode(), time_usec, lead, msg.gamma_dot, z)
        )
        return self._sink.frame

    def decode(self, datagram: bytes) -> GammaMessage:
        """Parse one datagram; raise ``PacketError`` with kind malformed / unsigned /
        forged / other. The mission id is returned, not checked (the transport does)."""
        if len(datagram) < 12 or datagram[0] not in (
            mavlink2.PROTOCOL_MARKER_V1,
            mavlink2.PROTOCOL_MARKER_V2,
        ):
            raise PacketError("malformed", "not a MAVLink frame")
        if self.key is None and datagram[0] == mavlink2.PROTOCOL_MARKER_V2 and not datagram[2]:
            sysid, time_usec, x, y, z = _unpack_gamma(datagram)
        else:  # signed (the signature is checked), v1 or with flags: pymavlink decodes it
            m = decode_frame(self._mav, datagram)
            if m.get_type() != "DEBUG_VECT" or m.name != GAMMA_NAME:
                raise PacketError("other", f"{m.get_type()} is not DEBUG_VECT {GAMMA_NAME!r}")
            sysid, time_usec, x, y, z = m.get_srcSystem(), m.time_usec, m.x, m.y, m.z
        z = float(z)
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            raise PacketError("malformed", "non-finite field")
        if z != math.floor(z) or not 0.0 <= z < 256 * SEQ_MODULO:
            raise PacketError("malformed", f"z = {z} is not a mission/sequence word")
        word = int(z)
        try:
            return GammaMessage(
                vehicle_id=sysid,
                mission_id=word // SEQ_MODULO,
                seq=word % SEQ_MODULO,
                t=time_usec * 1e-6,
                gamma=time_usec * 1e-6 + float(x),
                gamma_dot=float(y),
            )
        except ValueError as exc:
            raise PacketError("malformed", str(exc)) from None


_DEBUG_VECT = UnsignedFrames(mavlink2.MAVLink_debug_vect_message)
_GAMMA_NAME_FIELD = GAMMA_NAME.encode().ljust(10, b"\0")


def _unpack_gamma(frame: bytes) -> tuple[int, int, float, float, float]:
    """(sysid, time_usec, x, y, z) of an unsigned MAVLink 2 frame (no incompat flags)
    holding DEBUG_VECT "GAMMA" (`UnsignedFrames`: in a large fleet every agent hears every
    other at the loop rate). PacketError malformed / other."""
    time_usec, x, y, z, name = _DEBUG_VECT.unpack(frame)
    if name != _GAMMA_NAME_FIELD:
        raise PacketError("other", f"DEBUG_VECT {name.rstrip(bytes(1))!r} is not "
                          f"{GAMMA_NAME!r}")
    return frame[5], time_usec, x, y, z


def _recv_datagram(sock: socket.socket, counts: dict[str, int]
                   ) -> tuple[bytes, tuple[str, int]] | None:
    """The next datagram waiting at non-blocking ``sock`` and its source, None when none
    waits; errors an earlier send left on the socket are counted in send_errors."""
    while True:
        try:
            return sock.recvfrom(2048)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError:  # e.g. ICMP port unreachable reported for an earlier send
            counts["send_errors"] += 1


def signing_timestamp_from_unix(unix_s: float) -> int:
    """MAVLink 2 signing timestamp (10 µs units since 2015-01-01) for a Unix time (s)."""
    return max(0, int((unix_s - _SIGNING_EPOCH_UNIX_S) * 1e5))


def socket_drops(sock: socket.socket) -> int:
    """Datagrams the kernel dropped at ``sock`` since it opened, its full receive buffer
    among the reasons (Linux SO_MEMINFO, SK_MEMINFO_DROPS); 0 where unknown."""
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, 4 * _SK_MEMINFO_VARS)
    except OSError:
        return 0
    return struct.unpack(f"{_SK_MEMINFO_VARS}I", raw)[_SK_MEMINFO_DROPS]


class _PeerCounts:
    """Mutable per-peer counters and sequence state (internal)."""

    __slots__ = ("counts", "seen", "missing")

    def __init__(self) -> None:
        self.counts = dict.fromkeys((f.name for f in fields(PeerStats)), 0)
        self.seen: GammaMessage | None = None  # newest in sequence (kept past expiry)
        self.missing: dict[int, None] = {}  # recently skipped seqs, oldest first


Source = Hashable
"""Where a datagram came from as its carrier tells it: (host, port) for UDP, the key
expression for Zenoh; compared for equality only."""


class GammaEndpoint:
    """One agent's end of the γ exchange, whatever carries the frames: the sequence, the
    signing codec, the classification of what arrives (`ingest`), the neighbour table N_i
    and the counters. A carrier (`GammaTransport` over UDP, `coordination.zenoh_transport.
    ZenohGammaTransport` over Zenoh) adds only ``_open_io`` / ``_close_io`` / ``_emit`` /
    ``_read`` and ``_cycle_peers``; the frames and their classification are the same.

    vehicle_id / mission_id: our identity. now: mission clock (s). timeout_s: neighbour
    expiry and stale-packet age. key/sign: see ``GammaCodec``. peer_ids: the ids admitted
    (None = any). envelope: `GammaEnvelope` of the mission (None: values are not checked).
    max_rate_hz: the fastest a peer sends; a sequence number further ahead than that rate
    allows since its last report is implausible. rx_max_datagrams / rx_budget_s: receive
    work one ``receive_all`` may do (datagrams, real seconds; the first 2·peers + 8
    datagrams are read whatever the time, so a loaded machine still gets a cycle's traffic
    through); the rest waits for the next call. rx_drop_probability/seed: fault injection,
    drop incoming datagrams at random. wall_time: Unix time source, read once in ``open()``
    to seed the signing timestamp. The constructor does no I/O.
    """

    def __init__(
        self,
        vehicle_id: int,
        now: Callable[[], float],
        mission_id: int = 0,
        timeout_s: float = 0.5,
        key: bytes | None = None,
        sign: bool | None = None,
        rx_drop_probability: float = 0.0,
        seed: int | None = None,
        wall_time: Callable[[], float] = time.time,
        peer_ids: Iterable[int] | None = None,
        envelope: GammaEnvelope | None = None,
        max_rate_hz: float = 250.0,
        rx_max_datagrams: int = 256,
        rx_budget_s: float = 0.002,
    ) -> None:
        if not (np.isfinite(timeout_s) and timeout_s > 0.0):
            raise ValueError(f"timeout_s must be finite and > 0, got {timeout_s}")
        if not 0.0 <= rx_drop_probability <= 1.0:
            raise ValueError(f"rx_drop_probability must be in [0, 1], got {rx_drop_probability}")
        if not (np.isfinite(max_rate_hz) and max_rate_hz > 0.0):
            raise ValueError(f"max_rate_hz must be finite and > 0, got {max_rate_hz}")
        if rx_max_datagrams < 1 or not (np.isfinite(rx_budget_s) and rx_budget_s > 0.0):
            raise ValueError("rx_max_datagrams must be >= 1 and rx_budget_s finite and > 0")
        GammaCodec(vehicle_id, mission_id, key, sign)  # validate identity and key now
        self.vehicle_id = vehicle_id
        self.mission_id = mission_id
        self.now = now
        self.timeout_s = float(timeout_s)
        self.envelope = envelope
        self.max_rate_hz = float(max_rate_hz)
        self.rx_max_datagrams = int(rx_max_datagrams)
        self.rx_budget_s = float(rx_budget_s)
        self._key = key
        self._sign = sign
        self._rx_drop = rx_drop_probability
        self._rng = np.random.default_rng(seed)
        self._wall_time = wall_time
        self._codec: GammaCodec | None = None
        self._seq = 0
        self._own: GammaMessage | None = None
        self._table: dict[int, Neighbour] = {}
        self._oldest_received = math.inf  # ≤ every t_received in the table (`_expire`)
        self._peer_state: dict[int, _PeerCounts] = {}
        self._counts = dict.fromkeys(
            (f.name for f in fields(TransportStats) if f.name != "peers"), 0)
        self._ids = None if peer_ids is None else frozenset(int(i) for i in peer_ids)
        self._address_of: dict[int, Source] = {}  # id → where it must come from (bound)
        self._id_at: dict[Source, int | None] = {}  # a peer's source → its id (or unbound)

    # --- lifecycle ---------------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        return self._codec is not None

    def open(self) -> Self:
        """Open the carrier (socket, session); returns self."""
        if self.is_open:
            raise RuntimeError("transport is already open")
        codec = GammaCodec(
            self.vehicle_id,
            self.mission_id,
            self._key,
            self._sign,
            signing_timestamp_from_unix(self._wall_time()),
            link_id=self.vehicle_id,
        )
        self._open_io()
        self._codec = codec
        return self

    def close(self) -> None:
        if self.is_open:
            self._close_io()
            self._codec = None

    def __enter__(self) -> Self:
        return self.open() if not self.is_open else self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _require_open(self) -> GammaCodec:
        if self._codec is None:
            raise RuntimeError("transport is not open")
        return self._codec

    # --- what a carrier provides --------------------------------------------------------

    def _open_io(self) -> None:
        raise NotImplementedError

    def _close_io(self) -> None:
        raise NotImplementedError

    def _emit(self, frame: bytes) -> None:
        """Send one frame to every peer, counting sent / send_errors."""
        raise NotImplementedError

    def _read(self) -> Any:
        """The next item waiting, None when nothing waits: for a datagram carrier the
        frame and where it came from (`_take` classifies it)."""
        raise NotImplementedError

    def _cycle_peers(self) -> int:
        """How many peers one cycle of traffic comes from (sizes the rx floor)."""
        raise NotImplementedError

    def _after_receive(self) -> None:
        """Update carrier counters (e.g. overflow) after a ``receive_all``."""

    # --- traffic -----------------------------------------------------------------------

    def send(self, gamma: float, gamma_dot: float, t: float | None = None) -> GammaMessage:
        """Send (γ, γ̇) stamped with t (default now()) to every peer; returns the message."""
        codec = self._require_open()
        msg = GammaMessage(
            self.vehicle_id,
            self.mission_id,
            self._seq,
            self.now() if t is None else t,
            gamma,
            gamma_dot,
        )
        frame = codec.encode(msg)
        self._seq = (self._seq + 1) % SEQ_MODULO
        self._own = msg
        self._emit(frame)
        return msg

    def receive_all(self) -> list[GammaMessage]:
        """Read what arrived without blocking — at most ``rx_max_datagrams`` datagrams and
        ``rx_budget_s`` of real time, the rest waits for the next call — and return the
        messages accepted, oldest first."""
        self._require_open()
        accepted: list[GammaMessage] = []
        t_end = time.perf_counter() + self.rx_budget_s
        floor = 2 * self._cycle_peers() + 8  # a cycle's worth of the peers' traffic, always
        for k in range(self.rx_max_datagrams):
            item = self._read()
            if item is None:
                break
            msg = self._take(item)
            if msg is not None:
                accepted.append(msg)
            if k >= floor and time.perf_counter() >= t_end:
                self._counts["budget_spent"] += 1
                break
        else:
            self._counts["budget_spent"] += 1
        self._after_receive()
        return accepted

    def _take(self, item: Any) -> GammaMessage | None:
        """Classify one item ``_read`` returned: a (datagram, source) pair here."""
        return self.ingest(*item)

    def _dropped(self) -> bool:
        """Count one more arrival; True (counted) when fault injection drops it."""
        self._counts["received"] += 1
        if self._rx_drop > 0.0 and self._rng.random() < self._rx_drop:
            self._counts["dropped_injected"] += 1
            return True
        return False

    def ingest(self, datagram: bytes, source: Source | None = None) -> GammaMessage | None:
        """Classify one datagram from ``source`` (None: not checked), update the neighbour
        table; the accepted message or None."""
        codec = self._require_open()
        c = self._counts
        if self._dropped():
            return None
        if not self._id_at:
            source = None  # who sent it cannot be told (a group) or not checked (no peers)
        elif source is not None and source not in self._id_at:
            c["spoofed"] += 1  # not from any peer's address: not even decoded
            return None
        try:
            msg = codec.decode(datagram)
        except PacketError as exc:
            c[exc.kind] += 1
            return None
        return self._admit(msg, source)

    def _admit(self, msg: GammaMessage, source: Source | None) -> GammaMessage | None:
        """Classify one decoded report from ``source`` (None: not checked; else one
        ``ingest`` found among the peers') — ours, another mission's, not a mission peer's,
        spoofed, out of sequence, stale, implausible — and update the neighbour table; the
        accepted message or None. A `GammaHub`'s endpoints take what the hub decoded here."""
        c = self._counts
        vid = msg.vehicle_id
        if vid == self.vehicle_id:
            c["own"] += 1
            return None
        if msg.mission_id != self.mission_id:
            c["wrong_mission"] += 1
            return None
        if self._ids is not None and vid not in self._ids:
            c["spoofed"] += 1
            return None
        peer = self._peer_state.get(vid)
        if peer is None:
            peer = self._peer_state[vid] = _PeerCounts()
        pc = peer.counts
        if source is not None and (self._address_of.get(vid, source) != source
                                   or self._id_at[source] not in (None, vid)):
            c["spoofed"] += 1
            pc["spoofed"] += 1
            return None
        verdict = self._sequence(peer, msg)  # before the rest: a rejected report is no loss
        now = self.now()
        if not verdict and abs(now - msg.t) > self.timeout_s:
            verdict = "stale"
        if not verdict and self.envelope is not None:
            verdict = "implausible" if self.envelope.check(msg, self._own) else ""
        if verdict:
            c[verdict] += 1
            if verdict in pc:
                pc[verdict] += 1
            return None
        self._expire(now)
        if source is not None and self._id_at[source] is None:
            self._id_at[source] = vid  # a listed address: this id's, from now on
            self._address_of[vid] = source
        self._table[vid] = Neighbour(msg, now)
        if now < self._oldest_received:
            self._oldest_received = now
        c["accepted"] += 1
        pc["accepted"] += 1
        return msg

    def _sequence(self, peer: _PeerCounts, msg: GammaMessage) -> str:
        """"" if ``msg`` continues the peer's sequence (it becomes the newest seen; skipped
        numbers are gaps), else the counter it belongs to: duplicate, out_of_order (counted
        late too if it fills a gap), implausible (a jump faster than the sender's rate)."""
        last = peer.seen
        # Long silence (beyond what half the sequence space covers at max rate): new stream.
        if last is None or msg.t - last.t > (SEQ_MODULO // 2 - 2) / self.max_rate_hz:
            peer.missing.clear()
            peer.seen = msg
            return ""
        ahead = (msg.seq - last.seq) % SEQ_MODULO
        if ahead == 0:
            return "duplicate"
        if ahead >= SEQ_MODULO // 2:
            if msg.seq in peer.missing:
                del peer.missing[msg.seq]
                self._counts["late"] += 1
                peer.counts["late"] += 1
            return "out_of_order"
        if ahead > self.max_rate_hz * max(msg.t - last.t, 0.0) + 2:
            return "implausible"  # more reports than the sender can have sent since
        skipped = ahead - 1
        if skipped:
            self._counts["gaps"] += skipped
            peer.counts["gaps"] += skipped
            keep = int(self.timeout_s * self.max_rate_hz) + 8  # later ones would be stale
            for k in range(max(1, ahead - keep), ahead):
                peer.missing[(last.seq + k) % SEQ_MODULO] = None
            while len(peer.missing) > keep:
                del peer.missing[next(iter(peer.missing))]
        peer.seen = msg
        return ""

    def _expire(self, now: float) -> None:
        # Called for every accepted report: the table is scanned only once its oldest entry
        # may have expired (entries are replaced by newer ones, so the oldest arrival known
        # at the last scan bounds them all until then) — not n² age checks a cycle.
        if now - self._oldest_received <= self.timeout_s:
            return
        for vid in [v for v, nb in self._table.items() if nb.age(now) > self.timeout_s]:
            del self._table[vid]
            self._counts["expired"] += 1
        self._oldest_received = min((nb.t_received for nb in self._table.values()),
                                    default=math.inf)

    def neighbours(self) -> dict[int, Neighbour]:
        """Neighbours heard within timeout_s (N_i), by vehicle id; expired ones are dropped."""
        self._expire(self.now())
        return dict(self._table)

    def poll(self) -> dict[int, Neighbour]:
        """``receive_all()`` then ``neighbours()``: what the agent loop calls each cycle."""
        self.receive_all()
        return self.neighbours()

    @property
    def stats(self) -> TransportStats:
        peers = {vid: PeerStats(**p.counts) for vid, p in sorted(self._peer_state.items())}
        return TransportStats(**self._counts, peers=peers)

    @property
    def lost(self) -> int:
        """`stats.lost` without building every peer's stats (a live view reads it often)."""
        return self._counts["gaps"] - self._counts["late"]

class GammaTransport(GammaEndpoint):
    """One agent's UDP endpoint for γ: ``send`` to peers, ``poll`` for fresh neighbours.

    bind: local (host, port), port 0 = ephemeral; host must be loopback unless you know
    why. peers: the mission's peers for unicast, either {vehicle id: (host, port)} (each id
    admitted from its own address only) or a (host, port) list (each id is then bound to
    the first of these addresses it is heard from); peer_ids: the ids admitted (default:
    the keys of a peers mapping; None = any). A datagram from an address that is no
    peer's, or with an id that is not admitted, is ``spoofed``. group: (address, port)
    instead of bind/peers, a multicast group (e.g. 239.255.0.1) or 127.255.255.255 — every
    member hears every other; port 0 lets the first member pick one (read it from
    ``address``) for the others; members share one source port, so a group tells peers
    apart by id (and signature) only. The other arguments are `GammaEndpoint`'s. The
    constructor does no I/O; ``open()`` creates the non-blocking socket.
    """

    def __init__(
        self,
        vehicle_id: int,
        now: Callable[[], float],
        mission_id: int = 0,
        bind: tuple[str, int] = ("127.0.0.1", 0),
        peers: Sequence[tuple[str, int]] | Mapping[int, tuple[str, int]] = (),
        group: tuple[str, int] | None = None,
        **kwargs: Any,
    ) -> None:
        if group is not None:
            if peers:
                raise ValueError("give either peers (unicast) or group, not both")
            try:
                ip = ipaddress.IPv4Address(group[0])
            except (ipaddress.AddressValueError, IndexError, TypeError) as exc:
                raise ValueError(f"group address {group!r} is not an IPv4 address") from exc
            if not (ip.is_multicast or str(ip) == "127.255.255.255"):
                raise ValueError(f"group address {group[0]} must be multicast or 127.255.255.255")
        super().__init__(vehicle_id, now, mission_id, **kwargs)
        self._bind = bind
        self._group = group
        self._sock: socket.socket | None = None
        self._peers: list[tuple[str, int]] = []
        if peers:
            self.set_peers(peers)

    def _open_io(self) -> None:
        """Create and bind the non-blocking UDP socket."""
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if self._group is None:
                sock.bind(self._bind)  # exclusively: no SO_REUSEADDR
            else:
                address, port = self._group
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                sock.bind((address, port))
                if ipaddress.IPv4Address(address).is_multicast:
                    loopback = socket.inet_aton("127.0.0.1")
                    membership = socket.inet_aton(address) + loopback
                    sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
                    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, loopback)
                    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
                    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
                else:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
                self._peers = [sock.getsockname()]
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        self._sock = sock

    def _close_io(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port) — the address peers must send to."""
        if self._sock is None:
            raise RuntimeError("transport is not open")
        return self._sock.getsockname()

    def set_peers(self, peers: Sequence[tuple[str, int]] | Mapping[int, tuple[str, int]]
                  ) -> None:
        """Replace the unicast peers (e.g. once every endpoint knows its port): a mapping
        id → (host, port) admits each id from its address only (and those ids only, unless
        ``peer_ids`` says otherwise); a list binds each id to the first address of it it is
        heard from. Host names are resolved now."""
        if self._group is not None:
            raise ValueError("a group transport sends to its group, not to peers")
        if isinstance(peers, Mapping):
            by_id: dict[int, tuple[str, int]] | None = dict(peers)
            addresses = list(peers.values())
        else:
            by_id, addresses = None, list(peers)
        resolved = [(socket.gethostbyname(h), int(p)) for h, p in addresses]
        self._peers = resolved
        if by_id is not None:
            self._address_of = dict(zip(by_id, resolved, strict=True))
            self._id_at = {a: vid for vid, a in self._address_of.items()}
            if self._ids is None:
                self._ids = frozenset(by_id)
        else:
            self._address_of = {}
            self._id_at = dict.fromkeys(resolved)

    def _emit(self, frame: bytes) -> None:
        assert self._sock is not None
        for peer in self._peers:
            try:
                self._sock.sendto(frame, peer)
                self._counts["sent"] += 1
            except OSError:
                self._counts["send_errors"] += 1

    def _read(self) -> tuple[bytes, Source | None] | None:
        assert self._sock is not None
        return _recv_datagram(self._sock, self._counts)

    def _cycle_peers(self) -> int:
        return len(self._peers)

    def _after_receive(self) -> None:
        assert self._sock is not None
        self._counts["overflow"] = socket_drops(self._sock)


class GammaHub:
    """The γ exchange of every agent one process flies, over one UDP socket.

    Unicast between n agents is n(n − 1) datagrams a cycle, each received, decoded and
    classified by its receiver: at 32 agents and 50 Hz about 50 000 sendto and as many
    decodes a second, more than two cores hold. A hub serves the agents of its process
    (`endpoint`, one `HubEndpoint` each): a report one of them sends is handed to the
    others in memory (no frame, no decode) and sent once, as one frame in one datagram
    like `GammaTransport`'s, to each remote hub; a frame from a remote hub is decoded
    once — its signature checked once — and handed to every local endpoint. Each endpoint
    keeps its own sequence, plausibility (envelope), neighbour table and counters
    (`GammaEndpoint`); the hub keeps only what it rejected before any endpoint saw it.

    Peers (`set_peers`): the mission's γ addresses by vehicle id, every id of a process
    at its hub's address (ours among them). As for `GammaTransport`, a datagram from an
    address that is no remote hub's is ``spoofed`` (not decoded), and so is a frame whose
    id is not one that hub carries; malformed, unsigned, forged (MAVLink 2 signing with
    the mission key), other, wrong_mission are counted here too (`stats`: a
    `TransportStats` whose sent / received count datagrams). bind: local (host, port),
    loopback unless you know why. inbox_frames: reports an endpoint holds for its next
    poll; more are dropped and counted in its ``overflow`` (a full socket's drop).
    rx_max_datagrams: datagrams one `pump` reads (the rest wait for the next one). The
    constructor does no I/O; ``open()`` binds the non-blocking socket.
    """

    def __init__(self, mission_id: int = 0, bind: tuple[str, int] = ("127.0.0.1", 0), *,
                 key: bytes | None = None, sign: bool | None = None,
                 wall_time: Callable[[], float] = time.time, inbox_frames: int = 512,
                 rx_max_datagrams: int = 512) -> None:
        if inbox_frames < 1 or rx_max_datagrams < 1:
            raise ValueError("inbox_frames and rx_max_datagrams must be >= 1")
        GammaCodec(1, mission_id, key, sign)  # validate mission id and key now
        self.mission_id = mission_id
        self.key = key
        self.sign = sign
        self.wall_time = wall_time
        self.inbox_frames = int(inbox_frames)
        self.rx_max_datagrams = int(rx_max_datagrams)
        self._bind = bind
        self._sock: socket.socket | None = None
        self._codec: GammaCodec | None = None  # decodes (and checks) only: id 1 unused
        self._local: dict[int, HubEndpoint] = {}
        self._remote: dict[tuple[str, int], frozenset[int]] = {}  # hub address → its ids
        self._fanout = 0  # agents the remote hubs carry
        self._ids: frozenset[int] | None = None  # the mission's ids (set_peers)
        self._counts = dict.fromkeys(
            (f.name for f in fields(TransportStats) if f.name != "peers"), 0)

    def open(self) -> Self:
        if self._sock is not None:
            raise RuntimeError("hub is already open")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(self._bind)  # exclusively: no SO_REUSEADDR
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        self._codec = GammaCodec(1, self.mission_id, self.key, sign=False if self.key else None)
        self._sock = sock
        return self

    def close(self) -> None:
        """Close the socket (the endpoints still attached can no longer send or poll)."""
        if self._sock is not None:
            self._counts["overflow"] = socket_drops(self._sock)
            self._sock.close()
            self._sock = None

    def __enter__(self) -> Self:
        return self.open() if self._sock is None else self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port): every local agent's γ address for its peers."""
        if self._sock is None:
            raise RuntimeError("hub is not open")
        return self._sock.getsockname()

    def endpoint(self, vehicle_id: int, now: Callable[[], float], **kwargs: Any
                 ) -> HubEndpoint:
        """A local agent's endpoint (not open yet): the hub's mission id, key and wall
        time, the other arguments `GammaEndpoint`'s (timeout_s, envelope, …)."""
        return HubEndpoint(self, vehicle_id, now, **kwargs)

    def set_peers(self, addresses: Mapping[int, tuple[str, int]]) -> None:
        """The mission's γ addresses, id → (host, port), this hub's agents at its own
        address: the remote hubs (address-locked to their ids), and every local
        endpoint's peers (the mission's ids but its own). Host names are resolved now."""
        own = self.address
        remote: dict[tuple[str, int], set[int]] = {}
        for vid, (host, port) in addresses.items():
            a = (socket.gethostbyname(host), int(port))
            if a != own:
                if vid in self._local:
                    raise ValueError(f"vehicle {vid} is served here, not at {a}")
                remote.setdefault(a, set()).add(int(vid))
        self._remote = {a: frozenset(ids) for a, ids in remote.items()}
        self._fanout = sum(len(ids) for ids in self._remote.values())
        self._ids = frozenset(int(v) for v in addresses)
        for ep in self._local.values():
            ep.set_mission_ids(self._ids)

    def _attach(self, ep: HubEndpoint) -> None:
        if self._sock is None:
            raise RuntimeError("hub is not open")
        if ep.vehicle_id in self._local:
            raise ValueError(f"vehicle {ep.vehicle_id} already has an endpoint on this hub")
        if any(ep.vehicle_id in ids for ids in self._remote.values()):
            raise ValueError(f"vehicle {ep.vehicle_id} is served by a remote hub")
        self._local[ep.vehicle_id] = ep
        if self._ids is not None:
            ep.set_mission_ids(self._ids)

    def _detach(self, ep: HubEndpoint) -> None:
        if self._local.get(ep.vehicle_id) is ep:
            del self._local[ep.vehicle_id]

    def _publish(self, sender: HubEndpoint, msg: GammaMessage, frame: bytes) -> None:
        """``sender``'s report to every other local endpoint (in memory) and its frame to
        every remote hub; the sender counts a report per peer reached as sent."""
        sock = self._sock
        if sock is None:
            raise RuntimeError("hub is not open")
        reached = 0
        for ep in self._local.values():
            if ep is not sender:
                ep._deliver(msg)
                reached += 1
        counts = sender._counts
        for a, ids in self._remote.items():
            try:
                sock.sendto(frame, a)
                self._counts["sent"] += 1
                reached += len(ids)
            except OSError:
                self._counts["send_errors"] += 1
                counts["send_errors"] += 1
        counts["sent"] += reached

    def pump(self) -> int:
        """Read what the remote hubs sent (at most ``rx_max_datagrams`` datagrams), decode
        each frame once and hand it to every local endpoint; returns the frames handed."""
        sock, codec = self._sock, self._codec
        if sock is None or codec is None:
            raise RuntimeError("hub is not open")
        c = self._counts
        handed = 0
        for _ in range(self.rx_max_datagrams):
            item = _recv_datagram(sock, c)
            if item is None:
                break
            datagram, source = item
            c["received"] += 1
            ids = self._remote.get(source)
            if ids is None:
                c["spoofed"] += 1  # not from a remote hub's address: not even decoded
                continue
            try:
                msg = codec.decode(datagram)
            except PacketError as exc:
                c[exc.kind] += 1
                continue
            if msg.mission_id != self.mission_id:
                c["wrong_mission"] += 1
                continue
            if msg.vehicle_id not in ids:
                c["spoofed"] += 1  # an id that hub does not carry
                continue
            c["accepted"] += 1
            for ep in self._local.values():
                ep._deliver(msg)
            handed += 1
        else:
            c["budget_spent"] += 1
        return handed

    @property
    def stats(self) -> TransportStats:
        """What the hub counted: datagrams sent / received, those it rejected before any
        endpoint saw them, the frames it handed on (accepted), socket drops (overflow)."""
        if self._sock is not None:
            self._counts["overflow"] = socket_drops(self._sock)
        return TransportStats(**self._counts, peers={})


class HubEndpoint(GammaEndpoint):
    """One agent's γ endpoint on a `GammaHub` (made by `GammaHub.endpoint`): ``send``
    hands the report to the hub, ``poll`` pumps the hub and takes the reports it holds,
    each classified by `GammaEndpoint` as a datagram a `GammaTransport` receives is (with
    its source already checked by the hub). ``open()`` attaches it to the open hub,
    ``close()`` detaches it."""

    def __init__(self, hub: GammaHub, vehicle_id: int, now: Callable[[], float],
                 **kwargs: Any) -> None:
        super().__init__(vehicle_id, now, hub.mission_id, key=hub.key, sign=hub.sign,
                         wall_time=hub.wall_time, **kwargs)
        self.hub = hub
        self._inbox: deque[GammaMessage] = deque()
        self._explicit_ids = self._ids is not None

    def set_mission_ids(self, ids: Iterable[int]) -> None:
        """Admit the mission's ids but ours (unless peer_ids was given)."""
        if not self._explicit_ids:
            self._ids = frozenset(ids) - {self.vehicle_id}

    def _open_io(self) -> None:
        self._inbox.clear()
        self.hub._attach(self)

    def _close_io(self) -> None:
        self.hub._detach(self)
        self._inbox.clear()

    def _deliver(self, msg: GammaMessage) -> None:
        if len(self._inbox) >= self.hub.inbox_frames:
            self._counts["overflow"] += 1
        else:
            self._inbox.append(msg)

    def _emit(self, frame: bytes) -> None:
        assert self._own is not None
        self.hub._publish(self, self._own, frame)

    def receive_all(self) -> list[GammaMessage]:
        self._require_open()
        self.hub.pump()
        return super().receive_all()

    def _read(self) -> GammaMessage | None:
        return self._inbox.popleft() if self._inbox else None

    def _take(self, item: Any) -> GammaMessage | None:
        if self._dropped():
            return None
        return self._admit(item, None)

    def _cycle_peers(self) -> int:
        return len(self._ids) if self._ids is not None else len(self.hub._local) - 1
