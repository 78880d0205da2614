"""Seeded message-level chaos on what one participant publishes: `ChaosTransport`.

`ChaosTransport(inner, config, rng)` is a `bus.transport.Transport` that wraps another one (a
robot's Zenoh session, say) and applies `bus.chaos_config.ChaosConfig` to this participant's own
publications, with the in-process bus's semantics moved from "per delivery" to "per publication":

- only keys whose last chunk (the *family*: ``pose``, ``claim``, ``reserve``, ``status`` ...)
  is in ``config.families`` are touched (None: every family);
- each touched publication draws four uniforms from the `numpy.random.Generator` handed in, in
  the same order as `InProcBus` (drop, duplicate, reorder, delay): it is dropped with
  probability ``drop``; otherwise delayed by ``U(delay_s)``, held back a further
  ``reorder_hold_s`` with probability ``reorder`` (so later publications overtake it), and sent
  twice with probability ``duplicate``;
- delayed publications wait in one heap ordered by (due, sequence), ``due`` counted from a time
  frozen per loop iteration, so a burst comes out in an order fixed by the draws alone; the
  same sequence of publications and the same seed give the same fault pattern.

`stats` counts per family: ``published`` (asked of us), ``sent`` (handed to the inner
transport, duplicates included), ``dropped``, ``duplicated``, ``delayed``, ``reordered``,
``unsent`` (still waiting when the transport closed), ``failed`` (the inner transport refused).
With a ``stats_path`` they are also written there as JSON (at most once a second while
publishing, and on `close`), so an experiment can read what a process's injector did even if it
was killed; `close` logs them in one line.

Everything else (subscriptions, queries, liveliness, the zid) is delegated untouched; `close`
closes the inner transport.

A chaos spec is one comma-separated string, as passed to ``sweepteam robot --chaos SPEC``::

    drop=0.1,dup=0.05,reorder=0.1,delay=0.005-0.02,hold=0.005,families=pose+reserve,seed=3

`parse_chaos_spec(spec)` gives ``(ChaosConfig, seed)``; `parse_chaos_options` also the
``stats=PATH`` entry; `ChaosTransport.from_spec(inner, spec)` builds the whole thing.
"""

from __future__ import annotations

import asyncio
import contextlib
import heapq
import json
import logging
import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import NoReturn

import numpy as np

from bus.chaos_config import ChaosConfig, chaos_fate
from bus.transport import (
    Closeable,
    LivelinessHandler,
    QueryHandler,
    SampleHandler,
    Transport,
    TransportClosedError,
    TransportError,
)

__all__ = [
    "CHAOS_FAMILIES",
    "ChaosConfigWithStats",
    "ChaosOptions",
    "ChaosTransport",
    "format_chaos_spec",
    "parse_chaos_options",
    "parse_chaos_spec",
]

_log = logging.getLogger("sweepteam.chaos")

# The last chunks of every key `bus.keys.KeySpace` builds: what `families=` may name.
CHAOS_FAMILIES = frozenset(
    {
        "pose",
        "claim",
        "reserve",
        "status",
        "sense",
        "move",
        "tick",
        "info",
        "log",
        "model",
        "result",
    }
)
STATS_EVERY_S = 1.0
_COUNTERS = (
    "published",
    "sent",
    "dropped",
    "duplicated",
    "delayed",
    "reordered",
    "unsent",
    "failed",
)
_SPEC_KEYS = ("drop", "dup", "reorder", "delay", "hold", "families", "seed", "stats")
_ALIASES = {"duplicate": "dup"}


# --- the spec ------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ChaosOptions:
    """A parsed chaos spec: the faults, the seed of their draws, where to write the counters."""

    config: ChaosConfig
    seed: int
    stats_path: Path | None = None


def _probability(key: str, text: str, spec: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"chaos spec {spec!r}: {key}={text!r} is not a number") from None
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"chaos spec {spec!r}: {key}={text} is not a probability in [0, 1]")
    return value


