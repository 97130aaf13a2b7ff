"""Virtual-target (VT) tracking law for a multirotor: collective thrust + body rates (ch. 5).

Pure numpy, no I/O, local ENU world frame and FLU body frame (`offboard.frames` converts at
the MAVLink boundary). Model of the outer loop (thesis eq. 5.1, ENU, gravity −g e3)::

    ṗ = v,   m v̇ = −m g e3 + T R e3 − k_d v,   Ṙ = R ω^

with R = R_enu_flu, thrust T ≥ 0 along b̂3 = R e3 and ω = omega_flu (body rates, the inputs
PX4 accepts in OFFBOARD). The linear drag k_d is an optional extension (default 0, the
thesis model): with k_d > 0 the term k_d v is added to F below and cancels the drag exactly,
as PX4's SIH and the mock model it; the thesis law itself leaves an offset ≈ k_d‖v‖/(m k_p).

This is the Lee–Leok–McClamroch geometric controller on SE(3) with the attitude loop closed
at the kinematic (rate) level, as in Cichella's thesis ch. 5:

Virtual target (2.13)/(2.14), `VirtualTarget`: the plan's curve p_d(·) is evaluated at the
virtual time γ(t), so with ' = d/dγ::

    p_d = p_d(γ),  ṗ_d = p_d' γ̇,  p̈_d = p_d'' γ̇² + p_d' γ̈,  p⃛_d = p_d''' γ̇³ + 3 p_d'' γ̇ γ̈ + p_d' γ⃛

Errors (5.3)/(5.4): e_p = p_d − p, e_v = ṗ_d − v (the one sign convention of every package:
`e_p_enu` is always p_d − p; (2.15) writes the opposite).  Desired frame (5.5), as printed
(``ControllerConfig.law = "printed"``, the default)::

    F = (k_p + s_p) e_p + (k_v + s_v) e_v + m g e3 + m p̈_d + k_d v,   b̂3D = F / ‖F‖
    b̂2D = b̂3D × b̂1r / ‖b̂3D × b̂1r‖,   b̂1D = b̂2D × b̂3D,   R_c = [b̂1D b̂2D b̂3D]

with the thesis's force gains k_p = m·kp (N/m), k_v = m·kv (N·s/m): `ControllerConfig` holds
the gains per unit mass so that one tuning carries across airframes; for any thesis pair
(k_p, k_v) the config kp = k_p/m, kv = k_v/m gives the same commands (at m = 1 kg the
numbers coincide). s_p, s_v are the sign terms of (5.5) / Lemma 1: zero, except when
F₀ = k_p e_p + k_v e_v + m g e3 + m p̈_d (+ k_d v) vanishes, where s_p = sign(e_p·e3),
s_v = sign(e_v·e3) make F·e3 = |e_p·e3| + |e_v·e3| > 0 whenever ‖p̈_d‖ < g (Appendix B.3.1;
(2.18) is that hypothesis, `ControllerConfig.accel_margin_mps2` = g). In floating point
"vanishes" is ‖F₀‖ ≤ 1e-9 m g: below that b̂3D = F₀/‖F₀‖ carries no information.

The law as printed has no bound on F: for large errors it tilts and pulls hard (11 m of
position error with the thesis gains asks for ‖F‖ ≈ 3.5 m g at 73° tilt), and whatever the
rotors cannot give is cut by the thrust clamp below, so the vertical component is lost first.
``law = "saturated"`` is coopmav's earlier variant, kept as a named option::

    F = m (k_p σ_{s_p}(e_p) + k_v σ_{s_v}(e_v) + g e3 + p̈_d) + k_d v,   σ_s(x) = x min(1, s/‖x‖)

where ControllerConfig.s_p (m), s_v (m/s) are saturation *radii* (not the thesis's sign terms).
If ‖p̈_d‖ ≤ a_max and k_p s_p + k_v s_v < g − a_max then ‖F‖ ≥ m (g − a_max − k_p s_p −
k_v s_v) > 0 and F·e3 > 0 for every error, and the tilt and thrust stay bounded (≤ 2 m g with
the defaults): it never trades altitude for a far target. What it costs is convergence from
large errors: beyond the radii the feedback is constant, the vehicle approaches at
k_p s_p / k_v = 1 m/s, so a target hovering 11 m away is reached (‖e_p‖ < 0.1 m) after
≈ 12.0 s instead of ≈ 3.0 s with the printed law (ideal inner loop, thesis gains; the printed
law peaks at 7.5 m/s and 62° of tilt there). Inside the radii (‖e_p‖ ≤ 1 m, ‖e_v‖ ≤ 1 m/s)
both laws are identical.

Which flies: the printed law, everywhere (agent, ground station, `groundstation.simulate`).
Staging flies planned transits to the plan's start points, so tracking starts with errors of
centimetres, inside the radii where the two laws agree; large errors only arise from faults
(γ offsets, a vehicle pushed away by wind). There the printed law asks for the tilt and
thrust of a fast recovery. With PX4's rotor limit (thrust_norm ≤ 1, SIH: T_max = 2 m g) and
an ideal inner loop, a target hovering d away is reached at up to 3.3 / 7.5 / 13 / 23 m/s
and 36° / 62° / 73° / 80° of tilt for d = 5 / 11 / 20 / 40 m, losing 0 / 0 / 0 / 0.76 m of
altitude while the thrust clamps. That is not safe to stage on a real vehicle with large
errors — near the ground, in a confined space, or on an airframe with less thrust margin —
and such a vehicle should fly ``law="saturated"``; it is the default here because staging
keeps the errors small and the thesis's results (§5.3, Fig. 6.7) are the printed law's.

b̂1r comes from a heading policy (`offboard.yaw`).

Thrust (5.11): T_c = F · (R e3), delivered within what the rotors can give, [0, T_max] (the
thesis's model (5.1) has no limit; PX4 takes thrust_norm ∈ [0, 1]), mapped to thrust_norm
with PX4's thrust curve T = T_max ((1 − a) u + a u²), a = THR_MDL_FAC, T_max fixed by
MPC_THR_HOVER.

Body rates (5.12), with the attitude error R̃ = R_cᵀ R, Ψ(R̃) = ½ tr(I − R̃),
e_R̃ = ½ (R̃ − R̃ᵀ)^∨ and ω_D the desired angular velocity (Ṙ_c = R_c ω_D^)::

    ω_c = R̃ᵀ ω_D − K_R e_R̃      ⇒   Ψ̇ = e_R̃ · ω̃ (5.9) = −e_R̃ᵀ K_R e_R̃ ≤ −k_min Ψ (2 − Ψ)

with K_R = diag(k_R, k_R, k_R,yaw): the thesis has one k_R (K_R = k_R I, and equality:
Ψ̇ = −k_R ‖e_R̃‖² = −k_R Ψ (2 − Ψ)); a yaw axis that the inner loop tracks more slowly gets
its own, smaller gain (`ControllerConfig.kR_yaw`).

The gain is the one printed in (5.12). The thesis contradicts itself here: its proof of
Lemma 3 (Appendix B.3.4) substitutes "−2 k_R e_R̃" for (5.12); but its proof of Lemma 2
(Appendix B.3.2) writes Ψ̇ as ½ e_R̃·ω̃ — half of (5.9), which follows from (5.7)/(5.8) —
and with that slip the two cancel to the −k_R ‖e_R̃‖² that (B.23) and the matrix Q of (B.24)
use. (5.12) with −k_R and the correct (5.9) give exactly that −k_R ‖e_R̃‖², so the printed
law is the one the Lyapunov matrices describe; the B.3.4 reading is the printed law with
k_R doubled (ControllerConfig(kR=10) flies it with the thesis's k_R = 5).

ω_D is the analytic derivative of R_c: Ḟ = (k_p + s_p) ė_p + (k_v + s_v) ė_v + m p⃛_d + k_d v̇
(printed; the saturated variant differentiates σ) with ė_p = e_v,
v̇ = −g e3 + (T/m) R e3 − (k_d/m) v (the model, using the applied thrust) and
ė_v = p̈_d − v̇, then
ḃ3D = (Ḟ − b̂3D (b̂3D·Ḟ)) / ‖F‖, the same normalisation rule for b̂2D, ḃ1D = ḃ2D × b̂3D +
b̂2D × ḃ3D, and ω_D = (b̂3D·ḃ2D, b̂1D·ḃ3D, b̂2D·ḃ1D) = (R_cᵀ Ṙ_c)^∨ (in the R_c frame).

Commanded rates are clamped per axis; any non-finite input or intermediate yields a safe
hold command (zero rates, hover thrust, level desired attitude) and increments
`VTController.error_count` — a NaN never reaches a setpoint.
"""

