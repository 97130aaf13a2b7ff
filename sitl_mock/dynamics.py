"""Quadrotor dynamics for the mock PX4 SITL — numeric core, no I/O, NED/FRD like PX4.

Model (thesis eq. 5.1, plus what the thesis leaves to the autopilot):

    ṗ = v
    m v̇ = m g e3 − T R e3 − k_d (v − w)          (NED, thrust along −z of FRD)
    Ṙ = R ω^                                      (R = R_ned_frd maps FRD vectors to NED)
    ω̇ = (sat(ω_sp(t − d)) − ω) / τ_ω              (first-order closed rate loop, per axis)
    Ṫ = (T_sp(t − d) − T) / τ_T                    (motor / thrust lag)

with the PX4 thrust curve ``T_sp = T_max ((1 − a) u + a u²)`` for normalised collective
thrust ``u ∈ [0, 1]`` (``a`` = ``THR_MDL_FAC``) and ``T_max`` chosen so that ``u =
hover_thrust_norm`` (PX4 ``MPC_THR_HOVER``) balances gravity. Linear drag ``k_d`` acts on the
air-relative velocity (wind ``w`` = constant + Ornstein–Uhlenbeck gusts), as PX4's SIH model
does (``SIH_KDV``). Ground contact: the vehicle cannot sink below z = 0; on the ground it
rests level with zero velocity and rates until the thrust lifts it. The input delay d
holds commands back by a whole number of physics steps (one d for roll and pitch, one for
yaw, one for thrust; τ_ω is one for roll and pitch, one for yaw): together they are PX4's
inner loop as an offboard client meets it (see ``QuadrotorParams``). Optional Gaussian
noise is applied only to the *observed* state (``observe``), never to the truth.

Integration is fixed-step RK4 at ``1 / dt_max_s`` ≥ 250 Hz, vectorised over ``n``
vehicles; wind and noise come from ``numpy.random.default_rng(seed)`` so runs are
deterministic for a given seed.

Public API::

    QuadrotorParams(...)                       frozen physical/inner-loop parameters
    VehicleState                               frozen truth record of one vehicle
    QuadrotorSim(n, params=None, seed=0, ideal_inner_loop=False, dt_max_s=1/250)
        .reset(i, p_ned=(0, 0, 0), yaw_rad=0.0)    place vehicle i at rest
        .set_params(i, params)                      per-vehicle parameters
        .step(dt_s, omega_sp_frd (n, 3), thrust_norm (n,))   advance all vehicles
        .state(i) -> VehicleState                   truth
        .observe(i) -> VehicleState                 truth + sensor noise
        .observe_all() -> FleetObservation          the same for every vehicle (arrays)
        .t_s, .p_ned, .v_ned, .R_ned_frd, .omega_frd, .thrust_n, .on_ground  (arrays)
    fit_delayed_lag(dt_s, u, y) -> (d, τ, gain, rms)   inner-loop step-response fit

With ``ideal_inner_loop=True`` the commanded body rates and thrust are applied instantly
(no rate/thrust lag, no delay): the plant becomes exactly eq. 5.1 with ω and T as inputs,
which is what controller proofs assume.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

G_MPS2 = 9.80665
"""Standard gravity, m/s² (PX4 ``CONSTANTS_ONE_G``)."""

_N_FEAT = 19 + 27 + 3
_R_COL2 = slice(8, 15, 3)   # packed columns of R[:, 2] (body z in NED)
# ω^[k, c] = sign · ω_d for these (k, c, d, sign): the skew matrix of eq. 5.1.
_HAT_TERMS = ((0, 1, 2, -1.0), (0, 2, 1, 1.0), (1, 0, 2, 1.0), (1, 2, 0, -1.0),
              (2, 0, 1, -1.0), (2, 1, 0, 1.0))


def _vec3(name: str, value: ArrayLike) -> tuple[float, float, float]:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


@dataclass(frozen=True)
class QuadrotorParams:
    """Physical and inner-loop parameters of one quadrotor (SI units, FRD body axes).

    Defaults reproduce what PX4 SITL with its SIH quadrotor (``src/modules/simulation/
    simulator_sih/sih.cpp``, ``sih_params.yaml``) was observed to do: hover at
    ``hover_thrust_norm`` = 0.5 (``MPC_THR_HOVER``), and type_mask 128 / zero rates / thrust
    0.75 from the ground climbs to ≈ 5 m/s in ≈ 3 s (net 0.5 g against linear drag
    0.9 N·s/m on 1 kg).

    The inner loop (``rate_time_constant_s``, ``yaw_rate_time_constant_s`` and the three
    input delays) is PX4's rate controller (``src/modules/mc_rate_control``; SITL defaults
    MC_ROLLRATE_P 0.15, I 0.2, D 0.003, MC_YAWRATE_P 0.2, I 0.1, K 1) on SIH's motors
    (SIH_T_TAU 0.05 s, SIH_Q_MAX 0.1 N·m, SIH_L_ROLL 0.2 m, SIH_IXX 0.025, SIH_IZZ 0.03
    kg·m²) as ``bench/step_px4_rates.py`` measured it end to end: SET_ATTITUDE_TARGET body
    rates and thrust (type_mask 128) sent → ATTITUDE body rates / HIGHRES_IMU z specific
    force, ± 1 rad/s rate doublets and ± 0.08 thrust doublets in hover, fitted
    y = lag_τ(u(t − d)) by `fit_delayed_lag`. PX4 SITL (commit 752ecd3d, SIH quadrotor),
    3 flights at load 3–5 on 2 cores and one with ± 0.3 rad/s doublets at load 8 (the small
    signal is no faster); the same flight on the mock gives its own d and τ back (d = 0
    before these defaults):

    - roll / pitch: d = 28–44 ms, τ = 40–60 ms (gain 1.04–1.1: a little overshoot) →
      32 ms, 52 ms;
    - yaw: d = 120–128 ms, τ = 315–330 ms → 120 ms, 325 ms. PX4's yaw is weak: SIH's rotor
      drag torque (SIH_Q_MAX) is small against its yaw inertia and PX4's allocator gives yaw
      the lowest priority;
    - thrust: d = 0–12 ms, τ = 20–40 ms (HIGHRES_IMU's noise dominates the fit's
      residual): 12 ms, and τ stays 30 ms.

    Without the delays the mock's attitude loop had ≈ 20° more phase margin than PX4's at
    the flight attitude gain (k_R = 10 1/s): PX4's flights show a ≈ 2 Hz attitude
    oscillation in the commanded rates (94 % of their power in 1.5–3 Hz on the 1-vehicle
    crossing of ``bench/bench_px4.py``) that the undelayed mock did not have.
    """

    mass_kg: float = 1.0
    hover_thrust_norm: float = 0.5
    """Normalised thrust that balances gravity (physical twin of PX4 ``MPC_THR_HOVER``)."""
    thrust_model_factor: float = 0.0
    """PX4 ``THR_MDL_FAC``: 0 = linear thrust curve, 1 = quadratic."""
    linear_drag_n_s_per_m: float = 0.9
    rate_time_constant_s: float = 0.052
    """Time constant of the closed roll and pitch rate loops (first-order response)."""
    yaw_rate_time_constant_s: float = 0.325
    """Time constant of the closed yaw rate loop."""
    thrust_time_constant_s: float = 0.03
    max_rate_frd: tuple[float, float, float] = (
        math.radians(220.0),
        math.radians(220.0),
        math.radians(200.0),
    )
    """Saturation of commanded body rates, rad/s (PX4 MC_ROLLRATE_MAX/PITCHRATE/YAWRATE)."""
    input_delay_s: float = 0.032
    """Delay of roll and pitch rate commands, rounded to whole physics steps."""
    yaw_input_delay_s: float = 0.12
    """Delay of yaw rate commands, rounded to whole physics steps."""
    thrust_input_delay_s: float = 0.012
    """Delay of thrust commands, rounded to whole physics steps."""
    wind_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Constant wind velocity in NED, m/s."""
    gust_std_mps: float = 0.0
    """Standard deviation of each NED gust component (Ornstein–Uhlenbeck), m/s."""
    gust_time_constant_s: float = 2.0
    noise_p_m: float = 0.0
    """Std of position noise on observed states, m (per axis)."""
    noise_v_mps: float = 0.0
    noise_att_rad: float = 0.0
    noise_omega_radps: float = 0.0

    def __post_init__(self) -> None:
        positive = ("mass_kg", "rate_time_constant_s", "yaw_rate_time_constant_s",
                    "thrust_time_constant_s", "gust_time_constant_s")
        non_negative = ("linear_drag_n_s_per_m", "input_delay_s", "yaw_input_delay_s",
                        "thrust_input_delay_s", "gust_std_mps",
                        "noise_p_m", "noise_v_mps", "noise_att_rad", "noise_omega_radps")
        for f in fields(self):
            if f.name in positive + non_negative:
                value = getattr(self, f.name)
                if not isinstance(value, (int, float)) or not math.isfinite(value):
                    raise ValueError(f"QuadrotorParams.{f.name} must be a finite number")
                if f.name in positive and value <= 0.0:
                    raise ValueError(f"QuadrotorParams.{f.name} must be > 0, got {value}")
                if value < 0.0:
                    raise ValueError(f"QuadrotorParams.{f.name} must be >= 0, got {value}")
        if not 0.0 < self.hover_thrust_norm < 1.0:
            raise ValueError("QuadrotorParams.hover_thrust_norm must be in (0, 1)")
        if not 0.0 <= self.thrust_model_factor <= 1.0:
            raise ValueError("QuadrotorParams.thrust_model_factor must be in [0, 1]")
        rates = _vec3("QuadrotorParams.max_rate_frd", self.max_rate_frd)
        if min(rates) <= 0.0:
            raise ValueError("QuadrotorParams.max_rate_frd must be > 0 on every axis")
        object.__setattr__(self, "max_rate_frd", rates)
        object.__setattr__(self, "wind_ned", _vec3("QuadrotorParams.wind_ned", self.wind_ned))

    def thrust_curve(self, thrust_norm: ArrayLike) -> NDArray[np.float64]:
        """Normalised thrust in [0, 1] → thrust in N (PX4 THR_MDL_FAC curve), shape kept."""
        u = np.clip(np.asarray(thrust_norm, dtype=float), 0.0, 1.0)
        a = self.thrust_model_factor
        return self.max_thrust_n * ((1.0 - a) * u + a * u * u)

    @property
    def max_thrust_n(self) -> float:
        """Thrust at u = 1, N, such that u = hover_thrust_norm gives m g."""
        a, uh = self.thrust_model_factor, self.hover_thrust_norm
        return self.mass_kg * G_MPS2 / ((1.0 - a) * uh + a * uh * uh)


