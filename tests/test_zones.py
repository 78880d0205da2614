"""The near exchange's pure parts: zones and reach (bus.zones), its keys (bus.keys), the near
settling rule (agents.settle_near) and what a robot takes from a tick's team (agents.protocol_near).
"""

from __future__ import annotations

import itertools
import random

import pytest

from agents.core.priority import settle_tick
from agents.planner import Planner
from agents.protocol_near import NearView, team_table
from agents.settle_near import is_fresh_claim, settle_near
from bus import zones as zones_module
from bus.codec import decode, encode
from bus.keys import KeySpace
from bus.schemas import MODES, MoveReply, Reserve, Tick
from bus.zones import (
    check_zone_cells,
    in_reach,
    listen_zones,
    reach,
    reach_of,
    zone_of,
)


def test_zone_of_cuts_the_floor_into_squares_from_the_top_left() -> None:
    assert zone_of((0, 0), 8) == (0, 0)
    assert zone_of((7, 7), 8) == (0, 0)
    assert zone_of((8, 15), 8) == (1, 1)
    assert zone_of((31, 2), 8) == (3, 0)


@pytest.mark.parametrize("size", [2, 3, 8])
def test_robots_close_enough_to_contest_a_cell_are_always_in_reach(size: int) -> None:
    """Two robots that could propose the same cell (at most 2 apart) see each other's
    reservation, wherever the zone borders fall; so do any two at most `size` apart."""
    for a in itertools.product(range(3 * size), repeat=2):
        for dr, dc in itertools.product(range(-size, size + 1), repeat=2):
            b = (a[0] + dr, a[1] + dc)
            if min(b) >= 0:
                assert in_reach(a, b, size), (a, b)


def test_reach_is_symmetric_and_matches_the_pairwise_rule() -> None:
    rng = random.Random(3)
    positions = {r: (rng.randrange(60), rng.randrange(60)) for r in range(1, 41)}
    sets = reach(positions, 8)
    for r, cell in positions.items():
        expected = {q for q, c in positions.items() if q != r and in_reach(cell, c, 8)}
        assert sets[r] == expected == reach_of(r, cell, positions, 8)
        assert all(r in sets[q] for q in sets[r])


def test_far_robots_are_out_of_reach() -> None:
    assert not in_reach((0, 0), (0, 16), 8)
    assert not in_reach((0, 0), (17, 3), 8)
    assert reach({1: (0, 0), 2: (40, 40), 3: (3, 9)}, 8) == {
        1: frozenset({3}),
        2: frozenset(),
        3: frozenset({1}),
    }


@pytest.mark.parametrize("size", [2, 5, 8])
def test_a_robot_listens_to_every_zone_it_may_reach_next_tick(size: int) -> None:
    """The zones a robot listens to at tick t hold every peer in its reach at t+1, whatever step
    either of them makes: no reservation of the next tick can precede the subscription."""
    for here in itertools.product(range(3 * size), repeat=2):
        zones = listen_zones(here, size)
        assert all(min(z) >= 0 for z in zones)
        for step in itertools.product((-1, 0, 1), repeat=2):
            there = (here[0] + step[0], here[1] + step[1])
            if min(there) < 0:
                continue
            zr, zc = zone_of(there, size)
            for dz in itertools.product((-1, 0, 1), repeat=2):
                z = (zr + dz[0], zc + dz[1])
                if min(z) >= 0:
                    assert z in zones, (here, there, z)


@pytest.mark.parametrize("size", [2, 3, 8])
def test_listen_zones_are_the_zones_around_every_next_cell(size: int) -> None:
    """The closed form is the definition: the zones around the zone of each cell the robot may
    stand on next tick (clamped at 0), for cells off the floor too (a hostile tick's)."""
    for here in itertools.product(range(-3, 4 * size), repeat=2):
        cells = {
            (max(here[0] + dr, 0), max(here[1] + dc, 0))
            for dr, dc in itertools.product((-1, 0, 1), repeat=2)
        }
        expected = {
            (zr + dr, zc + dc)
            for zr, zc in {zone_of(x, size) for x in cells}
            for dr, dc in itertools.product((-1, 0, 1), repeat=2)
            if zr + dr >= 0 and zc + dc >= 0
        }
        assert listen_zones(here, size) == expected, here


