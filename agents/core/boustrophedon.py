"""Boustrophedon motion, one step at a time (paper Alg. 2)."""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence

from agents.core import kernels
from agents.core.grid import BOUSTROPHEDON_PRIORITY, Cell, CoverageModel


def next_boustrophedon_cell(
    model: CoverageModel, cell: Cell, occupied: Collection[Cell] = ()
) -> Cell | None:
    """Alg. 2, steps 1-2: the first unblocked 4-neighbour in the order north, south, east, west.

    Blocked = known obstacle, covered, or occupied by another robot now. None means `cell` is an
    *ending point*: all four directions are blocked.
    """
    r, c = cell
    for dr, dc in BOUSTROPHEDON_PRIORITY:
        n = (r + dr, c + dc)
        if model.is_uncovered(n) and n not in occupied:
            return n
    return None


# "improved" sweep steps (next_tidy_cell). An uncovered cell nobody has sensed yet may still turn
# out to be a wall, so Warnsdorff's degree counts it as this much of a way on; a sensed one
# certainly has to be covered. Any weight in (0, 1) gives the same steps on the built-in maps
# (office 1.166 -> 1.147 overlap, cave 1.166 -> 1.157, 4 robots, 20 placements).
UNSENSED_WAY_WEIGHT = 0.5
# A side of a split smaller than this is swept first (cave 1.157 -> 1.146; 100 or 300 no better).
SMALL_SIDE_CELLS = 30
# A step that would cut an enclosed part of fewer than this many uncovered cells off from the rest
# is not taken while another step is not such a cut (`cuts_off`); about the interior of an office
# room. 4 robots, overlap / makespan-ideal, seeds 0..9: 100 cells office 1.127 / 1.147, cave
# 1.132 / 1.152; 200: office 1.121 / 1.140, cave 1.122 / 1.138, warehouse 1.072 / 1.087; 300:
# office 1.131, cave 1.127; 400: office 1.130 / 1.150, cave 1.127 / 1.143, warehouse
# 1.068 / 1.081; 1000: office 1.129, cave 1.129, warehouse 1.062. On seeds 10..19 200 and 400 are
# alike (office 1.113 / 1.114, cave 1.141 / 1.141, warehouse 1.066 / 1.064; without the rule
# 1.143, 1.139, 1.072).
CUT_LIMIT = 200

# The 8-ring around a cell, clockwise from north: the 4-neighbours at the even indices.
_RING = ((-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1))


def next_tidy_cell(
    model: CoverageModel, cell: Cell, occupied: Collection[Cell] = (), heading: Cell = (0, 0)
) -> Cell | None:
    """The "improved" strategy's step: Warnsdorff's rule on the known model.

    Where the uncovered cells around `cell` fall apart into separate sides and one side is a
    small enclosed part, step into it (`small_side_first`): swept now it costs a step or two back,
    left behind it costs a backtracking trip later. A step that would itself cut an enclosed part
    off (`cuts_off`: a room closed by its ring, a strip or pocket along a wall) is not taken while
    another step is not such a cut (10 placements, 4 robots, overlap / makespan-ideal: office
    1.133 / 1.153 -> 1.121 / 1.140, cave 1.134 / 1.151 -> 1.122 / 1.138, warehouse
    1.075 / 1.085 -> 1.072 / 1.087; counting only parts of 5, 15 or 30 cells and more, with
    parts up to 400 cells: cave no better, 1.132 to 1.141).
    Otherwise take the unblocked 4-neighbour with the fewest ways on (`expected_ways`): a cell
    with few ways on is a pocket that the sweep would otherwise leave behind as a fragment. Ties
    go straight on (`heading`, the last step), then in Alg. 2's order N, S, E, W: turning off a
    tie at every cell of a run east or west cuts the area beside it into strips that each cost a
    trip (10 placements, 4 robots: office 1.153 -> 1.146 overlap, cave 1.156 -> 1.148,
    warehouse 1.078 -> 1.079; 1 robot: office 1.089 -> 1.077, cave 1.116 -> 1.110, warehouse
    1.036 -> 1.043).
    """
    r, c = cell
    candidates = [
        n
        for n in ((r + dr, c + dc) for dr, dc in BOUSTROPHEDON_PRIORITY)
        if model.is_uncovered(n) and n not in occupied
    ]
    if len(candidates) > 1:
        small = small_side_first(model, cell, candidates, SMALL_SIDE_CELLS)
        if small is not None:
            return small
        keep = [n for n in candidates if not cuts_off(model, n, 1, CUT_LIMIT)]
        if keep:
            candidates = keep
    straight = (r + heading[0], c + heading[1])
    best: Cell | None = None
    best_ways = math.inf
    for n in sorted(candidates, key=lambda n: n != straight):  # stable: N, S, E, W after it
        ways = expected_ways(model, n)
        if ways < best_ways:
            best, best_ways = n, ways
    return best


