"""Agreeing on the fleet's time without trusting wall clocks: MAVLink TIMESYNC between each
agent and one clock server (the ground-station host, `coopmav clock-server`) over UDP.

The mission clock of every agent is Unix time minus a shared epoch (`offboard.clock.
EpochClock`); agents on separate hosts agree only as well as their Unix clocks do. Each agent
therefore measures the offset θ of the server's Unix clock from its own and runs its
mission clock on its Unix time + θ, so the fleet shares the server's time base.

Wire (MAVLink 2 TIMESYNC, common dialect, the exchange PX4 answers in
``src/modules/mavlink/mavlink_timesync.cpp``): the client sends tc1 = 0, ts1 = t1 (its Unix
time, ns); the server replies tc1 = t_s (its Unix time as it answers, ns), ts1 = t1. The
client receives the reply at t4 and takes

    θ = t_s − (t1 + t4) / 2,   δ = t4 − t1   (round trip),

and, since t_s − θ_true lies in [t1, t4] for any split of the delays, |θ − θ_true| ≤ δ / 2.
Of n exchanges the one with the smallest δ is kept (NTP's clock filter, RFC 5905 §10): its
δ / 2 is the error bound `ClockOffset.error_bound_s`. With the mission key both directions
are MAVLink 2 signed; the server answers only valid frames and counts the rest.
"""

from __future__ import annotations

import math
import selectors
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from coordination.transport import PacketError, decode_frame, signing_timestamp_from_unix

_SERVER_SYSID = 255  # a ground station's system id
_COMPONENT_ID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER


class ClockSyncError(RuntimeError):
    """The clock server could not be measured (no valid reply in time)."""


@dataclass(frozen=True)
class ClockOffset:
    """θ (s) to add to this host's Unix time to read the server's, its error bound (s, half
    the smallest round trip), the exchanges that were answered, and the server address."""

    offset_s: float
    error_bound_s: float
    samples: int
    server: tuple[str, int]

    def line(self) -> str:
        return (f"clock offset to {self.server[0]}:{self.server[1]}: {self.offset_s:+.4f} s "
                f"(±{self.error_bound_s * 1e3:.2f} ms, best of {self.samples} exchanges)")


def estimate_offset(exchanges: Sequence[tuple[int, int, int]]) -> tuple[float, float]:
    """(θ, error bound) in s from exchanges (t1, t_s, t4) in ns (module docstring): the
    exchange with the smallest round trip. Raises ValueError for none or a negative trip."""
    if not exchanges:
        raise ValueError("estimate_offset: no exchanges")
    t1, ts, t4 = min(exchanges, key=lambda e: e[2] - e[0])
    if t4 < t1:
        raise ValueError(f"estimate_offset: reply before request (t1 {t1}, t4 {t4} ns)")
    return (ts - (t1 + t4) / 2) * 1e-9, (t4 - t1) * 0.5e-9


class _Sink:
    def __init__(self) -> None:
        self.frame = b""

    def write(self, data: bytes) -> None:
        self.frame = bytes(data)


def _codec(sysid: int, key: bytes | None, unix_time: Callable[[], float]):
    """A MAVLink 2 codec writing into a sink (signing with `key` when given)."""
    sink = _Sink()
    mav = mavlink2.MAVLink(sink, srcSystem=sysid, srcComponent=_COMPONENT_ID)
    if key is not None:
        mav.signing.secret_key = bytes(key)
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = signing_timestamp_from_unix(unix_time())
    return mav, sink


