"""Every message of the system: frozen, keyword-only dataclasses and one `Message` union.

Plain data only (ints, floats, str, bools, tuples of cells); no bytes and no keys here. The codec
(`bus.codec`) is the only module that turns these into bytes. Evolve a schema by adding fields
with defaults; never rename a `TAG`; a new meaning is a new message.

Every message names its sender's robot id in `robot` (0 for the world and the monitor), a
per-sender increasing `seq` and the sender's incarnation `inc` (bumped when a process restarts),
so receivers drop stale and duplicate messages idempotently.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

Cell = tuple[int, int]
WORLD_ID = 0  # sender id of world and monitor messages

# Robot modes, as published in Pose.mode.
SWEEPING = "sweeping"  # boustrophedon motion (Alg. 2)
BACKTRACKING = "backtracking"  # following a Theta* path to a claimed goal
YIELDING = "yielding"  # stepping out of a higher-priority robot's way
IDLE = "idle"  # no candidate; waits while anyone works (Alg. 3, step 3.2 i)
DONE = "done"  # the team has finished (Alg. 3, step 3.2 ii)
MODES = (SWEEPING, BACKTRACKING, YIELDING, IDLE, DONE)


@dataclass(frozen=True, slots=True, kw_only=True)
class Pose:
    """Robot `robot` is at `cell` at tick `tick` (its position joins M, Eq. 1).

    `obstacles` are the obstacle cells it sensed around `cell`; `trail` repeats its last few
    cells so a peer that lost a pose still marks them covered. `point` is the exact position
    (row, col) when it is between cell centres on a backtracking segment.
    """

    TAG: ClassVar[str] = "pose"
    robot: int
    seq: int
    inc: int = 0
    tick: int
    cell: Cell
    heading: float = 0.0
    mode: str = SWEEPING
    goal: Cell | None = None
    obstacles: tuple[Cell, ...] = ()
    trail: tuple[Cell, ...] = ()
    point: tuple[float, float] | None = None  # exact position on a backtracking segment
    path_length: float = 0.0
    settled: bool = False  # idle, and no candidate is left in what it knows now


@dataclass(frozen=True, slots=True, kw_only=True)
class GoalClaim:
    """Robot `robot` will cover from `goal` (None: it releases its claim); lowest id wins a tie.

    `path` is the backtracking path's waypoints, start .. goal (paper section 3.1).
    """

    TAG: ClassVar[str] = "claim"
    robot: int
    seq: int
    inc: int = 0
    tick: int
    goal: Cell | None
    path: tuple[Cell, ...] = ()


@dataclass(frozen=True, slots=True, kw_only=True)
class Reserve:
    """Robot `robot`, now at `cell`, proposes to enter `next` at tick `tick` (None: it stays).

    `goal` repeats its current claim and `ahead` the next cells of its path, so that one message
    per robot and tick is enough to resolve every conflict of that tick. It also repeats what its
    Pose of the tick says to the other robots (`obstacles`, `trail`, `settled`): in lockstep a
    robot decides on its peers' reservations alone.
    """

    TAG: ClassVar[str] = "reserve"
    robot: int
    seq: int
    inc: int = 0
    tick: int
    cell: Cell
    next: Cell | None
    goal: Cell | None = None
    mode: str = SWEEPING
    ahead: tuple[Cell, ...] = ()
    goal_cost: float = 0.0  # its bid for `goal`: the "improved" strategy's path length, else 0
    obstacles: tuple[Cell, ...] = ()  # as in its Pose of this tick
    trail: tuple[Cell, ...] = ()
    settled: bool = False


@dataclass(frozen=True, slots=True, kw_only=True)
class Status:
    """Robot `robot`'s progress counters (for the monitor; brains ignore it)."""

    TAG: ClassVar[str] = "status"
    robot: int
    seq: int
    inc: int = 0
    tick: int
    mode: str
    cell: Cell
    path_length: float
    regions: int
    backtracks: int
    fallbacks: int = 0
    waits: int = 0
    yields: int = 0
    finished: bool = False


@dataclass(frozen=True, slots=True, kw_only=True)
class Tick:
    """The world's clock in lockstep mode: tick `tick` starts; `robots` take part in it.

    `moved` tells the outcome of tick `tick - 1`, as the world settled it from the robots'
    reservations: one `MoveReply` per robot whose `Reserve` came in time (a robot missing from
    it was not moved).
    """

    TAG: ClassVar[str] = "tick"
    robot: int = WORLD_ID
    seq: int
    inc: int = 0
    tick: int
    robots: tuple[int, ...]
    moved: tuple[MoveReply, ...] = ()


@dataclass(frozen=True, slots=True, kw_only=True)
class SenseRequest:
    """Robot `robot` asks the world what surrounds it.

    `start` is where the robot says it stands when it first joins; the world places its body
    there (or answers with an error). A robot the world already knows keeps its position.
    """

    TAG: ClassVar[str] = "sense"
    robot: int
    seq: int
    inc: int = 0
    start: Cell | None = None
    tick: int = -1  # the last tick the robot saw (a restarted world continues the clock from it)


