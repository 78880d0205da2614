"""Maps: the built-in maps, one loader for them and for map files, connectivity, and start
placement.

A map is a boolean grid, ``free[row, col]`` True on free floor, row 0 at the top of the image
(docs/design.md section 4). Cells outside the grid are walls everywhere in the system, so a map
that is not closed by its own border is closed by an implicit one; the loader never pads. The
file formats (PNG/PGM, ROS map_server YAML, Moving AI, ASCII) are `sim_world.map_files`; every
problem with a map is a `MapError` whose text is one line naming the file and the problem.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from sim_world.map_files import (
    YAML_SUFFIXES,
    MapError,
    coarse_cells,
    parse_ascii_map,
    pixels_per_cell,
    read_map_file,
    read_ros_yaml,
)

Cell = tuple[int, int]

# Built-in maps: name -> one-line description. The files (sim_world/maps/<name>.txt) are written
# by `python -m sim_world.map_gen`, which generates exactly these names.
BUILTIN_MAPS: dict[str, str] = {
    "cave": "128x128 cellular-automaton cave; only its largest 4-connected part is floor",
    "fig5": "30x30 closed room with four rectangular obstacles (paper Fig. 5; two robots)",
    "fig6": "30x30 room with L shapes, bars and blocks (paper Fig. 6; four robots in corners)",
    "maze": "256x256 maze: 3-cell corridors, 1-cell walls (recursive backtracker)",
    "cave1024": "1024x1024 cellular-automaton cave (as cave), its largest part; for scale runs",
    "office": "80x120 office: rooms off three corridors, 2-3 cell doorways, desks",
    "office1024": "1024x1024 office: room bands off long corridors and cross corridors, desks",
    "open256": "256x256 open floor with scattered pillars, for scale runs",
    "warehouse": "100x160 warehouse: long shelf rows, 2-3 cell aisles, cross aisles, docks",
}

# Real public maps shipped as files (sim_world/maps/real/, sources and licences in its README):
# name -> (file, one-line description). A name loads the file, as a path to it would.
REAL_MAPS: dict[str, tuple[str, str]] = {
    "turtlebot3_world": (
        "turtlebot3_world.yaml",
        "ROS map_server map of TurtleBot3's Gazebo world, 384x384 px at 0.05 m (ROBOTIS)",
    ),
    "depot": ("depot.yaml", "ROS map_server map of Nav2's depot, 604x307 px at 0.05 m"),
    "Berlin_1_256": ("Berlin_1_256.map", "Moving AI street map of Berlin, 256x256"),
    "den312d": ("den312d.map", "Moving AI Dragon Age dungeon, 81x65"),
    "room-32-32-4": ("room-32-32-4.map", "Moving AI 32x32 rooms with 1-cell doors"),
}
# A map spec may end in CELL_SIZE_TAG + metres: "floor.yaml#cell_size=0.2" is floor.yaml at
# 0.2 m cells. GridMap.source carries it, so other processes and `check` load the same grid.
CELL_SIZE_TAG = "#cell_size="


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class GridMap:
    """A loaded map. `free` is a read-only 2-D bool array (copy it to edit).

    Equality and hashing are by identity (an array has no single truth value to compare).
    """

    name: str  # built-in name, or the file's stem
    free: np.ndarray  # bool, shape (rows, cols), True = free floor, False = obstacle
    source: str  # "builtin:fig6" or the file path (with CELL_SIZE_TAG for coarse cells)
    description: str = ""
    # Obstacle cells the map does not know (ROS maps); None when the map knows every cell.
    unknown: np.ndarray | None = None
    cell_size_m: float | None = None  # side of a cell in metres, when the map says (ROS maps)
    origin_m: tuple[float, float] | None = None  # (x, y) of the grid's bottom-left corner

    def __post_init__(self) -> None:
        free = np.array(self.free, dtype=bool, copy=True, order="C")
        if free.ndim != 2 or free.size == 0:
            raise MapError(self.source, f"map must be a non-empty 2-D grid, got shape {free.shape}")
        free.setflags(write=False)
        object.__setattr__(self, "free", free)
        if self.unknown is not None:
            unknown = np.array(self.unknown, dtype=bool, copy=True, order="C") & ~free
            if unknown.shape != free.shape:
                raise MapError(self.source, f"unknown mask {unknown.shape} is not {free.shape}")
            unknown.setflags(write=False)
            object.__setattr__(self, "unknown", unknown)

    def __repr__(self) -> str:
        return (
            f"GridMap(name={self.name!r}, {self.rows}x{self.cols}, free_cells={self.free_cells}, "
            f"source={self.source!r})"
        )

    @property
    def rows(self) -> int:
        return int(self.free.shape[0])

    @property
    def cols(self) -> int:
        return int(self.free.shape[1])

    @property
    def free_cells(self) -> int:
        return int(self.free.sum())


# -- loading -------------------------------------------------------------------------------------


def load_map(spec: str | os.PathLike[str], *, cell_size_m: float | None = None) -> GridMap:
    """A built-in name (e.g. "fig6"), a shipped real map's name (REAL_MAPS), or a path to a
    .png/.pgm/.yaml/.yml/.map/.txt file, optionally ending in CELL_SIZE_TAG + metres.

    A plain string that names a built-in map is the built-in, whatever files lie around; any other
    string or path is a file. `cell_size_m` (or the tag) groups a ROS YAML map's pixels into
    cells of that side (`sim_world.map_files.coarse_cells`); other maps have no scale and refuse
    it. Raises MapError on every kind of bad input.
    """
    if isinstance(spec, str):
        spec, tagged = split_map_spec(spec)
        if tagged is not None and cell_size_m is None:
            cell_size_m = tagged
    if isinstance(spec, str) and spec in BUILTIN_MAPS:
        if cell_size_m is not None:
            raise MapError(spec, f"{_NO_SCALE} (a built-in map's cells are its robots)")
        return _load_builtin(spec)
    if isinstance(spec, str) and spec in REAL_MAPS:
        spec = str(real_map_path(spec))
    if isinstance(spec, str) and not spec.strip():
        raise MapError("<map>", f"empty map name (built-ins: {_known()})")
    path = Path(spec)
    suffix = path.suffix.lower()
    if isinstance(spec, str) and not suffix and os.sep not in spec and not path.exists():
        raise MapError(
            spec,
            f"no such file and no such built-in map (built-ins: {_known()}; "
            f"real maps: {', '.join(sorted(REAL_MAPS, key=str.lower))})",
        )
    if not path.exists():
        raise MapError(path, "file not found")
    if not path.is_file():
        raise MapError(path, "not a regular file")
    if suffix not in YAML_SUFFIXES:
        if cell_size_m is not None:
            raise MapError(path, f"{_NO_SCALE} ({suffix or 'this'} files say nothing of metres)")
        free = read_map_file(path)
        _check_has_free(free, path)
        return GridMap(name=path.stem, free=free, source=str(path))
    ros = read_ros_yaml(path)
    k = 1 if cell_size_m is None else pixels_per_cell(ros, cell_size_m, path)
    free, unknown = coarse_cells(ros, k)
    source = str(path) if k == 1 else f"{path}{CELL_SIZE_TAG}{cell_size_m!r}"
    if not free.any() and k > 1:
        raise MapError(
            path,
            f"no free cell at --cell-size {cell_size_m:g} m: every {k}x{k}-pixel cell holds an "
            "occupied or unknown pixel",
        )
    _check_has_free(free, path)
    return GridMap(
        name=path.stem,
        free=free,
        source=source,
        unknown=unknown,
        cell_size_m=k * ros.resolution,
        origin_m=(ros.origin[0], ros.origin[1]),
    )


_NO_SCALE = "--cell-size needs a ROS map_server YAML map, whose resolution gives metres per pixel"


def split_map_spec(spec: str) -> tuple[str, float | None]:
    """("floor.yaml", 0.2) for "floor.yaml#cell_size=0.2"; (spec, None) without the tag (or when
    the whole string is an existing file)."""
    head, tag, tail = spec.rpartition(CELL_SIZE_TAG)
    if not tag or Path(spec).exists():
        return spec, None
    try:
        return head, float(tail)
    except ValueError:
        raise MapError(
            spec, f"cell size {tail!r} after {CELL_SIZE_TAG!r} is not a number"
        ) from None


def real_map_path(name: str) -> Path:
    """The shipped file of a REAL_MAPS name."""
    return Path(str(resources.files("sim_world") / "maps" / "real" / REAL_MAPS[name][0]))


def add_metres(result: dict[str, Any], grid_map: GridMap) -> dict[str, Any]:
    """result.json's lengths and areas in metres beside the cells, when the map has a scale."""
    size = grid_map.cell_size_m
    if size is None:
        return result
    result["cell_size_m"] = size
    result["total_path_length_m"] = round(result["total_path_length"] * size, 3)
    result["reachable_area_m2"] = round(result["reachable_cells"] * size * size, 3)
    result["covered_area_m2"] = round(result["covered_cells"] * size * size, 3)
    for robot in result["robots"]:
        robot["path_length_m"] = round(robot["path_length"] * size, 3)
    return result


