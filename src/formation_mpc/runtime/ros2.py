"""ROS 2 interface of a robot node, on the wire exactly as ROS 2's Zenoh middleware (``rmw_zenoh``) puts it.

A node started with ``--ros2`` takes its robot's pose from a ROS 2 topic and sends its velocity command on
another, so a ROS 2 robot running ``rmw_zenoh_cpp`` connects to it with no bridge; the team's own traffic
(ROUND, POSE, SWITCH, GOAL) stays on the team's authenticated ``fmpc/...`` keys and session.

What ``rmw_zenoh`` does, and so this module (its ``docs/design.md`` and ``liveliness_utils.cpp``):

* one ROS 2 context = one Zenoh session (peer mode; ROS 2 expects a Zenoh router at ``tcp/localhost:7447``
  for discovery, data then flows peer to peer);
* a topic's samples go on the key expression ``<domain>/<fully qualified topic, no leading slash>/<DDS type
  name>/<type hash>``, e.g. ``0/robot_1/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_9c45…``;
* payloads are CDR (little endian, with the 4-byte encapsulation header), each sample with an attachment:
  sequence number (int64 LE), source timestamp (int64 LE, ns since the epoch), then the publisher's GID as a
  length-prefixed 16-byte array;
* every node, publisher and subscription holds a liveliness token
  ``@ros2_lv/<domain>/<session zid>/<node id>/<entity id>/<NN|MP|MS>/<enclave>/<namespace>/<node name>
  [/<topic>/<type>/<hash>/<qos>]`` with ``/`` inside a field written ``%`` and ``%`` for an empty one; the
  entity's GID is the XXH3-128 hash of its token. ``ros2 node list`` / ``ros2 topic list`` / ``ros2 topic
  echo`` on rmw_zenoh read exactly these.

Type hashes (RIHS01, REP-2011) depend on the message definitions of a ROS 2 distribution: this module uses
those of **ROS 2 Jazzy** (`DISTRO`), as shipped by the ``rosbags`` library, which also does the CDR
serialization. Humble's rmw_zenoh has no type hashes and does not match these keys.

Topics of a node in namespace ``/robot_I`` (relative names, so they land in the namespace):

* ``odom`` (subscribed): ``nav_msgs/msg/Odometry``, or ``geometry_msgs/msg/PoseStamped``;
* ``cmd_vel`` (published): ``geometry_msgs/msg/Twist``, linear.x = v [m/s], angular.z = ω [rad/s];
* ``formation/status`` (published once per cycle): ``std_msgs/msg/Float64MultiArray``, data `STATUS_FIELDS`.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import re
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import xxhash
import zenoh
from numpy.typing import NDArray
from rosbags.typesys import Stores, get_typestore

from formation_mpc.errors import RunError, UsageError

#: The ROS 2 distribution whose message definitions (and so type hashes) are used.
DISTRO = "jazzy"
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TWIST = "geometry_msgs/msg/Twist"
FLOAT64_ARRAY = "std_msgs/msg/Float64MultiArray"
#: Pose message types a node accepts, by their CLI name.
POSE_TYPES = {"odometry": ODOMETRY, "pose-stamped": POSE_STAMPED}
#: The status message's data, in order (one dimension labelled with these names, comma-separated).
STATUS_FIELDS = ("cycle", "Psi", "gamma", "v_l", "omega_l", "leader_x", "leader_y", "leader_psi")
#: rmw_zenoh's router endpoint on the local host (what a ROS 2 session dials by default).
DEFAULT_ROUTER = "tcp/localhost:7447"
#: Where a ROS 2 session listens by default: any free port on loopback (rmw_zenoh: ``tcp/localhost:0``), so
#: that peers which learn of it through the router connect to it directly (a router does not relay between
#: peers).
DEFAULT_LISTEN = "tcp/127.0.0.1:0"
ADMIN_SPACE = "@ros2_lv"

_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


class RosNameError(UsageError):
    """A ROS 2 name (namespace, node or topic) is malformed; the message names it and the rule."""


def check_node_name(name: str) -> str:
    """Returns `name` if it is a valid ROS 2 node name (letters, digits, ``_``, not starting with a digit)."""
    if not isinstance(name, str) or not _TOKEN.fullmatch(name):
        raise RosNameError(f"ROS 2 node name {name!r} must be letters, digits and '_', not starting with a digit")
    return name


def check_namespace(ns: str) -> str:
    """Returns the absolute namespace `ns` (``/`` or ``/a/b``): tokens as in node names, no trailing slash."""
    if not isinstance(ns, str) or not ns.startswith("/"):
        raise RosNameError(f"--namespace {ns!r} must be absolute, e.g. '/robot_1' (or '/' for none)")
    if ns == "/":
        return ns
    if not all(_TOKEN.fullmatch(t) for t in ns[1:].split("/")):
        raise RosNameError(f"--namespace {ns!r}: each part must be letters, digits and '_' (e.g. '/robot_1')")
    return ns


def qualified_name(namespace: str, topic: str) -> str:
    """The fully qualified name of `topic` in `namespace` (relative names are put into the namespace)."""
    ns = check_namespace(namespace)
    if not isinstance(topic, str) or not topic:
        raise RosNameError(f"topic name {topic!r} must not be empty (e.g. 'odom')")
    path = topic if topic.startswith("/") else (ns.rstrip("/") + "/" + topic)
    if not all(_TOKEN.fullmatch(t) for t in path[1:].split("/")):
        raise RosNameError(f"topic name {topic!r}: each part must be letters, digits and '_' (e.g. 'cmd_vel')")
    return path


def mangle(name: str) -> str:
    """rmw_zenoh's name mangling for one key-expression chunk: each ``/`` becomes ``%``."""
    return name.replace("/", "%")


