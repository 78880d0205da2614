"""Whole missions in-process (`sim_world.simulator.simulate`): property and simulation layers.

Every run is checked from its events (enough to check every invariant
offline): no two robots in one cell at any tick, no swap, no chain, every move between
8-adjacent free cells without squeezing between two obstacles; no goal held by two robots; every
Theta* plan starts at the robot, ends at its goal, costs the sum of its segments, sees along every
segment over M, and is no longer than an 8-connected A* over the same cells.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from unittest import mock

import numpy as np
import pytest

import agents.planner_backtrack as backtrack_module
import agents.protocol_lockstep as lockstep_module
from agents.core.line_of_sight import has_line_of_sight
from agents.core.theta_star import astar_8_connected_cost
from agents.protocol import RobotProtocol
from deploy.scenario import build_scenario
from sim_world import scheduler as scheduler_module
from sim_world.map_files import parse_ascii_map
from sim_world.maps import GridMap, largest_component_mask, random_starts, reachable_mask
from sim_world.simulator import SimOptions, SimOutcome, simulate

Cell = tuple[int, int]
# Events that end a robot's hold on its goal (agents/planner.py); a new "backtrack" replaces it.
HOLD_ENDS = frozenset({"arrived", "goal_lost", "claim_lost", "yield", "replan_blocked"})


# -- running with probes ---------------------------------------------------------------------


@dataclass
class PlanCall:
    passable: np.ndarray
    start: Cell
    goals: tuple[Cell, ...]
    plan: object  # Plan | None


@dataclass
class Probe:
    """What a run looked like from inside: the robots, their goals after every tick, the plans."""

    robots: list[RobotProtocol] = field(default_factory=list)
    goals_after: dict[int, dict[int, Cell | None]] = field(default_factory=dict)
    plans: list[PlanCall] = field(default_factory=list)


@contextmanager
def probing() -> Iterator[Probe]:
    probe = Probe()
    real_plan = backtrack_module.plan_to_nearest_indices

    def make_robot(*args: object, **kwargs: object) -> RobotProtocol:
        robot = RobotProtocol(*args, **kwargs)
        probe.robots.append(robot)
        return robot

    def record_plan(passable: np.ndarray, start: Cell, goals: np.ndarray) -> object:
        plan = real_plan(passable, start, goals)
        cols = passable.shape[1]
        cells = tuple(divmod(int(i), cols) for i in goals)  # the goals are flat indices
        probe.plans.append(PlanCall(np.array(passable, dtype=bool), tuple(start), cells, plan))
        return plan

    with (
        mock.patch.object(scheduler_module, "RobotProtocol", make_robot),
        mock.patch.object(backtrack_module, "plan_to_nearest_indices", record_plan),
    ):
        yield probe


def run(
    grid_map: GridMap, starts: list[Cell], options: SimOptions | None = None
) -> tuple[SimOutcome, Probe]:
    with probing() as probe:

        def on_tick(tick: int, monitor: object) -> None:
            probe.goals_after[tick - 1] = {b.robot: b.planner.goal for b in probe.robots}

        outcome = simulate(grid_map, starts, options or SimOptions(), on_tick=on_tick)
    assert len(probe.robots) == len(starts), "the probe did not see the team being built"
    return outcome, probe


# -- invariants from the events --------------------------------------------------------------


def positions_by_tick(outcome: SimOutcome, free: np.ndarray) -> dict[int, dict[int, Cell]]:
    """Replay the move events; check every move on the way. {tick: positions at its start}."""
    events = outcome.events
    pos = {e["robot"]: tuple(e["cell"]) for e in events if e["event"] == "start"}
    assert len(set(pos.values())) == len(pos)
    moves: dict[int, list[dict]] = {}
    for e in events:
        if e["event"] == "move":
            moves.setdefault(e["tick"], []).append(e)
    last_tick = max((e["tick"] for e in events), default=0)
    history = {}
    rows, cols = free.shape
    for tick in range(last_tick + 1):
        history[tick] = dict(pos)
        at_start = dict(pos)
        occupied_at_start = {c: r for r, c in at_start.items()}
        entered: set[Cell] = set()
        for e in moves.get(tick, []):
            src, dst = tuple(e["src"]), tuple(e["dst"])
            assert e["granted"], f"refused move {e}"
            robot = e["robot"]
            assert at_start[robot] == src, f"move from a cell the robot is not in: {e}"
            dr, dc = dst[0] - src[0], dst[1] - src[1]
            assert max(abs(dr), abs(dc)) == 1, f"not 8-adjacent: {e}"
            assert 0 <= dst[0] < rows and 0 <= dst[1] < cols and free[dst], f"into an obstacle: {e}"
            if dr and dc:
                assert free[src[0] + dr, src[1]] or free[src[0], src[1] + dc], f"squeeze: {e}"
            holder = occupied_at_start.get(dst)
            assert holder is None, f"tick {tick}: robot {robot} enters the cell of robot {holder}"
            assert dst not in entered, f"tick {tick}: two robots enter {dst}"
            entered.add(dst)
            pos[robot] = dst
        cells = list(pos.values())
        assert len(cells) == len(set(cells)), f"tick {tick}: two robots share a cell: {pos}"
        for robot, dst in pos.items():  # no swap: A->B and B->A in one tick
            src = at_start[robot]
            if src != dst:
                other = occupied_at_start.get(dst)
                assert other is None or pos[other] != src, f"tick {tick}: swap {robot}<->{other}"
    history[last_tick + 1] = dict(pos)
    return history


def holds_by_tick(
    outcome: SimOutcome, history: dict[int, dict[int, Cell]]
) -> dict[int, dict[int, Cell]]:
    """Who holds which goal after each tick, from the brain events alone."""
    holds: dict[int, Cell] = {}
    by_tick: dict[int, dict[int, Cell]] = {}
    brain_events = [
        e for e in outcome.events if e["robot"] != 0 and e["event"] not in ("move", "start")
    ]
    ticks = sorted({e["tick"] for e in outcome.events})
    i = 0
    for tick in ticks:
        while i < len(brain_events) and brain_events[i]["tick"] <= tick:
            e = brain_events[i]
            i += 1
            robot = e["robot"]
            if e["event"] == "backtrack":
                goal = tuple(e["goal"])
                if goal == history[e["tick"]][robot]:  # a new region right here: nothing held
                    holds.pop(robot, None)
                else:
                    holds[robot] = goal
            elif e["event"] in HOLD_ENDS:
                holds.pop(robot, None)
        by_tick[tick] = dict(holds)
    return by_tick


def check_goal_holds(
    outcome: SimOutcome, probe: Probe, history: dict[int, dict[int, Cell]]
) -> None:
    # From the brains themselves, after every tick.
    for tick, goals in probe.goals_after.items():
        held = [g for g in goals.values() if g is not None]
        assert len(held) == len(set(held)), f"tick {tick}: a goal held by two robots: {goals}"
    # From the events alone (offline check), and they agree with the brains.
    from_events = holds_by_tick(outcome, history)
    for tick, holds in from_events.items():
        assert len(set(holds.values())) == len(holds), f"tick {tick}: shared goal {holds}"
        if tick in probe.goals_after:
            brains = {r: g for r, g in probe.goals_after[tick].items() if g is not None}
            assert holds == brains, f"tick {tick}: events say {holds}, brains hold {brains}"


def _segments(waypoints: tuple[Cell, ...]) -> float:
    return sum(math.dist(a, b) for a, b in zip(waypoints, waypoints[1:], strict=False))


def check_plans(
    outcome: SimOutcome, probe: Probe, free: np.ndarray, history: dict[int, dict[int, Cell]]
) -> int:
    """Every Theta* call of the run against an 8-connected A* over the same cells."""
    for call in probe.plans:
        assert not (call.passable & ~free).any(), "M contains a cell that is not free floor"
        reference = astar_8_connected_cost(call.passable, call.start, call.goals)
        plan = call.plan
        if plan is None:
            assert reference is None, f"Theta* found no path from {call.start}, A* did"
            continue
        wps = tuple(plan.waypoints)
        assert wps[0] == call.start and wps[-1] == plan.goal
        assert plan.goal in call.goals
        assert all(call.passable[w] for w in wps)
        for a, b in zip(wps, wps[1:], strict=False):
            assert has_line_of_sight(call.passable, a, b), f"no line of sight {a}->{b} over M"
        assert plan.cost == pytest.approx(_segments(wps), abs=1e-9)
        assert reference is not None
        assert plan.cost <= reference + 1e-9, f"Theta* {plan.cost} longer than A* {reference}"
        assert plan.cost >= math.dist(call.start, plan.goal) - 1e-9
    # The plans the events report are plans the planner made, from the robot's cell.
    found = [c for c in probe.plans if c.plan is not None]
    backtracks = [e for e in outcome.events if e["event"] == "backtrack"]
    assert len(found) >= len(backtracks)
    for e in backtracks:
        wps = tuple(tuple(w) for w in e["waypoints"])
        assert wps[0] == history[e["tick"]][e["robot"]], f"plan does not start at the robot: {e}"
        assert wps[-1] == tuple(e["goal"])
        assert e["cost"] == pytest.approx(_segments(wps), abs=1e-5)
        assert any(tuple(c.plan.waypoints) == wps for c in found)
    return len(backtracks)


def check_mission(outcome: SimOutcome, probe: Probe, free: np.ndarray) -> None:
    result = outcome.result
    state = {
        r: (b.planner.mode, b.planner.cell, b.planner.goal)
        for r, b in sorted(outcome.robots.items())
    }
    stalled = [e for e in outcome.events if e["event"] == "stalled"]
    assert result["collisions"] == 0, result["refusals"]
    assert result["coverage"] == 1.0, (
        f"coverage {result['coverage']} after {result['ticks']} ticks, stalled={bool(stalled)}, "
        f"robots (mode, cell, goal): {state}"
    )
    assert result["covered_cells"] == result["reachable_cells"]
    assert result["finished"] is True, (
        f"full coverage but the team never finished (stalled={bool(stalled)} at tick "
        f"{result['ticks']}); robots (mode, cell, goal): {state}"
    )
    assert outcome.events[-1]["event"] == "end" and outcome.events[-1]["finished"] is True
    assert not any(e["event"] in ("stalled", "move_refused") for e in outcome.events)
    history = positions_by_tick(outcome, free)
    # the world agrees with the replay
    assert history[max(history)] == dict(outcome.world.positions)
    check_goal_holds(outcome, probe, history)
    check_plans(outcome, probe, free, history)
    # every reachable cell was visited by some robot (from the replay, not the monitor)
    visited = np.zeros_like(free)
    for positions in history.values():
        for cell in positions.values():
            visited[cell] = True
    starts = list(history[0].values())
    assert (visited == reachable_mask(free, starts)).all()


# -- property: random connected maps ---------------------------------------------------------


def random_case(seed: int) -> tuple[GridMap, list[Cell]]:
    rng = np.random.default_rng(seed)
    rows, cols = (int(x) for x in rng.integers(12, 21, size=2))
    density = float(rng.uniform(0.1, 0.35))
    free = largest_component_mask(rng.random((rows, cols)) > density)
    cells = np.argwhere(free)
    n = int(rng.integers(1, 9))
    picks = rng.choice(len(cells), size=min(n, len(cells)), replace=False)
    starts = [(int(r), int(c)) for r, c in cells[picks]]
    return GridMap(name=f"random{seed}", free=free, source=f"seed:{seed}"), starts


@pytest.mark.parametrize("seed", range(30))
def test_random_connected_map_is_covered_safely(seed: int) -> None:
    grid_map, starts = random_case(seed)
    outcome, probe = run(grid_map, starts)
    check_mission(outcome, probe, np.asarray(grid_map.free))


def maze_case(seed: int) -> tuple[GridMap, list[Cell]]:
    """A one-cell-wide maze (recursive backtracker) with a few walls knocked out, 2..5 robots."""
    rng = np.random.default_rng(10_000 + seed)
    h, w = (int(x) for x in rng.integers(3, 8, size=2))
    free = np.zeros((2 * h + 1, 2 * w + 1), dtype=bool)
    free[1, 1] = True
    seen = {(0, 0)}
    stack = [(0, 0)]
    while stack:
        r, c = stack[-1]
        options = [
            (r + dr, c + dc)
            for dr, dc in ((0, 1), (1, 0), (0, -1), (-1, 0))
            if 0 <= r + dr < h and 0 <= c + dc < w and (r + dr, c + dc) not in seen
        ]
        if not options:
            stack.pop()
            continue
        nr, nc = options[int(rng.integers(len(options)))]
        seen.add((nr, nc))
        free[2 * nr + 1, 2 * nc + 1] = True
        free[r + nr + 1, c + nc + 1] = True
        stack.append((nr, nc))
    for _ in range(int(rng.integers(0, 5))):
        free[int(rng.integers(1, 2 * h)), int(rng.integers(1, 2 * w))] = True
    free = largest_component_mask(free)
    cells = np.argwhere(free)
    picks = rng.choice(len(cells), size=int(rng.integers(2, 6)), replace=False)
    starts = [(int(r), int(c)) for r, c in cells[picks]]
    return GridMap(name=f"maze{seed}", free=free, source=f"maze-seed:{seed}"), starts


@pytest.mark.parametrize("seed", range(12))
def test_random_one_cell_maze_is_covered_safely(seed: int) -> None:
    grid_map, starts = maze_case(seed)
    outcome, probe = run(grid_map, starts)
    check_mission(outcome, probe, np.asarray(grid_map.free))


@pytest.mark.parametrize("seed", range(0, 30, 3))
def test_improved_strategy_covers_random_maps_safely(seed: int) -> None:
    grid_map, starts = random_case(seed)
    outcome, probe = run(grid_map, starts, SimOptions(strategy="improved"))
    check_mission(outcome, probe, np.asarray(grid_map.free))


@pytest.mark.parametrize("seed", range(0, 12, 3))
def test_improved_strategy_covers_one_cell_mazes_safely(seed: int) -> None:
    grid_map, starts = maze_case(seed)
    outcome, probe = run(grid_map, starts, SimOptions(strategy="improved"))
    check_mission(outcome, probe, np.asarray(grid_map.free))


def test_random_cases_span_team_sizes_and_need_backtracking() -> None:
    sizes = {len(random_case(seed)[1]) for seed in range(30)}
    assert sizes == set(range(1, 9))
    grid_map, starts = random_case(3)
    outcome, _ = run(grid_map, starts)
    assert any(e["event"] == "backtrack" for e in outcome.events)


# -- drawn maps ------------------------------------------------------------------------------

CORRIDOR = """
###########
#.........#
###########
"""

# One-cell corridor with a dead end to the north-east and a side pocket off its middle; the
# robots start at the two ends of the long run.
DEAD_END_AND_POCKET = """
##########
#.......##
#.#####..#
#.#####.##
#.......##
#####.####
#####.####
##########
"""

CORRIDOR_WITH_ROOMS = """
#############
#...#####...#
#...........#
#...#####...#
#############
"""

T_JUNCTION = """
###########
#.........#
#####.#####
#####.#####
#####.#####
###########
"""


# Found by the searches behind this file; each of these three is a liveness bug of the brain
# (see the test ids): the team must still finish (docs/design.md section 5, item 7).

# Robot 1 gives up a goal that idle robot 2 blocks and skips it for 8*patience ticks; robot 2
# covers the rest, but robot 1 never re-checks after the skip expires: never settled, never done.
SHORT_CORRIDOR = """
#######
#.....#
#######
"""

# Robot 4 stands idle in a dead end right below the last uncovered corner; robot 3 (below it)
# holds the claim on that corner but can never pass robot 4, and Eq. 4 keeps robot 4 from taking
# the claimed goal itself: the claim is renewed for ever and (3,1) is never covered.
DEAD_END_QUEUE = """
######
#....#
####.#
#..#.#
##.#.#
##.#.#
##.#.#
#....#
######
"""

# Robots 3 and 4 both step aside (yield) and each one's sidestep target is the other's cell;
# a blocked *yielding* robot never gives up, so both wait for ever and (5,2) is never covered.
CROSSED_YIELDS = """
#####
#...#
###.#
#...#
#.###
#..##
#####
"""


def _free(drawing: str) -> np.ndarray:
    return parse_ascii_map(drawing.strip() + "\n")


@pytest.mark.parametrize(
    ("drawing", "starts"),
    [
        pytest.param(CORRIDOR, [(1, 1), (1, 9)], id="corridor_head_on"),
        pytest.param(CORRIDOR, [(1, 4), (1, 5)], id="corridor_back_to_back"),
        pytest.param(DEAD_END_AND_POCKET, [(1, 1), (4, 7)], id="dead_end_and_side_pocket"),
        pytest.param(DEAD_END_AND_POCKET, [(6, 5), (1, 1), (2, 8)], id="three_in_dead_ends"),
        pytest.param(CORRIDOR_WITH_ROOMS, [(2, 5), (2, 7)], id="corridor_between_rooms"),
        pytest.param(T_JUNCTION, [(1, 1), (1, 9), (4, 5)], id="t_junction_three_ends"),
        pytest.param(SHORT_CORRIDOR, [(1, 4), (1, 2)], id="corridor_idle_teammate_in_the_way"),
        pytest.param(T_JUNCTION, [(1, 8), (1, 6)], id="t_junction_idle_teammate_in_the_way"),
        pytest.param(
            DEAD_END_QUEUE, [(1, 1), (6, 2), (1, 3), (3, 2)], id="dead_end_queue_behind_idle_robot"
        ),
        pytest.param(CROSSED_YIELDS, [(1, 2), (1, 1), (3, 3), (5, 1)], id="crossed_yields"),
    ],
)
def test_corridors_finish_without_collision(drawing: str, starts: list[Cell]) -> None:
    free = _free(drawing)
    outcome, probe = run(GridMap(name="drawn", free=free, source="test"), starts)
    check_mission(outcome, probe, free)
    assert outcome.result["unreachable_cells"] == 0


UNREACHABLE_ROOM = """
##########
#....#...#
#....#...#
#....#...#
##########
"""


def test_unreachable_region_is_reported_not_failed() -> None:
    free = _free(UNREACHABLE_ROOM)
    outcome, probe = run(GridMap(name="split", free=free, source="test"), [(1, 1), (3, 4)])
    check_mission(outcome, probe, free)
    result = outcome.result
    assert result["unreachable_cells"] == 9
    assert result["reachable_cells"] == int(free.sum()) - 9
    assert result["coverage"] == 1.0
    assert not outcome.monitor.covered[1:4, 6:9].any()


BOXED = """
#######
#.#...#
###...#
#.....#
#######
"""


def test_robot_alone_in_a_one_cell_pocket() -> None:
    # Robot 1 starts in a sealed single cell (1,1): its part is done at once; robot 2 sweeps
    # the rest. Both parts are reachable from some start.
    free = _free(BOXED)
    outcome, probe = run(GridMap(name="boxed", free=free, source="test"), [(1, 1), (3, 1)])
    check_mission(outcome, probe, free)
    assert outcome.result["unreachable_cells"] == 0
    rec = outcome.result["robots"][0]
    assert rec["path_length"] == 0.0 and rec["end"] == [1, 1]


POCKET_MOUTH = """
######
#.####
#....#
#....#
######
"""


def test_robot_boxed_in_a_pocket_by_a_teammate() -> None:
    # Robot 2 starts in a dead-end pocket whose only exit is robot 1's cell.
    free = _free(POCKET_MOUTH)
    outcome, probe = run(GridMap(name="mouth", free=free, source="test"), [(2, 1), (1, 1)])
    check_mission(outcome, probe, free)


def test_single_free_cell_map() -> None:
    free = _free("###\n#.#\n###")
    outcome, probe = run(GridMap(name="one", free=free, source="test"), [(1, 1)])
    check_mission(outcome, probe, free)
    assert outcome.result["total_path_length"] == 0.0


# -- determinism, corner rule, built-in figures ----------------------------------------------


def _without_wall_time(result: dict) -> dict:
    return {k: v for k, v in result.items() if k != "wall_time_s"}


@pytest.mark.parametrize("seed", [4, 11])
def test_same_scenario_same_trace(seed: int) -> None:
    grid_map, starts = random_case(seed)
    first = simulate(grid_map, starts, SimOptions(seed=seed))
    second = simulate(grid_map, starts, SimOptions(seed=seed))
    assert first.events == second.events
    assert _without_wall_time(first.result) == _without_wall_time(second.result)
    assert "wall_time_s" in first.result


def test_fig6_same_trace_twice() -> None:
    scenario = build_scenario("fig6", robots=4, placement="corners")
    a = simulate(scenario.grid_map, list(scenario.starts))
    b = simulate(scenario.grid_map, list(scenario.starts))
    assert a.events == b.events
    assert _without_wall_time(a.result) == _without_wall_time(b.result)


def test_strict_corner_rule_completes_through_the_fallback() -> None:
    scenario = build_scenario("fig6", robots=4, placement="corners")
    free = np.asarray(scenario.grid_map.free)
    outcome, probe = run(scenario.grid_map, list(scenario.starts), SimOptions(corner_rule="strict"))
    check_mission(outcome, probe, free)
    assert outcome.result["corner_rule"] == "strict"
    fallbacks = sum(r["fallbacks"] for r in outcome.result["robots"])
    assert fallbacks > 0
    assert fallbacks == sum(
        1 for e in outcome.events if e["event"] == "backtrack" and e["fallback"]
    )
    # The relaxed default finds its corners without the fallback on the same map.
    relaxed = simulate(scenario.grid_map, list(scenario.starts))
    assert relaxed.result["coverage"] == 1.0
    assert sum(r["fallbacks"] for r in relaxed.result["robots"]) < fallbacks


@pytest.mark.parametrize(
    ("name", "robots", "placement"),
    [
        pytest.param("fig5", 2, "side-by-side", id="fig5_side_by_side"),
        pytest.param("fig6", 4, "corners", id="fig6_corners"),
    ],
)
def test_builtin_figures(name: str, robots: int, placement: str) -> None:
    scenario = build_scenario(name, robots=robots, placement=placement)
    free = np.asarray(scenario.grid_map.free)
    outcome, probe = run(scenario.grid_map, list(scenario.starts))
    check_mission(outcome, probe, free)
    result = outcome.result
    assert len(result["robots"]) == robots
    assert [r["start"] for r in result["robots"]] == [list(s) for s in scenario.starts]
    assert result["lower_bound"] == result["reachable_cells"] - robots
    assert result["overlap"] == pytest.approx(
        result["total_path_length"] / result["lower_bound"], abs=1e-3
    )
    # The paper's own Fig. 5 lengths (383.91 + 416.63 on a 30x30 room) are an overlap near 1.36.
    assert result["overlap"] <= 1.35, f"{name}: overlap {result['overlap']}"


def test_improved_strategy_meets_the_issue_target_on_the_warehouse() -> None:
    # Issue 5: overlap <= 1.10 and makespan <= 1.15 x ideal with 4 robots (corners: 1.073, 1.089;
    # the paper's strategy 1.167, 1.191). The sweep experiment reports every map and placement.
    scenario = build_scenario("warehouse", robots=4, placement="corners")
    result = simulate(
        scenario.grid_map, list(scenario.starts), SimOptions(strategy="improved")
    ).result
    assert result["coverage"] == 1.0
    assert result["collisions"] == 0
    assert result["overlap"] <= 1.10
    assert result["makespan"] <= 1.15 * result["lower_bound"] / 4


def test_a_dead_robots_stale_cell_does_not_block_the_survivor_standing_on_it() -> None:
    # The monitor heard robot 2 last at (1, 2); it made one more move before it died, and
    # robot 1 has since stepped onto (1, 2). The floor there is not a body (the monitor's
    # reachability once raised "start (1, 2) is an obstacle cell" and took the monitor down).
    from sim_world.monitor import GlobalModel

    free = _free("#####\n#...#\n#...#\n#####\n")
    monitor = GlobalModel(free, {1: (1, 1), 2: (1, 2)})
    monitor.robots[2].alive = False
    monitor.robots[1].cell = (1, 2)
    assert int(monitor.reachable().sum()) == 6
    monitor.robots[2].cell = (2, 3)  # where the world's log has its body
    assert int(monitor.reachable().sum()) == 5


MAZE_CORNER = "maze corner"


def _maze_corner(side: int = 129) -> GridMap:
    """The top-left `side` x `side` cells of the maze, their largest connected part: its 3-cell
    corridors and dead ends at a tenth of its floor (the whole maze takes ~25 s to simulate)."""
    from sim_world.maps import load_map

    free = largest_component_mask(load_map("maze").free[:side, :side])
    return GridMap(name=f"maze{side}", free=free, source="test")


@pytest.mark.parametrize(
    ("map_name", "robots", "strategy"),
    [
        ("fig6", 4, "paper"),
        ("office", 6, "paper"),
        ("cave", 8, "improved"),
        (MAZE_CORNER, 3, "greedy"),
    ],
)
def test_every_robot_settles_each_tick_as_the_world_does(
    map_name: str, robots: int, strategy: str
) -> None:
    """Over Zenoh the world applies `settle_tick` to the tick's reservations and the positions
    it knows, and never sees the robots' commits: that is only right if every robot settles
    every tick on exactly those proposals and positions. Checked on every tick of whole runs."""
    calls: dict[int, list[tuple]] = {}
    real = lockstep_module.settle_tick

    def recording(positions, proposals):  # type: ignore[no-untyped-def]
        out = real(positions, proposals)
        key = (
            tuple(sorted(positions.items())),
            tuple(sorted((r, p.next, p.goal, p.goal_cost) for r, p in proposals.items())),
            tuple(sorted(out[1].items())),
        )
        calls.setdefault(next(iter(proposals.values())).tick, []).append(key)
        return out

    if map_name == MAZE_CORNER:
        grid_map = _maze_corner()
        starts = random_starts(grid_map.free, robots, np.random.default_rng(3))
    else:
        scenario = build_scenario(map_name, robots=robots, placement="random", seed=3)
        grid_map, starts = scenario.grid_map, list(scenario.starts)
    with mock.patch.object(lockstep_module, "settle_tick", recording):
        outcome = simulate(grid_map, starts, SimOptions(seed=3, strategy=strategy))
    assert outcome.complete and outcome.result["collisions"] == 0
    assert len(calls) == outcome.result["ticks"]
    for tick, settled in calls.items():
        assert len(settled) == robots and len(set(settled)) == 1, f"tick {tick}: {settled}"
        positions, proposals, _ = settled[0]
        assert {r for r, _ in positions} == {r for r, *_ in proposals}, tick  # all proposed
