"""Connection strings for a MAVLink link, as MAVSDK and MAVProxy/pymavlink users write them.

`parse_address(text)` turns any accepted form into one typed `MavlinkAddress`; anything else
raises `AddressError` (a ValueError) whose message lists the accepted forms. No I/O.

MAVSDK forms (``src/mavsdk/core/cli_arg.cpp`` and its tests, MAVSDK v2):

- ``udpin://[host]:port`` listen on host (empty → all interfaces, 0.0.0.0);
- ``udpout://host:port`` send to host (which must be a real address, not 0.0.0.0);
- ``udp://[host]:port`` (the older form): empty host or 0.0.0.0 listens, any other host
  is sent to;
- ``tcpin://[host]:port``, ``tcpout://host:port`` and the older ``tcp://[host]:port`` likewise
  (a TCP server, or a client connecting to host);
- ``serial:///dev/X[:baud]`` or ``serial://COMn[:baud]``.

MAVProxy/pymavlink forms (``pymavlink/mavutil.py`` ``mavlink_connection``, MAVProxy
``--master``): ``udpin:host:port``, ``udp:host:port`` (both listen), ``udpout:host:port``,
``tcp:host:port`` (client), ``tcpin:host:port`` (server), ``/dev/X[,baud]``, ``COMn[,baud]``.

A serial link without a baud rate runs at 57 600 baud, MAVProxy's default (its
``--baudrate`` option, ``MAVProxy/mavproxy.py``) and the usual telemetry-radio rate; a USB
link ignores it.
"""

from __future__ import annotations

import enum
import re
from dataclasses import dataclass

DEFAULT_SERIAL_BAUD = 57_600
ANY_HOST = "0.0.0.0"

ACCEPTED_FORMS = (
    "udpin://[HOST]:PORT",
    "udpout://HOST:PORT",
    "udp://[HOST]:PORT (listen when HOST is empty or 0.0.0.0, else send to HOST)",
    "tcpin://[HOST]:PORT",
    "tcpout://HOST:PORT",
    "tcp://[HOST]:PORT (server when HOST is empty or 0.0.0.0, else client)",
    "serial:///dev/DEVICE[:BAUD]",
    "serial://COMn[:BAUD]",
    "udpin:HOST:PORT",
    "udp:HOST:PORT (listen)",
    "udpout:HOST:PORT",
    "tcp:HOST:PORT",
    "tcpin:HOST:PORT",
    "/dev/DEVICE[,BAUD]",
    "COMn[,BAUD]",
)


class Transport(enum.Enum):
    """How the link reaches the vehicle: which side opens, over what."""

    UDP_IN = "udpin"
    """Listen on (host, port); answer whoever sends (PX4 SITL's offboard link)."""
    UDP_OUT = "udpout"
    """Send to (host, port) from an ephemeral port."""
    TCP_IN = "tcpin"
    """A TCP server on (host, port)."""
    TCP_OUT = "tcpout"
    """A TCP client connecting to (host, port)."""
    SERIAL = "serial"
    """A serial device at a baud rate."""


class AddressError(ValueError):
    """A connection string in none of the accepted forms (the message lists them)."""

    def __init__(self, text: str, why: str) -> None:
        forms = "\n  ".join(ACCEPTED_FORMS)
        super().__init__(f"connection {text!r}: {why}; accepted forms:\n  {forms}")
        self.text = text


@dataclass(frozen=True)
class MavlinkAddress:
    """One MAVLink endpoint. UDP/TCP: ``host`` and ``port`` (to bind for the *_IN
    transports, to reach for the *_OUT ones); serial: ``device`` and ``baud``."""

    transport: Transport
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def __post_init__(self) -> None:
        if self.transport is Transport.SERIAL:
            if not _is_serial_device(self.device):
                raise ValueError(f"MavlinkAddress.device must be /dev/... or COMn, "
                                 f"got {self.device!r}")
            if self.baud <= 0:
                raise ValueError(f"MavlinkAddress.baud must be > 0, got {self.baud}")
            if self.host or self.port:
                raise ValueError("MavlinkAddress: a serial address has no host or port")
            return
        if not self.host or ":" in self.host or "/" in self.host:
            raise ValueError(f"MavlinkAddress.host must be a host name or IPv4 address, "
                             f"got {self.host!r}")
        outgoing = self.transport in (Transport.UDP_OUT, Transport.TCP_OUT)
        if not (1 if outgoing else 0) <= self.port <= 65535:
            raise ValueError(f"MavlinkAddress.port must be in {1 if outgoing else 0}..65535, "
                             f"got {self.port}")
        if outgoing and self.host == ANY_HOST:
            raise ValueError(f"MavlinkAddress.host: cannot send to {ANY_HOST}")
        if self.device or self.baud:
            raise ValueError("MavlinkAddress: a network address has no device or baud")

    @property
    def pymavlink_device(self) -> str:
        """The device string of ``pymavlink.mavutil.mavlink_connection`` (with ``baud``)."""
        if self.transport is Transport.SERIAL:
            return self.device
        scheme = "tcp" if self.transport is Transport.TCP_OUT else self.transport.value
        return f"{scheme}:{self.host}:{self.port}"

    def __str__(self) -> str:
        """The canonical MAVSDK-style URL (parses back to an equal address)."""
        if self.transport is Transport.SERIAL:
            return f"serial://{self.device}:{self.baud}"
        return f"{self.transport.value}://{self.host}:{self.port}"


