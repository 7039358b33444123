"""The ROS 2 interface: rmw_zenoh's key expressions, liveliness tokens, attachment and CDR payloads.

Expected strings are rmw_zenoh's own examples (its docs/design.md, for the `demo_nodes_cpp` talker/listener)
and type hashes as published for ROS 2 Jazzy. Live tests run Zenoh sessions on loopback only (multicast
scouting off, explicit endpoints); every wait is bounded.
"""

from __future__ import annotations

import json
import math
import select
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from zenoh.ext import Int64, z_serialize

from formation_mpc.runtime import ros2
from formation_mpc.runtime.zenoh_transport import free_loopback_ports
from formation_mpc.scenario import load_scenario
from formation_mpc.sim import TeamSetup, simulate

STRING = "std_msgs/msg/String"
# ROS 2 Jazzy type hashes (RIHS01) as `ros2 topic info -v` reports them; String's is the one in rmw_zenoh's docs
JAZZY = {
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "geometry_msgs/msg/Twist": "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    "nav_msgs/msg/Odometry": "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "geometry_msgs/msg/PoseStamped": "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
    "std_msgs/msg/Float64MultiArray": "RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f",
}


def test_type_hashes_are_jazzys_published_ones() -> None:
    assert ros2.DISTRO == "jazzy"
    for name, want in JAZZY.items():
        assert ros2.type_hash(name) == want, name


def test_topic_keys_equal_rmw_zenohs_examples() -> None:
    h = JAZZY[STRING]
    assert ros2.topic_key(0, "/chatter", STRING) == f"0/chatter/std_msgs::msg::dds_::String_/{h}"
    assert ros2.topic_key(0, ros2.qualified_name("/robot1", "chatter"), STRING) == (
        f"0/robot1/chatter/std_msgs::msg::dds_::String_/{h}"
    )
    twist = ros2.topic_key(3, ros2.qualified_name("/robot_1", "cmd_vel"), ros2.TWIST)
    assert twist == f"3/robot_1/cmd_vel/geometry_msgs::msg::dds_::Twist_/{JAZZY[ros2.TWIST]}"
    assert ros2.qualified_name("/robot_1", "/odom") == "/odom"  # absolute names ignore the namespace
    assert ros2.qualified_name("/", "odom") == "/odom"
    assert ros2.qualified_name("/robot_1", "formation/status") == "/robot_1/formation/status"


def test_liveliness_tokens_equal_rmw_zenohs_examples() -> None:
    h = JAZZY[STRING]
    listener, talker = "aac3178e146ba6f1fc6e6a4085e77f21", "8b20917502ee955ac4476e0266340d5c"
    assert ros2.node_token(2, listener, 0, "/", "listener") == f"@ros2_lv/2/{listener}/0/0/NN/%/%/listener"
    sub = ros2.entity_token(2, listener, 0, 10, "MS", "/", "listener", "/chatter", STRING, ros2.QoS(depth=10))
    assert sub == (f"@ros2_lv/2/{listener}/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/{h}/"
                   "::,10:,:,:,,")  # fmt: skip
    pub = ros2.entity_token(2, talker, 0, 10, "MP", "/", "talker", "/chatter", STRING, ros2.QoS(depth=7))
    assert pub == f"@ros2_lv/2/{talker}/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/{h}/::,7:,:,:,,"
    # a namespaced node: the namespace and the topic are mangled ('/' -> '%')
    ns = ros2.entity_token(0, talker, 0, 1, "MP", "/robot_1", "formation_node", "/robot_1/cmd_vel", ros2.TWIST,
                           ros2.QoS())  # fmt: skip
    assert ns == (f"@ros2_lv/0/{talker}/0/1/MP/%/%robot_1/formation_node/%robot_1%cmd_vel/"
                  f"geometry_msgs::msg::dds_::Twist_/{JAZZY[ros2.TWIST]}/::,10:,:,:,,")  # fmt: skip
    # non-default QoS: best effort, transient local, keep all, depth 42 (rmw_zenoh's default depth: empty)
    assert ros2.QoS(reliability=2, durability=1, history=2, depth=42).keyexpr() == "2:1:2,:,:,:,,"


