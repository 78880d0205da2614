"""Grid conventions (docs/design.md section 4) and the coverage model M (paper Eq. 1).

A cell is ``(row, col)``; row 0 is the top of the map. North = row-1, south = row+1,
east = col+1, west = col-1. The 8 neighbours of s are numbered as in the paper,
counter-clockwise from east: s1=E, s2=NE, s3=N, s4=NW, s5=W, s6=SW, s7=S, s8=SE.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager

import numpy as np

Cell = tuple[int, int]
RobotId = int

# Offsets (d_row, d_col) of s1..s8; index 0 is s1.
NEIGHBOUR_OFFSETS: tuple[Cell, ...] = (
    (0, 1),  # s1 E
    (-1, 1),  # s2 NE
    (-1, 0),  # s3 N
    (-1, -1),  # s4 NW
    (0, -1),  # s5 W
    (1, -1),  # s6 SW
    (1, 0),  # s7 S
    (1, 1),  # s8 SE
)
NORTH, SOUTH, EAST, WEST = (-1, 0), (1, 0), (0, 1), (0, -1)
# Alg. 2 priority: north, south, east, west.
BOUSTROPHEDON_PRIORITY: tuple[Cell, ...] = (NORTH, SOUTH, EAST, WEST)
FOUR_OFFSETS: tuple[Cell, ...] = (EAST, NORTH, WEST, SOUTH)

KERNEL_CELLS = 16  # from this many cells on, `mark_many` runs the compiled kernel
_kernels = None  # agents.core.kernels, imported on first use (it loads compiled code)


def compiled_kernels():
    """agents.core.kernels, imported on the first call: a process that only holds models (the
    world, the monitor) never loads compiled code."""
    global _kernels
    if _kernels is None:
        from agents.core import kernels as _kernels
    return _kernels


# Cell states of the coverage model (unknown and known-free cells are both "uncovered").
UNCOVERED_STATE, COVERED_STATE, OBSTACLE_STATE = 0, 1, 2


def neighbours8(cell: Cell) -> list[Cell]:
    """s1..s8 of `cell`, in the paper's order (may lie outside the grid)."""
    r, c = cell
    return [(r + dr, c + dc) for dr, dc in NEIGHBOUR_OFFSETS]


def neighbours4(cell: Cell) -> list[Cell]:
    r, c = cell
    return [(r + dr, c + dc) for dr, dc in FOUR_OFFSETS]


_NONE = np.empty(0, dtype=np.int64)  # no entries left out (`CoverageModel.mark_many_flat`)
_RUNS = 256  # arrays a log of cells holds before they are joined into one


def _add_run(runs: list[np.ndarray], cells: np.ndarray) -> None:
    """Append `cells` to a log kept as arrays; a long log is joined first (bounded count)."""
    if len(runs) >= _RUNS:
        runs[:] = [np.concatenate(runs)]
    runs.append(cells)


def _log_cells(ints: list[int], runs: list[np.ndarray]) -> np.ndarray:
    """A log of cells kept as Python ints and the kernel's runs, as one int64 array."""
    cells = np.array(ints, dtype=np.int64)
    return np.concatenate([cells, *runs]) if runs else cells


