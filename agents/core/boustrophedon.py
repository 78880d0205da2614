"""Boustrophedon motion, one step at a time (paper Alg. 2)."""

from __future__ import annotations

from collections.abc import Collection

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


def next_tidy_cell(
    model: CoverageModel, cell: Cell, occupied: Collection[Cell] = ()
) -> Cell | None:
    """The "improved" strategy's step: among the unblocked 4-neighbours, the one with the fewest
    uncovered 4-neighbours of its own (Warnsdorff's rule), ties in Alg. 2's order N, S, E, W.

    A cell with few ways on is a pocket that the sweep would otherwise leave behind as a
    fragment, to be fetched later by a backtracking trip; taking it now costs nothing.
    """
    r, c = cell
    best: Cell | None = None
    best_degree = 5
    for dr, dc in BOUSTROPHEDON_PRIORITY:
        n = (r + dr, c + dc)
        if not model.is_uncovered(n) or n in occupied:
            continue
        degree = sum(
            1
            for er, ec in BOUSTROPHEDON_PRIORITY
            if (n[0] + er, n[1] + ec) != cell and model.is_uncovered((n[0] + er, n[1] + ec))
        )
        if degree < best_degree:
            best, best_degree = n, degree
    return best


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
