"""The robot process's shell (agents/robot_node.py) on the in-process bus, with a scripted
world and monitor: what it does when messages arrive at awkward moments."""

from __future__ import annotations

import asyncio
import logging
from unittest import mock

import numpy as np
import pytest

from agents.robot_node import RobotNode
from bus.codec import DropCounter
from bus.inproc import InProcBus
from bus.keys import KeySpace
from bus.schemas import (
    WORLD_ID,
    Message,
    ModelRequest,
    MoveReply,
    MoveRequest,
    Reserve,
    SenseReply,
    SenseRequest,
    Tick,
)
from bus.snapshot import snapshot
from bus.transport import publish_message, serve_messages, subscribe_messages

pytestmark = pytest.mark.asyncio

SHAPE = (6, 6)
WALL = ((0, 0), (0, 1), (0, 2), (1, 0), (2, 0))  # around (1, 1): north and west are walls


async def test_a_restarted_robot_decides_only_once_it_knows_its_surroundings() -> None:
    """A tick that arrives while a restarted robot is still fetching the monitor's model waits
    for it: the first move goes south, not north into the wall it has not sensed yet (the
    faults run's restart-robot once got a world refusal this way)."""
    bus, keys, drops = InProcBus(), KeySpace("t"), DropCounter("test")
    world, monitor = bus.join("world"), bus.join("monitor")
    moves: list[Reserve] = []
    snapshot_asked = asyncio.Event()

    def on_sense(_key: str, msg: Message) -> Message | None:
        assert isinstance(msg, SenseRequest)
        return SenseReply(robot=msg.robot, seq=1, cell=(1, 1), obstacles=WALL, shape=SHAPE, tick=40)

    def on_reserve(_key: str, msg: Message) -> None:  # lockstep: the world settles reservations
        assert isinstance(msg, Reserve)
        moves.append(msg)

    async def on_model(_key: str, msg: Message) -> Message | None:
        assert isinstance(msg, ModelRequest)
        snapshot_asked.set()
        await asyncio.sleep(0.3)  # the tick below arrives meanwhile
        covered = np.zeros(SHAPE, dtype=bool)
        covered[1, 1] = covered[1, 2] = True
        obstacle = np.zeros(SHAPE, dtype=bool)
        return snapshot(0, 1, covered, obstacle, msg.row_from, msg.row_to)

    serve_messages(world, keys.all_world_sense(), on_sense, drops=drops)
    subscribe_messages(world, keys.all_of_kind("reserve"), on_reserve, drops=drops, keys=keys)
    serve_messages(monitor, keys.monitor_model(), on_model, drops=drops)
    node = RobotNode(bus.join("robot"), keys, 1, None)
    stop = asyncio.Event()
    run = asyncio.create_task(node.run(stop))
    await asyncio.wait_for(snapshot_asked.wait(), 5.0)
    tick = Tick(robot=WORLD_ID, seq=1, tick=40, robots=(1,))
    await publish_message(world, keys.world_tick(), tick)
    for _ in range(100):
        if moves:
            break
        await asyncio.sleep(0.02)
    stop.set()
    await asyncio.wait_for(run, 5.0)
    assert moves, "the robot never moved"
    assert moves[0].cell == (1, 1) and moves[0].next == (2, 1), moves[0]
    assert node.protocol is not None and node.protocol.planner.refusals == 0


# --- lockstep: the world settles the reservations, the next tick tells the outcome ---------

OPEN = ((0, 0), (0, 1), (0, 2))  # a wall to the north of (1, 1): the robot sweeps south