class CoverageModel:
    """What one robot knows of the floor: covered cells (M), known obstacles, unknown rest.

    Cells outside ``shape`` are walls (docs/design.md section 4: a map that is not closed is
    closed by an implicit wall). The model also keeps the *frontier* incrementally: covered cells
    with an uncovered 4-neighbour. Every backtracking point lies on it (mu(s) >= 1 needs an
    uncovered 4-neighbour), so the planner never scans the whole grid.

    Cell states live in a flat ``bytearray`` (per-cell reads in the brain's hot loop are several
    times cheaper than numpy scalar indexing); `grid` is a zero-copy numpy view of it. A second
    copy with a one-cell wall border (`padded`) lets the frontier updates and the corner scores
    read neighbours without bounds checks; `covered` is kept as a byte mask, so that M as an
    array is a copy, not a scan.
    """

    def __init__(self, shape: tuple[int, int]) -> None:
        rows, cols = shape
        if rows <= 0 or cols <= 0:
            raise ValueError(f"model shape must be positive, got {shape}")
        self.shape = (int(rows), int(cols))
        self._rows, self._cols = self.shape
        self._state = bytearray(self._rows * self._cols)  # UNCOVERED / COVERED_STATE / OBSTACLE
        self.grid = np.frombuffer(self._state, dtype=np.uint8).reshape(self.shape)
        self.padded_cols = self._cols + 2
        pad = np.full((self._rows + 2, self.padded_cols), OBSTACLE_STATE, dtype=np.uint8)
        pad[1:-1, 1:-1] = UNCOVERED_STATE
        self._pad = bytearray(pad.tobytes())
        self.padded = np.frombuffer(self._pad, dtype=np.uint8).reshape(pad.shape)
        self._covered = bytearray(self._rows * self._cols)  # 1 where covered
        self._covered_view = np.frombuffer(self._covered, dtype=np.bool_).reshape(self.shape)
        # flat uint8 views of the byte arrays, for the compiled `mark_many`
        self._flat = tuple(
            np.frombuffer(b, dtype=np.uint8) for b in (self._state, self._pad, self._covered)
        )
        self._count = 0
        # The frontier: a membership byte per cell, and its sorted flat indices (r * cols + c) as
        # of the last query plus the cells that joined since (some may have left again).
        self._front = bytearray(self._rows * self._cols)
        self._front_view = np.frombuffer(self._front, dtype=np.uint8)
        self._front_sorted = np.empty(0, dtype=np.int64)
        self._front_joined: list[int] = []
        self._front_joined_runs: list[np.ndarray] = []  # and those the kernel marked, as arrays
        self._front_left = False  # some cell left since the last query
        self.version = 0  # bumped on every change, so callers can cache derived data
        # Cells whose state changed since `take_changed` last drained them (None: too many to
        # be worth it), so that derived sets (the corners) can be brought up to date locally.
        self._changed: list[int] | None = []
        self._changed_runs: list[np.ndarray] = []  # ... the kernel's, as arrays
        self._changed_n = 0  # how many the two hold
        self._changed_cap = max(64, self._rows * self._cols // 16)  # past it a full scan is cheaper
        self.corner_cache: tuple[str, np.ndarray] | None = None  # owned by backtracking.py

    # -- queries ---------------------------------------------------------------------------

    def in_bounds(self, cell: Cell) -> bool:
        r, c = cell
        return 0 <= r < self._rows and 0 <= c < self._cols

    def _get(self, cell: Cell) -> int:
        r, c = cell
        if 0 <= r < self._rows and 0 <= c < self._cols:
            return self._state[r * self._cols + c]
        return OBSTACLE_STATE

    # The queries below inline `_get`: the brain calls them several times per step.

    def is_covered(self, cell: Cell) -> bool:
        r, c = cell
        if 0 <= r < self._rows and 0 <= c < self._cols:
            return self._state[r * self._cols + c] == COVERED_STATE
        return False

    def is_obstacle(self, cell: Cell) -> bool:
        """Known obstacle; outside the grid counts as wall."""
        r, c = cell
        if 0 <= r < self._rows and 0 <= c < self._cols:
            return self._state[r * self._cols + c] == OBSTACLE_STATE
        return True

    def is_uncovered(self, cell: Cell) -> bool:
        """Neither covered nor a known obstacle (docs/design.md section 4)."""
        r, c = cell
        if 0 <= r < self._rows and 0 <= c < self._cols:
            return self._state[r * self._cols + c] == UNCOVERED_STATE
        return False

    def is_blocked(self, cell: Cell) -> bool:
        """Known obstacle or covered (robots are added by the caller where they matter)."""
        r, c = cell
        if 0 <= r < self._rows and 0 <= c < self._cols:
            return self._state[r * self._cols + c] != UNCOVERED_STATE
        return True

    @property
    def covered(self) -> np.ndarray:
        """M as a bool array (a new array)."""
        return self._covered_view.copy()

    @contextmanager
    def covered_without(self, cells: Iterable[Cell]) -> Iterator[np.ndarray]:
        """M as a bool array less `cells`, for the block: the model's own mask with those cells
        cleared, set again after (a planner's search reads it; nothing changes M meanwhile)."""
        mask, rows, cols = self._covered_view, self._rows, self._cols
        cleared = [(r, c) for r, c in cells if 0 <= r < rows and 0 <= c < cols and mask[r, c]]
        for cell in cleared:
            mask[cell] = False
        try:
            yield mask
        finally:
            for cell in cleared:
                mask[cell] = True

    def covered_near(self, cells: Iterable[Cell]) -> Callable[[Cell], bool]:
        """Whether a cell is covered now, as a function that keeps answering so: a snapshot of
        the box around `cells` (one cell wider), which holds every cell a route through them
        reads; beyond it, M as it is then."""
        cells = list(cells) or [(0, 0)]
        rows, cols = self._rows, self._cols
        r0 = max(min(r for r, _ in cells) - 1, 0)
        r1 = min(max(r for r, _ in cells) + 2, rows)
        c0 = max(min(c for _, c in cells) - 1, 0)
        c1 = min(max(c for _, c in cells) + 2, cols)
        box = self._covered_view[r0:r1, c0:c1].copy()
        live = self._covered_view

        def covered(cell: Cell) -> bool:
            r, c = cell
            if r0 <= r < r1 and c0 <= c < c1:
                return bool(box[r - r0, c - c0])
            return 0 <= r < rows and 0 <= c < cols and bool(live[r, c])

        return covered

    @property
    def obstacle(self) -> np.ndarray:
        """Known obstacles as a bool array (a new array)."""
        return self.grid == OBSTACLE_STATE

    def frontier(self) -> list[Cell]:
        """Covered cells with an uncovered 4-neighbour, sorted (deterministic)."""
        cols = self._cols
        return [divmod(i, cols) for i in self.frontier_indices().tolist()]

    def frontier_indices(self) -> np.ndarray:
        """The frontier as sorted flat indices (r * cols + c); do not modify the array.

        Brought up to date from the cells that joined or left since the last query, in one
        compiled pass over the frontier, not a sort of it."""
        joined, runs = self._front_joined, self._front_joined_runs
        if not joined and not runs and not self._front_left:
            return self._front_sorted
        self._front_sorted = compiled_kernels().frontier_update_kernel(
            self._front_view, self._front_sorted, _log_cells(joined, runs), self._front_left
        )
        self._front_joined = []
        self._front_joined_runs = []
        self._front_left = False
        return self._front_sorted

    def covered_count(self) -> int:
        return self._count

    # -- updates ---------------------------------------------------------------------------

    def mark_covered(self, cell: Cell) -> bool:
        """Eq. 1: M = M u {s}. Returns True when the cell was new.

        A robot stood there, so it is free whatever was believed before.
        """
        r, c = cell
        cols = self._cols
        if not (0 <= r < self._rows and 0 <= c < cols):
            return False
        i = r * cols + c
        state = self._state
        was = state[i]
        if was == COVERED_STATE:
            return False
        state[i] = COVERED_STATE
        self._covered[i] = 1
        self._count += 1
        self.version += 1
        self._note_changed(i)
        pad, w = self._pad, self.padded_cols
        j = i + 2 * r + w + 1  # (r + 1) * w + (c + 1)
        pad[j] = COVERED_STATE
        if not (pad[j + 1] and pad[j - w] and pad[j - 1] and pad[j + w]):
            self._front[i] = 1
            self._front_joined.append(i)
        if was == UNCOVERED_STATE:  # covered 4-neighbours lost an uncovered one: this cell
            self._lost_uncovered(i, j)
        return True

    def mark_many(self, covered: list[Cell], obstacles: list[Cell]) -> None:
        """`mark_covered` of every cell of `covered`, then `mark_obstacle` of every cell of
        `obstacles`: the same model as any interleaving (a covered cell stays covered).

        Many cells at once (a tick of a large team) go through a compiled kernel that does
        the same; a few are cheaper in Python than the conversion to arrays."""
        if len(covered) + len(obstacles) >= KERNEL_CELLS:
            try:
                cells = np.array(covered, dtype=np.int64).reshape(-1)
                more = np.array(obstacles, dtype=np.int64).reshape(-1)
            except OverflowError:  # a cell far outside any grid: the loop ignores it alike
                pass
            else:
                self.mark_many_flat(cells, more)
                return
        mark = self.mark_covered
        for cell in covered:
            mark(cell)
        mark = self.mark_obstacle
        for cell in obstacles:
            mark(cell)

    def mark_many_flat(
        self,
        cells: np.ndarray,
        obstacles: np.ndarray,
        owner: np.ndarray = _NONE,
        skip: np.ndarray = _NONE,
    ) -> None:
        """`mark_many` of many cells and obstacles given as flat int64 (row, col) pairs: the
        compiled kernel, whatever their number. With `skip` (int64 entry numbers), the entries
        left out: cell pair p is entry p, obstacle pair q is entry `owner[q]`."""
        state, pad, covered = self._flat
        joined = np.empty(len(cells) // 2, dtype=np.int64)
        changed = np.empty(len(cells) // 2 + len(obstacles) // 2, dtype=np.int64)
        new, n_joined, n_changed, left = compiled_kernels().mark_many_kernel(
            state, pad, covered, self._front_view, self._rows, self._cols, cells, obstacles,
            owner, skip, joined, changed,
        )  # fmt: skip
        if not n_changed:
            return
        self._count += new
        self.version += n_changed
        if n_joined:  # kept as arrays: their only readers take arrays
            _add_run(self._front_joined_runs, joined[:n_joined])
        if left:
            self._front_left = True
        if self._changed is not None:
            _add_run(self._changed_runs, changed[:n_changed])
            self._changed_n += n_changed
            if self._changed_n > self._changed_cap:
                self._drop_changed()

    def mark_obstacle(self, cell: Cell) -> bool:
        r, c = cell
        cols = self._cols
        if not (0 <= r < self._rows and 0 <= c < cols):
            return False
        i = r * cols + c
        if self._state[i] != UNCOVERED_STATE:
            return False
        self._state[i] = OBSTACLE_STATE
        self.version += 1
        self._note_changed(i)
        j = i + 2 * r + self.padded_cols + 1
        self._pad[j] = OBSTACLE_STATE
        self._lost_uncovered(i, j)
        return True

    def _lost_uncovered(self, i: int, j: int) -> None:
        """The cell at flat index `i` (padded `j`) is no longer uncovered: each covered
        4-neighbour was on the frontier through it, and leaves it unless another of its own
        4-neighbours is uncovered."""
        pad, w, front, cols = self._pad, self.padded_cols, self._front, self._cols
        for n, k in ((i + 1, j + 1), (i - cols, j - w), (i - 1, j - 1), (i + cols, j + w)):
            if pad[k] == COVERED_STATE and pad[k + 1] and pad[k - w] and pad[k - 1] and pad[k + w]:
                front[n] = 0
                self._front_left = True

    def _note_changed(self, i: int) -> None:
        changed = self._changed
        if changed is not None:
            changed.append(i)
            self._changed_n += 1
            if self._changed_n > self._changed_cap:
                self._drop_changed()

    def _drop_changed(self) -> None:
        self._changed, self._changed_runs, self._changed_n = None, [], 0

    def take_changed(self) -> np.ndarray | None:
        """The flat indices (int64) of the cells changed since the last call (None: too many)."""
        changed, runs = self._changed, self._changed_runs
        self._changed, self._changed_runs, self._changed_n = [], [], 0
        return None if changed is None else _log_cells(changed, runs)

    def merge_obstacles(self, cells: Iterable[Cell]) -> int:
        return sum(self.mark_obstacle(c) for c in cells)

    def covered_cells(self) -> Iterator[Cell]:
        for r, c in zip(*np.nonzero(self._covered_view), strict=True):
            yield (int(r), int(c))