from __future__ import annotations

import dataclasses
import math
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from offboard.controller_config import ControllerConfig
from offboard.yaw import FaceVelocity, YawPolicy, current_heading
from planner import bernstein_ops as ops

_LEMMA1_GUARD = 1e-9
"""‖F₀‖ ≤ this × m g counts as the vanishing thrust vector of Lemma 1 (s_p, s_v switch on)."""

Array = NDArray[np.float64]


def _array(owner: str, name: str, value: ArrayLike, shape: tuple[int, ...]) -> Array:
    arr = np.asarray(value, dtype=float)
    if arr.shape != shape:
        raise ValueError(f"{owner}.{name} must have shape {shape}, got {arr.shape}")
    return arr


# --------------------------------------------------------------------------- records
@dataclass(frozen=True)
class VehicleState:
    """Measured state in the mission frame: position p_enu (3,) m, velocity v_enu (3,) m/s,
    attitude R_enu_flu (3, 3) of FLU relative to ENU (maps FLU vectors to ENU), body rates
    omega_flu (3,) rad/s of FLU relative to ENU expressed in FLU, at mission time t (s).

    Shapes are checked; values are not (a non-finite state makes the controller hold)."""

    p_enu: Array
    v_enu: Array
    R_enu_flu: Array
    omega_flu: Array
    t: float

    def __post_init__(self) -> None:
        for name, shape in (("p_enu", (3,)), ("v_enu", (3,)), ("R_enu_flu", (3, 3)),
                            ("omega_flu", (3,))):
            object.__setattr__(self, name, _array("VehicleState", name, getattr(self, name),
                                                  shape))
        object.__setattr__(self, "t", float(self.t))