def test_gid_is_xxh3_128_of_the_token_low_half_first() -> None:
    # XXH3-128 of the empty input is 0x99aa06d3014798d86001c324468d497f (xxHash's reference value)
    assert ros2.gid("") == struct.pack("<QQ", 0x6001C324468D497F, 0x99AA06D3014798D8)
    assert len(ros2.gid("@ros2_lv/0/x")) == 16
    assert ros2.gid("a") != ros2.gid("b")


def test_attachment_is_zenohs_serialization_of_seq_stamp_gid() -> None:
    g = bytes(range(16))
    ours = ros2.attachment(7, 1_765_000_000_123_456_789, g)
    # Zenoh's own serializer (what rmw_zenoh's C++ serializer writes): int64, int64, length-prefixed bytes
    assert ours == z_serialize((Int64(7), Int64(1_765_000_000_123_456_789), g)).to_bytes()
    assert len(ours) == 33
    assert ros2.parse_attachment(ours) == (7, 1_765_000_000_123_456_789, g)
    with pytest.raises(ValueError, match="33 bytes"):
        ros2.parse_attachment(ours[:-1])


def test_bad_names_and_domains_are_one_line_errors() -> None:
    with pytest.raises(ros2.RosNameError, match="must be absolute"):
        ros2.check_namespace("robot_1")
    with pytest.raises(ros2.RosNameError, match="letters, digits"):
        ros2.check_namespace("/robot-1")
    with pytest.raises(ros2.RosNameError, match="letters, digits"):
        ros2.qualified_name("/", "cmd vel")
    with pytest.raises(ros2.RosNameError, match="node name"):
        ros2.check_node_name("1node")
    with pytest.raises(ValueError, match=r"--ros-domain must be an integer in \[0, 232\]"):
        ros2.check_domain(300)
    assert ros2.resolve_domain(None, {"ROS_DOMAIN_ID": "7"}) == 7
    assert ros2.resolve_domain(None, {}) == 0
    assert ros2.resolve_domain(4, {"ROS_DOMAIN_ID": "7"}) == 4
    with pytest.raises(ValueError, match="ROS_DOMAIN_ID='x'"):
        ros2.resolve_domain(None, {"ROS_DOMAIN_ID": "x"})


def test_node_ros2_flags_bad_names_are_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    from formation_mpc.cli import main

    base = ["node", "--scenario", "paper-line", "--id", "0", "--listen", "tcp/127.0.0.1:1", "--ros2"]
    for extra, word in ((["--namespace", "robot-1"], "--namespace"), (["--ros-domain", "300"], "--ros-domain"),
                        (["--ros-pose-topic", "odom topic"], "topic name")):  # fmt: skip
        assert main([*base, *extra]) == 2
        err = capsys.readouterr().err
        assert word in err
        assert len(err.strip().splitlines()) == 1


def test_status_and_twist_messages_round_trip_through_cdr() -> None:
    tw = ros2.deserialize(ros2.serialize(ros2.twist(0.25, -0.5), ros2.TWIST), ros2.TWIST)
    assert (tw.linear.x, tw.linear.y, tw.angular.z) == (0.25, 0.0, -0.5)
    st = ros2.deserialize(ros2.serialize(ros2.status_message(12, (0.1, 0.9, 0.5, -0.2), (3.0, 1.0, 0.3)),
                                         ros2.FLOAT64_ARRAY), ros2.FLOAT64_ARRAY)  # fmt: skip
    np.testing.assert_array_equal(st.data, [12, 0.1, 0.9, 0.5, -0.2, 3.0, 1.0, 0.3])
    assert st.layout.dim[0].label.split(",") == list(ros2.STATUS_FIELDS)
    # CDR little endian with the 4-byte encapsulation header
    assert ros2.serialize(ros2.twist(0.0, 0.0), ros2.TWIST)[:4] == b"\x00\x01\x00\x00"


