"""Lowest-id priority for contested goals and cells (paper section 3.1, docs/design.md section 6).

These functions depend only on the set of proposals, never on the order they arrived in. In
lockstep every robot settles each tick with `settle_tick` on the tick's reservations, and so does
the world, which applies the result: the same rule on the same proposals gives the same moves.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol

from agents.core.grid import Cell, RobotId


def resolve_claims(
    claims: Mapping[RobotId, Cell | None], costs: Mapping[RobotId, float] | None = None
) -> dict[Cell, RobotId]:
    """Each claimed goal goes to the lowest id that claims it (paper section 3.1), or, given
    `costs`, to the claimant with the shortest path to it, the lowest id breaking ties."""
    winners: dict[Cell, RobotId] = {}
    claimants = [r for r, goal in claims.items() if goal is not None]  # most robots claim none
    order = (
        sorted(claimants, key=lambda r: (round(costs.get(r, 0.0), 6), r))
        if costs
        else sorted(claimants)
    )
    for robot in order:
        goal = claims[robot]
        if goal not in winners:
            winners[goal] = robot
    return winners


def resolve_reservations(
    positions: Mapping[RobotId, Cell], proposals: Mapping[RobotId, Cell | None]
) -> dict[RobotId, Cell | None]:
    """Who moves where this tick: the lowest id wins each contested cell.

    A robot may not enter a cell that another robot occupies now, even one about to leave it, so
    there are no chains and no swaps; robots that lose stay where they are (None).
    """
    occupied = {cell: robot for robot, cell in positions.items()}
    granted: dict[RobotId, Cell | None] = {}
    taken: set[Cell] = set()
    for robot in sorted(proposals):
        dst = proposals[robot]
        src = positions.get(robot)
        if dst is None or dst == src:
            granted[robot] = None
            continue
        holder = occupied.get(dst)
        if (holder is not None and holder != robot) or dst in taken:
            granted[robot] = None
            continue
        taken.add(dst)
        granted[robot] = dst
    return granted


class Proposal(Protocol):
    """What settling a tick reads of a robot's reservation (`bus.schemas.Reserve`)."""

    @property
    def goal(self) -> Cell | None: ...
    @property
    def goal_cost(self) -> float: ...  # its bid for `goal`: 0 for all means lowest id wins
    @property
    def next(self) -> Cell | None: ...


def settle_tick(
    positions: Mapping[RobotId, Cell], proposals: Mapping[RobotId, Proposal]
) -> tuple[dict[Cell, RobotId], dict[RobotId, Cell | None]]:
    """One lockstep tick: who wins each claimed goal, then who moves where.

    A robot that loses its goal does not move this tick (it re-plans); the others go through
    `resolve_reservations` from `positions` (every robot's cell now, proposing or not).
    """
    winners = resolve_claims(
        {r: p.goal for r, p in proposals.items()}, {r: p.goal_cost for r, p in proposals.items()}
    )
    moves = {
        r: (None if p.goal is not None and winners.get(p.goal) != r else p.next)
        for r, p in proposals.items()
    }
    return winners, resolve_reservations(positions, moves)
