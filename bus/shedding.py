"""Load shedding on a process's receive path: what is let in, and what waits (docs/security.md).

Everything a Zenoh session receives for us (a publication, a query to one of our queryables, a
liveliness change) is offered to one `Inbox` before anything of it is decoded; the event loop
takes it from there in arrival order. The inbox applies, in this order:

1. **size**: a payload longer than its tag allows (`ShedLimits.max_bytes`: a few times the
   largest an honest team sends; queries `query_max_bytes`) is refused on its length alone,
   before it is copied or decoded (``oversize``);
2. **rate**: a token bucket per sender (`Flow`: the sender the key names, the tag, and the
   Zenoh session id the sender attaches), `rate_per_s` tokens a second, `burst` at most; a
   message costs one token and one more per `byte_cost` bytes (``over_rate``). At most
   `zids_per_sender` session ids of one (sender, tag) get buckets of their own; the others
   share one, so attaching fresh ids buys no more than that. Liveliness changes are not
   rate-bounded (one lost death would be a robot the team waits for);
3. **queue**: a state message (`STATE_TAGS`: a pose, a status, a liveliness token's state)
   replaces the one of the same flow still waiting (``superseded``: only the latest counts);
   anything else waits in a FIFO, at most `flow_items` per flow (``queue_full``), and the whole
   inbox holds at most `queue_items` entries and `queue_bytes` bytes: past that a flow with
   fewer than `fair_items` waiting still gets in, in place of the oldest entry waiting, and
   any other is refused (``queue_full``).

So memory is bounded by `queue_bytes` (plus a bounded table of flows), the time a message waits
by `queue_items` decodes of at most `max_bytes` each, and the work one sender can cause by its
bucket. The shell's own callbacks (`put_control`: the end of a query, its replies) are never
shed. `DrainPacer` decides when the loop takes from the inbox: on each arrival, or under a
flood on a short period, so that wake-ups do not starve the threads that take messages in.
Pure: the shell passes its clock (`now`, monotonic seconds) and holds a lock around the inbox.
"""

from __future__ import annotations

from collections import Counter, OrderedDict
from collections.abc import Callable, Hashable, Mapping
from dataclasses import dataclass, field
from itertools import count
from typing import Any

__all__ = [
    "ACCEPTED",
    "ALIVE",
    "DEFAULT_LIMITS",
    "OVERSIZE",
    "QUERY",
    "QUEUE_FULL",
    "RATE",
    "REFUSALS",
    "SAMPLE",
    "STATE_TAGS",
    "SUPERSEDED",
    "DrainPacer",
    "Inbox",
    "ShedLimits",
    "classify",
    "refused",
]

# What a receive is (the shell says): a publication, a query to us, a liveliness change.
SAMPLE, QUERY, ALIVE = "sample", "query", "alive"
# Verdicts of `Inbox.offer`; the last four are what `Inbox.counts` counts.
ACCEPTED = "accepted"
OVERSIZE = "oversize"
RATE = "over_rate"
QUEUE_FULL = "queue_full"
SUPERSEDED = "superseded"  # an older state message of the same flow, replaced unread
SHED_REASONS = (OVERSIZE, RATE, QUEUE_FULL, SUPERSEDED)
REFUSALS = (OVERSIZE, RATE, QUEUE_FULL)  # never delivered (a superseded one's news came later)

STATE_TAGS = frozenset({"pose", "status"})  # the latest one says all the earlier ones did
KIB = 1024
_CODEC_CAP = 64 * KIB  # bus.codec.MAX_PAYLOAD_BYTES (bus.codec is not pure: numpy, msgspec)


@dataclass(frozen=True, slots=True, kw_only=True)
class ShedLimits:
    """The bounds; docs/security.md (load shedding) says why these values."""

    # Per tag, the longest payload taken in: the honest maxima (office, cave x16, warehouse x8)
    # are pose 180 B, reserve 253, status 149, claim 103, worldlog 271, tick 1.5 KiB; a tick
    # and a log of a 200-robot team (the world's MAX_LOCKSTEP_TEAM) need the codec's 64 KiB.
    max_bytes: Mapping[str, int] = field(
        default_factory=lambda: {
            "pose": 2 * KIB,
            "status": 2 * KIB,
            "reserve": 4 * KIB,
            "claim": 16 * KIB,
            "result": 8 * KIB,
            "tick": _CODEC_CAP,
            "log": _CODEC_CAP,
        }
    )
    default_max_bytes: int = _CODEC_CAP  # a tag not listed (a newer sender's)
    query_max_bytes: int = 2 * KIB  # every request we serve is a few dozen bytes
    rate_per_s: float = 5_000.0  # per flow; an honest one sends one a tick, 200-500 a second
    burst: float = 1_000.0
    byte_cost: int = KIB  # one token per message, one more per this many bytes
    zids_per_sender: int = 2  # session ids of one (sender, tag) with buckets of their own
    max_flows: int = 1024  # flows with a bucket; the rest share one
    flow_items: int = 256  # FIFO entries one flow may have waiting
    fair_items: int = 8  # ... below this a flow gets in even when the inbox is full
    queue_items: int = 4096
    queue_bytes: int = 16 * 1024 * KIB
    replies_per_query: int = 256  # replies taken in for one query of ours (the shell counts)
    max_tokens_per_query: int = 4096  # ... and tokens for one liveliness query of ours


