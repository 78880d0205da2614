"""MonitorCore on its own: messages and clock values in, what it asks and decides out.

No bus and no event loop: each test drives the core the way the monitor process (or the
in-process simulator) does, and checks coverage, liveness, the verdict, the gap fill in the
world's log, the rebuild of a restarted monitor, and the messages it refuses.
"""

from __future__ import annotations

import numpy as np
import pytest

from bus.schemas import (
    BACKTRACKING,
    DONE,
    SWEEPING,
    WORLD_ID,
    GoalClaim,
    LogRequest,
    ModelRequest,
    Pose,
    Reserve,
    RunResult,
    Status,
    WorldInfo,
    WorldLog,
)
from sim_world.maps import GridMap, parse_ascii_map
from sim_world.monitor_core import (
    TRANSITIONS,
    Ask,
    MonitorCore,
    MonitorOptions,
    MonitorStartError,
    Note,
    Phase,
    Publish,
    Step,
)

ROOM = GridMap(
    name="room",
    free=parse_ascii_map("########\n#......#\n#......#\n########\n"),
    source="builtin:room",
)
WORLD_INC = 50
INC = 10  # the robots' incarnation


def _info(tick: int = 0, *, robots: tuple[int, ...] = (1, 2), expected: int = 0) -> WorldInfo:
    starts = {1: (1, 1, 1), 2: (2, 2, 1)}
    return WorldInfo(
        seq=1,
        inc=WORLD_INC,
        map_name="room",
        map_source="builtin:room",
        shape=ROOM.free.shape,
        mode="lockstep",
        tick=tick,
        robots=robots,
        expected_robots=expected,
        starts=tuple(starts[r] for r in robots),
    )


def _core(**options: object) -> MonitorCore:
    return MonitorCore(MonitorOptions(**options), 100.0, grid_of=lambda _info: ROOM)  # type: ignore[arg-type]


def _watching(**options: object) -> MonitorCore:
    core = _core(**options)
    core.handle(_info(), 100.0)
    assert core.phase is Phase.WATCHING
    return core


def _pose(robot: int, tick: int, cell: tuple[int, int], **kw: object) -> Pose:
    fields = {"seq": tick, "inc": INC, "mode": SWEEPING, **kw}
    return Pose(robot=robot, tick=tick, cell=cell, **fields)  # type: ignore[arg-type]


def _status(robot: int, cell: tuple[int, int], mode: str = DONE, inc: int = INC) -> Status:
    return Status(
        robot=robot,
        seq=99,
        inc=inc,
        tick=9,
        mode=mode,
        cell=cell,
        path_length=5.0,
        regions=1,
        backtracks=0,
        finished=mode == DONE,
    )


def _log(tick: int, *, inc: int = WORLD_INC) -> WorldLog:
    # robot 1 walks east along row 1, one cell a tick
    return WorldLog(
        seq=tick,
        inc=inc,
        tick=tick,
        moves=((1, 1, tick, 1, tick + 1),),
        positions=((1, 1, tick + 1), (2, 2, 1)),
        elapsed_s=tick / 10,
    )


def _asks(core: MonitorCore) -> list[Ask]:
    out = core.drain_outbox()
    assert all(isinstance(o, Ask) for o in out), out
    return out  # type: ignore[return-value]


def _moves(core: MonitorCore) -> list[int]:
    return [e["tick"] for e in core.events if e["event"] == "move"]


# -- phases ------------------------------------------------------------------------------------


def test_the_transition_table_is_the_only_way_between_phases() -> None:
    seen: list[Phase] = []
    core = _core()
    seen.append(core.phase)
    core.handle(_info(tick=7), 100.0)  # mid-run: a restarted monitor
    seen.append(core.phase)
    assert isinstance(_asks(core)[0].msg, ModelRequest)
    core.on_model(None, 100.5)
    seen.append(core.phase)
    core.finish("interrupted", 101.0)
    seen.append(core.phase)
    assert seen == [Phase.WAITING_INFO, Phase.REBUILDING, Phase.WATCHING, Phase.FINISHED]
    assert TRANSITIONS[(Phase.WAITING_INFO, Step.INFO_MID_RUN)] is Phase.REBUILDING
    assert TRANSITIONS[(Phase.REBUILDING, Step.MODEL)] is Phase.JOINING  # (nobody waited for)
    assert TRANSITIONS[(Phase.JOINING, Step.JOINED)] is Phase.WATCHING
    assert TRANSITIONS[(Phase.JOINING, Step.JOIN_TIMEOUT)] is Phase.WATCHING
    assert TRANSITIONS[(Phase.WATCHING, Step.OVER)] is Phase.FINISHED
    # FINISHED is final, and a run that never started has no result to finish with
    assert not [phase for phase, _step in TRANSITIONS if phase is Phase.FINISHED]
    assert (Phase.WAITING_INFO, Step.OVER) not in TRANSITIONS
    with pytest.raises(MonitorStartError, match="stopped before the world answered"):
        _core().finish("interrupted", 100.0)


