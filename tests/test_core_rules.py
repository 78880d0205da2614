"""Unit and property tests of the pure decision rules (agents.core, docs/design.md sections 4-5).

mu(s) (Eq. 2-3) on hand-drawn corners, the boustrophedon priority (Alg. 2), the Eq. 4
exclusions, the following geometry (Eq. 6-8, route_steps), the lowest-id priority rules and the
coverage model's incremental frontier.

Drawings: ``#`` known obstacle, ``c`` covered, ``.`` uncovered, ``S`` the cell under test
(covered), ``o`` an uncovered cell with another robot on it. Outside the drawing is wall.
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.core.backtracking import (
    RELAXED,
    STRICT,
    corner_score,
    exclude_candidates,
    find_backtracking_points,
    find_frontier_points,
    is_backtracking_point,
    sweeping_exclusion,
)
from agents.core.boustrophedon import (
    cuts_off,
    enclosed_size,
    expected_ways,
    is_sensed,
    next_boustrophedon_cell,
    next_tidy_cell,
    small_side_first,
    uncovered_sides,
)
from agents.core.following import (
    RouteSteps,
    route_steps,
    segment_distance,
    segment_heading,
    turn_angle,
    wrap_angle,
)
from agents.core.grid import Cell, CoverageModel, neighbours4, neighbours8
from agents.core.priority import resolve_claims, resolve_reservations, settle_tick
from agents.core.regions import UncoveredRegions, is_worth_joining

# -- drawing helpers -------------------------------------------------------------------------


def draw(drawing: str) -> tuple[CoverageModel, Cell | None, set[Cell]]:
    """(model, the S cell, the o cells) of a drawing; see the module docstring."""
    lines = [line.strip() for line in drawing.strip().splitlines()]
    assert len({len(line) for line in lines}) == 1, "drawing must be rectangular"
    model = CoverageModel((len(lines), len(lines[0])))
    s: Cell | None = None
    occupied: set[Cell] = set()
    for r, line in enumerate(lines):
        for c, ch in enumerate(line):
            if ch == "#":
                model.mark_obstacle((r, c))
            elif ch in "cS":
                model.mark_covered((r, c))
                if ch == "S":
                    s = (r, c)
            elif ch == "o":
                occupied.add((r, c))
            else:
                assert ch == ".", f"unknown drawing character {ch!r}"
    return model, s, occupied


def brute_frontier(model: CoverageModel) -> list[Cell]:
    rows, cols = model.shape
    return sorted(
        (r, c)
        for r in range(rows)
        for c in range(cols)
        if model.covered[r, c] and any(model.is_uncovered(n) for n in neighbours4((r, c)))
    )


# -- grid conventions ------------------------------------------------------------------------


def test_neighbours_are_numbered_counter_clockwise_from_east() -> None:
    r, c = 5, 5
    east, ne, north, nw, west, sw, south, se = neighbours8((r, c))
    assert east == (r, c + 1)
    assert ne == (r - 1, c + 1)
    assert north == (r - 1, c)
    assert nw == (r - 1, c - 1)
    assert west == (r, c - 1)
    assert sw == (r + 1, c - 1)
    assert south == (r + 1, c)
    assert se == (r + 1, c + 1)


def test_outside_the_grid_is_wall() -> None:
    model = CoverageModel((2, 2))
    assert model.is_obstacle((-1, 0)) and model.is_obstacle((0, 2))
    assert not model.is_uncovered((2, 0))
    assert model.is_blocked((0, -1))
    assert not model.mark_covered((5, 5)) and not model.mark_obstacle((-1, -1))


# -- mu(s), Eq. 2 ----------------------------------------------------------------------------

# The ordinary corner (docs/design.md 5.2): a covered column, an uncovered region to its
# east, a wall to the north. Only v(s1, s2) = 1.
ORDINARY_CORNER = """
###
cS.
cc.
"""

MU_CASES = [
    pytest.param(ORDINARY_CORNER, 1, id="ordinary_corner_scores_1"),
    pytest.param(
        """
        .c.
        cSc
        .c.
        """,
        0,
        id="all_4_neighbours_covered",
    ),
    pytest.param(
        """
        ...
        .S.
        ...
        """,
        0,
        id="open_field_nothing_blocked",
    ),
    pytest.param(
        """
        .#.
        #S#
        .#.
        """,
        0,
        id="4_neighbours_obstacles",
    ),
    pytest.param(
        """
        cc#
        cS.
        cc#
        """,
        2,  # v(s1,s2) + v(s1,s8): a one-cell opening to the east
        id="gap_east_between_two_obstacles",
    ),
    pytest.param(
        """
        #.#
        .S.
        #.#
        """,
        8,  # every a uncovered, every diagonal b blocked
        id="cross_all_eight_pairs",
    ),
    pytest.param(
        """
        c.#
        .S.
        cc.
        """,
        # v(s1,s2)=1 (NE obstacle), v(s1,s8)=0, v(s3,s2)=1, v(s3,s4)=1 (NW covered),
        # v(s5,s4)=1, v(s5,s6)=1 (SW covered), s7 covered: 0
        5,
        id="mixed_five",
    ),
    pytest.param(
        """
        ...
        .Sc
        ...
        """,
        # s3: v(s3,s2)=0 (NE uncovered); s7: 0; s5: 0; s1 covered: the only blocked cell is an a
        0,
        id="blocked_only_as_a",
    ),
    pytest.param(
        """
        ..c
        .S.
        ...
        """,
        2,  # v(s1,s2) and v(s3,s2): NE covered serves two pairs
        id="covered_diagonal_counts_twice",
    ),
]


@pytest.mark.parametrize(("drawing", "expected"), MU_CASES)
def test_corner_score_on_drawn_patterns(drawing: str, expected: int) -> None:
    model, s, _ = draw(drawing)
    assert s is not None
    assert corner_score(model, s) == expected
    assert is_backtracking_point(model, s, RELAXED) == (expected >= 1)
    assert is_backtracking_point(model, s, STRICT) == (expected > 1)


def test_outside_the_grid_blocks_like_an_obstacle() -> None:
    # S in the top-left corner of a 2x2 grid: NE is outside the grid, so v(s1, s2) = 1.
    model, s, _ = draw(
        """
        S.
        c.
        """
    )
    assert s == (0, 0)
    assert corner_score(model, s) == 1


def test_ordinary_corner_is_a_point_only_under_the_relaxed_rule() -> None:
    # A swept west column of a room: its two ends are ordinary corners (mu = 1 each); the
    # middle cell has nothing blocked beside its uncovered east neighbour.
    model, _, _ = draw(
        """
        ######
        #c...#
        #c...#
        #c...#
        ######
        """
    )
    assert [corner_score(model, (r, 1)) for r in (1, 2, 3)] == [1, 0, 1]
    assert find_backtracking_points(model, RELAXED) == [(1, 1), (3, 1)]
    assert find_backtracking_points(model) == [(1, 1), (3, 1)]  # relaxed is the default
    assert find_backtracking_points(model, STRICT) == []  # "> 1" would strand the room
    # the completeness fallback still sees the whole swept edge
    assert find_frontier_points(model) == [(1, 1), (2, 1), (3, 1)]


def test_uncovered_cell_is_never_a_backtracking_point() -> None:
    model, _, _ = draw(
        """
        #.#
        ...
        #.#
        """
    )
    assert corner_score(model, (1, 1)) == 8
    assert not is_backtracking_point(model, (1, 1), RELAXED)
    assert find_backtracking_points(model) == []


def test_unknown_corner_rule_is_refused() -> None:
    model, _, _ = draw(ORDINARY_CORNER)
    with pytest.raises(ValueError, match="corner rule"):
        find_backtracking_points(model, "loose")


CELL_STATES = st.sampled_from(".c#")


@st.composite
def drawings(draw_: st.DrawFn, max_side: int = 7) -> str:
    rows = draw_(st.integers(1, max_side))
    cols = draw_(st.integers(1, max_side))
    grid = [[draw_(CELL_STATES) for _ in range(cols)] for _ in range(rows)]
    return "\n".join("".join(row) for row in grid)


def _brute_mu(model: CoverageModel, s: Cell) -> int:
    """Eq. 2 written out pair by pair with the paper's names."""
    s1, s2, s3, s4, s5, s6, s7, s8 = neighbours8(s)

    def v(a: Cell, b: Cell) -> int:
        return int(model.is_uncovered(a) and not model.is_uncovered(b))

    return (
        v(s1, s2)
        + v(s1, s8)
        + v(s5, s4)
        + v(s5, s6)
        + v(s3, s2)
        + v(s3, s4)
        + v(s7, s6)
        + v(s7, s8)
    )


