"""The robot process: one `RobotBrain` driven by the bus (DESIGN.md sections 1, 4, 5).

The node is a thin I/O shell: it decodes what arrives (garbage is counted and dropped), feeds
the brain with the loop's clock, and sends what the brain leaves in its outbox, in order: pub/sub
for poses, claims, reservations and status; queries (with timeouts and retries) for the world's
sense and move services. It holds a liveliness token while it runs and stops on SIGINT/SIGTERM,
or once the monitor has published the run's result.

In lockstep a robot's move is not sent at all: the world settles each tick from the robots'
reservations by the rule each robot applies to them (so it moves us where our own commit says),
and its next Tick tells every robot's outcome (`Tick.moved`). A Tick that comes while the brain
still waits for a peer's reservation is held for it (`late_reserve_s`: the router may pass the
reservation on just after the tick it caused), then closes the brain's tick on what it has (a
lost reservation, or a skipped peer). When a tick tells nothing certain of our move (a later
tick, after a lost one; a restarted world), the node asks `world/move` with the move our brain
committed, which the world answers from memory without applying it twice, and holds what arrives
meanwhile until the brain knows.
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
from agents.strategies import STRATEGIES
from bus.codec import DropCounter
from bus.keys import KeySpace
from bus.process import (
    EXIT_BAD_INPUT,
    NodeError,
    OneLineParser,
    add_bus_flags,
    parse_cell,
    run_node,
)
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
    Tick,
)
from bus.snapshot import fetch_model, serve_model
from bus.transport import Transport, publish_message, query_messages, subscribe_messages

log = logging.getLogger("sweepteam.robot")


def _urgency(msg: Message) -> int:
    return 0 if isinstance(msg, Reserve | MoveRequest) else 1


# Brain events that mean a deadline was missed or the clock jumped: why a lockstep run over Zenoh
# can leave the paths of `sweepteam sim` for the same seed. Logged, so a divergence is explained.
_LOGGED_EVENTS = frozenset(
    {"phase_timeout", "tick_closed", "tick_overrun", "world_restarted", "rejoin"}
)


@dataclass(frozen=True, slots=True)
class _AskWorld:
    """For the sender: ask `world/move` what became of `move` (when a tick did not say)."""

    move: MoveRequest


def _stayed(move: MoveRequest, reason: str) -> MoveReply:
    """What the brain is told of a move nobody answered: it was not made."""
    return MoveReply(
        robot=move.robot, seq=0, tick=move.tick, granted=False, cell=move.src, reason=reason
    )


class RobotStartError(Exception):
    """The robot cannot start (bad start cell, no world); the message is one line."""


@dataclass(frozen=True, slots=True, kw_only=True)
class RobotOptions:
    robot: int
    start: Cell | None
    lockstep: bool = True
    step_period_s: float = 0.05  # free mode
    phase_timeout_s: float = 1.0  # lockstep: see BrainConfig.phase_timeout_s
    corner_rule: str = "relaxed"
    strategy: str = "paper"
    join_timeout_s: float = 60.0  # how long to wait for the world to answer before giving up
    query_timeout_s: float = 1.0
    query_retries: int = 5
    tick_period_s: float = 0.01  # how often the brain sees the clock alone (deadlines, free steps)
    fence_after_s: float = 1.5  # a loop stalled this long fences itself: drops claims and token
    world_silence_s: float = 1.0  # lockstep: no tick for this long -> ping the world (restarted?)
    # lockstep: a tick that comes before a peer's reservation of the tick it closes waits this
    # long for it (one router may pass on a reservation just after the tick it caused)
    late_reserve_s: float = 0.2
    rejoin_after_ticks: int = 3  # left out of this many ticks in a row -> we were presumed dead
    chaos: str | None = None  # seeded message chaos on what we publish (bus.chaos spec)


class RobotNode:
    def __init__(self, transport: Transport, keys: KeySpace, options: RobotOptions) -> None:
        self.transport = transport
        self.keys = keys
        self.options = options
        self.drops = DropCounter(f"robot {options.robot}")
        self.brain: RobotBrain | None = None
        # what arrives while a new brain catches up (a restart, a late join): handled after it
        self._backlog: list[Message] | None = None
        self._out: asyncio.Queue[Message | _AskWorld] = asyncio.Queue()
        self._loop = asyncio.get_running_loop()
        self.result: RunResult | None = None
        self.incarnation = time.time_ns() // 1_000_000  # a restarted robot gets a larger one
        self.sent = 0
        self.token = None
        self.fences = 0
        self.rejoins = 0
        self._last_tick_at = 0.0
        # lockstep: the move we committed to, and the incarnation of the world whose tick it is for
        self._pending_move: tuple[MoveRequest, int] | None = None
        # lockstep: a tick held while a peer's reservation of our tick is still on its way
        self._early_tick: tuple[Tick, float] | None = None

    def now(self) -> float:
        return self._loop.time()

    # -- joining ----------------------------------------------------------------------------

    async def check_unique_id(self) -> None:
        """Two live processes claiming one id: the later one (we) refuses to run.

        A killed predecessor's token vanishes as soon as its connection drops; wait a moment
        for that before concluding that the id is taken."""
        for attempt in range(3):
            others = [
                k
                for k in await self.transport.alive_tokens(
                    self.keys.alive_of(self.options.robot), timeout_s=0.5
                )
                if not k.endswith("/" + self.transport.zid)
            ]
            if not others:
                return
            if attempt < 2:
                await asyncio.sleep(0.75)
        raise RobotStartError(
            f"robot id {self.options.robot} is already taken by a live process ({others[0]})"
        )

    async def join(self, stop: asyncio.Event) -> SenseReply:
        """Ask the world where we are, waiting (bounded, reported) until it answers."""
        request = SenseRequest(
            robot=self.options.robot, seq=1, inc=self.incarnation, start=self.options.start
        )
        started = time.monotonic()
        last_report = started
        while not stop.is_set():
            reply = await self._sense(request)
            if reply is not None:
                if reply.error:
                    raise RobotStartError(reply.error)
                return reply
            waited = time.monotonic() - started
            if waited > self.options.join_timeout_s:
                raise RobotStartError(
                    f"robot {self.options.robot}: no world answered in {waited:.0f} s"
                )
            if time.monotonic() - last_report > 5.0:
                last_report = time.monotonic()
                log.info("robot %d: waiting for the world (%.0f s)", self.options.robot, waited)
            await asyncio.sleep(0.2)
        raise RobotStartError("stopped before the world answered")

    async def _sense(self, request: SenseRequest) -> SenseReply | None:
        """One sense query; the world's answer about us, or None when it did not answer."""
        replies = await query_messages(
            self.transport,
            self.keys.world_sense(),
            request,
            timeout_s=self.options.query_timeout_s,
            drops=self.drops,
        )
        mine = (r for r in replies if isinstance(r, SenseReply) and r.robot == self.options.robot)
        return next(mine, None)

    # -- running ----------------------------------------------------------------------------

    def _on_message(self, _key: str, msg: Message) -> None:
        if isinstance(msg, RunResult):
            self.result = msg
            return
        if self.brain is None:
            return
        if self._backlog is not None:
            self._backlog.append(msg)
            return
        if isinstance(msg, Tick):
            self._last_tick_at = self.now()
            if self._hold_early(msg):
                return
            if self._pending_move is not None and not self._settle_move(msg):
                return  # held until the world has told us what became of our move
        self.brain.handle(msg, self.now())
        self._flush()
        if self._early_tick is not None and not self.brain.settling:
            self._release_early_tick()  # the reservations it waited for are in

    def _hold_early(self, tick: Tick) -> bool:
        """Lockstep: a tick of our world that closes the tick our brain is still settling (it
        misses a peer's reservation) waits for that reservation, `late_reserve_s` at most."""
        brain = self.brain
        assert brain is not None
        if self._early_tick is not None:
            if tick.inc == self._early_tick[0].inc and tick.tick <= self._early_tick[0].tick:
                return True  # the held tick again
            self._release_early_tick()  # a newer one: the world is not waiting for us
        if not (
            self.options.lockstep
            and tick.inc == brain.world_inc
            and tick.tick > brain.tick_seen
            and brain.settling
        ):
            return False
        self._early_tick = (tick, self.now())
        return True

    def _release_early_tick(self) -> None:
        """Take the held tick in: the world settled our tick, so do we, on the reservations we
        have (none missing, or `late_reserve_s` passed)."""
        assert self._early_tick is not None and self.brain is not None
        tick, self._early_tick = self._early_tick[0], None
        self.brain.close_tick(self.now())
        self._flush()
        self._on_message("", tick)

    def _settle_move(self, tick: Tick) -> bool:
        """Lockstep: what `tick` says of the move our brain committed to. False: it says nothing
        certain, so the world is asked, and `tick` waits in the backlog until the answer is in.

        (The world repeating our tick misses a reservation, ours or a peer's: the brain sends
        its own again on its clock.)"""
        assert self._pending_move is not None and self.brain is not None
        move, inc = self._pending_move
        if tick.inc < inc or (tick.inc == inc and tick.tick <= move.tick):
            return True  # a replaced world's tick, or ours again: the brain ignores both
        self._pending_move = None
        if tick.inc == inc and tick.tick == move.tick + 1:
            reply = next(
                (m for m in tick.moved if m.robot == move.robot and m.tick == move.tick), None
            )
            if reply is None:  # the world closed the tick before our reservation arrived
                reply = _stayed(move, "the tick closed without our reservation")
            self.brain.handle(reply, self.now())
            self._flush()
            return True
        # a tick missed in between (it told our outcome), or a world restarted since our move
        self._backlog = [tick]
        self._out.put_nowait(_AskWorld(move))
        return False

    def _release_backlog(self) -> None:
        """What was held while the brain could not take it, in the order it came."""
        backlog, self._backlog = self._backlog or [], None
        for msg in backlog:
            self._on_message("", msg)

    def _flush(self) -> None:
        assert self.brain is not None
        # what the peers and the world wait for goes first; poses and claims are for observers
        for msg in sorted(self.brain.drain_outbox(), key=_urgency):
            if isinstance(msg, MoveRequest) and self.options.lockstep:
                self._pending_move = (msg, self.brain.world_inc)  # the world knows it already
                continue
            self._out.put_nowait(msg)
        for event in self.brain.drain_events():  # the monitor rebuilds events from the wire
            if event.get("event") in _LOGGED_EVENTS:
                log.warning("robot %d: %s", self.options.robot, event)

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
            if isinstance(msg, _AskWorld):
                await self._move(msg.move)
                self._release_backlog()
            elif isinstance(msg, MoveRequest):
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
                self.transport,
                self.keys.world_move(),
                msg,
                timeout_s=self.options.query_timeout_s,
                drops=self.drops,
            )
            for reply in replies:
                if isinstance(reply, MoveReply) and reply.robot == self.options.robot:
                    assert self.brain is not None
                    self.brain.handle(reply, self.now())
                    self._flush()
                    return
        log.warning(
            "robot %d: no answer to move of tick %d; holding position", self.options.robot, msg.tick
        )
        assert self.brain is not None
        self.brain.handle(_stayed(msg, "no world"), self.now())
        self._flush()

    async def _clock(self, stop: asyncio.Event) -> None:
        opts = self.options
        last = self.now()
        last_ping = last
        while not stop.is_set() and self.result is None:
            assert self.brain is not None
            now = self.now()
            if now - last > opts.fence_after_s:
                await self._fence(now - last)  # our own loop stalled (SIGSTOP, a stuck call)
            elif self.brain.excluded_ticks >= opts.rejoin_after_ticks:
                await self._rejoin("the world left us out of its ticks (presumed dead)")
            elif opts.lockstep and now - max(self._last_tick_at, last_ping) > opts.world_silence_s:
                last_ping = now
                await self._ping_world()
            if self._early_tick is not None and now - self._early_tick[1] >= opts.late_reserve_s:
                self._release_early_tick()
            self.brain.tick(now)
            self._flush()
            last = self.now()
            # lockstep: the clock only re-sends and times phases out (0.1 s, 1 s), the world's
            # messages drive the rest; free mode steps on it
            await asyncio.sleep(opts.tick_period_s if not opts.lockstep else 0.05)
        stop.set()

    async def _fence(self, stalled_s: float) -> None:
        """Our loop stalled past the bound: whatever we claimed may have been given away. Drop
        the token and the claims, then rejoin with a new incarnation."""
        self.fences += 1
        log.warning(
            "robot %d: loop stalled %.1f s: fencing myself and resynchronising",
            self.options.robot,
            stalled_s,
        )
        if self.token is not None:
            self.token.close()
            self.token = None
        await self._rejoin(f"loop stalled {stalled_s:.1f} s")

    async def _rejoin(self, why: str) -> None:
        assert self.brain is not None
        self.rejoins += 1
        self.incarnation = max(self.incarnation + 1, time.time_ns() // 1_000_000)
        log.warning(
            "robot %d: rejoining with incarnation %d: %s", self.options.robot, self.incarnation, why
        )
        self.brain.rejoin(self.incarnation)
        self._pending_move = None  # the brain has let go of it
        self._flush()
        if self.token is None:
            # stay fenced a moment, so that watchers see the token go and come back as two events
            await asyncio.sleep(0.5)
        await self._ping_world()
        if self.token is None:
            self.token = self.transport.declare_token(
                self.keys.alive(self.options.robot, self.transport.zid)
            )

    async def _ping_world(self) -> None:
        """Tell the world where we are (it may have restarted and forgotten us)."""
        assert self.brain is not None
        request = SenseRequest(
            robot=self.options.robot,
            seq=0,
            inc=self.incarnation,
            start=self.brain.cell,
            tick=self.brain.tick_seen,
        )
        reply = await self._sense(request)
        if reply is not None and not reply.error:
            self.brain.handle(reply, self.now())
            self._flush()

    async def run(self, stop: asyncio.Event) -> int:
        keys, opts = self.keys, self.options
        await self.check_unique_id()
        self.token = self.transport.declare_token(keys.alive(opts.robot, self.transport.zid))
        regs = [
            *(  # what the brain uses (in lockstep, reservations only); Status is for the monitor
                subscribe_messages(
                    self.transport,
                    keys.all_of_kind(kind),
                    self._on_message,
                    drops=self.drops,
                    keys=keys,
                    remote_only=True,  # the brain ignores its own publications anyway
                )
                for kind in (("reserve",) if opts.lockstep else ("pose", "claim", "reserve"))
            ),
            subscribe_messages(
                self.transport, keys.world_tick(), self._on_message, drops=self.drops
            ),
            subscribe_messages(
                self.transport, keys.monitor_result(), self._on_message, drops=self.drops
            ),
        ]
        try:
            sensed = await self.join(stop)
            config = BrainConfig(
                shape=sensed.shape,
                corner_rule=opts.corner_rule,
                strategy=opts.strategy,
                lockstep=opts.lockstep,
                step_period_s=opts.step_period_s,
                phase_timeout_s=opts.phase_timeout_s,
            )
            self.brain = RobotBrain(
                opts.robot, config=config, start=sensed.cell, incarnation=self.incarnation
            )
            regs.append(
                serve_model(
                    self.transport,
                    keys.robot_model(opts.robot),
                    opts.robot,
                    lambda: (
                        (self.brain.model.covered, self.brain.model.obstacle)
                        if self.brain
                        else None
                    ),
                    drops=self.drops,
                )
            )
            if sensed.tick > 0:  # the run is under way (a restart, a late join): catch up
                # The brain must not decide before it knows M and what is around it: a tick
                # that arrived during the catch-up once sent a restarted robot into a wall.
                self._backlog = []
                await self._catch_up()
            self.brain.handle(sensed, self.now())
            self._flush()
            self._release_backlog()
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
            if self.token is not None:
                self.token.close()

    async def _catch_up(self) -> None:
        """Rebuild M from the monitor's snapshot, or from the peers' models if it is down."""
        assert self.brain is not None
        for key in (self.keys.monitor_model(), self.keys.all_robot_models()):
            model = await fetch_model(
                self.transport, key, self.options.robot, timeout_s=1.0, drops=self.drops
            )
            if model is not None and model[0].shape == self.brain.model.shape:
                covered, obstacle = model
                self.brain.merge_model(
                    [(int(r), int(c)) for r, c in zip(*covered.nonzero(), strict=True)],
                    [(int(r), int(c)) for r, c in zip(*obstacle.nonzero(), strict=True)],
                )
                log.info(
                    "robot %d: caught up from %s (%d covered cells)",
                    self.options.robot,
                    key,
                    int(covered.sum()),
                )
                return


def wrap_with_chaos(transport: Transport, spec: str) -> Transport:
    import numpy as np

    from bus.chaos import ChaosTransport, parse_chaos_spec

    try:
        config, seed = parse_chaos_spec(spec)
    except ValueError as err:
        raise NodeError(f"--chaos: {err}") from None
    return ChaosTransport(transport, config, np.random.default_rng(seed))


def build_parser() -> OneLineParser:
    p = OneLineParser(prog="sweepteam robot", description="one robot process")
    add_bus_flags(p)
    p.add_argument("--id", type=int, required=True, help="robot id (>= 1; lower ids have priority)")
    p.add_argument("--start", default=None, help="start cell 'row,col' (needed when first joining)")
    p.add_argument("--mode", choices=("lockstep", "free"), default="lockstep")
    p.add_argument("--step-period", type=float, default=0.05, help="free mode: seconds per step")
    p.add_argument("--corner-rule", choices=("relaxed", "strict"), default="relaxed")
    p.add_argument("--strategy", choices=STRATEGIES, default="paper")
    p.add_argument(
        "--join-timeout", type=float, default=60.0, help="longest wait for the world (s)"
    )
    p.add_argument(
        "--phase-timeout",
        type=float,
        default=1.0,
        help="lockstep: leave a silent peer out of a phase after this (s); below --tick-timeout",
    )
    p.add_argument(
        "--chaos",
        default=None,
        metavar="SPEC",
        help='seeded chaos on what this robot publishes, e.g. "drop=0.1,families=pose,seed=3"',
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.id < 1:
        print(f"sweepteam robot: error: --id must be at least 1, got {args.id}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.step_period <= 0 or args.phase_timeout <= 0:
        print(
            "sweepteam robot: error: --step-period and --phase-timeout must be positive",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    try:
        start = parse_cell(args.start, "--start") if args.start is not None else None
    except NodeError as err:
        print(f"sweepteam robot: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    warm_up_planner()  # compile before joining, so that the first backtrack misses no deadline
    options = RobotOptions(
        robot=args.id,
        start=start,
        lockstep=args.mode == "lockstep",
        step_period_s=args.step_period,
        corner_rule=args.corner_rule,
        strategy=args.strategy,
        join_timeout_s=args.join_timeout,
        phase_timeout_s=args.phase_timeout,
    )

    async def body(transport: Transport, keys: KeySpace, stop: asyncio.Event) -> int:
        if args.chaos:
            transport = wrap_with_chaos(transport, args.chaos)
        try:
            return await RobotNode(transport, keys, options).run(stop)
        except RobotStartError as err:
            raise NodeError(str(err)) from None

    return run_node(args, body, name=f"sweepteam robot {args.id}")


if __name__ == "__main__":
    sys.exit(main())
