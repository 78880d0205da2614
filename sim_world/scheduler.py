"""One scheduler for every in-process run: pure cores, a virtual clock and a delivery policy.

The Zenoh processes are thin shells around pure cores; here the same cores talk without a bus.
A `Peer` wraps one core (`WorldPeer`, `RobotPeer`, `MonitorPeer`) and says which messages it
subscribes to and which queries it serves. The `Scheduler` routes what each peer leaves in its
outbox as the wire contract does (a publication to every other subscriber of its kind, a query
to its server and the answer back to the asker), hands every delivery to a `DeliveryPolicy`,
which decides when (and whether) it arrives, and calls each peer's `poll` at its deadlines on
a virtual clock. Nothing here reads a clock or draws a random number: a policy that needs
randomness is given a seeded generator.

Policies: `RouterOrder` (every delivery at once, in the order sent: `sweepteam sim`),
`SeededLatency` (each delivery after a seeded random latency: the free-mode harness),
`SeededShuffle` (the next delivery picked at random among those in flight, per recipient in the
order sent or in any order at all: the order-independence tests) and `Chaos` (seeded loss,
duplication, reordering and delay of publications, in front of a timed policy; as `bus.chaos`
does to what one process publishes).
"""

from __future__ import annotations

import heapq
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from typing import Any, Protocol

from agents.core.grid import Cell
from agents.options import RobotOptions
from agents.protocol import RobotProtocol
from bus.chaos_config import ChaosConfig, chaos_fate
from bus.schemas import (
    GoalClaim,
    LogRequest,
    Message,
    MoveRequest,
    Pose,
    Reserve,
    RunResult,
    SenseReply,
    SenseRequest,
    Status,
    Tick,
    WorldLog,
)
from sim_world.world_core import WorldCore
from sim_world.zone_routing import ZoneRouting


class Rng(Protocol):
    """What a policy draws from (`random.Random` has it): seeded by the caller."""

    def random(self) -> float: ...
    def uniform(self, a: float, b: float) -> float: ...
    def randrange(self, n: int) -> int: ...


# -- peers ------------------------------------------------------------------------------------


class Peer:
    """One core on the scheduler. `subscribes`: the publications it receives; `serves`: the
    queries it answers (`deliver` returns the answer)."""

    name: str = "peer"
    subscribes: frozenset[type] = frozenset()
    serves: frozenset[type] = frozenset()
    filters: frozenset[type] = frozenset()  # kinds it hears only when `hears` says so
    # the near exchange: a NearView (`listen`, `zone_cells`) when it hears a Reserve by zone,
    # as `hears` says (`sim_world.zone_routing` looks it up instead of asking)
    zone_view: Any = None

    def hears(self, msg: Message) -> bool:
        """Whether a publication of a kind in `filters` reaches it (a subscription by key)."""
        return True

    def deliver(self, msg: Message, now: float) -> Message | None:
        raise NotImplementedError

    def poll(self, now: float) -> None:
        """The clock alone (the peer's deadline has come)."""

    def drain(self) -> list[Message]:
        return []

    def next_deadline(self) -> float | None:
        return None

    def on_alive(self, robot: int, alive: bool, now: float) -> None:
        """A liveliness token appeared or vanished."""


class WorldPeer(Peer):
    """The world; `on_log` sees every `WorldLog` it publishes (the moves of each tick)."""

    name = "world"
    subscribes = frozenset({Reserve, RunResult})
    serves = frozenset({SenseRequest, MoveRequest, LogRequest})

    def __init__(self, core: WorldCore, *, on_log: Callable[[WorldLog], None] | None = None):
        self.core = core
        self.on_log = on_log
        if not core.lockstep:
            self.subscribes = frozenset({RunResult})

    def deliver(self, msg: Message, now: float) -> Message | None:
        return self.core.handle(msg, now)

    def poll(self, now: float) -> None:
        self.core.poll(now)

    def drain(self) -> list[Message]:
        out = self.core.drain_outbox()
        self.logged(out)
        return out

    def logged(self, out: list[Message]) -> None:
        """`on_log` of the world logs among `out`, what the world sent."""
        if self.on_log is not None:
            for msg in out:
                if isinstance(msg, WorldLog):
                    self.on_log(msg)

    def next_deadline(self) -> float | None:
        return self.core.next_deadline()

    def on_alive(self, robot: int, alive: bool, now: float) -> None:
        self.core.on_alive(robot, alive, now)


class RobotCore(Protocol):
    """A robot's protocol core (`agents.protocol.RobotProtocol`)."""

    robot: int

    def handle(self, msg: Message, now: float) -> None: ...
    def poll(self, now: float) -> None: ...
    def drain_outbox(self) -> list[Message]: ...
    def drain_events(self) -> list[dict]: ...


