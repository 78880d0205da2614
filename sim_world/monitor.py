"""The team's global model (docs/design.md; what it believes: docs/security.md).

`GlobalModel` keeps the covered cells, each robot's trace and counters, and what the team can
still reach. The world is its only source for where robots are and what is covered: covered
cells, ends, makespan and the bound on path lengths come from the world's log (`world_moves`,
`world_positions`); the robots' Pose / GoalClaim / Status give their modes, counters, the path
length they measured (the paper's, along their waypoints, which only they know) and the trace
drawn in coverage.png. It is the model half of `sim_world.monitor_core.MonitorCore`, which owns
it, decides which messages reach it, and builds `result.json` around its `figures()` (the
simulator and the monitor process alike).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from agents.core.grid import Cell, RobotId
from bus.schemas import BACKTRACKING, YIELDING, GoalClaim, Message, Pose, Status
from sim_world.maps import reachable_mask

if TYPE_CHECKING:
    from sim_world.render import RobotTrace


@dataclass(slots=True)
class RobotRecord:
    start: Cell
    cell: Cell
    points: list[tuple[float, float]] = field(default_factory=list)
    dashed: list[tuple[int, int]] = field(default_factory=list)
    path_length: float = 0.0
    regions: int = 1
    backtracks: int = 0
    fallbacks: int = 0
    waits: int = 0
    yields: int = 0
    mode: str = ""
    finished: bool = False
    alive: bool = True
    last_move_tick: int = 0
    last_pose_tick: int = -1
    last_pose_at: float = 0.0  # the monitor's clock when that pose came
    claims: int = 0
    inc: int | None = None
    length_base: float = 0.0  # path of earlier incarnations (a restarted process starts at 0)
    length_now: float = 0.0
    world_length: float = 0.0  # the world's granted moves: their lengths, and how many
    world_moves: int = 0

    def length_bound(self) -> float:
        """The most a robot can have travelled for the moves the world granted it: a move is a
        step to a neighbour; a segment of a backtracking path is no longer than the cells it
        crosses, and a re-plan mid-segment (at most one per move) walks back to a cell centre,
        which adds at most sqrt 2 (docs/security.md)."""
        return self.world_length + math.sqrt(2.0) * self.world_moves


class GlobalModel:
    """Covered cells, sensed obstacles and one `RobotRecord` per robot of one run."""

    def __init__(self, free: np.ndarray, starts: dict[RobotId, Cell]) -> None:
        self.free = np.asarray(free, dtype=bool)
        self.covered = np.zeros(self.free.shape, dtype=bool)
        self.covered_count = 0  # cells of `covered`, kept as they are covered (no scan per tick)
        self.obstacle = np.zeros(self.free.shape, dtype=bool)  # as the robots sensed them
        self.robots: dict[RobotId, RobotRecord] = {}
        self.starts = dict(starts)
        # the world's log is complete for every robot's moves (a restarted monitor, or a gap
        # given up, starts mid-run: the path lengths cannot be bounded then)
        self.full_log = True
        for robot, cell in sorted(starts.items()):
            self.add_robot(robot, cell)

    def add_robot(self, robot: RobotId, start: Cell) -> RobotRecord:
        rec = self.robots.get(robot)
        if rec is None:
            rec = self.robots[robot] = RobotRecord(start=start, cell=start)
            rec.points.append((float(start[0]), float(start[1])))
            self.starts.setdefault(robot, start)
            self.cover(start)
        return rec

    def cover(self, cell: Cell) -> None:
        """A cell a robot entered, as the world's log tells."""
        r, c = cell
        if 0 <= r < self.covered.shape[0] and 0 <= c < self.covered.shape[1]:
            if not self.covered[r, c]:
                self.covered[r, c] = True
                self.covered_count += 1

    def world_move(self, tick: int, robot: RobotId, src: Cell, dst: Cell) -> None:
        """A move the world granted in tick `tick`: the cell is covered, the robot moved."""
        rec = self.robots.get(robot)
        if rec is None:
            rec = self.add_robot(robot, self.starts.get(robot, src))
        self.cover(dst)
        rec.cell = dst
        rec.world_length += math.hypot(dst[0] - src[0], dst[1] - src[1])
        rec.world_moves += 1
        # as a pose would tell it: the tick after the move is the first one it stands there
        rec.last_move_tick = max(rec.last_move_tick, tick + 1)

    def world_positions(self, positions: dict[RobotId, Cell]) -> None:
        """Where the world has every robot after a tick (a robot first heard of here starts
        where it stands, unless the world's info said otherwise)."""
        for robot, cell in positions.items():
            rec = self.robots.get(robot)
            if rec is None:
                self.add_robot(robot, self.starts.get(robot, cell))
            else:
                rec.cell = cell

    def apply(self, msg: Message) -> None:
        """A robot's Pose, Status or GoalClaim (the core has checked that it is current and
        that the world knows the robot)."""
        if msg.robot not in self.robots:
            return
        if isinstance(msg, Pose):
            self._on_pose(msg)
        elif isinstance(msg, Status):
            rec = self.robots[msg.robot]
            self._add_length(rec, msg.inc, msg.path_length)
            rec.regions, rec.backtracks, rec.fallbacks = msg.regions, msg.backtracks, msg.fallbacks
            rec.waits, rec.yields = msg.waits, msg.yields
            rec.mode, rec.finished = msg.mode, msg.finished
        elif isinstance(msg, GoalClaim) and msg.goal is not None:
            self.robots[msg.robot].claims += 1

    @staticmethod
    def _add_length(rec: RobotRecord, inc: int, length: float) -> None:
        """Path lengths are cumulative per process; a restarted robot starts again from 0."""
        if rec.inc is not None and inc != rec.inc:
            if inc < rec.inc:
                return  # a stale message of an earlier incarnation
            if length < rec.length_now:  # a new process, not a rejoin of the same one
                rec.length_base += rec.length_now
                rec.length_now = 0.0
        rec.inc = inc
        rec.length_now = max(rec.length_now, length)
        rec.path_length = rec.length_base + rec.length_now

    def _on_pose(self, msg: Pose) -> None:
        rec = self.robots[msg.robot]
        newer_process = rec.inc is not None and msg.inc > rec.inc
        if msg.tick <= rec.last_pose_tick and not newer_process:
            return
        rec.last_pose_tick = msg.tick
        for r, c in msg.obstacles:
            if 0 <= r < self.obstacle.shape[0] and 0 <= c < self.obstacle.shape[1]:
                self.obstacle[r, c] = True
        point = msg.point if msg.point is not None else (float(msg.cell[0]), float(msg.cell[1]))
        if point != rec.points[-1]:
            rec.points.append(point)
            if msg.mode in (BACKTRACKING, YIELDING):
                i = len(rec.points) - 2
                if rec.dashed and rec.dashed[-1][1] == i:
                    rec.dashed[-1] = (rec.dashed[-1][0], i + 1)
                else:
                    rec.dashed.append((i, i + 1))
        rec.mode = msg.mode
        self._add_length(rec, msg.inc, msg.path_length)

    # -- results --------------------------------------------------------------------------

    def reachable(self) -> np.ndarray:
        """The free cells the team can cover: 4-connected to a start; once robots have died,
        to a survivor's cell, with the dead robots' bodies as obstacles."""
        if all(rec.alive for rec in self.robots.values()):
            return reachable_mask(self.free, [rec.start for rec in self.robots.values()])
        floor = self.free.copy()
        live = {rec.cell for rec in self.robots.values() if rec.alive}
        for rec in self.robots.values():
            if not rec.alive and rec.cell not in live:  # (a stale cell of the dead one is not)
                floor[rec.cell] = False
        return reachable_mask(floor, [c for c in live if floor[c]])

    def merge_model(self, covered: np.ndarray, obstacle: np.ndarray) -> None:
        """A restarted monitor takes in what the robots know."""
        self.covered |= covered & self.free
        self.covered_count = int(self.covered.sum())
        self.obstacle |= obstacle

    def path_length(self, rec: RobotRecord) -> float:
        """The robot's own measure, believed up to what the world's moves allow."""
        if not self.full_log:
            return rec.path_length
        return min(rec.path_length, rec.length_bound())

    @property
    def makespan(self) -> int:
        return max((rec.last_move_tick for rec in self.robots.values()), default=0)

    def traces(self) -> list[RobotTrace]:
        from sim_world.render import RobotTrace  # matplotlib only when a picture is wanted

        return [
            RobotTrace(
                robot=robot,
                points=list(rec.points),
                backtrack_segments=list(rec.dashed),
                start=rec.start,
                end=rec.cell,
                alive=rec.alive,
            )
            for robot, rec in sorted(self.robots.items())
        ]

    def figures(self, **extra: object) -> dict:
        """result.json's figures of the model (coverage, lengths, robots), then `extra`."""
        reachable = self.reachable()
        reachable_cells = int(reachable.sum())
        covered_cells = int((self.covered & reachable).sum())
        n = len(self.robots)
        lengths = {r: self.path_length(rec) for r, rec in self.robots.items()}
        total = sum(lengths.values())
        lower_bound = max(reachable_cells - n, 1)
        if not reachable_cells and self.robots:
            # nobody left to cover anything: report what was done
            reachable = reachable_mask(self.free, [rec.start for rec in self.robots.values()])
            reachable_cells = int(reachable.sum())
            covered_cells = int((self.covered & reachable).sum())
            lower_bound = max(reachable_cells - n, 1)
        return {
            "coverage": round(covered_cells / reachable_cells, 6) if reachable_cells else 1.0,
            "reachable_cells": reachable_cells,
            "covered_cells": covered_cells,
            "unreachable_cells": int((self.free & ~reachable).sum()),
            "total_path_length": round(total, 4),
            "lower_bound": lower_bound,
            "overlap": round(total / lower_bound, 4),
            "makespan": self.makespan,
            "robots": [
                {
                    "id": robot,
                    "start": list(rec.start),
                    "end": list(rec.cell),
                    "path_length": round(lengths[robot], 4),
                    "world_path_length": round(rec.world_length, 4),
                    "world_moves": rec.world_moves,
                    "regions": rec.regions,
                    "backtracks": rec.backtracks,
                    "fallbacks": rec.fallbacks,
                    "waits": rec.waits,
                    "yields": rec.yields,
                    "alive": rec.alive,
                    "finished": rec.finished,
                }
                for robot, rec in sorted(self.robots.items())
            ],
            **extra,
        }
