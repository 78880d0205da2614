"""The `bus.transport.Transport` interface over Eclipse Zenoh (zenoh-python 1.10), bridged to
asyncio (the key space and wire contract: docs/wire.md).

zenoh-python has no asyncio API and runs callbacks on its own threads. The rules kept here:

- A Zenoh callback only reads the key, the payload's length and the sender's attached session
  id, offers them to the bridge's bounded inbox (`bus.shedding`: size, rate and queue bounds,
  applied before anything is copied or decoded), copies the bytes out if they are let in, and
  wakes the loop with ``loop.call_soon_threadsafe``; it makes no Zenoh call but dropping a shed
  query, and never blocks. The handlers run on the loop thread.
- Every publication and query carries the session's zid as its attachment, so that a receiver
  gives each session its own rate bound (a client without one shares a bound with the others).
- ``zenoh.open`` and ``Session.close`` block for a while: they run in a worker thread.
- Publishers are declared once per key, cached, with ``CongestionControl.DROP``.
- Every ``get`` (queries and liveliness queries) has an explicit timeout and uses a callback
  handler, so no thread, least of all the loop, ever blocks iterating replies. Queries go to
  every matching queryable (``QueryTarget.ALL``) with no consolidation: Zenoh's default
  consolidation keeps one reply per key, which would silently merge two servers' answers.
  Queries use ``CongestionControl.DROP``; replies inherit the query's QoS, so replying from the
  loop thread cannot block it either.
- A queryable's callback hands the `zenoh.Query` to the loop; the loop runs the async handler,
  replies and then calls ``query.drop()``: zenoh-python only sends the querier its final
  message when the Query object is finalized, and CPython finalizers are not a contract.

Connecting (`open_zenoh`): a ``config_file`` (json5) is loaded first, then our overrides: the
mode (default: the file's, else ``peer``), ``connect``/``listen`` endpoints when given, and
multicast scouting (off unless asked for; with it off, the scouting delay defaults to 0 so
``open`` does not wait 500 ms for scouting replies that cannot come), and Zenoh's shared memory
transport (off: on one machine it has every receiver of a message over 3 KB, such as a large
team's ``tick``, map its sender's 16 MB pool, which counts in each robot's RSS, and it cost a
robot more CPU per tick than copying; docs/performance.md).

Pitfall: two *peers* connected to one router only exchange data if they can connect to each
other directly (the router's gossip tells them where); a peer that listens nowhere hears no
other peer. Peers keep Zenoh's default listener (``tcp/[::]:0``) unless ``listen`` says
otherwise; clients need no listener, the router relays for them.
"""

from __future__ import annotations

import asyncio
import ctypes
import inspect
import itertools
import json
import logging
import threading
from collections.abc import Awaitable, Mapping, Sequence
from pathlib import Path
from threading import get_ident
from typing import Any, Literal, NoReturn

import zenoh

from bus.shedding import ACCEPTED, ALIVE, OVERSIZE, QUERY, RATE, ShedLimits
from bus.transport import (
    Closeable,
    LivelinessHandler,
    LoopBridge,
    QueryHandler,
    Registration,
    SampleHandler,
    TransportError,
    call_with_querier,
    check_timeout,
    reply_key,
)

__all__ = ["ZenohTransport", "build_config", "open_zenoh"]

_log = logging.getLogger(__name__)

Mode = Literal["peer", "client", "router"]
_MODES = ("peer", "client", "router")
# How long past its own timeout we wait for Zenoh to report a get as finished.
_GET_GRACE_S = 0.5
_MAX_ZID = 64  # characters of an attached session id we keep
_logging_initialised = False


