"""A robot that keeps losing its claims to lower ids backs off before it looks for a goal
again (`Planner.back_off`): the first loss costs nothing, then 2, 4, 8 and 16 ticks, never
more than a 16th of the trip it had planned; sweeping again starts the count afresh."""

from __future__ import annotations

from agents.planner import Planner, PeerState
from agents.planner_backtrack import needs_check
from agents.states import Mode


def _claiming(planner: Planner, tick: int, goal: tuple[int, int], cost: float) -> None:
    planner.tick = tick
    planner.goal, planner.goal_cost = goal, cost
    planner.set_mode(Mode.BACKTRACKING)


def _first_look(planner: Planner, others: dict) -> int:
    """The first tick after the planner's at which an idle robot looks for a goal again, within
    100 ticks (-1: not within them, so a broken back-off fails instead of hanging)."""
    start = planner.tick
    for tick in range(start + 1, start + 101):
        planner.tick = tick
        if needs_check(planner, others):
            return tick
    return -1


def test_waits_double_after_the_first_loss_up_to_sixteen_ticks() -> None:
    planner = Planner(3, shape=(40, 40), start=(0, 0))
    looks = []
    tick = 10
    for _ in range(7):
        _claiming(planner, tick, (30, 30), 1000.0)
        planner.lose_claim(1)  # settled in tick `tick`: the next decision is at tick + 1
        assert planner.mode == Mode.IDLE and planner.goal is None
        look = _first_look(planner, {})
        looks.append(look - tick - 1)  # the ticks it skipped
        tick = look
    assert looks == [0, 2, 4, 8, 16, 16, 16]


def test_a_short_trip_waits_at_most_a_sixteenth_of_its_length() -> None:
    planner = Planner(3, shape=(40, 40), start=(0, 0))
    looks = []
    tick = 5
    for _ in range(5):
        _claiming(planner, tick, (3, 3), 40.0)  # 40 // 16: 2 ticks at most
        planner.lose_claim(2)
        look = _first_look(planner, {})
        looks.append(look - tick - 1)
        tick = look
    assert looks == [0, 2, 2, 2, 2]


def test_sweeping_again_starts_the_count_afresh() -> None:
    planner = Planner(3, shape=(40, 40), start=(0, 0))
    for tick in (10, 11):
        _claiming(planner, tick, (30, 30), 1000.0)
        planner.lose_claim(1)
    assert planner.claims_lost == 2
    planner.set_mode(Mode.SWEEPING)
    assert planner.claims_lost == 0
    _claiming(planner, 20, (30, 30), 1000.0)
    planner.lose_claim(1)
    assert _first_look(planner, {}) == 21


def test_a_goal_taken_by_a_lower_id_counts_as_a_lost_claim() -> None:
    """Out of reach, a lower id's claim of our goal comes with the world's next tick: we give
    the goal up while following our route, and that loss backs off like one settled."""
    planner = Planner(5, shape=(20, 20), start=(0, 0))
    planner.model.mark_covered((0, 0))
    planner.claims_lost = 1  # lost one already
    _claiming(planner, 30, (0, 5), 900.0)
    planner.start_route([(0, 0), (0, 5)], Mode.BACKTRACKING)
    rival = PeerState(cell=(10, 10), mode=Mode.BACKTRACKING, goal=(0, 5))
    planner.peers[2] = rival
    planner.team = {2}
    planner.decide()
    assert planner.goal is None and planner.mode == Mode.IDLE
    assert planner.claims_lost == 2 and planner.look_after == 30 + 2
    assert not needs_check(planner, planner.others())
