"""The wire protocol of one robot as a sans-I/O state machine, like h11's `Connection`.

Messages and a clock value go in; messages come out. The protocol never sends, sleeps, reads the
time or draws a random number, so the in-process simulator, the test harnesses and the Zenoh
robot process (`agents.robot_node`, its shell) run exactly this code:

- `handle(msg, now)` for every message received: the world's ticks and answers, the peers'
  reservations (and in free mode their poses and claims), the run's result;
- `poll(now)` for the clock alone: re-sends, phase timeouts, the hold of an early tick, pings of
  a silent world, free-mode steps; `next_deadline(now)` says when it next has work (a shell
  that polls then, and after every message, misses nothing);
- `no_answer(query, now)` when a query got no answer (the robot then holds its position);
- `caught_up(covered, obstacles, now)` once a robot that joined a run under way has M again;
- `loop_stalled(seconds, now)` when the shell's loop did not run for a while: the protocol decides
  whether to fence itself (`holds_token` turns False, `rejoin_due` says why); the shell picks a
  new incarnation for `rejoin(incarnation, now)`;
- `drain_outbox()`: publications (Pose, Reserve, GoalClaim, Status) and queries (SenseRequest,
  MoveRequest), in the order to send them (what the peers and the world wait for first);
- `drain_events()`: the decisions worth an events.jsonl line.

The decisions are the planner's (`agents.planner`); this module holds what both modes share,
`agents.protocol_lockstep` and `agents.protocol_free` what each mode does with the clock and the
ticks (docs/design.md sections 3 and 6). Phases change only along `agents.states.TRANSITIONS`.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

from agents.core.grid import Cell, RobotId
from agents.options import RobotOptions
from agents.planner import TRAIL, Planner
from agents.protocol_free import FreeRules
from agents.protocol_lockstep import LockstepRules
from agents.protocol_near import NearView
from agents.states import TRANSITIONS, Phase, ProtocolError
from bus.plausibility import DEFAULT_BOUNDS, DUPLICATE, FRESH, OLD, RESYNC, Bounds, Freshness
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


def _urgency(msg: Message) -> int:
    """What the peers and the world wait for goes first; poses and claims are for observers."""
    return 0 if isinstance(msg, Reserve | MoveRequest) else 1


@dataclass(slots=True)
class PeerWire:
    """What free mode keeps of one peer's messages: their timing (freshness: `Freshness`)."""

    reserve: Reserve | None = None  # free mode: its latest reservation
    reserve_at: float = -1e9  # local receive times (free mode)
    pose_at: float = -1e9