def dds_type_name(ros_type: str) -> str:
    """``pkg/msg/Name`` → the DDS type name ``pkg::msg::dds_::Name_`` (as in rmw_zenoh's keys)."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def type_hash(ros_type: str) -> str:
    """The RIHS01 type hash (REP-2011) of `ros_type` for `DISTRO`."""
    return str(TYPESTORE.hash_rihs01(ros_type))


def topic_key(domain: int, fq_topic: str, ros_type: str) -> str:
    """rmw_zenoh's data key expression ``<domain>/<topic without leading slash>/<type>/<hash>``."""
    return f"{check_domain(domain)}/{fq_topic.strip('/')}/{dds_type_name(ros_type)}/{type_hash(ros_type)}"


def check_domain(domain: object) -> int:
    """Returns `domain` if it is a ROS_DOMAIN_ID (integer 0..232)."""
    if isinstance(domain, bool) or not isinstance(domain, int) or not 0 <= domain <= 232:
        raise UsageError(f"--ros-domain must be an integer in [0, 232] (ROS_DOMAIN_ID), got {domain!r}")
    return domain


def resolve_domain(domain: int | None, environ: Any = None) -> int:
    """The ROS_DOMAIN_ID to use: `domain` if given, else the environment's ``ROS_DOMAIN_ID``, else 0."""
    if domain is not None:
        return check_domain(domain)
    env = (os.environ if environ is None else environ).get("ROS_DOMAIN_ID", "").strip()
    if not env:
        return 0
    if not env.isdecimal():
        raise UsageError(f"ROS_DOMAIN_ID={env!r} must be an integer in [0, 232] (or give --ros-domain)")
    return check_domain(int(env))


