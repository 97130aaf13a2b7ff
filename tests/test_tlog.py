"""The ground station's telemetry.tlog: every MAVLink frame gets its own timestamp, also
when a datagram carries several (sitl_mock packs them by default), so pymavlink reads the
file back message by message."""

from __future__ import annotations

import socket
import time

from pymavlink import mavutil
from pymavlink.dialects.v10 import common as mavlink1
from pymavlink.dialects.v20 import all as mavlink

from groundstation.tlog import TlogRecorder
from offboard.link import split_frames


def _frames(sysid: int = 1, key: bytes | None = None) -> list[bytes]:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = 1
    msgs = [mav.heartbeat_encode(2, 12, 0, 0, 3),
            mav.attitude_quaternion_encode(10, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3),
            mav.statustext_encode(6, b"Armed by external command")]
    return [m.pack(mav) for m in msgs]


def test_split_frames_walks_v1_v2_and_signed_headers_and_keeps_the_rest():
    v1 = mavlink1.MAVLink(None, srcSystem=7, srcComponent=1)
    old = v1.heartbeat_encode(2, 12, 0, 0, 3).pack(v1)
    frames = _frames() + _frames(key=b"k" * 32) + [old]
    assert split_frames(b"".join(frames)) == (frames, b"")
    truncated = frames[0] + frames[1][:-3]
    assert split_frames(truncated) == ([frames[0]], frames[1][:-3])
    assert split_frames(b"\x00garbage" + frames[0]) == ([], b"\x00garbage" + frames[0])
    assert split_frames(b"") == ([], b"")


def test_recorder_stamps_every_frame_of_packed_datagrams(tmp_path):
    path = tmp_path / "telemetry.tlog"
    recorder = TlogRecorder(path, 0).start()
    sent = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        tx.bind(("127.0.0.1", 0))
        for sysid in (1, 2, 3):
            frames = _frames(sysid)
            sent += [(sysid, mavlink.MAVLink(None).parse_char(f).get_type()) for f in frames]
            tx.sendto(b"".join(frames), ("127.0.0.1", recorder.port))
        deadline = time.monotonic() + 5.0
        while recorder.frames < len(sent):
            assert time.monotonic() < deadline, recorder.frames
            time.sleep(0.01)
    recorder.stop()
    assert recorder.frames == len(sent) == 9
    log = mavutil.mavlink_connection(str(path))
    try:
        read = []
        while (msg := log.recv_match()) is not None:
            assert msg.get_type() != "BAD_DATA"
            assert abs(msg._timestamp - time.time()) < 60.0
            read.append((msg.get_srcSystem(), msg.get_type()))
    finally:
        log.close()
    assert read == sent
