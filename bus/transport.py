"""The transport interface every process talks through, and typed helpers on top of it.

Two implementations: `bus.zenoh_transport.ZenohTransport` (real Zenoh) and
`bus.inproc.InProcTransport` (an in-process hub with seeded chaos, for tests). A transport
moves opaque bytes; `bus.codec` turns them into messages (see the helpers at the bottom).

Interface (all handlers run on the event loop thread, never on a Zenoh thread)::

    class Transport(Protocol):
        zid: str                                           # property; alphanumeric session id
        async def publish(key, payload: bytes) -> None     # never blocks on congestion (DROP)
        def subscribe(keyexpr, handler: (key, payload) -> None, *, remote_only=False,
                      quiet=False) -> Closeable
            # remote_only: not what this same transport publishes (a robot's own messages)
            # quiet: while let_wait(True) holds, its samples wait without waking the loop; they
            # run, in order with the rest, at the loop's next wake or at take_waiting()
        def let_wait(allowed: bool) -> None                # False: wake for what waits, at once
        def take_waiting() -> None                         # on the loop: run what waits now
        async def query(key, payload, *, timeout_s) -> list[(key, payload)]
            # every matching server is asked; [] when nobody answers within timeout_s
        def serve(keyexpr, handler: (key, payload) -> bytes | None | Awaitable[...]) -> Closeable
            # a queryable; the handler's bytes go back to the querier, None means no reply;
            # a handler that answers at once is called without a task of its own
        def declare_token(key) -> Closeable                # liveliness token
        def watch_liveliness(keyexpr, handler: (key, alive: bool) -> None) -> Closeable
            # reports tokens that already exist (history) then every appearance/disappearance
        async def alive_tokens(keyexpr, *, timeout_s) -> list[str]   # sorted keys
        handler_error: BaseException | None                # property; first handler exception
        async def raise_handler_errors() -> NoReturn       # raises the first handler exception
        def shed_counts() -> dict[str, int]                # what the receive path shed, by reason
        async def close() -> None                          # idempotent

Typed helpers (messages instead of bytes; a payload that does not decode is counted in a
`bus.codec.DropCounter`, never raised): `publish_message`, `subscribe_messages` (with a
`KeySpace`, a payload on robot k's key must come from robot k), `serve_messages`,
`query_messages`.

Errors: `TransportError` when Zenoh refuses (cannot open, connect, declare, publish);
`TransportClosedError` (a subclass) for use after `close()`; `ValueError` for bad arguments
(a non-positive timeout, an invalid key expression).

Semantics common to both implementations:

- A publication reaches every matching subscription, the publisher's own included. Delivery
  is asynchronous (never inside `publish`); with Zenoh a subscription declared a moment ago
  may miss the first publications while its declaration propagates. Reliability comes from
  seq numbers and retries, never from blocking.
- Keys of `publish`/`query` should be concrete; wildcards `*` (one chunk) and `**` (any number
  of chunks, zero included) are for `subscribe`/`serve`/liveliness.
- Queries and `alive_tokens` are snapshots of what this session's routing knows: right after
  a session (or a server, or a token) appears they may come back empty for a few ms although
  a `watch_liveliness` already reported the token. Retry; track liveliness with the watcher.
- A query reply carries the query's key (or the server's key expression when the query key
  has wildcards and the server's has none).
- What a session receives waits for the loop in a bounded `bus.shedding.Inbox`: a payload
  over its tag's size, beyond its sender's rate, or with the inbox full is dropped before it
  is copied or decoded, and a state message (pose, status) replaces its sender's unread one;
  `shed_counts()` says how many, per reason (docs/security.md, load shedding). The in-process
  bus delivers everything.
- A handler that raises is our bug: the exception is logged, kept in `handler_error`, and
  re-raised by `raise_handler_errors()`; run that in the process's TaskGroup so a handler bug
  ends the process instead of leaving it half alive. Delivery to other handlers goes on.
- After `close()` (of the transport or of one registration) no handler runs again; the
  transport's liveliness tokens disappear for the watchers; `publish`/`query`/`subscribe`/...
  raise `TransportClosedError`.
"""

from __future__ import annotations

import asyncio
import contextvars
import inspect
import logging
import threading
import time
from collections.abc import Awaitable, Callable, Coroutine
from typing import Any, NoReturn, Protocol, TypeVar, runtime_checkable

from bus.codec import DropCounter, encode
from bus.keys import KeySpace
from bus.schemas import Message
from bus.shedding import ACCEPTED, SAMPLE, DrainPacer, Inbox, ShedLimits

