"""One robot's decision logic as a sans-I/O state machine (STYLE.md section 1).

Messages and a clock value go in (`handle`, `tick`); messages come out (`drain_outbox`). The brain
never sends, sleeps, reads the time or draws a random number, so the in-process simulator and the
Zenoh robot process run exactly the same code.

Lockstep protocol of one tick t (DESIGN.md section 4), all message-driven:

1. `Tick(t)` from the world -> publish `Pose(t)` (position, sensed obstacles, mode, claim) for
   the monitor and other observers.
2. Decide at once: what the peers sensed and where they went in tick t-1 came with their
   `Reserve(t-1)`, so every robot decides on the same M (boustrophedon step, backtracking plan,
   yield); publish `Reserve(t)` (next cell, goal, and what the Pose says) and, when the claim
   changes, `GoalClaim`. (Free mode waits for the peers' poses instead.)
3. Once every `Reserve(t)` is known, commit: settle the tick (`agents.core.priority.settle_tick`:
   the lowest bid, then the lowest id, wins each contested goal, the lowest id each contested
   cell) and emit `MoveRequest(t)` (dst None = stay). The simulator hands it to the world; over
   Zenoh the world settles the same reservations by the same rule, so the robot node keeps it
   only to ask the world about it when a tick leaves the outcome unsaid.
4. `MoveReply(t)` gives the new cell and what is sensed there; wait for `Tick(t+1)`.

A robot that misses a phase deadline (`BrainConfig.phase_timeout_s`, measured on the `now` values
passed in) is left out of that phase: the others keep its last cell as occupied. `close_tick`
ends the phase at once (the world has settled the tick without waiting for what we miss).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from agents.core.backtracking import RELAXED
from agents.core.grid import Cell, CoverageModel, RobotId
from agents.core.priority import settle_tick
from agents.planner import NOWHERE, TRAIL, PeerState, Planner
from agents.states import Mode
from agents.strategies import STRATEGIES as STRATEGIES  # re-exported
from bus.schemas import (
    GoalClaim,
    Message,
    MoveReply,
    MoveRequest,
    Pose,
    Reserve,
    SenseReply,
    SenseRequest,
    Status,
    Tick,
)


@dataclass(frozen=True, slots=True, kw_only=True)
class BrainConfig:
    shape: tuple[int, int]
    corner_rule: str = RELAXED
    strategy: str = "paper"
    patience_ticks: int = 3  # bounded wait before a blocked robot yields or re-plans
    ahead_cells: int = 24  # how much of its path a robot announces in Reserve.ahead
    status_every: int = 50  # ticks between Status messages (also sent on every mode change)
    # lockstep: leave a silent peer out of the phase after this; below the world's tick deadline
    # (2 s), or a dead peer would make every survivor miss the tick too
    phase_timeout_s: float = 1.0
    lockstep: bool = True  # False: free mode, each robot steps on its own clock
    step_period_s: float = 0.05  # free mode: one step per period
    window_fraction: float = 0.4  # free mode: reservations settle for this part of a period
    peer_timeout_s: float = 2.0  # free mode: a peer silent this long no longer takes part
    resend_s: float = 0.1  # lockstep: re-publish our message of a phase this often while waiting


@dataclass(slots=True)
class _Wire:
    """What the protocol keeps of a peer's messages: freshness, and (free mode) timing."""

    inc: int = 0
    last_seq: dict[str, int] = field(default_factory=dict)
    reserve: Reserve | None = None  # free mode: its latest reservation
    reserve_at: float = -1e9  # local receive times (free mode)
    pose_at: float = -1e9


