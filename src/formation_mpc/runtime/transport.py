"""The transport protocol a robot node talks through, an in-process bus, and a fault-injection wrapper.

A transport moves byte strings (the authenticated messages of `messages`) between the nodes of one team and
reports which peers are alive. Given a `messages.Gate`, it authenticates every message on its receiving side
before the message takes a slot in the inbox (so forgeries cost a tag check, not a slot); it does not decode or
order anything: a node feeds `receive()` into its `messages.Decoder`. The inbox is bounded *per sender*, so one
sender (even an authentic one) that floods loses its own oldest messages, not the others'. Peers are identified
by their agent id (u32).
"""

from __future__ import annotations

import heapq
import itertools
import math
import operator
import random
import threading
import time
from collections import deque
from collections.abc import Callable, Collection
from typing import Protocol, runtime_checkable

from formation_mpc.errors import RunError
from formation_mpc.runtime.messages import Gate

#: Messages a transport buffers per sender between two `receive()` calls before dropping that sender's oldest.
DEFAULT_MAX_QUEUE = 1024


class TransportError(RunError):
    """A transport could not be set up; the message names the setting and the fix."""


@runtime_checkable
class Transport(Protocol):
    """What a node needs from its middleware. Publishing after `close()` is a silent no-op."""

    @property
    def agent_id(self) -> int:
        """This node's agent id (u32)."""
        ...

    def publish_round(self, data: bytes) -> None:
        """Sends one encoded ROUND message to the team."""
        ...

    def publish_pose(self, data: bytes) -> None:
        """Sends one encoded POSE message to the team."""
        ...

    def receive(self) -> list[bytes]:
        """Returns the messages of other nodes that arrived since the last call, oldest first; never blocks."""
        ...

    def alive_peers(self) -> set[int]:
        """Returns the ids of the other nodes currently seen alive (on Zenoh: through liveliness tokens)."""
        ...

    def close(self) -> None:
        """Leaves the team (peers see this node go) and releases resources; idempotent."""
        ...


def check_agent_id(agent_id: object) -> int:
    """Returns `agent_id` if it is an int in [0, 2³² − 1]; else ValueError."""
    if isinstance(agent_id, bool) or not isinstance(agent_id, int) or not 0 <= agent_id <= 0xFFFF_FFFF:
        raise ValueError(f"agent_id must be an integer in [0, 4294967295], got {agent_id!r}")
    return agent_id


_ARRIVAL = operator.itemgetter(0)


class _Inbox:
    """Bounded FIFOs, one per sender, each dropping its oldest entry when full (counted in `overflowed`);
    `drain` returns everything in arrival order."""

    def __init__(self, max_queue: int) -> None:
        if isinstance(max_queue, bool) or not isinstance(max_queue, int) or max_queue < 1:
            raise ValueError(f"max_queue must be an integer >= 1, got {max_queue!r}")
        self.queues: dict[int, deque[tuple[int, bytes]]] = {}
        self.max_queue = max_queue
        self.overflowed = 0
        self._order = itertools.count()

    def put(self, data: bytes, sender: int = -1) -> None:
        q = self.queues.get(sender)
        if q is None:
            q = self.queues[sender] = deque()
        if len(q) >= self.max_queue:
            q.popleft()
            self.overflowed += 1
        q.append((next(self._order), data))

    def drain(self) -> list[bytes]:
        if not self.queues:
            return []
        if len(self.queues) == 1:
            out = [d for _, d in next(iter(self.queues.values()))]
        else:  # each queue is in arrival order: a sort by arrival number merges them (C's sort beats heapq.merge)
            out = [d for _, d in sorted(itertools.chain.from_iterable(self.queues.values()), key=_ARRIVAL)]
        self.queues.clear()
        return out


