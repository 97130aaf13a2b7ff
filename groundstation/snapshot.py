"""The one snapshot source of every live view (the terminal table, `groundstation.live`,
and the web view, `groundstation.web`).

`fleet_snapshot(gs)` reads a `GroundStation`: a `FleetSnapshot` of plain values, safe to
take from any thread while the agents fly (it reads the links' immutable state snapshots
and the coordinators' latest γ record, and takes no lock of the control loop's). A vehicle
flown by an agent worker (`groundstation.workers`) is read where it flies, by the same
`vehicle_snapshot`, and reported as a `RemoteVehicle`. This module draws nothing (no rich),
so the workers and the headless commands import it without the terminal table's cost.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20.common import MAV_STATE_CRITICAL

from offboard.link import WARNING_SEVERITY, severity_name

if TYPE_CHECKING:
    from groundstation.fly import GroundStation

#: Messages a snapshot carries: the fleet's latest, and its latest warnings.
SNAPSHOT_MESSAGES = 20
_NAN3 = np.full(3, math.nan)


@dataclass(frozen=True)
class Message:
    """What a vehicle said at clock time t: PX4's STATUSTEXT (source "PX4", level its
    MAV_SEVERITY name) or coopmav's reason for stopping it (source "coopmav", level the
    agent's terminal phase). warning: a refusal, failsafe or warning (severity up to
    WARNING) or a stop other than done."""

    t: float
    vehicle_id: int
    source: str
    level: str
    text: str
    warning: bool

    def line(self) -> str:
        return f"vehicle {self.vehicle_id} {self.source} {self.level}: {self.text}"

    @classmethod
    def px4(cls, t: float, vehicle_id: int, severity: int, text: str) -> Message:
        return cls(t, vehicle_id, "PX4", severity_name(severity), text,
                   severity <= WARNING_SEVERITY)

    @classmethod
    def stop(cls, t: float, vehicle_id: int, phase: str, reason: str) -> Message:
        return cls(t, vehicle_id, "coopmav", phase, reason, True)


def latest_messages(messages: Iterable[Message]) -> tuple[Message, ...]:
    """The last SNAPSHOT_MESSAGES of `messages` and the last SNAPSHOT_MESSAGES warnings
    among them, oldest first (so a burst of notices never hides a warning); each once."""
    ordered = sorted({id(m): m for m in messages}.values(), key=lambda m: m.t)
    warnings = [m for m in ordered if m.warning][-SNAPSHOT_MESSAGES:]
    keep = {id(m) for m in ordered[-SNAPSHOT_MESSAGES:]} | {id(m) for m in warnings}
    return tuple(m for m in ordered if id(m) in keep)


@dataclass(frozen=True)
class VehicleSnapshot:
    """One vehicle at one instant (NaN = not known yet). phase: the agent's ("waiting"
    before it exists); mode, armed, lost: PX4's, from its HEARTBEATs; failsafe: PX4 reports
    itself armed in failsafe (system_status MAV_STATE_CRITICAL) or the agent yielded to it;
    γ, γ̇ and ‖e_p‖ (m) from the coordinator's latest record; link_age_s: time since the
    last autopilot heartbeat (live) or position sample (replayed logs); p_enu: where it
    is, p_d_enu: its virtual target p_d(γ) on the plan (2.13) once γ runs (ENU m);
    progress: (γ − t0)/(tf − t0) of its curve in [0, 1]; reason: why the agent stopped
    (once it has); px4_warning: the autopilot's last refusal/failsafe/warning text."""

    vehicle_id: int
    phase: str
    mode: str
    armed: bool
    failsafe: bool
    lost: bool
    gamma: float
    gamma_dot: float
    e_p_m: float
    link_age_s: float
    gamma_lost: int
    neighbours: int
    p_enu: np.ndarray
    p_d_enu: np.ndarray
    progress: float
    reason: str = ""
    px4_warning: str = ""

    def said(self) -> str:
        """coopmav's reason (once stopped) and the autopilot's last warning, if any."""
        parts = [f"coopmav: {self.reason}"] if self.reason else []
        if self.px4_warning:
            parts.append(f"PX4: {self.px4_warning}")
        return " — ".join(parts)


@dataclass(frozen=True)
class FleetSnapshot:
    """The fleet at mission-clock time t (s): vehicles in plan order, the latest messages
    (`latest_messages`), oldest first."""

    t: float
    mission: str
    vehicles: tuple[VehicleSnapshot, ...]
    messages: tuple[Message, ...] = ()

    @property
    def progress(self) -> float:
        """Mission completion: the least progress of the vehicles whose γ runs (0 before)."""
        known = [v.progress for v in self.vehicles if math.isfinite(v.progress)]
        return min(known) if known else 0.0


def curve_progress(curve, gamma: float) -> float:
    """(γ − t0)/(tf − t0) of a plan curve, clipped to [0, 1] (NaN for an unknown γ)."""
    if not math.isfinite(gamma):
        return math.nan
    return min(max((gamma - curve.t0) / (curve.tf - curve.t0), 0.0), 1.0)