class RobotBrain:
    """Decision logic of one robot. Performs no I/O and reads no clock."""

    def __init__(
        self,
        robot: RobotId,
        *,
        config: BrainConfig,
        start: Cell,
        incarnation: int = 0,
        heading: float = math.pi / 2,
    ) -> None:
        self.robot = robot
        self.config = config
        self.inc = incarnation
        self._events: list[dict] = []
        self.planner = Planner(
            robot,
            shape=config.shape,
            start=start,
            strategy=config.strategy,
            corner_rule=config.corner_rule,
            patience_ticks=config.patience_ticks,
            ahead_cells=config.ahead_cells,
            done_after_settled_steps=0 if config.lockstep else 3,
            heading=heading,
            events=self._events,
        )
        self._wire: dict[RobotId, _Wire] = {}
        # lockstep phase state
        self._seq = 0
        self._phase = "wait_tick"  # wait_tick | poses | reserves | moving
        self._phase_since = 0.0
        self._expected: set[RobotId] = set()  # whom we wait for in this phase
        self._world_inc = -1
        self.excluded_ticks = 0  # consecutive ticks the world left us out of (presumed dead)
        self._resend: list[Message] = []  # lockstep: this tick's pose and reservation
        self._phase_sent_at = 0.0
        self._waiting: set[RobotId] = set()  # robots whose message of the current phase is due
        self._pending_tick: Tick | None = None
        self._next_step_at = -1e9  # free mode
        self._step_started = 0.0
        # free mode: (cell, next) of our reservations and the step that began this run of them
        self._reserving: tuple[Cell, Cell | None, float] = (NOWHERE, None, 0.0)
        self._my_reserve: Reserve | None = None
        # lockstep: the peers' latest reservations, taken into account when we commit their tick
        self._proposals: dict[RobotId, Reserve] = {}
        self._tick_obstacles: tuple[Cell, ...] = ()  # what the last pose told (and Reserve does)
        self._last_status_tick = -(10**9)
        self._last_mode = self.planner.mode
        self._outbox: list[Message] = []
        self._send(SenseRequest(robot=robot, seq=self._next_seq(), inc=self.inc))

    @property
    def _tick(self) -> int:
        return self.planner.tick

    @_tick.setter
    def _tick(self, tick: int) -> None:
        self.planner.tick = tick

    # shortcuts to the planner's state (read by the simulator, the tests and the node)
    @property
    def model(self) -> CoverageModel:
        return self.planner.model

    @property
    def cell(self) -> Cell:
        return self.planner.cell

    @property
    def mode(self) -> str:
        return self.planner.mode

    @property
    def goal(self) -> Cell | None:
        return self.planner.goal

    @property
    def peers(self) -> dict[RobotId, PeerState]:
        return self.planner.peers

    @property
    def refusals(self) -> int:
        return self.planner.refusals

    @property
    def waits(self) -> int:
        return self.planner.waits

    @property
    def turn_total(self) -> float:
        return self.planner.turn_total

    # -- the sans-I/O interface -----------------------------------------------------------

    def handle(self, msg: Message, now: float) -> None:
        """Feed one received message (the brain's own publications are ignored).

        In lockstep a peer's Reserve of tick t is all the brain needs of it: it carries the
        peer's state at t (cell, sensed obstacles, mode, claim, settledness) with its proposal,
        and is taken into account at our commit of tick t, so that every decision of tick t+1
        rests on the same messages in every process. Poses and goal claims are then for the
        monitor and other observers; the brain ignores them.
        """
        if isinstance(msg, Tick):
            self._on_tick(msg, now)
        elif isinstance(msg, Pose):
            if not self.config.lockstep and msg.robot != self.robot and self._is_fresh(msg):
                self._on_pose(msg, now)
        elif isinstance(msg, Reserve):
            if msg.robot != self.robot and self._is_fresh(msg):
                self._on_reserve(msg, now)
        elif isinstance(msg, GoalClaim):
            if not self.config.lockstep and msg.robot != self.robot and self._is_fresh(msg):
                peer = self.planner.peer(msg.robot, msg.path[0] if msg.path else None)
                peer.goal = msg.goal
        elif isinstance(msg, SenseReply):
            if msg.robot == self.robot:
                self.planner.sensed(msg.cell, msg.obstacles, msg.occupied)
        elif isinstance(msg, MoveReply):
            if msg.robot == self.robot:
                self._on_moved(msg, now)

    def tick(self, now: float) -> None:
        """Advance on the clock alone: free-mode steps, and (lockstep) leave silent peers out of
        a phase after its deadline."""
        if not self.config.lockstep:
            self._free_tick(now)
            return
        if self._resend and now - self._phase_sent_at >= self.config.resend_s:
            # a lost message must not stall a tick: our pose and reservation of this tick again
            # (same seq: whoever has them drops the copies), until the next tick starts
            self._phase_sent_at = now
            for msg in self._resend:
                self._send(msg)
        if (
            self._phase in ("poses", "reserves")
            and now - self._phase_since > self.config.phase_timeout_s
        ):
            self._close_phase(now, "phase_timeout")

    def close_tick(self, now: float) -> None:
        """Lockstep: the world has settled this tick without waiting for the reservations we
        still miss (it had them all, or skipped who was silent): commit on those we have, as
        at a phase timeout, so that the world's outcome of our move can be taken in."""
        if self.settling:
            self._close_phase(now, "tick_closed")

    def _close_phase(self, now: float, why: str) -> None:
        missing = set(self._waiting)
        if missing:
            self._event(why, phase=self._phase, missing=sorted(missing))
            self._expected -= missing
            self._waiting.clear()
            if self._phase == "poses":
                self._try_decide(now)
            else:
                self._try_commit(now)

    @property
    def settling(self) -> bool:
        """Lockstep: our reservation of this tick is out and we wait for a peer's."""
        return self.config.lockstep and self._phase == "reserves" and bool(self._waiting)

    @property
    def tick_seen(self) -> int:
        return self._tick

    @property
    def world_inc(self) -> int:
        """The incarnation of the world whose ticks we follow (-1: none yet)."""
        return self._world_inc

    @property
    def finished(self) -> bool:
        """The team is done as far as this robot knows (Alg. 3, step 3.2 ii)."""
        return self.planner.finished

    def rejoin(self, incarnation: int) -> None:
        """After being presumed dead (or fenced): drop our claim and plans, take a new
        incarnation, and wait for the next tick. What we know of the floor stays valid."""
        self._event("rejoin", inc=incarnation)
        self.inc = incarnation
        self.planner.rejoin()
        self._send_claim()
        self._phase, self._resend = "wait_tick", []
        self._pending_tick = None
        self.excluded_ticks = 0

    def merge_model(self, covered: list[Cell], obstacles: list[Cell]) -> None:
        """Take in a snapshot of M (from the monitor or a peer) when (re)joining a run."""
        self.planner.merge_model(covered, obstacles)

    def drain_outbox(self) -> list[Message]:
        out, self._outbox = self._outbox, []
        return out

    def drain_events(self) -> list[dict]:
        """Decisions worth an events.jsonl line (claims, conflicts, yields)."""
        out = list(self._events)
        self._events.clear()  # the planner appends to the same list
        return out

    # -- receiving ------------------------------------------------------------------------

    def _is_fresh(self, msg: Message) -> bool:
        """Drop duplicates and stale messages idempotently (per sender, incarnation and tag)."""
        if msg.robot not in self.peers:
            return True
        wire = self._wire_of(msg.robot)
        if msg.inc < wire.inc:
            return False
        if msg.inc > wire.inc:
            wire.inc = msg.inc
            wire.last_seq.clear()
        last = wire.last_seq.get(msg.TAG, -1)
        if msg.seq <= last:
            return False
        wire.last_seq[msg.TAG] = msg.seq
        return True

    def _wire_of(self, robot: RobotId) -> _Wire:
        wire = self._wire.get(robot)
        if wire is None:
            wire = self._wire[robot] = _Wire()
        return wire

    def _on_pose(self, msg: Pose, now: float) -> None:
        peer = self.planner.peer(msg.robot, msg.cell)
        wire = self._wire_of(msg.robot)
        if msg.inc >= wire.inc:
            wire.inc = msg.inc
        wire.last_seq.setdefault(Pose.TAG, msg.seq)
        peer.cell = msg.cell
        peer.mode = msg.mode
        peer.goal = msg.goal
        peer.settled = msg.settled
        wire.pose_at = now
        self.planner.learn_from(peer, msg.tick, msg.cell, msg.trail, msg.obstacles)
        if self._phase == "poses" and msg.tick >= self._tick:
            self._waiting.discard(msg.robot)
            self._try_decide(now)

    def _on_reserve(self, msg: Reserve, now: float) -> None:
        if not self.config.lockstep:
            peer = self.planner.peer(msg.robot, msg.cell)
            wire = self._wire_of(msg.robot)
            wire.reserve, wire.reserve_at = msg, now
            peer.ahead, peer.reserved = msg.ahead, (msg.cell, msg.next)
            if msg.tick >= peer.pose_tick:
                peer.cell = msg.cell  # where it stands now, possibly since after its last pose
            return
        self._proposals[msg.robot] = msg
        if msg.tick == self._tick and self._phase == "reserves":
            self._waiting.discard(msg.robot)
            self._try_commit(now)
        elif msg.tick < self._tick or (msg.tick == self._tick and self._phase != "poses"):
            # late: we settled that tick without it; what it says of the peer still holds
            self._take_reserve(msg, None)

    def _take_reserve(self, res: Reserve, dst: Cell | None) -> None:
        """Lockstep: a peer's Reserve of tick t, once that tick is settled (`dst`: where the
        tick's resolution sent it; None: it stays)."""
        self.planner.peer_reserved(
            res.robot,
            tick=res.tick,
            cell=res.cell,
            next_cell=res.next,
            now_at=dst if dst is not None else res.cell,
            mode=res.mode,
            goal=res.goal,
            settled=res.settled,
            ahead=res.ahead,
            trail=res.trail,
            obstacles=res.obstacles,
        )

    def _on_tick(self, msg: Tick, now: float) -> None:
        if msg.inc < self._world_inc:
            return  # a world that has been replaced
        if msg.inc > self._world_inc:
            if self._world_inc >= 0:  # the world restarted: its clock starts again
                self._event("world_restarted", tick=msg.tick)
                self._tick = min(self._tick, msg.tick - 1)
                if self._phase != "moving":
                    self._phase = "wait_tick"
            self._world_inc = msg.inc
        if msg.tick <= self._tick:
            return
        if self._phase != "wait_tick":
            if self._phase == "moving":  # our MoveReply is still on its way: finish that first
                self._pending_tick = msg
                return
            self._event("tick_overrun", phase=self._phase)
        self._tick = msg.tick
        if self.robot not in msg.robots:
            self.excluded_ticks += 1
            self._phase = "wait_tick"
            return
        self.excluded_ticks = 0
        self._expected = {r for r in msg.robots if r != self.robot}
        self.planner.team = set(self._expected)
        self._phase, self._phase_since = "poses", now
        # lockstep: the peers' states of this tick came with their reservations of the last one
        self._waiting = set()
        pose = self._publish_pose(self._tick)
        self._resend, self._phase_sent_at = [pose], now
        self._try_decide(now)

    def _publish_pose(self, tick: int) -> Pose:
        """Pose(tick): where we are and what we sensed, our mode, claim and settledness. It goes
        out with our Reserve of the tick, in one burst (docs/design.md, "messages per tick")."""
        planner = self.planner
        settled = planner.settled
        obstacles = planner.report()
        pose = Pose(
            robot=self.robot,
            seq=self._next_seq(),
            inc=self.inc,
            tick=tick,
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
        self._send(pose)
        self._tick_obstacles = obstacles
        return pose

    def _try_decide(self, now: float) -> None:
        if self._phase != "poses" or self._waiting:
            return
        self._decide()
        self._phase, self._phase_since = "reserves", now
        if not self.config.lockstep:
            return  # the reservation window closes on the clock (_free_tick)
        self._waiting = {
            r
            for r in self._expected
            if (res := self._proposals.get(r)) is None or res.tick != self._tick
        }
        self._try_commit(now)

    def _decide(self) -> None:
        planner = self.planner
        nxt = planner.decide()
        if planner.claim_changed:
            self._send_claim()
        if (planner.cell, nxt) != self._reserving[:2]:
            self._reserving = (planner.cell, nxt, self._step_started)
        self._my_reserve = Reserve(
            robot=self.robot,
            seq=self._next_seq(),
            inc=self.inc,
            tick=self._tick,
            cell=planner.cell,
            next=nxt,
            goal=planner.goal,
            mode=planner.mode.value,
            ahead=planner.ahead(),
            goal_cost=planner.bid(),
            obstacles=self._tick_obstacles,
            trail=tuple(planner.trail[-TRAIL:]),
            settled=planner.settled,
        )
        self._send(self._my_reserve)
        if self.config.lockstep:
            self._resend.append(self._my_reserve)
        self._maybe_status()

    def _try_commit(self, now: float) -> None:
        if self._phase != "reserves" or self._waiting:
            return
        window_s = self.config.window_fraction * self.config.step_period_s
        if not self.config.lockstep and now - self._step_started < window_s:
            return
        self._commit(now)
        self._phase, self._phase_since = "moving", now

    # -- free mode: each robot on its own clock (docs/design.md, "free mode") ---------------

    def _free_tick(self, now: float) -> None:
        if self._phase == "wait_tick" and now >= self._next_step_at:
            self._step_started = now
            self._next_step_at = now + self.config.step_period_s
            recent = now - self.config.peer_timeout_s
            self._expected = {
                r for r in self.peers if r in self._wire and self._wire[r].pose_at >= recent
            }
            self._world_inc = max(self._world_inc, 0)
            self._on_tick(
                Tick(seq=0, tick=self._tick + 1, robots=(self.robot, *self._expected)), now
            )
            # every peer's latest pose stands in for its pose of this tick
            self._waiting.clear()
            self._try_decide(now)
        elif self._phase == "reserves":
            self._try_commit(now)

    def _free_blocked(self, dst: Cell, now: float) -> bool:
        """Free mode: a peer wins `dst` if it stands there, or holds a live reservation of it
        that comes from a lower id, or that arrived before our step began (it may be moving
        already). Not if that peer renewed it a step period after we started to reserve `dst`:
        by then it had heard of ours, and a higher id gives way to a lower one, so it is
        waiting for us (without this rule two robots that each heard the other first would
        wait for each other for good)."""
        mine_at = self._step_started
        _, _, since = self._reserving
        for r, p in self.peers.items():
            if p.cell == dst:
                return True
            wire = self._wire.get(r)
            res = wire.reserve if wire is not None else None
            # a reservation holds until a later one replaces it, or a later pose shows that the
            # peer left the cell it reserved from (however slow it is), or the peer falls
            # silent; a later pose from the same cell arrives before the reservation that goes
            # with it as often as after
            live = (
                not (p.pose_tick > res.tick and p.cell != res.cell)
                and now - wire.reserve_at < self.config.peer_timeout_s
                if res is not None and wire is not None
                else False
            )
            if res is not None and wire is not None and res.next == dst and live:
                waits_for_us = wire.reserve_at >= since + self.config.step_period_s
                if r < self.robot or (wire.reserve_at <= mine_at and not waits_for_us):
                    return True
        return False

    def _on_moved(self, msg: MoveReply, now: float) -> None:
        if self._phase != "moving" or msg.tick != self._tick:
            return
        self.planner.moved(msg.granted, msg.cell, msg.reason, msg.obstacles, msg.occupied)
        self._phase = "wait_tick"
        if self._pending_tick is not None:
            pending, self._pending_tick = self._pending_tick, None
            self._on_tick(pending, now)

    # -- committing (phase 3) -------------------------------------------------------------

    def _commit(self, now: float) -> None:
        assert self._my_reserve is not None
        if not self.config.lockstep:
            self._commit_free(now)
            return
        planner = self.planner
        reserves = {
            r: res
            for r in sorted(planner.team)
            if (res := self._proposals.get(r)) is not None and res.tick == self._tick
        }
        reserves[self.robot] = self._my_reserve
        positions = {r: p.cell for r, p in self.peers.items()}
        positions.update((r, res.cell) for r, res in reserves.items())
        goal_winners, granted = settle_tick(positions, reserves)  # the world settles it alike
        for r, res in reserves.items():
            if r != self.robot:
                self._take_reserve(res, granted.get(r))
                if res.goal is not None and goal_winners.get(res.goal) != r:
                    peer = planner.peers[r]
                    peer.goal, peer.mode = None, Mode.IDLE  # it lost its claim: it re-plans
        if planner.goal is not None and goal_winners.get(planner.goal) != self.robot:
            planner.lose_claim(goal_winners.get(planner.goal))
        dst = granted.get(self.robot)
        intent = planner.intent
        if intent is not None and dst is None and intent.cell != planner.cell:
            planner.drop_step()
        self._send_move(dst)

    def _commit_free(self, now: float) -> None:
        """Free mode: claims are settled when they are seen (a lower id's claim on our goal makes
        us re-plan at the next step); the cell is ours unless `_free_blocked` says otherwise."""
        planner = self.planner
        for r, p in self.peers.items():
            if planner.goal is not None and p.goal == planner.goal and r < self.robot:
                planner.lose_claim(r)
        dst = None
        intent = planner.intent
        if intent is not None and intent.cell != planner.cell:
            if self._free_blocked(intent.cell, now):
                planner.drop_step()
            else:
                dst = intent.cell
        self._send_move(dst)

    def _send_move(self, dst: Cell | None) -> None:
        if self.planner.claim_changed:
            self._send_claim()
        self._send(
            MoveRequest(
                robot=self.robot,
                seq=self._next_seq(),
                inc=self.inc,
                tick=self._tick,
                src=self.planner.cell,
                dst=dst,
            )
        )

    def _send_claim(self) -> None:
        planner = self.planner
        planner.claim_changed = False
        self._send(
            GoalClaim(
                robot=self.robot,
                seq=self._next_seq(),
                inc=self.inc,
                tick=self._tick,
                goal=planner.goal,
                path=tuple(planner.claim_path) if planner.goal is not None else (),
            )
        )

    # -- bookkeeping ----------------------------------------------------------------------

    def _maybe_status(self) -> None:
        if (
            self.planner.mode != self._last_mode
            or self._tick - self._last_status_tick >= self.config.status_every
            or self.finished
        ):
            self._last_mode = self.planner.mode
            self._last_status_tick = self._tick
            self._send(self.status())

    def status(self) -> Status:
        planner = self.planner
        return Status(
            robot=self.robot,
            seq=self._next_seq(),
            inc=self.inc,
            tick=self._tick,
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

    def _event(self, kind: str, **fields: object) -> None:
        self._events.append({"tick": self._tick, "robot": self.robot, "event": kind, **fields})

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def _send(self, msg: Message) -> None:
        self._outbox.append(msg)
