"""The world's half of the near exchange (`--exchange near`, docs/wire.md "The near exchange").

The world sees every reservation, so it is the one aggregator of the far knowledge: each tick it
settles the moves by the near rule (`agents.settle_near`) and tells every robot, in `Tick.team`,
where each robot stands and what its last reservation claimed (as settled), so that a robot
learns of the robots out of its reach once per tick, in the one message it gets from the world.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping

from agents.core.grid import Cell, RobotId
from agents.settle_near import is_fresh_claim, settle_near
from bus.schemas import IDLE, MODES, SWEEPING, MoveReply, Reserve, TeamEntry
from sim_world.world import World

_MODE_INDEX = {mode: i for i, mode in enumerate(MODES)}
_NONE = (-1, -1)


class NearExchange:
    """Per robot, what its last reservation said (mode, claim, settled), as the world settled it."""

    def __init__(self, zone_cells: int) -> None:
        self.zone_cells = zone_cells
        self._said: dict[RobotId, tuple[int, Cell, int]] = {}
        self._told: set[RobotId] = set()  # robots some tick's `moved` has told of

    def placed(
        self,
        robots: Iterable[RobotId],
        moved: Mapping[RobotId, MoveReply],
        world: World,
        tick: int,
        next_seq: Callable[[], int],
    ) -> dict[RobotId, MoveReply]:
        """For the robots of a tick that no tick has told of yet (just placed), what they sense
        where they stand, as the outcome of a move they did not make in `tick` (the one before
        the tick they are told in): it goes in the tick's
        `moved`, or the robots out of their reach would never learn it (it came only with
        their first `reserve`). The robot itself has no move to settle and takes nothing."""
        self._told.update(moved)
        out = {}
        for r in robots:
            if r in self._told or r not in world.positions:
                continue
            self._told.add(r)
            cell, obstacles, occupied = world.sense(r)
            out[r] = MoveReply(
                robot=r,
                seq=next_seq(),
                tick=tick,
                granted=False,
                cell=cell,
                reason="placed",
                obstacles=obstacles,
                occupied=occupied,
            )
        return out

    def settle(
        self, positions: Mapping[RobotId, Cell], proposals: Mapping[RobotId, Reserve]
    ) -> dict[RobotId, Cell | None]:
        """Who moves where; what each proposal claimed is kept for the next tick's team."""
        fresh = frozenset(
            r for r, res in proposals.items() if is_fresh_claim(res.goal, self._held(r))
        )
        lost, granted = settle_near(positions, proposals, self.zone_cells, fresh=fresh)
        for r, res in proposals.items():
            if r in lost:  # it lost its goal: it is idle and re-plans, as its peers take it
                self._said[r] = (_MODE_INDEX[IDLE], _NONE, int(res.settled))
            else:
                mode = _MODE_INDEX.get(res.mode, _MODE_INDEX[SWEEPING])
                self._said[r] = (mode, res.goal or _NONE, int(res.settled))
        return granted

    def _held(self, robot: RobotId) -> Cell | None:
        """The goal `robot` held after the last tick, as settled (what its team entry says)."""
        said = self._said.get(robot)
        return None if said is None or said[1] == _NONE else said[1]

    def team(
        self, robots: Iterable[RobotId], positions: Mapping[RobotId, Cell]
    ) -> tuple[TeamEntry, ...]:
        """`Tick.team` for `robots`: each one's cell now and what its last reservation said."""
        out = []
        for r in robots:
            cell = positions.get(r)
            if cell is None:
                continue
            mode, goal, settled = self._said.get(r, (_MODE_INDEX[SWEEPING], _NONE, 0))
            out.append((r, cell[0], cell[1], mode, goal[0], goal[1], settled))
        return tuple(out)