def vehicle_snapshot(vid: int, curve, t: float, agent, link, coord
                     ) -> tuple[VehicleSnapshot, list[Message]]:
    """Vehicle vid at clock time t as its agent, link and coordinator know it (each may be
    None: not built yet), and what it said (PX4's STATUSTEXTs, coopmav's stop) — the
    reading of `fleet_snapshot`, made where the agent flies (a worker process reports it,
    `groundstation.workers`)."""
    last = coord.history[-1] if coord is not None and coord.history else None
    st = link.state() if link is not None else None
    said = [Message.px4(m.t, vid, m.severity, m.text)
            for m in (link.statustexts() if link is not None else ())]
    messages = list(said)
    reason = agent.reason if agent is not None and agent.done else ""
    if agent is not None and agent.done and agent.phase.value != "done":
        messages.append(Message.stop(agent.stopped_at, vid, agent.phase.value, agent.reason))
    warnings = [m.text for m in said if m.warning]
    gamma = last.gamma if last else math.nan
    phase = agent.phase.value if agent is not None else "waiting"
    c = curve
    return VehicleSnapshot(
        vehicle_id=vid, phase=phase, mode=st.mode.name if st else "UNKNOWN",
        armed=bool(st and st.armed),
        failsafe=bool(st and st.system_status == MAV_STATE_CRITICAL) or phase == "failsafe",
        lost=bool(st and st.lost), gamma=gamma,
        gamma_dot=last.gamma_dot if last else math.nan,
        e_p_m=last.e_p_norm if last else math.nan,
        link_age_s=st.heartbeat_age(t) if st else math.nan,
        gamma_lost=coord.transport.lost if coord is not None else 0,
        neighbours=len(last.neighbours) if last else -1,
        p_enu=st.p_enu if st else _NAN3,
        p_d_enu=np.asarray(c(min(max(gamma, c.t0), c.tf))) if last else _NAN3,
        progress=curve_progress(c, gamma),
        reason=reason,
        px4_warning=warnings[-1] if warnings else ""), messages


@dataclass(frozen=True)
class RemoteVehicle:
    """A vehicle as the process flying its agent last reported it (`vehicle_snapshot` at
    clock time t, and its latest messages, `latest_messages`; None on the wire: unchanged
    since the last report)."""

    t: float
    snapshot: VehicleSnapshot
    messages: tuple[Message, ...] | None


def _merge_remote(remote: RemoteVehicle, t: float, link) -> tuple[VehicleSnapshot,
                                                                  list[Message]]:
    """A worker's report of a vehicle brought to time t: its link age grown by the report's
    age; its link fields (mode, armed, lost, failsafe, position, link age) taken from the
    ground station's own `link` instead when it is open and heard the vehicle more recently
    (after the workers let go); PX4's words of both."""
    v = remote.snapshot
    v = dataclasses.replace(v, link_age_s=v.link_age_s + max(t - remote.t, 0.0))
    messages = list(remote.messages or ())
    if link is None:
        return v, messages
    texts = link.statustexts()
    if texts:
        heard = {(m.t, m.text) for m in messages}
        messages += [Message.px4(s.t, v.vehicle_id, s.severity, s.text) for s in texts
                     if (s.t, s.text) not in heard]
    if link.local_address is None:  # closed: a worker holds its port
        return v, messages
    st = link.state()
    age = st.heartbeat_age(t)
    if math.isfinite(age) and (age < v.link_age_s or not math.isfinite(v.link_age_s)):
        v = dataclasses.replace(
            v, mode=st.mode.name, armed=bool(st.armed), lost=bool(st.lost), link_age_s=age,
            failsafe=st.system_status == MAV_STATE_CRITICAL or v.phase == "failsafe",
            p_enu=st.p_enu)
    return v, messages


def fleet_snapshot(gs: GroundStation) -> FleetSnapshot:
    """Read a `GroundStation` (see the module docstring); vehicles whose link or agent is
    not built yet show what is known (phase "waiting"). Vehicles flown by worker processes
    (`gs.remote`: their latest `RemoteVehicle` reports, by id) show those reports."""
    t = gs.clock.now()
    agents, links, coords = list(gs.agents), list(gs.links), list(gs.coordinators)
    remote = gs.remote
    vehicles = []
    messages: list[Message] = []
    for k, (vid, c) in enumerate(zip(gs.plan.ids, gs.plan.curves, strict=True)):
        link = links[k] if k < len(links) else None
        if vid in remote:
            v, said = _merge_remote(remote[vid], t, link)
        else:
            v, said = vehicle_snapshot(vid, c, t, agents[k] if k < len(agents) else None,
                                       link, coords[k] if k < len(coords) else None)
        vehicles.append(v)
        messages += said
    return FleetSnapshot(t, gs.plan.mission.name, tuple(vehicles), latest_messages(messages))
