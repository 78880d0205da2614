"""Pure helpers of the pictures (`sim_world.render`): masks, runs of cells and of line styles,
the flood fill of the reachable floor, colours. numpy only, no drawing."""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np

RGB = tuple[float, float, float]


def as_mask(a: np.ndarray, name: str, *, shape: tuple[int, ...] | None = None) -> np.ndarray:
    arr = np.asarray(a)
    if arr.ndim != 2 or arr.size == 0:
        raise ValueError(f"{name} must be a non-empty 2-D array, got shape {arr.shape}")
    if shape is not None and arr.shape != shape:
        raise ValueError(f"{name} has shape {arr.shape}, expected {shape}")
    return arr.astype(bool, copy=False)


def style_runs(n_points: int, backtrack: Sequence[tuple[int, int]]) -> list[tuple[int, int, bool]]:
    """Maximal runs ``(first, last, is_backtracking)`` of point indices with one line style."""
    if n_points < 2:
        return []
    is_back = np.zeros(n_points - 1, dtype=bool)  # is_back[k]: segment points[k] -> points[k+1]
    for i, j in backtrack:
        is_back[i:j] = True
    runs = []
    start = 0
    for k in range(1, n_points - 1):
        if is_back[k] != is_back[start]:
            runs.append((start, k, bool(is_back[start])))
            start = k
    runs.append((start, n_points - 1, bool(is_back[start])))
    return runs


def row_runs(mask: np.ndarray) -> list[tuple[int, int, int]]:
    """``(row, first_col, end_col)`` for every horizontal run of True cells (end exclusive)."""
    padded = np.zeros((mask.shape[0], mask.shape[1] + 2), dtype=np.int8)
    padded[:, 1:-1] = mask
    diff = np.diff(padded, axis=1)
    starts = np.argwhere(diff == 1)
    ends = np.argwhere(diff == -1)
    return [(int(r), int(c0), int(c1)) for (r, c0), (_, c1) in zip(starts, ends, strict=True)]


def reachable_from(free: np.ndarray, seeds: Sequence[tuple[int, int]]) -> np.ndarray:
    """Floor cells 4-connected to any seed (seeds off the floor are ignored)."""
    rows, cols = free.shape
    seen = np.zeros_like(free, dtype=bool)
    queue: deque[tuple[int, int]] = deque()
    for r, c in seeds:
        if 0 <= r < rows and 0 <= c < cols and free[r, c] and not seen[r, c]:
            seen[r, c] = True
            queue.append((r, c))
    while queue:
        r, c = queue.popleft()
        for nr, nc in ((r - 1, c), (r + 1, c), (r, c + 1), (r, c - 1)):
            if 0 <= nr < rows and 0 <= nc < cols and free[nr, nc] and not seen[nr, nc]:
                seen[nr, nc] = True
                queue.append((nr, nc))
    return seen


def darker(color: RGB, factor: float = 0.75) -> RGB:
    r, g, b = color
    return (r * factor, g * factor, b * factor)


def clamp(x: float, lo: float, hi: float) -> float:
    return min(max(x, lo), hi)
