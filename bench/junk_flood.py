"""A hostile neighbour's junk flood, for bench_hostile.py and tests/test_hostile.py.

    python bench/junk_flood.py PORTS RATE_HZ SECONDS [--fd FD] [--payload HEX]

sends RATE_HZ datagrams per second to each 127.0.0.1 port in PORTS (comma-separated) for
SECONDS, from a socket of its own — or from the inherited UDP socket FD, so the flood
carries that socket's source address (what an attacker who can forge the vehicle's address
would send). The default payload is 255 bytes with no valid MAVLink frame in them, costly
for a parser that resyncs byte by byte. Prints "go" when it starts, then the datagrams sent
and the seconds it took. Loopback only, bounded in time.
"""

from __future__ import annotations

import argparse
import random
import socket
import time

JUNK = random.Random(15).randbytes(255)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("ports", help="comma-separated UDP ports on 127.0.0.1")
    parser.add_argument("rate_hz", type=float, help="datagrams per second per port")
    parser.add_argument("seconds", type=float)
    parser.add_argument("--fd", type=int, default=None, help="send from this UDP socket")
    parser.add_argument("--payload", default=JUNK.hex(), help="datagram bytes, hex")
    args = parser.parse_args()
    if not (0.0 < args.seconds <= 600.0 and 0.0 < args.rate_hz <= 1e6):
        parser.error("seconds must be in (0, 600] and rate_hz in (0, 1e6]")
    if args.fd is not None:
        sock = socket.socket(fileno=args.fd)
    else:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
    payload = bytes.fromhex(args.payload)
    addresses = [("127.0.0.1", int(p)) for p in args.ports.split(",")]
    print("go", flush=True)
    t0, n = time.monotonic(), 0
    while True:
        t = time.monotonic() - t0
        if t >= args.seconds:
            break
        due = min(int(args.rate_hz * t) - n, 200)
        if due <= 0:
            time.sleep(0.0005)
            continue
        for _ in range(due):
            for address in addresses:
                try:
                    sock.sendto(payload, address)
                except OSError:  # ICMP for an earlier datagram, a full buffer: keep going
                    pass
        n += due
    print(n * len(addresses), time.monotonic() - t0, flush=True)


if __name__ == "__main__":
    main()
