"""What `--security mtls` costs: a lockstep team's rate and CPU with mtls against none, in
interleaved runs, and the time `sweepteam run --security mtls` takes to issue its PKI.

    python -m deploy.bench_security [--map fig6] [--robots 4] [--runs 3] [--out DIR]

For each run it prints one JSON line: the team's CPU (router, world, monitor and robots, from
/proc) and the wall time between coverage 0.1 and 0.9 (the same ticks with either setting: a
lockstep team takes the same paths), and the run's ticks per second. The pairs are interleaved
(none, mtls, none, ...) because a shared machine's speed drifts between runs. Linux only.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from deploy.launcher import Team, launch_team
from deploy.scenario import build_scenario
from deploy.team_config import TeamConfig


def team_cpu_s(pids: list[int]) -> float:
    """User + system CPU seconds of the processes `pids` so far (every thread of each)."""
    ticks = 0
    for pid in pids:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        ticks += int(fields[11]) + int(fields[12])
    return ticks / os.sysconf("SC_CLK_TCK")


async def one_run(map_name: str, robots: int, security: str, out: Path) -> dict:
    async with launch_team(
        map=map_name,
        robots=robots,
        out=out,
        security=security,
        timeout_s=300,
        tick_timeout_s=20.0,  # generous deadlines: a loaded machine must not change the paths
        phase_timeout_s=10.0,
    ) as team:
        pids = [p.pid for p in team.processes if p.pid is not None]
        await team.wait_until(coverage=0.1, timeout_s=200)
        cpu0, t0 = team_cpu_s(pids), time.monotonic()
        await team.wait_until(coverage=0.9, timeout_s=300)
        cpu1, t1 = team_cpu_s(pids), time.monotonic()
        outcome = await team.wait_done(timeout_s=300)
    return {
        "security": security,
        "cpu_s": round(cpu1 - cpu0, 2),
        "wall_s": round(t1 - t0, 2),
        "ticks_per_s": outcome.result.get("ticks_per_s"),
        "coverage": outcome.coverage,
        "collisions": outcome.collisions,
        "pki_issue_ms": round(team.pki_issue_s * 1000, 1),
        "load_1min": round(os.getloadavg()[0], 1),
    }


def pki_issue_ms(robots: int, repeat: int = 5) -> list[float]:
    """How long `Team.issue_pki` takes for a team of `robots`, `repeat` times."""
    times = []
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as tmp:
            scenario = build_scenario("office", robots=robots)
            team = Team(TeamConfig(scenario=scenario, out_dir=Path(tmp), security="mtls"))
            team.issue_pki()
            times.append(round(team.pki_issue_s * 1000, 1))
    return times


async def main_async(args: argparse.Namespace) -> int:
    rows: list[dict] = []
    for i in range(args.runs):
        for security in ("none", "mtls"):
            row = await one_run(args.map, args.robots, security, args.out / f"{security}-{i + 1}")
            print(json.dumps(row), flush=True)
            rows.append(row)
    for security in ("none", "mtls"):
        mine = [r for r in rows if r["security"] == security]
        print(
            f"{security}: ticks/s median {statistics.median(r['ticks_per_s'] for r in mine)}, "
            f"CPU 0.1->0.9 median {statistics.median(r['cpu_s'] for r in mine)} s"
        )
    issue = pki_issue_ms(args.robots)
    print(f"issuing a {args.robots}-robot PKI: {issue} ms (median {statistics.median(issue)})")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.bench_security", description=__doc__)
    p.add_argument("--map", default="fig6")
    p.add_argument("--robots", type=int, default=4)
    p.add_argument("--runs", type=int, default=3, help="pairs of runs (default 3)")
    p.add_argument("--out", type=Path, default=Path("out") / "bench-security")
    return asyncio.run(main_async(p.parse_args(argv)))


if __name__ == "__main__":
    sys.exit(main())
