"""Every message of the system: frozen, keyword-only msgspec Structs and one `Message` union.

Plain data only (ints, floats, str, bools, tuples of cells); no bytes and no keys here. The codec
(`bus.codec`) is the only module that turns these into bytes: each Struct is one msgpack map,
tagged by its `TAG` in the key `t` (README, "Wire contract"). Evolve a schema by adding fields
with defaults; never rename a `TAG`; a new meaning is a new message.

Every message names its sender's robot id in `robot` (0 for the world and the monitor), a
per-sender increasing `seq` and the sender's incarnation `inc` (bumped when a process restarts),
so receivers drop stale and duplicate messages idempotently.
"""

from __future__ import annotations

import sys
import typing
from typing import Annotated, Any, ClassVar

import msgspec

Cell = tuple[int, int]
WORLD_ID = 0  # sender id of world and monitor messages
SCHEMA_VERSION = 1  # the wire's `v`; versions only ever add fields with defaults
# A float that is finite: NaN and the infinities fail both bounds when decoded.
Finite = Annotated[float, msgspec.Meta(ge=-sys.float_info.max, le=sys.float_info.max)]

# Robot modes, as published in Pose.mode.
SWEEPING = "sweeping"  # boustrophedon motion (Alg. 2)
BACKTRACKING = "backtracking"  # following a Theta* path to a claimed goal
YIELDING = "yielding"  # stepping out of a higher-priority robot's way
IDLE = "idle"  # no candidate; waits while anyone works (Alg. 3, step 3.2 i)
DONE = "done"  # the team has finished (Alg. 3, step 3.2 ii)
MODES = (SWEEPING, BACKTRACKING, YIELDING, IDLE, DONE)

_REGISTRY: list[type[MessageBase]] = []  # every message class, in definition order


class MessageBase(msgspec.Struct, frozen=True, kw_only=True, gc=False, tag_field="t"):
    """What every message carries; a subclass names its `tag` (its `TAG`, the wire's `t`).

    `v` is the schema version, on the wire right after `t`; decoding sets it to
    SCHEMA_VERSION whatever version the sender wrote (README, "Wire contract": Versioning).
    The world's messages give `robot` the default WORLD_ID; it keeps its place on the wire.
    gc=False: a message holds immutable values only, so it cannot be part of a reference cycle.
    """

    TAG: ClassVar[str]
    v: int = SCHEMA_VERSION
    robot: int
    seq: int
    inc: int = 0

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        _REGISTRY.append(cls)


class Pose(MessageBase, tag="pose", kw_only=True):
    """Robot `robot` is at `cell` at tick `tick` (its position joins M, Eq. 1).

    `obstacles` are the obstacle cells it sensed around `cell`; `trail` repeats its last few
    cells so a peer that lost a pose still marks them covered. `point` is the exact position
    (row, col) when it is between cell centres on a backtracking segment.
    """

    tick: int
    cell: Cell
    heading: Finite = 0.0
    mode: str = SWEEPING
    goal: Cell | None = None
    obstacles: tuple[Cell, ...] = ()
    trail: tuple[Cell, ...] = ()
    point: tuple[Finite, Finite] | None = None  # exact position on a backtracking segment
    path_length: Finite = 0.0
    settled: bool = False  # idle, and no candidate is left in what it knows now


class GoalClaim(MessageBase, tag="claim", kw_only=True):
    """Robot `robot` will cover from `goal` (None: it releases its claim); lowest id wins a tie.

    `path` is the backtracking path's waypoints, start .. goal (paper section 3.1).
    """

    tick: int
    goal: Cell | None
    path: tuple[Cell, ...] = ()


class Reserve(MessageBase, tag="reserve", kw_only=True):
    """Robot `robot`, now at `cell`, proposes to enter `next` at tick `tick` (None: it stays).

    `goal` repeats its current claim and `ahead` the next cells of its path, so that one message
    per robot and tick is enough to resolve every conflict of that tick. It also repeats what its
    Pose of the tick says to the other robots (`obstacles`, `trail`, `settled`): in lockstep a
    robot decides on its peers' reservations alone.
    """

    tick: int
    cell: Cell
    next: Cell | None
    goal: Cell | None = None
    mode: str = SWEEPING
    ahead: tuple[Cell, ...] = ()
    goal_cost: Finite = 0.0  # its bid for `goal`: the "improved" strategy's path length, else 0
    obstacles: tuple[Cell, ...] = ()  # as in its Pose of this tick
    trail: tuple[Cell, ...] = ()
    settled: bool = False


class Status(MessageBase, tag="status", kw_only=True):
    """Robot `robot`'s progress counters (for the monitor; brains ignore it)."""

    tick: int
    mode: str
    cell: Cell
    path_length: Finite
    regions: int
    backtracks: int
    fallbacks: int = 0
    waits: int = 0
    yields: int = 0
    finished: bool = False


# What the world tells of one robot in a near-exchange tick: [robot, row, col, mode, goal_row,
# goal_col, settled], its cell now, the mode (an index into MODES), claim (-1, -1: none) and
# settledness of its reservation of the last tick, as the world settled it.
TeamEntry = tuple[int, int, int, int, int, int, int]


