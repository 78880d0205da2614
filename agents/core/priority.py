"""Lowest-id priority for contested goals and cells (paper section 3.1, DESIGN.md section 4).

Both functions depend only on the set of proposals, never on the order they arrived in.
"""

from __future__ import annotations

from collections.abc import Mapping

from agents.core.grid import Cell, RobotId


def resolve_claims(
    claims: Mapping[RobotId, Cell | None], costs: Mapping[RobotId, float] | None = None
) -> dict[Cell, RobotId]:
    """Each claimed goal goes to the lowest id that claims it (paper section 3.1), or, given
    `costs`, to the claimant with the shortest path to it, the lowest id breaking ties."""
    winners: dict[Cell, RobotId] = {}
    order = (
        sorted(claims, key=lambda r: (round(costs.get(r, 0.0), 6), r)) if costs else sorted(claims)
    )
    for robot in order:
        goal = claims[robot]
        if goal is not None and goal not in winners:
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
