"""Theta* with multi-goals (paper Alg. 1 and Eq. 5; Nash, Daniel, Koenig, Felner 2007).

One search from the robot's cell to the nearest of many goals: h(s) = min_i d(s, s_i) (Eq. 5,
exact, so admissible and consistent) and the search stops when the first goal is popped, instead
of m single-goal searches. The search space is the caller's `passable` mask (the covered region M
minus whatever else is blocked); outside the array is impassable. Neighbours are the 8 moves with
the corner rule of line_of_sight.py; the line of sight of step 6.3 is has_line_of_sight.

The hot loop is compiled with numba (_theta_kernels.py, loaded by kernels.py, ahead of time when
built; `python -m deploy.bench_planner` shows why). Ties are broken by (f, h, insertion counter)
and neighbours are expanded s1..s8, so a result never depends on anything but the inputs.
Per-cell scratch arrays are kept per thread and stamped per search (never cleared), so a search
costs what it expands, not the size of the grid.
"""

from __future__ import annotations

import heapq
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agents.core import kernels
from agents.core.grid import NEIGHBOUR_OFFSETS, Cell

# Brute-force Eq. 5 costs m per new cell; after this many cell-goal distances per grid cell a
# distance transform of the whole grid (~7 ns a cell, ~25 brute-force distances) is cheaper for
# the rest of the search (ski rental: at most ~2x the better of the two).
_DT_AFTER_PER_CELL = 16


@dataclass(frozen=True, slots=True)
class Plan:
    """A backtracking path to the goal the search reached first (the nearest by Theta* cost)."""

    goal: Cell
    waypoints: tuple[Cell, ...]  # start .. goal, any-angle corners (start == goal: (start,))
    cost: float  # Euclidean length in cells: sum of |a - b| over segments
    expanded: int  # nodes taken from the open list and expanded (the popped goal is not)


class _Workspace:
    """Per-cell scratch of the searches on one thread; entries are valid only where stamped."""

    def __init__(self, n: int) -> None:
        self.capacity = n
        self.mark = np.zeros(n, dtype=np.int32)
        self.goal_mark = np.zeros(n, dtype=np.int32)
        self.g = np.zeros(n, dtype=np.float64)
        self.h = np.zeros(n, dtype=np.float64)
        self.parent = np.zeros(n, dtype=np.int64)
        self.dist2 = np.zeros(n, dtype=np.int64)
        self.sid = 0

    def next_sid(self) -> int:
        self.sid += 1
        if 2 * self.sid + 1 >= np.iinfo(np.int32).max:  # stamps would wrap: start over
            self.mark[:] = 0
            self.goal_mark[:] = 0
            self.sid = 1
        return self.sid


_local = threading.local()


def _workspace(n: int) -> _Workspace:
    ws: _Workspace | None = getattr(_local, "workspace", None)
    if ws is None or ws.capacity < n:
        ws = _Workspace(n)
        _local.workspace = ws
    return ws


def _as_grid(passable: np.ndarray) -> np.ndarray:
    grid = np.ascontiguousarray(passable, dtype=np.bool_)
    if grid.ndim != 2:
        raise ValueError(f"passable must be a 2-D array, got shape {grid.shape}")
    return grid


def _flat_goals(shape: tuple[int, int], goals: Sequence[Cell]) -> np.ndarray:
    """Flat indices of the goals inside the grid (the kernel drops repeats and blocked ones)."""
    rows, cols = shape
    return np.array(
        [r * cols + c for r, c in goals if 0 <= r < rows and 0 <= c < cols], dtype=np.int64
    )


def plan_to_nearest(passable: np.ndarray, start: Cell, goals: Sequence[Cell]) -> Plan | None:
    """Theta* (Nash et al. 2007, paper Alg. 1) to the nearest of several goals, h = Eq. 5.

    `passable[r, c]` True = the robot may be there. Goals that are not passable are ignored.
    None when `start` is not passable or no goal is reachable from it.
    """
    grid = _as_grid(passable)
    return _search(grid, start, _flat_goals(grid.shape, goals))


