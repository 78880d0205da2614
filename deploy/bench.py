"""`sweepteam bench [planner|sim|bus|all] [--quick] [--out DIR]`: the whole benchmark.

Every figure is a ratio measured in the same run, or a rate with its baseline beside it:

- planner: `deploy.bench_planner.run_planner_bench` (multi-goal Theta* vs a naive pure-Python
  Theta* vs m single-goal searches; each case has `speedup_vs_naive`, `speedup_vs_single_goal`).
- sim: the in-process simulator on open floors with scattered pillars (generated, seeded) from
  64x64 to 1024x1024 and teams of 1 to 64: wall and CPU time, peak memory (ru_maxrss of a fresh
  worker process per case, also over the same worker just before the run), the speedup of a team
  over one robot, and the growth exponent in cells (log-log least squares of time vs free cells
  at a fixed team size; 1.0 = linear). The largest map runs with a tick cap (see `skipped`).
- bus: lockstep ticks per second over Zenoh with 4, 16 and 32 robot processes (`launch_team`)
  beside the same scenario in the in-process simulator for the same number of ticks; messages
  per second and per tick per robot; p50/p99 latency of a `world/sense` query sent by our own
  client while the team runs; VmRSS of one robot process mid-run.

Timings depend on the machine and on what else runs on it: the load average before and after is
recorded in bench.json and printed with the table.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import multiprocessing
import os
import platform
import resource
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sim_world.progress import Progress

SECTIONS = ("planner", "sim", "bus")
SENSE_QUERIES = 500
DEFAULT_WORKERS = 2


# --- generated floors ---------------------------------------------------------------------------


def make_pillar_floor(size: int, seed: int, *, cells_per_pillar: int = 150) -> np.ndarray:
    """A size x size room (one-cell border wall) with 2x2 pillars scattered at random.

    A pillar is placed only where it and its 8-neighbour ring are floor, so the floor stays
    4-connected (any path through a pillar can go round it along the ring). About one pillar per
    `cells_per_pillar` cells is tried; `numpy.random.default_rng(seed)` draws every position.
    """
    if size < 8:
        raise ValueError(f"a pillar floor needs size >= 8, got {size}")
    rng = np.random.default_rng(seed)
    free = np.zeros((size, size), dtype=bool)
    free[1:-1, 1:-1] = True
    tries = size * size // cells_per_pillar
    corners = rng.integers(2, size - 3, size=(tries, 2))
    for r, c in corners.tolist():
        if free[r - 1 : r + 3, c - 1 : c + 3].all():
            free[r : r + 2, c : c + 2] = False
    return free


# --- one simulation case, in a fresh worker process ---------------------------------------------


@dataclass(frozen=True, slots=True)
class SimCase:
    """A generated floor (`size`) or a built-in map (`map`), `robots` at the corners."""

    robots: int
    size: int = 0
    map: str = ""
    seed: int = 0
    max_ticks: int | None = None
    series: str = ""  # "size" | "team" | "bus" (what the case is for)


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def run_sim_case(case: SimCase) -> dict[str, Any]:
    """Run one case (top level, for a `spawn` worker with one task per process)."""
    t0 = time.perf_counter()
    from agents.core.theta_star import plan_to_nearest
    from deploy.scenario import build_scenario
    from sim_world.maps import GridMap, corner_starts
    from sim_world.simulator import SimOptions, simulate

    import_s = time.perf_counter() - t0
    plan_to_nearest(np.ones((4, 4), dtype=bool), (0, 0), [(3, 3)])  # numba load: not timed
    if case.map:
        scenario = build_scenario(case.map, robots=case.robots, placement="corners", seed=case.seed)
        grid_map, starts = scenario.grid_map, list(scenario.starts)
    else:
        free = make_pillar_floor(case.size, case.seed)
        grid_map = GridMap(name=f"pillars{case.size}", free=free, source="generated:pillars")
        starts = corner_starts(free, case.robots)
    idle_mb = _maxrss_mb()
    cpu0 = _cpu_s()
    t1 = time.perf_counter()
    outcome = simulate(
        grid_map, starts, SimOptions(seed=case.seed, max_ticks=case.max_ticks, placement="corners")
    )
    wall_s = time.perf_counter() - t1
    cpu_s = _cpu_s() - cpu0
    peak_mb = _maxrss_mb()
    r = outcome.result
    free_cells = grid_map.free_cells
    ticks = int(r["ticks"])
    return {
        **asdict(case),
        "rows": grid_map.rows,
        "cols": grid_map.cols,
        "free_cells": free_cells,
        "ticks": ticks,
        "makespan": r["makespan"],
        "coverage": r["coverage"],
        "complete": r["coverage"] >= 1.0,
        "capped": case.max_ticks is not None and ticks >= case.max_ticks and r["coverage"] < 1.0,
        "overlap": r["overlap"],
        "collisions": r["collisions"],
        "messages": r["messages"],
        "wall_s": round(wall_s, 3),
        "cpu_s": round(cpu_s, 3),
        "import_s": round(import_s, 3),
        "ticks_per_s": round(ticks / wall_s, 1) if wall_s > 0 else None,
        # per covered cell, so a capped run is comparable with complete ones
        "us_per_cell": round(wall_s / max(r["covered_cells"], 1) * 1e6, 2),
        "ms_per_tick": round(wall_s / max(ticks, 1) * 1e3, 4),
        "peak_rss_mb": round(peak_mb, 1),
        "idle_rss_mb": round(idle_mb, 1),
        "run_rss_mb": round(peak_mb - idle_mb, 1),
        "bytes_per_cell": round((peak_mb - idle_mb) * 2**20 / free_cells, 1),
    }


# Imported once by the fork server, so a case's fresh process starts in milliseconds.
_PRELOAD = ["deploy.bench", "deploy.scenario", "sim_world.simulator", "agents.core.theta_star"]


def _fresh_process_context() -> multiprocessing.context.BaseContext:
    """A fork server (Linux, macOS) that has imported the simulator once; else spawn."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(_PRELOAD)
        return context
    return multiprocessing.get_context("spawn")


