"""A real PX4 SITL fleet for the tests: PX4 itself (commander, EKF2, mavlink, failsafes, rate
controller) with SIH, PX4's rigid-body simulator inside the PX4 process.

The fleet comes from the `px4-sitl` launcher (``px4-sitl start N | wait | stop``) found at
$COOPMAV_PX4_SITL (its directory, or the launcher itself) or else at ``../shared/px4-sitl``
beside the repository. Where neither exists, or the machine cannot give the fleet its own
network namespace (root, iproute2, util-linux `unshare`), `unavailable_reason()` says why and
the PX4 tests skip; a COOPMAV_PX4_SITL that names nothing is an error, not a skip.

`Px4Fleet` keeps the fleet out of everybody's way:

- its own network namespace (a unique name, created and deleted by the fleet): PX4's fixed
  ports (offboard link 14580+i → 14540+i, GCS link 18570+i → 14550) exist only in there, and
  every client runs in it too (`Px4Fleet.exec`, `run_coopmav`, `popen_coopmav`);
- its own /tmp: PX4 keeps ``/tmp/px4_lock-<i>`` and ``/tmp/px4-sock-<i>`` per instance number
  (``platforms/posix/src/px4/common/main.cpp``), so instance numbers clash machine-wide
  across namespaces. The launcher runs in a private mount namespace (`unshare --mount`)
  with a tmpfs on /tmp, so this fleet is instances 0..N-1 — sysids 1..N, clients on
  ``udpin://127.0.0.1:14540+k``, exactly what a user of PX4 SITL types — whatever other
  fleets run on the machine. Its state dir (PID files, logs, PX4 working dirs) is therefore
  outside /tmp (under /var/tmp), and the PX4 logs are copied to `log_dir` when it stops;
- the machine to itself among fleets: SIH is PX4's real-time simulator, and two fleets on
  a 2-core machine starve each other's physics and control loops. A fleet holds
  `MACHINE_LOCK` (flock) from start to stop; a fleet of another process (a second copy
  of the suite, a bench) waits for it, saying so, up to `lock_wait_s` (fleets nested in
  one process share the lock);
- priority over other work: PX4 and every client the fleet starts run at nice
  `FLEET_NICE` (a negative niceness needs root, which the namespaces need anyway), so a
  busy machine (the rest of a test suite, a build) slows itself, not the simulated
  vehicles. Elsewhere the PX4 tests would measure the machine's load, not the bridge.
  (PX4's own module threads — sih, the work queues, mavlink — run real-time, SCHED_FIFO
  priority 40–99, which PX4 asks for itself and gets as root, ``ps -L`` shows it; the
  niceness reaches PX4's main thread and the clients.) A failed test reports the load
  its fleet flew under (`Px4Fleet.load_note`, `measure_load`).

Vehicle k (sysid k + 1) starts at `homes_enu[k]` (east, north metres from `PX4_HOME`, PX4's
default home and the launcher's base): a mission flown here takes ``origin: PX4_HOME`` so
its ENU frame is the one the homes are given in (`mission_origin`).

`python tests/px4_sitl.py settle N TIMEOUT`, run in the fleet's namespace by
`Px4Fleet.settle`, listens to PX4's GCS link and prints every vehicle's armed / landed
state, system status and position once all are disarmed on the ground, ready to arm.
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, TextIO

ROOT = Path(__file__).resolve().parents[1]
ENV_VAR = "COOPMAV_PX4_SITL"
FALLBACK = ROOT.parent / "shared" / "px4-sitl"
LAUNCHER = "px4-sitl"

#: PX4's default home (lat °, lon °, alt m AMSL): SIH's PX4_HOME_* defaults and the
#: launcher's base, from which `homes_enu` are offsets.
PX4_HOME = (47.397742, 8.545594, 488.0)
#: Map projection radius PX4 uses for metre-scale offsets (``CONSTANTS_RADIUS_OF_EARTH``).
EARTH_RADIUS_M = 6371000.0
OFFBOARD_PORT = 14540  # instance k's offboard/API link is udpin://127.0.0.1:14540+k
GCS_PORT = 14550  # every instance's GCS link sends here
GCS_LINK_PORT = 18570  # ... from 127.0.0.1:18570+k
PX4_OFFBOARD = 6  # custom main mode (src/modules/commander/px4_custom_mode.h)
PX4_HOLD = (4, 3)  # AUTO.LOITER (main, sub)
#: MAV_STATE_STANDBY: HEARTBEAT.system_status once PX4's pre-flight checks pass.
MAV_STATE_STANDBY = 3
#: One PX4 fleet at a time on this machine (all copies of the suite, benches included).
MACHINE_LOCK = Path("/var/tmp/coopmav-px4-fleet.lock")
#: Niceness of PX4 and the fleet's clients (`nice`): CFS weight 9548 against 1024 at 0.
FLEET_NICE = -10
#: Wall seconds over which `measure_free_cores` watches the machine.
LOAD_WINDOW_S = 1.0
#: What PX4 prints, from then on, once SIH's simulated sensors stop. Its barometer,
#: magnetometer, GPS and battery simulators all run on PX4's hp_default work queue
#: (``src/modules/simulation/sensor_baro_sim/SensorBaroSim.cpp``, ``battery_simulator/``, ...),
#: and once in some twenty suite runs here that queue stopped in one instance mid-flight:
#: "Preflight Fail: No valid data from Baro 0", "... Compass 0", "Battery unhealthy" until
#: PX4 exits, its EKF2 drifting metres off. A simulator fault, not coopmav's: the fleet is
#: rebooted (`idle`) and the flight it spoiled is flown again once (`simulator_faults`).
SIMULATOR_FAULT = "Preflight Fail: No valid data from"


def cpu_jiffies(stat_text: str) -> tuple[int, int]:
    """(all, idle) clock ticks of the machine's CPUs since boot from /proc/stat's text (its
    first, aggregate ``cpu`` line; idle counts iowait too, a core free for work)."""
    fields = stat_text.split("\n", 1)[0].split()
    if not fields or fields[0] != "cpu":
        raise ValueError(f"not /proc/stat: {stat_text[:40]!r}")
    ticks = [int(f) for f in fields[1:9]]  # user nice system idle iowait irq softirq steal
    return sum(ticks), ticks[3] + ticks[4]


def free_cores(before: tuple[int, int], after: tuple[int, int], cores: int) -> float:
    """Cores left idle between two `cpu_jiffies` readings: the idle share of the ticks
    that passed times the number of cores."""
    total, idle = after[0] - before[0], after[1] - before[1]
    if total <= 0 or not 0 <= idle <= total:
        raise ValueError(f"CPU tick counts did not advance: {before} → {after}")
    return cores * idle / total


def measure_free_cores(window_s: float = LOAD_WINDOW_S) -> float:
    """Cores the machine left idle over the next window_s wall seconds (/proc/stat)."""
    stat = Path("/proc/stat")
    before = cpu_jiffies(stat.read_text())
    time.sleep(window_s)
    return free_cores(before, cpu_jiffies(stat.read_text()), os.cpu_count() or 1)


class Px4SitlError(RuntimeError):
    """The PX4 fleet could not be started, reached or stopped (the message says which)."""


def locate_launcher() -> Path | None:
    """The `px4-sitl` launcher: $COOPMAV_PX4_SITL (its directory or the file), else the
    fallback beside the repository; None if there is none. A COOPMAV_PX4_SITL that names
    nothing raises Px4SitlError (a CI misconfiguration must not turn into skipped tests)."""
    given = os.environ.get(ENV_VAR)
    if given:
        p = Path(given)
        launcher = p / LAUNCHER if p.is_dir() else p
        if not launcher.is_file():
            raise Px4SitlError(f"${ENV_VAR}={given}: no {LAUNCHER} launcher there")
        return launcher
    launcher = FALLBACK / LAUNCHER
    return launcher if launcher.is_file() else None


def unavailable_reason() -> str | None:
    """Why a PX4 fleet cannot run here (None: it can)."""
    if locate_launcher() is None:
        return (f"no PX4 SITL: set ${ENV_VAR} to the px4-sitl directory "
                f"(not at {FALLBACK})")
    if not sys.platform.startswith("linux"):
        return "PX4 SITL fleets need Linux network and mount namespaces"
    if os.geteuid() != 0:
        return "PX4 SITL fleets need root (own network and mount namespaces)"
    missing = [tool for tool in ("ip", "unshare", "mount") if shutil.which(tool) is None]
    if missing:
        return f"PX4 SITL fleets need {', '.join(missing)} (iproute2, util-linux)"
    return None


def coopmav_script() -> Path:
    """The `coopmav` console script of the running interpreter's environment."""
    return Path(sys.executable).parent / "coopmav"


