"""The strategy sweep: `sweepteam experiment sweep` over maps, team sizes, seeds and strategies.

Placements and seeds: seed 0 is the corner placement (`corner_starts`), seed s >= 1 the random
placement drawn with `numpy.random.default_rng(s)`; every strategy runs on the same placements.
Every run is a `deploy.experiments.RunSpec`; one row per run in runs.csv, then sweep.json, a plot
per map and summary.md.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from deploy.experiments import (
    DEFAULT_WORKERS,
    ExperimentError,
    RunSpec,
    balance_of,
    fallbacks_of,
    path_lengths,
    run_specs,
)
from sim_world.maps import MapError, load_map
from sim_world.plots import LinePanel, LineSeries, render_line_panels
from sim_world.render import robot_colors

SWEEP_COLUMNS = (
    "map", "robots", "seed", "placement", "strategy", "coverage", "overlap", "makespan",
    "ideal_makespan", "makespan_ratio", "total_path_length", "balance", "collisions",
    "wall_time_s", "fallbacks",
)  # fmt: skip
# Issue 5's target for `improved` with 4 robots.
TARGET_OVERLAP = 1.10
TARGET_MAKESPAN_RATIO = 1.15
_STRATEGY_RGB = {
    "paper": (0.12, 0.47, 0.71),
    "greedy": (0.55, 0.55, 0.55),
    "improved": (0.84, 0.37, 0.05),
}


@dataclass(frozen=True, slots=True)
class SweepConfig:
    maps: tuple[str, ...]
    robots: tuple[int, ...]
    seeds: int  # seeds 0..seeds-1; 0 = corners, s >= 1 = random placement with seed s
    strategies: tuple[str, ...]
    corner_rule: str = "relaxed"
    workers: int = DEFAULT_WORKERS


def known_strategies() -> tuple[str, ...]:
    """The strategies the brain runs (`agents.strategies.STRATEGIES`, re-exported by
    `agents.brain`), read when called so that a new strategy needs no change here."""
    from agents import strategies

    return tuple(strategies.STRATEGIES)


def check_sweep(config: SweepConfig) -> None:
    """Raise ExperimentError (one line) on a bad map, team size, seed count or strategy."""
    known = known_strategies()
    for s in config.strategies:
        if s not in known:
            raise ExperimentError(f"unknown strategy {s!r}; expected one of {', '.join(known)}")
    if not config.strategies or not config.maps or not config.robots:
        raise ExperimentError("--maps, --robots and --strategies must each name at least one")
    if config.seeds < 1:
        raise ExperimentError(f"--seeds must be at least 1, got {config.seeds}")
    for n in config.robots:
        if n < 1:
            raise ExperimentError(f"--robots: team sizes must be at least 1, got {n}")
    for name in config.maps:
        try:
            grid_map = load_map(name)
        except MapError as err:
            raise ExperimentError(str(err)) from None
        if max(config.robots) > grid_map.free_cells:
            raise ExperimentError(
                f"map {name} has {grid_map.free_cells} free cells, fewer than "
                f"{max(config.robots)} robots"
            )


def sweep_specs(config: SweepConfig) -> list[RunSpec]:
    return [
        RunSpec(m, n, "corners" if seed == 0 else "random", seed, strategy, config.corner_rule)
        for m in config.maps
        for n in config.robots
        for seed in range(config.seeds)
        for strategy in config.strategies
    ]


def sweep_row(spec: RunSpec, result: dict[str, Any]) -> dict[str, Any]:
    ideal = result["lower_bound"] / spec.robots
    return {
        "map": spec.map,
        "robots": spec.robots,
        "seed": spec.seed,
        "placement": spec.placement,
        "strategy": spec.strategy,
        "coverage": result["coverage"],
        "overlap": result["overlap"],
        "makespan": result["makespan"],
        "ideal_makespan": round(ideal, 3),
        "makespan_ratio": round(result["makespan"] / ideal, 4),
        "total_path_length": result["total_path_length"],
        "balance": round(balance_of(path_lengths(result)), 4),
        "collisions": result["collisions"],
        "wall_time_s": result["wall_time_s"],
        "fallbacks": fallbacks_of(result),
    }


def run_sweep(
    config: SweepConfig, out_dir: Path, *, progress: bool | None = None
) -> list[dict[str, Any]]:
    """Every (map, team size, seed, strategy); writes runs.csv, sweep.json, plots, summary.md."""
    check_sweep(config)
    out_dir.mkdir(parents=True, exist_ok=True)
    specs = sweep_specs(config)
    t0 = time.perf_counter()
    results = run_specs(
        specs,
        workers=config.workers,
        label="sweep",
        progress=progress,
        describe=lambda s: f"{s.map}x{s.robots}/s{s.seed}/{s.strategy}",
    )
    rows = [sweep_row(s, r) for s, r in zip(specs, results, strict=True)]
    wall_s = time.perf_counter() - t0
    write_runs_csv(out_dir / "runs.csv", rows)
    doc = {
        **asdict(config),
        "seed_rule": "seed 0 = corner placement; seed s >= 1 = "
        "random_starts with numpy.random.default_rng(s)",
        "runs": len(rows),
        "wall_time_s": round(wall_s, 2),
    }
    (out_dir / "sweep.json").write_text(json.dumps(doc, indent=2) + "\n")
    plots = {m: f"sweep_{m}.png" for m in config.maps}
    for m, name in plots.items():
        render_sweep_plot(out_dir / name, m, [r for r in rows if r["map"] == m], config)
    (out_dir / "summary.md").write_text(format_summary_md(rows, config, plots, wall_s))
    return rows


def write_runs_csv(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=SWEEP_COLUMNS, lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: row[k] for k in SWEEP_COLUMNS})


def strategy_color(name: str, k: int) -> tuple[float, float, float]:
    fallback = robot_colors(10)[(k + 3) % 10]
    return _STRATEGY_RGB.get(name, fallback)


def _by(rows: Sequence[dict[str, Any]], **where: Any) -> list[dict[str, Any]]:
    return [r for r in rows if all(r[k] == v for k, v in where.items())]


def render_sweep_plot(
    path: Path, map_name: str, rows: Sequence[dict[str, Any]], config: SweepConfig
) -> None:
    grid_map = load_map(map_name)
    rows_, cols_ = grid_map.free.shape
    panels = []
    for key, title, ylabel in (
        ("overlap", "overlap", "total path length / lower bound"),
        ("makespan_ratio", "makespan / ideal makespan", "makespan / (lower bound / n)"),
    ):
        series = []
        for k, strategy in enumerate(config.strategies):
            xs, mean, lo, hi = [], [], [], []
            for n in config.robots:
                values = [r[key] for r in _by(rows, robots=n, strategy=strategy)]
                if not values:
                    continue
                xs.append(n)
                mean.append(float(np.mean(values)))
                lo.append(min(values))
                hi.append(max(values))
            series.append(
                LineSeries(
                    label=strategy, x=xs, y=mean, lo=lo, hi=hi, color=strategy_color(strategy, k)
                )
            )
        panels.append(
            LinePanel(
                title=title,
                xlabel="team size n (robots)",
                ylabel=ylabel,
                series=series,
                reference=1.0,
                reference_label="lower bound (= 1)",
                log2_x=True,
            )
        )
    render_line_panels(
        path,
        panels,
        title=f"{map_name} ({rows_}x{cols_}, {grid_map.free_cells} free cells): mean over "
        f"{config.seeds} seed{'s' if config.seeds > 1 else ''}",
        note="seed 0 = corner placement, seeds >= 1 = random placements; lines: mean over seeds",
    )


def _mean_std(values: Sequence[float], digits: int = 3) -> str:
    if any(math.isinf(v) for v in values):
        return "inf"
    mean = float(np.mean(values))
    std = float(np.std(values, ddof=1)) if len(values) > 1 else 0.0
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def _cell_stats(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    return {
        "coverage_min": min(r["coverage"] for r in rows),
        "complete": sum(1 for r in rows if r["coverage"] >= 1.0),
        "overlap": [r["overlap"] for r in rows],
        "makespan_ratio": [r["makespan_ratio"] for r in rows],
        "balance": [r["balance"] for r in rows],
        "collisions": sum(r["collisions"] for r in rows),
        "fallbacks": sum(r["fallbacks"] for r in rows),
        "wall_time_s": sum(r["wall_time_s"] for r in rows) / len(rows),
        "n": len(rows),
    }


def format_summary_md(
    rows: Sequence[dict[str, Any]],
    config: SweepConfig,
    plots: dict[str, str],
    wall_s: float,
) -> str:
    lines = [
        "# Strategy sweep",
        "",
        f"Maps {', '.join(config.maps)}; team sizes {', '.join(map(str, config.robots))}; "
        f"seeds 0..{config.seeds - 1} (seed 0 = corner placement, seed s >= 1 = random "
        f"placement drawn with `numpy.random.default_rng(s)`; every strategy runs on the same "
        f"placements); strategies {', '.join(config.strategies)}; corner rule "
        f"{config.corner_rule}. {len(rows)} runs in {wall_s:.1f} s on {config.workers} "
        "worker process(es). One row per run in `runs.csv`.",
        "",
        "Figures are mean ± standard deviation over seeds. overlap = total path length / lower "
        "bound (reachable cells - n); makespan / ideal = makespan / (lower bound / n); balance = "
        "max / min path length; coverage is the lowest over seeds. Bold: the best mean of a "
        "(map, team size).",
        "",
    ]
    if 4 in config.robots:
        lines += ["## Team of 4 robots", ""]
        lines += _four_robot_table(rows, config)
        lines.append("")
    for m in config.maps:
        lines += [f"## {m}", "", f"![{m}]({plots[m]})", ""]
        lines += [
            "| robots | strategy | coverage (min) | overlap | makespan / ideal | balance "
            "| collisions | fallbacks | wall s / run |",
            "|---:|---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for n in config.robots:
            stats = {
                s: _cell_stats(_by(rows, map=m, robots=n, strategy=s)) for s in config.strategies
            }
            best_o = min(float(np.mean(st["overlap"])) for st in stats.values())
            best_m = min(float(np.mean(st["makespan_ratio"])) for st in stats.values())
            for s, st in stats.items():
                o, mk = _mean_std(st["overlap"]), _mean_std(st["makespan_ratio"])
                if len(stats) > 1 and math.isclose(float(np.mean(st["overlap"])), best_o):
                    o = f"**{o}**"
                if len(stats) > 1 and math.isclose(float(np.mean(st["makespan_ratio"])), best_m):
                    mk = f"**{mk}**"
                lines.append(
                    f"| {n} | {s} | {100 * st['coverage_min']:.1f}% | {o} | {mk} | "
                    f"{_mean_std(st['balance'], 2)} | {st['collisions']} | {st['fallbacks']} | "
                    f"{st['wall_time_s']:.2f} |"
                )
        lines.append("")
    return "\n".join(lines)


def _four_robot_table(rows: Sequence[dict[str, Any]], config: SweepConfig) -> list[str]:
    has_paper = "paper" in config.strategies and len(config.strategies) > 1
    head = "| map | strategy | coverage (min) | overlap | makespan / ideal | balance |"
    rule = "|---|---|---:|---:|---:|---:|"
    if has_paper:
        head += " overlap vs paper | makespan vs paper |"
        rule += "---:|---:|"
    head += (
        f" target (overlap <= {TARGET_OVERLAP:.2f}, makespan <= "
        f"{TARGET_MAKESPAN_RATIO:.2f} x ideal) |"
    )
    rule += "---|"
    lines = [head, rule]
    for m in config.maps:
        stats = {s: _cell_stats(_by(rows, map=m, robots=4, strategy=s)) for s in config.strategies}
        paper = stats.get("paper")
        for s, st in stats.items():
            o, mk = float(np.mean(st["overlap"])), float(np.mean(st["makespan_ratio"]))
            cells = [
                m,
                s,
                f"{100 * st['coverage_min']:.1f}%",
                _mean_std(st["overlap"]),
                _mean_std(st["makespan_ratio"]),
                _mean_std(st["balance"], 2),
            ]
            if paper is not None:
                po, pm = float(np.mean(paper["overlap"])), float(np.mean(paper["makespan_ratio"]))
                cells += [f"{100 * (o / po - 1):+.1f}%", f"{100 * (mk / pm - 1):+.1f}%"]
            met = o <= TARGET_OVERLAP and mk <= TARGET_MAKESPAN_RATIO
            complete = st["complete"] == st["n"]
            cells.append(("met" if met else "not met") + ("" if complete else ", INCOMPLETE"))
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def parse_list(text: str, what: str, cast: Callable[[str], Any] = str) -> tuple[Any, ...]:
    """`"a,b,c"` -> ("a", "b", "c"); ExperimentError naming `what` on a bad item."""
    items = [p.strip() for p in text.split(",") if p.strip()]
    if not items:
        raise ExperimentError(f"{what}: empty list")
    out = []
    for p in items:
        try:
            out.append(cast(p))
        except ValueError:
            kind = "an integer" if cast is int else "valid"
            raise ExperimentError(f"{what}: item {p!r} of {text!r} is not {kind}") from None
    return tuple(out)


__all__ = [
    "SWEEP_COLUMNS",
    "SweepConfig",
    "check_sweep",
    "known_strategies",
    "parse_list",
    "run_sweep",
]
