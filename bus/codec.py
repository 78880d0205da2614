"""The wire codec: messages of `bus.schemas` to msgpack bytes and back (DESIGN.md section 5).

This is the only module that imports msgpack.

Wire format
-----------
A payload is one msgpack map with string keys:

- ``t``: the message class's ``TAG`` (never renamed);
- ``v``: the schema version, an int; this codec writes ``SCHEMA_VERSION`` (1);
- one entry per dataclass field, by field name. Cells are 2-element int arrays, tuples are
  arrays, ``None`` is nil, floats are floats (an int is accepted where a float is expected).
  A message inside a message (a Tick's `moved` outcomes) is the same map it would be on its
  own, ``t`` and ``v`` included. No numpy scalars, no bin, no ext types.

Decoding is strict and never returns garbage: anything wrong raises `DecodeError`, whose
``reason`` is one of `DROP_REASONS`. Two deliberate leniencies, both for schema evolution
("add fields with defaults; never rename a tag; a new meaning is a new message"):

- unknown extra keys in the map are ignored (a newer sender may carry fields we do not know);
- any version ``v >= 1`` is accepted: since versions only ever add fields with defaults, a newer
  payload is a superset of what we understand. ``v`` missing, not an int, or < 1 is
  ``bad_version``. A field that this codec knows but the payload lacks takes its default;
  lacking a field without a default is ``missing_field``.

Encoding is just as strict about shapes (our own bug: raises `EncodeError`) but converts
numeric types defensively: numpy integers become ints, numpy floats become floats, numpy bools
become bools, and cells may be given as any 2-element sequence (tuple, list, ndarray).

Receivers never let a `DecodeError` escape into their loop: `DropCounter.decode` counts it per
reason, logs the first of each reason once, and returns None.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import numbers
import types
import typing
from collections import Counter
from collections.abc import Callable, Mapping
from typing import Any

import msgpack
import numpy as np

from bus import schemas
from bus.schemas import MESSAGE_TYPES, TAGS, Message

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

SCHEMA_VERSION = 1
MAX_PAYLOAD_BYTES = 64 * 1024  # a pose is < 1 KiB; anything this big is an attack or a bug
MAX_LIST_LEN = 16_384  # per array, checked while parsing, so absurd lengths never get allocated
_MAX_MAP_LEN = 64  # fields per message (ours have <= 14), plus room for newer senders' extras

# Reasons a payload is dropped; DropCounter counts by these.
OVERSIZE = "oversize"  # over the size cap, or an array over MAX_LIST_LEN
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
_RESERVED = ("t", "v")


class DecodeError(ValueError):
    """A peer's payload we refuse (their garbage: count, log once, drop). `reason` names why."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class EncodeError(ValueError):
    """We were asked to send something that does not fit its schema (our bug: raise)."""


class _FieldError(Exception):
    """Internal: a field value of the wrong shape; becomes WRONG_TYPE or an EncodeError."""


class _TooLong(_FieldError):
    """Internal: an array over MAX_LIST_LEN."""


# --- per-type converters -------------------------------------------------------------------
# One converter per annotation, built once at import time. A converter takes a value (from the
# wire when decoding, from the program when encoding) and returns the canonical Python value
# (decode) or the wire value (encode), raising _FieldError on a wrong shape.

_Conv = Callable[[Any], Any]


def _is_bool(x: Any) -> bool:
    return isinstance(x, bool | np.bool_)


def _dec_int(x: Any) -> int:
    if type(x) is not int:  # msgpack gives exactly int; bool is not an int here
        raise _FieldError(f"expected int, got {type(x).__name__}")
    return x


def _enc_int(x: Any) -> int:
    if type(x) is int:  # the common case, without the slow ABC checks below
        return x
    if _is_bool(x) or not isinstance(x, numbers.Integral):
        raise _FieldError(f"expected int, got {type(x).__name__}")
    return int(x)


def _dec_float(x: Any) -> float:
    if type(x) is not float and type(x) is not int:
        raise _FieldError(f"expected float, got {type(x).__name__}")
    value = float(x)
    if not math.isfinite(value):
        raise _FieldError(f"expected a finite float, got {value!r}")
    return value


