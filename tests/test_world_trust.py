"""What the world believes (docs/security.md): only robots on its roster are placed, and what it
refuses is counted, while the enrolled robots carry on as if nothing had been said.

`WorldCore` on its own: no bus, time as an argument.
"""

from __future__ import annotations

import pytest

from bus.options import OptionError
from bus.schemas import MoveReply, MoveRequest, Reserve, SenseReply, SenseRequest, Tick
from sim_world.maps import load_map
from sim_world.world_admission import OFF_ROSTER
from sim_world.world_core import WorldCore, WorldOptions, parse_roster, roster_of

FIG5 = load_map("fig5")
# fig5's open top-left corner
STARTS = {1: (1, 1), 2: (1, 3), 5: (3, 1), 99: (3, 3)}


def _sense(core: WorldCore, robot: int, now: float = 0.0) -> SenseReply:
    reply = core.handle(SenseRequest(robot=robot, seq=1, start=STARTS[robot]), now)
    assert isinstance(reply, SenseReply)
    return reply


def _ticks(core: WorldCore) -> list[Tick]:
    return [m for m in core.drain_outbox() if isinstance(m, Tick)]


@pytest.mark.parametrize(
    ("options", "roster"),
    [
        (WorldOptions(expected_robots=3), frozenset({1, 2, 3})),
        (WorldOptions(roster=(1, 2, 5)), frozenset({1, 2, 5})),
        (WorldOptions(roster=(1, 2, 5), expected_robots=3), frozenset({1, 2, 5})),
        (WorldOptions(), None),
    ],
)
def test_the_roster_is_the_roster_flag_else_one_to_robots_else_anyone(
    options: WorldOptions, roster: frozenset[int] | None
) -> None:
    assert roster_of(options) == roster


def test_a_team_larger_than_its_roster_is_refused_in_one_line() -> None:
    with pytest.raises(OptionError, match="--robots 4 is more than the --roster's 3 ids"):
        WorldOptions(roster=(1, 2, 5), expected_robots=4)
    assert WorldOptions(roster=(1, 2, 5), expected_robots=2).team_size == 2  # a late joiner


@pytest.mark.parametrize("text", ["", "x", "1,x", "0,1", "-3", "1,2147483648"])
def test_a_roster_that_is_not_a_list_of_robot_ids_is_a_value_error(text: str) -> None:
    with pytest.raises(ValueError, match="robot ids|not a list"):
        parse_roster(text)
    assert parse_roster(" 5, 1,2,1") == (1, 2, 5)


def test_a_sense_from_an_id_off_the_roster_gets_an_error_and_places_nothing() -> None:
    core = WorldCore(FIG5, WorldOptions(roster=(1, 2, 5), monitor_wait_s=0), inc=7, now=0.0)
    for robot in (1, 2):
        assert not _sense(core, robot).error
    for attempt in range(3):  # again and again, as the phantom of issue 13 did
        reply = _sense(core, 99, now=0.1 * attempt)
        assert reply.error == "robot 99 is not on the world's roster"
    assert core.dropped[OFF_ROSTER] == 3
    assert sorted(core.world.positions) == [1, 2]
    assert 99 not in core.starts and core.info().robots == (1, 2)
    # nor can it be moved into the world by asking for a move
    reply = core.handle(MoveRequest(robot=99, seq=1, tick=0, src=(3, 3), dst=(3, 4)), 0.5)
    assert isinstance(reply, MoveReply) and not reply.granted
    assert reply.reason == "not on the world's roster"
    assert sorted(core.world.positions) == [1, 2] and core.dropped[OFF_ROSTER] == 4
    # the team of the roster starts once robot 5 joins, and ticks for the three of it only
    core.poll(1.0)
    assert _ticks(core) == []
    assert not _sense(core, 5, now=1.0).error
    core.poll(1.01)
    ticks = _ticks(core)
    assert [t.robots for t in ticks] == [(1, 2, 5)]


def test_the_team_on_the_roster_keeps_ticking_while_a_phantom_keeps_asking() -> None:
    core = WorldCore(FIG5, WorldOptions(expected_robots=2, monitor_wait_s=0), inc=7, now=0.0)
    for robot in (1, 2):
        _sense(core, robot)
    core.poll(0.0)
    now = 0.0
    for tick in range(5):
        assert [t.tick for t in _ticks(core)] == [tick]
        assert _sense(core, 99, now).error  # a phantom between every reservation
        for robot in (1, 2):
            cell = core.world.positions[robot]
            core.handle(
                Reserve(robot=robot, seq=tick + 1, inc=3, tick=tick, cell=cell, next=None), now
            )
        now += 0.01
    assert core.tick == 5 and core.dropped[OFF_ROSTER] == 5
    assert not core.dead and core.participants() == (1, 2)


