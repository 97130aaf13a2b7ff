"""Step responses of PX4's inner loop as an offboard client meets it, on PX4 SITL and the mock.

A client that commands body rates and collective thrust (SET_ATTITUDE_TARGET, type_mask 128,
what coopmav sends) flies on PX4's rate controller (``src/modules/mc_rate_control``: PID on
the filtered gyro, MC_ROLLRATE_* / MC_PITCHRATE_* / MC_YAWRATE_*) and on SIH's motors (first-
order, SIH_T_TAU, ``src/modules/simulation/simulator_sih/sih.cpp``). This script measures that
loop end to end: it hovers one vehicle a few metres up with a slow attitude/altitude hold of
its own, adds rate doublets on roll, pitch and yaw (± `--amp` rad/s, 0.3 s each way) on top,
and records the rate setpoints it sent (stamped when sent) and ATTITUDE's body rates (PX4's
``vehicle_angular_velocity``; stamped on PX4's boot clock, mapped to the sender's clock
through their receive times). Per axis it fits a pure delay d and a first-order lag τ,

    ω(t) = lag_τ(ω_sp(t − d)),

to the recorded response (least squares on a grid), and prints d, τ and the fit's residual.
The same flight is flown on PX4 SITL (`tests/px4_sitl.py`, its own network namespace) and on
the mock (``python -m sitl_mock`` on ports of its own), so their responses compare directly;
``sitl_mock.dynamics.QuadrotorParams`` takes its inner-loop defaults from the PX4 figures.

    .venv/bin/python bench/step_px4_rates.py [--target px4 mock] [--out DIR] [--amp 1.0]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the PX4 SITL fleet of the test suite

from px4_sitl import Px4Fleet, locate_launcher, unavailable_reason  # noqa: E402

from sitl_mock.dynamics import fit_delayed_lag  # noqa: E402

SEND_HZ = 50.0
"""Setpoint rate, Hz (coopmav's control loop)."""
DOUBLET_S = 0.3
"""Each half of a doublet, s."""
AXES = ("roll", "pitch", "yaw", "thrust")
PARAMS = ("MC_ROLLRATE_P", "MC_ROLLRATE_I", "MC_ROLLRATE_D", "MC_ROLLRATE_K",
          "MC_PITCHRATE_P", "MC_PITCHRATE_K", "MC_YAWRATE_P", "MC_YAWRATE_I", "MC_YAWRATE_K",
          "MC_ROLL_P", "MC_YAW_P", "IMU_GYRO_CUTOFF", "IMU_DGYRO_CUTOFF", "IMU_GYRO_RATEMAX",
          "SIH_T_TAU", "SIH_T_MAX", "SIH_Q_MAX", "SIH_L_ROLL", "SIH_IXX", "SIH_IZZ",
          "SIH_KDW", "SIH_MASS")
"""PX4 parameters recorded with the flight (they set the rate loop's response)."""
THRUST_AMP = 0.08
"""Thrust doublet amplitude (normalised thrust; hover is 0.5)."""
MOCK_PORTS = (24580, 24540)
"""The mock's API bind and send ports (away from PX4's 14580/14540 of other users)."""


def fly(url: str, out: Path, amp: float, repeats: int) -> None:
    """The flight (runs where the vehicle's link is): writes out/record.json."""
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(url.replace("://", ":"), source_system=245,
                                   source_component=190)
    m.wait_heartbeat(timeout=30)
    sysid = m.target_system
    t_ready = time.monotonic() + 60.0
    while time.monotonic() < t_ready:   # booting (UNINIT) until the pre-flight checks pass
        hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=2.0)
        if hb is not None and hb.get_srcComponent() == 1 and hb.system_status == 3:
            break
    for msg_id, hz in ((30, 250.0), (32, 50.0), (105, 250.0)):   # ATTITUDE, LPOS, IMU
        m.mav.command_long_send(sysid, 1, 511, 0, msg_id, 1e6 / hz, 0, 0, 0, 0, 0)
    att: list[tuple] = []
    imu: list[tuple] = []
    sent: list[tuple] = []
    state = {"rpy": np.zeros(3), "z": 0.0, "vz": 0.0, "have": False}

    def pump() -> None:
        while True:
            msg = m.recv_match(blocking=False)
            if msg is None:
                return
            kind = msg.get_type()
            if kind == "ATTITUDE":
                now = time.monotonic()
                att.append((now, msg.time_boot_ms * 1e-3, msg.rollspeed, msg.pitchspeed,
                            msg.yawspeed, msg.roll, msg.pitch, msg.yaw))
                state["rpy"] = np.array([msg.roll, msg.pitch, msg.yaw])
            elif kind == "HIGHRES_IMU":
                imu.append((time.monotonic(), msg.time_usec * 1e-6, msg.zacc))
            elif kind == "LOCAL_POSITION_NED":
                state["z"], state["vz"], state["have"] = msg.z, msg.vz, True

    def send(rates: np.ndarray, thrust: float) -> None:
        m.mav.set_attitude_target_send(0, sysid, 1, 128, [1.0, 0.0, 0.0, 0.0],
                                       float(rates[0]), float(rates[1]), float(rates[2]),
                                       float(thrust))
        sent.append((time.monotonic(), *map(float, rates), float(thrust)))

    period = 1.0 / SEND_HZ
    t_next = time.monotonic()

    def tick() -> None:
        nonlocal t_next
        t_next += period
        while True:
            pump()
            left = t_next - time.monotonic()
            if left <= 0:
                return
            time.sleep(min(left, 0.002))

    params = {}
    for name in PARAMS:                      # the parameters behind the response
        m.mav.param_request_read_send(sysid, 1, name.encode(), -1)
        msg = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
        if msg is not None and msg.param_id == name:
            params[name] = msg.param_value
    for _ in range(int(SEND_HZ)):            # 1 s pre-stream on the ground
        send(np.zeros(3), 0.0)
        tick()
    m.mav.command_long_send(sysid, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0)      # OFFBOARD
    m.mav.command_long_send(sysid, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)      # arm
    yaw0 = float(state["rpy"][2])
    z_ref = None

    def hold(ff: np.ndarray) -> tuple[np.ndarray, float]:
        """Slow attitude hold (2 1/s on roll/pitch/yaw angle) and altitude hold."""
        err = state["rpy"] - np.array([0.0, 0.0, yaw0])
        err[2] = (err[2] + math.pi) % (2 * math.pi) - math.pi
        thrust = 0.5 + 0.08 * (state["z"] - z_ref) + 0.12 * state["vz"]
        return ff - 2.0 * err, float(np.clip(thrust, 0.3, 0.8))

    t0 = time.monotonic()
    while time.monotonic() - t0 < 8.0:        # climb to about 3 m, then hold
        if z_ref is None and state["have"] and state["z"] < -2.5:
            z_ref = -3.0
        if z_ref is None:
            send(-2.0 * (state["rpy"] - np.array([0.0, 0.0, yaw0])), 0.62)
        else:
            send(*hold(np.zeros(3)))
        tick()
    if z_ref is None:
        raise RuntimeError("the vehicle did not climb")
    for _ in range(repeats):
        for k in range(3):
            for sign, length in ((1.0, DOUBLET_S), (-1.0, DOUBLET_S), (0.0, 1.6)):
                for _ in range(round(length * SEND_HZ)):
                    ff = np.zeros(3)
                    ff[k] = sign * amp
                    send(*hold(ff))
                    tick()
        for sign, length in ((1.0, DOUBLET_S), (-1.0, DOUBLET_S), (0.0, 1.6)):
            for _ in range(round(length * SEND_HZ)):
                rates, thrust = hold(np.zeros(3))
                send(rates, thrust + sign * THRUST_AMP)
                tick()
    m.mav.command_long_send(sysid, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0)  # force disarm
    (out / "record.json").write_text(json.dumps({"att": att, "sent": sent, "imu": imu,
                                                    "params": params}))