@dataclass(frozen=True)
class TargetState:
    """Virtual target in ENU: position (m), velocity (m/s), acceleration (m/s²), jerk (m/s³),
    all (3,) and all time derivatives along mission time t (eqs. 2.13/2.14)."""

    p_enu: Array
    v_enu: Array
    a_enu: Array
    j_enu: Array

    def __post_init__(self) -> None:
        for name in ("p_enu", "v_enu", "a_enu", "j_enu"):
            object.__setattr__(self, name, _array("TargetState", name, getattr(self, name),
                                                  (3,)))

    @classmethod
    def hover(cls, p_enu: ArrayLike) -> TargetState:
        """A target at rest at p_enu."""
        z = np.zeros(3)
        return cls(np.asarray(p_enu, dtype=float), z, z, z)


@dataclass(frozen=True)
class TrackingErrors:
    """VT errors (5.3)/(5.4) e_p_enu (m), e_v_enu (m/s) and attitude error Ψ(R̃) ∈ [0, 2]
    with its vector form e_R (½ (R̃ − R̃ᵀ)^∨, ‖e_R‖² = Ψ(2 − Ψ)). NaN when undefined (hold)."""

    e_p_enu: Array
    e_v_enu: Array
    psi_R: float
    e_R: Array


@dataclass(frozen=True)
class RateThrustCommand:
    """One OFFBOARD setpoint (its setpoint fields are always finite).

    omega_flu (3,): body rates, rad/s, of FLU relative to ENU, expressed in FLU.
    thrust_n: collective thrust along +z of FLU, N; thrust_norm ∈ [0, 1] the same on PX4's
    normalised scale (what SET_ATTITUDE_TARGET carries). R_enu_flu_c (3, 3): the desired
    attitude R_c of (5.5), or level at the current heading when holding. t: mission time (s)
    of the state answered. hold: True for the safe hold command. errors: for logging.
    """

    t: float
    omega_flu: Array
    thrust_n: float
    thrust_norm: float
    R_enu_flu_c: Array
    hold: bool
    errors: TrackingErrors


# --------------------------------------------------------------------------- virtual target
class Curve(Protocol):
    """What `VirtualTarget` needs of a plan curve (e.g. `planner.bernstein.Bernstein`):
    control points (3, N+1) in ENU metres on the interval [t0, tf] of virtual time (s)."""

    @property
    def cpts(self) -> np.ndarray: ...

    @property
    def t0(self) -> float: ...

    @property
    def tf(self) -> float: ...


