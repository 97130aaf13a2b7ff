"""When the autopilot took a sample, on the agent's clock.

PX4 stamps LOCAL_POSITION_NED with its estimate's time (`time_boot_ms =
lpos.timestamp / 1000`, `src/modules/mavlink/streams/LOCAL_POSITION_NED.hpp`); the agent
receives it some time later and runs its law at a time of its own. At 50 Hz telemetry and a
50 Hz loop, the sample a cycle sees is 0–20 ms old, and which one it sees changes with the
scheduling of two machines: at 7 m/s a sample one period fresher or staler than the last
moves ‖e_p‖ by 0.14 m in one cycle. `SampleClock` maps the autopilot's timestamps onto
the agent's clock, so the agent knows each sample's age.

The map is the latency floor: the offset o = t_receipt − t_sample of the fastest recent
samples (a sample can arrive late, never early). It falls at once to a smaller offset, and
may rise between samples at the rate the autopilot's clock falls behind ours (PX4 SIH in
lockstep slows under load) plus `leak` (1/s): o_k = min(offset_k, o_{k−1} + (drift + leak)
Δt_receipt), the drift measured over the earlier samples of the last `window_s` as
1 − Δt_sample / Δt_receipt. So a sample delayed beyond the floor is taken for late by all
but (drift + leak) × the sample spacing of it (0.2 ms at 50 Hz without drift), and a
drifting clock is followed without taking on-time samples for late. The first two samples,
and the first after a timestamp not after the last one (a reboot, a wrapped counter, an
autopilot that does not stamp), are taken at their receipt. Pure arithmetic, no I/O:
`sample_time(t_sample, t_receipt)` per sample, all in seconds.
"""

from __future__ import annotations

import math
from collections import deque


class SampleClock:
    """The autopilot's sample times (its boot clock, s) on the agent's clock (s)."""

    def __init__(self, window_s: float = 2.0, leak: float = 0.01) -> None:
        if not (math.isfinite(window_s) and window_s > 0.0):
            raise ValueError(f"SampleClock window_s must be finite and > 0, got {window_s!r}")
        if not (math.isfinite(leak) and leak >= 0.0):
            raise ValueError(f"SampleClock leak must be finite and >= 0, got {leak!r}")
        self.window_s, self.leak = float(window_s), float(leak)
        self._span: deque[tuple[float, float]] = deque()   # (receipt, sample), the window
        self._offset = math.nan   # the floor o, s

    def sample_time(self, t_sample: float, t_receipt: float) -> float:
        """The agent-clock time at which the sample stamped `t_sample` (autopilot s) and
        received at `t_receipt` (agent s) was taken; never after its receipt."""
        if not (math.isfinite(t_sample) and math.isfinite(t_receipt)):
            return t_receipt
        span = self._span
        if span and not (t_sample > span[-1][1] and t_receipt >= span[-1][0]):
            span.clear()
        offset = t_receipt - t_sample
        if len(span) >= 2:   # the drift of the samples before this one
            (r0, s0), (r1, s1) = span[0], span[-1]
            drift = 1.0 - (s1 - s0) / (r1 - r0) if r1 > r0 else 0.0
            rise = (max(drift, 0.0) + self.leak) * (t_receipt - r1)
            self._offset = min(offset, self._offset + rise)
        else:                # no drift known yet: taken at its receipt
            self._offset = offset
        span.append((t_receipt, t_sample))
        while span[0][0] < t_receipt - self.window_s:
            span.popleft()
        return min(t_receipt, t_sample + self._offset)
