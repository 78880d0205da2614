"""The lockstep world's side of a tick: each robot publishes its `Reserve` of tick t, and the
world settles the tick from them by the robots' own rule (lowest id first), applies the moves,
and tells every outcome in its Tick t+1 (`Tick.moved`)."""

from __future__ import annotations

import asyncio

import pytest

from bus.codec import MAX_PAYLOAD_BYTES, DropCounter, encode
from bus.inproc import InProcBus
from bus.keys import KeySpace
from bus.schemas import (
    Message,
    MoveReply,
    MoveRequest,
    Reserve,
    SenseReply,
    SenseRequest,
    Tick,
)
from bus.transport import publish_message, query_messages, subscribe_messages
from sim_world.maps import load_map
from sim_world.world_core import MAX_LOCKSTEP_TEAM, MAX_REASON, WorldCore, WorldOptions
from sim_world.world_node import WorldNode

KEYS = KeySpace("t")
# fig5's open top-left corner: robot 1 at (1, 1), robot 2 at (1, 3); (1, 2) between them and
# (2, 1) south of robot 1 are free
STARTS = {1: (1, 1), 2: (1, 3)}
START = STARTS[1]


class Team:
    """A lockstep world on the in-process bus, and its robots' side of the wire."""

    def __init__(self, robots: tuple[int, ...] = (1,), tick_timeout_s: float = 2.0) -> None:
        bus = InProcBus()
        self.drops = DropCounter("test")
        options = WorldOptions(
            expected_robots=len(robots),
            monitor_wait_s=0,
            tick_resend_s=0.05,
            tick_timeout_s=tick_timeout_s,
        )
        core = WorldCore(load_map("fig5"), options, inc=1, now=asyncio.get_running_loop().time())
        self.server = WorldNode(bus.join("world"), KEYS, core)
        self.robots = robots
        self.robot = bus.join("robot")
        self.ticks: list[Tick] = []
        subscribe_messages(self.robot, KEYS.world_tick(), self._on_tick, drops=self.drops)
        self.stop = asyncio.Event()
        self.task = asyncio.create_task(self.server.run(self.stop))

    def _on_tick(self, _key: str, msg: Message) -> None:
        assert isinstance(msg, Tick)
        self.ticks.append(msg)

    async def join(self) -> None:
        for robot in self.robots:
            request = SenseRequest(robot=robot, seq=1, start=STARTS[robot])
            for _ in range(50):
                replies = await query_messages(
                    self.robot, KEYS.world_sense(robot), request, timeout_s=1.0, drops=self.drops
                )
                if replies:
                    assert isinstance(replies[0], SenseReply) and not replies[0].error
                    break
                await asyncio.sleep(0.02)
            else:
                raise AssertionError(f"the world never placed robot {robot}")

    async def tick(self, tick: int) -> Tick:
        for _ in range(200):
            found = [t for t in self.ticks if t.tick == tick]
            if found:
                return found[0]
            await asyncio.sleep(0.01)
        raise AssertionError(f"no tick {tick}; got {[t.tick for t in self.ticks]}")

    async def reserve(self, res: Reserve) -> None:
        await publish_message(self.robot, KEYS.reserve(res.robot), res)

    async def close(self) -> None:
        self.stop.set()
        await asyncio.wait_for(self.task, 5.0)


def _reserve(
    tick: int,
    seq: int,
    cell: tuple[int, int],
    nxt: tuple[int, int] | None,
    *,
    robot: int = 1,
    goal: tuple[int, int] | None = None,
) -> Reserve:
    return Reserve(robot=robot, seq=seq, tick=tick, cell=cell, next=nxt, goal=goal)


def _outcomes(tick: Tick) -> dict[int, tuple[bool, tuple[int, int]]]:
    return {m.robot: (m.granted, m.cell) for m in tick.moved}


@pytest.mark.asyncio
async def test_the_next_tick_carries_the_outcome_of_a_reservation() -> None:
    team = Team()
    await team.join()
    first = await team.tick(0)
    assert first.robots == (1,) and first.moved == ()
    await team.reserve(_reserve(0, 2, START, (2, 1)))
    second = await team.tick(1)
    (outcome,) = second.moved
    assert (outcome.robot, outcome.tick, outcome.granted, outcome.cell) == (1, 0, True, (2, 1))
    await team.close()
    assert (outcome.obstacles, outcome.occupied) == team.server.core.world.sense(1)[1:]
    assert team.server.core.world.positions[1] == (2, 1)
    assert team.server.core.world.collisions == 0


