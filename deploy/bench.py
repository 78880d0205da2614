"""`sweepteam bench [planner|sim|bus|all] [--quick] [--out DIR]`: the whole benchmark.

Every figure is a ratio measured in the same run, or a rate with its baseline beside it:

- planner: `deploy.bench_planner.run_planner_bench` (multi-goal Theta* vs a naive pure-Python
  Theta* vs m single-goal searches; each case has `speedup_vs_naive`, `speedup_vs_single_goal`).
- sim: `deploy.bench_sim.run_sim_bench`, the in-process simulator from 64x64 to 1024x1024 and
  teams of 1 to 64 (time, memory, speedup of a team, growth exponent in cells).
- bus: `deploy.bench_bus.run_bus_bench`, lockstep ticks per second over Zenoh with 4 to 64
  robot processes, all-to-all and near exchange, beside the same scenario in the simulator,
  messages, receptions per robot, `world/sense` latency, memory and CPU of the team.
- exchange: `deploy.bench_exchange.run_exchange_bench`, the overlap of the near exchange
  against the all-to-all one on office, warehouse and cave with 4, 16 and 32 robots.

This module runs the sections into one bench.json document and prints it as tables. Timings
depend on the machine and on what else runs on it: the load average before and after is
recorded in bench.json and printed with the table.
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from deploy.bench_bus import run_bus_bench
from deploy.bench_sim import (
    DEFAULT_WORKERS,
    format_scale_table,
    run_scale_bench,
    run_sim_bench,
)

SECTIONS = ("planner", "sim", "bus", "exchange")


# --- everything ---------------------------------------------------------------------------------


def _machine() -> dict[str, Any]:
    return {
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "load_avg_1m": round(os.getloadavg()[0], 2),
    }


def run_bench(
    what: str = "all",
    *,
    quick: bool = False,
    seed: int = 0,
    workers: int = DEFAULT_WORKERS,
    progress: bool | None = None,
    work_dir: Path | None = None,
    scale: bool = False,
    scale_cases: Sequence[str] = (),
    cache: Path | None = None,
    teams: Sequence[int] | None = None,
    exchanges: Sequence[str] | None = None,
) -> dict[str, Any]:
    """The sections of `what` ("planner", "sim", "bus", "exchange" or "all") as one bench.json
    document; `scale`: the sim section is `run_scale_bench` (every case to completion);
    `teams` and `exchanges` pick among the bus cases."""
    if what not in (*SECTIONS, "all"):
        raise ValueError(f"unknown bench {what!r}; expected one of {', '.join(SECTIONS)}, all")
    sections = SECTIONS if what == "all" else (what,)
    t0 = time.perf_counter()
    doc: dict[str, Any] = {
        "seed": seed,
        "quick": quick,
        "sections": list(sections),
        "machine": _machine(),
    }
    if "planner" in sections:
        from deploy.bench_planner import run_planner_bench

        if quick:
            # One small map with the full timing rule (best of repeats until 50 ms): with the
            # quick rule a single scheduling hiccup on a loaded machine can swamp a 0.02 ms query.
            doc["planner"] = run_planner_bench(
                sizes=(100,), quick=False, seed=seed, measure_cold_compile=False
            )
            doc["planner"]["skipped"] = [
                "300x300 and 1000x1000 (--quick)",
                "cold compile (--quick)",
            ]
        else:
            doc["planner"] = run_planner_bench(seed=seed)
            doc["planner"]["skipped"] = []
    if "sim" in sections and scale:
        doc["sim_scale"] = run_scale_bench(
            seed=seed, workers=workers, progress=progress, cache=cache, only=scale_cases
        )
    elif "sim" in sections:
        doc["sim"] = run_sim_bench(quick=quick, seed=seed, workers=workers, progress=progress)
    if "bus" in sections:
        doc["bus"] = run_bus_bench(
            quick=quick,
            seed=seed,
            progress=progress,
            out_dir=None if work_dir is None else work_dir / "bus-runs",
            teams=teams,
            exchanges=exchanges,
        )
    if "exchange" in sections:
        from deploy.bench_exchange import run_exchange_bench

        doc["exchange"] = run_exchange_bench(quick=quick, seed=seed, workers=workers)
    doc["machine"]["load_avg_1m_after"] = round(os.getloadavg()[0], 2)
    doc["wall_time_s"] = round(time.perf_counter() - t0, 1)
    return doc


def _fmt(x: Any, spec: str = ".2f", none: str = "-") -> str:
    if x is None:
        return none
    if isinstance(x, float) and math.isinf(x):
        return "inf"
    return format(x, spec)


def format_bench_table(doc: dict[str, Any]) -> str:
    m = doc["machine"]
    lines = [
        f"sweepteam bench{' --quick' if doc['quick'] else ''}: seed {doc['seed']}, "
        f"{m['cpus']} CPUs, load average {m['load_avg_1m']} before / "
        f"{m.get('load_avg_1m_after', '?')} after, {doc.get('wall_time_s', 0):.0f} s",
    ]
    if "planner" in doc:
        from deploy.bench_planner import format_planner_table

        lines += ["", "== planner ==", format_planner_table(doc["planner"])]
        if doc["planner"].get("skipped"):
            lines.append("skipped: " + "; ".join(doc["planner"]["skipped"]))
    if "sim" in doc:
        lines += ["", *_format_sim(doc["sim"])]
    if "sim_scale" in doc:
        lines += ["", *format_scale_table(doc["sim_scale"])]
    if "bus" in doc:
        lines += ["", *_format_bus(doc["bus"]), "", *_format_curve(doc["bus"])]
    if "exchange" in doc:
        from deploy.bench_exchange import format_exchange_table

        lines += ["", "== exchange ==", *format_exchange_table(doc["exchange"])]
    return "\n".join(lines)


def _format_curve(bus: dict[str, Any]) -> list[str]:
    """Per robot, by team size and exchange: what a tick costs and what a robot hears."""
    lines = [
        "== bus per robot: all-to-all vs near exchange ==",
        f"{'map':>8} {'n':>3} {'exchange':>8} {'t/s':>7} {'cover':>6} {'coll':>4} "
        f"{'robot cpu ms/t/r':>16} {'team cpu ms/t':>13} {'recv/t/r':>8} {'reserve/t/r':>11} "
        f"{'robot MB':>8}",
    ]
    for r in bus["cases"]:
        cpu, rec = r.get("cpu") or {}, r.get("received") or {}
        lines.append(
            f"{r['map']:>8} {r['robots']:>3} {r.get('exchange', 'all'):>8} "
            f"{_fmt(r['ticks_per_s'], '.1f'):>7} {100 * (r['coverage'] or 0):>5.1f}% "
            f"{_fmt(r['collisions'], 'd'):>4} "
            f"{_fmt(cpu.get('robot_ms_per_tick_per_robot'), '.3f'):>16} "
            f"{_fmt(cpu.get('ms_per_tick'), '.2f'):>13} {_fmt(rec.get('per_tick'), '.2f'):>8} "
            f"{_fmt((rec.get('by_tag') or {}).get('reserve'), '.2f'):>11} "
            f"{_fmt(r['robot_rss_mb'], '.0f'):>8}"
            + ("" if r["verdict"] == "finished" else f"  ({r['verdict']} after {r['cap_s']:.0f} s)")
        )
    lines.append(
        "robot cpu ms/t/r: the robots' CPU per tick over the middle of the run, per robot; "
        "recv/t/r: messages a robot took in per tick (its own count: ticks, reservations, ...)"
    )
    return lines


def _format_sim(sim: dict[str, Any]) -> list[str]:
    e = sim["growth_exponent"]
    lines = [
        "== simulation scale (in-process lockstep, one fresh process per case, "
        f"{sim['workers']} at a time) ==",
        f"floor: {sim['floor']}; robots start at the corners",
        f"{'map':>9} {'free':>8} {'n':>3} {'ticks':>7} {'cover':>6} {'wall s':>8} {'cpu s':>8} "
        f"{'us/cell':>8} {'x small':>7} {'ms/tick':>8} {'peak MB':>8} {'run MB':>7} "
        f"{'x 1 robot':>9}",
    ]
    for r in sim["cases"]:
        name = f"{r['size']}x{r['size']}"
        lines.append(
            f"{name:>9} {r['free_cells']:>8} {r['robots']:>3} {r['ticks']:>7} "
            f"{100 * r['coverage']:>5.1f}% {r['wall_s']:>8.2f} {r['cpu_s']:>8.2f} "
            f"{r['us_per_cell']:>8.1f} {_fmt(r.get('us_per_cell_vs_smallest')):>7} "
            f"{r['ms_per_tick']:>8.3f} {r['peak_rss_mb']:>8.1f} {r['run_rss_mb']:>7.1f} "
            f"{_fmt(r.get('speedup_vs_1_robot')):>9}" + ("  (capped)" if r["capped"] else "")
        )
    lines += [
        f"growth exponent in free cells at {e['robots']} robots ({e['points']} complete runs; "
        f"1.0 = linear): wall {_fmt(e['wall_vs_cells'], '.2f')}, cpu "
        f"{_fmt(e['cpu_vs_cells'], '.2f')}; time per tick {_fmt(e['ms_per_tick_vs_cells'], '.2f')}",
        "us/cell: wall time per covered cell; x small: over the smallest map's; x 1 robot: "
        "wall time of 1 robot over n's on the same map; run MB: peak RSS over the same process "
        "just before the run",
    ]
    for name, est in sim.get("estimated_full_wall_s", {}).items():
        lines.append(
            f"{name} to completion, extrapolated with the exponent of the two largest complete "
            f"sizes ({_fmt(e.get('wall_vs_cells_top'), '.2f')}): ~{est:.0f} s"
        )
    if sim["skipped"]:
        lines.append("skipped: " + "; ".join(sim["skipped"]))
    return lines


def _format_bus(bus: dict[str, Any]) -> list[str]:
    lines = [
        "== bus (lockstep over Zenoh, one OS process per robot) vs the in-process simulator ==",
        f"{'map':>5} {'n':>3} {'ticks':>6} {'cover':>6} {'bus t/s':>8} {'sim t/s':>8} "
        f"{'bus/sim':>8} {'msg/s':>8} {'msg/t/r':>8} {'sim':>6} {'sense p50':>9} {'p99 ms':>7} "
        f"{'robot MB':>8} {'team MB':>8} {'cpu ms/t':>8} {'cores':>5}",
    ]
    for r in bus["cases"]:
        s = r["sense"] or {}
        cpu = r.get("cpu") or {}
        lines.append(
            f"{r['map']:>5} {r['robots']:>3} {r['ticks']:>6} "
            f"{100 * (r['coverage'] or 0):>5.1f}% {_fmt(r['ticks_per_s'], '.1f'):>8} "
            f"{_fmt(r['sim_ticks_per_s'], '.1f'):>8} {_fmt(r['bus_vs_sim_ticks_per_s'], '.3f'):>8} "
            f"{_fmt(r['messages_per_s'], '.0f'):>8} "
            f"{_fmt(r['messages_per_tick_per_robot'], '.2f'):>8} "
            f"{_fmt(r['sim_messages_per_tick_per_robot'], '.2f'):>6} "
            f"{_fmt(s.get('p50_ms'), '.2f'):>9} {_fmt(s.get('p99_ms'), '.2f'):>7} "
            f"{_fmt(r['robot_rss_mb'], '.0f'):>8} {_fmt(r['team_rss_mb'], '.0f'):>8} "
            f"{_fmt(cpu.get('ms_per_tick'), '.2f'):>8} {_fmt(cpu.get('cores_busy'), '.2f'):>5}"
            + ("" if r["verdict"] == "finished" else f"  ({r['verdict']} after {r['cap_s']:.0f} s)")
            + (
                ""
                if r["robots_alive_at_end"] == r["robots"]
                else f"  ({r['robots_alive_at_end']} of {r['robots']} robots alive at the end)"
            )
        )
    lines += [
        "bus t/s: ticks / world clock time (result.json ticks_per_s); sim t/s: the same scenario "
        "in one process for the same ticks; msg/t/r: robot broadcasts per tick per robot (sim: "
        "the same tags in the simulator)",
        f"sense: {bus['sense_queries']} world/sense queries for robot 1 from our own Zenoh "
        "client while a team runs (the full bench: in a run of the first case of its own); "
        "robot MB: VmRSS of robot 1 mid-run; team MB: every process of the team",
        "cpu ms/t: the whole team's CPU per tick over the middle of the run (bench.json splits it "
        "by role), cores: how many of the machine's cores it kept busy",
    ]
    for r in bus["cases"]:
        wire = (r["sense"] or {}).get("wire")
        if wire:
            sent = ", ".join(f"{k} {v:.2f}" for k, v in wire["sent_per_tick_per_robot"].items())
            lines.append(
                f"wire ({r['map']} x{r['robots']}, {wire['ticks']} ticks seen by the sense "
                f"client): a robot publishes per tick {sent}; it receives "
                f"{wire['received_per_tick_per_robot']:.2f} (the tick and its peers' reserve)"
            )
    return lines


def write_bench_json(doc: dict[str, Any], out: Path) -> Path:
    """`out` is a directory (bench.json inside) or a path ending in .json."""
    path = out if out.suffix == ".json" else out / "bench.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return path


def main(argv: Sequence[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", nargs="?", choices=(*SECTIONS, "all"), default="all")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    doc = run_bench(args.what, quick=args.quick, seed=args.seed, work_dir=args.out)
    print(format_bench_table(doc))
    if args.out is not None:
        write_bench_json(doc, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