# --------------------------------------------------------------------------------------------- live, loopback


def _listener(port: int) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("connect/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def _until(cond, timeout_s: float = 5.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def _odometry(x: float, y: float, psi: float) -> bytes:
    T = ros2.TYPESTORE.types
    pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                                       orientation=ros2.quaternion_from_yaw(psi))  # fmt: skip
    vec = T["geometry_msgs/msg/Vector3"]
    tw = T["geometry_msgs/msg/Twist"](linear=vec(x=0.0, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=0.0))
    with_cov = T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
    twist_cov = T["geometry_msgs/msg/TwistWithCovariance"](twist=tw, covariance=np.zeros(36))
    msg = T[ros2.ODOMETRY](header=ros2.header(time.time(), "odom"), child_frame_id="base_link", pose=with_cov,
                           twist=twist_cov)  # fmt: skip
    return ros2.serialize(msg, ros2.ODOMETRY)


@pytest.mark.network
def test_robot_interface_speaks_rmw_zenoh_on_the_wire() -> None:
    """A Ros2Robot in /robot_1 (domain 5): its tokens, its cmd_vel and status samples as a ROS 2 tool sees them
    (raw Zenoh subscribers, decoded with rosbags), and its pose from Odometry samples put on its odom key."""
    port = free_loopback_ports(1)[0]
    tool = _listener(port)
    samples: list[zenoh.Sample] = []
    lock = threading.Lock()

    def keep(s: zenoh.Sample) -> None:
        with lock:
            samples.append(s)

    tokens: set[str] = set()

    def token(s: zenoh.Sample) -> None:
        with lock:
            (tokens.add if s.kind == zenoh.SampleKind.PUT else tokens.discard)(str(s.key_expr))

    def on(topic: str) -> list[zenoh.Sample]:
        with lock:
            return [s for s in samples if str(s.key_expr).split("/")[2] == topic]

    entities = [tool.declare_subscriber("5/robot_1/**", keep),
                tool.liveliness().declare_subscriber("@ros2_lv/5/**", token, history=True)]  # fmt: skip
    node = ros2.RosNode("formation_node", "/robot_1", 5, ros2.ros_zenoh_config([f"tcp/127.0.0.1:{port}"]))
    robot = ros2.Ros2Robot(node, origin=(1.0, 2.0, math.pi / 2))
    try:
        zid = node.zid
        qos, head = "::,10:,:,:,,", f"@ros2_lv/5/{zid}/0"
        want = {
            f"{head}/0/NN/%/%robot_1/formation_node",
            f"{head}/1/MP/%/%robot_1/formation_node/%robot_1%cmd_vel/geometry_msgs::msg::dds_::Twist_/"
            f"{JAZZY[ros2.TWIST]}/{qos}",
            f"{head}/2/MP/%/%robot_1/formation_node/%robot_1%formation%status/std_msgs::msg::dds_::Float64MultiArray_/"
            f"{JAZZY[ros2.FLOAT64_ARRAY]}/{qos}",
            f"{head}/3/MS/%/%robot_1/formation_node/%robot_1%odom/nav_msgs::msg::dds_::Odometry_/"
            f"{JAZZY[ros2.ODOMETRY]}/{qos}",
        }
        assert _until(lambda: tokens == want), tokens ^ want
        # a pose arrives on the odom key (odometry frame rotated by π/2 and shifted to (1, 2) in the world)
        odom_key = f"5/robot_1/odom/nav_msgs::msg::dds_::Odometry_/{JAZZY[ros2.ODOMETRY]}"
        assert robot.pose_key == odom_key
        with pytest.raises(RuntimeError, match="no pose received"):
            robot.pose()
        pub = tool.declare_publisher(odom_key)
        entities.append(pub)
        assert _until(lambda: (pub.put(_odometry(0.5, 0.0, 3.0)), robot.received > 0)[1])
        np.testing.assert_allclose(robot.pose(), [1.0, 2.5, 3.0 + math.pi / 2], atol=1e-12)
        # headings unwrap: from 3.0 + π/2 across ±π on, not back by 2π
        pub.put(_odometry(0.5, 0.0, -3.0))
        assert _until(lambda: robot.received >= 2 and robot.pose()[2] > 4.0)
        np.testing.assert_allclose(robot.pose()[2], -3.0 + math.pi / 2 + 2 * math.pi, atol=1e-12)
        # commands and status, decoded as a ROS 2 subscriber would
        t0 = time.time_ns()
        robot.apply(0.3, -0.7)
        robot.apply(0.1, 0.2)
        robot.publish_status(4, (0.1, 0.8, 0.5, 0.05), (2.0, 1.0, 0.25))

        assert _until(lambda: len(on("cmd_vel")) == 2 and len(on("formation")) == 1)
        cmd = on("cmd_vel")
        assert str(cmd[0].key_expr) == f"5/robot_1/cmd_vel/geometry_msgs::msg::dds_::Twist_/{JAZZY[ros2.TWIST]}"
        first = ros2.deserialize(cmd[0].payload.to_bytes(), ros2.TWIST)
        assert (first.linear.x, first.angular.z) == (0.3, -0.7)
        seqs = [ros2.parse_attachment(s.attachment.to_bytes()) for s in cmd]
        assert [a[0] for a in seqs] == [1, 2]
        assert all(t0 <= a[1] <= time.time_ns() for a in seqs)
        cmd_token = next(t for t in want if "/MP/" in t and "cmd_vel" in t)
        assert all(a[2] == ros2.gid(cmd_token) for a in seqs)
        status = ros2.deserialize(on("formation")[0].payload.to_bytes(), ros2.FLOAT64_ARRAY)
        np.testing.assert_array_equal(status.data, [4, 0.1, 0.8, 0.5, 0.05, 2.0, 1.0, 0.25])
        # a stale pose (older than max_age_s) sends a zero command instead
        robot.max_age_s = 0.0
        time.sleep(0.01)
        robot.apply(0.5, 0.5)
        assert _until(lambda: len(on("cmd_vel")) == 3)
        last = ros2.deserialize(on("cmd_vel")[2].payload.to_bytes(), ros2.TWIST)
        assert (last.linear.x, last.angular.z) == (0.0, 0.0)
        assert robot.stale == 1
    finally:
        robot.close()
    # closing sends a zero command, then the node's tokens go (ROS 2 tools see it leave)
    assert _until(lambda: len(on("cmd_vel")) == 4)
    stop = ros2.deserialize(on("cmd_vel")[3].payload.to_bytes(), ros2.TWIST)
    assert (stop.linear.x, stop.angular.z) == (0.0, 0.0)
    assert _until(lambda: not tokens), tokens
    for e in entities:
        e.undeclare()
    tool.close()