def test_waiting_for_the_world_asks_again_and_gives_up_after_the_world_wait() -> None:
    core = _core(world_wait_s=2.0, info_retry_s=0.2)
    assert core.poll(100.0) is None
    (ask,) = _asks(core)
    assert isinstance(ask.msg, WorldInfo) and ask.timeout_s == 1.0
    assert core.poll(100.5) is None and not core.drain_outbox()  # one query out at a time
    core.answer(ask, [], 101.0)
    assert core.poll(101.1) is None and not core.drain_outbox()  # the retry waits 0.2 s
    core.poll(101.2)
    (again,) = _asks(core)
    with pytest.raises(MonitorStartError, match="no world answered in 2 s"):
        core.answer(again, [], 102.5)


def test_the_world_answers_and_the_monitor_watches_with_its_map() -> None:
    core = _core()
    core.poll(100.0)
    (ask,) = _asks(core)
    core.answer(ask, [_info()], 100.2)
    assert core.phase is Phase.WATCHING and core.grid_map is ROOM
    assert core.model is not None and sorted(core.model.robots) == [1, 2]
    assert core.model.covered[1, 1] and core.model.covered[2, 1]  # the starts


def test_a_map_of_another_shape_than_the_worlds_is_refused() -> None:
    other = GridMap(name="other", free=parse_ascii_map("#####\n#...#\n#####\n"), source="x")
    core = MonitorCore(MonitorOptions(), 0.0, grid_of=lambda _info: other)
    with pytest.raises(MonitorStartError, match=r"map other is \(3, 5\), the world's is"):
        core.handle(_info(), 0.0)


# -- the model and the verdict -----------------------------------------------------------------


def _sweep_room(core: MonitorCore, now: float) -> None:
    """The world's log of robot 1 covering the room: east along row 1, west along row 2."""
    path = [(1, c) for c in range(1, 7)] + [(2, c) for c in range(6, 0, -1)]
    for t, (src, dst) in enumerate(zip(path, path[1:], strict=False)):
        moves = ((1, *src, *dst),)
        core.handle(WorldLog(seq=t + 1, inc=WORLD_INC, tick=t, moves=moves), now)


def test_only_the_worlds_log_covers_cells_whatever_poses_say() -> None:
    core = _watching()
    core.handle(_pose(1, 3, (1, 4), trail=((1, 2), (1, 3))), 100.1)
    assert core.model is not None
    assert [c for c in range(1, 7) if core.model.covered[1, c]] == [1]  # its start alone
    core.handle(WorldLog(seq=4, inc=WORLD_INC, tick=1, moves=((1, 1, 1, 1, 2),)), 100.2)
    assert [c for c in range(1, 7) if core.model.covered[1, c]] == [1, 2]
    assert core.summary()["covered_cells"] == 3 and core.summary()["reachable_cells"] == 12


def test_finished_when_every_live_robot_is_done_and_not_before() -> None:
    core = _watching()
    _sweep_room(core, 100.4)
    core.handle(_status(1, (1, 6)), 100.5)
    assert core.poll(100.5) is None  # robot 2 still sweeps
    core.handle(_status(2, (2, 6)), 100.6)
    assert core.poll(100.6) == "finished"


def test_robots_that_say_they_are_done_on_a_floor_the_world_saw_half_covered_wait() -> None:
    """Their word alone ends the run only once it has held `done_grace_s`: a forger's "done"
    statuses must last that long, and the coverage it reports is still the world's."""
    core = _watching(done_grace_s=10.0)
    for robot in (1, 2):
        core.handle(_status(robot, (robot, 1)), 100.5)
    assert core.poll(100.5) is None and core.poll(110.4) is None
    assert core.poll(110.6) == "finished"
    assert core.finish("finished", 110.6)["coverage"] == round(2 / 12, 6)


