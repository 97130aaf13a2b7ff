"""Record what PX4's EKF2 says against what SIH knows, while coopmav flies the crossing.

Flies `scenarios/px4_crossing_4.yaml` (all 4 vehicles, or `--vehicles 1`) on a PX4 SITL
fleet (`tests/px4_sitl.py`) with `coopmav fly`, and meanwhile listens on PX4's GCS link
(every instance sends it to 127.0.0.1:14550 inside the fleet's namespace), asking each
instance (MAV_CMD_SET_MESSAGE_INTERVAL) for LOCAL_POSITION_NED and ATTITUDE — the estimate
coopmav flies on — and HIL_STATE_QUATERNION, which PX4 fills from SIH's ground-truth topics
(``src/modules/mavlink/streams/HIL_STATE_QUATERNION.hpp``: ``vehicle_*_groundtruth``), at
`--rate-hz` each. Writes one ``capture_<sysid>.npz`` per vehicle (arrays t_s, p_ned, v_ned,
rpy of the estimate; t_true_s, p_true_ned, q_true_wxyz of the truth; t in PX4's
boot clock) into `--out`, plus the coopmav run (its cycle logs: the commanded body rates),
then prints the fitted estimate-error model (`fit_px4_estimate.py` reads the same files).

    .venv/bin/python bench/capture_px4_estimate.py [--vehicles 4] [--out out/px4_capture]
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
from scipy.ndimage import uniform_filter1d
from scipy.signal import savgol_filter
from scipy.spatial.transform import Rotation, Slerp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the PX4 SITL fleet of the test suite

from bench_px4 import MISSIONS, coopmav, mission_file  # noqa: E402
from px4_sitl import (  # noqa: E402
    GCS_PORT,
    PX4_HOME,
    Px4Fleet,
    locate_launcher,
    unavailable_reason,
)

from sitl_mock.estimate import fit_gauss_markov  # noqa: E402

MSG_IDS = {"LOCAL_POSITION_NED": 32, "ATTITUDE": 30, "HIL_STATE_QUATERNION": 115}


def listen(out: Path, n: int, rate_hz: float, duration_s: float) -> None:
    """The GCS-link listener (runs inside the fleet's namespace): record for duration_s."""
    from pymavlink.dialects.v20 import common as mavlink

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", GCS_PORT))
    sock.settimeout(0.2)
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    parsers: dict[tuple, mavlink.MAVLink] = {}
    asked: dict[tuple, float] = {}
    rec: dict[int, dict[str, list]] = {k + 1: {"est_p": [], "att": [], "true": []}
                                       for k in range(n)}
    done: list[int] = []
    signal.signal(signal.SIGINT, lambda *_: done.append(1))   # the flight is over
    t_end = time.monotonic() + duration_s
    while time.monotonic() < t_end and not done:
        try:
            data, addr = sock.recvfrom(65535)
        except TimeoutError:
            continue
        parser = parsers.setdefault(addr, mavlink.MAVLink(None))
        parser.robust_parsing = True
        now = time.monotonic()
        for m in parser.parse_buffer(data) or []:
            sysid = m.get_srcSystem()
            if sysid not in rec:
                continue
            if now - asked.get(addr, -math.inf) > 2.0:   # (re)ask: a lost command costs 2 s
                asked[addr] = now
                for msg_id in MSG_IDS.values():
                    cmd = mav.command_long_encode(sysid, 1, 511, 0, msg_id, 1e6 / rate_hz,
                                                  0, 0, 0, 0, 0)
                    sock.sendto(cmd.pack(mav), addr)
            kind = m.get_type()
            r = rec[sysid]
            if kind == "LOCAL_POSITION_NED":
                r["est_p"].append((m.time_boot_ms * 1e-3, now, m.x, m.y, m.z, m.vx, m.vy, m.vz))
            elif kind == "ATTITUDE":
                r["att"].append((m.time_boot_ms * 1e-3, m.roll, m.pitch, m.yaw,
                                 m.rollspeed, m.pitchspeed, m.yawspeed))
            elif kind == "HIL_STATE_QUATERNION":
                r["true"].append((now, m.lat * 1e-7, m.lon * 1e-7,
                                  m.alt * 1e-3, m.vx * 1e-2, m.vy * 1e-2, m.vz * 1e-2,
                                  *m.attitude_quaternion))
    for sysid, r in rec.items():
        est, att, true = (np.array(r[k]).reshape(-1, w) for k, w in
                          (("est_p", 8), ("att", 7), ("true", 11)))
        lat0, lon0 = PX4_HOME[0], PX4_HOME[1]
        # Truth in NED metres from PX4_HOME (flat earth, PX4's radius); the estimate is in
        # its EKF origin's frame: a constant offset, removed by the fit.
        north = np.radians(true[:, 1] - lat0) * 6371000.0
        east = np.radians(true[:, 2] - lon0) * 6371000.0 * math.cos(math.radians(lat0))
        # HIL_STATE_QUATERNION carries no usable time here (time_usec 0, and no velocity:
        # SIH's local ground truth is not published), so the truth is stamped on receipt
        # and put on PX4's boot clock through the LOCAL_POSITION_NED received around it
        # (both streams leave in the same pass of PX4's mavlink loop; the lockstep boot
        # clock runs slower than the wall clock under load, so no single offset does).
        t_true = np.interp(true[:, 0], est[:, 1], est[:, 0])
        np.savez(out / f"capture_{sysid}.npz", t_s=est[:, 0], p_ned=est[:, 2:5],
                 v_ned=est[:, 5:8], t_att_s=att[:, 0], rpy=att[:, 1:4], omega_frd=att[:, 4:7],
                 t_true_s=t_true,
                 p_true_ned=np.column_stack([north, east, -true[:, 3]]),
                 q_true_wxyz=true[:, 7:11])
        print(f"vehicle {sysid}: {len(est)} estimates, {len(att)} attitudes, "
              f"{len(true)} truths")


DT_S = 0.02
"""Grid of the fit, s (the 50 Hz of the capture)."""
INCREMENT_STEPS = (5, 20, 50, 100)
"""Lags (grid steps) of the printed increments rms(e(t + h) − e(t)) / √2: for a first-order
process σ √(1 − exp(−h / τ)), which shows how smooth an error is at each time scale."""
LAG_GRID_S = np.arange(-0.1, 0.205, 0.005)
"""Shifts of the truth tried when matching v̂ (the estimate's lag), s."""


def _interp3(t: np.ndarray, tk: np.ndarray, x: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(t, tk, x[:, j]) for j in range(3)])


