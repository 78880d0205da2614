"""The million-cell built-in maps, generated when loaded (a 1024x1024 text file would be 1 MB).

Like `sim_world.map_gen`'s, every random choice draws from a `numpy.random.Generator` with a seed
fixed below, so a name always gives the same grid; every map is closed by its own border and its
free cells are 4-connected (checked when generated).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache

import numpy as np

from sim_world.map_gen import _door, _place_if_isolated, _split_widths
from sim_world.maps import is_connected, largest_component_mask

SEEDS = {"office1024": 20261217, "cave1024": 20261218}
SIZE = 1024
CORRIDOR = 3  # corridor width, rows or columns
CROSS_PITCH = 128  # a cross corridor about every this many columns


def make_office_floor(size: int, seed: int) -> np.ndarray:
    """A size x size office floor: long corridors 3 cells wide, each with a band of rooms on
    either side (doors of 2-3 cells onto it, some doors between neighbours, desks), joined by
    cross corridors running the whole height."""
    rng = np.random.default_rng(seed)
    free = np.zeros((size, size), dtype=bool)
    cross_starts = list(range(CROSS_PITCH // 2, size - CROSS_PITCH // 2, CROSS_PITCH))
    spans, left = [], 1
    for c0 in cross_starts:
        spans.append((left, c0 - 1))
        left = c0 + CORRIDOR + 1
    spans.append((left, size - 1))
    bands: list[tuple[int, int, str]] = []  # (top, bottom exclusive, side of its corridor)
    row = 1
    while True:
        h_north = int(rng.integers(10, 16))  # a band whose doors open south onto the corridor
        h_south = int(rng.integers(10, 16))  # the band below the corridor, doors to the north
        bottom = row + h_north + 1 + CORRIDOR + 1 + h_south
        if bottom > size - 1:
            break
        corridor = row + h_north + 1
        free[corridor : corridor + CORRIDOR, 1 : size - 1] = True
        bands.append((row, row + h_north, "south"))
        bands.append((corridor + CORRIDOR + 1, bottom, "north"))
        row = bottom + 1
    # the rows below the last corridor band: one more band of rooms, doors to the corridor above
    if size - 1 - row >= 6 and bands:
        last_top, last_bottom, _ = bands[-1]
        bands[-1] = (last_top, size - 1, "north")
    last_row = max(b for _, b, _ in bands)
    for c0 in cross_starts:
        free[1:last_row, c0 : c0 + CORRIDOR] = True
    rooms: list[tuple[int, int, int, int]] = []
    for top, bottom, side in bands:
        for c_start, c_stop in spans:
            walls = _split_widths(rng, c_start, c_stop, 10, 20)
            edges = [c_start - 1, *walls, c_stop]
            for left_wall, right_wall in zip(edges[:-1], edges[1:], strict=True):
                r0, r1, c0, c1 = top, bottom, left_wall + 1, right_wall
                free[r0:r1, c0:c1] = True
                rooms.append((r0, r1, c0, c1))
                d0, d1 = _door(rng, c0 - 1, c1 + 1)
                free[r1 if side == "south" else r0 - 1, d0:d1] = True
            for wall in walls:
                if rng.random() < 0.35:
                    d0, d1 = _door(rng, top - 1, bottom + 1)
                    free[d0:d1, wall] = True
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
    free[0, :] = free[-1, :] = free[:, 0] = free[:, -1] = False
    return largest_component_mask(free)


def make_cave_floor(size: int, seed: int) -> np.ndarray:
    """A size x size cellular-automaton cave (45% rock, 5 rounds of 5-of-9, as the built-in
    `cave`), only its largest 4-connected part."""
    rng = np.random.default_rng(seed)
    rock = rng.random((size, size)) < 0.45
    for _ in range(5):
        rock[0, :] = rock[-1, :] = rock[:, 0] = rock[:, -1] = True
        padded = np.pad(rock, 1, constant_values=True)
        count = sum(
            padded[1 + dr : 1 + dr + size, 1 + dc : 1 + dc + size].astype(np.int8)
            for dr in (-1, 0, 1)
            for dc in (-1, 0, 1)
        )
        rock = count >= 5
    rock[0, :] = rock[-1, :] = rock[:, 0] = rock[:, -1] = True
    return largest_component_mask(~rock)


GENERATED: dict[str, Callable[[], np.ndarray]] = {
    "office1024": lambda: make_office_floor(SIZE, SEEDS["office1024"]),
    "cave1024": lambda: make_cave_floor(SIZE, SEEDS["cave1024"]),
}


@lru_cache(maxsize=2)
def generated_map(name: str) -> np.ndarray:
    """The grid of a generated built-in (read-only), checked: closed border, one component."""
    free = GENERATED[name]()
    border = np.concatenate([free[0, :], free[-1, :], free[:, 0], free[:, -1]])
    if free.shape != (SIZE, SIZE) or border.any() or not is_connected(free):
        raise RuntimeError(f"{name}: generated grid is not a closed, connected {SIZE}x{SIZE}")
    free.setflags(write=False)
    return free