def test_the_expected_team_must_have_joined_before_it_can_finish() -> None:
    core = _core(timeout_s=10.0)
    core.handle(_info(robots=(1,), expected=2), 100.0)
    _sweep_room(core, 100.4)
    core.handle(_status(1, (1, 6)), 100.5)
    assert core.poll(100.5) is None
    assert core.poll(111.0) == "finished"  # past the timeout, the robots that came are judged


# -- joining: the roster and the join timeout -------------------------------------------------


def _joining(expected: int = 2, **options: object) -> MonitorCore:
    """Robot 1 joined, the world waits for `expected`; robot 1 covers the room and is done."""
    core = _core(join_timeout_s=30.0, **options)
    core.handle(_info(robots=(1,), expected=expected), 100.0)
    assert core.phase is Phase.JOINING
    _sweep_room(core, 100.4)
    core.handle(_status(1, (2, 1)), 100.5)
    return core


def test_a_robot_on_the_roster_that_never_joins_is_absent_at_the_join_timeout() -> None:
    core = _joining()
    assert core.poll(100.5) is None and core.poll(129.9) is None  # robot 2 may still come
    assert core.phase is Phase.JOINING and core.absent() == [2]
    assert core.poll(130.0) == "finished"  # the robot that came covered what it can reach
    assert core.phase is Phase.WATCHING
    assert Note("robot 2 did not join within 30 s: absent, the team goes on") in (
        core.drain_outbox()
    )
    (event,) = [e for e in core.events if e["event"] == "absent"]
    assert event["absent"] == [2] and event["t_s"] == 30.0
    result = core.finish("finished", 130.0)
    assert result["coverage"] == 1.0 and result["reachable_cells"] == 12
    assert result["absent"] == [2] and result["join_timeout_s"] == 30.0
    assert result["roster"] == [{"id": 1, "status": "finished"}, {"id": 2, "status": "absent"}]
    assert [(r["id"], r["status"]) for r in result["robots"]] == [(1, "finished")]


def test_joining_ends_as_soon_as_the_whole_roster_joined() -> None:
    core = _joining()
    core.handle(_info(robots=(1, 2), expected=2), 101.0)  # robot 2 came: nobody is absent
    assert core.poll(101.0) is None  # and it still sweeps
    assert core.phase is Phase.WATCHING and core.absent() == []
    core.handle(_status(2, (2, 2)), 101.5)
    assert core.poll(101.5) == "finished"
    result = core.finish("finished", 101.5)
    assert result["absent"] == [] and [r["status"] for r in result["roster"]] == ["finished"] * 2


def test_a_robot_that_joins_after_the_join_timeout_is_not_absent() -> None:
    core = _core(join_timeout_s=30.0)
    core.handle(_info(robots=(1,), expected=2), 100.0)  # robot 1 sweeps, robot 2 is not here
    assert core.poll(130.0) is None and core.phase is Phase.WATCHING
    core.handle(_info(robots=(1, 2), expected=2), 131.0)  # late, but it came
    result = core.finish("timeout", 140.0)
    assert result["absent"] == []
    assert result["roster"] == [{"id": 1, "status": "working"}, {"id": 2, "status": "working"}]


def test_the_roster_flag_names_the_ids_the_run_waits_for() -> None:
    core = _core(join_timeout_s=5.0, roster=(1, 2, 5))
    core.handle(_info(robots=(1, 2)), 100.0)  # the world names no count
    assert core.roster() == {1, 2, 5} and core.absent() == [5]
    assert core.poll(104.9) is None and core.phase is Phase.JOINING
    core.poll(105.0)
    assert core.phase is Phase.WATCHING
    assert core.finish("stopped", 105.0)["absent"] == [5]


def test_without_a_count_or_a_roster_nobody_is_waited_for() -> None:
    core = _core(join_timeout_s=5.0)
    core.handle(_info(robots=(1,)), 100.0)
    assert core.phase is Phase.WATCHING and core.roster() == frozenset()


def test_nobody_joined_within_the_join_timeout_is_no_live_robot_and_nothing_covered() -> None:
    core = _core(join_timeout_s=30.0)
    core.handle(_info(robots=(), expected=2), 100.0)
    assert core.poll(129.0) is None
    assert core.poll(130.0) == "no live robot"
    result = core.finish("no live robot", 130.0)
    assert result["coverage"] == 0.0 and result["absent"] == [1, 2] and result["robots"] == []


