"""Start and stop a fleet of mock PX4 vehicles from Python (and, via ``cli``, from a shell).

One ``Fleet`` steps every vehicle together in one thread: each physics tick (250 Hz of sim
time) it drains the UDP links, advances every ``Commander``, computes the vectorised
``FlightControl`` commands, integrates ``QuadrotorSim`` and emits due telemetry.
Simulation time drives ``time_boot_ms``; ``speed_factor`` > 1 runs faster than real time
and ``math.inf`` runs as fast as the CPU allows. Wall time comes from an injected clock.

    with Fleet(FleetConfig(n_vehicles=2, ports=PortPlan(...), speed_factor=5.0)) as fleet:
        fleet.urls()      # ["udpin://127.0.0.1:14540", ...]

Every vehicle has its own home: ``layout`` puts spawn points (metres north/east of the
fleet ``origin``) on a line, a square perimeter, a circle or a grid; LOCAL_POSITION_NED of
vehicle i is relative to its own home (its GPS_GLOBAL_ORIGIN), GLOBAL_POSITION_INT is
absolute, as with PX4 SITL instances spawned apart.
"""

from __future__ import annotations

import math
import selectors
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from sitl_mock.autopilot import PHYSICS_PARAMS, Commander, FlightControl, SetpointTable
from sitl_mock.defaults import BOOT_S
from sitl_mock.dynamics import QuadrotorParams, QuadrotorSim
from sitl_mock.endpoint import (
    PACKED_DATAGRAM_BYTES,
    MavLink,
    PortPlan,
    StreamSchedule,
    TelemetryFrame,
    VehicleEndpoint,
)
from sitl_mock.estimate import PX4_LIKE, EstimateError, EstimateErrorParams
from sitl_mock.geo import GeoOrigin

DEFAULT_ORIGIN = GeoOrigin(47.397742, 8.545594, 488.0)
"""PX4 SITL's default home (PX4_HOME_LAT/LON/ALT, Zürich)."""
MAX_VEHICLES = 250
"""Largest fleet (system ids 1..250, as PX4's MAV_SYS_ID range)."""
BEHIND_FACTOR = 0.9
"""The fleet is behind real time over a window when it advanced less than this fraction
of the sim time its speed factor asks for."""
BEHIND_WINDOW_S = 1.0
"""Wall seconds over which the pace is measured."""
BEHIND_REPEAT_S = 10.0
"""While behind, the warning is repeated this often (wall s)."""


@dataclass
class PaceRecord:
    """What the fleet measured of its own pace (`Fleet.pace`): measured windows, those in
    which it fell behind real time (`BEHIND_FACTOR`), the wall seconds spent behind, the
    least achieved fraction of the requested speed, and the warnings it gave."""

    windows: int = 0
    behind_windows: int = 0
    behind_s: float = 0.0
    min_factor: float = math.inf
    warnings: int = 0

    @property
    def fell_behind(self) -> bool:
        return self.behind_windows > 0

    def summary(self) -> str:
        """One line for the user, e.g. "behind real time for 12.0 s, at worst 0.50× the
        requested speed"."""
        if not self.fell_behind:
            return "kept real time"
        return (f"behind real time for {self.behind_s:.1f} s, at worst "
                f"{self.min_factor:.2f}x the requested speed")

