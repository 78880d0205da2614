"""Line of sight between cell centres (Theta*, paper Alg. 1 step 6.3; docs/design.md 5.4).

Robots are points at cell centres; cell (r, c) is the unit square centred on (r, c). A segment
from centre a to centre b is allowed iff

1. it never passes through the interior of a non-passable cell (outside the array counts as
   non-passable), and
2. wherever it passes exactly through a lattice corner (where four cells meet), the two cells it
   only touches there are not both non-passable: it may graze one blocked corner, never squeeze
   between two.

Axis-aligned segments run through centres and never graze an edge. The walk below is exact
integer arithmetic: the k-th row boundary is crossed at t = (2k-1) / (2|dr|) and the j-th column
boundary at t = (2j-1) / (2|dc|); cross-multiplying compares the two without rounding, and
equality is a corner crossing. The same rule, for one diagonal step, is the search's corner rule.
"""

from __future__ import annotations

import numpy as np

from agents.core import kernels
from agents.core.grid import Cell


def has_line_of_sight(passable: np.ndarray, a: Cell, b: Cell) -> bool:
    """True iff a robot may move straight from the centre of `a` to the centre of `b`.

    `passable` is a 2-D bool array (True = the robot may be there); outside it is impassable,
    so an end outside the array or on a non-passable cell has no line of sight.
    """
    grid = np.ascontiguousarray(passable, dtype=np.bool_)
    if grid.ndim != 2:
        raise ValueError(f"passable must be a 2-D array, got shape {grid.shape}")
    rows, cols = grid.shape
    (r0, c0), (r1, c1) = (int(a[0]), int(a[1])), (int(b[0]), int(b[1]))
    if not (0 <= r0 < rows and 0 <= c0 < cols and 0 <= r1 < rows and 0 <= c1 < cols):
        return False
    if not grid[r0, c0]:
        return False
    return bool(kernels.has_line_of_sight_flat(grid.reshape(-1), cols, r0, c0, r1, c1))
