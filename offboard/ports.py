"""The byte transports under `offboard.link`: a UDP socket of our own, TCP and serial streams.

pymavlink is only the link's codec (`pymavlink.dialects.v20.common.MAVLink`); the sockets
are ours, because pymavlink's `udpin` sets SO_REUSEADDR (a second process can bind the same
port and take the traffic) and copies every outgoing frame to every address that ever sent
it a datagram (anyone on the machine could feed the link and read its setpoints).

`UdpPort` binds exclusively: no SO_REUSEADDR / SO_REUSEPORT, so a second bind of the port
fails with EADDRINUSE while we hold it (Linux lets two UDP sockets share a port only when
both asked to). `lock(address)` fixes the vehicle's address and `connect()`s the socket to
it: from then on the kernel hands us only that address's datagrams — others are refused
before they cost the process anything (the sender gets ICMP port unreachable) — and we send
there only. A `udpout://` port is locked to the URL's address when it opens; a `udpin://`
port is locked by the link on the vehicle's first valid autopilot frame and sends nothing
before. `dropped()` reads the kernel's count of datagrams the socket's full receive buffer
turned away (SO_MEMINFO), which is where what the link has no time for ends up.

`StreamPort` (TCP client or server, serial) has one peer by construction; a TCP server
takes the first connection. Addresses are `offboard.address`'s.
"""

from __future__ import annotations

import ipaddress
import socket
from typing import Any

from coordination.transport import socket_drops
from offboard.address import MavlinkAddress, Transport

_MAX_DATAGRAM = 65535


class PortError(OSError):
    """A port that cannot be opened (the message says why; the link adds its URL)."""


def _ipv4(host: str) -> str:
    try:
        return socket.gethostbyname(host)
    except OSError as exc:
        raise PortError(f"cannot resolve {host!r}: {exc}") from exc


class UdpPort:
    """One vehicle's UDP socket (see the module docstring). `read()` returns one datagram
    and its source address, or None when nothing is waiting; `send()` goes to the locked
    address only (before the lock: counted in `unsent`, not sent)."""

    datagrams = True

    def __init__(self, address: MavlinkAddress) -> None:
        if address.transport not in (Transport.UDP_IN, Transport.UDP_OUT):
            raise ValueError(f"UdpPort: {address} is not a UDP address")
        self.address = address
        self.peer: tuple[str, int] | None = None
        self.unsent = 0
        self.send_errors = 0
        self.refused = 0  # ICMP errors the kernel reported for earlier sends
        self._sock: socket.socket | None = None

    def open(self) -> None:
        ip = _ipv4(self.address.host)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if self.address.transport is Transport.UDP_IN:
                sock.bind((ip, self.address.port))
            else:
                # To a vehicle on this machine, listen on loopback only.
                sock.bind(("127.0.0.1" if ipaddress.ip_address(ip).is_loopback else "", 0))
                sock.connect((ip, self.address.port))
                self.peer = (ip, self.address.port)
            sock.setblocking(False)
        except OSError as exc:
            sock.close()
            raise PortError(str(exc)) from exc
        self._sock = sock

    def lock(self, address: tuple[str, int]) -> None:
        """Talk to `address` only from now on (the kernel filters what arrives)."""
        if self._sock is None:
            raise PortError("port is closed")
        self._sock.connect(address)
        self.peer = (address[0], address[1])

    def fileno(self) -> int:
        if self._sock is None:
            raise PortError("port is closed")
        return self._sock.fileno()

    @property
    def local_address(self) -> tuple[str, int] | None:
        return None if self._sock is None else self._sock.getsockname()

    def read(self) -> tuple[bytes, tuple[str, int]] | None:
        sock = self._sock
        while sock is not None:
            try:
                return sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return None
            except ConnectionRefusedError:  # ICMP for an earlier send; the next one may wait
                self.refused += 1
            except OSError:  # closed under us
                return None
        return None

    def send(self, data: bytes) -> None:
        sock = self._sock
        if sock is None or self.peer is None:
            self.unsent += 1
            return
        try:
            sock.send(data)
        except OSError:  # ECONNREFUSED from an earlier ICMP, ENOBUFS, EAGAIN: a lost frame
            self.send_errors += 1

    def dropped(self) -> int:
        """Datagrams the kernel dropped at this socket since it opened (0 where unknown)."""
        return 0 if self._sock is None else socket_drops(self._sock)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


