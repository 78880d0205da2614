"""The coverage strategies a team can run (`--strategy`): what a planner asks its strategy.

- paper: the algorithm as published (Alg. 2 sweep steps, Eq. 2-4 backtracking points), with the
  decisions of docs/design.md section 5;
- greedy: the baseline every reviewer asks for: nearest uncovered cell, no boustrophedon order,
  no corner detection;
- improved: ours: Warnsdorff sweep steps on the known model (an unsensed neighbour counts half a
  way on; a small enclosed side of a split is swept first; a step that would cut an enclosed part
  off is not taken while another is not), goals to the closest bidder, goals left to a sweeping
  robot that is nearer to them, and the uncovered regions shared out among the robots that serve
  them (agents/core/regions.py).

The names (`STRATEGIES`) load nothing else, so that the command line can list them without the
planner's compiled kernels; a strategy object loads them when it is made (`strategy_named`).
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping
from typing import TYPE_CHECKING, Protocol

from bus.schemas import BACKTRACKING, SWEEPING

if TYPE_CHECKING:
    import numpy as np

    from agents.core.grid import Cell, CoverageModel, RobotId
    from agents.planner import PeerState

STRATEGIES = ("paper", "greedy", "improved")

# "improved": a robot leaves goals to nearer sweeping robots, but not for longer than this many
# idle ticks: helping late beats waiting (the README's "improved" strategy).
IDLE_HELP_TICKS = 3
# "improved": once an idle robot stops leaving goals to nearer sweepers, it joins a region other
# robots serve only where none of them is nearer than this to its goal.
JOIN_MARGIN_CELLS = 10.0

# (corner goals, fallback goals, left some); goals as sorted flat indices r * cols + c
Candidates = tuple["np.ndarray", "np.ndarray", bool]


class Strategy(Protocol):
    """What the planner asks a strategy; everything else is the paper's, for all of them."""

    name: str
    bids: bool  # whether a claim carries a bid (the path's cost): else the lowest id wins

    def sweep_step(
        self, model: CoverageModel, cell: Cell, occupied: Collection[Cell], last_step: Cell
    ) -> Cell | None:
        """The next cell of a sweep from `cell` (None: an ending point)."""
        ...

    def corner_points(
        self, model: CoverageModel, corner_rule: str, frontier: np.ndarray
    ) -> np.ndarray:
        """The backtracking points of M (Eq. 4's list L before its exclusions); `frontier` is
        every covered cell next to an uncovered one. Both as sorted flat indices."""
        ...

    def keep_candidates(
        self,
        model: CoverageModel,
        cell: Cell,
        others: Mapping[RobotId, PeerState],
        points: np.ndarray,
        fallback: np.ndarray,
        idle_ticks: int,
    ) -> Candidates:
        """The goals of `points` and `fallback` that this robot may go for, and whether it left
        any to its peers (then it is not settled: they may leave them again)."""
        ...


class PaperStrategy:
    """Alg. 2 and Eq. 2-4 as published; a goal goes to the lowest id that claims it."""

    name = "paper"
    bids = False

    def __init__(self) -> None:
        # loaded here, not with the module: the planner's kernels are compiled (numba)
        from agents.core.backtracking import backtracking_indices
        from agents.core.boustrophedon import next_boustrophedon_cell

        self._step = next_boustrophedon_cell
        self._corners = backtracking_indices

    def sweep_step(
        self, model: CoverageModel, cell: Cell, occupied: Collection[Cell], last_step: Cell
    ) -> Cell | None:
        return self._step(model, cell, occupied)

    def corner_points(
        self, model: CoverageModel, corner_rule: str, frontier: np.ndarray
    ) -> np.ndarray:
        return self._corners(model, corner_rule)

    def keep_candidates(
        self,
        model: CoverageModel,
        cell: Cell,
        others: Mapping[RobotId, PeerState],
        points: np.ndarray,
        fallback: np.ndarray,
        idle_ticks: int,
    ) -> Candidates:
        return points, fallback, False


class GreedyStrategy(PaperStrategy):
    """The nearest uncovered cell; every frontier cell is a backtracking point."""

    name = "greedy"

    def __init__(self) -> None:
        super().__init__()
        from agents.core.boustrophedon import next_greedy_cell

        self._greedy_step = next_greedy_cell

    def sweep_step(
        self, model: CoverageModel, cell: Cell, occupied: Collection[Cell], last_step: Cell
    ) -> Cell | None:
        return self._greedy_step(model, cell, last_step, occupied)

    def corner_points(
        self, model: CoverageModel, corner_rule: str, frontier: np.ndarray
    ) -> np.ndarray:
        return frontier


