"""Lockstep: every robot steps on the world's ticks (docs/design.md section 6).

Tick t, all message-driven:

1. `Tick(t)` from the world: publish `Pose(t)` and decide at once. What the peers sensed and
   where they went in tick t-1 came with their `Reserve(t-1)`, so every robot decides on the
   same M; publish `Reserve(t)` (next cell, goal, and what the pose says) and, when the claim
   changed, `GoalClaim`.
2. Once every `Reserve(t)` is in, commit: settle the tick (`agents.core.priority.settle_tick`:
   the lowest bid, then the lowest id, wins each contested goal, the lowest id each contested
   cell). The world settles the same reservations by the same rule, so the committed move is not
   sent (`committed_move`).
3. `Tick(t+1)` tells every robot's outcome of tick t (`Tick.moved`): ours is taken in, then the
   new tick. A tick that comes while a peer's `Reserve(t)` is still missing is held for it a
   moment (`late_reserve_s`: one router may pass a reservation on just after the tick it caused),
   then closes the tick on what we have. When a tick tells nothing certain of our move (a later
   tick, after a lost one; a restarted world), the world is asked (`MoveRequest` on world/move,
   answered from its memory) and what arrives meanwhile is held until the answer is in.

A peer that misses the phase deadline (`phase_timeout_s`) is left out of it: the others keep its
last cell as occupied. Our pose and reservation are sent again until the tick ends, so that a
lost message delays a tick and never stalls it: every `resend_s`, or every `RESEND_TICKS` of the
team's recent tick time when the team ticks slower than that (a re-send of a tick that is only
slow loads every peer in reach for nothing), and at least twice within a phase timeout.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from agents.core.grid import Cell, RobotId
from agents.core.priority import settle_tick
from agents.protocol_near import NearView
from agents.states import Mode, Phase
from bus.plausibility import IMPLAUSIBLE, RESYNC, STALE, inc_plausible, jump_plausible
from bus.schemas import WORLD_ID, Message, MoveReply, MoveRequest, Pose, Reserve, Tick

if TYPE_CHECKING:
    from agents.protocol import RobotProtocol


SEQ_PER_TICK = 16  # a robot sends a few messages a tick (pose, reserve, claims, status)
RESEND_TICKS = 2.0  # re-send after this many of the team's recent tick times, if above resend_s
PACE_WEIGHT = 0.2  # the weight of the newest tick time in `tick_pace` (a moving average)


class LockstepRules:
    """The lockstep half of a `RobotProtocol`: ticks, settling, held ticks, asking the world."""

    def __init__(self, protocol: RobotProtocol) -> None:
        self.p = protocol
        self.world_inc = -1  # the world whose ticks we follow
        self.committed_move: MoveRequest | None = None
        self._committed_world = -1  # the world of the tick the committed move is for
        self._proposals: dict[RobotId, Reserve] = {}  # the peers' latest reservations
        # a peer's reservation of a later tick that came while we still settle the current one
        # (over several routers it can overtake another peer's of the current tick)
        self._early: dict[RobotId, Reserve] = {}
        self._resend: list[Message] = []  # this tick's pose and reservation
        self._sent_at = 0.0
        self._held: tuple[Tick, float] | None = None  # a tick that came before a reservation
        self._asked: MoveRequest | None = None  # the move the world is asked about
        self._tick_at = 0.0  # when we last took in a tick of the world we follow
        self.tick_pace: float | None = None  # the recent time between two ticks in a row
        self._paced = -1  # the last tick counted in it
        self._behind = 0  # ticks refused as stale since then (a forged world or tick ahead?)
        o = protocol.options
        self.near = NearView(protocol.robot, o.zone_cells) if o.near else None

    # -- what comes in ----------------------------------------------------------------------

    def handle(self, msg: Message, now: float) -> None:
        if isinstance(msg, Tick):
            self._on_tick(msg, now)
        elif isinstance(msg, Reserve) and self.p.is_fresh(msg, now, extra_slack=self._quiet(msg)):
            self._on_reserve(msg, now)
        # poses and claims are for the monitor and other observers: the reservations say it all
        if self._held is not None and self.p.phase is not Phase.HOLDING_TICK:
            self._release_held(now)  # the reservations it waited for are in

    def _quiet(self, res: Reserve) -> int:
        """Near exchange: how far a peer's seq may have run while it was out of reach (at most
        SEQ_PER_TICK for each tick since its last reservation we took, up to the next tick)."""
        if self.near is None or res.tick > self.p.tick + 1:
            return 0
        last = self._proposals.get(res.robot)
        return SEQ_PER_TICK * max(0, res.tick - (last.tick if last is not None else 0))

    def poll(self, now: float) -> None:
        p, o = self.p, self.p.options
        if self._held is not None and now - self._held[1] >= o.late_reserve_s:
            self._release_held(now)
        if self._resend and now - self._sent_at >= self.resend_after:
            # a lost message must not stall a tick: our pose and reservation of this tick again
            # (same seq: whoever has them drops the copies), until the next tick starts
            self._sent_at = now
            for msg in self._resend:
                p.send(msg)
        if p.phase in (Phase.RESERVES, Phase.HOLDING_TICK) and now - p.phase_since > (
            o.phase_timeout_s
        ):
            self._close_phase(now, "phase_timeout")
            if self._held is not None:
                self._release_held(now)

    @property
    def resend_after(self) -> float:
        """How long our pose and reservation of this tick wait for the tick to end before they
        go out again: `resend_s`, or longer when the team ticks slower (never past half the
        phase timeout, so that a lost copy is sent again before a peer leaves us out)."""
        o = self.p.options
        slow = RESEND_TICKS * self.tick_pace if self.tick_pace is not None else 0.0
        return min(max(o.resend_s, slow), max(o.resend_s, o.phase_timeout_s / 2))

    def next_deadline(self) -> float | None:
        """When `poll` next has something to do here (None: nothing until a message comes)."""
        p, o = self.p, self.p.options
        due = []
        if self._held is not None:
            due.append(self._held[1] + o.late_reserve_s)
        if self._resend:
            due.append(self._sent_at + self.resend_after)
        if p.phase in (Phase.RESERVES, Phase.HOLDING_TICK):
            due.append(p.phase_since + o.phase_timeout_s)
        return min(due, default=None)

    def move_answered(self, reply: MoveReply, now: float) -> None:
        """The world's outcome of our move: from the in-process world, or the answer to asking."""
        p = self.p
        if p.phase is Phase.MOVING and reply.tick == p.tick and self.committed_move is not None:
            self.committed_move = None
            p.moved(reply)
        elif p.phase is Phase.ASKING_WORLD:
            asked, self._asked = self._asked, None
            if asked is not None and reply.tick == p.tick:
                p.moved(reply)
            else:  # we rejoined meanwhile: the answer is of no use, the held messages are
                p.goto(Phase.WAIT_TICK)
            p.release_backlog(now)

    def decided(self, pose: Pose, now: float) -> None:
        p = self.p
        assert p.my_reserve is not None
        self._resend, self._sent_at = [pose, p.my_reserve], now
        for r, res in self._early.items():
            if (old := self._proposals.get(r)) is None or res.tick > old.tick:
                self._proposals[r] = res
        self._early.clear()
        near = self.near
        pool = p.expected if near is None or near.reach is None else p.expected & near.reach
        proposals = self._proposals
        p.waiting = {r for r in pool if (res := proposals.get(r)) is None or res.tick != p.tick}
        self._try_commit(now)

    def reserving(self, nxt: Cell | None) -> None:
        pass  # free mode's business

    def rejoined(self, now: float) -> None:
        p = self.p
        self.committed_move = None
        self._resend = []
        if p.phase is Phase.ASKING_WORLD:
            self._asked = None  # the answer, when it comes, only releases what is held
        elif p.phase is not Phase.CATCHING_UP:
            p.goto(Phase.WAIT_TICK)
            if self._held is not None:
                self._release_held(now)

    # -- ticks ------------------------------------------------------------------------------

    def _on_tick(self, tick: Tick, now: float) -> None:
        p = self.p
        if tick.robot != WORLD_ID or not self._believe(tick, now):
            return
        p.last_tick_at = now
        if self._hold_early(tick, now):
            return
        if self.near is not None and tick.inc >= self.world_inc and tick.tick > p.tick:
            self.near.take_tick(tick, p.planner)  # where the peers are, before we sense
        if p.phase is Phase.MOVING and not self._settle_move(tick, now):
            return  # held until the world has told us what became of our move
        self._take_tick(tick, now)

    def _believe(self, tick: Tick, now: float) -> bool:
        """Plausibility (docs/security.md): a world's incarnation not from the future, a tick
        not further ahead of ours than the bound allows for the time since the last one. A
        world that keeps ticking behind the one we follow for `resync_s` (the one ahead was
        forged, or is gone) is followed again."""
        p, b = self.p, self.p.bounds
        if tick.inc > self.world_inc and not inc_plausible(tick.inc, p.wall_ms(now), b):
            p.not_believed(IMPLAUSIBLE)
            return False
        ahead, since = tick.tick - p.tick, now - self._tick_at
        if self.world_inc >= 0 and tick.inc >= self.world_inc and ahead > 0:
            if not jump_plausible(ahead, since, b.tick_slack, b.tick_rate):
                p.not_believed(IMPLAUSIBLE)
                return False
        if tick.inc < self.world_inc or (tick.inc == self.world_inc and tick.tick < p.tick):
            self._behind += 1
            if self._behind < b.resync_refusals or now - self._tick_at < b.resync_s:
                p.not_believed(STALE)  # a replaced world, a late copy: dropped
                return False
            self._resync(tick)
            p.not_believed(RESYNC)
        self._behind = 0
        if ahead == 1 and tick.inc == self.world_inc and tick.tick > self._paced:
            self._paced = tick.tick  # the time one tick takes the team (a held tick counts once)
            pace = self.tick_pace
            self.tick_pace = since if pace is None else pace + PACE_WEIGHT * (since - pace)
        self._tick_at = now
        return True

    def _resync(self, tick: Tick) -> None:
        """Follow `tick`'s world from its tick on: the one we followed was not the world."""
        p = self.p
        p.event("world_resync", tick=tick.tick, inc=tick.inc)
        self.world_inc = tick.inc
        self.committed_move = None
        self._held = None
        p.planner.tick = tick.tick - 1
        if p.phase in (Phase.RESERVES, Phase.HOLDING_TICK, Phase.MOVING):
            p.goto(Phase.WAIT_TICK)

    def _hold_early(self, tick: Tick, now: float) -> bool:
        """A tick of our world that closes the tick we are still settling (a peer's reservation
        is missing) waits for that reservation, `late_reserve_s` at most."""
        p = self.p
        if self._held is not None:
            held = self._held[0]
            if tick.inc == held.inc and tick.tick <= held.tick:
                return True  # the held tick again
            self._release_held(now)  # a newer one: the world is not waiting for us
        if not (tick.inc == self.world_inc and tick.tick > p.tick and p.phase is Phase.RESERVES):
            return False
        if p.options.late_reserve_s <= 0:  # no wait: the tick closes ours at once
            self._close_phase(now, "tick_closed")
            return False
        self._held = (tick, now)
        p.goto(Phase.HOLDING_TICK)
        return True

    def _release_held(self, now: float) -> None:
        """Take the held tick in: the world settled our tick, so do we, on the reservations we
        have (none missing, or `late_reserve_s` passed)."""
        assert self._held is not None
        tick, self._held = self._held[0], None
        if self.p.phase is Phase.HOLDING_TICK:
            self._close_phase(now, "tick_closed")
        self._on_tick(tick, now)

    def _settle_move(self, tick: Tick, now: float) -> bool:
        """What `tick` says of the move we committed to. False: it says nothing certain, so the
        world is asked, and `tick` waits until the answer is in.

        (The world repeating our tick misses a reservation, ours or a peer's: ours goes out
        again on the clock.)"""
        p = self.p
        move, inc = self.committed_move, self._committed_world
        assert move is not None
        if tick.inc < inc or (tick.inc == inc and tick.tick <= move.tick):
            return True  # a replaced world's tick, or ours again: both are ignored
        self.committed_move = None
        if tick.inc == inc and tick.tick == move.tick + 1:
            reply = next(
                (m for m in tick.moved if m.robot == move.robot and m.tick == move.tick), None
            )
            if reply is None:  # the world closed the tick before our reservation arrived
                reply = MoveReply(
                    robot=move.robot,
                    seq=0,
                    tick=move.tick,
                    granted=False,
                    cell=move.src,
                    reason="the tick closed without our reservation",
                )
            p.moved(reply)
            return True
        # a tick missed in between (it told our outcome), or a world restarted since our move
        p.goto(Phase.ASKING_WORLD)
        p.hold_backlog(tick)
        self._asked = move
        p.send(move)
        return False

    def _take_tick(self, msg: Tick, now: float) -> None:
        p = self.p
        if msg.inc < self.world_inc:
            return  # a world that has been replaced
        if msg.inc > self.world_inc:
            if self.world_inc >= 0:  # the world restarted: its clock starts again
                p.event("world_restarted", tick=msg.tick)
                p.planner.tick = min(p.tick, msg.tick - 1)
                p.goto(Phase.WAIT_TICK)
            self.world_inc = msg.inc
        if msg.tick <= p.tick:
            return
        if p.phase is not Phase.WAIT_TICK:
            p.event("tick_overrun", phase=p.phase.value)
            p.goto(Phase.WAIT_TICK)
        if p.robot not in msg.robots:
            p.planner.tick = msg.tick
            if p.holds_token:  # fenced, we expect to be left out: that is no news
                p.excluded_ticks += 1
            return
        if self.near is not None:
            self.near.take_tick(msg, p.planner)  # if _on_tick has not already
            self.near.yield_claim(p.planner)
        p.begin_tick(msg.tick, {r for r in msg.robots if r != p.robot}, now)

    # -- reservations -----------------------------------------------------------------------

    def _on_reserve(self, msg: Reserve, now: float) -> None:
        p = self.p
        if self.near is not None and msg.tick <= p.tick and not self.near.in_reach(msg.robot):
            return  # heard on a zone we listen to, but not in reach: not ours to settle on
        settling = p.phase in (Phase.RESERVES, Phase.HOLDING_TICK)
        current = self._proposals.get(msg.robot)
        if settling and msg.tick > p.tick and current is not None and current.tick == p.tick:
            self._early[msg.robot] = msg  # the current one still counts for this tick
            return
        self._proposals[msg.robot] = msg
        if msg.tick == p.tick and settling:
            p.waiting.discard(msg.robot)
            self._try_commit(now)
        elif msg.tick == p.tick or (msg.tick < p.tick and self.near is None):
            # late: we settled that tick without it; what it says of the peer still holds
            self._take_reserve(msg, None)

    def _close_phase(self, now: float, why: str) -> None:
        """Leave the peers we still wait for out of this tick, and commit without them."""
        p = self.p
        missing = set(p.waiting)
        if missing:
            p.event(why, phase=Phase.RESERVES.value, missing=sorted(missing))
            p.expected -= missing
            p.waiting.clear()
            self._try_commit(now)

    def _try_commit(self, now: float) -> None:
        p = self.p
        if p.phase not in (Phase.RESERVES, Phase.HOLDING_TICK) or p.waiting:
            return
        self._commit()
        p.goto(Phase.MOVING)
        p.phase_since = now

    def _commit(self) -> None:
        p = self.p
        planner = p.planner
        assert p.my_reserve is not None
        near = self.near
        pool = planner.team if near is None or near.reach is None else planner.team & near.reach
        proposals = self._proposals
        reserves = {
            r: res
            for r in sorted(pool)
            if (res := proposals.get(r)) is not None and res.tick == p.tick
        }
        reserves[p.robot] = p.my_reserve
        positions = {r: peer.cell for r, peer in planner.peers.items()}
        positions.update((r, res.cell) for r, res in reserves.items())
        # the world settles it alike (sim_world.world_core, sim_world.world_near)
        if near is not None:
            lost, granted, winner = near.settle(positions, reserves)
        else:
            goal_winners, granted = settle_tick(positions, reserves)
            lost = frozenset(
                r
                for r, res in reserves.items()
                if r != p.robot and res.goal is not None and goal_winners.get(res.goal) != r
            )
            if planner.goal is not None and goal_winners.get(planner.goal) != p.robot:
                lost |= {p.robot}
            winner = goal_winners.get(planner.goal) if planner.goal is not None else None
        for r, res in reserves.items():
            if r != p.robot:
                self._take_reserve(res, granted.get(r))
                if r in lost:
                    peer = planner.peers[r]
                    peer.goal, peer.mode = None, Mode.IDLE  # it lost its claim: it re-plans
        if planner.goal is not None and p.robot in lost:
            planner.lose_claim(winner)
        dst = granted.get(p.robot)
        intent = planner.intent
        held = near is not None and near.holding and p.robot not in lost  # a new claim: we wait
        if intent is not None and dst is None and intent.cell != planner.cell and not held:
            planner.drop_step()
        self.committed_move = p.make_move(dst)
        self._committed_world = self.world_inc

    def _take_reserve(self, res: Reserve, dst: Cell | None) -> None:
        """A peer's Reserve of tick t, once that tick is settled (`dst`: where the tick's
        resolution sent it; None: it stays)."""
        self.p.planner.peer_reserved(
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