class StreamPort:
    """A TCP connection (client, or the first client of a server) or a serial device: one
    peer, a byte stream. `read()` returns the bytes waiting (with no address) or None."""

    datagrams = False

    def __init__(self, address: MavlinkAddress) -> None:
        if address.transport not in (Transport.TCP_IN, Transport.TCP_OUT, Transport.SERIAL):
            raise ValueError(f"StreamPort: {address} is not a TCP or serial address")
        self.address = address
        self.peer: tuple[str, int] | None = None
        self.unsent = 0
        self.send_errors = 0
        self.refused = 0
        self._server: socket.socket | None = None
        self._sock: socket.socket | None = None
        self._serial: Any = None  # pyserial's Serial (untyped)

    def open(self, timeout_s: float = 5.0) -> None:
        a = self.address
        if a.transport is Transport.TCP_OUT:
            try:
                sock = socket.create_connection((_ipv4(a.host), a.port), timeout=timeout_s)
            except OSError as exc:
                raise PortError(str(exc)) from exc
            self._stream(sock)
        elif a.transport is Transport.TCP_IN:
            server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            try:
                server.bind((_ipv4(a.host), a.port))  # exclusively, as the UDP port
                server.listen(1)
                server.setblocking(False)
            except OSError as exc:
                server.close()
                raise PortError(str(exc)) from exc
            self._server = server
        else:
            try:
                import serial  # pyserial, only for serial links
            except ImportError as exc:
                raise PortError("serial links need pyserial (pip install "
                                "'coopmav[serial]')") from exc
            try:
                self._serial = serial.Serial(a.device, a.baud, timeout=0, write_timeout=1.0)
            except (serial.SerialException, ValueError) as exc:
                raise PortError(str(exc)) from exc
            self.peer = (a.device, a.baud)

    def _stream(self, sock: socket.socket) -> None:
        sock.settimeout(None)  # blocking sends; reads never block (MSG_DONTWAIT)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = sock
        self.peer = sock.getpeername()

    def lock(self, address: tuple[str, int]) -> None:
        """A stream has one peer already."""

    def fileno(self) -> int:
        for handle in (self._sock, self._server, self._serial):
            if handle is not None:
                return int(handle.fileno())
        raise PortError("port is closed")

    @property
    def local_address(self) -> tuple[str, int] | None:
        handle = self._sock if self._sock is not None else self._server
        return None if handle is None else handle.getsockname()

    def read(self) -> tuple[bytes, None] | None:
        try:
            if self._sock is None and self._server is not None:
                sock, _ = self._server.accept()  # the first client is the vehicle
                self._server.close()
                self._server = None
                self._stream(sock)
            if self._sock is not None:
                data = self._sock.recv(_MAX_DATAGRAM, socket.MSG_DONTWAIT)
                if not data:  # the peer closed the connection
                    self.close()
                    return None
            elif self._serial is not None:
                data = self._serial.read(self._serial.in_waiting)
            else:
                return None
        except (BlockingIOError, InterruptedError):
            return None
        except OSError:
            return None
        return (bytes(data), None) if data else None

    def send(self, data: bytes) -> None:
        try:
            if self._sock is not None:
                self._sock.sendall(data)
            elif self._serial is not None:
                self._serial.write(data)
            else:
                self.unsent += 1
        except OSError:
            self.send_errors += 1

    def dropped(self) -> int:
        return 0

    def close(self) -> None:
        for handle in (self._sock, self._server, self._serial):
            if handle is not None:
                handle.close()
        self._sock = self._server = self._serial = None


def open_port(address: MavlinkAddress) -> UdpPort | StreamPort:
    """The opened port of `address`; raises PortError (OSError) saying why not."""
    udp = address.transport in (Transport.UDP_IN, Transport.UDP_OUT)
    port: UdpPort | StreamPort = UdpPort(address) if udp else StreamPort(address)
    port.open()
    return port
