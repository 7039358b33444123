"""`Transport` over Eclipse Zenoh: peer-mode sessions per robot process, liveliness for join/leave.

Key expressions (team names are restricted to ``[A-Za-z0-9_-]``, see `messages.check_team_name`)::

    fmpc/<team>/agent/<id>/round    ROUND messages of agent <id>
    fmpc/<team>/agent/<id>/pose     POSE messages of agent <id>
    fmpc/<team>/alive/<id>          liveliness token of agent <id>

Three layers keep others out (docs/security.md):

* **link**: with `LinkCredentials` every session requires Zenoh's user/password authentication of each peer
  against the team's users file, so a process without the team's credentials cannot open a link to any member
  and nothing it publishes reaches them;
* **access control** (member key files): Zenoh's access-control rules of the team (`access_control`): a peer
  may put only on its own member's key expressions and declare only its own liveliness token; anything else is
  dropped by Zenoh on arrival. Zenoh's user/password authentication tells only the accepting side who dialled,
  so a member that listens receives on a session that only accepts links and sends on one that only dials
  and takes no message (`zenoh_config` roles "receive" and "send");
* **receiving thread**: each key expression may deliver at most `KEY_RATE` messages per second (burst
  `KEY_BURST`), the rest is dropped before it is even copied; then a `messages.Gate` checks the layout, that the
  sender inside the message is the one of the key expression (a put on a wildcard key expression names none:
  dropped), and the tag, before the message takes a slot in the (per-sender bounded) inbox;
* **liveliness**: a token alone does not keep a peer alive. With peer_ttl_s, once this node has started
  publishing, a peer counts as alive only while authentic messages from it arrived within peer_ttl_s (or its
  token appeared within that time) of the latest sign of life of this node (its last publish) or of any other
  peer: a token kept up by someone else for a dead robot expires, while a node starved of CPU for a moment
  does not drop every peer at once.

Defaults are for local runs: peer mode, explicit endpoints, multicast scouting off (Zenoh turns it on by
default and its default listener binds every interface).
"""

from __future__ import annotations

import contextlib
import json
import math
import socket
import threading
import time
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any, cast

import zenoh

from formation_mpc.errors import UsageError
from formation_mpc.runtime.keys import LinkCredentials, member_user
from formation_mpc.runtime.messages import MAX_MESSAGE_BYTES, Drop, Gate, check_team_name
from formation_mpc.runtime.transport import DEFAULT_MAX_QUEUE, TransportError, _Inbox, check_agent_id

#: Payloads longer than this are discarded in the Zenoh callback, before they are copied: the longest valid
#: message (a ROUND listing `messages.MAX_LISTED` neighbours under the tags of `messages.MAX_MEMBERS` members).
MAX_PAYLOAD_BYTES = MAX_MESSAGE_BYTES
#: Link lease of a node's session [ms]. A killed process is seen gone at once (its sockets close); a hung one,
#: or one cut off the network, only when its lease expires: Zenoh's 10 s default is too slow for a formation.
DEFAULT_LEASE_MS = 1000
#: Most messages per second one key expression may deliver to a node (an agent sends about 110: a ROUND per
#: round, its POSE, SWITCH; the goal broadcaster 3), and the burst allowed above that rate.
KEY_RATE = 1000.0
KEY_BURST = 500.0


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

#: The Zenoh message types the team's access-control rules name (`access_control`).
_ACL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                 "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]  # fmt: skip


