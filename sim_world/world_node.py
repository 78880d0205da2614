"""The world process: ground truth served over Zenoh (DESIGN.md sections 1 and 4).

Serves `world/sense` (the 8 neighbours of the asking robot's cell; the first query of a robot
places its body at its start) and `world/move` (validated moves, every refusal counted), and
`world/info` (what the world is, never the map itself). In lockstep mode it is the clock: it
publishes `Tick(t)` for the robots taking part and waits for each one's `Reserve` of tick t (or
for the tick deadline: a silent robot is skipped, not waited for forever). Then it settles the
tick by the rule every robot applies to the same reservations (`agents.core.priority.settle_tick`:
lowest id first), applies those moves, each validated as any move is, and publishes `Tick(t+1)`,
which carries the outcome of every robot's move of tick t, and only then tick t's `WorldLog` (the
monitor's, off the robots' critical path). In free mode moves are queries, applied and answered
as they come; lockstep moves may be queries too (a robot that lost track of a tick asks).
"""

from __future__ import annotations

import asyncio
import logging
import sys
import time
from collections import deque
from dataclasses import dataclass

from agents.core.grid import Cell, RobotId
from agents.core.priority import settle_tick
from bus.codec import DropCounter
from bus.keys import KeySpace
from bus.process import EXIT_BAD_INPUT, OneLineParser, add_bus_flags, run_node
from bus.schemas import (
    WORLD_ID,
    LogRequest,
    Message,
    MoveReply,
    MoveRequest,
    Reserve,
    RunResult,
    SenseReply,
    SenseRequest,
    Tick,
    WorldInfo,
    WorldLog,
)
from bus.transport import Transport, publish_message, serve_messages, subscribe_messages
from sim_world.maps import GridMap, MapError, load_map
from sim_world.world import World

log = logging.getLogger("sweepteam.world")

LOCKSTEP, FREE = "lockstep", "free"
LOG_HISTORY = 4096  # ticks of `worldlog` kept for a monitor that missed some


# Every Tick carries the outcome of each robot's move (at most ~260 bytes, reasons cut to
# MAX_REASON characters): this many fit within the codec's 64 KiB cap.
MAX_LOCKSTEP_TEAM = 200
MAX_REASON = 64


@dataclass(frozen=True, slots=True, kw_only=True)
class WorldOptions:
    mode: str = LOCKSTEP
    expected_robots: int = 0  # lockstep: wait for this many robots before tick 0 (0: first + 1 s)
    join_timeout_s: float = 60.0  # ... but not longer than this
    tick_timeout_s: float = 2.0  # a robot silent this long in a tick is skipped for the tick
    tick_resend_s: float = 0.25  # re-publish the current Tick this often while waiting
    log_period_s: float = 0.1  # free mode: WorldLog cadence
    max_ticks: int = 0  # 0: no limit
    presume_dead_after: int = 2  # lockstep: ticks missed in a row before a robot is left out
    quiet_start_s: float = 3.0  # lockstep: start without the missing robots after this quiet
    # Robots are placed only once the monitor is watching (its liveliness token, id 0), so that it
    # sees every move from the first; after this long without a monitor they are placed anyway.
    monitor_wait_s: float = 60.0  # 0: do not wait for a monitor