def run_sim_cases(
    cases: Sequence[SimCase], *, workers: int, label: str, progress: bool | None
) -> list[dict[str, Any]]:
    """Each case in a fresh process (so ru_maxrss is its own); results in case order."""
    context = _fresh_process_context()
    results: list[dict[str, Any] | None] = [None] * len(cases)
    # Longest first (a rough cost model: cells x ticks), so two workers finish together.
    order = sorted(range(len(cases)), key=lambda i: -_cost_guess(cases[i]))
    with (
        Progress(len(cases), label=label, enabled=progress) as bar,
        ProcessPoolExecutor(
            max_workers=max(workers, 1), mp_context=context, max_tasks_per_child=1
        ) as pool,
    ):
        futures = {pool.submit(run_sim_case, cases[i]): i for i in order}
        for done, future in enumerate(as_completed(futures), start=1):
            i = futures[future]
            results[i] = future.result()
            bar.update(done, case=_case_name(cases[i]))
    return [r for r in results if r is not None]


def _cost_guess(case: SimCase) -> float:
    cells = (case.size or 100) ** 2
    ticks = case.max_ticks or cells / case.robots
    return cells**0.5 * ticks * (1 + case.robots / 8)


def _case_name(case: SimCase) -> str:
    where = case.map or f"{case.size}x{case.size}"
    return f"{where}/{case.robots}"


# --- the simulation-scale section ---------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SimPlan:
    sizes: tuple[int, ...]  # size series at `fixed_robots`
    fixed_robots: int
    team_size: int  # team series on this map size
    teams: tuple[int, ...]
    capped: dict[int, int]  # size -> max ticks (too long to finish within the bench)
    skipped: tuple[str, ...]