class RobotProtocol:
    """The protocol of robot `robot` on a floor of `shape`, from `start`.

    `joined` is the world's answer to the shell's join query, if it made one; without it the
    protocol asks where it stands first (a SenseRequest). A robot that joins a run under way
    (`joined.tick > 0`) holds what arrives until `caught_up`. `wall_offset_s` turns the clock
    values passed in into the wall clock (None: unknown, and incarnations are not bounded by
    it); `bounds` are what a peer's or the world's message must keep to be believed.
    """

    def __init__(
        self,
        robot: RobotId,
        *,
        shape: tuple[int, int],
        start: Cell,
        options: RobotOptions | None = None,
        incarnation: int = 0,
        joined: SenseReply | None = None,
        heading: float = math.pi / 2,
        wall_offset_s: float | None = None,
        bounds: Bounds = DEFAULT_BOUNDS,
    ) -> None:
        self.robot = robot
        self.wall_offset_s = wall_offset_s
        self.bounds = bounds
        self.freshness = Freshness(bounds)
        self.dropped: Counter[str] = Counter()  # messages not believed, per reason
        self.options = options = options or RobotOptions()
        self.inc = incarnation
        self._events: list[dict] = []
        self.planner = Planner(
            robot,
            shape=shape,
            start=start,
            strategy=options.strategy,
            corner_rule=options.corner_rule,
            patience_ticks=options.patience_ticks,
            ahead_cells=options.ahead_cells,
            done_after_settled_steps=0 if options.lockstep else 3,
            heading=heading,
            events=self._events,
        )
        self.phase = Phase.WAIT_TICK
        self.result: RunResult | None = None  # the run's result: the robot may stop
        self.rejoin_due: str | None = None  # why the protocol wants a new incarnation
        self.holds_token = True  # whether the robot should hold its liveliness token now
        self.excluded_ticks = 0  # consecutive ticks the world left us out of (presumed dead)
        self.fences = 0
        self.rejoins = 0
        self.wire: dict[RobotId, PeerWire] = {}
        self._seq = 0
        self._outbox: list[Message] = []
        self._backlog: list[Message] | None = None  # held while M is rebuilt or the world asked
        self._joined = joined
        self._fenced_until: float | None = None
        self._last_ping: float | None = None
        self.last_tick_at = 0.0  # when the last tick came (lockstep)
        # this tick's phase state
        self.phase_since = 0.0
        self.expected: set[RobotId] = set()  # whom we wait for in this phase
        self.waiting: set[RobotId] = set()  # robots whose reservation of this tick is due
        self.my_reserve: Reserve | None = None
        self.tick_obstacles: tuple[Cell, ...] = ()  # what this tick's pose told
        self._last_status_tick = -(10**9)
        self._last_mode = self.planner.mode
        self.rules: LockstepRules | FreeRules = (
            LockstepRules(self) if options.lockstep else FreeRules(self)
        )
        if joined is None:
            self.send(SenseRequest(robot=robot, seq=self.next_seq(), inc=self.inc))
        elif joined.tick > 0:  # the run is under way: decide nothing before M is back
            self.phase = Phase.CATCHING_UP
            self._backlog = []
        else:
            self._sensed(joined)

    # -- the sans-I/O interface -----------------------------------------------------------

    @property
    def tick(self) -> int:
        """The tick (free mode: the step) this robot is in."""
        return self.planner.tick

    @property
    def finished(self) -> bool:
        """The team is done as far as this robot knows (Alg. 3, step 3.2 ii)."""
        return self.planner.finished

    @property
    def near(self) -> NearView | None:
        """Lockstep with the near exchange: who is in reach, which zones to listen to."""
        return self.rules.near if isinstance(self.rules, LockstepRules) else None

    @property
    def world_inc(self) -> int:
        """Lockstep: the incarnation of the world whose ticks we follow (-1: none yet)."""
        return self.rules.world_inc

    @property
    def committed_move(self) -> MoveRequest | None:
        """Lockstep: the move this tick settled for us, until the world's outcome of it is in.
        It is not sent (the world settles the same reservations alike); an in-process world
        that applies the robots' moves itself reads it here."""
        return self.rules.committed_move

    def handle(self, msg: Message, now: float) -> None:
        """Feed one received message (our own publications are ignored)."""
        if isinstance(msg, RunResult):
            self.result = msg
        elif isinstance(msg, MoveReply | SenseReply):
            if msg.robot == self.robot:  # an answer to one of our queries: never held
                self._answered(msg, now)
        elif self._backlog is not None:
            self._backlog.append(msg)
        elif msg.robot != self.robot:
            self.rules.handle(msg, now)

    def poll(self, now: float) -> None:
        """Advance on the clock alone. While a rejoin is due it does nothing else: nothing goes
        out under the old incarnation once the robot knows it must take a new one."""
        if self.phase is Phase.CATCHING_UP:
            return
        if self._last_ping is None:
            self._last_ping = now
        o = self.options
        if self.rejoin_due is None and self.excluded_ticks >= o.rejoin_after_ticks:
            self.rejoin_due = "the world left us out of its ticks (presumed dead)"
        if self.rejoin_due is not None:
            return
        if o.lockstep and now - max(self.last_tick_at, self._last_ping) > o.world_silence_s:
            self._last_ping = now
            self._ping()  # the world may have restarted and forgotten us
        if self._fenced_until is not None and now >= self._fenced_until:
            self._fenced_until = None
            self._ping()
            self.holds_token = True
            self.excluded_ticks = 0
        self.rules.poll(now)

    def next_deadline(self, now: float) -> float | None:
        """The earliest time `poll` has something to do (at most `now`: at once; None: nothing
        until a message comes). It changes only with what comes in and with `poll` itself."""
        if self.phase is Phase.CATCHING_UP:
            return None
        o = self.options
        if (
            self._last_ping is None
            or self.rejoin_due is not None
            or self.excluded_ticks >= o.rejoin_after_ticks
        ):
            return now
        due = self.rules.next_deadline()
        if o.lockstep:
            silent = max(self.last_tick_at, self._last_ping) + o.world_silence_s
            due = silent if due is None else min(due, silent)
        if self._fenced_until is not None:
            due = self._fenced_until if due is None else min(due, self._fenced_until)
        return due

    def no_answer(self, query: Message, now: float) -> None:
        """A query of ours got no answer from the world: a move was then not made."""
        if isinstance(query, MoveRequest):
            self._answered(
                MoveReply(
                    robot=query.robot,
                    seq=0,
                    tick=query.tick,
                    granted=False,
                    cell=query.src,
                    reason="no world",
                ),
                now,
            )

    def caught_up(
        self, covered: list[Cell] | None, obstacles: list[Cell] | None, now: float
    ) -> None:
        """A snapshot of M has been taken in (None: none came): the robot takes part now."""
        if covered is not None:
            self.planner.merge_model(covered, obstacles or [])
        if self.phase is Phase.CATCHING_UP:
            self.goto(Phase.WAIT_TICK)
        if self._joined is not None:
            self._sensed(self._joined)
        self.release_backlog(now)

    def loop_stalled(self, stalled_s: float, now: float) -> None:
        """The shell's loop did not run for `stalled_s`: past the bound, whatever we claimed may
        have been given away, so we fence ourselves (no token, no claim) and rejoin."""
        if stalled_s > self.options.fence_after_s and self.holds_token:
            self.fences += 1
            self.holds_token = False
            self.rejoin_due = f"loop stalled {stalled_s:.1f} s"
            self.event("fence", stalled_s=round(stalled_s, 3))

    def rejoin(self, incarnation: int, now: float) -> None:
        """After being presumed dead (or fenced): drop our claim and plans, take a new
        incarnation, and wait for the next tick. What we know of the floor stays valid."""
        self.rejoins += 1
        self.rejoin_due = None
        self.event("rejoin", inc=incarnation)
        self.inc = incarnation
        self.planner.rejoin()
        self.send_claim()
        self.excluded_ticks = 0
        if self.holds_token:
            self._ping()
        else:  # fenced: stay without a token a moment, so that watchers see it go and come back
            self._fenced_until = now + self.options.fence_hold_s
        self.rules.rejoined(now)

    def drain_outbox(self) -> list[Message]:
        """What to send, in order: reservations and moves first."""
        out, self._outbox = self._outbox, []
        out.sort(key=_urgency)
        return out

    def drain_events(self) -> list[dict]:
        """Decisions worth an events.jsonl line (claims, conflicts, yields, missed deadlines)."""
        out = list(self._events)
        self._events.clear()  # the planner appends to the same list
        return out

    def status(self) -> Status:
        planner = self.planner
        return Status(
            robot=self.robot,
            seq=self.next_seq(),
            inc=self.inc,
            tick=self.tick,
            mode=planner.mode.value,
            cell=planner.cell,
            path_length=round(planner.path_length, 6),
            regions=planner.regions,
            backtracks=planner.backtracks,
            fallbacks=planner.fallbacks,
            waits=planner.waits,
            yields=planner.yields,
            finished=self.finished,
        )

    # -- shared by both modes ---------------------------------------------------------------

    def goto(self, phase: Phase) -> None:
        if phase is not self.phase:
            if phase not in TRANSITIONS[self.phase]:
                raise ProtocolError(f"robot {self.robot}: no transition {self.phase} -> {phase}")
            self.phase = phase

    def release_backlog(self, now: float) -> None:
        """What was held while the robot could not take it, in the order it came."""
        backlog, self._backlog = self._backlog or [], None
        for msg in backlog:
            self.handle(msg, now)

    def hold_backlog(self, first: Message) -> None:
        self._backlog = [first]

    def wall_ms(self, now: float) -> float | None:
        """The wall clock at `now`, in ms (None: unknown)."""
        return None if self.wall_offset_s is None else (now + self.wall_offset_s) * 1000.0

    def is_fresh(self, msg: Message, now: float, *, extra_slack: int = 0) -> bool:
        """Drop duplicates, stale and implausible messages idempotently (per sender,
        incarnation and tag; `bus.plausibility`); what is dropped, but copies, is counted."""
        verdict = self.freshness.check(
            msg.robot, msg.inc, msg.seq, msg.TAG, now, self.wall_ms(now), extra_slack=extra_slack
        )
        if verdict == FRESH:
            return True
        if verdict not in (DUPLICATE, OLD):
            self.dropped[verdict] += 1
        return verdict == RESYNC

    def not_believed(self, reason: str) -> None:
        self.dropped[reason] += 1

    def wire_of(self, robot: RobotId) -> PeerWire:
        wire = self.wire.get(robot)
        if wire is None:
            wire = self.wire[robot] = PeerWire()
        return wire

    def begin_tick(self, tick: int, peers: set[RobotId], now: float) -> None:
        """Tick (free mode: step) `tick` starts with `peers` (a set that is ours from now on):
        publish our pose, decide, and publish our reservation (and our claim, when it
        changed)."""
        self.planner.tick = tick
        self.excluded_ticks = 0
        self.expected = set(peers)
        self.planner.team = peers
        self.goto(Phase.RESERVES)
        self.phase_since = now
        self.waiting = set()
        pose = self._publish_pose()
        self._decide()
        self.rules.decided(pose, now)

    def _publish_pose(self) -> Pose:
        """Pose(tick): where we are and what we sensed, our mode, claim and settledness. It goes
        out with our Reserve of the tick, in one burst: a message sent on its own costs a Zenoh
        process several times the CPU of one in a burst (README, "How fast")."""
        planner = self.planner
        settled = planner.settled
        obstacles = planner.report()
        pose = Pose(
            robot=self.robot,
            seq=self.next_seq(),
            inc=self.inc,
            tick=self.tick,
            cell=planner.cell,
            heading=planner.heading,
            mode=planner.mode.value,
            goal=planner.goal,
            obstacles=obstacles,
            trail=tuple(planner.trail[-TRAIL:]),
            point=planner.point
            if planner.point != (float(planner.cell[0]), float(planner.cell[1]))
            else None,
            path_length=round(planner.path_length, 6),
            settled=settled,
        )
        self.send(pose)
        self.tick_obstacles = obstacles
        return pose

    def _decide(self) -> None:
        planner = self.planner
        nxt = planner.decide()
        if planner.claim_changed:
            self.send_claim()
        self.rules.reserving(nxt)
        self.my_reserve = Reserve(
            robot=self.robot,
            seq=self.next_seq(),
            inc=self.inc,
            tick=self.tick,
            cell=planner.cell,
            next=nxt,
            goal=planner.goal,
            mode=planner.mode.value,
            ahead=planner.ahead(),
            goal_cost=planner.bid(),
            obstacles=self.tick_obstacles,
            trail=tuple(planner.trail[-TRAIL:]),
            settled=planner.settled,
        )
        self.send(self.my_reserve)
        if (
            planner.mode != self._last_mode
            or self.tick - self._last_status_tick >= self.options.status_every
            or self.finished
        ):
            self._last_mode = planner.mode
            self._last_status_tick = self.tick
            self.send(self.status())

    def make_move(self, dst: Cell | None) -> MoveRequest:
        """Our move of this tick (dst None: stay); our claim goes out first if it changed."""
        if self.planner.claim_changed:
            self.send_claim()
        return MoveRequest(
            robot=self.robot,
            seq=self.next_seq(),
            inc=self.inc,
            tick=self.tick,
            src=self.planner.cell,
            dst=dst,
        )

    def send_claim(self) -> None:
        planner = self.planner
        planner.claim_changed = False
        self.send(
            GoalClaim(
                robot=self.robot,
                seq=self.next_seq(),
                inc=self.inc,
                tick=self.tick,
                goal=planner.goal,
                path=tuple(planner.claim_path) if planner.goal is not None else (),
            )
        )

    def moved(self, reply: MoveReply) -> None:
        """The world's outcome of our move of this tick."""
        self.planner.moved(reply.granted, reply.cell, reply.reason, reply.obstacles, reply.occupied)
        self.goto(Phase.WAIT_TICK)

    def _answered(self, msg: MoveReply | SenseReply, now: float) -> None:
        if isinstance(msg, SenseReply):
            if not msg.error:
                self._sensed(msg)
        else:
            self.rules.move_answered(msg, now)

    def _sensed(self, msg: SenseReply) -> None:
        self.planner.sensed(msg.cell, msg.obstacles, msg.occupied)

    def _ping(self) -> None:
        """Tell the world where we are (it may have restarted and forgotten us)."""
        self.send(
            SenseRequest(
                robot=self.robot, seq=0, inc=self.inc, start=self.planner.cell, tick=self.tick
            )
        )

    def event(self, kind: str, **fields: object) -> None:
        self._events.append({"tick": self.tick, "robot": self.robot, "event": kind, **fields})

    def next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def send(self, msg: Message) -> None:
        self._outbox.append(msg)
