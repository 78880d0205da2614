"""The wire codec: round trips of every message type, and every way a payload is refused."""

from __future__ import annotations

import logging
import math
import types
import typing
from typing import Any

import msgpack
import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus import schemas
from bus.codec import (
    DROP_REASONS,
    MAX_LIST_LEN,
    MAX_PAYLOAD_BYTES,
    SCHEMA_VERSION,
    DecodeError,
    DropCounter,
    EncodeError,
    decode,
    encode,
)
from bus.schemas import (
    MESSAGE_TYPES,
    GoalClaim,
    MoveReply,
    Pose,
    SenseReply,
    Status,
    Tick,
    message_fields,
)

HYPOTHESIS = settings(max_examples=60, deadline=None, database=None)


# --- strategies built from the schemas, so a new message or field is covered by itself --------


def _strategy(hint: Any) -> st.SearchStrategy[Any]:
    if hint in MESSAGE_TYPES:  # a message inside a message
        return st.deferred(lambda: _message_strategy(hint))
    if hint is int:
        return st.integers(-(2**63), 2**63 - 1)
    if hint is float:
        return st.floats(allow_nan=False, allow_infinity=False)
    if hint is bool:
        return st.booleans()
    if hint is str:
        return st.text(max_size=40)
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (types.UnionType, typing.Union):
        (inner,) = [a for a in args if a is not type(None)]
        return st.none() | _strategy(inner)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return st.lists(_strategy(args[0]), max_size=8).map(tuple)
        return st.tuples(*(_strategy(a) for a in args))
    raise TypeError(f"no strategy for {hint!r}")


def _message_strategy(cls: type) -> st.SearchStrategy[Any]:
    hints = typing.get_type_hints(cls, vars(schemas))
    fields = {f.name: _strategy(hints[f.name]) for f in message_fields(cls)}
    return st.builds(cls, **fields)


ANY_MESSAGE = st.one_of(*(_message_strategy(cls) for cls in MESSAGE_TYPES))


def _minimal(cls: type) -> Any:
    """An instance of `cls` with every required field set to a simple value."""
    hints = typing.get_type_hints(cls, vars(schemas))
    simple = {int: 1, float: 0.5, bool: True, str: "s"}
    kwargs: dict[str, Any] = {}
    for f in message_fields(cls):
        if not f.required:
            continue
        hint = hints[f.name]
        if hint in simple:
            kwargs[f.name] = simple[hint]
        elif typing.get_origin(hint) is tuple and typing.get_args(hint)[-1] is Ellipsis:
            kwargs[f.name] = ()
        elif typing.get_origin(hint) is tuple:
            kwargs[f.name] = tuple(1 for _ in typing.get_args(hint))
        else:  # Optional
            kwargs[f.name] = None
    return cls(**kwargs)


def _body(msg: Any) -> dict[str, Any]:
    return msgpack.unpackb(encode(msg), raw=False)


def _pack(body: dict[str, Any]) -> bytes:
    return msgpack.packb(body, use_bin_type=True)


def _reason(raw: bytes, **kwargs: Any) -> str:
    with pytest.raises(DecodeError) as info:
        decode(raw, **kwargs)
    assert info.value.reason in DROP_REASONS
    return info.value.reason


POSE = Pose(robot=3, seq=7, tick=2, cell=(4, 5), goal=(1, 2), obstacles=((0, 1), (2, 2)))


# --- round trips -----------------------------------------------------------------------------


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_round_trip_minimal(cls: type) -> None:
    msg = _minimal(cls)
    assert decode(encode(msg)) == msg


@HYPOTHESIS
@given(ANY_MESSAGE)
def test_round_trip_any(msg: Any) -> None:
    raw = encode(msg)
    assert len(raw) <= MAX_PAYLOAD_BYTES
    back = decode(raw)
    assert back == msg and type(back) is type(msg)


def test_wire_shape_is_a_plain_map() -> None:
    body = _body(POSE)
    assert body["t"] == "pose" and body["v"] == SCHEMA_VERSION == 1
    assert body["cell"] == [4, 5]
    assert body["obstacles"] == [[0, 1], [2, 2]]
    assert body["goal"] == [1, 2]
    assert body["heading"] == 0.0 and type(body["heading"]) is float