FULL_SIM = SimPlan(
    sizes=(64, 128, 256, 512, 1024),
    fixed_robots=4,
    team_size=256,
    teams=(1, 4, 16, 64),
    capped={1024: 20_000},
    skipped=(
        "1024x1024 to completion (~270k ticks and ~20 min for 4 robots; extrapolated from the "
        "two largest complete sizes)",
        "512x512 and 1024x1024 with 16 and 64 robots (each broadcast reaches n-1 brains in one "
        "process, so a tick costs O(n^2) messages)",
    ),
)
QUICK_SIM = SimPlan(
    sizes=(24, 32, 48),
    fixed_robots=2,
    team_size=32,
    teams=(1, 2),
    capped={},
    skipped=("every map larger than 48x48 (--quick)",),
)


def fit_exponent(xs: Sequence[float], ys: Sequence[float]) -> float | None:
    """Slope of log(y) against log(x) by least squares (y ~ x^k); None with < 2 points."""
    pts = [(x, y) for x, y in zip(xs, ys, strict=True) if x > 0 and y > 0]
    if len({x for x, _ in pts}) < 2:
        return None
    lx = np.log([x for x, _ in pts])
    ly = np.log([y for _, y in pts])
    return round(float(np.polyfit(lx, ly, 1)[0]), 3)


def run_sim_bench(
    *, quick: bool, seed: int, workers: int = DEFAULT_WORKERS, progress: bool | None = None
) -> dict[str, Any]:
    plan = QUICK_SIM if quick else FULL_SIM
    cases = [
        SimCase(
            robots=plan.fixed_robots, size=s, seed=seed, max_ticks=plan.capped.get(s), series="size"
        )
        for s in plan.sizes
    ]
    cases += [
        SimCase(robots=n, size=plan.team_size, seed=seed, series="team")
        for n in plan.teams
        if n != plan.fixed_robots or plan.team_size not in plan.sizes
    ]
    t0 = time.perf_counter()
    rows = run_sim_cases(cases, workers=workers, label="bench sim", progress=progress)
    size_rows = [r for r in rows if r["series"] == "size" and r["complete"]]
    team_rows = sorted(
        [r for r in rows if r["size"] == plan.team_size and r["robots"] in plan.teams],
        key=lambda r: r["robots"],
    )
    by_size_all = [r for r in rows if r["series"] == "size"]
    one = next((r for r in team_rows if r["robots"] == 1), None)
    for r in team_rows:
        if one is not None and r["complete"]:
            r["speedup_vs_1_robot"] = round(one["wall_s"] / r["wall_s"], 3)
            r["makespan_speedup_vs_1_robot"] = round(one["makespan"] / r["makespan"], 3)
    smallest = min(size_rows, key=lambda r: r["free_cells"]) if size_rows else None
    for r in by_size_all:
        if smallest is not None:
            r["us_per_cell_vs_smallest"] = round(r["us_per_cell"] / smallest["us_per_cell"], 3)
    cells = [r["free_cells"] for r in size_rows]
    exponent = {
        "robots": plan.fixed_robots,
        "points": len(size_rows),
        "wall_vs_cells": fit_exponent(cells, [r["wall_s"] for r in size_rows]),
        "cpu_vs_cells": fit_exponent(cells, [r["cpu_s"] for r in size_rows]),
        "ms_per_tick_vs_cells": fit_exponent(
            [r["free_cells"] for r in by_size_all], [r["ms_per_tick"] for r in by_size_all]
        ),
        "linear": 1.0,
    }
    # The growth steepens with size (a 1024x1024 run measured 1156 s where the exponent of all
    # sizes predicted 661 s): capped sizes are extrapolated from the two largest complete ones.
    top = sorted(size_rows, key=lambda r: r["free_cells"])[-2:]
    exponent["wall_vs_cells_top"] = (
        fit_exponent([r["free_cells"] for r in top], [r["wall_s"] for r in top])
        if len(top) == 2
        else None
    )
    capped = [r for r in by_size_all if r["capped"]]
    estimates = {}
    if exponent["wall_vs_cells_top"] is not None:
        ref = top[-1]
        for r in capped:
            estimates[f"{r['size']}x{r['size']}"] = round(
                ref["wall_s"]
                * (r["free_cells"] / ref["free_cells"]) ** exponent["wall_vs_cells_top"],
                1,
            )
    return {
        "floor": "open room with 2x2 pillars (about 1 per 150 cells, each with a free ring), "
        "make_pillar_floor(size, seed)",
        "placement": "corner_starts",
        "workers": workers,
        "cases": rows,
        "growth_exponent": exponent,
        "capped": {f"{s}x{s}": t for s, t in plan.capped.items()},
        "estimated_full_wall_s": estimates,
        "skipped": list(plan.skipped),
        "wall_time_s": round(time.perf_counter() - t0, 1),
    }