def enu_to_geodetic(east_m: float, north_m: float, up_m: float = 0.0) -> tuple[float, float, float]:
    """(lat °, lon °, alt m) of a point east/north/up of `PX4_HOME`, as the launcher and
    SIH compute it (flat earth, PX4's radius; metre-scale offsets)."""
    lat0, lon0, alt0 = PX4_HOME
    return (lat0 + math.degrees(north_m / EARTH_RADIUS_M),
            lon0 + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat0)))),
            alt0 + up_m)


def geodetic_to_enu(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
    """Inverse of `enu_to_geodetic`: (east, north, up) metres from `PX4_HOME`."""
    lat0, lon0, alt0 = PX4_HOME
    return (math.radians(lon_deg - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0)),
            math.radians(lat_deg - lat0) * EARTH_RADIUS_M, alt_m - alt0)


def mission_origin() -> dict[str, float]:
    """The `origin` section of a mission flown on the fleet (the homes' ENU frame)."""
    lat, lon, alt = PX4_HOME
    return {"lat_deg": lat, "lon_deg": lon, "alt_m": alt}


@dataclass(frozen=True)
class VehicleStatus:
    """What PX4 says of one vehicle on its GCS link: armed (HEARTBEAT base_mode),
    landed_state (EXTENDED_SYS_STATE: 1 on ground, 2 in air), system_status (HEARTBEAT),
    p_enu (GLOBAL_POSITION_INT as east, north, up metres from `PX4_HOME`)."""

    sysid: int
    armed: bool
    landed_state: int
    system_status: int
    p_enu: tuple[float, float, float]

    @property
    def idle(self) -> bool:
        """Disarmed, on the ground, pre-flight checks passed: ready for the next flight."""
        return (not self.armed and self.landed_state == 1
                and self.system_status == MAV_STATE_STANDBY)