class Tick(MessageBase, tag="tick", kw_only=True):
    """The world's clock in lockstep mode: tick `tick` starts; `robots` take part in it.

    `moved` tells the outcome of tick `tick - 1`, as the world settled it from the robots'
    reservations: one `MoveReply` per robot whose `Reserve` came in time (a robot missing from
    it was not moved).
    """

    robot: int = WORLD_ID
    tick: int
    robots: tuple[int, ...]
    moved: tuple[MoveReply, ...] = ()
    # The near exchange (`zone` > 0: zones of that many cells; 0: every robot hears everyone).
    # `team`: one TeamEntry per robot of `robots`, for the robots out of each other's reach.
    team: tuple[TeamEntry, ...] = ()
    zone: int = 0


class SenseRequest(MessageBase, tag="sense", kw_only=True):
    """Robot `robot` asks the world what surrounds it.

    `start` is where the robot says it stands when it first joins; the world places its body
    there (or answers with an error). A robot the world already knows keeps its position.
    """

    start: Cell | None = None
    tick: int = -1  # the last tick the robot saw (a restarted world continues the clock from it)


class SenseReply(MessageBase, tag="sensed", kw_only=True):
    """Where the world has robot `robot` and which of its 8 neighbours are obstacles.

    `occupied` lists neighbour cells where some robot's body is (alive or not); `shape` is the
    workspace's bounding box (the floor is closed; outside it is wall).
    """

    cell: Cell
    obstacles: tuple[Cell, ...]
    occupied: tuple[Cell, ...] = ()
    shape: tuple[int, int]
    tick: int = 0
    error: str = ""  # non-empty: the world refused to place the robot (why, in one line)


class MoveRequest(MessageBase, tag="move", kw_only=True):
    """Robot `robot` moves from `src` to `dst` in tick `tick` (dst None: it stays this tick)."""

    tick: int
    src: Cell
    dst: Cell | None


class MoveReply(MessageBase, tag="moved", kw_only=True):
    """The world's answer: where robot `robot` now is, and what it senses there."""

    tick: int
    granted: bool
    cell: Cell
    reason: str = ""
    obstacles: tuple[Cell, ...] = ()
    occupied: tuple[Cell, ...] = ()


class WorldInfo(MessageBase, tag="world", kw_only=True):
    """What the world says about itself (not the map: robots never learn the map)."""

    robot: int = WORLD_ID
    map_name: str
    map_source: str
    shape: tuple[int, int]
    mode: str
    tick: int
    robots: tuple[int, ...]
    expected_robots: int = 0
    starts: tuple[tuple[int, int, int], ...] = ()  # (robot, row, col) where each robot joined


class WorldLog(MessageBase, tag="worldlog", kw_only=True):
    """The moves the world applied (and refused) in tick `tick`, for the monitor's events.

    Each move is (robot, src_row, src_col, dst_row, dst_col); `refusals` counts all so far.
    """

    robot: int = WORLD_ID
    tick: int
    moves: tuple[tuple[int, int, int, int, int], ...] = ()
    refused: tuple[tuple[int, int, int, int, int], ...] = ()
    reasons: tuple[str, ...] = ()  # one per refused move
    refusals: int = 0
    positions: tuple[tuple[int, int, int], ...] = ()  # (robot, row, col) after the tick
    elapsed_s: Finite = 0.0  # seconds since tick 0 (lockstep) or since the world started (free)


class RunResult(MessageBase, tag="result", kw_only=True):
    """The monitor's verdict, published once the run is over."""

    robot: int = WORLD_ID
    coverage: Finite
    complete: bool
    finished: bool
    reason: str
    out: str = ""


class LogRequest(MessageBase, tag="logreq", kw_only=True):
    """Someone (the monitor, id 0) missed tick `tick`'s `worldlog`: the world sends it again."""

    robot: int = WORLD_ID
    tick: int


class ModelRequest(MessageBase, tag="modelreq", kw_only=True):
    """Robot `robot` asks for the rows [row_from, row_to) of someone's model M."""

    row_from: int = 0
    row_to: int = 0


class ModelSnapshot(MessageBase, tag="model", kw_only=True):
    """Rows [row_from, row_to) of a model M, run-length encoded row-major (see bus.snapshot).

    `covered` and `obstacles` are run lengths alternating absent/present, starting with absent.
    """

    shape: tuple[int, int]
    row_from: int
    row_to: int
    covered: tuple[int, ...] = ()
    obstacles: tuple[int, ...] = ()


MESSAGE_TYPES: tuple[type[MessageBase], ...] = tuple(_REGISTRY)
for _cls in MESSAGE_TYPES:
    _cls.TAG = _cls.__struct_config__.tag  # msgspec knows it only once the class is made
del _cls
# The union the codec decodes into, derived from the classes above so that it cannot drift.
Message = typing.Union[MESSAGE_TYPES]  # type: ignore[valid-type]  # noqa: UP007
TAGS: dict[str, type[MessageBase]] = {cls.TAG: cls for cls in MESSAGE_TYPES}


def message_fields(cls: type[MessageBase]) -> tuple[msgspec.structs.FieldInfo, ...]:
    """The fields of message class `cls` in wire order, without the version `v`."""
    return tuple(f for f in msgspec.structs.fields(cls) if f.name != "v")