# --- the bus section ----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class BusCase:
    map: str
    robots: int
    cap_s: float  # the monitor's timeout: the team's ticking time is at most this


FULL_BUS = (BusCase("fig6", 4, 60.0), BusCase("cave", 16, 60.0), BusCase("cave", 32, 60.0))
QUICK_BUS = (BusCase("fig6", 2, 20.0),)


def _vm_rss_mb(pid: int | None) -> float | None:
    if pid is None:
        return None
    with contextlib.suppress(OSError):
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return round(int(line.split()[1]) / 1024.0, 1)
    return None


def _process_cpu_s(pid: int | None) -> float | None:
    """User + system CPU seconds of a live process, from /proc (None when it is gone)."""
    if pid is None:
        return None
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def _sample_cpu(team: Any, samples: list[tuple[float, dict[str, float]]]) -> None:
    """Every 0.25 s: (time, CPU seconds so far per role); robots summed. Until cancelled."""
    last: dict[int, tuple[str, float]] = {}
    while True:
        for p in team.processes:
            cpu = _process_cpu_s(p.pid)
            if cpu is not None:
                last[p.pid] = ("robots" if p.role == "robot" else p.role, cpu)
        by_role: dict[str, float] = {}
        for role, cpu in last.values():
            by_role[role] = by_role.get(role, 0.0) + cpu
        samples.append((time.perf_counter(), by_role))
        await asyncio.sleep(0.25)


def _cpu_per_tick(
    samples: list[tuple[float, dict[str, float]]], ticks_per_s: float | None
) -> dict[str, Any] | None:
    """CPU per tick by role and cores busy, over the middle of the run (30% to 80% of the
    samples: after every process is up, before robots go idle at the end)."""
    if len(samples) < 8 or not ticks_per_s:
        return None
    (ta, a), (tb, b) = samples[int(len(samples) * 0.3)], samples[int(len(samples) * 0.8)]
    ticks = ticks_per_s * (tb - ta)
    used = {role: b[role] - a.get(role, 0.0) for role in b}
    return {
        "cores_busy": round(sum(used.values()) / (tb - ta), 2),
        "ms_per_tick": round(1e3 * sum(used.values()) / ticks, 2),
        "ms_per_tick_by_role": {r: round(1e3 * v / ticks, 2) for r, v in sorted(used.items())},
    }


def _percentile_ms(samples: Sequence[float], q: float) -> float | None:
    return round(float(np.percentile(samples, q)) * 1e3, 3) if samples else None


async def _sense_latency(team: Any, queries: int) -> dict[str, Any]:
    """Our own client asks `world/sense` about robot 1 (already placed) `queries` times."""
    from bus.codec import DropCounter
    from bus.schemas import SenseRequest, Tick
    from bus.transport import query_messages
    from bus.zenoh_transport import open_zenoh

    client = await open_zenoh(mode="client", connect=[team.listen], name="bench-sense")
    drops = DropCounter("bench")
    samples: list[float] = []
    failed = 0
    census: Counter[str] = Counter()  # publications seen meanwhile, by the key's last chunk
    ticks: set[int] = set()

    def count(key: str, payload: bytes) -> None:
        census[key.rsplit("/", 1)[-1]] += 1
        if key == team.keys.world_tick() and isinstance(tick := drops.decode(payload), Tick):
            ticks.add(tick.tick)

    watching = client.subscribe(f"{team.keys.root}/**", count)
    try:
        for seq in range(1, queries + 1):
            t0 = time.perf_counter()
            replies = await query_messages(
                client,
                team.keys.world_sense(),
                SenseRequest(robot=1, seq=seq),
                timeout_s=2.0,
                drops=drops,
            )
            dt = time.perf_counter() - t0
            if replies:
                samples.append(dt)
            else:
                failed += 1
    finally:
        watching.close()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(client.close(), 5.0)
    return {
        "queries": queries,
        "answered": len(samples),
        "failed": failed,
        "p50_ms": _percentile_ms(samples, 50),
        "p99_ms": _percentile_ms(samples, 99),
        "max_ms": round(max(samples) * 1e3, 3) if samples else None,
        "wire": _wire_census(census, len(ticks), team.config.scenario.robots),
    }


