"""Who the monitor waits for, and until when: the roster, the join clock, each robot's status.

A robot on the roster that the world has not placed by the join timeout is `absent`: the run
goes on without it, and result.json lists it (sim_world/monitor_result.py). Pure:
`MonitorCore` (sim_world/monitor_core.py) passes the clock in.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from agents.core.grid import RobotId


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