@dataclass(frozen=True, slots=True, kw_only=True)
class SenseReply:
    """Where the world has robot `robot` and which of its 8 neighbours are obstacles.

    `occupied` lists neighbour cells where some robot's body is (alive or not); `shape` is the
    workspace's bounding box (the floor is closed; outside it is wall).
    """

    TAG: ClassVar[str] = "sensed"
    robot: int
    seq: int
    inc: int = 0
    cell: Cell
    obstacles: tuple[Cell, ...]
    occupied: tuple[Cell, ...] = ()
    shape: tuple[int, int]
    tick: int = 0
    error: str = ""  # non-empty: the world refused to place the robot (why, in one line)


@dataclass(frozen=True, slots=True, kw_only=True)
class MoveRequest:
    """Robot `robot` moves from `src` to `dst` in tick `tick` (dst None: it stays this tick)."""

    TAG: ClassVar[str] = "move"
    robot: int
    seq: int
    inc: int = 0
    tick: int
    src: Cell
    dst: Cell | None


@dataclass(frozen=True, slots=True, kw_only=True)
class MoveReply:
    """The world's answer: where robot `robot` now is, and what it senses there."""

    TAG: ClassVar[str] = "moved"
    robot: int
    seq: int
    inc: int = 0
    tick: int
    granted: bool
    cell: Cell
    reason: str = ""
    obstacles: tuple[Cell, ...] = ()
    occupied: tuple[Cell, ...] = ()


@dataclass(frozen=True, slots=True, kw_only=True)
class WorldInfo:
    """What the world says about itself (not the map: robots never learn the map)."""

    TAG: ClassVar[str] = "world"
    robot: int = WORLD_ID
    seq: int
    inc: int = 0
    map_name: str
    map_source: str
    shape: tuple[int, int]
    mode: str
    tick: int
    robots: tuple[int, ...]
    expected_robots: int = 0
    starts: tuple[tuple[int, int, int], ...] = ()  # (robot, row, col) where each robot joined


@dataclass(frozen=True, slots=True, kw_only=True)
class WorldLog:
    """The moves the world applied (and refused) in tick `tick`, for the monitor's events.

    Each move is (robot, src_row, src_col, dst_row, dst_col); `refusals` counts all so far.
    """

    TAG: ClassVar[str] = "worldlog"
    robot: int = WORLD_ID
    seq: int
    inc: int = 0
    tick: int
    moves: tuple[tuple[int, int, int, int, int], ...] = ()
    refused: tuple[tuple[int, int, int, int, int], ...] = ()
    reasons: tuple[str, ...] = ()  # one per refused move
    refusals: int = 0
    positions: tuple[tuple[int, int, int], ...] = ()  # (robot, row, col) after the tick
    elapsed_s: float = 0.0  # seconds since tick 0 (lockstep) or since the world started (free)


@dataclass(frozen=True, slots=True, kw_only=True)
class RunResult:
    """The monitor's verdict, published once the run is over."""

    TAG: ClassVar[str] = "result"
    robot: int = WORLD_ID
    seq: int
    inc: int = 0
    coverage: float
    complete: bool
    finished: bool
    reason: str
    out: str = ""


@dataclass(frozen=True, slots=True, kw_only=True)
class LogRequest:
    """Someone (the monitor, id 0) missed tick `tick`'s `worldlog`: the world sends it again."""

    TAG: ClassVar[str] = "logreq"
    robot: int = WORLD_ID
    seq: int
    inc: int = 0
    tick: int


@dataclass(frozen=True, slots=True, kw_only=True)
class ModelRequest:
    """Robot `robot` asks for the rows [row_from, row_to) of someone's model M."""

    TAG: ClassVar[str] = "modelreq"
    robot: int
    seq: int
    inc: int = 0
    row_from: int = 0
    row_to: int = 0


@dataclass(frozen=True, slots=True, kw_only=True)
class ModelSnapshot:
    """Rows [row_from, row_to) of a model M, run-length encoded row-major (see bus.snapshot).

    `covered` and `obstacles` are run lengths alternating absent/present, starting with absent.
    """

    TAG: ClassVar[str] = "model"
    robot: int
    seq: int
    inc: int = 0
    shape: tuple[int, int]
    row_from: int
    row_to: int
    covered: tuple[int, ...] = ()
    obstacles: tuple[int, ...] = ()


Message = (
    Pose
    | GoalClaim
    | Reserve
    | Status
    | Tick
    | SenseRequest
    | SenseReply
    | MoveRequest
    | MoveReply
    | WorldInfo
    | WorldLog
    | RunResult
    | ModelRequest
    | ModelSnapshot
)
MESSAGE_TYPES: tuple[type, ...] = (
    Pose,
    GoalClaim,
    Reserve,
    Status,
    Tick,
    SenseRequest,
    SenseReply,
    MoveRequest,
    MoveReply,
    WorldInfo,
    WorldLog,
    LogRequest,
    RunResult,
    ModelRequest,
    ModelSnapshot,
)
TAGS: dict[str, type] = {t.TAG: t for t in MESSAGE_TYPES}  # type: ignore[attr-defined]
