"""The per-cycle log of an agent (and of the in-process simulation, which writes the same
records): one schema, one writer (`CycleLog`), one reader (`read_cycle_log`).

Cycle records have ``"kind": "cycle"`` and the fields of `CYCLE_FIELDS`; event records have
``"kind": "event"`` and t, event, detail.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import IO

import numpy as np

#: Fields of a cycle record, in order: clock time t (s), agent phase, γ (s), γ̇, γ̈ (1/s), PX4
#: mode name, armed, position / velocity / target (ENU, m, m/s), tracking errors e_p = p_d − p
#: and e_v = v_d − v (5.3)/(5.4), attitude error Ψ(R̃), commanded body rates (FLU, rad/s),
#: normalised thrust, whether the VT law held, latency (cycle start → setpoint sent, s),
#: jitter (cycle start lateness, s) and telemetry age when the setpoint left (s).
CYCLE_FIELDS = ("t", "phase", "gamma", "gamma_dot", "gamma_ddot", "mode", "armed", "p_enu",
                "v_enu", "p_d_enu", "v_d_enu", "e_p_enu", "e_v_enu", "psi_R", "omega_flu",
                "thrust_norm", "hold", "latency_s", "jitter_s", "pos_age_s")

LOG_FLUSH_ROUNDS = 10
"""`run_agents` writes each agent's queued log lines every this many rounds (0.1 s at
100 Hz), a different 1/LOG_FLUSH_ROUNDS of the agents each round."""

class CycleLog:
    """Structured per-cycle log as JSON lines, one object per line.

    `cycle(**fields)` queues a cycle record (exactly the `CYCLE_FIELDS`, arrays as lists),
    `event(t, event, detail)` an event record. `read_cycle_log` loads the file as arrays.

    `write` only queues the record: encoding (≈ 10 µs a cycle line, mostly float repr) and
    the write are done by `flush` — called by `run_agents` every `LOG_FLUSH_ROUNDS` rounds
    in the agent's own slot after its setpoint is out, so no vehicle's setpoint waits for
    a log line — or when `chunk` records are queued, and by `close`.
    """

    def __init__(self, path: str | Path, *, chunk: int = 256) -> None:
        if chunk < 1:
            raise ValueError(f"CycleLog chunk must be >= 1, got {chunk}")
        self.path = Path(path)
        self.chunk = chunk
        self._file: IO[str] | None = None
        self._queue: list[dict] = []

    def cycle(self, **fields) -> None:
        """Queue one cycle record; ValueError if the fields are not `CYCLE_FIELDS`."""
        if fields.keys() != _FIELD_SET:
            missing = sorted(_FIELD_SET - fields.keys())
            extra = sorted(fields.keys() - _FIELD_SET)
            raise ValueError(f"cycle record: missing {missing}, unknown {extra}")
        self._queue_record({"kind": "cycle", **{k: _plain(v) for k, v in fields.items()}})

    def event(self, t: float, event: str, detail: str) -> None:
        """Queue one event record (phase changes, stops, commands, PX4 messages)."""
        self._queue_record({"kind": "event", "t": float(t), "event": event, "detail": detail})

    def _queue_record(self, record: dict) -> None:
        self._queue.append(record)
        if len(self._queue) >= self.chunk:
            self.flush()

    def flush(self) -> None:
        """Encode the queued records and hand them to the OS (one write)."""
        if not self._queue:
            return
        if self._file is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = self.path.open("w", encoding="utf-8")
        self._file.write("".join(json.dumps(r, allow_nan=True) + "\n" for r in self._queue))
        self._file.flush()
        self._queue.clear()

    def close(self) -> None:
        self.flush()
        if self._file is not None:
            self._file.close()
            self._file = None


_FIELD_SET = frozenset(CYCLE_FIELDS)


def _plain(value):
    """JSON-ready: numpy arrays and scalars as lists / Python numbers."""
    if isinstance(value, np.ndarray):
        return (value if value.dtype == np.float64 else value.astype(float)).tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def read_cycle_log(path: str | Path) -> tuple[dict[str, np.ndarray], list[dict]]:
    """Load a `CycleLog`: (cycle fields as arrays (k,) or (k, 3), event records); a missing
    file reads as no cycles and no events."""
    cycles: list[dict] = []
    events: list[dict] = []
    path = Path(path)
    if not path.exists():
        return {}, events
    with path.open(encoding="utf-8") as f:
        for line in f:
            if not line.strip():
                continue
            rec = json.loads(line)
            (cycles if rec.pop("kind") == "cycle" else events).append(rec)
    if not cycles:
        return {}, events
    arrays = {key: np.array([c[key] for c in cycles]) for key in cycles[0]}
    return arrays, events


