"""The offline checker: does a run directory's `events.jsonl` + `result.json` keep the team's
invariants? (`sweepteam check RUN_DIR`; `sweepteam faults` runs it on every run.)

This module reads the directory (the map is loaded from `result.json`'s ``map_source`` when it
can be, for the obstacle and coverage checks) and formats the report; the invariants and how
they are replayed from the events are `deploy.checker_rules`.

Exit codes of the command: 0 all invariants hold, 1 some are violated, 2 the directory cannot
be read (one line naming what is wrong).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from deploy.checker_rules import (
    DEFAULT_WINDOW_TICKS,
    INVARIANTS,
    CheckReport,
    Violation,
    check_events,
)
from sim_world.monitor_states import INTERRUPTED

__all__ = [
    "DEFAULT_WINDOW_TICKS",
    "INVARIANTS",
    "CheckReport",
    "CheckerError",
    "Violation",
    "check_events",
    "check_run",
    "format_report",
]

_TITLES = {
    "collision": "no two robots in one cell",
    "swap": "no swap",
    "ungranted": "every move granted",
    "double_goal": "no goal held twice",
    "coverage": "covered or explained",
    "authority": "result.json = the world's",
}
_EXAMPLES = 4  # violations shown per invariant in the text report


class CheckerError(Exception):
    """The run directory cannot be checked; the message is one line."""


# --- reading ---------------------------------------------------------------------------------


def read_run_dir(run_dir: str | Path) -> tuple[list[dict], dict, list[str]]:
    """(events, result, notes) of a run directory; CheckerError (one line) when unreadable."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise CheckerError(f"{run_dir}: not a directory")
    notes: list[str] = []
    result_path, events_path = run_dir / "result.json", run_dir / "events.jsonl"
    for path in (result_path, events_path):
        if not path.is_file():
            raise CheckerError(f"{run_dir}: no {path.name} (is this a sweepteam run directory?)")
    try:
        result = json.loads(result_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckerError(f"{result_path}: not valid JSON ({err})") from None
    if not isinstance(result, dict) or not isinstance(result.get("robots"), list):
        raise CheckerError(f"{result_path}: no 'robots' list")
    try:
        text = events_path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise CheckerError(f"{events_path}: cannot read ({err})") from None
    lines = text.splitlines()
    events: list[dict] = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            event = json.loads(line)
        except json.JSONDecodeError:
            if number == len(lines) and not text.endswith("\n"):
                notes.append(f"events.jsonl: last line {number} is truncated; ignored")
                continue
            raise CheckerError(f"{events_path}:{number}: not a JSON object") from None
        if not isinstance(event, dict) or not isinstance(event.get("event"), str):
            raise CheckerError(f"{events_path}:{number}: not an event (no 'event' field)")
        events.append(event)
    return events, result, notes


def _load_free(result: dict) -> np.ndarray | None:
    source = result.get("map_source") or result.get("map")
    if not isinstance(source, str) or not source:
        return None
    from sim_world.maps import MapError, load_map

    try:
        return load_map(source.removeprefix("builtin:")).free
    except (MapError, OSError, ValueError):
        return None


def check_run(run_dir: str | Path, *, window_ticks: int = DEFAULT_WINDOW_TICKS) -> CheckReport:
    """Read a run directory and check it; CheckerError (one line) when it cannot be read."""
    events, result, notes = read_run_dir(run_dir)
    return check_events(
        events,
        result,
        free=_load_free(result),
        window_ticks=window_ticks,
        run_dir=str(run_dir),
        notes=notes,
    )


# --- the report ------------------------------------------------------------------------------


def format_report(report: CheckReport) -> str:
    """One screen: a line per invariant, a few examples of each violation, the notes."""
    f = report.facts
    cov = f.get("coverage", {})
    head = (
        f"sweepteam check {report.run_dir} ({report.source}: {f.get('robots')} robots, "
        f"{f.get('events')} events, {f.get('last_tick')} ticks"
        + (f", verdict {f['verdict']!r}" if f.get("verdict") else "")
        + ")"
    )
    detail = {
        "collision": f"{f.get('granted_moves')} granted moves replayed",
        "swap": "",
        "ungranted": (
            f"{f.get('refused_moves')} refused moves (world refusals: {f.get('world_refusals')})"
        ),
        "double_goal": (
            f"{f.get('claims')} claims; {f.get('brief_double_holds')} brief double holds "
            f"(<= {report.window_ticks} ticks)"
        ),
        "coverage": (
            f"coverage {cov.get('result_coverage')}"
            + (
                f", {cov['uncovered']} uncovered: "
                f"{cov['explained_by_bodies_or_no_survivor']} cut off or no survivor, "
                f"{cov['unexplained']} unexplained"
                if cov.get("uncovered") and (cov.get("result_coverage") or 0) < 1.0
                else ""
            )
            + (f"; dead robots {cov['dead']}" if cov.get("dead") else "")
        ),
        "authority": "coverage, ends, makespan and path lengths against the granted moves",
    }
    lines = [head]
    for name in INVARIANTS:
        n = report.count(name)
        status = "ok  " if n == 0 else "FAIL"
        if name == "coverage" and f.get("verdict") == INTERRUPTED:
            status = "n/a "  # a partial run: see the note
        lines.append(f"  {status} {_TITLES[name]:<26} {n:>3} violations  {detail[name]}".rstrip())
        for v in [v for v in report.violations if v.invariant == name][:_EXAMPLES]:
            where = f"tick {v.tick}: " if v.tick is not None else ""
            lines.append(f"         {where}{v.detail}")
        if n > _EXAMPLES:
            lines.append(f"         ... and {n - _EXAMPLES} more")
    for note in report.notes[:6]:
        lines.append(f"  note: {note}")
    if len(report.notes) > 6:
        lines.append(f"  note: ... and {len(report.notes) - 6} more")
    lines.append(
        "verdict: all invariants hold"
        if report.ok
        else "verdict: VIOLATED " + ", ".join(n for n in INVARIANTS if report.count(n))
    )
    return "\n".join(lines)
