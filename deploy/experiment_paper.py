"""The paper's section 4 reproduced: `sweepteam experiment paper` (Figs. 5, 6, 7 and paper.md).

Placements and seeds: Fig. 5 is `side_by_side_starts` on `fig5`; Fig. 6 `corner_starts` on
`fig6`; Fig. 7 `random_starts(free, 4, numpy.random.default_rng(seed))` on `fig6` for seeds
base..base+9 (base = --seed, default 0), plus the corner placement of Fig. 6; and Fig. 6 again
with the literal corner rule mu(s) > 1. Every run is a `deploy.experiments.RunSpec`.
"""

from __future__ import annotations

import json
import math
import shutil
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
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
from sim_world.plots import render_grouped_bars
from sim_world.render import robot_colors

# Paper section 4 (Viet, Choi, Chung): coverage path lengths in robot diameters.
PAPER_FIG5 = (383.91, 416.63)
PAPER_FIG6 = (192.59, 177.16, 194.12, 193.099)
FIG7_RUNS = 10


@dataclass(slots=True)
class PaperReport:
    seed: int
    fig5: dict[str, Any]
    fig6: dict[str, Any]
    fig7: list[dict[str, Any]]  # FIG7_RUNS random placements, then the corner placement
    fig7_seeds: list[int]
    strict: dict[str, Any]
    wall_time_s: float = 0.0
    files: list[str] = field(default_factory=list)


def paper_specs(out_dir: Path, seed: int = 0, runs: int = FIG7_RUNS) -> list[RunSpec]:
    """Fig. 5, Fig. 6, the Fig. 7 random placements, and Fig. 6 with the literal rule."""
    specs = [
        RunSpec(
            "fig5",
            2,
            "side-by-side",
            seed,
            out_dir=str(out_dir / "fig5"),
            title="Fig. 5 (map fig5): two robots side by side; path lengths {lengths}",
        ),
        RunSpec(
            "fig6",
            4,
            "corners",
            seed,
            out_dir=str(out_dir / "fig6"),
            title="Fig. 6 (map fig6): four robots in the corners; path lengths {lengths}",
        ),
    ]
    specs += [
        RunSpec(
            "fig6",
            4,
            "random",
            seed + i,
            out_dir=str(out_dir / "fig7" / f"seed{seed + i}"),
            render=False,
        )
        for i in range(runs)
    ]
    specs.append(
        RunSpec(
            "fig6",
            4,
            "corners",
            seed,
            corner_rule="strict",
            out_dir=str(out_dir / "fig6-strict"),
            title="Fig. 6 with the literal corner rule mu(s) > 1; path lengths {lengths}",
        )
    )
    return specs


def run_paper(
    out_dir: Path,
    *,
    seed: int = 0,
    runs: int = FIG7_RUNS,
    workers: int = DEFAULT_WORKERS,
    progress: bool | None = None,
) -> PaperReport:
    """Run the paper's section 4 and write the PNGs, result.json files, paper.md and paper.json."""
    if runs < 1:
        raise ExperimentError(f"--runs must be at least 1, got {runs}")
    t0 = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    specs = paper_specs(out_dir, seed, runs)
    results = run_specs(
        specs,
        workers=workers,
        label="paper",
        progress=progress,
        describe=lambda s: f"{s.map}/{s.placement}/{s.seed}",
    )
    fig5, fig6, strict = results[0], results[1], results[-1]
    randoms = results[2:-1]
    report = PaperReport(
        seed=seed,
        fig5=fig5,
        fig6=fig6,
        fig7=[*randoms, fig6],
        fig7_seeds=[s.seed for s in specs[2:-1]],
        strict=strict,
    )
    shutil.copyfile(out_dir / "fig5" / "coverage.png", out_dir / "fig5.png")
    shutil.copyfile(out_dir / "fig6" / "coverage.png", out_dir / "fig6.png")
    render_fig7(out_dir / "fig7.png", report)
    report.wall_time_s = round(time.perf_counter() - t0, 2)
    report.files = [
        "paper.md",
        "paper.json",
        "fig5.png",
        "fig6.png",
        "fig7.png",
        "fig5/result.json",
        "fig6/result.json",
        "fig6-strict/result.json",
        *(f"fig7/seed{s}/result.json" for s in report.fig7_seeds),
    ]
    (out_dir / "paper.md").write_text(format_paper_md(report))
    (out_dir / "paper.json").write_text(json.dumps(paper_json(report), indent=2) + "\n")
    return report


