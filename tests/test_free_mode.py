"""Free mode on a simulated clock: complete, no move refused, no two robots waiting for each other.

Each robot steps on its own clock at a random phase and every message has its own seeded random
latency, below half the reservation window (see `tests/free_delivery.py`). Some of these seeds
used to leave two robots each waiting for the other's reservation of the same cell until the
run timed out (CI caught one over Zenoh); others had a robot step onto a peer that its latest
reservation placed there.
"""

from __future__ import annotations

import pytest

from deploy.scenario import build_scenario
from sim_world.simulator import SimOptions, simulate
from tests.free_delivery import run_free


@pytest.mark.parametrize(
    ("map_name", "robots", "placement", "seeds"),
    [
        ("fig6", 4, "corners", [0, 2, 8, 9, 31, 35, 40, 82]),
        ("office", 4, "random", [0, 6, 15]),
        ("fig5", 8, "random", [1, 3, 9]),
    ],
)
def test_free_mode_covers_everything_without_refusals(
    map_name: str, robots: int, placement: str, seeds: list[int]
) -> None:
    for seed in seeds:
        scenario = build_scenario(map_name, robots=robots, placement=placement, seed=seed)
        free = scenario.grid_map.free
        lockstep = simulate(scenario.grid_map, list(scenario.starts), SimOptions())
        run = run_free(free, list(scenario.starts), seed=seed, limit_s=600)
        assert run.finished, f"seed {seed}: not done after {run.elapsed_s:.0f} s (simulated)"
        assert run.coverage == 1.0, f"seed {seed}"
        assert run.refusals == {}, f"seed {seed}"
        # waits are for a step or two, never for good: within 1.5x the lockstep makespan
        steps_s = 1.5 * lockstep.result["makespan"] * 0.05
        assert run.elapsed_s < steps_s + 1.0, f"seed {seed}: {run.elapsed_s:.1f} s"


def test_free_mode_on_a_simulated_clock_is_reproducible() -> None:
    scenario = build_scenario("fig6", robots=4, placement="random", seed=4)
    runs = [run_free(scenario.grid_map.free, list(scenario.starts), seed=7) for _ in range(2)]
    assert runs[0] == runs[1]