def _wire_census(census: Counter[str], ticks: int, robots: int) -> dict[str, Any] | None:
    """Messages per tick and robot from what a subscriber to everything saw: what each robot
    publishes, and what it receives (in lockstep a robot subscribes to the tick and to its
    peers' reservations only)."""
    if ticks < 2:
        return None
    robot_kinds = ("pose", "claim", "reserve", "status")
    sent = {k: round(census[k] / ticks / robots, 3) for k in robot_kinds}
    tick_copies = census["tick"] / ticks  # the world repeats a tick nobody answered in time
    return {
        "ticks": ticks,
        "published": dict(sorted(census.items())),
        "sent_per_tick_per_robot": sent,
        "received_per_tick_per_robot": round(
            tick_copies + census["reserve"] / ticks * (robots - 1) / robots, 3
        ),
    }


async def _run_bus_case(case: BusCase, out_dir: Path, *, queries: int) -> dict[str, Any]:
    from deploy.launcher import launch_team

    t0 = time.perf_counter()
    async with launch_team(
        map=case.map,
        robots=case.robots,
        placement="corners",
        mode="lockstep",
        out=out_dir,
        timeout_s=case.cap_s,
    ) as team:
        free_cells = team.config.scenario.grid_map.free_cells
        # A few moves in: the clock runs and every robot is placed.
        await team.wait_until(
            coverage=min(0.5, (case.robots * 3 + 5) / free_cells), timeout_s=120.0
        )
        started_s = time.perf_counter() - t0
        cpu_samples: list[tuple[float, dict[str, float]]] = []
        sampler = asyncio.create_task(_sample_cpu(team, cpu_samples))
        # memory first: a short run may be over by the time the sense probe is done
        robot_rss = _vm_rss_mb(team.process("robot", 1).pid)
        team_rss = [_vm_rss_mb(p.pid) for p in team.processes if p.returncode() is None]
        latency: dict[str, Any] | None = None
        if queries:
            latency = await _sense_latency(team, queries)
            latency["during_run"] = team.monitor.returncode() is None
        try:
            outcome = await team.wait_done(timeout_s=case.cap_s + 60.0)
        finally:
            sampler.cancel()
    r = outcome.result
    ticks = int(r.get("ticks") or 0)
    elapsed = float(r.get("world_elapsed_s") or 0.0)
    tps = r.get("ticks_per_s") or (ticks / elapsed if elapsed else None)
    messages = dict(r.get("messages", {}))
    total = sum(messages.values())
    return {
        **asdict(case),
        "verdict": r.get("verdict"),
        "robots_joined": len(r.get("robots", [])),
        "robots_alive_at_end": sum(1 for rec in r.get("robots", []) if rec.get("alive")),
        "coverage": r.get("coverage"),
        "collisions": r.get("collisions"),
        "ticks": ticks,
        "world_elapsed_s": elapsed,
        "ticks_per_s": tps,
        "startup_s": round(started_s, 2),
        "messages": messages,
        "messages_per_s": round(total / elapsed, 1) if elapsed else None,
        "messages_per_tick_per_robot": round(total / ticks / case.robots, 3) if ticks else None,
        "sense": latency,
        "cpu": _cpu_per_tick(cpu_samples, tps),
        "robot_rss_mb": robot_rss,
        "team_rss_mb": round(sum(x for x in team_rss if x is not None), 1),
        "team_processes": len(team_rss),
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def run_bus_bench(
    *,
    quick: bool,
    seed: int,
    out_dir: Path | None = None,
    progress: bool | None = None,
    queries: int = SENSE_QUERIES,
) -> dict[str, Any]:
    cases = QUICK_BUS if quick else FULL_BUS
    t0 = time.perf_counter()
    rows = []
    with contextlib.ExitStack() as stack:
        base = (
            out_dir
            if out_dir is not None
            else Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="sweepteam-bench-")))
        )
        # The sense probe loads the team it measures: in the full bench it gets a run of its
        # own (the first case again), so that the tick rates are those of undisturbed runs.
        probe_apart = not quick
        with Progress(len(cases) * 2 + probe_apart, label="bench bus", enabled=progress) as bar:
            for i, case in enumerate(cases):
                bus = asyncio.run(
                    _run_bus_case(
                        case,
                        base / f"bus-{case.map}-{case.robots}",
                        queries=0 if probe_apart else queries,
                    )
                )
                bar.update(2 * i + 1, case=f"{case.map}/{case.robots}")
                # The same scenario in-process for the same number of ticks: the baseline.
                (sim,) = run_sim_cases(
                    [
                        SimCase(
                            robots=case.robots,
                            map=case.map,
                            seed=seed,
                            max_ticks=max(bus["ticks"], 1),
                            series="bus",
                        )
                    ],
                    workers=1,
                    label="",
                    progress=False,
                )
                bar.update(2 * i + 2, case=f"{case.map}/{case.robots} sim")
                rows.append(_bus_row(bus, sim))
            if probe_apart:
                probe = asyncio.run(
                    _run_bus_case(cases[0], base / "bus-sense-probe", queries=queries)
                )
                rows[0]["sense"] = probe["sense"]
                rows[0]["ticks_per_s_while_probed"] = probe["ticks_per_s"]
                bar.update(len(cases) * 2 + 1, case="sense probe")
    return {
        "mode": "lockstep",
        "placement": "corners",
        "sense_queries": queries,
        "note": "messages = the robots' broadcasts the monitor counted (pose, claim, status; "
        "the monitor does not subscribe to reserve), compared with the same tags in "
        "the simulator; sense.wire counts every publication a subscriber to the team's whole "
        "key space saw during the sense probe. The bus run is capped by the monitor's timeout "
        "(cap_s); the simulator runs the same number of ticks.",
        "cases": rows,
        "wall_time_s": round(time.perf_counter() - t0, 1),
    }