def _errors(c, lag_grid_s: np.ndarray = LAG_GRID_S):
    """(lag, e_p (k, 3), e_v (k, 3), δ (k, 3)) of one capture on a DT_S grid while airborne
    (or the whole record if it never left the ground): the truth's velocity from a cubic
    Savitzky–Golay fit over 0.22 s of its 1.1 cm-quantised positions, the truth shifted by
    the lag that best matches v̂, δ = rotvec(R_trueᵀ R̂)."""
    keep = np.concatenate([[True], np.diff(c["t_true_s"]) > 0])
    t_true, p_true = c["t_true_s"][keep], c["p_true_ned"][keep]
    air = p_true[:, 2] < p_true[0, 2] - 1.0
    span = t_true[air] if air.any() else t_true
    t = np.arange(span[0] + 1.0, span[-1] - 1.0, DT_S)
    grid = np.arange(t_true[0], t_true[-1], DT_S)
    p_grid = _interp3(grid, t_true, p_true)
    v_grid = savgol_filter(p_grid, 11, 3, deriv=1, delta=DT_S, axis=0)
    v_hat = _interp3(t, c["t_s"], c["v_ned"])
    cost = [np.mean((v_hat - _interp3(t - d, grid, v_grid)) ** 2) for d in lag_grid_s]
    lag = float(lag_grid_s[int(np.argmin(cost))])
    e_p = _interp3(t, c["t_s"], c["p_ned"]) - _interp3(t - lag, grid, p_grid)
    e_v = v_hat - _interp3(t - lag, grid, v_grid)
    q = c["q_true_wxyz"][keep]
    truth = Slerp(t_true, Rotation.from_quat(q[:, [1, 2, 3, 0]]))(t - lag)
    rpy = _interp3(t, c["t_att_s"], np.unwrap(c["rpy"], axis=0))
    delta = (truth.inv() * Rotation.from_euler("ZYX", rpy[:, ::-1])).as_rotvec()
    return lag, e_p, e_v, delta


