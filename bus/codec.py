"""The wire codec: messages of `bus.schemas` to msgpack bytes and back, with msgspec.

Wire format (README, "Wire contract")
-------------------------------------
A payload is one msgpack map with string keys: ``t``, the message class's ``TAG`` (never
renamed); ``v``, the schema version (this codec writes ``SCHEMA_VERSION``, 1); then one entry
per field, by name, in the order of the class. Cells are 2-element int arrays, tuples are
arrays, ``None`` is nil, floats are float64 (an int is accepted where a float is expected). A
message inside a message (a Tick's `moved` outcomes) is the same map it would be on its own,
``t`` and ``v`` included. No numpy scalars, no bin, no ext types. msgspec writes a tagged Struct
as exactly this map.

Decoding is strict and never returns garbage: anything wrong raises `DecodeError`, whose
``reason`` is one of `DROP_REASONS`. Two deliberate leniencies, both for schema evolution
("add fields with defaults; never rename a tag; a new meaning is a new message"):

- unknown extra keys in the map are ignored (a newer sender may carry fields we do not know);
- any version ``v >= 1`` is accepted (a newer payload is a superset of what we understand) and
  the decoded message carries ``v == SCHEMA_VERSION``. ``v`` missing, not an int, or < 1 is
  ``bad_version``. A field the payload lacks takes its default; lacking a field without a
  default is ``missing_field``.

A payload that msgspec decodes into the `Message` union and that is canonical (encoding the
message gives back the same bytes, as for every payload this codec wrote) meets every rule
above already; any other payload takes `_decode_checked`, which applies the rules one by one to
name the reason of a drop, or accepts it (an older or newer sender, another client's encoder).
A payload msgspec cannot read to its end (truncated, garbled) is ``malformed``, whatever sizes
its headers announce.

Encoding is just as strict about shapes (our own bug: raises `EncodeError`): the bytes are
decoded back strictly before they go out. Numbers are converted defensively: numpy integers
become ints, numpy floats and ints given for floats become floats, numpy bools become bools,
and cells may be given as any 2-element sequence (tuple, list, ndarray).

Receivers never let a `DecodeError` escape into their loop: `DropCounter.decode` counts it per
reason, logs the first of each reason once, and returns None.
"""

from __future__ import annotations

import logging
import numbers
import typing
from collections import Counter
from typing import Any

import msgspec
import numpy as np

from bus.schemas import MESSAGE_TYPES, SCHEMA_VERSION, TAGS, Message, MessageBase

__all__ = [
    "DROP_REASONS",
    "MAX_LIST_LEN",
    "MAX_PAYLOAD_BYTES",
    "SCHEMA_VERSION",
    "DecodeError",
    "DropCounter",
    "EncodeError",
    "decode",
    "encode",
]

_log = logging.getLogger(__name__)

MAX_PAYLOAD_BYTES = 64 * 1024  # a pose is < 1 KiB; anything this big is an attack or a bug
MAX_LIST_LEN = 16_384  # per array: a payload of at most this many bytes cannot hold a longer one
_MAX_MAP_LEN = 64  # fields per message (ours have <= 16), plus room for newer senders' extras

# Reasons a payload is dropped; DropCounter counts by these.
OVERSIZE = "oversize"  # over the size cap, or an array over MAX_LIST_LEN, or a map over 64
MALFORMED = "malformed"  # not msgpack, truncated, trailing bytes, not a map with str keys
UNKNOWN_TAG = "unknown_tag"  # `t` missing or not a tag we know
BAD_VERSION = "bad_version"  # `v` missing, not an int, or < 1
MISSING_FIELD = "missing_field"  # a field without a default is absent
WRONG_TYPE = "wrong_type"  # a field of the wrong type or shape (bool for int, 3-element cell)
SENDER_MISMATCH = "sender_mismatch"  # `robot` differs from the id in the key it came on
DROP_REASONS = (
    OVERSIZE,
    MALFORMED,
    UNKNOWN_TAG,
    BAD_VERSION,
    MISSING_FIELD,
    WRONG_TYPE,
    SENDER_MISMATCH,
)


class DecodeError(ValueError):
    """A peer's payload we refuse (their garbage: count, log once, drop). `reason` names why."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class EncodeError(ValueError):
    """We were asked to send something that does not fit its schema (our bug: raise)."""


# --- the msgspec machinery, built once at import ------------------------------------------


def _plain(x: Any) -> Any:
    """msgspec's enc_hook: numpy scalars and arrays (and other numbers) as plain Python."""
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, numbers.Integral):
        return int(x)
    if isinstance(x, numbers.Real):
        return float(x)
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"cannot put {type(x).__name__} on the wire")


