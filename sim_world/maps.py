"""Maps: one loader for every format (DESIGN.md section 7), the built-in maps, and start placement.

A map is a boolean grid, ``free[row, col]`` True on free floor, row 0 at the top of the image
(DESIGN.md section 2). Cells outside the grid are walls everywhere in the system, so a map that is
not closed by its own border is closed by an implicit one; the loader never pads.

Formats, chosen by the file's extension (case-insensitive):

- ``.png`` / ``.pgm``: an image read with Pillow. Light = free, dark = obstacle: a pixel is free
  when its grey value is above half the format's maximum (128..255 of 8 bits, 32768.. of 16 bits).
  Colour pixels use their luminance (ITU-R 601: 0.299 R + 0.587 G + 0.114 B); a fully
  transparent pixel is an obstacle.
- ``.yaml`` / ``.yml``: a ROS map_server map, decoded as map_server (ROS 1) decodes it; see
  `_load_ros_yaml`.
- ``.map``: a Moving AI benchmark map; ``.`` ``G`` ``S`` are passable, every other character is not.
- ``.txt``: ASCII, ``#`` obstacle and ``.`` free, nothing else.

Every problem with a map is a `MapError` whose text is one line naming the file and the problem.
"""

from __future__ import annotations

import math
import os
import re
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

Cell = tuple[int, int]

# Built-in maps: name -> one-line description. The files (sim_world/maps/<name>.txt) are written
# by `python -m sim_world.map_gen`, which generates exactly these names.
BUILTIN_MAPS: dict[str, str] = {
    "cave": "128x128 cellular-automaton cave; only its largest 4-connected part is floor",
    "fig5": "30x30 closed room with four rectangular obstacles (paper Fig. 5; two robots)",
    "fig6": "30x30 room with L shapes, bars and blocks (paper Fig. 6; four robots in corners)",
    "maze": "256x256 maze: 3-cell corridors, 1-cell walls (recursive backtracker)",
    "office": "80x120 office: rooms off three corridors, 2-3 cell doorways, desks",
    "open256": "256x256 open floor with scattered pillars, for scale runs",
    "warehouse": "100x160 warehouse: long shelf rows, 2-3 cell aisles, cross aisles, docks",
}

IMAGE_SUFFIXES = (".png", ".pgm")
YAML_SUFFIXES = (".yaml", ".yml")
MOVINGAI_PASSABLE = frozenset(".GS")
ROS_MODES = ("trinary", "scale", "raw")


class MapError(ValueError):
    """A map that cannot be used; str(err) is ONE line naming the file and the problem."""

    def __init__(self, source: str | os.PathLike[str], problem: str | None = None) -> None:
        # MapError(source, problem) -> "source: problem"; MapError("whole message") also works.
        self.source = _one_line(str(source)) if problem is not None else ""
        self.problem = _one_line(problem if problem is not None else str(source))
        super().__init__(f"{self.source}: {self.problem}" if self.source else self.problem)


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class GridMap:
    """A loaded map. `free` is a read-only 2-D bool array (copy it to edit).

    Equality and hashing are by identity (an array has no single truth value to compare).
    """

    name: str  # built-in name, or the file's stem
    free: np.ndarray  # bool, shape (rows, cols), True = free floor, False = obstacle
    source: str  # "builtin:fig6" or the file path
    description: str = ""

    def __post_init__(self) -> None:
        free = np.array(self.free, dtype=bool, copy=True, order="C")
        if free.ndim != 2 or free.size == 0:
            raise MapError(self.source, f"map must be a non-empty 2-D grid, got shape {free.shape}")
        free.setflags(write=False)
        object.__setattr__(self, "free", free)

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