def fit(out: Path) -> dict:
    """The estimate-error model fitted to every ``capture_*.npz`` in `out`: per vehicle the
    estimate's lag behind the truth, then σ and τ (`fit_gauss_markov`, the ACF searched up
    to 30 % of the record) of the lag-corrected errors, pooled over the axes (x and y
    together) and the vehicles as rms σ and mean τ. The attitude error is averaged over
    1 s first: the truth is stamped on receipt, and against the ≈ 2 Hz attitude motion of a
    flight that stamp alone makes a degree of fast, spurious error."""
    per: dict[str, list[tuple[float, float]]] = {}
    steps: dict[str, list[np.ndarray]] = {}
    lags = []
    for path in sorted(out.glob("capture_*.npz")):
        lag, e_p, e_v, delta = _errors(np.load(path))
        lags.append(lag)
        delta = uniform_filter1d(delta, round(1.0 / DT_S), axis=0)
        for name, series in (("p_xy", e_p[:, :2]), ("p_z", e_p[:, 2:]), ("v_xy", e_v[:, :2]),
                             ("v_z", e_v[:, 2:]), ("tilt", delta[:, :2]),
                             ("yaw", delta[:, 2:])):
            steps.setdefault(name, []).append(np.array([
                np.mean((series[k:] - series[:-k]) ** 2) / 2.0 for k in INCREMENT_STEPS]))
            for j in range(series.shape[1]):
                try:
                    per.setdefault(name, []).append(fit_gauss_markov(DT_S, series[:, j], 0.3))
                except ValueError:   # correlated beyond 30 % of the record: τ unknown
                    per[name].append((float(series[:, j].std()), math.nan))
        print(f"{path.name}: lag {lag * 1e3:.0f} ms, {len(e_p) * DT_S:.0f} s, "
              f"max |e_p| {np.abs(e_p - e_p.mean(0)).max():.3f} m, "
              f"max |e_v| {np.abs(e_v).max():.3f} m/s, mean e_v {np.round(e_v.mean(0), 3)}")
    model: dict[str, object] = {"lag_s": float(np.mean(lags))}
    for name, fits in per.items():
        sig = np.array([f[0] for f in fits])
        tau = np.array([f[1] for f in fits])
        model[name] = (float(np.sqrt(np.mean(sig ** 2))),
                       float(np.nanmean(tau)) if np.isfinite(tau).any() else math.nan)
        known = tau[np.isfinite(tau)]
        span = f"{known.min():.2f}–{known.max():.2f}" if known.size else "—"
        print(f"{name:5s}: σ {sig.min():.4f}–{sig.max():.4f} (rms {np.sqrt(np.mean(sig ** 2)):.4f})"
              f", τ {span} s ({tau.size - known.size} of {tau.size} beyond 30 % of the record)"
              f"; increments at h = {[k * DT_S for k in INCREMENT_STEPS]} s: "
              f"{np.round(np.sqrt(np.mean(steps[name], axis=0)), 4).tolist()}")
    return model


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, default=4, choices=MISSIONS)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--rate-hz", type=float, default=50.0)
    ap.add_argument("--ground", type=float, default=0.0, metavar="S",
                    help="no flight: record S seconds on the ground, disarmed (long records "
                         "for the correlation times; the truth is still)")
    ap.add_argument("--fit", type=Path, help="only fit the captures already in this dir")
    ap.add_argument("--listen", nargs=3, metavar=("OUT", "N", "SECONDS"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.listen:
        listen(Path(args.listen[0]), int(args.listen[1]), args.rate_hz, float(args.listen[2]))
        return 0
    if args.fit:
        fit(args.fit)
        return 0
    reason = unavailable_reason()
    if reason:
        print(f"capture_px4_estimate: skipped: {reason}")
        return 0
    out = args.out or Path(tempfile.mkdtemp(prefix="px4_capture-"))
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    mission = mission_file(MISSIONS[args.vehicles], out)
    plan = out / "plan.json"
    coopmav(["plan", str(mission), "-o", str(plan), "-q"], env)
    starts = [v["start"][:2] for v in yaml.safe_load(mission.read_text())["vehicles"]]
    with Px4Fleet(locate_launcher(), starts, out / "px4_logs") as fleet:
        fleet.settle()
        listener = subprocess.Popen(fleet.exec([sys.executable, __file__, "--rate-hz",
                                                f"{args.rate_hz:g}", "--listen", str(out),
                                                str(args.vehicles), "100000"]),
                                    env=env, start_new_session=True)
        try:
            time.sleep(3.0 + args.ground)   # streams asked for before the flight starts
            if not args.ground:
                coopmav(["fly", str(mission), "--plan", str(plan), "--no-live",
                         *[a for u in fleet.urls for a in ("--connect", u)],
                         "--out", str(out / "run")], fleet.client_env(),
                        prefix=fleet.exec([]))
        finally:
            listener.send_signal(2)
            listener.wait(timeout=30)
    print(f"capture in {out}")
    fit(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