class InProcBus:
    """A team's shared medium inside one process: every message published reaches every other connected node.

    Thread-safe. drop_p, delay_s, jitter_s, seed, clock: when drop_p > 0 or delay_s or jitter_s > 0, `connect`
    wraps each node's transport in a `FaultyTransport` whose random stream is seeded by (seed, agent id,
    connection count), so a run is reproducible. max_queue: per-node buffer (oldest dropped when full).
    """

    def __init__(
        self,
        drop_p: float = 0.0,
        delay_s: float = 0.0,
        *,
        jitter_s: float = 0.0,
        seed: int = 0,
        clock: Callable[[], float] = time.monotonic,
        max_queue: int = DEFAULT_MAX_QUEUE,
    ) -> None:
        _check_faults(drop_p, delay_s, jitter_s)
        _Inbox(max_queue)  # validates max_queue
        self.drop_p, self.delay_s, self.jitter_s = float(drop_p), float(delay_s), float(jitter_s)
        self.seed = seed
        self.clock = clock
        self.max_queue = max_queue
        self._lock = threading.Lock()
        self._members: dict[int, InProcTransport] = {}
        self._inboxes: dict[int, _Inbox] = {}
        self._connections = itertools.count()

    def connect(self, agent_id: int, gate: Gate | None = None) -> Transport:
        """Returns a transport for node `agent_id`, now alive for every other node; ValueError if already alive.

        gate: authenticates what this node receives before it is queued (`messages.Gate`; the bus's channel of a
        message is its publisher's id, as a Zenoh key expression names its agent)."""
        check_agent_id(agent_id)
        with self._lock:
            if agent_id in self._members:
                raise ValueError(f"agent {agent_id} is already connected to this bus: kill or close it first")
            node = InProcTransport(self, agent_id, gate)
            self._wake_all()
            self._members[agent_id] = node
            self._inboxes[agent_id] = _Inbox(self.max_queue)
            generation = next(self._connections)
        if self.drop_p == 0.0 and self.delay_s == 0.0 and self.jitter_s == 0.0:
            return node
        rng = random.Random(f"{self.seed}/{agent_id}/{generation}")
        return FaultyTransport(node, self.drop_p, self.delay_s, rng, self.clock, jitter_s=self.jitter_s)

    def kill(self, agent_id: int) -> None:
        """Removes node `agent_id` as if its process died: peers stop seeing it, its queued messages are lost."""
        with self._lock:
            node = self._members.pop(agent_id, None)
            self._inboxes.pop(agent_id, None)
            self._wake_all()
            if node is not None:
                node._left()

    def _wake_all(self) -> None:
        """(under the lock) A peer joined or left: every node wakes from its `wait`, or does not block in its next
        one (it may wait for that peer)."""
        for member in self._members.values():
            member._peers_changed = True
            member._arrived.set()

    def alive(self) -> set[int]:
        """Returns the ids of all connected nodes."""
        with self._lock:
            return set(self._members)

    def overflowed(self, agent_id: int) -> int:
        """Returns how many messages node `agent_id` lost to a full buffer (0 if not connected)."""
        with self._lock:
            inbox = self._inboxes.get(agent_id)
            return 0 if inbox is None else inbox.overflowed

    # Called by InProcTransport with the identity check done under the lock, so a killed node's object
    # (or an older connection of a rejoined id) can neither send nor read.
    def _publish(self, node: InProcTransport, data: bytes) -> None:
        data = bytes(data)
        with self._lock:
            if self._members.get(node.agent_id) is not node:
                return
            sender = node.agent_id
            for agent_id, inbox in self._inboxes.items():
                if agent_id != sender:
                    member = self._members[agent_id]
                    if member.gate is None or member.gate.admit(data, sender):
                        inbox.put(data, sender)
                        member._queued_from.add(sender)
                        awaited = member._awaited
                        if awaited is not None:  # wake a waiting node once every sender it waits for was heard
                            awaited.discard(sender)
                            if not awaited:
                                member._awaited = None
                                member._arrived.set()

    def _drain(self, node: InProcTransport) -> list[bytes]:
        with self._lock:
            if self._members.get(node.agent_id) is not node:
                return []
            node._queued_from.clear()
            return self._inboxes[node.agent_id].drain()

    def _wait(self, node: InProcTransport, timeout_s: float, senders: Collection[int] | None) -> None:
        # The test and the clearing of the event under the bus's lock, where messages, joins and leaves set it: each
        # either came before (counted in _queued_from, _peers_changed) or sets the event after it was cleared, so
        # none is lost between the caller's `receive` and this sleep. The sleep itself is outside the lock (a
        # woken node does not queue for it behind the publishers).
        with self._lock:
            if node._peers_changed:  # a peer joined or left since the last wait: that is the wake-up
                node._peers_changed = False
                return
            if senders is None:
                if node._queued_from:
                    return
                awaited: set[int] = set()  # (empty: the next message wakes it)
            else:
                awaited = set(senders) - node._queued_from  # (what came since the last receive counts)
                if not awaited:
                    return
            node._awaited = awaited
            node._arrived.clear()
        node._arrived.wait(max(0.0, timeout_s))
        node._peers_changed = False  # (a join or leave before this is seen by the caller's next look at the peers)

    def _peers(self, node: InProcTransport) -> set[int]:
        with self._lock:
            if self._members.get(node.agent_id) is not node:
                return set()
            return set(self._members) - {node.agent_id}


