"""`Transport` over Eclipse Zenoh: one peer-mode session per robot process, liveliness for join/leave.

Key expressions (team names are restricted to ``[A-Za-z0-9_-]``, see `messages.check_team_name`)::

    fmpc/<team>/agent/<id>/round    ROUND messages of agent <id>
    fmpc/<team>/agent/<id>/pose     POSE messages of agent <id>
    fmpc/<team>/alive/<id>          liveliness token of agent <id>

The key expressions carry no authority: the sender that counts is the one inside the authenticated message.
Liveliness tokens are not authenticated either: a node should treat a peer as a neighbour only once it has
also received authentic messages from it.

Defaults are for local runs: peer mode, explicit endpoints, multicast scouting off (Zenoh turns it on by
default and its default listener binds every interface).
"""

from __future__ import annotations

import contextlib
import json
import socket
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

from formation_mpc.errors import UsageError
from formation_mpc.runtime.messages import check_team_name
from formation_mpc.runtime.transport import DEFAULT_MAX_QUEUE, TransportError, _Inbox, check_agent_id

#: Payloads longer than this are discarded in the Zenoh callback, before they are copied (messages are 136 B at most).
MAX_PAYLOAD_BYTES = 1024
#: Link lease of a node's session [ms]. A killed process is seen gone at once (its sockets close); a hung one,
#: or one cut off the network, only when its lease expires: Zenoh's 10 s default is too slow for a formation.
DEFAULT_LEASE_MS = 1000


def round_key(team: str, agent_id: int | str) -> str:
    """Returns the key expression of agent `agent_id`'s ROUND messages (`agent_id` may be ``"*"``)."""
    return f"fmpc/{check_team_name(team)}/agent/{agent_id}/round"


def pose_key(team: str, agent_id: int | str) -> str:
    """Returns the key expression of agent `agent_id`'s POSE messages (`agent_id` may be ``"*"``)."""
    return f"fmpc/{check_team_name(team)}/agent/{agent_id}/pose"


def alive_key(team: str, agent_id: int | str) -> str:
    """Returns the key expression of agent `agent_id`'s liveliness token (`agent_id` may be ``"*"``)."""
    return f"fmpc/{check_team_name(team)}/alive/{agent_id}"


def free_loopback_ports(n: int) -> list[int]:
    """Returns `n` distinct TCP ports on 127.0.0.1 that were free a moment ago (bound together, then released)."""
    sockets = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sockets.append(s)
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in sockets]
    finally:
        for s in sockets:
            s.close()


def loopback_endpoint(port: int) -> str:
    """Returns the Zenoh endpoint ``tcp/127.0.0.1:<port>``."""
    return f"tcp/127.0.0.1:{int(port)}"


def _check_endpoint(name: str, endpoint: object) -> str:
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise UsageError(f"{name} must be a Zenoh endpoint like 'tcp/127.0.0.1:7447', got {endpoint!r}")
    return endpoint


#: Zenoh session modes a node, recorder or launch accepts (`--zenoh-mode`).
ZENOH_MODES = ("peer", "client", "router")


def zenoh_config(
    listen_endpoint: str | None,
    connect_endpoints: Sequence[str] = (),
    multicast: bool = False,
    lease_ms: int | None = None,
    *,
    mode: str | None = None,
    config_file: str | Path | None = None,
) -> zenoh.Config:
    """Returns the session configuration used by `ZenohTransport` (peer mode unless `mode` says otherwise).

    listen_endpoint: e.g. ``tcp/127.0.0.1:7447`` (None: listen nowhere, connect only);
    connect_endpoints: peers (or a router) to dial (Zenoh keeps retrying those not up yet); multicast:
    multicast scouting; lease_ms: link lease [ms] after which a silent peer counts as gone (Zenoh's default
    10 s; a crashed process on the same host is seen at once because its sockets close); mode: "peer",
    "client" (all traffic through the router it connects to) or "router"; config_file: a Zenoh JSON5 config
    file as the base (e.g. TLS, interfaces, a router list): then only the settings given here replace its own
    (an endpoint list only when non-empty, multicast only when True, mode only when given).
    """
    listen = [] if listen_endpoint is None else [_check_endpoint("listen_endpoint", listen_endpoint)]
    if isinstance(connect_endpoints, str):
        raise UsageError("connect_endpoints must be a list of endpoints, got a single string: wrap it in a list")
    connect = [_check_endpoint("connect_endpoints[]", e) for e in connect_endpoints]
    if mode is not None and mode not in ZENOH_MODES:
        raise UsageError(f"--zenoh-mode must be one of {', '.join(ZENOH_MODES)}, got {mode!r}")
    if config_file is None:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(mode or "peer"))
        conf.insert_json5("listen/endpoints", json.dumps(listen))
        conf.insert_json5("connect/endpoints", json.dumps(connect))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    else:
        try:
            conf = zenoh.Config.from_file(str(config_file))
        except Exception as exc:  # zenoh raises its own error type for a missing or malformed file
            raise UsageError(f"--zenoh-config {str(config_file)!r} is not a readable Zenoh config: {exc}") from None
        if mode is not None:
            conf.insert_json5("mode", json.dumps(mode))
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(listen))
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(connect))
        if multicast:
            conf.insert_json5("scouting/multicast/enabled", "true")
    if lease_ms is not None:
        if isinstance(lease_ms, bool) or not isinstance(lease_ms, int) or lease_ms < 100:
            raise ValueError(f"lease_ms must be an integer number of milliseconds >= 100, got {lease_ms!r}")
        conf.insert_json5("transport/link/tx/lease", json.dumps(lease_ms))
    return conf


