"""Transports: the in-process bus, fault injection, and Zenoh on loopback (with real peer processes)."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from formation_mpc.runtime import zenoh_transport
from formation_mpc.runtime.messages import (
    Decoder,
    Drop,
    Kind,
    PoseMessage,
    RoundMessage,
    encode_pose,
    encode_round,
    team_id,
)
from formation_mpc.runtime.transport import FaultyTransport, InProcBus, Transport, TransportError
from formation_mpc.runtime.zenoh_transport import ZenohTransport, free_loopback_ports, loopback_endpoint

KEY = bytes(range(32))
TEAM = "tteam"
TID = team_id(TEAM)


def rmsg(sender: int, seq: int, t: float = 0.0) -> RoundMessage:
    return RoundMessage(TID, sender, seq, t, (0.1 * sender, 1.0, 0.5, 0.0), (0.0, 0.0, 0.0), (1.0, 2.0, 0.0), 0, seq)


def pmsg(sender: int, seq: int, t: float = 0.0) -> PoseMessage:
    return PoseMessage(TID, sender, seq, t, (float(sender), 0.0, 0.0), (0.1, 0.0))


def poll(cond: Callable[[], bool], timeout_s: float, step_s: float = 0.005) -> bool:
    """Returns True as soon as cond() holds, False after timeout_s (a bounded wait)."""
    deadline = time.monotonic() + timeout_s
    while True:
        if cond():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(step_s)


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


# ---- in-process bus ---------------------------------------------------------------------------------------


def test_inproc_delivers_to_every_other_node_in_order() -> None:
    bus = InProcBus()
    nodes = [bus.connect(i) for i in range(3)]
    assert all(isinstance(n, Transport) for n in nodes)
    for n in nodes:
        n.publish_round(encode_round(rmsg(n.agent_id, 1), KEY))
        n.publish_pose(encode_pose(pmsg(n.agent_id, 2), KEY))
    for n in nodes:
        dec = Decoder(TEAM, KEY, 1.0)
        got = [dec.decode(b, 0.0) for b in n.receive()]
        others = [i for i in range(3) if i != n.agent_id]
        assert got == [m for i in others for m in (rmsg(i, 1), pmsg(i, 2))]
        assert n.receive() == []
        assert n.alive_peers() == set(others)


def test_inproc_drop_statistics_for_a_fixed_seed() -> None:
    n_msgs, p = 5000, 0.2

    def run(seed: int) -> list[list[int]]:
        bus = InProcBus(drop_p=p, seed=seed, max_queue=2 * n_msgs)
        sender, *receivers = (bus.connect(i) for i in range(3))
        for k in range(n_msgs):
            sender.publish_round(k.to_bytes(4, "little"))
        return [[int.from_bytes(b, "little") for b in r.receive()] for r in receivers]

    first = run(seed=11)
    sigma = (n_msgs * p * (1 - p)) ** 0.5
    for got in first:
        assert abs(len(got) - n_msgs * (1 - p)) < 5 * sigma
        assert got == sorted(got)  # no delay: order kept
    assert first[0] != first[1]  # each link loses its own messages
    assert run(seed=11) == first  # reproducible
    assert run(seed=12) != first


def test_faulty_transport_counts_and_probability_extremes() -> None:
    bus = InProcBus()
    a, b = bus.connect(0), bus.connect(1)
    lossy = FaultyTransport(b, 0.5, 0.0, random.Random(3))
    none_lost = FaultyTransport(bus.connect(2), 0.0, 0.0, random.Random(3))
    for k in range(1000):
        a.publish_round(bytes([k % 256]))
    assert len(lossy.receive()) == lossy.delivered
    assert lossy.dropped + lossy.delivered == 1000
    assert 400 < lossy.dropped < 600
    assert len(none_lost.receive()) == 1000
    all_lost = FaultyTransport(bus.connect(3), 1.0, 0.0, random.Random(3))
    a.publish_round(b"x")
    assert all_lost.receive() == []
    assert all_lost.dropped == 1
    with pytest.raises(ValueError, match="drop_p"):
        FaultyTransport(b, 1.5, 0.0, random.Random(0))
    with pytest.raises(ValueError, match="delay_s"):
        InProcBus(delay_s=-1.0)


def test_inproc_delay_releases_after_delay_on_the_given_clock() -> None:
    clock = FakeClock()
    bus = InProcBus(delay_s=0.5, clock=clock)
    a, b = bus.connect(0), bus.connect(1)
    a.publish_round(b"m0")
    assert b.receive() == []  # drained at t = 0, held until 0.5
    clock.t = 0.2
    a.publish_round(b"m1")
    assert b.receive() == []  # m1 drained at 0.2, held until 0.7
    clock.t = 0.49
    assert b.receive() == []
    clock.t = 0.5
    assert b.receive() == [b"m0"]
    clock.t = 0.7
    assert b.receive() == [b"m1"]
    assert b.receive() == []


def test_jitter_keeps_every_message_within_the_window() -> None:
    clock = FakeClock()
    bus = InProcBus()
    a = bus.connect(0)
    b = FaultyTransport(bus.connect(1), 0.0, 0.1, random.Random(5), clock, jitter_s=0.2)
    for k in range(200):
        a.publish_round(bytes([k]))
    released: dict[int, float] = {}
    for step in range(400):
        clock.t = step * 0.001
        for data in b.receive():
            released[data[0]] = clock.t
    assert sorted(released) == list(range(200))
    assert min(released.values()) >= 0.1
    assert max(released.values()) <= 0.3 + 0.001
    assert list(released) != sorted(released)  # jitter reorders


def test_inproc_kill_is_seen_by_peers_and_rejoin_works() -> None:
    bus = InProcBus()
    n0, n1, n2 = (bus.connect(i) for i in range(3))
    n0.publish_round(b"before")
    bus.kill(2)
    assert n0.alive_peers() == {1}
    assert n1.alive_peers() == {0}
    assert n2.receive() == []  # its queued messages died with it
    assert n2.alive_peers() == set()
    n2.publish_round(b"ghost")  # a dead node's object cannot send
    n0.publish_round(b"after")
    assert n1.receive() == [b"before", b"after"]
    with pytest.raises(ValueError, match="already connected"):
        bus.connect(1)
    n2_again = bus.connect(2)
    assert n0.alive_peers() == {1, 2}
    n2.publish_round(b"old object")
    n2_again.publish_round(b"new object")
    assert n0.receive() == [b"new object"]
    n1.close()
    assert n0.alive_peers() == {2}
    assert bus.alive() == {0, 2}


def test_inproc_buffer_drops_oldest_when_full() -> None:
    bus = InProcBus(max_queue=10)
    a, b = bus.connect(0), bus.connect(1)
    for k in range(25):
        a.publish_round(bytes([k]))
    assert b.receive() == [bytes([k]) for k in range(15, 25)]
    assert bus.overflowed(1) == 15


def test_inproc_is_thread_safe() -> None:
    bus = InProcBus(max_queue=100_000)
    nodes = [bus.connect(i) for i in range(3)]
    reader = bus.connect(9)
    n_each = 2000
    received: list[bytes] = []
    stop = threading.Event()

    def publish(node: Transport) -> None:
        for k in range(n_each):
            node.publish_round(bytes([node.agent_id]) + k.to_bytes(4, "little"))

    def read() -> None:
        while not stop.is_set():
            received.extend(reader.receive())

    threads = [threading.Thread(target=publish, args=(n,)) for n in nodes]
    reader_thread = threading.Thread(target=read)
    reader_thread.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    stop.set()
    reader_thread.join(timeout=30)
    received.extend(reader.receive())
    assert len(received) == 3 * n_each
    for i in range(3):
        seqs = [int.from_bytes(b[1:], "little") for b in received if b[0] == i]
        assert seqs == list(range(n_each))


def _waiter(tr: Transport, timeout_s: float, senders: set[int] | None = None) -> tuple[threading.Thread, list[float]]:
    """Runs tr.wait(timeout_s, senders) on a started thread; the list gets how long it blocked [s]."""
    took: list[float] = []

    def run() -> None:
        t0 = time.monotonic()
        tr.wait(timeout_s, senders)
        took.append(time.monotonic() - t0)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th, took


def _blocked(th: threading.Thread) -> bool:
    """True if th is still blocked 0.1 s from now (its wait of 30 s has neither returned nor timed out)."""
    time.sleep(0.1)
    return th.is_alive()


def test_inproc_wait_wakes_on_a_message_and_loses_none_sent_before_it() -> None:
    bus = InProcBus()
    a, b = bus.connect(0), bus.connect(1)
    a.publish_round(b"early")  # between b's last receive and its wait: the wait does not block
    t0 = time.monotonic()
    b.wait(30.0)
    assert time.monotonic() - t0 < 5.0
    assert b.receive() == [b"early"]
    t0 = time.monotonic()
    b.wait(0.05)
    assert time.monotonic() - t0 >= 0.05  # nothing came: the timeout
    th, took = _waiter(b, 30.0)
    assert _blocked(th)
    a.publish_pose(b"now")
    th.join(timeout=10)
    assert not th.is_alive()
    assert took[0] < 10.0
    assert b.receive() == [b"now"]


def test_inproc_wait_for_senders_wakes_once_all_of_them_were_heard() -> None:
    bus = InProcBus()
    n0, n1, n2, n3 = (bus.connect(i) for i in range(4))
    t0 = time.monotonic()
    n1.wait(30.0, {0, 2})
    assert time.monotonic() - t0 < 5.0  # 2 and 3 joined since 1 did: that wakes its first wait
    th, took = _waiter(n1, 30.0, {0, 2})
    n0.publish_round(b"0")
    n3.publish_round(b"3")  # not waited for
    assert _blocked(th)
    n2.publish_round(b"2")
    th.join(timeout=10)
    assert not th.is_alive()
    assert took[0] < 10.0
    assert n1.receive() == [b"0", b"3", b"2"]
    # what came since the last receive counts: only 2 is still awaited
    n0.publish_round(b"0 again")
    th, took = _waiter(n1, 30.0, {0, 2})
    assert _blocked(th)
    n2.publish_pose(b"2 again")
    th.join(timeout=10)
    assert not th.is_alive()
    n1.receive()
    t0 = time.monotonic()
    n1.wait(0.05, {0})
    assert time.monotonic() - t0 >= 0.05  # received already: sender 0 is awaited anew


def test_inproc_wait_wakes_when_a_peer_joins_or_leaves_or_the_node_closes() -> None:
    bus = InProcBus()
    n0, n1, _ = (bus.connect(i) for i in range(3))
    n1.wait(30.0, {0})  # (returns at once: 2 joined since 1 did)
    th, _ = _waiter(n1, 30.0, {0})
    assert _blocked(th)
    bus.kill(2)
    th.join(timeout=10)
    assert not th.is_alive()
    th, _ = _waiter(n1, 30.0, {0})
    assert _blocked(th)
    n2_again = bus.connect(2)
    th.join(timeout=10)
    assert not th.is_alive()
    n2_again.close()  # a leave while nobody waits: the next wait does not block, the one after it does
    t0 = time.monotonic()
    n1.wait(30.0, {0})
    assert time.monotonic() - t0 < 5.0
    t0 = time.monotonic()
    n1.wait(0.05, {0})
    assert time.monotonic() - t0 >= 0.05
    # the node itself leaves while it waits (closed, or killed by the bus): it wakes; after that its waits sleep
    # out their timeout (no busy loop), though a message had come for it before it left
    n1.wait(0.0, {2})  # (the leaves above woke it already)
    th, _ = _waiter(n1, 30.0, {2})
    n0.publish_round(b"before 1 left")
    assert _blocked(th)
    n1.close()
    th.join(timeout=10)
    assert not th.is_alive()
    n1 = bus.connect(1)
    n0.wait(0.0, {2})
    th, _ = _waiter(n0, 30.0, {2})
    n1.publish_round(b"before 0 left")
    assert _blocked(th)
    bus.kill(0)
    th.join(timeout=10)
    assert not th.is_alive()
    for gone in (n0, n1):
        if gone is n1:
            n1.close()
        for senders in (None, {2}):
            t0 = time.monotonic()
            gone.wait(0.05, senders)
            assert time.monotonic() - t0 >= 0.05


# ---- Zenoh ------------------------------------------------------------------------------------------------


def collect(tr: Transport, dec: Decoder, out: list[object], now: Callable[[], float]) -> int:
    """Decodes what `tr` received into `out`; returns len(out)."""
    out.extend(dec.decode(data, now()) for data in tr.receive())
    return len(out)


PEER_SCRIPT = textwrap.dedent(
    """
    import sys, time
    from formation_mpc.runtime.keys import load_team_key
    from formation_mpc.runtime.messages import PoseMessage, SequenceCounter, encode_pose, team_id
    from formation_mpc.runtime.zenoh_transport import ZenohTransport, loopback_endpoint
    team, agent, listen, connect = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    lease_ms = int(sys.argv[5])
    key = load_team_key()  # from FMPC_TEAM_KEY
    tr = ZenohTransport(team, agent, loopback_endpoint(listen), [loopback_endpoint(connect)], lease_ms=lease_ms)
    seq = SequenceCounter(1)
    deadline = time.monotonic() + 30.0  # never outlive a crashed test
    while time.monotonic() < deadline:
        msg = PoseMessage(team_id(team), agent, seq.next(), time.time(), (1.0, 2.0, 0.5), (0.1, 0.0))
        tr.publish_pose(encode_pose(msg, key))
        time.sleep(0.02)
    tr.close()
    """
)

ROGUE_SCRIPT = textwrap.dedent(
    """
    import secrets, sys, time
    from formation_mpc.runtime.messages import PoseMessage, RoundMessage, encode_pose, encode_round, team_id
    from formation_mpc.runtime.zenoh_transport import ZenohTransport, loopback_endpoint
    team, claimed, listen, connect = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    # No team key: the rogue signs with a random one and impersonates agent `claimed`, without a token.
    tr = ZenohTransport(team, claimed, loopback_endpoint(listen), [loopback_endpoint(connect)], announce=False)
    fake_key = secrets.token_bytes(32)
    deadline = time.monotonic() + 30.0
    k = 0
    while time.monotonic() < deadline:
        seq = 2**64 - 1 - k  # tries to poison the replay window
        r = RoundMessage(team_id(team), claimed, seq, time.time(), (9.0, 9.0, 9.0, 9.0), (0, 0, 0), (0, 0, 0), 0, 0)
        tr.publish_round(encode_round(r, fake_key))
        tr.publish_pose(encode_pose(PoseMessage(team_id(team), claimed, seq, time.time(), (0, 0, 0), (0, 0)), fake_key))
        k += 1
        time.sleep(0.01)
    tr.close()
    """
)


@pytest.fixture
def zenoh_factory() -> Iterator[Callable[..., ZenohTransport]]:
    """Yields a ZenohTransport factory; every transport made is closed afterwards."""
    made: list[ZenohTransport] = []

    def make(*args: Any, **kw: Any) -> ZenohTransport:
        tr = ZenohTransport(*args, **kw)
        made.append(tr)
        return tr

    try:
        yield make
    finally:
        for tr in made:
            tr.close()


@pytest.fixture
def spawn() -> Iterator[Callable[..., subprocess.Popen[bytes]]]:
    """Yields a factory of `python -c SCRIPT args` subprocesses; all are killed and reaped afterwards."""
    procs: list[subprocess.Popen[bytes]] = []

    def start(script: str, *args: object) -> subprocess.Popen[bytes]:
        env = dict(os.environ, FMPC_TEAM_KEY=KEY.hex())
        proc = subprocess.Popen(
            [sys.executable, "-c", script, *map(str, args)],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        procs.append(proc)
        return proc

    try:
        yield start
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=10)
            if proc.stderr is not None:
                proc.stderr.close()


def _stderr_if_dead(proc: subprocess.Popen[bytes]) -> str:
    if proc.poll() is None or proc.stderr is None:
        return ""
    return proc.stderr.read().decode(errors="replace")[-2000:]


@pytest.mark.network
def test_zenoh_two_transports_exchange_round_messages(zenoh_factory: Callable[..., ZenohTransport]) -> None:
    pa, pb = free_loopback_ports(2)
    a = zenoh_factory(TEAM, 1, loopback_endpoint(pa), [])
    b = zenoh_factory(TEAM, 2, loopback_endpoint(pb), [loopback_endpoint(pa)])
    assert isinstance(a, Transport)
    assert poll(lambda: a.alive_peers() == {2} and b.alive_peers() == {1}, 10.0)

    sent = [rmsg(1, seq, t=50.0) for seq in range(1, 51)]
    for m in sent:
        a.publish_round(encode_round(m, KEY))
    b.publish_pose(encode_pose(pmsg(2, 1, t=50.0), KEY))
    dec_b, dec_a = Decoder(TEAM, KEY, 5.0), Decoder(TEAM, KEY, 5.0)
    got_b: list[object] = []
    got_a: list[object] = []
    assert poll(lambda: collect(b, dec_b, got_b, lambda: 50.0) >= 50, 10.0)
    assert poll(lambda: collect(a, dec_a, got_a, lambda: 50.0) >= 1, 10.0)
    assert got_b == sent  # all arrive, in order, bit-exact
    assert got_a == [pmsg(2, 1, t=50.0)]  # a's own 50 rounds are not delivered to a
    assert sum(dec_b.drops.values()) == 0

    # An oversized payload is discarded in the callback, before it is copied or queued.
    b.publish_round(bytes(zenoh_transport.MAX_PAYLOAD_BYTES + 1))
    assert poll(lambda: a.oversized == 1, 10.0)
    assert a.receive() == []

    b.close()  # a graceful leave is seen, too
    assert poll(lambda: a.alive_peers() == set(), 5.0)
    b.publish_round(b"after close")  # a no-op, as the protocol says


@pytest.mark.network
def test_zenoh_listen_port_in_use_is_a_clear_error(zenoh_factory: Callable[..., ZenohTransport]) -> None:
    (port,) = free_loopback_ports(1)
    zenoh_factory(TEAM, 1, loopback_endpoint(port), [])
    with pytest.raises(TransportError, match="cannot open a Zenoh session listening on"):
        zenoh_factory(TEAM, 2, loopback_endpoint(port), [])
    with pytest.raises(ValueError, match="connect_endpoints must be a list"):
        zenoh_factory(TEAM, 3, None, loopback_endpoint(port))


@pytest.mark.network
def test_zenoh_peer_process_seen_alive_then_gone_after_sigkill(
    zenoh_factory: Callable[..., ZenohTransport],
    spawn: Callable[..., subprocess.Popen[bytes]],
    record_property: Callable[[str, object], None],
) -> None:
    pa, pb = free_loopback_ports(2)
    a = zenoh_factory(TEAM, 1, loopback_endpoint(pa), [])
    proc = spawn(PEER_SCRIPT, TEAM, 7, pb, pa, 1000)
    assert poll(lambda: 7 in a.alive_peers(), 20.0), _stderr_if_dead(proc)
    # Its authenticated pose broadcasts arrive too (the key reached it through FMPC_TEAM_KEY).
    dec = Decoder(TEAM, KEY, 5.0)
    poses: list[object] = []
    assert poll(lambda: collect(a, dec, poses, time.time) >= 3, 10.0)
    assert all(isinstance(m, PoseMessage) and m.sender == 7 for m in poses)
    assert dec.last_sequence(7, Kind.POSE) is not None

    proc.send_signal(signal.SIGKILL)
    t_kill = time.monotonic()
    assert poll(lambda: 7 not in a.alive_peers(), 10.0, step_s=0.001)
    seen_gone_s = time.monotonic() - t_kill
    record_property("liveliness_leave_after_sigkill_s", seen_gone_s)
    print(f"\nliveliness: SIGKILLed peer seen gone after {seen_gone_s * 1e3:.1f} ms")
    proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL


@pytest.mark.network
def test_zenoh_rogue_process_yields_only_bad_mac_drops(
    zenoh_factory: Callable[..., ZenohTransport], spawn: Callable[..., subprocess.Popen[bytes]]
) -> None:
    pa, pb, pc = free_loopback_ports(3)
    victim = zenoh_factory(TEAM, 1, loopback_endpoint(pa), [])
    dec = Decoder(TEAM, KEY, 5.0)
    rogue = spawn(ROGUE_SCRIPT, TEAM, 3, pb, pa)

    def pump() -> int:
        now = time.time()
        for data in victim.receive():
            assert isinstance(dec.decode(data, now), Drop)
        return dec.drops[Drop.BAD_MAC]

    assert poll(lambda: pump() >= 40, 20.0), _stderr_if_dead(rogue)
    rogue.send_signal(signal.SIGKILL)
    rogue.wait(timeout=10)
    pump()
    assert dec.accepted == 0
    assert {r: n for r, n in dec.drops.items() if n} == {Drop.BAD_MAC: dec.drops[Drop.BAD_MAC]}
    assert victim.alive_peers() == set()  # the rogue declared no token
    assert dec.last_sequence(3, Kind.ROUND) is None
    assert dec.last_sequence(3, Kind.POSE) is None

    # The real agent 3 joins: its first message, with a small sequence number, is accepted.
    real = zenoh_factory(TEAM, 3, loopback_endpoint(pc), [loopback_endpoint(pa)])
    assert poll(lambda: victim.alive_peers() == {3}, 10.0)
    got: list[object] = []
    seqs = iter(range(1, 10_000))

    def pump_real() -> int:
        real.publish_round(encode_round(rmsg(3, next(seqs), t=time.time()), KEY))
        return collect(victim, dec, got, time.time)

    assert poll(lambda: pump_real() >= 1, 10.0, step_s=0.02)
    assert isinstance(got[0], RoundMessage)
    assert got[0].sender == 3
    assert got[0].seq < 1000
    assert all(isinstance(m, RoundMessage) for m in got)


@pytest.mark.network
def test_zenoh_hung_peer_leaves_after_its_lease_and_rejoins_when_resumed(
    zenoh_factory: Callable[..., ZenohTransport],
    spawn: Callable[..., subprocess.Popen[bytes]],
    record_property: Callable[[str, object], None],
) -> None:
    # SIGSTOP freezes the peer with its sockets open: only the lease (500 ms, announced by the peer) reveals it.
    pa, pb = free_loopback_ports(2)
    a = zenoh_factory(TEAM, 1, loopback_endpoint(pa), [], lease_ms=500)
    proc = spawn(PEER_SCRIPT, TEAM, 8, pb, pa, 500)
    assert poll(lambda: 8 in a.alive_peers(), 20.0), _stderr_if_dead(proc)
    proc.send_signal(signal.SIGSTOP)
    t_stop = time.monotonic()
    assert poll(lambda: 8 not in a.alive_peers(), 10.0, step_s=0.002)
    gone_s = time.monotonic() - t_stop
    proc.send_signal(signal.SIGCONT)
    t_cont = time.monotonic()
    assert poll(lambda: 8 in a.alive_peers(), 10.0, step_s=0.002)
    back_s = time.monotonic() - t_cont
    record_property("liveliness_leave_after_sigstop_s", gone_s)
    record_property("liveliness_rejoin_after_sigcont_s", back_s)
    print(f"\nliveliness: SIGSTOPped peer (lease 500 ms) gone after {gone_s * 1e3:.0f} ms, back {back_s * 1e3:.0f} ms")
    # After resuming, its messages flow again and pass the decoder (its sequence numbers kept increasing).
    dec = Decoder(TEAM, KEY, 5.0)
    a.receive()  # discard what queued before the check
    poses: list[object] = []
    assert poll(lambda: collect(a, dec, poses, time.time) >= 3, 10.0)
    assert all(isinstance(m, PoseMessage) and m.sender == 8 for m in poses)
