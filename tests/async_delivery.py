"""A lockstep team whose messages arrive in a seeded random order, as they may over a real bus.

The brain promises that a lockstep run does not depend on the order in which the messages of a
tick reach each robot (DESIGN.md section 4: same scenario and seed, same paths, over Zenoh as
in `sweepteam sim`). This harness checks it without Zenoh: every message is a separate delivery
to one recipient, picked at random among those in flight; the world starts tick t+1 once every
robot's move of tick t is in, while replies, poses and reservations may still be on their way.
"""

from __future__ import annotations

import random

from agents.brain import BrainConfig, RobotBrain
from agents.core.grid import Cell
from bus.schemas import (
    WORLD_ID,
    GoalClaim,
    Message,
    MoveReply,
    MoveRequest,
    Pose,
    Reserve,
    SenseReply,
    SenseRequest,
    Status,
    Tick,
)
from sim_world.world import World

BROADCAST = (Pose, Reserve, GoalClaim, Status)  # what a robot publishes to all


def run_shuffled(
    free,
    starts: list[Cell],
    *,
    seed: int,
    strategy: str = "paper",
    max_ticks: int = 5000,
    kill_at: dict[int, int] | None = None,
) -> dict[int, list[tuple[int, Cell, Cell]]]:
    """Granted moves per robot, (tick, src, dst), with deliveries in a random order.

    `kill_at` {robot: tick}: that robot dies at that tick after its reservation went out and
    before the world got its move (so its peers settle a move it never makes); the world leaves
    it out of the ticks after. The run ends when every live robot is done.
    """
    rng = random.Random(seed)
    ids = list(range(1, len(starts) + 1))
    kill_at = kill_at or {}
    alive = set(ids)
    world = World(free, dict(zip(ids, starts, strict=True)), lockstep=True)
    config = BrainConfig(shape=world.shape, strategy=strategy)
    brains = {r: RobotBrain(r, config=config, start=s) for r, s in zip(ids, starts, strict=True)}
    in_flight: list[tuple[int, Message]] = []  # (recipient, message); WORLD_ID: the world
    moves: dict[int, list[tuple[int, Cell, Cell]]] = {r: [] for r in ids}
    tick, moved = 0, set()

    def send_from(robot: int) -> None:
        for msg in brains[robot].drain_outbox():
            if isinstance(msg, BROADCAST):
                in_flight.extend((r, msg) for r in ids if r != robot)
            else:
                in_flight.append((WORLD_ID, msg))
        brains[robot].drain_events()

    def world_handles(msg: Message) -> None:
        if isinstance(msg, SenseRequest):
            cell, obstacles, occupied = world.sense(msg.robot)
            reply: Message = SenseReply(
                robot=msg.robot,
                seq=1,
                cell=cell,
                obstacles=obstacles,
                occupied=occupied,
                shape=world.shape,
                tick=tick,
            )
        else:
            assert isinstance(msg, MoveRequest) and msg.tick == tick
            if tick >= kill_at.get(msg.robot, max_ticks + 1):
                alive.discard(msg.robot)  # it dies with its move of this tick in its hands
                in_flight[:] = [(to, m) for to, m in in_flight if to != msg.robot]
                return
            outcome = world.move(msg.robot, msg.dst)
            assert outcome.granted, outcome.reason
            if msg.dst is not None and msg.dst != msg.src:
                moves[msg.robot].append((tick, msg.src, msg.dst))
            cell, obstacles, occupied = world.sense(msg.robot)
            reply = MoveReply(
                robot=msg.robot,
                seq=tick + 2,
                tick=tick,
                granted=True,
                cell=outcome.cell,
                obstacles=obstacles,
                occupied=occupied,
            )
            moved.add(msg.robot)
        in_flight.append((msg.robot, reply))

    for r in ids:
        send_from(r)
    for _, msg in [*in_flight]:  # joining: each robot senses before it takes part
        world_handles(msg)
    for to, reply in in_flight[len(ids) :]:
        brains[to].handle(reply, 0.0)
        send_from(to)
    del in_flight[: 2 * len(ids)]
    in_flight.extend((r, Tick(robot=WORLD_ID, seq=1, tick=0, robots=tuple(ids))) for r in ids)
    while tick < max_ticks and not all(brains[r].finished for r in alive):
        if not in_flight:
            raise AssertionError(f"tick {tick}: nothing in flight and the team is not done")
        to, msg = in_flight.pop(rng.randrange(len(in_flight)))
        if to == WORLD_ID:
            world_handles(msg)
        elif to in alive:
            brains[to].handle(msg, float(tick))
            send_from(to)
        if moved >= alive:  # every live robot's move of this tick is in: the world ticks
            world.end_tick()
            tick, moved = tick + 1, set()
            team = tuple(sorted(alive))
            in_flight.extend(
                (r, Tick(robot=WORLD_ID, seq=tick + 1, tick=tick, robots=team)) for r in team
            )
    if tick >= max_ticks:
        raise AssertionError(f"the live robots are not done after {max_ticks} ticks")
    return moves
