"""The robot's wire protocol (agents/protocol.py) without any I/O: messages and clock values in,
messages out. What a robot does when the world's ticks, its peers' reservations and the answers
to its queries come early, late, twice or never; its phases move only along the table in
agents/states.py."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from unittest import mock

import pytest

from agents.options import FREE, RobotOptions
from agents.protocol import RobotProtocol
from agents.states import TRANSITIONS, Mode, Phase, ProtocolError
from bus.schemas import (
    WORLD_ID,
    GoalClaim,
    Message,
    MoveReply,
    MoveRequest,
    Pose,
    Reserve,
    RunResult,
    SenseReply,
    SenseRequest,
    Status,
    Tick,
)

SHAPE = (6, 6)
WALL = ((0, 0), (0, 1), (0, 2))  # north of (1, 1): robot 1 sweeps south from there


def joined(tick: int = 0) -> SenseReply:
    return SenseReply(robot=1, seq=1, cell=(1, 1), obstacles=WALL, shape=SHAPE, tick=tick)


def robot(**options: object) -> RobotProtocol:
    return RobotProtocol(
        1, shape=SHAPE, start=(1, 1), options=RobotOptions(**options), joined=joined()
    )


def tick(t: int, *moved: MoveReply, robots: tuple[int, ...] = (1,), inc: int = 0) -> Tick:
    return Tick(robot=WORLD_ID, seq=t + 1, inc=inc, tick=t, robots=robots, moved=moved)


def granted(res: Reserve) -> MoveReply:
    assert res.next is not None
    return MoveReply(robot=res.robot, seq=res.seq, tick=res.tick, granted=True, cell=res.next)


def peer_reserve(t: int, seq: int = 1, cell: tuple[int, int] = (4, 4)) -> Reserve:
    return Reserve(robot=2, seq=seq, tick=t, cell=cell, next=None)


def reserve_of(out: list[Message], t: int) -> Reserve:
    (res,) = [m for m in out if isinstance(m, Reserve) and m.tick == t]
    return res


def kinds(out: list[Message]) -> list[str]:
    return [m.TAG for m in out]


# -- the transition table ----------------------------------------------------------------------


def test_the_table_names_every_phase_and_only_phases() -> None:
    assert set(TRANSITIONS) == set(Phase)
    for phase, targets in TRANSITIONS.items():
        assert targets and all(isinstance(t, Phase) for t in targets), phase
        assert phase not in targets  # staying is not a transition


def test_a_transition_outside_the_table_is_refused() -> None:
    p = robot()
    assert p.phase is Phase.WAIT_TICK
    with pytest.raises(ProtocolError, match="wait_tick -> moving"):
        p.goto(Phase.MOVING)


@contextmanager
def recording_transitions() -> Iterator[set[tuple[Phase, Phase]]]:
    seen: set[tuple[Phase, Phase]] = set()
    real = RobotProtocol.goto

    def goto(self: RobotProtocol, phase: Phase) -> None:
        before = self.phase
        real(self, phase)
        if self.phase is not before:
            seen.add((before, self.phase))

    with mock.patch.object(RobotProtocol, "goto", goto):
        yield seen


def test_every_transition_the_protocol_makes_is_in_the_table_and_each_is_made() -> None:
    """Whole runs (lockstep in router order and in any order, free mode) and the awkward
    moments below: every change of phase is one the table lists, and the table lists none that
    never happens."""
    from deploy.scenario import build_scenario
    from sim_world.simulator import SimOptions, simulate
    from tests.async_delivery import run_shuffled
    from tests.free_delivery import run_free

    scenario = build_scenario("fig5", robots=3, placement="random", seed=1)
    free, starts = scenario.grid_map.free, list(scenario.starts)
    with recording_transitions() as seen:
        simulate(scenario.grid_map, starts, SimOptions())
        run_shuffled(free, starts, seed=1, causal=False)
        run_free(free, starts, seed=1, limit_s=60)
        for scenario_test in (
            test_a_tick_that_comes_before_a_peers_reservation_waits_for_it,
            test_a_held_tick_closes_the_robots_tick_after_late_reserve_s,
            test_the_world_is_asked_when_a_tick_cannot_tell_the_outcome,
            test_a_restarting_robot_holds_what_arrives_until_it_has_caught_up,
            test_a_stalled_loop_fences_the_robot_and_it_rejoins_with_a_new_incarnation,
            test_a_robot_that_rejoins_while_holding_a_tick_takes_it_after,
            test_a_restarted_world_restarts_the_tick_being_settled,
        ):
            scenario_test()
    made = {(a, b) for a, targets in TRANSITIONS.items() for b in targets}
    assert seen <= made, seen - made
    assert seen == made, f"never made: {made - seen}"


# -- lockstep ----------------------------------------------------------------------------------


def test_a_tick_is_answered_with_a_reservation_first_and_no_move() -> None:
    p = robot()
    p.handle(tick(0), 0.0)
    out = p.drain_outbox()
    assert kinds(out) == ["reserve", "pose", "status"]  # what the world waits for first
    res = reserve_of(out, 0)
    assert (res.cell, res.next, res.mode) == ((1, 1), (2, 1), Mode.SWEEPING)
    assert not any(isinstance(m, MoveRequest) for m in out)  # the world settles it itself
    move = p.committed_move  # the robot is alone: its tick is settled at once
    assert move is not None and (move.tick, move.src, move.dst) == (0, (1, 1), (2, 1))
    assert p.phase is Phase.MOVING


def test_the_next_tick_tells_the_outcome() -> None:
    p = robot()
    p.handle(tick(0), 0.0)
    first = reserve_of(p.drain_outbox(), 0)
    p.handle(tick(1, granted(first)), 0.1)
    assert p.planner.cell == (2, 1) and p.planner.path_length == 1.0
    second = reserve_of(p.drain_outbox(), 1)
    assert (second.cell, second.next) == ((2, 1), (3, 1))


def test_a_tick_without_our_outcome_means_we_did_not_move() -> None:
    p = robot()
    p.handle(tick(0), 0.0)
    p.drain_outbox()
    p.handle(tick(1), 0.1)  # the world closed tick 0 before our reservation came
    assert p.planner.cell == (1, 1) and p.planner.refusals == 1
    second = reserve_of(p.drain_outbox(), 1)
    assert (second.cell, second.next) == ((1, 1), (2, 1))


def test_a_refusal_from_elsewhere_than_we_believe_puts_us_where_the_world_has_us() -> None:
    """A forged tick told us we moved to (3, 3); the world, which has us at (2, 1), refuses our
    next move from there: we take its cell and plan from it, with no length travelled."""
    p = robot()
    p.handle(tick(0), 0.0)
    first = reserve_of(p.drain_outbox(), 0)
    p.handle(tick(1, granted(first)), 0.1)
    forged = MoveReply(robot=1, seq=9, tick=1, granted=True, cell=(3, 3))
    p.handle(tick(2, forged), 0.2)
    assert p.planner.cell == (3, 3)  # believed: nothing tells a forged tick apart
    length = p.planner.path_length
    bad = reserve_of(p.drain_outbox(), 2)
    refusal = MoveReply(robot=1, seq=10, tick=2, granted=False, cell=(2, 1), reason="not_adjacent")
    p.handle(tick(3, refusal), 0.3)
    assert bad.cell == (3, 3) and p.planner.cell == (2, 1)
    assert p.planner.path_length == length
    assert any(e["event"] == "relocated" for e in p.drain_events())
    assert reserve_of(p.drain_outbox(), 3).cell == (2, 1)


def test_our_pose_and_reservation_go_out_again_until_the_tick_ends() -> None:
    p = robot()
    p.handle(tick(0), 0.0)
    out = p.drain_outbox()
    p.poll(0.05)
    assert p.drain_outbox() == []
    p.poll(0.1)
    again = p.drain_outbox()
    assert again == [m for m in out if isinstance(m, Reserve | Pose)]  # same seq: copies
    p.handle(tick(1, granted(reserve_of(out, 0))), 0.15)
    p.drain_outbox()
    p.poll(0.3)
    assert all(m.tick == 1 for m in p.drain_outbox())  # tick 0's are no longer sent


def test_a_peers_copies_and_stale_incarnations_are_dropped() -> None:
    p = robot()
    p.handle(tick(0, robots=(1, 2)), 0.0)
    p.handle(peer_reserve(0, seq=5), 0.0)
    assert p.phase is Phase.MOVING
    p.handle(peer_reserve(0, seq=5), 0.05)  # a copy: robot 2 is known now, and so is seq 5
    p.handle(tick(1, robots=(1, 2)), 0.1)
    assert p.phase is Phase.RESERVES  # waits for robot 2's reservation of tick 1
    p.handle(peer_reserve(1, seq=5), 0.1)  # not newer than what it has
    assert p.phase is Phase.RESERVES
    p.handle(Reserve(robot=2, seq=9, inc=-1, tick=1, cell=(4, 4), next=None), 0.1)
    assert p.phase is Phase.RESERVES  # an earlier incarnation
    p.handle(peer_reserve(1, seq=6), 0.1)
    assert p.phase is Phase.MOVING


def test_a_silent_peer_is_left_out_after_the_phase_timeout() -> None:
    p = robot(phase_timeout_s=1.0)
    p.handle(tick(0, robots=(1, 2)), 0.0)
    p.poll(0.9)
    assert p.phase is Phase.RESERVES
    p.poll(1.01)
    assert p.phase is Phase.MOVING
    events = p.drain_events()
    assert {"event": "phase_timeout", "phase": "reserves", "missing": [2]}.items() <= next(
        e for e in events if e["event"] == "phase_timeout"
    ).items()


def test_a_tick_that_comes_before_a_peers_reservation_waits_for_it() -> None:
    """One router may pass on a reservation just after the tick it caused: the robot holds
    the tick, settles with the reservation as every peer did, and then takes the tick."""
    p = robot()
    p.handle(tick(0, robots=(1, 2)), 0.0)
    first = reserve_of(p.drain_outbox(), 0)
    p.handle(tick(1, granted(first), robots=(1, 2)), 0.05)
    assert p.phase is Phase.HOLDING_TICK and p.tick == 0
    p.handle(tick(1, granted(first), robots=(1, 2)), 0.1)  # the world repeats it: still held
    p.poll(0.15)
    assert p.phase is Phase.HOLDING_TICK and p.tick == 0
    assert all(m.tick == 0 for m in p.drain_outbox())  # tick 0's copies only
    p.handle(peer_reserve(0), 0.16)
    assert p.tick == 1 and p.planner.cell == (2, 1)
    second = reserve_of(p.drain_outbox(), 1)
    assert (second.cell, second.next) == ((2, 1), (3, 1))
    assert not any(e["event"] == "tick_closed" for e in p.drain_events())


def test_a_peers_next_reservation_overtaking_anothers_leaves_the_tick_as_it_was() -> None:
    """Over several routers, peer 2's reservation of tick 1 can come before peer 3's of tick 0
    (3's goes a slower way than the tick and 2's answer to it): tick 0 still settles on 2's
    reservation of tick 0, and the one of tick 1 counts for tick 1."""
    p = robot()
    p.handle(tick(0, robots=(1, 2, 3)), 0.0)
    first = reserve_of(p.drain_outbox(), 0)
    p.handle(Reserve(robot=2, seq=1, tick=0, cell=(4, 4), next=None), 0.01)
    p.handle(tick(1, granted(first), robots=(1, 2, 3)), 0.02)
    assert p.phase is Phase.HOLDING_TICK
    p.handle(Reserve(robot=2, seq=2, tick=1, cell=(4, 4), next=(4, 3)), 0.03)
    assert p.phase is Phase.HOLDING_TICK and p.waiting == {3}
    p.handle(Reserve(robot=3, seq=1, tick=0, cell=(4, 1), next=None), 0.04)
    assert p.tick == 1 and p.planner.peers[2].cell == (4, 4)
    assert p.phase is Phase.RESERVES and p.waiting == {3}  # 2's of tick 1 is in already
    assert not any(e["event"] == "tick_closed" for e in p.drain_events())


def test_a_held_tick_closes_the_robots_tick_after_late_reserve_s() -> None:
    """Robot 2 never reserved (lost, or skipped): the world settled tick 0 without it, so
    robot 1 commits on what it has, takes the outcome, and goes on."""
    p = robot(late_reserve_s=0.2)
    p.handle(tick(0, robots=(1, 2)), 0.0)
    first = reserve_of(p.drain_outbox(), 0)
    p.handle(tick(1, granted(first), robots=(1,)), 0.05)
    p.poll(0.2)
    assert p.phase is Phase.HOLDING_TICK
    p.poll(0.26)
    assert p.tick == 1 and p.planner.cell == (2, 1) and p.planner.refusals == 0
    closed = [e for e in p.drain_events() if e["event"] == "tick_closed"]
    assert [e["missing"] for e in closed] == [[2]]


def test_without_a_hold_a_tick_closes_the_robots_tick_at_once() -> None:
    p = robot(late_reserve_s=0.0)
    p.handle(tick(0, robots=(1, 2)), 0.0)
    first = reserve_of(p.drain_outbox(), 0)
    p.handle(tick(1, granted(first), robots=(1, 2)), 0.05)
    assert p.tick == 1 and p.planner.cell == (2, 1) and p.phase is Phase.RESERVES


def test_the_world_is_asked_when_a_tick_cannot_tell_the_outcome() -> None:
    """A tick missed in between (it carried the outcome): the robot asks world/move with the
    move it committed to; what arrives meanwhile waits for the answer, in order."""
    p = robot()
    p.handle(tick(0, robots=(1, 2)), 0.0)
    first = reserve_of(p.drain_outbox(), 0)
    p.handle(peer_reserve(0), 0.0)
    committed = p.committed_move
    p.handle(tick(2, robots=(1, 2)), 0.1)  # tick 1, with our outcome, was lost
    assert p.phase is Phase.ASKING_WORLD
    (query,) = p.drain_outbox()
    assert query == committed and (query.tick, query.src, query.dst) == (0, (1, 1), (2, 1))
    p.handle(peer_reserve(2, seq=2), 0.12)  # held
    p.handle(granted(first), 0.2)  # the world's answer
    assert p.planner.cell == (2, 1) and p.tick == 2
    assert p.phase is Phase.MOVING  # tick 2 taken, with robot 2's reservation of it
    assert reserve_of(p.drain_outbox(), 2).cell == (2, 1)


def test_a_move_nobody_answers_was_not_made() -> None:
    p = robot()
    p.handle(tick(0), 0.0)
    p.drain_outbox()
    p.handle(tick(0, inc=1), 0.1)  # a restarted world: it may not know our move
    (query,) = p.drain_outbox()
    assert isinstance(query, MoveRequest) and p.phase is Phase.ASKING_WORLD
    p.no_answer(query, 5.0)
    assert p.planner.cell == (1, 1) and p.planner.refusals == 1
    events = p.drain_events()
    assert any(e["event"] == "move_refused" and e["reason"] == "no world" for e in events)
    assert any(e["event"] == "world_restarted" for e in events)
    assert reserve_of(p.drain_outbox(), 0).cell == (1, 1)  # the new world's tick 0


def test_a_restarted_world_restarts_the_tick_being_settled() -> None:
    p = robot()
    p.handle(tick(5, robots=(1, 2)), 0.0)
    assert p.phase is Phase.RESERVES
    p.handle(tick(3, robots=(1, 2), inc=1), 0.1)  # a new world, continuing from what it heard
    assert p.tick == 3 and p.world_inc == 1 and p.phase is Phase.RESERVES
    assert reserve_of(p.drain_outbox(), 3).cell == (1, 1)


def test_a_silent_world_is_told_where_we_are_once_a_second() -> None:
    p = robot(world_silence_s=1.0)
    p.handle(tick(0), 0.0)
    p.drain_outbox()
    pings = []
    for now in (0.5, 1.05, 1.6, 2.0, 2.7):
        p.poll(now)
        pings += [(now, m) for m in p.drain_outbox() if isinstance(m, SenseRequest)]
    # the clock starts at the first poll (0.5); no tick since: at 1.6, then a second later
    assert [now for now, _ in pings] == [1.6, 2.7]
    assert [(m.start, m.tick, m.seq) for _, m in pings] == [((1, 1), 0, 0)] * 2


def test_a_robot_left_out_of_three_ticks_rejoins_with_the_incarnation_it_is_given() -> None:
    p = robot(rejoin_after_ticks=3)
    for t in range(3):
        p.handle(tick(t, robots=(2,)), float(t))
        p.poll(float(t))
    assert p.rejoin_due == "the world left us out of its ticks (presumed dead)"
    p.rejoin(77, 3.0)
    out = p.drain_outbox()
    claim = next(m for m in out if isinstance(m, GoalClaim))
    ping = next(m for m in out if isinstance(m, SenseRequest))
    assert claim.inc == ping.inc == p.inc == 77 and claim.goal is None
    assert p.rejoin_due is None and p.holds_token and p.planner.mode is Mode.IDLE
    p.handle(tick(3), 3.5)
    assert reserve_of(p.drain_outbox(), 3).inc == 77


def test_a_stalled_loop_fences_the_robot_and_it_rejoins_with_a_new_incarnation() -> None:
    p = robot(fence_after_s=1.5, fence_hold_s=0.5)
    p.handle(tick(0, robots=(1, 2)), 0.0)
    p.drain_outbox()
    p.loop_stalled(1.0, 1.0)
    assert p.holds_token and p.rejoin_due is None
    p.loop_stalled(2.0, 3.0)
    assert not p.holds_token and p.rejoin_due == "loop stalled 2.0 s"
    p.rejoin(9, 3.0)
    assert p.phase is Phase.WAIT_TICK
    out = p.drain_outbox()
    assert kinds(out) == ["claim"]  # the claim goes, no ping before the fence is over
    p.poll(3.3)
    assert not p.holds_token and p.drain_outbox() == []
    p.poll(3.5)
    assert p.holds_token
    (ping,) = p.drain_outbox()
    assert isinstance(ping, SenseRequest) and ping.inc == 9
    assert p.fences == 1 and p.rejoins == 1


def test_a_fenced_robot_left_out_of_the_ticks_comes_back_once_not_over_and_over() -> None:
    """The world goes on ticking without a fenced robot: those ticks do not count as being left
    out, or it would rejoin again before its token is back, and again, for ever."""
    p = robot(fence_after_s=1.5, fence_hold_s=0.5, rejoin_after_ticks=3)
    p.handle(tick(0, robots=(1, 2)), 0.0)
    p.drain_outbox()
    p.loop_stalled(6.0, 6.0)
    p.rejoin(9, 6.0)
    p.drain_outbox()
    for t in range(1, 50):  # 100 ticks a second without us during the 0.5 s fence hold
        now = 6.0 + t / 100
        p.handle(tick(t, robots=(2,)), now)
        p.poll(now)
        assert p.rejoin_due is None, f"rejoin due again at tick {t}"
    assert not p.holds_token
    p.poll(6.5)
    assert p.rejoins == 1 and p.holds_token  # the hold is over: token back, the world pinged
    assert any(isinstance(m, SenseRequest) and m.inc == 9 for m in p.drain_outbox())
    p.handle(tick(50, robots=(1, 2)), 6.51)
    assert reserve_of(p.drain_outbox(), 50).inc == 9


def test_a_robot_that_rejoins_while_holding_a_tick_takes_it_after() -> None:
    p = robot()
    p.handle(tick(0, robots=(1, 2)), 0.0)
    p.drain_outbox()
    p.handle(tick(1, robots=(1, 2)), 0.05)
    assert p.phase is Phase.HOLDING_TICK
    p.rejoin(5, 0.1)
    assert p.tick == 1 and p.phase is Phase.RESERVES
    assert reserve_of(p.drain_outbox(), 1).inc == 5


def test_a_restarting_robot_holds_what_arrives_until_it_has_caught_up() -> None:
    """The first move goes south, not north into the wall it had not sensed before its model
    came: a tick that arrives meanwhile waits (a restart once got a world refusal this way)."""
    p = RobotProtocol(1, shape=SHAPE, start=(1, 1), joined=joined(tick=40))
    assert p.phase is Phase.CATCHING_UP
    p.handle(tick(40), 0.0)
    p.poll(0.1)
    assert p.drain_outbox() == [] and p.tick == -1
    p.caught_up([(1, 1), (1, 2)], [], 0.3)
    assert p.phase is Phase.MOVING and p.tick == 40
    res = reserve_of(p.drain_outbox(), 40)
    assert (res.cell, res.next) == ((1, 1), (2, 1))


def test_the_run_result_is_taken_at_once() -> None:
    p = RobotProtocol(1, shape=SHAPE, start=(1, 1), joined=joined(tick=40))
    p.handle(RunResult(seq=1, coverage=1.0, complete=True, finished=True, reason="done"), 0.0)
    assert p.result is not None


def test_without_a_join_the_protocol_asks_where_it_stands() -> None:
    p = RobotProtocol(1, shape=SHAPE, start=(1, 1))
    (ask,) = p.drain_outbox()
    assert isinstance(ask, SenseRequest) and ask.robot == 1
    p.handle(joined(), 0.0)
    assert p.planner.model.is_obstacle((0, 1))


# -- free mode ---------------------------------------------------------------------------------


def test_free_mode_steps_on_the_clock_and_sends_each_move() -> None:
    p = robot(mode=FREE, step_period_s=0.05)
    p.handle(tick(0), 0.0)  # a world's tick means nothing in free mode
    assert p.drain_outbox() == [] and p.tick == -1
    p.poll(1.0)
    out = p.drain_outbox()
    assert kinds(out) == ["reserve", "pose", "status"] and p.phase is Phase.RESERVES
    p.poll(1.01)  # the reservation window: 40% of a period
    assert p.drain_outbox() == []
    p.poll(1.02)
    (move,) = p.drain_outbox()
    assert isinstance(move, MoveRequest) and (move.src, move.dst) == ((1, 1), (2, 1))
    p.handle(MoveReply(robot=1, seq=3, tick=move.tick, granted=True, cell=(2, 1)), 1.03)
    assert p.phase is Phase.WAIT_TICK and p.planner.cell == (2, 1)
    p.poll(1.04)
    assert p.drain_outbox() == []  # the next step starts a period after the last
    p.poll(1.05)
    assert reserve_of(p.drain_outbox(), 1).cell == (2, 1)


def test_free_mode_gives_way_to_a_lower_ids_reservation() -> None:
    p = RobotProtocol(3, shape=SHAPE, start=(1, 1), options=RobotOptions(mode=FREE))
    p.handle(SenseReply(robot=3, seq=1, cell=(1, 1), obstacles=WALL, shape=SHAPE), 0.0)
    p.drain_outbox()
    p.handle(Pose(robot=2, seq=1, tick=0, cell=(3, 1)), 0.5)
    p.handle(Reserve(robot=2, seq=2, tick=0, cell=(3, 1), next=(2, 1)), 0.5)
    p.poll(1.0)
    p.poll(1.03)
    moves = [m for m in p.drain_outbox() if isinstance(m, MoveRequest)]
    assert [m.dst for m in moves] == [None] and p.planner.waits == 1


def test_status_counts_what_the_planner_did() -> None:
    p = robot()
    p.handle(tick(0), 0.0)
    first = reserve_of(p.drain_outbox(), 0)
    p.handle(tick(1, granted(first)), 0.1)
    status = p.status()
    assert isinstance(status, Status)
    assert (status.cell, status.path_length, status.mode, status.tick) == (
        (2, 1),
        1.0,
        "sweeping",
        1,
    )