@pytest.mark.parametrize(
    ("argv", "error"),
    [
        (["--roster", "1,x"], "argument --roster: not a list of robot ids: '1,x'"),
        (["--roster", "1,2", "--robots", "3"], "--robots 3 is more than the --roster's 2 ids"),
    ],
)
def test_sweepteam_world_refuses_a_bad_roster_in_one_line(
    argv: list[str], error: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from sim_world.world_node import main

    with pytest.raises(SystemExit) as exit_info:
        code = main(argv)
        raise SystemExit(code)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and error in err, err


# -- authority: a robot is moved only by the session that placed it ---------------------------


def _bound_world() -> WorldCore:
    core = WorldCore(FIG5, WorldOptions(expected_robots=2, monitor_wait_s=0), inc=7, now=0.0)
    for robot, zid in ((1, "aa01"), (2, "bb02")):
        reply = core.handle(SenseRequest(robot=robot, seq=1, start=STARTS[robot]), 0.0, zid)
        assert isinstance(reply, SenseReply) and not reply.error
    return core


def test_a_move_for_a_robot_from_another_session_is_refused_and_moves_nothing() -> None:
    core = _bound_world()
    core.poll(0.0)
    assert [t.tick for t in _ticks(core)] == [0]
    forged = MoveRequest(robot=2, seq=5, inc=3, tick=0, src=(1, 3), dst=(1, 4))
    for querier in ("cc03", ""):  # another session, or one that says nothing of itself
        reply = core.handle(forged, 0.01, querier)
        assert isinstance(reply, MoveReply) and not reply.granted
        assert reply.reason == "robot 2 was placed by another session"
    assert core.world.positions[2] == (1, 3) and core.dropped["not_its_session"] == 2
    # the tick still waits for robot 2's own reservation, and takes it
    for robot in (1, 2):
        cell = core.world.positions[robot]
        core.handle(Reserve(robot=robot, seq=2, inc=3, tick=0, cell=cell, next=None), 0.02)
    assert core.tick == 1
    # another session's sense is told where robot 2 is, and revives nothing
    core.dead.add(2)
    sensed = core.handle(SenseRequest(robot=2, seq=9, start=(4, 4), tick=900), 0.03, "cc03")
    assert isinstance(sensed, SenseReply) and sensed.cell == (1, 3) and 2 in core.dead
    core.dead.discard(2)
    own = core.handle(
        MoveRequest(robot=2, seq=6, inc=3, tick=1, src=(1, 3), dst=(2, 3)), 0.04, "bb02"
    )
    assert isinstance(own, MoveReply) and own.granted and core.world.positions[2] == (2, 3)


def test_a_move_is_made_from_where_the_world_has_the_robot_not_from_its_src() -> None:
    core = WorldCore(FIG5, WorldOptions(mode="free", monitor_wait_s=0), inc=7, now=0.0)
    core.handle(SenseRequest(robot=1, seq=1, start=(1, 1)), 0.0, "aa01")
    lying = MoveRequest(robot=1, seq=2, inc=3, tick=1, src=(5, 5), dst=(1, 2))
    reply = core.handle(lying, 0.1, "aa01")
    assert isinstance(reply, MoveReply) and reply.granted and reply.cell == (1, 2)
    far = MoveRequest(robot=1, seq=3, inc=3, tick=2, src=(3, 3), dst=(3, 4))  # not adjacent
    reply = core.handle(far, 0.2, "aa01")
    assert isinstance(reply, MoveReply) and not reply.granted and reply.reason == "not_adjacent"
    assert core.world.positions[1] == (1, 2)


def test_once_the_placing_session_is_gone_a_new_one_takes_the_robot_over() -> None:
    core = _bound_world()
    early = MoveRequest(robot=2, seq=1, inc=4, tick=0, src=(1, 3), dst=(1, 4))
    assert not core.handle(early, 0.0, "dd04").granted  # type: ignore[union-attr]
    core.on_alive(2, False, 0.1, zid="ffff")  # someone else's token: still bound
    assert not core.handle(early, 0.1, "dd04").granted  # type: ignore[union-attr]
    core.on_alive(2, False, 0.2, zid="bb02")  # the placing session's token is gone
    reply = core.handle(SenseRequest(robot=2, seq=1, start=(1, 3)), 0.3, "dd04")
    assert isinstance(reply, SenseReply) and reply.cell == (1, 3)
    move = MoveRequest(robot=2, seq=2, inc=4, tick=0, src=(1, 3), dst=(1, 4))
    reply = core.handle(move, 0.4, "bb02")  # the old session, back: not any more
    assert isinstance(reply, MoveReply) and not reply.granted


async def test_the_querier_is_the_asking_sessions_id_on_the_in_process_bus() -> None:
    from bus.inproc import InProcBus
    from bus.transport import QUERIER

    bus = InProcBus()
    server, client = bus.join("world"), bus.join("robot")
    seen: list[str | None] = []

    def answer(_key: str, _data: bytes) -> bytes:
        seen.append(QUERIER.get())
        return b"ok"

    server.serve("t/q", answer)
    assert await client.query("t/q", b"", timeout_s=1.0)
    assert seen == [client.zid] and QUERIER.get() is None