@dataclass(frozen=True)
class VehicleState:
    """Truth (or observed) state of one vehicle at time ``t_s`` (seconds of sim time).

    ``R_ned_frd`` (3, 3) is the attitude of FRD relative to NED, mapping FRD vectors to NED;
    ``q_wxyz`` is the same attitude as a MAVLink-order quaternion. ``omega_frd`` is the angular
    velocity of FRD relative to NED, expressed in FRD (rad/s). ``specific_force_frd`` is what
    an accelerometer measures (m/s², ≈ (0, 0, −g) at rest).
    """

    t_s: float
    p_ned: NDArray[np.float64]
    v_ned: NDArray[np.float64]
    R_ned_frd: NDArray[np.float64]
    omega_frd: NDArray[np.float64]
    thrust_n: float
    specific_force_frd: NDArray[np.float64]
    on_ground: bool

    @property
    def q_wxyz(self) -> NDArray[np.float64]:
        """Attitude quaternion (w, x, y, z) of FRD relative to NED."""
        x, y, z, w = Rotation.from_matrix(self.R_ned_frd).as_quat()
        return np.array([w, x, y, z]) if w >= 0.0 else -np.array([w, x, y, z])


@dataclass(frozen=True)
class FleetObservation:
    """Observed states of all ``n`` vehicles (arrays with a leading vehicle axis, as in
    ``VehicleState``): p_ned (n, 3), v_ned (n, 3), R_ned_frd (n, 3, 3), omega_frd (n, 3),
    thrust_n (n,), specific_force_frd (n, 3), on_ground (n,)."""

    t_s: float
    p_ned: NDArray[np.float64]
    v_ned: NDArray[np.float64]
    R_ned_frd: NDArray[np.float64]
    omega_frd: NDArray[np.float64]
    thrust_n: NDArray[np.float64]
    specific_force_frd: NDArray[np.float64]
    on_ground: NDArray[np.bool_]