class Px4Fleet:
    """N PX4 SITL instances in their own network namespace (see the module docstring).

    Args:
        launcher: the `px4-sitl` script (`locate_launcher()`).
        homes_enu: (east, north) metres from `PX4_HOME` of each vehicle's home, one per
            instance (vehicle k has sysid k + 1).
        log_dir: where the PX4 console logs are copied when the fleet stops.
        params: extra PX4 parameters NAME → value for every instance.
        ready_s: seconds each instance may take to say "Ready for takeoff".
        speed_factor: PX4's simulated time per wall second (SIH lockstep,
            PX4_SIM_SPEED_FACTOR; < 1 gives PX4 and its clients room on a loaded machine;
            clients then run their mission clock at the same factor, `speed_args`).
        lock_wait_s: how long `start()` waits for another fleet to release `MACHINE_LOCK`.

    The constructor does nothing but join `made`; `start()` creates the namespace and boots
    PX4, `stop()` stops PX4 and deletes the namespace (always call it: `with Px4Fleet(...)`).
    """

    #: Every fleet this process made, in order (a test's failure report asks the ones it
    #: used whether PX4's simulator failed under them, `simulator_faults`).
    made: ClassVar[list[Px4Fleet]] = []

    def __init__(self, launcher: Path, homes_enu: Sequence[tuple[float, float]],
                 log_dir: Path, *, params: dict[str, float] | None = None,
                 ready_s: float = 90.0, speed_factor: float = 1.0,
                 lock_wait_s: float = 1800.0) -> None:
        if not homes_enu:
            raise ValueError("homes_enu: at least one vehicle")
        if not (math.isfinite(speed_factor) and 0.0 < speed_factor <= 1.0):
            raise ValueError(f"speed_factor must be in (0, 1], got {speed_factor}")
        self.speed_factor = float(speed_factor)
        self.launcher = Path(launcher)
        self.homes_enu = tuple((float(e), float(n)) for e, n in homes_enu)
        self.log_dir = Path(log_dir)
        self.params = dict(params or {})
        self.ready_s = float(ready_s)
        self.lock_wait_s = float(lock_wait_s)
        self._locked = False
        Px4Fleet.made.append(self)
        self.netns = f"coopmav-px4-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        self.state_dir: Path | None = None
        self._netns_made = False
        self.boot_s = math.nan  # wall seconds the last start took to "Ready for takeoff"
        #: (what, cores left idle, cores the fleet used, 1-minute load average), measured
        #: over `LOAD_WINDOW_S` before each boot and flight (`measure_load`).
        self.load: list[tuple[str, float, float, float]] = []

    # ------------------------------------------------------------------ addresses
    @property
    def n(self) -> int:
        return len(self.homes_enu)

    @property
    def sysids(self) -> list[int]:
        return [k + 1 for k in range(self.n)]

    @property
    def urls(self) -> list[str]:
        """Offboard-link URL of each vehicle, to be used inside the namespace."""
        return [f"udpin://127.0.0.1:{OFFBOARD_PORT + k}" for k in range(self.n)]

    @property
    def speed_args(self) -> list[str]:
        """`coopmav fly` / `agent` options that run the mission clock at PX4's speed."""
        return ["--speed-factor", f"{self.speed_factor:g}"]

    def exec(self, cmd: Sequence[str]) -> list[str]:
        """`cmd` run inside the fleet's network namespace, at the fleet's priority."""
        return ["nice", "-n", str(FLEET_NICE), "ip", "netns", "exec", self.netns,
                *map(str, cmd)]

    # ------------------------------------------------------------------ load
    def measure_load(self, what: str) -> None:
        """Record the load now, before `what`: the cores the machine leaves idle, those
        the fleet itself uses meanwhile (its processes, all in its namespace) and the load
        average (`load`, `load_note`)."""
        own0 = self._own_ticks()
        free = measure_free_cores()
        own = (self._own_ticks() - own0) / os.sysconf("SC_CLK_TCK") / LOAD_WINDOW_S
        self.load.append((what, free, max(0.0, own), os.getloadavg()[0]))

    def _own_ticks(self) -> int:
        """CPU clock ticks used so far by the processes in the fleet's namespace."""
        if not self._netns_made:
            return 0
        pids = subprocess.run(["ip", "netns", "pids", self.netns], capture_output=True,
                              text=True, check=False).stdout.split()
        ticks = 0
        for pid in pids:
            try:
                fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
            except OSError:
                continue  # ended meanwhile
            ticks += int(fields[11]) + int(fields[12])  # utime, stime
        return ticks

    def load_note(self) -> str:
        """The load this fleet flew under, for a failure report: its speed and, for the
        last boots and flights, the cores idle and the fleet's own just before, and the
        load average."""
        seen = "; ".join(f"{what}: {free:.2f} idle, fleet {own:.2f}, load average {load1:.1f}"
                         for what, free, own, load1 in self.load[-8:])
        return (f"PX4 speed factor {self.speed_factor:g}, {os.cpu_count()} cores; "
                f"{seen or 'no load measured'}")

    # ------------------------------------------------------------------ lifecycle
    def _env(self) -> dict[str, str]:
        return {**os.environ, "PX4_SITL_NETNS": self.netns, "PX4_SITL_FIRST": "0",
                "PX4_SITL_STATE": str(self.state_dir),
                "PX4_SITL_LAT0": repr(PX4_HOME[0]), "PX4_SITL_LON0": repr(PX4_HOME[1]),
                "PX4_SITL_ALT0": repr(PX4_HOME[2]),
                "PX4_SITL_HOMES_ENU": ";".join(f"{e:g},{n:g}" for e, n in self.homes_enu),
                "PX4_SITL_PARAMS": " ".join(f"{k}={v:g}" for k, v in self.params.items()),
                "PX4_SITL_READY_S": f"{self.ready_s / self.speed_factor:g}",
                "PX4_SIM_SPEED_FACTOR": f"{self.speed_factor:g}"}

    def _launcher(self, *args: str, private_tmp: bool = False,
                  timeout: float = 60.0) -> subprocess.CompletedProcess:
        launcher = self.launcher
        if private_tmp and Path("/tmp") in launcher.resolve().parents:
            # The private tmpfs hides /tmp: run a copy of the launcher kept in the state dir.
            copy = Path(self.state_dir) / "launcher"
            if not copy.exists():
                shutil.copytree(launcher.resolve().parent, copy)
            launcher = copy / launcher.name
        cmd = ["nice", "-n", str(FLEET_NICE), str(launcher), *args]
        if private_tmp:
            # PX4 and everything it starts live in this mount namespace: its /tmp (lock
            # files, daemon sockets) is a tmpfs of its own.
            cmd = ["unshare", "--mount", "--propagation", "private", "--", "sh", "-c",
                   'mount -t tmpfs -o size=64m,mode=1777 coopmav-px4 /tmp && exec "$@"',
                   "sh", *cmd]
        try:
            return subprocess.run(cmd, env=self._env(), cwd=self.state_dir, text=True,
                                  capture_output=True, timeout=timeout, check=False)
        except subprocess.TimeoutExpired as exc:
            raise Px4SitlError(f"{LAUNCHER} {' '.join(args)}: no answer in {timeout:g} s") \
                from exc

    def start(self, before_boot: Callable[[], None] | None = None) -> Px4Fleet:
        """Create the namespace, boot every instance, wait until all are ready.
        before_boot runs once the namespace is up, before PX4 starts (a client that must
        hear PX4 boot)."""
        if self.state_dir is not None:
            raise Px4SitlError("fleet already started")
        _MACHINE.acquire(self.lock_wait_s)
        self._locked = True
        root = Path("/var/tmp") if Path("/var/tmp").is_dir() else Path.home() / ".cache"
        self.state_dir = Path(tempfile.mkdtemp(prefix="coopmav-px4-", dir=root))
        try:
            _run(["ip", "netns", "add", self.netns])
            self._netns_made = True
            _run(self.exec(["ip", "link", "set", "lo", "up"]))
            self._extract()
            if before_boot is not None:
                before_boot()
            self._boot()
        except BaseException:
            self.stop()
            raise
        return self

    def _extract(self) -> None:
        """Unpack the PX4 build once (`px4-sitl path`), serialised across fleets."""
        cache = Path(os.environ.get("PX4_SITL_CACHE", Path.home() / ".cache" / "px4-sitl"))
        cache.parent.mkdir(parents=True, exist_ok=True)
        with open(cache.parent / "px4-sitl.extract.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            r = self._launcher("path", timeout=120.0)
        if r.returncode != 0:
            raise Px4SitlError(f"{LAUNCHER} path: {r.stderr.strip() or r.stdout.strip()}")

    def _boot(self) -> None:
        self.measure_load("boot")
        t0 = time.monotonic()
        r = self._launcher("start", str(self.n), private_tmp=True)
        if r.returncode != 0:
            raise Px4SitlError(f"{LAUNCHER} start {self.n}: {r.stderr.strip()}")
        r = self._launcher("wait", timeout=self.ready_s / self.speed_factor * self.n + 30.0)
        if r.returncode != 0:
            raise Px4SitlError(f"{LAUNCHER} wait: {r.stdout.strip()[-2000:]} "
                               f"{r.stderr.strip()}")
        self.boot_s = time.monotonic() - t0

    def restart(self) -> None:
        """Stop PX4 and boot it again at the homes (the namespace stays)."""
        self._stop_px4()
        self._boot()

    def _stop_px4(self) -> None:
        if self.state_dir is None:
            return
        # SIGTERM to every instance at once (each takes a second or two to close its log),
        # then the launcher's stop, which waits for each and cleans its PID files.
        for pid_file in (self.state_dir / "run").glob("px4_*.pid"):
            try:
                os.kill(int(pid_file.read_text()), 15)
            except (ProcessLookupError, ValueError, OSError):
                pass
        self._launcher("stop")
        # Anything still running in the namespace is this fleet's (the name is unique).
        if self._netns_made:
            pids = subprocess.run(["ip", "netns", "pids", self.netns], capture_output=True,
                                  text=True, check=False).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), 9)
                except (ProcessLookupError, ValueError):
                    pass

    def stop(self) -> None:
        """Stop PX4, delete the namespace, keep the PX4 logs in `log_dir`. Idempotent."""
        try:
            self._stop_px4()
        finally:
            if self._netns_made:
                subprocess.run(["ip", "netns", "delete", self.netns], capture_output=True,
                               check=False)
                self._netns_made = False
            if self.state_dir is not None:
                logs = self.state_dir / "logs"
                if logs.is_dir():
                    shutil.copytree(logs, self.log_dir, dirs_exist_ok=True)
                shutil.rmtree(self.state_dir, ignore_errors=True)
                self.state_dir = None
            if self._locked:
                _MACHINE.release()
                self._locked = False

    def __enter__(self) -> Px4Fleet:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ clients
    def client_env(self) -> dict[str, str]:
        """The environment for clients: the checkout under test first on PYTHONPATH,
        whatever the environment's editable install points at."""
        path = os.environ.get("PYTHONPATH")
        return {**os.environ, "PYTHONPATH": str(ROOT) + (os.pathsep + path if path else "")}

    def run_coopmav(self, args: Sequence[str], *, timeout: float,
                    cwd: Path | None = None) -> subprocess.CompletedProcess:
        """`coopmav ARGS` inside the namespace; output captured, killed after `timeout` s."""
        return subprocess.run(self.exec([coopmav_script(), *args]), env=self.client_env(),
                              cwd=cwd or ROOT, text=True, capture_output=True,
                              timeout=timeout, check=False)

    def popen_coopmav(self, args: Sequence[str], *, cwd: Path | None = None) -> subprocess.Popen:
        """`coopmav ARGS` started inside the namespace (stdout/stderr piped)."""
        return subprocess.Popen(self.exec([coopmav_script(), *args]), env=self.client_env(),
                                cwd=cwd or ROOT, text=True, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE)

    def settle(self, timeout: float = 30.0) -> list[VehicleStatus]:
        """Block until every vehicle is disarmed on the ground with its checks passed (PX4
        auto-disarms a few seconds after landing; a vehicle left in OFFBOARD is switched to
        HOLD, see `_settle`); their statuses, by sysid. Raises Px4SitlError with the last
        statuses seen at the timeout (PX4 seconds)."""
        timeout /= self.speed_factor
        r = subprocess.run(self.exec([sys.executable, Path(__file__).resolve(), "settle",
                                      str(self.n), f"{timeout:g}"]),
                           capture_output=True, text=True, timeout=timeout + 30.0, check=False)
        try:
            statuses = [VehicleStatus(**{**s, "p_enu": tuple(s["p_enu"])})
                        for s in json.loads(r.stdout)]
        except (json.JSONDecodeError, TypeError, KeyError) as exc:
            raise Px4SitlError(f"fleet status: {r.stdout.strip()} {r.stderr.strip()}") \
                from exc
        if r.returncode != 0:
            raise Px4SitlError(f"not every vehicle disarmed on the ground within "
                               f"{timeout:g} s: {statuses}")
        return statuses

    def simulator_faults(self) -> list[str]:
        """The console lines, since each instance booted, saying SIH's simulated sensors
        stopped (`SIMULATOR_FAULT`), as "px4_<instance>: <line>"; empty when none did."""
        logs = self.state_dir / "logs" if self.state_dir is not None else self.log_dir
        return [f"{log.stem}: {line.strip()}" for log in sorted(logs.glob("px4_*.log"))
                for line in log.read_text(errors="replace").splitlines()
                if SIMULATOR_FAULT in line]

    def heal(self) -> str | None:
        """Reboot the fleet if an instance's simulated sensors stopped (`simulator_faults`);
        what was seen, or None if nothing was."""
        faults = self.simulator_faults()
        if not faults or self.state_dir is None:
            return None
        self.restart()
        return f"PX4 rebooted: its simulated sensors had stopped ({faults[0]})"

    def idle(self, *, at_homes: bool) -> list[VehicleStatus]:
        """Every vehicle disarmed on the ground (`settle`), the fleet rebooted first if an
        instance's simulated sensors stopped (`heal`); with at_homes, rebooted too if an
        earlier flight left a vehicle away from its home. Then the load is measured, for the
        flight that follows (`measure_load`)."""
        self.heal()
        statuses = self.settle()
        if at_homes and not self.at_homes(statuses):
            self.restart()
            statuses = self.settle()
        self.measure_load("flight")
        return statuses

    def at_homes(self, statuses: Sequence[VehicleStatus], tol_m: float = 1.0) -> bool:
        """True if every vehicle stands within tol_m (horizontally) of its home."""
        return len(statuses) == self.n and all(
            math.hypot(s.p_enu[0] - h[0], s.p_enu[1] - h[1]) <= tol_m
            for s, h in zip(statuses, self.homes_enu, strict=True))