def _enc_float(x: Any) -> float:
    if type(x) is float and math.isfinite(x):
        return x
    if type(x) is int:
        return float(x)
    if _is_bool(x) or not isinstance(x, numbers.Real):
        raise _FieldError(f"expected float, got {type(x).__name__}")
    value = float(x)
    if not math.isfinite(value):
        raise _FieldError(f"expected a finite float, got {value!r}")
    return value


def _dec_bool(x: Any) -> bool:
    if type(x) is not bool:
        raise _FieldError(f"expected bool, got {type(x).__name__}")
    return x


def _enc_bool(x: Any) -> bool:
    if x is True or x is False:
        return x
    if not _is_bool(x):
        raise _FieldError(f"expected bool, got {type(x).__name__}")
    return bool(x)


def _dec_str(x: Any) -> str:
    if type(x) is not str:
        raise _FieldError(f"expected str, got {type(x).__name__}")
    return x


def _enc_str(x: Any) -> str:
    if not isinstance(x, str):
        raise _FieldError(f"expected str, got {type(x).__name__}")
    return str(x)


def _is_sequence(x: Any, *, decoding: bool) -> bool:
    if decoding:
        return type(x) is list  # msgpack arrays decode as lists (use_list=True)
    return type(x) is tuple or isinstance(x, list | tuple | np.ndarray)


def _fixed_tuple(items: tuple[_Conv, ...], *, decoding: bool) -> _Conv:
    def convert(x: Any) -> Any:
        if not _is_sequence(x, decoding=decoding) or len(x) != len(items):
            raise _FieldError(f"expected an array of {len(items)}, got {_describe(x)}")
        values = [conv(v) for conv, v in zip(items, x, strict=True)]
        return tuple(values) if decoding else values

    return convert


def _var_tuple(item: _Conv, *, decoding: bool) -> _Conv:
    def convert(x: Any) -> Any:
        if not _is_sequence(x, decoding=decoding):
            raise _FieldError(f"expected an array, got {_describe(x)}")
        if len(x) > MAX_LIST_LEN:
            raise _TooLong(f"array of {len(x)} > {MAX_LIST_LEN}")
        values = [item(v) for v in x]
        return tuple(values) if decoding else values

    return convert


def _optional(inner: _Conv) -> _Conv:
    def convert(x: Any) -> Any:
        return None if x is None else inner(x)

    return convert


def _describe(x: Any) -> str:
    if isinstance(x, list | tuple | np.ndarray):
        return f"{type(x).__name__} of {len(x)}"
    return type(x).__name__


_SCALARS: dict[type, tuple[_Conv, _Conv]] = {
    int: (_dec_int, _enc_int),
    float: (_dec_float, _enc_float),
    bool: (_dec_bool, _enc_bool),
    str: (_dec_str, _enc_str),
}


def _dec_cell(x: Any) -> tuple[int, int]:
    """tuple[int, int] from the wire: the commonest field (cells), so checked inline."""
    if type(x) is list and len(x) == 2:
        a, b = x
        if type(a) is int and type(b) is int:
            return (a, b)
    return _GENERIC_CELL(x)  # raises the generic converter's error


def _dec_cells(x: Any) -> tuple[tuple[int, int], ...]:
    """tuple[tuple[int, int], ...] from the wire (obstacles, trails, paths)."""
    if type(x) is list and len(x) <= MAX_LIST_LEN:
        cells = []
        for c in x:
            if type(c) is not list or len(c) != 2:
                break
            a, b = c
            if type(a) is not int or type(b) is not int:
                break
            cells.append((a, b))
        else:
            return tuple(cells)
    return _GENERIC_CELLS(x)  # raises the generic converter's error


def _enc_cell(x: Any) -> Any:
    if type(x) is tuple and len(x) == 2 and type(x[0]) is int and type(x[1]) is int:
        return x  # msgpack packs a tuple as an array
    return _GENERIC_ENC_CELL(x)


