"""The robot process's shell (agents/robot_node.py) on the in-process bus, with a scripted
world and monitor: what it does when messages arrive at awkward moments."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from agents.robot_node import RobotNode, RobotOptions
from bus.codec import DropCounter
from bus.inproc import InProcBus
from bus.keys import KeySpace
from bus.schemas import (
    WORLD_ID,
    Message,
    ModelRequest,
    MoveReply,
    MoveRequest,
    SenseReply,
    SenseRequest,
    Tick,
)
from bus.snapshot import snapshot
from bus.transport import publish_message, serve_messages

pytestmark = pytest.mark.asyncio

SHAPE = (6, 6)
WALL = ((0, 0), (0, 1), (0, 2), (1, 0), (2, 0))  # around (1, 1): north and west are walls


async def test_a_restarted_robot_decides_only_once_it_knows_its_surroundings() -> None:
    """A tick that arrives while a restarted robot is still fetching the monitor's model waits
    for it: the first move goes south, not north into the wall it has not sensed yet (the
    faults run's restart-robot once got a world refusal this way)."""
    bus, keys, drops = InProcBus(), KeySpace("t"), DropCounter("test")
    world, monitor = bus.join("world"), bus.join("monitor")
    moves: list[MoveRequest] = []
    snapshot_asked = asyncio.Event()

    def on_sense(_key: str, msg: Message) -> Message | None:
        assert isinstance(msg, SenseRequest)
        return SenseReply(robot=msg.robot, seq=1, cell=(1, 1), obstacles=WALL, shape=SHAPE, tick=40)

    def on_move(_key: str, msg: Message) -> Message | None:
        assert isinstance(msg, MoveRequest)
        moves.append(msg)
        return MoveReply(robot=msg.robot, seq=2, tick=msg.tick, granted=True, cell=msg.dst)

    async def on_model(_key: str, msg: Message) -> Message | None:
        assert isinstance(msg, ModelRequest)
        snapshot_asked.set()
        await asyncio.sleep(0.3)  # the tick below arrives meanwhile
        covered = np.zeros(SHAPE, dtype=bool)
        covered[1, 1] = covered[1, 2] = True
        obstacle = np.zeros(SHAPE, dtype=bool)
        return snapshot(0, 1, covered, obstacle, msg.row_from, msg.row_to)

    serve_messages(world, keys.world_sense(), on_sense, drops=drops)
    serve_messages(world, keys.world_move(), on_move, drops=drops)
    serve_messages(monitor, keys.monitor_model(), on_model, drops=drops)
    node = RobotNode(bus.join("robot"), keys, RobotOptions(robot=1, start=None))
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
    assert moves[0].src == (1, 1) and moves[0].dst == (2, 1), moves[0]
    assert node.brain is not None and node.brain.refusals == 0
