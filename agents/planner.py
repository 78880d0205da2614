"""One robot's decisions on its model M (paper Alg. 1-3), with no protocol in sight.

The planner is told where the robot is and what it sensed (`moved`, `sensed`), what its peers
reported (`peer_reported`), and who won the tick's claims; asked for the robot's next step
(`decide`), it runs the paper's modes: a boustrophedon step (Alg. 2), at an ending point the
backtracking points of M and a Theta* plan to the nearest one (Eq. 2-4, Alg. 3 step 3, in
`agents.planner_backtrack`), then it follows that route (Eq. 6-8), waits, yields or re-plans
when a peer is in the way, and knows when the team is done. Which sweep step, which points and
which goals are the strategy's (`agents.strategies`). It reads no clock and sends nothing; the
tick number is the protocol's (`tick`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass

import numpy as np

from agents.core.backtracking import RELAXED
from agents.core.following import (
    RouteSteps,
    Step,
    segment_distance,
    segment_heading,
    wrap_angle,
)
from agents.core.grid import Cell, CoverageModel, RobotId, neighbours4
from agents.core.sidestep import find_sidestep
from agents.planner_backtrack import begin_backtrack, needs_check
from agents.states import Mode
from agents.strategies import Strategy, strategy_named

TRAIL = 4  # how many of its last cells a robot repeats in its messages
NOWHERE: Cell = (-1, -1)  # a peer whose cell we do not know
_BUSY = (Mode.BACKTRACKING, Mode.YIELDING)  # the modes that follow a route
BACKOFF_DOUBLINGS = 4  # claims lost in a row: an idle robot waits at most 2**4 ticks to look
BACKOFF_TRIP_SHARE = 16  # ... and at most a 16th of the length of the trip it had planned


@dataclass(slots=True)
class PeerState:
    """What the robot knows of one peer."""

    cell: Cell
    mode: str = Mode.SWEEPING
    goal: Cell | None = None
    settled: bool = False
    pose_tick: int = -1  # the latest tick it told us about
    ahead: tuple[Cell, ...] = ()  # the next cells of its route, from its latest reservation
    reserved: tuple[Cell, Cell | None] | None = None  # (from, to) of its latest reservation


class Planner:
    """The paper's decisions for one robot. Performs no I/O and reads no clock."""

    def __init__(
        self,
        robot: RobotId,
        *,
        shape: tuple[int, int],
        start: Cell,
        strategy: Strategy | str = "paper",
        corner_rule: str = RELAXED,
        patience_ticks: int = 3,
        ahead_cells: int = 24,
        done_after_settled_steps: int = 0,
        heading: float = math.pi / 2,
        events: list[dict] | None = None,
    ) -> None:
        self.robot = robot
        self.strategy = strategy_named(strategy) if isinstance(strategy, str) else strategy
        self.corner_rule = corner_rule
        self.patience_ticks = patience_ticks  # bounded wait before a blocked robot yields
        self.ahead_cells = ahead_cells  # how much of its route a robot announces
        # free mode: settled for this many steps before it may be done (lockstep: 0)
        self.done_after_settled_steps = done_after_settled_steps
        self.events: list[dict] = events if events is not None else []
        self.tick = -1  # the protocol's tick
        self.team: set[RobotId] = set()  # the live peers of this tick
        self.model = CoverageModel(shape)
        self.cell: Cell = start
        self.point: tuple[float, float] = (float(start[0]), float(start[1]))
        self.heading = heading
        self.mode = Mode.SWEEPING
        self.goal: Cell | None = None
        self.route: Sequence[Step] = []
        self.route_index = 0
        self.peers: dict[RobotId, PeerState] = {}
        self.model.mark_covered(start)
        self.trail: list[Cell] = [start]
        self.intent: Step | None = None  # the step decided this tick
        # counters (reported in Status and result.json)
        self.path_length = 0.0
        self.turn_total = 0.0
        self.regions = 1
        self.backtracks = 0
        self.fallbacks = 0
        self.waits = 0
        self.yields = 0
        self.refusals = 0
        self.bodies: set[Cell] = set()  # robot bodies we sensed that no live peer explains
        self.blocked_ticks = 0
        self.yield_from: RobotId | None = None
        self.hold_ticks = 0
        self.avoid_goals: dict[Cell, int] = {}  # goal -> tick until which it is skipped
        self.giveups: dict[Cell, int] = {}  # goal -> how often we gave it up, blocked
        self.goal_cost = 0.0
        self.idle_since = 0
        self.left_to_sweepers = False
        self.last_step: Cell = (-1, 0)  # greedy, improved: keep going the way we went
        self.settled = False
        self._was_settled = False  # what our report of this tick said
        self._settled_steps = 0
        self.checked_version: tuple = (-1, ())
        self.claims_lost = 0  # claims lost to a lower id in a row, since we last swept
        self.look_after = 0  # an idle robot looks for a goal again from this tick on
        self.claim_changed = False  # our claim changed since we last told it
        self.claim_path: tuple[Cell, ...] = ()
        self.waypoints: tuple[Cell, ...] = ()
        self._new_obstacles: list[Cell] = []

    @property
    def finished(self) -> bool:
        """The team is done as far as this robot knows (Alg. 3, step 3.2 ii)."""
        return self.mode == Mode.DONE

    # -- what the robot is told -----------------------------------------------------------

    def peer(self, robot: RobotId, cell: Cell | None) -> PeerState:
        """What we know of `robot` (first heard of at `cell`)."""
        peer = self.peers.get(robot)
        if peer is None:
            peer = self.peers[robot] = PeerState(cell=cell or NOWHERE)
        return peer

    def learn_from(
        self,
        peer: PeerState,
        tick: int,
        cell: Cell,
        trail: tuple[Cell, ...],
        obstacles: tuple[Cell, ...],
    ) -> None:
        """What a peer's report of `tick` tells M: its cell is covered (and its trail, if we
        missed some of its reports), the obstacles it sensed; a body we sensed there was it."""
        model = self.model
        if tick > peer.pose_tick + 1:
            for c in trail:
                model.mark_covered(c)
            peer.pose_tick = tick
        elif tick > peer.pose_tick:
            peer.pose_tick = tick
        model.mark_covered(cell)
        self.bodies.discard(cell)
        if obstacles:
            model.merge_obstacles(obstacles)

    def learn_cells(self, cells: list[Cell], obstacles: list[Cell]) -> None:
        """`learn_from` of many peers at once, without trails (their ticks are the caller's):
        their cells are covered, the obstacles they sensed join M."""
        self.model.mark_many(cells, obstacles)
        if self.bodies:
            self.bodies.difference_update(cells)

    def learn_cell_arrays(
        self, cells: np.ndarray, obstacles: np.ndarray, owner: np.ndarray, skip: np.ndarray
    ) -> None:
        """`learn_cells` of cells and obstacles laid flat as (row, col) int64 pairs, but the
        entries in `skip` (`CoverageModel.mark_many_flat`)."""
        self.model.mark_many_flat(cells, obstacles, owner, skip)
        if self.bodies:
            left_out = set(skip.tolist())
            self.bodies.difference_update(
                (r, c)
                for p, (r, c) in enumerate(zip(cells[0::2].tolist(), cells[1::2].tolist()))
                if p not in left_out
            )

    def peer_reserved(
        self,
        robot: RobotId,
        *,
        tick: int,
        cell: Cell,
        next_cell: Cell | None,
        now_at: Cell,
        mode: str,
        goal: Cell | None,
        settled: bool,
        ahead: tuple[Cell, ...],
        trail: tuple[Cell, ...],
        obstacles: tuple[Cell, ...],
    ) -> None:
        """Lockstep: a peer's proposal of `tick`, once that tick is settled: what it sensed and
        covered joins M; it stands at `now_at` (where the tick's resolution sent it); its claim,
        mode and settledness are those it proposed with."""
        peer = self.peers.get(robot)
        if peer is None:
            peer = self.peers[robot] = PeerState(cell=cell)
        peer.ahead = ahead
        peer.reserved = (cell, next_cell)
        # learn_from, inlined: a robot takes in every peer's reservation every tick
        model = self.model
        if tick > peer.pose_tick:
            if tick > peer.pose_tick + 1:
                for c in trail:
                    model.mark_covered(c)
            peer.pose_tick = tick
        model.mark_covered(cell)
        if self.bodies:
            self.bodies.discard(cell)
        if obstacles:
            model.merge_obstacles(obstacles)
        peer.cell = now_at
        peer.mode = mode
        peer.goal = goal
        peer.settled = settled

    def sensed(
        self, cell: Cell, obstacles: tuple[Cell, ...], occupied: tuple[Cell, ...] = ()
    ) -> None:
        """What the robot senses at `cell`: obstacles join M; bodies nobody explains are kept."""
        for n in obstacles:
            if self.model.mark_obstacle(n):
                self._new_obstacles.append(n)
        # Robot bodies around us that no live peer explains: a dead robot (perhaps one step further
        # than its last pose said), or one we never heard of. A live peer explains its cell and
        # the cell it reserved this tick (it may have just moved there).
        r, c = cell
        around = {(r + dr, c + dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)} - {cell}
        unexplained: set[Cell] = set()
        if occupied:
            live = [self.peers[p] for p in self.team if p in self.peers]
            explained = {p.cell for p in live}
            for p in live:  # the world may answer us before or after it moves that peer
                if p.reserved is not None:
                    explained |= set(p.reserved) - {None}
            unexplained = {o for o in occupied if o not in explained}
        if self.bodies:
            self.bodies -= around
        self.bodies |= unexplained
        for o in unexplained:  # a robot stands there, so it has been covered
            self.model.mark_covered(o)
        # A peer that left the team is not moving; if we see its cell empty, it died before the
        # move we settled for it (its body is then one of the unexplained ones)
        if not self.peers.keys() <= self.team:  # some peer has left the team
            seen = set(occupied)
            for r, p in self.peers.items():
                if r not in self.team and p.cell in around and p.cell not in seen:
                    p.cell = NOWHERE

    def moved(
        self,
        granted: bool,
        cell: Cell,
        reason: str,
        obstacles: tuple[Cell, ...],
        occupied: tuple[Cell, ...],
    ) -> None:
        """The world's outcome of this tick's step: the robot is at `cell` and senses there."""
        step, self.intent = self.intent, None
        if granted and cell != self.cell:
            self._enter(cell, step)
        elif granted and step is not None and step.cell == self.cell:
            self._advance_in_place(step)
        elif not granted:
            self.refusals += 1
            self.event(
                "move_refused", cell=self.cell, dst=step.cell if step else None, reason=reason
            )
            if cell != self.cell:
                self._relocate(cell)
        self.sensed(cell, obstacles, occupied)

    def _relocate(self, cell: Cell) -> None:
        """The world has us at `cell`, not where we believed (a forged outcome we took in):
        its word is final. We did not travel there; plan again from it."""
        self.event("relocated", frm=self.cell, to=cell)
        self.cell = cell
        self.point = (float(cell[0]), float(cell[1]))
        self.model.mark_covered(cell)
        self.trail.append(cell)
        del self.trail[:-TRAIL]
        self.rejoin()

    def merge_model(self, covered: list[Cell], obstacles: list[Cell]) -> None:
        """Take in a snapshot of M (from the monitor or a peer) when (re)joining a run."""
        for cell in covered:
            self.model.mark_covered(cell)
        for cell in obstacles:
            self.model.mark_obstacle(cell)

    def report(self) -> tuple[Cell, ...]:
        """The obstacles sensed since the last report, for this tick's messages to the peers
        (which also tell whether we are settled)."""
        self._was_settled = self.settled
        self._settled_steps = self._settled_steps + 1 if self.settled else 0
        obstacles, self._new_obstacles = tuple(self._new_obstacles), []
        return obstacles

    # -- settling the tick ------------------------------------------------------------------

    def lose_claim(self, to: RobotId | None) -> None:
        """A peer won our goal: give it up and plan again at the next decision, or later when
        we lost several in a row (`back_off`)."""
        self.event("claim_lost", goal=self.goal, to=to)
        self.back_off(self.tick + 1)
        self.release_goal()
        self.set_mode(Mode.IDLE)
        self.checked_version = (-1, ())
        self.intent = None

    def back_off(self, next_look: int) -> None:
        """Our claim went to a lower id: look again at `next_look` the first time; after that
        2, 4, 8 then 16 ticks later, but never longer than a small share of the trip we planned.
        Robots far from the last regions otherwise all claim the same nearest point every
        tick, and all but one plan across the floor again."""
        self.claims_lost += 1
        wait = 0 if self.claims_lost < 2 else 1 << min(self.claims_lost - 1, BACKOFF_DOUBLINGS)
        self.look_after = next_look + min(wait, int(self.goal_cost) // BACKOFF_TRIP_SHARE)

    def drop_step(self) -> None:
        """Our step of this tick is not ours to make (a peer won the cell): wait."""
        self.waits += 1
        self.event("conflict", cell=self.cell, wanted=self.intent.cell if self.intent else None)
        if self.mode in _BUSY:
            self.blocked_ticks += 1
        self.intent = None

    def rejoin(self) -> None:
        """After being presumed dead (or fenced): drop our claim and plans. What we know of the
        floor stays valid."""
        self.release_goal()
        self.route, self.route_index = [], 0
        self.intent = None
        self.yield_from = None
        self.set_mode(Mode.IDLE)
        self.checked_version = (-1, ())

    # -- deciding ---------------------------------------------------------------------------

    def others(self) -> dict[RobotId, PeerState]:
        """The live peers: their claims, sweeps and modes count, even when one of them missed
        this phase (a short freeze is not a death)."""
        return {r: self.peers[r] for r in sorted(self.team) if r in self.peers}

    def decide(self) -> Cell | None:
        """This tick's step: the cell to enter next (None: stay)."""
        others = self.others()
        occupied = {p.cell for p in self.peers.values()} | self.bodies
        step: Step | None = None
        for _ in range(4):  # a decision may pass through a few modes (sweep -> plan -> follow)
            if self.mode == Mode.DONE:
                if self._maybe_yield(others, occupied):
                    continue
                if any(not (p.settled or p.mode == Mode.DONE) for p in others.values()):
                    self.set_mode(Mode.IDLE)  # someone works again (a late joiner, a slow peer)
                    self.checked_version = (-1, ())
                    continue
                break
            if self.mode == Mode.SWEEPING:
                nxt = self.strategy.sweep_step(self.model, self.cell, occupied, self.last_step)
                if nxt is not None:
                    step = Step(
                        cell=nxt, point=(float(nxt[0]), float(nxt[1])), length=1.0, waypoint=0
                    )
                    break
                begin_backtrack(self, others, occupied)  # an ending point (Alg. 3, step 3)
                continue
            if self.mode in _BUSY:
                step = self._follow(others, occupied)
                if step is None and self.mode not in _BUSY:
                    continue
                break
            if self.mode == Mode.IDLE:
                if self._maybe_yield(others, occupied):
                    continue
                if needs_check(self, others):
                    begin_backtrack(self, others, occupied)
                    if self.mode != Mode.IDLE:
                        continue
                # Done when everyone, us included, was settled at the start of this tick (so
                # nobody moved since) and we still are.
                if (
                    self.settled
                    and self._was_settled
                    and all(p.settled or p.mode == Mode.DONE for p in others.values())
                    and self._settled_steps >= self.done_after_settled_steps
                ):
                    self.set_mode(Mode.DONE)
                    self.event("done")
                break
        self.intent = step
        return step.cell if step is not None and step.cell != self.cell else None

    def ahead(self) -> tuple[Cell, ...]:
        """The next cells of the route we follow (none while sweeping)."""
        if self.mode not in _BUSY:
            return ()
        return tuple(
            s.cell for s in self.route[self.route_index : self.route_index + self.ahead_cells]
        )

    def bid(self) -> float:
        """What our claim bids (the path's cost), where the strategy bids at all."""
        return round(self.goal_cost, 6) if self.goal is not None and self.strategy.bids else 0.0

    def passable(self, occupied: set[Cell] | None) -> AbstractContextManager[np.ndarray]:
        """Where a route may go, for a `with` block: covered cells, but those with a robot on
        them (not ours). M's own mask, not a copy: a search reads it within the block."""
        here = self.cell
        return self.model.covered_without(c for c in occupied or () if c != here)

    def start_route(self, waypoints: tuple[Cell, ...] | list[Cell], mode: Mode) -> None:
        here = (float(self.cell[0]), float(self.cell[1]))
        if self.point != here:  # re-planned mid-segment: walk back onto the cell centre
            self.path_length += math.hypot(self.point[0] - here[0], self.point[1] - here[1])
            self.point = here
        self.waypoints = tuple(waypoints)
        self.route = RouteSteps(self.waypoints, self.model.covered_near(self.waypoints))
        self.route_index = 0
        self.set_mode(mode)

    def _goal_lost(self, others: dict[RobotId, PeerState]) -> str | None:
        """Why our goal is no longer ours to go for ("swept", "taken" by a lower id), or None."""
        goal = self.goal
        if goal is None:
            return "released"
        if not any(self.model.is_uncovered(n) for n in neighbours4(goal)):
            return "swept"  # someone swept the region meanwhile
        if any(p.goal == goal and r < self.robot for r, p in others.items()):
            return "taken"
        return None

    def _follow(self, others: dict[RobotId, PeerState], occupied: set[Cell]) -> Step | None:
        why = self._goal_lost(others) if self.mode == Mode.BACKTRACKING else None
        if why is not None:
            self.event("goal_lost", goal=self.goal)
            if why == "taken":
                self.back_off(self.tick)
            self.release_goal()
            self.set_mode(Mode.IDLE)
            self.checked_version = (-1, ())
            return None
        if self.route_index >= len(self.route):
            return self._arrive(others)
        step = self.route[self.route_index]
        if step.cell == self.cell or step.cell not in occupied:
            return step
        self.blocked_ticks += 1
        self.waits += 1
        blocker = next((r for r, p in others.items() if p.cell == step.cell), None)
        self._resolve_block(blocker, others, occupied)
        return None

    def _arrive(self, others: dict[RobotId, PeerState]) -> Step | None:
        if self.mode == Mode.YIELDING:
            peer = others.get(self.yield_from) if self.yield_from is not None else None
            if peer is not None and self.cell in peer.ahead:
                # the other robot changed its path: step aside again
                self.yield_from = None
                self.set_mode(Mode.IDLE)
                return None
            if (
                peer is not None
                and peer.mode in _BUSY
                and self.hold_ticks < 2 * self.patience_ticks
            ):
                self.hold_ticks += 1
                return None
            self.yield_from = None
            self.set_mode(Mode.IDLE)
            self.checked_version = (-1, ())
            return None
        # reached the goal: a new boustrophedon region starts here
        self.event("arrived", goal=self.goal)
        self.release_goal()
        self.route, self.route_index = [], 0
        self.regions += 1
        self.set_mode(Mode.SWEEPING)
        return None

    def _resolve_block(
        self, blocker: RobotId | None, others: dict[RobotId, PeerState], occupied: set[Cell]
    ) -> None:
        """Bounded wait, then yield (head-on, higher id) or re-plan around the blocker."""
        patience = self.patience_ticks
        if self.blocked_ticks < patience:
            return
        peer = others.get(blocker) if blocker is not None else None  # None: a body, not a peer
        head_on = (
            peer is not None
            and blocker is not None
            and peer.mode in _BUSY
            and self.cell in peer.ahead[: self.ahead_cells]
        )
        if head_on and self.robot > blocker:
            if self._start_yield(blocker, others, occupied):
                return
        if self.blocked_ticks >= 2 * patience and self.mode == Mode.YIELDING:
            # blocked while stepping aside (e.g. by another yielding robot): stop and stand
            self.event("yield_blocked", blocker=blocker)
            self.yield_from = None
            self.blocked_ticks = 0
            self.route, self.route_index = [], 0
            self.set_mode(Mode.IDLE)
            self.checked_version = (-1, ())
            return
        if self.blocked_ticks >= 2 * patience and self.mode == Mode.BACKTRACKING:
            self.event("replan_blocked", blocker=blocker, goal=self.goal)
            goal = self.goal
            self.release_goal()
            if self.blocked_ticks >= 4 * patience and goal is not None:
                # skip it for a while, longer each time (exponential backoff), so that a robot
                # that stands nearer (e.g. the one blocking the only corridor) can take it
                tries = self.giveups[goal] = self.giveups.get(goal, 0) + 1
                self.avoid_goals[goal] = self.tick + 8 * patience * 2 ** min(tries, 6)
            self.blocked_ticks = 0 if self.blocked_ticks >= 4 * patience else self.blocked_ticks
            begin_backtrack(self, others, occupied)
            # if still blocked, the counter keeps running until the goal is given up

    def _maybe_yield(self, others: dict[RobotId, PeerState], occupied: set[Cell]) -> bool:
        """An idle robot on a working robot's path steps aside."""
        for r, p in others.items():
            if (
                # yielding robots give way to each other by id, or two of them circle forever
                (p.mode == Mode.BACKTRACKING or (p.mode == Mode.YIELDING and r < self.robot))
                and self.cell in p.ahead
            ):
                return self._start_yield(r, others, occupied)
        return False

    def _start_yield(
        self, blocker: RobotId, others: dict[RobotId, PeerState], occupied: set[Cell]
    ) -> bool:
        peer = others[blocker]
        with self.passable(occupied) as passable:
            cells = find_sidestep(passable, self.cell, {peer.cell, *peer.ahead})
        if not cells:
            return False
        self.yields += 1
        self.event("yield", to=blocker, target=cells[-1])
        self.release_goal()
        self.yield_from = blocker
        self.hold_ticks = 0
        self.blocked_ticks = 0
        self.start_route([self.cell, *cells], Mode.YIELDING)
        return True

    def release_goal(self) -> None:
        if self.goal is not None:
            self.goal = None
            self.claim_path = ()
            self.claim_changed = True

    # -- moving -----------------------------------------------------------------------------

    def _enter(self, cell: Cell, step: Step | None) -> None:
        if step is None or step.cell != cell:  # the world moved us somewhere unplanned
            step = Step(
                cell=cell,
                point=(float(cell[0]), float(cell[1])),
                length=segment_distance(self.cell, cell),
                waypoint=0,
            )
        if self.mode in _BUSY and 0 < step.waypoint < len(self.waypoints):
            beta = segment_heading(self.waypoints[step.waypoint - 1], self.waypoints[step.waypoint])
        else:
            beta = segment_heading(self.cell, cell)
        self.turn_total += abs(wrap_angle(beta - self.heading))  # Eq. 6
        self.heading = beta
        self.last_step = (cell[0] - self.cell[0], cell[1] - self.cell[1])
        self.cell = cell
        self.point = step.point
        self.path_length += step.length
        self.model.mark_covered(cell)
        self.trail.append(cell)
        del self.trail[:-TRAIL]
        self.blocked_ticks = 0
        if self.mode in _BUSY and self.route:
            self.route_index += 1

    def _advance_in_place(self, step: Step) -> None:
        self.point = step.point
        self.path_length += step.length
        self.blocked_ticks = 0
        self.route_index += 1

    # -- bookkeeping ------------------------------------------------------------------------

    def set_mode(self, mode: Mode) -> None:
        if mode != self.mode:
            self.event("mode", frm=self.mode.value, to=mode.value)
            self.mode = mode
            if mode == Mode.IDLE:
                self.idle_since = self.tick
            elif mode == Mode.SWEEPING:
                self.claims_lost = 0
            if mode != Mode.IDLE:
                self.settled = False

    def event(self, kind: str, **fields: object) -> None:
        self.events.append({"tick": self.tick, "robot": self.robot, "event": kind, **fields})
