"""A ROS 2 robot over rmw_zenoh, in one file: how a real robot meets a `formation-mpc node --ros2`.

It plays what a ROS 2 robot base does: it integrates its own unicycle (exact arc motion under the latest
``cmd_vel``), publishes ``nav_msgs/msg/Odometry`` on ``odom`` at a fixed rate and subscribes to
``geometry_msgs/msg/Twist`` on ``cmd_vel`` (stopping when commands stop coming), in its namespace. It speaks
rmw_zenoh's wire format directly — key expressions, CDR payloads with the rmw_zenoh attachment, liveliness
tokens — with `eclipse-zenoh` and `rosbags` only (ROS 2 Jazzy type hashes); it uses nothing of formation_mpc.
A real robot running ROS 2 with ``RMW_IMPLEMENTATION=rmw_zenoh_cpp`` does the same through its own stack.

    python examples/ros2_robot.py --namespace /robot_0 --pose 0,1.5,0 --connect tcp/127.0.0.1:7447

Prints ``READY`` once its session is open; runs until SIGTERM/SIGINT or --duration, then writes its trajectory
(time [epoch s], x, y, ψ, v, ω per odometry sample) as CSV to --out if given.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import struct
import sys
import threading
import time
from pathlib import Path

import numpy as np
import xxhash
import zenoh
from rosbags.typesys import Stores, get_typestore

TS = get_typestore(Stores.ROS2_JAZZY)
ODOM, TWIST = "nav_msgs/msg/Odometry", "geometry_msgs/msg/Twist"
QOS = "::,10:,:,:,,"  # reliable, volatile, keep last 10 (rmw_zenoh's compact QoS form)


def key(domain: int, topic: str, ros_type: str) -> str:
    """``<domain>/<topic>/<pkg>::msg::dds_::<Name>_/<RIHS01 hash>`` (rmw_zenoh's data key expression)."""
    pkg, _, name = ros_type.split("/")
    return f"{domain}/{topic.strip('/')}/{pkg}::msg::dds_::{name}_/{TS.hash_rihs01(ros_type)}"


def token(domain: int, zid: str, eid: int, kind: str, ns: str, node: str, topic: str = "", ros_type: str = "") -> str:
    """An rmw_zenoh liveliness token (node id 0; ``/`` inside a field written ``%``)."""
    parts = ["@ros2_lv", str(domain), zid, "0", str(eid), kind, "%", ns.replace("/", "%"), node]
    if topic:
        pkg, _, name = ros_type.split("/")
        parts += [topic.replace("/", "%"), f"{pkg}::msg::dds_::{name}_", TS.hash_rihs01(ros_type), QOS]
    return "/".join(parts)


def arc(x: float, y: float, psi: float, v: float, w: float, dt: float) -> tuple[float, float, float]:
    """Unicycle motion over dt under constant (v, ω): exact arc (straight line as ω → 0)."""
    if abs(w * dt) < 1e-9:
        return x + v * dt * math.cos(psi), y + v * dt * math.sin(psi), psi
    p = psi + w * dt
    return x + v / w * (math.sin(p) - math.sin(psi)), y - v / w * (math.cos(p) - math.cos(psi)), p


class Robot:
    """The unicycle: the command in force since `since`; `advance(t)` integrates up to time t."""

    def __init__(self, pose: tuple[float, float, float], t0: float, cmd_timeout: float) -> None:
        self.x, self.y, self.psi = pose
        self.v = self.w = 0.0
        self.t = t0
        self.last_cmd = -math.inf
        self.cmd_timeout = cmd_timeout
        self.lock = threading.Lock()
        self.commands = 0

    def advance(self, t: float) -> None:
        if t <= self.t:
            return
        if t - self.last_cmd > self.cmd_timeout:  # no fresh command: stop (as robot bases do)
            self.v = self.w = 0.0
        self.x, self.y, self.psi = arc(self.x, self.y, self.psi, self.v, self.w, t - self.t)
        self.t = t

    def command(self, v: float, w: float, t: float) -> None:
        with self.lock:
            self.advance(t)
            self.v, self.w, self.last_cmd = v, w, t
            self.commands += 1


def odometry(r: Robot, t_epoch: float, frame: str) -> bytes:
    T = TS.types
    ns = round(t_epoch * 1e9)
    header = T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame
    )
    q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(r.psi / 2), w=math.cos(r.psi / 2))
    pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=r.x, y=r.y, z=0.0), orientation=q)
    vec = T["geometry_msgs/msg/Vector3"]
    tw = T[TWIST](linear=vec(x=r.v, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=r.w))
    cov = np.zeros(36)
    msg = T[ODOM](header=header, child_frame_id="base_link",
                  pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
                  twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=tw, covariance=cov.copy()))  # fmt: skip
    return bytes(TS.serialize_cdr(msg, ODOM))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--namespace", default="/robot_0", help="ROS 2 namespace (default /robot_0)")
    ap.add_argument("--domain", type=int, default=int(os.environ.get("ROS_DOMAIN_ID", "0")), help="ROS_DOMAIN_ID")
    ap.add_argument("--pose", default="0,0,0",
                    help="start pose x,y,psi [m, m, rad] in the odometry frame (one starting with a minus sign: "
                    "--pose=-1,0,0)")  # fmt: skip
    ap.add_argument("--rate", type=float, default=100.0, help="odometry rate [Hz] (default 100)")
    ap.add_argument("--cmd-timeout", type=float, default=0.5, help="stop after this long without cmd_vel [s]")
    ap.add_argument("--connect", action="append", default=[], help="Zenoh endpoint to dial (repeatable)")
    ap.add_argument(
        "--listen",
        action="append",
        default=[],
        help="Zenoh endpoint to listen on (repeatable; default a free loopback port, as rmw_zenoh)",
    )
    ap.add_argument("--duration", type=float, default=3600.0, help="stop after this many seconds")
    ap.add_argument("--out", type=Path, default=None, help="write the trajectory here (CSV) on exit")
    args = ap.parse_args(argv)
    ns = args.namespace.rstrip("/") or "/"
    base = "" if ns == "/" else ns
    x, y, psi = (float(v) for v in args.pose.split(","))

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    # listening lets peers that learn of it through a router connect directly (routers do not relay peers)
    conf.insert_json5("listen/endpoints", json.dumps(args.listen or ["tcp/127.0.0.1:0"]))
    session = zenoh.open(conf)
    zid = str(session.info.zid())
    robot = Robot((x, y, psi), time.monotonic(), args.cmd_timeout)
    odom_topic, cmd_topic = f"{base}/odom", f"{base}/cmd_vel"
    odom_token = token(args.domain, zid, 1, "MP", ns, "robot_base", odom_topic, ODOM)
    cmd_token = token(args.domain, zid, 2, "MS", ns, "robot_base", cmd_topic, TWIST)
    h = xxhash.xxh3_128_intdigest(odom_token.encode())
    odom_gid = struct.pack("<QQ", h & (2**64 - 1), h >> 64)  # rmw_zenoh: XXH3-128 of the token

    def on_cmd(sample: zenoh.Sample) -> None:
        msg = TS.deserialize_cdr(sample.payload.to_bytes(), TWIST)
        robot.command(float(msg.linear.x), float(msg.angular.z), time.monotonic())

    entities = [
        session.liveliness().declare_token(token(args.domain, zid, 0, "NN", ns, "robot_base")),
        session.liveliness().declare_token(odom_token),
        session.liveliness().declare_token(cmd_token),
        session.declare_subscriber(key(args.domain, cmd_topic, TWIST), on_cmd),
    ]
    pub = session.declare_publisher(key(args.domain, odom_topic, ODOM), express=True)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    print("READY", flush=True)
    rows: list[tuple[float, ...]] = []
    period, seq = 1.0 / args.rate, 0
    t_next, end = time.monotonic(), time.monotonic() + args.duration
    while not stop.is_set() and time.monotonic() < end:
        now = time.monotonic()
        with robot.lock:
            robot.advance(now)
            t_epoch = time.time()
            data = odometry(robot, t_epoch, "odom")
            rows.append((t_epoch, robot.x, robot.y, robot.psi, robot.v, robot.w))
        seq += 1
        pub.put(data, attachment=struct.pack("<qqB", seq, time.time_ns(), 16) + odom_gid)
        t_next += period
        stop.wait(max(0.0, t_next - time.monotonic()))
    for e in [pub, *reversed(entities)]:
        e.undeclare()
    session.close()
    if args.out is not None:
        tmp = args.out.with_suffix(args.out.suffix + ".tmp")
        with open(tmp, "w") as f:
            f.write("time,x,y,psi,v,omega\n")
            f.writelines(",".join(repr(v) for v in row) + "\n" for row in rows)
        os.replace(tmp, args.out)
    print(f"{robot.commands} commands, final pose {robot.x:.4f} {robot.y:.4f} {robot.psi:.4f}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