@pytest.mark.parametrize("seed", range(4))
def test_reach_of_a_few_robots_pair_by_pair_is_reach_by_zone(seed: int) -> None:
    rng = random.Random(seed)
    for _ in range(400):
        size = rng.choice((2, 3, 8))
        n = rng.randrange(1, 9)
        positions = {r: (rng.randrange(-4, 30), rng.randrange(-4, 30)) for r in range(1, n + 1)}
        by_zone = zones_module.reach({**positions, 100: (10_000, 10_000)}, size)  # > 8: by zone
        del by_zone[100]
        assert reach(positions, size) == by_zone, (positions, size)


@pytest.mark.parametrize("bad", [0, 1, -3, True, 2.5, "8"])
def test_zones_narrower_than_two_cells_are_refused(bad: object) -> None:
    with pytest.raises(ValueError, match="at least 2 cells"):
        check_zone_cells(bad)  # type: ignore[arg-type]


def test_near_keys_round_trip_and_name_their_robot() -> None:
    keys = KeySpace("team/a")
    key = keys.near_reserve(7, (3, 12))
    assert key == "team/a/v1/near/3/12/7"
    assert keys.parse_robot_key(key) == (7, "reserve")
    assert keys.near_zone((3, 12)) == "team/a/v1/near/3/12/*"
    assert keys.near_of(7) == "team/a/v1/near/*/*/7"
    for bad in ("team/a/v1/near/3/12/07", "team/a/v1/near/3/x/7", "team/a/v1/near/3/7"):
        assert keys.parse_robot_key(bad) is None
    with pytest.raises(ValueError):
        keys.near_reserve(7, (-1, 0))


def test_load_shedding_takes_a_near_key_for_its_robot_s_reservations() -> None:
    from bus.shedding import classify

    assert classify(KeySpace("a/b").near_reserve(3, (2, 5))) == ("robot 3", "reserve")


def _res(robot: int, cell, nxt, goal=None, cost: float = 0.0) -> Reserve:
    return Reserve(robot=robot, seq=1, tick=5, cell=cell, next=nxt, goal=goal, goal_cost=cost)


def test_near_settling_equals_the_all_to_all_rule_without_goal_contests() -> None:
    rng = random.Random(11)
    for _ in range(300):
        cells = rng.sample([(r, c) for r in range(6) for c in range(6)], 8)
        positions = dict(enumerate(cells, start=1))
        proposals = {}
        for r, (row, col) in positions.items():
            step = rng.choice([(0, 1), (1, 0), (0, -1), (-1, 0), None])
            nxt = None if step is None else (row + step[0], col + step[1])
            proposals[r] = _res(r, (row, col), nxt)
        lost, granted = settle_near(positions, proposals, 8)
        assert not lost and granted == settle_tick(positions, proposals)[1]


def test_a_goal_is_contested_only_within_reach() -> None:
    positions = {1: (0, 0), 2: (0, 40), 3: (2, 2)}
    goal = (20, 20)
    proposals = {
        1: _res(1, (0, 0), (0, 1), goal),
        2: _res(2, (0, 40), (0, 41), goal),
        3: _res(3, (2, 2), (2, 3), goal),
    }
    lost, granted = settle_near(positions, proposals, 8)
    assert lost == {3}  # 3 is in 1's reach; 2 is far from both and keeps it for now
    assert granted == {1: (0, 1), 2: (0, 41), 3: None}
    # the lower bid wins within reach, then the lower id
    proposals[3] = _res(3, (2, 2), (2, 3), goal, cost=1.0)
    proposals[1] = _res(1, (0, 0), (0, 1), goal, cost=2.0)
    assert settle_near(positions, proposals, 8)[0] == {1}


def test_a_robot_that_loses_its_goal_still_holds_the_cell_it_proposed() -> None:
    """Who wins a cell never depends on a goal contest: the loser stays, the cell stays empty."""
    positions = {1: (5, 5), 2: (5, 7), 3: (6, 6)}
    goal = (0, 0)
    proposals = {
        1: _res(1, (5, 5), (5, 4), goal),
        2: _res(2, (5, 7), (5, 6), goal),  # loses the goal to 1
        3: _res(3, (6, 6), (5, 6)),  # wants the cell 2 proposed
    }
    lost, granted = settle_near(positions, proposals, 8)
    assert lost == {2} and granted == {1: (5, 4), 2: None, 3: None}


