"""Per-member identities: each member signs with its own pair keys, so a key holder cannot sign as another member
or as the goal broadcaster; the transports authenticate before queueing, bound each sender's inbox, rate-limit
each key expression, report floods, keep keyless processes off the links, and let a liveliness token without
authentic traffic expire."""

from __future__ import annotations

import json
import struct
import time
from pathlib import Path

import pytest

from formation_mpc.runtime import messages as m
from formation_mpc.runtime.keys import load_member_file, load_team_key, write_member_files
from formation_mpc.runtime.launch import BROADCASTER_ID, member_gate
from formation_mpc.runtime.transport import InProcBus

SECRET = bytes(range(32))
ROBOTS = list(range(7))
MEMBERS = [*ROBOTS, BROADCASTER_ID]
KEYS = {j: m.MemberKeys.derive(SECRET, j, MEMBERS) for j in MEMBERS}


def _round(sender: int, seq: int = 1, t: float = 1.0) -> m.RoundMessage:
    return m.RoundMessage(m.team_id("team"), sender, seq, t, (0.0, 1.0, 0.5, 0.0), (0.0, 0.0, 0.0),
                          (0.1, 0.2, 0.0), 3, 4, neighbours=[j for j in ROBOTS if j != sender])  # fmt: skip


def _goal(sender: int, seq: int = 1) -> m.GoalMessage:
    return m.GoalMessage(m.team_id("team"), sender, seq, 1.0, 5, 3, True)


def _decoder(me: int) -> m.Decoder:
    return m.Decoder("team", KEYS[me], 10.0, goal_sender=BROADCASTER_ID)


def _forge(signed: bytes, attacker: int) -> bytes:
    """What a member can make of a message it did not send: tags under its own pair keys, in every slot."""
    own = KEYS[attacker]
    tag = m._mac(next(iter(own.pairs.values())), signed)
    return signed + tag * (len(MEMBERS) - 1)


def _signed(msg: m.Message, sender: int) -> bytes:
    return m.encode(msg, KEYS[sender])[: -KEYS[sender].trailer_bytes]


def test_member_messages_carry_one_tag_per_receiver_and_decode_everywhere() -> None:
    data = m.encode(_round(2), KEYS[2])
    assert len(data) == m.HEADER_BYTES + m._ROUND_BODY.size + 4 * 6 + 16 * 7 == m.round_bytes(6, 8) == 380
    assert data[4] == m.MEMBER_VERSION
    older = bytearray(data)
    older[4] = 7  # a peer from before the neighbour lists
    assert _decoder(3).decode(bytes(older), 1.0) is m.Drop.BAD_VERSION
    for r in MEMBERS:
        if r != 2:
            assert _decoder(r).decode(data, 1.0) == _round(2), r
    with pytest.raises(ValueError, match="cannot sign as 3"):
        m.encode(_round(3), KEYS[2])  # its keys sign its own messages only


def test_a_key_holder_forging_another_robot_is_rejected_and_counted() -> None:
    signed = _signed(_round(2), 2)  # the bytes robot 2 would send, without its tags
    for attacker in (5, BROADCASTER_ID):
        forged = _forge(signed, attacker)
        for r in (0, 1, 3, 6):
            dec = _decoder(r)
            assert dec.decode(forged, 1.0) is m.Drop.BAD_MAC
            assert dec.drops[m.Drop.BAD_MAC] == 1
            assert dec.accepted == 0
    # the team-key format (any holder signs as anyone) is a different version: not accepted by members
    assert _decoder(0).decode(m.encode(_round(2), SECRET), 1.0) is m.Drop.BAD_VERSION
    assert m.Decoder("team", SECRET, 10.0).decode(m.encode(_round(2), KEYS[2]), 1.0) is m.Drop.BAD_VERSION


