"""`WorldCore` on its own: no bus, no event loop, time as an argument.

The lockstep clock (joining, settling, re-sending, skipping the silent, presuming the dead),
the answered-request memory and a restarted world continuing the team's clock, each checked on
the messages the core takes in and leaves in its outbox.
"""

from __future__ import annotations

import pytest

from bus.plausibility import UNCONFIRMED_RESULT
from bus.schemas import (
    WORLD_ID,
    LogRequest,
    MoveReply,
    MoveRequest,
    Reserve,
    RunResult,
    SenseReply,
    SenseRequest,
    Tick,
    WorldLog,
)
from sim_world.maps import load_map
from sim_world.world_core import (
    JOIN_POLL_S,
    TRANSITIONS,
    WorldCore,
    WorldOptions,
    WorldPhase,
)

# fig5's open top-left corner: (1, 2) lies between robots 1 and 2, (2, 1) south of robot 1
STARTS = {1: (1, 1), 2: (1, 3), 3: (3, 1)}
FIG5 = load_map("fig5")


class Recorder(WorldCore):
    """A core that records every phase it enters."""

    def __init__(self, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        self.phases: list[WorldPhase] = []
        super().__init__(*args, **kwargs)
        self.phases.append(self.phase)

    def _enter(self, phase: WorldPhase) -> None:
        super()._enter(phase)
        self.phases.append(phase)


def _core(robots=(1, 2), **options) -> Recorder:  # type: ignore[no-untyped-def]
    opts = WorldOptions(expected_robots=len(robots), monitor_wait_s=0, **options)
    core = Recorder(FIG5, opts, inc=5, now=0.0)
    for r in robots:
        reply = core.handle(SenseRequest(robot=r, seq=1, start=STARTS[r]), 0.0)
        assert isinstance(reply, SenseReply) and not reply.error
    return core


def _ticks(core: WorldCore) -> list[Tick]:
    return [m for m in core.drain_outbox() if isinstance(m, Tick)]


def _started(robots=(1, 2), **options) -> tuple[Recorder, Tick]:  # type: ignore[no-untyped-def]
    core = _core(robots, **options)
    core.poll(0.0)
    (tick0,) = _ticks(core)
    return core, tick0


def _reserve(robot: int, tick: int, nxt, *, seq: int = 10, goal=None) -> Reserve:  # type: ignore[no-untyped-def]
    return Reserve(robot=robot, seq=seq, tick=tick, cell=STARTS[robot], next=nxt, goal=goal)


def _outcomes(tick: Tick) -> dict[int, tuple[bool, tuple[int, int]]]:
    return {m.robot: (m.granted, m.cell) for m in tick.moved}


def test_the_clock_starts_once_the_team_has_joined_and_ticks_on_reservations() -> None:
    opts = WorldOptions(expected_robots=2, monitor_wait_s=0)
    core = Recorder(FIG5, opts, inc=5, now=0.0)
    core.handle(SenseRequest(robot=1, seq=1, start=STARTS[1]), 0.0)
    core.poll(0.0)
    assert core.phase is WorldPhase.JOINING and core.next_deadline() == JOIN_POLL_S
    core.handle(SenseRequest(robot=2, seq=1, start=STARTS[2]), 0.005)
    core.poll(0.01)
    (tick0,) = _ticks(core)
    assert (tick0.tick, tick0.robots, tick0.inc, tick0.moved) == (0, (1, 2), 5, ())
    core.handle(_reserve(1, 0, (2, 1)), 0.02)
    assert core.drain_outbox() == []  # still waiting for robot 2
    core.handle(_reserve(2, 0, None), 0.03)
    tick1, log0 = core.drain_outbox()  # the next tick first, then the log of the last
    assert isinstance(tick1, Tick) and tick1.tick == 1
    assert _outcomes(tick1) == {1: (True, (2, 1)), 2: (True, STARTS[2])}
    assert isinstance(log0, WorldLog) and log0.tick == 0 and log0.moves == ((1, 1, 1, 2, 1),)
    assert core.world.positions == {1: (2, 1), 2: STARTS[2]}


def test_a_contested_cell_goes_to_the_lowest_id() -> None:
    core, _ = _started(robots=(1, 2, 3))
    between = (1, 2)
    core.handle(_reserve(2, 0, between), 0.1)
    core.handle(_reserve(1, 0, between), 0.1)
    core.handle(_reserve(3, 0, (4, 1)), 0.1)
    (tick1,) = _ticks(core)
    assert _outcomes(tick1) == {1: (True, between), 2: (True, STARTS[2]), 3: (True, (4, 1))}
    assert core.world.collisions == 0


def test_a_goal_lost_to_a_lower_id_keeps_the_loser_in_place() -> None:
    core, _ = _started(robots=(1, 2))
    core.handle(_reserve(1, 0, (2, 1), goal=(5, 5)), 0.1)
    core.handle(_reserve(2, 0, (2, 3), goal=(5, 5)), 0.1)
    (tick1,) = _ticks(core)
    assert _outcomes(tick1) == {1: (True, (2, 1)), 2: (True, STARTS[2])}


def test_the_tick_is_resent_until_the_deadline_then_the_silent_are_skipped() -> None:
    core, tick0 = _started(tick_resend_s=0.25, tick_timeout_s=2.0)
    core.handle(_reserve(1, 0, (2, 1)), 0.1)
    for now in (0.25, 0.5, 0.75):
        assert core.next_deadline() == pytest.approx(now)
        core.poll(now)
        assert _ticks(core) == [tick0]  # the same tick again, nothing settled
    core.poll(2.0)
    (tick1,) = _ticks(core)
    # robot 1 moved; robot 2 was skipped: no outcome for it, and it stays where it is
    assert tick1.tick == 1 and tick1.robots == (1, 2) and _outcomes(tick1) == {1: (True, (2, 1))}
    assert core.world.positions[2] == STARTS[2] and core.dead == set()


def test_a_robot_silent_for_two_ticks_is_presumed_dead_until_it_senses_again() -> None:
    core, _ = _started(tick_timeout_s=1.0)
    core.handle(_reserve(1, 0, None), 0.1)
    core.poll(1.0)
    (tick1,) = _ticks(core)
    assert tick1.robots == (1, 2)
    core.handle(_reserve(1, 1, None, seq=11), 1.1)
    core.poll(2.0)
    (tick2,) = _ticks(core)
    assert tick2.robots == (1,) and core.dead == {2}
    core.handle(_reserve(1, 2, None, seq=12), 2.1)  # alone now: its reservation closes the tick
    (tick3,) = _ticks(core)
    assert tick3.robots == (1,)
    assert isinstance(core.handle(SenseRequest(robot=2, seq=2), 2.2), SenseReply)
    core.handle(_reserve(1, 3, None, seq=13), 2.3)
    (tick4,) = _ticks(core)
    assert tick4.robots == (1, 2) and core.dead == set()


def test_with_nobody_left_the_clock_idles_and_resumes_when_a_robot_is_back() -> None:
    core, _ = _started(robots=(1,))
    core.on_alive(1, False, 0.1)  # its token is gone: the tick closes without it
    assert core.phase is WorldPhase.IDLE and _ticks(core) == []
    core.poll(1.0)
    assert core.phase is WorldPhase.IDLE
    core.on_alive(1, True, 1.0)
    core.poll(core.next_deadline())
    (tick1,) = _ticks(core)
    assert tick1.tick == 1 and tick1.robots == (1,)


def test_a_move_asked_for_after_the_tick_is_answered_from_memory_not_applied_twice() -> None:
    core, _ = _started(robots=(1,))
    core.handle(_reserve(1, 0, (2, 1), seq=10), 0.1)
    (tick1,) = _ticks(core)
    (told,) = tick1.moved
    # the robot's brain asks with the move it committed to (its own seq): from memory
    asked = core.handle(MoveRequest(robot=1, seq=11, tick=0, src=STARTS[1], dst=(2, 1)), 0.2)
    assert asked == told
    again = core.handle(MoveRequest(robot=1, seq=11, tick=0, src=STARTS[1], dst=(2, 1)), 0.3)
    assert again == told and core.world.moves == 1
    # a retried query of this tick: answered once, and the tick no longer waits for the robot
    move = MoveRequest(robot=1, seq=12, tick=1, src=(2, 1), dst=(3, 1))
    first = core.handle(move, 0.4)
    (tick2,) = _ticks(core)
    assert core.handle(move, 0.5) == first and first.granted and first.cell == (3, 1)
    assert tick2.tick == 2 and tick2.moved == ()  # told by the query, not in the tick
    assert core.world.moves == 2


def test_a_reservation_after_its_tick_closed_is_not_applied_and_a_query_says_so() -> None:
    core, _ = _started(robots=(1,), tick_timeout_s=0.2)
    core.poll(0.2)
    (tick1,) = _ticks(core)
    core.handle(_reserve(1, 0, (2, 1)), 0.3)
    assert core.world.positions[1] == STARTS[1]
    late = core.handle(MoveRequest(robot=1, seq=3, tick=0, src=STARTS[1], dst=(2, 1)), 0.3)
    assert isinstance(late, MoveReply) and not late.granted and "stale tick" in late.reason


def test_a_restarted_world_continues_the_teams_clock() -> None:
    core = Recorder(FIG5, WorldOptions(expected_robots=1, monitor_wait_s=0), inc=6, now=0.0)
    # the robot tells the new world where it is and the last tick it saw
    reply = core.handle(SenseRequest(robot=1, seq=0, start=(2, 1), tick=57), 0.0)
    assert isinstance(reply, SenseReply) and reply.cell == (2, 1) and reply.tick == 58
    core.poll(0.0)
    (tick,) = _ticks(core)
    assert (tick.tick, tick.inc) == (58, 6)
    core.handle(SenseRequest(robot=1, seq=0, start=(2, 1), tick=80), 0.1)
    assert core.tick == 58  # once the clock runs, it is ours


def test_robots_are_placed_once_the_monitor_watches_or_its_wait_is_over() -> None:
    core = WorldCore(FIG5, WorldOptions(monitor_wait_s=10), inc=1, now=0.0)
    ask = SenseRequest(robot=1, seq=1, start=STARTS[1])
    assert core.handle(ask, 1.0) is None  # no answer: the robot asks again
    core.on_alive(WORLD_ID, True, 2.0)
    assert isinstance(core.handle(ask, 2.0), SenseReply)
    late = WorldCore(FIG5, WorldOptions(monitor_wait_s=10), inc=1, now=0.0)
    assert late.handle(ask, 9.0) is None
    assert isinstance(late.handle(ask, 10.5), SenseReply)


def test_a_bad_start_is_refused_in_one_line() -> None:
    core = WorldCore(FIG5, WorldOptions(monitor_wait_s=0), inc=1, now=0.0)
    wall = core.handle(SenseRequest(robot=1, seq=1, start=(0, 0)), 0.0)
    nowhere = core.handle(SenseRequest(robot=2, seq=1), 0.0)
    assert "is not a free cell" in wall.error and "gave no start cell" in nowhere.error
    core.handle(SenseRequest(robot=1, seq=2, start=STARTS[1]), 0.0)
    taken = core.handle(SenseRequest(robot=3, seq=1, start=STARTS[1]), 0.0)
    assert "occupied by robot 1" in taken.error
    assert core.handle(SenseRequest(robot=1, seq=3), 0.0).cell == STARTS[1]  # placed: no start


def test_the_run_ends_on_the_result_or_after_max_ticks_and_the_last_log_goes_out() -> None:
    core, _ = _started(robots=(1,))
    core.handle(_reserve(1, 0, None), 0.1)
    tick1, log0 = core.drain_outbox()
    core.handle(RunResult(seq=1, coverage=1.0, complete=True, finished=True, reason="done"), 0.2)
    assert core.phase is WorldPhase.DONE and core.next_deadline() is None
    core.handle(_reserve(1, 1, None, seq=11), 0.3)
    assert core.drain_outbox() == [] and core.tick == 1  # the clock has stopped
    assert core.handle(LogRequest(seq=1, tick=0), 0.3) == log0  # queries are still answered
    capped, _ = _started(robots=(1,), max_ticks=2)
    for tick in (0, 1):
        capped.handle(_reserve(1, tick, None, seq=10 + tick), 0.1 + tick)
    assert [(type(m).__name__, m.tick) for m in capped.drain_outbox()] == [
        ("Tick", 1),
        ("WorldLog", 0),
        ("WorldLog", 1),
    ]
    assert capped.phase is WorldPhase.DONE


def test_a_result_heard_while_the_monitor_runs_is_held_until_it_leaves() -> None:
    """A forged `monitor/result` (issue 13 stopped the world with one) changes nothing while the
    monitor's token stays; the monitor's own result is followed by its token going."""
    core, _ = _started(robots=(1,))
    core.on_alive(WORLD_ID, True, 0.0, zid="m0")
    forged = RunResult(seq=9, coverage=1.0, complete=True, finished=True, reason="finished")
    core.handle(forged, 0.1)
    core.handle(_reserve(1, 0, None), 0.2)
    assert core.phase is WorldPhase.TICKING and core.tick == 1  # the clock goes on
    core.handle(RunResult(seq=1, coverage=1.0, complete=True, finished=True, reason="done"), 0.3)
    assert core.phase is WorldPhase.TICKING and core.dropped[UNCONFIRMED_RESULT] == 1
    core.on_alive(WORLD_ID, False, 0.4, zid="m0")  # the monitor exits after its verdict
    assert core.phase is WorldPhase.DONE


def test_free_mode_moves_at_once_and_logs_on_its_period() -> None:
    opts = WorldOptions(mode="free", monitor_wait_s=0, log_period_s=0.1)
    core = Recorder(FIG5, opts, inc=1, now=0.0)
    core.handle(SenseRequest(robot=1, seq=1, start=STARTS[1]), 0.0)
    reply = core.handle(MoveRequest(robot=1, seq=2, tick=7, src=STARTS[1], dst=(2, 1)), 0.01)
    assert reply.granted and core.world.positions[1] == (2, 1)
    assert core.next_deadline() == pytest.approx(0.1)
    core.poll(0.1)
    (log1,) = core.drain_outbox()
    assert log1.tick == 1 and log1.moves == ((1, 1, 1, 2, 1),)
    core.close()
    assert core.phases == [WorldPhase.FREE, WorldPhase.DONE]


def test_every_phase_change_is_in_the_transition_table() -> None:
    assert TRANSITIONS[WorldPhase.DONE] == frozenset()
    assert set(TRANSITIONS) == set(WorldPhase)
    core, _ = _started(robots=(1,), tick_timeout_s=0.5)
    core.handle(_reserve(1, 0, None), 0.1)
    core.on_alive(1, False, 0.2)  # tick 1 closes without robot 1: nobody left
    core.on_alive(1, True, 0.8)
    core.poll(core.next_deadline())
    core.close()
    seen = list(zip(core.phases, core.phases[1:], strict=False))
    assert seen == [
        (WorldPhase.JOINING, WorldPhase.TICKING),
        (WorldPhase.TICKING, WorldPhase.TICKING),
        (WorldPhase.TICKING, WorldPhase.IDLE),
        (WorldPhase.IDLE, WorldPhase.TICKING),
        (WorldPhase.TICKING, WorldPhase.DONE),
    ]
    assert all(b in TRANSITIONS[a] for a, b in seen)
    with pytest.raises(AssertionError, match="no transition"):
        core._enter(WorldPhase.TICKING)
