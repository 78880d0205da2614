"""`sweepteam bench sim`: the in-process simulator's scale, one fresh process per case.

Open floors with scattered pillars (generated, seeded) from 64x64 to 1024x1024 and teams of 1 to
64: wall and CPU time, peak memory (ru_maxrss of a fresh worker process per case, also over the
same worker just before the run), the speedup of a team over one robot, and the growth exponent
in cells (log-log least squares of time vs free cells at a fixed team size; 1.0 = linear). The
largest map runs with a tick cap (see `skipped`). `deploy.bench_bus` runs its baselines here too.
"""

from __future__ import annotations

import json
import multiprocessing
import resource
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sim_world.progress import Progress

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
    exchange: str = "all"  # lockstep's exchange (bus.zones): all-to-all or near
    procs: int = 1  # processes sharing the robots (`sweepteam sim --workers`)


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _used_s(who: int) -> float:
    usage = resource.getrusage(who)
    return usage.ru_utime + usage.ru_stime


def _cpu_s() -> float:
    """This process's CPU and that of its children that have ended (robot workers)."""
    return _used_s(resource.RUSAGE_SELF) + _children_cpu_s()


def _children_cpu_s() -> float:
    return _used_s(resource.RUSAGE_CHILDREN)


def _busy(row: dict[str, Any]) -> str:
    """How busy this process and its workers were on average (CPU over wall time), e.g.
    "88/64%": the share that is not waiting shows which side holds the other up."""
    workers_cpu, procs, wall = row.get("workers_cpu_s"), _procs(row), row["wall_s"]
    if workers_cpu is None or procs < 2 or wall <= 0:
        return "-"
    main = (row["cpu_s"] - workers_cpu) / wall
    return f"{100 * main:.0f}/{100 * workers_cpu / (wall * (procs - 1)):.0f}%"


def _children_maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0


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
    cpu0, children0 = _cpu_s(), _children_cpu_s()
    t1 = time.perf_counter()
    outcome = simulate(
        grid_map,
        starts,
        SimOptions(
            seed=case.seed,
            max_ticks=case.max_ticks,
            placement="corners",
            exchange=case.exchange,
            workers=case.procs,
        ),
        wall_clock=time.perf_counter,
    )
    wall_s = time.perf_counter() - t1
    cpu_s = _cpu_s() - cpu0
    workers_cpu_s = _children_cpu_s() - children0
    peak_mb = _maxrss_mb() + (_children_maxrss_mb() if case.procs > 1 else 0.0)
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
        "workers_cpu_s": round(workers_cpu_s, 3),  # of cpu_s: the robot workers'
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
_PRELOAD = ["deploy.bench_sim", "deploy.scenario", "sim_world.simulator", "agents.core.theta_star"]


