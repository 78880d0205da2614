"""`sweepteam faults`: check the input, run, write ``report.md``, ``report.json`` and
``faults.log`` into ``--out``, print the table, and exit 0 when every row passed."""

from __future__ import annotations

import asyncio
import json
import logging
from pathlib import Path

from deploy.faults.model import FaultsError, Settings
from deploy.faults.report import format_report_md, summarise
from deploy.faults.runner import run_faults
from deploy.faults.scenarios import SCENARIOS, select_scenarios
from deploy.scenario import ScenarioError, build_scenario

__all__ = ["SECURITIES", "run_faults_command"]

SECURITIES = ("none", "mtls", "both")


def run_faults_command(
    *,
    scenarios: list[str],
    map_name: str,
    robots: int,
    placement: str,
    seeds: int,
    out: Path,
    timeout_s: float,
    mode: str = "lockstep",
    security: str = "none",
    quiet: bool = False,
    pki: Path | None = None,
) -> int:
    """`sweepteam faults`: run, write report.md and report.json, print the table; exit code 0
    when every row passed, 1 otherwise (a failure or an untested fault), 2 on bad input."""
    if seeds < 1:
        raise FaultsError(f"--seeds must be at least 1, got {seeds}")
    if robots < 1:
        raise FaultsError(f"--robots must be at least 1, got {robots}")
    if not timeout_s > 0:
        raise FaultsError(f"--timeout must be positive, got {timeout_s}")
    selected = select_scenarios(scenarios)
    if any(s.lab_hosts for s in selected):
        from deploy.lab_net import capability, clean_leftovers

        reason = capability()
        named = {n.strip() for item in scenarios for n in item.split(",")}
        if reason is not None and any(s.name in named for s in selected if s.lab_hosts):
            raise FaultsError(reason)
        if reason is not None:  # `all` on a machine without them: the others still run
            print(f"sweepteam faults: skipping the scenarios over hosts: {reason}", flush=True)
            selected = [s for s in selected if not s.lab_hosts]
        clean_leftovers()
    try:
        build_scenario(map_name, robots=robots, placement=placement)
    except ScenarioError as err:
        raise FaultsError(str(err)) from None
    needs_two = ("kill-all-but-one", "late-join", "crash-before-join")
    if robots < 2 and any(s.name in needs_two for s in selected):
        raise FaultsError(f"{', '.join(needs_two)} need --robots 2 or more")
    if robots < 2 and any(s.attacker for s in selected):
        raise FaultsError("the adversaries need --robots 2 or more (robot 2 is the insider)")
    if security not in SECURITIES:
        raise FaultsError(f"--security must be one of {', '.join(SECURITIES)}, not {security!r}")
    securities = ("none", "mtls") if security == "both" else (security,)
    settings = Settings(
        map_name=map_name,
        robots=robots,
        placement=placement,
        seeds=seeds,
        out=out,
        timeout_s=timeout_s,
        mode=mode,
        quiet=quiet,
        securities=securities,
        pki=pki,
    )
    out.mkdir(parents=True, exist_ok=True)
    command = "sweepteam faults " + " ".join(
        [
            f"--scenario {','.join(s.name for s in selected)}",
            f"--map {map_name}",
            f"--robots {robots}",
            f"--seeds {seeds}",
            f"--out {out}",
            f"--timeout {timeout_s:g}",
        ]
        + ([f"--mode {mode}"] if mode != "lockstep" else [])
        + ([f"--security {security}"] if security != "none" else [])
    )
    # What the processes of this experiment log (drop counters, warnings) goes to a file, not
    # over the progress lines.
    handler = logging.FileHandler(out / "faults.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    old_level = root.level
    root.setLevel(logging.INFO)
    try:
        rows = asyncio.run(run_faults([s.name for s in selected], settings))
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)
        handler.close()
    text = format_report_md(rows, settings, command)
    (out / "report.md").write_text(text)
    doc = {
        "command": command,
        "map": map_name,
        "robots": robots,
        "placement": placement,
        "mode": mode,
        "security": list(securities),
        "seeds": seeds,
        "scenarios": {
            s.name: {"what": s.what, "criterion": s.criterion, "window": list(s.window)}
            for s in SCENARIOS.values()
            if s.name in {r.scenario for r in rows}
        },
        "rows": [r.as_dict() for r in rows],
        "summary": summarise(rows),
    }
    (out / "report.json").write_text(json.dumps(doc, indent=1, default=str) + "\n")
    if not quiet:
        print(text)
    counts = {k: sum(r.outcome == k for r in rows) for k in ("pass", "FAIL", "inconclusive")}
    print(
        f"report: {out / 'report.md'} ({counts['pass']} passed, {counts['FAIL']} failed, "
        f"{counts['inconclusive']} not tested, of {len(rows)})"
    )
    return 0 if all(r.passed for r in rows) else 1
