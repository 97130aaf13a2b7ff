"""γ over Zenoh (eclipse-zenoh 1.x, the optional ``coopmav[zenoh]`` extra): the same GAMMA
frames as the UDP transport, published on a pub/sub engine instead of sent to addresses.

Where a fleet outgrows one LAN segment, γ travels through Zenoh's routing (peers meshed
over TCP, or clients of a ``zenohd`` router that bridges segments) rather than hand-made
relays. Each agent publishes its frames — the bytes of ``GammaCodec.encode``, MAVLink 2
DEBUG_VECT "GAMMA", signed with the fleet key when one is given — on the key expression
``coopmav/<mission_id>/gamma/<vehicle_id>`` and subscribes to ``coopmav/<mission_id>/gamma/*``
(remote publications only). What arrives is classified by `GammaEndpoint.ingest`, the
UDP transport's own code: sequence, staleness, envelope, signing, admitted ids, counts.

Identity: Zenoh does not tell a subscriber where a sample came from, only the key
expression the publisher chose, and any session on the network may publish on any key.
So, as with the UDP group mode, who sent a frame is its admitted vehicle id (``peer_ids``)
plus its MAVLink 2 signature: only the signature authenticates. The key is still checked
for consistency — a frame on a key that is no admitted peer's, or whose sysid is not the
key's vehicle id, counts as ``spoofed`` (the key plays the part of the UDP source address).

Received samples wait in a bounded ring (``queue_capacity``, Zenoh's RingChannel, a FIFO
that drops its oldest sample when full) drained by ``receive_all`` under the same rx budget
as the UDP socket. A ring, not Zenoh's blocking FifoChannel: a full FifoChannel blocks
Zenoh's network thread, which every session of the process shares, so one agent that stops
polling would stall all the others; a dropped oldest sample shows as a sequence gap (lost),
the newest report — the one the law uses — is kept. ``overflow`` stays 0 (Zenoh does not
count ring drops). Publications use Zenoh's default congestion control (drop): a sender whose
queue to a peer is full drops the frame rather than block its control loop, which the
receivers count as lost (bench/bench_gamma_transport.py shows it under bursts).

Sessions: ``mode="peer"`` listens on ``listen`` (default tcp/127.0.0.1:0, an ephemeral
loopback port; read the bound ones from ``locators``) and connects to ``connect`` (other
agents' locators); ``mode="client"`` connects to the Zenoh router(s) at ``connect``.
Multicast scouting is off (peers meet only through the endpoints given, or gossip over the
links those open), so nothing is sent to a network the caller did not name.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, Any

from coordination.transport import GammaEndpoint, Source

if TYPE_CHECKING:
    import zenoh

ZENOH_MODES = ("peer", "client")
LOOPBACK_ENDPOINT = "tcp/127.0.0.1:0"


def import_zenoh() -> Any:
    """The ``zenoh`` module, or an ImportError saying how to install it."""
    try:
        import zenoh
    except ImportError as exc:
        raise ImportError("the Zenoh γ transport needs eclipse-zenoh 1.x: "
                          "pip install 'coopmav[zenoh]'") from exc
    return zenoh


def gamma_key(mission_id: int, vehicle_id: int | str) -> str:
    """The key expression vehicle ``vehicle_id`` publishes its γ on (``*``: all of them)."""
    return f"coopmav/{mission_id}/gamma/{vehicle_id}"


def zenoh_config(mode: str, listen: Sequence[str], connect: Sequence[str]) -> zenoh.Config:
    """A Zenoh session configuration: ``mode`` (peer / client, or router: a session that
    routes for clients, e.g. a ground station's), exactly these listen and connect
    endpoints, multicast scouting off, no scouting delay before ``open`` returns, the admin
    space readable (for `session_locators`)."""
    zenoh = import_zenoh()
    if mode not in (*ZENOH_MODES, "router"):
        raise ValueError(f"zenoh mode must be one of {ZENOH_MODES} or router, got {mode!r}")
    for name, endpoints in (("listen", listen), ("connect", connect)):
        for e in endpoints:
            if "/" not in e:
                raise ValueError(f"zenoh {name} endpoint {e!r} is not PROTOCOL/ADDRESS "
                                 "(e.g. tcp/127.0.0.1:7447)")
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/delay", "0")
    config.insert_json5("adminspace/enabled", "true")
    return config


def session_locators(session: zenoh.Session, mode: str) -> list[str]:
    """The endpoints a session opened with `zenoh_config` listens on, ports bound (read
    from its own admin space)."""
    for reply in session.get(f"@/{session.info.zid()}/{mode}"):
        if reply.ok is not None:
            return list(json.loads(reply.ok.payload.to_bytes())["locators"])
    return []


class ZenohGammaTransport(GammaEndpoint):
    """One agent's γ endpoint on a Zenoh session (module docstring: keys, identity, ring).

    mode: "peer" or "client" (through a router). listen / connect: Zenoh endpoints
    (``tcp/HOST:PORT``); a peer listens on tcp/127.0.0.1:0 unless told otherwise, a client
    needs ``connect``. peer_ids: the mission peers' vehicle ids, each admitted on its own
    key only (None: any id on any key, the key unchecked). queue_capacity: received
    samples held between two ``receive_all`` calls. The other arguments are
    `GammaEndpoint`'s. The constructor does no I/O; ``open()`` opens the session.
    """

    def __init__(
        self,
        vehicle_id: int,
        now: Callable[[], float],
        mission_id: int = 0,
        mode: str = "peer",
        listen: Sequence[str] | None = None,
        connect: Sequence[str] = (),
        peer_ids: Iterable[int] | None = None,
        queue_capacity: int = 1024,
        **kwargs: Any,
    ) -> None:
        if mode not in ZENOH_MODES:
            raise ValueError(f"mode must be one of {ZENOH_MODES}, got {mode!r}")
        if mode == "client" and not connect:
            raise ValueError("mode 'client' needs connect: the router endpoint(s)")
        if queue_capacity < 1:
            raise ValueError(f"queue_capacity must be >= 1, got {queue_capacity}")
        super().__init__(vehicle_id, now, mission_id, peer_ids=peer_ids, **kwargs)
        self.mode = mode
        self.listen = list(listen) if listen is not None else (
            [LOOPBACK_ENDPOINT] if mode == "peer" else [])
        self.connect = list(connect)
        self.queue_capacity = int(queue_capacity)
        self._config = zenoh_config(mode, self.listen, self.connect)  # validated now
        self._session: zenoh.Session | None = None
        self._publisher: zenoh.Publisher | None = None
        self._subscriber: zenoh.Subscriber[zenoh.handlers.Handler[zenoh.Sample]] | None = None
        if self._ids is not None:
            self._address_of = {vid: gamma_key(mission_id, vid) for vid in self._ids}
            self._id_at = {k: vid for vid, k in self._address_of.items()}

    def _open_io(self) -> None:
        """Open the session (OSError when Zenoh cannot: an endpoint taken, no router)."""
        zenoh = import_zenoh()
        try:
            session = zenoh.open(self._config)
        except zenoh.ZError as exc:
            raise OSError(f"zenoh {self.mode} session (listen {self.listen}, connect "
                          f"{self.connect}): {exc}") from exc
        try:
            self._subscriber = session.declare_subscriber(
                gamma_key(self.mission_id, "*"),
                zenoh.handlers.RingChannel(self.queue_capacity),
                allowed_origin=zenoh.Locality.REMOTE)
            # express: each frame leaves at once, not batched with later ones (latency).
            self._publisher = session.declare_publisher(
                gamma_key(self.mission_id, self.vehicle_id), express=True)
        except BaseException:
            session.close()
            raise
        self._session = session

    def _close_io(self) -> None:
        if self._session is not None:
            self._session.close()
        self._session = self._publisher = self._subscriber = None

    @property
    def locators(self) -> list[str]:
        """The endpoints this session listens on (ports bound), for others' ``connect``."""
        if self._session is None:
            raise RuntimeError("transport is not open")
        return session_locators(self._session, self.mode)

    def connected(self) -> int:
        """How many Zenoh peers and routers this session has a link with now."""
        if self._session is None:
            raise RuntimeError("transport is not open")
        info = self._session.info
        return len(info.peers_zid()) + len(info.routers_zid())

    def _emit(self, frame: bytes) -> None:
        assert self._publisher is not None
        try:
            self._publisher.put(frame)
            self._counts["sent"] += 1
        except Exception:  # noqa: BLE001 - zenoh.ZError or a closed session: count, go on
            self._counts["send_errors"] += 1

    def _read(self) -> tuple[bytes, Source | None] | None:
        assert self._subscriber is not None
        sample = self._subscriber.handler.try_recv()
        if sample is None:
            return None
        return sample.payload.to_bytes(), str(sample.key_expr)

    def _cycle_peers(self) -> int:
        return len(self._ids) if self._ids is not None else 0


def open_zenoh_mesh(ids: Sequence[int],
                    make: Callable[[int, list[str]], ZenohGammaTransport],
                    timeout_s: float = 10.0) -> list[ZenohGammaTransport]:
    """Open one peer transport per vehicle id, meshed on this host: ``make(vid, connect)``
    builds vehicle vid's (listening on loopback) given the locators of those opened before
    it to connect to; returns them once each is linked with all the others (at most
    ``timeout_s`` real seconds, else RuntimeError naming who is missing links)."""
    out: list[ZenohGammaTransport] = []
    endpoints: list[str] = []
    try:
        for vid in ids:
            tr = make(vid, list(endpoints)).open()
            out.append(tr)
            endpoints.extend(tr.locators)
        deadline = time.monotonic() + timeout_s
        while (short := [tr.vehicle_id for tr in out if tr.connected() < len(out) - 1]):
            if time.monotonic() > deadline:
                raise RuntimeError(f"zenoh mesh: vehicles {short} not linked with all "
                                   f"{len(out) - 1} others after {timeout_s:g} s")
            time.sleep(0.005)
    except BaseException:
        for tr in out:
            tr.close()
        raise
    return out