@pytest.mark.network
def test_pose_stamped_robot() -> None:
    port = free_loopback_ports(1)[0]
    tool = _listener(port)
    node = ros2.RosNode("formation_node", "/r", 0, ros2.ros_zenoh_config([f"tcp/127.0.0.1:{port}"]))
    robot = ros2.Ros2Robot(node, pose_type=ros2.POSE_STAMPED, pose_topic="pose")
    try:
        assert robot.pose_key == f"0/r/pose/geometry_msgs::msg::dds_::PoseStamped_/{JAZZY[ros2.POSE_STAMPED]}"
        T = ros2.TYPESTORE.types
        point = T["geometry_msgs/msg/Point"](x=-1.5, y=0.25, z=0.0)
        pose = T["geometry_msgs/msg/Pose"](position=point, orientation=ros2.quaternion_from_yaw(-0.4))
        msg = T[ros2.POSE_STAMPED](header=ros2.header(time.time(), "map"), pose=pose)
        pub = tool.declare_publisher(robot.pose_key)
        data = ros2.serialize(msg, ros2.POSE_STAMPED)
        assert _until(lambda: (pub.put(data), robot.wait_pose(0.05))[1])
        np.testing.assert_allclose(robot.pose(), [-1.5, 0.25, -0.4], atol=1e-12)
        pub.undeclare()
    finally:
        robot.close()
        tool.close()