def _nested_fields(cls: type[MessageBase]) -> tuple[tuple[str, str], ...]:
    """(field, tag) of each field of `cls` that holds messages: a tuple of one message class."""
    hints = typing.get_type_hints(cls)
    found = []
    for name in cls.__struct_fields__:
        hint = hints[name]
        args = typing.get_args(hint)
        if typing.get_origin(hint) is tuple and len(args) == 2 and args[1] is Ellipsis:
            if args[0] in MESSAGE_TYPES:
                found.append((name, args[0].TAG))
                continue
        if _mentions_message(hint):
            raise TypeError(f"bus.codec cannot check {cls.__name__}.{name}: extend it first")
    return tuple(found)


def _mentions_message(hint: Any) -> bool:
    return hint in MESSAGE_TYPES or any(_mentions_message(a) for a in typing.get_args(hint))


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_plain)
_DECODER = msgspec.msgpack.Decoder(Message)  # the fast path: the whole union at once
_ANY = msgspec.msgpack.Decoder()  # the checked path: plain maps, arrays and scalars first
_DECODERS = {cls: msgspec.msgpack.Decoder(cls) for cls in MESSAGE_TYPES}
_REQUIRED = {
    cls: tuple(f.name for f in msgspec.structs.fields(cls) if f.required) for cls in MESSAGE_TYPES
}
_NESTED = {cls: _nested_fields(cls) for cls in MESSAGE_TYPES}


# --- encode / decode -------------------------------------------------------------------------


def encode(msg: Message, *, max_bytes: int = MAX_PAYLOAD_BYTES) -> bytes:
    """The wire bytes of `msg`. Raises EncodeError if it does not fit its schema or the cap."""
    check = _DECODERS.get(type(msg))
    if check is None:
        raise EncodeError(f"not a bus.schemas message: {type(msg).__name__}")
    name = type(msg).__name__
    try:
        # Decoding our bytes back checks every field; encoding the checked copy writes ints
        # given for floats as floats, as the contract says.
        raw = _ENCODER.encode(check.decode(_ENCODER.encode(msg)))
    except msgspec.ValidationError as exc:
        raise EncodeError(f"{name}: {exc}") from None
    except (TypeError, OverflowError, ValueError) as exc:  # e.g. an int beyond 64 bits
        raise EncodeError(f"{name}: {exc}") from None
    if len(raw) > MAX_LIST_LEN:  # only then can it hold a longer array
        problem = _size_problem(_ANY.decode(raw))
        if problem is not None:
            raise EncodeError(f"{name}: {problem[1]}")
    if len(raw) > max_bytes:
        raise EncodeError(f"{name} is {len(raw)} bytes > cap {max_bytes}")
    return raw


def decode(
    raw: bytes, *, expect_robot: int | None = None, max_bytes: int = MAX_PAYLOAD_BYTES
) -> Message:
    """The message in `raw`, or DecodeError (see the module docstring for the rules).

    `expect_robot`: the robot id named by the key the payload arrived on; a payload whose
    `robot` differs is rejected (``sender_mismatch``).
    """
    if type(raw) is not bytes and not isinstance(raw, bytearray | memoryview):
        raise DecodeError(MALFORMED, f"payload is {type(raw).__name__}, not bytes")
    if len(raw) > max_bytes:
        raise DecodeError(OVERSIZE, f"{len(raw)} bytes > cap {max_bytes}")
    try:
        msg = _DECODER.decode(raw)
    except (msgspec.MsgspecError, RecursionError):  # the checked path says which rule broke
        msg = None
    if msg is None or not _is_canonical(msg, raw):
        msg = _decode_checked(raw)
    if expect_robot is not None and msg.robot != expect_robot:
        raise DecodeError(
            SENDER_MISMATCH, f"{msg.TAG} from robot {msg.robot} on robot {expect_robot}'s key"
        )
    return msg


def _is_canonical(msg: MessageBase, raw: bytes) -> bool:
    """Whether `raw` is what `encode(msg)` writes: then no rule of the contract is broken."""
    if msg.v != SCHEMA_VERSION or len(raw) > MAX_LIST_LEN:
        return False
    if _NESTED[type(msg)] and not _at_current_version(msg):
        return False
    return _ENCODER.encode(msg) == raw


def _at_current_version(msg: MessageBase) -> bool:
    """Whether `msg` and every message inside it carry v == SCHEMA_VERSION."""
    if msg.v != SCHEMA_VERSION:
        return False
    for name, _tag in _NESTED[type(msg)]:
        for inner in getattr(msg, name):
            if inner.v != SCHEMA_VERSION:
                return False
    return True