def load_map(spec: str | os.PathLike[str]) -> GridMap:
    """A built-in name (e.g. "fig6") or a path to a .png/.pgm/.yaml/.yml/.map/.txt file.

    A plain string that names a built-in map is the built-in, whatever files lie around; any other
    string or path is a file. Raises MapError on every kind of bad input.
    """
    if isinstance(spec, str) and spec in BUILTIN_MAPS:
        return _load_builtin(spec)
    if isinstance(spec, str) and not spec.strip():
        raise MapError("<map>", f"empty map name (built-ins: {_known()})")
    path = Path(spec)
    suffix = path.suffix.lower()
    if isinstance(spec, str) and not suffix and os.sep not in spec and not path.exists():
        raise MapError(spec, f"no such file and no such built-in map (built-ins: {_known()})")
    if not path.exists():
        raise MapError(path, "file not found")
    if not path.is_file():
        raise MapError(path, "not a regular file")
    if suffix in IMAGE_SUFFIXES:
        free = free_from_image(_open_image(path), source=path)
    elif suffix in YAML_SUFFIXES:
        free = _load_ros_yaml(path)
    elif suffix == ".map":
        free = parse_movingai_map(_read_text(path), source=path)
    elif suffix == ".txt":
        free = parse_ascii_map(_read_text(path), source=path)
    else:
        known = ", ".join(IMAGE_SUFFIXES + YAML_SUFFIXES + (".map", ".txt"))
        raise MapError(path, f"unknown map extension {suffix or '(none)'!r} (known: {known})")
    _check_has_free(free, path)
    return GridMap(name=path.stem, free=free, source=str(path))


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


def _known() -> str:
    return ", ".join(builtin_map_names())


def _load_builtin(name: str) -> GridMap:
    source = f"builtin:{name}"
    try:
        text = (resources.files("sim_world") / "maps" / f"{name}.txt").read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MapError(source, f"built-in map file is missing or unreadable ({exc})") from exc
    free = parse_ascii_map(text, source=source)
    _check_has_free(free, source)
    return GridMap(name=name, free=free, source=source, description=BUILTIN_MAPS[name])


def _one_line(text: str) -> str:
    return re.sub(r"\s*[\r\n]+\s*", " ", str(text)).strip()


def _check_has_free(free: np.ndarray, source: str | os.PathLike[str]) -> None:
    if free.size == 0:
        raise MapError(source, "map is empty")
    if not free.any():
        raise MapError(source, f"map has no free cell ({free.shape[0]}x{free.shape[1]})")


def _read_text(path: Path) -> str:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise MapError(path, f"cannot read file: {exc.strerror or exc}") from exc
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise MapError(path, f"not UTF-8 text (byte {exc.start})") from exc


def _text_lines(text: str) -> list[str]:
    """Lines without their trailing whitespace, and without blank lines at the end."""
    lines = [line.rstrip() for line in text.splitlines()]
    while lines and not lines[-1]:
        lines.pop()
    return lines


def parse_ascii_map(text: str, *, source: str | os.PathLike[str] = "<text>") -> np.ndarray:
    """``#`` obstacle, ``.`` free; trailing whitespace and trailing blank lines are ignored.

    Strict: ragged rows or any other character raise MapError naming the line and column (1-based).
    Also the easy way to draw a map in a test. May return a map with no free cell.
    """
    lines = _text_lines(text)
    if not lines:
        raise MapError(source, "map is empty")
    width = len(lines[0])
    rows = []
    for number, line in enumerate(lines, start=1):
        bad = re.search(r"[^#.]", line)
        if bad:
            col = bad.start() + 1
            raise MapError(
                source,
                f"line {number}, column {col}: unexpected character {bad.group()!r} "
                "(only '#' obstacle and '.' free)",
            )
        if len(line) != width:
            raise MapError(
                source,
                f"line {number}, column {min(len(line), width) + 1}: row has {len(line)} cells, "
                f"line 1 has {width} (rows must all have the same length)",
            )
        rows.append(np.frombuffer(line.encode("ascii"), dtype=np.uint8) == ord("."))
    return np.array(rows, dtype=bool)


def format_ascii_map(free: np.ndarray) -> str:
    """The `parse_ascii_map` text of `free` (``#``/``.``, one row a line, final newline)."""
    free = np.asarray(free, dtype=bool)
    if free.ndim != 2:
        raise ValueError(f"map must be 2-D, got shape {free.shape}")
    chars = np.where(free, ord("."), ord("#")).astype(np.uint8)
    return "".join(row.tobytes().decode("ascii") + "\n" for row in chars)