def test_tags_are_unique_and_short() -> None:
    tags = [cls.TAG for cls in MESSAGE_TYPES]  # type: ignore[attr-defined]
    assert len(set(tags)) == len(tags)
    assert all(0 < len(t) <= 16 for t in tags)


def test_numpy_scalars_go_out_as_plain_python() -> None:
    msg = Pose(
        robot=np.int64(3),  # type: ignore[arg-type]
        seq=np.int32(7),  # type: ignore[arg-type]
        tick=np.uint8(2),  # type: ignore[arg-type]
        cell=np.array([4, 5]),  # type: ignore[arg-type]
        heading=np.float32(0.5),  # type: ignore[arg-type]
        obstacles=(np.array([0, 1], dtype=np.int16),),  # type: ignore[arg-type]
    )
    body = _body(msg)
    assert type(body["robot"]) is int and type(body["seq"]) is int
    assert body["cell"] == [4, 5] and all(type(x) is int for x in body["cell"])
    assert type(body["heading"]) is float
    back = decode(encode(msg))
    assert back == Pose(robot=3, seq=7, tick=2, cell=(4, 5), heading=0.5, obstacles=((0, 1),))
    assert type(back.robot) is int and type(back.cell[0]) is int
    status = Status(
        robot=1,
        seq=1,
        tick=1,
        mode="idle",
        cell=(0, 0),
        path_length=np.float64(2.5),  # type: ignore[arg-type]
        regions=1,
        backtracks=0,
        finished=np.bool_(True),  # type: ignore[arg-type]
    )
    assert _body(status)["finished"] is True
    assert decode(encode(status)).finished is True


@pytest.mark.parametrize(
    "bad",
    [
        dict(robot=True),
        dict(robot=1.0),
        dict(robot=np.float64(1.0)),
        dict(cell=(1, 2, 3)),
        dict(cell=(1, True)),
        dict(heading=float("nan")),
        dict(heading="north"),
        dict(mode=5),
        dict(obstacles=((1, 2),) * (MAX_LIST_LEN + 1)),
        dict(robot=2**70),
    ],
    ids=lambda d: next(iter(d)),
)
def test_encode_refuses_what_does_not_fit(bad: dict[str, Any]) -> None:
    fields = dict(robot=1, seq=1, tick=1, cell=(0, 0)) | bad
    with pytest.raises(EncodeError):
        encode(Pose(**fields))


def test_encode_refuses_non_messages_and_oversize() -> None:
    with pytest.raises(EncodeError):
        encode({"t": "pose"})  # type: ignore[arg-type]
    long_path = GoalClaim(robot=1, seq=1, tick=1, goal=(0, 0), path=((10**6, 10**6),) * 9000)
    with pytest.raises(EncodeError, match="cap"):
        encode(long_path)


# --- refusals --------------------------------------------------------------------------------


@HYPOTHESIS
@given(st.binary(max_size=200))
def test_random_bytes_never_give_garbage(raw: bytes) -> None:
    try:
        msg = decode(raw)
    except DecodeError as exc:
        assert exc.reason in DROP_REASONS
    else:  # astronomically unlikely, but then it must be a real message
        assert type(msg) in MESSAGE_TYPES


@pytest.mark.parametrize("raw", [b"", b"\xc1", b"hello", b"\x92\x01", b"\xff" * 9])
def test_not_msgpack_is_malformed(raw: bytes) -> None:
    assert _reason(raw) == "malformed"


