"""Connection strings as MAVSDK and MAVProxy users write them → one `MavlinkAddress`.

Expected meanings are MAVSDK's (``src/mavsdk/core/cli_arg_test.cpp``: ``udp://:777`` listens
on 0.0.0.0, ``udp://127.0.0.1:555`` sends, ``udpout://0.0.0.0:55`` is refused) and
pymavlink's (``mavutil.mavlink_connection``: ``udp:`` listens, ``tcp:`` connects).
"""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from offboard.address import (
    ACCEPTED_FORMS,
    DEFAULT_SERIAL_BAUD,
    AddressError,
    MavlinkAddress,
    Transport,
    parse_address,
)
from offboard.link import VehicleLink

UDP_IN, UDP_OUT = Transport.UDP_IN, Transport.UDP_OUT
TCP_IN, TCP_OUT, SERIAL = Transport.TCP_IN, Transport.TCP_OUT, Transport.SERIAL


@pytest.mark.parametrize(("text", "address", "device"), [
    # MAVSDK
    ("udp://:14540", MavlinkAddress(UDP_IN, "0.0.0.0", 14540), "udpin:0.0.0.0:14540"),
    ("udp://0.0.0.0:14540", MavlinkAddress(UDP_IN, "0.0.0.0", 14540), "udpin:0.0.0.0:14540"),
    ("udp://127.0.0.1:14580", MavlinkAddress(UDP_OUT, "127.0.0.1", 14580),
     "udpout:127.0.0.1:14580"),
    ("udpin://0.0.0.0:14540", MavlinkAddress(UDP_IN, "0.0.0.0", 14540), "udpin:0.0.0.0:14540"),
    ("udpin://:14540", MavlinkAddress(UDP_IN, "0.0.0.0", 14540), "udpin:0.0.0.0:14540"),
    ("udpin://127.0.0.1:14540", MavlinkAddress(UDP_IN, "127.0.0.1", 14540),
     "udpin:127.0.0.1:14540"),
    ("udpout://drone.local:14580", MavlinkAddress(UDP_OUT, "drone.local", 14580),
     "udpout:drone.local:14580"),
    ("tcp://localhost:5760", MavlinkAddress(TCP_OUT, "localhost", 5760), "tcp:localhost:5760"),
    ("tcp://:5760", MavlinkAddress(TCP_IN, "0.0.0.0", 5760), "tcpin:0.0.0.0:5760"),
    ("tcpout://127.0.0.1:5760", MavlinkAddress(TCP_OUT, "127.0.0.1", 5760),
     "tcp:127.0.0.1:5760"),
    ("tcpin://127.0.0.1:5760", MavlinkAddress(TCP_IN, "127.0.0.1", 5760),
     "tcpin:127.0.0.1:5760"),
    ("serial:///dev/ttyACM0:921600", MavlinkAddress(SERIAL, device="/dev/ttyACM0", baud=921600),
     "/dev/ttyACM0"),
    ("serial:///dev/ttyUSB0", MavlinkAddress(SERIAL, device="/dev/ttyUSB0",
                                             baud=DEFAULT_SERIAL_BAUD), "/dev/ttyUSB0"),
    ("serial://COM13:57600", MavlinkAddress(SERIAL, device="COM13", baud=57600), "COM13"),
    ("serial:///dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0",
     MavlinkAddress(SERIAL, device="/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0",
                    baud=DEFAULT_SERIAL_BAUD), "/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0"),
    # MAVProxy / pymavlink
    ("udpin:0.0.0.0:14550", MavlinkAddress(UDP_IN, "0.0.0.0", 14550), "udpin:0.0.0.0:14550"),
    ("udp:127.0.0.1:14550", MavlinkAddress(UDP_IN, "127.0.0.1", 14550),
     "udpin:127.0.0.1:14550"),
    ("udpout:10.1.1.5:14550", MavlinkAddress(UDP_OUT, "10.1.1.5", 14550),
     "udpout:10.1.1.5:14550"),
    ("tcp:127.0.0.1:5760", MavlinkAddress(TCP_OUT, "127.0.0.1", 5760), "tcp:127.0.0.1:5760"),
    ("tcpin:0.0.0.0:5760", MavlinkAddress(TCP_IN, "0.0.0.0", 5760), "tcpin:0.0.0.0:5760"),
    ("/dev/ttyUSB0,57600", MavlinkAddress(SERIAL, device="/dev/ttyUSB0", baud=57600),
     "/dev/ttyUSB0"),
    ("/dev/ttyACM0", MavlinkAddress(SERIAL, device="/dev/ttyACM0", baud=DEFAULT_SERIAL_BAUD),
     "/dev/ttyACM0"),
    ("COM3,115200", MavlinkAddress(SERIAL, device="COM3", baud=115200), "COM3"),
    ("  udpin://:14540 ", MavlinkAddress(UDP_IN, "0.0.0.0", 14540), "udpin:0.0.0.0:14540"),
])
def test_accepted_forms(text, address, device):
    parsed = parse_address(text)
    assert parsed == address
    assert parsed.pymavlink_device == device
    assert parse_address(str(parsed)) == parsed   # the canonical URL round-trips