def _decode_checked(raw: bytes) -> Message:
    """The rules one at a time, in the contract's order: the first one broken names the drop."""
    try:
        body = _ANY.decode(raw)
    except (msgspec.MsgspecError, TypeError, RecursionError) as exc:
        raise DecodeError(MALFORMED, f"not one msgpack value: {exc}") from None
    problem = _size_problem(body)
    if problem is not None:
        raise DecodeError(*problem)
    if type(body) is not dict:
        raise DecodeError(MALFORMED, f"top level is {type(body).__name__}, not a map")
    if not all(type(k) is str for k in body):
        raise DecodeError(MALFORMED, "map keys must be strings")
    tag = body.get("t")
    cls = TAGS.get(tag) if type(tag) is str else None
    if cls is None:
        raise DecodeError(UNKNOWN_TAG, f"tag {tag!r}")
    if not _good_version(body.get("v")):
        raise DecodeError(BAD_VERSION, f"{tag}: version {body.get('v')!r}")
    for name in _REQUIRED[cls]:
        if name not in body:
            raise DecodeError(MISSING_FIELD, f"{tag}.{name}")
    for name, inner_tag in _NESTED[cls]:
        inners = body.get(name)
        for inner in inners if type(inners) is list else ():
            # msgspec takes a nested map without `t`; the contract wants `t` and `v` there too
            if type(inner) is dict and not (
                inner.get("t") == inner_tag and _good_version(inner.get("v"))
            ):
                raise DecodeError(WRONG_TYPE, f"{tag}.{name}: expected a {inner_tag} map")
    try:
        msg = _DECODERS[cls].decode(raw)
    except msgspec.ValidationError as exc:
        raise DecodeError(WRONG_TYPE, f"{tag}: {exc}") from None
    if not _at_current_version(msg):
        nested = {
            name: tuple(msgspec.structs.replace(m, v=SCHEMA_VERSION) for m in getattr(msg, name))
            for name, _tag in _NESTED[cls]
        }
        msg = msgspec.structs.replace(msg, v=SCHEMA_VERSION, **nested)
    return msg


def _good_version(version: Any) -> bool:
    return type(version) is int and version >= 1


def _size_problem(body: Any) -> tuple[str, str] | None:
    """(reason, detail) for an array or map over its cap, or a key neither str nor bin."""
    todo = [body]
    while todo:
        value = todo.pop()
        if type(value) is list:
            if len(value) > MAX_LIST_LEN:
                return OVERSIZE, f"array of {len(value)} > {MAX_LIST_LEN}"
            todo.extend(value)
        elif type(value) is dict:
            if len(value) > _MAX_MAP_LEN:
                return OVERSIZE, f"map of {len(value)} > {_MAX_MAP_LEN}"
            for key, item in value.items():
                if type(key) is not str and type(key) is not bytes:
                    return MALFORMED, f"a map key is {type(key).__name__}"
                todo.append(item)
    return None


# --- counting drops --------------------------------------------------------------------------


class DropCounter:
    """Counts refused payloads per reason; logs the first of each reason once, then stays quiet.

    Transports and nodes decode through `decode`, so a peer's garbage never raises into the
    loop. Not thread-safe: use it from the event loop thread (where handlers run).
    """

    def __init__(self, name: str = "", *, logger: logging.Logger | None = None) -> None:
        self.name = name
        self._log = logger or _log
        self._counts: Counter[str] = Counter()

    def decode(self, raw: bytes, *, expect_robot: int | None = None) -> Message | None:
        """The message in `raw`, or None after counting why it was refused."""
        try:
            return decode(raw, expect_robot=expect_robot)
        except DecodeError as exc:
            self.count(exc.reason, exc.detail)
            return None

    def count(self, reason: str, detail: str = "") -> None:
        self._counts[reason] += 1
        if self._counts[reason] == 1:
            where = f" ({self.name})" if self.name else ""
            self._log.warning("dropping payloads%s: %s: %s (logged once)", where, reason, detail)

    def __getitem__(self, reason: str) -> int:
        return self._counts[reason]

    @property
    def total(self) -> int:
        return sum(self._counts.values())

    def as_dict(self) -> dict[str, int]:
        """Counts per reason, only reasons seen, sorted by name (for result.json)."""
        return dict(sorted(self._counts.items()))

    def __repr__(self) -> str:
        return f"DropCounter({self.name!r}, {self.as_dict()})"
