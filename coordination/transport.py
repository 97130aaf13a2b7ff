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
import socket
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

GAMMA_NAME = "GAMMA"
SEQ_MODULO = 1 << 16
_SIGNING_EPOCH_UNIX_S = 1420070400.0  # 2015-01-01T00:00:00Z, MAVLink signing timestamp origin
_COMPONENT_ID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER


class PacketError(ValueError):
    """A datagram that is not an acceptable GAMMA frame; ``kind`` names the counter."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind} packet: {detail}")
        self.kind = kind


def decode_frame(mav: mavlink2.MAVLink, frame: bytes | bytearray):
    """Decode one whole MAVLink frame with ``mav``; raise ``PacketError`` of kind unsigned
    (``mav`` has a key and the frame is not signed — no message is exempt), forged (bad
    signature or a replayed signing timestamp) or malformed (header, length, CRC, fields).

    pymavlink records a stream's signing timestamp before it checks the signature, so a
    forged frame claiming a far-future timestamp would lock the real sender out; it is put
    back when the signature fails. Shared by the γ transport and ``offboard.link``."""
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
    except mavlink2.MAVError as exc:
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
        if not (np.isfinite(self.t) and self.t >= 0.0):
            raise ValueError(f"t must be finite and >= 0, got {self.t}")
        for name in ("gamma", "gamma_dot"):
            if not np.isfinite(getattr(self, name)):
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
class TransportStats:
    """Counters since ``open()``; every received datagram lands in exactly one of
    accepted, stale, duplicate, out_of_order, wrong_mission, malformed, unsigned, forged,
    other (valid MAVLink but not GAMMA), own (our own multicast echo), dropped_injected."""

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
    gaps: int = 0
    expired: int = 0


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
        m = decode_frame(self._mav, datagram)
        if m.get_type() != "DEBUG_VECT" or m.name != GAMMA_NAME:
            raise PacketError("other", f"{m.get_type()} is not DEBUG_VECT {GAMMA_NAME!r}")
        z = float(m.z)
        if not (np.isfinite(m.x) and np.isfinite(m.y) and np.isfinite(z)):
            raise PacketError("malformed", "non-finite field")
        if z != np.floor(z) or not 0.0 <= z < 256 * SEQ_MODULO:
            raise PacketError("malformed", f"z = {z} is not a mission/sequence word")
        word = int(z)
        sysid = m.get_srcSystem()
        try:
            return GammaMessage(
                vehicle_id=sysid,
                mission_id=word // SEQ_MODULO,
                seq=word % SEQ_MODULO,
                t=m.time_usec * 1e-6,
                gamma=m.time_usec * 1e-6 + float(m.x),
                gamma_dot=float(m.y),
            )
        except ValueError as exc:
            raise PacketError("malformed", str(exc)) from None


def signing_timestamp_from_unix(unix_s: float) -> int:
    """MAVLink 2 signing timestamp (10 µs units since 2015-01-01) for a Unix time (s)."""
    return max(0, int((unix_s - _SIGNING_EPOCH_UNIX_S) * 1e5))


class GammaTransport:
    """One agent's UDP endpoint for γ: ``send`` to peers, ``poll`` for fresh neighbours.

    vehicle_id / mission_id: our identity. bind: local (host, port), port 0 = ephemeral;
    host must be loopback unless you know why. peers: (host, port) list for unicast;
    group: (address, port) instead of bind/peers, a multicast group (e.g. 239.255.0.1) or
    127.255.255.255 — every member hears every other; port 0 lets the first member pick
    one (read it from ``address``) for the others. now: mission clock (s).
    timeout_s: neighbour expiry and stale-packet age. key/sign: see ``GammaCodec``.
    rx_drop_probability/seed: fault injection, drop incoming datagrams at random.
    wall_time: Unix time source, read once in ``open()`` to seed the signing timestamp.
    The constructor does no I/O; ``open()`` creates the non-blocking socket.
    """

    def __init__(
        self,
        vehicle_id: int,
        now: Callable[[], float],
        mission_id: int = 0,
        bind: tuple[str, int] = ("127.0.0.1", 0),
        peers: Sequence[tuple[str, int]] = (),
        group: tuple[str, int] | None = None,
        timeout_s: float = 0.5,
        key: bytes | None = None,
        sign: bool | None = None,
        rx_drop_probability: float = 0.0,
        seed: int | None = None,
        wall_time: Callable[[], float] = time.time,
    ) -> None:
        if not (np.isfinite(timeout_s) and timeout_s > 0.0):
            raise ValueError(f"timeout_s must be finite and > 0, got {timeout_s}")
        if not 0.0 <= rx_drop_probability <= 1.0:
            raise ValueError(f"rx_drop_probability must be in [0, 1], got {rx_drop_probability}")
        if group is not None:
            if peers:
                raise ValueError("give either peers (unicast) or group, not both")
            try:
                ip = ipaddress.IPv4Address(group[0])
            except (ipaddress.AddressValueError, IndexError, TypeError) as exc:
                raise ValueError(f"group address {group!r} is not an IPv4 address") from exc
            if not (ip.is_multicast or str(ip) == "127.255.255.255"):
                raise ValueError(f"group address {group[0]} must be multicast or 127.255.255.255")
        GammaCodec(vehicle_id, mission_id, key, sign)  # validate identity and key now
        self.vehicle_id = vehicle_id
        self.mission_id = mission_id
        self.now = now
        self.timeout_s = float(timeout_s)
        self._bind = bind
        self._group = group
        self._peers: list[tuple[str, int]] = list(peers)
        self._key = key
        self._sign = sign
        self._rx_drop = rx_drop_probability
        self._rng = np.random.default_rng(seed)
        self._wall_time = wall_time
        self._sock: socket.socket | None = None
        self._codec: GammaCodec | None = None
        self._seq = 0
        self._table: dict[int, Neighbour] = {}
        self._counts = dict.fromkeys((f.name for f in fields(TransportStats)), 0)

    # --- lifecycle ---------------------------------------------------------------------

    def open(self) -> GammaTransport:
        """Create and bind the non-blocking UDP socket; returns self."""
        if self._sock is not None:
            raise RuntimeError("transport is already open")
        self._codec = GammaCodec(
            self.vehicle_id,
            self.mission_id,
            self._key,
            self._sign,
            signing_timestamp_from_unix(self._wall_time()),
            link_id=self.vehicle_id,
        )
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if self._group is None:
                sock.bind(self._bind)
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
        return self

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> GammaTransport:
        return self.open() if self._sock is None else self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port) — the address peers must send to."""
        if self._sock is None:
            raise RuntimeError("transport is not open")
        return self._sock.getsockname()

    def set_peers(self, peers: Sequence[tuple[str, int]]) -> None:
        """Replace the unicast peer list (e.g. once every endpoint knows its port)."""
        if self._group is not None:
            raise ValueError("a group transport sends to its group, not to peers")
        self._peers = list(peers)

    # --- traffic -----------------------------------------------------------------------

    def send(self, gamma: float, gamma_dot: float, t: float | None = None) -> GammaMessage:
        """Send (γ, γ̇) stamped with t (default now()) to every peer; returns the message."""
        if self._sock is None or self._codec is None:
            raise RuntimeError("transport is not open")
        msg = GammaMessage(
            self.vehicle_id,
            self.mission_id,
            self._seq,
            self.now() if t is None else t,
            gamma,
            gamma_dot,
        )
        frame = self._codec.encode(msg)
        self._seq = (self._seq + 1) % SEQ_MODULO
        for peer in self._peers:
            try:
                self._sock.sendto(frame, peer)
                self._counts["sent"] += 1
            except OSError:
                self._counts["send_errors"] += 1
        return msg

    def receive_all(self, max_datagrams: int = 100_000) -> list[GammaMessage]:
        """Drain the socket without blocking; return the messages accepted, oldest first."""
        if self._sock is None:
            raise RuntimeError("transport is not open")
        accepted: list[GammaMessage] = []
        for _ in range(max_datagrams):
            try:
                datagram = self._sock.recv(2048)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable reported for an earlier send
                self._counts["send_errors"] += 1
                continue
            msg = self.ingest(datagram)
            if msg is not None:
                accepted.append(msg)
        return accepted

    def ingest(self, datagram: bytes) -> GammaMessage | None:
        """Classify one datagram, update the neighbour table; the accepted message or None."""
        assert self._codec is not None
        self._counts["received"] += 1
        if self._rx_drop > 0.0 and self._rng.random() < self._rx_drop:
            self._counts["dropped_injected"] += 1
            return None
        try:
            msg = self._codec.decode(datagram)
        except PacketError as exc:
            self._counts[exc.kind] += 1
            return None
        now = self.now()
        if msg.vehicle_id == self.vehicle_id:
            self._counts["own"] += 1
            return None
        if msg.mission_id != self.mission_id:
            self._counts["wrong_mission"] += 1
            return None
        if abs(now - msg.t) > self.timeout_s:
            self._counts["stale"] += 1
            return None
        self._expire(now)
        previous = self._table.get(msg.vehicle_id)
        if previous is not None:
            ahead = (msg.seq - previous.message.seq) % SEQ_MODULO
            if ahead == 0:
                self._counts["duplicate"] += 1
                return None
            if ahead >= SEQ_MODULO // 2:
                self._counts["out_of_order"] += 1
                return None
            self._counts["gaps"] += ahead - 1
        self._table[msg.vehicle_id] = Neighbour(msg, now)
        self._counts["accepted"] += 1
        return msg

    def _expire(self, now: float) -> None:
        for vid in [v for v, nb in self._table.items() if nb.age(now) > self.timeout_s]:
            del self._table[vid]
            self._counts["expired"] += 1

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
        return TransportStats(**self._counts)
