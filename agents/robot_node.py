"""The robot process: one `RobotBrain` driven by the bus (DESIGN.md sections 1, 4, 5).

The node is a thin I/O shell: it decodes what arrives (garbage is counted and dropped), feeds
the brain with the loop's clock, and sends what the brain leaves in its outbox, in order: pub/sub
for poses, claims, reservations and status; queries (with timeouts and retries) for the world's
sense and move services. It holds a liveliness token while it runs and stops on SIGINT/SIGTERM,
or once the monitor has published the run's result.
"""

from __future__ import annotations

import asyncio
import logging
import sys
import time
from dataclasses import dataclass

from agents.brain import BrainConfig, RobotBrain
from agents.core.grid import Cell
from agents.core.theta_star import warm_up_planner
from bus.codec import DropCounter
from bus.keys import KeySpace
from bus.process import EXIT_BAD_INPUT, NodeError, OneLineParser, add_bus_flags, parse_cell, run_node
from bus.schemas import (
    GoalClaim,
    Message,
    MoveReply,
    MoveRequest,
    Pose,
    Reserve,
    RunResult,
    SenseReply,
    SenseRequest,
    Status,
)
from bus.transport import Transport, publish_message, query_messages, subscribe_messages

log = logging.getLogger("sweepteam.robot")


class RobotStartError(Exception):
    """The robot cannot start (bad start cell, no world); the message is one line."""


@dataclass(frozen=True, slots=True, kw_only=True)
class RobotOptions:
    robot: int
    start: Cell | None
    lockstep: bool = True
    step_period_s: float = 0.05  # free mode
    corner_rule: str = "relaxed"
    strategy: str = "paper"
    join_timeout_s: float = 60.0  # how long to wait for the world to answer before giving up
    query_timeout_s: float = 1.0
    query_retries: int = 5
    tick_period_s: float = 0.01  # how often the brain sees the clock alone (deadlines, free steps)


