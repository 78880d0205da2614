"""A monitor that misses some of the world's logs (a router restart) asks the world for them.

Without them its events.jsonl lacked those ticks' moves and `sweepteam check` reported robots
moving "without a grant" (`sweepteam faults --scenario restart-router --map office --seeds 3`,
seed 0: ticks 857-858 lost while the monitor reconnected).
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np

from bus.codec import DropCounter
from bus.inproc import InProcBus
from bus.keys import KeySpace
from bus.schemas import LogRequest, WorldInfo, WorldLog
from bus.snapshot import serve_model
from bus.transport import publish_message, serve_messages
from sim_world.maps import load_map
from sim_world.monitor_core import MonitorOptions, Phase
from sim_world.monitor_node import MonitorNode
from sim_world.world_core import WorldCore, WorldOptions

INC = 7


def _log(tick: int) -> WorldLog:
    # robot 1 walks east along row 1, one cell a tick
    return WorldLog(
        seq=tick,
        inc=INC,
        tick=tick,
        moves=((1, 1, tick, 1, tick + 1),),
        positions=((1, 1, tick + 1),),
    )


def test_the_world_serves_a_log_it_kept_and_only_that() -> None:
    world = WorldCore(load_map("fig5"), WorldOptions(mode="free", log_period_s=1.0), inc=1, now=0)
    for now in (1.0, 2.0, 3.0):
        world.poll(now)  # free mode: one log a period, ticks 1, 2, 3
    assert [e.tick for e in world.drain_outbox()] == [1, 2, 3]
    assert world.handle(LogRequest(seq=1, tick=2), 3.0).tick == 2
    assert world.handle(LogRequest(seq=1, tick=4), 3.0) is None
    assert world.handle(_log(1), 3.0) is None  # not a request


def _info(tick: int) -> WorldInfo:
    return WorldInfo(
        seq=1,
        inc=INC,
        map_name="fig5",
        map_source="builtin:fig5",
        shape=load_map("fig5").free.shape,
        mode="lockstep",
        tick=tick,
        robots=(1,),
        starts=((1, 1, 1),),
    )


async def _until(condition, tries: int = 500) -> None:  # type: ignore[no-untyped-def]
    for _ in range(tries):
        if condition():
            return
        await asyncio.sleep(0.02)


async def test_a_monitor_fills_a_gap_in_the_log_in_tick_order(tmp_path: Path) -> None:
    """The monitor process over a bus: logs 3 and 4 lost on the way are asked for again."""
    bus, keys, drops = InProcBus(), KeySpace("t"), DropCounter("test")
    world_side = bus.join()
    kept = {t: _log(t) for t in range(1, 8)}
    asked: list[int] = []

    def answer(_key, msg):  # type: ignore[no-untyped-def]
        asked.append(msg.tick)
        return kept.get(msg.tick)

    serve_messages(world_side, keys.world_info(), lambda _k, _m: _info(0), drops=drops)
    serve_messages(world_side, keys.world_log(), answer, drops=drops)
    node = MonitorNode(bus.join(), keys, MonitorOptions(out_dir=tmp_path, quiet=True, timeout_s=30))
    stop = asyncio.Event()
    run = asyncio.create_task(node.run(stop))
    await _until(lambda: node.core.phase is Phase.WATCHING)
    for tick in (1, 2, 5, 6, 7):
        await publish_message(world_side, keys.world_log(), kept[tick])
    await _until(lambda: node.core.last_tick == 7 and not node.core.filling)
    stop.set()
    assert await asyncio.wait_for(run, 30) == 1  # stopped, fig5 not covered
    ticks = [e["tick"] for e in node.core.events if e.get("event") == "move"]
    assert ticks == [1, 2, 3, 4, 5, 6, 7]
    assert asked == [3, 4] and node.core.refetched_logs == 2
    assert json.loads((tmp_path / "result.json").read_text())["verdict"] == "interrupted"
    await world_side.close()


async def test_a_restarted_monitor_fills_in_the_ticks_after_the_robots_snapshot(
    tmp_path: Path,
) -> None:
    """The robots' models are read at some tick; what they entered after it comes from the
    world's log, back to the tick the world named when the monitor asked it (faults
    restart-monitor on office, seed 2: 19 cells missed, entered while the model was read)."""
    bus, keys, drops = InProcBus(), KeySpace("t"), DropCounter("test")
    world_side, robot_side = bus.join(), bus.join()
    grid = load_map("fig5")
    now = 4  # the world's tick when the monitor asks; robot 1 stood at (1, 1)..(1, 5) by then
    kept = {t: _log(t) for t in range(1, 12)}

    serve_messages(world_side, keys.world_info(), lambda _k, _m: _info(now), drops=drops)
    serve_messages(world_side, keys.world_log(), lambda _k, m: kept.get(m.tick), drops=drops)
    covered = np.zeros(grid.free.shape, dtype=bool)
    covered[1, 1:4] = True  # what the robot's model had when it was read

    def slow_model():  # the ticks go on while the monitor reads the robots' models
        return covered, np.zeros_like(covered)

    serve_model(robot_side, keys.robot_model(1), 1, slow_model, drops=drops)
    node = MonitorNode(bus.join(), keys, MonitorOptions(out_dir=tmp_path, quiet=True, timeout_s=30))
    stop = asyncio.Event()
    run = asyncio.create_task(node.run(stop))
    # the monitor rebuilds its model; ticks 9 and 10 reach it live
    await _until(lambda: node.core.phase is Phase.WATCHING and not node.core.filling)
    for tick in (9, 10):
        await publish_message(world_side, keys.world_log(), kept[tick])
    await _until(lambda: node.core.last_tick == 10 and not node.core.filling)
    stop.set()
    await asyncio.wait({run}, timeout=30)
    ticks = [e["tick"] for e in node.core.events if e.get("event") == "move"]
    assert ticks == list(range(now - 1, 11)), ticks
    assert all(node.core.model.covered[1, c] for c in range(1, 12))
    assert any(e["event"] == "monitor_rebuilt" for e in node.core.events)