def access_control(team: str, zids: Mapping[int, str], *, by_zid: bool = True) -> dict[str, Any]:
    """Returns the Zenoh ``access_control`` config of a team whose members (id → Zenoh id) are `zids`, for a
    session that receives the team's messages (by_zid False: one that only accepts links, see `zenoh_config`).

    Every message not allowed is denied (``default_permission: deny``). A peer is identified by the user name
    it authenticated with (``m<id>``, known to the side that accepted its link) or by its Zenoh id (the only
    thing known of a peer this session dialled: Zenoh's user/password authentication is one-way; with by_zid
    False only the user name, so a peer claiming another member's id gains nothing). A peer
    identified as member k may, towards this session, put only on k's key expressions (`round_key`,
    `pose_key`: so GOAL, which the goal broadcaster sends on its own, comes from it alone), declare only k's
    liveliness token (`alive_key`), and subscribe to the team's ROUND and POSE key expressions and liveliness
    tokens (what every member needs). Anything may go out on the team's key expressions (a member sends its own
    messages; a router forwards what it let in). A peer that is none of the members is denied everything, and
    so is a put on a wildcard key expression (``agent/*/round``) or a subscription wider than a member's."""
    members = sorted(int(k) for k in zids)
    rules: list[dict[str, Any]] = [
        {"id": "out", "messages": _ACL_MESSAGES, "flows": ["egress"], "permission": "allow",
         "key_exprs": [f"fmpc/{check_team_name(team)}/**"]},
        {"id": "subscribe", "messages": ["declare_subscriber"], "flows": ["ingress"], "permission": "allow",
         "key_exprs": [round_key(team, "*"), pose_key(team, "*")]},
        {"id": "liveliness", "messages": ["declare_liveliness_subscriber", "liveliness_query"], "flows": ["ingress"],
         "permission": "allow", "key_exprs": [alive_key(team, "*")]},
    ]  # fmt: skip
    subjects: list[dict[str, Any]] = [{"id": "anyone"}]
    policies: list[dict[str, Any]] = [{"rules": ["out"], "subjects": ["anyone"]}]
    for k in members:
        rules += [{"id": f"put-{k}", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
                   "key_exprs": [round_key(team, k), pose_key(team, k)]},
                  {"id": f"token-{k}", "messages": ["liveliness_token"], "flows": ["ingress"], "permission": "allow",
                   "key_exprs": [alive_key(team, k)]}]  # fmt: skip
        subjects.append({"id": f"user-{k}", "usernames": [member_user(k)]})
        if by_zid:
            subjects.append({"id": f"zid-{k}", "zids": [zids[k]]})
        policies.append({"rules": [f"put-{k}", f"token-{k}", "subscribe", "liveliness"],
                         "subjects": [f"user-{k}", f"zid-{k}"] if by_zid else [f"user-{k}"]})  # fmt: skip
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def sender_access_control(team: str) -> dict[str, Any]:
    """Returns the Zenoh ``access_control`` config of a member's sending session (`zenoh_config` role "send"):
    it takes no message from anyone, only the subscriptions (ROUND, POSE, liveliness) of the sessions it dials,
    and may send anything on the team's key expressions."""
    rules = [
        {"id": "out", "messages": _ACL_MESSAGES, "flows": ["egress"], "permission": "allow",
         "key_exprs": [f"fmpc/{check_team_name(team)}/**"]},
        {"id": "subscriptions", "messages": ["declare_subscriber"], "flows": ["ingress"], "permission": "allow",
         "key_exprs": [round_key(team, "*"), pose_key(team, "*")]},
        {"id": "liveliness", "messages": ["declare_liveliness_subscriber", "liveliness_query"], "flows": ["ingress"],
         "permission": "allow", "key_exprs": [alive_key(team, "*")]},
    ]  # fmt: skip
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": [{"id": "anyone"}],
            "policies": [{"rules": ["out", "subscriptions", "liveliness"], "subjects": ["anyone"]}]}  # fmt: skip


#: Roles of a session (`zenoh_config`): a member's only session, or its receiving or its sending one.
ROLES = ("both", "receive", "send")
#: How fast a sending session dials a listener again that is not (or no longer) up [ms]: a restarted member is
#: reached within about the maximum.
_RETRY = {"period_init_ms": 100, "period_max_ms": 400, "period_increase_factor": 2}


