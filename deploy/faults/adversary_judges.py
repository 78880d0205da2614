"""How an adversary run is counted and judged.

Counted: what the attacker sent and was answered (`run.facts["attack"]`); with mtls, what the
router's access control decided about each of its messages (its trace log, one line per
decision, told apart from robot 2's own by the attacker's zid); what our processes refused to
believe (the world's and each robot's `not believed:` line, the monitor's `dropped`).

Judged, with mtls (the attacker an insider holding robot-2's certificate): the team completes
as if nothing happened, and every message of the attacker's was denied at the router or, where
robot 2 may speak, counted as not believed. Without security (the attacker anyone): the
authority rules (docs/security.md) hold: a verdict before the timeout (no permanent stall),
result.json as the world's moves bear it out (the checker's authority and coverage invariants:
no fake success, no corrupted metrics), the robots in it the roster's; and for a forged verdict
or coverage, `sweepteam check` fails the claim the attacker made against the world's log of
that moment. What still gets through without security (coverage, collisions, time) is shown,
and is the known limit of running without it.
"""

from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path
from typing import Any

from deploy.checker import CheckerError, check_run
from deploy.faults.judges import team_completes
from deploy.faults.model import Checks, FaultRun, Row

__all__ = ["count_attack", "judge_adversary", "not_believed", "router_decisions"]

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
# "<zid> on <interface+cert...> is unauthorized to Put (ingress) on <key>", or once the decision
# is cached for the key: "Using cached result: <zid> is unauthorized to Put (ingress) on <key>"
_DECISION = re.compile(
    r"(?:Using cached result: (?P<cached>[0-9a-f]+)|(?P<zid>[0-9a-f]+) on \S+) is "
    r"(?P<verdict>authorized|unauthorized) to (?P<kind>Put|Query|Delete) \(ingress\) "
    r"on (?P<key>\S+)"
)
_NOT_BELIEVED = re.compile(r"not believed: (\{[^}]*\}|nothing)")
# what our processes count when they do not believe a message (docs/security.md)
REFUSALS = (
    "implausible",
    "stale",
    "resync",
    "off_roster",
    "not_its_session",
    "sender_mismatch",
    "unknown_robot",
    "unconfirmed_result",
    "forged",
)


def router_decisions(log: Path, zid: str, root: str) -> dict[str, Counter[str]]:
    """The router's decisions on the puts and queries of session `zid`: {"denied": {key:
    n}, "passed": {key: n}}, keys relative to `root`.

    When the router first meets a key of a session's it decides every kind of message on it
    at once (put, delete, query, ...), a line each, before the message's own decision: those
    are told apart by the delete decided with them (our attacker never deletes)."""
    lines: Counter[tuple[str, str, str]] = Counter()  # (kind, verdict, key)
    if log.exists():
        with log.open(errors="replace") as fh:
            for line in fh:
                if zid not in line:
                    continue
                m = _DECISION.search(_ANSI.sub("", line))
                if m is None or (m["cached"] or m["zid"]) != zid:
                    continue
                lines[m["kind"], m["verdict"], m["key"].removeprefix(root + "/")] += 1
    deletes = Counter[str]()
    for (kind, _verdict, key), n in lines.items():
        if kind == "Delete":
            deletes[key] += n
    out: dict[str, Counter[str]] = {"denied": Counter(), "passed": Counter()}
    for (kind, verdict, key), n in lines.items():
        if kind != "Delete" and n > deletes[key]:
            out["denied" if verdict == "unauthorized" else "passed"][key] += n - deletes[key]
    return out


def not_believed(log: Path) -> dict[str, int]:
    """The counts of a process's last `not believed:` line ({} if none or nothing)."""
    if not log.exists():
        return {}
    found = _NOT_BELIEVED.findall(log.read_text(errors="replace"))
    if not found or found[-1] == "nothing":
        return {}
    return {k: int(v) for k, v in re.findall(r"'(\w+)': (\d+)", found[-1])}


def count_attack(row: Row, run: FaultRun) -> None:
    """The attack's figures into the row (`detail["attack"]`, and `injector` in a line)."""
    attack: dict[str, Any] | None = run.facts.get("attack")
    if not attack:
        return
    logs = run.out_dir / "logs"
    refused: dict[str, dict[str, int]] = {"world": not_believed(logs / "world.log")}
    for robot in run.robots:
        refused[f"robot{robot}"] = not_believed(logs / f"robot{robot}.log")
    refused["monitor"] = dict((run.facts.get("result") or {}).get("dropped") or {})
    refusals = Counter[str]()
    for counts in refused.values():
        refusals.update({k: v for k, v in counts.items() if k in REFUSALS})
    sent = sum(attack.get("sent", {}).values())
    attack["refused"] = refused
    attack["refusals"] = dict(sorted(refusals.items()))
    parts = [f"sent {sent}"]
    if run.security == "mtls":
        decisions = router_decisions(logs / "router.log", attack["zid"], run.team.keys.root)
        attack["denied"] = dict(decisions["denied"])
        attack["passed"] = dict(decisions["passed"])
        parts.append(f"denied {sum(decisions['denied'].values())}")
        if decisions["passed"]:
            parts.append(f"passed {sum(decisions['passed'].values())}")
    if refusals:
        parts.append("not believed " + " ".join(f"{k} {v}" for k, v in sorted(refusals.items())))
    answers = attack.get("answers") or {}
    if answers:
        parts.append("answers " + " ".join(f"{k} {v}" for k, v in sorted(answers.items())))
    row.injector = ", ".join(parts)
    row.injector_dropped = sum(attack.get("denied", {}).values()) or None
    row.detail["attack"] = attack