def _board_to_sender(t_recv: np.ndarray, t_board: np.ndarray) -> np.ndarray:
    """The vehicle's clock → the sender's, through the receive times: a running minimum of
    receive − board time over ±200 samples is the least-delayed sample's offset."""
    offset = t_recv - t_board
    lo = np.array([offset[max(0, i - 200):i + 200].min() for i in range(offset.size)])
    return t_board + lo


def _param(value: float) -> float:
    """A PARAM_VALUE's float as its value: INT32 parameters come bit-cast (tiny floats)."""
    if value != 0.0 and abs(value) < 1e-30:
        return float(struct.unpack("<i", struct.pack("<f", value))[0])
    return value


def fit(record: dict) -> dict[str, tuple[float, float, float, float]]:
    """Per axis (d, τ, gain, rms residual / rms response) of y = gain · lag_τ(u(t − d)) + b:
    u the sent rate setpoint and y ATTITUDE's body rate (roll, pitch, yaw), or u the sent
    thrust and y HIGHRES_IMU's z specific force (thrust); gain and b by least squares."""
    sent = np.array(record["sent"])
    h = 0.002
    grid = np.arange(sent[0, 0] + 10.0, sent[-1, 0] - 0.5, h)
    idx = np.searchsorted(sent[:, 0], grid, side="right") - 1
    out = {}
    for k, axis in enumerate(AXES):
        rec = np.array(record["imu" if axis == "thrust" else "att"])
        keep = np.concatenate([[True], np.diff(rec[:, 1]) > 0])
        rec = rec[keep]
        t_y = _board_to_sender(rec[:, 0], rec[:, 1])
        y = np.interp(grid, t_y, rec[:, 2 if axis == "thrust" else 2 + k])
        d, tau, gain, rms = fit_delayed_lag(h, sent[idx, 1 + k], y)
        out[axis] = (d, tau, gain, rms / float(np.std(y)))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--target", nargs="+", choices=("px4", "mock"), default=["px4", "mock"])
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--amp", type=float, default=1.0, help="doublet amplitude, rad/s (1)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--fly", nargs=2, metavar=("URL", "OUT"), help=argparse.SUPPRESS)
    ap.add_argument("--fit", type=Path, help="only fit the record.json files under this dir")
    args = ap.parse_args()
    if args.fly:
        fly(args.fly[0], Path(args.fly[1]), args.amp, args.repeats)
        return 0
    out = args.out or Path(tempfile.mkdtemp(prefix="step_px4_rates-"))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    me = [sys.executable, __file__, "--amp", f"{args.amp:g}", "--repeats", str(args.repeats)]
    if not args.fit:
        for target in args.target:
            d = out / target
            d.mkdir(parents=True, exist_ok=True)
            if target == "px4":
                reason = unavailable_reason()
                if reason:
                    print(f"step_px4_rates: PX4 skipped: {reason}")
                    continue
                with Px4Fleet(locate_launcher(), [(0.0, 0.0)], d / "px4_logs") as fleet:
                    fleet.settle()
                    subprocess.run(fleet.exec([*me, "--fly", fleet.urls[0], str(d)]),
                                   env=fleet.client_env(), check=True, timeout=120)
            else:
                bind, send = MOCK_PORTS
                mock = subprocess.Popen([sys.executable, "-m", "sitl_mock", "--no-gcs",
                                         "--api-bind-base", str(bind), "--api-send-base",
                                         str(send)], env=env, cwd=ROOT,
                                        stdout=subprocess.DEVNULL)
                try:
                    subprocess.run([*me, "--fly", f"udpin:127.0.0.1:{send}", str(d)], env=env,
                                   check=True, timeout=120)
                finally:
                    mock.send_signal(2)
                    mock.wait(timeout=30)
    load = os.getloadavg()
    print(f"rate-loop step response, ω = lag_τ(ω_sp(t − d)) (load {load[0]:.1f} {load[1]:.1f}"
          f" {load[2]:.1f}, amp {args.amp:g} rad/s; runs in {args.fit or out})")
    print("| target | axis | delay d (ms) | τ (ms) | gain | rms residual / rms response |")
    print("| --- | --- | --- | --- | --- | --- |")
    for path in sorted((args.fit or out).glob("*/record.json")):
        record = json.loads(path.read_text())
        if record.get("params"):
            print(f"| {path.parent.name} | parameters | "
                  + ", ".join(f"{k} {_param(v):g}" for k, v in record["params"].items())
                  + " | | | |")
        for axis, (d, tau, gain, res) in fit(record).items():
            print(f"| {path.parent.name} | {axis} | {d * 1e3:.0f} | {tau * 1e3:.0f} | "
                  f"{gain:.3g} | {res:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
