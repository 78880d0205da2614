"""Settling a lockstep tick with the near exchange (docs/design.md section 6, `--exchange near`).

Each robot has only the reservations of the robots in its reach (`bus.zones`), so the rule must
decide every robot's move from those alone, and the world applies the same rule to all of them:

- a robot loses its goal when a robot in its reach claims the same goal with a lower bid (then
  the lower id), and then stays this tick (it re-plans); two claimants out of reach of each
  other both keep it until they come near (their claims reach each other as far knowledge);
- a robot whose claim is new this tick (not the goal it held, as settled, the tick before) stays
  this tick too: a robot out of its reach may have claimed the same goal in the same tick, and
  it learns that with the next tick (`Tick.team`), before it has taken a step for nothing;
- the lowest id proposing a cell wins it, unless a robot stands on it now; a robot that lost its
  goal or holds a new claim still holds the cell it proposed (it stays, and nobody else enters
  it this tick), so that who wins a cell never depends on a goal contest out of reach.

Everyone proposing a cell is within 2 cells of every other proposer of it, so within reach.
"""

from __future__ import annotations

from collections.abc import Mapping

from agents.core.grid import Cell, RobotId
from agents.core.priority import Proposal
from bus.zones import reach


def _bid(proposal: Proposal, robot: RobotId) -> tuple[float, RobotId]:
    return (round(proposal.goal_cost, 6), robot)


def is_fresh_claim(goal: Cell | None, held: Cell | None) -> bool:
    """Whether a reservation's `goal` is a new claim: one, and not the goal `held` (the one its
    robot held the tick before, as settled: None if it lost it)."""
    return goal is not None and goal != held


def settle_near(
    positions: Mapping[RobotId, Cell],
    proposals: Mapping[RobotId, Proposal],
    size: int,
    *,
    reach_sets: Mapping[RobotId, frozenset[RobotId]] | None = None,
    fresh: frozenset[RobotId] = frozenset(),
) -> tuple[frozenset[RobotId], dict[RobotId, Cell | None]]:
    """(the robots that lose their goal, who moves where) for one tick.

    `positions`: every robot's cell now (proposing or not); zones are `size` cells wide.
    `reach_sets` (default: computed from `positions`) says who is in whose reach; `fresh`
    are the robots whose claim is new this tick (they stay).
    """
    if reach_sets is None:
        reach_sets = reach({r: positions[r] for r in proposals if r in positions}, size)
    lost: set[RobotId] = set()
    for r, p in proposals.items():
        if p.goal is None:
            continue
        mine = _bid(p, r)
        for q in reach_sets.get(r, ()):
            other = proposals.get(q)
            if other is not None and other.goal == p.goal and _bid(other, q) < mine:
                lost.add(r)
                break
    occupied = {cell: robot for robot, cell in positions.items()}
    winner: dict[Cell, RobotId] = {}
    for r in sorted(proposals):
        dst = proposals[r].next
        if dst is None or dst == positions.get(r) or dst in winner:
            continue
        holder = occupied.get(dst)
        if holder is None or holder == r:
            winner[dst] = r
    granted: dict[RobotId, Cell | None] = {}
    for r, p in proposals.items():
        dst = p.next
        keep = r not in lost and r not in fresh
        granted[r] = dst if dst is not None and winner.get(dst) == r and keep else None
    return frozenset(lost), granted
