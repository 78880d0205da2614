"""The coverage model's incremental structures equal their from-scratch computation.

After any sequence of updates: the padded state is the grid inside a wall border, the covered
mask and count are those of the grid, the frontier's flat indices are a scan's, and the flat
backtracking points and exclusions equal the list functions written cell by cell.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.core.backtracking import (
    RELAXED,
    STRICT,
    backtracking_indices,
    corner_score,
    exclude_candidates,
    exclude_indices,
)
from agents.core.grid import COVERED_STATE, OBSTACLE_STATE, UNCOVERED_STATE, CoverageModel
from agents.core.theta_star import plan_to_nearest, plan_to_nearest_indices

UPDATES = st.lists(
    st.tuples(st.sampled_from(["covered", "obstacle"]), st.integers(-1, 12), st.integers(-1, 12)),
    max_size=120,
)


def scan_frontier(grid: np.ndarray) -> list[int]:
    """Covered cells with an uncovered 4-neighbour, by a scan of every cell (flat, sorted)."""
    rows, cols = grid.shape
    out = []
    for r in range(rows):
        for c in range(cols):
            if grid[r, c] != COVERED_STATE:
                continue
            around = ((r, c + 1), (r - 1, c), (r, c - 1), (r + 1, c))
            if any(
                0 <= a < rows and 0 <= b < cols and grid[a, b] == UNCOVERED_STATE for a, b in around
            ):
                out.append(r * cols + c)
    return out


@settings(max_examples=300, deadline=None)
@given(
    updates=UPDATES,
    shape=st.tuples(st.integers(1, 12), st.integers(1, 12)),
    rules=st.lists(st.sampled_from([RELAXED, STRICT]), min_size=1, max_size=3),
    every=st.integers(1, 6),
)
def test_incremental_structures_equal_a_scan_after_random_updates(
    updates: list, shape: tuple[int, int], rules: list[str], every: int
) -> None:
    model = CoverageModel(shape)
    for k, (op, r, c) in enumerate(updates):
        if op == "covered":
            model.mark_covered((r, c))
        else:
            model.mark_obstacle((r, c))
        if k % every:  # several updates between queries: cells join, leave and join again
            continue
        check(model, rules[k % len(rules)])  # a change of rule starts the corners afresh
    check(model, rules[0])


CELLS = st.lists(st.tuples(st.integers(-1, 12), st.integers(-1, 12)), max_size=6)


@settings(max_examples=300, deadline=None)
@given(
    ticks=st.lists(st.lists(st.tuples(CELLS, CELLS), max_size=8), max_size=6),
    shape=st.tuples(st.integers(1, 12), st.integers(1, 12)),
    rule=st.sampled_from([RELAXED, STRICT]),
)
def test_mark_many_is_the_model_of_one_peer_at_a_time(
    ticks: list, shape: tuple[int, int], rule: str
) -> None:
    """A tick's peers (each: the cells it covered, the obstacles it sensed) taken in at once,
    covered cells first, give the model of taking them in peer by peer."""
    bulk, one = CoverageModel(shape), CoverageModel(shape)
    for peers in ticks:
        bulk.mark_many(
            [c for cells, _ in peers for c in cells], [o for _, obs in peers for o in obs]
        )
        for cells, obstacles in peers:
            for cell in cells:
                one.mark_covered(cell)
            one.merge_obstacles(obstacles)
        assert np.array_equal(bulk.grid, one.grid)
        check(bulk, rule)  # its frontier, mask, count and corners are a scan's


@settings(max_examples=200, deadline=None)
@given(
    ticks=st.lists(
        st.tuples(
            st.lists(st.tuples(st.integers(-2, 13), st.integers(-2, 13)), min_size=16, max_size=60),
            st.lists(st.tuples(st.integers(-2, 13), st.integers(-2, 13)), max_size=20),
        ),
        max_size=5,
    ),
    shape=st.tuples(st.integers(1, 12), st.integers(1, 12)),
)
def test_the_compiled_mark_many_is_the_loop(ticks: list, shape: tuple[int, int]) -> None:
    """A large tick (the compiled kernel's case) gives the model, its frontier, its count, its
    version and its log of changed cells of marking the cells one by one."""
    bulk, one = CoverageModel(shape), CoverageModel(shape)
    for cells, obstacles in ticks:
        bulk.mark_many(cells, obstacles)
        for cell in cells:
            one.mark_covered(cell)
        for cell in obstacles:
            one.mark_obstacle(cell)
        assert np.array_equal(bulk.grid, one.grid)
        assert np.array_equal(bulk.padded, one.padded)
        assert np.array_equal(bulk.covered, one.covered)
        assert bulk.covered_count() == one.covered_count()
        assert bulk.version == one.version
        assert bulk.frontier_indices().tolist() == one.frontier_indices().tolist()
        assert np.array_equal(bulk.take_changed(), one.take_changed())


@settings(max_examples=200, deadline=None)
@given(
    entries=st.lists(
        st.tuples(
            st.tuples(st.integers(-2, 13), st.integers(-2, 13)),
            st.lists(st.tuples(st.integers(-2, 13), st.integers(-2, 13)), max_size=4),
        ),
        min_size=1,
        max_size=20,
    ),
    left_out=st.sets(st.integers(0, 19), max_size=4),
    shape=st.tuples(st.integers(1, 12), st.integers(1, 12)),
)
def test_marking_all_entries_but_some_is_marking_the_others(
    entries: list, left_out: set[int], shape: tuple[int, int]
) -> None:
    """Entries (a peer's cell, what it sensed) laid flat and marked but those in `skip` give
    the model of marking only the others."""
    kept = [e for p, e in enumerate(entries) if p not in left_out]
    cells = np.array([v for cell, _ in entries for v in cell], dtype=np.int64)
    seen = np.array([v for _, obs in entries for o in obs for v in o], dtype=np.int64)
    owner = np.array([p for p, (_, obs) in enumerate(entries) for _ in obs], dtype=np.int64)
    skip = np.array(sorted(left_out), dtype=np.int64)
    flat, one = CoverageModel(shape), CoverageModel(shape)
    flat.mark_many_flat(cells, seen, owner, skip)
    one.mark_many_flat(
        np.array([v for cell, _ in kept for v in cell], dtype=np.int64),
        np.array([v for _, obs in kept for o in obs for v in o], dtype=np.int64),
    )
    assert np.array_equal(flat.padded, one.padded)
    assert flat.covered_count() == one.covered_count()
    assert flat.version == one.version
    assert flat.frontier_indices().tolist() == one.frontier_indices().tolist()
    assert np.array_equal(flat.take_changed(), one.take_changed())


def check(model: CoverageModel, rule: str) -> None:
    cols = model.shape[1]
    grid = model.grid.copy()
    walled = np.pad(grid, 1, constant_values=OBSTACLE_STATE)
    assert np.array_equal(model.padded, walled)
    assert np.array_equal(model.covered, grid == COVERED_STATE)
    assert model.covered_count() == int((grid == COVERED_STATE).sum())
    frontier = scan_frontier(grid)
    assert model.frontier_indices().tolist() == frontier
    assert model.frontier() == [divmod(i, cols) for i in frontier]
    threshold = 2 if rule == STRICT else 1
    corners = [i for i in frontier if corner_score(model, divmod(i, cols)) >= threshold]
    assert backtracking_indices(model, rule).tolist() == corners


@settings(max_examples=100, deadline=None)
@given(
    cols=st.integers(1, 8),
    points=st.lists(st.integers(0, 63), unique=True),
    sweeping=st.lists(st.tuples(st.integers(-2, 9), st.integers(-2, 9)), max_size=3),
    claimed=st.lists(st.tuples(st.integers(-2, 9), st.integers(-2, 9)), max_size=3),
    occupied=st.sets(st.tuples(st.integers(-2, 9), st.integers(-2, 9)), max_size=3),
)
def test_exclude_indices_equals_exclude_candidates(
    cols: int, points: list[int], sweeping: list, claimed: list, occupied: set
) -> None:
    points = sorted(points)
    cells = [divmod(i, cols) for i in points]
    kept = exclude_candidates(cells, sweeping=sweeping, claimed=claimed, occupied=occupied)
    flat = exclude_indices(
        np.asarray(points, dtype=np.int64),
        cols,
        sweeping=sweeping,
        claimed=claimed,
        occupied=occupied,
    )
    assert [divmod(i, cols) for i in flat.tolist()] == kept


def test_plan_to_flat_goals_is_the_plan_to_the_same_cells() -> None:
    passable = np.ones((12, 15), dtype=bool)
    passable[3:9, 6] = False
    goals = [(2, 13), (10, 11), (11, 2)]
    flat = np.array([r * 15 + c for r, c in goals], dtype=np.int64)
    assert plan_to_nearest_indices(passable, (5, 1), flat) == plan_to_nearest(
        passable, (5, 1), goals
    )
    assert plan_to_nearest_indices(passable, (5, 1), flat[:0]) is None


@settings(max_examples=100, deadline=None)
@given(updates=UPDATES, shape=st.tuples(st.integers(1, 6), st.integers(1, 6)))
def test_cell_queries_read_the_state_with_outside_as_wall(updates: list, shape: tuple) -> None:
    model = CoverageModel(shape)
    for op, r, c in updates:
        (model.mark_covered if op == "covered" else model.mark_obstacle)((r, c))
    for r in range(-2, shape[0] + 2):
        for c in range(-2, shape[1] + 2):
            inside = 0 <= r < shape[0] and 0 <= c < shape[1]
            state = int(model.grid[r, c]) if inside else OBSTACLE_STATE
            assert model.is_covered((r, c)) == (state == COVERED_STATE)
            assert model.is_obstacle((r, c)) == (state == OBSTACLE_STATE)
            assert model.is_uncovered((r, c)) == (state == UNCOVERED_STATE)
            assert model.is_blocked((r, c)) == (state != UNCOVERED_STATE)


def test_corners_follow_a_long_sweep_on_a_large_model() -> None:
    # past the change log's cap the corners are computed afresh, below it locally: both agree
    rng = np.random.default_rng(3)
    model = CoverageModel((60, 70))
    for step in range(1500):
        r, c = (int(x) for x in rng.integers(0, (60, 70)))
        if rng.random() < 0.15:
            model.mark_obstacle((r, c))
        else:
            model.mark_covered((r, c))
        if step % int(rng.integers(1, 400)) == 0:
            check(model, RELAXED)
    check(model, RELAXED)