def zenoh_config(
    listen_endpoint: str | None,
    connect_endpoints: Sequence[str] = (),
    multicast: bool = False,
    lease_ms: int | None = None,
    *,
    mode: str | None = None,
    config_file: str | Path | None = None,
    credentials: LinkCredentials | None = None,
    team: str | None = None,
    role: str = "both",
) -> zenoh.Config:
    """Returns the session configuration used by `ZenohTransport` (peer mode unless `mode` says otherwise).

    listen_endpoint: e.g. ``tcp/127.0.0.1:7447`` (None: listen nowhere, connect only);
    connect_endpoints: peers (or a router) to dial (Zenoh keeps retrying those not up yet); multicast:
    multicast scouting; lease_ms: link lease [ms] after which a silent peer counts as gone (Zenoh's default
    10 s; a crashed process on the same host is seen at once because its sockets close); mode: "peer",
    "client" (all traffic through the router it connects to) or "router"; config_file: a Zenoh JSON5 config
    file as the base (e.g. TLS, interfaces, a router list): then only the settings given here replace its own
    (an endpoint list only when non-empty, multicast only when True, mode only when given); credentials: this
    member's user and password, and the users file every peer is checked against (Zenoh "usrpwd"
    authentication: a peer without valid credentials gets no session); team: with the credentials of a member
    key file (which name every member's Zenoh id), the session runs the team's access-control rules, with
    gossip scouting off (a peer learnt from another peer would be dialled, so not authenticated) and one link
    per peer; not in client mode, where all traffic goes through a router whose own config must hold such rules,
    nor when a config file enables its own ``access_control``; role (with the team's rules): "receive", a
    session that only listens (every link accepted, so every peer known by the user name it authenticated with:
    `access_control` with by_zid False), "send", one that only dials and takes no message
    (`sender_access_control`) — the pair `ZenohTransport` opens for a member that listens in peer mode — or
    "both", one session that listens and dials, under its member's Zenoh id (`access_control` naming dialled
    peers by theirs).
    """
    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLES)}, got {role!r}")
    conf = _base_config(listen_endpoint, connect_endpoints, multicast, lease_ms, mode, config_file, credentials)
    zids = _team_zids(conf, credentials, team)
    if zids is None or credentials is None or team is None:
        return conf
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("transport/unicast/max_links", "1")
    if role == "both":
        conf.insert_json5("id", json.dumps(zids[cast(int, credentials.member)]))
        conf.insert_json5("access_control", json.dumps(access_control(team, zids)))
    elif role == "receive":
        conf.insert_json5("connect/endpoints", "[]")
        conf.insert_json5("access_control", json.dumps(access_control(team, zids, by_zid=False)))
    else:
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("connect/retry", json.dumps(_RETRY))
        conf.insert_json5("access_control", json.dumps(sender_access_control(team)))
    return conf


def _team_zids(conf: zenoh.Config, credentials: LinkCredentials | None, team: str | None) -> dict[int, str] | None:
    """Every member's Zenoh id if the team's access-control rules apply to `conf` (a member key file's
    credentials, a team, not client mode, no rules of a config file's own), else None."""
    if team is None or credentials is None or not credentials.zids or credentials.member is None:
        return None
    zids = dict(credentials.zids)
    own_rules = json.loads(conf.get_json("access_control/enabled")) is True
    if json.loads(conf.get_json("mode")) == "client" or credentials.member not in zids or own_rules:
        return None
    return zids


def _base_config(
    listen_endpoint: str | None,
    connect_endpoints: Sequence[str],
    multicast: bool,
    lease_ms: int | None,
    mode: str | None,
    config_file: str | Path | None,
    credentials: LinkCredentials | None,
) -> zenoh.Config:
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
    if credentials is not None:
        auth = {"user": credentials.user, "password": credentials.password, "dictionary_file": credentials.users_file}
        conf.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    return conf


