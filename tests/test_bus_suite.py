"""One behaviour suite for both transports: the in-process bus and real Zenoh over a local
router (participants as clients and as peers). Then the in-process bus's own features: key
expression matching (checked against Zenoh's) and seeded chaos.

Zenoh declarations propagate asynchronously, so a test publishes (or queries) again until the
expected delivery shows up, within a deadline; what must *not* arrive is checked after what
must arrive did.
"""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Awaitable, Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh

from bus.codec import DropCounter, encode
from bus.inproc import ChaosConfig, InProcBus, intersects, validate_keyexpr
from bus.keys import KeySpace
from bus.router import free_tcp_port, open_router
from bus.schemas import Pose, SenseReply, SenseRequest
from bus.transport import (
    Transport,
    TransportClosedError,
    TransportError,
    publish_message,
    query_messages,
    serve_messages,
    subscribe_messages,
)
from bus.zenoh_transport import build_config, open_zenoh
from tests.conftest import TransportFactory

pytestmark = pytest.mark.timeout(30)

DEADLINE_S = 5.0


async def eventually(
    condition: Callable[[], bool],
    *,
    poke: Callable[[], Awaitable[object]] | None = None,
    timeout_s: float = DEADLINE_S,
    what: str = "condition",
) -> None:
    """Wait until `condition()`, calling `poke()` (e.g. publish again) between checks."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        if poke is not None:
            await poke()
        await asyncio.sleep(0.01)


async def eventually_tokens(transport: Transport, keyexpr: str, expected: list[str]) -> None:
    """alive_tokens is a snapshot: right after connecting, Zenoh may not route it yet."""
    tokens: list[str] = []

    async def ask() -> None:
        tokens[:] = await transport.alive_tokens(keyexpr, timeout_s=1.0)

    await ask()
    await eventually(lambda: tokens == expected, poke=ask, what=f"tokens {expected}")


def pose(robot: int, seq: int = 1, cell: tuple[int, int] = (0, 0)) -> Pose:
    return Pose(robot=robot, seq=seq, tick=seq, cell=cell)


async def test_implements_the_transport_protocol(transports: TransportFactory) -> None:
    transport = await transports.make()
    assert isinstance(transport, Transport)
    assert transport.zid.isalnum() and transport.zid.isascii()


# --- pub/sub ---------------------------------------------------------------------------------


async def test_pubsub_delivers_by_wildcard(transports: TransportFactory, keys: KeySpace) -> None:
    pub = await transports.make("pub")
    sub = await transports.make("sub")
    got: dict[str, set[str]] = {"poses": set(), "robots": set(), "all": set(), "own": set()}

    def into(name: str) -> Callable[[str, bytes], None]:
        return lambda key, payload: got[name].add(key)

    sub.subscribe(keys.all_poses(), into("poses"))
    sub.subscribe(keys.all_robot_messages(), into("robots"))
    sub.subscribe(f"{keys.root}/**", into("all"))
    pub.subscribe(keys.world_tick(), into("own"))  # a session hears its own publications

    sent = [keys.pose(1), keys.claim(2), keys.world_tick()]

    async def publish_all() -> None:
        for key in sent:
            await pub.publish(key, b"x")

    await eventually(
        lambda: got["all"] == set(sent) and got["own"] == {keys.world_tick()},
        poke=publish_all,
        what="every subscription",
    )
    await eventually(lambda: len(got["robots"]) == 2, poke=publish_all, what="robot messages")
    assert got["poses"] == {keys.pose(1)}
    assert got["robots"] == {keys.pose(1), keys.claim(2)}


async def test_quiet_samples_wait_for_the_next_wake_in_order(
    transports: TransportFactory, keys: KeySpace
) -> None:
    """While `let_wait(True)`, a quiet subscription's samples wake no one (Zenoh; the in-process
    bus hands every sample over at once, which the contract allows): they run, in their order,
    when a loud sample wakes the loop, at `take_waiting()`, or once waiting is not allowed."""
    pub = await transports.make("pub")
    sub = await transports.make("sub")
    got: list[bytes] = []
    sub.subscribe(keys.reserve(1), lambda _k, p: got.append(p), quiet=True)
    sub.subscribe(keys.world_tick(), lambda _k, p: got.append(p))
    await eventually(lambda: b"r0" in got, poke=lambda: pub.publish(keys.reserve(1), b"r0"))
    await eventually(lambda: b"t0" in got, poke=lambda: pub.publish(keys.world_tick(), b"t0"))
    got.clear()

    async def quiet_ones(*names: bytes) -> None:
        for name in names:
            await pub.publish(keys.reserve(1), name)
        await asyncio.sleep(0.3)  # they are here by now, waiting (Zenoh) or handled

    sub.let_wait(True)
    await quiet_ones(b"r1", b"r2")
    assert got == ([b"r1", b"r2"] if not transports.is_zenoh else [])
    await pub.publish(keys.world_tick(), b"t1")  # a loud one wakes the loop for all three
    await eventually(lambda: len(got) == 3, what="the loud sample")
    assert got == [b"r1", b"r2", b"t1"]
    await quiet_ones(b"r3")
    assert got[3:] == ([b"r3"] if not transports.is_zenoh else [])
    sub.take_waiting()
    assert got[3:] == [b"r3"]
    await quiet_ones(b"r4")
    sub.let_wait(False)  # what waits is woken for
    await eventually(lambda: got[4:] == [b"r4"], what="the waiting sample")
    await pub.publish(keys.reserve(1), b"r5")  # and quiet ones wake the loop again
    await eventually(lambda: got[5:] == [b"r5"], what="a quiet sample, not waiting")


async def test_remote_only_skips_own_publications(
    transports: TransportFactory, keys: KeySpace
) -> None:
    me = await transports.make("me")
    other = await transports.make("other")
    heard: list[tuple[str, bytes]] = []
    me.subscribe(
        keys.all_poses(), lambda key, payload: heard.append((key, payload)), remote_only=True
    )

    async def publish_both() -> None:
        await me.publish(keys.pose(1), b"mine")
        await other.publish(keys.pose(2), b"theirs")

    await eventually(lambda: (keys.pose(2), b"theirs") in heard, poke=publish_both, what="peer")
    assert all(payload == b"theirs" for _, payload in heard)


async def test_payload_bytes_arrive_intact(transports: TransportFactory, keys: KeySpace) -> None:
    a = await transports.make()
    b = await transports.make()
    payloads = [b"", bytes(range(256)), b"\x00" * 10_000]
    got: list[bytes] = []
    # a key of no tag we know: no state to keep the latest of, the codec's size cap
    key = f"{keys.root}/test/bytes"
    b.subscribe(key, lambda key, payload: got.append(payload))

    async def publish_all() -> None:
        for p in payloads:
            await a.publish(key, p)

    await eventually(lambda: set(payloads) <= set(got), poke=publish_all, what="payloads")
    assert all(type(p) is bytes for p in got)


async def test_handlers_run_on_the_loop_thread(
    transports: TransportFactory, keys: KeySpace
) -> None:
    a = await transports.make()
    b = await transports.make()
    loop_thread = threading.get_ident()
    threads: dict[str, int] = {}

    def on_sample(key: str, payload: bytes) -> None:
        threads["subscribe"] = threading.get_ident()

    async def on_query(key: str, payload: bytes) -> bytes:
        threads["serve"] = threading.get_ident()
        return b"ok"

    def on_alive(key: str, alive: bool) -> None:
        threads["liveliness"] = threading.get_ident()

    b.subscribe(keys.pose(1), on_sample)
    b.serve(keys.world_sense(1), on_query)
    b.watch_liveliness(keys.all_alive(), on_alive)
    a.declare_token(keys.alive(1, a.zid))

    async def poke() -> None:
        await a.publish(keys.pose(1), b"x")
        await a.query(keys.world_sense(1), b"q", timeout_s=0.5)

    await eventually(lambda: len(threads) == 3, poke=poke, what="all three handlers")
    assert threads == dict.fromkeys(("subscribe", "serve", "liveliness"), loop_thread)


async def test_closed_subscription_gets_nothing(
    transports: TransportFactory, keys: KeySpace
) -> None:
    a = await transports.make()
    b = await transports.make()
    before: list[bytes] = []
    after: list[bytes] = []
    sub = b.subscribe(keys.pose(1), lambda key, payload: before.append(payload))
    b.subscribe(keys.pose(1), lambda key, payload: after.append(payload))
    await eventually(lambda: bool(before), poke=lambda: a.publish(keys.pose(1), b"1"))
    sub.close()
    sub.close()  # idempotent
    n_before = len(before)
    after.clear()
    await eventually(
        lambda: b"2" in after, poke=lambda: a.publish(keys.pose(1), b"2"), what="second sub"
    )
    await asyncio.sleep(0.05)
    assert len(before) == n_before


# --- query/reply -----------------------------------------------------------------------------


async def test_query_gets_the_reply(transports: TransportFactory, keys: KeySpace) -> None:
    server = await transports.make("server")
    client = await transports.make("client")
    seen: list[tuple[str, bytes]] = []

    async def echo(key: str, payload: bytes) -> bytes:
        seen.append((key, payload))
        await asyncio.sleep(0)  # an async handler may await
        return b"re:" + payload

    server.serve(keys.world_sense(1), echo)
    replies: list[tuple[str, bytes]] = []

    async def ask() -> None:
        replies[:] = await client.query(keys.world_sense(1), b"where", timeout_s=1.0)

    await eventually(lambda: bool(replies), poke=ask, what="a reply")
    assert replies == [(keys.world_sense(1), b"re:where")]
    assert seen[-1] == (keys.world_sense(1), b"where")


async def test_a_handler_may_answer_at_once(transports: TransportFactory, keys: KeySpace) -> None:
    server = await transports.make("server")
    client = await transports.make("client")
    server.serve(keys.world_move(1), lambda key, payload: b"now:" + payload)
    server.serve(keys.world_sense(1), lambda key, payload: None)  # no reply
    replies: list[tuple[str, bytes]] = []

    async def ask() -> None:
        replies[:] = await client.query(keys.world_move(1), b"go", timeout_s=1.0)

    await eventually(lambda: bool(replies), poke=ask, what="a reply")
    assert replies == [(keys.world_move(1), b"now:go")]
    assert await client.query(keys.world_sense(1), b"?", timeout_s=0.3) == []


async def test_query_asks_every_server(transports: TransportFactory, keys: KeySpace) -> None:
    """Two servers, same key: both replies come back (Zenoh's default would merge them)."""
    client = await transports.make()
    for name in (b"a", b"b"):
        server = await transports.make()

        async def answer(key: str, payload: bytes, name: bytes = name) -> bytes:
            return name

        server.serve(keys.all_world_move(), answer)  # a wildcard server replies on the query key
    replies: list[tuple[str, bytes]] = []

    async def ask() -> None:
        replies[:] = await client.query(keys.world_move(1), b"", timeout_s=1.0)

    await eventually(lambda: len(replies) == 2, poke=ask, what="two replies")
    assert sorted(replies) == [(keys.world_move(1), b"a"), (keys.world_move(1), b"b")]


async def test_query_without_server_is_empty_within_timeout(
    transports: TransportFactory, keys: KeySpace
) -> None:
    client = await transports.make()
    start = time.monotonic()
    assert await client.query(keys.world_sense(1), b"anyone?", timeout_s=0.5) == []
    assert time.monotonic() - start < 0.5 + 0.3


async def test_query_to_silent_server_times_out(
    transports: TransportFactory, keys: KeySpace
) -> None:
    server = await transports.make()
    client = await transports.make()
    silent = False

    async def maybe_answer(key: str, payload: bytes) -> bytes | None:
        if silent:
            await asyncio.sleep(30)  # cancelled when the server closes
        return b"here"

    server.serve(keys.world_move(1), maybe_answer)
    server.serve(keys.world_sense(1), lambda key, payload: asyncio.sleep(0))  # replies None
    replies: list[tuple[str, bytes]] = []

    async def ask() -> None:
        replies[:] = await client.query(keys.world_move(1), b"", timeout_s=1.0)

    await eventually(lambda: bool(replies), poke=ask, what="the server to be reachable")
    silent = True
    start = time.monotonic()
    assert await client.query(keys.world_move(1), b"", timeout_s=0.3) == []
    elapsed = time.monotonic() - start
    assert 0.25 < elapsed < 0.3 + 0.3
    assert await client.query(keys.world_sense(1), b"", timeout_s=0.3) == []  # a None reply


async def test_typed_helpers_round_trip(transports: TransportFactory, keys: KeySpace) -> None:
    world = await transports.make("world")
    robot = await transports.make("robot")
    drops = DropCounter("world")

    async def sense(key: str, msg: object) -> SenseReply | None:
        assert isinstance(msg, SenseRequest)
        return SenseReply(
            robot=msg.robot, seq=msg.seq, cell=(2, 3), obstacles=((1, 3),), shape=(30, 30)
        )

    serve_messages(world, keys.world_sense(1), sense, drops=drops)
    replies: list[object] = []

    async def ask() -> None:
        replies[:] = await query_messages(
            robot,
            keys.world_sense(1),
            SenseRequest(robot=4, seq=9),
            timeout_s=1.0,
            drops=DropCounter("robot"),
        )

    await eventually(lambda: bool(replies), poke=ask, what="a sense reply")
    assert replies == [SenseReply(robot=4, seq=9, cell=(2, 3), obstacles=((1, 3),), shape=(30, 30))]
    # A request that does not decode is counted and not answered.
    assert await robot.query(keys.world_sense(1), b"\xc1junk", timeout_s=0.3) == []
    assert drops["malformed"] == 1


async def test_a_request_for_another_robot_than_its_key_names_is_not_answered(
    transports: TransportFactory, keys: KeySpace
) -> None:
    world = await transports.make("world")
    robot = await transports.make("robot")
    drops = DropCounter("world")

    def sense(key: str, msg: object) -> SenseReply:
        assert isinstance(msg, SenseRequest)
        return SenseReply(robot=msg.robot, seq=msg.seq, cell=(2, 3), obstacles=(), shape=(9, 9))

    serve_messages(
        world, keys.all_world_sense(), sense, drops=drops, robot_of=keys.parse_world_query_key
    )
    replies: list[object] = []

    async def ask() -> None:
        replies[:] = await query_messages(
            robot,
            keys.world_sense(2),
            SenseRequest(robot=2, seq=1),
            timeout_s=1.0,
            drops=DropCounter("robot"),
        )

    await eventually(lambda: bool(replies), poke=ask, what="robot 2's own sense answered")
    # robot 1's request on robot 2's key: counted, not answered
    own = SenseRequest(robot=1, seq=2)
    assert (
        await query_messages(
            robot, keys.world_sense(2), own, timeout_s=0.3, drops=DropCounter("robot")
        )
        == []
    )
    assert drops.as_dict() == {"sender_mismatch": 1}


# --- liveliness ------------------------------------------------------------------------------


async def test_liveliness_appear_disappear_and_history(
    transports: TransportFactory, keys: KeySpace
) -> None:
    robot = await transports.make("robot")
    early = await transports.make("early")
    late = await transports.make("late")
    events_early: list[tuple[str, bool]] = []
    events_late: list[tuple[str, bool]] = []
    early.watch_liveliness(keys.all_alive(), lambda k, alive: events_early.append((k, alive)))
    await asyncio.sleep(0.05 if transports.is_zenoh else 0)  # the watcher's declaration travels
    key = keys.alive(1, robot.zid)
    token = robot.declare_token(key)
    await eventually(lambda: (key, True) in events_early, what="the early watcher")

    # A watcher declared after the token sees it through history.
    late.watch_liveliness(keys.all_alive(), lambda k, alive: events_late.append((k, alive)))
    await eventually(lambda: (key, True) in events_late, what="history for the late watcher")
    await eventually_tokens(late, keys.all_alive(), [key])

    token.close()
    await eventually(
        lambda: (key, False) in events_early and (key, False) in events_late, what="disappearance"
    )
    await eventually_tokens(late, keys.all_alive(), [])
    assert events_early == [(key, True), (key, False)]


async def test_token_dies_with_its_transport(transports: TransportFactory, keys: KeySpace) -> None:
    watcher = await transports.make()
    robot = await transports.make()
    events: list[tuple[str, bool]] = []
    watcher.watch_liveliness(keys.all_alive(), lambda k, alive: events.append((k, alive)))
    key = keys.alive(7, robot.zid)
    robot.declare_token(key)
    await eventually(lambda: (key, True) in events, what="the token")
    await robot.close()
    await eventually(lambda: (key, False) in events, what="the token to vanish with its session")


# --- isolation, garbage, errors, close -------------------------------------------------------


async def test_namespaces_do_not_see_each_other(transports: TransportFactory) -> None:
    team_a, team_b = (
        KeySpace("test_iso_a_" + str(id(transports))),
        KeySpace("test_iso_b_" + str(id(transports))),
    )
    pub = await transports.make()
    sub = await transports.make()
    got_a: list[str] = []
    got_b: list[str] = []
    sub.subscribe(team_a.all_robot_messages(), lambda key, payload: got_a.append(key))
    sub.subscribe(team_b.all_robot_messages(), lambda key, payload: got_b.append(key))
    sub.watch_liveliness(team_b.all_alive(), lambda key, alive: got_b.append(key))
    pub.declare_token(team_a.alive(1, pub.zid))
    await eventually(
        lambda: bool(got_a), poke=lambda: pub.publish(team_a.pose(1), b"x"), what="team a"
    )
    await eventually_tokens(sub, team_a.all_alive(), [team_a.alive(1, pub.zid)])
    assert await sub.alive_tokens(team_b.all_alive(), timeout_s=0.3) == []
    await asyncio.sleep(0.05)
    assert got_b == []
    assert set(got_a) == {team_a.pose(1)}


async def test_garbage_is_dropped_and_counted(transports: TransportFactory, keys: KeySpace) -> None:
    pub = await transports.make()
    sub = await transports.make()
    drops = DropCounter("sub")
    got: list[object] = []
    subscribe_messages(
        sub, keys.all_poses(), lambda key, msg: got.append(msg), drops=drops, keys=keys
    )
    good = pose(1)

    async def publish_mix() -> None:
        await pub.publish(keys.pose(1), b"\xc1 not msgpack")  # raw garbage
        await pub.publish(keys.pose(1), encode(pose(2)))  # robot 2 on robot 1's key
        await publish_message(pub, keys.pose(1), good)

    await eventually(
        lambda: bool(got) and drops["malformed"] >= 1 and drops["sender_mismatch"] >= 1,
        poke=publish_mix,
        what="the good pose and both kinds of garbage",
    )
    assert all(msg == good for msg in got)
    assert set(drops.as_dict()) == {"malformed", "sender_mismatch"}
    assert sub.handler_error is None


async def test_handler_error_is_kept_and_reraised(
    transports: TransportFactory, keys: KeySpace
) -> None:
    transports.expect_handler_errors = True
    pub = await transports.make()
    sub = await transports.make()
    other: list[bytes] = []

    def broken(key: str, payload: bytes) -> None:
        raise RuntimeError("bug in a handler")

    sub.subscribe(keys.pose(1), broken)
    sub.subscribe(keys.pose(1), lambda key, payload: other.append(payload))
    await eventually(
        lambda: sub.handler_error is not None and bool(other),
        poke=lambda: pub.publish(keys.pose(1), b"x"),
        what="the handler error",
    )
    with pytest.raises(RuntimeError, match="bug in a handler"):
        await asyncio.wait_for(sub.raise_handler_errors(), 1.0)


async def test_close_is_clean(transports: TransportFactory, keys: KeySpace) -> None:
    a = await transports.make()
    b = await transports.make()
    got: list[bytes] = []
    sub = b.subscribe(keys.pose(1), lambda key, payload: got.append(payload))
    b.serve(keys.world_sense(1), lambda key, payload: asyncio.sleep(10))  # in flight at close
    token = b.declare_token(keys.alive(1, b.zid))
    await eventually(lambda: bool(got), poke=lambda: a.publish(keys.pose(1), b"x"))
    pending = asyncio.ensure_future(a.query(keys.world_sense(1), b"", timeout_s=0.5))
    await asyncio.sleep(0.05)

    start = time.monotonic()
    await b.close()
    await b.close()  # idempotent
    assert time.monotonic() - start < 1.0
    sub.close()  # closing a registration after its transport is fine
    token.close()
    n = len(got)
    await a.publish(keys.pose(1), b"after")
    await asyncio.sleep(0.1)
    assert len(got) == n
    assert await pending == []
    with pytest.raises(TransportClosedError):
        await b.publish(keys.pose(1), b"x")
    with pytest.raises(TransportClosedError):
        b.subscribe(keys.pose(1), lambda key, payload: None)
    with pytest.raises(TransportClosedError):
        await b.query(keys.world_sense(1), b"", timeout_s=0.1)


async def test_bad_arguments_are_loud(transports: TransportFactory, keys: KeySpace) -> None:
    a = await transports.make()
    with pytest.raises(ValueError, match="timeout_s"):
        await a.query(keys.world_sense(1), b"", timeout_s=0)
    with pytest.raises(ValueError, match="timeout_s"):
        await a.alive_tokens(keys.all_alive(), timeout_s=-1)


async def test_zenoh_threads_keep_one_thread_state(zenoh_router: str, keys: KeySpace) -> None:
    """The Zenoh threads that run our callbacks each hold a Python thread state from their
    first callback on (not one made and freed per sample), and no more threads than that."""
    from bus import zenoh_transport

    a = await open_zenoh(mode="client", connect=[zenoh_router])
    b = await open_zenoh(mode="client", connect=[zenoh_router])
    try:
        got: list[bytes] = []
        b.subscribe(keys.pose(1), lambda key, payload: got.append(payload))
        # a session delivering to itself may run the callback on a thread of ours
        mine: list[bytes] = []
        a.subscribe(keys.pose(2), lambda key, payload: mine.append(payload))
        await eventually(
            lambda: bool(mine), poke=lambda: a.publish(keys.pose(2), b"me"), what="to itself"
        )

        async def burst() -> None:
            for i in range(50):
                await a.publish(keys.pose(1), str(i).encode())

        await eventually(lambda: len(got) >= 50, poke=burst, what="a burst")
        kept = set(zenoh_transport._kept_threads)
        assert kept and not kept & {t.ident for t in threading.enumerate()}
        await burst()
        await eventually(lambda: len(got) >= 100, poke=burst, what="another burst")
        assert len(zenoh_transport._kept_threads) <= zenoh_transport._MAX_KEPT_THREADS
    finally:
        await a.close()
        await b.close()


# --- the router ------------------------------------------------------------------------------


async def test_client_and_peer_meet_through_the_router(zenoh_router: str, keys: KeySpace) -> None:
    client = await open_zenoh(mode="client", connect=[zenoh_router])
    peer = await open_zenoh(mode="peer", connect=[zenoh_router], listen=["tcp/127.0.0.1:0"])
    try:
        at_client: list[bytes] = []
        at_peer: list[bytes] = []
        client.subscribe(keys.pose(2), lambda key, payload: at_client.append(payload))
        peer.subscribe(keys.pose(1), lambda key, payload: at_peer.append(payload))

        async def both_ways() -> None:
            await client.publish(keys.pose(1), b"from client")
            await peer.publish(keys.pose(2), b"from peer")

        await eventually(lambda: bool(at_client and at_peer), poke=both_ways, what="both ways")
        assert at_client[0] == b"from peer" and at_peer[0] == b"from client"
    finally:
        await client.close()
        await peer.close()


def test_router_command_runs_and_stops_on_sigterm(keys: KeySpace) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "bus.router", "--listen", endpoint],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == f"router listening on {endpoint}"

        async def talk_through_it() -> list[bytes]:
            a = await open_zenoh(mode="client", connect=[endpoint])
            b = await open_zenoh(mode="client", connect=[endpoint])
            got: list[bytes] = []
            try:
                b.subscribe(keys.world_tick(), lambda key, payload: got.append(payload))
                await eventually(lambda: bool(got), poke=lambda: a.publish(keys.world_tick(), b"t"))
            finally:
                await a.close()
                await b.close()
            return got

        assert asyncio.run(talk_through_it())[0] == b"t"
        start = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0
        assert time.monotonic() - start < 1.0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