@settings(max_examples=150, deadline=None)
@given(drawing=drawings(), rule=st.sampled_from([RELAXED, STRICT]))
def test_backtracking_points_equal_a_scan_of_every_covered_cell(drawing: str, rule: str) -> None:
    model, _, _ = draw(drawing)
    rows, cols = model.shape
    cells = [(r, c) for r in range(rows) for c in range(cols)]
    for cell in cells:
        assert corner_score(model, cell) == _brute_mu(model, cell)
    threshold = 2 if rule == STRICT else 1
    expected = sorted(c for c in cells if model.covered[c] and _brute_mu(model, c) >= threshold)
    assert find_backtracking_points(model, rule) == expected


# -- boustrophedon priority, Alg. 2 ----------------------------------------------------------

BOUSTROPHEDON_CASES = [
    pytest.param(
        """
        ...
        .S.
        ...
        """,
        (0, 1),
        id="north_first",
    ),
    pytest.param(
        """
        .c.
        .S.
        ...
        """,
        (2, 1),
        id="north_covered_then_south",
    ),
    pytest.param(
        """
        .#.
        .S.
        .c.
        """,
        (1, 2),
        id="north_obstacle_south_covered_then_east",
    ),
    pytest.param(
        """
        .c.
        .Sc
        .#.
        """,
        (1, 0),
        id="then_west",
    ),
    pytest.param(
        """
        .o.
        .S.
        .o.
        """,
        (1, 2),
        id="occupied_cells_skipped",
    ),
    pytest.param(
        """
        .o.
        oSo
        ...
        """,
        (2, 1),
        id="occupied_north_east_west_south_free",
    ),
    pytest.param(
        """
        .c.
        #S#
        .o.
        """,
        None,
        id="ending_point",
    ),
    pytest.param(
        """
        S.
        ..
        """,
        (1, 0),
        id="edge_of_grid_is_wall",
    ),
    pytest.param(
        """
        ...
        cSc
        .c.
        """,
        (0, 1),
        id="diagonals_do_not_matter",
    ),
]


