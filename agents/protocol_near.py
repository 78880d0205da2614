"""A lockstep robot's side of the near exchange (`--exchange near`, docs/wire.md).

The tick names every robot's cell (`Tick.team`), so every robot computes the same reach
(`bus.zones`): it waits for, and settles on, the reservations of the robots in its reach only
(`agents.settle_near`), and ignores any other reservation it hears (it listens to a few more
zones than its reach, so that no reservation of the next tick comes before its subscription).
What the robots out of reach did comes once per tick from the world: their cell, mode, claim
and settledness in `Tick.team`, what they sensed in `Tick.moved`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from agents.core.grid import KERNEL_CELLS, Cell, RobotId
from agents.planner import PeerState
from agents.settle_near import is_fresh_claim, settle_near
from bus.schemas import MODES, SWEEPING, Reserve, Tick
from bus.zones import Zone, listen_zones

if TYPE_CHECKING:
    from agents.planner import Planner


_NO = PeerState(cell=(-1, -1))
_FLAT_LEARN = KERNEL_CELLS  # from this many far peers on, M learns them in the kernel
_NO_ENTRY = np.empty(0, dtype=np.int64)  # no entries for the kernel to leave out


class TeamTable:
    """A tick's team as the robots take it in: per entry (robot, cell, mode, claim, settled);
    per robot its cell and what it sensed there (from its last entry, should a hostile tick
    name it twice) and its first entry; the team, and who stands in which zone. A pure
    function of the tick, made once per tick and process (`team_table`): in one process every
    robot takes in the same tick, and none of them changes it."""

    __slots__ = ("rows", "positions", "first", "by_zone", "pending", "robots", "unique", "_flat")

    def __init__(self, tick: Tick, size: int) -> None:
        sensed = {m.robot: m.obstacles for m in tick.moved}
        rows = []
        pending: dict[RobotId, tuple[Cell, tuple[Cell, ...]]] = {}
        positions: dict[RobotId, Cell] = {}
        first: dict[RobotId, tuple[int, ...]] = {}
        for entry in tick.team:
            r, row, col, mode, goal_row, goal_col, settled = entry
            cell = positions[r] = (row, col)
            first.setdefault(r, entry)
            rows.append(
                (
                    r,
                    cell,
                    MODES[mode] if 0 <= mode < len(MODES) else SWEEPING,
                    (goal_row, goal_col) if goal_row >= 0 and goal_col >= 0 else None,
                    bool(settled),
                )
            )
            pending[r] = (cell, sensed.get(r, ()))
        by_zone: dict[Zone, list[RobotId]] = {}
        for r, (row, col) in positions.items():
            by_zone.setdefault((row // size, col // size), []).append(r)
        self.rows = rows
        self.pending = pending
        self.robots = frozenset(positions)
        self.unique = len(rows) == len(positions)  # no robot named twice
        self.positions = positions
        self.first = first
        self.by_zone = by_zone
        self._flat: tuple[dict[RobotId, int], np.ndarray, np.ndarray, np.ndarray] | None = None

    def pending_flat(self) -> tuple[dict[RobotId, int], np.ndarray, np.ndarray, np.ndarray] | None:
        """`pending` laid flat, made once (every robot of a process learns from it): each
        robot's entry index, the cells as int64 (row, col) pairs laid flat, what they sensed
        likewise and whose entry each of those pairs is. None when a cell does not fit an int64
        (a hostile tick): the caller takes the lists."""
        if self._flat is None:
            values = self.pending.values()
            try:
                cells = np.array([v for cell, _ in values for v in cell], dtype=np.int64)
                seen = np.array([v for _, s in values for c in s for v in c], dtype=np.int64)
            except OverflowError:
                return None
            owner = np.repeat(np.arange(len(values), dtype=np.int64), [len(s) for _, s in values])
            index = {r: k for k, r in enumerate(self.pending)}
            self._flat = (index, cells, seen, owner)
        return self._flat

    def reach_of(self, robot: RobotId, cell: Cell, size: int) -> frozenset[RobotId]:
        """`bus.zones.reach_of` of the tick's positions, by zone: the robots whose zone touches
        that of `cell`, `robot` left out."""
        zr, zc = cell[0] // size, cell[1] // size
        by_zone = self.by_zone
        near = [
            q
            for z in ((zr + dr, zc + dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1))
            for q in by_zone.get(z, ())
        ]
        return frozenset(near).difference((robot,))


_last_table: tuple[Tick, int, TeamTable] | None = None


def team_table(tick: Tick, size: int) -> TeamTable:
    """The tick's `TeamTable`, made once for the last tick seen (it holds the tick, so the
    identity cannot be reused meanwhile)."""
    global _last_table
    last = _last_table
    if last is not None and last[0] is tick and last[1] == size:
        return last[2]
    table = TeamTable(tick, size)
    _last_table = (tick, size, table)
    return table


class NearView:
    """Who is in reach this tick and which zones to listen to, from the world's last tick."""

    def __init__(self, robot: RobotId, zone_cells: int) -> None:
        self.robot = robot
        self.zone_cells = zone_cells
        self.reach: frozenset[RobotId] | None = None  # None: no near tick yet (hear everyone)
        self.listen: frozenset[Zone] | None = None  # None: every zone
        self.took: frozenset[RobotId] = frozenset()  # peers whose Reserve the last commit used
        # per peer, its cell at the start of the last tick and what it sensed there: M learns
        # them a tick later, as from the Reserve it would have sent (the same M as all-to-all)
        self._last_table: TeamTable | None = None
        self._taken = (-1, -1)  # (world inc, tick) of the last team taken in
        self._team: frozenset[RobotId] = frozenset()
        self._held_goal: Cell | None = None  # our claim as the world settled it last tick
        self.holding = False  # this tick's settle keeps us in place: our claim is new

    def hears(self, res: Reserve) -> bool:
        """Whether a robot listening as we do now receives `res` (on its zone's key)."""
        z = (res.cell[0] // self.zone_cells, res.cell[1] // self.zone_cells)
        return self.listen is None or z in self.listen

    def in_reach(self, robot: RobotId) -> bool:
        return self.reach is None or robot in self.reach

    def take_tick(self, tick: Tick, planner: Planner) -> None:
        """Tick t's team, before our outcome of t-1 is taken in (so that what we sense there is
        explained by where the peers are now): the far peers' state joins M, then this tick's
        reach and zones. Once per tick (a tick held for the world's answer comes again)."""
        if (tick.inc, tick.tick) == self._taken:
            return
        self._taken = (tick.inc, tick.tick)
        if not tick.team:  # the world settles by the all-to-all rule: everyone is in reach
            self.reach = self.listen = None
            return
        size = self.zone_cells = tick.zone if tick.zone >= 2 else self.zone_cells
        table = team_table(tick, size)
        # what each peer sensed at its cell of this tick's start: M learns it a tick later
        last_table, self._last_table = self._last_table, table
        pending = last_table.pending if last_table is not None else {}
        peers, took, me = planner.peers, self.took, self.robot
        learn_tick = tick.tick - 1
        learned: list[RobotId] = []  # far peers whose cell of the tick before M learns now
        skipped: list[RobotId] = []  # the rest of `pending`: ourselves, the peers in reach
        for r, cell, mode, goal, settled in table.rows:
            if r == me:
                if r in pending:
                    skipped.append(r)
                continue
            peer = peers.get(r) or planner.peer(r, cell)
            if r not in took:  # its last Reserve did not reach us: the team's tells M
                peer.ahead, peer.reserved = (), None
                if r in pending:
                    if learn_tick > peer.pose_tick:
                        peer.pose_tick = learn_tick
                    learned.append(r)
            elif r in pending:
                skipped.append(r)
            peer.cell = cell
            peer.mode = mode
            peer.goal = goal
            peer.settled = settled
        if learned:
            assert last_table is not None
            # every entry of `pending` is one or the other, once each, unless a robot left
            # the team or the tick names one twice: then the learned are picked out instead
            whole = table.unique and len(learned) + len(skipped) == len(pending)
            self._learn(learned, skipped if whole else None, last_table, planner)
        positions = table.positions
        here = positions.get(me, planner.cell)
        self.reach = table.reach_of(me, here, size)
        mine = table.first.get(me)
        self._held_goal = (mine[4], mine[5]) if mine is not None and min(mine[4:6]) >= 0 else None
        self.listen = listen_zones(here, size)
        self._team = table.robots  # ourselves included

    @staticmethod
    def _learn(
        learned: list[RobotId],
        skipped: list[RobotId] | None,
        table: TeamTable,
        planner: Planner,
    ) -> None:
        """M learns the cells of `learned` at `table`'s tick and what they sensed there. Many at
        once in the compiled kernel, from the table's arrays: with `skipped` (the rest of the
        table's entries, few: ourselves, the peers in reach) the kernel leaves those out, else
        the learned entries are picked out of the arrays first."""
        pending = table.pending
        flat = table.pending_flat() if len(learned) >= _FLAT_LEARN else None
        if flat is None:
            cells = [pending[r][0] for r in learned]
            planner.learn_cells(cells, [c for r in learned for c in pending[r][1]])
            return
        index, cells, seen, owner = flat
        if skipped is not None:
            skip = np.array([index[r] for r in skipped], dtype=np.int64)
            planner.learn_cell_arrays(cells, seen, owner, skip)
            return
        keep = np.zeros(len(index), dtype=np.bool_)
        keep[[index[r] for r in learned]] = True
        cells, seen = cells.reshape(-1, 2)[keep], seen.reshape(-1, 2)[keep[owner]]
        planner.learn_cell_arrays(cells.reshape(-1), seen.reshape(-1), _NO_ENTRY, _NO_ENTRY)

    def yield_claim(self, planner: Planner) -> None:
        """A lower id out of reach that claimed our goal in the same tick as we did: the goal
        is its (once our outcome of the last tick is in, before we decide)."""
        goal = planner.goal
        if goal is not None and self.reach is not None:
            me = self.robot
            claims = (q for q in self._team if q != me and planner.peers.get(q, _NO).goal == goal)
            rival = min(claims, default=0)
            if 0 < rival < self.robot:
                planner.lose_claim(rival)

    def settle(
        self, positions: dict[RobotId, Cell], reserves: dict[RobotId, Reserve]
    ) -> tuple[frozenset[RobotId], dict[RobotId, Cell | None], RobotId | None]:
        """(who lost a goal, who moves where, who won ours if we lost it) by the near rule: only
        our own move is sure (the others' come with the next tick)."""
        self.took = frozenset(reserves) - {self.robot}
        mine = reserves[self.robot]
        self.holding = is_fresh_claim(mine.goal, self._held_goal)
        fresh = frozenset({self.robot} if self.holding else ())
        lost, granted = settle_near(positions, reserves, self.zone_cells, fresh=fresh)
        winner = None
        if self.robot in lost and mine.goal is not None:
            claimants = [r for r, res in reserves.items() if res.goal == mine.goal]
            winner = min(claimants, key=lambda r: (round(reserves[r].goal_cost, 6), r))
        return lost, granted, winner