@dataclass(frozen=True)
class QoS:
    """The QoS settings a token carries. Defaults: rmw_zenoh's (reliable, volatile, keep last) with depth 10,
    rclpy's usual depth. Only the fields that differ from rmw_zenoh's defaults (depth 42) appear in the token."""

    reliability: int = 1  # rmw: 1 RELIABLE, 2 BEST_EFFORT
    durability: int = 2  # rmw: 1 TRANSIENT_LOCAL, 2 VOLATILE
    history: int = 1  # rmw: 1 KEEP_LAST, 2 KEEP_ALL
    depth: int = 10

    def keyexpr(self) -> str:
        """rmw_zenoh's compact form ``rel:dur:hist,depth:deadline s,ns:lifespan s,ns:liveliness,lease s,ns``
        (empty where the value is rmw_zenoh's default; deadline, lifespan and lease are infinite)."""

        def differs(value: int, default: int) -> str:
            return "" if value == default else str(value)

        return (f"{differs(self.reliability, 1)}:{differs(self.durability, 2)}:"
                f"{differs(self.history, 1)},{differs(self.depth, 42)}:,:,:,,")  # fmt: skip


def node_token(domain: int, zid: str, node_id: int, namespace: str, node_name: str, enclave: str = "") -> str:
    """The liveliness token of a node (kind NN; its entity id is its node id)."""
    ns, name = mangle(check_namespace(namespace)), mangle(check_node_name(node_name))
    parts = [
        ADMIN_SPACE,
        str(check_domain(domain)),
        zid,
        str(node_id),
        str(node_id),
        "NN",
        mangle(enclave) or "%",
        ns,
        name,
    ]
    return "/".join(parts)


def entity_token(domain: int, zid: str, node_id: int, entity_id: int, kind: str, namespace: str, node_name: str,
                 fq_topic: str, ros_type: str, qos: QoS, enclave: str = "") -> str:  # fmt: skip
    """The liveliness token of a publisher (kind MP) or subscription (MS) of node `node_id`."""
    if kind not in ("MP", "MS"):
        raise ValueError(f"entity kind must be 'MP' (publisher) or 'MS' (subscription), got {kind!r}")
    head = node_token(domain, zid, node_id, namespace, node_name, enclave).split("/")
    head[4], head[5] = str(entity_id), kind
    return "/".join([*head, mangle(fq_topic), dds_type_name(ros_type), type_hash(ros_type), qos.keyexpr()])


def gid(token: str) -> bytes:
    """An entity's 16-byte GID as rmw_zenoh forms it: XXH3-128 of its liveliness token, low 64 bits first
    (each half little endian)."""
    h = xxhash.xxh3_128_intdigest(token.encode())
    return struct.pack("<QQ", h & 0xFFFF_FFFF_FFFF_FFFF, h >> 64)


def attachment(sequence: int, timestamp_ns: int, source_gid: bytes) -> bytes:
    """rmw_zenoh's sample attachment: int64 sequence number, int64 source timestamp [ns], the GID (length-
    prefixed 16 bytes), each little endian (Zenoh's serializer format)."""
    if len(source_gid) != 16:
        raise ValueError(f"a GID has 16 bytes, got {len(source_gid)}")
    return struct.pack("<qqB", sequence, timestamp_ns, 16) + bytes(source_gid)


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp [ns], GID) of an rmw_zenoh attachment; ValueError if malformed."""
    if len(data) != 33 or data[16] != 16:
        raise ValueError(f"an rmw_zenoh attachment has 33 bytes (8 + 8 + 1 + 16), got {len(data)}")
    seq, stamp = struct.unpack_from("<qq", data)
    return seq, stamp, bytes(data[17:])


# --------------------------------------------------------------------------------------------- messages


def _msg(name: str, **fields: Any) -> Any:
    return TYPESTORE.types[name](**fields)


def stamp(t: float) -> Any:
    """``builtin_interfaces/msg/Time`` of epoch seconds t."""
    ns = round(t * 1e9)
    return _msg("builtin_interfaces/msg/Time", sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def header(t: float, frame_id: str) -> Any:
    return _msg("std_msgs/msg/Header", stamp=stamp(t), frame_id=frame_id)


def quaternion_from_yaw(psi: float) -> Any:
    return _msg("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=math.sin(psi / 2), w=math.cos(psi / 2))


def yaw(q: Any) -> float:
    """The heading (rotation about z) of a quaternion message [rad, (−π, π]]."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def twist(v: float, omega: float) -> Any:
    vec = TYPESTORE.types["geometry_msgs/msg/Vector3"]
    return _msg(TWIST, linear=vec(x=float(v), y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=float(omega)))