@pytest.mark.parametrize(("drawing", "expected"), BOUSTROPHEDON_CASES)
def test_boustrophedon_priority(drawing: str, expected: Cell | None) -> None:
    model, s, occupied = draw(drawing)
    assert s is not None
    assert next_boustrophedon_cell(model, s, occupied) == expected


def test_boustrophedon_sweeps_a_room_in_columns() -> None:
    # Following Alg. 2 alone from the bottom-left corner: up the first column, down the next.
    model, s, _ = draw(
        """
        #####
        #...#
        #...#
        #S..#
        #####
        """
    )
    assert s is not None
    cells = [s]
    while (nxt := next_boustrophedon_cell(model, cells[-1])) is not None:
        model.mark_covered(nxt)
        cells.append(nxt)
    assert cells == [(3, 1), (2, 1), (1, 1), (1, 2), (2, 2), (3, 2), (3, 3), (2, 3), (1, 3)]


# -- the "improved" sweep step ---------------------------------------------------------------

# S stands where the uncovered cells fall apart: a small side of 6 cells to the west (2 wide,
# 3 high) and a larger one of 14 to the east.
SPLIT_ROOM = """
############
#..c.......#
#..S.......#
#..#########
############
"""


def test_is_sensed_means_next_to_a_covered_cell() -> None:
    model, _, _ = draw(SPLIT_ROOM)
    assert is_sensed(model, (1, 4))  # beside c
    assert is_sensed(model, (3, 2))  # diagonal to S
    assert not is_sensed(model, (2, 5))  # two cells from anything covered


def test_expected_ways_counts_an_unsensed_neighbour_as_half() -> None:
    model, _, _ = draw(SPLIT_ROOM)
    # east of S: (1,4) sensed, (2,5) not, (3,4) a wall
    assert expected_ways(model, (2, 4)) == 1.5
    # west of S: (1,2) and (3,2) sensed, (2,1) not
    assert expected_ways(model, (2, 2)) == 2.5


@pytest.mark.parametrize(
    ("drawing", "expected"),
    [
        pytest.param(SPLIT_ROOM, 2, id="split_room"),
        pytest.param(
            """
            ...
            .S.
            ...
            """,
            1,
            id="open_floor",
        ),
        pytest.param(
            """
            ...
            .S#
            .#.
            """,
            1,
            id="north_and_west_joined_by_their_corner",
        ),
        pytest.param(
            """
            #..
            .S#
            .#.
            """,
            2,
            id="north_and_west_apart",
        ),
        pytest.param(
            """
            #c#
            #S#
            #c#
            """,
            0,
            id="nothing_uncovered",
        ),
    ],
)
def test_uncovered_sides(drawing: str, expected: int) -> None:
    model, s, _ = draw(drawing)
    assert s is not None
    assert uncovered_sides(model, s) == expected


def test_enclosed_size_stops_at_the_limit() -> None:
    model, _, _ = draw(SPLIT_ROOM)
    assert enclosed_size(model, (2, 2), limit=30) == 6
    assert enclosed_size(model, (2, 4), limit=30) == 14
    assert enclosed_size(model, (2, 4), limit=14) is None
    assert enclosed_size(model, (2, 4), limit=15) == 14


def test_small_side_first_takes_the_smaller_enclosed_side() -> None:
    model, s, _ = draw(SPLIT_ROOM)
    assert s is not None
    east, west = (2, 4), (2, 2)
    assert small_side_first(model, s, [east, west]) == west
    assert small_side_first(model, s, [east, west], limit=10) == west  # east is not enclosed
    assert small_side_first(model, s, [east, west], limit=5) is None


def test_small_side_first_needs_a_split() -> None:
    model, s, _ = draw(
        """
        #####
        #...#
        #.S.#
        #####
        """
    )
    assert s is not None
    assert small_side_first(model, s, [(1, 2), (2, 3), (2, 1)]) is None


def test_tidy_step_sweeps_the_small_side_before_warnsdorff() -> None:
    model, s, _ = draw(SPLIT_ROOM)
    assert s is not None
    # Warnsdorff alone would go east (1.5 ways on against 2.5), Alg. 2 east too.
    assert next_boustrophedon_cell(model, s) == (2, 4)
    assert next_tidy_cell(model, s) == (2, 2)


