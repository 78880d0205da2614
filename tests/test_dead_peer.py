"""A robot that dies between its reservation and its move leaves no hole in the coverage.

In lockstep its peers settle the tick with its proposal in it, so they believe it moved; it did
not. Before the fix they kept a phantom on a cell nobody covered and looped on it until the run
timed out (`sweepteam faults --scenario kill-one --seeds 3` on fig6 caught it: 613 of 614 cells).
Now a robot that sees a departed peer's cell empty forgets where the peer was, and a body it
cannot explain marks its cell covered (a robot stands there). Deliveries are in a seeded random
order (`tests/async_delivery.py`).
"""

from __future__ import annotations

import numpy as np
import pytest

from deploy.scenario import build_scenario
from sim_world.maps import reachable_mask
from tests.async_delivery import run_shuffled


def _final_cells(starts, moves) -> dict[int, tuple[int, int]]:
    cells = {r: s for r, s in enumerate(starts, start=1)}
    for r, ms in moves.items():
        if ms:
            cells[r] = ms[-1][2]
    return cells


@pytest.mark.parametrize(
    ("placement", "seed", "kill_at"),
    [
        ("corners", 0, {1: 128}),  # the faults run's case: robot 1 about to step south
        ("corners", 0, {1: 121}),
        ("corners", 0, {3: 60}),
        ("random", 4, {2: 90}),
        ("random", 7, {1: 40, 4: 150}),
    ],
)
def test_survivors_cover_what_they_can_reach(placement: str, seed: int, kill_at) -> None:
    scenario = build_scenario("fig6", robots=4, placement=placement, seed=seed)
    free, starts = scenario.grid_map.free, list(scenario.starts)
    moves = run_shuffled(free, starts, seed=seed, kill_at=kill_at, max_ticks=3000)
    final = _final_cells(starts, moves)
    floor = np.array(free, dtype=bool)
    for dead in kill_at:
        floor[final[dead]] = False  # its body stays where the world has it
    survivors = [final[r] for r in final if r not in kill_at]
    reachable = reachable_mask(floor, survivors)
    covered = np.zeros_like(floor)
    for s in starts:
        covered[s] = True
    for ms in moves.values():
        for _, _, dst in ms:
            covered[dst] = True
    missed = [tuple(map(int, c)) for c in np.argwhere(reachable & ~covered)]
    assert missed == []