def _attacked(run: FaultRun) -> Checks:
    start = next((f for f in run.faults if f.fault == "attack_start"), None)
    sent = sum((run.facts.get("attack") or {}).get("sent", {}).values())
    return [
        (
            "the attack began before the verdict",
            start is not None and run.observer.before_result(start.t_s) and sent > 0,
        )
    ]


def _all_denied_or_dropped(run: FaultRun) -> Checks:
    attack = run.facts.get("attack") or {}
    sent, denied, passed = (Counter(attack.get(k) or {}) for k in ("sent", "denied", "passed"))
    # every put and query was decided at the router, as many times as it was sent
    decided = all(denied[k] + passed[k] >= n for k, n in sent.items())
    through = sum(passed.values())
    refused = sum((attack.get("refusals") or {}).values())
    return [
        (
            f"the router decided every message ({sum(denied.values())} denied, {through} "
            f"passed on robot 2's own keys, of {sum(sent.values())})",
            decided,
        ),
        (
            f"what passed was not believed (counted {refused} times for {through})",
            refused >= through,
        ),
    ]


def _authority(row: Row, run: FaultRun) -> Checks:
    result = run.facts.get("result") or {}
    ids = sorted(r.get("id") for r in result.get("robots", []) if isinstance(r, dict))
    violations = " ".join(row.checker_violations)
    return [
        (
            "a verdict before the timeout (no permanent stall)",
            row.exit_code is not None and row.verdict not in (None, "timeout") and not row.error,
        ),
        (
            "result.json is what the world's moves bear out (checker: authority)",
            bool(result) and "authority:" not in violations,
        ),
        (
            "coverage as the world's log has it (checker: coverage)",
            bool(result) and "coverage:" not in violations,
        ),
        ("result.json names the roster's robots only", ids == list(run.robots)),
    ]


def _forged_claim_fails(run: FaultRun) -> Checks:
    """The attacker's claim (coverage 1.0, a finished verdict, its path lengths) written as a
    result.json beside the world's log up to the attack: `sweepteam check` must fail it."""
    result = run.facts.get("result") or {}
    start = next((f for f in run.faults if f.fault == "attack_start"), None)
    events = run.out_dir / "events.jsonl"
    if not result or start is None or not events.exists():
        return [("the forged claim is checked (a result and the world's log)", False)]
    tick = int(start.detail.get("tick") or 0)
    out = run.out_dir / "forged"
    out.mkdir(exist_ok=True)
    with events.open() as src, (out / "events.jsonl").open("w") as dst:
        for line in src:
            if json.loads(line).get("tick", 0) <= tick:
                dst.write(line)
    forged = dict(result, coverage=1.0, verdict="finished", makespan=tick)
    forged["covered_cells"] = result.get("reachable_cells")
    if run.scenario.name == "fake-coverage":
        forged["robots"] = [dict(r, path_length=2.0**40) for r in result.get("robots", [])]
    (out / "result.json").write_text(json.dumps(forged, indent=1) + "\n")
    try:
        report = check_run(out)
    except CheckerError as err:
        return [(f"sweepteam check reads the forged claim ({err})", False)]
    authority = [v for v in report.violations if v.invariant == "authority"]
    run.facts["forged_check"] = [v.detail for v in authority[:3]]
    return [
        (
            f"sweepteam check fails the attacker's claim at tick {tick} "
            f"({len(authority)} authority violations)",
            not report.ok and bool(authority),
        )
    ]


def judge_adversary(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    """mtls: the team completes and every attacker message is denied or not believed; none:
    the authority rules hold (module docstring)."""
    count_attack(row, run)
    forged = run.scenario.name in ("forge-result", "fake-coverage")
    if run.security == "mtls":
        checks = [*team_completes(row, run), *_all_denied_or_dropped(run)]
    else:
        checks = _authority(row, run)
    if forged:
        checks += _forged_claim_fails(run)
        row.detail["forged_check"] = run.facts.get("forged_check")
    return _attacked(run), checks