class ScriptedWorld:
    """A world that places robot 1 at (1, 1), records its reservations, answers `world/move`
    queries from a script, and publishes the ticks a test asks for."""

    def __init__(self, bus: InProcBus, keys: KeySpace) -> None:
        self.keys, self.drops = keys, DropCounter("scripted world")
        self.transport = bus.join("world")
        self.reserves: list[Reserve] = []  # as they came, copies included
        self.queries: list[MoveRequest] = []
        self.answer: MoveReply | None = None  # what a `world/move` query gets
        serve_messages(self.transport, keys.all_world_sense(), self._on_sense, drops=self.drops)
        serve_messages(self.transport, keys.all_world_move(), self._on_query, drops=self.drops)
        subscribe_messages(
            self.transport,
            keys.all_of_kind("reserve"),
            self._on_reserve,
            drops=self.drops,
            keys=keys,
        )

    def _on_sense(self, _key: str, msg: Message) -> Message | None:
        assert isinstance(msg, SenseRequest)
        return SenseReply(robot=msg.robot, seq=1, cell=(1, 1), obstacles=OPEN, shape=SHAPE)

    def _on_reserve(self, _key: str, msg: Message) -> None:
        assert isinstance(msg, Reserve)
        self.reserves.append(msg)

    def _on_query(self, _key: str, msg: Message) -> Message | None:
        assert isinstance(msg, MoveRequest)
        self.queries.append(msg)
        return self.answer

    async def tick(
        self, tick: int, *moved: MoveReply, inc: int = 0, robots: tuple[int, ...] = (1,)
    ) -> None:
        msg = Tick(robot=WORLD_ID, seq=tick + 1, inc=inc, tick=tick, robots=robots, moved=moved)
        await publish_message(self.transport, self.keys.world_tick(), msg)

    async def reservation(self, tick: int, copies: int = 1) -> Reserve:
        """The robot's reservation of `tick`, once `copies` of it have come."""
        for _ in range(300):
            mine = [r for r in self.reserves if r.tick == tick]
            if len(mine) >= copies:
                assert all(r == mine[0] for r in mine), mine  # copies: the same message
                return mine[0]
            await asyncio.sleep(0.01)
        raise AssertionError(f"reservations: {self.reserves}, none of tick {tick} x{copies}")


def granted(res: Reserve) -> MoveReply:
    assert res.next is not None
    return MoveReply(robot=res.robot, seq=res.seq, tick=res.tick, granted=True, cell=res.next)


async def _first_reservation(
    robots: tuple[int, ...] = (1,),
) -> tuple[ScriptedWorld, RobotNode, asyncio.Event, asyncio.Task, Reserve]:
    """Robot 1 placed at (1, 1), the world's tick 0, and the robot's reservation for it."""
    bus, keys = InProcBus(), KeySpace("t")
    world = ScriptedWorld(bus, keys)
    node = RobotNode(bus.join("robot"), keys, 1, (1, 1))
    stop = asyncio.Event()
    run = asyncio.create_task(node.run(stop))
    for _ in range(200):  # joined: it has a protocol
        if node.protocol is not None:
            break
        await asyncio.sleep(0.01)
    await world.tick(0, robots=robots)
    return world, node, stop, run, await world.reservation(0)


async def _stop(stop: asyncio.Event, run: asyncio.Task) -> None:
    stop.set()
    await asyncio.wait_for(run, 5.0)


async def test_the_next_tick_tells_a_robot_where_its_reservation_took_it() -> None:
    world, node, stop, run, first = await _first_reservation()
    assert (first.tick, first.cell, first.next) == (0, (1, 1), (2, 1))
    await world.tick(1, granted(first))
    second = await world.reservation(1)
    assert (second.tick, second.cell, second.next) == (1, (2, 1), (3, 1))
    await _stop(stop, run)
    assert node.protocol is not None and node.protocol.planner.refusals == 0
    assert world.queries == []  # nothing asked: the ticks said it all


async def test_a_reservation_is_sent_again_while_the_tick_lasts() -> None:
    """A lost reservation must not stall the tick: the world (or a peer) that missed it gets
    the same message again, which it applies once."""
    world, node, stop, run, first = await _first_reservation()
    await world.tick(0)  # the world says tick 0 again: it misses someone's reservation
    assert await world.reservation(0, copies=3) == first
    await world.tick(1, granted(first))
    assert (await world.reservation(1)).cell == (2, 1)
    await _stop(stop, run)