DEFAULT_LIMITS = ShedLimits()


def refused(shed: Mapping[str, int]) -> dict[str, int]:
    """The refusals among `shed` counts, those not zero: for the receivers' `dropped` counts,
    beside the codec's and the cores' reasons (``oversize`` is the codec's reason too)."""
    return {reason: n for reason in REFUSALS if (n := shed.get(reason, 0))}


def classify(key: str) -> tuple[str, str]:
    """(sender, tag) of a key, from its last chunks (docs/wire.md's key space):
    ``.../robot/3/pose`` -> ("robot 3", "pose"), ``.../world/tick`` -> ("world", "tick"),
    ``.../world/move/3`` -> ("world", "move"), ``.../monitor/result`` -> ("monitor", "result"),
    ``.../alive/3/ZID`` -> ("alive 3", ZID), ``.../near/2/5/3`` -> ("robot 3", "reserve");
    anything else ("other", its last chunk)."""
    parts = key.rsplit("/", 3)
    if len(parts) == 4 and parts[0].endswith("/near"):  # the near exchange's reservations
        return f"robot {parts[3]}", "reserve"
    if len(parts) == 4:
        if parts[1] == "robot":
            return f"robot {parts[2]}", parts[3]
        if parts[1] == "alive":
            return f"alive {parts[2]}", parts[3]
        if parts[1] == "world":  # world/sense/{id}, world/move/{id}: one queryable per robot
            return "world", parts[2]
    if len(parts) >= 2 and parts[-2] in ("world", "monitor"):
        return parts[-2], parts[-1]
    return "other", parts[-1]


@dataclass(slots=True)
class Flow:
    """One sender's bucket and how many entries it has waiting."""

    tokens: float
    at: float  # when `tokens` was last brought up to date
    waiting: int = 0
    live: bool = True  # False once forgotten (routes to it are then worked out again)

    def refill(self, now: float, limits: ShedLimits) -> None:
        if now > self.at:
            self.tokens = min(limits.burst, self.tokens + (now - self.at) * limits.rate_per_s)
            self.at = now

    def idle(self, now: float, limits: ShedLimits) -> bool:
        """Nothing waiting and the bucket full again: forgetting it changes nothing."""
        self.refill(now, limits)
        return self.waiting == 0 and self.tokens >= limits.burst


FlowKey = tuple[str, str, str]  # (sender, tag, zid); zid "*": the shared one of that pair
_OVERFLOW: FlowKey = ("*", "*", "*")  # every flow beyond max_flows
_ROUTES = 8192  # (key, session, ...) whose route is remembered (then forgotten, all at once)
_NO_CAP = 1 << 62


@dataclass(slots=True)
class _Entry:
    item: Any
    size: int
    flow: FlowKey | None  # None: the shell's own (never shed)


@dataclass(slots=True)
class _Route:
    """Where what comes on one key, from one session, through one subscription goes: worked out
    once (`Inbox._route`), so that refusing a flood's next message costs a few lookups."""

    cap: int
    flow_key: FlowKey | None  # None: liveliness (no bucket)
    flow: Flow | None
    slot: Hashable  # the keep-latest slot; None: FIFO