def layout_offsets(spec: str, n: int) -> list[tuple[float, float]]:
    """Spawn points (north_m, east_m) for ``n`` vehicles from ``"kind:size"``.

    ``line:d`` — along east, ``d`` m apart; ``square:s`` — evenly on the perimeter of an
    ``s`` × ``s`` square centred on the origin (corners first, as in thesis ch. 6);
    ``circle:r`` — evenly on a circle of radius ``r``; ``grid:d`` — square grid, pitch ``d``.
    """
    kind, _, size_text = spec.partition(":")
    try:
        size = float(size_text)
    except ValueError:
        raise ValueError(f"layout {spec!r}: expected kind:metres, e.g. square:40") from None
    if not (math.isfinite(size) and size > 0.0):
        raise ValueError(f"layout {spec!r}: size must be a positive number of metres")
    if n < 1:
        raise ValueError(f"layout needs at least one vehicle, got {n}")
    if kind == "line":
        return [(0.0, size * i) for i in range(n)]
    if kind == "circle":
        return [(size * math.cos(2 * math.pi * i / n), size * math.sin(2 * math.pi * i / n))
                for i in range(n)]
    if kind == "grid":
        cols = math.ceil(math.sqrt(n))
        return [(size * (i // cols), size * (i % cols)) for i in range(n)]
    if kind == "square":
        h = size / 2.0
        corners = [(h, -h), (h, h), (-h, h), (-h, -h)]
        out = []
        for i in range(n):
            s = 4.0 * i / n
            edge, frac = int(s) % 4, s - int(s)
            (n0, e0), (n1, e1) = corners[edge], corners[(edge + 1) % 4]
            out.append((n0 + frac * (n1 - n0), e0 + frac * (e1 - e0)))
        return out
    raise ValueError(f"layout {spec!r}: kind must be line, square, circle or grid")


@dataclass(frozen=True)
class FleetConfig:
    """Everything a fleet needs; every field has a PX4-SITL-like default.

    ``spawn_ne`` (north_m, east_m per vehicle) overrides ``layout``; ``homes_lla`` (lat_deg,
    lon_deg, alt_m AMSL per vehicle) overrides both: the spawn point is the home projected
    into the origin's plane and the vehicle's ground sits at its own home altitude.
    ``params`` are PX4 parameter overrides applied to every vehicle; ``speed_factor`` may be
    ``math.inf``. ``datagram_bytes`` is how far messages of one tick share a UDP datagram
    (0 = one message per datagram, as PX4 sends them; see ``endpoint``). ``signing_key``
    signs every vehicle's links; ``signing_keys`` ((sysid, key) pairs) gives vehicles keys
    of their own (a vehicle with neither is unsigned). ``boot_s``: sim seconds each vehicle
    reports UNINIT and refuses to arm, as PX4 does while booting. ``estimate``: the EKF2-like
    error of what each vehicle reports and flies on (``estimate.PX4_LIKE``, fitted to PX4
    SITL; ``estimate.IDEAL`` reports the truth).
    """

    n_vehicles: int = 1
    layout: str = "line:2"
    spawn_ne: tuple[tuple[float, float], ...] | None = None
    homes_lla: tuple[tuple[float, float, float], ...] | None = None
    origin: GeoOrigin = DEFAULT_ORIGIN
    ports: PortPlan = field(default_factory=PortPlan)
    speed_factor: float = 1.0
    seed: int = 0
    physics: QuadrotorParams = field(default_factory=QuadrotorParams)
    params: tuple[tuple[str, float], ...] = ()
    signing_key: bytes | None = None
    signing_keys: tuple[tuple[int, bytes], ...] = ()
    datagram_bytes: int = PACKED_DATAGRAM_BYTES
    physics_rate_hz: float = 250.0
    boot_s: float = BOOT_S
    estimate: EstimateErrorParams = PX4_LIKE

    def __post_init__(self) -> None:
        if not isinstance(self.n_vehicles, int) or not 1 <= self.n_vehicles <= MAX_VEHICLES:
            raise ValueError(f"n_vehicles must be an int in [1, {MAX_VEHICLES}], got "
                             f"{self.n_vehicles!r}")
        if not (self.speed_factor > 0.0):
            raise ValueError(f"speed_factor must be > 0 (inf = unbounded), got {self.speed_factor}")
        if not (math.isfinite(self.physics_rate_hz) and self.physics_rate_hz >= 250.0):
            raise ValueError("physics_rate_hz must be >= 250 (RK4 at >= 250 Hz)")
        if self.spawn_ne is not None and len(self.spawn_ne) != self.n_vehicles:
            raise ValueError(f"spawn_ne must have {self.n_vehicles} (north, east) pairs")
        if self.homes_lla is not None and (
                len(self.homes_lla) != self.n_vehicles
                or not all(len(h) == 3 and all(math.isfinite(x) for x in h)
                           for h in self.homes_lla)):
            raise ValueError(f"homes_lla must have {self.n_vehicles} finite (lat, lon, alt)")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ValueError("signing_key must be 32 bytes")
        for sysid, key in self.signing_keys:
            if not 1 <= sysid <= self.n_vehicles or len(key) != 32:
                raise ValueError(f"signing_keys: ({sysid}, key) needs a sysid in "
                                 f"1..{self.n_vehicles} and a 32-byte key")
        if not isinstance(self.datagram_bytes, int) or not 0 <= self.datagram_bytes <= 65507:
            raise ValueError("datagram_bytes must be an int in [0, 65507] (0 = one message "
                             f"per datagram, as PX4), got {self.datagram_bytes!r}")
        layout_offsets(self.layout, self.n_vehicles)   # validates the spec
        if not (math.isfinite(self.boot_s) and self.boot_s >= 0.0):
            raise ValueError(f"boot_s must be finite and >= 0, got {self.boot_s}")


class Fleet:
    """``n`` mock PX4 vehicles stepped together; see the module docstring.

    Constructing does no I/O; ``start()`` binds the sockets and runs the loop in a thread,
    ``stop()`` ends it (also ``with Fleet(...)``). ``open()`` + ``tick()`` step it by hand.
    """

    def __init__(self, config: FleetConfig | None = None, *,
                 wall_clock: Callable[[], float] = time.monotonic,
                 unix_time: Callable[[], float] = time.time,
                 on_behind: Callable[[str], None] | None = None) -> None:
        self.config = cfg = config if config is not None else FleetConfig()
        self.pace = PaceRecord()
        """How the loop kept real time (`run` measures it)."""
        self._on_behind = on_behind
        n = cfg.n_vehicles
        self.n = n
        self.dt_s = 1.0 / cfg.physics_rate_hz
        self._wall_clock = wall_clock
        spawn: Sequence[Sequence[float]]
        if cfg.homes_lla is not None:
            lla = np.array(cfg.homes_lla, dtype=float)
            spawn = cfg.origin.to_ned(lla[:, 0], lla[:, 1], cfg.origin.alt_m)[:, :2].tolist()
        elif cfg.spawn_ne is not None:
            spawn = cfg.spawn_ne
        else:
            spawn = layout_offsets(cfg.layout, n)
        self.spawn_ned = np.array([[float(a), float(b), 0.0] for a, b in spawn])
        if not np.all(np.isfinite(self.spawn_ned)):
            raise ValueError("spawn_ne must be finite")
        self.sim = QuadrotorSim(n, cfg.physics, seed=cfg.seed, dt_max_s=self.dt_s)
        self.estimate = EstimateError(n, cfg.estimate, seed=cfg.seed)
        for i in range(n):
            self.sim.reset(i, self.spawn_ned[i])
        self.table = SetpointTable(n)
        self.control = FlightControl(n)
        p = cfg.physics
        base = {"MPC_THR_HOVER": p.hover_thrust_norm,
                **{name: getattr(p, field) for name, field in PHYSICS_PARAMS.items()}}
        overrides = {**base, **dict(cfg.params)}
        home_lat, home_lon, _ = cfg.origin.to_geodetic(self.spawn_ned)
        home_alt = ([h[2] for h in cfg.homes_lla] if cfg.homes_lla is not None
                    else [cfg.origin.alt_m] * n)
        self.commanders = [Commander(i, self.table, overrides, home_alt_m=home_alt[i],
                                     boot_s=cfg.boot_s)
                           for i in range(n)]
        self.schedule = StreamSchedule()
        self._outbox: list[MavLink] = []
        self.endpoints = [
            VehicleEndpoint(c, cfg.ports, self.schedule, outbox=self._outbox,
                            signing_key=dict(cfg.signing_keys).get(c.sysid, cfg.signing_key),
                            datagram_bytes=cfg.datagram_bytes,
                            unix_time=unix_time,
                            on_param_set=self._physics_setter(c.instance))
            for c in self.commanders
        ]
        self._homes = (home_lat.tolist(), home_lon.tolist(), [float(a) for a in home_alt])
        self._max_thrust = np.array([self.sim.params(i).max_thrust_n for i in range(n)])
        self._selector: selectors.BaseSelector | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._frame: TelemetryFrame | None = None
        self._ticked = threading.Condition()
        self._run_span: tuple[float, float, float, float] | None = None
        self.error: BaseException | None = None

    # ------------------------------------------------------------ lifecycle
    def open(self) -> None:
        """Bind every vehicle's UDP links (127.0.0.1 only)."""
        if self._selector is not None:
            return
        opened = []
        try:
            for ep in self.endpoints:
                ep.open()
                opened.append(ep)
        except OSError:
            for ep in opened:
                ep.close()
            raise
        self._selector = selectors.DefaultSelector()
        for ep in self.endpoints:
            for link in ep.links:
                if link.sock is not None:   # each is bound once its endpoint opened
                    self._selector.register(link.sock, selectors.EVENT_READ, (ep, link))

    def close(self) -> None:
        if self._selector is not None:
            self._selector.close()
            self._selector = None
        for ep in self.endpoints:
            ep.close()

    def start(self) -> Fleet:
        """Open the links and run the loop in a background thread."""
        self.open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run_guarded, name="sitl_mock", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the loop thread and close every socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.close()

    def __enter__(self) -> Fleet:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def urls(self) -> list[str]:
        """Client connection URL of each vehicle (MAVSDK/pymavlink ``udpin://``)."""
        return [self.config.ports.client_url(i) for i in range(self.n)]

    @property
    def t_s(self) -> float:
        return self.sim.t_s

    @property
    def realtime_factor(self) -> float | None:
        """Simulated seconds per wall second over the last ``run``, divided by
        ``speed_factor``: 1 when the fleet kept its pace, below 1 when the CPU could not
        (None before it ran, and for an unbounded fleet)."""
        if self._run_span is None or math.isinf(self.config.speed_factor):
            return None
        wall0, sim0, wall1, sim1 = self._run_span
        if wall1 <= wall0:
            return None
        return (sim1 - sim0) / (wall1 - wall0) / self.config.speed_factor

    @property
    def running(self) -> bool:
        """The loop thread is stepping the simulation."""
        return (self._thread is not None and self._thread.is_alive()
                and not self._stop.is_set())

    def clock(self) -> SimClock:
        """A mission clock that runs on this fleet's simulation time (see `SimClock`)."""
        return SimClock(self)

    def _physics_setter(self, i: int) -> Callable[[str, float], None]:
        def apply(name: str, value: float) -> None:
            field_name = PHYSICS_PARAMS.get(name)
            if field_name is not None:
                change: dict[str, Any] = {field_name: value}
                self.sim.set_params(i, replace(self.sim.params(i), **change))
                self._max_thrust[i] = self.sim.params(i).max_thrust_n
        return apply

    # ------------------------------------------------------------ loop
    def _run_guarded(self) -> None:
        try:
            self.run(self._stop)
        except BaseException as exc:   # surfaced to the owner through .error
            self.error = exc
            raise

    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        """Tick until ``stop`` is set (or ``duration_s`` of sim time passed), paced at
        ``speed_factor`` × real time; if the CPU falls > 0.5 s behind, pacing restarts.

        The pace is measured over every ``BEHIND_WINDOW_S`` of wall time (`pace`); when the
        fleet advanced less than ``BEHIND_FACTOR`` of the requested sim time it is behind
        real time: it says so (``on_behind`` and a STATUSTEXT warning from every vehicle,
        repeated every ``BEHIND_REPEAT_S`` while it lasts) — a mock that falls behind
        sends heartbeats and telemetry late, and a client must not take that for PX4."""
        speed = self.config.speed_factor
        wall0, sim0 = self._wall_clock(), self.sim.t_s
        self._run_span = (wall0, sim0, wall0, sim0)
        win_wall, win_sim = wall0, sim0
        next_warning = -math.inf
        end = math.inf if duration_s is None else sim0 + duration_s
        while not stop.is_set() and self.sim.t_s < end - 1e-9:
            self.tick()
            wall = self._wall_clock()
            self._run_span = (*self._run_span[:2], wall, self.sim.t_s)
            if math.isinf(speed):
                continue
            if wall - win_wall >= BEHIND_WINDOW_S:
                factor = (self.sim.t_s - win_sim) / speed / (wall - win_wall)
                if self._record_pace(factor, wall - win_wall) and wall >= next_warning:
                    self._warn_behind(factor)
                    next_warning = wall + BEHIND_REPEAT_S
                win_wall, win_sim = wall, self.sim.t_s
            ahead = (self.sim.t_s - sim0) / speed - (wall - wall0)
            if ahead > 0.0:
                stop.wait(ahead)
            elif ahead < -0.5:
                wall0, sim0 = self._wall_clock(), self.sim.t_s

    def _record_pace(self, factor: float, window_s: float) -> bool:
        """Record one window's achieved fraction of the requested speed; True if behind."""
        pace = self.pace
        pace.windows += 1
        pace.min_factor = min(pace.min_factor, factor)
        if factor >= BEHIND_FACTOR:
            return False
        pace.behind_windows += 1
        pace.behind_s += window_s
        return True

    def _warn_behind(self, factor: float) -> None:
        speed = self.config.speed_factor
        text = (f"sitl_mock: behind real time: {factor * speed:.2f}x instead of "
                f"{speed:g}x ({self.n} vehicles)")
        self.pace.warnings += 1
        for ep in self.endpoints:
            ep.status_text(4, text)   # MAV_SEVERITY_WARNING
        if self._on_behind is not None:
            self._on_behind(text)

    def tick(self) -> None:
        """One physics step of the whole fleet, with MAVLink I/O."""
        sim, dt = self.sim, self.dt_s
        self._frame = None
        if self._selector is not None:
            events = self._selector.select(0)
            if events:
                frame = self.frame()
                for key, _ in events:
                    ep, link = key.data
                    for msg in link.receive():
                        try:
                            ep.handle(link, msg, frame)
                        except Exception as exc:   # a hostile message must not stop the fleet
                            link.counters.handler_errors += 1
                            link.counters.last_error = f"{msg.get_type()}: {exc!r}"
        t = sim.t_s
        # PX4's commander and controllers run on the estimate, as they do on EKF2's output.
        p_hat, v, R = self.estimate.apply(sim.p_ned, sim.v_ned, sim.R_ned_frd)
        p_loc = p_hat - self.spawn_ned
        yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0]).tolist()
        on_ground = sim.on_ground.tolist()
        thrust_frac = (sim.thrust_n / self._max_thrust).tolist()
        p_list = p_loc.tolist()
        for i, c in enumerate(self.commanders):
            c.update(t, dt, p_list[i], yaw[i], on_ground[i], thrust_frac[i])
        omega_sp, thrust_sp = self.control.compute(self.table, p_loc, v, R, sim.on_ground, dt)
        sim.step(dt, omega_sp, thrust_sp)
        self.estimate.step(dt)
        self._frame = None
        for ep in self.endpoints:
            if ep.commander.has_status_texts:
                ep.queue_status_texts()
        self.schedule.emit(sim.t_s, self.frame)
        outbox = self._outbox
        for link in outbox:   # one datagram per link and tick, more only past the MTU
            link.flush()
        outbox.clear()
        with self._ticked:
            self._ticked.notify_all()

    def frame(self) -> TelemetryFrame:
        """Observed states of the fleet now, built once per tick on first use."""
        if self._frame is None:
            obs = self.sim.observe_all()
            p, v, R = self.estimate.apply(obs.p_ned, obs.v_ned, obs.R_ned_frd)
            self._frame = TelemetryFrame(replace(obs, p_ned=p, v_ned=v, R_ned_frd=R),
                                         self.spawn_ned,
                                         self.config.origin, self._max_thrust, self._homes)
        return self._frame


class SimClock:
    """A fleet's simulation time as a mission clock: ``now()`` in simulated seconds,
    ``sleep_until(t)`` returns once the fleet's loop has stepped to ``t``.

    It has the shape of the bridge's ``Clock`` protocol (``now``/``sleep_until``; the mock
    imports nothing of the bridge). A ground station flying the mock on it keeps mission
    time and vehicle time one: when the machine is too busy for the mock to keep up with
    the wall clock, the mission slows with the vehicles instead of running ahead of them.
    While the loop is not stepping (before ``start``, after ``stop``, or if it failed),
    time goes on at ``speed_factor`` × wall time (real time for an unbounded fleet), so
    every wait still ends. Thread-safe; ``now()`` never goes back.
    """

    # Longest wait between two looks at the fleet, wall seconds.
    _POLL_S = 0.05

    def __init__(self, fleet: Fleet) -> None:
        self._fleet = fleet
        speed = fleet.config.speed_factor
        self._wall_speed = speed if math.isfinite(speed) else 1.0
        self._lock = threading.Lock()
        self._offset = 0.0
        self._last = 0.0
        self._last_wall = fleet._wall_clock()

    def now(self) -> float:
        fleet = self._fleet
        with self._lock:
            t_sim, wall = fleet.sim.t_s, fleet._wall_clock()
            if fleet.running:
                t = t_sim + self._offset
            else:
                t = self._last + (wall - self._last_wall) * self._wall_speed
                self._offset = t - t_sim
            self._last, self._last_wall = max(t, self._last), wall
            return self._last

    def sleep_until(self, t: float) -> None:
        t = float(t)
        if math.isnan(t):
            raise ValueError("t must be a number, got NaN")
        fleet = self._fleet
        while (remaining := t - self.now()) > 0.0:
            wait = min(remaining / self._wall_speed, self._POLL_S)
            if fleet.running:
                with fleet._ticked:
                    fleet._ticked.wait(wait)
            else:
                time.sleep(wait)