def _enc_cells(x: Any) -> Any:
    if type(x) is tuple and len(x) <= MAX_LIST_LEN:
        for c in x:
            if (
                type(c) is not tuple
                or len(c) != 2
                or type(c[0]) is not int
                or type(c[1]) is not int
            ):
                break
        else:
            return x
    return _GENERIC_ENC_CELLS(x)


def _converter(hint: Any, *, decoding: bool) -> _Conv:
    """The converter for one field annotation; unsupported annotations fail at import."""
    if hint in _SCALARS:
        return _SCALARS[hint][0 if decoding else 1]
    if hint == _CELL:
        return _dec_cell if decoding else _enc_cell
    if hint == tuple[_CELL, ...]:
        return _dec_cells if decoding else _enc_cells
    if hint in MESSAGE_TYPES:
        return _nested(hint, decoding=decoding)
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (types.UnionType, typing.Union):
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1 and len(args) == 2:
            return _optional(_converter(rest[0], decoding=decoding))
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return _var_tuple(_converter(args[0], decoding=decoding), decoding=decoding)
        return _fixed_tuple(
            tuple(_converter(a, decoding=decoding) for a in args), decoding=decoding
        )
    raise TypeError(f"bus.codec cannot put {hint!r} on the wire; extend the codec first")


def _nested(cls: type, *, decoding: bool) -> _Conv:
    """A message inside a message (a Tick's move outcomes): the same map as on its own."""
    tag = cls.TAG  # type: ignore[attr-defined]

    def convert(x: Any) -> Any:
        if decoding:
            if type(x) is not dict or not all(type(k) is str for k in x) or x.get("t") != tag:
                raise _FieldError(f"expected a {tag} map, got {_describe(x)}")
            try:
                return _decode_body(x, None)
            except DecodeError as exc:
                raise _FieldError(f"{tag} inside: {exc}") from None
        if type(x) is not cls:
            raise _FieldError(f"expected {cls.__name__}, got {type(x).__name__}")
        try:
            return _encode_body(x)
        except EncodeError as exc:
            raise _FieldError(str(exc)) from None

    return convert


_CELL = tuple[int, int]
# What the fast cell decoders fall back on to name a wrong shape, with the generic message.
_GENERIC_CELL = _fixed_tuple((_dec_int, _dec_int), decoding=True)
_GENERIC_CELLS = _var_tuple(_GENERIC_CELL, decoding=True)
_GENERIC_ENC_CELL = _fixed_tuple((_enc_int, _enc_int), decoding=False)
_GENERIC_ENC_CELLS = _var_tuple(_GENERIC_ENC_CELL, decoding=False)


@dataclasses.dataclass(frozen=True, slots=True)
class _Field:
    name: str
    required: bool
    decode: _Conv
    encode: _Conv


@dataclasses.dataclass(frozen=True, slots=True)
class _Schema:
    cls: type
    fields: tuple[_Field, ...]


def _build_schema(cls: type) -> _Schema:
    hints = typing.get_type_hints(cls, vars(schemas))
    fields = []
    for f in dataclasses.fields(cls):
        if f.name in _RESERVED:
            raise TypeError(f"{cls.__name__}.{f.name}: field names t and v are reserved")
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        hint = hints[f.name]
        fields.append(
            _Field(
                name=f.name,
                required=required,
                decode=_converter(hint, decoding=True),
                encode=_converter(hint, decoding=False),
            )
        )
    return _Schema(cls=cls, fields=tuple(fields))


_SCHEMAS: dict[str, _Schema] = {tag: _build_schema(cls) for tag, cls in TAGS.items()}
_BY_TYPE: dict[type, tuple[str, _Schema]] = {
    cls: (cls.TAG, _SCHEMAS[cls.TAG])  # type: ignore[attr-defined]
    for cls in MESSAGE_TYPES
}


# --- encode / decode -------------------------------------------------------------------------