class VirtualTarget:
    """The virtual target p_d(γ) of a vehicle's plan: joined Bernstein segments in ENU.

    ``segments`` must be contiguous in virtual time (each tf equals the next t0 within
    1e-9 s). Before the first t0 / after the last tf the target rests at the end point
    (the derivatives jump to zero there unless the plan starts and ends at rest).
    Each segment's value and first three derivatives are stored as one (12, N+1) matrix of
    same-degree coefficients (Remark 16), so one basis evaluation gives all four.
    """

    def __init__(self, segments: Sequence[Curve]) -> None:
        segments = list(segments)
        if not segments:
            raise ValueError("segments must hold at least one curve")
        self._t0: list[float] = []
        self._dt: list[float] = []
        self._stack: list[Array] = []
        self._basis: list[tuple[Array, Array, Array]] = []
        for k, seg in enumerate(segments):
            cpts = np.asarray(seg.cpts, dtype=float)
            if cpts.ndim != 2 or cpts.shape[0] != 3 or not np.all(np.isfinite(cpts)):
                raise ValueError(f"segments[{k}].cpts must be finite with shape (3, N+1), "
                                 f"got {cpts.shape}")
            t0, tf = float(seg.t0), float(seg.tf)
            if not tf > t0:
                raise ValueError(f"segments[{k}] has tf <= t0 ({tf} <= {t0})")
            if k and abs(t0 - (self._t0[-1] + self._dt[-1])) > 1e-9:
                raise ValueError(f"segments[{k}].t0 = {t0} does not continue segments[{k - 1}]"
                                 f" (tf = {self._t0[-1] + self._dt[-1]})")
            N = cpts.shape[1] - 1
            rows = [cpts]
            for r in (1, 2, 3):
                rows.append(cpts @ ops.same_degree_derivative_matrix(N, tf - t0, r)
                            if r <= N else np.zeros_like(cpts))
            self._t0.append(t0)
            self._dt.append(tf - t0)
            self._stack.append(np.vstack(rows))
            j = np.arange(N + 1, dtype=float)
            self._basis.append((np.array([ops.binom(N, i) for i in range(N + 1)], dtype=float),
                                j, N - j))
        self.t_start = self._t0[0]
        self.t_end = self._t0[-1] + self._dt[-1]
        self._p_start = self._stack[0][0:3, 0].copy()
        self._p_end = self._stack[-1][0:3, -1].copy()

    def at(
        self,
        gamma: float,
        gamma_dot: float = 1.0,
        gamma_ddot: float = 0.0,
        gamma_dddot: float = 0.0,
    ) -> TargetState:
        """Target at virtual time γ with γ̇, γ̈, γ⃛ (2.13)/(2.14); outside the plan it rests."""
        if not (math.isfinite(gamma) and math.isfinite(gamma_dot)
                and math.isfinite(gamma_ddot) and math.isfinite(gamma_dddot)):
            raise ValueError("gamma and its derivatives must be finite, got "
                             f"{(gamma, gamma_dot, gamma_ddot, gamma_dddot)!r}")
        z = np.zeros(3)
        if gamma < self.t_start:
            return TargetState(self._p_start.copy(), z, z, z)
        if gamma > self.t_end:
            return TargetState(self._p_end.copy(), z, z, z)
        k = bisect_right(self._t0, gamma) - 1
        tau = (gamma - self._t0[k]) / self._dt[k]
        binom, j, n_j = self._basis[k]   # B_{j,N}(τ) = C(N,j) τ^j (1−τ)^(N−j) (A.2)
        d = self._stack[k] @ (binom * tau**j * (1.0 - tau) ** n_j)
        d1, d2, d3 = d[3:6], d[6:9], d[9:12]
        return TargetState(
            d[0:3],
            d1 * gamma_dot,
            d2 * gamma_dot**2 + d1 * gamma_ddot,
            d3 * gamma_dot**3 + 3.0 * d2 * gamma_dot * gamma_ddot + d1 * gamma_dddot,
        )