def test_router_refuses_a_taken_port(zenoh_router: str) -> None:
    with pytest.raises(TransportError, match="Address already in use"):
        open_router([zenoh_router])


async def test_client_without_router_fails_fast() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with pytest.raises(TransportError, match="cannot open zenoh session"):
        await asyncio.wait_for(open_zenoh(mode="client", connect=[endpoint]), 10)


# --- the in-process bus's own features -------------------------------------------------------

KEYEXPR_PAIRS = [
    ("a/b/c", "a/b/c"),
    ("a/b/c", "a/b/d"),
    ("a/*/c", "a/b/c"),
    ("a/*/c", "a/b/x/c"),
    ("a/**", "a"),
    ("a/**", "a/b/c"),
    ("a/**/c", "a/c"),
    ("a/**/c", "a/b/b/c"),
    ("a/**/c", "a/b/b/d"),
    ("**", "x/y"),
    ("a/*", "a"),
    ("*/b", "a/*"),
    ("a/**/b/*", "a/x/b"),
    ("a/**/b/*", "a/b/y"),
    ("**/z", "a/*/z"),
    ("a/*/*", "a/**"),
]


@pytest.mark.parametrize(("a", "b"), KEYEXPR_PAIRS)
def test_intersects_agrees_with_zenoh(a: str, b: str) -> None:
    expected = zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))
    assert intersects(a, b) is expected
    assert intersects(b, a) is expected