class WorldServer:
    """The world process's logic around a `World`, over any `Transport`."""

    def __init__(
        self, transport: Transport, keys: KeySpace, grid_map: GridMap, options: WorldOptions
    ) -> None:
        self.transport = transport
        self.keys = keys
        self.grid_map = grid_map
        self.options = options
        self.world = World(grid_map.free, {}, lockstep=options.mode == LOCKSTEP)
        self.drops = DropCounter("world")
        self.starts: dict[RobotId, Cell] = {}
        self.dead: set[RobotId] = set()
        self.tick = 0
        self._waiting: set[RobotId] = set()
        self._tick_done = asyncio.Event()
        self._joined = asyncio.Event()
        self._last_reply: dict[RobotId, tuple[int, int, MoveReply]] = {}
        self._proposals: dict[RobotId, Reserve] = {}  # lockstep: this tick's reservations
        self._moved: dict[RobotId, MoveReply] = {}  # lockstep: this tick's, for the next Tick
        self._moves: list[tuple[int, int, int, int, int]] = []
        self._logged: deque[WorldLog] = deque(maxlen=LOG_HISTORY)  # for `logreq` (gaps)
        self._refused: list[tuple[int, int, int, int, int]] = []
        self._reasons: list[str] = []
        self._seq = 0
        self.inc = time.time_ns() // 1_000_000  # a restarted world's ticks are told apart
        self._missed: dict[RobotId, int] = {}
        self._clock_running = False
        self._last_join = time.monotonic()
        self.finished = asyncio.Event()
        self.ticks_per_s = 0.0
        self._clock_start = time.monotonic()
        self._started = time.monotonic()
        self._monitor_seen = False  # latched: a monitor's liveliness token appeared once
        self._monitor_wait_reported = False

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    # -- queries --------------------------------------------------------------------------

    def on_sense(self, _key: str, msg: Message) -> Message | None:
        if not isinstance(msg, SenseRequest):
            self.drops.count("wrong_message", f"{msg.TAG} on world/sense")
            return None
        error = ""
        if not self._clock_running and msg.tick >= self.tick:
            self.tick = msg.tick + 1  # a restarted world continues the team's clock
        if msg.robot not in self.world.positions and not self._monitor_ready():
            return None  # no answer yet: the robot asks again (a bounded, reported wait)
        if msg.robot not in self.world.positions:
            if msg.start is None:
                error = f"robot {msg.robot} is unknown to the world and gave no start cell"
            elif self.options.mode == LOCKSTEP and len(self.world.positions) >= MAX_LOCKSTEP_TEAM:
                error = f"a lockstep world takes at most {MAX_LOCKSTEP_TEAM} robots"
            else:
                try:
                    self.world.place(msg.robot, msg.start)
                except ValueError as err:
                    error = str(err)
                else:
                    self.starts.setdefault(msg.robot, msg.start)
                    log.info("robot %d joined at %s", msg.robot, msg.start)
                    self._last_join = time.monotonic()
                    self._joined.set()
        if error:
            return SenseReply(
                robot=msg.robot,
                seq=self._next_seq(),
                cell=msg.start or (0, 0),
                obstacles=(),
                shape=self.world.shape,
                tick=self.tick,
                error=error,
            )
        if msg.robot in self.dead:
            log.info("robot %d is back", msg.robot)
        self.dead.discard(msg.robot)
        self._missed.pop(msg.robot, None)
        cell, obstacles, occupied = self.world.sense(msg.robot)
        return SenseReply(
            robot=msg.robot,
            seq=self._next_seq(),
            cell=cell,
            obstacles=obstacles,
            occupied=occupied,
            shape=self.world.shape,
            tick=self.tick,
        )

    def on_move(self, _key: str, msg: Message) -> Message | None:
        if not isinstance(msg, MoveRequest):
            self.drops.count("wrong_message", f"{msg.TAG} on world/move")
            return None
        cached = self._answered(msg.robot, msg.inc, msg.seq, msg.tick)
        if cached is not None:
            return cached  # a retried request: same answer, applied once
        granted, reason = self._apply(msg)
        reply = self._reply(msg, granted=granted, reason=reason)
        if self.options.mode == LOCKSTEP:
            self._waiting.discard(msg.robot)
            if not self._waiting:
                self._tick_done.set()
        return reply

    def _apply(self, msg: MoveRequest) -> tuple[bool, str]:
        """Check and make one move: (granted, why not)."""
        if msg.robot not in self.world.positions:  # world restarted: take the robot's word
            try:
                self.world.place(msg.robot, msg.src)
                self.starts.setdefault(msg.robot, msg.src)
            except ValueError as err:
                return False, f"unknown robot: {err}"
        if self.options.mode == LOCKSTEP and msg.tick != self.tick:
            return False, f"stale tick {msg.tick} (now {self.tick})"
        if self.options.mode == LOCKSTEP and msg.robot in self.dead:
            return False, "presumed dead: rejoin first"
        self._missed.pop(msg.robot, None)
        src = self.world.positions[msg.robot]
        outcome = self.world.move(msg.robot, msg.dst)
        if msg.dst is not None and msg.dst != src:
            entry = (msg.robot, src[0], src[1], msg.dst[0], msg.dst[1])
            if outcome.granted:
                self._moves.append(entry)
            else:
                self._refused.append(entry)
                self._reasons.append(outcome.reason)
                log.warning(
                    "refused move of robot %d %s -> %s: %s", msg.robot, src, msg.dst, outcome.reason
                )
        return outcome.granted, outcome.reason

    def _answered(self, robot: RobotId, inc: int, seq: int, tick: int) -> MoveReply | None:
        """Our last reply to `robot` if it answers this move already: the same request again
        (`inc`, `seq`), or in lockstep any move of that robot's in a tick we settled it for."""
        cached = self._last_reply.get(robot)
        if cached is None or cached[0] != inc:
            return None
        if cached[1] == seq or (self.options.mode == LOCKSTEP and cached[2].tick == tick):
            return cached[2]
        return None

    def on_reserve(self, _key: str, msg: Message) -> None:
        """Lockstep: a robot's proposal for this tick (a copy of one we have is dropped)."""
        if isinstance(msg, Reserve) and msg.tick == self.tick and msg.robot in self._waiting:
            self._proposals[msg.robot] = msg
            self._waiting.discard(msg.robot)
            if not self._waiting:
                self._tick_done.set()

    def _settle_tick(self) -> None:
        """Apply the tick's moves as the robots settle them: the same rule on the same
        reservations (robots that were silent stand where they are). Each outcome is sensed once
        every move is made, so what a robot senses does not depend on the order they were made
        in. A robot whose move of this tick was already asked for by query keeps that answer."""
        proposals = {
            r: res
            for r, res in self._proposals.items()
            if self._answered(r, res.inc, res.seq, res.tick) is None
        }
        self._proposals = {}
        positions = {r: res.cell for r, res in proposals.items()}
        positions.update(self.world.positions)  # where they are, not where they say
        _, granted = settle_tick(positions, proposals)
        moves = [
            MoveRequest(
                robot=robot,
                seq=res.seq,
                inc=res.inc,
                tick=res.tick,
                src=res.cell,
                dst=granted.get(robot),
            )
            for robot, res in sorted(proposals.items())
        ]
        verdicts = [self._apply(move) for move in moves]
        for move, (ok, reason) in zip(moves, verdicts, strict=True):
            self._moved[move.robot] = self._reply(move, granted=ok, reason=reason)

    def _reply(self, msg: MoveRequest, *, granted: bool, reason: str) -> MoveReply:
        cell, obstacles, occupied = (
            self.world.sense(msg.robot) if msg.robot in self.world.positions else (msg.src, (), ())
        )
        reply = MoveReply(
            robot=msg.robot,
            seq=self._next_seq(),
            tick=msg.tick,
            granted=granted,
            cell=cell,
            reason=reason[:MAX_REASON],
            obstacles=obstacles,
            occupied=occupied,
        )
        self._last_reply[msg.robot] = (msg.inc, msg.seq, reply)
        return reply

    def on_info(self, _key: str, _msg: Message) -> Message | None:
        return self.info()

    def info(self) -> WorldInfo:
        return WorldInfo(
            seq=self._next_seq(),
            map_name=self.grid_map.name,
            map_source=self.grid_map.source,
            shape=self.world.shape,
            mode=self.options.mode,
            tick=self.tick,
            robots=tuple(sorted(self.world.positions)),
            expected_robots=self.options.expected_robots,
            starts=tuple((r, c[0], c[1]) for r, c in sorted(self.starts.items())),
        )

    # -- liveliness and the end of the run ------------------------------------------------

    def _monitor_ready(self) -> bool:
        """May robots be placed? Once a monitor watches, or its wait is over (both latch)."""
        if self._monitor_seen:
            return True
        wait_s = self.options.monitor_wait_s
        if wait_s > 0 and time.monotonic() - self._started <= wait_s:
            if not self._monitor_wait_reported:
                self._monitor_wait_reported = True
                log.warning("a robot asks to join: waiting for the monitor (up to %.0f s)", wait_s)
            return False
        if wait_s > 0:
            log.warning("no monitor after %.0f s: placing robots anyway", wait_s)
        self._monitor_seen = True
        return True

    def on_alive(self, key: str, alive: bool) -> None:
        parsed = self.keys.parse_alive_key(key)
        if parsed is None:
            return
        robot = parsed[0]
        if robot == WORLD_ID:  # the monitor's token, not a robot's
            if alive and not self._monitor_seen:
                self._monitor_seen = True
                log.info("the monitor is watching: robots may join")
            return
        log.info("liveliness: robot %d %s", robot, "alive" if alive else "gone")
        if alive:
            self.dead.discard(robot)
        else:
            self.dead.add(robot)
            self._waiting.discard(robot)
            if not self._waiting:
                self._tick_done.set()

    def on_result(self, _key: str, msg: Message) -> None:
        if isinstance(msg, RunResult):
            self.finished.set()

    # -- the clock --------------------------------------------------------------------------

    def participants(self) -> tuple[RobotId, ...]:
        return tuple(sorted(r for r in self.world.positions if r not in self.dead))

    async def _wait_for_team(self, stop: asyncio.Event) -> None:
        started = time.monotonic()
        last_report = started
        while not stop.is_set():
            joined = len(self.world.positions)
            expected = self.options.expected_robots
            if expected and joined >= expected:
                return
            if (
                expected
                and joined
                and time.monotonic() - self._last_join > self.options.quiet_start_s
            ):
                log.warning(
                    "starting with %d of %d robots (no one joined for %.0f s)",
                    joined,
                    expected,
                    self.options.quiet_start_s,
                )
                return
            if not expected and joined and time.monotonic() - started > 1.0:
                return
            if time.monotonic() - started > self.options.join_timeout_s:
                log.warning(
                    "starting with %d robots: join wait of %.0f s is over",
                    joined,
                    self.options.join_timeout_s,
                )
                if joined:
                    return
                started = time.monotonic()
            if time.monotonic() - last_report > 5.0:
                last_report = time.monotonic()
                log.info("waiting for robots: %d of %s joined", joined, expected or "?")
            await asyncio.sleep(0.01)

    async def run_lockstep(self, stop: asyncio.Event) -> None:
        await self._wait_for_team(stop)
        self._clock_running = True
        t0 = self._clock_start = time.monotonic()
        first_tick = self.tick
        done_log: WorldLog | None = None  # the last tick's log goes out after the next tick
        while not stop.is_set() and not self.finished.is_set():
            if self.options.max_ticks and self.tick >= self.options.max_ticks:
                break
            robots = self.participants()
            if not robots:  # nobody to tick for (all dead, or our link is down): do not spin
                if done_log is not None:
                    await publish_message(self.transport, self.keys.world_log(), done_log)
                    done_log = None
                await asyncio.sleep(0.05)
                continue
            self._waiting = set(robots)
            self._tick_done.clear()
            tick_msg = Tick(
                robot=WORLD_ID,
                seq=self._next_seq(),
                inc=self.inc,
                tick=self.tick,
                robots=robots,
                moved=tuple(reply for _, reply in sorted(self._moved.items())),
            )
            self._moved = {}
            await publish_message(self.transport, self.keys.world_tick(), tick_msg)
            if done_log is not None:  # the robots are on their way: now the monitor's log
                await publish_message(self.transport, self.keys.world_log(), done_log)
                done_log = None
            deadline = time.monotonic() + self.options.tick_timeout_s
            while self._waiting and not stop.is_set():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    log.warning(
                        "tick %d: skipping silent robots %s", self.tick, sorted(self._waiting)
                    )
                    for robot in self._waiting:  # an application heartbeat: moves are expected
                        self._missed[robot] = self._missed.get(robot, 0) + 1
                        if self._missed[robot] >= self.options.presume_dead_after:
                            log.warning(
                                "robot %d missed %d ticks: presumed dead",
                                robot,
                                self._missed[robot],
                            )
                            self.dead.add(robot)
                    break
                try:
                    await asyncio.wait_for(
                        self._tick_done.wait(), min(remaining, self.options.tick_resend_s)
                    )
                except TimeoutError:
                    await publish_message(self.transport, self.keys.world_tick(), tick_msg)
            self._settle_tick()
            done_log = self._log_entry()
            self.world.end_tick()
            self.tick += 1
            elapsed = time.monotonic() - t0
            self.ticks_per_s = (self.tick - first_tick) / elapsed if elapsed > 0 else 0.0
        if done_log is not None:
            await publish_message(self.transport, self.keys.world_log(), done_log)

    async def run_free(self, stop: asyncio.Event) -> None:
        while not stop.is_set() and not self.finished.is_set():
            await asyncio.sleep(self.options.log_period_s)
            self.tick += 1
            await self._publish_log()

    async def _publish_log(self) -> None:
        await publish_message(self.transport, self.keys.world_log(), self._log_entry())

    def _log_entry(self) -> WorldLog:
        """This tick's moves (applied and refused) and the positions after them."""
        entry = WorldLog(
            seq=self._next_seq(),
            inc=self.inc,
            tick=self.tick,
            moves=tuple(self._moves),
            refused=tuple(self._refused),
            reasons=tuple(self._reasons),
            refusals=self.world.collisions,
            positions=tuple((r, c[0], c[1]) for r, c in sorted(self.world.positions.items())),
            elapsed_s=round(time.monotonic() - self._clock_start, 6),
        )
        self._moves, self._refused, self._reasons = [], [], []
        self._logged.append(entry)
        return entry

    def on_log_request(self, _key: str, msg: Message) -> Message | None:
        """A tick's `worldlog` again, for whoever missed it (None: not kept, or not ours)."""
        if not isinstance(msg, LogRequest):
            return None
        return next((e for e in reversed(self._logged) if e.tick == msg.tick), None)

    async def run(self, stop: asyncio.Event) -> None:
        keys, drops = self.keys, self.drops
        regs = [
            serve_messages(self.transport, keys.world_sense(), self.on_sense, drops=drops),
            serve_messages(self.transport, keys.world_move(), self.on_move, drops=drops),
            serve_messages(self.transport, keys.world_info(), self.on_info, drops=drops),
            serve_messages(self.transport, keys.world_log(), self.on_log_request, drops=drops),
            self.transport.watch_liveliness(keys.all_alive(), self.on_alive),
            subscribe_messages(self.transport, keys.monitor_result(), self.on_result, drops=drops),
        ]
        if self.options.mode == LOCKSTEP:
            regs.append(
                subscribe_messages(
                    self.transport,
                    keys.all_of_kind("reserve"),
                    self.on_reserve,
                    drops=drops,
                    keys=keys,
                )
            )
        try:
            if self.options.mode == LOCKSTEP:
                await self.run_lockstep(stop)
            else:
                await self.run_free(stop)
            # the run is over (or we were told to stop): keep answering until stopped
            await stop.wait()
        finally:
            for reg in regs:
                reg.close()