def builtin_map_names() -> list[str]:
    return sorted(BUILTIN_MAPS)


def describe_builtin_maps() -> list[dict[str, Any]]:
    """[{"name", "rows", "cols", "free_cells", "description"}] for every built-in, by name."""
    out = []
    for name in builtin_map_names():
        grid = _load_builtin(name)
        out.append(
            {
                "name": name,
                "rows": grid.rows,
                "cols": grid.cols,
                "free_cells": grid.free_cells,
                "description": grid.description,
            }
        )
    return out


def describe_real_maps() -> list[dict[str, Any]]:
    """[{"name", "rows", "cols", "free_cells", "description", "path"}] per shipped real map."""
    out = []
    for name in sorted(REAL_MAPS, key=str.lower):
        grid = load_map(name)
        out.append(
            {
                "name": name,
                "rows": grid.rows,
                "cols": grid.cols,
                "free_cells": grid.free_cells,
                "description": REAL_MAPS[name][1],
                "path": str(real_map_path(name)),
            }
        )
    return out


def _known() -> str:
    return ", ".join(builtin_map_names())


def _load_builtin(name: str) -> GridMap:
    source = f"builtin:{name}"
    from sim_world.maps_large import GENERATED, generated_map  # imports this module

    if name in GENERATED:  # generated when loaded, from a fixed seed
        free = generated_map(name)
        return GridMap(name=name, free=free, source=source, description=BUILTIN_MAPS[name])
    try:
        text = (resources.files("sim_world") / "maps" / f"{name}.txt").read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MapError(source, f"built-in map file is missing or unreadable ({exc})") from exc
    free = parse_ascii_map(text, source=source)
    _check_has_free(free, source)
    return GridMap(name=name, free=free, source=source, description=BUILTIN_MAPS[name])