def cuts_off(model: CoverageModel, cell: Cell, low: int = 1, limit: int = CUT_LIMIT) -> bool:
    """Whether covering `cell` would cut an enclosed part of the uncovered cells, of at least
    `low` and fewer than `limit` cells, off from the rest (the parts are told apart by a
    flood fill that stops after `limit` cells, so a bigger part counts as open)."""
    if uncovered_sides(model, cell) < 2:
        return False
    return bool(kernels.cut_kernel(model.grid, cell[0], cell[1], low, limit))


def expected_ways(model: CoverageModel, cell: Cell) -> float:
    """Warnsdorff's degree of `cell`: its uncovered 4-neighbours, a sensed one counting 1 and an
    unsensed one UNSENSED_WAY_WEIGHT (it may be a wall nobody has seen yet)."""
    r, c = cell
    ways = 0.0
    for dr, dc in BOUSTROPHEDON_PRIORITY:
        n = (r + dr, c + dc)
        if model.is_uncovered(n):
            ways += 1.0 if is_sensed(model, n) else UNSENSED_WAY_WEIGHT
    return ways


def is_sensed(model: CoverageModel, cell: Cell) -> bool:
    """Some robot has stood next to `cell` (8-neighbour sensing), so whether it is free is known:
    every covered cell was stood on, and what its robot sensed there is in the model."""
    r, c = cell
    return any(model.is_covered((r + dr, c + dc)) for dr, dc in _RING)


def uncovered_sides(model: CoverageModel, cell: Cell) -> int:
    """How many separate groups the uncovered 4-neighbours of `cell` form, two of them joined
    when the corner cell between them is uncovered too. More than one: `cell` splits the
    uncovered cells around it (they may still meet further away)."""
    r, c = cell
    ring = [model.is_uncovered((r + dr, c + dc)) for dr, dc in _RING]
    sides = ring[0::2]
    count = sum(sides)
    if count <= 1:
        return count
    joins = sum(1 for i in range(4) if sides[i] and sides[(i + 1) % 4] and ring[2 * i + 1])
    return 1 if joins == 4 else count - joins


def small_side_first(
    model: CoverageModel, cell: Cell, candidates: Sequence[Cell], limit: int = SMALL_SIDE_CELLS
) -> Cell | None:
    """The candidate whose uncovered part is the smallest enclosed one (fewer than `limit`
    cells, cut off from the others), when `cell` splits the cells around it; else None.

    Going into the small side first, the robot comes back out a few cells from where it went
    in and sweeps on; going the other way leaves the small side for a backtracking trip.
    """
    if uncovered_sides(model, cell) < 2:
        return None
    best: tuple[int, int] | None = None
    for i, n in enumerate(candidates):
        size = enclosed_size(model, n, limit)
        if size is not None and (best is None or (size, i) < best):
            best = (size, i)
    return candidates[best[1]] if best is not None else None


def enclosed_size(model: CoverageModel, start: Cell, limit: int) -> int | None:
    """The number of uncovered cells 4-connected to `start` when it is below `limit`, else None
    (the search stops after `limit` cells, so it costs at most that much)."""
    seen = {start}
    stack = [start]
    while stack:
        r, c = stack.pop()
        for n in ((r - 1, c), (r + 1, c), (r, c + 1), (r, c - 1)):
            if n not in seen and model.is_uncovered(n):
                if len(seen) + 1 >= limit:
                    return None
                seen.add(n)
                stack.append(n)
    return len(seen)


def next_greedy_cell(
    model: CoverageModel, cell: Cell, heading: Cell, occupied: Collection[Cell] = ()
) -> Cell | None:
    """The "greedy" baseline's step: an uncovered 4-neighbour (the nearest uncovered cells),
    straight ahead when possible, else in the order east, north, west, south. No boustrophedon."""
    r, c = cell
    for dr, dc in (heading, (0, 1), (-1, 0), (0, -1), (1, 0)):
        n = (r + dr, c + dc)
        if model.is_uncovered(n) and n not in occupied:
            return n
    return None
