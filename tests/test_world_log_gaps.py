"""A monitor that misses some of the world's logs (a router restart) asks the world for them.

Without them its events.jsonl lacked those ticks' moves and `sweepteam check` reported robots
moving "without a grant" (`sweepteam faults --scenario restart-router --map office --seeds 3`,
seed 0: ticks 857-858 lost while the monitor reconnected).
"""

from __future__ import annotations

import asyncio
from pathlib import Path

from bus.codec import DropCounter
from bus.inproc import InProcBus
from bus.keys import KeySpace
from bus.schemas import LogRequest, WorldLog
from bus.transport import serve_messages
from sim_world.maps import load_map
from sim_world.monitor import TeamMonitor
from sim_world.monitor_node import MonitorOptions, MonitorServer
from sim_world.world_node import WorldOptions, WorldServer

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


async def test_the_world_serves_a_log_it_kept_and_only_that() -> None:
    bus = InProcBus()
    world = WorldServer(bus.join(), KeySpace("t"), load_map("fig5"), WorldOptions())
    for tick in range(3):
        world.tick = tick
        world._log_entry()
    assert world.on_log_request("", LogRequest(seq=1, tick=1)).tick == 1
    assert world.on_log_request("", LogRequest(seq=1, tick=3)) is None
    assert world.on_log_request("", _log(1)) is None  # not a request


async def test_a_monitor_fills_a_gap_in_the_log_in_tick_order(tmp_path: Path) -> None:
    bus = InProcBus()
    keys = KeySpace("t")
    world_side, monitor_side = bus.join(), bus.join()
    kept = {t: _log(t) for t in range(1, 8)}
    asked: list[int] = []

    def answer(_key, msg):
        asked.append(msg.tick)
        return kept.get(msg.tick)

    serve_messages(world_side, keys.world_log(), answer, drops=DropCounter("test"))
    monitor = MonitorServer(monitor_side, keys, MonitorOptions(out_dir=tmp_path))
    monitor.model = TeamMonitor(load_map("fig5").free, {1: (1, 1)})
    for tick in (1, 2, 5, 6, 7):  # 3 and 4 lost on the way
        monitor._on_world("", kept[tick])
    await asyncio.wait_for(monitor._filling, 5)
    ticks = [e["tick"] for e in monitor.events if e.get("event") == "move"]
    assert ticks == [1, 2, 3, 4, 5, 6, 7]
    assert asked == [3, 4] and monitor.refetched_logs == 2
    await world_side.close()
    await monitor_side.close()


async def test_the_worlds_log_marks_cells_covered_when_poses_are_lost(tmp_path: Path) -> None:
    # drop-10 (10% of poses dropped) once left the monitor 2 cells short of what the robots
    # covered: a run of lost poses longer than the trail they repeat
    bus = InProcBus()
    monitor = MonitorServer(bus.join(), KeySpace("t"), MonitorOptions(out_dir=tmp_path))
    monitor.model = TeamMonitor(load_map("fig5").free, {1: (1, 1)})
    for tick in range(1, 4):
        monitor._on_world("", _log(tick))
    assert [c for c in range(1, 6) if monitor.model.covered[1, c]] == [1, 2, 3, 4]
