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

import numpy as np

from agents.core.backtracking import (
    RELAXED,
    exclude_candidates,
    find_backtracking_points,
    find_frontier_points,
)
from agents.core.boustrophedon import next_boustrophedon_cell, next_greedy_cell, next_tidy_cell
from agents.core.following import Step, route_steps, segment_distance, segment_heading, wrap_angle
from agents.core.grid import Cell, CoverageModel, RobotId, neighbours4
from agents.core.priority import settle_tick
from agents.core.regions import UncoveredRegions, is_worth_joining
from agents.core.sidestep import find_sidestep
from agents.core.theta_star import plan_to_nearest
from agents.strategies import STRATEGIES as STRATEGIES  # re-exported
from bus.schemas import (
    BACKTRACKING,
    DONE,
    IDLE,
    SWEEPING,
    YIELDING,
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

_TRAIL = 4

# "improved": a robot leaves goals to nearer sweeping robots, but not for longer than this many
# idle ticks: helping late beats waiting (measured on office and cave, 3 placements each; with
# the region rules, 4 robots, 20 placements, overlap / makespan-ideal, 10 -> 3 ticks: office
# 1.138 / 1.169 -> 1.138 / 1.159, cave 1.134 / 1.157 -> 1.136 / 1.154, warehouse 1.074 / 1.092
# -> 1.073 / 1.088; 5 and 7 ticks no better)
IDLE_HELP_TICKS = 3
# "improved": once an idle robot stops leaving goals to nearer sweepers, it joins a region other
# robots serve only where none of them is nearer than this to its goal, else it chases a corner
# that robot is about to sweep (office, 4 robots, 10 placements, overlap / makespan-ideal: no
# margin 1.150 / 1.182, 10 cells 1.150 / 1.179; 5 cells 1.152 / 1.182, 15 cells 1.148 / 1.183)
JOIN_MARGIN_CELLS = 10.0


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


_NOWHERE: Cell = (-1, -1)  # a peer whose cell we do not know


@dataclass(slots=True)
class PeerState:
    cell: Cell
    mode: str = SWEEPING
    goal: Cell | None = None
    settled: bool = False
    pose_tick: int = -1
    reserve: Reserve | None = None  # the latest one taken into account
    reserve_at: float = -1e9  # local receive time (free mode)
    pose_at: float = -1e9
    inc: int = 0
    last_seq: dict[str, int] = field(default_factory=dict)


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
        self.model = CoverageModel(config.shape)
        self.cell: Cell = start
        self.point: tuple[float, float] = (float(start[0]), float(start[1]))
        self.heading = heading
        self.mode = SWEEPING
        self.goal: Cell | None = None
        self.route: list[Step] = []
        self.route_index = 0
        self.peers: dict[RobotId, PeerState] = {}
        self.model.mark_covered(start)
        self.trail: list[Cell] = [start]
        # counters (reported in Status and result.json)
        self.path_length = 0.0
        self.turn_total = 0.0
        self.regions = 1
        self.backtracks = 0
        self.fallbacks = 0
        self.waits = 0
        self.yields = 0
        self.refusals = 0
        # lockstep phase state
        self._seq = 0
        self._tick = -1
        self._phase = "wait_tick"  # wait_tick | poses | reserves | moving
        self._phase_since = 0.0
        self._expected: set[RobotId] = set()  # whom we wait for in this phase
        self._team: set[RobotId] = set()  # the live peers of this tick (the world's Tick.robots)
        self._world_inc = -1
        self.excluded_ticks = 0  # consecutive ticks the world left us out of (presumed dead)
        self._bodies: set[Cell] = set()  # robot bodies we sensed that no live peer explains
        self._resend: list[Message] = []  # lockstep: this tick's pose and reservation
        self._phase_sent_at = 0.0
        self._waiting: set[RobotId] = set()  # robots whose message of the current phase is due
        self._pending_tick: Tick | None = None
        self._next_step_at = -1e9  # free mode
        self._step_started = 0.0
        # free mode: (cell, next) of our reservations and the step that began this run of them
        self._reserving: tuple[Cell, Cell | None, float] = (_NOWHERE, None, 0.0)
        self._intent: Step | None = None
        self._my_reserve: Reserve | None = None
        # lockstep: the peers' latest reservations, taken into account when we commit their tick
        self._proposals: dict[RobotId, Reserve] = {}
        self._blocked_ticks = 0
        self._yield_from: RobotId | None = None
        self._hold_ticks = 0
        self._avoid_goals: dict[Cell, int] = {}  # goal -> tick until which it is skipped
        self._giveups: dict[Cell, int] = {}  # goal -> how often we gave it up, blocked
        self._goal_cost = 0.0
        self._idle_since = 0
        self._left_to_sweepers = False
        self._last_step: Cell = (-1, 0)  # greedy, improved: keep going the way we went
        self._settled = False
        self._was_settled = False  # what Pose(t) said: settled since the previous tick
        self._settled_steps = 0
        self._checked_version: tuple = (-1, ())
        self._goal_announce_needed = False
        self._claim_path: tuple[Cell, ...] = ()
        self._waypoints: tuple[Cell, ...] = ()
        self._new_obstacles: list[Cell] = []
        self._tick_obstacles: tuple[Cell, ...] = ()  # what the last pose told (and Reserve does)
        self._last_status_tick = -(10**9)
        self._last_mode = self.mode
        self._outbox: list[Message] = []
        self._events: list[dict] = []
        self._send(SenseRequest(robot=robot, seq=self._next_seq(), inc=self.inc))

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
                peer = self._peer(msg.robot, msg.path[0] if msg.path else None)
                peer.goal = msg.goal
        elif isinstance(msg, SenseReply):
            if msg.robot == self.robot:
                self._on_sensed(msg.cell, msg.obstacles, msg.occupied)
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
        return self.mode == DONE

    def rejoin(self, incarnation: int) -> None:
        """After being presumed dead (or fenced): drop our claim and plans, take a new
        incarnation, and wait for the next tick. What we know of the floor stays valid."""
        self._event("rejoin", inc=incarnation)
        self.inc = incarnation
        self._release_goal()
        self._send_claim()
        self.route, self.route_index = [], 0
        self._intent = None
        self._yield_from = None
        self._set_mode(IDLE)
        self._checked_version = (-1, ())
        self._phase, self._resend = "wait_tick", []
        self._pending_tick = None
        self.excluded_ticks = 0

    def merge_model(self, covered: list[Cell], obstacles: list[Cell]) -> None:
        """Take in a snapshot of M (from the monitor or a peer) when (re)joining a run."""
        for cell in covered:
            self.model.mark_covered(cell)
        for cell in obstacles:
            self.model.mark_obstacle(cell)

    def drain_outbox(self) -> list[Message]:
        out, self._outbox = self._outbox, []
        return out

    def drain_events(self) -> list[dict]:
        """Decisions worth an events.jsonl line (claims, conflicts, yields)."""
        out, self._events = self._events, []
        return out

    # -- receiving ------------------------------------------------------------------------

    def _is_fresh(self, msg: Message) -> bool:
        """Drop duplicates and stale messages idempotently (per sender, incarnation and tag)."""
        peer = self.peers.get(msg.robot)
        if peer is None:
            return True
        if msg.inc < peer.inc:
            return False
        if msg.inc > peer.inc:
            peer.inc = msg.inc
            peer.last_seq.clear()
        last = peer.last_seq.get(msg.TAG, -1)
        if msg.seq <= last:
            return False
        peer.last_seq[msg.TAG] = msg.seq
        return True

    def _peer(self, robot: RobotId, cell: Cell | None) -> PeerState:
        peer = self.peers.get(robot)
        if peer is None:
            peer = self.peers[robot] = PeerState(cell=cell or _NOWHERE)
        return peer

    def _on_pose(self, msg: Pose, now: float) -> None:
        peer = self._peer(msg.robot, msg.cell)
        if msg.inc >= peer.inc:
            peer.inc = msg.inc
        peer.last_seq.setdefault(Pose.TAG, msg.seq)
        peer.cell = msg.cell
        peer.mode = msg.mode
        peer.goal = msg.goal
        peer.settled = msg.settled
        peer.pose_at = now
        self._learn_from(peer, msg.tick, msg.cell, msg.trail, msg.obstacles)
        if self._phase == "poses" and msg.tick >= self._tick:
            self._waiting.discard(msg.robot)
            self._try_decide(now)

    def _on_reserve(self, msg: Reserve, now: float) -> None:
        if not self.config.lockstep:
            peer = self._peer(msg.robot, msg.cell)
            peer.reserve, peer.reserve_at = msg, now
            if msg.tick >= peer.pose_tick:
                peer.cell = msg.cell  # where it stands now, possibly since after its last pose
            return
        self._proposals[msg.robot] = msg
        if msg.tick == self._tick and self._phase == "reserves":
            self._waiting.discard(msg.robot)
            self._try_commit(now)
        elif msg.tick < self._tick or (msg.tick == self._tick and self._phase != "poses"):
            # late: we settled that tick without it; what it says of the peer still holds
            self._take_reserve(self._peer(msg.robot, msg.cell), msg, None)

    def _take_reserve(self, peer: PeerState, res: Reserve, dst: Cell | None) -> None:
        """Lockstep: a peer's Reserve of tick t, once that tick is settled. What it sensed and
        covered joins M; it stands where the tick's resolution sent it (`dst`, or stays); its
        claim, mode and settledness are those it proposed with."""
        peer.reserve = res
        self._learn_from(peer, res.tick, res.cell, res.trail, res.obstacles)
        peer.cell = dst if dst is not None else res.cell
        peer.mode, peer.goal, peer.settled = res.mode, res.goal, res.settled

    def _learn_from(
        self,
        peer: PeerState,
        tick: int,
        cell: Cell,
        trail: tuple[Cell, ...],
        obstacles: tuple[Cell, ...],
    ) -> None:
        """What a peer's message of `tick` tells M: its cell is covered (and its trail, if we
        missed some of its messages), the obstacles it sensed; a body we sensed there was it."""
        if tick > peer.pose_tick + 1:
            for c in trail:
                self.model.mark_covered(c)
        peer.pose_tick = max(peer.pose_tick, tick)
        self.model.mark_covered(cell)
        self._bodies.discard(cell)
        self.model.merge_obstacles(obstacles)

    def _on_sensed(
        self, cell: Cell, obstacles: tuple[Cell, ...], occupied: tuple[Cell, ...] = ()
    ) -> None:
        for n in obstacles:
            if self.model.mark_obstacle(n):
                self._new_obstacles.append(n)
        # Robot bodies around us that no live peer explains: a dead robot (perhaps one step further
        # than its last pose said), or one we never heard of. A live peer explains its cell and
        # the cell it reserved this tick (it may have just moved there).
        r, c = cell
        around = {(r + dr, c + dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)} - {cell}
        live = [self.peers[p] for p in self._team if p in self.peers]
        explained = {p.cell for p in live}
        for p in live:  # the world may answer us before or after it moves that peer
            if p.reserve is not None:
                explained |= {p.reserve.cell, p.reserve.next} - {None}
        unexplained = {o for o in occupied if o not in explained}
        self._bodies -= around
        self._bodies |= unexplained
        for o in unexplained:  # a robot stands there, so it has been covered
            self.model.mark_covered(o)
        # A peer that left the team is not moving; if we see its cell empty, it died before the
        # move we settled for it (its body is then one of the unexplained ones)
        seen = set(occupied)
        for r, p in self.peers.items():
            if r not in self._team and p.cell in around and p.cell not in seen:
                p.cell = _NOWHERE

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
        self._team = set(self._expected)
        self._phase, self._phase_since = "poses", now
        # lockstep: the peers' states of this tick came with their reservations of the last one
        self._waiting = set()
        pose = self._publish_pose(self._tick)
        self._resend, self._phase_sent_at = [pose], now
        self._try_decide(now)

    def _publish_pose(self, tick: int) -> Pose:
        """Pose(tick): where we are and what we sensed, our mode, claim and settledness.

        It goes out with our Reserve of the tick, in one burst: a message sent on its own costs
        a Zenoh process ~130 us of CPU (its threads wake up for it), one of a burst ~30 us. (In
        lockstep it used to go out as soon as our move of the previous tick was answered;
        office x4, 5 interleaved pairs: 168 -> 174 ticks/s, 9.6 -> 9.3 ms CPU per tick.)
        """
        pose = Pose(
            robot=self.robot,
            seq=self._next_seq(),
            inc=self.inc,
            tick=tick,
            cell=self.cell,
            heading=self.heading,
            mode=self.mode,
            goal=self.goal,
            obstacles=tuple(self._new_obstacles),
            trail=tuple(self.trail[-_TRAIL:]),
            point=self.point if self.point != (float(self.cell[0]), float(self.cell[1])) else None,
            path_length=round(self.path_length, 6),
            settled=self._settled,
        )
        self._send(pose)
        self._was_settled = self._settled
        self._settled_steps = self._settled_steps + 1 if self._settled else 0
        self._tick_obstacles = pose.obstacles
        self._new_obstacles = []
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

    def _try_commit(self, now: float) -> None:
        if self._phase != "reserves" or self._waiting:
            return
        window_s = self.config.window_fraction * self.config.step_period_s
        if not self.config.lockstep and now - self._step_started < window_s:
            return
        self._commit(now)
        self._phase, self._phase_since = "moving", now

    # -- free mode: each robot on its own clock (DESIGN.md section 4) ----------------------

    def _free_tick(self, now: float) -> None:
        if self._phase == "wait_tick" and now >= self._next_step_at:
            self._step_started = now
            self._next_step_at = now + self.config.step_period_s
            recent = now - self.config.peer_timeout_s
            self._expected = {r for r, p in self.peers.items() if p.pose_at >= recent}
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
            res = p.reserve
            # a reservation holds until a later one replaces it, or a later pose shows that the
            # peer left the cell it reserved from (however slow it is), or the peer falls
            # silent; a later pose from the same cell arrives before the reservation that goes
            # with it as often as after
            live = (
                not (p.pose_tick > res.tick and p.cell != res.cell)
                and now - p.reserve_at < self.config.peer_timeout_s
                if res
                else False
            )
            if res is not None and res.next == dst and live:
                waits_for_us = p.reserve_at >= since + self.config.step_period_s
                if r < self.robot or (p.reserve_at <= mine_at and not waits_for_us):
                    return True
        return False

    def _on_moved(self, msg: MoveReply, now: float) -> None:
        if self._phase != "moving" or msg.tick != self._tick:
            return
        step = self._intent
        self._intent = None
        if msg.granted and msg.cell != self.cell:
            self._enter(msg.cell, step)
        elif msg.granted and step is not None and step.cell == self.cell:
            self._advance_in_place(step)
        elif not msg.granted:
            self.refusals += 1
            self._event(
                "move_refused", cell=self.cell, dst=step.cell if step else None, reason=msg.reason
            )
        self._on_sensed(msg.cell, msg.obstacles, msg.occupied)
        self._phase = "wait_tick"
        if self._pending_tick is not None:
            pending, self._pending_tick = self._pending_tick, None
            self._on_tick(pending, now)

    # -- moving ---------------------------------------------------------------------------

    def _enter(self, cell: Cell, step: Step | None) -> None:
        if step is None or step.cell != cell:  # the world moved us somewhere unplanned
            step = Step(
                cell=cell,
                point=(float(cell[0]), float(cell[1])),
                length=segment_distance(self.cell, cell),
                waypoint=0,
            )
        if self.mode in (BACKTRACKING, YIELDING) and 0 < step.waypoint < len(self._waypoints):
            beta = segment_heading(
                self._waypoints[step.waypoint - 1], self._waypoints[step.waypoint]
            )
        else:
            beta = segment_heading(self.cell, cell)
        self.turn_total += abs(wrap_angle(beta - self.heading))  # Eq. 6
        self.heading = beta
        self._last_step = (cell[0] - self.cell[0], cell[1] - self.cell[1])
        self.cell = cell
        self.point = step.point
        self.path_length += step.length
        self.model.mark_covered(cell)
        self.trail.append(cell)
        del self.trail[:-_TRAIL]
        self._blocked_ticks = 0
        if self.mode in (BACKTRACKING, YIELDING) and self.route:
            self.route_index += 1

    def _advance_in_place(self, step: Step) -> None:
        self.point = step.point
        self.path_length += step.length
        self._blocked_ticks = 0
        self.route_index += 1

    # -- deciding (phase 2) ---------------------------------------------------------------

    def _others(self) -> dict[RobotId, PeerState]:
        """The live peers: their claims, sweeps and modes count, even when one of them missed
        this phase (a short freeze is not a death)."""
        return {r: self.peers[r] for r in sorted(self._team) if r in self.peers}

    def _decide(self) -> None:
        others = self._others()
        occupied = {p.cell for p in self.peers.values()} | self._bodies
        step: Step | None = None
        for _ in range(4):  # a decision may pass through a few modes (sweep -> plan -> follow)
            if self.mode == DONE:
                if self._maybe_yield(others, occupied):
                    continue
                if any(not (p.settled or p.mode == DONE) for p in others.values()):
                    self._set_mode(IDLE)  # someone works again (a late joiner, a slow peer)
                    self._checked_version = (-1, ())
                    continue
                break
            if self.mode == SWEEPING:
                if self.config.strategy == "greedy":
                    nxt = next_greedy_cell(self.model, self.cell, self._last_step, occupied)
                elif self.config.strategy == "improved":
                    nxt = next_tidy_cell(self.model, self.cell, occupied, self._last_step)
                else:
                    nxt = next_boustrophedon_cell(self.model, self.cell, occupied)
                if nxt is not None:
                    step = Step(
                        cell=nxt, point=(float(nxt[0]), float(nxt[1])), length=1.0, waypoint=0
                    )
                    break
                self._begin_backtrack(others, occupied)  # an ending point (Alg. 3, step 3)
                continue
            if self.mode in (BACKTRACKING, YIELDING):
                step = self._follow(others, occupied)
                if step is None and self.mode not in (BACKTRACKING, YIELDING):
                    continue
                break
            if self.mode == IDLE:
                if self._maybe_yield(others, occupied):
                    continue
                if self._needs_check(others):
                    self._begin_backtrack(others, occupied)
                    if self.mode != IDLE:
                        continue
                # Done when everyone, us included, was settled at the start of this tick (so
                # nobody moved since) and we still are.
                if (
                    self._settled
                    and self._was_settled
                    and all(p.settled or p.mode == DONE for p in others.values())
                    and (self.config.lockstep or self._settled_steps >= 3)
                ):
                    self._set_mode(DONE)
                    self._event("done")
                break
        if self._goal_announce_needed:
            self._send_claim()
        self._intent = step
        nxt = step.cell if step is not None and step.cell != self.cell else None
        if (self.cell, nxt) != self._reserving[:2]:
            self._reserving = (self.cell, nxt, self._step_started)
        ahead = tuple(
            s.cell
            for s in self.route[self.route_index : self.route_index + self.config.ahead_cells]
        )
        self._my_reserve = Reserve(
            robot=self.robot,
            seq=self._next_seq(),
            inc=self.inc,
            tick=self._tick,
            cell=self.cell,
            next=nxt,
            goal=self.goal,
            mode=self.mode,
            ahead=ahead if self.mode in (BACKTRACKING, YIELDING) else (),
            goal_cost=round(self._goal_cost, 6)  # a bid only where the strategy bids with it
            if self.goal is not None and self.config.strategy == "improved"
            else 0.0,
            obstacles=self._tick_obstacles,
            trail=tuple(self.trail[-_TRAIL:]),
            settled=self._settled,
        )
        self._send(self._my_reserve)
        if self.config.lockstep:
            self._resend.append(self._my_reserve)
        self._maybe_status()

    def _needs_check(self, others: dict[RobotId, PeerState]) -> bool:
        signature = (
            self.model.version,
            tuple((r, p.mode, p.goal, p.cell) for r, p in others.items()),
            # a goal we skipped for a while comes back when its time is up
            tuple(sorted(g for g, until in self._avoid_goals.items() if until >= self._tick)),
        )
        if signature == self._checked_version:
            return False
        self._checked_version = signature
        return True

    def _candidates(
        self, others: dict[RobotId, PeerState], occupied: set[Cell]
    ) -> tuple[list[Cell], list[Cell]]:
        """Eq. 4's list L, and the completeness fallback's list, both after exclusions."""
        sweeping = [p.cell for p in others.values() if p.mode == SWEEPING]
        claimed = [p.goal for p in others.values() if p.goal is not None]
        claimed += [g for g, until in self._avoid_goals.items() if until >= self._tick]
        frontier = find_frontier_points(self.model)
        corners = (
            frontier
            if self.config.strategy == "greedy"
            else find_backtracking_points(self.model, self.config.corner_rule)
        )
        points = exclude_candidates(corners, sweeping=sweeping, claimed=claimed, occupied=occupied)
        fallback = exclude_candidates(
            frontier, sweeping=sweeping, claimed=claimed, occupied=occupied
        )
        self._left_to_sweepers = False
        waited = self._tick - self._idle_since if self.mode == IDLE else 0
        if self.config.strategy == "improved" and sweeping and waited < IDLE_HELP_TICKS:
            # leave a goal to a sweeping robot that is nearer to it than we are: it will most
            # likely sweep it before we get there (the paper's "goal lost" chases)
            def mine(g: Cell) -> bool:
                d = math.dist(self.cell, g)
                return all(math.dist(s, g) >= d for s in sweeping)

            kept_points, kept_fallback = (
                [g for g in points if mine(g)],
                [g for g in fallback if mine(g)],
            )
            self._left_to_sweepers = len(kept_fallback) < len(fallback)
            points, fallback = kept_points, kept_fallback
        if self.config.strategy == "improved" and fallback:
            kept_points, kept_fallback = self._leave_served_regions(
                others, points, fallback, waited
            )
            self._left_to_sweepers |= len(kept_fallback) < len(fallback)
            points, fallback = kept_points, kept_fallback
        return points, fallback

    def _leave_served_regions(
        self,
        others: dict[RobotId, PeerState],
        points: list[Cell],
        fallback: list[Cell],
        waited: int,
    ) -> tuple[list[Cell], list[Cell]]:
        """The "improved" team rule for leftover regions (the uncovered parts of M, each a piece of
        work): a goal that opens onto a region other robots already serve (sweep, or head to) is
        ours only where we would get to it before any of them, and in time to help
        (`is_worth_joining`). With no such goal left, after IDLE_HELP_TICKS idle ticks we join a
        served region where that still helps, away from its robots. A region stays served until
        its robots leave it: no time limit, so a far robot waits rather than chasing corners."""
        regions = UncoveredRegions(self.model)
        # per region: where each serving robot starts from and how far it has to go first
        servers: dict[int, list[tuple[Cell, float]]] = {}
        for p in others.values():
            if p.mode == SWEEPING:
                anchors, origin, lead = regions.regions_next_to(p.cell), p.cell, 0.0
            elif p.mode == BACKTRACKING and p.goal is not None:
                anchors, origin = regions.regions_next_to(p.goal), p.goal
                lead = math.dist(p.cell, p.goal)
            else:
                continue
            for region in anchors:
                servers.setdefault(region, []).append((origin, lead))
        if not servers:
            return points, fallback

        def is_ours(goal: Cell) -> bool:
            distance = math.dist(self.cell, goal)
            for region in regions.regions_next_to(goal):
                mates = servers.get(region, [])
                if not mates:
                    return True
                if all(
                    lead + math.dist(origin, goal) > distance for origin, lead in mates
                ) and is_worth_joining(distance, regions.size(region), len(mates)):
                    return True
            return False

        def is_worth(goal: Cell) -> bool:
            distance = math.dist(self.cell, goal)
            return any(
                is_worth_joining(distance, regions.size(region), len(servers.get(region, [])))
                and all(
                    lead + math.dist(origin, goal) >= JOIN_MARGIN_CELLS
                    for origin, lead in servers.get(region, [])
                )
                for region in regions.regions_next_to(goal)
            )

        ours = [g for g in fallback if is_ours(g)]
        if ours or waited < IDLE_HELP_TICKS:
            return [g for g in points if is_ours(g)], ours
        return [g for g in points if is_worth(g)], [g for g in fallback if is_worth(g)]

    def _passable(self, occupied: set[Cell] | None) -> np.ndarray:
        passable = self.model.covered
        if occupied:
            rows, cols = zip(*occupied, strict=True)
            inside = [
                (r, c)
                for r, c in zip(rows, cols, strict=True)
                if self.model.in_bounds((r, c)) and (r, c) != self.cell
            ]
            for cell in inside:
                passable[cell] = False
        return passable

    def _begin_backtrack(self, others: dict[RobotId, PeerState], occupied: set[Cell]) -> None:
        """Alg. 3 step 3: detect L (Eq. 4), plan with Theta* with multi-goals, claim the goal."""
        points, fallback = self._candidates(others, occupied)
        plan = None
        used_fallback = False
        for goals, is_fallback in ((points, False), (fallback, True)):
            if not goals:
                continue
            # around every robot first; else through live ones (they move or step aside), never
            # through a dead robot's body
            bodies = occupied - {p.cell for p in others.values()}
            for blocked in (occupied, bodies):
                plan = plan_to_nearest(self._passable(blocked), self.cell, goals)
                if plan is not None:
                    break
            if plan is not None:
                used_fallback = is_fallback
                break
        if plan is None:
            self._release_goal()
            self.route, self.route_index = [], 0
            # Nothing left that we can reach (a goal skipped for a while, or left to a sweeping
            # robot, is not "nothing").
            self._settled = not self._left_to_sweepers and not any(
                u >= self._tick for u in self._avoid_goals.values()
            )
            self._set_mode(IDLE)
            return
        self._settled = False
        if used_fallback:
            self.fallbacks += 1
        self.backtracks += 1
        self._event(
            "backtrack",
            goal=plan.goal,
            waypoints=[list(w) for w in plan.waypoints],
            cost=round(plan.cost, 6),
            fallback=used_fallback,
            candidates=len(points) if not used_fallback else len(fallback),
        )
        if plan.goal == self.cell:
            self._release_goal()
            self.route, self.route_index = [], 0
            self.regions += 1
            self._set_mode(SWEEPING)
            return
        self._start_route(plan.waypoints, BACKTRACKING)
        self.goal = plan.goal
        self._goal_cost = plan.cost
        self._goal_announce_needed = True
        self._claim_path = tuple(plan.waypoints)

    def _start_route(self, waypoints: tuple[Cell, ...] | list[Cell], mode: str) -> None:
        here = (float(self.cell[0]), float(self.cell[1]))
        if self.point != here:  # re-planned mid-segment: walk back onto the cell centre
            self.path_length += math.hypot(self.point[0] - here[0], self.point[1] - here[1])
            self.point = here
        passable = self.model.covered
        self._waypoints = tuple(waypoints)
        self.route = route_steps(
            self._waypoints, lambda c: self.model.in_bounds(c) and bool(passable[c])
        )
        self.route_index = 0
        self._set_mode(mode)

    def _goal_still_useful(self, others: dict[RobotId, PeerState]) -> bool:
        goal = self.goal
        if goal is None:
            return False
        if not any(self.model.is_uncovered(n) for n in neighbours4(goal)):
            return False  # someone swept the region meanwhile
        return not any(p.goal == goal and r < self.robot for r, p in others.items())

    def _follow(self, others: dict[RobotId, PeerState], occupied: set[Cell]) -> Step | None:
        if self.mode == BACKTRACKING and not self._goal_still_useful(others):
            self._event("goal_lost", goal=self.goal)
            self._release_goal()
            self._set_mode(IDLE)
            self._checked_version = (-1, ())
            return None
        if self.route_index >= len(self.route):
            return self._arrive(others)
        step = self.route[self.route_index]
        if step.cell == self.cell or step.cell not in occupied:
            return step
        self._blocked_ticks += 1
        self.waits += 1
        blocker = next((r for r, p in others.items() if p.cell == step.cell), None)
        self._resolve_block(blocker, others, occupied)
        return None

    def _arrive(self, others: dict[RobotId, PeerState]) -> Step | None:
        if self.mode == YIELDING:
            peer = others.get(self._yield_from) if self._yield_from is not None else None
            in_way = (
                peer is not None and peer.reserve is not None and self.cell in peer.reserve.ahead
            )
            if in_way:  # the other robot changed its path: step aside again
                self._yield_from = None
                self._set_mode(IDLE)
                return None
            if (
                peer is not None
                and peer.mode in (BACKTRACKING, YIELDING)
                and self._hold_ticks < 2 * self.config.patience_ticks
            ):
                self._hold_ticks += 1
                return None
            self._yield_from = None
            self._set_mode(IDLE)
            self._checked_version = (-1, ())
            return None
        # reached the goal: a new boustrophedon region starts here
        self._event("arrived", goal=self.goal)
        self._release_goal()
        self.route, self.route_index = [], 0
        self.regions += 1
        self._set_mode(SWEEPING)
        return None

    def _resolve_block(
        self, blocker: RobotId | None, others: dict[RobotId, PeerState], occupied: set[Cell]
    ) -> None:
        """Bounded wait, then yield (head-on, higher id) or re-plan around the blocker."""
        patience = self.config.patience_ticks
        if self._blocked_ticks < patience:
            return
        peer = others.get(blocker) if blocker is not None else None  # None: a body, not a peer
        head_on = (
            peer is not None
            and blocker is not None
            and peer.mode in (BACKTRACKING, YIELDING)
            and peer.reserve is not None
            and self.cell in peer.reserve.ahead[: self.config.ahead_cells]
        )
        if head_on and self.robot > blocker:
            if self._start_yield(blocker, others, occupied):
                return
        if self._blocked_ticks >= 2 * patience and self.mode == YIELDING:
            # blocked while stepping aside (e.g. by another yielding robot): stop and stand
            self._event("yield_blocked", blocker=blocker)
            self._yield_from = None
            self._blocked_ticks = 0
            self.route, self.route_index = [], 0
            self._set_mode(IDLE)
            self._checked_version = (-1, ())
            return
        if self._blocked_ticks >= 2 * patience and self.mode == BACKTRACKING:
            self._event("replan_blocked", blocker=blocker, goal=self.goal)
            goal = self.goal
            self._release_goal()
            if self._blocked_ticks >= 4 * patience and goal is not None:
                # skip it for a while, longer each time (exponential backoff), so that a robot
                # that stands nearer (e.g. the one blocking the only corridor) can take it
                tries = self._giveups[goal] = self._giveups.get(goal, 0) + 1
                self._avoid_goals[goal] = self._tick + 8 * patience * 2 ** min(tries, 6)
            self._blocked_ticks = 0 if self._blocked_ticks >= 4 * patience else self._blocked_ticks
            self._begin_backtrack(others, occupied)
            if self.mode == BACKTRACKING and self.route and self.route[0].cell in occupied:
                pass  # still blocked; the counter keeps running until the goal is given up

    def _maybe_yield(self, others: dict[RobotId, PeerState], occupied: set[Cell]) -> bool:
        """An idle robot on a working robot's path steps aside."""
        for r, p in others.items():
            if (
                # yielding robots give way to each other by id, or two of them circle forever
                (p.mode == BACKTRACKING or (p.mode == YIELDING and r < self.robot))
                and p.reserve is not None
                and self.cell in p.reserve.ahead
            ):
                return self._start_yield(r, others, occupied)
        return False

    def _start_yield(
        self, blocker: RobotId, others: dict[RobotId, PeerState], occupied: set[Cell]
    ) -> bool:
        peer = others[blocker]
        avoid = {peer.cell, *(peer.reserve.ahead if peer.reserve else ())}
        cells = find_sidestep(self._passable(occupied), self.cell, avoid)
        if not cells:
            return False
        self.yields += 1
        self._event("yield", to=blocker, target=cells[-1])
        self._release_goal()
        self._yield_from = blocker
        self._hold_ticks = 0
        self._blocked_ticks = 0
        self._start_route([self.cell, *cells], YIELDING)
        return True

    def _release_goal(self) -> None:
        if self.goal is not None:
            self.goal = None
            self._claim_path = ()
            self._goal_announce_needed = True

    def _send_claim(self) -> None:
        self._goal_announce_needed = False
        self._send(
            GoalClaim(
                robot=self.robot,
                seq=self._next_seq(),
                inc=self.inc,
                tick=self._tick,
                goal=self.goal,
                path=tuple(self._claim_path) if self.goal is not None else (),
            )
        )

    # -- committing (phase 3) -------------------------------------------------------------

    def _commit(self, now: float) -> None:
        assert self._my_reserve is not None
        if not self.config.lockstep:
            self._commit_free(now)
            return
        reserves = {
            r: res
            for r in sorted(self._team)
            if (res := self._proposals.get(r)) is not None and res.tick == self._tick
        }
        reserves[self.robot] = self._my_reserve
        positions = {r: p.cell for r, p in self.peers.items()}
        positions.update((r, res.cell) for r, res in reserves.items())
        goal_winners, granted = settle_tick(positions, reserves)  # the world settles it alike
        for r, res in reserves.items():
            if r != self.robot:
                peer = self._peer(r, res.cell)
                self._take_reserve(peer, res, granted.get(r))
                if res.goal is not None and goal_winners.get(res.goal) != r:
                    peer.goal, peer.mode = None, IDLE  # it lost its claim: it re-plans
        if self.goal is not None and goal_winners.get(self.goal) != self.robot:
            self._event("claim_lost", goal=self.goal, to=goal_winners.get(self.goal))
            self._release_goal()
            self._set_mode(IDLE)
            self._checked_version = (-1, ())
            self._intent = None
        dst = granted.get(self.robot)
        if self._intent is not None and dst is None and self._intent.cell != self.cell:
            self.waits += 1
            self._event("conflict", cell=self.cell, wanted=self._intent.cell)
            if self.mode in (BACKTRACKING, YIELDING):
                self._blocked_ticks += 1
            self._intent = None
        self._send_move(dst)

    def _commit_free(self, now: float) -> None:
        """Free mode: claims are settled when they are seen (a lower id's claim on our goal makes
        us re-plan at the next step); the cell is ours unless `_free_blocked` says otherwise."""
        for r, p in self.peers.items():
            if self.goal is not None and p.goal == self.goal and r < self.robot:
                self._event("claim_lost", goal=self.goal, to=r)
                self._release_goal()
                self._set_mode(IDLE)
                self._checked_version = (-1, ())
                self._intent = None
        dst = None
        if self._intent is not None and self._intent.cell != self.cell:
            if self._free_blocked(self._intent.cell, now):
                self.waits += 1
                self._event("conflict", cell=self.cell, wanted=self._intent.cell)
                if self.mode in (BACKTRACKING, YIELDING):
                    self._blocked_ticks += 1
                self._intent = None
            else:
                dst = self._intent.cell
        self._send_move(dst)

    def _send_move(self, dst: Cell | None) -> None:
        if self._goal_announce_needed:
            self._send_claim()
        self._send(
            MoveRequest(
                robot=self.robot,
                seq=self._next_seq(),
                inc=self.inc,
                tick=self._tick,
                src=self.cell,
                dst=dst,
            )
        )

    # -- bookkeeping ----------------------------------------------------------------------

    def _set_mode(self, mode: str) -> None:
        if mode != self.mode:
            self._event("mode", frm=self.mode, to=mode)
            self.mode = mode
            if mode == IDLE:
                self._idle_since = self._tick
            if mode != IDLE:
                self._settled = False

    def _maybe_status(self) -> None:
        if (
            self.mode != self._last_mode
            or self._tick - self._last_status_tick >= self.config.status_every
            or self.finished
        ):
            self._last_mode = self.mode
            self._last_status_tick = self._tick
            self._send(self.status())

    def status(self) -> Status:
        return Status(
            robot=self.robot,
            seq=self._next_seq(),
            inc=self.inc,
            tick=self._tick,
            mode=self.mode,
            cell=self.cell,
            path_length=round(self.path_length, 6),
            regions=self.regions,
            backtracks=self.backtracks,
            fallbacks=self.fallbacks,
            waits=self.waits,
            yields=self.yields,
            finished=self.finished,
        )

    def _event(self, kind: str, **fields: object) -> None:
        self._events.append({"tick": self._tick, "robot": self.robot, "event": kind, **fields})

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def _send(self, msg: Message) -> None:
        self._outbox.append(msg)
