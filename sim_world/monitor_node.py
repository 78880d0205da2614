"""The monitor process: the global model, metrics, the verdict and the result files.

It subscribes to everything the robots publish and to the world's move log, keeps a
`TeamMonitor` (the same model `sweepteam sim` uses), and decides when the run is over: every
live robot has finished (Alg. 3), no robot is alive any more, or the timeout passed. Then it
writes `result.json`, `events.jsonl` and `coverage.png` and publishes a `RunResult`, which tells
the robots and the world that they may stop.
"""

from __future__ import annotations

import asyncio
import json
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from bus.codec import DropCounter
from bus.keys import KeySpace
from bus.process import (
    EXIT_BAD_INPUT,
    NodeError,
    OneLineParser,
    add_bus_flags,
    check_out_dir,
    run_node,
)
from bus.schemas import (
    DONE,
    WORLD_ID,
    GoalClaim,
    LogRequest,
    Message,
    Pose,
    RunResult,
    Status,
    WorldInfo,
    WorldLog,
)
from bus.snapshot import fetch_model, serve_model
from bus.transport import Transport, publish_message, query_messages, subscribe_messages
from sim_world.maps import GridMap, MapError, load_map
from sim_world.monitor import TeamMonitor, move_event
from sim_world.progress import Progress
from sim_world.render import render_coverage

MAX_REFETCH = 512  # ticks of the world's log asked for again at most, per gap
log = logging.getLogger("sweepteam.monitor")


class MonitorStartError(Exception):
    """The monitor cannot start (no world, no map); one line."""


@dataclass(frozen=True, slots=True, kw_only=True)
class MonitorOptions:
    out_dir: Path
    map_spec: str | None = None  # default: the map the world names in world/info
    timeout_s: float = 0.0  # 0: no limit
    join_timeout_s: float = 60.0
    expected_robots: int = 0  # 0: what the world expects
    progress: bool | None = None  # None: only on a terminal
    extra: dict = field(default_factory=dict)  # recorded in result.json (seed, placement, ...)
    dead_grace_s: float = 5.0  # "no live robot" must hold this long (a router restart is not it)


def map_of(info: WorldInfo, spec: str | None) -> GridMap:
    source = spec or info.map_source
    if source.startswith("builtin:"):
        source = source.removeprefix("builtin:")
    try:
        return load_map(source)
    except MapError as err:
        raise MonitorStartError(f"cannot load the world's map ({err}); pass --map") from None


