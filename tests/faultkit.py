"""Tools of the fault-exit tests: a lane mission and its straight plan, the processes
(`coopmav sim`, `coopmav fly`), a UDP relay that can cut a vehicle's offboard link, and a
watcher of the vehicles' GCS stream that sees them land and disarm — after the ground
station has gone, too.

Relay and watcher also run as processes of their own (`RelayProcess`, `WatchProcess`:
``python tests/faultkit.py relay|watch ...``), so a test can place them inside a PX4
fleet's network namespace (`px4_sitl.Px4Fleet.exec`)."""

from __future__ import annotations

import dataclasses
import json
import os
import selectors
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sitl_mock.endpoint import PortPlan
    from sitl_mock.fleet import Fleet, FleetConfig

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]  # the checkout under test

#: PX4's default home (the mock's default origin, the px4-sitl script's base home).
HOME = {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0}
LANE_M = 4.0  # lanes are this far apart along east: PX4 SITL's default homes, the mock's line:4
#: Lane height over mock fleets (m): 1 m lower than `lanes`' default climbs and lands ≈ 2.4 s
#: sooner (transit bounds, MPC_LAND_SPEED 0.7 m/s); `GcsWatch.all_flying`'s 1 m still
#: means airborne. The PX4 SITL flights keep the default.
MOCK_ALTITUDE_M = 1.5


def lanes(tmp_path: Path, n: int, *, length: float = 8.0, duration: float = 6.0,
          altitude: float = 2.5, first_id: int = 1) -> tuple[Path, Path]:
    """mission.yaml and plan.json of n vehicles (ids first_id, … — their MAVLink system
    ids) flying north side by side, LANE_M apart, from above where `coopmav sim --layout
    line:4` (or PX4 SITL) puts them."""
    import yaml

    from planner.mission import mission_from_dict
    from scenarios.generate import straight_plan

    mission = mission_from_dict({
        "name": f"lanes_{n}", "origin": HOME, "dynamics": {"model": "multirotor"},
        "separation": {"kind": "temporal", "distance": 1.0},
        "timing": {"kind": "fixed", "t_final": duration}, "cost": {"time": 0.0, "energy": 1.0},
        "vehicles": [{"id": first_id + k, "start": [LANE_M * k, 0.0, altitude],
                      "goal": [LANE_M * k, length, altitude]} for k in range(n)]})
    mission_path, plan_path = tmp_path / "mission.yaml", tmp_path / "plan.json"
    mission_path.write_text(yaml.safe_dump(mission.to_dict()))
    straight_plan(mission).save(plan_path)
    return mission_path, plan_path


def mock_fleet_config(plan, ports: PortPlan, speed_factor: float = 1.0) -> FleetConfig:
    """A mock fleet's configuration for `plan`: vehicle k on the ground under curve k's
    start, in the mission's frame (its origin), on `ports`, at `speed_factor` × real time
    (for a `Fleet` here or a `sitl_mock.process.FleetProcess`)."""
    from sitl_mock.fleet import FleetConfig
    from sitl_mock.geo import GeoOrigin

    o = plan.mission.origin
    return FleetConfig(n_vehicles=len(plan.curves),
                       spawn_ne=tuple((c.start[1], c.start[0]) for c in plan.curves),
                       origin=GeoOrigin(o.lat_deg, o.lon_deg, o.alt_m), ports=ports,
                       speed_factor=speed_factor)


def mock_fleet(plan, ports: PortPlan, speed_factor: float = 1.0) -> Fleet:
    """The mock fleet of `mock_fleet_config`, in this process; not started."""
    from sitl_mock.fleet import Fleet

    return Fleet(mock_fleet_config(plan, ports, speed_factor))