def status_message(cycle: int, theta: Sequence[float], leader: Sequence[float]) -> Any:
    """The node's status: ``data`` = `STATUS_FIELDS` (cycle, θ = (Ψ, γ, v_l, ω_l), leader pose x, y, ψ)."""
    data = np.array([float(cycle), *map(float, theta), *map(float, leader)], dtype=np.float64)
    dim = _msg("std_msgs/msg/MultiArrayDimension", label=",".join(STATUS_FIELDS), size=len(data), stride=len(data))
    return _msg(FLOAT64_ARRAY, layout=_msg("std_msgs/msg/MultiArrayLayout", dim=[dim], data_offset=0), data=data)


def pose_of(msg: Any) -> tuple[float, float, float, float]:
    """(x, y, ψ, stamp [epoch s]) of an Odometry or PoseStamped message."""
    pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
    t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
    return float(pose.position.x), float(pose.position.y), yaw(pose.orientation), t


def serialize(msg: Any, ros_type: str) -> bytes:
    return bytes(TYPESTORE.serialize_cdr(msg, ros_type))


def deserialize(data: bytes, ros_type: str) -> Any:
    return TYPESTORE.deserialize_cdr(data, ros_type)


# --------------------------------------------------------------------------------------------- session


def ros_zenoh_config(connect: Sequence[str] = (DEFAULT_ROUTER,), listen: Sequence[str] = (DEFAULT_LISTEN,),
                     config_file: str | Path | None = None) -> zenoh.Config:  # fmt: skip
    """The Zenoh configuration of a ROS 2 context: peer mode, multicast scouting off (rmw_zenoh's defaults),
    dialling `connect` (default: rmw_zenoh's router on this host) and listening on `listen` (default: a free
    loopback port). A config file, if given, is the base (e.g. rmw_zenoh's own session config); non-empty
    endpoint lists given here replace its own."""
    if isinstance(connect, str) or isinstance(listen, str):
        raise UsageError("connect and listen must be lists of endpoints like ['tcp/127.0.0.1:7447']")
    for e in (*connect, *listen):
        if not isinstance(e, str) or "/" not in e:
            raise UsageError(f"--ros-connect / --ros-listen {e!r} must be a Zenoh endpoint like 'tcp/127.0.0.1:7447'")
    if config_file is not None:
        try:
            conf = zenoh.Config.from_file(str(config_file))
        except Exception as exc:  # zenoh raises its own error type for a missing or malformed file
            raise UsageError(f"--ros-zenoh-config {str(config_file)!r}: {exc}") from None
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps("peer"))
        conf.insert_json5("scouting/multicast/enabled", "false")
    if connect or config_file is None:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen or config_file is None:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return conf


class RosPublisher:
    """One ROS 2 publisher of a `RosNode`: CDR payload plus rmw_zenoh's attachment on its topic key."""

    def __init__(self, node: RosNode, fq_topic: str, ros_type: str, qos: QoS, entity_id: int) -> None:
        self.ros_type = ros_type
        self.key = topic_key(node.domain, fq_topic, ros_type)
        self.token = entity_token(node.domain, node.zid, node.node_id, entity_id, "MP", node.namespace, node.name,
                                  fq_topic, ros_type, qos)  # fmt: skip
        self.gid = gid(self.token)
        self._seq = itertools.count(1)
        self._lock = threading.Lock()
        self._pub = node.session.declare_publisher(self.key, express=True)
        self._live = node.session.liveliness().declare_token(self.token)

    def publish(self, msg: Any, t: float | None = None) -> None:
        """Serialize `msg` (a `TYPESTORE` message of this publisher's type) and put it, stamped t [epoch s]."""
        payload = serialize(msg, self.ros_type)
        with self._lock:
            seq = next(self._seq)
        ns = time.time_ns() if t is None else round(t * 1e9)
        self._pub.put(payload, attachment=attachment(seq, ns, self.gid))

    def undeclare(self) -> None:
        for entity in (self._live, self._pub):
            with contextlib.suppress(Exception):
                entity.undeclare()


