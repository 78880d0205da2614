"""Who the monitor waits for, and until when: the roster, the join clock, each robot's status,
and the messages of robots the world has not named yet (held until it does).

A robot on the roster that the world has not placed by the join timeout is `absent`: the run
goes on without it, and result.json lists it (sim_world/monitor_result.py). Pure:
`MonitorCore` (sim_world/monitor_core.py) passes the clock in.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass

from agents.core.grid import RobotId
from bus.schemas import GoalClaim, Pose, Status

UNKNOWN_ROBOT = "unknown_robot"  # a robot the world never named (its messages held, then lost)
MAX_HELD_UNKNOWN = 256  # messages of robots the world has not named yet, held at most


def roster_of(ids: tuple[int, ...], team_size: int) -> frozenset[RobotId]:
    """`ids` (a --roster), else 1..`team_size`, as the world enrolls them; empty: anybody."""
    return frozenset(ids) if ids else frozenset(range(1, team_size + 1))


@dataclass(slots=True)
class JoinClock:
    """When robots may join (the world answered, or a restarted monitor rebuilt its model) and
    when one not joined by then is absent. A monitor started mid-run counts from the start of
    the world's clock (its log's `elapsed_s`) when that is sooner."""

    timeout_s: float
    mid_run: bool = False
    opened_at: float | None = None
    world_began: float | None = None

    def open(self, now: float) -> None:
        if self.opened_at is None:
            self.opened_at = now

    def world_clock(self, now: float, elapsed_s: float) -> None:
        """A world log: its clock has run `elapsed_s` by `now`."""
        if elapsed_s > 0:
            began = now - elapsed_s
            self.world_began = began if self.world_began is None else min(began, self.world_began)

    def closes_at(self) -> float | None:
        """None while robots cannot join yet."""
        if self.opened_at is None:
            return None
        close = self.opened_at + self.timeout_s
        if self.mid_run and self.world_began is not None:
            close = min(close, self.world_began + self.timeout_s)
        return close

    def over(self, now: float) -> bool:
        close = self.closes_at()
        return close is not None and now >= close


def absent_note(missing: Iterable[RobotId], timeout_s: float) -> str:
    ids = list(missing)
    return (
        f"robot{'s' if len(ids) > 1 else ''} {', '.join(map(str, ids))} did not join within "
        f"{timeout_s:g} s: absent, the team goes on"
    )


class UnnamedHeld:
    """A robot the world has not told us of yet (it joined since we asked): its messages wait,
    a bounded number, until the world's info or log names it; a robot the world never names
    (not on its roster, a phantom) is never believed. What is let go is counted in `dropped`."""

    def __init__(self, dropped: Counter[str]) -> None:
        self.dropped = dropped  # the core's
        self._held: dict[RobotId, list[Pose | GoalClaim | Status]] = {}

    def __bool__(self) -> bool:
        return bool(self._held)

    def hold(self, msg: Pose | GoalClaim | Status) -> None:
        held = self._held.setdefault(msg.robot, [])
        held.append(msg)
        if sum(len(h) for h in self._held.values()) > MAX_HELD_UNKNOWN:
            busiest = max(self._held, key=lambda r: len(self._held[r]))
            self._held[busiest].pop(0)
            self.dropped[UNKNOWN_ROBOT] += 1
            if not self._held[busiest]:
                del self._held[busiest]

    def release(self, robot: RobotId) -> list[Pose | GoalClaim | Status]:
        """`robot` is named: its messages held, in the order they came."""
        return self._held.pop(robot, [])
