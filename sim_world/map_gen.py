"""Generator of the built-in maps (`sim_world/maps/<name>.txt`).

    python -m sim_world.map_gen               # rewrite sim_world/maps/*.txt
    python -m sim_world.map_gen --check       # exit 1 if a file differs from what this writes
    python -m sim_world.map_gen --preview DIR # also write DIR/<name>.png to look at

Deterministic: every random choice draws from a `numpy.random.Generator` with a seed fixed below,
so the committed files are exactly what this writes. Every map is closed by its own border and
all of its free cells are 4-connected (`check_builtin` enforces both before anything is written).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from sim_world.map_files import format_ascii_map
from sim_world.maps import BUILTIN_MAPS, is_connected, largest_component_mask

MAPS_DIR = Path(__file__).resolve().parent / "maps"

# name -> seed; one seed per map so that changing one generator leaves the others' files alone.
SEEDS = {"office": 20240501, "warehouse": 20240502, "cave": 20240503, "maze": 20240504,
         "open256": 20240505}  # fmt: skip

Rect = tuple[int, int, int, int]  # rows r0..r1-1, cols c0..c1-1


def _room(rows: int, cols: int) -> np.ndarray:
    """All floor inside a one-cell border wall."""
    free = np.zeros((rows, cols), dtype=bool)
    free[1:-1, 1:-1] = True
    return free


def _block(free: np.ndarray, rects: list[Rect]) -> np.ndarray:
    for r0, r1, c0, c1 in rects:
        free[r0:r1, c0:c1] = False
    return free


def _place_if_isolated(free: np.ndarray, r0: int, c0: int, h: int, w: int) -> bool:
    """Make an obstacle of h x w at (r0, c0) if it and its 8-neighbour ring are all floor.

    An obstacle whose ring is floor cannot cut the floor in two: any path through it can go
    round it along the ring, which is itself 4-connected.
    """
    if r0 < 1 or c0 < 1 or r0 + h + 1 > free.shape[0] or c0 + w + 1 > free.shape[1]:
        return False
    if not free[r0 - 1 : r0 + h + 1, c0 - 1 : c0 + w + 1].all():
        return False
    free[r0 : r0 + h, c0 : c0 + w] = False
    return True


# -- the paper's two 30x30 workspaces --------------------------------------------------------------


def make_fig5() -> np.ndarray:
    """Closed room with four rectangular obstacles; robots start side by side at the top-left."""
    return _block(
        _room(30, 30),
        [
            (5, 10, 5, 11),  # block, upper left
            (4, 12, 18, 23),  # tall block, upper right
            (15, 23, 4, 10),  # tall block, lower left
            (17, 24, 15, 26),  # wide block, lower right
        ],
    )


def make_fig6() -> np.ndarray:
    """More complex room: L shapes, bars and blocks; four robots start in the corners."""
    return _block(
        _room(30, 30),
        [
            (4, 13, 4, 6),  # L shape, upright...
            (11, 13, 6, 12),  # ...and its foot
            (4, 6, 10, 22),  # long horizontal bar
            (9, 14, 16, 20),  # block
            (9, 11, 24, 29),  # bar from the east wall (dead end below it)
            (17, 26, 22, 24),  # L shape, upright...
            (17, 19, 15, 22),  # ...and its arm to the west
            (16, 26, 11, 13),  # vertical bar
            (19, 23, 3, 8),  # block, lower left
            (23, 26, 16, 20),  # small block
            (1, 3, 14, 15),  # stub from the north wall
        ],
    )


# -- larger maps -----------------------------------------------------------------------------------


def _split_widths(rng: np.random.Generator, start: int, stop: int, lo: int, hi: int) -> list[int]:
    """Cut columns start..stop-1 into rooms of lo..hi columns separated by 1-column walls.

    Returns the wall columns between rooms (the band's ends are walls already).
    """
    walls = []
    col = start
    while stop - col > hi:
        width = int(rng.integers(lo, hi + 1))
        if stop - (col + width + 1) < lo:  # leave room for a last room of at least lo
            width = stop - col - lo - 1
        walls.append(col + width)
        col += width + 1
    return walls


def _door(rng: np.random.Generator, lo: int, hi: int) -> tuple[int, int]:
    """A doorway of 2-3 cells somewhere in lo..hi-1 (hi exclusive), clear of the room's corners."""
    width = int(rng.integers(2, 4))
    first = int(rng.integers(lo + 1, max(lo + 2, hi - width)))
    return first, min(first + width, hi - 1)


Band = tuple[int, int, list[tuple[int, int]], str]  # top, bottom exclusive, column spans, side


def carve_room_bands(free: np.ndarray, rng: np.random.Generator, bands: list[Band]) -> list[Rect]:
    """Rooms 10-20 wide along each band's column spans, each with a door of 2-3 cells onto the
    corridor on the band's `side` (south: below it; north: above it); returns the rooms."""
    rooms: list[Rect] = []
    for top, bottom, spans, side in bands:
        for c_start, c_stop in spans:
            walls = _split_widths(rng, c_start, c_stop, 10, 20)
            edges = [c_start - 1, *walls, c_stop]
            for left, right in zip(edges[:-1], edges[1:], strict=True):
                r0, r1, c0, c1 = top, bottom, left + 1, right
                free[r0:r1, c0:c1] = True
                rooms.append((r0, r1, c0, c1))
                d0, d1 = _door(rng, c0 - 1, c1 + 1)
                door_row = r1 if side == "south" else r0 - 1
                free[door_row, d0:d1] = True
            # Some neighbouring rooms share a door too (loops make backtracking interesting).
            for wall in walls:
                if rng.random() < 0.35:
                    d0, d1 = _door(rng, top - 1, bottom + 1)
                    free[d0:d1, wall] = True
    return rooms


def place_desks(free: np.ndarray, rng: np.random.Generator, rooms: list[Rect]) -> None:
    """One to four desks (2 x 3-4, either way round) per room, each kept off walls and desks."""
    for r0, r1, c0, c1 in rooms:
        for _ in range(int(rng.integers(1, 5))):
            h, w = (
                (2, int(rng.integers(3, 5))) if rng.random() < 0.6 else (int(rng.integers(3, 5)), 2)
            )
            if r1 - r0 - 4 < h or c1 - c0 - 4 < w:
                continue
            _place_if_isolated(
                free,
                int(rng.integers(r0 + 2, r1 - 1 - h)),
                int(rng.integers(c0 + 2, c1 - 1 - w)),
                h,
                w,
            )


def cave_rock(rng: np.random.Generator, size: int) -> np.ndarray:
    """A size x size cellular-automaton cave's rock: 45% at random, then 5 rounds of 5-of-9
    (outside counts as rock), the border rock too."""
    rock = rng.random((size, size)) < 0.45
    for _ in range(5):
        rock[0, :] = rock[-1, :] = rock[:, 0] = rock[:, -1] = True
        padded = np.pad(rock, 1, constant_values=True)  # outside counts as rock
        count = sum(
            padded[1 + dr : 1 + dr + size, 1 + dc : 1 + dc + size].astype(np.int8)
            for dr in (-1, 0, 1)
            for dc in (-1, 0, 1)
        )
        rock = count >= 5
    rock[0, :] = rock[-1, :] = rock[:, 0] = rock[:, -1] = True
    return rock


def make_office() -> np.ndarray:
    """80x120 office: rooms off two corridors joined by a cross corridor, doors 2-3 cells, desks."""
    rng = np.random.default_rng(SEEDS["office"])
    rows, cols = 80, 120
    free = np.zeros((rows, cols), dtype=bool)
    corridors = [(25, 28), (52, 55)]  # rows r0..r1-1, full width
    cross = (58, 61)  # cross corridor columns, between the two corridors
    for r0, r1 in corridors:
        free[r0:r1, 1 : cols - 1] = True
    free[28:52, cross[0] : cross[1]] = True
    # Bands of rooms: (top row, bottom row exclusive, column spans, corridor side).
    bands = [
        (1, 24, [(1, cols - 1)], "south"),
        (29, 39, [(1, cross[0] - 1), (cross[1] + 1, cols - 1)], "north"),
        (40, 51, [(1, cross[0] - 1), (cross[1] + 1, cols - 1)], "south"),
        (56, 79, [(1, cols - 1)], "north"),
    ]
    rooms = carve_room_bands(free, rng, bands)
    place_desks(free, rng, rooms)
    return free


def make_warehouse() -> np.ndarray:
    """100x160 warehouse: shelf rows 1-2 thick, aisles 2-3 wide, cross aisles, two dock areas."""
    rng = np.random.default_rng(SEEDS["warehouse"])
    rows, cols = 100, 160
    free = _room(rows, cols)
    shelf_top, shelf_bottom = 12, 90  # shelving between the north and south docks
    # Shelf segments between the cross aisles (3 wide) and the side aisles.
    segments = [(4, 40), (43, 78), (81, 116), (119, 156)]
    row = shelf_top
    while True:
        thickness = 1 if rng.random() < 0.3 else 2
        if row + thickness > shelf_bottom:
            break
        for c0, c1 in segments:
            free[row : row + thickness, c0:c1] = False
        row += thickness + int(rng.integers(2, 4))
    # Pallets in the docks, never touching anything.
    for r_lo, r_hi in ((2, shelf_top - 3), (shelf_bottom + 2, rows - 3)):
        for _ in range(14):
            h, w = int(rng.integers(2, 4)), int(rng.integers(2, 5))
            r0 = int(rng.integers(r_lo, max(r_lo + 1, r_hi - h + 1)))
            c0 = int(rng.integers(3, cols - 3 - w))
            _place_if_isolated(free, r0, c0, h, w)
    return free


def make_cave() -> np.ndarray:
    """128x128 cellular-automaton cave (45% rock, 5 rounds of 5-of-9), only its largest part."""
    return largest_component_mask(~cave_rock(np.random.default_rng(SEEDS["cave"]), 128))


def make_maze() -> np.ndarray:
    """256x256 perfect maze of 3x3 coarse cells and 1-cell walls (recursive backtracker)."""
    rng = np.random.default_rng(SEEDS["maze"])
    size, coarse, pitch = 256, 63, 4
    offset = 1  # the 253x253 maze sits at (1, 1); the outer wall is 2-3 cells thick
    free = np.zeros((size, size), dtype=bool)

    def carve(i: int, j: int) -> None:
        r, c = offset + 1 + pitch * i, offset + 1 + pitch * j
        free[r : r + 3, c : c + 3] = True

    visited = np.zeros((coarse, coarse), dtype=bool)
    stack = [(0, 0)]
    visited[0, 0] = True
    carve(0, 0)
    steps = ((-1, 0), (1, 0), (0, -1), (0, 1))
    while stack:
        i, j = stack[-1]
        options = [
            (i + di, j + dj)
            for di, dj in steps
            if 0 <= i + di < coarse and 0 <= j + dj < coarse and not visited[i + di, j + dj]
        ]
        if not options:
            stack.pop()
            continue
        ni, nj = options[int(rng.integers(len(options)))]
        visited[ni, nj] = True
        carve(ni, nj)
        # Open the wall between the two cells: 3 cells wide, like the corridor.
        r0 = offset + 1 + pitch * min(i, ni)
        c0 = offset + 1 + pitch * min(j, nj)
        if ni != i:
            free[r0 + 3, c0 : c0 + 3] = True
        else:
            free[r0 : r0 + 3, c0 + 3] = True
        stack.append((ni, nj))
    return free


def make_open256() -> np.ndarray:
    """256x256 open floor with scattered pillars (2-4 cells a side), none touching another."""
    rng = np.random.default_rng(SEEDS["open256"])
    size = 256
    free = _room(size, size)
    placed = 0
    while placed < 90:
        h, w = int(rng.integers(2, 5)), int(rng.integers(2, 5))
        r0, c0 = int(rng.integers(4, size - 4 - h)), int(rng.integers(4, size - 4 - w))
        # Pillars keep 3 cells of floor between them, so no narrow squeeze appears.
        if free[r0 - 3 : r0 + h + 3, c0 - 3 : c0 + w + 3].all():
            free[r0 : r0 + h, c0 : c0 + w] = False
            placed += 1
    return free


GENERATORS: dict[str, Callable[[], np.ndarray]] = {
    "cave": make_cave,
    "fig5": make_fig5,
    "fig6": make_fig6,
    "maze": make_maze,
    "office": make_office,
    "open256": make_open256,
    "warehouse": make_warehouse,
}

SHAPES = {
    "cave": (128, 128),
    "fig5": (30, 30),
    "fig6": (30, 30),
    "maze": (256, 256),
    "office": (80, 120),
    "open256": (256, 256),
    "warehouse": (100, 160),
}


def check_builtin(name: str, free: np.ndarray) -> None:
    """Raise RuntimeError unless the map has its stated shape, a closed border, connected floor."""
    if free.shape != SHAPES[name]:
        raise RuntimeError(f"{name}: shape {free.shape}, expected {SHAPES[name]}")
    border = np.concatenate([free[0, :], free[-1, :], free[:, 0], free[:, -1]])
    if border.any():
        raise RuntimeError(f"{name}: the border is not all wall")
    if not is_connected(free):
        raise RuntimeError(f"{name}: free cells are not one 4-connected component")


def generate_all() -> dict[str, str]:
    """name -> the text of its `.txt` file, each map checked."""
    from sim_world.maps_large import GENERATED  # generated when loaded, not written

    if set(GENERATORS) | set(GENERATED) != set(BUILTIN_MAPS):
        raise RuntimeError("GENERATORS and maps.BUILTIN_MAPS name different maps")
    texts = {}
    for name in sorted(GENERATORS):
        free = GENERATORS[name]()
        check_builtin(name, free)
        texts[name] = format_ascii_map(free)
    return texts


def _write_preview(path: Path, free: np.ndarray, scale: int) -> None:
    from PIL import Image

    pixels = np.where(free, 255, 40).astype(np.uint8)
    image = Image.fromarray(pixels, mode="L")
    image.resize((free.shape[1] * scale, free.shape[0] * scale), Image.Resampling.NEAREST).save(
        path
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sim_world.map_gen", description=__doc__.split("\n")[0]
    )
    parser.add_argument(
        "--out", type=Path, default=MAPS_DIR, help="folder to write (default: the package's)"
    )
    parser.add_argument(
        "--check", action="store_true", help="compare with the files instead of writing"
    )
    parser.add_argument(
        "--preview", type=Path, help="also write <name>.png previews into this folder"
    )
    args = parser.parse_args(argv)
    texts = generate_all()
    if args.check:
        stale = []
        for name, text in texts.items():
            path = args.out / f"{name}.txt"
            if not path.is_file() or path.read_text(encoding="utf-8") != text:
                stale.append(name)
        if stale:
            print(
                f"out of date: {', '.join(stale)} (run python -m sim_world.map_gen)",
                file=sys.stderr,
            )
            return 1
        print(f"{len(texts)} built-in maps up to date in {args.out}")
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    for name, text in texts.items():
        (args.out / f"{name}.txt").write_text(text, encoding="utf-8", newline="\n")
    if args.preview is not None:
        from sim_world.map_files import parse_ascii_map

        args.preview.mkdir(parents=True, exist_ok=True)
        for name, text in texts.items():
            free = parse_ascii_map(text, source=name)
            _write_preview(args.preview / f"{name}.png", free, max(1, 600 // max(free.shape)))
    for name, text in texts.items():
        free_cells = text.count(".")
        rows = text.count("\n")
        print(f"{name:10s} {rows}x{len(text.split(chr(10))[0])} free={free_cells}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
