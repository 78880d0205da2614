"""The whole team in one process, in lockstep, with no bus (`sweepteam sim`, docs/design.md).

N `RobotProtocol`s, a `World` and a `MonitorCore` exchange the messages the Zenoh processes
exchange, delivered in a fixed order, so a run is a pure function of (map, starts, options). One
difference: here the world applies the move each robot committed to (`committed_move`, its own
settling of the tick), where over Zenoh the world settles the tick's reservations itself by the
same rule (the robots send no move); `tests/test_simulation.py` checks that every robot settles
every tick alike.
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agents.core.grid import Cell, RobotId
from agents.options import RobotOptions
from agents.protocol import RobotProtocol
from bus.schemas import (
    WORLD_ID,
    GoalClaim,
    Message,
    MoveReply,
    Pose,
    Reserve,
    SenseReply,
    SenseRequest,
    Status,
    Tick,
    WorldInfo,
)
from sim_world.maps import GridMap
from sim_world.monitor import GlobalModel, move_event
from sim_world.monitor_core import MonitorCore, MonitorOptions
from sim_world.render import render_coverage
from sim_world.world import World

_BROADCAST = (Pose, Reserve, GoalClaim, Status)


@dataclass(frozen=True, slots=True, kw_only=True)
class SimOptions:
    seed: int = 0
    corner_rule: str = "relaxed"
    strategy: str = "paper"
    max_ticks: int | None = None  # default: generous in the map size
    placement: str = "explicit"


@dataclass(slots=True)
class SimOutcome:
    result: dict
    events: list[dict]
    monitor: GlobalModel  # the monitor core's
    world: World
    robots: dict[RobotId, RobotProtocol]
    complete: bool = field(default=False)


def default_max_ticks(free_cells: int, robots: int) -> int:
    return 20 * free_cells // max(robots, 1) + 4 * free_cells + 1000


def simulate(
    grid_map: GridMap,
    starts: list[Cell],
    options: SimOptions = SimOptions(),
    *,
    on_tick: Callable[[int, GlobalModel], None] | None = None,
    wall_clock: Callable[[], float] | None = None,
) -> SimOutcome:
    """Run a team from `starts` (robot ids 1..n in that order) until it is done or stalls.

    `wall_clock` (e.g. `time.perf_counter`) times the run for `wall_time_s`; without one it is 0."""
    wall_clock = wall_clock or (lambda: 0.0)
    wall_start = wall_clock()
    ids = list(range(1, len(starts) + 1))
    start_of = dict(zip(ids, starts, strict=True))
    world = World(grid_map.free, start_of, lockstep=True)
    core = MonitorCore(MonitorOptions(), 0.0, grid_of=lambda _info: grid_map)
    starts_of = tuple((r, *start_of[r]) for r in ids)
    core.handle(
        WorldInfo(
            seq=0,
            map_name=grid_map.name,
            map_source=grid_map.source,
            shape=world.shape,
            mode="sim",
            tick=0,
            robots=tuple(ids),
            starts=starts_of,
        ),
        0.0,
    )
    assert core.model is not None
    monitor = core.model
    robot_options = RobotOptions(corner_rule=options.corner_rule, strategy=options.strategy)
    brains = {
        r: RobotProtocol(r, shape=world.shape, start=start_of[r], options=robot_options)
        for r in ids
    }
    events: list[dict] = [
        {"tick": 0, "robot": r, "event": "start", "cell": list(start_of[r])} for r in ids
    ]
    queue: deque[Message] = deque()
    world_seq = 0

    def drain(brain: RobotProtocol) -> None:
        queue.extend(brain.drain_outbox())
        events.extend(brain.drain_events())

    def deliver(now: float, tick: int) -> None:
        nonlocal world_seq
        while queue:
            msg = queue.popleft()
            if isinstance(msg, _BROADCAST):
                core.handle(msg, now)
                for r in ids:
                    if r != msg.robot:
                        brains[r].handle(msg, now)
                        drain(brains[r])
            elif isinstance(msg, SenseRequest):
                cell, obstacles, occupied = world.sense(msg.robot)
                world_seq += 1
                reply = SenseReply(
                    robot=msg.robot,
                    seq=world_seq,
                    cell=cell,
                    obstacles=obstacles,
                    occupied=occupied,
                    shape=world.shape,
                    tick=tick,
                )
                brains[msg.robot].handle(reply, now)
                drain(brains[msg.robot])

    def apply_moves(now: float, tick: int) -> None:
        """The tick's moves, made in id order and answered once all are made (so what a robot
        senses does not depend on that order), as the world process does."""
        nonlocal world_seq
        made = []
        moves = [m for b in brains.values() if (m := b.committed_move) is not None]
        for msg in sorted(moves, key=lambda m: m.robot):
            outcome = world.move(msg.robot, msg.dst)
            if msg.dst is not None and msg.dst != msg.src:
                events.append(
                    move_event(
                        tick,
                        msg.robot,
                        msg.src,
                        msg.dst,
                        granted=outcome.granted,
                        reason=outcome.reason,
                    )
                )
            made.append((msg, outcome))
        for msg, outcome in made:
            cell, obstacles, occupied = world.sense(msg.robot)
            world_seq += 1
            reply = MoveReply(
                robot=msg.robot,
                seq=world_seq,
                tick=tick,
                granted=outcome.granted,
                cell=outcome.cell,
                reason=outcome.reason,
                obstacles=obstacles,
                occupied=occupied,
            )
            brains[msg.robot].handle(reply, now)
            drain(brains[msg.robot])
        deliver(now, tick)

    for r in ids:
        drain(brains[r])
    deliver(0.0, 0)

    free_cells = int(grid_map.free.sum())
    max_ticks = options.max_ticks or default_max_ticks(free_cells, len(ids))
    tick = 0
    stalled_since, last_signature = 0, None
    stall_limit = 200 + 2 * max(world.shape)
    while tick < max_ticks:
        now = float(tick)
        msg = Tick(robot=WORLD_ID, seq=tick + 1, tick=tick, robots=tuple(ids))
        for r in ids:
            brains[r].handle(msg, now)
            drain(brains[r])
        deliver(now, tick)
        apply_moves(now, tick)
        world.end_tick()
        tick += 1
        if on_tick is not None:
            on_tick(tick, monitor)
        if all(b.finished for b in brains.values()):
            break
        signature = (int(monitor.covered.sum()), tuple(world.positions.values()))
        if signature != last_signature:
            last_signature, stalled_since = signature, tick
        elif tick - stalled_since > stall_limit:
            events.append({"tick": tick, "robot": WORLD_ID, "event": "stalled"})
            break
    for r in ids:  # final counters, as a robot process sends them when it stops
        core.handle(brains[r].status(), float(tick))

    finished = all(b.finished for b in brains.values())
    result = core.summary(
        collisions=world.collisions,
        refusals=dict(world.refusals),
        ticks=tick,
        finished=finished,
        map=grid_map.name,
        map_source=grid_map.source,
        seed=options.seed,
        placement=options.placement,
        mode="sim",
        strategy=options.strategy,
        corner_rule=options.corner_rule,
        wall_time_s=round(wall_clock() - wall_start, 3),
    )
    for rec, brain in zip(result["robots"], (brains[r] for r in ids), strict=True):
        rec["turn_total_rad"] = round(brain.planner.turn_total, 4)
    events.append({"tick": tick, "robot": WORLD_ID, "event": "end", "finished": finished})
    outcome = SimOutcome(result=result, events=events, monitor=monitor, world=world, robots=brains)
    outcome.complete = result["coverage"] >= 1.0
    return outcome


def write_outputs(outcome: SimOutcome, out_dir: Path, *, free: np.ndarray, title: str) -> None:
    """result.json, events.jsonl and coverage.png into `out_dir` (README, Outputs)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "result.json").write_text(json.dumps(outcome.result, indent=2) + "\n")
    with (out_dir / "events.jsonl").open("w") as fh:
        for event in outcome.events:
            fh.write(json.dumps(event, separators=(",", ":")) + "\n")
    render_coverage(
        out_dir / "coverage.png",
        free,
        outcome.monitor.traces(),
        covered=outcome.monitor.covered,
        reachable=outcome.monitor.reachable(),
        title=title,
    )
