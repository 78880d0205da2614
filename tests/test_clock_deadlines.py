"""The protocol's `next_deadline`: a shell that polls only then, and after every message, misses
nothing (agents.robot_node sleeps until it instead of polling every few milliseconds).

Both checks run a lockstep team on the scheduler with the cores the processes run, losing a
share of the poses and reservations, so that re-sends, held ticks and phase timeouts happen.
"""

from __future__ import annotations

import random

import pytest

from agents.options import RobotOptions
from bus.chaos_config import ChaosConfig
from bus.schemas import Message, WorldLog
from deploy.scenario import build_scenario
from sim_world.maps import reachable_mask
from sim_world.scheduler import Chaos, RobotPeer, Scheduler, SeededLatency, WorldPeer, join
from sim_world.world_core import WorldCore, WorldOptions

CAP_S = 0.25  # the longest a lockstep robot process's clock sleeps


class CheckedPeer(RobotPeer):
    """Polled every 10 ms; a poll before the deadline the protocol gave must do nothing."""

    def __init__(self, core, events: list[dict]) -> None:  # type: ignore[no-untyped-def]
        super().__init__(core, lockstep=True, period_s=0.01, first_poll_s=0.01, events=events)
        self.early = self.due = 0
        self._held: list[Message] = []

    def poll(self, now: float) -> None:
        core = self.core
        due = core.next_deadline(now)
        before = (core.phase, core.holds_token, core.rejoin_due, len(self.events))
        super().poll(now)
        out = core.drain_outbox()
        self._held += out
        if due is not None and now >= due:
            self.due += 1
            return
        self.early += 1
        after = (core.phase, core.holds_token, core.rejoin_due, len(self.events))
        assert after == before and not out, f"robot {self.robot} acted at {now} before {due}"

    def drain(self) -> list[Message]:
        out, self._held = self._held + self.core.drain_outbox(), []
        return out


class DeadlinePeer(RobotPeer):
    """Polled as the robot process polls: at the protocol's deadline, `CAP_S` at most, and
    sooner when a message brings the deadline forward."""

    def __init__(self, core, events: list[dict]) -> None:  # type: ignore[no-untyped-def]
        super().__init__(core, lockstep=True, period_s=CAP_S, first_poll_s=0.0, events=events)
        self.polls = 0
        self.sooner = 0  # polls a deadline brought before the cap

    def _arm(self, now: float) -> None:
        due = self.core.next_deadline(now)
        if due is not None and max(due, now + 0.001) < self._next_poll:
            self._next_poll = max(due, now + 0.001)
            self.sooner += 1

    def deliver(self, msg: Message, now: float) -> None:
        super().deliver(msg, now)
        self._arm(now)

    def poll(self, now: float) -> None:
        self.polls += 1
        super().poll(now)  # the next poll at now + CAP_S ...
        self._arm(now)  # ... or at the deadline, if sooner


def _team(peer_class, *, seed: int, drop: float):  # type: ignore[no-untyped-def]
    scenario = build_scenario("fig5", robots=4, placement="random", seed=seed)
    starts = list(scenario.starts)
    world = WorldCore(
        scenario.grid_map, WorldOptions(expected_robots=len(starts), monitor_wait_s=0), inc=1, now=0
    )
    rng = random.Random(seed)
    chaos = ChaosConfig(drop=drop, families=frozenset({"pose", "reserve"}))
    policy = Chaos(SeededLatency(rng, (0.002, 0.02)), chaos, rng)
    scheduler = Scheduler(policy)
    events: list[dict] = []
    options = RobotOptions()
    robots = [
        scheduler.add(peer_class(join(world, r, s, options), events))
        for r, s in enumerate(starts, start=1)
    ]
    visited = set(starts)

    def logged(log: WorldLog) -> None:
        assert not log.refused, f"tick {log.tick}: refused {log.refused} {log.reasons}"
        visited.update((dr, dc) for _, _, _, dr, dc in log.moves)

    scheduler.add(WorldPeer(world, on_log=logged))
    done = scheduler.run(
        until=lambda: world.tick >= 3000 or all(p.core.finished for p in robots), limit_s=600
    )
    assert done and world.tick < 3000, f"the team is not done at tick {world.tick}"
    reachable = reachable_mask(scenario.grid_map.free, starts)
    assert visited == {(int(r), int(c)) for r, c in zip(*reachable.nonzero(), strict=True)}
    return robots, scheduler.now, policy


@pytest.mark.parametrize("seed", [1, 2])
def test_a_poll_before_the_deadline_does_nothing(seed: int) -> None:
    robots, _, policy = _team(CheckedPeer, seed=seed, drop=0.1)
    assert policy.stats["reserve"]["dropped"] > 20  # re-sends and timeouts did happen
    assert sum(p.early for p in robots) > 10 * sum(p.due for p in robots)
    assert sum(p.due for p in robots) > 0


@pytest.mark.parametrize("seed", [1, 2])
def test_a_team_polled_only_at_its_deadlines_covers_the_floor_through_losses(seed: int) -> None:
    robots, elapsed, policy = _team(DeadlinePeer, seed=seed, drop=0.1)
    assert policy.stats["reserve"]["dropped"] > 20
    polls = sum(p.polls for p in robots)
    assert polls < len(robots) * elapsed / 0.05  # fewer than a clock of 50 ms would make
    assert sum(p.sooner for p in robots) > polls / 2  # the deadlines, not the cap, drove them
