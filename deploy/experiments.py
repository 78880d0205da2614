"""Experiment runs: every run of `sweepteam experiment paper` (`deploy.experiment_paper`) and
`sweepteam experiment sweep` (`deploy.experiment_sweep`) is one `sim_world.simulator.simulate`
call (deterministic, no bus), described by a picklable `RunSpec` and executed by the top-level
`run_spec` in a process pool (`spawn`-safe); results come back in the order of the specs,
whatever order the workers finish in.

The seed of a run is passed to `SimOptions(seed=...)` and recorded in every result.json, runs.csv
row, paper.json and sweep.json.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from deploy.scenario import build_scenario
from sim_world.progress import Progress

DEFAULT_WORKERS = 2


class ExperimentError(ValueError):
    """Bad experiment input; str(err) is one line naming the problem."""


# --- one run, in a worker process ---------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RunSpec:
    """One simulation: where the robots start, with what strategy, and what to write."""

    map: str
    robots: int
    placement: str  # corners | side-by-side | random
    seed: int
    strategy: str = "paper"
    corner_rule: str = "relaxed"
    out_dir: str | None = None  # write result.json (and events.jsonl, coverage.png) here
    title: str = ""  # coverage.png title; "{lengths}" is replaced by the path lengths
    render: bool = True  # False: result.json only


def run_spec(spec: RunSpec) -> dict[str, Any]:
    """Run `spec` (top level, so a `spawn` worker can import it); result.json as a dict."""
    from sim_world.simulator import SimOptions, simulate, write_outputs

    scenario = build_scenario(
        spec.map, robots=spec.robots, placement=spec.placement, seed=spec.seed
    )
    options = SimOptions(
        seed=spec.seed,
        corner_rule=spec.corner_rule,
        strategy=spec.strategy,
        placement=scenario.placement,
    )
    outcome = simulate(
        scenario.grid_map, list(scenario.starts), options, wall_clock=time.perf_counter
    )
    result = outcome.result
    if spec.out_dir is not None and not spec.render:
        out = Path(spec.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "result.json").write_text(json.dumps(result, indent=2) + "\n")
    elif spec.out_dir is not None:
        lengths = ", ".join(f"R{r['id']} = {r['path_length']:.2f}" for r in result["robots"])
        write_outputs(
            outcome,
            Path(spec.out_dir),
            free=scenario.grid_map.free,
            title=spec.title.replace("{lengths}", lengths),
        )
    return result


def run_specs(
    specs: Sequence[RunSpec],
    *,
    workers: int = DEFAULT_WORKERS,
    label: str = "runs",
    progress: bool | None = None,
    describe: Callable[[RunSpec], str] | None = None,
) -> list[dict[str, Any]]:
    """Results of `specs` in their order; `workers` > 1 runs them in a spawn process pool."""
    results: list[dict[str, Any] | None] = [None] * len(specs)
    if not specs:
        return []
    with Progress(len(specs), label=label, unit="runs", enabled=progress) as bar:
        if workers <= 1:
            for i, spec in enumerate(specs):
                results[i] = run_spec(spec)
                bar.update(i + 1, run=describe(spec) if describe else i + 1)
        else:
            context = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
                futures = {pool.submit(run_spec, spec): i for i, spec in enumerate(specs)}
                for done, future in enumerate(as_completed(futures), start=1):
                    i = futures[future]
                    results[i] = future.result()
                    bar.update(done, run=describe(specs[i]) if describe else done)
    return [r for r in results if r is not None]


# --- figures of one result ----------------------------------------------------------------------


def path_lengths(result: dict[str, Any]) -> list[float]:
    return [float(r["path_length"]) for r in result["robots"]]


def balance_of(lengths: Sequence[float]) -> float:
    """max / min path length (1.0 = perfectly balanced); inf when a robot did not move."""
    lo, hi = min(lengths), max(lengths)
    if hi == 0:
        return 1.0
    return hi / lo if lo > 0 else math.inf


def fallbacks_of(result: dict[str, Any]) -> int:
    return sum(int(r.get("fallbacks", 0)) for r in result["robots"])


__all__ = [
    "DEFAULT_WORKERS",
    "ExperimentError",
    "RunSpec",
    "balance_of",
    "fallbacks_of",
    "path_lengths",
    "run_spec",
    "run_specs",
]