class _MachineLock:
    """`MACHINE_LOCK`, held by this process while any of its fleets runs: the first
    `acquire` takes the flock, waiting up to wait_s for the process that holds it (whose
    pid the file names, said on stderr); fleets nested in this process share it (a test
    that starts its own fleet beside its module's); the last `release` lets it go."""

    def __init__(self) -> None:
        self._file: TextIO | None = None
        self._count = 0

    def acquire(self, wait_s: float) -> None:
        if self._file is None:
            self._file = self._take(wait_s)
        self._count += 1

    def release(self) -> None:
        self._count -= 1
        if self._count == 0 and self._file is not None:
            self._file.close()  # releases the flock
            self._file = None

    @staticmethod
    def _take(wait_s: float) -> TextIO:
        lock = open(MACHINE_LOCK, "a+")
        deadline = time.monotonic() + wait_s
        said = False
        while True:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    lock.close()
                    raise Px4SitlError(f"another PX4 fleet held {MACHINE_LOCK} for over "
                                       f"{wait_s:g} s") from None
                if not said:
                    lock.seek(0)
                    holder = lock.read().strip() or "?"
                    print(f"px4_sitl: waiting for the PX4 fleet of pid {holder} on this "
                          f"machine ({MACHINE_LOCK})", file=sys.stderr, flush=True)
                    said = True
                time.sleep(0.5)
        lock.seek(0)
        lock.truncate()
        lock.write(f"{os.getpid()}\n")
        lock.flush()
        return lock


