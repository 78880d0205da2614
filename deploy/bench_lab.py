"""A team over three emulated hosts (`sweepteam lab`: three routers in a mesh) against the same
team on one router, in interleaved runs: ticks per second, CPU, and whether the paths are still
those of `sweepteam sim` (root needed).

    python -m deploy.bench_lab [--cases fig6:4,office:6] [--hosts 3] [--runs 3] [--out DIR]

Each run prints one JSON line: the case, the setting (`one-router` or `lab-3`), the world's
ticks per second (result.json), the team's CPU and wall time between coverage 0.1 and 0.9 (from
/proc, every process of the team, the routers included), coverage, world refusals, the overlap
and whether each robot's path length and end cell equal the simulator's. The settings
alternate (one-router, lab, one-router, ...) because a shared machine's speed drifts between
runs; the medians and the lab / one-router ratio of the medians close the output. The robots
keep their default deadlines and the 0.2 s hold: what this measures is what a user gets.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import time
from pathlib import Path

from deploy.bench_security import team_cpu_s
from deploy.lab import LabTeam
from deploy.lab_net import lab_network
from deploy.launcher import Team
from deploy.scenario import build_scenario
from deploy.team_config import TeamConfig
from sim_world.simulator import SimOptions, simulate


def sim_paths(map_name: str, robots: int) -> tuple[list, float]:
    """Each robot's (path length, end cell) in `sweepteam sim`, and the overlap."""
    scenario = build_scenario(map_name, robots=robots)
    outcome = simulate(scenario.grid_map, list(scenario.starts), SimOptions(seed=scenario.seed))
    robots_ = outcome.result["robots"]
    return [(r["path_length"], list(r["end"])) for r in robots_], outcome.result["overlap"]


async def _measure(team: Team) -> dict:
    await team.start()
    try:
        pids = [p.pid for p in team.processes if p.pid is not None]
        await team.wait_until(coverage=0.1, timeout_s=200)
        cpu0, t0 = team_cpu_s(pids), time.monotonic()
        await team.wait_until(coverage=0.9, timeout_s=300)
        cpu1, t1 = team_cpu_s(pids), time.monotonic()
        outcome = await team.wait_done(timeout_s=300)
    finally:
        await team.close()
    return {"cpu_s": round(cpu1 - cpu0, 2), "wall_s": round(t1 - t0, 2), "result": outcome.result}


async def one_run(map_name: str, robots: int, hosts: int, out: Path) -> dict:
    """One team: on one router (hosts 0) or over `hosts` emulated hosts."""
    config = TeamConfig(
        scenario=build_scenario(map_name, robots=robots), out_dir=out, timeout_s=300
    )
    if hosts == 0:
        measured = await _measure(Team(config))
    else:
        with lab_network(hosts) as net:
            measured = await _measure(LabTeam(config, net))
    result = measured.pop("result")
    return {
        "case": f"{map_name} x{robots}",
        "setting": "one-router" if hosts == 0 else f"lab-{hosts}",
        "ticks_per_s": result.get("ticks_per_s"),
        **measured,
        "coverage": result.get("coverage"),
        "refusals": result.get("collisions"),
        "overlap": result.get("overlap"),
        "paths": [(r["path_length"], list(r["end"])) for r in result.get("robots", [])],
        "load_1min": round(os.getloadavg()[0], 1),
    }


async def main_async(args: argparse.Namespace) -> int:
    cases = []
    for item in args.cases.split(","):
        name, _, n = item.partition(":")
        cases.append((name, int(n or 4)))
    rows: list[dict] = []
    for name, robots in cases:
        paths, overlap = sim_paths(name, robots)
        for i in range(args.runs):
            for hosts in (0, args.hosts):
                tag = "one-router" if hosts == 0 else f"lab-{hosts}"
                row = await one_run(name, robots, hosts, args.out / f"{name}{robots}-{tag}-{i + 1}")
                row["paths_equal_sim"] = row.pop("paths") == paths
                row["sim_overlap"] = overlap
                print(json.dumps(row), flush=True)
                rows.append(row)
    for name, robots in cases:
        case = f"{name} x{robots}"
        medians = {}
        for setting in ("one-router", f"lab-{args.hosts}"):
            mine = [r for r in rows if r["case"] == case and r["setting"] == setting]
            medians[setting] = statistics.median(r["ticks_per_s"] or 0 for r in mine)
            print(
                f"{case} {setting}: ticks/s median {medians[setting]}, CPU 0.1->0.9 median "
                f"{statistics.median(r['cpu_s'] for r in mine)} s, paths equal to sim in "
                f"{sum(r['paths_equal_sim'] for r in mine)} of {len(mine)}"
            )
        ratio = medians[f"lab-{args.hosts}"] / medians["one-router"] if medians["one-router"] else 0
        print(f"{case}: lab-{args.hosts} / one-router ticks/s = {ratio:.3f}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.bench_lab", description=__doc__)
    p.add_argument("--cases", default="fig6:4,office:6", help="MAP:ROBOTS,... (fig6:4,office:6)")
    p.add_argument("--hosts", type=int, default=3)
    p.add_argument("--runs", type=int, default=3, help="pairs of runs per case (default 3)")
    p.add_argument("--out", type=Path, default=Path("out") / "bench-lab")
    return asyncio.run(main_async(p.parse_args(argv)))


if __name__ == "__main__":
    sys.exit(main())
