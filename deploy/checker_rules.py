"""The team's invariants, replayed from a run's events (`check_events`; `deploy.checker` reads
the run directory and prints the report).

Invariants, each checked from the events and `result.json` alone (and the map, when it could be
loaded, for the obstacle and coverage checks):

``collision``
    No two bodies in one cell. Positions are replayed from the start cells (`result.json`
    ``robots[].start``, or the simulator's ``start`` events) and the granted ``move`` events;
    a robot's body is on the floor from its first event on, and a dead robot's body stays where
    it died. Moves are applied tick by tick (one tick = consecutive move events with one
    ``tick``), and occupancy is checked after each tick.
``swap``
    No two robots exchanging cells in one tick.
``ungranted``
    Every position change is a granted move: each move event (granted or not) starts where the
    replay has the robot, a granted move goes to one of the 8 neighbours, and not into an
    obstacle. (A move whose ``src`` is not where the robot is means it got there without a
    grant, or events are missing.)
``double_goal``
    No goal held by two live robots for more than ``window_ticks`` ticks. A claim (``claim``
    with a goal; the simulator's ``backtrack`` to a goal other than its start) holds until that
    robot's release (``release``; the simulator's ``arrived``/``goal_lost``/``claim_lost``/
    ``yield``/``replan_blocked``/``rejoin``/``done`` or a ``mode`` change away from
    backtracking), its next claim, or its ``lost`` event. A robot that comes back ``alive``
    on the same Zenoh session (a zombie: same ``zid`` in the events) holds its old claim again
    until it releases it. If claim events carry ``seq`` (and ``inc``), a robot's stale claim
    events (lower ``(inc, seq)`` than one already applied) are ignored.
``coverage``
    Every reachable cell is covered or explained: `result.json`'s ``coverage`` is 1.0, or each
    cell the replay did not cover is unreachable for the survivors (cut off by dead robots'
    bodies, or no robot survived). Cells no start can reach are not counted (``unreachable``).
    A run whose verdict is ``interrupted`` (a signal stopped it) is not judged on coverage.

World refusals (``collisions`` in `result.json`) are reported, not judged: the world refusing
a move is the last line of defence working; `sweepteam faults` demands zero separately.

Ticks restart at 0 when the world restarts: the checker keeps one increasing tick ("epoch"
offset) so that windows stay meaningful across a restart. A ``monitor_rebuilt`` (a restarted
monitor, which saw nothing before it came up), ``world_restarted`` or ``positions`` event
re-synchronises the replay: from its ``positions`` ([[robot, row, col], ...]) if it has them,
else from each robot's next move; the report says so in a note.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.core.grid import Cell
from deploy.checker_claims import ClaimTracker
from deploy.checker_coverage import judge_coverage
from deploy.run_dir import event_cell
from sim_world.monitor_states import INTERRUPTED

DEFAULT_WINDOW_TICKS = 3
INVARIANTS = ("collision", "swap", "ungranted", "double_goal", "coverage", "authority")
_SIM_RELEASES = frozenset(
    {"arrived", "goal_lost", "claim_lost", "yield", "replan_blocked", "rejoin", "done"}
)
# A restarted monitor saw nothing before it came up; a restarted world lost the log of the tick
# it died in. Such an event re-synchronises the replay (from its "positions" when it has them).
_RESYNC_EVENTS = frozenset({"monitor_rebuilt", "world_restarted", "positions"})
# facts that say the replay starts mid-run (a restarted monitor or world wrote the file)
_PARTIAL_FACTS = ("monitor_restarts", "world_restarts_logged")
_WORLD_RESTART_DROP = 2  # move ticks going back by more than this: a new world's clock


@dataclass(frozen=True, slots=True)
class Violation:
    invariant: str  # one of INVARIANTS
    tick: int | None
    robots: tuple[int, ...]
    detail: str

    def as_dict(self) -> dict[str, Any]:
        return {
            "invariant": self.invariant,
            "tick": self.tick,
            "robots": list(self.robots),
            "detail": self.detail,
        }


@dataclass(slots=True)
class CheckReport:
    run_dir: str
    source: str  # "sim" | "run"
    window_ticks: int
    violations: list[Violation] = field(default_factory=list)
    facts: dict[str, Any] = field(default_factory=dict)  # what was replayed, for the report
    notes: list[str] = field(default_factory=list)  # what the checker could not judge, and why

    @property
    def ok(self) -> bool:
        return not self.violations

    def count(self, invariant: str) -> int:
        return sum(1 for v in self.violations if v.invariant == invariant)

    def as_dict(self) -> dict[str, Any]:
        return {
            "run_dir": self.run_dir,
            "source": self.source,
            "ok": self.ok,
            "window_ticks": self.window_ticks,
            "counts": {name: self.count(name) for name in INVARIANTS},
            "violations": [v.as_dict() for v in self.violations],
            "facts": self.facts,
            "notes": self.notes,
        }


def check_events(
    events: Sequence[dict],
    result: dict,
    *,
    free: np.ndarray | None = None,
    window_ticks: int = DEFAULT_WINDOW_TICKS,
    run_dir: str = "",
    notes: Iterable[str] = (),
) -> CheckReport:
    """Check the invariants of one run given as data (`check_run` reads a directory)."""
    if window_ticks < 0:
        raise ValueError(f"window_ticks must be >= 0, not {window_ticks}")
    is_sim = result.get("mode") == "sim" or any(e.get("event") == "start" for e in events)
    report = CheckReport(
        run_dir=run_dir, source="sim" if is_sim else "run", window_ticks=window_ticks
    )
    report.notes.extend(notes)
    violations = report.violations

    starts: dict[int, Cell] = {}
    alive_at_end: dict[int, bool] = {}
    ends: dict[int, Cell] = {}
    for rec in result.get("robots", []):
        if not isinstance(rec, dict) or not isinstance(rec.get("id"), int):
            continue
        cell = event_cell(rec.get("start"))
        if cell is not None:
            starts[rec["id"]] = cell
        end = event_cell(rec.get("end"))
        if end is not None:
            ends[rec["id"]] = end
        alive_at_end[rec["id"]] = bool(rec.get("alive", True))
    for e in events:
        if e.get("event") == "start" and isinstance(e.get("robot"), int):
            cell = event_cell(e.get("cell"))
            if cell is not None:
                starts.setdefault(e["robot"], cell)

    explicit_claims = any(e.get("event") in ("claim", "release") for e in events)
    positions: dict[int, Cell] = {}  # bodies on the floor
    covered: set[Cell] = set()
    claims = ClaimTracker()
    granted = refused = 0
    offset, last_move_tick, mono = 0, None, 0
    group_tick: int | None = None
    group_moves: list[tuple[int, Cell, Cell]] = []
    unknown_start: set[int] = set()
    travelled: dict[int, float] = {}  # per robot: the length of its granted moves, and how many
    moves_of: dict[int, int] = {}
    last_granted = -1  # the last tick with a granted move (on the replay's monotonic clock)
    # On the floor from the start: robots whose first event is at tick 0 or is a move (or that
    # have no event at all). A late joiner lands at its start with its first event other than
    # `alive`.
    first: dict[int, dict] = {}
    for e in events:
        if isinstance(e.get("robot"), int) and e["robot"] > 0:
            first.setdefault(e["robot"], e)
    initial = [
        r
        for r in sorted(set(starts) | set(first))
        if r not in first or first[r].get("event") in ("move", "start") or not first[r].get("tick")
    ]

    def place(robot: int, tick: int | None, at: Cell | None = None) -> None:
        if robot in positions or robot <= 0:
            return
        if at is not None:
            starts.setdefault(robot, at)
        start = starts.get(robot)
        if start is None:
            return
        others = sorted(r for r, c in positions.items() if c == start and r not in resync)
        if others:
            violations.append(
                Violation(
                    "collision",
                    tick,
                    (*others, robot),
                    f"robot {robot} appears at {start}, where robot {others[0]} is",
                )
            )
        positions[robot] = start
        covered.add(start)

    resync: set[int] = set()

    def resync_from(event: dict, tick: int | None) -> None:
        """A restarted monitor wrote this file: it saw nothing before `tick`. Take the positions
        from the event if it has them, else from each robot's next move."""
        known = event.get("positions")
        kind = event.get("event")
        what = "a restarted world" if kind == "world_restarted" else "a restarted monitor"
        if kind != "positions":
            key = "world_restarts_logged" if kind == "world_restarted" else "monitor_restarts"
            report.facts[key] = report.facts.get(key, 0) + 1
        if isinstance(known, list) and known:
            positions.clear()
            for item in known:
                if isinstance(item, list | tuple) and len(item) == 3:
                    positions[int(item[0])] = (int(item[1]), int(item[2]))
                    covered.add(positions[int(item[0])])
            if kind != "positions":
                report.notes.append(
                    f"events before tick {tick} may be missing ({what}); positions taken from "
                    f"its {kind} event"
                )
            return
        resync.update(positions)
        resync.update(starts)
        report.notes.append(
            f"events before tick {tick} may be missing ({what}) and {kind} has no positions: "
            "each robot's position is re-synchronised from its next move (bodies that never "
            "move again are not checked)"
        )

    def end_group() -> None:
        nonlocal group_moves
        if not group_moves:
            return
        tick = group_tick
        moved = {(robot, src, dst) for robot, src, dst in group_moves}
        by_src = {(src, dst): robot for robot, src, dst in moved}
        for robot, src, dst in sorted(moved):
            other = by_src.get((dst, src))
            if other is not None and other > robot:
                violations.append(
                    Violation(
                        "swap",
                        tick,
                        (robot, other),
                        f"robots {robot} and {other} swapped {src} <-> {dst}",
                    )
                )
        cells: dict[Cell, list[int]] = defaultdict(list)
        for robot, cell in positions.items():
            if robot not in resync:  # where it is is unknown until its next move
                cells[cell].append(robot)
        movers = {robot for robot, _, _ in moved}
        for cell, robots in cells.items():
            if len(robots) > 1 and movers & set(robots):
                violations.append(
                    Violation(
                        "collision",
                        tick,
                        tuple(sorted(robots)),
                        f"robots {', '.join(map(str, sorted(robots)))} in cell {cell}",
                    )
                )
        group_moves = []

    for robot in initial:
        place(robot, 0)
    for e in events:
        kind = e.get("event")
        robot = e.get("robot")
        tick = e.get("tick") if isinstance(e.get("tick"), int) else None
        if kind == "move":
            if tick is not None:
                if last_move_tick is not None and tick < last_move_tick - _WORLD_RESTART_DROP:
                    offset += last_move_tick + 1  # a new world: its clock starts again
                    report.facts["world_restarts"] = report.facts.get("world_restarts", 0) + 1
                last_move_tick = tick
                mono = max(mono, tick + offset)
            if tick != group_tick:
                end_group()
                group_tick = tick
        elif tick is not None:
            mono = max(mono, tick + offset)
        if kind in _RESYNC_EVENTS:
            end_group()
            resync_from(e, tick)
            continue
        if not isinstance(robot, int) or robot <= 0:
            continue
        if kind != "alive":  # (a joiner's token may show before the world has placed it)
            place(robot, tick, event_cell(e.get("src")) if kind == "move" else None)

        if kind == "move":
            src, dst = event_cell(e.get("src")), event_cell(e.get("dst"))
            if src is None or dst is None:
                report.notes.append(f"tick {tick}: move of robot {robot} without src/dst; ignored")
                continue
            here = positions.get(robot)
            if robot in resync:  # events before a monitor restart are missing: start again here
                resync.discard(robot)
                if here is None or here != src:
                    positions.pop(robot, None)
                    place(robot, tick, src)
                    positions[robot] = here = src
            if not e.get("granted"):
                # a refusal moves nothing; the world's log lists a period's refusals after its
                # moves, so its src may be from before a granted move of the same period
                refused += 1
                continue
            if here is None:  # no start known: trust the first move
                unknown_start.add(robot)
                positions[robot] = here = src
                covered.add(src)
            if here != src:
                violations.append(
                    Violation(
                        "ungranted",
                        tick,
                        (robot,),
                        f"robot {robot} moves from {src} but the replay has it at {here} "
                        "(it got there without a grant, or events are missing)",
                    )
                )
                positions[robot] = here = src
            granted += 1
            if max(abs(dst[0] - src[0]), abs(dst[1] - src[1])) != 1:
                violations.append(
                    Violation(
                        "ungranted",
                        tick,
                        (robot,),
                        f"robot {robot} jumps {src} -> {dst} (not a neighbour)",
                    )
                )
            elif free is not None and not (
                0 <= dst[0] < free.shape[0] and 0 <= dst[1] < free.shape[1] and free[dst]
            ):
                violations.append(
                    Violation(
                        "ungranted",
                        tick,
                        (robot,),
                        f"robot {robot} enters {dst}, an obstacle or off the map",
                    )
                )
            positions[robot] = dst
            covered.add(dst)
            group_moves.append((robot, src, dst))
            travelled[robot] = travelled.get(robot, 0.0) + math.dist(src, dst)
            moves_of[robot] = moves_of.get(robot, 0) + 1
            if tick is not None:
                last_granted = max(last_granted, tick + offset)
        elif kind == "claim" or (kind == "backtrack" and not explicit_claims):
            goal = event_cell(e.get("goal"))
            if not claims.is_fresh(robot, e):
                continue
            waypoints = e.get("waypoints") or []
            first = event_cell(waypoints[0]) if waypoints else None
            if goal is None:
                claims.release(robot, mono)
            elif kind == "backtrack" and first == goal:
                claims.release(robot, mono)  # a new region starts where it stands: no claim
            else:
                claims.claim(robot, goal, mono)
        elif kind == "release":
            if claims.is_fresh(robot, e):
                claims.release(robot, mono)
        elif not explicit_claims and (
            kind in _SIM_RELEASES or (kind == "mode" and e.get("to") != "backtracking")
        ):
            claims.release(robot, mono)
        elif kind == "lost":
            claims.lost(robot, mono)
        elif kind == "alive":
            zid = e.get("zid") if isinstance(e.get("zid"), str) else None
            claims.alive(robot, zid, mono)
    end_group()
    claims.close(mono)

    brief = _judge_double_goals(claims, window_ticks, violations)
    coverage_facts, uncovered = judge_coverage(
        result, free, starts, ends, alive_at_end, positions, covered, report.notes
    )
    if result.get("verdict") == INTERRUPTED:
        # A partial run (Ctrl-C, SIGTERM): the team never had the time to cover the rest (its
        # robots may all have left before the monitor, so none counts as a survivor)
        if uncovered is None and coverage_facts.get("uncovered"):
            uncovered = f"{coverage_facts['uncovered']} reachable cells were never covered"
        if uncovered is not None:
            report.notes.append(f"coverage: not judged, the run was interrupted ({uncovered})")
    elif uncovered is not None:
        violations.append(
            Violation("coverage", None, tuple(coverage_facts["survivors"]), uncovered)
        )

    complete = not (resync or any(k in report.facts for k in _PARTIAL_FACTS))
    for detail in judge_authority(
        result, ends, positions, coverage_facts, travelled, moves_of, last_granted
    ):
        if complete:
            violations.append(Violation("authority", None, (), detail))
        else:  # events are missing: what result.json says cannot be replayed in full
            report.notes.append(f"authority: {detail} (events may be missing)")

    # -- loose ends
    for robot in sorted(unknown_start):
        report.notes.append(
            f"robot {robot}: no start cell in result.json; replayed from its first move"
        )
    if explicit_claims and not any("zid" in e for e in events if e.get("event") == "alive"):
        if any(e.get("event") == "lost" for e in events):
            report.notes.append(
                "double_goal: alive events carry no zid, so a zombie's old claim is not "
                "carried over its return (only its new claims are checked)"
            )
    report.facts.update(
        events=len(events),
        robots=len(set(starts) | set(alive_at_end)),
        granted_moves=granted,
        refused_moves=refused,
        world_refusals=result.get("collisions"),
        claims=claims.claims,
        stale_claim_events=claims.stale,
        brief_double_holds=brief,
        last_tick=mono,
        coverage=coverage_facts,
        verdict=result.get("verdict"),
    )
    return report


