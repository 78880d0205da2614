"""A raw attacker on a team's router: a plain Zenoh client that packs msgpack by hand.

Nothing of ours encodes what it sends (no `bus.codec`, no schemas), so it can send what our
encoder never would: an `inc` of 2^62, a tick 10^6 ahead, a robot id nobody enrolled, a trail
of every cell. Without security it is anyone who reaches the router; with `--security mtls` it
holds one of the team's certificates (`tls`: `bus.zenoh_security.client_tls`), an insider. It
counts what it sends and what it is answered, and it watches the team (`Sightings`) to copy
what anyone can read: incarnations, seqs, ticks, cells, the zids on liveliness tokens.

tests/test_trust_over_zenoh.py and the adversary scenarios of `sweepteam faults`
(`deploy.faults.adversaries`) share it. Blocking calls (open, ask, close): run them in a thread
from asyncio code.
"""

from __future__ import annotations

import json
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from typing import Any

import msgpack
import zenoh

__all__ = ["HUGE", "RawAttacker", "Sightings", "message", "raw_session", "wall_ms"]

HUGE = 2**62  # an incarnation, seq or tick no honest process ever reaches
WIRE_VERSION = 1


def wall_ms() -> int:
    """The wall clock in ms: what an honest incarnation is."""
    return time.time_ns() // 1_000_000


def message(tag: str, robot: int, seq: int, inc: int, **fields: Any) -> dict[str, Any]:
    """A wire message as a plain map (docs/wire.md): `t`, `v`, `robot`, `seq`, `inc`, fields."""
    return {"t": tag, "v": WIRE_VERSION, "robot": robot, "seq": seq, "inc": inc, **fields}


def _unpack(payload: bytes) -> dict[str, Any] | None:
    try:
        doc = msgpack.unpackb(payload)
    except Exception:  # noqa: BLE001 - whatever is on the wire: not ours to read
        return None
    return doc if isinstance(doc, dict) else None


def _order(doc: dict[str, Any]) -> tuple[int, int]:
    inc, seq = doc.get("inc", 0), doc.get("seq", 0)
    return (inc if isinstance(inc, int) else 0, seq if isinstance(seq, int) else 0)


def _answer_kind(doc: dict[str, Any]) -> str:
    """A reply, in a word: `error` (a sense refused), `granted` or `refused` (a move), its tag."""
    if doc.get("error"):
        return "error"
    if doc.get("t") == "moved":
        return "granted" if doc.get("granted") else "refused"
    return str(doc.get("t"))


class Sightings:
    """What the attacker has seen of the team (from Zenoh's threads): the last world tick, each
    robot's last message per tag, and the zids on each robot's liveliness tokens."""

    def __init__(
        self, root: str, *, on_tick: Callable[[dict[str, Any]], None] | None = None
    ) -> None:
        self.root = root
        self.on_tick = on_tick  # called on Zenoh's thread with each new world tick
        self._lock = threading.Lock()
        self._tick: dict[str, Any] | None = None
        self._latest: dict[tuple[int, str], dict[str, Any]] = {}
        self._zids: dict[int, set[str]] = {}

    def on_sample(self, sample: zenoh.Sample) -> None:
        doc = _unpack(sample.payload.to_bytes())
        if doc is None or not isinstance(doc.get("robot"), int):
            return
        key = str(sample.key_expr)
        fresh = False
        with self._lock:
            if key == f"{self.root}/world/tick" and doc.get("t") == "tick":
                if self._tick is None or doc.get("tick", -1) > self._tick.get("tick", -1):
                    self._tick, fresh = doc, True
            elif key.startswith(f"{self.root}/robot/") and isinstance(doc.get("t"), str):
                old = self._latest.get((doc["robot"], doc["t"]))
                if old is None or _order(doc) >= _order(old):
                    self._latest[doc["robot"], doc["t"]] = doc
        if fresh and self.on_tick is not None:
            self.on_tick(doc)

    def on_token(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr)[len(self.root) + 1 :].split("/")
        if len(parts) != 3 or parts[0] != "alive" or not parts[1].isdigit():
            return
        robot, zid = int(parts[1]), parts[2]
        with self._lock:
            zids = self._zids.setdefault(robot, set())
            if sample.kind == zenoh.SampleKind.PUT:
                zids.add(zid)
            else:
                zids.discard(zid)

    def tick(self) -> dict[str, Any] | None:
        with self._lock:
            return None if self._tick is None else dict(self._tick)

    def latest(self, robot: int, tag: str) -> dict[str, Any] | None:
        with self._lock:
            doc = self._latest.get((robot, tag))
            return None if doc is None else dict(doc)

    def zid(self, robot: int) -> str | None:
        """A zid on robot `robot`'s liveliness token (robot 0: the monitor)."""
        with self._lock:
            zids = sorted(self._zids.get(robot, ()))
        return zids[0] if zids else None

    def robots(self) -> list[int]:
        with self._lock:
            return sorted({robot for robot, _ in self._latest})


