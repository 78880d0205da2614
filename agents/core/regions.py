"""The uncovered regions of the model M: the pieces of work a team shares out late in a run.

A region is a 4-connected set of uncovered cells (neither covered nor a known obstacle). The
"improved" strategy weighs a backtracking goal by the region it opens onto: a robot that sweeps
a region, or is on its way to one, serves it, and another robot joins it only while that is worth
its trip (`is_worth_joining`).
"""

from __future__ import annotations

import numpy as np

from agents.core import kernels
from agents.core.grid import UNCOVERED_STATE, Cell, CoverageModel

_NO_REGION = -1


class UncoveredRegions:
    """The uncovered regions of one state of M: which region a cell is in, and its size."""

    def __init__(self, model: CoverageModel) -> None:
        uncovered = np.ascontiguousarray(model.grid == UNCOVERED_STATE)
        self._cols = model.shape[1]
        self._labels = np.full(uncovered.size, _NO_REGION, dtype=np.int64)
        stack = np.empty(uncovered.size, dtype=np.int64)
        count = kernels.label_kernel(uncovered, self._labels, stack)
        inside = self._labels[self._labels >= 0]
        self._sizes = np.bincount(inside, minlength=count).tolist()
        self._model = model

    def region_of(self, cell: Cell) -> int | None:
        """The region of an uncovered `cell`; None for a covered, obstacle or outside cell."""
        if not self._model.in_bounds(cell):
            return None
        label = int(self._labels[cell[0] * self._cols + cell[1]])
        return None if label == _NO_REGION else label

    def size(self, region: int) -> int:
        return int(self._sizes[region])

    def regions_next_to(self, cell: Cell) -> set[int]:
        """The regions of `cell`'s uncovered 4-neighbours: where a sweep from `cell` goes on."""
        r, c = cell
        found = (self.region_of(n) for n in ((r, c + 1), (r - 1, c), (r, c - 1), (r + 1, c)))
        return {label for label in found if label is not None}


def is_worth_joining(distance: float, region_size: int, servers: int) -> bool:
    """Whether a robot `distance` away should join a region of `region_size` uncovered cells that
    `servers` robots already sweep (or head to), each covering about a cell a step.

    Alone they finish in about size / k steps; with one more robot that arrives after `distance`
    steps, in distance + (size - k * distance) / (k + 1), which is sooner exactly when
    distance < size / k. An unserved region is always worth it.
    """
    return servers == 0 or distance * servers < region_size
