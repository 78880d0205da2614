"""`sweepteam bench exchange`: what the near exchange costs in coverage quality.

The same scenarios (map, team size, corner starts, seed) in the in-process simulator with
`--exchange all` and `--exchange near`: coverage, collisions, overlap and makespan of each, and
the overlap of near relative to all (`overlap_ratio`, 1.0 = equal). The bus figures of both
exchanges (ticks/s, CPU and receptions per robot) are `sweepteam bench bus`'s.
"""

from __future__ import annotations

import multiprocessing
import time
from typing import Any

from bus.zones import ALL, NEAR, ZONE_CELLS

FULL_MAPS = ("office", "warehouse", "cave")
FULL_TEAMS = (4, 16, 32)
QUICK_MAPS = ("fig6",)
QUICK_TEAMS = (4,)


def run_exchange_case(case: tuple[str, int, str, int, int]) -> dict[str, Any]:
    """One (map, robots, exchange, zone_cells, seed) in process (top level, for a worker)."""
    from deploy.scenario import build_scenario
    from sim_world.simulator import SimOptions, simulate

    name, robots, exchange, zone_cells, seed = case
    scenario = build_scenario(name, robots=robots, placement="corners", seed=seed)
    t0 = time.perf_counter()
    outcome = simulate(
        scenario.grid_map,
        list(scenario.starts),
        SimOptions(seed=seed, placement="corners", exchange=exchange, zone_cells=zone_cells),
        wall_clock=time.perf_counter,
    )
    r = outcome.result
    received = sum(r["messages"].get(t, 0) for t in ("reserve",))
    return {
        "map": name,
        "robots": robots,
        "exchange": exchange,
        "coverage": r["coverage"],
        "collisions": r["collisions"],
        "overlap": r["overlap"],
        "makespan": r["makespan"],
        "ticks": r["ticks"],
        "reserves_sent": received,
        "wall_s": round(time.perf_counter() - t0, 2),
    }


def run_exchange_bench(
    *, quick: bool, seed: int, workers: int = 2, zone_cells: int = ZONE_CELLS
) -> dict[str, Any]:
    maps, teams = (QUICK_MAPS, QUICK_TEAMS) if quick else (FULL_MAPS, FULL_TEAMS)
    cases = [(m, n, ex, zone_cells, seed) for m in maps for n in teams for ex in (ALL, NEAR)]
    t0 = time.perf_counter()
    if workers > 1:
        with multiprocessing.get_context("spawn").Pool(workers, maxtasksperchild=1) as pool:
            runs = pool.map(run_exchange_case, cases, chunksize=1)
    else:
        runs = [run_exchange_case(c) for c in cases]
    rows = []
    for i in range(0, len(runs), 2):
        a, n = runs[i], runs[i + 1]
        rows.append(
            {
                "map": a["map"],
                "robots": a["robots"],
                "all": a,
                "near": n,
                "overlap_ratio": round(n["overlap"] / a["overlap"], 4) if a["overlap"] else None,
            }
        )
    return {
        "zone_cells": zone_cells,
        "placement": "corners",
        "seed": seed,
        "rows": rows,
        "wall_time_s": round(time.perf_counter() - t0, 1),
    }


def format_exchange_table(doc: dict[str, Any]) -> list[str]:
    lines = [
        f"exchange: all vs near (zones of {doc['zone_cells']} cells), in process, corner starts",
        f"{'map':<10} {'robots':>6} {'cov all':>8} {'cov near':>8} {'coll':>5} "
        f"{'overlap all':>11} {'overlap near':>12} {'ratio':>6} {'makespan a/n':>13}",
    ]
    for row in doc["rows"]:
        a, n = row["all"], row["near"]
        lines.append(
            f"{row['map']:<10} {row['robots']:>6} {a['coverage']:>8.4f} {n['coverage']:>8.4f} "
            f"{a['collisions'] + n['collisions']:>5} {a['overlap']:>11.4f} {n['overlap']:>12.4f} "
            f"{row['overlap_ratio']:>6.3f} {a['makespan']:>6}/{n['makespan']:<6}"
        )
    return lines


if __name__ == "__main__":  # python -m deploy.bench_exchange [--quick]: the table alone
    import json
    import sys

    doc = run_exchange_bench(quick="--quick" in sys.argv, seed=0)
    print("\n".join(format_exchange_table(doc)))
    print(json.dumps(doc))