def _seconds(key: str, text: str, spec: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(
            f"chaos spec {spec!r}: {key}={text!r} is not a number of seconds"
        ) from None
    if not value >= 0.0 or value == float("inf"):
        raise ValueError(f"chaos spec {spec!r}: {key}={text} must be a finite number >= 0")
    return value


def parse_chaos_options(spec: str) -> ChaosOptions:
    """Parse ``key=value,...`` (module docstring); ValueError with a one-line message."""
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError("chaos spec is empty (expected e.g. 'drop=0.1,families=pose,seed=3')")
    values: dict[str, str] = {}
    for item in spec.split(","):
        item = item.strip()
        if not item:
            raise ValueError(f"chaos spec {spec!r} has an empty item (two commas in a row?)")
        key, sep, value = item.partition("=")
        key, value = key.strip().lower(), value.strip()
        key = _ALIASES.get(key, key)
        if not sep or not value:
            raise ValueError(f"chaos spec {spec!r}: item {item!r} is not key=value")
        if key not in _SPEC_KEYS:
            raise ValueError(
                f"chaos spec {spec!r}: unknown key {key!r} (expected {', '.join(_SPEC_KEYS)})"
            )
        if key in values:
            raise ValueError(f"chaos spec {spec!r}: {key} is given twice")
        values[key] = value
    drop = _probability("drop", values["drop"], spec) if "drop" in values else 0.0
    dup = _probability("dup", values["dup"], spec) if "dup" in values else 0.0
    reorder = _probability("reorder", values["reorder"], spec) if "reorder" in values else 0.0
    delay = (0.0, 0.0)
    if "delay" in values:
        lo_text, dash, hi_text = values["delay"].partition("-")
        lo = _seconds("delay", lo_text, spec)
        hi = _seconds("delay", hi_text, spec) if dash else lo
        if hi < lo:
            raise ValueError(f"chaos spec {spec!r}: delay={values['delay']} has lo > hi")
        delay = (lo, hi)
    hold = _seconds("hold", values["hold"], spec) if "hold" in values else 0.005
    families: frozenset[str] | None = None
    if "families" in values and values["families"] not in ("all", "*"):
        names = [f.strip() for f in values["families"].split("+")]
        unknown = sorted({f for f in names if f not in CHAOS_FAMILIES})
        if "" in names or unknown:
            raise ValueError(
                f"chaos spec {spec!r}: unknown famil{'ies' if len(unknown) > 1 else 'y'} "
                f"{' '.join(repr(u) for u in unknown) or repr('')} "
                f"(expected names joined by '+' from {', '.join(sorted(CHAOS_FAMILIES))}, or all)"
            )
        families = frozenset(names)
    seed = 0
    if "seed" in values:
        try:
            seed = int(values["seed"])
        except ValueError:
            raise ValueError(
                f"chaos spec {spec!r}: seed={values['seed']!r} is not an integer"
            ) from None
        if seed < 0:
            raise ValueError(f"chaos spec {spec!r}: seed must be >= 0, not {seed}")
    stats = Path(values["stats"]) if "stats" in values else None
    config = ChaosConfig(
        drop=drop,
        duplicate=dup,
        reorder=reorder,
        delay_s=delay,
        families=families,
        reorder_hold_s=hold,
    )
    return ChaosOptions(config=config, seed=seed, stats_path=stats)


@dataclass(frozen=True, slots=True)
class ChaosConfigWithStats(ChaosConfig):
    """A `ChaosConfig` that also says where `ChaosTransport` writes its counters (``stats=``)."""

    stats_path: Path | None = None


def parse_chaos_spec(spec: str) -> tuple[ChaosConfig, int]:
    """``"drop=0.1,families=pose,seed=3"`` -> (ChaosConfig(drop=0.1, families={"pose"}), 3).

    With ``stats=PATH`` the config is a `ChaosConfigWithStats`, so that
    ``ChaosTransport(inner, config, rng)`` writes its counters there without more wiring.
    """
    options = parse_chaos_options(spec)
    if options.stats_path is None:
        return options.config, options.seed
    c = options.config
    config = ChaosConfigWithStats(
        drop=c.drop,
        duplicate=c.duplicate,
        reorder=c.reorder,
        delay_s=c.delay_s,
        families=c.families,
        reorder_hold_s=c.reorder_hold_s,
        stats_path=options.stats_path,
    )
    return config, options.seed


def format_chaos_spec(
    config: ChaosConfig, seed: int, *, stats_path: str | os.PathLike[str] | None = None
) -> str:
    """The spec string `parse_chaos_options` reads back into the same options."""
    items = []
    if config.drop:
        items.append(f"drop={config.drop:g}")
    if config.duplicate:
        items.append(f"dup={config.duplicate:g}")
    if config.reorder:
        items.append(f"reorder={config.reorder:g}")
    lo, hi = config.delay_s
    if hi:
        items.append(f"delay={lo:g}-{hi:g}")
    if config.reorder_hold_s != 0.005:
        items.append(f"hold={config.reorder_hold_s:g}")
    if config.families is not None:
        items.append("families=" + "+".join(sorted(config.families)))
    items.append(f"seed={seed}")
    if stats_path is not None:
        items.append(f"stats={stats_path}")
    return ",".join(items)


# --- the transport -------------------------------------------------------------------------


class ChaosTransport:
    """A `Transport` whose own publications suffer seeded drop/duplicate/reorder/delay."""

    def __init__(
        self,
        inner: Transport,
        config: ChaosConfig,
        rng: np.random.Generator,
        *,
        stats_path: str | os.PathLike[str] | None = None,
        name: str | None = None,
        seed: int | None = None,
    ) -> None:
        """`seed`: the seed `rng` was made from, if known (only recorded in the stats file)."""
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, not {type(rng).__name__}")
        self._inner = inner
        self.config = config
        self._rng = rng
        self.seed = seed
        self.name = name or getattr(inner, "name", "transport")
        self.stats: dict[str, Counter[str]] = {}
        if stats_path is None:
            stats_path = getattr(config, "stats_path", None)
        self._stats_path = Path(stats_path) if stats_path is not None else None
        self._stats_written_at: float | None = None
        self._stats_dirty = False
        self._delayed: list[tuple[float, int, str, bytes]] = []  # a heap
        self._seq = 0
        self._frame: float | None = None
        self._wake: asyncio.Event | None = None
        self._pump: asyncio.Task[None] | None = None
        self._error: BaseException | None = None
        self._error_event: asyncio.Event | None = None
        self._closed = False

    @classmethod
    def from_spec(cls, inner: Transport, spec: str, *, name: str | None = None) -> ChaosTransport:
        """`ChaosTransport` from a spec string (ValueError, one line, on a bad one)."""
        options = parse_chaos_options(spec)
        return cls(
            inner,
            options.config,
            np.random.default_rng(options.seed),
            stats_path=options.stats_path,
            name=name,
            seed=options.seed,
        )

    def __repr__(self) -> str:
        return f"<ChaosTransport {self.name} over {self._inner!r}>"

    @property
    def inner(self) -> Transport:
        return self._inner

    # --- counters ---

    def _count(self, family: str, what: str, n: int = 1) -> None:
        counter = self.stats.get(family)
        if counter is None:
            counter = self.stats[family] = Counter({k: 0 for k in _COUNTERS})
        counter[what] += n
        self._stats_dirty = True

    def totals(self) -> Counter[str]:
        """The counters summed over families."""
        total: Counter[str] = Counter({k: 0 for k in _COUNTERS})
        for counter in self.stats.values():
            total.update(counter)
        return total

    def stats_dict(self) -> dict[str, dict[str, int]]:
        """``{"pose": {"published": 120, "dropped": 11, ...}, ..., "total": {...}}``."""
        doc = {family: dict(counter) for family, counter in sorted(self.stats.items())}
        doc["total"] = dict(self.totals())
        return doc

    def _write_stats(self, *, force: bool = False) -> None:
        """Write the counters to `stats_path` (atomically), at most once a second unless forced."""
        if self._stats_path is None or not (self._stats_dirty or force):
            return
        now = asyncio.get_running_loop().time()
        last = self._stats_written_at
        if not force and last is not None and now - last < STATS_EVERY_S:
            return
        self._stats_written_at = now
        self._stats_dirty = False
        doc: dict[str, object] = {"name": self.name, "pid": os.getpid()}
        if self.seed is not None:
            doc["spec"] = format_chaos_spec(self.config, self.seed)
        doc["stats"] = self.stats_dict()
        try:
            self._stats_path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self._stats_path.with_name(self._stats_path.name + f".{os.getpid()}.tmp")
            tmp.write_text(json.dumps(doc, indent=1) + "\n")
            tmp.replace(self._stats_path)
        except OSError as exc:  # the counters are a report, not a reason to stop a robot
            _log.warning("chaos on %s: cannot write %s: %s", self.name, self._stats_path, exc)
            self._stats_path = None

    # --- the part with chaos ---

    async def publish(self, key: str, payload: bytes) -> None:
        if self._closed:
            raise TransportClosedError(f"transport {self.name} is closed")
        family = key.rsplit("/", 1)[-1]
        self._count(family, "published")
        config = self.config
        if config.is_noop or not config.applies_to(key):
            await self._inner.publish(key, payload)
            self._count(family, "sent")
            return
        fate = chaos_fate(config, self._rng.random(4))  # InProcBus's draws, in its order
        try:
            for what in fate.done:
                self._count(family, what)
            payload = bytes(payload)
            for _ in range(fate.copies):
                if fate.delay_s > 0:
                    self._hold(fate.delay_s, key, payload)
                else:
                    await self._inner.publish(key, payload)
                    self._count(family, "sent")
        finally:
            self._write_stats()

    def _hold(self, delay_s: float, key: str, payload: bytes) -> None:
        loop = asyncio.get_running_loop()
        if self._frame is None:  # one frozen time per loop iteration (see the module docstring)
            self._frame = loop.time()
            loop.call_soon(self._end_frame)
        self._seq += 1
        heapq.heappush(self._delayed, (self._frame + delay_s, self._seq, key, payload))
        if self._wake is None:
            self._wake = asyncio.Event()
        if self._pump is None:
            self._pump = loop.create_task(self._run_pump(), name=f"chaos pump {self.name}")
        self._wake.set()

    def _end_frame(self) -> None:
        self._frame = None

    async def _run_pump(self) -> None:
        """Send held publications when they are due, in (due, seq) order."""
        assert self._wake is not None
        loop = asyncio.get_running_loop()
        try:
            while True:
                if not self._delayed:
                    self._wake.clear()
                    await self._wake.wait()
                    continue
                due = self._delayed[0][0]
                now = loop.time()
                if due > now:
                    self._wake.clear()  # a new, earlier item wakes us up
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(self._wake.wait(), due - now)
                    continue
                _, _, key, payload = heapq.heappop(self._delayed)
                family = key.rsplit("/", 1)[-1]
                try:
                    await self._inner.publish(key, payload)
                except TransportClosedError:
                    self._count(family, "unsent", 1 + len(self._delayed))
                    self._delayed.clear()
                    return
                except TransportError as exc:  # what a direct publish would have raised
                    self._count(family, "failed")
                    _log.warning(
                        "chaos on %s: delayed publish on %s failed: %s", self.name, key, exc
                    )
                else:
                    self._count(family, "sent")
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # our bug: surface it through raise_handler_errors
            _log.error("chaos pump of %s raised", self.name, exc_info=exc)
            self._error = exc
            if self._error_event is None:
                self._error_event = asyncio.Event()
            self._error_event.set()

    # --- delegated ---

    @property
    def zid(self) -> str:
        return self._inner.zid

    @property
    def handler_error(self) -> BaseException | None:
        return self._inner.handler_error or self._error

    async def raise_handler_errors(self) -> NoReturn:
        if self._error_event is None:
            self._error_event = asyncio.Event()
        if self._error is not None:
            raise self._error
        inner = asyncio.ensure_future(self._inner.raise_handler_errors())
        own = asyncio.ensure_future(self._error_event.wait())
        try:
            done, _ = await asyncio.wait({inner, own}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in (inner, own):
                task.cancel()
            await asyncio.gather(inner, own, return_exceptions=True)
        if inner in done:
            inner.result()  # raises the inner transport's handler error
        assert self._error is not None
        raise self._error

    def shed_counts(self) -> dict[str, int]:
        return self._inner.shed_counts()

    def subscribe(
        self,
        keyexpr: str,
        handler: SampleHandler,
        *,
        remote_only: bool = False,
        quiet: bool = False,
    ) -> Closeable:
        return self._inner.subscribe(keyexpr, handler, remote_only=remote_only, quiet=quiet)

    def let_wait(self, allowed: bool) -> None:
        self._inner.let_wait(allowed)

    def take_waiting(self) -> None:
        self._inner.take_waiting()

    async def query(self, key: str, payload: bytes, *, timeout_s: float) -> list[tuple[str, bytes]]:
        return await self._inner.query(key, payload, timeout_s=timeout_s)

    def serve(self, keyexpr: str, handler: QueryHandler) -> Closeable:
        return self._inner.serve(keyexpr, handler)

    def declare_token(self, key: str) -> Closeable:
        return self._inner.declare_token(key)

    def watch_liveliness(self, keyexpr: str, handler: LivelinessHandler) -> Closeable:
        return self._inner.watch_liveliness(keyexpr, handler)

    async def alive_tokens(self, keyexpr: str, *, timeout_s: float) -> list[str]:
        return await self._inner.alive_tokens(keyexpr, timeout_s=timeout_s)

    async def close(self) -> None:
        """Drop what is still held (counted as ``unsent``), write the counters, close inner."""
        if not self._closed:
            self._closed = True
            if self._pump is not None:
                self._pump.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await self._pump
            for _, _, key, _ in self._delayed:
                self._count(key.rsplit("/", 1)[-1], "unsent")
            self._delayed.clear()
            self._write_stats(force=True)
            if self.stats:
                _log.info("chaos on %s: %s", self.name, json.dumps(self.stats_dict()["total"]))
        await self._inner.close()