def parse_movingai_map(text: str, *, source: str | os.PathLike[str] = "<text>") -> np.ndarray:
    """Moving AI format: ``type octile``, ``height H``, ``width W``, ``map``, then H rows of W."""
    lines = _text_lines(text)
    if not lines:
        raise MapError(source, "map is empty")
    size: dict[str, int] = {}
    for number, key in enumerate(("type", "height", "width"), start=1):
        if number > len(lines):
            raise MapError(source, f"line {number}: expected '{key} ...', got end of file")
        words = lines[number - 1].split()
        if len(words) != 2 or words[0].lower() != key:
            raise MapError(
                source, f"line {number}: expected '{key} ...', got {lines[number - 1]!r}"
            )
        if key == "type":
            if words[1].lower() != "octile":
                raise MapError(source, f"line 1: unsupported map type {words[1]!r} (only octile)")
        else:
            if not words[1].isdigit() or int(words[1]) <= 0:
                raise MapError(source, f"line {number}: {key} must be a positive integer")
            size[key] = int(words[1])
    if len(lines) < 4 or lines[3].strip().lower() != "map":
        got = repr(lines[3]) if len(lines) > 3 else "end of file"
        raise MapError(source, f"line 4: expected 'map', got {got}")
    height, width = size["height"], size["width"]
    body = lines[4:]
    if len(body) != height:
        raise MapError(
            source,
            f"line {5 + min(len(body), height)}: header says height {height}, "
            f"file has {len(body)} map lines",
        )
    free = np.zeros((height, width), dtype=bool)
    for index, line in enumerate(body):
        if len(line) != width:
            raise MapError(
                source, f"line {5 + index}: {len(line)} characters, header says width {width}"
            )
        free[index] = [ch in MOVINGAI_PASSABLE for ch in line]
    return free


# -- images --------------------------------------------------------------------------------------


def _open_image(path: Path) -> Any:
    from PIL import Image, UnidentifiedImageError  # Pillow is imported only when an image is read

    try:
        with Image.open(path) as image:
            image.load()
            return image.copy()
    except UnidentifiedImageError as exc:
        raise MapError(path, "not an image Pillow can read") from exc
    except Image.DecompressionBombError as exc:
        raise MapError(path, f"image too large ({exc})") from exc
    except (OSError, ValueError, SyntaxError) as exc:
        raise MapError(path, f"cannot read image: {exc}") from exc


def _image_channels(image: Any) -> tuple[np.ndarray, np.ndarray | None, float]:
    """(colour channels as float array (rows, cols, k), alpha or None, the format's max value)."""
    mode = image.mode
    if mode in ("I;16", "I;16L", "I;16B", "I;16N", "I"):
        # Pillow gives 16-bit PNG and PGM samples as 0..65535 (PGM rescaled from its maxval).
        grey = np.asarray(image, dtype=np.float64)
        return grey[:, :, None], None, 65535.0
    if mode == "F":
        raise ValueError("floating-point images are not supported")
    if "transparency" in image.info and mode in ("1", "L", "RGB", "P"):
        image, mode = image.convert("RGBA"), "RGBA"
    elif mode == "1":
        image, mode = image.convert("L"), "L"
    elif mode == "P":
        image, mode = image.convert("RGB"), "RGB"
    if mode not in ("L", "LA", "RGB", "RGBA"):
        image, mode = image.convert("RGBA"), "RGBA"
    data = np.asarray(image, dtype=np.float64)
    if data.ndim == 2:
        data = data[:, :, None]
    if mode in ("LA", "RGBA"):
        return data[:, :, :-1], data[:, :, -1], 255.0
    return data, None, 255.0


def free_from_image(image: Any, *, source: str | os.PathLike[str] = "<image>") -> np.ndarray:
    """Light = free: grey (or luminance) above half the maximum; fully transparent = obstacle."""
    try:
        colour, alpha, max_value = _image_channels(image)
    except ValueError as exc:
        raise MapError(source, f"cannot use image of mode {image.mode}: {exc}") from exc
    if colour.shape[2] == 3:
        grey = colour @ np.array([0.299, 0.587, 0.114])
    else:
        grey = colour[:, :, 0]
    free = 2.0 * grey > max_value
    if alpha is not None:
        free &= alpha > 0
    return free