def _fresh_process_context() -> multiprocessing.context.BaseContext:
    """A fork server (Linux, macOS) that has imported the simulator once; else spawn."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(_PRELOAD)
        return context
    return multiprocessing.get_context("spawn")


def run_sim_cases(
    cases: Sequence[SimCase],
    *,
    workers: int,
    label: str,
    progress: bool | None,
    cache: Path | None = None,
) -> list[dict[str, Any]]:
    """Each case in a fresh process (so ru_maxrss is its own); results in case order.

    With `cache` (a folder), each finished case is kept there as <case>.json and a case found
    there is not run again: a table too long for one sitting is measured in pieces."""
    context = _fresh_process_context()
    results: list[dict[str, Any] | None] = [None] * len(cases)
    todo = list(range(len(cases)))
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        for i, case in enumerate(cases):
            kept = cache / f"{case_key(case)}.json"
            if kept.is_file():
                results[i] = json.loads(kept.read_text())
        todo = [i for i in todo if results[i] is None]
    # Longest first (a rough cost model: cells x ticks), so two workers finish together; a
    # case that shares its robots among processes runs alone, after the others.
    order = sorted(todo, key=lambda i: -_cost_guess(cases[i]))
    groups = [
        ([i for i in order if cases[i].procs == 1], max(workers, 1)),
        ([i for i in order if cases[i].procs > 1], 1),
    ]
    done = 0
    with Progress(len(cases), label=label, unit="runs", enabled=progress) as bar:
        for group, width in groups:
            if not group:
                continue
            with ProcessPoolExecutor(
                max_workers=width, mp_context=context, max_tasks_per_child=1
            ) as pool:
                futures = {pool.submit(run_sim_case, cases[i]): i for i in group}
                for future in as_completed(futures):
                    i = futures[future]
                    results[i] = future.result()
                    if cache is not None:
                        kept = cache / f"{case_key(cases[i])}.json"
                        kept.write_text(json.dumps(results[i]) + "\n")
                    done += 1
                    bar.update(done, case=_case_name(cases[i]))
    return [r for r in results if r is not None]


def _cost_guess(case: SimCase) -> float:
    cells = (case.size or 100) ** 2
    ticks = case.max_ticks or cells / case.robots
    return cells**0.5 * ticks * (1 + case.robots / 8)


def _case_name(case: SimCase) -> str:
    where = case.map or f"{case.size}x{case.size}"
    name = f"{where}/{case.robots}" + ("" if case.exchange == "all" else f" {case.exchange}")
    return name + (f" in {case.procs} processes" if case.procs > 1 else "")


def case_key(case: SimCase) -> str:
    """A case's name in a cache folder and in `--cases`: 1024x4, office1024x64, 1024x64near,
    1024x64nearw2 (the robots in 2 processes) (+ cap, seed)."""
    where = case.map or str(case.size)
    cap = f"-cap{case.max_ticks}" if case.max_ticks else ""
    exchange = "" if case.exchange == "all" else case.exchange
    procs = f"w{case.procs}" if case.procs > 1 else ""
    return f"{where}x{case.robots}{exchange}{procs}{cap}-seed{case.seed}"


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
    # The growth steepens with size: capped sizes are extrapolated from the two largest
    # complete ones, not from the exponent over all sizes.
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


# --- `--scale`: every size and team to completion ------------------------------------------------

SCALE_SIZES = (128, 256, 512, 1024)
SCALE_TEAMS = (4, 64)
SCALE_NEAR_TEAMS = (64,)  # also measured with the near exchange
SCALE_SHARED_TEAMS = (64,)  # and near, with the robots shared among SCALE_PROCS processes
SCALE_PROCS = 2
SCALE_MAPS = ("office1024", "cave1024")


def _scale_series() -> list[tuple[int, str, int]]:
    """(team, exchange, processes) of every series: each team all-to-all in one process, the
    large ones near too, in one process and shared among SCALE_PROCS."""
    return (
        [(n, "all", 1) for n in SCALE_TEAMS]
        + [(n, "near", 1) for n in SCALE_NEAR_TEAMS]
        + [(n, "near", SCALE_PROCS) for n in SCALE_SHARED_TEAMS]
    )


def _series_key(team: int, exchange: str, procs: int) -> str:
    """The growth exponent's key: "64", "64 near", "64 near w2"."""
    return " ".join(
        [str(team)]
        + ([exchange] if exchange != "all" else [])
        + ([f"w{procs}"] if procs > 1 else [])
    )


def scale_cases(seed: int) -> list[SimCase]:
    """The pillar floors 128^2..1024^2 and the million-cell built-ins, each with 4 and 64 robots
    (64 with both exchanges), all to completion."""
    series = _scale_series()
    cases = [
        SimCase(robots=n, size=s, seed=seed, series="scale", exchange=x, procs=p)
        for n, x, p in series
        for s in SCALE_SIZES
    ]
    cases += [
        SimCase(robots=n, map=m, seed=seed, series="map", exchange=x, procs=p)
        for n, x, p in series
        for m in SCALE_MAPS
    ]
    return cases


def scale_case_names() -> list[str]:
    """What `--cases` takes: 128x4 .. 1024x64, office1024x4 .."""
    return [case_key(c).split("-seed")[0] for c in scale_cases(0)]