_MACHINE = _MachineLock()


def _run(cmd: Sequence[str]) -> None:
    r = subprocess.run(list(cmd), capture_output=True, text=True, check=False)
    if r.returncode != 0:
        raise Px4SitlError(f"{' '.join(cmd)}: {r.stderr.strip()}")


# ---------------------------------------------------------------------- fleet status
def _settle(n: int, timeout_s: float) -> int:
    """Listen on the GCS port (PX4 sends every instance's GCS link there) until all n
    vehicles are idle, then print their statuses as JSON (exit 0; at the timeout, the last
    statuses and exit 1).

    A vehicle disarmed on the ground in a mode it cannot arm in gets DO_SET_MODE HOLD, what
    an operator does between flights: after "Disarmed by landing" PX4 returns to the last
    user mode that allows arming (``src/modules/commander/UserModeIntention.cpp``
    `onDisarm`), which after a coopmav flight is OFFBOARD — with no setpoint stream, so its
    health checks fail (system_status UNINIT) until the mode changes."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink.dialects.v20 import common as mavlink

    out = mavlink.MAVLink(_Datagram(), srcSystem=255,
                          srcComponent=mavlink.MAV_COMP_ID_MISSIONPLANNER)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", GCS_PORT))
    sock.settimeout(0.2)
    seen: dict[int, dict] = {}
    hold_sent: dict[int, float] = {}
    deadline = time.monotonic() + timeout_s

    def statuses() -> list[dict]:
        return [{k: v for k, v in seen[s].items() if k != "custom_mode"} for s in sorted(seen)
                if None not in seen[s].values()]

    while time.monotonic() < deadline:
        try:
            data = sock.recv(65535)
        except TimeoutError:
            continue
        for msg in parser.parse_buffer(data) or ():
            sysid, kind = msg.get_srcSystem(), msg.get_type()
            if msg.get_srcComponent() != 1 or not 1 <= sysid <= n:
                continue
            s = seen.setdefault(sysid, dict.fromkeys(
                ("sysid", "armed", "landed_state", "system_status", "p_enu", "custom_mode")))
            s["sysid"] = sysid
            if kind == "HEARTBEAT":
                s["armed"] = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                s["system_status"] = msg.system_status
                s["custom_mode"] = msg.custom_mode
            elif kind == "EXTENDED_SYS_STATE":
                s["landed_state"] = msg.landed_state
            elif kind == "GLOBAL_POSITION_INT":
                s["p_enu"] = geodetic_to_enu(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
            main_mode = ((s["custom_mode"] or 0) >> 16) & 0xFF
            if (s["armed"] is False and s["landed_state"] == 1 and main_mode == PX4_OFFBOARD
                    and time.monotonic() - hold_sent.get(sysid, -math.inf) > 1.0):
                out.file.buf = b""
                out.command_long_send(sysid, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                      mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *PX4_HOLD,
                                      0, 0, 0, 0)
                sock.sendto(out.file.buf, ("127.0.0.1", GCS_LINK_PORT + sysid - 1))
                hold_sent[sysid] = time.monotonic()
        done = statuses()
        if len(done) == n and all(VehicleStatus(**s).idle for s in done):
            print(json.dumps(done))
            return 0
    print(json.dumps(statuses()))
    return 1


class _Datagram:
    """pymavlink's output file: collects one message's bytes."""

    buf = b""

    def write(self, data: bytes) -> None:
        self.buf += data


if __name__ == "__main__":
    if len(sys.argv) != 4 or sys.argv[1] != "settle":
        sys.exit("usage: python tests/px4_sitl.py settle N TIMEOUT_S")
    sys.exit(_settle(int(sys.argv[2]), float(sys.argv[3])))
