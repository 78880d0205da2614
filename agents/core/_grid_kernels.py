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
def _among(few: np.ndarray, value: int) -> bool:
    """Whether `value` is one of `few` (a handful: a scan beats a set)."""
    for x in few:
        if x == value:
            return True
    return False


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
    owner: np.ndarray,
    skip: np.ndarray,
    joined: np.ndarray,
    changed: np.ndarray,
) -> tuple[int, int, int, bool]:
    """grid.py's `CoverageModel.mark_many` on its flat byte arrays: `cells` and `obstacles` are
    (row, col) pairs laid flat, but those of the entries in `skip` (cell pair p is entry p,
    obstacle pair q entry `owner[q]`; `owner` is read only when `skip` is not empty). Writes
    the cells that joined the frontier and the cells that changed into `joined` and `changed`;
    returns (newly covered, joined, changed, any left)."""
    w = cols + 2
    new = n_joined = n_changed = 0
    left = False
    some = skip.shape[0] > 0
    for k in range(0, cells.shape[0] - 1, 2):
        if some and _among(skip, k // 2):
            continue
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
        if some and _among(skip, owner[k // 2]):
            continue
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


# backtracking.py's _OFFSETS as padded-row steps (s1..s8) and Eq. 2's (a, b) pairs
_EQ2_A = (0, 0, 4, 4, 2, 2, 6, 6)
_EQ2_B = (1, 7, 3, 5, 1, 3, 5, 7)


@njit(cache=True, nogil=True)
def _is_corner(pad: np.ndarray, w: int, cols: int, i: int, strict: bool) -> bool:
    """backtracking.py's `_corners_among` for flat cell `i`: covered, and mu(s) >= 1 (> 1
    strict) on the padded state (0 uncovered, 1 covered; the border is wall)."""
    j = i + 2 * (i // cols) + w + 1
    if pad[j] != 1:
        return False
    around = (
        pad[j + 1] == 0,
        pad[j - w + 1] == 0,
        pad[j - w] == 0,
        pad[j - w - 1] == 0,
        pad[j - 1] == 0,
        pad[j + w - 1] == 0,
        pad[j + w] == 0,
        pad[j + w + 1] == 0,
    )
    score = 0
    for k in range(8):
        if around[_EQ2_A[k]] and not around[_EQ2_B[k]]:
            score += 1
    return score > 1 if strict else score >= 1


@njit(cache=True, nogil=True)
def corners_among_kernel(pad: np.ndarray, cols: int, cells: np.ndarray, strict: bool) -> np.ndarray:
    """The cells of `cells` (sorted flat indices) that are backtracking points, in order."""
    w = cols + 2
    out = np.empty(cells.shape[0], dtype=np.int64)
    n = 0
    for k in range(cells.shape[0]):
        if _is_corner(pad, w, cols, cells[k], strict):
            out[n] = cells[k]
            n += 1
    return out[:n]


@njit(cache=True, nogil=True)
def corners_update_kernel(
    pad: np.ndarray, rows: int, cols: int, changed: np.ndarray, old: np.ndarray, strict: bool
) -> np.ndarray:
    """The backtracking points `old` (sorted flat indices) after the cells `changed` changed:
    each changed cell and its 8 neighbours are judged again (a cell's mu depends on those)."""
    w = cols + 2
    near = np.empty(9 * changed.shape[0], dtype=np.int64)
    m = 0
    for k in range(changed.shape[0]):
        r, c = changed[k] // cols, changed[k] % cols
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                nr, nc = r + dr, c + dc
                if 0 <= nr < rows and 0 <= nc < cols:
                    near[m] = nr * cols + nc
                    m += 1
    near = np.sort(near[:m])
    out = np.empty(old.shape[0] + m, dtype=np.int64)
    n = i = j = 0
    while j < m:
        cell = near[j]
        j += 1
        if j < m and near[j] == cell:
            continue  # the last of equal ones is judged
        while i < old.shape[0] and old[i] < cell:
            out[n] = old[i]
            n += 1
            i += 1
        if i < old.shape[0] and old[i] == cell:
            i += 1
        if _is_corner(pad, w, cols, cell, strict):
            out[n] = cell
            n += 1
    while i < old.shape[0]:
        out[n] = old[i]
        n += 1
        i += 1
    return out[:n]


@njit(cache=True, nogil=True)
def frontier_update_kernel(
    member: np.ndarray, old: np.ndarray, joined: np.ndarray, left: bool
) -> np.ndarray:
    """grid.py's sorted frontier `old` brought up to date: without the cells that left it (when
    any did: `member` is 0 there), with the cells of `joined` that are in it now."""
    joined = np.sort(joined)
    out = np.empty(old.shape[0] + joined.shape[0], dtype=np.int64)
    n = i = j = 0
    while j < joined.shape[0]:
        cell = joined[j]
        j += 1
        if (j < joined.shape[0] and joined[j] == cell) or member[cell] != 1:
            continue
        while i < old.shape[0] and old[i] < cell:
            if not left or member[old[i]] == 1:
                out[n] = old[i]
                n += 1
            i += 1
        if i < old.shape[0] and old[i] == cell:
            i += 1  # left and joined again
        out[n] = cell
        n += 1
    while i < old.shape[0]:
        if not left or member[old[i]] == 1:
            out[n] = old[i]
            n += 1
        i += 1
    return out[:n]


@njit(cache=True, nogil=True)
def drop_kernel(points: np.ndarray, gone: np.ndarray) -> np.ndarray:
    """backtracking.py's `drop_indices`: `points` (sorted) without those in `gone`, in order."""
    gone = np.sort(gone)
    out = np.empty(points.shape[0], dtype=np.int64)
    n = j = 0
    for i in range(points.shape[0]):
        p = points[i]
        while j < gone.shape[0] and gone[j] < p:
            j += 1
        if j < gone.shape[0] and gone[j] == p:
            continue
        out[n] = p
        n += 1
    return out[:n]
