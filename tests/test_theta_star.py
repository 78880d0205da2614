"""Theta* with multi-goals (paper Alg. 1, Eq. 5): drawn maps, and guarantees on random ones."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from agents.core import _theta_kernels, theta_star
from agents.core.grid import Cell
from agents.core.line_of_sight import has_line_of_sight
from agents.core.theta_star import (
    Plan,
    astar_8_connected_cost,
    plan_single_goal,
    plan_to_nearest,
)
from deploy.bench_planner import format_planner_table, naive_theta_star, run_planner_bench


def parse(drawing: str) -> tuple[np.ndarray, Cell, list[Cell]]:
    """`#` blocked, `.` passable, `S` start, `G` goals (row-major order)."""
    lines = [line.strip() for line in drawing.strip().splitlines()]
    passable = np.array([[ch != "#" for ch in line] for line in lines], dtype=bool)
    cells = [(r, c, ch) for r, line in enumerate(lines) for c, ch in enumerate(line)]
    (start,) = [(r, c) for r, c, ch in cells if ch == "S"]
    goals = [(r, c) for r, c, ch in cells if ch == "G"]
    return passable, start, goals


def path_length(waypoints: tuple[Cell, ...]) -> float:
    return sum(math.dist(a, b) for a, b in zip(waypoints, waypoints[1:], strict=False))


OPEN_ROOM = """
    S.....
    ......
    ......
    .....G
"""
WALL_WITH_GAP = """
    .......
    S......
    ######.
    .......
    G......
"""
U_TURN = """
    S.......
    #######.
    G.......
"""
NEARER_BY_PATH = """
    S#G
    .#.
    .#.
    .#.
    G#.
    ...
