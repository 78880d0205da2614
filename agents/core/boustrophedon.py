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