def coopmav(*args: str, **kw) -> subprocess.Popen:
    """`python -m groundstation ARGS` from the checkout, pipes for stdout/stderr."""
    return subprocess.Popen([sys.executable, "-m", "groundstation", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def wait_for_line(proc: subprocess.Popen, text: str, timeout: float = 30.0) -> None:
    """Read proc's stdout until a line containing `text`; on EOF or timeout, the process
    is reaped (killed if need be, its pipes closed) and AssertionError says what it wrote."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            raise AssertionError(f"process ended before {text!r}: {stop(proc)[1]}")
        if text in line:
            return
    raise AssertionError(f"no {text!r} within {timeout} s: {stop(proc)[1]}")


def stop(proc: subprocess.Popen) -> tuple[str, str]:
    if proc.poll() is None:
        proc.kill()
    return proc.communicate(timeout=10)


def run_all(cmds: Sequence[Sequence[str]], timeout: float) -> list[tuple[int, str, str]]:
    """Start every command at once (from the checkout, pipes), wait up to `timeout` s for
    each and return (exit code, stdout, stderr) per command; whatever is still running when
    this returns or raises is killed."""
    procs: list[subprocess.Popen] = []
    try:
        for cmd in cmds:
            procs.append(subprocess.Popen(list(cmd), cwd=ROOT, stdout=subprocess.PIPE,
                                          stderr=subprocess.PIPE, text=True))
        outs = [p.communicate(timeout=timeout) for p in procs]
    finally:
        for p in procs:
            stop(p)
    return [(p.returncode, out, err) for p, (out, err) in zip(procs, outs, strict=True)]


@dataclass
class Seen:
    """The last word of one vehicle on the GCS stream."""

    t: float = 0.0
    armed: bool = False
    mode: str = ""
    landed_state: int = 0
    rel_alt_m: float = float("nan")
    texts: tuple[str, ...] = ()


class Watching:
    """What a watcher offers a test: `vehicles` (sysid → `Seen`) and waits on them."""

    vehicles: dict[int, Seen]

    def wait(self, predicate, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not predicate(self.vehicles):
            assert time.monotonic() < deadline, f"{what}: not within {timeout} s: {self.vehicles}"
            time.sleep(0.05)

    def all_flying(self, n: int, height_m: float = 1.0) -> bool:
        return len(self.vehicles) >= n and all(
            s.armed and s.mode == "OFFBOARD" and s.rel_alt_m > height_m
            for s in list(self.vehicles.values()))

    def all_down(self, n: int) -> bool:
        """Every vehicle heard within 3 s, disarmed and on the ground."""
        now = time.monotonic()
        return len(self.vehicles) >= n and all(
            now - s.t < 3.0 and not s.armed
            and s.landed_state == mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND
            for s in list(self.vehicles.values()))


class GcsWatch(Watching):
    """Listens where the vehicles send their GCS stream (udpin on `port`) in a thread and
    keeps each autopilot's armed flag, PX4 mode, landed state, height above home and
    STATUSTEXTs. It heartbeats as a GCS (2 Hz, to every vehicle heard), as PX4 needs before
    it sends STATUSTEXT on a link (`streams/STATUSTEXT.hpp`)."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=254)
        self.vehicles: dict[int, Seen] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gcs-watch", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        next_heartbeat = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_heartbeat and self.conn.clients:
                self.conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS,
                                             mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4)
                next_heartbeat = time.monotonic() + 0.5
            msg = self.conn.recv_match(blocking=True, timeout=0.1)
            if msg is None or msg.get_srcComponent() != 1:
                continue
            s = self.vehicles.setdefault(msg.get_srcSystem(), Seen())
            kind = msg.get_type()
            if kind == "HEARTBEAT" and msg.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4:
                s.t = time.monotonic()
                s.armed = bool(msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                s.mode = mavutil.interpret_px4_mode(msg.base_mode, msg.custom_mode)
            elif kind == "EXTENDED_SYS_STATE":
                s.landed_state = msg.landed_state
            elif kind == "GLOBAL_POSITION_INT":
                s.rel_alt_m = msg.relative_alt / 1000.0
            elif kind == "STATUSTEXT":
                s.texts = (*s.texts, msg.text)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.conn.close()


class Relay:
    """A UDP cable between a vehicle and its ground-station link that can be cut: the
    vehicle sends to `vehicle_port` (bound here); datagrams go on to `link_port` (where the
    link listens, udpin; a free port when none is given) and the link's replies back to the
    vehicle."""

    def __init__(self, vehicle_port: int, link_port: int | None = None) -> None:
        self.vehicle_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vehicle_side.bind(("127.0.0.1", vehicle_port))
        self.gs_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.gs_side.bind(("127.0.0.1", 0))
        if link_port is None:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
                probe.bind(("127.0.0.1", 0))
                link_port = probe.getsockname()[1]
        self.link_port = link_port
        self.cut = threading.Event()
        self._stop = threading.Event()
        self._vehicle_addr = None
        self._thread = threading.Thread(target=self._run, name="relay", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.vehicle_side, selectors.EVENT_READ)
        sel.register(self.gs_side, selectors.EVENT_READ)
        while not self._stop.is_set():
            for key, _ in sel.select(0.05):
                try:
                    data, addr = key.fileobj.recvfrom(65535)
                except OSError:
                    continue
                if self.cut.is_set():
                    continue
                try:
                    if key.fileobj is self.vehicle_side:
                        self._vehicle_addr = addr
                        self.gs_side.sendto(data, ("127.0.0.1", self.link_port))
                    elif self._vehicle_addr is not None:
                        self.vehicle_side.sendto(data, self._vehicle_addr)
                except OSError:  # the link is gone (its process ended)
                    continue
        sel.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.vehicle_side.close()
        self.gs_side.close()


# ---------------------------------------------------------------------- as processes
def _client_env() -> dict[str, str]:
    path = os.environ.get("PYTHONPATH")
    return {**os.environ, "PYTHONPATH": str(ROOT) + (os.pathsep + path if path else "")}


class WatchProcess(Watching):
    """A `GcsWatch` in a process of its own, started with `prefix` (e.g. a network
    namespace's ``ip netns exec NS``); it prints every vehicle's state each 0.1 s."""

    def __init__(self, port: int, prefix: Sequence[str] = ()) -> None:
        self.vehicles = {}
        self.proc = subprocess.Popen([*prefix, sys.executable, __file__, "watch", str(port)],
                                     stdout=subprocess.PIPE, text=True, env=_client_env())
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            now = time.monotonic()
            for sysid, d in json.loads(line).items():
                age = d.pop("age_s")
                self.vehicles[int(sysid)] = Seen(t=now - age, **{
                    **d, "texts": tuple(d["texts"])})

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(10)
        self._thread.join(5)
        self.proc.stdout.close()


class RelayProcess:
    """`Relay`s (vehicle port → link port) in a process of its own, started with `prefix`;
    `cut()` cuts them all (SIGUSR1)."""

    def __init__(self, pairs: Sequence[tuple[int, int]], prefix: Sequence[str] = ()) -> None:
        self.proc = subprocess.Popen(
            [*prefix, sys.executable, __file__, "relay", *(f"{v}:{k}" for v, k in pairs)],
            stdout=subprocess.PIPE, text=True, env=_client_env())
        wait_for_line(self.proc, "relaying")

    def cut(self) -> None:
        self.proc.send_signal(signal.SIGUSR1)

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(10)
        self.proc.stdout.close()


def _serve(argv: Sequence[str]) -> int:
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    if argv[0] == "watch":
        watch = GcsWatch(int(argv[1]))
        while not stop.wait(0.1):
            now = time.monotonic()
            snapshot = {str(k): {**dataclasses.asdict(v), "age_s": now - v.t}
                        for k, v in list(watch.vehicles.items())}
            for d in snapshot.values():
                del d["t"]
            print(json.dumps(snapshot), flush=True)
        watch.close()
        return 0
    relays = [Relay(*(int(x) for x in pair.split(":"))) for pair in argv[1:]]
    signal.signal(signal.SIGUSR1, lambda *_: [r.cut.set() for r in relays])
    print("relaying", flush=True)
    stop.wait()
    for r in relays:
        r.close()
    return 0


if __name__ == "__main__":
    sys.exit(_serve(sys.argv[1:]))