@pytest.mark.parametrize("bad", ["", "/a", "a/", "a//b", "a/b*", "a/#", "a/?x", "a/$*"])
def test_invalid_keyexprs_are_refused(bad: str) -> None:
    with pytest.raises(ValueError):
        validate_keyexpr(bad)


async def _run_chaos(chaos: ChaosConfig, seed: int, n: int = 200) -> tuple[list[int], InProcBus]:
    bus = InProcBus(chaos=chaos, rng=np.random.default_rng(seed))
    pub, sub = bus.join(), bus.join()
    got: list[int] = []
    sub.subscribe("ns/v1/robot/*/*", lambda key, payload: got.append(int(payload)))
    for i in range(n):
        await pub.publish("ns/v1/robot/1/pose", b"%d" % i)
    await asyncio.sleep(max(chaos.delay_s[1], 0) + chaos.reorder_hold_s + 0.05)
    await pub.close()
    await sub.close()
    return got, bus


async def test_chaos_is_seeded() -> None:
    chaos = ChaosConfig(drop=0.2, duplicate=0.1, reorder=0.1, delay_s=(0.0, 0.01))
    first, bus = await _run_chaos(chaos, seed=7)
    again, _ = await _run_chaos(chaos, seed=7)
    other, _ = await _run_chaos(chaos, seed=8)
    assert first == again
    assert first != other
    assert 0 < bus.stats["dropped"] < 200 and bus.stats["duplicated"] > 0
    assert first != sorted(first)  # delays and hold-backs reordered some