_COM = re.compile(r"COM[0-9]+")
_URL_SCHEMES = {"udpin": Transport.UDP_IN, "udpout": Transport.UDP_OUT,
                "tcpin": Transport.TCP_IN, "tcpout": Transport.TCP_OUT}
_LEGACY_URL_SCHEMES = {"udp": (Transport.UDP_IN, Transport.UDP_OUT),
                       "tcp": (Transport.TCP_IN, Transport.TCP_OUT)}
_PYMAVLINK_SCHEMES = {"udpin": Transport.UDP_IN, "udp": Transport.UDP_IN,
                      "udpout": Transport.UDP_OUT, "tcp": Transport.TCP_OUT,
                      "tcpin": Transport.TCP_IN}


def _is_serial_device(device: str) -> bool:
    return (device.startswith("/") and len(device) > 1) or bool(_COM.fullmatch(device))


def parse_address(text: str) -> MavlinkAddress:
    """Any accepted connection string → its `MavlinkAddress` (AddressError otherwise)."""
    if not isinstance(text, str) or not text.strip():
        raise AddressError(str(text), "empty")
    text = text.strip()
    try:
        scheme, sep, rest = text.partition("://")
        if sep:
            return _parse_url(text, scheme, rest)
        if _is_serial_device(text.partition(",")[0]):
            device, comma, baud = text.partition(",")
            return MavlinkAddress(Transport.SERIAL, device=device,
                                  baud=_baud(text, baud) if comma else DEFAULT_SERIAL_BAUD)
        scheme, sep, rest = text.partition(":")
        transport = _PYMAVLINK_SCHEMES.get(scheme)
        if not sep or transport is None:
            raise AddressError(text, f"unknown form (scheme {scheme!r})" if sep
                               else "no scheme")
        host, port = _host_port(text, rest, host_optional=False)
        return MavlinkAddress(transport, host=host, port=port)
    except AddressError:
        raise
    except ValueError as exc:
        raise AddressError(text, str(exc)) from None


def _parse_url(text: str, scheme: str, rest: str) -> MavlinkAddress:
    if scheme == "serial":
        device, colon, baud = rest.rpartition(":")
        if not colon or not baud.isdigit():   # no baud: the whole rest is the device
            device, baud = rest, ""
        if not _is_serial_device(device):
            raise AddressError(text, "expected serial:///dev/DEVICE[:BAUD] or "
                                     "serial://COMn[:BAUD]")
        return MavlinkAddress(Transport.SERIAL, device=device,
                              baud=_baud(text, baud) if baud else DEFAULT_SERIAL_BAUD)
    if scheme in _URL_SCHEMES:
        transport = _URL_SCHEMES[scheme]
        host, port = _host_port(text, rest, host_optional=transport in (Transport.UDP_IN,
                                                                       Transport.TCP_IN))
        return MavlinkAddress(transport, host=host, port=port)
    if scheme in _LEGACY_URL_SCHEMES:
        listen, send = _LEGACY_URL_SCHEMES[scheme]
        host, port = _host_port(text, rest, host_optional=True)
        return MavlinkAddress(listen if host == ANY_HOST else send, host=host, port=port)
    raise AddressError(text, f"unknown scheme {scheme!r}")


def _host_port(text: str, rest: str, *, host_optional: bool) -> tuple[str, int]:
    host, colon, port = rest.rpartition(":")
    if not colon or not port.isdigit():
        raise AddressError(text, "expected HOST:PORT with a numeric port")
    if not host:
        if not host_optional:
            raise AddressError(text, "a host is needed here")
        host = ANY_HOST
    if int(port) > 65535:
        raise AddressError(text, f"port {port} is above 65535")
    return host, int(port)


def _baud(text: str, baud: str) -> int:
    if not baud.isdigit() or int(baud) <= 0:
        raise AddressError(text, f"baud rate {baud!r} is not a positive integer")
    return int(baud)