def plan_to_nearest_indices(passable: np.ndarray, start: Cell, goals: np.ndarray) -> Plan | None:
    """`plan_to_nearest` with the goals as flat indices (r * cols + c) inside the grid."""
    return _search(_as_grid(passable), start, np.ascontiguousarray(goals, dtype=np.int64))


def _search(grid: np.ndarray, start: Cell, goals: np.ndarray) -> Plan | None:
    rows, cols = grid.shape
    sr, sc = int(start[0]), int(start[1])
    if not (0 <= sr < rows and 0 <= sc < cols) or not grid[sr, sc]:
        return None
    n = rows * cols
    ws = _workspace(n)
    sid = ws.next_sid()
    found, expanded, path, cost = kernels.theta_star_search(
        grid.reshape(-1),
        rows,
        cols,
        sr * cols + sc,
        goals,
        ws.mark,
        ws.goal_mark,
        sid,
        ws.g,
        ws.h,
        ws.parent,
        ws.dist2,
        _DT_AFTER_PER_CELL * n,
    )
    if found < 0:
        return None
    waypoints = tuple(divmod(i, cols) for i in path.tolist())
    return Plan(goal=waypoints[-1], waypoints=waypoints, cost=float(cost), expanded=int(expanded))


def plan_single_goal(passable: np.ndarray, start: Cell, goal: Cell) -> Plan | None:
    """The same search with one goal (h = d(s, goal)): the baseline of m single-goal searches."""
    return plan_to_nearest(passable, start, (goal,))


def warm_up_planner() -> None:
    """Load (or, without the ahead-of-time module, compile with numba) the kernels now, not at
    the first backtrack."""
    plan_to_nearest(np.ones((2, 2), dtype=np.bool_), (0, 0), [(1, 1)])


def astar_8_connected_cost(
    passable: np.ndarray, start: Cell, goals: Sequence[Cell]
) -> float | None:
    """Shortest 8-connected path length (moves 1 and sqrt(2), the same corner rule) from `start`
    to the nearest passable goal, or None. A plain A* kept apart from the kernels: the reference
    that every Theta* plan must not exceed."""
    grid = _as_grid(passable)
    rows, cols = grid.shape
    sr, sc = int(start[0]), int(start[1])
    if not (0 <= sr < rows and 0 <= sc < cols) or not grid[sr, sc]:
        return None
    targets = {(int(r), int(c)) for r, c in goals}
    targets = {(r, c) for r, c in targets if 0 <= r < rows and 0 <= c < cols and grid[r, c]}
    if not targets:
        return None
    target_list = sorted(targets)

    def octile(r: int, c: int) -> float:  # admissible and consistent for 8-connected moves
        best = math.inf
        for tr, tc in target_list:
            dr, dc = abs(tr - r), abs(tc - c)
            best = min(best, max(dr, dc) + (math.sqrt(2.0) - 1.0) * min(dr, dc))
        return best

    free = grid.tolist()
    g: dict[Cell, float] = {(sr, sc): 0.0}
    closed: set[Cell] = set()
    heap = [(octile(sr, sc), 0, (sr, sc))]
    counter = 1
    while heap:
        _, _, cell = heapq.heappop(heap)
        if cell in closed:
            continue
        if cell in targets:
            return g[cell]
        closed.add(cell)
        r, c = cell
        for dr, dc in NEIGHBOUR_OFFSETS:
            nr, nc = r + dr, c + dc
            if not (0 <= nr < rows and 0 <= nc < cols) or not free[nr][nc]:
                continue
            if dr and dc and not free[r][nc] and not free[nr][c]:
                continue
            new_g = g[cell] + (math.sqrt(2.0) if dr and dc else 1.0)
            if new_g < g.get((nr, nc), math.inf):
                g[(nr, nc)] = new_g
                heapq.heappush(heap, (new_g + octile(nr, nc), counter, (nr, nc)))
                counter += 1
    return None