def test_a_robot_with_a_new_claim_waits_a_tick_and_holds_its_cell() -> None:
    """A claim out of reach of a rival's in the same tick is learnt a tick later: the robot
    waits, so that it takes no step towards a goal it may have to give up."""
    positions = {1: (5, 5), 2: (5, 7)}
    proposals = {1: _res(1, (5, 5), (5, 6), goal=(0, 0)), 2: _res(2, (5, 7), (5, 6))}
    lost, granted = settle_near(positions, proposals, 8, fresh=frozenset({1}))
    assert not lost and granted == {1: None, 2: None}
    assert is_fresh_claim((0, 0), None) and is_fresh_claim((0, 0), (1, 1))
    assert not is_fresh_claim((0, 0), (0, 0)) and not is_fresh_claim(None, (0, 0))


def test_nobody_enters_a_cell_a_robot_stands_on() -> None:
    positions = {1: (1, 1), 2: (1, 2)}
    proposals = {1: _res(1, (1, 1), (1, 2)), 2: _res(2, (1, 2), (1, 1))}
    assert settle_near(positions, proposals, 8)[1] == {1: None, 2: None}


def test_each_robot_alone_settles_its_own_move_as_the_world_does() -> None:
    """A robot knows only the reservations of its reach; its own outcome by the near rule on
    those is the world's outcome on all of them (the property lockstep rests on)."""
    rng = random.Random(5)
    size = 4
    for _ in range(200):
        cells = rng.sample([(r, c) for r in range(20) for c in range(20)], 25)
        positions = dict(enumerate(cells, start=1))
        goals = [(rng.randrange(20), rng.randrange(20)) for _ in range(4)]
        proposals = {}
        for r, (row, col) in positions.items():
            step = rng.choice([(0, 1), (1, 0), (0, -1), (-1, 0), (1, 1), None])
            nxt = None if step is None else (row + step[0], col + step[1])
            goal = rng.choice([*goals, None, None])
            proposals[r] = _res(r, (row, col), nxt, goal, cost=rng.choice([0.0, 1.0, 2.0]))
        fresh = frozenset(r for r in positions if rng.random() < 0.2)
        world_lost, world = settle_near(positions, proposals, size, fresh=fresh)
        sets = reach(positions, size)
        for r in positions:
            mine = {q: proposals[q] for q in (*sets[r], r)}
            lost, granted = settle_near(positions, mine, size, fresh=fresh & {r})
            assert granted[r] == world[r] and (r in lost) == (r in world_lost)


def _tick(team, moved=(), zone: int = 8, tick: int = 9) -> Tick:
    return Tick(
        seq=1, tick=tick, robots=tuple(e[0] for e in team), moved=moved, team=team, zone=zone
    )


def test_a_tick_with_a_team_round_trips_on_the_wire() -> None:
    tick = _tick(((1, 2, 3, 0, -1, -1, 0), (2, 30, 4, 1, 7, 7, 1)))
    assert decode(encode(tick)) == tick


def test_the_team_of_a_tick_tells_a_robot_of_the_peers_out_of_reach() -> None:
    planner = Planner(1, shape=(40, 40), start=(0, 0))
    view = NearView(1, 8)
    sensed = MoveReply(robot=3, seq=1, tick=8, granted=True, cell=(30, 30), obstacles=((31, 31),))
    team = (
        (1, 0, 0, MODES.index("sweeping"), -1, -1, 0),
        (2, 3, 4, MODES.index("sweeping"), -1, -1, 0),
        (3, 30, 30, MODES.index("backtracking"), 35, 35, 0),
        (4, 39, 0, MODES.index("idle"), -1, -1, 1),
    )
    view.take_tick(_tick(team, moved=(sensed,)), planner)
    assert view.reach == {2}
    assert view.listen is not None and zone_of((3, 30), 8) not in view.listen
    far = planner.peers[3]
    assert far.cell == (30, 30) and far.mode == "backtracking" and far.goal == (35, 35)
    assert far.ahead == () and far.reserved is None
    assert planner.peers[4].settled and planner.peers[4].goal is None
    # what it covered and sensed joins M a tick later, as from the Reserve it would have sent
    assert not planner.model.is_covered((30, 30))
    moved_on = ((1, 0, 0, 0, -1, -1, 0), (3, 30, 31, 1, 35, 35, 0))
    view.take_tick(_tick(moved_on, tick=10), planner)
    assert planner.model.is_covered((30, 30)) and planner.model.is_obstacle((31, 31))
    assert not planner.model.is_covered((30, 31)) and planner.peers[3].cell == (30, 31)
    view.take_tick(_tick(moved_on, tick=10), planner)  # the same tick again: taken once
    assert not planner.model.is_covered((30, 31))
    assert view.hears(_res(2, (3, 4), None)) and not view.hears(_res(3, (30, 30), None))


