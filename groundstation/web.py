"""Live web view of a run, served on 127.0.0.1 (`coopmav fly|demo|simulate --web`,
`coopmav view RUN_DIR`).

One page (``web_static/``: HTML, plain JavaScript, SVG and canvas, bundled with the package,
nothing fetched from elsewhere, so it works in the field without internet): a top view of
the planned Bernstein curves (sampled here, `groundstation.export.sampled_path`), the
obstacles (`export.obstacle_rings`), each vehicle where it is and its virtual target
p_d(γ) (2.13); per vehicle γ, γ̇, ‖e_p‖ and link age plotted over time; PX4 mode, armed,
failsafe and the STATUSTEXT messages; mission progress (the fleet's least γ over its curve).

`WebView` runs an aiohttp server in a thread and event loop of its own. A ticker takes one
`FleetSnapshot` per period (`rate_hz`, 10 Hz by default) from its source — the same
`groundstation.snapshot.fleet_snapshot` the terminal table reads, for a live `GroundStation`
(`attach`), or a `ReplaySource` over a finished run's logs — encodes it once and offers it
to every WebSocket client; each client's sender keeps only the newest frame, so a slow
browser drops frames instead of queueing them, and nothing ever waits on the control loop
or makes it wait (the snapshot reads immutable state, and the server thread is the only
one that serialises or sends).

Endpoints: ``/`` the page; ``/static/*`` its assets; ``/api/plan`` the plan geometry
(JSON, `plan_geometry`); ``/api/state`` the latest snapshot (JSON, `snapshot_dict`;
503 before the first); ``/ws`` a WebSocket of ``{"type": "plan", "plan": ...}`` (on
connect and whenever the plan changes) and ``{"type": "state", "state": ...}`` frames.
"""

from __future__ import annotations

import asyncio
import json
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from aiohttp import WSMsgType, web

from groundstation.export import obstacle_rings, sampled_path
from groundstation.report import load_vehicle, read_run_info
from groundstation.snapshot import (
    SNAPSHOT_MESSAGES,
    FleetSnapshot,
    Message,
    VehicleSnapshot,
    curve_progress,
    fleet_snapshot,
    latest_messages,
)
from planner.plan import Plan

#: Snapshots pushed per second.
WEB_RATE_HZ = 10.0
#: Points per planned curve on the page.
PATH_SAMPLES = 100
STATIC_DIR = Path(__file__).with_name("web_static")


def _num(x: float, digits: int = 3) -> float | None:
    x = float(x)
    return round(x, digits) if math.isfinite(x) else None


def _vec(p: np.ndarray) -> list[float] | None:
    v = np.asarray(p, dtype=float).tolist()
    return [round(x, 3) for x in v] if all(map(math.isfinite, v)) else None


def plan_geometry(plan: Plan, samples: int = PATH_SAMPLES) -> dict[str, Any]:
    """What the page draws of a plan: per vehicle its curve sampled at equal time steps
    (ENU m, (samples, 3)) and [t0, tf] (s); obstacles as closed horizontal rings (ENU m)."""
    return {
        "mission": plan.mission.name,
        "ids": list(plan.ids),
        "separation_m": float(plan.mission.separation.distance),
        "t_final": float(plan.t_final),
        "vehicles": [{"id": vid, "t0": float(plan.curve(vid).t0),
                      "tf": float(plan.curve(vid).tf),
                      "path_enu": np.round(sampled_path(plan, vid, samples), 3).tolist()}
                     for vid in plan.ids],
        "obstacles_enu": [np.round(ring, 3).tolist() for ring in obstacle_rings(plan.mission)],
    }


def _vehicle_dict(v: VehicleSnapshot) -> dict[str, Any]:
    return {"id": v.vehicle_id, "phase": v.phase, "mode": v.mode, "armed": v.armed,
            "failsafe": v.failsafe, "lost": v.lost, "gamma": _num(v.gamma),
            "gamma_dot": _num(v.gamma_dot, 4), "e_p_m": _num(v.e_p_m),
            "link_age_s": _num(v.link_age_s), "gamma_lost": v.gamma_lost,
            "neighbours": v.neighbours if v.neighbours >= 0 else None,
            "p_enu": _vec(v.p_enu), "p_d_enu": _vec(v.p_d_enu),
            "progress": _num(v.progress, 4), "reason": v.reason,
            "px4_warning": v.px4_warning}


