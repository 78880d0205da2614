"""Backtracking points at the corners of covered regions (paper Eq. 2-4).

docs/design.md section 5, item 2: the paper prints the condition as mu(s) > 1, but an ordinary
corner scores exactly 1, so the default rule is mu(s) >= 1 (``RELAXED``); ``STRICT`` keeps the
literal > 1.
"""

from __future__ import annotations

from collections.abc import Collection, Iterable

import numpy as np

from agents.core.grid import Cell, CoverageModel, compiled_kernels

RELAXED = "relaxed"  # mu(s) >= 1 (default)
STRICT = "strict"  # mu(s) > 1, as printed in the paper
CORNER_RULES = (RELAXED, STRICT)

# The eight (a, b) pairs of Eq. 2 as indices into s1..s8 (0-based): v(s1,s2), v(s1,s8), ...
_EQ2_PAIRS = ((0, 1), (0, 7), (4, 3), (4, 5), (2, 1), (2, 3), (6, 5), (6, 7))
_OFFSETS = ((0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1), (1, 0), (1, 1))


def corner_score(model: CoverageModel, s: Cell) -> int:
    """Eq. 2: mu(s) = sum of v(a, b) over the eight pairs; v(a, b) = 1 when a is uncovered and
    b is blocked (known obstacle or covered; outside the grid is wall)."""
    r, c = s
    uncovered = [model.is_uncovered((r + dr, c + dc)) for dr, dc in _OFFSETS]
    return sum(1 for a, b in _EQ2_PAIRS if uncovered[a] and not uncovered[b])


def is_backtracking_point(model: CoverageModel, s: Cell, rule: str = RELAXED) -> bool:
    """Eq. 3 membership: s in M and mu(s) >= 1 (relaxed) or mu(s) > 1 (strict)."""
    if not model.is_covered(s):
        return False
    score = corner_score(model, s)
    return score > 1 if rule == STRICT else score >= 1


def find_backtracking_points(model: CoverageModel, rule: str = RELAXED) -> list[Cell]:
    """Eq. 3: S = {s in M : mu(s) > 1 (or >= 1)}, sorted.

    Only frontier cells can qualify (mu(s) >= 1 needs an uncovered 4-neighbour), so the scan is
    over the model's frontier, not the whole grid.
    """
    cols = model.shape[1]
    return [divmod(i, cols) for i in backtracking_indices(model, rule).tolist()]


def backtracking_indices(model: CoverageModel, rule: str = RELAXED) -> np.ndarray:
    """`find_backtracking_points` as sorted flat indices (r * cols + c).

    Kept in the model between calls (`corner_cache`) and brought up to date around the cells
    changed since (a cell's mu depends on its 8-neighbourhood only), so a call costs what
    changed, not the frontier's length."""
    if rule not in CORNER_RULES:
        raise ValueError(f"unknown corner rule {rule!r}; expected one of {CORNER_RULES}")
    changed = model.take_changed()
    cache = model.corner_cache
    frontier = model.frontier_indices()
    if cache is None or cache[0] != rule or changed is None or 9 * len(changed) > len(frontier):
        corners = _corners_among(model, frontier, rule)  # no cheaper than judging anew
    elif not len(changed):
        corners = cache[1]
    else:
        rows, cols = model.shape
        corners = compiled_kernels().corners_update_kernel(
            model.padded.reshape(-1), rows, cols, changed, cache[1], rule == STRICT
        )
    model.corner_cache = (rule, corners)
    return corners


def _corners_among(model: CoverageModel, cells: np.ndarray, rule: str) -> np.ndarray:
    """The cells of `cells` (sorted flat indices) that are covered with mu(s) >= 1 (> 1 strict):
    corner_score for each, on the padded state (its border is wall), compiled."""
    if not len(cells):
        return cells.astype(np.int64)
    return compiled_kernels().corners_among_kernel(
        model.padded.reshape(-1), model.shape[1], cells, rule == STRICT
    )


def find_frontier_points(model: CoverageModel) -> list[Cell]:
    """The completeness fallback (paper section 3.3, "in principle"): every covered cell with an
    uncovered 4-neighbour, sorted."""
    return model.frontier()


def sweeping_exclusion(cell: Cell) -> set[Cell]:
    """Eq. 4's S_k for a sweeping robot at s: {s, s2, s4, s6, s8} (itself and its diagonals)."""
    r, c = cell
    return {(r, c), (r - 1, c + 1), (r - 1, c - 1), (r + 1, c - 1), (r + 1, c + 1)}


def exclude_candidates(
    points: Iterable[Cell],
    *,
    sweeping: Iterable[Cell] = (),
    claimed: Iterable[Cell] = (),
    occupied: Collection[Cell] = (),
) -> list[Cell]:
    """Eq. 4: L = S - U S_k (sweeping robots) - U s_l (goals claimed by backtracking robots).

    `occupied` (every other robot's cell) is also removed: a robot standing on a candidate can
    take it itself, and a goal under a robot would make the claimant wait for it forever.
    """
    removed: set[Cell] = set(claimed) | set(occupied)
    for cell in sweeping:
        removed |= sweeping_exclusion(cell)
    return [p for p in points if p not in removed]


def exclude_indices(
    points: np.ndarray,
    cols: int,
    *,
    sweeping: Iterable[Cell] = (),
    claimed: Iterable[Cell] = (),
    occupied: Collection[Cell] = (),
) -> np.ndarray:
    """`exclude_candidates` on sorted flat indices (r * cols + c, the grid's width `cols`)."""
    return drop_indices(points, excluded_indices(cols, sweeping, claimed, occupied))


def excluded_indices(
    cols: int, sweeping: Iterable[Cell], claimed: Iterable[Cell], occupied: Collection[Cell]
) -> np.ndarray:
    """The cells Eq. 4 removes (see `exclude_candidates`) as flat indices (unsorted, may
    repeat; cells off the grid's columns are left out, as no point can be one)."""
    cells = [*claimed, *occupied]
    for r, c in sweeping:
        cells += ((r, c), (r - 1, c + 1), (r - 1, c - 1), (r + 1, c - 1), (r + 1, c + 1))
    return np.array([r * cols + c for r, c in cells if 0 <= c < cols], dtype=np.int64)


def drop_indices(points: np.ndarray, gone: np.ndarray) -> np.ndarray:
    """`points` (sorted flat indices) without those in `gone`, in order."""
    if not len(gone) or not len(points):
        return points
    return compiled_kernels().drop_kernel(points, gone)
