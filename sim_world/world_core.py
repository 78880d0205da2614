"""The world's side of the team protocol as a pure state machine: `WorldCore`.

Ground truth (a `World`: the map and every robot's body) behind the world's services, with no
I/O, clock or randomness: messages and a clock value go in (`handle`, `on_alive`, `poll`),
publications come out (`drain_outbox`: `Tick` and `WorldLog`), and `handle` returns a query's
answer. The world process (`sim_world.world_node`) and the in-process scheduler
(`sim_world.scheduler`) run this same code.

- `world/sense` (`SenseRequest`): the 8 neighbours of the robot's cell; a robot's first query
  places its body at its start, once the monitor watches (its liveliness token, id 0).
- `world/move` (`MoveRequest`): one validated move; a retry is answered from memory, never
  applied twice. Free mode moves this way; a lockstep robot asks when a tick did not tell it.
- Lockstep, the clock (paper section 3.1, docs/design.md): once the team has joined, `Tick(t)`
  goes out for the robots taking part, again every `tick_resend_s`, until each one's `Reserve`
  of tick t is in or `tick_timeout_s` has passed (the silent are skipped; after
  `presume_dead_after` such ticks in a row a robot is left out). The world then settles the
  tick by the rule every robot applies to the same reservations (`settle_tick`), applies the
  moves, publishes `Tick(t+1)` with every outcome (`Tick.moved`), then tick t's `WorldLog`.

The clock's phases and their transitions are `WorldPhase` and `TRANSITIONS`.
"""

from __future__ import annotations

import logging
from collections import Counter

from agents.core.grid import Cell, RobotId
from agents.core.priority import settle_tick
from bus.plausibility import (
    DEFAULT_BOUNDS,
    IMPLAUSIBLE,
    UNCONFIRMED_RESULT,
    Bounds,
    ResultGate,
    inc_plausible,
)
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
from sim_world.maps import GridMap
from sim_world.world import World
from sim_world.world_admission import Admission
from sim_world.world_moves_log import MovesLog
from sim_world.world_near import NearExchange
from sim_world.world_options import (
    FREE,
    LOCKSTEP,
    MAX_ROBOT_ID,
    WorldOptions,
    parse_roster,
    roster_of,
)
from sim_world.world_states import TRANSITIONS, WorldPhase

__all__ = [
    "FREE",
    "LOCKSTEP",
    "MAX_LOCKSTEP_TEAM",
    "MAX_REASON",
    "MAX_ROBOT_ID",
    "TRANSITIONS",
    "WorldCore",
    "WorldOptions",
    "WorldPhase",
    "parse_roster",
    "roster_of",
]

log = logging.getLogger("sweepteam.world")

# Every Tick carries the outcome of each robot's move (at most ~260 bytes, reasons cut to
# MAX_REASON characters): this many fit within the codec's 64 KiB cap.
MAX_LOCKSTEP_TEAM = 200
MAX_REASON = 64
JOIN_POLL_S = 0.01  # while the team joins, the clock looks at it this often
IDLE_POLL_S = 0.05  # with nobody to tick for, the clock looks again this often
SOLO_START_S = 1.0  # no team size given: start this long after the wait began, once one joined
REPORT_EVERY_S = 5.0  # "waiting for robots" at most this often


