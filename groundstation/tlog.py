"""Telemetry log of a run: the vehicles' GCS stream recorded as a MAVLink .tlog, optionally
relayed to a ground-control station (QGroundControl, MAVProxy, MAVSDK on 14550)."""

from __future__ import annotations

import selectors
import socket
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import cast

from offboard.link import split_frames

_HEARTBEAT = struct.Struct("<IBBBBB")  # custom_mode, type, autopilot, base_mode, status, ver
_MAV_AUTOPILOT_INVALID = 8


def heartbeat_of(frame: bytes) -> tuple[int, int, int, int] | None:
    """(sysid, base_mode, custom_mode, system_status) of a frame holding an autopilot's
    HEARTBEAT (component 1, not a GCS's), else None; header fields only, no CRC check."""
    if len(frame) >= 10 and frame[0] == 0xFD:
        sysid, compid, msgid, payload = frame[5], frame[6], frame[7:10], frame[10:10 + frame[1]]
    elif len(frame) >= 6 and frame[0] == 0xFE:
        sysid, compid, msgid, payload = frame[3], frame[4], frame[5:6], frame[6:6 + frame[1]]
    else:
        return None
    if compid != 1 or any(msgid):
        return None
    custom_mode, _, autopilot, base_mode, status, _ = _HEARTBEAT.unpack(
        payload[:_HEARTBEAT.size].ljust(_HEARTBEAT.size, b"\0"))  # MAVLink 2 trims zeros
    if autopilot == _MAV_AUTOPILOT_INVALID:
        return None
    return sysid, base_mode, custom_mode, status


class TlogRecorder:
    """Records the vehicles' GCS stream arriving on a UDP port as a MAVLink .tlog (what
    mavlogdump/MAVExplorer read: per frame a big-endian uint64 Unix time in µs, then the
    raw MAVLink bytes), optionally relaying it to a GCS at `forward` (MAVSDK, MAVProxy,
    QGroundControl on 14550): each vehicle gets its own relay socket, so the GCS's replies
    go back to the vehicle they answer and are recorded too. Binds in `start()`; a daemon
    thread does the I/O. `heartbeats` keeps each vehicle's last HEARTBEAT seen on this
    stream — a second path to the vehicle when its offboard link is cut (the ground
    station reports PX4's failsafe from it)."""

    def __init__(self, path: str | Path, port: int, host: str = "127.0.0.1",
                 forward: tuple[str, int] | None = None,
                 unix_time: Callable[[], float] = time.time) -> None:
        self.path = Path(path)
        self.address = (host, port)
        self.forward = forward
        self.unix_time = unix_time
        self.frames = 0
        self.heartbeats: dict[int, tuple[float, int, int, int]] = {}
        """sysid → (Unix time, base_mode, custom_mode, system_status) of its last HEARTBEAT."""
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def port(self) -> int:
        """The bound port (useful with port 0)."""
        if self._sock is None:
            raise RuntimeError("TlogRecorder is not started")
        return self._sock.getsockname()[1]

    def start(self) -> TlogRecorder:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(self.address)
        except OSError:
            sock.close()
            raise
        self._sock = sock
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._thread = threading.Thread(target=self._run, name="tlog", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        sock = self._sock
        if sock is None:
            return
        sel = selectors.DefaultSelector()
        sel.register(sock, selectors.EVENT_READ, None)
        relays: dict[tuple[str, int], socket.socket] = {}
        try:
            with self.path.open("wb") as f:
                while not self._stop.is_set():
                    for key, _ in sel.select(0.1):
                        try:
                            data, addr = cast(socket.socket, key.fileobj).recvfrom(65535)
                        except OSError:  # e.g. ICMP unreachable from an absent GCS
                            continue
                        stamp = struct.pack(">Q", int(self.unix_time() * 1e6))
                        frames, rest = split_frames(data)  # a tlog stamps every frame
                        for frame in frames + ([rest] if rest else []):
                            f.write(stamp + frame)
                            self.frames += 1
                            hb = heartbeat_of(frame) if key.data is None else None
                            if hb is not None:
                                self.heartbeats[hb[0]] = (self.unix_time(), *hb[1:])
                        try:
                            if key.data is not None:  # GCS reply → its vehicle
                                sock.sendto(data, key.data)
                            elif self.forward is not None:
                                relay = relays.get(addr)
                                if relay is None:
                                    relay = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                                    relay.bind((self.address[0], 0))
                                    relays[addr] = relay
                                    sel.register(relay, selectors.EVENT_READ, addr)
                                relay.sendto(data, self.forward)
                        except OSError:
                            continue
        finally:
            sel.close()
            for relay in relays.values():
                relay.close()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None