async def test_chaos_extremes_and_families() -> None:
    dropped, _ = await _run_chaos(ChaosConfig(drop=1.0), seed=1, n=20)
    assert dropped == []
    doubled, _ = await _run_chaos(ChaosConfig(duplicate=1.0), seed=1, n=20)
    assert doubled == [i for i in range(20) for _ in range(2)]
    spared, _ = await _run_chaos(ChaosConfig(drop=1.0, families=frozenset({"claim"})), seed=1, n=20)
    assert spared == list(range(20))  # chaos only on claims; these are poses
    clean, _ = await _run_chaos(ChaosConfig(), seed=1, n=20)
    assert clean == list(range(20))  # in order, once each


async def test_inproc_delivery_is_never_synchronous() -> None:
    bus = InProcBus()
    a = bus.join()
    got: list[bytes] = []
    a.subscribe("x/y", lambda key, payload: got.append(payload))
    await a.publish("x/y", b"1")
    assert got == []  # not inside publish
    await asyncio.sleep(0)
    assert got == [b"1"]
    await a.close()


def test_chaos_config_is_validated() -> None:
    with pytest.raises(ValueError, match="drop"):
        ChaosConfig(drop=1.5)
    with pytest.raises(ValueError, match="delay_s"):
        ChaosConfig(delay_s=(0.2, 0.1))
    with pytest.raises(ValueError, match="Generator"):
        InProcBus(chaos=ChaosConfig(drop=0.1))


def test_our_zenoh_configs_turn_shared_memory_off_unless_asked(tmp_path: Path) -> None:
    """Off by default (every receiver of a large message would map its sender's pool); on when
    asked; None keeps what the config file says."""

    def shm(config: zenoh.Config) -> bool:
        return bool(json.loads(config.get_json("transport/shared_memory/enabled")))

    assert not shm(build_config(mode="client"))
    assert shm(build_config(mode="client", shared_memory=True))
    on = tmp_path / "on.json5"
    on.write_text('{ transport: { shared_memory: { enabled: true } } }')
    assert shm(build_config(config_file=on, shared_memory=None))
    assert not shm(build_config(config_file=on))  # our override, as for scouting