class ClockServer:
    """Answers TIMESYNC requests with this host's Unix time (`unix_time_ns`), on a UDP socket
    bound to `bind` (127.0.0.1 by default; a companion network needs the LAN address), in a
    daemon thread. `answered` counts replies, `rejected` requests that were malformed,
    unsigned or forged (with a key), or not TIMESYNC requests."""

    def __init__(self, bind: tuple[str, int] = ("127.0.0.1", 0), key: bytes | None = None,
                 unix_time_ns: Callable[[], int] = time.time_ns) -> None:
        self.bind = bind
        self.unix_time_ns = unix_time_ns
        self.answered = 0
        self.rejected = 0
        self._mav, self._sink = _codec(_SERVER_SYSID, key, lambda: unix_time_ns() * 1e-9)
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def address(self) -> tuple[str, int]:
        if self._sock is None:
            raise RuntimeError("ClockServer is not started")
        return self._sock.getsockname()

    def start(self) -> ClockServer:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(self.bind)
        except OSError:
            sock.close()
            raise
        self._sock = sock
        self._thread = threading.Thread(target=self._run, name="clock-server", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        sock = self._sock
        if sock is None:
            return
        with selectors.DefaultSelector() as sel:
            sel.register(sock, selectors.EVENT_READ)
            while not self._stop.is_set():
                if not sel.select(0.1):
                    continue
                try:
                    data, addr = sock.recvfrom(2048)
                except OSError:
                    continue
                reply = self.answer(data)
                if reply is not None:
                    try:
                        sock.sendto(reply, addr)
                    except OSError:
                        continue

    def answer(self, datagram: bytes) -> bytes | None:
        """The reply frame to one request datagram, or None (counted as rejected)."""
        try:
            msg = decode_frame(self._mav, datagram)
        except PacketError:
            self.rejected += 1
            return None
        if msg.get_type() != "TIMESYNC" or msg.tc1 != 0:
            self.rejected += 1
            return None
        self._mav.send(self._mav.timesync_encode(self.unix_time_ns(), msg.ts1))
        self.answered += 1
        return self._sink.frame

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> ClockServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def measure_offset(server: tuple[str, int], *, key: bytes | None = None, sysid: int = 1,
                   exchanges: int = 16, interval_s: float = 0.02, timeout_s: float = 3.0,
                   unix_time_ns: Callable[[], int] = time.time_ns,
                   bind: tuple[str, int] = ("127.0.0.1", 0)) -> ClockOffset:
    """Measure the server's clock against `unix_time_ns` by `exchanges` TIMESYNC round trips
    (one every `interval_s`), within `timeout_s` in all. Replies that do not echo a request
    of ours, or fail the signature with a key, are ignored. Raises ClockSyncError when no
    reply came back (naming the server)."""
    if not (isinstance(exchanges, int) and exchanges >= 1):
        raise ValueError(f"measure_offset: exchanges must be an int >= 1, got {exchanges!r}")
    mav, sink = _codec(sysid, key, lambda: unix_time_ns() * 1e-9)
    sent: set[int] = set()
    done: list[tuple[int, int, int]] = []
    deadline = time.monotonic() + timeout_s
    next_send = time.monotonic()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock, \
            selectors.DefaultSelector() as sel:
        sock.bind(bind)
        sel.register(sock, selectors.EVENT_READ)
        while len(done) < exchanges and time.monotonic() < deadline:
            now = time.monotonic()
            if now >= next_send and len(sent) < 4 * exchanges:
                t1 = unix_time_ns()
                mav.send(mav.timesync_encode(0, t1))
                try:
                    sock.sendto(sink.frame, server)
                except OSError as exc:
                    raise ClockSyncError(f"clock server {server[0]}:{server[1]}: "
                                         f"{exc.strerror or exc}") from exc
                sent.add(t1)
                next_send = now + interval_s
            wait = max(0.0, min(next_send, deadline) - time.monotonic())
            if not sel.select(wait):
                continue
            try:
                data = sock.recv(2048)
            except OSError:  # ICMP unreachable: nobody there yet; keep asking
                continue
            t4 = unix_time_ns()
            try:
                msg = decode_frame(mav, data)
            except PacketError:
                continue
            if msg.get_type() == "TIMESYNC" and msg.ts1 in sent and msg.tc1 != 0:
                sent.discard(msg.ts1)
                done.append((msg.ts1, msg.tc1, t4))
    if not done:
        raise ClockSyncError(f"clock server {server[0]}:{server[1]}: no TIMESYNC reply within "
                             f"{timeout_s:g} s")
    offset, bound = estimate_offset(done)
    if not math.isfinite(offset):
        raise ClockSyncError(f"clock server {server[0]}:{server[1]}: non-finite offset")
    return ClockOffset(offset, bound, len(done), server)
