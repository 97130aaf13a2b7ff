"""``coopmav sim`` registration and ``python -m sitl_mock`` as a real process (SIGINT stop)."""

import argparse
import math
import re
import signal
import socket
import subprocess
import sys
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl_mock.cli import config_from_args, register, run
from sitl_mock.endpoint import PACKED_DATAGRAM_BYTES, PortPlan


def _parser():
    parser = argparse.ArgumentParser(prog="coopmav")
    register(parser.add_subparsers(dest="command"))
    return parser


def test_register_adds_sim_subcommand():
    args = _parser().parse_args(
        ["sim", "--vehicles", "8", "--layout", "square:40", "--speed-factor", "1.0", "--seed",
         "3", "--param", "COM_OF_LOSS_T=0.5"])
    assert args.func is run
    cfg = config_from_args(args)
    assert (cfg.n_vehicles, cfg.layout, cfg.speed_factor, cfg.seed) == (8, "square:40", 1.0, 3)
    assert cfg.params == (("COM_OF_LOSS_T", 0.5),)
    assert cfg.ports.client_url(3) == "udpin://127.0.0.1:14543"      # PX4 SITL ports
    assert config_from_args(_parser().parse_args(["sim", "--speed-factor", "inf"])) \
        .speed_factor == math.inf
    assert cfg.datagram_bytes == PACKED_DATAGRAM_BYTES
    assert config_from_args(_parser().parse_args(["sim", "--px4-framing"])).datagram_bytes == 0


@pytest.mark.parametrize("bad", [["--speed-factor", "0"], ["--signing-key", "abc"],
                                 ["--param", "NOVALUE"], ["--origin", "1,2"]])
def test_bad_arguments_are_rejected(bad, capsys):
    with pytest.raises(SystemExit):
        _parser().parse_args(["sim", *bad])
    assert "error" in capsys.readouterr().err


def test_bad_config_reports_and_exits_2(capsys):
    args = _parser().parse_args(["sim", "--layout", "hexagon:3"])
    assert run(args) == 2
    assert "layout" in capsys.readouterr().err


def test_module_prints_urls_serves_and_stops_on_ctrl_c():
    plan = PortPlan.random_free(2)
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", plan.api_send(1)))
    listener.settimeout(10.0)
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl_mock", "--vehicles", "2", "--no-gcs",
         "--api-bind-base", str(plan.api_bind_base), "--api-send-base", str(plan.api_send_base),
         "--speed-factor", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines = [proc.stdout.readline() for _ in range(3)]
        assert lines[0].strip() == f"vehicle 0 (sysid 1): {plan.client_url(0)}"
        assert lines[1].strip() == f"vehicle 1 (sysid 2): {plan.client_url(1)}"
        parser = mavlink.MAVLink(None)
        deadline = time.monotonic() + 10.0
        heartbeat = None
        while heartbeat is None and time.monotonic() < deadline:
            data, _ = listener.recvfrom(65535)
            msgs = parser.parse_buffer(data) or []
            heartbeat = next((m for m in msgs if m.get_type() == "HEARTBEAT"), None)
        assert heartbeat is not None and heartbeat.get_srcSystem() == 2
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        listener.close()
    assert proc.returncode == 0, err
    # The last line says how well the fleet kept real time; a fleet that fell behind also
    # warned on stderr while it was behind.
    pace = re.search(r"stopped at t = [\d.]+ s of sim time; (kept real time|behind real time "
                     r"for [\d.]+ s, at worst [\d.]+x the requested speed)", out)
    assert pace, out
    if pace.group(1) != "kept real time":
        assert "sitl_mock: behind real time:" in err