def render_fig7(path: Path, report: PaperReport) -> None:
    groups = [str(i + 1) for i in range(len(report.fig7) - 1)] + ["corners"]
    values = [path_lengths(r) for r in report.fig7]
    ideal = report.fig6["lower_bound"] / 4
    render_grouped_bars(
        path,
        groups,
        values,
        bar_labels=[f"R{k}" for k in range(1, 5)],
        colors=robot_colors(4),
        title="Fig. 7 (map fig6): coverage path length of four robots per simulation\n"
        f"runs 1-{len(groups) - 1}: random placements (seeds "
        f"{report.fig7_seeds[0]}-{report.fig7_seeds[-1]}); numbers: total of the four",
        xlabel="simulation",
        ylabel="coverage path length (cells)",
        reference=ideal,
        reference_label="lower bound / 4",
        highlight=[len(groups) - 1],
        group_notes=[f"{r['total_path_length']:.0f}" for r in report.fig7],
    )


def _rank(value: float, values: Sequence[float]) -> int:
    """1 + how many of `values` are strictly smaller (ties share the better rank)."""
    return 1 + sum(1 for v in values if v < value - 1e-9)


def paper_claims(report: PaperReport) -> dict[str, Any]:
    """The three claims of section 4, checked on our runs."""
    runs = [report.fig5, *report.fig7]
    coverages = [r["coverage"] for r in runs]
    totals = [r["total_path_length"] for r in report.fig7]
    corner_total = report.fig6["total_path_length"]
    random_totals = totals[:-1]
    balances = [balance_of(path_lengths(r)) for r in report.fig7]
    paper_worst = max(balance_of(PAPER_FIG5), balance_of(PAPER_FIG6))
    # The claim is qualitative ("approximate"); the yardstick is the paper's own worst balance
    # rounded up to two decimals (1.096 -> 1.10), and both counts are reported.
    yardstick = math.ceil(paper_worst * 100 - 1e-9) / 100
    best_random = int(np.argmin(random_totals))
    return {
        "complete": {
            "runs": len(runs),
            "complete_runs": sum(1 for c in coverages if c >= 1.0),
            "min_coverage": min(coverages),
            "holds": all(c >= 1.0 for c in coverages),
        },
        "balanced": {
            "paper_worst_balance": round(paper_worst, 4),
            "fig5": round(balance_of(path_lengths(report.fig5)), 4),
            "fig6": round(balance_of(path_lengths(report.fig6)), 4),
            "fig7_min": round(min(balances), 4),
            "fig7_median": round(statistics.median(balances), 4),
            "fig7_max": round(max(balances), 4),
            "fig7_within_paper_worst": sum(1 for b in balances if b <= paper_worst + 1e-9),
            "yardstick": yardstick,
            "fig7_within_yardstick": sum(1 for b in balances if b <= yardstick + 1e-9),
            "fig7_runs": len(balances),
        },
        "corners_minimum": {
            "corner_total": corner_total,
            "rank": _rank(corner_total, totals),
            "of": len(totals),
            "best_random_total": random_totals[best_random],
            "best_random_seed": report.fig7_seeds[best_random],
            "mean_random_total": round(float(np.mean(random_totals)), 4),
            "holds": _rank(corner_total, totals) == 1,
        },
    }