@pytest.mark.asyncio
async def test_the_world_settles_a_contested_cell_as_the_robots_do() -> None:
    team = Team(robots=(1, 2))
    await team.join()
    await team.tick(0)
    between = (1, 2)
    await team.reserve(_reserve(0, 2, STARTS[2], between, robot=2))
    await team.reserve(_reserve(0, 2, STARTS[1], between, robot=1))
    second = await team.tick(1)
    # the lowest id enters; the other stays where it is, and nothing was refused
    assert _outcomes(second) == {1: (True, between), 2: (True, STARTS[2])}
    await team.close()
    assert team.server.core.world.collisions == 0


@pytest.mark.asyncio
async def test_a_robot_that_loses_its_goal_does_not_move_in_that_tick() -> None:
    team = Team(robots=(1, 2))
    await team.join()
    await team.tick(0)
    goal = (5, 5)
    await team.reserve(_reserve(0, 2, STARTS[1], (2, 1), goal=goal))
    await team.reserve(_reserve(0, 2, STARTS[2], (2, 3), robot=2, goal=goal))
    second = await team.tick(1)
    assert _outcomes(second) == {1: (True, (2, 1)), 2: (True, STARTS[2])}
    await team.close()


@pytest.mark.asyncio
async def test_a_reservation_after_its_tick_closed_is_not_applied_and_a_query_says_so() -> None:
    team = Team(tick_timeout_s=0.2)
    await team.join()
    await team.tick(0)
    await team.tick(1)  # robot 1 was silent in tick 0: it closed after its deadline
    await team.reserve(_reserve(0, 2, START, (2, 1)))
    await asyncio.sleep(0.05)
    assert team.server.core.world.positions[1] == START
    late = MoveRequest(robot=1, seq=3, tick=0, src=START, dst=(2, 1))
    replies = await query_messages(
        team.robot, KEYS.world_move(1), late, timeout_s=1.0, drops=team.drops
    )
    (reply,) = replies
    assert isinstance(reply, MoveReply) and not reply.granted and "stale tick" in reply.reason
    assert all(not t.moved for t in team.ticks if t.tick <= 2)
    await team.close()


@pytest.mark.asyncio
async def test_a_repeated_reservation_is_applied_once_and_a_query_answered_alike() -> None:
    team = Team()
    await team.join()
    await team.tick(0)
    res = _reserve(0, 2, START, (2, 1))
    await team.reserve(res)
    await team.reserve(res)
    second = await team.tick(1)
    await team.reserve(res)
    # the robot's brain asks with the move it committed to (its own seq): from memory
    move = MoveRequest(robot=1, seq=3, tick=0, src=START, dst=(2, 1))
    replies = await query_messages(
        team.robot, KEYS.world_move(1), move, timeout_s=1.0, drops=team.drops
    )
    assert replies == list(second.moved)
    await team.close()
    assert team.server.core.world.positions[1] == (2, 1)


def test_the_largest_lockstep_teams_tick_fits_the_payload_cap() -> None:
    big, huge = 65_535, 2**62  # the widest cells and counters a tick can carry
    moved = tuple(
        MoveReply(
            robot=r,
            seq=huge,
            inc=huge,
            tick=huge,
            granted=False,
            cell=(big, big),
            reason="x" * MAX_REASON,
            obstacles=tuple((big - i, big) for i in range(8)),
        )
        for r in range(1, MAX_LOCKSTEP_TEAM + 1)
    )
    tick = Tick(
        seq=huge, inc=huge, tick=huge, robots=tuple(range(1, MAX_LOCKSTEP_TEAM + 1)), moved=moved
    )
    assert len(encode(tick)) <= MAX_PAYLOAD_BYTES


def test_a_lockstep_world_refuses_a_robot_beyond_its_team_size() -> None:
    core = WorldCore(load_map("fig5"), WorldOptions(monitor_wait_s=0), inc=1, now=0.0)
    for robot in range(1, MAX_LOCKSTEP_TEAM + 1):
        core.world.positions[robot] = (robot, 0)  # bodies need not fit fig5 for this
    reply = core.handle(SenseRequest(robot=999, seq=1, start=START), 0.0)
    assert isinstance(reply, SenseReply)
    assert reply.error == f"a lockstep world takes at most {MAX_LOCKSTEP_TEAM} robots"