def build_config(
    *,
    mode: Mode | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | Path | None = None,
    scouting_multicast: bool | None = False,
    shared_memory: bool | None = False,
    settings: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """A Zenoh config: `config_file` (json5) if given, then our overrides (module docstring;
    None: the file's or Zenoh's default), then `settings` (config key -> value, e.g. TLS and
    access control from bus.zenoh_security)."""
    if mode is not None and mode not in _MODES:
        raise ValueError(f"zenoh mode must be one of {_MODES}, not {mode!r}")
    for what, endpoints in (("connect", connect), ("listen", listen)):
        if isinstance(endpoints, str):
            raise ValueError(f"{what} must be a list of endpoints, not the string {endpoints!r}")
    if config_file is not None:
        try:
            config = zenoh.Config.from_file(str(config_file))
        except (zenoh.ZError, OSError) as exc:
            raise ValueError(f"bad zenoh config file {config_file}: {exc}") from None
    else:
        config = zenoh.Config()

    def is_set(key: str) -> bool:
        return json.loads(config.get_json(key)) is not None

    def insert(key: str, value: Any) -> None:
        try:
            config.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise ValueError(f"bad zenoh setting {key}={value!r}: {exc}") from None

    if mode is not None or not is_set("mode"):
        insert("mode", mode or "peer")
    if connect:
        insert("connect/endpoints", list(connect))
    if listen:
        insert("listen/endpoints", list(listen))
    if scouting_multicast is not None:
        insert("scouting/multicast/enabled", scouting_multicast)
    if not scouting_multicast and not is_set("scouting/delay"):
        insert("scouting/delay", 0)
    if shared_memory is not None:
        insert("transport/shared_memory/enabled", shared_memory)
    for key, value in (settings or {}).items():
        insert(key, value)
    return config


def _init_logging_once() -> None:
    # Zenoh's Rust logs go to stdout only if RUST_LOG is set; handy when debugging a deployment.
    global _logging_initialised
    if not _logging_initialised:
        _logging_initialised = True
        zenoh.try_init_log_from_env()


def open_session(config: zenoh.Config, *, what: str) -> zenoh.Session:
    """zenoh.open, blocking; ZError becomes a TransportError naming `what` we tried."""
    _init_logging_once()
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise TransportError(f"cannot open zenoh session ({what}): {exc}") from None


async def open_zenoh(
    *,
    mode: Literal["peer", "client"] | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | Path | None = None,
    scouting_multicast: bool | None = False,
    name: str | None = None,
    settings: Mapping[str, Any] | None = None,
) -> ZenohTransport:
    """Open a Zenoh session (in a worker thread) bound to the running loop.

    Raises TransportError when Zenoh refuses (e.g. a client whose router is not there),
    ValueError on a bad setting.
    """
    if mode == "router":
        raise ValueError("open_zenoh is for peers and clients; use bus.router for a router")
    config = build_config(
        mode=mode,
        connect=connect,
        listen=listen,
        config_file=config_file,
        scouting_multicast=scouting_multicast,
        settings=settings,
    )
    loop = asyncio.get_running_loop()
    what = f"mode={mode or 'from config'}, connect={list(connect)}, listen={list(listen)}"
    session = await asyncio.to_thread(open_session, config, what=what)
    return ZenohTransport(session, loop, name=name)


class ZenohTransport:
    """A Zenoh session seen through the `bus.transport.Transport` interface."""

    def __init__(
        self,
        session: zenoh.Session,
        loop: asyncio.AbstractEventLoop,
        *,
        name: str | None = None,
        limits: ShedLimits | None = None,
    ) -> None:
        self._session = session
        self._zid = str(session.zid())
        self._attachment = self._zid.encode()
        self.name = name or f"zenoh-{self._zid[:8]}"
        self._bridge = LoopBridge(loop, self.name, limits)
        self._limits = self._bridge.limits
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._closing: asyncio.Task[None] | None = None

    def __repr__(self) -> str:
        return f"<ZenohTransport {self.name} zid={self._zid}>"

    @property
    def zid(self) -> str:
        return self._zid

    @property
    def handler_error(self) -> BaseException | None:
        return self._bridge.handler_error

    async def raise_handler_errors(self) -> NoReturn:
        await self._bridge.raise_handler_errors()

    def shed_counts(self) -> dict[str, int]:
        return self._bridge.shed_counts()

    # --- pub/sub ---

    async def publish(self, key: str, payload: bytes) -> None:
        self._bridge.check_open()
        publisher = self._publishers.get(key)
        try:
            if publisher is None:
                publisher = self._session.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.DROP
                )
                self._publishers[key] = publisher
            publisher.put(payload, attachment=self._attachment)
        except zenoh.ZError as exc:
            raise TransportError(f"{self.name}: cannot publish on {key!r}: {exc}") from None

    def subscribe(
        self,
        keyexpr: str,
        handler: SampleHandler,
        *,
        remote_only: bool = False,
        quiet: bool = False,
    ) -> Closeable:
        bridge = self._bridge
        reg = bridge.register(f"subscription {keyexpr}")

        def on_sample(sample: zenoh.Sample) -> None:  # a Zenoh thread: offer, copy, return
            key, payload = str(sample.key_expr), sample.payload
            bridge.offer(
                lambda: (bridge.call, (reg, handler, key, payload.to_bytes())),
                key=key,
                size=len(payload),
                zid=_attached(sample.attachment),
                channel=reg,
                quiet=quiet,
            )

        origin = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
        sub = self._declare(
            reg,
            lambda: self._session.declare_subscriber(
                keyexpr, _direct(on_sample), allowed_origin=origin
            ),
        )
        reg.set_undeclare(sub.undeclare)
        return reg

    def let_wait(self, allowed: bool) -> None:
        self._bridge.let_wait(allowed)

    def take_waiting(self) -> None:
        self._bridge.take_waiting()

    # --- query/reply ---

    async def query(self, key: str, payload: bytes, *, timeout_s: float) -> list[tuple[str, bytes]]:
        bridge = self._bridge
        bridge.check_open()
        timeout_s = check_timeout(timeout_s)
        done = bridge.loop.create_future()
        replies: list[tuple[str, bytes]] = []
        taken = _Counter()

        def add(item: tuple[str, bytes]) -> None:
            if not done.done():
                replies.append(item)

        def finish() -> None:
            if not done.done():
                done.set_result(None)

        def on_reply(reply: zenoh.Reply) -> None:  # a Zenoh thread: bounded, then copied
            ok = reply.ok
            if ok is None:
                return
            payload = ok.payload
            if len(payload) > self._limits.default_max_bytes:
                bridge.count_shed(OVERSIZE)
            elif taken.next() > self._limits.replies_per_query:
                bridge.count_shed(RATE)
            else:
                bridge.post(add, (str(ok.key_expr), payload.to_bytes()))

        def on_done() -> None:  # a Zenoh thread, after the last reply
            bridge.post(finish)

        try:
            self._session.get(
                key,
                _direct(on_reply, on_done),
                payload=payload,
                attachment=self._attachment,  # who asks (QUERIER on the answering side)
                timeout=timeout_s,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                congestion_control=zenoh.CongestionControl.DROP,
            )
        except zenoh.ZError as exc:
            raise TransportError(f"{self.name}: cannot query {key!r}: {exc}") from None
        try:
            await asyncio.wait_for(done, timeout_s + _GET_GRACE_S)
        except TimeoutError:
            _log.debug("%s: query %s: zenoh never reported its end", self.name, key)
        return list(replies)

    def serve(self, keyexpr: str, handler: QueryHandler) -> Closeable:
        bridge = self._bridge
        reg = bridge.register(f"queryable {keyexpr}")

        def on_query(query: zenoh.Query) -> None:  # a Zenoh thread: offer, copy, return
            body, key = query.payload, str(query.key_expr)
            querier = _attached(query.attachment)
            # The Query object travels to the loop: it is what we reply through, and dropping it
            # there finalizes the query. If the loop is gone, it is finalized when freed here.
            verdict = bridge.offer(
                lambda: (
                    self._on_query,
                    (reg, keyexpr, handler, query, key, body.to_bytes() if body else b"", querier),
                ),
                key=key,
                size=len(body) if body is not None else 0,
                zid=querier,
                kind=QUERY,
            )
            if verdict != ACCEPTED:  # the querier hears the end of its query now
                _drop_query(query)

        queryable = self._declare(
            reg, lambda: self._session.declare_queryable(keyexpr, _direct(on_query))
        )
        reg.set_undeclare(queryable.undeclare)
        return reg

    def _on_query(
        self,
        reg: Registration,
        keyexpr: str,
        handler: QueryHandler,
        query: zenoh.Query,
        key: str,
        data: bytes,
        querier: str,
    ) -> None:
        if not reg.active or self._bridge.closed:
            _drop_query(query)
            return
        try:
            reply = call_with_querier(querier, handler, key, data)
        except Exception as exc:
            self._bridge.record(exc, reg.description)
            _drop_query(query)
            return
        if inspect.isawaitable(reply):
            self._bridge.spawn(self._answer_later(reg, keyexpr, reply, query, key))
        else:
            self._answer(reg, keyexpr, reply, query, key)

    async def _answer_later(
        self,
        reg: Registration,
        keyexpr: str,
        pending: Awaitable[bytes | None],
        query: zenoh.Query,
        key: str,
    ) -> None:
        try:
            reply = await pending
        except Exception as exc:
            self._bridge.record(exc, reg.description)
            _drop_query(query)
            return
        except BaseException:  # cancelled (the transport is closing): the querier times out
            _drop_query(query)
            raise
        self._answer(reg, keyexpr, reply, query, key)

    def _answer(
        self, reg: Registration, keyexpr: str, reply: object, query: zenoh.Query, key: str
    ) -> None:
        try:
            if reply is None or not reg.active or self._bridge.closed:
                return
            if not isinstance(reply, bytes | bytearray | memoryview):
                self._bridge.record(
                    TypeError(f"query handler returned {type(reply).__name__}"), reg.description
                )
                return
            try:
                query.reply(reply_key(key, keyexpr), bytes(reply))
            except zenoh.ZError as exc:  # e.g. the session is closing; the querier times out
                _log.debug("%s: reply to %s failed: %s", self.name, key, exc)
        finally:
            _drop_query(query)

    # --- liveliness ---

    def declare_token(self, key: str) -> Closeable:
        reg = self._bridge.register(f"token {key}")
        token = self._declare(reg, lambda: self._session.liveliness().declare_token(key))
        reg.set_undeclare(token.undeclare)
        return reg

    def watch_liveliness(self, keyexpr: str, handler: LivelinessHandler) -> Closeable:
        bridge = self._bridge
        reg = bridge.register(f"liveliness watcher {keyexpr}")

        def on_sample(sample: zenoh.Sample) -> None:  # a Zenoh thread
            key, alive = str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT
            # the latest state of each token waits; its appearance and its end both count
            bridge.offer(
                lambda: (bridge.call, (reg, handler, key, alive)),
                key=key,
                size=0,
                kind=ALIVE,
                channel=reg,
            )

        sub = self._declare(
            reg,
            lambda: self._session.liveliness().declare_subscriber(
                keyexpr, _direct(on_sample), history=True
            ),
        )
        reg.set_undeclare(sub.undeclare)
        return reg

    async def alive_tokens(self, keyexpr: str, *, timeout_s: float) -> list[str]:
        bridge = self._bridge
        bridge.check_open()
        timeout_s = check_timeout(timeout_s)
        done = bridge.loop.create_future()
        keys: set[str] = set()
        taken = _Counter()

        def add(key: str) -> None:
            if not done.done():
                keys.add(key)

        def finish() -> None:
            if not done.done():
                done.set_result(None)

        def on_reply(reply: zenoh.Reply) -> None:  # a Zenoh thread
            ok = reply.ok
            if ok is None:
                return
            if taken.next() > self._limits.max_tokens_per_query:
                bridge.count_shed(RATE)
            else:
                bridge.post(add, str(ok.key_expr))

        def on_done() -> None:  # a Zenoh thread
            bridge.post(finish)

        try:
            self._session.liveliness().get(keyexpr, _direct(on_reply, on_done), timeout=timeout_s)
        except zenoh.ZError as exc:
            raise TransportError(f"{self.name}: cannot query tokens {keyexpr!r}: {exc}") from None
        try:
            await asyncio.wait_for(done, timeout_s + _GET_GRACE_S)
        except TimeoutError:
            _log.debug("%s: liveliness get %s: zenoh never reported its end", self.name, keyexpr)
        return sorted(keys)

    # --- lifecycle ---

    def _declare(self, reg: Registration, declare: Any) -> Any:
        try:
            return declare()
        except zenoh.ZError as exc:
            reg.close()
            raise TransportError(f"{self.name}: cannot declare {reg.description}: {exc}") from None

    async def close(self) -> None:
        """Stop every handler, then close the session in a worker thread (idempotent).

        Closing the session undeclares everything it declared, so watchers elsewhere see this
        session's liveliness tokens disappear.
        """
        if self._closing is None:
            self._closing = asyncio.ensure_future(self._close())
        await asyncio.shield(self._closing)

    async def _close(self) -> None:
        await self._bridge.shutdown(undeclare=False)
        self._publishers.clear()
        try:
            await asyncio.to_thread(self._session.close)
        except zenoh.ZError as exc:
            _log.warning("%s: closing the zenoh session failed: %s", self.name, exc)