def paper_json(report: PaperReport) -> dict[str, Any]:
    def brief(r: dict[str, Any]) -> dict[str, Any]:
        lengths = path_lengths(r)
        return {
            "seed": r["seed"], "placement": r["placement"], "corner_rule": r["corner_rule"],
            "starts": [rec["start"] for rec in r["robots"]], "path_lengths": lengths,
            "total_path_length": r["total_path_length"], "lower_bound": r["lower_bound"],
            "overlap": r["overlap"], "balance": round(balance_of(lengths), 4),
            "coverage": r["coverage"], "makespan": r["makespan"], "fallbacks": fallbacks_of(r),
            "collisions": r["collisions"],
        }  # fmt: skip

    return {
        "seed": report.seed,
        "fig7_seeds": report.fig7_seeds,
        "paper": {
            "fig5": list(PAPER_FIG5),
            "fig6": list(PAPER_FIG6),
            "fig5_total": round(sum(PAPER_FIG5), 2),
            "fig6_total": round(sum(PAPER_FIG6), 2),
            "fig5_balance": round(balance_of(PAPER_FIG5), 4),
            "fig6_balance": round(balance_of(PAPER_FIG6), 4),
        },  # fmt: skip
        "fig5": brief(report.fig5),
        "fig6": brief(report.fig6),
        "fig7": [brief(r) for r in report.fig7],
        "fig6_strict": brief(report.strict),
        "claims": paper_claims(report),
        "wall_time_s": report.wall_time_s,
    }


def _yes(holds: bool) -> str:
    return "**yes**" if holds else "**no**"


def _f(x: float, digits: int = 2) -> str:
    return "inf" if math.isinf(x) else f"{x:.{digits}f}"


def _side_by_side_table(paper: Sequence[float], ours: dict[str, Any]) -> list[str]:
    lengths = path_lengths(ours)
    lines = [
        "| | paper | ours |",
        "|---|---:|---:|",
    ]
    for k, (p, o) in enumerate(zip(paper, lengths, strict=True), start=1):
        lines.append(f"| robot {k} path length | {p:.2f} | {o:.2f} |")
    lines += [
        f"| total path length | {sum(paper):.2f} | {sum(lengths):.2f} |",
        f"| balance (max / min) | {balance_of(paper):.3f} | {balance_of(lengths):.3f} |",
        f"| lower bound (reachable cells - robots) | not published | {ours['lower_bound']} |",
        f"| overlap (total / lower bound) | not computable | {ours['overlap']:.3f} |",
        f"| coverage | complete (as stated) | {100 * ours['coverage']:.1f}% |",
        f"| makespan (steps) | not published | {ours['makespan']} |",
        f"| completeness fallbacks (docs/design.md 5.2) | - | {fallbacks_of(ours)} |",
        f"| collisions (world refusals) | - | {ours['collisions']} |",
    ]
    return lines