__all__ = [
    "Closeable",
    "LivelinessHandler",
    "QueryHandler",
    "SampleHandler",
    "Transport",
    "TransportClosedError",
    "TransportError",
    "publish_message",
    "query_messages",
    "serve_messages",
    "subscribe_messages",
]

_log = logging.getLogger(__name__)
_T = TypeVar("_T")

SampleHandler = Callable[[str, bytes], None]
# A query handler answers at once (bytes, or None: no reply) or later (an awaitable of that).
QueryHandler = Callable[[str, bytes], Awaitable[bytes | None] | bytes | None]

# Who asks the query a handler is answering: the session id the querier attached (every query
# of ours carries its session's zid as the Zenoh attachment; "" when a querier attached none).
# Self-reported: it tells sessions apart, it proves nothing (docs/security.md). None outside a
# query handler, or on a transport that cannot tell.
QUERIER: contextvars.ContextVar[str | None] = contextvars.ContextVar("querier", default=None)


def call_with_querier(querier: str | None, handler: QueryHandler, key: str, data: bytes) -> Any:
    """`handler(key, data)` with `QUERIER` set to `querier` while it runs."""
    token = QUERIER.set(querier)
    try:
        return handler(key, data)
    finally:
        QUERIER.reset(token)


LivelinessHandler = Callable[[str, bool], None]


class TransportError(RuntimeError):
    """The transport failed (could not open, connect, declare ...)."""


class TransportClosedError(TransportError):
    """The transport was used after `close()`."""


@runtime_checkable
class Closeable(Protocol):
    def close(self) -> None: ...


@runtime_checkable
class Transport(Protocol):
    @property
    def zid(self) -> str: ...

    @property
    def handler_error(self) -> BaseException | None: ...

    async def publish(self, key: str, payload: bytes) -> None: ...

    def subscribe(
        self,
        keyexpr: str,
        handler: SampleHandler,
        *,
        remote_only: bool = False,
        quiet: bool = False,
    ) -> Closeable: ...

    def let_wait(self, allowed: bool) -> None: ...

    def take_waiting(self) -> None: ...

    async def query(
        self, key: str, payload: bytes, *, timeout_s: float
    ) -> list[tuple[str, bytes]]: ...

    def serve(self, keyexpr: str, handler: QueryHandler) -> Closeable: ...

    def declare_token(self, key: str) -> Closeable: ...

    def watch_liveliness(self, keyexpr: str, handler: LivelinessHandler) -> Closeable: ...

    async def alive_tokens(self, keyexpr: str, *, timeout_s: float) -> list[str]: ...

    async def raise_handler_errors(self) -> NoReturn: ...

    def shed_counts(self) -> dict[str, int]: ...

    async def close(self) -> None: ...


def check_timeout(timeout_s: float) -> float:
    if isinstance(timeout_s, bool) or not isinstance(timeout_s, int | float) or not timeout_s > 0:
        raise ValueError(f"timeout_s must be a positive number of seconds, not {timeout_s!r}")
    return float(timeout_s)


def reply_key(query_key: str, server_keyexpr: str) -> str:
    """The key a server replies on (see the module docstring)."""
    if "*" in query_key and "*" not in server_keyexpr:
        return server_keyexpr
    return query_key


class Registration:
    """A subscription, queryable, token or watcher; `close()` stops it (idempotent).

    `undeclare` releases the underlying resource; it runs at most once.
    """

    __slots__ = ("_owner", "_undeclare", "active", "description")

    def __init__(
        self, owner: LoopBridge, description: str, undeclare: Callable[[], None] | None = None
    ) -> None:
        self._owner = owner
        self._undeclare = undeclare
        self.description = description
        self.active = True

    def set_undeclare(self, undeclare: Callable[[], None]) -> None:
        self._undeclare = undeclare

    def close(self) -> None:
        self._stop(undeclare=True)

    def _stop(self, *, undeclare: bool) -> None:
        if not self.active:
            return
        self.active = False
        self._owner.forget(self)
        release, self._undeclare = self._undeclare, None
        if undeclare and release is not None:
            try:
                release()
            except Exception:  # closing must not fail; the session close cleans up anyway
                _log.debug("undeclaring %s failed", self.description, exc_info=True)

    def __repr__(self) -> str:
        state = "active" if self.active else "closed"
        return f"<Registration {self.description} {state}>"


class LoopBridge:
    """Loop-side bookkeeping shared by the transports: registrations, handler calls, tasks.

    Everything here runs on the loop thread but `post` and `offer`, which the Zenoh transport's
    threads call to get there: they put into one bounded `bus.shedding.Inbox` under a lock, and
    the loop takes from it in batches of `DRAIN_BATCH`.
    """

    DRAIN_BATCH = 256  # entries handled before the loop runs its other callbacks again

    def __init__(
        self, loop: asyncio.AbstractEventLoop, name: str, limits: ShedLimits | None = None
    ) -> None:
        self.loop = loop
        self.name = name
        self.closed = False
        self._registrations: dict[int, Registration] = {}
        self._tasks: set[asyncio.Task[Any]] = set()
        self._error: BaseException | None = None
        self._error_event = asyncio.Event()
        self._lock = threading.Lock()
        self._inbox = Inbox(limits) if limits is not None else Inbox()
        self.limits = self._inbox.limits
        self._pacer = DrainPacer()
        self._wake_pending = False
        self._let_wait = False  # whether quiet samples may wait for the loop's next wake

    # --- thread side ---
    def post(self, fn: Callable[..., None], *args: Any) -> bool:
        """Schedule fn(*args) on the loop from any thread, in order, never shed (our own
        callbacks); False if the loop is gone.

        Posts that arrive while the loop has not yet woken up for an earlier one ride along with
        it: one wake-up (a write to the loop's self-pipe) per burst, not per message.
        """
        with self._lock:
            self._inbox.put_control((fn, args))
            wake, self._wake_pending = not self._wake_pending, True
        return self._wake() if wake else True

    def offer(
        self,
        make: Callable[[], tuple[Callable[..., None], tuple[Any, ...]]],
        *,
        key: str,
        size: int,
        zid: str = "",
        kind: str = SAMPLE,
        channel: Registration | None = None,
        quiet: bool = False,
    ) -> str:
        """What a peer sent, `size` bytes on `key` (from session `zid`) for registration
        `channel`: `make()` gives the (fn, args) to run on the loop, and is called only if the
        inbox lets it in; a `quiet` one wakes no one while `let_wait` allows. Returns
        `bus.shedding.ACCEPTED` or the reason it was shed."""
        now = time.monotonic()
        where = None if channel is None else id(channel)
        with self._lock:
            verdict = self._inbox.offer(
                make, key=key, size=size, zid=zid, now=now, kind=kind, channel=where
            )
            wake = verdict == ACCEPTED and not self._wake_pending
            if wake and quiet and self._let_wait:
                wake = False
            if wake:
                self._wake_pending = True
        if wake:
            self._wake()
        return verdict

    def let_wait(self, allowed: bool) -> None:
        """Whether quiet samples may wait for the loop's next wake; when no longer, the loop
        is woken for those that wait."""
        with self._lock:
            self._let_wait = allowed
            wake = not allowed and len(self._inbox) > 0 and not self._wake_pending
            if wake:
                self._wake_pending = True
        if wake:
            self._wake()

    def take_waiting(self) -> None:
        """On the loop: run what waits in the inbox now."""
        if len(self._inbox):
            self._drain_inbox()

    def count_shed(self, reason: str) -> None:
        """A receive the transport refused itself (e.g. a query's replies beyond the bound)."""
        with self._lock:
            self._inbox.counts[reason] += 1

    def shed_counts(self) -> dict[str, int]:
        with self._lock:
            return self._inbox.as_dict()

    def _wake(self) -> bool:
        try:
            self.loop.call_soon_threadsafe(self._drain_inbox)
        except RuntimeError:  # loop closed: the process is shutting down, nothing to deliver to
            return False
        return True

    def _drain_inbox(self) -> None:
        with self._lock:
            batch = self._inbox.take(self.DRAIN_BATCH)
            again = self._pacer.after_drain(self.loop.time(), len(batch), len(self._inbox))
            if again is None:  # a post racing with this drain wakes the loop again
                self._wake_pending = False
        for fn, args in batch:
            try:
                fn(*args)
            except Exception as exc:  # one bad callback must not strand the ones behind it
                self.record(exc, "a callback from a Zenoh thread")
        if again == 0.0:  # the rest after the loop's other callbacks (timers, our own tasks)
            self.loop.call_soon(self._drain_inbox)
        elif again is not None:  # busy: arrivals wait for the next paced drain
            self.loop.call_later(again, self._drain_inbox)

    # --- loop side ---
    def check_open(self) -> None:
        if self.closed:
            raise TransportClosedError(f"transport {self.name} is closed")

    def register(self, description: str) -> Registration:
        self.check_open()
        reg = Registration(self, description)
        self._registrations[id(reg)] = reg
        return reg

    def forget(self, reg: Registration) -> None:
        self._registrations.pop(id(reg), None)

    def call(self, reg: Registration, handler: Callable[..., None], *args: Any) -> None:
        """Run a handler for `reg` unless it (or the transport) has been closed meanwhile."""
        if not reg.active or self.closed:
            return
        try:
            handler(*args)
        except Exception as exc:
            self.record(exc, reg.description)

    def spawn(self, coro: Coroutine[Any, Any, _T]) -> asyncio.Task[_T]:
        """A task that `shutdown` cancels (query handlers)."""
        task = self.loop.create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    def record(self, exc: BaseException, where: str) -> None:
        _log.error("handler of %s on %s raised", where, self.name, exc_info=exc)
        if self._error is None:
            self._error = exc
            self._error_event.set()

    @property
    def handler_error(self) -> BaseException | None:
        return self._error

    async def raise_handler_errors(self) -> NoReturn:
        await self._error_event.wait()
        assert self._error is not None
        raise self._error

    async def shutdown(self, *, undeclare: bool = True) -> None:
        """Stop every registration and cancel handler tasks; idempotent.

        undeclare=False: only stop calling handlers (closing the Zenoh session releases all).
        """
        self.closed = True
        for reg in list(self._registrations.values()):
            reg._stop(undeclare=undeclare)
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        if tasks:
            await asyncio.gather(*tasks, return_exceptions=True)