def raw_session(endpoint: str, settings: Mapping[str, Any] | None = None) -> zenoh.Session:
    """A plain Zenoh client of the router at `endpoint`: no scouting, nothing of ours. `settings`:
    extra Zenoh config (key -> value), e.g. a team's TLS settings (an insider)."""
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    for key, value in (settings or {}).items():
        config.insert_json5(key, json.dumps(value))
    return zenoh.open(config)


class RawAttacker:
    """One raw Zenoh client session of the attacker on `endpoint`, for the team under `root`
    (`{ns}/v1`): `put`, `ask`, and what it saw in `seen`. `sent` counts by key (relative to
    the root), `answers` the replies by kind (`_answer_kind`; `none`: a query nobody answered)."""

    def __init__(
        self,
        endpoint: str,
        root: str,
        *,
        tls: Mapping[str, Any] | None = None,
        watch: bool = True,
        on_tick: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        self.root = root
        self.sent: Counter[str] = Counter()
        self.answers: Counter[str] = Counter()
        self.seen = Sightings(root, on_tick=on_tick)
        self._sent_lock = threading.Lock()  # `put` may be called from a Zenoh thread (on_tick)
        self.session = raw_session(endpoint, tls)
        self.zid = str(self.session.zid())
        self._decls: list[Any] = []
        if watch:
            self._decls = [
                *(  # what the team says, not what we forge
                    self.session.declare_subscriber(
                        f"{root}/{what}", self.seen.on_sample, allowed_origin=zenoh.Locality.REMOTE
                    )
                    for what in ("world/tick", "robot/*/*")
                ),
                self.session.liveliness().declare_subscriber(
                    f"{root}/alive/**", self.seen.on_token, history=True
                ),
            ]

    def key(self, relative: str) -> str:
        return f"{self.root}/{relative}"

    def put(self, relative: str, body: Mapping[str, Any] | bytes) -> None:
        """Publish `body` (a map, packed here, or raw bytes) on `{root}/{relative}`."""
        payload = body if isinstance(body, bytes) else msgpack.packb(dict(body))
        self.session.put(self.key(relative), payload)
        with self._sent_lock:
            self.sent[relative] += 1

    def ask(
        self,
        relative: str,
        body: Mapping[str, Any],
        *,
        attachment: str | None = None,
        timeout_s: float = 1.0,
    ) -> list[dict[str, Any]]:
        """Query `{root}/{relative}` with `body` (and a zid as the attachment, as our sessions
        attach theirs); the replies that unpack. Blocks up to `timeout_s`."""
        with self._sent_lock:
            self.sent[relative] += 1
        replies = self.session.get(
            self.key(relative),
            payload=msgpack.packb(dict(body)),
            attachment=attachment.encode() if attachment is not None else None,
            timeout=timeout_s,
        )
        out = []
        for reply in replies:
            doc = _unpack(reply.ok.payload.to_bytes()) if reply.ok is not None else None
            if doc is not None:
                out.append(doc)
                self.answers[_answer_kind(doc)] += 1
        if not out:
            self.answers["none"] += 1
        return out

    def wait_for_team(self, robots: int, timeout_s: float = 60.0) -> bool:
        """Until a world tick or `robots` robots' messages have been seen (the team runs)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.seen.tick() is not None or len(self.seen.robots()) >= robots:
                return True
            time.sleep(0.02)
        return False

    def close(self) -> None:
        for decl in self._decls:
            decl.undeclare()
        self._decls = []
        self.session.close()
