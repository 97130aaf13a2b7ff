"""``coopmav sim`` / ``python -m sitl_mock``: run a mock PX4 fleet until Ctrl-C.

    coopmav sim --vehicles 8 --layout square:40 --speed-factor 1.0 --seed 0

prints each vehicle's connection URL (``udpin://127.0.0.1:14540+i``, PX4 SITL's) and
serves until interrupted (SIGINT or SIGTERM), then closes every socket and exits 0. When
the fleet falls behind real time it prints a warning line on stderr (and every vehicle
sends it as a STATUSTEXT), and the last line says how well it kept real time.
``register(subparsers)`` adds the ``sim`` subcommand to another argparse CLI.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence

from sitl_mock.defaults import BOOT_S
from sitl_mock.keyfile import SigningKeys, key_option

TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing (mypy knows the name)
if TYPE_CHECKING:  # the command imports the fleet when it runs: `--help` loads none of it
    from sitl_mock.fleet import FleetConfig
    from sitl_mock.geo import GeoOrigin


def _speed(text: str) -> float:
    if text.lower() in ("inf", "max", "unbounded"):
        return math.inf
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--speed-factor: not a number: {text!r}") from None
    if not value > 0.0:
        raise argparse.ArgumentTypeError("--speed-factor must be > 0 (or 'inf')")
    return value


def _origin(text: str) -> GeoOrigin:
    from sitl_mock.geo import GeoOrigin

    try:
        lat, lon, alt = (float(x) for x in text.split(","))
        return GeoOrigin(lat, lon, alt)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--origin: expected LAT,LON,ALT ({exc})") from None


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        if not sep:
            raise ValueError
        return name.strip(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--param: expected NAME=VALUE, got {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``sim`` options (shared by ``coopmav sim`` and ``python -m sitl_mock``)."""
    parser.add_argument("--vehicles", type=int, default=1, help="number of vehicles (1)")
    parser.add_argument("--layout", default="line:2",
                        help="spawn layout: line:D, square:S, circle:R or grid:D metres")
    parser.add_argument("--speed-factor", type=_speed, default=1.0,
                        help="sim seconds per wall second; 'inf' = as fast as possible")
    parser.add_argument("--seed", type=int, default=0, help="seed for wind and noise")
    parser.add_argument("--origin", type=_origin, default=None,
                        help="fleet origin LAT,LON,ALT (PX4 default home)")
    parser.add_argument("--api-bind-base", type=int, default=14580)
    parser.add_argument("--api-send-base", type=int, default=14540,
                        help="clients listen on this port + instance")
    parser.add_argument("--gcs-bind-base", type=int, default=18570)
    parser.add_argument("--gcs-port", type=int, default=14550)
    parser.add_argument("--no-gcs", action="store_true", help="no GCS link")
    parser.add_argument("--param", type=_param, action="append", default=[],
                        metavar="NAME=VALUE", help="PX4 parameter override (repeatable)")
    parser.add_argument("--signing-key", type=key_option, action="append", default=[],
                        metavar="[ID:]FILE",
                        help="MAVLink 2 signing key file (64 hex digits, chmod 600): every "
                             "vehicle's, or with ID: vehicle ID's (repeatable)")
    parser.add_argument("--duration", type=float, default=None,
                        help="stop after this many seconds of sim time")
    parser.add_argument("--boot", type=float, default=BOOT_S, metavar="S",
                        help=f"sim seconds each vehicle boots (UNINIT, arming refused) "
                             f"({BOOT_S:g}; PX4 SITL: 3-5)")
    parser.add_argument("--estimate", choices=("px4", "ideal"), default="px4",
                        help="what the vehicles report: 'px4' an EKF2-like estimate error "
                             "fitted to PX4 SITL (default), 'ideal' the true state")
    parser.add_argument("--px4-framing", action="store_true",
                        help="one MAVLink message per UDP datagram, as PX4 sends (default: "
                             "a tick's messages share datagrams up to 1400 bytes, faster)")


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``sim`` subcommand to an argparse ``subparsers`` object."""
    parser = subparsers.add_parser("sim", help="run a mock PX4 SITL fleet on 127.0.0.1",
                                   description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    parser.set_defaults(func=run)
    return parser


def config_from_args(args: argparse.Namespace) -> FleetConfig:
    from sitl_mock.endpoint import PACKED_DATAGRAM_BYTES, PortPlan
    from sitl_mock.estimate import IDEAL, PX4_LIKE
    from sitl_mock.fleet import DEFAULT_ORIGIN, FleetConfig

    ports = PortPlan(api_bind_base=args.api_bind_base, api_send_base=args.api_send_base,
                     gcs_bind_base=args.gcs_bind_base, gcs_send_port=args.gcs_port,
                     gcs_link=not args.no_gcs)
    keys = SigningKeys.from_options(args.signing_key)
    return FleetConfig(n_vehicles=args.vehicles, layout=args.layout,
                       origin=DEFAULT_ORIGIN if args.origin is None else args.origin,
                       ports=ports, speed_factor=args.speed_factor, seed=args.seed,
                       params=tuple(args.param), signing_key=keys.mission,
                       signing_keys=tuple(sorted(keys.by_vehicle.items())),
                       datagram_bytes=0 if args.px4_framing else PACKED_DATAGRAM_BYTES,
                       boot_s=args.boot,
                       estimate=IDEAL if args.estimate == "ideal" else PX4_LIKE)


def run(args: argparse.Namespace) -> int:
    """Start the fleet, print the URLs, serve until Ctrl-C / SIGTERM / --duration."""
    import signal
    import threading

    from sitl_mock.fleet import Fleet

    try:
        fleet = Fleet(config_from_args(args),
                      on_behind=lambda text: print(text, file=sys.stderr, flush=True))
        fleet.open()
    except (ValueError, OSError) as exc:
        print(f"coopmav sim: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        for i, url in enumerate(fleet.urls()):
            print(f"vehicle {i} (sysid {i + 1}): {url}", flush=True)
        print("serving; Ctrl-C to stop", flush=True)
        fleet.run(stop, args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        fleet.close()
    print(f"stopped at t = {fleet.t_s:.2f} s of sim time; {fleet.pace.summary()}", flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sitl_mock", description=__doc__.split(
        "\n\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))