class WorldCore:
    """The world of one run: `handle(msg, now)`, `on_alive`, `poll(now)`, `drain_outbox()`."""

    def __init__(
        self,
        grid_map: GridMap,
        options: WorldOptions,
        *,
        inc: int,
        now: float,
        wall_offset_s: float | None = None,
        bounds: Bounds = DEFAULT_BOUNDS,
    ) -> None:
        self.grid_map = grid_map
        self.wall_offset_s = wall_offset_s  # `now` + this = the wall clock (None: unknown)
        self.bounds = bounds
        self.options = options
        self.lockstep = options.mode == LOCKSTEP
        self.world = World(grid_map.free, {}, lockstep=self.lockstep)
        near = self.lockstep and options.exchange == "near"  # the near exchange's hook
        self.near = NearExchange(options.zone_cells) if near else None
        self.dropped: Counter[str] = Counter()  # requests refused and messages not believed
        # the roster, and the session that placed each robot (only it may move the robot)
        self.admission = Admission(roster_of(options), self.dropped)
        self.inc = inc  # a restarted world's ticks are told apart by it
        self.phase = WorldPhase.JOINING if self.lockstep else WorldPhase.FREE
        self.tick = 0
        self.starts: dict[RobotId, Cell] = {}
        self.dead: set[RobotId] = set()
        self.ticks_per_s = 0.0
        self._seq = 0
        self._outbox: list[Message] = []
        # the answered-request memory: robot -> (inc, seq, our reply) of its last move
        self._last_reply: dict[RobotId, tuple[int, int, MoveReply]] = {}
        self._missed: dict[RobotId, int] = {}  # lockstep: ticks missed in a row
        # this tick's reservations, who we still wait for, the outcomes for the next Tick
        self._proposals: dict[RobotId, Reserve] = {}
        self._waiting: set[RobotId] = set()
        self._moved: dict[RobotId, MoveReply] = {}
        self.moves_log = MovesLog()  # this tick's moves, and the logs kept for `logreq`
        # the clock (all in the `now` values passed in)
        self._created = self._join_started = self._last_join = self._last_report = now
        self._clock_start = now
        self._clock_started = False
        self._first_tick = 0
        self._tick_msg: Tick | None = None
        self._tick_deadline = self._resend_at = 0.0
        self._due = now if self.lockstep else now + options.log_period_s
        self._monitor_seen = False  # latched: a monitor's liveliness token appeared once
        self._monitor_wait_reported = False
        self._told_ticks: dict[RobotId, int] = {}  # a restarted world: the robots' last ticks
        # a RunResult stops the clock once the monitor that sent it is gone (not a forgery)
        self._result_gate: ResultGate[RunResult] = ResultGate()

    # -- the interface --------------------------------------------------------------------------

    def handle(self, msg: Message, now: float, querier: str | None = None) -> Message | None:
        """Take one message in; a query's answer (None: no answer, or not a query). `querier`
        names the session asking a query (None: it cannot be told, as in one process)."""
        if isinstance(msg, Reserve | MoveRequest | SenseRequest) and not self._plausible(msg, now):
            if isinstance(msg, MoveRequest):
                return self._refusal(msg, "implausible incarnation")
            if isinstance(msg, SenseRequest):
                return self._sense_error(msg, "implausible incarnation")
            return None
        if isinstance(msg, Reserve):
            self._on_reserve(msg, now)
        elif isinstance(msg, MoveRequest):
            return self._on_move(msg, now, querier)
        elif isinstance(msg, SenseRequest):
            return self._on_sense(msg, now, querier)
        elif isinstance(msg, LogRequest):
            return self.moves_log.find(msg.tick)
        elif isinstance(msg, RunResult):
            self._take_result(self._result_gate.on_result(msg, now))
        return None

    def on_alive(self, robot: RobotId, alive: bool, now: float, zid: str | None = None) -> None:
        """A liveliness token appeared or vanished (robot id 0 is the monitor's); `zid`, the
        session that held it: when the session that placed a robot is gone, another may."""
        if not alive and zid is not None:
            self.admission.session_gone(robot, zid)
        if robot == WORLD_ID:
            if alive and not self._monitor_seen:
                self._monitor_seen = True
                log.info("the monitor is watching: robots may join")
            self._take_result(self._result_gate.on_monitor(zid or "", alive, now))
            return
        log.info("liveliness: robot %d %s", robot, "alive" if alive else "gone")
        if alive:
            self.dead.discard(robot)
        else:
            self.dead.add(robot)
            self._waiting.discard(robot)
            self._maybe_close_tick(now)

    def poll(self, now: float) -> None:
        """Advance on the clock alone: start the clock, re-send a Tick, skip the silent."""
        if self.phase is WorldPhase.JOINING:
            self._poll_joining(now)
        elif self.phase is WorldPhase.TICKING:
            if now >= self._tick_deadline:
                self._skip_silent()
                self._close_tick(now)
            elif now >= self._resend_at and self._tick_msg is not None:
                self._outbox.append(self._tick_msg)
                self._resend_at = now + self.options.tick_resend_s
        elif self.phase is WorldPhase.IDLE:
            if now >= self._due:
                self._start_tick(now)
        elif self.phase is WorldPhase.FREE and now >= self._due:
            self.tick += 1
            self._outbox.append(self._log_entry(now))
            self._due = now + self.options.log_period_s

    def next_deadline(self) -> float | None:
        """When `poll` has something to do next (None: only a message can change anything)."""
        if self.phase is WorldPhase.TICKING:
            return min(self._resend_at, self._tick_deadline)
        return None if self.phase is WorldPhase.DONE else self._due

    def drain_outbox(self) -> list[Message]:
        """What to publish, in order: `Tick` on world/tick, `WorldLog` on world/log."""
        out, self._outbox = self._outbox, []
        return out

    def close(self) -> None:
        """The process stops: so does the clock."""
        self._finish()

    def participants(self) -> tuple[RobotId, ...]:
        return tuple(sorted(r for r in self.world.positions if r not in self.dead))

    def info(self) -> WorldInfo:
        """What the world is (`world/info`), never the map itself."""
        return WorldInfo(
            seq=self._next_seq(),
            map_name=self.grid_map.name,
            map_source=self.grid_map.source,
            shape=self.world.shape,
            mode=self.options.mode,
            tick=self.tick,
            robots=tuple(sorted(self.world.positions)),
            expected_robots=self.options.team_size,
            starts=tuple((r, c[0], c[1]) for r, c in sorted(self.starts.items())),
        )

    # -- phases ---------------------------------------------------------------------------------

    def _enter(self, phase: WorldPhase) -> None:
        if phase not in TRANSITIONS[self.phase]:
            raise AssertionError(f"world clock: no transition {self.phase} -> {phase}")
        self.phase = phase

    def _take_result(self, result: RunResult | None) -> None:
        """The run's result, once believed (`ResultGate`: the monitor left after it), ends it."""
        if self._result_gate.unconfirmed:
            self.dropped[UNCONFIRMED_RESULT] = self._result_gate.unconfirmed
        if result is not None:
            self._finish()

    def _finish(self) -> None:
        if self.phase is not WorldPhase.DONE:
            self._enter(WorldPhase.DONE)
            self._waiting.clear()

    def _poll_joining(self, now: float) -> None:
        joined, expected = len(self.world.positions), self.options.team_size
        start = False
        if expected and joined >= expected:
            start = True
        elif expected and joined and now - self._last_join > self.options.quiet_start_s:
            log.warning(
                "starting with %d of %d robots (no one joined for %.0f s)",
                joined,
                expected,
                self.options.quiet_start_s,
            )
            start = True
        elif not expected and joined and now - self._join_started > SOLO_START_S:
            start = True
        elif now - self._join_started > self.options.join_timeout_s:
            log.warning(
                "starting with %d robots: join wait of %.0f s is over",
                joined,
                self.options.join_timeout_s,
            )
            start = joined > 0
            self._join_started = now  # nobody: wait (and report) again
        if start:
            self._clock_started = True
            self._clock_start = now
            self._first_tick = self.tick
            self._start_tick(now)
            return
        if now - self._last_report > REPORT_EVERY_S:
            self._last_report = now
            log.info("waiting for robots: %d of %s joined", joined, expected or "?")
        self._due = now + JOIN_POLL_S

    def _start_tick(self, now: float, last_log: WorldLog | None = None) -> None:
        """Publish Tick(tick) for the robots taking part, then `last_log`: the robots are on
        their way before the monitor's log goes out."""
        if self.options.max_ticks and self.tick >= self.options.max_ticks:
            self._outbox.extend([last_log] if last_log else [])
            self._finish()
            return
        robots = self.participants()
        if not robots:  # nobody to tick for: look again later, do not spin
            self._outbox.extend([last_log] if last_log else [])
            self._enter(WorldPhase.IDLE)
            self._due = now + IDLE_POLL_S
            return
        self._enter(WorldPhase.TICKING)
        self._waiting = set(robots)
        if self.near is not None:  # what the robots just placed sense: for everyone
            placed = self.near.placed(
                robots, self._moved, self.world, self.tick - 1, self._next_seq
            )
            self._moved.update(placed)
        self._tick_msg = Tick(
            robot=WORLD_ID,
            seq=self._next_seq(),
            inc=self.inc,
            tick=self.tick,
            robots=robots,
            moved=tuple(reply for _, reply in sorted(self._moved.items())),
            **(
                {"team": self.near.team(robots, self.world.positions), "zone": self.near.zone_cells}
                if self.near is not None
                else {}
            ),
        )
        self._moved = {}
        self._outbox.append(self._tick_msg)
        self._outbox.extend([last_log] if last_log else [])
        self._tick_deadline = now + self.options.tick_timeout_s
        self._resend_at = now + self.options.tick_resend_s

    def _maybe_close_tick(self, now: float) -> None:
        if self.phase is WorldPhase.TICKING and not self._waiting:
            self._close_tick(now)

    def _skip_silent(self) -> None:
        """The tick's deadline: the silent are skipped; an application heartbeat is missed."""
        log.warning("tick %d: skipping silent robots %s", self.tick, sorted(self._waiting))
        for robot in self._waiting:
            self._missed[robot] = self._missed.get(robot, 0) + 1
            if self._missed[robot] >= self.options.presume_dead_after:
                log.warning("robot %d missed %d ticks: presumed dead", robot, self._missed[robot])
                self.dead.add(robot)
        self._waiting.clear()

    def _close_tick(self, now: float) -> None:
        self._settle_tick()
        last_log = self._log_entry(now)
        self.world.end_tick()
        self.tick += 1
        elapsed = now - self._clock_start
        self.ticks_per_s = (self.tick - self._first_tick) / elapsed if elapsed > 0 else 0.0
        self._start_tick(now, last_log)

    # -- sensing and placing --------------------------------------------------------------------

    def _plausible(self, msg: Reserve | MoveRequest | SenseRequest, now: float) -> bool:
        """An incarnation not from the future (docs/security.md); else counted, not believed."""
        wall = None if self.wall_offset_s is None else (now + self.wall_offset_s) * 1000.0
        if inc_plausible(msg.inc, wall, self.bounds):
            return True
        self.dropped[IMPLAUSIBLE] += 1
        return False

    def _continue_clock(self, robot: RobotId, tick: int) -> None:
        """A restarted world continues the team's clock from the last tick the robots saw:
        the highest within `tick_slack` of their median, so one liar cannot move it."""
        if tick < 0:
            return
        self._told_ticks[robot] = tick
        told = sorted(self._told_ticks.values())
        median = told[len(told) // 2]
        self.tick = max(t for t in told if t <= median + self.bounds.tick_slack) + 1

    def _bind(self, robot: RobotId, querier: str | None) -> None:
        if robot in self.world.positions:
            self.admission.bind(robot, querier)

    def _on_sense(
        self, msg: SenseRequest, now: float, querier: str | None = None
    ) -> SenseReply | None:
        if not self.admission.enrolled(msg.robot):
            return self._sense_error(msg, f"robot {msg.robot} is not on the world's roster")
        # another session than the placing one is told what surrounds the robot, and nothing
        # it says counts: it neither revives a robot presumed dead nor moves the clock
        its_own = self.admission.may_speak_for(msg.robot, querier)
        if not self._clock_started and its_own:
            self._continue_clock(msg.robot, msg.tick)
        placed = msg.robot in self.world.positions
        if not placed and not self._monitor_ready(now):
            return None  # no answer yet: the robot asks again (a bounded, reported wait)
        error = "" if placed else self._place(msg, now)
        if error:
            return self._sense_error(msg, error)
        if its_own:
            self._bind(msg.robot, querier)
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

    def _sense_error(self, msg: SenseRequest, error: str) -> SenseReply:
        return SenseReply(
            robot=msg.robot,
            seq=self._next_seq(),
            cell=msg.start or (0, 0),
            obstacles=(),
            shape=self.world.shape,
            tick=self.tick,
            error=error,
        )

    def _place(self, msg: SenseRequest, now: float) -> str:
        """Put a joining robot's body at its start; why not, in one line ("" when placed)."""
        if msg.start is None:
            return f"robot {msg.robot} is unknown to the world and gave no start cell"
        if self.lockstep and len(self.world.positions) >= MAX_LOCKSTEP_TEAM:
            return f"a lockstep world takes at most {MAX_LOCKSTEP_TEAM} robots"
        try:
            self.world.place(msg.robot, msg.start)
        except ValueError as err:
            return str(err)
        self.starts.setdefault(msg.robot, msg.start)
        log.info("robot %d joined at %s", msg.robot, msg.start)
        self._last_join = now
        return ""

    def _monitor_ready(self, now: float) -> bool:
        """May robots be placed? Once a monitor watches, or its wait is over (both latch)."""
        if self._monitor_seen:
            return True
        wait_s = self.options.monitor_wait_s
        if wait_s > 0 and now - self._created <= wait_s:
            if not self._monitor_wait_reported:
                self._monitor_wait_reported = True
                log.warning("a robot asks to join: waiting for the monitor (up to %.0f s)", wait_s)
            return False
        if wait_s > 0:
            log.warning("no monitor after %.0f s: placing robots anyway", wait_s)
        self._monitor_seen = True
        return True

    # -- moving ---------------------------------------------------------------------------------

    def _on_move(self, msg: MoveRequest, now: float, querier: str | None = None) -> MoveReply:
        if msg.robot not in self.world.positions and not self.admission.enrolled(msg.robot):
            return self._refusal(msg, "not on the world's roster")
        if not self.admission.same_session(msg.robot, querier):
            return self._refusal(msg, f"robot {msg.robot} was placed by another session")
        cached = self._answered(msg.robot, msg.inc, msg.seq, msg.tick)
        if cached is not None:
            return cached  # a retried request: same answer, applied once
        granted, reason = self._apply(msg)
        self._bind(msg.robot, querier)
        reply = self._reply(msg, granted=granted, reason=reason)
        if self.lockstep:
            self._waiting.discard(msg.robot)
            self._maybe_close_tick(now)
        return reply

    def _refusal(self, msg: MoveRequest, reason: str) -> MoveReply:
        """A move the world does not even consider: answered, not applied, not remembered."""
        return MoveReply(
            robot=msg.robot,
            seq=self._next_seq(),
            tick=msg.tick,
            granted=False,
            cell=self.world.positions.get(msg.robot, msg.src),
            reason=reason[:MAX_REASON],
        )

    def _on_reserve(self, msg: Reserve, now: float) -> None:
        """Lockstep: a robot's proposal for this tick (a copy of one we have is dropped)."""
        if msg.tick == self.tick and msg.robot in self._waiting:
            self._proposals[msg.robot] = msg
            self._waiting.discard(msg.robot)
            self._maybe_close_tick(now)

    def _answered(self, robot: RobotId, inc: int, seq: int, tick: int) -> MoveReply | None:
        """Our last reply to `robot` if it answers this move already: the same request again
        (`inc`, `seq`), or in lockstep any move of that robot's in a tick we settled it for."""
        cached = self._last_reply.get(robot)
        if cached is None or cached[0] != inc:
            return None
        if cached[1] == seq or (self.lockstep and cached[2].tick == tick):
            return cached[2]
        return None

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
        if self.near is not None:
            granted = self.near.settle(positions, proposals)
        else:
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

    def _apply(self, msg: MoveRequest) -> tuple[bool, str]:
        """Check and make one move: (granted, why not)."""
        if msg.robot not in self.world.positions:  # world restarted: take the robot's word
            try:
                self.world.place(msg.robot, msg.src)
                self.starts.setdefault(msg.robot, msg.src)
            except ValueError as err:
                return False, f"unknown robot: {err}"
        if self.lockstep and msg.tick != self.tick:
            return False, f"stale tick {msg.tick} (now {self.tick})"
        if self.lockstep and msg.robot in self.dead:
            return False, "presumed dead: rejoin first"
        self._missed.pop(msg.robot, None)
        src = self.world.positions[msg.robot]
        outcome = self.world.move(msg.robot, msg.dst)
        if msg.dst is not None and msg.dst != src:
            self.moves_log.record(msg.robot, src, msg.dst, outcome.granted, outcome.reason)
            if not outcome.granted:
                log.warning(
                    "refused move of robot %d %s -> %s: %s", msg.robot, src, msg.dst, outcome.reason
                )
        return outcome.granted, outcome.reason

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

    # -- the log --------------------------------------------------------------------------------

    def _log_entry(self, now: float) -> WorldLog:
        """This tick's moves (applied and refused) and the positions after them."""
        return self.moves_log.close(
            seq=self._next_seq(),
            inc=self.inc,
            tick=self.tick,
            refusals=self.world.collisions,
            positions=self.world.positions,
            elapsed_s=round(now - self._clock_start, 6),
        )

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq
