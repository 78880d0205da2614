"""`bus.chaos`: seeded chaos on one participant's publications, against the in-process bus."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np
import pytest

from bus.chaos import (
    ChaosTransport,
    format_chaos_spec,
    parse_chaos_options,
    parse_chaos_spec,
)
from bus.inproc import ChaosConfig, InProcBus
from bus.keys import KeySpace
from bus.transport import Transport, TransportClosedError

pytestmark = pytest.mark.timeout(20)

KEYS = KeySpace("chaos_test")


async def pair(config: ChaosConfig, seed: int = 0, **kwargs: object):
    """A chaotic publisher and a plain listener on one in-process bus; what arrives is logged."""
    bus = InProcBus()
    sender = ChaosTransport(bus.join("sender"), config, np.random.default_rng(seed), **kwargs)
    listener = bus.join("listener")
    got: list[tuple[str, bytes]] = []
    listener.subscribe(f"{KEYS.root}/**", lambda key, payload: got.append((key, payload)))
    return sender, listener, got


async def publish_n(sender: ChaosTransport, key: str, n: int) -> None:
    for i in range(n):
        await sender.publish(key, i.to_bytes(4, "big"))


async def settle(s: float = 0.05) -> None:
    await asyncio.sleep(s)


def numbers(got: list[tuple[str, bytes]], key: str | None = None) -> list[int]:
    return [int.from_bytes(p, "big") for k, p in got if key is None or k == key]


async def test_is_a_transport_and_passes_everything_without_chaos() -> None:
    sender, listener, got = await pair(ChaosConfig())
    assert isinstance(sender, Transport)
    await publish_n(sender, KEYS.pose(1), 50)
    await settle()
    assert numbers(got) == list(range(50))
    assert sender.stats["pose"]["published"] == 50 == sender.stats["pose"]["sent"]
    assert sender.totals()["dropped"] == 0
    await sender.close()


async def test_drop_only_touches_the_named_families_and_counts_per_family() -> None:
    sender, _listener, got = await pair(ChaosConfig(drop=1.0, families=frozenset({"pose"})))
    await publish_n(sender, KEYS.pose(1), 20)
    await publish_n(sender, KEYS.claim(1), 5)
    await settle()
    assert numbers(got, KEYS.pose(1)) == []
    assert numbers(got, KEYS.claim(1)) == list(range(5))
    assert sender.stats["pose"]["dropped"] == 20
    assert sender.stats["claim"]["dropped"] == 0 and sender.stats["claim"]["sent"] == 5
    assert sender.stats_dict()["total"]["dropped"] == 20


async def test_a_seed_fixes_the_fault_pattern() -> None:
    patterns = []
    for seed in (7, 7, 8):
        sender, _listener, got = await pair(ChaosConfig(drop=0.3), seed=seed)
        await publish_n(sender, KEYS.pose(2), 400)
        await settle()
        patterns.append(numbers(got))
        dropped = sender.stats["pose"]["dropped"]
        assert dropped == 400 - len(got)
        assert 80 < dropped < 160  # 30 % of 400, give or take
    assert patterns[0] == patterns[1]
    assert patterns[0] != patterns[2]


async def test_duplicate_sends_twice() -> None:
    sender, _listener, got = await pair(ChaosConfig(duplicate=1.0))
    await publish_n(sender, KEYS.reserve(3), 10)
    await settle()
    assert sorted(numbers(got)) == sorted(list(range(10)) * 2)
    assert sender.stats["reserve"]["duplicated"] == 10
    assert sender.stats["reserve"]["sent"] == 20


async def test_delay_holds_publications_back_without_blocking_the_publisher() -> None:
    sender, _listener, got = await pair(ChaosConfig(delay_s=(0.05, 0.08)))
    loop = asyncio.get_running_loop()
    started = loop.time()
    await publish_n(sender, KEYS.pose(1), 10)
    assert loop.time() - started < 0.03  # publish returned at once
    await asyncio.sleep(0.03)
    assert got == []  # nothing before the lower bound
    await asyncio.sleep(0.12)
    assert sorted(numbers(got)) == list(range(10))
    assert sender.stats["pose"]["delayed"] == 10
    await sender.close()


async def test_reorder_lets_later_publications_overtake() -> None:
    # Every publication is held back with probability 0.5: the held ones arrive after the rest.
    sender, _listener, got = await pair(ChaosConfig(reorder=0.5, reorder_hold_s=0.02), seed=1)
    await publish_n(sender, KEYS.pose(1), 40)
    await settle(0.1)
    order = numbers(got)
    assert sorted(order) == list(range(40))
    assert order != list(range(40))
    held = sender.stats["pose"]["reordered"]
    assert 0 < held < 40
    # the ones that were not held came first, in order; the held ones after, in order too
    assert order[: 40 - held] == sorted(order[: 40 - held])
    assert order[40 - held :] == sorted(order[40 - held :])


async def test_same_seed_same_delivery_order_with_delays() -> None:
    orders = []
    for _ in range(2):
        sender, _listener, got = await pair(
            ChaosConfig(delay_s=(0.0, 0.02), reorder=0.3, duplicate=0.2), seed=5
        )
        await publish_n(sender, KEYS.pose(1), 60)
        await settle(0.1)
        orders.append(numbers(got))
    assert orders[0] == orders[1]


async def test_everything_else_is_delegated() -> None:
    bus = InProcBus()
    inner = bus.join("inner")
    chaotic = ChaosTransport(inner, ChaosConfig(drop=1.0), np.random.default_rng(0))
    other = bus.join("other")
    assert chaotic.zid == inner.zid
    got: list[bytes] = []
    chaotic.subscribe(KEYS.pose(9), lambda _k, p: got.append(p))
    await other.publish(KEYS.pose(9), b"in")  # what comes in is untouched

    async def answer(_key: str, payload: bytes) -> bytes:
        return payload + b"!"

    other.serve(KEYS.world_sense(1), answer)
    replies = await chaotic.query(KEYS.world_sense(1), b"q", timeout_s=1.0)
    assert replies == [(KEYS.world_sense(1), b"q!")]
    seen: list[tuple[str, bool]] = []
    other.watch_liveliness(KEYS.all_alive(), lambda k, alive: seen.append((k, alive)))
    token = chaotic.declare_token(KEYS.alive(1, chaotic.zid))
    await settle()
    assert got == [b"in"]
    assert await other.alive_tokens(KEYS.all_alive(), timeout_s=1.0) == [KEYS.alive(1, inner.zid)]
    token.close()
    await settle()
    assert seen == [(KEYS.alive(1, inner.zid), True), (KEYS.alive(1, inner.zid), False)]
    await chaotic.close()
    with pytest.raises(TransportClosedError):
        await chaotic.publish(KEYS.pose(1), b"x")
    with pytest.raises(TransportClosedError):
        await inner.publish(KEYS.pose(1), b"x")  # closing the wrapper closed the inner one


async def test_held_publications_are_counted_as_unsent_at_close_and_stats_are_written(
    tmp_path: Path,
) -> None:
    path = tmp_path / "chaos.json"
    sender, _listener, got = await pair(
        ChaosConfig(delay_s=(1.0, 1.0), families=frozenset({"pose"})), seed=3, stats_path=path
    )
    await publish_n(sender, KEYS.pose(1), 4)
    await publish_n(sender, KEYS.status(1), 2)
    await sender.close()
    await settle()
    assert numbers(got) == [0, 1]  # only the two status messages went out
    doc = json.loads(path.read_text())
    assert doc["stats"]["pose"]["unsent"] == 4
    assert doc["stats"]["status"]["sent"] == 2
    assert doc["stats"]["total"]["published"] == 6


async def test_from_spec_builds_the_transport(tmp_path: Path) -> None:
    bus = InProcBus()
    stats = tmp_path / "s.json"
    chaotic = ChaosTransport.from_spec(
        bus.join(), f"drop=1,families=claim,seed=4,stats={stats}", name="robot 1"
    )
    await chaotic.publish(KEYS.claim(1), b"c")
    await chaotic.close()
    doc = json.loads(stats.read_text())
    assert doc["name"] == "robot 1" and doc["stats"]["claim"]["dropped"] == 1
    assert doc["spec"] == "drop=1,families=claim,seed=4"


# --- the spec ------------------------------------------------------------------------------


def test_parse_chaos_spec_reads_every_key() -> None:
    config, seed = parse_chaos_spec(
        "drop=0.1,dup=0.05,reorder=0.1,delay=0.005-0.02,families=pose+reserve,seed=3"
    )
    assert config == ChaosConfig(
        drop=0.1,
        duplicate=0.05,
        reorder=0.1,
        delay_s=(0.005, 0.02),
        families=frozenset({"pose", "reserve"}),
    )
    assert seed == 3


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        pytest.param("drop=0.2", (ChaosConfig(drop=0.2), 0), id="seed_defaults_to_0"),
        pytest.param("delay=0.01", (ChaosConfig(delay_s=(0.01, 0.01)), 0), id="fixed_delay"),
        pytest.param("duplicate=1, seed=9", (ChaosConfig(duplicate=1.0), 9), id="alias_spaces"),
        pytest.param(
            "reorder=0.5,hold=0.1", (ChaosConfig(reorder=0.5, reorder_hold_s=0.1), 0), id="hold"
        ),
        pytest.param("drop=0.1,families=all", (ChaosConfig(drop=0.1), 0), id="all_families"),
    ],
)
def test_parse_chaos_spec_defaults_and_aliases(spec: str, expected: tuple) -> None:
    assert parse_chaos_spec(spec) == expected


@pytest.mark.parametrize(
    ("spec", "words"),
    [
        pytest.param("", "empty", id="empty"),
        pytest.param("drop=0.1,,seed=1", "empty item", id="double_comma"),
        pytest.param("drop", "key=value", id="no_equals"),
        pytest.param("dorp=0.1", "unknown key 'dorp'", id="unknown_key"),
        pytest.param("drop=lots", "not a number", id="not_a_number"),
        pytest.param("drop=1.5", "probability", id="over_one"),
        pytest.param("dup=-0.1", "probability", id="negative"),
        pytest.param("delay=0.02-0.01", "lo > hi", id="delay_reversed"),
        pytest.param("delay=-1", "number of seconds", id="delay_negative"),
        pytest.param("delay=nan", ">= 0", id="delay_nan"),
        pytest.param("families=pose+poses", "unknown family 'poses'", id="family_typo"),
        pytest.param("families=pose+", "unknown family", id="family_empty"),
        pytest.param("seed=1.5", "not an integer", id="seed_float"),
        pytest.param("seed=-2", ">= 0", id="seed_negative"),
        pytest.param("drop=0.1,drop=0.2", "given twice", id="repeated"),
    ],
)
def test_bad_specs_are_one_line_value_errors(spec: str, words: str) -> None:
    with pytest.raises(ValueError) as info:
        parse_chaos_spec(spec)
    message = str(info.value)
    assert "\n" not in message
    assert words in message


def test_format_round_trips() -> None:
    spec = "drop=0.1,dup=0.05,reorder=0.2,delay=0.005-0.02,hold=0.01,families=pose+reserve,seed=3"
    options = parse_chaos_options(spec + ",stats=/tmp/x.json")
    assert options.stats_path == Path("/tmp/x.json")
    again = format_chaos_spec(options.config, options.seed, stats_path=options.stats_path)
    assert parse_chaos_options(again) == options


async def test_a_spec_with_stats_reaches_the_plain_constructor(tmp_path: Path) -> None:
    # how a robot process wires it: parse_chaos_spec, then the constructor
    stats = tmp_path / "robot1.json"
    config, seed = parse_chaos_spec(f"drop=1,families=pose,seed=2,stats={stats}")
    assert seed == 2 and config.drop == 1.0
    chaotic = ChaosTransport(InProcBus().join(), config, np.random.default_rng(seed))
    await chaotic.publish(KEYS.pose(1), b"p")
    await chaotic.close()
    assert json.loads(stats.read_text())["stats"]["pose"]["dropped"] == 1


async def test_stats_are_written_while_publishing_without_a_close(tmp_path: Path) -> None:
    # a robot that is killed never closes its transport: the file is at most a second old
    stats = tmp_path / "s.json"
    sender, _listener, _got = await pair(ChaosConfig(drop=1.0), stats_path=stats)
    await publish_n(sender, KEYS.pose(1), 3)
    assert json.loads(stats.read_text())["stats"]["pose"]["dropped"] >= 1
