"""MAVLink 2 signing keys from files, for `--signing-key` of every coopmav command.

A key file holds the 32-byte secret as 64 hex digits (surrounding whitespace allowed) or as
the 32 raw bytes. It must not be readable or writable by other users, nor writable by the
group (``chmod 600 FILE``): `read_key_file` refuses it otherwise, naming the file and its
mode. The option takes ``FILE`` (the mission key: every vehicle link and the γ transport)
or ``ID:FILE`` (the key of the vehicle with that MAVLink system id, overriding the mission
key on its link); it may be repeated.

Lives in `sitl_mock` because that package imports none of the others while the ground
station may import it, so `coopmav sim` and `coopmav fly/agent/demo` read keys one way.
"""

from __future__ import annotations

import argparse
import os
import stat
from collections.abc import Iterable, Mapping
from pathlib import Path

KEY_BYTES = 32
_LOOSE_BITS = stat.S_IROTH | stat.S_IWOTH | stat.S_IWGRP


class KeyFileError(ValueError):
    """A key file that cannot be used (the message names the file and why)."""


def read_key_file(path: str | os.PathLike) -> bytes:
    """The 32-byte key in `path`; raises KeyFileError naming the file."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
        if not stat.S_ISREG(mode):
            raise KeyFileError(f"signing key {path}: not a regular file")
        if mode & _LOOSE_BITS:
            raise KeyFileError(f"signing key {path}: mode {stat.S_IMODE(mode):04o} lets other "
                               "users read or change it; chmod 600 it")
        raw = path.read_bytes()
    except OSError as exc:
        raise KeyFileError(f"signing key {path}: {exc.strerror or exc}") from None
    if len(raw) == KEY_BYTES:
        return raw
    try:
        key = bytes.fromhex(raw.decode("ascii").strip())
    except (UnicodeDecodeError, ValueError):
        key = b""
    if len(key) != KEY_BYTES:
        raise KeyFileError(f"signing key {path}: expected 64 hex digits or 32 raw bytes, got "
                           f"{len(raw)} bytes of something else")
    return key


def key_option(text: str) -> tuple[int | None, bytes]:
    """argparse type of ``--signing-key FILE | ID:FILE`` → (system id or None, key)."""
    vid, sep, rest = text.partition(":")
    if sep and vid.isdigit():
        if not 1 <= int(vid) <= 255:
            raise argparse.ArgumentTypeError(f"--signing-key {text}: id must be in 1..255")
        target, path = int(vid), rest
    else:
        target, path = None, text
    try:
        return target, read_key_file(path)
    except KeyFileError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


class SigningKeys:
    """The mission key (`mission`, or None) and per-vehicle keys (`by_vehicle`: system id →
    key) given on a command line. A plain class: the command line imports this module to
    parse its options, and dataclasses or typing take longer to import than argparse."""

    __slots__ = ("mission", "by_vehicle")

    def __init__(self, mission: bytes | None = None,
                 by_vehicle: Mapping[int, bytes] | None = None) -> None:
        self.mission = mission
        self.by_vehicle: Mapping[int, bytes] = {} if by_vehicle is None else by_vehicle

    @classmethod
    def from_options(cls, options: Iterable[tuple[int | None, bytes]]) -> SigningKeys:
        mission: bytes | None = None
        by_vehicle: dict[int, bytes] = {}
        for target, key in options:
            if target is None:
                if mission is not None and mission != key:
                    raise ValueError("--signing-key: two different mission keys given")
                mission = key
            else:
                if by_vehicle.get(target, key) != key:
                    raise ValueError(f"--signing-key: two different keys for vehicle {target}")
                by_vehicle[target] = key
        return cls(mission, by_vehicle)

    def for_vehicle(self, vehicle_id: int) -> bytes | None:
        """The key of vehicle `vehicle_id`'s link (its own, else the mission key)."""
        return self.by_vehicle.get(vehicle_id, self.mission)

    @property
    def any(self) -> bool:
        return self.mission is not None or bool(self.by_vehicle)
