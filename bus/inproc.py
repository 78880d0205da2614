"""An in-process bus with Zenoh's semantics, for tests: `InProcBus` (the hub) and one
`InProcTransport` per participant (the `bus.transport.Transport` interface).

- Key expressions: ``*`` matches exactly one chunk, ``**`` any number of chunks (zero too), as
  in Zenoh; a publication reaches every intersecting subscription, the publisher's own too.
- Delivery always goes through the event loop (``call_soon``, or a timer for delayed ones),
  never inside `publish`, so code that works here does not rely on synchronous delivery Zenoh
  will not give. Undelayed deliveries keep publication order.
- Queries reach every intersecting server (like Zenoh with target ALL and no consolidation);
  replies that are not back within ``timeout_s`` are lost.
- Liveliness tokens vanish when their transport closes, as when a Zenoh session dies.
- Seeded chaos on publications (`ChaosConfig`), drawn from a `numpy.random.Generator` handed in:
  each (publication, matching subscription) pair independently is dropped, duplicated, delayed
  by U(delay_s), or held back by an extra ``reorder_hold_s`` so later ones overtake it. Draws
  happen in publication order and subscription-creation order, so a deterministic program sees a
  deterministic fault pattern; delayed deliveries of publications made in one loop iteration
  come out in an order fixed by the draws alone (not by wall-clock jitter). `InProcBus.stats`
  counts published/delivered/dropped/duplicated/delayed/reordered. `chaos` may be replaced
  mid-run. Queries and liveliness are not subject to chaos.

All participants must share one event loop (the one running when `InProcBus.join` is called).
"""

from __future__ import annotations

import asyncio
import functools
import heapq
import inspect
from collections import Counter
from dataclasses import dataclass, field
from typing import NoReturn

import numpy as np

from bus.chaos_config import ChaosConfig, chaos_fate
from bus.transport import (
    Closeable,
    LivelinessHandler,
    LoopBridge,
    QueryHandler,
    Registration,
    SampleHandler,
    call_with_querier,
    check_timeout,
    reply_key,
)

__all__ = ["ChaosConfig", "InProcBus", "InProcTransport", "intersects", "validate_keyexpr"]


# --- key expressions -------------------------------------------------------------------------


def validate_keyexpr(keyexpr: str) -> str:
    """`keyexpr`, or ValueError (Zenoh would refuse it too)."""
    if not isinstance(keyexpr, str) or not keyexpr:
        raise ValueError(f"key expression must be a non-empty string, not {keyexpr!r}")
    if keyexpr.startswith("/") or keyexpr.endswith("/"):
        raise ValueError(f"key expression {keyexpr!r} has a leading or trailing '/'")
    if any(c in keyexpr for c in "#?$"):
        raise ValueError(f"key expression {keyexpr!r} contains '#', '?' or '$'")
    for chunk in keyexpr.split("/"):
        if not chunk:
            raise ValueError(f"key expression {keyexpr!r} has an empty chunk")
        if "*" in chunk and chunk not in ("*", "**"):
            raise ValueError(f"key expression {keyexpr!r}: '*' must be a whole chunk")
    return keyexpr


@functools.lru_cache(maxsize=8192)
def intersects(a: str, b: str) -> bool:
    """Whether some concrete key matches both key expressions (Zenoh's `intersects`)."""
    return _chunks_intersect(tuple(a.split("/")), tuple(b.split("/")))


