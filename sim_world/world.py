"""The ground truth: the map and every robot's physical position (docs/design.md section 1).

The world never decides for a robot. It answers sensor queries (the 8 neighbours of the asking
robot's cell) and refuses impossible moves: not to a neighbour cell, out of bounds, into an
obstacle, squeezing between two obstacles, into a cell another robot occupies, or into a cell
another robot already entered this tick. Every refusal is counted: a correct team has none.

Used as is by the in-process simulator and by the world process.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from agents.core.grid import NEIGHBOUR_OFFSETS, Cell, RobotId


@dataclass(frozen=True, slots=True)
class MoveOutcome:
    granted: bool
    cell: Cell
    reason: str = ""


def _wall_masks(free: np.ndarray) -> bytes:
    """Per cell, bit k set when its neighbour s_(k+1) is not free floor (outside: wall)."""
    rows, cols = free.shape
    padded = np.pad(free, 1, constant_values=False)
    mask = np.zeros((rows, cols), dtype=np.uint8)
    for k, (dr, dc) in enumerate(NEIGHBOUR_OFFSETS):
        blocked = ~padded[1 + dr : 1 + dr + rows, 1 + dc : 1 + dc + cols]
        mask |= blocked.astype(np.uint8) << k
    return mask.tobytes()


# mask -> the offsets of its set bits, in s1..s8 order
_BLOCKED: tuple[tuple[tuple[int, int], ...], ...] = tuple(
    tuple(off for k, off in enumerate(NEIGHBOUR_OFFSETS) if m >> k & 1) for m in range(256)
)


class World:
    """Map + positions. In lockstep mode, moves of one tick are checked against the positions at
    the start of the tick (`end_tick` commits them); in free mode (`lockstep=False`) at once."""

    def __init__(
        self, free: np.ndarray, starts: dict[RobotId, Cell], *, lockstep: bool = True
    ) -> None:
        self.free = np.asarray(free, dtype=bool)
        self.shape = (int(self.free.shape[0]), int(self.free.shape[1]))
        self._cols = self.shape[1]
        self._floor = np.ascontiguousarray(self.free, dtype=np.uint8).tobytes()  # per-cell reads
        self._walls = _wall_masks(self.free)
        self.lockstep = lockstep
        self.positions: dict[RobotId, Cell] = {}  # change it by place and move only
        self._at: dict[Cell, RobotId] = {}  # positions, the other way round
        self._tick_start: dict[RobotId, Cell] = {}
        self._start_at: dict[Cell, RobotId] = {}
        self._entered: dict[Cell, RobotId] = {}
        self.refusals: Counter[str] = Counter()
        self.moves = 0
        for robot, cell in starts.items():
            self.place(robot, cell)
        self._tick_start = dict(self.positions)
        self._start_at = dict(self._at)  # _tick_start, the other way round

    def is_free(self, cell: Cell) -> bool:
        r, c = cell
        cols = self._cols
        return 0 <= r < self.shape[0] and 0 <= c < cols and self._floor[r * cols + c] == 1

    def place(self, robot: RobotId, cell: Cell) -> None:
        """Put a robot's body on the floor (start, restart); raises ValueError if impossible."""
        if not self.is_free(cell):
            raise ValueError(f"robot {robot}: start {cell} is not a free cell of the map")
        other = self.robot_at(cell)
        if other is not None and other != robot:
            raise ValueError(f"robot {robot}: start {cell} is occupied by robot {other}")
        self._put(robot, cell)

    def _put(self, robot: RobotId, cell: Cell) -> None:
        old = self.positions.get(robot)
        if old is not None and self._at.get(old) == robot:
            del self._at[old]
        self.positions[robot] = cell
        self._at[cell] = robot

    def robot_at(self, cell: Cell) -> RobotId | None:
        return self._at.get(cell)

    def sense(self, robot: RobotId) -> tuple[Cell, tuple[Cell, ...], tuple[Cell, ...]]:
        """(cell, obstacle neighbours, neighbours with a robot body) of `robot`, s1..s8 order."""
        cell = self.positions[robot]
        r, c = cell
        walls = _BLOCKED[self._walls[r * self._cols + c]]
        obstacles = tuple([(r + dr, c + dc) for dr, dc in walls])
        bodies = self._at
        if len(bodies) > 1:
            around = [(r + dr, c + dc) for dr, dc in NEIGHBOUR_OFFSETS]
            occupied = tuple([n for n in around if n in bodies])
        else:
            occupied = ()
        return cell, obstacles, occupied

    def move(self, robot: RobotId, dst: Cell | None) -> MoveOutcome:
        """Validate and apply one move (dst None or the robot's own cell: stay)."""
        src = self.positions[robot]
        if dst is None or dst == src:
            return MoveOutcome(True, src)
        reason = self._refusal(robot, src, dst)
        if reason:
            self.refusals[reason] += 1
            return MoveOutcome(False, src, reason)
        self._put(robot, dst)
        self._entered[dst] = robot
        self.moves += 1
        return MoveOutcome(True, dst)

    def _refusal(self, robot: RobotId, src: Cell, dst: Cell) -> str:
        dr, dc = dst[0] - src[0], dst[1] - src[1]
        if max(abs(dr), abs(dc)) != 1:
            return "not_adjacent"
        if not (0 <= dst[0] < self.shape[0] and 0 <= dst[1] < self.shape[1]):
            return "out_of_bounds"
        if self._floor[dst[0] * self._cols + dst[1]] != 1:
            return "obstacle"
        if (
            dr
            and dc
            and not (self.is_free((src[0] + dr, src[1])) or self.is_free((src[0], src[1] + dc)))
        ):
            return "squeeze"
        occupant_now = self.robot_at(dst)
        if occupant_now is not None and occupant_now != robot:
            return "occupied"
        if self.lockstep:
            holder = self._start_at.get(dst)  # one body per cell
            holder = None if holder == robot else holder
            if holder is not None:
                return (
                    "swap"
                    if self._tick_start.get(robot) == src and self.positions.get(holder) == src
                    else "occupied"
                )
            if self._entered.get(dst, robot) != robot:
                return "taken"
        return ""

    def end_tick(self) -> None:
        self._tick_start = dict(self.positions)
        self._start_at = dict(self._at)  # _tick_start, the other way round
        self._entered.clear()

    @property
    def collisions(self) -> int:
        return sum(self.refusals.values())