class RosSubscription:
    """One ROS 2 subscription of a `RosNode`: `callback(message, attachment or None)` runs on a Zenoh thread
    with the decoded message; samples that do not decode are counted in `malformed`."""

    def __init__(self, node: RosNode, fq_topic: str, ros_type: str, qos: QoS, entity_id: int,
                 callback: Callable[[Any, tuple[int, int, bytes] | None], None]) -> None:  # fmt: skip
        self.ros_type = ros_type
        self.key = topic_key(node.domain, fq_topic, ros_type)
        self.token = entity_token(node.domain, node.zid, node.node_id, entity_id, "MS", node.namespace, node.name,
                                  fq_topic, ros_type, qos)  # fmt: skip
        self.malformed = 0
        self._callback = callback
        self._sub = node.session.declare_subscriber(self.key, self._on_sample)
        self._live = node.session.liveliness().declare_token(self.token)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            msg = deserialize(sample.payload.to_bytes(), self.ros_type)
            att = None if sample.attachment is None else parse_attachment(sample.attachment.to_bytes())
        except Exception:  # a foreign or broken sample must not kill the Zenoh thread
            self.malformed += 1
            return
        self._callback(msg, att)

    def undeclare(self) -> None:
        for entity in (self._live, self._sub):
            with contextlib.suppress(Exception):
                entity.undeclare()


class RosNode:
    """A ROS 2 node as rmw_zenoh makes one: its own Zenoh session (one context), a node token, and the tokens of
    its publishers and subscriptions (entity ids counted from the node's, as rmw_zenoh counts per context).

    name, namespace: the node's (e.g. ``formation_node`` in ``/robot_1``); domain: ROS_DOMAIN_ID; config: the
    session's `zenoh.Config` (`ros_zenoh_config`).
    """

    def __init__(self, name: str, namespace: str, domain: int, config: zenoh.Config) -> None:
        self.name = check_node_name(name)
        self.namespace = check_namespace(namespace)
        self.domain = check_domain(domain)
        self._ids = itertools.count(0)
        self.node_id = next(self._ids)
        self._entities: list[Any] = []
        try:
            self.session = zenoh.open(config)
        except zenoh.ZError as exc:
            raise RunError(f"cannot open the ROS 2 Zenoh session: {exc} (check --ros-listen)") from None
        self.zid = str(self.session.info.zid())
        self.token = node_token(self.domain, self.zid, self.node_id, self.namespace, self.name)
        self._entities.append(self.session.liveliness().declare_token(self.token))

    def publisher(self, topic: str, ros_type: str, qos: QoS = QoS()) -> RosPublisher:
        pub = RosPublisher(self, qualified_name(self.namespace, topic), ros_type, qos, next(self._ids))
        self._entities.append(pub)
        return pub

    def subscription(self, topic: str, ros_type: str, callback: Callable[[Any, Any], None],
                     qos: QoS = QoS()) -> RosSubscription:  # fmt: skip
        sub = RosSubscription(self, qualified_name(self.namespace, topic), ros_type, qos, next(self._ids), callback)
        self._entities.append(sub)
        return sub

    def close(self) -> None:
        """Undeclare every entity (its tokens go: ROS 2 tools see the node leave) and close the session."""
        for entity in reversed(self._entities):
            with contextlib.suppress(Exception):
                entity.undeclare()
        self._entities.clear()
        with contextlib.suppress(Exception):
            self.session.close()


# --------------------------------------------------------------------------------------------- the robot