def _level_with_yaw(R: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation matrices (n, 3, 3) with the same heading as ``R`` but zero roll/pitch."""
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.zeros_like(R)
    out[..., 0, 0], out[..., 0, 1] = c, -s
    out[..., 1, 0], out[..., 1, 1] = s, c
    out[..., 2, 2] = 1.0
    return out


class QuadrotorSim:
    """``n`` quadrotors integrated together by fixed-step RK4 (NED/FRD, SI units).

    ``step(dt_s, omega_sp_frd, thrust_norm)`` advances every vehicle by ``dt_s`` using
    ``ceil(dt_s / dt_max_s)`` equal RK4 sub-steps, holding the commands (shape (n, 3) rad/s in
    FRD, and (n,) in [0, 1]; a (3,) / scalar command broadcasts to all vehicles) constant.
    """

    def __init__(
        self,
        n: int,
        params: QuadrotorParams | Sequence[QuadrotorParams] | None = None,
        *,
        seed: int = 0,
        ideal_inner_loop: bool = False,
        dt_max_s: float = 1.0 / 250.0,
    ) -> None:
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be a positive int, got {n!r}")
        if not (0.0 < dt_max_s <= 1.0 / 250.0):
            raise ValueError(f"dt_max_s must be in (0, 1/250] (RK4 at >= 250 Hz), got {dt_max_s}")
        if params is None:
            plist = [QuadrotorParams() for _ in range(n)]
        elif isinstance(params, QuadrotorParams):
            plist = [params] * n
        else:
            plist = list(params)
            if len(plist) != n or not all(isinstance(p, QuadrotorParams) for p in plist):
                raise ValueError(f"params must be one QuadrotorParams or {n} of them")
        self.n = n
        self.dt_max_s = float(dt_max_s)
        self.ideal_inner_loop = bool(ideal_inner_loop)
        self._rng = np.random.default_rng(seed)
        self._noise_rng = np.random.default_rng([seed, 1])
        self.t_s = 0.0
        self._steps = 0
        # Packed state, one row per vehicle: p_ned 0:3, v_ned 3:6, R_ned_frd 6:15 (row-major),
        # omega_frd 15:18, thrust_n 18.
        self._x = np.zeros((n, 19))
        self._x[:, 6:15] = np.eye(3).ravel()
        self.on_ground = np.ones(n, dtype=bool)
        self.gust_ned = np.zeros((n, 3))
        self._params: list[QuadrotorParams] = []
        self._mass = np.zeros(n)
        self._tau_w = np.ones((n, 3))
        self._tau_t = np.zeros(n)
        self._max_rate = np.zeros((n, 3))
        self._wind = np.zeros((n, 3))
        self._gust_std = np.zeros(n)
        self._gust_tau = np.ones(n)
        self._delay_steps = np.zeros((n, 4), dtype=int)   # roll, pitch, yaw, thrust
        self._drag_per_kg = np.zeros(n)
        self._rows = np.arange(n)[:, None]
        self._channels = np.arange(4)[None, :]
        self._M = np.zeros((n, _N_FEAT, 19))
        self._phi = np.zeros((n, _N_FEAT))
        self._phi_outer = self._phi[:, 19:46].reshape(n, 9, 3)   # a view: R ⊗ ω block
        self._M_shared: NDArray[np.float64] | None = None
        self._has_gusts = False
        self._noise = np.zeros((n, 4))
        self._has_noise = False
        self._max_thrust = np.zeros(n)
        self._thr_fac = np.zeros(n)
        self._params = list(plist)
        for i, p in enumerate(plist):
            self._load_params(i, p)
        self._cmd_hist = np.zeros((1, n, 4))
        self._hist_head = 0
        self._resize_history()

    # ----------------------------------------------------------------- configuration
    def params(self, i: int) -> QuadrotorParams:
        """Parameters of vehicle ``i``."""
        return self._params[self._index(i)]

    def set_params(self, i: int, params: QuadrotorParams) -> None:
        """Replace vehicle ``i``'s parameters (takes effect at the next step)."""
        if not isinstance(params, QuadrotorParams):
            raise ValueError("params must be a QuadrotorParams")
        i = self._index(i)
        self._params[i] = params
        self._load_params(i, params)
        self._resize_history()

    def _load_params(self, i: int, p: QuadrotorParams) -> None:
        self._mass[i] = p.mass_kg
        self._tau_w[i] = (p.rate_time_constant_s, p.rate_time_constant_s,
                          p.yaw_rate_time_constant_s)
        self._tau_t[i] = p.thrust_time_constant_s
        self._max_rate[i] = p.max_rate_frd
        self._wind[i] = p.wind_ned
        self._gust_std[i] = p.gust_std_mps
        self._gust_tau[i] = p.gust_time_constant_s
        d, d_yaw, d_thrust = (round(x / self.dt_max_s) for x in
                              (p.input_delay_s, p.yaw_input_delay_s, p.thrust_input_delay_s))
        self._delay_steps[i] = (d, d, d_yaw, d_thrust)
        self._max_thrust[i] = p.max_thrust_n
        self._thr_fac[i] = p.thrust_model_factor
        self._drag_per_kg[i] = p.linear_drag_n_s_per_m / p.mass_kg
        self._has_gusts = bool(np.any(self._gust_std > 0.0))
        self._noise[i] = (p.noise_p_m, p.noise_v_mps, p.noise_att_rad, p.noise_omega_radps)
        self._has_noise = bool(self._noise.any())
        self._M[i] = self._system_matrix(p)
        same = all(q == self._params[0] for q in self._params)
        self._M_shared = self._M[0] if same else None
        # Constant inputs (gravity, wind drag), rebuilt on the next step.
        self._c_base: NDArray[np.float64] | None = None
        self._linear_thrust = not self._thr_fac.any()

    def _resize_history(self) -> None:
        length = int(self._delay_steps.max()) + 1
        if length != self._cmd_hist.shape[0]:
            self._cmd_hist = np.zeros((length, self.n, 4))
            self._hist_head = 0

    def _index(self, i: int) -> int:
        if not isinstance(i, (int, np.integer)) or not 0 <= i < self.n:
            raise ValueError(f"vehicle index must be in [0, {self.n}), got {i!r}")
        return int(i)

    def reset(self, i: int, p_ned: ArrayLike = (0.0, 0.0, 0.0), yaw_rad: float = 0.0) -> None:
        """Put vehicle ``i`` at rest at ``p_ned`` (m; z ≤ 0 is above ground) facing ``yaw_rad``."""
        i = self._index(i)
        p = np.asarray(_vec3("p_ned", p_ned))
        if p[2] > 0.0:
            raise ValueError(f"p_ned z must be <= 0 (NED, ground at 0), got {p[2]}")
        if not math.isfinite(yaw_rad):
            raise ValueError("yaw_rad must be finite")
        hover_n = self._mass[i] * G_MPS2
        self.on_ground[i] = p[2] >= 0.0
        self._x[i] = 0.0
        self._x[i, 0:3] = p
        self._x[i, 6:15] = Rotation.from_euler("z", yaw_rad).as_matrix().ravel()
        self._x[i, 18] = 0.0 if self.on_ground[i] else hover_n
        self._cmd_hist[:, i, :3] = 0.0
        self._cmd_hist[:, i, 3] = self._x[i, 18]

    @property
    def p_ned(self) -> NDArray[np.float64]:
        """Positions (n, 3), m, NED relative to the simulation origin (read-only view)."""
        return self._view(0, 3)

    @property
    def v_ned(self) -> NDArray[np.float64]:
        """Velocities (n, 3), m/s, NED."""
        return self._view(3, 6)

    @property
    def R_ned_frd(self) -> NDArray[np.float64]:
        """Attitudes (n, 3, 3): FRD relative to NED, mapping FRD vectors to NED."""
        return self._view(6, 15).reshape(self.n, 3, 3)

    @property
    def omega_frd(self) -> NDArray[np.float64]:
        """Body rates (n, 3), rad/s, of FRD relative to NED expressed in FRD."""
        return self._view(15, 18)

    @property
    def thrust_n(self) -> NDArray[np.float64]:
        """Collective thrust (n,), N, along −z of FRD."""
        return self._view(18, 19)[:, 0]

    def _view(self, a: int, b: int) -> NDArray[np.float64]:
        v = self._x[:, a:b]
        v.flags.writeable = False
        return v

    # ----------------------------------------------------------------- dynamics
    def _system_matrix(self, p: QuadrotorParams) -> NDArray[np.float64]:
        """(49, 19) matrix M with ẋ = φ(x) M + c for one vehicle (see ``_deriv``)."""
        M = np.zeros((_N_FEAT, 19))
        tau_w = (p.rate_time_constant_s, p.rate_time_constant_s, p.yaw_rate_time_constant_s)
        for j in range(3):
            M[3 + j, j] = 1.0                                         # ṗ = v
            M[3 + j, 3 + j] = -p.linear_drag_n_s_per_m / p.mass_kg    # −k_d v / m
            M[46 + j, 3 + j] = -1.0 / p.mass_kg                       # −(T/m) R e3
            if not self.ideal_inner_loop:
                M[15 + j, 15 + j] = -1.0 / tau_w[j]                   # −ω / τ_ω
        if not self.ideal_inner_loop:
            M[18, 18] = -1.0 / p.thrust_time_constant_s               # −T / τ_T
        for r in range(3):                                            # Ṙ = R ω^
            for k, c, d, sign in _HAT_TERMS:
                M[19 + 3 * (3 * r + k) + d, 6 + 3 * r + c] += sign
        return M

    def _deriv(self, x, c):
        """ẋ for packed states x (n, 19): eq. 5.1 + inner loops as ẋ = φ(x) M + c, with
        features φ = [x, R ⊗ ω (27), T R e3 (3)] and c the constant inputs (gravity, wind drag,
        ω_sp/τ_ω, T_sp/τ_T); one (batched) matrix product instead of many small array ops."""
        phi = self._phi   # preallocated (n, 49); every column is overwritten here
        phi[:, :19] = x
        np.multiply(x[:, 6:15, None], x[:, None, 15:18], out=self._phi_outer)
        np.multiply(x[:, _R_COL2], x[:, 18:19], out=phi[:, 46:])
        if self._M_shared is not None:
            out = phi @ self._M_shared
        else:
            out = np.matmul(phi[:, None, :], self._M)[:, 0, :]
        out += c
        return out

    def _commands(self, omega_sp_frd: ArrayLike, thrust_norm: ArrayLike):
        w = np.asarray(omega_sp_frd, dtype=float)
        u = np.asarray(thrust_norm, dtype=float)
        if w.shape not in ((3,), (self.n, 3)):
            raise ValueError(f"omega_sp_frd must have shape ({self.n}, 3) or (3,), got {w.shape}")
        if u.shape not in ((), (self.n,)):
            raise ValueError(f"thrust_norm must have shape ({self.n},) or (), got {u.shape}")
        if not np.isfinite(w).all():
            raise ValueError("omega_sp_frd contains NaN or inf")
        if not np.isfinite(u).all():
            raise ValueError("thrust_norm contains NaN or inf")
        w = np.minimum(np.maximum(w, -self._max_rate), self._max_rate)
        u = np.minimum(np.maximum(u, 0.0), 1.0)
        if self._linear_thrust:
            return w, self._max_thrust * u
        a = self._thr_fac
        return w, self._max_thrust * ((1.0 - a) * u + a * u * u)

    def step(self, dt_s: float, omega_sp_frd: ArrayLike, thrust_norm: ArrayLike) -> None:
        """Advance all vehicles by ``dt_s`` seconds holding the commands constant."""
        if not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be a positive finite number, got {dt_s!r}")
        omega_cmd, thrust_cmd = self._commands(omega_sp_frd, thrust_norm)
        n_sub = max(1, math.ceil(dt_s / self.dt_max_s - 1e-9))
        h = dt_s / n_sub
        for _ in range(n_sub):
            self._substep(h, omega_cmd, thrust_cmd)

    def _substep(self, h: float, omega_cmd, thrust_cmd) -> None:
        x0 = self._x
        if self.ideal_inner_loop:
            omega_sp, thrust_sp = omega_cmd, thrust_cmd
            x0[:, 15:18] = omega_sp
            x0[:, 18] = thrust_sp
        elif self._cmd_hist.shape[0] == 1:   # no input delay anywhere
            omega_sp, thrust_sp = omega_cmd, thrust_cmd
        else:
            hist = self._cmd_hist
            self._hist_head = (self._hist_head + 1) % hist.shape[0]
            hist[self._hist_head, :, :3] = omega_cmd
            hist[self._hist_head, :, 3] = thrust_cmd
            delayed = hist[(self._hist_head - self._delay_steps) % hist.shape[0], self._rows,
                           self._channels]
            omega_sp, thrust_sp = delayed[:, :3], delayed[:, 3]
        if self._has_gusts:
            decay = np.exp(-h / self._gust_tau)[:, None]
            kick = (self._gust_std * np.sqrt(1.0 - decay[:, 0] ** 2))[:, None]
            self.gust_ned = decay * self.gust_ned + kick * self._rng.standard_normal((self.n, 3))
        c_base = self._c_base
        if self._has_gusts or c_base is None:
            c_base = np.zeros((self.n, 19))
            c_base[:, 3:6] = self._drag_per_kg[:, None] * (self._wind + self.gust_ned)
            c_base[:, 5] += G_MPS2
            self._c_base = c_base
        c = c_base.copy()
        if not self.ideal_inner_loop:
            c[:, 15:18] = omega_sp / self._tau_w
            c[:, 18] = thrust_sp / self._tau_t
        k1 = self._deriv(x0, c)
        k2 = self._deriv(x0 + (0.5 * h) * k1, c)
        k3 = self._deriv(x0 + (0.5 * h) * k2, c)
        k4 = self._deriv(x0 + h * k3, c)
        k2 += k3   # x = x0 + h/6 (k1 + 2 (k2 + k3) + k4), in place
        k2 *= 2.0
        k2 += k1
        k2 += k4
        k2 *= h / 6.0
        x = k2
        x += x0
        # Every 25 steps one Newton step of the polar decomposition, R ← R (3I − RᵀR) / 2,
        # removes the O(h⁵) drift of RK4 from orthonormality (it stays below 1e-10).
        R = x[:, 6:15].reshape(self.n, 3, 3)
        self._steps += 1
        if self._steps % 25 == 0:
            R[:] = R @ (1.5 * np.eye(3) - 0.5 * (np.swapaxes(R, 1, 2) @ R))
        ground = x[:, 2] >= 0.0
        if ground.any():
            x[ground, 2] = 0.0
            x[ground, 3:6] = 0.0
            x[ground, 15:18] = 0.0
            R[ground] = _level_with_yaw(R[ground])
        self._x = x
        self.on_ground = ground
        self.t_s += h

    # ----------------------------------------------------------------- read-out
    def specific_force_frd(self) -> NDArray[np.float64]:
        """Accelerometer reading of every vehicle, (n, 3) m/s² in FRD (normal force on ground)."""
        return self._specific_force(self._x)

    def _specific_force(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Specific force in FRD for packed states ``x``: Rᵀ(−T R e3 − k_d (v − w)) / m =
        −(T/m) e3 − (k_d/m) Rᵀ(v − w); on the ground the normal force, −g e3."""
        n = self.n
        v_air = x[:, 3:6] - self._wind
        if self._has_gusts:
            v_air -= self.gust_ned
        f = np.matmul(v_air[:, None, :], x[:, 6:15].reshape(n, 3, 3))[:, 0, :]
        f *= -self._drag_per_kg[:, None]
        f[:, 2] -= x[:, 18] / self._mass
        ground = self.on_ground
        if ground.any():
            f[ground] = (0.0, 0.0, -G_MPS2)
        return f

    def state(self, i: int) -> VehicleState:
        """Truth state of vehicle ``i`` (copies; safe to keep)."""
        i = self._index(i)
        return VehicleState(
            t_s=self.t_s,
            p_ned=self.p_ned[i].copy(),
            v_ned=self.v_ned[i].copy(),
            R_ned_frd=self.R_ned_frd[i].copy(),
            omega_frd=self.omega_frd[i].copy(),
            thrust_n=float(self.thrust_n[i]),
            specific_force_frd=self.specific_force_frd()[i],
            on_ground=bool(self.on_ground[i]),
        )

    def observe_all(self) -> FleetObservation:
        """Every vehicle's state with the Gaussian sensor noise of its parameters."""
        rng, n, sp = self._noise_rng, self.n, self._noise
        x = self._x.copy()
        p, v, R, w = x[:, 0:3], x[:, 3:6], x[:, 6:15].reshape(n, 3, 3), x[:, 15:18]
        force = self._specific_force(x)
        if self._has_noise:
            p += sp[:, 0:1] * rng.standard_normal((n, 3))
            v += sp[:, 1:2] * rng.standard_normal((n, 3))
            R = R @ Rotation.from_rotvec(sp[:, 2:3] * rng.standard_normal((n, 3))).as_matrix()
            w += sp[:, 3:4] * rng.standard_normal((n, 3))
        return FleetObservation(t_s=self.t_s, p_ned=p, v_ned=v, R_ned_frd=R, omega_frd=w,
                                thrust_n=x[:, 18], specific_force_frd=force,
                                on_ground=self.on_ground.copy())

    def observe(self, i: int) -> VehicleState:
        """State of vehicle ``i`` with sensor noise (a row of ``observe_all``)."""
        i = self._index(i)
        o = self.observe_all()
        return VehicleState(o.t_s, o.p_ned[i], o.v_ned[i], o.R_ned_frd[i], o.omega_frd[i],
                            float(o.thrust_n[i]), o.specific_force_frd[i], bool(o.on_ground[i]))


FIT_DELAYS_S = np.arange(0.0, 0.3, 0.004)
"""Delays `fit_delayed_lag` tries by default, s (one physics step of 250 Hz apart)."""
FIT_TAUS_S = np.arange(0.005, 0.6, 0.005)
"""Time constants `fit_delayed_lag` tries by default, s."""


def fit_delayed_lag(dt_s: float, u: ArrayLike, y: ArrayLike,
                    delays_s: ArrayLike = FIT_DELAYS_S, taus_s: ArrayLike = FIT_TAUS_S
                    ) -> tuple[float, float, float, float]:
    """(d, τ, gain, rms residual) of y ≈ gain · lag_τ(u(t − d)) + b for a command ``u`` held
    over each sample and its response ``y``, both (k,) on one grid of step ``dt_s``: the
    (d, τ) on the grids with the least rms residual, gain and b by least squares. lag_τ is
    the exact first-order response to a zero-order-held input."""
    from scipy.signal import lfilter

    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    if u.ndim != 1 or u.shape != y.shape or u.size < 4:
        raise ValueError("u and y must be 1-D series of one length >= 4")
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    best = (math.inf, math.nan, math.nan, math.nan)
    for d in np.asarray(delays_s, dtype=float):
        shift = min(round(d / dt_s), u.size - 1)
        u_d = np.concatenate([np.full(shift, u[0]), u[:u.size - shift]])
        for tau in np.asarray(taus_s, dtype=float):
            a = math.exp(-dt_s / tau)
            x = lfilter([1.0 - a], [1.0, -a], u_d, zi=[a * u_d[0]])[0]
            A = np.column_stack([x, np.ones_like(x)])
            coef = np.linalg.lstsq(A, y, rcond=None)[0]
            cost = float(np.sqrt(np.mean((y - A @ coef) ** 2)))
            if cost < best[0]:
                best = (cost, float(d), float(tau), float(coef[0]))
    return best[1], best[2], best[3], best[0]