def test_goal_only_from_the_broadcaster() -> None:
    genuine = m.encode(_goal(BROADCASTER_ID), KEYS[BROADCASTER_ID])
    assert isinstance(_decoder(0).decode(genuine, 1.0), m.GoalMessage)
    dec = _decoder(0)
    own = m.encode(_goal(5), KEYS[5])  # a robot's authentic message, but a GOAL
    assert dec.decode(own, 1.0) is m.Drop.NOT_BROADCASTER
    forged = _forge(_signed(_goal(BROADCASTER_ID), BROADCASTER_ID), 5)  # a robot signing as the broadcaster
    assert dec.decode(forged, 1.0) is m.Drop.BAD_MAC
    assert dec.drops[m.Drop.NOT_BROADCASTER] == 1
    assert dec.drops[m.Drop.BAD_MAC] == 1
    assert dec.accepted == 0


def test_strangers_and_self_are_unknown_senders() -> None:
    stranger = m.MemberKeys.derive(SECRET, 99, [*MEMBERS, 99])
    dec = _decoder(0)
    # same length only with the same member count: a stranger of a larger team fails the length already
    assert dec.decode(m.encode(_round(99), stranger), 1.0) is m.Drop.BAD_LENGTH
    loop = _forge(_signed(_round(0), 0), 3)
    assert dec.decode(loop[:10] + struct.pack("<I", 0) + loop[14:], 1.0) in (m.Drop.UNKNOWN_SENDER, m.Drop.BAD_MAC)


def test_member_key_files_round_trip_and_hold_no_secret(tmp_path: Path) -> None:
    files = write_member_files(tmp_path / "keys", SECRET, MEMBERS)
    assert sorted(files) == sorted(MEMBERS)
    for j, f in files.items():
        assert f.stat().st_mode & 0o777 == 0o600
        keys, link = load_member_file(f)
        assert keys.me == j
        assert keys.pairs == KEYS[j].pairs
        assert isinstance(load_team_key(f), m.MemberKeys)
        assert link is not None
        assert link.user == f"m{j}"
        assert SECRET.hex() not in f.read_text()
    users = (tmp_path / "keys" / "link-users.txt").read_text().splitlines()
    assert len(users) == len(MEMBERS)
    assert (tmp_path / "keys" / "link-users.txt").stat().st_mode & 0o777 == 0o600
    assert json.loads(files[0].read_text())["pairs"].keys() == {str(j) for j in MEMBERS if j != 0}


# ------------------------------------------------------------------------------ gates on the in-process bus


def test_gate_on_the_bus_rejects_before_queueing_and_binds_the_channel() -> None:
    bus = InProcBus()
    t0 = bus.connect(0, member_gate(KEYS[0]))
    t2 = bus.connect(2, member_gate(KEYS[2]))
    t5 = bus.connect(5, member_gate(KEYS[5]))
    t2.publish_round(m.encode(_round(2), KEYS[2]))
    t5.publish_round(_forge(_signed(_round(2), 2), 5))  # 5 forges 2's message on its own channel
    t5.publish_round(m.encode(_goal(5), KEYS[5]))
    t5.publish_round(m.encode(_round(5), KEYS[5])[:100])  # cut short
    got = t0.receive()
    assert got == [m.encode(_round(2), KEYS[2])]  # only the authentic one took a slot
    gate = t0.gate
    assert gate.rejected[m.Drop.WRONG_CHANNEL] == 1
    assert gate.rejected[m.Drop.NOT_BROADCASTER] == 1
    assert gate.rejected[m.Drop.BAD_LENGTH] == 1
    assert gate.admitted == 1
    assert gate.last_heard.keys() == {2}
    del t2


def test_a_flooding_member_fills_only_its_own_inbox() -> None:
    bus = InProcBus(max_queue=50)
    rx = bus.connect(0, member_gate(KEYS[0]))
    loud, quiet = bus.connect(3, member_gate(KEYS[3])), bus.connect(1, member_gate(KEYS[1]))
    for k in range(20):
        quiet.publish_round(m.encode(_round(1, seq=k + 1), KEYS[1]))
        for j in range(100):
            loud.publish_round(m.encode(_round(3, seq=100 * k + j + 1), KEYS[3]))
    got = rx.receive()
    senders = [struct.unpack_from("<I", d, 10)[0] for d in got]
    assert senders.count(1) == 20  # every message of the quiet sender survives the loud one
    assert senders.count(3) == 50  # the loud one keeps its newest 50
    assert bus.overflowed(0) == 2000 - 50