@functools.lru_cache(maxsize=8192)
def _chunks_intersect(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    if not a or not b:
        # Only `**` can match nothing.
        return all(c == "**" for c in a + b)
    if a[0] == "**":
        return _chunks_intersect(a[1:], b) or _chunks_intersect(a, b[1:])
    if b[0] == "**":
        return _chunks_intersect(a, b[1:]) or _chunks_intersect(a[1:], b)
    if a[0] == "*" or b[0] == "*" or a[0] == b[0]:
        return _chunks_intersect(a[1:], b[1:])
    return False


# --- chaos -----------------------------------------------------------------------------------


# ChaosConfig and chaos_fate live in bus.chaos_config (pure), shared with bus.chaos and the
# in-process scheduler.


# --- the hub ---------------------------------------------------------------------------------


@dataclass(eq=False, slots=True)
class _Entry:
    transport: InProcTransport
    reg: Registration
    keyexpr: str
    handler: object
    remote_only: bool = False


@dataclass(slots=True)
class _Hub:
    subs: dict[int, _Entry] = field(default_factory=dict)  # insertion order = creation order
    servers: dict[int, _Entry] = field(default_factory=dict)
    watchers: dict[int, _Entry] = field(default_factory=dict)
    tokens: Counter[str] = field(default_factory=Counter)


class InProcBus:
    """The hub every `InProcTransport` of one test or simulation joins."""

    def __init__(
        self, *, chaos: ChaosConfig | None = None, rng: np.random.Generator | None = None
    ) -> None:
        self._rng = rng
        self._chaos = ChaosConfig()
        self.chaos = chaos or ChaosConfig()
        self._hub = _Hub()
        self._joined = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._delayed: list[tuple[float, int, _Entry, str, bytes]] = []  # a heap
        self._seq = 0
        self._frame: float | None = None
        self._timer: asyncio.TimerHandle | None = None
        self.stats: Counter[str] = Counter()  # published, delivered, dropped, duplicated, ...

    @property
    def chaos(self) -> ChaosConfig:
        return self._chaos

    @chaos.setter
    def chaos(self, chaos: ChaosConfig) -> None:
        """Chaos can change mid-run (e.g. a burst of loss); it needs the seeded rng."""
        if not chaos.is_noop and self._rng is None:
            raise ValueError("chaos needs a numpy.random.Generator: InProcBus(chaos=..., rng=...)")
        self._chaos = chaos

    def join(self, name: str | None = None) -> InProcTransport:
        """A new participant; call from the event loop all participants share."""
        loop = asyncio.get_running_loop()
        if self._loop is None:
            self._loop = loop
        elif self._loop is not loop:
            raise RuntimeError("all participants of an InProcBus must share one event loop")
        self._joined += 1
        zid = f"{self._joined:032x}"
        return InProcTransport(self, zid, name or f"inproc-{self._joined}", loop)

    # --- called by transports ---
    def _add(self, table: dict[int, _Entry], entry: _Entry) -> None:
        table[id(entry.reg)] = entry
        entry.reg.set_undeclare(lambda: table.pop(id(entry.reg), None))

    def _publish(self, key: str, payload: bytes, *, origin: object = None) -> None:
        self.stats["published"] += 1
        chaos = self._chaos
        for entry in list(self._hub.subs.values()):
            if not intersects(entry.keyexpr, key):
                continue
            if entry.remote_only and entry.transport is origin:
                continue
            if chaos.is_noop or not chaos.applies_to(key):
                self._deliver(entry, key, payload, 0.0)
                continue
            assert self._rng is not None
            fate = chaos_fate(chaos, self._rng.random(4))
            for what in fate.done:
                self.stats[what] += 1
            for _ in range(fate.copies):
                self._deliver(entry, key, payload, fate.delay_s)

    def _deliver(self, entry: _Entry, key: str, payload: bytes, delay_s: float) -> None:
        bridge = entry.transport._bridge
        self.stats["delivered"] += 1
        if delay_s <= 0:
            bridge.loop.call_soon(bridge.call, entry.reg, entry.handler, key, payload)
            return
        # Delayed deliveries wait in one heap ordered by (due, seq), not in per-message loop
        # timers: the loop orders timers by wall-clock time only, so the same seed could give a
        # different order. `due` counts from the time frozen for this loop iteration, so a burst
        # published in one iteration comes out in an order fixed by the draws alone.
        self._seq += 1
        due = self._frame_time(bridge.loop) + delay_s
        heapq.heappush(self._delayed, (due, self._seq, entry, key, payload))
        self._arm_timer(bridge.loop)

    def _frame_time(self, loop: asyncio.AbstractEventLoop) -> float:
        if self._frame is None:
            self._frame = loop.time()
            loop.call_soon(self._end_frame)  # runs in the next loop iteration
        return self._frame

    def _end_frame(self) -> None:
        self._frame = None

    def _arm_timer(self, loop: asyncio.AbstractEventLoop) -> None:
        due = self._delayed[0][0]
        if self._timer is not None and self._timer.when() <= due:
            return
        if self._timer is not None:
            self._timer.cancel()
        self._timer = loop.call_at(due, self._release_due, loop, due)

    def _release_due(self, loop: asyncio.AbstractEventLoop, armed_due: float) -> None:
        self._timer = None
        # asyncio may run a timer up to one clock resolution early: release what it was set for.
        now = max(loop.time(), armed_due)
        while self._delayed and self._delayed[0][0] <= now:
            _, _, entry, key, payload = heapq.heappop(self._delayed)
            entry.transport._bridge.call(entry.reg, entry.handler, key, payload)
        if self._delayed:
            self._arm_timer(loop)

    def _servers_for(self, key: str) -> list[_Entry]:
        return [e for e in self._hub.servers.values() if intersects(e.keyexpr, key)]

    def _token_changed(self, key: str, delta: int) -> None:
        tokens = self._hub.tokens
        alive_before = key in tokens
        tokens[key] += delta
        if tokens[key] <= 0:
            del tokens[key]
        alive_after = key in tokens
        if alive_before != alive_after:
            for entry in list(self._hub.watchers.values()):
                if intersects(entry.keyexpr, key):
                    bridge = entry.transport._bridge
                    bridge.loop.call_soon(bridge.call, entry.reg, entry.handler, key, alive_after)

    def _alive_keys(self, keyexpr: str) -> list[str]:
        return sorted(k for k in self._hub.tokens if intersects(keyexpr, k))


class InProcTransport:
    """One participant of an `InProcBus` (see `bus.transport` for the interface)."""

    def __init__(
        self, bus: InProcBus, zid: str, name: str, loop: asyncio.AbstractEventLoop
    ) -> None:
        self._bus = bus
        self._zid = zid
        self.name = name
        self._bridge = LoopBridge(loop, name)

    def __repr__(self) -> str:
        return f"<InProcTransport {self.name} zid={self._zid}>"

    @property
    def zid(self) -> str:
        return self._zid

    @property
    def handler_error(self) -> BaseException | None:
        return self._bridge.handler_error

    async def raise_handler_errors(self) -> NoReturn:
        await self._bridge.raise_handler_errors()

    def shed_counts(self) -> dict[str, int]:
        return self._bridge.shed_counts()  # nothing is shed here: all zeros

    async def publish(self, key: str, payload: bytes) -> None:
        self._bridge.check_open()
        validate_keyexpr(key)
        self._bus._publish(key, bytes(payload), origin=self)

    def subscribe(
        self,
        keyexpr: str,
        handler: SampleHandler,
        *,
        remote_only: bool = False,
        quiet: bool = False,
    ) -> Closeable:
        """`quiet` is allowed, not used: every sample is handled as it comes."""
        validate_keyexpr(keyexpr)
        reg = self._bridge.register(f"subscription {keyexpr}")
        self._bus._add(self._bus._hub.subs, _Entry(self, reg, keyexpr, handler, remote_only))
        return reg

    def let_wait(self, allowed: bool) -> None:
        pass  # nothing waits here

    def take_waiting(self) -> None:
        pass

    async def query(self, key: str, payload: bytes, *, timeout_s: float) -> list[tuple[str, bytes]]:
        self._bridge.check_open()
        validate_keyexpr(key)
        timeout_s = check_timeout(timeout_s)
        payload = bytes(payload)
        servers = self._bus._servers_for(key)
        if not servers:
            await asyncio.sleep(0)  # Zenoh answers "nobody" asynchronously too
            return []
        tasks = [
            e.transport._bridge.spawn(e.transport._answer(e, key, payload, self.zid))
            for e in servers
        ]
        done, _pending = await asyncio.wait(tasks, timeout=timeout_s)
        # Late answers are lost, as with a Zenoh query past its timeout; the servers' tasks run
        # on (and are cancelled when their transport closes).
        replies = []
        for task in tasks:
            if task in done and not task.cancelled() and task.result() is not None:
                replies.append(task.result())
        return replies

    async def _answer(
        self, entry: _Entry, key: str, payload: bytes, querier: str
    ) -> tuple[str, bytes] | None:
        """Run one server's handler for one query (on the server's side)."""
        bridge = self._bridge
        if not entry.reg.active or bridge.closed:
            return None
        try:
            reply = call_with_querier(querier, entry.handler, key, payload)  # type: ignore[arg-type]
            if inspect.isawaitable(reply):
                reply = await reply
        except Exception as exc:
            bridge.record(exc, entry.reg.description)
            return None
        if reply is None or not entry.reg.active:
            return None
        if not isinstance(reply, bytes | bytearray | memoryview):
            bridge.record(TypeError(f"query handler returned {type(reply).__name__}"), "serve")
            return None
        return reply_key(key, entry.keyexpr), bytes(reply)

    def serve(self, keyexpr: str, handler: QueryHandler) -> Closeable:
        validate_keyexpr(keyexpr)
        reg = self._bridge.register(f"queryable {keyexpr}")
        self._bus._add(self._bus._hub.servers, _Entry(self, reg, keyexpr, handler))
        return reg

    def declare_token(self, key: str) -> Closeable:
        validate_keyexpr(key)
        reg = self._bridge.register(f"token {key}")
        self._bus._token_changed(key, +1)
        reg.set_undeclare(lambda: self._bus._token_changed(key, -1))
        return reg

    def watch_liveliness(self, keyexpr: str, handler: LivelinessHandler) -> Closeable:
        validate_keyexpr(keyexpr)
        reg = self._bridge.register(f"liveliness watcher {keyexpr}")
        for key in self._bus._alive_keys(keyexpr):  # history first, as Zenoh's history=True
            self._bridge.loop.call_soon(self._bridge.call, reg, handler, key, True)
        self._bus._add(self._bus._hub.watchers, _Entry(self, reg, keyexpr, handler))
        return reg

    async def alive_tokens(self, keyexpr: str, *, timeout_s: float) -> list[str]:
        self._bridge.check_open()
        validate_keyexpr(keyexpr)
        check_timeout(timeout_s)
        await asyncio.sleep(0)
        return self._bus._alive_keys(keyexpr)

    async def close(self) -> None:
        await self._bridge.shutdown()