# --------------------------------------------------------------------------- measured velocity
class ConsistentVelocity:
    """The velocity the law damps, made consistent with the position estimate it tracks.

    An estimator that fuses position and velocity measurements separately (PX4's EKF2 on
    GNSS: its position and velocity errors are independent Markov processes) reports a v̂
    that is not the derivative of its p̂; on PX4 SIH they disagree by 0.1–0.26 m/s rms
    (0.6–0.8 m/s peaks) for seconds. Damping v̂, the law meets that as a force k_v δ that
    the position loop holds off with a slow error ≈ (k_v/k_p) δ in p̂. The complementary
    filter

        ẋ = v̂ + k (p̂ − x),   v = ẋ   ⇒   V = s/(s + k) V̂ + k/(s + k) s P̂

    passes d/dt p̂ below k (rad/s), where those errors live, and v̂ above it (no differenced
    noise; the agent's k, and why: `AgentConfig.velocity_blend_rad_s`). Discrete, per
    sample: x is predicted by the trapezoid of v̂, the miss e = p̂ − x_pred gives v = v̂ + g
    e with g = (1 − e^(−k dt))/dt, and x advances by g dt e, i.e. x integrates v; so a v̂
    that is p̂'s derivative (an ideal estimate, the mock) comes out unchanged, a constant
    disagreement δ decays exactly as δ e^(−k t), and v has no residual bias. k = 0 returns
    v̂ as reported. `update` takes one sample: t in seconds of the estimator's own clock
    (PX4 time_boot_ms), p, v (3,) ENU; a repeated t returns the last output, a gap over
    `max_gap_s` or a non-finite sample restarts it.
    """

    def __init__(self, k_rad_s: float, max_gap_s: float = 0.5) -> None:
        if not (math.isfinite(k_rad_s) and k_rad_s >= 0.0):
            raise ValueError(f"ConsistentVelocity k_rad_s must be finite and >= 0, "
                             f"got {k_rad_s!r}")
        self.k_rad_s = float(k_rad_s)
        self.max_gap_s = float(max_gap_s)
        self._t = math.nan
        self._x = self._v_in = self._v_out = np.zeros(3)

    def update(self, t: float, p_enu: ArrayLike, v_enu: ArrayLike) -> Array:
        p, v = np.asarray(p_enu, dtype=float), np.asarray(v_enu, dtype=float)
        if self.k_rad_s == 0.0:
            return v
        dt = t - self._t
        if dt == 0.0:
            return self._v_out
        if not (math.isfinite(t)  # on Python floats: a (3,) array's np.all costs more
                and all(map(math.isfinite, (*p.ravel().tolist(), *v.ravel().tolist())))):
            self._t = math.nan  # no state from a bad sample: restart at the next good one
            return v
        if not 0.0 < dt <= self.max_gap_s:
            self._t, self._x, self._v_in, self._v_out = t, p, v, v  # (re)start at p̂, v̂
            return v
        x = self._x + 0.5 * (self._v_in + v) * dt
        gain = (1.0 - math.exp(-self.k_rad_s * dt)) / dt
        miss = p - x
        self._t, self._x, self._v_in = t, x + gain * dt * miss, v
        self._v_out = v + gain * miss
        return self._v_out


# --------------------------------------------------------------------------- predicted attitude
Vec3 = tuple[float, float, float]


