"""The whole team in one process, in lockstep, with no bus (`sweepteam sim`, docs/design.md).

The same cores as the Zenoh processes, on `sim_world.scheduler` with `RouterOrder` (every
message at once, in the order sent, no time going by), so a run is a pure function of (map,
starts, options): the world is a `WorldCore`, which settles each tick from the reservations and
tells every outcome in the next tick, each robot a `RobotProtocol`, and the monitor a
`MonitorCore` fed what the robots and the world publish. The run ends
when every robot is done, the team stalls, `max_ticks` is reached or the caller's `interrupt`
says so (Ctrl-C, a timeout: a partial run); the robots are then told their last outcome, as the
world would answer a `world/move` query. result.json's `verdict` says which.
"""

from __future__ import annotations

import gc
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents.core.grid import Cell, RobotId
from agents.options import RobotOptions
from agents.protocol import RobotProtocol
from bus.schemas import WORLD_ID, Message, MoveReply, Tick, WorldInfo, WorldLog
from bus.zones import ZONE_CELLS
from sim_world.maps import GridMap, add_metres
from sim_world.monitor import GlobalModel
from sim_world.monitor_core import MonitorCore, MonitorOptions
from sim_world.monitor_events import move_event
from sim_world.render import is_partial, render_coverage
from sim_world.robot_workers import BatchScheduler, RobotWorkers, WorkerRobot
from sim_world.scheduler import MonitorPeer, RobotPeer, RouterOrder, Scheduler, WorldPeer, join
from sim_world.world import World
from sim_world.world_core import WorldCore, WorldOptions

LOCKSTEP_POLL_S = 0.05  # how often a lockstep robot process looks at its clock


@dataclass(frozen=True, slots=True, kw_only=True)
class SimOptions:
    seed: int = 0
    corner_rule: str = "relaxed"
    strategy: str = "paper"
    max_ticks: int | None = None  # default: generous in the map size
    exchange: str = "all"  # lockstep's exchange: all-to-all, or near (bus.zones)
    zone_cells: int = ZONE_CELLS
    placement: str = "explicit"
    workers: int = 1  # >1: the robots run in that many processes (the same run)


@dataclass(slots=True)
class SimOutcome:
    result: dict
    events: list[dict]
    monitor: GlobalModel  # the monitor core's
    world: World
    robots: dict[RobotId, RobotProtocol]  # empty for a run with workers: the cores stay there
    complete: bool = field(default=False)


# result.json's `verdict` of a simulation (a run over the bus has the monitor's verdicts).
FINISHED, STALLED, MAX_TICKS = "finished", "stalled", "max ticks"


def default_max_ticks(free_cells: int, robots: int) -> int:
    return 20 * free_cells // max(robots, 1) + 4 * free_cells + 1000


def log_events(log: WorldLog) -> list[dict]:
    """The events.jsonl lines of one tick's world log: every move applied or refused, in the
    order the world made them (robot id)."""
    made = [(m, True, "") for m in log.moves]
    made += [(m, False, why) for m, why in zip(log.refused, log.reasons, strict=True)]
    return [
        move_event(log.tick, r, (sr, sc), (dr, dc), granted=ok, reason=why)
        for (r, sr, sc, dr, dc), ok, why in sorted(made, key=lambda x: x[0][0])
    ]