class RobotNode:
    def __init__(self, transport: Transport, keys: KeySpace, options: RobotOptions) -> None:
        self.transport = transport
        self.keys = keys
        self.options = options
        self.drops = DropCounter(f"robot {options.robot}")
        self.brain: RobotBrain | None = None
        self._out: asyncio.Queue[Message] = asyncio.Queue()
        self._loop = asyncio.get_running_loop()
        self.result: RunResult | None = None
        self.incarnation = time.time_ns() // 1_000_000  # a restarted robot gets a larger one
        self.sent = 0

    def now(self) -> float:
        return self._loop.time()

    # -- joining ----------------------------------------------------------------------------

    async def join(self, stop: asyncio.Event) -> SenseReply:
        """Ask the world where we are, waiting (bounded, reported) until it answers."""
        request = SenseRequest(robot=self.options.robot, seq=1, inc=self.incarnation, start=self.options.start)
        started = time.monotonic()
        last_report = started
        while not stop.is_set():
            replies = await query_messages(
                self.transport, self.keys.world_sense(), request,
                timeout_s=self.options.query_timeout_s, drops=self.drops,
            )
            for reply in replies:
                if isinstance(reply, SenseReply) and reply.robot == self.options.robot:
                    if reply.error:
                        raise RobotStartError(reply.error)
                    return reply
            waited = time.monotonic() - started
            if waited > self.options.join_timeout_s:
                raise RobotStartError(f"robot {self.options.robot}: no world answered in {waited:.0f} s")
            if time.monotonic() - last_report > 5.0:
                last_report = time.monotonic()
                log.info("robot %d: waiting for the world (%.0f s)", self.options.robot, waited)
            await asyncio.sleep(0.2)
        raise RobotStartError("stopped before the world answered")

    # -- running ----------------------------------------------------------------------------

    def _on_message(self, _key: str, msg: Message) -> None:
        if isinstance(msg, RunResult):
            self.result = msg
            return
        if self.brain is None:
            return
        self.brain.handle(msg, self.now())
        self._flush()

    def _flush(self) -> None:
        assert self.brain is not None
        for msg in self.brain.drain_outbox():
            self._out.put_nowait(msg)
        self.brain.drain_events()  # the monitor reconstructs events from the wire

    def _key_for(self, msg: Message) -> str | None:
        r = self.options.robot
        if isinstance(msg, Pose):
            return self.keys.pose(r)
        if isinstance(msg, Reserve):
            return self.keys.reserve(r)
        if isinstance(msg, GoalClaim):
            return self.keys.claim(r)
        if isinstance(msg, Status):
            return self.keys.status(r)
        return None

    async def _sender(self) -> None:
        while True:
            msg = await self._out.get()
            if isinstance(msg, MoveRequest):
                await self._move(msg)
            elif isinstance(msg, SenseRequest):
                pass  # answered when we joined
            else:
                key = self._key_for(msg)
                if key is not None:
                    await publish_message(self.transport, key, msg)
                    self.sent += 1

    async def _move(self, msg: MoveRequest) -> None:
        """Ask the world; retry the same request (the world answers a retry without re-applying
        it). With no answer at all the robot holds its position: it never invents a move."""
        for _ in range(self.options.query_retries):
            replies = await query_messages(
                self.transport, self.keys.world_move(), msg,
                timeout_s=self.options.query_timeout_s, drops=self.drops,
            )
            for reply in replies:
                if isinstance(reply, MoveReply) and reply.robot == self.options.robot:
                    assert self.brain is not None
                    self.brain.handle(reply, self.now())
                    self._flush()
                    return
        log.warning("robot %d: no answer to move of tick %d; holding position", self.options.robot, msg.tick)
        assert self.brain is not None
        held = MoveReply(robot=msg.robot, seq=0, tick=msg.tick, granted=False, cell=msg.src, reason="no world")
        self.brain.handle(held, self.now())
        self._flush()

    async def _clock(self, stop: asyncio.Event) -> None:
        while not stop.is_set() and self.result is None:
            assert self.brain is not None
            self.brain.tick(self.now())
            self._flush()
            await asyncio.sleep(self.options.tick_period_s)
        stop.set()

    async def run(self, stop: asyncio.Event) -> int:
        keys, opts = self.keys, self.options
        token = self.transport.declare_token(keys.alive(opts.robot, self.transport.zid))
        regs = [
            *(  # what the brain uses; peers' Status messages are for the monitor
                subscribe_messages(self.transport, keys.all_of_kind(kind), self._on_message, drops=self.drops, keys=keys)
                for kind in ("pose", "claim", "reserve")
            ),
            subscribe_messages(self.transport, keys.world_tick(), self._on_message, drops=self.drops),
            subscribe_messages(self.transport, keys.monitor_result(), self._on_message, drops=self.drops),
        ]
        try:
            sensed = await self.join(stop)
            config = BrainConfig(
                shape=sensed.shape, corner_rule=opts.corner_rule, strategy=opts.strategy,
                lockstep=opts.lockstep, step_period_s=opts.step_period_s,
            )
            self.brain = RobotBrain(opts.robot, config=config, start=sensed.cell, incarnation=self.incarnation)
            self.brain.handle(sensed, self.now())
            self._flush()
            log.info("robot %d: at %s, map %dx%d", opts.robot, sensed.cell, *sensed.shape)
            async with asyncio.TaskGroup() as tg:
                sender = tg.create_task(self._sender())
                errors = tg.create_task(self.transport.raise_handler_errors())
                await self._clock(stop)
                # say goodbye: the final counters
                await publish_message(self.transport, keys.status(opts.robot), self.brain.status())
                sender.cancel()
                errors.cancel()
            return 0
        finally:
            for reg in regs:
                reg.close()
            token.close()


def build_parser() -> OneLineParser:
    p = OneLineParser(prog="sweepteam robot", description="one robot process")
    add_bus_flags(p)
    p.add_argument("--id", type=int, required=True, help="robot id (>= 1; lower ids have priority)")
    p.add_argument("--start", default=None, help="start cell 'row,col' (needed when first joining)")
    p.add_argument("--mode", choices=("lockstep", "free"), default="lockstep")
    p.add_argument("--step-period", type=float, default=0.05, help="free mode: seconds per step")
    p.add_argument("--corner-rule", choices=("relaxed", "strict"), default="relaxed")
    p.add_argument("--strategy", choices=("paper",), default="paper")
    p.add_argument("--join-timeout", type=float, default=60.0, help="longest wait for the world (s)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.id < 1:
        print(f"sweepteam robot: error: --id must be at least 1, got {args.id}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.step_period <= 0:
        print("sweepteam robot: error: --step-period must be positive", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        start = parse_cell(args.start, "--start") if args.start is not None else None
    except NodeError as err:
        print(f"sweepteam robot: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    warm_up_planner()  # compile before joining, so that the first backtrack misses no deadline
    options = RobotOptions(
        robot=args.id, start=start, lockstep=args.mode == "lockstep", step_period_s=args.step_period,
        corner_rule=args.corner_rule, strategy=args.strategy, join_timeout_s=args.join_timeout,
    )

    async def body(transport: Transport, keys: KeySpace, stop: asyncio.Event) -> int:
        try:
            return await RobotNode(transport, keys, options).run(stop)
        except RobotStartError as err:
            raise NodeError(str(err)) from None

    return run_node(args, body, name=f"sweepteam robot {args.id}")


if __name__ == "__main__":
    sys.exit(main())