class AttitudePredictor:
    """The attitude the law answers, predicted over the inner loop's delay (a Smith
    predictor on the rate commands).

    (5.12) assumes the commanded rates act at once. PX4's rate loop meets them as
    ω = lag_τ(ω_c(t − d)) per axis (delay d, first-order lag τ: ``bench/step_px4_rates.py``
    measures both), and the attitude the law reads is older again by its age at use. Closed
    through that, the attitude loop's gain near crossover (≈ k_R + k_v: the analytic ω_D of
    (5.12) feeds back the current b̂3 through v̇) meets ≈ 80–90 ms of lag at ≈ 2 Hz and
    keeps almost no phase margin: a 2 Hz oscillation of the commanded rates. The predictor
    takes the delay out of the loop and leaves the lag: it runs the undelayed model
    ω₀ = lag_τ(ω_c) on the commands sent (held between sends) and returns

        R_pred = R_meas · Exp(∫_{t_meas − d}^{t} ω₀ ds)        (body frame, per axis d)

    i.e. R(t + d), the attitude the command computed now will meet — anchored on every
    measurement, so a model error stays bounded by ‖ω‖ over the horizon and never
    accumulates. `sent(t, ω_c)` records a command at its send time; `predict(t, R, t_meas)`
    takes the measured R (FLU → ENU) received at t_meas (all on the agent's clock); an
    older measurement than `max_age_s` is predicted over max_age_s only. With no command
    in the last max_age_s (setpoints stopped) the history is dropped and R returned as
    measured; so is R when delay and τ are all 0 and R is current."""

    def __init__(self, delay_s: Sequence[float], tau_s: Sequence[float],
                 max_age_s: float = 0.1) -> None:
        d, tau = tuple(float(x) for x in delay_s), tuple(float(x) for x in tau_s)
        if len(d) != 3 or len(tau) != 3 or not all(
                math.isfinite(x) and x >= 0.0 for x in (*d, *tau, max_age_s)):
            raise ValueError("AttitudePredictor needs 3 finite delays and 3 finite time "
                             f"constants >= 0, got {delay_s!r}, {tau_s!r}")
        self.delay_s, self.tau_s = d, tau
        self.max_age_s = float(max_age_s)
        self._t: list[float] = []        # send times
        self._u: list[Vec3] = []         # commands
        self._w0: list[Vec3] = []        # the undelayed model's rate at each send time

    def reset(self) -> None:
        self._t, self._u, self._w0 = [], [], []

    def sent(self, t: float, omega_flu: ArrayLike) -> None:
        """Record the command sent at t (clock seconds; non-decreasing)."""
        u0, u1, u2 = np.asarray(omega_flu, dtype=float).reshape(3).tolist()
        if not math.isfinite(u0 + u1 + u2):
            return
        if self._t and t < self._t[-1]:
            self.reset()
        if self._t:   # ω₀ at t: the last command held since its send, through the lag
            dt, (v0, v1, v2), (w0, w1, w2) = t - self._t[-1], self._u[-1], self._w0[-1]
            f0, f1, f2 = (math.exp(-dt / tau) if tau > 0.0 else 0.0 for tau in self.tau_s)
            w = (v0 + (w0 - v0) * f0, v1 + (w1 - v1) * f1, v2 + (w2 - v2) * f2)
        else:
            w = (0.0, 0.0, 0.0)
        self._t.append(float(t))
        self._u.append((u0, u1, u2))
        self._w0.append(w)
        horizon = max(self.delay_s) + self.max_age_s
        k = bisect_right(self._t, t - horizon) - 1   # the segment holding t − horizon stays
        if k > 0:
            del self._t[:k], self._u[:k], self._w0[:k]

    def rotation_flu(self, t: float, t_measured: float) -> Vec3:
        """∫_{t_measured − d}^{t} ω₀ ds per axis, rad (zero before the first command)."""
        out = [0.0, 0.0, 0.0]
        n = len(self._t)
        for i in range(3):
            a, tau = t_measured - self.delay_s[i], self.tau_s[i]
            for k in range(bisect_right(self._t, a) - 1 if a > self._t[0] else 0, n):
                t0 = self._t[k]
                t1 = self._t[k + 1] if k + 1 < n else t
                lo, hi = max(a, t0), min(t, t1)
                if hi <= lo:
                    continue
                u, w = self._u[k][i], self._w0[k][i]
                if tau > 0.0:
                    out[i] += u * (hi - lo) + (w - u) * tau * (
                        math.exp(-(lo - t0) / tau) - math.exp(-(hi - t0) / tau))
                else:
                    out[i] += u * (hi - lo)
        return (out[0], out[1], out[2])

    def predict(self, t: float, R_enu_flu: Array, t_measured: float,
                lead_s: float = 0.0) -> Array:
        """R_meas · Exp(φ), φ = `rotation_flu(t + lead_s, t_measured)` (Rodrigues): with
        lead_s, the last command is taken as held for lead_s more (half a control period
        centres the prediction on the period the next command holds for)."""
        if not self._t or t - self._t[-1] > self.max_age_s or not (
                math.isfinite(t_measured) and t_measured <= t):
            if self._t and t - self._t[-1] > self.max_age_s:
                self.reset()
            return R_enu_flu
        t_measured = max(t_measured, t - self.max_age_s)
        x, y, z = self.rotation_flu(t + lead_s, t_measured)
        th2 = x * x + y * y + z * z
        if th2 < 1e-18:
            return R_enu_flu
        th = math.sqrt(th2)
        s, c1 = math.sin(th) / th, (1.0 - math.cos(th)) / th2
        xy, xz, yz = c1 * x * y, c1 * x * z, c1 * y * z
        E = np.array(((1.0 - c1 * (y * y + z * z), xy - s * z, xz + s * y),
                      (xy + s * z, 1.0 - c1 * (x * x + z * z), yz - s * x),
                      (xz - s * y, yz + s * x, 1.0 - c1 * (x * x + y * y))))
        return R_enu_flu @ E


# --------------------------------------------------------------------------- the law
# The per-cycle arithmetic is on 3-tuples of Python floats: for 3-vectors this is several
# times faster than numpy's per-call overhead, and keeps `step` well under 50 µs.


def _dot(a: Vec3, b: Vec3) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a: Vec3, b: Vec3) -> Vec3:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _lin(ka: float, a: Vec3, kb: float, b: Vec3) -> Vec3:
    """ka a + kb b."""
    return (ka * a[0] + kb * b[0], ka * a[1] + kb * b[1], ka * a[2] + kb * b[2])


def _unit_and_rate(x: Vec3, x_dot: Vec3) -> tuple[Vec3, Vec3, float]:
    """u = x/‖x‖, u̇ = (ẋ − u (u·ẋ))/‖x‖ and ‖x‖ (0 → NaN, caught by the caller)."""
    n = math.sqrt(_dot(x, x))
    inv = 1.0 / n if n > 0.0 else math.nan
    u = (x[0] * inv, x[1] * inv, x[2] * inv)
    along = _dot(u, x_dot)
    return u, _lin(inv, x_dot, -along * inv, u), n


def _sat(x: Vec3, s: float) -> Vec3:
    """Vector saturation σ_s(x) = x min(1, s/‖x‖) of Lemma 1."""
    n2 = _dot(x, x)
    if n2 <= s * s:
        return x
    k = s / math.sqrt(n2)
    return (k * x[0], k * x[1], k * x[2])


