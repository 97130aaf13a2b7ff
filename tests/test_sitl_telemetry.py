"""Telemetry of a mock fleet stepped by hand: every datagram parses completely, nothing is
lost to packing, PX4 default rates hold per link in sim time, SET_MESSAGE_INTERVAL acts on
the one link that received it."""

import collections
import socket
import time

import pytest
from pymavlink.dialects.v20 import all as mavlink  # CURRENT_MODE is not in 2.4's common

from sitl_mock.endpoint import API_RATES_HZ, GCS_RATES_HZ, HOST, PortPlan
from sitl_mock.fleet import Fleet, FleetConfig

N = 3
SECONDS = 2.0


class Listener:
    """Every datagram a link sends to ``port``, parsed on its own."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((HOST, port))
        self.sock.setblocking(False)
        self.msgs = []
        self.datagrams = 0
        self.largest = 0

    def drain(self) -> None:
        while True:
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                return
            assert len(data) <= 1400, "datagram above the MTU budget"
            parser = mavlink.MAVLink(None)
            got = parser.parse_buffer(data) or []
            assert parser.buf_len() == 0, "datagram ends inside a frame"
            assert got and all(m.get_type() != "BAD_DATA" for m in got)
            self.datagrams += 1
            self.largest = max(self.largest, len(data))
            self.msgs.extend(got)

    def counts(self, sysid: int) -> collections.Counter:
        return collections.Counter(m.get_type() for m in self.msgs if m.get_srcSystem() == sysid)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture(params=[(None, 1400), (bytes(range(32)), 1400), (None, 0)],
                ids=["unsigned", "signed", "one-message-per-datagram"])
def fleet_and_listeners(request):
    key, datagram_bytes = request.param
    plan = PortPlan.random_free(N, gcs_link=True)
    plan = PortPlan(api_bind_base=0, api_send_base=plan.api_send_base, gcs_bind_base=0,
                    gcs_send_port=plan.gcs_send_port, api_send_max_offset=None)
    api = [Listener(plan.api_send(i)) for i in range(N)]
    gcs = Listener(plan.gcs_send_port)
    fleet = Fleet(FleetConfig(n_vehicles=N, ports=plan, signing_key=key,
                              datagram_bytes=datagram_bytes))
    fleet.open()
    yield fleet, api, gcs
    fleet.close()
    for listener in (*api, gcs):
        listener.close()


def _run(fleet, listeners, seconds):
    for _ in range(round(seconds / fleet.dt_s)):
        fleet.tick()
        for listener in listeners:
            listener.drain()


def _expected(rates_hz, seconds):
    # Streams are first due at the first tick and then every interval: seconds * hz + 1.
    return {name: seconds * hz + 1 for name, hz in rates_hz.items()}


def test_datagrams_parse_completely_with_px4_rates_and_no_gaps(fleet_and_listeners):
    fleet, api, gcs = fleet_and_listeners
    _run(fleet, [*api, gcs], SECONDS)
    for i, listener in enumerate(api):
        counts = listener.counts(i + 1)
        for name, n in _expected(API_RATES_HZ, SECONDS).items():
            assert counts[name] == pytest.approx(n, abs=1), (i, name)
        assert sum(counts.values()) == len(listener.msgs)   # only its own vehicle
        if fleet.config.datagram_bytes:   # frames share datagrams, or one each as PX4
            assert listener.datagrams < len(listener.msgs)
        else:
            assert listener.datagrams == len(listener.msgs)
    for i in range(N):
        counts = gcs.counts(i + 1)
        for name, n in _expected(GCS_RATES_HZ, SECONDS).items():
            assert counts[name] == pytest.approx(n, abs=1), ("gcs", i, name)
    # Sequence numbers run on without a gap on every link: packing loses no frame.
    for msgs in [listener.msgs for listener in api] + [
            [m for m in gcs.msgs if m.get_srcSystem() == i + 1] for i in range(N)]:
        seqs = [m.get_seq() for m in msgs]
        assert all((b - a) % 256 == 1 for a, b in zip(seqs, seqs[1:], strict=False))


def test_set_message_interval_changes_only_the_link_that_asked(fleet_and_listeners):
    fleet, api, gcs = fleet_and_listeners
    _run(fleet, [*api, gcs], 0.1)
    client = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    if fleet.config.signing_key is not None:   # a signed fleet takes signed commands only
        client.signing.secret_key = fleet.config.signing_key
        client.signing.sign_outgoing = True
        client.signing.timestamp = int((time.time() - 1420070400.0) * 1e5) + 100
    att = mavlink.MAVLINK_MSG_ID_ATTITUDE
    request = client.command_long_encode(2, 1, 511, 0, att, 50_000, 0, 0, 0, 0, 0).pack(client)
    # Three lists in one tick: more than one datagram. Each packed anew (signed replays
    # are refused).
    params = [client.param_request_list_encode(2, 1).pack(client) for _ in range(3)]
    # Vehicle 1's API link listens where its client sends from, so its peer stays put.
    for data in (request, *params):
        api[1].sock.sendto(data, (HOST, fleet.endpoints[1].api.bind_port))
    _run(fleet, [*api, gcs], 0.1)
    acks = [m for m in api[1].msgs if m.get_type() == "COMMAND_ACK"]
    assert [(a.command, a.result) for a in acks] == [(511, 0)]
    values = [m for m in api[1].msgs if m.get_type() == "PARAM_VALUE"]
    assert len(values) == 3 * values[0].param_count
    assert 1000 < api[1].largest <= 1400 if fleet.config.datagram_bytes else api[1].largest < 100
    seqs = [m.get_seq() for m in api[1].msgs]
    assert all((b - a) % 256 == 1 for a, b in zip(seqs, seqs[1:], strict=False))
    for listener in (*api, gcs):
        listener.msgs.clear()
    _run(fleet, [*api, gcs], SECONDS)
    assert api[1].counts(2)["ATTITUDE"] == pytest.approx(SECONDS * 20, abs=1)
    assert api[0].counts(1)["ATTITUDE"] == pytest.approx(SECONDS * 100, abs=1)
    assert gcs.counts(2)["ATTITUDE"] == pytest.approx(SECONDS * GCS_RATES_HZ["ATTITUDE"], abs=1)
    assert fleet.endpoints[1].api.interval_s("ATTITUDE") == pytest.approx(0.05)
    assert fleet.endpoints[1].links[1].interval_s("ATTITUDE") == pytest.approx(0.02)


@pytest.mark.parametrize("bad", [-1, 70000, 1.5])
def test_datagram_budget_is_validated(bad):
    with pytest.raises(ValueError, match="datagram_bytes"):
        FleetConfig(datagram_bytes=bad)
