"""A lockstep team whose messages arrive in a seeded random order, as they may over a real bus.

The brain promises that a lockstep run does not depend on the order in which the messages of a
tick reach each robot (docs/design.md section 6: same scenario and seed, same paths, over Zenoh as
in `sweepteam sim`). This harness checks it without Zenoh, with the protocol the processes use:
every message is a separate delivery to one recipient, picked at random among those in flight;
the world gets a copy of every reservation, settles tick t once it has all of them
(`settle_tick`, on the cells where the robots are), and sends tick t+1 with every outcome
(`Tick.moved`), while poses and reservations may still be on their way to the robots. A robot
takes a tick as its protocol does: it first closes its own tick if a peer's reservation is still
missing (the robot process waits `late_reserve_s` for it first; here it counts as lost), then
takes its outcome, then the tick.

`causal=True` delivers as one Zenoh router does: it takes in every message in one order (here,
the order they are sent in, which never puts an effect before its cause) and passes each process
its messages in that order, over a link that keeps it; so a tick reaches a robot only after the
reservations the world settled it from, and a peer's reservation of tick t only after tick t.
Which process gets its next message is the random part. `causal=False` delivers in any order at
all (peers linked directly, or a lossy network).
"""

from __future__ import annotations

import random

from agents.core.grid import Cell
from agents.core.priority import settle_tick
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
    causal: bool = True,
) -> dict[int, list[tuple[int, Cell, Cell]]]:
    """Granted moves per robot, (tick, src, dst), with deliveries in a random order.

    `kill_at` {robot: tick}: that robot dies at that tick as its reservation goes out: its
    peers get it, the world does not (so its peers settle a move it never makes); the world
    leaves it out of the ticks after. The run ends when every live robot is done.
    """
    rng = random.Random(seed)
    ids = list(range(1, len(starts) + 1))
    kill_at = kill_at or {}
    alive = set(ids)
    world = World(free, dict(zip(ids, starts, strict=True)), lockstep=True)
    options = RobotOptions(strategy=strategy, late_reserve_s=0.0)
    brains = {
        r: RobotProtocol(r, shape=world.shape, start=s, options=options)
        for r, s in zip(ids, starts, strict=True)
    }
    in_flight: list[tuple[int, Message]] = []  # (recipient, message), in the router's order
    moves: dict[int, list[tuple[int, Cell, Cell]]] = {r: [] for r in ids}
    proposals: dict[int, Reserve] = {}  # the world's, of this tick
    tick = 0

    def send_from(robot: int) -> None:
        for msg in brains[robot].drain_outbox():
            if isinstance(msg, BROADCAST):
                in_flight.extend((r, msg) for r in ids if r != robot)
                if isinstance(msg, Reserve):
                    if msg.tick >= kill_at.get(robot, max_ticks + 1):
                        alive.discard(robot)  # it dies as its reservation goes out
                        in_flight[:] = [(to, m) for to, m in in_flight if to != robot]
                    else:
                        in_flight.append((WORLD_ID, msg))
            else:  # the robots ask the world nothing else: every tick tells every outcome
                assert isinstance(msg, SenseRequest), msg
                in_flight.append((WORLD_ID, msg))
        brains[robot].drain_events()

    def sensed(robot: int) -> SenseReply:
        cell, obstacles, occupied = world.sense(robot)
        return SenseReply(
            robot=robot,
            seq=1,
            cell=cell,
            obstacles=obstacles,
            occupied=occupied,
            shape=world.shape,
            tick=tick,
        )

    def settle() -> tuple[MoveReply, ...]:
        positions = {**{r: res.cell for r, res in proposals.items()}, **world.positions}
        _, granted = settle_tick(positions, proposals)
        outcomes = []
        for robot in sorted(proposals):
            src = world.positions[robot]
            outcome = world.move(robot, granted.get(robot))
            assert outcome.granted, outcome.reason
            if outcome.cell != src:
                moves[robot].append((tick, src, outcome.cell))
        for robot in sorted(proposals):  # sensed once every move is made, as the world does
            cell, obstacles, occupied = world.sense(robot)
            outcomes.append(
                MoveReply(
                    robot=robot,
                    seq=tick + 2,
                    tick=tick,
                    granted=True,
                    cell=cell,
                    obstacles=obstacles,
                    occupied=occupied,
                )
            )
        proposals.clear()
        return tuple(outcomes)

    def deliverable() -> list[int]:
        if not causal:
            return list(range(len(in_flight)))
        first: dict[int, int] = {}  # each recipient's next message
        for i, (to, _) in enumerate(in_flight):
            first.setdefault(to, i)
        return sorted(first.values())

    for r in ids:
        send_from(r)
    for _, msg in [*in_flight]:  # joining: each robot senses before it takes part
        assert isinstance(msg, SenseRequest)
        brains[msg.robot].handle(sensed(msg.robot), 0.0)
    in_flight.clear()
    for r in ids:
        send_from(r)
    tick0 = Tick(robot=WORLD_ID, seq=1, tick=0, robots=tuple(ids))
    in_flight.extend((r, tick0) for r in ids)
    while tick < max_ticks and not all(brains[r].finished for r in alive):
        if not in_flight:
            raise AssertionError(f"tick {tick}: nothing in flight and the team is not done")
        ready = deliverable()
        to, msg = in_flight.pop(ready[rng.randrange(len(ready))])
        if to == WORLD_ID:
            assert isinstance(msg, Reserve)
            if msg.tick == tick and msg.robot in alive:
                proposals[msg.robot] = msg
        elif to in alive:
            brains[to].handle(msg, float(tick))
            send_from(to)
        if set(proposals) >= alive:  # every live robot's reservation is in: the world ticks
            moved = settle()
            world.end_tick()
            tick += 1
            team = tuple(sorted(alive))
            msg = Tick(robot=WORLD_ID, seq=tick + 1, tick=tick, robots=team, moved=moved)
            in_flight.extend((r, msg) for r in team)
    if tick >= max_ticks:
        raise AssertionError(f"the live robots are not done after {max_ticks} ticks")
    return moves