def _bus_row(bus: dict[str, Any], sim: dict[str, Any]) -> dict[str, Any]:
    tags = sorted(bus["messages"])
    sim_total = sum(sim["messages"].get(t, 0) for t in tags)
    n = bus["robots"]
    sim_per_tick = round(sim_total / sim["ticks"] / n, 3) if sim["ticks"] else None
    ratio = (
        round(bus["ticks_per_s"] / sim["ticks_per_s"], 4)
        if bus["ticks_per_s"] and sim["ticks_per_s"]
        else None
    )
    return {
        **bus,
        "sim_ticks": sim["ticks"],
        "sim_wall_s": sim["wall_s"],
        "sim_ticks_per_s": sim["ticks_per_s"],
        "bus_vs_sim_ticks_per_s": ratio,
        "sim_messages_per_tick_per_robot": sim_per_tick,
        "sim_messages_per_s": round(sim_total / sim["wall_s"], 1) if sim["wall_s"] else None,
        "sim_peak_rss_mb": sim["peak_rss_mb"],
        "sim_coverage": sim["coverage"],
    }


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
) -> dict[str, Any]:
    """The sections of `what` ("planner", "sim", "bus" or "all") as one bench.json document."""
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
    if "sim" in sections:
        doc["sim"] = run_sim_bench(quick=quick, seed=seed, workers=workers, progress=progress)
    if "bus" in sections:
        doc["bus"] = run_bus_bench(
            quick=quick,
            seed=seed,
            progress=progress,
            out_dir=None if work_dir is None else work_dir / "bus-runs",
        )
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
    if "bus" in doc:
        lines += ["", *_format_bus(doc["bus"])]
    return "\n".join(lines)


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