def test_ros_zenoh_config_rejects_bad_endpoints(tmp_path) -> None:
    with pytest.raises(ValueError, match="must be a Zenoh endpoint"):
        ros2.ros_zenoh_config(["localhost"])
    with pytest.raises(ValueError, match="lists of endpoints"):
        ros2.ros_zenoh_config("tcp/127.0.0.1:7447")  # type: ignore[arg-type]
    bad = tmp_path / "z.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ValueError, match="--ros-zenoh-config"):
        ros2.ros_zenoh_config([], config_file=bad)
    good = tmp_path / "ok.json5"
    good.write_text('{ mode: "peer", scouting: { multicast: { enabled: false } }, listen: { endpoints: [] } }')
    conf = ros2.ros_zenoh_config(["tcp/127.0.0.1:1"], config_file=good)
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


# --------------------------------------------------------------------------------------------- the test robot

ROBOT = Path(__file__).resolve().parents[1] / "examples" / "ros2_robot.py"


def spawn_robot(out: Path, ns: str, pose: str, *args: str) -> subprocess.Popen:
    """Start examples/ros2_robot.py (trajectory to `out`, stderr beside it); returns once it printed READY."""
    cmd = [sys.executable, str(ROBOT), "--namespace", ns, f"--pose={pose}", "--out", str(out), *args]
    with open(out.with_suffix(".err"), "w") as err:
        p = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=err, text=True)
    assert p.stdout is not None
    ready, _, _ = select.select([p.stdout], [], [], 30.0)
    assert ready, f"the test robot printed nothing within 30 s (see {out.with_suffix('.err')})"
    assert p.stdout.readline().strip() == "READY"
    return p