def test_a_restarted_monitor_counts_the_join_timeout_from_the_worlds_clock() -> None:
    core = _core(join_timeout_s=30.0)
    core.handle(_info(tick=7, robots=(1,), expected=2), 100.0)  # mid-run
    core.on_model(None, 100.2)
    assert core.phase is Phase.JOINING
    core.handle(WorldLog(seq=6, inc=WORLD_INC, tick=6, elapsed_s=25.0), 100.5)  # 25 s of run
    assert core.joins.closes_at() == pytest.approx(105.5)
    assert core.poll(105.4) is None and core.phase is Phase.JOINING
    core.poll(105.6)
    assert core.phase is Phase.WATCHING and core.absent() == [2]


def test_a_dead_robot_is_left_out_and_the_survivors_can_finish() -> None:
    core = _watching()
    _sweep_room(core, 100.4)
    core.on_alive(2, "zid2", False, 101.0)
    core.handle(_status(1, (1, 6)), 101.5)
    assert core.poll(101.5) == "finished"
    assert [e["event"] for e in core.events if e["event"] != "move"] == ["lost"]
    result = core.finish("finished", 102.0)
    assert [r["alive"] for r in result["robots"]] == [True, False]


def test_no_live_robot_only_after_a_grace_and_while_the_world_still_answers() -> None:
    core = _watching(dead_grace_s=5.0)
    for robot in (1, 2):
        core.on_alive(robot, f"z{robot}", False, 101.0)
    assert core.poll(101.0) is None
    assert core.poll(101.1) is None
    (probe,) = _asks(core)  # all dead: is it our own link? ask the world
    assert isinstance(probe.msg, WorldInfo)
    core.answer(probe, [], 101.5)  # it does not answer: our link is down, not the team
    assert core.poll(106.5) is None
    (probe,) = _asks(core)
    core.answer(probe, [_info()], 106.6)
    assert core.poll(106.7) == "no live robot"


def test_a_token_that_comes_back_in_the_grace_is_no_verdict() -> None:
    core = _watching(dead_grace_s=5.0)
    for robot in (1, 2):
        core.on_alive(robot, f"z{robot}", False, 101.0)
    assert core.poll(101.0) is None
    core.on_alive(1, "z1b", True, 103.0)  # a router restart: the tokens reappear
    assert core.poll(107.0) is None


def test_the_timeout_ends_the_run() -> None:
    core = _watching(timeout_s=3.0)
    assert core.poll(102.9) is None
    assert core.poll(103.1) == "timeout"


def test_a_world_info_pushed_mid_run_adds_the_robots_it_placed() -> None:
    core = _core()
    core.handle(_info(robots=(1,)), 100.0)
    core.handle(_info(robots=(1, 2)), 100.1)
    assert core.model is not None and core.model.robots[2].start == (2, 1)


def test_a_joined_robot_missing_from_the_model_makes_it_ask_who_joined_where() -> None:
    core = _core()
    core.handle(_info(robots=(1,)), 100.0)
    assert core.info is not None
    core.info = _info(robots=(1,))  # the world knows one robot, the model one: no question
    assert core.poll(100.1) is None and not core.drain_outbox()
    core.handle(
        WorldInfo(
            seq=2,
            inc=WORLD_INC,
            map_name="room",
            map_source="builtin:room",
            shape=ROOM.free.shape,
            mode="lockstep",
            tick=3,
            robots=(1, 2),
            starts=((1, 1, 1),),  # robot 2 was placed, its start not told yet
        ),
        100.2,
    )
    core.poll(100.3)
    (probe,) = _asks(core)
    core.answer(probe, [_info(robots=(1, 2))], 100.4)
    assert core.model is not None and core.model.robots[2].start == (2, 1)
    core.poll(100.5)
    assert not core.drain_outbox()  # nobody missing any more


# -- the world's log: gaps, restarts -----------------------------------------------------------


def test_a_gap_in_the_worlds_log_is_filled_in_tick_order() -> None:
    core = _watching()
    kept = {t: _log(t) for t in range(1, 8)}
    for tick in (1, 2, 5, 6, 7):  # 3 and 4 lost on the way
        core.handle(kept[tick], 100.0 + tick)
    asked = []
    while asks := _asks(core):
        (ask,) = asks
        assert isinstance(ask.msg, LogRequest) and ask.timeout_s == 0.5
        asked.append(ask.msg.tick)
        assert core.filling and _moves(core) == [1, 2, *range(3, ask.msg.tick)]
        core.answer(ask, [kept[ask.msg.tick]], 110.0)
    assert asked == [3, 4] and core.refetched_logs == 2 and not core.filling
    assert _moves(core) == [1, 2, 3, 4, 5, 6, 7]
    assert core.last_tick == 7 and core.world_elapsed_s == 0.7


