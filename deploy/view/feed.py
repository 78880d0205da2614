"""The live feed: an observer on a team's bus that keeps a `Picture` up to date, subscribe-only.

It asks the world what it runs (`world/info`: the map's name and source, its shape, the robots
and their starts), then follows the world's log (every robot's cell, once a tick), the robots'
claims and statuses, the monitor's verdict and liveliness, and, while a page is open, polls the
monitor's model M a few times a second for the covered cells and sensed obstacles. It does not
subscribe to poses and reservations, 8 of the 10 publications of a lockstep tick of 4 robots:
everything the page draws is in the world's one log message per tick and the rarer claims and
statuses, so the router has little more to forward for a viewer (docs/view.md, "Cost").

The bus handlers only change the picture; frames are made from it elsewhere (`deploy.view.server`),
at the pace the page can take, so that nothing here ever waits for a browser.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

from bus.codec import DropCounter
from bus.keys import KeySpace
from bus.schemas import GoalClaim, Message, RunResult, Status, WorldInfo, WorldLog
from bus.snapshot import fetch_model
from bus.transport import Closeable, Transport, TransportError, query_messages, subscribe_messages
from deploy.view.frames import LiveCore, Picture, hello
from sim_world.maps import MapError, load_map, reachable_mask

log = logging.getLogger("sweepteam.view")

VIEWER_ID = 0  # the id an observer's requests carry (it is neither robot nor world)
INFO_RETRY_S = 0.5
MODEL_PERIOD_S = 0.25


class LiveFeed:
    """A team seen from its bus: `hello()` and `frame()` for the page, `version` on changes."""

    def __init__(
        self,
        keys: KeySpace,
        *,
        map_spec: str | None = None,
        model_period_s: float = MODEL_PERIOD_S,
        endpoint: str = "",
    ) -> None:
        self.transport: Transport | None = None  # given to `run`
        self.keys = keys
        self.map_spec = map_spec
        self.model_period_s = model_period_s
        self.endpoint = endpoint
        self.drops = DropCounter("view")
        self.info: WorldInfo | None = None
        self.core: LiveCore | None = None
        self.map_note = ""  # why coverage is a count, not a fraction (the map is not here)
        self._subs: list[Closeable] = []
        self._watched = asyncio.Event()  # a page is open: the model is worth polling
        self._final = asyncio.Event()  # the verdict is in: poll the model once more

    # -- what the server asks ---------------------------------------------------------------

    @property
    def ready(self) -> bool:
        return self.core is not None

    @property
    def version(self) -> int:
        return -1 if self.core is None else self.core.picture.version

    def hello(self) -> dict:
        if self.info is None or self.core is None:
            where = f" at {self.endpoint}" if self.endpoint else ""
            what = "the router" if self.transport is None else f"the world of {self.keys.namespace}"
            return {"t": "waiting", "text": f"waiting for {what}{where}"}
        robots = sorted(
            set(self.info.robots)
            | set(self.core.picture.robots)
            | set(range(1, self.info.expected_robots + 1))
        )
        doc = hello(
            kind="live",
            shape=self.core.picture.shape,
            map_name=self.info.map_name,
            robots=robots,
            source=self.info.map_source,
        )
        doc["namespace"] = self.keys.namespace
        doc["note"] = self.map_note
        return doc

    def frame(self) -> dict:
        assert self.core is not None
        return self.core.picture.frame()

    def watch(self, pages: int) -> None:
        """`pages` are open now (the server says): with none, the model is not polled."""
        if pages:
            self._watched.set()
        else:
            self._watched.clear()

    # -- the bus ----------------------------------------------------------------------------

    async def run(self, transport: Transport, stop: asyncio.Event) -> None:
        """Follow the team on `transport` until `stop` is set."""
        self.transport = transport
        info = await self._world_info(stop)
        if info is None:
            return
        self._start(info)
        poller = asyncio.ensure_future(self._poll_model(stop))
        try:
            await stop.wait()
        finally:
            poller.cancel()
            with contextlib.suppress(asyncio.CancelledError, TransportError):
                await poller
            for sub in self._subs:
                sub.close()

    async def _world_info(self, stop: asyncio.Event) -> WorldInfo | None:
        request = WorldInfo(
            robot=VIEWER_ID, seq=0, map_name="", map_source="", shape=(0, 0), mode="", tick=0,
            robots=(),
        )  # fmt: skip
        while not stop.is_set():
            replies = await query_messages(
                self.transport, self.keys.world_info(), request, timeout_s=1.0, drops=self.drops
            )
            for reply in replies:
                if isinstance(reply, WorldInfo) and reply.shape[0] > 0 and reply.shape[1] > 0:
                    return reply
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), INFO_RETRY_S)
        return None

    def _reachable(self, info: WorldInfo):
        spec = self.map_spec or info.map_source.removeprefix("builtin:")
        try:
            grid_map = load_map(spec)
        except MapError as err:
            self.map_note = f"the map is not on this machine ({err}); coverage is a cell count"
            return None
        if grid_map.free.shape != tuple(info.shape):
            self.map_note = f"{spec} is not the world's map (another shape); coverage is a count"
            return None
        starts = [(row, col) for _robot, row, col in info.starts]
        return reachable_mask(grid_map.free, starts) if starts else grid_map.free.copy()

    def _start(self, info: WorldInfo) -> None:
        self.info = info
        picture = Picture(tuple(info.shape), self._reachable(info))
        for robot, row, col in info.starts:
            picture.place(robot, (row, col))
        picture.tick = info.tick
        self.core = core = LiveCore(picture)
        keys, drops = self.keys, self.drops

        def on_world(_key: str, msg: Message) -> None:
            if isinstance(msg, WorldLog):
                core.world_log(
                    inc=msg.inc, seq=msg.seq, tick=msg.tick, moves=msg.moves,
                    positions=msg.positions,
                )  # fmt: skip
            elif isinstance(msg, RunResult):
                core.result(coverage=msg.coverage, complete=msg.complete, reason=msg.reason)
                self._final.set()  # one more look at the model: the final picture, page or not

        def on_robot(_key: str, msg: Message) -> None:
            if isinstance(msg, GoalClaim):
                core.claim(robot=msg.robot, inc=msg.inc, seq=msg.seq, goal=msg.goal, path=msg.path)
            elif isinstance(msg, Status):
                core.status(robot=msg.robot, inc=msg.inc, seq=msg.seq, mode=msg.mode, cell=msg.cell)

        def on_alive(key: str, alive: bool) -> None:
            parsed = keys.parse_alive_key(key)
            if parsed is not None:
                core.alive(parsed[0], alive)

        t = self.transport
        self._subs = [
            subscribe_messages(t, keys.world_log(), on_world, drops=drops),
            subscribe_messages(t, keys.monitor_result(), on_world, drops=drops),
            subscribe_messages(t, keys.all_of_kind("claim"), on_robot, drops=drops, keys=keys),
            subscribe_messages(t, keys.all_of_kind("status"), on_robot, drops=drops, keys=keys),
            t.watch_liveliness(keys.all_alive(), on_alive),
        ]

    async def _poll_model(self, stop: asyncio.Event) -> None:
        """The monitor's model once on start and then a few times a second while a page is open
        (cells covered before we came, sensed obstacles); the world's log keeps the rest up to
        date meanwhile."""
        assert self.core is not None
        caught_up = False  # once on start, page or not: the cells covered before we came
        while not stop.is_set():
            if caught_up and not self._final.is_set():
                await _first(self._watched, self._final)
            caught_up = True
            model = await fetch_model(
                self.transport, self.keys.monitor_model(), VIEWER_ID, timeout_s=1.0,
                drops=self.drops,
            )  # fmt: skip
            if model is not None:
                self.core.model(*model)
            if self._final.is_set() and not self._watched.is_set():
                return
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), self.model_period_s)


async def _first(*events: asyncio.Event) -> None:
    """Until one of `events` is set."""
    waits = [asyncio.ensure_future(e.wait()) for e in events]
    try:
        await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for w in waits:
            w.cancel()
