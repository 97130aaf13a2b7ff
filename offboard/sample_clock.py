"""When the autopilot took a sample, on the agent's clock.

PX4 stamps LOCAL_POSITION_NED with its estimate's time (`time_boot_ms`: the
vehicle_local_position timestamp, `src/modules/mavlink/streams/LOCAL_POSITION_NED.hpp`);
the agent receives it some time later and runs its law at a time of its own. At 50 Hz
telemetry and a 50 Hz loop, the sample a cycle sees is 0–20 ms old, and which one it
sees changes with the scheduling of two machines: at 7 m/s a sample one period fresher
or staler than the last moves ‖e_p‖ by 0.14 m in one cycle. `SampleClock` maps the
autopilot's timestamps onto the agent's clock, so the agent knows each sample's age.

The map is the least (t_receipt − t_sample) over the receipts of the last `window_s`: the
path's latency floor (a sample can arrive late, never early), which follows a slow drift
of one clock against the other. A timestamp not after the last one (a reboot, a wrapped
counter, an autopilot that does not stamp) starts the map again from that sample, which
is then taken at its receipt. Pure arithmetic, no I/O: `sample_time(t_sample, t_receipt)`
per sample, all in seconds.
"""

from __future__ import annotations

import math
from collections import deque


class SampleClock:
    """The autopilot's sample times (its boot clock, s) on the agent's clock (s)."""

    def __init__(self, window_s: float = 2.0) -> None:
        if not (math.isfinite(window_s) and window_s > 0.0):
            raise ValueError(f"SampleClock window_s must be finite and > 0, got {window_s!r}")
        self.window_s = float(window_s)
        self._last_sample = -math.inf
        # (receipt, receipt − sample): receipts increasing, offsets increasing (a monotone
        # queue: the front is the least offset of the window).
        self._offsets: deque[tuple[float, float]] = deque()

    def sample_time(self, t_sample: float, t_receipt: float) -> float:
        """The agent-clock time at which the sample stamped `t_sample` (autopilot s) and
        received at `t_receipt` (agent s) was taken; never after its receipt."""
        if not (math.isfinite(t_sample) and math.isfinite(t_receipt)):
            return t_receipt
        if t_sample <= self._last_sample:
            self._offsets.clear()
        self._last_sample = t_sample
        offset = t_receipt - t_sample
        q = self._offsets
        while q and q[-1][1] >= offset:
            q.pop()
        q.append((t_receipt, offset))
        while q[0][0] < t_receipt - self.window_s:
            q.popleft()
        return min(t_receipt, t_sample + q[0][1])