@pytest.mark.network
def test_example_robot_is_a_ros2_robot_on_rmw_zenoh(tmp_path: Path) -> None:
    """examples/ros2_robot.py (its own code: zenoh + rosbags only) announces the tokens rmw_zenoh would, publishes
    Odometry on its odom key, and drives its unicycle on cmd_vel: under a constant (v, ω) it moves on the
    circle of radius v/ω exactly, as far as the commands lasted, and stops when they stop."""
    port = free_loopback_ports(1)[0]
    robot = spawn_robot(tmp_path / "traj.csv", "/robot_2", "1.0,-0.5,0.3", "--listen", f"tcp/127.0.0.1:{port}",
                        "--rate", "100", "--cmd-timeout", "0.2", "--duration", "30")  # fmt: skip
    node = ros2.RosNode("formation_node", "/robot_2", 0, ros2.ros_zenoh_config([f"tcp/127.0.0.1:{port}"]))
    iface = ros2.Ros2Robot(node)
    try:
        assert iface.wait_pose(10.0)
        np.testing.assert_allclose(iface.pose(), [1.0, -0.5, 0.3], atol=1e-12)
        tokens: list[str] = []
        for reply in node.session.liveliness().get("@ros2_lv/0/**", timeout=2.0):
            if reply.ok is not None and "robot_base" in str(reply.ok.key_expr):
                tokens.append(str(reply.ok.key_expr))
        zid = next(t.split("/")[2] for t in tokens)
        want = {ros2.node_token(0, zid, 0, "/robot_2", "robot_base"),
                ros2.entity_token(0, zid, 0, 1, "MP", "/robot_2", "robot_base", "/robot_2/odom", ros2.ODOMETRY,
                                  ros2.QoS()),
                ros2.entity_token(0, zid, 0, 2, "MS", "/robot_2", "robot_base", "/robot_2/cmd_vel", ros2.TWIST,
                                  ros2.QoS())}  # fmt: skip
        assert set(tokens) == want
        v, w, n = 0.4, 0.8, 80
        t0 = time.monotonic()
        for _ in range(n):
            iface.apply(v, w)
            time.sleep(0.01)
        commanded = time.monotonic() - t0
        time.sleep(0.5)  # past the command timeout: it stops
        end_pose = iface.pose()
    finally:
        iface.close()
        robot.terminate()
        robot.wait(10)
    assert robot.returncode == 0
    rows = np.loadtxt(tmp_path / "traj.csv", delimiter=",", skiprows=1)
    x, y, psi = rows[:, 1], rows[:, 2], rows[:, 3]
    r = v / w
    cx, cy = 1.0 - r * math.sin(0.3), -0.5 + r * math.cos(0.3)
    np.testing.assert_allclose(np.hypot(x - cx, y - cy), r, atol=1e-9)  # exact arcs under each command
    turned = psi[-1] - 0.3
    # it drove while commanded plus the 0.2 s timeout after the last command (measured 0.016 s less: latency)
    assert abs(turned / w - (commanded + 0.2)) < 0.06, (turned / w, commanded)
    np.testing.assert_allclose(end_pose, rows[-1, 1:4], atol=1e-9)  # odometry = its own pose
    np.testing.assert_allclose(rows[-20:, 4:], 0.0)  # stopped


# --------------------------------------------------------------------------------------------- the team

# 3 robots abreast through gate A to a second waypoint: the simulator arrives after 8.4 s (21 cycles). The start
# is off the formation (5 cm, 0.05 rad, seed 2): from mirror-symmetric poses the per-cycle problem has a saddle
# (the line turning left or right to pass the gate) that the simulator does not leave and real robots' timing
# does (a 0.1 mm start perturbation moved the simulated path by 0.12-0.14 m); from seed 0's start 5 mm
# perturbations still moved it by up to 0.13 m, from seed 2's by at most 0.012 m (4 perturbations each). The
# paper's PI rounds: a tracking round takes a node 1.3 ms against 0.47 ms, and three nodes, three robots and the
# router on this 2-core machine then missed 5-15 % of their ROUND messages at 100 rounds/s (none with these
# rounds), and the lost rounds moved the team's path past gate A by 1.5 m (README: tracked Newton steps).
TEAM3 = ["agents.count=3", "formation.count=3", "waypoints.points=[[3.0,0.0],[5.0,0.5]]", "world.duration=15.0",
         "agents.initial_noise=[0.05,0.05]", "seed=2", "optimizer.step_rule=jacobi"]  # fmt: skip