class Inbox:
    """The bounded queue between a session's threads and the event loop (module docstring).

    `offer` for what peers send, `put_control` for the shell's own callbacks, `take` on the
    loop. Not thread-safe by itself: the shell holds one lock around every call.
    """

    def __init__(self, limits: ShedLimits = DEFAULT_LIMITS) -> None:
        self.limits = limits
        self.counts: Counter[str] = Counter()
        self._queue: OrderedDict[Hashable, _Entry] = OrderedDict()
        self._bytes = 0
        self._ids = count()
        self._flows: OrderedDict[FlowKey, Flow] = OrderedDict()  # least recently used first
        self._zids: dict[tuple[str, str], list[str]] = {}  # the pairs' named session ids
        self._routes: dict[tuple[str, str, str, Hashable], _Route] = {}

    def __len__(self) -> int:
        return len(self._queue)

    @property
    def waiting_bytes(self) -> int:
        return self._bytes

    @property
    def flows(self) -> int:
        return len(self._flows)

    def as_dict(self) -> dict[str, int]:
        """Every shed reason with its count (zeros too), for result.json and the logs."""
        return {reason: self.counts[reason] for reason in SHED_REASONS}

    # -- taking in ------------------------------------------------------------------------------

    def offer(
        self,
        make_item: Callable[[], Any],
        *,
        key: str,
        size: int,
        zid: str,
        now: float,
        kind: str = SAMPLE,
        channel: Hashable = None,
    ) -> str:
        """ACCEPTED (the item `make_item()` now waits) or why it was refused; `make_item` is
        called only once the payload of `size` bytes on `key` from session `zid` is let in.
        `channel` (the subscription it came through) keeps apart the latest state messages of
        two subscriptions that both match `key`."""
        route = self._routes.get((key, zid, kind, channel))
        if route is None or (route.flow is not None and not route.flow.live):
            route = self._route(key, zid, kind, channel, size, now)
            if route is None:
                self.counts[OVERSIZE] += 1
                return OVERSIZE
        if size > route.cap:
            self.counts[OVERSIZE] += 1
            return OVERSIZE
        flow = route.flow
        if flow is None:  # a liveliness token's state
            return self._enqueue(make_item, route.slot, size, None)
        limits = self.limits
        self._flows.move_to_end(route.flow_key)  # type: ignore[arg-type]
        if now > flow.at:
            flow.tokens = min(limits.burst, flow.tokens + (now - flow.at) * limits.rate_per_s)
            flow.at = now
        cost = 1 + size // limits.byte_cost
        if flow.tokens < cost:
            self.counts[RATE] += 1
            return RATE
        if route.slot is None and flow.waiting >= limits.flow_items:
            self.counts[QUEUE_FULL] += 1
            return QUEUE_FULL
        verdict = self._enqueue(make_item, route.slot, size, route.flow_key)
        if verdict == ACCEPTED:
            flow.tokens -= cost
        return verdict

    def _route(
        self, key: str, zid: str, kind: str, channel: Hashable, size: int, now: float
    ) -> _Route | None:
        """The route of (key, zid, kind, channel), remembered; None (and nothing made) when a
        payload of `size` is over the key's bound."""
        limits = self.limits
        sender, tag = classify(key)
        if kind == ALIVE:
            route = _Route(_NO_CAP, None, None, (ALIVE, channel, key))
        else:
            cap = limits.query_max_bytes if kind == QUERY else limits.max_bytes.get(tag)
            cap = limits.default_max_bytes if cap is None else cap
            if size > cap:
                return None
            if kind == QUERY:
                sender = "query"
            flow_key, flow = self._resolve(sender, tag, zid, now)
            latest = kind == SAMPLE and tag in STATE_TAGS
            route = _Route(cap, flow_key, flow, ("latest", channel, flow_key) if latest else None)
            if flow_key == _OVERFLOW:  # worked out again next time: a place may be free then
                return route
        if len(self._routes) >= _ROUTES:
            self._routes.clear()
        self._routes[(key, zid, kind, channel)] = route
        return route

    def put_control(self, item: Any) -> None:
        """One of the shell's own callbacks: always taken, in order."""
        self._queue[next(self._ids)] = _Entry(item, 0, None)

    def _enqueue(
        self, make_item: Callable[[], Any], slot: Hashable, size: int, flow_key: FlowKey | None
    ) -> str:
        """Into the queue; `slot` None: FIFO, else the latest of that slot."""
        limits = self.limits
        old = self._queue.pop(slot, None) if slot is not None else None
        if old is not None:
            self._forget(old)
            self.counts[SUPERSEDED] += 1
        flow = self._flows.get(flow_key) if flow_key is not None else None
        while len(self._queue) >= limits.queue_items or self._bytes + size > limits.queue_bytes:
            if (flow is not None and flow.waiting >= limits.fair_items) or not self._queue:
                self.counts[QUEUE_FULL] += 1
                return QUEUE_FULL
            _, oldest = self._queue.popitem(last=False)  # the oldest waiting makes room
            self._forget(oldest)
            self.counts[QUEUE_FULL] += 1
        if slot is None:
            slot = next(self._ids)
        self._queue[slot] = _Entry(make_item(), size, flow_key)
        self._bytes += size
        if flow is not None:
            flow.waiting += 1
        return ACCEPTED

    def _forget(self, entry: _Entry) -> None:
        self._bytes -= entry.size
        flow = self._flows.get(entry.flow) if entry.flow is not None else None
        if flow is not None:
            flow.waiting -= 1

    # -- flows ----------------------------------------------------------------------------------

    def _resolve(self, sender: str, tag: str, zid: str, now: float) -> tuple[FlowKey, Flow]:
        """The flow of (sender, tag) from session `zid`: its own while the pair has fewer than
        `zids_per_sender` named ids (or one of them is idle), else the pair's shared one; the
        shared overflow flow when the table is full of flows that are not idle."""
        key: FlowKey = (sender, tag, zid)
        flow = self._flows.get(key)
        if flow is not None:  # the usual: a session heard before
            self._flows.move_to_end(key)
            return key, flow
        pair = (sender, tag)
        named = self._zids.get(pair, [])
        if zid not in named and len(named) >= self.limits.zids_per_sender:
            key = (sender, tag, "*")
            for other in named:
                flow = self._flows.get((sender, tag, other))
                if flow is None or flow.idle(now, self.limits):
                    if flow is not None:
                        del self._flows[(sender, tag, other)]
                        flow.live = False
                    self._unname((sender, tag, other))
                    key = (sender, tag, zid)
                    break
        flow = self._flow(key, now)
        if flow is None:
            return _OVERFLOW, self._flow(_OVERFLOW, now, force=True)  # type: ignore[return-value]
        if key[2] != "*" and zid not in self._zids.setdefault(pair, []):
            self._zids[pair].append(zid)
        return key, flow

    def _flow(self, key: FlowKey, now: float, *, force: bool = False) -> Flow | None:
        """The flow of `key` (made if need be), most recently used now; None when the table is
        full of flows that are not idle (the caller takes the shared overflow flow)."""
        flows = self._flows
        flow = flows.get(key)
        if flow is not None:
            flows.move_to_end(key)
            return flow
        if len(flows) >= self.limits.max_flows and not force:
            oldest_key, oldest = next(iter(flows.items()))
            if oldest_key == _OVERFLOW:  # it is no one's own: look at the next one
                flows.move_to_end(_OVERFLOW)
                oldest_key, oldest = next(iter(flows.items()))
            if oldest_key == _OVERFLOW or not oldest.idle(now, self.limits):
                return None
            del flows[oldest_key]
            oldest.live = False
            self._unname(oldest_key)
        flow = flows[key] = Flow(tokens=self.limits.burst, at=now)
        return flow

    def _unname(self, key: FlowKey) -> None:
        sender, tag, zid = key
        named = self._zids.get((sender, tag))
        if named is not None and zid in named:
            named.remove(zid)
            if not named:
                del self._zids[(sender, tag)]

    # -- handing out ----------------------------------------------------------------------------

    def take(self, limit: int) -> list[Any]:
        """Up to `limit` items, oldest first."""
        out = []
        queue = self._queue
        while queue and len(out) < limit:
            _, entry = queue.popitem(last=False)
            self._forget(entry)
            out.append(entry.item)
        return out


class DrainPacer:
    """When the loop takes from the inbox: at once on the next arrival (the usual), or, while
    arrivals keep it waking more than `busy_wakes_per_s` times a second, every `period_s`
    (each wake-up is a thread hand-over that costs more than the message; under a flood they
    starve the session's own threads, and a router drops what they cannot take in). Back to
    waking on arrival once a paced drain finds nothing to take."""

    def __init__(self, busy_wakes_per_s: float = 4000.0, period_s: float = 0.0005) -> None:
        self.busy_wakes_per_s = busy_wakes_per_s
        self.period_s = period_s
        self.paced = False
        self._window_start = 0.0
        self._wakes = 0

    def after_drain(self, now: float, taken: int, left: int) -> float | None:
        """A drain at `now` took `taken` entries and left `left`: None to wait for the next
        arrival, or the delay after which to drain again (arrivals meanwhile wake no one)."""
        if now - self._window_start >= 0.1:
            self._window_start, self._wakes = now, 0
        self._wakes += 1
        if self.paced:
            if taken or left:
                return self.period_s
            self.paced = False  # caught up: wait for arrivals again
            return None
        if left:
            return 0.0
        if self._wakes > self.busy_wakes_per_s * 0.1:
            self.paced = True
            return self.period_s
        return None