def test_a_log_the_world_no_longer_has_is_reported_lost_and_the_rest_goes_on() -> None:
    core = _watching()
    core.handle(_log(1), 100.0)
    core.handle(_log(4), 100.1)
    now = 100.1
    out = core.drain_outbox()
    while out and isinstance(out[0], Ask):  # a question or its answer lost: asked again
        (ask,) = out
        assert ask.msg.tick == 2 and core.filling
        now += ask.timeout_s
        core.answer(ask, [], now)  # nobody answered
        out = core.drain_outbox()
    assert out == [Note("the world's log of ticks 2-3 is lost")]
    assert now - 100.1 == pytest.approx(MonitorOptions().log_patience_s, abs=0.6)
    assert not core.filling
    assert _moves(core) == [1, 4]


def test_logs_held_while_a_long_gap_is_filled_are_judged_when_they_came() -> None:
    """A flood delays the refetch; the logs that keep coming are held, with gaps of their own
    wider than the tick bound's slack: none of them is taken for a jump of the world's clock."""
    core = _watching()
    kept = {t: _log(t) for t in range(1, 361)}
    now = 100.0
    for tick in range(1, 11):
        now += 0.01
        core.handle(kept[tick], now)
    arriving = [*range(201, 250), 360]  # 11-199 and 250-359 lost on the way
    now += 1.0
    core.handle(kept[200], now)
    asked = []
    while asks := _asks(core):
        (ask,) = asks
        asked.append(ask.msg.tick)
        now += 0.05  # each answer is slow to come
        if arriving:  # meanwhile, the world goes on
            core.handle(kept[arriving.pop(0)], now)
        core.answer(ask, [kept[ask.msg.tick]], now)
    assert asked == [*range(11, 200), *range(250, 360)]
    assert _moves(core) == list(range(1, 361)) and core.dropped["implausible"] == 0
    assert not arriving


def test_a_log_of_another_world_is_not_asked_for_again() -> None:
    core = _watching()
    core.handle(_log(1), 100.0)
    core.handle(_log(4), 100.1)
    (ask,) = _asks(core)
    core.answer(ask, [_log(2, inc=WORLD_INC + 5)], 100.6)  # a restarted world answered
    assert core.drain_outbox() == [Note("the world's log of ticks 2-3 is lost")]


def test_a_gap_asks_for_at_most_max_refetch_ticks() -> None:
    core = _watching(max_refetch=3)
    core.handle(_log(1), 100.0)
    core.handle(_log(20), 100.1)
    (ask,) = _asks(core)
    assert ask.msg.tick == 17


def test_a_restarted_world_is_an_event_and_an_older_worlds_log_is_dropped() -> None:
    core = _watching()
    core.handle(_log(1), 100.0)
    core.handle(_log(2, inc=WORLD_INC + 5), 100.5)  # the new world continues the clock
    restarted = [e for e in core.events if e["event"] == "world_restarted"]
    assert restarted == [
        {
            "tick": 2,
            "robot": 0,
            "event": "world_restarted",
            "t_s": 0.5,
            "positions": [[1, 1, 2], [2, 2, 1]],
        }
    ]
    core.handle(_log(3), 100.6)  # the old one's, late
    assert _moves(core) == [1, 2] and core.dropped["stale"] == 1


def test_the_cells_a_restarted_world_finds_robots_in_are_covered() -> None:
    """The old world's last tick moved robot 1 into (1, 5) but died before its log went out;
    the new world places the robot there: the world's word, so the cell is covered."""
    core = _watching()
    for tick in (1, 2, 3):
        core.handle(_log(tick), 100.0 + tick / 10)
    assert core.model is not None and not core.model.covered[1, 5]
    core.handle(
        WorldLog(
            seq=1,
            inc=WORLD_INC + 5,
            tick=5,
            moves=((1, 1, 5, 1, 6),),
            positions=((1, 1, 6), (2, 2, 1)),
            elapsed_s=0.5,
        ),
        100.6,
    )
    assert core.model.covered[1, 5] and core.model.covered[1, 6]