RING_ROOM = """
##########
#cccc#####
#c..c#####
#c..c#####
#cS.......
##########
"""


def test_cuts_off_an_enclosed_part_below_the_limit() -> None:
    model, s, _ = draw(RING_ROOM)
    assert s is not None
    # east would close the ring: the 2 x 2 interior is then cut off from the corridor
    assert cuts_off(model, (4, 3))
    assert cuts_off(model, (4, 3), limit=5)
    assert not cuts_off(model, (4, 3), limit=4)  # a part of 4 cells is not below 4
    assert cuts_off(model, (4, 3), low=5)  # the corridor (6 cells) is enclosed too
    assert not cuts_off(model, (4, 3), low=7)
    # north goes into the interior, which stays one part with the corridor
    assert not cuts_off(model, (3, 2))


def test_cuts_off_needs_two_parts() -> None:
    model, _, _ = draw(
        """
        ######
        #c...#
        #c.#.#
        #c...#
        ######
        """
    )
    # (1, 2) splits its sides locally, but they meet again round the pillar
    assert not cuts_off(model, (1, 2))
    model, _, _ = draw(
        """
        #####
        #c.##
        #####
        """
    )
    assert not cuts_off(model, (1, 2))  # a dead end: nothing left beyond it


def test_tidy_step_does_not_close_a_ring() -> None:
    model, s, _ = draw(RING_ROOM)
    assert s is not None
    # going east is straight on and as few ways on (2) as north, but it would leave the
    # interior behind; north sweeps it and comes out at (4, 3)
    assert next_tidy_cell(model, s, heading=(0, 1)) == (3, 2)
    assert next_tidy_cell(model, s, {(3, 2)}, heading=(0, 1)) == (4, 3)  # no other way: the cut


def test_tidy_step_prefers_the_fewest_ways_on_and_skips_occupied_cells() -> None:
    model, s, _ = draw(
        """
        #####
        ###.#
        #.S.#
        #####
        """
    )
    assert s is not None
    # both sides are enclosed: the west one (1 cell) first; with it occupied, the east one
    assert next_tidy_cell(model, s) == (2, 1)
    assert next_tidy_cell(model, s, {(2, 1)}) == (2, 3)
    assert next_tidy_cell(model, s, {(2, 1), (2, 3)}) is None
    model, s, _ = draw(
        """
        ......
        ..S...
        ......
        """
    )
    assert s is not None
    # open floor, no split: north and south have 2 sensed ways on, east and west 2 sensed and
    # one unsensed (2.5); the order N, S, E, W breaks the tie
    assert next_tidy_cell(model, s) == (0, 2)


def test_tidy_step_goes_straight_on_a_tie() -> None:
    model, s, _ = draw(
        """
        .......
        .......
        .ccS...
        .......
        .......
        """
    )
    assert s is not None
    # north, south and east all have 2.5 ways on: without a heading Alg. 2's order picks north;
    # coming from the west the robot keeps going east (turning off a tie cuts strips)
    assert next_tidy_cell(model, s) == (1, 3)
    assert next_tidy_cell(model, s, heading=(0, 1)) == (2, 4)
    assert next_tidy_cell(model, s, heading=(1, 0)) == (3, 3)
    # a heading into a blocked cell falls back to N, S, E, W
    assert next_tidy_cell(model, s, {(2, 4)}, heading=(0, 1)) == (1, 3)
    model, s, _ = draw(
        """
        #####
        ###.#
        #.S.#
        #####
        """
    )
    assert s is not None
    # fewer ways on still beats going straight, and so does the small enclosed side
    assert next_tidy_cell(model, s, heading=(0, 1)) == (2, 1)


# -- Eq. 4 exclusions ------------------------------------------------------------------------


def test_sweeping_exclusion_is_the_cell_and_its_diagonals() -> None:
    s = (4, 7)
    _, s2, _, s4, _, s6, _, s8 = neighbours8(s)
    assert sweeping_exclusion(s) == {s, s2, s4, s6, s8}


def test_exclude_candidates_removes_a_sweeping_robot_cell_and_diagonals_only() -> None:
    s = (4, 4)
    block = [(4 + dr, 4 + dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)]
    far = [(0, 0), (9, 9)]
    kept = exclude_candidates(block + far, sweeping=[s])
    s1, _, s3, _, s5, _, s7, _ = neighbours8(s)
    assert kept == [c for c in block + far if c in {s1, s3, s5, s7} or c in far]


def test_exclude_candidates_removes_claimed_goals_and_occupied_cells() -> None:
    points = [(1, 1), (1, 5), (2, 2), (3, 3), (6, 6)]
    kept = exclude_candidates(points, claimed=[(1, 5), (7, 7)], occupied={(3, 3)})
    assert kept == [(1, 1), (2, 2), (6, 6)]