class _Run:
    """When the run is over: the first delivery of each tick closes the one before it."""

    def __init__(
        self,
        monitor: GlobalModel,
        world: WorldCore,
        robots: dict[RobotId, RobotProtocol],
        events: list[dict],
        *,
        max_ticks: int,
        on_tick: Callable[[int, GlobalModel], None] | None,
        interrupt: Callable[[], str | None] | None,
    ) -> None:
        self.monitor, self.world, self.robots, self.events = monitor, world, robots, events
        self.max_ticks = max_ticks
        self.on_tick = on_tick
        self.interrupt = interrupt
        self.tick = 0
        self.over = False
        # the robots hear their last outcome elsewhere (`sim_world.robot_workers`)
        self.tell_last: Callable[[list[MoveReply], float], None] | None = None
        self.verdict = FINISHED
        self._signature: tuple | None = None
        self._changed_at = 0
        self._stall_limit = 200 + 2 * max(world.world.shape)

    def logged(self, log: WorldLog) -> None:
        self.events.extend(log_events(log))

    def closes(self, tick: Tick, now: float) -> bool:
        """`tick` reaches its first robot: tick `tick.tick - 1` is settled. True: the run is
        over, and every robot has been told its outcome instead."""
        if tick.tick <= self.tick or self.over:
            return self.over
        self.tick = tick.tick
        if self.on_tick is not None:
            self.on_tick(self.tick, self.monitor)
        stalled = False
        finished = all(r.finished for r in self.robots.values())
        cut = None if finished or self.interrupt is None else self.interrupt()
        if cut is not None:
            self.verdict = cut
        elif not finished:
            signature = (
                self.monitor.covered_count,
                tuple(self.world.world.positions.values()),
            )
            if signature != self._signature:
                self._signature, self._changed_at = signature, self.tick
            stalled = self.tick - self._changed_at > self._stall_limit
            if not stalled and self.tick < self.max_ticks:
                return False
            self.verdict = STALLED if stalled else MAX_TICKS
        self.over = True
        replies = sorted(tick.moved, key=lambda m: m.robot)
        if self.tell_last is not None:
            self.tell_last([m for m in replies if m.robot in self.robots], now)
        else:
            for reply in replies:
                robot = self.robots.get(reply.robot)
                if robot is not None:
                    robot.handle(reply, now)
                    self.events.extend(robot.drain_events())
        if stalled:
            self.events.append({"tick": self.tick, "robot": WORLD_ID, "event": "stalled"})
        return True


class _SimRobot(RobotPeer):
    def __init__(self, core: RobotProtocol, run: _Run, events: list[dict]) -> None:
        super().__init__(
            core,
            lockstep=True,
            period_s=LOCKSTEP_POLL_S,
            first_poll_s=LOCKSTEP_POLL_S,
            events=events,
        )
        self.run = run

    def deliver(self, msg: Message, now: float) -> None:
        if isinstance(msg, Tick) and self.run.closes(msg, now):
            return
        self.core.handle(msg, now)
        self.events.extend(self.core.drain_events())


def _in_workers(
    robots: dict[RobotId, RobotProtocol], run: _Run, events: list[dict], count: int
) -> tuple[RobotWorkers, BatchScheduler, dict[RobotId, WorkerRobot]]:
    """The robots shared out among this process and `count - 1` workers
    (`sim_world.robot_workers`), with their stand-ins for the scheduler and `run`; `robots` is
    emptied (the cores are the workers' from now on)."""
    workers = RobotWorkers(robots, count)
    stand_ins = {
        r: WorkerRobot(
            core, workers, period_s=LOCKSTEP_POLL_S, first_poll_s=LOCKSTEP_POLL_S, events=events
        )
        for r, core in sorted(robots.items())
    }
    workers.start()
    robots.clear()
    run.robots = stand_ins  # type: ignore[assignment]

    def tell_last(replies: list[MoveReply], now: float) -> None:
        last = workers.finish(replies, now)
        told = {m.robot for m in replies}
        for r in sorted(last):
            got = stand_ins[r].ended(last[r])
            if r in told:
                events.extend(got)

    run.tell_last = tell_last
    scheduler = BatchScheduler(workers, closes=run.closes, tick_now=lambda: run.tick)
    return workers, scheduler, stand_ins