def _load_ros_yaml(path: Path) -> np.ndarray:
    """A ROS map_server map: YAML metadata plus an image, decoded exactly as map_server does.

    Required keys (as in ROS 1 map_server): ``image`` (relative to the YAML's folder unless
    absolute), ``resolution`` (> 0), ``origin`` ([x, y, yaw]), ``negate`` (0/1),
    ``occupied_thresh`` and ``free_thresh`` (numbers in [0, 1]); optional ``mode``, one of
    ``trinary`` (default), ``scale``, ``raw``. Resolution and origin are checked, then dropped:
    the simulation works in cells.

    Per pixel, v = mean of the colour channels (in trinary mode map_server averages the alpha
    channel in too, and so do we); with negate, v = 255 - v. trinary/scale: p = (255 - v) / 255;
    p > occupied_thresh is occupied, p < free_thresh is free, anything between is unknown (or a
    scaled occupancy). raw: the occupancy is v itself, free only when it is 0.
    Only free cells are free here: **unknown and partly occupied cells are obstacles**.
    """
    import yaml  # PyYAML is imported only when a YAML map is read

    try:
        doc = yaml.safe_load(_read_text(path))
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise MapError(path, f"invalid YAML{where}: {getattr(exc, 'problem', exc)}") from exc
    if not isinstance(doc, dict):
        raise MapError(path, "ROS map YAML must be a mapping of keys (image, resolution, ...)")
    required = ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh")
    missing = [key for key in required if key not in doc]
    if missing:
        raise MapError(path, f"missing required key(s): {', '.join(missing)}")

    image_name = doc["image"]
    if not isinstance(image_name, str) or not image_name.strip():
        raise MapError(path, f"'image' must be a file name, got {image_name!r}")
    resolution = _yaml_number(path, doc, "resolution")
    if resolution <= 0:
        raise MapError(path, f"'resolution' must be > 0, got {resolution}")
    origin = doc["origin"]
    if not isinstance(origin, list) or len(origin) != 3:
        raise MapError(path, f"'origin' must be a list [x, y, yaw], got {origin!r}")
    for value in origin:
        _as_number(path, "origin", value)
    negate = doc["negate"]
    if negate not in (0, 1):  # also accepts true/false
        raise MapError(path, f"'negate' must be 0 or 1, got {negate!r}")
    occupied_thresh = _yaml_number(path, doc, "occupied_thresh")
    free_thresh = _yaml_number(path, doc, "free_thresh")
    for key, value in (("occupied_thresh", occupied_thresh), ("free_thresh", free_thresh)):
        if not 0.0 <= value <= 1.0:
            raise MapError(path, f"'{key}' must be in [0, 1], got {value}")
    mode = doc.get("mode", "trinary")
    if mode not in ROS_MODES:
        raise MapError(path, f"'mode' must be one of {', '.join(ROS_MODES)}, got {mode!r}")

    image_path = Path(image_name)
    if not image_path.is_absolute():
        image_path = path.parent / image_path
    if not image_path.is_file():
        raise MapError(path, f"image {image_name!r} not found (looked for {image_path})")
    image = _open_image(image_path)
    try:
        colour, alpha, max_value = _image_channels(image)
    except ValueError as exc:
        raise MapError(image_path, f"cannot use image of mode {image.mode}: {exc}") from exc
    channels = colour * (255.0 / max_value)
    if alpha is not None and channels.shape[2] == 1:
        # SDL, map_server's image loader, reads grey+alpha as RGBA.
        channels = np.repeat(channels, 3, axis=2)
    if alpha is not None and mode == "trinary":
        channels = np.concatenate([channels, alpha[:, :, None]], axis=2)
    v = channels.mean(axis=2)
    if negate:
        v = 255.0 - v
    if mode == "raw":
        return v.astype(np.int64) == 0  # map_server stores int(v); 0 is free
    p = (255.0 - v) / 255.0
    return (p < free_thresh) & ~(p > occupied_thresh)


def _yaml_number(path: Path, doc: dict[str, Any], key: str) -> float:
    return _as_number(path, key, doc[key])


def _as_number(path: Path, key: str, value: Any) -> float:
    # yaml-cpp (map_server) reads a quoted "0.65" as a number too; a bool is not a number.
    if isinstance(value, bool):
        raise MapError(path, f"'{key}' must be a number, got {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise MapError(path, f"'{key}' must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise MapError(path, f"'{key}' must be a finite number, got {value!r}")
    return number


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