def format_paper_md(report: PaperReport) -> str:
    claims = paper_claims(report)
    c_complete, c_bal, c_min = claims["complete"], claims["balanced"], claims["corners_minimum"]
    seeds = report.fig7_seeds
    n_random = len(seeds)
    lines = [
        "# The paper's section 4 on our maps (Figs. 5, 6, 7)",
        "",
        "Generated by `sweepteam experiment paper` "
        f"(seed {report.seed}; strategy `paper`, corner rule `relaxed` = mu(s) >= 1 unless "
        f"stated; {report.wall_time_s:.1f} s). Fig. 7's random placements are "
        f"`random_starts(free, 4, numpy.random.default_rng(seed))` for seeds "
        f"{seeds[0]}..{seeds[-1]}. Every run's result.json records its seed and placement.",
        "",
        "**What is comparable.** The paper's 30x30 workspaces are not published; `fig5` and "
        "`fig6` are 30x30 maps drawn in their spirit (`sweepteam maps --render DIR`). Comparable: "
        "completeness, the balance of the robots' path lengths (max / min, a ratio that does not "
        "depend on the floor area), and the ranking of placements by total length. **Not "
        "comparable:** absolute path lengths and their sums, which scale with the free floor of a "
        "map we do not have; for the same reason the paper's overlap (total / lower bound) cannot "
        "be computed. Our lower bound is reachable cells minus the number of robots (each robot "
        "covers its start cell without moving).",
        "",
        "## Fig. 5: two robots side by side on `fig5`",
        "",
        "![Fig. 5](fig5.png)",
        "",
        *_side_by_side_table(PAPER_FIG5, report.fig5),
        "",
        "## Fig. 6: four robots in the corners of `fig6`",
        "",
        "![Fig. 6](fig6.png)",
        "",
        *_side_by_side_table(PAPER_FIG6, report.fig6),
        "",
        f"## Fig. 7: {n_random} random placements and the corner placement on `fig6`",
        "",
        "![Fig. 7](fig7.png)",
        "",
        "| run | placement | starts (row, col) | R1 | R2 | R3 | R4 | total | balance | overlap "
        "| coverage | rank of total |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    totals = [r["total_path_length"] for r in report.fig7]
    for i, r in enumerate(report.fig7):
        corner = i == len(report.fig7) - 1
        name = "corners" if corner else f"random, seed {seeds[i]}"
        starts = " ".join(f"({s[0]},{s[1]})" for s in (rec["start"] for rec in r["robots"]))
        lengths = path_lengths(r)
        cells = [
            "corners" if corner else str(i + 1), name, starts,
            *(f"{x:.2f}" for x in lengths), f"{r['total_path_length']:.2f}",
            _f(balance_of(lengths), 3), f"{r['overlap']:.3f}", f"{100 * r['coverage']:.1f}%",
            f"{_rank(r['total_path_length'], totals)} / {len(totals)}",
        ]  # fmt: skip
        if corner:
            cells = [f"**{c}**" for c in cells]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Do the paper's claims hold on our maps?",
        "",
        "| claim (paper, section 4) | paper's figures | ours | holds |",
        "|---|---|---|---|",
        f"| complete coverage (Figs. 5, 6, 7) | stated for every run | "
        f"{c_complete['complete_runs']} of {c_complete['runs']} runs (Fig. 5 and the "
        f"{len(report.fig7)} runs on `fig6`) at 100%; lowest coverage "
        f"{100 * c_complete['min_coverage']:.1f}% | {_yes(c_complete['holds'])} |",
        f'| balanced path lengths ("approximate in each simulation") | balance '
        f"{balance_of(PAPER_FIG5):.3f} (Fig. 5), {balance_of(PAPER_FIG6):.3f} (Fig. 6) | "
        f"{c_bal['fig5']:.3f} (Fig. 5), {c_bal['fig6']:.3f} (Fig. 6); Fig. 7: "
        f"{c_bal['fig7_min']:.3f} to {_f(c_bal['fig7_max'], 3)}, median "
        f"{c_bal['fig7_median']:.3f}; {c_bal['fig7_within_yardstick']} of "
        f"{c_bal['fig7_runs']} runs within {c_bal['yardstick']:.2f} | "
        f"{_balance_verdict(c_bal)} |",
        f"| corner placement gives the minimum total length over the random placements | "
        f"stated (Fig. 6 vs Fig. 7) | corner total {c_min['corner_total']:.2f} ranks "
        f"{c_min['rank']} of {c_min['of']} (lowest random: {c_min['best_random_total']:.2f}, "
        f"seed {c_min['best_random_seed']}; mean random {c_min['mean_random_total']:.2f}) | "
        f"{_yes(c_min['holds'])} |",
        "",
        _balance_sentence(c_bal),
        "",
        _corner_sentence(c_min, report),
        "",
        "## The literal corner rule: mu(s) > 1 (docs/design.md 5.2)",
        "",
        "The paper prints the backtracking condition as mu(s) > 1; an ordinary corner scores "
        "exactly 1, so the literal rule misses regions and only the completeness check (any "
        "covered cell with an uncovered 4-neighbour is a candidate) finishes the job. Fig. 6 "
        "(corners) under both rules:",
        "",
        "| corner rule | coverage | completeness fallbacks | total path length | overlap | "
        "balance | makespan |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in (
        ("relaxed, mu(s) >= 1 (default)", report.fig6),
        ("strict, mu(s) > 1 (the paper's text)", report.strict),
    ):
        lines.append(
            f"| {name} | {100 * r['coverage']:.1f}% | {fallbacks_of(r)} | "
            f"{r['total_path_length']:.2f} | {r['overlap']:.3f} | "
            f"{_f(balance_of(path_lengths(r)), 3)} | {r['makespan']} |"
        )
    lines += [
        "",
        f"With the literal rule the completeness fallback fired {fallbacks_of(report.strict)} "
        f"times (relaxed: {fallbacks_of(report.fig6)}) and coverage is "
        f"{100 * report.strict['coverage']:.1f}%. Each firing is a robot at an ending point for "
        "which mu(s) > 1 found no backtracking point while covered cells still had uncovered "
        "neighbours: without the fallback that robot would have stopped there.",
        "",
        "## Files",
        "",
        *(f"- `{f}`" for f in report.files),
        "- `fig5/`, `fig6/` and `fig6-strict/` also hold `events.jsonl` and `coverage.png`",
        "",
    ]
    return "\n".join(lines)


