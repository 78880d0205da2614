"""Plausibility (docs/security.md): a forged `inc`, `seq` or `tick` is dropped and counted, and
no single message makes a receiver ignore the real sender for good.

The rules are pure (`bus.plausibility`); here they are checked in each core that applies them,
the robot's protocol, the monitor and the world, with the wall clock as an argument.
"""

from __future__ import annotations

import pytest

from agents.options import RobotOptions
from agents.protocol import RobotProtocol
from bus.plausibility import (
    DUPLICATE,
    FRESH,
    IMPLAUSIBLE,
    OLD,
    RESYNC,
    STALE,
    Bounds,
    Freshness,
    ResultGate,
)
from bus.schemas import (
    WORLD_ID,
    MoveReply,
    MoveRequest,
    Pose,
    Reserve,
    SenseReply,
    SenseRequest,
    Tick,
    WorldInfo,
    WorldLog,
)
from sim_world.maps import load_map
from sim_world.monitor_core import MonitorCore, MonitorOptions
from sim_world.world_core import WorldCore, WorldOptions

OFFSET_S = 1.8e9  # the wall clock is the monotonic one plus this (2027, in seconds)
INC = int(OFFSET_S * 1000) - 60_000  # an honest incarnation: taken a minute before now=0
HUGE = 2**62
B = Bounds()


# -- the rules on their own -------------------------------------------------------------------


def test_an_incarnation_from_the_future_is_implausible_and_changes_nothing() -> None:
    f = Freshness()
    wall = OFFSET_S * 1000
    assert f.check(2, INC, 1, "pose", 0.0, wall) == FRESH
    assert f.check(2, HUGE, 2, "pose", 0.1, wall) == IMPLAUSIBLE
    assert f.check(2, int(wall + B.inc_skew_s * 1000) + 1, 2, "pose", 0.1, wall) == IMPLAUSIBLE
    assert f.inc_of(2) == INC
    assert f.check(2, INC, 2, "pose", 0.2, wall) == FRESH
    assert f.check(2, INC, 2, "pose", 0.3, wall) == DUPLICATE  # a re-send
    assert f.check(2, INC, 1, "pose", 0.3, wall) == OLD  # a late copy
    # without a wall clock (the simulator) any incarnation goes
    assert Freshness().check(2, HUGE, 1, "pose", 0.0, None) == FRESH


def test_a_seq_jump_beyond_the_bound_is_implausible_and_the_bound_grows_with_time() -> None:
    f = Freshness()
    assert f.check(2, INC, 10, "reserve", 0.0, None) == FRESH
    assert f.check(2, INC, 10 + B.seq_slack + 1, "reserve", 0.0, None) == IMPLAUSIBLE
    assert f.check(2, INC, HUGE, "reserve", 1.0, None) == IMPLAUSIBLE
    assert f.check(2, INC, 11, "reserve", 0.01, None) == FRESH  # the real sender goes on
    # a robot cut off for a minute comes back with a seq far ahead: plausible by then
    assert f.check(2, INC, 11 + 500_000, "reserve", 60.0, None) == FRESH


@pytest.mark.parametrize("forged", ["inc", "seq"])
def test_a_plausible_forgery_ahead_of_the_sender_is_undone_by_a_resync(forged: str) -> None:
    """A forger that copies the sender's id and pushes its marks ahead, within the bounds,
    makes the real messages look stale; after `resync_refusals` of them over `resync_s`, with
    nothing newer heard, the receiver follows the real sender again."""
    f = Freshness()
    wall = OFFSET_S * 1000
    assert f.check(2, INC, 1, "pose", 0.0, wall) == FRESH
    inc, seq = (INC + 1000, 1) if forged == "inc" else (INC, 900)
    assert f.check(2, inc, seq, "pose", 0.05, wall) == FRESH  # the forgery
    now, verdicts = 0.1, []
    for n in range(2, 60):  # the real robot at 20 poses per second
        verdicts.append(f.check(2, INC, n, "pose", now, wall))
        now += 0.05
    expected_stale = STALE if forged == "inc" else OLD
    first_heard = verdicts.index(RESYNC)
    assert set(verdicts[:first_heard]) == {expected_stale}
    assert 0.05 + B.resync_s <= 0.1 + 0.05 * first_heard < 0.05 + B.resync_s + 0.1
    assert set(verdicts[first_heard + 1 :]) == {FRESH}
    assert f.inc_of(2) == INC


# -- a robot --------------------------------------------------------------------------------

SHAPE = (6, 6)
WALL = ((0, 0), (0, 1), (0, 2))


def _robot() -> RobotProtocol:
    reply = SenseReply(robot=1, seq=1, cell=(1, 1), obstacles=WALL, shape=SHAPE, tick=0)
    return RobotProtocol(
        1,
        shape=SHAPE,
        start=(1, 1),
        options=RobotOptions(late_reserve_s=0),
        incarnation=INC,
        joined=reply,
        wall_offset_s=OFFSET_S,
    )


