"""Wire format of the per-robot runtime: compact, versioned, authenticated binary messages.

Two kinds of message travel between robot processes:

* ROUND, once per communication round (Algorithm 1, step 2): the sender's negotiated parameters
  θ = (Ψ, γ, v_l, ω_l), its leader-pose estimate (x, y, ψ_l), its predicted state x_0 at the next switch
  time t_0, the cycle index, the round index inside the cycle, the id of the agent whose values it holds
  (flood agreement; its own id otherwise), under the tracking step rule the running sums of the shares it
  has pushed this cycle of its team gradient y, of the upper triangle of its curvature q and of its push-sum
  weight v, and its degree this cycle (zeros under the other rules), and the ids of the neighbours it counted
  at the cycle's start (the same list in every ROUND of a cycle, under every step rule): a receiver counts the
  sender only if it is listed (`runtime.node`, docs/math.md §4).
* POSE, at a low rate: the sender's measured pose (x, y, ψ) and its applied input (v, ω), used for the
  communication-range graph and for recording.
* SWITCH, once per cycle right after the switch at t_0: the values the sender now executes (θ̄, the leader
  pose at t_0), its cost J_i at the cycle's last PI round, the cycle index and the waypoint index it used. The
  goal broadcaster and the recorder listen to it; nodes ignore it.
* GOAL, once per cycle from the goal broadcaster (the only central act): the waypoint index to steer to from
  the given cycle on, and whether the last waypoint has been reached.

Layout (little-endian, ``struct``, no padding)::

    header  <4s B B I I Q d>   magic b"FMPC", version, kind, team id, sender id, sequence, time [s]   30 B
    ROUND   <4d 3d 3d I H I    theta, leader pose, x_0, cycle index, round index, owner id,    214 B + 4 B n
             4d 10d d H H      pushed sums of y, of q's upper triangle (row-major) and of v, degree,
             nI>               the count n of listed neighbours, their ids (strictly ascending, not the sender)
    POSE    <3d 2d>            pose, inputs                                                           40 B
    SWITCH  <4d 3d d I I>      executed theta, leader pose at t_0, cost (may be NaN), cycle, waypoint 72 B
    GOAL    <I I B>            from-cycle index, waypoint index, reached flag (0/1)                    9 B
    trailer 16 B               HMAC-SHA256(team key, header + body), truncated to 16 bytes

A ROUND message listing n neighbours is 260 + 4 n bytes (`round_bytes`; at most `MAX_LISTED` of them), a POSE
message 86 bytes, a SWITCH message 118 bytes, a GOAL message 55 bytes. A receiver takes the length a ROUND
message must have from its count, before the tag is checked: a count above `MAX_LISTED` or one that does not
fit the length is BAD_LENGTH, a list not strictly ascending or holding the sender BAD_NEIGHBOURS.

Two ways to authenticate, told apart by the version byte:

* **team key** (version 8, the layout above): one tag under one key every member holds. Any key holder can
  sign as any member; used where all members share one process anyway (`launch --transport inproc`, tests).
* **per-member keys** (version 9): the same header and bodies, then one 16-byte tag *per receiving member*::

      trailer 16 B × (M − 1)     for each member r ≠ sender, in ascending id order:
                                 HMAC-SHA256(k_{sender,r}, header + body), truncated to 16 bytes

  M is the number of members (the robots and the goal broadcaster), k_{a,b} = HMAC-SHA256(team secret,
  "fmpc-pair:" + u32 min(a, b) + u32 max(a, b)) the key that only members a and b hold (`MemberKeys`;
  the team secret itself stays with the launcher). A receiver checks its own tag under the key it shares with
  the claimed sender: a member cannot sign as another one (it lacks their pair key with the receiver), so the
  sender id is bound to its keys. With 7 robots and the broadcaster a ROUND message listing 6 neighbours is
  30 + 214 + 6 × 4 + 7 × 16 = 380 bytes.
  A receiver also accepts GOAL only from the goal broadcaster's id (`Decoder(goal_sender=...)`).

Why a 16-byte tag: HMAC-SHA256 truncated to 128 bits is the standard HMAC-SHA-256-128 (RFC 4868; RFC 2104
sec. 5 and NIST SP 800-107 allow truncation down to half the hash length). An online forger gets one guess
per message it sends, so the forgery probability 2⁻¹²⁸ per message is far beyond reach, while the truncation
saves 16 bytes of the message every robot sends every round (276 + 4 n bytes at full length).

`Decoder.decode` never raises: every input yields either a message or a `Drop` reason, and the decoder's
state (the per-sender replay window) changes only for a message that is authentic and valid.
A decoder that trusts its member's `Gate` (`Decoder.trust`) does not compute again the tag of bytes that gate
admitted (it checked them under the same team, keys and goal sender); it checks everything else in full.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import itertools
import math
import re
import struct
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

MAGIC = b"FMPC"
VERSION = 8  # 8: ROUND lists the sender's neighbours of the cycle (6: the pushed sums); team-key authentication
#: Version byte of messages under per-member keys (one tag per receiving member, see the module docstring).
MEMBER_VERSION = 9
#: Most members (robots plus the goal broadcaster) a team under per-member keys may have: every message carries
#: a 16-byte tag per member, so 64 members make a ROUND message listing 63 neighbours 1,504 bytes.
MAX_MEMBERS = 64
#: Most neighbours a ROUND message lists (4 bytes each): a robot of the per-robot runtime has at most this many.
MAX_LISTED = 1024
#: Length of the HMAC-SHA256 tag carried in the trailer (truncated, see the module docstring).
MAC_BYTES = 16
#: Shortest accepted team key: 128 bits, the tag's security level.
MIN_KEY_BYTES = 16

_HEADER = struct.Struct("<4sBBIIQd")
_ROUND_BODY = struct.Struct("<4d3d3dIHI4d10ddHH")  # then the count's u32 ids
_LISTED = struct.Struct("<I")
_POSE_BODY = struct.Struct("<3d2d")
_SWITCH_BODY = struct.Struct("<4d3ddII")
_GOAL_BODY = struct.Struct("<IIB")

HEADER_BYTES = _HEADER.size
#: A ROUND message that lists no neighbour, under a team key (each listed neighbour adds `_LISTED.size` bytes).
ROUND_BYTES = _HEADER.size + _ROUND_BODY.size + MAC_BYTES
POSE_BYTES = _HEADER.size + _POSE_BODY.size + MAC_BYTES
SWITCH_BYTES = _HEADER.size + _SWITCH_BODY.size + MAC_BYTES
GOAL_BYTES = _HEADER.size + _GOAL_BODY.size + MAC_BYTES
#: The longest valid message: a ROUND listing MAX_LISTED neighbours under per-member keys of MAX_MEMBERS members.
MAX_MESSAGE_BYTES = _HEADER.size + _ROUND_BODY.size + _LISTED.size * MAX_LISTED + MAC_BYTES * (MAX_MEMBERS - 1)


def round_bytes(listed: int, members: int | None = None) -> int:
    """Length [bytes] of a ROUND message listing `listed` neighbours: under a team key (members None), or under
    per-member keys of a team of `members` members (one tag per receiver)."""
    tags = MAC_BYTES if members is None else MAC_BYTES * (members - 1)
    return _HEADER.size + _ROUND_BODY.size + _LISTED.size * listed + tags


_U16 = 0xFFFF
_U32 = 0xFFFF_FFFF
_U64 = 0xFFFF_FFFF_FFFF_FFFF

_TEAM_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")


class Kind(enum.IntEnum):
    """Message kind carried in the header byte after the version."""

    ROUND = 1
    POSE = 2
    SWITCH = 3
    GOAL = 4


class Drop(enum.StrEnum):
    """Why `Decoder.decode` rejected a byte string (values are the names used in logs and counters)."""

    BAD_LENGTH = "bad_length"  # not a byte string, or its length does not fit the header's kind
    BAD_MAGIC = "bad_magic"
    BAD_VERSION = "bad_version"
    BAD_KIND = "bad_kind"  # a kind byte this version does not know
    WRONG_TEAM = "wrong_team"
    BAD_MAC = "bad_mac"
    NON_FINITE = "non_finite"
    OUT_OF_RANGE = "out_of_range"
    STALE = "stale"  # older than max_age_s, or further than max_future_s ahead of the receiver's clock
    REPLAY = "replay"  # sequence not above the last accepted one from that sender (per kind)
    UNKNOWN_SENDER = "unknown_sender"  # per-member keys: the sender is not a member (or is the receiver itself)
    BAD_NEIGHBOURS = "bad_neighbours"  # a ROUND's neighbour list not strictly ascending, or holding the sender
    NOT_BROADCASTER = "not_broadcaster"  # a GOAL message from anyone but the goal broadcaster
    WRONG_CHANNEL = "wrong_channel"  # the sender id differs from the one of the key expression it came on
    RATE_LIMITED = "rate_limited"  # dropped unchecked: its key expression sent more than the transport's limit


def check_team_name(team: str) -> str:
    """Returns `team` unchanged if it is usable in Zenoh key expressions and the team hash; else ValueError."""
    if not isinstance(team, str) or _TEAM_NAME.fullmatch(team) is None:
        raise ValueError(f"team name {team!r} is invalid: use 1-64 characters from A-Z a-z 0-9 _ -")
    return team


def team_id(team: str | int) -> int:
    """Returns the u32 team id of the header: `team` itself if an int, else the first 4 bytes of SHA-256 of the name.

    Different teams that share a key are kept apart by this id; it is not a secret (the key is).
    """
    if isinstance(team, bool) or not isinstance(team, int | str):
        raise ValueError(f"team must be a name (str) or a u32 id (int), got {type(team).__name__}")
    if isinstance(team, int):
        if not 0 <= team <= _U32:
            raise ValueError(f"team id {team} is out of range: use 0 <= team <= {_U32}")
        return team
    digest = hashlib.sha256(b"fmpc-team:" + check_team_name(team).encode()).digest()
    return int.from_bytes(digest[:4], "little")


def check_key(key: bytes) -> bytes:
    """Returns `key` as bytes if it is a usable team key (at least MIN_KEY_BYTES bytes); else ValueError."""
    if not isinstance(key, bytes | bytearray):
        raise ValueError(f"team key must be bytes, got {type(key).__name__}; load it with formation_mpc.runtime.keys")
    if len(key) < MIN_KEY_BYTES:
        raise ValueError(
            f"team key is {len(key)} bytes, need at least {MIN_KEY_BYTES}; generate one with keys.generate_key(path)"
        )
    return bytes(key)


def _floats(name: str, values: object, n: int) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in values)  # type: ignore[attr-defined]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be {n} numbers: {exc}") from None
    if len(out) != n:
        raise ValueError(f"{name} must have {n} entries, got {len(out)}")
    return out


def _uint(name: str, value: object, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= hi:
        raise ValueError(f"{name} must be an integer in [0, {hi}], got {value!r}")
    return value


def _check_header(msg: Any) -> None:
    """Validate and normalize the header fields every message kind shares (team, sender, sequence, time)."""
    _set = object.__setattr__
    _set(msg, "team_id", _uint("team_id", msg.team_id, _U32))
    _set(msg, "sender", _uint("sender", msg.sender, _U32))
    _set(msg, "seq", _uint("seq", msg.seq, _U64))
    _set(msg, "time", _floats("time", (msg.time,), 1)[0])


@dataclass(frozen=True, slots=True)
class RoundMessage:
    """One communication round of one agent (Algorithm 1, step 2).

    team_id: u32 (see `team_id`); sender: agent id, u32; seq: u64, strictly increasing per sender;
    time: send time [s] on the team's shared clock;
    theta: (Ψ [rad], γ [-], v_l [m/s], ω_l [rad/s]); leader_pose: (x [m], y [m], ψ_l [rad]), world frame;
    x0: the sender's predicted pose (x [m], y [m], ψ [rad]) at the next switch time t_0;
    cycle: execution-cycle index, u32; round_index: round inside the cycle, u16; owner: id of the agent whose
    values θ and leader_pose are (flood agreement rounds), u32; -1 (the default) stands for the sender;
    pushed_y, pushed_q, pushed_v: the running sums of the shares the sender has pushed this cycle of its team
    gradient y (4,), of the upper triangle of its curvature q (10,, row-major: q00 q01 q02 q03 q11 ... q33) and
    of its push-sum weight v (`mpc.AgentMPC.outgoing`); degree: its number of neighbours this cycle, u16 (the
    tracking step rule; zeros otherwise); neighbours: the ids of the neighbours it counted at the cycle's start,
    u32 each, strictly ascending, without the sender, at most MAX_LISTED (the same in every round of a cycle).

    Sequences of numbers are stored as tuples of Python floats (so messages compare and hash by value).
    Non-finite floats are representable on purpose: a sender never crashes on encoding them, receivers drop them.
    """

    team_id: int
    sender: int
    seq: int
    time: float
    theta: tuple[float, float, float, float]
    leader_pose: tuple[float, float, float]
    x0: tuple[float, float, float]
    cycle: int
    round_index: int
    owner: int = -1  #: -1: the sender
    pushed_y: tuple[float, ...] = (0.0,) * 4
    pushed_q: tuple[float, ...] = (0.0,) * 10
    pushed_v: float = 0.0
    degree: int = 0
    neighbours: tuple[int, ...] = ()
    kind: ClassVar[Kind] = Kind.ROUND

    def __post_init__(self) -> None:
        _check_header(self)
        _set = object.__setattr__
        _set(self, "theta", _floats("theta", self.theta, 4))
        _set(self, "leader_pose", _floats("leader_pose", self.leader_pose, 3))
        _set(self, "x0", _floats("x0", self.x0, 3))
        _set(self, "pushed_y", _floats("pushed_y", self.pushed_y, 4))
        _set(self, "pushed_q", _floats("pushed_q", self.pushed_q, 10))
        _set(self, "pushed_v", _floats("pushed_v", (self.pushed_v,), 1)[0])
        _set(self, "cycle", _uint("cycle", self.cycle, _U32))
        _set(self, "round_index", _uint("round_index", self.round_index, _U16))
        _set(self, "owner", self.sender if self.owner == -1 else _uint("owner", self.owner, _U32))
        _set(self, "degree", _uint("degree", self.degree, _U16))
        _set(self, "neighbours", _listed(self.neighbours, self.sender))


def _listed(ids: Any, sender: int) -> tuple[int, ...]:
    """A ROUND message's neighbour list as a tuple of u32 ids: strictly ascending, without the sender, at most
    MAX_LISTED; else ValueError."""
    try:
        out = tuple(ids)
    except TypeError:
        raise ValueError(f"neighbours must be a sequence of agent ids, got {ids!r}") from None
    if len(out) > MAX_LISTED:
        raise ValueError(f"neighbours lists {len(out)} ids, at most {MAX_LISTED} fit a ROUND message")
    out = tuple(_uint("neighbour id", j, _U32) for j in out)
    if not _ascending_without(out, sender):
        raise ValueError(f"neighbours must be strictly ascending ids other than the sender {sender}, got {list(out)}")
    return out


def _ascending_without(ids: tuple[int, ...], sender: int) -> bool:
    """True if `ids` is strictly ascending and does not hold `sender`."""
    return sender not in ids and all(a < b for a, b in itertools.pairwise(ids))


@dataclass(frozen=True, slots=True)
class PoseMessage:
    """Low-rate pose broadcast of one agent.

    team_id, sender, seq, time: as in `RoundMessage`;
    pose: (x [m], y [m], ψ [rad]), world frame; inputs: applied (v [m/s], ω [rad/s]).
    """

    team_id: int
    sender: int
    seq: int
    time: float
    pose: tuple[float, float, float]
    inputs: tuple[float, float]
    kind: ClassVar[Kind] = Kind.POSE

    def __post_init__(self) -> None:
        _check_header(self)
        _set = object.__setattr__
        _set(self, "pose", _floats("pose", self.pose, 3))
        _set(self, "inputs", _floats("inputs", self.inputs, 2))


@dataclass(frozen=True, slots=True)
class SwitchMessage:
    """What one agent executes from a switch on (sent once per cycle, right after the switch at t_0).

    team_id, sender, seq, time: as in `RoundMessage` (time = t_0 [s]); theta: the executed (Ψ, γ, v_l, ω_l);
    leader_pose: the executed leader pose (x [m], y [m], ψ_l [rad]) at t_0; cost: the sender's J_i at the cycle's
    last PI round (NaN if none ran); cycle: index of the cycle that ended; waypoint: the waypoint index it used.
    """

    team_id: int
    sender: int
    seq: int
    time: float
    theta: tuple[float, float, float, float]
    leader_pose: tuple[float, float, float]
    cost: float
    cycle: int
    waypoint: int
    kind: ClassVar[Kind] = Kind.SWITCH

    def __post_init__(self) -> None:
        _check_header(self)
        _set = object.__setattr__
        _set(self, "theta", _floats("theta", self.theta, 4))
        _set(self, "leader_pose", _floats("leader_pose", self.leader_pose, 3))
        _set(self, "cost", _floats("cost", (self.cost,), 1)[0])
        _set(self, "cycle", _uint("cycle", self.cycle, _U32))
        _set(self, "waypoint", _uint("waypoint", self.waypoint, _U32))


@dataclass(frozen=True, slots=True)
class GoalMessage:
    """The goal broadcast: steer to waypoint `waypoint` from cycle `cycle` on; `reached`: the last one was reached.

    team_id, sender, seq, time: as in `RoundMessage` (the sender is the broadcaster's id).
    """

    team_id: int
    sender: int
    seq: int
    time: float
    cycle: int
    waypoint: int
    reached: bool
    kind: ClassVar[Kind] = Kind.GOAL

    def __post_init__(self) -> None:
        _check_header(self)
        _set = object.__setattr__
        _set(self, "cycle", _uint("cycle", self.cycle, _U32))
        _set(self, "waypoint", _uint("waypoint", self.waypoint, _U32))
        if not isinstance(self.reached, bool):
            raise ValueError(f"reached must be a bool, got {self.reached!r}")


Message = RoundMessage | PoseMessage | SwitchMessage | GoalMessage
_FIELD_NAMES: dict[type, tuple[str, ...]] = {
    cls: tuple(f.name for f in fields(cls)) for cls in (RoundMessage, PoseMessage, SwitchMessage, GoalMessage)
}


_IPAD = bytes(b ^ 0x36 for b in range(256))
_OPAD = bytes(b ^ 0x5C for b in range(256))
#: key → SHA-256 states after its inner and outer padded key block (RFC 2104), so a tag costs the message's
#: blocks and one outer block, not two more blocks and OpenSSL's per-call setup (`hmac.digest` took twice as long).
_PADS: dict[bytes, tuple[Any, Any]] = {}
_MAX_PADS = 1024


def _pads(key: bytes) -> tuple[Any, Any]:
    block = (hashlib.sha256(key).digest() if len(key) > 64 else key).ljust(64, b"\0")
    pads = (hashlib.sha256(block.translate(_IPAD)), hashlib.sha256(block.translate(_OPAD)))
    if len(_PADS) >= _MAX_PADS:
        _PADS.clear()
    _PADS[key] = pads
    return pads


def _mac(key: bytes, signed: bytes) -> bytes:
    """HMAC-SHA256(key, signed) truncated to MAC_BYTES (the RFC 2104 construction from cached key states)."""
    pads = _PADS.get(key) or _pads(key)
    inner = pads[0].copy()
    inner.update(signed)
    outer = pads[1].copy()
    outer.update(inner.digest())
    return outer.digest()[:MAC_BYTES]


def _unpacked(cls: type, *values: Any) -> Any:
    """An instance of the message class `cls` from wire values, without `__post_init__`'s checks.

    For the decoder only: struct has already bounded every integer to its field's width and every float is a
    float, and the decoder checks finiteness and ranges itself, so re-validating would only cost time (it was
    most of a decode).
    """
    msg: Any = object.__new__(cls)
    for name, value in zip(_FIELD_NAMES[cls], values, strict=True):
        object.__setattr__(msg, name, value)
    return msg


def _header(kind: Kind, msg: Message, key: bytes | MemberKeys) -> bytes:
    version = MEMBER_VERSION if isinstance(key, MemberKeys) else VERSION
    return _HEADER.pack(MAGIC, version, int(kind), msg.team_id, msg.sender, msg.seq, msg.time)


def _seal(msg: Message, signed: bytes, key: bytes | MemberKeys) -> bytes:
    """`signed` (header + body) followed by its tag(s): one under the team key, or one per receiving member."""
    if not isinstance(key, MemberKeys):
        return signed + _mac(check_key(key), signed)
    if msg.sender != key.me:
        raise ValueError(f"member {key.me} cannot sign as {msg.sender}: its keys sign its own messages only")
    return signed + b"".join(_mac(key.pairs[r], signed) for r in key.receivers)


@dataclass(frozen=True, eq=False)
class MemberKeys:
    """One member's keys under per-member authentication: `me`, the sorted `members` (robots and the goal
    broadcaster), and `pairs[j]` = k_{me,j}, the key shared with member j only (see the module docstring).

    Make them with `MemberKeys.derive(secret, me, members)` (the launcher, which alone holds the secret);
    `formation_mpc.runtime.keys` writes and reads them as a member's key file.
    """

    me: int
    members: tuple[int, ...]
    pairs: dict[int, bytes]

    def __post_init__(self) -> None:
        members = tuple(sorted({_uint("member", m, _U32) for m in self.members}))
        if len(members) != len(self.members):
            raise ValueError("members must be distinct ids")
        if not 2 <= len(members) <= MAX_MEMBERS:
            raise ValueError(f"a team has 2..{MAX_MEMBERS} members under per-member keys, got {len(members)}")
        if self.me not in members:
            raise ValueError(f"member {self.me} is not in members {list(members)}")
        if set(self.pairs) != set(members) - {self.me}:
            raise ValueError("pairs must hold one key per other member")
        for k in self.pairs.values():
            check_key(k)
        object.__setattr__(self, "members", members)
        object.__setattr__(self, "receivers", tuple(m for m in members if m != self.me))
        index = members.index(self.me)
        # the slot of this member's tag in a message from sender s: its index among the members without s
        object.__setattr__(self, "slot", {s: index - (1 if s < self.me else 0) for s in members if s != self.me})

    receivers: tuple[int, ...] = field(init=False, repr=False)
    slot: dict[int, int] = field(init=False, repr=False)

    @classmethod
    def derive(cls, secret: bytes, me: int, members: Iterable[int]) -> MemberKeys:
        """The keys of member `me` from the team secret (>= MIN_KEY_BYTES bytes)."""
        secret = check_key(secret)
        ids = tuple(sorted(set(members)))
        return cls(me, ids, {j: pair_key(secret, me, j) for j in ids if j != me})

    @property
    def trailer_bytes(self) -> int:
        """Length of the tags of one message: 16 bytes per receiving member."""
        return MAC_BYTES * (len(self.members) - 1)


def pair_key(secret: bytes, a: int, b: int) -> bytes:
    """k_{a,b} = HMAC-SHA256(secret, "fmpc-pair:" + u32 min + u32 max): the key members a and b share."""
    lo, hi = sorted((_uint("member", a, _U32), _uint("member", b, _U32)))
    return hmac.digest(check_key(secret), b"fmpc-pair:" + struct.pack("<II", lo, hi), "sha256")


def encode_round(msg: RoundMessage, key: bytes | MemberKeys) -> bytes:
    """Returns the wire form of `msg` (`round_bytes` long), authenticated under `key`."""
    if not isinstance(msg, RoundMessage):
        raise ValueError(f"encode_round needs a RoundMessage, got {type(msg).__name__}")
    ids = msg.neighbours
    body = (*msg.theta, *msg.leader_pose, *msg.x0, msg.cycle, msg.round_index, msg.owner, *msg.pushed_y,
            *msg.pushed_q, msg.pushed_v, msg.degree, len(ids))  # fmt: skip
    signed = _header(Kind.ROUND, msg, key) + _ROUND_BODY.pack(*body) + struct.pack(f"<{len(ids)}I", *ids)
    return _seal(msg, signed, key)


def encode_pose(msg: PoseMessage, key: bytes | MemberKeys) -> bytes:
    """Returns the wire form of `msg` (POSE_BYTES long under a team key), authenticated under `key`."""
    if not isinstance(msg, PoseMessage):
        raise ValueError(f"encode_pose needs a PoseMessage, got {type(msg).__name__}")
    signed = _header(Kind.POSE, msg, key) + _POSE_BODY.pack(*msg.pose, *msg.inputs)
    return _seal(msg, signed, key)


def encode_switch(msg: SwitchMessage, key: bytes | MemberKeys) -> bytes:
    """Returns the wire form of `msg` (SWITCH_BYTES long under a team key), authenticated under `key`."""
    if not isinstance(msg, SwitchMessage):
        raise ValueError(f"encode_switch needs a SwitchMessage, got {type(msg).__name__}")
    signed = _header(Kind.SWITCH, msg, key) + _SWITCH_BODY.pack(*msg.theta, *msg.leader_pose, msg.cost, msg.cycle,
                                                                msg.waypoint)  # fmt: skip
    return _seal(msg, signed, key)


def encode_goal(msg: GoalMessage, key: bytes | MemberKeys) -> bytes:
    """Returns the wire form of `msg` (GOAL_BYTES long under a team key), authenticated under `key`."""
    if not isinstance(msg, GoalMessage):
        raise ValueError(f"encode_goal needs a GoalMessage, got {type(msg).__name__}")
    signed = _header(Kind.GOAL, msg, key) + _GOAL_BODY.pack(msg.cycle, msg.waypoint, int(msg.reached))
    return _seal(msg, signed, key)


def encode(msg: Message, key: bytes | MemberKeys) -> bytes:
    """Returns the wire form of any message (dispatching to `encode_round`, `encode_pose`, ...)."""
    if isinstance(msg, RoundMessage):
        return encode_round(msg, key)
    if isinstance(msg, SwitchMessage):
        return encode_switch(msg, key)
    if isinstance(msg, GoalMessage):
        return encode_goal(msg, key)
    return encode_pose(msg, key)


class SequenceCounter:
    """Returns strictly increasing u64 sequence numbers for one sender.

    The default start is the wall clock in ns, so a restarted node continues above every sequence number it
    used before (it sends far fewer than 10⁹ messages per second) and its peers' replay windows accept it.
    """

    def __init__(self, start: int | None = None) -> None:
        self._next = _uint("start", time.time_ns() if start is None else start, _U64)

    def next(self) -> int:
        """Returns the next sequence number."""
        seq = self._next
        if seq > _U64:
            raise OverflowError("sequence numbers exhausted (u64)")
        self._next = seq + 1
        return seq


@dataclass(frozen=True, slots=True)
class Limits:
    """Plausibility bounds a decoded message must satisfy (else `Drop.OUT_OF_RANGE`).

    world_bound: |x|, |y| of every position [m]; gamma_min, gamma_max: the scale γ, gamma_min > 0;
    v_max: |v_l| and a pose's |v| [m/s]; omega_max: |ω_l| and a pose's |ω| [rad/s];
    angle_bound: |Ψ| and every |ψ| [rad] (angles need not be wrapped, but not huge).
    Defaults are loose sanity bounds; a node tightens them from its scenario.
    """

    world_bound: float = 1.0e4
    gamma_min: float = 1.0e-3
    gamma_max: float = 1.0e3
    v_max: float = 1.0e2
    omega_max: float = 1.0e2
    angle_bound: float = 1.0e4

    def __post_init__(self) -> None:
        for name in ("world_bound", "gamma_min", "gamma_max", "v_max", "omega_max", "angle_bound"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"Limits.{name} must be a finite number > 0, got {value!r}")
        if self.gamma_min >= self.gamma_max:
            raise ValueError(f"Limits.gamma_min ({self.gamma_min}) must be below gamma_max ({self.gamma_max})")


def _all_finite(values: tuple[float, ...]) -> bool:
    return all(map(math.isfinite, values))


def _theta_in_range(theta: tuple[float, ...], lim: Limits) -> bool:
    Psi, gamma, v_l, omega_l = theta
    return (
        abs(Psi) <= lim.angle_bound
        and lim.gamma_min <= gamma <= lim.gamma_max
        and abs(v_l) <= lim.v_max
        and abs(omega_l) <= lim.omega_max
    )


def _pose_in_range(pose: tuple[float, ...], lim: Limits) -> bool:
    return abs(pose[0]) <= lim.world_bound and abs(pose[1]) <= lim.world_bound and abs(pose[2]) <= lim.angle_bound


#: Length of header + body per kind (the tags follow); a ROUND's neighbour list adds 4 bytes per listed id.
_SIGNED = {
    Kind.ROUND: HEADER_BYTES + _ROUND_BODY.size,
    Kind.POSE: HEADER_BYTES + _POSE_BODY.size,
    Kind.SWITCH: HEADER_BYTES + _SWITCH_BODY.size,
    Kind.GOAL: HEADER_BYTES + _GOAL_BODY.size,
}
_KIND_OF = {int(k): k for k in Kind}


class _Authenticator:
    """The checks up to and including the tag, shared by `Gate` (receiving thread) and `Decoder`."""

    def __init__(self, team: str | int, key: bytes | MemberKeys, goal_sender: int | None) -> None:
        self.team_id = team_id(team)
        if isinstance(key, MemberKeys):
            self._member: MemberKeys | None = key
            self._key = b""
            self._version = MEMBER_VERSION
            trailer = key.trailer_bytes
        else:
            self._member = None
            self._key = check_key(key)
            self._version = VERSION
            trailer = MAC_BYTES
        self._trailer = trailer
        self.goal_sender = None if goal_sender is None else _uint("goal_sender", goal_sender, _U32)
        #: A gate's: the messages it admitted that its member's `Decoder` has not read yet (None: no decoder
        #: trusts this gate). Guarded by `_verified_lock` (the gate runs on a transport's receiving thread).
        self.verified: dict[bytes, None] | None = None
        self._verified_lock = threading.Lock()

    def same_checks(self, other: _Authenticator) -> bool:
        """True if `other` accepts exactly what this one accepts (the same team, key(s) and goal sender)."""
        return (
            self.team_id == other.team_id
            and self._version == other._version
            and self.goal_sender == other.goal_sender
            and hmac.compare_digest(self._key, other._key)
            and (self._member is other._member or _same_member_keys(self._member, other._member))
        )

    def check(self, buf: bytes, channel: int | None) -> tuple[Kind, int] | Drop:
        """(kind, sender) of an authentic message of this team, or the Drop reason; `channel`: the sender id of
        the key expression it arrived on (None: not known)."""
        if len(buf) < HEADER_BYTES + MAC_BYTES:
            return Drop.BAD_LENGTH
        magic, version, kind_byte, team, sender = _PREFIX.unpack_from(buf)
        if magic != MAGIC:
            return Drop.BAD_MAGIC
        if version != self._version:
            return Drop.BAD_VERSION
        kind = _KIND_OF.get(kind_byte)
        if kind is None:
            return Drop.BAD_KIND
        n = _SIGNED[kind]
        if kind is Kind.ROUND:  # the count of listed neighbours, the fixed body's last field, sets the length
            if len(buf) < n + self._trailer:
                return Drop.BAD_LENGTH
            listed = _COUNT.unpack_from(buf, n - _COUNT.size)[0]
            if listed > MAX_LISTED:
                return Drop.BAD_LENGTH
            n += _LISTED.size * listed
        if len(buf) != n + self._trailer:
            return Drop.BAD_LENGTH
        if team != self.team_id:
            return Drop.WRONG_TEAM
        if channel is not None and sender != channel:
            return Drop.WRONG_CHANNEL
        if kind is Kind.GOAL and self.goal_sender is not None and sender != self.goal_sender:
            return Drop.NOT_BROADCASTER
        member = self._member
        if member is None:
            ok = hmac.compare_digest(_mac(self._key, buf[:n]), buf[n:])
        else:
            slot = member.slot.get(sender)
            if slot is None:
                return Drop.UNKNOWN_SENDER
            at = n + MAC_BYTES * slot
            ok = hmac.compare_digest(_mac(member.pairs[sender], buf[:n]), buf[at : at + MAC_BYTES])
        return (kind, sender) if ok else Drop.BAD_MAC


_PREFIX = struct.Struct("<4sBBII")
_COUNT = struct.Struct("<H")

#: Most admitted messages a gate remembers for its decoder (the inbox keeps at most DEFAULT_MAX_QUEUE per
#: sender; what overflowed there is never read). Past it the oldest is forgotten and the decoder checks that
#: message's tag itself.
MAX_VERIFIED = 4096


def _same_member_keys(a: MemberKeys | None, b: MemberKeys | None) -> bool:
    if a is None or b is None:
        return False
    if a.me != b.me or a.members != b.members:
        return False
    return all(hmac.compare_digest(a.pairs[j], b.pairs[j]) for j in a.pairs)


#: Rejections per second at which a `Gate` reports a flood.
FLOOD_RATE = 200.0


class Gate:
    """The check a transport runs on its receiving thread before a message takes an inbox slot: the layout, the
    team, the sender bound to the key expression it came on, GOAL only from the goal broadcaster, and the tag
    (about 2 µs). Replays, staleness and value ranges are left to the `Decoder` that reads the inbox.

    `admit(data, channel)` is True for an authentic message (then `last_heard[sender]` is its arrival time);
    `rejected` counts the others per `Drop` reason (a transport adds its RATE_LIMITED drops). A flood: more than
    flood_rate rejections within one second; `floods` counts such seconds, `peak_rate` is the highest rate seen,
    and `on_flood(rate)` (if given) is called once when a flood begins (e.g. to print a warning).
    kinds: the kinds this receiver uses; others are dropped unchecked and counted in `ignored`, not as rejections
    (a recorder needs no ROUND).
    """

    def __init__(
        self,
        team: str | int,
        key: bytes | MemberKeys,
        *,
        goal_sender: int | None = None,
        kinds: Iterable[Kind] | None = None,
        flood_rate: float = FLOOD_RATE,
        on_flood: Any = None,
        clock: Any = time.monotonic,
    ) -> None:
        self._auth = _Authenticator(team, key, goal_sender)
        self._kinds = None if kinds is None else frozenset(int(k) for k in kinds)
        self.flood_rate = float(flood_rate)
        self.on_flood = on_flood
        self._clock = clock
        self.rejected: dict[Drop, int] = dict.fromkeys(Drop, 0)
        self.admitted = 0
        self.ignored = 0
        self.last_heard: dict[int, float] = {}
        self.floods = 0
        self.peak_rate = 0.0
        self._window_start = clock()
        self._window_count = 0
        self._flooding = False

    def reject(self, reason: Drop) -> None:
        """Count one rejection (also used by the transport for what it drops before `admit`)."""
        self.rejected[reason] += 1
        now = self._clock()
        if now - self._window_start >= 1.0:
            rate = self._window_count / (now - self._window_start)
            self._window_start, self._window_count = now, 0
            self._flooding = False
            self.peak_rate = max(self.peak_rate, rate)
        self._window_count += 1
        if self._window_count > self.flood_rate and not self._flooding:
            self._flooding = True
            self.floods += 1
            self.peak_rate = max(self.peak_rate, float(self._window_count))
            if self.on_flood is not None:
                self.on_flood(self._window_count)

    def admit(self, data: bytes, channel: int | None = None) -> bool:
        """True if `data` is an authentic message of the team (from `channel`'s sender if given)."""
        if self._kinds is not None and len(data) > 5 and data[5] not in self._kinds:
            self.ignored += 1
            return False
        got = self._auth.check(data, channel)
        if isinstance(got, Drop):
            self.reject(got)
            return False
        self.admitted += 1
        self.last_heard[got[1]] = self._clock()
        verified = self._auth.verified
        if verified is not None:  # its decoder reads this message without checking the tag again
            with self._auth._verified_lock:
                verified[data] = None
                if len(verified) > MAX_VERIFIED:
                    del verified[next(iter(verified))]
        return True

    def total_rejected(self) -> int:
        """All rejections so far."""
        return sum(self.rejected.values())

    def report(self) -> dict[str, Any]:
        """The counters as a JSON-able dict: rejected per reason (non-zero only), admitted, floods, peak rate."""
        span = self._clock() - self._window_start
        current = self._window_count / span if span >= 1.0 else float(self._window_count)
        return {
            "rejected": {str(k): v for k, v in self.rejected.items() if v},
            "admitted": self.admitted,
            "ignored": self.ignored,
            "floods": self.floods,
            "peak_rejected_per_s": round(max(self.peak_rate, current), 1),
        }


class Decoder:
    """Authenticates, validates and de-duplicates the messages of one team; never raises in `decode`.

    team: the team name or u32 id; key: the team key (>= MIN_KEY_BYTES bytes) or this member's `MemberKeys`;
    max_age_s: largest accepted age `now − msg.time` [s]; limits: plausibility bounds (default `Limits()`);
    max_future_s: largest accepted lead `msg.time − now` [s] (clock skew), default max_age_s;
    goal_sender: accept GOAL messages only from this id (None: from anyone who authenticates).

    `drops` counts rejections per `Drop` reason, `accepted` the messages returned.
    """

    def __init__(
        self,
        team: str | int,
        key: bytes | MemberKeys,
        max_age_s: float,
        limits: Limits | None = None,
        *,
        max_future_s: float | None = None,
        goal_sender: int | None = None,
    ) -> None:
        self._auth = _Authenticator(team, key, goal_sender)
        self.team_id = self._auth.team_id
        if not (isinstance(max_age_s, int | float) and math.isfinite(max_age_s) and max_age_s > 0):
            raise ValueError(f"max_age_s must be a finite number of seconds > 0, got {max_age_s!r}")
        self.max_age_s = float(max_age_s)
        future = self.max_age_s if max_future_s is None else max_future_s
        if not (isinstance(future, int | float) and math.isfinite(future) and future >= 0):
            raise ValueError(f"max_future_s must be a finite number of seconds >= 0, got {max_future_s!r}")
        self.max_future_s = float(future)
        self.limits = Limits() if limits is None else limits
        self.drops: dict[Drop, int] = dict.fromkeys(Drop, 0)
        self.accepted = 0
        self._last_seq: dict[tuple[int, Kind], int] = {}
        self._trusted: _Authenticator | None = None  # the gate whose admitted messages need no tag check

    def can_trust(self, gate: Gate) -> bool:
        """True if `gate` runs this decoder's tag checks: the same team, key(s) and goal sender."""
        return self._auth.same_checks(gate._auth)

    def trust(self, gate: Gate) -> None:
        """Reads the messages `gate` admitted without checking their tags again: the gate has checked these very
        bytes under the same team, key(s) and goal sender (ValueError otherwise), so each message's tag is
        computed once per receiver. Anything else (not through that gate, or forgotten by it) is checked here
        in full; replays, staleness and value ranges are checked here for every message."""
        if not self.can_trust(gate):
            raise ValueError("this gate checks under another team, key or goal sender than the decoder")
        if gate._auth.verified is None:
            gate._auth.verified = {}
        self._trusted = gate._auth

    def last_sequence(self, sender: int, kind: Kind) -> int | None:
        """Returns the last accepted sequence number from `sender` for `kind`, or None if none yet."""
        return self._last_seq.get((sender, kind))

    def forget(self, sender: int) -> None:
        """Clears the replay window of `sender` (e.g. when liveliness reports it left).

        Safe against replays of its old messages as long as they are older than max_age_s: those are stale.
        """
        for kind in Kind:
            self._last_seq.pop((sender, kind), None)

    def _drop(self, reason: Drop) -> Drop:
        self.drops[reason] += 1
        return reason

    def decode(self, data: object, now: float) -> Message | Drop:
        """Returns the decoded message, or the `Drop` reason (also counted in `drops`); never raises.

        data: the received bytes (bytes, bytearray or memoryview; anything else is BAD_LENGTH);
        now: the receiver's time [s] on the team's shared clock. The replay window of the sender is advanced
        only after the tag and every value check passed.
        """
        if not isinstance(data, bytes | bytearray | memoryview):
            return self._drop(Drop.BAD_LENGTH)
        buf = bytes(data)
        trusted = self._trusted
        if trusted is not None and trusted.verified:
            with trusted._verified_lock:
                admitted = trusted.verified.pop(buf, 0) is None
        else:
            admitted = False
        if admitted:  # the trusted gate admitted these bytes: the checks of `check` passed
            _, _, kind_byte, team, sender, seq, t = _HEADER.unpack_from(buf)
            kind = _KIND_OF[kind_byte]
        else:
            got = self._auth.check(buf, None)
            if isinstance(got, Drop):
                return self._drop(got)
            kind, sender = got
            _, _, _, team, _, seq, t = _HEADER.unpack_from(buf)

        lim = self.limits
        msg: Message
        if kind is Kind.ROUND:
            v = _ROUND_BODY.unpack_from(buf, HEADER_BYTES)
            theta, leader, x0 = v[0:4], v[4:7], v[7:10]
            if not (math.isfinite(t) and _all_finite(v[0:10]) and _all_finite(v[13:28])):
                return self._drop(Drop.NON_FINITE)
            if not (_theta_in_range(theta, lim) and _pose_in_range(leader, lim) and _pose_in_range(x0, lim)):
                return self._drop(Drop.OUT_OF_RANGE)
            if v[27] < 0.0:  # a running sum of positive push-sum weights
                return self._drop(Drop.OUT_OF_RANGE)
            ids = struct.unpack_from(f"<{v[29]}I", buf, HEADER_BYTES + _ROUND_BODY.size)  # the length fits (check)
            if not _ascending_without(ids, sender):
                return self._drop(Drop.BAD_NEIGHBOURS)
            msg = _unpacked(RoundMessage, team, sender, seq, t, theta, leader, x0, v[10], v[11], v[12], v[13:17],
                            v[17:27], v[27], v[28], ids)  # fmt: skip
        elif kind is Kind.POSE:
            v = _POSE_BODY.unpack_from(buf, HEADER_BYTES)
            if not (math.isfinite(t) and _all_finite(v)):
                return self._drop(Drop.NON_FINITE)
            if not (_pose_in_range(v[0:3], lim) and abs(v[3]) <= lim.v_max and abs(v[4]) <= lim.omega_max):
                return self._drop(Drop.OUT_OF_RANGE)
            msg = _unpacked(PoseMessage, team, sender, seq, t, v[0:3], v[3:5])
        elif kind is Kind.SWITCH:
            v = _SWITCH_BODY.unpack_from(buf, HEADER_BYTES)
            # the cost may be NaN (no PI round ran) but not infinite
            if not (math.isfinite(t) and _all_finite(v[0:7]) and not math.isinf(v[7])):
                return self._drop(Drop.NON_FINITE)
            if not (_theta_in_range(v[0:4], lim) and _pose_in_range(v[4:7], lim)):
                return self._drop(Drop.OUT_OF_RANGE)
            msg = _unpacked(SwitchMessage, team, sender, seq, t, v[0:4], v[4:7], v[7], v[8], v[9])
        else:
            v = _GOAL_BODY.unpack_from(buf, HEADER_BYTES)
            if not math.isfinite(t):
                return self._drop(Drop.NON_FINITE)
            if v[2] > 1:
                return self._drop(Drop.OUT_OF_RANGE)
            msg = _unpacked(GoalMessage, team, sender, seq, t, v[0], v[1], bool(v[2]))

        if isinstance(now, bool) or not isinstance(now, int | float):
            return self._drop(Drop.STALE)
        age = now - t
        # Written as a negated range test so that a non-finite `now` also counts as stale.
        if not (-self.max_future_s <= age <= self.max_age_s):
            return self._drop(Drop.STALE)
        last = self._last_seq.get((sender, kind))
        if last is not None and seq <= last:
            return self._drop(Drop.REPLAY)
        self._last_seq[(sender, kind)] = seq
        self.accepted += 1
        return msg