def judge_authority(
    result: dict,
    ends: dict[int, Cell],
    positions: dict[int, Cell],
    coverage: dict[str, Any],
    travelled: dict[int, float],
    moves_of: dict[int, int],
    last_granted: int,
) -> list[str]:
    """What result.json says that the world's moves (the replay) do not bear out: more covered
    cells than the moves entered, an end where the replay does not have the robot, a makespan
    after the last move, a path longer than its moves allow (docs/security.md)."""
    found: list[str] = []
    said, replayed = result.get("covered_cells"), coverage.get("replayed_covered")
    if isinstance(said, int) and isinstance(replayed, int) and said > replayed:
        found.append(
            f"result.json says {said} covered cells; the world's granted moves entered {replayed}"
        )
    cov, uncovered = result.get("coverage"), coverage.get("uncovered")
    if isinstance(cov, int | float) and cov >= 1.0 and isinstance(uncovered, int) and uncovered:
        found.append(f"result.json says coverage 1.0; no granted move entered {uncovered} cells")
    for robot, end in sorted(ends.items()):
        here = positions.get(robot)
        if here is not None and here != end:
            found.append(f"robot {robot}: result.json end {end}, the world's moves {here}")
    makespan = result.get("makespan")
    if isinstance(makespan, int) and makespan > last_granted + 1:
        found.append(f"makespan {makespan} after the last granted move (tick {last_granted})")
    for rec in result.get("robots", []):
        if not isinstance(rec, dict) or not isinstance(rec.get("path_length"), int | float):
            continue
        robot = rec.get("id")
        bound = travelled.get(robot, 0.0) + math.sqrt(2.0) * moves_of.get(robot, 0)
        if rec["path_length"] > bound + 1e-3:
            found.append(
                f"robot {robot}: path length {rec['path_length']} > {bound:.4f}, the most its "
                f"{moves_of.get(robot, 0)} granted moves allow"
            )
    return found


def _judge_double_goals(
    claims: ClaimTracker, window_ticks: int, violations: list[Violation]
) -> int:
    """A violation per goal held by two live robots for more than `window_ticks`; the count
    of briefer double holds."""
    brief = 0
    for goal, ra, rb, since, ticks in sorted(claims.overlaps(), key=lambda o: (o[3], o[0])):
        if ticks > window_ticks:
            violations.append(
                Violation(
                    "double_goal",
                    since,
                    (ra, rb),
                    f"goal {goal} held by robots {ra} and {rb} for {ticks} ticks "
                    f"(window {window_ticks})",
                )
            )
        else:
            brief += 1
    return brief


__all__ = ["DEFAULT_WINDOW_TICKS", "INVARIANTS", "CheckReport", "Violation", "check_events"]
