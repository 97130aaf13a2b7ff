"""`sitl_mock.wire.UnsignedFrames`: its decode of an unsigned frame is pymavlink's, and the
mock's endpoint takes it only for what pymavlink would accept the same way."""

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import all as mavlink

from sitl_mock.endpoint import _FAST_IN
from sitl_mock.fleet import Fleet, FleetConfig
from sitl_mock.wire import PacketError, UnsignedFrames

_F32 = st.floats(width=32, allow_nan=False)
_U8 = st.integers(0, 255)

_ATTITUDE = st.builds(
    mavlink.MAVLink_set_attitude_target_message,
    st.integers(0, 2**32 - 1), _U8, _U8, _U8, st.lists(_F32, min_size=4, max_size=4),
    _F32, _F32, _F32, _F32)
_HEARTBEAT = st.builds(mavlink.MAVLink_heartbeat_message, _U8, _U8, _U8,
                       st.integers(0, 2**32 - 1), _U8, _U8)
_STATUSTEXT = st.builds(mavlink.MAVLink_statustext_message, _U8,
                        st.text("abcXYZ 09.", max_size=50).map(str.encode),
                        st.integers(0, 2**16 - 1), _U8)  # a string field: NULs stripped


def _pymavlink_parse(frame: bytes):
    (msg,) = mavlink.MAVLink(None).parse_buffer(frame)
    return msg


@settings(max_examples=300, deadline=None)
@given(msg=_ATTITUDE | _HEARTBEAT | _STATUSTEXT, src=st.tuples(st.integers(1, 255), _U8), seq=_U8)
def test_fast_decode_equals_pymavlink(msg, src, seq):
    """Fields (arrays as lists, MAVLink 2 zero truncation undone), source and sequence."""
    mav = mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    mav.seq = seq
    frame = bytes(msg.pack(mav))
    want = _pymavlink_parse(frame)
    got = UnsignedFrames(type(msg)).message(frame)
    assert type(got) is type(want)
    assert got.to_dict() == want.to_dict()
    assert (got.get_srcSystem(), got.get_srcComponent(), got.get_seq()) == (*src, seq)
    assert vars(got._header) == vars(want._header)
    assert (got._crc, bytes(got._payload), got._signed) == (want._crc, bytes(want._payload),
                                                             want._signed)


def _setpoint(**kw) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190, **kw)
    return bytes(mav.set_attitude_target_encode(0, 1, 1, 128, [1, 0, 0, 0], 0.1, 0.0, 0.0,
                                                0.5).pack(mav))


def test_bad_frames_are_refused_by_the_fast_path_and_counted_by_the_endpoint():
    frame = _setpoint()
    fast = _FAST_IN[mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET]
    flipped = bytearray(frame)
    flipped[12] ^= 0x10
    for bad, kind in ((bytes(flipped), "malformed"), (frame[:-1], "malformed"),
                      (frame + frame, "malformed")):
        with pytest.raises(PacketError) as info:
            fast.unpack(bad)
        assert info.value.kind == kind
    link = Fleet(FleetConfig()).endpoints[0].api
    assert link.fast_in
    assert [m.get_type() for m in link.decode_datagram(frame)] == ["SET_ATTITUDE_TARGET"]
    assert link.decode_datagram(bytes(flipped)) == []
    assert link.counters.malformed == 1
    # two frames in one datagram: pymavlink's parse, both kept
    assert len(link.decode_datagram(frame + frame)) == 2
    assert (link.counters.datagrams, link.counters.messages) == (3, 3)
