"""A finished run's `events.jsonl` (from `sweepteam sim` or `sweepteam run`) as frames, tick by
tick, for the page's player (play, pause, scrub, speed).

`load_timeline(run_dir)` reads the run once into a `Timeline`: the tick each cell was first
covered and by whom, the tick each obstacle was first sensed (a robot senses the 8 neighbours of
every cell it stands on, as the world's sensor replies say), each robot's cell at every tick,
and its mode, claim and liveness as they changed. `Timeline.frame(t)` is then the picture at
the start of tick t (every move of ticks < t made, every event of ticks < t seen), in the same
format as the live feed's frames (`deploy.view.frames`). Pure but for reading the files.
"""

from __future__ import annotations

import bisect
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agents.core.grid import Cell
from deploy.run_dir import CLAIM_ENDS, CLAIM_STARTS, event_cell, first_map, map_specs
from deploy.view.frames import (
    COVERED,
    NO_OWNER,
    OBSTACLE,
    TRAIL_CELLS,
    UNKNOWN,
    RobotView,
    rle_values,
)
from deploy.view.frames import hello as hello_message
from sim_world.maps import GridMap, reachable_mask

NEVER = np.iinfo(np.int32).max


class ReplayError(ValueError):
    """A run directory that cannot be replayed; the message is one line."""


@dataclass(frozen=True, slots=True)
class RobotState:
    """What changes about a robot besides its cell: from frame `since` on."""

    since: int
    mode: str = "sweeping"
    goal: Cell | None = None
    path: tuple[Cell, ...] = ()
    alive: bool = True


@dataclass(slots=True)
class Timeline:
    name: str
    source: str
    robots: list[int]
    last: int  # the last frame: every event seen
    first_covered: np.ndarray  # frame at which each cell is first covered (NEVER: not)
    owner: np.ndarray  # the robot that covered it first (NO_OWNER: none)
    first_sensed: np.ndarray  # frame at which each obstacle is first sensed (NEVER: not)
    reachable: np.ndarray
    positions: dict[int, np.ndarray]  # robot -> (last + 1, 2) cells
    headings: dict[int, np.ndarray]  # robot -> (last + 1,) radians
    states: dict[int, list[RobotState]]  # robot -> changes, in frame order
    verdict: str
    covered_at: np.ndarray = field(init=False)  # reachable cells covered at each frame

    def __post_init__(self) -> None:
        hits = self.first_covered[self.reachable & (self.first_covered != NEVER)]
        per_frame = np.bincount(hits, minlength=self.last + 1)[: self.last + 1]
        self.covered_at = np.cumsum(per_frame)

    @property
    def shape(self) -> tuple[int, int]:
        return self.first_covered.shape  # type: ignore[return-value]

    def hello(self) -> dict:
        return hello_message(
            kind="replay",
            shape=self.shape,
            map_name=self.name,
            robots=self.robots,
            ticks=self.last,
            source=self.source,
        )

    def state(self, robot: int, t: int) -> RobotState:
        changes = self.states[robot]
        i = bisect.bisect_right([s.since for s in changes], t) - 1
        return changes[max(i, 0)]

    def frame(self, t: int) -> dict:
        """The picture at the start of tick `t` (clamped to 0..last)."""
        t = min(max(int(t), 0), self.last)
        covered = self.first_covered <= t
        codes = np.where(self.first_sensed <= t, OBSTACLE, UNKNOWN).astype(np.int32)
        codes[covered] = np.where(
            self.owner[covered] != NO_OWNER, COVERED + self.owner[covered], COVERED
        )
        robots = []
        for k in self.robots:
            state = self.state(k, t)
            cells = self.positions[k]
            view = RobotView(
                k,
                cell=(int(cells[t, 0]), int(cells[t, 1])),
                heading=float(self.headings[k][t]),
                mode=state.mode,
                goal=state.goal,
                path=state.path,
                trail=_trail(cells, t),
                alive=state.alive,
            )
            robots.append(view.as_dict())
        reachable = int(self.reachable.sum())
        covered_cells = int(self.covered_at[t])
        return {
            "t": "frame",
            "tick": t,
            "cells": rle_values(codes),
            "robots": robots,
            "covered": covered_cells,
            "reachable": reachable,
            "coverage": round(covered_cells / reachable, 4) if reachable else None,
            "verdict": self.verdict if t == self.last else None,
        }


