"""The mock answers a ground-control station as PX4 does: STATUSTEXT in MAVLink 2 chunks,
NAV_TAKEOFF to param7 (AMSL), MAVLink FTP refused as PX4 refuses what it lacks, SYS_STATUS
in PX4's own words — checked with pymavlink and with a real MAVProxy on the GCS link."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from test_sitl_autopilot import make_fleet, run, texts  # noqa: E402
from test_sitl_pymavlink import (  # noqa: E402
    ACCEPTED,
    CMD_ARM,
    CMD_SET_MODE,
    TEMP_REJECTED,
    Client,
)

from sitl_mock.autopilot import (  # noqa: E402
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_NAV_TAKEOFF,
    MAV_RESULT_ACCEPTED,
    PARAM_SPECS,
)
from sitl_mock.endpoint import PortPlan, free_udp_ports  # noqa: E402
from sitl_mock.fleet import Fleet, FleetConfig  # noqa: E402

HOME_ALT_M = 488.0  # the fleet's default origin (PX4's default home)
ARM = (1.0,) + (0.0,) * 6
#: A refusal PX4's Commander words at 68 characters (more than one STATUSTEXT).
LONG_TEXT = "Switching to Offboard is currently not available: no offboard signal"


# ---------------------------------------------------------------------- NAV_TAKEOFF
@pytest.mark.parametrize("param7, height, said", [
    (HOME_ALT_M + 5.0, 5.0, None),                            # AMSL, as PX4 reads it
    (math.nan, 2.5, "Using default takeoff altitude: 2.5 m"),  # MIS_TAKEOFF_ALT
    (10.0, 0.0, "Already higher than takeoff altitude"),      # a relative 10 m: below home
])
def test_nav_takeoff_climbs_to_param7_amsl(param7, height, said):
    fleet = make_fleet()
    cmd = fleet.commanders[0]
    assert cmd.command(MAV_CMD_COMPONENT_ARM_DISARM, ARM, 0.0) == MAV_RESULT_ACCEPTED
    assert cmd.command(MAV_CMD_NAV_TAKEOFF, (0.0,) * 6 + (param7,), 0.0) == MAV_RESULT_ACCEPTED
    run(fleet, 6.0)
    assert -fleet.sim.p_ned[0, 2] == pytest.approx(height, abs=0.25)
    said_texts = texts(cmd)
    if said is not None:
        assert said in said_texts
    if height > 0:
        assert cmd.mode_name() == "AUTO.LOITER" and "Takeoff complete" in said_texts


def test_takeoff_altitude_given_before_arming_is_kept():
    fleet = make_fleet()
    cmd = fleet.commanders[0]
    cmd.command(MAV_CMD_NAV_TAKEOFF, (0.0,) * 6 + (HOME_ALT_M + 4.0,), 0.0)
    cmd.command(MAV_CMD_COMPONENT_ARM_DISARM, ARM, 0.1)
    run(fleet, 6.0)
    assert -fleet.sim.p_ned[0, 2] == pytest.approx(4.0, abs=0.25)


@pytest.fixture
def client():
    """A pymavlink client on the API link of a one-vehicle mock fleet."""
    ports = PortPlan.random_free(1)
    fleet = Fleet(FleetConfig(n_vehicles=1, ports=ports, speed_factor=4.0)).start()
    c = Client(ports.api_send(0), 1, speed=4.0)
    c.wait_ready()  # past the boot (UNINIT): sensors, GPS fix and pre-arm checks are up
    yield c
    c.close()
    fleet.stop()
    assert fleet.error is None


# ---------------------------------------------------------------------- STATUSTEXT
def _statustexts(client, n: int) -> list:
    return [client.recv("STATUSTEXT", timeout=10) for _ in range(n)]


def test_long_statustext_goes_out_in_chunks_as_px4_sends_it(client):
    """PX4's streams/STATUSTEXT.hpp: 50-byte chunks sharing the message's id, chunk_seq
    0, 1, ..., one id per message on a link, counting up (from 0 at boot: a text the
    vehicle said before this client listened may have taken the first); a text of 50 bytes
    or less is one message."""
    client.recv("HEARTBEAT")
    assert client.command(CMD_ARM, 1) == ACCEPTED
    (armed,) = _statustexts(client, 1)
    assert (armed.text, armed.chunk_seq) == ("Armed by external command", 0)
    assert client.command(CMD_SET_MODE, 1, 6, 0) == TEMP_REJECTED  # no setpoint stream
    first, second = _statustexts(client, 2)
    k = armed.id + 1
    assert (first.id, first.chunk_seq, second.id, second.chunk_seq) == (k, 0, k, 1)
    assert len(first.text) == 50 and first.text + second.text == LONG_TEXT
    assert first.severity == second.severity == mavutil.mavlink.MAV_SEVERITY_CRITICAL


# ---------------------------------------------------------------------- FTP
def _ftp(client, opcode: int, path: bytes = b"", seq: int = 7, session: int = 3):
    payload = bytearray(251)
    payload[0:2] = seq.to_bytes(2, "little")
    payload[2], payload[3], payload[4] = session, opcode, len(path)
    payload[12:12 + len(path)] = path
    client.conn.mav.file_transfer_protocol_send(0, client.sysid, 1, list(payload))
    return bytes(client.recv("FILE_TRANSFER_PROTOCOL").payload)


def test_ftp_is_refused_as_px4_refuses_a_file_it_lacks(client):
    """MAVProxy first asks for @PARAM/param.pck by FTP; PX4 SITL answered NAK
    FileNotFound (10) to OpenFileRO and InvalidSession (4) to TerminateSession, echoing the
    request with seq + 1 — so MAVProxy falls back to PARAM_REQUEST_LIST at once."""
    client.recv("HEARTBEAT")
    nak = _ftp(client, 4, b"@PARAM/param.pck?withdefaults=1")
    assert nak[:6] == bytes([8, 0, 3, 129, 1, 4]) and nak[12] == 10
    nak = _ftp(client, 1, seq=8)
    assert nak[:6] == bytes([9, 0, 3, 129, 1, 1]) and nak[12] == 4


# ---------------------------------------------------------------------- SYS_STATUS
#: SYS_STATUS sensor words PX4 SITL (SIH) sends once its checks pass (px4-sitl here,
#: both links); its `streams/SYS_STATUS.hpp` fills them from the health report and sets no
#: MAV_SYS_STATUS_GEOFENCE bit at all.
PX4_SENSOR_WORDS = (0x0300402F, 0x0301402F, 0x1320C83F)


def test_sys_status_speaks_px4s_sensor_words(client):
    m = client.recv("SYS_STATUS")
    words = (m.onboard_control_sensors_present, m.onboard_control_sensors_enabled,
             m.onboard_control_sensors_health)
    assert words == PX4_SENSOR_WORDS
    assert not any(w & mavutil.mavlink.MAV_SYS_STATUS_GEOFENCE for w in words)
    assert m.onboard_control_sensors_health & mavutil.mavlink.MAV_SYS_STATUS_PREARM_CHECK


# ---------------------------------------------------------------------- MAVProxy
class MavProxy:
    """A real MAVProxy on a UDP port, driven on stdin, its console collected."""

    def __init__(self, port: int, workdir) -> None:
        exe = shutil.which("mavproxy.py") or str(Path(sys.executable).parent / "mavproxy.py")
        self.proc = subprocess.Popen(
            [exe, f"--master=udpin:127.0.0.1:{port}", f"--state-basedir={workdir}",
             "--nowait"], cwd=workdir, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, text: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not any(text in line for line in self.lines):
            assert time.monotonic() < deadline and self.proc.poll() is None, (
                f"MAVProxy never said {text!r}:\n" + "\n".join(self.lines))
            time.sleep(0.1)

    def send(self, command: str) -> None:
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._thread.join(5)
        self.proc.stdin.close()
        self.proc.stdout.close()


def _mavproxy_installed() -> bool:
    try:
        import MAVProxy  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.mark.slow
@pytest.mark.skipif(not _mavproxy_installed(), reason="MAVProxy is not installed")
def test_mavproxy_reads_the_mock_as_it_reads_px4(tmp_path):
    """MAVProxy on the mock's GCS link: parameters by the PARAM protocol after its FTP
    attempt is refused (no FTP time-out), `takeoff 493` climbs to 493 m AMSL (5 m above
    home, PX4's reading of param7), a 68-character refusal is printed whole."""
    (gcs,) = free_udp_ports(1)
    base = PortPlan.random_free(1, gcs_link=True)
    ports = PortPlan(api_bind_base=base.api_bind_base, api_send_base=base.api_send_base,
                     gcs_bind_base=base.gcs_bind_base, gcs_send_port=gcs,
                     api_send_max_offset=None)
    fleet = Fleet(FleetConfig(n_vehicles=1, ports=ports)).start()
    mp = MavProxy(gcs, tmp_path)
    api = mavutil.mavlink_connection(f"udpin:127.0.0.1:{ports.api_send(0)}",
                                     source_system=245, source_component=191)
    try:
        mp.wait_for("online system 1", 60.0)
        mp.wait_for(f"Received {len(PARAM_SPECS)} parameters", 30.0)
        assert not any("FTP: request timed out" in line for line in mp.lines)
        mp.send("arm throttle")
        mp.wait_for("ARMED", 15.0)
        mp.send(f"takeoff {HOME_ALT_M + 5.0:g}")
        mp.wait_for("AP: Takeoff complete", 30.0)
        assert -fleet.sim.p_ned[0, 2] == pytest.approx(5.0, abs=0.3)
        api.wait_heartbeat(timeout=10)
        api.mav.command_long_send(1, 1, CMD_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)  # no stream
        mp.wait_for(f"AP: {LONG_TEXT}", 15.0)
    finally:
        api.close()
        mp.close()
        fleet.stop()