class Ros2Robot:
    """A robot reached over ROS 2: `pose()` is its latest pose message, `apply(v, ω)` publishes ``cmd_vel`` (a
    node's `RobotInterface`; the node paces its plant steps in wall-clock time for it, `realtime`).

    node: the `RosNode` to use; pose_type: `ODOMETRY` or `POSE_STAMPED`; pose_topic, cmd_topic, status_topic:
    topic names (relative: in the node's namespace); origin: the pose (x, y, ψ) of the pose messages' frame in
    the scenario's world frame (a robot's odometry usually starts at 0: give its start pose here);
    max_age_s: a pose older than this [s, receive time] is stale: `apply` then sends a zero command instead
    (counted in `stale`) so a robot whose odometry stopped does not drive blind.
    Headings are unwrapped from one message to the next (the world frame's ψ is continuous).
    """

    realtime = True

    def __init__(self, node: RosNode, *, pose_type: str = ODOMETRY, pose_topic: str = "odom",
                 cmd_topic: str = "cmd_vel", status_topic: str = "formation/status",
                 origin: Sequence[float] = (0.0, 0.0, 0.0), max_age_s: float = 0.5,
                 clock: Callable[[], float] = time.monotonic) -> None:  # fmt: skip
        if pose_type not in (ODOMETRY, POSE_STAMPED):
            raise UsageError(f"pose type must be {ODOMETRY} or {POSE_STAMPED}, got {pose_type!r}")
        self.node = node
        self.origin = tuple(float(v) for v in origin)
        self.max_age_s = float(max_age_s)
        self.clock = clock
        self._lock = threading.Lock()
        self._pose: NDArray[np.float64] | None = None
        self._heard_at = -math.inf
        self._arrived = threading.Event()
        self.received = 0
        self.stale = 0
        self._cmd = node.publisher(cmd_topic, TWIST)
        self._status = node.publisher(status_topic, FLOAT64_ARRAY)
        self._sub = node.subscription(pose_topic, pose_type, self._on_pose)
        self.pose_key = self._sub.key
        # rosbags builds each type's serializer on first use: build them now, not in the first control cycle
        serialize(twist(0.0, 0.0), TWIST)
        serialize(status_message(0, (0.0,) * 4, (0.0,) * 3), FLOAT64_ARRAY)

    def _on_pose(self, msg: Any, att: Any) -> None:
        x, y, psi, _ = pose_of(msg)
        x0, y0, p0 = self.origin
        c, s = math.cos(p0), math.sin(p0)
        world = (x0 + c * x - s * y, y0 + s * x + c * y, p0 + psi)
        with self._lock:
            prev = self._pose
            heading = world[2]
            if prev is not None:  # unwrap: the step from the previous heading, in (−π, π]
                heading = prev[2] + math.remainder(heading - prev[2], 2 * math.pi)
            self._pose = np.array([world[0], world[1], heading])
            self._heard_at = self.clock()
            self.received += 1
        self._arrived.set()

    def wait_pose(self, timeout_s: float) -> bool:
        """Blocks until a first pose arrived (or timeout_s [s]); returns whether one did."""
        return self._arrived.wait(timeout_s)

    def pose(self) -> NDArray[np.float64]:
        """The latest pose (3,) [m, m, rad] in the world frame; RunError before the first message."""
        with self._lock:
            if self._pose is None:
                raise RunError(f"no pose received yet on {self._sub.key}")
            return self._pose.copy()

    def apply(self, v: float, omega: float) -> None:
        """Publish the command (v [m/s], ω [rad/s]) on ``cmd_vel`` (zero if the pose is stale)."""
        with self._lock:
            fresh = self.clock() - self._heard_at <= self.max_age_s
        if not fresh:
            self.stale += 1
            v, omega = 0.0, 0.0
        self._cmd.publish(twist(v, omega))

    def publish_status(self, cycle: int, theta: Sequence[float], leader: Sequence[float]) -> None:
        """Publish the node's status (see `status_message`)."""
        self._status.publish(status_message(cycle, theta, leader))

    def close(self) -> None:
        """Send a zero command (the robot stops), then leave the ROS 2 graph."""
        with contextlib.suppress(Exception):
            self._cmd.publish(twist(0.0, 0.0))
        self.node.close()