def snapshot_dict(snap: FleetSnapshot, source: str) -> dict[str, Any]:
    """A `FleetSnapshot` as JSON-ready data (NaN → null); source "live" | "replay"."""
    return {"t": _num(snap.t), "mission": snap.mission, "source": source,
            "progress": _num(snap.progress, 4),
            "vehicles": [_vehicle_dict(v) for v in snap.vehicles],
            "messages": [{"t": _num(m.t), "id": m.vehicle_id, "source": m.source,
                          "level": m.level, "text": m.text, "warning": m.warning}
                         for m in snap.messages]}


class ReplaySource:
    """A finished run replayed from its logs (run.json, plan.json, the vehicles' cycle logs
    and γ histories, read by `groundstation.report`): `at(t)` is the `FleetSnapshot` at
    mission time t; calling the source gives the one at the replay's wall-clock position
    (`speed` × real time from the first logged sample, looping after `pause_s` at the end).
    Link age is the age of the position sample the agent used (its cycle log's pos_age_s)."""

    def __init__(self, run_dir: str | Path, speed: float = 1.0, pause_s: float = 3.0) -> None:
        run_dir = Path(run_dir)
        if not run_dir.is_dir():
            raise ValueError(f"view: {run_dir}: not a directory")
        if not (math.isfinite(speed) and speed > 0.0):
            raise ValueError(f"view: speed must be finite and > 0, got {speed}")
        if not (math.isfinite(pause_s) and pause_s >= 0.0):
            raise ValueError(f"view: pause_s must be finite and >= 0, got {pause_s}")
        self.info = read_run_info(run_dir)
        try:
            self.plan = Plan.load(run_dir / "plan.json")
        except OSError as exc:
            raise ValueError(f"view: {run_dir / 'plan.json'}: cannot read: {exc}") from exc
        self.speed, self.pause_s = speed, pause_s
        self._series = [load_vehicle(run_dir, vid) for vid in self.info.vehicle_ids]
        self._tracks = [_Track(s, self.info.statustexts.get(s.vehicle_id, ()))
                        for s in self._series]
        spans = [(tr.t[0], tr.t[-1]) for tr in self._tracks if tr.t.size]
        if not spans:
            raise ValueError(f"view: {run_dir}: no vehicle logged a cycle")
        self.t_start = min(a for a, _ in spans)
        self.t_end = max(b for _, b in spans)
        self._wall0 = time.monotonic()

    def at(self, t: float) -> FleetSnapshot:
        vehicles = []
        messages: list[Message] = []
        for s, tr in zip(self._series, self._tracks, strict=True):
            vehicles.append(tr.at(t, self.plan.curve(s.vehicle_id)))
            messages += tr.messages_until(t)
        return FleetSnapshot(t, self.info.mission, tuple(vehicles), latest_messages(messages))

    def __call__(self) -> FleetSnapshot:
        span = self.t_end - self.t_start
        cycle = span + self.pause_s * self.speed
        elapsed = (time.monotonic() - self._wall0) * self.speed
        return self.at(self.t_start + min(elapsed % cycle if cycle > 0 else 0.0, span))


def _latest(t_arr: np.ndarray, t: float) -> int:
    """Index of the last sample at or before t (-1: none)."""
    return int(np.searchsorted(t_arr, t, side="right")) - 1