def test_truncated_is_malformed() -> None:
    raw = encode(POSE)
    for cut in (1, 5, len(raw) // 2):
        assert _reason(raw[:-cut]) == "malformed"
    assert _reason(raw + b"\x00") == "malformed"  # trailing bytes


@pytest.mark.parametrize("value", [[1, 2], 7, "pose", None, {1: 2}, {b"t": b"pose"}], ids=repr)
def test_not_a_string_keyed_map_is_malformed(value: Any) -> None:
    assert _reason(msgpack.packb(value, use_bin_type=True)) == "malformed"


def test_oversize() -> None:
    assert _reason(b"\x00" * (MAX_PAYLOAD_BYTES + 1)) == "oversize"
    long_array = _body(POSE) | {"trail": [[0, 0]] * (MAX_LIST_LEN + 1)}
    raw = _pack(long_array)
    assert len(raw) < MAX_PAYLOAD_BYTES
    assert _reason(raw) == "oversize"
    assert _reason(_pack({"t": "pose", "v": 1, "x": [0] * 20_000})) == "oversize"
    assert _reason(encode(POSE), max_bytes=8) == "oversize"


@pytest.mark.parametrize("tag", ["nope", "", 5, None, "Pose"], ids=repr)
def test_unknown_tag(tag: Any) -> None:
    assert _reason(_pack(_body(POSE) | {"t": tag})) == "unknown_tag"
    body = _body(POSE)
    del body["t"]
    assert _reason(_pack(body)) == "unknown_tag"


@pytest.mark.parametrize("version", [0, -1, "1", 1.0, True, None, [1]], ids=repr)
def test_bad_version(version: Any) -> None:
    assert _reason(_pack(_body(POSE) | {"v": version})) == "bad_version"


def test_missing_version_is_bad() -> None:
    body = _body(POSE)
    del body["v"]
    assert _reason(_pack(body)) == "bad_version"


def test_newer_version_with_extra_fields_is_accepted() -> None:
    """Versions only add fields with defaults; unknown keys are ignored (module docstring)."""
    body = _body(POSE) | {"v": 2, "battery": 0.7, "zz": [1, {"a": None}]}
    assert decode(_pack(body)) == POSE


def test_missing_required_field() -> None:
    body = _body(POSE)
    del body["seq"]
    assert _reason(_pack(body)) == "missing_field"


def test_missing_defaulted_field_takes_the_default() -> None:
    body = _body(POSE)
    for name in ("heading", "trail", "inc", "mode"):
        del body[name]
    assert decode(_pack(body)) == POSE


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("robot", True),  # bool is not an int
        ("robot", 3.0),
        ("robot", "3"),
        ("seq", None),
        ("cell", [1, 2, 3]),  # a 3-element cell
        ("cell", [1]),
        ("cell", [1, True]),
        ("cell", [1.0, 2]),
        ("cell", "1,2"),
        ("goal", [1, 2, 3]),
        ("heading", "north"),
        ("heading", True),
        ("heading", float("inf")),
        ("mode", 1),
        ("obstacles", [[1, 2], [3]]),
        ("obstacles", [1, 2]),
        ("trail", {"a": 1}),
        ("tick", msgpack.ExtType(1, b"x")),
        ("mode", b"sweeping"),  # bin, not str
    ],
    ids=lambda v: repr(v)[:20],
)
def test_wrong_type(field: str, value: Any) -> None:
    assert _reason(_pack(_body(POSE) | {field: value})) == "wrong_type"


def test_int_is_accepted_for_float() -> None:
    back = decode(_pack(_body(POSE) | {"heading": 2}))
    assert isinstance(back, Pose)
    assert back.heading == 2.0 and type(back.heading) is float
    assert not math.isnan(back.heading)


def test_bool_field_must_be_bool() -> None:
    body = _body(_minimal(Status)) | {"finished": 1}
    assert _reason(_pack(body)) == "wrong_type"


def test_sender_mismatch() -> None:
    raw = encode(POSE)
    assert decode(raw, expect_robot=3) == POSE
    assert _reason(raw, expect_robot=4) == "sender_mismatch"


def test_nested_tuples_of_cells() -> None:
    reply = SenseReply(robot=1, seq=1, cell=(2, 2), obstacles=((1, 1),), shape=(30, 40))
    assert decode(encode(reply)) == reply
    assert _reason(_pack(_body(reply) | {"shape": [30]})) == "wrong_type"


MOVED = MoveReply(robot=2, seq=9, tick=4, granted=True, cell=(3, 3), obstacles=((2, 2),))
TICK = Tick(seq=5, tick=5, robots=(1, 2), moved=(MOVED,))


def test_a_message_inside_a_message_is_the_map_it_would_be_alone() -> None:
    assert decode(encode(TICK)) == TICK
    assert _body(TICK)["moved"] == [_body(MOVED)]