def test_a_flood_is_detected_once_and_reported() -> None:
    warnings: list[float] = []
    gate = m.Gate("team", KEYS[0], goal_sender=BROADCASTER_ID, on_flood=warnings.append)
    for _k in range(3000):
        assert not gate.admit(b"FMPC" + bytes(228), None)
    assert gate.admit(m.encode(_round(2), KEYS[2]), 2)
    assert gate.floods == 1
    assert len(warnings) == 1
    assert warnings[0] > m.FLOOD_RATE
    report = gate.report()
    assert report["rejected"] == {"bad_version": 3000}
    assert report["peak_rejected_per_s"] >= 3000 or report["peak_rejected_per_s"] > m.FLOOD_RATE
    assert report["admitted"] == 1
    quiet = m.Gate("team", KEYS[0])
    for _ in range(50):
        quiet.admit(b"junk", None)
    assert quiet.floods == 0  # a few bad messages are not a flood


# ----------------------------------------------------------------------------------- Zenoh (loopback only)


def _poll(cond, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


@pytest.mark.network
def test_fake_liveliness_token_expires_within_a_second(tmp_path: Path) -> None:
    """Robot 2 dies; a rogue session at once declares robot 2's liveliness token. Without authentic traffic the
    token is not trusted: robot 0 drops robot 2 within a second (PEER_TTL_S after its last message). The same
    rogue keeps robot 2 alive to a transport that trusts tokens alone (peer_ttl_s None)."""
    import zenoh

    from formation_mpc.runtime.launch import PEER_TTL_S
    from formation_mpc.runtime.zenoh_transport import ZenohTransport, alive_key, free_loopback_ports, zenoh_config

    ports = free_loopback_ports(4)
    ep = [f"tcp/127.0.0.1:{p}" for p in ports]
    t0 = ZenohTransport("team", 0, ep[0], [], gate=member_gate(KEYS[0]), peer_ttl_s=PEER_TTL_S)
    naive = ZenohTransport("team", 1, ep[1], [ep[0]], gate=member_gate(KEYS[1]), peer_ttl_s=None)
    t2 = ZenohTransport("team", 2, ep[2], [ep[0], ep[1]], gate=member_gate(KEYS[2]))
    rogue = zenoh.open(zenoh_config(ep[3], [ep[0], ep[1]]))
    try:
        assert _poll(lambda: 2 in t0.alive_peers() and 2 in naive.alive_peers(), 10.0)
        seq = 0
        end = time.monotonic() + 1.0
        while time.monotonic() < end:  # robot 2 runs: its messages reach 0
            seq += 1
            t2.publish_round(m.encode(_round(2, seq=seq), KEYS[2]))
            t0.publish_round(m.encode(_round(0, seq=seq), KEYS[0]))
            time.sleep(0.01)
        assert 2 in t0.alive_peers()
        token = rogue.liveliness().declare_token(alive_key("team", 2))
        t2.close()
        died = time.monotonic()
        gone = None
        while time.monotonic() - died < 3.0:
            t0.publish_round(m.encode(_round(0, seq=seq), KEYS[0]))
            seq += 1
            if 2 not in t0.alive_peers():
                gone = time.monotonic() - died
                break
            time.sleep(0.01)
        assert gone is not None
        assert gone < 1.0, gone
        assert 2 in naive.alive_peers()  # the token alone would keep it alive
        token.undeclare()
    finally:
        rogue.close()
        for t in (t0, naive, t2):
            t.close()


@pytest.mark.network
def test_links_need_the_team_credentials_and_key_expressions_are_rate_limited(tmp_path: Path) -> None:
    """A process without the team's link credentials gets no session: nothing it publishes reaches a member. A
    linked process that floods one key expression is rate-limited there (counted, reported as a flood), while an
    authentic member on another key expression loses nothing. (It floods its own member's key expression:
    the access control drops its puts on any other one on arrival, see the next test.)"""
    import zenoh

    from formation_mpc.runtime.keys import link_credentials
    from formation_mpc.runtime.zenoh_transport import ZenohTransport, free_loopback_ports, round_key, zenoh_config

    files = write_member_files(tmp_path / "keys", SECRET, MEMBERS)
    ports = free_loopback_ports(4)
    ep = [f"tcp/127.0.0.1:{p}" for p in ports]
    t0 = ZenohTransport("team", 0, ep[0], [], gate=member_gate(KEYS[0]), credentials=link_credentials(files[0]))
    t1 = ZenohTransport(
        "team", 1, ep[1], [ep[0]], gate=member_gate(KEYS[1]), credentials=link_credentials(files[1]), block=True
    )  # the flood shares this process: no drops at the sender
    outsider = zenoh.open(zenoh_config(ep[2], [ep[0]]))  # no credentials
    insider = zenoh.open(zenoh_config(ep[3], [ep[0]], credentials=link_credentials(files[6])))
    try:
        assert _poll(lambda: 1 in t0.alive_peers(), 10.0)
        time.sleep(0.5)
        out_pub = outsider.declare_publisher(round_key("team", 2))
        in_pub = insider.declare_publisher(round_key("team", 6))
        junk = b"FMPC" + bytes(228)
        for k in range(3000):
            out_pub.put(junk)
            in_pub.put(junk)
            if k % 30 == 0:
                t1.publish_round(m.encode(_round(1, seq=k + 1), KEYS[1]))
        time.sleep(0.5)
        got = t0.receive()
        senders = [struct.unpack_from("<I", d, 10)[0] for d in got]
        assert senders == [1] * 100  # every authentic message, nothing else
        gate = t0.gate
        assert gate.rejected[m.Drop.WRONG_CHANNEL] == 0  # the outsider's junk never arrived
        rejected = gate.rejected[m.Drop.BAD_VERSION] + gate.rejected[m.Drop.RATE_LIMITED]
        assert 0 < rejected <= 3000  # the insider's junk did, and was rejected before queueing
        assert t0.rate_limited + gate.rejected[m.Drop.BAD_VERSION] == rejected
        assert gate.floods >= 1
    finally:
        outsider.close()
        insider.close()
        t0.close()
        t1.close()


@pytest.mark.network
def test_access_control_lets_a_link_user_put_only_on_its_own_key_expressions(tmp_path: Path) -> None:
    """Processes with robot 3's link credentials (and its keys) link to the team, one of them under the Zenoh id
    of robot 5's key file, but the members' Zenoh access-control rules drop on arrival whatever they put on
    robot 5's key expressions, on the goal broadcaster's (GOAL) or on wildcards, and their liveliness token for
    robot 6; what robot 3 may do (put on its own key expressions, declare its own token) still goes through.
    A member's listening session only receives: a process that dials it gets none of the team's messages."""
    import zenoh

    from formation_mpc.runtime.keys import LinkCredentials, link_credentials
    from formation_mpc.runtime.zenoh_transport import (
        ZenohTransport,
        alive_key,
        free_loopback_ports,
        pose_key,
        round_key,
        zenoh_config,
    )

    files = write_member_files(tmp_path / "keys", SECRET, MEMBERS)
    ep = [f"tcp/127.0.0.1:{p}" for p in free_loopback_ports(3)]
    members = {
        0: ZenohTransport("team", 0, ep[0], [ep[1]], gate=member_gate(KEYS[0]), credentials=link_credentials(files[0])),
        1: ZenohTransport("team", 1, ep[1], [ep[0]], gate=member_gate(KEYS[1]), credentials=link_credentials(files[1])),
        5: ZenohTransport(
            "team", 5, ep[2], [ep[0], ep[1]], gate=member_gate(KEYS[5]), credentials=link_credentials(files[5])
        ),
    }
    own = link_credentials(files[3])
    assert own is not None
    assert own.member == 3
    assert len(own.zids) == len(MEMBERS)
    creds = LinkCredentials(own.user, own.password, own.users_file)  # robot 3's user name and password
    rogue, listener = (zenoh.open(zenoh_config(None, [ep[0], ep[1]], credentials=creds)) for _ in "ab")
    conf = zenoh_config(None, [ep[0], ep[1]], credentials=creds)
    conf.insert_json5("id", json.dumps(dict(own.zids)[5]))
    imposter = zenoh.open(conf)
    sessions = [rogue, listener, imposter]
    try:

        def linked() -> bool:
            return (
                {1, 5} <= members[0].alive_peers()
                and {0, 5} <= members[1].alive_peers()
                and all(len(list(s.info.peers_zid())) >= 2 for s in sessions)
            )

        assert _poll(linked, 10.0)
        heard: list[str] = []
        listener.declare_subscriber("fmpc/team/**", lambda s: heard.append(str(s.key_expr)))
        tokens = [rogue.liveliness().declare_token(alive_key("team", k)) for k in (6, 3)]
        time.sleep(0.5)
        forged = m.encode(_round(3), KEYS[3])  # robot 3's authentic message, on key expressions not its own
        for seq, session in ((2, rogue), (3, imposter)):
            for key in (round_key("team", 5), pose_key("team", 5), round_key("team", BROADCASTER_ID),
                        pose_key("team", BROADCASTER_ID), round_key("team", "*"), "fmpc/team/**"):  # fmt: skip
                session.put(key, forged)
            session.put(round_key("team", 3), m.encode(_round(3, seq=seq), KEYS[3]))  # its own: allowed
        for i in (0, 1, 5):
            members[i].publish_round(m.encode(_round(i), KEYS[i]))
        time.sleep(0.5)
        for i, expected in ((0, [1, 3, 3, 5]), (1, [0, 3, 3, 5])):
            got = members[i].receive()
            senders = sorted(struct.unpack_from("<I", d, 10)[0] for d in got)
            assert senders == expected, (i, senders)  # robot 3's own puts and the members', nothing else
            assert sum(members[i].gate.rejected.values()) == 0  # the rest never reached the gate
            assert members[i]._peers & {3, 6} == {3}  # its own token only
        assert heard == []  # dialling a member's listening session yields none of the team's messages
        for token in tokens:
            token.undeclare()
    finally:
        for s in sessions:
            s.close()
        for t in members.values():
            t.close()


def test_member_sessions_get_the_team_rules_by_role(tmp_path: Path) -> None:
    """With a member key file: a receiving session listens only and names peers by user name alone, a sending
    one dials only and takes no message, a single session takes its member's Zenoh id; gossip is off in all.
    Client mode (a router's rules apply) and credentials without the team's ids get no rules."""
    from formation_mpc.runtime.keys import LinkCredentials, link_credentials
    from formation_mpc.runtime.zenoh_transport import zenoh_config

    files = write_member_files(tmp_path / "keys", SECRET, MEMBERS)
    creds = link_credentials(files[2])
    assert creds is not None

    def get(conf, key):
        return json.loads(conf.get_json(key))

    def conf(role: str, **kw):
        return zenoh_config("tcp/127.0.0.1:7001", ["tcp/127.0.0.1:7002"], credentials=creds, team="team", role=role,
                            **kw)  # fmt: skip

    rx, tx, both = conf("receive"), conf("send"), conf("both")
    assert get(rx, "listen/endpoints") == ["tcp/127.0.0.1:7001"]
    assert get(rx, "connect/endpoints") == []
    assert get(tx, "listen/endpoints") == []
    assert get(tx, "connect/endpoints") == ["tcp/127.0.0.1:7002"]
    for c in (rx, tx, both):
        assert get(c, "access_control/enabled") is True
        assert get(c, "access_control/default_permission") == "deny"
        assert get(c, "scouting/gossip/enabled") is False
    rx_subjects = [s for s in get(rx, "access_control/subjects") if s.get("zids")]
    assert rx_subjects == []  # a receiving session knows its peers by user name only
    assert {s["id"] for s in get(rx, "access_control/subjects")} == {"anyone", *(f"user-{k}" for k in MEMBERS)}
    tx_rules = get(tx, "access_control/rules")
    assert not any("put" in r["messages"] or "liveliness_token" in r["messages"]
                   for r in tx_rules if "ingress" in r["flows"])  # fmt: skip
    assert get(both, "id") == dict(creds.zids)[2]
    assert len([s for s in get(both, "access_control/subjects") if s.get("zids")]) == len(MEMBERS)
    assert get(conf("both", mode="client"), "access_control/enabled") is False
    plain = LinkCredentials(creds.user, creds.password, creds.users_file)
    assert get(zenoh_config(None, [], credentials=plain, team="team"), "access_control/enabled") is False
    with pytest.raises(ValueError, match="role must be one of"):
        conf("listen")
