"""Plan: the planner's output and the ground station's input (`plan.json`, format v1).

A plan holds one Bernstein polynomial per vehicle (its ENU position in metres over
[t0, tf], coefficients (d, N+1)), the common final time, the mission it came from, the
solver statistics and the certificates of every whole-curve constraint. JSON shape
(a public interface; extra keys may be added, these stay)::

    {"format": "coopmav-plan", "version": 1, "frame": "ENU", "t_final": ...,
     "vehicles": [{"id": 1, "t0": 0.0, "tf": ..., "control_points": [[x, y(, z)], ...]}],
     "certificates": {"certified": ..., "items": [...]}, "solver": {...}, "mission": {...}}

`control_points` lists the N+1 points (each of length d), i.e. the transpose of `cpts`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from planner.bernstein import Bernstein
from planner.certify import Certificate
from planner.mission import RANGES, Mission, mission_from_dict

FORMAT = "coopmav-plan"
VERSION = 1


@dataclass(frozen=True)
class TrajectorySample:
    """Flat-output derivatives at time(s) t: ENU position (m), velocity (m/s), acceleration
    (m/s^2), jerk (m/s^3); each (d,) for scalar t or (d, k) for k times."""

    p_enu: np.ndarray
    v_enu: np.ndarray
    a_enu: np.ndarray
    j_enu: np.ndarray


@dataclass(frozen=True)
class Plan:
    """Per-vehicle curves (ordered as `mission.vehicles`), t_final (s), stats, certificates."""

    mission: Mission
    curves: tuple[Bernstein, ...]
    t_final: float
    certificates: tuple[Certificate, ...] = ()
    solver: dict[str, Any] | None = None
    certify_time_s: float = 0.0

    def __post_init__(self):
        if len(self.curves) != len(self.mission.vehicles):
            raise ValueError(f"curves: {len(self.curves)} curves for "
                             f"{len(self.mission.vehicles)} vehicles")
        if not math.isfinite(self.t_final) or self.t_final <= 0.0:
            raise ValueError(f"t_final: must be finite and > 0, got {self.t_final}")
        for k, c in enumerate(self.curves):
            if c.dim != self.mission.dim:
                raise ValueError(f"curves[{k}]: dimension {c.dim}, mission has {self.mission.dim}")

    @property
    def certified(self) -> bool:
        """True when certificates exist and every one holds (certified margin >= 0)."""
        return bool(self.certificates) and all(c.ok for c in self.certificates)

    def failures(self) -> list[Certificate]:
        """Certificates whose certified margin is negative, worst first."""
        return sorted((c for c in self.certificates if not c.ok), key=lambda c: c.margin)

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(v.id for v in self.mission.vehicles)

    def curve(self, vehicle_id: int) -> Bernstein:
        """The position curve of the vehicle with this (MAVLink system) id."""
        try:
            return self.curves[self.ids.index(vehicle_id)]
        except ValueError:
            raise ValueError(f"vehicle_id: no vehicle {vehicle_id} in plan "
                             f"(ids {self.ids})") from None

    def sample(self, vehicle_id: int, t) -> TrajectorySample:
        """p, v, a, jerk of a vehicle at mission time(s) t (s). Before t0 and after tf the
        vehicle holds its start/goal: position clamped, derivatives zero."""
        c = self.curve(vehicle_id)
        t_arr = np.asarray(t, dtype=float)
        if not np.all(np.isfinite(t_arr)):
            raise ValueError("t: must be finite")
        tc = np.clip(t_arr, c.t0, c.tf)
        inside = (t_arr >= c.t0) & (t_arr <= c.tf)
        out = [c(tc)]
        d = c
        for _ in range(3):
            d = d.diff() if d.degree > 0 else d * 0.0
            out.append(np.where(inside, d(tc), 0.0))
        return TrajectorySample(*out)

    # -- JSON ------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "frame": "ENU",
            "t_final": float(self.t_final),
            "vehicles": [
                {"id": v.id, "t0": float(c.t0), "tf": float(c.tf),
                 "control_points": c.cpts.T.tolist()}
                for v, c in zip(self.mission.vehicles, self.curves, strict=True)
            ],
            "certificates": {
                "certified": self.certified,
                "certify_time_s": self.certify_time_s,
                "items": [c.to_dict() for c in self.certificates],
            },
            "solver": self.solver,
            "mission": self.mission.to_dict(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Plan:
        """Parse and validate a plan dict; ValueError names the offending field."""
        if not isinstance(data, dict):
            raise ValueError("plan: expected a JSON object")
        if data.get("format") != FORMAT:
            raise ValueError(f"plan: format: expected {FORMAT!r}, got {data.get('format')!r}")
        if data.get("version") != VERSION:
            raise ValueError(f"plan: version: unsupported {data.get('version')!r}")
        if data.get("frame") != "ENU":
            raise ValueError(f"plan: frame: expected 'ENU', got {data.get('frame')!r}")
        mission = mission_from_dict(data.get("mission"))
        raw = data.get("vehicles")
        if not isinstance(raw, list) or len(raw) != len(mission.vehicles):
            raise ValueError("plan: vehicles: expected one entry per mission vehicle")
        curves = []
        for k, (v, spec) in enumerate(zip(raw, mission.vehicles, strict=True)):
            if not isinstance(v, dict) or v.get("id") != spec.id:
                raise ValueError(f"plan: vehicles[{k}].id: expected {spec.id}")
            try:
                cpts = np.asarray(v["control_points"], dtype=float).T
                t0, tf = float(v["t0"]), float(v["tf"])
            except KeyError as exc:
                raise ValueError(f"plan: vehicles[{k}].{exc.args[0]}: required") from None
            except (TypeError, ValueError) as exc:
                raise ValueError(f"plan: vehicles[{k}]: {exc}") from exc
            if cpts.ndim != 2 or cpts.shape[0] != mission.dim or not np.all(np.isfinite(cpts)):
                raise ValueError(f"plan: vehicles[{k}].control_points: expected finite points "
                                 f"of {mission.dim} coordinates")
            lim = RANGES["coordinate_m"][1]
            if np.abs(cpts).max() > lim:
                raise ValueError(f"plan: vehicles[{k}].control_points: beyond {lim:g} m")
            if not (math.isfinite(t0) and math.isfinite(tf) and t0 < tf
                    and tf - t0 <= mission.timing.t_max):
                raise ValueError(f"plan: vehicles[{k}]: t0 = {t0:g}, tf = {tf:g}: need "
                                 f"t0 < tf, at most timing.t_max = {mission.timing.t_max:g} s")
            try:
                curves.append(Bernstein(cpts, t0, tf))
            except (TypeError, ValueError) as exc:
                raise ValueError(f"plan: vehicles[{k}]: {exc}") from exc
        certs = data.get("certificates") or {}
        if not isinstance(certs, dict) or not isinstance(certs.get("items", []), list):
            raise ValueError("plan: certificates: expected {certified, items: [...]}")
        items = tuple(Certificate.from_dict(c) for c in certs.get("items", []))
        t_final = data.get("t_final")
        if isinstance(t_final, bool) or not isinstance(t_final, int | float):
            raise ValueError(f"plan: t_final: expected a number (s), got {t_final!r}")
        try:
            certify_time_s = float(certs.get("certify_time_s", 0.0))
        except (TypeError, ValueError):
            raise ValueError("plan: certificates.certify_time_s: expected a number") from None
        return cls(mission=mission, curves=tuple(curves), t_final=float(t_final),
                   certificates=items, solver=data.get("solver"),
                   certify_time_s=certify_time_s)

    def save(self, path: str | Path) -> None:
        """Write plan.json (indented, UTF-8), creating its directory if needed."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=1, allow_nan=False))

    @classmethod
    def load(cls, path: str | Path) -> Plan:
        try:
            data = json.loads(Path(path).read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"plan: {path}: not valid JSON: {exc}") from exc
        except UnicodeDecodeError as exc:
            raise ValueError(f"plan: {path}: not a text file: {exc}") from exc
        try:
            return cls.from_dict(data)
        except ValueError as exc:  # name the file: "plan: FIELD: why" → "plan: FILE: FIELD: why"
            raise ValueError(f"plan: {path}: {str(exc).removeprefix('plan: ')}") from exc