# --- typed helpers: messages instead of bytes; garbage is counted, never raised ---------------


_UNPARSED: Any = object()
_SENDER_KEYS = 4096  # keys a subscription remembers the sender of (then forgets them all)


async def publish_message(transport: Transport, key: str, msg: Message) -> None:
    await transport.publish(key, encode(msg))


def subscribe_messages(
    transport: Transport,
    keyexpr: str,
    handler: Callable[[str, Message], None],
    *,
    drops: DropCounter,
    keys: KeySpace | None = None,
    remote_only: bool = False,
    quiet: bool = False,
) -> Closeable:
    """Subscribe and decode. With `keys`, a payload on a robot's key must come from that robot;
    with `remote_only`, what this transport publishes itself is not delivered back to it;
    `quiet`: see `Transport.subscribe`."""

    senders: dict[str, int | None] = {}  # key -> the robot it names, parsed once (bounded)

    def on_sample(key: str, payload: bytes) -> None:
        expect = senders.get(key, _UNPARSED) if keys is not None else None
        if expect is _UNPARSED:
            parsed = keys.parse_robot_key(key)  # type: ignore[union-attr]
            expect = None if parsed is None else parsed[0]
            if len(senders) >= _SENDER_KEYS:
                senders.clear()
            senders[key] = expect
        msg = drops.decode(payload, expect_robot=expect)
        if msg is not None:
            handler(key, msg)

    return transport.subscribe(keyexpr, on_sample, remote_only=remote_only, quiet=quiet)


def serve_messages(
    transport: Transport,
    keyexpr: str,
    handler: Callable[[str, Message], Awaitable[Message | None] | Message | None],
    *,
    drops: DropCounter,
    robot_of: Callable[[str], int | None] | None = None,
) -> Closeable:
    """Serve decoded requests; a request that does not decode is counted and not answered.

    `handler` answers at once (a message, or None for no reply) or returns an awaitable.
    `robot_of(key)`: the robot id a query's key names (`KeySpace.parse_world_query_key`); a
    request for another robot is counted `sender_mismatch` and not answered.
    """

    async def answer_later(reply: Awaitable[Message | None]) -> bytes | None:
        msg = await reply
        return None if msg is None else encode(msg)

    def on_query(key: str, payload: bytes) -> Awaitable[bytes | None] | bytes | None:
        expect = robot_of(key) if robot_of is not None else None
        if robot_of is not None and expect is None:
            drops.count("wrong_key", key)
            return None
        request = drops.decode(payload, expect_robot=expect)
        if request is None:
            return None
        reply = handler(key, request)
        if inspect.isawaitable(reply):
            return answer_later(reply)
        return None if reply is None else encode(reply)

    return transport.serve(keyexpr, on_query)


async def query_messages(
    transport: Transport, key: str, request: Message, *, timeout_s: float, drops: DropCounter
) -> list[Message]:
    """Ask every server of `key`; the replies that decode (garbage is counted)."""
    replies = await transport.query(key, encode(request), timeout_s=timeout_s)
    decoded = (drops.decode(payload) for _, payload in replies)
    return [msg for msg in decoded if msg is not None]