def test_a_restarted_monitor_rebuilds_from_the_robots_and_fills_the_ticks_after() -> None:
    core = _core()
    core.handle(_info(tick=5), 100.0)
    assert core.phase is Phase.REBUILDING and core.filling
    (ask,) = _asks(core)
    assert isinstance(ask.msg, ModelRequest)
    core.handle(_log(8), 100.1)  # held until the model is in
    assert _moves(core) == []
    covered = np.zeros(ROOM.free.shape, dtype=bool)
    covered[1, 1:5] = True  # what the robots' models had when they were read
    core.on_model((covered, np.zeros_like(covered)), 100.2)
    assert core.phase is Phase.WATCHING
    assert [e["event"] for e in core.events] == ["monitor_rebuilt"]
    asked = []
    while asks := _asks(core):  # from a tick before the world's (a model lags one)
        (ask,) = asks
        asked.append(ask.msg.tick)
        core.answer(ask, [_log(ask.msg.tick)], 100.3)
    assert asked == [4, 5, 6, 7] and _moves(core) == [4, 5, 6, 7, 8]
    assert core.model is not None and core.model.covered[1, 1:7].all()


# -- what is refused ---------------------------------------------------------------------------


def test_an_earlier_incarnations_messages_are_dropped() -> None:
    core = _watching()
    core.handle(_pose(1, 3, (1, 2), path_length=1.0), 100.1)
    core.handle(_pose(1, 4, (1, 5), inc=INC - 1, mode=BACKTRACKING, path_length=9.0), 100.2)
    core.handle(_status(1, (1, 5), inc=INC - 1), 100.3)
    assert core.model is not None
    rec = core.model.robots[1]
    assert rec.cell == (1, 1) and rec.mode == SWEEPING and rec.path_length == 1.0
    assert not core.model.covered[1, 5]
    assert core.poll(100.4) is None  # a stale "done" does not finish it
    result = core.finish("interrupted", 101.0, dropped={"malformed": 2})
    assert result["dropped"] == {"malformed": 2, "stale": 2}


def test_a_newer_incarnation_takes_over_and_adds_to_the_path() -> None:
    core = _watching()
    core.handle(_pose(1, 3, (1, 3), path_length=2.0), 100.1)
    core.handle(_pose(1, 4, (1, 3), inc=INC + 1, path_length=0.5), 100.2)  # a restarted process
    assert core.model is not None and core.model.robots[1].path_length == 2.5


def test_messages_in_the_worlds_name_are_dropped_as_forged() -> None:
    core = _watching()
    core.handle(_status(WORLD_ID, (1, 6)), 100.1)
    core.handle(WorldLog(robot=1, seq=1, tick=1, moves=((1, 1, 1, 1, 2),)), 100.2)
    assert core.model is not None and sorted(core.model.robots) == [1, 2]
    assert not core.model.covered[1, 2]
    assert dict(core.dropped) == {"forged": 2}


# -- the result --------------------------------------------------------------------------------


def test_finish_writes_the_result_and_queues_the_run_result() -> None:
    core = _watching(seed=3, strategy="paper")
    core.handle(_pose(1, 2, (1, 3), trail=((1, 2),), path_length=2.0), 100.1)
    core.handle(
        GoalClaim(robot=2, seq=1, inc=INC, tick=2, goal=(2, 6), path=((2, 1), (2, 6))), 100.2
    )
    core.handle(Reserve(robot=1, seq=3, inc=INC, tick=2, cell=(1, 3), next=(1, 4)), 100.3)
    core.handle(_log(1), 100.4)
    core.handle(_log(2), 100.5)
    result = core.finish("timeout", 104.0)
    assert core.phase is Phase.FINISHED and core.final is result
    assert result["verdict"] == "timeout" and result["finished"] is False
    assert result["ticks"] == 2 and result["wall_time_s"] == 4.0
    assert result["world_elapsed_s"] == 0.2 and result["ticks_per_s"] == 10.0
    assert result["messages"] == {"claim": 1, "pose": 1, "reserve": 1}
    assert result["covered_cells"] == 4 and result["seed"] == 3 and result["mode"] == "lockstep"
    (out,) = core.drain_outbox()
    assert isinstance(out, Publish) and isinstance(out.msg, RunResult)
    assert out.msg.reason == "timeout" and out.msg.coverage == result["coverage"]
    assert not out.msg.complete and out.msg.out == "out/run"
    claim = next(e for e in core.events if e["event"] == "claim")
    assert claim["goal"] == [2, 6] and claim["t_s"] == 0.2
    core.handle(_log(3), 105.0)  # nothing changes once finished
    assert core.last_tick == 2