def _direct(callback: Any, drop: Any = None) -> zenoh.handlers.Callback:
    """A callback run on the Zenoh thread that received the data.

    zenoh-python's default (``indirect=True``) runs each callback handler in a Python thread of
    its own, fed through a channel: one more thread hop (and GIL hand-over) per message, and a
    new thread for every ``get``. Our callbacks only copy bytes and hand them to the loop, so
    they are safe to run where the data arrives. The thread keeps its Python thread state
    between calls (`_keep_thread_state`).
    """

    def run(arg: Any) -> None:
        if get_ident() not in _seen_threads and len(_seen_threads) < _MAX_SEEN_THREADS:
            _keep_thread_state()
        callback(arg)

    return zenoh.handlers.Callback(run, drop, indirect=False)


# Zenoh's threads are not Python's: each callback makes and frees a Python thread state (and
# its frame stack, an mmap) unless the thread holds one. We make each one hold its own, once.
# A callback may also run on a thread of ours (a session delivering to itself): not those.
_seen_threads: set[int] = set()
_kept_threads: set[int] = set()
_MAX_SEEN_THREADS = 256  # past this (threads that come and go), nothing more is kept
_MAX_KEPT_THREADS = 64


def _keep_thread_state() -> None:
    """Called with the GIL held, on the first callback a thread runs: if it is one of Zenoh's
    threads, one more PyGILState_Ensure that is never released, so that its thread state
    outlives each callback (pyo3's own Ensure/Release pair then only takes and drops the GIL)."""
    ident = get_ident()
    _seen_threads.add(ident)
    if len(_kept_threads) >= _MAX_KEPT_THREADS:
        return
    if any(t.ident == ident for t in threading.enumerate()):
        return  # a Python thread (the loop's, a worker's): Python manages its state
    _kept_threads.add(ident)
    ctypes.pythonapi.PyGILState_Ensure()


def _attached(attachment: zenoh.ZBytes | None) -> str:
    """The session id a sender attached (ours do), or ""."""
    if attachment is None or len(attachment) > _MAX_ZID:
        return ""
    return attachment.to_bytes().decode("ascii", "replace")


class _Counter:
    """A count that Zenoh's threads may bump concurrently (the GIL makes `next` atomic)."""

    __slots__ = ("_it",)

    def __init__(self) -> None:
        self._it = itertools.count(1)

    def next(self) -> int:
        return next(self._it)


def _drop_query(query: zenoh.Query) -> None:
    try:
        query.drop()
    except zenoh.ZError:  # already dropped or the session is gone
        pass