class MonitorServer:
    def __init__(self, transport: Transport, keys: KeySpace, options: MonitorOptions) -> None:
        self.transport = transport
        self.keys = keys
        self.options = options
        self.drops = DropCounter("monitor")
        self.model: TeamMonitor | None = None
        self.info: WorldInfo | None = None
        self.events: list[dict] = []
        self.collisions = 0
        self.refusals: dict[str, int] = {}
        self.last_tick = 0
        self.world_elapsed_s = 0.0
        self.alive: dict[int, bool] = {}
        self._modes: dict[int, str] = {}
        self._started = time.monotonic()
        self._seq = 0
        self._all_dead_since: float | None = None
        self._world_inc: int | None = None
        # a gap in the world's log being filled (`logreq`): the logs that came meanwhile
        self._held: list[WorldLog] | None = None
        self._filling: asyncio.Task[None] | None = None
        self.refetched_logs = 0
        self._world_answers = True

    async def fetch_info(self, stop: asyncio.Event) -> WorldInfo:
        started = time.monotonic()
        while not stop.is_set():
            replies = await query_messages(
                self.transport,
                self.keys.world_info(),
                WorldInfo(
                    seq=0, map_name="", map_source="", shape=(0, 0), mode="", tick=0, robots=()
                ),
                timeout_s=1.0,
                drops=self.drops,
            )
            for reply in replies:
                if isinstance(reply, WorldInfo):
                    return reply
            if time.monotonic() - started > self.options.join_timeout_s:
                raise MonitorStartError(f"no world answered in {self.options.join_timeout_s:.0f} s")
            await asyncio.sleep(0.2)
        raise MonitorStartError("stopped before the world answered")

    # -- what arrives -----------------------------------------------------------------------

    def _on_robot(self, _key: str, msg: Message) -> None:
        assert self.model is not None
        self.model.handle(msg)
        if isinstance(msg, Pose):
            if self._modes.get(msg.robot) != msg.mode:
                self._modes[msg.robot] = msg.mode
                self.events.append(
                    {"tick": msg.tick, "robot": msg.robot, "event": "mode", "to": msg.mode}
                )
        elif isinstance(msg, GoalClaim):
            self.events.append(
                {
                    "tick": msg.tick,
                    "robot": msg.robot,
                    "event": "claim" if msg.goal else "release",
                    "goal": list(msg.goal) if msg.goal else None,
                    "waypoints": [list(w) for w in msg.path],
                    "seq": msg.seq,
                    "inc": msg.inc,
                    "t_s": self._t(),
                }
            )
        elif isinstance(msg, Status) and msg.robot not in self.alive:
            self.alive[msg.robot] = True

    def _t(self) -> float:
        """Seconds since the monitor started (wall time on events, for detection times)."""
        return round(time.monotonic() - self._started, 3)

    def _on_world(self, _key: str, msg: Message) -> None:
        if not isinstance(msg, WorldLog):
            return
        if self._held is not None:  # a gap is being filled: the events stay in tick order
            self._held.append(msg)
            return
        if (
            self._world_inc in (None, msg.inc)
            and msg.tick > self.last_tick + 1
            and self.model is not None
        ):
            self._world_inc = msg.inc
            # we missed some (a router restart, a dropped sample): ask the world for them
            self._held = [msg]
            self._filling = asyncio.ensure_future(self._fill_gap(self.last_tick + 1, msg.tick))
            return
        self._apply_world(msg)

    async def _fill_gap(self, first: int, end: int) -> None:
        try:
            for tick in range(max(first, end - MAX_REFETCH), end):
                replies = await query_messages(
                    self.transport,
                    self.keys.world_log(),
                    LogRequest(seq=tick, tick=tick),
                    timeout_s=0.5,
                    drops=self.drops,
                )
                log_of = [r for r in replies if isinstance(r, WorldLog) and r.tick == tick]
                if not log_of or log_of[0].inc != self._world_inc:
                    # the world no longer has it (or is gone): later ones would wait as long
                    log.warning("monitor: the world's log of ticks %d-%d is lost", tick, end - 1)
                    break
                self.refetched_logs += 1
                self._apply_world(log_of[0])
        finally:
            self._release_held()

    def _release_held(self) -> None:
        """The logs held back while a gap was filled (or the model rebuilt), in order."""
        held, self._held = self._held or [], None
        for msg in held:
            self._on_world("", msg)

    def _apply_world(self, msg: WorldLog) -> None:
        if self._world_inc is not None and msg.inc != self._world_inc and msg.inc > 0:
            # a restarted world: where it found the robots, before this tick's moves (the old
            # world's last tick is lost)
            before = {r: (row, col) for r, row, col in msg.positions}
            for robot, sr, sc, _dr, _dc in msg.moves:
                before[robot] = (sr, sc)
            self.events.append(
                {
                    "tick": msg.tick,
                    "robot": 0,
                    "event": "world_restarted",
                    "t_s": self._t(),
                    "positions": [[r, *cell] for r, cell in sorted(before.items())],
                }
            )
        if msg.inc > 0:
            self._world_inc = msg.inc
        if msg.tick >= self.last_tick:
            self.world_elapsed_s = msg.elapsed_s
        self.last_tick = max(self.last_tick, msg.tick)
        self.collisions = max(self.collisions, msg.refusals)
        for robot, sr, sc, dr, dc in msg.moves:
            self.events.append(move_event(msg.tick, robot, (sr, sc), (dr, dc), granted=True))
            if self.model is not None:  # the world's word: covered, whatever poses were lost
                self.model.cover((dr, dc))
        if self.model is not None and msg.tick >= self.last_tick:
            # a dead robot's body is where the world has it (it may have made one move more
            # than its last pose told)
            for robot, row, col in msg.positions:
                rec = self.model.robots.get(robot)
                if rec is not None and not rec.alive:
                    rec.cell = (row, col)
        for (robot, sr, sc, dr, dc), reason in zip(msg.refused, msg.reasons, strict=False):
            self.refusals[reason] = self.refusals.get(reason, 0) + 1
            self.events.append(
                move_event(msg.tick, robot, (sr, sc), (dr, dc), granted=False, reason=reason)
            )

    def _on_alive(self, key: str, alive: bool) -> None:
        parsed = self.keys.parse_alive_key(key)
        if parsed is None:
            return
        robot, zid = parsed
        if robot == WORLD_ID:  # a monitor's own token (ours or another's)
            return
        self.alive[robot] = alive
        if self.model is not None and robot in self.model.robots:
            self.model.robots[robot].alive = alive
        self.events.append(
            {
                "tick": self.last_tick,
                "robot": robot,
                "event": "alive" if alive else "lost",
                "zid": zid,
                "t_s": self._t(),
            }
        )

    # -- the verdict ------------------------------------------------------------------------

    def verdict(self) -> str | None:
        """None while the run goes on; else why it is over."""
        assert self.model is not None and self.info is not None
        expected = self.options.expected_robots or self.info.expected_robots
        known = self.model.robots
        if expected and len(known) < expected and not self._timed_out():
            return None
        live = [r for r in known if self.alive.get(r, True)]
        if known and not live:
            # Every token gone at once is also what our own lost link (a router restart) looks
            # like: only a silence that lasts, while the world still answers us, is the end.
            now = time.monotonic()
            if self._all_dead_since is None:
                self._all_dead_since = now
            if now - self._all_dead_since >= self.options.dead_grace_s and self._world_answers:
                return "no live robot"
            return None
        self._all_dead_since = None
        if live and all(known[r].mode == DONE for r in live):
            return "finished"
        if self._timed_out():
            return "timeout"
        return None

    def _timed_out(self) -> bool:
        return (
            bool(self.options.timeout_s)
            and time.monotonic() - self._started > self.options.timeout_s
        )

    def result(self, reason: str) -> dict:
        assert self.model is not None and self.info is not None
        return self.model.result(
            collisions=self.collisions,
            refusals=self.refusals,
            ticks=self.last_tick,
            finished=reason == "finished",
            verdict=reason,
            map=self.info.map_name,
            map_source=self.info.map_source,
            mode=self.info.mode,
            wall_time_s=round(time.monotonic() - self._started, 3),
            world_elapsed_s=round(self.world_elapsed_s, 3),
            ticks_per_s=round(self.last_tick / self.world_elapsed_s, 1)
            if self.world_elapsed_s
            else None,
            dropped=self.drops.as_dict(),
            **self.options.extra,
        )

    def write(self, result: dict, grid_map: GridMap) -> None:
        assert self.model is not None
        out = self.options.out_dir
        out.mkdir(parents=True, exist_ok=True)
        (out / "result.json").write_text(json.dumps(result, indent=2) + "\n")
        with (out / "events.jsonl").open("w") as fh:
            for event in self.events:
                fh.write(json.dumps(event, separators=(",", ":")) + "\n")
        lengths = ", ".join(f"{r['path_length']:.1f}" for r in result["robots"])
        render_coverage(
            out / "coverage.png",
            grid_map.free,
            self.model.traces(),
            covered=self.model.covered,
            reachable=self.model.reachable(),
            title=f"{result['map']}: {len(result['robots'])} robots, coverage "
            f"{100 * result['coverage']:.1f}%, path lengths {lengths}",
        )

    # -- running ----------------------------------------------------------------------------

    async def run(self, stop: asyncio.Event) -> int:
        keys, drops = self.keys, self.drops
        self.info = await self.fetch_info(stop)
        grid_map = map_of(self.info, self.options.map_spec)
        if grid_map.free.shape != tuple(self.info.shape):
            raise MonitorStartError(
                f"map {grid_map.name} is {grid_map.free.shape}, the world's is {self.info.shape}"
            )
        starts = {r: (row, col) for r, row, col in self.info.starts}
        self.model = TeamMonitor(grid_map.free, starts)
        restarted = self.info.tick > 0
        if restarted:
            # The robots' models miss the ticks after they were read: the world's log fills
            # them in, from about the tick the world told us. Logs that arrive meanwhile wait
            # (in tick order) until the model is rebuilt; then the gap back to it is fetched.
            self.last_tick = max(0, self.info.tick - 2)  # a tick early: a model lags one
            self._held = []
        world_log = subscribe_messages(
            self.transport, keys.world_log(), self._on_world, drops=drops
        )
        if restarted:  # rebuild the global model from the robots
            model = await fetch_model(
                self.transport, keys.all_robot_models(), 0, timeout_s=1.0, drops=drops
            )
            if model is not None and model[0].shape == grid_map.free.shape:
                self.model.merge_model(*model)
                self.events.append(
                    {
                        "tick": self.info.tick,
                        "robot": 0,
                        "event": "monitor_rebuilt",
                        "covered": int(self.model.covered.sum()),
                    }
                )
            self._release_held()
        regs = [
            *(  # reservations are the robots' business
                subscribe_messages(
                    self.transport, keys.all_of_kind(kind), self._on_robot, drops=drops, keys=keys
                )
                for kind in ("pose", "claim", "status")
            ),
            world_log,
            self.transport.watch_liveliness(keys.all_alive(), self._on_alive),
            serve_model(
                self.transport,
                keys.monitor_model(),
                0,
                lambda: (self.model.covered, self.model.obstacle) if self.model else None,
                drops=drops,
            ),
        ]
        # Declared after the subscriptions: the world places robots once it sees this token.
        regs.append(self.transport.declare_token(keys.alive(WORLD_ID, self.transport.zid)))
        reason: str | None = None
        try:
            with Progress(
                grid_map.free_cells, label=f"{grid_map.name}", enabled=self.options.progress
            ) as bar:
                refreshed_at = 0.0
                while not stop.is_set():
                    await asyncio.sleep(0.05)
                    bar.update(
                        int(self.model.covered.sum()),
                        tick=self.last_tick,
                        robots=len(self.model.robots),
                    )
                    now = time.monotonic()
                    if now - refreshed_at >= 0.25 and (
                        len(self.model.robots) < len(self.info.robots)
                        or not self.model.robots
                        or self._all_dead_since
                    ):
                        refreshed_at = now  # who joined where (a few times a second at most)
                        self._world_answers = await self._refresh_starts()
                    reason = self.verdict()
                    if reason is not None:
                        break
            if reason is None:
                reason = "stopped"
            result = self.result(reason)
            self.write(result, grid_map)
            complete = result["coverage"] >= 1.0
            self._seq += 1
            await publish_message(
                self.transport,
                keys.monitor_result(),
                RunResult(
                    seq=self._seq,
                    coverage=result["coverage"],
                    complete=complete,
                    finished=reason == "finished",
                    reason=reason,
                    out=str(self.options.out_dir),
                ),
            )
            log.info("run over (%s): coverage %.4f", reason, result["coverage"])
            return 0 if complete else 1
        finally:
            for reg in regs:
                reg.close()

    async def _refresh_starts(self) -> bool:
        """Ask the world who joined where; False when it does not answer (our link is down)."""
        assert self.model is not None
        replies = await query_messages(
            self.transport,
            self.keys.world_info(),
            WorldInfo(seq=0, map_name="", map_source="", shape=(0, 0), mode="", tick=0, robots=()),
            timeout_s=0.5,
            drops=self.drops,
        )
        for reply in replies:
            if isinstance(reply, WorldInfo):
                self.info = reply
                for r, row, col in reply.starts:
                    self.model.add_robot(r, (row, col))
                return True
        return False


