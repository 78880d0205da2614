"""The world process: a `WorldCore` served over Zenoh (docs/design.md, the world role).

The shell only moves messages and time: it serves `world/sense/{id}`, `world/move/{id}`,
`world/info` and `world/log` (a missed tick's log again) from the core, feeds it the robots'
reservations, the monitor's result and every liveliness token, and publishes what the core
leaves in its outbox (`Tick` on `world/tick`, `WorldLog` on `world/log`). One clock task calls
`WorldCore.poll` at the core's next deadline (or when a message moved it closer) with the
loop's clock. A handler error ends the process (exit 1, one line); the run's end leaves it
answering queries until it is stopped. A sense or move asked on another robot's key than the
request names is dropped (`sender_mismatch`): with mtls, robot k may ask only on its own.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import sys
import time
from collections import deque
from collections.abc import Callable

from bus.codec import DropCounter
from bus.keys import KeySpace
from bus.options import OptionError, add_option_flags, options_from_args
from bus.process import EXIT_BAD_INPUT, OneLineParser, add_bus_flags, run_node
from bus.schemas import (
    LogRequest,
    Message,
    MoveRequest,
    Reserve,
    RunResult,
    SenseRequest,
    Tick,
    WorldLog,
)
from bus.shedding import refused
from bus.transport import (
    QUERIER,
    Transport,
    publish_message,
    serve_messages,
    subscribe_messages,
)
from sim_world.maps import MapError, load_map
from sim_world.world_core import (  # re-exported: the launcher and tests read them here
    MAX_LOCKSTEP_TEAM,
    MAX_REASON,
    WorldCore,
    WorldOptions,
)

__all__ = ["MAX_LOCKSTEP_TEAM", "MAX_REASON", "WorldNode", "WorldOptions", "main"]

log = logging.getLogger("sweepteam.world")


class WorldNode:
    """A `WorldCore` on a `Transport`: `await WorldNode(...).run(stop)`."""

    def __init__(self, transport: Transport, keys: KeySpace, core: WorldCore) -> None:
        self.transport = transport
        self.keys = keys
        self.core = core
        self.drops = DropCounter("world")
        self._loop = asyncio.get_running_loop()
        self._out: deque[Message] = deque()  # the core's publications, not sent yet
        self._wake = asyncio.Event()
        self._sleep_until: float | None = None  # the deadline the clock sleeps for

    def now(self) -> float:
        return self._loop.time()

    def _took(self) -> None:
        """After the core took something in: wake the clock if there is something to publish
        or the core's next deadline came closer."""
        out = self.core.drain_outbox()
        due = self.core.next_deadline()
        if out or (due is not None and (self._sleep_until is None or due < self._sleep_until)):
            self._out.extend(out)
            self._wake.set()

    def _handler(self, kind: type) -> Callable[[str, Message], Message | None]:
        """A subscriber's or a queryable's handler: messages of `kind` go to the core."""

        def on_message(key: str, msg: Message) -> Message | None:
            if not isinstance(msg, kind):
                self.drops.count("wrong_message", f"{msg.TAG} on {key}")
                return None
            reply = self.core.handle(msg, self.now(), querier=QUERIER.get())
            self._took()
            return reply

        return on_message

    def _on_alive(self, key: str, alive: bool) -> None:
        parsed = self.keys.parse_alive_key(key)
        if parsed is not None:
            self.core.on_alive(parsed[0], alive, self.now(), zid=parsed[1])
            self._took()

    async def _clock(self) -> None:
        while True:
            self._wake.clear()
            self.core.poll(self.now())
            self._out.extend(self.core.drain_outbox())
            await self._publish()
            due = self._sleep_until = self.core.next_deadline()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout_at(due):
                    await self._wake.wait()

    async def _publish(self) -> None:
        while self._out:
            msg = self._out.popleft()
            key = self.keys.world_tick() if isinstance(msg, Tick) else self.keys.world_log()
            assert isinstance(msg, Tick | WorldLog), msg
            await publish_message(self.transport, key, msg)

    async def run(self, stop: asyncio.Event) -> None:
        t, keys, drops, core = self.transport, self.keys, self.drops, self.core
        regs = [
            *(  # one key per robot: a request for another robot than its key names is dropped
                serve_messages(
                    t,
                    keyexpr,
                    self._handler(kind),
                    drops=drops,
                    robot_of=keys.parse_world_query_key,
                )
                for keyexpr, kind in (
                    (keys.all_world_sense(), SenseRequest),
                    (keys.all_world_move(), MoveRequest),
                )
            ),
            serve_messages(t, keys.world_info(), lambda _k, _m: core.info(), drops=drops),
            serve_messages(t, keys.world_log(), self._handler(LogRequest), drops=drops),
            t.watch_liveliness(keys.all_alive(), self._on_alive),
            subscribe_messages(t, keys.monitor_result(), self._handler(RunResult), drops=drops),
        ]
        if core.lockstep:
            regs.append(
                subscribe_messages(
                    t,
                    keys.all_near() if core.near is not None else keys.all_of_kind("reserve"),
                    self._handler(Reserve),
                    drops=drops,
                    keys=keys,
                )
            )
        try:
            async with asyncio.TaskGroup() as tg:  # a handler's error: run_node ends us
                clock = tg.create_task(self._clock())
                await stop.wait()
                clock.cancel()
            core.close()
            self._out.extend(core.drain_outbox())
            await self._publish()  # what the clock had no time to send
        finally:
            for reg in regs:
                reg.close()
            log.info("not believed: %s", self.not_believed() or "nothing")
            log.info("load shed: %s", self.transport.shed_counts())

    def not_believed(self) -> dict[str, int]:
        """What the world refused to believe (the core's reasons), could not decode, or its
        transport shed unread (bus.shedding)."""
        counts = dict(self.core.dropped)
        more = [self.drops.as_dict(), refused(self.transport.shed_counts())]
        for reason, n in (item for counted in more for item in counted.items()):
            counts[reason] = counts.get(reason, 0) + n
        return dict(sorted(counts.items()))


def build_parser() -> OneLineParser:
    p = OneLineParser(prog="sweepteam world", description="the world process (ground truth)")
    add_bus_flags(p)
    p.add_argument("--map", default="fig6", help="built-in map name or a map file (default fig6)")
    add_option_flags(p, WorldOptions)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        grid_map = load_map(args.map)
        options = options_from_args(WorldOptions, args)
    except (MapError, OptionError) as err:
        print(f"sweepteam world: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT

    async def body(transport: Transport, keys: KeySpace, stop: asyncio.Event) -> int:
        now = asyncio.get_running_loop().time()
        core = WorldCore(
            grid_map,
            options,
            inc=time.time_ns() // 1_000_000,
            now=now,
            wall_offset_s=time.time() - now,
        )
        await WorldNode(transport, keys, core).run(stop)
        return 0

    return run_node(args, body, name="sweepteam world")


if __name__ == "__main__":
    sys.exit(main())
