"""The million-cell built-in maps, generated when loaded (a 1024x1024 text file would be 1 MB).

Like `sim_world.map_gen`'s, every random choice draws from a `numpy.random.Generator` with a seed
fixed below, so a name always gives the same grid; every map is closed by its own border and its
free cells are 4-connected (checked when generated).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache

import numpy as np

from sim_world.map_gen import carve_room_bands, cave_rock, place_desks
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
    rooms = carve_room_bands(free, rng, [(top, bottom, spans, side) for top, bottom, side in bands])
    place_desks(free, rng, rooms)
    free[0, :] = free[-1, :] = free[:, 0] = free[:, -1] = False
    return largest_component_mask(free)


def make_cave_floor(size: int, seed: int) -> np.ndarray:
    """A size x size cellular-automaton cave (45% rock, 5 rounds of 5-of-9, as the built-in
    `cave`), only its largest 4-connected part."""
    return largest_component_mask(~cave_rock(np.random.default_rng(seed), size))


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