def run_scale_bench(
    *,
    seed: int,
    workers: int = 1,
    progress: bool | None = None,
    cache: Path | None = None,
    only: Sequence[str] = (),
) -> dict[str, Any]:
    """`sweepteam bench sim --scale`: wall, CPU and peak memory of every scale case, and the
    growth exponent in free cells per team size. `only` (case keys' leading part, e.g. "1024x4")
    runs just those; with `cache`, cases measured before are read back, so the table can be
    measured in pieces and printed whole."""
    cases = scale_cases(seed)
    wanted = [c for c in cases if not only or any(case_key(c).startswith(f"{o}-") for o in only)]
    t0 = time.perf_counter()
    measured = run_sim_cases(
        wanted, workers=workers, label="bench sim --scale", progress=progress, cache=cache
    )
    rows = []
    for case in cases:  # the whole table: what this run measured and what the cache holds
        row = next((r for r in measured if _same(r, case)), None)
        kept = None if cache is None else cache / f"{case_key(case)}.json"
        if row is None and kept is not None and kept.is_file():
            row = json.loads(kept.read_text())
        if row is not None:
            rows.append(row)
    exponents = {}
    for n, x, p in _scale_series():
        done = [
            r
            for r in rows
            if r["series"] == "scale"
            and (r["robots"], _exchange(r), _procs(r)) == (n, x, p)
            and r["complete"]
        ]
        cells = [r["free_cells"] for r in done]
        exponents[_series_key(n, x, p)] = {
            "points": len(done),
            "sizes": [r["size"] for r in done],
            "wall_vs_cells": fit_exponent(cells, [r["wall_s"] for r in done]),
            "cpu_vs_cells": fit_exponent(cells, [r["cpu_s"] for r in done]),
        }
    missing = [case_key(c) for c in cases if not any(_same(r, c) for r in rows)]
    return {
        "floor": "open room with 2x2 pillars (make_pillar_floor(size, seed)); built-ins "
        + ", ".join(SCALE_MAPS),
        "placement": "corner_starts",
        "cases": rows,
        "growth_exponent": exponents,
        "missing": missing,
        "wall_time_s": round(time.perf_counter() - t0, 1),
    }


def _exchange(row: dict[str, Any]) -> str:
    return str(row.get("exchange", "all"))  # rows cached before the near series: all-to-all


def _procs(row: dict[str, Any]) -> int:
    return int(row.get("procs", 1))  # rows cached before the column: one process


def _same(row: dict[str, Any], case: SimCase) -> bool:
    key = (row["size"], row["map"], row["robots"], row["seed"], _exchange(row), _procs(row))
    return key == (case.size, case.map, case.robots, case.seed, case.exchange, case.procs)


def format_scale_table(doc: dict[str, Any]) -> list[str]:
    lines = [
        "== simulation scale to completion (in-process lockstep, one fresh process per case) ==",
        f"floors: {doc['floor']}; robots start at the corners",
        f"{'map':>10} {'free':>8} {'n':>3} {'exch':>4} {'procs':>5} {'ticks':>7} {'cover':>7} "
        f"{'wall s':>8} {'cpu s':>8} {'busy':>7} {'ms/tick':>8} {'peak MB':>8} {'overlap':>7}",
    ]
    for r in doc["cases"]:
        name = r["map"] or f"{r['size']}x{r['size']}"
        lines.append(
            f"{name:>10} {r['free_cells']:>8} {r['robots']:>3} {_exchange(r):>4} {_procs(r):>5} "
            f"{r['ticks']:>7} {100 * r['coverage']:>6.2f}% {r['wall_s']:>8.1f} {r['cpu_s']:>8.1f} "
            f"{_busy(r):>7} {r['ms_per_tick']:>8.3f} {r['peak_rss_mb']:>8.1f} {r['overlap']:>7.3f}"
        )
    for n, e in doc["growth_exponent"].items():
        wall, cpu = e["wall_vs_cells"], e["cpu_vs_cells"]
        team, *rest = n.split(" ")
        exchange = next((x for x in rest if not x.startswith("w")), "")
        procs = next((x[1:] for x in rest if x.startswith("w")), "")
        who = f"{team} robots" + (f" ({exchange} exchange)" if exchange else "")
        who += f" in {procs} processes" if procs else ""
        lines.append(
            f"growth exponent in free cells, {who}, sizes {e['sizes']}: wall "
            f"{'-' if wall is None else f'{wall:.2f}'}, cpu {'-' if cpu is None else f'{cpu:.2f}'}"
            " (1.0 = linear)"
        )
    if doc["missing"]:
        lines.append("not measured yet: " + ", ".join(doc["missing"]))
    return lines