def _check_has_free(free: np.ndarray, source: str | os.PathLike[str]) -> None:
    if free.size == 0:
        raise MapError(source, "map is empty")
    if not free.any():
        raise MapError(source, f"map has no free cell ({free.shape[0]}x{free.shape[1]})")


# -- connectivity --------------------------------------------------------------------------------


def _as_free(free: np.ndarray) -> np.ndarray:
    free = np.asarray(free, dtype=bool)
    if free.ndim != 2:
        raise ValueError(f"free must be a 2-D bool array, got shape {free.shape}")
    return free


def label_components(free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """4-connected components of the free cells: (labels, sizes).

    labels[r, c] is -1 on obstacles, else the component id; ids are numbered in row-major order
    of each component's first cell, and sizes[id] is its cell count. Runs of free cells per row
    are joined with union-find, so a 256x256 map takes milliseconds.
    """
    free = _as_free(free)
    rows, cols = free.shape
    padded = np.zeros((rows, cols + 2), dtype=np.int8)
    padded[:, 1:-1] = free
    edges = np.diff(padded, axis=1)
    run_row, run_start = np.nonzero(edges == 1)  # row-major order
    _, run_end = np.nonzero(edges == -1)
    parent = list(range(len(run_row)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    row_first = np.searchsorted(run_row, np.arange(rows + 1))
    for r in range(rows - 1):
        a0, a1 = int(row_first[r]), int(row_first[r + 1])
        b0, b1 = a1, int(row_first[r + 2])
        if a0 == a1 or b0 == b1:
            continue
        starts_a, ends_a = run_start[a0:a1], run_end[a0:a1]
        # Runs a (row r) and b (row r+1) touch when start_a < end_b and start_b < end_a.
        lo = np.searchsorted(ends_a, run_start[b0:b1], side="right")
        hi = np.searchsorted(starts_a, run_end[b0:b1], side="left")
        for offset in range(b1 - b0):
            for a in range(int(lo[offset]), int(hi[offset])):
                ra, rb = find(a0 + a), find(b0 + offset)
                if ra != rb:
                    parent[max(ra, rb)] = min(ra, rb)  # the root is the earliest run
    labels = np.full((rows, cols), -1, dtype=np.int32)
    ids: dict[int, int] = {}
    sizes: list[int] = []
    for i in range(len(run_row)):
        root = find(i)
        if root not in ids:
            ids[root] = len(sizes)
            sizes.append(0)
        comp = ids[root]
        r, s, e = int(run_row[i]), int(run_start[i]), int(run_end[i])
        labels[r, s:e] = comp
        sizes[comp] += e - s
    return labels, np.array(sizes, dtype=np.int64)


def is_connected(free: np.ndarray) -> bool:
    """True when the free cells form a single 4-connected component (and there is one)."""
    _, sizes = label_components(free)
    return len(sizes) == 1


def largest_component_mask(free: np.ndarray) -> np.ndarray:
    """The largest 4-connected component of free cells (ties: the one met first, row-major)."""
    labels, sizes = label_components(free)
    if len(sizes) == 0:
        return np.zeros(labels.shape, dtype=bool)
    return labels == int(np.argmax(sizes))


def reachable_mask(free: np.ndarray, starts: Iterable[Cell]) -> np.ndarray:
    """Free cells 4-connected to any start (robots sweep with 4-neighbour moves). bool array.

    Raises ValueError when a start is outside the map or on an obstacle.
    """
    free = _as_free(free)
    labels, _ = label_components(free)
    wanted = set()
    for start in starts:
        r, c = int(start[0]), int(start[1])
        if not (0 <= r < free.shape[0] and 0 <= c < free.shape[1]):
            raise ValueError(f"start {(r, c)} is outside the {free.shape[0]}x{free.shape[1]} map")
        if not free[r, c]:
            raise ValueError(f"start {(r, c)} is an obstacle cell")
        wanted.add(int(labels[r, c]))
    return np.isin(labels, sorted(wanted)) & free


# -- start placement -----------------------------------------------------------------------------


def _placement_cells(free: np.ndarray, n: int, what: str) -> np.ndarray:
    """The largest component's cells as an (k, 2) array in row-major order, checked against n."""
    if n < 0:
        raise ValueError(f"{what}: number of robots must be >= 0, got {n}")
    mask = largest_component_mask(_as_free(free))
    cells = np.argwhere(mask)
    if n > len(cells):
        raise MapError(
            what,
            f"cannot place {n} robots: the largest connected free region has {len(cells)} cells",
        )
    return cells


def _cells_out(cells: Iterable[Any]) -> list[Cell]:
    return [(int(r), int(c)) for r, c in cells]  # plain ints: cells go on the wire


def _border_point(rows: int, cols: int, distance: float) -> tuple[float, float]:
    """The point `distance` along the border through the corner cells, clockwise from top-left."""
    width, height = cols - 1, rows - 1
    perimeter = 2 * (width + height)
    d = distance % perimeter if perimeter else 0.0
    if d <= width:
        return 0.0, d
    d -= width
    if d <= height:
        return d, float(width)
    d -= height
    if d <= width:
        return float(height), width - d
    return height - (d - width), 0.0


def corner_starts(free: np.ndarray, n: int) -> list[Cell]:
    """n distinct start cells in the largest component, near the map's corners (paper Fig. 6).

    Robot k takes the free cell of the largest 4-connected component nearest (Euclidean, from
    cell centres) to its target, ties to the lowest row, then the lowest column; a cell already
    taken is skipped. Targets: robots 0-3 the corners top-left, top-right, bottom-left,
    bottom-right; robots 4..n-1 (m = n - 4 of them) points spread evenly around the map border,
    clockwise, starting at the middle of the top edge: robot 4+i at border distance
    (cols-1)/2 + i * perimeter / m (so with 8 robots on a square map: corners and edge midpoints).
    """
    cells = _placement_cells(free, n, "corner placement")
    rows, cols = np.asarray(free).shape
    targets: list[tuple[float, float]] = [
        (0.0, 0.0),
        (0.0, cols - 1.0),
        (rows - 1.0, 0.0),
        (rows - 1.0, cols - 1.0),
    ][:n]
    extra = n - len(targets)
    perimeter = 2 * (rows - 1 + cols - 1)
    for i in range(extra):
        targets.append(_border_point(rows, cols, (cols - 1) / 2 + i * perimeter / extra))
    taken = np.zeros(len(cells), dtype=bool)
    chosen = []
    rr, cc = cells[:, 0].astype(np.float64), cells[:, 1].astype(np.float64)
    for tr, tc in targets:
        d2 = (rr - tr) ** 2 + (cc - tc) ** 2
        d2[taken] = np.inf
        index = int(np.argmin(d2))  # first minimum = lowest row, then column
        taken[index] = True
        chosen.append(cells[index])
    return _cells_out(chosen)


def side_by_side_starts(free: np.ndarray, n: int) -> list[Cell]:
    """n adjacent free cells in one row, near the top-left (paper Fig. 5: S1 and S2 side by side).

    Among all runs of n consecutive cells of the largest component within a row, the one whose
    leftmost cell is nearest (Euclidean) to the top-left corner, ties to the lowest row; robots
    are numbered west to east. If no row has room for n, the first n cells met by a breadth-first
    search (east, south, west, north) from the component's cell nearest the top-left instead.
    """
    cells = _placement_cells(free, n, "side-by-side placement")
    if n == 0:
        return []
    shape = np.asarray(free).shape
    mask = np.zeros(shape, dtype=bool)
    mask[cells[:, 0], cells[:, 1]] = True
    # windows[r, c]: cells c..c+n-1 of row r are all in the component.
    counts = np.cumsum(np.pad(mask, ((0, 0), (1, 0))).astype(np.int32), axis=1)
    windows = (counts[:, n:] - counts[:, :-n]) == n
    if windows.any():
        wr, wc = np.nonzero(windows)
        index = int(np.argmin(wr.astype(np.int64) ** 2 + wc.astype(np.int64) ** 2))
        r, c = int(wr[index]), int(wc[index])
        return [(r, c + k) for k in range(n)]
    d2 = cells[:, 0].astype(np.int64) ** 2 + cells[:, 1].astype(np.int64) ** 2
    nearest = cells[int(np.argmin(d2))]
    first = (int(nearest[0]), int(nearest[1]))
    order = [first]
    seen = {first}
    queue = deque([first])
    while queue and len(order) < n:
        r, c = queue.popleft()
        for dr, dc in ((0, 1), (1, 0), (0, -1), (-1, 0)):
            nxt = (r + dr, c + dc)
            if 0 <= nxt[0] < shape[0] and 0 <= nxt[1] < shape[1] and mask[nxt] and nxt not in seen:
                seen.add(nxt)
                order.append(nxt)
                queue.append(nxt)
    return order[:n]


def random_starts(free: np.ndarray, n: int, rng: np.random.Generator) -> list[Cell]:
    """n distinct cells drawn uniformly from the largest component with `rng` (paper Fig. 7 runs).

    Draws rng.choice(k, size=n, replace=False) over the component's cells in row-major order, so
    the same seed gives the same cells in the same order.
    """
    cells = _placement_cells(free, n, "random placement")
    if n == 0:
        return []
    picks = rng.choice(len(cells), size=n, replace=False)
    return _cells_out(cells[picks])