"""


@pytest.mark.parametrize(
    ("drawing", "waypoints"),
    [
        pytest.param(OPEN_ROOM, ((0, 0), (3, 5)), id="open_room"),
        # Through the gap's corner cell; each bend grazes one wall corner, never squeezes.
        pytest.param(WALL_WITH_GAP, ((1, 0), (1, 5), (2, 6), (3, 5), (4, 0)), id="wall_gap"),
        pytest.param(U_TURN, ((0, 0), (0, 6), (1, 7), (2, 6), (2, 0)), id="u_turn"),
        # (0, 2) is 2 away in a straight line but ~10.8 around the wall; (4, 0) is 4 away.
        pytest.param(NEARER_BY_PATH, ((0, 0), (4, 0)), id="nearer_by_path"),
    ],
)
def test_exact_waypoints_on_drawn_maps(drawing: str, waypoints: tuple[Cell, ...]) -> None:
    passable, start, goals = parse(drawing)
    plan = plan_to_nearest(passable, start, goals)
    assert plan is not None
    assert plan.waypoints == waypoints
    assert plan.goal == waypoints[-1]
    assert plan.cost == pytest.approx(path_length(waypoints), abs=1e-9)
    assert plan.expanded > 0
    assert plan == naive_theta_star(passable, start, goals)


def test_unreachable_goal_gives_none() -> None:
    passable, start, goals = parse("""
        S.#G
        ..#.
    """)
    assert plan_to_nearest(passable, start, goals) is None
    assert plan_single_goal(passable, start, goals[0]) is None
    assert astar_8_connected_cost(passable, start, goals) is None


def test_corner_squeeze_is_no_way_through() -> None:
    passable, start, goals = parse("""
        S#
        #G
    """)
    assert plan_to_nearest(passable, start, goals) is None


def test_start_equal_to_goal() -> None:
    passable = np.ones((3, 3), dtype=bool)
    plan = plan_to_nearest(passable, (1, 1), [(0, 0), (1, 1)])
    assert plan == Plan(goal=(1, 1), waypoints=((1, 1),), cost=0.0, expanded=0)


def test_blocked_start_and_ignored_goals() -> None:
    passable, start, goals = parse("""
        S..
        .#.
        ..G
    """)
    assert plan_to_nearest(passable, (1, 1), goals) is None  # start not passable
    assert plan_to_nearest(passable, (5, 5), goals) is None  # start outside
    assert plan_to_nearest(passable, start, []) is None
    # Blocked and outside goals are ignored; repeats are harmless.
    plan = plan_to_nearest(passable, start, [(1, 1), (-1, 0), (0, 7), (2, 2), (2, 2)])
    assert plan is not None and plan.goal == (2, 2)
    assert plan_to_nearest(passable, start, [(1, 1), (3, 3)]) is None


def test_single_goal_is_the_same_search() -> None:
    passable, start, goals = parse(WALL_WITH_GAP)
    assert plan_single_goal(passable, start, goals[0]) == plan_to_nearest(passable, start, goals)


def test_rejects_a_mask_that_is_not_2d() -> None:
    with pytest.raises(ValueError, match="2-D"):
        plan_to_nearest(np.ones(5, dtype=bool), (0, 0), [(0, 1)])


# -- random maps -------------------------------------------------------------------------------


def random_case(
    rng: np.random.Generator, connected: bool = True
) -> tuple[np.ndarray, Cell, list[Cell]]:
    rows, cols = (int(x) for x in rng.integers(2, 26, 2))
    passable = rng.random((rows, cols)) > rng.uniform(0.0, 0.45)
    for _ in range(int(rng.integers(0, 4))):  # a wall with a door now and then
        if rng.random() < 0.5:
            r = int(rng.integers(rows))
            passable[r, :] = False
            passable[r, int(rng.integers(cols))] = True
        else:
            c = int(rng.integers(cols))
            passable[:, c] = False
            passable[int(rng.integers(rows)), c] = True
    free = np.argwhere(passable)
    if len(free) == 0:
        passable[0, 0] = True
        free = np.argwhere(passable)
    sr, sc = (int(x) for x in free[int(rng.integers(len(free)))])
    if connected:
        passable = _component(passable, (sr, sc))
        free = np.argwhere(passable)
    m = int(rng.integers(1, 12))
    goals = [(int(r), int(c)) for r, c in free[rng.integers(0, len(free), m)]]
    return passable, (sr, sc), goals


def _component(passable: np.ndarray, start: Cell) -> np.ndarray:
    """Cells reachable from start by 4-moves (a subset of what the 8-moves reach)."""
    rows, cols = passable.shape
    seen = np.zeros_like(passable)
    seen[start] = True
    stack = [start]
    while stack:
        r, c = stack.pop()
        for nr, nc in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
            if 0 <= nr < rows and 0 <= nc < cols and passable[nr, nc] and not seen[nr, nc]:
                seen[nr, nc] = True
                stack.append((nr, nc))
    return seen


def assert_guarantees(passable: np.ndarray, start: Cell, goals: list[Cell], plan: Plan) -> None:
    assert plan.waypoints[0] == start
    assert plan.goal == plan.waypoints[-1]
    assert plan.goal in goals
    assert len(set(plan.waypoints)) == len(plan.waypoints)
    for a, b in zip(plan.waypoints, plan.waypoints[1:], strict=False):
        assert has_line_of_sight(passable, a, b), (a, b)
    assert plan.cost == pytest.approx(path_length(plan.waypoints), abs=1e-9)
    assert plan.cost >= math.dist(start, plan.goal) - 1e-9
    reference = astar_8_connected_cost(passable, start, goals)
    assert reference is not None
    assert plan.cost <= reference + 1e-9  # never longer than the 8-connected optimum


def test_guarantees_on_random_connected_maps() -> None:
    rng = np.random.default_rng(7)
    for _ in range(400):
        passable, start, goals = random_case(rng)
        plan = plan_to_nearest(passable, start, goals)
        assert plan is not None
        assert_guarantees(passable, start, goals, plan)
        # The nearest goal: none is closer in a straight line than the chosen one's plan.
        assert plan.cost >= min(math.dist(start, g) for g in goals) - 1e-9


def test_reachability_matches_astar_on_random_disconnected_maps() -> None:
    rng = np.random.default_rng(8)
    for _ in range(300):
        passable, start, goals = random_case(rng, connected=False)
        plan = plan_to_nearest(passable, start, goals)
        reachable = astar_8_connected_cost(passable, start, goals)
        assert (plan is None) == (reachable is None)
        if plan is not None:
            assert_guarantees(passable, start, goals, plan)


def test_same_result_as_the_naive_textbook_theta_star() -> None:
    rng = np.random.default_rng(9)
    for _ in range(300):
        passable, start, goals = random_case(rng, connected=bool(rng.random() < 0.7))
        plan = plan_to_nearest(passable, start, goals)
        naive = naive_theta_star(passable, start, goals)
        assert (plan is None) == (naive is None)
        if plan is None or naive is None:
            continue
        assert plan.goal == naive.goal or abs(plan.cost - naive.cost) <= 1e-9
        assert plan.cost == pytest.approx(naive.cost, abs=1e-9)
        # Same algorithm and tie-breaking: in fact the very same search.
        assert plan == naive


def test_result_depends_on_the_inputs_only() -> None:
    rng = np.random.default_rng(10)
    cases = [random_case(rng) for _ in range(40)]
    first = [plan_to_nearest(*case) for case in cases]
    shuffled = []
    for passable, start, goals in cases:
        order = rng.permutation(len(goals))
        shuffled.append(plan_to_nearest(passable, start, [goals[i] for i in order] * 2))
    assert shuffled == first
    big = np.ones((60, 70), dtype=bool)  # another grid size in between: scratch is reused
    plan_to_nearest(big, (0, 0), [(59, 69)])
    assert [plan_to_nearest(*case) for case in cases] == first


def test_distance_transform_gives_the_same_plans(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(11)
    cases = [random_case(rng) for _ in range(60)]
    brute_force = [plan_to_nearest(*case) for case in cases]
    monkeypatch.setattr(theta_star, "_DT_AFTER_PER_CELL", 0)  # from the first cell on
    assert [plan_to_nearest(*case) for case in cases] == brute_force


def test_goal_distance_transform_is_exact() -> None:
    rng = np.random.default_rng(12)
    for _ in range(200):
        rows, cols = (int(x) for x in rng.integers(1, 30, 2))
        m = int(rng.integers(1, 25))
        goal_r = rng.integers(0, rows, m).astype(np.int64)
        goal_c = rng.integers(0, cols, m).astype(np.int64)
        dist2 = np.zeros(rows * cols, dtype=np.int64)
        _theta_kernels.goal_distance_transform(rows, cols, goal_r, goal_c, dist2)
        r, c = np.divmod(np.arange(rows * cols), cols)
        expected = ((r[:, None] - goal_r) ** 2 + (c[:, None] - goal_c) ** 2).min(axis=1)
        np.testing.assert_array_equal(dist2, expected)


def test_plan_holds_plain_python_values() -> None:
    passable, start, goals = parse(U_TURN)
    plan = plan_to_nearest(passable, start, goals)
    assert plan is not None
    assert type(plan.cost) is float and type(plan.expanded) is int
    assert all(type(v) is int for cell in plan.waypoints for v in cell)


def test_bench_reports_every_row_as_json() -> None:
    result = run_planner_bench(
        sizes=(24,), goal_counts=(1, 5), quick=True, seed=3, measure_cold_compile=False
    )
    assert json.loads(json.dumps(result)) == result
    assert result["seed"] == 3
    assert [(e["size"], e["goals"]) for e in result["entries"]] == [(24, 1), (24, 5)]
    for entry in result["entries"]:
        assert entry["naive_same_result"] is True
        assert entry["multi_goal_ms"] > 0 and entry["speedup_vs_single_goal"] > 0
    assert "x naive" in format_planner_table(result)