async def test_a_reservation_the_next_tick_does_not_answer_was_not_applied() -> None:
    """The world closed tick 0 before the reservation came: the robot is where it was."""
    world, node, stop, run, _ = await _first_reservation()
    await world.tick(1)  # no outcome for robot 1
    second = await world.reservation(1)
    assert (second.tick, second.cell, second.next) == (1, (1, 1), (2, 1))
    await _stop(stop, run)
    assert world.queries == []


async def test_a_tick_that_comes_before_a_peers_reservation_closes_the_robots_tick(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """Robot 2 never reserved (lost, or skipped): the world settled tick 0 without it, so
    robot 1 commits on what it has, takes the outcome, and goes on at once."""
    caplog.set_level(logging.WARNING, logger="sweepteam.robot")
    world, node, stop, run, first = await _first_reservation(robots=(1, 2))
    await world.tick(1, granted(first), robots=(1,))
    second = await world.reservation(1)
    assert (second.cell, second.next) == ((2, 1), (3, 1))
    await _stop(stop, run)
    assert node.protocol is not None and node.protocol.planner.refusals == 0
    assert "'tick_closed'" in caplog.text and "'missing': [2]" in caplog.text


async def test_a_peers_reservation_just_behind_the_tick_is_still_waited_for(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """One router may pass on a reservation just after the tick it caused (its fan-out is not
    atomic): the robot holds the tick a moment, settles with the reservation as every peer
    did, and then takes the tick."""
    caplog.set_level(logging.WARNING, logger="sweepteam.robot")
    world, node, stop, run, first = await _first_reservation(robots=(1, 2))
    await world.tick(1, granted(first), robots=(1, 2))
    await asyncio.sleep(0.05)
    assert node.protocol is not None and node.protocol.tick == 0  # the tick waits
    peer = Reserve(robot=2, seq=2, tick=0, cell=(4, 4), next=None)
    await publish_message(world.transport, world.keys.reserve(2), peer)
    second = await world.reservation(1)
    assert (second.cell, second.next) == ((2, 1), (3, 1))
    await _stop(stop, run)
    assert "tick_closed" not in caplog.text


@pytest.mark.parametrize("restarted", [False, True], ids=["tick missed", "world restarted"])
async def test_a_robot_asks_the_world_when_a_tick_cannot_tell_it(restarted: bool) -> None:
    """A tick missed in between (it carried the outcome), or a restarted world: the robot asks
    `world/move` with the move it committed to and goes on from the answer, the held tick
    after it."""
    world, node, stop, run, first = await _first_reservation()
    world.answer = granted(first)  # the world remembers: it moved us
    for _ in range(100):  # the robot has committed (its tick had no peer to wait for)
        if node.protocol is not None and node.protocol.committed_move is not None:
            break
        await asyncio.sleep(0.01)
    if restarted:
        await world.tick(0, inc=1)
    else:
        await world.tick(2)  # tick 1, with our outcome, was lost
    for _ in range(300):  # it goes on from where the world said it is
        if any(r.cell == (2, 1) for r in world.reserves):
            break
        await asyncio.sleep(0.01)
    else:
        raise AssertionError(f"the robot did not go on from (2, 1): {world.reserves}")
    (query,) = world.queries
    assert (query.tick, query.src, query.dst) == (0, (1, 1), (2, 1))
    await _stop(stop, run)
    assert node.protocol is not None and node.protocol.planner.refusals == 0


async def test_a_bug_in_handling_a_message_ends_the_robot_and_leaves_nothing_half_alive() -> None:
    """The protocol raising on a message ends `run` (the process then exits 1 with one line,
    `bus.process.run_node`), instead of a robot that goes on without its ticks."""
    world, node, stop, run, first = await _first_reservation()
    assert node.protocol is not None
    with mock.patch.object(node.protocol, "handle", side_effect=KeyError(3)):
        await world.tick(1, granted(first))
        with pytest.raises(ExceptionGroup) as info:
            await asyncio.wait_for(run, 5.0)
    assert info.group_contains(KeyError)
    assert node.token is None  # its liveliness token is gone with it