class ZenohTransport:
    """A node's `Transport` over a Zenoh peer session.

    team: team name; agent_id: this node's id (u32); listen_endpoint, connect_endpoints, multicast, lease_ms:
    see `zenoh_config` (the lease announced by this node bounds how long peers take to notice it hang, default
    DEFAULT_LEASE_MS); announce: declare this node's liveliness token (False for a passive listener such as
    a recorder, which then is not anyone's peer); max_queue: messages buffered between `receive()` calls
    (oldest dropped when full, counted in `overflowed`); block: publish with Zenoh's BLOCK congestion control
    (a full send queue waits instead of dropping the sample: lock-step runs, where every message is a tick of
    the barrier and a lost POSE is a hole in the record) instead of DROP (real time: a late θ is worth less
    than the next one); mode, config_file: see `zenoh_config` (multi-host runs).

    Subscriber callbacks run on Zenoh threads and only append to a locked queue. Own messages are ignored.
    Raises TransportError if the session cannot be opened (e.g. the listen port is taken).
    """

    def __init__(
        self,
        team: str,
        agent_id: int,
        listen_endpoint: str | None,
        connect_endpoints: Sequence[str] = (),
        multicast: bool = False,
        *,
        announce: bool = True,
        lease_ms: int | None = DEFAULT_LEASE_MS,
        max_queue: int = DEFAULT_MAX_QUEUE,
        block: bool = False,
        mode: str | None = None,
        config_file: str | Path | None = None,
    ) -> None:
        self.team = check_team_name(team)
        self._agent_id = check_agent_id(agent_id)
        self._own_chunk = str(agent_id)
        self._lock = threading.Lock()
        self._inbox = _Inbox(max_queue)
        self._peers: set[int] = set()
        self._closed = False
        self._arrived = threading.Event()  # set by the callbacks: `wait` sleeps until something happens
        self.oversized = 0
        conf = zenoh_config(listen_endpoint, connect_endpoints, multicast, lease_ms, mode=mode, config_file=config_file)
        try:
            self._session = zenoh.open(conf)
        except zenoh.ZError as exc:
            raise TransportError(
                f"cannot open a Zenoh session listening on {listen_endpoint!r}: {exc} "
                f"(is the port in use? pick free ones with free_loopback_ports)"
            ) from None
        self._entities: list[Any] = []
        congestion = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        try:
            self._pub_round = self._session.declare_publisher(
                round_key(team, agent_id),
                express=True,  # one small message per round: send at once rather than batch
                congestion_control=congestion,
                priority=zenoh.Priority.INTERACTIVE_HIGH,
            )
            self._pub_pose = self._session.declare_publisher(
                pose_key(team, agent_id), express=True, congestion_control=congestion
            )
            self._entities += [self._pub_round, self._pub_pose]
            for key in (round_key(team, "*"), pose_key(team, "*")):
                self._entities.append(self._session.declare_subscriber(key, self._on_message))
            self._entities.append(
                self._session.liveliness().declare_subscriber(alive_key(team, "*"), self._on_alive, history=True)
            )
            if announce:
                self._entities.append(self._session.liveliness().declare_token(alive_key(team, agent_id)))
        except Exception:
            self.close()
            raise

    @property
    def agent_id(self) -> int:
        return self._agent_id

    @property
    def overflowed(self) -> int:
        """Returns how many received messages were lost to a full buffer."""
        with self._lock:
            return self._inbox.overflowed

    # -- Zenoh threads -----------------------------------------------------------------------------------------

    def _on_message(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) == 5 and parts[3] == self._own_chunk:
            return
        payload = sample.payload
        if len(payload) > MAX_PAYLOAD_BYTES:
            with self._lock:
                self.oversized += 1
            return
        data = payload.to_bytes()
        with self._lock:
            if not self._closed:
                self._inbox.put(data)
        self._arrived.set()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) != 4 or not parts[3].isdecimal():
            return
        peer = int(parts[3])
        if peer == self._agent_id:
            return
        with self._lock:
            if self._closed:
                return
            if sample.kind == zenoh.SampleKind.PUT:
                self._peers.add(peer)
            else:
                self._peers.discard(peer)
        self._arrived.set()

    # -- Transport ---------------------------------------------------------------------------------------------

    def _put(self, publisher: zenoh.Publisher, data: bytes) -> None:
        if self._closed:
            return
        try:
            publisher.put(bytes(data))
        except zenoh.ZError:
            if not self._closed:  # a publish racing with close() is the no-op the protocol promises
                raise

    def publish_round(self, data: bytes) -> None:
        self._put(self._pub_round, data)

    def publish_pose(self, data: bytes) -> None:
        self._put(self._pub_pose, data)

    def receive(self) -> list[bytes]:
        with self._lock:
            return self._inbox.drain()

    def alive_peers(self) -> set[int]:
        with self._lock:
            return set(self._peers)

    def wait(self, timeout_s: float) -> None:
        """Blocks until a message arrived or a peer joined/left since the last `wait`, or timeout_s [s] passed.

        Optional for transports: lets a node sleep instead of polling (`receive()` then drains what came).
        """
        self._arrived.wait(max(0.0, timeout_s))
        self._arrived.clear()

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._peers.clear()
            self._inbox.drain()
        # Best effort: a failing undeclare must not keep the session (and its sockets) open.
        for entity in reversed(getattr(self, "_entities", [])):
            with contextlib.suppress(Exception):
                entity.undeclare()
        with contextlib.suppress(Exception):
            self._session.close()

    def __enter__(self) -> ZenohTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