def _tick(t: int, inc: int = INC + 5, robots: tuple[int, ...] = (1, 2)) -> Tick:
    return Tick(robot=WORLD_ID, seq=t + 1, inc=inc, tick=t, robots=robots)


def _reserve(t: int, seq: int, inc: int = INC, cell: tuple[int, int] = (4, 4)) -> Reserve:
    return Reserve(robot=2, seq=seq, inc=inc, tick=t, cell=cell, next=None)


def _run_tick(p: RobotProtocol, t: int, now: float) -> None:
    """The real world's tick t and the real peer's reservation of it."""
    p.handle(_tick(t), now)
    p.handle(_reserve(t, seq=t + 1), now)
    p.drain_outbox()


def test_a_robot_drops_forged_ticks_and_keeps_following_the_real_world() -> None:
    p = _robot()
    now = 0.0
    for t in range(3):
        _run_tick(p, t, now)
        now += 0.01
    p.handle(_tick(10**6, inc=HUGE), now)  # issue 13: inc 2^62 and a tick 10^6 ahead
    p.handle(_tick(10**6), now)  # the real world's incarnation, the tick 10^6 ahead
    assert p.dropped[IMPLAUSIBLE] == 2 and p.tick == 2 and p.world_inc == INC + 5
    for t in range(3, 6):
        _run_tick(p, t, now)
        now += 0.01
    assert p.tick == 5 and p.world_inc == INC + 5


def test_a_robot_that_took_a_forged_tick_follows_the_real_world_again_after_resync_s() -> None:
    p = _robot()
    _run_tick(p, 0, 0.0)
    p.handle(_tick(50, inc=INC + 10), 0.01)  # a plausible forgery: a newer world, close ahead
    (ask,) = [m for m in p.drain_outbox() if isinstance(m, MoveRequest)]  # "what became of it?"
    p.handle(MoveReply(robot=1, seq=9, tick=ask.tick, granted=True, cell=ask.dst or ask.src), 0.01)
    p.drain_outbox()
    assert p.tick == 50 and p.world_inc == INC + 10
    now, t = 0.02, 1
    while p.world_inc != INC + 5:  # the real world re-sends its tick 1 every 0.25 s
        assert now < 0.02 + B.resync_s + 1.0, "the real world was never followed again"
        p.handle(_tick(t), now)
        p.poll(now)
        now += 0.25
    assert p.dropped[RESYNC] == 1 and p.dropped[STALE] >= B.resync_refusals - 1
    assert p.tick == 1  # it took the real tick 1
    for t in range(2, 5):
        _run_tick(p, t, now)
        now += 0.01
    assert p.tick == 4


def test_a_robot_drops_a_peers_forged_reservation_and_still_hears_the_real_peer() -> None:
    p = _robot()
    _run_tick(p, 0, 0.0)
    p.handle(_tick(1), 0.01)
    p.handle(_reserve(1, seq=HUGE, inc=HUGE, cell=(5, 5)), 0.01)  # inc 2^62
    p.handle(_reserve(1, seq=HUGE, cell=(5, 5)), 0.01)  # a seq 2^62 ahead
    assert p.dropped[IMPLAUSIBLE] == 2
    assert 2 in p.waiting  # the forgeries did not count as robot 2's reservation
    p.handle(_reserve(1, seq=2), 0.02)
    assert not p.waiting and p.planner.peers[2].cell == (4, 4)


# -- the monitor ----------------------------------------------------------------------------

FIG5 = load_map("fig5")
STARTS = ((1, 1, 1), (2, 1, 3))


def _monitor() -> MonitorCore:
    core = MonitorCore(MonitorOptions(), 0.0, grid_of=lambda _i: FIG5, wall_offset_s=OFFSET_S)
    info = WorldInfo(
        seq=1,
        map_name="fig5",
        map_source="builtin:fig5",
        shape=FIG5.free.shape,
        mode="lockstep",
        tick=0,
        robots=(1, 2),
        starts=STARTS,
    )
    core.handle(info, 0.0)
    return core


def _pose(robot: int, t: int, seq: int, inc: int = INC, mode: str = "sweeping") -> Pose:
    cell = (1 + t, 1) if robot == 1 else (1 + t, 3)
    return Pose(robot=robot, seq=seq, inc=inc, tick=t, cell=cell, mode=mode)


def _log(t: int, inc: int = INC + 5) -> WorldLog:
    return WorldLog(seq=t + 1, inc=inc, tick=t, positions=((1, 1 + t, 1), (2, 1 + t, 3)))


