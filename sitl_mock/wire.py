"""Fast decode of unsigned MAVLink 2 frames, shared by both sides of the wire.

The mock (`sitl_mock.endpoint`: the bridge's setpoints and heartbeats) and the bridge
(`offboard.link`: telemetry; `coordination.transport`: γ reports) hear thousands of small
frames a second; pymavlink parses each byte by byte and decodes it generically, several
times the cost of one length/CRC check and one struct call. It lives here, importing
nothing but pymavlink, because the mock must not import the bridge's packages.
"""

from __future__ import annotations

import struct
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2


class PacketError(ValueError):
    """A datagram that is not an acceptable frame; ``kind`` names the counter."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind} packet: {detail}")
        self.kind = kind


class UnsignedFrames:
    """Unsigned MAVLink 2 frames (no incompat flags) of one pymavlink message class,
    checked as pymavlink checks them (length, id, CRC with the message's CRC_EXTRA,
    MAVLink 2 trailing-zero truncation) and unpacked with one struct call: pymavlink's
    generic decode of a frame costs several times that, and a fleet's agents decode
    thousands a second (every neighbour's γ, their vehicles' attitude and position)."""

    def __init__(self, cls: type) -> None:
        self.cls: Any = cls
        self.msg_id: int = cls.id  # type: ignore[attr-defined]
        self.name: str = cls.msgname  # type: ignore[attr-defined]
        self._crc_extra = bytes((cls.crc_extra,))  # type: ignore[attr-defined]
        self._struct: struct.Struct = cls.unpacker  # type: ignore[attr-defined]
        # pymavlink's MAVLink.decode: constructor argument k is wire field orders[k], an
        # array of lengths[orders[k]] values starting at the sum of the lengths before it.
        lengths: list[int] = cls.lengths  # type: ignore[attr-defined]
        self._args = [(sum(lengths[:order]), lengths[order])
                      for order in cls.orders]  # type: ignore[attr-defined]
        self._strings = "char" in cls.fieldtypes  # type: ignore[attr-defined]

    def unpack(self, frame: bytes) -> tuple:
        """The payload's fields in wire order (pymavlink's ``ordered_fieldnames``, arrays
        flattened); PacketError malformed / other."""
        n = frame[1]
        if len(frame) != n + 12:
            raise PacketError("malformed", f"frame of {len(frame)} bytes, header says {n + 12}")
        msg_id = frame[7] | frame[8] << 8 | frame[9] << 16
        if msg_id != self.msg_id:
            raise PacketError("other", f"message id {msg_id} is not {self.name}")
        size = self._struct.size
        if n > size:
            raise PacketError("malformed", f"{self.name} payload of {n} bytes")
        crc = mavlink2.x25crc(frame[1:10 + n])
        crc.accumulate(self._crc_extra)
        if crc.crc != frame[10 + n] | frame[11 + n] << 8:
            raise PacketError("malformed", "invalid MAVLink CRC")
        return self._struct.unpack(frame[10:10 + n].ljust(size, b"\0"))

    def message(self, frame: bytes) -> Any:
        """The pymavlink message object `MAVLink.decode` makes of ``frame`` (fields, arrays
        as lists, strings NUL-stripped, header), after ``unpack``'s checks."""
        t = self.unpack(frame)
        args = [t[start] if n == 1 or isinstance(t[start], bytes) else list(t[start:start + n])
                for start, n in self._args]
        if self._strings:
            args = [a.rstrip(b"\0") if isinstance(a, bytes) else a for a in args]
        m = self.cls(*args)
        m._signed = False
        m._msgbuf = bytearray(frame)
        m._payload = m._msgbuf[6:-2]
        m._crc = frame[-2] | frame[-1] << 8
        m._header = mavlink2.MAVLink_header(self.msg_id, 0, frame[3], frame[1], frame[4],
                                            frame[5], frame[6])
        return m