def join(world: WorldCore, robot: int, start: Cell, options: RobotOptions) -> RobotProtocol:
    """A robot joins as its process does: it asks the world where it stands (its first query
    places it), then its protocol starts from the answer."""
    joined = world.handle(SenseRequest(robot=robot, seq=1, start=start), 0.0)
    if not isinstance(joined, SenseReply) or joined.error:
        raise ValueError(f"robot {robot} cannot join: {joined}")
    return RobotProtocol(
        robot, shape=joined.shape, start=joined.cell, options=options, joined=joined
    )


# What a robot process subscribes to (agents.robot_node): in lockstep, of its peers only the
# reservations (they carry their state); in free mode their poses, claims and reservations.
LOCKSTEP_ROBOT_TOPICS = frozenset({Reserve, Tick, RunResult})
FREE_ROBOT_TOPICS = frozenset({Pose, GoalClaim, Reserve, Tick, RunResult})


class RobotPeer(Peer):
    """A robot, polled every `period_s` from `first_poll_s` on; its events go to `events`."""

    def __init__(
        self,
        core: RobotCore,
        *,
        lockstep: bool,
        period_s: float,
        first_poll_s: float,
        events: list[dict],
    ) -> None:
        self.core = core
        self.robot = core.robot
        self.name = f"robot {core.robot}"
        self.subscribes = LOCKSTEP_ROBOT_TOPICS if lockstep else FREE_ROBOT_TOPICS
        # the near exchange: a robot hears the reservations of the zones it listens to
        self._near = getattr(core, "near", None)
        if self._near is not None:
            self.filters = frozenset({Reserve})
            self.zone_view = self._near
        self.period_s = period_s
        self._next_poll = first_poll_s
        self.events = events

    def hears(self, msg: Message) -> bool:
        near = self._near  # NearView.hears, inlined: every robot is asked of every Reserve
        if near is None or type(msg) is not Reserve or near.listen is None:
            return True
        size = near.zone_cells
        return (msg.cell[0] // size, msg.cell[1] // size) in near.listen

    def deliver(self, msg: Message, now: float) -> None:
        self.core.handle(msg, now)
        self.events.extend(self.core.drain_events())

    def poll(self, now: float) -> None:
        self._next_poll = now + self.period_s
        self.core.poll(now)
        self.events.extend(self.core.drain_events())

    def drain(self) -> list[Message]:
        return self.core.drain_outbox()

    def next_deadline(self) -> float | None:
        return self._next_poll


class Monitor(Protocol):
    def handle(self, msg: Message, now: float) -> None: ...


# What the monitor counts and models: everything the robots publish, and the world's log, its
# only source for where robots are and what is covered (docs/security.md).
MONITOR_TOPICS = frozenset({Pose, Reserve, GoalClaim, Status, WorldLog})


class MonitorPeer(Peer):
    """The monitor's core (`MonitorCore`), fed what the robots and the world publish; what it
    asks and its timers are its process's (an in-process run tells it what the world is up
    front)."""

    name = "monitor"
    subscribes = MONITOR_TOPICS

    def __init__(self, monitor: Monitor) -> None:
        self.monitor = monitor

    def deliver(self, msg: Message, now: float) -> None:
        self.monitor.handle(msg, now)


# -- deliveries and policies ------------------------------------------------------------------

# One delivery: to whom, what, and for a query the peer its answer goes back to.
Delivery = tuple[Peer, Message, "Peer | None"]


class DeliveryPolicy(Protocol):
    """Decides when (and whether) each delivery arrives, and which one comes next."""

    def send(
        self,
        now: float,
        sender: Peer,
        msg: Message,
        recipients: Sequence[Peer],
        asker: Peer | None,
        *,
        direct: bool = False,
    ) -> None: ...  # direct: a query or its answer (point to point), not a publication
    def pop_due(self, now: float) -> Delivery | None: ...  # the next one arriving by `now`
    def next_time(self) -> float | None: ...  # when the next one arrives (None: none left)


class RouterOrder:
    """Every delivery at once, in the order sent, a publication to its subscribers in the order
    they joined: one router passing on what it took in, with no time going by."""

    def __init__(self) -> None:
        self._queue: deque[Delivery] = deque()
        self._now = 0.0

    def send(
        self,
        now: float,
        sender: Peer,
        msg: Message,
        recipients: Sequence[Peer],
        asker: Peer | None,
        *,
        direct: bool = False,
    ) -> None:
        self._now = now
        append = self._queue.append
        for to in recipients:
            append((to, msg, asker))

    def pop_due(self, now: float) -> Delivery | None:
        return self._queue.popleft() if self._queue else None

    def next_time(self) -> float | None:
        return self._now if self._queue else None


class SeededLatency:
    """Each delivery on its own, after a latency drawn uniformly from `latency_s` (and a
    `delay_s` the sender adds), in the order sent on a tie."""

    def __init__(self, rng: Rng, latency_s: tuple[float, float] = (0.0, 0.0)) -> None:
        self.rng = rng
        self.latency_s = latency_s
        self._heap: list[tuple[float, int, Delivery]] = []
        self._seq = 0

    def send(
        self,
        now: float,
        sender: Peer,
        msg: Message,
        recipients: Sequence[Peer],
        asker: Peer | None,
        *,
        direct: bool = False,
        delay_s: float = 0.0,
    ) -> None:
        lo, hi = self.latency_s
        for to in recipients:
            self._seq += 1
            at = now + delay_s + (self.rng.uniform(lo, hi) if hi > 0 else 0.0)
            heapq.heappush(self._heap, (at, self._seq, (to, msg, asker)))

    def pop_due(self, now: float) -> Delivery | None:
        if self._heap and self._heap[0][0] <= now:
            return heapq.heappop(self._heap)[2]
        return None

    def next_time(self) -> float | None:
        return self._heap[0][0] if self._heap else None


class SeededShuffle:
    """The next delivery is drawn at random among those in flight; `causal` keeps each
    recipient's deliveries in the order they were sent (what one router does: an effect never
    comes before its cause), else any order at all. Arrivals take no time."""

    def __init__(self, rng: Rng, *, causal: bool = True) -> None:
        self.rng = rng
        self.causal = causal
        self._queues: dict[int, deque[Delivery]] = {}  # causal: per recipient, by id()
        self._flight: list[Delivery] = []
        self._now = 0.0

    def send(
        self,
        now: float,
        sender: Peer,
        msg: Message,
        recipients: Sequence[Peer],
        asker: Peer | None,
        *,
        direct: bool = False,
    ) -> None:
        self._now = now
        for to in recipients:
            if self.causal:
                self._queues.setdefault(id(to), deque()).append((to, msg, asker))
            else:
                self._flight.append((to, msg, asker))

    def pop_due(self, now: float) -> Delivery | None:
        if self._flight:
            return self._flight.pop(self.rng.randrange(len(self._flight)))
        if not self._queues:
            return None
        ready = list(self._queues)
        key = ready[self.rng.randrange(len(ready))]
        queue = self._queues[key]
        d = queue.popleft()
        if not queue:
            del self._queues[key]
        return d

    def next_time(self) -> float | None:
        return self._now if self._queues or self._flight else None


class Chaos:
    """Seeded chaos on publications in front of a timed policy: each publication of a family
    in `config.families` (a message's TAG; None: all) from one of `senders` (None: anyone) is
    dropped, delayed, held back (reordered) or duplicated, as `bus.chaos.ChaosTransport` does
    to what one process publishes (`bus.chaos_config.chaos_fate`: the same draws, the same
    fate). Queries and their answers pass untouched. `stats` counts what was done, per family."""

    def __init__(
        self,
        inner: SeededLatency,
        config: ChaosConfig,
        rng: Rng,
        *,
        senders: Iterable[str] | None = None,
    ) -> None:
        self.inner = inner
        self.config = config
        self.rng = rng
        self.senders = None if senders is None else frozenset(senders)
        self.stats: dict[str, dict[str, int]] = {}

    def _count(self, family: str, what: str) -> None:
        counts = self.stats.setdefault(family, {})
        counts[what] = counts.get(what, 0) + 1

    def send(
        self,
        now: float,
        sender: Peer,
        msg: Message,
        recipients: Sequence[Peer],
        asker: Peer | None,
        *,
        direct: bool = False,
    ) -> None:
        c, family = self.config, msg.TAG
        if (
            direct
            or (c.families is not None and family not in c.families)
            or (self.senders is not None and sender.name not in self.senders)
        ):
            self.inner.send(now, sender, msg, recipients, asker, direct=direct)
            return
        fate = chaos_fate(c, [self.rng.random() for _ in range(4)])
        for what in fate.done:
            self._count(family, what)
        for _ in range(fate.copies):
            self.inner.send(now, sender, msg, recipients, asker, delay_s=fate.delay_s)

    def pop_due(self, now: float) -> Delivery | None:
        return self.inner.pop_due(now)

    def next_time(self) -> float | None:
        return self.inner.next_time()


# -- the scheduler ----------------------------------------------------------------------------


class Scheduler:
    """Drives peers with a policy on a virtual clock: `add` the peers (a publication reaches
    its subscribers in the order they were added), then `run`."""

    def __init__(self, policy: DeliveryPolicy) -> None:
        self.policy = policy
        self.now = 0.0
        self.peers: list[Peer] = []
        self._subscribers: dict[type, tuple[Peer, ...]] = {}
        self._recipients: dict[tuple[type, int], tuple[Peer, ...]] = {}  # but the sender
        self._servers: dict[type, Peer] = {}
        self._filtered: set[type] = set()  # kinds some subscriber hears by key (`Peer.hears`)
        self.gone: set[int] = set()  # id() of the peers that were removed
        self._rank: dict[int, int] = {}  # id(peer) -> when it was added
        self._zones = ZoneRouting()

    def add(self, peer: Peer) -> Peer:
        self.peers.append(peer)
        self._rank[id(peer)] = len(self._rank)
        self._zones.add(peer)
        for kind in peer.subscribes:
            self._subscribers[kind] = (*self._subscribers.get(kind, ()), peer)
        for kind in peer.serves:
            self._servers[kind] = peer
        self._filtered.update(peer.filters)
        self._recipients.clear()
        return peer

    def remove(self, peer: Peer, *, robot: int | None = None) -> None:
        """`peer` is gone (killed): nothing reaches it any more; with `robot`, its liveliness
        token vanishes for every other peer."""
        self.gone.add(id(peer))
        self.peers.remove(peer)
        self._zones.remove(peer)
        for kind, subs in self._subscribers.items():
            self._subscribers[kind] = tuple(p for p in subs if p is not peer)
        self._recipients.clear()
        if robot is not None:
            self.announce(robot, False)

    def announce(self, robot: int, alive: bool) -> None:
        """A liveliness token (robot `WORLD_ID`: the monitor's) appears or vanishes."""
        for peer in self.peers:
            peer.on_alive(robot, alive, self.now)

    def flush(self, peer: Peer) -> None:
        """Route what `peer` left in its outbox, as the wire contract says: a query to its
        server (the answer goes back to the asker), a publication to every other subscriber."""
        self.route(peer, peer.drain())

    def route(self, peer: Peer, messages: list[Message]) -> None:
        """`flush` of `messages`, what `peer` left in its outbox."""
        zones = self._zones
        if zones:
            zones.refresh(peer)  # it has just run: the zones it listens to may have changed
        for msg in messages:
            kind = type(msg)
            server = self._servers.get(kind)
            if server is not None:
                self.policy.send(self.now, peer, msg, (server,), peer, direct=True)
                continue
            subs = self._recipients.get((kind, id(peer)))
            if subs is None:
                subs = tuple(p for p in self._subscribers.get(kind, ()) if p is not peer)
                self._recipients[kind, id(peer)] = subs
            if subs and kind in self._filtered:
                if kind is Reserve and zones:
                    subs = zones.hearing(msg, subs, self._rank)  # type: ignore[arg-type]
                else:
                    subs = tuple(p for p in subs if p.hears(msg))
            if subs:
                self.policy.send(self.now, peer, msg, subs, None)

    def deliver_pending(self, peer: Peer) -> None:
        """After `run`: hand `peer` what is already due to it (a run that ended mid-tick leaves
        the world's last log on its way to the monitor); every other delivery is dropped."""
        while (d := self.policy.pop_due(self.now)) is not None:
            if d[0] is peer:
                peer.deliver(d[1], self.now)

    def run(self, *, until: Callable[[], bool], limit_s: float = float("inf")) -> bool:
        """Deliver and poll until `until()` holds (True), or nothing is left to happen before
        `limit_s` of virtual time (False)."""
        for peer in list(self.peers):
            self.flush(peer)
        policy, pop_due, flush, gone = self.policy, self.policy.pop_due, self.flush, self.gone
        while not until():
            d = pop_due(self.now)
            if d is not None:  # the common case: no time goes by
                to, msg, asker = d
                if gone and id(to) in gone:
                    continue
                reply = to.deliver(msg, self.now)
                if asker is not None and reply is not None and id(asker) not in gone:
                    policy.send(self.now, to, reply, (asker,), None, direct=True)
                flush(to)
                continue
            if not self.advance(limit_s):
                return False
        return True

    def advance(self, limit_s: float) -> bool:
        """Nothing is due now: move the clock to the next arrival, or run the next timer; False
        when nothing is left to happen before `limit_s` of virtual time."""
        due = self.policy.next_time()
        timer = self._next_timer()
        if timer is None or (due is not None and due <= timer[0]):
            if due is None or due > limit_s:
                return False
            self.now = due
            return True
        if timer[0] > limit_s:
            return False
        self.now = max(self.now, timer[0])
        timer[1].poll(self.now)
        self.flush(timer[1])
        return True

    def _next_timer(self) -> tuple[float, Peer] | None:
        best: tuple[float, Peer] | None = None
        for peer in self.peers:
            at = peer.next_deadline()
            if at is not None and (best is None or at < best[0]):
                best = (at, peer)
        return best