def _balance_verdict(c: dict[str, Any]) -> str:
    yardstick = c["yardstick"] + 1e-9
    if c["fig7_within_yardstick"] == c["fig7_runs"] and max(c["fig5"], c["fig6"]) <= yardstick:
        return "**yes**"
    if max(c["fig5"], c["fig6"]) <= yardstick:
        return "**partly**"
    return "**no**"


def _balance_sentence(c: dict[str, Any]) -> str:
    return (
        'Balance: the paper calls its lengths "approximate"; its own figures put the longest '
        f"path {100 * (c['paper_worst_balance'] - 1):.1f}% above the shortest (balance "
        f"{c['paper_worst_balance']:.3f}), so the yardstick is a balance of at most "
        f"{c['yardstick']:.2f}. Ours: {100 * (c['fig5'] - 1):.1f}% side by side (Fig. 5), "
        f"{100 * (c['fig6'] - 1):.1f}% from the corners (Fig. 6); from the random placements "
        f"{c['fig7_within_yardstick']} of {c['fig7_runs']} runs are within {c['yardstick']:.2f} "
        f"({c['fig7_within_paper_worst']} within the paper's exact {c['paper_worst_balance']:.3f}),"
        f" the worst at {_f(100 * (c['fig7_max'] - 1), 1)}%."
    )


def _corner_sentence(c: dict[str, Any], report: PaperReport) -> str:
    gap = 100 * (c["corner_total"] / c["best_random_total"] - 1)
    if c["holds"]:
        return (
            f"Corners: the corner placement's total ({c['corner_total']:.2f}) is the lowest of "
            f"the {c['of']} runs, {-gap:.1f}% below the best random placement; the claim holds."
        )
    return (
        f"Corners: the corner placement's total ({c['corner_total']:.2f}) ranks {c['rank']} of "
        f"{c['of']}, {gap:.1f}% above the best random placement (seed {c['best_random_seed']}, "
        f"{c['best_random_total']:.2f}), yet "
        f"{_relative(c['corner_total'], c['mean_random_total'])} "
        "the mean of the random placements: on our map the corners are a good placement but not "
        "the best one, so the claim does not hold as stated."
    )


def _relative(value: float, reference: float) -> str:
    pct = 100 * (value / reference - 1)
    return f"{abs(pct):.1f}% {'below' if pct < 0 else 'above'}"


__all__ = ["FIG7_RUNS", "PAPER_FIG5", "PAPER_FIG6", "PaperReport", "paper_claims", "run_paper"]
