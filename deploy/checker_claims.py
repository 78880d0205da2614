"""Who holds which goal when: the bookkeeping of the checker's ``double_goal`` invariant.

A claim holds from the robot's claim until its release, its next claim or its ``lost`` event;
a robot that comes back on the same Zenoh session (a zombie) holds its old claim again; stale
claim events (lower ``(inc, seq)`` than one already applied) are ignored. See
`deploy.checker_rules` for the events that claim and release.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

from agents.core.grid import Cell


@dataclass(slots=True)
class _Claim:
    goal: Cell
    since: int


@dataclass(slots=True)
class ClaimTracker:
    """Claim intervals per goal, with liveness (the module docstring says when a claim holds)."""

    intervals: dict[Cell, list[tuple[int, int, int]]] = field(
        default_factory=lambda: defaultdict(list)
    )
    holding: dict[int, _Claim] = field(default_factory=dict)
    suspended: dict[int, tuple[Cell, str | None]] = field(default_factory=dict)  # lost robots
    live: dict[int, bool] = field(default_factory=dict)
    zid: dict[int, str | None] = field(default_factory=dict)
    order: dict[int, tuple[int, int]] = field(default_factory=dict)  # last (inc, seq) applied
    claims: int = 0
    stale: int = 0

    def _end(self, robot: int, now: int) -> Cell | None:
        claim = self.holding.pop(robot, None)
        if claim is None:
            return None
        self.intervals[claim.goal].append((robot, claim.since, now))
        return claim.goal

    def is_fresh(self, robot: int, event: dict) -> bool:
        seq = event.get("seq")
        if not isinstance(seq, int):
            return True
        inc = event.get("inc", 0)
        key = (inc if isinstance(inc, int) else 0, seq)
        if robot in self.order and key <= self.order[robot]:
            self.stale += 1
            return False
        self.order[robot] = key
        return True

    def claim(self, robot: int, goal: Cell, now: int) -> None:
        self._end(robot, now)
        self.suspended.pop(robot, None)
        self.claims += 1
        if self.live.get(robot, True):
            self.holding[robot] = _Claim(goal, now)
        else:  # claimed while presumed dead: it counts from when the robot is live again
            self.suspended[robot] = (goal, self.zid.get(robot))

    def release(self, robot: int, now: int) -> None:
        self._end(robot, now)
        self.suspended.pop(robot, None)

    def lost(self, robot: int, now: int) -> None:
        goal = self._end(robot, now)
        if goal is not None:
            self.suspended[robot] = (goal, self.zid.get(robot))
        self.live[robot] = False

    def alive(self, robot: int, zid: str | None, now: int) -> None:
        self.live[robot] = True
        previous = self.zid.get(robot)
        self.zid[robot] = zid
        held = self.suspended.pop(robot, None)
        # Same session back (a zombie): it still holds what it held until it says otherwise.
        # A new session is a new process: it starts with no claim.
        if held is not None and zid is not None and held[1] == zid and previous == zid:
            self.holding[robot] = _Claim(held[0], now)

    def close(self, now: int) -> None:
        for robot in list(self.holding):
            self._end(robot, now)

    def overlaps(self) -> list[tuple[Cell, int, int, int, int]]:
        """(goal, robot_a, robot_b, from_tick, ticks) for every pair of overlapping holds."""
        found = []
        for goal, spans in self.intervals.items():
            spans = sorted(spans, key=lambda s: (s[1], s[0]))
            for i, (ra, sa, ea) in enumerate(spans):
                for rb, sb, eb in spans[i + 1 :]:
                    if rb == ra or sb > ea:
                        continue
                    start, end = max(sa, sb), min(ea, eb)
                    if end >= start:
                        found.append((goal, min(ra, rb), max(ra, rb), start, end - start))
        return found