class _Track:
    """One vehicle's logs indexed for lookup by time (`ReplaySource`): its series and
    what the autopilot said (run.json's statustexts: (t, severity, text))."""

    def __init__(self, s, statustexts) -> None:
        c = s.cycles
        self.vid = s.vehicle_id
        self.t = c["t"] if c else np.zeros(0)
        self.c = c
        self.g = s.gamma
        ev = sorted(s.events, key=lambda e: e["t"])

        def stamped(kinds, value):
            rows = [(float(e["t"]), value(e)) for e in ev if e["event"] in kinds]
            return np.array([r[0] for r in rows]), [r[1] for r in rows]

        self.phase = stamped(("phase",), lambda e: e["detail"])
        self.stop = stamped(("stop",), lambda e: e["detail"])
        self.lost = stamped(("lost", "regained"), lambda e: e["event"] == "lost")
        # Mode and armed: the latest of the cycle records and the link's events.
        modes = [(float(e["t"]), e["detail"]) for e in ev if e["event"] == "mode"]
        arms = [(float(e["t"]), e["event"] == "armed") for e in ev
                if e["event"] in ("armed", "disarmed")]
        if c:
            modes += zip(self.t.tolist(), c["mode"].tolist(), strict=True)
            arms += zip(self.t.tolist(), (bool(a) for a in c["armed"]), strict=True)
        modes.sort(key=lambda r: r[0])
        arms.sort(key=lambda r: r[0])
        self.mode = np.array([r[0] for r in modes]), [r[1] for r in modes]
        self.armed = np.array([r[0] for r in arms]), [r[1] for r in arms]
        said = [Message.px4(t, self.vid, sev, text) for t, sev, text in statustexts]
        said += [Message.stop(t, self.vid, phase, why)
                 for t, why in zip(self.stop[0].tolist(), self.stop[1], strict=True)
                 if (phase := self._value(self.phase, t, "")) != "done"]
        said.sort(key=lambda m: m.t)
        self.said = np.array([m.t for m in said]), said
        warned = [m for m in said if m.warning]
        self.warned = np.array([m.t for m in warned]), warned

    @staticmethod
    def _value(stamped, t: float, default):
        k = _latest(stamped[0], t) if len(stamped[1]) else -1
        return stamped[1][k] if k >= 0 else default

    def messages_until(self, t: float) -> list[Message]:
        """The last SNAPSHOT_MESSAGES messages and warnings said by time t."""
        out: list[Message] = []
        for stamps, items in (self.said, self.warned):
            k = _latest(stamps, t) + 1 if items else 0
            out += items[max(0, k - SNAPSHOT_MESSAGES):k]
        return out

    def at(self, t: float, curve) -> VehicleSnapshot:
        nan3 = np.full(3, math.nan)
        k = _latest(self.t, t) if self.t.size else -1
        j = _latest(self.g["t"], t) if self.g["t"].size else -1
        gamma = float(self.g["gamma"][j]) if j >= 0 else math.nan
        phase = self._value(self.phase, t, "waiting")
        coordinating = j >= 0 and math.isfinite(gamma)
        return VehicleSnapshot(
            vehicle_id=self.vid, phase=phase, mode=self._value(self.mode, t, "UNKNOWN"),
            armed=self._value(self.armed, t, False), failsafe=phase == "failsafe",
            lost=self._value(self.lost, t, False), gamma=gamma,
            gamma_dot=float(self.g["gamma_dot"][j]) if j >= 0 else math.nan,
            e_p_m=float(self.g["e_p_norm"][j]) if j >= 0 else math.nan,
            link_age_s=float(self.c["pos_age_s"][k]) if k >= 0 else math.nan,
            gamma_lost=0, neighbours=len(self.g["neighbours"][j]) if j >= 0 else -1,
            p_enu=self.c["p_enu"][k] if k >= 0 else nan3,
            p_d_enu=self.c["p_d_enu"][k] if k >= 0 and coordinating else nan3,
            progress=curve_progress(curve, gamma),
            reason=self._value(self.stop, t, ""),
            px4_warning=self._value((self.warned[0], [m.text for m in self.warned[1]]), t, ""))


class _Client:
    """One WebSocket client's newest pending plan and state (older ones are dropped)."""

    def __init__(self) -> None:
        self.plan: str | None = None
        self.state: str | None = None
        self.ready = asyncio.Event()

    def offer(self, plan: str | None = None, state: str | None = None) -> None:
        if plan is not None:
            self.plan = plan
        if state is not None:
            self.state = state
        self.ready.set()