def build_parser() -> OneLineParser:
    p = OneLineParser(
        prog="sweepteam monitor", description="the monitor process (model, metrics, verdict)"
    )
    add_bus_flags(p)
    p.add_argument("--out", type=Path, default=Path("out/run"), help="where the result files go")
    p.add_argument("--map", default=None, help="the map (default: the one the world names)")
    p.add_argument(
        "--timeout", type=float, default=0.0, help="give up after this many seconds (0: never)"
    )
    p.add_argument("--robots", type=int, default=0, help="wait until this many robots have joined")
    p.add_argument(
        "--join-timeout", type=float, default=60.0, help="longest wait for the world (s)"
    )
    p.add_argument("--seed", type=int, default=None, help="recorded in result.json")
    p.add_argument("--placement", default=None, help="recorded in result.json")
    p.add_argument("--strategy", default="paper", help="recorded in result.json")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.timeout < 0 or args.robots < 0:
        print(
            "sweepteam monitor: error: --timeout and --robots must not be negative", file=sys.stderr
        )
        return EXIT_BAD_INPUT
    try:
        check_out_dir(args.out)
    except NodeError as err:
        print(f"sweepteam monitor: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    extra = {"seed": args.seed, "placement": args.placement, "strategy": args.strategy}
    options = MonitorOptions(
        out_dir=args.out,
        map_spec=args.map,
        timeout_s=args.timeout,
        expected_robots=args.robots,
        join_timeout_s=args.join_timeout,
        progress=False if args.quiet else None,
        extra=extra,
    )

    async def body(transport: Transport, keys: KeySpace, stop: asyncio.Event) -> int:
        try:
            return await MonitorServer(transport, keys, options).run(stop)
        except MonitorStartError as err:
            raise NodeError(str(err)) from None

    return run_node(args, body, name="sweepteam monitor")


if __name__ == "__main__":
    sys.exit(main())
