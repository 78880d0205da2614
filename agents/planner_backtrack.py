"""Backtracking (paper Alg. 3, step 3): at an ending point, detect the list L of backtracking
points in M (Eq. 2-4), plan to the nearest with Theta* with multi-goals, and claim the goal.

Functions of the `agents.planner.Planner` they are given; the strategy picks the points and
which of them are this robot's to take.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from agents.core.backtracking import drop_indices, excluded_indices
from agents.core.grid import Cell, RobotId
from agents.core.theta_star import plan_to_nearest_indices
from agents.states import Mode

if TYPE_CHECKING:
    from agents.planner import PeerState, Planner


def needs_check(planner: Planner, others: dict[RobotId, PeerState]) -> bool:
    """Whether an idle robot should look for a goal again: M, a peer's mode, goal or cell, or the
    goals it skips have changed since it last looked; not while it backs off after losing
    claims (`Planner.back_off`)."""
    if planner.tick < planner.look_after:
        return False
    signature = (
        planner.model.version,
        tuple((r, p.mode, p.goal, p.cell) for r, p in others.items()),
        # a goal we skipped for a while comes back when its time is up
        tuple(sorted(g for g, until in planner.avoid_goals.items() if until >= planner.tick)),
    )
    if signature == planner.checked_version:
        return False
    planner.checked_version = signature
    return True


def candidates(
    planner: Planner, others: dict[RobotId, PeerState], occupied: set[Cell]
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 4's list L, and the completeness fallback's list, both after exclusions, as sorted
    flat indices (r * cols + c)."""
    sweeping = [p.cell for p in others.values() if p.mode == Mode.SWEEPING]
    claimed = [p.goal for p in others.values() if p.goal is not None]
    claimed += [g for g, until in planner.avoid_goals.items() if until >= planner.tick]
    model = planner.model
    cols = model.shape[1]
    frontier = model.frontier_indices()
    corners = planner.strategy.corner_points(model, planner.corner_rule, frontier)
    gone = excluded_indices(cols, sweeping, claimed, occupied)
    points = drop_indices(corners, gone)
    fallback = drop_indices(frontier, gone)
    idle_ticks = planner.tick - planner.idle_since if planner.mode == Mode.IDLE else 0
    points, fallback, planner.left_to_sweepers = planner.strategy.keep_candidates(
        model, planner.cell, others, points, fallback, idle_ticks
    )
    return points, fallback


def begin_backtrack(
    planner: Planner, others: dict[RobotId, PeerState], occupied: set[Cell]
) -> None:
    """Alg. 3 step 3: detect L (Eq. 4), plan with Theta* with multi-goals, claim the goal."""
    points, fallback = candidates(planner, others, occupied)
    plan = None
    used_fallback = False
    for goals, is_fallback in ((points, False), (fallback, True)):
        if not len(goals):
            continue
        # around every robot first; else through live ones (they move or step aside), never
        # through a dead robot's body
        bodies = occupied - {p.cell for p in others.values()}
        for blocked in (occupied, bodies):
            with planner.passable(blocked) as passable:
                plan = plan_to_nearest_indices(passable, planner.cell, goals)
            if plan is not None:
                break
        if plan is not None:
            used_fallback = is_fallback
            break
    if plan is None:
        planner.release_goal()
        planner.route, planner.route_index = [], 0
        # Nothing left that we can reach (a goal skipped for a while, or left to a sweeping
        # robot, is not "nothing").
        planner.settled = not planner.left_to_sweepers and not any(
            u >= planner.tick for u in planner.avoid_goals.values()
        )
        planner.set_mode(Mode.IDLE)
        return
    planner.settled = False
    if used_fallback:
        planner.fallbacks += 1
    planner.backtracks += 1
    planner.event(
        "backtrack",
        goal=plan.goal,
        waypoints=[list(w) for w in plan.waypoints],
        cost=round(plan.cost, 6),
        fallback=used_fallback,
        candidates=len(points) if not used_fallback else len(fallback),
    )
    if plan.goal == planner.cell:
        planner.release_goal()
        planner.route, planner.route_index = [], 0
        planner.regions += 1
        planner.set_mode(Mode.SWEEPING)
        return
    planner.start_route(plan.waypoints, Mode.BACKTRACKING)
    planner.goal = plan.goal
    planner.goal_cost = plan.cost
    planner.claim_changed = True
    planner.claim_path = tuple(plan.waypoints)
