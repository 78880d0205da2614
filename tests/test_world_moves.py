"""The lockstep world's side of published moves: each robot publishes its move of tick t on
`robot/{id}/move`, and the world answers them all in its Tick t+1 (`Tick.moved`)."""

from __future__ import annotations

import asyncio

import pytest

from bus.codec import MAX_PAYLOAD_BYTES, DropCounter, encode
from bus.inproc import InProcBus
from bus.keys import KeySpace
from bus.schemas import Message, MoveReply, MoveRequest, SenseReply, SenseRequest, Tick
from bus.transport import publish_message, query_messages, subscribe_messages
from sim_world.maps import load_map
from sim_world.world_node import MAX_LOCKSTEP_TEAM, MAX_REASON, WorldOptions, WorldServer

KEYS = KeySpace("t")
START = (1, 1)  # fig5's open top-left corner: (2, 1) to the south is free


class Team:
    """A lockstep world on the in-process bus, and robot 1's side of the wire."""

    def __init__(self, tick_timeout_s: float = 2.0) -> None:
        bus = InProcBus()
        self.drops = DropCounter("test")
        options = WorldOptions(
            expected_robots=1, monitor_wait_s=0, tick_resend_s=0.05, tick_timeout_s=tick_timeout_s
        )
        self.server = WorldServer(bus.join("world"), KEYS, load_map("fig5"), options)
        self.robot = bus.join("robot")
        self.ticks: list[Tick] = []
        subscribe_messages(self.robot, KEYS.world_tick(), self._on_tick, drops=self.drops)
        self.stop = asyncio.Event()
        self.task = asyncio.create_task(self.server.run(self.stop))

    def _on_tick(self, _key: str, msg: Message) -> None:
        assert isinstance(msg, Tick)
        self.ticks.append(msg)

    async def join(self) -> None:
        request = SenseRequest(robot=1, seq=1, start=START)
        for _ in range(50):
            replies = await query_messages(
                self.robot, KEYS.world_sense(), request, timeout_s=1.0, drops=self.drops
            )
            if replies:
                assert isinstance(replies[0], SenseReply) and not replies[0].error
                return
            await asyncio.sleep(0.02)
        raise AssertionError("the world never placed robot 1")

    async def tick(self, tick: int) -> Tick:
        for _ in range(200):
            found = [t for t in self.ticks if t.tick == tick]
            if found:
                return found[0]
            await asyncio.sleep(0.01)
        raise AssertionError(f"no tick {tick}; got {[t.tick for t in self.ticks]}")

    async def publish_move(self, move: MoveRequest) -> None:
        await publish_message(self.robot, KEYS.move(1), move)

    async def close(self) -> None:
        self.stop.set()
        await asyncio.wait_for(self.task, 5.0)


def _move(tick: int, seq: int, src: tuple[int, int], dst: tuple[int, int] | None) -> MoveRequest:
    return MoveRequest(robot=1, seq=seq, tick=tick, src=src, dst=dst)


@pytest.mark.asyncio
async def test_the_next_tick_carries_the_outcome_of_a_published_move() -> None:
    team = Team()
    await team.join()
    first = await team.tick(0)
    assert first.robots == (1,) and first.moved == ()
    await team.publish_move(_move(0, 2, START, (2, 1)))
    second = await team.tick(1)
    (outcome,) = second.moved
    assert (outcome.robot, outcome.tick, outcome.granted, outcome.cell) == (1, 0, True, (2, 1))
    await team.close()
    assert (outcome.obstacles, outcome.occupied) == team.server.world.sense(1)[1:]
    assert team.server.world.positions[1] == (2, 1)
    assert team.server.world.collisions == 0


@pytest.mark.asyncio
async def test_a_move_after_its_tick_closed_is_not_applied_and_the_query_says_so() -> None:
    team = Team(tick_timeout_s=0.2)
    await team.join()
    await team.tick(0)
    await team.tick(1)  # nobody moved in tick 0: it closed after its deadline
    late = _move(0, 2, START, (2, 1))
    await team.publish_move(late)
    await asyncio.sleep(0.05)
    assert team.server.world.positions[1] == START
    replies = await query_messages(
        team.robot, KEYS.world_move(), late, timeout_s=1.0, drops=team.drops
    )
    (reply,) = replies
    assert isinstance(reply, MoveReply) and not reply.granted and "stale tick" in reply.reason
    assert all(not t.moved for t in team.ticks if t.tick <= 2)
    await team.close()


@pytest.mark.asyncio
async def test_a_repeated_move_is_applied_once_and_answered_alike() -> None:
    team = Team()
    await team.join()
    await team.tick(0)
    move = _move(0, 2, START, (2, 1))
    await team.publish_move(move)
    second = await team.tick(1)
    replies = await query_messages(
        team.robot, KEYS.world_move(), move, timeout_s=1.0, drops=team.drops
    )
    assert replies == list(second.moved)  # from memory, not applied again
    await team.close()
    assert team.server.world.positions[1] == (2, 1)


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


@pytest.mark.asyncio
async def test_a_lockstep_world_refuses_a_robot_beyond_its_team_size() -> None:
    server = WorldServer(InProcBus().join(), KEYS, load_map("fig5"), WorldOptions(monitor_wait_s=0))
    for robot in range(1, MAX_LOCKSTEP_TEAM + 1):
        server.world.positions[robot] = (robot, 0)  # bodies need not fit fig5 for this
    reply = server.on_sense("", SenseRequest(robot=999, seq=1, start=START))
    assert isinstance(reply, SenseReply)
    assert reply.error == f"a lockstep world takes at most {MAX_LOCKSTEP_TEAM} robots"