@pytest.mark.parametrize(
    "inner",
    [
        {"t": "moved", "v": 1, "robot": 2},  # fields missing
        _body(MOVED) | {"cell": [1, 2, 3]},
        _body(MOVED) | {"t": "pose"},  # another message where a MoveReply belongs
        _body(MOVED) | {"v": 0},
        [2, 9, 4],  # not a map
        {"robot": 2},  # no tag
    ],
    ids=lambda v: repr(v)[:30],
)
def test_a_bad_message_inside_is_wrong_type(inner: Any) -> None:
    assert _reason(_pack(_body(TICK) | {"moved": [inner]})) == "wrong_type"


def test_encode_refuses_another_message_inside() -> None:
    with pytest.raises(EncodeError, match="moved"):
        encode(msgspec.structs.replace(TICK, moved=(POSE,)))


def test_the_union_holds_every_message_class() -> None:
    assert set(typing.get_args(schemas.Message)) == set(MESSAGE_TYPES)
    assert schemas.LogRequest in MESSAGE_TYPES
    assert set(schemas.TAGS.values()) == set(MESSAGE_TYPES)


def test_messages_are_frozen_and_hashable() -> None:
    with pytest.raises(AttributeError):
        POSE.cell = (0, 0)  # type: ignore[misc]
    assert hash(POSE) == hash(decode(encode(POSE)))
    assert len({POSE, decode(encode(POSE))}) == 1


def test_an_int_given_for_a_float_goes_out_as_a_float() -> None:
    body = _body(Pose(robot=1, seq=1, tick=1, cell=(0, 0), heading=2, point=(1, 2)))
    assert type(body["heading"]) is float and [type(x) for x in body["point"]] == [float] * 2


def test_another_writer_s_payload_is_read_like_ours() -> None:
    """Keys in another order, float32, a field left out: not our bytes, the same message."""
    body = _body(POSE)
    reordered = dict(reversed(list(body.items())))
    assert decode(_pack(reordered)) == POSE
    assert decode(msgpack.packb(body, use_single_float=True)) == POSE
    del body["settled"]
    assert decode(_pack(body)) == POSE


def test_a_missing_field_does_not_hide_an_oversize_extra() -> None:
    body = _body(POSE)
    del body["trail"]
    body["x"] = [0] * (MAX_LIST_LEN + 1)  # as many keys as our own payload has
    assert _reason(_pack(body)) == "oversize"
    assert _reason(_pack(_body(POSE) | {"x": {str(i): i for i in range(65)}})) == "oversize"


def test_a_message_inside_needs_its_tag_and_version() -> None:
    inner = _body(MOVED)
    for key in ("t", "v"):
        without = {k: v for k, v in inner.items() if k != key}
        assert _reason(_pack(_body(TICK) | {"moved": [without]})) == "wrong_type"


def test_a_newer_version_inside_is_read_as_ours() -> None:
    body = _body(TICK) | {"v": 3}
    body["moved"] = [_body(MOVED) | {"v": 2, "battery": 0.5}]
    back = decode(_pack(body))
    assert back == TICK and back.v == back.moved[0].v == SCHEMA_VERSION
    assert encode(back) == encode(TICK)


# --- DropCounter -----------------------------------------------------------------------------


def test_drop_counter_counts_and_logs_once(caplog: pytest.LogCaptureFixture) -> None:
    drops = DropCounter("robot 3")
    with caplog.at_level(logging.WARNING, logger="bus.codec"):
        assert drops.decode(b"\xc1") is None
        assert drops.decode(b"\xc1\xc1") is None
        assert drops.decode(encode(POSE), expect_robot=9) is None
        assert drops.decode(encode(POSE), expect_robot=3) == POSE
    assert drops["malformed"] == 2 and drops["sender_mismatch"] == 1
    assert drops["oversize"] == 0
    assert drops.total == 3
    assert drops.as_dict() == {"malformed": 2, "sender_mismatch": 1}
    warnings = [r for r in caplog.records if r.name == "bus.codec"]
    assert len(warnings) == 2  # one per reason, not one per payload
    assert "robot 3" in warnings[0].getMessage()


def test_decode_error_is_a_value_error() -> None:
    assert issubclass(DecodeError, ValueError)
    assert issubclass(EncodeError, ValueError)
    with pytest.raises(ValueError):
        decode(b"")
    with pytest.raises(DecodeError):
        decode("not bytes")  # type: ignore[arg-type]
