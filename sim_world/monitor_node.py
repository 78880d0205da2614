"""The monitor process: `MonitorCore` behind Zenoh, and the result files.

The core (`sim_world.monitor_core`) decides everything: the global model, who is alive, the
gaps in the world's log, the verdict (every live robot finished, no robot alive any more, or the
timeout) and `result.json`. This shell moves messages between it and the bus, runs its queries,
calls `poll` on a timer, and at the end writes `result.json`, `events.jsonl` and `coverage.png`
and publishes the core's `RunResult`, which tells the robots and the world that they may stop.
Transport, timers and queries run in one TaskGroup: a handler that raises ends the process.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import sys
import time
from collections.abc import Callable

import numpy as np

from bus.codec import DropCounter
from bus.keys import KeySpace
from bus.options import OptionError, add_option_flags, options_from_args
from bus.process import (
    EXIT_BAD_INPUT,
    NodeError,
    OneLineParser,
    add_bus_flags,
    check_out_dir,
    run_node,
)
from bus.schemas import WORLD_ID, LogRequest, Message, ModelRequest, WorldInfo
from bus.shedding import refused
from bus.snapshot import fetch_model, serve_model
from bus.transport import (
    Closeable,
    Transport,
    publish_message,
    query_messages,
    subscribe_messages,
)
from sim_world.maps import GridMap, MapError, load_map
from sim_world.monitor_core import (
    Ask,
    MonitorCore,
    MonitorOptions,
    MonitorStartError,
    Note,
    Phase,
    Publish,
)
from sim_world.monitor_states import INTERRUPTED
from sim_world.progress import Progress
from sim_world.render import coverage_title, is_partial, render_coverage

log = logging.getLogger("sweepteam.monitor")


def map_of(info: WorldInfo, spec: str | None) -> GridMap:
    """The map `spec` names, else the one the world names in its info."""
    source = spec or info.map_source
    if source.startswith("builtin:"):
        source = source.removeprefix("builtin:")
    try:
        return load_map(source)
    except MapError as err:
        raise MonitorStartError(f"cannot load the world's map ({err}); pass --map") from None


class MonitorNode:
    """One monitor on one transport: `run(stop)` until the verdict or a signal."""

    def __init__(
        self,
        transport: Transport,
        keys: KeySpace,
        options: MonitorOptions,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.transport = transport
        self.keys = keys
        self.options = options
        self.clock = clock
        self.drops = DropCounter("monitor")
        now = clock()
        self.core = MonitorCore(
            options,
            now,
            grid_of=lambda info: map_of(info, options.map_spec),
            wall_offset_s=time.time() - now,
        )
        self._tasks: asyncio.TaskGroup | None = None
        self._queries: set[asyncio.Task[None]] = set()
        self._regs: list[Closeable] = []
        self._bar_cells: np.ndarray | None = None

    # -- between the core and the bus -------------------------------------------------------

    def _on_message(self, _key: str, msg: Message) -> None:
        core = self.core
        core.handle(msg, self.clock())
        if core.outbox:
            self._dispatch()

    def _on_alive(self, key: str, alive: bool) -> None:
        parsed = self.keys.parse_alive_key(key)
        if parsed is not None:
            self.core.on_alive(parsed[0], parsed[1], alive, self.clock())

    def _dispatch(self) -> None:
        """Start the queries the core asks for (its RunResult waits for `run`, and the files)."""
        if self._tasks is None or self.core.phase is Phase.FINISHED:  # `run` sends the rest
            return
        for out in self.core.drain_outbox():
            if isinstance(out, Ask):
                task = self._tasks.create_task(self._ask(out))
                self._queries.add(task)
                task.add_done_callback(self._queries.discard)
            elif isinstance(out, Note):
                log.warning("monitor: %s", out.text)

    async def _ask(self, ask: Ask) -> None:
        if isinstance(ask.msg, ModelRequest):
            model = await fetch_model(
                self.transport,
                self.keys.all_robot_models(),
                WORLD_ID,
                timeout_s=ask.timeout_s,
                drops=self.drops,
            )
            self.core.on_model(model, self.clock())
        else:
            key = (
                self.keys.world_log() if isinstance(ask.msg, LogRequest) else self.keys.world_info()
            )
            replies = await query_messages(
                self.transport, key, ask.msg, timeout_s=ask.timeout_s, drops=self.drops
            )
            self.core.answer(ask, replies, self.clock())
        self._dispatch()

    async def _publish(self, out: Publish) -> None:
        await publish_message(self.transport, self.keys.monitor_result(), out.msg)

    def _subscribe(self) -> list[Closeable]:
        keys, drops = self.keys, self.drops
        return [
            *(  # reservations are the robots' business
                subscribe_messages(
                    self.transport, keys.all_of_kind(kind), self._on_message, drops=drops, keys=keys
                )
                for kind in ("pose", "claim", "status")
            ),
            subscribe_messages(self.transport, keys.world_log(), self._on_message, drops=drops),
            self.transport.watch_liveliness(keys.all_alive(), self._on_alive),
            serve_model(
                self.transport, keys.monitor_model(), WORLD_ID, self.core.model_arrays, drops=drops
            ),
        ]

    # -- running ----------------------------------------------------------------------------

    async def run(self, stop: asyncio.Event) -> int:
        """Watch the run; exit code 0 when every reachable cell is covered, else 1."""
        self._regs = self._subscribe()
        try:
            async with asyncio.TaskGroup() as tasks:
                self._tasks = tasks
                errors = tasks.create_task(self.transport.raise_handler_errors())
                try:
                    reason = await self._watch(stop)
                    shed = self.transport.shed_counts()
                    dropped = self.drops.as_dict()
                    for why, n in refused(shed).items():  # never reached the decoder
                        dropped[why] = dropped.get(why, 0) + n
                    result = self.core.finish(
                        reason, self.clock(), dropped=dict(sorted(dropped.items()))
                    )
                    result["shed"] = shed
                    self.write(result)
                    for out in self.core.drain_outbox():  # the RunResult, after the files
                        if isinstance(out, Publish):
                            await self._publish(out)
                finally:
                    errors.cancel()
                    for task in self._queries:  # still out: nobody needs the answers now
                        task.cancel()
            log.info("run over (%s): coverage %.4f", reason, result["coverage"])
            return 0 if result["coverage"] >= 1.0 else 1
        finally:
            self._tasks = None
            for reg in self._regs:
                reg.close()

    async def _watch(self, stop: asyncio.Event) -> str:
        """Poll the core until it gives a verdict, or `stop` is set ("interrupted")."""
        core = self.core
        with contextlib.ExitStack() as stack:
            bar: Progress | None = None
            while not stop.is_set():
                reason = core.poll(self.clock())
                self._dispatch()
                if bar is None and core.phase in (Phase.JOINING, Phase.WATCHING):
                    bar = stack.enter_context(self._start_watching())
                if bar is not None and bar.enabled and core.model is not None:
                    bar.update(
                        int((core.model.covered & self._bar_cells).sum()),
                        tick=core.last_tick,
                        robots=len(core.model.robots),
                    )
                if reason is not None:
                    return reason
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), self.options.poll_period_s)
        return INTERRUPTED

    def _start_watching(self) -> Progress:
        """Our token (the world places robots once it sees it), and the progress line."""
        grid_map = self.core.grid_map
        assert grid_map is not None
        self._regs.append(
            self.transport.declare_token(self.keys.alive(WORLD_ID, self.transport.zid))
        )
        enabled = False if self.options.quiet else None  # None: only on a terminal
        if enabled is False or not sys.stderr.isatty():
            return Progress(1, label=grid_map.name, enabled=False)
        assert self.core.model is not None
        self._bar_cells = self.core.model.reachable()  # the cells the bar counts, once
        total = int(self._bar_cells.sum()) or 1
        return Progress(total, label=grid_map.name, unit="cells", enabled=enabled)

    def write(self, result: dict) -> None:
        """result.json, events.jsonl and coverage.<format> into the --out directory."""
        core = self.core
        assert core.model is not None and core.grid_map is not None
        out = self.options.out_dir
        out.mkdir(parents=True, exist_ok=True)
        (out / "result.json").write_text(json.dumps(result, indent=2) + "\n")
        with (out / "events.jsonl").open("w") as fh:
            for event in core.events:
                fh.write(json.dumps(event, separators=(",", ":")) + "\n")
        render_coverage(
            out / f"coverage.{self.options.figure_format}",
            core.grid_map.free,
            core.model.traces(),
            covered=core.model.covered,
            reachable=core.model.reachable(),
            unknown=core.grid_map.unknown,
            title=coverage_title(result),
            missed_label="not covered yet" if is_partial(result) else "missed",
        )


def build_parser() -> OneLineParser:
    p = OneLineParser(
        prog="sweepteam monitor", description="the monitor process (model, metrics, verdict)"
    )
    add_bus_flags(p)
    add_option_flags(p, MonitorOptions)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        options = options_from_args(MonitorOptions, args)
        check_out_dir(options.out_dir)
    except (OptionError, NodeError) as err:
        print(f"sweepteam monitor: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT

    async def body(transport: Transport, keys: KeySpace, stop: asyncio.Event) -> int:
        try:
            return await MonitorNode(transport, keys, options).run(stop)
        except* MonitorStartError as group:
            raise NodeError(str(group.exceptions[0])) from None

    return run_node(args, body, name="sweepteam monitor")


if __name__ == "__main__":
    sys.exit(main())