def _router(port: int) -> zenoh.Session:
    """A Zenoh router on loopback, as rmw_zenoh's `rmw_zenohd` is on a ROS 2 computer."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("connect/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


@pytest.mark.network
def test_three_ros2_robots_and_nodes_reach_the_waypoints_like_the_simulator(tmp_path: Path) -> None:
    """Three examples/ros2_robot.py robots and three `node --ros2` processes (plus the recorder), meeting at a
    Zenoh router as on a ROS 2 computer: the team reaches both waypoints, and the robots' own trajectories (their
    unicycles, on their own clocks) equal `simulate` of the same scenario within ε = 0.1 m and 0.1 rad at every
    plant step. Why not equal: real time on 2 shared cores (round messages miss their deadline, a node runs a
    step late) and the robots' own timing (odometry at 100 Hz, command latency); a real-time run without ROS 2
    deviates by about as much. Measured: 0.016-0.025 m on a quiet machine, 0.049 m under a load of 15 (without
    ROS 2: 0.010-0.016 m, 0.043 m under a load of 19). What the nodes heard is the robots' odometry, and every node
    published its status each cycle."""
    from formation_mpc.runtime.launch import launch_zenoh

    setup = TeamSetup.from_scenario(load_scenario("paper-line", TEAM3))
    ref = simulate(setup)
    assert ref.reached
    port = free_loopback_ports(1)[0]
    router = _router(port)
    status: dict[int, list[np.ndarray]] = {0: [], 1: [], 2: []}

    def on_status(s: zenoh.Sample) -> None:
        i = int(str(s.key_expr).split("/")[1].removeprefix("robot_"))
        status[i].append(np.array(ros2.deserialize(s.payload.to_bytes(), ros2.FLOAT64_ARRAY).data))

    sub = router.declare_subscriber("0/*/formation/status/**", on_status)
    robots: list[subprocess.Popen] = []
    try:
        for i in range(3):
            pose = ",".join(repr(float(v)) for v in setup.poses0[i])
            robots.append(spawn_robot(tmp_path / f"robot-{i}.csv", f"/robot_{i}", pose, "--connect",
                                      f"tcp/127.0.0.1:{port}", "--duration", "300"))  # fmt: skip
        res = launch_zenoh("paper-line", TEAM3, tmp_path / "run", ready_timeout_s=180, timeout_s=120,
                           node_args=lambda i: ["--ros2", "--ros-connect", f"tcp/127.0.0.1:{port}"])  # fmt: skip
    finally:
        for p in robots:
            p.terminate()
        for p in robots:
            p.wait(10)
        sub.undeclare()
        router.close()
    assert all(p.returncode == 0 for p in robots)
    got = res.result
    assert res.summary["final_waypoint_reached"]
    assert got.waypoint_index.max() == 1
    k = np.rint(got.time / setup.plant_dt).astype(int)
    spc = round(setup.mpc.delta_execute / setup.plant_dt)
    assert abs(k[-1] - (len(ref.time) - 1)) <= spc  # arrived within a cycle of the simulator (measured: the same)
    for i in range(3):
        # the robot's own trajectory (its clock: epoch seconds) at the simulator's instants
        start = next(e["start_time"] for e in res.events[i] if e["event"] == "start")
        traj = np.loadtxt(tmp_path / f"robot-{i}.csv", delimiter=",", skiprows=1)
        t = traj[:, 0] - start
        x, y = np.interp(ref.time, t, traj[:, 1]), np.interp(ref.time, t, traj[:, 2])
        psi = np.interp(ref.time, t, np.unwrap(traj[:, 3]))
        assert np.hypot(x - ref.poses[:, i, 0], y - ref.poses[:, i, 1]).max() < 0.1
        assert np.abs(psi - ref.poses[:, i, 2]).max() < 0.1
        # the recorded poses (the node's odometry at each sample) are the robot's: half of them within 1 cm
        # (odometry ≤ 10 ms old, ≤ 5 mm at 0.5 m/s; a node running a step late reads a later pose)
        own = np.column_stack([np.interp(got.time[:-1], t, traj[:, c]) for c in (1, 2)])
        assert np.median(np.hypot(*(own - got.poses[:-1, i, :2]).T)) < 0.01
        # the status of each cycle: the θ and leader pose executed in it (those switched to at the cycle before)
        cycles = {int(s[0]): s for s in status[i]}
        assert sorted(cycles) == list(range(len(got.cycle_time)))
        for c in range(1, len(got.cycle_time)):
            np.testing.assert_allclose(cycles[c][1:5], got.theta[c - 1, i], rtol=0, atol=1e-12)
            np.testing.assert_allclose(cycles[c][5:8], got.leader[c - 1, i], rtol=0, atol=1e-12)