def _trail(cells: np.ndarray, t: int) -> list[Cell]:
    """The robot's last distinct cells before frame t, oldest first."""
    trail: list[Cell] = []
    here = (int(cells[t, 0]), int(cells[t, 1]))
    for i in range(t - 1, max(-1, t - 4 * TRAIL_CELLS), -1):
        cell = (int(cells[i, 0]), int(cells[i, 1]))
        if cell != (trail[-1] if trail else here):
            trail.append(cell)
            if len(trail) == TRAIL_CELLS:
                break
    return trail[::-1]


# -- reading a run ------------------------------------------------------------------------


def read_events(path: Path) -> list[dict]:
    """Every event of an events.jsonl, in file order; ReplayError on a line that is not one."""
    events = []
    try:
        with path.open(encoding="utf-8") as f:
            for number, line in enumerate(f, start=1):
                if not line.strip():
                    continue
                try:
                    event = json.loads(line)
                except json.JSONDecodeError:
                    raise ReplayError(f"{path}: line {number} is not JSON") from None
                if not isinstance(event, dict) or not isinstance(event.get("tick"), int):
                    raise ReplayError(f"{path}: line {number} is not an event with a tick")
                events.append(event)
    except OSError as err:
        raise ReplayError(f"cannot read {path}: {err.strerror or err}") from None
    return events


def load_run_map(run_dir: Path, result: dict, map_spec: str | None) -> GridMap:
    """The run's map: `map_spec` if given, else what result.json names (built-in or a file,
    tried as written and beside the run)."""
    tried = [map_spec] if map_spec else []
    if not tried:
        source = str(result.get("map_source") or result.get("map") or "")
        if not source:
            raise ReplayError(f"{run_dir}: no result.json naming the map; pass --map")
        tried = map_specs(run_dir, source)
    grid_map, error = first_map(tried)
    if grid_map is None:
        raise ReplayError(f"cannot load the run's map ({error}); pass --map")
    return grid_map