@pytest.mark.parametrize(("text", "why"), [
    ("", "empty"),
    ("127.0.0.1:14540", "unknown form"),
    ("udpin://127.0.0.1", "HOST:PORT"),
    ("udpout://:14580", "host is needed"),
    ("udpout://0.0.0.0:14580", "cannot send to 0.0.0.0"),
    ("tcpout://0.0.0.0:5760", "cannot send to 0.0.0.0"),
    ("udpin://h:99999", "above 65535"),
    ("udp://0.0.0.0:-5", "numeric port"),
    ("tcp://", "HOST:PORT"),
    ("udp:/localhost:99", "MavlinkAddress.host"),
    ("ud://localhost:99", "unknown scheme 'ud'"),
    ("serial://dev/ttyS0:57600", "serial:///dev/DEVICE"),
    ("serial://COM:57600", "serial:///dev/DEVICE"),
    ("serial://COM3:0", "baud rate '0'"),
    ("/dev/ttyUSB0,fast", "baud rate 'fast'"),
    ("udpbcast:255.255.255.255:14550", "unknown form"),
    ("udpin://[::1]:14540", "IPv4"),
])
def test_refused_forms_list_the_accepted_ones(text, why):
    with pytest.raises(AddressError, match=why) as info:
        parse_address(text)
    message = str(info.value)
    assert repr(text.strip()) in message or text == ""
    for form in ACCEPTED_FORMS:
        assert form in message


def test_address_fields_are_validated_by_name():
    with pytest.raises(ValueError, match="MavlinkAddress.port"):
        MavlinkAddress(UDP_OUT, "127.0.0.1", 0)
    with pytest.raises(ValueError, match="MavlinkAddress.baud"):
        MavlinkAddress(SERIAL, device="/dev/ttyS0", baud=0)
    with pytest.raises(ValueError, match="no host or port"):
        MavlinkAddress(SERIAL, "127.0.0.1", 1, device="/dev/ttyS0", baud=57600)
    assert MavlinkAddress(UDP_IN, "127.0.0.1", 0).port == 0   # listen on an ephemeral port


@given(st.sampled_from(["udpin", "udpout", "tcpin", "tcpout"]),
       st.from_regex(r"[a-z][a-z0-9-]{0,15}(\.[a-z0-9-]{1,10}){0,2}", fullmatch=True),
       st.integers(1, 65535))
def test_urls_round_trip(scheme, host, port):
    parsed = parse_address(f"{scheme}://{host}:{port}")
    assert (parsed.transport.value, parsed.host, parsed.port) == (scheme, host, port)
    assert str(parsed) == f"{scheme}://{host}:{port}"


def test_vehicle_link_takes_every_form_and_refuses_with_the_list():
    link = VehicleLink("udp://:14540")
    assert link.address == MavlinkAddress(UDP_IN, "0.0.0.0", 14540)
    assert link.url == "udp://:14540"
    with pytest.raises(AddressError, match="accepted forms"):
        VehicleLink("udp:/localhost:99")
