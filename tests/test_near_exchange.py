"""The near exchange (`--exchange near`) with real processes over real Zenoh: a team that hears
only the reservations of the robots in reach covers its floor with no collision, gives exactly
the paths of `sweepteam sim --exchange near`, and an observer written from docs/wire.md still
sees every robot's pose. Small maps, so that the suite stays short."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from deploy.launcher import launch_team
from deploy.scenario import build_scenario
from sim_world.simulator import SimOptions, simulate, write_outputs
from tests.test_integration_team import (
    POSITION_LINE,
    deadline_misses,
    granted_moves,
    unique_namespace,
    watch_positions,
)

pytestmark = pytest.mark.integration

HEARD = re.compile(r'received \{.*"reserve": (\d+).*\} in (\d+) ticks')


@pytest.mark.timeout(150)
@pytest.mark.parametrize(
    ("map_name", "robots", "zone_cells", "heard_at_most"),
    [("fig6", 4, 8, 1.5), ("fig5", 8, 3, 0.7)],
    ids=["fig6 x4 zones of 8", "fig5 x8 zones of 3"],
)
async def test_a_near_team_over_zenoh_covers_with_the_simulation_paths(
    tmp_path: Path, map_name: str, robots: int, zone_cells: int, heard_at_most: float
) -> None:
    """`heard_at_most`: the reservations a robot takes in per tick, as a share of its peers
    (all-to-all: 1, and more with the copies a robot sends again while a tick lasts)."""
    scenario = build_scenario(map_name, robots=robots, placement="corners", seed=0)
    options = SimOptions(
        seed=0, placement=scenario.placement, exchange="near", zone_cells=zone_cells
    )
    sim = simulate(scenario.grid_map, list(scenario.starts), options)
    write_outputs(sim, tmp_path / "sim", free=scenario.grid_map.free, title="near (sim)")
    assert sim.result["coverage"] == 1.0 and sim.result["collisions"] == 0
    async with launch_team(
        map=map_name,
        robots=robots,
        placement="corners",
        seed=0,
        mode="lockstep",
        out=tmp_path / "zenoh",
        namespace=unique_namespace(),
        timeout_s=100,
        tick_timeout_s=20.0,  # generous deadlines: a missed one would make the paths differ
        phase_timeout_s=10.0,
        exchange="near",
        zone_cells=zone_cells,
    ) as team:
        lines, err = await watch_positions(team, robots)
        outcome = await team.wait_done(timeout_s=110)
    result = outcome.result
    assert outcome.coverage == 1.0, result.get("verdict")
    assert outcome.collisions == 0, result.get("refusals")
    assert all(r["finished"] for r in result["robots"]) and outcome.exit_code == 0
    missed = deadline_misses(team)
    assert not missed, f"a deadline was missed (overloaded machine?), paths may differ: {missed}"
    # what each robot heard: its reach, not the whole team (the counts of its last log line)
    heard = [
        (int(m.group(1)), int(m.group(2)))
        for k in range(1, robots + 1)
        if (m := HEARD.search(team.process("robot", k).log_path.read_text()))
    ]
    share = sum(n for n, _ in heard) / sum(ticks * (robots - 1) for _, ticks in heard)
    assert len(heard) == robots and share <= heard_at_most, (share, heard)
    sim_moves = granted_moves(tmp_path / "sim" / "events.jsonl")
    zenoh_moves = granted_moves(tmp_path / "zenoh" / "events.jsonl")
    assert zenoh_moves == sim_moves
    # the observer of docs/wire.md saw every robot's pose (poses stay on robot/{id}/pose)
    assert b"Traceback" not in err, err.decode()
    seen = {int(m.group(2)) for line in lines if (m := POSITION_LINE.match(line))}
    assert seen == set(range(1, robots + 1)), lines[:20]
