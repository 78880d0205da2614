"""Load shedding on a real Zenoh session (docs/security.md): a raw client (zenoh + bytes, nothing
of ours) sends to one of our transports through the test session's router; what is too big,
superseded or beyond its sender's queue never reaches a handler, and is counted."""

from __future__ import annotations

import asyncio
import time

import pytest
import zenoh

from bus.keys import KeySpace
from bus.shedding import DEFAULT_LIMITS, OVERSIZE, QUEUE_FULL, SUPERSEDED
from bus.zenoh_transport import ZenohTransport, open_zenoh
from deploy.attacks import raw_session

pytestmark = pytest.mark.timeout(30)


async def until(condition, what: str, poke=None, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        if poke is not None:
            poke()
        await asyncio.sleep(0.02)


@pytest.fixture
async def receiver(zenoh_router: str):
    transport = await open_zenoh(mode="client", connect=[zenoh_router], name="receiver")
    try:
        yield transport
    finally:
        await transport.close()


@pytest.fixture
def sender(zenoh_router: str):
    session = raw_session(zenoh_router)
    try:
        yield session
    finally:
        session.close()


async def test_an_oversize_payload_is_shed_before_it_is_delivered(
    receiver: ZenohTransport, sender: zenoh.Session, keys: KeySpace
) -> None:
    got: list[bytes] = []
    receiver.subscribe(keys.pose(1), lambda _k, payload: got.append(payload))
    small, big = b"p" * 100, b"x" * (DEFAULT_LIMITS.max_bytes["pose"] + 1)
    await until(lambda: got, "a small pose", poke=lambda: sender.put(keys.pose(1), small))
    sender.put(keys.pose(1), big)
    await until(lambda: receiver.shed_counts()[OVERSIZE] >= 1, "the big one counted")
    sender.put(keys.pose(1), b"after")
    await until(lambda: b"after" in got, "the next pose")
    assert big not in got


async def test_a_busy_loop_gets_the_latest_pose_and_every_reservation_in_order(
    receiver: ZenohTransport, sender: zenoh.Session, keys: KeySpace
) -> None:
    poses: list[bytes] = []
    reserves: list[bytes] = []
    receiver.subscribe(keys.pose(2), lambda _k, payload: poses.append(payload))
    receiver.subscribe(keys.reserve(2), lambda _k, payload: reserves.append(payload))

    def warm_up() -> None:
        sender.put(keys.pose(2), b"warm")
        sender.put(keys.reserve(2), b"warm")

    await until(lambda: poses and reserves, "both subscriptions", poke=warm_up)
    await asyncio.sleep(0.2)
    poses.clear()
    reserves.clear()
    n = 50
    sent = put_all(sender, [(keys.pose(2), b"pose %d" % i) for i in range(n)])
    sent += put_all(sender, [(keys.reserve(2), b"res %d" % i) for i in range(n)])
    busy(0.5)  # everything arrives while the loop does nothing else
    await until(lambda: len(reserves) == n and poses, "the deliveries")
    await asyncio.sleep(0.1)
    assert sent == 2 * n
    assert reserves == [b"res %d" % i for i in range(n)]  # FIFO: all of them, in order
    assert poses == [b"pose %d" % (n - 1)]  # a state message: the latest only
    assert receiver.shed_counts()[SUPERSEDED] == n - 1


async def test_one_sender_may_not_fill_the_queue(
    receiver: ZenohTransport, sender: zenoh.Session, keys: KeySpace
) -> None:
    got: list[bytes] = []
    receiver.subscribe(keys.claim(3), lambda _k, payload: got.append(payload))
    await until(lambda: got, "a claim", poke=lambda: sender.put(keys.claim(3), b"warm"))
    await asyncio.sleep(0.2)
    got.clear()
    n = DEFAULT_LIMITS.flow_items + 100
    put_all(sender, [(keys.claim(3), b"c %d" % i) for i in range(n)])
    busy(0.5)  # all of them arrive while none is taken
    await until(lambda: len(got) >= DEFAULT_LIMITS.flow_items, "the claims")
    await asyncio.sleep(0.2)
    assert got == [b"c %d" % i for i in range(DEFAULT_LIMITS.flow_items)]
    assert receiver.shed_counts()[QUEUE_FULL] == 100


async def test_our_publications_carry_our_session_id(
    receiver: ZenohTransport, sender: zenoh.Session, keys: KeySpace
) -> None:
    seen: list[bytes] = []
    sub = sender.declare_subscriber(
        keys.status(4), lambda s: seen.append(s.attachment.to_bytes() if s.attachment else b"")
    )
    try:
        deadline = time.monotonic() + 5
        while not seen and time.monotonic() < deadline:
            await receiver.publish(keys.status(4), b"s")
            await asyncio.sleep(0.05)
    finally:
        sub.undeclare()
    assert seen and seen[0] == receiver.zid.encode()


async def test_an_oversize_query_is_refused_at_once(
    receiver: ZenohTransport, sender: zenoh.Session, keys: KeySpace
) -> None:
    asked: list[bytes] = []
    receiver.serve(keys.world_info(), lambda _k, payload: asked.append(payload) or b"ok")

    def ask(payload: bytes) -> list[bytes]:
        replies = sender.get(keys.world_info(), payload=payload, timeout=2.0)
        return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]

    deadline = time.monotonic() + 5
    while not await asyncio.to_thread(ask, b"q"):
        assert time.monotonic() < deadline, "the queryable never answered"
    started = time.monotonic()
    big = await asyncio.to_thread(ask, b"q" * (DEFAULT_LIMITS.query_max_bytes + 1))
    assert big == [] and time.monotonic() - started < 1.5  # dropped, not left to time out
    assert receiver.shed_counts()[OVERSIZE] == 1
    assert asked and all(len(a) <= DEFAULT_LIMITS.query_max_bytes for a in asked)


def busy(seconds: float) -> None:
    """Keep the event loop's thread busy, as a long handler would."""
    time.sleep(seconds)


def put_all(session: zenoh.Session, items: list[tuple[str, bytes]]) -> int:
    """Put every item from the loop's thread (which handles nothing meanwhile)."""
    for key, payload in items:
        session.put(key, payload)
    return len(items)