def test_exclude_candidates_combines_every_exclusion_and_keeps_order() -> None:
    points = [(6, 6), (0, 0), (5, 5), (2, 2), (3, 1), (1, 3)]
    kept = exclude_candidates(
        points, sweeping=[(2, 2), (9, 9)], claimed=[(6, 6)], occupied=[(0, 0)]
    )
    # (2,2) sweeping cell; (3,1) and (1,3) its s6 and s2; (6,6) claimed; (0,0) occupied
    assert kept == [(5, 5)]
    assert exclude_candidates(points) == points


# -- following, Eq. 6-8 ----------------------------------------------------------------------


def test_wrap_angle_range_ends() -> None:
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi)
    assert -math.pi < wrap_angle(-3 * math.pi) <= math.pi
    assert wrap_angle(0.0) == 0.0
    assert wrap_angle(2 * math.pi) == pytest.approx(0.0, abs=1e-12)


def test_segment_heading_compass_points() -> None:
    o = (5, 5)
    assert segment_heading(o, (5, 6)) == 0.0  # east
    assert segment_heading(o, (4, 5)) == pytest.approx(math.pi / 2)  # north = row - 1
    assert segment_heading(o, (5, 4)) == math.pi  # west
    assert segment_heading(o, (6, 5)) == pytest.approx(-math.pi / 2)  # south
    assert segment_heading(o, (4, 6)) == pytest.approx(math.pi / 4)  # north-east


def test_turn_angle_examples() -> None:
    east = 0.0
    assert turn_angle(east, (0, 0), (-1, 0)) == pytest.approx(math.pi / 2)  # left turn
    assert turn_angle(east, (0, 0), (1, 0)) == pytest.approx(-math.pi / 2)  # right turn
    assert turn_angle(east, (0, 0), (0, -1)) == math.pi  # about-turn is +pi, not -pi
    assert turn_angle(math.pi / 2, (0, 0), (-3, 0)) == pytest.approx(0.0)


ANGLES = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False, allow_infinity=False)
COORD = st.integers(-50, 50)
CELLS = st.tuples(COORD, COORD)


@settings(max_examples=300, deadline=None)
@given(angle=ANGLES)
def test_wrap_angle_is_in_half_open_range_and_same_direction(angle: float) -> None:
    w = wrap_angle(angle)
    assert -math.pi < w <= math.pi
    assert math.cos(w) == pytest.approx(math.cos(angle), abs=1e-9)
    assert math.sin(w) == pytest.approx(math.sin(angle), abs=1e-9)


@settings(max_examples=200, deadline=None)
@given(theta=ANGLES, a=CELLS, b=CELLS)
def test_turn_angle_is_in_half_open_range(theta: float, a: Cell, b: Cell) -> None:
    if a == b:
        b = (a[0], a[1] + 1)
    alpha = turn_angle(theta, a, b)
    assert -math.pi < alpha <= math.pi
    beta = segment_heading(a, b)
    assert -math.pi < beta <= math.pi
    # theta + alpha points along the segment (Eq. 6)
    assert math.cos(theta + alpha) == pytest.approx(math.cos(beta), abs=1e-9)
    assert math.sin(theta + alpha) == pytest.approx(math.sin(beta), abs=1e-9)


def test_segment_distance_is_euclidean() -> None:
    assert segment_distance((0, 0), (3, 4)) == 5.0
    assert segment_distance((2, 2), (0, 0)) == pytest.approx(2.8284271247461903)


def _touched_cells(a: Cell, b: Cell) -> set[Cell]:
    """Cells whose closed unit square the segment a-b meets (Liang-Barsky clipping)."""
    touched = set()
    for r in range(min(a[0], b[0]) - 1, max(a[0], b[0]) + 2):
        for c in range(min(a[1], b[1]) - 1, max(a[1], b[1]) + 2):
            t0, t1 = 0.0, 1.0
            ok = True
            for p0, d, lo, hi in (
                (a[0], b[0] - a[0], r - 0.5, r + 0.5),
                (a[1], b[1] - a[1], c - 0.5, c + 0.5),
            ):
                if d == 0:
                    if not lo - 1e-9 <= p0 <= hi + 1e-9:
                        ok = False
                    continue
                ta, tb = (lo - p0) / d, (hi - p0) / d
                t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
            if ok and t0 <= t1 + 1e-9:
                touched.add((r, c))
    return touched


def _check_route(waypoints: Sequence[Cell]) -> None:
    steps = route_steps(waypoints)
    expected_steps = sum(
        math.ceil(segment_distance(a, b) - 1e-9)
        for a, b in zip(waypoints, waypoints[1:], strict=False)
    )
    assert len(steps) == expected_steps
    assert sum(s.length for s in steps) == pytest.approx(
        sum(segment_distance(a, b) for a, b in zip(waypoints, waypoints[1:], strict=False)),
        abs=1e-9,
    )
    assert all(0.0 < s.length <= 1.0 + 1e-12 for s in steps)
    prev = waypoints[0]
    for step in steps:
        # same cell (a step inside a cell of a diagonal) or one of its 8 neighbours
        assert max(abs(step.cell[0] - prev[0]), abs(step.cell[1] - prev[1])) <= 1
        a, b = waypoints[step.waypoint - 1], waypoints[step.waypoint]
        assert step.cell in _touched_cells(a, b)
        prev = step.cell
    assert steps[-1].cell == waypoints[-1]
    assert steps[-1].point == (float(waypoints[-1][0]), float(waypoints[-1][1]))


def test_route_steps_diagonal_of_length_2_83_takes_3_steps() -> None:
    steps = route_steps([(0, 0), (2, 2)])
    assert len(steps) == 3
    assert [s.length for s in steps[:2]] == [1.0, 1.0]
    assert steps[2].length == pytest.approx(2 * math.sqrt(2) - 2)
    assert sum(s.length for s in steps) == pytest.approx(segment_distance((0, 0), (2, 2)))
    assert [s.cell for s in steps] == [(1, 1), (1, 1), (2, 2)]
    _check_route([(0, 0), (2, 2)])


@pytest.mark.parametrize("seed", range(5))
def test_a_route_laid_out_as_it_is_read_is_the_whole_route(seed: int) -> None:
    """A planner reads a few steps of a route, by index and by slice, in any order: each is the
    step `route_steps` gives (with the same passable cells)."""
    rng = random.Random(seed)
    waypoints = [(rng.randrange(12), rng.randrange(12)) for _ in range(rng.randrange(1, 7))]
    blocked = {(rng.randrange(12), rng.randrange(12)) for _ in range(40)}
    whole = route_steps(waypoints, lambda c: c not in blocked)
    lazy = RouteSteps(waypoints, lambda c: c not in blocked)
    assert len(lazy) == len(whole) and bool(lazy) == bool(whole)
    for _ in range(20):
        i = rng.randrange(-2, len(whole) + 3)
        if rng.random() < 0.5:
            assert lazy[i : i + 3] == whole[i : i + 3]
        elif -len(whole) <= i < len(whole):
            assert lazy[i] == whole[i]
        else:
            with pytest.raises(IndexError):
                lazy[i]
    assert list(lazy) == whole


def test_route_steps_straight_segments() -> None:
    steps = route_steps([(3, 3), (3, 6), (1, 6)])
    assert [s.cell for s in steps] == [(3, 4), (3, 5), (3, 6), (2, 6), (1, 6)]
    assert [s.length for s in steps] == [1.0] * 5
    assert [s.waypoint for s in steps] == [1, 1, 1, 2, 2]


@st.composite
def waypoint_lists(draw_: st.DrawFn) -> list[Cell]:
    points = [draw_(st.tuples(st.integers(-6, 6), st.integers(-6, 6)))]
    for _ in range(draw_(st.integers(1, 4))):
        dr, dc = draw_(st.integers(-7, 7)), draw_(st.integers(-7, 7))
        if dr == dc == 0:
            dc = 1
        points.append((points[-1][0] + dr, points[-1][1] + dc))
    return points


@settings(max_examples=120, deadline=None)
@given(waypoints=waypoint_lists())
def test_route_steps_follow_the_segments(waypoints: list[Cell]) -> None:
    _check_route(waypoints)


# -- lowest-id priority ----------------------------------------------------------------------


def test_resolve_claims_lowest_id_wins() -> None:
    claims = {3: (1, 1), 1: (1, 1), 2: (5, 5), 4: None, 5: (5, 5)}
    assert resolve_claims(claims) == {(1, 1): 1, (5, 5): 2}


@settings(max_examples=100, deadline=None)
@given(
    claims=st.dictionaries(
        st.integers(1, 12),
        st.one_of(st.none(), st.tuples(st.integers(0, 3), st.integers(0, 3))),
        max_size=10,
    ),
    data=st.data(),
)
def test_resolve_claims_ignores_insertion_order(claims: dict, data: st.DataObject) -> None:
    order = data.draw(st.permutations(list(claims)))
    permuted = {r: claims[r] for r in order}
    winners = resolve_claims(claims)
    assert resolve_claims(permuted) == winners
    claimed = {g for g in claims.values() if g is not None}
    assert set(winners) == claimed
    for goal, robot in winners.items():
        assert robot == min(r for r, g in claims.items() if g == goal)


def test_resolve_reservations_lowest_id_wins_a_contested_cell() -> None:
    positions = {1: (0, 0), 2: (0, 2), 3: (2, 1)}
    proposals = {3: (1, 1), 2: (1, 1), 1: (1, 1)}
    assert resolve_reservations(positions, proposals) == {1: (1, 1), 2: None, 3: None}


def test_resolve_reservations_no_swap_no_chain_stayers_keep_their_cells() -> None:
    positions = {1: (0, 0), 2: (0, 1), 3: (0, 2), 4: (5, 5), 5: (7, 7)}
    proposals = {
        1: (0, 1),  # swap with 2
        2: (0, 0),
        3: (0, 3),  # leaves (0,2)...
        4: (0, 2),  # ...but 4 may not follow into it this tick (no chain)
        5: (7, 7),  # stays
    }
    granted = resolve_reservations(positions, proposals)
    assert granted == {1: None, 2: None, 3: (0, 3), 4: None, 5: None}


def test_resolve_reservations_nobody_enters_a_staying_robot_cell() -> None:
    positions = {1: (0, 0), 2: (0, 1)}
    assert resolve_reservations(positions, {1: (0, 1), 2: None}) == {1: None, 2: None}


@st.composite
def reservation_cases(draw_: st.DrawFn) -> tuple[dict, dict]:
    cells = [(r, c) for r in range(4) for c in range(4)]
    robots = draw_(st.lists(st.integers(1, 20), min_size=1, max_size=8, unique=True))
    starts = draw_(st.permutations(cells))[: len(robots)]
    positions = dict(zip(robots, starts, strict=True))
    proposals = {}
    for robot in robots:
        r, c = positions[robot]
        moves = [None, (r, c)] + [
            (r + dr, c + dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc
        ]
        proposals[robot] = draw_(st.sampled_from(moves))
    return positions, proposals


@settings(max_examples=150, deadline=None)
@given(case=reservation_cases(), data=st.data())
def test_resolve_reservations_properties(case: tuple[dict, dict], data: st.DataObject) -> None:
    positions, proposals = case
    granted = resolve_reservations(positions, proposals)
    assert set(granted) == set(proposals)
    occupied_now = set(positions.values())
    entered = [dst for dst in granted.values() if dst is not None]
    assert len(entered) == len(set(entered)), "two robots granted one cell"
    for robot, dst in granted.items():
        want, src = proposals[robot], positions[robot]
        if want is None or want == src:
            assert dst is None  # staying robots keep their cells
            continue
        if dst is not None:
            assert dst == want
            assert dst not in occupied_now  # no swaps, no chains
        # granted exactly when the cell is free now and no lower id asked for it
        lower_wants = any(proposals[o] == want for o in proposals if o < robot)
        assert (dst is not None) == (want not in occupied_now and not lower_wants)
    # the final cells are distinct
    final = [granted[r] or positions[r] for r in positions]
    assert len(final) == len(set(final))
    # independent of the order of both mappings
    p_order = data.draw(st.permutations(list(positions)))
    q_order = data.draw(st.permutations(list(proposals)))
    assert (
        resolve_reservations({r: positions[r] for r in p_order}, {r: proposals[r] for r in q_order})
        == granted
    )


# -- the coverage model's frontier -----------------------------------------------------------

OPS = st.lists(
    st.tuples(
        st.sampled_from(["covered", "obstacle", "obstacles"]),
        st.tuples(st.integers(-1, 6), st.integers(-1, 6)),
    ),
    max_size=60,
)


@settings(max_examples=120, deadline=None)
@given(ops=OPS, shape=st.tuples(st.integers(1, 6), st.integers(1, 6)))
def test_frontier_matches_brute_force_after_every_update(ops: list, shape: tuple[int, int]) -> None:
    model = CoverageModel(shape)
    version = model.version
    for op, cell in ops:
        before_cov, before_obs = model.covered.copy(), model.obstacle.copy()
        if op == "covered":
            changed = model.mark_covered(cell)
            assert changed == (model.in_bounds(cell) and not before_cov[cell])
            if model.in_bounds(cell):  # a robot stood there: free whatever was believed
                assert model.is_covered(cell) and not model.is_obstacle(cell)
        elif op == "obstacle":
            changed = model.mark_obstacle(cell)
            assert changed == (
                model.in_bounds(cell) and not before_cov[cell] and not before_obs[cell]
            )
        else:  # a peer's sensed obstacles: this cell and its east neighbour
            east = (cell[0], cell[1] + 1)
            count = model.merge_obstacles([cell, east])
            expected = sum(
                model.in_bounds(c) and not before_cov[c] and not before_obs[c] for c in {cell, east}
            )
            assert count == expected
            changed = count > 0
        if op == "obstacles":
            assert model.version > version if changed else model.version == version
        else:
            assert model.version == version + int(changed)
        version = model.version
        assert not (model.covered & model.obstacle).any()
        assert model.frontier() == brute_frontier(model)
        assert find_frontier_points(model) == brute_frontier(model)
        assert model.covered_count() == int(model.covered.sum())
        assert sorted(model.covered_cells()) == sorted(
            (int(r), int(c)) for r, c in zip(*model.covered.nonzero(), strict=True)
        )


def test_coverage_model_rejects_an_empty_shape() -> None:
    with pytest.raises(ValueError):
        CoverageModel((0, 3))


# -- uncovered regions (the "improved" team rule) --------------------------------------------

# Two rooms on either side of a covered corridor: 6 uncovered cells west, 3 east, and a walled
# pocket of 1 that only a diagonal joins to the east room.
TWO_ROOMS = """
#########
#..ccc..#
#..#c#.##
#..#S##.#
#########
"""


def test_regions_are_4_connected_uncovered_parts_with_their_sizes() -> None:
    model, s, _ = draw(TWO_ROOMS)
    assert s is not None
    regions = UncoveredRegions(model)
    west, east = regions.region_of((1, 1)), regions.region_of((1, 6))
    pocket = regions.region_of((3, 7))
    assert None not in (west, east, pocket)
    assert len({west, east, pocket}) == 3
    assert regions.size(west) == 6
    assert regions.size(east) == 3
    assert regions.size(pocket) == 1
    assert regions.region_of((1, 3)) is None  # covered
    assert regions.region_of((0, 0)) is None  # a known wall
    assert regions.region_of((9, 9)) is None  # outside
    assert regions.regions_next_to((1, 3)) == {west}
    assert regions.regions_next_to((1, 5)) == {east}


@pytest.mark.parametrize(
    ("distance", "size", "servers", "worth"),
    [
        pytest.param(100.0, 5, 0, True, id="unserved_is_always_worth_it"),
        pytest.param(10.0, 40, 2, True, id="arrives_before_the_two_are_done"),
        pytest.param(20.0, 40, 2, False, id="arrives_when_the_two_are_done"),
        pytest.param(50.0, 40, 1, False, id="arrives_after_the_one_is_done"),
    ],
)
def test_is_worth_joining_when_the_trip_is_shorter_than_the_servers_share(
    distance: float, size: int, servers: int, worth: bool
) -> None:
    assert is_worth_joining(distance, size, servers) is worth


# --- settling a lockstep tick (the robots' commit, which the world applies) ---------------


def _res(nxt: Cell | None, goal: Cell | None = None, cost: float = 0.0) -> SimpleNamespace:
    return SimpleNamespace(next=nxt, goal=goal, goal_cost=cost)


def test_settle_tick_a_robot_that_loses_its_goal_stays_put() -> None:
    positions = {1: (0, 0), 2: (0, 4)}
    winners, granted = settle_tick(
        positions, {1: _res((1, 0), goal=(5, 5)), 2: _res((1, 4), goal=(5, 5))}
    )
    assert winners == {(5, 5): 1} and granted == {1: (1, 0), 2: None}


def test_settle_tick_lowest_bid_wins_a_goal_then_lowest_id() -> None:
    positions = {1: (0, 0), 2: (0, 4), 3: (0, 8)}
    proposals = {
        1: _res((1, 0), goal=(5, 5), cost=9.0),
        2: _res((1, 4), goal=(5, 5), cost=3.0),
        3: _res((1, 8), goal=(5, 5), cost=3.0),
    }
    winners, granted = settle_tick(positions, proposals)
    assert winners == {(5, 5): 2} and granted == {1: None, 2: (1, 4), 3: None}
    zero = {r: _res(p.next, p.goal) for r, p in proposals.items()}  # no bids: lowest id
    assert settle_tick(positions, zero)[0] == {(5, 5): 1}


def test_settle_tick_never_enters_an_occupied_cell() -> None:
    # 2 wants 1's cell as 1 leaves it (a chain), 3 the cell 4 stands on (4 is not proposing)
    positions = {1: (0, 0), 2: (0, 1), 3: (2, 2), 4: (2, 3)}
    _, granted = settle_tick(positions, {1: _res((1, 0)), 2: _res((0, 0)), 3: _res((2, 3))})
    assert granted == {1: (1, 0), 2: None, 3: None}


@given(st.randoms(use_true_random=False))
@settings(max_examples=60, deadline=None)
def test_route_on_the_box_snapshot_is_the_route_on_a_whole_copy(rng) -> None:
    """`CoverageModel.covered_near` answers a route's reads as a copy of the whole M made then
    would, however M grows afterwards; `covered_without` clears cells only inside its block."""
    model = CoverageModel((12, 12))
    for _ in range(70):
        model.mark_covered((rng.randrange(12), rng.randrange(12)))
    waypoints = [(rng.randrange(12), rng.randrange(12)) for _ in range(rng.randrange(1, 7))]
    whole = model.covered
    near = model.covered_near(waypoints)
    reads: list[tuple[Cell, bool]] = []

    def covered(cell: Cell) -> bool:
        reads.append((cell, near(cell)))
        return reads[-1][1]

    lazy = RouteSteps(waypoints, covered)
    for _ in range(60):  # M grows before the route is read
        model.mark_covered((rng.randrange(12), rng.randrange(12)))
    assert list(lazy) == route_steps(waypoints, lambda c: bool(whole[c]))
    assert all(answer == bool(whole[c]) for c, answer in reads)  # every read, as the copy
    held = {(rng.randrange(-1, 13), rng.randrange(-1, 13)) for _ in range(10)}
    before = model.covered
    with model.covered_without(held) as mask:
        expect = before.copy()
        for r, c in held:
            if 0 <= r < 12 and 0 <= c < 12:
                expect[r, c] = False
        assert np.array_equal(mask, expect)
    assert np.array_equal(model.covered, before)