class ImprovedStrategy(PaperStrategy):
    """Warnsdorff sweep steps, bids on goals, and the team rules for leftover regions."""

    name = "improved"
    bids = True

    def __init__(self) -> None:
        super().__init__()
        from agents.core.boustrophedon import next_tidy_cell
        from agents.core.regions import UncoveredRegions, is_worth_joining

        self._tidy_step = next_tidy_cell
        self._regions = UncoveredRegions
        self._worth_joining = is_worth_joining

    def sweep_step(
        self, model: CoverageModel, cell: Cell, occupied: Collection[Cell], last_step: Cell
    ) -> Cell | None:
        return self._tidy_step(model, cell, occupied, last_step)

    def keep_candidates(
        self,
        model: CoverageModel,
        cell: Cell,
        others: Mapping[RobotId, PeerState],
        points: np.ndarray,
        fallback: np.ndarray,
        idle_ticks: int,
    ) -> Candidates:
        import numpy as np

        cols = model.shape[1]
        kept_points, kept_fallback, left = self._keep_cells(
            model,
            cell,
            others,
            [divmod(i, cols) for i in points.tolist()],
            [divmod(i, cols) for i in fallback.tolist()],
            idle_ticks,
        )

        def flat(cells: list[Cell]) -> np.ndarray:
            return np.array([r * cols + c for r, c in cells], dtype=np.int64)

        return flat(kept_points), flat(kept_fallback), left

    def _keep_cells(
        self,
        model: CoverageModel,
        cell: Cell,
        others: Mapping[RobotId, PeerState],
        points: list[Cell],
        fallback: list[Cell],
        idle_ticks: int,
    ) -> tuple[list[Cell], list[Cell], bool]:
        left = False
        sweeping = [p.cell for p in others.values() if p.mode == SWEEPING]
        if sweeping and idle_ticks < IDLE_HELP_TICKS:
            # leave a goal to a sweeping robot that is nearer to it than we are: it will most
            # likely sweep it before we get there (the paper's "goal lost" chases)
            def mine(g: Cell) -> bool:
                d = math.dist(cell, g)
                return all(math.dist(s, g) >= d for s in sweeping)

            kept_points, kept_fallback = (
                [g for g in points if mine(g)],
                [g for g in fallback if mine(g)],
            )
            left = len(kept_fallback) < len(fallback)
            points, fallback = kept_points, kept_fallback
        if fallback:
            kept_points, kept_fallback = self._leave_served_regions(
                model, cell, others, points, fallback, idle_ticks
            )
            left |= len(kept_fallback) < len(fallback)
            points, fallback = kept_points, kept_fallback
        return points, fallback, left

    def _leave_served_regions(
        self,
        model: CoverageModel,
        cell: Cell,
        others: Mapping[RobotId, PeerState],
        points: list[Cell],
        fallback: list[Cell],
        idle_ticks: int,
    ) -> tuple[list[Cell], list[Cell]]:
        """The team rule for leftover regions (the uncovered parts of M, each a piece of work): a
        goal that opens onto a region other robots already serve (sweep, or head to) is ours only
        where we would get to it before any of them, and in time to help (`is_worth_joining`).
        With no such goal left, after IDLE_HELP_TICKS idle ticks we join a served region where
        that still helps, away from its robots. A region stays served until its robots leave
        it: no time limit, so a far robot waits rather than chasing corners."""
        regions = self._regions(model)
        worth_joining = self._worth_joining
        # per region: where each serving robot starts from and how far it has to go first
        servers: dict[int, list[tuple[Cell, float]]] = {}
        for p in others.values():
            if p.mode == SWEEPING:
                anchors, origin, lead = regions.regions_next_to(p.cell), p.cell, 0.0
            elif p.mode == BACKTRACKING and p.goal is not None:
                anchors, origin = regions.regions_next_to(p.goal), p.goal
                lead = math.dist(p.cell, p.goal)
            else:
                continue
            for region in anchors:
                servers.setdefault(region, []).append((origin, lead))
        if not servers:
            return points, fallback

        def is_ours(goal: Cell) -> bool:
            distance = math.dist(cell, goal)
            for region in regions.regions_next_to(goal):
                mates = servers.get(region, [])
                if not mates:
                    return True
                if all(
                    lead + math.dist(origin, goal) > distance for origin, lead in mates
                ) and worth_joining(distance, regions.size(region), len(mates)):
                    return True
            return False

        def is_worth(goal: Cell) -> bool:
            distance = math.dist(cell, goal)
            return any(
                worth_joining(distance, regions.size(region), len(servers.get(region, [])))
                and all(
                    lead + math.dist(origin, goal) >= JOIN_MARGIN_CELLS
                    for origin, lead in servers.get(region, [])
                )
                for region in regions.regions_next_to(goal)
            )

        ours = [g for g in fallback if is_ours(g)]
        if ours or idle_ticks < IDLE_HELP_TICKS:
            return [g for g in points if is_ours(g)], ours
        return [g for g in points if is_worth(g)], [g for g in fallback if is_worth(g)]


_CLASSES: dict[str, type[PaperStrategy]] = {
    "paper": PaperStrategy,
    "greedy": GreedyStrategy,
    "improved": ImprovedStrategy,
}


def strategy_named(name: str) -> Strategy:
    """A strategy object by its `--strategy` name; ValueError for an unknown one."""
    cls = _CLASSES.get(name)
    if cls is None:
        raise ValueError(f"unknown strategy {name!r} (one of {', '.join(STRATEGIES)})")
    return cls()


__all__ = [
    "IDLE_HELP_TICKS",
    "JOIN_MARGIN_CELLS",
    "STRATEGIES",
    "GreedyStrategy",
    "ImprovedStrategy",
    "PaperStrategy",
    "Strategy",
    "strategy_named",
]
