"""The robot process: one `RobotProtocol` on the bus (docs/design.md sections 3, 6 and 7).

The shell moves bytes, timers and signals and decides nothing: it decodes what arrives (garbage
is counted and dropped), feeds the protocol with the loop's clock, and sends what the protocol
leaves in its outbox, in order: publications on the robot's keys, queries to the world's sense
and move services (with a timeout and retries; a query nobody answers is reported to the
protocol, which then holds its position). It holds the liveliness token while the protocol says
so, picks the incarnation the protocol rejoins with, serves its model snapshot, and stops on
SIGINT/SIGTERM or once the monitor has published the run's result and gone (a result heard while
the monitor runs is a forgery: `bus.plausibility.ResultGate` holds it). Everything runs in one task
group: a handler's exception ends the process (`bus.process.run_node`: one line, exit 1).
"""

from __future__ import annotations

import asyncio
import json
import logging
import sys
import time
from collections import Counter

from agents.core.grid import Cell
from agents.core.theta_star import warm_up_planner
from agents.options import RobotOptions
from agents.protocol import RobotProtocol
from agents.states import Phase
from bus.codec import DropCounter
from bus.keys import KeySpace
from bus.options import OptionError, add_option_flags, options_from_args
from bus.plausibility import UNCONFIRMED_RESULT, ResultGate
from bus.process import (
    EXIT_BAD_INPUT,
    NodeError,
    OneLineParser,
    add_bus_flags,
    parse_cell,
    run_node,
)
from bus.schemas import (
    WORLD_ID,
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
from bus.shedding import refused
from bus.snapshot import fetch_model, serve_model
from bus.transport import (
    Closeable,
    Transport,
    publish_message,
    query_messages,
    subscribe_messages,
)
from bus.zones import zone_of

log = logging.getLogger("sweepteam.robot")

# Protocol events that mean a deadline was missed or the clock jumped: why a lockstep run over
# Zenoh can leave the paths of `sweepteam sim` for the same seed. Logged, so a divergence is
# explained.
_LOGGED_EVENTS = frozenset(
    {
        "phase_timeout",
        "tick_closed",
        "tick_overrun",
        "world_restarted",
        "fence",
        "rejoin",
        "relocated",
    }
)


_CLOCK_MIN_S = 0.001  # the clock's shortest sleep (a deadline is met once it has passed)
# Lockstep phases in which a peer's reservation changes nothing anyone waits for before our next
# tick (the commit is not sent): it may wait for the loop's next wake (a tick, the clock)
# instead of waking it. A held tick waits for one, so then each wakes the loop.
_RESERVES_MAY_WAIT = frozenset({Phase.WAIT_TICK, Phase.RESERVES, Phase.MOVING})


def _resolve(wake: asyncio.Future[None]) -> None:
    if not wake.done():
        wake.set_result(None)


class RobotStartError(Exception):
    """The robot cannot start (bad start cell, no world); the message is one line."""


class RobotNode:
    def __init__(
        self,
        transport: Transport,
        keys: KeySpace,
        robot: int,
        start: Cell | None,
        options: RobotOptions | None = None,
    ) -> None:
        self.transport = transport
        self.keys = keys
        self.robot = robot
        self.start = start
        self.options = options or RobotOptions()
        self.drops = DropCounter(f"robot {robot}")
        self.received: Counter[str] = Counter()  # messages taken in, per tag (its last log line)
        self.protocol: RobotProtocol | None = None
        self.incarnation = time.time_ns() // 1_000_000  # a restarted robot gets a larger one
        self.token = None
        self.sent = 0
        self._loop = asyncio.get_running_loop()
        self._out: asyncio.Queue[Message] = asyncio.Queue()
        self._queries: set[asyncio.Task] = set()
        self._result: RunResult | None = None  # a result that came before we joined
        # the run's result is believed once the monitor that sent it is gone (not a forgery)
        self._result_gate: ResultGate[RunResult] = ResultGate()
        # the near exchange: one subscription per zone we listen to (key -> subscription)
        self._zone_subs: dict[str, Closeable] = {}
        self._listening: frozenset[tuple[int, int]] | None = None  # the zones `_zone_subs` are of
        self._clock_wake: asyncio.Future[None] | None = None  # the clock's sleep, until _clock_at
        self._letting_wait = False  # whether peers' reservations may wait for the next wake
        self._clock_at = 0.0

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
                    self.keys.alive_of(self.robot), timeout_s=0.5
                )
                if not k.endswith("/" + self.transport.zid)
            ]
            if not others:
                return
            if attempt < 2:
                await asyncio.sleep(0.75)
        raise RobotStartError(
            f"robot id {self.robot} is already taken by a live process ({others[0]})"
        )

    async def join(self, stop: asyncio.Event) -> SenseReply:
        """Ask the world where we are, waiting (bounded, reported) until it answers."""
        request = SenseRequest(robot=self.robot, seq=1, inc=self.incarnation, start=self.start)
        started = last_report = time.monotonic()
        while not stop.is_set():
            reply = await self._sense(request)
            if reply is not None:
                if reply.error:
                    raise RobotStartError(reply.error)
                return reply
            waited = time.monotonic() - started
            if waited > self.options.join_timeout_s:
                raise RobotStartError(f"robot {self.robot}: no world answered in {waited:.0f} s")
            if time.monotonic() - last_report > 5.0:
                last_report = time.monotonic()
                log.info("robot %d: waiting for the world (%.0f s)", self.robot, waited)
            await asyncio.sleep(self.options.join_retry_s)
        raise RobotStartError("stopped before the world answered")

    async def _sense(self, request: SenseRequest) -> SenseReply | None:
        """One sense query; the world's answer about us, or None when it did not answer."""
        replies = await query_messages(
            self.transport,
            self.keys.world_sense(self.robot),
            request,
            timeout_s=self.options.query_timeout_s,
            drops=self.drops,
        )
        return next(
            (r for r in replies if isinstance(r, SenseReply) and r.robot == self.robot), None
        )

    async def _catch_up(self, protocol: RobotProtocol) -> None:
        """Rebuild M from the monitor's snapshot, or from the peers' models if it is down."""
        covered = obstacles = None
        for key in (self.keys.monitor_model(), self.keys.all_robot_models()):
            model = await fetch_model(
                self.transport, key, self.robot, timeout_s=1.0, drops=self.drops
            )
            if model is not None and model[0].shape == protocol.planner.model.shape:
                covered = [(int(r), int(c)) for r, c in zip(*model[0].nonzero(), strict=True)]
                obstacles = [(int(r), int(c)) for r, c in zip(*model[1].nonzero(), strict=True)]
                log.info(
                    "robot %d: caught up from %s (%d covered cells)", self.robot, key, len(covered)
                )
                break
        protocol.caught_up(covered, obstacles, self.now())

    # -- running ----------------------------------------------------------------------------

    def _on_message(self, _key: str, msg: Message) -> None:
        self.received[msg.TAG] += 1
        if isinstance(msg, RunResult):
            self._take_result(self._result_gate.on_result(msg, self.now()))
            return
        if self.protocol is None:
            return
        self.protocol.handle(msg, self.now())
        self._flush()
        self._wake_clock()

    def _on_monitor(self, key: str, alive: bool) -> None:
        parsed = self.keys.parse_alive_key(key)
        if parsed is not None and parsed[0] == WORLD_ID:
            self._take_result(self._result_gate.on_monitor(parsed[1], alive, self.now()))

    def _take_result(self, result: RunResult | None) -> None:
        if result is None:
            return
        if self.protocol is None:
            self._result = result
            return
        self.protocol.handle(result, self.now())
        self._flush()
        self._wake_clock()

    def _flush(self) -> None:
        protocol = self.protocol
        assert protocol is not None
        for msg in protocol.drain_outbox():
            self._out.put_nowait(msg)
        for event in protocol.drain_events():  # the monitor rebuilds events from the wire
            if event.get("event") in _LOGGED_EVENTS:
                log.warning("robot %d: %s", self.robot, event)
        if protocol.holds_token and self.token is None:
            self.token = self.transport.declare_token(
                self.keys.alive(self.robot, self.transport.zid)
            )
        elif not protocol.holds_token and self.token is not None:
            self.token.close()
            self.token = None
        if protocol.near is not None:
            self._listen(protocol.near.listen)
        if (may_wait := self.options.lockstep and protocol.phase in _RESERVES_MAY_WAIT) != (
            self._letting_wait
        ):
            self._letting_wait = may_wait
            self.transport.let_wait(may_wait)

    def _listen(self, zones: frozenset[tuple[int, int]] | None) -> None:
        """Near exchange: subscribe to the reservations of `zones` (None: of every zone), the
        new zones before the old ones go, so that no reservation of a zone we keep is missed."""
        if zones == self._listening and self._zone_subs:  # the usual: the same as last message
            return
        self._listening = zones
        keys = self.keys
        wanted = {keys.all_near()} if zones is None else {keys.near_zone(z) for z in zones}
        if wanted == self._zone_subs.keys():
            return
        for key in wanted - self._zone_subs.keys():
            self._zone_subs[key] = subscribe_messages(
                self.transport,
                key,
                self._on_message,
                drops=self.drops,
                keys=keys,
                remote_only=True,
                quiet=True,  # `_RESERVES_MAY_WAIT`
            )
        for key in self._zone_subs.keys() - wanted:
            self._zone_subs.pop(key).close()

    def _key_for(self, msg: Message) -> str | None:
        r = self.robot
        if isinstance(msg, Pose):
            return self.keys.pose(r)
        if isinstance(msg, Reserve):
            near = self.protocol.near if self.protocol is not None else None
            if near is not None:  # on the key of the zone it stands in (bus.zones)
                return self.keys.near_reserve(r, zone_of(msg.cell, near.zone_cells))
            return self.keys.reserve(r)
        if isinstance(msg, GoalClaim):
            return self.keys.claim(r)
        if isinstance(msg, Status):
            return self.keys.status(r)
        return None

    async def _sender(self, tg: asyncio.TaskGroup) -> None:
        """Publications in order; each query in a task of its own (its answers come later)."""
        while True:
            msg = await self._out.get()
            if isinstance(msg, MoveRequest | SenseRequest):
                task = tg.create_task(self._query(msg))
                self._queries.add(task)
                task.add_done_callback(self._queries.discard)
                continue
            key = self._key_for(msg)
            if key is not None:
                await publish_message(self.transport, key, msg)
                self.sent += 1

    async def _query(self, msg: MoveRequest | SenseRequest) -> None:
        """Ask the world; retry the same move (the world answers a retry without applying it
        twice). A ping is asked once."""
        protocol = self.protocol
        assert protocol is not None
        if isinstance(msg, SenseRequest):
            reply: Message | None = await self._sense(msg)
        else:
            reply = None
            for _ in range(self.options.query_retries):
                replies = await query_messages(
                    self.transport,
                    self.keys.world_move(self.robot),
                    msg,
                    timeout_s=self.options.query_timeout_s,
                    drops=self.drops,
                )
                mine = (r for r in replies if isinstance(r, MoveReply) and r.robot == self.robot)
                if (reply := next(mine, None)) is not None:
                    break
            else:
                log.warning(
                    "robot %d: no answer to move of tick %d; holding position", self.robot, msg.tick
                )
        if reply is None:
            protocol.no_answer(msg, self.now())
        else:
            protocol.handle(reply, self.now())
        self._flush()

    async def _clock(self, stop: asyncio.Event) -> None:
        protocol = self.protocol
        assert protocol is not None
        # the clock sleeps until the protocol's next deadline (`_wake_clock` brings it forward
        # when a message makes one earlier), `period` at most: lockstep's timers are for lost
        # messages and silent peers; free mode steps on it
        opts = self.options
        period = opts.clock_period_s if not opts.lockstep else opts.lockstep_clock_period_s
        stopping = asyncio.ensure_future(stop.wait())
        stopping.add_done_callback(lambda _: self._wake_clock(at_once=True))
        last = self.now()
        try:
            while not stop.is_set() and protocol.result is None:
                self.transport.take_waiting()  # reservations before the clock's verdicts
                now = self.now()
                protocol.loop_stalled(now - last, now)  # SIGSTOP, a stuck call: it decides
                protocol.poll(now)
                if protocol.rejoin_due is not None:
                    self.incarnation = max(self.incarnation + 1, time.time_ns() // 1_000_000)
                    log.warning(
                        "robot %d: rejoining with incarnation %d: %s",
                        self.robot,
                        self.incarnation,
                        protocol.rejoin_due,
                    )
                    protocol.rejoin(self.incarnation, now)
                    protocol.poll(now)
                self._flush()
                last = self.now()
                due = protocol.next_deadline(last)
                delay = period if due is None else min(max(due - last, _CLOCK_MIN_S), period)
                self._clock_at = last + delay
                self._clock_wake = wake = self._loop.create_future()
                timer = self._loop.call_at(self._clock_at, _resolve, wake)
                try:
                    await wake
                finally:
                    timer.cancel()
                    self._clock_wake = None
        finally:
            stopping.cancel()
        stop.set()

    def _wake_clock(self, *, at_once: bool = False) -> None:
        """After a message: wake the clock now if the protocol's next deadline came earlier than
        the clock's (or the run is over)."""
        wake, protocol = self._clock_wake, self.protocol
        if wake is None or wake.done() or protocol is None:
            return
        if not at_once and protocol.result is None:
            due = protocol.next_deadline(self.now())
            if due is None or due >= self._clock_at - _CLOCK_MIN_S:
                return
        wake.set_result(None)

    async def run(self, stop: asyncio.Event) -> int:
        keys = self.keys
        await self.check_unique_id()
        self.token = self.transport.declare_token(keys.alive(self.robot, self.transport.zid))
        kinds = ("reserve",) if self.options.lockstep else ("pose", "claim", "reserve")
        if self.options.near:  # reservations by zone (`_listen`): every zone until the first tick
            kinds = ()
            self._listen(None)
        regs = [
            *(  # what the protocol uses (lockstep: reservations only); Status is for the monitor
                subscribe_messages(
                    self.transport,
                    keys.all_of_kind(kind),
                    self._on_message,
                    drops=self.drops,
                    keys=keys,
                    remote_only=True,  # the protocol ignores its own publications anyway
                    quiet=self.options.lockstep,  # `_RESERVES_MAY_WAIT`
                )
                for kind in kinds
            ),
            subscribe_messages(
                self.transport, keys.world_tick(), self._on_message, drops=self.drops
            ),
            subscribe_messages(
                self.transport, keys.monitor_result(), self._on_message, drops=self.drops
            ),
            self.transport.watch_liveliness(keys.alive_of(WORLD_ID), self._on_monitor),
        ]
        try:
            sensed = await self.join(stop)
            protocol = self.protocol = RobotProtocol(
                self.robot,
                shape=sensed.shape,
                start=sensed.cell,
                options=self.options,
                incarnation=self.incarnation,
                joined=sensed,
                wall_offset_s=time.time() - self.now(),
            )
            if self._result is not None:
                protocol.handle(self._result, self.now())
            regs.append(
                serve_model(
                    self.transport,
                    keys.robot_model(self.robot),
                    self.robot,
                    lambda: (protocol.planner.model.covered, protocol.planner.model.obstacle),
                    drops=self.drops,
                )
            )
            if protocol.phase is Phase.CATCHING_UP:  # a restart, a late join: M first
                await self._catch_up(protocol)
            self._flush()
            log.info("robot %d: at %s, map %dx%d", self.robot, sensed.cell, *sensed.shape)
            async with asyncio.TaskGroup() as tg:
                sender = tg.create_task(self._sender(tg))
                errors = tg.create_task(self.transport.raise_handler_errors())
                await self._clock(stop)
                # say goodbye: the final counters
                await publish_message(self.transport, keys.status(self.robot), protocol.status())
                for task in (sender, errors, *self._queries):
                    task.cancel()
            return 0
        finally:
            for reg in [*regs, *self._zone_subs.values()]:
                reg.close()
            shed = self.transport.shed_counts()
            if self.protocol is not None:
                counts = dict(self.protocol.dropped)
                if self._result_gate.unconfirmed:
                    counts[UNCONFIRMED_RESULT] = self._result_gate.unconfirmed
                more = [self.drops.as_dict(), refused(shed)]
                for reason, n in (item for counted in more for item in counted.items()):
                    counts[reason] = counts.get(reason, 0) + n
                counts = dict(sorted(counts.items()))
                log.info("robot %d: not believed: %s", self.robot, counts or "nothing")
                log.info(  # what it cost to listen: `deploy.bench_bus` reads this line
                    "robot %d: received %s in %d ticks",
                    self.robot,
                    json.dumps(dict(sorted(self.received.items()))),
                    self.protocol.tick,
                )
            log.info("robot %d: load shed: %s", self.robot, shed)
            if self.token is not None:
                self.token.close()
                self.token = None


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
    add_option_flags(p, RobotOptions)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.id < 1:
            raise NodeError(f"--id must be at least 1, got {args.id}")
        start = parse_cell(args.start, "--start") if args.start is not None else None
        options = options_from_args(RobotOptions, args)
    except (NodeError, OptionError) as err:
        print(f"sweepteam robot: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    warm_up_planner()  # compile before joining, so that the first backtrack misses no deadline

    async def body(transport: Transport, keys: KeySpace, stop: asyncio.Event) -> int:
        if options.chaos:
            transport = wrap_with_chaos(transport, options.chaos)
        try:
            return await RobotNode(transport, keys, args.id, start, options).run(stop)
        except RobotStartError as err:
            raise NodeError(str(err)) from None

    return run_node(args, body, name=f"sweepteam robot {args.id}")


if __name__ == "__main__":
    sys.exit(main())
