"""`sweepteam export RUN_DIR --mcap FILE`: a finished run of `sim` or `run` as MCAP, the log
format of ROS 2 bags and Foxglove (docs/export.md); `--record FILE` on `sim` and `run` calls
`export_run` on the run's out dir once it is written.

JSON messages under the Foxglove JSON schemas shipped in `deploy/foxglove_schemas/` (MIT, from
the foxglove/schemas repository): `/coverage` (foxglove.Grid), `/robots` (foxglove.SceneUpdate),
`/robots/<k>/pose` (foxglove.PoseInFrame), `/tf` (foxglove.FrameTransforms) and `/events`
(foxglove.Log). Frame f, the team after every move of ticks < f, is stamped f * tick_period_s;
an event of tick t is stamped t * tick_period_s. Pure but for reading the run and writing it.
"""

from __future__ import annotations

import argparse
import base64
import json
import math
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from bus.schemas import WORLD_ID
from deploy.errors import ConfigError
from deploy.run_dir import CLAIM_ENDS, CLAIM_STARTS, first_map, map_specs

if TYPE_CHECKING:
    from sim_world.maps import GridMap

TICK_PERIOD_S = 0.1  # log time per tick: a 3000-tick run plays in 5 minutes at 1x
FRAME_ID = "map"
SCHEMA_DIR = Path(__file__).with_name("foxglove_schemas")
# topic -> schema name; the schema's text is SCHEMA_DIR/<name without "foxglove.">.json
TOPICS = {
    "/coverage": "foxglove.Grid",
    "/robots": "foxglove.SceneUpdate",
    "/tf": "foxglove.FrameTransforms",
    "/events": "foxglove.Log",
}
POSE_SCHEMA = "foxglove.PoseInFrame"  # one /robots/<k>/pose topic per robot
# Cell states in the grid's `state` field.
FREE, OBSTACLE, COVERED, UNREACHABLE, UNKNOWN = 0, 1, 2, 3, 4
GRID_FIELDS = ("red", "green", "blue", "alpha", "state")  # one uint8 each, in this order
GRID_BYTES_BUDGET = 64 << 20  # cell bytes of all /coverage frames together, before compression
MAX_GRID_FRAMES = 2000
COVERED_TINT = 0.4  # a covered cell: this much of its first robot's colour, the rest white
LOG_INFO, LOG_WARNING = 2, 3
_WARNINGS = ("lost", "stalled", "world_restarted", "monitor_rebuilt", "collision")


class ExportError(ConfigError):
    """A run that cannot be exported, or a file that cannot be written; the message is one line."""


# -- reading a run ------------------------------------------------------------------------


@dataclass(slots=True)
class RunRecord:
    """What an out dir of `sim` or `run` says: events, result.json and the map."""

    events: list[dict]
    result: dict
    free: np.ndarray
    starts: dict[int, tuple[int, int]]
    cell_size_m: float = 1.0
    origin_m: tuple[float, float] = (0.0, 0.0)  # the grid's bottom-left corner in `map`
    unknown: np.ndarray | None = None  # obstacle cells the map does not know (ROS maps)


def read_run(run_dir: str | Path) -> RunRecord:
    """RUN_DIR's events.jsonl, result.json and map; ExportError (one line) when unreadable."""
    from deploy.checker import CheckerError, read_run_dir

    run_dir = Path(run_dir)
    try:
        events, result, _notes = read_run_dir(run_dir)
    except CheckerError as err:
        raise ExportError(str(err)) from None
    grid_map = _load_map(run_dir, result)
    free = grid_map.free
    starts: dict[int, tuple[int, int]] = {}
    for rec in result["robots"]:
        cell = _cell(rec.get("start")) if isinstance(rec, dict) else None
        if cell is None or not isinstance(rec.get("id"), int):
            raise ExportError(f"{run_dir / 'result.json'}: a robot without an id and a start")
        if not (0 <= cell[0] < free.shape[0] and 0 <= cell[1] < free.shape[1]):
            raise ExportError(f"{run_dir}: robot {rec['id']} starts at {cell}, outside the map")
        starts[rec["id"]] = cell
    if not starts:
        raise ExportError(f"{run_dir / 'result.json'}: no robots")
    size = result.get("cell_size_m", grid_map.cell_size_m)
    cell_size = float(size) if type(size) in (int, float) and size > 0 else 1.0
    origin = grid_map.origin_m or (0.0, 0.0)
    return RunRecord(events, result, free, starts, cell_size, origin, grid_map.unknown)


def _load_map(run_dir: Path, result: dict) -> GridMap:
    """The run's map as result.json names it: a built-in, or a file as written or beside the run."""
    source = result.get("map_source") or result.get("map")
    if not isinstance(source, str) or not source:
        raise ExportError(f"{run_dir / 'result.json'}: no map_source naming the map")
    tried = map_specs(run_dir, source)  # the name as written first
    grid_map, error = first_map(tried, errors=(OSError, ValueError))
    if grid_map is None:
        raise ExportError(f"cannot load the run's map {tried[0]!r}: {error}")
    return grid_map


def _cell(value: object) -> tuple[int, int] | None:
    if isinstance(value, list | tuple) and len(value) == 2 and all(type(v) is int for v in value):
        return int(value[0]), int(value[1])
    return None


# -- the messages -------------------------------------------------------------------------


def stamp(tick: int | float, tick_period_s: float) -> int:
    """Log time in nanoseconds of the start of `tick`."""
    return round(tick * tick_period_s * 1e9)


def _time(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _yaw_quaternion(yaw: float) -> dict:
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}


@dataclass(slots=True)
class _Robot:
    cell: tuple[int, int]
    yaw: float = 0.0
    mode: str = "sweeping"
    goal: tuple[int, int] | None = None
    path: list[tuple[int, int]] = field(default_factory=list)
    alive: bool = True


class _Frames:
    """The team frame by frame, from the events in tick order; `messages()` yields the file."""

    def __init__(self, run: RunRecord, tick_period_s: float) -> None:
        from sim_world.maps import reachable_mask
        from sim_world.render import (
            FLOOR_RGB,
            OBSTACLE_RGB,
            UNKNOWN_RGB,
            UNREACHABLE_RGB,
            robot_colors,
        )

        self.run, self.period = run, tick_period_s
        self.rows, self.cols = run.free.shape
        self.ids = sorted(run.starts)
        self.colors = dict(zip(self.ids, robot_colors(len(self.ids)), strict=True))
        self.tints = {
            k: _rgb255([v * COVERED_TINT + 1 - COVERED_TINT for v in rgb])
            for k, rgb in self.colors.items()
        }
        self.robots = {k: _Robot(run.starts[k]) for k in self.ids}
        free, reachable = run.free, reachable_mask(run.free, list(run.starts.values()))
        # The grid's cells as they are now (GRID_FIELDS), painted as cells get covered.
        self.cells = np.zeros((self.rows, self.cols, len(GRID_FIELDS)), dtype=np.uint8)
        self.cells[..., 3] = 255
        self.cells[~free] = (*_rgb255(OBSTACLE_RGB), 255, OBSTACLE)
        if run.unknown is not None:
            self.cells[run.unknown & ~free] = (*_rgb255(UNKNOWN_RGB), 255, UNKNOWN)
        self.cells[free] = (*_rgb255(FLOOR_RGB), 255, FREE)
        self.cells[free & ~reachable] = (*_rgb255(UNREACHABLE_RGB), 255, UNREACHABLE)
        self.covered = np.zeros(free.shape, dtype=bool)
        self.by_tick: dict[int, list[dict]] = {}
        for e in run.events:
            tick = e.get("tick")
            if type(tick) is int and tick >= 0:
                self.by_tick.setdefault(tick, []).append(e)
        self.last = max(self.by_tick, default=0) + 1
        ticks = run.result.get("ticks")
        limit = 2 * max(ticks if type(ticks) is int else 0, len(run.events)) + 1000
        if self.last > limit:
            raise ExportError(f"events.jsonl: tick {self.last - 1} is far past the run's end")
        for k in self.ids:
            self._cover(self.robots[k].cell, k)
        self._face_first_moves()
        self.grid_every = self._grid_stride()

    def _grid_stride(self) -> int:
        frames = min(MAX_GRID_FRAMES, GRID_BYTES_BUDGET // (self.rows * self.cols * 5))
        return max(1, math.ceil((self.last + 1) / max(frames, 2)))

    def _face_first_moves(self) -> None:
        """Before its first step a robot faces the way it will go."""
        facing: set[int] = set()
        for tick in sorted(self.by_tick):
            for e in self.by_tick[tick]:
                k, src, dst = e.get("robot"), _cell(e.get("src")), _cell(e.get("dst"))
                if self._is_pose(e) and k not in facing and src is not None and src != dst:
                    self.robots[k].yaw = _yaw(src, dst)  # type: ignore[arg-type]
                    facing.add(k)  # type: ignore[arg-type]

    def _is_pose(self, e: dict) -> bool:
        """A granted move of a robot of the run to a cell: the poses show it, not the logs."""
        k = e.get("robot")
        return (
            _granted_move(e)
            and type(k) is int
            and k in self.robots
            and _cell(e.get("dst")) is not None
        )

    def _cover(self, cell: tuple[int, int], k: int) -> bool:
        """The first robot on a free cell covers it, in its tint."""
        r, c = cell
        if 0 <= r < self.rows and 0 <= c < self.cols and not self.covered[r, c]:
            if self.run.free[r, c]:
                self.covered[r, c] = True
                self.cells[r, c] = (*self.tints[k], 255, COVERED)
                return True
        return False

    def xy(self, cell: tuple[int, int]) -> tuple[float, float]:
        """Cell centre in the map frame: x along columns, y up, row 0 at the top as in
        coverage.png, the map's lower-left corner at `origin_m` (a ROS map's origin, else 0)."""
        s, (x0, y0) = self.run.cell_size_m, self.run.origin_m
        return x0 + (cell[1] + 0.5) * s, y0 + (self.rows - 1 - cell[0] + 0.5) * s

    def _apply(self, e: dict) -> bool:
        """One event of the tick before the frame; True when it covered a cell."""
        k = e.get("robot")
        robot = self.robots.get(k) if type(k) is int else None
        if robot is None:
            return False
        kind = e.get("event")
        if kind == "move":
            dst = _cell(e.get("dst"))
            if not self._is_pose(e) or dst is None:
                return False
            if dst != robot.cell:
                robot.yaw = _yaw(robot.cell, dst)
            robot.cell = dst
            return self._cover(dst, k)
        if kind == "mode" and isinstance(e.get("to"), str):
            robot.mode = e["to"]
        elif kind in CLAIM_STARTS and _cell(e.get("goal")) is not None:
            robot.goal = _cell(e.get("goal"))
            robot.path = [c for c in map(_cell, e.get("waypoints") or []) if c is not None]
        elif kind in CLAIM_ENDS:
            robot.goal, robot.path = None, []
            robot.mode = "done" if kind == "done" else robot.mode
        elif kind in ("lost", "alive"):
            robot.alive = kind == "alive"
        return False

    def messages(self) -> Iterator[tuple[str, int, dict]]:
        """(topic, log time ns, message) in time order."""
        changed = True
        for frame in range(self.last + 1):
            if frame:
                for e in self.by_tick.get(frame - 1, ()):
                    changed = self._apply(e) or changed
            ns = stamp(frame, self.period)
            for k in self.ids:
                yield f"/robots/{k}/pose", ns, self.pose(k, ns)
            yield "/robots", ns, self.scene(ns)
            yield "/tf", ns, self.transforms(ns)
            if frame in (0, self.last) or changed and frame % self.grid_every == 0:
                yield "/coverage", ns, self.grid(ns)
                changed = False
            for e in self.by_tick.get(frame, ()):
                if not self._is_pose(e):
                    yield "/events", ns, self.log(e, ns)

    def pose(self, k: int, ns: int) -> dict:
        robot = self.robots[k]
        x, y = self.xy(robot.cell)
        return {
            "timestamp": _time(ns),
            "frame_id": FRAME_ID,
            "pose": {
                "position": {"x": x, "y": y, "z": 0.0},
                "orientation": _yaw_quaternion(robot.yaw),
            },
        }

    def transforms(self, ns: int) -> dict:
        """Frame `robot<k>` of each robot in `map`, for a 3D panel to follow it."""
        transforms = []
        for k in self.ids:
            x, y = self.xy(self.robots[k].cell)
            transforms.append(
                {
                    "timestamp": _time(ns),
                    "parent_frame_id": FRAME_ID,
                    "child_frame_id": f"robot{k}",
                    "translation": _vec(x, y, 0),
                    "rotation": _yaw_quaternion(self.robots[k].yaw),
                }
            )
        return {"transforms": transforms}

    def scene(self, ns: int) -> dict:
        """A cube in the robot's colour (coverage.png's), an arrow where it faces, its label, and
        the line to the goal it has claimed."""
        s = self.run.cell_size_m
        entities = []
        for k in self.ids:
            robot = self.robots[k]
            x, y = self.xy(robot.cell)
            r, g, b = self.colors[k]
            color = {"r": r, "g": g, "b": b, "a": 1.0 if robot.alive else 0.35}
            at = {"position": {"x": x, "y": y, "z": 0.2 * s}, "orientation": _yaw_quaternion(0)}
            facing = {"position": at["position"], "orientation": _yaw_quaternion(robot.yaw)}
            label = f"R{k} {robot.mode}" + ("" if robot.alive else " (lost)")
            entity = {
                "timestamp": _time(ns),
                "frame_id": FRAME_ID,
                "id": f"robot{k}",
                "lifetime": {"sec": 0, "nsec": 0},
                "frame_locked": False,
                "metadata": [{"key": "mode", "value": robot.mode}],
                "cubes": [{"pose": at, "size": _vec(0.7 * s, 0.7 * s, 0.4 * s), "color": color}],
                "arrows": [
                    {
                        "pose": facing,
                        "shaft_length": 0.35 * s,
                        "shaft_diameter": 0.08 * s,
                        "head_length": 0.2 * s,
                        "head_diameter": 0.2 * s,
                        "color": {"r": 0.0, "g": 0.0, "b": 0.0, "a": color["a"]},
                    }
                ],
                "texts": [
                    {
                        "pose": {**at, "position": {"x": x, "y": y + 0.6 * s, "z": 0.5 * s}},
                        "billboard": True,
                        "font_size": 14.0,
                        "scale_invariant": True,
                        "color": {**color, "r": r * 0.6, "g": g * 0.6, "b": b * 0.6},
                        "text": label,
                    }
                ],
                "lines": [],
            }
            if robot.goal is not None:
                points = [robot.cell, *robot.path]
                if points[-1] != robot.goal:
                    points.append(robot.goal)
                entity["lines"].append(
                    {
                        "type": 0,  # LINE_STRIP
                        "pose": {
                            "position": _vec(0, 0, 0.05 * s),
                            "orientation": _yaw_quaternion(0),
                        },
                        "thickness": 0.12 * s,
                        "scale_invariant": False,
                        "points": [_vec(*self.xy(p), 0) for p in points],
                        "color": color,
                        "colors": [],
                        "indices": [],
                    }
                )
            entities.append(entity)
        return {"deletions": [], "entities": entities}

    def grid(self, ns: int) -> dict:
        """Map and coverage so far; rows flipped so that data row 0 is the bottom (y = 0)."""
        s = self.run.cell_size_m
        return {
            "timestamp": _time(ns),
            "frame_id": FRAME_ID,
            "pose": {"position": _vec(*self.run.origin_m, 0), "orientation": _yaw_quaternion(0)},
            "column_count": self.cols,
            "cell_size": {"x": s, "y": s},
            "row_stride": self.cols * len(GRID_FIELDS),
            "cell_stride": len(GRID_FIELDS),
            "fields": [
                {"name": name, "offset": i, "type": 1}  # UINT8
                for i, name in enumerate(GRID_FIELDS)
            ],
            "data": base64.b64encode(self.cells[::-1].tobytes()).decode("ascii"),
        }

    def log(self, e: dict, ns: int) -> dict:
        """An event as a log line: its kind, then its other fields as JSON."""
        kind = str(e.get("event"))
        rest = {k: v for k, v in e.items() if k not in ("tick", "robot", "event")}
        warn = (
            kind in _WARNINGS
            or (kind == "move" and not _granted_move(e))
            or (kind == "end" and not e.get("finished"))
        )
        robot = e.get("robot")
        return {
            "timestamp": _time(ns),
            "level": LOG_WARNING if warn else LOG_INFO,
            "message": f"tick {e.get('tick')}: {kind}"
            + (f" {json.dumps(rest, separators=(',', ':'))}" if rest else ""),
            "name": f"robot{robot}" if type(robot) is int and robot != WORLD_ID else "world",
        }


def _granted_move(e: dict) -> bool:
    return e.get("event") == "move" and e.get("granted") is True


def _yaw(src: tuple[int, int], dst: tuple[int, int]) -> float:
    """Heading of a step in the map frame (x along columns, y up: rows grow downwards)."""
    return math.atan2(src[0] - dst[0], dst[1] - src[1])


def _vec(x: float, y: float, z: float) -> dict:
    return {"x": float(x), "y": float(y), "z": float(z)}


def _rgb255(rgb) -> tuple[int, int, int]:
    r, g, b = (min(255, max(0, round(255 * float(v)))) for v in list(rgb)[:3])
    return r, g, b


# -- writing the file ---------------------------------------------------------------------


def check_target(path: Path, what: str = "--mcap") -> None:
    """Fail before any work when FILE cannot be written: a directory or a file in the way, or
    no permission. Creates nothing (its folder is made when the file is written)."""
    import os

    from bus.process import NodeError, check_out_dir

    if path.is_dir():
        raise ExportError(f"{what} {path}: is a directory")
    if path.exists() and not os.access(path, os.W_OK):
        raise ExportError(f"{what} {path}: not writable")
    try:
        check_out_dir(path.parent, what)
    except NodeError as err:
        raise ExportError(str(err)) from None


@dataclass(frozen=True, slots=True)
class ExportSummary:
    path: Path
    messages: dict[str, int]  # per topic
    ticks: int
    grid_every: int  # /coverage has a frame every this many ticks at most


def export_run(
    run_dir: str | Path, path: str | Path, *, tick_period_s: float = TICK_PERIOD_S
) -> ExportSummary:
    """Write RUN_DIR (an out dir of `sim` or `run`) to `path` as MCAP; ExportError on bad input."""
    from mcap.writer import CompressionType, Writer

    path = Path(path)
    if not (tick_period_s > 0 and math.isfinite(tick_period_s)):
        raise ExportError(
            f"--tick-period must be a positive number of seconds, got {tick_period_s}"
        )
    check_target(path)
    inputs = [Path(run_dir) / name for name in ("events.jsonl", "result.json")]
    if any(path.resolve() == p.resolve() for p in inputs):
        raise ExportError(f"--mcap {path}: would overwrite the run it is made of")
    run = read_run(run_dir)
    frames = _Frames(run, tick_period_s)
    counts: dict[str, int] = {}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("wb") as fh:
            writer = Writer(fh, compression=CompressionType.ZSTD)
            writer.start(profile="", library="sweepteam")
            schemas = {
                name: _register_schema(writer, name)
                for name in dict.fromkeys([*TOPICS.values(), POSE_SCHEMA])
            }
            channels = {
                topic: writer.register_channel(topic, "json", schemas[name])
                for topic, name in TOPICS.items()
            }
            for k in frames.ids:
                topic = f"/robots/{k}/pose"
                channels[topic] = writer.register_channel(topic, "json", schemas[POSE_SCHEMA])
            for topic, ns, message in frames.messages():
                data = json.dumps(message, separators=(",", ":")).encode()
                writer.add_message(channels[topic], ns, data, ns, sequence=counts.get(topic, 0))
                counts[topic] = counts.get(topic, 0) + 1
            writer.add_metadata("sweepteam", _metadata(run, frames))
            result_text = json.dumps(run.result, indent=2).encode()
            writer.add_attachment(0, 0, "result.json", "application/json", result_text)
            writer.finish()
    except OSError as err:
        raise ExportError(f"--mcap {path}: cannot write ({err.strerror or err})") from None
    return ExportSummary(path, counts, frames.last, frames.grid_every)


def _register_schema(writer, name: str) -> int:
    text = (SCHEMA_DIR / f"{name.removeprefix('foxglove.')}.json").read_bytes()
    return writer.register_schema(name, "jsonschema", text)


def _metadata(run: RunRecord, frames: _Frames) -> dict[str, str]:
    r = run.result
    return {
        "map": str(r.get("map", "")),
        "map_source": str(r.get("map_source", "")),
        "mode": str(r.get("mode", "")),
        "strategy": str(r.get("strategy", "")),
        "robots": ",".join(map(str, frames.ids)),
        "coverage": str(r.get("coverage", "")),
        "covered_cells": str(r.get("covered_cells", "")),
        "last_frame": str(frames.last),
        "tick_period_s": repr(frames.period),
        "cell_size_m": repr(run.cell_size_m),
        "origin_m": ",".join(map(repr, run.origin_m)),
        "frame_id": FRAME_ID,
    }


# -- the command --------------------------------------------------------------------------


def add_export_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="write a finished run as MCAP (Foxglove, ROS 2 tools)")
    p.add_argument(
        "run_dir", type=Path, help="an out dir of sim or run (events.jsonl, result.json)"
    )
    p.add_argument(
        "--mcap", type=Path, required=True, metavar="FILE", help="the .mcap file to write"
    )
    p.add_argument(
        "--tick-period",
        type=float,
        metavar="S",
        default=TICK_PERIOD_S,
        help=f"log time of one tick in seconds (default {TICK_PERIOD_S})",
    )


def add_record_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--record", type=Path, metavar="FILE", help="also write the run as MCAP (docs/export.md)"
    )


def cmd_export(args: argparse.Namespace) -> int:
    summary = export_run(args.run_dir, args.mcap, tick_period_s=args.tick_period)
    total = sum(summary.messages.values())
    print(f"sweepteam export: {total} messages, {summary.ticks} ticks -> {summary.path}")
    return 0


def record_run(out_dir: Path, path: Path | None, exit_code: int) -> int:
    """`--record FILE`: the finished run in `out_dir` as MCAP, if it left a result.json."""
    if path is None:
        return exit_code
    if not (out_dir / "result.json").is_file():
        print(f"sweepteam: no result.json in {out_dir}; nothing recorded", file=sys.stderr)
        return exit_code
    export_run(out_dir, path)
    return exit_code