def build_parser() -> OneLineParser:
    p = OneLineParser(prog="sweepteam world", description="the world process (ground truth)")
    add_bus_flags(p)
    p.add_argument("--map", default="fig6", help="built-in map name or a map file (default fig6)")
    p.add_argument("--mode", choices=(LOCKSTEP, FREE), default=LOCKSTEP)
    p.add_argument(
        "--robots",
        type=int,
        default=0,
        help="lockstep: wait for this many robots before tick 0 (default: 1 s after the first)",
    )
    p.add_argument("--join-timeout", type=float, default=60.0, help="longest wait for the team (s)")
    p.add_argument(
        "--tick-timeout",
        type=float,
        default=2.0,
        help="skip a robot silent this long in a tick (s)",
    )
    p.add_argument(
        "--max-ticks", type=int, default=0, help="stop the clock after this many ticks (0: never)"
    )
    p.add_argument(
        "--monitor-wait",
        type=float,
        default=60.0,
        help="place robots once a monitor watches; wait at most this long (s; 0: never)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        grid_map = load_map(args.map)
    except MapError as err:
        print(f"sweepteam world: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.robots < 0 or args.tick_timeout <= 0 or args.join_timeout <= 0:
        print(
            "sweepteam world: error: --robots, --tick-timeout and --join-timeout must be positive",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    options = WorldOptions(
        mode=args.mode,
        expected_robots=args.robots,
        join_timeout_s=args.join_timeout,
        tick_timeout_s=args.tick_timeout,
        max_ticks=args.max_ticks,
        monitor_wait_s=max(args.monitor_wait, 0.0),
    )

    async def body(transport: Transport, keys: KeySpace, stop: asyncio.Event) -> int:
        await WorldServer(transport, keys, grid_map, options).run(stop)
        return 0

    return run_node(args, body, name="sweepteam world")


if __name__ == "__main__":
    sys.exit(main())
