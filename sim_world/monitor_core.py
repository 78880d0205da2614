"""The monitor's protocol as a pure state machine: messages and a clock value in, messages out.

`MonitorCore` owns the team's global model (`sim_world.monitor.GlobalModel`) and everything the
monitor decides from it: which robot messages are current (by incarnation), who is alive, who
on the roster never joined (absent, after the join timeout), the gaps in the world's move log
and the logs held while one is filled, the rebuild of a restarted monitor from the robots'
models, the verdict, and `result.json`. It does no I/O and reads no
clock: every call takes `now` (seconds, any monotonic origin). What it wants sent waits in its
outbox as `Publish` (a message to publish), `Ask` (a query; give the replies to `answer`) or
`Note` (a warning for the log).

    core = MonitorCore(options, now, grid_of=load)  # WAITING_INFO; load(info) -> the GridMap
    core.poll(now)                     # timers: asks the world who it is, who joined, ...
    core.answer(ask, replies, now)     # the replies to an `Ask` (none: nobody answered)
    core.handle(msg, now)              # WorldInfo, WorldLog, Pose, GoalClaim, Status
    core.on_alive(robot, zid, alive, now)
    core.on_model(model, now)          # the robots' (covered, obstacle), for a rebuild
    reason = core.poll(now)            # not None: the run is over (see `verdict`)
    result = core.finish(reason, now)  # result.json; a RunResult waits in the outbox

The phases and what moves the core between them are `TRANSITIONS`. The simulator drives the
same core in-process (a WorldInfo pushed in, then the robots' messages), so `sweepteam sim` and
the monitor process build result.json from one model.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Mapping

import numpy as np

from agents.core.grid import Cell, RobotId
from bus.plausibility import (
    DEFAULT_BOUNDS,
    FRESH,
    IMPLAUSIBLE,
    RESYNC,
    STALE,
    Bounds,
    Freshness,
    inc_plausible,
    jump_plausible,
)
from bus.schemas import (
    DONE,
    WORLD_ID,
    GoalClaim,
    LogRequest,
    Message,
    ModelRequest,
    Pose,
    RunResult,
    Status,
    WorldInfo,
    WorldLog,
)
from sim_world.maps import GridMap
from sim_world.monitor import GlobalModel
from sim_world.monitor_events import (
    absent_event,
    alive_event,
    claim_event,
    mode_event,
    move_event,
    rebuilt_event,
    world_restarted_event,
)
from sim_world.monitor_joins import JoinClock, UnnamedHeld, absent_note, roster_of
from sim_world.monitor_options import MonitorOptions, MonitorStartError
from sim_world.monitor_result import run_result
from sim_world.monitor_states import (
    FINISHED,
    FINISHED_VERDICT,
    JOINING,
    NO_LIVE_ROBOT,
    REBUILDING,
    TIMEOUT,
    TRANSITIONS,
    WAITING_INFO,
    WATCHING,
    Ask,
    Note,
    Outgoing,
    Publish,
    Step,
)
from sim_world.monitor_states import INTERRUPTED as INTERRUPTED
from sim_world.monitor_states import (
    Phase as Phase,  # re-exported: the shell and tests read the phases and verdicts here
)

# STALE (bus.plausibility): an earlier incarnation's message (a fenced or restarted sender)
FORGED = "forged"  # a robot message in the world's name, or a world log in a robot's


GridOf = Callable[[WorldInfo], GridMap]


_INFO_PROBE = WorldInfo(seq=0, map_name="", map_source="", shape=(0, 0), mode="", tick=0, robots=())
_ROBOT_MESSAGES = (Pose, GoalClaim, Status)


class MonitorCore:
    """The monitor of one run (see the module docstring for the calls)."""

    def __init__(
        self,
        options: MonitorOptions,
        now: float,
        *,
        grid_of: GridOf,
        wall_offset_s: float | None = None,
        bounds: Bounds = DEFAULT_BOUNDS,
    ) -> None:
        self.options = options
        self.wall_offset_s = wall_offset_s  # `now` + this = the wall clock (None: unknown)
        self.bounds = bounds
        self.freshness = Freshness(bounds)  # the robots' incarnations and seqs
        self.phase = WAITING_INFO
        self._grid_of = grid_of
        self.grid_map: GridMap | None = None
        self.model: GlobalModel | None = None
        self.info: WorldInfo | None = None
        self.events: list[dict] = []
        self.messages: dict[str, int] = {}  # robot messages received, per tag
        self.dropped: Counter[str] = Counter()  # refused here, per reason (STALE, FORGED)
        self.collisions = 0
        self.refusals: dict[str, int] = {}
        self.last_tick = 0
        self.world_elapsed_s = 0.0
        self.alive: dict[RobotId, bool] = {}
        self.refetched_logs = 0
        self.final: dict | None = None  # result.json, once finished
        self.started = now  # the core's clock when it was made
        self.outbox: list[Outgoing] = []  # what to send, ask or log; `drain_outbox` takes it
        self._modes: dict[RobotId, str] = {}
        self._seq = 0
        self._world_inc: int | None = None
        self._all_dead_since: float | None = None
        self._world_answers = True
        self._probing = False  # a WorldInfo query is out
        self._probe_at = now  # the next one, while waiting for the world
        self._refreshed_at: float | None = None
        # a gap in the world's log being filled: the logs that came meanwhile, the tick asked
        # for, and the gap's end (the first tick that came)
        self._held: list[WorldLog] | None = None
        self._refetching: int | None = None
        self._log_asked_at: float | None = None  # when the tick being refetched was first asked
        self._gap_end = 0
        self._log_at = now  # when the last world log was believed
        self._log_high = 0  # the highest tick of a log believed (they may wait, out of order)
        self._stale_logs = 0  # world logs refused as stale since then
        self._unknown = UnnamedHeld(self.dropped)  # messages of robots not named yet
        self._done_since: float | None = None  # every live robot said it is done, since
        self.joins = JoinClock(options.join_timeout_s)  # until when robots may join
        self._now = now  # the clock of the message being handled

    # -- the outside's view -----------------------------------------------------------------

    def drain_outbox(self) -> list[Outgoing]:
        out, self.outbox = self.outbox, []
        return out

    @property
    def filling(self) -> bool:
        """Logs are held: a gap in the world's log is being filled, or the model rebuilt."""
        return self._held is not None

    def model_arrays(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(covered, obstacle), what the monitor serves to a robot that catches up."""
        return None if self.model is None else (self.model.covered, self.model.obstacle)

    def _go(self, step: Step) -> None:
        self.phase = TRANSITIONS[(self.phase, step)]

    def _t(self, now: float) -> float:
        """Seconds since the monitor started (wall time on events, for detection times)."""
        return round(now - self.started, 3)

    # -- what arrives -----------------------------------------------------------------------

    def handle(self, msg: Message, now: float) -> None:
        if self.phase is FINISHED:
            return
        self._now = now
        if isinstance(msg, WorldLog):
            if msg.robot != WORLD_ID:
                self.dropped[FORGED] += 1
            elif self.model is not None:
                self._on_world_log(msg, now)
        elif isinstance(msg, WorldInfo):
            self._on_info(msg, now)
        elif self.model is not None:  # a robot's: counted, and the model takes what it shows
            self.messages[msg.TAG] = self.messages.get(msg.TAG, 0) + 1
            if isinstance(msg, _ROBOT_MESSAGES):
                self._on_robot(msg, now)

    def answer(self, ask: Ask, replies: list[Message], now: float) -> None:
        """The replies to `ask` (empty: nobody answered in time)."""
        if self.phase is FINISHED:
            return
        self._now = now
        if isinstance(ask.msg, WorldInfo):
            self._probing = False
            infos = [r for r in replies if isinstance(r, WorldInfo)]
            if infos:
                self._world_answers = True
                self._on_info(infos[0], now)
                return
            self._world_answers = False
            if self.phase is WAITING_INFO:
                if now - self.started > self.options.world_wait_s:
                    raise MonitorStartError(
                        f"no world answered in {self.options.world_wait_s:.0f} s"
                    )
                self._probe_at = now + self.options.info_retry_s
        elif isinstance(ask.msg, LogRequest) and ask.msg.tick == self._refetching:
            self._on_refetched(ask.msg.tick, replies, now)

    def on_alive(self, robot: RobotId, zid: str, alive: bool, now: float) -> None:
        """A robot's liveliness token appeared or vanished."""
        if robot == WORLD_ID or self.phase is FINISHED:  # a monitor's own token
            return
        self.alive[robot] = alive
        if self.model is not None and robot in self.model.robots:
            self.model.robots[robot].alive = alive
        self.events.append(alive_event(self.last_tick, robot, alive, zid, self._t(now)))

    def on_model(self, model: tuple[np.ndarray, np.ndarray] | None, now: float) -> None:
        """The robots' (covered, obstacle) a restarted monitor asked for; None: nobody had one."""
        if self.phase is not REBUILDING:
            return
        assert self.model is not None and self.info is not None
        if model is not None and model[0].shape == self.model.free.shape:
            self.model.merge_model(*model)
            self.events.append(rebuilt_event(self.info.tick, int(self.model.covered.sum())))
        self._go(Step.MODEL)
        self._release_held(now)
        self.joins.open(now)
        self._check_joins(now)

    def _on_info(self, info: WorldInfo, now: float) -> None:
        if self.phase is WAITING_INFO:
            self._start(info, now)
            return
        assert self.model is not None
        self.info = info
        for r, row, col in info.starts:  # who joined where
            self._know(r, (row, col))

    def _start(self, info: WorldInfo, now: float) -> None:
        grid_map = self._grid_of(info)
        if grid_map.free.shape != tuple(info.shape):
            raise MonitorStartError(
                f"map {grid_map.name} is {grid_map.free.shape}, the world's is {info.shape}"
            )
        self.info, self.grid_map = info, grid_map
        self.model = GlobalModel(grid_map.free, {r: (row, col) for r, row, col in info.starts})
        for robot, alive in self.alive.items():  # tokens seen while we waited for the world
            if robot in self.model.robots:
                self.model.robots[robot].alive = alive
        if info.tick == 0:
            self._go(Step.INFO)
            self.joins.open(now)
            self._check_joins(now)
            return
        # The robots' models miss the ticks after they were read: the world's log fills them
        # in, from about the tick the world told us (a tick early: a model lags one). Logs
        # that arrive meanwhile wait, in tick order, until the model is rebuilt.
        self._go(Step.INFO_MID_RUN)
        self.joins.mid_run = True
        self.model.full_log = False  # the moves before we came are not ours to count
        self.last_tick = max(0, info.tick - 2)
        self._held = []
        self.outbox.append(Ask(ModelRequest(robot=WORLD_ID, seq=0), self.options.model_timeout_s))

    def _wall_ms(self, now: float) -> float | None:
        return None if self.wall_offset_s is None else (now + self.wall_offset_s) * 1000.0

    def _on_robot(self, msg: Pose | GoalClaim | Status, now: float) -> None:
        assert self.model is not None
        if msg.robot <= WORLD_ID:
            self.dropped[FORGED] += 1
            return
        if msg.robot not in self.model.robots:
            self._unknown.hold(msg)
            return
        verdict = self.freshness.check(
            msg.robot, msg.inc, msg.seq, msg.TAG, now, self._wall_ms(now)
        )
        if verdict in (STALE, IMPLAUSIBLE, RESYNC):
            self.dropped[verdict] += 1
        if verdict not in (FRESH, RESYNC):
            return
        rec = self.model.robots.get(msg.robot)
        if isinstance(msg, Pose | Status) and rec is not None and msg.tick > rec.last_pose_tick:
            b = self.bounds
            since = now - rec.last_pose_at
            if rec.last_pose_tick >= 0 and not jump_plausible(
                msg.tick - rec.last_pose_tick, since, b.tick_slack, b.tick_rate
            ):
                self.dropped[IMPLAUSIBLE] += 1
                return
        if verdict == RESYNC and rec is not None:
            rec.inc, rec.last_pose_tick = None, -1  # its marks were a forger's
        self.model.apply(msg)
        if isinstance(msg, Pose) and rec is not None:
            rec.last_pose_at = now
        if isinstance(msg, Pose):
            if self._modes.get(msg.robot) != msg.mode:
                self._modes[msg.robot] = msg.mode
                self.events.append(mode_event(msg.tick, msg.robot, msg.mode))
        elif isinstance(msg, GoalClaim):
            self.events.append(claim_event(msg, self._t(now)))
        elif msg.robot not in self.alive:
            self.alive[msg.robot] = True

    # -- the world's log --------------------------------------------------------------------

    def _on_world_log(self, msg: WorldLog, now: float, *, believed: bool = False) -> None:
        # believed (or not) when it comes, not when a held one is let go: a long gap filled
        # must not make the logs held meanwhile look like a jump of the world's clock
        if not believed and not self._believe_log(msg, now):
            return
        if self._held is not None:  # a gap is being filled: the events stay in tick order
            self._held.append(msg)
            return
        if self._world_inc in (None, msg.inc) and msg.tick > self.last_tick + 1:
            # we missed some (a router restart, a dropped sample): ask the world for them
            self._world_inc = msg.inc
            self._held = [msg]
            self._gap_end = msg.tick
            self._ask_log(max(self.last_tick + 1, msg.tick - self.options.max_refetch))
            return
        self._apply_world(msg, now)

    def _believe_log(self, msg: WorldLog, now: float) -> bool:
        """Plausibility (docs/security.md): a world's incarnation not from the future, a tick
        not further ahead than the bound allows for the time since the last log. A world we
        keep hearing behind the one we follow, for `resync_s`, is followed again (the newer
        one was forged, or is gone)."""
        b, known = self.bounds, self._world_inc
        if (known is None or msg.inc > known) and not inc_plausible(msg.inc, self._wall_ms(now), b):
            self.dropped[IMPLAUSIBLE] += 1
            return False
        high = max(self.last_tick, self._log_high)
        if msg.tick > high and not jump_plausible(
            msg.tick - high, now - self._log_at, b.tick_slack, b.tick_rate
        ):
            self.dropped[IMPLAUSIBLE] += 1
            return False
        if known is not None and 0 < msg.inc < known:
            self._stale_logs += 1
            if self._stale_logs < b.resync_refusals or now - self._log_at < b.resync_s:
                self.dropped[STALE] += 1  # a world older than the one that restarted
                return False
            self.dropped[RESYNC] += 1
            self._world_inc = msg.inc
            self._log_high = msg.tick
        self._stale_logs = 0
        self._log_at = now
        self._log_high = max(self._log_high, msg.tick)
        return True

    def _ask_log(self, tick: int, first_asked: float | None = None) -> None:
        """One tick of the gap at a time, in order: the events stay in tick order."""
        self._refetching = tick
        self._log_asked_at = first_asked
        self.outbox.append(Ask(LogRequest(seq=tick, tick=tick), self.options.log_timeout_s))

    def _on_refetched(self, tick: int, replies: list[Message], now: float) -> None:
        self._refetching = None
        if self._log_asked_at is None:
            self._log_asked_at = now - self.options.log_timeout_s
        if not replies and now - self._log_asked_at < self.options.log_patience_s:
            self._ask_log(tick, self._log_asked_at)  # no answer at all: lost on the way?
            return
        found = [r for r in replies if isinstance(r, WorldLog) and r.tick == tick]
        if not found or found[0].inc != self._world_inc:
            # the world no longer has it (or is gone): later ones would wait as long, so the
            # gap is given up (else the held logs would open it again)
            self.outbox.append(Note(f"the world's log of ticks {tick}-{self._gap_end - 1} is lost"))
            assert self.model is not None
            self.model.full_log = False
            self.last_tick = max(self.last_tick, self._gap_end - 1)
            self._release_held(now)
            return
        self.refetched_logs += 1
        self._apply_world(found[0], now)
        if tick + 1 < self._gap_end:
            self._ask_log(tick + 1)
        else:
            self._release_held(now)

    def _release_held(self, now: float) -> None:
        """The logs held back while a gap was filled (or the model rebuilt), in order; one of
        them may open the next gap, which holds the rest again."""
        held, self._held = self._held or [], None
        for msg in held:
            self._on_world_log(msg, now, believed=True)

    def _apply_world(self, msg: WorldLog, now: float) -> None:
        assert self.model is not None
        if self._world_inc is not None and msg.inc != self._world_inc and msg.inc > 0:
            # a restarted world: where it found the robots, before this tick's moves (the old
            # world's last tick is lost)
            before = {r: (row, col) for r, row, col in msg.positions}
            for robot, sr, sc, _dr, _dc in msg.moves:
                before[robot] = (sr, sc)
            for cell in before.values():  # the new world placed a body there: it was entered,
                self.model.cover(cell)  # in the old world's ticks whose log died with it
            self.events.append(world_restarted_event(msg.tick, self._t(now), before))
        if msg.inc > 0:
            self._world_inc = msg.inc
        self.joins.world_clock(now, msg.elapsed_s)
        if msg.tick >= self.last_tick:
            self.world_elapsed_s = msg.elapsed_s
        self.last_tick = max(self.last_tick, msg.tick)
        self.collisions = max(self.collisions, msg.refusals)
        log_moves = self.options.log_moves
        for robot, sr, sc, dr, dc in msg.moves:  # the world's word: covered cells, moves
            if log_moves:
                self.events.append(move_event(msg.tick, robot, (sr, sc), (dr, dc), granted=True))
            self._know(robot, (sr, sc))
            self.model.world_move(msg.tick, robot, (sr, sc), (dr, dc))
        if msg.tick >= self.last_tick:  # and where every body is
            for robot, row, col in msg.positions:
                self._know(robot, (row, col))
            self.model.world_positions({r: (row, col) for r, row, col in msg.positions})
        for (robot, sr, sc, dr, dc), reason in zip(msg.refused, msg.reasons, strict=False):
            self.refusals[reason] = self.refusals.get(reason, 0) + 1
            if log_moves:
                self.events.append(
                    move_event(msg.tick, robot, (sr, sc), (dr, dc), granted=False, reason=reason)
                )

    def _know(self, robot: RobotId, cell: Cell) -> None:
        """A robot the world moves or places: in the model, starting where the world's info
        says (or, before the info tells, where the world's log first shows it)."""
        assert self.model is not None
        if robot not in self.model.robots and robot > WORLD_ID:
            starts = {r: (row, col) for r, row, col in self.info.starts} if self.info else {}
            self.model.add_robot(robot, starts.get(robot, cell))
            if robot in self.alive:
                self.model.robots[robot].alive = self.alive[robot]
            for msg in self._unknown.release(robot):
                self._on_robot(msg, self._now)

    # -- joining ----------------------------------------------------------------------------

    def roster(self) -> frozenset[RobotId]:
        """The robots the run waits for: `--roster`, else 1..N (`--robots`, or the world's
        count); empty: any robot, nobody waited for."""
        n = self.options.expected_robots or (self.info.expected_robots if self.info else 0)
        return roster_of(self.options.roster, n)

    def absent(self) -> list[RobotId]:
        """The robots on the roster the world has not placed (not joined)."""
        known = self.model.robots if self.model is not None else {}
        return sorted(r for r in self.roster() if r not in known)

    def _check_joins(self, now: float) -> None:
        """JOINING ends when the whole roster joined, or at the join timeout (absent robots)."""
        if self.phase is not JOINING:
            return
        missing = self.absent()
        if not missing:
            self._go(Step.JOINED)
        elif self.joins.over(now):
            self._go(Step.JOIN_TIMEOUT)
            self.events.append(absent_event(self.last_tick, missing, self._t(now)))
            self.outbox.append(Note(absent_note(missing, self.options.join_timeout_s)))

    # -- timers and the verdict -------------------------------------------------------------

    def poll(self, now: float) -> str | None:
        """Run the timers (queries to the world); the verdict once the run is over, else None."""
        if self.phase is WAITING_INFO:
            if not self._probing and now >= self._probe_at:
                self._probing = True
                self.outbox.append(Ask(_INFO_PROBE, self.options.info_timeout_s))
            return None
        if self.phase is not WATCHING and self.phase is not JOINING:
            return None
        if self._wants_refresh(now):
            self._refreshed_at = now  # who joined where (a few times a second at most)
            self._probing = True
            self.outbox.append(Ask(_INFO_PROBE, self.options.refresh_timeout_s))
        self._check_joins(now)
        return self.verdict(now)

    def _wants_refresh(self, now: float) -> bool:
        """Ask the world who joined where: robots are missing, or all seem dead (is it us?)."""
        assert self.model is not None and self.info is not None
        last = self._refreshed_at
        if self._probing or (last is not None and now - last < self.options.refresh_period_s):
            return False
        robots = self.model.robots
        return (
            len(robots) < len(self.info.robots)
            or not robots
            or self._all_dead_since is not None
            or bool(self._unknown)
        )

    def verdict(self, now: float) -> str | None:
        """None while the run goes on; else why it is over."""
        if self.model is None or self.info is None:
            return None
        if self.phase is JOINING and not self._timed_out(now):
            return None  # robots on the roster may still join
        known = self.model.robots
        if not known and self.roster():
            return NO_LIVE_ROBOT  # the join timeout is over and nobody came
        live = [r for r in known if self.alive.get(r, True)]
        if known and not live:
            # Every token gone at once is also what our own lost link (a router restart) looks
            # like: only a silence that lasts, while the world still answers us, is the end.
            if self._all_dead_since is None:
                self._all_dead_since = now
            if now - self._all_dead_since >= self.options.dead_grace_s and self._world_answers:
                return NO_LIVE_ROBOT
            return None
        self._all_dead_since = None
        if live and all(known[r].mode == DONE for r in live):
            # The robots say so; the world's log must agree that everything is covered, or
            # their word must hold `done_grace_s` (a floor they cannot finish, a lost log).
            if self._done_since is None:
                self._done_since = now
            # (not while a gap in the log is being filled: what it holds may cover the rest)
            if (
                now - self._done_since >= self.options.done_grace_s and not self.filling
            ) or self.model.figures()["coverage"] >= 1.0:
                return FINISHED_VERDICT
        else:
            self._done_since = None
        if self._timed_out(now):
            return TIMEOUT
        return None

    def _timed_out(self, now: float) -> bool:
        return bool(self.options.timeout_s) and now - self.started > self.options.timeout_s

    # -- the result -------------------------------------------------------------------------

    def finish(self, reason: str, now: float, *, dropped: Mapping[str, int] = {}) -> dict:
        """End the run for `reason`: result.json (`dropped`: what the transport refused), and
        a RunResult in the outbox that tells robots and world they may stop."""
        if self.phase is WAITING_INFO:
            raise MonitorStartError("stopped before the world answered")
        self._go(Step.OVER)
        self.final = self.result(reason, now, dropped=dropped)
        self._seq += 1
        self.outbox.append(
            Publish(
                RunResult(
                    seq=self._seq,
                    coverage=self.final["coverage"],
                    complete=self.final["coverage"] >= 1.0,
                    finished=reason == FINISHED_VERDICT,
                    reason=reason,
                    out=str(self.options.out_dir),
                )
            )
        )
        return self.final

    def result(self, reason: str, now: float, *, dropped: Mapping[str, int] = {}) -> dict:
        """result.json of a run over the bus (README, Outputs and A team over Zenoh)."""
        return run_result(self, reason, now, dropped)

    def summary(self, **extra: object) -> dict:
        """The model's part of result.json (coverage, lengths, robots, messages); `extra` adds
        what the caller knows (the simulator: its world's figures; `result`: the run's)."""
        assert self.model is not None
        return self.model.figures(messages=dict(sorted(self.messages.items())), **extra)