@pytest.mark.parametrize("seed", range(3))
def test_a_ticks_table_gives_each_robot_its_reach_and_its_own_entry(seed: int) -> None:
    """One TeamTable serves every robot of the tick: its reach is bus.zones.reach_of of the
    tick's cells (off-floor ones too), its held claim comes from its first entry."""
    rng = random.Random(seed)
    for _ in range(50):
        team = tuple(
            (r, rng.randrange(-9, 60), rng.randrange(-9, 60), 0, -1, -1, 0) for r in range(1, 13)
        )
        team += ((5, 1, 1, 0, 3, 3, 0),)  # robot 5 twice: its cell is the last entry's
        table = team_table(_tick(team), 8)
        assert team_table(_tick(team), 8) is not table  # another tick, another table
        assert team_table(_tick(team), 3) is not team_table(_tick(team), 8)
        positions = {e[0]: (e[1], e[2]) for e in team}
        assert table.positions == positions and table.first[5] == team[4]
        for r, cell in positions.items():
            assert table.reach_of(r, cell, 8) == reach_of(r, cell, positions, 8)


def test_a_hostile_team_entry_is_taken_without_a_crash() -> None:
    planner = Planner(1, shape=(10, 10), start=(0, 0))
    view = NearView(1, 8)
    team = ((1, 0, 0, 0, -1, -1, 0), (2, 500, -7, 99, 10**6, -2, 5))
    view.take_tick(_tick(team, zone=1), planner)  # zone 1 is no zone: ours stays
    assert view.zone_cells == 8
    assert planner.peers[2].mode == "sweeping" and planner.peers[2].goal is None


@pytest.mark.parametrize("hostile", [False, True])
def test_many_far_peers_join_m_as_one_by_one(
    hostile: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A big team's far peers join M from the table's arrays in the kernel: the same M as the
    Python path, with peers in reach, a peer gone from the team, one named twice, off-floor
    cells and (hostile) a cell beyond int64."""
    import agents.protocol_near as near

    rng = random.Random(7)
    ticks = []
    for t in range(1, 6):
        team = [
            (r, rng.randrange(-2, 42), rng.randrange(-2, 42), 0, -1, -1, 0) for r in range(1, 25)
        ]
        if t == 3:
            team.pop(9)  # robot 10 misses a tick
        if t == 4:
            team.append(team[3])  # robot 4 named twice
        if hostile and t == 2:
            team[5] = (6, 2**63, 3, 0, -1, -1, 0)
        moved = tuple(
            MoveReply(
                robot=e[0],
                seq=t,
                tick=t,
                granted=True,
                cell=(e[1], e[2]),
                obstacles=((e[1] + 1, e[2]), (e[1], e[2] - 1)),
            )  # fmt: skip
            for e in team[::2]
        )
        ticks.append(_tick(tuple(team), tick=t, moved=moved))

    def run(flat_from: int) -> Planner:
        monkeypatch.setattr(near, "_FLAT_LEARN", flat_from)
        planner = Planner(1, shape=(40, 40), start=(0, 0))
        view = NearView(1, 8)
        for i, tick in enumerate(ticks):
            view.took = frozenset({2, 3}) if i % 2 else frozenset()
            view.take_tick(tick, planner)
        return planner

    kernel, python = run(2), run(10**9)
    assert kernel.model.covered_count() == python.model.covered_count() > 20
    assert (kernel.model.covered == python.model.covered).all()
    assert (kernel.model.obstacle == python.model.obstacle).all()