class InProcTransport:
    """One node's `Transport` on an `InProcBus` (create it with `bus.connect(agent_id)`)."""

    def __init__(self, bus: InProcBus, agent_id: int, gate: Gate | None = None) -> None:
        self._bus = bus
        self._agent_id = agent_id
        self.gate = gate
        # `wait`, all guarded by the bus's lock: set when the node should wake; the senders heard since the last
        # `receive`; while it waits, the senders it still waits for (empty: any message wakes it; None: none);
        # a peer joined or left since the last `wait`.
        self._arrived = threading.Event()
        self._queued_from: set[int] = set()
        self._awaited: set[int] | None = None
        self._peers_changed = False

    @property
    def agent_id(self) -> int:
        return self._agent_id

    def publish_round(self, data: bytes) -> None:
        self._bus._publish(self, data)

    def publish_pose(self, data: bytes) -> None:
        self._bus._publish(self, data)

    def receive(self) -> list[bytes]:
        return self._bus._drain(self)

    def alive_peers(self) -> set[int]:
        return self._bus._peers(self)

    def wait(self, timeout_s: float, senders: Collection[int] | None = None) -> None:
        """Blocks until a message arrived since the last `receive()` or a peer joined or left since the last
        `wait`, or timeout_s [s] passed; with `senders`, until a message from each of them arrived since the
        last `receive()` (as `ZenohTransport.wait`: a node waiting for a round wakes once, not once per message
        or per poll). A closed or killed node's wait sleeps out its timeout (it returns at once only if it was
        waiting when the node left)."""
        self._bus._wait(self, timeout_s, senders)

    def close(self) -> None:
        with self._bus._lock:
            if self._bus._members.get(self._agent_id) is self:
                del self._bus._members[self._agent_id]
                del self._bus._inboxes[self._agent_id]
                self._bus._wake_all()
            self._left()

    def _left(self) -> None:
        """(under the bus's lock) This node left: a wait of it returns; those after sleep out their timeout (its
        inbox and its team are gone: nothing heard before may end them, and no busy loop follows)."""
        self._queued_from.clear()
        self._peers_changed = False
        self._awaited = None
        self._arrived.set()


class UniformSource(Protocol):
    """A random number generator: `random.Random` or `numpy.random.Generator` both fit."""

    def random(self) -> float: ...


def _check_faults(drop_p: float, delay_s: float, jitter_s: float) -> None:
    if not (isinstance(drop_p, int | float) and 0.0 <= drop_p <= 1.0):
        raise ValueError(f"drop_p must be a probability in [0, 1], got {drop_p!r}")
    for name, value in (("delay_s", delay_s), ("jitter_s", jitter_s)):
        if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0.0):
            raise ValueError(f"{name} must be a finite number of seconds >= 0, got {value!r}")


class FaultyTransport:
    """A `Transport` that loses and delays what `inner` receives: injected faults over any transport.

    Every message drained from `inner` is dropped with probability drop_p (independently per message and per
    receiver, i.e. per link), else held until `clock()` has advanced by delay_s + jitter_s · U[0, 1) from
    when it was drained, then returned by `receive()` (ordered by release time; jitter can reorder).
    rng: random source (`random.Random(seed)` for reproducible runs); clock: time [s], e.g. `time.monotonic`
    or a simulated clock in lock-step runs. Publishing, liveliness and close pass through unchanged.
    `dropped` and `delivered` count messages.
    """

    def __init__(
        self,
        inner: Transport,
        drop_p: float,
        delay_s: float,
        rng: UniformSource,
        clock: Callable[[], float] = time.monotonic,
        *,
        jitter_s: float = 0.0,
    ) -> None:
        _check_faults(drop_p, delay_s, jitter_s)
        self.inner = inner
        self.drop_p, self.delay_s, self.jitter_s = float(drop_p), float(delay_s), float(jitter_s)
        self._rng = rng
        self._clock = clock
        self._lock = threading.Lock()
        self._pending: list[tuple[float, int, bytes]] = []
        self._order = itertools.count()
        self.dropped = 0
        self.delivered = 0

    @property
    def agent_id(self) -> int:
        return self.inner.agent_id

    def publish_round(self, data: bytes) -> None:
        self.inner.publish_round(data)

    def publish_pose(self, data: bytes) -> None:
        self.inner.publish_pose(data)

    def receive(self) -> list[bytes]:
        with self._lock:
            now = self._clock()
            for data in self.inner.receive():
                if self.drop_p > 0.0 and self._rng.random() < self.drop_p:
                    self.dropped += 1
                    continue
                delay = self.delay_s + (self.jitter_s * self._rng.random() if self.jitter_s > 0.0 else 0.0)
                heapq.heappush(self._pending, (now + delay, next(self._order), data))
            out: list[bytes] = []
            while self._pending and self._pending[0][0] <= now:
                out.append(heapq.heappop(self._pending)[2])
            self.delivered += len(out)
            return out

    def alive_peers(self) -> set[int]:
        return self.inner.alive_peers()

    def wait(self, timeout_s: float, senders: Collection[int] | None = None) -> None:
        """Blocks in the inner transport's `wait` (for `senders`, if given) when nothing is held back, else polls
        briefly (≤ 0.5 ms)."""
        inner_wait = getattr(self.inner, "wait", None)
        with self._lock:
            held = bool(self._pending)
        if inner_wait is None or held:
            time.sleep(max(0.0, min(timeout_s, 0.0005)))
        elif senders is None:
            inner_wait(timeout_s)
        else:
            inner_wait(timeout_s, senders)

    def close(self) -> None:
        with self._lock:
            self._pending.clear()
        self.inner.close()