def test_the_monitor_drops_a_forged_incarnation_and_tick_and_still_hears_the_robot() -> None:
    core = _monitor()
    core.handle(_pose(1, 0, seq=1), 0.0)
    core.handle(_log(0), 0.0)
    for forged in (
        _pose(1, 10**6, seq=2, inc=HUGE, mode="done"),  # issue 13's fake-coverage pose
        _pose(1, 10**6, seq=2, mode="done"),  # a tick 10^6 ahead
    ):
        core.handle(forged, 0.01)
    core.handle(WorldLog(seq=9, inc=HUGE, tick=1), 0.01)  # a forged world log
    core.handle(WorldLog(seq=9, inc=INC + 5, tick=10**6), 0.01)
    assert core.dropped[IMPLAUSIBLE] == 4
    assert core.last_tick == 0
    for t in range(1, 4):
        core.handle(_pose(1, t, seq=t + 1), 0.02 * t)
        core.handle(_log(t), 0.02 * t)
    rec = core.model.robots[1] if core.model else None
    assert rec is not None and rec.mode == "sweeping" and rec.last_pose_tick == 3
    assert core.last_tick == 3 and core.verdict(1.0) is None


# -- the world ------------------------------------------------------------------------------


def _world(restarted: bool = False) -> WorldCore:
    options = WorldOptions(expected_robots=3, monitor_wait_s=0)
    return WorldCore(FIG5, options, inc=INC + 5, now=0.0, wall_offset_s=OFFSET_S)


def test_the_world_drops_a_reservation_from_the_future_and_takes_the_real_one() -> None:
    core = _world()
    for robot, start in ((1, (1, 1)), (2, (1, 3)), (3, (3, 1))):
        assert not core.handle(SenseRequest(robot=robot, seq=1, inc=INC, start=start), 0.0).error
    core.poll(0.0)
    core.drain_outbox()
    forged = Reserve(robot=2, seq=HUGE, inc=HUGE, tick=0, cell=(1, 3), next=(1, 4))
    core.handle(forged, 0.01)
    assert core.dropped[IMPLAUSIBLE] == 1 and core.tick == 0
    for robot in (1, 2, 3):
        cell = core.world.positions[robot]
        core.handle(Reserve(robot=robot, seq=2, inc=INC, tick=0, cell=cell, next=None), 0.02)
    assert core.tick == 1 and core.world.positions[2] == (1, 3)
    sense = core.handle(SenseRequest(robot=1, seq=3, inc=HUGE), 0.03)
    assert isinstance(sense, SenseReply) and sense.error == "implausible incarnation"


def test_one_liar_cannot_move_a_restarted_worlds_clock() -> None:
    core = _world()
    starts = {1: (1, 1), 2: (1, 3), 3: (3, 1)}
    told = {1: 10**6, 2: 480, 3: 481}  # robot 1's ping is a forgery (its id, a plausible inc)
    for robot, tick in told.items():
        core.handle(SenseRequest(robot=robot, seq=1, inc=INC, start=starts[robot], tick=tick), 0.0)
    assert core.tick == 482
    core.poll(0.0)
    (first,) = [m for m in core.drain_outbox() if isinstance(m, Tick)]
    assert first.tick == 482


# --- the run's result ------------------------------------------------------------------------


def test_a_result_is_believed_once_the_monitor_that_sent_it_is_gone() -> None:
    gate: ResultGate[str] = ResultGate(confirm_s=5.0)
    assert gate.on_monitor("m1", True, 0.0) is None
    assert gate.on_result("forged", 1.0) is None  # the monitor still runs: held
    assert gate.on_result("real", 9.0) is None  # replaces the forgery, which is counted
    assert gate.unconfirmed == 1
    assert gate.on_monitor("m1", False, 9.2) == "real"  # the monitor left right after it
    assert gate.on_result("late", 10.0) == "late"  # no monitor now: believed at once


def test_a_result_the_monitor_does_not_follow_by_leaving_is_never_believed() -> None:
    gate: ResultGate[str] = ResultGate(confirm_s=5.0)
    gate.on_monitor("m1", True, 0.0)
    assert gate.on_result("forged", 1.0) is None
    assert gate.on_monitor("m1", False, 30.0) is None  # killed much later: not its result
    assert gate.unconfirmed == 1
    gate.on_monitor("m2", True, 31.0)  # a restarted monitor
    assert gate.on_result("real", 40.0) is None
    assert gate.on_monitor("m2", False, 40.1) == "real"


def test_a_result_waits_for_every_monitor_token() -> None:
    gate: ResultGate[str] = ResultGate()
    gate.on_monitor("old", True, 0.0)
    gate.on_monitor("new", True, 0.5)  # a monitor restarted before the old token went
    assert gate.on_result("real", 1.0) is None
    assert gate.on_monitor("old", False, 1.1) is None
    assert gate.on_monitor("new", False, 1.2) == "real"
