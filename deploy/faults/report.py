"""The report: ``report.md``'s tables and the per-scenario summary, and a run's one-line summary."""

from __future__ import annotations

import statistics
from typing import Any

from deploy.faults.injectors import no_fault
from deploy.faults.model import Row, Settings
from deploy.faults.scenarios import SCENARIOS

__all__ = ["format_report_md", "row_summary", "summarise"]


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.{digits}g}" if abs(value) < 1000 else f"{value:.0f}"
    return str(value)


def _seconds(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def summarise(rows: list[Row]) -> dict[str, Any]:
    """Outcomes, and detection and recovery times (p50 and max), per scenario over seeds."""
    out: dict[str, Any] = {}
    for name in dict.fromkeys(_name(r) for r in rows):
        mine = [r for r in rows if _name(r) == name]
        entry: dict[str, Any] = {
            "runs": len(mine),
            "passed": sum(r.outcome == "pass" for r in mine),
            "failed": sum(r.outcome == "FAIL" for r in mine),
            "inconclusive": sum(r.outcome == "inconclusive" for r in mine),
        }
        for what in ("detect_s", "recover_s"):
            values = [getattr(r, what) for r in mine if getattr(r, what) is not None]
            if values:
                entry[what] = {
                    "p50": round(statistics.median(values), 3),
                    "max": round(max(values), 3),
                }
        out[name] = entry
    return out


_OUTCOME_MD = {"pass": "pass", "FAIL": "**FAIL**", "inconclusive": "*not tested*"}


def format_report_md(rows: list[Row], settings: Settings, command: str) -> str:
    """report.md: the rows, the summary, what failed or went untested, each criterion."""
    counts = {k: sum(r.outcome == k for r in rows) for k in ("pass", "FAIL", "inconclusive")}
    lines = [
        "# sweepteam faults",
        "",
        f"`{command}`",
        "",
        f"Map {settings.map_name}, {settings.robots} robots ({settings.placement}), "
        f"{settings.mode} mode, seeds 0..{settings.seeds - 1}: {counts['pass']} passed, "
        f"{counts['FAIL']} failed, {counts['inconclusive']} not tested (the fault could not "
        "happen before the run was over).",
        "",
        "Each fault falls in its scenario's window (below) of the seed's baseline makespan, in "
        "wall time from the first tick, drawn from the seed. *detect*: fault -> its token lost or "
        "the world leaving it out of a tick (`by` says which when there is no recovery); "
        "*recover*: the scenario's sign of recovery (`by`). *collisions* (bodies in one cell, "
        "swaps) and *double goals* come from the offline checker (`sweepteam check`), "
        "*refusals* from the world; *makespan x* is relative to the seed's baseline.",
        "",
        "| scenario | seed | outcome | exit | verdict | coverage | makespan x | collisions "
        "| refusals | double goals | detect s | recover s | by | injector |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        by = r.recover_by or r.detect_by or "-"
        lines.append(
            f"| {_name(r)} | {r.seed} | {_OUTCOME_MD[r.outcome]} | {_fmt(r.exit_code)} "
            f"| {r.verdict or '-'} | {_fmt(r.coverage, 4)} | {_fmt(r.makespan_ratio)} "
            f"| {_fmt(r.collisions)} | {_fmt(r.refusals)} | {_fmt(r.double_goals)} "
            f"| {_seconds(r.detect_s)} | {_seconds(r.recover_s)} | {by} | {r.injector} |"
        )
    lines += _adversary_table(rows)
    summary = summarise(rows)
    lines += [
        "",
        "## Detection and recovery (p50 / max over seeds, seconds)",
        "",
        "| scenario | runs | pass | fail | not tested | detect p50 | detect max | recover p50 "
        "| recover max |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, e in summary.items():
        d, rc = e.get("detect_s", {}), e.get("recover_s", {})
        lines.append(
            f"| {name} | {e['runs']} | {e['passed']} | {e['failed']} | {e['inconclusive']} "
            f"| {_seconds(d.get('p50'))} | {_seconds(d.get('max'))} "
            f"| {_seconds(rc.get('p50'))} | {_seconds(rc.get('max'))} |"
        )
    bad = [r for r in rows if r.outcome != "pass"]
    if bad:
        lines += ["", "## Failures and untested runs", ""]
        for r in bad:
            why = [*(f"not tested: {u}" for u in r.unmet), *r.failed]
            lines.append(f"- **{_name(r)} seed{r.seed}** ({r.outcome}): " + "; ".join(why))
            for v in r.checker_violations[:3]:
                lines.append(f"  - checker: {v}")
            lines.append(f"  - files: `{r.out_dir}`")
    lines += ["", "## Scenarios and their pass criteria", ""]
    for name in dict.fromkeys(r.scenario for r in rows):
        sc = SCENARIOS[name]
        lo, hi = sc.window
        when = "" if sc.inject is no_fault else f" At {lo:.0%}-{hi:.0%} of the makespan."
        lines.append(f"- **{sc.name}**: {sc.what}.{when} Pass: {sc.criterion}.")
    return "\n".join(lines) + "\n"


def _name(row: Row) -> str:
    return row.scenario if row.security == "none" else f"{row.scenario} ({row.security})"


def _check_cell(row: Row) -> str:
    if row.checker_ok is None:
        return "-"
    if row.checker_ok:
        return "ok"
    failed = sorted({v.split(":", 1)[0] for v in row.checker_violations})
    return "fails: " + ", ".join(failed)


def _adversary_cells(row: Row | None) -> str:
    if row is None:
        return "| - | - | - | - | - | - "
    return (
        f"| {_OUTCOME_MD[row.outcome]} | {_fmt(row.coverage, 4)} | {_fmt(row.collisions)} "
        f"| {row.verdict or '-'} | {_check_cell(row)} | {row.injector} "
    )


def _adversary_table(rows: list[Row]) -> list[str]:
    """The adversaries side by side: without security and with mTLS (an insider)."""
    mine = [r for r in rows if SCENARIOS[r.scenario].attacker is not None]
    if not mine:
        return []
    lines = [
        "",
        "## Adversaries: without security, and with mTLS (an insider holding robot-2's "
        "certificate)",
        "",
        "*coverage* of the reachable cells as the world's log has it; *collisions* (bodies in "
        "one cell, swaps) and *check* from `sweepteam check`; *attacker*: what it sent, what "
        "the router denied (its access control's log, by the attacker's zid) or let through "
        "(robot 2's own keys), what our processes counted as not believed (world, robots, "
        "monitor: one message can be counted by each receiver), and what it was answered.",
        "",
        "| adversary | seed | none | coverage | collisions | verdict | check | attacker "
        "| mtls | coverage | collisions | verdict | check | attacker |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    keys = dict.fromkeys((r.scenario, r.seed) for r in mine)
    for name, seed in keys:
        by = {r.security: r for r in mine if (r.scenario, r.seed) == (name, seed)}
        lines.append(
            f"| {name} | {seed} "
            + _adversary_cells(by.get("none"))
            + _adversary_cells(by.get("mtls"))
            + "|"
        )
    return lines


def row_summary(row: Row) -> str:
    """One run in a line, for the progress output."""
    bits = [f"coverage {_fmt(row.coverage)}", f"exit {row.exit_code}"]
    if row.detect_s is not None:
        bits.append(f"detect {row.detect_s:.2f}s")
    if row.recover_s is not None:
        bits.append(f"recover {row.recover_s:.2f}s")
    if row.unmet:
        bits.append("not tested: " + "; ".join(row.unmet))
    if row.failed:
        bits.append("failed: " + "; ".join(row.failed))
    return ", ".join(bits)
