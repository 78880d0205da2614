"""The bytes on the wire are those of the v1 contract: payloads written by the hand-written codec
(tests/golden/wire_v1.json, see tests/golden/wire_v1.py) decode to the same messages, and those
messages encode to the same bytes and the same maps, but for the fields a schema grew since
(docs/wire.md, Versioning: they come last, at their defaults)."""

from __future__ import annotations

import json

import msgpack
import pytest

from bus.codec import decode, encode
from bus.schemas import MESSAGE_TYPES, MoveReply, Tick
from tests.golden.wire_v1 import FIXTURE, messages

GOLDEN = {name: bytes.fromhex(text) for name, text in json.loads(FIXTURE.read_text()).items()}
MESSAGES = messages()
# Fields added to a schema after the golden payloads were written, with their defaults.
GROWN = {Tick: {"team": [], "zone": 0}}  # the near exchange


def _grown(name: str) -> dict:
    return GROWN.get(type(MESSAGES[name]), {})


def test_the_fixture_has_every_case_and_every_tag() -> None:
    assert set(GOLDEN) == set(MESSAGES)
    tags = {msgpack.unpackb(raw)["t"] for raw in GOLDEN.values()}
    assert tags == {cls.TAG for cls in MESSAGE_TYPES}


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_golden_payload_decodes_and_encodes_to_the_same_bytes(name: str) -> None:
    raw = GOLDEN[name]
    msg = decode(raw)
    assert msg == MESSAGES[name] and type(msg) is type(MESSAGES[name])
    grown = _grown(name)
    old = msgpack.unpackb(raw, raw=False)
    assert msgpack.unpackb(encode(msg), raw=False) == {**old, **grown}
    if not grown:
        assert encode(msg) == raw
        assert encode(MESSAGES[name]) == raw
    else:  # the old entries byte for byte, then the new fields (a fixmap header counts them)
        new = encode(msg)
        assert new[0] == raw[0] + len(grown) and new[1 : len(raw)] == raw[1:]
        assert list(msgpack.unpackb(new, raw=False)) == [*old, *grown]


def test_golden_tick_holds_four_move_replies_as_their_own_maps() -> None:
    tick = decode(GOLDEN["tick"])
    assert isinstance(tick, Tick) and tick.robots == (1, 2, 3, 4)
    assert [type(m) for m in tick.moved] == [MoveReply] * 4
    body = msgpack.unpackb(GOLDEN["tick"], raw=False)
    assert body["moved"] == [msgpack.unpackb(encode(m), raw=False) for m in tick.moved]
    assert all(inner["t"] == "moved" and inner["v"] == 1 for inner in body["moved"])


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_golden_map_keys_come_in_the_contract_order(name: str) -> None:
    """`t`, `v`, then the fields as the schema lists them (what other clients may rely on)."""
    body = msgpack.unpackb(GOLDEN[name], raw=False)
    cls = type(MESSAGES[name])
    grown = _grown(name)
    assert list(body) == ["t", *(f for f in cls.__struct_fields__ if f not in grown)]