def load_timeline(run_dir: str | Path, *, map_spec: str | None = None) -> Timeline:
    """Read RUN_DIR/events.jsonl (and result.json, for the map, starts and verdict)."""
    run_dir = Path(run_dir)
    events_path = run_dir / "events.jsonl"
    if not run_dir.is_dir():
        raise ReplayError(f"{run_dir}: no such directory")
    if not events_path.is_file():
        raise ReplayError(f"{run_dir}: no events.jsonl (written by sweepteam sim or run)")
    result: dict = {}
    result_path = run_dir / "result.json"
    if result_path.is_file():
        try:
            result = json.loads(result_path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            raise ReplayError(f"{result_path}: not readable JSON") from None
    events = read_events(events_path)
    grid_map = load_run_map(run_dir, result, map_spec)
    return build_timeline(events, result, grid_map)


def _starts(events: list[dict], result: dict) -> dict[int, Cell]:
    starts: dict[int, Cell] = {}
    for rec in result.get("robots", []) or []:
        cell = event_cell(rec.get("start")) if isinstance(rec, dict) else None
        if cell is not None and isinstance(rec.get("id"), int):
            starts[rec["id"]] = cell
    for e in events:
        robot = e.get("robot")
        if not isinstance(robot, int) or robot < 1 or robot in starts:
            continue
        if e.get("event") == "start" and event_cell(e.get("cell")) is not None:
            starts[robot] = event_cell(e.get("cell"))  # type: ignore[assignment]
        elif e.get("event") == "move" and event_cell(e.get("src")) is not None:
            starts[robot] = event_cell(e.get("src"))  # type: ignore[assignment]
    return starts


def build_timeline(events: list[dict], result: dict, grid_map: GridMap) -> Timeline:
    """The timeline of a run from its events, its result.json (may be {}) and its map."""
    free = grid_map.free
    rows, cols = free.shape
    starts = _starts(events, result)
    if not starts:
        raise ReplayError("the run has no robot (no start, move or result.json robots)")
    for robot, cell in starts.items():
        if not (0 <= cell[0] < rows and 0 <= cell[1] < cols):
            raise ReplayError(f"robot {robot} starts at {cell}, outside the {rows}x{cols} map")
    robots = sorted(starts)
    last = max((e["tick"] for e in events), default=0) + 1
    first_covered = np.full(free.shape, NEVER, dtype=np.int32)
    owner = np.full(free.shape, NO_OWNER, dtype=np.int32)
    positions = {k: np.zeros((last + 1, 2), dtype=np.int32) for k in robots}
    headings = {k: np.zeros(last + 1, dtype=np.float64) for k in robots}
    views = {k: RobotView(k, cell=starts[k]) for k in robots}
    states = {k: [RobotState(0)] for k in robots}

    def cover(cell: Cell, robot: int, frame: int) -> None:
        r, c = cell
        if 0 <= r < rows and 0 <= c < cols and first_covered[r, c] == NEVER:
            first_covered[r, c] = frame
            owner[r, c] = robot

    for k in robots:
        cover(starts[k], k, 0)
    moves_at: dict[int, list[tuple[int, Cell]]] = {}
    for e in events:
        robot, kind = e.get("robot"), e.get("event")
        if not isinstance(robot, int) or robot not in views:
            continue
        frame = e["tick"] + 1
        view = views[robot]
        before = (view.mode, view.goal, view.path, view.alive)
        if kind == "move":
            dst = event_cell(e.get("dst"))
            if e.get("granted") and dst is not None:
                moves_at.setdefault(frame, []).append((robot, dst))
                cover(dst, robot, frame)
            continue
        if kind == "mode" and isinstance(e.get("to"), str):
            view.set_mode(e["to"])
        elif kind in CLAIM_STARTS and event_cell(e.get("goal")) is not None:
            view.goal = event_cell(e.get("goal"))
            view.path = tuple(c for c in map(event_cell, e.get("waypoints") or []) if c is not None)
        elif kind in CLAIM_ENDS:
            view.goal, view.path = None, ()
            if kind == "done":
                view.mode = "done"
        elif kind in ("lost", "alive"):
            view.alive = kind == "alive"
        if (view.mode, view.goal, view.path, view.alive) != before:
            state = RobotState(frame, view.mode, view.goal, view.path, view.alive)
            if states[robot][-1].since == frame:
                states[robot][-1] = state
            else:
                states[robot].append(state)

    for frame in range(last + 1):
        for robot, dst in moves_at.get(frame, ()):
            views[robot].step_to(dst)
        for k in robots:
            view = views[k]
            positions[k][frame] = view.cell
            headings[k][frame] = view.heading
    for k in robots:  # before its first step a robot faces the way it will go
        moved = np.flatnonzero(np.any(positions[k] != positions[k][0], axis=1))
        if moved.size:
            headings[k][: moved[0]] = headings[k][moved[0]]

    reachable = reachable_mask(free, [starts[k] for k in robots])
    return Timeline(
        name=str(result.get("map") or grid_map.name),
        source=str(result.get("map_source") or grid_map.source),
        robots=robots,
        last=last,
        first_covered=first_covered,
        owner=owner,
        first_sensed=_first_sensed(first_covered, free),
        reachable=reachable,
        positions=positions,
        headings=headings,
        states=states,
        verdict=_verdict(events, result),
    )


def _first_sensed(first_covered: np.ndarray, free: np.ndarray) -> np.ndarray:
    """For each obstacle, the first frame a robot stood on one of its 8 neighbours."""
    rows, cols = free.shape
    padded = np.full((rows + 2, cols + 2), NEVER, dtype=np.int32)
    padded[1:-1, 1:-1] = first_covered
    nearest = np.full(free.shape, NEVER, dtype=np.int32)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if dr or dc:
                shifted = padded[1 + dr : 1 + dr + rows, 1 + dc : 1 + dc + cols]
                np.minimum(nearest, shifted, out=nearest)
    return np.where(free, NEVER, nearest).astype(np.int32)


def _verdict(events: list[dict], result: dict) -> str:
    if isinstance(result.get("verdict"), str):
        return result["verdict"]
    if "finished" in result:
        return "finished" if result["finished"] else "not finished"
    for e in reversed(events):
        if e.get("event") == "end":
            return "finished" if e.get("finished") else "not finished"
    return "unknown"
