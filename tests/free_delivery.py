"""A free-mode team on a simulated clock, with seeded random message latencies.

Free mode (DESIGN.md section 4) has no tick: each robot steps on its own clock and settles
conflicts from the reservations it has heard of so far. Over a real bus that is timing-dependent,
so this harness makes the timing a parameter: every robot's clock starts at a random phase, every
message travels on its own with a latency drawn from a seeded generator, and the world answers a
move when the request arrives. The same seed gives the same run; many seeds give many timings.
"""

from __future__ import annotations

import heapq
import random
from dataclasses import dataclass, field

import numpy as np

from agents.core.grid import Cell
from agents.options import FREE, RobotOptions
from agents.protocol import RobotProtocol
from bus.schemas import WORLD_ID, Message, MoveReply, MoveRequest, SenseReply, SenseRequest
from sim_world.maps import reachable_mask
from sim_world.world import World
from tests.async_delivery import BROADCAST


@dataclass
class FreeRun:
    covered: set[Cell]
    reachable: int
    refusals: dict[str, int]
    finished: bool
    elapsed_s: float
    steps: dict[int, int] = field(default_factory=dict)  # granted moves per robot
    waits: dict[int, int] = field(default_factory=dict)

    @property
    def coverage(self) -> float:
        return len(self.covered) / self.reachable


def run_free(
    free: np.ndarray,
    starts: list[Cell],
    *,
    seed: int,
    strategy: str = "paper",
    step_period_s: float = 0.05,
    clock_period_s: float = 0.01,
    latency_s: tuple[float, float] = (0.0005, 0.01),
    limit_s: float = 120.0,
) -> FreeRun:
    """Run until every robot is done or `limit_s` of simulated time has passed."""
    rng = random.Random(seed)
    ids = list(range(1, len(starts) + 1))
    world = World(free, dict(zip(ids, starts, strict=True)), lockstep=False)
    options = RobotOptions(strategy=strategy, mode=FREE, step_period_s=step_period_s)
    brains = {
        r: RobotProtocol(r, shape=world.shape, start=s, options=options)
        for r, s in zip(ids, starts, strict=True)
    }
    covered = set(starts)
    steps = dict.fromkeys(ids, 0)
    queue: list[tuple[float, int, int, object]] = []  # (time, order, recipient, msg | None)
    order = 0

    def push(at: float, to: int, msg: object) -> None:
        nonlocal order
        order += 1
        heapq.heappush(queue, (at, order, to, msg))

    def latency() -> float:
        return rng.uniform(*latency_s)

    def send_from(robot: int, now: float) -> None:
        for msg in brains[robot].drain_outbox():
            if isinstance(msg, BROADCAST):
                for r in ids:
                    if r != robot:
                        push(now + latency(), r, msg)
            elif isinstance(msg, MoveRequest | SenseRequest):
                push(now + latency(), WORLD_ID, msg)
        brains[robot].drain_events()

    def sensed(robot: int) -> SenseReply:
        cell, obstacles, occupied = world.sense(robot)
        return SenseReply(
            robot=robot, seq=1, cell=cell, obstacles=obstacles, occupied=occupied, shape=world.shape
        )

    def world_handles(msg: Message, now: float) -> None:
        if isinstance(msg, SenseRequest):
            reply: Message = sensed(msg.robot)
        else:
            assert isinstance(msg, MoveRequest)
            outcome = world.move(msg.robot, msg.dst)
            if outcome.granted and msg.dst is not None and msg.dst != msg.src:
                covered.add(outcome.cell)
                steps[msg.robot] += 1
            cell, obstacles, occupied = world.sense(msg.robot)
            reply = MoveReply(
                robot=msg.robot,
                seq=msg.seq,
                tick=msg.tick,
                granted=outcome.granted,
                cell=outcome.cell,
                obstacles=obstacles,
                occupied=occupied,
                reason=outcome.reason,
            )
        push(now + latency(), msg.robot, reply)

    for r in ids:  # joining: each robot senses where it stands, then its clock starts
        brains[r].handle(sensed(r), 0.0)
        send_from(r, 0.0)
        push(rng.uniform(0.0, clock_period_s), r, None)
    now = 0.0
    while queue and now < limit_s and not all(b.finished for b in brains.values()):
        now, _, to, msg = heapq.heappop(queue)
        if to == WORLD_ID:
            world_handles(msg, now)  # type: ignore[arg-type]
            continue
        if msg is None:  # the robot's clock
            brains[to].poll(now)
            push(now + clock_period_s, to, None)
        else:
            brains[to].handle(msg, now)  # type: ignore[arg-type]
        send_from(to, now)
    reachable = int(reachable_mask(free, starts).sum())
    return FreeRun(
        covered=covered,
        reachable=reachable,
        refusals=dict(world.refusals),
        finished=all(b.finished for b in brains.values()),
        elapsed_s=now,
        steps=steps,
        waits={r: b.planner.waits for r, b in brains.items()},
    )
