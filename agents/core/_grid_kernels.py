"""Compiled (numba) kernels on grids: line of sight, the cut test, region labels.

Their callers and docs are line_of_sight.py, boustrophedon.py and regions.py; kernels.py loads
them ahead-of-time compiled when it can, so that a robot need not import numba.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_NEVER = np.int64(1) << 62  # crossing "time" of a boundary the segment never crosses


@njit(cache=True, nogil=True)
def has_line_of_sight_flat(
    passable: np.ndarray, cols: int, r0: int, c0: int, r1: int, c1: int
) -> bool:
    """line_of_sight.py's rule on a C-ordered flat mask; both ends in bounds, a not checked.

    Compiled (numba) because Theta* calls it for nearly every generated node.
    """
    dr = r1 - r0
    dc = c1 - c0
    step_r = cols if dr > 0 else -cols
    step_c = 1 if dc > 0 else -1
    adr = abs(dr)
    adc = abs(dc)
    # Scaled crossing times of the next row / column boundary (see the module docstring).
    t_row = adc if adr > 0 else _NEVER
    t_col = adr if adc > 0 else _NEVER
    idx = r0 * cols + c0
    end = r1 * cols + c1
    for _ in range(adr + adc):  # one step per boundary crossed; a corner crosses two at once
        if t_row < t_col:
            idx += step_r
            t_row += 2 * adc
        elif t_col < t_row:
            idx += step_c
            t_col += 2 * adr
        else:
            # Through a corner: the two cells only touched there must not both be blocked.
            if not passable[idx + step_r] and not passable[idx + step_c]:
                return False
            idx += step_r + step_c
            t_row += 2 * adc
            t_col += 2 * adr
        if not passable[idx]:
            return False
        if idx == end:
            return True
    return True


@njit(cache=True, nogil=True)
def cut_kernel(grid: np.ndarray, r: int, c: int, low: int, limit: int) -> bool:
    """`cuts_off` on the model's state grid (UNCOVERED_STATE = 0): flood-fill the uncovered cells
    around (r, c) side by side with (r, c) blocked, each fill stopping at `limit` cells; a fill
    that reaches an earlier one's cells is the same part."""
    rows, cols = grid.shape
    part = np.zeros(rows * cols, dtype=np.int8)  # 0 unseen, -1 the cell, else the fill's label
    stack = np.empty(limit + 4, dtype=np.int64)
    part[r * cols + c] = -1
    parts = 0
    closed_big = False
    for k in range(4):
        a = r + (-1, 1, 0, 0)[k]
        b = c + (0, 0, 1, -1)[k]
        if not (0 <= a < rows and 0 <= b < cols) or grid[a, b] != 0 or part[a * cols + b] != 0:
            continue
        label = k + 1  # one label per fill, even one that turns out to join an earlier part
        part[a * cols + b] = label
        stack[0] = a * cols + b
        top, size, is_open, joined = 1, 1, False, False
        while top > 0 and not is_open and not joined:
            top -= 1
            i = stack[top]
            y, x = i // cols, i % cols
            for d in range(4):
                ny = y + (-1, 1, 0, 0)[d]
                nx = x + (0, 0, 1, -1)[d]
                if not (0 <= ny < rows and 0 <= nx < cols) or grid[ny, nx] != 0:
                    continue
                j = ny * cols + nx
                seen = part[j]
                if seen == 0:
                    part[j] = label
                    size += 1
                    if size >= limit:
                        is_open = True
                        break
                    stack[top] = j
                    top += 1
                elif seen > 0 and seen != label:
                    joined = True
                    break
        if joined:
            continue
        parts += 1
        if not is_open and size >= low:
            closed_big = True
    return parts >= 2 and closed_big


@njit(cache=True, nogil=True)
def label_kernel(uncovered: np.ndarray, labels: np.ndarray, stack: np.ndarray) -> int:
    """Flood-fill labels of the 4-connected components of `uncovered` (flat, C order) into
    `labels` (0, 1, ... in scan order; -1 elsewhere); returns how many there are."""
    rows, cols = uncovered.shape
    count = 0
    for start in range(rows * cols):
        if not uncovered.flat[start] or labels[start] >= 0:
            continue
        labels[start] = count
        top = 0
        stack[top] = start
        top += 1
        while top > 0:
            top -= 1
            i = stack[top]
            r, c = i // cols, i % cols
            for dr, dc in ((0, 1), (-1, 0), (0, -1), (1, 0)):
                nr, nc = r + dr, c + dc
                if 0 <= nr < rows and 0 <= nc < cols:
                    j = nr * cols + nc
                    if uncovered[nr, nc] and labels[j] < 0:
                        labels[j] = count
                        stack[top] = j
                        top += 1
        count += 1
    return count


@njit(cache=True, nogil=True)
def _lost_uncovered(pad: np.ndarray, front: np.ndarray, i: int, j: int, w: int, cols: int) -> bool:
    """grid.py's `CoverageModel._lost_uncovered`: covered 4-neighbours of flat cell `i` (padded
    `j`) that had no other uncovered 4-neighbour leave the frontier; True if any left."""
    left = False
    for n, k in ((i + 1, j + 1), (i - cols, j - w), (i - 1, j - 1), (i + cols, j + w)):
        if pad[k] == 1 and pad[k + 1] and pad[k - w] and pad[k - 1] and pad[k + w]:
            front[n] = 0
            left = True
    return left


@njit(cache=True, nogil=True)
def mark_many_kernel(
    state: np.ndarray,
    pad: np.ndarray,
    covered: np.ndarray,
    front: np.ndarray,
    rows: int,
    cols: int,
    cells: np.ndarray,
    obstacles: np.ndarray,
    joined: np.ndarray,
    changed: np.ndarray,
) -> tuple[int, int, int, bool]:
    """grid.py's `CoverageModel.mark_many` on its flat byte arrays: `cells` and `obstacles` are
    (row, col) pairs laid flat. Writes the cells that joined the frontier and the cells that
    changed into `joined` and `changed`; returns (newly covered, joined, changed, any left)."""
    w = cols + 2
    new = n_joined = n_changed = 0
    left = False
    for k in range(0, cells.shape[0] - 1, 2):
        r, c = cells[k], cells[k + 1]
        if r < 0 or r >= rows or c < 0 or c >= cols:
            continue
        i = r * cols + c
        was = state[i]
        if was == 1:
            continue
        state[i] = 1
        covered[i] = 1
        new += 1
        changed[n_changed] = i
        n_changed += 1
        j = i + 2 * r + w + 1
        pad[j] = 1
        if not (pad[j + 1] and pad[j - w] and pad[j - 1] and pad[j + w]):
            front[i] = 1
            joined[n_joined] = i
            n_joined += 1
        if was == 0 and _lost_uncovered(pad, front, i, j, w, cols):
            left = True
    for k in range(0, obstacles.shape[0] - 1, 2):
        r, c = obstacles[k], obstacles[k + 1]
        if r < 0 or r >= rows or c < 0 or c >= cols:
            continue
        i = r * cols + c
        if state[i] != 0:
            continue
        state[i] = 2
        changed[n_changed] = i
        n_changed += 1
        j = i + 2 * r + w + 1
        pad[j] = 2
        if _lost_uncovered(pad, front, i, j, w, cols):
            left = True
    return new, n_joined, n_changed, left
