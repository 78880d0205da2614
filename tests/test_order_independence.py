"""Lockstep runs do not depend on the order in which a tick's messages arrive (DESIGN.md 4).

The in-process simulator delivers messages in one fixed order; a real bus does not. Here every
message travels on its own and a seeded random pick decides which arrives next (see
`tests/async_delivery.py`): the granted moves must be exactly those of `simulate`.
"""

from __future__ import annotations

import pytest

from deploy.scenario import build_scenario
from sim_world.simulator import SimOptions, simulate
from tests.async_delivery import run_shuffled


def _granted_moves(events: list[dict]) -> dict[int, list]:
    moves: dict[int, list] = {}
    for e in events:
        if e.get("event") == "move" and e["granted"]:
            moves.setdefault(e["robot"], []).append((e["tick"], tuple(e["src"]), tuple(e["dst"])))
    return moves


@pytest.mark.parametrize(
    ("map_name", "robots", "placement", "seed", "strategy"),
    [
        ("fig6", 4, "corners", 0, "paper"),
        ("fig6", 4, "random", 3, "paper"),
        ("fig6", 4, "random", 5, "improved"),
        ("fig6", 4, "random", 2, "greedy"),
        ("fig5", 8, "random", 1, "paper"),
    ],
)
@pytest.mark.parametrize("order_seed", [0, 1])
def test_any_delivery_order_gives_the_simulation_moves(
    map_name: str, robots: int, placement: str, seed: int, strategy: str, order_seed: int
) -> None:
    scenario = build_scenario(map_name, robots=robots, placement=placement, seed=seed)
    sim = simulate(scenario.grid_map, list(scenario.starts), SimOptions(strategy=strategy))
    expected = _granted_moves(sim.events)
    got = run_shuffled(
        scenario.grid_map.free, list(scenario.starts), seed=order_seed, strategy=strategy
    )
    got = {r: m for r, m in got.items() if m}
    assert got == expected
