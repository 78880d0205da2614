"""Free mode: each robot steps on its own clock (docs/design.md section 6).

A step starts every `step_period_s`: the robot publishes its pose, decides on what its peers' latest
poses, claims and reservations say, and publishes its reservation; after `window_fraction` of
the period it settles its step from the reservations it has heard of by then
(`FreeRules.blocked`) and asks the world to make it (`MoveRequest` on world/move). A claim is
settled when it is seen: a lower id's claim on our goal makes us plan again.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from agents.core.grid import Cell
from agents.planner import NOWHERE
from agents.states import Phase
from bus.schemas import GoalClaim, Message, MoveReply, Pose, Reserve

if TYPE_CHECKING:
    from agents.protocol import RobotProtocol


class FreeRules:
    """The free-mode half of a `RobotProtocol`: steps on the clock, reservations by timing."""

    world_inc = -1  # no world clock to follow
    committed_move = None  # every move is sent

    def __init__(self, protocol: RobotProtocol) -> None:
        self.p = protocol
        self._next_step_at = -1e9
        self._step_started = 0.0
        # (cell, next) of our reservations, and when the step that began this run of them began
        self._reserving: tuple[Cell, Cell | None, float] = (NOWHERE, None, 0.0)

    def handle(self, msg: Message, now: float) -> None:
        p = self.p
        if isinstance(msg, Pose):
            if p.is_fresh(msg, now):
                self._on_pose(msg, now)
        elif isinstance(msg, Reserve):
            if p.is_fresh(msg, now):
                self._on_reserve(msg, now)
        elif isinstance(msg, GoalClaim) and p.is_fresh(msg, now):
            p.planner.peer(msg.robot, msg.path[0] if msg.path else None).goal = msg.goal

    def poll(self, now: float) -> None:
        p, o = self.p, self.p.options
        if p.phase is Phase.WAIT_TICK and now >= self._next_step_at:
            self._step_started = now
            self._next_step_at = now + o.step_period_s
            recent = now - o.peer_timeout_s
            # every peer's latest pose stands in for its pose of this step
            peers = {r for r in p.planner.peers if r in p.wire and p.wire[r].pose_at >= recent}
            p.begin_tick(p.tick + 1, peers, now)
        elif p.phase is Phase.RESERVES:
            self._try_commit(now)

    def next_deadline(self) -> float | None:
        """When `poll` next has something to do here: the next step, the window's end."""
        p, o = self.p, self.p.options
        if p.phase is Phase.WAIT_TICK:
            return self._next_step_at
        if p.phase is Phase.RESERVES:
            return self._step_started + o.window_fraction * o.step_period_s
        return None

    def move_answered(self, reply: MoveReply, now: float) -> None:
        if self.p.phase is Phase.MOVING and reply.tick == self.p.tick:
            self.p.moved(reply)

    def decided(self, pose: Pose, now: float) -> None:
        pass  # the reservation window closes on the clock

    def reserving(self, nxt: Cell | None) -> None:
        cell = self.p.planner.cell
        if (cell, nxt) != self._reserving[:2]:
            self._reserving = (cell, nxt, self._step_started)

    def rejoined(self, now: float) -> None:
        if self.p.phase is not Phase.CATCHING_UP:
            self.p.goto(Phase.WAIT_TICK)

    # -- the peers --------------------------------------------------------------------------

    def _on_pose(self, msg: Pose, now: float) -> None:
        p = self.p
        peer = p.planner.peer(msg.robot, msg.cell)
        wire = p.wire_of(msg.robot)
        peer.cell = msg.cell
        peer.mode = msg.mode
        peer.goal = msg.goal
        peer.settled = msg.settled
        wire.pose_at = now
        p.planner.learn_from(peer, msg.tick, msg.cell, msg.trail, msg.obstacles)

    def _on_reserve(self, msg: Reserve, now: float) -> None:
        p = self.p
        peer = p.planner.peer(msg.robot, msg.cell)
        wire = p.wire_of(msg.robot)
        wire.reserve, wire.reserve_at = msg, now
        peer.ahead, peer.reserved = msg.ahead, (msg.cell, msg.next)
        if msg.tick >= peer.pose_tick:
            peer.cell = msg.cell  # where it stands now, possibly since after its last pose

    # -- committing -------------------------------------------------------------------------

    def _try_commit(self, now: float) -> None:
        p = self.p
        if now - self._step_started < p.options.window_fraction * p.options.step_period_s:
            return
        self._commit(now)
        p.goto(Phase.MOVING)
        p.phase_since = now

    def _commit(self, now: float) -> None:
        """Claims are settled when they are seen (a lower id's claim on our goal makes us plan
        again at the next step); the cell is ours unless `blocked` says otherwise."""
        p = self.p
        planner = p.planner
        for r, peer in planner.peers.items():
            if planner.goal is not None and peer.goal == planner.goal and r < p.robot:
                planner.lose_claim(r)
        dst = None
        intent = planner.intent
        if intent is not None and intent.cell != planner.cell:
            if self.blocked(intent.cell, now):
                planner.drop_step()
            else:
                dst = intent.cell
        p.send(p.make_move(dst))

    def blocked(self, dst: Cell, now: float) -> bool:
        """A peer wins `dst` if it stands there, or holds a live reservation of it that comes
        from a lower id, or that arrived before our step began (it may be moving already). Not
        if that peer renewed it a step period after we started to reserve `dst`: by then it had
        heard of ours, and a higher id gives way to a lower one, so it is waiting for us
        (without this rule two robots that each heard the other first would wait for each
        other for good)."""
        p, o = self.p, self.p.options
        mine_at = self._step_started
        _, _, since = self._reserving
        for r, peer in p.planner.peers.items():
            if peer.cell == dst:
                return True
            wire = p.wire.get(r)
            res = wire.reserve if wire is not None else None
            if wire is None or res is None or res.next != dst:
                continue
            # a reservation holds until a later one replaces it, or a later pose shows that the
            # peer left the cell it reserved from (however slow it is), or the peer falls
            # silent; a later pose from the same cell arrives before the reservation that goes
            # with it as often as after
            live = (
                not (peer.pose_tick > res.tick and peer.cell != res.cell)
                and now - wire.reserve_at < o.peer_timeout_s
            )
            if live:
                waits_for_us = wire.reserve_at >= since + o.step_period_s
                if r < p.robot or (wire.reserve_at <= mine_at and not waits_for_us):
                    return True
        return False