def encode(msg: Message, *, max_bytes: int = MAX_PAYLOAD_BYTES) -> bytes:
    """The wire bytes of `msg`. Raises EncodeError if it does not fit its schema or the cap."""
    entry = _BY_TYPE.get(type(msg))
    if entry is None:
        raise EncodeError(f"not a bus.schemas message: {type(msg).__name__}")
    body = _encode_body(msg)
    try:
        raw = msgpack.packb(body, use_bin_type=True)
    except (OverflowError, ValueError, TypeError) as exc:  # e.g. an int beyond 64 bits
        raise EncodeError(f"{type(msg).__name__}: {exc}") from None
    if len(raw) > max_bytes:
        raise EncodeError(f"{type(msg).__name__} is {len(raw)} bytes > cap {max_bytes}")
    return raw


def _encode_body(msg: Message) -> dict[str, Any]:
    tag, schema = _BY_TYPE[type(msg)]
    body: dict[str, Any] = {"t": tag, "v": SCHEMA_VERSION}
    for f in schema.fields:
        try:
            body[f.name] = f.encode(getattr(msg, f.name))
        except _FieldError as exc:
            raise EncodeError(f"{type(msg).__name__}.{f.name}: {exc}") from None
    return body


def decode(
    raw: bytes, *, expect_robot: int | None = None, max_bytes: int = MAX_PAYLOAD_BYTES
) -> Message:
    """The message in `raw`, or DecodeError (see the module docstring for the rules).

    `expect_robot`: the robot id named by the key the payload arrived on; a payload whose
    `robot` differs is rejected (``sender_mismatch``).
    """
    if not isinstance(raw, bytes | bytearray | memoryview):
        raise DecodeError(MALFORMED, f"payload is {type(raw).__name__}, not bytes")
    if len(raw) > max_bytes:
        raise DecodeError(OVERSIZE, f"{len(raw)} bytes > cap {max_bytes}")
    try:
        body = msgpack.unpackb(
            raw,
            raw=False,
            use_list=True,
            strict_map_key=True,
            max_str_len=max_bytes,
            max_bin_len=max_bytes,
            max_array_len=MAX_LIST_LEN,
            max_map_len=_MAX_MAP_LEN,
            max_ext_len=max_bytes,
        )
    except ValueError as exc:
        # msgpack reports array/map limits as ValueError("... exceeds max_..._len(...)")
        if "exceeds max_" in str(exc):
            raise DecodeError(OVERSIZE, str(exc)) from None
        raise DecodeError(MALFORMED, f"not one msgpack value: {exc}") from None
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise DecodeError(MALFORMED, f"not one msgpack value: {type(exc).__name__}") from None
    if type(body) is not dict:
        raise DecodeError(MALFORMED, f"top level is {type(body).__name__}, not a map")
    if not all(type(k) is str for k in body):
        raise DecodeError(MALFORMED, "map keys must be strings")
    return _decode_body(body, expect_robot)


def _decode_body(body: Mapping[str, Any], expect_robot: int | None) -> Message:
    tag = body.get("t")
    schema = _SCHEMAS.get(tag) if type(tag) is str else None
    if schema is None:
        raise DecodeError(UNKNOWN_TAG, f"tag {tag!r}")
    version = body.get("v")
    if type(version) is not int or version < 1:
        raise DecodeError(BAD_VERSION, f"{tag}: version {version!r}")
    kwargs: dict[str, Any] = {}
    for f in schema.fields:
        if f.name not in body:
            if f.required:
                raise DecodeError(MISSING_FIELD, f"{tag}.{f.name}")
            continue  # the dataclass default applies (an older sender)
        try:
            kwargs[f.name] = f.decode(body[f.name])
        except _TooLong as exc:
            raise DecodeError(OVERSIZE, f"{tag}.{f.name}: {exc}") from None
        except _FieldError as exc:
            raise DecodeError(WRONG_TYPE, f"{tag}.{f.name}: {exc}") from None
    msg = schema.cls(**kwargs)
    if expect_robot is not None and msg.robot != expect_robot:
        raise DecodeError(
            SENDER_MISMATCH, f"{tag} from robot {msg.robot} on robot {expect_robot}'s key"
        )
    return msg  # type: ignore[no-any-return]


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