class ZenohTransport:
    """A node's `Transport` over a Zenoh peer session (two under the team's access-control rules: a receiving
    one that listens, a sending one that dials; see `zenoh_config`).

    team: team name; agent_id: this node's id (u32); listen_endpoint, connect_endpoints, multicast, lease_ms:
    see `zenoh_config` (the lease announced by this node bounds how long peers take to notice it hang, default
    DEFAULT_LEASE_MS); announce: declare this node's liveliness token (False for a passive listener such as
    a recorder, which then is not anyone's peer); max_queue: messages buffered between `receive()` calls
    (oldest dropped when full, counted in `overflowed`); block: publish with Zenoh's BLOCK congestion control
    (a full send queue waits instead of dropping the sample: lock-step runs, where every message is a tick of
    the barrier and a lost POSE is a hole in the record) instead of DROP (real time: a late θ is worth less
    than the next one); mode, config_file: see `zenoh_config` (multi-host runs);
    gate: authenticates every message on the receiving thread before it is queued (its
    counters report forgeries and floods); peer_ttl_s: how long a peer stays alive without authentic messages
    once this node publishes (None: liveliness tokens alone); credentials: see `zenoh_config`;
    key_rate, key_burst: the per-key-expression rate limit [messages/s] and its burst (math.inf: none). The
    limit cannot tell a flood from the authentic messages on the same key expression: a flood on robot j's key
    expression silences j at this node (not the team); lock-step runs, where every message is needed, use none.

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
        gate: Gate | None = None,
        peer_ttl_s: float | None = None,
        credentials: LinkCredentials | None = None,
        key_rate: float = KEY_RATE,
        key_burst: float = KEY_BURST,
    ) -> None:
        self.team = check_team_name(team)
        self._agent_id = check_agent_id(agent_id)
        self._own_chunk = str(agent_id)
        self._lock = threading.Lock()
        self._inbox = _Inbox(max_queue)
        self._peers: set[int] = set()
        self._closed = False
        self._arrived = threading.Event()  # set by the callbacks: `wait` sleeps until something happens
        self._awaited: set[int] | None = None  # `wait(senders=...)`: the senders not heard from yet
        self._queued_from: set[int] = set()  # senders with messages in the inbox (since the last `receive`)
        self.oversized = 0
        self.gate = gate
        self.peer_ttl_s = peer_ttl_s
        self._token_since: dict[int, float] = {}
        self._active_since: float | None = None
        self._last_publish = -math.inf
        self._key_rate, self._key_burst = float(key_rate), float(key_burst)
        self._buckets: dict[str, list[float]] = {}  # key expression -> [tokens, last refill time]
        self.rate_limited = 0
        base = _base_config(listen_endpoint, connect_endpoints, multicast, lease_ms, mode, config_file, credentials)
        peer_mode = json.loads(base.get_json("mode")) in (None, "peer")
        if listen_endpoint is not None and peer_mode and _team_zids(base, credentials, self.team) is not None:
            # under the team's rules a member that listens opens two sessions: one that only accepts links (it
            # knows every peer by the user name it authenticated with) and receives, one that only dials and sends
            roles = ["receive", "send"]
        else:
            roles = ["both"]
        self._sessions: list[zenoh.Session] = []
        self._entities: list[Any] = []
        self._token: Any = None
        try:
            for role in roles:
                conf = zenoh_config(
                    listen_endpoint,
                    connect_endpoints,
                    multicast,
                    lease_ms,
                    mode=mode,
                    config_file=config_file,
                    credentials=credentials,
                    team=self.team,
                    role=role,
                )
                self._sessions.append(zenoh.open(conf))
        except zenoh.ZError as exc:
            self.close()
            raise TransportError(
                f"cannot open a Zenoh session listening on {listen_endpoint!r}: {exc} "
                f"(is the port in use? pick free ones with free_loopback_ports)"
            ) from None
        self._rx, self._tx = self._sessions[0], self._sessions[-1]
        congestion = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        try:
            self._pub_round = self._tx.declare_publisher(
                round_key(team, agent_id),
                express=True,  # one small message per round: send at once rather than batch
                congestion_control=congestion,
                priority=zenoh.Priority.INTERACTIVE_HIGH,
            )
            self._pub_pose = self._tx.declare_publisher(
                pose_key(team, agent_id), express=True, congestion_control=congestion
            )
            self._entities += [self._pub_round, self._pub_pose]
            for key in (round_key(team, "*"), pose_key(team, "*")):
                self._entities.append(self._rx.declare_subscriber(key, self._on_message))
            self._entities.append(
                self._rx.liveliness().declare_subscriber(alive_key(team, "*"), self._on_alive, history=True)
            )
            if announce:
                self.announce()
        except Exception:
            self.close()
            raise

    @property
    def agent_id(self) -> int:
        return self._agent_id

    def announce(self) -> None:
        """Declare this node's liveliness token (peers see it join); idempotent. A node that must first load its
        kernels announces itself once ready, so that its token is not up long without its traffic."""
        if self._token is None and not self._closed:
            self._token = self._tx.liveliness().declare_token(alive_key(self.team, self._agent_id))
            self._entities.append(self._token)

    @property
    def overflowed(self) -> int:
        """Returns how many received messages were lost to a full buffer."""
        with self._lock:
            return self._inbox.overflowed

    # -- Zenoh threads -----------------------------------------------------------------------------------------

    def _on_message(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        parts = key.split("/")
        if len(parts) == 5 and parts[3] == self._own_chunk:
            return
        channel = int(parts[3]) if len(parts) == 5 and parts[3].isdecimal() else -1
        now = time.monotonic()
        with self._lock:
            if self._closed:
                return
            if channel < 0:  # a put on a wildcard key expression (agent/*/round): bound to no sender
                if self.gate is not None:
                    self.gate.reject(Drop.WRONG_CHANNEL)
                return
            bucket = self._buckets.get(key) if self._key_rate != math.inf else [2.0, now]
            if bucket is None:
                if len(self._buckets) > 4096:  # bounded: a flood over fresh key expressions resets the table
                    self._buckets.clear()
                bucket = self._buckets[key] = [self._key_burst, now]
            bucket[0] = min(self._key_burst, bucket[0] + (now - bucket[1]) * self._key_rate)
            bucket[1] = now
            if bucket[0] < 1.0:
                self.rate_limited += 1
                if self.gate is not None:
                    self.gate.reject(Drop.RATE_LIMITED)
                return
            bucket[0] -= 1.0
            payload = sample.payload
            if len(payload) > MAX_PAYLOAD_BYTES:
                self.oversized += 1
                if self.gate is not None:
                    self.gate.reject(Drop.BAD_LENGTH)
                return
            data = payload.to_bytes()
            if self.gate is not None and not self.gate.admit(data, channel):
                return
            self._inbox.put(data, channel)
            self._queued_from.add(channel)
            awaited = self._awaited
            if awaited is not None:  # wake the waiting node only once every sender it waits for was heard
                awaited.discard(channel)
                if awaited:
                    return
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
                self._token_since[peer] = time.monotonic()
            else:
                self._peers.discard(peer)
        self._arrived.set()

    # -- Transport ---------------------------------------------------------------------------------------------

    def _put(self, publisher: zenoh.Publisher, data: bytes) -> None:
        if self._closed:
            return
        self._last_publish = time.monotonic()
        if self._active_since is None:
            self._active_since = self._last_publish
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
            self._queued_from.clear()
            return self._inbox.drain()

    def alive_peers(self) -> set[int]:
        with self._lock:
            if self.peer_ttl_s is None or self._active_since is None:
                return set(self._peers)
            heard = self.gate.last_heard if self.gate is not None else {}
            # "now" is the latest sign of life of this node (its last publish) or of any peer: a node starved of
            # CPU, which neither sends nor hears, does not see its peers expire
            ref = max(self._last_publish, max(heard.values(), default=-math.inf))
            since = self._active_since
            return {p for p in self._peers
                    if ref - max(heard.get(p, -math.inf), self._token_since.get(p, -math.inf), since)
                    <= self.peer_ttl_s}  # fmt: skip

    def wait(self, timeout_s: float, senders: Collection[int] | None = None) -> None:
        """Blocks until a message arrived or a peer joined/left since the last `wait`, or timeout_s [s] passed.

        senders: wake only once a message from each of these agents arrived since the last `receive()` (or a
        peer joined or left): a node waiting for a round's messages then wakes once per round, not once per
        message (each wake-up costs a context switch and the GIL on 2 shared cores). Optional for transports:
        lets a node sleep instead of polling (`receive()` then drains what came).
        """
        if senders is not None:
            with self._lock:
                self._awaited = set(senders) - self._queued_from  # (what came since the last receive counts)
                if not self._awaited:
                    self._awaited = None
                    return
                self._arrived.clear()
        self._arrived.wait(max(0.0, timeout_s))
        self._arrived.clear()
        if senders is not None:
            with self._lock:
                self._awaited = None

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
        for session in getattr(self, "_sessions", []):
            with contextlib.suppress(Exception):
                session.close()

    def __enter__(self) -> ZenohTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
