"""What issue 13's flood does to a running team: `python -m deploy.bench_flood`.

    python -m deploy.bench_flood [--map office] [--robots 4] [--baseline-s 6] [--flood-s 25]
                                 [--after-s 10] [--pace-ms 10] [--out DIR]

A lockstep team over a real router (`launch_team`), and beside it, as processes of their own,
the flood of `deploy.faults.flood` (one raw Zenoh client) and a raw tick watcher. It measures:

- the world's tick rate: before the flood (the baseline), during it, and when it is back: the
  time from the flood's end until the rate over a 1 s window is at least 90% of the baseline;
- the longest gap between two ticks during the flood (the team kept ticking, or froze);
- each process's VmRSS: the median over the baseline window, the peak from the flood's start
  to the end of the measurement, and the difference;
- what was shed and refused: the monitor's `dropped` (result.json) and the robots' and the
  world's `not believed:` lines.

`--pace-ms` delays every robot's reservation by that much (seeded chaos on `reserve`, which
leaves a lockstep team's paths as they are), so that the team runs long enough to see the
flood's end; 0 lets it run flat out. Prints one table and writes flood.json into `--out`.
Linux only (/proc).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from deploy.faults.adversary_judges import not_believed
from deploy.faults.flood import FloodSpec, read_flood_report, start_flood_process
from deploy.faults.tick_watch import (
    TickWatcher,
    longest_gap,
    rate,
    recovery_s,
    rss_figures,
    sample_rss,
    tick_at,
)
from deploy.launcher import launch_team


async def run_flood_bench(
    *,
    map_name: str = "office",
    robots: int = 4,
    baseline_s: float = 6.0,
    after_s: float = 10.0,
    pace_ms: float = 10.0,
    spec: FloodSpec | None = None,
    out: Path,
) -> dict[str, Any]:
    """One team, one flood: the figures of the module docstring, as a dict (flood.json)."""
    spec = replace(spec or FloodSpec(), robots=tuple(range(1, robots + 1)))
    pace = {}
    if pace_ms > 0:
        d = pace_ms / 1000.0
        pace = {
            r: ["--chaos", f"delay={d:g}-{d:g},families=reserve,seed={r}"]
            for r in range(1, robots + 1)
        }
    samples: list[tuple[float, dict[str, float]]] = []
    async with launch_team(
        map=map_name,
        robots=robots,
        out=out / "team",
        timeout_s=baseline_s + spec.duration_s + after_s + 60,
        robot_args=pace,
    ) as team:
        watcher = await asyncio.to_thread(TickWatcher, team.listen, team.keys.root)
        sampler = asyncio.ensure_future(sample_rss(team, samples))
        try:
            while not watcher.snapshot():  # the team ticks
                if team.over:
                    raise RuntimeError("the team ended before it ticked")
                await asyncio.sleep(0.05)
            t0 = time.time()
            await asyncio.sleep(baseline_s)
            flood_log = out / "flood.log"
            proc = start_flood_process(team.listen, team.keys.root, spec, log_path=flood_log)
            await asyncio.to_thread(proc.wait)
            report = read_flood_report(flood_log)
            await asyncio.sleep(after_s)
            t_end = time.time()
            ticks = watcher.snapshot()
            finished_in_window = team.over
            outcome = await team.wait_done(timeout_s=300)
        finally:
            sampler.cancel()
            await asyncio.to_thread(watcher.close)
    t_flood, t_flood_end = report["started_wall"], report["ended_wall"]
    baseline = rate(ticks, t0, t_flood)
    last_tick_at = ticks[-1][0] if ticks else t_end
    # a team that finished stops ticking: that is not a stall
    until = last_tick_at if outcome.result.get("verdict") == "finished" else t_end
    logs = out / "team" / "logs"
    return {
        "map": map_name,
        "robots": robots,
        "pace_ms": pace_ms,
        "flood": report,
        "ticks_per_s": {
            "baseline": round(baseline, 1),
            "flood": round(rate(ticks, t_flood, t_flood_end), 1),
            "after": round(rate(ticks, t_flood_end, until), 1) if until > t_flood_end else None,
        },
        "longest_gap_in_flood_s": round(longest_gap(ticks, t_flood, min(t_flood_end, until)), 3),
        "ticks_in_flood": tick_at(ticks, t_flood_end) - tick_at(ticks, t_flood),
        "recovery_s": recovery_s(ticks, t_flood_end, baseline, until),
        "finished_before_end_of_measurement": finished_in_window,
        "rss": rss_figures(samples, t0, t_flood, t_end),
        "result": {
            k: outcome.result.get(k) for k in ("coverage", "collisions", "verdict", "ticks")
        },
        "dropped_monitor": outcome.result.get("dropped", {}),
        "not_believed": {
            p.name.removesuffix(".log"): not_believed(p)
            for p in sorted(logs.glob("*.log"))
            if p.stem in ("world",) or p.stem.startswith("robot")
        },
    }


def format_flood_table(doc: dict[str, Any]) -> str:
    t, f = doc["ticks_per_s"], doc["flood"]
    rates = ", ".join(f"{k} {v:,.0f}/s" for k, v in f["rates"].items() if k != "token")
    lines = [
        f"flood bench: {doc['map']} x{doc['robots']}, lockstep, reserves paced "
        f"{doc['pace_ms']:g} ms; flood {f['duration_s']:.1f} s: {rates}, "
        f"{f['sent'].get('token', 0)} tokens, {f['bytes_sent'] / 2**20:,.0f} MiB",
        f"ticks/s: baseline {t['baseline']}, during the flood {t['flood']}, after "
        f"{t['after']}; longest gap in the flood {doc['longest_gap_in_flood_s']} s; back to 90% "
        f"of baseline {doc['recovery_s']} s after the flood's end",
        f"result: {doc['result']}",
        f"{'process':>9} {'base MB':>8} {'peak MB':>8} {'growth':>7}",
    ]
    for name, r in doc["rss"].items():
        lines.append(
            f"{name:>9} {r['baseline_mb']:>8.1f} {r['peak_mb']:>8.1f} {r['growth_mb']:>+7.1f}"
        )
    lines.append(f"monitor dropped: {doc['dropped_monitor']}")
    for name, counts in doc["not_believed"].items():
        lines.append(f"{name} not believed: {counts}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.bench_flood", description=__doc__)
    p.add_argument("--map", default="office")
    p.add_argument("--robots", type=int, default=4)
    p.add_argument("--baseline-s", type=float, default=6.0)
    p.add_argument("--flood-s", type=float, default=25.0)
    p.add_argument("--after-s", type=float, default=10.0)
    p.add_argument("--pace-ms", type=float, default=10.0)
    p.add_argument("--poses-per-s", type=float, default=FloodSpec().poses_per_s)
    p.add_argument("--out", type=Path, default=Path("out") / "bench-flood")
    args = p.parse_args(argv)
    spec = FloodSpec(duration_s=args.flood_s, poses_per_s=args.poses_per_s)
    doc = asyncio.run(
        run_flood_bench(
            map_name=args.map,
            robots=args.robots,
            baseline_s=args.baseline_s,
            after_s=args.after_s,
            pace_ms=args.pace_ms,
            spec=spec,
            out=args.out,
        )
    )
    print(format_flood_table(doc))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "flood.json").write_text(json.dumps(doc, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
