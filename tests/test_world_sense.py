"""The world's precomputed wall masks and body map sense what a scan of the 8 neighbours does."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.core.grid import NEIGHBOUR_OFFSETS
from sim_world.world import World


@settings(max_examples=150, deadline=None)
@given(
    rows=st.integers(1, 8),
    cols=st.integers(1, 8),
    seed=st.integers(0, 2**31),
    robots=st.integers(1, 5),
    moves=st.lists(st.tuples(st.integers(1, 5), st.sampled_from(NEIGHBOUR_OFFSETS)), max_size=20),
)
def test_sense_equals_a_scan_of_the_neighbours(
    rows: int, cols: int, seed: int, robots: int, moves: list
) -> None:
    rng = np.random.default_rng(seed)
    free = rng.random((rows, cols)) < 0.7
    cells = [(r, c) for r in range(rows) for c in range(cols) if free[r, c]]
    if not cells:
        return
    picks = rng.choice(len(cells), min(robots, len(cells)), replace=False)
    world = World(free, {i + 1: cells[j] for i, j in enumerate(picks)}, lockstep=False)
    for robot, (dr, dc) in moves:  # bodies move: the cell -> robot map follows them
        if robot in world.positions:
            r, c = world.positions[robot]
            world.move(robot, (r + dr, c + dc))
        for rid in world.positions:
            cell, obstacles, occupied = world.sense(rid)
            r, c = cell
            around = [(r + a, c + b) for a, b in NEIGHBOUR_OFFSETS]
            inside = [0 <= a < rows and 0 <= b < cols for a, b in around]
            walls = tuple(n for n, ok in zip(around, inside, strict=True) if not ok or not free[n])
            bodies = set(world.positions.values())
            assert obstacles == walls
            assert occupied == tuple(n for n in around if n in bodies)
            assert all(world.robot_at(p) == q for q, p in world.positions.items())