def simulate(
    grid_map: GridMap,
    starts: list[Cell],
    options: SimOptions = SimOptions(),
    *,
    on_tick: Callable[[int, GlobalModel], None] | None = None,
    interrupt: Callable[[], str | None] | None = None,
    wall_clock: Callable[[], float] | None = None,
) -> SimOutcome:
    """Run a team from `starts` (robot ids 1..n in that order) until it is done or stalls.

    `on_tick(tick, model)` and `interrupt()` are called once a tick, when the tick before is
    settled; `interrupt` returning a verdict ("interrupted", "timeout") ends the run there.
    `wall_clock` (e.g. `time.perf_counter`) times the run for `wall_time_s`; without one it is 0."""
    if options.workers < 1:
        raise ValueError(f"workers must be at least 1, got {options.workers}")
    wall_clock = wall_clock or (lambda: 0.0)
    wall_start = wall_clock()
    ids = list(range(1, len(starts) + 1))
    start_of = dict(zip(ids, starts, strict=True))
    world = WorldCore(
        grid_map,
        WorldOptions(
            expected_robots=len(ids),
            monitor_wait_s=0,
            exchange=options.exchange,
            zone_cells=options.zone_cells,
        ),
        inc=0,
        now=0.0,
    )
    monitor_core = MonitorCore(
        MonitorOptions(log_moves=False), 0.0, grid_of=lambda _info: grid_map
    )  # events.jsonl's moves come from the world's log (`_Run.logged`)
    monitor_core.handle(
        WorldInfo(
            seq=0,
            map_name=grid_map.name,
            map_source=grid_map.source,
            shape=world.world.shape,
            mode="sim",
            tick=0,
            robots=tuple(ids),
            starts=tuple((r, *start_of[r]) for r in ids),
        ),
        0.0,
    )
    assert monitor_core.model is not None
    monitor = monitor_core.model
    events: list[dict] = [
        {"tick": 0, "robot": r, "event": "start", "cell": list(start_of[r])} for r in ids
    ]
    robot_options = RobotOptions(
        corner_rule=options.corner_rule,
        strategy=options.strategy,
        exchange=options.exchange,
        zone_cells=options.zone_cells,
    )
    robots = {r: join(world, r, start_of[r], robot_options) for r in ids}
    max_ticks = options.max_ticks or default_max_ticks(int(grid_map.free.sum()), len(ids))
    run = _Run(
        monitor, world, robots, events, max_ticks=max_ticks, on_tick=on_tick, interrupt=interrupt
    )
    # Every message is a few short-lived objects; collecting the youngest generation every
    # 700 allocations (Python's default) costs a run ~8% for nothing to free.
    thresholds = gc.get_threshold()
    gc.set_threshold(100_000, 50, 1000)
    workers = None
    team: dict[RobotId, Any] = robots  # what the run's end reads: the cores or their stand-ins
    try:
        scheduler: Scheduler
        if options.workers > 1:
            workers, scheduler, team = _in_workers(robots, run, events, options.workers)
        else:
            scheduler = Scheduler(RouterOrder())
        monitor_peer = MonitorPeer(monitor_core)
        scheduler.add(monitor_peer)
        for r in ids:
            scheduler.add(team[r] if workers else _SimRobot(robots[r], run, events))
        scheduler.add(WorldPeer(world, on_log=run.logged))
        scheduler.run(until=lambda: run.over)
    finally:
        gc.set_threshold(*thresholds)
        if workers is not None:
            workers.close()
    scheduler.deliver_pending(monitor_peer)  # the last tick's log: the moves events.jsonl has
    tick = run.tick
    for r in ids:  # final counters, as a robot process sends them when it stops
        monitor_core.handle(team[r].status(), scheduler.now)

    finished = all(r.finished for r in team.values())
    result = monitor_core.summary(
        collisions=world.world.collisions,
        refusals=dict(world.world.refusals),
        ticks=tick,
        finished=finished,
        verdict=run.verdict,
        map=grid_map.name,
        map_source=grid_map.source,
        seed=options.seed,
        placement=options.placement,
        mode="sim",
        strategy=options.strategy,
        corner_rule=options.corner_rule,
        wall_time_s=round(wall_clock() - wall_start, 3),
    )
    add_metres(result, grid_map)
    for rec, r in zip(result["robots"], ids, strict=True):
        turns = robots[r].planner.turn_total if r in robots else team[r].turn_total
        rec["turn_total_rad"] = round(turns, 4)
    events.append(
        {
            "tick": tick,
            "robot": WORLD_ID,
            "event": "end",
            "finished": finished,
            "verdict": run.verdict,
        }
    )
    outcome = SimOutcome(
        result=result, events=events, monitor=monitor, world=world.world, robots=robots
    )
    outcome.complete = result["coverage"] >= 1.0
    return outcome


def write_outputs(
    outcome: SimOutcome,
    out_dir: Path,
    *,
    free: np.ndarray,
    title: str,
    unknown: np.ndarray | None = None,
    figure_format: str = "png",
) -> None:
    """result.json, events.jsonl and coverage.<figure_format> into `out_dir` (the outputs the
    README lists)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "result.json").write_text(json.dumps(outcome.result, indent=2) + "\n")
    with (out_dir / "events.jsonl").open("w") as fh:
        for event in outcome.events:
            fh.write(json.dumps(event, separators=(",", ":")) + "\n")
    render_coverage(
        out_dir / f"coverage.{figure_format}",
        free,
        outcome.monitor.traces(),
        covered=outcome.monitor.covered,
        reachable=outcome.monitor.reachable(),
        unknown=unknown,
        title=title,
        missed_label="not covered yet" if is_partial(outcome.result) else "missed",
    )