def _sat_dot(x: Vec3, x_dot: Vec3, s: float) -> Vec3:
    """d/dt σ_s(x): ẋ inside the ball, (s/‖x‖)(ẋ − x (x·ẋ)/‖x‖²) outside."""
    n2 = _dot(x, x)
    if n2 <= s * s:
        return x_dot
    k = s / math.sqrt(n2)
    return _lin(k, x_dot, -k * _dot(x, x_dot) / n2, x)


def _level(R_enu_flu: Array) -> Array:
    """Level attitude (zero roll/pitch) with the heading of R_enu_flu; identity if undefined."""
    if np.all(np.isfinite(R_enu_flu)):
        c, s = R_enu_flu[0, 0], R_enu_flu[1, 0]
        n = math.hypot(c, s)
        if n > 1e-6:
            c, s = c / n, s / n
            return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return np.eye(3)


@dataclass
class VTController:
    """The VT tracking law (5.5)/(5.11)/(5.12) for one vehicle (``config.law`` selects the
    printed (5.5) or the saturated variant); `step` is the per-cycle call.

    ``error_count`` counts hold commands (non-finite values, or a desired frame that is
    undefined) and ``last_error`` says why; ``yaw`` is the heading policy (default: face the
    target's velocity).
    """

    config: ControllerConfig
    yaw: YawPolicy = field(default_factory=FaceVelocity)
    error_count: int = field(default=0, init=False)
    last_error: str | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        if not isinstance(self.config, ControllerConfig):
            raise ValueError("config must be a ControllerConfig")
        self._t_max = self.config.max_thrust_n

    def set_hover_thrust(self, hover_thrust_norm: float) -> None:
        """Use another hover thrust (``ControllerConfig.hover_thrust_norm``, e.g. estimated
        on line: `offboard.hover_thrust`) in the thrust mapping T_max of (5.11); the law
        is unchanged. ValueError outside (0, 1)."""
        self.config = dataclasses.replace(self.config, hover_thrust_norm=hover_thrust_norm)
        self._t_max = self.config.max_thrust_n

    def hold(self, state: VehicleState, reason: str) -> RateThrustCommand:
        """Safe hold: zero rates, hover thrust, level desired attitude; counts the error."""
        self.error_count += 1
        self.last_error = reason
        c = self.config
        nan3 = np.full(3, np.nan)
        return RateThrustCommand(
            t=state.t,
            omega_flu=np.zeros(3),
            thrust_n=c.mass_kg * c.g_mps2,
            thrust_norm=c.hover_thrust_norm,
            R_enu_flu_c=_level(state.R_enu_flu),
            hold=True,
            errors=TrackingErrors(nan3, nan3, math.nan, nan3),
        )

    def step(self, state: VehicleState, target: TargetState) -> RateThrustCommand:
        """One evaluation of (5.3)–(5.12): state and target (ENU/FLU) → rate/thrust command."""
        p, v, w = state.p_enu.tolist(), state.v_enu.tolist(), state.omega_flu.tolist()
        R = state.R_enu_flu.tolist()
        if not math.isfinite(sum(p) + sum(v) + sum(w) + sum(R[0]) + sum(R[1]) + sum(R[2])
                             + state.t):
            return self.hold(state, "non-finite vehicle state")
        p_d, v_d = target.p_enu.tolist(), target.v_enu.tolist()
        a_d, j_d = target.a_enu.tolist(), target.j_enu.tolist()
        if not math.isfinite(sum(p_d) + sum(v_d) + sum(a_d) + sum(j_d)):
            return self.hold(state, "non-finite target")
        c = self.config
        m, g, kp, kv = c.mass_kg, c.g_mps2, c.kp, c.kv
        # (5.3)/(5.4) errors; (5.5) desired thrust vector F.
        e_p = _lin(1.0, p_d, -1.0, p)
        e_v = _lin(1.0, v_d, -1.0, v)
        k_d = c.drag_n_s_per_m
        printed = c.law == "printed"
        if printed:  # force gains k_p = m kp, k_v = m kv, plus Lemma 1's sign terms
            k_pe, k_ve = m * kp, m * kv
            F = _lin(m, a_d, 1.0, _lin(k_pe, e_p, k_ve, e_v))
            F = (F[0] + k_d * v[0], F[1] + k_d * v[1], F[2] + m * g + k_d * v[2])
            if _dot(F, F) <= (_LEMMA1_GUARD * m * g) ** 2:
                s_p = math.copysign(1.0, e_p[2]) if e_p[2] else 0.0
                s_v = math.copysign(1.0, e_v[2]) if e_v[2] else 0.0
                k_pe, k_ve = k_pe + s_p, k_ve + s_v
                F = _lin(1.0, F, 1.0, _lin(s_p, e_p, s_v, e_v))
        else:
            F = _lin(m, a_d, m, _lin(kp, _sat(e_p, c.s_p), kv, _sat(e_v, c.s_v)))
            F = (F[0] + k_d * v[0], F[1] + k_d * v[1], F[2] + m * g + k_d * v[2])
        # (5.11) thrust along the current b̂3, clamped to what the rotors can give.
        b3 = (R[0][2], R[1][2], R[2][2])
        thrust_n = min(max(_dot(F, b3), 0.0), self._t_max)
        # Analytic Ḟ: ė_p = e_v, v̇ = −g e3 + (T/m) b̂3 − (k_d/m) v (the model with the
        # applied T), ė_v = p̈_d − v̇.
        v_dot = _lin(thrust_n / m, b3, -k_d / m, v)
        v_dot = (v_dot[0], v_dot[1], v_dot[2] - g)
        e_v_dot = _lin(1.0, a_d, -1.0, v_dot)
        if printed:
            F_dot = _lin(m, j_d, 1.0, _lin(k_pe, e_v, k_ve, e_v_dot))
        else:
            F_dot = _lin(m, j_d, m, _lin(kp, _sat_dot(e_p, e_v, c.s_p),
                                          kv, _sat_dot(e_v, e_v_dot, c.s_v)))
        F_dot = _lin(1.0, F_dot, k_d, v_dot)
        b3c, b3c_dot, n_F = _unit_and_rate(F, F_dot)
        if not n_F > _LEMMA1_GUARD * m * g:
            return self.hold(state, "desired thrust vector vanished (Lemma 1 bound exceeded)")
        # Heading: b̂2D = b̂3D × b̂1r / ‖·‖, b̂1D = b̂2D × b̂3D, and their derivatives.
        b1r, b1r_dot = self.yaw.heading(state, target)
        cv = _cross(b3c, b1r)
        if _dot(cv, cv) < 1e-6:  # heading reference along the thrust axis: use the body x axis
            b1r, b1r_dot = current_heading(state)
            cv = _cross(b3c, b1r)
            if not _dot(cv, cv) > 1e-18:
                return self.hold(state, "heading undefined: body x axis along desired thrust")
        cv_dot = _lin(1.0, _cross(b3c_dot, b1r), 1.0, _cross(b3c, b1r_dot))
        b2c, b2c_dot, _ = _unit_and_rate(cv, cv_dot)
        b1c = _cross(b2c, b3c)
        b1c_dot = _lin(1.0, _cross(b2c_dot, b3c), 1.0, _cross(b2c, b3c_dot))
        omega_d = (_dot(b3c, b2c_dot), _dot(b1c, b3c_dot), _dot(b2c, b1c_dot))
        # (5.12) as printed: rates from the attitude error R̃ = R_cᵀ R (R̃_ij = b̂iD · R e_j).
        cols = ((R[0][0], R[1][0], R[2][0]), (R[0][1], R[1][1], R[2][1]), b3)
        Rt = [[_dot(bi, cj) for cj in cols] for bi in (b1c, b2c, b3c)]
        e_R = (0.5 * (Rt[2][1] - Rt[1][2]), 0.5 * (Rt[0][2] - Rt[2][0]),
               0.5 * (Rt[1][0] - Rt[0][1]))
        psi = 0.5 * (3.0 - Rt[0][0] - Rt[1][1] - Rt[2][2])
        k_R = (c.kR, c.kR, c.kR_yaw)
        omega_c = [Rt[0][i] * omega_d[0] + Rt[1][i] * omega_d[1] + Rt[2][i] * omega_d[2]
                   - k_R[i] * e_R[i] for i in range(3)]
        if not math.isfinite(sum(omega_c) + thrust_n):
            return self.hold(state, "non-finite command")
        lim = c.max_rate_flu
        omega_c = [min(max(omega_c[i], -lim[i]), lim[i]) for i in range(3)]
        return RateThrustCommand(
            t=state.t,
            omega_flu=np.array(omega_c),
            thrust_n=thrust_n,
            thrust_norm=c.thrust_norm_from_n(thrust_n),
            R_enu_flu_c=np.array((b1c, b2c, b3c)).T,
            hold=False,
            errors=TrackingErrors(np.array(e_p), np.array(e_v), psi, np.array(e_R)),
        )