class WebView:
    """The web view's server (see the module docstring): `start()` binds host:port (0 = a
    free port; OSError if taken) and serves from its own thread; `show(plan)` sets what is
    drawn, `follow(source, kind)` what is pushed (`attach(gs)` does both for a live ground
    station, and fits `fly_sim`'s on_start hook); `stop()` ends it. `frames` counts the
    snapshots taken."""

    def __init__(self, port: int = 0, *, host: str = "127.0.0.1",
                 rate_hz: float = WEB_RATE_HZ) -> None:
        if not (math.isfinite(rate_hz) and 0.0 < rate_hz <= 100.0):
            raise ValueError(f"web: rate_hz must be in (0, 100], got {rate_hz}")
        if not 0 <= port <= 65535:
            raise ValueError(f"web: port must be in 0..65535, got {port}")
        self.host, self.port, self.rate_hz = host, port, rate_hz
        self.frames = 0
        self._source: Callable[[], FleetSnapshot] | None = None
        self._kind = "live"
        self._plan_body: str | None = None  # /api/plan, /api/state
        self._state_body: str | None = None
        self._plan_text: str | None = None  # the same as WebSocket messages
        self._state_text: str | None = None
        self._clients: set[_Client] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopping: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    # ---------------------------------------------------------------- feeding
    def show(self, plan: Plan) -> None:
        body = json.dumps(plan_geometry(plan))
        self._call(self._set_plan, body)

    def follow(self, source: Callable[[], FleetSnapshot], kind: str = "live") -> None:
        if kind not in ("live", "replay"):
            raise ValueError(f"web: kind must be 'live' or 'replay', got {kind!r}")
        self._source, self._kind = source, kind

    def attach(self, gs, _fleet: object = None) -> None:
        """Show `gs.plan` and push `fleet_snapshot(gs)` (usable as fly_sim's on_start); the
        ground station is told it is watched at this view's rate (`GroundStation.watch`:
        agents in worker processes report that often)."""
        gs.watch(self.rate_hz)
        self.show(gs.plan)
        self.follow(lambda: fleet_snapshot(gs), "live")

    def _call(self, fn, *args) -> None:
        if self._loop is not None and self._thread is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(fn, *args)
        else:
            fn(*args)

    def _set_plan(self, body: str) -> None:
        self._plan_body = body
        text = self._plan_text = f'{{"type": "plan", "plan": {body}}}'
        for c in self._clients:
            c.offer(plan=text)

    # ---------------------------------------------------------------- life cycle
    def start(self) -> WebView:
        self._thread = threading.Thread(target=self._run, name="web", daemon=True)
        self._thread.start()
        self._ready.wait()
        if self._error is not None:
            self._thread.join()
            raise self._error
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stopping is not None and self._thread is not None:
            self._loop.call_soon_threadsafe(self._stopping.set)
            self._thread.join(timeout=5.0)
        self._thread = None

    def __enter__(self) -> WebView:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._serve())
        except BaseException as exc:  # a bind error is raised again by start()
            self._error = exc
        finally:
            self._ready.set()
            loop.close()

    async def _serve(self) -> None:
        self._stopping = asyncio.Event()
        app = web.Application()
        app.router.add_get("/", self._index)
        app.router.add_get("/api/plan", self._api_plan)
        app.router.add_get("/api/state", self._api_state)
        app.router.add_get("/ws", self._ws)
        app.router.add_static("/static/", STATIC_DIR)
        runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await runner.setup()
        try:
            site = web.TCPSite(runner, self.host, self.port, reuse_address=False)
            await site.start()
            self.port = int(runner.addresses[0][1])  # the port actually bound
            self._ready.set()
            ticker = asyncio.create_task(self._tick())
            await self._stopping.wait()
            ticker.cancel()
            for c in list(self._clients):
                c.offer()  # wake the senders: they see the stop and end
        finally:
            await runner.cleanup()

    async def _tick(self) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.rate_hz
        t_next = loop.time()
        while True:
            source = self._source
            if source is not None:
                body = self._state_body = json.dumps(snapshot_dict(source(), self._kind))
                text = self._state_text = f'{{"type": "state", "state": {body}}}'
                self.frames += 1
                for c in self._clients:
                    c.offer(state=text)
            t_next = max(t_next + period, loop.time())
            await asyncio.sleep(t_next - loop.time())

    # ---------------------------------------------------------------- handlers
    async def _index(self, request: web.Request) -> web.FileResponse:
        return web.FileResponse(STATIC_DIR / "index.html")

    async def _api_plan(self, request: web.Request) -> web.Response:
        if self._plan_body is None:
            return web.json_response({"error": "no plan yet"}, status=503)
        return web.Response(text=self._plan_body,
                            content_type="application/json",
                            headers={"Cache-Control": "no-store"})

    async def _api_state(self, request: web.Request) -> web.Response:
        if self._state_body is None:
            return web.json_response({"error": "no snapshot yet"}, status=503)
        return web.Response(text=self._state_body,
                            content_type="application/json",
                            headers={"Cache-Control": "no-store"})

    async def _ws(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(max_msg_size=4096)
        await ws.prepare(request)
        client = _Client()
        client.offer(plan=self._plan_text, state=self._state_text)
        self._clients.add(client)
        sender = asyncio.create_task(self._send(ws, client))
        try:
            async for msg in ws:  # the page sends nothing; this sees it close
                if msg.type == WSMsgType.ERROR:
                    break
        finally:
            self._clients.discard(client)
            sender.cancel()
        return ws

    async def _send(self, ws: web.WebSocketResponse, client: _Client) -> None:
        assert self._stopping is not None
        while not ws.closed:
            await client.ready.wait()
            client.ready.clear()
            if self._stopping.is_set():
                await ws.close()
                return
            plan, state = client.plan, client.state
            client.plan = client.state = None
            try:
                for text in (plan, state):
                    if text is not None:
                        await ws.send_str(text)
            except ConnectionError:
                return
